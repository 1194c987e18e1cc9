"""Unknown sections and keys (issue 16, "one way to validate configs"): a misspelt [geometryy],
[creepp], [noisee] or pulse_min_uss is a one-line ConfigError (exit 2) naming the file, the
dotted key, the keys allowed there and the closest one; every TOML this repository ships and
every model `hsa fit` writes still loads. The sim's own cases are in tests/sim/test_config.py.
"""

from __future__ import annotations

import tomllib

import numpy as np
import pytest
from typer.testing import CliRunner

from hsa_cli.cli.app import app
from hsa_cli.config_check import FREE, VALUE, ConfigReader
from hsa_cli.errors import ConfigError
from hsa_cli.model import (
    MODEL_KEYS,
    RIG_KEYS,
    Model,
    Rig,
    builtin_text,
    load_model,
    load_rig,
    parse_toml,
)
from hsa_cli.recording import read_recording
from hsa_cli.rig_choice import attached_rig
from hsa_cli.sim.config import SIM_KEYS, load_sim_config
from hsa_cli.trajectory import load_trajectory, trajectory_from_dict

from .conftest import REPO
from .test_model import set_key, write
from .test_model_format import full_model

runner = CliRunner()

RIG_TOP = "schema_version, geometry, hsa, servos, maestro, mocap, notes"
SERVO_KEYS = "channel, pulse_at_0deg_us, us_per_deg, pulse_min_us, pulse_max_us"


def _one_line(exc: pytest.ExceptionInfo[ConfigError]) -> str:
    text = str(exc.value)
    assert "\n" not in text
    return text


# ---------------------------------------------------------------------------------------
# Rig


def test_rig_misspelt_section(tmp_path):
    p = write(tmp_path, builtin_text("rig.toml").replace("[geometry]", "[geometryy]"), "rig.toml")
    with pytest.raises(ConfigError) as e:
        load_rig(p)
    assert _one_line(e) == (
        f"{p}: unknown section [geometryy] (expected one of {RIG_TOP}; did you mean [geometry]?)"
    )


def test_rig_misspelt_pulse_window_key(tmp_path):
    # the hardware-safety window: a misspelt key must not leave a default window behind
    text = set_key(builtin_text("rig.toml"), "servos.C", "pulse_max_uss", "1600.0")
    p = write(tmp_path, text, "rig.toml")
    with pytest.raises(ConfigError) as e:
        load_rig(p)
    assert _one_line(e) == (
        f"{p}: unknown key 'servos.C.pulse_max_uss' (expected one of {SERVO_KEYS}; "
        "did you mean 'servos.C.pulse_max_us'?)"
    )


@pytest.mark.parametrize(
    ("old", "new", "message"),
    [
        ("[servos.A]", "[servos.a]", "unknown section [servos.a] (expected one of "
         "theta_min_deg, theta_max_deg, on_interrupt, A, B, C, D; did you mean [servos.A]?)"),
        ("[mocap.base_offset]", "[mocap.base_ofset]", "unknown section [mocap.base_ofset] "
         "(expected one of base_body, platform_body, up_axis, base_offset, platform_offset; "
         "did you mean [mocap.base_offset]?)"),
        ('up_axis = "y"', 'upaxis = "z"', "unknown key 'mocap.upaxis' (expected one of "
         "base_body, platform_body, up_axis, base_offset, platform_offset; did you mean "
         "'mocap.up_axis'?)"),
        ("schema_version = 1", "shema_version = 1", "unknown key 'shema_version' (expected "
         f"one of {RIG_TOP}; did you mean 'schema_version'?)"),
        # nothing close: no guess, the allowed keys only
        ("[maestro]", "[pololu]", f"unknown section [pololu] (expected one of {RIG_TOP})"),
    ],
)  # fmt: skip
def test_rig_other_misspellings(tmp_path, old, new, message):
    text = builtin_text("rig.toml")
    assert old in text
    p = write(tmp_path, text.replace(old, new, 1), "rig.toml")
    with pytest.raises(ConfigError) as e:
        load_rig(p)
    assert _one_line(e) == f"{p}: {message}"


def test_the_first_unknown_key_in_file_order_is_named(tmp_path):
    text = builtin_text("rig.toml").replace("pulse_min_us =", "pulse_min_uss =")  # A..D
    p = write(tmp_path, text, "rig.toml")
    with pytest.raises(ConfigError, match=r"unknown key 'servos\.A\.pulse_min_uss'"):
        load_rig(p)


def test_a_section_given_as_a_value_is_refused():
    data = parse_toml(builtin_text("rig.toml"), "r.toml")
    data["hsa"] = 3
    with pytest.raises(ConfigError) as e:
        Rig.from_dict(data, "r.toml")
    assert _one_line(e) == (
        "r.toml: key 'hsa' = 3, expected a table (with keys alpha0_mm_per_deg, alpha1_mm)"
    )


