"""Typed rig and model parameters, loaded from TOML with errors that name file, key and value.

Two files describe an experiment:

* the rig (``configs/rig.toml``): geometry, single-HSA characterisation, servo channels,
  per-servo calibration and pulse windows, Maestro settings, motion-capture bodies/offsets;
* the model (``configs/model.toml``): ``L = beta0 @ theta + beta1`` and the HSA spacing.

Both ship inside the package (``hsa_cli/data``) so an installed ``hsa`` works anywhere.
Lookup order for each: the path given with ``--config``/``--model``; else ``./configs/…``
when it exists; else the built-in default.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from hsa_cli.errors import ConfigError

HSA_NAMES = ("A", "B", "C", "D")

# ---------------------------------------------------------------------------------------
# File location


def builtin_text(name: str) -> str:
    """Text of a built-in default file shipped in ``hsa_cli/data`` (e.g. ``"rig.toml"``)."""
    return resources.files("hsa_cli").joinpath("data", name).read_text(encoding="utf-8")


def resolve_path(explicit: str | Path | None, name: str) -> Path | None:
    """Where to read config ``name`` from: the explicit path, ``./configs/name``, or None
    (meaning the built-in default). An explicit path that does not exist is an error."""
    if explicit is not None:
        p = Path(explicit)
        if not p.is_file():
            raise ConfigError(f"{p}: no such file (expected a {name}-style TOML file)")
        return p
    local = Path("configs") / name
    return local if local.is_file() else None


def read_toml(explicit: str | Path | None, name: str) -> tuple[dict[str, Any], str, str]:
    """Parse config ``name`` by the lookup order; returns (data, text, label for messages)."""
    path = resolve_path(explicit, name)
    if path is None:
        text, label = builtin_text(name), f"<built-in {name}>"
    else:
        label = str(path)
        try:
            text = path.read_text(encoding="utf-8")
        except (OSError, UnicodeDecodeError) as exc:
            raise ConfigError(f"{label}: cannot read ({exc})") from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{label}: not valid TOML ({exc})") from None
    return data, text, label


# ---------------------------------------------------------------------------------------
# Validation helpers: every failure names the file, the key and what was expected.


class _Reader:
    def __init__(self, data: dict[str, Any], label: str) -> None:
        self.data = data
        self.label = label

    def _get(self, key: str, default: Any = ...) -> Any:
        node: Any = self.data
        for part in key.split("."):
            if not isinstance(node, dict) or part not in node:
                if default is not ...:
                    return default
                raise ConfigError(f"{self.label}: missing key '{key}'")
            node = node[part]
        return node

    def number(self, key: str, default: Any = ..., *, positive: bool = False) -> float:
        v = self._get(key, default)
        if isinstance(v, bool) or not isinstance(v, int | float):
            raise ConfigError(f"{self.label}: key '{key}' = {v!r}, expected a number")
        v = float(v)
        if not math.isfinite(v):
            raise ConfigError(f"{self.label}: key '{key}' = {v}, expected a finite number")
        if positive and v <= 0:
            raise ConfigError(f"{self.label}: key '{key}' = {v}, expected a positive number")
        return v

    def integer(self, key: str, default: Any = ..., *, lo: int | None = None,
                hi: int | None = None) -> int:
        v = self._get(key, default)
        if isinstance(v, bool) or not isinstance(v, int):
            raise ConfigError(f"{self.label}: key '{key}' = {v!r}, expected an integer")
        if (lo is not None and v < lo) or (hi is not None and v > hi):
            raise ConfigError(f"{self.label}: key '{key}' = {v}, expected {lo}..{hi}")
        return v

    def string(self, key: str, default: Any = ..., *, choices: tuple[str, ...] | None = None
               ) -> str:
        v = self._get(key, default)
        if not isinstance(v, str):
            raise ConfigError(f"{self.label}: key '{key}' = {v!r}, expected a string")
        if choices is not None and v not in choices:
            raise ConfigError(
                f"{self.label}: key '{key}' = {v!r}, expected one of {', '.join(choices)}")
        return v

    def boolean(self, key: str, default: Any = ...) -> bool:
        v = self._get(key, default)
        if not isinstance(v, bool):
            raise ConfigError(f"{self.label}: key '{key}' = {v!r}, expected true or false")
        return v

    def array(self, key: str, shape: tuple[int, ...], default: Any = ...) -> np.ndarray:
        v = self._get(key, default)
        what = " x ".join(str(n) for n in shape)
        try:
            arr = np.array(v, dtype=float)
        except (TypeError, ValueError):
            raise ConfigError(
                f"{self.label}: key '{key}' = {v!r}, expected {what} numbers") from None
        if arr.shape != shape or any(isinstance(x, bool) for x in np.ravel(np.array(v, object))):
            raise ConfigError(
                f"{self.label}: key '{key}' has shape {arr.shape}, expected {what} numbers"
                + (" (4 lists of 4)" if shape == (4, 4) else ""))
        if not np.all(np.isfinite(arr)):
            raise ConfigError(f"{self.label}: key '{key}' contains NaN or inf, expected finite "
                              "numbers")
        return arr


# ---------------------------------------------------------------------------------------
# Model


@dataclass(frozen=True)
class Model:
    """The coupling model ``L = beta0 @ theta + beta1`` plus the geometry it was made for.

    beta0_mm_per_deg: (4, 4), beta1_mm: (4,), order A, B, C, D.
    """

    hsa_spacing_mm: float
    beta0_mm_per_deg: np.ndarray
    beta1_mm: np.ndarray
    extra: dict[str, Any] = field(default_factory=dict)  # provenance, fit report...
    source: str = "<memory>"

    @property
    def d_mm(self) -> float:
        """Radius of each HSA axis from the centre: the paper's d."""
        return self.hsa_spacing_mm / math.sqrt(2.0)

    @property
    def rest_length_mm(self) -> float:
        """Body length at all angles zero: the mean of beta1 (used for % errors)."""
        return float(np.mean(self.beta1_mm))

    @classmethod
    def uncoupled(cls, hsa_spacing_mm: float, alpha0_mm_per_deg: float, alpha1_mm: float,
                  rest_length_mm: float) -> Model:
        """The paper's baseline: beta0 = alpha0 I, beta1 = rest length + alpha1."""
        return cls(hsa_spacing_mm, alpha0_mm_per_deg * np.eye(4),
                   np.full(4, rest_length_mm + alpha1_mm),
                   {"provenance": {"structure": "uncoupled"}}, "<uncoupled>")

    @classmethod
    def from_dict(cls, data: dict[str, Any], label: str) -> Model:
        r = _Reader(data, label)
        spacing = r.number("geometry.hsa_spacing_mm", positive=True)
        beta0 = r.array("coupling.beta0_mm_per_deg", (4, 4))
        beta1 = r.array("coupling.beta1_mm", (4,))
        if np.any(beta1 <= 0):
            raise ConfigError(f"{label}: key 'coupling.beta1_mm' = {beta1.tolist()}, expected "
                              "positive lengths in mm")
        extra = {k: v for k, v in data.items() if k not in ("geometry", "coupling")}
        return cls(spacing, beta0, beta1, extra, label)

    def to_toml(self, header: str = "") -> str:
        """TOML text in the model file format (extra sections appended after coupling)."""
        import tomlkit

        doc = tomlkit.document()
        if header:
            for line in header.strip().splitlines():
                doc.add(tomlkit.comment(line))
        geo = tomlkit.table()
        geo.add("hsa_spacing_mm", float(self.hsa_spacing_mm))
        doc.add("geometry", geo)
        cpl = tomlkit.table()
        rows = tomlkit.array()
        rows.multiline(True)
        for row in self.beta0_mm_per_deg:
            rows.append([float(x) for x in row])
        cpl.add("beta0_mm_per_deg", rows)
        cpl.add("beta1_mm", [float(x) for x in self.beta1_mm])
        doc.add("coupling", cpl)
        for key, value in self.extra.items():
            doc.add(key, value)
        return tomlkit.dumps(doc)


