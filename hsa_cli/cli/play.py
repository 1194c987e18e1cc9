"""`hsa play`: run a keyframe trajectory (the paper's composite movement) while logging.

For every speed: a recording with the motion capture (every rigid body), the servo
positions polled from the Maestro (``--servo-hz``, default 60 Hz) and the commanded
targets, metadata ``speed_rpm``. The servo speed limit sets the speed (the Maestro's own
limit, or host-side stepping below about 6 RPM; both in hsa_cli.hardware.servos).

``--speeds 0.15,1,5,15,30`` makes one recording per speed: with ``--out RUN.mcap`` they are
``RUN_0.15rpm.mcap``, ``RUN_1rpm.mcap``, ... beside it; with ``--out FOLDER`` (any path not
ending in ``.mcap``; created when missing, its parent must exist) they are
``FOLDER/<trajectory>_<speed>rpm.mcap``, ready for ``hsa evaluate FOLDER``. Existing
recordings are refused without ``--force`` (hsa_cli.files).

Before anything moves the expected duration per speed and in all is printed, runs longer
than ``LONG_RUN_S`` flagged (``0.15 rpm: 24 min 37 s (long)``); ``--dry-run`` prints only
that and touches neither the rig nor any file. While it runs: progress with an ETA
(hsa_cli.cli.progress). Ctrl-C, SIGTERM or SIGHUP stop it at the next look at the stream
(never inside a recording write): the servos stop per ``rig.on_interrupt``, the file being
written is finished with ``hsa.play`` ``completed = false``, and a summary says which
speeds were done, which one is partial (keyframe, trajectory time) and which never started;
exit 130 (Ctrl-C) or 128 + signal. A rig fault or a failed write (disk full) ends it the
same way with the error's own message and that context on one line, exit 1.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Annotated, Any

import numpy as np
import typer

from hsa_cli.cli.common import (
    ConfigOpt,
    ForceOpt,
    JsonOpt,
    LiveAtOpt,
    LiveOpt,
    MocapOpt,
    PortOpt,
    QuietOpt,
    RigFlagOpt,
    SimConfigOpt,
    SimSeedOpt,
    TfOpt,
    VerboseOpt,
    console,
    live_address,
    print_json,
)
from hsa_cli.cli.progress import RunProgress, check_quiet_verbose, human_duration, progress_for
from hsa_cli.cli.stopping import (
    StopRequests,
    exit_for,
    signal_name,
    signum_of,
    with_context,
)
from hsa_cli.errors import HsaError, InputError, MocapError
from hsa_cli.evaluation import speed_label
from hsa_cli.files import check_new_output, check_output_folder, ensure_output_dir
from hsa_cli.model import Rig, load_rig
from hsa_cli.play import (
    PlayHooks,
    PlayRun,
    check_keyframes,
    keyframe_durations_s,
    play_trajectory,
)
from hsa_cli.trajectory import Trajectory, load_trajectory

DEFAULT_SPEED_RPM = 15.0
DEFAULT_SERVO_HZ = 60.0
LONG_RUN_S = 600.0  # a speed whose run is expected to take longer is flagged up front
PROGRESS_STEP_S = 0.05  # rig time between two progress updates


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
                raise InputError(
                    f"--speeds {speeds}: {part.strip()!r} is not a number; "
                    "expected comma-separated rpm values like 0.15,1,5,15,30"
                ) from None
            out.append(v)
    else:
        out = [DEFAULT_SPEED_RPM if speed_rpm is None else float(speed_rpm)]
    for v in out:
        if not math.isfinite(v) or v <= 0:
            raise InputError(f"speed {v:g} rpm: expected a positive servo speed in rpm")
    if len(set(out)) != len(out):
        raise InputError(f"--speeds {speeds}: a speed is repeated (one recording per speed)")
    return out


def is_folder_output(out: Path) -> bool:
    """``--out`` names a folder to fill (anything not ending in .mcap, or a folder)."""
    return out.is_dir() or out.suffix != ".mcap"


def output_paths(out: Path, speeds: list[float], trajectory: str, several: bool) -> list[Path]:
    """Recording path per speed (see the module doc for the naming)."""
    if is_folder_output(out):
        if out.exists() and not out.is_dir():
            raise InputError(f"--out {out}: expected a .mcap file or a folder")
        return [out / f"{trajectory}_{speed_label(s)}rpm.mcap" for s in speeds]
    if not several:
        return [out]
    return [out.with_name(f"{out.stem}_{speed_label(s)}rpm.mcap") for s in speeds]


# ---------------------------------------------------------------------------------------
# Plan: expected durations


def play_plan(traj: Trajectory, speeds: list[float], paths: list[Path] | None) -> dict[str, Any]:
    """What a run will take, per speed and in all (``--dry-run`` prints it, a real run
    prints its first line). Durations from the first keyframe (the move to it from where
    the servos happen to be is not known before the rig is open)."""
    runs = []
    for i, speed in enumerate(speeds):
        d = float(keyframe_durations_s(traj, speed).sum())
        run: dict[str, Any] = {
            "speed_rpm": speed,
            "expected_duration_s": d,
            "long": d >= LONG_RUN_S,
        }
        if paths is not None:
            run |= {"path": str(paths[i]), "exists": paths[i].exists()}
        runs.append(run)
    return {
        "trajectory": traj.name,
        "source": traj.source,
        "keyframes": len(traj),
        "nominal_duration_s": traj.nominal_duration_s,
        "runs": runs,
        "total_s": float(sum(r["expected_duration_s"] for r in runs)),
        "long_run_s": LONG_RUN_S,
    }


def _run_text(r: dict[str, Any]) -> str:
    return f"{r['speed_rpm']:g} rpm: {human_duration(r['expected_duration_s'])}" + (
        " (long)" if r["long"] else ""
    )


def plan_line(plan: dict[str, Any]) -> str:
    """One line: every speed's expected duration (long ones flagged) and the total."""
    runs = plan["runs"]
    text = f"play {plan['trajectory']} ({plan['keyframes']} keyframes): " + ", ".join(
        _run_text(r) for r in runs
    )
    if len(runs) > 1:
        text += f"; {human_duration(plan['total_s'])} in all"
    return text


