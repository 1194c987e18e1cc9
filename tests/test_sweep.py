"""Sweep core: grid, Gray order, travel, plan timing, settle detection, and the runner."""

from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hsa_cli.clock import FastClock
from hsa_cli.errors import (
    HardwareError,
    InputError,
    MaestroError,
    MocapError,
    RecordingError,
    SafetyError,
    SerialTimeoutError,
)
from hsa_cli.hardware.maestro import DEFAULT_RETRIES
from hsa_cli.hardware.servos import open_servos
from hsa_cli.mocap import BodyPose, MocapFrame
from hsa_cli.model import load_rig
from hsa_cli.recording import RecordingWriter, read_recording
from hsa_cli.sim.config import load_sim_config
from hsa_cli.sim.rig import SimRig
from hsa_cli.sweep import (
    SETTLE_METHODS,
    RunnerSettings,
    SettleDetector,
    SettleSettings,
    SweepProgress,
    SweepRunner,
    completed_states,
    digits_from_index,
    drift_noise,
    drift_rates,
    dwell_settings,
    gray_digits,
    grid_from_range,
    index_from_digits,
    lex_digits,
    move_times_s,
    order_indices,
    plan_sweep,
    resume_set,
    travel_deg,
)
from hsa_cli.sweep_pieces import SweepPiece
from hsa_cli.sweep_recording import resume_piece, state_summary
from tests.sweep_reference import FrameSettleDetector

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


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"step_deg": 0}, "--step"),
        ({"step_deg": -5}, "--step"),
        ({"min_deg": 90, "max_deg": 10}, "--max"),
        ({"min_deg": [0, 0, 0]}, "four"),
        ({"max_deg": math.nan}, "finite"),
        ({"step_deg": 0.01}, "at most 1000"),
    ],
)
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
    settle = SettleSettings(window_s=0.2, record_window_s=0.3, max_dwell_s=2.0, method="wait")
    plan = plan_sweep(grid, "gray")
    lo, hi = plan.duration_bounds_s(speed_rpm=5.0, settle=settle)  # 30 deg/s -> 1 s/step
    assert lo == pytest.approx(80 * 1.0 + 81 * 0.5)
    assert hi == pytest.approx(80 * 1.0 + 81 * 2.3)
    # the model's least dwell: the fit's start plus its shortest window (0.15 + 0.3 s),
    # never above waiting's minimum
    model = dataclasses.replace(settle, method="model")
    assert model.least_dwell_s == pytest.approx(0.45)
    lo_m, hi_m = plan.duration_bounds_s(speed_rpm=5.0, settle=model)
    assert lo_m == pytest.approx(80 * 1.0 + 81 * 0.45) and hi_m == pytest.approx(hi)
    # at full speed "still" comes at the command: the fit starts once the shaft is there
    # (30 deg at 261 deg/s: 0.115 s + 30 ms margin < 0.15 s, so at 0.15 s), not after it
    lo_f, _ = plan.duration_bounds_s(speed_rpm=None, settle=model)
    assert lo_f == pytest.approx(81 * 0.45)
    slow = plan_sweep(grid_from_range(0, 180, 90), "gray")  # 90 deg steps: 0.345 s moves
    lo_90, _ = slow.duration_bounds_s(speed_rpm=None, settle=model)
    assert lo_90 == pytest.approx(80 * (90 / 261.0 + 0.03 + 0.3) + (0.15 + 0.3), rel=1e-3)
    short = dataclasses.replace(model, window_s=0.1, record_window_s=0.1)
    assert short.least_dwell_s == pytest.approx(0.2)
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
    assert s.method == "model" and SETTLE_METHODS == ("model", "wait")
    # --dwell keeps everything else of the base settings, the method too
    w = dwell_settings("2:9", dataclasses.replace(SettleSettings(), method="wait"))
    assert (w.method, w.window_s, w.max_dwell_s) == ("wait", 1.0, 9.0)
    with pytest.raises(InputError, match=r"--settle 'guess': expected one of model, wait"):
        SettleSettings(method="guess")
    for bad, what in (
        ({"model_min_window_s": 0}, "model_min_window_s"),
        ({"model_start_s": -1}, "model_start_s"),
        ({"model_min_window_s": 0.5, "model_max_window_s": 0.4}, "model_max_window_s"),
        ({"model_learn_states": 0}, "model_learn_states"),
    ):
        with pytest.raises(InputError, match=what):
            SettleSettings(**bad)
    for bad in ("1", "a:b", "3:1", "0:2", "1:2:3"):
        with pytest.raises(InputError, match="--dwell"):
            dwell_settings(bad)


# ---------------------------------------------------------------------------------------
# Settle detection on synthetic streams

RATE_HZ = 100.0


def _frame(
    i: int,
    t: float,
    pos_m,
    quat=(0.0, 0.0, 0.0, 1.0),
    platform_valid=True,
    base_valid=True,
    drop_platform=False,
) -> MocapFrame:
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


SETTLE = SettleSettings(
    method="wait",
    window_s=0.5,
    position_rate_mm_s=0.5,
    rotation_rate_deg_s=0.25,
    record_window_s=1.0,
    max_dwell_s=8.0,
)


def test_still_stream_settles_after_one_window_and_records_one_window():
    t0 = 1000.0
    out = _run(
        SettleDetector(SETTLE, "base", "platform", t0),
        _stream(t0, 5, lambda t: (0, 0, 0.12), noise_m=1e-4),
    )
    assert out.status == "settled" and out.reason == ""
    assert out.t_settled_s == pytest.approx(t0 + 0.5, abs=0.011)
    assert out.t_end_s == pytest.approx(out.t_settled_s + 1.0, abs=0.011)
    times = np.array([f.host_time_s for f in out.frames])
    assert times[0] == out.t_settled_s and times[-1] == out.t_end_s  # both ends in
    assert len(out.frames) == pytest.approx(101, abs=1)


