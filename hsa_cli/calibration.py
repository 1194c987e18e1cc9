"""Servo calibration: fit pulse <-> angle per servo and write it into a rig TOML.

The paper's method: for each servo, find the pulse widths that put the shaft (a rod on the
horn) at known angles - 0 deg and 90 deg at least - and fit the line
``pulse_us = pulse_at_0deg_us + us_per_deg * theta_deg`` by least squares. With more than
two points the residuals (measured - fitted, us) show how straight the servo really is.

The fitting and parsing functions are pure. ``write_rig_calibration`` rewrites only the
``[servos.X]`` calibration keys of a rig file with tomlkit, so its comments and layout stay,
and writes it by the tool's output policy (``hsa_cli.files``: an existing file only with
``force``, whole or not at all, the umask's permissions).
"""

from __future__ import annotations

import re
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from hsa_cli import files
from hsa_cli.errors import ConfigError, FitError, InputError
from hsa_cli.model import HSA_NAMES, Rig, parse_toml, pulse_from_theta_us

DEFAULT_MARGIN_DEG = 5.0
CAL_KEYS = ("pulse_at_0deg_us", "us_per_deg", "pulse_min_us", "pulse_max_us")


@dataclass(frozen=True)
class CalPoint:
    """One measured point: servo ``name`` sits at ``theta_deg`` when sent ``pulse_us``."""

    name: str
    theta_deg: float
    pulse_us: float


@dataclass(frozen=True)
class CalibrationFit:
    """Least-squares line through one servo's points.

    theta_deg, pulse_us, residuals_us: (N,); residuals are measured - fitted pulse in us.
    """

    name: str
    pulse_at_0deg_us: float
    us_per_deg: float
    theta_deg: np.ndarray
    pulse_us: np.ndarray
    residuals_us: np.ndarray

    @property
    def n_points(self) -> int:
        return int(self.theta_deg.size)

    @property
    def rms_residual_us(self) -> float:
        return float(np.sqrt(np.mean(self.residuals_us**2)))

    @property
    def max_abs_residual_us(self) -> float:
        return float(np.max(np.abs(self.residuals_us)))

    def pulse_from_theta(self, theta_deg: np.ndarray | float) -> np.ndarray:
        return pulse_from_theta_us(
            np.asarray(theta_deg, dtype=float), self.pulse_at_0deg_us, self.us_per_deg
        )


@dataclass(frozen=True)
class ServoCalibration:
    """The four keys ``hsa calibrate`` writes into ``[servos.NAME]``."""

    name: str
    pulse_at_0deg_us: float
    us_per_deg: float
    pulse_min_us: float
    pulse_max_us: float


_POINT = re.compile(r"^\s*([A-Za-z])\s*:\s*([-+0-9.eE]+)\s*=\s*([-+0-9.eE]+)\s*$")


def parse_point(text: str) -> CalPoint:
    """``"A:0=1420.5"`` -> CalPoint("A", 0.0, 1420.5); InputError naming what is wrong."""
    match = _POINT.match(text)
    if not match:
        raise InputError(f"--point {text!r}: expected SERVO:ANGLE_DEG=PULSE_US, e.g. A:0=1420.5")
    name = match.group(1).upper()
    if name not in HSA_NAMES:
        raise InputError(f"--point {text!r}: servo {name!r} is not one of A, B, C, D")
    try:
        theta, pulse = float(match.group(2)), float(match.group(3))
    except ValueError:
        raise InputError(
            f"--point {text!r}: angle and pulse must be numbers, e.g. A:90=1478.0"
        ) from None
    if not np.isfinite(theta) or not np.isfinite(pulse):
        raise InputError(f"--point {text!r}: angle and pulse must be finite")
    if not 0 < pulse < 4096:
        raise InputError(f"--point {text!r}: pulse {pulse} us is outside the Maestro's 0..4096 us")
    return CalPoint(name, theta, pulse)


def parse_channels(text: str) -> tuple[str, ...]:
    """``"A,C"`` -> ("A", "C"); InputError for unknown or repeated names."""
    names = tuple(part.strip().upper() for part in text.split(",") if part.strip())
    bad = [n for n in names if n not in HSA_NAMES]
    if not names or bad:
        raise InputError(
            f"--channels {text!r}: expected servo names from A, B, C, D separated "
            "by commas, e.g. A,B,C,D"
        )
    if len(set(names)) != len(names):
        raise InputError(f"--channels {text!r}: a servo is named twice")
    return names


