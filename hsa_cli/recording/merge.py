"""Merge recordings into one file (``hsa merge``): the pieces of a resumed sweep, or
recordings of one run made by different tools (a mocap-only take and a servo log).

- Sweep pieces (a ``sweep_grid`` in the metadata, or /sweep/state messages) are merged with
  the rule ``hsa fit`` and ``hsa sweep --resume`` use
  (:func:`hsa_cli.sweep_pieces.merge_sweep_pieces`): pieces in the order given; for a state
  recorded twice a settled record beats an unsettled one, among equals the later wins. The
  winning summaries go to /sweep/state, the set-aside ones to /sweep/state_replaced (same
  schema; nothing is lost, and no reader takes them for states), so ``hsa fit ALL.mcap``
  fits exactly what ``hsa fit A.mcap B.mcap`` fits.
- Every other message (frames, tracking, /tf, servo state and targets, foreign channels)
  is copied as it is, all files interleaved by log time.
- The same topic in two files over overlapping times is refused (one line), unless both
  files are pieces of one sweep: two sources of one topic at once is not one recording.
  /tf_static (the static Z-up transform every file starts with) is exempt, and a message
  identical to one already written is kept once.
- Metadata: the ``hsa`` record says ``merged = true`` and lists the inputs in
  ``merged_from`` (name, size, SHA-256, the DataEnd CRC and whether it checked, messages,
  whether the file was cut off by a crash); each input's own ``hsa`` record is kept as
  ``hsa.piece.N``, its other records under their names. The rig.toml is attached once (the
  rigs of all inputs that carry one must agree, as for ``hsa fit``).

Streaming: chunks are loaded in order of their first log time across all inputs and their
messages emitted in one time-ordered stream, so memory is the chunks whose time spans
overlap plus the sweep-state summaries, not the recordings. The inputs are read through the
reader's public first-pass API only (``Recording.channels()``, ``chunks()``,
``chunk_reader()``). The output is written whole or not at all
(``hsa_cli.files.atomic_write``) by the project's own MCAP writer (``mcap_file.McapFile``).
"""

from __future__ import annotations

import json
import math
import os
import struct
from collections import Counter
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from hsa_cli import __version__
from hsa_cli.errors import InputError, RecordingError
from hsa_cli.files import atomic_write, check_new_output
from hsa_cli.recording import reader as R
from hsa_cli.recording.layouts import (
    META_NAME,
    SCHEMA_NAMES,
    SWEEP_STATE_TOPIC,
    schema_text,
)
from hsa_cli.recording.mcap_file import McapFile, Sink
from hsa_cli.recording.writer import producer_metadata

REPLACED_TOPIC = "/sweep/state_replaced"  # sweep states the merge rule set aside
# Static transforms (the Z-up frame for viewers): every file has the same one at its start;
# not two sources of one signal, so never an overlap, and an identical copy is kept once.
TF_STATIC = "/tf_static"
_CHUNK_BYTES = 1 << 20
_U64 = struct.Struct("<Q")
_FOOTER = struct.Struct("<BQQQI")  # opcode, length, summary_start, summary_offset_start, crc


@dataclass
class MergeResult:
    """What ``merge_recordings`` wrote: message count, per-input descriptions (as in the
    metadata), whether the inputs were sweep pieces and the merged sweep's counts, and the
    notices to show the user (pieces left out of the sweep, crashed pieces)."""

    output: str
    messages: int
    inputs: list[dict[str, Any]]
    sweep: dict[str, Any] | None
    topics: dict[str, int] = field(default_factory=dict)
    notices: list[str] = field(default_factory=list)

    def as_dict(self) -> dict[str, Any]:
        return {
            "output": self.output,
            "messages": self.messages,
            "topics": dict(self.topics),
            "inputs": self.inputs,
            "sweep": self.sweep,
            "notices": list(self.notices),
        }


