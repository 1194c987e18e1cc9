"""Kinematics beyond the paper: handedness, swing-twist yaw, yaw-aware forward kinematics,
rigid ends, the twist law and its inverse (docs/kinematics.md, "Twist")."""

from __future__ import annotations

import math

import numpy as np
import pytest

from hsa_cli import kinematics as k
from hsa_cli import solving as ik
from hsa_cli.model import Model, load_model

D_MM = 43.68 / math.sqrt(2)


@pytest.fixture(scope="module")
def model() -> Model:
    return load_model()


def random_arcs_yaw(n: int, seed: int, kappa_max: float = 0.008, yaw_max: float = 1.05):
    rng = np.random.default_rng(seed)
    kappa = rng.uniform(0, kappa_max, n)
    kappa[:5] = 0.0  # straight platforms too
    yaw = rng.uniform(-yaw_max, yaw_max, n)
    yaw[5:10] = 0.0
    return kappa, rng.uniform(-np.pi, np.pi, n), rng.uniform(100, 160, n), yaw


def explicit_chords(kappa, phi, s, yaw, d_mm, rigid_end_mm=0.0):
    """Corner-to-corner chords written from the vectors, as the issue defines them."""
    p = k.position_from_arc(kappa, phi, s)
    R = k.rotation_from_arc(kappa, phi, s) @ k.rotation_about_z(yaw)
    c = k.corner_points_mm(d_mm)
    tops = p[:, None, :] + np.einsum("nij,kj->nki", R, c)
    return np.linalg.norm(tops - c[None], axis=2), p, R


# -- the exact reduction to the paper's model --------------------------------------------


def test_zero_twist_law_is_the_paper_model_bit_for_bit(model):
    """psi = 0 and a = 0: predict_twist gives predict's arrays BITWISE (np.array_equal),
    and its rotation is rotation_from_arc bitwise."""
    rng = np.random.default_rng(1)
    theta = rng.uniform(0, 180, (k.YAW_BLOCK + 1234, 4))  # more than one block
    theta[:3] = [[0, 0, 0, 0], [90, 90, 90, 90], [180, 0, 0, 0]]
    pr = k.predict(theta, model)
    pe = k.predict_twist(theta, model, k.TwistLaw())
    for name in ("lengths_mm", "kappa_per_mm", "phi_rad", "s_mm", "position_mm", "alpha_rad"):
        assert np.array_equal(getattr(pe, name), getattr(pr, name)), name
    assert np.array_equal(pe.rotation, k.rotation_from_arc(pr.kappa_per_mm, pr.phi_rad, pr.s_mm))
    assert np.array_equal(pe.yaw_rad, np.zeros(len(theta)))
    # the same through pose_from_lengths_yaw directly, with a mixed block (some psi = 0)
    psi = np.where(np.arange(len(theta)) % 2 == 0, 0.0, 0.3)
    mixed = k.pose_from_lengths_yaw(pr.lengths_mm, psi, model.d_mm)
    even = slice(0, None, 2)
    assert np.array_equal(mixed.position_mm[even], pr.position_mm[even])
    assert np.array_equal(mixed.kappa_per_mm[even], pr.kappa_per_mm[even])


def test_yaw_continuous_at_zero(model):
    rng = np.random.default_rng(2)
    L = k.lengths_from_angles(rng.uniform(0, 180, (500, 4)), model.beta0_mm_per_deg, model.beta1_mm)
    at0 = k.pose_from_lengths_yaw(L, 0.0, model.d_mm)
    near = k.pose_from_lengths_yaw(L, 1e-9, model.d_mm)
    assert np.max(np.abs(near.position_mm - at0.position_mm)) < 1e-7


def test_least_squares_estimator_differs_from_the_paper_on_inconsistent_lengths(model):
    """Why 'paper' is the default: the literal chord least squares is not the paper's closed
    form for lengths no arc fits (lA + lC != lB + lD), even at psi = 0."""
    L = np.array([[130.0, 122.0, 122.0, 122.0]])  # pairs unbalanced by 8 mm
    paper = k.pose_from_lengths_yaw(L, 0.0, D_MM)
    lsq = k.pose_from_lengths_yaw(L, 0.0, D_MM, estimator="least_squares")
    assert np.array_equal(paper.position_mm, k.position_from_lengths(L, D_MM))
    assert np.linalg.norm(lsq.position_mm - paper.position_mm) > 0.05

    # ... and it really is the least-squares minimiser: its chords fit L better
    def sse(pe):
        ch = k.lengths_from_arc_yaw(pe.kappa_per_mm, pe.phi_rad, pe.s_mm, 0.0, D_MM)
        return float(np.sum((ch - L) ** 2))

    assert sse(lsq) < sse(paper)


# -- swing-twist yaw ----------------------------------------------------------------------


