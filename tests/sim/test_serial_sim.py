"""The emulator reached by the real driver: hsasim:// URLs and a pseudo-terminal."""

from __future__ import annotations

import pytest
import serial

from hsa_cli.clock import FastClock
from hsa_cli.errors import HardwareError, SerialTimeoutError
from hsa_cli.hardware.maestro import Maestro
from hsa_cli.sim.maestro_emulator import MaestroEmulator
from hsa_cli.sim.serial_sim import PtyBridge, register_emulator, unregister_emulator


def test_url_handler_with_plain_pyserial():
    emu = MaestroEmulator(FastClock())
    url = register_emulator(emu, name="plain-test")
    assert url == "hsasim://plain-test"
    port = serial.serial_for_url(url, timeout=0.1)
    port.write(bytes.fromhex("84 00 70 2E 90 00"))
    assert port.in_waiting == 2
    assert port.read(2) == bytes.fromhex("70 17")
    assert port.read(1) == b""  # nothing more will come: no wall-clock wait
    port.close()


def test_url_port_of_a_vanished_device_hands_out_what_came_then_fails():
    """protocol_hsasim reads the device's ``vanished`` (protocols.EmulatedDevice): bytes
    already received are still read, then a read fails as pyserial's does on an unplugged
    USB device; a write fails at once."""
    emu = MaestroEmulator(FastClock())
    port = serial.serial_for_url(register_emulator(emu), timeout=0.1)
    port.write(bytes.fromhex("90 00"))  # Get Position: a 2-byte reply waits
    emu.vanish()
    assert port.read(2) != b""
    with pytest.raises(serial.SerialException, match="readiness to read but returned no data"):
        port.read(1)
    with pytest.raises(serial.SerialException):
        port.write(bytes.fromhex("90 00"))
    port.close()


def test_registered_names_are_unique_and_unregister():
    a = register_emulator(MaestroEmulator(FastClock()))
    b = register_emulator(MaestroEmulator(FastClock()))
    assert a != b
    unregister_emulator(a)
    with pytest.raises(serial.SerialException, match="no simulated Maestro"):
        serial.serial_for_url(a)
    with pytest.raises(HardwareError, match="cannot open"):
        Maestro("hsasim://never-registered")


def test_dropped_reply_is_timeout_through_url():
    emu = MaestroEmulator(FastClock())
    mae = Maestro(register_emulator(emu))
    emu.drop_replies(1)
    assert mae.get_moving_state() is False  # one lost reply costs one retry
    assert mae.stats.timeouts == 1 and mae.stats.retries == 1
    emu.inject("drop_reply", 100)  # a line that stays dead: bounded tries, then an error
    with pytest.raises(SerialTimeoutError, match="Get Moving State after 3 tries .*got 0 of 1"):
        mae.get_moving_state()
    emu.clear_faults()
    assert mae.get_moving_state() is False  # the link recovers


def test_vanished_port_through_url():
    emu = MaestroEmulator(FastClock())
    mae = Maestro(register_emulator(emu))
    emu.vanish()
    with pytest.raises(HardwareError, match="Set Target: port .* failed"):
        mae.set_target(0, 1500)
    mae.close()
    mae.close()


def test_connect_clears_stale_bytes():
    emu = MaestroEmulator(FastClock())
    url = register_emulator(emu)
    port = serial.serial_for_url(url)
    port.write(bytes.fromhex("A1"))  # an unread reply sits in the buffer
    port.close()
    mae = Maestro(url)
    mae.set_target(0, 1500)
    assert mae.get_position(0) == 1500.0


def test_pty_bridge_real_device_path_both_protocols():
    clock = FastClock()
    emu = MaestroEmulator(clock, crc=True)
    with PtyBridge(emu) as bridge:
        assert bridge.port.startswith("/dev/")
        with Maestro(bridge.port, protocol="pololu", crc=True, timeout_s=2.0) as mae:
            mae.set_target(0, 1500)
            mae.set_speed(0, 10)
            mae.set_target(0, 1600)
            # Commands without a reply are applied when the bridge reads them: a query is
            # the barrier that makes sure the emulator has seen them before time moves.
            assert mae.get_moving_state()
            clock.sleep(0.1)
            assert mae.get_position(0) == pytest.approx(1525.0)
            assert mae.get_moving_state()
            assert not mae.get_errors()
        # The bridge keeps serving after a client closes.
        with Maestro(bridge.port, crc=True, timeout_s=2.0) as mae:
            assert mae.get_position(0) == pytest.approx(1525.0)


def test_pty_bridge_dropped_reply_times_out():
    emu = MaestroEmulator(FastClock())
    with PtyBridge(emu) as bridge, Maestro(bridge.port, timeout_s=0.05) as mae:
        emu.drop_replies(1)
        errs = mae.get_errors()  # retried; but the lost answer had cleared the register
        assert errs.lost and errs.bits == 0 and bool(errs)
        assert "lost reply to Get Errors" in errs.describe()
        emu.inject("drop_reply", 100)
        with pytest.raises(SerialTimeoutError, match="Get Errors after 3 tries"):
            mae.get_errors()


def test_pty_bridge_vanish_closes_line():
    emu = MaestroEmulator(FastClock())
    with PtyBridge(emu) as bridge, Maestro(bridge.port, timeout_s=0.5) as mae:
        emu.vanish()
        with pytest.raises(HardwareError):  # a short read or an I/O error
            mae.get_errors()
        assert isinstance(bridge.error, serial.SerialException)


def test_pty_bridge_late_reply_does_not_shift_later_replies():
    """A reply that comes after the driver gave up on it (a real device path, real reads)
    arrives in front of the resync's Get Errors answer; every later reply is still right."""
    emu = MaestroEmulator(FastClock())
    with PtyBridge(emu) as bridge, Maestro(bridge.port, timeout_s=0.05) as mae:
        mae.set_target(0, 1500)
        mae.set_target(1, 1600)
        emu.inject("delay_reply")
        assert mae.get_position(0) == 1500.0
        assert mae.stats.timeouts == 1 and mae.stats.retries == 1
        for _ in range(3):
            assert (mae.get_position(0), mae.get_position(1)) == (1500.0, 1600.0)
        assert not mae.get_errors()
