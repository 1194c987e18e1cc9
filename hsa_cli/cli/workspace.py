"""`hsa workspace`: the reachable alpha per bending direction and the height range.

The servo grid goes through the model file's own kinematics (``prediction.model_pose``:
twist-aware when the file has a ``[twist]`` section or rigid ends), so the yaw range is
reported too, and how many grid states lie outside the range the model was fitted on.
"""

from __future__ import annotations

from typing import Annotated

import typer
from rich.markup import escape
from rich.table import Table

from hsa_cli.cli.common import ConfigOpt, JsonOpt, ModelOpt, console, print_json
from hsa_cli.errors import InputError
from hsa_cli.evaluation import model_name
from hsa_cli.model import load_model, load_rig
from hsa_cli.prediction import workspace_table


def register(app: typer.Typer) -> None:
    @app.command("workspace")
    def workspace_cmd(
        model_path: ModelOpt = None,
        config: ConfigOpt = None,
        step_deg: Annotated[
            float,
            typer.Option(
                "--step", help="Servo grid step in degrees (each servo swept over the rig's range)."
            ),
        ] = 10.0,
        phi_bin_deg: Annotated[
            float, typer.Option("--phi-bin", help="Width of the bending-direction bins, deg.")
        ] = 15.0,
        as_json: JsonOpt = False,
    ) -> None:
        """Reachable bending angle per direction and height range, from the servo grid."""
        rig = load_rig(config)
        span = rig.theta_max_deg - rig.theta_min_deg
        if not 0 < step_deg <= span:
            raise InputError(f"--step = {step_deg:g}, expected 0 < step <= {span:g} degrees")
        if (span / step_deg + 1) ** 4 > 5e6:
            raise InputError(
                f"--step = {step_deg:g} makes more than 5 million states; expected "
                f"a step of at least {span / (5e6**0.25 - 1):.1f} degrees"
            )
        if not 0 < phi_bin_deg <= 360:
            raise InputError(f"--phi-bin = {phi_bin_deg:g}, expected 0 < width <= 360 degrees")
        model = load_model(model_path)
        ws = workspace_table(model, rig.theta_min_deg, rig.theta_max_deg, step_deg, phi_bin_deg)
        if as_json:
            print_json(ws)
            return
        t = Table(
            title=f"Workspace of {model.source} ({ws['n_states']} servo states, "
            f"{step_deg:g} deg grid)"
        )
        t.add_column("phi (deg)")
        t.add_column("alpha min (deg)", justify="right")
        t.add_column("alpha max (deg)", justify="right")
        t.add_column("states", justify="right")
        for b in ws["by_phi"]:
            fmt = lambda v: "-" if v is None else f"{v:.2f}"  # noqa: E731
            t.add_row(
                f"{b['phi_from_deg']:.0f} .. {b['phi_to_deg']:.0f}",
                fmt(b["alpha_min_deg"]),
                fmt(b["alpha_max_deg"]),
                str(b["n_states"]),
            )
        console.print(t)
        h = ws["height_mm"]
        console.print(
            f"height z: {h['min']:.2f} .. {h['max']:.2f} mm; largest alpha "
            f"{ws['alpha_max_deg']:.2f} deg; largest sideways offset "
            f"{ws['radial_mm_max']:.2f} mm"
        )
        y = ws["yaw_deg"]
        console.print(
            f"yaw about the normal: {y['min']:.2f} .. {y['max']:.2f} deg ("
            + ("twist-aware model" if ws["kinematics"] == "twist" else "paper kinematics: no yaw")
            + ")"
        )
        if ws["n_outside_fitted_range"]:
            console.print(
                f"[yellow]{ws['n_outside_fitted_range']} of {ws['n_states']} states "
                f"lie outside the range {escape(model_name(model))} was fitted on "
                "(extrapolating)[/yellow]"
            )
