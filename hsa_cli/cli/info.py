"""``hsa info REC.mcap``: what is in a recording and how healthy it is.

Topics with message counts and rates, duration, gaps (an interval over 3x the topic's
median interval) and mocap dropouts (missing Motive frame numbers, untracked samples),
the metadata records and attachments, sweep states (settled / retried / bad / timeout),
whether the file was finished or recovered from a crash, and its data-section CRC.
Topics whose messages are not JSON (protobuf, ROS 2 CDR, ...) are listed as foreign and
not decoded: no body or sweep figures are made up from them.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Annotated, Any

import numpy as np
import typer
from rich.markup import escape
from rich.table import Table

from hsa_cli.cli.common import JsonOpt, console, print_json

GAP_FACTOR = 3.0  # an interval this many times the median interval counts as a gap


def topic_stats(time_s: np.ndarray) -> dict[str, Any]:
    """Rate (Hz), median/max interval (s) and gaps of one topic's log times (n,)."""
    n = int(time_s.shape[0])
    out: dict[str, Any] = {"count": n, "rate_hz": math.nan, "median_dt_s": math.nan,
                           "max_dt_s": math.nan, "gaps": 0, "gap_s": 0.0}
    if n < 2:
        return out
    dt = np.diff(time_s)
    span = float(time_s[-1] - time_s[0])
    med = float(np.median(dt))
    out.update(rate_hz=(n - 1) / span if span > 0 else math.inf, median_dt_s=med,
               max_dt_s=float(dt.max()))
    if med > 0:
        big = dt > GAP_FACTOR * med
        out.update(gaps=int(big.sum()), gap_s=float(dt[big].sum()))
    return out


def recording_info(rec: Any) -> dict[str, Any]:
    """Everything ``hsa info`` shows, as one JSON-ready dict."""
    from hsa_cli.recording.mcap_io import SWEEP_STATE_TOPIC, pose_topic, tracking_topic

    t0, t1 = rec.time_range_s
    topics = []
    for ti in rec.topics():
        topics.append({"topic": ti.topic, "schema": ti.schema_name,
                       "encoding": ti.message_encoding, "foreign": ti.foreign,
                       **topic_stats(ti.time_s)})
    foreign = rec.foreign_topics()
    bodies = []
    for name in rec.bodies():
        if pose_topic(name) in foreign or tracking_topic(name) in foreign:
            continue  # listed with the topics; its samples are not hsa's to count
        p = rec.pose(name)
        fn = p.frame_number[p.frame_number >= 0]
        d = np.diff(fn) if fn.size > 1 else np.zeros(0, np.int64)
        bodies.append({
            "body": name, "samples": len(p),
            "frames_missing": int(np.sum(d[d > 1] - 1)),
            "dropouts": int(np.sum(d > 1)),
            "untracked": int(np.sum(~p.tracking_valid)),
            "tracked_fraction": float(np.mean(p.tracking_valid)) if len(p) else math.nan,
            "mean_error_mm": float(np.nanmean(p.mean_error_m) * 1000)
            if len(p) and np.any(np.isfinite(p.mean_error_m)) else math.nan,
        })
    states = rec.sweep_states if SWEEP_STATE_TOPIC not in foreign else []
    sweep = None
    if states:
        status = [s.get("status") for s in states]
        sweep = {"states": len(states), "distinct": len({s.get("index") for s in states}),
                 "settled": status.count("settled"), "timeout": status.count("timeout"),
                 "bad": status.count("bad"),
                 "retried": sum(1 for s in states if int(s.get("attempts", 1) or 1) > 1)}
    r = rec.recovered
    return {
        "file": str(rec.path),
        "size_bytes": Path(rec.path).stat().st_size,
        "recording_format": rec.metadata.get("recording_format"),
        "finished": r is None,
        "data_crc": getattr(rec, "data_crc", "absent"),
        "recovered": None if r is None else {
            "bytes_total": r.bytes_total, "bytes_used": r.bytes_used, "chunks": r.chunks,
            "chunks_skipped": r.chunks_skipped, "messages": r.messages,
            "last_time_s": r.last_time_s, "reason": r.reason},
        "start_s": t0, "end_s": t1,
        "duration_s": t1 - t0 if math.isfinite(t0) else math.nan,
        "messages": rec.message_count,
        "topics": topics,
        "bodies": bodies,
        "sweep": sweep,
        "metadata": rec.metadata_records,
        "attachments": {k: len(v) for k, v in rec.attachments.items()},
    }


