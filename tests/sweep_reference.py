"""Test-only reference implementations for the sweep core (moved out of hsa_cli/sweep.py).

``FrameSettleDetector`` is the per-frame reference of :class:`hsa_cli.sweep.SettleDetector`
(same decisions, one Python step per frame); tests/test_sweep.py checks the batched
detector against it, frame for frame. ``_rotvec_rel`` is the scalar form of
:func:`hsa_cli.rotations.rotvec_relative`.
"""

from __future__ import annotations

import math
from collections import deque

import numpy as np

from hsa_cli.sweep import SettleOutcome, SettleSettings, drift_rates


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


class FrameSettleDetector:
    """The per-frame reference of :class:`SettleDetector` (same decisions, one Python step
    per frame; kept to check the batched one against). Feed it the mocap frames received
    after the Maestro reported no motion.

    ``feed(frame)`` returns None while undecided and a ``SettleOutcome`` once the state has
    settled and its record window is complete, has timed out, or has lost tracking of a
    body. Times are the frames' ``host_time_s``; ``t_still_s`` is when motion stopped.
    """

    def __init__(
        self, settings: SettleSettings, base_body: str, platform_body: str, t_still_s: float
    ) -> None:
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
        p, q = pose.position_m, pose.quat_xyzw
        if not math.isfinite(p[0] + p[1] + p[2] + q[0] + q[1] + q[2] + q[3]):  # NaN or inf
            return None
        return pose

    def _calm(self, rates: tuple[float, float]) -> bool:
        return rates[0] < self.s.position_rate_mm_s and rates[1] < self.s.rotation_rate_deg_s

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
                    "lost",
                    f"lost tracking of body '{name}' for {t - self._last_valid[name]:.2f} s",
                    t,
                    list(self._last_frames),
                )
        self._last_frames.append(frame)
        while self._last_frames and self._last_frames[0].host_time_s < t - self.s.record_window_s:
            self._last_frames.popleft()

        if self.phase == "recording":
            self._record.append(frame)
            if t >= self.t_settled_s + self.s.record_window_s:  # type: ignore[operator]
                return self._finish_record(t)
        else:
            self._settle_step(t, base is not None and plat is not None, plat)
            if self.phase == "recording":
                # The record window is [t_settled, t_settled + record_window], both ends in,
                # as hsa export csv labels the samples of a state.
                self._record = [frame]
        if self.phase == "settling" and t - self.t_still_s >= self.s.max_dwell_s:
            return self._outcome(
                "timeout",
                f"not settled within the max dwell of "
                f"{self.s.max_dwell_s:g} s (last drift "
                f"{self.last_rates[0]:.3g} mm/s, {self.last_rates[1]:.3g} "
                "deg/s)",
                t,
                list(self._last_frames),
            )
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
            self._slope.push(
                t - self._t_window_from_s,
                (
                    (p[0] - self._p_ref[0]) * 1000.0,
                    (p[1] - self._p_ref[1]) * 1000.0,
                    (p[2] - self._p_ref[2]) * 1000.0,
                    math.degrees(rv[0]),
                    math.degrees(rv[1]),
                    math.degrees(rv[2]),
                ),
            )
        self._slope.drop_before(t_min - self._t_window_from_s)
        if t - self._t_window_from_s < self.s.window_s - 1e-9:
            return  # a full window has not yet passed since motion stopped
        if self._n_valid_window < self.s.min_valid_fraction * len(self._window):
            return
        sl = self._slope.slopes()
        if sl is None:
            return
        rates = (
            math.sqrt(sl[0] ** 2 + sl[1] ** 2 + sl[2] ** 2),
            math.sqrt(sl[3] ** 2 + sl[4] ** 2 + sl[5] ** 2),
        )
        self.last_rates = rates
        if self._calm(rates):
            self.phase = "recording"
            self.t_settled_s = t

    def _finish_record(self, t: float) -> SettleOutcome | None:
        frames = self._record
        ok = [(f, self._valid(f, self.base), self._valid(f, self.platform)) for f in frames]
        both = [(f, p) for f, b, p in ok if b is not None and p is not None]
        valid_fraction = len(both) / max(1, len(frames))
        if both:
            rates = drift_rates(
                np.array([f.host_time_s for f, _ in both]),
                np.array([p.position_m for _, p in both]),
                np.array([p.quat_xyzw for _, p in both]),
            )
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
