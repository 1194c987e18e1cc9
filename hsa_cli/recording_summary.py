"""What is in a recording and how healthy it is (`hsa info`), as one JSON-ready dict:
topics with counts, rates and gaps (an interval over GAP_FACTOR x the topic's median
interval), mocap dropouts (missing Motive frame numbers, untracked samples), sweep states,
whether the file was finished or recovered, its data-section CRC, metadata and
attachments. Topics that are not JSON are listed as foreign and not decoded."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:
    from hsa_cli.recording import Recording

GAP_FACTOR = 3.0  # an interval this many times the median interval counts as a gap


def topic_stats(time_s: np.ndarray) -> dict[str, Any]:
    """Rate (Hz), median/max interval (s) and gaps of one topic's log times (n,)."""
    n = int(time_s.shape[0])
    out: dict[str, Any] = {
        "count": n,
        "rate_hz": math.nan,
        "median_dt_s": math.nan,
        "max_dt_s": math.nan,
        "gaps": 0,
        "gap_s": 0.0,
    }
    if n < 2:
        return out
    dt = np.diff(time_s)
    span = float(time_s[-1] - time_s[0])
    med = float(np.median(dt))
    out.update(
        rate_hz=(n - 1) / span if span > 0 else math.inf, median_dt_s=med, max_dt_s=float(dt.max())
    )
    if med > 0:
        big = dt > GAP_FACTOR * med
        out.update(gaps=int(big.sum()), gap_s=float(dt[big].sum()))
    return out


def _plan_of(meta: dict[str, Any]) -> dict[str, Any] | None:
    """The sweep plan a recording says it ran (metadata ``sweep_plan``: name, states), or
    None (a sweep from before plans, or not a sweep)."""
    try:
        plan = json.loads(meta.get("sweep_plan", "null"))
    except (TypeError, ValueError):
        return None
    if not isinstance(plan, dict) or not isinstance(plan.get("name"), str):
        return None
    n, indices = plan.get("states"), plan.get("indices")
    if isinstance(indices, list):
        n = len(indices)
    return {
        "name": plan["name"][:40],
        "states": n if isinstance(n, int) and not isinstance(n, bool) else None,
    }


def recording_info(rec: Recording) -> dict[str, Any]:
    """Everything ``hsa info`` shows, as one JSON-ready dict."""
    from hsa_cli.recording.layouts import SWEEP_STATE_TOPIC, pose_topic, tracking_topic

    t0, t1 = rec.time_range_s
    topics = []
    for ti in rec.topics():
        topics.append(
            {
                "topic": ti.topic,
                "schema": ti.schema_name,
                "encoding": ti.message_encoding,
                "foreign": ti.foreign,
                **topic_stats(ti.time_s),
            }
        )
    foreign = rec.foreign_topics()
    bodies = []
    for name in rec.bodies():
        if pose_topic(name) in foreign or tracking_topic(name) in foreign:
            continue  # listed with the topics; its samples are not hsa's to count
        p = rec.pose(name)
        fn = p.frame_number[p.frame_number >= 0]
        d = np.diff(fn) if fn.size > 1 else np.zeros(0, np.int64)
        bodies.append(
            {
                "body": name,
                "samples": len(p),
                "frames_missing": int(np.sum(d[d > 1] - 1)),
                "dropouts": int(np.sum(d > 1)),
                "untracked": int(np.sum(~p.tracking_valid)),
                "tracked_fraction": float(np.mean(p.tracking_valid)) if len(p) else math.nan,
                "mean_error_mm": float(np.nanmean(p.mean_error_m) * 1000)
                if len(p) and np.any(np.isfinite(p.mean_error_m))
                else math.nan,
            }
        )
    states = rec.sweep_states if SWEEP_STATE_TOPIC not in foreign else []
    sweep = None
    if states:
        status = [s.get("status") for s in states]
        sweep = {
            "states": len(states),
            "distinct": len({s.get("index") for s in states}),
            "settled": status.count("settled"),
            "timeout": status.count("timeout"),
            "bad": status.count("bad"),
            "retried": sum(1 for s in states if int(s.get("attempts", 1) or 1) > 1),
            # how each state was decided (--settle): the model's estimate, wait, fallback
            "settle_methods": {
                m: n
                for m in ("model", "fallback", "wait")
                if (n := sum(1 for s in states if s.get("settle_method") == m))
            },
            "plan": _plan_of(rec.metadata),
        }
    r = rec.recovered
    return {
        "file": str(rec.path),
        "size_bytes": Path(rec.path).stat().st_size,
        "recording_format": rec.metadata.get("recording_format"),
        "finished": r is None,
        "data_crc": rec.data_crc,
        "recovered": None
        if r is None
        else {
            "bytes_total": r.bytes_total,
            "bytes_used": r.bytes_used,
            "chunks": r.chunks,
            "chunks_skipped": r.chunks_skipped,
            "messages": r.messages,
            "last_time_s": r.last_time_s,
            "reason": r.reason,
        },
        "start_s": t0,
        "end_s": t1,
        "duration_s": t1 - t0 if math.isfinite(t0) else math.nan,
        "messages": rec.message_count,
        "topics": topics,
        "bodies": bodies,
        "sweep": sweep,
        "metadata": rec.metadata_records,
        "attachments": {k: len(v) for k, v in rec.attachments.items()},
    }
