"""The physical twin: equilibrium solver, emergent coupling, servo/creep/hysteresis, mocap."""

from __future__ import annotations

import math

import numpy as np
import pytest

from hsa_cli.errors import ConfigError
from hsa_cli.sim.config import load_sim_config
from hsa_cli.sim.twin import (
    MocapModel,
    Twin,
    matrix_from_quat,
    pose_from_configuration,
    solve_equilibrium,
)
from tests.sim.twin_reference import (
    energy_reference,
    solve_equilibrium_scipy,
    transform_from_arc,
)


@pytest.fixture(scope="module")
def cfg():
    return load_sim_config()


@pytest.fixture(scope="module")
def grid_deg():
    """The paper's 7^4 sweep grid (2401, 4)."""
    axis = np.arange(0.0, 181.0, 30.0)
    return np.array(np.meshgrid(axis, axis, axis, axis, indexing="ij")).reshape(4, -1).T


# -- equilibrium ------------------------------------------------------------------------


@pytest.mark.parametrize(
    "free, k",
    [
        ([130.0, 125.0, 122.0, 127.0], [0.10, 0.12, 0.11, 0.13]),
        ([144.0, 122.0, 122.0, 122.0], [0.25, 0.10, 0.10, 0.10]),
        ([121.0, 121.3, 120.8, 121.1], [0.10, 0.10, 0.10, 0.10]),
    ],
)
def test_fast_solver_matches_scipy(cfg, free, k):
    twin = Twin(cfg)
    geo = twin.geometry
    fast = solve_equilibrium(free, k, geo)
    ref = solve_equilibrium_scipy(free, k, geo)
    np.testing.assert_allclose(fast[:2], ref[:2], atol=1e-6)
    assert abs(fast[2] - ref[2]) < 1e-5
    # and it is a minimum of the independently written energy
    e0 = energy_reference(fast, np.array(free), k, geo)
    for dq in np.eye(3) * np.array([1e-4, 1e-4, 1e-3]):
        assert energy_reference(np.array(fast) + dq, np.array(free), k, geo) > e0
        assert energy_reference(np.array(fast) - dq, np.array(free), k, geo) > e0


def test_pose_matches_design_formula():
    # (a, b, sigma) = (s kx, s ky, s): pose must be DESIGN.md's p(kappa, phi, s) and
    # Rz(phi) Ry(kappa s) Rz(-phi), then the twist.
    a, b, s, psi = 0.12, -0.2, 130.0, 0.01
    pos, q = pose_from_configuration(a, b, s, psi)
    T = transform_from_arc(math.hypot(a, b) / s, math.atan2(b, a), s, psi)
    np.testing.assert_allclose(pos, T[:3, 3], atol=1e-9)
    np.testing.assert_allclose(matrix_from_quat(q), T[:3, :3], atol=1e-12)
    # straight: no NaN
    pos0, q0 = pose_from_configuration(0.0, 0.0, 120.0, 0.0)
    assert pos0 == (0.0, 0.0, 120.0) and q0 == (0.0, 0.0, 0.0, 1.0)


def test_weight_compresses_and_arcs_balance_it(cfg):
    twin = Twin(cfg)
    arcs = twin.arc_lengths_mm()
    free = twin.free_lengths_mm()
    k = twin.stiffness_n_per_mm()
    assert np.all(arcs < free)  # the platform's weight shortens every HSA
    # vertical force balance (nearly straight platform): sum k (F - s) ~ weight
    assert np.sum(k * (free - arcs)) == pytest.approx(cfg.mass_kg * cfg.gravity_m_s2, rel=0.02)
    light = Twin(cfg.replace(mass_kg=0.0))
    assert np.all(light.true_lengths_mm() > twin.true_lengths_mm())


