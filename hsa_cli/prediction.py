"""What a model file predicts: one entry point for every command that predicts a pose.

Pure numpy. ``model_pose`` is the forward kinematics a model file asks for: the paper's
(``kinematics.predict``) when the model has no ``[twist]`` section and no rigid ends, else
the twist-aware ``kinematics.predict_twist`` with the model's ``TwistLaw``
(``Model.law()``: yaw law, per-HSA twist terms, rigid ends, handedness).
``extrapolating`` says which samples lie outside the range the model was fitted on
(its ``[range]`` section).
"""

from __future__ import annotations

import numpy as np

from hsa_cli import kinematics
from hsa_cli.model import Model

# Servo angles within this much of the fitted range's edge still count as inside it. The
# range is the min/max of the settled sweep states' angles, but a play reads its angles back
# from the Maestro, a quarter-microsecond pulse and a calibration away (180.12 deg at a 180
# deg edge is the same servo position): 1e-6 flagged ~12 % of a twisting play that never
# leaves the grid. Half a degree is well below the 30 deg grid step.
RANGE_TOLERANCE_DEG = 0.5


def model_pose(theta_deg: np.ndarray, model: Model, *, rotation: bool = True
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
        R = (kinematics.rotation_from_arc(p.kappa_per_mm, p.phi_rad, p.s_mm)
             if rotation else None)
        return kinematics.PoseEstimate(p.lengths_mm, np.zeros(theta.shape[0]), p.kappa_per_mm,
                                       p.phi_rad, p.s_mm, p.alpha_rad, p.position_mm, R)
    pe = kinematics.predict_twist(theta, model, model.law())
    if not rotation:
        return kinematics.PoseEstimate(pe.lengths_mm, pe.yaw_rad, pe.kappa_per_mm, pe.phi_rad,
                                       pe.s_mm, pe.alpha_rad, pe.position_mm, None)
    return pe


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