def _print_dry_run(plan: dict[str, Any]) -> None:
    out = [
        f"hsa play {plan['trajectory']} (dry run: nothing moves, no file is written)",
        f"  {plan['keyframes']} keyframes from {plan['source']}; nominal "
        f"{human_duration(plan['nominal_duration_s'])} when the servos are never the limit",
    ]
    width = max(len(f"{r['speed_rpm']:g}") for r in plan["runs"])
    for r in plan["runs"]:
        where = ""
        if "path" in r:
            where = f"  -> {r['path']}" + ("  (exists: needs --force)" if r["exists"] else "")
        flag = f"  long: over {human_duration(LONG_RUN_S)}" if r["long"] else ""
        out.append(
            f"  {r['speed_rpm']:>{width}g} rpm  "
            f"{human_duration(r['expected_duration_s']):>14}{flag}{where}"
        )
    out.append(
        f"  in all: {human_duration(plan['total_s'])} (from the first keyframe; the "
        "move to it from where the servos are comes on top)"
    )
    for line in out:
        console.print(line, soft_wrap=True, highlight=False, markup=False)


# ---------------------------------------------------------------------------------------
# One speed


class _Progress(PlayHooks):
    """hsa play's view of a RunProgress: done = expected seconds of trajectory covered
    (keyframes done at their expected duration, the one under way up to its own)."""

    def __init__(self, progress: RunProgress | None) -> None:
        self.progress = progress
        self.base_s = 0.0  # expected seconds of the runs before this one
        self.cum_s = np.zeros(1)  # the run's cumulative expected seconds per keyframe
        self.k = 0
        self.t_kf = 0.0
        self.status = ""
        self.last_t = -math.inf

    def begin_run(self, durations_s: np.ndarray) -> None:
        self.cum_s = np.concatenate([[0.0], np.cumsum(durations_s)])
        self.k = 0

    def keyframe(self, k: int, t0: float, status: str) -> None:
        self.k, self.t_kf, self.status = k, t0, status
        self.tick(t0, force=True)

    def tick(self, now: float, force: bool = False) -> None:
        if self.progress is None or (not force and now - self.last_t < PROGRESS_STEP_S):
            return
        self.last_t = now
        e_k = self.cum_s[self.k + 1] - self.cum_s[self.k]
        done = self.base_s + self.cum_s[self.k] + min(max(now - self.t_kf, 0.0), e_k)
        self.progress.update(done=done, status=self.status)

    def detail(self, text: str) -> None:
        if self.progress is not None and self.progress.verbose:
            self.progress.detail(text)

    def end_run(self, expected_s: float) -> None:
        self.base_s += expected_s
        if self.progress is not None:
            self.progress.update(done=self.base_s)


