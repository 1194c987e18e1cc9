"""Safe under faults: the driver and the servo array against the emulator's injected faults.

Each test here reproduces a defect of the code before issue 14 (see the docstrings): a
flipped bit in a reply that became a pulse sent outside the window or a 5000-degree servo
state, a stale error bit that made one bad byte cost two retries, a single timeout that
ended a long run, a stop cut in half by a second signal.
"""

from __future__ import annotations

import dataclasses
import signal

import numpy as np
import pytest

from hsa_cli.clock import FastClock
from hsa_cli.errors import MaestroError, SerialLinkError, SerialTimeoutError
from hsa_cli.hardware import maestro as m
from hsa_cli.hardware.servos import open_servos
from hsa_cli.model import load_rig
from hsa_cli.sim.maestro_emulator import MaestroEmulator

# Servo A at 90 deg: 1442.4 + 0.64 * 90 = 1500 us = 6000 quarter-us = reply 70 17.
BIT_9 = 9  # 0x17 -> 0x15: 5488 q-us = 1372 us, below the window 1432..1568
BIT_14 = 14  # 0x17 -> 0x57: 22384 q-us = 5596 us (beyond 14 bits): theta 6490 deg


@pytest.fixture
def rig():
    return load_rig(None)


@pytest.fixture
def servos(rig):
    return open_servos("sim", rig, FastClock())


def outside_window(rig, emu, since=0):
    """Targets the emulator received for the rig's channels outside their servo's window."""
    windows = {s.channel: (s.pulse_min_us, s.pulse_max_us) for s in rig.servos}
    return [
        t
        for t in emu.pulse_log[since:]
        if t.channel in windows
        and t.pulse_us != 0
        and not windows[t.channel][0] <= t.pulse_us <= windows[t.channel][1]
    ]


# -- 2. the pulse window holds on every path -----------------------------------------------


def test_hold_after_a_flipped_bit_never_sends_a_pulse_outside_the_window(rig, servos):
    """Before: stop("hold") sent the garbled Get Position reply back as the target:
    1372 us against the window 1432..1568."""
    emu = servos.emulator
    servos.move([90, 90, 90, 90])
    since = len(emu.pulse_log)
    emu.inject("bit_flip", bit=BIT_9)
    servos.stop("hold")
    assert emu.fault_counts["bit_flip"] == 1
    assert outside_window(rig, emu, since) == []
    assert [emu.target_us(ch) for ch in range(4)] == [1500.0] * 4  # held where it was
    assert servos.garbled_positions == 1


def test_a_reply_beyond_14_bits_is_never_servo_state(servos):
    """Before: the flipped bit 14 came back as theta = 6490 deg (a sweep's settled state)."""
    emu = servos.emulator
    servos.move([90, 90, 90, 90])
    emu.inject("bit_flip", bit=BIT_14)
    theta = servos.positions_deg()
    assert theta == pytest.approx([90, 90, 90, 90], abs=1e-6)
    assert servos.maestro.stats.garbled == 1 and servos.maestro.stats.retries == 1


def test_a_position_really_outside_the_window_is_believed_and_held_at_the_edge(rig, servos):
    """An output parked outside the window by another program (two reads agree) is real
    servo state; holding it sends the nearest window edge, never the outside pulse."""
    emu = servos.emulator
    emu.process(m.set_target_frame(0, 1400.0))  # e.g. the Maestro Control Center
    assert servos.pulses_us()[0] == 1400.0
    since = len(emu.pulse_log)
    servos.stop("hold")
    assert emu.target_us(0) == 1432.0
    assert outside_window(rig, emu, since) == []


def test_garbled_positions_that_never_agree_are_an_error_not_state(servos):
    emu = servos.emulator
    servos.move([90, 90, 90, 90])
    for bit in (BIT_9, 11, 12):  # three different wrong readings, all outside the window
        emu.inject("bit_flip", bit=bit)
    with pytest.raises(SerialLinkError, match="servo A: 3 position replies .* disagree"):
        servos.pulses_us()


def test_a_line_of_garbled_replies_is_a_link_error_not_a_timeout(servos):
    """Every try answered, but garbled: SerialLinkError (still a SerialTimeoutError, so the
    sweep's state retry applies), not 'timed out'."""
    emu = servos.emulator
    emu.inject("bit_flip", n=12, bit=15)  # replies beyond 14 bits: garbled on every try
    with pytest.raises(SerialLinkError, match="garbled"):
        servos.maestro.get_position(0)


