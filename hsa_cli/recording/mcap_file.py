"""Writing MCAP files: the crash- and disk-full-safe sink, and the file writer that owns its
chunks.

``McapFile`` writes the whole file itself (magic, header, metadata, attachments, zstd chunks
with their message indexes, the data-section CRC, the summary and footer); every record but
the messages and message indexes is built with the ``mcap`` package's public record types
(``mcap.records``, ``mcap.data_stream.RecordBuilder``). Messages arrive as finished MCAP
Message records in blocks (``add_block``: the recording writer formats them itself, a
per-message call costing more than the formatting) or one at a time (``add_message``).
The format is checked against the mcap package's own reader in
tests/recording/test_mcap_file.py.
"""

from __future__ import annotations

import contextlib
import errno
import os
import struct
import zlib
from collections import defaultdict
from pathlib import Path
from typing import IO

import numpy as np
import zstandard
from mcap.data_stream import RecordBuilder
from mcap.opcode import Opcode
from mcap.records import (
    Attachment,
    AttachmentIndex,
    Channel,
    Chunk,
    ChunkIndex,
    DataEnd,
    Footer,
    Header,
    Metadata,
    MetadataIndex,
    Schema,
    Statistics,
    SummaryOffset,
)

from hsa_cli.recording.errors import RecordingWriteError

MAGIC = b"\x89MCAP0\r\n"
OP_MESSAGE = 5
MSG_HDR = struct.Struct("<BQHIQQ")  # opcode, length, channel, sequence, log, publish
_MSG_INDEX_HDR = struct.Struct("<BQHI")

_os_write = os.write


