"""`hsa_cli.recording.ros2`: a recording as a rosbag2-profile MCAP, read back by rosbags.

The reference values come from the source file read with the `mcap` library's own reader
(log times and JSON bodies), not from hsa's reader; the export is read back with rosbags
(an independent ROS 2 bag reader), its message types built from the definitions embedded
in the file.
"""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader
from rosbags.highlevel import AnyReader
from rosbags.typesys import Stores, get_types_from_msg, get_typestore

from hsa_cli.clock import FastClock
from hsa_cli.errors import InputError, RecordingError
from hsa_cli.mocap import BodyPose, MocapFrame
from hsa_cli.recording import RecordingWriter, read_recording
from hsa_cli.recording.ros2 import (
    JOINT_STATE,
    MSGDEFS,
    POSE_STAMPED,
    TF_MESSAGE,
    Ros2ExtraMissing,
    export_ros2,
    ros_topic_names,
    up_axis_for,
    zup_rotation_xyzw,
)
from tests.conftest import REPO
from tests.recording.kinds import KINDS, make_kind

H = math.sqrt(0.5)


def source_json(path: Path) -> dict[str, list[tuple[int, dict]]]:
    """Per topic, (log_time ns, decoded JSON body) of every message, via the mcap reader."""
    out: dict[str, list[tuple[int, dict]]] = {}
    with open(path, "rb") as fh:
        for _schema, channel, message in make_reader(fh).iter_messages(log_time_order=True):
            if channel.message_encoding == "json":
                out.setdefault(channel.topic, []).append(
                    (message.log_time, json.loads(message.data))
                )
    return out


def read_bag(path: Path) -> tuple[dict[str, str], dict[str, list[tuple[int, object]]]]:
    """(topic -> type, topic -> [(log time ns, message)]) of a ROS 2 bag via rosbags, the
    types taken only from the file's own definitions (no default type store)."""
    types: dict[str, str] = {}
    msgs: dict[str, list[tuple[int, object]]] = {}
    with AnyReader([path]) as reader:
        for c in reader.connections:
            types[c.topic] = c.msgtype
        last = -1
        for conn, t_ns, raw in reader.messages():
            assert t_ns >= last  # log-time order
            last = t_ns
            msgs.setdefault(conn.topic, []).append((t_ns, reader.deserialize(raw, conn.msgtype)))
    return types, msgs


def stamp_ns(header) -> int:
    return header.stamp.sec * 1_000_000_000 + header.stamp.nanosec


