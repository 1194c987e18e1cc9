"""A byte-accurate Pololu Mini Maestro emulator: bytes in, bytes out, driven by a clock.

It parses the compact and Pololu protocols (optionally with CRC-7) the way the firmware
does (guide section 5): a byte with the MSB set starts a command, data bytes have the MSB
clear, an unfinished packet interrupted by a command byte, an unknown command or a stray
data byte is a *serial protocol error*, a bad CRC a *serial CRC error* (the packet is
ignored). As in the firmware, whenever an error bit is set every channel goes to its home
setting, and Get Errors returns the register and clears it.

Servo outputs ramp in the Maestro's own units on a 10 ms tick: speed in (0.25 us)/(10 ms),
acceleration in (0.25 us)/(10 ms)/(80 ms) (velocity grows by accel/8 quarter-us per tick
per tick and the ramp decelerates so it stops on the target). Ramps are computed lazily up
to ``clock.now()`` whenever anyone looks, so a virtual ``FastClock`` costs nothing while the
servos are still. A channel that is off (target 0) jumps straight to its first new target,
as the real Maestro does (it cannot know where the servo is).

Fault injection for tests (docs/maestro.md, "Fault injection"): the fault classes of
``FAULT_KINDS`` - a garbled or a lost received byte, one flipped bit in a reply, a dropped reply, a
reply cut short (the host's read times out), a late reply, and the device vanishing - are
queued one by one with ``inject(kind, n)`` or drawn at seeded random rates with
``set_fault_rates({kind: p}, seed=S)``; every fault that happened is in ``fault_log``.
Every pulse target the firmware accepted is in ``pulse_log`` (so a test can assert that no
pulse outside a window ever reached the Maestro). The older helpers ``drop_replies``,
``garble_replies``, ``garble_input``, ``inject_errors`` and ``vanish`` stay.
"""

from __future__ import annotations

import math
import random
import threading
from collections import Counter
from collections.abc import Mapping, Sequence
from typing import NamedTuple

import serial

from hsa_cli.clock import Clock
from hsa_cli.hardware.maestro import (
    CMD_GET_ERRORS,
    CMD_GET_MOVING_STATE,
    CMD_GET_POSITION,
    CMD_GO_HOME,
    CMD_SET_ACCELERATION,
    CMD_SET_MULTIPLE_TARGETS,
    CMD_SET_SPEED,
    CMD_SET_TARGET,
    ERR_SERIAL_CRC,
    ERR_SERIAL_PROTOCOL,
    ERR_SERIAL_TIMEOUT,
    MAX_ACCELERATION,
    POLOLU_START,
    crc7,
    join_14bit,
)

CMD_SET_PWM = 0x8A
CMD_STOP_SCRIPT = 0xA4
CMD_RESTART_SCRIPT = 0xA7
CMD_RESTART_SCRIPT_PARAM = 0xA8
CMD_GET_SCRIPT_STATUS = 0xAE

# Data bytes after the command byte (Set Multiple Targets: 2 + 2 * count, see _data_len).
_DATA_LEN = {
    CMD_SET_TARGET: 3,
    CMD_SET_SPEED: 3,
    CMD_SET_ACCELERATION: 3,
    CMD_SET_PWM: 4,
    CMD_GET_POSITION: 1,
    CMD_GET_MOVING_STATE: 0,
    CMD_SET_MULTIPLE_TARGETS: -1,
    CMD_GET_ERRORS: 0,
    CMD_GO_HOME: 0,
    CMD_STOP_SCRIPT: 0,
    CMD_RESTART_SCRIPT: 1,
    CMD_RESTART_SCRIPT_PARAM: 3,
    CMD_GET_SCRIPT_STATUS: 0,
}

TICK_S = 0.010

# The fault classes of inject() / set_fault_rates() (docs/maestro.md, "Fault injection").
# "garbled_byte" and "drop_byte" are drawn per byte received, every other kind per reply.
FAULT_KINDS = (
    "garbled_byte",
    "drop_byte",
    "bit_flip",
    "drop_reply",
    "timeout",
    "delay_reply",
    "vanish",
)


