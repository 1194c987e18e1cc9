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
import os
import re
import stat
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, overload

import numpy as np

from hsa_cli.config_check import FREE, NOTES, VALUE, Schema, _fmt, _short, check_number, range_text  # noqa: F401
from hsa_cli.config_check import ConfigReader as _Reader  # noqa: F401  (sim/config imports it)
from hsa_cli.errors import ConfigError

HSA_NAMES = ("A", "B", "C", "D")

# ---------------------------------------------------------------------------------------
# File location and bounded reading: every config file (rig, model, sim, trajectory) goes
# through read_config_text() and parse_toml(), so a folder, a FIFO, a device, a huge file or
# a pathologically nested one is a one-line ConfigError, quickly and in bounded memory.

MAX_CONFIG_BYTES = 1 << 20  # 1 MiB: a rig.toml is ~3 kB, a fitted model ~10 kB
MAX_TOML_DEPTH = 32  # nesting of arrays/inline tables, and parts of one dotted key
MAESTRO_PULSE_MAX_US = 4095.75  # the Maestro's 14-bit target in quarter-us: 16383 / 4
MAX_SEGMENT_S = 86400.0  # 24 h: longer keyframe durations/holds are typos, not plans

# Physical ranges of the rig and model keys (documented in the comments of configs/*.toml,
# and in docs/reliability.md). A value outside is a typo or a unit mix-up, never a rig.
SPACING_MM = (1.0, 1000.0)  # centre-to-centre HSA spacing
LENGTH_MM = (1.0, 1000.0)  # an HSA body length (rest length, beta1)
ALPHA0_MAX_MM_PER_DEG = 10.0  # |single-HSA extension per degree|
ALPHA1_MAX_MM = 1000.0  # |single-HSA length offset|
BETA0_MAX_MM_PER_DEG = 10.0  # |each coupling coefficient|
THETA_RANGE_DEG = (0.0, 360.0)  # servo angle range (0 = retracted, one turn at most)
US_PER_DEG_RANGE = (0.001, 100.0)  # |calibration slope| (HS-785HB: about 0.64)
MAESTRO_CHANNELS = (0, 23)  # Mini Maestro 24 has the most channels
MAESTRO_TIMEOUT_S = 60.0  # longest sensible serial timeout for one command
OFFSET_MAX_MM = 10000.0  # |mocap frame offset| per axis (10 m)
RIGID_END_MM = (0.0, 50.0)  # straight rigid end at each end of an HSA (caps, bushings)
YAW_GAIN_MAX_DEG_PER_DEG = 10.0  # |platform yaw per degree of tau|
YAW0_MAX_DEG = 180.0  # |platform yaw at tau = 0|
TAU_SCALE_DEG = (1.0, 1440.0)  # the scale t = tau / tau_scale of the twist length terms
TWIST_LENGTH_MAX_MM = 100.0  # |per-HSA twist length term e_i or c_i|
TAU_RANGE_DEG = (-1440.0, 1440.0)  # tau = sum_i h_i theta_i: four turns at most
CREEP_TAU_S = (0.0, 60.0)  # [creep] tau_s: the HSAs' first-order lag (0 = none)
HAND_NAMES = ("right", "left")  # "right" = +1 in kinematics.twist_sum_deg
DEFAULT_HANDEDNESS = (1.0, -1.0, 1.0, -1.0)  # the paper's alternating arrangement: A, C right