def test_yaw_recovered_by_swing_twist():
    rng = np.random.default_rng(3)
    n = 20_000
    yaw = rng.uniform(-np.pi, np.pi, n)
    yaw[:4] = [0.0, np.pi, -np.pi / 2, 3.0]
    # swing: any rotation about a horizontal axis, up to 100 deg
    ax = rng.uniform(-np.pi, np.pi, n)
    ang = rng.uniform(0, math.radians(100), n)
    q = np.stack(
        [np.cos(ax) * np.sin(ang / 2), np.sin(ax) * np.sin(ang / 2), np.zeros(n), np.cos(ang / 2)],
        axis=1,
    )
    R = k.matrix_from_quat(q) @ k.rotation_about_z(yaw)
    got = k.yaw_from_rotation(R)
    assert np.max(np.abs(k.wrap_angle_rad(got - yaw))) < 1e-12
    assert np.all((got > -np.pi) & (got <= np.pi))
    # the textbook form: 2 atan2(z, w) of the quaternion
    qq = k.quat_from_matrix(R)
    assert np.max(np.abs(k.wrap_angle_rad(got - 2 * np.arctan2(qq[:, 2], qq[:, 3])))) < 1e-9
    # a pure bend has no yaw, whatever its direction
    kappa, phi, s, _ = random_arcs_yaw(1000, 4)
    assert np.max(np.abs(k.yaw_from_rotation(k.rotation_from_arc(kappa, phi, s)))) < 1e-15
    assert k.yaw_from_rotation(np.eye(3)).shape == (1,)


def test_observed_yaw_from_poses():
    kappa, phi, s, yaw = random_arcs_yaw(500, 5)
    p = k.position_from_arc(kappa, phi, s)
    R = k.rotation_from_arc_yaw(kappa, phi, s, yaw)
    obs = k.observed_from_poses(
        np.zeros((500, 3)), np.tile([0, 0, 0, 1.0], (500, 1)), p, k.quat_from_matrix(R), D_MM
    )
    assert np.max(np.abs(obs.yaw_rad - yaw)) < 1e-12
    assert np.max(np.abs(obs.lengths_mm - k.lengths_from_arc_yaw(kappa, phi, s, yaw, D_MM))) < 1e-9


# -- yawed chords and the yaw-aware forward kinematics ------------------------------------


def test_yawed_chord_formula_matches_the_vectors():
    kappa, phi, s, yaw = random_arcs_yaw(5000, 6)
    explicit, _, _ = explicit_chords(kappa, phi, s, yaw, D_MM)
    assert np.max(np.abs(k.lengths_from_arc_yaw(kappa, phi, s, yaw, D_MM) - explicit)) < 1e-10
    # psi = 0 is the paper's exact chords
    assert (
        np.max(
            np.abs(
                k.lengths_from_arc_yaw(kappa, phi, s, 0.0, D_MM)
                - k.lengths_from_arc(kappa, phi, s, D_MM)
            )
        )
        < 1e-12
    )
    # yaw lengthens every chord of a straight platform by the same amount
    L = k.lengths_from_arc_yaw([0.0], [0.0], [122.0], [0.5], D_MM)[0]
    assert np.allclose(L, math.hypot(122.0, 2 * D_MM * math.sin(0.25)), atol=1e-12)


@pytest.mark.parametrize("estimator", k.ESTIMATORS)
def test_forward_kinematics_recovers_the_arc_to_1e9(estimator):
    kappa, phi, s, yaw = random_arcs_yaw(40_000, 7)
    L, p, R = explicit_chords(kappa, phi, s, yaw, D_MM)
    pe = k.pose_from_lengths_yaw(L, yaw, D_MM, estimator=estimator)
    assert np.max(np.abs(pe.kappa_per_mm - kappa)) < 1e-12
    assert np.max(np.abs(pe.s_mm - s)) < 1e-9
    bent = kappa * s > 1e-6
    assert np.max(np.abs(k.wrap_angle_rad(pe.phi_rad - phi)[bent])) < 1e-9
    assert np.max(np.abs(pe.position_mm - p)) < 1e-9
    assert np.max(np.abs(pe.rotation - R)) < 1e-12
    # and the paper's closed form, ignoring the yaw, does not
    naive = k.position_from_lengths(L, D_MM)
    assert np.max(np.abs(naive - p)) > 1.0


