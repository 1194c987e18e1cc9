"""What a model file predicts: one entry point for every command that predicts a pose.

Pure numpy. ``model_pose`` is the forward kinematics a model file asks for: the paper's
(``kinematics.predict``) when the model has no ``[twist]`` section and no rigid ends, else
the twist-aware ``kinematics.predict_twist`` with the model's ``TwistLaw``
(``Model.law()``: yaw law, per-HSA twist terms, rigid ends, handedness).
``extrapolating`` says which samples lie outside the range the model was fitted on
(its ``[range]`` section). ``model_pose_series`` predicts a time series with the model's
creep (``[creep] tau_s``, :mod:`hsa_cli.creep`): the static lengths and yaw through a
first-order lag, then the same forward kinematics.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from hsa_cli import kinematics
from hsa_cli.config_check import number_cell
from hsa_cli.errors import InputError
from hsa_cli.files import atomic_write
from hsa_cli.kinematics import PoseEstimate
from hsa_cli.model import HSA_NAMES, Model

# Servo angles within this much of the fitted range's edge still count as inside it. The
# range is the min/max of the settled sweep states' angles, but a play reads its angles back
# from the Maestro, a quarter-microsecond pulse and a calibration away (180.12 deg at a 180
# deg edge is the same servo position): 1e-6 flagged ~12 % of a twisting play that never
# leaves the grid. Half a degree is well below the 30 deg grid step.
RANGE_TOLERANCE_DEG = 0.5


def model_pose(
    theta_deg: np.ndarray, model: Model, *, rotation: bool = True
) -> kinematics.PoseEstimate:
    """Predicted arc and platform pose for servo angles ``theta_deg`` (N, 4) deg.

    Without [twist] and without rigid ends this is ``kinematics.predict`` exactly (same
    lengths, kappa, phi, s, alpha, position; yaw 0; rotation ``rotation_from_arc``). Else
    ``kinematics.predict_twist(theta, model, model.law())``. ``rotation=False`` skips the
    (N, 3, 3) rotations (``PoseEstimate.rotation`` is then None).
    """
    theta = np.asarray(theta_deg, dtype=float)
    if theta.ndim == 1:
        theta = theta[None, :]
    if theta.ndim != 2 or theta.shape[1] != 4:
        raise ValueError(f"theta_deg must have shape (N, 4), got {theta.shape}")
    if not model.has_twist and not model.rigid_end_mm:
        p = kinematics.predict(theta, model)
        R = kinematics.rotation_from_arc(p.kappa_per_mm, p.phi_rad, p.s_mm) if rotation else None
        return kinematics.PoseEstimate(
            p.lengths_mm,
            np.zeros(theta.shape[0]),
            p.kappa_per_mm,
            p.phi_rad,
            p.s_mm,
            p.alpha_rad,
            p.position_mm,
            R,
        )
    return kinematics.predict_twist(theta, model, model.law(), rotation=rotation)


def static_lengths_yaw(theta_deg: np.ndarray, model: Model) -> tuple[np.ndarray, np.ndarray]:
    """The settled HSA lengths (N, 4) mm and platform yaw (N,) rad the model gives for
    servo angles (N, 4) deg (the inputs of the forward kinematics; yaw 0 without [twist])."""
    theta = np.atleast_2d(np.asarray(theta_deg, dtype=float))
    if not model.has_twist:
        return (
            kinematics.lengths_from_angles(theta, model.beta0_mm_per_deg, model.beta1_mm),
            np.zeros(theta.shape[0]),
        )
    law = model.law()
    return (
        kinematics.lengths_from_angles_twist(theta, model.beta0_mm_per_deg, model.beta1_mm, law),
        kinematics.yaw_from_angles(theta, law),
    )


def model_pose_series(
    t_s: np.ndarray,
    theta_deg: np.ndarray,
    model: Model,
    *,
    segment: np.ndarray | None = None,
    tau_s: float | None = None,
    rotation: bool = False,
) -> kinematics.PoseEstimate:
    """Predicted pose of a time series: samples at times ``t_s`` (N,) s with servo angles
    ``theta_deg`` (N, 4) deg, ``segment`` (N,) labelling independent series (recordings).

    The static lengths and yaw (:func:`static_lengths_yaw`) pass through the first-order
    lag ``creep.lag_filter`` with time constant ``tau_s`` (default: the model's
    ``creep_tau_s``); each segment starts settled. Then the twist-aware forward
    kinematics (``kinematics.pose_from_lengths_yaw``, rigid ends included). Without creep
    (tau None or 0) this is :func:`model_pose` exactly.
    """
    tau = model.creep_tau_s if tau_s is None else tau_s
    if tau is None or tau <= 0:
        return model_pose(theta_deg, model, rotation=rotation)
    from hsa_cli import creep

    theta = np.atleast_2d(np.asarray(theta_deg, dtype=float))
    L, psi = static_lengths_yaw(theta, model)
    u = creep.lag_filter(t_s, np.column_stack([L, psi]), float(tau), segment)
    return kinematics.pose_from_lengths_yaw(
        u[:, :4], u[:, 4], model.d_mm, model.rigid_end_mm, rotation=rotation
    )


def extrapolating(theta_deg: np.ndarray, model: Model) -> np.ndarray:
    """(N,) bool: True where a sample's servo angles lie outside the range the model was
    fitted on (any servo below ``theta_min_deg`` or above ``theta_max_deg``, or the twist
    sum tau outside ``tau_min_deg..tau_max_deg``). All False when the model has no [range].
    """
    theta = np.asarray(theta_deg, dtype=float)
    if theta.ndim == 1:
        theta = theta[None, :]
    if theta.ndim != 2 or theta.shape[1] != 4:
        raise ValueError(f"theta_deg must have shape (N, 4), got {theta.shape}")
    if not model.has_range:
        return np.zeros(theta.shape[0], dtype=bool)
    tol = RANGE_TOLERANCE_DEG
    out = np.any(theta < np.asarray(model.theta_min_deg) - tol, axis=1)
    out |= np.any(theta > np.asarray(model.theta_max_deg) + tol, axis=1)
    if model.tau_min_deg is not None or model.tau_max_deg is not None:
        tau = kinematics.twist_sum_deg(theta, np.asarray(model.handedness, float))
        if model.tau_min_deg is not None:
            out |= tau < model.tau_min_deg - tol
        if model.tau_max_deg is not None:
            out |= tau > model.tau_max_deg + tol
    return out


# ---------------------------------------------------------------------------------------
# `hsa predict`'s input and output tables (and the extrapolation notice of predict/solve)

THETA_COLUMNS = [f"theta_{n}_deg" for n in HSA_NAMES]
OUTPUT_COLUMNS = (
    THETA_COLUMNS
    + [f"length_{n}_mm" for n in HSA_NAMES]
    + [
        "kappa_per_mm",
        "phi_deg",
        "arc_length_mm",
        "x_mm",
        "y_mm",
        "z_mm",
        "alpha_deg",
        "yaw_deg",
        "extrapolating",
    ]
)


def check_angles(
    theta_deg: np.ndarray, lo: float, hi: float, where: str | Callable[[int], str]
) -> None:
    """Refuse NaN/inf and angles outside the rig's servo range, naming the culprit."""
    theta = np.atleast_2d(theta_deg)
    for row_i, row in enumerate(theta):
        for name, value in zip(HSA_NAMES, row, strict=True):
            if not math.isfinite(value):
                raise InputError(
                    f"{where(row_i) if callable(where) else where}: theta_{name} "
                    f"= {value}, expected a finite angle in degrees"
                )
            if not lo <= value <= hi:
                raise InputError(
                    f"{where(row_i) if callable(where) else where}: theta_{name} "
                    f"= {value:g} deg is outside the servo range {lo:g}..{hi:g} deg"
                )