def check_against_source(src: Path, out: Path, up_axis: str = "y") -> dict[str, int]:
    """Compare the bag ``out`` with the hsa recording ``src`` message by message; returns
    message counts per topic of the bag."""
    ref = source_json(src)
    types, msgs = read_bag(out)
    rec = read_recording(src)
    bodies = rec.bodies()
    topic = ros_topic_names(bodies)
    want_types = {"/tf_static": TF_MESSAGE}
    for b in bodies:
        want_types[topic[b]] = POSE_STAMPED
    # poses: every tracked sample with a finite pose, nothing else, values exact
    frames: dict[int, list[tuple[str, list[float], list[float]]]] = {}
    for b in bodies:
        valid = {t: m["valid"] for t, m in ref.get(f"/mocap/{b}/tracking", [])}
        want = []
        for t, m in ref[f"/mocap/{b}/pose"]:
            p, q = m["pose"]["position"], m["pose"]["orientation"]
            xyz = [p[k] for k in "xyz"]
            quat = [q[k] for k in "xyzw"]
            if not valid.get(t, True) or not all(
                v is not None and math.isfinite(v) for v in xyz + quat
            ):
                continue
            want.append((t, xyz, quat))
            frames.setdefault(t, []).append((b, xyz, quat))
        got = msgs.get(topic[b], [])
        assert len(got) == len(want), b
        for (t, xyz, quat), (gt, m) in zip(want, got, strict=True):
            assert gt == t and stamp_ns(m.header) == t
            assert m.header.frame_id == "world"
            pos, ori = m.pose.position, m.pose.orientation
            assert [pos.x, pos.y, pos.z] == xyz
            assert [ori.x, ori.y, ori.z, ori.w] == quat
        if not want:
            del want_types[topic[b]]
    # /tf: one message per frame with a tracked body, every tracked body in it
    if frames:
        want_types["/tf"] = TF_MESSAGE
        got_tf = msgs["/tf"]
        assert [t for t, _ in got_tf] == sorted(frames)
        for t, m in got_tf:
            want = sorted(frames[t])
            assert [tr.child_frame_id for tr in m.transforms] == [w[0] for w in want]
            for tr, (_b, xyz, quat) in zip(m.transforms, want, strict=True):
                assert tr.header.frame_id == "world" and stamp_ns(tr.header) == t
                v, r = tr.transform.translation, tr.transform.rotation
                assert [v.x, v.y, v.z] == xyz and [r.x, r.y, r.z, r.w] == quat
    # joint states: A B C D in rad, a servo without an angle left out of its message
    want_js = []
    for t, m in ref.get("/servo/state", []):
        theta = m["theta_deg"]
        names = [n for n, v in zip("ABCD", theta, strict=True) if v is not None]
        if names:
            want_js.append((t, names, [math.radians(v) for v in theta if v is not None]))
    if want_js:
        want_types["/servo/joint_states"] = JOINT_STATE
    got_js = msgs.get("/servo/joint_states", [])
    assert len(got_js) == len(want_js)
    for (t, names, rad), (gt, m) in zip(want_js, got_js, strict=True):
        assert gt == t and stamp_ns(m.header) == t
        assert list(m.name) == names
        np.testing.assert_allclose(m.position, rad, rtol=1e-15, atol=0)
        assert len(m.velocity) == 0 and len(m.effort) == 0
    # /tf_static: world_zup -> world at the first exported time
    assert types == want_types
    ((t_static, static),) = msgs["/tf_static"]
    assert t_static == min(t for ms in msgs.values() for t, _ in ms)
    (tr,) = static.transforms
    assert (tr.header.frame_id, tr.child_frame_id) == ("world_zup", "world")
    r, v = tr.transform.rotation, tr.transform.translation
    assert (v.x, v.y, v.z) == (0.0, 0.0, 0.0)
    assert (r.x, r.y, r.z, r.w) == pytest.approx(zup_rotation_xyzw(up_axis), abs=1e-15)
    return {t: len(ms) for t, ms in msgs.items()}


@pytest.mark.parametrize("kind", KINDS)
def test_every_kind_reads_back_with_rosbags(tmp_path, kind):
    src = make_kind(kind, tmp_path / f"{kind}.mcap")
    out = tmp_path / "out.mcap"
    rep = export_ros2(read_recording(src), out)
    counts = check_against_source(src, out)
    assert rep.messages == sum(counts.values())
    assert rep.poses == {b: counts.get(f"/mocap/{b}/pose", 0) for b in ("base", "platform", "tool")}
    # the fixture's untracked samples and its frame without a finite pose are left out
    assert rep.untracked["platform"] == 240 - rep.poses["platform"] > 0
    assert rep.untracked["base"] > 0 and rep.untracked["tool"] == 0
    if kind == "log_no_servos":
        assert rep.joint_states == 0 and "/servo/joint_states" not in counts
    else:
        # the first 20 servo samples have no angle at all; then C alone is off until 60
        assert rep.servo_left_out == 10 and rep.servo_off_joints == 20


@pytest.mark.parametrize("sample", ["plays/composite_15rpm.mcap", "sweep_sim.mcap"])
def test_committed_samples(tmp_path, sample):
    src = REPO / "recordings" / sample
    out = tmp_path / "out.mcap"
    rep = export_ros2(read_recording(src), out)
    counts = check_against_source(src, out)
    if sample.startswith("plays"):
        assert set(rep.poses) == {"base", "platform"} and counts["/tf"] > 2000
    else:  # a sweep with --log-frames none: servo angles and the static transform only
        assert rep.poses == {} and set(counts) == {"/tf_static", "/servo/joint_states"}
        with read_recording(src) as rec:  # the sample as make_samples.sh last made it
            theta = np.asarray(rec.servo_state.theta_deg, float)
        assert counts["/servo/joint_states"] == int(np.isfinite(theta).any(axis=1).sum()) > 0


