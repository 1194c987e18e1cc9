"""The CSV samples table (DESIGN.md): how recordings go to spreadsheets and data comes in.

One row per motion-capture sample; millimetres and quaternions x y z w in the mocap world
frame; ``time_s`` is the host receive time in seconds since the Unix epoch (the MCAP
log_time, to the microsecond). Optional columns: ``state`` (sweep-state index) and
``speed_rpm``. An empty theta cell means no servo angle for that sample (servo off, or a
recording without servos); empty pose cells mean that body was not tracked.

Export: the base/platform bodies named by the rig; servo angles linearly interpolated from
/servo/state to each mocap sample time (empty next to a servo-off sample). Samples outside
the servo time range (no extrapolation), samples whose base or platform is not
tracking-valid, and platform samples with no base sample at the same time are left out and
counted. A recording without /servo/state exports with empty theta cells.

Import: every row becomes one mocap frame (both bodies), one hsa.ServoState (pulses from
the rig's calibration; ``moving`` = angles differ from the previous row; none at all when
every theta cell is empty) and, per ``state`` index, one hsa.SweepState summarising its
rows. Cells are checked in bulk and bounded (see the constants below); every error is one
line naming the file, the line and the column. The file is streamed with a line-length
guard, so a huge cell or a file without newlines fails fast with bounded memory.
Both directions write whole or not at all (``hsa_cli.files.atomic_write``).
"""

from __future__ import annotations

import csv
import math
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from hsa_cli.errors import RecordingError
from hsa_cli.files import atomic_write
from hsa_cli.inputs import BoundedLines, field_limit, open_input, shown_cell
from hsa_cli.mocap import BodyPose, MocapFrame
from hsa_cli.recording.arrays import PoseArrays
from hsa_cli.recording.reader import Recording
from hsa_cli.recording.summary import sweep_state_summary
from hsa_cli.recording.writer import RecordingWriter

THETA_COLS = ["theta_A_deg", "theta_B_deg", "theta_C_deg", "theta_D_deg"]
BODY_COLS = ["x_mm", "y_mm", "z_mm", "qx", "qy", "qz", "qw"]
HEADER = [
    "time_s",
    *THETA_COLS,
    *(f"base_{c}" for c in BODY_COLS),
    *(f"platform_{c}" for c in BODY_COLS),
]
OPTIONAL = ["state", "speed_rpm"]

# Bounds of an imported table (docs/recording-format.md, "CSV samples table").
MAX_POSITION_MM = 100_000.0  # |x|, |y|, |z| <= 100 m: no motion-capture volume is larger
MAX_THETA_DEG = 3600.0  # |theta| <= ten turns (the HS-785HB winch servo makes 3.5)
MAX_SPEED_RPM = 1000.0  # 0 <= speed_rpm; servos make tens of RPM
MAX_STATE = 10**9  # state: an integer 0..1e9 (the full grid has 2401)
MAX_TIME_S = 9.2e9  # time_s < 9.2e9 s: MCAP log times are u64 ns (year 2262)
QUAT_NORM_TOL = 1e-3  # |norm - 1| <= 1e-3: normalised (when off by > 1e-6); beyond: refused
QUAT_KEEP_TOL = 1e-6
MAX_LINE_BYTES = 1 << 16  # a row of 21 numbers needs < 1 KiB
_BLOCK_ROWS = 8192  # rows converted to floats at a time (bounds the text held at once)


@dataclass(frozen=True)
class ExportReport:
    rows: int
    outside_servo_range: int
    not_tracked: int
    unpaired: int
    columns: tuple[str, ...]


@dataclass(frozen=True)
class ImportReport:
    rows: int
    states: int
    columns: tuple[str, ...]


# ---------------------------------------------------------------------------------------
# Export


