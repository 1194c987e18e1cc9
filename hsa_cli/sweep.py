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

import math
from collections import deque
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from hsa_cli.errors import InputError

ORDERS = ("gray", "lex")

# Speed assumed for planning when no --speed-rpm is given (the Maestro then does not limit
# the pulse ramp and the servo moves at its own top speed). Hitec HS-785HB at 6 V:
# about 1.14 s per 360 deg, i.e. ~53 rpm.
NOMINAL_FULL_SPEED_RPM = 52.6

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
        digits = digits_from_index(np.atleast_1d(np.asarray(index, dtype=np.int64)),
                                   self.radices)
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
    arr = np.broadcast_to(np.asarray(value, dtype=float), (4,)) if np.ndim(value) == 0 \
        else np.asarray(value, dtype=float)
    if arr.shape != (4,):
        raise InputError(f"{name} = {value!r}: expected one number or four (A, B, C, D)")
    if not np.all(np.isfinite(arr)):
        raise InputError(f"{name} = {value!r}: expected finite numbers")
    return arr


def grid_from_range(min_deg: float | Sequence[float] = 0.0,
                    max_deg: float | Sequence[float] = 180.0,
                    step_deg: float | Sequence[float] = 30.0) -> Grid:
    """The grid ``min, min+step, ... <= max`` per servo (each argument scalar or (4,) deg).

    The last value is ``max`` itself when the step divides the range; otherwise the grid
    stops at the last step below ``max`` (never beyond it: max is a safety limit).
    """
    lo, hi, step = (_per_servo(min_deg, "--min"), _per_servo(max_deg, "--max"),
                    _per_servo(step_deg, "--step"))
    values = []
    for j, name in enumerate("ABCD"):
        if step[j] <= 0:
            raise InputError(f"--step = {step[j]:g} for servo {name}: expected a positive step "
                             "in degrees")
        if hi[j] < lo[j]:
            raise InputError(f"--max = {hi[j]:g} is below --min = {lo[j]:g} for servo {name}: "
                             "expected min <= max")
        n = int(math.floor((hi[j] - lo[j]) / step[j] + 1e-9)) + 1
        if n > 1000:
            raise InputError(f"--step = {step[j]:g} gives {n} angles for servo {name}: expected "
                             "at most 1000")
        v = lo[j] + step[j] * np.arange(n)
        v[-1] = min(v[-1], hi[j])  # no rounding creep past the limit
        values.append(v)
    return Grid(tuple(values))  # type: ignore[arg-type]


def check_grid_within(grid: Grid, theta_min_deg: float, theta_max_deg: float) -> None:
    """Raise InputError if any grid angle lies outside the rig's allowed servo range."""
    for j, name in enumerate("ABCD"):
        v = grid.values_deg[j]
        if v[0] < theta_min_deg - 1e-9 or v[-1] > theta_max_deg + 1e-9:
            raise InputError(f"servo {name} grid {v[0]:g}..{v[-1]:g} deg leaves the rig's "
                             f"allowed range {theta_min_deg:g}..{theta_max_deg:g} deg "
                             "(servos.theta_min_deg/theta_max_deg in rig.toml)")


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


