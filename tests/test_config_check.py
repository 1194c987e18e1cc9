"""hsa_cli.config_check: the one validation helper every config reader uses."""

from __future__ import annotations

import math

import pytest

from hsa_cli import config_check as cc
from hsa_cli.errors import ConfigError


@pytest.mark.parametrize(
    ("v", "limits", "message"),
    [
        (True, {"lo": 0.0}, "f.toml: key 'a.b' = True, expected a number (>= 0)"),
        ("1", {}, "f.toml: key 'a.b' = '1', expected a number"),
        (
            math.nan,
            {"lo": 0.0, "hi": 5.0, "unit": "mm"},
            "f.toml: key 'a.b' = nan, expected a finite number (0..5 mm)",
        ),
        (math.inf, {}, "f.toml: key 'a.b' = inf, expected a finite number"),
        (
            10**400,
            {"hi": 1.0},
            "f.toml: key 'a.b' = " + repr(10**400)[:57] + "..., expected a finite number (<= 1)",
        ),
        (6, {"lo": 0.0, "hi": 5.0, "unit": "mm"}, "f.toml: key 'a.b' = 6.0, expected 0..5 mm"),
        (0.0, {"lo": 0.0, "lo_open": True, "unit": "s"}, "f.toml: key 'a.b' = 0.0, expected > 0 s"),
        (0, {"lo": -1.0, "hi": 1.0, "nonzero": True}, "f.toml: key 'a.b' = 0, expected a non-zero"),
        (
            -5,
            {"lo": 0.0, "hi": 1e4, "lo_open": True, "unit": "Hz", "notation": "interval"},
            "f.toml: key 'a.b' = -5.0, expected (0, 10000] Hz",
        ),
    ],
)
def test_check_number_one_line_names_file_key_value_expected(v, limits, message):
    with pytest.raises(ConfigError) as e:
        cc.check_number(v, "f.toml", "a.b", **limits)
    assert str(e.value).startswith(message) and "\n" not in str(e.value)


def test_check_number_accepts_and_returns_float():
    assert cc.check_number(3, "f", "k", lo=0.0, hi=3.0) == 3.0
    assert isinstance(cc.check_number(3, "f", "k"), float)
    with pytest.raises(ValueError, match="notation"):
        cc.range_text(0, 1, notation="roman")


def test_reader_arrays_and_nested_keys():
    r = cc.ConfigReader({"t": {"v": [1, 2, 3], "bad": [1, "x", 3], "x": 1}}, "f.toml")
    assert r.array("t.v", (3,), lo=0, hi=3).tolist() == [1.0, 2.0, 3.0]
    with pytest.raises(
        ConfigError,
        match=r"^f.toml: key 't.v' contains 3, expected every "
        r"element \[0, 2\] mm$",
    ):
        r.array("t.v", (3,), lo=0, hi=2, unit="mm", notation="interval")
    with pytest.raises(ConfigError, match=r"key 't.v' has shape \(3,\), expected 2 numbers"):
        r.array("t.v", (2,))
    with pytest.raises(ConfigError, match="contains 'x'"):
        r.array("t.bad", (3,))
    with pytest.raises(ConfigError, match=r"key 't.x' = 1, expected a table \(with key"):
        r.number("t.x.y")
    with pytest.raises(ConfigError, match="missing key 't.nope'"):
        r.number("t.nope")
    assert r.number("t.nope", 2.5, lo=0.0) == 2.5


def test_every_config_reader_uses_the_one_helper():
    from hsa_cli import model, trajectory
    from hsa_cli.sim import config as sim_config

    assert model._Reader is cc.ConfigReader and model.check_number is cc.check_number
    assert trajectory.check_number is cc.check_number
    assert sim_config.ConfigReader is cc.ConfigReader
    assert not hasattr(sim_config, "_interval")  # no private range wording of its own
    assert trajectory.check_keys is cc.check_keys  # the unknown-key check too


SCHEMA = {
    "top": cc.VALUE,
    "geometry": {"hsa_spacing_mm": cc.VALUE, "inner": {"x_mm": cc.VALUE}},
    "report": cc.FREE,
}


@pytest.mark.parametrize(
    ("data", "message"),
    [
        ({"tpo": 1}, "f.toml: unknown key 'tpo' (expected one of top, geometry, report; "
         "did you mean 'top'?)"),
        # a table: a section, and the guess is a section (not the closer value key 'top')
        ({"tpo": {}}, "f.toml: unknown section [tpo] (expected one of top, geometry, report)"),
        ({"Geometry": {}}, "f.toml: unknown section [Geometry] (expected one of top, "
         "geometry, report; did you mean [geometry]?)"),
        ({"geometry": {"inner": {"x_m": 1}}}, "f.toml: unknown key 'geometry.inner.x_m' "
         "(expected one of x_mm; did you mean 'geometry.inner.x_mm'?)"),
        ({"geometry": {"inner": 2}}, "f.toml: key 'geometry.inner' = 2, expected a table "
         "(with keys x_mm)"),
        # a quoted key with a newline stays one line; a long one is cut
        ({"a\nb": 1}, "f.toml: unknown key '\"a\\nb\"' (expected one of top, geometry, report)"),
        ({"k" * 100: 1}, "f.toml: unknown key '" + "k" * 77 + "...' (expected one of top, "
         "geometry, report)"),
    ],
)  # fmt: skip
def test_check_keys_one_line_names_file_key_allowed_and_guess(data, message):
    with pytest.raises(ConfigError) as e:
        cc.check_keys(data, "f.toml", SCHEMA)
    assert str(e.value) == message and "\n" not in str(e.value)


def test_check_keys_accepts_declared_keys_and_anything_in_a_free_table():
    cc.check_keys({"top": {"a": 1}, "geometry": {"inner": {}}, "report": {"x": {"y": [1]}}},
                  "f.toml", SCHEMA)  # fmt: skip
    cc.check_keys({}, "f.toml", SCHEMA)
