"""The live view (hsa_cli.live) and the Z-up frame every recording carries.

The live tests speak the Foxglove WebSocket protocol with an independent client
(``websockets``, in the test extra) to the real foxglove-sdk server: serverInfo,
advertise, subscribe, binary messageData (opcode 1, u32 subscription id, u64 log time,
payload).
"""

from __future__ import annotations

import contextlib
import json
import math
import socket
import struct
import sys
import time
from typing import Any

import numpy as np
import pytest
from websockets.exceptions import InvalidStatus
from websockets.sync.client import connect

from hsa_cli.clock import FastClock
from hsa_cli.errors import InputError, RecordingError
from hsa_cli.live import (
    DEFAULT_HOST,
    DEFAULT_PORT,
    SUBPROTOCOL,
    LiveAddress,
    LiveError,
    LiveServer,
    live_view,
    parse_live_address,
)
from hsa_cli.mocap import BodyPose, MocapFrame
from hsa_cli.model import load_rig
from hsa_cli.recording import RecordingWriter, read_recording
from hsa_cli.recording.arrays import PoseArrays
from hsa_cli.recording.layouts import schema_check, zup_rotation_xyzw
from hsa_cli.recording.summary import sweep_state_summary
from hsa_cli.rotations import quat_rotate

# --------------------------------------------------------------------------- a client


class FoxgloveClient:
    """A minimal Foxglove WebSocket protocol client (subprotocol ``foxglove.sdk.v1``)."""

    def __init__(self, url: str, subprotocol: str = SUBPROTOCOL, timeout_s: float = 30.0):
        self._cm = connect(url, subprotocols=[subprotocol], open_timeout=timeout_s)  # type: ignore[list-item]
        self.ws = self._cm.__enter__()
        self.timeout_s = timeout_s
        self.server_info = json.loads(self.ws.recv(timeout=timeout_s))
        self.channels: dict[str, dict[str, Any]] = {}
        self.subs: dict[int, str] = {}
        self.got: dict[str, list[tuple[int, bytes]]] = {}
        self.notes: list[dict[str, Any]] = []  # status and unadvertise ops

    def close(self) -> None:
        with contextlib.suppress(Exception):
            self._cm.__exit__(None, None, None)

    def __enter__(self) -> FoxgloveClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _one(self, timeout_s: float) -> None:
        frame = self.ws.recv(timeout=timeout_s)
        if isinstance(frame, bytes):
            assert frame[0] == 0x01, f"binary opcode {frame[0]}"
            sub, t_ns = struct.unpack_from("<IQ", frame, 1)
            self.got.setdefault(self.subs[sub], []).append((t_ns, frame[13:]))
            return
        msg = json.loads(frame)
        if msg["op"] == "advertise":
            for ch in msg["channels"]:
                self.channels[ch["topic"]] = ch
        elif msg["op"] in ("status", "unadvertise"):
            self.notes.append(msg)  # the server's complaints (a refused subscribe, ...)

    def pump_until(self, done: Any, what: str) -> None:
        end = time.monotonic() + self.timeout_s
        while not done():
            left = end - time.monotonic()
            if left <= 0:
                raise AssertionError(f"timed out waiting for {what}")
            with contextlib.suppress(TimeoutError):
                self._one(min(left, 0.5))

    def subscribe(self, topic: str) -> None:
        self.pump_until(lambda: topic in self.channels, f"advertise of {topic}")
        sub = len(self.subs) + 1
        self.subs[sub] = topic
        self.ws.send(
            json.dumps(
                {
                    "op": "subscribe",
                    "subscriptions": [{"id": sub, "channelId": self.channels[topic]["id"]}],
                }
            )
        )

    def wait_messages(self, topic: str, n: int) -> list[tuple[int, bytes]]:
        self.pump_until(lambda: len(self.got.get(topic, [])) >= n, f"{n} messages on {topic}")
        return self.got[topic]


