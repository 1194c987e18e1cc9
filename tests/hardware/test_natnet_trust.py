"""NatNet client under hostile or lossy input: datagrams from other senders, the order of
close(), binding, receive buffers and drop reporting (issues "Safe under faults",
"Trustworthy long runs")."""

from __future__ import annotations

import contextlib
import socket
import threading
import time

from hsa_cli.hardware import natnet_packets as P
from hsa_cli.hardware.natnet import NatNetClient
from hsa_cli.mocap import BodyPose, MocapFrame
from hsa_cli.sim.natnet_server import NatNetServer

BASE = BodyPose("base", 1, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0, 1.0), True, 0.0001)
PLATFORM = BodyPose("platform", 2, (0.001, -0.002, 0.125), (0.0, 0.0, 0.0, 1.0), True, 0.0)
INJECTED_POS = (9.0, 9.0, 9.0)


def poses():
    return [BASE, PLATFORM]


def wait_until(pred, timeout_s=5.0):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if pred():
            return True
        time.sleep(0.01)
    return False


def collect(client, n, timeout_s=5.0):
    frames: list[MocapFrame] = []
    deadline = time.monotonic() + timeout_s
    while len(frames) < n and time.monotonic() < deadline:
        frames += client.poll(timeout_s=0.1)
    return frames


def attacker() -> socket.socket:
    """A second socket on loopback: same address as the server, another port."""
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    return s


def fake_frame(number: int, version=(4, 1)) -> bytes:
    rb = P.RigidBodyData(2, INJECTED_POS, (0.0, 0.0, 0.0, 1.0), 0.0, P.RIGID_BODY_TRACKING_VALID)
    return P.build_frame(P.FrameOfData(frame_number=number, rigid_bodies=[rb]), version)


# --------------------------------------------------------------------------- authentication


def test_frame_from_another_local_port_cannot_inject_a_pose():
    with (
        NatNetServer(poses, rate_hz=200.0) as server,
        NatNetClient.from_url(server.url) as client,
        attacker() as evil,
    ):
        target = client.command_address
        assert collect(client, 3)
        last = collect(client, 1)[-1].frame_number
        for k in range(20):
            evil.sendto(fake_frame(last + 1 + k), target)
        assert wait_until(lambda: client.stats.foreign_packets >= 20)
        frames = collect(client, 20)
        assert frames
        for f in frames:
            assert f.bodies["platform"].position_m != INJECTED_POS
        assert "not the NatNet server" in client.last_foreign
        assert str(evil.getsockname()[1]) in client.last_foreign


def test_modeldef_from_another_local_port_cannot_swap_the_bodies():
    swapped = P.ModelDef(
        rigid_bodies=[
            P.RigidBodyDescription("platform", 1, -1, (0.0, 0.0, 0.0)),
            P.RigidBodyDescription("base", 2, -1, (0.0, 0.0, 0.0)),
        ]
    )
    with (
        NatNetServer(poses, rate_hz=200.0) as server,
        NatNetClient.from_url(server.url) as client,
        attacker() as evil,
    ):
        for _ in range(5):
            evil.sendto(P.build_modeldef(swapped, (4, 1)), client.command_address)
        assert wait_until(lambda: client.stats.foreign_packets >= 5)
        assert client.body_names() == ["base", "platform"]
        client.poll()
        f = collect(client, 2)[-1]
        assert f.bodies["platform"].body_id == 2
        assert f.bodies["platform"].position_m[2] > 0.1  # still the real platform


def test_serverinfo_from_another_local_port_cannot_stop_the_stream():
    old = P.ServerInfo("Motive", (1, 10, 0, 0), (2, 9, 0, 0), 0)
    with (
        NatNetServer(poses, rate_hz=200.0) as server,
        NatNetClient.from_url(server.url) as client,
        attacker() as evil,
    ):
        for _ in range(3):
            evil.sendto(P.build_serverinfo(old), client.command_address)
        assert wait_until(lambda: client.stats.foreign_packets >= 3)
        assert len(collect(client, 5)) >= 5  # poll() does not raise "NatNet 2.9"
        assert client.natnet_version == (4, 1)


def test_handshake_timeout_names_the_ignored_sender():
    # A "server" that answers from another port than the one we asked: not trusted.
    asked = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    asked.bind(("127.0.0.1", 0))
    other = attacker()
    stop = threading.Event()

    def run():
        asked.settimeout(0.05)
        while not stop.is_set():
            try:
                _data, addr = asked.recvfrom(65535)
            except OSError:
                continue
            other.sendto(P.build_serverinfo(P.ServerInfo(natnet_version=(4, 1, 0, 0))), addr)

    t = threading.Thread(target=run, daemon=True)
    t.start()
    try:
        url = f"natnet://127.0.0.1?mode=unicast&command_port={asked.getsockname()[1]}"
        try:
            NatNetClient.from_url(url, timeout_s=0.4)
        except Exception as exc:  # noqa: BLE001 - checked below
            msg = str(exc)
        else:
            raise AssertionError("a SERVERINFO from another port was trusted")
    finally:
        stop.set()
        t.join()
        asked.close()
        other.close()
    assert "no NatNet server answered" in msg and "not from the server" in msg
    assert "\n" not in msg


