"""``hsa sweep``: dry run, bad input, the full 2401-state sweep on the simulated rig,
kill -9 and resume, Ctrl-C/SIGTERM."""

from __future__ import annotations

import functools
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from hsa_cli.cli.app import app
from hsa_cli.model import builtin_text
from hsa_cli.recording import read_recording
from hsa_cli.sweep import grid_from_range, plan_sweep

runner = CliRunner()

# A quick twin: same physics code, shorter creep, 30 Hz mocap with less noise, so the
# settle criterion below can be short (the default criterion is for the lab's 120 Hz).
# 20 Hz frames: a 0.25 s window still holds 5 samples, enough for a drift slope.
FAST_SETTLE = [
    "--settle-window",
    "0.25",
    "--record-window",
    "0.15",
    "--settle-position-rate",
    "1",
    "--settle-rotation-rate",
    "0.5",
    "--max-dwell",
    "3",
]


def fast_sim_text() -> str:
    """The built-in twin, cheaper to run: 20 Hz mocap, 40 Hz ticks, short creep, low noise."""
    text = builtin_text("sim.toml")
    for a, b in (
        ("rate_hz = 120.0", "rate_hz = 20.0"),
        ("tick_hz = 120.0", "tick_hz = 40.0"),
        ("creep_time_constant_s = 0.3", "creep_time_constant_s = 0.05"),
        ("position_noise_mm = 0.15", "position_noise_mm = 0.02"),
        ("rotation_noise_deg = 0.05", "rotation_noise_deg = 0.01"),
    ):
        assert a in text
        text = text.replace(a, b)
    return text


@pytest.fixture
def fast_sim(tmp_path) -> Path:
    path = tmp_path / "fast_sim.toml"
    path.write_text(fast_sim_text())
    return path


@pytest.fixture
def fast_schema_check(monkeypatch):
    """jsonschema.validate re-checks the schema on every call (~10 ms per sweep state);
    a cached validator gives the same verdicts, so the 2401-state run stays quick."""
    import jsonschema

    @functools.cache
    def validator(schema_json: str):
        return jsonschema.Draft7Validator(json.loads(schema_json))

    def validate(instance, schema, *a, **k):
        for err in validator(json.dumps(schema, sort_keys=True)).iter_errors(instance):
            raise err

    monkeypatch.setattr(jsonschema, "validate", validate)


# ---------------------------------------------------------------------------------------
# Dry run


def test_dry_run_prints_plan_travel_and_duration_and_moves_nothing(tmp_path):
    r = runner.invoke(app, ["sweep", "--dry-run", "--out", str(tmp_path / "x.mcap")])
    assert r.exit_code == 0, r.output
    assert "2401" in r.output and "72,000" in r.output and "143,280" in r.output
    assert "expected duration" in r.output
    assert not (tmp_path / "x.mcap").exists()


def test_dry_run_json_numbers():
    args = ["sweep", "--dry-run", "--json", "--speed-rpm", "10", "--dwell", "2:20"]
    r = runner.invoke(app, [*args, "--settle", "wait"])
    assert r.exit_code == 0, r.output
    plan = json.loads(r.stdout)["plan"]
    assert plan["states"] == 2401 and plan["order"] == "gray"
    assert plan["travel_total_deg"] == 72000 and plan["travel_total_deg_lex_full_grid"] == 143280
    # 2400 moves of 30 deg at 60 deg/s + 2 s minimum dwell per state
    assert plan["expected_duration_s"]["min"] == pytest.approx(2400 * 0.5 + 2401 * 2.0)
    assert plan["expected_duration_s"]["max"] == pytest.approx(2400 * 0.5 + 2401 * 21.0)
    assert plan["settle"]["window_s"] == 1.0 and plan["settle"]["max_dwell_s"] == 20.0
    assert plan["settle"]["method"] == "wait"
    # --settle model (the default) may accept a state from the early decay: a lower bound
    # of the fit's start plus its shortest window per state
    r = runner.invoke(app, args)
    plan = json.loads(r.stdout)["plan"]
    assert plan["settle"]["method"] == "model"
    assert plan["expected_duration_s"]["min"] < 2400 * 0.5 + 2401 * 2.0


