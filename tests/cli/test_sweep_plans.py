"""``hsa sweep --plan full|quick|adaptive``: the dry run's side-by-side predictions, bad
input, quick and adaptive runs on the simulated rig, their metadata, and resume of each."""

from __future__ import annotations

import json

import pytest
from typer.testing import CliRunner

from hsa_cli.cli.app import app
from hsa_cli.model import load_rig
from hsa_cli.recording import RecordingWriter, read_recording
from hsa_cli.sweep import grid_from_range
from hsa_cli.sweep_plans import plan_indices
from tests.cli.test_sweep import FAST_SETTLE

runner = CliRunner()


@pytest.fixture
def fast_sim(tmp_path):
    """The quick twin of tests/cli/test_sweep.py (20 Hz mocap, short creep, less noise)."""
    from tests.cli.test_sweep import fast_sim as make

    return make.__wrapped__(tmp_path)


def _sweep(fast_sim, *args):
    return runner.invoke(
        app,
        [
            "sweep",
            "--rig",
            "sim",
            "--sim-config",
            str(fast_sim),
            *FAST_SETTLE,
            "--log-frames",
            "none",
            *args,
        ],
    )


def _states(path):
    return read_recording(path).sweep_states


def _piece(src, dst, n):
    """What an interrupted run of ``src`` leaves: its metadata and its first n states."""
    rec = read_recording(src)
    meta = {k: v for k, v in rec.metadata.items() if k.startswith(("sweep_", "resumed_"))}
    with RecordingWriter(dst, rig=load_rig(), metadata=meta, simulated=True) as w:
        for s in rec.sweep_states[:n]:
            w.write_sweep_state(s)
    return dst


# ---------------------------------------------------------------------------------------
# Dry run


def test_dry_run_shows_every_plan_side_by_side():
    r = runner.invoke(app, ["sweep", "--dry-run", "--plan", "quick"])
    assert r.exit_code == 0, r.output
    assert "plans side by side" in r.output and "quick *" in r.output
    for row in ("full", "adaptive", "adaptive max"):
        assert row in r.output
    assert "15,300" in r.output  # the quick plan's travel, deg


def test_dry_run_json_rig_time_and_coefficient_uncertainty_per_plan():
    r = runner.invoke(app, ["sweep", "--dry-run", "--json", "--plan", "quick"])
    assert r.exit_code == 0, r.output
    out = json.loads(r.stdout)
    assert out["plan"]["plan"] == "quick" and out["plan"]["states"] == 256
    plans = out["plans"]
    assert [plans[p]["states"]["states"] for p in ("full", "quick", "adaptive")] == [2401, 256, 81]
    full, quick, coarse = (plans[p]["states"] for p in ("full", "quick", "adaptive"))
    top = plans["adaptive"]["max"]
    assert coarse["states"] < top["states"] < quick["states"] + 81
    # rig time scales with the states; uncertainty shrinks with them
    assert quick["rig_time_s"]["min"] < full["rig_time_s"]["min"] / 5
    for c in ("g_s", "g_a", "g_d", "b_A", "b_B", "b_C", "b_D"):
        se = [v["coefficient_se"][c] for v in (full, quick, top, coarse)]
        assert se[0] < se[1] and se[2] < se[3], c
    assert plans["quick"]["length_sd_mm"] > 0


def test_dry_run_of_a_resume_counts_what_is_left_per_plan(tmp_path, fast_sim):
    out = tmp_path / "q.mcap"
    r = _sweep(fast_sim, "--step", "90", "--plan", "quick", "--out", str(out))
    assert r.exit_code == 0, r.output
    r = runner.invoke(app, ["sweep", "--dry-run", "--json", "--step", "90", "--resume", str(out)])
    plans = json.loads(r.stdout)["plans"]
    # a 3-angle grid: quick is the whole grid, all done
    assert plans["quick"]["states"]["to_run"] == 0 == plans["full"]["states"]["to_run"]


