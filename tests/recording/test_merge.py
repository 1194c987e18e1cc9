"""hsa_cli.recording.merge: time order, the sweep rule, overlap refusal, metadata, streaming."""

from __future__ import annotations

import json
import zlib

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap.records import DataEnd
from mcap.stream_reader import StreamReader

from hsa_cli.errors import FitError, InputError, RecordingError
from hsa_cli.mocap import BodyPose, MocapFrame
from hsa_cli.model import load_rig
from hsa_cli.recording import RecordingWriter, read_recording
from hsa_cli.recording import merge as M
from tests.cli.test_fit import GRID, write_sweep

T0 = 1_767_225_600.0
RIG = load_rig(None)


def _mocap_only(path, start_s=0.0, n=400, chunk_bytes=4096, bodies=("base", "platform")):
    """Frames at 100 Hz, small chunks (many of them)."""
    with RecordingWriter(
        path, rig=RIG, command="take", background_flush=False, chunk_bytes=chunk_bytes
    ) as w:
        for i in range(n):
            t = T0 + start_s + 0.01 * i
            w.write_mocap_frame(
                MocapFrame(
                    i,
                    t - T0,
                    t,
                    {
                        b: BodyPose(b, k + 1, (0.0, 0.001 * i, 0.1 * k), (0.0, 0.0, 0.0, 1.0))
                        for k, b in enumerate(bodies)
                    },
                )
            )
    return path


def _servo_only(path, start_s=0.0, n=200, chunk_bytes=4096):
    """Servo states at 50 Hz."""
    with RecordingWriter(
        path, rig=RIG, command="servo log", background_flush=False, chunk_bytes=chunk_bytes
    ) as w:
        for i in range(n):
            w.write_servo_state(T0 + start_s + 0.02 * i + 0.005, [float(i)] * 4, [1500.0] * 4, True)
    return path


def _file_order_times(path):
    with path.open("rb") as fh:
        return [m.log_time for _s, _c, m in make_reader(fh).iter_messages(log_time_order=False)]


def test_different_topics_interleave_in_time_order(tmp_path):
    a = _mocap_only(tmp_path / "take.mcap")
    b = _servo_only(tmp_path / "servo.mcap")
    out = tmp_path / "all.mcap"
    res = M.merge_recordings([a, b], out, chunk_bytes=16384)
    times = _file_order_times(out)
    assert times == sorted(times)  # the file itself is in log-time order, chunk after chunk
    rec = read_recording(out)
    assert rec.data_crc == "ok" and rec.recovered is None
    n_in = read_recording(a).message_count + read_recording(b).message_count
    assert res.messages == len(times) == n_in
    ra = read_recording(a)
    for body in ("base", "platform"):
        np.testing.assert_array_equal(rec.pose(body).position_m, ra.pose(body).position_m)
        np.testing.assert_array_equal(rec.pose(body).time_s, ra.pose(body).time_s)
    np.testing.assert_array_equal(
        rec.servo_state.theta_deg, read_recording(b).servo_state.theta_deg
    )
    # chunks really did interleave: some output chunk holds both mocap and servo messages
    with out.open("rb") as fh:
        summary = make_reader(fh).get_summary()
    assert summary is not None and len(summary.chunk_indexes) >= 2
    topics_per_chunk = [
        {summary.channels[c].topic for c in ci.message_index_offsets}
        for ci in summary.chunk_indexes
    ]
    assert any("/servo/state" in t and "/mocap/base/pose" in t for t in topics_per_chunk)


