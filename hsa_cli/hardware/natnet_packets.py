"""NatNet wire format: one builder and one parser, shared by the client, the emulator and tests.

Pure functions over bytes, no sockets. Every NatNet datagram is a 4-byte header
(``uint16 message_id``, ``uint16 payload_size``, little-endian) and a payload. Layouts follow
OptiTrack's NatNet SDK (PacketClient.cpp, NatNetClient.py) and were checked against real
Motive 2.1 / NatNet 3.0 captures:

- SERVERINFO (sSender_Server): app name char[256], app version u8[4], NatNet version u8[4],
  high-resolution clock frequency u64, data port u16, multicast u8, multicast group u8[4].
- MODELDEF: i32 dataset count, then per dataset i32 type (0 marker set, 1 rigid body,
  2 skeleton, 3 force plate, 4 device, 5 camera, 6 asset) and, from NatNet 4.1, an i32 byte
  size of the dataset. Rigid-body descriptions carry marker offsets and labels from 3.0,
  marker names from 4.0 and a rotation quaternion from 4.2.
- FRAMEOFDATA: frame number, marker sets, unlabeled ("other") markers, rigid bodies,
  skeletons, assets (4.1+), labeled markers, force plates, devices, then the suffix:
  timecode, timecode sub, timestamp (f64 s), three u64 high-resolution stamps (camera
  mid-exposure, data received, transmit; 3.0+), precision timestamp seconds and fraction
  (4.1+), i16 params (0x01 recording, 0x02 tracked models changed) and an i32 end tag.
  From 4.1 every section is ``i32 count, i32 byte size, data``; the parser decodes each
  section inside its declared size and always resumes at the declared end, so a section it
  cannot decode (other than rigid bodies) is skipped, not fatal.

Supported versions: 3.0, 3.1, 4.0, 4.1, 4.2 (3.1 shares 3.0's layout). Positions are metres,
quaternions (x, y, z, w), as Motive streams them. Parsing raises only ``NatNetParseError``;
every count is checked against the bytes left before any loop, so malformed input can
neither raise anything else nor make the parser loop for long.
"""

from __future__ import annotations

import socket
import struct
from dataclasses import dataclass, field

from hsa_cli.errors import MocapError

# Message ids (NatNet SDK).
NAT_CONNECT = 0
NAT_SERVERINFO = 1
NAT_REQUEST = 2
NAT_RESPONSE = 3
NAT_REQUEST_MODELDEF = 4
NAT_MODELDEF = 5
NAT_REQUEST_FRAMEOFDATA = 6
NAT_FRAMEOFDATA = 7
NAT_MESSAGESTRING = 8
NAT_DISCONNECT = 9
NAT_KEEPALIVE = 10
NAT_UNRECOGNIZED_REQUEST = 100

MESSAGE_NAMES = {
    NAT_CONNECT: "CONNECT",
    NAT_SERVERINFO: "SERVERINFO",
    NAT_REQUEST: "REQUEST",
    NAT_RESPONSE: "RESPONSE",
    NAT_REQUEST_MODELDEF: "REQUEST_MODELDEF",
    NAT_MODELDEF: "MODELDEF",
    NAT_REQUEST_FRAMEOFDATA: "REQUEST_FRAMEOFDATA",
    NAT_FRAMEOFDATA: "FRAMEOFDATA",
    NAT_MESSAGESTRING: "MESSAGESTRING",
    NAT_DISCONNECT: "DISCONNECT",
    NAT_KEEPALIVE: "KEEPALIVE",
    NAT_UNRECOGNIZED_REQUEST: "UNRECOGNIZED_REQUEST",
}

# Dataset types in MODELDEF.
DS_MARKER_SET = 0
DS_RIGID_BODY = 1
DS_SKELETON = 2
DS_FORCE_PLATE = 3
DS_DEVICE = 4
DS_CAMERA = 5
DS_ASSET = 6

SUPPORTED_VERSIONS: tuple[tuple[int, int], ...] = ((3, 0), (3, 1), (4, 0), (4, 1), (4, 2))
MAX_PAYLOAD_BYTES = 0xFFFF  # the header's size field is a uint16

FRAME_PARAM_RECORDING = 0x01
FRAME_PARAM_MODELS_CHANGED = 0x02
RIGID_BODY_TRACKING_VALID = 0x01

Vec3 = tuple[float, float, float]
Quat = tuple[float, float, float, float]
Version4 = tuple[int, int, int, int]


class NatNetParseError(MocapError):
    """A datagram that is not a well-formed NatNet packet for the version in use."""


# --------------------------------------------------------------------------- structures


@dataclass(frozen=True, slots=True)
class ConnectRequest:
    """A client's CONNECT payload (sSender): who it is and the NatNet version it speaks."""

    app_name: str = "hsa"
    app_version: Version4 = (0, 1, 0, 0)
    natnet_version: Version4 = (4, 1, 0, 0)


