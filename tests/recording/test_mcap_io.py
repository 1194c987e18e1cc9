"""MCAP writer/reader: round trip, Foxglove schema conformance, metadata, bad files."""

from __future__ import annotations

import json
import math

import jsonschema
import numpy as np
import pytest
from mcap.reader import make_reader

from hsa_cli.clock import FastClock
from hsa_cli.errors import InputError, RecordingError
from hsa_cli.mocap import BodyPose, MocapFrame
from hsa_cli.model import load_rig
from hsa_cli.recording import (
    RecordingWriter,
    read_recording,
    read_recordings,
    rewrite_recording,
)
from hsa_cli.recording.layouts import SCHEMA_NAMES, schema

# ---------------------------------------------------------------------------------------
# Foxglove's official JSON schemas (github.com/foxglove/schemas, schemas/jsonschema/
# PoseInFrame.json at 1660613, FrameTransform.json at ad820c5, FrameTransforms.json),
# restated here field for field (types, bounds, nesting) so the test needs no network.


def _time() -> dict:
    return {
        "type": "object",
        "properties": {
            "sec": {"type": "integer", "minimum": 0},
            "nsec": {"type": "integer", "minimum": 0, "maximum": 999999999},
        },
    }


def _obj(keys: str) -> dict:
    return {"type": "object", "properties": {k: {"type": "number"} for k in keys}}


_FRAME_TRANSFORM = {
    "type": "object",
    "properties": {
        "timestamp": _time(),
        "parent_frame_id": {"type": "string"},
        "child_frame_id": {"type": "string"},
        "translation": _obj("xyz"),
        "rotation": _obj("xyzw"),
    },
}

OFFICIAL = {
    "foxglove.PoseInFrame": {
        "type": "object",
        "properties": {
            "timestamp": _time(),
            "frame_id": {"type": "string"},
            "pose": {
                "type": "object",
                "properties": {"position": _obj("xyz"), "orientation": _obj("xyzw")},
            },
        },
    },
    "foxglove.FrameTransform": _FRAME_TRANSFORM,
    "foxglove.FrameTransforms": {
        "type": "object",
        "properties": {"transforms": {"type": "array", "items": _FRAME_TRANSFORM}},
    },
}


def _strict(s: dict) -> dict:
    """The official schema with every property required and nothing else allowed: a
    message that passes has exactly Foxglove's fields with Foxglove's types."""
    s = dict(s)
    if "properties" in s:
        s["properties"] = {k: _strict(v) for k, v in s["properties"].items()}
        s["required"] = list(s["properties"])
        s["additionalProperties"] = False
    if "items" in s:
        s["items"] = _strict(s["items"])
    return s


def _tree(s: dict) -> dict:
    """Property names, types and bounds of a schema, ignoring titles/descriptions."""
    out = {k: s[k] for k in ("type", "minimum", "maximum") if k in s}
    if "properties" in s:
        out["properties"] = {k: _tree(v) for k, v in s["properties"].items()}
    if "items" in s:
        out["items"] = _tree(s["items"])
    return out


def _frame(i: int, t_s: float, valid: bool = True) -> MocapFrame:
    a = 1e-3 * i
    return MocapFrame(
        frame_number=100 + i,
        motive_time_s=5.0 + i / 240,
        host_time_s=t_s,
        bodies={
            "base": BodyPose("base", 1, (0.01 * i, -0.02, 0.3), (0.0, 0.0, 0.0, 1.0), True, 1.5e-4),
            "platform": BodyPose(
                "platform",
                2,
                (0.0, 0.001 * i, 0.45 + 1e-7 * i),
                (math.sin(a), 0.0, 0.0, math.cos(a)),
                valid,
                2.5e-4,
            ),
        },
    )


