"""`hsa play`: run a keyframe trajectory (the paper's composite movement) while logging.

For every speed: a recording with the motion capture (every rigid body), the servo
positions polled from the Maestro (``--servo-hz``, default 60 Hz) and the commanded
targets, metadata ``speed_rpm``. The servo speed limit sets the speed (the Maestro's own
limit, or host-side stepping below about 6 RPM; both in hsa_cli.hardware.servos).

``--speeds 0.15,1,5,15,30`` makes one recording per speed: with ``--out RUN.mcap`` they are
``RUN_0.15rpm.mcap``, ``RUN_1rpm.mcap``, ... beside it; with ``--out FOLDER`` (any path not
ending in ``.mcap``; created when missing) they are ``FOLDER/<trajectory>_<speed>rpm.mcap``,
ready for ``hsa evaluate FOLDER``.
"""

from __future__ import annotations

import contextlib
import math
from pathlib import Path
from typing import Annotated, Any

import numpy as np
import typer
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

from hsa_cli.cli.common import (
    ConfigOpt,
    JsonOpt,
    MocapOpt,
    PortOpt,
    RigFlagOpt,
    TfOpt,
    console,
    err_console,
    print_json,
)
from hsa_cli.errors import HardwareError, InputError, MocapError
from hsa_cli.evaluation import speed_label
from hsa_cli.model import Rig, load_rig
from hsa_cli.trajectory import DEG_PER_S_PER_RPM, Trajectory, load_trajectory

DEFAULT_SPEED_RPM = 15.0
DEFAULT_SERVO_HZ = 60.0
TICK_S = 0.005  # longest wait between two looks at the mocap stream and the servo log
# (also during a move: the servo layer's on_tick hook, see hsa_cli.hardware.servos)


def parse_speeds(speed_rpm: float | None, speeds: str | None) -> list[float]:
    """The run's speeds (rpm): --speed-rpm R, or --speeds a,b,c; default 15 rpm."""
    if speed_rpm is not None and speeds is not None:
        raise InputError("--speed-rpm and --speeds: give one of the two")
    if speeds is not None:
        out = []
        for part in speeds.split(","):
            try:
                v = float(part)
            except ValueError:
                raise InputError(f"--speeds {speeds}: {part.strip()!r} is not a number; "
                                 "expected comma-separated rpm values like 0.15,1,5,15,30") \
                    from None
            out.append(v)
    else:
        out = [DEFAULT_SPEED_RPM if speed_rpm is None else float(speed_rpm)]
    for v in out:
        if not math.isfinite(v) or v <= 0:
            raise InputError(f"speed {v:g} rpm: expected a positive servo speed in rpm")
    if len(set(out)) != len(out):
        raise InputError(f"--speeds {speeds}: a speed is repeated (one recording per speed)")
    return out


def output_paths(out: Path, speeds: list[float], trajectory: str, several: bool
                 ) -> list[Path]:
    """Recording path per speed (see the module doc for the naming)."""
    if out.is_dir() or out.suffix != ".mcap":  # a folder (created when missing)
        if out.exists() and not out.is_dir():
            raise InputError(f"--out {out}: expected a .mcap file or a folder")
        return [out / f"{trajectory}_{speed_label(s)}rpm.mcap" for s in speeds]
    if not several:
        return [out]
    return [out.with_name(f"{out.stem}_{speed_label(s)}rpm.mcap") for s in speeds]


class _Logger:
    """Writes every mocap frame and, on a fixed schedule, the servo state (same clock).

    ``on_tick`` is the servo layer's hook (ServoArray.move(..., on_tick=...)): a move that
    blocks (host-side stepping, or waiting for the Maestro's ramp) calls it at least every
    ``TICK_S``, so frames are drained and servo states logged throughout every move."""

    def __init__(self, writer: Any, servos: Any, mocap: Any, clock: Any, servo_hz: float
                 ) -> None:
        self.writer, self.servos, self.mocap, self.clock = writer, servos, mocap, clock
        self.period_s = 1.0 / servo_hz
        self.next_s = -math.inf
        self.moving = True
        self.frames = 0
        self.states = 0

    def servo_state(self, extra: bool = False) -> None:
        """Log the servo state now; ``extra``: an added sample (right after a move, at the
        end) that leaves the schedule alone, so the next due sample is not pushed back."""
        now = self.clock.now()
        pulses = self.servos.pulses_us()
        theta = self.servos.degrees_from_pulses(pulses)  # one read: angles match pulses
        self.moving = bool(self.servos.is_moving())
        self.writer.write_servo_state(now, theta, pulses, self.moving)
        self.states += 1
        if extra and self.next_s > now:
            return
        # Keep to the schedule (no drift), but never try to catch up a long stall.
        self.next_s = max(self.next_s + self.period_s, now)

    def tick(self, timeout_s: float = 0.0) -> None:
        """One look: frames received so far (waiting up to timeout_s), servo state if due."""
        for frame in self.mocap.poll(timeout_s):
            self.writer.write_mocap_frame(frame)
            self.frames += 1
        if self.clock.now() >= self.next_s:
            self.servo_state()

    def on_tick(self, t_s: float) -> None:
        """The servo layer's hook: the move sleeps, so this only looks (no waiting)."""
        self.tick(0.0)


