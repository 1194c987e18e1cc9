"""open_rig: back-ends chosen by --port/--mocap/--rig, with clear errors for bad combos."""

from __future__ import annotations

import pytest

from hsa_cli.backends import open_rig
from hsa_cli.clock import FastClock, RealClock
from hsa_cli.errors import InputError
from hsa_cli.hardware.natnet import NatNetClient, parse_natnet_url
from hsa_cli.hardware.servos import ServoArray
from hsa_cli.model import load_rig
from hsa_cli.protocols import (
    DescribedMocapSource,
    EmulatedDevice,
    NetworkMocapSource,
    ServoPort,
)
from hsa_cli.sim.config import load_sim_config
from hsa_cli.sim.rig import SimRig


@pytest.fixture()
def rig():
    return load_rig()


def test_rig_sim_is_one_twin_behind_both(rig):
    with open_rig(rig_flag="sim", rig=rig) as h:
        assert isinstance(h.clock, FastClock)
        assert isinstance(h.sim, SimRig) and isinstance(h.servos, ServoArray)
        assert h.mocap is h.sim.mocap and h.simulated
        before = h.sim.ground_truth()["lengths_mm"][0]
        h.servos.move([150.0, 0.0, 0.0, 0.0])
        h.servos.wait_until_still()
        h.clock.sleep(2.0)
        assert h.sim.ground_truth()["lengths_mm"][0] > before + 10  # same twin
        assert h.mocap.poll(0.1)
    assert h.sim._closed


def test_port_and_mocap_sim_together_is_the_same_as_rig_sim(rig):
    with open_rig(port="sim", mocap="sim", rig=rig) as h:
        assert h.sim is not None and h.mocap is h.sim.mocap
        assert h.servos.maestro.url == h.sim.port_url


def test_port_sim_alone_is_an_emulator_only(rig):
    with open_rig(port="sim", rig=rig, need_mocap=False) as h:
        assert h.sim is None and h.mocap is None and h.emulator is not None
        h.servos.move([10.0, 10.0, 10.0, 10.0])
        h.servos.wait_until_still()
        assert h.servos.positions_deg() == pytest.approx([10.0] * 4, abs=0.5)


def test_mocap_sim_alone(rig):
    with open_rig(mocap="sim", rig=rig, need_servos=False) as h:
        assert h.servos is None and h.sim is not None
        assert h.mocap.poll(0.1)
        # no servos, so no emulator behind them (the simulated rig's own is h.sim.emulator)
        assert h.emulator is None and h.simulated


def test_the_handle_holds_what_the_protocols_say(rig):
    """The typed boundary: what open_rig hands a command satisfies the Protocols its
    attributes are typed with (hsa_cli.protocols), on every back-end kind."""
    with open_rig(rig_flag="sim", rig=rig) as h:
        assert isinstance(h.servos, ServoPort) and isinstance(h.mocap, DescribedMocapSource)
        assert isinstance(h.emulator, EmulatedDevice) and h.emulator is h.sim.emulator
        assert h.servos.emulator is None  # the rig's emulator is behind the hsasim:// URL
        assert not isinstance(h.mocap, NetworkMocapSource)  # no sockets, nothing to report
    with open_rig(port="sim", rig=rig, need_mocap=False) as h:
        assert isinstance(h.emulator, EmulatedDevice) and h.emulator is h.servos.emulator
    client = NatNetClient(parse_natnet_url("natnet://127.0.0.1"))  # not connected
    assert isinstance(client, NetworkMocapSource)
    assert client.warnings == [] and client.rcvbuf_granted == {}


def test_seed_and_config_reach_the_twin(rig, tmp_path):
    with open_rig(rig_flag="sim", rig=rig, seed=7) as h:
        assert h.sim.config.seed == 7
    cfg = load_sim_config().replace(mocap_rate_hz=60.0)
    with open_rig(rig_flag="sim", rig=rig, sim_config=cfg, frames="motive") as h:
        assert h.sim.config.mocap_rate_hz == 60.0 and h.sim.config.frames == "motive"


def test_real_time_option(rig):
    with open_rig(rig_flag="sim", rig=rig, real_time=True) as h:
        assert isinstance(h.clock, RealClock)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(rig_flag="sim", port="/dev/ttyACM0"), r"--rig sim .* no --port /dev/ttyACM0"),
        (dict(rig_flag="sim", mocap="natnet://10.0.0.2"), r"no --mocap natnet://10.0.0.2"),
        (dict(rig_flag="hardware"), r"--rig 'hardware': expected 'sim'"),
        (dict(mocap="sim"), r"drives the servos: expected --port"),
        (dict(port="sim"), r"needs motion capture: expected --mocap"),
        (dict(port="sim", mocap="udp://x"), r"--mocap 'udp://x': expected natnet://"),
        (dict(port="sim", mocap="sim", seed=-1), r"--seed -1"),
    ],
)
def test_bad_combinations_are_input_errors(rig, kwargs, match):
    with pytest.raises(InputError, match=match):
        open_rig(rig=rig, **kwargs)


def test_hardware_refuses_the_fast_clock(rig):
    with pytest.raises(InputError, match="fast clock"):
        open_rig(port="/dev/ttyACM9", rig=rig, need_mocap=False, clock=FastClock())


def test_hardware_imports_no_simulator():
    """Layers: hardware/ names no hsa_cli.sim module, not even lazily inside a function (the
    `sim` servo back-end comes from backends.SERVO_PORTS)."""
    import ast
    from pathlib import Path

    import hsa_cli.hardware

    offenders = []
    for path in Path(hsa_cli.hardware.__file__).parent.glob("*.py"):
        for node in ast.walk(ast.parse(path.read_text())):
            names = (
                [a.name for a in node.names]
                if isinstance(node, ast.Import)
                else [node.module or ""]
                if isinstance(node, ast.ImportFrom)
                else []
            )
            offenders += [f"{path.name}: {n}" for n in names if n.startswith("hsa_cli.sim")]
    assert offenders == []


def test_backend_table_by_name_and_scheme(monkeypatch):
    from hsa_cli import backends

    monkeypatch.setitem(backends.SERVO_PORTS, "fake", "hsa_cli.sim.serial_sim:open_emulated_port")
    monkeypatch.setitem(backends.MOCAP_SOURCES, "fakemocap://", lambda url, clock: ("src", url))
    rig = load_rig()
    with open_rig(port="fake", rig=rig, need_mocap=False) as h:
        assert h.emulator is not None and h.servos.emulator is h.emulator
    with open_rig(mocap="fakemocap://x", rig=rig, need_servos=False) as h:
        pass
    assert backends.servo_port_opener("/dev/ttyACM0") is None
    assert backends.servo_port_opener("sim://x") is None  # "sim" is a name, not a scheme
    assert backends.mocap_source_opener("natnet") is None  # a scheme needs its "://"
    with pytest.raises(ValueError, match="kind"):
        backends.register_backend("lidar", "x", "m:f")
    with pytest.raises(InputError, match="natnet://"):
        open_rig(mocap="fakemocap:/x", rig=rig, need_servos=False)