def _f(v: float, fmt: str) -> str:
    return "-" if v is None or not math.isfinite(v) else format(v, fmt)


def _render(info: dict[str, Any]) -> None:
    from datetime import UTC, datetime

    head = f"[bold]{escape(info['file'])}[/] ({info['size_bytes']:,} bytes, format " \
           f"{info['recording_format'] or 'not hsa'})"
    console.print(head)
    if info["finished"]:
        crc = {"ok": "data-section CRC ok", "absent": "no data-section CRC"}.get(
            info["data_crc"], "")
        console.print(f"finished file (footer present; {crc})")
    else:
        r = info["recovered"]
        console.print(f"[yellow]not finished[/]: {r['reason']}; recovered {r['messages']} "
                      f"messages in {r['chunks']} chunks ({r['bytes_used']:,} of "
                      f"{r['bytes_total']:,} bytes)"
                      + (f", {r['chunks_skipped']} corrupt chunks skipped"
                         if r["chunks_skipped"] else "")
                      + "; `hsa recover` rewrites it whole")
    if math.isfinite(info["start_s"]):
        start = datetime.fromtimestamp(info["start_s"], UTC).isoformat(timespec="milliseconds")
        console.print(f"start {start}, duration {info['duration_s']:.3f} s, "
                      f"{info['messages']:,} messages")
    t = Table(title="topics")
    t.add_column("topic", overflow="fold", ratio=3)
    t.add_column("schema", overflow="fold", ratio=2)
    for c in ("count", "Hz", "max dt s", "gaps"):
        t.add_column(c, justify="right", no_wrap=True)
    for x in info["topics"]:
        gaps = str(x["gaps"]) + (f" ({x['gap_s']:.2f} s)" if x["gaps"] else "")
        schema = x["schema"] + (f" ({x['encoding'] or 'no encoding'}: foreign)"
                                if x["foreign"] else "")
        t.add_row(escape(x["topic"]), escape(schema), str(x["count"]), _f(x["rate_hz"], ".1f"),
                  _f(x["max_dt_s"], ".4f"), gaps)
    console.print(t)
    foreign = [x for x in info["topics"] if x["foreign"]]
    if foreign:
        console.print("foreign topics (not JSON; listed, not decoded): " + ", ".join(
            escape(f"{x['topic']} ({x['encoding'] or 'no encoding'})") for x in foreign))
    if info["bodies"]:
        b = Table(title="rigid bodies")
        for c in ("body", "samples", "frames missing", "dropouts", "untracked", "tracked %",
                  "mean err mm"):
            b.add_column(c, justify="left" if c == "body" else "right")
        for x in info["bodies"]:
            b.add_row(escape(x["body"]), str(x["samples"]), str(x["frames_missing"]),
                      str(x["dropouts"]), str(x["untracked"]),
                      _f(100 * x["tracked_fraction"], ".1f"), _f(x["mean_error_mm"], ".3f"))
        console.print(b)
    if info["sweep"]:
        s = info["sweep"]
        console.print(f"sweep states: {s['states']} ({s['distinct']} distinct): "
                      f"{s['settled']} settled, {s['retried']} retried, {s['bad']} bad, "
                      f"{s['timeout']} timeout")
    for name, data in info["metadata"].items():
        m = Table(title=escape(f"metadata '{name}'"), show_header=False)
        m.add_column("key")
        m.add_column("value", overflow="fold")
        for k, v in data.items():
            m.add_row(escape(k), escape(v))
        console.print(m)
    if info["attachments"]:
        console.print("attachments: " + ", ".join(f"{k} ({v} bytes)"
                                                   for k, v in info["attachments"].items()))


def register(app: typer.Typer) -> None:
    @app.command("info")
    def info(
        recording: Annotated[Path, typer.Argument(
            help="Recording (.mcap) to describe; a file cut off by a crash is read up to "
            "its last flush.", show_default=False)],
        json_out: JsonOpt = False,
    ) -> None:
        """Topics, counts, rates, gaps, dropouts, metadata and sweep states of a recording."""
        from hsa_cli.recording import read_recording

        data = recording_info(read_recording(recording))
        if json_out:
            print_json(data)
        else:
            _render(data)