def test_the_attached_rig_of_a_recording_is_checked_too(tmp_path):
    class Rec:
        path = tmp_path / "run.mcap"
        rig_toml = builtin_text("rig.toml").replace("[geometry]", "[geometryy]")

    with pytest.raises(ConfigError, match=r"run\.mcap \(attached rig\.toml\): unknown section"):
        attached_rig(Rec())  # type: ignore[arg-type]


def test_bad_rig_through_the_cli_is_one_line_exit_2(tmp_path):
    text = set_key(builtin_text("rig.toml"), "servos.A", "pulse_min_uss", "1100.0")
    p = write(tmp_path, text, "rig.toml")
    r = runner.invoke(app, ["predict", "--config", str(p), "10", "10", "10", "10"])
    assert r.exit_code == 2, r.output
    assert r.stderr.strip().splitlines() == [
        f"error: {p}: unknown key 'servos.A.pulse_min_uss' (expected one of {SERVO_KEYS}; "
        "did you mean 'servos.A.pulse_min_us'?)"
    ]


# ---------------------------------------------------------------------------------------
# Model

MODEL_TOP = "geometry, coupling, twist, range, creep, provenance, fit, notes"


def test_model_misspelt_section(tmp_path):
    # without the check, evaluate would run this model without creep
    p = write(tmp_path, builtin_text("model.toml") + "\n[creepp]\ntau_s = 0.3\n")
    with pytest.raises(ConfigError) as e:
        load_model(p)
    assert _one_line(e) == (
        f"{p}: unknown section [creepp] (expected one of {MODEL_TOP}; did you mean [creep]?)"
    )


@pytest.mark.parametrize(
    ("section", "key", "message"),
    [
        ("creep", "tau", "unknown key 'creep.tau' (expected one of tau_s; did you mean "
         "'creep.tau_s'?)"),
        ("coupling", "beta_1_mm", "unknown key 'coupling.beta_1_mm' (expected one of "
         "structure, beta0_mm_per_deg, beta1_mm; did you mean 'coupling.beta1_mm'?)"),
        ("twist", "yaw0", "unknown key 'twist.yaw0' (expected one of yaw_deg_per_deg, "
         "yaw0_deg, tau_scale_deg, length_e_mm, length_c_mm; did you mean 'twist.yaw0_deg'?)"),
        ("range", "theta_min", "unknown key 'range.theta_min' (expected one of "
         "theta_min_deg, theta_max_deg, tau_min_deg, tau_max_deg; did you mean "
         "'range.theta_min_deg'?)"),
        ("geometry", "rigid_ends_mm", "unknown key 'geometry.rigid_ends_mm' (expected one of "
         "hsa_spacing_mm, rigid_end_mm, handedness; did you mean 'geometry.rigid_end_mm'?)"),
    ],
)  # fmt: skip
def test_model_misspelt_key(tmp_path, section, key, message):
    text = full_model().replace(creep_tau_s=0.3).to_toml("fitted")
    p = write(tmp_path, set_key(text, section, key, "1.0"))
    with pytest.raises(ConfigError) as e:
        load_model(p)
    assert _one_line(e) == f"{p}: {message}"


def test_bad_model_through_the_cli_is_one_line_exit_2(tmp_path):
    p = write(tmp_path, builtin_text("model.toml") + "\n[creepp]\ntau_s = 0.3\n")
    r = runner.invoke(app, ["predict", "--model", str(p), "10", "10", "10", "10"])
    assert r.exit_code == 2, r.output
    assert len(r.stderr.strip().splitlines()) == 1 and "unknown section [creepp]" in r.stderr


def test_free_form_sections_keep_anything_and_round_trip(tmp_path):
    m = full_model().replace(
        extra={
            "provenance": {"n_states": 7, "inputs": [{"path": "a.mcap", "any_key": 1}]},
            "fit": {"whatever": {"nested": [1.5, 2.5]}},
            "notes": {"who": "lab", "calibrated": {"on": "2024-05-01", "by": "R."}},
        }
    )
    back = load_model(write(tmp_path, m.to_toml("fitted")))
    assert back.extra == m.extra
    rig = load_rig(write(tmp_path, builtin_text("rig.toml") + '\n[notes]\nx.y = "z"\n', "r.toml"))
    assert rig.text.endswith('x.y = "z"\n')


@pytest.fixture(scope="module")
def fitted_model(tmp_path_factory):
    """A model written by `hsa fit` on the sample sweep, with every section it can write:
    [twist] and [range] (fitted), [creep] (--creep 0.3), [provenance] and [fit]."""
    out = tmp_path_factory.mktemp("fit") / "model.toml"
    sweep = REPO / "recordings" / "sweep_sim.mcap"
    r = runner.invoke(app, ["fit", str(sweep), "--creep", "0.3", "--out", str(out)])
    assert r.exit_code == 0, r.output
    return out


