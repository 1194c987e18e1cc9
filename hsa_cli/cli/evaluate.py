"""`hsa evaluate`: the paper's error statistics for a model (and a baseline) on recordings.

Reads play/log recordings (servo angles aligned to every motion-capture sample) and sweep
recordings (one sample per settled state), predicts with ``--model``, ``--baseline`` and
every ``--compare`` model, and reports estimated - observed statistics side by side (yaw
included, and within / outside each model's fitted range), each model named by its file;
see docs/evaluation.md.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Annotated

import typer
from rich import box
from rich.markup import escape
from rich.table import Table

from hsa_cli import evaluation as ev
from hsa_cli.cli.common import (
    ConfigOpt,
    ForceOpt,
    JsonOpt,
    ModelOpt,
    console,
    err_console,
    print_json,
)
from hsa_cli.errors import InputError
from hsa_cli.evaluation_run import run_evaluation, write_error_csv
from hsa_cli.files import check_new_output
from hsa_cli.model import HSA_NAMES
from hsa_cli.samples import recording_paths


def describe_model(result: ev.Evaluation, role: str) -> str:
    """The model's file name with its source, structure and twist, for the table title."""
    info = result.info.get(role, {})
    name = result.name_of(role)
    structure = info.get("structure")
    bits = [
        b
        for b in (
            structure if structure != name else None,
            "twist" if info.get("twist") else None,
            f"rigid ends {info['rigid_end_mm']:g} mm" if info.get("rigid_end_mm") else None,
            f"creep tau {info['creep_tau_s']:.4g} s" if info.get("creep_tau_s") else None,
        )
        if b
    ]
    src = info.get("source", "")
    where = f" [{src}]" if src and src != name and not src.startswith("<") else ""
    return name + (f" ({', '.join(bits)})" if bits else "") + where


def _fmt(x: float, digits: int = 2) -> str:
    return "-" if not math.isfinite(x) else f"{x:.{digits}f}"


QUANTITIES = (
    [("length_error_mm", "length mm")]
    + [(f"length_{h}", f"  HSA {h} mm") for h in HSA_NAMES]
    + [
        ("position_error_mm", "position mm"),
        ("position_error_pct", "position %"),
        ("alpha_error_deg", "alpha deg"),
        ("phi_error_deg", "phi deg"),
        ("yaw_error_deg", "yaw deg"),
    ]
)


def _stats_for(report: ev.ModelReport, key: str) -> ev.Stats:
    if key.startswith("length_") and key[-1] in HSA_NAMES and len(key) == 8:
        return report.length_error_by_hsa_mm[key[-1]]
    return getattr(report, key)


def model_label(result: ev.Evaluation, role: str) -> str:
    """How a model is named in the tables: its role and its file's name."""
    return f"{role}: {result.name_of(role)}"


def _model_table(
    title: str, reports: dict[str, ev.ModelReport], labels: dict[str, str] | None = None
) -> Table:
    """One row per quantity and model, the models of a quantity next to each other."""
    t = Table(title=title, title_justify="left", box=box.SIMPLE_HEAD, pad_edge=False)
    t.add_column("estimated - observed")
    t.add_column("model")
    for stat in ("mean", "sd", "min", "max", "rmse", "p95 |e|"):
        t.add_column(stat, justify="right")
    names = list(reports)
    for key, label in QUANTITIES:
        for i, name in enumerate(names):
            s = _stats_for(reports[name], key)
            t.add_row(
                label if i == 0 else "",
                escape((labels or {}).get(name, name)),
                _fmt(s.mean),
                _fmt(s.sd),
                _fmt(s.min),
                _fmt(s.max),
                _fmt(s.rmse),
                _fmt(s.p95),
                end_section=i == len(names) - 1,
            )
    return t


def _speed_table(result: ev.Evaluation) -> Table:
    t = Table(title="By servo speed", title_justify="left", box=box.SIMPLE_HEAD, pad_edge=False)
    t.add_column("rpm", justify="right")
    t.add_column("samples", justify="right")
    t.add_column("model")
    t.add_column("position mm\nmean ± sd", justify="right")
    t.add_column("position mm\np95", justify="right")
    t.add_column("length mm\nrmse", justify="right")
    t.add_column("alpha deg\nmean", justify="right")
    t.add_column("phi deg\nmean", justify="right")
    t.add_column("yaw deg\nmean", justify="right")
    for label, idx in ev.speed_groups(result.samples.speed_rpm).items():
        reps = result.reports(idx)
        for i, (name, r) in enumerate(reps.items()):
            t.add_row(
                label if i == 0 else "",
                str(idx.size) if i == 0 else "",
                escape(model_label(result, name)),
                f"{_fmt(r.position_error_mm.mean)} ± {_fmt(r.position_error_mm.sd)}",
                _fmt(r.position_error_mm.p95),
                _fmt(r.length_error_mm.rmse),
                _fmt(r.alpha_error_deg.mean),
                _fmt(r.phi_error_deg.mean),
                _fmt(r.yaw_error_deg.mean),
                end_section=i == len(reps) - 1,
            )
    return t


