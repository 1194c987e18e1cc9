"""``hsa import csv FILE.csv -o REC.mcap``: the samples table (DESIGN.md) as a recording.

This is how data from other tools comes in. Each row becomes one mocap frame (base and
platform bodies named by the rig), one servo state (pulses from the rig's calibration);
rows sharing a ``state`` index become one hsa.SweepState, so `hsa fit` and `hsa evaluate`
take the result like a sweep. CSV in mm, recording in SI. Cells are checked and bounded
(one-line errors naming the line and column); an existing output is refused without
``--force``; the recording is written to a temp file in the target folder and renamed
into place (whole or nothing; a full disk is exit 1 and leaves nothing).
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from hsa_cli.cli.common import ConfigOpt, ForceOpt, JsonOpt, console, print_json

import_app = typer.Typer(
    name="import",
    help="Import data from another format (`hsa import csv FILE.csv -o REC.mcap`).",
    no_args_is_help=True,
    add_completion=False,
)


@import_app.command("csv")
def import_csv(
    csv_file: Annotated[
        Path,
        typer.Argument(
            help="Samples-table CSV (header: time_s, "
            "theta_A_deg..theta_D_deg, base_x_mm.."
            "platform_qw [,state][,speed_rpm]).",
            show_default=False,
        ),
    ],
    out: Annotated[
        Path, typer.Option("--out", "-o", help="Recording (.mcap) to write.", show_default=False)
    ],
    config: ConfigOpt = None,
    force: ForceOpt = False,
    json_out: JsonOpt = False,
) -> None:
    """Convert a samples-table CSV into a recording (rows with a state -> sweep states)."""
    from hsa_cli.files import check_new_output
    from hsa_cli.model import load_rig
    from hsa_cli.recording.csv_table import import_samples_csv

    label = f"--out {out}"
    check_new_output(out, force=force, label=label)  # before reading the CSV
    rig = load_rig(config)
    rep = import_samples_csv(
        csv_file, out, rig, command=f"hsa import csv {csv_file} -o {out}", force=force, label=label
    )
    result = {
        "input": str(csv_file),
        "output": str(out),
        "rows": rep.rows,
        "sweep_states": rep.states,
        "columns": list(rep.columns),
        "base_body": rig.base_body,
        "platform_body": rig.platform_body,
    }
    if json_out:
        print_json(result)
    else:
        console.print(
            f"wrote {out}: {rep.rows} samples"
            + (f", {rep.states} sweep states" if rep.states else "")
            + f" (bodies {rig.base_body}/{rig.platform_body})"
        )


def register(app: typer.Typer) -> None:
    app.add_typer(import_app, name="import")
