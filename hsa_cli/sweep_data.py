"""Sweep recordings as fit data: the states of one (possibly resumed) sweep merged by state
index, left out when not settled or poorly tracked, and the observed HSA lengths and
platform poses in frame B (docs/fitting.md). Pure functions and small classes: nothing is
printed; what a command should tell its user comes back as ``notices``.

The pieces of a resumed sweep are merged by THE rule :func:`merge_sweep_pieces` (defined in
hsa_cli.sweep_pieces, re-exported here with :class:`SweepPiece` and :class:`MergedSweep`),
the one `hsa fit`, `hsa merge` and `hsa sweep --resume` use: pieces in the order given, a
settled state beats an unsettled one (timeout, bad), among equals the later record wins; a
sweep piece with no completed state is left out with a notice (when other pieces are
given), and the same index at other angles is an error.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from hsa_cli import fitting
from hsa_cli.errors import FitError, InputError, RecordingError
from hsa_cli.model import Rig
from hsa_cli.rig_choice import rig_for_sweep, sha256_file

# the one piece type and merge rule of a sweep's pieces (hsa merge imports them from here)
from hsa_cli.sweep_pieces import MergedSweep as MergedSweep
from hsa_cli.sweep_pieces import SweepPiece as SweepPiece
from hsa_cli.sweep_pieces import merge_sweep_pieces as merge_sweep_pieces


@dataclass
class StateCounts:
    """How many sweep-state records were seen and why some were left out."""

    records: int = 0  # sweep-state messages in all files
    # records that lost to another record of their index (merge_sweep_pieces' rule)
    duplicates_replaced: int = 0
    unique: int = 0
    not_settled: int = 0  # status timeout / bad
    low_tracking: int = 0  # valid_fraction below the threshold or no pose
    used: int = 0
    by_status: dict[str, int] = field(default_factory=dict)
    # The sweep's grid size from the recordings' metadata (sweep_states_planned +
    # sweep_states_skipped of each piece); None when no file says (hsa import csv, old files).
    planned: int | None = None

    @property
    def missing(self) -> int | None:
        """Planned states no given file recorded (an interrupted sweep not resumed)."""
        return None if self.planned is None else max(self.planned - self.unique, 0)

    def as_dict(self) -> dict[str, Any]:
        return {
            "records": self.records,
            "duplicates_replaced": self.duplicates_replaced,
            "unique": self.unique,
            "not_settled": self.not_settled,
            "low_tracking": self.low_tracking,
            "used": self.used,
            "by_status": dict(self.by_status),
            "planned": self.planned,
            "missing": self.missing,
        }


@dataclass
class SweepData:
    """The usable states, in index order: theta (N, 4) deg, observed lengths (N, 4) mm and
    platform positions (N, 3) mm in frame B."""

    index: np.ndarray
    theta_deg: np.ndarray
    lengths_mm: np.ndarray
    position_mm: np.ndarray
    counts: StateCounts
    rig: Rig
    rig_origin: str
    inputs: list[dict[str, Any]]
    rotation: np.ndarray | None = None  # (N, 3, 3) rotation of P in B
    notices: list[str] = field(default_factory=list)  # to tell the user (pieces left out)

    def observations(self) -> fitting.SweepObservations:
        """The states as the fit's candidates need them (lengths for any rigid end)."""
        rot = (
            self.rotation
            if self.rotation is not None
            else np.tile(np.eye(3), (len(self.index), 1, 1))
        )
        h = self.rig.handedness
        return fitting.SweepObservations(
            self.theta_deg, rot, self.position_mm, self.rig.d_mm, (h[0], h[1], h[2], h[3])
        )


def _vec(d: Any, key: str, n: int) -> np.ndarray:
    v = d.get(key) if isinstance(d, dict) else None
    if not isinstance(v, list) or len(v) != n:
        return np.full(n, np.nan)
    return np.array([np.nan if x is None else float(x) for x in v])


