"""The sweep's adapters to the recording layer, kept out of the sweep core (hsa_cli.sweep
imports no recording and no mcap): what the CLI layer (and tests, benches) inject.

* :func:`state_summary` - a ``StateSummarizer``: one state's hsa.SweepState message from
  its recorded window of ``MocapFrame`` (hsa_cli.recording.summary's mean poses).
* :func:`pose_arrays` - one body's samples in a list of frames as ``PoseArrays``.
* :func:`resume_piece` / :func:`read_resume_pieces` - what ``--resume`` recordings hold,
  as the plain :class:`hsa_cli.sweep_pieces.SweepPiece` data the core checks and merges.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from hsa_cli.mocap import MocapFrame
from hsa_cli.recording import PoseArrays, Recording, read_recording, sweep_state_summary
from hsa_cli.sweep_pieces import SweepPiece


def pose_arrays(frames: Sequence[MocapFrame], body: str) -> PoseArrays:
    """One body's samples in ``frames`` as PoseArrays (a frame without the body is an
    untracked NaN sample, so it counts against the valid fraction)."""
    n = len(frames)
    pos = np.full((n, 3), np.nan)
    quat = np.full((n, 4), np.nan)
    valid = np.zeros(n, bool)
    err = np.full(n, np.nan)
    for i, f in enumerate(frames):
        p = f.bodies.get(body)
        if p is not None:
            pos[i], quat[i], valid[i], err[i] = (
                p.position_m,
                p.quat_xyzw,
                p.tracking_valid,
                p.mean_error_m,
            )
    return PoseArrays(
        np.array([f.host_time_s for f in frames], float),
        np.array([f.motive_time_s for f in frames], float),
        np.array([f.frame_number for f in frames], np.int64),
        pos,
        quat,
        valid,
        err,
    )


def state_summary(
    index: int,
    theta_deg: np.ndarray,
    frames: Sequence[MocapFrame],
    *,
    base_body: str,
    platform_body: str,
    **fields: Any,
) -> dict[str, Any]:
    """The hsa.SweepState message for one state from its recorded window ``frames``
    (``fields``: status, reason, attempts, t_start_s, t_settled_s, t_end_s and extras).

    Both poses are kept: ``window_mean`` holds the plain means of the window's samples
    (base and platform); ``base``/``platform`` hold what the fit uses by default, the
    same means, except the platform's position and orientation are the predictive
    settle's estimate when ``platform_estimate`` ({"position_m": [3], "quat_xyzw": [4]},
    SettleOutcome.estimate) is given (its spreads and valid fraction stay the window's).
    """
    estimate = fields.pop("platform_estimate", None)
    summary = sweep_state_summary(
        index,
        theta_deg,
        pose_arrays(frames, base_body),
        pose_arrays(frames, platform_body),
        **fields,
    )
    summary["window_mean"] = {
        "base": dict(summary["base"]),
        "platform": dict(summary["platform"]),
    }
    if estimate is not None:
        summary["platform"] = {
            **summary["platform"],
            "position_m": [float(v) for v in estimate["position_m"]],
            "quat_xyzw": [float(v) for v in estimate["quat_xyzw"]],
        }
    return summary


def resume_piece(rec: Recording, label: str | None = None) -> SweepPiece:
    """A read recording as a SweepPiece (``label`` defaults to its path)."""
    _first, last = rec.time_range_s
    return SweepPiece.from_metadata(
        label if label is not None else str(rec.path),
        dict(rec.metadata),
        list(rec.sweep_states),
        last_time_s=float(last) if math.isfinite(last) else None,
    )


def read_resume_pieces(paths: Sequence[Path]) -> list[SweepPiece]:
    """Read each ``--resume`` recording (labelled by its path as given)."""
    return [resume_piece(read_recording(p), str(p)) for p in paths]
