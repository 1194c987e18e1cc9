"""OptiTrack Motive's CSV export (Format Version 1.2x) as rigid-body arrays, and as a recording.

The file Motive writes (File > Export Tracking Data > CSV, header enabled):

    line 1   Format Version,1.23,Take Name,T,Capture Frame Rate,120.000000,Export Frame
             Rate,120.000000,Capture Start Time,2026-12-17 02.41.07.512 PM,...,Total
             Exported Frames,N,Rotation Type,Quaternion,Length Units,Meters,Coordinate
             Space,Global                (key, value pairs; keys vary a little by version)
    line 2   (blank)
    then     ,Type,Rigid Body,...,Marker,...     what each column belongs to
             ,Name,base,...                      the asset's name
             ,ID,1,...                           its id (Motive 2.x and later)
             ,Parent,...                         (Motive 3, format 1.24+; optional)
             ,,Rotation,...,Position,...,Mean Marker Error,...   the quantity
             Frame,Time (Seconds),X,Y,Z,W,X,Y,Z,,...             its component
    data     0,0.000000,-0.0012,...              one row per exported frame

Only rigid bodies are read: per body the quaternion (Rotation X Y Z W), the position
(Position X Y Z) and, when exported, the Mean Marker Error; every other column (markers,
rigid-body markers, marker quality, bones, a TimeCode column) is counted and left out. An
occluded body has all its cells empty in that row: it becomes an untracked sample (NaN
pose, ``tracked`` False), the way the recorder writes a body Motive lost.
Lengths are converted from the file's Length Units to metres.

Everything is bounded before it is believed: the file's size (``MAX_FILE_BYTES``), each
line's length (``MAX_LINE_BYTES``), the number of columns and heading rows; numbers must be
finite decimals within physical ranges; every error is one line naming the file, the line
and the column. Reading is in blocks, keeping only the rigid-body cells, so memory is the
arrays returned.

Time base: Motive writes the Capture Start Time as local wall-clock time without a zone.
:func:`start_epoch_s` turns it into epoch seconds with a given UTC offset (default: this
computer's local zone at that date), or takes an explicit start; each sample's log time is
start + Time (Seconds). :func:`write_motive_recording` writes the recording.
"""

from __future__ import annotations

import contextlib
import csv
import math
import operator
import os
import re
from collections.abc import Sequence
from dataclasses import dataclass, field
from datetime import UTC, datetime, timedelta, timezone, tzinfo
from pathlib import Path
from typing import Any

import numpy as np

from hsa_cli.errors import InputError, RecordingError
from hsa_cli.files import atomic_write
from hsa_cli.inputs import BoundedLines, field_limit, open_input, shown_cell
from hsa_cli.mocap import BodyPose, MocapFrame
from hsa_cli.recording.arrays import ServoArrays
from hsa_cli.recording.writer import RecordingWriter

# Bounds of an accepted file (docs/motive.md, "Limits").
MAX_FILE_BYTES = 4 << 30  # 4 GiB: a 2 h take at 240 Hz with 2 bodies and 40 markers is ~2 GB
MAX_LINE_BYTES = 1 << 20  # a row of 2000 markers is ~100 KiB
MAX_COLUMNS = 65_536
MAX_HEADING_ROWS = 12  # Type, Name, ID, Parent, component, Frame (+ room for a few more)
MAX_BODIES = 256
MAX_NAME_CHARS = 128
MAX_POSITION_M = 100.0  # |x|, |y|, |z| <= 100 m: no capture volume is larger
MAX_TIME_S = 1e7  # Time (Seconds) < 1e7 s (115 days)
MAX_FRAME = 2**53
QUAT_NORM_TOL = 1e-3  # |norm - 1| <= 1e-3 is normalised; beyond it is refused
_BLOCK_ROWS = 8192  # rows converted at a time ...
_BLOCK_CHARS = 8 << 20  # ... or fewer, when their kept cells hold this much text

# Length Units as Motive names them (its export dialog offers these three) -> metres.
MOTIVE_SOURCE = "motive csv import"  # the recording's metadata source (hsa merge reads it)
LENGTH_UNITS_M = {"meters": 1.0, "centimeters": 0.01, "millimeters": 0.001}
SUPPORTED_FORMATS = "1.2x (Motive 2.0 and later)"
FIRST_KEY = "Format Version"
RIGID_BODY = "Rigid Body"
_LABELS = ("Type", "Name", "ID", "Parent")
_COMPONENTS = {
    ("Rotation", "X"): 0,
    ("Rotation", "Y"): 1,
    ("Rotation", "Z"): 2,
    ("Rotation", "W"): 3,
    ("Position", "X"): 4,
    ("Position", "Y"): 5,
    ("Position", "Z"): 6,
    ("Mean Marker Error", ""): 7,
}
_COMPONENT_NAMES = [
    "Rotation X",
    "Rotation Y",
    "Rotation Z",
    "Rotation W",
    "Position X",
    "Position Y",
    "Position Z",
    "Mean Marker Error",
]
_NUMBER = re.compile(r"[-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?")
_NUMBER_CHARS = re.compile(r"[0-9.eE+\-]*")  # what a column of decimal numbers is made of
_BAD_NAME = re.compile(r"[/\x00-\x1f\x7f]")
# Capture Start Time: "2026-12-17 02.41.07.512 PM" (Motive 2.x/3.x); also "P.M.", ":"
# separators, no milliseconds, or a 24-hour clock without AM/PM
_START = re.compile(
    r"(\d{4})-(\d{2})-(\d{2})[ T](\d{1,2})[.:](\d{2})[.:](\d{2})(?:\.(\d{1,6}))?"
    r"(?:\s*([AaPp])\.?\s*[Mm]\.?)?"
)


