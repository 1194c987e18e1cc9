"""One way to validate config values (rig, model, sim, trajectory, calibration files).

Every check raises one one-line :class:`~hsa_cli.errors.ConfigError` of the form
``FILE: key 'KEY' = VALUE, expected WHAT``: it names the file (the label the caller passes),
the dotted key, the value as given and the expected type or range. Numbers must be TOML
numbers (not bools, not strings), finite (NaN and inf refused) and inside the range.

* :func:`check_number` - one value; :func:`range_text` - a range in words;
* :class:`ConfigReader` - typed access to a parsed TOML table by dotted key
  (``number``, ``integer``, ``string``, ``boolean``, ``array``), built on the same checks;
* :func:`check_keys` - the one unknown-key check: a parsed table against a *schema* (the
  sections and keys a file may have), so a misspelt ``[geometryy]`` or ``pulse_min_uss`` is
  a ConfigError naming the file, the dotted key, the keys allowed there and, when one is
  close, ``did you mean``. ``ConfigReader(data, label, schema)`` runs it first, and refuses
  (as a bug) to read a key its schema does not declare, so schema and reader cannot drift.

Ranges read ``lo..hi unit`` (``"1..1000 mm"``, ``"> 0 s"``); ``notation="interval"`` gives
``[lo, hi] unit`` / ``(lo, hi] unit`` instead (the sim config's documented messages).
"""

from __future__ import annotations

import difflib
import math
import re
from collections.abc import Mapping
from typing import Any, Final, TypeAlias

import numpy as np

from hsa_cli.errors import ConfigError


def number_cell(where: str, cell: str, *, finite: bool = False) -> float:
    """A CSV cell as a float; ``where`` names it ("FILE: row 3, column x"). A cell that is
    not a number (or, with ``finite``, is nan/inf) is a one-line InputError."""
    from hsa_cli.errors import InputError

    try:
        v = float(cell)
    except ValueError:
        raise InputError(f"{where}: {cell!r} is not a number") from None
    if finite and not math.isfinite(v):
        raise InputError(f"{where}: {cell!r}, expected a finite number")
    return v


def _fmt(x: float) -> str:
    return f"{x:g}"


NOTATIONS = ("words", "interval")


def range_text(
    lo: float | None,
    hi: float | None,
    unit: str = "",
    *,
    lo_open: bool = False,
    hi_open: bool = False,
    notation: str = "words",
) -> str:
    """The expected range in words, e.g. ``"1..1000 mm"``, ``"> 0 s"``, ``"<= 86400 s"``;
    with ``notation="interval"`` and both bounds ``"[0, 50] mm"``, ``"(0, 10000] Hz"``."""
    u = f" {unit}" if unit else ""
    if notation not in NOTATIONS:
        raise ValueError(f"notation {notation!r}, expected one of {', '.join(NOTATIONS)}")
    if notation == "interval" and lo is not None and hi is not None:
        return f"{'(' if lo_open else '['}{_fmt(lo)}, {_fmt(hi)}{')' if hi_open else ']'}{u}"
    if lo is not None and hi is not None:
        if not (lo_open or hi_open):
            return f"{_fmt(lo)}..{_fmt(hi)}{u}"
        return f"{'>' if lo_open else '>='} {_fmt(lo)} and {'<' if hi_open else '<='} {_fmt(hi)}{u}"
    if lo is not None:
        return f"{'>' if lo_open else '>='} {_fmt(lo)}{u}"
    if hi is not None:
        return f"{'<' if hi_open else '<='} {_fmt(hi)}{u}"
    return f"a finite number{u}"


