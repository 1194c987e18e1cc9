"""`hsa export ros2 REC.mcap -o OUT.mcap`: the command, its output policy and its errors."""

from __future__ import annotations

import inspect
import json
import sys

import numpy as np
from rosbags.highlevel import AnyReader
from typer.testing import CliRunner

from hsa_cli.cli.app import COMMANDS, app, load_command
from hsa_cli.recording import read_recording
from tests.conftest import REPO
from tests.recording.kinds import make_kind
from tests.recording.test_ros2 import check_against_source

runner = CliRunner()


def test_export_ros2_json_summary_and_file(tmp_path):
    src = make_kind("log_servos", tmp_path / "r.mcap", n=120)
    out = tmp_path / "out.mcap"
    res = runner.invoke(app, ["export", "ros2", str(src), "-o", str(out), "--json"])
    assert res.exit_code == 0, res.output
    r = json.loads(res.stdout)
    counts = check_against_source(src, out)
    assert r["messages"] == sum(counts.values())
    assert r["topics"] == {
        "/tf_static": "tf2_msgs/msg/TFMessage",
        "/mocap/base/pose": "geometry_msgs/msg/PoseStamped",
        "/mocap/platform/pose": "geometry_msgs/msg/PoseStamped",
        "/mocap/tool/pose": "geometry_msgs/msg/PoseStamped",
        "/tf": "tf2_msgs/msg/TFMessage",
        "/servo/joint_states": "sensor_msgs/msg/JointState",
    }
    assert r["poses"]["platform"] == counts["/mocap/platform/pose"]
    assert r["poses"]["platform"] + r["left_out"]["untracked"]["platform"] == 120
    assert r["joint_states"] == counts["/servo/joint_states"] and r["tf"] == counts["/tf"]
    assert r["up_axis"] == "y" and not r["recovered"]


def test_export_ros2_text_summary(tmp_path):
    src = REPO / "recordings" / "plays" / "composite_15rpm.mcap"
    out = tmp_path / "c.mcap"
    res = runner.invoke(app, ["export", "ros2", str(src), "-o", str(out)])
    assert res.exit_code == 0, res.output
    text = " ".join(res.stdout.split())  # rich wraps long lines
    assert f"to {out} (rosbag2 MCAP, CDR)" in text
    # the counts of the sample as it is (make_samples.sh regenerates it): tracked samples
    # per body, frames with a tracked body, servo samples with an angle
    with read_recording(src) as rec:
        ok = {b: np.asarray(rec.pose(b).tracking_valid, bool) for b in ("base", "platform")}
        frames = {int(f) for b in ok for f in np.asarray(rec.pose(b).frame_number)[ok[b]]}
        theta = np.asarray(rec.servo_state.theta_deg, float)
        servo = int(np.isfinite(theta).any(axis=1).sum())
    for b, good in ok.items():
        n_ok, n_bad = int(good.sum()), int((~good).sum())
        assert f"/mocap/{b}/pose: {n_ok} poses ({n_bad} untracked left out)" in text
    assert f"/tf: {len(frames)} frames; /servo/joint_states: {servo}" in text
    assert "world_zup -> world, +90 deg about x (Y-up world)" in text
    with AnyReader([out]) as reader:
        counts = {c.topic: c.msgcount for c in reader.connections}
    assert counts["/mocap/base/pose"] == int(ok["base"].sum())


def test_up_axis_option(tmp_path):
    src = make_kind("play", tmp_path / "r.mcap", n=20)
    out = tmp_path / "z.mcap"
    res = runner.invoke(
        app, ["export", "ros2", str(src), "-o", str(out), "--up-axis", "z", "--json"]
    )
    assert res.exit_code == 0, res.output
    assert json.loads(res.stdout)["up_axis_from"] == "--up-axis"
    check_against_source(src, out, up_axis="z")
    res = runner.invoke(
        app, ["export", "ros2", str(src), "-o", str(tmp_path / "x.mcap"), "--up-axis", "x"]
    )
    assert res.exit_code == 2
    assert res.stderr.strip() == "error: --up-axis 'x': expected one of y, z"
    assert not (tmp_path / "x.mcap").exists()


