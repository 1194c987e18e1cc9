"""One serialisation of a coupling fit: :func:`fit_result_dict` for a
:class:`hsa_cli.fitting.FitResult` and :meth:`FitOutcome.as_dict` for everything `hsa fit`
decided; the model file's ``[provenance]`` and ``[fit]`` tables (:func:`model_text`) and the
``--json`` object are both cut from that one dict, so the two cannot disagree."""

from __future__ import annotations

import dataclasses
import tomllib
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np

from hsa_cli import __version__, fitting
from hsa_cli.creep import CreepEstimate
from hsa_cli.errors import ConfigError, FitError, InputError
from hsa_cli.model import Model
from hsa_cli.model_selection import Selection, read_validation, select_model
from hsa_cli.sweep_data import SweepData


def fit_result_dict(res: fitting.FitResult) -> dict[str, Any]:
    """Plain data of one fitted structure (units in the key names; coefficients as
    {name: {value, se}})."""
    return {
        "structure": res.structure,
        "n_states": res.n_states,
        "n_params": res.n_params,
        "r2": res.r2.tolist(),
        "residual_mm": res.residuals.pooled(),
        "residual_per_hsa_mm": res.residuals.per_hsa(),
        "condition_number": res.condition_number,
        "coefficients": {k: {"value": v, "se": se} for k, (v, se) in res.coefficients.items()},
        "beta0_mm_per_deg": res.beta0_mm_per_deg.tolist(),
        "beta1_mm": res.beta1_mm.tolist(),
        "beta0_regression_mm_per_deg": res.beta0_regression.tolist(),
        "beta1_regression_mm": res.beta1_regression.tolist(),
        **res.extra,
    }


def _list(a: np.ndarray | None) -> list[float] | None:
    return None if a is None else a.tolist()


def toml_safe(value: Any) -> Any:
    """TOML has no null: drop None entries (NaN stays, TOML spells it nan)."""
    if isinstance(value, dict):
        return {k: toml_safe(v) for k, v in value.items() if v is not None}
    if isinstance(value, list | tuple):
        return [toml_safe(v) for v in value]
    if isinstance(value, np.generic):
        return value.item()
    return value


# The keys of FitOutcome.as_dict() that go into the model file's tables.
PROVENANCE_KEYS = (
    "structure",
    "twist",
    "rigid_end_mm",
    "date_utc",
    "tool",
    "rig",
    "from_raw_samples",
    "state_pose",
    "min_valid_fraction",
    "inputs",
    "states",
)
FIT_KEYS = (
    "structure",
    "n_states",
    "n_params",
    "r2",
    "residual_mm",
    "residual_per_hsa_mm",
    "condition_number",
    "coefficients",
    "beta0_regression_mm_per_deg",
    "beta1_regression_mm",
    "structures",
    "twist",
    "rigid_end",
    "selection",
    "validation",
    "yaw_law",
    "creep",
    "cv",
)

CREEP_MODES = ("auto", "off")


def creep_option(value: str) -> str:
    """``--creep auto|off|SECONDS`` checked: the mode, or the seconds as text (0..60)."""
    from hsa_cli.model import CREEP_TAU_S

    v = str(value).strip().lower()
    if v in CREEP_MODES:
        return v
    try:
        tau = float(v)
    except ValueError:
        tau = float("nan")
    lo, hi = CREEP_TAU_S
    if not (np.isfinite(tau) and lo <= tau <= hi):
        raise InputError(
            f"--creep {value!r}: expected auto, off or a time constant in seconds ({lo:g}..{hi:g})"
        )
    return f"{tau:g}"


@dataclass
class CreepDecision:
    """What `hsa fit` decided about creep: the mode (auto, off, set), the time constant
    written to the model's [creep] (None: no [creep] section), why, and the estimate from
    the sweep's decays (auto) with its uncertainty and how many states it stands on."""

    mode: str
    tau_s: float | None
    reason: str
    estimate: CreepEstimate | None = None

    def as_dict(self) -> dict[str, Any]:
        return {
            "mode": self.mode,
            "tau_s": self.tau_s,
            "applied": self.tau_s is not None and self.tau_s > 0,
            "reason": self.reason,
            "estimate": None if self.estimate is None else self.estimate.as_dict(),
        }