def data_crc_value(path: Path) -> int | None:
    """The CRC the file's DataEnd record holds (of every byte before it), read from the
    footer's summary offset; None when the file has no footer or no DataEnd there."""
    try:
        with path.open("rb") as fh:
            size = os.fstat(fh.fileno()).st_size
            if size < 8 + 13 + 29 + 8:
                return None
            fh.seek(size - 37)
            foot = fh.read(29)
            op, length, summary_start, _off, _crc = _FOOTER.unpack(foot)
            if op != R.OP_FOOTER or length != 20:
                return None
            end = summary_start if summary_start else size - 37
            if end < 8 + 13:
                return None
            fh.seek(end - 13)
            rec = fh.read(13)
    except (OSError, struct.error):
        return None
    if rec[0] != R.OP_DATA_END or _U64.unpack_from(rec, 1)[0] != 4:
        return None
    return int.from_bytes(rec[9:13], "little")


def _is_sweep(rec: R.Recording) -> bool:
    return "sweep_grid" in rec.metadata or rec.has_topic(SWEEP_STATE_TOPIC)


def _topic_spans(rec: R.Recording) -> dict[str, tuple[int, int, int]]:
    """topic -> (messages, first log ns, last log ns), from the first pass (no decoding)."""
    out: dict[str, tuple[int, int, int]] = {}
    for ch in rec.channels().values():
        if not ch.count:
            continue
        n, lo, hi = out.get(ch.topic, (0, ch.first_ns, ch.last_ns))
        out[ch.topic] = (n + ch.count, min(lo, ch.first_ns), max(hi, ch.last_ns))
    return out


def _check_schemas(labels: list[str], recs: list[R.Recording]) -> None:
    """RecordingError for a topic whose messages are of another encoding or schema in
    another file (the merged topic would not decode as one)."""
    first: dict[str, tuple[str, str, str]] = {}
    for label, rec in zip(labels, recs, strict=True):
        for ch in rec.channels().values():
            if not ch.count:
                continue
            kind = (ch.message_encoding, ch.schema_name)
            seen = first.setdefault(ch.topic, (*kind, label))
            if seen[:2] != kind:
                raise RecordingError(
                    f"{label} has {ch.topic} as {kind[1] or 'no schema'} "
                    f"({kind[0] or 'no'} encoding), {seen[2]} as {seen[1] or 'no schema'} "
                    f"({seen[0] or 'no'} encoding); expected one schema per topic"
                )


def _check_overlaps(labels: list[str], recs: list[R.Recording], sweep: list[bool]) -> None:
    """InputError for a topic two files hold over overlapping times (sweep pieces among
    themselves excepted)."""
    spans = [_topic_spans(r) for r in recs]
    for i in range(len(recs)):
        for j in range(i + 1, len(recs)):
            if sweep[i] and sweep[j]:
                continue
            for topic in sorted((set(spans[i]) & set(spans[j])) - {TF_STATIC}):
                _n, a0, a1 = spans[i][topic]
                _m, b0, b1 = spans[j][topic]
                if a0 <= b1 and b0 <= a1:
                    lo, hi = max(a0, b0) * 1e-9, min(a1, b1) * 1e-9
                    from hsa_cli.recording.motive_csv import MOTIVE_SOURCE

                    take = [
                        labels[k] for k in (i, j) if recs[k].metadata.get("source") == MOTIVE_SOURCE
                    ]
                    hint = (
                        f" (a Motive take and a log that has poses of its own: hsa import "
                        f"motive TAKE.csv --servo {labels[j if take[0] == labels[i] else i]} "
                        "takes the log's servo angles)"
                        if len(take) == 1 and topic.startswith("/mocap/")
                        else ""
                    )
                    raise InputError(
                        f"{labels[i]} and {labels[j]} both hold {topic} over overlapping "
                        f"times ({lo:.3f} to {hi:.3f} s epoch); expected recordings of "
                        "different topics, or at different times, or the pieces of one "
                        f"resumed sweep{hint}"
                    )


