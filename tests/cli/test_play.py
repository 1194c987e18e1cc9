"""`hsa play` on the simulated rig (fast clock): short trajectories, fast speeds."""

from __future__ import annotations

import errno
import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from hsa_cli.cli.app import app
from hsa_cli.cli.play import output_paths, parse_speeds
from hsa_cli.errors import InputError
from hsa_cli.recording import read_recording
from tests.cli.fault_helpers import FullDisk, StopLog

SHORT = """name = "short"
[[keyframe]]
label = "start"
theta_deg = [90, 90, 90, 90]
duration_s = 0.5
[[keyframe]]
label = "bend A"
theta_deg = [30, 90, 150, 90]
duration_s = 0.5
hold_s = 0.3
[[keyframe]]
label = "extend"
theta_deg = [150, 150, 150, 150]
duration_s = 0.5
"""


@pytest.fixture()
def short(tmp_path) -> Path:
    p = tmp_path / "short.toml"
    p.write_text(SHORT)
    return p


def _play(*args):
    return CliRunner().invoke(app, ["play", *map(str, args)])


def test_play_sim_records_poses_servo_log_and_speed(tmp_path, short):
    out = tmp_path / "run.mcap"
    r = _play(short, "--rig", "sim", "--out", out, "--speed-rpm", 30, "--json")
    assert r.exit_code == 0, r.output
    doc = json.loads(r.stdout)  # stdout and stderr: --json prints nothing else
    summary = doc["runs"][0]
    assert summary["keyframes"] == 3 and summary["servo_rate_hz"] >= 50
    assert doc["plan"]["runs"][0]["speed_rpm"] == 30
    rec = read_recording(out)
    assert rec.metadata["speed_rpm"] in ("30", "30.0")
    assert rec.metadata["simulated"] == "true" and rec.metadata["trajectory"] == "short"
    assert {"base", "platform"} <= set(rec.bodies())
    servo = rec.servo_state
    span = servo.time_s[-1] - servo.time_s[0]
    assert len(servo) / span >= 50  # polled and logged at 50 Hz or more
    assert np.max(np.diff(servo.time_s)) < 0.05
    # The log covers every pose sample, and it reaches each keyframe.
    plat = rec.pose("platform")
    assert servo.time_s[0] <= plat.time_s[0] and servo.time_s[-1] >= plat.time_s[-1]
    np.testing.assert_allclose(servo.theta_deg[-1], [150, 150, 150, 150], atol=0.5)
    bend = np.all(np.abs(servo.theta_deg - [30, 90, 150, 90]) < 0.5, axis=1)
    assert bend.any()
    targets = rec.servo_targets
    assert len(targets) == 3 and np.all(targets.speed_rpm == 30)
    # At 30 rpm (180 deg/s) the 60 deg bend takes about 1/3 s: speed-limited, not a jump.
    i0 = np.searchsorted(servo.time_s, targets.time_s[1])
    moving = servo.theta_deg[i0 : i0 + 40, 0]
    steps = np.abs(np.diff(moving))
    assert steps.max() < 180 * 0.05 and (moving < 89).any() and (moving > 31).any()


def test_speeds_make_one_recording_each_and_evaluate_groups_them(tmp_path, short):
    folder = tmp_path / "recordings"
    r = _play(short, "--rig", "sim", "--out", folder, "--speeds", "20,30")
    assert r.exit_code == 0, r.output
    names = sorted(p.name for p in folder.iterdir())
    assert names == ["short_20rpm.mcap", "short_30rpm.mcap"]
    r = CliRunner().invoke(app, ["evaluate", str(folder), "--json"])
    assert r.exit_code == 0, r.output
    d = json.loads(r.stdout)
    assert list(d["by_speed"]) == ["20", "30"]
    pos = d["models"]["model"]["position_error_mm"]
    assert 0 < pos["mean"] < 30  # the simulated twin is close to, not equal to, the model