def test_metadata_names_the_inputs_with_their_data_crc(tmp_path):
    a = _mocap_only(tmp_path / "take.mcap", n=50)
    b = _servo_only(tmp_path / "servo.mcap", n=20)
    out = tmp_path / "all.mcap"
    M.merge_recordings([a, b], out, command="hsa merge take servo")
    rec = read_recording(out)
    meta = rec.metadata
    assert meta["merged"] == "true" and meta["command"] == "hsa merge take servo"
    src = json.loads(meta["merged_from"])
    assert [s["name"] for s in src] == ["take.mcap", "servo.mcap"]
    for s, p in zip(src, (a, b), strict=True):
        with p.open("rb") as fh:
            ends = [r for r in StreamReader(fh).records if isinstance(r, DataEnd)]
        assert s["data_crc"] == f"{ends[0].data_section_crc:08x}"
        assert s["data_crc_check"] == "ok" and len(s["sha256"]) == 64
        assert s["bytes"] == p.stat().st_size
    # each input's own hsa record is kept, and the rig is attached once
    assert rec.metadata_records["hsa.piece.1"]["command"] == "take"
    assert rec.metadata_records["hsa.piece.2"]["command"] == "servo log"
    assert rec.rig_toml == RIG.text


def test_data_crc_value_is_the_crc_of_the_bytes_before_data_end(tmp_path):
    a = _servo_only(tmp_path / "s.mcap", n=10)
    data = a.read_bytes()
    crc = M.data_crc_value(a)
    # DataEnd is the 13 bytes just before the summary: recompute its CRC independently
    pos = next(i for i in range(len(data) - 13, 0, -1) if data[i] == 0x0F and data[i + 1] == 4)
    assert crc == zlib.crc32(data[:pos])
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) // 2])
    assert M.data_crc_value(cut) is None


def test_same_topic_overlapping_is_refused_disjoint_is_appended(tmp_path):
    a = _mocap_only(tmp_path / "a.mcap", n=100)
    b = _mocap_only(tmp_path / "b.mcap", start_s=0.5, n=100)  # overlaps a's second half
    out = tmp_path / "all.mcap"
    with pytest.raises(InputError, match="both hold /mocap/base/pose over overlapping times"):
        M.merge_recordings([a, b], out)
    assert not out.exists()
    c = _mocap_only(tmp_path / "c.mcap", start_s=5.0, n=100)  # after a: one longer take
    M.merge_recordings([c, a], out)  # given out of order: still time order
    rec = read_recording(out)
    t = rec.pose("base").time_s
    assert len(t) == 200 and np.all(np.diff(t) > 0)


def test_sweep_pieces_later_wins_and_replaced_are_kept_apart(tmp_path):
    a = write_sweep(
        tmp_path / "a.mcap", theta=GRID[:50], status={i: "timeout" for i in range(40, 50)}
    )
    b = write_sweep(tmp_path / "b.mcap", theta=GRID[40:], index_offset=40)
    out = tmp_path / "all.mcap"
    res = M.merge_recordings([a, b], out)  # the pieces overlap in time: allowed, said
    ta, tb = (read_recording(p).times_s("/mocap/platform/pose") for p in (a, b))
    lo, hi = max(ta[0], tb[0]), min(ta[-1], tb[-1])
    assert [n for n in res.notices if "hold frames at the same times" in n] == [
        f"note: sweep pieces {a} and {b} hold frames at the same times "
        f"({lo:.3f} to {hi:.3f} s epoch): their frames "
        "interleave in the merged file, so a viewer shows both pieces at once and --raw "
        "windows and the creep estimate of hsa fit see the frames of both"
    ]
    assert res.sweep is not None
    assert res.sweep["unique"] == 81 and res.sweep["duplicates_replaced"] == 10
    rec = read_recording(out)
    states = rec.sweep_states
    assert len(states) == 81 and sorted(s["index"] for s in states) == list(range(81))
    assert all(s["status"] == "settled" for s in states)
    replaced = rec.messages(M.REPLACED_TOPIC)
    assert len(replaced) == 10 and {s["status"] for s in replaced} == {"timeout"}
    assert rec.metadata["sweep_states_replaced"] == "10"
    # the other order: a settled state beats a timed-out one whichever piece holds it
    # (hsa_cli.sweep_pieces): b's settled records still win, a's later timeouts are replaced
    M.merge_recordings([b, a], out, force=True)
    rec = read_recording(out)
    assert len(rec.sweep_states) == 81
    assert all(s["status"] == "settled" for s in rec.sweep_states)
    replaced = rec.messages(M.REPLACED_TOPIC)
    assert len(replaced) == 10 and {s["status"] for s in replaced} == {"timeout"}