def _overlap_notices(labels: list[str], recs: list[R.Recording], sweep: list[bool]) -> list[str]:
    """One notice per pair of sweep pieces whose frames overlap in time (accepted, unlike
    other files: synthetic pieces, or simulated ones made before a resumed run's clock
    started after its pieces): their frames interleave in the merged file."""
    spans = [_topic_spans(r) for r in recs]
    out: list[str] = []
    for i in range(len(recs)):
        for j in range(i + 1, len(recs)):
            if not (sweep[i] and sweep[j]):
                continue
            both = [
                (spans[i][t], spans[j][t])
                for t in sorted(set(spans[i]) & set(spans[j]))
                if t.startswith("/mocap/")
            ]
            over = [(max(a[1], b[1]), min(a[2], b[2])) for a, b in both if a[1] <= b[2]]
            over = [(lo, hi) for lo, hi in over if lo <= hi]
            if over:
                lo, hi = min(o[0] for o in over) * 1e-9, max(o[1] for o in over) * 1e-9
                out.append(
                    f"note: sweep pieces {labels[i]} and {labels[j]} hold frames at the same "
                    f"times ({lo:.3f} to {hi:.3f} s epoch): their frames interleave in the merged "
                    "file, "
                    "so a viewer shows both pieces at once and --raw windows and the creep "
                    "estimate of hsa fit see the frames of both"
                )
    return out


def _rig_text(labels: list[str], recs: list[R.Recording]) -> tuple[str | None, str | None]:
    """The rig.toml to attach (the first input's that has one) and whose it is; the rigs of
    all inputs that carry one must agree (``hsa fit``'s rule)."""
    from hsa_cli.errors import ConfigError
    from hsa_cli.rig_choice import attached_rig, check_same_rig

    rigs = []
    first: tuple[str, str] | None = None
    for label, rec in zip(labels, recs, strict=True):
        try:
            rig = attached_rig(rec, label)
        except ConfigError as exc:
            raise RecordingError(str(exc)) from None
        if rig is not None:
            rigs.append((Path(label), rig))
            if first is None:
                first = (rec.rig_toml or "", label)
    if len(rigs) > 1:
        check_same_rig(rigs)
    return (first[0], first[1]) if first is not None else (None, None)


def _schema_key(rec: R.Recording, topic: str) -> tuple[str, str, bytes]:
    key = rec.schema_of(topic)
    if key[0] in SCHEMA_NAMES and key[1] == "jsonschema":  # hsa's own: as shipped now
        key = (key[0], "jsonschema", schema_text(key[0]).encode())
    return key


class _Chunk:
    """One loaded chunk of input ``fi``: its records (``raw``) and its messages sorted by
    log time (then by place in the chunk): log time, output channel, body start and end."""

    __slots__ = ("fi", "raw", "t", "cid", "start", "end")

    def __init__(
        self,
        fi: int,
        raw: bytes,
        spans: Mapping[int, R.MessageSpans],
        out_cid: dict[int, int],
    ) -> None:
        self.fi = fi
        self.raw = raw
        cids = [np.full(s.shape[0], out_cid[c], np.int64) for c, (s, _e, _t) in spans.items()]
        start = np.concatenate([s for s, _e, _t in spans.values()]).astype(np.int64)
        end = np.concatenate([e for _s, e, _t in spans.values()]).astype(np.int64)
        t = np.concatenate([t for _s, _e, t in spans.values()]).astype(np.int64)
        order = np.lexsort((start, t))
        self.t = t[order]
        self.cid = np.concatenate(cids)[order]
        self.start = start[order]
        self.end = end[order]


