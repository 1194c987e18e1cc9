"""MCAP recordings: a crash-safe writer and a fast, truncation-tolerant reader.

Layout (docs/recording-format.md is the reference): JSON messages with ``jsonschema``
schemas, zstd chunks closed at least every ``flush_interval_s`` (so a ``kill -9`` loses at
most that much), poses in Foxglove's own schemas so the file opens in Foxglove's 3D panel.
``log_time`` is the host receive time in ns since the Unix epoch; Motive's own timestamp
is kept in ``hsa.Tracking``.

The reader does not use the mcap library's per-message iterator: it walks the records
itself, decompresses each chunk once, and decodes every topic's message bodies in bulk
(one regex pass over the joined bodies for the fixed key order this writer uses, with a
``json.loads`` fallback for anything else), handing back numpy arrays per topic.
"""

from __future__ import annotations

import contextlib
import errno
import json
import math
import os
import re
import struct
import sys
import threading
import time
import zlib
from collections.abc import Iterable, Sequence
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass
from datetime import UTC, datetime
from functools import cache
from importlib import resources
from pathlib import Path
from typing import IO, Any

import numpy as np
import zstandard
from mcap.writer import CompressionType, IndexType, Writer

from hsa_cli import __version__
from hsa_cli.errors import RecordingError
from hsa_cli.files import atomic_write, discard_stream, open_new_stream
from hsa_cli.jsonable import jsonable
from hsa_cli.mocap import MocapFrame
from hsa_cli.recording.errors import RecordingWriteError
from hsa_cli.recording.inputs import open_input
from hsa_cli.recording.jsoncheck import compile_schema
from hsa_cli.sim.clock import Clock, RealClock

RECORDING_FORMAT = "2"  # 2: /tf is one foxglove.FrameTransforms per frame
WORLD_FRAME = "world"  # frame_id of every pose: Motive's world frame
TF_TOPIC = "/tf"
SERVO_STATE_TOPIC = "/servo/state"
SERVO_TARGETS_TOPIC = "/servo/targets"
SWEEP_STATE_TOPIC = "/sweep/state"
META_NAME = "hsa"  # the metadata record that says what made the file
JSON_ENCODING = "json"  # the only message encoding hsa decodes
MAGIC = b"\x89MCAP0\r\n"

SCHEMA_NAMES = ("foxglove.PoseInFrame", "foxglove.FrameTransforms", "hsa.Tracking",
                "hsa.ServoState", "hsa.ServoTargets", "hsa.SweepState",
                "foxglove.FrameTransform")  # the last: /tf of format-1 files


@cache
def schema_text(name: str) -> str:
    """The JSON schema text shipped for ``name`` (e.g. ``"hsa.SweepState"``)."""
    return resources.files("hsa_cli.recording").joinpath("schemas", f"{name}.json").read_text(
        encoding="utf-8")


@cache
def schema(name: str) -> dict[str, Any]:
    return json.loads(schema_text(name))


@cache
def schema_check(name: str) -> Any:
    """The checker of ``name``'s schema, compiled once (see jsoncheck: no jsonschema
    dependency at run time)."""
    return compile_schema(schema(name))


def pose_topic(body: str) -> str:
    return f"/mocap/{body}/pose"


def tracking_topic(body: str) -> str:
    return f"/mocap/{body}/tracking"


# ---------------------------------------------------------------------------------------
# JSON encoding: f-strings with a fixed key order (fast, and what the reader's bulk path
# expects). repr(float) is the shortest round-trip form and valid JSON for finite values.

_frepr = float.__repr__


def _num(x: float) -> str:
    x = float(x)
    return _frepr(x) if math.isfinite(x) else "null"


def _stamp(t_ns: int) -> str:
    return f'{{"sec":{t_ns // 1_000_000_000},"nsec":{t_ns % 1_000_000_000}}}'


def _time_ns(time_s: float) -> int:
    t = float(time_s)
    if not math.isfinite(t) or t < 0 or t >= _T_MAX:
        raise RecordingError(f"message time {time_s!r} s, expected a finite epoch time >= 0 "
                             "(and before the year 2262)")
    return round(t * 1e9)




def _four(values: Any, what: str) -> list[float]:
    arr = np.asarray(values, dtype=float).reshape(-1)
    if arr.shape != (4,):
        raise RecordingError(f"{what} has {arr.size} values, expected 4 (A, B, C, D)")
    return arr.tolist()


# ---------------------------------------------------------------------------------------
# Writer

_MSG_HDR = struct.Struct("<BQHIQQ").pack  # opcode, length, channel, sequence, log, publish
# Measured numbers (poses, marker errors, Motive time, servo angles and pulses): fixed
# point with 9 decimals (1 nm, 1e-9 of a unit quaternion, 1 ns): far below Motive's own
# resolution, cheaper to write than repr's shortest round-trip form, and parsed by the
# reader in bulk without per-number work (_fixed_numbers).
_G = "%.9f"
_T_MAX = 2**63 / 1e9  # log times are u64 ns
_POS = f'{{"x":{_G},"y":{_G},"z":{_G}}}'
_ROT = f'{{"x":{_G},"y":{_G},"z":{_G},"w":{_G}}}'
_POS0 = _POS % (0, 0, 0)
_ROT0 = _ROT % (0, 0, 0, 1)


def _fix(x: float) -> str:
    """``x`` as fixed point (9 decimals), or null when not finite."""
    x = float(x)
    return _G % x if math.isfinite(x) else "null"


class _BlockIndex:
    """A MessageIndex record for the mcap Writer's chunk builder, its (log_time, offset)
    pairs already packed (the library's own writes them one struct call at a time)."""

    __slots__ = ("channel_id", "data")

    def __init__(self, channel_id: int, data: bytes) -> None:
        self.channel_id = channel_id
        self.data = data

    def write(self, stream: Any) -> None:
        stream.write(struct.pack("<BQHI", 7, 6 + len(self.data), self.channel_id,
                                 len(self.data)) + self.data)


_os_write = os.write


class _Sink:
    """The file the mcap Writer writes into. Every write goes straight to the OS
    (``os.write``, no Python-side buffer; the mcap Writer already hands over whole records,
    a chunk at a time), so the bytes on disk are always an exact prefix of whole writes.

    A write that fails (disk full, I/O error, file size limit) is undone with ftruncate,
    leaving the file ending at the last complete record, and turns into a one-line
    ``RecordingWriteError`` (exit 1). The sink then refuses every further write: the mcap
    Writer's own state no longer matches the file, so the file is left as a truncated
    recording, which the reader and ``hsa recover`` read up to that point.
    """

    def __init__(self, fh: IO[bytes], path: Path, keeps_prefix: bool = True) -> None:
        fh.flush()
        self._keeps_prefix = keeps_prefix  # False: the caller removes the file on failure
        self._fd = fh.fileno()
        self._pos = fh.tell()
        self._path = path
        self.failed: str | None = None  # the error message once a write has failed
        self.reason = ""  # the OS's words for it
        self.raised = False  # whether a caller has been told (the flush thread does not count)
        self.write_fn = _os_write  # tests replace it to simulate a full disk

    def error(self) -> RecordingWriteError:
        self.raised = True
        return RecordingWriteError(self.failed or f"{self._path}: cannot write the recording")

    def write(self, data: bytes | bytearray | memoryview) -> int:
        if self.failed is not None:
            raise self.error()
        view = memoryview(data).cast("B")
        start, done, size = self._pos, 0, len(view)
        try:
            while done < size:
                n = self.write_fn(self._fd, view[done:])
                if n <= 0:  # a file system that takes nothing and says no error
                    raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
                done += n
        except OSError as exc:
            self._fail(start, exc)
            raise self.error() from None
        self._pos = start + size
        return size

    def _fail(self, good: int, exc: OSError) -> None:
        with contextlib.suppress(OSError):
            os.ftruncate(self._fd, good)
        self._pos = good
        self.reason = exc.strerror or str(exc)
        self.failed = f"{self._path}: cannot write the recording ({self.reason})"
        if self._keeps_prefix:
            self.failed += (f"; the file keeps its first {good} bytes (every chunk written "
                            "before: it reads as it is, `hsa recover` finishes it)")

    def tell(self) -> int:
        return self._pos

    def flush(self) -> None:
        """Nothing to do: every write already went to the OS."""

    def fsync(self) -> None:
        try:
            os.fsync(self._fd)
        except OSError as exc:
            if exc.errno == errno.EINVAL:  # not a file that can be synced (a pipe, a tty)
                return
            if self.failed is None:
                self._fail(self._pos, exc)
            raise self.error() from None


