"""Recordings other tools accept: every message validates against the JSON schema embedded
in its own file (read with the mcap library, not hsa's reader), the data-section CRC is
written and checked, and channels hsa cannot decode are refused by name."""

from __future__ import annotations

import json
import math
import zlib
from pathlib import Path

import jsonschema
import numpy as np
import pytest
from mcap.reader import make_reader
from mcap.stream_reader import StreamReader
from mcap.writer import Writer
from typer.testing import CliRunner

from hsa_cli.cli.app import app
from hsa_cli.clock import FastClock
from hsa_cli.errors import RecordingError
from hsa_cli.mocap import BodyPose, MocapFrame
from hsa_cli.model import load_rig
from hsa_cli.recording import RecordingWriter, read_recording, rewrite_recording
from hsa_cli.recording.jsoncheck import compile_schema
from hsa_cli.recording.layouts import SCHEMA_NAMES, schema

from ..conftest import REPO

SAMPLES = sorted((REPO / "recordings").rglob("*.mcap"))
T0 = 1_767_225_600.0
runner = CliRunner()


def invalid_messages(path: Path) -> dict[str, list[str]]:
    """topic -> the validation errors of its messages, each checked with ``jsonschema``
    against the schema *embedded in the file* (the mcap library's reader)."""
    bad: dict[str, list[str]] = {}
    validators: dict[int, jsonschema.Draft7Validator] = {}
    with open(path, "rb") as fh:
        for sch, ch, msg in make_reader(fh).iter_messages(log_time_order=False):
            assert ch.message_encoding == "json" and sch.encoding == "jsonschema"
            v = validators.get(sch.id)
            if v is None:
                v = validators[sch.id] = jsonschema.Draft7Validator(json.loads(sch.data))
            err = next(iter(v.iter_errors(json.loads(msg.data))), None)
            if err is not None:
                bad.setdefault(ch.topic, []).append(
                    f"{'/'.join(map(str, err.absolute_path))}: {err.message}"
                )
    return bad


def write_faulty_rig_recording(path: Path) -> Path:
    """What a real rig produces on a bad day: servos off (pulse 0 -> no angle), a channel
    whose angle is unknown, targets with no speed and a NaN target, Motive frames without a
    usable timestamp, bodies that lose tracking or send NaN poses, and a sweep state that
    averaged nothing."""
    clock = FastClock(T0)
    nan = math.nan
    with RecordingWriter(
        path,
        rig=load_rig(),
        clock=clock,
        simulated=True,
        seed=1,
        background_flush=False,
        chunk_bytes=4096,
    ) as w:
        for i in range(120):
            clock.sleep(0.01)
            t = clock.now()
            motive = nan if i % 10 == 3 else i / 100
            plat = (nan, 0.0, 0.1) if i % 17 == 5 else (0.0, 0.001 * i, 0.12)
            w.write_mocap_frame(
                MocapFrame(
                    i,
                    motive,
                    t,
                    {
                        "base": BodyPose(
                            "base",
                            1,
                            (0.0, 0.0, 0.0),
                            (0.0, 0.0, 0.0, 1.0),
                            i % 11 != 4,
                            nan if i % 13 == 0 else 1e-4,
                        ),
                        "platform": BodyPose(
                            "platform", 2, plat, (0.0, 0.0, 0.0, 1.0), i % 7 != 0, 2e-4
                        ),
                    },
                )
            )
            if i % 4 == 0:
                off = i < 40  # every channel off at first, then one unknown
                theta = [nan] * 4 if off else [10.0, nan, 30.0, 40.0]
                pulse = [0.0] * 4 if off else [1600.0, math.inf, 1700.0, 1750.0]
                w.write_servo_state(t, theta, pulse, moving=not off)
            if i % 30 == 0:
                w.write_servo_targets(
                    t, [0, 30, nan, 90], [1500, 1600, nan, 1800], None if i == 0 else 5.0
                )
        w.write_sweep_state(
            {
                "index": 0,
                "theta_deg": [0, 0, 0, 0],
                "status": "bad",
                "reason": "no samples",
                "attempts": 2,
                "t_start_s": T0,
                "t_settled_s": None,
                "t_end_s": clock.now(),
                "n_samples": 0,
                "base": {
                    "position_m": [nan] * 3,
                    "quat_xyzw": [nan] * 4,
                    "position_sd_m": [nan] * 3,
                    "rotation_sd_rad": nan,
                    "valid_fraction": nan,
                },
                "platform": {
                    "position_m": [nan] * 3,
                    "quat_xyzw": [nan] * 4,
                    "position_sd_m": [nan] * 3,
                    "rotation_sd_rad": nan,
                    "valid_fraction": 0.0,
                },
            }
        )
    return path


