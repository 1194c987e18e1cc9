"""Sweep-state summaries: eigenvector mean quaternion, spreads, schema conformance."""

from __future__ import annotations

import math

import jsonschema
import numpy as np
import pytest

from hsa_cli.jsonable import jsonable
from hsa_cli.recording import PoseArrays
from hsa_cli.recording.layouts import schema
from hsa_cli.recording.summary import (
    mean_quaternion_xyzw,
    rotation_angles_rad,
    sweep_state_arrays,
    sweep_state_summary,
)


def _quat_about(axis, angle_rad):
    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    return np.concatenate([axis * np.sin(angle_rad / 2), [np.cos(angle_rad / 2)]])


def _poses(pos, quat, valid=None, t0=100.0):
    n = len(pos)
    return PoseArrays(
        t0 + np.arange(n) * 0.01,
        np.arange(n) * 0.01,
        np.arange(n),
        np.asarray(pos, float),
        np.asarray(quat, float),
        np.ones(n, bool) if valid is None else np.asarray(valid, bool),
        np.zeros(n),
    )


def test_mean_quaternion_is_sign_blind():
    rng = np.random.default_rng(1)
    q0 = _quat_about([0.3, -1, 0.2], 0.8)
    qs = np.array([_quat_about([0.3, -1, 0.2], 0.8 + d) for d in rng.normal(0, 0.01, 200)])
    signs = rng.choice([-1.0, 1.0], size=200)
    m = mean_quaternion_xyzw(qs * signs[:, None])
    assert abs(abs(m @ q0) - 1) < 1e-6
    assert np.sign(m @ q0) == np.sign(signs.sum())  # sign follows the majority
    # naive averaging of the sign-mixed samples would be far off
    naive = (qs * signs[:, None]).mean(axis=0)
    assert np.linalg.norm(naive) < 0.5


def test_mean_quaternion_sign_follows_samples():
    q = _quat_about([0, 0, 1], 0.5)
    assert mean_quaternion_xyzw(np.array([-q, -q, -q]))[3] < 0
    assert mean_quaternion_xyzw(np.array([q, q]))[3] > 0
    assert np.isnan(mean_quaternion_xyzw(np.zeros((0, 4)))).all()


def test_rotation_angles():
    q = _quat_about([1, 0, 0], 0.2)
    np.testing.assert_allclose(rotation_angles_rad(np.array([q, -q]), [0, 0, 0, 1]), 0.2)


def test_summary_values_and_schema():
    rng = np.random.default_rng(2)
    n = 50
    pos = np.array([0.01, 0.02, 0.3]) + rng.normal(0, 1e-4, (n, 3))
    qs = np.array([_quat_about([0, 1, 0], 0.1 + e) for e in rng.normal(0, 1e-3, n)])
    valid = np.ones(n, bool)
    valid[:5] = False
    pos[:5] = 99.0  # invalid samples must not enter the mean
    base = _poses(np.zeros((n, 3)), np.tile([0, 0, 0, 1.0], (n, 1)))
    plat = _poses(pos, qs, valid)
    s = sweep_state_summary(
        7,
        [0, 30, 60, 90],
        base,
        plat,
        status="settled",
        attempts=2,
        t_start_s=99.0,
        t_settled_s=99.5,
    )
    jsonschema.validate(jsonable(s), schema("hsa.SweepState"))
    assert s["index"] == 7 and s["attempts"] == 2 and s["n_samples"] == n
    assert s["t_start_s"] == 99.0 and s["t_end_s"] == pytest.approx(100 + (n - 1) * 0.01)
    np.testing.assert_allclose(s["platform"]["position_m"], pos[5:].mean(axis=0))
    np.testing.assert_allclose(s["platform"]["position_sd_m"], pos[5:].std(axis=0, ddof=1))
    assert s["platform"]["valid_fraction"] == pytest.approx(0.9)
    assert s["platform"]["rotation_sd_rad"] == pytest.approx(1e-3, rel=0.3)
    assert abs(np.array(s["platform"]["quat_xyzw"]) @ _quat_about([0, 1, 0], 0.1)) > 0.99999
    assert s["base"]["rotation_sd_rad"] == 0.0


def test_summary_with_no_valid_samples():
    n = 3
    bad = _poses(np.zeros((n, 3)), np.tile([0, 0, 0, 1.0], (n, 1)), np.zeros(n, bool))
    s = sweep_state_summary(1, [0] * 4, bad, bad, status="bad", reason="lost tracking")
    assert s["platform"]["valid_fraction"] == 0.0
    assert all(math.isnan(v) for v in s["platform"]["position_m"])
    jsonschema.validate(jsonable(s), schema("hsa.SweepState"))
    with pytest.raises(ValueError, match="status"):
        sweep_state_summary(1, [0] * 4, bad, bad, status="ok")


def test_sweep_state_arrays():
    n = 4
    b = _poses(np.ones((n, 3)), np.tile([0, 0, 0, 1.0], (n, 1)))
    states = [jsonable(sweep_state_summary(i, [i, 0, 0, 0], b, b)) for i in range(3)]
    a = sweep_state_arrays(states)
    assert a["theta_deg"].shape == (3, 4) and a["platform_position_m"].shape == (3, 3)
    np.testing.assert_array_equal(a["index"], [0, 1, 2])
    np.testing.assert_allclose(a["base_position_m"], 1.0)