@dataclass(frozen=True, slots=True)
class ServerInfo:
    """SERVERINFO: the server application and how it streams."""

    app_name: str = "Motive"
    app_version: Version4 = (3, 1, 0, 0)
    natnet_version: Version4 = (4, 1, 0, 0)
    clock_freq_hz: int = 0
    data_port: int = 1511
    multicast: bool = True
    multicast_group: str = "239.255.42.99"


@dataclass(slots=True)
class RigidBodyDescription:
    """One rigid body in MODELDEF (offsets in metres, in the body's parent frame)."""

    name: str
    body_id: int
    parent_id: int = -1
    offset_m: Vec3 = (0.0, 0.0, 0.0)
    rotation_xyzw: Quat = (0.0, 0.0, 0.0, 1.0)  # sent from NatNet 4.2
    marker_offsets_m: list[Vec3] = field(default_factory=list)
    marker_labels: list[int] = field(default_factory=list)
    marker_names: list[str] = field(default_factory=list)  # sent from NatNet 4.0


@dataclass(slots=True)
class MarkerSetDescription:
    name: str
    marker_names: list[str] = field(default_factory=list)


@dataclass(slots=True)
class SkeletonDescription:
    name: str
    skeleton_id: int
    bones: list[RigidBodyDescription] = field(default_factory=list)


@dataclass(slots=True)
class CameraDescription:
    name: str
    position_m: Vec3 = (0.0, 0.0, 0.0)
    quat_xyzw: Quat = (0.0, 0.0, 0.0, 1.0)


@dataclass(slots=True)
class ModelDef:
    """MODELDEF: what the server streams. Datasets not decoded (force plates, devices,
    assets, unknown types) are kept whole as ``(type, raw bytes)`` in ``other``."""

    marker_sets: list[MarkerSetDescription] = field(default_factory=list)
    rigid_bodies: list[RigidBodyDescription] = field(default_factory=list)
    skeletons: list[SkeletonDescription] = field(default_factory=list)
    cameras: list[CameraDescription] = field(default_factory=list)
    other: list[tuple[int, bytes]] = field(default_factory=list)

    def body_names_by_id(self) -> dict[int, str]:
        return {rb.body_id: rb.name for rb in self.rigid_bodies}


@dataclass(slots=True)
class RigidBodyData:
    """One rigid body sample in a frame."""

    body_id: int
    position_m: Vec3
    quat_xyzw: Quat
    mean_error_m: float = 0.0
    params: int = RIGID_BODY_TRACKING_VALID

    @property
    def tracking_valid(self) -> bool:
        return bool(self.params & RIGID_BODY_TRACKING_VALID)


@dataclass(slots=True)
class MarkerSetData:
    name: str
    markers_m: list[Vec3] = field(default_factory=list)


@dataclass(slots=True)
class SkeletonData:
    skeleton_id: int
    bones: list[RigidBodyData] = field(default_factory=list)


@dataclass(slots=True)
class LabeledMarker:
    marker_id: int  # model id in the high 16 bits, marker id in the low 16 bits
    position_m: Vec3
    size_m: float = 0.0
    params: int = 0
    residual_m: float = 0.0


@dataclass(slots=True)
class AssetData:
    asset_id: int
    bones: list[RigidBodyData] = field(default_factory=list)
    markers: list[LabeledMarker] = field(default_factory=list)


@dataclass(slots=True)
class AnalogData:
    """A force plate or device: per channel, the sub-frame samples of this frame."""

    device_id: int
    channels: list[list[float]] = field(default_factory=list)


@dataclass(slots=True)
class FrameOfData:
    """FRAMEOFDATA. ``assets`` and the precision timestamp exist on the wire from 4.1 only;
    builders for older versions leave them out and parsers leave them empty/zero."""

    frame_number: int
    rigid_bodies: list[RigidBodyData] = field(default_factory=list)
    marker_sets: list[MarkerSetData] = field(default_factory=list)
    unlabeled_markers_m: list[Vec3] = field(default_factory=list)
    skeletons: list[SkeletonData] = field(default_factory=list)
    assets: list[AssetData] = field(default_factory=list)
    labeled_markers: list[LabeledMarker] = field(default_factory=list)
    force_plates: list[AnalogData] = field(default_factory=list)
    devices: list[AnalogData] = field(default_factory=list)
    timecode: int = 0
    timecode_sub: int = 0
    timestamp_s: float = 0.0
    stamp_camera_mid_exposure: int = 0
    stamp_data_received: int = 0
    stamp_transmit: int = 0
    precision_timestamp_s: int = 0
    precision_timestamp_frac: int = 0
    params: int = 0
    # Sections (4.1+) that were skipped by their byte size because they did not decode.
    skipped_sections: list[str] = field(default_factory=list, compare=False)

    @property
    def is_recording(self) -> bool:
        return bool(self.params & FRAME_PARAM_RECORDING)

    @property
    def tracked_models_changed(self) -> bool:
        return bool(self.params & FRAME_PARAM_MODELS_CHANGED)