# The sections and keys each file may have (config_check.check_keys): anything else, such as
# a misspelt [creepp] or pulse_min_uss, is a one-line ConfigError with a "did you mean".
_SERVO_KEYS: Schema = dict.fromkeys(
    ("channel", "pulse_at_0deg_us", "us_per_deg", "pulse_min_us", "pulse_max_us"), VALUE
)
_OFFSET_KEYS: Schema = {"position_mm": VALUE, "quat_xyzw": VALUE}
RIG_KEYS: Schema = {
    "schema_version": VALUE,
    "geometry": dict.fromkeys(
        ("hsa_spacing_mm", "rest_length_mm", "handedness", "rigid_end_mm"), VALUE
    ),
    "hsa": {"alpha0_mm_per_deg": VALUE, "alpha1_mm": VALUE},
    "servos": {
        "theta_min_deg": VALUE,
        "theta_max_deg": VALUE,
        "on_interrupt": VALUE,
        **{name: _SERVO_KEYS for name in HSA_NAMES},
    },
    "maestro": dict.fromkeys(("protocol", "device_number", "crc", "timeout_s"), VALUE),
    "mocap": {
        "base_body": VALUE,
        "platform_body": VALUE,
        "up_axis": VALUE,
        "base_offset": _OFFSET_KEYS,
        "platform_offset": _OFFSET_KEYS,
    },
    NOTES: FREE,  # the lab's own notes (who calibrated, when): free-form, never read
}
# [provenance] and [fit] are the reports `hsa fit` writes (hsa_cli/fit_output.py), [notes]
# the user's: kept verbatim in Model.extra and written back, contents free-form.
MODEL_FREE_SECTIONS = ("provenance", "fit", NOTES)
MODEL_KEYS: Schema = {
    "geometry": {"hsa_spacing_mm": VALUE, "rigid_end_mm": VALUE, "handedness": VALUE},
    "coupling": {"structure": VALUE, "beta0_mm_per_deg": VALUE, "beta1_mm": VALUE},
    "twist": dict.fromkeys(
        ("yaw_deg_per_deg", "yaw0_deg", "tau_scale_deg", "length_e_mm", "length_c_mm"), VALUE
    ),
    "range": dict.fromkeys(("theta_min_deg", "theta_max_deg", "tau_min_deg", "tau_max_deg"), VALUE),
    "creep": {"tau_s": VALUE},
    **{name: FREE for name in MODEL_FREE_SECTIONS},
}


def builtin_text(name: str) -> str:
    """Text of a built-in default file shipped in ``hsa_cli/data`` (e.g. ``"rig.toml"``)."""
    from importlib import resources  # only for the built-in copies: ~4 ms of every start

    return resources.files("hsa_cli").joinpath("data", name).read_text(encoding="utf-8")


def check_config_file(path: str | Path, what: str) -> Path:
    """``path`` as a Path if it is an existing regular file (a symlink to one is fine);
    else a one-line ConfigError: missing, a folder, or a FIFO/device/socket (which would
    block or never end if read). ``what`` names the expected kind, e.g. "rig.toml-style"."""
    p = Path(path)
    try:
        st = os.stat(p)
    except FileNotFoundError:
        raise ConfigError(f"{p}: no such file (expected a {what} TOML file)") from None
    except (OSError, ValueError) as exc:
        raise ConfigError(
            f"{p}: cannot read ({getattr(exc, 'strerror', None) or exc})"
            f" (expected a {what} TOML file)"
        ) from None
    if stat.S_ISDIR(st.st_mode):
        raise ConfigError(f"{p} is a folder (expected a TOML file: a {what} file)")
    if not stat.S_ISREG(st.st_mode):
        raise ConfigError(
            f"{p}: not a regular file (a FIFO, device or socket; expected a {what} TOML file)"
        )
    if st.st_size > MAX_CONFIG_BYTES:
        raise ConfigError(
            f"{p}: {st.st_size} bytes, expected a config file of at most "
            f"{MAX_CONFIG_BYTES} bytes ({what} TOML)"
        )
    return p


def read_config_text(path: str | Path, what: str) -> str:
    """The UTF-8 text of a config file, checked by :func:`check_config_file`, opened without
    blocking (a FIFO swapped in after the check is refused too) and read with a bound."""
    p = check_config_file(path, what)
    try:
        fd = os.open(p, os.O_RDONLY | getattr(os, "O_NONBLOCK", 0))
    except OSError as exc:
        raise ConfigError(f"{p}: cannot read ({exc.strerror or exc})") from None
    try:
        if not stat.S_ISREG(os.fstat(fd).st_mode):
            raise ConfigError(f"{p}: not a regular file (expected a {what} TOML file)")
        with os.fdopen(fd, "rb", closefd=False) as fh:
            raw = fh.read(MAX_CONFIG_BYTES + 1)
    except OSError as exc:
        raise ConfigError(f"{p}: cannot read ({exc.strerror or exc})") from None
    finally:
        os.close(fd)
    if len(raw) > MAX_CONFIG_BYTES:
        raise ConfigError(
            f"{p}: more than {MAX_CONFIG_BYTES} bytes, expected a config file "
            f"of at most {MAX_CONFIG_BYTES} bytes ({what} TOML)"
        )
    try:
        return raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise ConfigError(
            f"{p}: not UTF-8 text (byte {exc.start}; expected a {what} TOML file)"
        ) from None


# Strings and comments (skipped), and the characters that open, close or separate TOML
# structure. Dots outside strings between two separators are the parts of one dotted key
# (a float or a date has one).
_TOML_TOKENS = re.compile(
    r'"""(?:[^\\]|\\.)*?"""|\'\'\'.*?\'\'\'|"(?:[^"\\\n]|\\.)*"'
    r"|'[^'\n]*'|#[^\n]*|[\[\]{}.=,\n]",
    re.DOTALL,
)