def test_sweep_grids_that_disagree_are_refused(tmp_path):
    a = write_sweep(tmp_path / "a.mcap", theta=GRID[:10])
    b = write_sweep(tmp_path / "b.mcap", theta=GRID[20:30])  # indexes 0..9 at other angles
    with pytest.raises(FitError, match="expected the files of one"):
        M.merge_recordings([a, b], tmp_path / "all.mcap")


def test_rigs_that_disagree_are_refused(tmp_path):
    text = RIG.text.replace("hsa_spacing_mm = 43.68", "hsa_spacing_mm = 50.0")
    assert text != RIG.text
    (tmp_path / "rig2.toml").write_text(text)
    rig2 = load_rig(tmp_path / "rig2.toml")
    a = _mocap_only(tmp_path / "a.mcap", n=10)
    b = tmp_path / "b.mcap"
    with RecordingWriter(b, rig=rig2, command="x", background_flush=False) as w:
        w.write_servo_state(T0, [0.0] * 4, [1500.0] * 4, False)
    with pytest.raises(InputError) as exc:
        M.merge_recordings([a, b], tmp_path / "all.mcap")
    print(exc.value)
    assert "a.mcap" in str(exc.value) and "b.mcap" in str(exc.value)
    assert not (tmp_path / "all.mcap").exists()


def _count_chunks(monkeypatch) -> dict[str, int]:
    """Counts merge's loaded chunks: made in all, held now, most held at once."""
    live = {"now": 0, "max": 0, "made": 0}

    class Counted(M._Chunk):
        def __init__(self, *args):
            super().__init__(*args)
            live["now"] += 1
            live["made"] += 1
            live["max"] = max(live["max"], live["now"])

        def __del__(self):
            live["now"] -= 1

    monkeypatch.setattr(M, "_Chunk", Counted)
    return live


def test_memory_is_the_overlapping_chunks_not_the_file(tmp_path, monkeypatch):
    """Two long inputs of many small chunks, one after the other in time: at most a couple
    of chunks are held at once (chunks are loaded in time order and dropped when spent)."""
    a = _servo_only(tmp_path / "a.mcap", n=3000, chunk_bytes=2048)
    b = _servo_only(tmp_path / "b.mcap", start_s=100.0, n=3000, chunk_bytes=2048)
    live = _count_chunks(monkeypatch)
    M.merge_recordings([a, b], tmp_path / "all.mcap")
    assert live["made"] > 40
    assert live["max"] <= 3
    assert len(read_recording(tmp_path / "all.mcap").servo_state) == 6000


def _without_message_indexes(src, dst, chunk_size=2048):
    """``src`` written again by the mcap library with no message indexes (the reader then
    walks every chunk), small chunks."""
    from mcap.writer import IndexType, Writer

    rec = read_recording(src)
    with open(dst, "wb") as fh:
        w = Writer(fh, chunk_size=chunk_size, index_types=IndexType.NONE)
        w.start()
        for ti in rec.topics():
            name, enc, text = rec.schema_of(ti.topic)
            cid = w.register_channel(ti.topic, "json", w.register_schema(name, enc, text))
            t, datas = rec.raw_messages(ti.topic)
            for tt, d in zip(t.tolist(), datas, strict=True):
                w.add_message(cid, tt, d, tt)
        w.finish()
    return dst


