"""The recording reader: streams an MCAP file chunk by chunk and decodes only what is asked.

``read_recording`` makes one pass over the file (records walked here, not by the mcap
library's per-message iterator): it checks every bound before allocating, decompresses and
CRC-checks each chunk on a small thread pool, notes which channels each chunk holds, their
message counts and time ranges, and keeps the small records (schemas, channels, metadata,
attachments). No chunk is kept. Asking for a topic (``pose``, ``servo_state``,
``messages``...) makes a pass over just the chunks that hold it: each is read again,
decompressed, its messages of that topic gathered into batches of a few MiB, decoded in
bulk (``decode``: numpy, no per-message Python in the fixed-point path) and dropped. So
memory is the decoded arrays plus a few chunks in flight, whatever the file's length; the
decoded arrays are kept (each topic is decoded at most once per ``Recording``).

The ``Recording`` holds the file open (the same file, whatever happens to its path) until
``close()`` or until it is garbage collected; it is also a context manager.

For tools that copy messages rather than decode them (``hsa merge``), the first pass is
public too: ``rec.channels()`` (``ChannelInfo`` per channel id: topic, encodings, schema,
message count and time range), ``rec.chunks()`` (``ChunkInfo`` per chunk, in log-time
order: which channels it holds, how many messages, first and last log time) and
``rec.chunk_reader()``, a handle that loads any chunk on demand (``LoadedChunk``: its
records and where each message's body lies in them).
"""

from __future__ import annotations

import math
import os
import struct
import weakref
import zlib
from collections import deque
from collections.abc import Collection, Iterable, Iterator, Mapping
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from types import MappingProxyType
from typing import Any, NamedTuple

import numpy as np
import zstandard

from hsa_cli.errors import RecordingError
from hsa_cli.inputs import open_input
from hsa_cli.recording.arrays import PoseArrays, RecoveryInfo, ServoArrays, TopicInfo
from hsa_cli.recording.decode import (
    Bodies,
    bulk_json,
    decode_poses,
    decode_servo,
    decode_tracking,
)
from hsa_cli.recording.layouts import (
    JSON_ENCODING,
    META_NAME,
    SERVO_STATE_TOPIC,
    SERVO_TARGETS_TOPIC,
    SWEEP_STATE_TOPIC,
    pose_topic,
    tracking_topic,
)
from hsa_cli.recording.mcap_file import MAGIC

_U16 = struct.Struct("<H")
_U32 = struct.Struct("<I")
_U64 = struct.Struct("<Q")
_HDR = struct.Struct("<BQ")
_CHUNK = struct.Struct("<QQQI")

OP_HEADER, OP_FOOTER, OP_SCHEMA, OP_CHANNEL, OP_MESSAGE, OP_CHUNK = 1, 2, 3, 4, 5, 6
OP_MESSAGE_INDEX, OP_ATTACHMENT, OP_METADATA, OP_DATA_END = 7, 9, 12, 15
# Bytes from a message record's opcode to its body: opcode 1, record length 8, channel id 2,
# sequence 4, log time 8, publish time 8 (the MCAP message record).
MESSAGE_BODY_OFFSET = 31

# Bounds on what a chunk may claim. A zstd chunk of this writer inflates ~12x; a chunk
# claiming more than _MAX_RATIO times its compressed size (plus a little, for tiny chunks),
# or chunks claiming in total more than _MAX_RATIO times the file, are refused before
# anything is allocated: a 33 KB file can otherwise declare (and zstd deliver) 1 GiB.
_MAX_RATIO = 1000
_RATIO_SLACK = 1 << 14
_TOTAL_SLACK = 16 << 20
# A record cut off by the end of the file is a crash (the last chunk being written) as long
# as the part missing is no more than this, or the file's own size: beyond, it is corrupt.
_MAX_CUT_BYTES = 64 << 20
# Bodies gathered per decode batch (bytes), and chunks read ahead of the decoder
_BATCH_BYTES = 2 << 20
_AHEAD = 4


class _Bad(Exception):
    """A record that does not parse (truncated or corrupt)."""


def _str(buf: bytes | memoryview, off: int, end: int) -> tuple[str, int]:
    if off + 4 > end:
        raise _Bad("string length past record end")
    (n,) = _U32.unpack_from(buf, off)
    off += 4
    if off + n > end:
        raise _Bad("string past record end")
    return bytes(buf[off : off + n]).decode("utf-8"), off + n


def _strmap(buf: bytes | memoryview, off: int, end: int) -> tuple[dict[str, str], int]:
    if off + 4 > end:
        raise _Bad("map length past record end")
    (n,) = _U32.unpack_from(buf, off)
    off += 4
    stop = off + n
    if stop > end:
        raise _Bad("map past record end")
    out: dict[str, str] = {}
    while off < stop:
        k, off = _str(buf, off, stop)
        v, off = _str(buf, off, stop)
        out[k] = v
    return out, stop


def _gather(arr: np.ndarray, offs: np.ndarray, dtype: str) -> np.ndarray:
    """Little-endian integers of ``dtype`` at byte offsets ``offs`` of ``arr`` (uint8)."""
    size = np.dtype(dtype).itemsize
    return arr[offs[:, None] + np.arange(size)].copy().view(dtype).ravel()


@dataclass
class _ChannelState:
    """A channel as the first pass tallies it (``ChannelInfo`` is its public snapshot)."""

    topic: str
    schema_name: str
    encoding: str  # the message encoding; hsa decodes only "json"
    schema_encoding: str = ""
    schema_data: bytes = b""  # the schema text embedded in the file
    count: int = 0
    first_ns: int = -1
    last_ns: int = -1


@dataclass
class _Piece:
    """Where messages live in the file: a chunk record's body (``chunk``) or one top-level
    record of an unchunked file; its message indexes; the channels it holds."""

    body: int
    end: int
    chunk: bool
    index: list[tuple[int, np.ndarray]] = field(default_factory=list)
    channels: frozenset[int] = frozenset()
    indexed: bool = False  # the index accounted for every message (first pass)
    # its messages (first pass): how many, first and last log time (epoch ns)
    count: int = 0
    first_ns: int = -1
    last_ns: int = -1


