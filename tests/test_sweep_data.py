"""The merge rule for the pieces of a resumed sweep (hsa_cli.sweep_data)."""

from __future__ import annotations

import pytest

from hsa_cli.errors import FitError, RecordingError
from hsa_cli.sweep_data import SweepPiece, merge_sweep_pieces


def st(index: int, theta=(0.0, 0.0, 0.0, 0.0), status: str = "settled") -> dict:
    return {"index": index, "theta_deg": list(theta), "status": status}


def test_later_piece_wins():
    m = merge_sweep_pieces(
        [SweepPiece("a", [st(0), st(1, status="timeout")]), SweepPiece("b", [st(1), st(2)])]
    )
    assert sorted(m.states) == [0, 1, 2]
    assert m.states[1] == (st(1), 1)
    assert (m.records, m.duplicates_replaced, m.used, m.empty) == (4, 1, [0, 1], [])
    assert m.notices == []


def test_empty_piece_left_out_with_a_notice():
    m = merge_sweep_pieces([SweepPiece("a", [st(0)]), SweepPiece("killed", [])])
    assert m.used == [0] and m.empty == [1]
    assert m.notices == [
        "note: killed: a sweep piece with no completed state (it stopped "
        "before its first one): left out"
    ]


def test_refusals():
    with pytest.raises(RecordingError, match="lone: no sweep-state messages"):
        merge_sweep_pieces([SweepPiece("lone", [])])
    with pytest.raises(RecordingError, match="notsweep: no sweep-state messages"):
        merge_sweep_pieces([SweepPiece("a", [st(0)]), SweepPiece("notsweep", [], False)])
    with pytest.raises(RecordingError, match="a, b: no completed sweep state in any"):
        merge_sweep_pieces([SweepPiece("a", []), SweepPiece("b", [])])
    with pytest.raises(RecordingError, match="a: sweep state None has no index"):
        merge_sweep_pieces([SweepPiece("a", [{"theta_deg": [0, 0, 0, 0]}])])
    with pytest.raises(RecordingError, match="a: sweep state None has no index"):
        merge_sweep_pieces([SweepPiece("a", ["x"])])
    with pytest.raises(FitError, match="state 3 is at .* deg in a but at .* deg in b"):
        merge_sweep_pieces([SweepPiece("a", [st(3)]), SweepPiece("b", [st(3, (1, 0, 0, 0))])])


def test_empty_ok_for_resume():
    """hsa sweep --resume may start from pieces that all stopped before their first state."""
    m = merge_sweep_pieces([SweepPiece("killed", [])], empty_ok=True)
    assert m.states == {} and m.empty == [0] and len(m.notices) == 1
    m = merge_sweep_pieces([SweepPiece("a", []), SweepPiece("b", [])], empty_ok=True)
    assert m.empty == [0, 1] and m.used == []
    with pytest.raises(RecordingError, match="x: no sweep-state messages"):
        merge_sweep_pieces([SweepPiece("x", [], is_sweep=False)], empty_ok=True)
