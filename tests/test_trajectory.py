"""Trajectory TOML: format, validation messages, the shipped composite movement."""

from __future__ import annotations

import os
import tomllib
from pathlib import Path

import numpy as np
import pytest

from hsa_cli import kinematics
from hsa_cli.errors import ConfigError, SafetyError
from hsa_cli.model import load_rig
from hsa_cli.trajectory import (
    builtin_trajectory_names,
    load_trajectory,
    trajectory_from_dict,
)

REPO = Path(__file__).resolve().parents[1]


def _kf(theta, **kw):
    return {"theta_deg": theta, **kw}


def test_times_and_durations_give_the_same_schedule():
    by_time = trajectory_from_dict(
        {
            "keyframe": [
                _kf([0, 0, 0, 0], time_s=0),
                _kf([10, 0, 0, 0], time_s=2.5, hold_s=1),
                _kf([10, 20, 0, 0], time_s=4),
            ]
        },
        "t.toml",
    )
    by_dur = trajectory_from_dict(
        {
            "keyframe": [
                _kf([0, 0, 0, 0], duration_s=0),
                _kf([10, 0, 0, 0], duration_s=2.5, hold_s=1),
                _kf([10, 20, 0, 0], duration_s=1.5),
            ]
        },
        "d.toml",
    )
    for t in (by_time, by_dur):
        np.testing.assert_allclose(t.times_s, [0, 2.5, 4])
        np.testing.assert_allclose(t.segment_durations_s, [0, 2.5, 1.5])
        np.testing.assert_allclose(t.hold_s, [0, 1, 0])
        assert t.nominal_duration_s == 5.0
        assert t.labels == ("keyframe 1", "keyframe 2", "keyframe 3")
    # At 1 RPM (6 deg/s) the 10 deg move needs 1.67 s < 2.5 s, the 20 deg move 3.33 s > 1.5.
    assert by_time.expected_duration_s(1.0) == pytest.approx(2.5 + 20 / 6 + 1)


@pytest.mark.parametrize(
    ("frames", "match"),
    [
        ([], "missing \\[\\[keyframe\\]\\]"),
        ([_kf([0, 0, 0], time_s=0)], "keyframe 1.*theta_deg.*expected 4 angles"),
        ([_kf([0, 0, 0, "x"], time_s=0)], "keyframe 1.*'theta_deg' = 'x'"),
        ([_kf([0, 0, 0, 0])], "keyframe 1.*exactly one of 'time_s' or 'duration_s'"),
        ([_kf([0, 0, 0, 0], time_s=0, duration_s=1)], "exactly one"),
        ([_kf([0, 0, 0, 0], time_s=1)], "keyframe 1.*expected 0 for the first"),
        (
            [_kf([0, 0, 0, 0], time_s=0), _kf([1, 0, 0, 0], time_s=0, label="up")],
            "keyframe 2 \\(up\\).*expected more than",
        ),
        (
            [_kf([0, 0, 0, 0], time_s=0), _kf([1, 0, 0, 0], duration_s=1)],
            "keyframe 2.*earlier keyframes use 'time_s'",
        ),
        (
            [_kf([0, 0, 0, 0], duration_s=1), _kf([1, 0, 0, 0], duration_s=0)],
            "keyframe 2.*'duration_s' = 0, expected a positive",
        ),
        ([_kf([0, 0, 0, 0], duration_s=1, hold_s=-1)], "'hold_s' = -1"),
        ([_kf([0, 0, 0, 0], duration_s=1, speed=3)], "keyframe 1.*unknown key 'speed'"),
    ],
)
def test_validation_names_keyframe_and_key(frames, match):
    with pytest.raises(ConfigError, match=match):
        trajectory_from_dict({"keyframe": frames}, "bad.toml")


