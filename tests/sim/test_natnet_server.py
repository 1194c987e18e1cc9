"""NatNet server emulator, driven by a raw UDP socket speaking the packet module directly."""

from __future__ import annotations

import contextlib
import socket
import time

import pytest

from hsa_cli.errors import MocapError
from hsa_cli.hardware import natnet_packets as P
from hsa_cli.hardware.natnet import parse_natnet_url
from hsa_cli.mocap import BodyPose, MocapFrame
from hsa_cli.sim.natnet_server import FOREIGN_DATAGRAM, NatNetServer

BASE = BodyPose("base", 1, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0, 1.0))
PLATFORM = BodyPose("platform", 2, (0.0, 0.0, 0.125), (0.0, 0.0, 0.0, 1.0))


class RawClient:
    """A bare UDP socket: send NatNet requests, read whatever comes back."""

    def __init__(self, server: NatNetServer) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(0.2)
        self.addr = ("127.0.0.1", server.command_port)
        self.version = server.natnet_version

    def send(self, packet: bytes) -> None:
        self.sock.sendto(packet, self.addr)

    def datagrams(self, duration_s: float) -> list[bytes]:
        out, deadline = [], time.monotonic() + duration_s
        while time.monotonic() < deadline:
            with contextlib.suppress(TimeoutError):
                out.append(self.sock.recv(65535))
        return out

    def wait_for(self, message_id: int, timeout_s: float = 3.0) -> P.Message:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            try:
                data = self.sock.recv(65535)
            except TimeoutError:
                continue
            if P.peek_message_id(data) == message_id:
                return P.parse_message(data, self.version)
        raise AssertionError(f"no {P.MESSAGE_NAMES[message_id]} within {timeout_s} s")

    def close(self) -> None:
        self.sock.close()


@pytest.fixture
def raw():
    clients: list[RawClient] = []

    def make(server):
        c = RawClient(server)
        clients.append(c)
        return c

    yield make
    for c in clients:
        c.close()


@pytest.mark.parametrize("version", P.SUPPORTED_VERSIONS)
def test_handshake_and_stream_every_version(version, raw):
    with NatNetServer(lambda: [BASE, PLATFORM], natnet_version=version, rate_hz=200.0) as server:
        c = raw(server)
        c.send(P.build_connect())
        info = c.wait_for(P.NAT_SERVERINFO).body
        assert info.natnet_version[:2] == version
        assert info.app_name == "Motive" and info.multicast is False
        c.send(P.build_request_modeldef())
        model = c.wait_for(P.NAT_MODELDEF).body
        assert model.body_names_by_id() == {1: "base", 2: "platform"}
        if version >= (4, 0):
            assert model.rigid_bodies[0].marker_names == ["base_1", "base_2", "base_3"]
        frame = c.wait_for(P.NAT_FRAMEOFDATA).body  # streamed to the CONNECTed address
        assert [rb.body_id for rb in frame.rigid_bodies] == [1, 2]
        assert frame.rigid_bodies[1].position_m == (0.0, 0.0, 0.125)
        assert len(frame.labeled_markers) == 6 and frame.marker_sets[-1].name == "all"
        if version >= (4, 1):
            assert frame.precision_timestamp_s > 1_600_000_000


def test_keepalive_request_frame_and_unknown_requests(raw):
    with NatNetServer([[BASE]] * 10_000, rate_hz=50.0) as server:
        c = raw(server)
        c.send(P.build_connect())
        c.wait_for(P.NAT_SERVERINFO)
        for _ in range(3):
            c.send(P.build_keepalive())
        c.send(P.build_request_frame())
        assert isinstance(c.wait_for(P.NAT_FRAMEOFDATA).body, P.FrameOfData)
        c.send(P.build_request("TimelinePlay"))
        assert c.wait_for(P.NAT_RESPONSE).body == 0
        c.send(P.build_packet(P.NAT_MESSAGESTRING, b"hi\0"))
        c.wait_for(P.NAT_UNRECOGNIZED_REQUEST)
        c.send(b"\x00\x00\xff\xffjunk")  # CONNECT id with a lying length: not an answerable request
        time.sleep(0.1)
        assert server.keepalives == 3
        assert server.requests[P.NAT_KEEPALIVE] == 3
        assert server.bad_requests == 1
        c.send(P.build_disconnect())
        deadline = time.monotonic() + 2
        while server.clients and time.monotonic() < deadline:
            time.sleep(0.01)
        assert server.clients == []