def test_dry_run_lex_small_grid():
    r = runner.invoke(app, ["sweep", "--dry-run", "--json", "--order", "lex", "--step", "90"])
    plan = json.loads(r.stdout)["plan"]
    assert plan["states"] == 81 and plan["first_states"][1]["theta_deg"] == [0, 0, 0, 90]
    assert plan["travel_total_deg"] > plan["travel_total_deg_gray_full_grid"] == 80 * 90


@pytest.mark.parametrize(
    "args, needle",
    [
        (["--step", "0"], "--step"),
        (["--max", "210"], "outside"),  # past the rig's 0..180 deg range
        (["--min", "-30"], "outside"),
        (["--order", "random"], "gray, lex"),
        (["--dwell", "5"], "--dwell"),
        (["--dwell", "3:1"], "--dwell"),
        (["--settle-window", "-1"], "window_s"),
        (["--max-dwell", "0.5"], "max dwell"),
        (["--retries", "-1"], "--retries"),
        (["--speed-rpm", "0"], "--speed-rpm"),
        (["--servo-hz", "0"], "--servo-hz 0: expected 1..1000 Hz"),
        (["-q", "-v"], "-q/--quiet and -v/--verbose"),
    ],
)
def test_bad_options_are_one_line_errors(args, needle):
    r = runner.invoke(app, ["sweep", "--dry-run", *args])
    assert r.exit_code == 2, r.output
    assert needle in r.output and "Traceback" not in r.output


def test_run_needs_out_and_a_rig(tmp_path):
    r = runner.invoke(app, ["sweep", "--rig", "sim"])
    assert r.exit_code == 2 and "--out" in r.output
    r = runner.invoke(app, ["sweep", "--out", str(tmp_path / "a.mcap")])
    assert r.exit_code == 2 and "--port" in r.output
    r = runner.invoke(app, ["sweep", "--rig", "lab", "--out", str(tmp_path / "a.mcap")])
    assert r.exit_code == 2 and "'sim'" in r.output
    assert not (tmp_path / "a.mcap").exists()


def test_existing_out_is_not_overwritten(tmp_path):
    out = tmp_path / "a.mcap"
    out.write_bytes(b"precious")
    r = runner.invoke(app, ["sweep", "--rig", "sim", "--out", str(out), "--step", "180"])
    assert r.exit_code == 2 and "--force" in r.output
    assert out.read_bytes() == b"precious"


def test_resume_errors(tmp_path):
    r = runner.invoke(app, ["sweep", "--dry-run", "--resume", str(tmp_path / "none.mcap")])
    assert r.exit_code == 2 and "no such file" in r.output
    junk = tmp_path / "junk.mcap"
    junk.write_text("not mcap")
    r = runner.invoke(app, ["sweep", "--dry-run", "--resume", str(junk)])
    assert r.exit_code == 2 and "not an MCAP" in r.output


# ---------------------------------------------------------------------------------------
# On the simulated rig


def _states(path):
    return read_recording(path).sweep_states


@pytest.mark.slow
def test_full_2401_state_sweep_on_the_sim_rig(tmp_path, fast_sim, fast_schema_check):
    out = tmp_path / "full.mcap"
    r = runner.invoke(
        app,
        [
            "sweep",
            "--rig",
            "sim",
            "--sim-config",
            str(fast_sim),
            "--out",
            str(out),
            "--json",
            *FAST_SETTLE,
        ],
    )
    assert r.exit_code == 0, r.output
    result = json.loads(r.stdout)["result"]
    assert result["complete"] and result["done"] == 2401
    rec = read_recording(out)
    states = rec.sweep_states
    idx = [s["index"] for s in states]
    assert idx == plan_sweep(grid_from_range(0, 180, 30), "gray").indices.tolist()
    assert len(set(idx)) == 2401
    theta = np.array([s["theta_deg"] for s in states])
    step = np.abs(np.diff(theta, axis=0))
    assert np.all((step > 0).sum(axis=1) == 1) and np.allclose(step.sum(axis=1), 30)
    assert result["settled"] == sum(s["status"] == "settled" for s in states)
    assert result["settled"] >= 2390  # the quick twin settles; a rare noisy one may retry
    assert json.loads(rec.metadata["sweep_grid"]) == grid_from_range().describe()
    assert rec.metadata["simulated"] == "true"