@dataclass(frozen=True, slots=True)
class Message:
    """A parsed datagram: its id and body (type depends on the id; raw bytes if unknown)."""

    message_id: int
    body: object


# --------------------------------------------------------------------------- versions


def version_tuple(version: tuple[int, ...]) -> tuple[int, int]:
    """(major, minor) of a NatNet version given as 2 or 4 numbers."""
    if len(version) < 2:
        raise ValueError(f"NatNet version needs major and minor, got {version!r}")
    return int(version[0]), int(version[1])


def _check_version(version: tuple[int, ...]) -> tuple[int, int]:
    v = version_tuple(version)
    if v < (3, 0) or v[0] > 4:
        supported = ", ".join(f"{a}.{b}" for a, b in SUPPORTED_VERSIONS)
        raise NatNetParseError(f"NatNet {v[0]}.{v[1]} is not supported (supported: {supported})")
    return v


def _sized(v: tuple[int, int]) -> bool:
    """From NatNet 4.1 frame sections and MODELDEF datasets carry their byte size."""
    return v >= (4, 1)


# --------------------------------------------------------------------------- reader

_HDR = struct.Struct("<HH")
_I32 = struct.Struct("<i")
_U32 = struct.Struct("<I")
_I16 = struct.Struct("<h")
_F32 = struct.Struct("<f")
_F64 = struct.Struct("<d")
_U64 = struct.Struct("<Q")
_V3 = struct.Struct("<3f")
_Q4 = struct.Struct("<4f")
_RB = struct.Struct("<i3f4ffh")  # id, position, quaternion, mean error, params: 38 bytes
_LM = struct.Struct("<i3ffhf")  # id, position, size, params, residual: 26 bytes
_SUFFIX_30 = struct.Struct("<IIdQQQ")  # timecode, sub, timestamp, three high-res stamps
_RB_DESC_HEAD = struct.Struct("<ii3f")  # id, parent id, offset
_PREC = struct.Struct("<II")


class _Reader:
    """Bounds-checked little-endian reader over ``buf[pos:end]``."""

    __slots__ = ("buf", "pos", "end")

    def __init__(self, buf: bytes, pos: int = 0, end: int | None = None) -> None:
        self.buf = buf
        self.pos = pos
        self.end = len(buf) if end is None else end

    @property
    def remaining(self) -> int:
        return self.end - self.pos

    def need(self, n: int, what: str) -> None:
        if n < 0 or n > self.end - self.pos:
            raise NatNetParseError(
                f"truncated {what}: needs {n} bytes at offset {self.pos}, "
                f"{self.end - self.pos} left"
            )

    def unpack(self, st: struct.Struct, what: str) -> tuple:
        if st.size > self.end - self.pos:
            self.need(st.size, what)
        v = st.unpack_from(self.buf, self.pos)
        self.pos += st.size
        return v

    def i32(self, what: str) -> int:
        return self.unpack(_I32, what)[0]

    def count(self, what: str, min_item_bytes: int) -> int:
        """An i32 count, refused if negative or if that many items cannot fit."""
        n = self.i32(f"{what} count")
        if n < 0 or n * min_item_bytes > self.end - self.pos:
            raise NatNetParseError(
                f"{what} count {n} is impossible with {self.end - self.pos} bytes left"
            )
        return n

    def cstr(self, what: str) -> str:
        idx = self.buf.find(b"\0", self.pos, self.end)
        if idx < 0:
            raise NatNetParseError(f"unterminated string for {what} at offset {self.pos}")
        s = self.buf[self.pos : idx].decode("utf-8", "replace")
        self.pos = idx + 1
        return s

    def sub(self, n: int, what: str) -> _Reader:
        self.need(n, what)
        r = _Reader(self.buf, self.pos, self.pos + n)
        self.pos += n
        return r

    def skip(self, n: int, what: str) -> None:
        self.need(n, what)
        self.pos += n


def _as_bytes(data: bytes | bytearray | memoryview) -> bytes:
    return data if isinstance(data, bytes) else bytes(data)


# --------------------------------------------------------------------------- header


def build_packet(message_id: int, payload: bytes = b"") -> bytes:
    """Header + payload. ValueError if the payload does not fit the uint16 size field."""
    if len(payload) > MAX_PAYLOAD_BYTES:
        raise ValueError(f"NatNet payload of {len(payload)} bytes exceeds {MAX_PAYLOAD_BYTES}")
    return _HDR.pack(message_id, len(payload)) + payload


