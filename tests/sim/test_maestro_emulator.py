"""The Maestro emulator: parsing like the firmware, error register, ramps, faults."""

from __future__ import annotations

import pytest
import serial

from hsa_cli.clock import FastClock
from hsa_cli.hardware import maestro as m
from hsa_cli.sim.maestro_emulator import MaestroEmulator


def h(s: str) -> bytes:
    return bytes.fromhex(s)


def errors(emu) -> int:
    r = emu.process(m.get_errors_frame())
    return r[0] | r[1] << 8


def position_q(emu, ch, **framing) -> int:
    r = emu.process(m.get_position_frame(ch, **framing))
    return r[0] | r[1] << 8


@pytest.fixture
def clock():
    return FastClock()


def test_set_target_and_get_position_guide_bytes(clock):
    emu = MaestroEmulator(clock)
    assert emu.process(h("84 00 70 2E")) == b""
    assert emu.process(h("90 00")) == h("70 17")  # 6000 quarter-us, 8-bit low/high
    assert emu.position_us(0) == 1500.0 and emu.target_us(0) == 1500.0


def test_pololu_protocol_and_device_number(clock):
    emu = MaestroEmulator(clock, device_number=12)
    emu.process(h("AA 0C 04 01 70 2E"))
    assert emu.target_us(1) == 1500.0
    # Another device's packet is ignored without an error.
    assert emu.process(h("AA 05 04 01 20 1F")) == b""
    assert emu.target_us(1) == 1500.0
    assert emu.process(h("AA 0C 10 01")) == h("70 17")
    assert errors(emu) == 0


def test_both_protocols_mixed_in_one_stream(clock):
    emu = MaestroEmulator(clock)
    out = emu.process(
        m.set_target_frame(0, 1200)
        + m.get_position_frame(0, protocol="pololu")
        + m.get_moving_state_frame()
    )
    assert out == bytes((0xC0, 0x12, 0x00))


def test_crc_mode_accepts_good_and_flags_bad(clock):
    emu = MaestroEmulator(clock, crc=True, home_us=None)
    emu.process(m.set_target_frame(0, 1500, crc=True))
    assert emu.target_us(0) == 1500.0
    bad = bytearray(m.set_target_frame(0, 1700, crc=True))
    bad[-1] ^= 0x01
    emu.process(bytes(bad))
    assert emu.target_us(0) == 1500.0  # packet ignored
    r = emu.process(m.get_errors_frame(crc=True))
    assert (r[0] | r[1] << 8) == m.ERR_SERIAL_CRC
    r = emu.process(m.get_errors_frame(crc=True))
    assert r == h("00 00")  # the read cleared it


def test_crc_error_bit_value(clock):
    emu = MaestroEmulator(clock, crc=True)
    emu.process(h("84 00 70 2E 00"))  # wrong CRC byte
    r = emu.process(m.get_errors_frame(crc=True))
    assert (r[0] | r[1] << 8) == m.ERR_SERIAL_CRC


def test_reading_errors_clears_register(clock):
    emu = MaestroEmulator(clock)
    emu.process(h("05"))  # stray data byte
    assert errors(emu) == m.ERR_SERIAL_PROTOCOL
    assert errors(emu) == 0


@pytest.mark.parametrize(
    "data",
    [
        h("05"),  # data byte with no command
        h("80"),  # unknown command byte
        h("84 00 90 00"),  # Set Target interrupted by Get Position
        h("AA 84 00 70 2E"),  # Pololu packet interrupted before its device number
        h("84 20 70 2E"),  # channel 32 does not exist on a Mini Maestro 12
        h("9F 00 00"),  # Set Multiple Targets with a count of zero
    ],
)
def test_protocol_errors(clock, data):
    emu = MaestroEmulator(clock)
    emu.process(data)
    assert errors(emu) & m.ERR_SERIAL_PROTOCOL