# What a fit reads from a summary (gather_states' pose_source): "estimate" the body pose
# fields (the predictive settle's estimate of the settled pose, or the window mean when the
# state was waited for), "mean" the plain window mean (window_mean; the body fields of
# summaries older than issue 15, which are that mean).
POSE_SOURCES = ("estimate", "mean")


def _summary_pose(
    state: dict[str, Any], body: str, pose_source: str = "estimate"
) -> tuple[np.ndarray, np.ndarray, float]:
    d = state.get(body) or {}
    if pose_source == "mean":
        wm = state.get("window_mean")
        if isinstance(wm, dict) and isinstance(wm.get(body), dict):
            d = wm[body]
    vf = d.get("valid_fraction") if isinstance(d, dict) else None
    return (
        _vec(d, "position_m", 3),
        _vec(d, "quat_xyzw", 4),
        float(vf) if isinstance(vf, int | float) else 0.0,
    )


def _meta_int(meta: dict[str, Any], key: str) -> int | None:
    raw = meta.get(key)
    try:
        v = int(str(raw))
    except (TypeError, ValueError):
        return None
    return v if v >= 0 else None


def planned_states(meta: dict[str, Any]) -> int | None:
    """The number of states of the whole sweep grid a recording belongs to, from its
    metadata: ``sweep_states_planned`` (this piece's plan) + ``sweep_states_skipped`` (the
    states a ``--resume`` skipped because earlier pieces had them); None if not a sweep's."""
    planned = _meta_int(meta, "sweep_states_planned")
    if planned is None:
        return None
    return planned + (_meta_int(meta, "sweep_states_skipped") or 0)


def coverage_line(data: SweepData, paths: list[str]) -> str | None:
    """One line on how much of the planned sweep the fit saw (None if no file says)."""
    c = data.counts
    if c.planned is None:
        return None
    files = " ".join(paths)
    if c.missing:
        return (
            f"incomplete sweep: recorded {c.unique} of {c.planned} states "
            f"({c.missing} never recorded); if it was interrupted and resumed, give every "
            f"piece: hsa fit {files} RESUMED.mcap ...; to record the rest: hsa sweep ... "
            f"{' '.join(f'--resume {p}' for p in paths)} --out RESUMED.mcap"
        )
    if len(paths) > 1:
        return (
            f"complete sweep: the {len(paths)} files together cover all {c.planned} planned states"
        )
    return f"complete sweep: all {c.planned} planned states recorded"


# ---------------------------------------------------------------------------------------
# Sweep recordings -> fit data


def read_sweep_recordings(paths: Sequence[Path]) -> list[Any]:
    """``read_recording`` of every path, each checked to be a file first."""
    from hsa_cli.recording import read_recording

    recs = []
    for path in paths:
        if path.is_dir():
            raise InputError(
                f"{path}: is a folder (expected sweep recordings .mcap; give the "
                f"files, e.g. {path}/*.mcap)"
            )
        if not path.is_file():
            raise InputError(f"{path}: no such file (expected a sweep recording .mcap)")
        recs.append(read_recording(path))
    return recs