def test_sim_sweep_table_and_resume_nothing_left(tmp_path, fast_sim):
    out = tmp_path / "a.mcap"
    args = ["sweep", "--rig", "sim", "--sim-config", str(fast_sim), "--step", "90", *FAST_SETTLE]
    r = runner.invoke(app, [*args, "--out", str(out)])
    assert r.exit_code == 0, r.output
    assert "settled" in r.output and "81" in r.output
    # hsa export csv labels each settled state's samples with its index: the same window
    # the summary averaged (minus untracked samples, which export leaves out)
    r = runner.invoke(app, ["export", "csv", str(out), "-o", str(tmp_path / "a.csv")])
    assert r.exit_code == 0, r.output
    import csv

    rows = list(csv.DictReader((tmp_path / "a.csv").open()))
    counts: dict[int, int] = {}
    for row in rows:
        if row["state"] not in ("", "-1"):
            counts[int(row["state"])] = counts.get(int(row["state"]), 0) + 1
    for s in _states(out):
        assert s["n_samples"] - 2 <= counts[s["index"]] <= s["n_samples"]
    r = runner.invoke(app, [*args, "--out", str(tmp_path / "b.mcap"), "--resume", str(out)])
    assert r.exit_code == 0 and "nothing to do" in r.output
    assert not (tmp_path / "b.mcap").exists()
    # a different grid cannot resume this one
    r = runner.invoke(
        app,
        [
            *args[: -len(FAST_SETTLE) - 2],
            "--step",
            "60",
            "--out",
            str(tmp_path / "c.mcap"),
            "--resume",
            str(out),
        ],
    )
    assert r.exit_code == 2 and "different grid" in r.output
    # dry-run of a resume says what is left
    r = runner.invoke(app, ["sweep", "--dry-run", "--json", "--step", "90", "--resume", str(out)])
    assert json.loads(r.stdout)["plan"]["states"] == 0


def test_log_frames_window_keeps_only_the_record_windows_and_fit_raw_reads_them(tmp_path, fast_sim):
    args = ["sweep", "--rig", "sim", "--sim-config", str(fast_sim), "--step", "90", *FAST_SETTLE]
    full, win, none = tmp_path / "all.mcap", tmp_path / "win.mcap", tmp_path / "none.mcap"
    for out, mode in ((full, "all"), (win, "window"), (none, "none")):
        r = runner.invoke(app, [*args, "--out", str(out), "--log-frames", mode])
        assert r.exit_code == 0, r.output
    rec_all, rec_win = read_recording(full), read_recording(win)
    assert rec_win.metadata["sweep_log_frames"] == "window"
    states = rec_win.sweep_states
    assert len(states) == 81 and all(s["status"] == "settled" for s in states)
    # same seed, same physics: the same states, summarised from the same samples
    assert [s["platform"] for s in states] == [s["platform"] for s in rec_all.sweep_states]
    t = rec_win.pose(rec_win.bodies()[0]).time_s
    inside = np.zeros(len(t), bool)
    for s in states:  # every kept frame is in its state's [t_settled_s, t_end_s]
        sel = (t >= s["t_settled_s"] - 1e-6) & (t <= s["t_end_s"] + 1e-6)  # ns stamps
        assert sel.sum() == s["n_samples"]
        inside |= sel
    assert inside.all()
    assert len(t) < len(rec_all.pose(rec_all.bodies()[0]).time_s) / 2
    assert len(rec_win.servo_state) == len(rec_all.servo_state)
    fits = []
    for path in (full, win):
        r = runner.invoke(
            app, ["fit", str(path), "--raw", "--json", "-o", str(tmp_path / f"{path.stem}.toml")]
        )
        assert r.exit_code == 0, r.output
        fits.append(json.loads(r.stdout))
    assert np.allclose(fits[0]["beta0"], fits[1]["beta0"], rtol=1e-9)
    r = runner.invoke(app, ["export", "csv", str(win), "-o", str(tmp_path / "w.csv")])
    assert r.exit_code == 0, r.output
    import csv

    rows = list(csv.DictReader((tmp_path / "w.csv").open()))
    assert rows and all(row["state"] not in ("", "-1") for row in rows)
    # 'none': the same summaries and servo log, no frames; hsa fit reads the summaries
    rec_none = read_recording(none)
    assert rec_none.metadata["sweep_log_frames"] == "none" and rec_none.bodies() == []
    assert [s["platform"] for s in rec_none.sweep_states] == [s["platform"] for s in states]
    assert len(rec_none.servo_state) == len(rec_all.servo_state)
    assert none.stat().st_size < win.stat().st_size / 2
    fit = []
    for path in (full, none):
        r = runner.invoke(
            app, ["fit", str(path), "--json", "-o", str(tmp_path / f"{path.stem}_s.toml")]
        )
        assert r.exit_code == 0, r.output
        fit.append(json.loads(r.stdout)["beta0"])
    assert np.allclose(fit[0], fit[1], rtol=1e-12)
    r = runner.invoke(app, ["fit", str(none), "--raw", "-o", str(tmp_path / "n.toml")])
    assert r.exit_code == 2 and "no pose samples" in r.output


