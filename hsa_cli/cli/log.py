"""``hsa log --mocap URL --out FILE.mcap [--port PORT] [--duration S]``: record every rigid
body (and, with a port, the Maestro's positions at 50 Hz or more) to a crash-safe MCAP.

A live status shows the frame rate, dropped frames, packets the client could not use and
each body's tracking. Ctrl-C or the duration ends it with a finished file; a crash leaves
a file readable up to its last flush (at most one second lost; `hsa recover` rewrites it).
"""

from __future__ import annotations

import math
import shlex
import sys
from pathlib import Path
from typing import Annotated, Any

import typer
from rich.live import Live
from rich.table import Table

from hsa_cli.cli.common import ConfigOpt, JsonOpt, TfOpt, console, print_json
from hsa_cli.errors import InputError


def _open(port: str | None, mocap: str | None, rig: Any, fast: bool, seed: int | None,
          rig_flag: str | None = None) -> Any:
    from hsa_cli.backends import open_rig

    return open_rig(port=port, mocap=mocap, rig_flag=rig_flag, rig=rig, real_time=not fast,
                    seed=seed, need_servos=False, need_mocap=True)


def _status_table(st: Any, out: Path) -> Table:
    src = st.source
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
    t.caption = (f"{st.frames} frames, {st.frame_rate_hz:.0f} fps, dropped "
                 f"{max(src.get('dropped_frames', 0), st.frame_gaps)}, malformed "
                 f"{src.get('malformed_packets', 0)}, foreign {src.get('foreign_packets', 0)}"
                 + (f" | servos {st.servo_samples} ({st.servo_rate_hz:.0f} Hz"
                    + (f", {st.servo_errors} read errors" if st.servo_errors else "") + ")"
                    if st.servo_samples or st.servo_errors else ""))
    t.caption_justify = "left"
    return t


def run_log(out: Path, mocap: Any, clock: Any, rig: Any, *, servos: Any = None,
            duration_s: float | None = None, servo_rate_hz: float = 50.0,
            simulated: bool = False, seed: int | None = None, source: str = "",
            live: bool = True, tf: bool = True) -> dict[str, Any]:
    """Open the writer, run the logging loop, finish the file; returns the summary."""
    from hsa_cli.recording import RecordingWriter
    from hsa_cli.recording.logger import log_session

    command = " ".join(["hsa", *(shlex.quote(a) for a in sys.argv[1:])])
    with RecordingWriter(out, rig=rig, command=command, simulated=simulated, seed=seed,
                         source=source, clock=clock, tf=tf,
                         metadata={"servo_rate_hz": servo_rate_hz} if servos else None) as w:
        if live:
            with Live(console=console, refresh_per_second=4, transient=False) as view:
                st = log_session(w, mocap, clock, servos=servos, duration_s=duration_s,
                                 servo_rate_hz=servo_rate_hz,
                                 on_status=lambda s: view.update(_status_table(s, out)))
                view.update(_status_table(st, out))
        else:
            st = log_session(w, mocap, clock, servos=servos, duration_s=duration_s,
                             servo_rate_hz=servo_rate_hz)
        w.add_metadata("hsa.log", {"frames": st.frames, "frame_gaps": st.frame_gaps,
                                   "servo_samples": st.servo_samples,
                                   "stopped_by": st.stopped_by, **{
                                       f"source_{k}": v for k, v in st.source.items()}})
        counts = w.message_counts
    return {"output": str(out), "messages": sum(counts.values()), **st.as_dict()}


def register(app: typer.Typer) -> None:
    @app.command("log")
    def log(
        out: Annotated[Path, typer.Option(
            "--out", "-o", help="Recording (.mcap) to write; readable up to its last flush "
            "even after a crash.", show_default=False)],
        mocap: Annotated[str | None, typer.Option(
            "--mocap", help="Motion capture: natnet://SERVER?local=IP&mode=unicast|multicast"
            "&... or 'sim'.", show_default=False)] = None,
        rig_flag: Annotated[str | None, typer.Option(
            "--rig", help="'sim': the simulated rig, its motion capture and its servos "
            "(the same as --mocap sim --port sim).", show_default=False)] = None,
        port: Annotated[str | None, typer.Option(
            "--port", help="Maestro port (device path, pyserial URL or 'sim') whose servo "
            "positions are logged too.", show_default=False)] = None,
        duration: Annotated[float | None, typer.Option(
            "--duration", help="Stop after this many seconds (default: until Ctrl-C).",
            show_default=False)] = None,
        servo_rate_hz: Annotated[float, typer.Option(
            "--servo-rate", help="Servo position polling rate with --port, Hz (>= 50).")]
            = 50.0,
        config: ConfigOpt = None,
        fast: Annotated[bool, typer.Option(
            "--fast", help="With --mocap sim or --rig sim: run on the simulated fast clock "
            "instead of real time.")] = False,
        seed: Annotated[int | None, typer.Option(
            "--seed", help="Seed of the simulated rig (with 'sim').", show_default=False)]
            = None,
        tf: TfOpt = True,
        json_out: JsonOpt = False,
    ) -> None:
        """Log every rigid body (and the servos with --port) to MCAP with a live status."""
        from hsa_cli.model import load_rig

        if duration is not None and not (math.isfinite(duration) and duration > 0):
            raise InputError(f"--duration {duration:g}: expected a positive number of seconds")
        if not (math.isfinite(servo_rate_hz) and 50.0 <= servo_rate_hz <= 500.0):
            raise InputError(f"--servo-rate {servo_rate_hz:g}: expected 50..500 Hz")
        if mocap is None and rig_flag is None:
            raise InputError("--mocap: missing, expected natnet://SERVER?... or 'sim' (or "
                             "--rig sim)")
        simulated = rig_flag == "sim" or mocap == "sim"
        if fast and not simulated:
            raise InputError("--fast runs the simulated clock: expected --mocap sim or "
                             "--rig sim")
        if fast and duration is None:
            raise InputError("--fast needs --duration (the fast clock cannot be stopped "
                             "by Ctrl-C in time)")
        if out.exists() and out.is_dir():
            raise InputError(f"--out {out}: is a directory (expected a .mcap file path)")
        rig = load_rig(config)
        with _open(port, mocap, rig, fast, seed, rig_flag) as handle:
            source = "rig=sim" if rig_flag == "sim" else (
                f"mocap={mocap}" + (f" port={port}" if port else ""))
            result = run_log(out, handle.mocap, handle.clock, rig, servos=handle.servos,
                             duration_s=duration, servo_rate_hz=servo_rate_hz,
                             simulated=handle.simulated,
                             seed=seed if seed is not None else handle.seed, source=source,
                             live=not json_out, tf=tf)
        if json_out:
            print_json(result)
        else:
            console.print(f"wrote {out}: {result['frames']} frames, "
                          f"{result['servo_samples']} servo samples, "
                          f"{result['messages']} messages ({result['stopped_by']})")
