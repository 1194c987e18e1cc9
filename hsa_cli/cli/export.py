"""``hsa export csv REC.mcap -o FILE.csv``: a recording as the samples table (DESIGN.md).

One row per platform sample that has a base sample at the same time, both tracked, and
lies inside the servo time range; servo angles linearly interpolated to the sample time.
mm and quaternions x y z w; ``time_s`` in epoch seconds. ``state`` is added for sweep
recordings (rows inside a settled state's window), ``speed_rpm`` when servo targets carry
a speed. Theta cells are empty where there is no servo angle (servo off, or a recording
without servos). An existing output is refused without ``--force``; the CSV is written to
a temp file in the target folder and renamed into place (whole or nothing). The rig (its body
names) is chosen as in ``hsa evaluate`` (:func:`hsa_cli.rig_choice.rig_for_recording`). See
docs/recording-format.md.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from hsa_cli.cli.common import ConfigOpt, ForceOpt, JsonOpt, console, print_json

export_app = typer.Typer(
    name="export",
    help="Export a recording to another format (`hsa export csv REC.mcap -o FILE.csv`).",
    no_args_is_help=True,
    add_completion=False,
)


@export_app.command("csv")
def export_csv(
    recording: Annotated[
        Path, typer.Argument(help="Recording (.mcap) to export.", show_default=False)
    ],
    out: Annotated[
        Path,
        typer.Option(
            "--out",
            "-o",
            help="CSV file to write (samples table: mm, quaternions, epoch seconds).",
            show_default=False,
        ),
    ],
    config: ConfigOpt = None,
    force: ForceOpt = False,
    json_out: JsonOpt = False,
) -> None:
    """Write the samples table: one row per mocap sample, servo angles interpolated to it."""
    from hsa_cli.files import check_new_output
    from hsa_cli.recording import read_recording
    from hsa_cli.recording.csv_table import export_samples_csv
    from hsa_cli.rig_choice import rig_for_recording

    label = f"--out {out}"
    check_new_output(out, force=force, label=label)  # before the (long) read
    rec = read_recording(recording)
    rig = rig_for_recording(rec, config)
    rep = export_samples_csv(rec, out, rig.base_body, rig.platform_body, force=force, label=label)
    left = {
        "outside_servo_range": rep.outside_servo_range,
        "not_tracked": rep.not_tracked,
        "unpaired": rep.unpaired,
    }
    result = {
        "input": str(recording),
        "output": str(out),
        "rows": rep.rows,
        "columns": list(rep.columns),
        "left_out": left,
        "base_body": rig.base_body,
        "platform_body": rig.platform_body,
        "recovered": rec.recovered is not None,
    }
    if json_out:
        print_json(result)
        return
    console.print(f"wrote {rep.rows} rows to {out} (bodies {rig.base_body}/{rig.platform_body})")
    if any(left.values()):
        console.print(
            f"left out: {left['outside_servo_range']} outside the servo time range, "
            f"{left['not_tracked']} not tracked, {left['unpaired']} without a "
            "base sample"
        )
    if rec.recovered is not None:
        console.print(f"note: input was not finished ({rec.recovered.describe()})")


def register(app: typer.Typer) -> None:
    app.add_typer(export_app, name="export")
