"""Maestro protocol frames (byte-exact, from Pololu's guide) and the pyserial driver."""

from __future__ import annotations

import threading

import pytest
import serial

from hsa_cli.clock import FastClock
from hsa_cli.errors import HardwareError, InputError, SerialTimeoutError
from hsa_cli.hardware import maestro as m
from hsa_cli.hardware.maestro import Maestro, MaestroErrors
from hsa_cli.sim.maestro_emulator import MaestroEmulator
from hsa_cli.sim.serial_sim import register_emulator


def h(s: str) -> bytes:
    return bytes.fromhex(s)


# -- frames -------------------------------------------------------------------------------


def test_set_target_compact_matches_guide():
    assert m.set_target_frame(0, 1500) == h("84 00 70 2E")


def test_set_target_pololu_matches_guide():
    assert m.set_target_frame(0, 1500, protocol="pololu") == h("AA 0C 04 00 70 2E")


def test_crc7_guide_example():
    assert m.crc7(h("83 01")) == 0x17
    assert m.frame(0x83, h("01"), crc=True) == h("83 01 17")


def test_crc_covers_whole_pololu_packet():
    f = m.set_target_frame(0, 1500, protocol="pololu", crc=True)
    assert f[:-1] == h("AA 0C 04 00 70 2E")
    assert f[-1] == m.crc7(h("AA 0C 04 00 70 2E"))
    assert f[-1] < 0x80


def test_other_device_number():
    assert m.set_target_frame(1, 1000, protocol="pololu", device_number=5) == h(
        "AA 05 04 01 20 1F"
    )  # 4000 quarter-us = 0x0FA0 -> 0x20, 0x1F


def test_set_speed_and_acceleration_frames():
    # Guide example: speed 140 on channel 5 -> 0x87, 0x05, 0x0C, 0x01.
    assert m.set_speed_frame(5, 140) == h("87 05 0C 01")
    assert m.set_acceleration_frame(5, 255) == h("89 05 7F 01")
    assert m.set_speed_frame(5, 140, protocol="pololu") == h("AA 0C 07 05 0C 01")
    with pytest.raises(InputError):
        m.set_acceleration_frame(0, 256)


def test_multiple_targets_get_and_home_frames():
    assert m.set_multiple_targets_frame(2, [1500, 1000]) == h("9F 02 02 70 2E 20 1F")
    assert m.set_multiple_targets_frame(0, [1500], protocol="pololu") == h("AA 0C 1F 01 00 70 2E")
    assert m.get_position_frame(3) == h("90 03")
    assert m.get_moving_state_frame() == h("93")
    assert m.get_errors_frame() == h("A1")
    assert m.go_home_frame() == h("A2")
    assert m.get_errors_frame(protocol="pololu") == h("AA 0C 21")


def test_14bit_split_and_quarter_us():
    for v in (0, 1, 127, 128, 6000, 16383):
        lo, hi = m.split_14bit(v)
        assert lo < 0x80 and hi < 0x80
        assert m.join_14bit(lo, hi) == v
    assert m.quarter_us_from_us(1500.1) == 6000
    assert m.quarter_us_from_us(1500.2) == 6001
    with pytest.raises(InputError):
        m.split_14bit(16384)
    with pytest.raises(InputError):
        m.quarter_us_from_us(5000)
    with pytest.raises(InputError):
        m.set_target_frame(128, 1500)
    with pytest.raises(InputError):
        m.frame(0x84, protocol="mini-ssc")


def test_speed_unit_conversions():
    assert abs(m.US_PER_S_PER_SPEED_UNIT - 25.0) < 1e-9
    assert abs(m.US_PER_S2_PER_ACCEL_UNIT - 312.5) < 1e-9
    assert m.speed_units_from_us_per_s(50.0) == pytest.approx(2.0)
    assert m.us_per_s_from_speed_units(4) == pytest.approx(100.0)


@pytest.mark.parametrize(
    "bit,name",
    [
        (0, "serial signal error"),
        (1, "serial overrun error"),
        (2, "serial buffer full"),
        (3, "serial CRC error"),
        (4, "serial protocol error"),
        (5, "serial timeout"),
        (6, "script stack error"),
        (7, "script call stack error"),
        (8, "script program counter error"),
    ],
)
def test_every_error_bit_decoded(bit, name):
    e = MaestroErrors(1 << bit)
    assert e and e.names == [name]
    assert f"(bit {bit})" in e.describe() and name in e.describe()