def decide_creep(data: SweepData, creep: str) -> CreepDecision:
    """``--creep``: off (no [creep]); SECONDS (that tau); auto: estimate tau from the
    frames after each move of the sweep recordings (:mod:`hsa_cli.creep`), left off with
    the reason when the recordings have no such frames or no state's decay fits."""
    from hsa_cli import creep as creep_mod
    from hsa_cli.creep_windows import decay_windows
    from hsa_cli.recording import read_recording

    if creep == "off":
        return CreepDecision("off", None, "--creep off")
    if creep != "auto":
        return CreepDecision("set", float(creep), f"--creep {creep} (set, not estimated)")
    windows: list[creep_mod.DecayWindow] = []
    modes = set()
    for inp in data.inputs:
        with read_recording(Path(inp["path"])) as rec:
            mode = str(rec.metadata.get("sweep_log_frames", "") or "")
            modes.add(mode)
            if mode in ("none", "window"):
                continue  # no frames after the moves (window: only the record windows)
            windows += decay_windows(rec, data.rig)
    if not windows:
        if modes <= {"none"}:
            why = "the sweep recordings have no mocap frames (--log-frames none)"
        elif modes <= {"none", "window"}:
            why = (
                "the sweep recordings hold only each state's record window "
                "(--log-frames window), not the decay after each move"
            )
        else:
            why = "the sweep recordings have no frames of both bodies after the moves"
        return CreepDecision(
            "auto",
            None,
            f"not estimated: {why}; creep left off (record the sweep with --log-frames all, "
            "or set it with --creep SECONDS)",
        )
    est = creep_mod.estimate_creep(windows)
    if est.n_used == 0:
        reasons = ", ".join(f"{k}: {v}" for k, v in est.left_out.items())
        return CreepDecision(
            "auto",
            None,
            f"not estimated: no state's decay after its move fitted ({reasons}); creep left off",
            est,
        )
    se = "n/a" if not np.isfinite(est.se_s) else f"{est.se_s:.2g} s"
    return CreepDecision(
        "auto",
        float(est.tau_s),
        f"estimated: median of {est.n_used} of {est.n_states} states' decays after their "
        f"moves (SE {se}, spread {est.spread_s:.2g} s)",
        est,
    )


@dataclass
class FitOutcome:
    """What `hsa fit` found: the data, the chosen candidate's fit, every structure fitted
    for comparison, the cross-validation (or None) and how the model was chosen."""

    data: SweepData
    chosen: fitting.FittedCandidate
    fits: dict[str, fitting.FitResult]
    cv: fitting.CrossValidation | None
    selection: Selection
    raw: bool
    min_valid_fraction: float
    creep: CreepDecision | None = None
    state_pose: str = "estimate"

    def as_dict(self) -> dict[str, Any]:
        """Everything, as plain data: the chosen fit (:func:`fit_result_dict`), the model
        (twist terms, range, rigid end, handedness), the selection, the comparison
        (``structures``), the cross-validation, the states and inputs, the rig."""
        res, cand, m = self.chosen.fit, self.chosen.candidate, self.chosen.model
        sel = self.selection.as_dict()
        out: dict[str, Any] = {
            **fit_result_dict(res),
            "rigid_end_mm": cand.rigid_end_mm,
            "handedness": list(m.handedness),
            "twist_terms": None
            if m.twist is None
            else {
                "yaw_deg_per_deg": m.twist.yaw_deg_per_deg,
                "yaw0_deg": m.twist.yaw0_deg,
                "tau_scale_deg": m.twist.tau_scale_deg,
                "length_e_mm": list(m.twist.length_e_mm),
                "length_c_mm": list(m.twist.length_c_mm),
            },
            "range": {
                "theta_min_deg": _list(m.theta_min_deg),
                "theta_max_deg": _list(m.theta_max_deg),
                "tau_min_deg": m.tau_min_deg,
                "tau_max_deg": m.tau_max_deg,
            },
            **sel,
            "yaw_law": None if self.chosen.yaw is None else self.chosen.yaw.as_dict(),
            "structures": {s: fit_result_dict(f) for s, f in self.fits.items()},
            "states": self.data.counts.as_dict(),
            "inputs": self.data.inputs,
            "rig": self.data.rig_origin,
            "raw": self.raw,
            "from_raw_samples": self.raw,
            "state_pose": "mean (raw samples)" if self.raw else self.state_pose,
            "min_valid_fraction": self.min_valid_fraction,
            "cv": None if self.cv is None else self.cv.summary(),
            "creep": None if self.creep is None else self.creep.as_dict(),
        }
        return out

    def json_dict(self) -> dict[str, Any]:
        """The ``--json`` object's fit part: :meth:`as_dict` plus the short names
        ``beta0``/``beta1``/``beta0_regression``/``beta1_regression`` (docs/fitting.md)."""
        d = self.as_dict()
        short = {
            "beta0": d["beta0_mm_per_deg"],
            "beta1": d["beta1_mm"],
            "beta0_regression": d["beta0_regression_mm_per_deg"],
            "beta1_regression": d["beta1_regression_mm"],
        }
        if d["cv"] is None:
            del d["cv"]
        return {**short, **d}

    def model_text(self) -> str:
        """The model file: the chosen model with ``[provenance]`` and ``[fit]`` cut from
        :meth:`as_dict`; checked to load back as a model (else a FitError)."""
        d = self.as_dict()
        cand = self.chosen.candidate
        d_prov = {
            **d,
            "twist": cand.twist,
            "date_utc": datetime.now(UTC).isoformat(timespec="seconds"),
            "tool": f"hsa {__version__}",
        }
        provenance = {k: d_prov[k] for k in PROVENANCE_KEYS}
        fit_section = {k: d[k] for k in FIT_KEYS if k in d}
        res = self.chosen.fit
        model = self.chosen.model.replace(
            extra={"provenance": toml_safe(provenance), "fit": toml_safe(fit_section)}
        )
        text = model.to_toml(
            header=(
                "hsa model fitted by `hsa fit` (L = beta0 @ theta + beta1, theta deg, L mm, order "
                f"A-D).\nStructure: {res.structure}; twist model {'on' if cand.twist else 'off'}; "
                f"rigid ends {cand.rigid_end_mm:g} mm; creep "
                + (
                    f"tau {self.chosen.model.creep_tau_s:.4g} s"
                    if self.chosen.model.has_creep
                    else "off"
                )
                + ". [provenance] says from what; [fit] how well."
            )
        )
        try:  # the file must load back as a model before it replaces anything
            Model.from_dict(tomllib.loads(text), "<fitted model>")
        except (ConfigError, tomllib.TOMLDecodeError) as exc:
            raise FitError(f"the fitted model is not a valid model file ({exc})") from None
        return text


