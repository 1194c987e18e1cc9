"""Injectable clocks: the wall clock for hardware, a virtual clock for the simulated rig.

A layer of its own (below hardware, simulation, recording and the sweep), so real drivers
need not import the simulator to get a clock.

Everything that waits or timestamps takes a ``Clock``. ``RealClock`` is the wall clock.
``FastClock`` is virtual time that only moves when someone sleeps on it, so a simulated
2401-state sweep runs as fast as the CPU allows and is deterministic; listeners registered
with ``on_advance`` (the simulated rig) are stepped up to the new time on every sleep.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from typing import Protocol, runtime_checkable

__all__ = ["Clock", "FastClock", "RealClock"]


@runtime_checkable
class Clock(Protocol):
    """Seconds since the Unix epoch (``now``) and a way to wait (``sleep``)."""

    def now(self) -> float: ...

    def sleep(self, dt_s: float) -> None: ...


class RealClock:
    """The wall clock: ``time.time()`` and ``time.sleep()``."""

    def now(self) -> float:
        return time.time()

    def sleep(self, dt_s: float) -> None:
        if dt_s > 0:
            time.sleep(dt_s)


class FastClock:
    """Virtual time, advanced only by ``sleep``/``advance_to``; as fast as the CPU allows.

    ``start_s`` is the virtual epoch time at construction (fixed for reproducible files).
    Listeners get ``(t_from_s, t_to_s)`` after each advance and must not sleep themselves.
    """

    def __init__(self, start_s: float = 1_767_225_600.0) -> None:  # 2026-01-01T00:00:00Z
        self._now_s = float(start_s)
        self._listeners: list[Callable[[float, float], None]] = []
        self._lock = threading.RLock()

    def now(self) -> float:
        return self._now_s

    def on_advance(self, listener: Callable[[float, float], None]) -> None:
        self._listeners.append(listener)

    def sleep(self, dt_s: float) -> None:
        if dt_s > 0:
            self.advance_to(self._now_s + dt_s)

    def advance_to(self, t_s: float) -> None:
        with self._lock:
            if t_s <= self._now_s:
                return
            t_from = self._now_s
            self._now_s = float(t_s)
            for listener in self._listeners:
                listener(t_from, self._now_s)