def _frame(i: int, t: float) -> MocapFrame:
    return MocapFrame(
        i,
        i / 120,
        t,
        {
            "base": BodyPose("base", 1, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0, 1.0), True, 1e-4),
            "platform": BodyPose(
                "platform", 2, (0.001 * i, 0.0, 0.15), (0.0, 0.0, 0.0, 1.0), i % 5 != 0, 2e-4
            ),
        },
    )


# --------------------------------------------------------------------------- addresses


@pytest.mark.parametrize(
    ("text", "host", "port"),
    [
        ("8765", DEFAULT_HOST, 8765),
        (":9000", DEFAULT_HOST, 9000),
        ("0.0.0.0:8765", "0.0.0.0", 8765),
        ("localhost:0", "localhost", 0),
        ("[::1]:8766", "::1", 8766),
    ],
)
def test_live_addresses(text, host, port):
    assert parse_live_address(text) == LiveAddress(host, port)


@pytest.mark.parametrize("text", ["", "nope", "1.2.3.4:", "70000", "a:b:1", "host:-1", "::1:80"])
def test_bad_live_addresses_are_one_line_input_errors(text):
    with pytest.raises(InputError, match=r"^--live-at .*expected") as err:
        parse_live_address(text)
    assert "\n" not in str(err.value)


def test_default_address_is_this_machine_on_foxgloves_port():
    assert LiveAddress() == LiveAddress("127.0.0.1", 8765) and DEFAULT_PORT == 8765
    assert str(LiveAddress("::1", 1)) == "[::1]:1"


# --------------------------------------------------------------------------- Z-up


def test_zup_rotation_maps_the_worlds_up_axis_to_z():
    up = np.array(quat_rotate(zup_rotation_xyzw("y"), (0.0, 1.0, 0.0)))
    np.testing.assert_allclose(up, [0, 0, 1], atol=1e-15)
    # the platform's height above a Y-up base: z in world_zup; and right-handed (z -> -y)
    np.testing.assert_allclose(
        quat_rotate(zup_rotation_xyzw("y"), (0, 0, 1)), [0, -1, 0], atol=1e-15
    )
    assert zup_rotation_xyzw("z") == (0.0, 0.0, 0.0, 1.0)
    with pytest.raises(ValueError, match="up_axis 'x'"):
        zup_rotation_xyzw("x")


def _record(path, n=30, **kw):
    clock = FastClock()
    with RecordingWriter(path, clock=clock, background_flush=False, **kw) as w:
        for i in range(n):
            clock.sleep(1 / 120)
            w.write_mocap_frame(_frame(i, clock.now()))
            if i % 3 == 0:
                w.write_servo_state(clock.now(), [1, 2, 3, 4], [1500] * 4, False)
    return read_recording(path)