def _spawn(args, cwd):
    env = {**os.environ, "PYTHONUNBUFFERED": "1", "COLUMNS": "100"}
    return subprocess.Popen(
        [sys.executable, "-m", "hsa_cli", *args],
        cwd=cwd,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
    )


def _wait_for_states(proc, path, at_least, timeout_s=60.0):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline and proc.poll() is None:
        time.sleep(0.2)
        if path.exists():
            try:
                if len(_states(path)) >= at_least:
                    return
            except Exception:  # noqa: BLE001 - header not written yet
                pass
    raise AssertionError(f"sweep did not reach {at_least} states (rc {proc.poll()})")


def test_sigterm_then_kill_9_then_resume_loses_and_repeats_nothing(tmp_path, fast_sim):
    grid = grid_from_range(0, 180, 60)  # 256 states
    a, b, c = tmp_path / "a.mcap", tmp_path / "b.mcap", tmp_path / "c.mcap"
    args = ["sweep", "--rig", "sim", "--sim-config", str(fast_sim), "--step", "60", *FAST_SETTLE]
    # 1. SIGTERM: stops like Ctrl-C (servos held, file finished), says how to resume
    proc = _spawn([*args, "--out", str(a)], tmp_path)
    try:
        _wait_for_states(proc, a, 3)
        proc.send_signal(signal.SIGTERM)
        _out, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    # the shell convention for a stop by SIGTERM (128 + 15), as every command exits
    assert proc.returncode == 128 + signal.SIGTERM, err.decode()
    assert b"--resume" in err and read_recording(a).recovered is None
    assert b"interrupted (SIGTERM) after" in err and b"stopped by SIGTERM" in err
    assert b"Traceback" not in err
    first = _states(a)
    assert 3 <= len(first) < 256
    # 2. resume, then kill -9 part-way: the file is cut off, completed states survive
    proc = _spawn([*args, "--out", str(b), "--resume", str(a)], tmp_path)
    try:
        _wait_for_states(proc, b, 3)
        proc.send_signal(signal.SIGKILL)
        proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == -signal.SIGKILL
    second = _states(b)
    assert len(second) >= 3 and len(first) + len(second) < 256
    # 3. resume from both and finish
    r = runner.invoke(app, [*args, "--out", str(c), "--resume", str(a), "--resume", str(b)])
    assert r.exit_code == 0, r.output
    third = _states(c)
    idx = [s["index"] for s in first + second + third]
    assert sorted(idx) == list(range(256))  # none repeated, none lost
    assert idx == plan_sweep(grid, "gray").indices.tolist()  # and still in Gray order
    # hsa fit takes the pieces together: every state once, none replaced
    r = runner.invoke(app, ["fit", str(a), str(b), str(c), "--json"])
    assert r.exit_code == 0, r.output
    fit_states = json.loads(r.stdout)["states"]
    assert fit_states["unique"] == 256 and fit_states["duplicates_replaced"] == 0
    meta = read_recording(c).metadata
    assert json.loads(meta["resumed_from"]) == [str(a), str(b)]
    assert int(meta["sweep_states_skipped"]) == len(first) + len(second)