def test_file_level_errors(tmp_path):
    with pytest.raises(ConfigError, match="schema_version"):
        trajectory_from_dict(
            {"schema_version": 2, "keyframe": [_kf([0, 0, 0, 0], time_s=0)]}, "x.toml"
        )
    with pytest.raises(ConfigError, match="unknown key 'keyframes'"):
        trajectory_from_dict({"keyframes": []}, "x.toml")
    bad = tmp_path / "broken.toml"
    bad.write_text("[[keyframe]\n")
    with pytest.raises(ConfigError, match="broken.toml: not valid TOML"):
        load_trajectory(bad)
    with pytest.raises(ConfigError, match="no such trajectory file"):
        load_trajectory(tmp_path / "missing.toml")
    with pytest.raises(ConfigError, match="'nonesuch'.*composite"):
        load_trajectory("nonesuch")


def test_range_check_names_keyframe():
    t = trajectory_from_dict(
        {"keyframe": [_kf([0, 0, 0, 0], time_s=0), _kf([0, 0, 200, 0], time_s=1, label="too far")]},
        "r.toml",
    )
    with pytest.raises(SafetyError, match="keyframe 2 \\(too far\\) theta_deg\\[2\\] = 200"):
        t.check_range(0, 180)


def test_builtin_copy_is_identical_to_configs():
    assert "composite" in builtin_trajectory_names()
    shipped = REPO / "configs" / "trajectories" / "composite.toml"
    builtin = REPO / "hsa_cli" / "data" / "trajectories" / "composite.toml"
    assert shipped.read_text() == builtin.read_text()
    assert tomllib.loads(shipped.read_text())["name"] == "composite"


