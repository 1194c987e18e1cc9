"""Keyframe trajectories for ``hsa play``: TOML files in ``configs/trajectories/``.

File format (``schema_version = 1``)::

    schema_version = 1
    name = "composite"                  # optional, defaults to the file's stem
    description = "..."                 # optional

    [[keyframe]]
    label = "neutral"                   # optional, shown in progress and errors
    theta_deg = [90, 90, 90, 90]        # servo angles A, B, C, D (deg), required
    time_s = 0.0                        # EITHER absolute time from the start (s) ...
    # duration_s = 4.0                  # ... OR time since the previous keyframe (s)
    hold_s = 0.0                        # optional extra dwell after arriving (s)

Every keyframe gives either ``time_s`` or ``duration_s``, and one file uses only one of the
two. With ``time_s`` the first keyframe is at 0 and times increase strictly; with
``duration_s`` the first keyframe's duration is the time allowed to reach it from wherever
the servos are, and every later duration is positive.

Meaning when played: keyframe k is commanded when segment k starts; the servos move to it
at the run's speed limit (the Maestro's, or host-side stepping below ~6 RPM); the segment
ends when its nominal duration has passed *and* the servos have arrived, then ``hold_s``
is waited. So the file sets the pace at fast servo speeds, and the servo speed sets it at
slow ones (the paper ran the same composite movement from 0.15 to 30 RPM).
"""

from __future__ import annotations

from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from hsa_cli.config_check import VALUE, Schema, check_keys, check_number
from hsa_cli.errors import ConfigError, SafetyError
from hsa_cli.model import (
    MAX_SEGMENT_S,
    THETA_RANGE_DEG,
    parse_toml,
    read_config_text,
)

BUILTIN_DIR = ("data", "trajectories")
# The keys a trajectory file may have (config_check.check_keys, as for rig/model/sim files);
# each [[keyframe]] table is checked against KEYFRAME_KEYS, its label naming the keyframe.
TRAJECTORY_KEYS: Schema = dict.fromkeys(
    ("schema_version", "name", "description", "keyframe"), VALUE
)
KEYFRAME_KEYS: Schema = dict.fromkeys(
    ("label", "theta_deg", "time_s", "duration_s", "hold_s"), VALUE
)
DEG_PER_S_PER_RPM = 6.0  # 1 RPM = 360 deg / 60 s


@dataclass(frozen=True)
class Trajectory:
    """A validated keyframe trajectory.

    times_s (K,): nominal time of each keyframe from the start (the first is its duration
    from the start when the file used durations, else 0); theta_deg (K, 4); hold_s (K,);
    labels: K names.
    """

    name: str
    description: str
    times_s: np.ndarray
    theta_deg: np.ndarray
    hold_s: np.ndarray
    labels: tuple[str, ...]
    source: str = "<memory>"

    def __len__(self) -> int:
        return int(self.times_s.size)

    @property
    def segment_durations_s(self) -> np.ndarray:
        """(K,) nominal duration of each segment (segment k ends at keyframe k)."""
        return np.diff(self.times_s, prepend=0.0)

    @property
    def nominal_duration_s(self) -> float:
        """Duration when the servos are never the limit: last time plus all holds."""
        return float(self.times_s[-1] + self.hold_s.sum()) if len(self) else 0.0

    def expected_duration_s(
        self, speed_rpm: float, start_theta_deg: np.ndarray | None = None
    ) -> float:
        """Duration at a servo speed limit: each segment lasts the longer of its nominal
        time and the largest servo travel divided by the speed (plus its hold)."""
        start = self.theta_deg[0] if start_theta_deg is None else np.asarray(start_theta_deg)
        prev = np.vstack([np.asarray(start, dtype=float)[None, :], self.theta_deg[:-1]])
        travel_deg = np.max(np.abs(self.theta_deg - prev), axis=1)
        move_s = travel_deg / (float(speed_rpm) * DEG_PER_S_PER_RPM)
        return float(np.sum(np.maximum(self.segment_durations_s, move_s)) + self.hold_s.sum())

    def check_range(self, theta_min_deg: float, theta_max_deg: float) -> None:
        """Refuse a trajectory that leaves the rig's allowed angle range (before any move)."""
        bad = (self.theta_deg < theta_min_deg) | (self.theta_deg > theta_max_deg)
        if bad.any():
            k, j = (int(v) for v in np.argwhere(bad)[0])
            raise SafetyError(
                f"{self.source}: keyframe {k + 1} ({self.labels[k]}) theta_deg[{j}] = "
                f"{self.theta_deg[k, j]:g}, expected {theta_min_deg:g}..{theta_max_deg:g} deg "
                "(the rig's servos.theta_min_deg..theta_max_deg)"
            )


def _number(v: Any, where: str, key: str, **limits: Any) -> float:
    """A finite TOML number (not a bool or string) within ``limits`` (see check_number)."""
    return check_number(v, where, key, **limits)