def samples_table(
    rec: Recording, base_body: str, platform_body: str
) -> tuple[dict[str, np.ndarray], dict[str, int]]:
    """The samples table of ``rec`` as columns (name -> (R,) array, mm) plus the counts of
    left-out samples ({"outside_servo_range", "not_tracked", "unpaired"}). Theta columns
    are NaN where there is no angle (servo off; no /servo/state at all)."""
    plat = rec.pose(platform_body)
    base = rec.pose(base_body)
    # pair base to platform by log time (both come from one mocap frame)
    j = np.clip(np.searchsorted(base.time_s, plat.time_s), 0, max(len(base) - 1, 0))
    paired = (
        (np.abs(base.time_s[j] - plat.time_s) < 5e-7) if len(base) else np.zeros(len(plat), bool)
    )
    tracked = (
        paired & plat.tracking_valid & np.where(paired, base.tracking_valid[j], False)
        if len(base)
        else paired
    )
    servo = rec.servo_state
    t = plat.time_s
    if len(servo):
        inside = (t >= servo.time_s[0]) & (t <= servo.time_s[-1])
    else:  # a log without servos: every sample, no angles
        inside = np.ones(t.shape, bool)
    keep = tracked & inside
    counts = {
        "unpaired": int((~paired).sum()),
        "not_tracked": int((paired & ~tracked).sum()),
        "outside_servo_range": int((tracked & ~inside).sum()),
    }
    t = t[keep]
    cols: dict[str, np.ndarray] = {"time_s": t}
    for k, name in enumerate(THETA_COLS):
        # NaN (servo off) spreads to the samples next to it: no angle is made up there
        cols[name] = (
            np.interp(t, servo.time_s, servo.theta_deg[:, k])
            if len(servo)
            else np.full(t.shape, np.nan)
        )
    for prefix, pose, idx in (("base", base, j[keep]), ("platform", plat, np.flatnonzero(keep))):
        pos_mm = pose.position_m[idx] * 1000.0
        for k, c in enumerate(("x_mm", "y_mm", "z_mm")):
            cols[f"{prefix}_{c}"] = pos_mm[:, k]
        for k, c in enumerate(("qx", "qy", "qz", "qw")):
            cols[f"{prefix}_{c}"] = pose.quat_xyzw[idx, k]
    states = [s for s in rec.sweep_states if s.get("status") == "settled"]
    if states:
        state = np.full(t.shape, -1, np.int64)
        for s in states:
            lo = s.get("t_settled_s") if s.get("t_settled_s") is not None else s.get("t_start_s")
            hi = s.get("t_end_s")
            if lo is None or hi is None:
                continue
            # 1 us of slack: window ends are JSON floats, sample times come from ns
            state[(t >= lo - 1e-6) & (t <= hi + 1e-6)] = int(s["index"])
        cols["state"] = state
    tg = rec.servo_targets
    if len(tg) and np.any(np.isfinite(tg.speed_rpm)):
        k = np.searchsorted(tg.time_s, t, side="right") - 1  # last command before the sample
        cols["speed_rpm"] = np.where(k >= 0, tg.speed_rpm[np.clip(k, 0, None)], np.nan)
    return cols, counts


def _cells(name: str, col: np.ndarray) -> list[str]:
    """The text of one column: fixed decimals (6 for s, mm, deg and RPM: 1 us, 1 nm, 1e-6
    deg; 9 for quaternion components), empty for NaN and for state -1."""
    if name == "state":
        return ["" if v < 0 else str(v) for v in col.tolist()]
    fmt = "%.9f" if name[-2:] in ("qx", "qy", "qz", "qw") else "%.6f"
    out = [fmt % v for v in col.tolist()]
    bad = np.flatnonzero(~np.isfinite(col))
    for i in bad.tolist():
        out[i] = ""
    return out


def export_samples_csv(
    rec: Recording,
    out: str | Path,
    base_body: str,
    platform_body: str,
    *,
    force: bool = False,
    label: str | None = None,
) -> ExportReport:
    """Write the samples table of ``rec`` to ``out`` with the ``csv`` module, whole or not
    at all (a temp file in the target folder, renamed over ``out``). An existing ``out``
    is refused unless ``force``; ``label`` names it in errors (default: the path)."""
    out = Path(out)
    cols, counts = samples_table(rec, base_body, platform_body)
    names = [*HEADER, *(c for c in OPTIONAL if c in cols)]
    n = len(cols["time_s"])
    with atomic_write(out, force=force, label=label or str(out), newline="") as fh:
        w = csv.writer(fh, lineterminator="\n")
        w.writerow(names)
        for i in range(0, n, _BLOCK_ROWS):
            text = [_cells(c, cols[c][i : i + _BLOCK_ROWS]) for c in names]
            w.writerows(zip(*text, strict=True))
    return ExportReport(
        n, counts["outside_servo_range"], counts["not_tracked"], counts["unpaired"], tuple(names)
    )


# ---------------------------------------------------------------------------------------
# Import

_NUMBER = re.compile(r"[-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?")
_NUMBER_LINES = re.compile(r"(?:[-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?\n)*")
_EMPTY_OK = {*THETA_COLS, *(c for c in HEADER if c.startswith(("base_", "platform_"))), *OPTIONAL}