def read_theta_csv(path: Path) -> np.ndarray:
    """(N, 4) angles from a CSV with columns theta_A_deg..theta_D_deg (others ignored)."""
    from hsa_cli.inputs import csv_rows

    expected = f"a CSV with columns {','.join(THETA_COLUMNS)}"
    with csv_rows(path, expected) as (header, rows_in):
        missing = [c for c in THETA_COLUMNS if c not in header]
        if missing:
            raise InputError(
                f"{path}: missing column(s) {', '.join(missing)} (expected "
                f"{','.join(THETA_COLUMNS)})"
            )
        rows = [
            [
                number_cell(f"{path}: row {line_no}, column {c}", row[c].strip())
                for c in THETA_COLUMNS
            ]
            for line_no, row in rows_in
        ]
    if not rows:
        raise InputError(f"{path}: no data rows (expected one row of angles per sample)")
    return np.array(rows)


def prediction_rows(theta_deg: np.ndarray, pr: PoseEstimate, extrap: np.ndarray) -> np.ndarray:
    """(N, 20) table in OUTPUT_COLUMNS order (extrapolating as 1/0)."""
    return np.column_stack(
        [
            theta_deg,
            pr.lengths_mm,
            pr.kappa_per_mm,
            np.rad2deg(pr.phi_rad),
            pr.s_mm,
            pr.position_mm,
            np.rad2deg(pr.alpha_rad),
            np.rad2deg(pr.yaw_rad),
            np.asarray(extrap, dtype=float),
        ]
    )


