"""Rig and model files: defaults, lookup order, and one clear error per kind of bad input."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

from hsa_cli.errors import ConfigError
from hsa_cli.model import (
    MAX_CONFIG_BYTES,
    Model,
    builtin_text,
    load_model,
    load_rig,
    parse_toml,
)

from .conftest import REPO


def test_builtin_defaults_are_the_papers_platform():
    rig = load_rig()
    assert rig.source == "<built-in rig.toml>"
    assert rig.hsa_spacing_mm == 43.68 and rig.rest_length_mm == 122.0
    assert (rig.alpha0_mm_per_deg, rig.alpha1_mm) == (0.124, 0.119)
    assert rig.channels == (0, 1, 2, 3)
    assert (rig.theta_min_deg, rig.theta_max_deg) == (0.0, 180.0)
    model = load_model()
    assert np.allclose(model.beta0_mm_per_deg, 0.124 * np.eye(4))
    assert np.allclose(model.beta1_mm, 122.119)
    uncoupled = rig.uncoupled_model()
    assert np.allclose(uncoupled.beta0_mm_per_deg, model.beta0_mm_per_deg)
    assert np.allclose(uncoupled.beta1_mm, model.beta1_mm)


@pytest.mark.parametrize("name", ["rig.toml", "model.toml"])
def test_repo_configs_match_builtin_copies(name):
    assert (REPO / "configs" / name).read_text() == builtin_text(name)


def test_lookup_prefers_local_configs(tmp_path):
    (tmp_path / "configs").mkdir()
    text = builtin_text("model.toml").replace(
        "122.119, 122.119, 122.119, 122.119", "130.0, 130.0, 130.0, 130.0"
    )
    (tmp_path / "configs" / "model.toml").write_text(text)
    m = load_model()
    assert m.source == str(Path("configs") / "model.toml") and np.allclose(m.beta1_mm, 130)
    explicit = tmp_path / "other.toml"
    explicit.write_text(builtin_text("model.toml"))
    assert np.allclose(load_model(explicit).beta1_mm, 122.119)


def write(tmp_path, text, name="m.toml"):
    p = tmp_path / name
    p.write_text(text)
    return p


BAD_MODELS = [
    ("beta0_mm_per_deg = [", "not valid TOML"),
    ("", "missing key 'coupling.beta0_mm_per_deg'"),
    ("beta0_mm_per_deg = [[1,0,0],[0,1,0],[0,0,1]]", "expected 4 x 4 numbers (4 lists of 4)"),
    ("beta0_mm_per_deg = [[1,0,0,0],[0,1,0,0],[0,0,1,0],[0,0,0,'x']]", "expected 4 x 4"),
    ("beta0_mm_per_deg = [[1,0,0,0],[0,1,0,0],[0,0,1,0],[0,0,0,nan]]", "NaN or inf"),
]


@pytest.mark.parametrize("coupling,message", BAD_MODELS)
def test_bad_model_files_are_named(tmp_path, coupling, message):
    text = (
        "[geometry]\nhsa_spacing_mm = 43.68\n[coupling]\n"
        + coupling
        + "\nbeta1_mm = [122.0, 122.0, 122.0, 122.0]\n"
    )
    p = write(tmp_path, text)
    with pytest.raises(ConfigError) as exc:
        load_model(p)
    assert str(p) in str(exc.value) and message in str(exc.value)
    assert "\n" not in str(exc.value)


def test_bad_model_values(tmp_path):
    good = builtin_text("model.toml")
    for old, new, message in [
        ("hsa_spacing_mm = 43.68", "hsa_spacing_mm = -1", "expected 1..1000 mm"),
        ("hsa_spacing_mm = 43.68", 'hsa_spacing_mm = "wide"', "expected a number"),
        (
            "beta1_mm = [122.119, 122.119, 122.119, 122.119]",
            "beta1_mm = [1, 2, 3]",
            "expected 4 numbers",
        ),
        (
            "beta1_mm = [122.119, 122.119, 122.119, 122.119]",
            "beta1_mm = [1, 2, 3, -4]",
            "contains -4.*expected every element 1..1000 mm",
        ),
    ]:
        p = write(tmp_path, good.replace(old, new))
        with pytest.raises(ConfigError, match=message):
            load_model(p)


def test_missing_file_is_named(tmp_path):
    with pytest.raises(ConfigError, match="no such file"):
        load_model(tmp_path / "nope.toml")


def test_bad_rig_values(tmp_path):
    good = builtin_text("rig.toml")
    cases = [
        ("channel = 1\n", "channel = 0\n", "four different channels"),
        ("us_per_deg = 0.64\n", "us_per_deg = 0\n", "non-zero slope"),
        ("theta_max_deg = 180.0", "theta_max_deg = -5.0", "expected 0..360 deg"),
        ("theta_max_deg = 180.0", "theta_max_deg = 0.0", "must exceed"),
        ('on_interrupt = "hold"', 'on_interrupt = "panic"', "expected one of hold, home"),
        ("quat_xyzw = [0.0, 0.0, 0.0, 1.0]", "quat_xyzw = [0.0, 0.0, 0.0, 2.0]", "unit quaternion"),
        ("crc = false", "crc = 1", "expected true or false"),
    ]
    for old, new, message in cases:
        assert old in good, old
        p = write(tmp_path, good.replace(old, new, 1), "rig.toml")
        with pytest.raises(ConfigError, match=message):
            load_rig(p)


def test_model_toml_round_trip(tmp_path):
    m = Model(
        43.68,
        np.arange(16.0).reshape(4, 4) / 100,
        np.array([120.0, 121, 122, 123]),
        {"provenance": {"structure": "full", "n_states": 2401}},
    )
    p = write(tmp_path, m.to_toml("a fitted model"))
    back = load_model(p)
    assert np.array_equal(back.beta0_mm_per_deg, m.beta0_mm_per_deg)
    assert np.array_equal(back.beta1_mm, m.beta1_mm)
    assert back.extra["provenance"]["n_states"] == 2401
    assert p.read_text().startswith("# a fitted model")


# ---------------------------------------------------------------------------------------
# Physical ranges: every numeric key, NaN/inf literals, wrong types (issue "Safe under faults")


def set_key(text: str, section: str, key: str, literal: str) -> str:
    """``text`` with ``key`` of TOML table ``[section]`` set to ``literal`` (added if absent)."""
    lines = text.splitlines(keepends=True)
    start = lines.index(f"[{section}]\n") if section else -1
    for i in range(start + 1, len(lines)):
        if lines[i].startswith("["):
            break
        if lines[i].split("=")[0].strip() == key:
            lines[i] = f"{key} = {literal}\n"
            return "".join(lines)
    lines.insert(start + 1, f"{key} = {literal}\n")
    return "".join(lines)


RIG_RANGES = [
    # (section, key, bad TOML literal, expected text in the message)
    ("geometry", "hsa_spacing_mm", "0.5", "expected 1..1000 mm"),
    ("geometry", "hsa_spacing_mm", "1001", "expected 1..1000 mm"),
    ("geometry", "hsa_spacing_mm", "nan", "expected a finite number (1..1000 mm)"),
    ("geometry", "hsa_spacing_mm", "inf", "expected a finite number"),
    ("geometry", "hsa_spacing_mm", '"43.68"', "expected a number (1..1000 mm)"),
    ("geometry", "hsa_spacing_mm", "true", "expected a number"),
    ("geometry", "rest_length_mm", "0", "expected 1..1000 mm"),
    ("geometry", "rest_length_mm", "-inf", "expected a finite number"),
    ("geometry", "rest_length_mm", "1" + "0" * 400, "expected a finite number"),
    ("hsa", "alpha0_mm_per_deg", "11.0", "expected -10..10 mm/deg"),
    ("hsa", "alpha0_mm_per_deg", "nan", "expected a finite number"),
    ("hsa", "alpha1_mm", "-1e6", "expected -1000..1000 mm"),
    ("hsa", "alpha1_mm", "-121.5", "rest_length_mm + hsa.alpha1_mm = 0.5"),
    ("servos", "theta_min_deg", "-1.0", "expected 0..360 deg"),
    ("servos", "theta_max_deg", "361", "expected 0..360 deg"),
    ("servos", "theta_max_deg", "nan", "expected a finite number"),
    ("servos.A", "channel", "24", "expected 0..23"),
    ("servos.A", "channel", "1.5", "expected an integer"),
    ("servos.A", "channel", "true", "expected an integer"),
    ("servos.A", "pulse_at_0deg_us", "4096", "expected > 0 and <= 4095.75 us"),
    ("servos.A", "pulse_at_0deg_us", "0", "expected > 0 and <= 4095.75 us"),
    ("servos.A", "pulse_min_us", "-5", "expected > 0 and <= 4095.75 us"),
    ("servos.A", "pulse_min_us", "nan", "expected a finite number"),
    ("servos.A", "pulse_min_us", '"1432"', "expected a number"),
    ("servos.A", "pulse_max_us", "5000.0", "expected > 0 and <= 4095.75 us"),
    ("servos.A", "pulse_max_us", "1000.0", "pulse_max_us must exceed servos.A.pulse_min_us"),
    ("servos.B", "us_per_deg", "0.0", "non-zero slope"),
    ("servos.B", "us_per_deg", "1e-9", "non-zero slope"),
    ("servos.B", "us_per_deg", "-1e9", "expected -100..100 us/deg"),
    ("servos.B", "us_per_deg", "inf", "expected a finite number"),
    ("maestro", "device_number", "128", "expected 0..127"),
    ("maestro", "timeout_s", "0", "expected > 0 and <= 60 s"),
    ("maestro", "timeout_s", "1e9", "expected > 0 and <= 60 s"),
    ("maestro", "timeout_s", "nan", "expected a finite number"),
    ("mocap.base_offset", "position_mm", "[1e9, 0, 0]", "expected every element -10000..10000 mm"),
    ("mocap.base_offset", "position_mm", "[nan, 0, 0]", "contains NaN or inf"),
    ("mocap.base_offset", "position_mm", '["0", 0, 0]', "contains '0', expected 3 numbers"),
    ("mocap.platform_offset", "quat_xyzw", "[0, 0, 0, inf]", "contains NaN or inf"),
    ("mocap.platform_offset", "quat_xyzw", "[0, 0, true, 1]", "contains True"),
    ("", "schema_version", "2", "expected 1..1"),
]


@pytest.mark.parametrize("section,key,literal,message", RIG_RANGES)
def test_every_rig_number_has_a_physical_range(tmp_path, section, key, literal, message):
    text = set_key(builtin_text("rig.toml"), section, key, literal)
    p = write(tmp_path, text, "rig.toml")
    with pytest.raises(ConfigError) as exc:
        load_rig(p)
    msg = str(exc.value)
    assert msg.startswith(f"{p}: ") and "\n" not in msg, msg
    assert message in msg, msg
    full = f"{section}.{key}" if section else key
    if "rest_length_mm +" not in message and "pulse_max_us must" not in message:
        assert f"'{full}'" in msg, msg


MODEL_RANGES = [
    ("geometry", "hsa_spacing_mm", "0", "expected 1..1000 mm"),
    ("geometry", "hsa_spacing_mm", "nan", "expected a finite number"),
    (
        "coupling",
        "beta0_mm_per_deg",
        "[[11,0,0,0],[0,1,0,0],[0,0,1,0],[0,0,0,1]]",
        "contains 11, expected every element -10..10 mm/deg",
    ),
    (
        "coupling",
        "beta0_mm_per_deg",
        "[[0.1,0,0,0],[0,1,0,0],[0,0,1,0],[0,0,0,'0.1']]",
        "contains '0.1', expected 4 x 4 numbers",
    ),
    (
        "coupling",
        "beta0_mm_per_deg",
        "[[0.1,0,0,0],[0,1,0,0],[0,0,1,0],[0,0,0,false]]",
        "contains False",
    ),
    (
        "coupling",
        "beta0_mm_per_deg",
        "[[0.1,0,0,0],[0,1,0,0],[0,0,1,0],[0,0,0,-inf]]",
        "contains NaN or inf",
    ),
    ("coupling", "beta1_mm", "[0, 122, 122, 122]", "expected every element 1..1000 mm"),
    ("coupling", "beta1_mm", "[1001, 122, 122, 122]", "expected every element 1..1000 mm"),
    ("coupling", "beta1_mm", '"122"', "expected 4 numbers"),
    ("coupling", "beta1_mm", "[nan, 122, 122, 122]", "contains NaN or inf"),
]


@pytest.mark.parametrize("section,key,literal,message", MODEL_RANGES)
def test_every_model_number_has_a_physical_range(tmp_path, section, key, literal, message):
    lines = builtin_text("model.toml").splitlines(keepends=True)
    # beta0 spans several lines: put it on one before setting it
    start = next(i for i, line in enumerate(lines) if line.startswith("beta0_mm_per_deg"))
    text = "".join(
        lines[:start]
        + ["beta0_mm_per_deg = [[0.124,0,0,0],[0,0.124,0,0],[0,0,0.124,0],[0,0,0,0.124]]\n"]
        + lines[start + 6 :]
    )
    assert load_model(write(tmp_path, text, "ok.toml")).beta0_mm_per_deg[0, 0] == 0.124
    p = write(tmp_path, set_key(text, section, key, literal), "model.toml")
    with pytest.raises(ConfigError) as exc:
        load_model(p)
    msg = str(exc.value)
    assert msg.startswith(f"{p}: ") and "\n" not in msg and message in msg, msg
    assert f"'{section}.{key}'" in msg, msg


def test_a_section_that_is_not_a_table_is_named(tmp_path):
    text = (
        builtin_text("rig.toml")
        .replace("[maestro]\n", "[maestro_x]\n")
        .replace("schema_version = 1\n", "schema_version = 1\nmaestro = 3\n")
    )
    with pytest.raises(ConfigError, match="key 'maestro' = 3, expected a table"):
        load_rig(write(tmp_path, text, "rig.toml"))


def test_reports_in_a_fitted_model_may_hold_nan(tmp_path):
    # [fit] is a report (TOML spells a NaN statistic nan): it is kept, not refused.
    text = builtin_text("model.toml") + "\n[fit]\nr2 = [nan, 0.5]\ncondition_number = inf\n"
    m = load_model(write(tmp_path, text))
    assert np.isnan(m.extra["fit"]["r2"][0])


# ---------------------------------------------------------------------------------------
# The file itself: folders, FIFOs, devices, huge and deeply nested files, binary garbage


def test_a_folder_is_named_as_a_folder(tmp_path):
    for loader, name in ((load_rig, "rig"), (load_model, "model")):
        with pytest.raises(ConfigError) as exc:
            loader(tmp_path)
        assert str(exc.value) == (
            f"{tmp_path} is a folder (expected a TOML file: a {name}.toml-style file)"
        )


@pytest.mark.skipif(not hasattr(os, "mkfifo"), reason="needs FIFOs")
def test_a_fifo_or_device_is_refused_without_blocking(tmp_path):
    fifo = tmp_path / "rig.toml"
    os.mkfifo(fifo)  # reading it would block forever: nobody writes
    with pytest.raises(ConfigError, match="not a regular file .*FIFO, device or socket"):
        load_rig(fifo)
    if Path("/dev/zero").exists():  # reading it would never end
        with pytest.raises(ConfigError, match="/dev/zero: not a regular file"):
            load_model("/dev/zero")
    link = tmp_path / "link.toml"
    link.symlink_to(fifo)
    with pytest.raises(ConfigError, match="not a regular file"):
        load_rig(link)


def test_a_huge_file_is_refused_before_parsing(tmp_path):
    p = tmp_path / "rig.toml"
    with open(p, "wb") as fh:  # sparse: 1 GiB on paper, nothing on disk
        fh.truncate(1 << 30)
    with pytest.raises(
        ConfigError,
        match=r"1073741824 bytes, expected a config file of at "
        r"most 1048576 bytes",
    ):
        load_rig(p)
    big = write(tmp_path, builtin_text("rig.toml") + "#" * MAX_CONFIG_BYTES)
    with pytest.raises(ConfigError, match="at most 1048576 bytes"):
        load_rig(big)


DEEP = 100_000
NESTED = [
    ("x = " + "[" * DEEP + "]" * DEEP + "\n", "nested deeper than 32 levels"),
    ("x = " + "{a = " * DEEP + "1" + "}" * DEEP + "\n", "nested deeper than 32 levels"),
    # tomllib's memory grows with the square of a dotted key's length: 100 000 parts would
    # exhaust the machine, so this one must be refused before tomllib sees it
    ("x" + ".y" * DEEP + " = 1\n", "a dotted key with more than 32 parts"),
    ("[" + "t." * DEEP + "u]\n", "a dotted key with more than 32 parts"),
    ("x = " + "[" * 40 + "]" * 40 + "\n", "nested deeper than 32 levels"),
]


@pytest.mark.parametrize("extra,message", NESTED)
def test_deep_nesting_is_one_line_quickly(tmp_path, extra, message):
    p = write(tmp_path, builtin_text("rig.toml") + extra)
    with pytest.raises(ConfigError) as exc:
        load_rig(p)
    assert message in str(exc.value) and str(p) in str(exc.value)


def test_nesting_check_ignores_dots_and_brackets_in_strings_and_comments(tmp_path):
    noise = ' "a.b.c" and [[{{' * 30
    q3, l3 = '"' * 3, "'" * 3
    text = (
        builtin_text("rig.toml").replace('base_body = "base"', f"base_body = 'b{'.' * 50}'")
        + f"# {'.' * 100} {'[' * 100}\n[notes]\ntext = {q3}{noise}\n{'.' * 80}{q3}\n"
        + f"lit = {l3}{'{' * 60}{l3}\nvalues = [1.5, 2.5, 1979-05-27T07:32:00.999]\n"
    )
    rig = load_rig(write(tmp_path, text))
    assert rig.base_body == "b" + "." * 50


@pytest.mark.parametrize(
    "body,message",
    [
        (b"\xff\xfe\x00garbage\x80", "not UTF-8 text"),
        (b"\x00\x01\x02\x03", "not valid TOML"),
        (b"x = 1" + b"0" * 5000 + b"\n", "not valid TOML"),  # int beyond Python's digit limit
        (b"[geometry\n", "not valid TOML"),
    ],
)
def test_binary_garbage_is_one_line(tmp_path, body, message):
    p = tmp_path / "model.toml"
    p.write_bytes(body)
    with pytest.raises(ConfigError) as exc:
        load_model(p)
    assert message in str(exc.value) and "\n" not in str(exc.value)


def test_parse_toml_bounds_text_from_recordings():
    # a rig.toml attached to an MCAP can go through the same bounded parser
    with pytest.raises(ConfigError, match=r"rec.mcap \(attached\): arrays/tables nested"):
        parse_toml("x = " + "[" * DEEP + "]" * DEEP, "rec.mcap (attached)")
    assert parse_toml("a = 1", "x") == {"a": 1}


def test_cli_names_a_folder_given_as_model_or_config(tmp_path):
    from typer.testing import CliRunner

    from hsa_cli.cli.app import app

    for opt in ("--model", "--config"):
        r = CliRunner().invoke(app, ["predict", "90", "90", "90", "90", opt, str(tmp_path)])
        assert r.exit_code == 2, r.output
        assert f"{tmp_path} is a folder (expected a TOML file" in r.output
        assert "Traceback" not in r.output
