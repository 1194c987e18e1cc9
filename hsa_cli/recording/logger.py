"""The logging loop behind ``hsa log``: every mocap frame, and servo positions polled at a
fixed rate, into a ``RecordingWriter``.

The source, servos, writer and clock are all injected (tests use fakes); the loop never
sleeps on its own: it waits inside ``mocap.poll(timeout)`` until the next servo poll or
status update is due, so frames are written as they arrive.

How a run ends (``LogStatus.stopped_by``; ``LogStatus.error`` holds the fault, if any, for
the caller to raise once the file is finished):

* ``duration`` / ``stop``: the duration passed or ``should_stop()`` said so;
* ``interrupt``, ``SIGTERM``, ``SIGHUP``: Ctrl-C or a stop signal. Inside
  :func:`stop_requests` (the shared hsa_cli.run_stop.StopRequests) a signal only sets a
  flag and the loop ends at its next step, so no frame is half written and no serial
  transaction is cut; a ``KeyboardInterrupt`` raised anywhere in the loop (outside it, or
  a second signal) ends it the same way;
* ``mocap lost``: frames had been flowing and none came for ``stream_timeout_s`` of clock
  time, or the source failed (``MocapError``);
* ``servos lost``: ``servo_retries`` servo reads in a row failed (port gone, timeouts);
* ``write error``: the recording could not be written (``OSError``, or the writer's own
  error such as ``RecordingWriteError``: disk full, ...).
"""

from __future__ import annotations

import contextlib
import math
import signal
from collections import deque
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from typing import Any

from hsa_cli.errors import HardwareError, HsaError, MocapError
from hsa_cli.protocols import Clock, FileSink, MocapSource, ServoReader
from hsa_cli.recorder import PulseToTheta, Recorder
from hsa_cli.run_stop import FIRST_ONLY, StopRequests
from hsa_cli.shutdown import Terminated

DEFAULT_STREAM_TIMEOUT_S = 3.0  # Motive streams at 100-360 Hz: 3 s of silence is not a hiccup
DEFAULT_SERVO_RETRIES = 3  # consecutive failed servo polls (each waited the Maestro's timeout)
SOURCE_COUNTERS = (
    "frames",
    "dropped_frames",
    "malformed_packets",
    "foreign_packets",
    "untracked_samples",
    "kernel_drops",
)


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
    error: HsaError | None = None  # the fault that ended the run (raise it after finishing)
    servos_stopped: str = ""  # how the servos were stopped at the end ("hold", "home"), if
    _recent: deque = field(default_factory=lambda: deque(maxlen=4096))
    _servo_recent: deque = field(default_factory=lambda: deque(maxlen=512))
    _last_frame: int | None = None

    @property
    def dropped_frames(self) -> int:
        """Frames lost by any count: the logger's own gaps or the source's counter."""
        return max(self.frame_gaps, int(self.source.get("dropped_frames", 0)))

    def as_dict(self) -> dict[str, Any]:
        return {
            "elapsed_s": self.elapsed_s,
            "frames": self.frames,
            "frame_gaps": self.frame_gaps,
            "dropped_frames": self.dropped_frames,
            "kernel_drops": int(self.source.get("kernel_drops", 0)),
            "frame_rate_hz": self.frame_rate_hz,
            "servo_samples": self.servo_samples,
            "servo_rate_hz": self.servo_rate_hz,
            "servo_errors": self.servo_errors,
            "stopped_by": self.stopped_by,
            "error": str(self.error) if self.error is not None else None,
            "servos_stopped": self.servos_stopped or None,
            "source": dict(self.source),
            "bodies": {
                k: {
                    "samples": b.samples,
                    "tracked": b.tracked,
                    "tracked_fraction": b.tracked / b.samples if b.samples else None,
                    "mean_error_mm": b.mean_error_m * 1000,
                }
                for k, b in self.bodies.items()
            },
        }


def stopped_by(stops: StopRequests) -> str:
    """How ``hsa log`` names the stop request of ``stops``: "interrupt" (Ctrl-C), "SIGTERM",
    "SIGHUP"; "" when none came."""
    if stops.signum is None:
        return ""
    return "interrupt" if stops.signum == signal.SIGINT else signal.Signals(stops.signum).name


@contextlib.contextmanager
def stop_requests() -> Iterator[StopRequests]:
    """The run's shared stop handlers (hsa_cli.run_stop, main thread only): the first
    SIGINT/SIGTERM/SIGHUP is only noted (``stops.requested``) and the logging loop ends at
    its next step, so a stop never cuts a frame write or a serial transaction in half; a
    second one raises at once (a run stuck in I/O). The caller calls
    ``stops.defer_to(lambda first: True)`` while it finishes the file, so no signal cuts
    that short either; :func:`stopped_by` names the request."""
    with StopRequests() as stops:
        stops.defer_to(FIRST_ONLY)
        yield stops


def _rate(times: deque, now: float, t_start: float, window_s: float = 1.0) -> float:
    """Samples per second (Hz) of the last ``window_s`` s: the samples timed in
    (now - window_s, now] over window_s (half open: a grid of rate r puts r * window_s
    samples in it, not one more). Until a whole window has passed since ``t_start``, the
    n - 1 intervals of the window's samples over their span (a whole second's denominator
    gave 12 fps for the first tenth of a second of 120 Hz); 0 for fewer than two.
    ``times`` (a deque of sample times, s, in order) keeps only the last ``window_s``."""
    while times and times[0] <= now - window_s:
        times.popleft()
    if now - t_start >= window_s:
        return len(times) / window_s
    span = times[-1] - times[0] if len(times) > 1 else 0.0
    return (len(times) - 1) / span if span > 0 else 0.0


