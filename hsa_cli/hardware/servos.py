"""The rig's four calibrated servos (A..D) over one Maestro, with safety first.

Safety rules (the HS-785HB is a multi-turn winch: a pulse past its range can make it spin
without stopping):

* every requested angle is checked against ``rig.theta_min_deg..theta_max_deg`` and every
  resulting pulse (rounded to the Maestro's quarter-microseconds) against that servo's
  ``pulse_min_us..pulse_max_us`` *before any byte is sent*; a violation is a SafetyError and
  nothing at all goes out;
* Ctrl-C (KeyboardInterrupt) during a motion stops cleanly per ``rig.on_interrupt``
  ("hold": targets set to where the outputs are now; "home": Maestro Go Home), then the
  interrupt is re-raised; SIGTERM/SIGHUP arrive as KeyboardInterrupt too (the CLI's
  hsa_cli.shutdown), and the stop itself is shielded: a second Ctrl-C, SIGTERM or SIGHUP
  while it runs is held back until the stop has been sent (``stop_signals_deferred``);
* a pulse derived from a device reply is checked like any other: ``stop("hold")`` reads
  each output through ``pulses_us``' plausibility check and never sends a pulse outside the
  servo's window (an output found outside it is held at the nearest window edge);
* a position reply outside the servo's window is re-read; it is believed only when a second
  read agrees (a garbled reply does not repeat) - otherwise it is a garbled reply, counted
  in ``garbled_positions`` and never returned as servo state;
* the Maestro's error register is read after every motion; any bit set stops the work with
  a MaestroError naming the bits.

Speed. Servo speed in RPM of the shaft maps to Maestro speed units through the calibration:
``units = rpm * 6 deg/s * |us_per_deg| / 25 us/s`` (one unit is 0.25 us per 10 ms). With the
nominal 0.64 us/deg one unit is about 39 deg/s = 6.5 RPM, so slow speeds (the paper's 0.15 to
5 RPM) cannot come from the Maestro's speed limit. When the wanted speed is below one unit,
or rounding it to whole units would be off by more than ``SPEED_TOLERANCE`` (5 %), the array
moves by *host-side stepping*: it streams linearly interpolated targets at ``step_hz``
(default 50 Hz) on the injected clock, with the Maestro's own limit off. A host-stepped move
always blocks until the motion is done (nothing else would stream the targets).

Logging while a move blocks: the ``on_tick`` hook. ``move(..., on_tick=f, tick_s=T)`` and
``wait_until_still(..., on_tick=f, tick_s=T)`` call ``f(t_s)`` (``t_s`` = ``clock.now()`` at
the call) while they block, so the caller can poll its motion capture and log servo state:

* host-stepped move: after every target step is sent (50 Hz) and, when ``T`` is shorter
  than a step, also between steps, so two calls are at most ``T`` apart (default one step,
  20 ms); the last call is after the final target is sent;
* ``wait=True`` (Maestro speed limit or full speed): after every Get Moving State poll,
  every ``T`` (default ``POLL_S`` = 20 ms), until the Maestro reports no motion;
* a move that does not block (``wait=False`` and not host-stepped) never calls it.

Inside ``f`` the array may be read (``pulses_us()``, ``positions_deg()``, ``is_moving()``,
``degrees_from_pulses()``, ``target_deg``): the driver's lock is held per command, never across the
call, and ``is_moving()`` is True while a host-stepped ramp streams. ``f`` must not command
motion (``move``, ``stop``, ``jog_pulse``) and should return quickly: time spent in it
delays the next step (steps are scheduled on the clock, so a late step catches up, it is
not skipped). Exceptions from ``f``: KeyboardInterrupt stops per ``rig.on_interrupt`` and
propagates (as Ctrl-C anywhere in a motion); any other exception holds the servos where
they are (best effort) and propagates unchanged, with no error-register read. Errors of the
array itself are unchanged: the register is read before each host step and after the
motion, a MaestroError stops the stream (the Maestro has sent the servos home).
"""

from __future__ import annotations

import contextlib
import math
import signal
import threading
from collections.abc import Iterator
from typing import Any

import numpy as np

