"""A keyframe trajectory played on the rig while recording (what ``hsa play`` runs per
speed), on the typed interfaces of hsa_cli.protocols; the command (hsa_cli.cli.play) parses,
opens the rig and the writer, prints.

:func:`play_trajectory` plays one speed: targets logged, every move blocking until the
servos are still (the Maestro's own ramp, or host-side stepping below ~6 RPM) while a
:class:`PlayRecorder` (the one run loop's hsa_cli.recorder.Recorder) drains the motion
capture and samples the servos on the ``servo_hz`` grid at least every ``TICK_S``; each look
is the safe point where a stop request (Ctrl-C, SIGTERM, SIGHUP) is raised. However the run
ends, the servos are stopped per ``on_interrupt`` and the recording is finished with
``hsa.play`` metadata (``completed``, ``keyframes_completed``, ``speed_mode``; after an
early end ``stopped_by`` and ``stopped_at_s``). :class:`PlayRun` says how far it got.
"""

from __future__ import annotations

import contextlib
import math
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from hsa_cli.errors import HardwareError, HsaError, InputError
from hsa_cli.evaluation import speed_label
from hsa_cli.protocols import (
    Clock,
    FinishingSink,
    MocapSource,
    RecordingSink,
    ServoPort,
    StopControl,
)
from hsa_cli.recorder import Recorder
from hsa_cli.run_stop import FIRST_ONLY, signal_name, signum_of
from hsa_cli.servo_stop import stop_servos  # the stop after an early end (hsa sweep's too)
from hsa_cli.trajectory import DEG_PER_S_PER_RPM, Trajectory

TICK_S = 0.005  # longest wait between two looks at the mocap stream and the servo log
# (also during a move: the servo layer's on_tick hook, see hsa_cli.hardware.servos)


def keyframe_durations_s(
    traj: Trajectory, speed_rpm: float, start_theta_deg: np.ndarray | None = None
) -> np.ndarray:
    """(K,) expected duration of each keyframe at ``speed_rpm``: the longer of its nominal
    segment time and its largest servo travel at that speed, plus its hold (the terms of
    ``Trajectory.expected_duration_s``, which is their sum). Start: the first keyframe, or
    ``start_theta_deg`` (where the servos are; unknown channels count as no travel)."""
    first = traj.theta_deg[0]
    if start_theta_deg is not None:
        start = np.asarray(start_theta_deg, dtype=float)
        first = np.where(np.isfinite(start), start, first)
    prev = np.vstack([first[None, :], traj.theta_deg[:-1]])
    travel_deg = np.max(np.abs(traj.theta_deg - prev), axis=1)
    move_s = travel_deg / (float(speed_rpm) * DEG_PER_S_PER_RPM)
    return np.maximum(traj.segment_durations_s, move_s) + traj.hold_s


@dataclass
class PlayRun:
    """One speed's run as it goes (what the summary after a stop is made of)."""

    speed_rpm: float
    path: Path
    keyframes_total: int
    started: bool = False  # its recording was created
    finished: bool = False  # the file was closed (completed or not)
    complete: bool = False  # every keyframe done
    keyframes_done: int = 0
    keyframe: int = -1  # the keyframe under way (0-based), -1 before the first
    label: str = ""
    t_s: float = 0.0  # trajectory time reached (rig clock, from the run's start)
    stats: dict[str, Any] = field(default_factory=dict)
    servos_stopped: bool | None = None  # after an early end: did the stop command go out
    stop_failure: str = ""

    def summary(self) -> dict[str, Any]:
        out = {
            "path": str(self.path),
            "speed_rpm": self.speed_rpm,
            "completed": self.complete,
            "keyframes": self.keyframes_done,
            "keyframes_total": self.keyframes_total,
            **self.stats,
        }
        if self.started and not self.complete:
            out["stopped_at"] = {
                "keyframe": self.keyframe + 1,
                "label": self.label,
                "t_s": self.t_s,
            }
        return out

    def where(self) -> str:
        """``keyframe 12/33 ('bend C') at t = 34.2 s`` (the point the run had reached)."""
        if self.keyframe < 0:
            return "before the first keyframe"
        return (
            f"keyframe {self.keyframe + 1}/{self.keyframes_total} ({self.label!r}) at "
            f"t = {self.t_s:.1f} s"
        )