def range_text(model: Model) -> str:
    """The model's fitted range in words (for the extrapolation notice)."""
    if not model.has_range:
        return "no fitted range"
    lo, hi = np.asarray(model.theta_min_deg), np.asarray(model.theta_max_deg)
    if np.all(lo == lo[0]) and np.all(hi == hi[0]):
        text = f"theta {lo[0]:g}..{hi[0]:g} deg"
    else:
        text = (
            "theta "
            + ", ".join(f"{n} {a:g}..{b:g}" for n, a, b in zip(HSA_NAMES, lo, hi, strict=True))
            + " deg"
        )
    if model.tau_min_deg is not None and model.tau_max_deg is not None:
        text += f", tau {model.tau_min_deg:g}..{model.tau_max_deg:g} deg"
    return text


def extrapolation_notice(model: Model, extrap: np.ndarray) -> str | None:
    """One line saying how many samples lie outside the model's fitted range, or None."""
    k, n = int(np.count_nonzero(extrap)), int(np.size(extrap))
    if not k:
        return None
    what = "these angles are" if n == 1 else f"{k} of {n} samples are"
    return (
        f"extrapolating: {what} outside the range {model_label(model)} was fitted on "
        f"({range_text(model)}); expect larger errors there"
    )


def model_label(model: Model) -> str:
    """The model's file name (its label when it has no file)."""
    from hsa_cli.evaluation import model_name

    return model_name(model)


def write_prediction_csv(
    path: Path, header: list[str], rows: np.ndarray, force: bool = True
) -> None:
    """Write a CSV whole or not at all (hsa_cli.files.atomic_write); an existing file is
    refused unless ``force``. Numbers as repr (round trip exact); the flag column
    ``extrapolating`` as 1/0."""
    import csv

    flag = [name == "extrapolating" for name in header]
    with atomic_write(path, force=force, label=f"--out {path}", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(header)
        for row in rows:
            w.writerow(
                [str(int(x)) if f else repr(float(x)) for x, f in zip(row, flag, strict=True)]
            )


def prediction_json(
    theta_deg: np.ndarray, pr: PoseEstimate, extrap: np.ndarray, i: int = 0
) -> dict:
    return {
        "theta_deg": np.asarray(theta_deg)[i].tolist(),
        "lengths_mm": pr.lengths_mm[i].tolist(),
        "kappa_per_mm": float(pr.kappa_per_mm[i]),
        "phi_deg": float(np.rad2deg(pr.phi_rad[i])),
        "arc_length_mm": float(pr.s_mm[i]),
        "position_mm": pr.position_mm[i].tolist(),
        "alpha_deg": float(np.rad2deg(pr.alpha_rad[i])),
        "yaw_deg": float(np.rad2deg(pr.yaw_rad[i])),
        "extrapolating": bool(extrap[i]),
    }


# ---------------------------------------------------------------------------------------
# `hsa workspace`: the servo grid through the model


def workspace_table(
    model: Model, theta_min_deg: float, theta_max_deg: float, step_deg: float, phi_bin_deg: float
) -> dict[str, Any]:
    """Sweep the servo grid through the model; summarise alpha per phi bin, heights, yaw."""
    axis = np.arange(theta_min_deg, theta_max_deg + 1e-9, step_deg)
    if axis[-1] < theta_max_deg - 1e-9:
        axis = np.append(axis, theta_max_deg)
    grid = np.stack(np.meshgrid(axis, axis, axis, axis, indexing="ij"), -1).reshape(-1, 4)
    pr = model_pose(grid, model, rotation=False)
    alpha = np.rad2deg(pr.alpha_rad)
    phi = np.rad2deg(pr.phi_rad)
    z = pr.position_mm[:, 2]
    edges = np.arange(-180.0, 180.0 + 1e-9, phi_bin_deg)
    bins = []
    bent = alpha > 1e-9  # phi is meaningless for a straight platform
    which = np.clip(np.digitize(phi, edges) - 1, 0, len(edges) - 2)
    for i in range(len(edges) - 1):
        m = bent & (which == i)
        bins.append(
            {
                "phi_from_deg": float(edges[i]),
                "phi_to_deg": float(edges[i + 1]),
                "n_states": int(m.sum()),
                "alpha_max_deg": float(alpha[m].max()) if m.any() else None,
                "alpha_min_deg": float(alpha[m].min()) if m.any() else None,
            }
        )
    return {
        "n_states": int(len(grid)),
        "step_deg": float(step_deg),
        "alpha_max_deg": float(alpha.max()),
        "height_mm": {"min": float(z.min()), "max": float(z.max())},
        "radial_mm_max": float(np.hypot(pr.position_mm[:, 0], pr.position_mm[:, 1]).max()),
        "yaw_deg": {
            "min": float(np.rad2deg(pr.yaw_rad.min())),
            "max": float(np.rad2deg(pr.yaw_rad.max())),
        },
        "kinematics": "twist" if model.has_twist or model.rigid_end_mm else "paper",
        "n_outside_fitted_range": (
            int(np.count_nonzero(extrapolating(grid, model))) if model.has_range else None
        ),
        "by_phi": bins,
    }