@dataclass(frozen=True)
class MotiveBody:
    """One rigid body of a take: N samples, metres, quaternions x y z w (unit), Motive's
    world frame. Untracked samples (occluded: empty cells) have NaN pose and tracked False;
    mean_error_m is NaN where not exported or untracked."""

    name: str
    body_id: int
    position_m: np.ndarray  # (N, 3)
    quat_xyzw: np.ndarray  # (N, 4)
    mean_error_m: np.ndarray  # (N,)
    tracked: np.ndarray  # (N,) bool


@dataclass(frozen=True)
class MotiveTake:
    """A parsed Motive CSV export."""

    path: Path
    header: dict[str, str]  # the first line's key -> value pairs, as written
    format_version: str
    take_name: str
    length_units: str
    capture_start: str | None  # the Capture Start Time as written (local time, no zone)
    frame: np.ndarray  # (N,) int64, Motive's frame index
    time_s: np.ndarray  # (N,) float64, Time (Seconds) since the take's first frame
    bodies: dict[str, MotiveBody]  # in file order
    ignored: dict[str, int] = field(default_factory=dict)  # column Type -> columns left out

    @property
    def exported_frames(self) -> int | None:
        """The header's Total Exported Frames (None when absent or not an integer): fewer
        rows than that means a file cut short (a copy that did not finish)."""
        raw = self.header.get("Total Exported Frames", "").strip()
        return int(raw) if re.fullmatch(r"\d{1,15}", raw) else None

    def __len__(self) -> int:
        return len(self.time_s)


# ---------------------------------------------------------------------------------------
# Reading


def is_motive_csv(path: str | Path, expected: str = "a CSV file") -> bool:
    """Whether the file's first line is a Motive CSV header (starts with Format Version).
    Reads at most one bounded line; a missing or unreadable file raises RecordingError
    (naming what was ``expected``)."""
    with open_input(path, expected) as raw:
        first = raw.readline(4096)
    text = first.decode("utf-8-sig", errors="replace").lstrip().lstrip('"')
    return text.startswith(FIRST_KEY + ",") or text.startswith(FIRST_KEY + '",')


def _header(p: Path, cells: list[str]) -> dict[str, str]:
    cells = [c.strip() for c in cells]
    while cells and not cells[-1]:
        cells.pop()
    if not cells or cells[0] != FIRST_KEY:
        raise RecordingError(
            f"{p}: line 1 does not start with {FIRST_KEY!r} (expected a Motive CSV export "
            "with its header enabled)"
        )
    out: dict[str, str] = {}
    for i in range(0, len(cells), 2):
        key, value = cells[i], (cells[i + 1] if i + 1 < len(cells) else "")
        if key:
            out.setdefault(key, value)
    return out


def _check_settings(p: Path, header: dict[str, str]) -> tuple[str, float]:
    version = header.get(FIRST_KEY, "")
    if not re.fullmatch(r"1\.2\d?", version):
        raise RecordingError(
            f"{p}: line 1: Format Version {version!r} is not supported "
            f"(expected {SUPPORTED_FORMATS}; export again from Motive 2 or 3)"
        )
    rot = header.get("Rotation Type")
    if rot is None or rot.strip().lower() != "quaternion":
        raise RecordingError(
            f"{p}: line 1: Rotation Type is {rot!r} (expected Quaternion: export again "
            "with Rotation Type = Quaternion)"
        )
    units = header.get("Length Units")
    scale = LENGTH_UNITS_M.get((units or "").strip().lower())
    if scale is None:
        raise RecordingError(
            f"{p}: line 1: Length Units is {units!r} (expected Meters, Centimeters or Millimeters)"
        )
    space = header.get("Coordinate Space")
    if space is not None and space.strip().lower() != "global":
        raise RecordingError(
            f"{p}: line 1: Coordinate Space is {space!r} (expected Global: export again "
            "with Coordinate Space = Global)"
        )
    return units or "", scale


@dataclass
class _Columns:
    """Where each rigid body's eight quantities are (-1 = absent)."""

    order: list[tuple[str, str]] = field(default_factory=list)  # (name, id) in file order
    where: dict[tuple[str, str], list[int]] = field(default_factory=dict)
    ignored: dict[str, int] = field(default_factory=dict)