def test_fresh_faulty_recording_validates_against_its_embedded_schemas(tmp_path):
    """Servos off and Motive times missing used to be written as null where the embedded
    schema said number: a strict consumer (jsonschema, Foxglove's validators) refused
    the file."""
    p = write_faulty_rig_recording(tmp_path / "faulty.mcap")
    assert invalid_messages(p) == {}
    rec = read_recording(p)
    topics = {t.schema_name for t in rec.topics()}
    assert topics == set(SCHEMA_NAMES) - {"foxglove.FrameTransform"}
    # and the nulls really are there, read back as NaN
    s = rec.servo_state
    assert np.isnan(s.theta_deg[:10]).all() and np.isnan(s.theta_deg[10:, 1]).all()
    assert np.isnan(s.pulse_us[10:, 1]).all() and (s.pulse_us[:10] == 0).all()
    np.testing.assert_array_equal(s.theta_deg[10:, 0], 10.0)
    tg = rec.servo_targets
    assert np.isnan(tg.theta_deg[:, 2]).all() and math.isnan(tg.speed_rpm[0])
    p_ = rec.pose("platform")
    assert np.isnan(p_.motive_time_s[3::10]).all()
    assert np.isfinite(np.delete(p_.motive_time_s, np.s_[3::10])).all()
    assert not p_.tracking_valid[5::17].any()
    raw = [json.loads(m) for m in rec.raw_messages("/servo/state")[1]]
    assert raw[0]["theta_deg"] == [None] * 4
    raw = [json.loads(m) for m in rec.raw_messages("/mocap/base/tracking")[1]]
    assert raw[3]["motive_time_s"] is None


def test_the_check_can_fail(tmp_path):
    """The validator really reads the embedded schema: a file whose embedded hsa.ServoState
    schema says number (as before the fix) fails on a servo-off message."""
    old = schema("hsa.ServoState")
    old = json.loads(json.dumps(old).replace('{"type": ["number", "null"]}', '{"type": "number"}'))
    assert old != schema("hsa.ServoState")
    p = tmp_path / "old.mcap"
    with open(p, "wb") as fh:
        w = Writer(fh)
        w.start()
        sid = w.register_schema("hsa.ServoState", "jsonschema", json.dumps(old).encode())
        cid = w.register_channel("/servo/state", "json", sid)
        w.add_message(
            cid,
            1,
            b'{"timestamp":{"sec":0,"nsec":1},"theta_deg":[null,1,2,3],'
            b'"pulse_us":[0,1,2,3],"moving":false}',
            1,
        )
        w.finish()
    assert list(invalid_messages(p)) == ["/servo/state"]


@pytest.mark.parametrize("name", [n for n in SCHEMA_NAMES])
def test_shipped_schemas_and_jsoncheck_agree_on_nulls(name):
    """jsoncheck (the run-time checker) and jsonschema accept and refuse the same null
    fields of every shipped schema."""
    check = compile_schema(schema(name))
    v = jsonschema.Draft7Validator(schema(name))
    for topic_msg in _nullable_examples(name):
        assert (check(topic_msg, name) is None) == v.is_valid(topic_msg), topic_msg


def _nullable_examples(name: str) -> list[dict]:
    ts = {"sec": 1, "nsec": 2}
    if name == "hsa.ServoState":
        good = {
            "timestamp": ts,
            "theta_deg": [None, 1, 2, 3],
            "pulse_us": [0, None, 2, 3],
            "moving": False,
        }
        return [good, {**good, "moving": None}, {**good, "theta_deg": [None] * 3}]
    if name == "hsa.ServoTargets":
        good = {
            "timestamp": ts,
            "theta_deg": [None, 1, 2, 3],
            "pulse_us": [1, 2, 3, None],
            "speed_rpm": None,
        }
        return [good, {**good, "timestamp": None}]
    if name == "hsa.Tracking":
        good = {
            "timestamp": ts,
            "body": "b",
            "body_id": 1,
            "valid": False,
            "mean_error_m": 0.0,
            "frame_number": 3,
            "motive_time_s": None,
        }
        return [good, {**good, "frame_number": None}, {**good, "mean_error_m": None}]
    pos = {"x": None, "y": 0, "z": 0}
    if name == "foxglove.PoseInFrame":
        return [
            {
                "timestamp": ts,
                "frame_id": "w",
                "pose": {"position": pos, "orientation": {"x": 0, "y": 0, "z": 0, "w": 1}},
            }
        ]
    return [{"timestamp": ts}]


