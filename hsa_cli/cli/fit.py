"""`hsa fit`: the coupling model from sweep recordings, and `hsa fit hsa-length` (the
single-HSA characterisation from an Instron force-displacement CSV).

Two forms share the name: ``hsa fit REC.mcap...`` (recordings) and ``hsa fit hsa-length
CSV``. ``fit`` is a command group whose first argument selects ``hsa-length`` only when it is
literally that word; anything else (a path, an option) goes to the ``recordings`` command,
which can also be named explicitly (``hsa fit recordings REC.mcap``). A recording file that
is itself called ``hsa-length`` is reached as ``./hsa-length``.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Annotated, Any

import numpy as np
import typer
from rich.markup import escape
from rich.table import Table
from typer.core import TyperGroup

from hsa_cli import fitting
from hsa_cli.cli.common import ConfigOpt, ForceOpt, JsonOpt, console, err_console, print_json
from hsa_cli.errors import FitError, InputError
from hsa_cli.files import check_new_output, write_text
from hsa_cli.fit_output import CreepDecision, creep_option, fit_sweep
from hsa_cli.instron import read_instron_csv
from hsa_cli.model import HSA_NAMES
from hsa_cli.model_selection import TWIST_MODES, Scored, Selection
from hsa_cli.sweep_data import POSE_SOURCES, SweepData, coverage_line, gather_states

DEFAULT_COMMAND = "recordings"


class FitGroup(TyperGroup):
    """Routes ``hsa fit ARGS`` to the ``recordings`` command unless ARGS starts with a
    sub-command name (``hsa-length``, ``recordings``) or asks for help."""

    # ctx: the click Context typer vendors (typer._click, not public API)
    def parse_args(self, ctx: Any, args: list[str]) -> list[str]:
        if args and args[0] not in self.commands and args[0] not in ctx.help_option_names:
            args = [DEFAULT_COMMAND, *args]
        return super().parse_args(ctx, args)

    def list_commands(self, ctx: Any) -> list[str]:
        return list(self.commands)


fit_app = typer.Typer(
    cls=FitGroup,
    name="fit",
    help="Fit the coupling L = beta0 theta + beta1 from sweep recordings "
    "(`hsa fit REC.mcap... \\[OPTIONS]`, the same as `hsa fit recordings ...`), or the "
    "single-HSA alpha0/alpha1 from an Instron CSV (`hsa fit hsa-length CSV`).",
    no_args_is_help=True,
    add_completion=False,
)


def register(app: typer.Typer) -> None:
    app.add_typer(fit_app, name="fit")


# ---------------------------------------------------------------------------------------
# Helpers


def _fmt(x: float, digits: int = 4) -> str:
    return "nan" if x is None or not math.isfinite(x) else f"{x:.{digits}f}"


# ---------------------------------------------------------------------------------------
# hsa fit hsa-length


@fit_app.command("hsa-length")
def hsa_length(
    csv_path: Annotated[
        Path,
        typer.Argument(
            metavar="INSTRON.csv",
            show_default=False,
            help="Force-displacement CSV: columns angle_deg, displacement_mm (or length_mm), "
            "force_N; one block of rows per servo angle, in test order.",
        ),
    ],
    json_out: JsonOpt = False,
) -> None:
    """Single-HSA characterisation: zero-force length per servo angle, then alpha0, alpha1, R^2.

    The zero-force point is interpolated linearly where the force changes sign.

    The paper found alpha0 = 0.124 mm/deg, alpha1 = 0.119 mm, R^2 = 0.99.
    """
    angle, x, force, xcol = read_instron_csv(csv_path)
    try:
        res = fitting.fit_hsa_length(angle, x, force)
    except FitError as exc:
        raise FitError(f"{csv_path}: {exc}") from None
    points = [
        {
            "angle_deg": float(a),
            "zero_force_mm": float(z),
            "n_crossings": int(n),
            "fitted_mm": float(z + r),
            "residual_mm": float(r),
        }
        for a, z, n, r in zip(
            res.angle_deg, res.zero_force_mm, res.n_crossings, res.residual_mm, strict=True
        )
    ]
    if json_out:
        print_json(
            {
                "input": str(csv_path),
                "x_column": xcol,
                "n_samples": int(angle.size),
                "alpha0_mm_per_deg": res.alpha0_mm_per_deg,
                "alpha1_mm": res.alpha1_mm,
                "r2": res.r2,
                "points": points,
            }
        )
        return
    t = Table(title=f"zero-force {xcol.removesuffix('_mm')} per servo angle ({csv_path.name})")
    for col in ("angle deg", "zero-force mm", "crossings", "fitted mm", "residual mm"):
        t.add_column(col, justify="right")
    for p in points:
        t.add_row(
            f"{p['angle_deg']:g}",
            _fmt(p["zero_force_mm"]),
            str(p["n_crossings"]),
            _fmt(p["fitted_mm"]),
            _fmt(p["residual_mm"]),
        )
    console.print(t)
    console.print(
        f"alpha0 = {res.alpha0_mm_per_deg:.5f} mm/deg   alpha1 = {res.alpha1_mm:.4f} "
        f"mm   R^2 = {_fmt(res.r2, 5)}   ({angle.size} samples, "
        f"{res.angle_deg.size} angles)"
    )
    console.print(
        "[dim]Put alpha0/alpha1 in rig.toml \\[hsa] to use them as the uncoupled baseline.[/dim]"
    )


# ---------------------------------------------------------------------------------------
# hsa fit REC.mcap... : the report (data, selection and serialisation live in the core:
# hsa_cli.sweep_data, hsa_cli.model_selection, hsa_cli.fit_output)


def _ranking_table(sel: Selection) -> Table:
    """The best rigid end of every (structure, twist) pair, ranked; paper always shown."""
    best: dict[tuple[str, bool], Scored] = {}
    for r in sel.ranking:
        key = (r.candidate.structure, r.candidate.twist)
        if key not in best:  # the ranking is sorted: the first is that pair's best
            best[key] = r
    # "x paper": against the paper's own model (paper structure, no twist, no rigid ends)
    # when it was a candidate, else the best paper candidate without twist (docs)
    papers = [r for r in sel.ranking if r.candidate.structure == "paper" and not r.candidate.twist]
    exact = [r for r in papers if r.candidate.rigid_end_mm == 0.0]
    paper = (exact or papers)[0].position_mean_mm if papers else None
    t = Table(title=f"models ranked by position error ({sel.judged_on})")
    for col in (
        "rank",
        "structure",
        "twist",
        "rigid end mm",
        "params",
        "position mean mm",
        "yaw mean |err| deg",
        "x paper",
    ):
        t.add_column(col, justify="right")
    for i, (key, r) in enumerate(best.items(), start=1):
        mark = " *" if r.candidate == sel.chosen else ""
        ratio = _fmt(r.position_mean_mm / paper, 3) if paper else "-"
        t.add_row(
            str(i),
            key[0] + mark,
            "on" if key[1] else "off",
            f"{r.candidate.rigid_end_mm:g}",
            str(r.n_params),
            _fmt(r.position_mean_mm),
            "-" if r.yaw_mean_deg is None else _fmt(r.yaw_mean_deg, 3),
            ratio,
        )
    return t


def _curve_table(sel: Selection) -> Table:
    t = Table(title=f"rigid end a vs mean position error ({sel.judged_on})")
    t.add_column("a mm", justify="right")
    t.add_column("position mean mm", justify="right")
    for a, e in sel.curve:
        t.add_row(f"{a:g}" + (" *" if a == sel.chosen.rigid_end_mm else ""), _fmt(e))
    return t


def _matrix_table(title: str, b0: np.ndarray, b1: np.ndarray) -> Table:
    t = Table(title=title)
    t.add_column("HSA")
    for n in HSA_NAMES:
        t.add_column(f"theta_{n}", justify="right")
    t.add_column("beta1 mm", justify="right")
    for i, n in enumerate(HSA_NAMES):
        t.add_row(n, *(_fmt(v, 5) for v in b0[i]), _fmt(b1[i], 3))
    return t


def outcome_line(
    structure: str,
    out: Path | None,
    cv: fitting.CrossValidation | None,
    recordings: list[str],
    detail: str = "",
) -> str:
    """The report's last line: exactly which structure went to --out (or that nothing was
    written), and, when the cross-validation recommends another one, that it was not the
    one written and the command that writes it. ``detail`` (twist, rigid end, why) follows
    the structure in brackets."""
    more = f" ({detail})" if detail else ""
    if out is not None:
        line = f"wrote the {structure} structure to {out}{more}"
    else:
        line = f"nothing written (no --out given; the fit above: {structure}{more})"
    if cv is None:
        return line
    if cv.recommended == structure:
        return line + f"; {structure} is the cross-validation's recommendation"
    if out is not None:
        return (
            line + f", NOT the cross-validation's recommendation {cv.recommended}: to "
            f"write that one instead, hsa fit {' '.join(recordings)} --structure "
            f"{cv.recommended} --out {out} --force"
        )
    return (
        line + f"; the {structure} fit above is NOT the cross-validation's recommendation "
        f"{cv.recommended}: to write that one, hsa fit {' '.join(recordings)} --structure "
        f"{cv.recommended} --out MODEL.toml"
    )


def _detail(sel: Selection) -> str:
    c = sel.chosen
    return f"twist model {'on' if c.twist else 'off'}, rigid end {c.rigid_end_mm:g} mm; {sel.why}"


def render_report(
    data: SweepData,
    chosen_fc: fitting.FittedCandidate,
    fits: dict[str, fitting.FitResult],
    cv: fitting.CrossValidation | None,
    out: Path | None,
    recordings: list[str],
    sel: Selection,
    creep: CreepDecision | None = None,
    state_pose: str = "estimate",
) -> None:
    chosen = chosen_fc.fit
    c = data.counts
    console.print(
        f"[bold]hsa fit[/bold]: {len(data.inputs)} file(s), {c.records} state "
        f"record(s), {c.unique} unique ({c.duplicates_replaced} re-recorded: settled "
        f"kept, else the later); used {c.used}, left out {c.not_settled} not settled and "
        f"{c.low_tracking} with lost tracking"
    )
    coverage = coverage_line(data, recordings)
    if coverage is not None:
        console.print(escape(coverage), style="yellow" if c.missing else None, soft_wrap=True)
    console.print(f"rig: {escape(data.rig_origin)}")
    console.print(
        "state poses: "
        + (
            "the plain mean over each record window (--state-pose mean)"
            if state_pose == "mean"
            else "the sweep's predictive-settle estimate where it made one, else the "
            "record window's mean (--state-pose estimate)"
        )
    )
    for inp in data.inputs:
        if "recovered" in inp:
            console.print(f"[yellow]{inp['path']}: {inp['recovered']}[/yellow]")
    console.print(
        _matrix_table(
            "beta0,regression (mm/deg) and beta1,regression (full least squares)",
            chosen.beta0_regression,
            chosen.beta1_regression,
        )
    )
    if chosen.structure != "full":
        console.print(
            _matrix_table(f"chosen: {chosen.structure}", chosen.beta0_mm_per_deg, chosen.beta1_mm)
        )
    r = chosen.residuals
    t = Table(
        title=f"{chosen.structure}: fit per HSA on {chosen.n_states} states "
        "(residual = estimated - observed, mm)"
    )
    for col in ("HSA", "R^2", "mean", "sd", "min", "max", "rms"):
        t.add_column(col, justify="right")
    for i, n in enumerate(HSA_NAMES):
        t.add_row(
            n,
            _fmt(chosen.r2[i], 5),
            _fmt(r.mean_mm[i]),
            _fmt(r.sd_mm[i]),
            _fmt(r.min_mm[i]),
            _fmt(r.max_mm[i]),
            _fmt(r.rms_mm[i]),
        )
    t.add_row(
        "all",
        "",
        _fmt(r.pooled_mean_mm),
        _fmt(r.pooled_sd_mm),
        _fmt(r.pooled_min_mm),
        _fmt(r.pooled_max_mm),
        _fmt(r.pooled_rms_mm),
    )
    console.print(t)
    if chosen.coefficients and len(chosen.coefficients) <= 40:
        t = Table(
            title=f"{chosen.structure}: coefficients and standard errors (mm, deg; "
            f"{chosen.n_states} states, {chosen.n_params} parameters)"
        )
        for col in ("coefficient", "value", "standard error"):
            t.add_column(col, justify="right")
        for k, (v, se) in chosen.coefficients.items():
            t.add_row(k, _fmt(v, 6), _fmt(se, 6))
        console.print(t)
    console.print(
        f"condition number of the {chosen.structure} design: "
        f"{chosen.condition_number:.4g} (angles in deg and a column of ones)"
    )
    law = sel.yaw_law
    if law is not None:
        console.print(
            f"observed yaw: psi = {law.yaw_deg_per_deg:.5f} (+- "
            f"{law.se_yaw_deg_per_deg:.1g}) deg/deg * tau + {law.yaw0_deg:.3f} (+- "
            f"{law.se_yaw0_deg:.1g}) deg, R^2 {_fmt(law.r2, 4)}, rms "
            f"{_fmt(law.rms_deg, 3)} deg; tau spans {law.tau_span_deg:.0f} deg"
        )
    console.print(
        f"twist model: {'on' if sel.twist_on else 'off'} ({escape(sel.twist_reason)})",
        soft_wrap=True,
    )
    if creep is not None:
        console.print(escape(creep_line(creep)), soft_wrap=True)
    t = Table(
        title=f"structures on all states (in-sample, rigid end "
        f"{sel.chosen.rigid_end_mm:g} mm, no twist terms)"
    )
    for col in ("structure", "params", "R^2 A", "R^2 B", "R^2 C", "R^2 D", "rms mm", "cond"):
        t.add_column(col, justify="right")
    for s, f in fits.items():
        t.add_row(
            s,
            str(f.n_params),
            *(_fmt(v, 4) for v in f.r2),
            _fmt(f.residuals.pooled_rms_mm),
            f"{f.condition_number:.3g}",
        )
    console.print(t)
    if sel.curve:
        console.print(_curve_table(sel))
    if sel.ranking:
        console.print(_ranking_table(sel))
    if cv is not None:
        t = Table(
            title=f"{cv.k}-fold cross-validation (seed {cv.seed}): held-out errors "
            "(in-sweep: a report, not what users can trust)"
        )
        for col in (
            "structure",
            "params",
            "length rms mm",
            "position mean mm",
            "position sd mm",
            "position max mm",
            "SE mm",
        ):
            t.add_column(col, justify="right")
        for s, res in cv.results.items():
            mark = " *" if s == cv.recommended else ""
            t.add_row(
                s + mark,
                str(res.n_params),
                _fmt(res.length_rmse_mm),
                _fmt(res.position_mean_mm),
                _fmt(res.position_sd_mm),
                _fmt(res.position_max_mm),
                _fmt(res.position_se_mm),
            )
        console.print(t)
        console.print(
            f"recommended: [bold]{cv.recommended}[/bold] (lowest held-out position "
            f"error: {cv.best}; rule: {cv.rule})"
        )
    # Nothing may follow this line: it is what a reader of the last line relies on.
    console.print(
        escape(outcome_line(chosen.structure, out, cv, recordings, _detail(sel))), soft_wrap=True
    )


def creep_line(creep: CreepDecision) -> str:
    """One line: the creep time constant written (and its uncertainty, from how many
    states), or why there is none."""
    est = creep.estimate
    if creep.tau_s is not None and est is not None and creep.mode == "auto":
        se = f" +- {est.se_s:.2g}" if math.isfinite(est.se_s) else " (SE n/a: < 3 states)"
        return (
            f"creep: tau = {creep.tau_s:.4g}{se} s, median of {est.n_used} of "
            f"{est.n_states} states' decays after their moves (spread {est.spread_s:.2g} s)"
            " -> [creep] tau_s"
        )
    if creep.tau_s is not None:
        return f"creep: tau = {creep.tau_s:g} s ({creep.reason}) -> [creep] tau_s"
    return f"creep: off ({creep.reason})"


def _rigid_end_option(value: str | None) -> str | None:
    if value is None or value == "auto":
        return value
    try:
        a = float(value)
    except ValueError:
        a = math.nan
    if not (math.isfinite(a) and 0.0 <= a <= 50.0):
        raise InputError(f"--rigid-end {value!r}: expected a length in mm (0..50) or 'auto'")
    return f"{a:g}"


@fit_app.command(DEFAULT_COMMAND)
def fit_recordings(
    recordings: Annotated[
        list[Path],
        typer.Argument(
            metavar="REC.mcap...",
            show_default=False,
            help="Sweep recordings (hsa sweep, or hsa import csv with a state column); several "
            "files of one resumed sweep are merged by state index (a settled record beats a "
            "timed-out or bad one; among equals the later file wins).",
        ),
    ],
    config: ConfigOpt = None,
    structure: Annotated[
        str | None,
        typer.Option(
            "--structure",
            "-s",
            show_default=False,
            help="Model structure to write: symmetric "
            "(the default: g_s I + g_a Adj + g_d Diag and a rest length per HSA, least "
            "squares), paper (regression made circulant, beta1 averaged), full (per-HSA "
            "regression), circulant (5 parameters fitted directly), uncoupled (alpha0*I and one "
            "rest length). With --validate and no --structure: the best on validation.",
        ),
    ] = None,
    twist: Annotated[
        str,
        typer.Option(
            "--twist",
            help="Twist model (yaw law psi = g tau + psi0 and per-HSA twist terms in "
            "the lengths): auto (on when tau spans a useful range and the observed yaw follows "
            "it; with --validate both are ranked), on, off.",
        ),
    ] = "auto",
    rigid_end: Annotated[
        str | None,
        typer.Option(
            "--rigid-end",
            metavar="MM|auto",
            show_default=False,
            help="Rigid end a (mm, "
            "0..50) at both ends of every HSA, or 'auto': choose a over 0..30 mm by position "
            "error on the --validate recordings (else on held-out sweep states) and print the "
            "curve. Default: the rig's \\[geometry] rigid_end_mm.",
        ),
    ] = None,
    validate: Annotated[
        list[Path] | None,
        typer.Option(
            "--validate",
            metavar="REC.mcap",
            show_default=False,
            help="Recordings (hsa play "
            "runs, or folders of them) to judge every candidate on: ranks structures, twist and "
            "rigid-end options by mean position error and writes the best (repeatable).",
        ),
    ] = None,
    cv_folds: Annotated[
        int | None,
        typer.Option(
            "--cv",
            metavar="K",
            show_default=False,
            help="K-fold cross-validation of every structure inside the sweep (held-out length "
            "and position errors) and its recommendation: a report only.",
        ),
    ] = None,
    seed: Annotated[
        int,
        typer.Option("--seed", help="Seed of the cross-validation (and held-out rigid-end) folds."),
    ] = 0,
    raw: Annotated[
        bool,
        typer.Option(
            "--raw",
            help="Recompute each state from the raw pose samples in its \\[t_settled_s, "
            "t_end_s] window instead of the recorded per-state summary.",
        ),
    ] = False,
    min_valid: Annotated[
        float,
        typer.Option(
            "--min-valid",
            metavar="FRACTION",
            help="Leave out states whose base or platform tracking-valid fraction is below this.",
        ),
    ] = 0.9,
    out: Annotated[
        Path | None,
        typer.Option(
            "--out",
            "-o",
            metavar="MODEL.toml",
            show_default=False,
            help="Write the fitted model (with \\[twist], \\[range], \\[provenance] and "
            "\\[fit]) here, whole or not at all; an existing file is kept unless --force.",
        ),
    ] = None,
    state_pose: Annotated[
        str,
        typer.Option(
            "--state-pose",
            metavar="estimate|mean",
            help="Which pose of each state to fit on: estimate (the sweep's predictive-settle "
            "estimate of the settled pose where it made one, else the window mean) or mean "
            "(the plain mean over the record window).",
        ),
    ] = "estimate",
    creep: Annotated[
        str,
        typer.Option(
            "--creep",
            metavar="auto|off|SECONDS",
            help="The HSAs' creep, a first-order lag written to the model's \\[creep] tau_s "
            "(hsa evaluate applies it on runs): auto estimates tau from each state's decay "
            "after its move (needs a sweep recorded with --log-frames all; without frames "
            "it is left off, with a notice); off: none; SECONDS: that time constant.",
        ),
    ] = "auto",
    force: ForceOpt = False,
    json_out: JsonOpt = False,
) -> None:
    """Fit L = beta0 theta + beta1 (and the twist model, rigid ends, creep) to the settled
    states of sweep recordings."""
    if structure is not None and structure not in fitting.STRUCTURES:
        raise InputError(
            f"--structure {structure!r}: expected one of {', '.join(fitting.STRUCTURES)}"
        )
    if twist not in TWIST_MODES:
        raise InputError(f"--twist {twist!r}: expected one of {', '.join(TWIST_MODES)}")
    rigid_end = _rigid_end_option(rigid_end)
    creep = creep_option(creep)
    if state_pose not in POSE_SOURCES:
        raise InputError(f"--state-pose {state_pose!r}: expected one of {', '.join(POSE_SOURCES)}")
    if not 0.0 <= min_valid <= 1.0:
        raise InputError(f"--min-valid {min_valid:g}: expected a fraction between 0 and 1")
    if cv_folds is not None and cv_folds < 2:
        raise InputError(f"--cv {cv_folds}: expected at least 2 folds")
    if out is not None:  # refuse before the work, not after it
        inputs = list(recordings) + list(validate or [])
        if any(out.resolve() == Path(p).resolve() for p in inputs):
            raise InputError(
                f"--out {out}: is also one of the recordings (expected a new "
                "model file, not a recording to replace)"
            )
        check_new_output(out, force=force, label=f"--out {out}")
    data = gather_states(list(recordings), config, raw, min_valid, pose_source=state_pose)
    for note in data.notices:
        err_console.print(escape(note), soft_wrap=True)
    names = [str(p) for p in recordings]
    outcome = fit_sweep(
        data,
        structure=structure,
        twist_mode=twist,
        rigid_end=rigid_end,
        validate=list(validate) if validate else None,
        cv_folds=cv_folds,
        seed=seed,
        raw=raw,
        min_valid_fraction=min_valid,
        creep=creep,
        state_pose=state_pose,
    )
    chosen, cv, sel = outcome.chosen.fit, outcome.cv, outcome.selection
    if out is not None:
        write_text(out, outcome.model_text(), force=force, label=f"--out {out}")
    if json_out:
        if outcome.creep is not None and outcome.creep.tau_s is None and creep == "auto":
            # the report says it; with --json, stderr does
            err_console.print(escape(creep_line(outcome.creep)), soft_wrap=True)
        print_json(
            {
                **outcome.json_dict(),
                "out": str(out) if out else None,
                "out_structure": chosen.structure if out else None,
                "coverage": coverage_line(data, names),
                "outcome": outcome_line(chosen.structure, out, cv, names, _detail(sel)),
            }
        )
        if data.counts.missing:
            err_console.print(escape(coverage_line(data, names) or ""), soft_wrap=True)
        return
    render_report(
        data, outcome.chosen, outcome.fits, cv, out, names, sel, outcome.creep, state_pose
    )