def _headings(p: Path, reader: Any) -> tuple[_Columns, int]:
    """The heading rows up to and including the Frame row -> columns; returns them and the
    number of cells a data row has."""
    rows: dict[str, list[str]] = {}
    comp: list[str] | None = None
    seen = 0
    for r in reader:
        if not "".join(r).strip():
            continue
        seen += 1
        if seen > MAX_HEADING_ROWS:
            raise RecordingError(
                f"{p}: line {reader.line_num}: no 'Frame,Time (Seconds),...' row within "
                f"{MAX_HEADING_ROWS} rows after the header (expected Motive's "
                "Type/Name/ID rows, the Rotation/Position row and the Frame row)"
            )
        if len(r) > MAX_COLUMNS:
            raise RecordingError(
                f"{p}: line {reader.line_num} has {len(r):,} cells "
                f"(expected at most {MAX_COLUMNS:,})"
            )
        cells = [c.strip() for c in r]
        first = cells[0]
        second = cells[1] if len(cells) > 1 else ""
        if first == "Frame":
            axis = cells
            break
        label = first or second
        if label in _LABELS and (not first or not second):
            rows[label] = cells
        elif not first and not second:
            comp = cells
        elif first and any(ch.isdigit() for ch in first[:1]):
            raise RecordingError(
                f"{p}: line {reader.line_num}: a data row before the "
                "'Frame,Time (Seconds),...' row (expected Motive's heading rows first)"
            )
        # any other labelled row (a later Motive's extra heading) is left alone
    else:
        raise RecordingError(
            f"{p}: no 'Frame,Time (Seconds),...' row (expected Motive's heading rows "
            "after the header line)"
        )
    line = reader.line_num
    if len(axis) < 2 or axis[1] != "Time (Seconds)":
        raise RecordingError(
            f"{p}: line {line}: the Frame row's second cell is "
            f"{shown_cell(axis[1] if len(axis) > 1 else '')} (expected 'Time (Seconds)')"
        )
    for need in ("Type", "Name"):
        if need not in rows:
            raise RecordingError(
                f"{p}: no {need} row before line {line} (expected Motive's ,{need},... heading row)"
            )
    if comp is None:
        raise RecordingError(
            f"{p}: no Rotation/Position row before line {line} (expected the row "
            "',,Rotation,Rotation,...,Position,...')"
        )
    ncols = len(axis)
    while (
        ncols > 2
        and not axis[ncols - 1]
        and all(len(v) < ncols or not v[ncols - 1] for v in (*rows.values(), comp))
    ):
        ncols -= 1  # trailing empty cells of the heading rows (a trailing comma)

    def cell(row: list[str] | None, i: int) -> str:
        return row[i] if row is not None and i < len(row) else ""

    cols = _Columns()
    for i in range(2, ncols):
        kind = cell(rows["Type"], i)
        if kind != RIGID_BODY:
            if kind:
                cols.ignored[kind] = cols.ignored.get(kind, 0) + 1
            elif cell(axis, i):
                cols.ignored[cell(axis, i)] = cols.ignored.get(cell(axis, i), 0) + 1
            continue
        key = (cell(rows["Name"], i), cell(rows.get("ID"), i))
        if not key[0]:
            raise RecordingError(
                f"{p}: column {i + 1}: a Rigid Body column without a name (expected the "
                "body's name in the Name row)"
            )
        slot = _COMPONENTS.get((cell(comp, i), cell(axis, i)))
        if slot is None:
            q = f"{cell(comp, i)} {cell(axis, i)}".strip()
            if cell(comp, i) == "Rotation":
                raise RecordingError(
                    f"{p}: column {i + 1}: rigid body {key[0]!r} has rotation component "
                    f"{q!r} (expected Quaternion X Y Z W: export again with Rotation "
                    "Type = Quaternion)"
                )
            cols.ignored[f"{RIGID_BODY} {q}"] = cols.ignored.get(f"{RIGID_BODY} {q}", 0) + 1
            continue
        if key not in cols.where:
            if len(cols.order) >= MAX_BODIES:
                raise RecordingError(
                    f"{p}: more than {MAX_BODIES} rigid bodies (expected at most {MAX_BODIES})"
                )
            cols.order.append(key)
            cols.where[key] = [-1] * 8
        if cols.where[key][slot] >= 0:
            raise RecordingError(
                f"{p}: column {i + 1}: rigid body {key[0]!r} has "
                f"{_COMPONENT_NAMES[slot]} twice (columns {cols.where[key][slot] + 1} "
                f"and {i + 1})"
            )
        cols.where[key][slot] = i
    names = [n for n, _ in cols.order]
    for name, _ in cols.order:
        if names.count(name) > 1:
            raise RecordingError(
                f"{p}: two rigid bodies are named {name!r} (expected unique names; rename "
                "one in Motive)"
            )
    for key in cols.order:
        missing = [_COMPONENT_NAMES[k] for k in range(7) if cols.where[key][k] < 0]
        if missing == ["Rotation W"]:  # three rotation columns: Euler angles
            raise RecordingError(
                f"{p}: rigid body {key[0]!r} has Rotation X Y Z but no W (Euler angles; "
                "expected a quaternion: export again with Rotation Type = Quaternion)"
            )
        if missing:
            raise RecordingError(
                f"{p}: rigid body {key[0]!r} has no {', '.join(missing)} column(s) "
                "(expected Rotation X Y Z W and Position X Y Z)"
            )
    if not cols.order:
        kinds = ", ".join(sorted(cols.ignored)) or "none"
        raise RecordingError(
            f"{p}: no rigid bodies in the file (columns: {kinds}; expected an export with "
            "Rigid Bodies enabled)"
        )
    return cols, ncols


