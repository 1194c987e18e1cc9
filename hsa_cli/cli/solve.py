"""`hsa solve`: inverse kinematics, the servo angles that point the platform at (alpha, phi).

Exit status: 0 when the target (pointing, and --height if given) is reachable; 1 when it is
not: the closest reachable answer is still printed (and is the --json object), but a script
must not mistake it for the target; 2 for bad input.

A model file with a ``[twist]`` section (or rigid ends) is solved with its twist law: the
paper's pointing IK gives the starting angles (most servo margin) and, unless ``--yaw``
says otherwise, the yaw the law gives there; then ``solving.angles_from_pose_twist``
meets the platform centre of that pointing and height and that yaw exactly. Angles outside
the model's fitted range are flagged (``extrapolating`` and a one-line notice on stderr).
"""

from __future__ import annotations

import math
from typing import Annotated

import numpy as np
import typer
from rich.markup import escape
from rich.table import Table

from hsa_cli.cli.common import ConfigOpt, JsonOpt, ModelOpt, console, err_console, print_json
from hsa_cli.errors import InputError
from hsa_cli.model import HSA_NAMES, load_model, load_rig
from hsa_cli.solving import solve_pointing

# The run could not do what was asked (the README's exit-code table: 1 = rig/run failure).
UNREACHABLE_EXIT = 1


def register(app: typer.Typer) -> None:
    @app.command("solve")
    def solve_cmd(
        alpha_deg: Annotated[
            float,
            typer.Option(
                "--alpha",
                help="Wanted bending angle alpha: tilt of the "
                "platform normal from the base's z, degrees (0 <= alpha < 180).",
            ),
        ],
        phi_deg: Annotated[
            float,
            typer.Option(
                "--phi",
                help="Wanted bending direction phi about z, degrees "
                "(0 = towards the A-B midpoint, +45 = towards A).",
            ),
        ] = 0.0,
        height_mm: Annotated[
            float | None,
            typer.Option(
                "--height",
                help="Wanted height z of the platform centre, mm "
                "(default: the height with the most servo margin).",
                show_default=False,
            ),
        ] = None,
        yaw_deg: Annotated[
            float | None,
            typer.Option(
                "--yaw",
                help="Wanted yaw of the platform about its normal, degrees "
                "(only for a model with a [twist] section; default: the yaw its "
                "twist law gives at the angles with the most servo margin).",
                show_default=False,
            ),
        ] = None,
        model_path: ModelOpt = None,
        config: ConfigOpt = None,
        as_json: JsonOpt = False,
    ) -> None:
        """Inverse kinematics: four servo angles in range that point the platform.

        Exits 1 when the target is not reachable, after printing the closest reachable
        answer (also with --json).
        """
        for name, v in (
            ("--alpha", alpha_deg),
            ("--phi", phi_deg),
            ("--height", height_mm),
            ("--yaw", yaw_deg),
        ):
            if v is not None and not math.isfinite(v):
                raise InputError(f"{name} = {v}, expected a finite number")
        if not 0.0 <= alpha_deg < 180.0:
            raise InputError(f"--alpha = {alpha_deg:g}, expected 0 <= alpha < 180 degrees")
        if height_mm is not None and height_mm <= 0:
            raise InputError(f"--height = {height_mm:g}, expected a positive height in mm")
        model = load_model(model_path)
        rig = load_rig(config)
        if abs(np.linalg.det(model.beta0_mm_per_deg)) < 1e-12:
            raise InputError(
                f"{model.source}: coupling.beta0_mm_per_deg is singular, expected "
                "an invertible 4x4 matrix"
            )
        if yaw_deg is not None and not model.has_twist:
            raise InputError(
                f"--yaw {yaw_deg:g}: {model.source} has no [twist] section, so "
                "its platform yaw is always 0; expected a model fitted with the "
                "twist law (hsa fit), or no --yaw"
            )
        sol = solve_pointing(
            alpha_deg, phi_deg, height_mm, model, rig.theta_min_deg, rig.theta_max_deg, yaw_deg
        )
        from hsa_cli.prediction import extrapolating, extrapolation_notice

        extrap = extrapolating(sol.theta_deg[None, :], model)
        notice = extrapolation_notice(model, extrap)
        if notice:
            err_console.print(f"[yellow]{escape(notice)}[/yellow]", soft_wrap=True)
        residual = {"pointing_deg": sol.pointing_error_deg, "height_mm": sol.height_error_mm}
        if sol.yaw_error_deg is not None:
            residual["yaw_deg"] = sol.yaw_error_deg
        if as_json:
            print_json(
                {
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
                }
            )
            if not sol.reachable:
                raise typer.Exit(UNREACHABLE_EXIT)
            return
        t = Table(
            title=f"Servo angles for alpha {alpha_deg:g} deg, phi {phi_deg:g} deg"
            + (f", height {height_mm:g} mm" if height_mm is not None else "")
            + (f", yaw {yaw_deg:g} deg" if yaw_deg is not None else "")
            + f" ({escape(str(model.source))}; "
            + ("twist-aware" if sol.kinematics == "twist" else "paper kinematics")
            + ")"
        )
        for n in HSA_NAMES:
            t.add_column(f"theta_{n} (deg)", justify="right")
        t.add_row(*[f"{v:.2f}" for v in sol.theta_deg])
        console.print(t)
        x, y, z = sol.position_mm
        console.print(
            f"achieved: alpha {sol.alpha_deg:.3f} deg, phi {sol.phi_deg:.3f} deg, "
            f"yaw {sol.yaw_deg:.3f} deg, position ({x:.2f}, {y:.2f}, {z:.2f}) mm"
        )
        if sol.height_range_mm:
            lo, hi = sol.height_range_mm
            console.print(
                f"reachable heights for this pointing: {lo:.2f} .. {hi:.2f} mm; "
                f"smallest servo margin {sol.margin_deg:.1f} deg"
            )
        if sol.kinematics == "twist":
            console.print(f"smallest servo margin {sol.margin_deg:.1f} deg")
        if sol.reachable:
            console.print(
                "[green]reachable[/green]: residual "
                f"{residual['pointing_deg']:.2e} deg, {residual['height_mm']:.2e} mm"
                + (f", yaw {residual['yaw_deg']:.2e} deg" if "yaw_deg" in residual else "")
            )
        else:
            console.print(
                "[yellow]not reachable[/yellow]: closest reachable pointing is off by "
                f"{residual['pointing_deg']:.3f} deg"
                + (f", height by {residual['height_mm']:.2f} mm" if height_mm is not None else "")
                + (f", yaw by {residual['yaw_deg']:.3f} deg" if "yaw_deg" in residual else "")
                + f" (exit status {UNREACHABLE_EXIT})"
            )
            raise typer.Exit(UNREACHABLE_EXIT)