def test_decaying_motion_settles_only_once_slow():
    t0 = 0.0
    tau = 0.8  # rate = 10 mm/tau*exp(-t/tau): below 0.5 mm/s after t ~ 2.4 s
    out = _run(
        SettleDetector(SETTLE, "base", "platform", t0), _stream(t0, 8, _decay(tau), noise_m=5e-5)
    )
    assert out.status == "settled"
    t_calm = tau * math.log(10.0 / tau / 0.5)
    # The window-averaged rate trails the instantaneous one: settled near, not before, calm.
    assert t_calm - 0.3 < out.t_settled_s < t_calm + 0.6
    rates = drift_rates(
        np.array([f.host_time_s for f in out.frames]),
        np.array([f.bodies["platform"].position_m for f in out.frames]),
        np.array([f.bodies["platform"].quat_xyzw for f in out.frames]),
    )
    assert rates[0] < 0.5


def test_rotation_drift_blocks_settling():
    def quat(t):  # steady 1 deg/s about x
        a = math.radians(1.0 * t) / 2
        return (math.sin(a), 0.0, 0.0, math.cos(a))

    out = _run(
        SettleDetector(SETTLE, "base", "platform", 0.0),
        _stream(0.0, 9, lambda t: (0, 0, 0.12), quat),
    )
    assert out.status == "timeout"
    assert "max dwell" in out.reason and out.t_settled_s is None
    assert out.t_end_s == pytest.approx(8.0, abs=0.011)
    assert out.rotation_rate_deg_s == pytest.approx(1.0, rel=0.02)


def test_creep_above_threshold_times_out():
    out = _run(
        SettleDetector(SETTLE, "base", "platform", 0.0),
        _stream(0.0, 9, lambda t: (0.0, 0.0, 0.12 + 0.001 * t)),
    )  # 1 mm/s
    assert out.status == "timeout"
    assert out.position_rate_mm_s == pytest.approx(1.0, rel=0.02)


def test_creep_below_threshold_settles():
    out = _run(
        SettleDetector(SETTLE, "base", "platform", 0.0),
        _stream(0.0, 9, lambda t: (0.0, 0.0, 0.12 + 0.0002 * t)),
    )  # 0.2 mm/s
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
    out = _run(
        SettleDetector(SETTLE, "base", "platform", 0.0),
        _stream(0.0, 5, lambda t: (0, 0, 0.12), **kw),
    )
    assert out.status == "lost" and f"'{body}'" in out.reason
    assert out.t_end_s == pytest.approx(1.0, abs=0.011)


def test_missing_body_counts_as_lost():
    out = _run(
        SettleDetector(SETTLE, "base", "platform", 0.0),
        _stream(0.0, 5, lambda t: (0, 0, 0.12), drop_platform=True),
    )
    assert out.status == "lost" and "'platform'" in out.reason


def test_sparse_dropouts_still_settle_but_too_many_do_not():
    frames = list(_stream(0.0, 4, lambda t: (0, 0, 0.12)))
    few = [
        f if i % 20 else _frame(f.frame_number, f.host_time_s, (0, 0, 0.12), platform_valid=False)
        for i, f in enumerate(frames)
    ]
    out = _run(SettleDetector(SETTLE, "base", "platform", 0.0), few)
    assert out.status == "settled"
    # every other frame invalid: never enough valid samples, but never lost for 1 s either
    many = [
        f if i % 2 else _frame(f.frame_number, f.host_time_s, (0, 0, 0.12), platform_valid=False)
        for i, f in enumerate(frames)
    ]
    assert _run(SettleDetector(SETTLE, "base", "platform", 0.0), many) is None


def test_frames_before_still_are_ignored():
    det = SettleDetector(SETTLE, "base", "platform", 10.0)
    assert det.feed(_frame(0, 9.0, (1, 1, 1))) is None
    out = _run(det, _stream(10.0, 3, lambda t: (0, 0, 0.12)))
    assert out.status == "settled"


# ---------------------------------------------------------------------------------------
# Runner with fakes on a FastClock


class FakeServos:
    """Four servos slewing at a fixed rate; faults injected by move number (1-based)."""

    def __init__(self, clock, deg_per_s=600.0):
        self.clock = clock
        self.deg_per_s = deg_per_s
        self.theta0 = np.zeros(4)
        self.target = np.zeros(4)
        self.t0 = clock.now()
        self.t1 = clock.now()
        self.moves = []  # commanded targets in order
        self.move_faults = {}  # move number -> exception raised by move()
        self.error_bits = set()  # move numbers after which check_errors raises
        self.vanish_at = None  # move number at which the port disappears
        self.stops = []
        self.speed_rpm = None

    def positions_deg(self):
        now = self.clock.now()
        if now >= self.t1:
            return self.target.copy()
        f = (now - self.t0) / (self.t1 - self.t0)
        return self.theta0 + f * (self.target - self.theta0)

    def pulses_us(self):
        return 1442.4 + 0.64 * self.positions_deg()

    def degrees_from_pulses(self, pulses_us):
        p = np.asarray(pulses_us, dtype=float)
        return np.where(p > 0, (p - 1442.4) / 0.64, np.nan)

    def set_speed_rpm(self, rpm):
        self.speed_rpm = rpm

    def move(self, theta_deg, speed_rpm=None, wait=False, on_tick=None, tick_s=None):
        theta = np.asarray(theta_deg, dtype=float)
        if np.any(theta < 0) or np.any(theta > 180):
            raise SafetyError("out of range")
        n = len(self.moves) + 1
        if self.vanish_at is not None and n >= self.vanish_at:
            raise HardwareError("Maestro Set Target: port 'fake' failed (device gone)")
        self.moves.append(theta.copy())
        if n in self.move_faults:
            raise self.move_faults[n]
        rate = self.deg_per_s if speed_rpm is None else speed_rpm * 6.0
        self.theta0 = self.positions_deg()
        self.target = theta.copy()
        self.t0 = self.clock.now()
        self.t1 = self.t0 + float(np.max(np.abs(theta - self.theta0))) / rate
        return 1442.4 + 0.64 * theta

    def is_moving(self):
        return self.clock.now() < self.t1

    def check_errors(self):
        if len(self.moves) in self.error_bits:
            self.error_bits.discard(len(self.moves))
            raise MaestroError("Maestro on 'fake' reported Serial signal error (bit 0)")

    def stop(self, mode="hold"):
        self.stops.append(mode)


