"""``hsa log --mocap URL --out FILE.mcap [--port PORT] [--duration S]``: record every rigid
body (and, with a port, the Maestro's positions at 50 Hz or more) to a crash-safe MCAP.

Progress goes to stderr: a live table on a terminal, else one plain line every
``PLAIN_PROGRESS_S`` seconds (a log file or a pipe gets whole lines); ``-q`` turns it off,
``-v`` adds notices (servo read errors, the client's warnings). Ctrl-C or the duration ends
the run with a finished file and exit 0; SIGTERM/SIGHUP stop the servos the way Ctrl-C does,
finish the file, print the summary and exit 128+signum. A fault (the stream disappears, the
Maestro stops answering, the disk is full) stops the servos, finishes the file and exits 1
with one line saying what happened. A crash leaves a file readable up to its last flush (at
most one second lost; ``hsa recover`` rewrites it).
"""

from __future__ import annotations

import contextlib
import math
import shlex
import signal
import sys
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any

import typer
from rich.table import Table

from hsa_cli.cli.common import (
    ConfigOpt,
    ForceOpt,
    JsonOpt,
    LiveAtOpt,
    LiveOpt,
    PortOpt,
    QuietOpt,
    TfOpt,
    VerboseOpt,
    err_console,
    live_address,
    print_json,
)
from hsa_cli.errors import HsaError, InputError
from hsa_cli.shutdown import Terminated

if TYPE_CHECKING:
    from rich.live import Live

    from hsa_cli.backends import RigHandle
    from hsa_cli.clock import Clock
    from hsa_cli.hardware.servos import ServoArray
    from hsa_cli.live import LiveServer
    from hsa_cli.model import Rig
    from hsa_cli.protocols import MocapSource, ServoPort
    from hsa_cli.recorder import PulseToTheta
    from hsa_cli.recording import RecordingWriter
    from hsa_cli.recording.logger import LogStatus

PLAIN_PROGRESS_S = 5.0  # one progress line this often when stderr is not a terminal
LIVE_PROGRESS_S = 0.25


def _open(
    port: str | None,
    mocap: str | None,
    rig: Rig,
    fast: bool,
    seed: int | None,
    rig_flag: str | None = None,
) -> RigHandle[ServoArray | None, MocapSource]:
    from hsa_cli.backends import open_rig

    return open_rig(
        port=port,
        mocap=mocap,
        rig_flag=rig_flag,
        rig=rig,
        real_time=not fast,
        seed=seed,
        need_servos=False,
        need_mocap=True,
    )


def _drops(st: LogStatus) -> str:
    src = st.source
    text = (
        f"dropped {st.dropped_frames}, kernel drops {src.get('kernel_drops', 0)}, "
        f"malformed {src.get('malformed_packets', 0)}, "
        f"foreign {src.get('foreign_packets', 0)}"
    )
    return text


def _status_table(st: LogStatus, out: Path) -> Table:
    t = Table(title=f"hsa log -> {out}  ({st.elapsed_s:.1f} s)", title_justify="left")
    t.add_column("body")
    t.add_column("samples", justify="right")
    t.add_column("tracked %", justify="right")
    t.add_column("mean err mm", justify="right")
    t.add_column("position m", justify="right")
    for name, b in sorted(st.bodies.items()):
        pct = 100.0 * b.tracked / b.samples if b.samples else math.nan
        pos = " ".join(f"{v:+.4f}" for v in b.position_m)
        t.add_row(name, str(b.samples), f"{pct:.1f}", f"{b.mean_error_m * 1000:.3f}", pos)
    t.caption = f"{st.frames} frames, {st.frame_rate_hz:.0f} fps, {_drops(st)}" + _servo_text(st)
    t.caption_justify = "left"
    return t


def _servo_text(st: LogStatus) -> str:
    if not (st.servo_samples or st.servo_errors):
        return ""
    errors = f", {st.servo_errors} read errors" if st.servo_errors else ""
    return f" | servos {st.servo_samples} ({st.servo_rate_hz:.0f} Hz{errors})"