def test_output_naming():
    assert output_paths(Path("a/run.mcap"), [0.15, 30], "composite", True) == [
        Path("a/run_0.15rpm.mcap"),
        Path("a/run_30rpm.mcap"),
    ]
    assert output_paths(Path("a/run.mcap"), [5], "composite", False) == [Path("a/run.mcap")]
    assert output_paths(Path("recs"), [1], "composite", True) == [Path("recs/composite_1rpm.mcap")]


def test_parse_speeds():
    assert parse_speeds(None, None) == [15.0]
    assert parse_speeds(2.5, None) == [2.5]
    assert parse_speeds(None, "0.15, 1,5,15,30") == [0.15, 1, 5, 15, 30]
    for args, match in (
        ((1.0, "1,2"), "one of the two"),
        ((None, "1,x"), "'x' is not"),
        ((None, "1,-2"), "positive"),
        ((None, "5,5"), "repeated"),
    ):
        with pytest.raises(InputError, match=match):
            parse_speeds(*args)


def test_bad_inputs_one_line_and_no_file(tmp_path, short):
    out = tmp_path / "run.mcap"
    far = tmp_path / "far.toml"
    far.write_text("[[keyframe]]\ntheta_deg = [0, 0, 200, 0]\ntime_s = 0\n")
    cases = [
        ([far, "--rig", "sim", "--out", out], "theta_deg[2] = 200"),
        (["nonesuch", "--rig", "sim", "--out", out], "no such file or built-in"),
        ([short, "--out", out], "--port"),
        ([short, "--rig", "sim", "--out", out, "--speeds", "1,a"], "not a number"),
        ([short, "--rig", "sim", "--out", out, "--servo-hz", "10"], "--servo-hz"),
        ([short, "--rig", "sim", "--out", tmp_path / "no" / "x.mcap"], "does not exist"),
    ]
    for args, match in cases:
        r = _play(*args)
        assert r.exit_code == 2, (args, r.output)
        assert match in r.stderr and len(r.stderr.strip().splitlines()) == 1
        assert not out.exists()
    out.write_bytes(b"keep me")
    r = _play(short, "--rig", "sim", "--out", out)
    assert r.exit_code == 2 and "exists" in r.stderr and out.read_bytes() == b"keep me"


@pytest.mark.parametrize(("speed", "mode"), [(2 * 25 / (6 * 0.64), "maestro"), (3.0, "host")])
def test_both_speed_modes_keep_logging_during_moves(tmp_path, speed, mode):
    """Maestro speed limit (a whole number of units) or host stepping (a blocking move):
    either way the servo log keeps its rate while the servos move."""
    traj = tmp_path / "one.toml"
    traj.write_text(
        "[[keyframe]]\ntheta_deg = [0, 0, 0, 0]\nduration_s = 0.1\n"
        "[[keyframe]]\ntheta_deg = [20, 0, 0, 0]\nduration_s = 0.1\n"
    )
    out = tmp_path / "one.mcap"
    r = _play(traj, "--rig", "sim", "--out", out, "--speed-rpm", speed, "--json")
    assert r.exit_code == 0, r.output
    assert json.loads(r.stdout)["runs"][0]["speed_mode"] == mode
    servo = read_recording(out).servo_state
    a = servo.theta_deg[:, 0]
    i1 = int(np.argmax(a >= 19.5))  # first sample at the target
    i0 = int(np.flatnonzero(a[:i1] <= 0.5)[-1])  # last sample before the move
    # 0.5 -> 19.5 deg at speed * 6 deg/s, to within two log intervals.
    span = servo.time_s[i1] - servo.time_s[i0]
    assert span == pytest.approx(19 / (speed * 6), abs=0.04)
    # Logged at >= 50 Hz throughout the move (a gap at most while the move is commanded).
    assert (i1 - i0) / span >= 50 and np.max(np.diff(servo.time_s[i0 : i1 + 1])) <= 0.04