def test_run_stopped_before_the_first_state_leaves_no_file(tmp_path):
    from hsa_cli.cli.sweep import run_sweep
    from hsa_cli.clock import FastClock
    from hsa_cli.model import load_rig
    from hsa_cli.sweep import RunnerSettings, SettleSettings
    from tests.test_sweep import FakeMocap, FakeServos

    class Silent(FakeMocap):
        def poll(self, timeout_s=0.0):
            self.clock.sleep(timeout_s)
            return []

    clock = FastClock()
    servos = FakeServos(clock)
    handle = type(
        "H",
        (),
        {
            "servos": servos,
            "mocap": Silent(clock, servos),
            "clock": clock,
            "simulated": True,
            "seed": None,
            "close": lambda self: None,
        },
    )()
    out = tmp_path / "a.mcap"
    result = run_sweep(
        handle,
        plan_sweep(grid_from_range(0, 180, 90)),
        load_rig(),
        SettleSettings(),
        RunnerSettings(),
        out,
        [],
        None,
        show_progress=False,
    )
    assert result.error is not None and "no motion-capture frames" in str(result.error)
    assert not out.exists() and servos.moves == []


# ---------------------------------------------------------------------------------------
# Trustworthy long runs: empty pieces, malformed pieces, progress, faults


def _killed_before_first_state(tmp_path, grid):
    """The file a sweep killed (-9) before its first state leaves: header, the sweep
    metadata, a few servo samples, no /sweep/state message, no footer."""
    import shutil

    from hsa_cli.model import load_rig
    from hsa_cli.recording import RecordingWriter

    work, piece = tmp_path / "work.mcap", tmp_path / "killed.mcap"
    with RecordingWriter(
        work,
        rig=load_rig(),
        metadata={"sweep_grid": grid.describe(), "sweep_order": "gray", "resumed_from": []},
        simulated=True,
    ) as w:
        for i in range(5):
            w.write_servo_state(1.0 + i / 50, [90] * 4, [1500] * 4, False)
        w.flush()
        shutil.copy(work, piece)  # what is on disk at the kill
    assert read_recording(piece).recovered is not None and not _states(piece)
    return piece


def test_resume_of_a_piece_with_no_state_is_nothing_to_resume(tmp_path, fast_sim):
    killed = _killed_before_first_state(tmp_path, grid_from_range(0, 180, 90))
    # such a piece would break the chain: hsa fit refuses a file without sweep states
    r = runner.invoke(app, ["fit", str(killed), "-o", str(tmp_path / "m.toml")])
    assert r.exit_code == 2 and "no sweep-state messages" in r.output
    notice = (
        f"notice: --resume {killed}: no completed state in it (the sweep stopped before "
        "its first state); nothing to resume from it, ignored: leave it out of hsa fit"
    )
    r = runner.invoke(
        app, ["sweep", "--dry-run", "--json", "--step", "90", "--resume", str(killed)]
    )
    assert r.exit_code == 0 and json.loads(r.stdout)["plan"]["states"] == 81
    assert notice in r.stderr
    b = tmp_path / "b.mcap"
    r = runner.invoke(
        app,
        [
            "sweep",
            "--rig",
            "sim",
            "--sim-config",
            str(fast_sim),
            "--step",
            "90",
            *FAST_SETTLE,
            "-q",
            "--resume",
            str(killed),
            "--out",
            str(b),
        ],
    )
    assert r.exit_code == 0, r.output
    assert r.stderr.strip() == notice
    meta = read_recording(b).metadata
    assert json.loads(meta["resumed_from"]) == [] and meta["sweep_states_skipped"] == "0"
    assert len(_states(b)) == 81
    r = runner.invoke(app, ["fit", str(b), "--json", "-o", str(tmp_path / "m.toml")])
    assert r.exit_code == 0, r.output