class FakeMocap:
    """100 Hz frames of a platform whose height follows the servos with a first-order lag.

    ``lost`` (t_from, t_to, body) drop intervals; ``creep_theta``: while the servos sit at
    this target the platform keeps creeping at 2 mm/s (never settles); ``interrupt_after``
    raises KeyboardInterrupt once that many frames were made (a kill at a random point).
    """

    def __init__(self, clock, servos, tau_s=0.05, rate_hz=100.0, seed=0, noise_m=2e-5):
        self.clock, self.servos, self.tau_s, self.dt = clock, servos, tau_s, 1.0 / rate_hz
        self.noise_m = noise_m
        self.t_last = clock.now()
        self.z_m = 0.12
        self.n = 0
        self.rng = np.random.default_rng(seed)
        self.lost = []
        self.creep_theta = None
        self.interrupt_after = None

    def _frame(self, t):
        theta = self.servos.positions_deg()
        z_eq = 0.12 + 1e-4 * theta.mean()
        self.z_m = z_eq + (self.z_m - z_eq) * math.exp(-self.dt / self.tau_s)
        z = self.z_m
        if self.creep_theta is not None and np.allclose(self.servos.target, self.creep_theta):
            z += 0.002 * (t - self.servos.t1)
        x = 1e-5 * theta[0] + self.rng.normal(0, self.noise_m)
        self.n += 1
        bodies = {}
        for name, pos in (("base", (0.0, 0.0, 0.0)), ("platform", (x, 0.0, z))):
            if any(a <= t < b and body == name for a, b, body in self.lost):
                continue
            bodies[name] = BodyPose(name, 1, pos, (0.0, 0.0, 0.0, 1.0), True)
        return MocapFrame(self.n, t, t, bodies)

    def poll(self, timeout_s=0.0):
        if self.interrupt_after is not None and self.n >= self.interrupt_after:
            self.interrupt_after = None
            raise KeyboardInterrupt
        nxt = self.t_last + self.dt
        if nxt > self.clock.now():
            if nxt > self.clock.now() + timeout_s:
                self.clock.sleep(timeout_s)
                return []
            self.clock.advance_to(nxt)
        frames = []
        while self.t_last + self.dt <= self.clock.now() + 1e-12:
            self.t_last += self.dt
            frames.append(self._frame(self.t_last))
        return frames


class FakeWriter:
    def __init__(self):
        self.frames, self.servo_state, self.targets, self.states = [], [], [], []
        self.flushes = 0

    def write_mocap_frame(self, f):
        self.frames.append(f)

    def write_servo_state(self, t, theta, pulse, moving):
        self.servo_state.append((t, np.asarray(theta), np.asarray(pulse), moving))

    def write_servo_targets(self, t, theta, pulse, speed):
        self.targets.append((t, np.asarray(theta), speed))

    def write_sweep_state(self, summary):
        self.states.append(summary)

    def flush(self):
        self.flushes += 1


FAST_SETTLE = SettleSettings(
    method="wait",  # the drift criterion (the model: tests/test_sweep_settle.py)
    window_s=0.2,
    position_rate_mm_s=0.5,
    rotation_rate_deg_s=0.5,
    record_window_s=0.2,
    max_dwell_s=2.0,
    lost_tracking_s=0.3,
)


def _rig(seed=0):
    clock = FastClock()
    servos = FakeServos(clock)
    return clock, servos, FakeMocap(clock, servos, seed=seed), FakeWriter()


def _runner(plan, clock, servos, mocap, writer, **kw):
    settings = RunnerSettings(**{"retries": 2, **kw})
    return SweepRunner(
        plan,
        servos=servos,
        mocap=mocap,
        writer=writer,
        clock=clock,
        summarize=state_summary,
        base_body="base",
        platform_body="platform",
        settle=FAST_SETTLE,
        settings=settings,
    )


SMALL = grid_from_range(0, 60, 30)  # 81 states


def test_runner_visits_every_state_once_in_gray_order_and_records_everything():
    clock, servos, mocap, writer = _rig()
    plan = plan_sweep(SMALL, "gray")
    result = _runner(plan, clock, servos, mocap, writer).run()
    assert result.complete and result.count("settled") == 81 and result.retried == 0
    assert [s["index"] for s in writer.states] == plan.indices.tolist()
    assert [s["step"] for s in writer.states] == list(range(81))
    assert np.array_equal(np.array(servos.moves), plan.theta_deg)
    assert writer.flushes == 0  # virtual clock: the writer's wall-clock rule flushes
    assert len(writer.frames) == mocap.n  # every frame received is written
    t_prev = -math.inf
    for s in writer.states:
        assert s["status"] == "settled" and s["reason"] == "" and s["attempts"] == 1
        assert t_prev <= s["t_start_s"] <= s["t_still_s"] < s["t_settled_s"] < s["t_end_s"]
        t_prev = s["t_end_s"]
        assert s["t_end_s"] - s["t_settled_s"] == pytest.approx(0.2, abs=0.011)
        assert s["n_samples"] == pytest.approx(21, abs=1)
        assert s["platform"]["valid_fraction"] == 1.0
        # the mean platform height is the settled one for this state's angles
        z = 0.12 + 1e-4 * np.mean(s["theta_deg"])
        assert s["platform"]["position_m"][2] == pytest.approx(z, abs=2e-6)
    # servo state: >= 50 Hz while moving, plus every state change
    times = np.array([x[0] for x in writer.servo_state])
    assert len(times) >= 3 * 81
    moving_t = np.array([x[0] for x in writer.servo_state if x[3]])
    gaps = np.diff(moving_t)
    assert np.all(gaps[gaps < 0.1] <= 0.02 + 1e-9)


