"""`hsa solve`: inverse kinematics, the servo angles that point the platform at (alpha, phi).

Exit status: 0 when the target (pointing, and --height if given) is reachable; 1 when it is
not: the closest reachable answer is still printed (and is the --json object), but a script
must not mistake it for the target; 2 for bad input.

A model file with a ``[twist]`` section (or rigid ends) is solved with its twist law: the
paper's pointing IK gives the starting angles (most servo margin) and, unless ``--yaw``
says otherwise, the yaw the law gives there; then ``kinematics.angles_from_pose_twist``
meets the platform centre of that pointing and height and that yaw exactly. Angles outside
the model's fitted range are flagged (``extrapolating`` and a one-line notice on stderr).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Annotated

import numpy as np
import typer
from rich.markup import escape
from rich.table import Table

from hsa_cli import kinematics
from hsa_cli.cli.common import ConfigOpt, JsonOpt, ModelOpt, console, err_console, print_json
from hsa_cli.errors import InputError
from hsa_cli.kinematics import angles_from_pointing
from hsa_cli.model import HSA_NAMES, Model, load_model, load_rig

# The run could not do what was asked (the README's exit-code table: 1 = rig/run failure).
UNREACHABLE_EXIT = 1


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
    return np.array([np.cos(phi_rad) * np.sin(alpha_rad), np.sin(phi_rad) * np.sin(alpha_rad),
                     np.cos(alpha_rad)])


def solve_pointing(alpha_deg: float, phi_deg: float, height_mm: float | None, model: Model,
                   theta_min_deg: float, theta_max_deg: float,
                   yaw_deg: float | None = None) -> Answer:
    """Servo angles pointing the platform at (alpha, phi) (and height, and yaw for a twist
    model) with the model file's own kinematics."""
    alpha, phi = np.deg2rad(alpha_deg), np.deg2rad(phi_deg)
    sol = angles_from_pointing(alpha, phi, model, theta_min_deg, theta_max_deg, height_mm)
    if not (model.has_twist or model.rigid_end_mm):
        return Answer(sol.theta_deg, bool(sol.reachable), float(np.rad2deg(sol.alpha_rad)),
                      float(np.rad2deg(sol.phi_rad)), 0.0, sol.position_mm,
                      float(np.rad2deg(sol.pointing_error_rad)), float(sol.height_error_mm),
                      None, sol.height_range_mm, float(sol.margin_deg), "paper")
    from hsa_cli.prediction import model_pose

    law = model.law()
    theta0 = sol.theta_deg
    z = float(height_mm) if height_mm is not None else float(
        model_pose(theta0, model, rotation=False).position_mm[0, 2])
    psi = (float(kinematics.yaw_from_angles(theta0, law)[0]) if yaw_deg is None
           else float(np.deg2rad(yaw_deg)))
    want_p = kinematics.position_from_pointing(alpha, phi, z, law.rigid_end_mm)
    ps = kinematics.angles_from_pose_twist(want_p, psi, model, law, theta_min_deg,
                                           theta_max_deg, theta_start_deg=theta0)
    want_n, got_n = _normal(alpha, phi), _normal(ps.alpha_rad, ps.phi_rad)
    err = float(np.arctan2(np.linalg.norm(np.cross(want_n, got_n)), want_n @ got_n))
    dz = 0.0 if height_mm is None else float(ps.position_mm[2] - height_mm)
    ok = bool(ps.reachable) and err < 1e-6 and abs(dz) < 1e-6
    return Answer(ps.theta_deg, ok, float(np.rad2deg(ps.alpha_rad)),
                  float(np.rad2deg(ps.phi_rad)), float(np.rad2deg(ps.yaw_rad)),
                  ps.position_mm, float(np.rad2deg(err)), dz,
                  float(np.rad2deg(ps.yaw_error_rad)), None, float(ps.margin_deg), "twist")


