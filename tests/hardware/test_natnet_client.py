"""NatNet client against the loopback emulator (and hand-made servers for the odd cases)."""

from __future__ import annotations

import socket
import threading
import time
from pathlib import Path

import pytest

from hsa_cli.clock import FastClock
from hsa_cli.errors import InputError, MocapError
from hsa_cli.hardware import natnet_packets as P
from hsa_cli.hardware.natnet import NatNetClient, NatNetUrl, parse_natnet_url
from hsa_cli.mocap import BodyPose, MocapFrame, MocapSource
from hsa_cli.sim.natnet_server import NatNetServer

BASE = BodyPose("base", 1, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0, 1.0), True, 0.0001)
PLATFORM = BodyPose("platform", 2, (0.001, -0.002, 0.125), (0.0, 0.0, 0.25, 0.96875), True, 0.0)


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


# --------------------------------------------------------------------------- URL


def test_url_defaults_are_motive_defaults():
    cfg = parse_natnet_url("natnet://192.168.1.10")
    assert cfg == NatNetUrl("192.168.1.10", "", "multicast", "239.255.42.99", 1510, 1511)
    cfg = parse_natnet_url(
        "natnet://motive-pc?local=10.0.0.2&mode=unicast&group=239.1.2.3&command_port=2510&data_port=2511"
    )
    assert cfg == NatNetUrl("motive-pc", "10.0.0.2", "unicast", "239.1.2.3", 2510, 2511)


@pytest.mark.parametrize(
    ("url", "part"),
    [
        ("udp://1.2.3.4", "natnet://"),
        ("natnet://", "no server"),
        ("natnet://1.2.3.4?mode=broadcast", "mode='broadcast'"),
        ("natnet://1.2.3.4?group=10.0.0.1", "group='10.0.0.1'"),
        ("natnet://1.2.3.4?command_port=abc", "command_port='abc'"),
        ("natnet://1.2.3.4?data_port=70000", "data_port='70000'"),
        ("natnet://1.2.3.4?local=eth0", "local='eth0'"),
        ("natnet://1.2.3.4?rate=100", "unknown option 'rate'"),
        ("natnet://1.2.3.4?mode=unicast&mode=multicast", "'mode' given twice"),
        ("natnet://1.2.3.4:1510", "command_port="),
    ],
)
def test_bad_url_names_the_part(url, part):
    with pytest.raises(InputError, match=".*") as info:
        parse_natnet_url(url)
    msg = str(info.value)
    assert part in msg and "\n" not in msg


# --------------------------------------------------------------------------- round trips


@pytest.mark.parametrize("version", P.SUPPORTED_VERSIONS)
def test_unicast_round_trip_every_version(version):
    clock = FastClock()
    with (
        NatNetServer(poses, natnet_version=version, rate_hz=200.0) as server,
        NatNetClient.from_url(server.url, clock=clock, timeout_s=3.0) as client,
    ):
        assert isinstance(client, MocapSource)
        assert client.natnet_version == version
        assert client.server_info.app_name == "Motive"
        assert client.server_info.clock_freq_hz == server.clock_freq_hz
        assert client.body_names() == ["base", "platform"]
        frames = collect(client, 5)
    assert len(frames) >= 5
    f = frames[-1]
    assert set(f.bodies) == {"base", "platform"}
    p = f.bodies["platform"]
    assert p.body_id == 2 and p.tracking_valid
    assert p.position_m == pytest.approx(PLATFORM.position_m, abs=1e-7)
    assert p.quat_xyzw == pytest.approx(PLATFORM.quat_xyzw)
    assert f.bodies["base"].mean_error_m == pytest.approx(0.0001)
    assert f.host_time_s == clock.now()  # the injected clock stamps receipt
    assert f.motive_time_s == pytest.approx((f.frame_number - 1) / 200.0)
    numbers = [fr.frame_number for fr in frames]
    assert numbers == sorted(numbers)
    assert client.stats.malformed_packets == 0 and client.stats.foreign_packets == 0