def test_without_crc_one_wrong_bit_in_a_command_reaches_the_servo(rig):
    """Why docs/maestro.md recommends CRC: a flipped bit in a Set Target's data byte is a
    valid command to a Maestro without CRC - here 1500 us becomes 1372 us, outside the
    window, and nothing on the line can tell. With CRC the packet is dropped and flagged."""
    for crc in (False, True):
        r = dataclasses.replace(rig, maestro_crc=crc)
        s = open_servos("sim", r, FastClock())
        emu = s.emulator
        s.move([0, 0, 0, 0])
        # 90 deg for all four: 9F 04 00 70 2E ...; bit 2 of servo A's high byte (0x2E)
        # flips on the wire.
        frame = m.set_multiple_targets_frame(0, [1500.0] * 4, crc=crc)
        emu.process(frame[:4])
        emu.inject("garbled_byte", mask=0x04)
        emu.process(frame[4:])
        bad = outside_window(r, emu)
        if crc:
            assert bad == [] and emu.errors & m.ERR_SERIAL_CRC
        else:
            assert [(t.channel, t.pulse_us) for t in bad] == [(0, 1372.0)]
            assert emu.errors == 0  # the Maestro saw a valid command


# -- 3. a retry that can succeed -------------------------------------------------------------


def attempts_until_done(servos, theta, fault=None, max_attempts=5):
    """A sweep-like state: move, read the state, check the error register; a link fault or
    an error bit is a failed attempt and the state is tried again. ``fault(emu)`` is called
    once, in the first attempt, just before the state is read."""
    for attempt in range(1, max_attempts + 1):
        try:
            servos.move(theta, wait=True)
            if fault is not None and attempt == 1:
                fault(servos.emulator)
            state = servos.positions_deg()
            servos.check_errors()
            return attempt, state
        except (MaestroError, SerialTimeoutError):
            continue
    raise AssertionError("never done")


@pytest.mark.parametrize("kind", ["garbled_byte", "drop_byte"])
def test_one_bad_byte_costs_one_retry_not_two(servos, kind):
    """Before: the garbled Get Position timed out (attempt 1), and the protocol-error bit
    it had latched failed attempt 2 as well. Now the recovery reads (and so clears) the bit
    and reports it once: the servos did go home, so the state is redone once."""
    servos.move([0, 0, 0, 0])
    attempts, state = attempts_until_done(
        servos, [90, 90, 90, 90], lambda emu: emu.inject(kind, mask=0x01)
    )
    assert attempts == 2
    assert state == pytest.approx([90] * 4, abs=1e-6)
    assert servos.emulator.fault_counts[kind] == 1
    assert servos.maestro.stats.recovered_error_bits & m.ERR_SERIAL_PROTOCOL


@pytest.mark.parametrize("kind", ["drop_reply", "timeout", "delay_reply", "bit_flip"])
def test_a_reply_fault_costs_no_attempt_at_all(servos, kind):
    """Faults on the way back (no error bit in the Maestro) are absorbed by the retry."""
    attempts, state = attempts_until_done(
        servos, [90, 90, 90, 90], lambda emu: emu.inject(kind, bit=BIT_14)
    )
    assert attempts == 1 and state == pytest.approx([90] * 4, abs=1e-6)
    assert servos.maestro.stats.retries == 1
    assert servos.emulator.fault_counts[kind] == 1


def test_a_late_reply_does_not_shift_the_replies_after_it(servos):
    emu = servos.emulator
    servos.move([30, 60, 90, 120])
    emu.inject("delay_reply")
    expect = servos.pulses_for([30, 60, 90, 120])
    for _ in range(5):
        assert servos.pulses_us() == pytest.approx(expect)
    assert not servos.check_errors()


def test_a_lost_errors_reply_that_hid_a_go_home_is_still_an_error(servos):
    """The Maestro clears its register as it answers Get Errors: when that answer is lost,
    the outputs tell whether an error sent the servos home."""
    emu = servos.emulator
    servos.move([90, 90, 90, 90])
    emu.inject_errors(m.ERR_SERIAL_OVERRUN)  # the servos go home (0 deg) ...
    emu.inject("drop_reply")  # ... and the reply that would say so is lost
    with pytest.raises(MaestroError, match="lost reply to Get Errors.*not where they were"):
        servos.check_errors()
    servos.move([90, 90, 90, 90])
    emu.inject("drop_reply")  # lost, but nothing had happened: the outputs are in place
    assert not servos.check_errors().bits and servos.lost_error_replies == 2


