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

import typer
from rich.markup import escape
from rich.table import Table

from hsa_cli.cli.common import JsonOpt, console, print_json
from hsa_cli.recording_summary import recording_info


def _f(v: float, fmt: str) -> str:
    return "-" if v is None or not math.isfinite(v) else format(v, fmt)


def _render(info: dict[str, Any]) -> None:
    from datetime import UTC, datetime

    head = (
        f"[bold]{escape(info['file'])}[/] ({info['size_bytes']:,} bytes, format "
        f"{info['recording_format'] or 'not hsa'})"
    )
    console.print(head)
    if info["finished"]:
        crc = {"ok": "data-section CRC ok", "absent": "no data-section CRC"}.get(
            info["data_crc"], ""
        )
        console.print(f"finished file (footer present; {crc})")
    else:
        r = info["recovered"]
        console.print(
            f"[yellow]not finished[/]: {r['reason']}; recovered {r['messages']} "
            f"messages in {r['chunks']} chunks ({r['bytes_used']:,} of "
            f"{r['bytes_total']:,} bytes)"
            + (f", {r['chunks_skipped']} corrupt chunks skipped" if r["chunks_skipped"] else "")
            + "; `hsa recover` rewrites it whole"
        )
    if math.isfinite(info["start_s"]):
        start = datetime.fromtimestamp(info["start_s"], UTC).isoformat(timespec="milliseconds")
        console.print(
            f"start {start}, duration {info['duration_s']:.3f} s, {info['messages']:,} messages"
        )
    t = Table(title="topics")
    t.add_column("topic", overflow="fold", ratio=3)
    t.add_column("schema", overflow="fold", ratio=2)
    for c in ("count", "Hz", "max dt s", "gaps"):
        t.add_column(c, justify="right", no_wrap=True)
    for x in info["topics"]:
        gaps = str(x["gaps"]) + (f" ({x['gap_s']:.2f} s)" if x["gaps"] else "")
        schema = x["schema"] + (
            f" ({x['encoding'] or 'no encoding'}: foreign)" if x["foreign"] else ""
        )
        t.add_row(
            escape(x["topic"]),
            escape(schema),
            str(x["count"]),
            _f(x["rate_hz"], ".1f"),
            _f(x["max_dt_s"], ".4f"),
            gaps,
        )
    console.print(t)
    foreign = [x for x in info["topics"] if x["foreign"]]
    if foreign:
        console.print(
            "foreign topics (not JSON; listed, not decoded): "
            + ", ".join(escape(f"{x['topic']} ({x['encoding'] or 'no encoding'})") for x in foreign)
        )
    if info["bodies"]:
        b = Table(title="rigid bodies")
        for c in (
            "body",
            "samples",
            "frames missing",
            "dropouts",
            "untracked",
            "tracked %",
            "mean err mm",
        ):
            b.add_column(c, justify="left" if c == "body" else "right")
        for x in info["bodies"]:
            b.add_row(
                escape(x["body"]),
                str(x["samples"]),
                str(x["frames_missing"]),
                str(x["dropouts"]),
                str(x["untracked"]),
                _f(100 * x["tracked_fraction"], ".1f"),
                _f(x["mean_error_mm"], ".3f"),
            )
        console.print(b)
    if info["sweep"]:
        s = info["sweep"]
        console.print(
            f"sweep states: {s['states']} ({s['distinct']} distinct): "
            f"{s['settled']} settled, {s['retried']} retried, {s['bad']} bad, "
            f"{s['timeout']} timeout"
            + (
                f"; plan {s['plan']['name']}"
                + (f" ({s['plan']['states']} states)" if s["plan"]["states"] is not None else "")
                if s["plan"]
                else ""
            )
            + (
                "; settled by " + ", ".join(f"{m} {n}" for m, n in s["settle_methods"].items())
                if s["settle_methods"]
                else ""
            ),
            highlight=False,
        )
    for name, data in info["metadata"].items():
        m = Table(title=escape(f"metadata '{name}'"), show_header=False)
        m.add_column("key")
        m.add_column("value", overflow="fold")
        for k, v in data.items():
            m.add_row(escape(k), escape(v))
        console.print(m)
    if info["attachments"]:
        console.print(
            "attachments: " + ", ".join(f"{k} ({v} bytes)" for k, v in info["attachments"].items())
        )


def register(app: typer.Typer) -> None:
    @app.command("info")
    def info(
        recording: Annotated[
            Path,
            typer.Argument(
                help="Recording (.mcap) to describe; a file cut off by a crash is read up to "
                "its last flush.",
                show_default=False,
            ),
        ],
        json_out: JsonOpt = False,
    ) -> None:
        """Topics, counts, rates, gaps, dropouts, metadata and sweep states of a recording."""
        from hsa_cli.recording import read_recording

        data = recording_info(read_recording(recording))
        if json_out:
            print_json(data)
        else:
            _render(data)
