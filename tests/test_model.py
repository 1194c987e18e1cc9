"""Rig and model files: defaults, lookup order, and one clear error per kind of bad input."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from hsa_cli.errors import ConfigError
from hsa_cli.model import Model, builtin_text, load_model, load_rig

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
    text = builtin_text("model.toml").replace("122.119, 122.119, 122.119, 122.119",
                                              "130.0, 130.0, 130.0, 130.0")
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
    text = "[geometry]\nhsa_spacing_mm = 43.68\n[coupling]\n" + coupling + \
        "\nbeta1_mm = [122.0, 122.0, 122.0, 122.0]\n"
    p = write(tmp_path, text)
    with pytest.raises(ConfigError) as exc:
        load_model(p)
    assert str(p) in str(exc.value) and message in str(exc.value)
    assert "\n" not in str(exc.value)


def test_bad_model_values(tmp_path):
    good = builtin_text("model.toml")
    for old, new, message in [
        ("hsa_spacing_mm = 43.68", "hsa_spacing_mm = -1", "expected a positive number"),
        ("hsa_spacing_mm = 43.68", "hsa_spacing_mm = \"wide\"", "expected a number"),
        ("beta1_mm = [122.119, 122.119, 122.119, 122.119]", "beta1_mm = [1, 2, 3]",
         "expected 4 numbers"),
        ("beta1_mm = [122.119, 122.119, 122.119, 122.119]", "beta1_mm = [1, 2, 3, -4]",
         "expected positive lengths"),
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
        ("theta_max_deg = 180.0", "theta_max_deg = -5.0", "must exceed"),
        ("on_interrupt = \"hold\"", "on_interrupt = \"panic\"", "expected one of hold, home"),
        ("quat_xyzw = [0.0, 0.0, 0.0, 1.0]", "quat_xyzw = [0.0, 0.0, 0.0, 2.0]",
         "unit quaternion"),
        ("crc = false", "crc = 1", "expected true or false"),
    ]
    for old, new, message in cases:
        assert old in good, old
        p = write(tmp_path, good.replace(old, new, 1), "rig.toml")
        with pytest.raises(ConfigError, match=message):
            load_rig(p)


def test_model_toml_round_trip(tmp_path):
    m = Model(43.68, np.arange(16.0).reshape(4, 4) / 100, np.array([120.0, 121, 122, 123]),
              {"provenance": {"structure": "full", "n_states": 2401}})
    p = write(tmp_path, m.to_toml("a fitted model"))
    back = load_model(p)
    assert np.array_equal(back.beta0_mm_per_deg, m.beta0_mm_per_deg)
    assert np.array_equal(back.beta1_mm, m.beta1_mm)
    assert back.extra["provenance"]["n_states"] == 2401
    assert p.read_text().startswith("# a fitted model")