def play_one(
    handle: Any,
    rig: Rig,
    traj: Trajectory,
    speed_rpm: float,
    out: Path,
    servo_hz: float,
    seed: int | None,
    progress: RunProgress | None = None,
    tf: bool = True,
    *,
    run: PlayRun | None = None,
    stop: StopRequests | None = None,
    force: bool = False,
    tracker: _Progress | None = None,
    live: Any = None,
) -> dict[str, Any]:
    """Play ``traj`` once at ``speed_rpm`` into the recording ``out`` (the run itself is
    hsa_cli.play.play_trajectory; this opens its RecordingWriter). ``live``: the live
    view's ``hsa_cli.live.LiveServer`` (every message teed to it), or None."""
    from hsa_cli.recording import RecordingWriter

    def open_sink(meta: dict[str, Any]) -> RecordingWriter:
        return RecordingWriter(
            out,
            rig=rig,
            metadata=meta,
            simulated=handle.simulated,
            seed=seed if seed is not None else handle.seed,
            speed_rpm=speed_rpm,
            clock=handle.clock,
            tf=tf,
            force=force,
            live=live,
        )

    return play_trajectory(
        handle.servos,
        handle.mocap,
        handle.clock,
        traj,
        speed_rpm,
        path=out,
        open_sink=open_sink,
        servo_hz=servo_hz,
        on_interrupt=rig.on_interrupt,
        run=run,
        stop=stop,
        hooks=tracker if tracker is not None else _Progress(progress),
    )


# ---------------------------------------------------------------------------------------
# The command


def _runs_lines(runs: list[PlayRun]) -> None:
    for r in runs:
        if not r.started:
            continue
        s = r.stats
        line = (
            f"{r.path}: {r.speed_rpm:g} rpm ({s.get('speed_mode')}), "
            f"{r.keyframes_done} keyframes, {s.get('duration_s', math.nan):.1f} s, "
            f"{s.get('mocap_frames', 0)} mocap frames ({s.get('dropped_frames', 0)} "
            f"dropped), {s.get('servo_states', 0)} servo states "
            f"({s.get('servo_rate_hz', math.nan):.0f} Hz)"
        )
        if not r.complete:
            line += (
                f" - partial (completed=false): stopped in {r.where()}, "
                f"{r.keyframes_done} of {r.keyframes_total} keyframes done"
            )
        console.print(line, soft_wrap=True, highlight=False, markup=False)


def stop_summary(runs: list[PlayRun]) -> str:
    """What a stopped play kept: the speeds done, the partial one, those not started."""
    done = [r for r in runs if r.started and r.complete]
    partial = [r for r in runs if r.started and not r.complete]
    never = [r for r in runs if not r.started]
    parts = []
    if done:
        parts.append("done: " + ", ".join(f"{r.speed_rpm:g} rpm ({r.path})" for r in done))
    for r in partial:
        parts.append(
            f"partial: {r.speed_rpm:g} rpm ({r.path}, completed=false, "
            f"{r.keyframes_done} of {r.keyframes_total} keyframes, stopped in "
            f"{r.where()})"
        )
    if never:
        parts.append("not started: " + ", ".join(f"{r.speed_rpm:g}" for r in never) + " rpm")
    return "; ".join(parts) if parts else "nothing was recorded"


