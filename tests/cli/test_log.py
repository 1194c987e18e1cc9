"""`hsa log`: the logging loop with injected fakes, Ctrl-C, the CLI on the simulated rig."""

from __future__ import annotations

import json

import numpy as np
from typer.testing import CliRunner

from hsa_cli.cli.app import app
from hsa_cli.cli.log import run_log
from hsa_cli.clock import FastClock
from hsa_cli.mocap import BodyPose, MocapFrame, MocapStats
from hsa_cli.model import load_rig
from hsa_cli.recording import read_recording

runner = CliRunner()


class FakeMocap:
    """A MocapSource at ``rate_hz`` on a FastClock; skips frame numbers in ``lost``;
    raises KeyboardInterrupt once ``interrupt_after`` frames were handed out."""

    def __init__(self, clock, rate_hz=240.0, lost=(), interrupt_after=None):
        self.clock = clock
        self.dt = 1.0 / rate_hz
        self.t_next = clock.now() + self.dt
        self.n = 0
        self.lost = set(lost)
        self.interrupt_after = interrupt_after
        self.stats = MocapStats()
        self.given = 0

    def body_names(self):
        return ["base", "platform", "wand"]

    def poll(self, timeout_s=0.0):
        if self.interrupt_after is not None and self.given >= self.interrupt_after:
            raise KeyboardInterrupt
        if self.clock.now() < self.t_next:
            self.clock.advance_to(min(self.t_next, self.clock.now() + timeout_s))
        out = []
        while self.t_next <= self.clock.now():
            self.n += 1
            if self.n not in self.lost:
                out.append(
                    MocapFrame(
                        self.n,
                        self.n * self.dt,
                        self.t_next,
                        {
                            name: BodyPose(
                                name,
                                i,
                                (0.001 * self.n, 0.0, 0.1 * i),
                                (0.0, 0.0, 0.0, 1.0),
                                not (name == "wand" and self.n % 2),
                                1e-4 * i,
                            )
                            for i, name in enumerate(self.body_names(), start=1)
                        },
                    )
                )
            else:
                self.stats.dropped_frames += 1
            self.t_next += self.dt
        self.stats.frames += len(out)
        self.given += len(out)
        return out

    def close(self):
        pass


class FakeServos:
    def __init__(self, clock):
        self.clock = clock
        self.reads = 0

    def pulses_us(self):
        self.reads += 1
        return np.array([1500.0, 1510.0, 1520.0, 1530.0])

    def positions_deg(self):
        return np.array([10.0, 20.0, 30.0, self.clock.now() % 100])

    def is_moving(self):
        return False


def test_log_every_body_and_servos(tmp_path):
    clock = FastClock()
    src = FakeMocap(clock, lost={100, 101, 102})
    servos = FakeServos(clock)
    out = tmp_path / "log.mcap"
    res = run_log(
        out,
        src,
        clock,
        load_rig(),
        servos=servos,
        duration_s=2.0,
        servo_hz=60.0,
        live=False,
        source="fake",
    )
    assert res["stopped_by"] == "duration"
    rec = read_recording(out)
    assert rec.recovered is None
    assert rec.bodies() == ["base", "platform", "wand"]
    n = len(rec.pose("platform"))
    assert n == res["frames"]
    assert abs(n - (480 - 3)) <= 1  # 2 s at 240 Hz, 3 lost
    assert res["frame_gaps"] == 3 and res["source"]["dropped_frames"] == 3
    fn = rec.pose("base").frame_number
    assert 100 not in fn and 99 in fn and 103 in fn
    assert rec.pose("wand").tracking_valid.mean() < 0.6
    s = rec.servo_state
    assert abs(len(s) - 120) <= 1  # 60 Hz for 2 s
    np.testing.assert_allclose(np.diff(s.time_s), 1 / 60, atol=1e-6)
    np.testing.assert_allclose(s.pulse_us[0], [1500, 1510, 1520, 1530])
    assert rec.metadata["source"] == "fake"
    assert rec.metadata_records["hsa.log"]["frame_gaps"] == "3"
    assert res["bodies"]["wand"]["tracked_fraction"] < 0.6


def test_ctrl_c_finishes_the_file(tmp_path):
    clock = FastClock()
    src = FakeMocap(clock, interrupt_after=50)
    out = tmp_path / "int.mcap"
    res = run_log(out, src, clock, load_rig(), live=False)
    assert res["stopped_by"] == "interrupt"
    rec = read_recording(out)
    assert rec.recovered is None and len(rec.pose("base")) == 50
    assert rec.metadata_records["hsa.log"]["stopped_by"] == "interrupt"


