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

Faults on the line (docs/maestro.md, "Faults on the line"): a reply that does not arrive in
time or that the Maestro cannot have sent (a position beyond 14 bits, a moving state other
than 0/1, error bits beyond bit 8) is *garbled*: the driver counts it, drops whatever is
left in the input buffer, reads Get Errors (which clears the protocol/CRC error bit the bad
byte may have latched; bits it finds are kept and reported by the next ``get_errors()``),
and asks again, up to ``retries`` more times. Only then does it give up, with a
``SerialTimeoutError`` that says how many exchanges had worked on this port until then.
A garbled reply is never returned as servo state.
"""

from __future__ import annotations

import contextlib
import threading
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import serial

from hsa_cli.errors import HardwareError, InputError, SerialLinkError, SerialTimeoutError

try:  # pyserial's POSIX back-end lets termios.error (not an OSError) escape from flush()
    import termios

    _PORT_ERRORS: tuple[type[BaseException], ...] = (serial.SerialException, OSError, termios.error)
except ImportError:  # pragma: no cover - Windows
    _PORT_ERRORS = (serial.SerialException, OSError)
_OPEN_ERRORS: tuple[type[BaseException], ...] = (*_PORT_ERRORS, ValueError)
_LINK_ERRORS: tuple[type[BaseException], ...] = (HardwareError, *_PORT_ERRORS)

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
MAX_ERROR_BITS = 0x01FF  # bits 0..8 are defined; a reply with higher bits is garbled
DEFAULT_RETRIES = 2  # a query is tried 1 + retries times before the driver gives up
# After an exchange cut short by Ctrl-C/SIGTERM its reply may still be on the way: the next
# exchange first swallows input until the line has been quiet this long.
DRAIN_QUIET_S = 0.02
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


def frame(
    command: int,
    data: bytes = b"",
    *,
    protocol: str = "compact",
    device_number: int = DEFAULT_DEVICE_NUMBER,
    crc: bool = False,
) -> bytes:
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


def set_multiple_targets_frame(
    first_channel: int, pulses_us: Sequence[float], **framing: Any
) -> bytes:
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
    return frame(
        CMD_SET_SPEED, bytes((_check_channel(channel),)) + split_14bit(int(units)), **framing
    )


def set_acceleration_frame(channel: int, units: int, **framing: Any) -> bytes:
    """Set Acceleration (0x89) in (0.25 us)/(10 ms)/(80 ms), 0..255; 0 = unlimited."""
    if not 0 <= int(units) <= MAX_ACCELERATION:
        raise InputError(f"acceleration {units} is not 0..255 Maestro units")
    return frame(
        CMD_SET_ACCELERATION, bytes((_check_channel(channel),)) + split_14bit(int(units)), **framing
    )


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
    """The decoded 16-bit error register.

    ``lost``: a reply to Get Errors was lost or garbled on the line before this read. The
    Maestro clears the register when it answers, so what that reply held - and whether the
    Maestro sent the servos home - is unknown; it counts as an error (``bool`` is True)."""

    bits: int
    lost: bool = False

    def __bool__(self) -> bool:
        return self.bits != 0 or self.lost

    @property
    def names(self) -> list[str]:
        """Names of the set bits, lowest bit first (unknown bits as 'bit N')."""
        return [ERROR_BITS.get(i, f"bit {i}") for i in range(16) if self.bits >> i & 1]

    def describe(self) -> str:
        lost = (
            "a lost reply to Get Errors (the bits it held, and whether the Maestro "
            "sent the servos home, are unknown)"
        )
        if not self.bits:
            return lost if self.lost else "no errors"
        text = f"0x{self.bits:04X}: " + ", ".join(
            f"{name} (bit {i})"
            for i, name in (
                (i, ERROR_BITS.get(i, f"bit {i}")) for i in range(16) if self.bits >> i & 1
            )
        )
        return f"{text}; and {lost}" if self.lost else text


@dataclass
class LinkStats:
    """What happened on one Maestro connection (one ``Maestro`` object, i.e. one run).

    exchanges_ok: queries answered with a valid reply (the evidence that the settings and
    the link work); commands_sent: commands without a reply written; timeouts: short
    reads; garbled: replies the Maestro cannot have sent; retries: queries asked again
    after one of those; resyncs: recoveries (input dropped, Get Errors read);
    recovered_error_bits: error bits found by those recoveries (kept for get_errors)."""

    exchanges_ok: int = 0
    commands_sent: int = 0
    timeouts: int = 0
    garbled: int = 0
    retries: int = 0
    resyncs: int = 0
    recovered_error_bits: int = 0

    def as_dict(self) -> dict[str, int]:
        return dict(self.__dict__)


def _position_problem(reply: bytes) -> str | None:
    q = reply[0] | reply[1] << 8
    if q > MAX_14BIT:
        return f"position {q} quarter-us is beyond the Maestro's 0..4095.75 us (14 bits)"
    return None


def _moving_problem(reply: bytes) -> str | None:
    return None if reply[0] in (0, 1) else f"moving state 0x{reply[0]:02X} is not 0 or 1"


def _errors_problem(reply: bytes) -> str | None:
    bits = reply[0] | reply[1] << 8
    if bits > MAX_ERROR_BITS:
        return f"error register 0x{bits:04X} has bits above bit 8 set"
    return None


# ---------------------------------------------------------------------------------------
# Driver


class Maestro:
    """A Maestro on a serial port (device path or any pyserial URL).

    Thread-safe: one lock serialises every command with its reply. The USB Command Port
    ignores the baud rate; a TTL link must match the Maestro's configured rate (``baudrate``).
    """

    def __init__(
        self,
        url: str,
        *,
        protocol: str = "compact",
        device_number: int = DEFAULT_DEVICE_NUMBER,
        crc: bool = False,
        timeout_s: float = 0.5,
        baudrate: int = 9600,
        retries: int = DEFAULT_RETRIES,
        serial_factory: Callable[..., Any] = serial.serial_for_url,
    ) -> None:
        if protocol not in ("compact", "pololu"):
            raise InputError(f"Maestro protocol {protocol!r}, expected 'compact' or 'pololu'")
        if not 0 <= device_number <= 127:
            raise InputError(f"Maestro device number {device_number}, expected 0..127")
        if not timeout_s > 0:
            raise InputError(f"Maestro timeout {timeout_s} s, expected a positive number")
        if isinstance(retries, bool) or not isinstance(retries, int) or not 0 <= retries <= 10:
            raise InputError(f"Maestro retries {retries!r}, expected an integer 0..10")
        self.retries = retries
        self.stats = LinkStats()
        self._pending_errors = 0  # bits read (and so cleared) while recovering
        self._errors_lost = False  # a Get Errors reply was lost: its bits are unknown
        self._cut_short = False  # an exchange was interrupted: its reply may come late
        self.url = url
        self.protocol = protocol
        self.device_number = device_number
        self.crc = crc
        self.timeout_s = float(timeout_s)
        self._lock = threading.RLock()
        self._closed = False
        try:
            self._port = serial_factory(
                url, baudrate=baudrate, timeout=self.timeout_s, write_timeout=self.timeout_s
            )
        except _OPEN_ERRORS as exc:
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

    def _io(self, name: str, packet: bytes, reply_len: int) -> bytes:
        """One write and (for a query) one read; the reply may be short. Port failures and
        write timeouts raise at once (a write is not repeated: the Maestro may have half of
        it)."""
        try:
            written = self._port.write(packet)
            if written is not None and written != len(packet):
                raise SerialTimeoutError(
                    f"Maestro {name}: wrote {written} of {len(packet)} bytes to "
                    f"{self.url!r} within {self.timeout_s} s{self.progress_note()}"
                )
            self._port.flush()
            if not reply_len:
                return b""
            return bytes(self._port.read(reply_len))
        except serial.SerialTimeoutException:
            raise SerialTimeoutError(
                f"Maestro {name}: write to {self.url!r} timed out "
                f"after {self.timeout_s} s{self.progress_note()}"
            ) from None
        except _PORT_ERRORS as exc:
            raise HardwareError(
                f"Maestro {name}: port {self.url!r} failed ({exc}){self.progress_note()}"
            ) from None

    def progress_note(self) -> str:
        """ "; N exchanges had succeeded in this run" (empty before the first) for errors."""
        n = self.stats.exchanges_ok
        if not n:
            return ""
        return f"; {n:,} exchanges had succeeded in this run".replace(",", " ")

    def _transact(
        self,
        name: str,
        packet: bytes,
        reply_len: int = 0,
        problem: Callable[[bytes], str | None] | None = None,
    ) -> bytes:
        with self._lock:
            if self._closed:
                raise HardwareError(f"Maestro on {self.url!r} is closed ({name})")
            if self._cut_short:
                self._drain()
            tries = 1 + self.retries if reply_len else 1
            what = ""
            for attempt in range(tries):
                if attempt:
                    self.stats.retries += 1
                try:
                    reply = self._io(name, packet, reply_len)
                except HardwareError:
                    raise
                except BaseException:  # Ctrl-C, SIGTERM: the reply may still come
                    self._cut_short = True
                    raise
                if not reply_len:
                    self.stats.commands_sent += 1
                    return reply
                if len(reply) == reply_len:
                    bad = problem(reply) if problem is not None else None
                    if bad is None:
                        self.stats.exchanges_ok += 1
                        return reply
                    self.stats.garbled += 1
                    what = f"garbled reply {reply.hex(' ')}: {bad}"
                else:
                    self.stats.timeouts += 1
                    what = f"got {len(reply)} of {reply_len} reply bytes within {self.timeout_s} s"
                if name == "Get Errors":
                    # The Maestro clears the register as it answers: that answer is gone.
                    self._errors_lost = True
                self._resync()
            error = SerialLinkError if what.startswith("garbled") else SerialTimeoutError
            raise error(self._gave_up(name, tries, what))

    def _gave_up(self, name: str, tries: int, what: str) -> str:
        head = (
            f"no valid reply from the Maestro on {self.url!r} to {name} after {tries} "
            f"{'try' if tries == 1 else 'tries'} (last: {what})"
        )
        n = self.stats.exchanges_ok
        if n:
            return (
                f"{head}; {n:,} exchanges had succeeded in this run".replace(",", " ")
                + " - the settings are right, so look at the link: the USB cable or hub, "
                "the Maestro's power, another program on the port"
            )
        return (
            f"{head}; no exchange has succeeded on this port yet (wrong protocol, device "
            "number or CRC setting, or not the Command Port?)"
        )

    def _drain(self) -> None:
        """Swallow the late reply of an interrupted exchange (it would be taken for the
        next command's reply and shift every reply after it)."""
        self._cut_short = False
        port = self._port
        try:
            old = getattr(port, "timeout", None)
            if old is not None:
                port.timeout = DRAIN_QUIET_S
            try:
                port.reset_input_buffer()
                for _ in range(64):  # a Maestro sends nothing unasked: this ends at once
                    if not port.read(64):
                        break
            finally:
                if old is not None:
                    port.timeout = old
        except _PORT_ERRORS:
            pass  # the next exchange will report the port

    def _resync(self) -> None:
        """After a short or garbled reply: drop what is left in the input, then read Get
        Errors, which clears a protocol/CRC error bit the bad byte may have latched (so the
        retried command does not find it again). Bits found are kept for get_errors()."""
        self.stats.resyncs += 1
        packet = get_errors_frame(**self.framing)
        for _ in range(2):
            try:
                self._port.reset_input_buffer()
                reply = self._io("Get Errors", packet, 2)
                late = int(getattr(self._port, "in_waiting", 0) or 0)
                if late:  # a late reply came in first: the answer is the last two bytes
                    reply = (reply + bytes(self._port.read(late)))[-2:]
            except _LINK_ERRORS:
                return  # the retry will tell
            if len(reply) == 2 and _errors_problem(reply) is None:
                bits = reply[0] | reply[1] << 8
                self._pending_errors |= bits
                self.stats.recovered_error_bits |= bits
                return
            self._errors_lost = True  # that answer cleared the register: its bits are gone
            if len(reply) < 2:
                return  # a silent line: asking again here only doubles the wait

    # -- commands ------------------------------------------------------------------------

    def set_target(self, channel: int, pulse_us: float) -> None:
        self._transact("Set Target", set_target_frame(channel, pulse_us, **self.framing))

    def set_multiple_targets(self, first_channel: int, pulses_us: Sequence[float]) -> None:
        self._transact(
            "Set Multiple Targets",
            set_multiple_targets_frame(first_channel, list(pulses_us), **self.framing),
        )

    def set_speed(self, channel: int, units: int) -> None:
        self._transact("Set Speed", set_speed_frame(channel, units, **self.framing))

    def set_acceleration(self, channel: int, units: int) -> None:
        self._transact("Set Acceleration", set_acceleration_frame(channel, units, **self.framing))

    def get_position(self, channel: int) -> float:
        """The channel's current output pulse in us (0 when the channel is off)."""
        r = self._transact(
            "Get Position", get_position_frame(channel, **self.framing), 2, _position_problem
        )
        return (r[0] | r[1] << 8) / QUARTER_US_PER_US

    def get_moving_state(self) -> bool:
        r = self._transact(
            "Get Moving State", get_moving_state_frame(**self.framing), 1, _moving_problem
        )
        return r[0] == 1

    def get_errors(self) -> MaestroErrors:
        """Read (and thereby clear) the error register, together with the bits that
        recoveries from line faults read since the last call (and whether a Get Errors
        reply was lost, ``lost``)."""
        r = self._transact("Get Errors", get_errors_frame(**self.framing), 2, _errors_problem)
        with self._lock:
            bits = self._pending_errors | r[0] | r[1] << 8
            lost = self._errors_lost
            self._pending_errors = 0
            self._errors_lost = False
        return MaestroErrors(bits, lost=lost)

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