def merge_recordings(
    paths: Sequence[Path],
    out: Path,
    *,
    force: bool = False,
    command: str | None = None,
    label: str | None = None,
    chunk_bytes: int = _CHUNK_BYTES,
) -> MergeResult:
    """Merge ``paths`` (two or more recordings) into ``out`` (see the module doc); output
    chunks close at ``chunk_bytes`` (uncompressed).

    InputError/RecordingError/FitError (exit 2) for: fewer than two inputs, an input that is
    also the output, an input given twice, a missing file or one that is not MCAP, a topic
    in two files over overlapping times (not sweep pieces), rigs that disagree, sweep
    pieces that are not of one grid. ``out`` exists: refused unless ``force``."""
    paths = [Path(p) for p in paths]
    out = Path(out)
    label = label or f"--out {out}"
    if len(paths) < 2:
        raise InputError(
            f"{len(paths)} recording given; expected two or more to merge "
            "(hsa merge A.mcap B.mcap ... -o ALL.mcap)"
        )
    seen: dict[Path, str] = {}
    for p in paths:
        if p.is_dir():
            raise InputError(f"{p}: is a folder (expected recordings .mcap to merge)")
        if not p.is_file():
            raise InputError(f"{p}: no such file (expected a recording .mcap to merge)")
        rp = p.resolve()
        if rp in seen:
            raise InputError(f"{p}: given twice (also as {seen[rp]}); expected each piece once")
        seen[rp] = str(p)
        if out.exists() and rp == out.resolve():
            raise InputError(
                f"{label}: is also one of the recordings to merge (expected a new path)"
            )
    check_new_output(out, force=force, label=label)  # before the reading
    labels = [str(p) for p in paths]
    recs: list[R.Recording] = []
    try:
        for p in paths:
            recs.append(R.read_recording(p))
        return _merge(paths, labels, recs, out, force, command, label, chunk_bytes)
    finally:
        for rec in recs:
            rec.close()


def _merge(
    paths: list[Path],
    labels: list[str],
    recs: list[R.Recording],
    out: Path,
    force: bool,
    command: str | None,
    label: str,
    chunk_bytes: int,
) -> MergeResult:
    from hsa_cli.rig_choice import sha256_file
    from hsa_cli.sweep_data import SweepPiece, merge_sweep_pieces, planned_states

    for lab, rec in zip(labels, recs, strict=True):
        foreign_sweep = rec.foreign_topics().get(SWEEP_STATE_TOPIC)
        if foreign_sweep is not None:
            raise RecordingError(f"{lab}: {SWEEP_STATE_TOPIC} is {foreign_sweep}, expected JSON")
    sweep = [_is_sweep(r) for r in recs]
    _check_schemas(labels, recs)
    _check_overlaps(labels, recs, sweep)
    rig_text, rig_from = _rig_text(labels, recs)
    notices: list[str] = _overlap_notices(labels, recs, sweep)

    # -- the sweep: fit's merge rule, and which summaries win ------------------------------
    sweep_info: dict[str, Any] | None = None
    winners: dict[int, Counter[bytes]] = {}
    sweep_idx = [i for i, s in enumerate(sweep) if s]
    left_out: set[int] = set()
    if sweep_idx:
        raws = {i: recs[i].raw_messages(SWEEP_STATE_TOPIC)[1] for i in sweep_idx}
        states = {i: recs[i].sweep_states for i in sweep_idx}
        merged = merge_sweep_pieces(
            [SweepPiece(labels[i], states[i], "sweep_grid" in recs[i].metadata) for i in sweep_idx]
        )
        notices.extend(merged.notices)
        left_out = {sweep_idx[k] for k in merged.empty}
        won = {id(st) for st, _k in merged.states.values()}
        for i in sweep_idx:
            # the decoded list and the raw bodies are the same messages in the same order
            # (sweep_states drops non-object messages: match them up by decoding again)
            raw_dicts = [(b, json.loads(b)) for b in raws[i]]
            objs = iter(states[i])
            c: Counter[bytes] = Counter()
            cur = next(objs, None)
            for b, d in raw_dicts:
                if cur is not None and isinstance(d, dict) and d == cur:
                    if id(cur) in won:
                        c[b] += 1
                    cur = next(objs, None)
            winners[i] = c
        planned = [planned_states(recs[i].metadata) for i in range(len(recs))]
        known = [p for p in planned if p is not None]
        sweep_info = {
            "pieces": [labels[i] for i in sweep_idx],
            "left_out": [labels[i] for i in sorted(left_out)],
            "records": merged.records,
            "duplicates_replaced": merged.duplicates_replaced,
            "unique": len(merged.states),
            "planned": max(known) if known else None,
        }
        if sweep_info["planned"] is not None:
            sweep_info["missing"] = max(sweep_info["planned"] - sweep_info["unique"], 0)

    # -- the inputs, as the metadata describes them ---------------------------------------
    inputs: list[dict[str, Any]] = []
    for i, (p, rec) in enumerate(zip(paths, recs, strict=True)):
        crc = data_crc_value(p)
        lo, hi = rec.time_range_s
        entry: dict[str, Any] = {
            "name": p.name,
            "path": str(p),
            "bytes": p.stat().st_size,
            "sha256": sha256_file(p),
            "data_crc": None if crc is None else f"{crc:08x}",
            "data_crc_check": rec.data_crc,
            "messages": rec.message_count,
            "first_time_s": None if math.isnan(lo) else lo,
            "last_time_s": None if math.isnan(hi) else hi,
            "sweep_piece": sweep[i],
        }
        if sweep[i]:
            entry["sweep_states"] = len(recs[i].sweep_states)
            entry["sweep_states_planned"] = planned_states(rec.metadata)
            if i in left_out:
                entry["left_out_of_sweep"] = True
        if rec.recovered is not None:
            entry["recovered"] = rec.recovered.describe()
            notices.append(
                f"note: {labels[i]}: {rec.recovered.describe()}; merged the messages it kept"
            )
        inputs.append(entry)

    meta = _merged_metadata(recs, inputs, sweep_info, command, rig_from)
    n, topics = _write(out, force, label, recs, meta, rig_text, winners, chunk_bytes)
    return MergeResult(str(out), n, inputs, sweep_info, topics, notices)


