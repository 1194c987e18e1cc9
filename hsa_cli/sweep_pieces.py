"""The pieces of one (possibly resumed) sweep and THE rule that merges them by state index,
shared by ``hsa sweep --resume`` (hsa_cli.sweep.resume_set), ``hsa fit``
(hsa_cli.sweep_data.gather_states) and ``hsa merge`` (hsa_cli.recording.merge).

- One piece type, :class:`SweepPiece`: a recording's label, its hsa.SweepState messages in
  recorded order, whether it is a sweep's (``sweep_grid`` in its metadata), its metadata and
  the log time of its last message (plain data: the callers read the files).
- One state checker, :func:`check_state`: a message is an object whose ``index`` is an
  integer (a bool is not) on the grid when the grid is known (0 or more otherwise), whose
  ``theta_deg`` is 4 finite angles (those of the grid state ``index`` when the grid is
  known) and whose ``status`` is one of :data:`STATUSES`; anything else is a one-line
  RecordingError naming the piece, the message and the field.
- One merge rule, :func:`merge_sweep_pieces`, over pieces in the order given: a settled
  state beats an unsettled one (timeout, bad) whichever piece holds it; among two of equal
  standing the later record wins (later on the command line, later within a file). A
  later timed-out or bad run of a state cannot throw away a settled one recorded earlier,
  and a re-recorded settled state (a resumed or repeated sweep) replaces the older one.

Pure: no I/O, no printing (what to tell the user comes back as ``notices``); imports only
numpy and the errors, so the sweep core uses it without the recording layer or the fit.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

from hsa_cli.errors import FitError, InputError, RecordingError

# The outcome of a state in its hsa.SweepState summary (the recording layer's
# hsa_cli.recording.summary.STATUSES is the same tuple; tests/test_sweep_layers.py checks).
STATUSES = ("settled", "timeout", "bad")

MAX_SHOWN_CHARS = 40  # longest value quoted in an error message (files may hold anything)


def shown(value: Any) -> str:
    """``repr(value)``, cut to MAX_SHOWN_CHARS, for one-line errors about file contents."""
    text = repr(value)
    return text if len(text) <= MAX_SHOWN_CHARS else text[: MAX_SHOWN_CHARS - 3] + "..."


class StateGrid(Protocol):
    """What the checker needs of a sweep grid (``hsa_cli.sweep.Grid``)."""

    @property
    def n_states(self) -> int: ...

    def theta_from_index(self, index: int) -> np.ndarray: ...

    def describe(self) -> dict[str, Any]: ...


@dataclass(frozen=True)
class SweepPiece:
    """One recording of a sweep, as plain data: its ``label`` (the path as given, for
    messages), its hsa.SweepState messages in recorded order (``states``), whether its
    metadata says it is a sweep's (``is_sweep``: ``sweep_grid``; a sweep piece that stopped
    before its first state has no summary), its ``metadata`` (name -> value; ``sweep_grid``
    is the grid's JSON) and its last message's log time (epoch s), if known.

    ``SweepPiece(label, states, is_sweep)`` is what ``hsa fit`` and ``hsa merge`` build;
    :meth:`from_metadata` builds one from a recording's metadata (``hsa sweep --resume``,
    hsa_cli.sweep_recording.resume_piece)."""

    label: str
    states: Sequence[Any]
    is_sweep: bool = True
    metadata: Mapping[str, Any] = field(default_factory=dict)
    last_time_s: float | None = None

    @classmethod
    def from_metadata(
        cls,
        label: str,
        metadata: Mapping[str, Any],
        states: Sequence[Any],
        last_time_s: float | None = None,
    ) -> SweepPiece:
        """The piece of a recording with this metadata (a sweep's when it has
        ``sweep_grid``) and these hsa.SweepState messages."""
        meta = dict(metadata or {})
        return cls(label, list(states), "sweep_grid" in meta, meta, last_time_s)


def _finite_angles(theta: Any) -> bool:
    return (
        isinstance(theta, list)
        and len(theta) == 4
        and all(
            isinstance(x, int | float) and not isinstance(x, bool) and math.isfinite(x)
            for x in theta
        )
    )


def check_state(
    s: Any, n: int, label: str, grid: StateGrid | None = None
) -> tuple[int, np.ndarray, str]:
    """(index, theta_deg (4,) deg, status) of the ``n``-th (1-based) /sweep/state message
    of the piece ``label``, or a one-line RecordingError naming the piece, the message and
    the field. With ``grid`` the index must be one of its states and the angles that
    state's; without, the index is an integer 0 or more."""
    where = f"{label}: /sweep/state message {n}"
    if not isinstance(s, dict):
        raise RecordingError(f"{where}: {shown(s)} is not an object (expected an hsa.SweepState)")
    idx = s.get("index")
    expected = f"0..{grid.n_states - 1}" if grid is not None else ">= 0"
    if isinstance(idx, bool) or not isinstance(idx, int):
        raise RecordingError(
            f"{where}: field 'index' = {shown(idx)}, expected an integer state index {expected}"
        )
    if idx < 0 or (grid is not None and idx >= grid.n_states):
        raise RecordingError(
            f"{where}: field 'index' = {shown(idx)} is not on this sweep's grid (expected "
            f"{expected}" + (": the same --min/--max/--step)" if grid is not None else ")")
        )
    theta_raw = s.get("theta_deg")
    if not _finite_angles(theta_raw):
        raise RecordingError(
            f"{where}: field 'theta_deg' = {shown(theta_raw)}, expected 4 finite angles in deg"
        )
    theta = np.asarray(theta_raw, dtype=float)
    if grid is not None and not np.allclose(grid.theta_from_index(idx)[0], theta):
        raise RecordingError(
            f"{label}: state {idx} at {theta.tolist()} deg is not on this sweep's grid "
            "(expected the same --min/--max/--step)"
        )
    status = s.get("status")
    if status not in STATUSES:
        raise RecordingError(
            f"{where}: field 'status' = {shown(status)}, expected one of {', '.join(STATUSES)}"
        )
    return idx, theta, status