class PlayHooks:
    """What a play tells its progress display (the CLI draws from these); no-ops here.

    begin_run(durations_s): a speed starts, (K,) expected seconds per keyframe;
    keyframe(k, t0_s, status): keyframe k starts; tick(now_s): at every look;
    detail(text): a keyframe is done (shown with -v); end_run(expected_s): the speed is done.
    """

    def begin_run(self, durations_s: np.ndarray) -> None:
        pass

    def keyframe(self, k: int, t0: float, status: str) -> None:
        pass

    def tick(self, now: float, force: bool = False) -> None:
        pass

    def detail(self, text: str) -> None:
        pass

    def end_run(self, expected_s: float) -> None:
        pass


class PlayRecorder:
    """The play's recorder (hsa_cli.recorder.Recorder): every mocap frame and, on a fixed
    schedule, the servo state (same clock), plus the run's position and progress.

    ``on_tick`` is the servo layer's hook (ServoArray.move(..., on_tick=...)): a move that
    blocks (host-side stepping, or waiting for the Maestro's ramp) calls it at least every
    ``TICK_S``, so frames are drained and servo states logged throughout every move. Each
    look is also the run's safe point for a stop (``stop.check()``: never inside a write)."""

    def __init__(
        self,
        writer: RecordingSink,
        servos: ServoPort,
        mocap: MocapSource,
        clock: Clock,
        servo_hz: float,
        stop: StopControl | None = None,
        progress: PlayHooks | None = None,
        run: PlayRun | None = None,
        t_start_s: float = 0.0,
    ) -> None:
        self.rec = Recorder(
            writer,
            mocap,
            clock,
            servos=servos,
            servo_hz=servo_hz,
            pulse_to_theta=servos.degrees_from_pulses,
            before_look=stop.check if stop is not None else None,
        )
        self.clock = clock
        self.period_s = self.rec.period_s
        self.progress = progress
        self.run = run
        self.t_start_s = t_start_s

    @property
    def moving(self) -> bool:
        return self.rec.moving

    @property
    def frames(self) -> int:
        return self.rec.frames_written

    @property
    def states(self) -> int:
        return self.rec.servo_samples

    def servo_state(self, extra: bool = False) -> None:
        """Log the servo state now; ``extra``: an added sample (right after a move, at the
        end) that leaves the schedule alone, so the next due sample is not pushed back."""
        self.rec.sample_servos(extra=extra)

    def tick(self, timeout_s: float = 0.0) -> None:
        """One look: frames received so far (waiting up to timeout_s), servo state if due."""
        self.rec.look(timeout_s)
        now = self.clock.now()
        if self.run is not None:
            self.run.t_s = now - self.t_start_s
        if self.progress is not None:
            self.progress.tick(now)

    def on_tick(self, t_s: float) -> None:
        """The servo layer's hook: the move sleeps, so this only looks (no waiting)."""
        self.tick(0.0)


def _wait(
    logger: PlayRecorder, until_s: float, need_still: bool, give_up_s: float, what: str
) -> None:
    clock = logger.clock
    while True:
        now = clock.now()
        if now >= until_s and not (need_still and logger.moving):
            return
        if now >= give_up_s:
            raise HardwareError(
                f"servos still moving at {what} after "
                f"{give_up_s - until_s:.1f} s beyond the expected time"
            )
        logger.tick(min(TICK_S, max(until_s - now, 0.0)) if now < until_s else TICK_S)


def check_keyframes(servos: ServoPort, traj: Trajectory) -> None:
    """Every keyframe inside the servos' pulse windows (InputError naming the keyframe),
    before any byte is sent or any file made."""
    for k, theta in enumerate(traj.theta_deg):  # pulse windows, before any byte or file
        try:
            servos.pulses_for(theta)
        except InputError as exc:
            raise type(exc)(f"{traj.source}: keyframe {k + 1} ({traj.labels[k]}): {exc}") from None