def move_times_s(theta_deg: np.ndarray, speed_rpm: float | None,
                 start_theta_deg: np.ndarray | None = None) -> np.ndarray:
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
    rotation_rate_deg_s: float = 0.25
    record_window_s: float = 1.0
    max_dwell_s: float = 10.0
    min_valid_fraction: float = 0.9
    lost_tracking_s: float = 1.0

    def __post_init__(self) -> None:
        for name in ("window_s", "position_rate_mm_s", "rotation_rate_deg_s",
                     "record_window_s", "max_dwell_s", "lost_tracking_s"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise InputError(f"settle setting {name} = {v!r}: expected a positive number")
        if not 0.0 < self.min_valid_fraction <= 1.0:
            raise InputError(f"settle setting min_valid_fraction = {self.min_valid_fraction!r}: "
                             "expected a fraction in (0, 1]")
        if self.max_dwell_s < self.min_dwell_s:
            raise InputError(f"max dwell {self.max_dwell_s:g} s is shorter than the minimum "
                             f"dwell {self.min_dwell_s:g} s (settle window + record window)")

    @property
    def min_dwell_s(self) -> float:
        """Shortest possible hold of one state after motion stops: settle + record window."""
        return self.window_s + self.record_window_s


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
    return SettleSettings(window_s=lo / 2, position_rate_mm_s=base.position_rate_mm_s,
                          rotation_rate_deg_s=base.rotation_rate_deg_s,
                          record_window_s=lo / 2, max_dwell_s=hi,
                          min_valid_fraction=base.min_valid_fraction,
                          lost_tracking_s=base.lost_tracking_s)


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

    def duration_bounds_s(self, speed_rpm: float | None, settle: SettleSettings,
                          start_theta_deg: np.ndarray | None = None) -> tuple[float, float]:
        """(lower, upper) bound of the run's duration, s: every move at ``speed_rpm`` plus
        the minimum dwell per state (lower), or the maximum dwell plus the record window
        per state (upper: every state times out once). Retries are not included."""
        if self.n_states == 0:
            return 0.0, 0.0
        moves = float(move_times_s(self.theta_deg, speed_rpm, start_theta_deg).sum())
        return (moves + self.n_states * settle.min_dwell_s,
                moves + self.n_states * (settle.max_dwell_s + settle.record_window_s))

    def describe(self) -> dict[str, Any]:
        return {"order": self.order, "n_grid_states": self.grid.n_states,
                **self.grid.describe()}


def plan_sweep(grid: Grid, order: str = "gray", completed: Iterable[int] = ()) -> SweepPlan:
    """The plan for ``grid`` in ``order``, leaving out grid indices in ``completed``."""
    indices = order_indices(grid, order)
    done = np.fromiter((int(i) for i in completed), dtype=np.int64)
    keep = ~np.isin(indices, done)
    indices = indices[keep]
    return SweepPlan(grid, order, indices, grid.theta_from_index(indices)
                     if len(indices) else np.zeros((0, 4)), int((~keep).sum()))


# ---------------------------------------------------------------------------------------
# Settle detection on a live pose stream


def _rotvec_rel(q_ref_xyzw: tuple[float, ...], q_xyzw: tuple[float, ...]) -> tuple[float, ...]:
    """Rotation vector (rad) of q relative to q_ref, i.e. log(q_ref^-1 q), shortest way."""
    x1, y1, z1, w1 = q_ref_xyzw
    x2, y2, z2, w2 = q_xyzw
    # conj(q1) * q2
    w = w1 * w2 + x1 * x2 + y1 * y2 + z1 * z2
    x = w1 * x2 - x1 * w2 - y1 * z2 + z1 * y2
    y = w1 * y2 + x1 * z2 - y1 * w2 - z1 * x2
    z = w1 * z2 - x1 * y2 + y1 * x2 - z1 * w2
    if w < 0:
        w, x, y, z = -w, -x, -y, -z
    s = math.sqrt(x * x + y * y + z * z)
    if s < 1e-12:
        return (2 * x, 2 * y, 2 * z)
    k = 2.0 * math.atan2(s, w) / s
    return (k * x, k * y, k * z)


class _SlidingSlope:
    """Least-squares slope of K channels over a sliding time window, O(1) per sample.

    Running sums over the samples in the window (times relative to an origin, so the sums
    stay small); samples older than the window fall out as new ones arrive.
    """

    def __init__(self, n_channels: int) -> None:
        self.k = n_channels
        self.samples: deque[tuple[float, tuple[float, ...]]] = deque()
        self.n = 0
        self.st = 0.0
        self.stt = 0.0
        self.sx = [0.0] * n_channels
        self.stx = [0.0] * n_channels

    def _add(self, t: float, x: tuple[float, ...], sign: float) -> None:
        self.n += int(sign)
        self.st += sign * t
        self.stt += sign * t * t
        for c in range(self.k):
            self.sx[c] += sign * x[c]
            self.stx[c] += sign * t * x[c]

    def push(self, t: float, x: tuple[float, ...]) -> None:
        self.samples.append((t, x))
        self._add(t, x, 1.0)

    def drop_before(self, t_min: float) -> None:
        while self.samples and self.samples[0][0] < t_min:
            t, x = self.samples.popleft()
            self._add(t, x, -1.0)

    def clear(self) -> None:
        self.__init__(self.k)  # type: ignore[misc]

    def slopes(self) -> list[float] | None:
        """Per-channel slope, or None with fewer than 3 samples or no time spread."""
        if self.n < 3:
            return None
        den = self.n * self.stt - self.st * self.st
        if den <= 1e-12 * max(1.0, self.stt * self.n):
            return None
        return [(self.n * self.stx[c] - self.st * self.sx[c]) / den for c in range(self.k)]


def drift_rates(time_s: np.ndarray, position_m: np.ndarray, quat_xyzw: np.ndarray
                ) -> tuple[float, float]:
    """Least-squares drift rates of a pose stream: (position mm/s, rotation deg/s).

    time_s (N,), position_m (N, 3), quat_xyzw (N, 4) (valid samples only). NaN with fewer
    than 3 samples.
    """
    t = np.asarray(time_s, dtype=float)
    if len(t) < 3 or np.ptp(t) <= 0:
        return math.nan, math.nan
    q = np.asarray(quat_xyzw, dtype=float)
    rot = np.array([_rotvec_rel(tuple(q[0]), tuple(qi)) for qi in q])
    x = np.hstack([np.asarray(position_m, dtype=float) * 1000.0, np.degrees(rot)])
    tc = t - t.mean()
    slope = (tc[:, None] * (x - x.mean(axis=0))).sum(axis=0) / (tc * tc).sum()
    return float(np.linalg.norm(slope[:3])), float(np.linalg.norm(slope[3:]))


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


class SettleDetector:
    """Feed it the mocap frames received after the Maestro reported no motion.

    ``feed(frame)`` returns None while undecided and a ``SettleOutcome`` once the state has
    settled and its record window is complete, has timed out, or has lost tracking of a
    body. Times are the frames' ``host_time_s``; ``t_still_s`` is when motion stopped.
    """

    def __init__(self, settings: SettleSettings, base_body: str, platform_body: str,
                 t_still_s: float) -> None:
        self.s = settings
        self.base = base_body
        self.platform = platform_body
        self.t_still_s = float(t_still_s)
        self._t_window_from_s = self.t_still_s  # settle windows may start from here
        self.phase = "settling"
        self.t_settled_s: float | None = None
        self._slope = _SlidingSlope(6)
        self._window: deque[tuple[float, bool]] = deque()  # (t, both bodies valid)
        self._n_valid_window = 0
        self._record: list = []
        self._last_valid = {base_body: self.t_still_s, platform_body: self.t_still_s}
        self._p_ref: tuple[float, ...] | None = None
        self._q_ref: tuple[float, ...] | None = None
        self._last_frames: deque = deque()  # the most recent record-window of frames
        self.last_rates = (math.nan, math.nan)

    def _valid(self, frame, name: str):
        pose = frame.bodies.get(name)
        if pose is None or not pose.tracking_valid:
            return None
        if not all(math.isfinite(v) for v in (*pose.position_m, *pose.quat_xyzw)):
            return None
        return pose

    def _calm(self, rates: tuple[float, float]) -> bool:
        return (rates[0] < self.s.position_rate_mm_s and rates[1] < self.s.rotation_rate_deg_s)

    def _outcome(self, status: str, reason: str, t: float, frames: list) -> SettleOutcome:
        rates = self.last_rates
        return SettleOutcome(status, reason, self.t_settled_s, t, frames, rates[0], rates[1])

    def feed(self, frame) -> SettleOutcome | None:
        t = float(frame.host_time_s)
        if t < self.t_still_s:
            return None
        base = self._valid(frame, self.base)
        plat = self._valid(frame, self.platform)
        for name, pose in ((self.base, base), (self.platform, plat)):
            if pose is not None:
                self._last_valid[name] = t
            elif t - self._last_valid[name] >= self.s.lost_tracking_s:
                self._last_frames.append(frame)
                return self._outcome(
                    "lost", f"lost tracking of body '{name}' for "
                    f"{t - self._last_valid[name]:.2f} s", t, list(self._last_frames))
        self._last_frames.append(frame)
        while self._last_frames and \
                self._last_frames[0].host_time_s < t - self.s.record_window_s:
            self._last_frames.popleft()

        if self.phase == "recording":
            self._record.append(frame)
            if t >= self.t_settled_s + self.s.record_window_s:  # type: ignore[operator]
                return self._finish_record(t)
        else:
            self._settle_step(t, base is not None and plat is not None, plat)
        if self.phase == "settling" and t - self.t_still_s >= self.s.max_dwell_s:
            return self._outcome("timeout", f"not settled within the max dwell of "
                                 f"{self.s.max_dwell_s:g} s (last drift "
                                 f"{self.last_rates[0]:.3g} mm/s, {self.last_rates[1]:.3g} "
                                 "deg/s)", t, list(self._last_frames))
        return None

    def _settle_step(self, t: float, both_valid: bool, plat) -> None:
        self._window.append((t, both_valid))
        self._n_valid_window += both_valid
        t_min = t - self.s.window_s
        while self._window and self._window[0][0] < t_min:
            self._n_valid_window -= self._window.popleft()[1]
        if both_valid:
            if self._p_ref is None:
                self._p_ref, self._q_ref = plat.position_m, plat.quat_xyzw
            p = plat.position_m
            rv = _rotvec_rel(self._q_ref, plat.quat_xyzw)  # type: ignore[arg-type]
            self._slope.push(t - self._t_window_from_s, (
                (p[0] - self._p_ref[0]) * 1000.0, (p[1] - self._p_ref[1]) * 1000.0,
                (p[2] - self._p_ref[2]) * 1000.0,
                math.degrees(rv[0]), math.degrees(rv[1]), math.degrees(rv[2])))
        self._slope.drop_before(t_min - self._t_window_from_s)
        if t - self._t_window_from_s < self.s.window_s - 1e-9:
            return  # a full window has not yet passed since motion stopped
        if self._n_valid_window < self.s.min_valid_fraction * len(self._window):
            return
        sl = self._slope.slopes()
        if sl is None:
            return
        rates = (math.sqrt(sl[0] ** 2 + sl[1] ** 2 + sl[2] ** 2),
                 math.sqrt(sl[3] ** 2 + sl[4] ** 2 + sl[5] ** 2))
        self.last_rates = rates
        if self._calm(rates):
            self.phase = "recording"
            self.t_settled_s = t
            self._record = []

    def _finish_record(self, t: float) -> SettleOutcome | None:
        frames = self._record
        ok = [(f, self._valid(f, self.base), self._valid(f, self.platform)) for f in frames]
        both = [(f, p) for f, b, p in ok if b is not None and p is not None]
        valid_fraction = len(both) / max(1, len(frames))
        if both:
            rates = drift_rates(np.array([f.host_time_s for f, _ in both]),
                                np.array([p.position_m for _, p in both]),
                                np.array([p.quat_xyzw for _, p in both]))
        else:
            rates = (math.nan, math.nan)
        self.last_rates = rates
        if valid_fraction >= self.s.min_valid_fraction and self._calm(rates):
            return self._outcome("settled", "", t, frames)
        # The record window did not hold still (or lost too many samples): settle again.
        self.phase = "settling"
        self.t_settled_s = None
        self._record = []
        self._slope.clear()
        self._window.clear()
        self._n_valid_window = 0
        self._p_ref = self._q_ref = None
        self._t_window_from_s = t  # the next settle window starts now
        return None
