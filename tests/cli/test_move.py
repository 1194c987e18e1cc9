"""``hsa move`` end to end: in-process sim and a real pseudo-terminal to the emulator."""

from __future__ import annotations

import json

import pytest
from typer.testing import CliRunner

from hsa_cli.cli.app import app
from hsa_cli.clock import RealClock
from hsa_cli.hardware import maestro as m
from hsa_cli.sim.maestro_emulator import MaestroEmulator
from hsa_cli.sim.serial_sim import PtyBridge

runner = CliRunner()


def test_move_sim_prints_pulses():
    result = runner.invoke(app, ["move", "10", "20", "30", "40", "--port", "sim"])
    assert result.exit_code == 0, result.output
    assert "1448.75" in result.output and "1532.00" in result.output
    assert "no errors" in result.output


def test_move_rig_sim_reports_where_the_twin_went():
    result = runner.invoke(app, ["move", "30", "60", "0", "0", "--rig", "sim", "--json"])
    assert result.exit_code == 0, result.output
    out = json.loads(result.stdout)
    plat = out["sim_platform"]
    # A and B (the +x side: azimuths 45 and -45 deg) extend: the platform tilts towards -x
    assert plat["lengths_mm"][0] > plat["lengths_mm"][2]
    assert plat["lengths_mm"][1] > plat["lengths_mm"][3]
    assert plat["position_mm"][0] < -3
    assert plat["true_theta_deg"] == pytest.approx([30, 60, 0, 0], abs=3)  # uncalibrated
    result = runner.invoke(app, ["move", "30", "60", "0", "0", "--rig", "sim"])
    assert result.exit_code == 0 and "simulated platform after" in result.output


@pytest.mark.parametrize(
    "args,needle",
    [
        ([], "expected --port PORT"),
        (["--rig", "sim", "--port", "/dev/ttyACM0"], "no --port"),
        (["--rig", "bench"], "expected 'sim'"),
    ],
)
def test_move_needs_one_backend(args, needle):
    result = runner.invoke(app, ["move", "1", "1", "1", "1", *args])
    assert result.exit_code == 2 and needle in result.output


def test_move_over_pty_sends_exact_frame():
    emu = MaestroEmulator(RealClock())
    with PtyBridge(emu) as bridge:
        result = runner.invoke(
            app, ["move", "0", "90", "45", "180", "--port", bridge.port, "--json"]
        )
        assert result.exit_code == 0, result.output
        data = json.loads(result.stdout)
        assert data["pulse_us"] == [1442.5, 1500.0, 1471.25, 1442.5]
        assert data["link"]["retries"] == 0 and data["link"]["exchanges_ok"] >= 1
        assert [emu.target_us(c) for c in range(4)] == data["pulse_us"]
    # The motion went out as one Set Multiple Targets packet, byte for byte.
    expect = m.set_multiple_targets_frame(0, data["pulse_us"])
    assert expect in bytes(emu.rx_log)


def test_move_over_pty_with_wait_and_speed():
    emu = MaestroEmulator(RealClock())
    with PtyBridge(emu) as bridge:
        rpm = 200 * 25.0 / 0.64 / 6.0  # exactly 200 Maestro units: a fast, real-time move
        result = runner.invoke(app, ["move", "0", "0", "0", "0", "--port", bridge.port])
        assert result.exit_code == 0, result.output
        result = runner.invoke(
            app,
            [
                "move",
                "30",
                "30",
                "30",
                "30",
                "--port",
                bridge.port,
                "--speed-rpm",
                str(rpm),
                "--wait",
            ],
        )
        assert result.exit_code == 0, result.output
        assert "Maestro speed limit" in result.output
        assert emu.speed_units(0) == 200
        assert not emu.moving


def test_move_over_pty_pololu_protocol_with_crc(tmp_path):
    from hsa_cli.model import builtin_text

    cfg = tmp_path / "rig.toml"
    cfg.write_text(
        builtin_text("rig.toml")
        .replace('protocol = "compact"', 'protocol = "pololu"')
        .replace("crc = false", "crc = true")
        .replace("device_number = 12", "device_number = 7")
    )
    emu = MaestroEmulator(RealClock(), device_number=7, crc=True)
    with PtyBridge(emu) as bridge:
        result = runner.invoke(
            app, ["move", "90", "90", "90", "90", "--port", bridge.port, "--config", str(cfg)]
        )
        assert result.exit_code == 0, result.output
        assert emu.target_us(0) == 1500.0
    body = bytes.fromhex("AA 07 1F 04 00") + b"".join(
        m.split_14bit(m.quarter_us_from_us(p)) for p in (1500.0, 1500.0, 1500.0, 1500.0)
    )
    assert body + bytes((m.crc7(body),)) in bytes(emu.rx_log)


