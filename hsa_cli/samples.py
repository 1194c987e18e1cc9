"""Recordings as evaluation samples: which files a list of paths and folders means, whether
a recording is a complete run, and one recording -> :class:`hsa_cli.evaluation.Samples`
(servo angles aligned to every motion-capture sample of a run; one sample per settled state
of a sweep). Shared by `hsa evaluate` and `hsa fit --validate`."""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from hsa_cli import evaluation as ev
from hsa_cli.errors import HsaError, InputError, RecordingError
from hsa_cli.model import Rig


def recording_paths(inputs: list[Path]) -> tuple[list[Path], bool]:
    """Expand folders to their *.mcap files (sorted); returns (paths, any folder given)."""
    paths: list[Path] = []
    folder = False
    for p in inputs:
        if p.is_dir():
            folder = True
            found = sorted(q for q in p.iterdir() if q.suffix == ".mcap" and q.is_file())
            if not found:
                raise InputError(f"{p}: folder holds no .mcap recordings")
            paths += found
        elif p.is_file():
            paths.append(p)
        else:
            raise InputError(f"{p}: no such recording file or folder")
    return paths, folder


_FALSE = ("false", "0", "no")


def incomplete_reason(rec: Any) -> str | None:
    """Why a recording is an incomplete run, or None when it is complete (or not a run).

    ``hsa play`` ends every recording with an ``hsa.play`` metadata record whose
    ``completed`` is false when the trajectory was interrupted (Ctrl-C, SIGTERM, a fault);
    a play recording without that record that had to be recovered was cut short by a
    crash. Sweeps and logs have no plan a sample could be missing from: never incomplete.
    """
    records = getattr(rec, "metadata_records", {}) or {}
    play = records.get("hsa.play")
    meta = getattr(rec, "metadata", {}) or {}
    if play is not None:
        if str(play.get("completed", "")).strip().lower() not in _FALSE:
            return None
        done = play.get("keyframes_completed")
        total = meta.get("keyframes")
        if done is not None and total is not None:
            return f"interrupted hsa play: {done} of {total} keyframes"
        return "interrupted hsa play (completed = false)"
    if "trajectory" in meta and getattr(rec, "recovered", None) is not None:
        return "hsa play cut short by a crash (recovered file, no completion record)"
    return None


def speed_of(rec: Any) -> float:
    raw = rec.metadata.get("speed_rpm")
    if raw in (None, "", "null", "none"):
        return math.nan
    try:
        v = float(raw)
    except ValueError:
        return math.nan
    return v if v > 0 else math.nan


def state_samples(rec: Any, speed: float, source: int) -> ev.Samples:
    """A sweep recording: every settled state with complete mean poses is one sample."""
    rows = []
    for st in rec.sweep_states:
        if st.get("status") != "settled":
            continue
        try:
            vals = (
                st["theta_deg"],
                st["base"]["position_m"],
                st["base"]["quat_xyzw"],
                st["platform"]["position_m"],
                st["platform"]["quat_xyzw"],
            )
            arr = [np.array(v, dtype=float) for v in vals]
        except (KeyError, TypeError, ValueError):
            continue
        if all(np.all(np.isfinite(a)) for a in arr):
            t = st.get("t_settled_s") or st.get("t_start_s") or float(st.get("index", 0))
            rows.append((float(t), *arr))
    if not rows:
        raise RecordingError(
            f"{rec.path}: sweep recording without a settled state with both bodies' mean poses"
        )
    cols = list(zip(*rows, strict=True))
    return ev.samples_from_states(
        np.array(cols[0]),
        np.stack(cols[1]),
        np.stack(cols[2]),
        np.stack(cols[3]),
        np.stack(cols[4]),
        np.stack(cols[5]),
        speed_rpm=speed,
        source=source,
    )


@dataclass(frozen=True, eq=False)  # arrays: == is identity
class RunArrays:
    """What the samples of a run (a play or log recording) are made of, taken out of its
    :class:`~hsa_cli.recording.Recording`: the base and platform poses (time (N,) s, pairing
    key (N,), position (N, 3) m, quaternion (N, 4) xyzw, tracking valid (N,)) and the servo
    angles (time (M,) s, theta (M, 4) deg). With these in hand the recording can be closed,
    its index and decoded topics (and the columns the samples do not need) dropped, before
    :meth:`samples` builds the samples."""

    path: Path
    speed_rpm: float
    base_time_s: np.ndarray
    base_key: np.ndarray
    base_position_m: np.ndarray
    base_quat_xyzw: np.ndarray
    base_valid: np.ndarray
    platform_key: np.ndarray
    platform_position_m: np.ndarray
    platform_quat_xyzw: np.ndarray
    platform_valid: np.ndarray
    servo_time_s: np.ndarray
    servo_theta_deg: np.ndarray

    def samples(self, source: int, lag_s: float = 0.0) -> tuple[ev.Samples, ev.SampleCounts]:
        """``evaluation.samples_from_streams`` of these arrays (errors name the file)."""
        try:
            return ev.samples_from_streams(
                self.base_time_s,
                self.base_key,
                self.base_position_m,
                self.base_quat_xyzw,
                self.base_valid,
                self.platform_key,
                self.platform_position_m,
                self.platform_quat_xyzw,
                self.platform_valid,
                self.servo_time_s,
                self.servo_theta_deg,
                speed_rpm=self.speed_rpm,
                source=source,
                lag_s=lag_s,
            )
        except HsaError as exc:
            raise type(exc)(f"{self.path}: {exc}") from None


def run_arrays(rec: Any, rig: Rig) -> RunArrays:
    """The arrays of a run recording's samples (:class:`RunArrays`); refuses a recording
    without both of the rig's bodies or without servo angles."""
    for body in (rig.base_body, rig.platform_body):
        if body not in rec.bodies():
            raise RecordingError(
                f"{rec.path}: no poses of rigid body '{body}' (has: "
                f"{', '.join(rec.bodies()) or 'none'}); expected both the base and the "
                "platform bodies named in the rig's [mocap]"
            )
    servo = rec.servo_state
    if len(servo) == 0:
        raise RecordingError(
            f"{rec.path}: no servo angles (hsa.ServoState on /servo/state); "
            "expected a recording made by hsa play, or hsa log with --port"
        )
    b, p = rec.pose(rig.base_body), rec.pose(rig.platform_body)
    bkey, pkey = b.frame_number, p.frame_number
    if np.any(bkey < 0) or np.any(pkey < 0):  # no frame numbers: pair by receive time
        bkey, pkey = np.round(b.time_s * 1e6), np.round(p.time_s * 1e6)
    return RunArrays(
        Path(rec.path),
        speed_of(rec),
        b.time_s,
        bkey,
        b.position_m,
        b.quat_xyzw,
        b.tracking_valid,
        pkey,
        p.position_m,
        p.quat_xyzw,
        p.tracking_valid,
        servo.time_s,
        servo.theta_deg,
    )


def samples_from_recording(
    rec: Any, rig: Rig, source: int, lag_s: float = 0.0
) -> tuple[ev.Samples, ev.SampleCounts, str]:
    """Samples of one recording and how many were left out; kind is 'sweep' or 'run'."""
    if rec.sweep_states:
        s = state_samples(rec, speed_of(rec), source)
        return s, ev.SampleCounts(paired=len(s)), "sweep"
    s, counts = run_arrays(rec, rig).samples(source, lag_s)
    return s, counts, "run"
