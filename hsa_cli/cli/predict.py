"""`hsa predict`: forward kinematics of the model for four servo angles or a CSV of them.

The model file decides the kinematics (``prediction.model_pose``): the paper's, or the
twist-aware one when the file has a ``[twist]`` section or rigid ends; the platform's yaw
is printed either way (0 without a twist law). Angles outside the range the model was
fitted on (its ``[range]``) are flagged: an ``extrapolating`` column / field and a one-line
notice on stderr.
"""

from __future__ import annotations

import csv
import math
from collections.abc import Callable
from pathlib import Path
from typing import Annotated

import numpy as np
import typer
from rich.markup import escape
from rich.table import Table

from hsa_cli.cli.common import (
    ConfigOpt,
    ForceOpt,
    JsonOpt,
    ModelOpt,
    console,
    err_console,
    print_json,
)
from hsa_cli.errors import InputError
from hsa_cli.files import atomic_write, check_new_output
from hsa_cli.kinematics import PoseEstimate
from hsa_cli.model import HSA_NAMES, Model, load_model, load_rig

THETA_COLUMNS = [f"theta_{n}_deg" for n in HSA_NAMES]
OUTPUT_COLUMNS = THETA_COLUMNS + [f"length_{n}_mm" for n in HSA_NAMES] + [
    "kappa_per_mm", "phi_deg", "arc_length_mm", "x_mm", "y_mm", "z_mm", "alpha_deg",
    "yaw_deg", "extrapolating"]


def check_angles(theta_deg: np.ndarray, lo: float, hi: float,
                 where: str | Callable[[int], str]) -> None:
    """Refuse NaN/inf and angles outside the rig's servo range, naming the culprit."""
    theta = np.atleast_2d(theta_deg)
    for row_i, row in enumerate(theta):
        for name, value in zip(HSA_NAMES, row, strict=True):
            if not math.isfinite(value):
                raise InputError(f"{where(row_i) if callable(where) else where}: theta_{name} "
                                 f"= {value}, expected a finite angle in degrees")
            if not lo <= value <= hi:
                raise InputError(f"{where(row_i) if callable(where) else where}: theta_{name} "
                                 f"= {value:g} deg is outside the servo range {lo:g}..{hi:g} deg")


def read_theta_csv(path: Path) -> np.ndarray:
    """(N, 4) angles from a CSV with columns theta_A_deg..theta_D_deg (others ignored)."""
    try:
        with path.open(newline="", encoding="utf-8") as fh:
            reader = csv.DictReader(fh)
            header = reader.fieldnames or []
            missing = [c for c in THETA_COLUMNS if c not in header]
            if missing:
                raise InputError(f"{path}: missing column(s) {', '.join(missing)} (expected "
                                 f"{','.join(THETA_COLUMNS)})")
            rows = []
            for line_no, row in enumerate(reader, start=2):
                vals = []
                for c in THETA_COLUMNS:
                    cell = (row.get(c) or "").strip()
                    try:
                        v = float(cell)
                    except ValueError:
                        raise InputError(f"{path}: row {line_no}, column {c}: {cell!r} is not a "
                                         "number") from None
                    vals.append(v)
                rows.append(vals)
    except OSError as exc:
        raise InputError(f"{path}: cannot read ({exc.strerror})") from None
    if not rows:
        raise InputError(f"{path}: no data rows (expected one row of angles per sample)")
    return np.array(rows)


def prediction_rows(theta_deg: np.ndarray, pr: PoseEstimate, extrap: np.ndarray
                    ) -> np.ndarray:
    """(N, 20) table in OUTPUT_COLUMNS order (extrapolating as 1/0)."""
    return np.column_stack([theta_deg, pr.lengths_mm, pr.kappa_per_mm,
                            np.rad2deg(pr.phi_rad), pr.s_mm, pr.position_mm,
                            np.rad2deg(pr.alpha_rad), np.rad2deg(pr.yaw_rad),
                            np.asarray(extrap, dtype=float)])


def range_text(model: Model) -> str:
    """The model's fitted range in words (for the extrapolation notice)."""
    if not model.has_range:
        return "no fitted range"
    lo, hi = np.asarray(model.theta_min_deg), np.asarray(model.theta_max_deg)
    if np.all(lo == lo[0]) and np.all(hi == hi[0]):
        text = f"theta {lo[0]:g}..{hi[0]:g} deg"
    else:
        text = "theta " + ", ".join(f"{n} {a:g}..{b:g}" for n, a, b in
                                    zip(HSA_NAMES, lo, hi, strict=True)) + " deg"
    if model.tau_min_deg is not None and model.tau_max_deg is not None:
        text += f", tau {model.tau_min_deg:g}..{model.tau_max_deg:g} deg"
    return text


def extrapolation_notice(model: Model, extrap: np.ndarray) -> str | None:
    """One line saying how many samples lie outside the model's fitted range, or None."""
    k, n = int(np.count_nonzero(extrap)), int(np.size(extrap))
    if not k:
        return None
    what = "these angles are" if n == 1 else f"{k} of {n} samples are"
    return (f"extrapolating: {what} outside the range {model_label(model)} was fitted on "
            f"({range_text(model)}); expect larger errors there")