def test_error_register_combinations():
    e = MaestroErrors(0x0018)
    assert e.names == ["serial CRC error", "serial protocol error"]
    assert not MaestroErrors(0)
    assert MaestroErrors(0).describe() == "no errors"
    assert MaestroErrors(1 << 12).names == ["bit 12"]


# -- driver against a scripted port -------------------------------------------------------


class ScriptedPort:
    """A pyserial-like port: records writes, replies from a queue, can fail on demand."""

    def __init__(self, replies=(), written_count=None, fail=None):
        self.written = bytearray()
        self.replies = bytearray(b"".join(replies))
        self.calls: list[str] = []
        self.written_count = written_count
        self.fail = fail
        self.kwargs = {}

    def write(self, data):
        self.calls.append("write")
        if self.fail:
            raise self.fail
        self.written += data
        return len(data) if self.written_count is None else self.written_count

    def flush(self):
        pass

    def read(self, n):
        self.calls.append("read")
        out = bytes(self.replies[:n])
        del self.replies[:n]
        return out

    def reset_input_buffer(self):
        self.calls.append("reset_input_buffer")

    def close(self):
        self.calls.append("close")


def make(port, **kw):
    def factory(url, **kwargs):
        port.kwargs = kwargs
        return port

    return Maestro("fake://", serial_factory=factory, **kw)


def test_connect_clears_input_and_sets_timeouts():
    port = ScriptedPort()
    make(port, timeout_s=0.25)
    assert port.calls == ["reset_input_buffer"]
    assert port.kwargs["timeout"] == 0.25 and port.kwargs["write_timeout"] == 0.25


def test_driver_sends_exact_bytes_both_protocols_and_crc():
    port = ScriptedPort()
    mae = make(port)
    mae.set_target(0, 1500)
    mae.set_speed(1, 3)
    mae.set_acceleration(1, 0)
    mae.set_multiple_targets(0, [1500, 1500])
    mae.go_home()
    assert bytes(port.written) == h("84 00 70 2E 87 01 03 00 89 01 00 00 9F 02 00 70 2E 70 2E A2")
    port2 = ScriptedPort()
    mae2 = make(port2, protocol="pololu", crc=True)
    mae2.set_target(0, 1500)
    body = h("AA 0C 04 00 70 2E")
    assert bytes(port2.written) == body + bytes((m.crc7(body),))


def test_replies_decoded():
    port = ScriptedPort([h("70 17"), h("01"), h("00"), h("18 01")])
    mae = make(port)
    assert mae.get_position(0) == 0x1770 / 4  # 8-bit low/high reply, quarter-us
    assert mae.get_moving_state() is True
    assert mae.get_moving_state() is False
    errs = mae.get_errors()
    assert errs.bits == 0x0118
    assert "script program counter error" in errs.names


def test_short_read_is_timeout_naming_command():
    mae = make(ScriptedPort([h("70")]), retries=0)
    with pytest.raises(SerialTimeoutError, match="Get Position after 1 try .*got 1 of 2"):
        mae.get_position(0)
    mae = make(ScriptedPort())
    with pytest.raises(
        SerialTimeoutError,
        match="to Get Errors after 3 tries.*no exchange has "
        "succeeded on this port yet .*CRC setting",
    ):
        mae.get_errors()


def test_write_timeouts():
    mae = make(ScriptedPort(fail=serial.SerialTimeoutException("Write timeout")))
    with pytest.raises(SerialTimeoutError, match="Set Target: write .* timed out"):
        mae.set_target(0, 1500)
    mae = make(ScriptedPort(written_count=2))
    with pytest.raises(SerialTimeoutError, match="wrote 2 of 4"):
        mae.set_target(0, 1500)


def test_port_failures_are_hardware_errors():
    mae = make(ScriptedPort(fail=serial.SerialException("device disconnected")))
    with pytest.raises(HardwareError, match="Go Home: port .* failed"):
        mae.go_home()
    with pytest.raises(HardwareError, match="cannot open Maestro port"):
        Maestro("/dev/does-not-exist-hsa")