class RecordingWriter:
    """Write one recording; a context manager (the file is finished on exit, even on error).

    path: output .mcap, written in place so a crash leaves a readable prefix (every chunk
      up to the last flush). An existing file is refused unless ``force``; the folder must
      exist (the rules of ``hsa_cli.files``: one-line InputErrors naming ``label``, default
      ``recording``); a writer that cannot start leaves no file behind.
      stream: write into this open binary file instead (the caller created it and removes
      it on failure, e.g. ``hsa_cli.files.atomic_write``'s temp file; ``path`` then only
      names it in messages).
    rig: a ``Rig`` whose TOML text is attached and whose source
      goes into the metadata. command: the command line (default: ``sys.argv``).
    metadata: extra key/values (stored in the ``hsa`` metadata record, values as strings;
      dicts and lists JSON-encoded). clock: timestamps nothing itself (it dates the rig
      attachment and a sweep state without times). The open chunk is closed when it
      reaches ``chunk_bytes`` or is ``flush_interval_s`` old by the wall clock (checked
      after each write, and by a background thread while the writer is idle): a crash
      loses wall time, so a simulated clock running far ahead does not make tiny chunks.
    tf: also write every frame's transforms on /tf (Foxglove's named frames). False leaves
      the pose topics alone (they show in Foxglove's 3D panel as they are) and makes the
      file about a fifth smaller; the metadata says ``tf = false``.

    A write the OS refuses (disk full, I/O error) raises ``RecordingWriteError`` (exit 1)
    from the call that wrote, or from the next call when the background flush hit it; the
    file then ends at its last complete record, every later write raises the same error,
    and ``close()`` (the ``with`` exit) just closes the file: it reads as a recording cut
    off there (``hsa recover`` finishes it).
    """

    def __init__(
        self,
        path: str | Path,
        *,
        rig: Any = None,
        command: str | None = None,
        metadata: dict[str, Any] | None = None,
        simulated: bool = False,
        seed: int | None = None,
        speed_rpm: float | None = None,
        source: str | None = None,
        clock: Clock | None = None,
        flush_interval_s: float = 0.5,
        chunk_bytes: int = 1 << 20,
        background_flush: bool = True,
        tf: bool = True,
        force: bool = False,
        stream: IO[bytes] | None = None,
        label: str | None = None,
    ) -> None:
        self.path = Path(path)
        self._clock: Clock = clock or RealClock()
        self._flush_interval_s = float(flush_interval_s)
        self._chunk_bytes = int(chunk_bytes)
        self._lock = threading.RLock()
        self._closed = False
        self._thread: threading.Thread | None = None
        self._own = stream is None
        # refuses an existing file without force, a missing folder, a non-regular file
        self._file = stream if stream is not None else open_new_stream(
            self.path, force=force, label=label or "recording")
        try:
            self._sink = _Sink(self._file, self.path, keeps_prefix=self._own)
            self._start(rig, command, metadata, simulated, seed, speed_rpm, source, tf)
        except RecordingWriteError:
            if self._own:
                discard_stream(self._file, self.path)
            raise RecordingWriteError(f"{self.path}: cannot start the recording "
                                      f"({self._sink.reason})") from None
        except OSError as exc:  # e.g. fileno()/tell() of an odd stream
            if self._own:
                discard_stream(self._file, self.path)
            raise RecordingWriteError(f"{self.path}: cannot start the recording "
                                      f"({exc.strerror or exc})") from None
        except BaseException:
            if self._own:
                discard_stream(self._file, self.path)
            raise
        self._stop = threading.Event()
        if background_flush:
            self._thread = threading.Thread(target=self._flush_loop, name="mcap-flush",
                                            daemon=True)
            self._thread.start()

    def _start(self, rig: Any, command: str | None, metadata: dict[str, Any] | None,
               simulated: bool, seed: int | None, speed_rpm: float | None,
               source: str | None, tf: bool) -> None:
        """The mcap Writer on the sink, header, metadata and rig attachment, on disk."""
        # Chunks are closed only by this class (size or time, always between message
        # groups), so the library's own size trigger is disabled. The data-section CRC
        # (DataEnd record) covers every byte before the summary; chunk CRCs their content.
        self._mcap = Writer(self._sink, chunk_size=1 << 62, compression=CompressionType.ZSTD,
                            index_types=IndexType.ALL, enable_crcs=True,
                            enable_data_crcs=True)
        self._mcap.start(profile="", library=f"hsa/{__version__}")
        self._schema_ids: dict[str, int] = {}
        self._channel_ids: dict[str, int] = {}
        self._seq: dict[int, int] = {}  # channel id -> next sequence number
        # pending message records (finished bytes), their (channel, log_time, offset)
        # triples flattened, and their total size: see _dump
        self._parts: list[bytes] = []
        self._meta: list[int] = []
        self._buf_len = 0
        self._last_flush_mono_s = time.monotonic()
        self._bodies: dict[str, tuple[Any, ...]] = {}
        self._tf_cid = -1
        self._tf = bool(tf)
        self._fast = (getattr(self._mcap, "_Writer__chunk_builder", None),
                      getattr(self._mcap, "_Writer__statistics", None))

        meta: dict[str, str] = {
            "recording_format": RECORDING_FORMAT,
            "tool": "hsa",
            "tool_version": __version__,
            "command": command if command is not None else " ".join(
                [Path(sys.argv[0]).name, *sys.argv[1:]]),
            "created_utc": datetime.now(UTC).isoformat(timespec="seconds"),
            "simulated": "true" if simulated else "false",
            "python": sys.version.split()[0],
            "tf": "true" if tf else "false",
        }
        if seed is not None:
            meta["seed"] = str(seed)
        if speed_rpm is not None:
            meta["speed_rpm"] = _num(speed_rpm)
        if source is not None:
            meta["source"] = source
        if rig is not None:
            meta["rig_config"] = str(getattr(rig, "source", ""))
            meta["base_body"] = str(getattr(rig, "base_body", ""))
            meta["platform_body"] = str(getattr(rig, "platform_body", ""))
        for key, value in (metadata or {}).items():
            meta[str(key)] = value if isinstance(value, str) else json.dumps(jsonable(value))
        self.metadata = meta
        self._mcap.add_metadata(META_NAME, meta)
        rig_text = getattr(rig, "text", "") if rig is not None else ""
        if rig_text:
            now_ns = _time_ns(self._clock.now())
            self._mcap.add_attachment(now_ns, now_ns, "rig.toml", "application/toml",
                                      rig_text.encode("utf-8"))

    # -- context manager -----------------------------------------------------------------
    def __enter__(self) -> RecordingWriter:
        return self

    def __exit__(self, exc_type: Any, exc: Any, tb: Any) -> None:
        if exc_type is None:
            self.close()
            return
        # an error is on its way out already: a failure to finish must not replace it (the
        # file then reads as cut off at its last complete record)
        with contextlib.suppress(RecordingWriteError):
            self.close()

    # -- channels ------------------------------------------------------------------------
    def _channel(self, topic: str, schema_name: str) -> int:
        cid = self._channel_ids.get(topic)
        if cid is None:
            sid = self._schema_ids.get(schema_name)
            if sid is None:
                sid = self._mcap.register_schema(schema_name, "jsonschema",
                                                 schema_text(schema_name).encode("utf-8"))
                self._schema_ids[schema_name] = sid
            cid = self._mcap.register_channel(topic, JSON_ENCODING, sid)
            self._channel_ids[topic] = cid
            self._seq[cid] = 0
        return cid

    def _add(self, topic: str, schema_name: str, t_ns: int, data: str) -> None:
        raw = data.encode("utf-8")
        cid = self._channel(topic, schema_name)
        seq = self._seq[cid]
        self._seq[cid] = seq + 1
        rec = _MSG_HDR(OP_MESSAGE, 22 + len(raw), cid, seq & 0xFFFFFFFF, t_ns, t_ns) + raw
        self._meta += (cid, t_ns, self._buf_len)
        self._parts.append(rec)
        self._buf_len += len(rec)

    def _after_group(self) -> None:
        """Close the chunk when it is big or old: only between message groups, so a frame's
        pose, tf and tracking messages always land in the same chunk."""
        if self._buf_len >= self._chunk_bytes or (
                time.monotonic() - self._last_flush_mono_s >= self._flush_interval_s):
            self._flush_locked()

    def _dump(self) -> None:
        """Hand the pending message records to the mcap Writer as one block.

        Messages are built here as finished MCAP Message records (a per-message
        ``Writer.add_message`` costs more than formatting them); the library's own chunk
        builder receives the block and per-channel MessageIndex records, and its statistics
        are updated to match, so the library still writes the chunk (compression, CRC,
        chunk index) and the whole summary. Without those internals (another mcap version)
        each message goes through ``add_message``.
        """
        if not self._parts:
            return
        blob = b"".join(self._parts)
        meta = np.array(self._meta, np.int64).reshape(-1, 3)
        self._parts = []
        self._meta = []
        self._buf_len = 0
        cb, stats = self._fast
        if cb is None or stats is None:
            for cid, t, off in meta.tolist():
                n = _U64.unpack_from(blob, off + 1)[0]
                seq = _U32.unpack_from(blob, off + 11)[0]
                self._mcap.add_message(cid, t, blob[off + 31:off + 9 + n], t, seq)
            return
        base = cb.count
        cb.record_writer.write(blob)
        t_lo, t_hi = int(meta[:, 1].min()), int(meta[:, 1].max())
        if cb.num_messages == 0:
            cb.message_start_time = t_lo
        cb.message_start_time = min(cb.message_start_time, t_lo)
        cb.message_end_time = max(cb.message_end_time, t_hi)
        cb.num_messages += meta.shape[0]
        if stats.message_count == 0:
            stats.message_start_time = t_lo
        stats.message_start_time = min(stats.message_start_time, t_lo)
        stats.message_end_time = max(stats.message_end_time, t_hi)
        stats.message_count += meta.shape[0]
        order = np.argsort(meta[:, 0], kind="stable")
        cids, starts, counts = np.unique(meta[order, 0], return_index=True,
                                         return_counts=True)
        pairs = np.empty((meta.shape[0], 2), "<u8")
        pairs[:, 0] = meta[order, 1]
        pairs[:, 1] = meta[order, 2] + base
        for cid, a, k in zip(cids.tolist(), starts.tolist(), counts.tolist(), strict=True):
            stats.channel_message_counts[cid] += k
            prev = cb.message_indices.get(cid)
            cb.message_indices[cid] = _BlockIndex(
                cid, (prev.data if prev is not None else b"") + pairs[a:a + k].tobytes())

    def _flush_locked(self) -> None:
        if self._parts:
            self._dump()
            self._mcap.flush()
        self._last_flush_mono_s = time.monotonic()

    def _flush_loop(self) -> None:
        period = max(0.02, self._flush_interval_s / 4)
        while not self._stop.wait(period):
            with self._lock:
                if self._closed or self._sink.failed is not None:
                    return
                if self._parts and (
                        time.monotonic() - self._last_flush_mono_s >= self._flush_interval_s):
                    try:
                        self._flush_locked()
                    except RecordingWriteError:
                        self._sink.raised = False  # nobody heard it: the next call raises it
                        return

    def _check_open(self) -> None:
        if self._sink.failed is not None:
            raise self._sink.error()
        if self._closed:
            raise RecordingError(f"{self.path}: recording already closed")

    @property
    def failed(self) -> bool:
        """Whether a write failed (the file ends at the last complete record)."""
        return self._sink.failed is not None

    def _body_enc(self, name: str) -> tuple[Any, ...]:
        """First sample of body ``name``: its channels and %-templates of its messages, the
        names already JSON-encoded (fixed key order: what the reader's bulk path expects).
        """
        jname = json.dumps(name).replace("%", "%%")
        jworld = json.dumps(WORLD_FRAME)
        enc = (
            f'%s"frame_id":{jworld},"pose":{{"position":%s,"orientation":%s}}}}',
            f'%s"parent_frame_id":{jworld},"child_frame_id":{jname},'
            f'"translation":%s,"rotation":%s}}',
            f'%s"body":{jname},"body_id":%d,"valid":%s,"mean_error_m":{_G},'
            f'"frame_number":%d,"motive_time_s":%s}}',
            self._channel(pose_topic(name), "foxglove.PoseInFrame"),
            self._channel(tracking_topic(name), "hsa.Tracking"),
        )
        if self._tf_cid < 0 and self._tf:
            self._tf_cid = self._channel(TF_TOPIC, "foxglove.FrameTransforms")
        self._bodies[name] = enc
        return enc

    # -- public writes -------------------------------------------------------------------
    def write_mocap_frame(self, frame: MocapFrame) -> None:
        """Every body of ``frame``: foxglove.PoseInFrame on /mocap/<body>/pose and
        hsa.Tracking on /mocap/<body>/tracking, and (unless made with ``tf=False``) one
        foxglove.FrameTransforms on /tf holding every body's transform, all at log_time =
        ``frame.host_time_s``. Numbers are fixed point with 9 decimals (see _G). A
        non-finite pose is written as the origin with identity rotation and tracking
        valid = false (JSON has no NaN)."""
        # The hot path of every recording (~120-1000 frames/s live, as fast as the CPU
        # goes in a simulated sweep): finished MCAP message records are appended to
        # self._parts, their (channel, log_time, offset) to self._meta; see _dump.
        with self._lock:
            if self._closed or self._sink.failed is not None:
                self._check_open()
            t = float(frame.host_time_s)
            if not (t >= 0 and t < _T_MAX):
                _time_ns(t)  # raises the one-line error
            t_ns = round(t * 1e9)
            sec, nsec = divmod(t_ns, 1_000_000_000)
            ts = f'{{"timestamp":{{"sec":{sec},"nsec":{nsec}}},'
            motive = _fix(frame.motive_time_s)
            fnum = int(frame.frame_number)
            bodies = self._bodies
            seqs = self._seq
            parts = self._parts
            meta = self._meta
            off = self._buf_len
            hdr = _MSG_HDR
            isfinite = math.isfinite
            tfs: list[str] | None = [] if self._tf else None
            for name, body in frame.bodies.items():
                ptpl, tftpl, ttpl, pcid, tcid = bodies.get(name) or self._body_enc(name)
                valid = bool(body.tracking_valid)
                try:
                    px, py, pz = body.position_m
                    qx, qy, qz, qw = body.quat_xyzw
                    # one sum: NaN and +-inf propagate (a sum overflowing from finite
                    # values would mean a pose of ~1e308 m, garbage anyway)
                    finite = isfinite(px + py + pz + qx + qy + qz + qw)
                    if finite:
                        pos = _POS % (px, py, pz)
                        rot = _ROT % (qx, qy, qz, qw)
                except (TypeError, ValueError):
                    finite = False
                if not finite:
                    pos, rot, valid = _POS0, _ROT0, False
                err = float(body.mean_error_m)
                if not (isfinite(err) and err >= 0):
                    err = 0.0
                raw_p = (ptpl % (ts, pos, rot)).encode()
                raw_t = (ttpl % (ts, int(body.body_id), "true" if valid else "false", err,
                                 fnum, motive)).encode()
                if tfs is not None:
                    tfs.append(tftpl % (ts, pos, rot))
                sp, st = seqs[pcid], seqs[tcid]
                seqs[pcid] = sp + 1
                seqs[tcid] = st + 1
                r1 = hdr(5, 22 + len(raw_p), pcid, sp & 0xFFFFFFFF, t_ns, t_ns) + raw_p
                r2 = hdr(5, 22 + len(raw_t), tcid, st & 0xFFFFFFFF, t_ns, t_ns) + raw_t
                o2 = off + len(r1)
                meta += (pcid, t_ns, off, tcid, t_ns, o2)
                parts += (r1, r2)
                off = o2 + len(r2)
            if tfs:
                raw = ('{"transforms":[' + ",".join(tfs) + "]}").encode()
                cid = self._tf_cid
                seq = seqs[cid]
                seqs[cid] = seq + 1
                rec = hdr(5, 22 + len(raw), cid, seq & 0xFFFFFFFF, t_ns, t_ns) + raw
                meta += (cid, t_ns, off)
                parts.append(rec)
                off += len(rec)
            self._buf_len = off
            if off >= self._chunk_bytes or (
                    time.monotonic() - self._last_flush_mono_s >= self._flush_interval_s):
                self._flush_locked()

    def write_servo_state(self, time_s: float, theta_deg: Sequence[float],
                          pulse_us: Sequence[float], moving: bool) -> None:
        """hsa.ServoState on /servo/state: measured angles (4,) deg, pulses (4,) us."""
        with self._lock:
            self._check_open()
            t_ns = _time_ns(time_s)
            th = ",".join(_fix(v) for v in _four(theta_deg, "theta_deg"))
            pu = ",".join(_fix(v) for v in _four(pulse_us, "pulse_us"))
            self._add(SERVO_STATE_TOPIC, "hsa.ServoState", t_ns,
                      f'{{"timestamp":{_stamp(t_ns)},"theta_deg":[{th}],"pulse_us":[{pu}],'
                      f'"moving":{"true" if moving else "false"}}}')
            self._after_group()

    def write_servo_targets(self, time_s: float, theta_deg: Sequence[float],
                            pulse_us: Sequence[float], speed_rpm: float | None = None) -> None:
        """hsa.ServoTargets on /servo/targets: commanded angles/pulses (4,), speed (RPM or
        None for unlimited)."""
        with self._lock:
            self._check_open()
            t_ns = _time_ns(time_s)
            th = ",".join(_num(v) for v in _four(theta_deg, "theta_deg"))
            pu = ",".join(_num(v) for v in _four(pulse_us, "pulse_us"))
            sp = "null" if speed_rpm is None else _num(speed_rpm)
            self._add(SERVO_TARGETS_TOPIC, "hsa.ServoTargets", t_ns,
                      f'{{"timestamp":{_stamp(t_ns)},"theta_deg":[{th}],"pulse_us":[{pu}],'
                      f'"speed_rpm":{sp}}}')
            self._after_group()

    def write_sweep_state(self, summary: dict[str, Any], time_s: float | None = None) -> None:
        """hsa.SweepState on /sweep/state (see ``summary.sweep_state_summary``), checked
        against the schema; log_time = ``time_s`` or the summary's t_end_s."""
        msg = jsonable(dict(summary))
        err = schema_check("hsa.SweepState")(msg, "sweep state")
        if err is not None:
            raise RecordingError(f"{err} (expected an hsa.SweepState)")
        t = time_s if time_s is not None else msg.get("t_end_s")
        if t is None:
            t = self._clock.now()
        with self._lock:
            self._check_open()
            t_ns = _time_ns(t)
            self._add(SWEEP_STATE_TOPIC, "hsa.SweepState", t_ns,
                      json.dumps(msg, separators=(",", ":"), allow_nan=False))
            self._after_group()

    def write_json(self, topic: str, schema_name: str, time_s: float, message: dict[str, Any]
                   ) -> None:
        """Any other JSON message (schema ``schema_name`` must be one shipped in schemas/).
        Not checked against the schema: tests use it to write malformed files on purpose;
        everything hsa itself writes goes through the typed writes above."""
        schema_text(schema_name)  # fails loudly for an unknown schema
        message = jsonable(message)
        with self._lock:
            self._check_open()
            self._add(topic, schema_name, _time_ns(time_s),
                      json.dumps(message, separators=(",", ":"), allow_nan=False))
            self._after_group()

    def add_metadata(self, name: str, data: dict[str, Any]) -> None:
        """An extra metadata record (values stored as strings)."""
        with self._lock:
            self._check_open()
            self._mcap.add_metadata(name, {str(k): v if isinstance(v, str) else
                                           json.dumps(jsonable(v)) for k, v in data.items()})

    @property
    def message_counts(self) -> dict[str, int]:
        return {t: self._seq[c] for t, c in self._channel_ids.items()}

    def flush(self) -> None:
        """Close the open chunk now and hand it to the OS (survives a kill -9)."""
        with self._lock:
            if not self._closed:
                self._check_open()
                self._flush_locked()

    def close(self) -> None:
        """Finish the file (summary, indexes, footer) and fsync it. Idempotent.

        After a failed write nothing more is written: the file is closed as it is (ending
        at its last complete record), and the error is raised here only if no earlier call
        raised it (the background flush hit it). A failure while finishing raises
        ``RecordingWriteError``, leaving the file cut at its last complete record.
        """
        with self._lock:
            if self._closed:
                return
            self._closed = True
            self._stop.set()
            try:
                if self._sink.failed is None:
                    self._dump()
                    self._mcap.finish()
                    self._sink.fsync()
                elif not self._sink.raised:
                    raise self._sink.error()
            finally:
                if self._own:
                    with contextlib.suppress(OSError):
                        self._file.close()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout=1.0)


