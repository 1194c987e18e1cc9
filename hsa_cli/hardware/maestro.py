"""Pololu Maestro serial protocol and a thin, careful driver on pyserial.

Protocol facts (Pololu Maestro Servo Controller User's Guide, section 5):

* Compact protocol: a command byte (MSB set) then data bytes (MSB clear), e.g. Set Target
  ``0x84, channel, target & 0x7F, (target >> 7) & 0x7F``. Targets, speeds and accelerations
  are 14-bit numbers sent low 7 bits first.
* Pololu protocol: ``0xAA, device_number, command & 0x7F, data...``; the device number
  (default 12) lets several Pololu devices share one serial line.
* CRC-7 (optional, must match the Maestro's "Enable CRC" setting): one byte appended to each
  command packet, polynomial x^7 + x^3 + 1 processed LSB-first (0x91 reflected form); the
  guide's example ``83 01`` has CRC ``17``. Replies never carry a CRC.
* Units: targets and positions in quarter-microseconds; speed in (0.25 us)/(10 ms);
  acceleration in (0.25 us)/(10 ms)/(80 ms); 0 means "no limit" for both.
* Replies: Get Position -> 2 bytes (low, high) quarter-us; Get Moving State -> 1 byte (0/1);
  Get Errors -> 2 bytes (low, high) error bits, and reading clears the register.

Frame builders are pure functions returning ``bytes`` (tests check them byte for byte);
``Maestro`` sends them through any pyserial URL or device path (``serial.serial_for_url``).
"""

from __future__ import annotations

import contextlib
import threading
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import serial

from hsa_cli.errors import HardwareError, InputError, SerialTimeoutError

try:  # pyserial's POSIX back-end lets termios.error (not an OSError) escape from flush()
    import termios

    _PORT_ERRORS: tuple[type[BaseException], ...] = (serial.SerialException, OSError,
                                                     termios.error)
except ImportError:  # pragma: no cover - Windows
    _PORT_ERRORS = (serial.SerialException, OSError)

# ---------------------------------------------------------------------------------------
# Command bytes (compact protocol; the Pololu protocol sends them with the MSB cleared)

CMD_SET_TARGET = 0x84
CMD_SET_SPEED = 0x87
CMD_SET_ACCELERATION = 0x89
CMD_GET_POSITION = 0x90
CMD_GET_MOVING_STATE = 0x93
CMD_SET_MULTIPLE_TARGETS = 0x9F  # Mini Maestro 12/18/24 only
CMD_GET_ERRORS = 0xA1
CMD_GO_HOME = 0xA2
POLOLU_START = 0xAA
DEFAULT_DEVICE_NUMBER = 12

CRC7_POLY = 0x91
MAX_14BIT = 0x3FFF
QUARTER_US_PER_US = 4

# Speed: one unit is 0.25 us per 10 ms = 25 us/s.
US_PER_S_PER_SPEED_UNIT = 0.25 / 0.010
# Acceleration: one unit is 0.25 us per 10 ms per 80 ms = 312.5 us/s^2.
US_PER_S2_PER_ACCEL_UNIT = 0.25 / 0.010 / 0.080
MAX_ACCELERATION = 255

# The error register's bits (guide section 4.e).
ERROR_BITS: dict[int, str] = {
    0: "serial signal error",
    1: "serial overrun error",
    2: "serial buffer full",
    3: "serial CRC error",
    4: "serial protocol error",
    5: "serial timeout",
    6: "script stack error",
    7: "script call stack error",
    8: "script program counter error",
}
ERR_SERIAL_SIGNAL = 1 << 0
ERR_SERIAL_OVERRUN = 1 << 1
ERR_SERIAL_BUFFER_FULL = 1 << 2
ERR_SERIAL_CRC = 1 << 3
ERR_SERIAL_PROTOCOL = 1 << 4
ERR_SERIAL_TIMEOUT = 1 << 5
ERR_SCRIPT_STACK = 1 << 6
ERR_SCRIPT_CALL_STACK = 1 << 7
ERR_SCRIPT_PROGRAM_COUNTER = 1 << 8

# ---------------------------------------------------------------------------------------
# Pure encoding helpers


def crc7(data: bytes | Sequence[int]) -> int:
    """CRC-7 of a Maestro command packet, as the guide's reference C code computes it."""
    crc = 0
    for byte in data:
        crc ^= byte
        for _ in range(8):
            if crc & 1:
                crc ^= CRC7_POLY
            crc >>= 1
    return crc


def split_14bit(value: int) -> bytes:
    """A 0..16383 value as the two data bytes (low 7 bits, high 7 bits)."""
    if not 0 <= value <= MAX_14BIT:
        raise InputError(f"value {value} does not fit the Maestro's 14 bits (0..16383)")
    return bytes((value & 0x7F, (value >> 7) & 0x7F))


def join_14bit(low: int, high: int) -> int:
    """Inverse of ``split_14bit``."""
    return (low & 0x7F) | ((high & 0x7F) << 7)