# ---------------------------------------------------------------------------------------
# The committed samples (recordings/). COMMITTED-SAMPLE CHECKS: samples made by the writer
# before the schema fix and the data-section CRC fail these until recordings/ is
# regenerated with `bash recordings/make_samples.sh` (composite_5rpm.mcap has two servo-off
# messages; no sample has a data-section CRC). Freshly written recordings are checked by
# the tests above, so the writer itself is covered either way.


@pytest.mark.parametrize("path", SAMPLES, ids=[p.name for p in SAMPLES])
def test_committed_sample_validates_against_its_embedded_schemas(path):
    assert invalid_messages(path) == {}


@pytest.mark.parametrize("path", SAMPLES, ids=[p.name for p in SAMPLES])
def test_committed_sample_has_a_data_section_crc(path):
    assert read_recording(path).data_crc == "ok"


def test_there_are_committed_samples():
    assert len(SAMPLES) >= 4


# ---------------------------------------------------------------------------------------
# Data-section CRC


def test_data_section_crc_is_written_and_checked(tmp_path):
    p = write_faulty_rig_recording(tmp_path / "r.mcap")
    with open(p, "rb") as fh:  # the library's validating stream reader accepts it
        records = list(StreamReader(fh, validate_crcs=True).records)
    (data_end,) = [r for r in records if type(r).__name__ == "DataEnd"]
    assert data_end.data_section_crc != 0
    rec = read_recording(p)
    assert rec.data_crc == "ok" and rec.recovered is None
    # the CRC covers every byte before the DataEnd record
    buf = p.read_bytes()
    at = buf.rindex(
        b"\x0f" + (4).to_bytes(8, "little") + data_end.data_section_crc.to_bytes(4, "little")
    )
    assert zlib.crc32(buf[:at]) == data_end.data_section_crc
    # damage a byte of the metadata record (outside any chunk): the chunk CRCs cannot see
    # it, the data-section CRC does
    meta_at = buf.index(b"recording_format")
    bad = bytearray(buf)
    bad[meta_at + 2] ^= 0x20
    q = tmp_path / "bad.mcap"
    q.write_bytes(bytes(bad))
    with open(q, "rb") as fh, pytest.raises(Exception, match="crc"):
        list(StreamReader(fh, validate_crcs=True).records)
    rec = read_recording(q)
    assert rec.data_crc == "mismatch"
    assert rec.recovered is not None and "data-section CRC mismatch" in rec.recovered.reason
    res = runner.invoke(app, ["info", str(q), "--json"])
    assert res.exit_code == 0 and "data-section CRC mismatch" in res.stdout


def test_rewritten_recording_has_a_valid_data_crc(tmp_path):
    p = write_faulty_rig_recording(tmp_path / "r.mcap")
    out = tmp_path / "out.mcap"
    rewrite_recording(read_recording(p), out)
    with open(out, "rb") as fh:
        list(StreamReader(fh, validate_crcs=True).records)
    assert read_recording(out).data_crc == "ok"
    assert invalid_messages(out) == {}


# ---------------------------------------------------------------------------------------
# Foreign message encodings