def progress_line(st: LogStatus) -> str:
    """One line of progress for a log file or a pipe (no terminal control, no wrapping)."""
    tracked = " ".join(
        f"{name} {100.0 * b.tracked / b.samples:.0f}%"
        for name, b in sorted(st.bodies.items())
        if b.samples
    )
    return (
        f"hsa log: {st.elapsed_s:.0f} s, {st.frames} frames ({st.frame_rate_hz:.0f} fps), "
        f"{_drops(st)}" + _servo_text(st) + (f", tracked {tracked}" if tracked else "")
    )


class _Progress:
    """Where progress goes: a rich Live table on a terminal, plain lines otherwise."""

    def __init__(self, out: Path, enabled: bool, verbose: bool) -> None:
        self.out = out
        self.enabled = enabled
        self.verbose = verbose
        self.terminal = enabled and err_console.is_terminal
        self.interval_s = LIVE_PROGRESS_S if self.terminal else PLAIN_PROGRESS_S
        self._live: Live | None = None
        self._next_line_s = -math.inf

    def __enter__(self) -> _Progress:
        if self.terminal:
            from rich.live import Live

            self._live = Live(console=err_console, refresh_per_second=4, transient=False)
            self._live.__enter__()
        return self

    def __exit__(self, *exc: object) -> None:
        if self._live is not None:
            with contextlib.suppress(Exception):
                self._live.__exit__(None, None, None)
            self._live = None

    def status(self, st: LogStatus, final: bool = False) -> None:
        if not self.enabled:
            return
        if self._live is not None:
            self._live.update(_status_table(st, self.out))
        elif final or st.elapsed_s >= self._next_line_s:
            self._next_line_s = st.elapsed_s + self.interval_s
            _line(progress_line(st))

    def notice(self, text: str) -> None:
        if self.enabled and self.verbose:
            if self._live is not None:
                self._live.console.print(f"notice: {text}", markup=False, highlight=False)
            else:
                _line(f"notice: {text}")


def _line(text: str) -> None:
    sys.stderr.write(text + "\n")
    sys.stderr.flush()


def _writer(out: Path, force: bool, **kwargs: Any) -> RecordingWriter:
    from hsa_cli.recording import RecordingWriter

    return RecordingWriter(out, force=force, label="--out", **kwargs)