@pytest.mark.parametrize(
    "args, needle",
    [
        (["--plan", "fast"], "--plan 'fast': expected one of full, quick, adaptive"),
        (["--settle", "maybe"], "--settle 'maybe': expected one of model, wait"),
        (["--plan", "quick", "--order", "random"], "--order 'random': expected one of gray, lex"),
        (
            ["--plan", "adaptive", "--min", "90", "--max", "90"],
            "--plan adaptive: this grid's coarse states cannot identify the length model",
        ),
    ],
)
def test_bad_plan_options_are_one_line_errors(args, needle):
    r = runner.invoke(app, ["sweep", "--dry-run", *args])
    assert r.exit_code == 2, r.output
    assert needle in r.output and "Traceback" not in r.output
    assert len(r.output.strip().splitlines()) == 1


# ---------------------------------------------------------------------------------------
# Runs on the simulated rig


def test_quick_run_records_its_plan_and_resumes_its_own_states_only(tmp_path, fast_sim):
    grid = grid_from_range(0, 180, 45)  # 5^4 = 625 states; quick: 0/45/135/180, 256
    quick = plan_indices(grid, "quick")
    a = tmp_path / "quick.mcap"
    r = _sweep(fast_sim, "--step", "45", "--plan", "quick", "--settle", "wait", "-o", str(a))
    assert r.exit_code == 0, r.output
    assert "quick, 256 states" in r.stdout  # the result table's plan row
    assert "sweep plan quick: 256 states (gray order)" in r.stderr
    states = _states(a)
    assert [s["index"] for s in states] == quick.tolist()
    meta = read_recording(a).metadata
    assert json.loads(meta["sweep_plan"])["name"] == "quick"
    assert json.loads(meta["sweep_plan"])["indices"] == quick.tolist()
    assert json.loads(meta["sweep_plan"])["finished"]  # one stage: all of it planned
    assert meta["sweep_states_planned"] == "256" and meta["sweep_states_skipped"] == "0"
    assert json.loads(meta["sweep_settle"])["method"] == "wait"
    r = runner.invoke(app, ["fit", "recordings", str(a), "--json", "-o", str(tmp_path / "m.toml")])
    assert r.exit_code == 0, r.output
    fit = json.loads(r.stdout)
    assert fit["states"]["planned"] == 256 and fit["states"]["missing"] == 0

    # an interrupted quick run: --resume runs the rest of the quick plan, not the grid
    piece = _piece(a, tmp_path / "piece.mcap", 100)
    b = tmp_path / "rest.mcap"
    r = _sweep(fast_sim, "--step", "45", "--plan", "quick", "--resume", str(piece), "-o", str(b))
    assert r.exit_code == 0, r.output
    assert [s["index"] for s in _states(b)] == quick[100:].tolist()
    meta = read_recording(b).metadata
    assert meta["sweep_states_planned"] == "156" and meta["sweep_states_skipped"] == "100"
    r = runner.invoke(
        app,
        ["fit", "recordings", str(piece), str(b), "--json", "-o", str(tmp_path / "m2.toml")],
    )
    assert r.exit_code == 0, r.output
    st = json.loads(r.stdout)["states"]
    assert st["unique"] == 256 and st["duplicates_replaced"] == 0 and st["missing"] == 0
    # a piece of another plan: said so, and this plan's states not done yet are run
    r = runner.invoke(
        app,
        ["sweep", "--dry-run", "--json", "--step", "45", "--plan", "full", "--resume", str(piece)],
    )
    assert r.exit_code == 0, r.output
    assert f"notice: --resume {piece} was recorded with --plan quick" in r.stderr
    assert json.loads(r.stdout)["plan"]["states"] == 625 - 100
    # and a resume of the whole quick plan has nothing left to do
    r = _sweep(
        fast_sim, "--step", "45", "--plan", "quick", "--resume", str(a), "-o", str(tmp_path / "c")
    )
    assert r.exit_code == 0 and "nothing to do" in r.output and "quick plan" in r.output
    assert not (tmp_path / "c").exists()


