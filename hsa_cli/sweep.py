"""The sweep: the state grid, its visiting order, the plan, settle detection and the runner.

Pure parts first (no I/O, no clock): the grid of servo angles (default 0..180 deg in 30 deg
steps on each of A, B, C, D: 7^4 = 2401 states), the visiting order (``gray``: a reflected
mixed-radix Gray code, every transition moves exactly one servo by one step; ``lex``), the
servo travel and expected duration of a plan, and ``SettleDetector``, a small state machine
fed ``MocapFrame`` objects that decides when the platform has settled and which samples
belong to the state.

Then ``SweepRunner``: drives injected servos, mocap source, recording writer and clock
through the plan, retrying faulty states and marking them bad with a reason.

State numbering: a state's ``index`` is its position in the grid in lexicographic order
(A most significant, D fastest), whatever the visiting order, so recordings made in gray
and lex order (or resumed in pieces) name the same state by the same number.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

from hsa_cli import settle_model as sm
from hsa_cli.errors import (
    HardwareError,
    HsaError,
    InputError,
    MaestroError,
    MocapError,
    SafetyError,
    SerialTimeoutError,
)
from hsa_cli.mocap import MocapFrame
from hsa_cli.protocols import Clock, MocapSource, ServoPort, SweepSink, VirtualClock
from hsa_cli.recorder import Recorder
from hsa_cli.rotations import rotvec_relative
from hsa_cli.servo_stop import stop_servos

# STATUSES: the outcome of a state in its hsa.SweepState summary; SweepPiece: one earlier
# recording of a sweep, as --resume gives it (the one piece type and merge rule)
from hsa_cli.sweep_pieces import STATUSES as STATUSES
from hsa_cli.sweep_pieces import SweepPiece, merge_sweep_pieces

ORDERS = ("gray", "lex")
# The model's fit starts at least this long after the move's expected end (the shaft's
# arrival; at full speed the Maestro reports "still" when the pulse is set).
SHAFT_MARGIN_S = 0.03
# The model's estimate is accepted when this many standard deviations of its uncertainty
# are within SettleSettings.model_tolerance (about 95 %).
MODEL_CONFIDENCE_SD = 2.0
# How a state's settled pose is found (SettleSettings.method): "model" predicts it from
# the early creep decay (hsa_cli.settle_model), falling back to "wait" (the drift
# criterion, SettleDetector) when the decay does not fit.
SETTLE_METHODS = ("model", "wait")
# How a state's pose was obtained (its summary's settle_method): the model's estimate, the
# drift criterion with --settle wait, or the drift criterion after the model could not be
# used (hsa.SweepState.json lists the same).
SETTLE_OUTCOMES = ("model", "wait", "fallback")
LOG_FRAMES = ("all", "window", "none")

# Speed assumed for planning when no --speed-rpm is given (the Maestro then does not limit
# the pulse ramp and the servo moves at its own top speed). Hitec HS-785HB at 6 V:
# 1.38 s per 360 deg, i.e. ~43.5 rpm.
NOMINAL_FULL_SPEED_RPM = 60.0 / 1.38

DEG_PER_S_PER_RPM = 6.0  # 1 rpm = 360 deg / 60 s


# ---------------------------------------------------------------------------------------
# Grid


@dataclass(frozen=True)
class Grid:
    """The angles each servo visits: ``values_deg[j]`` is servo j's (A..D) ascending list.

    The states are the Cartesian product, numbered lexicographically (A most significant).
    """

    values_deg: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]

    @property
    def radices(self) -> tuple[int, ...]:
        """Number of angles per servo, (4,)."""
        return tuple(len(v) for v in self.values_deg)

    @property
    def n_states(self) -> int:
        return int(np.prod(self.radices))

    def theta_from_index(self, index: np.ndarray | Sequence[int] | int) -> np.ndarray:
        """Grid indices (N,) -> servo angles (N, 4) deg."""
        digits = digits_from_index(np.atleast_1d(np.asarray(index, dtype=np.int64)), self.radices)
        return np.stack([self.values_deg[j][digits[:, j]] for j in range(4)], axis=1)

    def index_from_theta(self, theta_deg: np.ndarray, tol_deg: float = 1e-6) -> np.ndarray:
        """Servo angles (N, 4) deg -> grid indices (N,); -1 where a row is not on the grid."""
        theta = np.atleast_2d(np.asarray(theta_deg, dtype=float))
        digits = np.empty(theta.shape, dtype=np.int64)
        on_grid = np.ones(len(theta), dtype=bool)
        for j in range(4):
            dist = np.abs(theta[:, j, None] - self.values_deg[j][None, :])
            digits[:, j] = np.argmin(dist, axis=1)
            on_grid &= dist[np.arange(len(theta)), digits[:, j]] <= tol_deg
        index = index_from_digits(digits, self.radices)
        return np.where(on_grid, index, -1)

    def describe(self) -> dict[str, Any]:
        """Plain-data description (stored in recording metadata, compared on resume)."""
        return {"values_deg": [v.tolist() for v in self.values_deg]}


def _per_servo(value: float | Sequence[float], name: str) -> np.ndarray:
    arr = (
        np.broadcast_to(np.asarray(value, dtype=float), (4,))
        if np.ndim(value) == 0
        else np.asarray(value, dtype=float)
    )
    if arr.shape != (4,):
        raise InputError(f"{name} = {value!r}: expected one number or four (A, B, C, D)")
    if not np.all(np.isfinite(arr)):
        raise InputError(f"{name} = {value!r}: expected finite numbers")
    return arr


def grid_from_range(
    min_deg: float | Sequence[float] = 0.0,
    max_deg: float | Sequence[float] = 180.0,
    step_deg: float | Sequence[float] = 30.0,
) -> Grid:
    """The grid ``min, min+step, ... <= max`` per servo (each argument scalar or (4,) deg).

    The last value is ``max`` itself when the step divides the range; otherwise the grid
    stops at the last step below ``max`` (never beyond it: max is a safety limit).
    """
    lo, hi, step = (
        _per_servo(min_deg, "--min"),
        _per_servo(max_deg, "--max"),
        _per_servo(step_deg, "--step"),
    )
    values = []
    for j, name in enumerate("ABCD"):
        if step[j] <= 0:
            raise InputError(
                f"--step = {step[j]:g} for servo {name}: expected a positive step in degrees"
            )
        if hi[j] < lo[j]:
            raise InputError(
                f"--max = {hi[j]:g} is below --min = {lo[j]:g} for servo {name}: "
                "expected min <= max"
            )
        n = int(math.floor((hi[j] - lo[j]) / step[j] + 1e-9)) + 1
        if n > 1000:
            raise InputError(
                f"--step = {step[j]:g} gives {n} angles for servo {name}: expected at most 1000"
            )
        v = lo[j] + step[j] * np.arange(n)
        v[-1] = min(v[-1], hi[j])  # no rounding creep past the limit
        values.append(v)
    return Grid(tuple(values))  # type: ignore[arg-type]


def check_grid_safe(grid: Grid, rig: Any) -> None:
    """Refuse (SafetyError) a grid any of whose angles is outside the rig's allowed range
    or whose pulse (through the calibration) leaves that servo's pulse window: checked
    for the whole plan before the first byte, so a sweep never stops half-way on it."""
    for j, servo in enumerate(rig.servos):
        v = grid.values_deg[j]
        if v[0] < rig.theta_min_deg - 1e-9 or v[-1] > rig.theta_max_deg + 1e-9:
            raise SafetyError(
                f"servo {servo.name}: grid {v[0]:g}..{v[-1]:g} deg is outside "
                f"servos.theta_min_deg..theta_max_deg = {rig.theta_min_deg:g}.."
                f"{rig.theta_max_deg:g} deg ({rig.source}); nothing was sent"
            )
        pulses = np.round(servo.pulse_from_theta(v) * 4.0) / 4.0
        bad = (pulses < servo.pulse_min_us) | (pulses > servo.pulse_max_us)
        if np.any(bad):
            k = int(np.argmax(bad))
            raise SafetyError(
                f"servo {servo.name}: grid angle {v[k]:g} deg -> {pulses[k]:g} us "
                f"is outside servos.{servo.name}.pulse_min_us..pulse_max_us = "
                f"{servo.pulse_min_us:g}..{servo.pulse_max_us:g} us "
                f"({rig.source}); nothing was sent"
            )


# ---------------------------------------------------------------------------------------
# Mixed-radix numbering and orders


def digits_from_index(index: np.ndarray, radices: Sequence[int]) -> np.ndarray:
    """Lexicographic index (N,) -> mixed-radix digits (N, K), first digit most significant."""
    index = np.asarray(index, dtype=np.int64)
    digits = np.empty((len(index), len(radices)), dtype=np.int64)
    rest = index.copy()
    for j in range(len(radices) - 1, -1, -1):
        digits[:, j] = rest % radices[j]
        rest //= radices[j]
    return digits


def index_from_digits(digits: np.ndarray, radices: Sequence[int]) -> np.ndarray:
    """Mixed-radix digits (N, K) -> lexicographic index (N,)."""
    digits = np.asarray(digits, dtype=np.int64)
    index = np.zeros(len(digits), dtype=np.int64)
    for j, r in enumerate(radices):
        index = index * r + digits[:, j]
    return index


def gray_digits(radices: Sequence[int]) -> np.ndarray:
    """The reflected mixed-radix Gray code: (prod(radices), K) digits in visiting order.

    Digit j counts up and down (0..r-1, r-1..0, ...), reversing direction each time a more
    significant digit changes, so consecutive rows differ in exactly one digit by exactly
    one, and every combination appears once.
    """
    n = int(np.prod(radices))
    i = np.arange(n, dtype=np.int64)
    digits = np.empty((n, len(radices)), dtype=np.int64)
    period = n
    for j, r in enumerate(radices):
        period //= r  # number of rows each value of digit j spans in the lex count
        c = i // period  # position of this row in the sequence of prefixes (digits 0..j)
        value, block = c % r, c // r  # block = position of the prefix of digits 0..j-1
        digits[:, j] = np.where(block % 2 == 0, value, r - 1 - value)
    return digits


def lex_digits(radices: Sequence[int]) -> np.ndarray:
    """Lexicographic order: (prod(radices), K) digits, last digit fastest."""
    return digits_from_index(np.arange(int(np.prod(radices))), radices)


def order_indices(grid: Grid, order: str) -> np.ndarray:
    """Grid indices (N,) in visiting order for ``order`` in ORDERS."""
    if order == "gray":
        return index_from_digits(gray_digits(grid.radices), grid.radices)
    if order == "lex":
        return np.arange(grid.n_states, dtype=np.int64)
    raise InputError(f"--order {order!r}: expected one of {', '.join(ORDERS)}")


# ---------------------------------------------------------------------------------------
# Travel and timing


def travel_deg(theta_deg: np.ndarray, start_theta_deg: np.ndarray | None = None) -> np.ndarray:
    """Total angle each servo turns visiting the rows of ``theta_deg`` (N, 4) in order: (4,) deg.

    ``start_theta_deg`` (4,): where the servos are before the first state (default: there).
    """
    theta = np.asarray(theta_deg, dtype=float)
    if start_theta_deg is not None:
        theta = np.vstack([np.asarray(start_theta_deg, dtype=float)[None, :], theta])
    return np.abs(np.diff(theta, axis=0)).sum(axis=0)


def speed_deg_per_s(speed_rpm: float | None) -> float:
    """Servo shaft speed in deg/s for a speed limit in rpm (None: the servo's top speed)."""
    rpm = NOMINAL_FULL_SPEED_RPM if speed_rpm is None else float(speed_rpm)
    return rpm * DEG_PER_S_PER_RPM


def move_times_s(
    theta_deg: np.ndarray, speed_rpm: float | None, start_theta_deg: np.ndarray | None = None
) -> np.ndarray:
    """Duration of each move (N,) s at ``speed_rpm``: the servos move together, so a move
    takes as long as its largest single-servo step. The first move is from
    ``start_theta_deg`` (zero if None)."""
    theta = np.asarray(theta_deg, dtype=float)
    start = theta[0] if start_theta_deg is None else np.asarray(start_theta_deg, dtype=float)
    steps = np.abs(np.diff(np.vstack([start[None, :], theta]), axis=0))
    return steps.max(axis=1) / speed_deg_per_s(speed_rpm)


# ---------------------------------------------------------------------------------------
# Settle criterion


@dataclass(frozen=True)
class SettleSettings:
    """When is a state settled, and what is recorded for it.

    After the Maestro reports no motion, the platform is *settled* once, across the last
    ``window_s`` of samples, the least-squares drift rate of its position is below
    ``position_rate_mm_s`` and of its orientation below ``rotation_rate_deg_s``, with at
    least ``min_valid_fraction`` of the frames tracking both bodies. Then ``record_window_s``
    of samples is recorded; the state is good only if that window passes the same test
    (else settling starts over). A state not settled ``max_dwell_s`` after motion stopped
    times out. Either body untracked for ``lost_tracking_s`` is a tracking fault.
    """

    window_s: float = 0.5
    position_rate_mm_s: float = 0.5
    # The platform tilts about 1 deg per mm of length difference (d ~ 31 mm), so this is
    # the same strictness as the position threshold.
    rotation_rate_deg_s: float = 0.5
    # 60 samples at 120 Hz: the mean's noise is 0.15 mm / sqrt(60) = 0.02 mm, and a shorter
    # window carries less of the creep left at the threshold (docs/sweep.md)
    record_window_s: float = 0.5
    max_dwell_s: float = 10.0
    min_valid_fraction: float = 0.9
    lost_tracking_s: float = 1.0
    # Predictive settle (docs/sweep.md): "model" estimates the settled pose from the early
    # creep decay and falls back to waiting when the decay does not fit; "wait" is the
    # drift criterion above alone.
    method: str = "model"
    # The decay is fitted from this long after the servos stopped (and at least 30 ms
    # after the move's expected end: at full speed the Maestro reports "still" at once
    # while the shaft still slews) ...
    model_start_s: float = 0.15
    # ... over at least this window, lengthened in model_step_s steps until the estimate
    # is certain enough, at most model_max_window_s (then the state waits).
    model_min_window_s: float = 0.3
    model_step_s: float = 0.025
    model_max_window_s: float = 1.0
    # States waited for (and fitted with tau free) before the rig's time constant is known.
    model_learn_states: int = 3

    def __post_init__(self) -> None:
        for name in (
            "window_s",
            "position_rate_mm_s",
            "rotation_rate_deg_s",
            "record_window_s",
            "max_dwell_s",
            "lost_tracking_s",
            "model_min_window_s",
            "model_step_s",
            "model_max_window_s",
        ):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise InputError(f"settle setting {name} = {v!r}: expected a positive number")
        if self.method not in SETTLE_METHODS:
            raise InputError(
                f"--settle {self.method!r}: expected one of {', '.join(SETTLE_METHODS)}"
            )
        if not (math.isfinite(self.model_start_s) and self.model_start_s >= 0):
            raise InputError(
                f"settle setting model_start_s = {self.model_start_s!r}: expected 0 or more s"
            )
        if self.model_max_window_s < self.model_min_window_s:
            raise InputError(
                f"settle setting model_max_window_s = {self.model_max_window_s:g} is below "
                f"model_min_window_s = {self.model_min_window_s:g}: expected min <= max"
            )
        if isinstance(self.model_learn_states, bool) or not (
            isinstance(self.model_learn_states, int) and self.model_learn_states >= 1
        ):
            raise InputError(
                f"settle setting model_learn_states = {self.model_learn_states!r}: "
                "expected an integer, 1 or more"
            )
        if not 0.0 < self.min_valid_fraction <= 1.0:
            raise InputError(
                f"settle setting min_valid_fraction = {self.min_valid_fraction!r}: "
                "expected a fraction in (0, 1]"
            )
        if self.max_dwell_s < self.min_dwell_s:
            raise InputError(
                f"max dwell {self.max_dwell_s:g} s is shorter than the minimum "
                f"dwell {self.min_dwell_s:g} s (settle window + record window)"
            )

    @property
    def min_dwell_s(self) -> float:
        """Shortest possible hold of one state after motion stops when waiting: settle +
        record window."""
        return self.window_s + self.record_window_s

    @property
    def least_dwell_s(self) -> float:
        """Shortest possible hold of one state after motion stops with this method: the
        waiting minimum, or (model) the fit's start plus its shortest window."""
        if self.method == "model":
            return min(self.min_dwell_s, self.model_start_s + self.model_min_window_s)
        return self.min_dwell_s

    def model_tolerance(self) -> tuple[float, float]:
        """How far (position mm, rotation deg) the model's estimate may be from the settled
        pose, at about 95 % (MODEL_CONFIDENCE_SD standard deviations, norm over the three
        axes): the drift the wait criterion lets through across its record window (rate
        threshold x record window: 0.25 mm and 0.25 deg by default)."""
        return (
            self.position_rate_mm_s * self.record_window_s,
            self.rotation_rate_deg_s * self.record_window_s,
        )


def dwell_settings(dwell: str, base: SettleSettings | None = None) -> SettleSettings:
    """Settings from ``--dwell MIN:MAX`` (seconds): the minimum dwell is split evenly into
    the settle window and the record window; MAX is the maximum dwell."""
    base = base or SettleSettings()
    parts = dwell.split(":")
    try:
        lo, hi = (float(p) for p in parts)
    except ValueError:
        raise InputError(f"--dwell {dwell!r}: expected MIN:MAX in seconds, e.g. 1:10") from None
    if not (math.isfinite(lo) and math.isfinite(hi) and 0 < lo <= hi):
        raise InputError(f"--dwell {dwell!r}: expected 0 < MIN <= MAX seconds")
    return dataclasses.replace(base, window_s=lo / 2, record_window_s=lo / 2, max_dwell_s=hi)


# ---------------------------------------------------------------------------------------
# Plan


@dataclass(frozen=True)
class SweepPlan:
    """The states to visit, in order: grid indices (N,) and their angles (N, 4) deg."""

    grid: Grid
    order: str
    indices: np.ndarray
    theta_deg: np.ndarray
    skipped: int = 0  # states left out because an earlier recording completed them

    @property
    def n_states(self) -> int:
        return len(self.indices)

    def travel_deg(self, start_theta_deg: np.ndarray | None = None) -> np.ndarray:
        """Per-servo travel (4,) deg of the whole plan."""
        if self.n_states == 0:
            return np.zeros(4)
        return travel_deg(self.theta_deg, start_theta_deg)

    def duration_bounds_s(
        self,
        speed_rpm: float | None,
        settle: SettleSettings,
        start_theta_deg: np.ndarray | None = None,
    ) -> tuple[float, float]:
        """(lower, upper) bound of the run's duration, s: every move at ``speed_rpm`` plus
        the least dwell per state (lower; SettleSettings.least_dwell_s), or the maximum
        dwell plus the record window per state (upper: every state times out once).
        Retries are not included.

        With the model at full speed (``speed_rpm`` None) the Maestro reports "still" at
        the command while the shaft slews, and the fit starts once the shaft has arrived
        (model_fit_start_s), so a state's least time is the later of the fit's start and
        the move's end (+ SHAFT_MARGIN_S), plus the shortest fit window."""
        if self.n_states == 0:
            return 0.0, 0.0
        moves = float(move_times_s(self.theta_deg, speed_rpm, start_theta_deg).sum())
        upper = moves + self.n_states * (settle.max_dwell_s + settle.record_window_s)
        return float(self.state_bounds_s(speed_rpm, settle, start_theta_deg).sum()), upper

    def state_bounds_s(
        self,
        speed_rpm: float | None,
        settle: SettleSettings,
        start_theta_deg: np.ndarray | None = None,
    ) -> np.ndarray:
        """Each state's least time (N,) s from its command to its end (the terms of
        duration_bounds_s' lower bound)."""
        move = move_times_s(self.theta_deg, speed_rpm, start_theta_deg)
        if settle.method == "model" and settle.least_dwell_s < settle.min_dwell_s:
            if speed_rpm is None:
                start = np.maximum(settle.model_start_s, move + SHAFT_MARGIN_S)
            else:  # the Maestro ramps: "still" comes at the move's end
                start = move + max(settle.model_start_s, SHAFT_MARGIN_S)
            return start + settle.model_min_window_s
        return move + settle.least_dwell_s

    def describe(self) -> dict[str, Any]:
        return {"order": self.order, "n_grid_states": self.grid.n_states, **self.grid.describe()}


def plan_sweep(grid: Grid, order: str = "gray", completed: Iterable[int] = ()) -> SweepPlan:
    """The plan for ``grid`` in ``order``, leaving out grid indices in ``completed``."""
    indices = order_indices(grid, order)
    done = np.fromiter((int(i) for i in completed), dtype=np.int64)
    keep = ~np.isin(indices, done)
    indices = indices[keep]
    return SweepPlan(
        grid,
        order,
        indices,
        grid.theta_from_index(indices) if len(indices) else np.zeros((0, 4)),
        int((~keep).sum()),
    )


# ---------------------------------------------------------------------------------------
# Settle detection on a live pose stream


def _drift_fit(
    time_s: np.ndarray, position_m: np.ndarray, quat_xyzw: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Straight-line fits of a pose stream, per component (position mm, rotation vector
    relative to the first sample, deg): centred times (N,), centred values (N, 6) and the
    slopes (6,)."""
    t = np.asarray(time_s, dtype=float)
    q = np.asarray(quat_xyzw, dtype=float)
    x = np.hstack(
        [np.asarray(position_m, dtype=float) * 1000.0, np.degrees(rotvec_relative(q[0], q))]
    )
    tc = t - t.mean()
    xc = x - x.mean(axis=0)
    return tc, xc, (tc[:, None] * xc).sum(axis=0) / (tc * tc).sum()


def drift_rates(
    time_s: np.ndarray, position_m: np.ndarray, quat_xyzw: np.ndarray
) -> tuple[float, float]:
    """Least-squares drift rates of a pose stream: (position mm/s, rotation deg/s).

    time_s (N,), position_m (N, 3), quat_xyzw (N, 4) (valid samples only). NaN with fewer
    than 3 samples.
    """
    if len(time_s) < 3 or np.ptp(time_s) <= 0:
        return math.nan, math.nan
    slope = _drift_fit(time_s, position_m, quat_xyzw)[2]
    return float(np.linalg.norm(slope[:3])), float(np.linalg.norm(slope[3:]))


def drift_noise(
    time_s: np.ndarray, position_m: np.ndarray, quat_xyzw: np.ndarray
) -> tuple[float, float]:
    """How large :func:`drift_rates` comes out on a still platform from the tracking noise
    alone: (position mm/s, rotation deg/s), the RMS norm of the slopes' standard errors
    (residual spread of the straight-line fits / sqrt(sum (t - mean t)^2)).

    A drift threshold near or below this cannot be met reliably: a still platform then
    reads as drifting. Same inputs as :func:`drift_rates`; NaN with fewer than 4 samples.
    """
    if len(time_s) < 4 or np.ptp(time_s) <= 0:
        return math.nan, math.nan
    tc, xc, slope = _drift_fit(time_s, position_m, quat_xyzw)
    resid = xc - tc[:, None] * slope
    se2 = (resid * resid).sum(axis=0) / (len(tc) - 2) / (tc * tc).sum()
    return float(math.sqrt(se2[:3].sum())), float(math.sqrt(se2[3:].sum()))


def noise_hint(frames: Sequence[Any], platform_body: str, settle: SettleSettings) -> str:
    """A clause for a time-out's reason when the drift thresholds are within a factor of 2
    of what the tracking noise alone gives over ``frames`` (the state's last window), else
    "". The fix is then longer windows or looser thresholds, not a stiller platform."""
    poses = [f.bodies.get(platform_body) for f in frames]
    good = [
        (f.host_time_s, p)
        for f, p in zip(frames, poses, strict=True)
        if p is not None and p.tracking_valid
    ]
    if len(good) < 4:
        return ""
    pos_se, rot_se = drift_noise(
        np.array([t for t, _ in good]),
        np.array([p.position_m for _, p in good]),
        np.array([p.quat_xyzw for _, p in good]),
    )
    if not (pos_se > 0.5 * settle.position_rate_mm_s or rot_se > 0.5 * settle.rotation_rate_deg_s):
        return ""
    return (
        f"; the tracking noise alone reads as {pos_se:.2g} mm/s, {rot_se:.2g} deg/s of "
        f"drift over {len(good)} samples, near the thresholds: use a longer "
        "--settle-window/--record-window or higher --settle-position-rate/"
        "--settle-rotation-rate"
    )


@dataclass
class SettleOutcome:
    """What the detector concluded for one attempt at one state."""

    status: str  # "settled" | "timeout" | "lost"
    reason: str
    t_settled_s: float | None
    t_end_s: float
    frames: list  # the recorded window's frames (MocapFrame), oldest first
    position_rate_mm_s: float = math.nan
    rotation_rate_deg_s: float = math.nan
    # predictive settle (method "model"): how the pose was obtained ("model", "wait",
    # "fallback"), the hsa.SweepState settle_model record, and the estimated settled
    # platform pose {"position_m": [3], "quat_xyzw": [4]} (None unless "model")
    settle_method: str = "wait"
    settle_model: dict[str, Any] | None = None
    estimate: dict[str, Any] | None = None


class SettleDetector:
    """Decides, from the mocap frames received after the Maestro reported no motion, when
    the platform has settled and which frames are the state's record window.

    ``feed_many(frames)`` takes a batch (oldest first) and returns None while undecided,
    or a ``SettleOutcome`` once the state has settled and its record window is complete,
    has timed out, or has lost tracking of a body (frames of the batch after the deciding
    one are not used). ``feed(frame)`` is a batch of one. Times are the frames'
    ``host_time_s``; ``t_still_s`` is when motion stopped.

    Same decisions as the per-frame reference (tests/sweep_reference.py), frame for
    frame, but the per-frame work is one tuple gather: the least-squares drift over the
    sliding window is evaluated at every frame of a batch at once from prefix sums
    (numpy), so the cost per frame does
    not grow with the window. ``next_decision_s()`` is the earliest time a decision is
    possible (the runner waits that long on a virtual clock, then takes one batch).
    """

    _NAN14 = (math.nan,) * 14

    def __init__(
        self, settings: SettleSettings, base_body: str, platform_body: str, t_still_s: float
    ) -> None:
        self.s = settings
        self.base = base_body
        self.platform = platform_body
        self.t_still_s = float(t_still_s)
        self.phase = "settling"
        self.t_settled_s: float | None = None
        self.last_rates = (math.nan, math.nan)
        # everything received since t_still (one attempt lasts at most max_dwell plus a
        # record window: ~1e3 frames at 120 Hz)
        self._frames: list = []
        # column buffers (grown by doubling) and views of their first len(frames) rows
        self._buf = np.empty((1024, 10))  # t, base valid, platform valid, platform pose 7
        self._t = self._buf[:0, 0]
        self._bv = self._buf[:0, 1].astype(bool)  # base valid
        self._pv = self._bv  # platform valid
        self._pose = self._buf[:0, 3:]  # platform position (m) + quaternion, per frame
        self._last_valid = [self.t_still_s, self.t_still_s]  # base, platform
        self._seg0 = 0  # first frame index of the current settling segment
        self._t_from = self.t_still_s  # its window origin
        self._i_settled = -1  # frame index where the record window starts
        self._ref: np.ndarray | None = None  # platform pose the drift is measured from
        self._Pbuf = np.zeros((1024, 16))  # prefix sums over the settling segment
        self._np = 1  # rows of it in use (row 0: zeros)
        self._P = self._Pbuf[:1]

    # -- helpers ---------------------------------------------------------------------
    def platform_samples(
        self, t_from_s: float, t_to_s: float
    ) -> tuple[int, int, np.ndarray, np.ndarray]:
        """The frames received with ``t_from_s <= host time <= t_to_s``: their index range
        [i0, i1) and, of those tracking both bodies, the times (M,) s and platform poses
        (M, 7) (position m, quaternion xyzw)."""
        t = self._t
        i0 = int(np.searchsorted(t, t_from_s - 1e-9, "left"))
        i1 = int(np.searchsorted(t, t_to_s + 1e-9, "right"))
        both = self._bv[i0:i1] & self._pv[i0:i1]
        return i0, i1, t[i0:i1][both], self._pose[i0:i1][both]

    def frames_between(self, i0: int, i1: int) -> list:
        return self._frames[i0:i1]

    def next_decision_s(self) -> float:
        """Earliest host time at which a frame can decide anything (settle, end of record
        window, time-out or lost tracking)."""
        if self.phase == "recording":
            t = self.t_settled_s + self.s.record_window_s  # type: ignore[operator]
            n = len(self._t)
            if n >= 2:
                # the end is the first frame at or after t; when rounding put t just
                # before that frame's stamp, it is the next frame (one spacing on)
                t = max(t, float(self._t[-1] + (self._t[-1] - self._t[-2])))
        else:
            t = min(self._t_from + self.s.window_s - 1e-9, self.t_still_s + self.s.max_dwell_s)
        return min(t, min(self._last_valid) + self.s.lost_tracking_s)

    def _append(self, frames: Sequence[Any]) -> int:
        """Gather the batch into the arrays; returns the index of its first frame."""
        base, plat, nan = self.base, self.platform, self._NAN14
        rows = []
        flags = []
        kept = []
        t_still = self.t_still_s
        for f in frames:
            if f.host_time_s < t_still:
                continue
            bodies = f.bodies
            b = bodies.get(base)
            p = bodies.get(plat)
            bv = b is not None and b.tracking_valid
            pv = p is not None and p.tracking_valid
            rows.append(
                (b.position_m + b.quat_xyzw if bv else nan[:7])
                + (p.position_m + p.quat_xyzw if pv else nan[:7])
            )
            flags.append(f.host_time_s)
            kept.append(f)
        i0 = len(self._frames)
        if not kept:
            return i0
        self._frames.extend(kept)
        n = i0 + len(kept)
        if n > len(self._buf):
            grown = np.empty((2 * n, 10))
            grown[:i0] = self._buf[:i0]
            self._buf = grown
        a = np.array(rows, dtype=float)
        buf = self._buf
        buf[i0:n, 0] = flags
        # a body is valid only if tracked with a finite pose (NaN where not tracked)
        fin = np.isfinite(a)
        buf[i0:n, 1] = fin[:, :7].all(axis=1)
        buf[i0:n, 2] = fin[:, 7:].all(axis=1)
        buf[i0:n, 3:] = a[:, 7:]
        self._t = buf[:n, 0]
        valid = buf[:n, 1:3] > 0
        self._bv = valid[:, 0]
        self._pv = valid[:, 1]
        self._pose = buf[:n, 3:]
        return i0

    def _first_lost(self, i0: int) -> tuple[int, str, float]:
        """First frame index >= i0 at which a body has been untracked for lost_tracking_s
        (len(frames) if none), the body, and how long."""
        n = len(self._t)
        best = (n, "", 0.0)
        t = self._t[i0:]
        for k, (name, valid) in enumerate(((self.base, self._bv), (self.platform, self._pv))):
            v = valid[i0:]
            if v.all():  # the common case: nothing untracked in the batch
                continue
            lv = np.maximum.accumulate(np.where(v, t, -np.inf))
            before = np.concatenate(
                [[self._last_valid[k]], np.maximum(lv[:-1], self._last_valid[k])]
            )
            lost = ~v & (t - before >= self.s.lost_tracking_s)
            if lost.any():
                j = int(np.argmax(lost))
                if i0 + j < best[0]:  # same frame: base is reported first (k = 0)
                    best = (i0 + j, name, float(t[j] - before[j]))
        return best

    def _update_last_valid(self, i0: int, i1: int) -> None:
        for k, valid in enumerate((self._bv, self._pv)):
            v = valid[i0:i1]
            if i1 > i0 and v[-1]:
                self._last_valid[k] = max(self._last_valid[k], float(self._t[i1 - 1]))
            elif v.any():
                self._last_valid[k] = max(self._last_valid[k], float(self._t[i0:i1][v][-1]))

    def _window_frames(self, i: int) -> list:
        """Frames of the last record window up to frame i (inclusive)."""
        lo = int(np.searchsorted(self._t[: i + 1], self._t[i] - self.s.record_window_s, "left"))
        return self._frames[lo : i + 1]

    def _outcome(self, status: str, reason: str, i: int, frames: list) -> SettleOutcome:
        rates = self.last_rates
        return SettleOutcome(
            status, reason, self.t_settled_s, float(self._t[i]), frames, rates[0], rates[1]
        )

    def _calm(self, rates: tuple[float, float]) -> bool:
        return rates[0] < self.s.position_rate_mm_s and rates[1] < self.s.rotation_rate_deg_s

    def _extend_prefix(self, i1: int) -> None:
        """Extend the settling segment's prefix sums to cover frames [seg0, i1): row k of
        self._P holds, over the segment's first k frames, the sums of (valid, t, t^2, x,
        t x, 1), x the six drift channels (position mm, rotation vector deg, relative to
        the segment's first valid platform sample), t relative to the window origin."""
        k0 = self._seg0 + self._np - 1  # first frame not yet summed
        if i1 <= k0:
            return
        seg = slice(k0, i1)
        both = self._bv[seg] & self._pv[seg]
        m = i1 - k0
        cols = np.zeros((m, 16))
        cols[:, 15] = 1.0
        if self._ref is None and both.any():
            self._ref = self._pose[seg][int(np.argmax(both))].copy()
        if self._ref is not None and both.any():
            all_valid = bool(both.all())
            pose = self._pose[seg] if all_valid else self._pose[seg][both]
            tr = self._t[seg] - self._t_from
            if not all_valid:
                tr = tr[both]
            c = cols if all_valid else np.zeros((len(tr), 16))
            c[:, 0] = 1.0
            c[:, 1] = tr
            c[:, 2] = tr * tr
            c[:, 3:6] = (pose[:, :3] - self._ref[:3]) * 1000.0
            c[:, 6:9] = rotvec_relative(self._ref[3:], pose[:, 3:]) * (180.0 / math.pi)
            c[:, 9:15] = tr[:, None] * c[:, 3:9]
            if not all_valid:
                c[:, 15] = 1.0
                cols[both] = c
        need = self._np + m
        if need > len(self._Pbuf):
            grown = np.empty((2 * need, 16))
            grown[: self._np] = self._Pbuf[: self._np]
            self._Pbuf = grown
        out = self._Pbuf[self._np : need]
        np.cumsum(cols, axis=0, out=out)
        out += self._Pbuf[self._np - 1]
        self._np = need
        self._P = self._Pbuf[:need]

    def _first_settled(self, i0: int, i1: int) -> int:
        """First frame index in [i0, i1) of the settling segment at which the sliding
        window passes the test (-1 if none); updates last_rates to the last evaluated."""
        s = self.s
        self._extend_prefix(i1)
        t = self._t[self._seg0 : i1]
        j = np.arange(i0 - self._seg0, i1 - self._seg0)  # frames to evaluate
        tj = t[j]
        full = tj - self._t_from >= s.window_s - 1e-9
        if not full.any():
            return -1
        lo = np.searchsorted(t, tj - s.window_s, "left")  # window [t - w, t], both ends in
        P = self._P
        S = P[j + 1] - P[lo]
        n, st, stt = S[:, 0], S[:, 1], S[:, 2]
        sx, stx, n_all = S[:, 3:9], S[:, 9:15], S[:, 15]
        den = n * stt - st * st
        enough = n >= s.min_valid_fraction * n_all
        ok_slope = (n >= 3) & (den > 1e-12 * np.maximum(1.0, stt * n))
        evaluated = full & enough & ok_slope
        if not evaluated.any():
            return -1
        with np.errstate(invalid="ignore", divide="ignore"):
            sl = (n[:, None] * stx - st[:, None] * sx) / den[:, None]
        pos_rate = np.sqrt((sl[:, :3] ** 2).sum(axis=1))
        rot_rate = np.sqrt((sl[:, 3:] ** 2).sum(axis=1))
        calm = evaluated & (pos_rate < s.position_rate_mm_s) & (rot_rate < s.rotation_rate_deg_s)
        settled = bool(calm.any())
        k = int(np.argmax(calm)) if settled else int(np.flatnonzero(evaluated)[-1])
        self.last_rates = (float(pos_rate[k]), float(rot_rate[k]))
        return i0 + k if settled else -1

    # -- feeding ---------------------------------------------------------------------
    def feed(self, frame) -> SettleOutcome | None:
        return self.feed_many((frame,))

    def feed_many(self, frames: Sequence[Any]) -> SettleOutcome | None:
        i = i_batch = self._append(frames)
        n = len(self._frames)
        if i >= n:
            return None
        i_lost, lost_body, lost_s = self._first_lost(i)
        end = min(i_lost, n)  # frames [i, end) are decided on normally
        while i < end:
            if self.phase == "recording":
                t_stop = self.t_settled_s + self.s.record_window_s  # type: ignore[operator]
                j = i + int(np.searchsorted(self._t[i:end], t_stop, "left"))
                if j >= end:
                    i = end
                    break
                out = self._finish_record(j)
                if out is not None:
                    return out
                i = j + 1
                continue
            # settling: the first frame that settles or times out, whichever comes first
            late = self._t[i:end] - self.t_still_s >= self.s.max_dwell_s
            j_out = i + int(np.argmax(late)) if late.any() else end
            j_set = self._first_settled(i, min(end, j_out + 1))
            if j_set >= 0:
                self.phase = "recording"
                self.t_settled_s = float(self._t[j_set])
                self._i_settled = j_set
                i = j_set + 1
                continue
            if j_out < end:
                self._update_last_valid(i, j_out + 1)
                return self._outcome(
                    "timeout",
                    f"not settled within the max dwell of "
                    f"{self.s.max_dwell_s:g} s (last drift "
                    f"{self.last_rates[0]:.3g} mm/s, "
                    f"{self.last_rates[1]:.3g} deg/s)",
                    j_out,
                    self._window_frames(j_out),
                )
            i = end
        self._update_last_valid(i_batch, n)
        if i_lost < n:
            return self._outcome(
                "lost",
                f"lost tracking of body '{lost_body}' for {lost_s:.2f} s",
                i_lost,
                self._window_frames(i_lost),
            )
        return None

    def _finish_record(self, j: int) -> SettleOutcome | None:
        """The record window [i_settled, j] is complete: keep it if it held still."""
        i0 = self._i_settled
        frames = self._frames[i0 : j + 1]
        both = self._bv[i0 : j + 1] & self._pv[i0 : j + 1]
        valid_fraction = int(both.sum()) / max(1, len(frames))
        if both.any():
            pose = self._pose[i0 : j + 1][both]
            rates = drift_rates(self._t[i0 : j + 1][both], pose[:, :3], pose[:, 3:])
        else:
            rates = (math.nan, math.nan)
        self.last_rates = rates
        if valid_fraction >= self.s.min_valid_fraction and self._calm(rates):
            return self._outcome("settled", "", j, frames)
        # The record window did not hold still (or lost too many samples): settle again,
        # with a fresh window starting at this frame.
        self.phase = "settling"
        self.t_settled_s = None
        self._seg0 = j + 1
        self._t_from = float(self._t[j])
        self._ref = None
        self._np = 1
        self._P = self._Pbuf[:1]
        return None


# ---------------------------------------------------------------------------------------
# Predictive settle on a live pose stream (method "model")


def _num(v: float) -> float | None:
    return float(v) if math.isfinite(v) else None


class ModelSettle:
    """The predictive settle of one attempt: fits the creep decay of the platform samples
    a SettleDetector has gathered (hsa_cli.settle_model), at known decision times.

    ``t0_s`` is where the fit window starts (after the shaft arrived); decisions at
    t0 + model_min_window_s, then every model_step_s up to t0 + model_max_window_s.
    ``decide(det)`` at a decision time returns a "settled" SettleOutcome when the
    estimate's uncertainty (MODEL_CONFIDENCE_SD sd) is within
    SettleSettings.model_tolerance and the decay fits (checked only then), else None: it
    either keeps going (``active``) or has given up (the decay does not fit, or the
    window reached its longest): then the attempt waits (SettleDetector) and ``record``
    says why."""

    def __init__(self, settings: SettleSettings, creep: sm.CreepEstimator, t0_s: float) -> None:
        self.s = settings
        self.creep = creep
        self.t0_s = float(t0_s)
        self.next_s = self.t0_s + settings.model_min_window_s
        self.active = bool(creep.known)
        self.record: dict[str, Any] = {}
        self.prediction: Any = None
        self.misfit = False  # gave up because the decay is not first order
        if not self.active:
            self.record = {
                "reason": (
                    "learning the rig's creep time constant "
                    f"({len(creep.taus) + 1} of {creep.min_states} states)"
                )
            }

    def _give_up(self, reason: str) -> None:
        self.active = False
        self.record["reason"] = reason

    def decide(self, det: SettleDetector) -> SettleOutcome | None:
        s = self.s
        t_dec = self.next_s
        self.next_s = t_dec + s.model_step_s
        last = self.next_s > self.t0_s + s.model_max_window_s + 1e-9
        i0, i1, t, pose = det.platform_samples(self.t0_s, t_dec)
        tol_mm, tol_deg = s.model_tolerance()
        if len(t) < 8 or len(t) < s.min_valid_fraction * (i1 - i0):
            if last:
                self._give_up(f"{len(t)} of {i1 - i0} samples tracked in the fit window")
            return None
        x = sm.pose_channels(pose[:, :3], pose[:, 3:], pose[0, :3], pose[0, 3:])
        k = MODEL_CONFIDENCE_SD
        p = sm.predict_settled(t, x, self.creep, checks=False)
        certain = k * p.position_sd_mm <= tol_mm and k * p.rotation_sd_deg <= tol_deg
        if certain or last:  # only then is it worth checking that the decay fits
            p = sm.predict_settled(t, x, self.creep)
        self.prediction = p
        self.record = {
            "tau_s": _num(p.tau_s),
            "tau_sd_s": _num(p.tau_sd_s),
            "tau_free_s": _num(p.tau_free.tau_s) if p.tau_free else None,
            "tau_free_sd_s": _num(p.tau_free.tau_sd_s) if p.tau_free else None,
            "position_sd_mm": _num(p.position_sd_mm),
            "rotation_sd_deg": _num(p.rotation_sd_deg),
            "tolerance_mm": tol_mm,
            "tolerance_deg": tol_deg,
            "fit_start_s": float(t[0] - det.t_still_s),
            "fit_window_s": float(t[-1] - t[0]),
            "n_samples": int(len(t)),
            "residual_sd": [_num(v) for v in p.resid_sd],
            "reason": "",
        }
        if not (certain or last):
            return None
        self.creep.add_noise(sm.difference_noise(x))  # once per state
        if not p.fits:
            self.misfit = True  # its decay says nothing about the rig's tau
            self._give_up(p.reason)
            return None
        if certain:
            self.active = False
            if p.tau_free is not None:
                self.creep.add_tau(p.tau_free)
            pos, q = sm.pose_from_channels(p.c, pose[0, :3], pose[0, 3:])
            return SettleOutcome(
                "settled",
                "",
                float(t[0]),
                float(t[-1]),
                det.frames_between(i0, i1),
                p.position_rate_mm_s,
                p.rotation_rate_deg_s,
                settle_method="model",
                settle_model=self.record,
                estimate={"position_m": pos.tolist(), "quat_xyzw": q.tolist()},
            )
        if last:
            self._give_up(
                f"uncertainty {k * p.position_sd_mm:.3g} mm, {k * p.rotation_sd_deg:.3g} deg "
                f"({k:g} sd) after {t[-1] - t[0]:.2f} s, above the tolerance {tol_mm:.3g} mm, "
                f"{tol_deg:.3g} deg"
            )
        return None

    def learn_from(self, det: SettleDetector, t_end_s: float) -> None:
        """After waiting (not for a decay that did not fit): fit tau free on everything
        from t0 to ``t_end_s`` (a long decay) and feed the rig's estimate."""
        _i0, _i1, t, pose = det.platform_samples(self.t0_s, t_end_s)
        if len(t) < 20:
            return
        x = sm.pose_channels(pose[:, :3], pose[:, 3:], pose[0, :3], pose[0, 3:])
        noise = sm.difference_noise(x)
        self.creep.add_noise(noise)
        rig_noise = self.creep.noise()
        fit = sm.fit_free_tau(t, x, rig_noise if rig_noise is not None else noise)
        self.creep.add_tau(fit)
        self.record["tau_free_s"] = _num(fit.tau_s)
        self.record["tau_free_sd_s"] = _num(fit.tau_sd_s)


# ---------------------------------------------------------------------------------------
# Per-state summary (hsa.SweepState)


class StateSummarizer(Protocol):
    """Makes the hsa.SweepState message of one state from its recorded window ``frames``
    (``fields``: status, reason, attempts, t_start_s, t_settled_s, t_end_s and extras).
    Injected into the runner (the recording layer's mean poses:
    ``hsa_cli.sweep_recording.state_summary``), so the sweep core imports no recording."""

    def __call__(
        self,
        index: int,
        theta_deg: np.ndarray,
        frames: Sequence[MocapFrame],
        *,
        base_body: str,
        platform_body: str,
        **fields: Any,
    ) -> dict[str, Any]: ...


# ---------------------------------------------------------------------------------------
# Runner


@dataclass(frozen=True)
class RunnerSettings:
    """How the runner drives the rig (see SettleSettings for the settle criterion).

    retries: extra attempts for a faulty state before it is marked bad (or timeout).
    servo_state_hz: servo-state sampling rate while the Maestro reports motion (servo state
      is also written at every state change). motion_timeout_s: extra time allowed over
      the expected move time before "still moving" is a fault. mocap_timeout_s: silence
      of the whole mocap stream that is a fault. max_consecutive_bad: that many bad states
      in a row end the run (the rig is broken, not the states).
    log_frames: "all" writes every mocap frame received; "window" only each state's
      recorded window (the frames its summary was computed from), plus servo state and
      summaries: ~4x fewer frames, and hsa fit --raw reads the same; "none" no frames at
      all, only servo state and the summaries (what hsa fit reads by default): a full
      sweep in about 1 MB.
    batch_s: on a virtual clock (the simulated rig's FastClock, where waiting is free but
      every poll call costs), once a decision may come at any frame, frames are taken in
      batches of this length (at most the record window: a settle decision inside a
      batch then costs no rig time, see _batch_s). On the wall clock polls return as
      frames arrive, as before.
    flush_each_state: flush the recording after every state summary, so a kill loses no
      completed state. None (default): on the wall clock yes; on a virtual clock no, the
      writer's own wall-clock rule (every 0.5 s) applies instead: a simulated state takes
      ~10 ms of CPU, and a chunk per state (2401 small chunks) made files ~15 % larger.
    """

    speed_rpm: float | None = None
    retries: int = 2
    servo_state_hz: float = 50.0
    motion_timeout_s: float = 5.0
    mocap_timeout_s: float = 2.0
    max_consecutive_bad: int = 5
    log_frames: str = "all"
    batch_s: float = 0.5
    flush_each_state: bool | None = None

    def __post_init__(self) -> None:
        if self.log_frames not in LOG_FRAMES:
            raise InputError(
                f"--log-frames {self.log_frames!r}: expected one of {', '.join(LOG_FRAMES)}"
            )
        if not (math.isfinite(self.batch_s) and 0 < self.batch_s <= 1.0):
            raise InputError(f"batch_s = {self.batch_s!r}: expected 0 < batch_s <= 1 s")
        if self.retries < 0:
            raise InputError(f"--retries {self.retries}: expected 0 or more")
        if self.speed_rpm is not None and not (
            math.isfinite(self.speed_rpm) and self.speed_rpm > 0
        ):
            raise InputError(f"--speed-rpm {self.speed_rpm}: expected a positive number")
        if not (math.isfinite(self.servo_state_hz) and 1.0 <= self.servo_state_hz <= 1000.0):
            raise InputError(
                f"--servo-hz {self.servo_state_hz:g}: expected 1..1000 Hz (servo "
                "state samples per second while the servos move)"
            )
        if self.max_consecutive_bad < 1:
            raise InputError("max_consecutive_bad: expected 1 or more")


class _Fault(Exception):
    """A per-state fault that is retried (not an HsaError: never leaves the runner)."""


@dataclass
class SweepResult:
    """What a run did: every summary written, in order, and why it stopped early if so."""

    summaries: list[dict[str, Any]] = field(default_factory=list)
    planned: int = 0
    t_start_s: float = math.nan
    t_end_s: float = math.nan
    interrupted: bool = False  # Ctrl-C, SIGTERM, SIGHUP
    error: Exception | None = None  # a fatal error that ended the run
    # the state in flight when the run stopped early (no summary: --resume does it again):
    # {"step": step_offset + k (k: 0-based position in the plan), "index": grid index,
    # "theta_deg": [4]}
    stopped_at: dict[str, Any] | None = None
    # after an early end: whether the servo stop went out (it fails when the link is gone)
    servos_stopped: bool | None = None
    stop_failure: str = ""

    def count(self, status: str) -> int:
        return sum(1 for s in self.summaries if s["status"] == status)

    @property
    def retried(self) -> int:
        return sum(1 for s in self.summaries if s["attempts"] > 1)

    @property
    def complete(self) -> bool:
        return len(self.summaries) == self.planned and self.error is None and not self.interrupted

    def timing(self) -> dict[str, float]:
        """Per-state dwell statistics (s) over settled states: motion-stop to settled and
        whole state time."""
        st = [s for s in self.summaries if s["status"] == "settled"]
        settle = (
            np.array(
                [s["t_settled_s"] - s["t_still_s"] for s in st if s.get("t_still_s") is not None]
            )
            if st
            else np.zeros(0)
        )
        total = np.array(
            [
                s["t_end_s"] - s["t_start_s"]
                for s in self.summaries
                if s["t_end_s"] is not None and s["t_start_s"] is not None
            ]
        )
        out = {"elapsed_s": self.t_end_s - self.t_start_s}
        if len(settle):
            out |= {"settle_mean_s": float(settle.mean()), "settle_max_s": float(settle.max())}
        if len(total):
            out |= {"state_mean_s": float(total.mean()), "state_max_s": float(total.max())}
        return out


class SweepProgress:
    """Hooks the runner calls (the CLI draws a progress bar from them); all no-ops here."""

    def state_started(self, k: int, index: int, theta_deg: np.ndarray, attempt: int) -> None:
        pass

    def state_done(self, k: int, summary: dict[str, Any]) -> None:
        pass

    def add_stage(self, stage: SweepPlan) -> None:
        """A further stage of the plan joins the run (hsa_cli.sweep_run.run_stages)."""


class SweepRunner:
    """Drive ``plan`` on injected ``servos`` (a ServoPort: a ServoArray or a fake),
    ``mocap`` (a MocapSource), ``writer`` (a SweepSink: a RecordingWriter) and ``clock``
    (hsa_cli.protocols); ``summarize`` makes each state's hsa.SweepState message (a
    StateSummarizer: ``hsa_cli.sweep_recording.state_summary``).

    For each state: command the targets (then write and flush the previous state's
    hsa.SweepState summary, while this move runs), sample servo state until the Maestro
    reports no motion, then decide from the live mocap frames: with SettleSettings.method
    "model" a ModelSettle predicts the settled pose from the early creep decay (the rig's
    time constant learnt in ``creep``, a CreepEstimator that may be passed on to a later
    run on the same rig), falling back to the SettleDetector's wait when the decay does
    not fit; with "wait" the SettleDetector alone. ``step_offset`` numbers the summaries'
    ``step`` on from an earlier run's (a plan run in stages on one writer). Every mocap
    frame received is written (per log_frames). Faults (Maestro error bits, serial
    timeouts, lost tracking, no settling, a silent stream) are retried
    ``settings.retries`` times, then the state is written as "bad" (or "timeout") with the
    reason. A port that fails outright (HardwareError other than a timeout or error bits)
    and Ctrl-C end the run at once: the state in flight gets no summary, so ``--resume``
    does it again; every completed state is written (after the servos stop, if it was
    not yet).
    """

    def __init__(
        self,
        plan: SweepPlan,
        *,
        servos: ServoPort,
        mocap: MocapSource,
        writer: SweepSink,
        clock: Clock,
        summarize: StateSummarizer,
        base_body: str,
        platform_body: str,
        settle: SettleSettings | None = None,
        settings: RunnerSettings | None = None,
        progress: SweepProgress | None = None,
        pulse_to_theta: Callable[[np.ndarray], np.ndarray] | None = None,
        on_interrupt: str = "hold",
        step_offset: int = 0,
        creep: sm.CreepEstimator | None = None,
    ) -> None:
        self.plan = plan
        self.step_offset = int(step_offset)
        self.servos = servos
        self.mocap = mocap
        self.writer = writer
        self.clock = clock
        self.summarize = summarize
        self.base_body = base_body
        self.platform_body = platform_body
        self.settle = settle or SettleSettings()
        self.settings = settings or RunnerSettings()
        self.progress = progress or SweepProgress()
        self.pulse_to_theta = pulse_to_theta
        self.on_interrupt = on_interrupt
        # the rig's creep time constant and noise (method "model"), learnt as the run goes;
        # pass one run's ``creep`` to the next run on the same rig to keep what it learnt
        self.creep = (
            creep
            if creep is not None
            else sm.CreepEstimator(min_states=self.settle.model_learn_states)
        )
        # the last completed state's summary until written (see run) and the run's result
        self._pending: dict[str, Any] | None = None
        self._result = SweepResult()
        self._last_frame_t = math.nan  # silence of the stream is measured from here
        self.stop_requested = False
        self._stopping = False  # the stop has been raised: the run is winding down
        self.last_reason = ""  # why the last state's final attempt failed, if it did
        self._in_move = False
        # A virtual clock (FastClock) moves only when slept on: wait there, then one poll.
        self._virtual = isinstance(clock, VirtualClock)
        each = self.settings.flush_each_state
        self._flush_each_state = (not self._virtual) if each is None else bool(each)
        self._log_window = self.settings.log_frames == "window"
        # the one recorder (hsa_cli.recorder): servo samples on the servo_state_hz grid,
        # frames drained (and written with log_frames "all"); a look is the stop point
        self.rec = Recorder(
            writer,
            mocap,
            clock,
            servos=servos,
            servo_hz=self.settings.servo_state_hz,
            pulse_to_theta=pulse_to_theta,
            write_frames=self.settings.log_frames == "all",
            before_look=self._check_stop,
        )

    @property
    def frames_written(self) -> int:
        return self.rec.frames_written

    def request_stop(self) -> bool:
        """Ask the run to stop at the next safe point (between frames, never inside a
        recording write), like Ctrl-C. Returns True when the caller should interrupt at
        once instead: a second request, or the runner is inside a blocking servo move
        (which stops the servos itself on KeyboardInterrupt). False, too, once the stop
        is under way (servos stopping, file finishing): that must not be cut short."""
        if self._stopping:
            return False
        again = self.stop_requested
        self.stop_requested = True
        return again or self._in_move

    def _check_stop(self) -> None:
        if self.stop_requested:
            self._stopping = True
            raise KeyboardInterrupt

    # -- I/O helpers ---------------------------------------------------------------------

    def _servo_sample(self, moving: bool | None = None, *, extra: bool = True) -> bool:
        """Write one servo-state sample; returns the moving flag. ``extra`` (the default):
        at a state change (command sent, motion stopped, decided), off the sampling grid;
        ``extra=False``: the sample due on the grid while the servos move."""
        return self.rec.sample_servos(moving, extra=extra)

    def _poll(self, timeout_s: float) -> list:
        """Frames since the last poll (written with log_frames "all"); never spins: if the
        source returned nothing and the clock did not move, sleep the timeout."""
        t0 = self.clock.now()
        frames = self.rec.drain(timeout_s)  # checks for a stop request first
        if frames:
            self._last_frame_t = self.rec.last_frame_s
        elif self.clock.now() <= t0:
            self.clock.sleep(timeout_s)
        return frames

    def _frames_until(self, t_s: float) -> list:
        """The frames up to rig time ``t_s`` (at least 1 ms ahead). Virtual clock: sleep
        there, then take them in one poll (each poll call costs more than waiting); wall
        clock: poll with that timeout, which returns as soon as frames arrive."""
        wait = max(t_s - self.clock.now(), 1e-3)
        if self._virtual:
            self._check_stop()
            self.clock.sleep(wait)
            return self._poll(0.0)
        return self._poll(wait)

    def _batch_s(self) -> float:
        """How long to gather frames once any frame may decide. A settle decision inside
        a batch costs nothing as long as the batch is no longer than the record window:
        the record window's end (a known time, waited for exactly) is later than the
        batch. Only a fault (lost tracking) may then be seen up to one batch late on the
        rig clock; never a different decision (decisions use the frames' own times)."""
        return min(self.settings.batch_s, self.settle.record_window_s)

    def _on_move_tick(self, t_s: float) -> None:
        """Called by the servo layer while a host-stepped move blocks (every step, 50 Hz):
        take the frames that arrived, log servo state when due, and notice a silent stream
        (the fault propagates out of the move, which holds the servos)."""
        self._poll(0.0)
        if self.rec.servo_due(t_s):
            self._servo_sample(True, extra=False)
        self._check_stream("during a host-stepped move")

    def _check_stream(self, what: str) -> None:
        silent_s = self.clock.now() - self._last_frame_t
        if silent_s > self.settings.mocap_timeout_s:
            raise _Fault(f"no motion-capture frames for {silent_s:.1f} s ({what})")

    # -- one attempt ---------------------------------------------------------------------

    def _attempt(self, theta: np.ndarray, expected_move_s: float) -> tuple[SettleOutcome, float]:
        st = self.settings
        t_cmd = self.clock.now()
        self._last_frame_t = t_cmd
        self._check_stop()
        self._in_move = True
        dt = 1.0 / st.servo_state_hz
        try:
            # A move the servo layer must host-step blocks until done: its on_tick hook
            # keeps the mocap polled (and written) and the servo state logged meanwhile.
            pulses = self.servos.move(
                theta, speed_rpm=st.speed_rpm, wait=False, on_tick=self._on_move_tick, tick_s=dt
            )
        except (MaestroError, SerialTimeoutError) as exc:
            raise _Fault(str(exc)) from None
        finally:
            self._in_move = False
        self.writer.write_servo_targets(t_cmd, theta, pulses, st.speed_rpm)
        self._write_pending()  # the previous state's summary, while this move runs
        # Wait for the Maestro to report no motion, recording as we go.
        deadline = self.clock.now() + expected_move_s * 1.5 + st.motion_timeout_s
        try:
            self._servo_sample()
            while self.servos.is_moving():
                if self.clock.now() >= deadline:
                    raise _Fault(
                        f"servos still moving {self.clock.now() - t_cmd:.1f} s after "
                        "the command (expected "
                        f"{expected_move_s:.1f} s)"
                    )
                due = self.rec.next_servo_s
                self._frames_until(due)
                self._check_stream("while moving")
                if self.clock.now() >= due - 1e-6:
                    self._servo_sample(True, extra=False)
            t_still = self.clock.now()
            self._servo_sample(False)
            self.servos.check_errors()
            det = SettleDetector(self.settle, self.base_body, self.platform_body, t_still)
            self._last_frame_t = t_still
            model = None
            if self.settle.method == "model":
                # the fit starts once the shaft has arrived: at full speed the Maestro
                # reports "still" when the pulse is set, the shaft takes the move's time
                t0 = t_still + max(
                    self.settle.model_start_s,
                    t_cmd + expected_move_s + SHAFT_MARGIN_S - t_still,
                )
                model = ModelSettle(self.settle, self.creep, t0)
            while True:
                # Nothing can be decided before next_decision_s (e.g. the first settle
                # window, the end of the record window): wait for it in one go.
                now = self.clock.now()
                if det.phase == "recording":  # its end is a known frame: wait exactly
                    t_next = min(det.next_decision_s(), now + 0.5)
                else:
                    t_next = min(max(det.next_decision_s(), now + self._batch_s()), now + 0.5)
                if model is not None and model.active:  # the model's decisions: exactly
                    t_next = min(t_next, max(model.next_s, now + 1e-3))
                out = det.feed_many(self._frames_until(t_next))
                if (
                    out is None
                    and model is not None
                    and model.active
                    and self.clock.now() >= model.next_s - 1e-9
                ):
                    out = model.decide(det)
                if out is not None:
                    if model is not None and out.settle_method != "model":
                        out.settle_method = "fallback"
                        if out.status == "settled" and not model.misfit:
                            model.learn_from(det, out.t_end_s)
                        out.settle_model = model.record
                    self._servo_sample()
                    if out.status == "settled":
                        self.servos.check_errors()  # bits raised while we dwelt
                    return out, t_still
                self._check_stream("while settling")
        except (MaestroError, SerialTimeoutError, MocapError) as exc:
            raise _Fault(str(exc)) from None

    def _run_state(
        self, k: int, index: int, theta: np.ndarray, expected_move_s: float
    ) -> dict[str, Any]:
        faults: list[str] = []
        attempt = 0
        while True:
            attempt += 1
            self.progress.state_started(k, index, theta, attempt)
            t_start = self.clock.now()
            t_still: float | None
            frames: list[MocapFrame]
            t_settled: float | None
            method = self.settle.method if self.settle.method == "wait" else "fallback"
            model_record: dict[str, Any] | None = None
            estimate: dict[str, Any] | None = None
            try:
                out, t_still = self._attempt(theta, expected_move_s)
            except _Fault as exc:
                t_still = None
                status, reason, frames = "bad", str(exc), []
                t_settled, t_end = None, self.clock.now()
                rates = (math.nan, math.nan)
            else:
                method, model_record, estimate = (
                    out.settle_method,
                    out.settle_model,
                    out.estimate,
                )
                status = {"settled": "settled", "timeout": "timeout"}.get(out.status, "bad")
                reason, frames = out.reason, out.frames
                t_settled, t_end = out.t_settled_s, out.t_end_s
                rates = (out.position_rate_mm_s, out.rotation_rate_deg_s)
            if status == "settled" or attempt > self.settings.retries:
                if self._log_window and frames:
                    self.rec.write_frames(frames)  # the window the summary is made from
                self.last_reason = reason  # the final attempt's own words
                if status != "settled" and faults:
                    reason = f"{reason} (attempt {attempt}; earlier: {'; '.join(faults)})"
                if status == "timeout":  # once, on the final word about the state
                    reason += noise_hint(frames, self.platform_body, self.settle)
                return self.summarize(
                    index,
                    theta,
                    frames,
                    base_body=self.base_body,
                    platform_body=self.platform_body,
                    status=status,
                    reason=reason,
                    attempts=attempt,
                    t_start_s=t_start,
                    t_settled_s=t_settled,
                    t_end_s=t_end,
                    step=self.step_offset + k,
                    t_still_s=t_still,
                    faults=faults,
                    position_rate_mm_s=None if math.isnan(rates[0]) else rates[0],
                    rotation_rate_deg_s=None if math.isnan(rates[1]) else rates[1],
                    settle_method=method,
                    settle_model=model_record,
                    platform_estimate=estimate,
                )
            faults.append(f"attempt {attempt}: {reason}")

    # -- the run -------------------------------------------------------------------------

    def _write_pending(self) -> None:
        """Write (and on the wall clock flush) the summary of the last completed state, if
        not yet written; it then counts in the result."""
        summary, self._pending = self._pending, None
        if summary is None:
            return
        self.writer.write_sweep_state(summary)
        if self._flush_each_state:
            self.writer.flush()  # a completed state survives even a kill -9
        self._result.summaries.append(summary)

    def _write_pending_after_stop(self, result: SweepResult) -> None:
        """After an early end (servos already stopped): the completed state's summary
        still goes to disk; a failure to write it becomes the run's error if it has none."""
        try:
            self._write_pending()
        except (HsaError, OSError) as exc:
            if result.error is None:
                result.error = exc

    def _preflight(self) -> None:
        """Before anything moves: the stream must deliver frames with both rigid bodies
        (the commonest set-up mistake is a body named differently in Motive)."""
        wanted = {self.base_body, self.platform_body}
        seen: set[str] = set()
        n = 0
        t_end = self.clock.now() + self.settings.mocap_timeout_s
        while self.clock.now() < t_end:
            frames = self._poll(0.1)
            n += len(frames)
            for f in frames:
                seen.update(f.bodies)
            if wanted <= seen:
                return
        if n == 0:
            raise MocapError(
                f"no motion-capture frames in {self.settings.mocap_timeout_s:g} s"
                " (is Motive streaming to this host?); nothing was moved"
            )
        missing = ", ".join(sorted(wanted - seen))
        raise MocapError(
            f"the motion capture streams bodies {sorted(seen)} but not {missing} "
            "(expected the rig's [mocap] base_body/platform_body, rig.toml); "
            "nothing was moved"
        )

    def _stop_servos(self, result: SweepResult) -> None:
        """Stop per on_interrupt after an early end; never raises (the link may be gone).
        ``result.stop_failure`` says why it failed, short ("the same fault" when it is the
        error that ended the run again)."""
        failure = stop_servos(self.servos, self.on_interrupt, result.error)
        result.servos_stopped = failure is None
        result.stop_failure = failure or ""

    def run(self) -> SweepResult:
        """Run the plan; returns what happened (never raises for a per-state fault)."""
        plan = self.plan
        result = SweepResult(planned=plan.n_states, t_start_s=self.clock.now())
        if self.settings.speed_rpm is not None:
            self.servos.set_speed_rpm(self.settings.speed_rpm)
        consecutive_bad = 0
        k = -1
        try:
            self._preflight()
            start = np.asarray(self.servos.positions_deg(), dtype=float)
            start = (
                np.where(np.isfinite(start), start, plan.theta_deg[0]) if plan.n_states else start
            )
            moves = (
                move_times_s(plan.theta_deg, self.settings.speed_rpm, start)
                if plan.n_states
                else np.zeros(0)
            )
            self._result = result
            for k in range(plan.n_states):
                summary = self._run_state(
                    k, int(plan.indices[k]), plan.theta_deg[k], float(moves[k])
                )
                # Written once the next state's move is commanded (_attempt), so the write
                # and flush overlap the move instead of delaying it; here when no command
                # went out since (every attempt failed before it).
                self._write_pending()
                self._pending = summary
                self.progress.state_done(k, summary)
                consecutive_bad = consecutive_bad + 1 if summary["status"] == "bad" else 0
                if consecutive_bad >= self.settings.max_consecutive_bad:
                    self._write_pending()
                    k = -1  # this state has its summary: none is in flight
                    raise HardwareError(
                        f"{consecutive_bad} states in a row were bad (last: "
                        f"{self.last_reason}, after {summary['attempts']} attempts); "
                        "stopping the sweep: check the rig, then --resume"
                    )
            self._write_pending()
        except KeyboardInterrupt:  # Ctrl-C, or request_stop() honoured at a safe point
            self._stopping = True
            result.interrupted = True
            self._stop_servos(result)
            self._write_pending_after_stop(result)
        except (HsaError, OSError) as exc:
            # the port vanished, a safety refusal, the disk is full...: stop here. OSError:
            # a writer that does not turn its own write failures into HsaErrors.
            self._stopping = True
            result.error = exc
            self._stop_servos(result)
            self._write_pending_after_stop(result)
        j = len(result.summaries)  # the first state of the plan without a summary on disk
        if 0 <= k < plan.n_states and j <= k:
            result.stopped_at = {
                "step": self.step_offset + j,
                "index": int(plan.indices[j]),
                "theta_deg": plan.theta_deg[j].tolist(),
            }
        result.t_end_s = self.clock.now()
        return result


# ---------------------------------------------------------------------------------------
# Resume


@dataclass
class ResumeSet:
    """What earlier recordings of a sweep hold: ``done`` (grid index -> summary of every
    completed state), ``used`` (labels of the recordings that hold at least one state) and
    ``empty`` (labels of sweep recordings with no state at all: a sweep stopped or killed
    before its first state was written; there is nothing to resume from them) and
    ``end_s``, the latest last-message time of all of them (epoch s; None if none says):
    a resumed run on the simulated rig starts after it."""

    done: dict[int, dict[str, Any]] = field(default_factory=dict)
    used: list[str] = field(default_factory=list)
    empty: list[str] = field(default_factory=list)
    end_s: float | None = None


def resume_set(pieces: Sequence[SweepPiece], grid: Grid, *, redo_bad: bool = False) -> ResumeSet:
    """The completed states of earlier recordings, merged by the one rule for the pieces of
    a sweep (:func:`hsa_cli.sweep_pieces.merge_sweep_pieces`: a settled state beats an
    unsettled one, else the later record wins) and checked against ``grid``: a recording
    of another grid is an InputError; a summary whose angles are not that grid state's, or
    a malformed summary, a RecordingError naming the file, the message and the field. With
    ``redo_bad`` only settled states count as done. A sweep recording without any summary
    is listed in ``empty`` (the caller says so), not refused: it is what a sweep killed
    before its first state leaves."""
    merged = merge_sweep_pieces(pieces, empty_ok=True, grid=grid)
    ends = [p.last_time_s for p in pieces if p.last_time_s is not None]
    return ResumeSet(
        done={
            idx: st
            for idx, (st, _pi) in merged.states.items()
            if not redo_bad or st["status"] == "settled"
        },
        used=[pieces[i].label for i in merged.used],
        empty=[pieces[i].label for i in merged.empty],
        end_s=max(ends) if ends else None,
    )


def creep_from_states(states: Iterable[Any], min_states: int = 3) -> sm.CreepEstimator:
    """The rig's creep estimate as far as earlier sweep summaries tell it (``--resume``:
    pass it as ``SweepRunner(creep=)`` so the resumed run need not learn the time
    constant again): each summary's own free-fit time constant (``settle_model.tau_free_s``
    and its sd) counts as one state's fit. Summaries without one (``--settle wait``,
    recordings from before issue 15, malformed fields) or whose decay did not fit are
    skipped."""
    creep = sm.CreepEstimator(min_states=min_states)
    for st in states:
        m = st.get("settle_model") if isinstance(st, dict) else None
        if not isinstance(m, dict) or st.get("settle_method") not in ("model", "fallback"):
            continue
        vals = [m.get("tau_free_s"), m.get("tau_free_sd_s")]
        nums = [
            float(v)
            for v in vals
            if isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v) and v > 0
        ]
        why = str(m.get("reason", ""))
        misfit = "not a first-order" in why or "far from the rig's" in why
        if len(nums) == 2 and not misfit:
            creep.add_tau(sm.FreeTauFit(nums[0], nums[1], 0.0, 0))
    return creep


def completed_states(
    pieces: Sequence[SweepPiece], grid: Grid, *, redo_bad: bool = False
) -> dict[int, dict[str, Any]]:
    """Grid index -> summary of every state done in earlier recordings (:func:`resume_set`
    without the lists of files)."""
    return resume_set(pieces, grid, redo_bad=redo_bad).done