def gather_states(
    paths: Sequence[Path],
    config: Path | None,
    raw: bool,
    min_valid_fraction: float,
    pose_source: str = "estimate",
) -> SweepData:
    """Read every recording, merge a resumed sweep by state index
    (:func:`merge_sweep_pieces`), choose the rig (:func:`hsa_cli.rig_choice.rig_for_sweep`),
    leave out and count states that are not settled or poorly tracked, and compute observed
    lengths/positions in frame B. Pieces left out come back in ``notices``.

    ``pose_source`` (POSE_SOURCES): "estimate" fits on each summary's body poses (the
    predictive settle's estimate where the sweep made one), "mean" on the plain window
    means. ``raw`` re-averages the raw samples of each state's window: a plain mean."""
    if pose_source not in POSE_SOURCES:
        raise InputError(f"--state-pose {pose_source!r}: expected one of {', '.join(POSE_SOURCES)}")
    paths = list(paths)
    recs = read_sweep_recordings(paths)
    counts = StateCounts()
    for rec in recs:
        n_planned = planned_states(rec.metadata)
        if n_planned is not None:
            counts.planned = max(counts.planned or 0, n_planned)
    merged = merge_sweep_pieces(
        [
            SweepPiece.from_metadata(str(p), rec.metadata, rec.sweep_states)
            for p, rec in zip(paths, recs, strict=True)
        ]
    )
    choice = rig_for_sweep(list(zip(paths, recs, strict=True)), config)
    rig = choice.rig
    inputs: list[dict[str, Any]] = []
    for fi in merged.used:
        path, rec = paths[fi], recs[fi]
        inputs.append(
            {
                "path": str(path),
                "abs_path": str(path.resolve()),
                "sha256": sha256_file(path),
                "sweep_states": len(rec.sweep_states),
                "sweep_states_planned": planned_states(rec.metadata),
            }
        )
        if getattr(rec, "recovered", None) is not None:  # a crashed sweep: say so
            inputs[-1]["recovered"] = rec.recovered.describe()
    counts.records = merged.records
    counts.duplicates_replaced = merged.duplicates_replaced
    counts.unique = len(merged.states)

    keep_idx, keep_theta, poses = [], [], []
    pose_cache: dict[tuple[int, str], Any] = {}
    for idx in sorted(merged.states):
        st, fi = merged.states[idx]
        status = str(st.get("status"))
        counts.by_status[status] = counts.by_status.get(status, 0) + 1
        if status != "settled":
            counts.not_settled += 1
            continue
        if raw:
            t0, t1 = st.get("t_settled_s"), st.get("t_end_s")
            if not (isinstance(t0, int | float) and isinstance(t1, int | float)):
                counts.low_tracking += 1
                continue
            got = []
            for body in (rig.base_body, rig.platform_body):
                key = (fi, body)
                if key not in pose_cache:
                    if body not in recs[fi].bodies():
                        raise RecordingError(
                            f"{paths[fi]}: no pose samples of rigid body '{body}' for --raw "
                            f"(found {', '.join(recs[fi].bodies()) or 'none'})"
                        )
                    pose_cache[key] = recs[fi].pose(body)
                pa = pose_cache[key]
                w = fitting.window_pose(
                    pa.time_s, pa.position_m, pa.quat_xyzw, pa.tracking_valid, float(t0), float(t1)
                )
                got.append((w.position_m, w.quat_xyzw, w.valid_fraction))
        else:
            got = [
                _summary_pose(st, "base", pose_source),
                _summary_pose(st, "platform", pose_source),
            ]
        finite = all(np.all(np.isfinite(p)) and np.all(np.isfinite(q)) for p, q, _ in got)
        if not finite or min(vf for _, _, vf in got) < min_valid_fraction:
            counts.low_tracking += 1
            continue
        keep_idx.append(idx)
        keep_theta.append(_vec(st, "theta_deg", 4))
        poses.append(got)
    counts.used = len(keep_idx)
    if not keep_idx:
        raise FitError(
            f"no usable states in {len(paths)} file(s): {counts.unique} state(s), "
            f"{counts.not_settled} not settled, {counts.low_tracking} with tracking "
            f"valid below {min_valid_fraction:g}; expected settled, tracked states"
        )
    from hsa_cli import kinematics

    bp = np.array([g[0][0] for g in poses]) * 1000.0
    bq = np.array([g[0][1] for g in poses])
    pp = np.array([g[1][0] for g in poses]) * 1000.0
    pq = np.array([g[1][1] for g in poses])
    rot, pos = kinematics.relative_pose(bp, bq, pp, pq, rig.base_offset, rig.platform_offset)
    obs = kinematics.observed_from_relative(rot, pos, rig.d_mm)
    return SweepData(
        np.array(keep_idx),
        np.array(keep_theta),
        np.asarray(obs.lengths_mm),
        np.asarray(obs.position_mm),
        counts,
        rig,
        choice.origin,
        inputs,
        rot,
        notices=merged.notices,
    )