def quarter_us_from_us(pulse_us: float) -> int:
    """Pulse width in us to the Maestro's integer quarter-microseconds (rounded)."""
    q = round(float(pulse_us) * QUARTER_US_PER_US)
    if not 0 <= q <= MAX_14BIT:
        raise InputError(f"pulse {pulse_us} us is outside the Maestro's range 0..4095.75 us")
    return q


def _check_channel(channel: int) -> int:
    if isinstance(channel, bool) or not isinstance(channel, int) or not 0 <= channel <= 127:
        raise InputError(f"Maestro channel {channel!r} is not an integer 0..127")
    return channel


def frame(command: int, data: bytes = b"", *, protocol: str = "compact",
          device_number: int = DEFAULT_DEVICE_NUMBER, crc: bool = False) -> bytes:
    """One complete command packet: compact or Pololu framing, optional CRC-7 byte."""
    if protocol == "compact":
        packet = bytes((command,)) + data
    elif protocol == "pololu":
        if not 0 <= device_number <= 127:
            raise InputError(f"device number {device_number} is not 0..127")
        packet = bytes((POLOLU_START, device_number, command & 0x7F)) + data
    else:
        raise InputError(f"protocol {protocol!r} is not 'compact' or 'pololu'")
    if crc:
        packet += bytes((crc7(packet),))
    return packet


def set_target_frame(channel: int, pulse_us: float, **framing: Any) -> bytes:
    """Set Target (0x84): channel to ``pulse_us`` (0 turns the channel's pulses off)."""
    data = bytes((_check_channel(channel),)) + split_14bit(quarter_us_from_us(pulse_us))
    return frame(CMD_SET_TARGET, data, **framing)


def set_multiple_targets_frame(first_channel: int, pulses_us: Sequence[float],
                               **framing: Any) -> bytes:
    """Set Multiple Targets (0x9F): contiguous channels from ``first_channel``."""
    n = len(pulses_us)
    if not 1 <= n <= 24:
        raise InputError(f"Set Multiple Targets takes 1..24 targets, got {n}")
    _check_channel(first_channel + n - 1)
    data = bytes((n, _check_channel(first_channel)))
    for p in pulses_us:
        data += split_14bit(quarter_us_from_us(p))
    return frame(CMD_SET_MULTIPLE_TARGETS, data, **framing)


def set_speed_frame(channel: int, units: int, **framing: Any) -> bytes:
    """Set Speed (0x87) in (0.25 us)/(10 ms); 0 = unlimited."""
    return frame(CMD_SET_SPEED, bytes((_check_channel(channel),)) + split_14bit(int(units)),
                 **framing)


def set_acceleration_frame(channel: int, units: int, **framing: Any) -> bytes:
    """Set Acceleration (0x89) in (0.25 us)/(10 ms)/(80 ms), 0..255; 0 = unlimited."""
    if not 0 <= int(units) <= MAX_ACCELERATION:
        raise InputError(f"acceleration {units} is not 0..255 Maestro units")
    return frame(CMD_SET_ACCELERATION,
                 bytes((_check_channel(channel),)) + split_14bit(int(units)), **framing)


def get_position_frame(channel: int, **framing: Any) -> bytes:
    """Get Position (0x90); the reply is 2 bytes, quarter-us, low byte first."""
    return frame(CMD_GET_POSITION, bytes((_check_channel(channel),)), **framing)


def get_moving_state_frame(**framing: Any) -> bytes:
    """Get Moving State (0x93); the reply is 1 byte, 1 while any servo is still ramping."""
    return frame(CMD_GET_MOVING_STATE, **framing)


def get_errors_frame(**framing: Any) -> bytes:
    """Get Errors (0xA1); the reply is 2 bytes of error bits and the register is cleared."""
    return frame(CMD_GET_ERRORS, **framing)


def go_home_frame(**framing: Any) -> bytes:
    """Go Home (0xA2): every channel to its configured home (or off, or unchanged)."""
    return frame(CMD_GO_HOME, **framing)


def speed_units_from_us_per_s(speed_us_per_s: float) -> float:
    """Pulse slew rate (us/s) as (unrounded) Maestro speed units."""
    return float(speed_us_per_s) / US_PER_S_PER_SPEED_UNIT


def us_per_s_from_speed_units(units: float) -> float:
    """Maestro speed units as a pulse slew rate in us/s."""
    return float(units) * US_PER_S_PER_SPEED_UNIT


# ---------------------------------------------------------------------------------------
# Error register


@dataclass(frozen=True)
class MaestroErrors:
    """The decoded 16-bit error register."""

    bits: int

    def __bool__(self) -> bool:
        return self.bits != 0

    @property
    def names(self) -> list[str]:
        """Names of the set bits, lowest bit first (unknown bits as 'bit N')."""
        return [ERROR_BITS.get(i, f"bit {i}") for i in range(16) if self.bits >> i & 1]

    def describe(self) -> str:
        if not self.bits:
            return "no errors"
        return f"0x{self.bits:04X}: " + ", ".join(
            f"{name} (bit {i})" for i, name in ((i, ERROR_BITS.get(i, f"bit {i}"))
                                                for i in range(16) if self.bits >> i & 1))


# ---------------------------------------------------------------------------------------
# Driver


