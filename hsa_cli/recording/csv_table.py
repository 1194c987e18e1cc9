"""The CSV samples table (DESIGN.md): how recordings go to spreadsheets and data comes in.

One row per motion-capture sample; millimetres and quaternions x y z w in the mocap world
frame; ``time_s`` is the host receive time in seconds since the Unix epoch (the MCAP
log_time, to the microsecond). Optional columns: ``state`` (sweep-state index) and
``speed_rpm``.

Export: the base/platform bodies named by the rig; servo angles linearly interpolated from
/servo/state to each mocap sample time. Samples outside the servo time range (no
extrapolation), samples whose base or platform is not tracking-valid, and platform samples
with no base sample at the same time are left out and counted.

Import: every row becomes one mocap frame (both bodies), one hsa.ServoState (pulses from
the rig's calibration; ``moving`` = angles differ from the previous row) and, per ``state``
index, one hsa.SweepState summarising its rows.
"""

from __future__ import annotations

import csv
import math
import os
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from hsa_cli.errors import RecordingError
from hsa_cli.mocap import BodyPose, MocapFrame
from hsa_cli.recording.mcap_io import PoseArrays, Recording, RecordingWriter
from hsa_cli.recording.summary import sweep_state_summary

THETA_COLS = ["theta_A_deg", "theta_B_deg", "theta_C_deg", "theta_D_deg"]
BODY_COLS = ["x_mm", "y_mm", "z_mm", "qx", "qy", "qz", "qw"]
HEADER = ["time_s", *THETA_COLS, *(f"base_{c}" for c in BODY_COLS),
          *(f"platform_{c}" for c in BODY_COLS)]
OPTIONAL = ["state", "speed_rpm"]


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


def samples_table(rec: Recording, base_body: str, platform_body: str
                  ) -> tuple[dict[str, np.ndarray], dict[str, int]]:
    """The samples table of ``rec`` as columns (name -> (R,) array, mm) plus the counts of
    left-out samples ({"outside_servo_range", "not_tracked", "unpaired"})."""
    plat = rec.pose(platform_body)
    base = rec.pose(base_body)
    # pair base to platform by log time (both come from one mocap frame)
    j = np.clip(np.searchsorted(base.time_s, plat.time_s), 0, max(len(base) - 1, 0))
    paired = (np.abs(base.time_s[j] - plat.time_s) < 5e-7) if len(base) else \
        np.zeros(len(plat), bool)
    tracked = paired & plat.tracking_valid & np.where(paired, base.tracking_valid[j], False) \
        if len(base) else paired
    servo = rec.servo_state
    if len(servo) == 0:
        raise RecordingError(f"{rec.path}: no /servo/state messages, so there are no servo "
                             "angles to put in the table (record with --port)")
    t = plat.time_s
    inside = (t >= servo.time_s[0]) & (t <= servo.time_s[-1])
    keep = tracked & inside
    counts = {"unpaired": int((~paired).sum()),
              "not_tracked": int((paired & ~tracked).sum()),
              "outside_servo_range": int((tracked & ~inside).sum())}
    t = t[keep]
    cols: dict[str, np.ndarray] = {"time_s": t}
    for k, name in enumerate(THETA_COLS):
        cols[name] = np.interp(t, servo.time_s, servo.theta_deg[:, k])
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


def _fmt(name: str) -> str:
    if name == "time_s":
        return "{:.6f}"
    if name.endswith("_mm") or name.endswith("_deg") or name == "speed_rpm":
        return "{:.6f}"
    return "{:.9f}"