def play_command(
    trajectory: Annotated[
        str,
        typer.Argument(
            help="Trajectory TOML file, or the name of a shipped one ('composite': the paper's "
            "extension, compression, bending towards each HSA, full rotation).",
            show_default=False,
        ),
    ],
    out: Annotated[
        Path | None,
        typer.Option(
            "--out",
            "-o",
            help="Output recording (.mcap). With --speeds: RUN.mcap gives "
            "RUN_<speed>rpm.mcap per speed; a folder (a path without .mcap; created if "
            "missing, its parent must exist) gives FOLDER/<trajectory>_<speed>rpm.mcap. "
            "Required unless --dry-run.",
            show_default=False,
        ),
    ] = None,
    rig_flag: RigFlagOpt = None,
    port: PortOpt = None,
    mocap: MocapOpt = None,
    speed_rpm: Annotated[
        float | None,
        typer.Option(
            "--speed-rpm",
            help=f"Servo speed limit, rpm of the shaft (default {DEFAULT_SPEED_RPM:g}).",
            show_default=False,
        ),
    ] = None,
    speeds: Annotated[
        str | None,
        typer.Option(
            "--speeds",
            help="Several speeds, comma-separated rpm (e.g. 0.15,1,5,15,30): one "
            "recording per speed.",
            show_default=False,
        ),
    ] = None,
    config: ConfigOpt = None,
    servo_hz: Annotated[
        float,
        typer.Option(
            "--servo-hz",
            help="How often the servo positions are polled and logged, Hz (at least 50).",
        ),
    ] = DEFAULT_SERVO_HZ,
    seed: SimSeedOpt = None,
    sim_config: SimConfigOpt = None,
    dry_run: Annotated[
        bool,
        typer.Option(
            "--dry-run",
            help="Print the expected duration per speed and in all (runs over "
            f"{LONG_RUN_S / 60:g} min flagged) and the files it would write; open no rig, "
            "write no file.",
        ),
    ] = False,
    force: ForceOpt = False,
    tf: TfOpt = True,
    live_flag: LiveOpt = False,
    live_at: LiveAtOpt = None,
    quiet: QuietOpt = False,
    verbose: VerboseOpt = False,
    json_out: JsonOpt = False,
) -> None:
    """Play a trajectory at one or more servo speeds, logging poses and servo positions."""
    check_quiet_verbose(quiet, verbose)
    rig = load_rig(config)
    traj = load_trajectory(trajectory)
    traj.check_range(rig.theta_min_deg, rig.theta_max_deg)
    run_speeds = parse_speeds(speed_rpm, speeds)
    if not math.isfinite(servo_hz) or servo_hz < 50 or servo_hz > 1000:
        raise InputError(f"--servo-hz {servo_hz:g}: expected 50..1000 Hz")
    if out is None and not dry_run:
        raise InputError("--out: missing, expected the output recording (.mcap) or folder")
    paths = (
        output_paths(out, run_speeds, traj.name, speeds is not None) if out is not None else None
    )
    plan = play_plan(traj, run_speeds, paths)
    if dry_run:
        if json_out:
            print_json({"dry_run": True, "plan": plan})
        else:
            _print_dry_run(plan)
        return
    assert out is not None and paths is not None
    folder = is_folder_output(out)
    if folder:
        check_output_folder(out, label="--out")  # the folder's parent: before the rig
    for p in paths:
        if not folder or out.is_dir():  # (a folder still to be made holds no file yet)
            check_new_output(p, force=force, label="--out")
    from hsa_cli.backends import open_rig
    from hsa_cli.live import live_view

    address = live_address(live_flag, live_at)

    runs = [PlayRun(s, p, len(traj)) for s, p in zip(run_speeds, paths, strict=True)]
    progress = progress_for(
        f"play {traj.name}",
        plan["total_s"],
        unit="s",
        quiet=quiet,
        verbose=verbose,
        json_out=json_out,
    )
    tracker = _Progress(progress)
    stopped: BaseException | None = None
    server: Any = None
    with StopRequests() as stop:
        try:
            # the live view first: a port that is taken is an error before anything moves
            with (
                live_view(
                    address,
                    up_axis=rig.up_axis,
                    quiet=quiet or json_out,
                    bodies=(rig.base_body, rig.platform_body),
                ) as server,
                open_rig(
                    port=port,
                    mocap=mocap,
                    rig_flag=rig_flag,
                    rig=rig,
                    seed=seed,
                    sim_config=sim_config,
                ) as handle,
            ):
                names = list(handle.mocap.body_names() or [])
                missing = [
                    b for b in (rig.base_body, rig.platform_body) if names and b not in names
                ]
                if missing:
                    raise MocapError(
                        f"motion capture has no rigid body "
                        f"{', '.join(map(repr, missing))} (it streams: "
                        f"{', '.join(names)}); expected the bodies named in the "
                        f"rig's [mocap] ({rig.source})"
                    )
                check_keyframes(handle.servos, traj)
                if folder:
                    ensure_output_dir(out, label="--out")
                if not quiet and not json_out:  # up front, before anything moves (once
                    # the rig is there); --json has it as "plan"
                    typer.echo(plan_line(plan), err=True)
                with progress:
                    for r in runs:
                        stop.check()  # a signal while the last file was being finished
                        play_one(
                            handle,
                            rig,
                            traj,
                            r.speed_rpm,
                            r.path,
                            servo_hz,
                            seed,
                            progress,
                            tf,
                            run=r,
                            stop=stop,
                            force=force,
                            tracker=tracker,
                            live=server,
                        )
                    # every run is done: a signal now waits for the rig to close
                    stop.defer_to(lambda first: True)
        except KeyboardInterrupt as exc:
            stopped = exc
        except (HsaError, OSError) as exc:
            if not any(r.started for r in runs):
                raise  # nothing ran (a set-up fault): the error as it is
            stopped = exc
    if json_out:
        doc: dict[str, Any] = {
            "trajectory": traj.name,
            "plan": plan,
            "runs": [r.summary() for r in runs if r.started],
        }
        if server is not None:
            doc["live"] = server.summary()
        if stopped is not None:
            doc["not_started"] = [r.speed_rpm for r in runs if not r.started]
            doc["stopped_by"] = (
                signal_name(signum_of(stopped))
                if isinstance(stopped, KeyboardInterrupt)
                else str(stopped)
            )
        print_json(doc)
    else:
        _runs_lines(runs)
    if stopped is None:
        if stop.requested:  # a signal while the last file was being finished
            exit_for(stop.exception())
        return
    summary = stop_summary(runs)
    servos = servo_stop_text(runs, rig)
    if isinstance(stopped, KeyboardInterrupt):
        typer.echo(
            f"interrupted ({signal_name(signum_of(stopped))}): {servos}; {summary}", err=True
        )
        exit_for(stopped)
    raise with_context(stopped, f"hsa play stopped; {servos}; {summary}")


def servo_stop_text(runs: list[PlayRun], rig: Rig) -> str:
    """Whether the servos were stopped after a run ended early (the stop can fail when
    the link itself is what failed), or were still (between two speeds, before any)."""
    mode = f"servos.on_interrupt = {rig.on_interrupt}"
    ended = [r for r in runs if r.servos_stopped is not None]
    if not ended:
        if any(r.started for r in runs):
            return "the servos were still (between two speeds)"
        return "nothing had moved yet"
    if ended[-1].servos_stopped:
        return f"the servos were stopped ({mode})"
    return f"stopping the servos failed too ({ended[-1].stop_failure}): check them ({mode})"


def register(app: typer.Typer) -> None:
    app.command("play")(play_command)