def test_move_refused_outside_range_sends_nothing():
    emu = MaestroEmulator(RealClock())
    with PtyBridge(emu) as bridge:
        result = runner.invoke(app, ["move", "0", "0", "0", "190", "--port", bridge.port])
        assert result.exit_code == 2
        assert "servo D: 190.0 deg is outside" in result.output
        assert bytes(emu.rx_log) == b""


@pytest.mark.parametrize(
    "fault,needle,code",
    [
        ("errors", "serial protocol error (bit 4)", 1),
        ("drop", "Maestro reports no errors", 0),  # one lost reply: retried, outputs in place
    ],
)
def test_move_maestro_faults_exit_nonzero(fault, needle, code):
    emu = MaestroEmulator(RealClock())
    if fault == "errors":
        emu.process(b"\x05")  # a stray byte earlier: protocol error latched
    else:
        emu.drop_replies(1)
    with PtyBridge(emu) as bridge:
        result = runner.invoke(app, ["move", "10", "10", "10", "10", "--port", bridge.port])
    assert result.exit_code == code
    assert needle in result.output
    if fault == "drop":
        assert "the serial line needed 1 retries (1 timeouts" in result.output


def test_move_bad_port():
    result = runner.invoke(app, ["move", "1", "1", "1", "1", "--port", "/dev/no-such-tty"])
    assert result.exit_code == 1
    assert "cannot open Maestro port" in result.output


# -- every exit stops motion: a real signal to a real `hsa move` process ---------------------


def _hsa(*args, **kw):
    import subprocess
    import sys

    return subprocess.Popen(
        [sys.executable, "-m", "hsa_cli", *args],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        **kw,
    )


def _wait_for(cond, what, proc, limit_s=60.0):
    """Poll ``cond`` (a real process runs on the wall clock); fail naming ``what``."""
    import time

    deadline = time.monotonic() + limit_s
    while not cond():
        if proc.poll() is not None:
            raise AssertionError(f"hsa ended before {what}: {proc.communicate()}")
        if time.monotonic() > deadline:
            proc.kill()
            raise AssertionError(f"no {what} within {limit_s} s: {proc.communicate()}")
        time.sleep(0.01)


def _start_at_zero(emu):
    from hsa_cli.model import load_rig

    rig = load_rig(None)
    zero = [s.pulse_from_theta(0.0) for s in rig.servos]
    emu.process(m.set_multiple_targets_frame(0, [round(float(p) * 4) / 4 for p in zero]))
    return rig


@pytest.mark.parametrize(
    "sig,how,on_interrupt",
    [
        ("SIGTERM", "maestro", "hold"),
        ("SIGHUP", "maestro", "hold"),
        ("SIGTERM", "host", "hold"),
        ("SIGTERM", "maestro", "home"),
    ],
)
def test_signal_mid_move_stops_the_servos_before_the_process_ends(tmp_path, sig, how, on_interrupt):
    """`hsa move ... --wait` killed with SIGTERM/SIGHUP mid-move: the emulator behind the
    pseudo-terminal sees the stop (targets := outputs, or Go Home) before the process ends,
    and the servos stop short of the target instead of driving on to it."""
    import signal

    from hsa_cli.model import builtin_text

    cfg = tmp_path / "rig.toml"
    cfg.write_text(
        builtin_text("rig.toml").replace(
            'on_interrupt = "hold"', f'on_interrupt = "{on_interrupt}"'
        )
    )
    emu = MaestroEmulator(RealClock())
    rig = _start_at_zero(emu)
    final = [round(float(s.pulse_from_theta(180.0)) * 4) / 4 for s in rig.servos]
    # 1 Maestro speed unit (6.5 RPM: 180 deg in 4.6 s), or 3 RPM host-stepped (10 s).
    rpm = 25.0 / 0.64 / 6.0 if how == "maestro" else 3.0
    with PtyBridge(emu) as bridge:
        proc = _hsa(
            "move",
            "180",
            "180",
            "180",
            "180",
            "--port",
            bridge.port,
            "--config",
            str(cfg),
            "--speed-rpm",
            str(rpm),
            "--wait",
        )
        n0 = len(emu.pulse_log)
        _wait_for(
            lambda: (
                len(emu.pulse_log) > n0 + (0 if how == "maestro" else 10) and emu.moving
                if how == "maestro"
                else len(emu.pulse_log) > n0 + 40
            ),
            "motion",
            proc,
        )
        n_cmds = len(emu.commands)
        proc.send_signal(getattr(signal, sig))
        out, err = proc.communicate(timeout=60)
        assert proc.returncode == 128 + getattr(signal, sig), (out, err)
        assert f"stopped by {sig}" in err
        after = emu.commands[n_cmds:]
        if on_interrupt == "hold":
            assert m.CMD_GET_POSITION in after and m.CMD_SET_TARGET in after
            for ch in range(4):
                assert emu.target_us(ch) == emu.position_us(ch) != final[ch]
        else:
            assert m.CMD_GO_HOME in after
            assert [emu.target_us(ch) for ch in range(4)] == [0.0] * 4  # home: pulses off
        assert not emu.moving
