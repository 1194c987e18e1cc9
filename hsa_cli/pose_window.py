"""The mean pose of one rigid body over a window of samples (pure numpy).

One rule for both places that average poses: the sweep's per-state summary
(``recording.summary.body_summary``, what every hsa.SweepState records) and ``hsa fit
--raw`` (``fitting.window_pose``, the same mean recomputed from a state's raw frames).

A sample counts when its tracking is valid, its position and quaternion are finite and the
quaternion's norm exceeds ``MIN_QUAT_NORM`` (0.5): Motive sends unit quaternions, and a zero
one (a body reported while lost) cannot be normalised. The mean quaternion is
``rotations.mean_quat_xyzw`` (eigenvector mean, majority sign).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from hsa_cli.rotations import mean_quat_xyzw, rotation_angle_rad

MIN_QUAT_NORM = 0.5  # below this a "quaternion" is not a rotation (e.g. all zeros)


@dataclass(frozen=True, eq=False)  # arrays: == is identity
class WindowPose:
    """One body's pose over a window: mean position (3,) m, mean quaternion (4,) xyzw,
    position_sd_m (3,) sample standard deviation (ddof 1; zeros for one sample),
    rotation_sd_rad (RMS angle from the mean), n_valid samples used of n_samples in the
    window. With no valid sample every value is NaN and n_valid 0."""

    position_m: np.ndarray
    quat_xyzw: np.ndarray
    position_sd_m: np.ndarray
    rotation_sd_rad: float
    n_valid: int
    n_samples: int

    @property
    def valid_fraction(self) -> float:
        """n_valid / n_samples; NaN for an empty window (nothing to say)."""
        return self.n_valid / self.n_samples if self.n_samples else math.nan


def valid_samples(
    position_m: np.ndarray, quat_xyzw: np.ndarray, tracking_valid: np.ndarray
) -> np.ndarray:
    """(N,) bool: tracked, finite, and a quaternion of norm > ``MIN_QUAT_NORM``.

    position_m (N, 3), quat_xyzw (N, 4), tracking_valid (N,) bool.
    """
    pos = np.asarray(position_m, dtype=float).reshape(-1, 3)
    quat = np.asarray(quat_xyzw, dtype=float).reshape(-1, 4)
    return (
        np.asarray(tracking_valid, dtype=bool).reshape(-1)
        & np.all(np.isfinite(pos), axis=1)
        & np.all(np.isfinite(quat), axis=1)
        & (np.linalg.norm(quat, axis=1) > MIN_QUAT_NORM)
    )


def mean_pose(
    position_m: np.ndarray, quat_xyzw: np.ndarray, tracking_valid: np.ndarray
) -> WindowPose:
    """Mean and spread of all the given samples that count (:func:`valid_samples`).

    position_m (N, 3) m, quat_xyzw (N, 4) xyzw, tracking_valid (N,) bool.
    """
    pos = np.asarray(position_m, dtype=float).reshape(-1, 3)
    quat = np.asarray(quat_xyzw, dtype=float).reshape(-1, 4)
    n = pos.shape[0]
    ok = valid_samples(pos, quat, tracking_valid)
    k = int(np.count_nonzero(ok))
    if k == 0:
        nan3 = np.full(3, math.nan)
        return WindowPose(nan3, np.full(4, math.nan), nan3.copy(), math.nan, 0, n)
    p, q = pos[ok], quat[ok]
    mean_q = mean_quat_xyzw(q)
    ang = rotation_angle_rad(q, mean_q)
    return WindowPose(
        p.mean(axis=0),
        mean_q,
        p.std(axis=0, ddof=1) if k > 1 else np.zeros(3),
        float(np.sqrt(np.mean(ang**2))),
        k,
        n,
    )


def window_pose(
    time_s: np.ndarray,
    position_m: np.ndarray,
    quat_xyzw: np.ndarray,
    tracking_valid: np.ndarray,
    t_from_s: float,
    t_to_s: float,
) -> WindowPose:
    """:func:`mean_pose` of the samples with ``t_from_s <= time_s <= t_to_s``.

    time_s (N,) s, position_m (N, 3) m, quat_xyzw (N, 4), tracking_valid (N,) bool.
    """
    t = np.asarray(time_s, dtype=float).reshape(-1)
    inside = (t >= t_from_s) & (t <= t_to_s)
    return mean_pose(
        np.asarray(position_m, dtype=float).reshape(-1, 3)[inside],
        np.asarray(quat_xyzw, dtype=float).reshape(-1, 4)[inside],
        np.asarray(tracking_valid, dtype=bool).reshape(-1)[inside],
    )
