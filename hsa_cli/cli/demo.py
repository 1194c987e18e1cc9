"""`hsa demo`: the whole experiment on the simulated rig, start to finish.

calibrate -> sweep -> fit -> play the composite trajectory at a few speeds -> evaluate, each
step being the real command run in-process on ``--rig sim`` (printed as a command line the
user can rerun by hand), leaving the rig, recordings and model in one folder. A step whose
command is not built is skipped with a line saying so, never faked.

Output policy (hsa_cli/files.py): ``--out DIR`` is created if needed (its parent must
exist); a folder that already holds files is refused unless ``--force``, which lets every
step replace the demo's own files there (rig.toml, sweep.mcap, model.toml, plays/).
"""

from __future__ import annotations

import contextlib
import io
import shlex
import sys
import tempfile
import time
from pathlib import Path
from typing import Annotated, Any

import typer
from rich.rule import Rule

from hsa_cli.cli.common import ForceOpt, QuietOpt, console, err_console
from hsa_cli.errors import HsaError, InputError
from hsa_cli.files import ensure_output_dir, write_text
from hsa_cli.model import builtin_text, resolve_path


def _command_of(root: Any, args: list[str]) -> Any:
    """The click command ``args`` runs (a group's sub-command when one is named)."""
    cmd = root.commands.get(args[0])
    sub = getattr(cmd, "commands", None)
    if sub and len(args) > 1 and args[1] in sub:
        cmd = sub[args[1]]
    return cmd


def accepts(root: Any, args: list[str], option: str) -> bool:
    """Whether the step's command takes ``option`` (e.g. --force, --quiet)."""
    cmd = _command_of(root, args)
    return any(option in getattr(p, "opts", ()) for p in getattr(cmd, "params", ()))


def _run_step(root: Any, title: str, args: list[str], quiet: bool = False
              ) -> tuple[bool, str]:
    """Run one hsa command in-process; returns (ran, why-not). ``quiet``: the step's
    stdout is held back (and shown on stderr only if the step fails)."""
    name = args[0]
    if not quiet:
        console.print(Rule(title))
    if name not in root.commands:
        return False, f"`hsa {name}` is not built in this version"
    if not quiet:
        console.print(f"[dim]$ hsa {shlex.join(args)}[/dim]")
    held = io.StringIO()
    try:
        with contextlib.redirect_stdout(held) if quiet else contextlib.nullcontext():
            try:
                code = root.main(args, prog_name="hsa", standalone_mode=False)
            except typer.Exit as exc:
                code = exc.exit_code
    except HsaError:
        _show_held(held, args)
        raise
    except typer.Abort:  # Ctrl-C inside the step that the step did not handle itself
        code = STOPPED_BY_CTRL_C
    except Exception as exc:  # a usage error of the step (click's, vendored by typer)
        if not hasattr(exc, "format_message"):
            raise
        raise InputError(f"demo step `hsa {name}` was refused: {exc.format_message()}") from None
    if isinstance(code, int) and code >= 128:
        # Stopped by a signal (the step said so, "stopped by SIGTERM"): the demo stops too,
        # with the same shell status, instead of reporting a failure of its own.
        err_console.print(f"demo stopped during `hsa {name}`; the files so far are kept for "
                          "inspection", soft_wrap=True)
        raise typer.Exit(code)
    if code not in (None, 0):
        _show_held(held, args)
        raise HsaError(f"demo step `hsa {name}` failed with exit code {code}; the files so far "
                       "are kept for inspection")
    return True, ""


STOPPED_BY_CTRL_C = 130  # 128 + SIGINT, as every command exits on Ctrl-C


def _show_held(held: io.StringIO, args: list[str]) -> None:
    """A failed quiet step: what it printed goes to stderr, so nothing is lost."""
    text = held.getvalue()
    if text:
        sys.stderr.write(f"$ hsa {shlex.join(args)}\n{text}")


