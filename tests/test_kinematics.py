"""Kinematics: seeded round trips, kappa -> 0 limits, hypothesis properties, hand values."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hsa_cli import kinematics as k
from hsa_cli import solving as ik
from hsa_cli.model import Model, Offset, load_model

D_MM = 43.68 / math.sqrt(2)


@pytest.fixture
def model() -> Model:
    return load_model()


def random_arcs(n: int, seed: int, kappa_max: float = 0.006):
    rng = np.random.default_rng(seed)
    return (rng.uniform(0, kappa_max, n), rng.uniform(-np.pi, np.pi, n), rng.uniform(100, 160, n))


def test_round_trip_arc_chords_arc_seeded():
    kappa, phi, s = random_arcs(10_000, seed=1)
    lengths = k.lengths_from_arc(kappa, phi, s, D_MM)
    k2, p2, s2 = k.arc_from_lengths(lengths, D_MM)
    assert np.max(np.abs(k2 - kappa)) < 1e-9
    assert np.max(np.abs(s2 - s)) < 1e-9
    bent = kappa > 1e-6
    assert np.max(np.abs(k.wrap_angle_rad(p2 - phi)[bent])) < 1e-9


def test_round_trip_position_arc_seeded():
    kappa, phi, s = random_arcs(10_000, seed=2)
    pos = k.position_from_arc(kappa, phi, s)
    k2, p2, s2 = k.arc_from_position(pos)
    assert np.allclose(k2, kappa, atol=1e-9) and np.allclose(s2, s, atol=1e-9)
    assert np.allclose(k.position_from_arc(k2, p2, s2), pos, atol=1e-9)


def test_observed_from_exact_poses_matches_model_chords():
    kappa, phi, s = random_arcs(2_000, seed=3)
    pos = k.position_from_arc(kappa, phi, s)
    quat = k.quat_from_matrix(k.rotation_from_arc(kappa, phi, s))
    # put the base at an arbitrary world pose; the relative pose must not care
    rng = np.random.default_rng(4)
    Rw = k.matrix_from_quat(rng.normal(size=4))[0]
    tw = np.array([300.0, -120.0, 950.0])
    base_q = np.tile(k.quat_from_matrix(Rw[None])[0], (len(s), 1))
    plat_pos = tw + pos @ Rw.T
    plat_q = k.quat_from_matrix(Rw[None] @ k.rotation_from_arc(kappa, phi, s))
    obs = k.observed_from_poses(np.tile(tw, (len(s), 1)), base_q, plat_pos, plat_q, D_MM)
    assert np.allclose(obs.lengths_mm, k.lengths_from_arc(kappa, phi, s, D_MM), atol=1e-9)
    assert np.allclose(obs.position_mm, pos, atol=1e-9)
    assert np.allclose(obs.alpha_rad, kappa * s, atol=1e-9)
    bent = kappa * s > 1e-6
    assert np.allclose(k.wrap_angle_rad(obs.phi_rad - phi)[bent], 0, atol=1e-9)
    assert quat.shape == (len(s), 4)


def test_offsets_are_applied():
    # Platform body pivot 10 mm above P, base body rotated 90 deg about z relative to B.
    kappa, phi, s = np.array([0.002]), np.array([0.7]), np.array([130.0])
    R = k.rotation_from_arc(kappa, phi, s)[0]
    p = k.position_from_arc(kappa, phi, s)[0]
    q90 = np.array([0, 0, math.sin(math.pi / 4), math.cos(math.pi / 4)])
    Rz90 = k.matrix_from_quat(q90)[0]
    # base body frame = B rotated by +90 about z  ->  B in body frame is rotated by -90
    base_off = Offset(np.zeros(3), np.array([0, 0, -q90[2], q90[3]]))
    plat_off = Offset(np.array([0.0, 0.0, -10.0]), np.array([0, 0, 0, 1.0]))
    base_body_q = k.quat_from_matrix(Rz90[None])
    plat_body_pos = (p + R @ np.array([0, 0, 10.0]))[None]
    plat_body_q = k.quat_from_matrix(R[None])
    obs = k.observed_from_poses(
        np.zeros((1, 3)), base_body_q, plat_body_pos, plat_body_q, D_MM, base_off, plat_off
    )
    # base body rotated means world==B is body*offset: world pose of B = Rz90 * Rz-90 = I
    assert np.allclose(obs.position_mm[0], p, atol=1e-9)
    assert np.allclose(obs.alpha_rad[0], 0.26, atol=1e-9)


def test_straight_platform_is_exact_and_finite():
    L = np.full((1, 4), 122.5)
    kappa, phi, s = k.arc_from_lengths(L, D_MM)
    assert kappa[0] == 0.0 and phi[0] == 0.0 and s[0] == 122.5
    pos = k.position_from_arc(kappa, phi, s)
    assert np.array_equal(pos, [[0.0, 0.0, 122.5]])
    assert np.allclose(k.rotation_from_arc(kappa, phi, s)[0], np.eye(3))
    assert np.allclose(k.lengths_from_arc(kappa, phi, s, D_MM), L)
    kk, pp, ss = k.arc_from_position(pos)
    assert kk[0] == 0.0 and ss[0] == 122.5


@pytest.mark.parametrize("eps", [1e-3, 1e-6, 1e-9, 1e-12])
def test_near_straight_limits_continuous(eps):
    L = np.array([[122.0, 122.0, 122.0 + eps, 122.0]])
    kappa, phi, s = k.arc_from_lengths(L, D_MM)
    pos = k.position_from_arc(kappa, phi, s)
    assert np.all(np.isfinite(pos)) and np.all(np.isfinite(kappa)) and np.isfinite(s).all()
    assert abs(s[0] - np.mean(L)) < 1e-6
    # bending away from C, i.e. towards A's side (phi = +45 deg)
    assert abs(math.degrees(phi[0]) - 45.0) < 1e-6
    # x ~ kappa s^2 / 2 for small kappa: the series, not 0/0
    assert pos[0, 0] == pytest.approx(math.cos(phi[0]) * kappa[0] * s[0] ** 2 / 2, rel=1e-5)


def test_hand_computed_values():
    # lA = 120, lC = 124, lB = lD = 122: a = 4/244, b = 0
    L = np.array([[120.0, 122.0, 124.0, 122.0]])
    kappa, phi, s = k.arc_from_lengths(L, D_MM)
    kap = (4 / 244) / D_MM
    assert kappa[0] == pytest.approx(kap, rel=1e-12)
    assert math.degrees(phi[0]) == pytest.approx(45.0, abs=1e-12)
    s_hand = 2 / kap * math.asin(kap * 122 / 2)
    assert s[0] == pytest.approx(s_hand, rel=1e-12)
    pos = k.position_from_arc(kappa, phi, s)[0]
    a = kap * s_hand
    r = (1 - math.cos(a)) / kap
    assert pos == pytest.approx(
        [r * math.cos(math.pi / 4), r * math.sin(math.pi / 4), math.sin(a) / kap], rel=1e-10
    )


def test_phi_all_quadrants_and_matches_paper_formula():
    for phi_deg in (-170, -100, -45, -10, 0, 10, 80, 100, 135, 179):
        L = k.lengths_from_arc(np.array([0.003]), np.deg2rad([phi_deg]), np.array([130.0]), D_MM)
        _, phi, _ = k.arc_from_lengths(L, D_MM)
        assert math.degrees(phi[0]) == pytest.approx(phi_deg, abs=1e-9)
        lA, lB, lC, lD = L[0]
        paper = math.degrees(math.atan2(lB * lC - lA * lD, lC * lD - lA * lB))
        assert paper == pytest.approx(phi_deg, abs=1e-9)


def test_lengths_from_angles_and_predict(model):
    theta = np.array([[0, 0, 0, 0], [180, 0, 0, 0]], float)
    L = k.lengths_from_angles(theta, model.beta0_mm_per_deg, model.beta1_mm)
    assert np.allclose(L[0], 122.119) and L[1, 0] == pytest.approx(122.119 + 0.124 * 180)
    pr = k.predict(theta, model)
    assert pr.position_mm[0] == pytest.approx([0, 0, 122.119])
    # extending A bends the platform away from A, towards C (phi = -135 deg)
    assert math.degrees(pr.phi_rad[1]) == pytest.approx(-135.0)
    assert pr.alpha_rad[1] > 0


def test_shapes_broadcast_and_reject():
    pr_one = k.predict([10, 20, 30, 40], load_model())
    assert pr_one.position_mm.shape == (1, 3) and pr_one.lengths_mm.shape == (1, 4)
    with pytest.raises(ValueError):
        k.arc_from_lengths(np.ones((3, 5)), D_MM)


def test_quaternion_round_trip_all_branches():
    rng = np.random.default_rng(7)
    q = rng.normal(size=(5000, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    q *= np.where(q[:, 3:4] < 0, -1, 1)
    special = np.array([[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1.0]])
    q = np.vstack([q, special])
    q2 = k.quat_from_matrix(k.matrix_from_quat(q))
    same = np.minimum(np.linalg.norm(q2 - q, axis=1), np.linalg.norm(q2 + q, axis=1))
    assert same.max() < 1e-12


def test_wrap_angle():
    x = np.array([np.pi, -np.pi, 3 * np.pi, 0.5, -0.5 - 4 * np.pi])
    w = k.wrap_angle_rad(x)
    assert np.allclose(w, [np.pi, np.pi, np.pi, 0.5, -0.5])
    assert np.all((w > -np.pi) & (w <= np.pi))


@settings(max_examples=200, deadline=None)
@given(st.lists(st.floats(80.0, 200.0), min_size=4, max_size=4))
def test_property_any_positive_lengths_finite(lengths):
    kappa, phi, s = k.arc_from_lengths(np.array([lengths]), D_MM)
    pos = k.position_from_arc(kappa, phi, s)
    R = k.rotation_from_arc(kappa, phi, s)
    assert np.all(np.isfinite(pos)) and np.all(np.isfinite(R))
    assert np.allclose(R[0] @ R[0].T, np.eye(3), atol=1e-12)
    # the centre arc is never shorter than its chord
    assert s[0] >= np.mean(lengths) - 1e-9


@settings(max_examples=200, deadline=None)
@given(st.floats(0.0, 0.008), st.floats(-math.pi, math.pi), st.floats(60.0, 200.0))
def test_property_chords_invert(kappa, phi, s):
    L = k.lengths_from_arc(np.array([kappa]), np.array([phi]), np.array([s]), D_MM)
    k2, p2, s2 = k.arc_from_lengths(L, D_MM)
    assert k2[0] == pytest.approx(kappa, abs=1e-9)
    assert s2[0] == pytest.approx(s, abs=1e-7)
    if kappa * s > 1e-6:
        assert abs(k.wrap_angle_rad(p2[0] - phi)) < 1e-7


# ---------------------------------------------------------------------------------------
# inverse kinematics


@pytest.mark.parametrize(
    "alpha_deg,phi_deg", [(0, 0), (5, 30), (10, 45), (12, -100), (8, 170), (15, -45)]
)
def test_ik_reachable_targets_are_exact(model, alpha_deg, phi_deg):
    sol = ik.angles_from_pointing(math.radians(alpha_deg), math.radians(phi_deg), model, 0, 180)
    assert sol.reachable
    assert np.all((sol.theta_deg >= 0) & (sol.theta_deg <= 180))
    pr = k.predict(sol.theta_deg, model)
    assert math.degrees(pr.alpha_rad[0]) == pytest.approx(alpha_deg, abs=1e-6)
    if alpha_deg:
        assert math.degrees(
            k.wrap_angle_rad(pr.phi_rad[0] - math.radians(phi_deg))
        ) == pytest.approx(0, abs=1e-6)
    lo, hi = sol.height_range_mm
    assert lo < pr.position_mm[0, 2] < hi


def test_ik_with_height_and_closest_height(model):
    sol = ik.angles_from_pointing(math.radians(5), math.radians(30), model, 0, 180, 130.0)
    assert sol.reachable and sol.position_mm[2] == pytest.approx(130.0, abs=1e-6)
    lo, hi = sol.height_range_mm
    too_high = ik.angles_from_pointing(math.radians(5), math.radians(30), model, 0, 180, hi + 10)
    assert not too_high.reachable
    assert too_high.position_mm[2] == pytest.approx(hi, abs=1e-3)
    assert too_high.height_error_mm == pytest.approx(-10, abs=1e-3)
    assert too_high.pointing_error_rad < 1e-6


def test_ik_unreachable_pointing_gives_closest(model):
    sol = ik.angles_from_pointing(math.radians(60), math.radians(30), model, 0, 180)
    assert not sol.reachable
    assert sol.pointing_error_rad > math.radians(20)
    assert np.all((sol.theta_deg >= 0) & (sol.theta_deg <= 180))
    # nothing on the servo grid points closer than the solver's answer (up to grid coarseness)
    axis = np.linspace(0, 180, 13)
    grid = np.stack(np.meshgrid(axis, axis, axis, axis, indexing="ij"), -1).reshape(-1, 4)
    pr = k.predict(grid, model)
    want = ik._normal(math.radians(60), math.radians(30))
    got = ik._normal(pr.alpha_rad, pr.phi_rad)
    best = np.min(np.arccos(np.clip(got @ want, -1, 1)))
    assert sol.pointing_error_rad <= best + 1e-6


def test_ik_coupled_model_round_trip():
    rng = np.random.default_rng(11)
    beta0 = 0.124 * np.eye(4) + rng.uniform(-0.02, 0.02, (4, 4))
    m = Model(43.68, beta0, np.full(4, 122.0))
    theta = rng.uniform(20, 160, 4)
    pr = k.predict(theta, m)
    sol = ik.angles_from_pointing(
        pr.alpha_rad[0], pr.phi_rad[0], m, 0, 180, float(pr.position_mm[0, 2])
    )
    assert sol.reachable
    assert np.allclose(k.predict(sol.theta_deg, m).position_mm, pr.position_mm, atol=1e-6)


def test_rotation_from_arc_is_rz_ry_rz():
    def rz(a):
        return np.array([[math.cos(a), -math.sin(a), 0], [math.sin(a), math.cos(a), 0], [0, 0, 1]])

    def ry(a):
        return np.array([[math.cos(a), 0, math.sin(a)], [0, 1, 0], [-math.sin(a), 0, math.cos(a)]])

    for kap, phi, s in [(0.002, 0.3, 130.0), (0.004, -2.5, 110.0), (0.0, 1.0, 120.0)]:
        R = k.rotation_from_arc(np.array([kap]), np.array([phi]), np.array([s]))[0]
        assert np.allclose(R, rz(phi) @ ry(kap * s) @ rz(-phi), atol=1e-14)
        # the paper's T: third column is the platform normal (cos phi sin ks, ...)
        assert np.allclose(
            R[:, 2],
            [
                math.cos(phi) * math.sin(kap * s),
                math.sin(phi) * math.sin(kap * s),
                math.cos(kap * s),
            ],
        )


def test_position_from_lengths_matches_the_arc_chain():
    rng = np.random.default_rng(21)
    L = rng.uniform(100, 160, (20_000, 4))
    L[:10] = 123.0  # straight
    via_arc = k.position_from_arc(*k.arc_from_lengths(L, D_MM))
    direct = k.position_from_lengths(L, D_MM)
    assert np.max(np.abs(direct - via_arc)) < 1e-9
    assert np.array_equal(direct[0], [0.0, 0.0, 123.0])


@pytest.mark.parametrize("block", [1, 7, 4096, k.FK_BLOCK])
def test_forward_kinematics_in_blocks_is_bit_identical(model, block):
    """The blocked paper FK gives the same bits as one whole-array pass (block > N), for
    block sizes that split N unevenly, on angles that include the straight platform."""
    rng = np.random.default_rng(3)
    theta = rng.uniform(0, 180, (2 * 4096 + 13, 4))
    theta[:2] = [[90, 90, 90, 90], [0, 0, 0, 0]]
    whole = 10**9
    a, b = k.predict(theta, model, block=whole), k.predict(theta, model, block=block)
    for name in a.__dataclass_fields__:
        assert np.array_equal(getattr(a, name), getattr(b, name)), name
    L, d = a.lengths_mm, model.d_mm
    assert np.array_equal(L, k.lengths_from_angles(theta, model.beta0_mm_per_deg, model.beta1_mm))
    for x, y in zip(
        k.arc_from_lengths(L, d, block=whole), k.arc_from_lengths(L, d, block=block), strict=True
    ):
        assert np.array_equal(x, y)
    assert np.array_equal(k.position_from_lengths(L, d, block=block), a.position_mm)
    arc = (a.kappa_per_mm, a.phi_rad, a.s_mm)
    assert np.array_equal(
        k.position_from_arc(*arc, block=block), k.position_from_arc(*arc, block=whole)
    )
    assert np.array_equal(
        k.rotation_from_arc(*arc, block=block), k.rotation_from_arc(*arc, block=whole)
    )
    # and the blocked path is still the paper's chain
    np.testing.assert_allclose(k.position_from_arc(*arc), a.position_mm, atol=1e-9)


def test_empty_input_gives_empty_outputs(model):
    p = k.predict(np.zeros((0, 4)), model)
    assert p.position_mm.shape == (0, 3) and p.kappa_per_mm.shape == (0,)
    assert k.rotation_from_arc(np.zeros(0), np.zeros(0), np.zeros(0)).shape == (0, 3, 3)


def _arc_reference(L: np.ndarray, d_mm: float):
    """The arc formulas written with numpy's hypot, arctan2 and a masked asin(u)/u (the
    kernels before they were rewritten for speed): the rewrite must agree to a few ulp."""
    lA, lB, lC, lD = L.T
    a, b = (lC - lA) / (lC + lA), (lD - lB) / (lD + lB)
    l_s = (lA + lB + lC + lD) / 4
    kappa = np.hypot(a, b) / d_mm
    phi = np.arctan2(a - b, a + b)
    u = np.clip(kappa * l_s / 2, 0.0, 1.0)
    s = l_s * np.divide(np.arcsin(u), u, out=np.ones_like(u), where=u != 0)
    return kappa, phi, s


def test_arc_kernel_agrees_with_hypot_arctan2_in_every_quadrant_and_on_the_axes():
    """arctan2 is arctan(y/x) with a quadrant term: check x < 0 with y = +0 (phi = pi),
    x == 0 (a = -b: phi = +-pi/2), the straight platform (phi 0) and random lengths."""
    special = np.array(
        [
            [123.0, 123.0, 123.0, 123.0],  # straight: x = y = 0 -> phi 0
            [130.0, 130.0, 120.0, 120.0],  # a = b < 0: x < 0, y = +0 -> phi = pi
            [120.0, 120.0, 130.0, 130.0],  # a = b > 0 -> phi 0
            [120.0, 130.0, 130.0, 120.0],  # a = -b > 0: x = 0, y > 0 -> +pi/2
            [130.0, 120.0, 120.0, 130.0],  # a = -b < 0: x = 0, y < 0 -> -pi/2
            [123.0, 123.0, 124.0, 123.0],  # b = 0
            [123.0, 124.0, 123.0, 123.0],  # a = 0, b < 0 -> phi = pi/4 (y = -b > 0)
        ]
    )
    rng = np.random.default_rng(8)
    L = np.vstack([special, rng.uniform(100, 160, (50_000, 4))])
    kappa, phi, s = k.arc_from_lengths(L, D_MM, block=4096)
    rk, rp, rs = _arc_reference(L, D_MM)
    np.testing.assert_allclose(kappa, rk, rtol=1e-14, atol=0)
    np.testing.assert_allclose(phi, rp, rtol=1e-14, atol=0)
    np.testing.assert_allclose(s, rs, rtol=1e-14, atol=0)
    assert phi[0] == 0.0 and phi[1] == math.pi and phi[2] == 0.0
    assert phi[3] == math.pi / 2 and phi[4] == -math.pi / 2
    # predict shares the kernel
    pr = k.predict(rng.uniform(0, 180, (3000, 4)), load_model())
    rk, rp, rs = _arc_reference(pr.lengths_mm, load_model().d_mm)
    np.testing.assert_allclose(pr.phi_rad, rp, rtol=1e-14, atol=0)
    np.testing.assert_allclose(pr.s_mm, rs, rtol=1e-14, atol=0)


def test_sinc_is_exactly_one_at_zero_and_the_plain_ratio_elsewhere():
    x = np.array([0.0, -0.0, 1e-300, -1e-300, 0.5, -2.0, np.pi])
    expected = np.ones_like(x)
    nz = x != 0
    expected[nz] = np.sin(x[nz]) / x[nz]
    assert np.array_equal(k._sinc(x), expected)