def beats(new: Mapping[str, Any], old: Mapping[str, Any]) -> bool:
    """The merge rule for two records of one state index, ``new`` recorded after ``old``
    (both checked): settled beats not settled; of equal standing the later one wins."""
    return (new.get("status") == "settled") >= (old.get("status") == "settled")


@dataclass
class MergedSweep:
    """The states of the pieces merged by index (``states``: index -> (summary, piece
    number); the summary is the piece's own object), how many summaries there were and
    how many lost to another record of their index (``duplicates_replaced``: records -
    unique states), the piece numbers that contributed (``used``) and were left out
    (``empty``), and one notice per piece left out, for the caller to show."""

    states: dict[int, tuple[dict[str, Any], int]] = field(default_factory=dict)
    records: int = 0
    duplicates_replaced: int = 0
    used: list[int] = field(default_factory=list)
    empty: list[int] = field(default_factory=list)
    notices: list[str] = field(default_factory=list)


def same_grid(a: Any, b: Sequence[Sequence[float]]) -> bool:
    """Whether two grids' ``values_deg`` (per servo, the angles) are the same."""
    try:
        return len(a) == len(b) and all(
            len(x) == len(y) and np.allclose(np.asarray(x, float), y)
            for x, y in zip(a, b, strict=True)
        )
    except (TypeError, ValueError):
        return False


def grid_text(values_deg: Sequence[Sequence[float]]) -> str:
    """A grid's ``values_deg`` in a few words (``0..180 step 30, 7^4 states``)."""
    v = values_deg
    if all(list(a) == list(v[0]) for a in v):
        a = v[0]
        step = a[1] - a[0] if len(a) > 1 else 0
        return f"{a[0]:g}..{a[-1]:g} step {step:g}, {len(a)}^4 states"
    return "; ".join(f"{n}: {len(a)} angles" for n, a in zip("ABCD", v, strict=False))


