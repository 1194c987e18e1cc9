"""Sweep-state summaries (hsa.SweepState): the mean poses of one settled state.

Shared by the sweep (which writes one per state) and ``hsa import csv`` (rows of one
``state`` index become one summary); read back by the fit.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from hsa_cli.pose_window import mean_pose
from hsa_cli.recording.arrays import PoseArrays
from hsa_cli.rotations import mean_quat_xyzw as mean_quaternion_xyzw
from hsa_cli.rotations import rotation_angle_rad as rotation_angles_rad

__all__ = [
    "STATUSES",
    "body_summary",
    "mean_quaternion_xyzw",
    "rotation_angles_rad",
    "sweep_state_arrays",
    "sweep_state_summary",
]

STATUSES = ("settled", "timeout", "bad")


def body_summary(pose: PoseArrays) -> dict[str, Any]:
    """Mean and spread of one body's samples (``pose_window.mean_pose``: tracking-valid,
    finite samples with a quaternion of norm > 0.5, the rule ``hsa fit --raw`` uses too).

    position_m (3,) mean; quat_xyzw (4,) eigenvector mean; position_sd_m (3,) sample
    standard deviation (ddof 1; 0 for one sample); rotation_sd_rad RMS angle from the
    mean; valid_fraction of all given samples. NaN where there is nothing to average.
    """
    w = mean_pose(pose.position_m, pose.quat_xyzw, pose.tracking_valid)
    return {
        "position_m": w.position_m.tolist(),
        "quat_xyzw": w.quat_xyzw.tolist(),
        "position_sd_m": w.position_sd_m.tolist(),
        "rotation_sd_rad": w.rotation_sd_rad,
        "valid_fraction": w.valid_fraction,
    }


def _t(v: float | None) -> float | None:
    return None if v is None or not math.isfinite(float(v)) else float(v)


def sweep_state_summary(
    index: int,
    theta_deg: Any,
    base: PoseArrays,
    platform: PoseArrays,
    status: str = "settled",
    reason: str = "",
    attempts: int = 1,
    t_start_s: float | None = None,
    t_settled_s: float | None = None,
    t_end_s: float | None = None,
    **extra: Any,
) -> dict[str, Any]:
    """An hsa.SweepState message for state ``index`` with commanded ``theta_deg`` (4,).

    ``base``/``platform`` are the samples of the averaging window. Times are epoch s; when
    t_start_s / t_end_s are not given they default to the first / last sample time.
    n_samples = the larger of the two bodies' sample counts. ``extra`` keys are kept.
    """
    if status not in STATUSES:
        raise ValueError(f"status {status!r}, expected one of {', '.join(STATUSES)}")
    theta = np.asarray(theta_deg, dtype=float).reshape(-1)
    if theta.shape != (4,):
        raise ValueError(f"theta_deg has {theta.size} values, expected 4 (A, B, C, D)")
    times = np.concatenate([base.time_s, platform.time_s])
    if t_start_s is None and times.size:
        t_start_s = float(times.min())
    if t_end_s is None and times.size:
        t_end_s = float(times.max())
    return {
        "index": int(index),
        "theta_deg": theta.tolist(),
        "status": status,
        "reason": str(reason),
        "attempts": int(attempts),
        "t_start_s": _t(t_start_s),
        "t_settled_s": _t(t_settled_s),
        "t_end_s": _t(t_end_s),
        "n_samples": int(max(len(base), len(platform))),
        "base": body_summary(base),
        "platform": body_summary(platform),
        **extra,
    }


def sweep_state_arrays(states: list[dict[str, Any]]) -> dict[str, np.ndarray]:
    """Stack S sweep-state messages into arrays (None -> NaN) for fitting.

    index (S,) int; theta_deg (S, 4); status (S,) str; attempts (S,) int; n_samples (S,);
    {base,platform}_position_m (S, 3); _quat_xyzw (S, 4); _position_sd_m (S, 3);
    _rotation_sd_rad (S,); _valid_fraction (S,).
    """

    def num(v: Any) -> float:
        return math.nan if v is None else float(v)

    def vec(v: Any, n: int) -> list[float]:
        return [num(x) for x in v] if isinstance(v, list) and len(v) == n else [math.nan] * n

    out: dict[str, np.ndarray] = {
        "index": np.array([int(s.get("index", -1)) for s in states], np.int64),
        "theta_deg": np.array([vec(s.get("theta_deg"), 4) for s in states]).reshape(-1, 4),
        "status": np.array([str(s.get("status", "")) for s in states]),
        "attempts": np.array([int(s.get("attempts", 0)) for s in states], np.int64),
        "n_samples": np.array([int(s.get("n_samples", 0)) for s in states], np.int64),
    }
    for body in ("base", "platform"):
        b = [s.get(body) or {} for s in states]
        out[f"{body}_position_m"] = np.array([vec(x.get("position_m"), 3) for x in b]).reshape(
            -1, 3
        )
        out[f"{body}_quat_xyzw"] = np.array([vec(x.get("quat_xyzw"), 4) for x in b]).reshape(-1, 4)
        out[f"{body}_position_sd_m"] = np.array(
            [vec(x.get("position_sd_m"), 3) for x in b]
        ).reshape(-1, 3)
        out[f"{body}_rotation_sd_rad"] = np.array([num(x.get("rotation_sd_rad")) for x in b])
        out[f"{body}_valid_fraction"] = np.array([num(x.get("valid_fraction")) for x in b])
    return out