def _check_nesting(text: str, label: str) -> None:
    """Refuse nesting deeper than MAX_TOML_DEPTH before tomllib sees it: tomllib recurses
    per nested array/inline table, and its memory grows with the square of a dotted key's
    length (100 000 parts in a 200 kB file exhaust the machine)."""
    depth = dots = 0
    for m in _TOML_TOKENS.finditer(text):
        c = m.group()
        if c in "[{":
            depth += 1
            dots = 0
            if depth > MAX_TOML_DEPTH:
                raise ConfigError(
                    f"{label}: arrays/tables nested deeper than "
                    f"{MAX_TOML_DEPTH} levels (expected a flat config file)"
                )
        elif c in "]}":
            depth = max(depth - 1, 0)
            dots = 0
        elif c == ".":
            dots += 1
            if dots > MAX_TOML_DEPTH:
                raise ConfigError(
                    f"{label}: a dotted key with more than {MAX_TOML_DEPTH} "
                    "parts (expected a flat config file)"
                )
        elif c in "=,\n":
            dots = 0


def _depth(value: Any) -> int:
    """Nesting depth of parsed TOML data, without recursion."""
    best, stack = 0, [(value, 0)]
    while stack:
        v, d = stack.pop()
        best = max(best, d)
        if isinstance(v, dict):
            stack.extend((x, d + 1) for x in v.values())
        elif isinstance(v, list):
            stack.extend((x, d + 1) for x in v)
    return best


def parse_toml(text: str, label: str) -> dict[str, Any]:
    """``tomllib.loads`` for config text from anywhere (a file, a recording's attachment):
    bounded in size and nesting; every failure is a one-line ConfigError naming ``label``."""
    if len(text) > MAX_CONFIG_BYTES:
        raise ConfigError(
            f"{label}: {len(text)} characters, expected a config of at most {MAX_CONFIG_BYTES}"
        )
    _check_nesting(text, label)
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{label}: not valid TOML ({_one_line(exc)})") from None
    except RecursionError:
        raise ConfigError(f"{label}: nested too deeply (expected a flat config file)") from None
    except ValueError as exc:  # e.g. an integer of more than 4300 digits
        raise ConfigError(f"{label}: not valid TOML ({_one_line(exc)})") from None
    if _depth(data) > MAX_TOML_DEPTH:
        raise ConfigError(
            f"{label}: nested deeper than {MAX_TOML_DEPTH} levels (expected a flat config file)"
        )
    return data


def _one_line(exc: BaseException) -> str:
    return " ".join(str(exc).split())[:300]


def resolve_path(explicit: str | Path | None, name: str) -> Path | None:
    """Where to read config ``name`` from: the explicit path, ``./configs/name``, or None
    (meaning the built-in default). An explicit path must be a regular file (not missing,
    not a folder, not a FIFO or device), else a ConfigError."""
    if explicit is not None:
        return check_config_file(explicit, f"{name}-style")
    local = Path("configs") / name
    return local if local.is_file() else None


def read_toml(explicit: str | Path | None, name: str) -> tuple[dict[str, Any], str, str]:
    """Parse config ``name`` by the lookup order; returns (data, text, label for messages).
    Size, file kind and nesting are bounded (:func:`read_config_text`, :func:`parse_toml`)."""
    path = resolve_path(explicit, name)
    if path is None:
        text, label = builtin_text(name), f"<built-in {name}>"
    else:
        label = str(path)
        text = read_config_text(path, f"{name}-style")
    return parse_toml(text, label), text, label


# ---------------------------------------------------------------------------------------
# Validation helpers: every failure names the file, the key, the value and what was expected.


def as_four(v: Any) -> tuple[float, float, float, float]:
    """Four floats (a length-4 sequence) as a typed 4-tuple; another length is a ValueError."""
    vals = [float(x) for x in v]
    if len(vals) != 4:
        raise ValueError(f"expected 4 numbers (HSAs A, B, C, D), got {len(vals)}")
    a, b, c, d = vals
    return (a, b, c, d)


# ---------------------------------------------------------------------------------------
# Model


def _hand_names(signs: tuple[float, ...]) -> list[str]:
    return ["right" if h > 0 else "left" for h in signs]


