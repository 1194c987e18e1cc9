"""`hsa play` on the simulated rig (fast clock): short trajectories, fast speeds."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from hsa_cli.cli.app import app
from hsa_cli.cli.play import output_paths, parse_speeds
from hsa_cli.errors import InputError
from hsa_cli.recording import read_recording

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
    summary = json.loads(r.stdout)["runs"][0]
    assert summary["keyframes"] == 3 and summary["servo_rate_hz"] >= 50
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
    moving = servo.theta_deg[i0:i0 + 40, 0]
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
        Path("a/run_0.15rpm.mcap"), Path("a/run_30rpm.mcap")]
    assert output_paths(Path("a/run.mcap"), [5], "composite", False) == [Path("a/run.mcap")]
    assert output_paths(Path("recs"), [1], "composite", True) == [
        Path("recs/composite_1rpm.mcap")]


def test_parse_speeds():
    assert parse_speeds(None, None) == [15.0]
    assert parse_speeds(2.5, None) == [2.5]
    assert parse_speeds(None, "0.15, 1,5,15,30") == [0.15, 1, 5, 15, 30]
    for args, match in (((1.0, "1,2"), "one of the two"), ((None, "1,x"), "'x' is not"),
                        ((None, "1,-2"), "positive"), ((None, "5,5"), "repeated")):
        with pytest.raises(InputError, match=match):
            parse_speeds(*args)


def test_bad_inputs_one_line_and_no_file(tmp_path, short):
    out = tmp_path / "run.mcap"
    far = tmp_path / "far.toml"
    far.write_text('[[keyframe]]\ntheta_deg = [0, 0, 200, 0]\ntime_s = 0\n')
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
    traj.write_text('[[keyframe]]\ntheta_deg = [0, 0, 0, 0]\nduration_s = 0.1\n'
                    '[[keyframe]]\ntheta_deg = [20, 0, 0, 0]\nduration_s = 0.1\n')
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
    assert (i1 - i0) / span >= 50 and np.max(np.diff(servo.time_s[i0:i1 + 1])) <= 0.04


def test_interrupt_leaves_a_readable_recording_marked_incomplete(tmp_path, short,
                                                                monkeypatch):
    from hsa_cli.cli import play as play_mod

    real_wait = play_mod._wait
    calls = []

    def wait_then_interrupt(*args, **kwargs):
        calls.append(1)
        if len(calls) == 2:  # during the second keyframe
            raise KeyboardInterrupt
        return real_wait(*args, **kwargs)

    monkeypatch.setattr(play_mod, "_wait", wait_then_interrupt)
    out = tmp_path / "cut.mcap"
    r = _play(short, "--rig", "sim", "--out", out, "--speed-rpm", 30)
    assert r.exit_code != 0
    rec = read_recording(out)
    assert rec.recovered is None  # finished properly, not a crash remnant
    info = rec.metadata_records["hsa.play"]
    assert info["completed"] == "false" and info["keyframes_completed"] == "1"
    assert len(rec.servo_state) > 0 and len(rec.pose("platform")) > 0


def test_slowest_speed_logs_servo_state_and_poses_throughout_the_move(tmp_path):
    """0.15 rpm (host-side stepping, a move that blocks in the servo layer): the servo
    layer's on_tick hook keeps the log at >= 50 Hz and the mocap frames flowing."""
    traj = tmp_path / "slow.toml"
    traj.write_text('[[keyframe]]\ntheta_deg = [0, 0, 0, 0]\nduration_s = 0.1\n'
                    '[[keyframe]]\ntheta_deg = [2.7, 1.35, 0, 2.7]\nduration_s = 0.1\n')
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
    traj.write_text('[[keyframe]]\ntheta_deg = [0, 0, 0, 0]\nduration_s = 0.5\n'
                    '[[keyframe]]\ntheta_deg = [10, 0, 0, 0]\nduration_s = 0.5\n')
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