def _check_piece_grid(piece: SweepPiece, want: Sequence[Sequence[float]]) -> None:
    """A piece whose metadata names another grid than ``want`` is an InputError (resume
    with other --min/--max/--step); unreadable grid metadata a RecordingError."""
    if "sweep_grid" not in piece.metadata:
        return
    try:
        theirs = json.loads(piece.metadata["sweep_grid"])["values_deg"]
    except (ValueError, KeyError, TypeError):
        raise RecordingError(f"{piece.label}: metadata sweep_grid is not valid JSON") from None
    if not same_grid(theirs, want):
        raise InputError(
            f"{piece.label}: recorded with a different grid "
            f"({grid_text(theirs)}); expected {grid_text(want)}: "
            "give the same --min/--max/--step to resume"
        )


def merge_sweep_pieces(
    pieces: Sequence[SweepPiece], *, empty_ok: bool = False, grid: StateGrid | None = None
) -> MergedSweep:
    """Merge the pieces of one (resumed) sweep by state index: THE rule (module docs).

    - for an index recorded more than once, a settled record beats an unsettled one
      (timeout, bad); among records of equal standing the later one wins (:func:`beats`);
      every record that loses is counted in ``duplicates_replaced``;
    - every message is checked by :func:`check_state` (against ``grid`` when given): a
      malformed one is a RecordingError naming the piece, the message and the field;
    - ``grid`` given (``hsa sweep --resume``): a piece whose metadata names another grid
      is an InputError;
    - a sweep piece with no completed state is left out with a notice when other pieces
      are given; a lone one, or a piece that is not a sweep's, is a RecordingError, and so
      is a set of pieces none of which has a state;
    - the same index at other angles in two pieces is a FitError (not one sweep's grid).

    ``empty_ok`` (``hsa sweep --resume``, which may resume from a lone piece that stopped
    before its first state): every sweep piece without a state is left out with a notice,
    even when it is the only one.
    """
    out = MergedSweep()
    merged = out.states
    want = grid.describe()["values_deg"] if grid is not None else None
    for pi, piece in enumerate(pieces):
        if want is not None:
            _check_piece_grid(piece, want)
        if not piece.states and piece.is_sweep and (len(pieces) > 1 or empty_ok):
            out.empty.append(pi)
            out.notices.append(
                f"note: {piece.label}: a sweep piece with no completed state "
                "(it stopped before its first one): left out"
            )
            continue
        if not piece.states:
            raise RecordingError(
                f"{piece.label}: no sweep-state messages on /sweep/state "
                "(expected a recording made by `hsa sweep`, or by `hsa "
                "import csv` from a table with a state column)"
            )
        out.used.append(pi)
        for n, st in enumerate(piece.states, start=1):
            out.records += 1
            idx, theta, _status = check_state(st, n, piece.label, grid)
            if idx in merged:
                old, old_pi = merged[idx]
                old_theta = np.asarray(old["theta_deg"], dtype=float)
                if not np.allclose(old_theta, theta, atol=1e-6):
                    raise FitError(
                        f"state {idx} is at {old_theta.tolist()} deg in "
                        f"{pieces[old_pi].label} but at {theta.tolist()} deg in "
                        f"{piece.label}: expected the files of one (resumed) sweep over the "
                        "same grid"
                    )
                out.duplicates_replaced += 1
                if not beats(st, old):
                    continue
            merged[idx] = (st, pi)
    if out.empty and not out.used and not empty_ok:
        raise RecordingError(
            f"{', '.join(pieces[i].label for i in out.empty)}: no completed "
            "sweep state in any of these sweep files (expected at least one "
            "piece with states)"
        )
    return out