def _walk(
    p: Path, what: str, col: int, cells: Sequence[str], lines: np.ndarray, empty_ok: bool
) -> np.ndarray:
    """The slow path of ``_convert``: cell by cell, naming the first bad one."""
    vals = np.full(len(cells), np.nan)
    for k, c in enumerate(cells):
        c = c.strip()
        if not c:
            continue
        if not _NUMBER.fullmatch(c):
            raise RecordingError(
                f"{p}: line {lines[k]}, column {col + 1} ({what}): {shown_cell(cells[k])} "
                "is not a number (expected a finite decimal number"
                + (", or an empty cell" if empty_ok else "")
                + ")"
            )
        vals[k] = float(c)
    return vals


def _convert(
    p: Path, what: str, col: int, cells: Sequence[str], lines: np.ndarray, empty_ok: bool
) -> np.ndarray:
    """One column of one block -> float64 (NaN where empty and ``empty_ok``). The fast
    path: every cell made of digits, sign, point and exponent only (one regex over the
    joined cells) and accepted by ``float``, so a NaN can only come from an empty cell and
    an infinity only from an overflow; otherwise ``_walk`` names the first bad cell."""
    try:
        if not _NUMBER_CHARS.fullmatch("".join(cells)):
            raise ValueError
        vals = np.fromiter(map(float, [c or "nan" for c in cells]), np.float64, len(cells))
    except ValueError:
        vals = _walk(p, what, col, cells, lines, empty_ok)
    empty = np.isnan(vals)
    if not empty_ok and empty.any():
        k = int(np.flatnonzero(empty)[0])
        raise RecordingError(
            f"{p}: line {lines[k]}, column {col + 1} ({what}): the cell is empty "
            "(expected a finite decimal number)"
        )
    inf = np.flatnonzero(np.isinf(vals))
    if inf.size:
        k = int(inf[0])
        raise RecordingError(
            f"{p}: line {lines[k]}, column {col + 1} ({what}): {shown_cell(cells[k])} is not "
            "a finite number (expected a finite decimal number)"
        )
    return vals


def _out_of_range(
    p: Path, what: str, col: int, vals: np.ndarray, lines: np.ndarray, bad: np.ndarray, exp: str
) -> None:
    if bad.any():
        k = int(np.flatnonzero(bad)[0])
        raise RecordingError(
            f"{p}: line {lines[k]}, column {col + 1} ({what}): {vals[k]:.12g} is out of "
            f"range (expected {exp})"
        )


def read_motive_csv(path: str | Path, *, max_bytes: int = MAX_FILE_BYTES) -> MotiveTake:
    """Parse a Motive CSV export (rigid bodies, quaternion rotation) into a MotiveTake.

    Raises RecordingError (exit 2) with one line naming the file, line and column for a
    file that is not such an export, is too big, or holds a cell that is not what Motive
    writes (non-numbers, ``nan``/``inf``, positions beyond 100 m, a partly empty body,
    a quaternion far from unit norm, times running backwards)."""
    p = Path(path)
    with open_input(p, "a Motive CSV export") as raw:
        size = os.fstat(raw.fileno()).st_size
        if size > max_bytes:
            raise RecordingError(
                f"{p}: {size:,} bytes is more than the {max_bytes:,} a Motive CSV may have "
                "here (export a shorter frame range, or fewer columns: markers off)"
            )
        # UTF-8, or Windows-1252 as Motive on Windows may write a take name
        lines_in = BoundedLines(
            raw,
            p,
            max_line_bytes=MAX_LINE_BYTES,
            expected="a Motive CSV export",
            fallback="cp1252",
        )
        with field_limit(MAX_LINE_BYTES):
            reader = csv.reader(lines_in)
            try:
                return _parse(p, reader)
            except csv.Error as exc:
                why = str(exc)
                if "new-line character seen in unquoted field" in why:
                    # the csv module's advice (universal-newline mode) is about Python
                    why = "a carriage return (CR) inside a cell that is not quoted"
                raise RecordingError(
                    f"{p}: line {lines_in.n}: {why} (expected a Motive CSV export: one row "
                    "per line, lines ending in CRLF or LF)"
                ) from None