def fit_pulse_vs_angle(
    theta_deg: Iterable[float], pulse_us: Iterable[float], name: str = "?"
) -> CalibrationFit:
    """Fit ``pulse = p0 + slope * theta`` through (N,) points; FitError if unidentifiable."""
    theta = np.asarray(list(theta_deg), dtype=float)
    pulse = np.asarray(list(pulse_us), dtype=float)
    if theta.shape != pulse.shape or theta.ndim != 1:
        raise FitError(f"servo {name}: {theta.size} angles but {pulse.size} pulses")
    if np.unique(theta).size < 2:
        raise FitError(
            f"servo {name}: needs points at 2 or more different angles to fit "
            f"pulse vs angle, got {theta.size} point(s) at "
            f"{sorted(set(theta.tolist()))} deg (e.g. 0 and 90)"
        )
    design = np.column_stack([theta, np.ones_like(theta)])
    (slope, p0), *_ = np.linalg.lstsq(design, pulse, rcond=None)
    if abs(slope) < 1e-6:
        raise FitError(
            f"servo {name}: the pulse does not change with the angle "
            f"({pulse.tolist()} us); check the points"
        )
    residuals = pulse - (p0 + slope * theta)
    return CalibrationFit(name, float(p0), float(slope), theta, pulse, residuals)


def group_points(points: Iterable[CalPoint]) -> dict[str, list[CalPoint]]:
    """Points by servo name, in A, B, C, D order."""
    out: dict[str, list[CalPoint]] = {}
    pts = list(points)
    for name in HSA_NAMES:
        mine = [p for p in pts if p.name == name]
        if mine:
            out[name] = mine
    return out


def window_from_fit(
    fit: CalibrationFit,
    theta_min_deg: float,
    theta_max_deg: float,
    margin_deg: float = DEFAULT_MARGIN_DEG,
) -> tuple[float, float]:
    """Default safe pulse window (min_us, max_us): the fitted pulses of the allowed angle
    range widened by ``margin_deg`` on each side, rounded outwards to quarter-us."""
    ends = fit.pulse_from_theta(np.array([theta_min_deg - margin_deg, theta_max_deg + margin_deg]))
    lo, hi = float(np.min(ends)), float(np.max(ends))
    return float(np.floor(lo * 4) / 4), float(np.ceil(hi * 4) / 4)


def calibration_from_fit(
    fit: CalibrationFit,
    theta_min_deg: float,
    theta_max_deg: float,
    margin_deg: float = DEFAULT_MARGIN_DEG,
    window_us: tuple[float, float] | None = None,
) -> ServoCalibration:
    """The keys to write for a fit; ``window_us`` keeps a given window instead."""
    lo, hi = (
        window_us
        if window_us is not None
        else window_from_fit(fit, theta_min_deg, theta_max_deg, margin_deg)
    )
    return ServoCalibration(
        fit.name, round(fit.pulse_at_0deg_us, 3), round(fit.us_per_deg, 6), lo, hi
    )


def updated_rig_toml(
    text: str, calibrations: Mapping[str, ServoCalibration], label: str = "<rig>"
) -> str:
    """Rig TOML ``text`` with the [servos.X] calibration keys replaced; all else kept.

    The result is checked to load as a valid rig (ConfigError otherwise)."""
    import tomlkit

    try:
        doc = tomlkit.parse(text)
    except Exception as exc:  # tomlkit raises several parse error types
        raise ConfigError(f"{label}: not valid TOML ({exc})") from None
    servos = doc.get("servos")
    if servos is None:
        raise ConfigError(f"{label}: missing table [servos]")
    for name, cal in calibrations.items():
        table = servos.get(name)
        if table is None:
            raise ConfigError(f"{label}: missing table [servos.{name}]")
        for key in CAL_KEYS:
            table[key] = float(getattr(cal, key))
    new_text = tomlkit.dumps(doc)
    checked = f"{label} (after calibration)"
    Rig.from_dict(parse_toml(new_text, checked), checked, new_text)  # bounded, like every config
    return new_text


def write_rig_calibration(
    source_text: str,
    out_path: str | Path,
    calibrations: Mapping[str, ServoCalibration],
    label: str = "<rig>",
    *,
    force: bool = False,
) -> str:
    """Write ``source_text`` with new calibrations to ``out_path``; return the new text.

    ``hsa_cli.files.write_text``: an existing ``out_path`` is replaced only with ``force``
    (InputError otherwise), the folder must exist, the file is written whole or not at all
    and gets the umask's permissions. Nothing is written if the result is not a valid rig."""
    new_text = updated_rig_toml(source_text, calibrations, label)
    files.write_text(out_path, new_text, force=force, label=f"calibrated rig {out_path}")
    return new_text