def test_errors_send_channels_home(clock):
    emu = MaestroEmulator(clock, n_channels=4, home_us=[1400.0, 0.0, None, 1600.0])
    emu.process(m.set_multiple_targets_frame(0, [1500, 1500, 1500, 1500]))
    emu.process(h("05"))  # protocol error
    assert [emu.target_us(c) for c in range(4)] == [1400.0, 0.0, 1500.0, 1600.0]
    assert emu.position_us(1) == 0.0  # "Off": no pulses


def test_go_home_command(clock):
    emu = MaestroEmulator(clock, n_channels=2, home_us=[1450.0, None])
    emu.process(m.set_multiple_targets_frame(0, [1500, 1500]))
    emu.process(m.go_home_frame())
    assert emu.target_us(0) == 1450.0 and emu.target_us(1) == 1500.0
    assert errors(emu) == 0  # Go Home is not an error


def test_targets_clamped_to_channel_range(clock):
    emu = MaestroEmulator(clock, range_us=(1000.0, 2000.0))
    emu.process(m.set_target_frame(0, 3000))
    assert emu.target_us(0) == 2000.0
    emu.process(m.set_target_frame(0, 0))
    assert emu.target_us(0) == 0.0 and emu.position_us(0) == 0.0


def test_speed_ramp_in_maestro_units(clock):
    emu = MaestroEmulator(clock)
    emu.process(m.set_target_frame(0, 1500))  # from off: immediate
    assert emu.position_us(0) == 1500.0
    emu.process(m.set_speed_frame(0, 4))  # 4 quarter-us per 10 ms = 100 us/s
    emu.process(m.set_target_frame(0, 1600))
    assert emu.moving
    clock.sleep(0.5)
    assert emu.position_us(0) == pytest.approx(1550.0)
    assert emu.process(m.get_moving_state_frame()) == b"\x01"
    assert position_q(emu, 0) == 6200
    clock.sleep(0.6)
    assert emu.position_us(0) == 1600.0
    assert emu.process(m.get_moving_state_frame()) == b"\x00"


def test_acceleration_ramp_trapezoid(clock):
    emu = MaestroEmulator(clock)
    emu.process(m.set_target_frame(0, 1000))
    emu.process(m.set_acceleration_frame(0, 8))  # +1 quarter-us/tick every tick
    emu.process(m.set_target_frame(0, 2000))
    clock.sleep(0.1)  # 10 ticks: 1+2+...+10 = 55 quarter-us
    assert emu.position_us(0) == pytest.approx(1000 + 55 / 4)
    # Symmetric accelerate/decelerate: it arrives and stops exactly on the target.
    for _ in range(200):
        clock.sleep(0.05)
    assert emu.position_us(0) == 2000.0 and not emu.moving
    # Reaching 1000 us (4000 q) at a=1 q/tick^2 takes about 2*sqrt(4000) = 126 ticks.
    emu.process(m.set_target_frame(0, 1000))
    clock.sleep(1.0)
    assert emu.moving
    clock.sleep(0.5)
    assert not emu.moving and emu.position_us(0) == 1000.0


def test_speed_limit_caps_accelerated_ramp(clock):
    emu = MaestroEmulator(clock)
    emu.process(m.set_target_frame(0, 1000))
    emu.process(m.set_speed_frame(0, 2))
    emu.process(m.set_acceleration_frame(0, 255))
    emu.process(m.set_target_frame(0, 2000))
    clock.sleep(1.0)  # capped at 2 q/tick -> 200 q in 100 ticks (minus the ramp-up)
    assert 1000 + 195 / 4 <= emu.position_us(0) <= 1000 + 200 / 4


def test_multiple_targets_and_micro_maestro(clock):
    emu = MaestroEmulator(clock)
    emu.process(m.set_multiple_targets_frame(3, [1100, 1200, 1300]))
    assert [emu.target_us(c) for c in (3, 4, 5)] == [1100.0, 1200.0, 1300.0]
    micro = MaestroEmulator(clock, n_channels=6, multiple_targets=False)
    micro.process(m.set_multiple_targets_frame(0, [1100]))
    assert errors(micro) & m.ERR_SERIAL_PROTOCOL