def check_number(
    v: Any,
    where: str,
    key: str,
    *,
    lo: float | None = None,
    hi: float | None = None,
    lo_open: bool = False,
    hi_open: bool = False,
    unit: str = "",
    nonzero: bool = False,
    notation: str = "words",
) -> float:
    """``v`` as a float if it is a finite TOML number (int or float, not a bool) within the
    range; else a one-line ConfigError ``where: key 'key' = v, expected RANGE``."""
    expected = range_text(lo, hi, unit, lo_open=lo_open, hi_open=hi_open, notation=notation)
    if isinstance(v, bool) or not isinstance(v, int | float):
        raise ConfigError(
            f"{where}: key '{key}' = {_short(v)}, expected a number"
            + (f" ({expected})" if lo is not None or hi is not None else "")
        )
    try:
        f = float(v)
    except OverflowError:  # a TOML integer beyond float range
        f = math.inf if v > 0 else -math.inf
    shown = str(f) if math.isfinite(f) or isinstance(v, float) else _short(v)
    if not math.isfinite(f):
        raise ConfigError(
            f"{where}: key '{key}' = {shown}, expected a finite number"
            + (f" ({expected})" if lo is not None or hi is not None else "")
        )
    if (lo is not None and (f < lo or (lo_open and f == lo))) or (
        hi is not None and (f > hi or (hi_open and f == hi))
    ):
        raise ConfigError(f"{where}: key '{key}' = {shown}, expected {expected}")
    if nonzero and f == 0:
        raise ConfigError(f"{where}: key '{key}' = 0, expected a non-zero number ({expected})")
    return f


def _short(v: Any) -> str:
    text = repr(v)
    return text if len(text) <= 60 else text[:57] + "..."


# ---------------------------------------------------------------------------------------
# Known sections and keys


class _Free:
    """Marker of a free-form table in a schema: any keys, any values, not checked."""

    def __repr__(self) -> str:
        return "FREE"


VALUE: Final = None  # a schema leaf: one value (its type and range are the reader's checks)
FREE: Final = _Free()  # a table whose contents are free-form (reports such as [fit])
NOTES: Final = "notes"  # the free-form [notes] table every rig, model and sim file may have

Schema: TypeAlias = Mapping[str, "Schema | _Free | None"]
"""The sections and keys a config may have: ``{"geometry": {"hsa_spacing_mm": VALUE, ...},
"schema_version": VALUE, "fit": FREE}``. A nested mapping is a table; ``VALUE`` any value."""

_BARE_KEY = re.compile(r"[A-Za-z0-9_-]+")


def _key_text(parts: list[str]) -> str:
    """A dotted key for a one-line message: bare parts as they are, others quoted like TOML
    (a newline in a quoted key shows as \\n), cut to 80 characters."""
    text = ".".join(
        p if _BARE_KEY.fullmatch(p) else '"' + p.encode("unicode_escape").decode() + '"'
        for p in parts
    )
    return text if len(text) <= 80 else text[:77] + "..."


def _did_you_mean(key: str, allowed: list[str]) -> str | None:
    """The allowed key closest to ``key`` (case-insensitive, difflib), or None."""
    by_lower = {a.lower(): a for a in allowed}
    best = difflib.get_close_matches(key.lower(), list(by_lower), n=1, cutoff=0.6)
    return by_lower[best[0]] if best else None


def check_keys(data: Mapping[str, Any], label: str, schema: Schema) -> None:
    """Refuse a key of ``data`` (parsed TOML) that ``schema`` does not declare, at any depth
    of declared tables; a declared table given as a plain value is refused too. The error is
    one line naming ``label`` (the file; a trajectory passes "FILE: keyframe 3"), the dotted
    key, the keys allowed there and the closest one when it is close (difflib)::

        rig.toml: unknown section [servos.AA] (expected one of theta_min_deg, theta_max_deg,
        on_interrupt, A, B, C, D; did you mean [servos.A]?)

    (``unknown key 'servos.A.pulse_min_uss'`` for a value.) FREE tables and VALUE leaves are
    not looked into."""
    _check_table(data, label, schema, [])


def _check_table(table: Mapping[str, Any], label: str, known: Schema, path: list[str]) -> None:
    # recursion only into the schema's own tables: as deep as the schema (3 levels), no more
    for key, value in table.items():
        if key not in known:
            raise ConfigError(_unknown(label, known, path, key, isinstance(value, dict)))
        sub = known[key]
        if isinstance(sub, Mapping):
            if not isinstance(value, dict):
                raise ConfigError(
                    f"{label}: key '{_key_text([*path, key])}' = {_short(value)}, expected "
                    f"a table (with keys {', '.join(sub)})"
                )
            _check_table(value, label, sub, [*path, key])