# ---------------------------------------------------------------------------------------
# Reader data types


@dataclass(frozen=True)
class PoseArrays:
    """One rigid body's samples, oldest first. N samples.

    time_s (N,) host receive time, epoch s; motive_time_s (N,) Motive's clock, s (NaN when
    the file has no tracking topic); frame_number (N,) int64 (-1 when unknown);
    position_m (N, 3); quat_xyzw (N, 4); tracking_valid (N,) bool; mean_error_m (N,).
    """

    time_s: np.ndarray
    motive_time_s: np.ndarray
    frame_number: np.ndarray
    position_m: np.ndarray
    quat_xyzw: np.ndarray
    tracking_valid: np.ndarray
    mean_error_m: np.ndarray

    def __len__(self) -> int:
        return int(self.time_s.shape[0])

    def select(self, mask: np.ndarray) -> PoseArrays:
        """The samples where ``mask`` (N,) bool or an index array selects."""
        return PoseArrays(*(getattr(self, f)[mask] for f in _POSE_FIELDS))

    @classmethod
    def empty(cls) -> PoseArrays:
        return cls(np.zeros(0), np.zeros(0), np.zeros(0, np.int64), np.zeros((0, 3)),
                   np.zeros((0, 4)), np.zeros(0, bool), np.zeros(0))