def test_live_view_renders(tmp_path):
    clock = FastClock()
    res = run_log(
        tmp_path / "v.mcap",
        FakeMocap(clock),
        clock,
        load_rig(),
        servos=FakeServos(clock),
        duration_s=0.5,
        live=True,
    )
    assert res["frames"] >= 119


def test_cli_log_sim(tmp_path):
    out = tmp_path / "sim.mcap"
    res = runner.invoke(
        app,
        [
            "log",
            "--mocap",
            "sim",
            "--port",
            "sim",
            "--fast",
            "--duration",
            "1",
            "-o",
            str(out),
            "--json",
            "--seed",
            "3",
        ],
    )
    assert res.exit_code == 0, res.output
    r = json.loads(res.stdout)
    assert r["frames"] > 50 and r["servo_samples"] >= 50
    rec = read_recording(out)
    assert rec.metadata["simulated"] == "true" and rec.metadata["seed"] == "3"
    assert {"base", "platform"} <= set(rec.bodies())
    assert rec.rig_toml


def test_cli_log_rig_sim_is_one_twin_behind_mocap_and_servos(tmp_path):
    out = tmp_path / "rig.mcap"
    res = runner.invoke(
        app,
        [
            "log",
            "--rig",
            "sim",
            "--fast",
            "--duration",
            "1",
            "-o",
            str(out),
            "--json",
            "--seed",
            "3",
            "--no-tf",
        ],
    )
    assert res.exit_code == 0, res.output
    r = json.loads(res.stdout)
    assert r["frames"] > 50 and r["servo_samples"] >= 50
    rec = read_recording(out)
    assert rec.metadata["source"] == "rig=sim" and rec.metadata["seed"] == "3"
    assert rec.metadata["tf"] == "false" and not rec.has_topic("/tf")
    assert {"base", "platform"} <= set(rec.bodies()) and len(rec.servo_state) >= 50
    # the same twin and seed as --mocap sim --port sim: the same poses
    out2 = tmp_path / "both.mcap"
    res = runner.invoke(
        app,
        [
            "log",
            "--mocap",
            "sim",
            "--port",
            "sim",
            "--fast",
            "--duration",
            "1",
            "-o",
            str(out2),
            "--seed",
            "3",
        ],
    )
    assert res.exit_code == 0, res.output
    a, b = rec.pose("platform"), read_recording(out2).pose("platform")
    np.testing.assert_array_equal(a.position_m, b.position_m)


def test_cli_log_bad_input(tmp_path):
    cases = [
        (["-o", str(tmp_path / "a.mcap")], "--mocap: missing"),
        (
            ["--rig", "sim", "--mocap", "natnet://10.0.0.1", "-o", str(tmp_path / "a.mcap")],
            "no --mocap",
        ),
        (
            [
                "--port",
                "sim",
                "--fast",
                "--duration",
                "1",
                "--mocap",
                "natnet://10.0.0.1",
                "-o",
                str(tmp_path / "a.mcap"),
            ],
            "--fast runs the simulated clock",
        ),
        (["--mocap", "sim", "--fast", "-o", str(tmp_path / "a.mcap")], "--fast needs"),
        (["--mocap", "sim", "--duration", "-1", "-o", str(tmp_path / "a.mcap")], "--duration -1"),
        (
            ["--mocap", "vicon://x", "--duration", "1", "-o", str(tmp_path / "a.mcap")],
            "--mocap 'vicon://x'",
        ),
        (["--mocap", "sim", "--servo-hz", "10", "-o", str(tmp_path / "a.mcap")], "--servo-hz 10"),
    ]
    for args, match in cases:
        res = runner.invoke(app, ["log", *args])
        assert res.exit_code == 2, (args, res.output)
        assert match in res.stderr and len(res.stderr.strip().splitlines()) == 1
    (tmp_path / "f").write_text("a file")
    res = runner.invoke(
        app,
        [
            "log",
            "--mocap",
            "sim",
            "--fast",
            "--duration",
            "1",
            "-o",
            str(tmp_path / "f" / "x.mcap"),
        ],
    )
    assert res.exit_code == 2 and "is not a folder" in res.stderr