def test_hot_path_stays_on_the_equilibrium(cfg):
    twin = Twin(cfg)
    pulses = [twin.true_pulse_from_theta(j, th) for j, th in enumerate((150, 20, 80, 0))]
    for _ in range(90):  # mid-transient: servos slewing, creep running
        twin.step(1 / 120, pulses)
    # The pose is the equilibrium of the free lengths last solved for, which trail the
    # current ones by less than the re-solve tolerance.
    tol = cfg.resolve_tolerance_mm
    a, b, s, _ = twin.configuration
    ref = solve_equilibrium(
        twin._F_solved, twin.stiffness_n_per_mm().tolist(), twin.geometry, com_mm=twin.com_mm
    )
    # hot path: one (chord-)Newton step per tick leaves ~1e-5 mm, far below mocap noise
    np.testing.assert_allclose((a, b), ref[:2], atol=1e-5)
    assert abs(s - ref[2]) < 1e-4
    assert np.max(np.abs(np.subtract(twin.free_mm, twin._F_solved))) <= tol
    for _ in range(36):  # shafts arrived, creep only: the chord steps
        twin.step(1 / 120, pulses)
    assert not any(twin.moving) and not twin._quiet
    ref = solve_equilibrium(
        twin._F_solved, twin.stiffness_n_per_mm().tolist(), twin.geometry, com_mm=twin.com_mm
    )
    np.testing.assert_allclose(twin.configuration[:2], ref[:2], atol=1e-5)
    assert abs(twin.configuration[2] - ref[2]) < 1e-4
    assert np.max(np.abs(np.subtract(twin.free_mm, twin._F_solved))) <= tol
    while not twin._quiet:  # settled: polished to full precision
        twin.step(1 / 120, pulses)
    ref = solve_equilibrium(
        twin.free_mm, twin.stiffness_n_per_mm().tolist(), twin.geometry, com_mm=twin.com_mm
    )
    np.testing.assert_allclose(twin.configuration[:3], ref, atol=1e-10)


# -- coupling emerges -------------------------------------------------------------------


def test_coupling_emerges_and_matches_linearisation(cfg, grid_deg):
    twin = Twin(cfg)
    lengths = twin.settled_lengths_mm(grid_deg)
    X = np.column_stack([grid_deg, np.ones(len(grid_deg))])
    coef, *_ = np.linalg.lstsq(X, lengths, rcond=None)
    beta0 = coef[:4].T  # L = beta0 theta + beta1
    off = beta0[~np.eye(4, dtype=bool)]
    assert np.all(np.abs(off) > 0.015), beta0  # clearly coupled (diagonal ~0.11 mm/deg)
    # the pattern: adjacent HSAs extend together, the opposite one shortens
    for i in range(4):
        assert beta0[i, (i + 1) % 4] > 0 and beta0[i, (i + 3) % 4] > 0
        assert beta0[i, (i + 2) % 4] < 0
    # the twin's own linearisation at mid-range, by central finite differences
    mid = np.full((1, 4), 90.0)
    J = np.zeros((4, 4))
    for j in range(4):
        e = np.zeros((1, 4))
        e[0, j] = 1.0
        J[:, j] = ((twin.settled_lengths_mm(mid + e) - twin.settled_lengths_mm(mid - e)) / 2)[0]
    np.testing.assert_allclose(beta0, J, atol=0.01)
    # and the uncoupled model over-estimates the lengths, as in the paper
    uncoupled = cfg.rest_length_mm + cfg.offset_mm + cfg.slope_mm_per_deg * grid_deg
    assert np.mean(uncoupled - lengths) > 1.0


def test_settled_lengths_leave_state_untouched(cfg):
    twin = Twin(cfg)
    before = (twin.true_lengths_mm().copy(), list(twin.theta_deg))
    twin.settled_lengths_mm(np.array([[180.0, 0.0, 90.0, 30.0]]))
    np.testing.assert_array_equal(twin.true_lengths_mm(), before[0])
    assert twin.theta_deg == before[1]


# -- per-unit variation, determinism ----------------------------------------------------


def test_determinism_under_seed(cfg):
    a, b = Twin(cfg), Twin(cfg)
    c = Twin(cfg.replace(seed=cfg.seed + 1))
    assert a.rest_mm == b.rest_mm and a.servo_pulse_at_0deg_us == b.servo_pulse_at_0deg_us
    assert a.rest_mm != c.rest_mm
    pulses = [1500.0, 1500.0, 1480.0, 1520.0]
    for _ in range(200):
        a.step(1 / 120, pulses)
        b.step(1 / 120, pulses)
    np.testing.assert_array_equal(a.true_lengths_mm(), b.true_lengths_mm())


