"""The logging loop behind ``hsa log``: every mocap frame, and servo positions polled at a
fixed rate, into a ``RecordingWriter``.

The source, servos, writer and clock are all injected (tests use fakes); the loop never
sleeps on its own: it waits inside ``mocap.poll(timeout)`` until the next servo poll or
status update is due, so frames are written as they arrive.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from hsa_cli.mocap import MocapSource
from hsa_cli.sim.clock import Clock


@dataclass
class BodyCounts:
    samples: int = 0
    tracked: int = 0
    mean_error_m: float = math.nan
    position_m: tuple[float, float, float] = (math.nan, math.nan, math.nan)


@dataclass
class LogStatus:
    """What the live view shows; updated in place by ``log_session``."""

    t_start_s: float
    elapsed_s: float = 0.0
    frames: int = 0
    frame_gaps: int = 0  # frames missing by frame number, seen by the logger itself
    frame_rate_hz: float = 0.0
    servo_samples: int = 0
    servo_rate_hz: float = 0.0
    servo_errors: int = 0
    last_servo_error: str = ""
    bodies: dict[str, BodyCounts] = field(default_factory=dict)
    source: dict[str, int] = field(default_factory=dict)  # the source's MocapStats
    stopped_by: str = ""
    _recent: deque = field(default_factory=lambda: deque(maxlen=4096))
    _servo_recent: deque = field(default_factory=lambda: deque(maxlen=512))
    _last_frame: int | None = None

    def as_dict(self) -> dict[str, Any]:
        return {
            "elapsed_s": self.elapsed_s, "frames": self.frames,
            "frame_gaps": self.frame_gaps, "frame_rate_hz": self.frame_rate_hz,
            "servo_samples": self.servo_samples, "servo_rate_hz": self.servo_rate_hz,
            "servo_errors": self.servo_errors, "stopped_by": self.stopped_by,
            "source": dict(self.source),
            "bodies": {k: {"samples": b.samples, "tracked": b.tracked,
                           "tracked_fraction": b.tracked / b.samples if b.samples else None,
                           "mean_error_mm": b.mean_error_m * 1000}
                       for k, b in self.bodies.items()},
        }


def _rate(times: deque, now: float, window_s: float = 1.0) -> float:
    while times and times[0] < now - window_s:
        times.popleft()
    return len(times) / window_s


def log_session(
    writer: Any,
    mocap: MocapSource,
    clock: Clock,
    *,
    servos: Any = None,
    duration_s: float | None = None,
    servo_rate_hz: float = 50.0,
    status_interval_s: float = 0.25,
    on_status: Callable[[LogStatus], None] | None = None,
    should_stop: Callable[[], bool] | None = None,
) -> LogStatus:
    """Log until ``duration_s`` of clock time has passed, ``should_stop()`` is true, or
    Ctrl-C (KeyboardInterrupt is caught: the caller still finishes the file).

    servos: anything with ``pulses_us()`` (4,), ``positions_deg()`` (4,) and
    ``is_moving()``; read every 1/servo_rate_hz s of clock time.
    """
    t0 = clock.now()
    st = LogStatus(t_start_s=t0)
    servo_dt = 1.0 / servo_rate_hz
    next_servo = t0
    next_status = t0
    end = t0 + duration_s if duration_s is not None else math.inf
    try:
        while True:
            now = clock.now()
            if now >= end:
                st.stopped_by = "duration"
                break
            if should_stop is not None and should_stop():
                st.stopped_by = "stop"
                break
            if servos is not None and now >= next_servo:
                try:
                    pulses = np.asarray(servos.pulses_us(), float)
                    theta = np.asarray(servos.positions_deg(), float)
                    moving = bool(servos.is_moving())
                except Exception as exc:  # noqa: BLE001 - shown, counted, logging goes on
                    st.servo_errors += 1
                    st.last_servo_error = str(exc)
                else:
                    t = clock.now()
                    writer.write_servo_state(t, theta, pulses, moving)
                    st.servo_samples += 1
                    st._servo_recent.append(t)
                next_servo += servo_dt
                if next_servo <= now:  # fell behind: resume the grid, do not burst
                    next_servo = now + servo_dt
            wait = min(end, next_status) - now
            if servos is not None:
                wait = min(wait, next_servo - now)
            for f in mocap.poll(timeout_s=max(wait, 0.0)):
                writer.write_mocap_frame(f)
                st.frames += 1
                st._recent.append(f.host_time_s)
                if st._last_frame is not None and f.frame_number > st._last_frame + 1:
                    st.frame_gaps += f.frame_number - st._last_frame - 1
                st._last_frame = f.frame_number
                for name, b in f.bodies.items():
                    c = st.bodies.get(name)
                    if c is None:
                        c = st.bodies[name] = BodyCounts()
                    c.samples += 1
                    c.tracked += bool(b.tracking_valid)
                    c.mean_error_m = float(b.mean_error_m)
                    c.position_m = tuple(b.position_m)
            now = clock.now()
            if now >= next_status:
                _update(st, mocap, now)
                if on_status is not None:
                    on_status(st)
                next_status = now + status_interval_s
    except KeyboardInterrupt:
        st.stopped_by = "interrupt"
    _update(st, mocap, clock.now())
    return st


def _update(st: LogStatus, mocap: Any, now: float) -> None:
    st.elapsed_s = now - st.t_start_s
    st.frame_rate_hz = _rate(st._recent, now)
    st.servo_rate_hz = _rate(st._servo_recent, now)
    stats = getattr(mocap, "stats", None)
    if stats is not None:
        st.source = {k: int(getattr(stats, k)) for k in (
            "frames", "dropped_frames", "malformed_packets", "foreign_packets",
            "untracked_samples") if hasattr(stats, k)}