@pytest.mark.parametrize("tf", [True, False])
def test_every_recording_starts_with_one_static_zup_transform(tmp_path, tf):
    rec = _record(tmp_path / "r.mcap", rig=load_rig(None), tf=tf)
    assert rec.metadata["up_axis"] == "y"
    t_ns, raw = rec.raw_messages("/tf_static")
    assert len(raw) == 1
    first = min(int(rec.raw_messages(t.topic)[0][0]) for t in rec.topics())
    assert int(t_ns[0]) == first  # log time = the recording's first time
    assert rec.time_range_s[0] == pytest.approx(first * 1e-9)
    msg = json.loads(raw[0])
    assert schema_check("foxglove.FrameTransforms")(msg, "tf_static") is None
    (tr,) = msg["transforms"]
    assert (tr["parent_frame_id"], tr["child_frame_id"]) == ("world_zup", "world")
    assert tr["timestamp"] == {"sec": int(t_ns[0]) // 10**9, "nsec": int(t_ns[0]) % 10**9}
    assert tr["translation"] == {"x": 0, "y": 0, "z": 0}
    h = math.sqrt(0.5)
    assert tr["rotation"] == {"x": h, "y": 0.0, "z": 0.0, "w": h}
    assert rec.schema_of("/tf_static")[0] == "foxglove.FrameTransforms"
    # the readers do not mind the extra topic
    assert rec.bodies() == ["base", "platform"] and len(rec.pose("platform")) == 30


def test_a_z_up_rig_gets_the_identity(tmp_path):
    text = load_rig(None).text
    assert 'up_axis = "y"' in text
    (tmp_path / "rig.toml").write_text(text.replace('up_axis = "y"', 'up_axis = "z"'))
    rig = load_rig(tmp_path / "rig.toml")
    rec = _record(tmp_path / "z.mcap", rig=rig)
    assert rec.metadata["up_axis"] == "z"
    (tr,) = json.loads(rec.raw_messages("/tf_static")[1][0])["transforms"]
    assert tr["rotation"] == {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}
    # explicit beats the rig; no rig means Motive's default
    assert _record(tmp_path / "e.mcap", rig=rig, up_axis="y").metadata["up_axis"] == "y"
    assert _record(tmp_path / "n.mcap").metadata["up_axis"] == "y"


def test_a_bad_up_axis_is_refused_before_any_file(tmp_path):
    with pytest.raises(RecordingError, match="up_axis 'x': expected one of y, z"):
        RecordingWriter(tmp_path / "x.mcap", up_axis="x")
    assert not (tmp_path / "x.mcap").exists()


def test_a_file_without_messages_has_no_static_transform(tmp_path):
    with RecordingWriter(tmp_path / "e.mcap", background_flush=False):
        pass
    rec = read_recording(tmp_path / "e.mcap")
    assert not rec.has_topic("/tf_static") and rec.metadata["up_axis"] == "y"


# --------------------------------------------------------------------------- the tee


class ListSink:
    def __init__(self) -> None:
        self.got: list[tuple[str, str, int, bytes]] = []

    def message(self, topic, schema_name, log_time_ns, data):
        self.got.append((topic, schema_name, log_time_ns, data))


def test_the_live_sink_gets_exactly_what_the_file_gets(tmp_path):
    sink = ListSink()
    clock = FastClock()
    p = tmp_path / "t.mcap"
    with RecordingWriter(p, clock=clock, background_flush=False, live=sink) as w:
        for i in range(20):
            clock.sleep(1 / 120)
            w.write_mocap_frame(_frame(i, clock.now()))
            w.write_servo_state(clock.now(), [1, 2, 3, i], [1500] * 4, True)
            w.write_servo_targets(clock.now(), [1, 2, 3, 4], [1500] * 4, 5.0)
        none = PoseArrays(
            np.zeros(0), np.zeros(0), np.zeros(0, np.int64), np.zeros((0, 3)),
            np.zeros((0, 4)), np.zeros(0, bool), np.zeros(0),
        )  # fmt: skip
        w.write_sweep_state(
            sweep_state_summary(0, [0, 0, 0, 0], none, none, "bad", "test", t_end_s=clock.now())
        )
    rec = read_recording(p)
    assert (
        len(sink.got) == rec.message_count == 20 * 7 + 1 + 1
    )  # 7 a frame; the sweep state; /tf_static
    assert sink.got[0][0] == "/tf_static"
    for info in rec.topics():
        t_ns, datas = rec.raw_messages(info.topic)
        mine = [(t, d) for topic, _s, t, d in sink.got if topic == info.topic]
        assert [t for t, _d in mine] == t_ns.tolist(), info.topic
        assert [d for _t, d in mine] == [bytes(d) for d in datas], info.topic
        assert {s for topic, s, _t, _d in sink.got if topic == info.topic} == {
            rec.schema_of(info.topic)[0]
        }


# --------------------------------------------------------------------------- the server


@pytest.fixture
def server():
    with LiveServer.start(LiveAddress("127.0.0.1", 0), up_axis="y") as srv:
        yield srv


def test_a_foxglove_client_gets_poses_as_they_are_written(server, tmp_path):
    assert server.port > 0 and server.url == f"ws://127.0.0.1:{server.port}"
    with FoxgloveClient(server.url) as client:
        assert client.ws.subprotocol == "foxglove.sdk.v1"
        assert client.server_info["op"] == "serverInfo" and client.server_info["name"] == "hsa"
        client.subscribe("/tf_static")  # advertised from the start; sent on subscribe
        (t0, static), *_ = client.wait_messages("/tf_static", 1)
        assert json.loads(static)["transforms"][0]["parent_frame_id"] == "world_zup"

        clock = FastClock()
        p = tmp_path / "live.mcap"
        with RecordingWriter(p, clock=clock, background_flush=False, live=server) as w:
            clock.sleep(0.01)
            w.write_mocap_frame(_frame(0, clock.now()))  # the channels appear
            client.subscribe("/mocap/platform/pose")
            ch = client.channels["/mocap/platform/pose"]
            assert (ch["encoding"], ch["schemaName"], ch["schemaEncoding"]) == (
                "json",
                "foxglove.PoseInFrame",
                "jsonschema",
            )
            pose_schema = json.loads(ch["schema"])
            assert pose_schema["title"] == "foxglove.PoseInFrame"
            i = 0
            end = time.monotonic() + 10.0
            while not client.got.get("/mocap/platform/pose"):  # the subscription is live
                assert time.monotonic() < end, "no pose after subscribing"
                i += 1
                clock.sleep(1 / 120)
                w.write_mocap_frame(_frame(i, clock.now()))
                with contextlib.suppress(TimeoutError):
                    client._one(0.05)
            before = len(client.got["/mocap/platform/pose"])
            first = i + 1
            for i in range(first, first + 40):
                clock.sleep(1 / 120)
                w.write_mocap_frame(_frame(i, clock.now()))
            want = set(range(first, first + 40))

            def frame_numbers() -> set[int]:
                poses = client.got["/mocap/platform/pose"]
                return {round(json.loads(d)["pose"]["position"]["x"] * 1000) for _t, d in poses}

            client.pump_until(lambda: want <= frame_numbers(), "the 40 poses")
            got = client.got["/mocap/platform/pose"]
            assert len(got) >= before + 40
    assert set(client.channels) >= {"/mocap/base/pose", "/mocap/platform/tracking", "/tf"}
    rec = read_recording(p)
    t_file, raw_file = rec.raw_messages("/mocap/platform/pose")
    file_msgs = dict(zip(t_file.tolist(), [bytes(d) for d in raw_file], strict=True))
    for t_ns, data in got:
        assert file_msgs[t_ns] == data  # byte for byte, same log time
        msg = json.loads(data)
        assert msg["frame_id"] == "world"
        assert msg["timestamp"] == {"sec": t_ns // 10**9, "nsec": t_ns % 10**9}
    xs = [json.loads(d)["pose"]["position"]["x"] for _t, d in got]
    assert np.all(np.diff(xs) > 0)  # in order, none twice
    assert server.errors == 0 and server.messages >= rec.message_count


def test_the_rigs_body_channels_are_advertised_before_the_first_frame(tmp_path):
    """live_view(bodies=...) makes the pose, tracking and /tf channels at start: a viewer
    that connects before the rig moves sees them at once, and the first frame's messages
    go out on those same channels (no second channel per topic)."""
    with live_view(LiveAddress("127.0.0.1", 0), quiet=True, bodies=("base", "platform")) as srv:
        assert srv is not None
        with FoxgloveClient(srv.url) as client:
            want = {
                "/mocap/base/pose",
                "/mocap/platform/pose",
                "/mocap/base/tracking",
                "/mocap/platform/tracking",
                "/tf",
            }
            client.pump_until(lambda: want <= set(client.channels), "the declared channels")
            assert client.channels["/mocap/platform/pose"]["schemaName"] == "foxglove.PoseInFrame"
            assert client.channels["/mocap/base/tracking"]["schemaName"] == "hsa.Tracking"
            ids = {t: c["id"] for t, c in client.channels.items()}
            client.subscribe("/mocap/platform/pose")
            clock = FastClock()
            with RecordingWriter(
                tmp_path / "r.mcap", clock=clock, background_flush=False, live=srv
            ) as w:
                for i in range(5):
                    clock.sleep(0.01)
                    w.write_mocap_frame(_frame(i, clock.now()))
                got = client.wait_messages("/mocap/platform/pose", 5)
            assert len(got) == 5
            assert {t: c["id"] for t, c in client.channels.items()} == ids  # the same channels


def test_the_old_subprotocol_alone_is_refused(server):
    with pytest.raises(InvalidStatus):
        FoxgloveClient(server.url, subprotocol="foxglove.websocket.v1", timeout_s=3)


def test_a_failing_sdk_never_reaches_the_recording(server, tmp_path):
    class Broken:
        def log(self, *a, **k):
            raise RuntimeError("sdk exploded")

    server._channels["/mocap/base/pose"] = Broken()
    rec = _record(tmp_path / "b.mcap", live=server)
    assert len(rec.pose("base")) == 30
    assert server.errors == 30 and server.last_error == "sdk exploded"


def test_a_taken_port_is_one_line_error():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        with pytest.raises(LiveError, match=r"cannot start the live view \(.*in use") as err:
            LiveServer.start(LiveAddress("127.0.0.1", port))
    assert "\n" not in str(err.value) and err.value.exit_code == 1


def test_without_foxglove_sdk_it_says_which_extra(monkeypatch):
    monkeypatch.setitem(sys.modules, "foxglove", None)  # import foxglove -> ImportError
    with pytest.raises(LiveError, match=r"pip install 'hsa\[live\]'") as err:
        LiveServer.start(LiveAddress("127.0.0.1", 0))
    assert err.value.exit_code == 1


def test_close_is_idempotent_and_later_messages_are_dropped(tmp_path):
    srv = LiveServer.start(LiveAddress("127.0.0.1", 0))
    srv.close()
    srv.close()
    srv.message("/new/topic", "hsa.Tracking", 1, b"{}")  # no channel made, nothing raised
    assert "/new/topic" not in srv._channels


def test_a_viewer_that_goes_away_is_counted_not_printed(capfd):
    """A viewer tab closed mid-run (the TCP connection reset) makes foxglove-sdk log
    'Error receiving from client ...: Connection reset by peer': counted in the summary
    (sdk_notes), never printed amid the run's progress on stderr."""
    with LiveServer.start(LiveAddress("127.0.0.1", 0)) as live:
        sock = socket.create_connection(("127.0.0.1", live.port), timeout=10)
        sock.sendall(
            b"GET / HTTP/1.1\r\nHost: x\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
            b"Sec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\nSec-WebSocket-Version: 13\r\n"
            b"Sec-WebSocket-Protocol: " + SUBPROTOCOL.encode() + b"\r\n\r\n"
        )
        reply = b""
        while b"\r\n\r\n" not in reply:
            reply += sock.recv(4096) or b"\r\n\r\n"
        assert reply.startswith(b"HTTP/1.1 101"), reply
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, struct.pack("ii", 1, 0))
        sock.close()  # a reset, not a close handshake
        deadline = time.monotonic() + 30.0  # only a failing run waits that long
        while live.sdk_notes == 0 and time.monotonic() < deadline:
            time.sleep(0.01)
        assert live.summary()["sdk_notes"] >= 1
        # which words depends on when the reset lands: while receiving from the client
        # ("Error receiving from client ...") or while its server info goes out ("Failed
        # to send required server info: ... Connection reset by peer")
        assert "client" in live.last_sdk_note or "reset" in live.last_sdk_note
    err = capfd.readouterr().err
    assert "Error receiving" not in err and "Failed to send" not in err