def test_true_servo_map_differs_from_nominal(cfg):
    twin = Twin(cfg)
    off = np.array(twin.servo_pulse_at_0deg_us) - cfg.servo_pulse_at_0deg_us
    rel = np.array(twin.servo_us_per_deg) / cfg.servo_us_per_deg - 1
    assert np.all(np.abs(off) < 5 * cfg.servo_pulse_offset_sd_us) and np.any(np.abs(off) > 0.5)
    assert np.all(np.abs(rel) < 5 * cfg.servo_slope_rel_sd) and np.any(np.abs(rel) > 0.003)
    nominal = cfg.servo_pulse_at_0deg_us[0] + cfg.servo_us_per_deg[0] * 90.0
    twin.settle_to_pulses([nominal, 0, 0, 0])
    assert abs(twin.true_shaft_angle_deg(0) - 90.0) > 0.2  # calibration matters


# -- servo dynamics, creep, hysteresis --------------------------------------------------


def test_slew_rate_limits_a_big_move(cfg):
    twin = Twin(cfg)
    pulses = [twin.true_pulse_from_theta(0, 180.0), 0, 0, 0]
    dt = 0.001
    t = 0.0
    while twin.theta_deg[0] < 180.0 - 1e-9:
        twin.step(dt, pulses)
        t += dt
        assert t < 5
    expected = 180.0 / (360.0 / cfg.servo_seconds_per_turn)
    assert t == pytest.approx(expected, abs=0.01)


def test_deadband(cfg):
    twin = Twin(cfg)
    p0 = twin.true_pulse_from_theta(0, 0.0)
    half = cfg.servo_deadband_us / 2
    for _ in range(60):
        twin.step(1 / 120, [p0 + 0.8 * half, 0, 0, 0])
    assert twin.theta_deg[0] == cfg.servo_initial_theta_deg  # inside: ignored
    for _ in range(60):
        twin.step(1 / 120, [p0 + 1.5 * half, 0, 0, 0])
    assert twin.theta_deg[0] == pytest.approx(twin.true_theta_from_pulse(0, p0 + 1.5 * half))


def test_creep_is_a_first_order_lag(cfg):
    c = cfg.replace(hysteresis_mm=0.0, servo_seconds_per_turn=1e-3)  # instant shaft
    twin = Twin(c)
    start = twin.free_lengths_mm()[0]
    pulses = [twin.true_pulse_from_theta(0, 120.0), 0, 0, 0]
    dt = 0.001
    n = round(c.creep_time_constant_s / dt)
    for _ in range(n):
        twin.step(dt, pulses)
    target = twin.rest_mm[0] + twin.offset_mm[0] + twin.slope_mm_per_deg[0] * 120.0
    frac = (twin.free_lengths_mm()[0] - start) / (target - start)
    assert frac == pytest.approx(1 - math.exp(-1), abs=0.01)
    for _ in range(10 * n):
        twin.step(dt, pulses)
    assert twin.free_lengths_mm()[0] == pytest.approx(target, abs=1e-3)


def test_hysteresis_direction_matters(cfg):
    up, down = Twin(cfg), Twin(cfg)
    p = [up.true_pulse_from_theta(j, 90.0) for j in range(4)]
    down.settle_to_pulses([down.true_pulse_from_theta(j, 180.0) for j in range(4)])
    up.settle_to_pulses(p)
    down.settle_to_pulses(p)
    gap = down.free_lengths_mm() - up.free_lengths_mm()
    np.testing.assert_allclose(gap, cfg.hysteresis_mm, atol=1e-9)
    assert np.all(down.true_lengths_mm() > up.true_lengths_mm())


def test_no_pulse_means_limp(cfg):
    twin = Twin(cfg)
    for _ in range(100):
        twin.step(1 / 120, [0.0, 0.0, 0.0, 0.0])
    assert twin.theta_deg == [cfg.servo_initial_theta_deg] * 4


# -- motion capture ---------------------------------------------------------------------


def _se3(pos, quat):
    T = np.eye(4)
    T[:3, :3] = matrix_from_quat(quat)
    T[:3, 3] = pos
    return T


def _offset_T(off):
    return _se3(np.array(off["position_mm"]) / 1000.0, off["quat_xyzw"])