@pytest.mark.parametrize(("each", "flushes"), [(True, 81), (False, 0), (None, 0)])
def test_runner_flushes_after_each_state_when_asked(each, flushes):
    """On the wall clock (flush_each_state None -> True) a completed state is flushed at
    once; on the virtual clock the writer's own wall-clock rule is left to decide."""
    clock, servos, mocap, writer = _rig()
    plan = plan_sweep(SMALL, "gray")
    result = _runner(plan, clock, servos, mocap, writer, flush_each_state=each).run()
    assert result.count("settled") == 81
    assert writer.flushes == flushes


def test_runner_on_the_wall_clock_flushes_each_state_by_default():
    from hsa_cli.clock import RealClock

    clock, servos, mocap, writer = _rig()
    runner = SweepRunner(
        plan_sweep(SMALL, "gray"),
        servos=servos,
        mocap=mocap,
        summarize=state_summary,
        writer=writer,
        clock=RealClock(),
        base_body="base",
        platform_body="platform",
        settle=FAST_SETTLE,
    )
    assert runner._flush_each_state is True


def test_drift_noise_is_the_drift_a_still_platform_reads_as():
    rng = np.random.default_rng(4)
    t = np.arange(60) / 120.0  # 0.5 s at 120 Hz
    sigma_mm = 0.15
    q = np.tile([0.0, 0.0, 0.0, 1.0], (60, 1))
    expected = math.sqrt(3) * sigma_mm / math.sqrt(((t - t.mean()) ** 2).sum())
    got, reads = [], []
    for _ in range(200):
        p = rng.normal(0, sigma_mm / 1000, (60, 3)) + [0.1, 0.8, -0.3]
        got.append(drift_noise(t, p, q)[0])
        reads.append(drift_rates(t, p, q)[0])
    assert np.mean(got) == pytest.approx(expected, rel=0.05)
    # ... and it is what drift_rates reads on a still platform (RMS)
    assert math.sqrt(np.mean(np.square(reads))) == pytest.approx(expected, rel=0.15)
    # a clean steady drift is not noise
    p = np.column_stack([t * 1e-3, np.zeros(60), np.zeros(60)])
    assert drift_noise(t, p, q)[0] < 1e-9 and drift_rates(t, p, q)[0] == pytest.approx(1.0)
    assert math.isnan(drift_noise(t[:3], p[:3], q[:3])[0])


@pytest.mark.parametrize(("noise_m", "hint"), [(1e-3, True), (2e-5, False)])
def test_a_noise_limited_timeout_says_so(noise_m, hint):
    clock = FastClock()
    servos = FakeServos(clock)
    mocap = FakeMocap(clock, servos, noise_m=noise_m)
    writer = FakeWriter()
    if not hint:
        mocap.creep_theta = np.zeros(4)  # a real drift (2 mm/s) at the first state
    plan = plan_sweep(grid_from_range(0, 30, 30), "gray")
    result = _runner(plan, clock, servos, mocap, writer, retries=0).run()
    first = writer.states[0]
    assert first["status"] == "timeout", first
    assert ("tracking noise alone" in first["reason"]) is hint, first["reason"]
    if hint:
        assert "--settle-window" in first["reason"]
    assert result.planned == 16


def test_runner_progress_hooks_and_result_timing():
    clock, servos, mocap, writer = _rig()
    seen = []

    class P(SweepProgress):
        def state_started(self, k, index, theta, attempt):
            seen.append(("start", k, attempt))

        def state_done(self, k, summary):
            seen.append(("done", k, summary["status"]))

    plan = plan_sweep(grid_from_range(0, 30, 30), "lex")
    r = SweepRunner(
        plan,
        servos=servos,
        mocap=mocap,
        writer=writer,
        clock=clock,
        summarize=state_summary,
        base_body="base",
        platform_body="platform",
        settle=FAST_SETTLE,
        progress=P(),
    ).run()
    assert seen[:2] == [("start", 0, 1), ("done", 0, "settled")] and len(seen) == 32
    timing = r.timing()
    assert 0.2 <= timing["settle_mean_s"] < 0.5 and timing["elapsed_s"] > 16 * 0.4


def test_maestro_error_bits_are_retried_and_the_state_still_settles():
    clock, servos, mocap, writer = _rig()
    servos.error_bits = {3}
    result = _runner(plan_sweep(SMALL, "gray"), clock, servos, mocap, writer).run()
    s = writer.states[2]
    assert s["status"] == "settled" and s["attempts"] == 2
    assert "Serial signal error" in s["faults"][0]
    assert result.retried == 1 and result.count("settled") == 81


def test_serial_timeouts_exhaust_retries_and_mark_bad_never_good():
    clock, servos, mocap, writer = _rig()
    servos.move_faults = {
        n: SerialTimeoutError("Maestro Get Position: timed out") for n in (5, 6, 7)
    }
    result = _runner(plan_sweep(SMALL, "gray"), clock, servos, mocap, writer).run()
    s = writer.states[4]
    assert s["status"] == "bad" and s["attempts"] == 3 and "timed out" in s["reason"]
    assert "earlier" in s["reason"] and s["n_samples"] == 0
    assert np.all(np.isnan(s["platform"]["position_m"]))  # no data, never a fake mean
    assert result.count("bad") == 1 and result.count("settled") == 80 and result.complete


def test_lost_tracking_of_platform_is_retried():
    clock, servos, mocap, writer = _rig()
    t0 = clock.now()
    mocap.lost = [(t0 + 0.05, t0 + 1.5, "platform")]  # hides the first state's attempts
    _runner(plan_sweep(SMALL, "gray"), clock, servos, mocap, writer, retries=5).run()
    s = writer.states[0]
    assert s["status"] == "settled" and s["attempts"] > 1
    assert all("lost tracking of body 'platform'" in f for f in s["faults"])
    assert s["t_settled_s"] > t0 + 1.5