def test_file_is_a_rosbag2_profile_mcap(tmp_path):
    src = make_kind("play", tmp_path / "p.mcap", n=40)
    out = tmp_path / "out.mcap"
    export_ros2(read_recording(src), out)
    with open(out, "rb") as fh:
        reader = make_reader(fh)
        header = reader.get_header()
        summary = reader.get_summary()
        meta = {m.name: m.metadata for m in reader.iter_metadata()}
        attached = {a.name: a.data for a in reader.iter_attachments()}
    assert header.profile == "ros2" and "mcap-ros2-support" in header.library
    assert {s.encoding for s in summary.schemas.values()} == {"ros2msg"}
    assert {c.message_encoding for c in summary.channels.values()} == {"cdr"}
    assert {s.name: s.data.decode() for s in summary.schemas.values()} == MSGDEFS
    assert meta["hsa_export"]["source"] == "p.mcap" and meta["hsa_export"]["up_axis"] == "y"
    assert meta["hsa_source"]["command"] == "test play"
    assert attached == {"rig.toml": read_recording(src).attachments["rig.toml"]}
    # mcap-ros2-support's own decoder (what Foxglove's Python tools use) reads it too
    from mcap_ros2.decoder import DecoderFactory

    with open(out, "rb") as fh:
        reader = make_reader(fh, decoder_factories=[DecoderFactory()])
        decoded = [(c.topic, m) for _s, c, _m, m in reader.iter_decoded_messages()]
    assert len(decoded) == sum(summary.statistics.channel_message_counts.values())
    _types, bag = read_bag(out)
    for topic, msgs in bag.items():  # the same messages as rosbags decodes
        mine = [m for t, m in decoded if t == topic]
        assert len(mine) == len(msgs), topic
        if topic.endswith("/pose"):
            p, q = mine[-1].pose.position, msgs[-1][1].pose.position
            assert (p.x, p.y, p.z) == (q.x, q.y, q.z)
            assert stamp_ns(mine[-1].header) == msgs[-1][0]


def test_definitions_are_the_ros2_types():
    """Each embedded definition (and every type it depends on) parses to exactly the
    fields of the ROS 2 distribution's own type."""
    store = get_typestore(Stores.ROS2_HUMBLE)
    for name, text in MSGDEFS.items():
        got = get_types_from_msg(text, name)
        assert name in got
        for typename, fields in got.items():
            assert fields == store.fielddefs[typename], typename


def test_deserialises_with_the_distribution_types(tmp_path):
    """The CDR bytes also decode with the ROS 2 distribution's types (not just the file's)."""
    src = make_kind("log_servos", tmp_path / "l.mcap", n=30)
    out = tmp_path / "out.mcap"
    export_ros2(read_recording(src), out)
    store = get_typestore(Stores.ROS2_HUMBLE)
    with AnyReader([out], default_typestore=store) as reader:
        n = 0
        for conn, _t, raw in reader.messages():
            msg = store.deserialize_cdr(raw, conn.msgtype)
            assert msg.__msgtype__ == conn.msgtype
            n += 1
    assert n > 30