# spans of one decompressed piece: channel id -> (start (k,), end (k,), log_ns (k,))
_Spans = dict[int, tuple[np.ndarray, np.ndarray, np.ndarray]]


class _Walker:
    """Schemas and channels seen so far; finds the message spans of a piece's records."""

    def __init__(self) -> None:
        self.schemas: dict[int, tuple[str, str, bytes]] = {}  # id -> name, encoding, text
        self.channels: dict[int, _ChannelState] = {}
        self.last_indexed = False  # whether spans() took the message indexes

    def schema(self, buf: bytes, off: int, end: int) -> None:
        (sid,) = _U16.unpack_from(buf, off)
        name, o = _str(buf, off + 2, end)
        enc, o = _str(buf, o, end)
        if o + 4 > end:
            raise _Bad("schema data length past record end")
        (n,) = _U32.unpack_from(buf, o)
        if o + 4 + n > end:
            raise _Bad("schema data past record end")
        self.schemas[sid] = (name, enc, bytes(buf[o + 4 : o + 4 + n]))

    def channel(self, buf: bytes, off: int, end: int) -> None:
        cid, sid = struct.unpack_from("<HH", buf, off)
        topic, o = _str(buf, off + 4, end)
        enc, o = _str(buf, o, end)
        if cid not in self.channels:
            name, schema_enc, text = self.schemas.get(sid, ("", "", b""))
            self.channels[cid] = _ChannelState(topic, name, enc, schema_enc, text)

    def spans(self, raw: bytes, index: list[tuple[int, np.ndarray]]) -> _Spans:
        """The messages of one decompressed piece, per channel. With its message indexes
        (``(channel_id, (k, 2) [log_time, offset])``) the message boundaries come from the
        index, vectorised, and only the few records between messages are walked; without
        them, or if they do not account for every message, the plain record walk. All or
        nothing: a bad record raises before any message is returned."""
        got = self._indexed(raw, index) if index else None
        self.last_indexed = got is not None
        return got if got is not None else self._walk(raw)

    def spans_of(self, raw: bytes, piece: _Piece, cids: set[int]) -> _Spans:
        """The messages of channels ``cids`` only. For a piece whose message indexes the
        first pass found complete (and the whole chunk well-formed), straight from those
        indexes; otherwise the full walk."""
        if not piece.indexed:
            return {c: v for c, v in self.spans(raw, piece.index).items() if c in cids}
        arr = np.frombuffer(raw, np.uint8)
        out: _Spans = {}
        for c, pairs in piece.index:
            if c not in cids or pairs.shape[0] == 0:
                continue
            o = pairs[:, 1].astype(np.int64)
            if (
                int(o.min()) < 0
                or int(o.max()) + MESSAGE_BODY_OFFSET > len(raw)
                or np.any(arr[o] != OP_MESSAGE)
            ):
                raise _Bad("message index does not match the chunk")
            length = _gather(arr, o + 1, "<u8").astype(np.int64)
            log_ns = _gather(arr, o + 15, "<u8").astype(np.int64)
            prev = out.get(c)
            got = (o + MESSAGE_BODY_OFFSET, o + 9 + length, log_ns)
            out[c] = (
                got
                if prev is None
                else tuple(  # type: ignore[assignment]
                    np.concatenate(pair) for pair in zip(prev, got, strict=True)
                )
            )
        return out

    def _walk(self, buf: bytes) -> _Spans:
        off, stop = 0, len(buf)
        hdr = _HDR.unpack_from
        offs: list[int] = []
        append = offs.append
        while off < stop:
            if off + 9 > stop:
                raise _Bad("record header past chunk end")
            op, length = hdr(buf, off)
            nxt = off + 9 + length
            if nxt > stop:
                raise _Bad("record past chunk end")
            if op == OP_MESSAGE:
                if length < MESSAGE_BODY_OFFSET - 9:
                    raise _Bad("message record too short")
                append(off)
            elif op == OP_SCHEMA:
                self.schema(buf, off + 9, nxt)
            elif op == OP_CHANNEL:
                self.channel(buf, off + 9, nxt)
            off = nxt
        if not offs:
            return {}
        o = np.array(offs, np.int64)
        arr = np.frombuffer(buf, np.uint8)
        return self._messages(arr, o, _gather(arr, o + 1, "<u8").astype(np.int64))

    def _indexed(self, raw: bytes, index: list[tuple[int, np.ndarray]]) -> _Spans | None:
        size = len(raw)
        offs = np.concatenate([a[:, 1] for _c, a in index]).astype(np.int64)
        if offs.size == 0:
            return None
        offs.sort()
        arr = np.frombuffer(raw, np.uint8)
        if offs[0] < 0 or offs[-1] + MESSAGE_BODY_OFFSET > size or np.any(arr[offs] != OP_MESSAGE):
            return None
        length = _gather(arr, offs + 1, "<u8").astype(np.int64)
        ends = offs + 9 + length
        if np.any(length < MESSAGE_BODY_OFFSET - 9) or np.any(ends > size):
            return None
        prev_end = np.concatenate([[0], ends])
        next_start = np.concatenate([offs, [size]])
        if np.any(prev_end > next_start):
            return None
        hdr = _HDR.unpack_from
        for g in np.flatnonzero(prev_end != next_start).tolist():
            a, b = int(prev_end[g]), int(next_start[g])
            while a < b:  # schema/channel records; an unindexed message means: walk it all
                if a + 9 > b:
                    return None
                op, ln = hdr(raw, a)
                nxt = a + 9 + ln
                if nxt > b or op == OP_MESSAGE:
                    return None
                if op == OP_SCHEMA:
                    self.schema(raw, a + 9, nxt)
                elif op == OP_CHANNEL:
                    self.channel(raw, a + 9, nxt)
                a = nxt
        return self._messages(arr, offs, length)

    def _messages(self, arr: np.ndarray, o: np.ndarray, length: np.ndarray) -> _Spans:
        cid = _gather(arr, o + 9, "<u2")
        log_ns = _gather(arr, o + 15, "<u8").astype(np.int64)
        body_start = o + MESSAGE_BODY_OFFSET
        body_end = o + 9 + length
        out: _Spans = {}
        for c in np.unique(cid).tolist():
            if c not in self.channels:
                raise _Bad(f"message on unknown channel {c}")
            sel = cid == c
            out[c] = (body_start[sel], body_end[sel], log_ns[sel])
        return out