def load_model(path: str | Path | None = None) -> Model:
    """Load the model by the lookup order (``--model``, ./configs/model.toml, built-in)."""
    data, _text, label = read_toml(path, "model.toml")
    return Model.from_dict(data, label)


# ---------------------------------------------------------------------------------------
# Rig


@dataclass(frozen=True)
class ServoConfig:
    """One servo: its Maestro channel, linear calibration and safe pulse window.

    pulse_us = pulse_at_0deg_us + us_per_deg * theta_deg; us_per_deg may be negative (the
    two handednesses turn opposite ways to extend).
    """

    name: str
    channel: int
    pulse_at_0deg_us: float
    us_per_deg: float
    pulse_min_us: float
    pulse_max_us: float

    def pulse_from_theta(self, theta_deg: np.ndarray | float) -> np.ndarray:
        return self.pulse_at_0deg_us + self.us_per_deg * np.asarray(theta_deg, dtype=float)

    def theta_from_pulse(self, pulse_us: np.ndarray | float) -> np.ndarray:
        return (np.asarray(pulse_us, dtype=float) - self.pulse_at_0deg_us) / self.us_per_deg


@dataclass(frozen=True)
class Offset:
    """Pose of a model frame (B or P) in its rigid body's frame: mm and quaternion xyzw."""

    position_mm: np.ndarray
    quat_xyzw: np.ndarray