def test_paper_estimator_is_the_twist_corrected_closed_form(model):
    """For inconsistent lengths (any linear model's), the 'paper' answer x satisfies
    x = P(L - (chord_psi(x) - chord_0(x))): the closed form of the yaw-corrected lengths."""
    rng = np.random.default_rng(8)
    theta = rng.uniform(0, 180, (2000, 4))
    L = k.lengths_from_angles(theta, model.beta0_mm_per_deg, model.beta1_mm)
    yaw = np.deg2rad(0.14 * k.twist_sum_deg(theta))
    pe = k.pose_from_lengths_yaw(L, yaw, model.d_mm, rotation=False)
    delta = k.lengths_from_arc_yaw(
        pe.kappa_per_mm, pe.phi_rad, pe.s_mm, yaw, model.d_mm
    ) - k.lengths_from_arc(pe.kappa_per_mm, pe.phi_rad, pe.s_mm, model.d_mm)
    kap, phi, s = k.arc_from_lengths(L - delta, model.d_mm)
    assert np.max(np.abs(s - pe.s_mm)) < 1e-9 and np.max(np.abs(kap - pe.kappa_per_mm)) < 1e-12
    assert np.max(np.abs(delta)) > 1.0  # the twist mattered


def test_shapes_and_refusals():
    L = np.full(4, 122.0)
    pe = k.pose_from_lengths_yaw(L, 0.2, D_MM)
    assert pe.position_mm.shape == (1, 3) and pe.rotation.shape == (1, 3, 3)
    assert pe.yaw_rad.shape == (1,) and pe.kappa_per_mm.shape == (1,)
    n = k.YAW_BLOCK * 2 + 17
    kappa, phi, s, yaw = random_arcs_yaw(n, 9)
    Lb = k.lengths_from_arc_yaw(kappa, phi, s, yaw, D_MM)
    assert Lb.shape == (n, 4)
    whole = k.pose_from_lengths_yaw(Lb, yaw, D_MM, rotation=False)
    assert whole.rotation is None and whole.position_mm.shape == (n, 3)
    part = k.pose_from_lengths_yaw(Lb[-17:], yaw[-17:], D_MM, rotation=False)
    assert np.allclose(part.position_mm, whole.position_mm[-17:], atol=1e-12)
    kap, phi2, s2 = k.arc_from_lengths_yaw(Lb, yaw, D_MM)
    assert kap.shape == phi2.shape == s2.shape == (n,)
    assert k.twist_sum_deg([10, 20, 30, 40]).shape == (1,)
    assert k.rotation_about_z([0.1, 0.2]).shape == (2, 3, 3)
    with pytest.raises(ValueError, match="lengths_mm"):
        k.pose_from_lengths_yaw(np.ones((3, 5)), 0.0, D_MM)
    with pytest.raises(ValueError, match="estimator"):
        k.pose_from_lengths_yaw(L, 0.0, D_MM, estimator="magic")
    with pytest.raises(ValueError, match="rigid_end_mm"):
        k.pose_from_lengths_yaw(L, 0.0, D_MM, rigid_end_mm=-1.0)
    with pytest.raises(ValueError, match="handedness"):
        k.twist_sum_deg(np.zeros((2, 4)), np.ones(3))


# -- handedness and tau -------------------------------------------------------------------


def test_handedness_and_twist_sum():
    assert np.array_equal(
        k.handedness_signs(["right", "left", "right", "left"]), k.HANDEDNESS_SIGNS
    )
    assert np.array_equal(k.handedness_signs([-1, 1, -1, 1]), -k.HANDEDNESS_SIGNS)
    for bad in (["right", "left", "up", "left"], ["right"] * 3, "right", [True] * 4):
        with pytest.raises(ValueError, match="handedness"):
            k.handedness_signs(bad)
    theta = np.array(
        [[180, 0, 180, 0], [0, 180, 0, 180], [90, 90, 90, 90], [0, 90, 180, 90]], float
    )
    assert np.array_equal(k.twist_sum_deg(theta), [360.0, -360.0, 0.0, 0.0])
    # over the servo box the diagonal pairs in opposite senses are the extremes of |tau|
    axis = np.linspace(0, 180, 7)
    grid = np.array(np.meshgrid(axis, axis, axis, axis, indexing="ij")).reshape(4, -1).T
    tau = k.twist_sum_deg(grid)
    assert np.array_equal(grid[np.argmax(tau)], [180, 0, 180, 0])
    assert np.array_equal(grid[np.argmin(tau)], [0, 180, 0, 180])


# -- rigid ends ---------------------------------------------------------------------------