def _wait(logger: _Logger, until_s: float, need_still: bool, give_up_s: float,
          what: str) -> None:
    clock = logger.clock
    while True:
        now = clock.now()
        if now >= until_s and not (need_still and logger.moving):
            return
        if now >= give_up_s:
            raise HardwareError(f"servos still moving at {what} after "
                                f"{give_up_s - until_s:.1f} s beyond the expected time")
        logger.tick(min(TICK_S, max(until_s - now, 0.0)) if now < until_s else TICK_S)


def play_one(handle: Any, rig: Rig, traj: Trajectory, speed_rpm: float, out: Path,
             servo_hz: float, seed: int | None, progress: Progress | None = None,
             tf: bool = True) -> dict[str, Any]:
    """Play ``traj`` once at ``speed_rpm`` into ``out``; returns a summary of the run."""
    from hsa_cli.recording import RecordingWriter

    servos, mocap, clock = handle.servos, handle.mocap, handle.clock
    for k, theta in enumerate(traj.theta_deg):  # pulse windows, before any byte or file
        try:
            servos.pulses_for(theta)
        except InputError as exc:
            raise type(exc)(f"{traj.source}: keyframe {k + 1} ({traj.labels[k]}): {exc}") \
                from None
    rate = speed_rpm * DEG_PER_S_PER_RPM
    meta = {"trajectory": traj.name, "trajectory_source": traj.source,
            "keyframes": len(traj), "servo_log_hz": servo_hz,
            "nominal_duration_s": traj.nominal_duration_s}
    task = None
    if progress is not None:
        task = progress.add_task(f"{speed_label(speed_rpm)} rpm", total=len(traj), label="")
    completed = 0
    stats = getattr(mocap, "stats", None)
    dropped0 = getattr(stats, "dropped_frames", 0)
    t_start = clock.now()
    with RecordingWriter(out, rig=rig, metadata=meta, simulated=handle.simulated,
                         seed=seed if seed is not None else handle.seed,
                         speed_rpm=speed_rpm, clock=clock, tf=tf) as writer:
        log = _Logger(writer, servos, mocap, clock, servo_hz)
        try:
            servos.set_speed_rpm(speed_rpm)
            log.tick(0.0)  # a servo state before the first move and the first frames
            for k, theta in enumerate(traj.theta_deg):
                if progress is not None:
                    progress.update(task, label=traj.labels[k])
                t0 = clock.now()
                # A channel still off (no position yet) jumps to its first target on the
                # Maestro: only known positions make an expected ramp time.
                delta = np.abs(theta - servos.positions_deg())
                travel = float(np.max(delta[np.isfinite(delta)], initial=0.0))
                pulses = servos.pulses_for(theta)
                writer.write_servo_targets(t0, theta, pulses, speed_rpm)
                # Blocks until the servos are still (either speed mode), logging all along.
                servos.move(theta, speed_rpm=speed_rpm, wait=True, on_tick=log.on_tick,
                            tick_s=TICK_S)
                log.servo_state(extra=True)
                expected = travel / rate
                due = t0 + max(float(traj.segment_durations_s[k]), expected)
                _wait(log, due, True, due + expected + 5.0, f"keyframe {k + 1}")
                if traj.hold_s[k] > 0:
                    _wait(log, clock.now() + float(traj.hold_s[k]), False, math.inf, "")
                completed += 1
                if progress is not None:
                    progress.update(task, advance=1)
            log.tick(log.period_s)
            log.servo_state(extra=True)  # the log ends after the last frame: all align
        except KeyboardInterrupt:
            with contextlib.suppress(Exception):
                servos.stop(rig.on_interrupt)
            raise
        finally:
            with contextlib.suppress(Exception):
                writer.add_metadata("hsa.play", {"completed": completed == len(traj),
                                                 "keyframes_completed": completed,
                                                 "speed_mode": servos.last_mode})
    duration = clock.now() - t_start
    return {"path": str(out), "speed_rpm": speed_rpm, "keyframes": completed,
            "duration_s": duration, "mocap_frames": log.frames, "servo_states": log.states,
            "servo_rate_hz": log.states / duration if duration > 0 else math.nan,
            "dropped_frames": getattr(stats, "dropped_frames", 0) - dropped0,
            "speed_mode": servos.last_mode}


