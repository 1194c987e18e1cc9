"""The one run loop's recorder: sample the servos on a schedule, drain the motion capture,
write both to a recording sink, all on one injected clock.

``hsa log`` (hsa_cli.recording.logger.log_session), ``hsa play`` (hsa_cli.cli.play) and
``hsa sweep`` (hsa_cli.sweep.SweepRunner) each wrap one :class:`Recorder` in their own
control loop (a duration, a keyframe trajectory, a grid of settle decisions); what they
record and how is this module's, written against the typed interfaces of
hsa_cli.protocols (no feature probes).

Servo schedule: a sample is due every ``1/servo_hz`` s of clock time on a fixed grid from
the first sample; a loop that fell behind (a long stall) resumes the grid from now instead
of bursting to catch up. ``sample_servos(extra=True)`` adds a sample off the grid (at a
state change: right after a move, at the end) without pushing the next due one back.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import NamedTuple

import numpy as np

from hsa_cli.mocap import MocapFrame
from hsa_cli.protocols import Clock, MocapSource, RecordingSink, ServoReader

PulseToTheta = Callable[[np.ndarray], np.ndarray]


class ServoSample(NamedTuple):
    """One servo-state sample: clock time (s), angles (4,) deg, pulses (4,) us, moving."""

    time_s: float
    theta_deg: np.ndarray
    pulse_us: np.ndarray
    moving: bool


class Recorder:
    """Servo samples and mocap frames of one run into ``sink``.

    servos: a ServoReader, or None (mocap only). pulse_to_theta(pulses_us) -> theta_deg:
    angles from the pulses just read (one read per sample, so angles match pulses; the
    servo port's ``degrees_from_pulses``); None: ``servos.positions_deg()`` (a second read).
    write_frames: False takes frames without writing them (the sweep's "window"/"none"
    frame logging writes the ones it keeps with :meth:`write_frames`).
    before_look: called before every poll (the run's safe point for a stop request: it
    raises KeyboardInterrupt there, never inside a write).
    """

    def __init__(
        self,
        sink: RecordingSink,
        mocap: MocapSource,
        clock: Clock,
        *,
        servos: ServoReader | None = None,
        servo_hz: float = 50.0,
        pulse_to_theta: PulseToTheta | None = None,
        write_frames: bool = True,
        before_look: Callable[[], None] | None = None,
    ) -> None:
        self.sink, self.mocap, self.clock, self.servos = sink, mocap, clock, servos
        self.period_s = 1.0 / servo_hz
        self.pulse_to_theta = pulse_to_theta
        self.write_all = write_frames
        self.before_look = before_look
        self.next_servo_s = -math.inf  # the first sample is due at once
        self.last_servo_s = -math.inf
        self.last_frame_s = math.nan  # clock time of the last poll that returned frames
        self.moving = True  # the last sample's moving flag (True before any)
        self.frames = 0  # frames taken from the source
        self.frames_written = 0
        self.servo_samples = 0

    # -- servos --------------------------------------------------------------------------

    def servo_due(self, now_s: float | None = None) -> bool:
        now = self.clock.now() if now_s is None else now_s
        return self.servos is not None and now >= self.next_servo_s - 1e-6

    def read_servos(self, moving: bool | None = None) -> ServoSample:
        """Read one servo sample now, without writing it (errors of the port propagate)."""
        assert self.servos is not None, "Recorder without servos"
        t = self.clock.now()
        pulses = np.asarray(self.servos.pulses_us(), dtype=float)
        if self.pulse_to_theta is not None:
            theta = np.asarray(self.pulse_to_theta(pulses), dtype=float)
        else:
            theta = np.asarray(self.servos.positions_deg(), dtype=float)
        if moving is None:
            moving = bool(self.servos.is_moving())
        return ServoSample(t, theta, pulses, moving)

    def write_servo_sample(self, sample: ServoSample, *, extra: bool = False) -> None:
        """Write a sample read by :meth:`read_servos` and move the schedule on (not for an
        ``extra`` one while the next due sample is still ahead)."""
        self.sink.write_servo_state(sample.time_s, sample.theta_deg, sample.pulse_us, sample.moving)
        self.moving = sample.moving
        self.servo_samples += 1
        self.last_servo_s = sample.time_s
        if not (extra and self.next_servo_s > sample.time_s):
            self.advance_schedule(sample.time_s)

    def sample_servos(self, moving: bool | None = None, *, extra: bool = False) -> bool:
        """Read and write one servo-state sample now; returns its moving flag (``moving``
        given: the caller knows it, no ``is_moving`` read). Errors of the port propagate
        (the caller counts, retries or turns them into a fault) and leave the schedule
        alone."""
        sample = self.read_servos(moving)
        self.write_servo_sample(sample, extra=extra)
        return sample.moving

    def advance_schedule(self, now_s: float) -> None:
        """Move the next due sample one period on (also after a failed read)."""
        nxt = self.next_servo_s + self.period_s
        self.next_servo_s = nxt if nxt > now_s else now_s + self.period_s

    def sample_if_due(self, moving: bool | None = None) -> bool:
        """A servo sample when one is due; True if one was taken."""
        if not self.servo_due():
            return False
        self.sample_servos(moving)
        return True

    # -- mocap ---------------------------------------------------------------------------

    def drain(self, timeout_s: float = 0.0) -> list[MocapFrame]:
        """The frames received since the last look (waiting up to ``timeout_s`` for the
        first), written when ``write_frames``; ``last_frame_s`` is updated when any came."""
        if self.before_look is not None:
            self.before_look()
        frames = self.mocap.poll(timeout_s)
        if frames:
            self.frames += len(frames)
            self.last_frame_s = self.clock.now()
            if self.write_all:
                self.write_frames(frames)
        return frames

    def write_frames(self, frames: Sequence[MocapFrame]) -> None:
        write = self.sink.write_mocap_frame
        for f in frames:
            write(f)
        self.frames_written += len(frames)

    def look(self, timeout_s: float = 0.0) -> list[MocapFrame]:
        """One step of a recording loop: drain the stream, then a servo sample if due."""
        frames = self.drain(timeout_s)
        if self.servos is not None:
            self.sample_if_due()
        return frames
