"""Sweep core: grid, Gray order, travel, plan timing, settle detection, and the runner."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hsa_cli.errors import InputError
from hsa_cli.mocap import BodyPose, MocapFrame
from hsa_cli.sweep import (
    Grid,
    SettleDetector,
    SettleSettings,
    digits_from_index,
    drift_rates,
    dwell_settings,
    gray_digits,
    grid_from_range,
    index_from_digits,
    lex_digits,
    move_times_s,
    order_indices,
    plan_sweep,
    travel_deg,
)

# ---------------------------------------------------------------------------------------
# Grid


def test_default_grid_is_7_to_the_4():
    grid = grid_from_range(0, 180, 30)
    assert grid.radices == (7, 7, 7, 7)
    assert grid.n_states == 2401
    assert grid.values_deg[0].tolist() == [0, 30, 60, 90, 120, 150, 180]


def test_grid_per_servo_and_non_dividing_step_stays_below_max():
    grid = grid_from_range([0, 10, 0, 0], [180, 100, 90, 50], [30, 45, 90, 20])
    assert grid.values_deg[1].tolist() == [10, 55, 100]
    assert grid.values_deg[2].tolist() == [0, 90]
    assert grid.values_deg[3].tolist() == [0, 20, 40]  # never past max
    assert grid.n_states == 7 * 3 * 2 * 3


@pytest.mark.parametrize("kwargs, match", [
    ({"step_deg": 0}, "--step"),
    ({"step_deg": -5}, "--step"),
    ({"min_deg": 90, "max_deg": 10}, "--max"),
    ({"min_deg": [0, 0, 0]}, "four"),
    ({"max_deg": math.nan}, "finite"),
    ({"step_deg": 0.01}, "at most 1000"),
])
def test_grid_rejects_bad_input(kwargs, match):
    with pytest.raises(InputError, match=match):
        grid_from_range(**kwargs)


def test_index_theta_round_trip_and_off_grid():
    grid = grid_from_range(0, 180, 30)
    idx = np.arange(grid.n_states)
    theta = grid.theta_from_index(idx)
    assert theta.shape == (2401, 4)
    assert np.array_equal(grid.index_from_theta(theta), idx)
    # lexicographic: A most significant, D fastest
    assert theta[1].tolist() == [0, 0, 0, 30]
    assert theta[7].tolist() == [0, 0, 30, 0]
    assert grid.index_from_theta(np.array([[0, 0, 0, 15]]))[0] == -1


# ---------------------------------------------------------------------------------------
# Orders


def _assert_gray(digits: np.ndarray, radices) -> None:
    n = int(np.prod(radices))
    assert digits.shape == (n, len(radices))
    assert np.all(digits >= 0) and np.all(digits < np.asarray(radices))
    # every combination exactly once
    assert len(np.unique(index_from_digits(digits, radices))) == n
    # every transition: exactly one digit changes, by exactly one
    step = np.abs(np.diff(digits, axis=0))
    assert np.all((step != 0).sum(axis=1) == 1)
    assert np.all(step.sum(axis=1) == 1)


def test_gray_default_grid_moves_one_servo_one_step():
    _assert_gray(gray_digits((7, 7, 7, 7)), (7, 7, 7, 7))
    assert gray_digits((7, 7, 7, 7))[0].tolist() == [0, 0, 0, 0]


@settings(max_examples=60, deadline=None)
@given(st.lists(st.integers(1, 6), min_size=1, max_size=5))
def test_gray_property_any_radices(radices):
    _assert_gray(gray_digits(radices), radices)


@settings(max_examples=30, deadline=None)
@given(st.lists(st.integers(1, 6), min_size=1, max_size=4))
def test_digits_index_round_trip(radices):
    idx = np.arange(int(np.prod(radices)))
    assert np.array_equal(index_from_digits(digits_from_index(idx, radices), radices), idx)
    assert np.array_equal(index_from_digits(lex_digits(radices), radices), idx)


def test_gray_order_on_grid_angles_moves_exactly_one_servo_by_one_step():
    grid = grid_from_range(0, 180, 30)
    theta = grid.theta_from_index(order_indices(grid, "gray"))
    d = np.abs(np.diff(theta, axis=0))
    assert np.all((d > 0).sum(axis=1) == 1)
    assert np.allclose(d.sum(axis=1), 30.0)


def test_unknown_order():
    with pytest.raises(InputError, match="gray, lex"):
        order_indices(grid_from_range(), "random")


# ---------------------------------------------------------------------------------------
# Travel and timing


def test_travel_gray_is_minimal_and_beats_lex():
    grid = grid_from_range(0, 180, 30)
    gray = travel_deg(grid.theta_from_index(order_indices(grid, "gray")))
    lex = travel_deg(grid.theta_from_index(order_indices(grid, "lex")))
    # 2400 transitions, each at least one 30 deg step: gray reaches that lower bound.
    assert gray.sum() == pytest.approx(2400 * 30.0)
    assert lex.sum() > 1.5 * gray.sum()
    # lex: D sweeps 0..180 and jumps back 343 times, 2058 steps of 30 deg + 342 wraps of 180
    assert lex[3] == pytest.approx(6 * 343 * 30 + 342 * 180)


def test_travel_from_start():
    theta = np.array([[30.0, 0, 0, 0], [30, 30, 0, 0]])
    assert travel_deg(theta, np.zeros(4)).tolist() == [30, 30, 0, 0]
    assert travel_deg(theta).tolist() == [0, 30, 0, 0]


def test_move_times_use_largest_step_and_speed():
    theta = np.array([[0.0, 0, 0, 0], [30, 60, 0, 0], [30, 60, 0, 0]])
    t = move_times_s(theta, speed_rpm=10.0)  # 60 deg/s
    assert t.tolist() == pytest.approx([0.0, 1.0, 0.0])
    t = move_times_s(theta, speed_rpm=10.0, start_theta_deg=np.full(4, 60.0))
    assert t[0] == pytest.approx(1.0)


def test_plan_duration_bounds_and_skip():
    grid = grid_from_range(0, 60, 30)  # 81 states
    settle = SettleSettings(window_s=0.2, record_window_s=0.3, max_dwell_s=2.0)
    plan = plan_sweep(grid, "gray")
    lo, hi = plan.duration_bounds_s(speed_rpm=5.0, settle=settle)  # 30 deg/s -> 1 s/step
    assert lo == pytest.approx(80 * 1.0 + 81 * 0.5)
    assert hi == pytest.approx(80 * 1.0 + 81 * 2.3)
    skipped = plan_sweep(grid, "gray", completed=plan.indices[:10].tolist())
    assert skipped.n_states == 71 and skipped.skipped == 10
    assert np.array_equal(skipped.indices, plan.indices[10:])


def test_settle_settings_validation_and_dwell():
    with pytest.raises(InputError, match="window_s"):
        SettleSettings(window_s=0)
    with pytest.raises(InputError, match="max dwell"):
        SettleSettings(window_s=1, record_window_s=1, max_dwell_s=1.5)
    s = dwell_settings("1:8")
    assert (s.window_s, s.record_window_s, s.max_dwell_s) == (0.5, 0.5, 8.0)
    for bad in ("1", "a:b", "3:1", "0:2", "1:2:3"):
        with pytest.raises(InputError, match="--dwell"):
            dwell_settings(bad)


# ---------------------------------------------------------------------------------------
# Settle detection on synthetic streams

RATE_HZ = 100.0


def _frame(i: int, t: float, pos_m, quat=(0.0, 0.0, 0.0, 1.0), platform_valid=True,
           base_valid=True, drop_platform=False) -> MocapFrame:
    bodies = {"base": BodyPose("base", 1, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0, 1.0), base_valid)}
    if not drop_platform:
        bodies["platform"] = BodyPose("platform", 2, tuple(pos_m), tuple(quat), platform_valid)
    return MocapFrame(i, t, t, bodies)


def _run(detector: SettleDetector, frames):
    for f in frames:
        out = detector.feed(f)
        if out is not None:
            return out
    return None


def _stream(t0, duration_s, pos_fn, quat_fn=None, noise_m=0.0, seed=0, **kw):
    rng = np.random.default_rng(seed)
    n = int(duration_s * RATE_HZ)
    for i in range(n):
        t = t0 + i / RATE_HZ
        p = np.asarray(pos_fn(t - t0)) + rng.normal(0, noise_m, 3)
        q = quat_fn(t - t0) if quat_fn else (0.0, 0.0, 0.0, 1.0)
        yield _frame(i, t, p, q, **kw)


def _decay(tau_s, amp_m=0.01):
    return lambda t: (amp_m * math.exp(-t / tau_s), 0.0, 0.12)


SETTLE = SettleSettings(window_s=0.5, position_rate_mm_s=0.5, rotation_rate_deg_s=0.25,
                        record_window_s=1.0, max_dwell_s=8.0)


def test_still_stream_settles_after_one_window_and_records_one_window():
    t0 = 1000.0
    out = _run(SettleDetector(SETTLE, "base", "platform", t0),
               _stream(t0, 5, lambda t: (0, 0, 0.12), noise_m=1e-4))
    assert out.status == "settled" and out.reason == ""
    assert out.t_settled_s == pytest.approx(t0 + 0.5, abs=0.011)
    assert out.t_end_s == pytest.approx(out.t_settled_s + 1.0, abs=0.011)
    times = np.array([f.host_time_s for f in out.frames])
    assert np.all(times > out.t_settled_s) and np.all(times <= out.t_end_s)
    assert len(out.frames) == pytest.approx(100, abs=1)


def test_decaying_motion_settles_only_once_slow():
    t0 = 0.0
    tau = 0.8  # rate = 10 mm/tau*exp(-t/tau): below 0.5 mm/s after t ~ 2.4 s
    out = _run(SettleDetector(SETTLE, "base", "platform", t0),
               _stream(t0, 8, _decay(tau), noise_m=5e-5))
    assert out.status == "settled"
    t_calm = tau * math.log(10.0 / tau / 0.5)
    # The window-averaged rate trails the instantaneous one: settled near, not before, calm.
    assert t_calm - 0.3 < out.t_settled_s < t_calm + 0.6
    rates = drift_rates(np.array([f.host_time_s for f in out.frames]),
                        np.array([f.bodies["platform"].position_m for f in out.frames]),
                        np.array([f.bodies["platform"].quat_xyzw for f in out.frames]))
    assert rates[0] < 0.5


def test_rotation_drift_blocks_settling():
    def quat(t):  # steady 1 deg/s about x
        a = math.radians(1.0 * t) / 2
        return (math.sin(a), 0.0, 0.0, math.cos(a))
    out = _run(SettleDetector(SETTLE, "base", "platform", 0.0),
               _stream(0.0, 9, lambda t: (0, 0, 0.12), quat))
    assert out.status == "timeout"
    assert "max dwell" in out.reason and out.t_settled_s is None
    assert out.t_end_s == pytest.approx(8.0, abs=0.011)
    assert out.rotation_rate_deg_s == pytest.approx(1.0, rel=0.02)


def test_creep_above_threshold_times_out():
    out = _run(SettleDetector(SETTLE, "base", "platform", 0.0),
               _stream(0.0, 9, lambda t: (0.0, 0.0, 0.12 + 0.001 * t)))  # 1 mm/s
    assert out.status == "timeout"
    assert out.position_rate_mm_s == pytest.approx(1.0, rel=0.02)


def test_creep_below_threshold_settles():
    out = _run(SettleDetector(SETTLE, "base", "platform", 0.0),
               _stream(0.0, 9, lambda t: (0.0, 0.0, 0.12 + 0.0002 * t)))  # 0.2 mm/s
    assert out.status == "settled"


def test_bump_during_record_window_restarts_settling():
    def pos(t):  # still, then a 5 mm step at 1.0 s (inside the first record window)
        return (0.005 if t >= 1.0 else 0.0, 0.0, 0.12)
    out = _run(SettleDetector(SETTLE, "base", "platform", 0.0), _stream(0.0, 6, pos))
    assert out.status == "settled"
    assert out.t_settled_s > 1.5  # the first record window (0.5..1.5) was thrown away
    assert all(f.bodies["platform"].position_m[0] == 0.005 for f in out.frames)


@pytest.mark.parametrize("body", ["platform", "base"])
def test_lost_tracking_of_either_body(body):
    kw = {"platform_valid": False} if body == "platform" else {"base_valid": False}
    out = _run(SettleDetector(SETTLE, "base", "platform", 0.0),
               _stream(0.0, 5, lambda t: (0, 0, 0.12), **kw))
    assert out.status == "lost" and f"'{body}'" in out.reason
    assert out.t_end_s == pytest.approx(1.0, abs=0.011)


def test_missing_body_counts_as_lost():
    out = _run(SettleDetector(SETTLE, "base", "platform", 0.0),
               _stream(0.0, 5, lambda t: (0, 0, 0.12), drop_platform=True))
    assert out.status == "lost" and "'platform'" in out.reason


def test_sparse_dropouts_still_settle_but_too_many_do_not():
    frames = list(_stream(0.0, 4, lambda t: (0, 0, 0.12)))
    few = [f if i % 20 else _frame(f.frame_number, f.host_time_s, (0, 0, 0.12),
                                   platform_valid=False) for i, f in enumerate(frames)]
    out = _run(SettleDetector(SETTLE, "base", "platform", 0.0), few)
    assert out.status == "settled"
    # every other frame invalid: never enough valid samples, but never lost for 1 s either
    many = [f if i % 2 else _frame(f.frame_number, f.host_time_s, (0, 0, 0.12),
                                   platform_valid=False) for i, f in enumerate(frames)]
    assert _run(SettleDetector(SETTLE, "base", "platform", 0.0), many) is None


def test_frames_before_still_are_ignored():
    det = SettleDetector(SETTLE, "base", "platform", 10.0)
    assert det.feed(_frame(0, 9.0, (1, 1, 1))) is None
    out = _run(det, _stream(10.0, 3, lambda t: (0, 0, 0.12)))
    assert out.status == "settled"


def test_grid_type_exposed():
    assert isinstance(grid_from_range(), Grid)
