"""The recording writer: typed writes of mocap frames, servo states and targets, sweep
states into a crash-safe MCAP file, and ``rewrite_recording`` (what ``hsa recover`` does).

Message texts come from the layout table (``layouts``); the file itself (chunks, indexes,
summary) from ``mcap_file.McapFile``; the bytes go to the OS through its ``Sink``.
"""

from __future__ import annotations

import contextlib
import json
import math
import sys
import threading
import time
from collections.abc import Sequence
from datetime import UTC, datetime
from pathlib import Path
from typing import IO, TYPE_CHECKING, Any, Protocol

import numpy as np

from hsa_cli import __version__
from hsa_cli.clock import Clock, RealClock
from hsa_cli.errors import RecordingError
from hsa_cli.files import atomic_write, discard_stream, open_new_stream
from hsa_cli.jsonable import jsonable
from hsa_cli.mocap import MocapFrame
from hsa_cli.recording import layouts as L
from hsa_cli.recording.errors import RecordingWriteError
from hsa_cli.recording.layouts import (
    FIXED,
    JSON_ENCODING,
    META_NAME,
    RECORDING_FORMAT,
    SCHEMA_NAMES,
    SERVO_STATE_TOPIC,
    SERVO_TARGETS_TOPIC,
    SWEEP_STATE_TOPIC,
    TF_STATIC_TOPIC,
    TF_TOPIC,
    UP_AXES,
    WORLD_FRAME,
    ZUP_FRAME,
    pose_topic,
    schema_check,
    schema_text,
    tracking_topic,
    zup_rotation_xyzw,
)
from hsa_cli.recording.mcap_file import MSG_HDR, OP_MESSAGE, McapFile, Sink

if TYPE_CHECKING:
    from hsa_cli.model import Rig
    from hsa_cli.recording.reader import Recording

_MSG_HDR = MSG_HDR.pack
_T_MAX = 2**63 / 1e9  # log times are u64 ns
_frepr = float.__repr__
# Compound fields of measured numbers, from the layout table (fixed point, 9 decimals:
# cheaper to write than repr's shortest round-trip form and parsed by the reader in bulk)
_POS = L.compound_template("xyz")
_ROT = L.compound_template("xyzw")
_POS0 = _POS % (0, 0, 0)
_ROT0 = _ROT % (0, 0, 0, 1)
_SERVO_STATE_TPL = L.percent_template("hsa.ServoState")
_SERVO_TARGETS_TPL = L.percent_template("hsa.ServoTargets")
_TF_TPL = L.percent_template("foxglove.FrameTransforms")
_ZUP_TPL = _TF_TPL % L.percent_template(
    "foxglove.FrameTransform", {"parent_frame_id": ZUP_FRAME, "child_frame_id": WORLD_FRAME}
)


class LiveSink(Protocol):
    """Where a writer tees every message it writes (``hsa_cli.live.LiveServer``): topic,
    schema name, log time (ns since the epoch) and the message's JSON bytes, exactly as
    they go into the file. It must not raise and must not block (the recording comes
    first)."""

    def message(self, topic: str, schema_name: str, log_time_ns: int, data: bytes) -> None: ...


def zup_message(t_ns: int, up_axis: str) -> bytes:
    """The one foxglove.FrameTransforms of /tf_static: ``world`` in ``world_zup`` (no
    translation; the rotation of ``layouts.zup_rotation_xyzw``, exact), stamped ``t_ns``."""
    q = ",".join(
        f'"{k}":{_frepr(v)}' for k, v in zip("xyzw", zup_rotation_xyzw(up_axis), strict=True)
    )
    return (_ZUP_TPL % (L.stamp(t_ns), _POS % (0, 0, 0), "{" + q + "}")).encode()


def _num(x: float) -> str:
    x = float(x)
    return _frepr(x) if math.isfinite(x) else "null"


def _fix(x: float) -> str:
    """``x`` as fixed point (9 decimals), or null when not finite."""
    x = float(x)
    return FIXED % x if math.isfinite(x) else "null"


