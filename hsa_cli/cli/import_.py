"""``hsa import csv FILE.csv -o REC.mcap``: the samples table (DESIGN.md) as a recording;
``hsa import motive TAKE.csv -o REC.mcap``: OptiTrack Motive's own CSV export (docs/motive.md).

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
from typing import Annotated, Any

import typer

from hsa_cli.cli.common import (
    ConfigOpt,
    ForceOpt,
    JsonOpt,
    TfOpt,
    check_not_an_input,
    console,
    print_json,
)

import_app = typer.Typer(
    name="import",
    help="Import data from another format (`hsa import csv FILE.csv -o REC.mcap`, "
    "`hsa import motive TAKE.csv -o REC.mcap`).",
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
    from hsa_cli.errors import RecordingError
    from hsa_cli.files import check_new_output
    from hsa_cli.model import load_rig
    from hsa_cli.recording.csv_table import import_samples_csv
    from hsa_cli.recording.motive_csv import is_motive_csv

    label = f"--out {out}"
    check_not_an_input(out, {"CSV file": csv_file, "--config": config}, label)
    check_new_output(out, force=force, label=label)  # before reading the CSV
    if is_motive_csv(csv_file, "a samples-table CSV"):
        raise RecordingError(
            f"{csv_file}: a Motive CSV export, not a samples table "
            f"(use `hsa import motive {csv_file} -o {out}`)"
        )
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


@import_app.command("motive")
def import_motive(
    take_csv: Annotated[
        Path,
        typer.Argument(
            help="Motive CSV export (File > Export Tracking Data, CSV, header on, rigid "
            "bodies, Rotation Type Quaternion; Format Version 1.2x).",
            show_default=False,
        ),
    ],
    out: Annotated[
        Path, typer.Option("--out", "-o", help="Recording (.mcap) to write.", show_default=False)
    ],
    bodies: Annotated[
        str | None,
        typer.Option(
            "--bodies",
            metavar="NAME=NEW,...",
            help="Rename rigid bodies: 'MOTIVE_NAME=base,OTHER=platform' (others keep "
            "their Motive names).",
            show_default=False,
        ),
    ] = None,
    utc_offset: Annotated[
        str | None,
        typer.Option(
            "--utc-offset",
            metavar="+HH:MM",
            help="Time zone the Capture Start Time was written in (Motive writes local "
            "time without a zone): +01:00, -05:00, Z, or local (default: this computer's "
            "zone).",
            show_default=False,
        ),
    ] = None,
    start: Annotated[
        str | None,
        typer.Option(
            "--start",
            metavar="TIME",
            help="Time of the take's first frame instead of its Capture Start Time: ISO "
            "8601 (2026-12-17T14:41:07.5+01:00; without a zone, --utc-offset applies) or "
            "epoch seconds.",
            show_default=False,
        ),
    ] = None,
    servo: Annotated[
        Path | None,
        typer.Option(
            "--servo",
            metavar="REC.mcap",
            help="hsa recording whose servo angles (/servo/state, /servo/targets) to add, "
            "e.g. from hsa play or hsa log --port during the take: the result is a run "
            "hsa evaluate takes.",
            show_default=False,
        ),
    ] = None,
    tf: TfOpt = True,
    config: ConfigOpt = None,
    force: ForceOpt = False,
    json_out: JsonOpt = False,
) -> None:
    """Convert a Motive take's CSV export (rigid bodies) into a recording."""
    from hsa_cli.cli.common import err_console
    from hsa_cli.files import check_new_output
    from hsa_cli.model import load_rig
    from hsa_cli.recording.motive_csv import (
        offset_used,
        parse_body_map,
        parse_utc_offset,
        read_motive_csv,
        rename_bodies,
        servo_overlap,
        start_epoch_s,
        write_motive_recording,
    )

    label = f"--out {out}"
    check_not_an_input(
        out, {"Motive take": take_csv, "--servo log": servo, "--config": config}, label
    )
    check_new_output(out, force=force, label=label)  # before reading the take
    mapping = parse_body_map(bodies)
    parse_utc_offset(utc_offset)  # a bad option fails before the file is read
    rig = load_rig(config)
    take = read_motive_csv(take_csv)
    named = rename_bodies(take, mapping)
    start_s, start_utc = start_epoch_s(take, start=start, utc_offset=utc_offset)
    servo_state = servo_targets = None
    extra: dict[str, str] = {}
    if servo is not None:
        servo_state, servo_targets, extra = _servo_log(servo, take, start_s, servo_overlap)
    if take.ignored:
        cols = ", ".join(f"{n} {kind}" for kind, n in take.ignored.items())
        err_console.print(
            f"note: left out {sum(take.ignored.values())} column(s) that are not rigid-body "
            f"poses ({cols})",
            highlight=False,
            markup=False,
            soft_wrap=True,
        )
    claimed = take.exported_frames
    if claimed is not None and claimed != len(take):
        err_console.print(
            f"note: {take_csv} has {len(take)} frame rows but its header says Total Exported "
            f"Frames {claimed} "
            + ("(a file cut short?)" if len(take) < claimed else "(rows added after the export?)"),
            highlight=False,
            markup=False,
            soft_wrap=True,
        )
    command = f"hsa import motive {take_csv} -o {out}" + (f" --bodies {bodies}" if bodies else "")
    rep = write_motive_recording(
        take,
        out,
        bodies=named,
        start_s=start_s,
        start_utc=start_utc,
        rig=rig,
        command=command,
        utc_offset=utc_offset,
        utc_offset_note=offset_used(take, start, utc_offset),
        servo=servo_state,
        servo_targets=servo_targets,
        servo_source=str(servo) if servo is not None else None,
        extra_metadata=extra,
        tf=tf,
        force=force,
        label=label,
    )
    missing = [b for b in (rig.base_body, rig.platform_body) if b not in named]
    result = {
        "input": str(take_csv),
        "output": str(out),
        "take_name": take.take_name,
        "format_version": take.format_version,
        "length_units": take.length_units,
        "frames": rep.frames,
        "start_utc": rep.start_utc,
        "utc_offset": rep.utc_offset,
        "bodies": rep.bodies,
        "untracked": rep.untracked,
        "ignored_columns": rep.ignored,
        "rig_bodies_missing": missing,
        "servo_states": 0 if servo_state is None else len(servo_state),
    }
    if json_out:
        print_json(result)
        return
    names = ", ".join(
        f"{new}"
        + (f" (Motive {old!r})" if new != old else "")
        + f": {rep.untracked[new]} untracked"
        for new, old in rep.bodies.items()
    )
    console.print(
        f"wrote {out}: {rep.frames} frames from {start_utc}; bodies {names}",
        highlight=False,
        markup=False,
        soft_wrap=True,
    )
    if missing:
        err_console.print(
            f"note: no body named {' or '.join(repr(m) for m in missing)} (the rig's base/"
            "platform): map them with --bodies MOTIVE_NAME=base,... for hsa export csv and "
            "hsa evaluate",
            highlight=False,
            markup=False,
            soft_wrap=True,
        )


