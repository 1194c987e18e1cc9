"""How `hsa fit` chooses the model it writes: the twist decision, the rigid end (fixed, or
chosen over a grid) and the structure, judged on `--validate` recordings (hsa play runs,
read by the same recording -> samples path as `hsa evaluate`) or on held-out sweep states
(docs/fitting.md, "Choosing the model"). Pure: nothing is printed."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from hsa_cli import evaluation as ev
from hsa_cli import fitting
from hsa_cli.errors import FitError, RecordingError
from hsa_cli.model import Model, Rig
from hsa_cli.samples import incomplete_reason, recording_paths, samples_from_recording
from hsa_cli.sweep_data import SweepData

TWIST_MODES = ("auto", "on", "off")


@dataclass
class Validation:
    """Play (or other) recordings to judge candidates on: per-sample servo angles and the
    observed platform position (N, 3) mm and yaw (N,) deg in frame B, read by the same
    recording -> samples path as `hsa evaluate`; sample times (N,) s and which samples
    are of time series (runs, predicted through creep) rather than settled sweep states."""

    names: list[str]
    theta_deg: np.ndarray
    position_mm: np.ndarray
    yaw_deg: np.ndarray
    source: np.ndarray  # (N,) index into names
    time_s: np.ndarray | None = None
    series: np.ndarray | None = None  # (N,) bool


def read_validation(paths: list[Path], rig: Rig) -> Validation:
    from hsa_cli.recording import read_recording

    files, _ = recording_paths(paths)
    parts, kinds = [], []
    for i, p in enumerate(files):
        rec = read_recording(p)
        reason = incomplete_reason(rec)
        if reason is not None:
            raise RecordingError(
                f"--validate {p}: {reason} (expected a completed recording to judge the models on)"
            )
        s, _counts, kind = samples_from_recording(rec, rig, i)
        parts.append(s)
        kinds.append(kind)
    samples = ev.Samples.concat(parts)
    q = ev.observed_quantities(samples, rig.d_mm, rig.base_offset, rig.platform_offset)
    return Validation(
        [str(p) for p in files],
        np.asarray(samples.theta_deg),
        np.asarray(q.position_mm),
        np.asarray(q.yaw_deg),
        np.asarray(samples.source),
        np.asarray(samples.time_s),
        np.asarray([k == "run" for k in kinds], dtype=bool)[samples.source],
    )


def validation_errors(
    model: Model, val: Validation, creep_tau_s: float | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """(position error (N,) mm, yaw error (N,) deg) of ``model`` on ``val``: the runs'
    samples through the creep lag with ``creep_tau_s`` (None or 0: static), the sweep
    states' statically (``evaluation.predicted_quantities``)."""
    pq = ev.predicted_quantities(
        val.theta_deg,
        model,
        tau_s=creep_tau_s,
        time_s=val.time_s,
        segment=val.source,
        series=val.series,
    )
    pos = np.linalg.norm(pq.position_mm - val.position_mm, axis=1)
    return pos, np.asarray(ev.wrapped_deg(pq.yaw_deg - val.yaw_deg))


@dataclass
class Scored:
    """One candidate judged: mean position error (mm), mean |yaw error| (deg, None when
    judged on held-out sweep states, whose yaw is not predicted without twist)."""

    candidate: fitting.Candidate
    n_params: int
    position_mean_mm: float
    yaw_mean_deg: float | None
    per_recording_mm: list[float] = field(default_factory=list)

    def as_dict(self) -> dict[str, Any]:
        return {
            "structure": self.candidate.structure,
            "twist": self.candidate.twist,
            "rigid_end_mm": self.candidate.rigid_end_mm,
            "n_params": self.n_params,
            "position_mean_mm": self.position_mean_mm,
            "yaw_mean_deg": self.yaw_mean_deg,
            "position_mean_per_recording_mm": self.per_recording_mm,
        }


@dataclass
class Selection:
    """How the written model was chosen: twist decision, rigid-end mode and curve, and the
    validation ranking (when --validate was given)."""

    twist_mode: str
    twist_on: bool
    twist_reason: str
    yaw_law: fitting.YawFit | None
    rigid_end_mode: str  # "fixed" or "auto"
    judged_on: str  # what the rigid-end curve / ranking was judged on
    curve: list[tuple[float, float]]  # (a mm, mean position error mm)
    ranking: list[Scored]
    chosen: fitting.Candidate
    why: str  # one line: why this candidate

    def as_dict(self) -> dict[str, Any]:
        out: dict[str, Any] = {
            "twist": {"mode": self.twist_mode, "on": self.twist_on, "reason": self.twist_reason},
            "rigid_end": {
                "mode": self.rigid_end_mode,
                "mm": self.chosen.rigid_end_mm,
                "judged_on": self.judged_on,
                "curve_mm": [[a, e] for a, e in self.curve],
            },
            "selection": self.why,
        }
        if self.yaw_law is not None:
            out["twist"]["observed_yaw_law"] = self.yaw_law.as_dict()
        if self.ranking:
            out["validation"] = {
                "judged_on": self.judged_on,
                "ranking": [r.as_dict() for r in self.ranking],
            }
        return out