@pytest.mark.parametrize(
    "host_crc,maestro_crc,needle",
    [
        (True, False, "serial protocol error .*Enable CRC is off"),
        (False, True, "no exchange has succeeded on this port yet .*CRC setting"),
    ],
)
def test_a_crc_mismatch_is_named(rig, host_crc, maestro_crc, needle):
    """docs/maestro.md: a rig file and a Maestro that disagree on CRC fail every command,
    and the error says which setting to look at."""
    from hsa_cli.hardware.maestro import Maestro
    from hsa_cli.hardware.servos import ServoArray
    from hsa_cli.sim.serial_sim import register_emulator

    clock = FastClock()
    emu = MaestroEmulator(clock, crc=maestro_crc)
    s = ServoArray(Maestro(register_emulator(emu), crc=host_crc), rig, clock)
    with pytest.raises((MaestroError, SerialTimeoutError), match=needle):
        s.move([10, 10, 10, 10])


def test_a_lost_set_speed_is_sent_again_after_the_error(servos):
    """A Set Speed packet lost to a bad byte: the error is named (not "still moving"), and
    the next move sends the speed again instead of trusting the array's cache."""
    emu = servos.emulator
    servos.move([0, 0, 0, 0])
    rpm = 25.0 / 0.64 / 6.0 * 4  # 4 speed units
    emu.inject("drop_byte")  # the first byte of the first Set Speed never arrives
    with pytest.raises(MaestroError, match="serial protocol error"):
        servos.move([90, 90, 90, 90], speed_rpm=rpm, wait=True)
    servos.move([90, 90, 90, 90], speed_rpm=rpm, wait=True)
    assert [emu.speed_units(ch) for ch in range(4)] == [4, 4, 4, 4]
    assert servos.pulses_us() == pytest.approx(servos.pulses_for([90] * 4))


# -- 4. a single timeout in a long run is retried; the final error says what had worked ------


def test_a_single_timeout_during_a_long_host_stepped_move_is_retried(servos):
    """Before: one lost reply in a 50 Hz stream ended the move with SerialTimeoutError."""
    emu = servos.emulator
    servos.move([0, 0, 0, 0])
    n = {"ticks": 0}

    def on_tick(t_s):
        n["ticks"] += 1
        if n["ticks"] in (40, 200, 400):
            emu.inject("drop_reply")

    servos.move([180, 180, 180, 180], speed_rpm=2.0, on_tick=on_tick)
    assert servos.pulses_us() == pytest.approx(servos.pulses_for([180] * 4))
    assert emu.fault_counts["drop_reply"] == 3 and servos.maestro.stats.timeouts == 3


def test_a_dead_line_gives_up_after_bounded_tries_saying_what_had_worked(servos):
    emu = servos.emulator
    for k in range(20):
        servos.move([k, k, k, k])
    ok = servos.maestro.stats.exchanges_ok
    emu.inject("drop_reply", 1000)
    with pytest.raises(SerialTimeoutError) as info:
        servos.positions_deg()
    msg = str(info.value)
    assert "no valid reply from the Maestro" in msg and "after 3 tries" in msg
    assert f"{ok} exchanges had succeeded in this run" in msg
    assert "wrong protocol" not in msg  # the settings worked all along
    assert "USB cable" in msg


# -- 1. a stop cannot be cut in half by a second signal --------------------------------------


class SignallingEmulator(MaestroEmulator):
    """Raises ``sig`` in this process when the armed command byte arrives (a second Ctrl-C
    or SIGTERM while the servos are being stopped)."""

    arm: tuple[int, int] | None = None  # (command byte, signal)

    def process(self, data):
        if self.arm is not None and self.arm[0] in data:
            sig, self.arm = self.arm[1], None
            out = super().process(data)
            signal.raise_signal(sig)
            return out
        return super().process(data)


def signalling_servos(rig, clock):
    from hsa_cli.hardware.maestro import Maestro
    from hsa_cli.hardware.servos import ServoArray, sim_home_us
    from hsa_cli.sim.serial_sim import register_emulator

    emu = SignallingEmulator(clock, home_us=sim_home_us(rig))
    s = ServoArray(Maestro(register_emulator(emu)), rig, clock)
    s.emulator = emu
    return s, emu