def test_adaptive_run_grows_on_one_file_and_resumes_where_it_stopped(tmp_path, fast_sim):
    grid = grid_from_range(0, 180, 30)
    coarse = plan_indices(grid, "adaptive")
    a = tmp_path / "adaptive.mcap"
    r = _sweep(fast_sim, "--plan", "adaptive", "--json", "-o", str(a))
    assert r.exit_code == 0, r.output
    result = json.loads(r.stdout)["result"]
    states = _states(a)
    n = len(states)
    assert result["done"] == n == result["planned"] and result["complete"]
    assert n > len(coarse) and [s["index"] for s in states[:81]] == coarse.tolist()
    assert len({s["index"] for s in states}) == n  # no state twice
    # one run: steps numbered on across the stages (SweepRunner step_offset)
    assert [s["step"] for s in states] == list(range(n))
    plan = result["plan"]
    assert plan["name"] == "adaptive" and plan["finished"] and plan["states"] == n
    stages = plan["adaptive"]["stages"]
    assert stages[0] == {**stages[0], "label": "coarse", "states": 81}
    assert sum(s["states"] for s in stages) == n and plan["adaptive"]["stopped_because"]
    # the file says how many states the plan had, once it knew (updated at the end)
    meta = read_recording(a).metadata
    assert meta["sweep_states_planned"] == str(n)
    assert json.loads(meta["sweep_plan"])["indices"] == [s["index"] for s in states]
    r = runner.invoke(app, ["fit", "recordings", str(a), "--json", "-o", str(tmp_path / "m.toml")])
    assert r.exit_code == 0, r.output
    assert json.loads(r.stdout)["states"]["planned"] == n

    # interrupted inside the first batch: the resume finishes that batch first, in the
    # same order, and repeats nothing
    piece = _piece(a, tmp_path / "piece.mcap", 100)
    b = tmp_path / "rest.mcap"
    r = _sweep(fast_sim, "--plan", "adaptive", "--resume", str(piece), "-o", str(b))
    assert r.exit_code == 0, r.output
    rest = [s["index"] for s in _states(b)]
    first_batch = [s["index"] for s in states[81 : 81 + stages[1]["states"]]]
    assert rest[: len(first_batch) - 19] == first_batch[19:]
    assert not set(rest) & {s["index"] for s in states[:100]}
    meta = read_recording(b).metadata
    assert int(meta["sweep_states_skipped"]) == 100
    assert int(meta["sweep_states_planned"]) == len(rest)


def test_stop_between_adaptive_stages_ends_the_run(tmp_path, fast_sim, monkeypatch):
    """A stop requested while the next stage is being chosen: that stage does not start,
    the servos are stopped, the states so far are kept."""
    from hsa_cli.cli import sweep as sweep_cli
    from hsa_cli.sweep_plans import PlanRun

    real = PlanRun.next_stage
    calls = []

    def next_stage(self, done):
        calls.append(len(done))
        if len(calls) == 2:  # after the coarse stage: as if Ctrl-C came now
            raise KeyboardInterrupt
        return real(self, done)

    monkeypatch.setattr(PlanRun, "next_stage", next_stage)
    a = tmp_path / "a.mcap"
    r = _sweep(fast_sim, "--plan", "adaptive", "-o", str(a))
    assert r.exit_code != 0
    assert len(_states(a)) == 81 and sweep_cli is not None