from hsa_cli.clock import Clock
from hsa_cli.errors import (
    HardwareError,
    HsaError,
    InputError,
    MaestroError,
    SafetyError,
    SerialLinkError,
)
from hsa_cli.hardware.maestro import (
    ERR_SERIAL_PROTOCOL,
    US_PER_S_PER_SPEED_UNIT,
    Maestro,
    MaestroErrors,
)
from hsa_cli.model import Rig, pulse_from_theta_us, theta_from_pulse_deg  # noqa: F401  (re-exported)
from hsa_cli.protocols import EmulatedDevice, OnTick  # on_tick(t_s) while a move blocks

SPEED_TOLERANCE = 0.05
DEFAULT_STEP_HZ = 50.0
POLL_S = 0.02
MAX_SPEED_UNITS = 3968  # beyond this the Maestro is effectively unlimited anyway

# A position outside the window is believed when a re-read agrees within this (a ramp moves
# a few us between two reads; a flipped bit of the 14-bit reply moves it by 32 us or more
# once it is above bit 6, and the small ones cannot leave the window by much).
AGREE_US = 25.0
POSITION_READS = 3  # reads of one channel before an implausible position is an error
# a legitimate probe: the platform's signals (Windows has no SIGHUP)
SHIELDED_SIGNALS: tuple[signal.Signals, ...] = tuple(
    getattr(signal, name) for name in ("SIGINT", "SIGTERM", "SIGHUP") if hasattr(signal, name)
)


@contextlib.contextmanager
def stop_signals_deferred() -> Iterator[list[int]]:
    """Hold back Ctrl-C, SIGTERM and SIGHUP for the duration of the block (a servo stop),
    then hand each one that arrived to the handler that was in place - so a second signal
    cannot cut the stop in half, and none is lost. Yields the list of deferred signal
    numbers. A no-op outside the main thread (handlers can only be set there)."""
    got: list[int] = []
    if threading.current_thread() is not threading.main_thread():
        yield got
        return

    def defer(signum: int, frame: Any) -> None:
        got.append(signum)

    old: dict[int, Any] = {}
    try:
        for sig in SHIELDED_SIGNALS:
            old[sig] = signal.signal(sig, defer)
        yield got
    finally:
        for signum_old, handler in old.items():
            signal.signal(signum_old, handler)
        for signum in dict.fromkeys(got):
            handler = old.get(signum)
            if callable(handler):
                handler(signum, None)  # Ctrl-C: KeyboardInterrupt; the CLI's: Terminated
            elif handler == signal.SIG_DFL:
                signal.raise_signal(signum)


def speed_units_exact(speed_rpm: float, us_per_deg: np.ndarray) -> np.ndarray:
    """Unrounded Maestro speed units (0.25 us / 10 ms) for a shaft speed in RPM.

    us_per_deg: (4,) calibration slopes; returns (4,).
    """
    deg_per_s = float(speed_rpm) * 6.0
    return deg_per_s * np.abs(np.asarray(us_per_deg, dtype=float)) / US_PER_S_PER_SPEED_UNIT


def rpm_from_speed_units(units: np.ndarray, us_per_deg: np.ndarray) -> np.ndarray:
    """Shaft speed in RPM that whole Maestro speed units give, (4,) -> (4,)."""
    us_per_s = np.asarray(units, dtype=float) * US_PER_S_PER_SPEED_UNIT
    return us_per_s / np.abs(np.asarray(us_per_deg, dtype=float)) / 6.0


def plan_speed(
    speed_rpm: float | None, us_per_deg: np.ndarray, tolerance: float = SPEED_TOLERANCE
) -> tuple[str, np.ndarray]:
    """How to make ``speed_rpm``: ("unlimited"|"maestro"|"host", speed units (4,) int).

    "maestro": whole units within ``tolerance`` of the wanted speed on every servo;
    "host": host-side stepping (units all 0: the Maestro's limit off).
    """
    n = len(us_per_deg)
    if speed_rpm is None:
        return "unlimited", np.zeros(n, dtype=int)
    exact = speed_units_exact(speed_rpm, us_per_deg)
    units = np.rint(exact).astype(int)
    if np.any(units > MAX_SPEED_UNITS):
        return "unlimited", np.zeros(n, dtype=int)
    if np.any(units < 1) or np.any(np.abs(units - exact) > tolerance * exact):
        return "host", np.zeros(n, dtype=int)
    return "maestro", units