def _parse(p: Path, reader: Any) -> MotiveTake:
    first = next(reader, None)
    if first is None or not "".join(first).strip():
        raise RecordingError(f"{p}: empty file (expected a Motive CSV export)")
    header = _header(p, first)
    units, scale = _check_settings(p, header)
    cols, ncols = _headings(p, reader)
    keys = cols.order
    # the cells read per row: frame, time, then each body's eight (absent ones skipped)
    wanted = [0, 1] + [i for k in keys for i in cols.where[k] if i >= 0]
    parts: list[list[np.ndarray]] = [[] for _ in wanted]
    line_parts: list[np.ndarray] = []
    rows: list[tuple[str, ...]] = []  # only the wanted cells of a row are kept
    lines: list[int] = []
    kept = 0  # characters held in ``rows``
    names = ["Frame", "Time (Seconds)"] + [
        f"{k[0]} {_COMPONENT_NAMES[s]}" for k in keys for s in range(8) if cols.where[k][s] >= 0
    ]

    pick = operator.itemgetter(*wanted)

    def convert() -> None:
        ln = np.array(lines, np.int64)
        for j, cells in enumerate(zip(*rows, strict=True)):
            parts[j].append(_convert(p, names[j], wanted[j], cells, ln, j >= 2))
        line_parts.append(ln)
        rows.clear()
        lines.clear()

    for r in reader:
        n = len(r)
        if n != ncols:
            if not "".join(r).strip():
                continue  # a blank line (the end of the file)
            if n < ncols or any(c.strip() for c in r[ncols:]):
                raise RecordingError(
                    f"{p}: line {reader.line_num} has {n} cells, expected {ncols} "
                    "(one per heading column)"
                )
        kept_row = pick(r)
        rows.append(kept_row)
        lines.append(reader.line_num)
        kept += sum(map(len, kept_row))
        if len(rows) >= _BLOCK_ROWS or kept >= _BLOCK_CHARS:
            convert()
            kept = 0
    if rows:
        convert()
    if not line_parts:
        raise RecordingError(f"{p}: no data rows after the heading rows (an empty take)")
    data: list[np.ndarray] = []
    for v in parts:  # each column's blocks freed once joined (not two copies of the take)
        data.append(np.concatenate(v))
        v.clear()
    ln = np.concatenate(line_parts)
    line_parts.clear()
    frame_f, t = data[0], data[1]
    _out_of_range(
        p,
        "Frame",
        0,
        frame_f,
        ln,
        (frame_f != np.round(frame_f)) | (frame_f < 0) | (frame_f >= MAX_FRAME),
        "a frame index, an integer >= 0",
    )
    _out_of_range(
        p,
        "Time (Seconds)",
        1,
        t,
        ln,
        (t < 0) | (t >= MAX_TIME_S),
        f"seconds since the take's first frame, 0 to {MAX_TIME_S:g}",
    )
    back = np.flatnonzero(np.diff(t) < 0)
    if back.size:
        k = int(back[0]) + 1
        raise RecordingError(
            f"{p}: line {ln[k]}, column 2 (Time (Seconds)): {t[k]:g} is earlier than the "
            f"row before ({t[k - 1]:g}); expected non-decreasing times"
        )
    bodies: dict[str, MotiveBody] = {}
    j = 2
    used_ids: set[int] = set()
    for order, key in enumerate(keys):
        name, raw_id = key
        slots = cols.where[key]
        block = np.full((len(t), 8), np.nan)
        colno = [-1] * 8
        for s in range(8):
            if slots[s] >= 0:
                block[:, s] = data[j]
                colno[s] = slots[s]
                j += 1
        pose = block[:, :7]
        nan = np.isnan(pose)
        part = nan.any(1) & ~nan.all(1)
        if part.any():
            k = int(np.flatnonzero(part)[0])
            missing = [_COMPONENT_NAMES[s] for s in range(7) if nan[k, s]]
            raise RecordingError(
                f"{p}: line {ln[k]}: rigid body {name!r} has empty {', '.join(missing)} "
                "but not all of its cells (expected seven numbers, or all empty when "
                "Motive lost the body)"
            )
        tracked = ~nan.all(1)
        pos_m = pose[:, 4:7] * scale
        for a in range(3):
            _out_of_range(
                p,
                f"{name} {_COMPONENT_NAMES[4 + a]}",
                colno[4 + a],
                pose[:, 4 + a],
                ln,
                np.abs(pos_m[:, a]) > MAX_POSITION_M,
                f"a position within {MAX_POSITION_M:g} m of the origin, in {units}",
            )
        q = pose[:, :4].copy()
        norm = np.sqrt(np.sum(q * q, axis=1))
        off = tracked & ~(np.abs(norm - 1.0) <= QUAT_NORM_TOL)
        if off.any():
            k = int(np.flatnonzero(off)[0])
            raise RecordingError(
                f"{p}: line {ln[k]}, columns {colno[0] + 1}..{colno[3] + 1} ({name} "
                f"Rotation X Y Z W): the quaternion's norm is {norm[k]:.6g} (expected a "
                f"unit quaternion, norm within 1 +- {QUAT_NORM_TOL:g})"
            )
        q[tracked] /= norm[tracked, None]
        err = block[:, 7]
        if colno[7] >= 0:
            _out_of_range(
                p,
                f"{name} Mean Marker Error",
                colno[7],
                err,
                ln,
                (err < 0) | (err * scale > MAX_POSITION_M),
                f"a distance >= 0, in {units}",
            )
        err_m = np.where(tracked, err * scale, np.nan)
        body_id = int(raw_id) if re.fullmatch(r"\d{1,9}", raw_id) else -1
        if body_id < 0 or body_id in used_ids:
            body_id = order + 1
            while body_id in used_ids:
                body_id += 1
        used_ids.add(body_id)
        bodies[name] = MotiveBody(name, body_id, pos_m, q, err_m, tracked)
    return MotiveTake(
        path=p,
        header=header,
        format_version=header[FIRST_KEY],
        take_name=header.get("Take Name", ""),
        length_units=units,
        capture_start=header.get("Capture Start Time") or None,
        frame=frame_f.astype(np.int64),
        time_s=t,
        bodies=bodies,
        ignored=dict(sorted(cols.ignored.items())),
    )


