"""A loopback NatNet server that behaves like Motive, for tests and the simulated rig.

It speaks the real protocol (``hsa_cli.hardware.natnet_packets``, the same builder the tests
use) in NatNet 3.0, 3.1, 4.0, 4.1 or 4.2: it answers CONNECT with SERVERINFO,
REQUEST_MODELDEF with MODELDEF, REQUEST_FRAMEOFDATA with the current frame, notes
KEEPALIVEs, and streams FRAMEOFDATA at ``rate_hz`` from ``frame_source``:

- a callable returning the current ``list[BodyPose]`` or a ``MocapFrame`` (or None to skip a
  tick) -- the simulated rig plugs in here;
- or an iterable (list, iterator) of those: scripted poses, streamed once, in order.

Unicast (default): frames go to every client that sent CONNECT, from the command socket, as
Motive does. Multicast: frames go to ``group:data_port`` on the ``host`` interface.

A scripted source waits for the first CONNECT before it starts (``hold_until_client``), so
a short script is not played to nobody.

Fault options for tests: ``drop_every`` (skip every Nth frame but advance the frame number,
as a lost datagram looks), ``truncate_every`` (send every Nth frame cut in half),
``garbage_every`` / ``foreign_every`` (after every Nth frame also send random bytes / a
non-NatNet datagram), ``client_timeout_s`` (forget unicast clients that stop sending
KEEPALIVE, which is why real clients must send it).
"""

from __future__ import annotations

import contextlib
import random
import selectors
import socket
import threading
import time
from collections import Counter
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass

from hsa_cli.errors import MocapError
from hsa_cli.hardware import natnet_packets as P
from hsa_cli.mocap import BodyPose, MocapFrame

FrameItem = list[BodyPose] | MocapFrame | None
FrameSource = Callable[[], FrameItem] | Iterable[FrameItem]

FOREIGN_DATAGRAM = b"\xef\xbe\xad\xdeM-SEARCH * HTTP/1.1\r\n"  # message id 0xbeef: not NatNet


@dataclass
class _Client:
    address: tuple[str, int]
    last_seen_s: float
    natnet_version: tuple[int, int, int, int]