def range_table(result: ev.Evaluation) -> Table | None:
    """Per model with a fitted range: samples within and outside it, and mean errors on
    each side; None when no model says what range it was fitted on."""
    ranges = result.range_reports()
    if not any(r.known for r in ranges.values()):
        return None
    t = Table(
        title="Within / outside each model's fitted range",
        title_justify="left",
        box=box.SIMPLE_HEAD,
        pad_edge=False,
    )
    t.add_column("model")
    t.add_column("samples")
    t.add_column("n", justify="right")
    t.add_column("position mm\nmean", justify="right")
    t.add_column("length mm\nrmse", justify="right")
    t.add_column("alpha deg\nmean", justify="right")
    t.add_column("phi deg\nmean", justify="right")
    t.add_column("yaw deg\nmean", justify="right")
    for role, rr in ranges.items():
        if not rr.known:
            t.add_row(
                escape(model_label(result, role)),
                "no fitted range",
                "-",
                "-",
                "-",
                "-",
                "-",
                "-",
                end_section=True,
            )
            continue
        for i, (side, n, rep) in enumerate(
            (("within", rr.n_within, rr.within), ("outside", rr.n_outside, rr.outside))
        ):
            cells = (
                ["-"] * 5
                if rep is None or n == 0
                else [
                    _fmt(rep.position_error_mm.mean),
                    _fmt(rep.length_error_mm.rmse),
                    _fmt(rep.alpha_error_deg.mean),
                    _fmt(rep.phi_error_deg.mean),
                    _fmt(rep.yaw_error_deg.mean),
                ]
            )
            t.add_row(
                escape(model_label(result, role)) if i == 0 else "",
                side,
                str(n),
                *cells,
                end_section=i == 1,
            )
    return t