def _check_tick_s(tick_s: float | None, default_s: float) -> float:
    if tick_s is None:
        return default_s
    if (
        isinstance(tick_s, bool)
        or not isinstance(tick_s, int | float)
        or not math.isfinite(tick_s)
        or tick_s <= 0
    ):
        raise InputError(f"tick interval {tick_s!r} s, expected a positive number of seconds")
    return float(tick_s)


def _check_rpm(speed_rpm: float | None) -> float | None:
    if speed_rpm is None:
        return None
    if (
        isinstance(speed_rpm, bool)
        or not isinstance(speed_rpm, int | float)
        or not math.isfinite(speed_rpm)
        or speed_rpm <= 0
    ):
        raise InputError(
            f"servo speed {speed_rpm!r} RPM, expected a positive number "
            "(or none for the Maestro's full speed)"
        )
    return float(speed_rpm)


class ServoArray:
    """Servos A, B, C, D of ``rig`` on ``maestro``; every wait goes through ``clock``.

    Hook for logging during blocking motions: ``move(theta_deg, speed_rpm, wait,
    on_tick=f, tick_s=T)`` and ``wait_until_still(timeout_s, on_tick=f, tick_s=T)`` call
    ``f(clock.now())`` at least every ``T`` s (default 20 ms = every 50 Hz host step or
    wait poll) while they block; ``f`` may read ``pulses_us()``/``positions_deg()``/
    ``is_moving()`` (no lock is held across it) but must not command motion. See the module
    doc for the full contract (exceptions, Ctrl-C, error-register reads).
    """

    def __init__(
        self, maestro: Maestro, rig: Rig, clock: Clock, *, step_hz: float = DEFAULT_STEP_HZ
    ) -> None:
        self.maestro = maestro
        self.rig = rig
        self.clock = clock
        self.step_hz = float(step_hz)
        self.names = tuple(s.name for s in rig.servos)
        self.channels = np.array([s.channel for s in rig.servos], dtype=int)
        self.pulse_at_0deg_us = np.array([s.pulse_at_0deg_us for s in rig.servos])
        self.us_per_deg = np.array([s.us_per_deg for s in rig.servos])
        self.pulse_min_us = np.array([s.pulse_min_us for s in rig.servos])
        self.pulse_max_us = np.array([s.pulse_max_us for s in rig.servos])
        self.speed_rpm: float | None = None
        # set by open_servos for a back-end with an in-process device ("sim": the Maestro
        # emulator), for fault injection and tests; None on a real port
        self.emulator: EmulatedDevice | None = None
        self.last_mode = "none"  # how the last move was made (for logs and tests)
        self.target_deg: np.ndarray | None = None  # last commanded angles (4,)
        self._streaming = False  # a host-stepped ramp is being streamed (is_moving)
        self._sent_speed: list[int | None] = [None] * len(self.names)
        self._accel_cleared = False
        self.garbled_positions = 0  # implausible position replies seen and not believed
        self.lost_error_replies = 0  # Get Errors replies lost on the line (check_errors)
        self._sent_pulses: np.ndarray | None = None  # the targets last sent (4,) us
        order = np.argsort(self.channels)
        self._order = order
        ch = self.channels[order]
        self._contiguous = bool(np.all(np.diff(ch) == 1))

    # -- safety --------------------------------------------------------------------------

    def pulses_for(self, theta_deg: Any) -> np.ndarray:
        """Pulses (4,) in us for angles (4,) in deg, rounded to quarter-us; SafetyError if
        any angle is outside the rig's range or any pulse outside its servo's window."""
        try:
            theta = np.asarray(theta_deg, dtype=float)
        except (TypeError, ValueError):
            raise SafetyError(
                f"servo angles {theta_deg!r} are not 4 numbers (A, B, C, D "
                "in degrees); nothing was sent"
            ) from None
        if theta.shape != (len(self.names),):
            raise SafetyError(
                f"servo angles have shape {theta.shape}, expected "
                f"({len(self.names)},) for A, B, C, D; nothing was sent"
            )
        lo, hi = self.rig.theta_min_deg, self.rig.theta_max_deg
        for name, t in zip(self.names, theta, strict=True):
            if not math.isfinite(t) or not lo - 1e-9 <= t <= hi + 1e-9:
                raise SafetyError(
                    f"servo {name}: {t} deg is outside servos.theta_min_deg..theta_max_deg "
                    f"= {lo:g}..{hi:g} deg ({self.rig.source}); nothing was sent"
                )
        pulses = self._quarter_pulses(theta)
        self._check_window(pulses, theta)
        return pulses

    def _quarter_pulses(self, theta_deg: np.ndarray) -> np.ndarray:
        """Pulses (4,) us for angles (4,) deg, rounded to the Maestro's quarter-us; unchecked."""
        pulses = pulse_from_theta_us(theta_deg, self.pulse_at_0deg_us, self.us_per_deg)
        return np.round(pulses * 4.0) / 4.0

    def _check_window(self, pulses: np.ndarray, theta: np.ndarray | None = None) -> None:
        for i, name in enumerate(self.names):
            p = pulses[i]
            if not self.pulse_min_us[i] <= p <= self.pulse_max_us[i]:
                what = f"{theta[i]:g} deg -> " if theta is not None else ""
                raise SafetyError(
                    f"servo {name}: {what}{p:g} us is outside its pulse window "
                    f"servos.{name}.pulse_min_us..pulse_max_us = {self.pulse_min_us[i]:g}.."
                    f"{self.pulse_max_us[i]:g} us ({self.rig.source}); nothing was sent"
                )

    # -- low-level sends -----------------------------------------------------------------

    def _send_pulses(self, pulses_us: np.ndarray) -> None:
        """Already-checked pulses (4,) in A..D order, in one packet when channels allow."""
        self._sent_pulses = np.array(pulses_us, dtype=float)
        if self._contiguous:
            self.maestro.set_multiple_targets(
                int(self.channels[self._order[0]]), [float(pulses_us[i]) for i in self._order]
            )
        else:
            for ch, p in zip(self.channels, pulses_us, strict=True):
                self.maestro.set_target(int(ch), float(p))

    def _apply_speed_units(self, units: np.ndarray) -> None:
        if not self._accel_cleared:
            # A saved acceleration limit would distort every speed below; RPM means steady.
            for ch in self.channels:
                self.maestro.set_acceleration(int(ch), 0)
            self._accel_cleared = True
        for i, ch in enumerate(self.channels):
            u = int(units[i])
            if self._sent_speed[i] != u:
                self.maestro.set_speed(int(ch), u)
                self._sent_speed[i] = u

    def jog_pulse(self, name: str, pulse_us: float) -> float:
        """Set one servo's raw pulse (calibration jogging), checked against its window only.

        Returns the pulse sent (rounded to quarter-us)."""
        i = self.names.index(name)
        p = round(float(pulse_us) * 4.0) / 4.0
        if not self.pulse_min_us[i] <= p <= self.pulse_max_us[i]:
            raise SafetyError(
                f"servo {name}: {p:g} us is outside its pulse window servos.{name}.pulse_min_us"
                f"..pulse_max_us = {self.pulse_min_us[i]:g}..{self.pulse_max_us[i]:g} us "
                f"({self.rig.source}); nothing was sent"
            )
        try:
            self._apply_speed_units(np.zeros(len(self.names), dtype=int))
            self.maestro.set_target(int(self.channels[i]), p)
            if self._sent_pulses is not None:
                self._sent_pulses[i] = p
        except KeyboardInterrupt:
            self._interrupted()
            raise
        return p

    # -- motion --------------------------------------------------------------------------

    def set_speed_rpm(self, speed_rpm: float | None) -> None:
        """Default speed for later moves (None: the Maestro's full speed)."""
        self.speed_rpm = _check_rpm(speed_rpm)

    def move(
        self,
        theta_deg: Any,
        speed_rpm: float | None = None,
        wait: bool = False,
        on_tick: OnTick | None = None,
        tick_s: float | None = None,
    ) -> np.ndarray:
        """Move to angles (4,) deg (A..D) at ``speed_rpm`` (None: the default speed).

        A host-stepped move always blocks until done; otherwise ``wait`` blocks until the
        Maestro reports no motion. While blocking, ``on_tick(t_s)`` is called at least every
        ``tick_s`` s (default 20 ms; the module doc has the contract).

        Returns the pulses (4,) in us that the final targets are. Raises SafetyError before
        any byte for a bad request, MaestroError if the error register shows anything after
        the motion (after the targets are sent, or after the servos stop when ``wait``).
        """
        target_pulses = self.pulses_for(theta_deg)  # before anything is sent
        theta = np.asarray(theta_deg, dtype=float)
        rpm = _check_rpm(speed_rpm) if speed_rpm is not None else self.speed_rpm
        tick = _check_tick_s(tick_s, POLL_S)
        if on_tick is not None and not callable(on_tick):
            raise InputError(f"on_tick {on_tick!r}: expected a callable taking the clock time in s")
        mode, units = plan_speed(rpm, self.us_per_deg)
        try:
            self._apply_speed_units(units)
            if mode == "host":
                self._host_step(theta, float(rpm), on_tick, tick)  # type: ignore[arg-type]
            else:
                self._send_pulses(target_pulses)
                if wait:
                    self._wait_still(
                        self._expected_duration_s(target_pulses, units) * 1.5 + 2.0, on_tick, tick
                    )
        except KeyboardInterrupt:
            self._interrupted()
            raise
        finally:
            self._streaming = False
        self.last_mode = mode
        self.target_deg = theta.copy()
        self.check_errors()
        return target_pulses

    def _tick(self, on_tick: OnTick | None) -> None:
        """Call the caller's hook; its exception (other than Ctrl-C) holds the servos."""
        if on_tick is None:
            return
        try:
            on_tick(self.clock.now())
        except Exception:
            self._streaming = False
            with contextlib.suppress(HsaError, KeyboardInterrupt):
                self.stop("hold")
            raise

    def _expected_duration_s(self, target_pulses: np.ndarray, units: np.ndarray) -> float:
        if not np.any(units):
            return 0.5
        now = self.pulses_us()
        dist = np.abs(target_pulses - np.where(now > 0, now, target_pulses))
        rate = np.where(units > 0, units * US_PER_S_PER_SPEED_UNIT, np.inf)
        return float(np.max(dist / rate))

    def _host_step(
        self,
        theta_target: np.ndarray,
        speed_rpm: float,
        on_tick: OnTick | None = None,
        tick_s: float = POLL_S,
    ) -> None:
        """Stream interpolated targets at step_hz until every servo reaches its target,
        calling ``on_tick`` after each step and at least every ``tick_s`` between steps."""
        lo, hi = self.rig.theta_min_deg, self.rig.theta_max_deg
        start = self.positions_deg()
        # An off channel has no position; one parked outside the range starts from the
        # nearest in-range angle (a jump toward safety, never a ramp outside the window).
        start = np.where(np.isfinite(start), np.clip(start, lo, hi), theta_target)
        delta = theta_target - start
        omega_deg_s = speed_rpm * 6.0
        duration_s = float(np.max(np.abs(delta))) / omega_deg_s
        dt = 1.0 / self.step_hz
        n_steps = max(1, math.ceil(duration_s / dt - 1e-9))
        t0 = self.clock.now()
        self._streaming = True
        # A Maestro error sends the servos home; streaming on would undo that, so the
        # register is read before every step (one 2-byte reply, ~1 ms on USB).
        for k in range(1, n_steps + 1):
            # Step k is the ramp's position at k * dt: sent at that time, not early.
            t_step = t0 + k * dt
            while (wait_s := t_step - self.clock.now()) > 0:
                if wait_s <= tick_s + 1e-6:  # no extra tick for a clock-rounding sliver
                    self.clock.sleep(wait_s)
                    break
                self.clock.sleep(tick_s)
                self._tick(on_tick)
            self.check_errors()
            if k == n_steps:
                theta = theta_target
            else:
                reach = np.minimum(np.abs(delta), omega_deg_s * k * dt)
                theta = start + np.sign(delta) * reach
            pulses = self._quarter_pulses(theta)
            self._check_window(pulses, theta)
            self._send_pulses(pulses)
            if k == n_steps:
                self._streaming = False  # the hook's last look sees the ramp done
            self._tick(on_tick)

    def wait_until_still(
        self, timeout_s: float = 30.0, on_tick: OnTick | None = None, tick_s: float | None = None
    ) -> None:
        """Poll Get Moving State on the clock every ``tick_s`` (default 20 ms) until no
        servo ramps, calling ``on_tick(t_s)`` after each poll that found motion;
        HardwareError on timeout. Ctrl-C stops per ``rig.on_interrupt`` and propagates."""
        tick = _check_tick_s(tick_s, POLL_S)
        try:
            self._wait_still(timeout_s, on_tick, tick)
        except KeyboardInterrupt:
            self._interrupted()
            raise

    def _wait_still(self, timeout_s: float, on_tick: OnTick | None, tick_s: float) -> None:
        deadline = self.clock.now() + float(timeout_s)
        while self.maestro.get_moving_state():
            if self.clock.now() >= deadline:
                # A command lost to an error (a garbled Set Speed, say) is the likelier
                # cause: name the error bits first.
                self.check_errors()
                raise HardwareError(
                    f"servos still moving after {timeout_s:g} s (Maestro on {self.maestro.url!r})"
                )
            self.clock.sleep(tick_s)
            self._tick(on_tick)

    def _interrupted(self) -> None:
        """Ctrl-C (or SIGTERM/SIGHUP) during a motion: stop per rig.on_interrupt, best
        effort; signals arriving meanwhile do not cut the stop short (they are dropped:
        the caller is re-raising the interrupt anyway)."""
        # The port may be the reason for the interrupt; the interrupt wins.
        with contextlib.suppress(HsaError, KeyboardInterrupt):
            self.stop(self.rig.on_interrupt)

    def stop_on_interrupt(self) -> None:
        """What a command calls when it catches KeyboardInterrupt (Ctrl-C, SIGTERM, SIGHUP)
        outside the array's own motions: stop per ``rig.on_interrupt``, shielded from
        further signals, best effort (a port error does not replace the interrupt)."""
        self._interrupted()

    def stop(self, mode: str = "hold") -> None:
        """ "hold": targets := current outputs (stops any ramp); "home": Maestro Go Home.

        Shielded: Ctrl-C/SIGTERM/SIGHUP arriving meanwhile take effect after the stop has
        been sent. "hold" reads every output through the plausibility check of
        ``pulses_us`` and sends only pulses inside each servo's window: an output outside
        it (parked there by another program) is held at the nearest window edge."""
        if mode not in ("hold", "home"):
            raise InputError(f"stop mode {mode!r}, expected 'hold' or 'home'")
        with stop_signals_deferred():
            if mode == "home":
                self._sent_pulses = None  # the Maestro's home settings: not known here
                self.maestro.go_home()
                return
            for i, ch in enumerate(self.channels):
                p = self._read_pulse(i)
                if p > 0:  # an off channel stays off
                    held = float(np.clip(p, self.pulse_min_us[i], self.pulse_max_us[i]))
                    self._check_window_one(i, held)
                    self.maestro.set_target(int(ch), held)
                    if self._sent_pulses is not None:
                        self._sent_pulses[i] = held

    # -- state ---------------------------------------------------------------------------

    def _check_window_one(self, i: int, p: float) -> None:
        if not self.pulse_min_us[i] <= p <= self.pulse_max_us[i]:  # pragma: no cover
            raise SafetyError(
                f"servo {self.names[i]}: {p:g} us is outside its pulse window; nothing was sent"
            )

    def _read_pulse(self, i: int) -> float:
        """Servo i's output in us (0 = off). A reading outside its window is re-read and
        believed only when a second read agrees within ``AGREE_US`` (or a re-read is inside
        the window); otherwise it is a garbled reply: counted, never returned."""
        ch = int(self.channels[i])
        lo, hi = self.pulse_min_us[i], self.pulse_max_us[i]
        readings: list[float] = []
        for _ in range(POSITION_READS):
            p = self.maestro.get_position(ch)
            if p == 0 or lo <= p <= hi:
                if readings:
                    self.garbled_positions += len(readings)
                return p
            if readings and abs(p - readings[-1]) <= AGREE_US:
                self.garbled_positions += len(readings) - 1
                return p  # really there (e.g. parked by another program)
            readings.append(p)
        self.garbled_positions += len(readings)
        shown = ", ".join(f"{r:g}" for r in readings)
        raise SerialLinkError(
            f"servo {self.names[i]}: {len(readings)} position replies from the Maestro on "
            f"{self.maestro.url!r} disagree and lie outside its pulse window {lo:g}..{hi:g} "
            f"us ({shown} us): garbled line{self.maestro.progress_note()}"
        )

    def pulses_us(self) -> np.ndarray:
        """Current output pulses (4,) in us (0 for a channel that is off); each checked for
        plausibility (``_read_pulse``): a garbled reply is never returned."""
        return np.array([self._read_pulse(i) for i in range(len(self.channels))])

    def positions_deg(self) -> np.ndarray:
        """Current output angles (4,) in deg through the calibration (NaN when off)."""
        return self.degrees_from_pulses(self.pulses_us())

    def degrees_from_pulses(self, pulses_us: Any) -> np.ndarray:
        """Angles (4,) deg for output pulses (4,) us through the calibration (NaN where a
        pulse is 0, i.e. the channel is off); no I/O, so a logger reads the pulses once."""
        p = np.asarray(pulses_us, dtype=float)
        theta = theta_from_pulse_deg(p, self.pulse_at_0deg_us, self.us_per_deg)
        return np.where(p > 0, theta, np.nan)

    def is_moving(self) -> bool:
        """True while a host-stepped ramp streams (seen from ``on_tick``) or the Maestro
        reports a ramp (Get Moving State)."""
        return self._streaming or self.maestro.get_moving_state()

    def check_errors(self) -> MaestroErrors:
        """Read the error register; MaestroError naming the bits if any is set."""
        errors = self.maestro.get_errors()
        if errors.bits:
            # A command the Maestro dropped (bad byte, bad CRC) may have been a Set Speed or
            # Set Acceleration: send them again with the next move.
            self._sent_speed = [None] * len(self.names)
            self._accel_cleared = False
            hint = ""
            if errors.bits & ERR_SERIAL_PROTOCOL and self.maestro.crc:
                hint = (
                    " (a protocol error on every command means the Maestro's Enable CRC "
                    "is off: set [maestro] crc = false, or enable it in the Maestro "
                    "Control Center)"
                )
            raise MaestroError(
                f"Maestro on {self.maestro.url!r} reported {errors.describe()}; "
                f"it has sent the servos to their home settings{hint}"
            )
        if errors.lost:
            self._lost_errors_reply(errors)
        return errors

    def _lost_errors_reply(self, errors: MaestroErrors) -> None:
        """A Get Errors reply was lost, and with it the bits it held. An error would have
        sent the servos home, so look: outputs where they were sent -> nothing happened
        (or the home is "Ignore", as harmless); a ramp under way -> cannot tell, so the last
        targets are sent again (undoing a go-home, harmless otherwise); outputs elsewhere and
        still -> the Maestro did send them home: MaestroError."""
        self.lost_error_replies += 1
        sent = self._sent_pulses
        if sent is None:
            return
        now = self.pulses_us()
        if np.allclose(now, sent, atol=0.125):
            return
        if self.maestro.get_moving_state():
            self._send_pulses(sent)
            return
        shown = ", ".join(f"{n} {p:g}" for n, p in zip(self.names, now, strict=True))
        raise MaestroError(
            f"Maestro on {self.maestro.url!r}: {errors.describe()}, and the "
            f"outputs are not where they were sent ({shown} us): it has sent "
            "the servos to their home settings"
        )

    def link_stats(self) -> dict[str, int]:
        """The connection's counters (``Maestro.stats``) plus ``garbled_positions``."""
        return {
            **self.maestro.stats.as_dict(),
            "garbled_positions": self.garbled_positions,
            "lost_error_replies": self.lost_error_replies,
        }

    # -- lifetime ------------------------------------------------------------------------

    def close(self) -> None:
        self.maestro.close()

    def __enter__(self) -> ServoArray:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def sim_home_us(rig: Rig, n_channels: int = 12) -> list[float | None]:
    """Home settings for the simulated Maestro: the rig's servos at theta_min, others off."""
    homes: list[float | None] = [0.0] * n_channels
    for s in rig.servos:
        homes[s.channel] = float(s.pulse_from_theta(rig.theta_min_deg))
    return homes


def open_servos(port: str, rig: Rig, clock: Clock) -> ServoArray:
    """Open the servo array on ``port``: a device path, any pyserial URL, or a back-end
    named in ``hsa_cli.backends.SERVO_PORTS`` (``"sim"``: a fresh in-process Maestro
    emulator on ``clock``, reachable as ``hsasim://...``). This module imports no
    simulator: the back-end table does, lazily."""
    from hsa_cli import backends

    emulator = None
    url = port
    opener = backends.servo_port_opener(port)
    if opener is not None:
        url, emulator = opener(port, rig, clock)
    maestro = Maestro(
        url,
        protocol=rig.maestro_protocol,
        device_number=rig.maestro_device_number,
        crc=rig.maestro_crc,
        timeout_s=rig.maestro_timeout_s,
    )
    servos = ServoArray(maestro, rig, clock)
    servos.emulator = emulator
    return servos