def test_interrupt_leaves_a_readable_recording_marked_incomplete(tmp_path, short, monkeypatch):
    from hsa_cli import play as core

    stops = StopLog(monkeypatch)
    real_wait = core._wait
    calls = []

    def wait_then_interrupt(*args, **kwargs):
        calls.append(1)
        if len(calls) == 2:  # during the second keyframe
            raise KeyboardInterrupt
        return real_wait(*args, **kwargs)

    monkeypatch.setattr(core, "_wait", wait_then_interrupt)
    out = tmp_path / "cut"
    r = _play(short, "--rig", "sim", "--out", out, "--speeds", "30,20")
    assert r.exit_code == 130, r.output
    assert stops.modes and stops.modes[0] == "hold"  # the rig's on_interrupt
    path = out / "short_30rpm.mcap"
    rec = read_recording(path)
    assert rec.recovered is None  # finished properly, not a crash remnant
    info = rec.metadata_records["hsa.play"]
    assert info["completed"] == "false" and info["keyframes_completed"] == "1"
    assert info["stopped_by"] == "Ctrl-C"
    assert len(rec.servo_state) > 0 and len(rec.pose("platform")) > 0
    # what was kept and what not, in one line; the partial run is named on stdout too
    err = [line for line in r.stderr.splitlines() if line.startswith("interrupted")]
    assert len(err) == 1 and err[0].startswith("interrupted (Ctrl-C): the servos were stopped")
    assert (
        f"partial: 30 rpm ({path}, completed=false, 1 of 3 keyframes, stopped in "
        "keyframe 2/3 ('bend A') at t = " in err[0]
    )
    assert err[0].endswith("not started: 20 rpm") and not (out / "short_20rpm.mcap").exists()
    assert "partial (completed=false)" in r.stdout


# A trajectory of about 24 s of rig time at 30 rpm: a few MCAP chunks (closed at 1 MB).
LONG = """name = "long"
[[keyframe]]
theta_deg = [90, 90, 90, 90]
duration_s = 2.0
[[keyframe]]
theta_deg = [30, 90, 150, 90]
duration_s = 4.0
hold_s = 6.0
[[keyframe]]
theta_deg = [150, 150, 150, 150]
duration_s = 4.0
hold_s = 8.0
"""


def test_disk_full_stops_the_servos_finishes_and_is_one_line_exit_1(tmp_path, monkeypatch):
    traj = tmp_path / "long.toml"
    traj.write_text(LONG)
    out = tmp_path / "full.mcap"
    disk = FullDisk(monkeypatch, out, 20_000)
    stops = StopLog(monkeypatch)
    r = _play(traj, "--rig", "sim", "--out", out, "--speed-rpm", 30, "-q")
    assert disk.refused >= 1  # the disk did fill up part way through the run
    assert r.exit_code == 1, r.output
    assert stops.modes == ["hold"]
    err = r.stderr.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: ") and "Traceback" not in r.output
    assert os.strerror(errno.ENOSPC) in err[0]
    assert "hsa play stopped; the servos were stopped (servos.on_interrupt = hold)" in err[0]
    assert f"partial: 30 rpm ({out}, completed=false" in err[0]
    # the file ends at its last complete write: it reads as a cut-off recording
    rec = read_recording(out)
    assert rec.recovered is not None and out.stat().st_size <= 20_000