def run_log(
    out: Path,
    mocap: MocapSource,
    clock: Clock,
    rig: Rig,
    *,
    servos: ServoPort | None = None,
    duration_s: float | None = None,
    servo_hz: float = 50.0,
    simulated: bool = False,
    seed: int | None = None,
    source: str = "",
    live: bool = True,
    tf: bool = True,
    force: bool = False,
    stream_timeout_s: float | None = None,
    verbose: bool = False,
    should_stop: Callable[[], bool] | None = None,
    pulse_to_theta: PulseToTheta | None = None,
    live_server: LiveServer | None = None,
) -> dict[str, Any]:
    """Open the writer, run the logging loop, finish the file; returns the summary.

    On a fault (stream lost, Maestro lost, write error) the servos are stopped per
    ``rig.on_interrupt``, the file is finished, then the fault is raised (exit 1). A
    SIGTERM/SIGHUP that arrived (the main thread) is re-raised after the same steps.
    ``live``: progress on stderr (see the module doc); ``stream_timeout_s`` None: the
    default, 0: never give up on the stream. ``pulse_to_theta``: the servo port's
    ``degrees_from_pulses`` (one read per sample; None: ``servos.positions_deg()``).
    ``live_server``: a ``hsa_cli.live.LiveServer`` the writer tees every message to (the
    live view, ``--live``); None: the file only.
    """
    from hsa_cli.protocols import NetworkMocapSource
    from hsa_cli.recording.logger import (
        DEFAULT_STREAM_TIMEOUT_S,
        log_session,
        stop_requests,
        stopped_by,
    )

    if stream_timeout_s is None:
        stream_timeout_s = DEFAULT_STREAM_TIMEOUT_S
    command = " ".join(["hsa", *(shlex.quote(a) for a in sys.argv[1:])])
    st: LogStatus | None = None
    close_error: HsaError | None = None
    # what a socket source (NatNet) noticed while connecting; the simulated rig has none
    rcvbuf: dict[str, int] = {}
    warnings: list[str] = []
    if isinstance(mocap, NetworkMocapSource):
        rcvbuf, warnings = dict(mocap.rcvbuf_granted), list(mocap.warnings)
    with stop_requests() as stops:
        meta = {"servo_hz": servo_hz} if servos is not None else None
        w = _writer(
            out,
            force,
            rig=rig,
            command=command,
            simulated=simulated,
            seed=seed,
            source=source,
            clock=clock,
            tf=tf,
            metadata=meta,
            live=live_server,
        )
        try:
            progress = _Progress(out, live, verbose)
            with progress:
                for text in warnings:
                    if live:
                        _line(f"warning: {text}")
                for which, size in rcvbuf.items():
                    progress.notice(
                        f"NatNet {which} socket receive buffer: "
                        f"{size / 2**20:.2f} MiB granted by the OS"
                    )

                def stop() -> bool:
                    return stops.requested or (should_stop is not None and should_stop())

                st = log_session(
                    w,
                    mocap,
                    clock,
                    servos=servos,
                    pulse_to_theta=pulse_to_theta,
                    duration_s=duration_s,
                    servo_hz=servo_hz,
                    status_interval_s=progress.interval_s,
                    on_status=progress.status,
                    should_stop=stop,
                    stream_timeout_s=stream_timeout_s,
                    on_notice=progress.notice,
                )
                if stops.requested:
                    st.stopped_by = stopped_by(stops)
                progress.status(st, final=True)
        finally:
            stops.defer_to(lambda first: True)  # finishing the file: a signal waits for it
            ended = st.stopped_by if st is not None else "failure"
            if servos is not None and ended not in ("duration", "stop", "servos lost"):
                # Ctrl-C, a signal or a fault: the servos stop as they do on Ctrl-C elsewhere
                # (best effort: the port may be what failed).
                with contextlib.suppress(Exception):
                    servos.stop(rig.on_interrupt)
                    if st is not None:
                        st.servos_stopped = rig.on_interrupt
            if st is not None:
                with contextlib.suppress(Exception):
                    w.add_metadata(
                        "hsa.log",
                        {
                            "frames": st.frames,
                            "frame_gaps": st.frame_gaps,
                            "dropped_frames": st.dropped_frames,
                            "servo_samples": st.servo_samples,
                            "stopped_by": st.stopped_by,
                            "error": str(st.error or ""),
                            "servos_stopped": st.servos_stopped,
                            **{f"receive_buffer_{k}_bytes": v for k, v in rcvbuf.items()},
                            **{f"source_{k}": v for k, v in st.source.items()},
                        },
                    )
            counts = dict(w.message_counts)
            try:
                w.close()
            except OSError as exc:
                close_error = HsaError(
                    f"{out}: cannot finish the recording "
                    f"({exc.strerror or exc}); `hsa recover` reads what "
                    "was flushed"
                )
    assert st is not None
    if st.error is not None:
        raise st.error
    if close_error is not None:
        raise close_error
    result = {
        "output": str(out),
        "messages": sum(counts.values()),
        **st.as_dict(),
        "receive_buffer_bytes": rcvbuf,
    }
    if live_server is not None:
        result["live"] = live_server.summary()
    return result


def _summary(result: dict[str, Any], out: Path) -> str:
    src = result["source"]
    return (
        f"wrote {out}: {result['frames']} frames, {result['servo_samples']} servo "
        f"samples, {result['messages']} messages ({result['stopped_by']}); dropped "
        f"{result['dropped_frames']} frames (kernel {src.get('kernel_drops', 0)}), "
        f"foreign {src.get('foreign_packets', 0)}, malformed "
        f"{src.get('malformed_packets', 0)}"
    )