def _unknown(label: str, known: Schema, path: list[str], key: str, is_table: bool) -> str:
    """The message for ``key`` (a table when ``is_table``), unknown in table ``path``. The
    "did you mean" is the closest known key of the same kind (a section for a section)."""
    name = _key_text([*path, key])
    same_kind = [k for k, v in known.items() if (v is not VALUE) == is_table]
    close = _did_you_mean(key, same_kind)
    hint = ""
    if close is not None:
        near = _key_text([*path, close])
        hint = f"; did you mean [{near}]?" if is_table else f"; did you mean '{near}'?"
    what = f"unknown section [{name}]" if is_table else f"unknown key '{name}'"
    return f"{label}: {what} (expected one of {', '.join(known)}{hint})"


def _declared(schema: Schema, key: str) -> bool:
    node: Schema | _Free | None = schema
    for part in key.split("."):
        if isinstance(node, _Free):
            return True
        if not isinstance(node, Mapping) or part not in node:
            return False
        node = node[part]
    return True


class ConfigReader:
    """Typed access to parsed TOML by dotted key; every failure is a one-line ConfigError
    naming the file (``label``), the key, the value and the expected type or range.

    With a ``schema`` (:data:`Schema`), unknown sections and keys are refused at once
    (:func:`check_keys`), and reading a key the schema does not declare is a bug
    (LookupError): the schema is the complete list of what the reader reads."""

    def __init__(self, data: dict[str, Any], label: str, schema: Schema | None = None) -> None:
        self.data = data
        self.label = label
        self.schema = schema
        if schema is not None:
            check_keys(data, label, schema)

    def _get(self, key: str, default: Any = ...) -> Any:
        if self.schema is not None and not _declared(self.schema, key):
            raise LookupError(f"config key {key!r} is read but not in the reader's schema")
        node: Any = self.data
        parts = key.split(".")
        for i, part in enumerate(parts):
            if not isinstance(node, dict):
                where = ".".join(parts[:i])
                raise ConfigError(
                    f"{self.label}: key '{where}' = {_short(node)}, expected a "
                    f"table (with key '{key}')"
                )
            if part not in node:
                if default is not ...:
                    return default
                raise ConfigError(f"{self.label}: missing key '{key}'")
            node = node[part]
        return node

    def number(
        self,
        key: str,
        default: Any = ...,
        *,
        positive: bool = False,
        lo: float | None = None,
        hi: float | None = None,
        lo_open: bool = False,
        hi_open: bool = False,
        unit: str = "",
        nonzero: bool = False,
        notation: str = "words",
    ) -> float:
        """A finite number (not a bool, not a string); ``positive`` means > 0; ``lo``/``hi``
        bound it (inclusive unless ``lo_open``/``hi_open``); ``unit`` and ``notation`` (see
        :func:`range_text`) shape the message."""
        v = self._get(key, default)
        if positive and lo is None and hi is None:
            v = check_number(v, self.label, key, unit=unit)
            if v <= 0:
                raise ConfigError(f"{self.label}: key '{key}' = {v}, expected a positive number")
            return v
        if positive and lo is None:
            lo, lo_open = 0.0, True
        return check_number(
            v,
            self.label,
            key,
            lo=lo,
            hi=hi,
            lo_open=lo_open,
            hi_open=hi_open,
            unit=unit,
            nonzero=nonzero,
            notation=notation,
        )

    def integer(
        self, key: str, default: Any = ..., *, lo: int | None = None, hi: int | None = None
    ) -> int:
        v = self._get(key, default)
        if isinstance(v, bool) or not isinstance(v, int):
            raise ConfigError(
                f"{self.label}: key '{key}' = {_short(v)}, expected an integer"
                + (f" ({lo}..{hi})" if lo is not None and hi is not None else "")
            )
        if (lo is not None and v < lo) or (hi is not None and v > hi):
            raise ConfigError(f"{self.label}: key '{key}' = {_short(v)}, expected {lo}..{hi}")
        return v

    def string(
        self,
        key: str,
        default: Any = ...,
        *,
        choices: tuple[str, ...] | None = None,
        max_len: int = 200,
    ) -> str:
        v = self._get(key, default)
        if not isinstance(v, str):
            raise ConfigError(f"{self.label}: key '{key}' = {_short(v)}, expected a string")
        if choices is not None and v not in choices:
            raise ConfigError(
                f"{self.label}: key '{key}' = {_short(v)}, expected one of {', '.join(choices)}"
            )
        if len(v) > max_len or "\n" in v:
            raise ConfigError(
                f"{self.label}: key '{key}' = {_short(v)}, expected one line of "
                f"at most {max_len} characters"
            )
        return v

    def boolean(self, key: str, default: Any = ...) -> bool:
        v = self._get(key, default)
        if not isinstance(v, bool):
            raise ConfigError(f"{self.label}: key '{key}' = {_short(v)}, expected true or false")
        return v

    def array(
        self,
        key: str,
        shape: tuple[int, ...],
        default: Any = ...,
        *,
        lo: float | None = None,
        hi: float | None = None,
        unit: str = "",
        notation: str = "words",
    ) -> np.ndarray:
        """A numeric array of exactly ``shape`` (nested lists of TOML numbers; no strings,
        no bools), every element finite and within ``lo``..``hi`` when given."""
        v = self._get(key, default)
        what = (
            " x ".join(str(n) for n in shape)
            + " numbers"
            + (" (4 lists of 4)" if shape == (4, 4) else "")
        )
        if not _has_shape(v, shape):
            got = _shape_of(v)
            raise ConfigError(
                f"{self.label}: key '{key}' "
                + (f"has shape {got}" if got is not None else f"= {_short(v)}")
                + f", expected {what}"
            )
        flat = list(_flatten(v))
        for x in flat:
            if isinstance(x, bool) or not isinstance(x, int | float):
                raise ConfigError(
                    f"{self.label}: key '{key}' contains {_short(x)}, expected {what}"
                )
        try:
            arr = np.array(flat, dtype=float).reshape(shape)
        except OverflowError:
            arr = np.full(shape, np.inf)
        if not np.all(np.isfinite(arr)):
            raise ConfigError(
                f"{self.label}: key '{key}' contains NaN or inf, expected finite "
                f"numbers"
                + (
                    f" ({range_text(lo, hi, unit, notation=notation)})"
                    if lo is not None or hi is not None
                    else ""
                )
            )
        if (lo is not None and np.any(arr < lo)) or (hi is not None and np.any(arr > hi)):
            bad = arr[
                (arr < (lo if lo is not None else -np.inf))
                | (arr > (hi if hi is not None else np.inf))
            ]
            raise ConfigError(
                f"{self.label}: key '{key}' contains {_fmt(float(bad[0]))}, "
                f"expected every element "
                f"{range_text(lo, hi, unit, notation=notation)}"
            )
        return arr


def _has_shape(v: Any, shape: tuple[int, ...]) -> bool:
    if not shape:
        return not isinstance(v, list | dict)
    return isinstance(v, list) and len(v) == shape[0] and all(_has_shape(x, shape[1:]) for x in v)


def _shape_of(v: Any) -> tuple[int, ...] | None:
    """The shape of a regular nested list (``(3,)``, ``(3, 4)``), or None for a non-list."""
    if not isinstance(v, list):
        return None
    shape = [len(v)]
    node = v
    while node and isinstance(node[0], list) and len(shape) < 4:
        shape.append(len(node[0]))
        node = node[0]
    return tuple(shape)


def _flatten(v: Any) -> Any:
    if isinstance(v, list):
        for x in v:
            yield from _flatten(x)
    else:
        yield v