@pytest.fixture()
def rec_path(tmp_path):
    clock = FastClock()
    rig = load_rig()
    p = tmp_path / "r.mcap"
    with RecordingWriter(
        p,
        rig=rig,
        command="hsa test",
        metadata={"note": "x", "d": {"a": 1}},
        simulated=True,
        seed=7,
        speed_rpm=3.0,
        source="sim",
        clock=clock,
        flush_interval_s=0.05,
        chunk_bytes=16384,
    ) as w:
        for i in range(300):
            clock.sleep(1 / 240)
            w.write_mocap_frame(_frame(i, clock.now(), valid=(i % 7 != 0)))
            if i % 5 == 0:
                w.write_servo_state(
                    clock.now(), [i, 2, 3, 4], [1500 + i, 1501, 1502, 1503], moving=i % 2 == 0
                )
            if i % 50 == 0:
                w.write_servo_targets(
                    clock.now(), [10, 20, 30, 40], [1, 2, 3, 4], None if i == 0 else 2.5
                )
        w.write_sweep_state(
            {
                "index": 3,
                "theta_deg": [0, 30, 60, 90],
                "status": "settled",
                "reason": "",
                "attempts": 1,
                "t_start_s": 1.0,
                "t_settled_s": 2.0,
                "t_end_s": clock.now(),
                "n_samples": 10,
                "base": {
                    "position_m": [0, 0, 0],
                    "quat_xyzw": [0, 0, 0, 1],
                    "position_sd_m": [0, 0, 0],
                    "rotation_sd_rad": 0.0,
                    "valid_fraction": 1,
                },
                "platform": {
                    "position_m": [0, 0, 0.1],
                    "quat_xyzw": [0, 0, 0, 1],
                    "position_sd_m": [float("nan")] * 3,
                    "rotation_sd_rad": 0.0,
                    "valid_fraction": 0.5,
                },
            }
        )
    return p


def test_round_trip_arrays(rec_path):
    rec = read_recording(rec_path)
    assert rec.recovered is None
    assert rec.bodies() == ["base", "platform"]
    p = rec.pose("platform")
    assert len(p) == 300
    i = np.arange(300)
    t0 = 1_767_225_600.0
    np.testing.assert_allclose(p.time_s, t0 + (i + 1) / 240, atol=1e-6)
    np.testing.assert_allclose(p.motive_time_s, 5.0 + i / 240)
    np.testing.assert_array_equal(p.frame_number, 100 + i)
    np.testing.assert_allclose(p.position_m[:, 1], 0.001 * i)
    np.testing.assert_allclose(p.position_m[:, 2], 0.45 + 1e-7 * i)
    # numbers are stored as fixed point with 9 decimals
    np.testing.assert_allclose(p.quat_xyzw[:, 0], np.sin(1e-3 * i), rtol=0, atol=5e-10)
    np.testing.assert_array_equal(p.tracking_valid, i % 7 != 0)
    np.testing.assert_allclose(p.mean_error_m, 2.5e-4)
    b = rec.pose("base")
    np.testing.assert_allclose(b.position_m[:, 0], 0.01 * i)
    assert b.tracking_valid.all()

    s = rec.servo_state
    assert len(s) == 60 and s.theta_deg.shape == (60, 4)
    np.testing.assert_allclose(s.theta_deg[:, 0], np.arange(0, 300, 5))
    np.testing.assert_allclose(s.pulse_us[:, 0], 1500 + np.arange(0, 300, 5))
    np.testing.assert_array_equal(s.moving, np.arange(0, 300, 5) % 2 == 0)
    tg = rec.servo_targets
    assert len(tg) == 6
    assert math.isnan(tg.speed_rpm[0]) and tg.speed_rpm[1] == 2.5
    (st,) = rec.sweep_states
    assert st["index"] == 3 and st["platform"]["position_sd_m"] == [None] * 3
    with pytest.raises(RecordingError, match="no rigid body 'tool'.*base, platform"):
        rec.pose("tool")


def test_metadata_and_attachment(rec_path):
    rec = read_recording(rec_path)
    md = rec.metadata
    assert md["recording_format"] == "2"
    assert md["command"] == "hsa test"
    assert md["simulated"] == "true" and md["seed"] == "7" and md["speed_rpm"] == "3.0"
    assert md["source"] == "sim" and md["note"] == "x" and json.loads(md["d"]) == {"a": 1}
    assert md["base_body"] == "base" and md["platform_body"] == "platform"
    assert rec.rig_toml == load_rig().text


def test_library_reader_agrees(rec_path):
    """The mcap library reads the file as a valid, finished MCAP with the same data."""
    with open(rec_path, "rb") as fh:
        reader = make_reader(fh)
        summary = reader.get_summary()
        assert summary.statistics.message_count == read_recording(rec_path).message_count
        assert summary.statistics.chunk_count > 3  # closed by size, not only at the end
        for ch in summary.channels.values():
            assert ch.message_encoding == "json"
            assert summary.schemas[ch.schema_id].encoding == "jsonschema"
        zs = [
            json.loads(m.data)["pose"]["position"]["z"]
            for _s, _c, m in reader.iter_messages(topics=["/mocap/platform/pose"])
        ]
    np.testing.assert_allclose(zs, read_recording(rec_path).pose("platform").position_m[:, 2])