def test_cli_log_natnet_emulator(tmp_path):
    """The real NatNet client against the loopback emulator, through the command."""
    from hsa_cli.sim.natnet_server import NatNetServer

    def poses():
        return [
            BodyPose("base", 1, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0, 1.0)),
            BodyPose("platform", 2, (0.0, 0.0, 0.15), (0.0, 0.0, 0.0, 1.0), True, 2e-4),
            BodyPose("wand", 7, (0.3, 0.0, 0.0), (0.0, 0.0, 0.0, 1.0), False),
        ]

    out = tmp_path / "nn.mcap"
    with NatNetServer(
        poses, rate_hz=200.0, bodies=[(1, "base"), (2, "platform"), (7, "wand")]
    ) as server:
        res = runner.invoke(
            app, ["log", "--mocap", server.url, "--duration", "0.5", "-o", str(out), "--json"]
        )
    assert res.exit_code == 0, res.output
    r = json.loads(res.stdout)
    assert r["frames"] > 20
    assert r["receive_buffer_bytes"]["command"] > 0  # what the OS granted is reported
    rec = read_recording(out)
    assert rec.bodies() == ["base", "platform", "wand"]
    assert int(rec.metadata_records["hsa.log"]["receive_buffer_command_bytes"]) > 0
    assert not rec.pose("wand").tracking_valid.any()
    p = rec.pose("platform")
    np.testing.assert_allclose(p.position_m[:, 2], 0.15, atol=1e-6)
    assert np.all(np.diff(p.frame_number) >= 1) and np.isfinite(p.motive_time_s).all()
    assert rec.metadata["simulated"] == "false" and server.url in rec.metadata["source"]


def test_cli_log_no_server(tmp_path):
    import socket

    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]  # a port nobody answers on
    try:
        res = runner.invoke(
            app,
            [
                "log",
                "--mocap",
                f"natnet://127.0.0.1?mode=unicast&command_port={port}&local=127.0.0.1",
                "--duration",
                "1",
                "-o",
                str(tmp_path / "x.mcap"),
            ],
        )
    finally:
        s.close()
    assert res.exit_code == 1 and "no NatNet server answered" in res.stderr
    assert len(res.stderr.strip().splitlines()) == 1
    assert not (tmp_path / "x.mcap").exists()


# --------------------------------------------------------------------------- stop requests


def test_the_log_loop_uses_the_shared_stop_requests():
    """Issue 16 leftover: hsa log's stops are hsa_cli.run_stop's, with its policy: the first
    signal is only noted (the loop ends at its next step), a second one raises at once."""
    import os
    import signal
    import time

    import pytest

    from hsa_cli import run_stop
    from hsa_cli.recording import logger
    from hsa_cli.shutdown import Terminated

    assert logger.StopRequests is run_stop.StopRequests
    with logger.stop_requests() as stops:
        assert not stops.requested and logger.stopped_by(stops) == ""
        os.kill(os.getpid(), signal.SIGTERM)
        time.sleep(0.01)
        assert stops.requested and logger.stopped_by(stops) == "SIGTERM"
        with pytest.raises(Terminated):
            os.kill(os.getpid(), signal.SIGTERM)
            time.sleep(5)  # the handler raises long before this ends
    with logger.stop_requests() as stops:
        os.kill(os.getpid(), signal.SIGINT)
        time.sleep(0.01)
        assert logger.stopped_by(stops) == "interrupt"


def test_a_signal_while_the_file_is_finished_waits_for_it(tmp_path, monkeypatch):
    """Ctrl-C stops the run; a second Ctrl-C while the file is being finished neither cuts
    the file short nor raises: the file is whole and the run says how it stopped."""
    import os
    import signal

    from hsa_cli.recording.writer import RecordingWriter

    real_close = RecordingWriter.close

    def close(self):
        os.kill(os.getpid(), signal.SIGINT)  # the second Ctrl-C, in the middle of finishing
        real_close(self)

    monkeypatch.setattr(RecordingWriter, "close", close)

    class Interrupting(FakeMocap):
        def poll(self, timeout_s=0.0):
            out = super().poll(timeout_s)
            if self.given >= 40 and not getattr(self, "sent", False):
                self.sent = True
                os.kill(os.getpid(), signal.SIGINT)  # the first Ctrl-C
            return out

    clock = FastClock()
    out = tmp_path / "twice.mcap"
    res = run_log(out, Interrupting(clock), clock, load_rig(), duration_s=10.0, live=False)
    assert res["stopped_by"] == "interrupt"
    rec = read_recording(out)
    assert rec.recovered is None and 40 <= len(rec.pose("base")) < 100
    assert rec.metadata_records["hsa.log"]["stopped_by"] == "interrupt"
