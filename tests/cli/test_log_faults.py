"""`hsa log` when things go wrong: the stream or the Maestro disappears, stop signals, a
full disk, the output policy and progress on a non-terminal (issues "Trustworthy long
runs", "Safe under faults")."""

from __future__ import annotations

import errno
import json
import os
import re
import signal
import subprocess
import sys
import threading
import time

import numpy as np
import pytest
from typer.testing import CliRunner

from hsa_cli.cli import log as log_cli
from hsa_cli.cli.app import app
from hsa_cli.cli.log import run_log
from hsa_cli.clock import FastClock
from hsa_cli.errors import HardwareError, HsaError, MocapError
from hsa_cli.mocap import BodyPose, MocapFrame, MocapStats
from hsa_cli.model import load_rig
from hsa_cli.recording import read_recording
from hsa_cli.recording.logger import log_session

runner = CliRunner()


class FakeMocap:
    """Frames at ``rate_hz`` on a FastClock until ``stop_after`` frames, then silence;
    ``on_frame(n)`` is called for every frame handed out."""

    def __init__(self, clock, rate_hz=100.0, stop_after=None, on_frame=None):
        self.clock = clock
        self.dt = 1.0 / rate_hz
        self.t_next = clock.now() + self.dt
        self.n = 0
        self.stop_after = stop_after
        self.on_frame = on_frame
        self.stats = MocapStats()

    def body_names(self):
        return ["base", "platform"]

    def poll(self, timeout_s=0.0):
        if self.stop_after is not None and self.n >= self.stop_after:
            self.clock.advance_to(self.clock.now() + timeout_s)  # silence
            return []
        if self.clock.now() < self.t_next:
            self.clock.advance_to(min(self.t_next, self.clock.now() + timeout_s))
        out = []
        while self.t_next <= self.clock.now():
            self.n += 1
            out.append(
                MocapFrame(
                    self.n,
                    self.n * self.dt,
                    self.t_next,
                    {
                        name: BodyPose(name, i, (0.0, 0.0, 0.1 * i), (0.0, 0.0, 0.0, 1.0))
                        for i, name in enumerate(self.body_names(), start=1)
                    },
                )
            )
            self.t_next += self.dt
            if self.on_frame is not None:
                self.on_frame(self.n)
        self.stats.frames += len(out)
        return out

    def close(self):
        pass


class FakeServos:
    """Reads fail for the polls whose index is in ``fail``; records stop() calls."""

    def __init__(self, fail=()):
        self.fail = set(fail)
        self.reads = 0
        self.stops: list[str] = []

    def pulses_us(self):
        self.reads += 1
        if self.reads in self.fail:
            raise HardwareError("Maestro Get Position: port 'hsasim://x' failed (gone)")
        return np.array([1500.0, 1500.0, 1500.0, 1500.0])

    def positions_deg(self):
        return np.zeros(4)

    def is_moving(self):
        return False

    def stop(self, mode="hold"):
        self.stops.append(mode)


# --------------------------------------------------------------------------- the stream


def test_stream_lost_ends_the_run_with_a_finished_file(tmp_path):
    clock = FastClock()
    out = tmp_path / "lost.mcap"
    servos = FakeServos()
    with pytest.raises(MocapError) as info:
        run_log(
            out,
            FakeMocap(clock, stop_after=150),
            clock,
            load_rig(),
            servos=servos,
            live=False,
            stream_timeout_s=2.0,
        )
    msg = str(info.value)
    assert "stream lost: no frame for 2.0 s" in msg and "after 150 frames" in msg
    assert "\n" not in msg
    rec = read_recording(out)
    assert rec.recovered is None and len(rec.pose("base")) == 150
    meta = rec.metadata_records["hsa.log"]
    assert meta["stopped_by"] == "mocap lost" and "stream lost" in meta["error"]
    assert servos.stops == ["hold"] and meta["servos_stopped"] == "hold"


