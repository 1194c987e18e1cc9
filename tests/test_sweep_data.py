"""The merge rule for the pieces of a resumed sweep (hsa_cli.sweep_pieces, re-exported by
hsa_cli.sweep_data for hsa fit and hsa merge; hsa sweep --resume uses it through
hsa_cli.sweep.resume_set)."""

from __future__ import annotations

import pytest

from hsa_cli.errors import FitError, RecordingError
from hsa_cli.sweep import grid_from_range, resume_set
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
    with pytest.raises(
        RecordingError,
        match=r"a: /sweep/state message 1: field 'index' = None, expected an integer state "
        r"index >= 0",
    ):
        merge_sweep_pieces([SweepPiece("a", [{"theta_deg": [0, 0, 0, 0]}])])
    with pytest.raises(RecordingError, match="a: /sweep/state message 1: 'x' is not an object"):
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


def test_settled_beats_unsettled_whichever_piece_holds_it():
    """State 5 settled in piece A, timed out in piece B: A's is kept, in either order (the
    later piece used to win here, so hsa fit lost the settled state hsa sweep --resume
    kept)."""
    a = SweepPiece("a", [st(4), st(5)])
    b = SweepPiece("b", [st(5, status="timeout"), st(6, status="bad")])
    for pieces, winner in (([a, b], 0), ([b, a], 1)):
        m = merge_sweep_pieces(pieces)
        assert m.states[5] == (st(5), winner)
        assert m.states[5][0] is a.states[1]  # the piece's own object (hsa merge needs it)
        assert (m.records, m.duplicates_replaced, len(m.states)) == (4, 1, 3)


def test_among_equals_the_later_record_wins():
    first, again = st(5), st(5)
    first["t_start_s"], again["t_start_s"] = 1.0, 2.0
    m = merge_sweep_pieces([SweepPiece("a", [first]), SweepPiece("b", [again])])
    assert m.states[5][0] is again and m.duplicates_replaced == 1
    for s1, s2 in (("timeout", "bad"), ("bad", "timeout")):
        m = merge_sweep_pieces(
            [SweepPiece("a", [st(5, status=s1)]), SweepPiece("b", [st(5, status=s2)])]
        )
        assert m.states[5] == (st(5, status=s2), 1)
    # within one file too: a settled re-run after a timeout wins, a timeout after it does not
    m = merge_sweep_pieces([SweepPiece("a", [st(5, status="timeout"), st(5), st(5, status="bad")])])
    assert m.states[5] == (st(5), 0) and m.duplicates_replaced == 2


def test_resume_uses_the_same_rule():
    """hsa sweep --resume's resume_set is merge_sweep_pieces with the grid: the same winners;
    --redo-bad then counts only the settled ones as done."""
    grid = grid_from_range(0, 90, 90)
    on = {i: grid.theta_from_index(i)[0].tolist() for i in range(grid.n_states)}
    a = SweepPiece.from_metadata("a", {}, [st(5, on[5]), st(6, on[6], "timeout")])
    b = SweepPiece.from_metadata("b", {}, [st(5, on[5], "timeout"), st(6, on[6], "bad")])
    got = resume_set([a, b], grid)
    merged = merge_sweep_pieces([a, b])
    assert got.done == {i: s for i, (s, _p) in merged.states.items()}
    assert got.done[5]["status"] == "settled" and got.done[6]["status"] == "bad"
    assert set(resume_set([a, b], grid, redo_bad=True).done) == {5}


@pytest.mark.parametrize(
    ("state", "needle"),
    [
        ({"index": True}, "field 'index' = True, expected an integer state index"),
        ({"index": 2.0}, "field 'index' = 2.0, expected an integer state index"),
        ({"index": -1}, "field 'index' = -1 is not on this sweep's grid"),
        ({"theta_deg": [0, 0, 0, True]}, "field 'theta_deg' = [0, 0, 0, True], expected 4"),
        ({"status": "fine"}, "field 'status' = 'fine', expected one of settled, timeout, bad"),
    ],
)
def test_one_checker_for_fit_merge_and_resume(state, needle):
    """The same refusal, word for word up to the grid's range, with and without a grid."""
    grid = grid_from_range(0, 90, 90)
    bad = {**st(1, tuple(grid.theta_from_index(1)[0])), **state}
    piece = SweepPiece.from_metadata("p.mcap", {}, [st(0), bad])
    texts = []
    for call in (lambda: merge_sweep_pieces([piece]), lambda: resume_set([piece], grid)):
        with pytest.raises(RecordingError) as info:
            call()
        texts.append(str(info.value))
    for text in texts:
        assert text.startswith("p.mcap: /sweep/state message 2: ") and needle in text, text


def test_grid_checks_when_the_grid_is_known():
    grid = grid_from_range(0, 90, 90)
    off = SweepPiece("p", [st(16)])
    assert set(merge_sweep_pieces([off]).states) == {16}  # no grid: any index >= 0
    with pytest.raises(
        RecordingError, match=r"field 'index' = 16 is not on this sweep's grid \(expected 0..15"
    ):
        merge_sweep_pieces([off], grid=grid)
    with pytest.raises(RecordingError, match=r"p: state 1 at \[0.0, 0.0, 0.0, 0.0\] deg is not on"):
        merge_sweep_pieces([SweepPiece("p", [st(1)])], grid=grid)