def peek_message_id(data: bytes | bytearray | memoryview) -> int | None:
    """The message id of a datagram, or None if it is shorter than a header."""
    if len(data) < 4:
        return None
    return _HDR.unpack_from(data)[0]


def split_packet(data: bytes | bytearray | memoryview) -> tuple[int, bytes]:
    """(message_id, payload); the size field must match the datagram exactly."""
    data = _as_bytes(data)
    if len(data) < 4:
        raise NatNetParseError(f"datagram of {len(data)} bytes is shorter than a NatNet header")
    message_id, size = _HDR.unpack_from(data)
    if size != len(data) - 4:
        raise NatNetParseError(
            f"{MESSAGE_NAMES.get(message_id, f'message {message_id}')} length field says "
            f"{size} bytes but the datagram carries {len(data) - 4}"
        )
    return message_id, data[4:]


# --------------------------------------------------------------------------- small messages


def _name256(name: str) -> bytes:
    raw = name.encode("utf-8")[:255]
    return raw + b"\0" * (256 - len(raw))


def _ver4(v: tuple[int, ...]) -> bytes:
    vals = (tuple(int(x) for x in v) + (0, 0, 0, 0))[:4]
    return bytes(vals)


def build_connect(request: ConnectRequest | None = None) -> bytes:
    """CONNECT as NatNetLib sends it: sSender (name[256], version[4], NatNet version[4])."""
    r = request or ConnectRequest()
    return build_packet(
        NAT_CONNECT, _name256(r.app_name) + _ver4(r.app_version) + _ver4(r.natnet_version)
    )


def parse_connect(payload: bytes) -> ConnectRequest:
    """CONNECT payload. Also accepts the SDK Python sample's form ("Ping", version at 265)."""
    payload = _as_bytes(payload)
    if len(payload) == 0:
        return ConnectRequest(app_name="", app_version=(0, 0, 0, 0), natnet_version=(0, 0, 0, 0))
    name = payload[:256].split(b"\0", 1)[0].decode("utf-8", "replace")
    app = tuple(payload[256:260]) if len(payload) >= 260 else (0, 0, 0, 0)
    nat = tuple(payload[260:264]) if len(payload) >= 264 else (0, 0, 0, 0)
    if not any(nat) and len(payload) >= 269:
        nat = tuple(payload[265:269])
    return ConnectRequest(app_name=name, app_version=app, natnet_version=nat)  # type: ignore[arg-type]


def build_serverinfo(info: ServerInfo) -> bytes:
    payload = (
        _name256(info.app_name)
        + _ver4(info.app_version)
        + _ver4(info.natnet_version)
        + struct.pack("<QHB", info.clock_freq_hz, info.data_port, 1 if info.multicast else 0)
        + socket.inet_aton(info.multicast_group)
    )
    return build_packet(NAT_SERVERINFO, payload)


def parse_serverinfo(payload: bytes) -> ServerInfo:
    """SERVERINFO payload; connection fields default when an old server omits them."""
    payload = _as_bytes(payload)
    if len(payload) < 264:
        raise NatNetParseError(f"SERVERINFO of {len(payload)} bytes is shorter than 264")
    name = payload[:256].split(b"\0", 1)[0].decode("utf-8", "replace")
    app = tuple(payload[256:260])
    nat = tuple(payload[260:264])
    if len(payload) >= 279:
        clock, port, mc = struct.unpack_from("<QHB", payload, 264)
        group = socket.inet_ntoa(payload[275:279])
        return ServerInfo(name, app, nat, clock, port, bool(mc), group)  # type: ignore[arg-type]
    return ServerInfo(name, app, nat, 0)  # type: ignore[arg-type]


def build_request_modeldef() -> bytes:
    return build_packet(NAT_REQUEST_MODELDEF)


def build_request_frame() -> bytes:
    return build_packet(NAT_REQUEST_FRAMEOFDATA)


def build_keepalive() -> bytes:
    return build_packet(NAT_KEEPALIVE)


def build_disconnect() -> bytes:
    return build_packet(NAT_DISCONNECT)


def build_unrecognized() -> bytes:
    return build_packet(NAT_UNRECOGNIZED_REQUEST)


def build_request(command: str) -> bytes:
    """NAT_REQUEST: a text command ("TimelinePlay", "Bitstream,4.1", ...)."""
    return build_packet(NAT_REQUEST, command.encode("utf-8") + b"\0")


def build_message_string(text: str) -> bytes:
    return build_packet(NAT_MESSAGESTRING, text.encode("utf-8") + b"\0")


def build_response(value: int | str) -> bytes:
    """NAT_RESPONSE: a 4-byte int code or a NUL-terminated string."""
    if isinstance(value, int):
        return build_packet(NAT_RESPONSE, _I32.pack(value))
    return build_packet(NAT_RESPONSE, value.encode("utf-8") + b"\0")