def test_block_writes_read_by_the_mcap_library(tmp_path):
    """Messages written as blocks of finished records into hsa's own chunks (mcap_file)
    give files the mcap library's indexed reader reads back message for message, with
    statistics that agree."""
    p = tmp_path / "b.mcap"
    clock = FastClock()
    with RecordingWriter(p, clock=clock, background_flush=False, chunk_bytes=4096) as w:
        for i in range(200):
            clock.sleep(0.01)
            w.write_mocap_frame(_frame(i, clock.now(), valid=i % 3 != 0))
            if i % 4 == 0:
                w.write_servo_state(clock.now(), [i, 2, 3, 4], [1500, 1501, 1502, 1503], True)
    with open(p, "rb") as fh:
        reader = make_reader(fh)
        summary = reader.get_summary()
        got = [
            (c.topic, m.log_time, m.sequence, json.loads(m.data))
            for _s, c, m in reader.iter_messages(log_time_order=False)
        ]
    assert summary.statistics.message_count == len(got) == 200 * 5 + 50 + 1  # + /tf_static
    assert summary.statistics.chunk_count > 3
    by_topic = {
        c.topic: summary.statistics.channel_message_counts[c.id] for c in summary.channels.values()
    }
    assert by_topic == {
        "/mocap/base/pose": 200,
        "/mocap/platform/pose": 200,
        "/tf": 200,
        "/mocap/base/tracking": 200,
        "/mocap/platform/tracking": 200,
        "/servo/state": 50,
        "/tf_static": 1,
    }
    pz = [m["pose"]["position"]["z"] for t, _l, _q, m in got if t == "/mocap/platform/pose"]
    np.testing.assert_allclose(pz, 0.45 + 1e-7 * np.arange(200), rtol=1e-10)
    seqs = [q for t, _l, q, _m in got if t == "/mocap/base/tracking"]
    assert seqs == list(range(200))
    rec = read_recording(p)
    assert rec.recovered is None and rec.message_count == len(got)
    np.testing.assert_array_equal(rec.pose("platform").tracking_valid, np.arange(200) % 3 != 0)


def test_without_tf_the_poses_are_the_same_and_the_file_smaller(tmp_path):
    """tf=False drops only /tf: the pose and tracking topics read back identically, the
    metadata says so, and the file is smaller."""
    sizes, recs = {}, {}
    for tf in (True, False):
        p = tmp_path / f"tf_{tf}.mcap"
        clock = FastClock()
        with RecordingWriter(p, clock=clock, background_flush=False, tf=tf) as w:
            for i in range(1200):  # 10 s: the fixed part (metadata, schemas) is small
                clock.sleep(1 / 120)
                w.write_mocap_frame(_frame(i, clock.now(), valid=i % 7 != 0))
        sizes[tf], recs[tf] = p.stat().st_size, read_recording(p)
    assert recs[True].has_topic("/tf") and not recs[False].has_topic("/tf")
    assert recs[False].metadata["tf"] == "false" and recs[True].metadata["tf"] == "true"
    assert recs[False].message_count == recs[True].message_count - 1200
    for body in ("base", "platform"):
        a, b = recs[True].pose(body), recs[False].pose(body)
        np.testing.assert_array_equal(a.position_m, b.position_m)
        np.testing.assert_array_equal(a.quat_xyzw, b.quat_xyzw)
        np.testing.assert_array_equal(a.tracking_valid, b.tracking_valid)
    assert sizes[False] < 0.8 * sizes[True]


def test_messages_validate_against_foxglove_and_own_schemas(rec_path):
    rec = read_recording(rec_path)
    checked = set()
    for ti in rec.topics():
        # validators built once per topic (jsonschema.validate re-checks the schema per call)
        own = jsonschema.Draft7Validator(schema(ti.schema_name))
        official = OFFICIAL.get(ti.schema_name)
        strict = jsonschema.Draft7Validator(_strict(official)) if official else None
        for msg in rec.messages(ti.topic):
            own.validate(msg)
            if strict is not None:
                strict.validate(msg)
        checked.add(ti.schema_name)
    assert checked == set(SCHEMA_NAMES) - {"foxglove.FrameTransform"}  # format 1's /tf
    tf = rec.messages("/tf")
    assert len(tf) == 300  # one per frame, every body's transform in it
    assert all([t["child_frame_id"] for t in m["transforms"]] == ["base", "platform"] for m in tf)
    assert all(t["parent_frame_id"] == "world" for m in tf for t in m["transforms"])


