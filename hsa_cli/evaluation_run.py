"""`hsa evaluate`'s work without the printing: read the recordings (folders expanded,
incomplete runs left out unless asked), choose the rig (:mod:`hsa_cli.rig_choice`), turn
each recording into samples (:mod:`hsa_cli.samples`), evaluate the model, the baseline and
every ``--compare`` model (:func:`hsa_cli.evaluation.evaluate`) with the model's creep
(:func:`creep_plan`), and write the per-sample error CSV."""

from __future__ import annotations

import csv
import io
from pathlib import Path
from typing import Any

import numpy as np

from hsa_cli import evaluation as ev
from hsa_cli.errors import InputError, RecordingError
from hsa_cli.files import atomic_write
from hsa_cli.model import Model, Rig, load_model
from hsa_cli.rig_choice import rig_for_recording
from hsa_cli.samples import (
    incomplete_reason,
    recording_paths,
    run_arrays,
    samples_from_recording,
)


def _read_recording(path: Path) -> Any:
    from hsa_cli.recording import read_recording

    return read_recording(path)


def baseline_model(spec: str, rig: Rig) -> Model:
    if spec == "uncoupled":
        return rig.uncoupled_model()
    p = Path(spec)
    if not p.is_file():
        raise InputError(f"--baseline {spec}: expected 'uncoupled' or a model TOML file")
    return load_model(p)


def write_error_csv(
    path: Path,
    result: ev.Evaluation,
    sources: list[str],
    complete: list[bool] | None = None,
    force: bool = True,
) -> None:
    """Per-sample errors (evaluation.error_columns) plus the recording's file name and
    whether it is a complete run (1/0); written whole or not at all. Empty cells where phi
    was not evaluated.

    The csv module writes the header and quotes each recording name (a comma, a quote or a
    line break in a file name is quoted, RFC 4180); the numeric cells (``%.6f`` for the
    epoch time, ``%.9g`` for the rest, empty for NaN) never need quoting and are formatted
    one row at a time with one format string: csv.writer on every cell was 7 times slower
    (3.4 s against 0.5 s to write 432 000 rows), numpy's per-cell char.mod 3 times.
    """
    names, _ = ev.error_columns(result, slice(0, 0))
    complete = [True] * len(sources) if complete is None else complete
    prefix = [
        f"{csv_field(name)},{'1' if ok else '0'},"
        for name, ok in zip(sources, complete, strict=True)
    ]
    source = result.samples.source
    # epoch seconds need microseconds, far beyond 9 significant digits
    row_fmt = ",".join(["%.6f"] + ["%.9g"] * (len(names) - 2))
    with atomic_write(path, force=force, label=f"--csv {path}", newline="") as fh:
        csv.writer(fh, lineterminator="\n").writerow(["recording", "complete", *names[1:]])
        # CSV_BLOCK rows at a time: a block's table and Python floats, not the whole run's
        for i0 in range(0, len(result.samples), CSV_BLOCK):
            rows = slice(i0, i0 + CSV_BLOCK)
            _, table = ev.error_columns(result, rows)
            # %g writes NaN as "nan" (no other cell has those letters): an empty cell
            fh.writelines(
                prefix[k] + (row_fmt % tuple(row)).replace("nan", "") + "\n"
                for k, row in zip(source[rows].tolist(), table[:, 1:].tolist(), strict=True)
            )


CSV_BLOCK = 16_384  # rows of the --csv table formatted at a time


def csv_field(text: str) -> str:
    """One CSV cell as the csv module writes it (quoted when it must be, line breaks
    included: the writer quotes the characters of its line terminator)."""
    buf = io.StringIO()
    csv.writer(buf, lineterminator="\r\n").writerow([text])
    return buf.getvalue().removesuffix("\r\n")


def compare_roles(n: int) -> list[str]:
    """The roles of ``--compare`` models, in the order given."""
    return [f"compare_{i + 1}" for i in range(n)]


def _compare_models(paths: list[Path] | None) -> list[Model]:
    out = []
    for p in paths or []:
        if not Path(p).is_file():
            raise InputError(
                f"--compare {p}: no such model file (expected a model TOML "
                "file, e.g. one written by hsa fit --structure paper)"
            )
        out.append(load_model(p))
    return out


def creep_plan(models: dict[str, Model], enabled: bool = True) -> dict[str, Any]:
    """Which creep time constant each role's predictions get on time series.

    The model (role ``model``) uses its own ``[creep] tau_s``. Creep is the HSAs', not the
    coupling's, so the baseline and ``--compare`` models use their own ``[creep]`` when their
    file has one (``tau_s = 0``: none) and otherwise the model's. ``enabled=False``
    (``--no-creep``): none for any. Returns {"applied": bool, "reason": str, "roles":
    {role: {"tau_s": float | None, "from": "own" | "model" | None}}}.
    """
    main = models.get("model")
    main_tau = main.creep_tau_s if main is not None and main.has_creep else None
    roles: dict[str, dict[str, Any]] = {}
    for role, m in models.items():
        if not enabled:
            roles[role] = {"tau_s": None, "from": None}
        elif m.creep_tau_s is not None:
            roles[role] = {"tau_s": m.creep_tau_s if m.has_creep else None, "from": "own"}
        elif main_tau is not None:
            roles[role] = {"tau_s": main_tau, "from": "model"}
        else:
            roles[role] = {"tau_s": None, "from": None}
    applied = any(r["tau_s"] for r in roles.values())
    if not enabled:
        reason = "not applied (--no-creep)"
    elif main_tau is not None:
        reason = (
            f"applied: tau {main_tau:.4g} s from {model_name_of(main)} [creep] on time series "
            "(the baseline and --compare models use their own [creep] when they have one)"
        )
    elif applied:
        reason = "applied only to models whose own file has [creep] (the model has none)"
    else:
        reason = "not applied (the model file has no [creep] section)"
    return {"applied": applied, "reason": reason, "roles": roles}