def test_keepalive_reaches_the_server_in_unicast():
    with NatNetServer(poses, rate_hz=100.0) as server:
        client = NatNetClient.from_url(server.url, keepalive_interval_s=0.05)
        assert wait_until(lambda: server.keepalives >= 3)
        assert client.keepalives_sent >= 3
        assert server.requests[P.NAT_CONNECT] >= 1
        assert server.requests[P.NAT_REQUEST_MODELDEF] >= 1
        client.close()
        # close() says DISCONNECT, so the server stops streaming to us
        assert wait_until(lambda: server.clients == [])


def test_keepalive_keeps_the_subscription_that_silence_loses():
    # Why KEEPALIVE matters: this server, like Motive, forgets unicast clients that fall silent.
    with NatNetServer(poses, rate_hz=100.0, client_timeout_s=1.0) as server:
        with NatNetClient.from_url(server.url, keepalive_interval_s=0.05) as client:
            time.sleep(1.5)  # longer than the server's timeout
            client.poll()
            assert len(collect(client, 3, timeout_s=3.0)) >= 3
            assert server.clients
        assert wait_until(lambda: server.clients == [])
        with NatNetClient.from_url(server.url, keepalive_interval_s=3600.0) as silent:
            assert wait_until(lambda: server.clients == [], timeout_s=5.0)
            silent.poll(timeout_s=0.1)
            assert silent.poll(timeout_s=0.3) == []


def test_scripted_frames_arrive_in_order_with_their_numbers():
    script = [
        MocapFrame(100 + i, 10.0 + i / 100, 0.0, {"base": BASE, "platform": PLATFORM})
        for i in range(20)
    ]
    with (
        NatNetServer(script, rate_hz=200.0, natnet_version=(4, 2)) as server,
        NatNetClient.from_url(server.url) as client,
    ):
        frames = collect(client, 20)
    numbers = [f.frame_number for f in frames]
    assert numbers == list(range(100, 120))  # the script waited for us, none lost
    assert frames[0].motive_time_s == pytest.approx(10.0 + (numbers[0] - 100) / 100)


def test_untracked_body_is_flagged_and_counted():
    lost = BodyPose("platform", 2, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0, 1.0), False, 0.0)
    with (
        NatNetServer(lambda: [BASE, lost], rate_hz=200.0) as server,
        NatNetClient.from_url(server.url) as client,
    ):
        frames = collect(client, 3)
        assert frames and not frames[-1].bodies["platform"].tracking_valid
        assert frames[-1].bodies["base"].tracking_valid
        assert client.stats.untracked_samples >= 3


def test_tracked_models_changed_makes_the_client_reload_modeldef():
    bodies = [BASE, PLATFORM]
    with (
        NatNetServer(lambda: list(bodies), rate_hz=200.0) as server,
        NatNetClient.from_url(server.url) as client,
    ):
        assert client.body_names() == ["base", "platform"]
        tool = BodyPose("tool", 3, (0.1, 0.0, 0.0), (0.0, 0.0, 0.0, 1.0))
        server.set_bodies([(1, "base"), (2, "platform"), (3, "tool")])
        bodies.append(tool)
        assert wait_until(lambda: "tool" in client.body_names())
        client.poll()
        frames = collect(client, 2)
        assert "tool" in frames[-1].bodies
        # the descriptions (hsa mocap bodies) follow the new MODELDEF too: ids, markers
        descs = client.body_descriptions()
        assert [(d.name, d.body_id, d.parent_id, d.markers) for d in descs] == [
            ("base", 1, -1, 3),
            ("platform", 2, -1, 3),
            ("tool", 3, -1, 3),
        ]


def test_body_descriptions_before_connect_are_empty():
    client = NatNetClient(parse_natnet_url("natnet://127.0.0.1?mode=unicast"))
    assert client.body_descriptions() == []


def test_multicast_round_trip_or_skip():
    with NatNetServer(poses, rate_hz=200.0, multicast=True) as server:
        try:
            client = NatNetClient.from_url(server.url, timeout_s=2.0)
        except MocapError as exc:
            pytest.skip(f"multicast not available here: {exc}")
        with client:
            frames = collect(client, 3, timeout_s=2.0)
            if not frames:
                pytest.skip("multicast group joined but no datagram looped back on this machine")
            assert client.natnet_version == (4, 1)
            assert set(frames[-1].bodies) == {"base", "platform"}
            assert client.keepalives_sent == 0  # multicast clients need no KEEPALIVE