def test_serial_timeout_mid_run_is_the_drivers_message_with_the_run_context(tmp_path, monkeypatch):
    """The link stops answering part way: the driver's own message (its retries, what had
    worked until then) comes out as it is, with where the run was, exit 1, file finished."""
    from hsa_cli import play as core
    from hsa_cli.cli import play as play_mod

    traj = tmp_path / "long.toml"
    traj.write_text(LONG)
    seen: dict = {"ticks": 0}
    real_one, real_tick = play_mod.play_one, core.PlayRecorder.on_tick

    def play_one(handle, *args, **kwargs):
        seen["emulator"] = handle.emulator
        return real_one(handle, *args, **kwargs)

    def on_tick(self, t_s):
        seen["ticks"] += 1
        if seen["ticks"] == 200:  # during the second keyframe's move
            seen["emulator"].drop_replies(10**6)  # the cable is loose for good
        return real_tick(self, t_s)

    monkeypatch.setattr(play_mod, "play_one", play_one)
    monkeypatch.setattr(core.PlayRecorder, "on_tick", on_tick)
    out = tmp_path / "cut.mcap"
    r = _play(traj, "--rig", "sim", "--out", out, "--speed-rpm", 30, "-q")
    assert r.exit_code == 1, r.output
    err = r.stderr.strip().splitlines()
    assert len(err) == 1 and "Traceback" not in r.output
    assert (
        err[0].startswith("error: no valid reply from the Maestro")
        and "exchanges had succeeded in this run" in err[0]
    )
    assert "; hsa play stopped; stopping the servos failed too (the same fault)" in err[0]
    assert f"partial: 30 rpm ({out}, completed=false, " in err[0]
    assert " keyframes, stopped in keyframe " in err[0]
    rec = read_recording(out)
    assert rec.recovered is None
    assert rec.metadata_records["hsa.play"]["completed"] == "false"
    assert "no valid reply" in rec.metadata_records["hsa.play"]["stopped_by"]


def _read_lines(stream, lines):
    for raw in iter(stream.readline, b""):
        lines.append(raw.decode())


