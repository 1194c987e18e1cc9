"""Calibration: the pulse <-> angle fit, --point parsing, windows, rig TOML rewriting."""

from __future__ import annotations

import numpy as np
import pytest

from hsa_cli.calibration import (
    CalPoint,
    calibration_from_fit,
    fit_pulse_vs_angle,
    group_points,
    parse_channels,
    parse_point,
    updated_rig_toml,
    window_from_fit,
    write_rig_calibration,
)
from hsa_cli.errors import ConfigError, FitError, InputError
from hsa_cli.model import builtin_text, load_rig


def test_two_point_fit_is_exact():
    fit = fit_pulse_vs_angle([0, 90], [1420.5, 1478.0], "A")
    assert fit.pulse_at_0deg_us == pytest.approx(1420.5)
    assert fit.us_per_deg == pytest.approx(57.5 / 90)
    assert np.allclose(fit.residuals_us, 0, atol=1e-9)


def test_least_squares_with_residuals():
    theta = np.array([0, 45, 90, 135, 180.0])
    noise = np.array([0.3, -0.5, 0.1, 0.4, -0.3])
    fit = fit_pulse_vs_angle(theta, 1500 - 0.64 * theta + noise, "B")
    ref_slope, ref_p0 = np.polyfit(theta, 1500 - 0.64 * theta + noise, 1)
    assert fit.us_per_deg == pytest.approx(ref_slope)
    assert fit.pulse_at_0deg_us == pytest.approx(ref_p0)
    assert fit.residuals_us.sum() == pytest.approx(0, abs=1e-9)
    assert 0.1 < fit.rms_residual_us < 0.5
    assert fit.max_abs_residual_us == pytest.approx(np.max(np.abs(fit.residuals_us)))
    assert fit.n_points == 5


def test_fit_errors():
    with pytest.raises(FitError, match="2 or more different angles"):
        fit_pulse_vs_angle([90, 90], [1450, 1451], "C")
    with pytest.raises(FitError, match="2 or more"):
        fit_pulse_vs_angle([0], [1450], "C")
    with pytest.raises(FitError, match="does not change"):
        fit_pulse_vs_angle([0, 90], [1450, 1450], "C")
    with pytest.raises(FitError, match="2 angles but 3 pulses"):
        fit_pulse_vs_angle([0, 90], [1, 2, 3], "C")


def test_parse_point_and_channels():
    assert parse_point("A:0=1420.5") == CalPoint("A", 0.0, 1420.5)
    assert parse_point(" d : 90 = 1478 ") == CalPoint("D", 90.0, 1478.0)
    for bad in ("A0=1420", "E:0=1500", "A:x=1500", "A:0=", "A:0=99999", "A:nan=1500"):
        with pytest.raises(InputError, match="--point"):
            parse_point(bad)
    assert parse_channels("A, c") == ("A", "C")
    for bad in ("", "A,E", "A,A"):
        with pytest.raises(InputError, match="--channels"):
            parse_channels(bad)


def test_group_points_in_servo_order():
    pts = [parse_point(t) for t in ("C:0=1", "A:0=2", "C:90=3")]
    g = group_points(pts)
    assert list(g) == ["A", "C"] and len(g["C"]) == 2


def test_window_from_fit_covers_range_with_margin():
    fit = fit_pulse_vs_angle([0, 90], [1557.6, 1500.0], "B")  # negative slope
    lo, hi = window_from_fit(fit, 0, 180, margin_deg=5)
    assert lo == pytest.approx(np.floor((1442.4 - 5 * 0.64) * 4) / 4)
    assert hi == pytest.approx(np.ceil((1557.6 + 5 * 0.64) * 4) / 4)
    cal = calibration_from_fit(fit, 0, 180, window_us=(1400.0, 1600.0))
    assert (cal.pulse_min_us, cal.pulse_max_us) == (1400.0, 1600.0)


def test_rig_toml_rewrite_keeps_comments_and_other_keys(tmp_path):
    text = builtin_text("rig.toml")
    fit = fit_pulse_vs_angle([0, 90], [1420.5, 1478.0], "A")
    cal = calibration_from_fit(fit, 0, 180)
    out = tmp_path / "rig.toml"
    new = write_rig_calibration(text, out, {"A": cal}, "rig")
    assert out.read_text() == new
    # Every comment line survives, and only [servos.A]'s four keys differ.
    comments = [line for line in text.splitlines() if line.strip().startswith("#")]
    assert comments == [line for line in new.splitlines() if line.strip().startswith("#")]
    old_lines, new_lines = text.splitlines(), new.splitlines()
    assert len(old_lines) == len(new_lines)
    changed = [(a, b) for a, b in zip(old_lines, new_lines, strict=True) if a != b]
    assert {b.split("=")[0].strip() for _, b in changed} <= set(
        ["pulse_at_0deg_us", "us_per_deg", "pulse_min_us", "pulse_max_us"]
    )
    rig = load_rig(out)
    assert rig.servo("A").pulse_at_0deg_us == pytest.approx(1420.5)
    assert rig.servo("A").us_per_deg == pytest.approx(57.5 / 90, abs=1e-6)
    assert rig.servo("B") == load_rig(None).servo("B")
    assert list(tmp_path.iterdir()) == [out]  # no temp file left behind


def test_rewrite_refuses_invalid_result_and_writes_nothing(tmp_path):
    text = builtin_text("rig.toml")
    fit = fit_pulse_vs_angle([0, 90], [1420.5, 1478.0], "A")
    bad = calibration_from_fit(fit, 0, 180, window_us=(1500.0, 1400.0))
    out = tmp_path / "rig.toml"
    with pytest.raises(ConfigError, match="pulse_max_us must exceed"):
        write_rig_calibration(text, out, {"A": bad}, "rig")
    assert not out.exists() and list(tmp_path.iterdir()) == []
    with pytest.raises(ConfigError, match="missing table"):
        updated_rig_toml("[geometry]\nx = 1\n", {"A": bad})
    with pytest.raises(ConfigError, match="not valid TOML"):
        updated_rig_toml("[[[", {"A": bad})