# ---------------------------------------------------------------------------------------
# Body names and the time base


def parse_body_map(text: str | None) -> dict[str, str]:
    """``"NAME=base,NAME2=platform"`` -> {NAME: base, NAME2: platform}; InputError naming
    --bodies for a malformed item, an empty name or a duplicate."""
    if text is None or not text.strip():
        return {}
    out: dict[str, str] = {}
    for item in text.split(","):
        src, sep, dst = item.partition("=")
        src, dst = src.strip(), dst.strip()
        if not sep or not src or not dst:
            raise InputError(
                f"--bodies: {item.strip()!r} is not NAME=HSA_NAME (expected e.g. "
                "--bodies 'Base RB=base,Top RB=platform')"
            )
        if src in out:
            raise InputError(f"--bodies: {src!r} is mapped twice (expected one name each)")
        if dst in out.values():
            raise InputError(
                f"--bodies: two bodies would be named {dst!r} (expected distinct new names)"
            )
        out[src] = dst
    return out


def _check_name(name: str, what: str) -> None:
    if not name or len(name) > MAX_NAME_CHARS or _BAD_NAME.search(name):
        raise InputError(
            f"{what}: {shown_cell(name)} cannot name a body in a recording (expected 1.."
            f"{MAX_NAME_CHARS} characters without '/' or control characters; rename it "
            "with --bodies NAME=new)"
        )


def rename_bodies(take: MotiveTake, mapping: dict[str, str]) -> dict[str, MotiveBody]:
    """The take's bodies under their recording names (``mapping``: take name -> new name;
    unmapped bodies keep their names). Every mapped name must be a rigid body of the take."""
    unknown = [n for n in mapping if n not in take.bodies]
    if unknown:
        have = ", ".join(repr(n) for n in take.bodies)
        raise InputError(
            f"--bodies: {take.path} has no rigid body {unknown[0]!r} (its rigid bodies: {have})"
        )
    out: dict[str, MotiveBody] = {}
    for name, body in take.bodies.items():
        new = mapping.get(name, name)
        _check_name(new, "--bodies" if name in mapping else f"{take.path}: rigid body")
        if new in out:
            raise InputError(
                f"--bodies: two bodies would be named {new!r} (expected distinct names)"
            )
        out[new] = body
    return out


def parse_utc_offset(text: str | None) -> tzinfo | None:
    """``--utc-offset``: ``local`` / None (this computer's zone), ``Z``/``UTC``, or
    ``+HH:MM`` / ``-HH:MM`` / ``+HH`` / ``+HHMM`` -> a fixed timezone (None for local)."""
    if text is None or text.strip().lower() in ("", "local"):
        return None
    s = text.strip()
    if s.upper() in ("Z", "UTC"):
        return UTC
    m = re.fullmatch(r"([+-])(\d{1,2})(?::?(\d{2}))?", s)
    if m:
        hours, minutes = int(m.group(2)), int(m.group(3) or 0)
        if hours <= 14 and minutes < 60 and hours * 60 + minutes <= 14 * 60:
            sign = -1 if m.group(1) == "-" else 1
            return timezone(sign * timedelta(hours=hours, minutes=minutes))
    raise InputError(
        f"--utc-offset: {text!r} is not a UTC offset (expected e.g. +01:00, -05:00, Z or "
        "local, within +-14:00)"
    )


def parse_capture_start(text: str) -> datetime:
    """Motive's Capture Start Time (``2026-12-17 02.41.07.512 PM``) -> a naive datetime;
    ValueError when it is not one of the forms Motive writes."""
    m = _START.fullmatch(text.strip())
    if not m:
        raise ValueError(text)
    y, mo, d, h, mi, s = (int(m.group(i)) for i in range(1, 7))
    us = int((m.group(7) or "0").ljust(6, "0"))
    ampm = m.group(8)
    if ampm:
        if not 1 <= h <= 12:
            raise ValueError(text)
        h = h % 12 + (12 if ampm.lower() == "p" else 0)
    return datetime(y, mo, d, h, mi, s, us)


