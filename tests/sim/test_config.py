"""sim.toml (hsa_cli/sim/config.py): unknown sections and keys are one-line ConfigErrors,
checked by the same mechanism as rig and model files (config_check.check_keys)."""

from __future__ import annotations

from dataclasses import fields

import numpy as np
import pytest
from typer.testing import CliRunner

from hsa_cli.cli.app import app
from hsa_cli.errors import ConfigError
from hsa_cli.model import builtin_text
from hsa_cli.sim.config import load_sim_config

from ..test_model import set_key, write

SIM_TOP = "schema_version, seed, geometry, hsa, platform, servo, mocap, physics, notes"
MOCAP_KEYS = (
    "rate_hz, latency_s, position_noise_mm, rotation_noise_deg, mean_error_mm, "
    "frame_drop_rate, untracked_fraction, untracked_mean_frames, frames, base_position_m, "
    "base_yaw_deg, base_tilt_deg, base_markers_centroid_mm, platform_markers_centroid_mm"
)


def test_misspelt_section(tmp_path):
    p = write(tmp_path, builtin_text("sim.toml") + "\n[noisee]\nposition_mm = 0.1\n", "sim.toml")
    with pytest.raises(ConfigError) as e:
        load_sim_config(p)
    assert str(e.value) == f"{p}: unknown section [noisee] (expected one of {SIM_TOP})"
    p = write(tmp_path, builtin_text("sim.toml").replace("[physics]", "[physic]"), "sim.toml")
    with pytest.raises(ConfigError, match=r"unknown section \[physic\] .*did you mean \[physics\]"):
        load_sim_config(p)


def test_misspelt_key(tmp_path):
    text = builtin_text("sim.toml").replace("position_noise_mm =", "position_noise_m =")
    p = write(tmp_path, text, "sim.toml")
    with pytest.raises(ConfigError) as e:
        load_sim_config(p)
    assert str(e.value) == (
        f"{p}: unknown key 'mocap.position_noise_m' (expected one of {MOCAP_KEYS}; "
        "did you mean 'mocap.position_noise_mm'?)"
    )


def test_misspelt_key_through_the_cli_is_one_line_exit_2(tmp_path):
    p = write(tmp_path, set_key(builtin_text("sim.toml"), "hsa", "creep_time_const_s", "0.3"))
    r = CliRunner().invoke(app, ["sim", "serve", "--sim-config", str(p), "--duration", "0.1"])
    assert r.exit_code == 2, r.output
    assert r.stderr.strip().splitlines() == [
        f"error: {p}: unknown key 'hsa.creep_time_const_s' (expected one of rest_length_mm, "
        "rest_length_sd_mm, slope_mm_per_deg, slope_rel_sd, offset_mm, offset_sd_mm, "
        "stiffness_n_per_mm, stiffness_rel_sd, stiffness_gain, bending_stiffness_n_mm2, "
        "twist_deg_per_mm, yaw_stretches_hsas, rigid_end_mm, length_bow_mm, "
        "creep_time_constant_s, hysteresis_mm; did you mean 'hsa.creep_time_constant_s'?)"
    ]


def test_notes_are_free_form(tmp_path):
    text = builtin_text("sim.toml") + '\n[notes]\nwhy = "seed 3 drifts"\nrun.a = [1, 2]\n'
    cfg, plain = load_sim_config(write(tmp_path, text, "sim.toml")), load_sim_config(None)
    for f in fields(cfg):  # the notes change nothing
        if f.name != "source":
            assert np.array_equal(getattr(cfg, f.name), getattr(plain, f.name)), f.name


def test_configs_compare_and_hash_by_identity():
    # the default dataclass == compared array fields and raised ValueError ("truth value of
    # an array ... is ambiguous"); a config in a set or dict raised TypeError
    a, b = load_sim_config(None), load_sim_config(None)
    assert a == a and a != b
    assert len({a, b}) == 2