def test_existing_output_needs_force(tmp_path):
    src = make_kind("log_no_servos", tmp_path / "r.mcap", n=20)
    out = tmp_path / "o.mcap"
    out.write_bytes(b"keep me")
    res = runner.invoke(app, ["export", "ros2", str(src), "-o", str(out)])
    assert res.exit_code == 2
    assert res.stderr.strip() == f"error: --out {out}: {out} exists (use --force to replace it)"
    assert out.read_bytes() == b"keep me"
    res = runner.invoke(app, ["export", "ros2", str(src), "-o", str(out), "--force"])
    assert res.exit_code == 0, res.output
    check_against_source(src, out)


def test_bad_input_is_one_line(tmp_path):
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(b"PK\x03\x04 a zip file")
    for argv in (
        ["export", "ros2", str(bad), "-o", str(tmp_path / "o.mcap")],
        ["export", "ros2", str(tmp_path / "missing.mcap"), "-o", str(tmp_path / "o.mcap")],
        ["export", "ros2", str(bad), "-o", str(tmp_path / "no" / "dir" / "o.mcap")],
    ):
        res = runner.invoke(app, argv)
        assert res.exit_code == 2, res.output
        assert len(res.stderr.strip().splitlines()) == 1 and res.stderr.startswith("error: ")
        assert "Traceback" not in res.output
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bad.mcap"]


def test_without_the_extra_says_what_to_install(tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "mcap_ros2", None)
    monkeypatch.setitem(sys.modules, "mcap_ros2.writer", None)
    src = make_kind("log_servos", tmp_path / "r.mcap", n=10)
    res = runner.invoke(app, ["export", "ros2", str(src), "-o", str(tmp_path / "o.mcap")])
    assert res.exit_code == 1
    assert res.stderr.strip() == (
        "error: export ros2 needs mcap-ros2-support, which is not installed (install the "
        "optional extra: pip install 'hsa[ros2]')"
    )
    assert not (tmp_path / "o.mcap").exists()


def test_group_help_matches_the_listing():
    cmd = load_command("export")
    own = inspect.cleandoc(cmd.help or "").split("\n\n")[0]
    assert (
        own
        == COMMANDS["export"][1]
        == (
            "Export a recording to another format (`hsa export csv REC.mcap -o FILE.csv`, "
            "`hsa export ros2 REC.mcap -o OUT.mcap`)."
        )
    )
    res = runner.invoke(app, ["export", "ros2", "--help"], terminal_width=200)
    assert res.exit_code == 0
    assert "pip install 'hsa[ros2]'" in res.stdout and "--up-axis" in res.stdout


def test_crashed_recording_exports_what_it_holds(tmp_path):
    from hsa_cli.recording import read_recording
    from tests.recording.test_csv_table import make_recording

    data = make_recording(tmp_path / "r.mcap", n=2000).read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: int(len(data) * 0.6)])
    before = read_recording(cut)
    assert before.recovered is not None
    out = tmp_path / "o.mcap"
    res = runner.invoke(app, ["export", "ros2", str(cut), "-o", str(out)])
    assert res.exit_code == 0, res.output
    assert "note: input was not finished" in " ".join(res.stdout.split())
    with AnyReader([out]) as reader:
        counts = {c.topic: c.msgcount for c in reader.connections}
    tracked = int(before.pose("platform").tracking_valid.sum())
    assert counts["/mocap/platform/pose"] == tracked > 0


def test_exporting_a_ros2_bag_again_is_one_line(tmp_path):
    src = make_kind("log_servos", tmp_path / "r.mcap", n=10)
    bag = tmp_path / "bag.mcap"
    assert runner.invoke(app, ["export", "ros2", str(src), "-o", str(bag)]).exit_code == 0
    res = runner.invoke(app, ["export", "ros2", str(bag), "-o", str(tmp_path / "again.mcap")])
    assert res.exit_code == 2
    assert res.stderr.strip() == (
        f"error: {bag}: topic /mocap/base/pose is cdr-encoded; hsa reads JSON channels"
    )
    assert not (tmp_path / "again.mcap").exists()


def test_the_recording_is_never_the_output_even_with_force(tmp_path):
    """--force replaces an older output, never the recording being exported (export ros2
    and export csv alike)."""
    src = make_kind("log_no_servos", tmp_path / "r.mcap", n=20)
    before = src.read_bytes()
    for kind in ("ros2", "csv"):
        res = runner.invoke(app, ["export", kind, str(src), "-o", str(src), "--force"])
        assert res.exit_code == 2, res.output
        assert (
            res.stderr.strip() == f"error: --out {src}: is also the recording (expected a new path)"
        )
        assert src.read_bytes() == before