def test_serial_timeout_error(clock):
    emu = MaestroEmulator(clock, n_channels=1, home_us=1234.0, serial_timeout_s=1.0)
    emu.process(m.set_target_frame(0, 1500))
    clock.sleep(0.5)
    emu.process(m.set_target_frame(0, 1500))
    clock.sleep(0.9)
    assert emu.target_us(0) == 1500.0
    clock.sleep(0.2)
    assert emu.position_us(0) == 1234.0
    assert errors(emu) & m.ERR_SERIAL_TIMEOUT


def test_injected_errors(clock):
    emu = MaestroEmulator(clock)
    emu.inject_errors(m.ERR_SCRIPT_STACK | m.ERR_SERIAL_OVERRUN)
    assert errors(emu) == 0x42


def test_fault_dropped_and_garbled_replies(clock):
    emu = MaestroEmulator(clock)
    emu.process(m.set_target_frame(0, 1500))
    emu.drop_replies(1)
    assert emu.process(m.get_position_frame(0)) == b""
    assert emu.process(m.get_position_frame(0)) == h("70 17")
    emu.garble_replies(1)
    assert emu.process(m.get_position_frame(0)) == bytes((0x70 ^ 0x55, 0x17 ^ 0x55))
    assert emu.process(m.get_position_frame(0)) == h("70 17")


def test_fault_garbled_input_with_crc(clock):
    emu = MaestroEmulator(clock, crc=True)
    emu.garble_input(1, mask=0x01)
    emu.process(m.set_target_frame(0, 1500, crc=True))  # first byte 0x84 -> 0x85: unknown
    assert emu.target_us(0) == 0.0
    r = emu.process(m.get_errors_frame(crc=True))
    assert (r[0] | r[1] << 8) & (m.ERR_SERIAL_PROTOCOL | m.ERR_SERIAL_CRC)


def test_fault_vanished_port(clock):
    emu = MaestroEmulator(clock)
    emu.vanish()
    with pytest.raises(serial.SerialException):
        emu.process(m.get_errors_frame())


def test_rx_log_and_commands_recorded(clock):
    emu = MaestroEmulator(clock)
    emu.process(h("84 00 70 2E A1"))
    assert bytes(emu.rx_log) == h("84 00 70 2E A1")
    assert emu.commands == [0x84, 0xA1]


def test_split_packets_across_calls(clock):
    emu = MaestroEmulator(clock)
    for b in h("AA 0C 04 00 70 2E"):
        emu.process(bytes((b,)))
    assert emu.target_us(0) == 1500.0 and errors(emu) == 0


# -- properties ---------------------------------------------------------------------------

from hypothesis import given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402


@settings(max_examples=150, deadline=None)
@given(
    channel=st.integers(0, 11),
    pulse=st.floats(992, 2000),
    protocol=st.sampled_from(["compact", "pololu"]),
    crc=st.booleans(),
)
def test_any_driver_frame_parses_to_its_target(channel, pulse, protocol, crc):
    emu = MaestroEmulator(FastClock(), crc=crc)
    emu.process(m.set_target_frame(channel, pulse, protocol=protocol, crc=crc))
    assert emu.target_us(channel) == round(pulse * 4) / 4
    r = emu.process(m.get_errors_frame(protocol=protocol, crc=crc))
    assert r == b"\x00\x00"


@settings(max_examples=150, deadline=None)
@given(noise=st.binary(max_size=64), crc=st.booleans())
def test_garbage_never_crashes_and_parser_resynchronises(noise, crc):
    emu = MaestroEmulator(FastClock(), crc=crc)
    emu.process(noise)
    # A command byte always starts a fresh packet, so the next good frames work (limits
    # off first: the noise may have set some, and then the output would ramp).
    emu.process(m.set_speed_frame(5, 0, crc=crc) + m.set_acceleration_frame(5, 0, crc=crc))
    emu.process(m.set_target_frame(5, 1234.5, crc=crc))
    assert emu.target_us(5) == 1234.5
    emu.process(m.get_errors_frame(crc=crc))  # clear whatever the noise caused
    assert emu.process(m.get_position_frame(5, crc=crc)) == bytes((0x4A, 0x13))  # 4938 q-us


