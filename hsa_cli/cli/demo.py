"""`hsa demo`: the whole experiment on the simulated rig, start to finish.

calibrate -> sweep -> fit the default model (symmetric structure, twist when the sweep
shows it) and the paper's structure -> play the composite trajectory at a few speeds, and
the twisting one (``twist``, when it exists) -> evaluate both fitted models on those
held-out plays, each step being the real command run in-process on ``--rig sim`` (printed
as a command line the user can rerun by hand), leaving the rig, recordings and models in
one folder. It ends with one table comparing the default with the paper structure (and the
uncoupled baseline) on each set of plays. A step whose command is not built is skipped with
a line saying so, never faked.

Output policy (hsa_cli/files.py): ``--out DIR`` is created if needed (its parent must
exist); a folder that already holds files is refused unless ``--force``, which lets every
step replace the demo's own files there (rig.toml, sweep.mcap, model.toml,
model_paper.toml, plays/, twist/).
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
from rich import box
from rich.rule import Rule
from rich.table import Table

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


def _run_step(root: Any, title: str, args: list[str], quiet: bool = False) -> tuple[bool, str]:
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
        err_console.print(
            f"demo stopped during `hsa {name}`; the files so far are kept for inspection",
            soft_wrap=True,
        )
        raise typer.Exit(code)
    if code not in (None, 0):
        _show_held(held, args)
        raise HsaError(
            f"demo step `hsa {name}` failed with exit code {code}; the files so far "
            "are kept for inspection"
        )
    return True, ""


STOPPED_BY_CTRL_C = 130  # 128 + SIGINT, as every command exits on Ctrl-C

TWIST_TRAJECTORY = "twist"  # configs/trajectories/twist.toml: the diagonal pairs opposed
# The roles of the final comparison: evaluate's role -> what the demo calls it.
COMPARED = (("model", "default"), ("compare_1", "paper"), ("baseline", "uncoupled"))


def trajectory_available(name: str) -> bool:
    """Whether ``hsa play NAME`` finds the trajectory (./configs/trajectories or built in)."""
    from hsa_cli.errors import ConfigError
    from hsa_cli.trajectory import load_trajectory

    try:
        load_trajectory(name)
    except ConfigError:
        return False
    return True


def comparison_rows(sets: list[tuple[str, Any]]) -> list[dict[str, Any]]:
    """One row per set of held-out plays (label, evaluate's Evaluation): samples and, per
    compared model, its name, mean position error (mm) and yaw error rmse (deg)."""
    rows = []
    for label, result in sets:
        reports = result.reports()
        row: dict[str, Any] = {"plays": label, "n_samples": len(result.samples)}
        for role, short in COMPARED:
            if role in reports:
                row[short] = {
                    "name": result.name_of(role),
                    "position_error_mm": reports[role].position_error_mm.mean,
                    "yaw_error_rmse_deg": reports[role].yaw_error_deg.rmse,
                }
        if "default" in row and "paper" in row and row["paper"]["position_error_mm"] > 0:
            row["default_over_paper"] = (
                row["default"]["position_error_mm"] / row["paper"]["position_error_mm"]
            )
        rows.append(row)
    return rows


def comparison_table(rows: list[dict[str, Any]]) -> Table:
    """The demo's last word: default vs paper structure (vs uncoupled) per set of plays."""
    first = rows[0]
    names = ", ".join(
        f"{short} = {first[short]['name']}" for _, short in COMPARED if short in first
    )
    t = Table(
        title=f"Held-out plays: default vs paper structure ({names})",
        title_justify="left",
        caption="position: mean error (mm); yaw: RMS error (deg)",
        caption_justify="left",
        box=box.SIMPLE_HEAD,
        pad_edge=False,
        collapse_padding=True,
    )
    # short headers and unwrapped labels: the table fits 80 columns whole
    t.add_column("plays", no_wrap=True, min_width=max(len(str(r["plays"])) for r in rows))
    t.add_column("samples", justify="right")
    for _, short in COMPARED:
        t.add_column(f"position\n{short}", justify="right")
    t.add_column("default\n/ paper", justify="right")
    for _, short in COMPARED[:2]:
        t.add_column(f"yaw\n{short}", justify="right")

    def cell(row: dict[str, Any], short: str, key: str) -> str:
        v = row.get(short, {}).get(key)
        return "-" if v is None or v != v else f"{v:.2f}"

    for row in rows:
        ratio = row.get("default_over_paper")
        t.add_row(
            row["plays"],
            str(row["n_samples"]),
            *[cell(row, short, "position_error_mm") for _, short in COMPARED],
            "-" if ratio is None else f"{ratio:.2f}",
            *[cell(row, short, "yaw_error_rmse_deg") for _, short in COMPARED[:2]],
        )
    return t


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
            typer.Option(
                "--out",
                "-o",
                help="Folder for the rig, recordings and model "
                "(default: a new temporary folder, named at the end).",
                show_default=False,
            ),
        ] = None,
        step_deg: Annotated[
            float,
            typer.Option(
                "--step",
                help="Sweep grid step, deg (30 is the paper's 7^4 = "
                "2401 states; 60 gives 256 states and a quicker demo).",
            ),
        ] = 30.0,
        speeds: Annotated[
            str,
            typer.Option(
                "--speeds", help="Servo speeds of the validation runs, comma-separated rpm."
            ),
        ] = "5,15,30",
        force: ForceOpt = False,
        quiet: QuietOpt = False,
    ) -> None:
        """Run the whole workflow on the simulated rig: calibrate, sweep, fit, play, evaluate."""
        from typer.core import TyperGroup
        from typer.main import get_command

        from hsa_cli.cli.app import app as root_app

        root = get_command(root_app)
        if not isinstance(root, TyperGroup):  # hsa has sub-commands: always a group
            raise TypeError("hsa's root command is not a group")
        if out is None:
            folder = Path(tempfile.mkdtemp(prefix="hsa-demo-"))
        else:
            folder = out
            if folder.is_dir() and any(folder.iterdir()) and not force:
                raise InputError(
                    f"--out {folder}: folder is not empty (expected a new or empty "
                    "folder for the demo's files, or --force to replace them)"
                )
            ensure_output_dir(folder, f"--out {folder}")  # a file, or no parent: one line
        # Start from the lab's rig (./configs/rig.toml when present, else the built-in) with
        # its nominal calibration; the demo's calibration step rewrites this copy only.
        rig_path = folder / "rig.toml"
        local = resolve_path(None, "rig.toml")
        write_text(
            rig_path,
            local.read_text() if local else builtin_text("rig.toml"),
            force=force,
            label=f"--out {folder}",
        )
        sweep_path = folder / "sweep.mcap"
        model_path = folder / "model.toml"
        paper_path = folder / "model_paper.toml"
        plays = folder / "plays"
        twists = folder / "twist"
        twist = trajectory_available(TWIST_TRAJECTORY)
        try:  # the twisting play runs once, at the fastest speed (play checks the list)
            twist_speed = f"{max(float(x) for x in speeds.split(',') if x.strip()):g}"
        except ValueError:
            twist_speed = speeds
        t0 = time.perf_counter()
        skipped: list[str] = []
        cfg = ["--config", str(rig_path)]
        steps = [
            (
                "calibrate the servos against the twin's true shaft angles",
                ["calibrate", "--port", "sim", "--reference", "sim", *cfg, "--out", str(rig_path)],
            ),
            (
                "sweep the servo grid and log the poses",
                [
                    "sweep",
                    "--rig",
                    "sim",
                    *cfg,
                    "--step",
                    f"{step_deg:g}",
                    "--log-frames",
                    "all",
                    "--out",
                    str(sweep_path),
                ],
            ),
            (
                "fit the default model (symmetric structure, twist when the sweep shows it; "
                "5-fold cross-validation as a report)",
                ["fit", "recordings", str(sweep_path), *cfg, "--cv", "5", "--out", str(model_path)],
            ),
            (
                "fit the paper's model for comparison (paper structure, no twist, no rigid ends)",
                [
                    "fit",
                    "recordings",
                    str(sweep_path),
                    *cfg,
                    "--structure",
                    "paper",
                    "--twist",
                    "off",
                    "--rigid-end",
                    "0",
                    "--out",
                    str(paper_path),
                ],
            ),
            (
                "play the composite trajectory at each speed (held out: not used by the fits)",
                [
                    "play",
                    "composite",
                    "--rig",
                    "sim",
                    *cfg,
                    "--speeds",
                    speeds,
                    "--out",
                    str(plays),
                ],
            ),
        ]
        if twist:
            steps.append(
                (
                    f"play the twisting trajectory at {twist_speed} rpm (the diagonal "
                    "pairs in opposite senses)",
                    [
                        "play",
                        TWIST_TRAJECTORY,
                        "--rig",
                        "sim",
                        *cfg,
                        "--speeds",
                        twist_speed,
                        "--out",
                        str(twists),
                    ],
                )
            )
        evaluations = [("composite", plays)] + ([("twist", twists)] if twist else [])
        for label, where in evaluations:
            steps.append(
                (
                    f"evaluate on the {label} plays: default and paper models against "
                    "the uncoupled baseline, by speed",
                    [
                        "evaluate",
                        str(where),
                        "--model",
                        str(model_path),
                        "--compare",
                        str(paper_path),
                        *cfg,
                        "--by",
                        "speed",
                    ],
                )
            )
        steps = [(f"{i + 1}/{len(steps)} {title}", args) for i, (title, args) in enumerate(steps)]
        timings: list[tuple[str, float]] = []
        for title, args in steps:
            if args[0] == "evaluate":
                if not model_path.exists():
                    args = [a for a in args if a not in ("--model", str(model_path))]
                if not paper_path.exists():
                    args = [a for a in args if a not in ("--compare", str(paper_path))]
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
        if not twist:
            (err_console if quiet else console).print(
                f"[yellow]no '{TWIST_TRAJECTORY}' trajectory (configs/trajectories/"
                f"{TWIST_TRAJECTORY}.toml): compared on the composite plays only[/yellow]"
            )
        rows = []
        if model_path.exists() and paper_path.exists() and "evaluate" in root.commands:
            from hsa_cli.evaluation_run import run_evaluation

            sets = [
                (
                    label,
                    run_evaluation(
                        [where],
                        model_path,
                        "uncoupled",
                        rig_path,
                        2.0,
                        0.0,
                        compare=[paper_path],
                        keep="stats",  # the reports only: no per-sample quantities kept
                    )[0],
                )
                for label, where in evaluations
                if where.is_dir()
            ]
            rows = comparison_rows(sets) if sets else []
        if not quiet:
            console.print(Rule("done"))
        if rows:
            console.print(comparison_table(rows))
        console.print("step times: " + ", ".join(f"{n} {dt:.1f} s" for n, dt in timings))
        console.print(f"demo finished in {time.perf_counter() - t0:.1f} s; files in {folder}")
        if skipped:
            console.print(f"[yellow]steps skipped (not built): {', '.join(skipped)}[/yellow]")
