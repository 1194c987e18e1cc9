"""How a long recording run ends early (sweep, play): signals, and errors with context.

Signals. Stop a recording run at a safe point on Ctrl-C, SIGTERM or SIGHUP.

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
SIGTERM/SIGHUP; :func:`exit_for` turns the stop into the command's exit: 130 for Ctrl-C,
``Terminated`` again for the others (the CLI prints "stopped by SIGTERM", exit 128+signum).

Errors. :func:`with_context` keeps an error's own message (a driver's "what had worked until
then", the recording layer's "the file keeps the first N bytes") and adds where the run
stopped and what it kept, on the same line; an OSError becomes an HsaError (exit 1).
:func:`writer_options` passes ``force`` to a RecordingWriter that takes it.
"""

from __future__ import annotations

import inspect
import signal
import threading
from collections.abc import Callable
from typing import Any, NoReturn

from hsa_cli.errors import HsaError
from hsa_cli.shutdown import STOP_SIGNALS, Terminated

try:  # the recording layer's own error for a failed write (disk full), where it has one
    from hsa_cli.recording.errors import RecordingWriteError
except ImportError:  # pragma: no cover - older recording layer
    RecordingWriteError = None  # type: ignore[assignment,misc]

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


def exit_for(exc: BaseException) -> NoReturn:
    """End the command after an interrupted run: exit 130 for Ctrl-C; a Terminated is
    re-raised for the CLI (``stopped by SIGTERM``, exit 128 + signum)."""
    import typer

    if isinstance(exc, Terminated):
        raise Terminated(exc.signum)
    raise typer.Exit(128 + int(signal.SIGINT))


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


# ---------------------------------------------------------------------------------------
# Errors


def writer_options(force: bool) -> dict[str, Any]:
    """``force=`` for RecordingWriter where it takes one (it then refuses an existing file
    itself, atomically); the commands check with hsa_cli.files.check_new_output first in
    any case, so the messages are the same either way."""
    from hsa_cli.recording.mcap_io import RecordingWriter

    return {"force": force} if "force" in inspect.signature(RecordingWriter).parameters else {}


def is_write_error(exc: BaseException | None) -> bool:
    """A failed write of the recording (disk full, I/O error), not a rig fault."""
    return isinstance(exc, OSError) or (RecordingWriteError is not None
                                        and isinstance(exc, RecordingWriteError))


def with_context(exc: BaseException, context: str) -> HsaError:
    """``exc`` as a one-line HsaError with the run's ``context`` after its own message
    (kept as it is); the exit code is the original's (an OSError: 1)."""
    if isinstance(exc, OSError):
        text = f"cannot write the recording ({exc.strerror or exc})"
        if exc.filename:
            text = f"{exc.filename}: {text}"
        return HsaError(f"{text}; {context}")
    msg = f"{exc}; {context}"
    try:
        new = type(exc)(msg)
    except Exception:  # noqa: BLE001 - a class with another constructor: keep the code
        new = HsaError(msg)
        new.exit_code = getattr(exc, "exit_code", 1)  # type: ignore[misc]
    if not isinstance(new, HsaError):
        new = HsaError(msg)
    return new