# -- the fault classes (docs/maestro.md, "Fault injection") ---------------------------------


def test_pulse_log_records_every_target_received(clock):
    emu = MaestroEmulator(clock, home_us=1500.0)
    emu.process(m.set_target_frame(1, 2500.0))  # logged as asked (the output is clamped)
    emu.process(m.set_multiple_targets_frame(2, [1400.0, 0.0]))
    emu.process(m.go_home_frame())  # home is not a target from the host: not logged
    assert [(t.channel, t.pulse_us) for t in emu.pulse_log] == [(1, 2500.0), (2, 1400.0), (3, 0.0)]
    assert emu.target_us(1) == 1500.0  # (gone home)
    assert emu.pulse_range_us == {1: (2500.0, 2500.0), 2: (1400.0, 1400.0)}  # 0 = off


def test_pulse_log_is_bounded_but_the_range_covers_every_target(clock):
    emu = MaestroEmulator(clock, pulse_log_max=100)
    for k in range(1000):
        emu.process(m.set_target_frame(0, 1000.0 + k))
    assert len(emu.pulse_log) <= 100 and emu.pulse_log[-1].pulse_us == 1999.0
    assert emu.pulses_received == 1000 and emu.pulse_range_us[0] == (1000.0, 1999.0)


def test_each_fault_kind_once(clock):
    emu = MaestroEmulator(clock)
    emu.process(m.set_target_frame(0, 1500))
    get = m.get_position_frame(0)
    emu.inject("bit_flip", bit=9)
    assert emu.process(get) == h("70 15")
    emu.inject("drop_reply")
    assert emu.process(get) == b""
    emu.inject("timeout")
    assert emu.process(get) == h("70")
    emu.inject("delay_reply")
    assert emu.process(get) == b""
    assert emu.process(get) == h("70 17 70 17")  # the late one first
    emu.inject("garbled_byte", mask=0x01)
    assert emu.process(get) == b""  # 0x91: unknown command, then a stray data byte
    assert errors(emu) == m.ERR_SERIAL_PROTOCOL
    emu.inject("drop_byte")
    assert emu.process(get) == b""  # 0x90 lost: the channel byte is a stray data byte
    assert errors(emu) == m.ERR_SERIAL_PROTOCOL
    emu.inject("vanish")
    assert emu.process(get) == b""
    with pytest.raises(serial.SerialException):
        emu.process(get)
    assert [f.kind for f in emu.fault_log] == [
        "bit_flip",
        "drop_reply",
        "timeout",
        "delay_reply",
        "garbled_byte",
        "drop_byte",
        "vanish",
    ]
    assert "70 17 -> 70 15" in emu.fault_log[0].detail


def test_seeded_fault_rates_repeat_exactly():
    def run(seed):
        emu = MaestroEmulator(FastClock())
        emu.process(m.set_target_frame(0, 1500))
        emu.set_fault_rates({"bit_flip": 0.1, "drop_reply": 0.1, "garbled_byte": 0.01}, seed=seed)
        replies = [emu.process(m.get_position_frame(0)) for _ in range(300)]
        return replies, [(f.kind, f.detail) for f in emu.fault_log]

    a, b, c = run(7), run(7), run(8)
    assert a == b and a != c
    counts = {k: sum(1 for kind, _ in a[1] if kind == k) for k in ("bit_flip", "drop_reply")}
    assert 10 < counts["bit_flip"] < 60 and 10 < counts["drop_reply"] < 60


def test_fault_api_refuses_unknown_kinds_and_rates(clock):
    emu = MaestroEmulator(clock)
    with pytest.raises(ValueError, match="expected one of garbled_byte"):
        emu.inject("cosmic_ray")
    with pytest.raises(ValueError, match="probability"):
        emu.set_fault_rates({"bit_flip": 2.0})
    emu.set_fault_rates({"drop_reply": 1.0})
    emu.clear_faults()
    assert emu.process(m.get_errors_frame()) == h("00 00")