@pytest.mark.parametrize("name", sorted(OFFICIAL))
def test_shipped_foxglove_schema_matches_official(name):
    assert _tree(schema(name)) == _tree(OFFICIAL[name])
    assert schema(name)["title"] == name


def test_strict_check_can_fail():
    bad = {
        "timestamp": {"sec": 1, "nsec": 2},
        "frame_id": "world",
        "pose": {"position": {"x": 0, "y": 0}, "orientation": {"x": 0, "y": 0, "z": 0, "w": 1}},
    }
    with pytest.raises(jsonschema.ValidationError):
        jsonschema.validate(bad, _strict(OFFICIAL["foxglove.PoseInFrame"]))


def test_nonfinite_pose_is_invalid_not_nan_json(tmp_path):
    p = tmp_path / "n.mcap"
    with RecordingWriter(p, clock=FastClock()) as w:
        w.write_mocap_frame(
            MocapFrame(1, 0.5, 1e9, {"b": BodyPose("b", 1, (float("nan"), 0, 0), (0, 0, 0, 1))})
        )
    pose = read_recording(p).pose("b")
    assert not pose.tracking_valid[0]
    np.testing.assert_array_equal(pose.quat_xyzw[0], [0, 0, 0, 1])


def test_bad_sweep_state_is_refused(tmp_path):
    with (
        RecordingWriter(tmp_path / "s.mcap", clock=FastClock()) as w,
        pytest.raises(RecordingError, match="status"),
    ):
        w.write_sweep_state(
            {
                "index": 1,
                "theta_deg": [0, 0, 0, 0],
                "status": "great",
                "reason": "",
                "attempts": 1,
                "t_start_s": 0,
                "t_settled_s": None,
                "t_end_s": 1,
                "n_samples": 0,
                "base": {},
                "platform": {},
            }
        )


def test_foreign_json_layout_uses_fallback(tmp_path):
    """A file from another tool (different key order, pretty JSON) reads the same."""
    from mcap.writer import Writer

    p = tmp_path / "f.mcap"
    with open(p, "wb") as fh:
        w = Writer(fh)
        w.start()
        sid = w.register_schema("foxglove.PoseInFrame", "jsonschema", b"{}")
        cid = w.register_channel("/mocap/tool/pose", "json", sid)
        for i in range(3):
            msg = {
                "pose": {
                    "orientation": {"w": 1.0, "x": 0, "y": 0, "z": 0},
                    "position": {"z": i * 0.5, "y": 0, "x": 1},
                },
                "frame_id": "w",
                "timestamp": {"sec": i, "nsec": 0},
            }
            w.add_message(cid, (3 - i) * 10**9, json.dumps(msg, indent=1).encode(), 0)
        w.finish()
    rec = read_recording(p)
    pose = rec.pose("tool")
    np.testing.assert_allclose(pose.time_s, [1, 2, 3])  # sorted by log time
    np.testing.assert_allclose(pose.position_m[:, 2], [1.0, 0.5, 0.0])
    assert pose.tracking_valid.all() and (pose.frame_number == -1).all()
    assert not rec.is_hsa and rec.recovered is None


@pytest.mark.parametrize(
    "content,match",
    [
        (None, "no such file"),
        (b"", "not an MCAP file"),
        (b"time_s,theta_A_deg\n1,2\n", "not an MCAP file"),
        (b"\x89MCAP0\r\n\xff\xff", "no readable records"),
    ],
)
def test_bad_files(tmp_path, content, match):
    p = tmp_path / "x.mcap"
    if content is not None:
        p.write_bytes(content)
    with pytest.raises(RecordingError, match=match):
        read_recording(p)


def test_unwritable_output(tmp_path):
    """The output rules of hsa_cli.files: the folder must exist (it is not created), and
    nothing is left behind."""
    (tmp_path / "ro").write_text("a file, not a directory")
    with pytest.raises(InputError, match=r"folder .*ro is not a folder"):
        RecordingWriter(tmp_path / "ro" / "x.mcap")
    with pytest.raises(InputError, match=r"folder .*nodir does not exist"):
        RecordingWriter(tmp_path / "nodir" / "x.mcap")
    assert not (tmp_path / "nodir").exists()