def _score_on_validation(
    fc: fitting.FittedCandidate, val: Validation, creep_tau_s: float | None = None
) -> Scored:
    pos, yaw = validation_errors(fc.model, val, creep_tau_s)
    per = [
        float(pos[val.source == i].mean()) for i in range(len(val.names)) if np.any(val.source == i)
    ]
    return Scored(
        fc.candidate,
        fc.fit.n_params,
        float(pos.mean()),
        None if yaw is None else float(np.mean(np.abs(yaw))),
        per,
    )


def select_model(
    data: SweepData,
    obs: fitting.SweepObservations,
    structure: str | None,
    twist_mode: str,
    rigid_end: str | None,
    val: Validation | None,
    holdout_k: int,
    seed: int,
    creep_tau_s: float | None = None,
) -> Selection:
    """Choose structure, twist and rigid end (docs/fitting.md, "Choosing the model");
    candidates are judged on ``val``'s runs through the creep lag ``creep_tau_s``."""
    spacing = data.rig.hsa_spacing_mm
    law = None
    try:
        law = fitting.fit_yaw_law(obs.tau_deg, obs.yaw_deg)
        identifiable, reason = fitting.twist_identifiable(law)
    except FitError as exc:
        identifiable, reason = False, str(exc)
    if twist_mode == "on":
        twist_opts = [True]
        reason = "--twist on" + ("" if identifiable else f" (although {reason})")
    elif twist_mode == "off":
        twist_opts = [False]
        reason = "--twist off"
    else:
        twist_opts = [False, True] if (identifiable and val is not None) else [identifiable]
        reason = "auto: " + reason + ("" if identifiable else ": twist model off")
    if rigid_end is None:
        grid, mode = [float(data.rig.rigid_end_mm)], "fixed"
    elif rigid_end == "auto":
        grid, mode = list(fitting.RIGID_END_GRID_MM), "auto"
    else:
        grid, mode = [float(rigid_end)], "fixed"
    structures = [structure] if structure else list(fitting.STRUCTURES)
    if val is not None:
        judged = (
            f"validation on {len(val.names)} recording(s) ({len(val.theta_deg)} samples"
            + (
                f", runs through creep tau {creep_tau_s:.4g} s"
                if creep_tau_s is not None and creep_tau_s > 0
                else ""
            )
            + "): "
            + ", ".join(Path(n).name for n in val.names)
        )
        ranking: list[Scored] = []
        for s in structures:
            for tw in twist_opts:
                for a in grid:
                    cand = fitting.Candidate(s, tw, a)
                    try:
                        fc = fitting.fit_candidate(obs, cand, spacing)
                    except FitError:
                        continue
                    ranking.append(_score_on_validation(fc, val, creep_tau_s))
        if not ranking:
            raise FitError("no structure can be fitted to these states (see --structure)")
        ranking.sort(key=lambda r: (r.position_mean_mm, r.n_params))
        best = ranking[0].candidate
        curve = [
            (r.candidate.rigid_end_mm, r.position_mean_mm)
            for r in ranking
            if (r.candidate.structure, r.candidate.twist) == (best.structure, best.twist)
        ]
        curve.sort()
        why = (
            f"lowest mean position error on the --validate recordings of "
            f"{len(ranking)} candidates" + (f" (structure {structure})" if structure else "")
        )
        return Selection(
            twist_mode, best.twist, reason, law, mode, judged, curve, ranking, best, why
        )
    s = structure or fitting.DEFAULT_STRUCTURE
    tw = twist_opts[0]
    curve = []
    if len(grid) > 1:
        judged = (
            f"held-out states of the sweep ({holdout_k}-fold, seed {seed}; no --validate "
            "recordings given)"
        )
        for a in grid:
            err = fitting.holdout_errors(obs, fitting.Candidate(s, tw, a), spacing, holdout_k, seed)
            curve.append((a, float(err.mean())))
        a_best = min(curve, key=lambda c: c[1])[0]
        why = f"rigid end {a_best:g} mm: lowest held-out position error over 0..30 mm"
    else:
        judged = "not judged (fixed rigid end)"
        a_best = grid[0]
        why = (f"--structure {s}" if structure else "the default structure") + (
            "; rigid end from --rigid-end"
            if rigid_end is not None
            else "; rigid end from the rig's [geometry] rigid_end_mm"
        )
    return Selection(
        twist_mode, tw, reason, law, mode, judged, curve, [], fitting.Candidate(s, tw, a_best), why
    )