def model_label(model: Model) -> str:
    """The model's file name (its label when it has no file)."""
    from hsa_cli.evaluation import model_name

    return model_name(model)


def write_csv_atomic(path: Path, header: list[str], rows: np.ndarray,
                     force: bool = True) -> None:
    """Write a CSV whole or not at all (hsa_cli.files.atomic_write); an existing file is
    refused unless ``force``. Numbers as repr (round trip exact); the flag column
    ``extrapolating`` as 1/0."""
    flag = [name == "extrapolating" for name in header]
    with atomic_write(path, force=force, label=f"--out {path}", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(header)
        for row in rows:
            w.writerow([str(int(x)) if f else repr(float(x))
                        for x, f in zip(row, flag, strict=True)])


def prediction_json(theta_deg: np.ndarray, pr: PoseEstimate, extrap: np.ndarray,
                    i: int = 0) -> dict:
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


def render(theta_deg: np.ndarray, pr: PoseEstimate, model: Model, extrap: np.ndarray) -> None:
    kind = "twist-aware" if model.has_twist or model.rigid_end_mm else "paper kinematics"
    t = Table(title=f"Prediction ({model.source}; {kind})", show_header=True)
    t.add_column("quantity")
    t.add_column("A", justify="right")
    t.add_column("B", justify="right")
    t.add_column("C", justify="right")
    t.add_column("D", justify="right")
    t.add_row("theta (deg)", *[f"{v:.2f}" for v in np.asarray(theta_deg)[0]])
    t.add_row("length (mm)", *[f"{v:.3f}" for v in pr.lengths_mm[0]])
    console.print(t)
    a = Table(show_header=True, title="Arc and platform pose (frame B)")
    a.add_column("quantity")
    a.add_column("value", justify="right")
    a.add_row("curvature kappa (1/mm)", f"{pr.kappa_per_mm[0]:.6f}")
    a.add_row("bending direction phi (deg)", f"{np.rad2deg(pr.phi_rad[0]):.2f}")
    a.add_row("arc length s (mm)", f"{pr.s_mm[0]:.3f}")
    x, y, z = pr.position_mm[0]
    a.add_row("position x, y, z (mm)", f"{x:.3f}, {y:.3f}, {z:.3f}")
    a.add_row("bending angle alpha (deg)", f"{np.rad2deg(pr.alpha_rad[0]):.3f}")
    a.add_row("yaw about the normal (deg)", f"{np.rad2deg(pr.yaw_rad[0]):.3f}")
    a.add_row("within the fitted range", "unknown (no \\[range])" if not model.has_range
              else ("no: extrapolating" if extrap[0] else "yes"))
    console.print(a)


def register(app: typer.Typer) -> None:
    @app.command("predict")
    def predict_cmd(
        theta: Annotated[
            list[float] | None,
            typer.Argument(metavar="THETA_A THETA_B THETA_C THETA_D",
                           help="Servo angles of HSAs A, B, C, D in degrees.",
                           show_default=False),
        ] = None,
        model_path: ModelOpt = None,
        config: ConfigOpt = None,
        input_csv: Annotated[
            Path | None,
            typer.Option("--input", "-i", help="CSV with columns theta_A_deg..theta_D_deg: "
                         "predict every row.", show_default=False),
        ] = None,
        output_csv: Annotated[
            Path | None,
            typer.Option("--out", "-o", help="Write the predictions to this CSV (whole or "
                         "not at all; an existing file is kept unless --force).",
                         show_default=False),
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
            check_angles(angles, rig.theta_min_deg, rig.theta_max_deg,
                         lambda i: f"{input_csv}: row {i + 2}")
        else:
            if not theta or len(theta) != 4:
                n = len(theta or [])
                raise InputError(f"expected 4 servo angles THETA_A THETA_B THETA_C THETA_D in "
                                 f"degrees, got {n}")
            angles = np.array([theta])
            check_angles(angles, rig.theta_min_deg, rig.theta_max_deg, "argument")
        from hsa_cli.prediction import extrapolating, model_pose

        pr = model_pose(angles, model, rotation=False)
        extrap = extrapolating(angles, model)
        if output_csv is not None:
            write_csv_atomic(output_csv, OUTPUT_COLUMNS, prediction_rows(angles, pr, extrap),
                             force=force)
        notice = extrapolation_notice(model, extrap)
        if notice:
            err_console.print(f"[yellow]{escape(notice)}[/yellow]", soft_wrap=True)
        if as_json:
            if len(angles) == 1:
                print_json(prediction_json(angles, pr, extrap))
            else:
                print_json({"predictions": [prediction_json(angles, pr, extrap, i)
                                            for i in range(len(angles))]})
        elif len(angles) == 1:
            render(angles, pr, model, extrap)
        else:
            console.print(f"predicted {len(angles)} samples with {model.source}"
                          + (f" -> {output_csv}" if output_csv else ""))