def _time_ns(time_s: float) -> int:
    t = float(time_s)
    if not math.isfinite(t) or t < 0 or t >= _T_MAX:
        raise RecordingError(
            f"message time {time_s!r} s, expected a finite epoch time >= 0 "
            "(and before the year 2262)"
        )
    return round(t * 1e9)


def _four(values: Any, what: str) -> list[float]:
    arr = np.asarray(values, dtype=float).reshape(-1)
    if arr.shape != (4,):
        raise RecordingError(f"{what} has {arr.size} values, expected 4 (A, B, C, D)")
    return arr.tolist()


def producer_metadata(command: str | None = None) -> dict[str, str]:
    """What every file hsa writes says of what made it (the ``hsa`` metadata record's
    first keys): format, tool and version, the command line (``command``, else this
    process's), when (UTC) and the Python version."""
    return {
        "recording_format": RECORDING_FORMAT,
        "tool": "hsa",
        "tool_version": __version__,
        "command": command
        if command is not None
        else " ".join([Path(sys.argv[0]).name, *sys.argv[1:]]),
        "created_utc": datetime.now(UTC).isoformat(timespec="seconds"),
        "python": sys.version.split()[0],
    }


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
    up_axis: the motion capture's up axis, "y" (Motive's default) or "z"; None: the rig's
      ``up_axis`` (no rig: "y"). Recorded in the metadata (``up_axis``); the first message
      of the file is preceded by one foxglove.FrameTransforms on /tf_static at the same log
      time: parent ``world_zup``, child ``world`` (``zup_message``), so a viewer whose
      display frame is ``world_zup`` shows the platform upright (``--no-tf`` keeps it).
    live: a ``LiveSink`` that gets every message written, the same bytes, as it is written
      (``hsa --live``: hsa_cli.live.LiveServer); None: the file only.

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
        rig: Rig | None = None,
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
        up_axis: str | None = None,
        live: LiveSink | None = None,
    ) -> None:
        self.path = Path(path)
        if up_axis is None:
            up_axis = rig.up_axis if rig is not None else "y"
        if up_axis not in UP_AXES:
            raise RecordingError(f"up_axis {up_axis!r}: expected one of {', '.join(UP_AXES)}")
        self.up_axis = up_axis
        self._zup_pending = True  # /tf_static goes in just before the first message
        self._tap = live.message if live is not None else None
        self._clock: Clock = clock or RealClock()
        self._flush_interval_s = float(flush_interval_s)
        self._chunk_bytes = int(chunk_bytes)
        self._lock = threading.RLock()
        self._closed = False
        self._thread: threading.Thread | None = None
        self._own = stream is None
        # refuses an existing file without force, a missing folder, a non-regular file
        self._file = (
            stream
            if stream is not None
            else open_new_stream(self.path, force=force, label=label or "recording")
        )
        try:
            self._sink = Sink(self._file, self.path, keeps_prefix=self._own)
            self._start(rig, command, metadata, simulated, seed, speed_rpm, source, tf)
        except RecordingWriteError:
            if self._own:
                discard_stream(self._file, self.path)
            raise RecordingWriteError(
                f"{self.path}: cannot start the recording ({self._sink.reason})"
            ) from None
        except OSError as exc:  # e.g. fileno()/tell() of an odd stream
            if self._own:
                discard_stream(self._file, self.path)
            raise RecordingWriteError(
                f"{self.path}: cannot start the recording ({exc.strerror or exc})"
            ) from None
        except BaseException:
            if self._own:
                discard_stream(self._file, self.path)
            raise
        self._stop = threading.Event()
        if background_flush:
            self._thread = threading.Thread(target=self._flush_loop, name="mcap-flush", daemon=True)
            self._thread.start()

    def _start(
        self,
        rig: Rig | None,
        command: str | None,
        metadata: dict[str, Any] | None,
        simulated: bool,
        seed: int | None,
        speed_rpm: float | None,
        source: str | None,
        tf: bool,
    ) -> None:
        """The MCAP file on the sink, header, metadata and rig attachment, on disk."""
        # Chunks are closed only by this class (size or time, always between message
        # groups). The data-section CRC (DataEnd record) covers every byte before the
        # summary; chunk CRCs their content.
        self._mcap = McapFile(self._sink, profile="", library=f"hsa/{__version__}")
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

        meta = producer_metadata(command) | {
            "simulated": "true" if simulated else "false",
            "tf": "true" if tf else "false",
            "up_axis": self.up_axis,
        }
        if seed is not None:
            meta["seed"] = str(seed)
        if speed_rpm is not None:
            meta["speed_rpm"] = _num(speed_rpm)
        if source is not None:
            meta["source"] = source
        if rig is not None:
            meta["rig_config"] = rig.source
            meta["base_body"] = rig.base_body
            meta["platform_body"] = rig.platform_body
        for key, value in (metadata or {}).items():
            meta[str(key)] = value if isinstance(value, str) else json.dumps(jsonable(value))
        self.metadata = meta
        self._mcap.add_metadata(META_NAME, meta)
        rig_text = rig.text if rig is not None else ""
        if rig_text:
            now_ns = _time_ns(self._clock.now())
            self._mcap.add_attachment(
                now_ns, now_ns, "rig.toml", "application/toml", rig_text.encode("utf-8")
            )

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
                sid = self._mcap.register_schema(
                    schema_name, "jsonschema", schema_text(schema_name).encode("utf-8")
                )
                self._schema_ids[schema_name] = sid
            cid = self._mcap.register_channel(topic, JSON_ENCODING, sid)
            self._channel_ids[topic] = cid
            self._seq[cid] = 0
        return cid

    def _add(self, topic: str, schema_name: str, t_ns: int, data: str) -> None:
        if self._zup_pending:
            self._put_zup(t_ns)
        self._put(topic, schema_name, t_ns, data.encode("utf-8"))

    def _put_zup(self, t_ns: int) -> None:
        """The /tf_static message, at the recording's first log time (once)."""
        self._zup_pending = False
        raw = zup_message(t_ns, self.up_axis)
        self._put(TF_STATIC_TOPIC, "foxglove.FrameTransforms", t_ns, raw)

    def _put(self, topic: str, schema_name: str, t_ns: int, raw: bytes) -> None:
        cid = self._channel(topic, schema_name)
        seq = self._seq[cid]
        self._seq[cid] = seq + 1
        rec = _MSG_HDR(OP_MESSAGE, 22 + len(raw), cid, seq & 0xFFFFFFFF, t_ns, t_ns) + raw
        self._meta += (cid, t_ns, self._buf_len)
        self._parts.append(rec)
        self._buf_len += len(rec)
        if self._tap is not None:
            self._tap(topic, schema_name, t_ns, raw)

    def _after_group(self) -> None:
        """Close the chunk when it is big or old: only between message groups, so a frame's
        pose, tf and tracking messages always land in the same chunk."""
        if self._buf_len >= self._chunk_bytes or (
            time.monotonic() - self._last_flush_mono_s >= self._flush_interval_s
        ):
            self._flush_locked()

    def _dump(self) -> None:
        """Hand the pending message records to the open chunk as one block (finished MCAP
        Message records: a per-message call costs more than formatting them)."""
        if not self._parts:
            return
        blob = b"".join(self._parts)
        meta = np.array(self._meta, np.int64).reshape(-1, 3)
        self._parts = []
        self._meta = []
        self._buf_len = 0
        self._mcap.add_block(blob, meta)

    def _flush_locked(self) -> None:
        if self._parts:
            self._dump()
            self._mcap.flush_chunk()
        self._last_flush_mono_s = time.monotonic()

    def _flush_loop(self) -> None:
        period = max(0.02, self._flush_interval_s / 4)
        while not self._stop.wait(period):
            with self._lock:
                if self._closed or self._sink.failed is not None:
                    return
                if self._parts and (
                    time.monotonic() - self._last_flush_mono_s >= self._flush_interval_s
                ):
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
        enc = (
            L.percent_template("foxglove.PoseInFrame", {"frame_id": WORLD_FRAME}),
            L.percent_template(
                "foxglove.FrameTransform", {"parent_frame_id": WORLD_FRAME, "child_frame_id": name}
            ),
            L.percent_template("hsa.Tracking", {"body": name}),
            self._channel(pose_topic(name), "foxglove.PoseInFrame"),
            self._channel(tracking_topic(name), "hsa.Tracking"),
            pose_topic(name),
            tracking_topic(name),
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
        ``frame.host_time_s``. Numbers are fixed point with 9 decimals (see layouts.FIXED). A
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
            if self._zup_pending:
                self._put_zup(t_ns)
            tap = self._tap
            sec, nsec = divmod(t_ns, 1_000_000_000)
            ts = f'{{"sec":{sec},"nsec":{nsec}}}'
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
                ptpl, tftpl, ttpl, pcid, tcid, ptopic, ttopic = bodies.get(name) or self._body_enc(
                    name
                )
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
                raw_t = (
                    ttpl % (ts, int(body.body_id), "true" if valid else "false", err, fnum, motive)
                ).encode()
                if tfs is not None:
                    tfs.append(tftpl % (ts, pos, rot))
                sp, st = seqs[pcid], seqs[tcid]
                seqs[pcid] = sp + 1
                seqs[tcid] = st + 1
                r1 = hdr(OP_MESSAGE, 22 + len(raw_p), pcid, sp & 0xFFFFFFFF, t_ns, t_ns) + raw_p
                r2 = hdr(OP_MESSAGE, 22 + len(raw_t), tcid, st & 0xFFFFFFFF, t_ns, t_ns) + raw_t
                o2 = off + len(r1)
                meta += (pcid, t_ns, off, tcid, t_ns, o2)
                parts += (r1, r2)
                off = o2 + len(r2)
                if tap is not None:
                    tap(ptopic, "foxglove.PoseInFrame", t_ns, raw_p)
                    tap(ttopic, "hsa.Tracking", t_ns, raw_t)
            if tfs:
                raw = (_TF_TPL % ",".join(tfs)).encode()
                cid = self._tf_cid
                seq = seqs[cid]
                seqs[cid] = seq + 1
                rec = hdr(OP_MESSAGE, 22 + len(raw), cid, seq & 0xFFFFFFFF, t_ns, t_ns) + raw
                meta += (cid, t_ns, off)
                parts.append(rec)
                off += len(rec)
                if tap is not None:
                    tap(TF_TOPIC, "foxglove.FrameTransforms", t_ns, raw)
            self._buf_len = off
            if off >= self._chunk_bytes or (
                time.monotonic() - self._last_flush_mono_s >= self._flush_interval_s
            ):
                self._flush_locked()

    def write_servo_state(
        self, time_s: float, theta_deg: Sequence[float], pulse_us: Sequence[float], moving: bool
    ) -> None:
        """hsa.ServoState on /servo/state: measured angles (4,) deg, pulses (4,) us."""
        with self._lock:
            self._check_open()
            t_ns = _time_ns(time_s)
            th = ",".join(_fix(v) for v in _four(theta_deg, "theta_deg"))
            pu = ",".join(_fix(v) for v in _four(pulse_us, "pulse_us"))
            self._add(
                SERVO_STATE_TOPIC,
                "hsa.ServoState",
                t_ns,
                _SERVO_STATE_TPL
                % (L.stamp(t_ns), f"[{th}]", f"[{pu}]", "true" if moving else "false"),
            )
            self._after_group()

    def write_servo_targets(
        self,
        time_s: float,
        theta_deg: Sequence[float],
        pulse_us: Sequence[float],
        speed_rpm: float | None = None,
    ) -> None:
        """hsa.ServoTargets on /servo/targets: commanded angles/pulses (4,), speed (RPM or
        None for unlimited)."""
        with self._lock:
            self._check_open()
            t_ns = _time_ns(time_s)
            th = ",".join(_num(v) for v in _four(theta_deg, "theta_deg"))
            pu = ",".join(_num(v) for v in _four(pulse_us, "pulse_us"))
            sp = "null" if speed_rpm is None else _num(speed_rpm)
            self._add(
                SERVO_TARGETS_TOPIC,
                "hsa.ServoTargets",
                t_ns,
                _SERVO_TARGETS_TPL % (L.stamp(t_ns), f"[{th}]", f"[{pu}]", sp),
            )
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
            self._add(
                SWEEP_STATE_TOPIC,
                "hsa.SweepState",
                t_ns,
                json.dumps(msg, separators=(",", ":"), allow_nan=False),
            )
            self._after_group()

    def write_json(
        self, topic: str, schema_name: str, time_s: float, message: dict[str, Any]
    ) -> None:
        """Any other JSON message (schema ``schema_name`` must be one shipped in schemas/).
        Not checked against the schema: tests use it to write malformed files on purpose;
        everything hsa itself writes goes through the typed writes above."""
        schema_text(schema_name)  # fails loudly for an unknown schema
        message = jsonable(message)
        with self._lock:
            self._check_open()
            self._add(
                topic,
                schema_name,
                _time_ns(time_s),
                json.dumps(message, separators=(",", ":"), allow_nan=False),
            )
            self._after_group()

    def add_metadata(self, name: str, data: dict[str, Any]) -> None:
        """An extra metadata record (values stored as strings)."""
        with self._lock:
            self._check_open()
            self._mcap.add_metadata(
                name,
                {
                    str(k): v if isinstance(v, str) else json.dumps(jsonable(v))
                    for k, v in data.items()
                },
            )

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


def rewrite_recording(
    rec: Recording, out: str | Path, *, force: bool = False, label: str | None = None
) -> int:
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
        sink = Sink(fh, out, keeps_prefix=False)  # disk full: RecordingWriteError
        w = McapFile(sink, profile="", library=rec.header_library or f"hsa/{__version__}")
        for name, data in rec.metadata_records.items():
            w.add_metadata(name, data)
        if rec.recovered is not None:
            w.add_metadata(
                "hsa.recovered",
                {
                    "from": str(rec.path),
                    "bytes_total": str(rec.recovered.bytes_total),
                    "bytes_used": str(rec.recovered.bytes_used),
                    "messages": str(rec.recovered.messages),
                    "chunks_skipped": str(rec.recovered.chunks_skipped),
                    "reason": rec.recovered.reason,
                },
            )
        for name, blob in rec.attachments.items():
            w.add_attachment(
                0,
                0,
                name,
                "application/toml" if name.endswith(".toml") else "application/octet-stream",
                bytes(blob),
            )
        schema_ids: dict[tuple[str, str, bytes], int] = {}
        merged: list[tuple[int, int, bytes]] = []
        for info in rec.topics():
            topic = info.topic
            key = rec.schema_of(topic)
            if key[0] in SCHEMA_NAMES and key[1] == "jsonschema":
                key = (key[0], "jsonschema", schema_text(key[0]).encode())
            if key not in schema_ids:
                # no schema at all (id 0 in the input) stays none
                schema_ids[key] = w.register_schema(*key) if any(key) else 0
            cid = w.register_channel(topic, info.message_encoding, schema_ids[key])
            t_ns, datas = rec.raw_messages(topic)
            merged.extend(zip(t_ns.tolist(), [cid] * len(datas), datas, strict=True))
        merged.sort(key=lambda m: m[0])
        for t, cid, body in merged:
            w.add_message(cid, t, body, t)
            n += 1
            if w.chunk_bytes >= 1 << 20:
                w.flush_chunk()
        w.finish()
    return n


__all__ = ["LiveSink", "RecordingWriter", "rewrite_recording", "zup_message"]