def test_sigterm_inside_an_adaptive_batch_stops_there_and_resume_goes_on(
    tmp_path, fast_sim, monkeypatch
):
    """SIGTERM in the first batch: the run stops at the next safe point like any sweep
    (exit 143, the file finished, the plan so far in its metadata); --resume runs the
    rest of that batch first."""
    import os
    import signal

    from hsa_cli.cli import sweep as sweep_cli

    real_done = sweep_cli.SweepBar.state_done

    def state_done(self, k, summary):
        real_done(self, k, summary)
        if self.n_done == 100:
            os.kill(os.getpid(), signal.SIGTERM)

    monkeypatch.setattr(sweep_cli.SweepBar, "state_done", state_done)
    a = tmp_path / "a.mcap"
    r = _sweep(fast_sim, "--plan", "adaptive", "-o", str(a))
    assert r.exit_code == 128 + signal.SIGTERM, r.output
    assert "interrupted (SIGTERM) after 100 of 129 states" in r.stderr
    assert "Traceback" not in r.output
    rec = read_recording(a)
    assert rec.recovered is None and len(rec.sweep_states) == 100
    plan = json.loads(rec.metadata["sweep_plan"])
    assert plan["name"] == "adaptive" and not plan["finished"] and plan["states"] == 129
    assert rec.metadata["sweep_states_planned"] == "129"
    monkeypatch.setattr(sweep_cli.SweepBar, "state_done", real_done)
    b = tmp_path / "b.mcap"
    r = _sweep(fast_sim, "--plan", "adaptive", "--resume", str(a), "-o", str(b))
    assert r.exit_code == 0, r.output
    rest = [s["index"] for s in _states(b)]
    assert rest[:29] == plan["indices"][100:129]
    assert not set(rest) & {s["index"] for s in rec.sweep_states}


def test_a_resumed_model_sweep_keeps_the_creep_time_constant_its_pieces_learnt(tmp_path):
    """--settle model learns the rig's tau on its first states (they wait); a --resume run
    starts from the tau of the earlier pieces' summaries, so none of its states waits to
    learn it again. The default twin: the quick one's 50 ms creep at 20 Hz has no decay to
    learn from."""

    def learning(states):
        return [s for s in states if "learning" in str((s.get("settle_model") or {}).get("reason"))]

    a = tmp_path / "a.mcap"
    r = runner.invoke(app, ["sweep", "--rig", "sim", "--step", "90", "-q", "-o", str(a)])
    assert r.exit_code == 0, r.output
    assert learning(_states(a))  # a fresh sweep learns first
    piece = _piece(a, tmp_path / "piece.mcap", 30)
    b = tmp_path / "rest.mcap"
    r = runner.invoke(
        app,
        ["sweep", "--rig", "sim", "--step", "90", "-q", "--resume", str(piece), "-o", str(b)],
    )
    assert r.exit_code == 0, r.output
    rest = _states(b)
    assert len(rest) == 81 - 30 and not learning(rest)
    assert sum(s["settle_method"] == "model" for s in rest) >= len(rest) - 3


def test_a_resumed_sim_sweep_runs_after_its_pieces_on_the_rig_clock(tmp_path, fast_sim):
    """The simulated rig's fast clock starts at a fixed instant; a --resume run starts after
    the pieces' last message instead, as the wall clock would, so the pieces of one sweep
    never overlap in time (hsa merge then shows them one after the other)."""
    a = tmp_path / "quick.mcap"
    r = _sweep(fast_sim, "--step", "45", "--plan", "quick", "--settle", "wait", "-o", str(a))
    assert r.exit_code == 0, r.output
    b = tmp_path / "rest.mcap"
    r = _sweep(
        fast_sim, "--step", "45", "--settle", "wait", "--max-dwell", "2", "--resume", str(a),
        "-o", str(b),
    )  # fmt: skip
    assert r.exit_code == 0, r.output
    end_a = read_recording(a).time_range_s[1]
    start_b = read_recording(b).time_range_s[0]
    assert end_a < start_b < end_a + 2.0
    r = runner.invoke(app, ["merge", str(a), str(b), "-o", str(tmp_path / "all.mcap")])
    assert r.exit_code == 0, r.output
    assert "same times" not in " ".join(r.stderr.split())