def test_corrupt_chunk_skipped_and_rewrite(rec_path, tmp_path):
    data = bytearray(rec_path.read_bytes())
    # flip bytes inside the third chunk's compressed payload
    from hsa_cli.recording.reader import _HDR, OP_CHUNK

    off, seen = 8, 0
    while True:
        op, length = _HDR.unpack_from(data, off)
        if op == OP_CHUNK:
            seen += 1
            if seen == 3:
                data[off + 9 + length - 20 : off + 9 + length - 10] = b"\x00" * 10
                break
        off += 9 + length
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(bytes(data))
    rec = read_recording(bad)
    assert rec.recovered is not None and rec.recovered.chunks_skipped == 1
    full = read_recording(rec_path)
    assert 0 < len(rec.pose("platform")) < len(full.pose("platform"))
    out = tmp_path / "fixed.mcap"
    n = rewrite_recording(rec, out)
    again = read_recording(out)
    assert again.recovered is None and again.message_count == n == rec.message_count
    assert "hsa.recovered" in again.metadata_records


def test_read_recordings(rec_path):
    a, b = read_recordings([rec_path, rec_path])
    assert len(a.pose("base")) == len(b.pose("base")) == 300


def test_chunks_without_message_index_read_the_same(rec_path, tmp_path):
    """The reader takes message boundaries from MessageIndex records when present and
    walks the chunk otherwise: both give the same arrays."""
    from mcap.writer import IndexType, Writer

    rec = read_recording(rec_path)
    p = tmp_path / "noindex.mcap"
    with open(p, "wb") as fh:
        w = Writer(fh, chunk_size=4096, index_types=IndexType.NONE)
        w.start()
        ids = {}
        for ti in rec.topics():
            sid = w.register_schema(ti.schema_name, "jsonschema", b"{}")
            ids[ti.topic] = w.register_channel(ti.topic, "json", sid)
        for ti in rec.topics():
            t, datas = rec.raw_messages(ti.topic)
            for tt, d in zip(t.tolist(), datas, strict=True):
                w.add_message(ids[ti.topic], tt, d, tt)
        w.finish()
    other = read_recording(p)
    for body in rec.bodies():
        a, b = rec.pose(body), other.pose(body)
        np.testing.assert_array_equal(a.position_m, b.position_m)
        np.testing.assert_array_equal(a.frame_number, b.frame_number)
        np.testing.assert_array_equal(a.tracking_valid, b.tracking_valid)


def test_positions_match_pose(rec_path):
    rec = read_recording(rec_path)
    t, pos, quat = rec.positions("platform")
    full = read_recording(rec_path).pose("platform")
    np.testing.assert_array_equal(t, full.time_s)
    np.testing.assert_array_equal(pos, full.position_m)
    np.testing.assert_array_equal(quat, full.quat_xyzw)
    with pytest.raises(RecordingError, match="no rigid body"):
        rec.positions("nope")


def _pose_body(v: tuple[float, ...], fmt: str = ".9f") -> bytes:
    x, y, z, qx, qy, qz, qw = (format(c, fmt) for c in v)
    pos = f'{{"x":{x},"y":{y},"z":{z}}}'
    rot = f'{{"x":{qx},"y":{qy},"z":{qz},"w":{qw}}}'
    return (
        b'\n{"timestamp":{"sec":1,"nsec":2},"frame_id":"world","pose":{"position":'
        + pos.encode()
        + b',"orientation":'
        + rot.encode()
        + b"}}"
    )


def test_fixed_point_bulk_parse_is_exact_and_refuses_other_layouts():
    """The reader's fixed-point path gives exactly float() of each number, and returns
    None (regex path instead) for anything but format 2's layout."""
    from hsa_cli.recording.decode import _fast_poses

    rng = np.random.default_rng(3)
    vals = np.concatenate(
        [
            rng.normal(0, 0.3, (400, 7)),
            rng.normal(0, 3e3, (100, 7)),
            [[-0.0, 0.0, -1e-10, 4e-10, -5e-10, 8_999_999.5, -123.0]],
        ]
    )
    joined = b"".join(_pose_body(tuple(r)) for r in vals)
    got = _fast_poses(joined, len(vals))
    text = [[float(f"{x:.9f}") for x in r] for r in vals]
    assert got is not None
    np.testing.assert_array_equal(got, np.array(text))
    assert np.signbit(got[-1, 0]) == np.signbit(float(f"{-0.0:.9f}"))
    assert _fast_poses(joined, len(vals) + 1) is None  # count must match
    short = b"".join(_pose_body(tuple(r), "") for r in vals[:5])  # format 1 numbers
    assert _fast_poses(short, 5) is None
    swapped = joined.replace(b'"position":{"x":', b'"position":{"y":', 1)
    assert _fast_poses(swapped, len(vals)) is None
    nulled = _pose_body((0.1,) * 7).replace(b"0.100000000}", b"null}")
    assert _fast_poses(nulled, 1) is None


