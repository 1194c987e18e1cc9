"""The live view (``--live`` on ``hsa log``, ``hsa play``, ``hsa sweep``): every message a
recording gets, served as it is written over the Foxglove WebSocket protocol, so the
Foxglove app shows the platform moving during the run.

The server is foxglove-sdk's (the optional extra ``hsa[live]``, imported only here and only
when a live view is asked for). :class:`LiveServer` is a ``recording.writer.LiveSink``:
``RecordingWriter(..., live=server)`` hands it every message, the same JSON bytes on the
same topics with the same schemas and log times as the file, and it logs them on one SDK
channel per topic (created on the topic's first message; ``/tf_static`` at once, and sent
again to every client that subscribes to it, so a viewer that connects late still gets
the Z-up frame). The SDK queues each client's messages and drops the oldest for a client
that does not keep up (``message_backlog_size``): a slow or vanished client never blocks
the recording, and an error inside the SDK is counted (``errors``), never raised into it.

Wiring a command (what ``hsa log`` does)::

    address = live_address(live, live_at)          # cli/common.py's --live / --live-at
    with live_view(address, up_axis=rig.up_axis, quiet=quiet) as server:  # None: no view
        RecordingWriter(out, ..., live=server)

A server that cannot start (the port is taken, the host is not this machine's) is a
one-line :class:`LiveError` (exit 1) before anything moves; a bad address an
``InputError`` (exit 2); foxglove-sdk missing a :class:`LiveError` saying
``pip install 'hsa[live]'``.
"""

from __future__ import annotations

import contextlib
import logging
import re
import sys
import threading
import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from typing import Any

from hsa_cli.errors import HsaError, InputError
from hsa_cli.recording.layouts import TF_STATIC_TOPIC, ZUP_FRAME

DEFAULT_HOST = "127.0.0.1"
DEFAULT_PORT = 8765  # Foxglove's usual WebSocket port
SUBPROTOCOL = "foxglove.sdk.v1"  # what foxglove-sdk 0.30 accepts (docs/live.md)
EXTRA_HINT = "pip install 'hsa[live]'"
BACKLOG = 4096  # messages queued per client before the oldest is dropped (~4 s of a rig)


class _SdkLog(logging.Handler):
    """foxglove-sdk's own log records (through Python logging: 'Error receiving from client
    ...: Connection reset by peer' whenever a viewer tab closes) counted on the servers that
    are up instead of printed amid a run's progress by logging's last-resort handler."""

    def __init__(self) -> None:
        super().__init__(logging.WARNING)
        self.servers: list[LiveServer] = []

    def emit(self, record: logging.LogRecord) -> None:
        for server in list(self.servers):
            server.sdk_notes += 1
            with contextlib.suppress(Exception):
                server.last_sdk_note = record.getMessage()


_SDK_LOG = _SdkLog()


def _watch_sdk_log(server: LiveServer) -> None:
    log = logging.getLogger("foxglove")
    if _SDK_LOG not in log.handlers:
        log.addHandler(_SDK_LOG)
        log.propagate = False  # hsa configures no logging: nothing else would print them
    _SDK_LOG.servers.append(server)


class LiveError(HsaError):
    """The live view cannot be served (no foxglove-sdk, the port taken): exit 1."""


@dataclass(frozen=True)
class LiveAddress:
    """Where the live view listens: host (name or IP) and TCP port (0: any free port)."""

    host: str = DEFAULT_HOST
    port: int = DEFAULT_PORT

    def __str__(self) -> str:
        host = f"[{self.host}]" if ":" in self.host else self.host
        return f"{host}:{self.port}"


_ADDR = re.compile(r"^(?:(?:\[(?P<v6>[0-9A-Fa-f:.]+)\]|(?P<host>[^:\[\]\s]+))?:)?(?P<port>\d+)$")


def parse_live_address(text: str, label: str = "--live-at") -> LiveAddress:
    """``[HOST:]PORT`` (``8765``, ``0.0.0.0:8765``, ``:9000``, ``[::1]:8765``; port 0 =
    any free port) -> LiveAddress; host defaults to 127.0.0.1 (this machine only)."""
    m = _ADDR.match(text.strip())
    if m is None:
        raise InputError(
            f"{label} {text!r}: expected [HOST:]PORT, e.g. 8765, 0.0.0.0:8765 or [::1]:8765"
        )
    port = int(m.group("port"))
    if not 0 <= port <= 65535:
        raise InputError(f"{label} {text!r}: port {port} out of range, expected 0..65535")
    host = m.group("v6") or m.group("host") or DEFAULT_HOST
    return LiveAddress(host, port)


def require_foxglove() -> Any:
    """The foxglove module, or a one-line LiveError saying how to get it."""
    try:
        import foxglove
    except ImportError:
        raise LiveError(
            f"--live needs foxglove-sdk, which is not installed (install the optional extra: "
            f"{EXTRA_HINT})"
        ) from None
    return foxglove