def test_a_model_written_by_hsa_fit_loads(fitted_model, tmp_path):
    data = tomllib.loads(fitted_model.read_text())
    assert set(data) == {"geometry", "coupling", "twist", "range", "creep", "provenance", "fit"}
    m = load_model(fitted_model)
    assert m.has_twist and m.has_range and m.creep_tau_s == 0.3
    assert set(m.extra) == {"provenance", "fit"}
    again = load_model(write(tmp_path, m.to_toml("again")))
    assert again.extra == m.extra and np.array_equal(again.beta0_mm_per_deg, m.beta0_mm_per_deg)


# ---------------------------------------------------------------------------------------
# Trajectory: the same mechanism, keyframes named as before


def test_trajectory_unknown_keys_share_the_mechanism():
    kf = {"theta_deg": [0, 0, 0, 0], "duration_s": 1.0}
    with pytest.raises(ConfigError) as e:
        trajectory_from_dict({"keyframes": [kf]}, "t.toml")
    assert _one_line(e) == (
        "t.toml: unknown key 'keyframes' (expected one of schema_version, name, "
        "description, keyframe; did you mean 'keyframe'?)"
    )
    with pytest.raises(ConfigError) as e:
        trajectory_from_dict({"keyframe": [kf, {**kf, "hold": 2.0}]}, "t.toml")
    assert _one_line(e) == (
        "t.toml: keyframe 2: unknown key 'hold' (expected one of label, theta_deg, time_s, "
        "duration_s, hold_s; did you mean 'hold_s'?)"
    )


# ---------------------------------------------------------------------------------------
# Every TOML shipped loads; the schemas list exactly what the loaders read

SHIPPED = {
    "configs/rig.toml": load_rig,
    "configs/model.toml": load_model,
    "configs/sim.toml": load_sim_config,
    "configs/trajectories/composite.toml": load_trajectory,
    "configs/trajectories/twist.toml": load_trajectory,
    "hsa_cli/data/rig.toml": load_rig,
    "hsa_cli/data/model.toml": load_model,
    "hsa_cli/data/sim.toml": load_sim_config,
    "hsa_cli/data/trajectories/composite.toml": load_trajectory,
    "hsa_cli/data/trajectories/twist.toml": load_trajectory,
    "recordings/rig_sim.toml": load_rig,
    "recordings/sim30.toml": load_sim_config,
}


def test_every_shipped_toml_is_listed():
    found = {
        str(p.relative_to(REPO))
        for folder in ("configs", "hsa_cli/data", "recordings", "tests")
        for p in (REPO / folder).rglob("*.toml")
    }
    assert found == set(SHIPPED)


@pytest.mark.parametrize("rel", sorted(SHIPPED))
def test_every_shipped_toml_loads(rel):
    SHIPPED[rel](REPO / rel)


def test_every_recording_here_carries_a_rig_that_loads():
    paths = sorted((REPO / "recordings").rglob("*.mcap"))
    assert paths
    for path in paths:
        with read_recording(path) as rec:
            assert attached_rig(rec) is not None, path


def _leaves(schema, prefix=""):
    for key, sub in schema.items():
        if sub is VALUE:
            yield prefix + key
        elif sub is not FREE:
            yield from _leaves(sub, f"{prefix}{key}.")


def _keys_read(monkeypatch, load):
    """The dotted keys ``load()`` reads through ConfigReader."""
    seen: set[str] = set()
    real = ConfigReader._get

    def spy(self, key, default=...):
        seen.add(key)
        return real(self, key, default)

    monkeypatch.setattr(ConfigReader, "_get", spy)
    load()
    monkeypatch.undo()
    return seen


def test_the_schemas_are_exactly_what_the_loaders_read(monkeypatch, tmp_path):
    # a key declared but never read would be accepted and ignored: the bug this check is for
    rig = _keys_read(monkeypatch, lambda: load_rig(REPO / "configs" / "rig.toml"))
    assert rig == set(_leaves(RIG_KEYS))
    model_file = write(tmp_path, full_model().replace(creep_tau_s=0.3).to_toml("full"))
    model = _keys_read(monkeypatch, lambda: load_model(model_file))
    assert model == set(_leaves(MODEL_KEYS))
    sim = _keys_read(monkeypatch, lambda: load_sim_config(REPO / "configs" / "sim.toml"))
    assert sim == set(_leaves(SIM_KEYS))


def test_reading_an_undeclared_key_is_a_bug_not_a_default():
    r = ConfigReader({"a": {"b": 1}}, "f.toml", {"a": {"b": VALUE}, "n": FREE})
    assert r.number("a.b") == 1.0 and r.number("n.anything", 2.0) == 2.0
    with pytest.raises(LookupError, match="'a.c' is read but not in the reader's schema"):
        r.number("a.c", 0.0)


def test_model_from_dict_is_checked_like_a_file():
    data = parse_toml(builtin_text("model.toml"), "m")
    data["coupling"]["beta2_mm"] = [1, 2, 3, 4]
    with pytest.raises(ConfigError, match=r"^m: unknown key 'coupling\.beta2_mm'"):
        Model.from_dict(data, "m")