def foreign_recording(path: Path, metadata: dict[str, str], n: int = 5) -> Path:
    """A small JSON recording written with the mcap library itself (not hsa's writer, so
    its metadata is exactly ``metadata``): body ``base`` moving up y, servo angles."""
    from mcap.writer import Writer

    t0 = 1_767_225_600 * 10**9
    with open(path, "wb") as fh:
        w = Writer(fh)
        w.start()
        w.add_metadata("hsa", metadata)
        pose = w.register_schema("foxglove.PoseInFrame", "jsonschema", b"{}")
        servo = w.register_schema("hsa.ServoState", "jsonschema", b"{}")
        cp = w.register_channel("/mocap/base/pose", "json", pose)
        cs = w.register_channel("/servo/state", "json", servo)
        for i in range(n):
            t = t0 + i * 10_000_000
            stamp = {"sec": t // 10**9, "nsec": t % 10**9}
            body = {
                "timestamp": stamp,
                "frame_id": "world",
                "pose": {
                    "position": {"x": 0.0, "y": 0.1 * i, "z": 0.0},
                    "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0},
                },
            }
            w.add_message(cp, t, json.dumps(body).encode(), t)
            state = {
                "timestamp": stamp,
                "theta_deg": [1.0 * i, 2.0, 3.0, 4.0],
                "pulse_us": [1500.0] * 4,
                "moving": False,
            }
            w.add_message(cs, t, json.dumps(state).encode(), t)
        w.finish()
    return path


def test_up_axis_from_metadata_and_override(tmp_path):
    src = foreign_recording(tmp_path / "z.mcap", {"up_axis": "z"})
    rec = read_recording(src)
    assert up_axis_for(rec, None) == ("z", "recording metadata")
    assert up_axis_for(rec, "Y") == ("y", "--up-axis")
    rep = export_ros2(rec, tmp_path / "a.mcap")
    assert rep.up_axis == "z" and rep.poses == {"base": 5} and rep.joint_states == 5
    check_against_source(src, tmp_path / "a.mcap", up_axis="z")
    rep = export_ros2(rec, tmp_path / "b.mcap", up_axis="y")
    assert rep.up_axis == "y" and rep.up_axis_source == "--up-axis"
    check_against_source(src, tmp_path / "b.mcap", up_axis="y")
    with pytest.raises(InputError, match=r"--up-axis 'x': expected one of y, z"):
        export_ros2(rec, tmp_path / "c.mcap", up_axis="x")
    assert not (tmp_path / "c.mcap").exists()


def test_default_up_axis_is_y_and_bad_metadata_is_named(tmp_path):
    plain = read_recording(foreign_recording(tmp_path / "p.mcap", {"recording_format": "2"}))
    assert up_axis_for(plain, None) == ("y", "default (Motive streams Y-up)")
    assert up_axis_for(read_recording(make_kind("play", tmp_path / "k.mcap", n=5)), None)[0] == "y"
    src = foreign_recording(tmp_path / "bad.mcap", {"up_axis": "x"})
    rec = read_recording(src)
    with pytest.raises(RecordingError, match=r"metadata up_axis = 'x', expected one of y, z"):
        export_ros2(rec, tmp_path / "o.mcap")
    assert not (tmp_path / "o.mcap").exists()
    export_ros2(rec, tmp_path / "o.mcap", up_axis="z")  # --up-axis overrides it
    check_against_source(src, tmp_path / "o.mcap", up_axis="z")


def test_rotation_makes_y_up_point_along_z():
    x, y, z, w = zup_rotation_xyzw("y")
    assert (x, y, z, w) == pytest.approx((H, 0.0, 0.0, H))
    # rotate the world's +y by q: (0, 1, 0) -> (0, 0, 1)
    v = np.array([0.0, 1.0, 0.0])
    u = np.array([x, y, z])
    rotated = v + 2 * w * np.cross(u, v) + 2 * np.cross(u, np.cross(u, v))
    np.testing.assert_allclose(rotated, [0.0, 0.0, 1.0], atol=1e-15)
    assert zup_rotation_xyzw("z") == (0.0, 0.0, 0.0, 1.0)


def test_without_the_extra(tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "mcap_ros2", None)
    monkeypatch.setitem(sys.modules, "mcap_ros2.writer", None)
    rec = read_recording(make_kind("log_servos", tmp_path / "l.mcap", n=10))
    with pytest.raises(Ros2ExtraMissing, match=r"pip install 'hsa\[ros2\]'") as err:
        export_ros2(rec, tmp_path / "o.mcap")
    assert err.value.exit_code == 1 and len(str(err.value).splitlines()) == 1
    assert not (tmp_path / "o.mcap").exists()


def test_existing_output_and_failure_leave_files_alone(tmp_path, monkeypatch):
    rec = read_recording(make_kind("log_servos", tmp_path / "l.mcap", n=40))
    out = tmp_path / "o.mcap"
    out.write_bytes(b"precious")
    with pytest.raises(InputError, match="exists"):
        export_ros2(rec, out)
    assert out.read_bytes() == b"precious"

    from hsa_cli.recording import ros2

    calls = {"n": 0}
    real = ros2._PoseStream.message

    def failing(self, i):
        calls["n"] += 1
        if calls["n"] > 20:
            raise OSError(28, "No space left on device")
        return real(self, i)

    monkeypatch.setattr(ros2._PoseStream, "message", failing)
    with pytest.raises(InputError, match=r"o\.mcap: cannot write \(No space left on device\)"):
        export_ros2(rec, out, force=True)
    assert out.read_bytes() == b"precious"  # whole or nothing: the old file stays
    assert sorted(p.name for p in tmp_path.iterdir()) == ["l.mcap", "o.mcap"]  # no temp left
    monkeypatch.setattr(ros2._PoseStream, "message", real)
    export_ros2(rec, out, force=True)
    check_against_source(tmp_path / "l.mcap", out)


def test_nothing_to_export(tmp_path):
    src = tmp_path / "u.mcap"
    with RecordingWriter(src, background_flush=False) as w:
        pose = BodyPose("base", 1, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0, 1.0), False)
        w.write_mocap_frame(MocapFrame(1, 0.0, 1_767_225_600.0, {"base": pose}))
    with pytest.raises(RecordingError, match="nothing to export"):
        export_ros2(read_recording(src), tmp_path / "o.mcap")
    assert not (tmp_path / "o.mcap").exists()


