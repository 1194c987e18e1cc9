"""`hsa predict`: forward kinematics of the model for four servo angles or a CSV of them.

The model file decides the kinematics (``prediction.model_pose``): the paper's, or the
twist-aware one when the file has a ``[twist]`` section or rigid ends; the platform's yaw
is printed either way (0 without a twist law). Angles outside the range the model was
fitted on (its ``[range]``) are flagged: an ``extrapolating`` column / field and a one-line
notice on stderr.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import numpy as np
import typer

from hsa_cli.cli import common  # its consoles are looked up when printing, not at import
from hsa_cli.cli.common import ConfigOpt, ForceOpt, JsonOpt, ModelOpt, print_json
from hsa_cli.errors import InputError
from hsa_cli.files import check_new_output
from hsa_cli.kinematics import PoseEstimate
from hsa_cli.model import HSA_NAMES, Model, load_model, load_rig
from hsa_cli.prediction import (
    OUTPUT_COLUMNS,
    check_angles,
    extrapolation_notice,
    prediction_json,
    prediction_rows,
    read_theta_csv,
    write_prediction_csv,
)


def render(theta_deg: np.ndarray, pr: PoseEstimate, model: Model, extrap: np.ndarray) -> None:
    # text_table, not rich: predict is called once per sample from scripts, and rich's
    # import and first render cost ~0.3x of `import numpy` (bench/bench_startup.py).
    from hsa_cli.cli.text_table import print_table

    kind = "twist-aware" if model.has_twist or model.rigid_end_mm else "paper kinematics"
    print_table(
        [("quantity", "left")] + [(name, "right") for name in HSA_NAMES],
        [
            ["theta (deg)", *[f"{v:.2f}" for v in np.asarray(theta_deg)[0]]],
            ["length (mm)", *[f"{v:.3f}" for v in pr.lengths_mm[0]]],
        ],
        title=f"Prediction ({model.source}; {kind})",
    )
    x, y, z = pr.position_mm[0]
    in_range = (
        "unknown (no [range])"
        if not model.has_range
        else ("no: extrapolating" if extrap[0] else "yes")
    )
    print_table(
        [("quantity", "left"), ("value", "right")],
        [
            ["curvature kappa (1/mm)", f"{pr.kappa_per_mm[0]:.6f}"],
            ["bending direction phi (deg)", f"{np.rad2deg(pr.phi_rad[0]):.2f}"],
            ["arc length s (mm)", f"{pr.s_mm[0]:.3f}"],
            ["position x, y, z (mm)", f"{x:.3f}, {y:.3f}, {z:.3f}"],
            ["bending angle alpha (deg)", f"{np.rad2deg(pr.alpha_rad[0]):.3f}"],
            ["yaw about the normal (deg)", f"{np.rad2deg(pr.yaw_rad[0]):.3f}"],
            ["within the fitted range", in_range],
        ],
        title="Arc and platform pose (frame B)",
    )


def register(app: typer.Typer) -> None:
    @app.command("predict")
    def predict_cmd(
        theta: Annotated[
            list[float] | None,
            typer.Argument(
                metavar="THETA_A THETA_B THETA_C THETA_D",
                help="Servo angles of HSAs A, B, C, D in degrees.",
                show_default=False,
            ),
        ] = None,
        model_path: ModelOpt = None,
        config: ConfigOpt = None,
        input_csv: Annotated[
            Path | None,
            typer.Option(
                "--input",
                "-i",
                help="CSV with columns theta_A_deg..theta_D_deg: predict every row.",
                show_default=False,
            ),
        ] = None,
        output_csv: Annotated[
            Path | None,
            typer.Option(
                "--out",
                "-o",
                help="Write the predictions to this CSV (whole or "
                "not at all; an existing file is kept unless --force).",
                show_default=False,
            ),
        ] = None,
        force: ForceOpt = False,
        as_json: JsonOpt = False,
    ) -> None:
        """Forward kinematics: HSA lengths, arc (kappa, phi, s), platform position and alpha."""
        if output_csv is not None:  # refuse before the work
            check_new_output(output_csv, force=force, label=f"--out {output_csv}")
        model = load_model(model_path)
        rig = load_rig(config)
        if input_csv is not None:
            if theta:
                raise InputError("give either four angles or --input FILE.csv, not both")
            angles = read_theta_csv(input_csv)
            check_angles(
                angles, rig.theta_min_deg, rig.theta_max_deg, lambda i: f"{input_csv}: row {i + 2}"
            )
        else:
            if not theta or len(theta) != 4:
                n = len(theta or [])
                raise InputError(
                    f"expected 4 servo angles THETA_A THETA_B THETA_C THETA_D in degrees, got {n}"
                )
            angles = np.array([theta])
            check_angles(angles, rig.theta_min_deg, rig.theta_max_deg, "argument")
        from hsa_cli.prediction import extrapolating, model_pose

        pr = model_pose(angles, model, rotation=False)
        extrap = extrapolating(angles, model)
        if output_csv is not None:
            write_prediction_csv(
                output_csv, OUTPUT_COLUMNS, prediction_rows(angles, pr, extrap), force=force
            )
        notice = extrapolation_notice(model, extrap)
        if notice:
            from rich.markup import escape

            common.err_console.print(f"[yellow]{escape(notice)}[/yellow]", soft_wrap=True)
        if as_json:
            if len(angles) == 1:
                print_json(prediction_json(angles, pr, extrap))
            else:
                print_json(
                    {
                        "predictions": [
                            prediction_json(angles, pr, extrap, i) for i in range(len(angles))
                        ]
                    }
                )
        elif len(angles) == 1:
            render(angles, pr, model, extrap)
        else:
            # plain echo: a model path may hold "[...]", which rich would read as markup
            typer.echo(
                f"predicted {len(angles)} samples with {model.source}"
                + (f" -> {output_csv}" if output_csv else "")
            )