_POSE_FIELDS = ("time_s", "motive_time_s", "frame_number", "position_m", "quat_xyzw",
                "tracking_valid", "mean_error_m")


@dataclass(frozen=True)
class ServoArrays:
    """Servo samples, oldest first. M samples, order A, B, C, D.

    time_s (M,) epoch s; theta_deg (M, 4); pulse_us (M, 4); moving (M,) bool (always False
    for targets); speed_rpm (M,) commanded speed limit (NaN = unlimited / not a target).
    """

    time_s: np.ndarray
    theta_deg: np.ndarray
    pulse_us: np.ndarray
    moving: np.ndarray
    speed_rpm: np.ndarray

    def __len__(self) -> int:
        return int(self.time_s.shape[0])

    @classmethod
    def empty(cls) -> ServoArrays:
        return cls(np.zeros(0), np.zeros((0, 4)), np.zeros((0, 4)), np.zeros(0, bool),
                   np.zeros(0))


@dataclass(frozen=True)
class RecoveryInfo:
    """What the reader salvaged from a file that was not finished (crash, kill -9).

    bytes_total: file size; bytes_used: bytes up to the end of the last complete record;
    chunks: complete chunks recovered; chunks_skipped: corrupt chunks (CRC or
    decompression failure) skipped; messages: messages recovered; last_time_s: log time
    of the last recovered message (epoch s, NaN if none); reason: what ended the file.
    """

    bytes_total: int
    bytes_used: int
    chunks: int
    chunks_skipped: int
    messages: int
    last_time_s: float
    reason: str

    @property
    def bytes_lost(self) -> int:
        return self.bytes_total - self.bytes_used

    def describe(self) -> str:
        return (f"recovered {self.messages} messages in {self.chunks} chunks "
                f"({self.bytes_used} of {self.bytes_total} bytes; {self.bytes_lost} lost"
                + (f", {self.chunks_skipped} corrupt chunks skipped" if self.chunks_skipped
                   else "") + f"): {self.reason}")


@dataclass
class TopicInfo:
    topic: str
    schema_name: str
    message_encoding: str
    count: int
    time_s: np.ndarray  # (count,) log times, epoch s, sorted

    @property
    def foreign(self) -> bool:
        """Messages not in JSON (protobuf, ROS 2 CDR, ...): listed, never decoded."""
        return self.message_encoding != JSON_ENCODING


class _Channel:
    """Messages of one channel, kept as spans of the decompressed chunks they live in.

    segs: (buf, start (k,), end (k,), log_ns (k,)); message i's body is buf[start:end].
    The byte at start-1 always exists (it is the last byte of the message header), which
    lets ``joined`` build a newline-separated copy of all bodies without a Python loop.
    """

    def __init__(self, topic: str, schema_name: str, encoding: str, schema_encoding: str = "",
                 schema_data: bytes = b"") -> None:
        self.topic = topic
        self.schema_name = schema_name
        self.encoding = encoding  # the message encoding; hsa decodes only "json"
        self.schema_encoding = schema_encoding
        self.schema_data = schema_data  # the schema text embedded in the file
        self.segs: list[tuple[bytes, np.ndarray, np.ndarray, np.ndarray]] = []
        self.count = 0

    def add(self, buf: bytes, start: np.ndarray, end: np.ndarray, log_ns: np.ndarray) -> None:
        self.segs.append((buf, start, end, log_ns))
        self.count += int(start.shape[0])

    def drop_after(self, n_segs: int) -> None:
        for _buf, s, _e, _t in self.segs[n_segs:]:
            self.count -= int(s.shape[0])
        del self.segs[n_segs:]

    def times_ns(self) -> np.ndarray:
        if not self.segs:
            return np.zeros(0, np.int64)
        return np.concatenate([s[3] for s in self.segs]).astype(np.int64)

    def datas(self) -> list[bytes]:
        out: list[bytes] = []
        for buf, start, end, _t in self.segs:
            out.extend(buf[a:b] for a, b in zip(start.tolist(), end.tolist(), strict=True))
        return out

    def joined(self) -> bytes:
        """All bodies in file order, each preceded by b'\\n' (bodies never contain a raw
        newline: JSON strings escape it)."""
        parts = []
        for buf, start, end, _t in self.segs:
            parts.append(b"\n")
            spans = zip(start.tolist(), end.tolist(), strict=True)
            parts.append(b"\n".join([buf[a:b] for a, b in spans]))
        return b"".join(parts)

    def newlines(self) -> np.ndarray:
        """Offsets (count,) of the b'\\n' before each body in ``joined()``."""
        if not self.segs:
            return np.zeros(0, np.int64)
        size = np.concatenate([e - s for _b, s, e, _t in self.segs]).astype(np.int64) + 1
        return np.cumsum(size) - size


# ---------------------------------------------------------------------------------------
# Bulk decoding

_V = rb"([^,}\]]*)"  # one value; float() of the captures decides whether they were numbers
_POSE_RE = re.compile(
    rb'"position":\{"x":' + _V + rb',"y":' + _V + rb',"z":' + _V + rb'\},"orientation":\{"x":'
    + _V + rb',"y":' + _V + rb',"z":' + _V + rb',"w":' + _V + rb"\}")
_TRACK_RE = re.compile(
    rb'"valid":(true|false),"mean_error_m":' + _V + rb',"frame_number":' + _V
    + rb',"motive_time_s":' + _V + rb"\}")


_VEC4 = rb"\[" + _V + b"," + _V + b"," + _V + b"," + _V + rb"\]"
_SERVO_STATE_RE = re.compile(
    rb'"theta_deg":' + _VEC4 + rb',"pulse_us":' + _VEC4 + rb',"moving":(true|false)\}')
_SERVO_TARGETS_RE = re.compile(
    rb'"theta_deg":' + _VEC4 + rb',"pulse_us":' + _VEC4 + rb',"speed_rpm":' + _V + rb"\}")


def _parse_floats(caps: list[tuple[bytes, ...]] | np.ndarray, k: int) -> np.ndarray | None:
    """Regex captures (n tuples of k byte strings, or an (n, k) bytes array) to an (n, k)
    float array, JSON null as NaN (numpy parses them in C), or None when one of them is
    not a number."""
    if len(caps) == 0:
        return np.zeros((0, k))
    cols = np.asarray(caps, dtype="S")  # sized to the longest: nothing is cut
    if cols.shape != (len(caps), k):
        return None
    null = cols == b"null"
    if null.any():
        cols = np.where(null, b"nan", cols)
    try:
        return cols.astype(np.float64)
    except (ValueError, TypeError):
        return None


def _bulk_json(datas: list[bytes]) -> list[Any]:
    try:
        return json.loads(b"[" + b",".join(datas) + b"]")
    except (ValueError, UnicodeDecodeError):
        out = []
        for d in datas:  # find which one is bad, decode the rest
            try:
                out.append(json.loads(d))
            except (ValueError, UnicodeDecodeError):
                out.append(None)
        return out