def _parse_text(payload: bytes, what: str) -> str:
    return payload.split(b"\0", 1)[0].decode("utf-8", "replace")


# --------------------------------------------------------------------------- MODELDEF


def _pack_cstr(s: str) -> bytes:
    raw = s.encode("utf-8")
    if b"\0" in raw:
        raise ValueError(f"NatNet names cannot contain NUL: {s!r}")
    return raw + b"\0"


def _build_rb_desc(rb: RigidBodyDescription, v: tuple[int, int]) -> bytes:
    n = len(rb.marker_offsets_m)
    if len(rb.marker_labels) not in (0, n) or (v >= (4, 0) and len(rb.marker_names) not in (0, n)):
        raise ValueError(
            f"rigid body {rb.name!r}: marker offsets, labels and names differ in length"
        )
    out = [_pack_cstr(rb.name), struct.pack("<ii3f", rb.body_id, rb.parent_id, *rb.offset_m)]
    if v >= (4, 2):
        out.append(_Q4.pack(*rb.rotation_xyzw))
    out.append(_I32.pack(n))
    out.extend(_V3.pack(*p) for p in rb.marker_offsets_m)
    labels = rb.marker_labels or [0] * n
    out.extend(_I32.pack(x) for x in labels)
    if v >= (4, 0):
        names = rb.marker_names or [""] * n
        out.extend(_pack_cstr(x) for x in names)
    return b"".join(out)


def _parse_rb_desc(r: _Reader, v: tuple[int, int]) -> RigidBodyDescription:
    name = r.cstr("rigid body name")
    body_id, parent_id, ox, oy, oz = r.unpack(_RB_DESC_HEAD, "rigid body description")
    rot = r.unpack(_Q4, "rigid body rotation") if v >= (4, 2) else (0.0, 0.0, 0.0, 1.0)
    per_marker = 12 + 4 + (1 if v >= (4, 0) else 0)
    n = r.count(f"rigid body {name!r} marker", per_marker)
    offsets = [r.unpack(_V3, "marker offset") for _ in range(n)]
    labels = [r.i32("marker label") for _ in range(n)]
    names = [r.cstr("marker name") for _ in range(n)] if v >= (4, 0) else []
    return RigidBodyDescription(
        name,
        body_id,
        parent_id,
        (ox, oy, oz),
        rot,
        offsets,
        labels,
        names,  # type: ignore[arg-type]
    )


def _skip_force_plate_desc(r: _Reader) -> None:
    r.i32("force plate id")
    r.cstr("force plate serial")
    r.skip(4 * (2 + 3 + 144 + 12 + 2), "force plate geometry")  # w, l, origin, cal, corners, types
    n = r.count("force plate channel", 1)
    for _ in range(n):
        r.cstr("force plate channel name")


def _skip_device_desc(r: _Reader) -> None:
    r.i32("device id")
    r.cstr("device name")
    r.cstr("device serial")
    r.skip(8, "device type")
    n = r.count("device channel", 1)
    for _ in range(n):
        r.cstr("device channel name")


def _skip_asset_desc(r: _Reader, v: tuple[int, int]) -> None:
    r.cstr("asset name")
    r.skip(8, "asset type and id")
    n = r.count("asset rigid body", 1 + 24)
    for _ in range(n):
        _parse_rb_desc(r, v)
    n = r.count("asset marker", 1 + 22)
    for _ in range(n):
        r.cstr("asset marker name")
        r.skip(4 + 12 + 4 + 2, "asset marker")


def force_plate_description_bytes(plate_id: int, serial: str, channel_names: list[str]) -> bytes:
    """A force plate dataset body (type 3), geometry zeroed: for emulators and tests."""
    return (
        _I32.pack(plate_id)
        + _pack_cstr(serial)
        + b"\0" * (4 * (2 + 3 + 144 + 12))
        + struct.pack("<iii", 0, 0, len(channel_names))
        + b"".join(_pack_cstr(c) for c in channel_names)
    )


def device_description_bytes(
    device_id: int, name: str, serial: str, channel_names: list[str]
) -> bytes:
    """A device dataset body (type 4): for emulators and tests."""
    return (
        _I32.pack(device_id)
        + _pack_cstr(name)
        + _pack_cstr(serial)
        + struct.pack("<iii", 0, 0, len(channel_names))
        + b"".join(_pack_cstr(c) for c in channel_names)
    )