def read_handedness(r: _Reader, key: str) -> tuple[float, float, float, float]:
    """``key``: four of "right"/"left" for HSAs A..D (default the paper's alternating
    arrangement) as signs +1/-1; anything else is a one-line ConfigError."""
    v = r._get(key, None)
    if v is None:
        return DEFAULT_HANDEDNESS
    expected = (
        '4 strings "right" or "left" for HSAs A, B, C, D (e.g. ["right", "left", "right", "left"])'
    )
    if not isinstance(v, list) or len(v) != 4:
        raise ConfigError(f"{r.label}: key '{key}' = {_short(v)}, expected {expected}")
    for name, h in zip(HSA_NAMES, v, strict=True):
        if h not in HAND_NAMES or not isinstance(h, str):
            raise ConfigError(
                f"{r.label}: key '{key}' has {_short(h)} for HSA {name}, expected {expected}"
            )
    return tuple(1.0 if h == "right" else -1.0 for h in v)  # type: ignore[return-value]


def read_rigid_end(r: _Reader, key: str) -> float:
    return r.number(key, 0.0, lo=RIGID_END_MM[0], hi=RIGID_END_MM[1], unit="mm")


@dataclass(frozen=True)
class Twist:
    """The model file's ``[twist]`` section: yaw law psi = yaw_deg_per_deg * tau + yaw0_deg
    and per-HSA length terms length_e_mm * t + length_c_mm * t^2 with t = tau / tau_scale_deg
    (tau = the handedness-signed angle sum, ``kinematics.twist_sum_deg``)."""

    yaw_deg_per_deg: float = 0.0
    yaw0_deg: float = 0.0
    tau_scale_deg: float = 360.0
    length_e_mm: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)
    length_c_mm: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)