def start_epoch_s(
    take: MotiveTake, *, start: str | None = None, utc_offset: str | None = None
) -> tuple[float, str]:
    """Epoch seconds of the take's Time (Seconds) = 0, and that instant as ISO 8601 UTC.

    ``start`` (``--start``): an ISO 8601 date-time (a zone-less one is read with
    ``utc_offset``) or epoch seconds; otherwise the file's Capture Start Time, which is
    local time of the computer that recorded: read with ``utc_offset`` (``--utc-offset``),
    default this computer's own zone at that date."""
    tz = parse_utc_offset(utc_offset)
    if start is not None:
        s = start.strip()
        if re.fullmatch(r"\d+(?:\.\d*)?", s):
            epoch = float(s)
        else:
            try:
                when = datetime.fromisoformat(s.replace(" ", "T", 1) if " " in s else s)
            except ValueError:
                raise InputError(
                    f"--start: {start!r} is not a time (expected ISO 8601 such as "
                    "2026-12-17T14:41:07.512+01:00, or epoch seconds)"
                ) from None
            epoch = _epoch(when, tz)
    else:
        if take.capture_start is None:
            raise RecordingError(
                f"{take.path}: line 1: no Capture Start Time in the header (give the take's "
                "start with --start, e.g. --start 2026-12-17T14:41:07+01:00)"
            )
        try:
            when = parse_capture_start(take.capture_start)
        except ValueError:
            raise RecordingError(
                f"{take.path}: line 1: Capture Start Time {shown_cell(take.capture_start)} is not "
                "a time Motive writes (expected e.g. 2026-12-17 02.41.07.512 PM; or give "
                "--start)"
            ) from None
        epoch = _epoch(when, tz)
    end = epoch + float(take.time_s[-1]) if len(take.time_s) else epoch
    if not (math.isfinite(epoch) and epoch >= 0 and end < 9.2e9):
        raise InputError(
            f"--start: the take would start at {epoch!r} s since the epoch (expected a time "
            "between 1970 and 2262)"
        )
    iso = datetime.fromtimestamp(epoch, UTC).isoformat(timespec="microseconds")
    return epoch, iso