def test_rigid_end_chord_identity():
    """The chord between the base corner raised by a and the platform corner lowered by a
    is the arc's (yawed) chord, whatever a; the platform centre is a e_z + p_arc + a n."""
    kappa, phi, s, yaw = random_arcs_yaw(3000, 10)
    a = 9.5
    chords, p_arc, R = explicit_chords(kappa, phi, s, yaw, D_MM)
    t = k.position_with_rigid_ends(p_arc, R, a)
    n = R[:, :, 2]
    assert np.allclose(t, p_arc + a * n + [0, 0, a], atol=1e-12)
    c = k.corner_points_mm(D_MM)
    raised = c[None] + [0, 0, a]
    lowered = t[:, None, :] + np.einsum("nij,kj->nki", R, c) - a * n[:, None, :]
    assert np.max(np.abs(np.linalg.norm(lowered - raised, axis=2) - chords)) < 1e-10
    obs = k.observed_from_relative(R, t, D_MM, rigid_end_mm=a)
    assert np.max(np.abs(obs.lengths_mm - chords)) < 1e-10
    assert np.max(np.abs(k.arc_position_from_pose(R, t, a) - p_arc)) < 1e-12
    # the corner-to-corner distances (a = 0) are longer: the ends add length and, bent,
    # the rigid segments carry the corners apart
    full = k.observed_from_relative(R, t, D_MM).lengths_mm
    assert np.all(full > chords)
    # forward kinematics with the rigid ends puts the platform back where it was
    pe = k.pose_from_lengths_yaw(obs.lengths_mm, obs.yaw_rad, D_MM, rigid_end_mm=a)
    assert np.max(np.abs(pe.position_mm - t)) < 1e-9
    # and a = 0 is the old observation bit for bit
    R0 = k.rotation_from_arc(kappa, phi, s)
    old = k.observed_from_relative(R0, p_arc, D_MM)
    assert np.array_equal(old.lengths_mm, k.observed_from_relative(R0, p_arc, D_MM, 0.0).lengths_mm)


# -- the twist law and the inverse ------------------------------------------------------

LAW = k.TwistLaw(
    yaw_deg_per_deg=0.13,
    yaw0_deg=0.8,
    e_mm=(0.3, -0.2, 0.25, -0.1),
    c_mm=(1.2, 1.0, 1.1, 0.9),
    rigid_end_mm=6.0,
)


def test_twist_law_forward(model):
    theta = np.array([[180.0, 0.0, 180.0, 0.0], [90.0, 90.0, 90.0, 90.0]])
    pe = k.predict_twist(theta, model, LAW)
    assert pe.yaw_rad == pytest.approx(np.deg2rad([0.13 * 360 + 0.8, 0.8]))
    L0 = k.lengths_from_angles(theta, model.beta0_mm_per_deg, model.beta1_mm)
    assert pe.lengths_mm[0] == pytest.approx(L0[0] + np.array(LAW.e_mm) + np.array(LAW.c_mm))
    assert np.array_equal(pe.lengths_mm[1], L0[1])  # tau = 0: no twist terms
    assert k.yaw_from_rotation(pe.rotation) == pytest.approx(pe.yaw_rad, abs=1e-12)


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_solve_predict_round_trip_with_twist(seed):
    rng = np.random.default_rng(seed)
    beta0 = 0.11 * np.eye(4) + rng.uniform(-0.03, 0.03, (4, 4))
    m = Model(43.68, beta0, np.full(4, 120.0) + rng.uniform(-1, 1, 4))
    theta = rng.uniform(25, 155, 4)
    pe = k.predict_twist(theta, m, LAW)
    sol = ik.angles_from_pose_twist(pe.position_mm[0], pe.yaw_rad[0], m, LAW, 0, 180)
    assert sol.reachable, sol
    assert np.allclose(sol.theta_deg, theta, atol=1e-5)
    again = k.predict_twist(sol.theta_deg, m, LAW)
    assert np.allclose(again.position_mm, pe.position_mm, atol=1e-6)
    assert abs(again.yaw_rad[0] - pe.yaw_rad[0]) < 1e-8
    # the same target given as a pointing, a height and a yaw
    p = ik.position_from_pointing(
        pe.alpha_rad[0], pe.phi_rad[0], pe.position_mm[0, 2], LAW.rigid_end_mm
    )
    assert np.allclose(p, pe.position_mm[0], atol=1e-9)


def test_unreachable_pose_gives_the_closest(model):
    law = k.TwistLaw(yaw_deg_per_deg=0.1)
    sol = ik.angles_from_pose_twist([0.0, 0.0, 135.0], math.radians(80), model, law, 0, 180)
    assert not sol.reachable
    assert np.all((sol.theta_deg >= 0) & (sol.theta_deg <= 180))
    assert abs(sol.yaw_error_rad) > math.radians(40)  # |psi| <= 36 deg in the servo box


def test_predict_twist_without_rotation(model):
    """rotation=False: no (N, 3, 3) rotations, every other array the same bits."""
    theta = np.random.default_rng(5).uniform(0, 180, (300, 4))
    full = k.predict_twist(theta, model, LAW)
    lean = k.predict_twist(theta, model, LAW, rotation=False)
    assert lean.rotation is None and full.rotation is not None
    for name in (
        "lengths_mm",
        "yaw_rad",
        "kappa_per_mm",
        "phi_rad",
        "s_mm",
        "alpha_rad",
        "position_mm",
    ):
        assert np.array_equal(getattr(lean, name), getattr(full, name)), name