def _servo_log(path: Path, take: Any, start_s: float, overlap: Any) -> tuple[Any, Any, dict]:
    """The servo states and targets of an hsa recording, checked to overlap the take."""
    from datetime import UTC, datetime

    from hsa_cli.errors import RecordingError
    from hsa_cli.recording import read_recording

    with read_recording(path) as rec:
        state, targets = rec.servo_state, rec.servo_targets
        speed = rec.metadata.get("speed_rpm")
    if len(state) == 0:
        raise RecordingError(
            f"--servo {path}: no servo angles (/servo/state); expected a recording of hsa "
            "play, or hsa log with --port"
        )
    t0, t1 = start_s + float(take.time_s[0]), start_s + float(take.time_s[-1])
    if overlap(t0, t1, state.time_s) <= 0.0:

        def iso(t: float) -> str:
            return datetime.fromtimestamp(t, UTC).isoformat(timespec="seconds")

        raise RecordingError(
            f"--servo {path}: its servo angles ({iso(state.time_s[0])} to "
            f"{iso(state.time_s[-1])}) do not overlap the take ({iso(t0)} to {iso(t1)}); "
            "expected the log of the same run (check --utc-offset, or give --start)"
        )
    return state, targets, ({"speed_rpm": speed} if speed else {})


def register(app: typer.Typer) -> None:
    app.add_typer(import_app, name="import")
