"""The project's own NatNet client: a ``MocapSource`` over OptiTrack Motive's UDP stream.

    with NatNetClient.from_url("natnet://192.168.1.10?mode=unicast") as mocap:
        mocap.require_bodies(["base", "platform"])
        frames = mocap.poll(timeout_s=0.1)

URL: ``natnet://SERVER?local=IP&mode=unicast|multicast&group=239.255.42.99&command_port=1510&data_port=1511``
(defaults as shown, multicast is Motive's default). ``local`` defaults to the address of the
interface that routes to SERVER (what a UDP socket connected to the server would use);
``local=0.0.0.0`` binds every interface.

Source authentication: every datagram is checked against the server it talks to. Command
replies (SERVERINFO, MODELDEF, RESPONSE, ...) must come from ``SERVER:command_port``; frames
from SERVER's address (in unicast also from its command or data port). Anything else is
counted in ``stats.foreign_packets`` (``last_foreign`` says from where) and dropped, so a
datagram from another program cannot inject a pose, swap the bodies or stop the stream.

Receive buffers: ``SO_RCVBUF`` is raised to ``rcvbuf_bytes`` (8 MiB) on every socket, so a
receiver thread that is briefly not scheduled loses nothing; ``rcvbuf_granted`` says what the
OS gave (a warning names the sysctl when it gave less). Drops are reported as frame-number
gaps (``stats.dropped_frames``) and, where the kernel tells (Linux ``/proc/net/udp``), as
datagrams the kernel dropped (``stats.kernel_drops``).

Connection: CONNECT -> SERVERINFO (application, NatNet version, clock frequency; the parser
follows the server's version), REQUEST_MODELDEF -> MODELDEF (rigid-body names <-> ids,
requested again when a frame says "tracked models changed" or carries an unknown id).
A background thread receives datagrams into a queue. In unicast Motive sends frames to the
client's command socket and forgets clients that fall silent, so KEEPALIVE is sent
periodically from that socket; in multicast the data socket joins the group on the data port.

Frames come out of ``poll`` as ``MocapFrame`` with bodies keyed by name; ``host_time_s`` is the
injected clock at receipt, ``motive_time_s`` the frame's own timestamp. ``stats`` counts
frames, frames lost (gaps in frame numbers, queue overflow), malformed packets (a NatNet id
whose body does not parse) and foreign packets (not NatNet, or not from the server).
``close()`` stops and joins the receiver thread, then sends DISCONNECT, then closes: nothing
is sent after DISCONNECT. Socket deadlines use the
wall clock (``time.monotonic``) because the network runs in real time whatever clock is
injected for timestamps.
"""

from __future__ import annotations

import contextlib
import errno
import ipaddress
import os
import selectors
import socket
import sys
import threading
import time
from collections import deque
from dataclasses import dataclass
from urllib.parse import parse_qsl, urlsplit

from hsa_cli.clock import Clock, RealClock
from hsa_cli.errors import InputError, MocapError
from hsa_cli.hardware import natnet_packets as P
from hsa_cli.mocap import BodyDescription, BodyPose, MocapFrame, MocapStats

DEFAULT_GROUP = "239.255.42.99"
DEFAULT_COMMAND_PORT = 1510
DEFAULT_DATA_PORT = 1511
_URL_KEYS = ("local", "mode", "group", "command_port", "data_port")
_RESEND_S = 0.25  # CONNECT / REQUEST_MODELDEF are UDP: resend until answered
_EARLY_FRAMES = 2000  # frames kept while the handshake completes
_MODELDEF_RETRY_S = 0.5  # after "tracked models changed", at most two requests per second
DEFAULT_RCVBUF_BYTES = 8 << 20  # ~8 s of 1000 frames/s with two bodies and markers
ANY_INTERFACE = "0.0.0.0"
_KERNEL_DROPS_EVERY_S = 1.0
_SO_RCVBUFFORCE = getattr(socket, "SO_RCVBUFFORCE", 33 if sys.platform.startswith("linux") else 0)