def test_a_second_ctrl_c_during_stop_does_not_skip_the_stop(rig):
    """Before: the second KeyboardInterrupt came out of the first Get Position and the hold
    was never sent; the Maestro drove on to the old target."""
    clock = FastClock()
    s, emu = signalling_servos(rig, clock)
    s.move([0, 0, 0, 0])
    s.maestro.set_speed(0, 1)
    s.maestro.set_target(0, s.pulses_for([180, 0, 0, 0])[0])
    clock.sleep(0.5)
    emu.arm = (m.CMD_GET_POSITION, signal.SIGINT)
    with pytest.raises(KeyboardInterrupt):
        s.stop("hold")  # the deferred Ctrl-C comes out after the stop has been sent
    assert emu.arm is None  # the signal did arrive during the stop
    assert emu.commands.count(m.CMD_SET_TARGET) == 1 + 4  # the hold of channels 0..3
    assert emu.target_us(0) == emu.position_us(0) < 1500
    assert not emu.moving


def test_a_second_signal_during_the_interrupt_stop_of_a_motion(rig):
    """Ctrl-C while waiting on the Maestro's ramp, then SIGINT again at the stop's first
    read: the stop still completes (before: the ramp ran on to 90 deg)."""
    emu_box = {}

    class Interrupting(FastClock):
        n = 0

        def sleep(self, dt_s):
            self.n += 1
            if self.n == 10:
                emu_box["emu"].arm = (m.CMD_GET_POSITION, signal.SIGINT)
                raise KeyboardInterrupt  # the first Ctrl-C, in the middle of the ramp
            super().sleep(dt_s)

    clock = Interrupting()
    s, emu = signalling_servos(rig, clock)
    emu_box["emu"] = emu
    s.move([0, 0, 0, 0])
    with pytest.raises(KeyboardInterrupt):
        s.move([90, 90, 90, 90], speed_rpm=25.0 / 0.64 / 6.0, wait=True)
    assert emu.arm is None  # the second signal did arrive during the stop
    assert all(emu.target_us(ch) == emu.position_us(ch) for ch in range(4))
    assert not emu.moving
    assert np.all(s.positions_deg() < 45)


def test_deferred_signals_are_delivered_after_the_block():
    from hsa_cli.hardware.servos import stop_signals_deferred

    seen = []
    with pytest.raises(KeyboardInterrupt), stop_signals_deferred() as got:
        signal.raise_signal(signal.SIGINT)
        signal.raise_signal(signal.SIGINT)  # twice: delivered once
        assert got == [signal.SIGINT, signal.SIGINT]
        seen.append("block done")
    assert seen == ["block done"]
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler


# -- 5. a seeded campaign: nothing outside the window ever reaches the Maestro --------------


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_seeded_fault_campaign_keeps_every_pulse_in_the_window(rig, seed):
    r = dataclasses.replace(rig, maestro_crc=True)  # garbled bytes to the Maestro: CRC
    s = open_servos("sim", r, FastClock())
    emu = s.emulator
    emu.set_fault_rates(
        {
            "garbled_byte": 0.0002,
            "drop_byte": 0.0001,
            "bit_flip": 0.002,
            "drop_reply": 0.002,
            "timeout": 0.001,
            "delay_reply": 0.001,
        },
        seed=seed,
    )
    rng = np.random.default_rng(seed)
    done = faults = 0
    speeds = [None, 6.5, 20.0, 3.0]  # full, Maestro limit (1 and 3 units), host-stepped
    for _ in range(40):
        theta = rng.uniform(0, 180, 4)
        try:
            s.move(theta, speed_rpm=speeds[int(rng.integers(4))], wait=True)
            state = s.positions_deg()
            s.check_errors()
        except (MaestroError, SerialTimeoutError):
            faults += 1
            continue
        done += 1
        assert np.all((state >= -16.3) & (state <= 195.7))  # the window, never garbage
    assert sum(emu.fault_counts.values()) > 0 and done > 20
    assert outside_window(r, emu) == []
    for srv in r.servos:  # every target ever received, not only those still in the log
        lo, hi = emu.pulse_range_us[srv.channel]
        assert srv.pulse_min_us <= lo <= hi <= srv.pulse_max_us
    assert s.maestro.stats.exchanges_ok > 1000