def _chunk_sizes(buf: bytes, off: int, end: int) -> tuple[int, int]:
    """(uncompressed size it claims, compressed bytes it holds) of the chunk record whose
    body spans buf[off:end]."""
    if off + 28 > end:
        raise _Bad("chunk header past record end")
    usize = _U64.unpack_from(buf, off + 16)[0]
    _comp, o = _str(buf, off + 28, end)
    if o + 8 > end:
        raise _Bad("chunk records length past record end")
    return usize, min(_U64.unpack_from(buf, o)[0], end - o - 8)


def _decompress_chunk(buf: bytes, off: int, end: int) -> bytes:
    _start, _end, usize, crc = _CHUNK.unpack_from(buf, off)
    comp, o = _str(buf, off + 28, end)
    (rlen,) = _U64.unpack_from(buf, o)
    o += 8
    if o + rlen > end:
        raise _Bad("chunk records past record end")
    data = memoryview(buf)[o : o + rlen]
    if comp == "zstd":
        try:
            raw = zstandard.ZstdDecompressor().decompress(data, max_output_size=usize)
        except zstandard.ZstdError as exc:
            raise _Bad(f"zstd: {exc}") from None
    elif comp == "":
        raw = bytes(data)
    else:
        raise _Bad(f"unsupported chunk compression '{comp}'")
    if len(raw) != usize:
        raise _Bad("chunk size mismatch")
    if crc and zlib.crc32(raw) != crc:
        raise _Bad("chunk CRC mismatch")
    return raw


def _pread(fd: int, n: int, off: int) -> bytes:
    parts = []
    while n > 0:
        b = os.pread(fd, n, off)
        if not b:
            break
        parts.append(b)
        n -= len(b)
        off += len(b)
    return b"".join(parts) if len(parts) != 1 else parts[0]


class _Reading:
    """Reads the pieces of an open file again, a few ahead on a thread pool."""

    def __init__(self, path: Path, fd: int) -> None:
        self.path = path
        self.fd = fd

    def load(self, piece: _Piece) -> bytes:
        """The records of ``piece``: its chunk decompressed, or the record itself."""
        size = piece.end - piece.body
        if piece.chunk:
            body = _pread(self.fd, size, piece.body)
            if len(body) != size:
                raise RecordingError(f"{self.path}: the file changed while being read")
            return _decompress_chunk(body, 0, size)
        rec = _pread(self.fd, size + 9, piece.body - 9)
        if len(rec) != size + 9:
            raise RecordingError(f"{self.path}: the file changed while being read")
        return rec

    def pieces(self, pieces: list[_Piece]) -> Iterator[tuple[_Piece, bytes]]:
        """Each piece with its records, in file order; memory: ``_AHEAD`` pieces."""
        if not pieces:
            return
        with ThreadPoolExecutor(max_workers=2) as pool:
            ahead: deque[tuple[_Piece, Future[bytes]]] = deque()
            it = iter(pieces)
            for p in it:
                ahead.append((p, pool.submit(self.load, p)))
                if len(ahead) >= _AHEAD:
                    break
            try:
                while ahead:
                    p, fut = ahead.popleft()
                    nxt = next(it, None)
                    if nxt is not None:
                        ahead.append((nxt, pool.submit(self.load, nxt)))
                    try:
                        raw = fut.result()
                    except (_Bad, struct.error):
                        raise RecordingError(
                            f"{self.path}: the file changed while being read"
                        ) from None
                    yield p, raw
            finally:
                for _p, f in ahead:
                    f.cancel()


class _Batch:
    """Bodies of one topic gathered from several pieces, decoded a few MiB at a time."""

    def __init__(self) -> None:
        self.parts: list[bytes] = []
        self.sizes: list[np.ndarray] = []
        self.times: list[np.ndarray] = []
        self.n = 0
        self.nbytes = 0

    def add(self, raw: bytes, start: np.ndarray, end: np.ndarray, t: np.ndarray) -> None:
        spans = zip(start.tolist(), end.tolist(), strict=True)
        self.parts.append(b"\n")
        self.parts.append(b"\n".join([raw[a:b] for a, b in spans]))
        self.sizes.append(end - start + 1)
        self.times.append(t)
        self.n += int(start.shape[0])
        self.nbytes += int((end - start).sum()) + start.shape[0]

    def take(self) -> tuple[Bodies, np.ndarray]:
        """The gathered bodies and their log times; empties the batch."""
        if not self.n:
            out = Bodies(0, b"", np.zeros(0, np.int64)), np.zeros(0, np.int64)
        else:
            size = np.concatenate(self.sizes).astype(np.int64)
            nl = np.cumsum(size) - size
            out = (
                Bodies(self.n, b"".join(self.parts), nl),
                np.concatenate(self.times).astype(np.int64),
            )
        self.parts, self.sizes, self.times = [], [], []
        self.n = self.nbytes = 0
        return out


class _Filler:
    """Decoded columns of one topic written batch by batch into arrays of its full length
    (known from the first pass)."""

    def __init__(self, count: int, empty: tuple[np.ndarray, ...]) -> None:
        self.count = count
        self.empty = empty
        self.t = np.zeros(count, np.int64)
        self.cols: list[np.ndarray] | None = None
        self.n = 0

    def put(self, t: np.ndarray, cols: tuple[np.ndarray, ...]) -> None:
        k = t.shape[0]
        if self.n + k > self.count:  # cannot happen for a file that did not change
            raise RecordingError("the file changed while being read")
        if self.cols is None:
            self.cols = [np.empty((self.count, *c.shape[1:]), c.dtype) for c in cols]
        self.t[self.n : self.n + k] = t
        for dst, c in zip(self.cols, cols, strict=True):
            dst[self.n : self.n + k] = c
        self.n += k

    def result(self) -> tuple[np.ndarray, tuple[np.ndarray, ...]]:
        if self.cols is None:
            return self.t[:0], self.empty
        return self.t[: self.n], tuple(c[: self.n] for c in self.cols)


