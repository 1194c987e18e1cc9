"""``hsa calibrate``: map pulse width to servo angle per servo and write it into the rig file.

Three ways to get the points (servo, angle, pulse), then one least-squares fit per servo:

* interactive (the paper's method): for each servo, jog its pulse with the keys until the rod
  on the horn points at the 0 deg mark, Enter; again at 90 deg (``--angles`` adds more);
* ``--point A:0=1420.5 --point A:90=1478.0 ...``: points measured elsewhere (no port needed);
* ``--reference sim``: the simulated rig reports the true shaft angle, and the pulse for each
  angle is found by iteration (``hsa demo`` calibrates itself this way).

The reference is a small interface: any callable ``channel -> true shaft angle (deg)``.
Jogging is confined to each servo's configured pulse window, like every other motion.
"""

from __future__ import annotations

import contextlib
import os
import select
import sys
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Annotated, Any

import numpy as np
import typer

from hsa_cli.calibration import (
    CalPoint,
    group_points,
    parse_channels,
    parse_point,
    write_rig_calibration,
)
from hsa_cli.calibration_run import Reference, fits_and_calibrations, reference_points
from hsa_cli.cli.common import ConfigOpt, ForceOpt, JsonOpt, console, print_json
from hsa_cli.clock import Clock
from hsa_cli.errors import HsaError, InputError
from hsa_cli.model import HSA_NAMES, Rig, load_rig

KeyReader = Callable[[], str]

# Tests (and other front-ends) may set this to a function returning key names.
KEY_READER: KeyReader | None = None

FINE_KEYS = {"right": 1, "+": 1, "=": 1, "d": 1, "left": -1, "-": -1, "a": -1}
COARSE_KEYS = {"up": 1, "w": 1, "]": 1, "down": -1, "s": -1, "[": -1}
ABORT_KEYS = {"q", "escape"}
# Rig time the simulated shaft gets after a jog before the rod is read: a 180 deg jump
# slews in 0.69 s (1.38 s per turn).
JOG_SETTLE_S = 1.0


class CalibrationAborted(HsaError):
    """The user left the interactive calibration; nothing was written."""


# ---------------------------------------------------------------------------------------
# Keys


_ESCAPES = {
    b"[A": "up",
    b"[B": "down",
    b"[C": "right",
    b"[D": "left",
    b"OA": "up",
    b"OB": "down",
    b"OC": "right",
    b"OD": "left",
}


class TtyKeyReader:
    """Single key presses from a terminal, as a context manager holding it in cbreak mode
    (no line buffering, no echo; Ctrl-C still raises KeyboardInterrupt and output still
    ends lines properly). Calling it returns one key: a character, or "up"/"down"/"left"/
    "right"/"enter"/"escape"/"backspace"."""

    def __init__(self, fd: int | None = None) -> None:
        self.fd = sys.stdin.fileno() if fd is None else fd
        self._old: Any = None

    def __enter__(self) -> TtyKeyReader:
        import termios
        import tty

        self._old = termios.tcgetattr(self.fd)
        tty.setcbreak(self.fd)
        return self

    def __exit__(self, *exc: object) -> None:
        import termios

        if self._old is not None:
            termios.tcsetattr(self.fd, termios.TCSADRAIN, self._old)
            self._old = None

    def __call__(self) -> str:
        ch = os.read(self.fd, 1)
        if ch == b"\x1b":
            seq = b""
            while len(seq) < 2 and select.select([self.fd], [], [], 0.05)[0]:
                seq += os.read(self.fd, 1)
            return _ESCAPES.get(seq, "escape")
        if ch in (b"\r", b"\n"):
            return "enter"
        if ch == b"\x03":  # only seen if the terminal delivers it (ISIG off)
            raise KeyboardInterrupt
        if ch in (b"\x7f", b"\x08"):
            return "backspace"
        return ch.decode("utf-8", "replace")


# ---------------------------------------------------------------------------------------
# Point acquisition


