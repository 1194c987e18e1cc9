"""The typed interfaces the run loop (hsa_cli.recorder) and the sweep core are written
against: what a servo port, a motion-capture source, a recording sink and a clock must
offer. Structural (``typing.Protocol``): the real classes (``ServoArray``, the NatNet
client, the simulated rig's source, ``RecordingWriter``, ``RealClock``/``FastClock``) and
the tests' fakes satisfy them without inheriting anything.

They replace feature probes (``getattr(obj, "name", None)``): a capability a caller needs
is a parameter (``Recorder(pulse_to_theta=...)``) or a protocol here
(``VirtualClock``), checked once with ``isinstance``.

* :class:`ServoReader`  - what sampling needs: ``pulses_us()``, ``positions_deg()``,
  ``is_moving()`` (``hsa log`` with any servo port).
* :class:`ServoPort`    - what driving needs on top (sweep, play): ``move``, ``stop``,
  ``set_speed_rpm``, ``check_errors``, ``pulses_for``, ``degrees_from_pulses``,
  ``last_mode``.
* :class:`MocapSource`  - ``poll(timeout_s) -> list[MocapFrame]``, ``body_names()``,
  ``stats`` (a ``MocapStats``), ``close()``. The one definition (hsa_cli.mocap re-exports
  it). :class:`DescribedMocapSource` adds ``body_descriptions()`` (the model list, NatNet's
  MODELDEF: ids, markers; ``hsa mocap bodies``).
* :class:`RecordingSink` - where frames and servo samples go (angles and pulses as
  (4,) arrays or sequences): ``write_mocap_frame``,
  ``write_servo_state``, ``write_servo_targets``, ``flush`` (a ``RecordingWriter``; tests
  use lists). :class:`SweepSink` adds ``write_sweep_state``; :class:`FinishingSink` adds
  ``add_metadata`` and ``close`` (what a run that finishes its own file needs).
* :class:`FileSink`     - a :class:`RecordingSink` that is one file, named by ``path``
  (``hsa log``'s loop names it when a write fails).
* :class:`NetworkMocapSource` - a source over sockets (the NatNet client) that reports
  what it noticed while connecting: ``warnings`` and ``rcvbuf_granted``.
* :class:`EmulatedDevice` - the in-process far end of an emulated serial port (the Maestro
  emulator): ``process(data) -> reply`` and ``vanished``.
* :class:`StopControl`  - a run's stop requests: ``check()`` at safe points, ``defer_to``.
* :class:`Clock` (from hsa_cli.clock) and :class:`VirtualClock` (``advance_to``: time
  that moves only when slept on, where waiting is free and each poll call costs).
"""

from __future__ import annotations

from collections.abc import Callable
from os import PathLike
from typing import TYPE_CHECKING, Any, Protocol, runtime_checkable

import numpy as np

from hsa_cli.clock import Clock

if TYPE_CHECKING:
    from hsa_cli.mocap import BodyDescription, MocapFrame, MocapStats

__all__ = [
    "Clock",
    "DescribedMocapSource",
    "EmulatedDevice",
    "FileSink",
    "FinishingSink",
    "MocapSource",
    "NetworkMocapSource",
    "OnTick",
    "RecordingSink",
    "ServoPort",
    "ServoReader",
    "StopControl",
    "SweepSink",
    "VirtualClock",
]

OnTick = Callable[[float], None]  # the servo layer's hook while a move blocks (rig time s)


@runtime_checkable
class VirtualClock(Clock, Protocol):
    """A clock whose time moves only when slept on (``FastClock``)."""

    def advance_to(self, t_s: float) -> None: ...


@runtime_checkable
class MocapSource(Protocol):
    """A stream of ``MocapFrame``; close it when done (also a context manager)."""

    stats: MocapStats

    def poll(self, timeout_s: float = 0.0) -> list[MocapFrame]:
        """Frames received since the last call, oldest first; waits up to ``timeout_s``
        for at least one."""
        ...

    def body_names(self) -> list[str]: ...

    def close(self) -> None: ...