def _convert(p: Path, col: str, cells: list[str], lines: np.ndarray) -> np.ndarray:
    """One column of one block of rows -> float64 (NaN for an empty cell where allowed).
    Checked in bulk: one regex over the column's joined cells, numpy's C conversion; only
    a bad block is walked cell by cell, to name the first bad cell."""
    stripped = [c.strip() for c in cells]
    empty = np.fromiter((c == "" for c in stripped), bool, len(stripped))
    full = [c for c in stripped if c]
    vals = np.full(len(cells), np.nan)
    if not _NUMBER_LINES.fullmatch("\n".join(full) + "\n" if full else ""):
        for k, c in enumerate(stripped):
            if (c or col not in _EMPTY_OK) and not _NUMBER.fullmatch(c):
                raise RecordingError(
                    f"{p}: line {lines[k]}, column {col}: {shown_cell(cells[k])} "
                    "is not a number (expected a finite decimal number"
                    + (", or an empty cell" if col in _EMPTY_OK else "")
                    + ")"
                )
    if empty.any() and col not in _EMPTY_OK:
        k = int(np.flatnonzero(empty)[0])
        raise RecordingError(
            f"{p}: line {lines[k]}, column {col}: the cell is empty "
            "(expected a finite decimal number)"
        )
    if full:
        try:
            vals[~empty] = np.array(full, dtype=np.float64)
        except ValueError:  # e.g. a quoted cell holding a newline between two numbers
            k = next(k for k, c in enumerate(stripped) if c and not _NUMBER.fullmatch(c))
            raise RecordingError(
                f"{p}: line {lines[k]}, column {col}: {shown_cell(cells[k])} "
                "is not a number (expected a finite decimal number)"
            ) from None
        inf = np.flatnonzero(~empty & ~np.isfinite(vals))
        if inf.size:
            k = int(inf[0])
            raise RecordingError(
                f"{p}: line {lines[k]}, column {col}: {shown_cell(cells[k])} is "
                "not a finite number (expected a finite decimal number)"
            )
    return vals


def _bound(
    p: Path, col: str, vals: np.ndarray, lines: np.ndarray, bad: np.ndarray, expected: str
) -> None:
    if bad.any():
        k = int(np.flatnonzero(bad)[0])
        raise RecordingError(
            f"{p}: line {lines[k]}, column {col}: {vals[k]:.12g} is out of "
            f"range (expected {expected})"
        )


def _check_bounds(p: Path, out: dict[str, np.ndarray], lines: np.ndarray) -> None:
    t = out["time_s"]
    _bound(
        p,
        "time_s",
        t,
        lines,
        (t < 0) | (t >= MAX_TIME_S),
        f"seconds >= 0 since the Unix epoch, or since the start, below {MAX_TIME_S:g}",
    )
    for c in THETA_COLS:
        v = out[c]
        _bound(
            p,
            c,
            v,
            lines,
            np.abs(v) > MAX_THETA_DEG,
            f"a servo angle within +-{MAX_THETA_DEG:g} deg, or an empty cell",
        )
    for prefix in ("base", "platform"):
        for c in ("x_mm", "y_mm", "z_mm"):
            v = out[f"{prefix}_{c}"]
            _bound(
                p,
                f"{prefix}_{c}",
                v,
                lines,
                np.abs(v) > MAX_POSITION_MM,
                f"a position within +-{MAX_POSITION_MM:g} mm (100 m), or an empty cell",
            )
        block = np.stack([out[f"{prefix}_{c}"] for c in BODY_COLS], 1)
        nan = np.isnan(block)
        part = nan.any(1) & ~nan.all(1)
        if part.any():
            k = int(np.flatnonzero(part)[0])
            missing = [f"{prefix}_{c}" for c, m in zip(BODY_COLS, nan[k], strict=True) if m]
            raise RecordingError(
                f"{p}: line {lines[k]}: {prefix} pose has empty cell(s) {', '.join(missing)} "
                "but not all seven (expected seven numbers, or all seven empty for an "
                "untracked sample)"
            )
        q = block[:, 3:]
        norm = np.sqrt(np.sum(q * q, axis=1))
        off = ~nan.all(1) & ~(np.abs(norm - 1.0) <= QUAT_NORM_TOL)
        if off.any():
            k = int(np.flatnonzero(off)[0])
            raise RecordingError(
                f"{p}: line {lines[k]}, columns {prefix}_qx..{prefix}_qw: the quaternion's "
                f"norm is {norm[k]:.6g} (expected a unit quaternion x y z w, norm within "
                f"1 +- {QUAT_NORM_TOL:g})"
            )
        # normalised within the tolerance; a quaternion written with 9 decimals (norm off
        # by ~1e-9) keeps its digits, so export -> import -> export gives the same text
        fix = ~nan.all(1) & (np.abs(norm - 1.0) > QUAT_KEEP_TOL)
        if fix.any():
            for i, c in enumerate(("qx", "qy", "qz", "qw")):
                out[f"{prefix}_{c}"] = np.where(fix, q[:, i] / np.where(fix, norm, 1.0), q[:, i])
    if "state" in out:
        st = out["state"]
        bad = np.isfinite(st) & ((st != np.round(st)) | (st < 0) | (st > MAX_STATE))
        if bad.any():
            k = int(np.flatnonzero(bad)[0])
            raise RecordingError(
                f"{p}: line {lines[k]}, column state: {st[k]:.12g} is not a "
                f"sweep-state index (expected an integer 0..{MAX_STATE:g}, "
                "or empty)"
            )
    if "speed_rpm" in out:
        v = out["speed_rpm"]
        _bound(
            p,
            "speed_rpm",
            v,
            lines,
            (v < 0) | (v > MAX_SPEED_RPM),
            f"a servo speed 0..{MAX_SPEED_RPM:g} RPM, or an empty cell",
        )