@dataclass(frozen=True, slots=True)
class NatNetUrl:
    """A parsed natnet:// URL (``local`` "": the interface that routes to the server;
    "0.0.0.0": every interface)."""

    server: str
    local: str = ""
    mode: str = "multicast"
    group: str = DEFAULT_GROUP
    command_port: int = DEFAULT_COMMAND_PORT
    data_port: int = DEFAULT_DATA_PORT

    @property
    def unicast(self) -> bool:
        return self.mode == "unicast"


def parse_natnet_url(url: str) -> NatNetUrl:
    """Parse and check a natnet:// URL; InputError naming the part that is wrong."""
    form = "natnet://SERVER?local=IP&mode=unicast|multicast&group=IP&command_port=N&data_port=N"
    try:
        parts = urlsplit(url)
    except ValueError as exc:
        raise InputError(f"mocap URL {url!r} is not a URL ({exc}); expected {form}") from exc
    if parts.scheme != "natnet":
        raise InputError(f"mocap URL {url!r} must start with natnet://; expected {form}")
    server = parts.hostname or ""
    if not server:
        raise InputError(f"mocap URL {url!r} has no server address; expected {form}")
    if parts.port is not None or parts.path not in ("", "/"):
        raise InputError(
            f"mocap URL {url!r}: give ports as command_port=/data_port= options, not in the "
            "address or path"
        )
    opts: dict[str, str] = {}
    for key, value in parse_qsl(parts.query, keep_blank_values=True):
        if key not in _URL_KEYS:
            raise InputError(
                f"mocap URL {url!r}: unknown option {key!r} (expected {', '.join(_URL_KEYS)})"
            )
        if key in opts:
            raise InputError(f"mocap URL {url!r}: option {key!r} given twice")
        opts[key] = value
    mode = opts.get("mode", "multicast")
    if mode not in ("unicast", "multicast"):
        raise InputError(f"mocap URL {url!r}: mode={mode!r} must be unicast or multicast")
    local = opts.get("local", "")
    if local:
        try:
            ipaddress.IPv4Address(local)
        except ValueError as exc:
            raise InputError(f"mocap URL {url!r}: local={local!r} is not an IPv4 address") from exc
    group = opts.get("group", DEFAULT_GROUP)
    try:
        ok = ipaddress.IPv4Address(group).is_multicast
    except ValueError:
        ok = False
    if not ok:
        raise InputError(
            f"mocap URL {url!r}: group={group!r} is not an IPv4 multicast address (224.0.0.0/4)"
        )
    ports = {}
    for key, default in (("command_port", DEFAULT_COMMAND_PORT), ("data_port", DEFAULT_DATA_PORT)):
        raw = opts.get(key, str(default))
        try:
            port = int(raw)
        except ValueError:
            port = -1
        if not 1 <= port <= 65535:
            raise InputError(f"mocap URL {url!r}: {key}={raw!r} is not a port number 1-65535")
        ports[key] = port
    return NatNetUrl(server, local, mode, group, ports["command_port"], ports["data_port"])