def test_resume_of_malformed_sweep_states_is_one_bounded_line(tmp_path):
    from hsa_cli.model import load_rig
    from hsa_cli.recording import RecordingWriter
    from hsa_cli.recording.layouts import SWEEP_STATE_TOPIC

    grid = grid_from_range(0, 180, 90)
    bad = tmp_path / "bad.mcap"
    with RecordingWriter(bad, rig=load_rig(), metadata={"sweep_grid": grid.describe()}) as w:
        w.write_json(
            SWEEP_STATE_TOPIC,
            "hsa.SweepState",
            1.0,
            {"index": 0, "theta_deg": [0, 0, 0, 0], "status": "settled"},
        )
        w.write_json(
            SWEEP_STATE_TOPIC,
            "hsa.SweepState",
            2.0,
            {"index": "7" * 5000, "theta_deg": [0, 0, 0, 90], "status": "settled"},
        )
    r = runner.invoke(app, ["sweep", "--dry-run", "--step", "90", "--resume", str(bad)])
    assert r.exit_code == 2, r.output
    line = r.stderr.strip()
    assert len(line.splitlines()) == 1 and "Traceback" not in r.output
    assert line.startswith(f"error: {bad}: /sweep/state message 2: field 'index' = '777")
    assert "expected an integer state index 0..80" in line and len(line) < 300


def test_progress_lines_quiet_and_verbose(tmp_path, fast_sim):
    args = ["sweep", "--rig", "sim", "--sim-config", str(fast_sim), "--step", "90", *FAST_SETTLE]
    r = runner.invoke(app, [*args, "--out", str(tmp_path / "a.mcap")])
    assert r.exit_code == 0, r.output
    lines = r.stderr.splitlines()  # not a terminal: whole plain lines, every 10 %
    plan_line = lines.pop(0)  # first what the run will take
    assert plan_line.startswith("sweep plan: 81 states (gray order), expected 0:")
    assert "of rig time" in plan_line
    assert 10 <= len(lines) <= 12
    assert all(
        line.startswith("sweep: ")
        and "/81 states (" in line
        and " elapsed " in line
        and " ETA " in line
        for line in lines
    )
    assert lines[-1].startswith("sweep: 81/81 states (100%)")
    r = runner.invoke(app, [*args, "--out", str(tmp_path / "b.mcap"), "-q"])
    assert r.exit_code == 0 and r.stderr == ""
    assert "settled" in r.stdout  # the final table still comes
    r = runner.invoke(app, [*args, "--out", str(tmp_path / "c.mcap"), "-v"])
    assert r.exit_code == 0
    per_state = [line for line in r.stderr.splitlines() if line.startswith("state ")]
    assert len(per_state) >= 81 and per_state[0].startswith("state 1/81 #0 (0, 0, 0, 0) deg: ")
    r = runner.invoke(app, [*args, "--out", str(tmp_path / "d.mcap"), "-q", "-v"])
    assert r.exit_code == 2 and not (tmp_path / "d.mcap").exists()
    # --servo-hz: the servo log while moving (recorded in the metadata)
    counts = []
    for hz in ("25", "100"):
        path = tmp_path / f"hz{hz}.mcap"
        r = runner.invoke(
            app,
            [
                "sweep",
                "--rig",
                "sim",
                "--sim-config",
                str(fast_sim),
                "--step",
                "180",
                "--speed-rpm",
                "10",
                *FAST_SETTLE,
                "-q",
                "--servo-hz",
                hz,
                "--out",
                str(path),
            ],
        )
        assert r.exit_code == 0, r.output
        rec = read_recording(path)
        assert rec.metadata["sweep_servo_hz"] == f"{float(hz)}"
        moving = rec.servo_state.moving
        counts.append(int(moving.sum()))
    assert counts[1] > 3 * counts[0] > 0