class Maestro:
    """A Maestro on a serial port (device path or any pyserial URL).

    Thread-safe: one lock serialises every command with its reply. The USB Command Port
    ignores the baud rate; a TTL link must match the Maestro's configured rate (``baudrate``).
    """

    def __init__(self, url: str, *, protocol: str = "compact",
                 device_number: int = DEFAULT_DEVICE_NUMBER, crc: bool = False,
                 timeout_s: float = 0.5, baudrate: int = 9600,
                 serial_factory: Callable[..., Any] = serial.serial_for_url) -> None:
        if protocol not in ("compact", "pololu"):
            raise InputError(f"Maestro protocol {protocol!r}, expected 'compact' or 'pololu'")
        if not 0 <= device_number <= 127:
            raise InputError(f"Maestro device number {device_number}, expected 0..127")
        if not timeout_s > 0:
            raise InputError(f"Maestro timeout {timeout_s} s, expected a positive number")
        self.url = url
        self.protocol = protocol
        self.device_number = device_number
        self.crc = crc
        self.timeout_s = float(timeout_s)
        self._lock = threading.RLock()
        self._closed = False
        try:
            self._port = serial_factory(url, baudrate=baudrate, timeout=self.timeout_s,
                                        write_timeout=self.timeout_s)
        except (*_PORT_ERRORS, ValueError) as exc:
            raise HardwareError(f"cannot open Maestro port {url!r}: {exc}") from None
        try:
            # Stale bytes (a reply to someone else's command) would desynchronise replies.
            self._port.reset_input_buffer()
        except _PORT_ERRORS as exc:
            self.close()
            raise HardwareError(f"cannot use Maestro port {url!r}: {exc}") from None

    # -- plumbing ------------------------------------------------------------------------

    @property
    def framing(self) -> dict[str, Any]:
        return {"protocol": self.protocol, "device_number": self.device_number, "crc": self.crc}

    def _transact(self, name: str, packet: bytes, reply_len: int = 0) -> bytes:
        with self._lock:
            if self._closed:
                raise HardwareError(f"Maestro on {self.url!r} is closed ({name})")
            try:
                written = self._port.write(packet)
                if written is not None and written != len(packet):
                    raise SerialTimeoutError(
                        f"Maestro {name}: wrote {written} of {len(packet)} bytes to "
                        f"{self.url!r} within {self.timeout_s} s")
                self._port.flush()
                if not reply_len:
                    return b""
                reply = self._port.read(reply_len)
            except serial.SerialTimeoutException:
                raise SerialTimeoutError(f"Maestro {name}: write to {self.url!r} timed out "
                                         f"after {self.timeout_s} s") from None
            except _PORT_ERRORS as exc:
                raise HardwareError(f"Maestro {name}: port {self.url!r} failed ({exc})"
                                    ) from None
            if len(reply) != reply_len:
                raise SerialTimeoutError(
                    f"Maestro {name}: got {len(reply)} of {reply_len} reply bytes from "
                    f"{self.url!r} within {self.timeout_s} s (wrong protocol, device number "
                    "or CRC setting, or not the Command Port?)")
            return bytes(reply)

    # -- commands ------------------------------------------------------------------------

    def set_target(self, channel: int, pulse_us: float) -> None:
        self._transact("Set Target", set_target_frame(channel, pulse_us, **self.framing))

    def set_multiple_targets(self, first_channel: int, pulses_us: Sequence[float]) -> None:
        self._transact("Set Multiple Targets",
                       set_multiple_targets_frame(first_channel, list(pulses_us),
                                                  **self.framing))

    def set_speed(self, channel: int, units: int) -> None:
        self._transact("Set Speed", set_speed_frame(channel, units, **self.framing))

    def set_acceleration(self, channel: int, units: int) -> None:
        self._transact("Set Acceleration",
                       set_acceleration_frame(channel, units, **self.framing))

    def get_position(self, channel: int) -> float:
        """The channel's current output pulse in us (0 when the channel is off)."""
        r = self._transact("Get Position", get_position_frame(channel, **self.framing), 2)
        return (r[0] | r[1] << 8) / QUARTER_US_PER_US

    def get_moving_state(self) -> bool:
        r = self._transact("Get Moving State", get_moving_state_frame(**self.framing), 1)
        if r[0] not in (0, 1):
            raise HardwareError(f"Maestro Get Moving State: reply 0x{r[0]:02X} is not 0 or 1 "
                                f"(garbled line on {self.url!r}?)")
        return r[0] == 1

    def get_errors(self) -> MaestroErrors:
        """Read (and thereby clear) the error register."""
        r = self._transact("Get Errors", get_errors_frame(**self.framing), 2)
        return MaestroErrors(r[0] | r[1] << 8)

    def go_home(self) -> None:
        self._transact("Go Home", go_home_frame(**self.framing))

    # -- lifetime ------------------------------------------------------------------------

    def close(self) -> None:
        with self._lock:
            if self._closed:
                return
            self._closed = True
            # A vanished port is closed enough.
            with contextlib.suppress(*_PORT_ERRORS):
                self._port.close()

    @property
    def closed(self) -> bool:
        return self._closed

    def __enter__(self) -> Maestro:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