class PulseTarget(NamedTuple):
    """One target the firmware accepted: rig time, channel, the pulse requested in us
    (before the channel-range clamp; 0 = pulses off)."""

    time_s: float
    channel: int
    pulse_us: float


class Fault(NamedTuple):
    """One injected fault that took effect: rig time, kind (``FAULT_KINDS``), what it did."""

    time_s: float
    kind: str
    detail: str


class MaestroEmulator:
    """A Mini Maestro with ``n_channels`` servo channels on ``clock``.

    home_us: per-channel home setting (a float, or a sequence of one per channel): ``None``
    = "Ignore" (unchanged on error/Go Home), ``0`` = "Off", a pulse in us = "Go to".
    range_us: the channel min/max the firmware clamps targets to (factory default 992..2000).
    serial_timeout_s: the Maestro's optional serial timeout (error bit 5 when no valid
    command arrived for that long); None = disabled, as shipped.
    multiple_targets: False emulates a Micro Maestro (no Set Multiple Targets).
    pulse_log_max: ``pulse_log`` keeps the most recent this many targets (a long simulated
    sweep sends millions); ``pulse_range_us`` covers every target ever received.
    """

    def __init__(
        self,
        clock: Clock,
        n_channels: int = 12,
        device_number: int = 12,
        crc: bool = False,
        *,
        home_us: float | Sequence[float | None] | None = 0.0,
        range_us: tuple[float, float] = (992.0, 2000.0),
        serial_timeout_s: float | None = None,
        multiple_targets: bool = True,
        pulse_log_max: int = 200_000,
    ) -> None:
        self.clock = clock
        self.n_channels = int(n_channels)
        self.device_number = int(device_number)
        self.crc = bool(crc)
        if home_us is None or isinstance(home_us, int | float):
            homes: list[float | None] = [home_us] * self.n_channels
        else:
            homes = list(home_us)
            if len(homes) != self.n_channels:
                raise ValueError(f"home_us has {len(homes)} entries, expected {n_channels}")
        self.home_q: list[float | None] = [None if h is None else round(h * 4) for h in homes]
        self.min_q = round(range_us[0] * 4)
        self.max_q = round(range_us[1] * 4)
        self.serial_timeout_s = serial_timeout_s
        self.multiple_targets = multiple_targets

        n = self.n_channels
        self._target_q = [0.0] * n
        self._pos_q = [0.0] * n
        self._vel_q = [0.0] * n  # signed, quarter-us per tick
        self._speed = [0] * n
        self._accel = [0] * n
        self._t0 = clock.now()
        self._tick = 0  # ticks done since _t0
        self._last_valid_s = self._t0
        self.errors = 0

        self._packet: list[int] = []
        self._expect = 0  # bytes still missing from the current packet
        self._pololu_stage = 0  # 1 = want device number, 2 = want command, 0 = in command
        self._foreign = False  # Pololu packet for another device number: skip its bytes
        self._lock = threading.RLock()

        self.rx_log = bytearray()  # every byte received (tests: "zero bytes sent")
        self.commands: list[int] = []  # every executed command byte (compact form)
        self._drop_replies = 0
        self._garble_replies = 0
        self._garble_input = 0
        self._garble_mask = 0x01
        self.vanished = False
        self.pulse_log: list[PulseTarget] = []  # targets accepted (Set [Multiple] Target)
        self.pulse_log_max = int(pulse_log_max)
        self.pulses_received = 0  # every target ever accepted, also those no longer logged
        # channel -> (lowest, highest) nonzero pulse ever requested, in us
        self.pulse_range_us: dict[int, tuple[float, float]] = {}
        self.fault_log: list[Fault] = []  # every fault of FAULT_KINDS that took effect
        self._queued: dict[str, list[dict]] = {k: [] for k in FAULT_KINDS}
        self._rates: dict[str, float] = {}
        self._rng = random.Random(0)
        self._late = b""  # a delayed reply, sent in front of the next output

    # -- fault injection -----------------------------------------------------------------

    def drop_replies(self, n: int = 1) -> None:
        """The next ``n`` replies are lost on the wire."""
        self._drop_replies += n

    def garble_replies(self, n: int = 1) -> None:
        """The next ``n`` replies arrive with every byte corrupted (XOR 0x55)."""
        self._garble_replies += n

    def garble_input(self, n: int = 1, mask: int = 0x01) -> None:
        """The next ``n`` received bytes are corrupted (XOR ``mask``) before parsing."""
        self._garble_input += n
        self._garble_mask = mask

    def inject_errors(self, bits: int) -> None:
        """Set error bits as if the firmware had detected them (and act on them)."""
        with self._lock:
            self._advance()
            self._raise_error(bits)

    def vanish(self) -> None:
        """The port disappears: every later I/O raises serial.SerialException."""
        self.vanished = True

    def inject(
        self, kind: str, n: int = 1, *, mask: int | None = None, bit: int | None = None
    ) -> None:
        """Queue ``n`` faults of ``kind`` (one of ``FAULT_KINDS``) for the next chances:

        * ``garbled_byte``: the next received byte is XORed with ``mask`` (default: a
          random nonzero byte) before the parser sees it (protocol or CRC error, or - with
          CRC off - possibly a wrong but valid command);
        * ``drop_byte``: the next received byte is lost before the parser (the packet it
          belonged to is cut short: a protocol error when the next command byte comes);
        * ``bit_flip``: one bit of the next reply is flipped (``bit`` = index from the
          first byte's LSB, default random);
        * ``drop_reply``: the next reply is lost on the wire;
        * ``timeout``: the next reply stops short (its last byte is lost), so the host's
          read times out with part of it;
        * ``delay_reply``: the next reply arrives late, in front of the output of the
          host's next write (after the host has given up on it);
        * ``vanish``: at the next reply the device disappears (as ``vanish()``).
        """
        if kind not in FAULT_KINDS:
            raise ValueError(f"fault kind {kind!r}, expected one of {', '.join(FAULT_KINDS)}")
        if n < 0:
            raise ValueError(f"fault count {n}, expected 0 or more")
        with self._lock:
            self._queued[kind].extend({"mask": mask, "bit": bit} for _ in range(n))

    def set_fault_rates(self, rates: Mapping[str, float], seed: int = 0) -> None:
        """Random faults: each kind happens with probability ``rates[kind]`` per chance
        (per received byte for ``garbled_byte`` and ``drop_byte``, per reply otherwise), drawn from
        ``random.Random(seed)`` so a run repeats exactly. An empty mapping stops them."""
        for kind, p in rates.items():
            if kind not in FAULT_KINDS:
                raise ValueError(f"fault kind {kind!r}, expected one of {', '.join(FAULT_KINDS)}")
            if not 0.0 <= float(p) <= 1.0:
                raise ValueError(f"fault rate {kind}={p}, expected a probability 0..1")
        with self._lock:
            self._rates = {k: float(p) for k, p in rates.items() if p}
            self._rng = random.Random(seed)

    def clear_faults(self) -> None:
        """Forget queued faults and rates (the log stays; a vanished device stays gone)."""
        with self._lock:
            self._queued = {k: [] for k in FAULT_KINDS}
            self._rates = {}
            self._late = b""

    @property
    def fault_counts(self) -> Counter:
        """How many faults of each kind took effect so far."""
        return Counter(f.kind for f in self.fault_log)

    def _take_fault(self, kind: str) -> dict | None:
        queued = self._queued[kind]
        if queued:
            return queued.pop(0)
        p = self._rates.get(kind)
        if p and self._rng.random() < p:
            return {"mask": None, "bit": None}
        return None

    def _log_fault(self, kind: str, detail: str) -> None:
        self.fault_log.append(Fault(self.clock.now(), kind, detail))

    def _fault_reply(self, reply: bytes) -> bytes:
        """The reply as it reaches the host after the faults of this chance."""
        if self._take_fault("vanish") is not None:
            self._log_fault("vanish", "device disconnected")
            self.vanished = True
            return b""
        if self._take_fault("drop_reply") is not None:
            self._log_fault("drop_reply", f"lost reply {reply.hex(' ')}")
            return b""
        if (f := self._take_fault("bit_flip")) is not None:
            bit = f["bit"] if f["bit"] is not None else self._rng.randrange(8 * len(reply))
            bit %= 8 * len(reply)
            flipped = bytearray(reply)
            flipped[bit // 8] ^= 1 << (bit % 8)
            self._log_fault("bit_flip", f"reply {reply.hex(' ')} -> {flipped.hex(' ')}")
            reply = bytes(flipped)
        if self._take_fault("timeout") is not None:
            self._log_fault(
                "timeout", f"reply {reply.hex(' ')} cut to {reply[:-1].hex(' ') or 'nothing'}"
            )
            reply = reply[:-1]
        if self._take_fault("delay_reply") is not None:
            self._log_fault("delay_reply", f"reply {reply.hex(' ')} held back")
            self._late += reply
            return b""
        return reply

    # -- outputs the simulated twin reads ------------------------------------------------

    def position_us(self, channel: int) -> float:
        """The ramped output pulse at ``clock.now()`` in us (0 when the channel is off)."""
        with self._lock:
            self._advance()
            return self._pos_q[channel] / 4.0

    def target_us(self, channel: int) -> float:
        with self._lock:
            return self._target_q[channel] / 4.0

    def speed_units(self, channel: int) -> int:
        return self._speed[channel]

    def acceleration_units(self, channel: int) -> int:
        return self._accel[channel]

    @property
    def moving(self) -> bool:
        with self._lock:
            self._advance()
            return self._any_moving()

    # -- the serial line -----------------------------------------------------------------

    def process(self, data: bytes) -> bytes:
        """Feed bytes received from the host; return the bytes the Maestro sends back."""
        with self._lock:
            if self.vanished:
                raise serial.SerialException("Maestro emulator: device disconnected")
            self._advance()
            out = bytearray(self._late)  # a late reply comes out first
            self._late = b""
            for b in bytes(data):
                self.rx_log.append(b)
                if self._garble_input:
                    self._garble_input -= 1
                    b ^= self._garble_mask
                if self._take_fault("drop_byte") is not None:
                    self._log_fault("drop_byte", f"lost received byte 0x{b:02X}")
                    continue
                if (f := self._take_fault("garbled_byte")) is not None:
                    mask = f["mask"] if f["mask"] else self._rng.randrange(1, 256)
                    self._log_fault("garbled_byte", f"received 0x{b:02X} as 0x{b ^ mask:02X}")
                    b ^= mask
                reply = self._feed(b)
                if reply:
                    if self._drop_replies:
                        self._drop_replies -= 1
                        continue
                    if self._garble_replies:
                        self._garble_replies -= 1
                        reply = bytes(x ^ 0x55 for x in reply)
                    reply = self._fault_reply(reply)
                    out += reply
                    if self.vanished:
                        break
            return bytes(out)

    def _feed(self, b: int) -> bytes:
        if b & 0x80:
            if self._expect or self._pololu_stage:
                if not self._foreign:
                    self._raise_error(ERR_SERIAL_PROTOCOL)  # packet interrupted
                self._reset_parser()
            self._foreign = False
            if b == POLOLU_START:
                self._packet = [b]
                self._pololu_stage = 1
                return b""
            return self._start_command(b, [b])
        if self._foreign:
            return b""  # data of a Pololu packet for another device
        if self._pololu_stage == 1:
            self._packet.append(b)
            if b != self.device_number:
                self._foreign = True
                self._pololu_stage = 0
                return b""
            self._pololu_stage = 2
            return b""
        if self._pololu_stage == 2:
            self._pololu_stage = 0
            self._packet.append(b)
            return self._start_command(b | 0x80, self._packet)
        if not self._expect:
            self._raise_error(ERR_SERIAL_PROTOCOL)  # stray data byte
            return b""
        self._packet.append(b)
        self._expect -= 1
        if self._packet_cmd() == CMD_SET_MULTIPLE_TARGETS and len(self._data()) == 1:
            # The count is known now: 1 first-channel byte + 2 bytes per target (+ CRC).
            self._expect = 1 + 2 * b + self.crc
            if b == 0:
                self._raise_error(ERR_SERIAL_PROTOCOL)
                self._reset_parser()
                return b""
        if self._expect == 0:
            return self._complete()
        return b""

    def _start_command(self, cmd: int, packet: list[int]) -> bytes:
        n = _DATA_LEN.get(cmd)
        if n is None or (cmd == CMD_SET_MULTIPLE_TARGETS and not self.multiple_targets):
            self._raise_error(ERR_SERIAL_PROTOCOL)  # unknown command
            self._reset_parser()
            return b""
        self._packet = packet
        self._cmd_index = len(packet) - 1
        self._expect = (1 if n < 0 else n) + self.crc  # multiple targets: count byte first
        if self._expect == 0:
            return self._complete()
        return b""

    def _packet_cmd(self) -> int:
        return self._packet[self._cmd_index] | 0x80

    def _data(self) -> list[int]:
        return self._packet[self._cmd_index + 1 :]

    def _reset_parser(self) -> None:
        self._packet = []
        self._expect = 0
        self._pololu_stage = 0

    def _complete(self) -> bytes:
        packet = self._packet
        self._reset_parser()
        if self.crc:
            if crc7(packet[:-1]) != packet[-1]:
                self._raise_error(ERR_SERIAL_CRC)
                return b""
            packet = packet[:-1]
        cmd = packet[self._cmd_index] | 0x80
        data = packet[self._cmd_index + 1 :]
        return self._execute(cmd, data)

    # -- command semantics ---------------------------------------------------------------

    def _valid_channel(self, ch: int) -> bool:
        if ch >= self.n_channels:
            self._raise_error(ERR_SERIAL_PROTOCOL)
            return False
        return True

    def _execute(self, cmd: int, data: list[int]) -> bytes:
        self._last_valid_s = self.clock.now()
        self.commands.append(cmd)
        if cmd == CMD_SET_TARGET:
            if self._valid_channel(data[0]):
                self._set_target(data[0], join_14bit(data[1], data[2]))
        elif cmd == CMD_SET_MULTIPLE_TARGETS:
            count, first = data[0], data[1]
            if self._valid_channel(first + count - 1):
                for i in range(count):
                    self._set_target(first + i, join_14bit(data[2 + 2 * i], data[3 + 2 * i]))
        elif cmd == CMD_SET_SPEED:
            if self._valid_channel(data[0]):
                self._speed[data[0]] = join_14bit(data[1], data[2])
        elif cmd == CMD_SET_ACCELERATION:
            if self._valid_channel(data[0]):
                self._accel[data[0]] = min(join_14bit(data[1], data[2]), MAX_ACCELERATION)
        elif cmd == CMD_GET_POSITION:
            if self._valid_channel(data[0]):
                q = int(round(self._pos_q[data[0]]))
                return bytes((q & 0xFF, q >> 8 & 0xFF))
        elif cmd == CMD_GET_MOVING_STATE:
            return b"\x01" if self._any_moving() else b"\x00"
        elif cmd == CMD_GET_ERRORS:
            bits, self.errors = self.errors, 0
            return bytes((bits & 0xFF, bits >> 8 & 0xFF))
        elif cmd == CMD_GO_HOME:
            self._go_home()
        elif cmd == CMD_GET_SCRIPT_STATUS:
            return b"\x01"  # no script loaded: "stopped"
        # Set PWM and the script commands are accepted and have no servo effect here.
        return b""

    def _set_target(self, ch: int, q: int, *, log: bool = True) -> None:
        if log:
            p_us = q / 4.0
            self.pulse_log.append(PulseTarget(self.clock.now(), ch, p_us))
            self.pulses_received += 1
            if len(self.pulse_log) > self.pulse_log_max:
                del self.pulse_log[: len(self.pulse_log) - self.pulse_log_max // 2]
            if q:
                lo_hi = self.pulse_range_us.get(ch)
                if lo_hi is None:
                    self.pulse_range_us[ch] = (p_us, p_us)
                elif not lo_hi[0] <= p_us <= lo_hi[1]:
                    self.pulse_range_us[ch] = (min(lo_hi[0], p_us), max(lo_hi[1], p_us))
        if q == 0:
            self._target_q[ch] = self._pos_q[ch] = self._vel_q[ch] = 0.0
            return
        q = min(max(q, self.min_q), self.max_q)
        # Off before (no ramp from an unknown position) or no limits: the output follows at
        # once, and Get Position reports the target, as the guide describes.
        if self._pos_q[ch] == 0.0 or not (self._speed[ch] or self._accel[ch]):
            self._pos_q[ch] = float(q)
            self._vel_q[ch] = 0.0
        self._target_q[ch] = float(q)

    def _go_home(self) -> None:
        for ch, home in enumerate(self.home_q):
            if home is not None:
                self._set_target(ch, int(home), log=False)

    def _raise_error(self, bits: int) -> None:
        self.errors |= bits
        self._go_home()

    def _any_moving(self) -> bool:
        return any(
            p != t or v != 0.0
            for p, t, v in zip(self._pos_q, self._target_q, self._vel_q, strict=True)
        )

    # -- ramps ---------------------------------------------------------------------------

    def _advance(self) -> None:
        """Bring every channel's output up to clock.now() in 10 ms ticks."""
        now = self.clock.now()
        if (
            self.serial_timeout_s is not None
            and now - self._last_valid_s > self.serial_timeout_s
            and not self.errors & ERR_SERIAL_TIMEOUT
        ):
            self._raise_error(ERR_SERIAL_TIMEOUT)
            self._last_valid_s = now
        # A little slack: epoch-scale float times carry ~1e-7 s of rounding.
        tick_now = int(math.floor((now - self._t0) / TICK_S + 1e-3))
        while self._tick < tick_now:
            if not self._any_moving():
                self._tick = tick_now  # at rest: nothing to integrate
                break
            for ch in range(self.n_channels):
                self._step(ch)
            self._tick += 1

    def _step(self, ch: int) -> None:
        pos, target, vel = self._pos_q[ch], self._target_q[ch], self._vel_q[ch]
        if pos == target and vel == 0.0:
            return
        dist = target - pos
        speed = self._speed[ch] or math.inf
        accel = self._accel[ch]
        if not accel:
            step = math.copysign(min(abs(dist), speed), dist)
            self._pos_q[ch] = target if step == dist else pos + step
            self._vel_q[ch] = 0.0
            return
        a = accel / 8.0  # quarter-us per tick, per tick
        direction = math.copysign(1.0, dist) if dist else -math.copysign(1.0, vel)
        if vel * direction < 0:  # heading away from a changed target: brake first
            vel += direction * a
            if vel * direction > 0:
                vel = 0.0
        else:
            v = abs(vel)
            stopping_q = v * v / (2.0 * a)
            v = max(v - a, a) if stopping_q >= abs(dist) else min(v + a, speed)
            vel = direction * v
        new = pos + vel
        if (target - new) * direction <= 0:  # reached or passed the target
            self._pos_q[ch] = target
            self._vel_q[ch] = 0.0
        else:
            self._pos_q[ch] = new
            self._vel_q[ch] = vel