def export_samples_csv(rec: Recording, out: str | Path, base_body: str,
                       platform_body: str) -> ExportReport:
    """Write the samples table of ``rec`` to ``out`` (temp file + rename)."""
    cols, counts = samples_table(rec, base_body, platform_body)
    names = [*HEADER, *(c for c in OPTIONAL if c in cols)]
    out = Path(out)
    tmp = out.with_name(out.name + ".tmp")
    n = len(cols["time_s"])
    fmts = [_fmt(c) for c in names]
    try:
        with open(tmp, "w", encoding="utf-8", newline="") as fh:
            fh.write(",".join(names) + "\n")
            data = [cols[c].tolist() for c in names]
            for i in range(n):
                cells = []
                for c, f, col in zip(names, fmts, data, strict=True):
                    v = col[i]
                    if c == "state":
                        cells.append("" if v < 0 else str(v))
                    elif isinstance(v, float) and not math.isfinite(v):
                        cells.append("")
                    else:
                        cells.append(f.format(v))
                fh.write(",".join(cells) + "\n")
        os.replace(tmp, out)
    except OSError as exc:
        tmp.unlink(missing_ok=True)
        raise RecordingError(f"{out}: cannot write ({exc.strerror or exc})") from None
    return ExportReport(n, counts["outside_servo_range"], counts["not_tracked"],
                        counts["unpaired"], tuple(names))


# ---------------------------------------------------------------------------------------
# Import

_NUMBER = re.compile(r"^\s*[-+]?(\d+\.?\d*|\.\d+)([eE][-+]?\d+)?\s*$")


def read_samples_csv(path: str | Path) -> dict[str, np.ndarray]:
    """Parse a samples-table CSV into columns: time_s (R,), theta_*_deg, base_*/platform_*
    (mm, quaternion; NaN where a pose cell is empty or nan: that body is untracked in that
    row), state (R,) int64 (-1 = none) and speed_rpm (R,) when present.

    Errors name the file, the line and the column.
    """
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8-sig")
    except FileNotFoundError:
        raise RecordingError(f"{p}: no such file (expected a samples-table CSV)") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise RecordingError(f"{p}: cannot read as UTF-8 text ({exc})") from None
    rows = list(csv.reader(text.splitlines()))
    if not rows or not any(cell.strip() for cell in rows[0]):
        raise RecordingError(f"{p}: empty file (expected the header {','.join(HEADER)})")
    header = [h.strip() for h in rows[0]]
    missing = [c for c in HEADER if c not in header]
    if missing:
        raise RecordingError(f"{p}: missing column(s) {', '.join(missing)} (expected the "
                             f"header {','.join(HEADER)} [,state][,speed_rpm])")
    dup = sorted({h for h in header if header.count(h) > 1 and h})
    if dup:
        raise RecordingError(f"{p}: column(s) {', '.join(dup)} appear more than once")
    where = {h: i for i, h in enumerate(header)}
    body = [(ln, r) for ln, r in enumerate(rows[1:], start=2) if any(c.strip() for c in r)]
    if not body:
        raise RecordingError(f"{p}: no data rows after the header")
    pose_cols = {c for c in HEADER if c.startswith(("base_", "platform_"))}
    wanted = [*HEADER, *(c for c in OPTIONAL if c in where)]
    out = {c: np.empty(len(body)) for c in wanted}
    for k, (ln, r) in enumerate(body):
        if len(r) != len(header):
            raise RecordingError(f"{p}: line {ln} has {len(r)} cells, expected {len(header)} "
                                 "(one per header column)")
        for c in wanted:
            cell = r[where[c]].strip()
            if c in pose_cols and cell.lower() in ("", "nan"):
                out[c][k] = math.nan
                continue
            if c in OPTIONAL and cell == "":
                out[c][k] = math.nan
                continue
            if not _NUMBER.match(cell):
                raise RecordingError(f"{p}: line {ln}, column {c}: {cell!r} is not a number "
                                     "(expected a finite decimal number)")
            out[c][k] = float(cell)
    if "state" in out:
        st = out["state"]
        bad = np.isfinite(st) & ((st != np.round(st)) | (st < 0))
        if bad.any():
            k = int(np.flatnonzero(bad)[0])
            raise RecordingError(f"{p}: line {body[k][0]}, column state: {st[k]:g} is not a "
                                 "sweep-state index (expected an integer >= 0, or empty)")
        out["state"] = np.where(np.isfinite(st), st, -1).astype(np.int64)
    t = out["time_s"]
    back = np.flatnonzero(np.diff(t) < 0)
    if back.size:
        k = int(back[0]) + 1
        raise RecordingError(f"{p}: line {body[k][0]}, column time_s: {t[k]:g} is earlier than "
                             f"the row before ({t[k - 1]:g}); expected non-decreasing times")
    if t[0] < 0:
        raise RecordingError(f"{p}: line {body[0][0]}, column time_s: {t[0]:g} is negative "
                             "(expected seconds since the Unix epoch, or since the start)")
    return out