def evaluate_command(
    recordings: Annotated[
        list[Path],
        typer.Argument(
            help="Recordings (.mcap) or folders of them; a folder means every .mcap in it, "
            "grouped by the speed_rpm in each recording's metadata.",
            show_default=False,
        ),
    ],
    model: ModelOpt = None,
    baseline: Annotated[
        str,
        typer.Option(
            "--baseline",
            help="Model to compare with: 'uncoupled' (the rig's paper baseline) "
            "or a model TOML file.",
        ),
    ] = "uncoupled",
    compare: Annotated[
        list[Path] | None,
        typer.Option(
            "--compare",
            metavar="MODEL.toml",
            help="A further model file to report beside the "
            "model and the baseline (repeatable), e.g. the paper structure from hsa fit "
            "--structure paper; shown as compare_1, compare_2, ...",
            show_default=False,
        ),
    ] = None,
    by: Annotated[
        str | None,
        typer.Option(
            "--by",
            help="Also report per group: 'speed' (the run's servo speed, rpm). Implied "
            "when a folder is given.",
            show_default=False,
        ),
    ] = None,
    json_out: JsonOpt = False,
    csv_path: Annotated[
        Path | None,
        typer.Option(
            "--csv",
            help="Write per-sample errors (every model) to this CSV file (kept if it "
            "exists, unless --force).",
            show_default=False,
        ),
    ] = None,
    plot_dir: Annotated[
        Path | None,
        typer.Option(
            "--plot",
            help="Write PNG figures like the paper's into this folder, created if "
            "needed (needs matplotlib, the optional 'plot' extra; existing figures are kept "
            "unless --force).",
            show_default=False,
        ),
    ] = None,
    include_incomplete: Annotated[
        bool,
        typer.Option(
            "--include-incomplete",
            help="Also evaluate interrupted runs (hsa play recordings "
            "whose trajectory did not finish), marked as incomplete in every output; by "
            "default they are left out with a notice.",
        ),
    ] = False,
    force: ForceOpt = False,
    config: ConfigOpt = None,
    phi_min_alpha: Annotated[
        float,
        typer.Option(
            "--phi-min-alpha",
            help="Use only samples whose observed bending angle alpha "
            "exceeds this (deg) for phi statistics; phi is undefined for a straight platform.",
        ),
    ] = ev.DEFAULT_PHI_MIN_ALPHA_DEG,
    lag_s: Annotated[
        float,
        typer.Option(
            "--lag",
            help="Known delay (s) of the motion capture behind the servo log: the "
            "sample stamped t is paired with the servo angles at t - lag.",
        ),
    ] = 0.0,
    no_creep: Annotated[
        bool,
        typer.Option(
            "--no-creep",
            help="Predict every sample statically, without the model's \\[creep] lag "
            "(by default runs are predicted through it: the model's tau for the model, and "
            "for the baseline and --compare models unless their file has its own \\[creep]).",
        ),
    ] = False,
) -> None:
    """Error statistics (estimated - observed) of a model and a baseline on recordings."""
    if by not in (None, "speed"):
        raise InputError(f"--by {by}: expected 'speed'")
    # Outputs are checked before the work (refused without --force, folder rule).
    if csv_path is not None:
        if any(csv_path.resolve() == p.resolve() for p in recording_paths(recordings)[0]):
            raise InputError(
                f"--csv {csv_path}: is also one of the recordings (expected a "
                "new CSV file, not a recording to replace)"
            )
        check_new_output(csv_path, force=force, label=f"--csv {csv_path}")
    if plot_dir is not None:
        from hsa_cli import plots

        plots.require_matplotlib()  # fail before the work, with the install hint
        plots.check_figure_folder(plot_dir)
    # keep per sample only what the outputs asked for need (docs/evaluation.md, "Memory")
    keep = "all" if plot_dir is not None else "rows" if csv_path is not None else "stats"
    result, folder, sources, counts = run_evaluation(
        recordings,
        model,
        baseline,
        config,
        phi_min_alpha,
        lag_s,
        include_incomplete,
        compare,
        creep=not no_creep,
        keep=keep,
    )
    left_out = counts["left_out"]
    if left_out:
        n_out = len(left_out)
        err_console.print(
            escape(
                f"left out {n_out} incomplete recording{'s' if n_out > 1 else ''} "
                "(--include-incomplete keeps them): "
                + "; ".join(f"{i['name']} ({i['incomplete_reason']})" for i in left_out)
            ),
            soft_wrap=True,
            style="yellow",
        )
    incomplete = [i for i in counts["recordings_info"] if i["included"] and not i["complete"]]
    by_speed = by == "speed" or folder
    if plot_dir is not None:  # every figure checked before the first file is written
        plots.check_figures(plot_dir, sources, force)
    if csv_path is not None:
        write_error_csv(csv_path, result, sources, counts["complete"], force=force)
    written: list[Path] = []
    if plot_dir is not None:
        included = [i for i in counts["recordings_info"] if i["included"]]
        marks = {k: i["incomplete_reason"] for k, i in enumerate(included) if not i["complete"]}
        written = plots.write_figures(plot_dir, result, sources, force=force, incomplete=marks)
    if json_out:
        print_json(
            {
                **result.as_dict(by_speed=by_speed),
                "recordings": counts["recordings_info"],
                "creep": counts["creep"],
            }
        )
        return
    n = len(result.samples)
    reports = result.reports()
    excluded = next(iter(reports.values())).n_phi_excluded
    title = f"{n} samples from {counts['recordings']} recording(s)"
    for role in result.errors:
        title += f"\n{role} = {describe_model(result, role)}"
    if incomplete:
        title += "\nincomplete: " + ", ".join(
            f"{i['name']} ({i['incomplete_reason']})" for i in incomplete
        )
    labels = {role: model_label(result, role) for role in result.errors}
    console.print(_model_table(escape(title), reports, labels))
    notes = [
        f"phi: {excluded} of {n} samples left out (observed alpha <= "
        f"{result.phi_min_alpha_deg:g} deg)",
        f"creep: {counts['creep']['reason']}",
    ]
    if counts["outside_servo_range"]:
        notes.append(
            f"{counts['outside_servo_range']} mocap samples outside the servo log's "
            "time range dropped"
        )
    if counts["untracked"]:
        notes.append(f"{counts['untracked']} samples with a body untracked dropped")
    if counts["sweep_recordings"]:
        notes.append(
            f"{counts['sweep_recordings']} sweep recording(s): one sample per settled state"
        )
    for role, rr in result.range_reports().items():
        if rr.known and rr.n_outside:
            notes.append(
                f"{model_label(result, role)}: {rr.n_outside} of {n} samples outside "
                "its fitted range (extrapolating)"
            )
    for line in notes:
        console.print(f"[dim]{escape(line)}[/dim]")
    rt = range_table(result)
    if rt is not None:
        console.print(rt)
    if by_speed:
        console.print(_speed_table(result))
    if csv_path is not None:
        err_console.print(f"per-sample errors written to {csv_path}")
    for p in written:
        err_console.print(f"figure written to {p}")


def register(app: typer.Typer) -> None:
    app.command("evaluate")(evaluate_command)