def fit_sweep(
    data: SweepData,
    *,
    structure: str | None,
    twist_mode: str,
    rigid_end: str | None,
    validate: list[Path] | None,
    cv_folds: int | None,
    seed: int,
    raw: bool,
    min_valid_fraction: float,
    creep: str = "off",
    state_pose: str = "estimate",
) -> FitOutcome:
    """`hsa fit`'s work on gathered sweep data: choose the candidate
    (:func:`hsa_cli.model_selection.select_model`, judged on the ``validate`` recordings
    when given), fit it, fit every structure for the comparison, cross-validate when
    ``cv_folds`` is given; a FitError when the chosen rest lengths are not positive.
    ``creep`` (``creep_option``: auto, off or seconds): :func:`decide_creep`; the time
    constant goes to the model's [creep] and the --validate candidates are judged with it."""
    obs = data.observations()
    decision = decide_creep(data, creep)
    val = read_validation(validate, data.rig) if validate else None
    holdout_k = min(cv_folds or 5, len(data.index))
    sel = select_model(
        data, obs, structure, twist_mode, rigid_end, val, holdout_k, seed, decision.tau_s
    )
    chosen_fc = fitting.fit_candidate(obs, sel.chosen, data.rig.hsa_spacing_mm)
    if decision.tau_s is not None:
        chosen_fc = dataclasses.replace(
            chosen_fc, model=chosen_fc.model.replace(creep_tau_s=float(decision.tau_s))
        )
    chosen = chosen_fc.fit
    a = sel.chosen.rigid_end_mm
    lengths = obs.lengths(a)
    fits: dict[str, fitting.FitResult] = {}
    for s in fitting.STRUCTURES:  # the comparison shows what can be fitted here
        try:
            fits[s] = (
                chosen
                if s == chosen.structure and chosen.twist is None
                else fitting.fit_structure(data.theta_deg, lengths, s)
            )
        except FitError:
            continue
    cv = None
    if cv_folds is not None:
        cv = fitting.cross_validate(
            data.theta_deg,
            lengths,
            data.position_mm,
            data.rig.hsa_spacing_mm,
            cv_folds,
            seed,
            tuple(fits),
            rigid_end_mm=a,
        )
    if np.any(chosen.beta1_mm <= 0):
        raise FitError(
            f"fitted beta1 {chosen.beta1_mm.tolist()} mm is not positive: expected "
            "HSA rest lengths (check the mocap offsets and body names)"
        )
    return FitOutcome(data, chosen_fc, fits, cv, sel, raw, min_valid_fraction, decision, state_pose)