# --------------------------------------------------------------------------- binding, buffers


def test_binds_the_interface_that_routes_to_the_server_not_all():
    with NatNetServer(poses, rate_hz=100.0) as server:
        url = f"natnet://127.0.0.1?mode=unicast&command_port={server.command_port}"
        with NatNetClient.from_url(url) as client:
            assert client.command_address[0] == "127.0.0.1"
            assert client.local_address == "127.0.0.1"
            assert collect(client, 2)
        with NatNetClient.from_url(url + "&local=0.0.0.0") as every:
            assert every.command_address[0] == "0.0.0.0"  # asked for explicitly
            assert collect(every, 2)


def _rmem_max() -> int | None:
    try:
        with open("/proc/sys/net/core/rmem_max") as fh:
            return int(fh.read())
    except OSError:
        return None


def test_receive_buffer_is_enlarged_and_reported():
    with (
        NatNetServer(poses, rate_hz=100.0) as server,
        NatNetClient.from_url(server.url, rcvbuf_bytes=4 << 20) as client,
    ):
        got = client.rcvbuf_granted["command"]
        cap = _rmem_max()
        # at least what the OS allows an unprivileged socket (all of it, as root)
        assert got >= min(4 << 20, cap if cap is not None else 0)
        assert got > 212992 // 2 or any("receive buffer" in w for w in client.warnings)
        if got < 4 << 20:
            assert any("net.core.rmem_max" in w for w in client.warnings)


def test_kernel_drops_and_frame_gaps_are_reported():
    with (
        NatNetServer(poses, rate_hz=1000.0) as server,
        NatNetClient.from_url(server.url, rcvbuf_bytes=4096) as client,
    ):
        assert collect(client, 3)
        # Stall the receiver (it needs this lock to queue a frame) while the server streams
        # into a tiny buffer: the kernel must drop datagrams, and the client must say so.
        with client._cond:
            time.sleep(0.3)
        assert wait_until(lambda: client.stats.dropped_frames > 0)
        client.poll()
        readable = client.kernel_drops() is not None  # Linux: /proc/net/udp
    if readable:
        assert client.stats.kernel_drops > 0  # read once more by close()


# --------------------------------------------------------------------------- close order


class RecordingServer:
    """A NatNet server that records every datagram it receives (message id, in order),
    answers CONNECT and REQUEST_MODELDEF, and floods frames carrying an id absent from its
    MODELDEF (so the client keeps asking for MODELDEF) while ``flood`` is set."""

    def __init__(self):
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(0.02)
        self.port = self.sock.getsockname()[1]
        self.received: list[int] = []
        self.client = None
        self.flood = threading.Event()
        self.stop = threading.Event()
        self.threads = [
            threading.Thread(target=self._serve, daemon=True),
            threading.Thread(target=self._stream, daemon=True),
        ]
        for t in self.threads:
            t.start()

    def _serve(self):
        model = P.ModelDef(rigid_bodies=[P.RigidBodyDescription("base", 1, -1, (0, 0, 0))])
        while not self.stop.is_set():
            try:
                data, addr = self.sock.recvfrom(65535)
            except OSError:
                continue
            mid = P.peek_message_id(data)
            self.received.append(mid)
            if mid == P.NAT_CONNECT:
                self.client = addr
                self.sock.sendto(
                    P.build_serverinfo(P.ServerInfo(natnet_version=(4, 1, 0, 0))), addr
                )
            elif mid == P.NAT_REQUEST_MODELDEF:
                self.sock.sendto(P.build_modeldef(model, (4, 1)), addr)

    def _stream(self):
        n = 0
        rb = P.RigidBodyData(99, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0, 1.0), 0.0, 1)
        while not self.stop.is_set():
            if not self.flood.wait(0.01) or self.client is None:
                continue
            n += 1
            with contextlib.suppress(OSError):
                self.sock.sendto(P.build_frame(P.FrameOfData(n, [rb]), (4, 1)), self.client)

    def close(self):
        self.stop.set()
        for t in self.threads:
            t.join()
        self.sock.close()


def test_nothing_is_sent_after_disconnect():
    server = RecordingServer()
    try:
        for _ in range(5):
            url = f"natnet://127.0.0.1?mode=unicast&command_port={server.port}"
            client = NatNetClient.from_url(url, keepalive_interval_s=0.0, timeout_s=2.0)
            server.flood.set()
            assert wait_until(lambda c=client: c.stats.frames > 50)
            start = len(server.received)
            client.close()
            server.flood.clear()
            time.sleep(0.2)  # anything sent after DISCONNECT has arrived by now
            after = server.received[start:]
            assert P.NAT_DISCONNECT in after, after
            tail = after[after.index(P.NAT_DISCONNECT) + 1 :]
            assert tail == [], [P.MESSAGE_NAMES.get(m, m) for m in tail]
            assert client.disconnect_sent
    finally:
        server.close()