def _view(
    rig: Rig,
    name: str,
    angle: float,
    pulse: float,
    fine: float,
    coarse: float,
    note: str,
    true_deg: float | None = None,
) -> Any:
    from rich.panel import Panel
    from rich.table import Table

    s = rig.servo(name)
    t = Table.grid(padding=(0, 2))
    t.add_row("servo", f"[bold]{name}[/] (channel {s.channel})")
    t.add_row("wanted angle", f"[bold]{angle:g} deg[/]  - point the rod at this mark")
    t.add_row(
        "pulse", f"[bold cyan]{pulse:.2f} us[/]  (window {s.pulse_min_us:g}..{s.pulse_max_us:g})"
    )
    t.add_row(
        "estimated angle", f"{float(s.theta_from_pulse(pulse)):.2f} deg (current calibration)"
    )
    if true_deg is not None:  # the simulated rig's protractor
        t.add_row("rod (simulated)", f"[bold green]{true_deg:.2f} deg[/]  true shaft angle")
    t.add_row(
        "keys",
        f"left/right or a/d: -/+{fine:g} us   down/up or s/w: -/+{coarse:g} us"
        "   Enter: accept   q: quit",
    )
    if note:
        t.add_row("", f"[yellow]{note}[/]")
    return Panel(t, title="hsa calibrate", expand=False)


def interactive_points(
    servos: Any,
    rig: Rig,
    names: Sequence[str],
    angles: Sequence[float],
    read_key: KeyReader,
    *,
    fine_us: float = 0.25,
    coarse_us: float = 5.0,
    out: Any = None,
    reference: Reference | None = None,
    clock: Clock | None = None,
) -> list[CalPoint]:
    """Jog each servo to each angle with keys; returns the accepted points.

    ``reference`` (the simulated rig): shown as the rod's true angle, read after the shaft
    has had ``JOG_SETTLE_S`` of ``clock`` to get there."""
    from rich.live import Live

    out = out or console
    points: list[CalPoint] = []

    def rod(channel: int) -> float | None:
        if reference is None:
            return None
        if clock is not None:
            clock.sleep(JOG_SETTLE_S)
        return float(reference(channel))

    for name in names:
        s = rig.servo(name)
        for angle in angles:
            pulse = float(np.clip(s.pulse_from_theta(angle), s.pulse_min_us, s.pulse_max_us))
            pulse = servos.jog_pulse(name, pulse)
            note = ""
            with Live(
                _view(rig, name, angle, pulse, fine_us, coarse_us, note, rod(s.channel)),
                console=out,
                auto_refresh=False,
                transient=True,
            ) as live:
                while True:
                    key = read_key()
                    if key == "enter":
                        break
                    if key in ABORT_KEYS:
                        raise CalibrationAborted(
                            "calibration aborted by the user; nothing was written"
                        )
                    step = FINE_KEYS.get(key, 0) * fine_us + COARSE_KEYS.get(key, 0) * coarse_us
                    if not step:
                        continue
                    wanted = pulse + step
                    clipped = float(np.clip(wanted, s.pulse_min_us, s.pulse_max_us))
                    note = (
                        ""
                        if clipped == wanted
                        else (
                            f"at the pulse window's edge ({clipped:g} us); widen "
                            f"servos.{name}.pulse_min_us/pulse_max_us in the rig file if needed"
                        )
                    )
                    pulse = servos.jog_pulse(name, clipped)
                    live.update(
                        _view(rig, name, angle, pulse, fine_us, coarse_us, note, rod(s.channel)),
                        refresh=True,
                    )
            points.append(CalPoint(name, float(angle), pulse))
            out.print(f"servo {name}: {angle:g} deg at {pulse:.2f} us")
            servos.check_errors()  # a Maestro error would have moved the servo: stop now
    return points


def sim_reference(rig: Rig, port: str | None) -> tuple[Any, Reference, Any, Clock]:
    """Open the simulated rig: (servos, reference, handle to close, clock)."""
    if port not in (None, "sim"):
        raise InputError(
            f"--reference sim reads the simulated rig's true shaft angles, so "
            f"--port must be 'sim' or left out, not {port!r}"
        )
    from hsa_cli.backends import open_rig

    handle = open_rig(port="sim", rig_flag="sim", rig=rig, need_mocap=False)
    sim = handle.sim
    assert sim is not None  # rig_flag="sim" opens the simulated rig
    return handle.servos, sim.true_shaft_angle_deg, handle, handle.clock


# ---------------------------------------------------------------------------------------
# The command


def _parse_angles(text: str) -> list[float]:
    try:
        angles = [float(a) for a in text.split(",") if a.strip()]
    except ValueError:
        raise InputError(
            f"--angles {text!r}: expected angles in degrees separated by commas, e.g. 0,90"
        ) from None
    if len(set(angles)) < 2:
        raise InputError(f"--angles {text!r}: expected at least 2 different angles (e.g. 0,90)")
    return angles