@dataclass(frozen=True)
class ChannelInfo:
    """One channel of a recording as the first pass found it (a snapshot, read-only).

    ``id``: the file's channel id (the keys of ``ChunkInfo.channels`` and
    ``LoadedChunk.spans``); ``topic``; ``message_encoding`` ("json" for hsa's channels);
    ``schema_name``, ``schema_encoding``, ``schema_data``: the schema the file embeds for it
    ("", "", b"" when none); ``count``: the messages the reader kept on it (those of skipped
    corrupt chunks not counted); ``first_ns``, ``last_ns``: their first and last log time,
    epoch ns (-1 when ``count`` is 0).
    """

    id: int
    topic: str
    message_encoding: str
    schema_name: str
    schema_encoding: str
    schema_data: bytes
    count: int
    first_ns: int
    last_ns: int


@dataclass(frozen=True)
class ChunkInfo:
    """One chunk of a recording that holds messages, as the first pass found it (read-only):
    a chunk record, or in an unchunked file one top-level message record. Chunks skipped as
    corrupt (``rec.recovered``) and chunks without messages are not listed.

    ``position``: its place among the listed chunks in file order (0, 1, ...);
    ``channels``: the ids of the channels it has messages on; ``count``: its messages;
    ``first_ns``, ``last_ns``: their first and last log time, epoch ns (read from the
    messages themselves, not from the chunk header or the message indexes, so exact even
    for a chunk without indexes).
    """

    position: int
    channels: frozenset[int]
    count: int
    first_ns: int
    last_ns: int


class MessageSpans(NamedTuple):
    """Where one channel's messages lie in a loaded chunk's records, in stored order.

    ``start`` (k,) int64: each body's first byte in ``LoadedChunk.raw``; ``end`` (k,) int64:
    one past its last byte (``raw[start[i]:end[i]]`` is message i's body, and its message
    record begins ``MESSAGE_BODY_OFFSET`` bytes before ``start[i]``); ``log_ns`` (k,) int64:
    log times, epoch ns (in stored order, not sorted).
    """

    start: np.ndarray
    end: np.ndarray
    log_ns: np.ndarray


@dataclass(frozen=True)
class LoadedChunk:
    """One chunk loaded by a ``ChunkReader``: ``raw``, its records (the decompressed chunk,
    or the message record itself for an unchunked file), and ``spans``, per channel id that
    was asked for and has messages in it, a ``MessageSpans`` (read-only mapping)."""

    chunk: ChunkInfo
    raw: bytes
    spans: Mapping[int, MessageSpans]


class ChunkReader:
    """A reading handle of its own on a recording (``Recording.chunk_reader()``): loads one
    chunk at a time, in any order the caller likes.

    It reads the Recording's open file by offset (``os.pread``: no shared file position) and
    walks records with a walker of its own, so it neither disturbs nor is disturbed by the
    Recording's topic passes or other handles. Memory: the chunk being loaded, nothing kept.
    Valid while the Recording is open (a RecordingError after ``close()``).
    """

    def __init__(self, rec: Recording) -> None:
        rec._check_open()
        self._rec = rec
        self._reading = _Reading(rec.path, rec._fh.fileno())
        self._walker = _Walker()  # the schemas and channels the first pass saw (shared)
        self._walker.schemas, self._walker.channels = rec._walker.schemas, rec._walker.channels

    def load(self, chunk: ChunkInfo, channels: Collection[int] | None = None) -> LoadedChunk:
        """``chunk`` (one of this recording's ``chunks()``) read and decompressed, with the
        spans of its messages on ``channels`` (channel ids; None: all of the chunk's).

        RecordingError (one line) when the recording is closed or the file changed since the
        first pass; ValueError for a ``ChunkInfo`` that is not this recording's.
        """
        piece = self._rec._piece_of(chunk)
        self._rec._check_open()
        cids = set(chunk.channels if channels is None else channels)
        try:
            raw = self._reading.load(piece)
        except (_Bad, struct.error):
            raise self._changed() from None
        spans = self._spans(raw, piece, cids)
        return LoadedChunk(
            chunk,
            raw,
            MappingProxyType(
                {c: MessageSpans(*v) for c, v in spans.items() if c in cids and v[0].shape[0]}
            ),
        )

    def _changed(self) -> RecordingError:
        return RecordingError(f"{self._rec.path}: the file changed while being read")

    def _spans(self, raw: bytes, piece: _Piece, cids: set[int]) -> _Spans:
        try:
            return self._walker.spans_of(raw, piece, cids)
        except (_Bad, struct.error, UnicodeDecodeError):
            raise self._changed() from None