@runtime_checkable
class DescribedMocapSource(MocapSource, Protocol):
    """A source that describes its rigid bodies before any frame: NatNet's MODELDEF (name,
    Motive id, parent, markers), the simulated rig's own two bodies."""

    def body_descriptions(self) -> list[BodyDescription]: ...


@runtime_checkable
class NetworkMocapSource(MocapSource, Protocol):
    """A source over sockets (``hsa_cli.hardware.natnet.NatNetClient``) that reports what it
    noticed while connecting: ``warnings`` (one line each: a unicast/multicast mismatch, a
    receive buffer smaller than asked) and ``rcvbuf_granted`` (socket name -> receive buffer
    bytes the OS granted). ``hsa log`` shows both and records the buffers."""

    warnings: list[str]
    rcvbuf_granted: dict[str, int]


@runtime_checkable
class ServoReader(Protocol):
    """Four servos that can be sampled (angles in deg, pulse widths in us, shape (4,))."""

    def pulses_us(self) -> np.ndarray: ...

    def positions_deg(self) -> np.ndarray: ...

    def is_moving(self) -> bool: ...


@runtime_checkable
class ServoPort(ServoReader, Protocol):
    """Four servos that can be driven (``hsa_cli.hardware.servos.ServoArray``)."""

    last_mode: str

    def move(
        self,
        theta_deg: Any,
        speed_rpm: float | None = None,
        wait: bool = False,
        on_tick: OnTick | None = None,
        tick_s: float = 0.02,
    ) -> np.ndarray: ...

    def set_speed_rpm(self, speed_rpm: float | None) -> None: ...

    def stop(self, mode: str = "hold") -> None: ...

    def check_errors(self) -> Any: ...

    def pulses_for(self, theta_deg: Any) -> np.ndarray: ...

    def degrees_from_pulses(self, pulses_us: Any) -> np.ndarray: ...


@runtime_checkable
class RecordingSink(Protocol):
    """Where a run loop writes (``RecordingWriter``): mocap frames, servo samples."""

    def write_mocap_frame(self, frame: MocapFrame) -> None: ...

    def write_servo_state(
        self, time_s: float, theta_deg: Any, pulse_us: Any, moving: bool
    ) -> None: ...


@runtime_checkable
class FileSink(RecordingSink, Protocol):
    """A sink that is one file (``RecordingWriter``): ``path`` names it in error messages."""

    @property
    def path(self) -> str | PathLike[str]: ...


@runtime_checkable
class SweepSink(RecordingSink, Protocol):
    """A sink for the sweep: commanded targets, per-state summaries, flushes."""

    def write_servo_targets(
        self, time_s: float, theta_deg: Any, pulse_us: Any, speed_rpm: float | None
    ) -> None: ...

    def write_sweep_state(self, summary: dict[str, Any]) -> None: ...

    def flush(self) -> None: ...


@runtime_checkable
class FinishingSink(RecordingSink, Protocol):
    """A sink the run finishes itself (``hsa play``): targets, metadata, close."""

    def write_servo_targets(
        self, time_s: float, theta_deg: Any, pulse_us: Any, speed_rpm: float | None
    ) -> None: ...

    def add_metadata(self, name: str, data: dict[str, Any]) -> None: ...

    def close(self) -> None: ...


@runtime_checkable
class EmulatedDevice(Protocol):
    """The far end of an in-process serial port (``hsa_cli.sim.MaestroEmulator``, behind the
    ``hsasim://`` URL handler and ``ServoArray.emulator``): ``process(data)`` answers the
    bytes written with the reply bytes (raising ``serial.SerialException`` once the device
    has vanished); ``vanished`` is True once it has gone (unplugged)."""

    vanished: bool

    def process(self, data: bytes) -> bytes: ...


@runtime_checkable
class StopControl(Protocol):
    """A run's stop requests (``hsa_cli.run_stop.StopRequests``): ``check()`` at each safe
    point raises the stop asked for (KeyboardInterrupt or Terminated); ``defer_to(policy)``
    says whether a signal waits for that point (``policy(first) -> True``) or raises at
    once (None: always at once)."""

    def check(self) -> None: ...

    def defer_to(self, defer: Callable[[bool], bool] | None) -> None: ...