class NatNetServer:
    """Motive-like NatNet server on loopback. ``start()``/``stop()`` or use as a context
    manager; ``url`` is the natnet:// URL a client should use."""

    def __init__(
        self,
        frame_source: FrameSource,
        *,
        natnet_version: tuple[int, int] = (4, 1),
        rate_hz: float = 120.0,
        host: str = "127.0.0.1",
        command_port: int = 0,
        data_port: int = 0,
        multicast: bool = False,
        group: str = "239.255.42.99",
        bodies: list[tuple[int, str]] | None = None,
        app_name: str = "Motive",
        app_version: tuple[int, int, int, int] = (3, 1, 0, 0),
        clock_freq_hz: int = 10_000_000,
        extra_sections: bool = True,
        drop_every: int = 0,
        truncate_every: int = 0,
        garbage_every: int = 0,
        foreign_every: int = 0,
        client_timeout_s: float | None = None,
        start_frame: int = 1,
        seed: int = 0,
        hold_until_client: bool | None = None,
    ) -> None:
        v = P.version_tuple(natnet_version)
        if v not in P.SUPPORTED_VERSIONS:
            raise ValueError(f"emulator speaks NatNet {P.SUPPORTED_VERSIONS}, not {v}")
        if rate_hz <= 0:
            raise ValueError(f"rate_hz must be > 0, got {rate_hz}")
        self.natnet_version = v
        self.rate_hz = float(rate_hz)
        self.host = host
        self.multicast = multicast
        self.group = group
        self.app_name = app_name
        self.app_version = app_version
        self.clock_freq_hz = clock_freq_hz
        self.extra_sections = extra_sections
        self.drop_every = drop_every
        self.truncate_every = truncate_every
        self.garbage_every = garbage_every
        self.foreign_every = foreign_every
        self.client_timeout_s = client_timeout_s
        self._requested_command_port = command_port
        self._requested_data_port = data_port
        self._rng = random.Random(seed)

        # A script is streamed once, so by default it waits for the first CONNECT rather than
        # playing to nobody; a live source (callable) streams from the start, as Motive does.
        self.hold_until_client = (
            (not callable(frame_source)) if hold_until_client is None else hold_until_client
        )
        self._had_client = False
        if callable(frame_source):
            self._next_item: Callable[[], FrameItem] = frame_source
        else:
            it: Iterator[FrameItem] = iter(frame_source)
            self._next_item = lambda: next(it)
        self._pending: list[FrameItem] = []  # an item read early to learn the bodies
        self._bodies: list[tuple[int, str]] | None = list(bodies) if bodies is not None else None

        self._lock = threading.RLock()
        self._clients: dict[tuple[str, int], _Client] = {}
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self._cmd_sock: socket.socket | None = None
        self._data_sock: socket.socket | None = None
        self._frame_number = start_frame
        self._start_frame = start_frame
        self._models_changed_frames = 0
        self._last_frame: P.FrameOfData | None = None

        # What the server saw and did, for tests and status views.
        self.requests: Counter[int] = Counter()  # message id -> count received
        self.keepalives = 0
        self.bad_requests = 0
        self.frames_sent = 0
        self.frames_dropped = 0
        self.exhausted = False  # a scripted source ran out
        self.error: str | None = None  # set if frame_source raised; streaming then stops
        self.command_port = 0
        self.data_port = 0

    # ------------------------------------------------------------------ lifecycle

    def start(self) -> NatNetServer:
        if self._threads:
            return self
        self._stop.clear()
        cmd = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            cmd.bind((self.host, self._requested_command_port))
        except OSError as exc:
            cmd.close()
            raise MocapError(
                f"NatNet emulator cannot bind {self.host}:{self._requested_command_port}: "
                f"{exc.strerror or exc}"
            ) from exc
        self._cmd_sock = cmd
        self.command_port = cmd.getsockname()[1]
        if self.multicast:
            self._data_sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            self._data_sock.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_TTL, 1)
            self._data_sock.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_LOOP, 1)
            with contextlib.suppress(OSError):  # an interface without multicast: best effort
                self._data_sock.setsockopt(
                    socket.IPPROTO_IP, socket.IP_MULTICAST_IF, socket.inet_aton(self.host)
                )
            self.data_port = self._requested_data_port or _free_udp_port(self.host)
        else:
            self.data_port = self._requested_data_port or 1511
        if self._bodies is None:
            self._learn_bodies()
        for target, name in ((self._command_loop, "cmd"), (self._stream_loop, "stream")):
            t = threading.Thread(target=target, name=f"natnet-emulator-{name}", daemon=True)
            self._threads.append(t)
            t.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        for t in self._threads:
            t.join(timeout=2.0)
        self._threads = []
        for s in (self._cmd_sock, self._data_sock):
            if s is not None:
                s.close()
        self._cmd_sock = self._data_sock = None

    def __enter__(self) -> NatNetServer:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    # ------------------------------------------------------------------ public state

    @property
    def url(self) -> str:
        """The natnet:// URL a client on this machine should use."""
        if self.multicast:
            return (
                f"natnet://{self.host}?mode=multicast&group={self.group}"
                f"&command_port={self.command_port}&data_port={self.data_port}&local={self.host}"
            )
        return (
            f"natnet://{self.host}?mode=unicast&command_port={self.command_port}&local={self.host}"
        )

    @property
    def clients(self) -> list[tuple[str, int]]:
        with self._lock:
            return list(self._clients)

    @property
    def bodies(self) -> list[tuple[int, str]]:
        return list(self._bodies or [])

    def set_bodies(self, bodies: list[tuple[int, str]]) -> None:
        """Change the model list, as adding a rigid body in Motive does: the next frames carry
        the "tracked models changed" flag so clients re-request MODELDEF."""
        with self._lock:
            self._bodies = list(bodies)
            self._models_changed_frames = 5

    def server_info(self) -> P.ServerInfo:
        return P.ServerInfo(
            app_name=self.app_name,
            app_version=self.app_version,
            natnet_version=(*self.natnet_version, 0, 0),
            clock_freq_hz=self.clock_freq_hz,
            data_port=self.data_port,
            multicast=self.multicast,
            multicast_group=self.group,
        )

    def model_def(self) -> P.ModelDef:
        v = self.natnet_version
        rbs, sets = [], []
        for body_id, name in self._bodies or []:
            offsets = [(0.02, 0.0, 0.0), (-0.01, 0.017, 0.0), (-0.01, -0.017, 0.0)]
            rbs.append(
                P.RigidBodyDescription(
                    name,
                    body_id,
                    -1,
                    (0.0, 0.0, 0.0),
                    (0.0, 0.0, 0.0, 1.0),
                    offsets,
                    [0, 0, 0],
                    [f"{name}_{i + 1}" for i in range(3)] if v >= (4, 0) else [],
                )
            )
            sets.append(P.MarkerSetDescription(name, [f"Marker{i + 1}" for i in range(3)]))
        sets.append(
            P.MarkerSetDescription(
                "all", [f"{n}_{i + 1}" for _, n in self._bodies or [] for i in range(3)]
            )
        )
        return P.ModelDef(marker_sets=sets, rigid_bodies=rbs)

    # ------------------------------------------------------------------ command channel

    def _send(self, sock: socket.socket | None, packet: bytes, address: tuple[str, int]) -> None:
        if sock is None:
            return
        with contextlib.suppress(OSError):  # a vanished client must not stop the server
            sock.sendto(packet, address)

    def _command_loop(self) -> None:
        sock = self._cmd_sock
        assert sock is not None
        sel = selectors.DefaultSelector()
        sel.register(sock, selectors.EVENT_READ)
        try:
            while not self._stop.is_set():
                if not sel.select(timeout=0.05):
                    continue
                try:
                    data, addr = sock.recvfrom(65535)
                except OSError:
                    continue
                self._handle_request(data, addr)
        finally:
            sel.close()

    def _handle_request(self, data: bytes, addr: tuple[str, int]) -> None:
        try:
            msg = P.parse_message(data, self.natnet_version)
        except P.NatNetParseError:
            self.bad_requests += 1
            return
        self.requests[msg.message_id] += 1
        now = time.monotonic()
        sock = self._cmd_sock
        if msg.message_id == P.NAT_CONNECT:
            req = msg.body
            with self._lock:
                self._clients[addr] = _Client(addr, now, req.natnet_version)  # type: ignore[attr-defined]
                self._had_client = True
            self._send(sock, P.build_serverinfo(self.server_info()), addr)
        elif msg.message_id == P.NAT_REQUEST_MODELDEF:
            with self._lock:
                model = self.model_def()
            self._send(sock, P.build_modeldef(model, self.natnet_version), addr)
        elif msg.message_id == P.NAT_KEEPALIVE:
            self.keepalives += 1
            with self._lock:
                if addr in self._clients:
                    self._clients[addr].last_seen_s = now
        elif msg.message_id == P.NAT_REQUEST_FRAMEOFDATA:
            if self._last_frame is not None:
                self._send(sock, P.build_frame(self._last_frame, self.natnet_version), addr)
        elif msg.message_id == P.NAT_REQUEST:
            self._send(sock, P.build_response(0), addr)
        elif msg.message_id == P.NAT_DISCONNECT:
            with self._lock:
                self._clients.pop(addr, None)
        else:
            self._send(sock, P.build_unrecognized(), addr)

    # ------------------------------------------------------------------ streaming

    def _learn_bodies(self) -> None:
        """No body list given: read the first frame now to learn names and ids."""
        try:
            item = self._next_item()
        except StopIteration:
            item = None
            self.exhausted = True
        if item is not None:
            self._pending.append(item)
        poses = _poses_of(item)
        self._bodies = [(p.body_id, p.name) for p in poses]

    def _take_item(self) -> FrameItem:
        if self._pending:
            return self._pending.pop(0)
        if self.exhausted:
            return None
        try:
            return self._next_item()
        except StopIteration:
            self.exhausted = True
            return None

    def _stream_loop(self) -> None:
        period_s = 1.0 / self.rate_hz
        next_s = time.monotonic()
        while not self._stop.is_set():
            try:
                self._tick()
            except Exception as exc:  # noqa: BLE001 - a broken source stops the stream, visibly
                self.error = f"frame_source failed: {type(exc).__name__}: {exc}"
                return
            next_s += period_s
            delay_s = next_s - time.monotonic()
            if delay_s < -0.25:  # fell far behind (loaded machine): do not burst to catch up
                next_s = time.monotonic()
                delay_s = 0.0
            self._stop.wait(max(delay_s, 0.0))

    def _tick(self) -> None:
        if self.hold_until_client and not self._had_client:
            return
        item = self._take_item()
        if item is None:
            return
        frame = self._frame_of(item)
        self._last_frame = frame
        n = frame.frame_number - self._start_frame + 1  # 1-based index for the fault options
        self._expire_clients()
        if self.drop_every and n % self.drop_every == 0:
            self.frames_dropped += 1
            return
        packet = P.build_frame(frame, self.natnet_version)
        if self.truncate_every and n % self.truncate_every == 0:
            packet = packet[: len(packet) // 2]
        extras = []
        if self.garbage_every and n % self.garbage_every == 0:
            extras.append(self._rng.randbytes(self._rng.randint(1, 200)))
        if self.foreign_every and n % self.foreign_every == 0:
            extras.append(FOREIGN_DATAGRAM)
        for pkt in (packet, *extras):
            if self.multicast:
                self._send(self._data_sock, pkt, (self.group, self.data_port))
            else:
                for addr in self.clients:
                    self._send(self._cmd_sock, pkt, addr)
        self.frames_sent += 1

    def _expire_clients(self) -> None:
        if self.client_timeout_s is None:
            return
        cutoff = time.monotonic() - self.client_timeout_s
        with self._lock:
            for addr in [a for a, c in self._clients.items() if c.last_seen_s < cutoff]:
                del self._clients[addr]

    def _frame_of(self, item: list[BodyPose] | MocapFrame) -> P.FrameOfData:
        if isinstance(item, MocapFrame):
            poses = list(item.bodies.values())
            frame_number = item.frame_number
            self._frame_number = frame_number + 1
            timestamp_s = item.motive_time_s
        else:
            poses = list(item)
            frame_number = self._frame_number
            self._frame_number += 1
            timestamp_s = (frame_number - self._start_frame) / self.rate_hz
        rbs = [
            P.RigidBodyData(
                p.body_id,
                p.position_m,
                p.quat_xyzw,
                p.mean_error_m,
                P.RIGID_BODY_TRACKING_VALID if p.tracking_valid else 0,
            )
            for p in poses
        ]
        params = 0
        with self._lock:
            if self._models_changed_frames > 0:
                params |= P.FRAME_PARAM_MODELS_CHANGED
                self._models_changed_frames -= 1
        ticks = int(time.perf_counter() * self.clock_freq_hz)
        now_s = time.time()
        frame = P.FrameOfData(
            frame_number=frame_number,
            rigid_bodies=rbs,
            timestamp_s=timestamp_s,
            stamp_camera_mid_exposure=max(ticks - self.clock_freq_hz // 200, 0),
            stamp_data_received=max(ticks - self.clock_freq_hz // 1000, 0),
            stamp_transmit=ticks,
            params=params,
        )
        if self.natnet_version >= (4, 1):
            frame.precision_timestamp_s = int(now_s)
            frame.precision_timestamp_frac = int((now_s % 1.0) * 2**32)
        if self.extra_sections:
            # What Motive also streams by default: marker sets, labeled and unlabeled markers.
            markers = [
                (p.position_m[0] + dx, p.position_m[1], p.position_m[2])
                for p in poses
                for dx in (0.02, -0.01, -0.01)
            ]
            frame.marker_sets = [
                P.MarkerSetData(p.name, markers[3 * i : 3 * i + 3]) for i, p in enumerate(poses)
            ]
            frame.marker_sets.append(P.MarkerSetData("all", markers))
            frame.labeled_markers = [
                P.LabeledMarker((p.body_id << 16) | (k + 1), markers[3 * i + k], 0.012, 10, 0.0002)
                for i, p in enumerate(poses)
                for k in range(3)
            ]
            frame.unlabeled_markers_m = [(0.5, 0.5, 0.0)]
        return frame


def _poses_of(item: FrameItem) -> list[BodyPose]:
    if item is None:
        return []
    if isinstance(item, MocapFrame):
        return list(item.bodies.values())
    return list(item)


def _free_udp_port(host: str) -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind((host, 0))
        return s.getsockname()[1]