def test_disk_full_stops_the_servos_and_is_one_line_exit_1(tmp_path, fast_sim, monkeypatch):
    from tests.cli.fault_helpers import FullDisk, StopLog

    out = tmp_path / "full.mcap"
    disk = FullDisk(monkeypatch, out, 20_000)
    stops = StopLog(monkeypatch)
    r = runner.invoke(
        app,
        [
            "sweep",
            "--rig",
            "sim",
            "--sim-config",
            str(fast_sim),
            "--step",
            "90",
            *FAST_SETTLE,
            "-q",
            "--out",
            str(out),
        ],
    )
    assert disk.refused >= 1
    assert r.exit_code == 1, r.output
    assert stops.modes == ["hold"]
    err = r.stderr.strip().splitlines()
    assert len(err) == 1 and "Traceback" not in r.output
    assert err[0].startswith(f"error: {out}: cannot write the recording ({os.strerror(28)})")
    assert "; sweep stopped at state " in err[0] and " of 81 (#" in err[0]
    assert "the servos were stopped (servos.on_interrupt = hold)" in err[0]
    assert " completed states are readable in " in err[0]
    assert err[0].endswith(f"resume with --resume {out}")
    rec = read_recording(out)  # cut at its last complete write, readable
    assert rec.recovered is not None


def test_file_size_limit_in_a_real_process_is_one_line_exit_1(tmp_path, fast_sim):
    """A real OSError from the OS (RLIMIT_FSIZE: EFBIG), no monkeypatching."""
    import resource

    out = tmp_path / "big.mcap"

    def limit():
        resource.setrlimit(resource.RLIMIT_FSIZE, (100_000, 100_000))

    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "hsa_cli",
            "sweep",
            "--rig",
            "sim",
            "--sim-config",
            str(fast_sim),
            "--step",
            "60",
            *FAST_SETTLE,
            "-q",
            "--out",
            str(out),
        ],
        cwd=tmp_path,
        env=env,
        capture_output=True,
        timeout=120,
        preexec_fn=limit,
    )
    err = proc.stderr.decode().strip().splitlines()
    assert proc.returncode == 1, proc.stderr.decode()
    assert len(err) == 1 and err[0].startswith(f"error: {out}: cannot write the recording")
    assert "sweep stopped at state" in err[0] and out.stat().st_size <= 100_000


def test_dead_serial_link_mid_sweep_gives_the_drivers_words_and_where(
    tmp_path, fast_sim, monkeypatch
):
    from hsa_cli.cli import sweep as sweep_cli

    seen = {}
    real_run, real_started = sweep_cli.run_sweep, sweep_cli.SweepBar.state_started

    def run_sweep(handle, *args, **kwargs):
        seen["emulator"] = handle.emulator
        return real_run(handle, *args, **kwargs)

    def state_started(self, k, index, theta, attempt):
        if k == 3 and attempt == 1:
            seen["emulator"].drop_replies(10**6)  # the cable is loose for good
        return real_started(self, k, index, theta, attempt)

    monkeypatch.setattr(sweep_cli, "run_sweep", run_sweep)
    monkeypatch.setattr(sweep_cli.SweepBar, "state_started", state_started)
    out = tmp_path / "cut.mcap"
    r = runner.invoke(
        app,
        [
            "sweep",
            "--rig",
            "sim",
            "--sim-config",
            str(fast_sim),
            "--step",
            "90",
            *FAST_SETTLE,
            "-q",
            "--out",
            str(out),
        ],
    )
    assert r.exit_code == 1, r.output
    err = r.stderr.strip().splitlines()
    assert len(err) == 1 and "Traceback" not in r.output
    assert err[0].startswith(
        "error: 5 states in a row were bad (last: no valid reply from the Maestro"
    )
    assert "exchanges had succeeded in this run" in err[0]
    assert "; sweep stopped after state 8 of 81; stopping the servos failed too" in err[0]
    assert err[0].endswith(
        f"resume with --resume {out} --redo-bad (runs the 5 bad or timed-out states again)"
    )
    states = _states(out)
    assert [s["status"] for s in states] == ["settled"] * 3 + ["bad"] * 5


def test_dry_run_says_which_settle_method_the_plan_uses():
    for method, said in (("model", "model: the settled pose estimated"), ("wait", "wait: drift")):
        r = runner.invoke(app, ["sweep", "--dry-run", "--settle", method])
        assert r.exit_code == 0, r.output
        assert said in " ".join(r.stdout.replace("│", " ").split()), method
