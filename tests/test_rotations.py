"""hsa_cli.rotations: the one home of quaternion maths (xyzw), batched and scalar forms."""

from __future__ import annotations

import math

import numpy as np
import pytest

from hsa_cli import fitting, kinematics
from hsa_cli import rotations as r


def unit_quats(n: int, seed: int) -> np.ndarray:
    q = np.random.default_rng(seed).normal(size=(n, 4))
    return q / np.linalg.norm(q, axis=1, keepdims=True)


def test_matrix_quat_round_trip_and_both_matrix_paths_agree():
    q = unit_quats(500, 1)
    R = r.matrix_from_quat(q)  # scipy path
    np.testing.assert_allclose(R, r._matrix_from_quat_numpy(q), atol=1e-15)
    np.testing.assert_allclose(
        R @ np.swapaxes(R, 1, 2), np.broadcast_to(np.eye(3), R.shape), atol=1e-14
    )
    back = r.quat_from_matrix(R)
    assert np.all(back[:, 3] >= 0)
    np.testing.assert_allclose(np.abs(np.sum(back * q, axis=1)), 1.0, atol=1e-12)
    # not normalised input is normalised; one (4,) quaternion broadcasts to (1, 3, 3)
    np.testing.assert_allclose(r.matrix_from_quat(3.0 * q[0]), R[:1], atol=1e-15)
    with pytest.raises(ValueError, match=r"\(N, 4\)"):
        r.matrix_from_quat(np.zeros((2, 3)))


def test_bad_quaternions_give_nan_rows_not_an_exception():
    q = np.array([[0.0, 0.0, 0.0, 1.0], [0.0, 0.0, 0.0, 0.0], [np.nan, 0.0, 0.0, 1.0]])
    with np.errstate(invalid="ignore"):
        R = r.matrix_from_quat(q)
    np.testing.assert_array_equal(R[0], np.eye(3))
    assert np.isnan(R[1]).all() and np.isnan(R[2]).all()
    assert r.matrix_from_quat(np.zeros((0, 4))).shape == (0, 3, 3)


def test_mean_sign_rule_is_the_majority_everywhere():
    """One convention: the mean agrees in sign with most samples (w >= 0 only on a tie).
    Near w = 0 the old fitting rule (always w >= 0) flipped it away from the data."""
    ang = 3.0  # rad: w = cos(1.5) ~ 0.07 > 0 for the +q representative
    q = np.array([0.0, math.sin(ang / 2), 0.0, math.cos(ang / 2)])
    samples = np.array([-q, -q, -q])  # stored with w < 0, as a mocap stream may do
    m = r.mean_quat_xyzw(samples)
    assert np.sum(samples @ m) > 0 and m[3] < 0
    assert fitting.mean_quat_xyzw is r.mean_quat_xyzw  # fit --raw uses the same rule
    np.testing.assert_allclose(r.mean_quat_xyzw(np.array([q, -q, q])), q, atol=1e-12)
    assert np.isnan(r.mean_quat_xyzw(np.zeros((0, 4)))).all()


def test_products_rotations_and_relative_rotvecs():
    p, q = unit_quats(50, 2), unit_quats(50, 3)
    pq = r.quat_multiply(p, q)
    np.testing.assert_allclose(
        r.matrix_from_quat(pq), r.matrix_from_quat(p) @ r.matrix_from_quat(q), atol=1e-14
    )
    np.testing.assert_allclose(pq[7], r.quat_mul(p[7], q[7]), atol=1e-15)
    v = (0.3, -1.0, 2.0)
    np.testing.assert_allclose(r.quat_rotate(p[0], v), r.matrix_from_quat(p[0])[0] @ v, atol=1e-14)
    np.testing.assert_allclose(r.quat_multiply(p, r.quat_conjugate(p))[:, 3], 1.0)
    assert r.quat_conj(tuple(p[0])) == pytest.approx(r.quat_conjugate(p[0]))
    rv = r.rotvec_relative(p[0], q)
    np.testing.assert_allclose(rv[4], r.rotvec_relative_one(p[0], q[4]), atol=1e-14)
    np.testing.assert_allclose(
        np.linalg.norm(rv, axis=1), r.rotation_angle_rad(q, p[0]), atol=1e-12
    )
    np.testing.assert_allclose(
        r.rotation_about_z([math.pi / 2])[0] @ [1, 0, 0], [0, 1, 0], atol=1e-15
    )


def test_kinematics_and_twin_use_the_one_module():
    from hsa_cli.sim import twin

    assert kinematics.matrix_from_quat is r.matrix_from_quat
    assert kinematics.quat_from_matrix is r.quat_from_matrix
    assert kinematics.rotation_about_z is r.rotation_about_z
    assert twin.quat_mul is r.quat_mul and twin.quat_rotate is r.quat_rotate
