"""Stop a recording run at a safe point on Ctrl-C, SIGTERM or SIGHUP (the run-loop side;
hsa_cli.cli.stopping re-exports these and adds the command's exit and error context).

``hsa_cli.shutdown.stop_signals`` (installed for every command) turns SIGTERM/SIGHUP into
``KeyboardInterrupt`` at once, wherever the main thread is. A run that records wants a bit
more: the first signal should stop it *between* two recording writes (never in the middle
of one), after which the servos stop per ``rig.on_interrupt`` and the file is finished.
:class:`StopRequests` does that:

* while a run has said it stops itself (:meth:`StopRequests.defer_to`), the first signal is
  only recorded; the run calls :meth:`check` at its safe points, which raises there;
* a second signal before that raises at once (a run stuck somewhere without safe points),
  unless the run's ``defer`` says otherwise (the sweep runner decides for itself);
* once the stop has been raised, later signals are ignored, so the servo stop and the
  file's end are not cut in half (SIGKILL still ends the process at once);
* outside a deferring run, a signal raises at once, as with ``stop_signals``.

What is raised is ``KeyboardInterrupt`` for Ctrl-C and ``hsa_cli.shutdown.Terminated`` for
SIGTERM/SIGHUP.
"""

from __future__ import annotations

import signal
import threading
from collections.abc import Callable
from typing import Any

from hsa_cli.shutdown import STOP_SIGNALS, Terminated

SIGNALS: tuple[signal.Signals, ...] = (signal.SIGINT, *STOP_SIGNALS)


def signal_name(signum: int | None) -> str:
    if signum is None:
        return "interrupt"
    if signum == signal.SIGINT:
        return "Ctrl-C"
    return signal.Signals(signum).name


def interrupt_for(signum: int | None) -> KeyboardInterrupt:
    """The exception a stop by ``signum`` raises (KeyboardInterrupt for Ctrl-C)."""
    if signum is None or signum == signal.SIGINT:
        return KeyboardInterrupt()
    return Terminated(signum)


def signum_of(exc: BaseException) -> int:
    """The signal number behind a KeyboardInterrupt (SIGINT unless it is a Terminated)."""
    return exc.signum if isinstance(exc, Terminated) else int(signal.SIGINT)


def FIRST_ONLY(first: bool) -> bool:  # noqa: N802 - used like a constant
    """``defer_to`` policy: the first signal waits for a safe point, a second one raises."""
    return first


class StopRequests:
    """The signal handlers of one run; a context manager (see the module doc)."""

    def __init__(self) -> None:
        self.signum: int | None = None  # the first stop signal received
        self.raised = False  # the stop has been raised: ignore later signals
        self.ignored = 0
        self._defer: Callable[[bool], bool] | None = None
        self._old: dict[int, Any] = {}

    @property
    def requested(self) -> bool:
        return self.signum is not None

    def defer_to(self, defer: Callable[[bool], bool] | None) -> None:
        """While set, a signal (before the stop was raised) calls ``defer(first)``: True
        means the run stops itself at its next safe point (:meth:`check`), False raises at
        once. None: every signal raises. :data:`FIRST_ONLY` defers the first signal only."""
        self._defer = defer

    def exception(self) -> KeyboardInterrupt:
        self.raised = True
        return interrupt_for(self.signum)

    def check(self) -> None:
        """A safe point: raise the stop if one was asked for."""
        if self.signum is not None and not self.raised:
            raise self.exception()

    def _handler(self, signum: int, frame: Any) -> None:
        if self.raised:
            self.ignored += 1
            return
        first = self.signum is None
        if first:
            self.signum = signum
        if self._defer is not None and self._defer(first):
            return
        raise self.exception()

    def __enter__(self) -> StopRequests:
        if threading.current_thread() is threading.main_thread():
            for sig in SIGNALS:
                self._old[sig] = signal.signal(sig, self._handler)
        return self

    def __exit__(self, *exc: object) -> None:
        for sig, handler in self._old.items():
            signal.signal(sig, handler)
        self._old.clear()