def trajectory_from_dict(
    data: dict[str, Any], label: str, default_name: str = "trajectory"
) -> Trajectory:
    """Validate a parsed trajectory TOML; every error names the file, keyframe and key."""
    version = data.get("schema_version", 1)
    if isinstance(version, bool) or not isinstance(version, int) or version != 1:
        raise ConfigError(f"{label}: key 'schema_version' = {version!r}, expected 1")
    check_keys(data, label, TRAJECTORY_KEYS)
    name = data.get("name", default_name)
    desc = data.get("description", "")
    if not isinstance(name, str) or not isinstance(desc, str):
        raise ConfigError(f"{label}: keys 'name' and 'description' must be strings")
    frames = data.get("keyframe")
    if not isinstance(frames, list) or not frames:
        raise ConfigError(
            f"{label}: missing [[keyframe]] tables (expected at least one "
            "keyframe with theta_deg and time_s or duration_s)"
        )
    mode: str | None = None
    times, thetas, holds, labels = [], [], [], []
    t_prev = 0.0
    for k, kf in enumerate(frames):
        where = f"{label}: keyframe {k + 1}"
        if not isinstance(kf, dict):
            raise ConfigError(f"{where}: expected a [[keyframe]] table")
        check_keys(kf, where, KEYFRAME_KEYS)
        kl = kf.get("label", f"keyframe {k + 1}")
        if not isinstance(kl, str):
            raise ConfigError(f"{where}: key 'label' = {kl!r}, expected a string")
        where = f"{label}: keyframe {k + 1} ({kl})"
        th = kf.get("theta_deg")
        if not isinstance(th, list) or len(th) != 4:
            raise ConfigError(
                f"{where}: key 'theta_deg' = {th!r}, expected 4 angles in deg (A, B, C, D)"
            )
        thetas.append(
            [
                _number(
                    v, where, "theta_deg", lo=THETA_RANGE_DEG[0], hi=THETA_RANGE_DEG[1], unit="deg"
                )
                for v in th
            ]
        )
        has_t, has_d = "time_s" in kf, "duration_s" in kf
        if has_t == has_d:
            raise ConfigError(f"{where}: give exactly one of 'time_s' or 'duration_s'")
        this = "time_s" if has_t else "duration_s"
        if mode is None:
            mode = this
        elif mode != this:
            raise ConfigError(
                f"{where}: key '{this}' but earlier keyframes use '{mode}'; "
                "expected one of the two throughout the file"
            )
        if this == "time_s":
            v = _number(kf[this], where, this, lo=0.0, unit="s")
            if k > 0 and v - t_prev > MAX_SEGMENT_S:
                raise ConfigError(
                    f"{where}: key 'time_s' = {v:g}, expected at most "
                    f"{MAX_SEGMENT_S:g} s (24 h) after the previous keyframe's "
                    f"{t_prev:g} s"
                )
        else:
            v = _number(kf[this], where, this, lo=0.0, hi=MAX_SEGMENT_S, unit="s")
        if this == "time_s":
            if k == 0 and v != 0.0:
                raise ConfigError(
                    f"{where}: key 'time_s' = {v:g}, expected 0 for the first keyframe"
                )
            if k > 0 and v <= t_prev:
                raise ConfigError(
                    f"{where}: key 'time_s' = {v:g}, expected more than the "
                    f"previous keyframe's {t_prev:g} s"
                )
            t = v
        else:
            if v < 0 or (k > 0 and v == 0):
                raise ConfigError(
                    f"{where}: key 'duration_s' = {v:g}, expected a positive duration in s"
                )
            t = t_prev + v
        hold = _number(kf.get("hold_s", 0.0), where, "hold_s", lo=0.0, hi=MAX_SEGMENT_S, unit="s")
        times.append(t)
        holds.append(hold)
        labels.append(kl)
        t_prev = t
    return Trajectory(
        name, desc, np.array(times), np.array(thetas), np.array(holds), tuple(labels), label
    )


def builtin_trajectory_names() -> list[str]:
    """Names of the trajectories shipped in the package (``hsa play composite``)."""
    folder = resources.files("hsa_cli").joinpath(*BUILTIN_DIR)
    return sorted(p.name[:-5] for p in folder.iterdir() if p.name.endswith(".toml"))


def load_trajectory(spec: str | Path) -> Trajectory:
    """A trajectory by path, or by name: ``./configs/trajectories/NAME.toml`` if present,
    else the built-in copy (``composite``). Files are read like every config file: a folder,
    a FIFO or device, or more than 1 MiB is a one-line ConfigError (model.read_config_text)."""
    p = Path(spec)
    what = "keyframe trajectory"
    if p.exists() or p.is_symlink():
        label, text = str(p), read_config_text(p, what)
    elif p.suffix == ".toml" or len(p.parts) > 1:
        raise ConfigError(
            f"{p}: no such trajectory file (expected a TOML keyframe file or "
            f"one of: {', '.join(builtin_trajectory_names())})"
        )
    else:
        local = Path("configs") / "trajectories" / f"{spec}.toml"
        if local.exists() or local.is_symlink():
            label, text = str(local), read_config_text(local, what)
        elif str(spec) in builtin_trajectory_names():
            label = f"<built-in trajectory {spec}>"
            text = (
                resources.files("hsa_cli")
                .joinpath(*BUILTIN_DIR, f"{spec}.toml")
                .read_text(encoding="utf-8")
            )
        else:
            raise ConfigError(
                f"trajectory '{spec}': no such file or built-in name (expected a "
                f"path or one of: {', '.join(builtin_trajectory_names())})"
            )
    data = parse_toml(text, label)
    return trajectory_from_dict(data, label, default_name=p.stem)
