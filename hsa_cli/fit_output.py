"""One serialisation of a coupling fit: :func:`fit_result_dict` for a
:class:`hsa_cli.fitting.FitResult` and :meth:`FitOutcome.as_dict` for everything `hsa fit`
decided; the model file's ``[provenance]`` and ``[fit]`` tables (:func:`model_text`) and the
``--json`` object are both cut from that one dict, so the two cannot disagree."""

from __future__ import annotations

import tomllib
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np

from hsa_cli import __version__, fitting
from hsa_cli.errors import ConfigError, FitError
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
    "cv",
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
            "min_valid_fraction": self.min_valid_fraction,
            "cv": None if self.cv is None else self.cv.summary(),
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
                f"rigid ends {cand.rigid_end_mm:g} mm. [provenance] says from what; [fit] how "
                "well."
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
) -> FitOutcome:
    """`hsa fit`'s work on gathered sweep data: choose the candidate
    (:func:`hsa_cli.model_selection.select_model`, judged on the ``validate`` recordings
    when given), fit it, fit every structure for the comparison, cross-validate when
    ``cv_folds`` is given; a FitError when the chosen rest lengths are not positive."""
    obs = data.observations()
    val = read_validation(validate, data.rig) if validate else None
    holdout_k = min(cv_folds or 5, len(data.index))
    sel = select_model(data, obs, structure, twist_mode, rigid_end, val, holdout_k, seed)
    chosen_fc = fitting.fit_candidate(obs, sel.chosen, data.rig.hsa_spacing_mm)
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
    return FitOutcome(data, chosen_fc, fits, cv, sel, raw, min_valid_fraction)