def write_foreign(path: Path) -> Path:
    """A file from another tool: a protobuf pose topic, a ROS 2 servo topic, an encoding-
    less topic, and one JSON pose topic hsa can read."""
    with open(path, "wb") as fh:
        w = Writer(fh)
        w.start(profile="ros2", library="other")
        proto = w.register_schema("foxglove.PoseInFrame", "protobuf", b"\x0a\x05proto")
        ros = w.register_schema("sensor_msgs/msg/JointState", "ros2msg", b"float64[] position")
        js = w.register_schema("foxglove.PoseInFrame", "jsonschema", b"{}")
        c_proto = w.register_channel("/mocap/platform/pose", "protobuf", proto)
        c_ros = w.register_channel("/servo/state", "cdr", ros)
        c_raw = w.register_channel("/sweep/state", "", 0)
        c_json = w.register_channel("/mocap/base/pose", "json", js)
        for i in range(5):
            t = int(T0 * 1e9) + i * 10_000_000
            w.add_message(c_proto, t, b"\x0a\x03\x08\x01\x10" + bytes([i]), t)
            w.add_message(c_ros, t, b"\x00\x01\x00\x00" + bytes(12), t)
            w.add_message(c_raw, t, b"\xff\xfe", t)
            w.add_message(
                c_json,
                t,
                json.dumps(
                    {
                        "timestamp": {"sec": 1, "nsec": i},
                        "frame_id": "world",
                        "pose": {
                            "position": {"x": 0.0, "y": 0.0, "z": 0.1 * i},
                            "orientation": {"x": 0, "y": 0, "z": 0, "w": 1},
                        },
                    }
                ).encode(),
                t,
            )
        w.finish()
    return path


def test_foreign_channels_are_refused_by_name(tmp_path):
    rec = read_recording(write_foreign(tmp_path / "f.mcap"))
    assert rec.foreign_topics() == {
        "/mocap/platform/pose": "protobuf",
        "/servo/state": "cdr",
        "/sweep/state": "",
    }
    with pytest.raises(
        RecordingError,
        match=r"topic /mocap/platform/pose is protobuf-"
        r"encoded; hsa reads JSON channels",
    ):
        rec.pose("platform")
    with pytest.raises(RecordingError, match="protobuf-encoded"):
        rec.positions("platform")
    with pytest.raises(RecordingError, match="topic /servo/state is cdr-encoded"):
        rec.servo_state  # noqa: B018
    with pytest.raises(RecordingError, match="topic /sweep/state is of no declared encoding"):
        rec.sweep_states  # noqa: B018
    with pytest.raises(RecordingError, match="protobuf-encoded"):
        rec.messages("/mocap/platform/pose")
    # what is JSON still reads
    np.testing.assert_allclose(rec.pose("base").position_m[:, 2], 0.1 * np.arange(5))
    assert len(rec.raw_messages("/mocap/platform/pose")[1]) == 5  # raw bytes stay reachable


def test_foreign_topics_in_export_and_info(tmp_path):
    p = write_foreign(tmp_path / "f.mcap")
    res = runner.invoke(app, ["export", "csv", str(p), "-o", str(tmp_path / "x.csv")])
    assert res.exit_code == 2 and "is protobuf-encoded; hsa reads JSON channels" in res.stderr
    assert len(res.stderr.strip().splitlines()) == 1 and not (tmp_path / "x.csv").exists()
    res = runner.invoke(app, ["info", str(p), "--json"])
    assert res.exit_code == 0, res.output
    info = json.loads(res.stdout)
    foreign = {t["topic"]: t["encoding"] for t in info["topics"] if t["foreign"]}
    assert foreign == {
        "/mocap/platform/pose": "protobuf",
        "/servo/state": "cdr",
        "/sweep/state": "",
    }
    assert [b["body"] for b in info["bodies"]] == ["base"]  # not "0 % tracked" for platform
    assert info["sweep"] is None
    res = runner.invoke(app, ["info", str(p)])
    assert res.exit_code == 0, res.output
    text = " ".join(res.stdout.split())
    assert "foreign" in text and "protobuf" in text and "/servo/state (cdr)" in text


def test_recover_keeps_foreign_schemas(tmp_path):
    p = write_foreign(tmp_path / "f.mcap")
    data = p.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) - 200])  # lose the footer and summary
    out = tmp_path / "fixed.mcap"
    rewrite_recording(read_recording(cut), out)
    with open(out, "rb") as fh:
        summary = make_reader(fh).get_summary()
    by_topic = {
        c.topic: (c.message_encoding, summary.schemas.get(c.schema_id))
        for c in summary.channels.values()
    }
    enc, sch = by_topic["/mocap/platform/pose"]
    assert enc == "protobuf" and sch.encoding == "protobuf" and sch.data == b"\x0a\x05proto"
    enc, sch = by_topic["/servo/state"]
    assert enc == "cdr" and sch.name == "sensor_msgs/msg/JointState"
    assert by_topic["/sweep/state"] == ("", None)