def _num_or_nan(v: Any) -> float:
    return float(v) if isinstance(v, int | float) and not isinstance(v, bool) else math.nan


# Format 2 writes measured numbers as fixed-point text with 9 decimals ("%.9f"). Such a
# number is parsed here without per-number Python or strtod work: every '.' is located,
# the 9 digits after it and the integer digits before it are gathered as arrays, and
# value = (int * 10**9 + frac) / 10**9 -- one correctly rounded division, so exactly what
# float() gives whenever the integer numerator is below 2**53 (|x| < 9e6), within 1 ulp
# otherwise. Each number's key is checked in the bytes before it, so a file with another
# layout (format 1's shortest-repr numbers, other tools, a null) fails the checks and
# takes the regex path.

_FIX_DIGITS = 9
_INT_MAX = 12  # integer digits looked at before a '.'
_P10 = 10 ** np.arange(19, dtype=np.int64)
_DIGIT = np.zeros(256, bool)
_DIGIT[48:58] = True


def _nine_digits(a: np.ndarray, pos: np.ndarray) -> np.ndarray | None:
    """The 9-digit decimal numbers at offsets ``pos`` of ``a`` (int64), or None if any of
    those bytes is not a digit. Eight digits are read as one little-endian u64 and
    combined in three multiply-shift steps (SWAR), in pieces to bound the temporaries."""
    out = np.empty(pos.size, np.int64)
    cols = np.arange(9)
    step = 1 << 18
    for i in range(0, pos.size, step):
        p = pos[i:i + step]
        block = a[p[:, None] + cols] - np.uint8(48)  # (m, 9); a non-digit wraps to >= 10
        if np.any(block > 9):
            return None
        x = np.ascontiguousarray(block[:, :8]).view("<u8").ravel()
        x = (x * np.uint64(10) + (x >> np.uint64(8))) & np.uint64(0x00FF00FF00FF00FF)
        x = (x * np.uint64(100) + (x >> np.uint64(16))) & np.uint64(0x0000FFFF0000FFFF)
        x = (x * np.uint64(10000) + (x >> np.uint64(32))) & np.uint64(0xFFFFFFFF)
        out[i:i + step] = x.astype(np.int64) * 10 + block[:, 8]
    return out


