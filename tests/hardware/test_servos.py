"""ServoArray: safety before any byte, speed planning, host stepping, Ctrl-C, errors."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from hsa_cli.clock import FastClock
from hsa_cli.errors import HardwareError, InputError, MaestroError, SafetyError
from hsa_cli.hardware import maestro as m
from hsa_cli.hardware.servos import (
    ServoArray,
    open_servos,
    plan_speed,
    pulse_from_theta_us,
    rpm_from_speed_units,
    sim_home_us,
    speed_units_exact,
    theta_from_pulse_deg,
)
from hsa_cli.model import load_rig
from hsa_cli.sim.maestro_emulator import MaestroEmulator
from hsa_cli.sim.serial_sim import register_emulator


@pytest.fixture
def rig():
    return load_rig(None)


@pytest.fixture
def clock():
    return FastClock()


@pytest.fixture
def servos(rig, clock):
    s = open_servos("sim", rig, clock)
    yield s
    s.close()


def with_servo(rig, name, **changes):
    servos = tuple(dataclasses.replace(s, **changes) if s.name == name else s for s in rig.servos)
    return dataclasses.replace(rig, servos=servos)


# -- safety -------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "theta",
    [
        [0, 0, 0, 181],
        [-0.5, 0, 0, 0],
        [0, float("nan"), 0, 0],
        [0, 0, 0],
        "abc",
        [[0, 0], [0, 0]],
    ],
)
def test_bad_angles_refused_before_any_byte(servos, theta):
    with pytest.raises(SafetyError, match="nothing was sent"):
        servos.move(theta)
    assert bytes(servos.emulator.rx_log) == b""


def test_out_of_window_pulse_refused_before_any_byte(rig, clock):
    tight = with_servo(rig, "C", pulse_max_us=1500.0)  # C reaches 1500 us at ~90 deg
    s = open_servos("sim", tight, clock)
    s.move([100, 100, 90, 100])
    sent = len(s.emulator.rx_log)
    with pytest.raises(SafetyError, match=r"servo C: 100 deg -> 1506.5 us is outside"):
        s.move([0, 0, 100, 0])
    assert len(s.emulator.rx_log) == sent
    with pytest.raises(SafetyError, match="servo C"):
        s.jog_pulse("C", 1500.5)
    assert len(s.emulator.rx_log) == sent


def test_pulses_follow_calibration(servos, rig):
    pulses = servos.move([0, 90, 45, 180])
    expect = [rig.servos[i].pulse_from_theta(t) for i, t in enumerate([0, 90, 45, 180])]
    assert np.allclose(pulses, np.round(np.array(expect) * 4) / 4)
    for s, p in zip(rig.servos, pulses, strict=True):
        assert servos.emulator.target_us(s.channel) == p
    assert np.allclose(servos.positions_deg(), [0, 90, 45, 180], atol=0.2)


def test_positions_nan_while_channels_off(servos):
    assert np.all(np.isnan(servos.positions_deg()))
    assert np.all(servos.pulses_us() == 0)


# -- speed --------------------------------------------------------------------------------


def test_speed_unit_mapping_and_plan():
    slope = np.array([0.64, -0.64, 0.64, -0.64])
    one_unit_rpm = rpm_from_speed_units(np.ones(4), slope)
    assert np.allclose(one_unit_rpm, 25.0 / 0.64 / 6.0)  # ~6.5 RPM
    assert np.allclose(speed_units_exact(one_unit_rpm[0], slope), 1.0)
    assert plan_speed(None, slope)[0] == "unlimited"
    mode, units = plan_speed(2 * one_unit_rpm[0], slope)
    assert mode == "maestro" and list(units) == [2, 2, 2, 2]
    assert plan_speed(0.15, slope)[0] == "host"  # below one unit
    assert plan_speed(30.0, slope)[0] == "host"  # 4.6 units: 8 % off after rounding
    mode, units = plan_speed(100 * one_unit_rpm[0] * 1.04, slope)
    assert mode == "maestro" and units[0] == 104
    assert plan_speed(1e6, slope)[0] == "unlimited"


def test_maestro_speed_mode_moves_at_rpm(servos, clock):
    servos.move([0, 0, 0, 0])
    rpm = 2 * 25.0 / 0.64 / 6.0  # exactly 2 units
    t0 = clock.now()
    servos.move([90, 90, 90, 90], speed_rpm=rpm, wait=True)
    assert servos.last_mode == "maestro"
    assert all(servos.emulator.speed_units(ch) == 2 for ch in range(4))
    assert np.allclose(servos.positions_deg(), 90, atol=0.2)
    # 90 deg at rpm*6 deg/s, measured on the virtual clock (not wall time).
    assert clock.now() - t0 == pytest.approx(90 / (rpm * 6), abs=0.05)


def test_host_stepping_streams_interpolated_targets(servos, clock):
    servos.move([0, 0, 0, 0])
    n_before = servos.emulator.commands.count(m.CMD_SET_MULTIPLE_TARGETS)
    seen: list[float] = []
    clock.on_advance(lambda a, b: seen.append(servos.emulator.target_us(0)))
    t0 = clock.now()
    servos.move([18, 9, 0, 18], speed_rpm=1.0)  # 18 deg at 6 deg/s = 3 s
    assert servos.last_mode == "host"
    assert clock.now() - t0 == pytest.approx(3.0, abs=0.021)
    n_packets = servos.emulator.commands.count(m.CMD_SET_MULTIPLE_TARGETS) - n_before
    assert n_packets == pytest.approx(3.0 * 50, abs=2)  # 50 Hz
    assert all(b >= a for a, b in zip(seen, seen[1:], strict=False))  # monotonic ramp
    assert seen[len(seen) // 2] == pytest.approx(1442.4 + 0.64 * 9, abs=0.3)
    assert np.allclose(servos.positions_deg(), [18, 9, 0, 18], atol=0.2)
    assert all(servos.emulator.speed_units(ch) == 0 for ch in range(4))


def test_default_speed_and_bad_speed(servos):
    servos.set_speed_rpm(3.0)
    servos.move([0, 0, 0, 0])
    servos.move([6, 6, 6, 6])
    assert servos.last_mode == "host"
    servos.set_speed_rpm(None)
    servos.move([0, 0, 0, 0])
    assert servos.last_mode == "unlimited"
    for bad in (0, -1, float("inf"), "fast"):
        with pytest.raises(InputError):
            servos.set_speed_rpm(bad)


def test_wait_until_still_timeout(servos):
    servos.move([0, 0, 0, 0])
    servos.maestro.set_speed(0, 1)
    servos.maestro.set_target(0, 1550.0)
    with pytest.raises(HardwareError, match="still moving after 0.1 s"):
        servos.wait_until_still(0.1)


# -- interrupts and errors ----------------------------------------------------------------


class InterruptingClock(FastClock):
    """Raises KeyboardInterrupt on the n-th sleep, like Ctrl-C in the middle of a motion."""

    def __init__(self, after: int):
        super().__init__()
        self.after = after

    def sleep(self, dt_s):
        self.after -= 1
        if self.after == 0:
            raise KeyboardInterrupt
        super().sleep(dt_s)


@pytest.mark.parametrize("mode", ["hold", "home"])
def test_ctrl_c_during_host_stepped_motion(rig, mode):
    clock = InterruptingClock(after=60)
    r = dataclasses.replace(rig, on_interrupt=mode)
    s = open_servos("sim", r, clock)
    s.move([0, 0, 0, 0])
    with pytest.raises(KeyboardInterrupt):
        s.move([180, 180, 180, 180], speed_rpm=1.0)
    emu = s.emulator
    if mode == "hold":
        theta = s.positions_deg()
        assert np.all((theta > 1) & (theta < 30))  # stopped part-way
        assert all(emu.target_us(ch) == emu.position_us(ch) for ch in range(4))
        assert m.CMD_SET_TARGET in emu.commands  # the hold (moves use Set Multiple Targets)
    else:
        assert m.CMD_GO_HOME in emu.commands
        assert np.allclose([emu.target_us(ch) for ch in range(4)], sim_home_us(r)[:4], atol=0.125)


def test_ctrl_c_while_waiting_on_maestro_ramp(rig):
    clock = InterruptingClock(after=10)
    s = open_servos("sim", rig, clock)
    s.move([0, 0, 0, 0])
    rpm = 25.0 / 0.64 / 6.0
    with pytest.raises(KeyboardInterrupt):
        s.move([90, 90, 90, 90], speed_rpm=rpm, wait=True)
    emu = s.emulator
    assert all(emu.target_us(ch) == emu.position_us(ch) for ch in range(4))
    assert not emu.moving


def test_error_register_checked_after_motion(servos):
    servos.move([0, 0, 0, 0])
    servos.emulator.inject_errors(m.ERR_SERIAL_OVERRUN | m.ERR_SCRIPT_STACK)
    with pytest.raises(
        MaestroError,
        match=r"serial overrun error \(bit 1\).*script stack "
        r"error \(bit 6\)",
    ):
        servos.move([10, 10, 10, 10])
    servos.check_errors()  # the read cleared it


def test_error_during_host_stepping_stops_the_stream(servos, clock):
    servos.move([0, 0, 0, 0])
    emu = servos.emulator
    t_fault = clock.now() + 2.0

    def fault(t_from, t_to):
        if t_from < t_fault <= t_to:
            emu.inject_errors(m.ERR_SERIAL_SIGNAL)  # the Maestro sends the servos home

    clock.on_advance(fault)
    t0 = clock.now()
    with pytest.raises(MaestroError, match=r"serial signal error \(bit 0\)"):
        servos.move([180, 180, 180, 180], speed_rpm=1.0)  # a 30 s ramp
    assert clock.now() - t0 < 2.1  # stopped at the next step after the error, not at 30 s
    assert np.allclose(
        [emu.target_us(ch) for ch in range(4)], sim_home_us(servos.rig)[:4], atol=0.125
    )  # left at home: no target was streamed after the error


def test_protocol_error_seen_as_maestro_error(servos):
    servos.move([0, 0, 0, 0])
    servos.emulator.garble_input(1, mask=0x80)  # first byte loses its command bit
    with pytest.raises(MaestroError, match="serial protocol error"):
        servos.move([10, 10, 10, 10])


def test_stop_modes(servos):
    servos.move([30, 30, 30, 30])
    servos.stop("home")
    assert servos.emulator.commands[-1] == m.CMD_GO_HOME
    with pytest.raises(InputError):
        servos.stop("coast")


def test_non_contiguous_channels_use_set_target(rig, clock):
    servos = tuple(
        dataclasses.replace(s, channel=c) for s, c in zip(rig.servos, (0, 2, 5, 7), strict=True)
    )
    r = dataclasses.replace(rig, servos=servos)
    s = open_servos("sim", r, clock)
    s.move([0, 0, 0, 0])
    assert m.CMD_SET_MULTIPLE_TARGETS not in s.emulator.commands
    assert s.emulator.target_us(7) == 1557.5


def test_open_servos_on_url_pololu_crc(rig, clock):
    r = dataclasses.replace(rig, maestro_protocol="pololu", maestro_crc=True)
    emu = MaestroEmulator(clock, crc=True)
    with open_servos(register_emulator(emu), r, clock) as s:
        assert isinstance(s, ServoArray)
        s.move([45, 45, 45, 45])
        assert emu.target_us(0) == pytest.approx(1442.4 + 0.64 * 45, abs=0.125)
        assert emu.rx_log[0] == 0xAA
    assert s.maestro.closed


# -- the on_tick hook (logging while a motion blocks) ----------------------------------------


class TickLog:
    """An on_tick hook that reads the array from inside the call, as a logger does."""

    def __init__(self, servos):
        self.servos = servos
        self.t: list[float] = []
        self.theta: list[np.ndarray] = []
        self.moving: list[bool] = []
        self.lock_free: list[bool] = []

    def __call__(self, t_s):
        import threading

        self.t.append(t_s)
        assert t_s == self.servos.clock.now()
        self.theta.append(self.servos.positions_deg())
        assert np.all(self.servos.pulses_us() > 0)
        self.moving.append(self.servos.is_moving())
        # The driver's lock is not held across the hook: another thread can take it.
        got: list[bool] = []
        lock = self.servos.maestro._lock

        def probe():
            ok = lock.acquire(blocking=False)
            got.append(ok)
            if ok:
                lock.release()

        th = threading.Thread(target=probe)
        th.start()
        th.join()
        self.lock_free.append(got[0])


def test_on_tick_during_host_stepping_at_every_step(servos, clock):
    servos.move([0, 0, 0, 0])
    log = TickLog(servos)
    t0 = clock.now()
    servos.move([12, 6, 0, 12], speed_rpm=1.0, on_tick=log)  # 12 deg at 6 deg/s = 2 s
    assert servos.last_mode == "host"
    t = np.array(log.t)
    assert len(t) == pytest.approx(2.0 * 50, abs=2)  # one call per 50 Hz step
    assert t[0] - t0 <= 0.021 and np.max(np.diff(t)) <= 0.02 + 1e-6
    assert t[-1] == pytest.approx(clock.now())
    a = np.array(log.theta)[:, 0]
    assert np.all(np.diff(a) >= 0) and a[len(a) // 2] == pytest.approx(6, abs=0.3)
    assert np.allclose(log.theta[-1], [12, 6, 0, 12], atol=0.2)  # last call: at the target
    assert all(log.moving[:-1]) and not log.moving[-1]  # ramp streaming, then done
    assert not servos.is_moving()
    assert all(log.lock_free)


def test_on_tick_interval_shorter_than_a_step(servos, clock):
    servos.move([0, 0, 0, 0])
    n_before = servos.emulator.commands.count(m.CMD_SET_MULTIPLE_TARGETS)
    log = TickLog(servos)
    servos.move([6, 6, 6, 6], speed_rpm=1.0, on_tick=log, tick_s=0.005)  # 1 s
    t = np.array(log.t)
    assert np.max(np.diff(t)) <= 0.005 + 1e-6 and len(t) == pytest.approx(200, abs=4)
    # The steps themselves still go at 50 Hz.
    n_packets = servos.emulator.commands.count(m.CMD_SET_MULTIPLE_TARGETS) - n_before
    assert n_packets == pytest.approx(50, abs=2)


def test_on_tick_while_waiting_on_maestro_ramp(servos, clock):
    servos.move([0, 0, 0, 0])
    rpm = 2 * 25.0 / 0.64 / 6.0  # exactly 2 units: the Maestro's own limit
    log = TickLog(servos)
    servos.move([30, 30, 30, 30], speed_rpm=rpm, wait=False, on_tick=log)
    assert log.t == []  # nothing blocks, nothing is called
    clock.sleep(1.0)  # the Maestro ramps to 30 deg on its own
    servos.move([0, 0, 0, 0], speed_rpm=rpm, wait=True, on_tick=log)
    assert servos.last_mode == "maestro"
    t = np.array(log.t)
    duration = 30 / (rpm * 6)
    assert len(t) == pytest.approx(duration / 0.02, abs=3)
    assert np.max(np.diff(t)) <= 0.02 + 1e-6
    a = np.array(log.theta)[:, 0]
    assert np.all(np.diff(a) <= 0) and (a > 1).any() and (a < 29).any()
    assert all(log.moving[:-1]) and all(log.lock_free)
    # wait_until_still takes the same hook.
    servos.maestro.set_target(0, servos.pulses_for([10, 0, 0, 0])[0])
    log2 = TickLog(servos)
    servos.wait_until_still(5.0, on_tick=log2, tick_s=0.01)
    assert len(log2.t) > 10 and np.max(np.diff(log2.t)) <= 0.01 + 1e-6
    assert servos.positions_deg()[0] == pytest.approx(10, abs=0.2)


@pytest.mark.parametrize("mode", ["hold", "home"])
def test_ctrl_c_from_on_tick_stops_per_on_interrupt(rig, clock, mode):
    r = dataclasses.replace(rig, on_interrupt=mode)
    s = open_servos("sim", r, clock)
    s.move([0, 0, 0, 0])
    calls = []

    def hook(t_s):
        calls.append(t_s)
        if len(calls) == 30:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        s.move([180, 180, 180, 180], speed_rpm=1.0, on_tick=hook)
    emu = s.emulator
    n_sent = emu.commands.count(m.CMD_SET_MULTIPLE_TARGETS)
    clock.sleep(1.0)
    assert emu.commands.count(m.CMD_SET_MULTIPLE_TARGETS) == n_sent  # streaming stopped
    if mode == "home":
        assert emu.commands[-1] == m.CMD_GO_HOME
    else:
        theta = s.positions_deg()
        assert np.all((theta > 1) & (theta < 30))
        assert all(emu.target_us(ch) == emu.position_us(ch) for ch in range(4))
    assert not s.is_moving()


def test_exception_from_on_tick_holds_and_propagates(servos, clock):
    servos.move([0, 0, 0, 0])
    rpm = 25.0 / 0.64 / 6.0  # one unit: a Maestro ramp, stopped by the hold
    calls = []

    def hook(t_s):
        calls.append(t_s)
        if len(calls) == 5:
            raise RuntimeError("mocap went away")

    with pytest.raises(RuntimeError, match="mocap went away"):
        servos.move([90, 90, 90, 90], speed_rpm=rpm, wait=True, on_tick=hook)
    emu = servos.emulator
    assert all(emu.target_us(ch) == emu.position_us(ch) for ch in range(4))
    assert not emu.moving and len(calls) == 5
    theta = servos.positions_deg()
    assert np.all((theta > 0.5) & (theta < 10))


@pytest.mark.parametrize("bad", [0, -0.01, float("nan"), "fast", True])
def test_bad_tick_interval_refused_before_any_byte(servos, bad):
    with pytest.raises(InputError, match="tick interval"):
        servos.move([10, 10, 10, 10], speed_rpm=1.0, on_tick=print, tick_s=bad)
    with pytest.raises(InputError, match="on_tick"):
        servos.move([10, 10, 10, 10], speed_rpm=1.0, on_tick=3)
    assert bytes(servos.emulator.rx_log) == b""


def test_error_register_still_read_with_on_tick(servos, clock):
    servos.move([0, 0, 0, 0])
    emu = servos.emulator
    calls = []

    def hook(t_s):
        calls.append(t_s)
        if len(calls) == 10:
            emu.inject_errors(m.ERR_SERIAL_SIGNAL)

    with pytest.raises(MaestroError, match="serial signal error"):
        servos.move([180, 180, 180, 180], speed_rpm=1.0, on_tick=hook)
    assert len(calls) == 10  # stopped at the next step's register read
    assert np.allclose(
        [emu.target_us(ch) for ch in range(4)], sim_home_us(servos.rig)[:4], atol=0.125
    )


def test_one_calibration_formula_for_the_driver_the_config_and_the_twin(servos, rig):
    """pulse_from_theta_us/theta_from_pulse_deg are ServoConfig's map, to the bit, on
    floats and (4,) arrays; the array's conversions and the twin's true map are them."""
    from hsa_cli.sim.config import load_sim_config
    from hsa_cli.sim.twin import Twin

    theta = np.array([0.0, 33.3, 97.25, 180.0])
    for s in rig.servos:
        for t in theta:
            p = pulse_from_theta_us(float(t), s.pulse_at_0deg_us, s.us_per_deg)
            assert isinstance(p, float) and p == s.pulse_from_theta(t)
            assert theta_from_pulse_deg(p, s.pulse_at_0deg_us, s.us_per_deg) == (
                s.theta_from_pulse(p)
            )
    p0 = np.array([s.pulse_at_0deg_us for s in rig.servos])
    upd = np.array([s.us_per_deg for s in rig.servos])
    pulses = pulse_from_theta_us(theta, p0, upd)
    assert np.array_equal(
        pulses, [s.pulse_from_theta(t) for s, t in zip(rig.servos, theta, strict=True)]
    )
    assert np.array_equal(servos.pulses_for(theta), np.round(pulses * 4.0) / 4.0)
    back = servos.degrees_from_pulses(pulses)
    assert np.array_equal(
        back, [s.theta_from_pulse(p) for s, p in zip(rig.servos, pulses, strict=True)]
    )
    assert np.isnan(servos.degrees_from_pulses([0.0, *pulses[1:]])[0])  # off stays NaN
    twin = Twin(load_sim_config().replace(seed=4), rig.channels)
    for j in range(4):
        c0, c1 = twin.servo_pulse_at_0deg_us[j], twin.servo_us_per_deg[j]
        p = twin.true_pulse_from_theta(j, 77.7)
        assert p == pulse_from_theta_us(77.7, c0, c1)
        assert twin.true_theta_from_pulse(j, p) == theta_from_pulse_deg(p, c0, c1)
