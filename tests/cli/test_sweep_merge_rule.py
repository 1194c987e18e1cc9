"""One merge rule for the pieces of a sweep, the same through ``hsa sweep --resume``,
``hsa fit A B`` and ``hsa merge A B`` + ``hsa fit`` (hsa_cli.sweep_pieces): a settled state
beats a timed-out or bad one whichever piece holds it; among equals the later record wins;
and one state checker (``index: True`` is refused the same way by all three).

Piece A is a sweep on the simulated rig where every state settled; piece B the same grid
swept with a settle criterion no state can meet, so every state timed out."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from hsa_cli.cli.app import app
from hsa_cli.model import load_rig
from hsa_cli.recording import RecordingWriter, read_recording
from hsa_cli.recording.layouts import SWEEP_STATE_TOPIC
from hsa_cli.sweep import grid_from_range
from tests.cli.test_sweep import fast_sim_text

runner = CliRunner()

GRID_ARGS = ["--max", "90", "--step", "90"]  # 2^4 = 16 states
N_STATES = 16
SETTLE = ["--settle-window", "0.25", "--record-window", "0.15", "--max-dwell", "3"]
# the drift thresholds no state meets within 0.5 s: every state times out
NEVER_SETTLES = [
    "--settle",
    "wait",
    "--settle-window",
    "0.25",
    "--record-window",
    "0.15",
    "--settle-position-rate",
    "0.0001",
    "--settle-rotation-rate",
    "0.0001",
    "--max-dwell",
    "0.5",
    "--retries",
    "0",
]


@pytest.fixture(scope="module")
def pieces(tmp_path_factory) -> tuple[Path, Path, Path]:
    """(folder, A: every state settled, B: every state timed out), one simulated rig."""
    tmp = tmp_path_factory.mktemp("pieces")
    sim = tmp / "fast_sim.toml"
    sim.write_text(fast_sim_text())
    a, b = tmp / "a.mcap", tmp / "b.mcap"
    for out, settle in ((a, SETTLE), (b, NEVER_SETTLES)):
        r = runner.invoke(
            app,
            ["sweep", "--rig", "sim", "--sim-config", str(sim), *GRID_ARGS, *settle, "-q"]
            + ["--json", "--out", str(out)],
        )
        assert r.exit_code == 0, r.output
    assert {s["status"] for s in read_recording(a).sweep_states} == {"settled"}
    assert {s["status"] for s in read_recording(b).sweep_states} == {"timeout"}
    assert len(read_recording(b).sweep_states) == N_STATES
    return tmp, a, b


def _fit(tmp: Path, *files: Path, name: str) -> dict:
    r = runner.invoke(
        app, ["fit", *map(str, files), "--json", "--creep", "off", "-o", str(tmp / name)]
    )
    assert r.exit_code == 0, r.output
    return json.loads(r.stdout)


def test_fit_keeps_the_settled_state_whatever_the_order(pieces):
    """Before the one rule, ``hsa fit A B`` let B's timeouts replace A's settled states
    (and refused: no usable state), while ``hsa sweep --resume A --resume B`` kept A's."""
    tmp, a, b = pieces
    ab = _fit(tmp, a, b, name="ab.toml")
    ba = _fit(tmp, b, a, name="ba.toml")
    for got in (ab, ba):
        st = got["states"]
        assert st["used"] == N_STATES and st["by_status"] == {"settled": N_STATES}
        assert st["records"] == 2 * N_STATES and st["duplicates_replaced"] == N_STATES
    np.testing.assert_array_equal(ab["beta0"], ba["beta0"])
    np.testing.assert_array_equal(ab["beta1"], ba["beta1"])


def test_merge_keeps_the_same_states_fit_does(pieces):
    tmp, a, b = pieces
    merged = tmp / "ab.mcap"
    r = runner.invoke(app, ["merge", str(a), str(b), "--json", "-o", str(merged)])
    assert r.exit_code == 0, r.output
    assert json.loads(r.stdout)["sweep"]["duplicates_replaced"] == N_STATES
    rec = read_recording(merged)
    assert [s["status"] for s in rec.sweep_states] == ["settled"] * N_STATES
    assert {m["status"] for m in rec.messages("/sweep/state_replaced")} == {"timeout"}
    one = _fit(tmp, merged, name="merged.toml")
    two = _fit(tmp, a, b, name="two.toml")
    assert one["states"]["used"] == two["states"]["used"] == N_STATES
    np.testing.assert_allclose(one["beta0"], two["beta0"], rtol=0, atol=1e-12)
    np.testing.assert_allclose(one["beta1"], two["beta1"], rtol=0, atol=1e-12)


def _resume_plan(*resume: Path, redo_bad: bool = False) -> int:
    """How many states ``hsa sweep --dry-run --resume ...`` would still run."""
    args = ["sweep", "--dry-run", "--json", *GRID_ARGS]
    for p in resume:
        args += ["--resume", str(p)]
    r = runner.invoke(app, args + (["--redo-bad"] if redo_bad else []))
    assert r.exit_code == 0, r.output
    return json.loads(r.stdout)["plan"]["states"]


def test_resume_counts_the_settled_state_done_whatever_the_order(pieces):
    tmp, a, b = pieces
    for order in ((a, b), (b, a)):
        assert _resume_plan(*order) == 0
        assert _resume_plan(*order, redo_bad=True) == 0  # settled: done even with --redo-bad
    assert _resume_plan(b) == 0  # timed out counts as done ...
    assert _resume_plan(b, redo_bad=True) == N_STATES  # ... except with --redo-bad
    # and the real run agrees: nothing to do, no file
    out = tmp / "c.mcap"
    r = runner.invoke(
        app,
        ["sweep", "--rig", "sim", *GRID_ARGS, "--resume", str(a), "--resume", str(b)]
        + ["--redo-bad", "--out", str(out)],
    )
    assert r.exit_code == 0, r.output
    assert "nothing to do: every state" in r.stderr and not out.exists()


def _with_bool_index(tmp: Path, a: Path) -> Path:
    """A copy of A's summaries whose second message says ``"index": true`` (JSON ``true``
    is Python's True, an int subclass equal to 1: the old fit merge took it for state 1)."""
    states = read_recording(a).sweep_states
    bad = tmp / "bool_index.mcap"
    grid = grid_from_range(0, 90, 90)
    with RecordingWriter(
        bad,
        rig=load_rig(),
        metadata={"sweep_grid": grid.describe(), "sweep_states_planned": N_STATES},
        simulated=True,
    ) as w:
        for k, st in enumerate(states):
            msg = {**st, "index": True} if k == 1 else st
            w.write_json(SWEEP_STATE_TOPIC, "hsa.SweepState", 1.0 + k, msg)
    return bad


def test_a_bool_index_is_refused_the_same_way_everywhere(pieces):
    tmp, a, _b = pieces
    bad = _with_bool_index(tmp, a)
    head = f"error: {bad}: /sweep/state message 2: field 'index' = True, expected an integer"
    calls = {
        "sweep --resume": ["sweep", "--dry-run", *GRID_ARGS, "--resume", str(bad)],
        "fit": ["fit", str(bad), "-o", str(tmp / "never.toml")],
        "merge": ["merge", str(a), str(bad), "-o", str(tmp / "never.mcap")],
    }
    for what, args in calls.items():
        r = runner.invoke(app, args)
        line = r.stderr.strip()
        assert r.exit_code == 2, (what, r.output)
        assert len(line.splitlines()) == 1 and line.startswith(head), (what, line)
        assert "Traceback" not in r.output
    assert not (tmp / "never.toml").exists() and not (tmp / "never.mcap").exists()