def test_sigterm_mid_play_keeps_done_finishes_partial_names_not_started(tmp_path, short):
    """A real SIGTERM to `hsa play` in a subprocess, during its second (slow) speed."""
    folder = tmp_path / "runs"
    env = {**os.environ, "PYTHONUNBUFFERED": "1", "COLUMNS": "100"}
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "hsa_cli",
            "play",
            str(short),
            "--rig",
            "sim",
            "--out",
            str(folder),
            "--speeds",
            "30,0.15,20",
        ],
        cwd=tmp_path,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
    )
    err_lines: list[str] = []
    reader = threading.Thread(target=_read_lines, args=(proc.stderr, err_lines), daemon=True)
    reader.start()
    slow = folder / "short_0.15rpm.mcap"
    try:
        deadline = time.monotonic() + 60
        size0 = None
        while time.monotonic() < deadline and proc.poll() is None:
            if slow.exists():  # the slow run has begun; wait for its first chunk on disk
                size = slow.stat().st_size
                size0 = size if size0 is None else size0
                if size > size0:
                    break
            time.sleep(0.02)
        assert proc.poll() is None, "".join(err_lines)
        proc.send_signal(signal.SIGTERM)
        stdout = proc.stdout.read()  # (stderr belongs to the reader thread)
        proc.wait(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    reader.join(timeout=10)
    err = "".join(err_lines)
    assert proc.returncode == 128 + signal.SIGTERM, err
    assert "Traceback" not in err
    assert err.splitlines()[0].startswith("play short (3 keyframes): 30 rpm: ")
    assert "0.15 rpm: " in err.splitlines()[0]
    summary = [line for line in err.splitlines() if line.startswith("interrupted")]
    assert len(summary) == 1, err
    line = summary[0]
    assert line.startswith("interrupted (SIGTERM): the servos were stopped")
    assert f"done: 30 rpm ({folder / 'short_30rpm.mcap'})" in line
    assert f"partial: 0.15 rpm ({slow}, completed=false, " in line
    assert line.endswith("not started: 20 rpm")
    assert err.rstrip().endswith("stopped by SIGTERM")
    done = read_recording(folder / "short_30rpm.mcap")
    assert done.metadata_records["hsa.play"]["completed"] == "true"
    cut = read_recording(slow)
    assert cut.recovered is None  # finished, not a crash remnant
    info = cut.metadata_records["hsa.play"]
    assert info["completed"] == "false" and info["stopped_by"] == "SIGTERM"
    assert len(cut.servo_state) > 0
    assert not (folder / "short_20rpm.mcap").exists()
    assert b"short_30rpm.mcap: 30 rpm" in stdout and b"partial (completed=false)" in stdout


def test_dry_run_durations_per_speed_and_in_all_touch_nothing(tmp_path, short):
    folder = tmp_path / "runs"
    # no --rig or --port: nothing is opened; no file or folder appears
    r = _play("composite", "--dry-run", "--out", folder, "--speeds", "0.15,5,30")
    assert r.exit_code == 0, r.output
    assert not folder.exists()
    assert "dry run: nothing moves, no file is written" in r.stdout
    lines = r.stdout.splitlines()
    slow = [line for line in lines if line.strip().startswith("0.15 rpm")]
    assert len(slow) == 1 and "24 min 37 s" in slow[0] and "long: over 10 min" in slow[0]
    fast = [line for line in lines if line.strip().startswith("30 rpm")]
    assert "1 min 9 s" in fast[0] and "long" not in fast[0]
    assert any(line.strip().startswith("in all: 26 min 55 s") for line in lines)
    assert str(folder / "composite_0.15rpm.mcap") in r.stdout
    r = _play("composite", "--dry-run", "--json", "--speeds", "0.15,30")
    assert r.exit_code == 0, r.output
    plan = json.loads(r.stdout)["plan"]
    from hsa_cli.trajectory import load_trajectory

    traj = load_trajectory("composite")
    for run in plan["runs"]:
        assert run["expected_duration_s"] == pytest.approx(
            traj.expected_duration_s(run["speed_rpm"])
        )
    assert [run["long"] for run in plan["runs"]] == [True, False]
    assert plan["total_s"] == pytest.approx(sum(r["expected_duration_s"] for r in plan["runs"]))
    # an existing output is shown, not refused (nothing is written in a dry run)
    out = tmp_path / "x.mcap"
    out.write_bytes(b"keep")
    r = _play(short, "--dry-run", "--out", out)
    assert r.exit_code == 0 and "exists: needs --force" in r.stdout
    assert out.read_bytes() == b"keep"


def test_start_line_flags_long_speeds_then_progress_lines(tmp_path, short, monkeypatch):
    from hsa_cli.cli import play as play_mod

    monkeypatch.setattr(play_mod, "LONG_RUN_S", 2.2)  # the short trajectory at 20 rpm: 2.3 s
    out = tmp_path / "runs"
    r = _play(short, "--rig", "sim", "--out", out, "--speeds", "30,20")
    assert r.exit_code == 0, r.output
    err = r.stderr.splitlines()
    assert err[0] == "play short (3 keyframes): 30 rpm: 2.0 s, 20 rpm: 2.3 s (long); 4.3 s in all"
    progress = err[1:]
    assert progress and all(
        line.startswith("play short: ") and " elapsed " in line and " ETA " in line
        for line in progress
    )
    assert progress[-1].startswith("play short: 0:00:04/0:00:04 (100%)")
    # -q: neither; -v: one line per keyframe as well
    r = _play(short, "--rig", "sim", "--out", tmp_path / "q", "--speeds", "30,20", "-q")
    assert r.exit_code == 0 and r.stderr == ""
    r = _play(short, "--rig", "sim", "--out", tmp_path / "v", "--speeds", "30", "-v")
    assert r.exit_code == 0
    assert "30 rpm: keyframe 2/3 'bend A' done at t = " in r.stderr
    r = _play(short, "--rig", "sim", "--out", tmp_path / "qv", "-q", "-v")
    assert r.exit_code == 2 and "-q/--quiet and -v/--verbose" in r.stderr


def test_output_folder_rule_and_existing_files(tmp_path, short):
    # a folder to fill is made, but its parent must exist (the rule of hsa_cli.files)
    r = _play(short, "--rig", "sim", "--out", tmp_path / "no" / "runs", "--speeds", "30")
    assert r.exit_code == 2 and "folder" in r.stderr and "does not exist" in r.stderr
    assert not (tmp_path / "no").exists()
    folder = tmp_path / "runs"
    r = _play(short, "--rig", "sim", "-o", folder, "--speeds", "30,20", "-q")
    assert r.exit_code == 0, r.output
    before = (folder / "short_20rpm.mcap").read_bytes()
    r = _play(short, "--rig", "sim", "-o", folder, "--speeds", "20", "-q")
    assert (
        r.exit_code == 2
        and "short_20rpm.mcap exists (use --force to replace it)" in r.stderr
        and len(r.stderr.strip().splitlines()) == 1
    )
    assert (folder / "short_20rpm.mcap").read_bytes() == before
    r = _play(
        short,
        "--rig",
        "sim",
        "-o",
        folder,
        "--speeds",
        "20",
        "-q",
        "--force",
        "-p",
        "sim",
        "--mocap",
        "sim",
    )
    assert r.exit_code == 0, r.output
    assert (folder / "short_20rpm.mcap").read_bytes() != before


def test_slowest_speed_logs_servo_state_and_poses_throughout_the_move(tmp_path):
    """0.15 rpm (host-side stepping, a move that blocks in the servo layer): the servo
    layer's on_tick hook keeps the log at >= 50 Hz and the mocap frames flowing."""
    traj = tmp_path / "slow.toml"
    traj.write_text(
        "[[keyframe]]\ntheta_deg = [0, 0, 0, 0]\nduration_s = 0.1\n"
        "[[keyframe]]\ntheta_deg = [2.7, 1.35, 0, 2.7]\nduration_s = 0.1\n"
    )
    out = tmp_path / "slow.mcap"
    r = _play(traj, "--rig", "sim", "--out", out, "--speed-rpm", 0.15, "--json")
    assert r.exit_code == 0, r.output
    summary = json.loads(r.stdout)["runs"][0]
    assert summary["speed_mode"] == "host" and summary["keyframes"] == 2
    rec = read_recording(out)
    servo, targets = rec.servo_state, rec.servo_targets
    # The move: from where A is (0 deg rounds to 0.16 deg in quarter-us) to 2.7 deg at
    # 0.9 deg/s, about 3 s from the second command.
    t_cmd = targets.time_s[1]
    a = servo.theta_deg[:, 0]
    a_start = a[np.searchsorted(servo.time_s, t_cmd) - 1]
    assert abs(a_start) < 0.2
    t_end = t_cmd + (2.7 - a_start) / 0.9
    during = (servo.time_s >= t_cmd) & (servo.time_s <= t_end)
    t = servo.time_s[during]
    assert t[0] - t_cmd < 0.025 and t_end - t[-1] < 0.025
    assert np.max(np.diff(t)) <= 1 / 50 + 1e-3  # never a gap longer than 50 Hz allows
    assert len(t) / (t_end - t_cmd) >= 55  # --servo-hz 60 on average
    # Logged as moving while the ramp streams (from the first step on).
    assert servo.moving[during & (servo.time_s > t_cmd + 0.021)].all()
    # A slow ramp, not a jump: one quarter-us (0.39 deg) at a time, halfway at 1.5 s.
    ramp = a[during]
    assert np.all(np.diff(ramp) >= 0) and np.max(np.diff(ramp)) < 0.4
    t_half = t_cmd + (1.35 - a_start) / 0.9
    assert t[int(np.argmax(ramp >= 1.35))] == pytest.approx(t_half, abs=0.25)
    assert a[-1] == pytest.approx(2.7, abs=0.2) and servo.time_s[-1] - t_end < 0.1
    # Poses keep arriving at the mocap rate (120 Hz) all through the move.
    plat = rec.pose("platform").time_s
    moving_poses = plat[(plat >= t_cmd) & (plat <= t_end)]
    assert len(moving_poses) >= 0.95 * 120 * (t_end - t_cmd)
    assert np.max(np.diff(moving_poses)) < 0.05  # a dropped frame or two, never a stall
    assert servo.time_s[0] <= plat[0] and servo.time_s[-1] >= plat[-1]
    # Continuous also around the moves (the sample added after a move keeps the schedule).
    assert np.max(np.diff(servo.time_s)) <= 1 / 60 + 0.005 + 1e-3


def test_sim_config_is_passed_to_the_simulated_rig(tmp_path):
    traj = tmp_path / "one.toml"
    traj.write_text(
        "[[keyframe]]\ntheta_deg = [0, 0, 0, 0]\nduration_s = 0.5\n"
        "[[keyframe]]\ntheta_deg = [10, 0, 0, 0]\nduration_s = 0.5\n"
    )
    sim = tmp_path / "sim.toml"
    text = (Path(__file__).parents[2] / "configs" / "sim.toml").read_text()
    assert "rate_hz = 120.0" in text
    sim.write_text(text.replace("rate_hz = 120.0", "rate_hz = 60.0"))
    rates = []
    for extra in ([], ["--sim-config", sim]):
        out = tmp_path / f"r{len(rates)}.mcap"
        r = _play(traj, "--rig", "sim", "--out", out, "--speed-rpm", 30, *extra)
        assert r.exit_code == 0, r.output
        t = read_recording(out).pose("platform").time_s
        rates.append((len(t) - 1) / (t[-1] - t[0]))
    assert rates[0] == pytest.approx(120, rel=0.05) and rates[1] == pytest.approx(60, rel=0.05)
    bad = tmp_path / "bad.toml"
    bad.write_text(text.replace("rate_hz = 120.0", "rate_hz = 'fast'"))
    out = tmp_path / "bad.mcap"
    r = _play(traj, "--rig", "sim", "--out", out, "--sim-config", bad)
    assert r.exit_code == 2 and len(r.stderr.strip().splitlines()) == 1, r.output
    assert "rate_hz" in r.stderr and not out.exists()


def test_stop_summary_names_done_partial_and_not_started():
    from hsa_cli.cli.play import PlayRun, servo_stop_text, stop_summary
    from hsa_cli.model import load_rig

    rig = load_rig()
    runs = [
        PlayRun(1.0, Path("r_1rpm.mcap"), 33),
        PlayRun(5.0, Path("r_5rpm.mcap"), 33),
        PlayRun(15.0, Path("r_15rpm.mcap"), 33),
    ]
    assert stop_summary(runs) == "not started: 1, 5, 15 rpm"
    assert servo_stop_text(runs, rig) == "nothing had moved yet"
    runs[0].started = runs[0].complete = True
    assert servo_stop_text(runs, rig) == "the servos were still (between two speeds)"
    runs[1].started, runs[1].keyframes_done, runs[1].keyframe = True, 11, 11
    runs[1].label, runs[1].t_s, runs[1].servos_stopped = "bend C", 34.25, True
    assert stop_summary(runs) == (
        "done: 1 rpm (r_1rpm.mcap); partial: 5 rpm (r_5rpm.mcap, completed=false, 11 of 33 "
        "keyframes, stopped in keyframe 12/33 ('bend C') at t = 34.2 s); not started: 15 rpm"
    )
    assert (
        servo_stop_text(runs, rig) == "the servos were stopped (servos.on_interrupt = "
        f"{rig.on_interrupt})"
    )
    runs[1].servos_stopped, runs[1].stop_failure = False, "the same fault"
    assert servo_stop_text(runs, rig).startswith(
        "stopping the servos failed too (the same fault): check them"
    )