@dataclass(frozen=True, eq=False)  # arrays: == is identity
class Model:
    """The coupling model ``L = beta0 @ theta + beta1`` plus the geometry it was made for.

    beta0_mm_per_deg: (4, 4), beta1_mm: (4,), order A, B, C, D. Beyond the paper (all
    optional, the defaults give the paper's model exactly): rigid ends ``rigid_end_mm`` at
    both ends of every HSA, the HSAs' ``handedness`` (+1 right, -1 left), the ``twist``
    law (None: no yaw, no twist terms), the range it was fitted on (``theta_min_deg`` /
    ``theta_max_deg`` (4,) and ``tau_min_deg`` / ``tau_max_deg``; None when unknown) and
    the HSAs' creep ``creep_tau_s`` (``[creep] tau_s``: predictions on a time series follow
    the static ones through a first-order lag, :mod:`hsa_cli.creep`; None: no creep).
    """

    hsa_spacing_mm: float
    beta0_mm_per_deg: np.ndarray
    beta1_mm: np.ndarray
    extra: dict[str, Any] = field(default_factory=dict)  # [provenance], [fit], [notes]
    source: str = "<memory>"
    rigid_end_mm: float = 0.0
    handedness: tuple[float, float, float, float] = DEFAULT_HANDEDNESS
    structure: str | None = None  # informational: symmetric, paper, uncoupled, full...
    twist: Twist | None = None
    theta_min_deg: np.ndarray | None = None
    theta_max_deg: np.ndarray | None = None
    tau_min_deg: float | None = None
    tau_max_deg: float | None = None
    creep_tau_s: float | None = None

    @property
    def has_creep(self) -> bool:
        """True when the model file has a [creep] section with a time constant above 0."""
        return self.creep_tau_s is not None and self.creep_tau_s > 0

    @property
    def d_mm(self) -> float:
        """Radius of each HSA axis from the centre: the paper's d."""
        return self.hsa_spacing_mm / math.sqrt(2.0)

    @property
    def rest_length_mm(self) -> float:
        """Body length at all angles zero: the mean of beta1 (used for % errors)."""
        return float(np.mean(self.beta1_mm))

    @property
    def has_twist(self) -> bool:
        """True when the model file has a [twist] section (prediction is twist-aware)."""
        return self.twist is not None

    @property
    def has_range(self) -> bool:
        """True when the model knows the servo range it was fitted on ([range])."""
        return self.theta_min_deg is not None and self.theta_max_deg is not None

    def law(self):
        """Everything beyond the paper as a ``kinematics.TwistLaw`` (twist terms, rigid
        ends, handedness); all zeros without [twist] and rigid ends: the paper's model."""
        from hsa_cli.kinematics import TwistLaw

        tw = self.twist or Twist()
        return TwistLaw(
            yaw_deg_per_deg=float(tw.yaw_deg_per_deg),
            yaw0_deg=float(tw.yaw0_deg),
            # as_four: exactly four numbers, or a ValueError (a 1-tuple of terms would
            # broadcast over all four HSAs in lengths_from_angles_twist, an empty one vanish)
            e_mm=as_four(tw.length_e_mm),
            c_mm=as_four(tw.length_c_mm),
            tau_scale_deg=float(tw.tau_scale_deg),
            rigid_end_mm=float(self.rigid_end_mm),
            handedness=as_four(self.handedness),
        )

    def replace(self, **changes: Any) -> Model:
        """A copy with some fields changed (``dataclasses.replace``)."""
        import dataclasses

        return dataclasses.replace(self, **changes)

    @classmethod
    def uncoupled(
        cls,
        hsa_spacing_mm: float,
        alpha0_mm_per_deg: float,
        alpha1_mm: float,
        rest_length_mm: float,
        handedness: tuple[float, float, float, float] = DEFAULT_HANDEDNESS,
    ) -> Model:
        """The paper's baseline: beta0 = alpha0 I, beta1 = rest length + alpha1."""
        return cls(
            hsa_spacing_mm,
            alpha0_mm_per_deg * np.eye(4),
            np.full(4, rest_length_mm + alpha1_mm),
            {"provenance": {"structure": "uncoupled"}},
            "<uncoupled>",
            handedness=as_four(handedness),
            structure="uncoupled",
        )

    @classmethod
    def from_dict(cls, data: dict[str, Any], label: str) -> Model:
        """The model in parsed TOML ``data``; ``label`` names it in errors. Sections and keys
        outside :data:`MODEL_KEYS` are refused; [provenance], [fit], [notes] go to ``extra``."""
        r = _Reader(data, label, MODEL_KEYS)
        spacing = r.number("geometry.hsa_spacing_mm", lo=SPACING_MM[0], hi=SPACING_MM[1], unit="mm")
        rigid_end = read_rigid_end(r, "geometry.rigid_end_mm")
        hands = read_handedness(r, "geometry.handedness")
        beta0 = r.array(
            "coupling.beta0_mm_per_deg",
            (4, 4),
            lo=-BETA0_MAX_MM_PER_DEG,
            hi=BETA0_MAX_MM_PER_DEG,
            unit="mm/deg",
        )
        beta1 = r.array("coupling.beta1_mm", (4,), lo=LENGTH_MM[0], hi=LENGTH_MM[1], unit="mm")
        structure = (
            r.string("coupling.structure", max_len=40) if "structure" in data["coupling"] else None
        )
        twist = None
        if "twist" in data:  # a table: check_keys refused anything else
            g = YAW_GAIN_MAX_DEG_PER_DEG
            twist = Twist(
                yaw_deg_per_deg=r.number("twist.yaw_deg_per_deg", 0.0, lo=-g, hi=g, unit="deg/deg"),
                yaw0_deg=r.number(
                    "twist.yaw0_deg", 0.0, lo=-YAW0_MAX_DEG, hi=YAW0_MAX_DEG, unit="deg"
                ),
                tau_scale_deg=r.number(
                    "twist.tau_scale_deg",
                    360.0,
                    lo=TAU_SCALE_DEG[0],
                    hi=TAU_SCALE_DEG[1],
                    unit="deg",
                ),
                length_e_mm=tuple(
                    r.array(
                        "twist.length_e_mm",
                        (4,),
                        [0.0] * 4,
                        lo=-TWIST_LENGTH_MAX_MM,
                        hi=TWIST_LENGTH_MAX_MM,
                        unit="mm",
                    ).tolist()
                ),
                length_c_mm=tuple(
                    r.array(
                        "twist.length_c_mm",
                        (4,),
                        [0.0] * 4,
                        lo=-TWIST_LENGTH_MAX_MM,
                        hi=TWIST_LENGTH_MAX_MM,
                        unit="mm",
                    ).tolist()
                ),
            )
        tmin = tmax = None
        tau_lo = tau_hi = None
        if "range" in data:
            lo, hi = THETA_RANGE_DEG
            tmin = r.array("range.theta_min_deg", (4,), lo=lo, hi=hi, unit="deg")
            tmax = r.array("range.theta_max_deg", (4,), lo=lo, hi=hi, unit="deg")
            bad = np.flatnonzero(tmax < tmin)
            if bad.size:
                i = int(bad[0])
                raise ConfigError(
                    f"{label}: range.theta_max_deg[{i}] ({tmax[i]:g}) is below "
                    f"range.theta_min_deg[{i}] ({tmin[i]:g}) for HSA "
                    f"{HSA_NAMES[i]}, expected max >= min"
                )
            tlo, thi = TAU_RANGE_DEG
            box_lo, box_hi = _tau_bound(tmin, tmax, hands)
            tau_lo = r.number("range.tau_min_deg", box_lo, lo=tlo, hi=thi, unit="deg")
            tau_hi = r.number("range.tau_max_deg", box_hi, lo=tlo, hi=thi, unit="deg")
            if tau_hi < tau_lo:
                raise ConfigError(
                    f"{label}: range.tau_max_deg ({tau_hi:g}) is below "
                    f"range.tau_min_deg ({tau_lo:g}), expected max >= min"
                )
        creep_tau = None
        if "creep" in data:
            creep_tau = r.number("creep.tau_s", lo=CREEP_TAU_S[0], hi=CREEP_TAU_S[1], unit="s")
        if structure is None:
            prov = data.get("provenance")
            if isinstance(prov, dict) and isinstance(prov.get("structure"), str):
                structure = prov["structure"][:40]
        extra = {k: data[k] for k in MODEL_FREE_SECTIONS if k in data}
        return cls(
            spacing,
            beta0,
            beta1,
            extra,
            label,
            rigid_end_mm=rigid_end,
            handedness=hands,
            structure=structure,
            twist=twist,
            theta_min_deg=tmin,
            theta_max_deg=tmax,
            tau_min_deg=tau_lo,
            tau_max_deg=tau_hi,
            creep_tau_s=creep_tau,
        )

    def to_toml(self, header: str = "") -> str:
        """TOML text in the model file format: [geometry], [coupling], then [twist],
        [range] and [creep] when the model has them, then the extra (report) sections."""
        import tomlkit

        doc = tomlkit.document()
        if header:
            for line in header.strip().splitlines():
                doc.add(tomlkit.comment(line))
        geo = tomlkit.table()
        geo.add("hsa_spacing_mm", float(self.hsa_spacing_mm))
        geo.add("rigid_end_mm", float(self.rigid_end_mm))
        geo.add("handedness", _hand_names(self.handedness))
        doc.add("geometry", geo)
        cpl = tomlkit.table()
        if self.structure:
            cpl.add("structure", str(self.structure))
        rows = tomlkit.array()
        rows.multiline(True)
        for row in self.beta0_mm_per_deg:
            rows.append([float(x) for x in row])
        cpl.add("beta0_mm_per_deg", rows)
        cpl.add("beta1_mm", [float(x) for x in self.beta1_mm])
        doc.add("coupling", cpl)
        if self.twist is not None:
            tw = tomlkit.table()
            tw.add("yaw_deg_per_deg", float(self.twist.yaw_deg_per_deg))
            tw.add("yaw0_deg", float(self.twist.yaw0_deg))
            tw.add("tau_scale_deg", float(self.twist.tau_scale_deg))
            tw.add("length_e_mm", [float(x) for x in self.twist.length_e_mm])
            tw.add("length_c_mm", [float(x) for x in self.twist.length_c_mm])
            doc.add("twist", tw)
        if self.theta_min_deg is not None and self.theta_max_deg is not None:  # has_range
            rg = tomlkit.table()
            rg.add("theta_min_deg", [float(x) for x in self.theta_min_deg])
            rg.add("theta_max_deg", [float(x) for x in self.theta_max_deg])
            lo, hi = _tau_bound(self.theta_min_deg, self.theta_max_deg, self.handedness)
            rg.add("tau_min_deg", float(lo if self.tau_min_deg is None else self.tau_min_deg))
            rg.add("tau_max_deg", float(hi if self.tau_max_deg is None else self.tau_max_deg))
            doc.add("range", rg)
        if self.creep_tau_s is not None:
            cr = tomlkit.table()
            cr.add("tau_s", float(self.creep_tau_s))
            doc.add("creep", cr)
        for key, value in self.extra.items():
            if key not in ("twist", "range", "creep"):
                doc.add(key, value)
        return tomlkit.dumps(doc)