def read_samples_csv(path: str | Path) -> dict[str, np.ndarray]:
    """Parse a samples-table CSV into columns: time_s (R,), theta_*_deg (NaN where empty:
    no servo angle), base_*/platform_* (mm, unit quaternion; NaN where the body's seven
    cells are empty: untracked in that row), state (R,) int64 (-1 = none) and speed_rpm
    (R,) when present. Quaternions within QUAT_NORM_TOL of unit norm are normalised.

    Errors are one line naming the file, the line and the column: non-numbers (``nan``,
    ``inf`` included), values out of bounds, ragged rows, decreasing times, huge cells.
    """
    p = Path(path)
    with open_input(p, "a samples-table CSV") as raw, field_limit(MAX_LINE_BYTES):
        lines_in = BoundedLines(
            raw, p, max_line_bytes=MAX_LINE_BYTES, expected="a samples-table CSV"
        )
        reader = csv.reader(lines_in)
        try:
            return _parse(p, reader)
        except csv.Error as exc:
            raise RecordingError(
                f"{p}: line {lines_in.n}: {exc} (expected a samples-table CSV)"
            ) from None


def _parse(p: Path, reader: Any) -> dict[str, np.ndarray]:
    first = next(reader, None)
    if first is None or not any(cell.strip() for cell in first):
        raise RecordingError(f"{p}: empty file (expected the header {','.join(HEADER)})")
    header = [h.strip() for h in first]
    missing = [c for c in HEADER if c not in header]
    if missing:
        raise RecordingError(
            f"{p}: missing column(s) {', '.join(missing)} (expected the "
            f"header {','.join(HEADER)} [,state][,speed_rpm])"
        )
    dup = sorted({h for h in header if header.count(h) > 1 and h})
    if dup:
        raise RecordingError(f"{p}: column(s) {', '.join(dup)} appear more than once")
    where = {h: i for i, h in enumerate(header)}
    wanted = [*HEADER, *(c for c in OPTIONAL if c in where)]
    ncols = len(header)
    parts: dict[str, list[np.ndarray]] = {c: [] for c in wanted}
    line_parts: list[np.ndarray] = []
    rows: list[list[str]] = []
    lines: list[int] = []

    def convert() -> None:
        ln = np.array(lines, np.int64)
        for c in wanted:
            i = where[c]
            parts[c].append(_convert(p, c, [r[i] for r in rows], ln))
        line_parts.append(ln)
        rows.clear()
        lines.clear()

    for r in reader:
        if len(r) != ncols:
            if not "".join(r).strip():
                continue  # a blank line
            raise RecordingError(
                f"{p}: line {reader.line_num} has {len(r)} cells, expected "
                f"{ncols} (one per header column)"
            )
        if not "".join(r).strip():
            continue  # a row of empty cells (spreadsheets add them)
        rows.append(r)
        lines.append(reader.line_num)
        if len(rows) >= _BLOCK_ROWS:
            convert()
    if rows:
        convert()
    if not line_parts:
        raise RecordingError(f"{p}: no data rows after the header")
    out = {c: np.concatenate(v) for c, v in parts.items()}
    ln = np.concatenate(line_parts)
    _check_bounds(p, out, ln)
    if "state" in out:
        st = out["state"]
        out["state"] = np.where(np.isfinite(st), st, -1).astype(np.int64)
    t = out["time_s"]
    back = np.flatnonzero(np.diff(t) < 0)
    if back.size:
        k = int(back[0]) + 1
        raise RecordingError(
            f"{p}: line {ln[k]}, column time_s: {t[k]:g} is earlier than "
            f"the row before ({t[k - 1]:g}); expected non-decreasing times"
        )
    return out