class Sink:
    """The file an ``McapFile`` writes into. Every write goes straight to the OS
    (``os.write``, no Python-side buffer; whole records are handed over, a chunk at a
    time), so the bytes on disk are always an exact prefix of whole writes.

    A write that fails (disk full, I/O error, file size limit) is undone with ftruncate,
    leaving the file ending at the last complete record, and turns into a one-line
    ``RecordingWriteError`` (exit 1). The sink then refuses every further write: the
    writer's own state no longer matches the file, so the file is left as a truncated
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
            self.failed += (
                f"; the file keeps its first {good} bytes (every chunk written "
                "before: it reads as it is, `hsa recover` finishes it)"
            )

    def tell(self) -> int:
        return self._pos

    def fsync(self) -> None:
        try:
            os.fsync(self._fd)
        except OSError as exc:
            if exc.errno == errno.EINVAL:  # not a file that can be synced (a pipe, a tty)
                return
            if self.failed is None:
                self._fail(self._pos, exc)
            raise self.error() from None


class McapFile:
    """One MCAP file written through ``sink``: zstd chunks (CRC of their records), message
    indexes per chunk, chunk/attachment/metadata indexes, statistics, a summary with its
    CRC and (``data_crc``) the DataEnd record's CRC of every byte before it.

    Schema and channel records go into the open chunk (as the mcap library does), metadata
    and attachments straight to the file. ``flush_chunk()`` closes the open chunk; nothing
    else does, so the caller decides where chunks end (between message groups).
    """

    def __init__(
        self, sink: Sink, *, profile: str = "", library: str = "", data_crc: bool = True
    ) -> None:
        self._sink = sink
        self._data_crc = data_crc
        self._crc = 0
        self._schemas: list[Schema] = []
        self._channels: list[Channel] = []
        self._chunk_indexes: list[ChunkIndex] = []
        self._attachment_indexes: list[AttachmentIndex] = []
        self._metadata_indexes: list[MetadataIndex] = []
        self._stats = Statistics(
            message_count=0,
            schema_count=0,
            channel_count=0,
            attachment_count=0,
            metadata_count=0,
            chunk_count=0,
            message_start_time=0,
            message_end_time=0,
            channel_message_counts=defaultdict(int),
        )
        # the open chunk: its records (bytes), their size, and per message (channel,
        # log_time, offset in the chunk) flattened
        self._parts: list[bytes] = []
        self._size = 0
        self._meta: list[np.ndarray] = []
        self._n = 0
        self._emit(MAGIC)
        self._emit_record(Header(profile=profile, library=library))

    # -- low level --------------------------------------------------------------------------
    def _emit(self, data: bytes) -> None:
        self._sink.write(data)
        if self._data_crc:
            self._crc = zlib.crc32(data, self._crc)

    def _emit_record(self, rec: object) -> int:
        """Write one top-level record; returns its length in bytes."""
        rb = RecordBuilder()
        rec.write(rb)  # type: ignore[attr-defined]  # every mcap record has write()
        data = rb.end()
        self._emit(data)
        return len(data)

    def _chunk_record(self, rec: object) -> None:
        rb = RecordBuilder()
        rec.write(rb)  # type: ignore[attr-defined]
        data = rb.end()
        self._parts.append(data)
        self._size += len(data)

    # -- file contents ---------------------------------------------------------------------
    def add_metadata(self, name: str, data: dict[str, str]) -> None:
        offset = self._sink.tell()
        length = self._emit_record(Metadata(name=name, metadata=data))
        self._metadata_indexes.append(MetadataIndex(offset=offset, length=length, name=name))
        self._stats.metadata_count += 1

    def add_attachment(
        self, create_time: int, log_time: int, name: str, media_type: str, data: bytes
    ) -> None:
        offset = self._sink.tell()
        length = self._emit_record(
            Attachment(
                create_time=create_time,
                log_time=log_time,
                name=name,
                media_type=media_type,
                data=data,
            )
        )
        self._attachment_indexes.append(
            AttachmentIndex(
                offset=offset,
                length=length,
                create_time=create_time,
                log_time=log_time,
                data_size=len(data),
                name=name,
                media_type=media_type,
            )
        )
        self._stats.attachment_count += 1

    def register_schema(self, name: str, encoding: str, data: bytes) -> int:
        sid = len(self._schemas) + 1
        s = Schema(id=sid, name=name, encoding=encoding, data=data)
        self._schemas.append(s)
        self._stats.schema_count += 1
        self._chunk_record(s)
        return sid

    def register_channel(
        self,
        topic: str,
        message_encoding: str,
        schema_id: int,
        metadata: dict[str, str] | None = None,
    ) -> int:
        cid = len(self._channels) + 1
        c = Channel(
            id=cid,
            topic=topic,
            message_encoding=message_encoding,
            schema_id=schema_id,
            metadata=dict(metadata or {}),
        )
        self._channels.append(c)
        self._stats.channel_count += 1
        self._chunk_record(c)
        return cid

    def add_block(self, blob: bytes, meta: np.ndarray) -> None:
        """Finished Message records ``blob`` into the open chunk; ``meta`` (k, 3) int64 =
        channel, log_time, offset of each message in ``blob``."""
        if meta.shape[0] == 0:
            return
        meta = meta.copy()
        meta[:, 2] += self._size
        self._parts.append(blob)
        self._size += len(blob)
        self._meta.append(meta)
        self._n += meta.shape[0]

    def add_message(
        self, channel_id: int, log_time: int, data: bytes, publish_time: int, sequence: int = 0
    ) -> None:
        rec = (
            MSG_HDR.pack(
                OP_MESSAGE,
                22 + len(data),
                channel_id,
                sequence & 0xFFFFFFFF,
                log_time,
                publish_time,
            )
            + data
        )
        self.add_block(rec, np.array([[channel_id, log_time, 0]], np.int64))

    @property
    def chunk_bytes(self) -> int:
        """Bytes in the open chunk so far (uncompressed)."""
        return self._size

    def flush_chunk(self) -> None:
        """Write the open chunk (compressed, CRC) and its message indexes; a chunk without
        messages is kept open (its schema/channel records go with the next one)."""
        if self._n == 0:
            return
        raw = b"".join(self._parts)
        meta = np.concatenate(self._meta) if len(self._meta) > 1 else self._meta[0]
        t_lo, t_hi = int(meta[:, 1].min()), int(meta[:, 1].max())
        comp = zstandard.compress(raw)
        offset = self._sink.tell()
        length = self._emit_record(
            Chunk(
                message_start_time=t_lo,
                message_end_time=t_hi,
                uncompressed_size=len(raw),
                uncompressed_crc=zlib.crc32(raw),
                compression="zstd",
                data=comp,
            )
        )
        # message indexes: per channel, (log_time, offset) pairs packed in one go
        order = np.argsort(meta[:, 0], kind="stable")
        cids, starts, counts = np.unique(meta[order, 0], return_index=True, return_counts=True)
        pairs = np.empty((meta.shape[0], 2), "<u8")
        pairs[:, 0] = meta[order, 1]
        pairs[:, 1] = meta[order, 2]
        index_start = offset + length
        index_offsets: dict[int, int] = {}
        out: list[bytes] = []
        pos = index_start
        for cid, a, k in zip(cids.tolist(), starts.tolist(), counts.tolist(), strict=True):
            body = pairs[a : a + k].tobytes()
            rec = _MSG_INDEX_HDR.pack(Opcode.MESSAGE_INDEX, 6 + len(body), cid, len(body)) + body
            index_offsets[cid] = pos
            pos += len(rec)
            out.append(rec)
            self._stats.channel_message_counts[cid] += k
        index_blob = b"".join(out)
        self._emit(index_blob)
        self._chunk_indexes.append(
            ChunkIndex(
                message_start_time=t_lo,
                message_end_time=t_hi,
                chunk_start_offset=offset,
                chunk_length=length,
                message_index_offsets=index_offsets,
                message_index_length=len(index_blob),
                compression="zstd",
                compressed_size=len(comp),
                uncompressed_size=len(raw),
            )
        )
        st = self._stats
        if st.message_count == 0:
            st.message_start_time = t_lo
        st.message_start_time = min(st.message_start_time, t_lo)
        st.message_end_time = max(st.message_end_time, t_hi)
        st.message_count += self._n
        st.chunk_count += 1
        self._parts, self._size, self._meta, self._n = [], 0, [], 0

    def finish(self) -> None:
        """Close the open chunk, write DataEnd, the summary (schemas, channels, statistics,
        indexes, summary offsets) and the footer."""
        self.flush_chunk()
        self._emit_record(DataEnd(data_section_crc=self._crc if self._data_crc else 0))
        summary_start = self._sink.tell()
        rb = RecordBuilder()
        offsets: list[SummaryOffset] = []
        groups: list[tuple[Opcode, list]] = [
            (Opcode.SCHEMA, list(self._schemas)),
            (Opcode.CHANNEL, list(self._channels)),
            (Opcode.STATISTICS, [self._stats]),
            (Opcode.CHUNK_INDEX, self._chunk_indexes),
            (Opcode.ATTACHMENT_INDEX, self._attachment_indexes),
            (Opcode.METADATA_INDEX, self._metadata_indexes),
        ]
        for opcode, recs in groups:
            start = rb.count
            for r in recs:
                r.write(rb)
            offsets.append(
                SummaryOffset(
                    group_opcode=opcode,
                    group_start=summary_start + start,
                    group_length=rb.count - start,
                )
            )
        offset_start = summary_start + rb.count
        for so in offsets:
            so.write(rb)
        summary = rb.end()
        crc = zlib.crc32(summary)
        crc = zlib.crc32(struct.pack("<BQQQ", Opcode.FOOTER, 20, summary_start, offset_start), crc)
        self._sink.write(summary)
        fb = RecordBuilder()
        Footer(
            summary_start=summary_start, summary_offset_start=offset_start, summary_crc=crc
        ).write(fb)
        self._sink.write(fb.end() + MAGIC)


__all__ = ["MAGIC", "MSG_HDR", "OP_MESSAGE", "McapFile", "Sink"]
