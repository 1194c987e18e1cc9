"""The reader's public first-pass API: Recording.channels(), chunks(), chunk_reader()."""

from __future__ import annotations

import ast
import struct
from dataclasses import FrozenInstanceError
from pathlib import Path

import numpy as np
import pytest
from mcap.writer import CompressionType, IndexType, Writer

import hsa_cli
from hsa_cli.errors import RecordingError
from hsa_cli.mocap import BodyPose, MocapFrame
from hsa_cli.model import load_rig
from hsa_cli.recording import RecordingWriter, read_recording
from hsa_cli.recording.reader import MESSAGE_BODY_OFFSET, ChunkInfo

T0 = 1_767_225_600.0
T0_NS = 1_767_225_600 * 10**9
RIG = load_rig(None)


@pytest.fixture
def run(tmp_path):
    """An hsa recording: frames at 100 Hz (two bodies) and servo states at 50 Hz, many small
    chunks."""
    p = tmp_path / "run.mcap"
    with RecordingWriter(p, rig=RIG, command="test", background_flush=False, chunk_bytes=4096) as w:
        for i in range(300):
            t = T0 + 0.01 * i
            w.write_mocap_frame(
                MocapFrame(
                    i,
                    t - T0,
                    t,
                    {
                        "base": BodyPose("base", 1, (0.0, 0.001 * i, 0.0), (0.0, 0.0, 0.0, 1.0)),
                        "platform": BodyPose("platform", 2, (0.0, 0.0, 0.1), (0.0, 0.0, 0.0, 1.0)),
                    },
                )
            )
            if i % 2 == 0:
                w.write_servo_state(t + 0.005, [float(i)] * 4, [1500.0] * 4, True)
    return p


def _backwards(path: Path, *, index: bool = True, chunked: bool = True) -> Path:
    """A file whose blocks of messages go back in time (block 3 first, then 2, 1, 0) on two
    JSON channels: its chunks are not in log-time order in the file."""
    with open(path, "wb") as fh:
        w = Writer(
            fh,
            chunk_size=1024,
            compression=CompressionType.ZSTD,
            index_types=IndexType.ALL if index else IndexType.NONE,
            use_chunking=chunked,
        )
        w.start()
        sid = w.register_schema("x.Thing", "jsonschema", b"{}")
        a = w.register_channel("/a", "json", sid)
        b = w.register_channel("/b", "json", sid)
        for block in (3, 2, 1, 0):
            for i in range(100):
                t = T0_NS + (block * 100 + i) * 10**7
                w.add_message(a if i % 3 else b, t, b'{"i": %d}' % (block * 100 + i), t)
        w.finish()
    return path


def _bodies(rec, cid: int) -> tuple[np.ndarray, list[bytes]]:
    """(log_ns, bodies) of channel ``cid`` gathered chunk by chunk in chunks() order, then
    put in time order (stable)."""
    reader = rec.chunk_reader()
    times, datas = [], []
    for c in rec.chunks():
        got = reader.load(c, {cid})
        if cid in got.spans:
            s, e, t = got.spans[cid]
            datas += [got.raw[x:y] for x, y in zip(s.tolist(), e.tolist(), strict=True)]
            times.append(t)
    t_ns = np.concatenate(times)
    order = np.argsort(t_ns, kind="stable")
    return t_ns[order], [datas[i] for i in order.tolist()]


def test_channels_are_the_first_pass_read_only(run):
    rec = read_recording(run)
    chans = rec.channels()
    assert chans is rec.channels()  # built once
    assert {ch.topic for ch in chans.values()} == {t.topic for t in rec.topics()}
    assert sum(ch.count for ch in chans.values()) == rec.message_count
    for cid, ch in chans.items():
        assert ch.id == cid and ch.message_encoding == "json"
        assert (ch.schema_name, ch.schema_encoding, ch.schema_data) == rec.schema_of(ch.topic)
        t_ns, datas = rec.raw_messages(ch.topic)
        assert ch.count == len(datas) > 0
        assert (ch.first_ns, ch.last_ns) == (int(t_ns[0]), int(t_ns[-1]))
    servo = next(ch for ch in chans.values() if ch.topic == "/servo/state")
    assert servo.count == 150 and abs(servo.first_ns - (T0_NS + 5 * 10**6)) < 10**3  # float s
    with pytest.raises(TypeError):
        chans[servo.id] = servo  # type: ignore[index]
    with pytest.raises(FrozenInstanceError):
        servo.count = 0  # type: ignore[misc]


def test_chunks_cover_every_message_once(run):
    rec = read_recording(run)
    chunks = rec.chunks()
    assert len(chunks) > 10
    assert sorted(c.position for c in chunks) == list(range(len(chunks)))
    assert sum(c.count for c in chunks) == rec.message_count
    reader = rec.chunk_reader()
    for c in chunks:
        got = reader.load(c)
        assert got.chunk is c and set(got.spans) == c.channels
        t = np.concatenate([s.log_ns for s in got.spans.values()])
        assert t.size == c.count and (int(t.min()), int(t.max())) == (c.first_ns, c.last_ns)
    for cid, ch in rec.channels().items():
        t_ns, datas = _bodies(rec, cid)
        want_t, want = rec.raw_messages(ch.topic)
        np.testing.assert_array_equal(t_ns, want_t)
        assert datas == want