def build_modeldef(model: ModelDef, version: tuple[int, ...]) -> bytes:
    """MODELDEF packet for ``version`` (datasets in the order: marker sets, rigid bodies,
    skeletons, cameras, then ``other`` raw datasets)."""
    v = _check_version(version)
    datasets: list[tuple[int, bytes]] = []
    for ms in model.marker_sets:
        body = _pack_cstr(ms.name) + _I32.pack(len(ms.marker_names))
        body += b"".join(_pack_cstr(m) for m in ms.marker_names)
        datasets.append((DS_MARKER_SET, body))
    for rb in model.rigid_bodies:
        datasets.append((DS_RIGID_BODY, _build_rb_desc(rb, v)))
    for sk in model.skeletons:
        body = _pack_cstr(sk.name) + struct.pack("<ii", sk.skeleton_id, len(sk.bones))
        body += b"".join(_build_rb_desc(b, v) for b in sk.bones)
        datasets.append((DS_SKELETON, body))
    for cam in model.cameras:
        datasets.append(
            (DS_CAMERA, _pack_cstr(cam.name) + _V3.pack(*cam.position_m) + _Q4.pack(*cam.quat_xyzw))
        )
    datasets.extend(model.other)
    out = [_I32.pack(len(datasets))]
    for ds_type, body in datasets:
        out.append(_I32.pack(ds_type))
        if _sized(v):
            out.append(_I32.pack(len(body)))
        out.append(body)
    return build_packet(NAT_MODELDEF, b"".join(out))


def parse_modeldef(payload: bytes, version: tuple[int, ...]) -> ModelDef:
    """MODELDEF payload. Before 4.1 datasets carry no size, so every type must be walked;
    an unknown type there is an error. From 4.1 unknown types are kept raw by their size."""
    v = _check_version(version)
    buf = _as_bytes(payload)
    r = _Reader(buf)
    model = ModelDef()
    n = r.count("MODELDEF dataset", 8 if _sized(v) else 4)
    for i in range(n):
        ds_type = r.i32("dataset type")
        if _sized(v):
            size = r.i32("dataset size")
            body = r.sub(size, f"dataset {i} (type {ds_type}, {size} bytes)")
        else:
            body = r  # walk in place; the dataset ends where its parse ends
        start = body.pos
        if ds_type == DS_MARKER_SET:
            name = body.cstr("marker set name")
            m = body.count(f"marker set {name!r} marker", 1)
            model.marker_sets.append(
                MarkerSetDescription(name, [body.cstr("marker name") for _ in range(m)])
            )
        elif ds_type == DS_RIGID_BODY:
            model.rigid_bodies.append(_parse_rb_desc(body, v))
        elif ds_type == DS_SKELETON:
            name = body.cstr("skeleton name")
            sk_id = body.i32("skeleton id")
            m = body.count(f"skeleton {name!r} bone", 25)
            model.skeletons.append(
                SkeletonDescription(name, sk_id, [_parse_rb_desc(body, v) for _ in range(m)])
            )
        elif ds_type == DS_CAMERA:
            name = body.cstr("camera name")
            pos = body.unpack(_V3, "camera position")
            quat = body.unpack(_Q4, "camera orientation")
            model.cameras.append(CameraDescription(name, pos, quat))  # type: ignore[arg-type]
        elif _sized(v):
            body.pos = body.end  # force plates, devices, assets, unknown: kept raw by size
            model.other.append((ds_type, buf[start : body.end]))
        elif ds_type == DS_FORCE_PLATE:
            _skip_force_plate_desc(body)
            model.other.append((ds_type, buf[start : body.pos]))
        elif ds_type == DS_DEVICE:
            _skip_device_desc(body)
            model.other.append((ds_type, buf[start : body.pos]))
        elif ds_type == DS_ASSET:
            _skip_asset_desc(body, v)
            model.other.append((ds_type, buf[start : body.pos]))
        else:
            raise NatNetParseError(
                f"unknown MODELDEF dataset type {ds_type} in NatNet {v[0]}.{v[1]} "
                "(no byte size before 4.1, cannot skip it)"
            )
    return model


# --------------------------------------------------------------------------- FRAMEOFDATA


def _pack_rb(rb: RigidBodyData) -> bytes:
    return _RB.pack(rb.body_id, *rb.position_m, *rb.quat_xyzw, rb.mean_error_m, rb.params)


def _pack_lm(m: LabeledMarker) -> bytes:
    return _LM.pack(m.marker_id, *m.position_m, m.size_m, m.params, m.residual_m)


def _rb_from(t: tuple) -> RigidBodyData:
    return RigidBodyData(t[0], (t[1], t[2], t[3]), (t[4], t[5], t[6], t[7]), t[8], t[9])


def _lm_from(t: tuple) -> LabeledMarker:
    return LabeledMarker(t[0], (t[1], t[2], t[3]), t[4], t[5], t[6])