def _tau_bound(theta_min_deg, theta_max_deg, handedness) -> tuple[float, float]:
    """The extreme tau = sum_i h_i theta_i over the box theta_min..theta_max."""
    h = np.asarray(handedness, float)
    lo_t, hi_t = np.asarray(theta_min_deg, float), np.asarray(theta_max_deg, float)
    a, b = h * lo_t, h * hi_t
    return float(np.sum(np.minimum(a, b))), float(np.sum(np.maximum(a, b)))


def load_model(path: str | Path | None = None) -> Model:
    """Load the model by the lookup order (``--model``, ./configs/model.toml, built-in)."""
    data, _text, label = read_toml(path, "model.toml")
    return Model.from_dict(data, label)


# ---------------------------------------------------------------------------------------
# Rig


# floats (one servo, the twin's per-tick loop) or arrays ((4,): A..D); coefficients alike
@overload
def pulse_from_theta_us(theta_deg: float, pulse_at_0deg_us: float, us_per_deg: float) -> float: ...
@overload
def pulse_from_theta_us(
    theta_deg: np.ndarray, pulse_at_0deg_us: float | np.ndarray, us_per_deg: float | np.ndarray
) -> np.ndarray: ...
def pulse_from_theta_us(theta_deg, pulse_at_0deg_us, us_per_deg):
    """The linear servo calibration: pulse_us = pulse_at_0deg_us + us_per_deg * theta_deg,
    elementwise, unrounded and unchecked. The one copy of the formula: ServoConfig, the
    driver, the calibration fit and the simulated twin (with its units' true constants)
    all use it."""
    return pulse_at_0deg_us + us_per_deg * theta_deg