def _write_error(writer: FileSink, exc: OSError, st: LogStatus) -> HsaError:
    return HsaError(
        f"{writer.path}: cannot write the recording ({exc.strerror or exc}); stopped "
        f"after {st.frames} frames and {st.servo_samples} servo samples, the "
        "file is finished up to there"
    )


def log_session(
    writer: FileSink,
    mocap: MocapSource,
    clock: Clock,
    *,
    servos: ServoReader | None = None,
    pulse_to_theta: PulseToTheta | None = None,
    duration_s: float | None = None,
    servo_hz: float = 50.0,
    status_interval_s: float = 0.25,
    on_status: Callable[[LogStatus], None] | None = None,
    should_stop: Callable[[], bool] | None = None,
    stream_timeout_s: float | None = DEFAULT_STREAM_TIMEOUT_S,
    servo_retries: int = DEFAULT_SERVO_RETRIES,
    on_notice: Callable[[str], None] | None = None,
) -> LogStatus:
    """Log until ``duration_s`` of clock time has passed, ``should_stop()`` is true, Ctrl-C,
    or a fault (see the module doc); never raises for those: the caller finishes the file,
    then raises ``status.error`` if set.

    writer: a FileSink (``RecordingWriter``; its ``path`` names the file in a write error).
    servos: a ServoReader (``pulses_us()``, ``positions_deg()``, ``is_moving()``), sampled
    every 1/servo_hz s of clock time by a :class:`hsa_cli.recorder.Recorder`;
    ``pulse_to_theta(pulses)`` (the servo port's ``degrees_from_pulses``) saves the second
    read of ``positions_deg()``. ``stream_timeout_s`` None or 0: never give up on the stream.
    ``on_notice(text)``: each servo read error as it happens.
    """
    t0 = clock.now()
    st = LogStatus(t_start_s=t0)
    rec = Recorder(
        writer, mocap, clock, servos=servos, servo_hz=servo_hz, pulse_to_theta=pulse_to_theta
    )
    next_status = t0
    end = t0 + duration_s if duration_s is not None else math.inf
    timeout = float(stream_timeout_s) if stream_timeout_s else math.inf
    failed_reads = 0
    try:
        while True:
            now = clock.now()
            last_frame_s = rec.last_frame_s if rec.frames else t0
            if now >= end:
                st.stopped_by = "duration"
                break
            if should_stop is not None and should_stop():
                st.stopped_by = "stop"
                break
            if st.frames and now - last_frame_s >= timeout:
                st.stopped_by = "mocap lost"
                st.error = MocapError(
                    f"motion capture stream lost: no frame for {now - last_frame_s:.1f} s "
                    f"(--stream-timeout {timeout:g}) after {st.frames} frames, the last "
                    f"numbered {st._last_frame}"
                )
                break
            if rec.servo_due(now):
                try:
                    sample = rec.read_servos()
                except Exception as exc:  # noqa: BLE001 - shown, counted, retried
                    rec.advance_schedule(now)
                    st.servo_errors += 1
                    st.last_servo_error = str(exc)
                    failed_reads += 1
                    if on_notice is not None:
                        on_notice(f"servo read failed ({failed_reads} in a row): {exc}")
                    if failed_reads >= servo_retries:
                        st.stopped_by = "servos lost"
                        st.error = HardwareError(
                            f"Maestro lost: {failed_reads} servo reads in a row failed, the "
                            f"last: {exc}"
                        )
                        break
                else:
                    failed_reads = 0
                    rec.write_servo_sample(sample)
                    st.servo_samples += 1
                    st._servo_recent.append(sample.time_s)
            wait = min(end, next_status) - now
            if servos is not None:
                wait = min(wait, rec.next_servo_s - now)
            if st.frames:
                wait = min(wait, last_frame_s + timeout - now)
            try:
                frames = rec.drain(max(wait, 0.0))
            except MocapError as exc:
                st.stopped_by = "mocap lost"
                st.error = exc
                break
            for f in frames:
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
                    c.position_m = b.position_m
            now = clock.now()
            if now >= next_status:
                _update(st, mocap, now)
                if on_status is not None:
                    on_status(st)
                next_status = now + status_interval_s
    except KeyboardInterrupt as exc:
        st.stopped_by = str(exc) if isinstance(exc, Terminated) else "interrupt"
    except OSError as exc:
        st.stopped_by = "write error"
        st.error = _write_error(writer, exc, st)
    except HsaError as exc:  # the writer's own (RecordingWriteError: disk full, exit 1)
        st.stopped_by = "write error"
        st.error = exc
    _update(st, mocap, clock.now())
    return st


def _update(st: LogStatus, mocap: MocapSource, now: float) -> None:
    st.elapsed_s = now - st.t_start_s
    st.frame_rate_hz = _rate(st._recent, now, st.t_start_s)
    st.servo_rate_hz = _rate(st._servo_recent, now, st.t_start_s)
    stats = mocap.stats
    st.source = {k: int(getattr(stats, k)) for k in SOURCE_COUNTERS}