def register(app: typer.Typer) -> None:
    @app.command("demo")
    def demo_cmd(
        out: Annotated[
            Path | None,
            typer.Option("--out", "-o", help="Folder for the rig, recordings and model "
                         "(default: a new temporary folder, named at the end).",
                         show_default=False),
        ] = None,
        step_deg: Annotated[
            float, typer.Option("--step", help="Sweep grid step, deg (30 is the paper's 7^4 = "
                                "2401 states; 60 gives 256 states and a quicker demo).")
        ] = 30.0,
        speeds: Annotated[
            str, typer.Option("--speeds", help="Servo speeds of the validation runs, "
                              "comma-separated rpm.")
        ] = "5,15,30",
        force: ForceOpt = False,
        quiet: QuietOpt = False,
    ) -> None:
        """Run the whole workflow on the simulated rig: calibrate, sweep, fit, play, evaluate."""
        from typer.main import get_command

        from hsa_cli.cli.app import app as root_app

        root = get_command(root_app)
        if out is None:
            folder = Path(tempfile.mkdtemp(prefix="hsa-demo-"))
        else:
            folder = out
            if folder.is_dir() and any(folder.iterdir()) and not force:
                raise InputError(f"--out {folder}: folder is not empty (expected a new or empty "
                                 "folder for the demo's files, or --force to replace them)")
            ensure_output_dir(folder, f"--out {folder}")  # a file, or no parent: one line
        # Start from the lab's rig (./configs/rig.toml when present, else the built-in) with
        # its nominal calibration; the demo's calibration step rewrites this copy only.
        rig_path = folder / "rig.toml"
        local = resolve_path(None, "rig.toml")
        write_text(rig_path, local.read_text() if local else builtin_text("rig.toml"),
                   force=force, label=f"--out {folder}")
        sweep_path = folder / "sweep.mcap"
        model_path = folder / "model.toml"
        plays = folder / "plays"
        t0 = time.perf_counter()
        skipped: list[str] = []
        steps = [
            ("1/5 calibrate the servos against the twin's true shaft angles",
             ["calibrate", "--port", "sim", "--reference", "sim", "--config", str(rig_path),
              "--out", str(rig_path)]),
            ("2/5 sweep the servo grid and log the poses",
             ["sweep", "--rig", "sim", "--config", str(rig_path), "--step", f"{step_deg:g}",
              "--log-frames", "window", "--out", str(sweep_path)]),
            ("3/5 fit the coupling (paper structure, 5-fold cross-validation)",
             ["fit", "recordings", str(sweep_path), "--config", str(rig_path), "--cv", "5",
              "--out", str(model_path)]),
            ("4/5 play the composite trajectory at each speed",
             ["play", "composite", "--rig", "sim", "--config", str(rig_path), "--speeds",
              speeds, "--out", str(plays)]),
            ("5/5 evaluate: fitted model against the uncoupled baseline, by speed",
             ["evaluate", str(plays), "--model", str(model_path), "--config", str(rig_path),
              "--by", "speed"]),
        ]
        timings: list[tuple[str, float]] = []
        for title, args in steps:
            if args[0] == "evaluate" and not model_path.exists():
                args = [a for a in args if a not in ("--model", str(model_path))]
            if args[0] in root.commands:
                # calibrate rewrites the copy the demo has just written; the other steps
                # replace files only when the demo was told to (--force).
                if (args[0] == "calibrate" or force) and accepts(root, args, "--force"):
                    args = [*args, "--force"]
                if quiet and accepts(root, args, "--quiet"):
                    args = [*args, "--quiet"]
            t_step = time.perf_counter()
            ran, why = _run_step(root, title, args, quiet)
            if not ran:
                (err_console if quiet else console).print(f"[yellow]skipped:[/yellow] {why}")
                skipped.append(args[0])
            else:
                timings.append((args[0], time.perf_counter() - t_step))
        if not quiet:
            console.print(Rule("done"))
        console.print("step times: " + ", ".join(f"{n} {dt:.1f} s" for n, dt in timings))
        console.print(f"demo finished in {time.perf_counter() - t0:.1f} s; files in {folder}")
        if skipped:
            console.print(f"[yellow]steps skipped (not built): {', '.join(skipped)}[/yellow]")