@pytest.mark.parametrize("frames", ["model", "motive"])
def test_observed_pose_is_the_twins(cfg, frames):
    c = cfg.replace(
        position_noise_mm=0.0,
        rotation_noise_deg=0.0,
        frame_drop_rate=0.0,
        untracked_fraction=0.0,
        frames=frames,
    )
    twin = Twin(c)
    mocap = MocapModel(c, twin)
    offsets = mocap.rigid_body_offsets()
    twin.settle_to_pulses(
        [twin.true_pulse_from_theta(j, t) for j, t in enumerate((170.0, 40.0, 10.0, 100.0))]
    )
    base, plat = mocap.sample(0, twin)
    Tb = _se3(base.position_m, base.quat_xyzw) @ _offset_T(offsets["base_offset"])
    Tp = _se3(plat.position_m, plat.quat_xyzw) @ _offset_T(offsets["platform_offset"])
    T = np.linalg.inv(Tb) @ Tp
    truth = twin.platform_transform()
    np.testing.assert_allclose(T[:3, :3], truth[:3, :3], atol=1e-9)
    np.testing.assert_allclose(T[:3, 3] * 1000.0, truth[:3, 3], atol=1e-6)
    # Y-up world: the base's z (up the HSAs) is nearly the world's +y
    Rb = _se3(base.position_m, base.quat_xyzw)[:3, :3] @ _offset_T(offsets["base_offset"])[:3, :3]
    assert Rb[:, 2] @ np.array([0.0, 1.0, 0.0]) > 0.99
    if frames == "model":
        assert offsets["base_offset"]["position_mm"] == [0.0, 0.0, 0.0]
    else:  # Motive's bodies have world axes and pivots at the marker centroids
        assert np.allclose(matrix_from_quat(base.quat_xyzw), np.eye(3), atol=1e-9)
        assert np.linalg.norm(offsets["platform_offset"]["position_mm"]) > 1.0


def test_noise_and_dropouts_at_configured_rates(cfg):
    c = cfg.replace(frame_drop_rate=0.03, untracked_fraction=0.05, untracked_mean_frames=3.0)
    twin = Twin(c)
    mocap = MocapModel(c, twin)
    n = 20000
    frames = [mocap.sample(i, twin) for i in range(n)]
    kept = [f for f in frames if f is not None]
    assert (n - len(kept)) / n == pytest.approx(0.03, abs=0.006)
    untracked = np.mean([not f[1].tracking_valid for f in kept])
    assert untracked == pytest.approx(0.05, abs=0.012)
    base = np.array([f[0].position_m for f in kept if f[0].tracking_valid]) * 1000.0
    assert np.std(base, axis=0) == pytest.approx([c.position_noise_mm] * 3, rel=0.05)
    q = np.array([f[0].quat_xyzw for f in kept if f[0].tracking_valid])
    q0 = np.array(mocap.base_world[1])
    ang = 2 * np.degrees(np.arccos(np.clip(np.abs(q @ q0), 0, 1)))
    # angle of a 3-D isotropic normal rotation vector: rms = sqrt(3) sigma
    assert np.sqrt(np.mean(ang**2)) == pytest.approx(math.sqrt(3) * c.rotation_noise_deg, rel=0.05)
    # untracked samples repeat the last tracked pose, flagged
    bad = [f[1] for f in kept if not f[1].tracking_valid]
    assert bad and all(b.mean_error_m == 0.0 for b in bad)


def test_noise_is_deterministic_per_frame_index(cfg):
    t1, t2 = Twin(cfg), Twin(cfg)
    m1, m2 = MocapModel(cfg, t1), MocapModel(cfg, t2)
    a = [m1.sample(i, t1) for i in range(300)]
    b = [m2.sample(i, t2) for i in range(300)]
    assert a == b


def test_bad_sim_config_names_file_and_key(tmp_path):
    text = load_sim_config.__globals__["read_toml"](None, "sim.toml")[1]
    bad = tmp_path / "sim.toml"
    bad.write_text(text.replace("rate_hz = 120.0", "rate_hz = -5"))
    with pytest.raises(ConfigError, match=r"sim.toml: key 'mocap.rate_hz' = -5.0"):
        load_sim_config(bad)
    bad.write_text(text.replace('frames = "model"', 'frames = "upside"'))
    with pytest.raises(ConfigError, match="mocap.frames"):
        load_sim_config(bad)
    with pytest.raises(ConfigError, match="no such file"):
        load_sim_config(tmp_path / "missing.toml")


# -- coasting (closed-form creep while the servos are idle) -----------------------------


def _exact_pose_mm(twin):
    """Position (mm) and quaternion of the exact equilibrium of the twin's current free
    lengths (full-precision Newton, nothing reused)."""
    F = list(twin.free_mm)
    psi, com = twin._twist(F)
    q = solve_equilibrium(F, twin.stiffness_n_per_mm().tolist(), twin.geometry, com_mm=com)
    return pose_from_configuration(*q, psi)