def _fixed_numbers(a: np.ndarray, n: int, k: int, nl: np.ndarray | None = None
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """The k fixed-point numbers of each of n newline-separated messages in ``a`` (uint8).

    Returns (values (n, k), start (n, k) offset of each number's first byte, dot (n, k)
    offset of its '.'), or None when the text does not have exactly k such numbers per
    message. ``nl``: the messages' newline offsets when known (``_Channel.newlines``).
    Works a byte column at a time (1-D gathers), never on (count, width) blocks.
    """
    dots = np.flatnonzero(a == 46)
    if dots.size != n * k or n == 0:
        return None
    if nl is None:
        nl = np.flatnonzero(a == 10)
    elif nl.size != n or int(nl[-1]) >= a.size or not np.all(a[nl] == 10):
        return None
    if nl.size != n or dots[0] < nl[0] or np.any(np.diff(np.searchsorted(dots, nl)) != k):
        return None
    if dots[0] < _INT_MAX + 1 or dots[-1] + _FIX_DIGITS + 1 >= a.size:
        return None
    frac = _nine_digits(a, dots + 1)
    if frac is None:
        return None
    term = a[dots + _FIX_DIGITS + 1]
    if not np.all((term == 44) | (term == 125) | (term == 93)):  # , } ]
        return None
    intpart = np.zeros(dots.size, np.int64)
    width = np.zeros(dots.size, np.int64)
    idx = np.arange(dots.size)  # numbers whose integer part may go on further left
    for j in range(_INT_MAX + 1):
        c = a[dots[idx] - 1 - j]
        more = _DIGIT[c]
        if j == 0 and not more.all():
            return None  # a '.' without a digit before it
        idx, c = idx[more], c[more]
        if idx.size == 0:
            break
        if j == _INT_MAX:
            return None  # more integer digits than we look at
        intpart[idx] += (c.astype(np.int64) - 48) * _P10[j]
        width[idx] += 1
    neg = a[dots - 1 - width] == 45  # '-'
    start = dots - width - neg
    val = (intpart * 10**_FIX_DIGITS + frac).astype(np.float64) / 1e9
    val = np.where(neg, -val, val)
    return val.reshape(n, k), start.reshape(n, k), dots.reshape(n, k)


def _preceded_by(a: np.ndarray, pos: np.ndarray, key: bytes) -> bool:
    """Whether every offset in ``pos`` is preceded by ``key`` in ``a``: its first two,
    middle and last three bytes are compared (a key's quote, its distinguishing letters
    and its ``":``/``[`` end), enough to tell this writer's layout from any other key
    order while keeping the check to a few 1-D gathers."""
    m = len(key)
    if pos.size == 0:
        return True
    if int(pos.min()) < m:
        return False
    return all(np.all(a[pos - m + j] == key[j])
               for j in sorted({0, 1, m // 2, m - 3, m - 2, m - 1} & set(range(m))))


def _gaps_ok(a: np.ndarray, start: np.ndarray, dot: np.ndarray, gaps: Sequence[bytes]
             ) -> bool:
    """Whether the bytes from each number's terminator to the next number's start are
    ``gaps[j]`` (j >= 1; ``gaps[0]``, the key before the first number, is checked by
    ``_preceded_by``): the lengths exactly, and the terminator and the key's letter."""
    for j in range(1, len(gaps)):
        g = gaps[j]
        end = dot[:, j - 1] + _FIX_DIGITS + 1  # the terminator: first byte of the gap
        if not np.all(start[:, j] - end == len(g)) or not np.all(a[end] == g[0]):
            return False
        if len(g) >= 3 and not np.all(a[start[:, j] - 3] == g[-3]):
            return False
    return _preceded_by(a, start[:, 0], gaps[0])


def _ints_between(a: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray | None:
    """Decimal integers (optionally '-') spanning a[lo:hi] (each 1..18 bytes), or None."""
    width = hi - lo
    if width.size == 0:
        return np.zeros(0, np.int64)
    if np.any(width < 1) or np.any(width > 18):
        return None
    neg = a[lo] == 45
    lo = lo + neg
    width = hi - lo
    if np.any(width < 1):
        return None
    w = int(width.max())
    cols = np.arange(w)
    idx = np.minimum(lo[:, None] + cols, a.size - 1)
    c = a[idx]
    inside = cols < width[:, None]
    if not np.all(_DIGIT[c] | ~inside):
        return None
    place = np.where(inside, width[:, None] - 1 - cols, 0)
    v = np.where(inside, (c.astype(np.int64) - 48) * _P10[place], 0).sum(axis=1)
    return np.where(neg, -v, v)


_POSE_GAPS = (b'"position":{"x":', b',"y":', b',"z":', b'},"orientation":{"x":', b',"y":',
              b',"z":', b',"w":')


def _fast_poses(joined: bytes, n: int, nl: np.ndarray | None = None) -> np.ndarray | None:
    """(n, 7) position + quaternion from format-2 PoseInFrame bodies, or None."""
    a = np.frombuffer(joined, np.uint8)
    got = _fixed_numbers(a, n, 7, nl)
    if got is None:
        return None
    val, start, dot = got
    if not _gaps_ok(a, start, dot, _POSE_GAPS) or not np.all(a[dot[:, 6] + 10] == 125):
        return None
    return val


def _fast_tracking(joined: bytes, n: int, nl: np.ndarray | None = None
                   ) -> tuple[np.ndarray, ...] | None:
    """valid, mean_error_m, frame_number, motive_time_s from format-2 hsa.Tracking."""
    a = np.frombuffer(joined, np.uint8)
    got = _fixed_numbers(a, n, 2, nl)
    if got is None:
        return None
    val, start, dot = got
    e_key, f_key, m_key = b',"mean_error_m":', b',"frame_number":', b',"motive_time_s":'
    if not (_preceded_by(a, start[:, 0], e_key) and _preceded_by(a, start[:, 1], m_key)):
        return None
    f_lo = dot[:, 0] + _FIX_DIGITS + 1 + len(f_key)
    f_hi = start[:, 1] - len(m_key)
    if not _preceded_by(a, f_lo, f_key):
        return None
    fnum = _ints_between(a, f_lo, f_hi)
    if fnum is None:
        return None
    e0 = start[:, 0] - len(e_key)  # the ',' after "valid":true / "valid":false
    is_true = a[e0 - 4] == ord("t")
    if not (_preceded_by(a, e0[is_true], b'"valid":true')
            and _preceded_by(a, e0[~is_true], b'"valid":false')):
        return None
    return is_true, val[:, 0], fnum, val[:, 1]


_SERVO_GAPS = (b'"theta_deg":[', b",", b",", b",", b'],"pulse_us":[', b",", b",", b",")


def _fast_servo_state(joined: bytes, n: int, nl: np.ndarray | None = None
                      ) -> tuple[np.ndarray, np.ndarray] | None:
    """(n, 8) theta + pulse and moving (n,) from format-2 hsa.ServoState bodies."""
    a = np.frombuffer(joined, np.uint8)
    got = _fixed_numbers(a, n, 8, nl)
    if got is None:
        return None
    val, start, dot = got
    if not _gaps_ok(a, start, dot, _SERVO_GAPS):
        return None
    after = dot[:, 7] + _FIX_DIGITS + 1  # ']' then ,"moving":
    key = b'],"moving":'
    if int(after.max()) + len(key) >= a.size:
        return None
    if not _preceded_by(a, after + len(key), key):
        return None
    flag = a[after + len(key)]
    if not np.all((flag == ord("t")) | (flag == ord("f"))):
        return None
    return val, flag == ord("t")


def _decode_poses(ch: _Channel) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Position (N,3), quaternion (N,4), ok (N,) bool from PoseInFrame bodies."""
    n = ch.count
    if n == 0:
        return np.zeros((0, 3)), np.zeros((0, 4)), np.zeros(0, bool)
    joined = ch.joined()
    arr = _fast_poses(joined, n, ch.newlines())
    if arr is not None:
        return arr[:, :3], arr[:, 3:], np.ones(n, bool)  # fixed point: always finite
    # one regex pass over all bodies (fixed key order: this writer's, and Foxglove's own);
    # numpy converts the captured digit strings in C
    caps = _POSE_RE.findall(joined)
    if len(caps) == n:  # one match per body: the fixed layout this writer uses
        arr = _parse_floats(caps, 7)
        if arr is not None:
            ok = np.all(np.isfinite(arr), axis=1)
            return arr[:, :3], arr[:, 3:], ok
    pos = np.full((n, 3), np.nan)
    quat = np.full((n, 4), np.nan)
    for i, m in enumerate(_bulk_json(ch.datas())):
        try:
            p, o = m["pose"]["position"], m["pose"]["orientation"]
            pos[i] = [_num_or_nan(p.get(k, 0.0)) for k in "xyz"]
            quat[i] = [_num_or_nan(o.get(k, 1.0 if k == "w" else 0.0)) for k in "xyzw"]
        except (TypeError, KeyError, AttributeError):
            pass
    ok = np.all(np.isfinite(pos), axis=1) & np.all(np.isfinite(quat), axis=1)
    return pos, quat, ok


def _decode_tracking(ch: _Channel) -> tuple[np.ndarray, ...]:
    """valid (N,) bool, mean_error_m (N,), frame_number (N,) int64, motive_time_s (N,)."""
    n = ch.count
    joined = ch.joined() if n else b""
    fast = _fast_tracking(joined, n, ch.newlines()) if n else None
    if fast is not None:
        return fast
    caps = _TRACK_RE.findall(joined) if n else []
    if len(caps) == n and n:
        cols = np.array(caps, dtype="S")  # (n, 4) byte strings, converted in C below
        nums = _parse_floats(cols[:, 1:], 3)
        fnum = nums[:, 1] if nums is not None else None
        if fnum is not None and np.all(np.isfinite(fnum)) and np.all(fnum == np.round(fnum)):
            # null numbers are NaN here as in the general path; frame numbers must be ints
            return cols[:, 0] == b"true", nums[:, 0], fnum.astype(np.int64), nums[:, 2]
    valid = np.zeros(n, bool)
    err = np.full(n, np.nan)
    fnum = np.full(n, -1, np.int64)
    motive = np.full(n, np.nan)
    for i, m in enumerate(_bulk_json(ch.datas()) if n else []):
        if not isinstance(m, dict):
            continue
        valid[i] = bool(m.get("valid", False))
        err[i] = _num_or_nan(m.get("mean_error_m"))
        f = m.get("frame_number")
        fnum[i] = f if isinstance(f, int) and not isinstance(f, bool) else -1
        motive[i] = _num_or_nan(m.get("motive_time_s"))
    return valid, err, fnum, motive


def _vector_rows(msgs: list[Any], key: str, n: int) -> np.ndarray:
    out = np.full((len(msgs), n), np.nan)
    for i, m in enumerate(msgs):
        v = m.get(key) if isinstance(m, dict) else None
        if isinstance(v, list) and len(v) == n:
            out[i] = [_num_or_nan(x) for x in v]
    return out


# ---------------------------------------------------------------------------------------
# Recording (reader result)


class Recording:
    """Everything in one recording, decoded lazily per topic into numpy arrays."""

    def __init__(self, path: Path, channels: dict[int, _Channel], metadata_records:
                 dict[str, dict[str, str]], attachments: dict[str, bytes], header_library: str,
                 recovered: RecoveryInfo | None) -> None:
        self.path = path
        self._by_topic: dict[str, _Channel] = {}
        for ch in channels.values():
            prev = self._by_topic.get(ch.topic)
            if prev is None:
                self._by_topic[ch.topic] = ch
            else:  # same topic on two channels: one stream
                for seg in ch.segs:
                    prev.add(*seg)
        self._by_topic = {t: self._sorted_channel(ch) for t, ch in self._by_topic.items()}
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
        self._posq_cache: dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}
        self._servo_cache: dict[str, ServoArrays] = {}
        self._states_cache: list[dict[str, Any]] | None = None

    @staticmethod
    def _sorted_channel(ch: _Channel) -> _Channel:
        """The channel with its messages in log-time order (stable), which is file order
        for every file hsa writes; otherwise re-spanned into one sorted segment."""
        t = ch.times_ns()
        if t.size < 2 or not np.any(np.diff(t) < 0):
            return ch
        order = np.argsort(t, kind="stable")
        datas = ch.datas()
        buf = b"".join(b"\n" + datas[i] for i in order)
        lens = np.array([len(datas[i]) + 1 for i in order], np.int64)
        end = np.cumsum(lens)
        out = _Channel(ch.topic, ch.schema_name, ch.encoding, ch.schema_encoding,
                       ch.schema_data)
        out.add(buf, end - lens + 1, end, t[order])
        return out

    # -- raw access ------------------------------------------------------------------------
    @property
    def rig_toml(self) -> str | None:
        raw = self.attachments.get("rig.toml")
        return raw.decode("utf-8", "replace") if raw is not None else None

    @property
    def is_hsa(self) -> bool:
        return "recording_format" in self.metadata

    def topics(self) -> list[TopicInfo]:
        return [TopicInfo(t, ch.schema_name, ch.encoding, ch.count, ch.times_ns() * 1e-9)
                for t, ch in sorted(self._by_topic.items())]

    def has_topic(self, topic: str) -> bool:
        return topic in self._by_topic

    def schema_of(self, topic: str) -> tuple[str, str, bytes]:
        """(name, encoding, text) of the schema the file itself embeds for ``topic``."""
        ch = self._by_topic[topic]
        return ch.schema_name, ch.schema_encoding, ch.schema_data

    def foreign_topics(self) -> dict[str, str]:
        """Topics whose messages are not JSON (topic -> message encoding): hsa lists them
        but decodes none (asking for one is a RecordingError)."""
        return {t: ch.encoding for t, ch in sorted(self._by_topic.items())
                if ch.encoding != JSON_ENCODING}

    def _json_channel(self, topic: str) -> _Channel | None:
        """The channel of ``topic`` (None if absent); a one-line RecordingError when its
        messages are not JSON."""
        ch = self._by_topic.get(topic)
        if ch is not None and ch.encoding != JSON_ENCODING:
            enc = f"{ch.encoding}-encoded" if ch.encoding else "of no declared encoding"
            raise RecordingError(f"{self.path}: topic {topic} is {enc}; hsa reads JSON "
                                 "channels")
        return ch

    def raw_messages(self, topic: str) -> tuple[np.ndarray, list[bytes]]:
        """(log_time_ns (n,) int64, message bodies) of a topic, oldest first."""
        ch = self._by_topic.get(topic)
        if ch is None:
            return np.zeros(0, np.int64), []
        return ch.times_ns(), ch.datas()

    def messages(self, topic: str) -> list[Any]:
        """Every message of ``topic`` as decoded JSON, oldest first (RecordingError for a
        topic that is not JSON-encoded)."""
        self._json_channel(topic)
        return _bulk_json(self.raw_messages(topic)[1])

    def times_s(self, topic: str) -> np.ndarray:
        """Log times (n,) epoch s of ``topic``."""
        ch = self._by_topic.get(topic)
        return ch.times_ns() * 1e-9 if ch is not None else np.zeros(0)

    # -- typed views -------------------------------------------------------------------------
    def bodies(self) -> list[str]:
        """Rigid bodies with a pose topic (/mocap/<body>/pose), sorted."""
        return sorted(t[len("/mocap/"):-len("/pose")] for t in self._by_topic
                      if t.startswith("/mocap/") and t.endswith("/pose"))

    def positions(self, name: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Just the poses of body ``name``: time_s (N,), position_m (N, 3), quat_xyzw (N, 4)
        (no tracking join; non-numeric entries NaN). ``pose(name)`` has everything."""
        if name in self._pose_cache:
            p = self._pose_cache[name]
            return p.time_s, p.position_m, p.quat_xyzw
        ch = self._pose_channel(name)
        pos, quat, _ok = self._decoded_poses(name, ch)
        return ch.times_ns() * 1e-9, pos, quat

    def _decoded_poses(self, name: str, ch: _Channel
                       ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        out = self._posq_cache.get(name)
        if out is None:
            out = self._posq_cache[name] = _decode_poses(ch)
        return out

    def _pose_channel(self, name: str) -> _Channel:
        ch = self._json_channel(pose_topic(name))
        if ch is None:
            if not self.bodies():
                raise RecordingError(
                    f"{self.path}: no pose samples at all (rigid body '{name}' wanted"
                    + ("; a sweep made with --log-frames none keeps only its per-state "
                       "summaries" if self.metadata.get("sweep_log_frames") == "none"
                       else "") + ")")
            raise RecordingError(
                f"{self.path}: no rigid body '{name}' (expected one of: "
                f"{', '.join(self.bodies())})")
        return ch

    def pose(self, name: str) -> PoseArrays:
        """Samples of rigid body ``name``: pose joined with its tracking by log time."""
        if name in self._pose_cache:
            return self._pose_cache[name]
        ch = self._pose_channel(name)
        t_ns = ch.times_ns()
        tch = self._json_channel(tracking_topic(name))
        tracking = None
        if tch is not None and tch.count:
            # the tracking decode on a second thread: numpy's loops release the GIL
            with ThreadPoolExecutor(max_workers=1) as pool:
                tracking = pool.submit(_decode_tracking, tch)
                pos, quat, ok = self._decoded_poses(name, ch)
        else:
            pos, quat, ok = self._decoded_poses(name, ch)
        self._posq_cache.pop(name, None)  # from now on kept in the PoseArrays
        n = ch.count
        valid = ok.copy()
        err = np.full(n, np.nan)
        fnum = np.full(n, -1, np.int64)
        motive = np.full(n, np.nan)
        if tch is not None and tracking is not None:
            tt_ns = tch.times_ns()
            tv, terr, tf, tm = tracking.result()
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
        ch = self._json_channel(topic)
        if ch is None or not ch.count:
            return ServoArrays.empty()
        n = ch.count
        t_s = ch.times_ns() * 1e-9
        joined = ch.joined()
        fast = None if targets else _fast_servo_state(joined, n, ch.newlines())
        if fast is not None:
            return ServoArrays(t_s, fast[0][:, :4], fast[0][:, 4:], fast[1],
                               np.full(n, np.nan))
        # one regex pass over all bodies for this writer's fixed key order
        caps = (_SERVO_TARGETS_RE if targets else _SERVO_STATE_RE).findall(joined)
        if len(caps) == n:
            cols = np.array(caps, dtype="S")
            nums = _parse_floats(cols if targets else cols[:, :8], 9 if targets else 8)
            if nums is not None:
                if targets:
                    return ServoArrays(t_s, nums[:, :4], nums[:, 4:8], np.zeros(n, bool),
                                       nums[:, 8])
                return ServoArrays(t_s, nums[:, :4], nums[:, 4:8], cols[:, 8] == b"true",
                                   np.full(n, np.nan))
        msgs = _bulk_json(ch.datas())
        theta = _vector_rows(msgs, "theta_deg", 4)
        pulse = _vector_rows(msgs, "pulse_us", 4)
        if targets:
            moving = np.zeros(len(msgs), bool)
            speed = np.array([_num_or_nan(m.get("speed_rpm")) if isinstance(m, dict)
                              else math.nan for m in msgs])
        else:
            moving = np.array([bool(m.get("moving")) if isinstance(m, dict) else False
                               for m in msgs])
            speed = np.full(len(msgs), np.nan)
        return ServoArrays(t_s, theta, pulse, moving, speed)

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
            self._states_cache = [m for m in self.messages(SWEEP_STATE_TOPIC)
                                  if isinstance(m, dict)]
        return list(self._states_cache)

    @property
    def message_count(self) -> int:
        return sum(ch.count for ch in self._by_topic.values())

    @property
    def time_range_s(self) -> tuple[float, float]:
        """(first, last) log time over all topics, epoch s (NaN, NaN when empty)."""
        lo, hi = math.inf, -math.inf
        for ch in self._by_topic.values():
            if ch.count:
                t = ch.times_ns()
                lo, hi = min(lo, int(t[0])), max(hi, int(t[-1]))
        return (lo * 1e-9, hi * 1e-9) if lo <= hi else (math.nan, math.nan)


# ---------------------------------------------------------------------------------------
# Record walking

_U16 = struct.Struct("<H")
_U32 = struct.Struct("<I")
_U64 = struct.Struct("<Q")
_HDR = struct.Struct("<BQ")
_MSG = struct.Struct("<HIQQ")
_CHUNK = struct.Struct("<QQQI")

OP_HEADER, OP_FOOTER, OP_SCHEMA, OP_CHANNEL, OP_MESSAGE, OP_CHUNK = 1, 2, 3, 4, 5, 6
OP_MESSAGE_INDEX, OP_ATTACHMENT, OP_METADATA, OP_DATA_END = 7, 9, 12, 15


class _Bad(Exception):
    """A record that does not parse (truncated or corrupt)."""


def _str(buf: bytes | memoryview, off: int, end: int) -> tuple[str, int]:
    if off + 4 > end:
        raise _Bad("string length past record end")
    (n,) = _U32.unpack_from(buf, off)
    off += 4
    if off + n > end:
        raise _Bad("string past record end")
    return bytes(buf[off:off + n]).decode("utf-8"), off + n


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


class _State:
    def __init__(self) -> None:
        self.schemas: dict[int, tuple[str, str, bytes]] = {}  # id -> name, encoding, text
        self.channels: dict[int, _Channel] = {}
        self.metadata: dict[str, dict[str, str]] = {}
        self.attachments: dict[str, bytes] = {}
        self.messages = 0
        self.chunks = 0
        self.chunks_skipped = 0
        self.last_ns = -1

    def schema(self, buf: bytes, off: int, end: int) -> None:
        (sid,) = _U16.unpack_from(buf, off)
        name, o = _str(buf, off + 2, end)
        enc, o = _str(buf, o, end)
        if o + 4 > end:
            raise _Bad("schema data length past record end")
        (n,) = _U32.unpack_from(buf, o)
        if o + 4 + n > end:
            raise _Bad("schema data past record end")
        self.schemas[sid] = (name, enc, bytes(buf[o + 4:o + 4 + n]))

    def channel(self, buf: bytes, off: int, end: int) -> None:
        cid, sid = struct.unpack_from("<HH", buf, off)
        topic, o = _str(buf, off + 4, end)
        enc, o = _str(buf, o, end)
        if cid not in self.channels:
            name, schema_enc, text = self.schemas.get(sid, ("", "", b""))
            self.channels[cid] = _Channel(topic, name, enc, schema_enc, text)

    def records(self, buf: bytes, start: int, stop: int) -> None:
        """Schema/channel/message records of ``buf[start:stop]`` (a decompressed chunk, or
        one top-level record). All-or-nothing: a bad record raises before anything is
        added. The loop only finds record boundaries; message fields are gathered by numpy.
        """
        off = start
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
                if length < 22:
                    raise _Bad("message record too short")
                append(off)
            elif op == OP_SCHEMA:
                self.schema(buf, off + 9, nxt)
            elif op == OP_CHANNEL:
                self.channel(buf, off + 9, nxt)
            off = nxt
        if not offs:
            return
        o = np.array(offs, np.int64)
        arr = np.frombuffer(buf, np.uint8)
        self._add_messages(buf, arr, o, _gather(arr, o + 1, "<u8").astype(np.int64))


    def chunk(self, raw: bytes, index: list[tuple[int, np.ndarray]]) -> None:
        """Records of one decompressed chunk. With its message indexes (``(channel_id,
        (k, 2) [log_time, offset])`` from the MessageIndex records after it) the message
        boundaries come from the index, vectorised, and only the few non-message records
        between messages are walked; without them, or if they do not account for every
        message, the plain record walk is used."""
        if not index or not self._chunk_indexed(raw, index):
            self.records(raw, 0, len(raw))

    def _chunk_indexed(self, raw: bytes, index: list[tuple[int, np.ndarray]]) -> bool:
        size = len(raw)
        offs = np.concatenate([a[:, 1] for _c, a in index]).astype(np.int64)
        if offs.size == 0:
            return False
        offs.sort()
        arr = np.frombuffer(raw, np.uint8)
        if offs[0] < 0 or offs[-1] + 31 > size or np.any(arr[offs] != OP_MESSAGE):
            return False
        length = _gather(arr, offs + 1, "<u8").astype(np.int64)
        ends = offs + 9 + length
        if np.any(length < 22) or np.any(ends > size):
            return False
        prev_end = np.concatenate([[0], ends])
        next_start = np.concatenate([offs, [size]])
        if np.any(prev_end > next_start):
            return False
        for g in np.flatnonzero(prev_end != next_start).tolist():
            a, b = int(prev_end[g]), int(next_start[g])
            hdr = _HDR.unpack_from
            while a < b:  # schema/channel records; an unindexed message means: walk it all
                if a + 9 > b:
                    return False
                op, ln = hdr(raw, a)
                nxt = a + 9 + ln
                if nxt > b or op == OP_MESSAGE:
                    return False
                if op == OP_SCHEMA:
                    self.schema(raw, a + 9, nxt)
                elif op == OP_CHANNEL:
                    self.channel(raw, a + 9, nxt)
                a = nxt
        self._add_messages(raw, arr, offs, length)
        return True

    def _add_messages(self, buf: bytes, arr: np.ndarray, o: np.ndarray, length: np.ndarray
                      ) -> None:
        cid = _gather(arr, o + 9, "<u2")
        log_ns = _gather(arr, o + 15, "<u8").astype(np.int64)
        body_start = o + 31
        body_end = o + 9 + length
        adds = []
        for c in np.unique(cid).tolist():
            ch = self.channels.get(c)
            if ch is None:
                raise _Bad(f"message on unknown channel {c}")
            sel = cid == c
            adds.append((ch, body_start[sel], body_end[sel], log_ns[sel]))
        for ch, st, en, t in adds:
            ch.add(buf, st, en, t)
        self.messages += int(o.shape[0])
        self.last_ns = max(self.last_ns, int(log_ns.max()))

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
    data = buf[o:o + rlen]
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


def read_recording(path: str | Path) -> Recording:
    """Read an MCAP recording (finished or truncated by a crash) into a ``Recording``.

    Raises RecordingError (one line) for a missing file or one that is not MCAP.
    ``rec.recovered`` is a ``RecoveryInfo`` when the file was not finished (or had corrupt
    chunks that were skipped).
    """
    p = Path(path)
    with open_input(p, "an .mcap recording") as fh:  # a FIFO or device fails here, at once
        try:
            buf = fh.read()
        except OSError as exc:
            raise RecordingError(f"{p}: cannot read ({exc.strerror or exc})") from None
    if len(buf) < 8 or buf[:8] != MAGIC:
        raise RecordingError(f"{p}: not an MCAP file (bad magic; expected an .mcap recording "
                             "written by hsa log, sweep or play)")
    st = _State()
    library = ""
    # Chunks are decompressed (and CRC-checked) on a small thread pool -- zstd and crc32
    # release the GIL -- and their records taken in file order by drain(), before any
    # top-level schema/channel/message record and at the end.
    pool = ThreadPoolExecutor(max_workers=2)
    queue: list[tuple[Future[bytes], list[tuple[int, np.ndarray]]]] = []
    pending: list[tuple[int, np.ndarray]] | None = None  # the last chunk's indexes
    crc_job: tuple[Future[int], int] | None = None  # data-section CRC: computed, expected
    inflated = 0  # uncompressed bytes the chunks claim so far

    def drain() -> None:
        for fut, index in queue:
            try:
                raw = fut.result()
                st.chunk(raw, index)
            except (_Bad, struct.error, UnicodeDecodeError):
                st.chunks_skipped += 1
            else:
                st.chunks += 1
        queue.clear()
    try:
        off = 8
        size = len(buf)
        finished = False
        reason = ""
        while True:
            if off == size:
                reason = ("file ends without a footer (the writer did not finish: crash or "
                          "kill)")
                break
            if off + 9 > size:
                reason = "file ends inside a record header"
                break
            op, length = _HDR.unpack_from(buf, off)
            body = off + 9
            end = body + length
            if end > size:
                if end - size > max(size, _MAX_CUT_BYTES):  # no writer got that far
                    raise RecordingError(
                        f"{p}: record (opcode 0x{op:02x}) at byte {off} claims {length:,} "
                        f"bytes but the file holds only {size - body:,} after it (corrupt; "
                        "expected an .mcap recording)")
                reason = f"last record (opcode 0x{op:02x}) is cut off"
                break
            if op == OP_MESSAGE_INDEX:
                if pending is not None and length >= 6:
                    cid, nbytes = struct.unpack_from("<HI", buf, body)
                    if 6 + nbytes <= length and nbytes % 16 == 0:
                        pairs = np.frombuffer(buf, "<u8", nbytes // 8, body + 6
                                              ).reshape(-1, 2)
                        pending.append((cid, pairs))
                off = end
                continue
            pending = None
            try:
                if op == OP_CHUNK:
                    usize, clen = _chunk_sizes(buf, body, end)
                    inflated += usize
                    if usize > _MAX_RATIO * clen + _RATIO_SLACK or \
                            inflated > _MAX_RATIO * size + _TOTAL_SLACK:
                        raise RecordingError(
                            f"{p}: chunk at byte {off} claims {usize:,} bytes uncompressed "
                            f"from {clen:,} compressed (over {_MAX_RATIO}x: corrupt or a "
                            "decompression bomb; expected an .mcap recording)")
                    # a corrupt chunk is skipped in drain(); the records after it may be fine
                    pending = []
                    queue.append((pool.submit(_decompress_chunk, buf, body, end), pending))
                elif op in (OP_MESSAGE, OP_SCHEMA, OP_CHANNEL):  # unchunked file
                    drain()
                    st.records(buf[off:end], 0, end - off)
                elif op == OP_METADATA:
                    name, o = _str(buf, body, end)
                    data, _ = _strmap(buf, o, end)
                    st.metadata.setdefault(name, {}).update(data)
                elif op == OP_ATTACHMENT:
                    o = body + 16
                    name, o = _str(buf, o, end)
                    _media, o = _str(buf, o, end)
                    (dlen,) = _U64.unpack_from(buf, o)
                    if o + 8 + dlen > end:
                        raise _Bad("attachment data past record end")
                    st.attachments[name] = buf[o + 8:o + 8 + dlen]
                elif op == OP_HEADER:
                    _profile, o = _str(buf, body, end)
                    library, _ = _str(buf, o, end)
                elif op == OP_DATA_END:
                    (crc,) = _U32.unpack_from(buf, body) if length >= 4 else (0,)
                    if crc:  # 0: the writer did not compute it
                        crc_job = (pool.submit(zlib.crc32, memoryview(buf)[:off]), crc)
                elif op == OP_FOOTER:
                    finished = end + 8 <= size and buf[end:end + 8] == MAGIC
                    if not finished:
                        reason = "footer not followed by the closing magic"
                    break
                elif op == 0 or 0x0F < op < 0x80:
                    reason = (f"unknown record opcode 0x{op:02x} at byte {off} "
                              "(corrupt data)")
                    break
            except (_Bad, struct.error, UnicodeDecodeError) as exc:
                reason = f"corrupt record (opcode 0x{op:02x}) at byte {off}: {exc}"
                break
            off = end
        drain()
        data_crc = "absent"
        if crc_job is not None:
            data_crc = "ok" if crc_job[0].result() == crc_job[1] else "mismatch"
    finally:  # also when a bound below raises: no chunk left decompressing
        pool.shutdown(cancel_futures=True)
    if off <= 8 and not finished:
        raise RecordingError(f"{p}: MCAP magic but no readable records ({reason})")
    recovered = None
    if not finished or st.chunks_skipped or data_crc == "mismatch":
        if not reason and st.chunks_skipped:
            reason = "corrupt chunks skipped"
        if data_crc == "mismatch":
            reason = (reason + "; " if reason else "") + (
                "data-section CRC mismatch (bytes outside the chunks are damaged)")
        recovered = RecoveryInfo(
            bytes_total=size, bytes_used=size if finished else off, chunks=st.chunks,
            chunks_skipped=st.chunks_skipped, messages=st.messages,
            last_time_s=st.last_ns * 1e-9 if st.last_ns >= 0 else math.nan,
            reason=reason)
    rec = Recording(p, st.channels, st.metadata, st.attachments, library, recovered)
    rec.data_crc = data_crc
    return rec


def read_recordings(paths: Iterable[str | Path]) -> list[Recording]:
    """Read several recordings (e.g. a sweep resumed across files), in the given order."""
    return [read_recording(p) for p in paths]


def rewrite_recording(rec: Recording, out: str | Path, *, force: bool = False,
                      label: str | None = None) -> int:
    """Write every message, metadata record and attachment of ``rec`` into a finished file
    at ``out``, whole or not at all (``hsa_cli.files.atomic_write``: a temp file in the
    target folder, renamed over ``out``). An existing ``out`` is refused unless ``force``.
    Returns the number of messages written.

    hsa's own JSON schemas are written as shipped now (they may allow more than the copy
    in an older file: ``null`` where a value can be missing); any other schema (a foreign
    JSON schema, protobuf, ROS 2 message definitions) is copied from the file as it is.
    """
    out = Path(out)
    n = 0
    with atomic_write(out, force=force, label=label or str(out), binary=True) as fh:
        sink = _Sink(fh, out, keeps_prefix=False)  # disk full: RecordingWriteError
        w = Writer(sink, chunk_size=1 << 20, compression=CompressionType.ZSTD,
                   enable_crcs=True, enable_data_crcs=True)
        w.start(profile="", library=rec.header_library or f"hsa/{__version__}")
        for name, data in rec.metadata_records.items():
            w.add_metadata(name, data)
        if rec.recovered is not None:
            w.add_metadata("hsa.recovered", {
                "from": str(rec.path), "bytes_total": str(rec.recovered.bytes_total),
                "bytes_used": str(rec.recovered.bytes_used),
                "messages": str(rec.recovered.messages),
                "chunks_skipped": str(rec.recovered.chunks_skipped),
                "reason": rec.recovered.reason})
        for name, data in rec.attachments.items():
            w.add_attachment(0, 0, name, "application/toml" if name.endswith(".toml")
                             else "application/octet-stream", bytes(data))
        schema_ids: dict[tuple[str, str, bytes], int] = {}
        merged: list[tuple[int, int, bytes]] = []
        for topic, ch in sorted(rec._by_topic.items()):
            key = (ch.schema_name, ch.schema_encoding, ch.schema_data)
            if ch.schema_name in SCHEMA_NAMES and ch.schema_encoding == "jsonschema":
                key = (ch.schema_name, "jsonschema", schema_text(ch.schema_name).encode())
            if key not in schema_ids:
                # no schema at all (id 0 in the input) stays none
                schema_ids[key] = w.register_schema(*key) if any(key) else 0
            cid = w.register_channel(topic, ch.encoding, schema_ids[key])
            t_ns, datas = rec.raw_messages(topic)
            merged.extend(zip(t_ns.tolist(), [cid] * len(datas), datas, strict=True))
        merged.sort(key=lambda m: m[0])
        for t, cid, data in merged:
            w.add_message(cid, t, data, t)
            n += 1
        w.finish()
    return n