def test_composite_is_the_papers_movement(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # the built-in copy, not ./configs
    t = load_trajectory("composite")
    assert t.source == "<built-in trajectory composite>"
    rig = load_rig(None)
    t.check_range(rig.theta_min_deg, rig.theta_max_deg)
    pred = kinematics.predict(t.theta_deg, rig.uncoupled_model())
    z = pred.position_mm[:, 2]
    alpha = np.degrees(pred.alpha_rad)
    phi = np.degrees(pred.phi_rad)
    # Extension and compression: all four together, straight, highest and lowest.
    ext, comp = t.labels.index("extension"), t.labels.index("compression")
    assert alpha[ext] < 1e-6 and alpha[comp] < 1e-6
    assert z[ext] == pytest.approx(z.max()) and z[comp] == pytest.approx(z.min())
    # Bending towards each HSA in turn: the bend points at A, B, C, D's azimuths.
    for name, az in zip("ABCD", (45, -45, -135, 135), strict=True):
        k = t.labels.index(f"bend towards {name}")
        assert alpha[k] > 10
        assert phi[k] == pytest.approx(az, abs=1e-6)
        assert np.argmin(t.theta_deg[k]) == "ABCD".index(name)
    # Then the bending direction turns all the way round, in steps, without reversing.
    rot = [i for i, lab in enumerate(t.labels) if lab.startswith("rotate")]
    assert len(rot) >= 12 and all(alpha[i] > 10 for i in rot)
    steps = np.diff(np.unwrap(np.radians(phi[[rot[0] - 1, *rot]])))
    assert np.all(steps < 0) and np.degrees(-steps.sum()) == pytest.approx(360, abs=1e-6)
    # A slower speed can only make it longer; at 0.15 RPM the servos set the pace.
    durations = [t.expected_duration_s(r) for r in (30, 5, 1, 0.15)]
    assert durations == sorted(durations) and durations[-1] > 10 * t.nominal_duration_s


def test_local_configs_take_precedence(tmp_path, monkeypatch):
    folder = tmp_path / "configs" / "trajectories"
    folder.mkdir(parents=True)
    (folder / "composite.toml").write_text(
        'name = "mine"\n[[keyframe]]\ntheta_deg = [1, 2, 3, 4]\ntime_s = 0\n'
    )
    monkeypatch.chdir(tmp_path)
    t = load_trajectory("composite")
    assert t.name == "mine" and t.theta_deg.tolist() == [[1, 2, 3, 4]]


# ---------------------------------------------------------------------------------------
# Physical ranges and bounded files (issue "Safe under faults")


@pytest.mark.parametrize(
    ("literal", "match"),
    [
        ("duration_s = nan", "keyframe 2 .*'duration_s' = nan, expected a finite number"),
        ("duration_s = inf", "'duration_s' = inf, expected a finite number"),
        ("duration_s = -1", "'duration_s' = -1.0, expected 0..86400 s"),
        ("duration_s = 1e9", "'duration_s' = 1000000000.0, expected 0..86400 s"),
        ("duration_s = 1" + "0" * 400, "'duration_s' = 1000.*, expected a finite number"),
        ('duration_s = "3"', "'duration_s' = '3', expected a number"),
        ("duration_s = true", "'duration_s' = True, expected a number"),
        ("duration_s = 0", "'duration_s' = 0, expected a positive duration"),
        ("duration_s = 2\nhold_s = nan", "'hold_s' = nan, expected a finite number"),
        ("duration_s = 2\nhold_s = 1e6", "'hold_s' = 1000000.0, expected 0..86400 s"),
        ("duration_s = 2\nhold_s = false", "'hold_s' = False, expected a number"),
    ],
)
def test_durations_are_finite_and_not_absurd(tmp_path, literal, match):
    p = tmp_path / "t.toml"
    p.write_text(
        "[[keyframe]]\ntheta_deg = [0, 0, 0, 0]\nduration_s = 1\n"
        f"[[keyframe]]\ntheta_deg = [10, 0, 0, 0]\n{literal}\n"
    )
    with pytest.raises(ConfigError, match=match) as exc:
        load_trajectory(p)
    assert str(exc.value).startswith(f"{p}: keyframe 2") and "\n" not in str(exc.value)


@pytest.mark.parametrize(
    ("frames", "match"),
    [
        ([_kf([0, 0, 0, -1], time_s=0)], "'theta_deg' = -1.0, expected 0..360 deg"),
        ([_kf([0, 0, 361, 0], time_s=0)], "'theta_deg' = 361.0, expected 0..360 deg"),
        ([_kf([0, float("nan"), 0, 0], time_s=0)], "'theta_deg' = nan, expected a finite"),
        ([_kf([0, 0, 0, True], time_s=0)], "'theta_deg' = True, expected a number"),
        ([_kf([0, 0, 0, 0], time_s=float("inf"))], "'time_s' = inf, expected a finite"),
        (
            [_kf([0, 0, 0, 0], time_s=0), _kf([0, 0, 0, 0], time_s=1e6)],
            "'time_s' = 1e\\+06, expected at most 86400 s",
        ),
        ([_kf([0, 0, 0, 0], time_s=0), _kf([0, 0, 0, 0], time_s=-3)], "'time_s' = -3.0"),
    ],
)
def test_angles_and_times_have_ranges(frames, match):
    with pytest.raises(ConfigError, match=match):
        trajectory_from_dict({"keyframe": frames}, "bad.toml")


def test_schema_version_true_is_not_1():
    with pytest.raises(ConfigError, match="'schema_version' = True, expected 1"):
        trajectory_from_dict(
            {"schema_version": True, "keyframe": [_kf([0, 0, 0, 0], time_s=0)]}, "x.toml"
        )


def test_trajectory_files_are_read_like_every_config(tmp_path):
    with pytest.raises(ConfigError, match="is a folder \\(expected a TOML file"):
        load_trajectory(tmp_path)
    fifo = tmp_path / "t.toml"
    os.mkfifo(fifo)
    with pytest.raises(ConfigError, match="t.toml: not a regular file"):
        load_trajectory(fifo)
    folder = tmp_path / "configs" / "trajectories" / "mine.toml"
    folder.mkdir(parents=True)
    os.chdir(tmp_path)
    with pytest.raises(ConfigError, match="mine.toml is a folder"):
        load_trajectory("mine")
    deep = tmp_path / "deep.toml"
    deep.write_text("x = " + "[" * 100_000 + "]" * 100_000 + "\n")
    with pytest.raises(ConfigError, match="deep.toml: arrays/tables nested deeper than 32"):
        load_trajectory(deep)
    huge = tmp_path / "huge.toml"
    with open(huge, "wb") as fh:
        fh.truncate(1 << 30)
    with pytest.raises(ConfigError, match="huge.toml: 1073741824 bytes"):
        load_trajectory(huge)
