"""A reader that goes away (`hsa ... | head -1`): the real console script in a subprocess.

Plain commands stop quietly with exit 141 (128 + SIGPIPE, as coreutils and git): nothing on
stderr, no traceback, no "Exception ignored ... BrokenPipeError" at interpreter shutdown. A
recording run whose progress pipe closes (`hsa sweep ... 2>&1 | head -1`) stops as on a stop
signal: servos stopped, the recording finished and marked as stopped by SIGPIPE, exit 141.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from hsa_cli.recording import read_recording

REPO = Path(__file__).resolve().parents[2]
SAMPLE_SWEEP = REPO / "recordings" / "sweep_sim.mcap"
TRAJECTORY = REPO / "configs" / "trajectories" / "composite.toml"
SIGPIPE_EXIT = 141
TIMEOUT_S = 120


def _spawn(args, cwd, stdout=subprocess.PIPE, stderr=subprocess.PIPE):
    env = {**os.environ, "COLUMNS": "100"}
    return subprocess.Popen(
        [sys.executable, "-m", "hsa_cli", *map(str, args)],
        cwd=cwd,
        env=env,
        stdout=stdout,
        stderr=stderr,
    )


def _finish(proc, stream):
    """Read one line from ``stream`` (the process's stdout or stderr pipe), close it, then
    wait; returns (exit code, the line, the other pipe's text or None)."""
    try:
        line = stream.readline()
        stream.close()
        other = proc.stderr if stream is proc.stdout else proc.stdout
        rest = other.read() if other is not None else None
        proc.wait(timeout=TIMEOUT_S)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    return proc.returncode, line, None if rest is None else rest.decode(errors="replace")


def _assert_quiet(err: str) -> None:
    assert "Traceback" not in err, err
    assert "Exception ignored" not in err, err
    assert "BrokenPipeError" not in err, err
    assert "error:" not in err and "stopped by" not in err, err


@pytest.fixture
def big_csv(tmp_path):
    """2000 rows of servo angles: `hsa predict --json` prints ~1 MB, far more than a pipe
    holds, so the process is still writing when the reader closes."""
    path = tmp_path / "angles.csv"
    rows = ["theta_A_deg,theta_B_deg,theta_C_deg,theta_D_deg"]
    rows += [f"{i % 181},{(3 * i) % 181},{(7 * i) % 181},{(11 * i) % 181}" for i in range(2000)]
    path.write_text("\n".join(rows) + "\n")
    return path


def test_predict_json_into_head_exits_141_quietly(tmp_path, big_csv):
    proc = _spawn(["predict", "--input", big_csv, "--json"], tmp_path)
    code, line, err = _finish(proc, proc.stdout)
    assert line == b"{\n"
    assert code == SIGPIPE_EXIT, err
    assert err == "", err  # no message at all, not even at interpreter shutdown


@pytest.mark.parametrize(
    "args",
    [
        ["info", SAMPLE_SWEEP],
        ["info", SAMPLE_SWEEP, "--json"],
        ["mocap", "bodies", "--mocap", "sim", "--seconds", "0.2"],
        ["mocap", "bodies", "--mocap", "sim", "--seconds", "0.2", "--json"],
        ["--help"],
    ],
    ids=["info", "info-json", "mocap-bodies", "mocap-bodies-json", "help"],
)
def test_reader_gone_before_the_output_exits_141_quietly(tmp_path, args):
    """`hsa ... | head -0` (or a reader that quit at once): the first write finds the pipe
    closed. Closing before the process writes makes this deterministic for small outputs
    that a pipe would otherwise take whole."""
    proc = _spawn(args, tmp_path)
    proc.stdout.close()
    _, err = proc.communicate(timeout=TIMEOUT_S)
    err = err.decode(errors="replace")
    assert proc.returncode == SIGPIPE_EXIT, err
    assert err == "", err


def test_bad_input_keeps_its_own_exit_code_when_stdout_is_closed(tmp_path):
    """Nothing was written to the closed stdout: the error line reaches stderr, exit 2."""
    proc = _spawn(["info", tmp_path / "missing.mcap"], tmp_path)
    proc.stdout.close()
    _, err = proc.communicate(timeout=TIMEOUT_S)
    assert proc.returncode == 2
    assert err.decode().startswith("error: ") and "Traceback" not in err.decode()


def test_log_progress_pipe_closed_stops_the_run_and_finishes_the_file(tmp_path):
    """`hsa log ... 2>&1 | head -1`: the next progress line finds the pipe closed; the log
    stops at its next step as on a stop signal (servos stopped, file finished, stopped_by
    SIGPIPE), long before --duration, and exits 141 (it used to record a "write error"
    with "cannot write the recording (Broken pipe)" and exit 1)."""
    out = tmp_path / "log.mcap"
    args = ["log", "--rig", "sim", "--fast", "--duration", "600", "-o", out]
    proc = _spawn(args, tmp_path, stderr=subprocess.STDOUT)
    code, line, _ = _finish(proc, proc.stdout)
    assert line.startswith(b"hsa log: 0 s"), line
    assert code == SIGPIPE_EXIT
    rec = read_recording(out)
    assert rec.recovered is None  # finished: summary, index and footer
    log = rec.metadata_records["hsa.log"]
    assert log["stopped_by"] == "SIGPIPE" and log["error"] == ""
    assert log["servos_stopped"] == "hold"  # the rig's on_interrupt
    t0, t1 = rec.time_range_s
    assert 0 < t1 - t0 < 300  # stopped early, not after the 600 s asked for


def test_log_with_stdout_closed_records_to_the_end(tmp_path):
    """`hsa log ... | head -0`: stdout is written only after the run (one summary line), so
    a closed stdout does not cut the recording; the run ends as asked, the file is whole,
    and the exit is 141 without a word on stderr but the progress lines."""
    out = tmp_path / "log.mcap"
    proc = _spawn(["log", "--rig", "sim", "--fast", "--duration", "3", "-o", out], tmp_path)
    proc.stdout.close()
    _, err = proc.communicate(timeout=TIMEOUT_S)
    err = err.decode(errors="replace")
    assert proc.returncode == SIGPIPE_EXIT, err
    _assert_quiet(err)
    rec = read_recording(out)
    assert rec.recovered is None
    assert rec.metadata_records["hsa.log"]["stopped_by"] == "duration"


def test_sweep_progress_pipe_closed_stops_at_a_safe_point(tmp_path):
    """`hsa sweep ... 2>&1 | head -1` with the summary going to a file: the sweep stops at
    its next safe point (the state under way runs again on --resume), the servos are
    stopped, the file holds the completed states and is finished; exit 141. It used to end
    as a failed recording write (exit 1)."""
    out = tmp_path / "sweep.mcap"
    summary = tmp_path / "summary.txt"
    with summary.open("wb") as stdout:
        proc = _spawn(["sweep", "--rig", "sim", "--step", "45", "-o", out], tmp_path, stdout=stdout)
        code, line, _ = _finish(proc, proc.stderr)
    assert line.startswith(b"sweep plan: 625 states"), line
    assert code == SIGPIPE_EXIT, summary.read_text()
    rec = read_recording(out)
    assert rec.recovered is None
    done = len(rec.sweep_states)
    assert 0 < done < 625
    text = " ".join(summary.read_text().split())
    assert f"states done {done}" in text.replace("│", "").replace("  ", " ")


def test_play_progress_pipe_closed_stops_and_marks_the_run_incomplete(tmp_path):
    """`hsa play ... 2>&1 | head -1` with the run lines going to a file: the play stops
    (servos stopped), its recording is finished and says completed=false, stopped by
    SIGPIPE; exit 141."""
    out = tmp_path / "play.mcap"
    lines = tmp_path / "runs.txt"
    with lines.open("wb") as stdout:
        proc = _spawn(
            ["play", TRAJECTORY, "--rig", "sim", "--speed-rpm", "30", "-o", out],
            tmp_path,
            stdout=stdout,
        )
        code, line, _ = _finish(proc, proc.stderr)
    assert line.startswith(b"play composite"), line
    assert code == SIGPIPE_EXIT, lines.read_text()
    assert "partial (completed=false)" in lines.read_text()
    rec = read_recording(out)
    assert rec.recovered is None
    play = rec.metadata_records["hsa.play"]
    assert play["completed"] == "false" and play["stopped_by"] == "SIGPIPE"
    assert int(play["keyframes_completed"]) < 33
