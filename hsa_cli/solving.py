"""Inverse kinematics with a model file's own kinematics (`hsa solve`): the servo angles
that point the platform at (alpha, phi), at a height, and (for a twist model) at a yaw.

The paper's pointing IK (``kinematics.angles_from_pointing``) gives the answer for a model
without ``[twist]`` and rigid ends, and the starting angles (most servo margin) otherwise;
then ``kinematics.angles_from_pose_twist`` meets the platform centre of that pointing and
height and the wanted yaw (default: the yaw the twist law gives at the start) exactly.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from hsa_cli import kinematics
from hsa_cli.kinematics import angles_from_pointing
from hsa_cli.model import Model


@dataclass(frozen=True)
class Answer:
    """What ``hsa solve`` reports (angles in deg, lengths in mm)."""

    theta_deg: np.ndarray  # (4,)
    reachable: bool
    alpha_deg: float  # achieved
    phi_deg: float
    yaw_deg: float
    position_mm: np.ndarray  # (3,)
    pointing_error_deg: float
    height_error_mm: float
    yaw_error_deg: float | None  # achieved - wanted (None: no yaw was solved for)
    height_range_mm: tuple[float, float] | None
    margin_deg: float
    kinematics: str  # "paper" or "twist"


def _normal(alpha_rad: float, phi_rad: float) -> np.ndarray:
    return np.array(
        [
            np.cos(phi_rad) * np.sin(alpha_rad),
            np.sin(phi_rad) * np.sin(alpha_rad),
            np.cos(alpha_rad),
        ]
    )


def solve_pointing(
    alpha_deg: float,
    phi_deg: float,
    height_mm: float | None,
    model: Model,
    theta_min_deg: float,
    theta_max_deg: float,
    yaw_deg: float | None = None,
) -> Answer:
    """Servo angles pointing the platform at (alpha, phi) (and height, and yaw for a twist
    model) with the model file's own kinematics."""
    alpha, phi = np.deg2rad(alpha_deg), np.deg2rad(phi_deg)
    sol = angles_from_pointing(alpha, phi, model, theta_min_deg, theta_max_deg, height_mm)
    if not (model.has_twist or model.rigid_end_mm):
        return Answer(
            sol.theta_deg,
            bool(sol.reachable),
            float(np.rad2deg(sol.alpha_rad)),
            float(np.rad2deg(sol.phi_rad)),
            0.0,
            sol.position_mm,
            float(np.rad2deg(sol.pointing_error_rad)),
            float(sol.height_error_mm),
            None,
            sol.height_range_mm,
            float(sol.margin_deg),
            "paper",
        )
    from hsa_cli.prediction import model_pose

    law = model.law()
    theta0 = sol.theta_deg
    z = (
        float(height_mm)
        if height_mm is not None
        else float(model_pose(theta0, model, rotation=False).position_mm[0, 2])
    )
    psi = (
        float(kinematics.yaw_from_angles(theta0, law)[0])
        if yaw_deg is None
        else float(np.deg2rad(yaw_deg))
    )
    want_p = kinematics.position_from_pointing(alpha, phi, z, law.rigid_end_mm)
    ps = kinematics.angles_from_pose_twist(
        want_p, psi, model, law, theta_min_deg, theta_max_deg, theta_start_deg=theta0
    )
    want_n, got_n = _normal(alpha, phi), _normal(ps.alpha_rad, ps.phi_rad)
    err = float(np.arctan2(np.linalg.norm(np.cross(want_n, got_n)), want_n @ got_n))
    dz = 0.0 if height_mm is None else float(ps.position_mm[2] - height_mm)
    ok = bool(ps.reachable) and err < 1e-6 and abs(dz) < 1e-6
    return Answer(
        ps.theta_deg,
        ok,
        float(np.rad2deg(ps.alpha_rad)),
        float(np.rad2deg(ps.phi_rad)),
        float(np.rad2deg(ps.yaw_rad)),
        ps.position_mm,
        float(np.rad2deg(err)),
        dz,
        float(np.rad2deg(ps.yaw_error_rad)),
        None,
        float(ps.margin_deg),
        "twist",
    )