def test_times_past_int32_seconds_are_refused(tmp_path):
    src = tmp_path / "late.mcap"
    t = 2.0**31 + 10.0  # 2038-01-19T03:14:18Z
    with RecordingWriter(src, clock=FastClock(t), background_flush=False) as w:
        w.write_servo_state(t, [1.0, 2.0, 3.0, 4.0], [1500.0] * 4, False)
    with pytest.raises(RecordingError, match="int32 seconds"):
        export_ros2(read_recording(src), tmp_path / "o.mcap")
    assert not (tmp_path / "o.mcap").exists()


def test_body_names_become_valid_ros2_topics(tmp_path):
    assert ros_topic_names(["platform", "base"]) == {
        "base": "/mocap/base/pose",
        "platform": "/mocap/platform/pose",
    }
    assert ros_topic_names(["Rigid Body 1", "1st", "a b", "a_b", "x__y-", "--"]) == {
        "--": "/mocap/body/pose",
        "1st": "/mocap/body_1st/pose",
        "Rigid Body 1": "/mocap/Rigid_Body_1/pose",
        "a b": "/mocap/a_b/pose",
        "a_b": "/mocap/a_b_2/pose",
        "x__y-": "/mocap/x_y/pose",
    }
    src = tmp_path / "motive.mcap"
    clock = FastClock(1_767_225_600.0)
    with RecordingWriter(src, clock=clock, background_flush=False) as w:
        for i in range(4):
            t = 1_767_225_600.0 + i / 100
            clock.advance_to(t)
            pose = BodyPose("Rigid Body 1", 1, (0.0, 0.01 * i, 0.0), (0.0, 0.0, 0.0, 1.0))
            w.write_mocap_frame(MocapFrame(i, i / 100, t, {"Rigid Body 1": pose}))
    rep = export_ros2(read_recording(src), tmp_path / "o.mcap")
    assert rep.pose_topics == {"Rigid Body 1": "/mocap/Rigid_Body_1/pose"}
    counts = check_against_source(src, tmp_path / "o.mcap")  # /tf child: "Rigid Body 1"
    assert counts["/mocap/Rigid_Body_1/pose"] == 4 and counts["/tf"] == 4