def test_multicast_url_against_unicast_motive_still_streams_with_keepalive():
    with NatNetServer(poses, rate_hz=200.0) as server:  # unicast server
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe:
            probe.bind(("", 0))
            free_port = probe.getsockname()[1]
        url = (
            f"natnet://127.0.0.1?mode=multicast&command_port={server.command_port}"
            f"&data_port={free_port}"
        )
        try:
            client = NatNetClient.from_url(url, keepalive_interval_s=0.05)
        except MocapError as exc:
            pytest.skip(f"cannot open a multicast data socket here: {exc}")
        with client:
            assert any("streams unicast" in w for w in client.warnings)
            assert len(collect(client, 3)) >= 3
            assert wait_until(lambda: server.keepalives >= 2)


# --------------------------------------------------------------------------- bad streams


def test_malformed_and_foreign_packets_are_counted_not_fatal():
    with (
        NatNetServer(
            poses, rate_hz=300.0, truncate_every=3, foreign_every=4, garbage_every=5
        ) as server,
        NatNetClient.from_url(server.url) as client,
    ):
        assert wait_until(
            lambda: client.stats.malformed_packets >= 2 and client.stats.foreign_packets >= 2
        )
        frames = collect(client, 10)
        assert len(frames) >= 10  # the good frames keep coming
        assert client.last_malformed and "FRAMEOFDATA" in client.last_malformed
        # a truncated frame is a lost frame: seen as a gap in frame numbers
        assert client.stats.dropped_frames >= 1


def test_dropped_frames_are_counted_from_frame_number_gaps():
    with (
        NatNetServer(poses, rate_hz=300.0, drop_every=4) as server,
        NatNetClient.from_url(server.url) as client,
    ):
        frames = collect(client, 30)
        stats = client.stats
    numbers = [f.frame_number for f in frames]
    assert numbers and all(n % 4 != 0 for n in numbers)
    missing = (numbers[-1] - numbers[0] + 1) - len(numbers)
    # gaps before the first collected frame count too, so at least the in-window misses
    assert stats.dropped_frames >= missing > 0
    assert stats.malformed_packets == 0


def test_no_server_is_a_clear_error_quickly():
    silent = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    silent.bind(("127.0.0.1", 0))  # receives CONNECT, never answers
    port = silent.getsockname()[1]
    try:
        with pytest.raises(MocapError) as info:
            NatNetClient.from_url(
                f"natnet://127.0.0.1?mode=unicast&command_port={port}", timeout_s=0.3
            )
    finally:
        silent.close()
    msg = str(info.value)
    assert f"no NatNet server answered at 127.0.0.1:{port} within 0.3 s" in msg
    assert "\n" not in msg


def test_missing_body_names_it_and_lists_present():
    with (
        NatNetServer([[BASE]] * 1000, rate_hz=100.0) as server,
        NatNetClient.from_url(server.url) as client,
    ):
        client.require_bodies(["base"])
        with pytest.raises(MocapError) as info:
            client.require_bodies(["base", "platform"])
    msg = str(info.value)
    assert "'platform'" in msg and "present: base" in msg


def test_data_port_in_use_is_a_clear_error():
    squatter = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)  # no SO_REUSEADDR
    squatter.bind(("", 0))
    port = squatter.getsockname()[1]
    try:
        with pytest.raises(MocapError, match=f"data port {port} .* in use"):
            NatNetClient.from_url(f"natnet://127.0.0.1?data_port={port}", timeout_s=0.3)
    finally:
        squatter.close()


def test_local_address_not_on_this_machine():
    with pytest.raises(InputError, match="local=192.0.2.77 is not an address of this machine"):
        NatNetClient.from_url("natnet://127.0.0.1?mode=unicast&local=192.0.2.77", timeout_s=0.3)