def register(app: typer.Typer) -> None:
    @app.command("solve")
    def solve_cmd(
        alpha_deg: Annotated[
            float, typer.Option("--alpha", help="Wanted bending angle alpha: tilt of the "
                                "platform normal from the base's z, degrees (0 <= alpha < 180).")
        ],
        phi_deg: Annotated[
            float, typer.Option("--phi", help="Wanted bending direction phi about z, degrees "
                                "(0 = towards the A-B midpoint, +45 = towards A).")
        ] = 0.0,
        height_mm: Annotated[
            float | None,
            typer.Option("--height", help="Wanted height z of the platform centre, mm "
                         "(default: the height with the most servo margin).",
                         show_default=False),
        ] = None,
        yaw_deg: Annotated[
            float | None,
            typer.Option("--yaw", help="Wanted yaw of the platform about its normal, degrees "
                         "(only for a model with a [twist] section; default: the yaw its "
                         "twist law gives at the angles with the most servo margin).",
                         show_default=False),
        ] = None,
        model_path: ModelOpt = None,
        config: ConfigOpt = None,
        as_json: JsonOpt = False,
    ) -> None:
        """Inverse kinematics: four servo angles in range that point the platform.

        Exits 1 when the target is not reachable, after printing the closest reachable
        answer (also with --json).
        """
        for name, v in (("--alpha", alpha_deg), ("--phi", phi_deg), ("--height", height_mm),
                        ("--yaw", yaw_deg)):
            if v is not None and not math.isfinite(v):
                raise InputError(f"{name} = {v}, expected a finite number")
        if not 0.0 <= alpha_deg < 180.0:
            raise InputError(f"--alpha = {alpha_deg:g}, expected 0 <= alpha < 180 degrees")
        if height_mm is not None and height_mm <= 0:
            raise InputError(f"--height = {height_mm:g}, expected a positive height in mm")
        model = load_model(model_path)
        rig = load_rig(config)
        if abs(np.linalg.det(model.beta0_mm_per_deg)) < 1e-12:
            raise InputError(f"{model.source}: coupling.beta0_mm_per_deg is singular, expected "
                             "an invertible 4x4 matrix")
        if yaw_deg is not None and not model.has_twist:
            raise InputError(f"--yaw {yaw_deg:g}: {model.source} has no [twist] section, so "
                             "its platform yaw is always 0; expected a model fitted with the "
                             "twist law (hsa fit), or no --yaw")
        sol = solve_pointing(alpha_deg, phi_deg, height_mm, model, rig.theta_min_deg,
                             rig.theta_max_deg, yaw_deg)
        from hsa_cli.cli.predict import extrapolation_notice
        from hsa_cli.prediction import extrapolating

        extrap = extrapolating(sol.theta_deg[None, :], model)
        notice = extrapolation_notice(model, extrap)
        if notice:
            err_console.print(f"[yellow]{escape(notice)}[/yellow]", soft_wrap=True)
        residual = {"pointing_deg": sol.pointing_error_deg, "height_mm": sol.height_error_mm}
        if sol.yaw_error_deg is not None:
            residual["yaw_deg"] = sol.yaw_error_deg
        if as_json:
            print_json({
                "theta_deg": sol.theta_deg.tolist(),
                "alpha_deg": sol.alpha_deg,
                "phi_deg": sol.phi_deg,
                "yaw_deg": sol.yaw_deg,
                "position_mm": sol.position_mm.tolist(),
                "reachable": bool(sol.reachable),
                "residual": residual,
                "height_range_mm": list(sol.height_range_mm) if sol.height_range_mm else None,
                "margin_deg": sol.margin_deg,
                "kinematics": sol.kinematics,
                "extrapolating": bool(extrap[0]),
            })
            if not sol.reachable:
                raise typer.Exit(UNREACHABLE_EXIT)
            return
        t = Table(title=f"Servo angles for alpha {alpha_deg:g} deg, phi {phi_deg:g} deg"
                  + (f", height {height_mm:g} mm" if height_mm is not None else "")
                  + (f", yaw {yaw_deg:g} deg" if yaw_deg is not None else "")
                  + f" ({escape(str(model.source))}; "
                  + ("twist-aware" if sol.kinematics == "twist" else "paper kinematics") + ")")
        for n in HSA_NAMES:
            t.add_column(f"theta_{n} (deg)", justify="right")
        t.add_row(*[f"{v:.2f}" for v in sol.theta_deg])
        console.print(t)
        x, y, z = sol.position_mm
        console.print(f"achieved: alpha {sol.alpha_deg:.3f} deg, phi {sol.phi_deg:.3f} deg, "
                      f"yaw {sol.yaw_deg:.3f} deg, position ({x:.2f}, {y:.2f}, {z:.2f}) mm")
        if sol.height_range_mm:
            lo, hi = sol.height_range_mm
            console.print(f"reachable heights for this pointing: {lo:.2f} .. {hi:.2f} mm; "
                          f"smallest servo margin {sol.margin_deg:.1f} deg")
        if sol.kinematics == "twist":
            console.print(f"smallest servo margin {sol.margin_deg:.1f} deg")
        if sol.reachable:
            console.print("[green]reachable[/green]: residual "
                          f"{residual['pointing_deg']:.2e} deg, {residual['height_mm']:.2e} mm"
                          + (f", yaw {residual['yaw_deg']:.2e} deg" if "yaw_deg" in residual
                             else ""))
        else:
            console.print("[yellow]not reachable[/yellow]: closest reachable pointing is off by "
                          f"{residual['pointing_deg']:.3f} deg"
                          + (f", height by {residual['height_mm']:.2f} mm"
                             if height_mm is not None else "")
                          + (f", yaw by {residual['yaw_deg']:.3f} deg"
                             if "yaw_deg" in residual else "")
                          + f" (exit status {UNREACHABLE_EXIT})")
            raise typer.Exit(UNREACHABLE_EXIT)