DEFAULT_OUT = Path("configs") / "rig.toml"


def _output_path(out: Path | None, config: Path | None, force: bool) -> Path:
    """Where the calibrated rig goes, checked before anything moves: ``--out``, else the
    ``--config`` file, else ./configs/rig.toml (./configs is created for it). An existing
    file is replaced only with ``--force``; never the built-in rig."""
    from importlib import resources

    from hsa_cli import files

    path = out or config or DEFAULT_OUT
    builtin = Path(str(resources.files("hsa_cli").joinpath("data", "rig.toml")))
    if path.resolve() == builtin.resolve():
        raise InputError(
            f"--out {path}: that is the built-in rig; write to your own file, "
            "e.g. ./configs/rig.toml"
        )
    if path.exists() and not force and not path.is_dir():
        how = (
            "--out"
            if out is not None
            else ("--config" if config is not None else "the default output")
        )
        raise InputError(
            f"{how} {path} exists: hsa calibrate rewrites its calibration keys "
            "(comments and other keys stay) only with --force; or give --out "
            "NEW.toml for a new file"
        )
    if out is None and config is None:
        files.ensure_output_dir(DEFAULT_OUT.parent, label="calibrated rig")
    files.check_new_output(path, force=force, label="calibrated rig")
    return path


def calibrate(
    port: Annotated[
        str | None,
        typer.Option(
            "--port",
            "-p",
            help="Maestro Command Port (device path, pyserial URL, or "
            "'sim'); needed for interactive jogging.",
            show_default=False,
        ),
    ] = None,
    rig_flag: Annotated[
        str | None,
        typer.Option(
            "--rig",
            help="'sim': jog the simulated rig's servos; the live view "
            "shows the rod's true angle, as a protractor would.",
            show_default=False,
        ),
    ] = None,
    config: ConfigOpt = None,
    channels: Annotated[
        str | None,
        typer.Option(
            "--channels",
            help="Servos to calibrate, e.g. A,B,C,D (default: all, or those named in --point).",
            show_default=False,
        ),
    ] = None,
    point: Annotated[
        list[str] | None,
        typer.Option(
            "--point",
            help="A measured point SERVO:ANGLE_DEG=PULSE_US, e.g. "
            "A:0=1420.5; repeat it (2+ angles per servo). No port is used.",
            show_default=False,
        ),
    ] = None,
    angles: Annotated[
        str,
        typer.Option(
            "--angles",
            help="Angles (deg) to visit per servo when jogging or "
            "with --reference, comma-separated (more than two shows residuals).",
        ),
    ] = "0,90",
    reference: Annotated[
        str | None,
        typer.Option(
            "--reference",
            help="'sim': the simulated rig reports the true shaft "
            "angle and the pulses are found automatically.",
            show_default=False,
        ),
    ] = None,
    out: Annotated[
        Path | None,
        typer.Option(
            "--out",
            "-o",
            help="Rig file to write (default: the --config file, else "
            "./configs/rig.toml; never the built-in). An existing file is updated "
            "only with --force.",
            show_default=False,
        ),
    ] = None,
    force: ForceOpt = False,
    fine_us: Annotated[float, typer.Option("--fine-us", help="Fine jog step in us.")] = 0.25,
    coarse_us: Annotated[float, typer.Option("--coarse-us", help="Coarse jog step in us.")] = 5.0,
    margin_deg: Annotated[
        float,
        typer.Option(
            "--margin-deg",
            help="New pulse window: the fitted pulses of the "
            "rig's angle range widened by this many degrees each side.",
        ),
    ] = 5.0,
    keep_window: Annotated[
        bool, typer.Option("--keep-window", help="Keep each servo's existing pulse window.")
    ] = False,
    json_out: JsonOpt = False,
) -> None:
    """Fit pulse <-> angle per servo (the paper's rod method) and write it to the rig file.

    The file keeps its comments; only the four calibration keys of each servo change. An
    existing output file (also the --config file itself) is replaced only with --force.
    """
    rig = load_rig(config)
    names = parse_channels(channels) if channels else None
    points = [parse_point(p) for p in point or []]
    if points and reference is not None:
        raise InputError("give either --point or --reference, not both")
    if reference is not None and reference != "sim":
        raise InputError(f"--reference {reference!r}: expected 'sim'")
    if rig_flag is not None and rig_flag != "sim":
        raise InputError(f"--rig {rig_flag!r}: expected 'sim' (or give --port)")
    if rig_flag == "sim" and port not in (None, "sim"):
        raise InputError(
            f"--rig sim jogs the simulated rig's servos; expected no --port {port} with it"
        )
    out_path = _output_path(out, config, force)  # before anything moves

    if points:
        names = names or tuple(group_points(points))
        missing = [n for n in names if n not in group_points(points)]
        if missing:
            raise InputError(
                f"--channels names {', '.join(missing)} but no --point is given "
                "for it (expected e.g. --point " + missing[0] + ":0=1442.4)"
            )
    else:
        names = names or HSA_NAMES
        wanted = _parse_angles(angles)
        if reference == "sim":
            servos, ref, handle, clock = sim_reference(rig, port)
            with handle:
                try:
                    points = reference_points(servos, rig, names, wanted, ref, clock)
                except KeyboardInterrupt:  # Ctrl-C, SIGTERM, SIGHUP between two jogs too
                    servos.stop_on_interrupt()
                    raise
                servos.check_errors()
        else:
            if KEY_READER is None and not sys.stdin.isatty():
                raise InputError(
                    "interactive calibration needs a terminal for the keys; "
                    "give the points with --point A:0=1442.4 ... instead"
                )
            if port is None and rig_flag is None:
                raise InputError(
                    "interactive calibration jogs the servos: expected --port "
                    "PORT (device path, pyserial URL or 'sim') or --rig sim"
                )
            from hsa_cli.backends import open_rig

            keys_cm: Any = (
                contextlib.nullcontext(KEY_READER) if KEY_READER is not None else TtyKeyReader()
            )
            # --rig sim: the twin on the fast clock (each jog then arrives at once)
            with (
                open_rig(
                    port=port,
                    rig_flag=rig_flag,
                    rig=rig,
                    need_mocap=False,
                    real_time=rig_flag is None,
                ) as handle,
                keys_cm as read_key,
            ):
                servos = handle.servos
                sim = handle.sim if rig_flag == "sim" else None
                try:
                    points = interactive_points(
                        servos,
                        rig,
                        names,
                        wanted,
                        read_key,
                        fine_us=fine_us,
                        coarse_us=coarse_us,
                        reference=sim.true_shaft_angle_deg if sim is not None else None,
                        clock=handle.clock,
                    )
                except KeyboardInterrupt:  # Ctrl-C, SIGTERM, SIGHUP (hsa_cli.shutdown)
                    servos.stop_on_interrupt()  # shielded from a second signal
                    raise
                servos.check_errors()

    fits, cals = fits_and_calibrations(points, names, rig, margin_deg, keep_window)
    write_rig_calibration(rig.text, out_path, cals, rig.source, force=force)

    if json_out:
        print_json(
            {
                "out": str(out_path),
                "servos": {
                    n: {
                        "pulse_at_0deg_us": cals[n].pulse_at_0deg_us,
                        "us_per_deg": cals[n].us_per_deg,
                        "pulse_min_us": cals[n].pulse_min_us,
                        "pulse_max_us": cals[n].pulse_max_us,
                        "theta_deg": fits[n].theta_deg,
                        "pulse_us": fits[n].pulse_us,
                        "residuals_us": fits[n].residuals_us,
                    }
                    for n in names
                },
            }
        )
        return
    from rich.table import Table

    table = Table(
        "servo",
        "points",
        "pulse at 0 deg (us)",
        "us per deg",
        "window (us)",
        "residual rms / max (us)",
    )
    for n in names:
        f, c = fits[n], cals[n]
        res = (
            f"{f.rms_residual_us:.3f} / {f.max_abs_residual_us:.3f}"
            if f.n_points > 2
            else "- (2 points: exact)"
        )
        table.add_row(
            n,
            str(f.n_points),
            f"{c.pulse_at_0deg_us:.3f}",
            f"{c.us_per_deg:.5f}",
            f"{c.pulse_min_us:g}..{c.pulse_max_us:g}",
            res,
        )
    console.print(table)
    console.print(f"wrote the calibration of {', '.join(names)} to {out_path}")


def register(app: typer.Typer) -> None:
    app.command("calibrate")(calibrate)


__all__ = [
    "CalibrationAborted",
    "TtyKeyReader",
    "interactive_points",
    "register",
    "sim_reference",
]