def play_command(
    trajectory: Annotated[str, typer.Argument(
        help="Trajectory TOML file, or the name of a shipped one ('composite': the paper's "
        "extension, compression, bending towards each HSA, full rotation).",
        show_default=False)],
    out: Annotated[Path, typer.Option(
        "--out", "-o", help="Output recording (.mcap). With --speeds: RUN.mcap gives "
        "RUN_<speed>rpm.mcap per speed; a folder (a path without .mcap) gives "
        "FOLDER/<trajectory>_<speed>rpm.mcap.",
        show_default=False)],
    rig_flag: RigFlagOpt = None,
    port: PortOpt = None,
    mocap: MocapOpt = None,
    speed_rpm: Annotated[float | None, typer.Option(
        "--speed-rpm", help=f"Servo speed limit, rpm of the shaft (default "
        f"{DEFAULT_SPEED_RPM:g}).", show_default=False)] = None,
    speeds: Annotated[str | None, typer.Option(
        "--speeds", help="Several speeds, comma-separated rpm (e.g. 0.15,1,5,15,30): one "
        "recording per speed.", show_default=False)] = None,
    config: ConfigOpt = None,
    servo_hz: Annotated[float, typer.Option(
        "--servo-hz", help="How often the servo positions are polled and logged, Hz "
        "(at least 50).")] = DEFAULT_SERVO_HZ,
    seed: Annotated[int | None, typer.Option(
        "--seed", help="Seed of the simulated rig (noise, per-unit variation).",
        show_default=False)] = None,
    sim_config: Annotated[Path | None, typer.Option(
        "--sim-config", help="Simulated rig's physics TOML (default: ./configs/sim.toml or "
        "the built-in twin).", show_default=False)] = None,
    force: Annotated[bool, typer.Option(
        "--force", help="Overwrite recordings that exist.")] = False,
    tf: TfOpt = True,
    json_out: JsonOpt = False,
) -> None:
    """Play a trajectory at one or more servo speeds, logging poses and servo positions."""
    rig = load_rig(config)
    traj = load_trajectory(trajectory)
    traj.check_range(rig.theta_min_deg, rig.theta_max_deg)
    run_speeds = parse_speeds(speed_rpm, speeds)
    if not math.isfinite(servo_hz) or servo_hz < 50 or servo_hz > 1000:
        raise InputError(f"--servo-hz {servo_hz:g}: expected 50..1000 Hz")
    paths = output_paths(out, run_speeds, traj.name, speeds is not None)
    for p in paths:
        if p.exists() and not force:
            raise InputError(f"{p}: exists; expected a new recording (or --force to "
                             "overwrite)")
        if p.is_dir():
            raise InputError(f"{p}: is a directory, expected an .mcap file path")
    if out.suffix == ".mcap" and not out.parent.is_dir():
        raise InputError(f"--out {out}: folder {out.parent} does not exist")
    from hsa_cli.backends import open_rig

    runs = []
    with open_rig(port=port, mocap=mocap, rig_flag=rig_flag, rig=rig, seed=seed,
                  sim_config=sim_config) as handle:
        names = list(handle.mocap.body_names() or [])
        missing = [b for b in (rig.base_body, rig.platform_body) if names and b not in names]
        if missing:
            raise MocapError(f"motion capture has no rigid body {', '.join(map(repr, missing))}"
                             f" (it streams: {', '.join(names)}); expected the bodies named "
                             f"in the rig's [mocap] ({rig.source})")
        progress = Progress(TextColumn("[bold]{task.description}"), BarColumn(),
                            MofNCompleteColumn(), TimeElapsedColumn(),
                            TextColumn("{task.fields[label]}"), console=err_console,
                            disable=json_out)
        with progress:
            for speed, path in zip(run_speeds, paths, strict=True):
                runs.append(play_one(handle, rig, traj, speed, path, servo_hz, seed,
                                     progress, tf=tf))
    if json_out:
        print_json({"trajectory": traj.name, "runs": runs})
        return
    for r in runs:
        console.print(f"{r['path']}: {r['speed_rpm']:g} rpm ({r['speed_mode']}), "
                      f"{r['keyframes']} keyframes, {r['duration_s']:.1f} s, "
                      f"{r['mocap_frames']} mocap frames ({r['dropped_frames']} dropped), "
                      f"{r['servo_states']} servo states ({r['servo_rate_hz']:.0f} Hz)")


def register(app: typer.Typer) -> None:
    app.command("play")(play_command)