def offset_used(take: MotiveTake, start: str | None, utc_offset: str | None) -> str:
    """How the take's start was placed in UTC, for the metadata: ``from --start`` when
    ``start`` carried its own zone (or was epoch seconds), else ``utc_offset`` as given, or
    ``local (+01:00)``: this computer's offset at the take's date."""
    when: datetime | None = None
    if start is not None:
        try:
            when = datetime.fromisoformat(start.strip())
        except ValueError:
            return "from --start"  # epoch seconds (a bad time never gets this far)
        if when.tzinfo is not None:
            return "from --start"
    if utc_offset is not None and utc_offset.strip().lower() not in ("", "local"):
        return utc_offset.strip()
    if when is None and take.capture_start is not None:
        with contextlib.suppress(ValueError):
            when = parse_capture_start(take.capture_start)
    if when is None:
        return "local"
    off = when.astimezone().utcoffset() or timedelta(0)
    minutes = int(off.total_seconds() // 60)
    sign = "-" if minutes < 0 else "+"
    return f"local ({sign}{abs(minutes) // 60:02d}:{abs(minutes) % 60:02d})"


def _epoch(when: datetime, tz: tzinfo | None) -> float:
    if when.tzinfo is None:
        when = when.replace(tzinfo=tz) if tz is not None else when.astimezone()
    return when.timestamp()


# ---------------------------------------------------------------------------------------
# Writing


def frame_step(take: MotiveTake) -> int:
    """Capture frames per exported frame: Capture Frame Rate / Export Frame Rate when that
    is a whole number (an export at a lower rate keeps every k-th frame), else 1."""
    try:
        capture = float(take.header.get("Capture Frame Rate", ""))
        export = float(take.header.get("Export Frame Rate", ""))
    except ValueError:
        return 1
    if not (math.isfinite(capture) and math.isfinite(export) and capture > 0 and export > 0):
        return 1
    ratio = capture / export
    k = round(ratio)
    return k if k >= 1 and abs(ratio - k) < 1e-6 and k <= 10_000 else 1


def servo_overlap(take_t0_s: float, take_t1_s: float, servo_t_s: np.ndarray) -> float:
    """Seconds of the servo log's time span (``servo_t_s``, (M,) epoch s) inside the take's
    [t0, t1] (epoch s); 0 when they do not overlap (a wrong --utc-offset, or the wrong log)."""
    if len(servo_t_s) == 0:
        return 0.0
    lo = max(take_t0_s, float(servo_t_s[0]))
    hi = min(take_t1_s, float(servo_t_s[-1]))
    return max(0.0, hi - lo)


class _ServoFeed:
    """Servo states and targets written in time order between the mocap frames."""

    def __init__(self, w: RecordingWriter, state: Any, targets: Any) -> None:
        self.w = w
        self.state: ServoArrays = state if state is not None else ServoArrays.empty()
        self.targets: ServoArrays = targets if targets is not None else ServoArrays.empty()
        self.ts = self.state.time_s.tolist() + [math.inf]
        self.tt = self.targets.time_s.tolist() + [math.inf]
        self.i = self.j = 0
        self.next_s = min(self.ts[0], self.tt[0])  # the next servo message's time

    def until(self, t_s: float) -> None:
        """Write every servo message stamped at or before ``t_s``."""
        if self.next_s > t_s or self.next_s == math.inf:
            return
        st, tg, w = self.state, self.targets, self.w
        while True:
            ts, tt = self.ts[self.i], self.tt[self.j]
            self.next_s = min(ts, tt)
            if self.next_s > t_s or self.next_s == math.inf:
                return
            if tt <= ts:
                k = self.j
                sp = float(tg.speed_rpm[k])
                w.write_servo_targets(
                    tt, tg.theta_deg[k], tg.pulse_us[k], sp if math.isfinite(sp) else None
                )
                self.j += 1
            else:
                k = self.i
                w.write_servo_state(ts, st.theta_deg[k], st.pulse_us[k], bool(st.moving[k]))
                self.i += 1


@dataclass(frozen=True)
class MotiveImport:
    frames: int
    bodies: dict[str, str]  # recording name -> take name
    untracked: dict[str, int]  # recording name -> untracked samples
    start_utc: str
    ignored: dict[str, int]
    utc_offset: str = ""  # the zone the capture start was read in (metadata utc_offset)


def write_motive_recording(
    take: MotiveTake,
    out: str | Path,
    *,
    bodies: dict[str, MotiveBody],
    start_s: float,
    start_utc: str,
    rig: Any = None,
    command: str | None = None,
    utc_offset: str | None = None,
    servo: Any = None,
    servo_targets: Any = None,
    servo_source: str | None = None,
    extra_metadata: dict[str, Any] | None = None,
    tf: bool = True,
    utc_offset_note: str | None = None,
    force: bool = False,
    label: str | None = None,
) -> MotiveImport:
    """Write ``take`` as a recording at ``out``, whole or not at all (temp file in the
    target's folder, renamed; an existing file is refused unless ``force``): one mocap
    frame per row with every body of ``bodies`` (recording name -> body), log time =
    ``start_s`` + Time (Seconds), motive_time_s = Time (Seconds), frame number = Motive's
    Frame // ``frame_step`` (so an export at half the capture rate does not read as every
    other frame dropped; Motive's Frame is frame number x motive_frame_step). Metadata say
    where it came from (the take and its export settings).

    ``servo`` / ``servo_targets`` (``ServoArrays`` from an hsa recording, epoch times):
    written as /servo/state and /servo/targets in time order with the frames, so the result
    is a run ``hsa evaluate`` takes; ``servo_source`` names their file in the metadata.
    ``tf``: also /tf, as ``hsa log`` writes it (RecordingWriter's ``tf``).
    ``utc_offset_note``: the metadata's ``utc_offset`` (default: :func:`offset_used`)."""
    out = Path(out)
    h = take.header
    offset = offset_used(take, None, utc_offset) if utc_offset_note is None else utc_offset_note
    meta: dict[str, Any] = {
        "source": MOTIVE_SOURCE,
        "imported_from": str(take.path),
        "motive_take_name": take.take_name,
        "motive_format_version": take.format_version,
        "motive_capture_frame_rate": h.get("Capture Frame Rate", ""),
        "motive_export_frame_rate": h.get("Export Frame Rate", ""),
        "motive_capture_start_time": take.capture_start or "",
        "motive_length_units": take.length_units,
        "motive_rotation_type": h.get("Rotation Type", ""),
        "motive_coordinate_space": h.get("Coordinate Space", ""),
        "motive_header": h,
        "motive_frame_step": frame_step(take),
        "start_utc": start_utc,
        "utc_offset": offset,
        "bodies": {new: b.name for new, b in bodies.items()},
        "ignored_columns": take.ignored,
    }
    if servo_source is not None:
        meta["servo_from"] = servo_source
    meta.update(extra_metadata or {})
    t = start_s + take.time_s
    step = frame_step(take)  # frame numbers count exported frames: no gaps at a lower rate
    items = list(bodies.items())
    with (
        atomic_write(out, force=force, label=label or str(out), binary=True) as fh,
        RecordingWriter(
            out,
            stream=fh,
            rig=rig,
            command=command,
            metadata=meta,
            background_flush=False,
            tf=tf,
        ) as w,
    ):
        sv = _ServoFeed(w, servo, servo_targets)
        for lo in range(0, len(t), _BLOCK_ROWS):  # Python floats for one block at a time
            hi = min(lo + _BLOCK_ROWS, len(t))
            pos = [b.position_m[lo:hi].tolist() for _, b in items]
            quat = [b.quat_xyzw[lo:hi].tolist() for _, b in items]
            err = [np.nan_to_num(b.mean_error_m[lo:hi], nan=0.0).tolist() for _, b in items]
            ok = [b.tracked[lo:hi].tolist() for _, b in items]
            frames = (take.frame[lo:hi] // step).tolist()
            mt = take.time_s[lo:hi].tolist()
            for i, ti in enumerate(t[lo:hi].tolist()):
                sv.until(ti)
                w.write_mocap_frame(
                    MocapFrame(
                        frames[i],
                        mt[i],
                        ti,
                        {
                            new: BodyPose(
                                new,
                                b.body_id,
                                tuple(pos[k][i]),
                                tuple(quat[k][i]),
                                ok[k][i],
                                err[k][i],
                            )
                            for k, (new, b) in enumerate(items)
                        },
                    )
                )
        sv.until(math.inf)  # a log running past the take's last frame
    return MotiveImport(
        frames=len(t),
        bodies={new: b.name for new, b in items},
        untracked={new: int((~b.tracked).sum()) for new, b in items},
        start_utc=start_utc,
        ignored=take.ignored,
        utc_offset=offset,
    )


__all__ = [
    "LENGTH_UNITS_M",
    "MOTIVE_SOURCE",
    "MAX_FILE_BYTES",
    "MotiveBody",
    "MotiveImport",
    "MotiveTake",
    "is_motive_csv",
    "parse_body_map",
    "parse_capture_start",
    "offset_used",
    "parse_utc_offset",
    "frame_step",
    "read_motive_csv",
    "rename_bodies",
    "servo_overlap",
    "start_epoch_s",
    "write_motive_recording",
]