def test_garbled_moving_state_detected():
    mae = make(ScriptedPort([h("55")]), retries=0)
    with pytest.raises(SerialTimeoutError, match="garbled reply 55: moving state 0x55 is not 0"):
        mae.get_moving_state()
    # With retries (the default) the garbled reply is asked again after a Get Errors.
    port = ScriptedPort([h("55"), h("00 00"), h("01")])
    mae = make(port)
    assert mae.get_moving_state() is True
    assert mae.stats.garbled == 1 and mae.stats.retries == 1
    assert bytes(port.written) == h("93 A1 93")


class DevicePort:
    """A port that answers Get Position like a device: the reply is queued when the command
    is written, so a read cut short by a signal leaves it on the line."""

    def __init__(self, positions_q):
        self.positions_q = positions_q
        self.rx = bytearray()
        self.interrupt_next_read = False
        self.timeout = 0.5

    def write(self, data):
        if data[0] == m.CMD_GET_POSITION:
            q = self.positions_q[data[1]]
            self.rx += bytes((q & 0xFF, q >> 8))
        elif data[0] == m.CMD_GET_ERRORS:
            self.rx += b"\x00\x00"
        return len(data)

    def flush(self):
        pass

    def read(self, n):
        if self.interrupt_next_read:
            self.interrupt_next_read = False
            raise KeyboardInterrupt  # SIGTERM -> Terminated in the middle of the read
        out = bytes(self.rx[:n])
        del self.rx[:n]
        return out

    def reset_input_buffer(self):
        pass  # the late reply has not arrived yet when this runs

    def close(self):
        pass


def test_reply_of_an_interrupted_exchange_does_not_shift_the_next_replies():
    """Before: SIGTERM during a Get Position left its reply on the line, so the stop's
    reads took channel 0's reply for channel 1's (and held servo B at servo A's pulse)."""
    port = DevicePort({0: 5771, 1: 6218})
    mae = make_port(port)
    port.interrupt_next_read = True
    with pytest.raises(KeyboardInterrupt):
        mae.get_position(0)
    assert mae.get_position(1) == 6218 / 4
    assert mae.get_position(0) == 5771 / 4


def make_port(port, **kw):
    return Maestro("fake://", serial_factory=lambda url, **kwargs: port, **kw)


def test_close_idempotent_and_context_manager():
    port = ScriptedPort()
    with make(port) as mae:
        pass
    mae.close()
    assert port.calls.count("close") == 1
    assert mae.closed
    with pytest.raises(HardwareError, match="closed"):
        mae.set_target(0, 1500)


def test_bad_settings_refused():
    with pytest.raises(InputError):
        make(ScriptedPort(), protocol="ascii")
    with pytest.raises(InputError):
        make(ScriptedPort(), device_number=200)
    with pytest.raises(InputError):
        make(ScriptedPort(), timeout_s=0)


# -- driver against the emulator ----------------------------------------------------------


@pytest.mark.parametrize(
    "protocol,crc", [("compact", False), ("compact", True), ("pololu", False), ("pololu", True)]
)
def test_driver_round_trip_with_emulator(protocol, crc):
    clock = FastClock()
    emu = MaestroEmulator(clock, crc=crc)
    with Maestro(register_emulator(emu), protocol=protocol, crc=crc) as mae:
        mae.set_target(2, 1500)
        mae.set_speed(2, 10)
        mae.set_target(2, 1600)
        assert mae.get_moving_state()
        clock.sleep(0.2)  # 20 ticks x 10 q-us = 50 us
        assert mae.get_position(2) == pytest.approx(1550.0)
        clock.sleep(1.0)
        assert mae.get_position(2) == 1600.0 and not mae.get_moving_state()
        assert not mae.get_errors()


def test_thread_safety_replies_never_interleave():
    clock = FastClock()
    emu = MaestroEmulator(clock)
    mae = Maestro(register_emulator(emu))
    for ch in range(6):
        mae.set_target(ch, 1000 + 100 * ch)
    bad: list[str] = []

    def worker(ch):
        for _ in range(100):
            p = mae.get_position(ch)
            if p != 1000 + 100 * ch:
                bad.append(f"ch{ch}={p}")

    threads = [threading.Thread(target=worker, args=(ch,)) for ch in range(6)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert bad == []