def test_lost_tracking_of_base_for_good_marks_bad_and_run_stops_after_many():
    clock, servos, mocap, writer = _rig()
    mocap.lost = [(clock.now() + 10.0, math.inf, "base")]
    result = _runner(
        plan_sweep(SMALL, "gray"), clock, servos, mocap, writer, retries=1, max_consecutive_bad=3
    ).run()
    bad = [s for s in writer.states if s["status"] == "bad"]
    assert len(bad) == 3 and all("'base'" in s["reason"] for s in bad)
    assert isinstance(result.error, HardwareError) and "3 states in a row" in str(result.error)
    assert not result.complete
    # the good ones before are good; nothing after the stop
    assert all(s["status"] == "settled" for s in writer.states[:-3])


def test_never_settling_state_times_out_after_retries():
    clock, servos, mocap, writer = _rig()
    plan = plan_sweep(SMALL, "gray")
    mocap.creep_theta = plan.theta_deg[7]
    _runner(plan, clock, servos, mocap, writer, retries=1).run()
    s = writer.states[7]
    assert s["status"] == "timeout" and s["attempts"] == 2 and "max dwell" in s["reason"]
    assert s["t_settled_s"] is None
    assert s["position_rate_mm_s"] == pytest.approx(2.0, rel=0.05)
    assert [x["status"] for x in writer.states].count("settled") == 80


def test_mocap_stream_that_goes_silent_is_a_fault():
    clock, servos, mocap, writer = _rig()

    class Silent(FakeMocap):
        def poll(self, timeout_s=0.0):
            if self.n < 300:
                return super().poll(timeout_s)
            self.clock.sleep(timeout_s)
            return []

    mocap = Silent(clock, servos)
    r = _runner(
        plan_sweep(SMALL, "gray"), clock, servos, mocap, writer, retries=0, max_consecutive_bad=2
    ).run()
    bad = [s for s in writer.states if s["status"] == "bad"]
    assert len(bad) == 2 and "no motion-capture frames" in bad[0]["reason"]
    assert r.error is not None and len(writer.states) > 2


def test_preflight_refuses_a_silent_stream_or_missing_body_before_moving():
    clock, servos, mocap, writer = _rig()

    class Silent(FakeMocap):
        def poll(self, timeout_s=0.0):
            self.clock.sleep(timeout_s)
            return []

    r = _runner(plan_sweep(SMALL), clock, servos, Silent(clock, servos), writer).run()
    assert isinstance(r.error, MocapError) and "no motion-capture frames" in str(r.error)
    assert servos.moves == [] and writer.states == []
    clock, servos, mocap, writer = _rig()
    r = SweepRunner(
        plan_sweep(SMALL),
        servos=servos,
        mocap=mocap,
        writer=writer,
        clock=clock,
        summarize=state_summary,
        base_body="base",
        platform_body="Platform1",
        settle=FAST_SETTLE,
    ).run()
    assert isinstance(r.error, MocapError) and "Platform1" in str(r.error)
    assert "'platform'" in str(r.error) and servos.moves == []


def test_vanished_port_ends_run_without_summary_for_the_state_in_flight():
    clock, servos, mocap, writer = _rig()
    servos.vanish_at = 10
    result = _runner(plan_sweep(SMALL, "gray"), clock, servos, mocap, writer).run()
    assert isinstance(result.error, HardwareError) and "device gone" in str(result.error)
    assert len(writer.states) == 9 and all(s["status"] == "settled" for s in writer.states)


def test_a_summary_is_written_while_the_next_move_runs():
    """The write and flush of a state's summary overlap the next move: they come right
    after its command, not before it (the last state's at the end of the run)."""
    clock, servos, mocap, writer = _rig()
    events = []
    writer.write_servo_targets = lambda t, th, p, sp: events.append(("cmd", tuple(th)))
    writer.write_sweep_state = lambda s: events.append(("state", tuple(s["theta_deg"])))
    plan = plan_sweep(grid_from_range(0, 30, 30), "gray")
    result = _runner(plan, clock, servos, mocap, writer, flush_each_state=True).run()
    assert result.complete and len(result.summaries) == 16
    want = [("cmd", tuple(plan.theta_deg[0]))]
    for k in range(1, 16):
        want += [("cmd", tuple(plan.theta_deg[k])), ("state", tuple(plan.theta_deg[k - 1]))]
    assert events == [*want, ("state", tuple(plan.theta_deg[15]))]
    assert writer.flushes == 16


def test_a_summary_that_cannot_be_written_is_the_state_to_redo():
    """The disk fills while the previous summary is written (after the next command): the
    run ends, the servos stop, and stopped_at names the state without a summary."""
    clock, servos, mocap, writer = _rig()
    plan = plan_sweep(grid_from_range(0, 30, 30), "gray")
    written = []

    def write(s):
        if len(written) == 5:
            raise RecordingError("disk full")
        written.append(s)

    writer.write_sweep_state = write
    result = _runner(plan, clock, servos, mocap, writer).run()
    assert isinstance(result.error, RecordingError) and len(result.summaries) == 5
    assert servos.stops and result.stopped_at["step"] == 5
    assert result.stopped_at["index"] == int(plan.indices[5])


def test_safety_refusal_ends_the_run():
    clock, servos, mocap, writer = _rig()
    plan = plan_sweep(grid_from_range(150, 210, 30), "gray")  # past the fake's 180 limit
    result = _runner(plan, clock, servos, mocap, writer).run()
    assert isinstance(result.error, SafetyError)
    assert all(s["status"] == "settled" for s in writer.states)


def test_ctrl_c_stops_servos_and_keeps_completed_states():
    clock, servos, mocap, writer = _rig()
    mocap.interrupt_after = 500
    result = _runner(plan_sweep(SMALL, "gray"), clock, servos, mocap, writer).run()
    assert result.interrupted and servos.stops == ["hold"]
    assert 0 < len(writer.states) < 81