@overload
def theta_from_pulse_deg(pulse_us: float, pulse_at_0deg_us: float, us_per_deg: float) -> float: ...
@overload
def theta_from_pulse_deg(
    pulse_us: np.ndarray, pulse_at_0deg_us: float | np.ndarray, us_per_deg: float | np.ndarray
) -> np.ndarray: ...
def theta_from_pulse_deg(pulse_us, pulse_at_0deg_us, us_per_deg):
    """The inverse of :func:`pulse_from_theta_us`: theta_deg = (pulse_us -
    pulse_at_0deg_us) / us_per_deg, elementwise (a pulse of 0 is not special here)."""
    return (pulse_us - pulse_at_0deg_us) / us_per_deg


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
        return pulse_from_theta_us(
            np.asarray(theta_deg, dtype=float), self.pulse_at_0deg_us, self.us_per_deg
        )

    def theta_from_pulse(self, pulse_us: np.ndarray | float) -> np.ndarray:
        return theta_from_pulse_deg(
            np.asarray(pulse_us, dtype=float), self.pulse_at_0deg_us, self.us_per_deg
        )


@dataclass(frozen=True, eq=False)  # arrays: == is identity
class Offset:
    """Pose of a model frame (B or P) in its rigid body's frame: mm and quaternion xyzw."""

    position_mm: np.ndarray
    quat_xyzw: np.ndarray