def _pack_analog(items: list[AnalogData]) -> bytes:
    out = []
    for d in items:
        out.append(struct.pack("<ii", d.device_id, len(d.channels)))
        for ch in d.channels:
            out.append(_I32.pack(len(ch)) + struct.pack(f"<{len(ch)}f", *ch))
    return b"".join(out)


def _frame_sections(f: FrameOfData, v: tuple[int, int]) -> list[tuple[str, int, bytes]]:
    """(name, count, body bytes) per section, in wire order."""
    secs = [
        (
            "marker sets",
            len(f.marker_sets),
            b"".join(
                _pack_cstr(ms.name)
                + _I32.pack(len(ms.markers_m))
                + b"".join(_V3.pack(*p) for p in ms.markers_m)
                for ms in f.marker_sets
            ),
        ),
        (
            "unlabeled markers",
            len(f.unlabeled_markers_m),
            b"".join(_V3.pack(*p) for p in f.unlabeled_markers_m),
        ),
        ("rigid bodies", len(f.rigid_bodies), b"".join(_pack_rb(rb) for rb in f.rigid_bodies)),
        (
            "skeletons",
            len(f.skeletons),
            b"".join(
                struct.pack("<ii", s.skeleton_id, len(s.bones))
                + b"".join(_pack_rb(b) for b in s.bones)
                for s in f.skeletons
            ),
        ),
    ]
    if v >= (4, 1):
        secs.append(
            (
                "assets",
                len(f.assets),
                b"".join(
                    struct.pack("<ii", a.asset_id, len(a.bones))
                    + b"".join(_pack_rb(b) for b in a.bones)
                    + _I32.pack(len(a.markers))
                    + b"".join(_pack_lm(m) for m in a.markers)
                    for a in f.assets
                ),
            )
        )
    secs += [
        (
            "labeled markers",
            len(f.labeled_markers),
            b"".join(_pack_lm(m) for m in f.labeled_markers),
        ),
        ("force plates", len(f.force_plates), _pack_analog(f.force_plates)),
        ("devices", len(f.devices), _pack_analog(f.devices)),
    ]
    return secs


def build_frame(frame: FrameOfData, version: tuple[int, ...]) -> bytes:
    """FRAMEOFDATA packet for ``version`` (assets and precision time only from 4.1)."""
    v = _check_version(version)
    out = [_I32.pack(frame.frame_number)]
    for _name, count, body in _frame_sections(frame, v):
        out.append(_I32.pack(count))
        if _sized(v):
            out.append(_I32.pack(len(body)))
        out.append(body)
    out.append(
        _SUFFIX_30.pack(
            frame.timecode,
            frame.timecode_sub,
            frame.timestamp_s,
            frame.stamp_camera_mid_exposure,
            frame.stamp_data_received,
            frame.stamp_transmit,
        )
    )
    if v >= (4, 1):
        out.append(_PREC.pack(frame.precision_timestamp_s, frame.precision_timestamp_frac))
    out.append(_I16.pack(frame.params) + _I32.pack(0))  # params, end-of-data tag
    return build_packet(NAT_FRAMEOFDATA, b"".join(out))


def _parse_marker_sets(r: _Reader, n: int) -> list[MarkerSetData]:
    out = []
    for _ in range(n):
        name = r.cstr("marker set name")
        m = r.count(f"marker set {name!r} marker", 12)
        out.append(MarkerSetData(name, [r.unpack(_V3, "marker") for _ in range(m)]))  # type: ignore[misc]
    return out


def _parse_rbs(r: _Reader, n: int) -> list[RigidBodyData]:
    return [_rb_from(r.unpack(_RB, "rigid body")) for _ in range(n)]


def _parse_skeletons(r: _Reader, n: int) -> list[SkeletonData]:
    out = []
    for _ in range(n):
        sk_id = r.i32("skeleton id")
        m = r.count("skeleton bone", _RB.size)
        out.append(SkeletonData(sk_id, _parse_rbs(r, m)))
    return out


def _parse_assets(r: _Reader, n: int) -> list[AssetData]:
    out = []
    for _ in range(n):
        a_id = r.i32("asset id")
        m = r.count("asset rigid body", _RB.size)
        bones = _parse_rbs(r, m)
        k = r.count("asset marker", _LM.size)
        out.append(
            AssetData(a_id, bones, [_lm_from(r.unpack(_LM, "asset marker")) for _ in range(k)])
        )
    return out


def _parse_analog(r: _Reader, n: int, what: str) -> list[AnalogData]:
    out = []
    for _ in range(n):
        d_id = r.i32(f"{what} id")
        nch = r.count(f"{what} channel", 4)
        chans = []
        for _ in range(nch):
            k = r.count(f"{what} sample", 4)
            st = struct.Struct(f"<{k}f")
            chans.append(list(r.unpack(st, f"{what} samples")))
        out.append(AnalogData(d_id, chans))
    return out


