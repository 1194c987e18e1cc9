"""One window-mean pose for the sweep summaries and hsa fit --raw (hsa_cli.pose_window)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from hsa_cli import fitting, pose_window
from hsa_cli.recording import PoseArrays
from hsa_cli.recording.summary import body_summary


def _samples(n=40, seed=3):
    rng = np.random.default_rng(seed)
    t = 10.0 + 0.01 * np.arange(n)
    pos = np.array([0.01, -0.02, 0.15]) + rng.normal(0, 1e-4, (n, 3))
    ang = 0.2 + rng.normal(0, 1e-3, n)
    quat = np.column_stack([np.sin(ang / 2), np.zeros(n), np.zeros(n), np.cos(ang / 2)])
    quat[::7] *= -1.0  # the same rotations, the other sign
    valid = np.ones(n, bool)
    valid[3] = False
    pos[3] = 9.0  # untracked: must not count
    pos[5, 1] = np.nan  # not finite: must not count
    quat[8] = 0.0  # tracked, finite, but no rotation (a lost body reported as zeros)
    return t, pos, quat, valid


def test_a_tracked_zero_quaternion_is_left_out_not_an_error():
    t, pos, quat, valid = _samples()
    w = fitting.window_pose(t, pos, quat, valid, t[0], t[-1])  # LinAlgError before
    assert w.n_valid == len(t) - 3 and w.n_samples == len(t)
    ok = np.ones(len(t), bool)
    ok[[3, 5, 8]] = False
    np.testing.assert_array_equal(pose_window.valid_samples(pos, quat, valid), ok)
    np.testing.assert_allclose(w.position_m, pos[ok].mean(axis=0), rtol=0, atol=1e-15)
    assert abs(abs(w.quat_xyzw @ [math.sin(0.1), 0, 0, math.cos(0.1)]) - 1) < 1e-6
    assert w.quat_xyzw[3] > 0  # the majority's sign


def test_fit_raw_and_the_sweep_summary_average_alike():
    t, pos, quat, valid = _samples()
    inside = (t >= t[10]) & (t <= t[30])
    w = fitting.window_pose(t, pos, quat, valid, t[10], t[30])
    pose = PoseArrays(
        t[inside],
        t[inside] - 10.0,
        np.arange(inside.sum()),
        pos[inside],
        quat[inside],
        valid[inside],
        np.zeros(inside.sum()),
    )
    s = body_summary(pose)
    assert s["position_m"] == w.position_m.tolist()
    assert s["quat_xyzw"] == w.quat_xyzw.tolist()
    assert s["position_sd_m"] == w.position_sd_m.tolist()
    assert s["rotation_sd_rad"] == w.rotation_sd_rad
    assert s["valid_fraction"] == w.valid_fraction == w.n_valid / 21


def test_empty_and_all_invalid_windows():
    t, pos, quat, valid = _samples()
    empty = fitting.window_pose(t, pos, quat, valid, 100.0, 200.0)
    assert empty.n_valid == 0 and empty.n_samples == 0 and math.isnan(empty.valid_fraction)
    assert np.isnan(empty.position_m).all() and np.isnan(empty.quat_xyzw).all()
    none = pose_window.mean_pose(pos[:4], np.zeros((4, 4)), valid[:4])
    assert none.n_valid == 0 and none.valid_fraction == 0.0
    assert np.isnan(none.position_sd_m).all() and math.isnan(none.rotation_sd_rad)
    one = pose_window.mean_pose(pos[:1], quat[:1], valid[:1])
    assert one.n_valid == 1 and one.position_sd_m.tolist() == [0.0, 0.0, 0.0]
    assert one.rotation_sd_rad == pytest.approx(0.0, abs=1e-7)