def _poses(cols: dict[str, np.ndarray], prefix: str, rows: np.ndarray) -> PoseArrays:
    pos = np.stack([cols[f"{prefix}_{c}"][rows] for c in ("x_mm", "y_mm", "z_mm")], 1) / 1000
    quat = np.stack([cols[f"{prefix}_{c}"][rows] for c in ("qx", "qy", "qz", "qw")], 1)
    ok = np.all(np.isfinite(pos), 1) & np.all(np.isfinite(quat), 1)
    t = cols["time_s"][rows]
    return PoseArrays(t, t - cols["time_s"][0], rows.astype(np.int64), pos, quat, ok,
                      np.zeros(len(rows)))


def import_samples_csv(csv_path: str | Path, out: str | Path, rig: Any,
                       command: str | None = None) -> ImportReport:
    """Convert a samples-table CSV into a recording at ``out`` (temp file + rename).

    Motive's clock is unknown for foreign data: motive_time_s = time since the first row;
    frame_number = row index (0-based).
    """
    cols = read_samples_csv(csv_path)
    out = Path(out)
    tmp = out.with_name(out.name + ".tmp")
    n = len(cols["time_s"])
    theta = np.stack([cols[c] for c in THETA_COLS], 1)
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
    try:
        with RecordingWriter(tmp, rig=rig, command=command, metadata=meta,
                             background_flush=False) as w:
            bp = {name: np.stack([cols[f"{pre}_{c}"] for c in BODY_COLS], 1)
                  for pre, name in (("base", base_name), ("platform", plat_name))}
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
                moving = prev_theta is not None and bool(np.any(theta[i] != prev_theta))
                w.write_servo_state(t, theta[i], pulses[i], moving)
                prev_theta = theta[i]
                if speed is not None and np.isfinite(speed[i]) and speed[i] != prev_speed \
                        and "speed_rpm" not in meta:
                    w.write_servo_targets(t, theta[i], pulses[i], float(speed[i]))
                    prev_speed = speed[i]
            if "state" in cols:
                st = cols["state"]
                summaries = []
                for idx in np.unique(st[st >= 0]).tolist():
                    rows = np.flatnonzero(st == idx)
                    summaries.append(sweep_state_summary(
                        idx, theta[rows].mean(axis=0), _poses(cols, "base", rows),
                        _poses(cols, "platform", rows), status="settled",
                        t_settled_s=float(cols["time_s"][rows[0]])))
                for s in sorted(summaries, key=lambda s: (s["t_end_s"], s["index"])):
                    w.write_sweep_state(s)
                states = len(summaries)
        os.replace(tmp, out)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    names = [*HEADER, *(c for c in OPTIONAL if c in cols)]
    return ImportReport(n, states, tuple(names))


def rig_for_recording(rec: Recording, config: str | Path | None) -> Any:
    """The rig to interpret ``rec`` with: ``config`` when given, else the rig.toml
    attached to the recording, else the usual lookup (./configs/rig.toml, built-in). The
    same order as ``hsa evaluate`` (an attached rig.toml that does not parse counts as
    none); ``hsa fit`` differs only in refusing a bad attached rig."""
    import tomllib

    from hsa_cli.errors import ConfigError
    from hsa_cli.model import Rig, load_rig

    if config is not None or not rec.rig_toml:
        return load_rig(config)
    try:
        return Rig.from_dict(tomllib.loads(rec.rig_toml), f"{rec.path} (attached rig.toml)",
                             rec.rig_toml)
    except (tomllib.TOMLDecodeError, ConfigError):
        return load_rig(None)
