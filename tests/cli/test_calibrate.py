"""``hsa calibrate``: --point, interactive keys over a pty, the sim reference, errors."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from hsa_cli import calibration_run
from hsa_cli.cli import calibrate as cal_mod
from hsa_cli.cli.app import app
from hsa_cli.clock import FastClock, RealClock
from hsa_cli.hardware.servos import open_servos
from hsa_cli.model import builtin_text, load_rig
from hsa_cli.sim.maestro_emulator import MaestroEmulator
from hsa_cli.sim.serial_sim import PtyBridge

runner = CliRunner()


def keys(*seq):
    it = iter(seq)

    def read_key():
        k = next(it)
        if isinstance(k, BaseException):
            raise k
        return k

    return read_key


def test_points_write_default_configs_rig_keeping_comments():
    result = runner.invoke(
        app,
        [
            "calibrate",
            "--point",
            "A:0=1420.5",
            "--point",
            "A:90=1478.0",
            "--point",
            "B:0=1560",
            "--point",
            "B:90=1502",
        ],
    )
    assert result.exit_code == 0, result.output
    out = Path("configs/rig.toml")
    text = out.read_text()
    assert "# `hsa calibrate` rewrites the [servos.X] calibration keys" in text
    rig = load_rig(out)
    assert rig.servo("A").pulse_at_0deg_us == pytest.approx(1420.5)
    assert rig.servo("A").us_per_deg == pytest.approx(57.5 / 90, abs=1e-6)
    assert rig.servo("B").us_per_deg == pytest.approx(-58 / 90, abs=1e-6)
    assert rig.servo("C") == load_rig(None).servo("C")  # untouched
    assert "exact" in result.output  # two points: no residuals to show


def test_points_json_residuals_and_out(tmp_path):
    src = tmp_path / "mine.toml"
    src.write_text(builtin_text("rig.toml"))
    out = tmp_path / "calibrated.toml"
    result = runner.invoke(
        app,
        [
            "calibrate",
            "--config",
            str(src),
            "--out",
            str(out),
            "--json",
            "--keep-window",
            "--point",
            "C:0=1440",
            "--point",
            "C:90=1498",
            "--point",
            "C:180=1555",
        ],
    )
    assert result.exit_code == 0, result.output
    data = json.loads(result.stdout)
    res = data["servos"]["C"]["residuals_us"]
    assert len(res) == 3 and max(abs(r) for r in res) > 0.1
    assert data["servos"]["C"]["pulse_min_us"] == 1432.0  # --keep-window
    assert src.read_text() == builtin_text("rig.toml")  # --out leaves the source alone
    assert load_rig(out).servo("C").us_per_deg == pytest.approx(115 / 180, abs=1e-6)


@pytest.mark.parametrize(
    "args,needle",
    [
        (["--point", "A:0=1420"], "2 or more different angles"),
        (["--point", "A0=1420"], "expected SERVO:ANGLE_DEG=PULSE_US"),
        (["--point", "A:0=1420", "--point", "A:90=1478", "--channels", "A,B"], "no --point"),
        (["--point", "A:0=1420", "--reference", "sim"], "not both"),
        (["--reference", "bench"], "expected 'sim'"),
        (
            [
                "--out",
                str(Path(cal_mod.__file__).parents[1] / "data" / "rig.toml"),
                "--point",
                "A:0=1",
                "--point",
                "A:9=2",
            ],
            "built-in rig",
        ),
        (["--port", "sim"], "needs a terminal"),
    ],
)
def test_bad_input_exit_2_and_no_file(args, needle):
    result = runner.invoke(app, ["calibrate", *args])
    assert result.exit_code == 2, result.output
    assert needle in result.output
    assert not Path("configs/rig.toml").exists()


def test_interactive_over_pty_end_to_end(monkeypatch):
    emu = MaestroEmulator(RealClock())
    monkeypatch.setattr(
        cal_mod,
        "KEY_READER",
        keys(
            "right",
            "right",
            "enter",  # A at 0 deg: 1442.5 -> 1443.0 us
            "up",
            "left",
            "x",
            "enter",  # A at 90 deg: 1500 -> 1505 -> 1504.75 us
        ),
    )
    with PtyBridge(emu) as bridge:
        result = runner.invoke(app, ["calibrate", "--port", bridge.port, "--channels", "A"])
        assert result.exit_code == 0, result.output
        assert emu.target_us(0) == 1504.75  # the jog really went out on the wire
    assert "servo A: 0 deg at 1443.00 us" in result.output
    rig = load_rig("configs/rig.toml")
    assert rig.servo("A").pulse_at_0deg_us == pytest.approx(1443.0)
    assert rig.servo("A").us_per_deg == pytest.approx(61.75 / 90, abs=1e-6)


def test_interactive_on_the_simulated_rig_with_a_user_reading_the_rod(monkeypatch, tmp_path):
    """--rig sim: jogs move the twin's servo and the view's rod angle is the twin's true
    shaft angle. A user jogging until the rod reads each wanted angle gets there; with
    the HS-785HB's 8 us deadband (a shaft at rest ignores smaller changes) that takes
    steps above 4 us, so the points are good to about 3.5 deg, as on the bench."""
    import hsa_cli.backends as backends

    handles = []
    real_open = backends.open_rig

    def spy(**kw):
        handles.append(real_open(**kw))
        return handles[-1]

    monkeypatch.setattr(backends, "open_rig", spy)
    monkeypatch.setattr(cal_mod, "JOG_SETTLE_S", 1.0)
    goals = [30.0, 150.0]
    accepted, presses = [], [0]

    def user():  # servo C (channel 2) turns with the pulse (us_per_deg > 0)
        presses[0] += 1
        assert presses[0] < 200, "the user never got there"
        sim = handles[0].sim
        true_deg = sim.true_shaft_angle_deg(2)
        err = goals[len(accepted)] - true_deg
        if abs(err) <= 3.5:
            accepted.append((true_deg, sim.emulator.target_us(2)))
            return "enter"
        return "right" if err > 0 else "left"

    monkeypatch.setattr(cal_mod, "KEY_READER", user)
    # a rig file whose servo C is 20 us (~30 deg) off: the nominal pulses miss the marks
    text = builtin_text("rig.toml")
    head, tail = text.split("[servos.C]")
    bad = tmp_path / "rig.toml"
    bad.write_text(
        head
        + "[servos.C]"
        + tail.replace("pulse_at_0deg_us = 1442.4", "pulse_at_0deg_us = 1462.4", 1)
    )
    result = runner.invoke(
        app,
        [
            "calibrate",
            "--rig",
            "sim",
            "--config",
            str(bad),
            "--channels",
            "C",
            "--angles",
            "30,150",
            "--fine-us",
            "4.5",
            "--json",
            "--force",
        ],
    )
    assert result.exit_code == 0, result.output
    assert presses[0] > 6  # the user jogged to both marks
    data = json.loads(result.output[result.output.index("{") :])
    assert data["servos"]["C"]["pulse_us"] == pytest.approx([p for _t, p in accepted])
    assert all(abs(t - g) <= 3.5 for (t, _p), g in zip(accepted, goals, strict=True))


def test_the_view_shows_the_simulated_rod():
    from rich.console import Console

    con = Console(record=True, width=120)
    con.print(cal_mod._view(load_rig(None), "A", 90.0, 1500.0, 0.25, 5.0, "", 88.5))
    text = con.export_text()
    assert "rod (simulated)" in text and "88.50 deg" in text
    con = Console(record=True, width=120)
    con.print(cal_mod._view(load_rig(None), "A", 90.0, 1500.0, 0.25, 5.0, ""))
    assert "rod (simulated)" not in con.export_text()


@pytest.mark.parametrize(
    "args,needle",
    [
        (["--rig", "bench"], "expected 'sim'"),
        (["--rig", "sim", "--port", "/dev/ttyACM0"], "no --port"),
    ],
)
def test_rig_flag_bad_input(args, needle):
    result = runner.invoke(app, ["calibrate", *args])
    assert result.exit_code == 2 and needle in result.output


def test_interactive_jog_stops_at_window_edge(monkeypatch):
    monkeypatch.setattr(
        cal_mod, "KEY_READER", keys(*(["down"] * 5), "enter", *(["up"] * 20), "enter")
    )
    result = runner.invoke(app, ["calibrate", "--port", "sim", "--channels", "B", "--json"])
    assert result.exit_code == 0, result.output
    data = json.loads(result.output[result.output.index("{") :])
    # B turns the other way: its 0 deg start is 1557.5 us; 5 coarse steps down = 1532.5.
    assert data["servos"]["B"]["pulse_us"] == [1532.5, 1568.0]


def test_interactive_quit_and_ctrl_c_write_nothing(monkeypatch):
    monkeypatch.setattr(cal_mod, "KEY_READER", keys("right", "q"))
    result = runner.invoke(app, ["calibrate", "--port", "sim"])
    assert result.exit_code == 1 and "aborted" in result.output
    monkeypatch.setattr(cal_mod, "KEY_READER", keys("right", KeyboardInterrupt()))
    result = runner.invoke(app, ["calibrate", "--port", "sim"])
    assert result.exit_code != 0
    assert not Path("configs/rig.toml").exists()


def test_reference_points_recover_true_calibration():
    """A fake reference (a servo whose true line differs from the rig's) is all it takes."""
    rig = load_rig(None)
    clock = FastClock()
    servos = open_servos("sim", rig, clock)
    emu = servos.emulator
    true_p0 = {0: 1446.0, 1: 1553.0}
    true_slope = {0: 0.66, 1: -0.62}

    def reference(channel):
        return (emu.position_us(channel) - true_p0[channel]) / true_slope[channel]

    pts = calibration_run.reference_points(
        servos, rig, ("A", "B"), [0, 90, 150], reference, clock, settle_s=0.1
    )
    fits, _ = calibration_run.fits_and_calibrations(pts, ("A", "B"), rig, 5.0, False)
    for name, ch in (("A", 0), ("B", 1)):
        assert fits[name].pulse_at_0deg_us == pytest.approx(true_p0[ch], abs=1e-6)
        assert fits[name].us_per_deg == pytest.approx(true_slope[ch], abs=1e-6)
        angles = [p.theta_deg for p in pts if p.name == name]
        assert np.allclose(angles, [0, 90, 150], atol=0.125 / abs(true_slope[ch]) + 1e-9)


def test_reference_sim_refuses_hardware_port():
    result = runner.invoke(app, ["calibrate", "--reference", "sim", "--port", "/dev/ttyACM0"])
    assert result.exit_code == 2 and "--port must be 'sim'" in result.output


def test_reference_sim_end_to_end_when_sim_rig_exists():
    pytest.importorskip("hsa_cli.sim.rig")
    pytest.importorskip("hsa_cli.backends")
    result = runner.invoke(app, ["calibrate", "--reference", "sim", "--channels", "A,C", "--json"])
    assert result.exit_code == 0, result.output
    data = json.loads(result.stdout)
    for name in ("A", "C"):
        assert 0.4 < abs(data["servos"][name]["us_per_deg"]) < 0.9
    assert load_rig("configs/rig.toml").servo("A").us_per_deg == pytest.approx(
        data["servos"]["A"]["us_per_deg"]
    )


def test_tty_key_reader_decodes_keys_and_restores_mode():
    import os
    import pty
    import termios

    master, slave = pty.openpty()
    before = termios.tcgetattr(slave)
    try:
        with cal_mod.TtyKeyReader(slave) as read_key:
            assert not termios.tcgetattr(slave)[3] & termios.ICANON  # keys, not lines
            for raw, name in (
                (b"\x1b[A", "up"),
                (b"\x1b[D", "left"),
                (b"\r", "enter"),
                (b"a", "a"),
                (b"\x7f", "backspace"),
            ):
                os.write(master, raw)
                assert read_key() == name
        assert termios.tcgetattr(slave) == before
    finally:
        os.close(master)
        os.close(slave)


# -- the output policy (hsa_cli.files) -----------------------------------------------------

POINTS = ["--point", "A:0=1420.5", "--point", "A:90=1478.0"]


def test_existing_out_is_refused_without_force_before_anything_moves(monkeypatch, tmp_path):
    """Before: an existing --out (or the --config file, or ./configs/rig.toml) was replaced
    without asking."""
    out = tmp_path / "mine.toml"
    out.write_text(builtin_text("rig.toml"))
    for args in (["--out", str(out)], ["--config", str(out)]):
        result = runner.invoke(app, ["calibrate", *args, *POINTS])
        assert result.exit_code == 2, result.output
        assert "exists" in result.output and "--force" in result.output
        assert out.read_text() == builtin_text("rig.toml")
    # Interactive: refused before the first jog (the keys are never read).
    monkeypatch.setattr(cal_mod, "KEY_READER", keys(AssertionError("a key was read")))
    result = runner.invoke(app, ["calibrate", "--port", "sim", "--out", str(out)])
    assert result.exit_code == 2 and "--force" in result.output
    # The default ./configs/rig.toml too.
    assert runner.invoke(app, ["calibrate", *POINTS]).exit_code == 0
    first = Path("configs/rig.toml").read_text()
    result = runner.invoke(app, ["calibrate", "--point", "A:0=1400", "--point", "A:90=1460"])
    assert (
        result.exit_code == 2
        and "the default output configs/rig.toml exists" in result.output.replace("\n", " ")
    )
    assert Path("configs/rig.toml").read_text() == first


def test_force_replaces_whole_with_umask_permissions(tmp_path):
    import os

    out = tmp_path / "mine.toml"
    out.write_text("old")
    out.chmod(0o600)
    old_mask = os.umask(0o022)
    try:
        result = runner.invoke(app, ["calibrate", "--out", str(out), "--force", *POINTS])
    finally:
        os.umask(old_mask)
    assert result.exit_code == 0, result.output
    assert load_rig(out).servo("A").pulse_at_0deg_us == pytest.approx(1420.5)
    assert out.stat().st_mode & 0o777 == 0o644
    assert sorted(p.name for p in tmp_path.iterdir()) == ["mine.toml"]  # no temp file left


def test_out_in_a_missing_folder_is_one_line_naming_it(tmp_path):
    result = runner.invoke(
        app, ["calibrate", "--out", str(tmp_path / "nope" / "rig.toml"), *POINTS]
    )
    assert result.exit_code == 2
    assert "folder" in result.output and "nope" in result.output
    assert "Traceback" not in result.output


# -- every exit stops motion: SIGTERM/SIGHUP to a real `hsa calibrate` process ----------------


@pytest.mark.parametrize(
    "sig,on_interrupt", [("SIGTERM", "hold"), ("SIGHUP", "hold"), ("SIGTERM", "home")]
)
def test_signal_during_interactive_calibration_stops_the_servos(tmp_path, sig, on_interrupt):
    """A real `hsa calibrate --port <pty>` with a terminal for its keys, killed while the
    user jogs: the emulator sees the stop (hold: targets := outputs; home: Go Home, pulses
    off) before the process ends, the exit is 128 + signal and no rig file is written."""
    import os
    import pty
    import signal
    import subprocess
    import sys
    import time

    from hsa_cli.hardware import maestro as m

    cfg = tmp_path / "rig.toml"
    cfg.write_text(
        builtin_text("rig.toml").replace(
            'on_interrupt = "hold"', f'on_interrupt = "{on_interrupt}"'
        )
    )
    out = tmp_path / "calibrated.toml"
    emu = MaestroEmulator(RealClock())
    master, slave = pty.openpty()
    try:
        with PtyBridge(emu) as bridge:
            proc = subprocess.Popen(
                [
                    sys.executable,
                    "-m",
                    "hsa_cli",
                    "calibrate",
                    "--port",
                    bridge.port,
                    "--channels",
                    "A",
                    "--config",
                    str(cfg),
                    "--out",
                    str(out),
                ],
                stdin=slave,
                stdout=subprocess.PIPE,
                stderr=subprocess.PIPE,
                text=True,
            )
            deadline = time.monotonic() + 60
            while not any(t.channel == 0 for t in emu.pulse_log):  # the first jog
                assert proc.poll() is None, proc.communicate()
                assert time.monotonic() < deadline, "no jog within 60 s"
                time.sleep(0.01)
            n_cmds = len(emu.commands)
            jog = emu.target_us(0)
            proc.send_signal(getattr(signal, sig))
            stdout, err = proc.communicate(timeout=60)
        assert proc.returncode == 128 + getattr(signal, sig), (stdout, err)
        after = emu.commands[n_cmds:]
        if on_interrupt == "hold":
            assert m.CMD_GET_POSITION in after and m.CMD_SET_TARGET in after
            assert emu.target_us(0) == emu.position_us(0) == jog
        else:
            assert m.CMD_GO_HOME in after and emu.target_us(0) == 0.0
        assert not out.exists()
    finally:
        os.close(master)
        os.close(slave)
