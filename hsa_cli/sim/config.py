"""Parameters of the simulated rig (``configs/sim.toml``), loaded with errors naming file/key.

Lookup order: ``--sim-config PATH``, else ``./configs/sim.toml``, else the built-in copy in
``hsa_cli/data/sim.toml``. Every key is documented in that file and in docs/simulator.md.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from hsa_cli.config_check import FREE, NOTES, VALUE, ConfigReader, Schema
from hsa_cli.errors import ConfigError
from hsa_cli.model import read_toml

FRAME_PLACEMENTS = ("model", "motive")

# The sections and keys a sim.toml may have (config_check.check_keys): a misspelt [noisee] or
# position_noise_m is a one-line ConfigError with a "did you mean", not a silent default.
SIM_KEYS: Schema = {
    "schema_version": VALUE,
    "seed": VALUE,
    "geometry": {"hsa_spacing_mm": VALUE, "handedness": VALUE},
    "hsa": dict.fromkeys(
        (
            "rest_length_mm",
            "rest_length_sd_mm",
            "slope_mm_per_deg",
            "slope_rel_sd",
            "offset_mm",
            "offset_sd_mm",
            "stiffness_n_per_mm",
            "stiffness_rel_sd",
            "stiffness_gain",
            "bending_stiffness_n_mm2",
            "twist_deg_per_mm",
            "yaw_stretches_hsas",
            "rigid_end_mm",
            "length_bow_mm",
            "creep_time_constant_s",
            "hysteresis_mm",
        ),
        VALUE,
    ),
    "platform": {"mass_kg": VALUE, "com_offset_mm": VALUE, "gravity_m_s2": VALUE},
    "servo": dict.fromkeys(
        (
            "pulse_at_0deg_us",
            "us_per_deg",
            "pulse_offset_sd_us",
            "slope_rel_sd",
            "seconds_per_turn",
            "deadband_us",
            "theta_limits_deg",
            "initial_theta_deg",
        ),
        VALUE,
    ),
    "mocap": dict.fromkeys(
        (
            "rate_hz",
            "latency_s",
            "position_noise_mm",
            "rotation_noise_deg",
            "mean_error_mm",
            "frame_drop_rate",
            "untracked_fraction",
            "untracked_mean_frames",
            "frames",
            "base_position_m",
            "base_yaw_deg",
            "base_tilt_deg",
            "base_markers_centroid_mm",
            "platform_markers_centroid_mm",
        ),
        VALUE,
    ),
    "physics": {"tick_hz": VALUE, "resolve_tolerance_mm": VALUE},
    NOTES: FREE,  # the user's own notes: free-form, never read
}


HANDS = {"right": 1.0, "left": -1.0}
DEFAULT_HANDEDNESS = ("right", "left", "right", "left")  # the paper's: A/C one hand, B/D other


@dataclass(frozen=True, eq=False)  # arrays: == is identity (it raised)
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
    # beyond the paper (issue 12): optional keys, defaults keep the older twin
    handedness: tuple[float, float, float, float] = (1.0, -1.0, 1.0, -1.0)  # +1 right
    rigid_end_mm: float = 0.0  # straight end segment at each end of every HSA
    length_bow_mm: float = 0.0  # free length above the straight line at theta = 90 deg
    yaw_stretches_hsas: bool = False  # springs span base corner -> YAWED top corner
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
        """Every number is checked against a physical range (NaN, inf and wrong types are
        refused too): a bad value is one ConfigError naming the file, key, value, range.
        Sections and keys outside :data:`SIM_KEYS` are refused first."""
        r = ConfigReader(data, label, SIM_KEYS)

        def num(
            key: str,
            lo: float,
            hi: float,
            unit: str,
            *,
            lo_open: bool = False,
            hi_open: bool = False,
            default: Any = ...,
        ) -> float:
            return r.number(
                key,
                default,
                lo=lo,
                hi=hi,
                lo_open=lo_open,
                hi_open=hi_open,
                unit=unit.strip(),
                notation="interval",
            )

        def arr(key: str, shape: tuple[int, ...], lo: float, hi: float, unit: str) -> np.ndarray:
            return r.array(key, shape, lo=lo, hi=hi, unit=unit.strip(), notation="interval")

        us_per_deg = arr("servo.us_per_deg", (4,), -50.0, 50.0, "us/deg")
        if np.any(np.abs(us_per_deg) < 0.05):
            raise ConfigError(
                f"{label}: key 'servo.us_per_deg' = {us_per_deg.tolist()}, "
                "expected non-zero slopes, 0.05 <= |slope| <= 50 us per degree"
            )
        limits = arr("servo.theta_limits_deg", (2,), -1800.0, 1800.0, "deg")
        if limits[1] <= limits[0]:
            raise ConfigError(
                f"{label}: key 'servo.theta_limits_deg' = {limits.tolist()}, "
                "expected [low, high] with high > low"
            )
        pulses = arr("servo.pulse_at_0deg_us", (4,), 0.0, 4000.0, "us")
        if np.any(pulses <= 0):
            raise ConfigError(
                f"{label}: key 'servo.pulse_at_0deg_us' = {pulses.tolist()}, "
                "expected positive pulse widths in us"
            )
        r.integer("schema_version", 1, lo=1, hi=1)
        seed = r.integer("seed", lo=0, hi=2**63 - 1)
        rest = num("hsa.rest_length_mm", 20.0, 1000.0, "mm")
        rigid = num("hsa.rigid_end_mm", 0.0, 30.0, "mm", default=0.0)
        if 4.0 * rigid >= rest:
            raise ConfigError(
                f"{label}: key 'hsa.rigid_end_mm' = {rigid}, expected less than "
                f"a quarter of hsa.rest_length_mm ({rest} mm): the bending middle "
                "must be at least half of each HSA"
            )
        return cls(
            seed=seed,
            hsa_spacing_mm=num("geometry.hsa_spacing_mm", 10.0, 300.0, "mm"),
            rest_length_mm=rest,
            rest_length_sd_mm=num("hsa.rest_length_sd_mm", 0.0, 10.0, "mm"),
            slope_mm_per_deg=num("hsa.slope_mm_per_deg", 0.0, 1.0, "mm/deg", lo_open=True),
            slope_rel_sd=num("hsa.slope_rel_sd", 0.0, 0.2, "(relative)"),
            offset_mm=num("hsa.offset_mm", -20.0, 20.0, "mm"),
            offset_sd_mm=num("hsa.offset_sd_mm", 0.0, 5.0, "mm"),
            stiffness_n_per_mm=num("hsa.stiffness_n_per_mm", 0.0, 100.0, "N/mm", lo_open=True),
            stiffness_rel_sd=num("hsa.stiffness_rel_sd", 0.0, 0.5, "(relative)"),
            stiffness_gain=num("hsa.stiffness_gain", 0.0, 20.0, ""),
            bending_stiffness_n_mm2=num("hsa.bending_stiffness_n_mm2", 0.0, 1e7, "N mm^2"),
            twist_deg_per_mm=num("hsa.twist_deg_per_mm", -5.0, 5.0, "deg/mm"),
            creep_time_constant_s=num("hsa.creep_time_constant_s", 0.0, 60.0, "s"),
            hysteresis_mm=num("hsa.hysteresis_mm", 0.0, 5.0, "mm"),
            mass_kg=num("platform.mass_kg", 0.0, 5.0, "kg"),
            com_offset_mm=arr("platform.com_offset_mm", (3,), -100.0, 100.0, "mm"),
            gravity_m_s2=num("platform.gravity_m_s2", 0.0, 30.0, "m/s^2"),
            servo_pulse_at_0deg_us=pulses,
            servo_us_per_deg=us_per_deg,
            servo_pulse_offset_sd_us=num("servo.pulse_offset_sd_us", 0.0, 50.0, "us"),
            servo_slope_rel_sd=num("servo.slope_rel_sd", 0.0, 0.5, "(relative)"),
            servo_seconds_per_turn=num("servo.seconds_per_turn", 0.0, 3600.0, "s", lo_open=True),
            servo_deadband_us=num("servo.deadband_us", 0.0, 100.0, "us"),
            servo_theta_limits_deg=limits,
            servo_initial_theta_deg=num("servo.initial_theta_deg", -1800.0, 1800.0, "deg"),
            mocap_rate_hz=num("mocap.rate_hz", 0.0, 10_000.0, "Hz", lo_open=True),
            mocap_latency_s=num("mocap.latency_s", 0.0, 1.0, "s"),
            position_noise_mm=num("mocap.position_noise_mm", 0.0, 50.0, "mm"),
            rotation_noise_deg=num("mocap.rotation_noise_deg", 0.0, 10.0, "deg"),
            mean_error_mm=num("mocap.mean_error_mm", 0.0, 50.0, "mm"),
            frame_drop_rate=num("mocap.frame_drop_rate", 0.0, 1.0, "(a fraction)", hi_open=True),
            untracked_fraction=num(
                "mocap.untracked_fraction", 0.0, 1.0, "(a fraction)", hi_open=True
            ),
            untracked_mean_frames=num("mocap.untracked_mean_frames", 1.0, 1e6, "frames"),
            frames=r.string("mocap.frames", "model", choices=FRAME_PLACEMENTS),
            base_position_m=arr("mocap.base_position_m", (3,), -100.0, 100.0, "m"),
            base_yaw_deg=num("mocap.base_yaw_deg", -360.0, 360.0, "deg"),
            base_tilt_deg=arr("mocap.base_tilt_deg", (2,), -45.0, 45.0, "deg"),
            base_markers_centroid_mm=arr(
                "mocap.base_markers_centroid_mm", (3,), -1000.0, 1000.0, "mm"
            ),
            platform_markers_centroid_mm=arr(
                "mocap.platform_markers_centroid_mm", (3,), -1000.0, 1000.0, "mm"
            ),
            tick_hz=num("physics.tick_hz", 0.0, 100_000.0, "Hz", lo_open=True),
            resolve_tolerance_mm=num("physics.resolve_tolerance_mm", 0.0, 10.0, "mm"),
            handedness=_handedness(r, label),
            rigid_end_mm=rigid,
            length_bow_mm=num("hsa.length_bow_mm", -5.0, 5.0, "mm", default=0.0),
            yaw_stretches_hsas=r.boolean("hsa.yaw_stretches_hsas", False),
            source=label,
        )


def _handedness(r: ConfigReader, label: str) -> tuple[float, float, float, float]:
    """``[geometry] handedness``: four of "left"/"right" (A, B, C, D) -> signs +-1."""
    v = r._get("geometry.handedness", list(DEFAULT_HANDEDNESS))
    if (
        not isinstance(v, list)
        or len(v) != 4
        or not all(isinstance(x, str) and x in HANDS for x in v)
    ):
        raise ConfigError(
            f"{label}: key 'geometry.handedness' = {v!r}, expected 4 of "
            '"left"/"right" (HSAs A, B, C, D)'
        )
    signs = tuple(HANDS[x] for x in v)
    return signs  # type: ignore[return-value]


def load_sim_config(path: str | Path | None = None) -> SimConfig:
    """Load the sim parameters by the lookup order (``--sim-config``, ./configs, built-in)."""
    data, _text, label = read_toml(path, "sim.toml")
    return SimConfig.from_dict(data, label)


def sim_config_text(path: str | Path | None = None) -> str:
    """The TOML text the parameters come from (for recording metadata)."""
    return read_toml(path, "sim.toml")[1]