def model_name_of(model: Model | None) -> str:
    return "-" if model is None else ev.model_name(model)


def run_evaluation(
    recordings: list[Path],
    model_path: Path | None,
    baseline: str,
    config: Path | None,
    phi_min_alpha_deg: float,
    lag_s: float,
    include_incomplete: bool = False,
    compare: list[Path] | None = None,
    creep: bool = True,
    keep: str = "all",
) -> tuple[ev.Evaluation, bool, list[str], dict[str, Any]]:
    """Read, align and evaluate; returns (result, folder given, source names, counts).

    The models are evaluated under the roles ``model``, ``baseline`` and ``compare_1``,
    ``compare_2``, ... (``compare``: further model files, in order).

    Incomplete runs (:func:`incomplete_reason`) are left out unless ``include_incomplete``;
    ``counts["recordings_info"]`` lists every recording given (name, path, kind, complete,
    incomplete_reason, included) and ``counts["left_out"]`` the ones left out.
    ``creep``: apply the models' creep (:func:`creep_plan`) to the samples of runs (not to
    sweep states, which are settled); ``counts["creep"]`` says what was applied.

    One recording at a time: each is read, turned into samples and closed, and its samples
    are evaluated before the next is opened; of each only what ``keep`` asks for is kept
    (``evaluation.KEEP_LEVELS``: "stats" for the tables and --json, "rows" also for the
    --csv table, "all", the default, also for the --plot figures). Memory is then what is
    kept (docs/evaluation.md, "Memory") plus the one recording being read.
    """
    if keep not in ev.KEEP_LEVELS:
        raise ValueError(f"keep={keep!r}, expected one of {', '.join(ev.KEEP_LEVELS)}")
    paths, folder = recording_paths(recordings)
    infos: list[dict[str, Any]] = []
    kept_paths: list[Path] = []
    parts: list[ev.Evaluation] = []
    totals = {"recordings": 0, "sweep_recordings": 0, "untracked": 0, "outside_servo_range": 0}
    rig: Rig | None = None
    setup: _Setup | None = None
    n_series = 0
    for p in paths:
        rec = _read_recording(p)
        try:
            reason = incomplete_reason(rec)
            included = reason is None or include_incomplete
            infos.append(
                {
                    "name": p.name,
                    "path": str(p),
                    "kind": "sweep" if rec.sweep_states else "run",
                    "complete": reason is None,
                    "incomplete_reason": reason,
                    "included": included,
                }
            )
            if rig is None:  # the first recording's (rig_choice)
                rig = rig_for_recording(rec, config)
            if not included:
                continue
            if setup is None:  # the models, once a recording is to be evaluated
                setup = _Setup.load(rig, model_path, baseline, compare, creep)
            if rec.sweep_states:  # one sample per settled state: a few thousand at most
                s, c, kind = samples_from_recording(rec, rig, len(kept_paths), lag_s)
                run = None
            else:  # a run: the arrays its samples need, then the recording goes
                run, kind = run_arrays(rec, rig), "run"
        finally:
            rec.close()
            del rec  # its index and decoded topics go now
        if run is not None:  # built once the recording is gone (docs/evaluation.md, Memory)
            s, c = run.samples(len(kept_paths), lag_s)
            del run
        kept_paths.append(p)
        totals["recordings"] += 1
        totals["sweep_recordings"] += kind == "sweep"
        totals["untracked"] += c.untracked
        totals["outside_servo_range"] += c.outside_servo_range
        n_series += len(s) if kind == "run" else 0
        parts.append(
            ev.evaluate(
                s,
                setup.models,
                rig.d_mm,
                rig.base_offset,
                rig.platform_offset,
                phi_min_alpha_deg,
                creep_tau_s=setup.taus,
                series=np.full(len(s), kind == "run"),
                keep=keep,
            )
        )
        del s
    left_out = [i for i in infos if not i["included"]]
    if setup is None:
        raise RecordingError(
            "every recording given is an incomplete run ("
            + "; ".join(f"{i['name']}: {i['incomplete_reason']}" for i in left_out)
            + "); expected a completed hsa play run, or --include-incomplete to evaluate "
            "them anyway"
        )
    result = ev.concat_evaluations(parts)  # empties the parts as it joins them
    parts.clear()
    plan = setup.plan
    plan["series_samples"] = n_series
    result.counts.update(totals)
    out: dict[str, Any] = dict(totals)
    out["model_source"] = setup.models["model"].source
    out["recordings_info"] = infos
    out["left_out"] = left_out
    out["complete"] = [i["complete"] for i in infos if i["included"]]
    out["creep"] = plan
    return result, folder, [p.name for p in kept_paths], out


class _Setup:
    """The models of an evaluation (checked against the rig) and their creep plan."""

    def __init__(self, models: dict[str, Model], plan: dict[str, Any]) -> None:
        self.models = models
        self.plan = plan
        self.taus = {role: r["tau_s"] for role, r in plan["roles"].items()}

    @classmethod
    def load(
        cls,
        rig: Rig,
        model_path: Path | None,
        baseline: str,
        compare: list[Path] | None,
        creep: bool,
    ) -> _Setup:
        model = load_model(model_path)
        base = baseline_model(baseline, rig)
        models = {
            "model": model,
            "baseline": base,
            **dict(zip(compare_roles(len(compare or [])), _compare_models(compare), strict=True)),
        }
        for m in models.values():
            ev.check_geometry(m, rig.hsa_spacing_mm)
        return cls(models, creep_plan(models, creep))