class NatNetClient:
    """NatNet client implementing ``hsa_cli.mocap.MocapSource``.

    ``NatNetClient(config, ...)`` only stores settings; ``connect()`` (or ``from_url``, or
    ``with``) opens sockets, does the handshake and starts the receiver thread.
    """

    def __init__(
        self,
        config: NatNetUrl,
        *,
        clock: Clock | None = None,
        timeout_s: float = 3.0,
        keepalive_interval_s: float = 1.0,
        max_queue: int = 100_000,
        rcvbuf_bytes: int = DEFAULT_RCVBUF_BYTES,
    ) -> None:
        self.config = config
        self.clock: Clock = clock or RealClock()
        self.timeout_s = float(timeout_s)
        self.keepalive_interval_s = float(keepalive_interval_s)
        self.stats = MocapStats()
        self.server_info: P.ServerInfo | None = None
        self.model_def: P.ModelDef | None = None
        self.warnings: list[str] = []
        self.last_malformed: str | None = None  # reason of the latest malformed packet
        self.keepalives_sent = 0
        self.modeldef_requests = 0
        self.overflowed_frames = 0
        self.rcvbuf_bytes = int(rcvbuf_bytes)
        self.rcvbuf_granted: dict[str, int] = {}  # socket ("command", "data") -> bytes
        self.local_address = ""  # the interface address the sockets are bound to
        self.last_foreign: str | None = None  # sender and reason of the latest foreign one
        self.disconnect_sent = False

        self._server_addr: tuple[str, int] | None = None
        self._version: tuple[int, int] | None = None
        self._names_by_id: dict[int, str] = {}
        self._queue: deque[MocapFrame] = deque()
        self._early: deque[tuple[bytes, float]] = deque(maxlen=_EARLY_FRAMES)
        self._max_queue = max_queue
        self._cond = threading.Condition()
        self._stop = threading.Event()
        self._got_info = threading.Event()
        self._got_model = threading.Event()
        self._thread: threading.Thread | None = None
        self._cmd_sock: socket.socket | None = None
        self._data_sock: socket.socket | None = None
        self._last_frame_number: int | None = None
        self._next_keepalive_s = 0.0
        self._send_keepalives = config.unicast
        self._modeldef_wanted = False
        self._last_modeldef_request_s = -1e9
        self._fatal: str | None = None
        self._closed = False
        self._connected = False
        self._server_ip = ""
        self._frame_ports: frozenset[int] = frozenset()
        self._send_lock = threading.Lock()
        self._sending_done = False  # set with DISCONNECT: nothing is sent after it
        self._next_kernel_drops_s = 0.0

    # ------------------------------------------------------------------ construction

    @classmethod
    def from_url(
        cls, url: str, clock: Clock | None = None, timeout_s: float = 3.0, **kwargs: object
    ) -> NatNetClient:
        """Parse ``url``, connect and return a streaming client (MocapError if no server)."""
        return cls(parse_natnet_url(url), clock=clock, timeout_s=timeout_s, **kwargs).connect()  # type: ignore[arg-type]

    def connect(self) -> NatNetClient:
        if self._closed:
            raise MocapError("NatNet client is closed; create a new one")
        if self._connected:
            return self
        cfg = self.config
        try:
            server_ip = socket.gethostbyname(cfg.server)
        except OSError as exc:
            raise InputError(
                f"mocap URL: cannot resolve NatNet server {cfg.server!r} ({exc})"
            ) from exc
        self._server_addr = (server_ip, cfg.command_port)
        self._server_ip = server_ip
        self._frame_ports = frozenset((cfg.command_port, cfg.data_port))
        try:
            self._open_sockets()
            self._thread = threading.Thread(
                target=self._receive_loop, name="natnet-client", daemon=True
            )
            self._thread.start()
            self._handshake()
        except BaseException:
            self.close()
            raise
        self._connected = True
        return self

    def _open_sockets(self) -> None:
        cfg = self.config
        local = cfg.local or _route_address(self._server_ip, cfg.command_port)
        self.local_address = local
        cmd = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._cmd_sock = cmd
        self._grow_rcvbuf(cmd, "command")
        try:
            cmd.bind((local, 0))
        except OSError as exc:
            raise _bind_error(exc, local, 0, "command") from exc
        cmd.setblocking(False)
        if cfg.unicast:
            return
        data = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._data_sock = data
        self._grow_rcvbuf(data, "data")
        # Several NatNet clients on one host share the data port, as NatNetLib allows.
        data.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        # Bound to the group address, the socket only gets datagrams sent to the group (a
        # unicast interface address would get none); where the OS refuses that (Windows),
        # every interface, which the source check below makes safe.
        where = cfg.group if local != ANY_INTERFACE else ""
        try:
            data.bind((where, cfg.data_port))
        except OSError as exc:
            if not where or exc.errno == errno.EADDRINUSE:
                raise _bind_error(exc, where, cfg.data_port, "data") from exc
            try:
                data.bind(("", cfg.data_port))
            except OSError as exc2:
                raise _bind_error(exc2, "", cfg.data_port, "data") from exc2
        mreq = socket.inet_aton(cfg.group) + socket.inet_aton(local)
        try:
            data.setsockopt(socket.IPPROTO_IP, socket.IP_ADD_MEMBERSHIP, mreq)
        except OSError as exc:
            raise MocapError(
                f"cannot join multicast group {cfg.group} on interface {local}: "
                f"{exc.strerror or exc}; set local= to the interface facing Motive or use "
                "mode=unicast"
            ) from exc
        data.setblocking(False)

    def _grow_rcvbuf(self, sock: socket.socket, which: str) -> None:
        """Ask for ``rcvbuf_bytes`` of kernel receive buffer (SO_RCVBUFFORCE where allowed,
        else SO_RCVBUF, which the OS caps); note what was granted."""
        want = self.rcvbuf_bytes
        for opt in (_SO_RCVBUFFORCE, socket.SO_RCVBUF) if want > 0 else ():
            if not opt:
                continue
            try:
                sock.setsockopt(socket.SOL_SOCKET, opt, want)
                break
            except OSError:
                continue
        got = sock.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF)
        if sys.platform.startswith("linux"):
            got //= 2  # Linux reports twice the size asked for (its bookkeeping share)
        self.rcvbuf_granted[which] = got
        if 0 < got < want:
            self.warnings.append(
                f"the OS granted a {got / 2**20:.2f} MiB receive buffer for the NatNet {which} "
                f"socket of the {want / 2**20:.2f} MiB asked for; frames may be dropped under "
                f"load (raise it: sysctl -w net.core.rmem_max={want})"
            )

    def kernel_drops(self) -> int | None:
        """Datagrams the kernel dropped on this client's sockets (full receive buffer), from
        /proc/net/udp; None where the OS does not tell."""
        inodes = set()
        for s in (self._cmd_sock, self._data_sock):
            if s is not None and s.fileno() >= 0:
                with contextlib.suppress(OSError):
                    inodes.add(str(os.fstat(s.fileno()).st_ino))
        if not inodes:
            return None
        try:
            with open("/proc/net/udp", encoding="ascii") as fh:
                lines = fh.read().splitlines()[1:]
        except OSError:
            return None
        total = 0
        for line in lines:
            cols = line.split()
            if len(cols) >= 13 and cols[9] in inodes:
                with contextlib.suppress(ValueError):
                    total += int(cols[-1])
        return total

    def _refresh_kernel_drops(self) -> None:
        n = self.kernel_drops()
        if n is not None:
            self.stats.kernel_drops = n

    def _handshake(self) -> None:
        cfg = self.config
        deadline = time.monotonic() + self.timeout_s
        connect_pkt = P.build_connect(P.ConnectRequest("hsa", (0, 1, 0, 0), (4, 2, 0, 0)))
        while not self._got_info.is_set():
            self._check_fatal()
            if time.monotonic() >= deadline:
                ignored = (
                    f"; ignored {self.stats.foreign_packets} datagram(s) not from the server, "
                    f"last {self.last_foreign}"
                    if self.last_foreign
                    else ""
                )
                raise MocapError(
                    f"no NatNet server answered at {cfg.server}:{cfg.command_port} within "
                    f"{self.timeout_s:g} s (is Motive streaming, in {cfg.mode} mode, and is "
                    f"local={self.local_address or 'any'} the interface facing it?){ignored}"
                )
            self._send(connect_pkt)
            self._got_info.wait(min(_RESEND_S, max(deadline - time.monotonic(), 0.0)))
        info = self.server_info
        assert info is not None
        while not self._got_model.is_set():
            self._check_fatal()
            if time.monotonic() >= deadline:
                raise MocapError(
                    f"NatNet server {info.app_name} at {cfg.server}:{cfg.command_port} sent "
                    f"SERVERINFO but no MODELDEF within {self.timeout_s:g} s"
                )
            self._request_modeldef()
            self._got_model.wait(min(_RESEND_S, max(deadline - time.monotonic(), 0.0)))

    # ------------------------------------------------------------------ MocapSource

    def poll(self, timeout_s: float = 0.0) -> list[MocapFrame]:
        """Frames received since the last call, oldest first; waits up to ``timeout_s`` for
        at least one. MocapError if the receiver stopped on an error."""
        deadline = time.monotonic() + max(timeout_s, 0.0)
        with self._cond:
            while not self._queue and not self._closed and self._fatal is None:
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    break
                self._cond.wait(remaining)
            frames = list(self._queue)
            self._queue.clear()
        self._check_fatal()
        return frames

    def body_names(self) -> list[str]:
        """Rigid-body names in the server's MODELDEF, by id."""
        return [self._names_by_id[i] for i in sorted(self._names_by_id)]

    def body_descriptions(self) -> list[BodyDescription]:
        """The rigid bodies of the server's latest MODELDEF, in its order: name, Motive id,
        parent id and marker count (``hsa mocap bodies``)."""
        model = self.model_def
        if model is None:
            return []
        return [
            BodyDescription(rb.name, rb.body_id, rb.parent_id, len(rb.marker_offsets_m))
            for rb in model.rigid_bodies
        ]

    def require_bodies(self, names: list[str] | tuple[str, ...]) -> None:
        """MocapError naming any of ``names`` absent from MODELDEF, listing those present."""
        present = self.body_names()
        missing = [n for n in names if n not in present]
        if missing:
            which = ", ".join(repr(n) for n in missing)
            raise MocapError(
                f"rigid bod{'y' if len(missing) == 1 else 'ies'} {which} not in the NatNet "
                f"server's MODELDEF (present: {', '.join(present) or 'none'}); create "
                "it in Motive or fix the body names in the rig config"
            )

    @property
    def natnet_version(self) -> tuple[int, int] | None:
        return self._version

    @property
    def command_address(self) -> tuple[str, int] | None:
        """(IP, port) the command socket is bound to (where unicast frames arrive)."""
        if self._cmd_sock is None or self._cmd_sock.fileno() < 0:
            return None
        return self._cmd_sock.getsockname()

    def close(self) -> None:
        """Stop and join the receiver thread, then say DISCONNECT (when the server streams
        to us by unicast), then close the sockets; nothing is sent after DISCONNECT.
        Idempotent."""
        if self._closed:
            return
        self._closed = True
        self._stop.set()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout=2.0)
        with contextlib.suppress(Exception):
            self._refresh_kernel_drops()
        with self._send_lock:
            if self._got_info.is_set() and self._send_keepalives:
                self._send_locked(P.build_disconnect())
                self.disconnect_sent = True
            self._sending_done = True
        for s in (self._cmd_sock, self._data_sock):
            if s is not None:
                s.close()
        with self._cond:
            self._cond.notify_all()

    def __enter__(self) -> NatNetClient:
        return self.connect()

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __del__(self) -> None:
        with contextlib.suppress(Exception):
            self.close()

    # ------------------------------------------------------------------ receiver

    def _send(self, packet: bytes) -> None:
        with self._send_lock:
            if not self._sending_done:
                self._send_locked(packet)

    def _send_locked(self, packet: bytes) -> None:
        if self._cmd_sock is None or self._server_addr is None:
            return
        with contextlib.suppress(OSError):  # UDP: a failed send looks like a lost datagram
            self._cmd_sock.sendto(packet, self._server_addr)

    def _request_modeldef(self) -> None:
        self._last_modeldef_request_s = time.monotonic()
        self.modeldef_requests += 1
        self._send(P.build_request_modeldef())

    def _check_fatal(self) -> None:
        if self._fatal is not None:
            raise MocapError(self._fatal)

    def _receive_loop(self) -> None:
        sel = selectors.DefaultSelector()
        try:
            for s in (self._cmd_sock, self._data_sock):
                if s is not None:
                    sel.register(s, selectors.EVENT_READ)
            while not self._stop.is_set():
                for key, _ in sel.select(timeout=0.05):
                    self._drain(key.fileobj)  # type: ignore[arg-type]
                self._housekeeping()
        except Exception as exc:  # noqa: BLE001 - reported to the caller through poll()
            self._fatal = f"NatNet receiver stopped: {type(exc).__name__}: {exc}"
            with self._cond:
                self._cond.notify_all()
        finally:
            sel.close()

    def _drain(self, sock: socket.socket) -> None:
        on_data_socket = sock is self._data_sock
        peer = self._server_addr
        now = self.clock.now
        for _ in range(1000):  # bounded, so housekeeping (KEEPALIVE) still runs under a flood
            if self._stop.is_set():
                return
            try:
                data, addr = sock.recvfrom(65535)
            except (BlockingIOError, InterruptedError):
                return
            except OSError:
                if self._stop.is_set():
                    return
                continue  # e.g. ICMP port unreachable reported on the socket: keep going
            if addr != peer and not self._frame_sender(data, addr, on_data_socket):
                continue
            self._handle(data, now())

    def _frame_sender(self, data: bytes, addr: tuple[str, int], on_data_socket: bool) -> bool:
        """A datagram not from SERVER:command_port: accepted only if it is a frame from the
        server's address (multicast data socket: any port; unicast: its data port).
        Otherwise counted as foreign and dropped."""
        if (
            addr[0] == self._server_ip
            and P.peek_message_id(data) == P.NAT_FRAMEOFDATA
            and (on_data_socket or addr[1] in self._frame_ports)
        ):
            return True
        self.stats.foreign_packets += 1
        self.last_foreign = (
            f"from {addr[0]}:{addr[1]}, not the NatNet server "
            f"{self._server_ip}:{self.config.command_port}"
        )
        return False

    def _housekeeping(self) -> None:
        if self._stop.is_set():
            return
        now = time.monotonic()
        if now >= self._next_kernel_drops_s:
            self._next_kernel_drops_s = now + _KERNEL_DROPS_EVERY_S
            self._refresh_kernel_drops()
        if self._send_keepalives and self._got_info.is_set() and now >= self._next_keepalive_s:
            self._send(P.build_keepalive())
            self.keepalives_sent += 1
            self._next_keepalive_s = now + self.keepalive_interval_s
        if self._modeldef_wanted and now - self._last_modeldef_request_s >= _MODELDEF_RETRY_S:
            self._request_modeldef()

    def _handle(self, data: bytes, host_time_s: float) -> None:
        msg_id = P.peek_message_id(data)
        if msg_id is None or msg_id not in P.MESSAGE_NAMES:
            self.stats.foreign_packets += 1
            self.last_foreign = "not a NatNet message"
            return
        if msg_id == P.NAT_FRAMEOFDATA and not self._got_model.is_set():
            # Layout (SERVERINFO) or names (MODELDEF) not known yet: keep the datagram and
            # replay it once they are, so the first frames of a stream are not lost.
            self._early.append((data, host_time_s))
            return
        if msg_id == P.NAT_MODELDEF and self._version is None:
            return  # not asked for yet; we request MODELDEF after SERVERINFO
        try:
            msg = P.parse_message(data, self._version or (4, 1))
        except P.NatNetParseError as exc:
            self.stats.malformed_packets += 1
            self.last_malformed = f"{P.MESSAGE_NAMES[msg_id]}: {exc}"
            return
        if msg.message_id == P.NAT_FRAMEOFDATA:
            self._on_frame(msg.body, host_time_s)  # type: ignore[arg-type]
        elif msg.message_id == P.NAT_MODELDEF:
            model: P.ModelDef = msg.body  # type: ignore[assignment]
            self.model_def = model
            self._names_by_id = model.body_names_by_id()
            self._modeldef_wanted = False
            if not self._got_model.is_set():
                self._got_model.set()
                early = list(self._early)
                self._early.clear()
                for raw, t in early:
                    self._handle(raw, t)
        elif msg.message_id == P.NAT_SERVERINFO:
            self._on_serverinfo(msg.body)  # type: ignore[arg-type]

    def _on_serverinfo(self, info: P.ServerInfo) -> None:
        v = P.version_tuple(info.natnet_version)
        if v < (3, 0) or v[0] > 4:
            self._fatal = (
                f"NatNet server {info.app_name} {'.'.join(map(str, info.app_version))} streams "
                f"NatNet {v[0]}.{v[1]}; this client reads 3.0 to 4.2 (update Motive, or set "
                "its streaming bitstream version)"
            )
        else:
            self._version = min(v, (4, 2)) if v[0] == 4 else v  # later 4.x: 4.2's layout
        if info.data_port:
            self._frame_ports = frozenset((self.config.command_port, info.data_port))
        # SERVERINFO says how Motive transmits; note disagreements with the URL (once).
        cfg = self.config
        if self.server_info is None:
            if not cfg.unicast and not info.multicast:
                # Frames will come to the command socket, which we read anyway; keep the
                # subscription alive as a unicast client must.
                self._send_keepalives = True
                self.warnings.append(
                    "Motive streams unicast but the URL says mode=multicast: reading frames "
                    "from the command socket and sending KEEPALIVE"
                )
            elif cfg.unicast and info.multicast:
                self.warnings.append(
                    f"Motive streams multicast to {info.multicast_group}:{info.data_port} but "
                    "the URL says mode=unicast: frames may not arrive; use mode=multicast"
                )
            elif not cfg.unicast and info.multicast_group != cfg.group:
                self.warnings.append(
                    f"Motive streams to multicast group {info.multicast_group}, "
                    f"URL says {cfg.group}"
                )
        self.server_info = info
        self._got_info.set()
        with self._cond:
            self._cond.notify_all()

    def _on_frame(self, f: P.FrameOfData, host_time_s: float) -> None:
        last = self._last_frame_number
        if last is not None:
            if f.frame_number == last:
                return  # duplicate (unicast and multicast both delivering)
            if f.frame_number > last + 1:
                self.stats.dropped_frames += f.frame_number - last - 1
        self._last_frame_number = f.frame_number
        if f.tracked_models_changed:
            self._modeldef_wanted = True
        bodies: dict[str, BodyPose] = {}
        for rb in f.rigid_bodies:
            name = self._names_by_id.get(rb.body_id)
            if name is None:
                name = f"body_{rb.body_id}"
                self._modeldef_wanted = True
            valid = rb.tracking_valid
            if not valid:
                self.stats.untracked_samples += 1
            bodies[name] = BodyPose(
                name, rb.body_id, rb.position_m, rb.quat_xyzw, valid, rb.mean_error_m
            )
        frame = MocapFrame(f.frame_number, f.timestamp_s, host_time_s, bodies)
        self.stats.frames += 1
        with self._cond:
            if len(self._queue) >= self._max_queue:
                self._queue.popleft()  # the consumer is not keeping up: lose the oldest
                self.overflowed_frames += 1
                self.stats.dropped_frames += 1
            self._queue.append(frame)
            self._cond.notify_all()


def _route_address(server_ip: str, port: int) -> str:
    """The local address the OS would send from to reach ``server_ip`` (no packet is sent:
    connecting a UDP socket only picks the route)."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe:
        try:
            probe.connect((server_ip, port))
            return probe.getsockname()[0]
        except OSError as exc:
            raise MocapError(
                f"no route from this machine to the NatNet server {server_ip} "
                f"({exc.strerror or exc}); check the network, or set local= to the interface "
                "facing Motive"
            ) from exc


def _bind_error(exc: OSError, host: str, port: int, which: str) -> HsaErrorType:
    where = f"{host if host not in ('', ANY_INTERFACE) else 'any interface'}:{port}"
    if exc.errno == errno.EADDRINUSE:
        return MocapError(
            f"NatNet {which} port {port} on {where} is in use by another program (another "
            "NatNet client or Motive itself on this machine?); close it or choose another port"
        )
    if exc.errno == errno.EADDRNOTAVAIL:
        return InputError(f"mocap URL: local={host} is not an address of this machine")
    return MocapError(f"cannot open NatNet {which} socket on {where}: {exc.strerror or exc}")


HsaErrorType = MocapError | InputError