def _merged_metadata(
    recs: list[R.Recording],
    inputs: list[dict[str, Any]],
    sweep_info: dict[str, Any] | None,
    command: str | None,
    rig_from: str | None,
) -> dict[str, dict[str, str]]:
    """The output's metadata records: ``hsa`` (the first hsa input's, updated), each
    input's ``hsa`` as ``hsa.piece.N``, the inputs' other records (``name.N`` when two
    inputs have one of that name)."""
    base: dict[str, str] = {}
    for rec in recs:
        if rec.is_hsa:
            base = dict(rec.metadata)
            break
    sims = {rec.metadata.get("simulated") for rec in recs if rec.is_hsa}
    seeds = {rec.metadata.get("seed") for rec in recs if rec.is_hsa}
    base.update(
        producer_metadata(command)
        | {
            "simulated": "true" if "true" in sims else "false",
            "merged": "true",
            "merged_from": json.dumps(inputs, separators=(",", ":")),
        }
    )
    if len(seeds) != 1 or None in seeds:
        base.pop("seed", None)
    if rig_from is not None:
        base["rig_attached_from"] = rig_from
    for key in ("sweep_states_planned", "sweep_states_skipped", "sweep_grid"):
        base.pop(key, None)
    if sweep_info is not None:
        grids = [rec.metadata["sweep_grid"] for rec in recs if "sweep_grid" in rec.metadata]
        if grids:
            base["sweep_grid"] = grids[0]
        if sweep_info["planned"] is not None:
            base["sweep_states_planned"] = str(sweep_info["planned"])
        base["sweep_states_replaced"] = str(sweep_info["duplicates_replaced"])
    records: dict[str, dict[str, str]] = {META_NAME: base}
    names = Counter(n for rec in recs for n in rec.metadata_records if n != META_NAME)
    for i, rec in enumerate(recs):
        for name, data in rec.metadata_records.items():
            if name == META_NAME:
                records[f"hsa.piece.{i + 1}"] = dict(data)
            else:
                records[name if names[name] == 1 else f"{name}.{i + 1}"] = dict(data)
    return records