@pytest.mark.parametrize("seed", range(4))
def test_kill_and_resume_at_random_points_never_repeats_or_loses_a_state(seed):
    rng = np.random.default_rng(seed)
    plan = plan_sweep(SMALL, "gray")
    done_recs = []
    clock, servos, mocap, writer = _rig(seed)
    for _piece in range(3):  # up to two interruptions, then run to the end
        completed = completed_states(
            [SweepPiece.from_metadata(f"piece {i}", {}, w.states) for i, w in enumerate(done_recs)],
            SMALL,
        )
        piece_plan = plan_sweep(SMALL, "gray", completed)
        writer = FakeWriter()
        mocap.interrupt_after = mocap.n + int(rng.integers(50, 3000)) if _piece < 2 else None
        _runner(piece_plan, clock, servos, mocap, writer).run()
        done_recs.append(writer)
    all_idx = [s["index"] for w in done_recs for s in w.states]
    assert sorted(all_idx) == list(range(81))  # every state exactly once
    # and still in Gray order across the pieces
    assert all_idx == plan.indices.tolist()


def test_completed_states_checks_grid_and_redo_bad():
    grid = SMALL
    good = {"index": 5, "theta_deg": grid.theta_from_index(5)[0].tolist(), "status": "settled"}
    bad = {"index": 6, "theta_deg": grid.theta_from_index(6)[0].tolist(), "status": "bad"}
    rec = SweepPiece.from_metadata(
        "r.mcap", {"sweep_grid": json.dumps(grid.describe())}, [good, bad]
    )
    assert set(completed_states([rec], grid)) == {5, 6}
    assert set(completed_states([rec], grid, redo_bad=True)) == {5}
    with pytest.raises(InputError, match="different grid"):
        completed_states([rec], grid_from_range(0, 90, 30))
    wrong = SweepPiece.from_metadata("w.mcap", {}, [{**good, "theta_deg": [1, 2, 3, 4]}])
    with pytest.raises(RecordingError, match="not on this sweep's grid"):
        completed_states([wrong], grid)
    with pytest.raises(RecordingError, match="x.mcap: no sweep-state messages"):
        completed_states([SweepPiece.from_metadata("x.mcap", {}, [])], grid)


def test_resume_set_lists_empty_pieces_and_names_malformed_fields():
    grid = SMALL
    meta = {"sweep_grid": json.dumps(grid.describe())}
    good = {"index": 5, "theta_deg": grid.theta_from_index(5)[0].tolist(), "status": "settled"}

    def rec(label, *states):
        return SweepPiece.from_metadata(label, meta, list(states))

    got = resume_set([rec("a.mcap", good), rec("empty.mcap")], grid)
    assert set(got.done) == {5} and got.used == ["a.mcap"] and got.empty == ["empty.mcap"]
    n = grid.n_states
    for state, needle in (
        ({**good, "index": "5"}, "field 'index' = '5', expected an integer state index"),
        ({**good, "index": True}, "field 'index' = True"),
        ({**good, "index": 5.0}, "field 'index' = 5.0"),
        ({**good, "index": 10**40}, f"is not on this sweep's grid (expected 0..{n - 1}"),
        ({**good, "index": -1}, "field 'index' = -1 is not on this sweep's grid"),
        ({**good, "theta_deg": [0, 0]}, "field 'theta_deg' = [0, 0], expected 4 finite"),
        ({**good, "theta_deg": [0, 0, 0, None]}, "field 'theta_deg' = [0, 0, 0, None]"),
        ({**good, "theta_deg": "x" * 10_000}, "field 'theta_deg' = 'xxxxx"),
        ({**good, "status": "fine"}, "field 'status' = 'fine', expected one of settled"),
        ({k: v for k, v in good.items() if k != "status"}, "field 'status' = None"),
        ([1, 2], "/sweep/state message 2: [1, 2] is not an object"),
    ):
        with pytest.raises(RecordingError) as info:
            resume_set([rec("p.mcap", good, state)], grid)
        text = str(info.value)
        assert text.startswith("p.mcap: /sweep/state message 2: ") and needle in text, text
        assert len(text) < 200 and "\n" not in text  # bounded, one line


# ---------------------------------------------------------------------------------------
# The runner on the simulated rig: the real Maestro driver against the byte-level
# emulator, the twin's mocap, a real MCAP file. A quick twin (short creep, 30 Hz mocap) so
# these stay fast; the physics is the same code.


SIM_SETTLE = SettleSettings(
    method="wait",  # the drift criterion (the model: tests/test_sweep_settle.py)
    window_s=0.3,
    record_window_s=0.2,
    position_rate_mm_s=1.0,
    rotation_rate_deg_s=0.5,
    max_dwell_s=3.0,
)


def _sim(seed=1):
    rig = load_rig()
    clock = FastClock()
    cfg = load_sim_config().replace(
        seed=seed,
        mocap_rate_hz=30.0,
        tick_hz=60.0,
        creep_time_constant_s=0.05,
        position_noise_mm=0.02,
        rotation_noise_deg=0.01,
    )
    sim = SimRig(rig, cfg, clock=clock)
    return rig, clock, sim, open_servos(sim.port_url, rig, clock)


def _sim_run(path, plan, rig, clock, sim, servos, progress=None, retries=2):
    with RecordingWriter(
        path, rig=rig, simulated=True, clock=clock, metadata={"sweep_grid": plan.grid.describe()}
    ) as w:
        return SweepRunner(
            plan,
            servos=servos,
            mocap=sim.mocap,
            writer=w,
            clock=clock,
            summarize=state_summary,
            base_body=rig.base_body,
            platform_body=rig.platform_body,
            settle=SIM_SETTLE,
            settings=RunnerSettings(retries=retries),
            progress=progress,
        ).run()


GRID90 = grid_from_range(0, 180, 90)  # 81 states


