"""``hsa export csv`` (the samples table) and ``hsa export ros2`` (a rosbag2-profile MCAP).

``hsa export csv REC.mcap -o FILE.csv``: a recording as the samples table (DESIGN.md).

One row per platform sample that has a base sample at the same time, both tracked, and
lies inside the servo time range; servo angles linearly interpolated to the sample time.
mm and quaternions x y z w; ``time_s`` in epoch seconds. ``state`` is added for sweep
recordings (rows inside a settled state's window), ``speed_rpm`` when servo targets carry
a speed. Theta cells are empty where there is no servo angle (servo off, or a recording
without servos). An existing output is refused without ``--force``; the CSV is written to
a temp file in the target folder and renamed into place (whole or nothing). The rig (its body
names) is chosen as in ``hsa evaluate`` (:func:`hsa_cli.rig_choice.rig_for_recording`). See
docs/recording-format.md.

``hsa export ros2 REC.mcap -o OUT.mcap``: the poses as geometry_msgs/msg/PoseStamped per
body, /tf, a Z-up /tf_static and the servo angles as sensor_msgs/msg/JointState, in CDR
(:mod:`hsa_cli.recording.ros2`, the optional extra ``hsa[ros2]``). See docs/ros2.md.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from hsa_cli.cli.common import (
    ConfigOpt,
    ForceOpt,
    JsonOpt,
    check_not_an_input,
    console,
    print_json,
)

export_app = typer.Typer(
    name="export",
    help="Export a recording to another format (`hsa export csv REC.mcap -o FILE.csv`, "
    "`hsa export ros2 REC.mcap -o OUT.mcap`).",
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
    check_not_an_input(out, {"recording": recording, "--config": config}, label)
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


@export_app.command("ros2")
def export_ros2(
    recording: Annotated[
        Path, typer.Argument(help="Recording (.mcap) to export.", show_default=False)
    ],
    out: Annotated[
        Path,
        typer.Option(
            "--out",
            "-o",
            help="MCAP file to write (rosbag2 profile: ROS 2 message types, CDR).",
            show_default=False,
        ),
    ],
    up_axis: Annotated[
        str | None,
        typer.Option(
            "--up-axis",
            metavar="y|z",
            help="The recording's up axis, for the Z-up /tf_static transform world_zup -> "
            "world (default: the recording's metadata up_axis, else 'y', Motive's default).",
            show_default=False,
        ),
    ] = None,
    force: ForceOpt = False,
    json_out: JsonOpt = False,
) -> None:
    """Write a rosbag2 MCAP: PoseStamped per body, /tf, /tf_static (Z-up), JointState.

    Poses on /mocap/<body>/pose (frame world), every tracked body per frame on /tf.

    /tf_static: world_zup -> world, so Z-up viewers show the platform upright.

    Servo angles on /servo/joint_states (A B C D, rad). Untracked samples are left out.

    Needs the optional extra: pip install 'hsa\\[ros2]' (docs/ros2.md).
    """
    from hsa_cli.files import check_new_output
    from hsa_cli.recording import read_recording
    from hsa_cli.recording.ros2 import export_ros2 as write_ros2
    from hsa_cli.recording.ros2 import require_ros2_writer, up_axis_for

    label = f"--out {out}"
    require_ros2_writer()  # the extra, the output, then the (long) read
    check_not_an_input(out, {"recording": recording}, label)
    check_new_output(out, force=force, label=label)
    rec = read_recording(recording)
    up_axis_for(rec, up_axis)  # a bad --up-axis or metadata value before any work
    rep = write_ros2(rec, out, up_axis=up_axis, force=force, label=label)
    result = {
        "input": str(recording),
        "output": str(out),
        "messages": rep.messages,
        "topics": rep.topics,
        "poses": rep.poses,
        "pose_topics": rep.pose_topics,
        "left_out": {
            "untracked": rep.untracked,
            "servo_without_angle": rep.servo_left_out,
            "joints_without_angle": rep.servo_off_joints,
        },
        "tf": rep.tf,
        "joint_states": rep.joint_states,
        "up_axis": rep.up_axis,
        "up_axis_from": rep.up_axis_source,
        "recovered": rec.recovered is not None,
    }
    if json_out:
        print_json(result)
        return
    console.print(f"wrote {rep.messages} messages to {out} (rosbag2 MCAP, CDR)")
    for body, n in rep.poses.items():
        topic = rep.pose_topics[body]
        console.print(f"  {topic}: {n} poses ({rep.untracked[body]} untracked left out)")
    console.print(f"  /tf: {rep.tf} frames; /servo/joint_states: {rep.joint_states}")
    console.print(
        f"  /tf_static: world_zup -> world, {rep.rotation_text}; up axis {rep.up_axis} "
        f"from {rep.up_axis_source}"
    )
    servo = [
        f"{n} {what}"
        for n, what in (
            (rep.servo_left_out, "servo samples without any angle"),
            (rep.servo_off_joints, "angles of servos that were off"),
        )
        if n
    ]
    if servo:
        console.print("left out: " + ", ".join(servo))
    if rec.recovered is not None:
        console.print(f"note: input was not finished ({rec.recovered.describe()})")


def register(app: typer.Typer) -> None:
    app.add_typer(export_app, name="export")