def _write(
    out: Path,
    force: bool,
    label: str,
    recs: list[R.Recording],
    meta: dict[str, dict[str, str]],
    rig_text: str | None,
    winners: dict[int, Counter[bytes]],
    chunk_bytes: int,
) -> tuple[int, dict[str, int]]:
    """Stream every message of ``recs`` into ``out`` in log-time order."""
    n = 0
    counts: Counter[str] = Counter()
    with atomic_write(out, force=force, label=label, binary=True) as fh:
        sink = Sink(fh, out, keeps_prefix=False)
        w = McapFile(sink, profile="", library=f"hsa/{__version__}")
        for name, data in meta.items():
            w.add_metadata(name, data)
        if rig_text:
            w.add_attachment(0, 0, "rig.toml", "application/toml", rig_text.encode("utf-8"))
        attached = {"rig.toml"}
        for rec in recs:
            for name, blob in rec.attachments.items():
                if name in attached:
                    continue
                attached.add(name)
                w.add_attachment(0, 0, name, "application/octet-stream", bytes(blob))

        # output channels: (topic, encoding, schema) -> id; input (file, cid) -> id
        schema_ids: dict[tuple[str, str, bytes], int] = {}
        chan_ids: dict[tuple[str, str, tuple[str, str, bytes]], int] = {}
        topic_of: dict[int, str] = {}
        in_map: list[dict[int, int]] = []
        replaced_of: dict[int, int] = {}  # output /sweep/state id -> /sweep/state_replaced id

        def channel(topic: str, enc: str, key: tuple[str, str, bytes]) -> int:
            ck = (topic, enc, key)
            if ck not in chan_ids:
                if key not in schema_ids:
                    schema_ids[key] = w.register_schema(*key) if any(key) else 0
                chan_ids[ck] = w.register_channel(topic, enc, schema_ids[key])
                topic_of[chan_ids[ck]] = topic
            return chan_ids[ck]

        for fi, rec in enumerate(recs):
            m: dict[int, int] = {}
            for cid, ch in rec.channels().items():
                if not ch.count:
                    continue
                key = _schema_key(rec, ch.topic)
                m[cid] = channel(ch.topic, ch.message_encoding, key)
                if ch.topic == SWEEP_STATE_TOPIC and fi in winners:
                    replaced_of.setdefault(m[cid], -1)
            in_map.append(m)

        def replaced_channel(ocid: int) -> int:
            if replaced_of.get(ocid, -1) < 0:
                rec_key = next(k for k, v in chan_ids.items() if v == ocid)
                replaced_of[ocid] = channel(REPLACED_TOPIC, rec_key[1], rec_key[2])
            return replaced_of[ocid]

        # chunks in order of their first log time (exact, from the first pass), over all
        # inputs; a tie goes to the input given first, then to file order
        queue: list[tuple[int, int, int, R.ChunkInfo]] = [
            (c.first_ns, fi, c.position, c) for fi, rec in enumerate(recs) for c in rec.chunks()
        ]
        queue.sort(key=lambda q: (q[0], q[1], q[2]))
        readers = [rec.chunk_reader() for rec in recs]

        def load(fi: int, chunk: R.ChunkInfo) -> _Chunk | None:
            got = readers[fi].load(chunk, in_map[fi])
            return _Chunk(fi, got.raw, got.spans, in_map[fi]) if got.spans else None

        static_ids = {v for k, v in chan_ids.items() if k[0] == TF_STATIC}
        static_seen: set[tuple[int, bytes]] = set()
        sweep_ids = set(replaced_of)
        special = np.array(sorted(sweep_ids | static_ids), np.int64)
        seq_next: Counter[int] = Counter()

        # The messages of the loaded chunks not yet written, in log-time order: time,
        # output channel, chunk number, body start and end in that chunk's records.
        live: dict[int, _Chunk] = {}
        pt = pc = pk = pa = pb = np.zeros(0, np.int64)
        out_bytes = 0
        qi = 0
        while True:
            mark = queue[qi][0] if qi < len(queue) else None
            if mark is not None and (pt.size == 0 or pt[0] >= mark):
                # the next chunk may hold messages as old as the oldest pending: load it
                _t0, fi, _k, chunk_info = queue[qi]
                loaded = load(fi, chunk_info)
                if loaded is not None:
                    live[qi] = loaded
                    t_all = np.concatenate([pt, loaded.t])
                    order = np.argsort(t_all, kind="stable")  # pending first on a tie
                    pt = t_all[order]
                    pc = np.concatenate([pc, loaded.cid])[order]
                    pk = np.concatenate([pk, np.full(loaded.t.shape[0], qi, np.int64)])[order]
                    pa = np.concatenate([pa, loaded.start])[order]
                    pb = np.concatenate([pb, loaded.end])[order]
                qi += 1
                continue
            if pt.size == 0:
                break
            # everything older than the next chunk's first message goes out now
            stop = pt.size if mark is None else int(np.searchsorted(pt, mark, side="left"))
            bt, bc, bk, ba, bb = pt[:stop], pc[:stop].copy(), pk[:stop], pa[:stop], pb[:stop]
            pt, pc, pk, pa, pb = pt[stop:], pc[stop:], pk[stop:], pa[stop:], pb[stop:]
            keep = np.ones(stop, bool)
            if special.size:
                for i in np.flatnonzero(np.isin(bc, special)).tolist():
                    chunk = live[int(bk[i])]
                    body = chunk.raw[int(ba[i]) : int(bb[i])]
                    c = int(bc[i])
                    if c in sweep_ids:  # the winners stay, the replaced go apart
                        win = winners.get(chunk.fi)
                        if win is not None and win[body] > 0:
                            win[body] -= 1
                        else:
                            bc[i] = replaced_channel(c)
                    elif (c, body) in static_seen:
                        keep[i] = False  # the same static transform from another file
                    else:
                        static_seen.add((c, body))
                if not keep.all():
                    bt, bc, bk, ba, bb = bt[keep], bc[keep], bk[keep], ba[keep], bb[keep]
            k = bt.shape[0]
            if k:
                # whole input records (header + body), header fields patched below; runs
                # of records that lie back to back in one chunk are copied as one slice
                raws = {q: live[q].raw for q in np.unique(bk).tolist()}
                rec_start = ba - R.MESSAGE_BODY_OFFSET
                brk = np.ones(k, bool)
                brk[1:] = (bk[1:] != bk[:-1]) | (rec_start[1:] != bb[:-1])
                run0 = np.flatnonzero(brk)
                run1 = np.append(run0[1:], k) - 1
                block = bytearray(
                    b"".join(
                        [
                            raws[q][a:e]
                            for q, a, e in zip(
                                bk[run0].tolist(),
                                rec_start[run0].tolist(),
                                bb[run1].tolist(),
                                strict=True,
                            )
                        ]
                    )
                )
                rec_len = bb - ba + R.MESSAGE_BODY_OFFSET
                off = np.cumsum(rec_len) - rec_len
                # sequence numbers per output channel, in time order
                order = np.argsort(bc, kind="stable")
                uniq, first, cnt = np.unique(bc[order], return_index=True, return_counts=True)
                rank = np.empty(k, np.int64)
                base = np.array([seq_next[c] for c in uniq.tolist()], np.int64)
                rank[order] = np.arange(k) - np.repeat(first, cnt) + np.repeat(base, cnt)
                for c, n_c in zip(uniq.tolist(), cnt.tolist(), strict=True):
                    seq_next[c] += n_c
                    counts[topic_of[c]] += n_c
                v = np.frombuffer(block, np.uint8)
                v[off + 9] = bc & 0xFF  # channel id, u16 little-endian
                v[off + 10] = (bc >> 8) & 0xFF
                seq = rank & 0xFFFFFFFF
                for j in range(4):  # sequence, u32 little-endian
                    v[off + 11 + j] = (seq >> (8 * j)) & 0xFF
                w.add_block(bytes(block), np.column_stack([bc, bt, off]).astype(np.int64))
                n += k
                out_bytes += len(block)
            still = set(np.unique(pk).tolist())
            for q in [q for q in live if q not in still]:
                del live[q]  # spent: its records go
            if out_bytes >= chunk_bytes:
                w.flush_chunk()
                out_bytes = 0
        w.finish()
    return n, dict(sorted(counts.items()))


__all__ = ["REPLACED_TOPIC", "MergeResult", "data_crc_value", "merge_recordings"]