def test_chunks_without_message_indexes_stream_too(tmp_path, monkeypatch):
    """Chunks without message indexes are ordered by their messages' own first log time
    (the reader's first pass has it): they too are loaded in time order and dropped when
    spent, not all held at once (the merge used to place every such chunk at time 0 and so
    loaded the whole file before writing anything)."""
    a = _without_message_indexes(_servo_only(tmp_path / "a0.mcap", n=1500), tmp_path / "a.mcap")
    b = _without_message_indexes(
        _servo_only(tmp_path / "b0.mcap", start_s=100.0, n=1500), tmp_path / "b.mcap"
    )
    live = _count_chunks(monkeypatch)
    out = tmp_path / "all.mcap"
    M.merge_recordings([b, a], out)  # given out of order: still time order
    assert live["made"] > 40
    assert live["max"] <= 3
    times = _file_order_times(out)
    assert len(times) == 3000 + 2 and times == sorted(times)  # + each file's /tf_static
    theta = read_recording(out).servo_state.theta_deg[:, 0]
    np.testing.assert_array_equal(theta, np.r_[np.arange(1500.0), np.arange(1500.0)])


def test_truncated_piece_is_merged_and_flagged(tmp_path):
    a = write_sweep(tmp_path / "a.mcap", theta=GRID[:40], chunk_bytes=4096)
    data = a.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: int(len(data) * 0.7)])
    kept = len(read_recording(cut).sweep_states)
    assert 0 < kept < 40
    b = write_sweep(tmp_path / "b.mcap", theta=GRID[kept:], index_offset=kept)
    res = M.merge_recordings([cut, b], tmp_path / "all.mcap")
    assert "recovered" in res.inputs[0] and "recovered" not in res.inputs[1]
    assert any("cut.mcap" in n and "merged the messages it kept" in n for n in res.notices)
    rec = read_recording(tmp_path / "all.mcap")
    assert rec.recovered is None and len(rec.sweep_states) == 81
    assert "recovered" in json.loads(rec.metadata["merged_from"])[0]


def test_empty_sweep_piece_is_left_out_of_the_sweep_but_its_messages_kept(tmp_path):
    empty = tmp_path / "a.mcap"
    with RecordingWriter(
        empty,
        rig=RIG,
        command="hsa sweep",
        background_flush=False,
        metadata={"sweep_grid": '{"lo": 0}', "sweep_states_planned": 81},
    ) as w:
        w.write_servo_state(T0 - 1000.0, [0.0] * 4, [1500.0] * 4, False)
    b = write_sweep(tmp_path / "b.mcap", theta=GRID)
    res = M.merge_recordings([empty, b], tmp_path / "all.mcap")
    assert res.inputs[0].get("left_out_of_sweep") is True
    assert any("a sweep piece with no completed state" in n for n in res.notices)
    rec = read_recording(tmp_path / "all.mcap")
    assert len(rec.servo_state) == 1 + 81
    assert rec.metadata["sweep_states_planned"] == "81"


def test_bad_inputs(tmp_path):
    a = _servo_only(tmp_path / "a.mcap", n=5)
    out = tmp_path / "all.mcap"
    with pytest.raises(InputError, match="expected two or more"):
        M.merge_recordings([a], out)
    with pytest.raises(InputError, match="given twice"):
        M.merge_recordings([a, tmp_path / "." / "a.mcap"], out)
    with pytest.raises(InputError, match="no such file"):
        M.merge_recordings([a, tmp_path / "nope.mcap"], out)
    b = _servo_only(tmp_path / "b.mcap", start_s=10.0, n=5)
    before = a.read_bytes()
    with pytest.raises(InputError, match="is also one of the recordings"):
        M.merge_recordings([a, b], a, force=True)
    assert a.read_bytes() == before


def test_a_topic_of_another_schema_in_another_file_is_refused(tmp_path):
    a = _servo_only(tmp_path / "a.mcap", n=5)
    b = tmp_path / "b.mcap"
    with RecordingWriter(b, rig=RIG, command="x", background_flush=False) as w:
        w.write_json("/servo/state", "hsa.Tracking", T0 + 100.0, {"body": "x"})
    with pytest.raises(RecordingError, match="expected one schema per topic") as err:
        M.merge_recordings([a, b], tmp_path / "all.mcap")
    assert str(err.value) == (
        f"{b} has /servo/state as hsa.Tracking (json encoding), {a} as hsa.ServoState "
        "(json encoding); expected one schema per topic"
    )