@dataclass(frozen=True)
class Rig:
    """Everything about the physical platform the tool needs (see configs/rig.toml)."""

    hsa_spacing_mm: float
    rest_length_mm: float
    alpha0_mm_per_deg: float
    alpha1_mm: float
    theta_min_deg: float
    theta_max_deg: float
    servos: tuple[ServoConfig, ...]
    on_interrupt: str
    maestro_protocol: str
    maestro_device_number: int
    maestro_crc: bool
    maestro_timeout_s: float
    base_body: str
    platform_body: str
    base_offset: Offset
    platform_offset: Offset
    source: str = "<memory>"
    text: str = ""

    @property
    def d_mm(self) -> float:
        return self.hsa_spacing_mm / math.sqrt(2.0)

    @property
    def channels(self) -> tuple[int, ...]:
        return tuple(s.channel for s in self.servos)

    def servo(self, name: str) -> ServoConfig:
        for s in self.servos:
            if s.name == name:
                return s
        raise ConfigError(f"{self.source}: no servo '{name}' (expected one of A, B, C, D)")

    def uncoupled_model(self) -> Model:
        return Model.uncoupled(self.hsa_spacing_mm, self.alpha0_mm_per_deg, self.alpha1_mm,
                               self.rest_length_mm)

    @classmethod
    def from_dict(cls, data: dict[str, Any], label: str, text: str = "") -> Rig:
        r = _Reader(data, label)
        tmin = r.number("servos.theta_min_deg")
        tmax = r.number("servos.theta_max_deg")
        if tmax <= tmin:
            raise ConfigError(f"{label}: servos.theta_max_deg ({tmax}) must exceed "
                              f"servos.theta_min_deg ({tmin})")
        servos = []
        for name in HSA_NAMES:
            k = f"servos.{name}"
            s = ServoConfig(
                name=name,
                channel=r.integer(f"{k}.channel", lo=0, hi=23),
                pulse_at_0deg_us=r.number(f"{k}.pulse_at_0deg_us", positive=True),
                us_per_deg=r.number(f"{k}.us_per_deg"),
                pulse_min_us=r.number(f"{k}.pulse_min_us", positive=True),
                pulse_max_us=r.number(f"{k}.pulse_max_us", positive=True),
            )
            if s.us_per_deg == 0:
                raise ConfigError(f"{label}: key '{k}.us_per_deg' = 0, expected a non-zero "
                                  "slope in us per degree")
            if s.pulse_max_us <= s.pulse_min_us:
                raise ConfigError(f"{label}: {k}.pulse_max_us must exceed {k}.pulse_min_us")
            servos.append(s)
        chans = [s.channel for s in servos]
        if len(set(chans)) != 4:
            raise ConfigError(f"{label}: servo channels {chans} must be four different channels")

        def offset(key: str) -> Offset:
            pos = r.array(f"{key}.position_mm", (3,), default=[0.0, 0.0, 0.0])
            q = r.array(f"{key}.quat_xyzw", (4,), default=[0.0, 0.0, 0.0, 1.0])
            n = float(np.linalg.norm(q))
            if abs(n - 1.0) > 1e-3:
                raise ConfigError(f"{label}: key '{key}.quat_xyzw' has norm {n:.4f}, expected "
                                  "a unit quaternion (x, y, z, w)")
            return Offset(pos, q / n)

        return cls(
            hsa_spacing_mm=r.number("geometry.hsa_spacing_mm", positive=True),
            rest_length_mm=r.number("geometry.rest_length_mm", positive=True),
            alpha0_mm_per_deg=r.number("hsa.alpha0_mm_per_deg"),
            alpha1_mm=r.number("hsa.alpha1_mm"),
            theta_min_deg=tmin,
            theta_max_deg=tmax,
            servos=tuple(servos),
            on_interrupt=r.string("servos.on_interrupt", "hold", choices=("hold", "home")),
            maestro_protocol=r.string("maestro.protocol", "compact",
                                      choices=("compact", "pololu")),
            maestro_device_number=r.integer("maestro.device_number", 12, lo=0, hi=127),
            maestro_crc=r.boolean("maestro.crc", False),
            maestro_timeout_s=r.number("maestro.timeout_s", 0.5, positive=True),
            base_body=r.string("mocap.base_body", "base"),
            platform_body=r.string("mocap.platform_body", "platform"),
            base_offset=offset("mocap.base_offset"),
            platform_offset=offset("mocap.platform_offset"),
            source=label,
            text=text,
        )


def load_rig(path: str | Path | None = None) -> Rig:
    """Load the rig by the lookup order (``--config``, ./configs/rig.toml, built-in)."""
    data, text, label = read_toml(path, "rig.toml")
    return Rig.from_dict(data, label, text)
