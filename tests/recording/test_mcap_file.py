"""hsa's own MCAP file writer (mcap_file.McapFile) against the mcap package's reader, and
the streaming reader's memory against the file's size."""

from __future__ import annotations

import json
import tracemalloc
import zlib

import numpy as np
from mcap.reader import make_reader

from hsa_cli.clock import FastClock
from hsa_cli.mocap import BodyPose, MocapFrame
from hsa_cli.recording import RecordingWriter, read_recording
from hsa_cli.recording.mcap_file import MSG_HDR, OP_MESSAGE, McapFile, Sink


def test_mcap_file_reads_back_with_the_mcap_library(tmp_path):
    """Schemas, channels, metadata, attachments, messages written one by one and as a block
    of finished records, over several chunks: the library's indexed reader (summary,
    chunk indexes, message indexes, CRCs checked) gives them all back, in order."""
    p = tmp_path / "f.mcap"
    with open(p, "wb") as fh:
        f = McapFile(Sink(fh, p), profile="", library="test")
        f.add_metadata("m", {"a": "1"})
        f.add_attachment(5, 6, "rig.toml", "application/toml", b"x = 1\n")
        sid = f.register_schema("s", "jsonschema", b"{}")
        c1 = f.register_channel("/a", "json", sid)
        c2 = f.register_channel("/b", "json", 0, {"k": "v"})
        sent = []
        for i in range(30):
            f.add_message(c1, 1000 + i, json.dumps({"i": i}).encode(), 1000 + i, i)
            sent.append(("/a", 1000 + i, {"i": i}))
            if i % 3 == 0:  # a block of two finished Message records
                recs, meta, off = [], [], 0
                for j in range(2):
                    body = json.dumps({"j": i + j}).encode()
                    r = MSG_HDR.pack(OP_MESSAGE, 22 + len(body), c2, j, 1000 + i, 1000 + i) + body
                    meta.append((c2, 1000 + i, off))
                    off += len(r)
                    recs.append(r)
                    sent.append(("/b", 1000 + i, {"j": i + j}))
                f.add_block(b"".join(recs), np.array(meta, np.int64))
            if i % 10 == 9:
                f.flush_chunk()
        f.finish()
    with open(p, "rb") as fh:
        reader = make_reader(fh, validate_crcs=True)
        summary = reader.get_summary()
        got = [
            (c.topic, m.log_time, json.loads(m.data))
            for _s, c, m in reader.iter_messages(log_time_order=False)
        ]
        assert reader.get_header().library == "test"
        meta = list(reader.iter_metadata())
        att = list(reader.iter_attachments())
    assert got == sent
    assert summary.statistics.message_count == len(sent) and summary.statistics.chunk_count == 3
    assert summary.statistics.channel_message_counts == {1: 30, 2: 20}
    assert len(summary.chunk_indexes) == 3 and all(
        set(ci.message_index_offsets) == {1, 2} for ci in summary.chunk_indexes
    )
    assert summary.channels[2].metadata == {"k": "v"} and summary.channels[2].schema_id == 0
    assert [(m.name, m.metadata) for m in meta] == [("m", {"a": "1"})]
    assert [(a.name, a.data, a.create_time) for a in att] == [("rig.toml", b"x = 1\n", 5)]
    # the DataEnd CRC covers every byte before it; hsa's reader agrees
    rec = read_recording(p)
    assert rec.data_crc == "ok" and rec.recovered is None and rec.message_count == len(sent)
    data = p.read_bytes()
    assert zlib.crc32(data[: summary_data_end(data)]) == int.from_bytes(
        data[summary_data_end(data) + 9 : summary_data_end(data) + 13], "little"
    )


def summary_data_end(data: bytes) -> int:
    """Offset of a finished file's DataEnd record (13 bytes, right before the summary, whose
    start the footer gives: the footer is the 29 bytes before the closing magic)."""
    return int.from_bytes(data[-28:-20], "little") - 13


def _frames(n: int, clock: FastClock):
    for i in range(n):
        clock.sleep(1 / 120)
        yield MocapFrame(
            i,
            i / 120,
            clock.now(),
            {
                "base": BodyPose("base", 1, (1e-3 * i, 0.0, 0.0), (0.0, 0.0, 0.0, 1.0), True, 1e-4),
                "platform": BodyPose(
                    "platform", 2, (0.0, 1e-3 * i, 0.15), (0.0, 0.0, 0.0, 1.0), True, 2e-4
                ),
            },
        )


def _peak_bytes_reading(path) -> tuple[int, int]:
    """(peak bytes allocated while reading ``path`` and decoding both bodies and the servo
    states, bytes of the arrays handed back)."""
    tracemalloc.start()
    try:
        rec = read_recording(path)
        got = [rec.pose("base"), rec.pose("platform"), rec.servo_state]
        _now, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    arrays = sum(getattr(a, f).nbytes for a in got for f in a.__dataclass_fields__)
    rec.close()
    return peak, arrays


def test_reader_memory_is_the_arrays_not_the_file(tmp_path):
    """The reader streams: what it allocates beyond the arrays it returns is a few chunks
    and a decode batch, not the file nor its decompressed chunks (the reader before held
    both: ~13x the file). Measured in allocated bytes (tracemalloc), never in time."""
    p = tmp_path / "long.mcap"
    clock = FastClock()
    with RecordingWriter(p, clock=clock, background_flush=False) as w:
        for i, fr in enumerate(_frames(30_000, clock)):
            if i % 12 == 0:
                w.write_servo_state(fr.host_time_s, [1, 2, 3, 4], [1500] * 4, False)
            w.write_mocap_frame(fr)
    size = p.stat().st_size
    with open(p, "rb") as fh:
        decompressed = sum(
            ci.uncompressed_size for ci in make_reader(fh).get_summary().chunk_indexes
        )
    peak, arrays = _peak_bytes_reading(p)
    assert decompressed > 8 * size  # what the old reader held, beside the file itself
    # beyond the arrays: a few chunks in flight and one decode batch (8 MiB of bodies and
    # its numpy temporaries), far below the decompressed chunks
    assert peak - arrays < decompressed / 2, (peak, arrays, size, decompressed)
