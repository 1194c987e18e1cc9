"""Parameters of the simulated rig (``configs/sim.toml``), loaded with errors naming file/key.

Lookup order: ``--sim-config PATH``, else ``./configs/sim.toml``, else the built-in copy in
``hsa_cli/data/sim.toml``. Every key is documented in that file and in docs/simulator.md.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from hsa_cli.errors import ConfigError
from hsa_cli.model import _Reader, read_toml

FRAME_PLACEMENTS = ("model", "motive")


@dataclass(frozen=True)
class SimConfig:
    """Every parameter of the twin (units in the names). Arrays are per HSA A, B, C, D."""

    seed: int
    hsa_spacing_mm: float
    # HSAs
    rest_length_mm: float
    rest_length_sd_mm: float
    slope_mm_per_deg: float
    slope_rel_sd: float
    offset_mm: float
    offset_sd_mm: float
    stiffness_n_per_mm: float
    stiffness_rel_sd: float
    stiffness_gain: float
    bending_stiffness_n_mm2: float
    twist_deg_per_mm: float
    creep_time_constant_s: float
    hysteresis_mm: float
    # platform
    mass_kg: float
    com_offset_mm: np.ndarray  # (3,) in P
    gravity_m_s2: float
    # servos
    servo_pulse_at_0deg_us: np.ndarray  # (4,)
    servo_us_per_deg: np.ndarray  # (4,)
    servo_pulse_offset_sd_us: float
    servo_slope_rel_sd: float
    servo_seconds_per_turn: float
    servo_deadband_us: float
    servo_theta_limits_deg: np.ndarray  # (2,)
    servo_initial_theta_deg: float
    # mocap
    mocap_rate_hz: float
    mocap_latency_s: float
    position_noise_mm: float
    rotation_noise_deg: float
    mean_error_mm: float
    frame_drop_rate: float
    untracked_fraction: float
    untracked_mean_frames: float
    frames: str
    base_position_m: np.ndarray  # (3,) in the Y-up world
    base_yaw_deg: float
    base_tilt_deg: np.ndarray  # (2,) about world x and z
    base_markers_centroid_mm: np.ndarray  # (3,) in B
    platform_markers_centroid_mm: np.ndarray  # (3,) in P
    # physics
    tick_hz: float
    resolve_tolerance_mm: float
    source: str = "<memory>"

    @property
    def d_mm(self) -> float:
        return self.hsa_spacing_mm / float(np.sqrt(2.0))

    def replace(self, **changes: Any) -> SimConfig:
        """A copy with some fields changed (tests and options such as frames="motive")."""
        from dataclasses import replace

        return replace(self, **changes)

    @classmethod
    def from_dict(cls, data: dict[str, Any], label: str) -> SimConfig:
        r = _Reader(data, label)

        def nonneg(key: str) -> float:
            v = r.number(key)
            if v < 0:
                raise ConfigError(f"{label}: key '{key}' = {v}, expected a number >= 0")
            return v

        def fraction(key: str) -> float:
            v = r.number(key)
            if not 0.0 <= v < 1.0:
                raise ConfigError(f"{label}: key '{key}' = {v}, expected a fraction in [0, 1)")
            return v

        us_per_deg = r.array("servo.us_per_deg", (4,))
        if np.any(us_per_deg == 0):
            raise ConfigError(f"{label}: key 'servo.us_per_deg' = {us_per_deg.tolist()}, "
                              "expected non-zero slopes in us per degree")
        limits = r.array("servo.theta_limits_deg", (2,))
        if limits[1] <= limits[0]:
            raise ConfigError(f"{label}: key 'servo.theta_limits_deg' = {limits.tolist()}, "
                              "expected [low, high] with high > low")
        pulses = r.array("servo.pulse_at_0deg_us", (4,))
        if np.any(pulses <= 0):
            raise ConfigError(f"{label}: key 'servo.pulse_at_0deg_us' = {pulses.tolist()}, "
                              "expected positive pulse widths in us")
        seed = r.integer("seed", lo=0, hi=2**63 - 1)
        return cls(
            seed=seed,
            hsa_spacing_mm=r.number("geometry.hsa_spacing_mm", positive=True),
            rest_length_mm=r.number("hsa.rest_length_mm", positive=True),
            rest_length_sd_mm=nonneg("hsa.rest_length_sd_mm"),
            slope_mm_per_deg=r.number("hsa.slope_mm_per_deg", positive=True),
            slope_rel_sd=nonneg("hsa.slope_rel_sd"),
            offset_mm=r.number("hsa.offset_mm"),
            offset_sd_mm=nonneg("hsa.offset_sd_mm"),
            stiffness_n_per_mm=r.number("hsa.stiffness_n_per_mm", positive=True),
            stiffness_rel_sd=fraction("hsa.stiffness_rel_sd"),
            stiffness_gain=nonneg("hsa.stiffness_gain"),
            bending_stiffness_n_mm2=nonneg("hsa.bending_stiffness_n_mm2"),
            twist_deg_per_mm=r.number("hsa.twist_deg_per_mm"),
            creep_time_constant_s=nonneg("hsa.creep_time_constant_s"),
            hysteresis_mm=nonneg("hsa.hysteresis_mm"),
            mass_kg=nonneg("platform.mass_kg"),
            com_offset_mm=r.array("platform.com_offset_mm", (3,)),
            gravity_m_s2=nonneg("platform.gravity_m_s2"),
            servo_pulse_at_0deg_us=pulses,
            servo_us_per_deg=us_per_deg,
            servo_pulse_offset_sd_us=nonneg("servo.pulse_offset_sd_us"),
            servo_slope_rel_sd=fraction("servo.slope_rel_sd"),
            servo_seconds_per_turn=r.number("servo.seconds_per_turn", positive=True),
            servo_deadband_us=nonneg("servo.deadband_us"),
            servo_theta_limits_deg=limits,
            servo_initial_theta_deg=r.number("servo.initial_theta_deg"),
            mocap_rate_hz=r.number("mocap.rate_hz", positive=True),
            mocap_latency_s=nonneg("mocap.latency_s"),
            position_noise_mm=nonneg("mocap.position_noise_mm"),
            rotation_noise_deg=nonneg("mocap.rotation_noise_deg"),
            mean_error_mm=nonneg("mocap.mean_error_mm"),
            frame_drop_rate=fraction("mocap.frame_drop_rate"),
            untracked_fraction=fraction("mocap.untracked_fraction"),
            untracked_mean_frames=_at_least_one(r, "mocap.untracked_mean_frames", label),
            frames=r.string("mocap.frames", "model", choices=FRAME_PLACEMENTS),
            base_position_m=r.array("mocap.base_position_m", (3,)),
            base_yaw_deg=r.number("mocap.base_yaw_deg"),
            base_tilt_deg=r.array("mocap.base_tilt_deg", (2,)),
            base_markers_centroid_mm=r.array("mocap.base_markers_centroid_mm", (3,)),
            platform_markers_centroid_mm=r.array("mocap.platform_markers_centroid_mm", (3,)),
            tick_hz=r.number("physics.tick_hz", positive=True),
            resolve_tolerance_mm=nonneg("physics.resolve_tolerance_mm"),
            source=label,
        )


def _at_least_one(r: _Reader, key: str, label: str) -> float:
    v = r.number(key)
    if v < 1.0:
        raise ConfigError(f"{label}: key '{key}' = {v}, expected a number of frames >= 1")
    return v


def load_sim_config(path: str | Path | None = None) -> SimConfig:
    """Load the sim parameters by the lookup order (``--sim-config``, ./configs, built-in)."""
    data, _text, label = read_toml(path, "sim.toml")
    return SimConfig.from_dict(data, label)


def sim_config_text(path: str | Path | None = None) -> str:
    """The TOML text the parameters come from (for recording metadata)."""
    return read_toml(path, "sim.toml")[1]