def test_sim_sweep_writes_every_state_in_gray_order_to_mcap(tmp_path):
    rig, clock, sim, servos = _sim()
    plan = plan_sweep(GRID90, "gray")
    result = _sim_run(tmp_path / "s.mcap", plan, rig, clock, sim, servos)
    assert result.complete and result.count("settled") == 81
    rec = read_recording(tmp_path / "s.mcap")
    states = rec.sweep_states
    assert [s["index"] for s in states] == plan.indices.tolist()
    assert all(s["status"] == "settled" and s["n_samples"] >= 5 for s in states)
    # every frame the source delivered is in the file; servo state too
    assert len(rec.pose(rig.platform_body)) == sim.mocap.stats.frames
    assert len(rec.servo_state) >= 3 * 81 and len(rec.servo_targets) == 81
    # the recorded servo angles at the end of each state are the commanded ones
    # (quarter-us rounding: within 0.4 deg)
    st = rec.servo_state
    for s in states[::10]:
        i = np.searchsorted(st.time_s, s["t_end_s"]) - 1
        assert np.allclose(st.theta_deg[i], s["theta_deg"], atol=0.4)
    # the platform really moved with the angles: extending all four raises it (world +y)
    z = {tuple(s["theta_deg"]): s["platform"]["position_m"][1] for s in states}
    assert z[(180.0,) * 4] - z[(0.0,) * 4] > 0.015


def test_sim_faults_injected_through_the_emulator(tmp_path):
    rig, clock, sim, servos = _sim()
    emu = sim.emulator

    class Inject(SweepProgress):
        def state_started(self, k, index, theta, attempt):
            if attempt == 1 and k == 3:
                emu.inject_errors(0x0001)  # serial signal error bit
            if attempt == 1 and k == 6:
                # replies lost on the wire: the driver retries a query (1 + DEFAULT_RETRIES
                # tries, each failure followed by a Get Errors resync that may be lost too)
                # before a serial timeout reaches the runner, which retries the state
                emu.drop_replies(3 * (1 + DEFAULT_RETRIES))
            if k == 9:
                emu.vanish()  # the USB cable is pulled

    result = _sim_run(
        tmp_path / "f.mcap", plan_sweep(GRID90, "gray"), rig, clock, sim, servos, progress=Inject()
    )
    rec = read_recording(tmp_path / "f.mcap")
    states = rec.sweep_states
    assert len(states) == 9  # state 9 in flight when the port vanished: no summary
    assert isinstance(result.error, HardwareError)
    assert states[3]["attempts"] == 2 and "error" in states[3]["faults"][0].lower()
    assert states[6]["attempts"] == 2 and "reply" in states[6]["faults"][0]
    assert all(s["status"] == "settled" for s in states)
    assert sum(s["attempts"] > 1 for s in states) == 2


@pytest.mark.parametrize("seed", [11, 12])
def test_sim_interrupt_and_resume_from_the_file(tmp_path, seed):
    rng = np.random.default_rng(seed)
    stop_at = int(rng.integers(1, 80))
    rig, clock, sim, servos = _sim(seed)

    class CtrlC(SweepProgress):
        def state_started(self, k, index, theta, attempt):
            if k == stop_at:
                raise KeyboardInterrupt

    first = _sim_run(
        tmp_path / "a.mcap", plan_sweep(GRID90, "gray"), rig, clock, sim, servos, progress=CtrlC()
    )
    assert first.interrupted and len(first.summaries) == stop_at
    rec_a = read_recording(tmp_path / "a.mcap")
    done = completed_states([resume_piece(rec_a)], GRID90)
    rest = plan_sweep(GRID90, "gray", done)
    assert rest.skipped == stop_at
    second = _sim_run(tmp_path / "b.mcap", rest, rig, clock, sim, servos)
    assert second.complete
    idx = [s["index"] for r in (rec_a, read_recording(tmp_path / "b.mcap")) for s in r.sweep_states]
    assert sorted(idx) == list(range(81)) and idx == plan_sweep(GRID90).indices.tolist()


def test_request_stop_is_honoured_at_a_safe_point_and_a_second_one_interrupts_at_once():
    clock, servos, mocap, writer = _rig()
    plan = plan_sweep(SMALL, "gray")
    runner = _runner(plan, clock, servos, mocap, writer)
    answers = []

    class StopAt5(SweepProgress):
        def state_started(self, k, index, theta, attempt):
            if k == 5:
                answers.append(runner.request_stop())  # like the first Ctrl-C / SIGTERM
                answers.append(runner.request_stop())  # a second one

    runner.progress = StopAt5()
    result = runner.run()
    assert answers == [False, True]
    assert result.interrupted and len(writer.states) == 5 and servos.stops == ["hold"]
    assert len(servos.moves) == 5  # the state in flight was not even commanded


def test_request_stop_during_a_blocking_move_asks_to_interrupt_now():
    clock, servos, mocap, writer = _rig()
    runner = _runner(plan_sweep(SMALL, "gray"), clock, servos, mocap, writer)
    seen = []
    real_move = servos.move

    def move(theta, speed_rpm=None, wait=False, **kw):
        seen.append(runner.request_stop())
        return real_move(theta, speed_rpm, wait, **kw)

    servos.move = move
    result = runner.run()
    assert seen == [True] and result.interrupted and writer.states == []


def test_servos_that_never_report_still_are_a_fault_then_retried():
    clock, servos, mocap, writer = _rig()
    real_is_moving = servos.is_moving
    stuck = {"move": 4}

    def is_moving():
        return True if len(servos.moves) == stuck["move"] else real_is_moving()

    servos.is_moving = is_moving
    _runner(plan_sweep(SMALL, "gray"), clock, servos, mocap, writer).run()
    s = writer.states[3]
    assert s["status"] == "settled" and s["attempts"] == 2
    assert "still moving" in s["faults"][0]