def test_format1_numbers_still_read(tmp_path):
    """A file whose bodies use format 1's shortest-repr numbers reads via the regex path."""
    from mcap.writer import Writer

    p = tmp_path / "v1.mcap"
    with open(p, "wb") as fh:
        w = Writer(fh)
        w.start()
        sid = w.register_schema("foxglove.PoseInFrame", "jsonschema", b"{}")
        cid = w.register_channel("/mocap/base/pose", "json", sid)
        tid = w.register_channel("/mocap/base/tracking", "json", sid)
        for i in range(10):
            w.add_message(cid, i, _pose_body((0.1 * i, 0.2, 0.3, 0.0, 0.0, 0.0, 1.0), "")[1:], i)
            valid = "true" if i % 2 else "false"
            w.add_message(
                tid,
                i,
                (
                    f'{{"timestamp":{{"sec":0,"nsec":{i}}},"body":"base","body_id":1,'
                    f'"valid":{valid},"mean_error_m":{1e-4 * i!r},"frame_number":{7 + i},'
                    f'"motive_time_s":{0.5 * i!r}}}'
                ).encode(),
                i,
            )
        w.finish()
    pose = read_recording(p).pose("base")
    np.testing.assert_array_equal(pose.position_m[:, 0], 0.1 * np.arange(10))
    np.testing.assert_array_equal(pose.tracking_valid, np.arange(10) % 2 == 1)
    np.testing.assert_array_equal(pose.frame_number, 7 + np.arange(10))
    np.testing.assert_array_equal(pose.mean_error_m, 1e-4 * np.arange(10))


def test_writer_output_takes_the_fixed_point_path(rec_path):
    """Format 2 files decode through the bulk fixed-point path for every measured topic,
    with the same values as json.loads of each message."""
    from hsa_cli.recording.decode import _fast_poses, _fast_servo_state, _fast_tracking

    rec = read_recording(rec_path)

    def joined(topic):
        return b"".join(b"\n" + d for d in rec.raw_messages(topic)[1])

    pose = _fast_poses(joined("/mocap/platform/pose"), 300)
    track = _fast_tracking(joined("/mocap/platform/tracking"), 300)
    servo = _fast_servo_state(joined("/servo/state"), 60)
    assert pose is not None and track is not None and servo is not None
    msgs = rec.messages("/mocap/platform/tracking")
    np.testing.assert_array_equal(track[0], [m["valid"] for m in msgs])
    np.testing.assert_array_equal(track[1], [m["mean_error_m"] for m in msgs])
    np.testing.assert_array_equal(track[2], [m["frame_number"] for m in msgs])
    np.testing.assert_array_equal(track[3], [m["motive_time_s"] for m in msgs])
    msgs = rec.messages("/servo/state")
    np.testing.assert_array_equal(servo[0], [m["theta_deg"] + m["pulse_us"] for m in msgs])
    np.testing.assert_array_equal(servo[1], [m["moving"] for m in msgs])
    msgs = rec.messages("/mocap/platform/pose")
    np.testing.assert_array_equal(
        pose, [[*m["pose"]["position"].values(), *m["pose"]["orientation"].values()] for m in msgs]
    )


@pytest.mark.parametrize("t_s", [math.nan, -1.0, math.inf, 1e10])
def test_bad_message_time_is_one_line_error(tmp_path, t_s):
    with RecordingWriter(tmp_path / "t.mcap", background_flush=False) as w:
        with pytest.raises(RecordingError, match="expected a finite epoch time"):
            w.write_mocap_frame(_frame(0, t_s))
        with pytest.raises(RecordingError, match="expected a finite epoch time"):
            w.write_servo_state(t_s, [0, 0, 0, 0], [1500] * 4, False)
        w.write_mocap_frame(_frame(1, 1.0))  # the writer is still usable
    assert len(read_recording(tmp_path / "t.mcap").pose("base")) == 1