def test_coast_matches_tick_by_tick(cfg):
    """The coasting fast path against the per-tick reference path (Twin.coasting False):
    free lengths agree to 1e-9 mm, the coasting pose is the exact equilibrium of the
    current free lengths to 1e-6 mm (the per-tick path's lags by up to the re-solve
    tolerance), and both go quiet on the same tick."""
    fast, ref = Twin(cfg), Twin(cfg)
    ref.coasting = False
    states = [(150, 20, 80, 0), (150, 50, 80, 0), (0, 180, 30, 120), (0, 180, 30, 120)]
    quiet_at = {}
    coasted = 0
    for k, th in enumerate(states):
        pulses = [fast.true_pulse_from_theta(j, a) for j, a in enumerate(th)]
        for i in range(700 if k == len(states) - 1 else 150):
            fast.step(1 / 120, pulses)
            ref.step(1 / 120, pulses)
            np.testing.assert_allclose(fast.free_mm, ref.free_mm, rtol=0, atol=1e-9)
            assert fast.theta_deg == ref.theta_deg and fast.play_mm == ref.play_mm
            for name, t in (("fast", fast), ("ref", ref)):
                if t._quiet and name not in quiet_at:
                    quiet_at[name] = (k, i)
            pos, quat = fast.pose_in_base()
            pos_x, quat_x = _exact_pose_mm(fast)
            if fast._coast is not None and fast._coast.ok:
                np.testing.assert_allclose(pos, pos_x, rtol=0, atol=1e-6)
                np.testing.assert_allclose(quat, quat_x, rtol=0, atol=1e-9)
                coasted += 1
            else:  # slewing: the hot path (both twins alike), within its lag of the exact
                np.testing.assert_allclose(pos, pos_x, rtol=0, atol=0.03)
            # the reference lags by up to the re-solve tolerance (0.01 mm of free length)
            np.testing.assert_allclose(pos, ref.pose_in_base()[0], rtol=0, atol=0.03)
    assert fast.coast_segments >= 3 and ref.coast_segments == 0 and coasted > 700
    assert quiet_at["fast"] == quiet_at["ref"] and quiet_at["fast"][0] == len(states) - 1
    # settled: both polished to full precision, the same state
    np.testing.assert_allclose(fast.configuration, ref.configuration, rtol=0, atol=1e-10)
    np.testing.assert_allclose(fast.true_lengths_mm(), ref.true_lengths_mm(), rtol=0, atol=1e-9)


def test_coast_ground_truth_and_refused_fit(cfg, monkeypatch):
    """While coasting, every ground-truth accessor sees the current equilibrium; a segment
    whose interpolant fails its check is stepped tick by tick instead."""
    twin = Twin(cfg)
    pulses = [twin.true_pulse_from_theta(j, a) for j, a in enumerate((120, 0, 60, 30))]
    for _ in range(80):
        twin.step(1 / 120, pulses)
    assert twin._coast is not None and twin._coast.ok
    pos_x, _ = _exact_pose_mm(twin)
    np.testing.assert_allclose(twin.platform_transform()[:3, 3], pos_x, atol=1e-6)
    assert twin._F_solved == tuple(twin.free_mm)
    a, b, s, psi = twin.configuration
    arcs = twin.arc_lengths_mm()
    np.testing.assert_allclose(
        arcs,
        [
            s - a * bx - b * by
            for bx, by in zip(twin.geometry.bx_mm, twin.geometry.by_mm, strict=True)
        ],
    )
    before = twin.true_lengths_mm().copy()
    twin.settled_lengths_mm(np.array([[0.0, 0.0, 0.0, 0.0]]))  # leaves the state as it was
    np.testing.assert_allclose(twin.true_lengths_mm(), before, atol=1e-9)
    # refused: the tick-by-tick path, which still ends quiet at the same free lengths
    import hsa_cli.sim.twin as twin_module

    monkeypatch.setattr(twin_module, "COAST_POSITION_TOL_MM", 0.0)
    strict, ref = Twin(cfg), Twin(cfg)
    ref.coasting = False
    for _ in range(900):
        strict.step(1 / 120, pulses)
        ref.step(1 / 120, pulses)
    assert strict.coast_segments == 1 and not strict._coast.ok
    assert strict._quiet and ref._quiet
    np.testing.assert_array_equal(strict.free_mm, ref.free_mm)
    np.testing.assert_allclose(strict.configuration, ref.configuration, atol=1e-10)