def register(app: typer.Typer) -> None:
    @app.command("log")
    def log(
        out: Annotated[
            Path,
            typer.Option(
                "--out",
                "-o",
                help="Recording (.mcap) to write; readable up to its last flush "
                "even after a crash. Its folder must exist.",
                show_default=False,
            ),
        ],
        mocap: Annotated[
            str | None,
            typer.Option(
                "--mocap",
                help="Motion capture: natnet://SERVER?local=IP&mode=unicast|multicast"
                "&... or 'sim'.",
                show_default=False,
            ),
        ] = None,
        rig_flag: Annotated[
            str | None,
            typer.Option(
                "--rig",
                help="'sim': the simulated rig, its motion capture and its servos "
                "(the same as --mocap sim --port sim).",
                show_default=False,
            ),
        ] = None,
        port: PortOpt = None,
        duration: Annotated[
            float | None,
            typer.Option(
                "--duration",
                help="Stop after this many seconds (default: until Ctrl-C).",
                show_default=False,
            ),
        ] = None,
        servo_hz: Annotated[
            float,
            typer.Option(
                "--servo-hz", help="Servo position polling rate with --port, Hz (50..500)."
            ),
        ] = 50.0,
        stream_timeout: Annotated[
            float | None,
            typer.Option(
                "--stream-timeout",
                help="Give up (exit 1, file finished) when no motion-capture "
                "frame came for this many seconds after frames had been flowing; 0 never gives "
                "up (default: 3 s).",
                show_default=False,
            ),
        ] = None,
        config: ConfigOpt = None,
        fast: Annotated[
            bool,
            typer.Option(
                "--fast",
                help="With --mocap sim or --rig sim: run on the simulated fast clock "
                "instead of real time.",
            ),
        ] = False,
        seed: Annotated[
            int | None,
            typer.Option(
                "--seed", help="Seed of the simulated rig (with 'sim').", show_default=False
            ),
        ] = None,
        tf: TfOpt = True,
        live_flag: LiveOpt = False,
        live_at: LiveAtOpt = None,
        force: ForceOpt = False,
        quiet: QuietOpt = False,
        verbose: VerboseOpt = False,
        json_out: JsonOpt = False,
    ) -> None:
        """Log every rigid body (and the servo positions with --port) to MCAP, with
        progress on stderr."""
        from hsa_cli.files import check_new_output
        from hsa_cli.live import live_view
        from hsa_cli.model import load_rig

        if duration is not None and not (math.isfinite(duration) and duration > 0):
            raise InputError(f"--duration {duration:g}: expected a positive number of seconds")
        if not (math.isfinite(servo_hz) and 50.0 <= servo_hz <= 500.0):
            raise InputError(f"--servo-hz {servo_hz:g}: expected 50..500 Hz")
        if stream_timeout is not None and not (
            math.isfinite(stream_timeout) and stream_timeout >= 0
        ):
            raise InputError(
                f"--stream-timeout {stream_timeout:g}: expected a number of "
                "seconds >= 0 (0: never give up)"
            )
        if quiet and verbose:
            raise InputError("-q/--quiet and -v/--verbose: expected at most one of them")
        if mocap is None and rig_flag is None:
            raise InputError(
                "--mocap: missing, expected natnet://SERVER?... or 'sim' (or --rig sim)"
            )
        simulated = rig_flag == "sim" or mocap == "sim"
        if fast and not simulated:
            raise InputError("--fast runs the simulated clock: expected --mocap sim or --rig sim")
        if fast and duration is None:
            raise InputError(
                "--fast needs --duration (the fast clock cannot be stopped by Ctrl-C in time)"
            )
        check_new_output(out, force=force, label="--out")
        address = live_address(live_flag, live_at)
        rig = load_rig(config)
        # the live view first: a port that is taken is an error before anything opens
        with (
            live_view(
                address,
                up_axis=rig.up_axis,
                quiet=quiet,
                bodies=(rig.base_body, rig.platform_body),
            ) as server,
            _open(port, mocap, rig, fast, seed, rig_flag) as handle,
        ):
            source = (
                "rig=sim"
                if rig_flag == "sim"
                else (f"mocap={mocap}" + (f" port={port}" if port else ""))
            )
            servos = handle.servos
            result = run_log(
                out,
                handle.mocap,
                handle.clock,
                rig,
                servos=servos,
                pulse_to_theta=servos.degrees_from_pulses if servos is not None else None,
                duration_s=duration,
                servo_hz=servo_hz,
                simulated=handle.simulated,
                seed=seed if seed is not None else handle.seed,
                source=source,
                live=not quiet,
                tf=tf,
                force=force,
                stream_timeout_s=stream_timeout,
                verbose=verbose,
                live_server=server,
            )
        if json_out:
            print_json(result)
        else:
            typer.echo(_summary(result, out))  # one line, never wrapped
        if result["stopped_by"] in ("SIGTERM", "SIGHUP"):
            # After the summary: the CLI says "stopped by SIGTERM" and exits 128+signum.
            raise Terminated(int(signal.Signals[result["stopped_by"]]))