def test_no_stream_timeout_before_frames_flow_and_when_disabled():
    clock = FastClock()
    st = log_session(
        _NullWriter(), FakeMocap(clock, stop_after=0), clock, duration_s=10.0, stream_timeout_s=1.0
    )
    assert st.stopped_by == "duration" and st.error is None  # never flowed: not "lost"
    clock = FastClock()
    st = log_session(
        _NullWriter(), FakeMocap(clock, stop_after=10), clock, duration_s=10.0, stream_timeout_s=0
    )
    assert st.stopped_by == "duration" and st.frames == 10


class _NullWriter:
    path = "null.mcap"

    def write_mocap_frame(self, f):
        pass

    def write_servo_state(self, *a):
        pass


def test_cli_natnet_server_stopped_mid_run_exits_1_with_the_file_finished(tmp_path):
    from hsa_cli.sim.natnet_server import NatNetServer

    def poses():
        return [
            BodyPose("base", 1, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0, 1.0)),
            BodyPose("platform", 2, (0.0, 0.0, 0.15), (0.0, 0.0, 0.0, 1.0)),
        ]

    out = tmp_path / "gone.mcap"
    server = NatNetServer(poses, rate_hz=200.0, bodies=[(1, "base"), (2, "platform")]).start()

    def stop_when_streaming():
        _wait_for(lambda: server.clients)  # hsa log connected
        n0 = server.frames_sent
        _wait_for(lambda: server.frames_sent > n0 + 60)
        server.stop()

    stopper = threading.Thread(target=stop_when_streaming, daemon=True)
    stopper.start()
    try:
        res = runner.invoke(
            app,
            [
                "log",
                "--mocap",
                server.url,
                "--stream-timeout",
                "0.5",
                "--duration",
                "30",
                "-o",
                str(out),
                "-q",
            ],
        )
    finally:
        stopper.join()
        server.stop()
    assert res.exit_code == 1, res.output
    err = res.stderr.strip().splitlines()
    assert len(err) == 1 and "motion capture stream lost" in err[0]
    rec = read_recording(out)
    assert rec.recovered is None and len(rec.pose("platform")) > 20
    assert rec.metadata_records["hsa.log"]["stopped_by"] == "mocap lost"


def _wait_for(pred, timeout_s=10.0):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline and not pred():
        time.sleep(0.01)


# --------------------------------------------------------------------------- the Maestro


def test_a_failed_servo_read_is_retried_three_in_a_row_end_the_run(tmp_path):
    clock = FastClock()
    notices: list[str] = []
    st = log_session(
        _NullWriter(),
        FakeMocap(clock),
        clock,
        servos=FakeServos(fail={5}),
        duration_s=1.0,
        on_notice=notices.append,
    )
    assert st.stopped_by == "duration" and st.servo_errors == 1 and len(notices) == 1
    clock = FastClock()
    st = log_session(
        _NullWriter(), FakeMocap(clock), clock, servos=FakeServos(fail={5, 6, 7}), duration_s=1.0
    )
    assert st.stopped_by == "servos lost" and isinstance(st.error, HardwareError)
    assert "3 servo reads in a row failed" in str(st.error)


def test_cli_maestro_port_fails_mid_run_exits_1_with_the_file_finished(tmp_path, monkeypatch):
    opened = {}
    real_open = log_cli._open

    def open_then_fail_later(*args, **kwargs):
        handle = real_open(*args, **kwargs)
        t_fail = handle.clock.now() + 0.5
        emulator = handle.emulator

        def vanish_at(_t_from, t_to):
            if t_to >= t_fail and not emulator.vanished:
                emulator.vanish()

        handle.clock.on_advance(vanish_at)
        opened["handle"] = handle
        return handle

    monkeypatch.setattr(log_cli, "_open", open_then_fail_later)
    out = tmp_path / "maestro.mcap"
    res = runner.invoke(
        app, ["log", "--rig", "sim", "--fast", "--duration", "5", "-o", str(out), "-q"]
    )
    assert res.exit_code == 1, res.output
    err = res.stderr.strip().splitlines()
    assert len(err) == 1 and "Maestro lost" in err[0], err
    rec = read_recording(out)
    assert rec.recovered is None
    assert 10 < len(rec.servo_state) <= 30  # 50 Hz for ~0.5 s, then nothing
    assert rec.metadata_records["hsa.log"]["stopped_by"] == "servos lost"