def play_trajectory(
    servos: ServoPort,
    mocap: MocapSource,
    clock: Clock,
    traj: Trajectory,
    speed_rpm: float,
    *,
    path: Path,
    open_sink: Callable[[dict[str, Any]], FinishingSink],
    servo_hz: float,
    on_interrupt: str = "hold",
    run: PlayRun | None = None,
    stop: StopControl | None = None,
    hooks: PlayHooks | None = None,
) -> dict[str, Any]:
    """Play ``traj`` once at ``speed_rpm``, recording into ``open_sink(metadata)`` (the
    caller's writer for ``path``, given the play's metadata); returns a summary of the run.

    ``run`` (made here when not given) records how far it got, for the caller's summary
    when this raises. Whatever ends the run early (KeyboardInterrupt from ``stop`` at a safe
    point, a rig fault, a failed write), the servos are stopped per ``on_interrupt`` and
    the file is finished with ``hsa.play`` ``completed = false`` before it propagates.
    """
    check_keyframes(servos, traj)
    run = run if run is not None else PlayRun(speed_rpm, path, len(traj))
    tracker = hooks if hooks is not None else PlayHooks()
    rate = speed_rpm * DEG_PER_S_PER_RPM
    meta = {
        "trajectory": traj.name,
        "trajectory_source": traj.source,
        "keyframes": len(traj),
        "servo_log_hz": servo_hz,
        "nominal_duration_s": traj.nominal_duration_s,
    }
    stats = mocap.stats
    dropped0 = stats.dropped_frames
    durations = keyframe_durations_s(traj, speed_rpm, servos.positions_deg())
    writer = open_sink(meta)
    run.started = True
    t_start = clock.now()
    tracker.begin_run(durations)
    log = PlayRecorder(writer, servos, mocap, clock, servo_hz, stop, tracker, run, t_start)
    completed = 0
    pending: BaseException | None = None
    try:
        if stop is not None:
            stop.defer_to(FIRST_ONLY)  # a stop waits for the next look (log.tick)
        servos.set_speed_rpm(speed_rpm)
        log.tick(0.0)  # a servo state before the first move and the first frames
        for k, theta in enumerate(traj.theta_deg):
            t0 = clock.now()
            run.keyframe, run.label = k, traj.labels[k]
            tracker.keyframe(
                k,
                t0,
                f"{speed_label(speed_rpm)} rpm  keyframe {k + 1}/{len(traj)} {traj.labels[k]}",
            )
            # A channel still off (no position yet) jumps to its first target on the
            # Maestro: only known positions make an expected ramp time.
            delta = np.abs(theta - servos.positions_deg())
            travel = float(np.max(delta[np.isfinite(delta)], initial=0.0))
            pulses = servos.pulses_for(theta)
            writer.write_servo_targets(t0, theta, pulses, speed_rpm)
            # Blocks until the servos are still (either speed mode), logging all along.
            servos.move(theta, speed_rpm=speed_rpm, wait=True, on_tick=log.on_tick, tick_s=TICK_S)
            log.servo_state(extra=True)
            expected = travel / rate
            due = t0 + max(float(traj.segment_durations_s[k]), expected)
            _wait(log, due, True, due + expected + 5.0, f"keyframe {k + 1}")
            if traj.hold_s[k] > 0:
                _wait(log, clock.now() + float(traj.hold_s[k]), False, math.inf, "")
            completed += 1
            run.keyframes_done = completed
            tracker.detail(
                f"{speed_label(speed_rpm)} rpm: keyframe {k + 1}/{len(traj)} "
                f"{traj.labels[k]!r} done at t = {clock.now() - t_start:.1f} s "
                f"(expected {float(np.sum(durations[: k + 1])):.1f} s)"
            )
        log.tick(log.period_s)
        log.servo_state(extra=True)  # the log ends after the last frame: all align
        run.complete = True
    except BaseException as exc:  # Ctrl-C/SIGTERM at a safe point, a rig fault, disk full
        pending = exc
        failure = stop_servos(servos, on_interrupt, exc)  # fails when the link is gone
        run.servos_stopped = failure is None
        run.stop_failure = failure or ""
        raise
    finally:
        if stop is not None:  # finishing the file: a signal now waits for it
            stop.defer_to(lambda first: True)
        run.t_s = clock.now() - t_start
        end: dict[str, Any] = {
            "completed": completed == len(traj) and pending is None,
            "keyframes_completed": completed,
            "speed_mode": servos.last_mode,
        }
        if pending is not None:
            end["stopped_by"] = (
                signal_name(signum_of(pending))
                if isinstance(pending, KeyboardInterrupt)
                else str(pending)[:200]
            )
            end["stopped_at_s"] = round(run.t_s, 3)
        with contextlib.suppress(Exception):
            writer.add_metadata("hsa.play", end)
        try:
            writer.close()
        except (HsaError, OSError):
            if pending is None:  # the finish itself failed: that is the error, and the
                run.complete = False  # file is cut off at its last complete write
                raise
        finally:
            run.finished = True
            if stop is not None:
                stop.defer_to(None)
            duration = clock.now() - t_start
            run.stats = {
                "duration_s": duration,
                "mocap_frames": log.frames,
                "servo_states": log.states,
                "servo_rate_hz": log.states / duration if duration > 0 else math.nan,
                "dropped_frames": stats.dropped_frames - dropped0,
                "speed_mode": servos.last_mode,
            }
    tracker.end_run(float(durations.sum()))
    return run.summary()