def _poses(cols: dict[str, np.ndarray], prefix: str, rows: np.ndarray) -> PoseArrays:
    pos = np.stack([cols[f"{prefix}_{c}"][rows] for c in ("x_mm", "y_mm", "z_mm")], 1) / 1000
    quat = np.stack([cols[f"{prefix}_{c}"][rows] for c in ("qx", "qy", "qz", "qw")], 1)
    ok = np.all(np.isfinite(pos), 1) & np.all(np.isfinite(quat), 1)
    t = cols["time_s"][rows]
    return PoseArrays(
        t, t - cols["time_s"][0], rows.astype(np.int64), pos, quat, ok, np.zeros(len(rows))
    )


def import_samples_csv(
    csv_path: str | Path,
    out: str | Path,
    rig: Any,
    command: str | None = None,
    *,
    force: bool = False,
    label: str | None = None,
) -> ImportReport:
    """Convert a samples-table CSV into a recording at ``out``, whole or not at all (a temp
    file in the target folder, renamed over ``out``; an existing ``out`` is refused unless
    ``force``). A full disk raises RecordingWriteError (exit 1) and leaves nothing.

    Motive's clock is unknown for foreign data: motive_time_s = time since the first row;
    frame_number = row index (0-based). Servo states only when some theta cell is filled;
    /servo/targets at every change of ``speed_rpm`` (and metadata ``speed_rpm`` when it is
    one constant).
    """
    cols = read_samples_csv(csv_path)
    out = Path(out)
    n = len(cols["time_s"])
    theta = np.stack([cols[c] for c in THETA_COLS], 1)
    have_servos = bool(np.isfinite(theta).any())
    pulses = np.stack([s.pulse_from_theta(theta[:, k]) for k, s in enumerate(rig.servos)], 1)
    base_name, plat_name = rig.base_body, rig.platform_body
    meta: dict[str, Any] = {"imported_from": str(csv_path), "source": "csv import"}
    speed = cols.get("speed_rpm")
    if speed is not None:
        fin = speed[np.isfinite(speed)]
        if fin.size and np.all(fin == fin[0]):
            meta["speed_rpm"] = repr(float(fin[0]))
    t0 = float(cols["time_s"][0])
    states = 0
    with (
        atomic_write(out, force=force, label=label or str(out), binary=True) as fh,
        RecordingWriter(
            out, stream=fh, rig=rig, command=command, metadata=meta, background_flush=False
        ) as w,
    ):
        bp = {
            name: np.stack([cols[f"{pre}_{c}"] for c in BODY_COLS], 1)
            for pre, name in (("base", base_name), ("platform", plat_name))
        }
        prev_theta = None
        prev_speed = math.nan
        for i in range(n):
            t = float(cols["time_s"][i])
            bodies = {}
            for bid, name in enumerate((base_name, plat_name), start=1):
                v = bp[name][i]
                ok = bool(np.all(np.isfinite(v)))
                bodies[name] = BodyPose(name, bid, tuple(v[:3] / 1000.0), tuple(v[3:]), ok)
            w.write_mocap_frame(MocapFrame(i, t - t0, t, bodies))
            if have_servos:
                moving = prev_theta is not None and not np.array_equal(
                    theta[i], prev_theta, equal_nan=True
                )
                w.write_servo_state(t, theta[i], pulses[i], moving)
                prev_theta = theta[i]
            if speed is not None and np.isfinite(speed[i]) and speed[i] != prev_speed:
                w.write_servo_targets(t, theta[i], pulses[i], float(speed[i]))
                prev_speed = speed[i]
        if "state" in cols:
            st = cols["state"]
            summaries = []
            for idx in np.unique(st[st >= 0]).tolist():
                rows = np.flatnonzero(st == idx)
                summaries.append(
                    sweep_state_summary(
                        idx,
                        theta[rows].mean(axis=0),
                        _poses(cols, "base", rows),
                        _poses(cols, "platform", rows),
                        status="settled",
                        t_settled_s=float(cols["time_s"][rows[0]]),
                    )
                )
            for s in sorted(summaries, key=lambda s: (s["t_end_s"], s["index"])):
                w.write_sweep_state(s)
            states = len(summaries)
    names = [*HEADER, *(c for c in OPTIONAL if c in cols)]
    return ImportReport(n, states, tuple(names))