def _section_parsers(v: tuple[int, int]) -> list[tuple[str, int, object]]:
    """(name, minimum bytes per item, parser(reader, count)) per section, in wire order."""
    secs: list[tuple[str, int, object]] = [
        ("marker sets", 5, _parse_marker_sets),
        (
            "unlabeled markers",
            12,
            lambda r, n: [r.unpack(_V3, "unlabeled marker") for _ in range(n)],
        ),
        ("rigid bodies", _RB.size, _parse_rbs),
        ("skeletons", 8, _parse_skeletons),
    ]
    if v >= (4, 1):
        secs.append(("assets", 12, _parse_assets))
    secs += [
        (
            "labeled markers",
            _LM.size,
            lambda r, n: [_lm_from(r.unpack(_LM, "labeled marker")) for _ in range(n)],
        ),
        ("force plates", 8, lambda r, n: _parse_analog(r, n, "force plate")),
        ("devices", 8, lambda r, n: _parse_analog(r, n, "device")),
    ]
    return secs


_FIELD_OF_SECTION = {
    "marker sets": "marker_sets",
    "unlabeled markers": "unlabeled_markers_m",
    "rigid bodies": "rigid_bodies",
    "skeletons": "skeletons",
    "assets": "assets",
    "labeled markers": "labeled_markers",
    "force plates": "force_plates",
    "devices": "devices",
}


def parse_frame(payload: bytes, version: tuple[int, ...]) -> FrameOfData:
    """FRAMEOFDATA payload for ``version``."""
    v = _check_version(version)
    r = _Reader(_as_bytes(payload))
    frame = FrameOfData(frame_number=r.i32("frame number"))
    for name, min_item, parser in _section_parsers(v):
        if _sized(v):
            n = r.i32(f"{name} count")
            size = r.i32(f"{name} byte size")
            sec = r.sub(size, f"{name} section ({size} bytes)")
            if n < 0 or n * min_item > size:
                if name == "rigid bodies":
                    raise NatNetParseError(f"{name} count {n} does not fit its {size}-byte section")
                frame.skipped_sections.append(name)
                continue
            try:
                items = parser(sec, n)  # type: ignore[operator]
                if sec.remaining != 0:
                    raise NatNetParseError(f"{name} section has {sec.remaining} bytes left over")
            except NatNetParseError:
                if name == "rigid bodies":
                    raise
                frame.skipped_sections.append(name)  # resume at the declared end regardless
                continue
        else:
            n = r.count(name, min_item)
            items = parser(r, n)  # type: ignore[operator]
        setattr(frame, _FIELD_OF_SECTION[name], items)
    (
        frame.timecode,
        frame.timecode_sub,
        frame.timestamp_s,
        frame.stamp_camera_mid_exposure,
        frame.stamp_data_received,
        frame.stamp_transmit,
    ) = r.unpack(_SUFFIX_30, "frame suffix")
    # The SDK's samples disagree on whether 4.0 carries the precision timestamp; the bytes
    # left tell: params + end tag (6) without it, 8 more with it.
    if v >= (4, 1) or (v == (4, 0) and r.remaining == _PREC.size + 6):
        frame.precision_timestamp_s, frame.precision_timestamp_frac = r.unpack(
            _PREC, "precision timestamp"
        )
    frame.params = r.unpack(_I16, "frame params")[0]
    # The 4-byte end-of-data tag follows; older servers may omit it, so it is not required.
    return frame


# --------------------------------------------------------------------------- dispatch


def parse_message(
    data: bytes | bytearray | memoryview, version: tuple[int, ...] = (4, 1)
) -> Message:
    """Parse one datagram. ``version`` matters for MODELDEF and FRAMEOFDATA only.

    Bodies: CONNECT -> ConnectRequest, SERVERINFO -> ServerInfo, MODELDEF -> ModelDef,
    FRAMEOFDATA -> FrameOfData, REQUEST/MESSAGESTRING -> str, RESPONSE -> int or str,
    others -> raw payload bytes. Raises NatNetParseError (only) on anything malformed.
    """
    message_id, payload = split_packet(data)
    body: object
    if message_id == NAT_FRAMEOFDATA:
        body = parse_frame(payload, version)
    elif message_id == NAT_MODELDEF:
        body = parse_modeldef(payload, version)
    elif message_id == NAT_SERVERINFO:
        body = parse_serverinfo(payload)
    elif message_id == NAT_CONNECT:
        body = parse_connect(payload)
    elif message_id in (NAT_REQUEST, NAT_MESSAGESTRING):
        body = _parse_text(payload, MESSAGE_NAMES[message_id])
    elif message_id == NAT_RESPONSE:
        body = _I32.unpack(payload)[0] if len(payload) == 4 else _parse_text(payload, "RESPONSE")
    else:
        body = payload
    return Message(message_id, body)
