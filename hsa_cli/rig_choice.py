"""Which rig applies to a recording: one rule for `hsa fit`, `hsa evaluate` and `hsa export`.

The rig.toml a recording carries (attached by the writer) describes the rig it was made
on; ``--config`` names another one explicitly (the lab may have corrected offsets since).
Order: ``--config`` when given, else the attached rig.toml, else the usual lookup
(``./configs/rig.toml``, the built-in copy). The attachment is parsed with
:func:`hsa_cli.model.parse_toml` (bounded size and nesting), never with ``tomllib``
directly.

Two strictnesses: :func:`rig_for_recording` (evaluate, export) counts an attachment that
does not parse as none; :func:`rig_for_sweep` (fit, whose model file records the rig) refuses
it, and requires every file of the fit to have been made on one rig (:func:`rig_fingerprint`).
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from hsa_cli.errors import ConfigError, FitError, RecordingError
from hsa_cli.model import Rig, load_rig, parse_toml

if TYPE_CHECKING:  # only its type: the rule itself needs no recording layer
    from hsa_cli.recording import Recording


def sha256_file(path: Path) -> str:
    """The hex SHA-256 of a file, read in 1 MiB blocks."""
    h = hashlib.sha256()
    with path.open("rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def rig_fingerprint(rig: Rig) -> dict[str, Any]:
    """What must agree between recordings fitted together: geometry, calibration, bodies
    and offsets (comments, sources and safety windows may differ)."""
    return {
        "geometry.hsa_spacing_mm": rig.hsa_spacing_mm,
        **{f"servos.{s.name}.channel": s.channel for s in rig.servos},
        **{f"servos.{s.name}.pulse_at_0deg_us": s.pulse_at_0deg_us for s in rig.servos},
        **{f"servos.{s.name}.us_per_deg": s.us_per_deg for s in rig.servos},
        "mocap.base_body": rig.base_body,
        "mocap.platform_body": rig.platform_body,
        "mocap.base_offset.position_mm": tuple(rig.base_offset.position_mm.tolist()),
        "mocap.base_offset.quat_xyzw": tuple(np.round(rig.base_offset.quat_xyzw, 9).tolist()),
        "mocap.platform_offset.position_mm": tuple(rig.platform_offset.position_mm.tolist()),
        "mocap.platform_offset.quat_xyzw": tuple(
            np.round(rig.platform_offset.quat_xyzw, 9).tolist()
        ),
    }


def attached_label(rec: Recording, path: Path | str | None = None) -> str:
    return f"{path if path is not None else rec.path} (attached rig.toml)"


def attached_rig(rec: Recording, path: Path | str | None = None) -> Rig | None:
    """The rig.toml attached to ``rec`` (``Recording.rig_toml``), or None when it has none;
    a ConfigError naming the recording when the attachment is not a valid (bounded) rig
    config."""
    text = rec.rig_toml
    if not text:
        return None
    label = attached_label(rec, path)
    return Rig.from_dict(parse_toml(text, label), label, text)


def rig_for_recording(rec: Recording | None, config: str | Path | None) -> Rig:
    """`hsa evaluate` / `hsa export`: ``config`` when given, else the rig attached to
    ``rec`` (an attachment that does not parse counts as none), else the usual lookup."""
    if config is not None or rec is None:
        return load_rig(config)
    try:
        rig = attached_rig(rec)
    except ConfigError:
        rig = None
    return rig if rig is not None else load_rig(None)


@dataclass
class RigChoice:
    """The rig of a set of recordings and one line saying where it came from."""

    rig: Rig
    origin: str


def check_same_rig(rigs: list[tuple[Path, Rig]]) -> None:
    """FitError when the recordings were made on rigs whose fingerprints differ."""
    first_path, first = rigs[0]
    want = rig_fingerprint(first)
    for path, rig in rigs[1:]:
        got = rig_fingerprint(rig)
        diff = [k for k in want if want[k] != got[k]]
        if diff:
            k = diff[0]
            raise FitError(
                f"mixed rigs: {first_path} and {path} were made with different rig "
                f"configurations ({k} = {want[k]} vs {got[k]}"
                f"{f', and {len(diff) - 1} more key(s)' if len(diff) > 1 else ''});"
                " expected recordings of one rig, fit them separately"
            )


def rig_for_sweep(recordings: list[tuple[Path, Recording]], config: Path | None) -> RigChoice:
    """`hsa fit`: the rig of every recording (attached, else ``config``/the lookup) must
    agree; an attachment that does not parse is a RecordingError. An explicit ``config``
    then wins over the attached rigs (as in evaluate and export), and ``origin`` says so."""
    rigs: list[tuple[Path, Rig]] = []
    origins: list[str] = []
    for path, rec in recordings:
        try:
            rig = attached_rig(rec, path)
        except ConfigError as exc:
            raise RecordingError(str(exc)) from None
        if rig is not None:
            rigs.append((path, rig))
            origins.append(attached_label(rec, path))
        else:
            rig = load_rig(config)
            rigs.append((path, rig))
            origins.append(f"{rig.source} (--config; {path} has no attached rig.toml)")
    check_same_rig(rigs)
    rig, origin = rigs[0][1], origins[0]
    if config is not None and origin.endswith("(attached rig.toml)"):
        rig = load_rig(config)
        origin = f"{rig.source} (--config, overriding {origin})"
    return RigChoice(rig, origin)