class LiveServer:
    """A running Foxglove WebSocket server fed by recording writers (a ``LiveSink``).

    Start it with :meth:`start`; ``message(topic, schema_name, log_time_ns, data)`` logs
    one message (thread-safe, never raises); :meth:`close` stops the server. ``port`` is
    the port it listens on (the one picked when 0 was asked for), ``url`` the ws:// URL,
    ``messages`` and ``errors`` count what was logged and what the SDK refused.
    """

    def __init__(self, fox: Any, address: LiveAddress, up_axis: str, name: str) -> None:
        from hsa_cli.recording.writer import zup_message

        self._fox = fox
        self._ctx = fox.Context()
        self._lock = threading.Lock()
        self._channels: dict[str, Any] = {}
        self._zup_message = zup_message
        self.up_axis = up_axis
        self.address = address
        self.messages = 0
        self.errors = 0
        self.last_error = ""
        self.sdk_notes = 0  # foxglove-sdk's warnings and errors (clients gone, ...): _SdkLog
        self.last_sdk_note = ""
        self._last_ns = 0
        self._closed = False
        self._static = self._channel(TF_STATIC_TOPIC, "foxglove.FrameTransforms")
        live = self

        from foxglove.websocket import ServerListener

        class _Listener(ServerListener):  # the other callbacks: the protocol's no-ops
            def on_subscribe(self, client: Any, channel: Any) -> None:
                if channel.topic == TF_STATIC_TOPIC:
                    live._send_static()

        try:
            self._server = fox.start_server(
                name=name,
                host=address.host,
                port=address.port,
                context=self._ctx,
                server_listener=_Listener(),
                message_backlog_size=BACKLOG,
            )
        except (RuntimeError, OSError, ValueError, TypeError, OverflowError) as exc:
            why = str(exc).removeprefix("FoxgloveError: ")
            raise LiveError(f"--live {address}: cannot start the live view ({why})") from None
        self.port = int(self._server.port)
        _watch_sdk_log(self)

    @classmethod
    def start(cls, address: LiveAddress, *, up_axis: str = "y", name: str = "hsa") -> LiveServer:
        """Start serving at ``address`` (one-line LiveError when it cannot)."""
        return cls(require_foxglove(), address, up_axis, name)

    @property
    def url(self) -> str:
        host = f"[{self.address.host}]" if ":" in self.address.host else self.address.host
        return f"ws://{host}:{self.port}"

    def _channel(self, topic: str, schema_name: str) -> Any:
        from hsa_cli.recording.layouts import schema_text

        fox = self._fox
        schema = fox.Schema(
            name=schema_name, encoding="jsonschema", data=schema_text(schema_name).encode()
        )
        ch = fox.Channel(topic, schema=schema, message_encoding="json", context=self._ctx)
        self._channels[topic] = ch
        return ch

    def declare_bodies(self, bodies: Sequence[str]) -> None:
        """Make the channels of the rig's bodies now (pose and tracking per body, and /tf),
        before any client connects and before the first frame: a viewer then sees them in
        the first advertise. Made on the first frame instead, all at once, a client that
        subscribed the moment they were advertised once got no message on one of them for
        a whole run (foxglove-sdk 0.30; CI, tests/cli/test_live_cli.py)."""
        from hsa_cli.recording.layouts import TF_TOPIC, pose_topic, tracking_topic

        with self._lock:
            for topic, schema_name in (
                *((pose_topic(b), "foxglove.PoseInFrame") for b in bodies),
                *((tracking_topic(b), "hsa.Tracking") for b in bodies),
                (TF_TOPIC, "foxglove.FrameTransforms"),
            ):
                if topic not in self._channels:
                    self._channel(topic, schema_name)

    def _send_static(self) -> None:
        """The Z-up frame again (for a client that just subscribed), at the latest time."""
        t_ns = self._last_ns or time.time_ns()
        with contextlib.suppress(Exception):
            self._static.log(self._zup_message(t_ns, self.up_axis), log_time=t_ns)

    def message(self, topic: str, schema_name: str, log_time_ns: int, data: bytes) -> None:
        """Log one message as the file got it (a ``LiveSink``); never raises."""
        try:
            ch = self._channels.get(topic)
            if ch is None:
                with self._lock:
                    if self._closed:
                        return
                    ch = self._channels.get(topic) or self._channel(topic, schema_name)
            ch.log(data, log_time=log_time_ns)
            self._last_ns = log_time_ns
            self.messages += 1
        except Exception as exc:  # noqa: BLE001 - the recording comes first
            self.errors += 1
            self.last_error = str(exc)

    def close(self) -> None:
        """Stop the server (clients see it go away). Idempotent."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
        with contextlib.suppress(Exception):
            self._server.stop()
        with contextlib.suppress(ValueError):
            _SDK_LOG.servers.remove(self)
        for ch in self._channels.values():
            with contextlib.suppress(Exception):
                ch.close()

    def __enter__(self) -> LiveServer:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def summary(self) -> dict[str, Any]:
        """What the run's --json says about the live view."""
        return {
            "url": self.url,
            "port": self.port,
            "messages": self.messages,
            "errors": self.errors,
            "sdk_notes": self.sdk_notes,
            "display_frame": ZUP_FRAME,
        }


def announce(server: LiveServer) -> str:
    """The one line a command prints when its live view is up (stderr)."""
    return (
        f"live view: {server.url} (Foxglove: Open connection > Foxglove WebSocket; "
        f"3D panel display frame {ZUP_FRAME})"
    )


@contextlib.contextmanager
def live_view(
    address: LiveAddress | None,
    *,
    up_axis: str = "y",
    quiet: bool = False,
    name: str = "hsa",
    bodies: Sequence[str] = (),
) -> Iterator[LiveServer | None]:
    """A LiveServer for the block (None when ``address`` is None), with the channels of
    ``bodies`` made at once (:meth:`LiveServer.declare_bodies`), announced on stderr unless
    ``quiet``, stopped on the way out whatever happens."""
    if address is None:
        yield None
        return
    server = LiveServer.start(address, up_axis=up_axis, name=name)
    try:
        server.declare_bodies(bodies)
        if not quiet:
            sys.stderr.write(announce(server) + "\n")
            sys.stderr.flush()
        yield server
    finally:
        server.close()


__all__ = [
    "DEFAULT_HOST",
    "DEFAULT_PORT",
    "SUBPROTOCOL",
    "LiveAddress",
    "LiveError",
    "LiveServer",
    "announce",
    "live_view",
    "parse_live_address",
    "require_foxglove",
]