def test_sim_occlusions_are_retried_and_never_pass_as_settled(tmp_path):
    rig, clock, sim, servos = _sim(seed=5)
    # long occlusion episodes of either body (mean 1.5 s at 30 Hz), a quarter of the time
    sim.mocap_model = type(sim.mocap_model)(
        sim.config.replace(untracked_fraction=0.25, untracked_mean_frames=45.0),
        sim.twin,
        rig.base_body,
        rig.platform_body,
    )
    result = _sim_run(
        tmp_path / "o.mcap", plan_sweep(GRID90, "gray"), rig, clock, sim, servos, retries=1
    )
    states = read_recording(tmp_path / "o.mcap").sweep_states
    assert result.retried > 0
    assert any("lost tracking" in f for s in states for f in s["faults"])
    for s in states:
        if s["status"] == "settled":
            assert s["base"]["valid_fraction"] >= 0.9
            assert s["platform"]["valid_fraction"] >= 0.9
        else:
            assert s["reason"]


# ---------------------------------------------------------------------------------------
# The batched detector decides exactly like the per-frame reference


def _outcome_key(out):
    if out is None:
        return None
    return (
        out.status,
        out.t_settled_s,
        out.t_end_s,
        [f.frame_number for f in out.frames] if out.status == "settled" else None,
    )


@pytest.mark.parametrize("case", ["still", "decay", "bump", "lost", "sparse", "creep"])
@pytest.mark.parametrize("seed", [0, 1])
def test_batched_detector_matches_the_per_frame_reference(case, seed):
    def bump(t):
        return (0.005 if t >= 1.0 else 0.0, 0.0, 0.12)

    streams = {
        "still": lambda: _stream(0.0, 5, lambda t: (0, 0, 0.12), noise_m=1e-4, seed=seed),
        "decay": lambda: _stream(0.0, 8, _decay(0.8), noise_m=5e-5, seed=seed),
        "bump": lambda: _stream(0.0, 6, bump, seed=seed),
        "lost": lambda: _stream(0.0, 5, lambda t: (0, 0, 0.12), platform_valid=False),
        "sparse": lambda: [
            f
            if i % 7
            else _frame(f.frame_number, f.host_time_s, (0, 0, 0.12), platform_valid=False)
            for i, f in enumerate(_stream(0.0, 4, lambda t: (0, 0, 0.12), noise_m=1e-4, seed=seed))
        ],
        "creep": lambda: _stream(0.0, 9, lambda t: (0.0, 0.0, 0.12 + 0.001 * t)),
    }
    ref = _run(FrameSettleDetector(SETTLE, "base", "platform", 0.0), streams[case]())
    frames = list(streams[case]())
    rng = np.random.default_rng(seed)
    det = SettleDetector(SETTLE, "base", "platform", 0.0)
    out, i = None, 0
    while out is None and i < len(frames):
        n = int(rng.integers(1, 80))
        out = det.feed_many(frames[i : i + n])
        i += n
    assert _outcome_key(out) == _outcome_key(ref)
    if ref is not None:
        assert out.position_rate_mm_s == pytest.approx(
            ref.position_rate_mm_s, rel=1e-6, nan_ok=True
        )


def test_sim_host_stepped_slow_moves_log_servo_state_at_50_hz_and_keep_mocap(tmp_path):
    rig, clock, sim, servos = _sim()
    plan = plan_sweep(grid_from_range(0, 30, 30), "gray")  # 16 states, 30 deg moves
    path = tmp_path / "slow.mcap"
    with RecordingWriter(
        path, rig=rig, simulated=True, clock=clock, metadata={"sweep_grid": plan.grid.describe()}
    ) as w:
        result = SweepRunner(
            plan,
            servos=servos,
            mocap=sim.mocap,
            writer=w,
            clock=clock,
            summarize=state_summary,
            base_body=rig.base_body,
            platform_body=rig.platform_body,
            settle=SIM_SETTLE,
            settings=RunnerSettings(speed_rpm=3.0),
        ).run()
    assert servos.last_mode == "host"  # 3 rpm: the servo layer streams the ramp itself
    assert result.complete and result.count("settled") == 16
    rec = read_recording(path)
    st, targets = rec.servo_state, rec.servo_targets
    poses = rec.pose(rig.platform_body).time_s
    for k, s in enumerate(rec.sweep_states[1:], start=1):
        t0, t1 = targets.time_s[k], s["t_still_s"]
        assert t1 - t0 > 1.6  # 30 deg at 18 deg/s
        ts = st.time_s[(st.time_s >= t0) & (st.time_s <= t1)]
        assert ts[0] - t0 < 0.021 and np.diff(ts).max() < 0.021  # >= 50 Hz through the move
        during = poses[(poses > t0) & (poses < t1)]
        assert len(during) >= 0.9 * 30 * (t1 - t0)  # 30 Hz mocap kept flowing
    assert len(poses) == sim.mocap.stats.frames


def test_sim_batching_changes_no_decision_and_no_rig_time(tmp_path):
    # Batches of up to the record window against 10 ms ones: the same states settle at
    # the same frames, so the summaries (times included) are identical.
    plan = plan_sweep(grid_from_range(0, 180, 180), "gray")  # 16 states, 180 deg moves
    runs = []
    for batch_s in (0.2, 0.01):
        rig, clock, sim, servos = _sim(seed=4)
        with RecordingWriter(
            tmp_path / f"b{batch_s}.mcap", rig=rig, simulated=True, clock=clock
        ) as w:
            runs.append(
                SweepRunner(
                    plan,
                    servos=servos,
                    mocap=sim.mocap,
                    writer=w,
                    summarize=state_summary,
                    clock=clock,
                    base_body=rig.base_body,
                    platform_body=rig.platform_body,
                    settle=SIM_SETTLE,
                    settings=RunnerSettings(batch_s=batch_s),
                ).run()
            )
    a, b = (r.summaries for r in runs)
    assert len(a) == 16 and all(s["status"] == "settled" for s in a)
    assert [(s["t_settled_s"], s["t_end_s"], s["n_samples"]) for s in a] == [
        (s["t_settled_s"], s["t_end_s"], s["n_samples"]) for s in b
    ]
    assert runs[0].t_end_s == runs[1].t_end_s