class Recording:
    """One recording, read lazily: each topic is decoded into numpy arrays on first access
    (a pass over the chunks holding it) and kept."""

    def __init__(
        self,
        path: Path,
        fh: Any,
        walker: _Walker,
        pieces: list[_Piece],
        metadata_records: dict[str, dict[str, str]],
        attachments: dict[str, bytes],
        header_library: str,
        recovered: RecoveryInfo | None,
    ) -> None:
        self.path = path
        self._fh = fh
        self._finalizer = weakref.finalize(self, fh.close)
        self._walker = walker
        self._pieces = pieces
        # the public views of the first pass, built when first asked for
        self._channel_view: Mapping[int, ChannelInfo] | None = None
        self._chunks_in_file: tuple[ChunkInfo, ...] | None = None
        self._chunks_in_time: tuple[ChunkInfo, ...] | None = None
        self._topic_cids: dict[str, list[int]] = {}
        for cid, ch in walker.channels.items():
            self._topic_cids.setdefault(ch.topic, []).append(cid)
        self.metadata_records = metadata_records
        self.metadata: dict[str, str] = dict(metadata_records.get(META_NAME, {}))
        self.attachments = attachments
        self.header_library = header_library
        self.recovered = recovered
        # the DataEnd record's CRC of the data section: "ok", "mismatch" (then also in
        # ``recovered``) or "absent" (not written, or the file was cut before it)
        self.data_crc = "absent"
        # decoded topics, kept: each is decoded at most once per Recording
        self._pose_cache: dict[str, PoseArrays] = {}
        self._posq_cache: dict[str, tuple[np.ndarray, ...]] = {}
        self._servo_cache: dict[str, ServoArrays] = {}
        self._states_cache: list[dict[str, Any]] | None = None
        self._times_cache: dict[str, np.ndarray] = {}

    # -- the open file -------------------------------------------------------------------
    def close(self) -> None:
        """Close the file (decoded topics stay readable; new ones are a RecordingError)."""
        self._finalizer()

    def __enter__(self) -> Recording:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _check_open(self) -> None:
        if not self._finalizer.alive:
            raise RecordingError(f"{self.path}: recording already closed")

    # -- the first pass, for tools that copy messages (hsa merge) ----------------------------
    def channels(self) -> Mapping[int, ChannelInfo]:
        """Every channel of the file by channel id, as ``ChannelInfo`` snapshots of the first
        pass (a read-only mapping, built once; channels with no message kept included, with
        ``count`` 0)."""
        if self._channel_view is None:
            self._channel_view = MappingProxyType(
                {
                    cid: ChannelInfo(
                        cid,
                        ch.topic,
                        ch.encoding,
                        ch.schema_name,
                        ch.schema_encoding,
                        ch.schema_data,
                        ch.count,
                        ch.first_ns,
                        ch.last_ns,
                    )
                    for cid, ch in self._walker.channels.items()
                }
            )
        return self._channel_view

    def chunks(self) -> tuple[ChunkInfo, ...]:
        """The chunks holding messages, in log-time order: by first log time, then file
        order (``ChunkInfo.position``). Load them with ``chunk_reader()``."""
        if self._chunks_in_time is None:
            self._chunks_in_time = tuple(
                sorted(self._file_chunks(), key=lambda c: (c.first_ns, c.position))
            )
        return self._chunks_in_time

    def chunk_reader(self) -> ChunkReader:
        """A new, independent handle that loads this recording's chunks on demand (see
        ``ChunkReader``); RecordingError when the recording is closed."""
        return ChunkReader(self)

    def _file_chunks(self) -> tuple[ChunkInfo, ...]:
        if self._chunks_in_file is None:
            self._chunks_in_file = tuple(
                ChunkInfo(k, p.channels, p.count, p.first_ns, p.last_ns)
                for k, p in enumerate(self._pieces)
            )
        return self._chunks_in_file

    def _piece_of(self, chunk: ChunkInfo) -> _Piece:
        listed = self._file_chunks()
        k = chunk.position
        if not (0 <= k < len(listed)) or listed[k] is not chunk:
            raise ValueError(f"{self.path}: chunk {k} is not one of this recording's chunks()")
        return self._pieces[k]

    def _passes(self, topics: Iterable[str]) -> Iterator[tuple[bytes, _Spans, set[int]]]:
        """(records, spans, wanted channel ids) of every piece holding ``topics``, in file
        order, a few read ahead."""
        cids = {c for t in topics for c in self._topic_cids.get(t, [])}
        if not cids:
            return
        reader = ChunkReader(self)  # RecordingError when closed
        wanted = [p for p in self._pieces if p.channels & cids]
        for piece, raw in reader._reading.pieces(wanted):
            yield raw, reader._spans(raw, piece, cids), cids

    def _stream(
        self,
        topic_groups: dict[str, list[str]],
        decode: dict[str, Any],
        empty: dict[str, tuple[np.ndarray, ...]],
    ) -> dict[str, tuple[np.ndarray, tuple[np.ndarray, ...]]]:
        """One pass over the pieces holding any of ``topic_groups``' topics: per key, the
        bodies of its topics batched and passed to ``decode[key]``, the results written
        into arrays sized from the first pass's counts (no concatenation at the end);
        returns per key (log times, decoded columns) in log-time order."""
        cid_key = {
            c: k for k, ts in topic_groups.items() for t in ts for c in self._topic_cids.get(t, [])
        }
        batches = {k: _Batch() for k in topic_groups}
        fill = {
            k: _Filler(sum(self._count(t) for t in ts), empty[k]) for k, ts in topic_groups.items()
        }

        def run(k: str) -> None:
            bodies, t = batches[k].take()
            if bodies.n:
                fill[k].put(t, decode[k](bodies))

        topics = [t for ts in topic_groups.values() for t in ts]
        for raw, spans, _cids in self._passes(topics):
            for c, (s, e, t) in spans.items():
                k = cid_key.get(c)
                if k is not None:
                    batches[k].add(raw, s, e, t)
                    if batches[k].nbytes >= _BATCH_BYTES:
                        run(k)
        for k in topic_groups:
            run(k)
        return {k: self._sorted(*f.result()) for k, f in fill.items()}

    # -- raw access ------------------------------------------------------------------------
    @property
    def rig_toml(self) -> str | None:
        raw = self.attachments.get("rig.toml")
        return raw.decode("utf-8", "replace") if raw is not None else None

    @property
    def is_hsa(self) -> bool:
        return "recording_format" in self.metadata

    def _info(self, topic: str) -> _ChannelState:
        return self._walker.channels[self._topic_cids[topic][0]]

    def _count(self, topic: str) -> int:
        return sum(self._walker.channels[c].count for c in self._topic_cids.get(topic, []))

    def topics(self) -> list[TopicInfo]:
        missing = [t for t in self._topic_cids if t not in self._times_cache]
        if missing:
            self._times_of(missing)
        return [
            TopicInfo(
                t,
                self._info(t).schema_name,
                self._info(t).encoding,
                self._count(t),
                self._times_cache[t] * 1e-9,
            )
            for t in sorted(self._topic_cids)
        ]

    def _times_of(self, topics: list[str]) -> None:
        """Log times of ``topics`` (one pass over their pieces, nothing decoded)."""
        got: dict[str, list[np.ndarray]] = {t: [] for t in topics}
        cid_topic = {c: t for t in topics for c in self._topic_cids[t]}
        for _raw, spans, _c in self._passes(topics):
            for c, (_s, _e, t_ns) in spans.items():
                if c in cid_topic:
                    got[cid_topic[c]].append(t_ns)
        for topic, parts in got.items():
            arr = np.concatenate(parts).astype(np.int64) if parts else np.zeros(0, np.int64)
            self._times_cache[topic] = np.sort(arr, kind="stable")

    def has_topic(self, topic: str) -> bool:
        return topic in self._topic_cids

    def schema_of(self, topic: str) -> tuple[str, str, bytes]:
        """(name, encoding, text) of the schema the file itself embeds for ``topic``."""
        ch = self._info(topic)
        return ch.schema_name, ch.schema_encoding, ch.schema_data

    def foreign_topics(self) -> dict[str, str]:
        """Topics whose messages are not JSON (topic -> message encoding): hsa lists them
        but decodes none (asking for one is a RecordingError)."""
        return {
            t: self._info(t).encoding
            for t in sorted(self._topic_cids)
            if self._info(t).encoding != JSON_ENCODING
        }

    def _json_topic(self, topic: str) -> bool:
        """Whether ``topic`` is in the file; a one-line RecordingError when its messages
        are not JSON."""
        if topic not in self._topic_cids:
            return False
        enc = self._info(topic).encoding
        if enc != JSON_ENCODING:
            what = f"{enc}-encoded" if enc else "of no declared encoding"
            raise RecordingError(f"{self.path}: topic {topic} is {what}; hsa reads JSON channels")
        return True

    def raw_messages(self, topic: str) -> tuple[np.ndarray, list[bytes]]:
        """(log_time_ns (n,) int64, message bodies) of a topic, oldest first."""
        if topic not in self._topic_cids:
            return np.zeros(0, np.int64), []
        cids = set(self._topic_cids[topic])
        times: list[np.ndarray] = []
        datas: list[bytes] = []
        for raw, spans, _c in self._passes([topic]):
            for c, (s, e, t) in spans.items():
                if c in cids:
                    datas.extend(raw[a:b] for a, b in zip(s.tolist(), e.tolist(), strict=True))
                    times.append(t)
        t_ns = np.concatenate(times).astype(np.int64) if times else np.zeros(0, np.int64)
        if t_ns.size > 1 and np.any(np.diff(t_ns) < 0):
            order = np.argsort(t_ns, kind="stable")
            t_ns = t_ns[order]
            datas = [datas[i] for i in order.tolist()]
        return t_ns, datas

    def messages(self, topic: str) -> list[Any]:
        """Every message of ``topic`` as decoded JSON, oldest first (RecordingError for a
        topic that is not JSON-encoded)."""
        self._json_topic(topic)
        return bulk_json(self.raw_messages(topic)[1])

    def times_s(self, topic: str) -> np.ndarray:
        """Log times (n,) epoch s of ``topic``."""
        if topic not in self._topic_cids:
            return np.zeros(0)
        if topic not in self._times_cache:
            self._times_of([topic])
        return self._times_cache[topic] * 1e-9

    # -- typed views -------------------------------------------------------------------------
    def bodies(self) -> list[str]:
        """Rigid bodies with a pose topic (/mocap/<body>/pose), sorted."""
        return sorted(
            t[len("/mocap/") : -len("/pose")]
            for t in self._topic_cids
            if t.startswith("/mocap/") and t.endswith("/pose")
        )

    def _pose_topic(self, name: str) -> str:
        topic = pose_topic(name)
        if not self._json_topic(topic):
            if not self.bodies():
                raise RecordingError(
                    f"{self.path}: no pose samples at all (rigid body '{name}' wanted"
                    + (
                        "; a sweep made with --log-frames none keeps only its per-state summaries"
                        if self.metadata.get("sweep_log_frames") == "none"
                        else ""
                    )
                    + ")"
                )
            raise RecordingError(
                f"{self.path}: no rigid body '{name}' (expected one of: {', '.join(self.bodies())})"
            )
        return topic

    _POSQ_EMPTY = (np.zeros((0, 3)), np.zeros((0, 4)), np.zeros(0, bool))
    _TRACK_EMPTY = (np.zeros(0, bool), np.zeros(0), np.zeros(0, np.int64), np.zeros(0))

    @staticmethod
    def _sorted(
        t: np.ndarray, cols: tuple[np.ndarray, ...]
    ) -> tuple[np.ndarray, tuple[np.ndarray, ...]]:
        """Log-time order (stable): file order for every file hsa writes."""
        if t.size < 2 or not np.any(np.diff(t) < 0):
            return t, cols
        order = np.argsort(t, kind="stable")
        return t[order], tuple(c[order] for c in cols)

    def _decode(
        self, name: str, tracking: bool
    ) -> tuple[np.ndarray, tuple[np.ndarray, ...], np.ndarray, tuple[np.ndarray, ...] | None]:
        """Pose (and, if asked, tracking) of body ``name`` in one pass: (pose times,
        (pos, quat, ok), tracking times, tracking columns or None)."""
        ptopic = self._pose_topic(name)
        groups = {"pose": [ptopic]}
        decode: dict[str, Any] = {"pose": decode_poses}
        ttopic = tracking_topic(name)
        if tracking and self._json_topic(ttopic) and self._count(ttopic):
            groups["tracking"] = [ttopic]
            decode["tracking"] = decode_tracking
        got = self._stream(
            groups, decode, {"pose": self._POSQ_EMPTY, "tracking": self._TRACK_EMPTY}
        )
        t, posq = got["pose"]
        if "tracking" not in got:
            return t, posq, np.zeros(0, np.int64), None
        tt, tcols = got["tracking"]
        return t, posq, tt, tcols

    def positions(self, name: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Just the poses of body ``name``: time_s (N,), position_m (N, 3), quat_xyzw (N, 4)
        (no tracking join; non-numeric entries NaN). ``pose(name)`` has everything."""
        if name in self._pose_cache:
            p = self._pose_cache[name]
            return p.time_s, p.position_m, p.quat_xyzw
        out = self._posq_cache.get(name)
        if out is None:
            t_ns, (pos, quat, _ok), _tt, _tc = self._decode(name, tracking=False)
            out = self._posq_cache[name] = (t_ns * 1e-9, pos, quat)
        return out[0], out[1], out[2]

    def pose(self, name: str) -> PoseArrays:
        """Samples of rigid body ``name``: pose joined with its tracking by log time."""
        if name in self._pose_cache:
            return self._pose_cache[name]
        t_ns, (pos, quat, ok), tt_ns, tcols = self._decode(name, tracking=True)
        self._posq_cache.pop(name, None)  # from now on kept in the PoseArrays
        n = t_ns.shape[0]
        valid = ok.copy()
        err = np.full(n, np.nan)
        fnum = np.full(n, -1, np.int64)
        motive = np.full(n, np.nan)
        if tcols is not None and tt_ns.size:
            tv, terr, tf, tm = tcols
            if tt_ns.shape == t_ns.shape and np.array_equal(tt_ns, t_ns):
                idx = np.arange(n)
                have = np.ones(n, bool)
            else:  # pair by log time (a foreign or partial file)
                idx = np.clip(np.searchsorted(tt_ns, t_ns), 0, len(tt_ns) - 1)
                have = tt_ns[idx] == t_ns
            valid = ok & have & tv[idx]
            err = np.where(have, terr[idx], np.nan)
            fnum = np.where(have, tf[idx], -1)
            motive = np.where(have, tm[idx], np.nan)
        out = PoseArrays(t_ns * 1e-9, motive, fnum, pos, quat, valid, err)
        self._pose_cache[name] = out
        return out

    def _servo(self, topic: str, targets: bool) -> ServoArrays:
        out = self._servo_cache.get(topic)
        if out is None:
            out = self._servo_cache[topic] = self._decode_servo(topic, targets)
        return out

    def _decode_servo(self, topic: str, targets: bool) -> ServoArrays:
        if not self._json_topic(topic) or not self._count(topic):
            return ServoArrays.empty()
        empty = (np.zeros((0, 4)), np.zeros((0, 4)), np.zeros(0, bool), np.zeros(0))
        got = self._stream(
            {"servo": [topic]}, {"servo": lambda b: decode_servo(b, targets)}, {"servo": empty}
        )
        t, (theta, pulse, moving, speed) = got["servo"]
        return ServoArrays(t * 1e-9, theta, pulse, moving, speed)

    @property
    def servo_state(self) -> ServoArrays:
        """/servo/state, decoded on first access and kept (do not modify the arrays)."""
        return self._servo(SERVO_STATE_TOPIC, targets=False)

    @property
    def servo_targets(self) -> ServoArrays:
        """/servo/targets, decoded on first access and kept (do not modify the arrays)."""
        return self._servo(SERVO_TARGETS_TOPIC, targets=True)

    @property
    def sweep_states(self) -> list[dict[str, Any]]:
        """/sweep/state messages, decoded on first access; a new list each time, the dicts
        shared (do not modify them)."""
        if self._states_cache is None:
            self._states_cache = [
                m for m in self.messages(SWEEP_STATE_TOPIC) if isinstance(m, dict)
            ]
        return list(self._states_cache)

    @property
    def message_count(self) -> int:
        return sum(ch.count for ch in self._walker.channels.values())

    @property
    def time_range_s(self) -> tuple[float, float]:
        """(first, last) log time over all topics, epoch s (NaN, NaN when empty)."""
        lo, hi = math.inf, -math.inf
        for ch in self._walker.channels.values():
            if ch.count:
                lo, hi = min(lo, ch.first_ns), max(hi, ch.last_ns)
        return (lo * 1e-9, hi * 1e-9) if lo <= hi else (math.nan, math.nan)


class _Scan:
    """The first pass: every record walked in file order, chunks checked on a thread pool
    (decompression and CRC release the GIL) a few at a time, nothing of them kept but
    which channels they hold and how many messages, and the data-section CRC computed as
    the bytes go by."""

    def __init__(self, path: Path, fh: Any) -> None:
        self.path = path
        self.fd = fh.fileno()
        self.size = os.fstat(self.fd).st_size
        self.walker = _Walker()
        self.pieces: list[_Piece] = []
        self.metadata: dict[str, dict[str, str]] = {}
        self.attachments: dict[str, bytes] = {}
        self.library = ""
        self.messages = 0
        self.chunks = 0
        self.chunks_skipped = 0
        self.last_ns = -1
        self.crc = 0

    def read(self, n: int, off: int) -> bytes:
        try:
            return _pread(self.fd, n, off)
        except OSError as exc:
            raise RecordingError(f"{self.path}: cannot read ({exc.strerror or exc})") from None

    def take(self, piece: _Piece, raw: bytes | None) -> None:
        """A piece's records (None: its chunk did not decompress or failed its CRC)."""
        if raw is None:
            self.chunks_skipped += 1
            return
        try:
            spans = self.walker.spans(raw, piece.index)
        except (_Bad, struct.error, UnicodeDecodeError):
            if piece.chunk:
                self.chunks_skipped += 1
            return
        if piece.chunk:
            self.chunks += 1
        piece.indexed = self.walker.last_indexed
        if not spans:
            return
        piece.channels = frozenset(spans)
        self.pieces.append(piece)
        for c, (_s, _e, t) in spans.items():
            ch = self.walker.channels[c]
            lo, hi = int(t.min()), int(t.max())
            ch.first_ns = lo if ch.count == 0 else min(ch.first_ns, lo)
            ch.last_ns = max(ch.last_ns, hi)
            ch.count += int(t.shape[0])
            self.messages += int(t.shape[0])
            self.last_ns = max(self.last_ns, hi)
            piece.first_ns = lo if piece.count == 0 else min(piece.first_ns, lo)
            piece.last_ns = max(piece.last_ns, hi)
            piece.count += int(t.shape[0])


def _check(body: bytes) -> bytes | None:
    try:
        return _decompress_chunk(body, 0, len(body))
    except (_Bad, struct.error, UnicodeDecodeError):
        return None


def read_recording(path: str | Path) -> Recording:
    """Read an MCAP recording (finished or truncated by a crash) as a ``Recording``.

    Raises RecordingError (one line) for a missing file or one that is not MCAP.
    ``rec.recovered`` is a ``RecoveryInfo`` when the file was not finished (or had corrupt
    chunks that were skipped). The file stays open until ``rec.close()`` (or the object is
    collected): topics are decoded from it when first asked for.
    """
    p = Path(path)
    fh = open_input(p, "an .mcap recording")  # a FIFO or device fails here, at once
    try:
        return _read(p, fh)
    except BaseException:
        fh.close()
        raise


def _read(p: Path, fh: Any) -> Recording:
    sc = _Scan(p, fh)
    size = sc.size
    head = sc.read(8, 0)
    if len(head) < 8 or head != MAGIC:
        raise RecordingError(
            f"{p}: not an MCAP file (bad magic; expected an .mcap recording "
            "written by hsa log, sweep or play)"
        )
    sc.crc = zlib.crc32(head)
    library = ""
    data_crc = "absent"
    inflated = 0  # uncompressed bytes the chunks claim so far
    pending: _Piece | None = None  # the last chunk, collecting its message indexes
    ahead: deque[tuple[_Piece, Future[bytes | None]]] = deque()
    pool = ThreadPoolExecutor(max_workers=2)

    def settle(limit: int) -> None:
        while len(ahead) > limit:
            piece, fut = ahead.popleft()
            sc.take(piece, fut.result())

    off = 8
    finished = False
    reason = ""
    try:
        while True:
            if off == size:
                reason = "file ends without a footer (the writer did not finish: crash or kill)"
                break
            if off + 9 > size:
                reason = "file ends inside a record header"
                break
            hdr = sc.read(9, off)
            op, length = _HDR.unpack_from(hdr)
            body_off = off + 9
            end = body_off + length
            if end > size:
                if end - size > max(size, _MAX_CUT_BYTES):  # no writer got that far
                    raise RecordingError(
                        f"{p}: record (opcode 0x{op:02x}) at byte {off} claims {length:,} "
                        f"bytes but the file holds only {size - body_off:,} after it "
                        "(corrupt; expected an .mcap recording)"
                    )
                reason = f"last record (opcode 0x{op:02x}) is cut off"
                break
            body = sc.read(length, body_off)
            if op == OP_DATA_END:
                crc_now = sc.crc
            sc.crc = zlib.crc32(body, zlib.crc32(hdr, sc.crc))
            if op == OP_MESSAGE_INDEX:
                if pending is not None and length >= 6:
                    cid, nbytes = struct.unpack_from("<HI", body, 0)
                    if 6 + nbytes <= length and nbytes % 16 == 0:
                        pairs = np.frombuffer(body, "<u8", nbytes // 8, 6).reshape(-1, 2)
                        pending.index.append((cid, pairs))
                off = end
                continue
            pending = None
            try:
                if op == OP_CHUNK:
                    usize, clen = _chunk_sizes(body, 0, length)
                    inflated += usize
                    if (
                        usize > _MAX_RATIO * clen + _RATIO_SLACK
                        or inflated > _MAX_RATIO * size + _TOTAL_SLACK
                    ):
                        raise RecordingError(
                            f"{p}: chunk at byte {off} claims {usize:,} bytes uncompressed "
                            f"from {clen:,} compressed (over {_MAX_RATIO}x: corrupt or a "
                            "decompression bomb; expected an .mcap recording)"
                        )
                    # a corrupt chunk is skipped in take(); the records after it may be fine
                    settle(_AHEAD)
                    pending = _Piece(body_off, end, chunk=True)
                    ahead.append((pending, pool.submit(_check, body)))
                elif op in (OP_MESSAGE, OP_SCHEMA, OP_CHANNEL):  # unchunked file
                    settle(0)
                    sc.take(_Piece(body_off, end, chunk=False), hdr + body)
                elif op == OP_METADATA:
                    name, o = _str(body, 0, length)
                    data, _ = _strmap(body, o, length)
                    sc.metadata.setdefault(name, {}).update(data)
                elif op == OP_ATTACHMENT:
                    o = 16
                    name, o = _str(body, o, length)
                    _media, o = _str(body, o, length)
                    (dlen,) = _U64.unpack_from(body, o)
                    if o + 8 + dlen > length:
                        raise _Bad("attachment data past record end")
                    sc.attachments[name] = body[o + 8 : o + 8 + dlen]
                elif op == OP_HEADER:
                    _profile, o = _str(body, 0, length)
                    library, _ = _str(body, o, length)
                elif op == OP_DATA_END:
                    (crc,) = _U32.unpack_from(body, 0) if length >= 4 else (0,)
                    if crc:  # 0: the writer did not compute it
                        data_crc = "ok" if crc_now == crc else "mismatch"
                elif op == OP_FOOTER:
                    finished = end + 8 <= size and sc.read(8, end) == MAGIC
                    if not finished:
                        reason = "footer not followed by the closing magic"
                    break
                elif op == 0 or 0x0F < op < 0x80:
                    reason = f"unknown record opcode 0x{op:02x} at byte {off} (corrupt data)"
                    break
            except (_Bad, struct.error, UnicodeDecodeError) as exc:
                reason = f"corrupt record (opcode 0x{op:02x}) at byte {off}: {exc}"
                break
            off = end
        settle(0)
    finally:  # also when a bound raises: no chunk left decompressing
        pool.shutdown(cancel_futures=True)
    if off <= 8 and not finished:
        raise RecordingError(f"{p}: MCAP magic but no readable records ({reason})")
    recovered = None
    if not finished or sc.chunks_skipped or data_crc == "mismatch":
        if not reason and sc.chunks_skipped:
            reason = "corrupt chunks skipped"
        if data_crc == "mismatch":
            reason = (reason + "; " if reason else "") + (
                "data-section CRC mismatch (bytes outside the chunks are damaged)"
            )
        recovered = RecoveryInfo(
            bytes_total=size,
            bytes_used=size if finished else off,
            chunks=sc.chunks,
            chunks_skipped=sc.chunks_skipped,
            messages=sc.messages,
            last_time_s=sc.last_ns * 1e-9 if sc.last_ns >= 0 else math.nan,
            reason=reason,
        )
    rec = Recording(p, fh, sc.walker, sc.pieces, sc.metadata, sc.attachments, library, recovered)
    rec.data_crc = data_crc
    return rec


def read_recordings(paths: Iterable[str | Path]) -> list[Recording]:
    """Read several recordings (e.g. a sweep resumed across files), in the given order."""
    return [read_recording(p) for p in paths]


__all__ = [
    "MESSAGE_BODY_OFFSET",
    "OP_CHUNK",
    "OP_DATA_END",
    "OP_FOOTER",
    "ChannelInfo",
    "ChunkInfo",
    "ChunkReader",
    "LoadedChunk",
    "MessageSpans",
    "Recording",
    "read_recording",
    "read_recordings",
]