def _fake_server(reply):
    """A one-socket server answering every datagram with ``reply(msg_id)`` (bytes or None)."""
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 0))
    sock.settimeout(0.05)
    stop = threading.Event()

    def run():
        while not stop.is_set():
            try:
                data, addr = sock.recvfrom(65535)
            except OSError:
                continue
            out = reply(P.peek_message_id(data))
            if out is not None:
                sock.sendto(out, addr)

    t = threading.Thread(target=run, daemon=True)
    t.start()

    def close():
        stop.set()
        t.join()
        sock.close()

    return sock.getsockname()[1], close


CAPTURES = Path(__file__).resolve().parents[2] / ".." / "shared" / "natnet-captures"


@pytest.mark.skipif(not CAPTURES.is_dir(), reason="../shared/natnet-captures absent")
def test_real_motive_2_1_packets_through_the_client():
    """A server that answers with the bytes Motive 2.1 really sent (NatNet 3.0)."""
    cap = {n: (CAPTURES / f"{n}_packet_v3.bin").read_bytes() for n in ("serverinfo", "modeldef")}
    frame = (CAPTURES / "mocapframe_packet_v3.bin").read_bytes()
    replies = {
        P.NAT_CONNECT: cap["serverinfo"],
        P.NAT_REQUEST_MODELDEF: cap["modeldef"],
        P.NAT_KEEPALIVE: frame,  # push the captured frame each time the client keeps alive
    }
    port, close = _fake_server(replies.get)
    url = f"natnet://127.0.0.1?mode=unicast&command_port={port}"
    try:
        with NatNetClient.from_url(url, timeout_s=2.0, keepalive_interval_s=0.02) as client:
            assert client.server_info.app_name == "Motive"
            assert client.server_info.app_version == (2, 1, 0, 0)
            assert client.server_info.clock_freq_hz == 3312787
            assert client.natnet_version == (3, 0)
            client.require_bodies(["RaceQuad"])
            frames = collect(client, 1)
            stats = client.stats
    finally:
        close()
    assert frames, "no frame decoded"
    f = frames[0]
    assert f.frame_number == 162734
    assert f.motive_time_s == pytest.approx(1356.12, abs=0.005)
    body = f.bodies["RaceQuad"]
    assert body.body_id == 2 and body.tracking_valid
    assert body.position_m == pytest.approx((0.1744, 1.4471, -0.7343), abs=1e-4)
    assert body.quat_xyzw == pytest.approx((-0.0546, 0.5099, 0.0437, -0.8574), abs=1e-4)
    assert stats.malformed_packets == 0 and stats.foreign_packets == 0


def test_unsupported_server_version_is_refused():
    info = P.ServerInfo("Motive", (1, 10, 0, 0), (2, 9, 0, 0), 0)
    port, close = _fake_server(
        lambda mid: P.build_serverinfo(info) if mid == P.NAT_CONNECT else None
    )
    try:
        with pytest.raises(MocapError, match="NatNet 2.9; this client reads 3.0 to 4.2"):
            NatNetClient.from_url(
                f"natnet://127.0.0.1?mode=unicast&command_port={port}", timeout_s=1.0
            )
    finally:
        close()


def test_serverinfo_without_modeldef_is_a_clear_error():
    info = P.ServerInfo(natnet_version=(4, 1, 0, 0))
    port, close = _fake_server(
        lambda mid: P.build_serverinfo(info) if mid == P.NAT_CONNECT else None
    )
    try:
        with pytest.raises(MocapError, match="sent SERVERINFO but no MODELDEF within 0.5 s"):
            NatNetClient.from_url(
                f"natnet://127.0.0.1?mode=unicast&command_port={port}", timeout_s=0.5
            )
    finally:
        close()


def test_close_is_idempotent_and_poll_after_close_returns():
    with NatNetServer(poses, rate_hz=100.0) as server:
        client = NatNetClient.from_url(server.url)
        client.close()
        client.close()
        assert isinstance(client.poll(timeout_s=5.0), list)  # returns at once after close
        with pytest.raises(MocapError, match="closed"):
            client.connect()