# --------------------------------------------------------------------------- signals


@pytest.mark.parametrize(("sig", "name"), [(signal.SIGHUP, "SIGHUP"), (signal.SIGINT, "interrupt")])
def test_a_signal_mid_write_stops_the_servos_and_finishes_the_file(tmp_path, sig, name):
    from hsa_cli.shutdown import stop_signals

    clock = FastClock()
    servos = FakeServos()
    src = FakeMocap(clock, on_frame=lambda n: n == 40 and os.kill(os.getpid(), sig))
    out = tmp_path / "sig.mcap"
    with stop_signals():  # as the CLI runs every command
        res = run_log(out, src, clock, load_rig(), servos=servos, duration_s=10.0, live=False)
    assert res["stopped_by"] == name
    assert servos.stops == ["hold"] and res["servos_stopped"] == "hold"
    rec = read_recording(out)
    assert rec.recovered is None and 40 <= len(rec.pose("base")) < 100
    assert rec.metadata_records["hsa.log"]["stopped_by"] == name


def test_sigterm_to_hsa_log_port_stops_servos_and_finishes_the_file(tmp_path):
    out = tmp_path / "term.mcap"
    proc = subprocess.Popen(
        [sys.executable, "-m", "hsa_cli", "log", "--rig", "sim", "-o", str(out)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    lines: list[str] = []
    reader = threading.Thread(target=lambda: lines.extend(proc.stderr), daemon=True)
    reader.start()
    try:
        # logging has started: the first progress line (or, failing that, the file)
        _wait_for(lambda: any(x.startswith("hsa log:") for x in lines), timeout_s=30.0)
        _wait_for(lambda: out.exists() and out.stat().st_size > 0, timeout_s=5.0)
        time.sleep(0.2)
        proc.send_signal(signal.SIGTERM)
        proc.wait(timeout=30)
        stdout = proc.stdout.read()
    finally:
        if proc.poll() is None:
            proc.kill()
    reader.join(timeout=5)
    stderr = "".join(lines)
    assert proc.returncode == 128 + signal.SIGTERM, stderr
    assert "stopped by SIGTERM" in stderr and "Traceback" not in stderr
    assert stdout.startswith(f"wrote {out}") and "(SIGTERM)" in stdout
    rec = read_recording(out)
    assert rec.recovered is None and len(rec.pose("platform")) > 0
    meta = rec.metadata_records["hsa.log"]
    assert meta["stopped_by"] == "SIGTERM" and meta["servos_stopped"] == "hold"


# --------------------------------------------------------------------------- disk full


def test_disk_full_stops_servos_finishes_file_exits_1(tmp_path, monkeypatch):
    from hsa_cli.recording import RecordingWriter

    real = RecordingWriter.write_mocap_frame
    written = {"n": 0}

    def write_until_full(self, frame):
        if written["n"] >= 60:
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        written["n"] += 1
        real(self, frame)

    monkeypatch.setattr(RecordingWriter, "write_mocap_frame", write_until_full)
    out = tmp_path / "full.mcap"
    res = runner.invoke(
        app, ["log", "--rig", "sim", "--fast", "--duration", "5", "-o", str(out), "--json"]
    )
    assert res.exit_code == 1, res.output
    err = res.stderr.strip().splitlines()[-1]
    assert err.startswith("error: ") and "No space left on device" in err
    assert "stopped after 60 frames" in err
    assert res.stdout == ""
    rec = read_recording(out)
    assert rec.recovered is None and len(rec.pose("base")) == 60
    meta = rec.metadata_records["hsa.log"]
    assert meta["stopped_by"] == "write error" and meta["servos_stopped"] == "hold"


def test_write_error_in_the_loop_is_a_run_failure():
    class Full(_NullWriter):
        def write_mocap_frame(self, f):
            raise OSError(errno.ENOSPC, "No space left on device")

    clock = FastClock()
    st = log_session(Full(), FakeMocap(clock), clock, duration_s=1.0)
    assert st.stopped_by == "write error"
    assert type(st.error) is HsaError and st.error.exit_code == 1


# --------------------------------------------------------------------------- output policy


def _sim_args(out, *extra):
    return ["log", "--rig", "sim", "--fast", "--duration", "0.5", "-o", str(out), *extra]


def test_existing_output_is_refused_without_force(tmp_path):
    out = tmp_path / "x.mcap"
    out.write_bytes(b"precious")
    res = runner.invoke(app, _sim_args(out))
    assert res.exit_code == 2 and "exists (use --force to replace it)" in res.stderr
    assert out.read_bytes() == b"precious"
    res = runner.invoke(app, _sim_args(out, "--force", "-q"))
    assert res.exit_code == 0, res.output
    assert read_recording(out).recovered is None


def test_missing_output_folder_is_named(tmp_path):
    res = runner.invoke(app, _sim_args(tmp_path / "nope" / "x.mcap"))
    assert res.exit_code == 2
    assert f"folder {tmp_path / 'nope'} does not exist" in res.stderr
    assert not (tmp_path / "nope").exists()


def test_servo_hz_and_short_port_option(tmp_path):
    out = tmp_path / "hz.mcap"
    res = runner.invoke(
        app,
        [
            "log",
            "--mocap",
            "sim",
            "-p",
            "sim",
            "--fast",
            "--duration",
            "1",
            "--servo-hz",
            "100",
            "-o",
            str(out),
            "--json",
        ],
    )
    assert res.exit_code == 0, res.output
    assert json.loads(res.stdout)["servo_samples"] >= 99
    res = runner.invoke(
        app,
        [
            "log",
            "--rig",
            "sim",
            "--fast",
            "--duration",
            "1",
            "--servo-rate",
            "100",
            "-o",
            str(tmp_path / "old.mcap"),
        ],
    )
    assert res.exit_code == 2 and "--servo-rate" in res.stderr  # no alias kept


def test_progress_is_whole_lines_when_stderr_is_not_a_terminal(tmp_path):
    res = runner.invoke(app, _sim_args(tmp_path / "p.mcap") + ["--duration", "12"])
    assert res.exit_code == 0, res.output
    lines = res.stderr.splitlines()
    assert len(lines) >= 3  # t=0, every 5 s, and the final line
    assert all(line.startswith("hsa log: ") for line in lines), lines
    assert all("\r" not in line and "\x1b" not in line for line in lines)
    assert re.search(r"dropped \d+, kernel drops \d+", lines[-1])
    assert re.search(r"dropped \d+ frames \(kernel \d+\)", res.stdout)  # and the summary
    quiet = runner.invoke(app, _sim_args(tmp_path / "q.mcap", "-q"))
    assert quiet.exit_code == 0 and quiet.stderr == ""


def test_the_writers_own_write_error_ends_the_run_with_the_status_kept():
    class WriteFailed(HsaError):  # as RecordingWriteError: a failure of the run, exit 1
        pass

    class Full(_NullWriter):
        def write_mocap_frame(self, f):
            raise WriteFailed("x.mcap: cannot write the recording (File too large)")

    clock = FastClock()
    st = log_session(Full(), FakeMocap(clock), clock, duration_s=1.0)
    assert st.stopped_by == "write error" and isinstance(st.error, WriteFailed)
    assert "File too large" in str(st.error)
