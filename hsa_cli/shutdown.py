"""Every way a process is asked to end stops the servos the way Ctrl-C does.

Each command already handles ``KeyboardInterrupt`` on its motion paths (the servos stop per
``rig.on_interrupt`` and the recording is finished). SIGTERM (``kill``, systemd, a closing
job runner) and SIGHUP (a closed terminal or SSH session) would otherwise end the process
at once, leaving the Maestro driving on towards its last target. :func:`stop_signals`
turns both into :class:`Terminated`, a ``KeyboardInterrupt``, so the same paths run.

Only the first such signal raises; later ones while the process is already stopping are
counted and ignored so the servo stop and the file's end are not cut in half (SIGKILL is
still there for a process that must die at once). Ctrl-C keeps Python's own behaviour.
"""

from __future__ import annotations

import contextlib
import signal
import threading
from collections.abc import Iterator
from typing import Any

STOP_SIGNALS: tuple[signal.Signals, ...] = tuple(
    getattr(signal, name) for name in ("SIGTERM", "SIGHUP") if hasattr(signal, name)
)


class Terminated(KeyboardInterrupt):
    """The process was asked to end by a signal other than Ctrl-C (``signum`` says which)."""

    def __init__(self, signum: int) -> None:
        super().__init__(signum)
        self.signum = signum

    def __str__(self) -> str:
        return signal.Signals(self.signum).name


class _State:
    received: int | None = None
    ignored: int = 0


_state = _State()


def received_signal() -> int | None:
    """The stop signal received since :func:`stop_signals` was entered, if any."""
    return _state.received


def exit_code_for(exc: BaseException) -> int:
    """Shell convention: 128 + signal number (130 for Ctrl-C, 143 for SIGTERM)."""
    if isinstance(exc, Terminated):
        return 128 + exc.signum
    return 128 + int(signal.SIGINT)


def _handler(signum: int, frame: Any) -> None:
    if _state.received is not None:
        _state.ignored += 1
        return
    _state.received = signum
    raise Terminated(signum)


@contextlib.contextmanager
def stop_signals() -> Iterator[None]:
    """Within the block, SIGTERM and SIGHUP raise :class:`Terminated` in the main thread.

    A no-op outside the main thread (signal handlers can only be set there), so library
    use from worker threads and test runners is unaffected.
    """
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    _state.received = None
    _state.ignored = 0
    old: dict[signal.Signals, Any] = {}
    try:
        for sig in STOP_SIGNALS:
            old[sig] = signal.signal(sig, _handler)
        yield
    finally:
        for sig, handler in old.items():
            signal.signal(sig, handler)