@pytest.mark.parametrize(
    ("index", "chunked"),
    [(True, True), (False, True), (False, False)],
    ids=["indexed", "no-index", "unchunked"],
)
def test_chunks_come_in_log_time_order_when_the_file_does_not(tmp_path, index, chunked):
    rec = read_recording(_backwards(tmp_path / "back.mcap", index=index, chunked=chunked))
    chunks = rec.chunks()
    assert len(chunks) >= 8 and sum(c.count for c in chunks) == 400
    firsts = [c.first_ns for c in chunks]
    assert firsts == sorted(firsts) and firsts[0] == T0_NS
    positions = [c.position for c in chunks]
    assert positions != sorted(positions)  # the file's own order is not time order
    if not chunked:  # each message record is a chunk of its own
        assert all(c.count == 1 and c.first_ns == c.last_ns for c in chunks)
    reader = rec.chunk_reader()
    for c in chunks:
        got = reader.load(c)
        t = np.concatenate([s.log_ns for s in got.spans.values()])
        assert (int(t.min()), int(t.max()), t.size) == (c.first_ns, c.last_ns, c.count)
        for cid, (start, _end, log_ns) in got.spans.items():
            # each body's message record starts MESSAGE_BODY_OFFSET bytes before it
            for s, t_ns in zip(start.tolist(), log_ns.tolist(), strict=True):
                head = got.raw[s - MESSAGE_BODY_OFFSET : s]
                op, _len, ch, _seq, log = struct.unpack("<BQHIQ", head[:23])
                assert (op, ch, log) == (0x05, cid, t_ns)
    a = next(cid for cid, ch in rec.channels().items() if ch.topic == "/a")
    t_ns, datas = _bodies(rec, a)
    assert datas == rec.raw_messages("/a")[1] and np.all(np.diff(t_ns) > 0)


def test_chunk_reader_loads_any_order_with_its_own_channels(run):
    rec = read_recording(run)
    chunks = rec.chunks()
    one, two = rec.chunk_reader(), rec.chunk_reader()
    forward = [one.load(c) for c in chunks]
    servo = next(cid for cid, ch in rec.channels().items() if ch.topic == "/servo/state")
    for c, f in zip(reversed(chunks), reversed(forward), strict=True):
        back = two.load(c)
        assert back.raw == f.raw and set(back.spans) == set(f.spans)
        # a topic pass of the Recording in between changes nothing for the handles
        assert len(rec.servo_state) == 150
        only = one.load(c, [servo])
        assert set(only.spans) == ({servo} & c.channels)
        if servo in c.channels:
            np.testing.assert_array_equal(only.spans[servo].start, f.spans[servo].start)
        assert one.load(c, []).spans == {}
    with pytest.raises(TypeError):
        forward[0].spans[servo] = forward[0].spans[servo]  # type: ignore[index]


def test_chunk_of_another_recording_is_refused(run, tmp_path):
    rec = read_recording(run)
    other = read_recording(_backwards(tmp_path / "back.mcap"))
    reader = rec.chunk_reader()
    with pytest.raises(ValueError, match="not one of this recording's chunks"):
        reader.load(other.chunks()[0])
    c = rec.chunks()[0]
    lookalike = ChunkInfo(c.position, c.channels, c.count, c.first_ns, c.last_ns)
    assert lookalike == c
    with pytest.raises(ValueError, match="not one of this recording's chunks"):
        reader.load(lookalike)


def test_closed_recording_is_a_recording_error(run):
    rec = read_recording(run)
    reader = rec.chunk_reader()
    chunks = rec.chunks()
    rec.close()
    with pytest.raises(RecordingError, match="already closed"):
        reader.load(chunks[0])
    with pytest.raises(RecordingError, match="already closed"):
        rec.chunk_reader()
    assert rec.chunks() == chunks and len(rec.channels()) > 0  # the first pass stays


def test_file_changed_after_the_first_pass_is_a_recording_error(run):
    rec = read_recording(run)
    size = run.stat().st_size
    with open(run, "r+b") as fh:  # the same file, damaged in place
        fh.seek(size // 3)
        fh.write(b"\0" * (size // 3))
    reader = rec.chunk_reader()
    with pytest.raises(RecordingError, match="changed while being read"):
        for c in rec.chunks():
            reader.load(c)


def test_no_module_reaches_into_the_readers_private_state(run):
    """Outside reader.py, nothing in the package uses a private name of the reader module or
    of a Recording (``R._Walker``, ``rec._pieces``...): the public API above is the boundary.
    The names are taken from the module and a live Recording, so a rename is still caught."""
    from hsa_cli.recording import reader as R

    rec = read_recording(run)
    private = {n for n in vars(R) if n.startswith("_") and not n.startswith("__")}
    private |= {n for n in [*vars(rec), *dir(R.Recording)] if n.startswith("_")}
    private = {n for n in private if not n.startswith("__")}
    assert {"_walker", "_pieces", "_fh", "_Reading", "_Walker", "_Bad"} <= private
    root = Path(hsa_cli.__file__).parent
    found = []
    for path in sorted(root.rglob("*.py")):
        if path == root / "recording" / "reader.py":
            continue
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            name = None
            if isinstance(node, ast.Attribute) and node.attr in private:
                if not (isinstance(node.value, ast.Name) and node.value.id in ("self", "cls")):
                    name = node.attr
            elif isinstance(node, ast.ImportFrom) and node.module == "hsa_cli.recording.reader":
                name = next((a.name for a in node.names if a.name in private), None)
            if name is not None:
                found.append(f"{path.relative_to(root)}:{node.lineno} {name}")
    assert found == []
