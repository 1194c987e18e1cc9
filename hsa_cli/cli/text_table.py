"""Box-drawn text tables for the commands that must start fast (`hsa predict`).

`hsa predict` is the command scripts call once per sample, so its start-up is a target
(issue 16: within 1.5x of ``python -c "import numpy"``). Importing rich's table and console
and rendering the first table costs ~55 ms, about 0.3x of that baseline on the 2-core build
machine (bench/bench_startup.py), more than the rest of the command. This module draws the
same table as rich's default ``Table`` (the HEAVY_HEAD box, one space of padding, the title
centred above; tests/cli/test_text_table.py compares the two character for character) from
the standard library alone.

One difference, on purpose: a table wider than the terminal is printed whole (the terminal
wraps its lines) instead of squeezed, because rich squeezes by cutting cells, and a cut
number (``180.…``) is a wrong number. Styling: the title in italics and the header in bold
when stdout is a terminal that takes colour (not NO_COLOR, not TERM=dumb), as rich does; an
output that cannot encode the box characters gets rich's ASCII box.
"""

from __future__ import annotations

import os
import sys
from collections.abc import Sequence
from typing import IO

# rich's box.HEAVY_HEAD and box.ASCII: rows are top, head, head/body rule, body, bottom;
# columns are left edge, fill, divider, right edge.
_UNICODE_BOX = ("┏━┳┓", "┃ ┃┃", "┡━╇┩", "│ ││", "└─┴┘")
_ASCII_BOX = ("+--+", "| ||", "|-+|", "| ||", "+--+")


def _unicode_ok(stream: IO[str]) -> bool:
    # rich's rule: a stream with no encoding (StringIO) is taken as UTF-8
    encoding = getattr(stream, "encoding", None) or "utf-8"
    return encoding.lower().replace("-", "").startswith("utf")


def _styled(stream: IO[str]) -> bool:
    if os.environ.get("NO_COLOR") or os.environ.get("TERM") == "dumb":
        return False
    isatty = getattr(stream, "isatty", None)
    return bool(isatty and isatty())


def _centred(text: str, width: int) -> str:
    left = (width - len(text)) // 2
    return " " * left + text + " " * (width - len(text) - left)


def _title_lines(title: str, width: int) -> list[str]:
    """The title wrapped at spaces to the table's width (a longer word stays whole)."""
    lines: list[str] = []
    line = ""
    for word in title.split():
        if line and len(line) + 1 + len(word) > width:
            lines.append(line)
            line = word
        else:
            line = f"{line} {word}" if line else word
    lines.append(line)
    return [_centred(x, width) if len(x) < width else x for x in lines]


def table_text(
    columns: Sequence[tuple[str, str]],
    rows: Sequence[Sequence[str]],
    *,
    title: str | None = None,
    unicode: bool = True,
    styled: bool = False,
) -> str:
    """The table as text: ``columns`` are ``(header, justify)`` with justify ``"left"`` or
    ``"right"``; ``rows`` are lists of cell strings, one per column. Lines end without a
    newline after the last one."""
    if any(len(r) != len(columns) for r in rows):
        raise ValueError("every row needs one cell per column")
    top, head, rule, body, bottom = _UNICODE_BOX if unicode else _ASCII_BOX
    widths = [max([len(h), *(len(r[i]) for r in rows)]) for i, (h, _) in enumerate(columns)]
    justify = [j for _, j in columns]

    def cells(values: Sequence[str], edge: str, bold: bool) -> str:
        parts = []
        for v, w, j in zip(values, widths, justify, strict=True):
            v = v.rjust(w) if j == "right" else v.ljust(w)
            parts.append(f" \x1b[1m{v}\x1b[0m " if bold else f" {v} ")
        return edge[0] + edge[2].join(parts) + edge[3]

    def line(edge: str) -> str:
        return edge[0] + edge[2].join(edge[1] * (w + 2) for w in widths) + edge[3]

    out: list[str] = []
    if title:
        width = sum(widths) + 3 * len(widths) + 1
        out += [f"\x1b[3m{t}\x1b[0m" if styled else t for t in _title_lines(title, width)]
    out.append(line(top))
    out.append(cells([h for h, _ in columns], head, styled))
    out.append(line(rule))
    out += [cells(r, body, False) for r in rows]
    out.append(line(bottom))
    return "\n".join(out)


def print_table(
    columns: Sequence[tuple[str, str]],
    rows: Sequence[Sequence[str]],
    *,
    title: str | None = None,
    stream: IO[str] | None = None,
) -> None:
    """Write :func:`table_text` to ``stream`` (stdout), boxed and styled as it allows."""
    stream = stream or sys.stdout
    text = table_text(
        columns, rows, title=title, unicode=_unicode_ok(stream), styled=_styled(stream)
    )
    stream.write(text + "\n")
    stream.flush()
