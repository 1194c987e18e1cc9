"""``hsa sim serve``: the real drivers run unchanged against the served twin."""

from __future__ import annotations

import json
import time

import pytest
from typer.testing import CliRunner

from hsa_cli.cli.app import app
from hsa_cli.cli.sim import ServeSession
from hsa_cli.clock import RealClock
from hsa_cli.hardware.natnet import NatNetClient
from hsa_cli.hardware.servos import open_servos
from hsa_cli.model import load_rig
from hsa_cli.sim.config import load_sim_config

runner = CliRunner()


def test_real_drivers_against_a_serve_session():
    rig = load_rig()
    with ServeSession(rig, load_sim_config()) as session:
        assert session.port.startswith("/dev/")
        servos = open_servos(session.port, rig, RealClock())  # the pty, like a USB device
        try:
            servos.move([40.0, 0.0, 0.0, 0.0])
            deadline = time.monotonic() + 3.0
            while session.sim.true_shaft_angle_deg(rig.servo("A").channel) < 35.0:
                assert time.monotonic() < deadline, "the served twin's servo never moved"
                time.sleep(0.02)
        finally:
            servos.close()
        client = NatNetClient.from_url(session.mocap_url)
        try:
            frames = []
            deadline = time.monotonic() + 3.0
            while len(frames) < 20 and time.monotonic() < deadline:
                frames += client.poll(0.2)
        finally:
            client.close()
        assert len(frames) >= 20
        assert set(frames[-1].bodies) == {rig.base_body, rig.platform_body}
        numbers = [f.frame_number for f in frames]
        assert numbers == sorted(numbers)


def test_serve_prints_port_and_mocap_json():
    result = runner.invoke(
        app,
        ["sim", "serve", "--duration", "0.2", "--json", "--natnet-version", "3.1", "--seed", "5"],
    )
    assert result.exit_code == 0, result.output
    info = json.loads(result.stdout)
    assert info["port"].startswith("/dev/") and info["mocap"].startswith("natnet://127.0.0.1")
    assert info["natnet_version"] == "3.1" and info["seed"] == 5


def test_serve_motive_frames_print_offsets():
    result = runner.invoke(app, ["sim", "serve", "--duration", "0.1", "--frames", "motive"])
    assert result.exit_code == 0, result.output
    assert "--port /dev/" in result.stdout and "--mocap 'natnet://" in result.stdout
    assert "[mocap.platform_offset]\nposition_mm = [" in result.stdout


@pytest.mark.parametrize(
    "args, match",
    [
        (["--natnet-version", "2.9"], "--natnet-version 2.9: expected one of"),
        (["--natnet-version", "four"], "expected MAJOR.MINOR"),
        (["--host", "10.1.2.3"], "expected a loopback address"),
        (["--frames", "sideways"], "--frames 'sideways'"),
        (["--sim-config", "/nonexistent/sim.toml"], "no such file"),
    ],
)
def test_serve_bad_input_exits_2(args, match):
    result = runner.invoke(app, ["sim", "serve", "--duration", "0", *args])
    assert result.exit_code == 2
    assert match in result.output
    assert "Traceback" not in result.output


def test_a_failed_serving_thread_is_one_line_not_a_traceback():
    from types import SimpleNamespace

    import serial

    from hsa_cli.cli.sim import _serve_until
    from hsa_cli.errors import HardwareError

    session = SimpleNamespace(
        sim=SimpleNamespace(error=None),
        bridge=SimpleNamespace(error=serial.SerialException("device gone")),
    )
    with pytest.raises(HardwareError, match="pseudo-terminal Maestro stopped .*device gone"):
        _serve_until(session, 1.0)


def test_close_stops_the_server_and_the_bridge_then_the_rig():
    rig = load_rig()
    session = ServeSession(rig, load_sim_config())
    server, bridge = session.server, session.bridge
    assert server is not None and bridge is not None and server._threads
    session.close()
    assert server._threads == [] and server._cmd_sock is None  # NatNetServer.stop()
    assert bridge._stop.is_set()  # PtyBridge.close()
    assert session.sim._closed
    session.close()  # twice: nothing left to stop, no error