def test_bodies_are_learned_from_the_first_frame_and_scripts_run_out(raw):
    script = [MocapFrame(7 + i, i * 0.01, 0.0, {"base": BASE}) for i in range(5)]
    with NatNetServer(script, rate_hz=500.0, natnet_version=(3, 0)) as server:
        assert server.bodies == [(1, "base")]
        time.sleep(0.1)
        assert server.frames_sent == 0  # a script waits for its first client
        c = raw(server)
        c.send(P.build_connect())
        assert c.wait_for(P.NAT_SERVERINFO).body.natnet_version[:2] == (3, 0)
        deadline = time.monotonic() + 3
        while not server.exhausted and time.monotonic() < deadline:
            time.sleep(0.01)
        assert server.exhausted  # nothing more to stream, but still answering
        got = [P.parse_message(d, (3, 0)).body for d in c.datagrams(0.2)]
        assert [f.frame_number for f in got] == [7, 8, 9, 10, 11]
        assert [f.timestamp_s for f in got] == [i * 0.01 for i in range(5)]
        c.send(P.build_request_frame())
        assert c.wait_for(P.NAT_FRAMEOFDATA).body.frame_number == 11  # the last scripted one


def test_faults_drop_truncate_garbage_foreign(raw):
    with NatNetServer(
        lambda: [BASE], rate_hz=400.0, drop_every=5, truncate_every=7, foreign_every=3
    ) as server:
        c = raw(server)
        c.send(P.build_connect())
        c.wait_for(P.NAT_SERVERINFO)
        got = c.datagrams(0.5)
    frames, truncated, foreign = [], 0, 0
    for d in got:
        if d == FOREIGN_DATAGRAM:
            foreign += 1
        elif P.peek_message_id(d) == P.NAT_FRAMEOFDATA:
            try:
                frames.append(P.parse_message(d, (4, 1)).body.frame_number)
            except P.NatNetParseError:
                truncated += 1
    assert frames and all(n % 5 != 0 and n % 7 != 0 for n in frames)
    assert truncated > 0 and foreign > 0
    assert server.frames_dropped > 0


def test_client_timeout_forgets_silent_clients(raw):
    with NatNetServer(lambda: [BASE], rate_hz=100.0, client_timeout_s=0.2) as server:
        c = raw(server)
        c.send(P.build_connect())
        c.wait_for(P.NAT_SERVERINFO)
        assert server.clients
        deadline = time.monotonic() + 5
        while server.clients and time.monotonic() < deadline:
            c.datagrams(0.05)
        assert server.clients == []
        c.datagrams(0.1)  # what was already in flight
        assert c.datagrams(0.2) == []  # no more frames for a client that went silent


def test_url_points_at_the_server_and_parses():
    with NatNetServer(lambda: [BASE]) as server:
        cfg = parse_natnet_url(server.url)
        assert cfg.mode == "unicast" and cfg.command_port == server.command_port
        assert cfg.server == "127.0.0.1"
    mc = NatNetServer(lambda: [BASE], multicast=True, group="239.255.42.98")
    with mc:
        cfg = parse_natnet_url(mc.url)
        assert cfg.mode == "multicast" and cfg.group == "239.255.42.98"
        assert cfg.data_port == mc.data_port == mc.server_info().data_port


def test_command_port_in_use_is_a_clear_error():
    with NatNetServer(lambda: [BASE]) as first:
        second = NatNetServer(lambda: [BASE], command_port=first.command_port)
        with pytest.raises(MocapError, match=f"cannot bind 127.0.0.1:{first.command_port}"):
            second.start()


def test_bad_settings_are_refused():
    with pytest.raises(ValueError, match="NatNet"):
        NatNetServer(lambda: [BASE], natnet_version=(2, 9))
    with pytest.raises(ValueError, match="rate_hz"):
        NatNetServer(lambda: [BASE], rate_hz=0)


def test_a_failing_frame_source_stops_streaming_visibly(raw):
    calls = []

    def source():
        calls.append(1)
        if len(calls) > 3:
            raise RuntimeError("twin diverged")
        return [BASE]

    with NatNetServer(source, rate_hz=200.0, bodies=[(1, "base")]) as server:
        deadline = time.monotonic() + 3
        while server.error is None and time.monotonic() < deadline:
            time.sleep(0.01)
        assert server.error == "frame_source failed: RuntimeError: twin diverged"
        c = raw(server)
        c.send(P.build_connect())  # the command channel still answers
        c.wait_for(P.NAT_SERVERINFO)