@dataclass(frozen=True, eq=False)  # arrays: == is identity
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
    handedness: tuple[float, float, float, float] = DEFAULT_HANDEDNESS  # +1 right, -1 left
    rigid_end_mm: float = 0.0  # straight rigid end at both ends of every HSA
    # the motion capture's up axis: Motive streams Y-up unless set to Z-up (viewers want Z)
    up_axis: str = "y"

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
        return Model.uncoupled(
            self.hsa_spacing_mm,
            self.alpha0_mm_per_deg,
            self.alpha1_mm,
            self.rest_length_mm,
            self.handedness,
        )

    @classmethod
    def from_dict(cls, data: dict[str, Any], label: str, text: str = "") -> Rig:
        """The rig in parsed TOML ``data`` (``text``: its source, kept for recordings);
        sections and keys outside :data:`RIG_KEYS` are refused, like every bad value."""
        r = _Reader(data, label, RIG_KEYS)
        r.integer("schema_version", 1, lo=1, hi=1)
        tlo, thi = THETA_RANGE_DEG
        tmin = r.number("servos.theta_min_deg", lo=tlo, hi=thi, unit="deg")
        tmax = r.number("servos.theta_max_deg", lo=tlo, hi=thi, unit="deg")
        if tmax <= tmin:
            raise ConfigError(
                f"{label}: servos.theta_max_deg ({tmax:g}) must exceed "
                f"servos.theta_min_deg ({tmin:g})"
            )
        servos = []
        for name in HSA_NAMES:
            k = f"servos.{name}"
            pulse: dict[str, Any] = {
                "lo": 0.0,
                "lo_open": True,
                "hi": MAESTRO_PULSE_MAX_US,
                "unit": "us",
            }
            s = ServoConfig(
                name=name,
                channel=r.integer(f"{k}.channel", lo=MAESTRO_CHANNELS[0], hi=MAESTRO_CHANNELS[1]),
                pulse_at_0deg_us=r.number(f"{k}.pulse_at_0deg_us", **pulse),
                us_per_deg=r.number(
                    f"{k}.us_per_deg",
                    lo=-US_PER_DEG_RANGE[1],
                    hi=US_PER_DEG_RANGE[1],
                    unit="us/deg",
                ),
                pulse_min_us=r.number(f"{k}.pulse_min_us", **pulse),
                pulse_max_us=r.number(f"{k}.pulse_max_us", **pulse),
            )
            if abs(s.us_per_deg) < US_PER_DEG_RANGE[0]:
                raise ConfigError(
                    f"{label}: key '{k}.us_per_deg' = {s.us_per_deg:g}, expected a non-zero "
                    f"slope in us per degree ({US_PER_DEG_RANGE[0]:g}..{US_PER_DEG_RANGE[1]:g} "
                    "in size, negative for servos turning the other way)"
                )
            if s.pulse_max_us <= s.pulse_min_us:
                raise ConfigError(
                    f"{label}: {k}.pulse_max_us must exceed {k}.pulse_min_us "
                    f"(got {s.pulse_min_us:g}..{s.pulse_max_us:g} us)"
                )
            servos.append(s)
        chans = [s.channel for s in servos]
        if len(set(chans)) != 4:
            raise ConfigError(f"{label}: servo channels {chans} must be four different channels")

        def offset(key: str) -> Offset:
            pos = r.array(
                f"{key}.position_mm",
                (3,),
                default=[0.0, 0.0, 0.0],
                lo=-OFFSET_MAX_MM,
                hi=OFFSET_MAX_MM,
                unit="mm",
            )
            q = r.array(f"{key}.quat_xyzw", (4,), default=[0.0, 0.0, 0.0, 1.0])
            n = float(np.linalg.norm(q))
            if abs(n - 1.0) > 1e-3:
                raise ConfigError(
                    f"{label}: key '{key}.quat_xyzw' has norm {n:.4f}, expected "
                    "a unit quaternion (x, y, z, w)"
                )
            return Offset(pos, q / n)

        rest = r.number("geometry.rest_length_mm", lo=LENGTH_MM[0], hi=LENGTH_MM[1], unit="mm")
        alpha1 = r.number("hsa.alpha1_mm", lo=-ALPHA1_MAX_MM, hi=ALPHA1_MAX_MM, unit="mm")
        if not LENGTH_MM[0] <= rest + alpha1 <= LENGTH_MM[1]:
            raise ConfigError(
                f"{label}: geometry.rest_length_mm + hsa.alpha1_mm = "
                f"{rest + alpha1:g}, expected an HSA length of "
                f"{LENGTH_MM[0]:g}..{LENGTH_MM[1]:g} mm at theta = 0"
            )
        return cls(
            hsa_spacing_mm=r.number(
                "geometry.hsa_spacing_mm", lo=SPACING_MM[0], hi=SPACING_MM[1], unit="mm"
            ),
            rest_length_mm=rest,
            alpha0_mm_per_deg=r.number(
                "hsa.alpha0_mm_per_deg",
                lo=-ALPHA0_MAX_MM_PER_DEG,
                hi=ALPHA0_MAX_MM_PER_DEG,
                unit="mm/deg",
            ),
            alpha1_mm=alpha1,
            theta_min_deg=tmin,
            theta_max_deg=tmax,
            servos=tuple(servos),
            on_interrupt=r.string("servos.on_interrupt", "hold", choices=("hold", "home")),
            maestro_protocol=r.string("maestro.protocol", "compact", choices=("compact", "pololu")),
            maestro_device_number=r.integer("maestro.device_number", 12, lo=0, hi=127),
            maestro_crc=r.boolean("maestro.crc", False),
            maestro_timeout_s=r.number(
                "maestro.timeout_s", 0.5, lo=0.0, lo_open=True, hi=MAESTRO_TIMEOUT_S, unit="s"
            ),
            base_body=r.string("mocap.base_body", "base"),
            platform_body=r.string("mocap.platform_body", "platform"),
            up_axis=r.string("mocap.up_axis", "y", choices=("y", "z")),
            base_offset=offset("mocap.base_offset"),
            platform_offset=offset("mocap.platform_offset"),
            source=label,
            text=text,
            handedness=read_handedness(r, "geometry.handedness"),
            rigid_end_mm=read_rigid_end(r, "geometry.rigid_end_mm"),
        )


def load_rig(path: str | Path | None = None) -> Rig:
    """Load the rig by the lookup order (``--config``, ./configs/rig.toml, built-in)."""
    data, text, label = read_toml(path, "rig.toml")
    return Rig.from_dict(data, label, text)
