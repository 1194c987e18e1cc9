"""How a long recording run ends early (sweep, play): signals, and errors with context.

Signals: :class:`StopRequests` (hsa_cli.run_stop, re-exported here) stops a recording run
at a safe point on Ctrl-C, SIGTERM or SIGHUP; see that module. What is raised is
``KeyboardInterrupt`` for Ctrl-C and ``hsa_cli.shutdown.Terminated`` for SIGTERM/SIGHUP;
:func:`exit_for` turns the stop into the command's exit: 130 for Ctrl-C, ``Terminated``
again for the others (the CLI prints "stopped by SIGTERM", exit 128+signum).

Errors. :func:`with_context` keeps an error's own message (a driver's "what had worked until
then", the recording layer's "the file keeps the first N bytes") and adds where the run
stopped and what it kept, on the same line; an OSError becomes an HsaError (exit 1).
"""

from __future__ import annotations

import signal
from typing import NoReturn

from hsa_cli.errors import HsaError
from hsa_cli.run_stop import (  # noqa: F401 - re-exported: the commands import them here
    FIRST_ONLY,
    SIGNALS,
    StopRequests,
    interrupt_for,
    signal_name,
    signum_of,
)
from hsa_cli.shutdown import Terminated


def exit_for(exc: BaseException) -> NoReturn:
    """End the command after an interrupted run: exit 130 for Ctrl-C; a Terminated is
    re-raised for the CLI (``stopped by SIGTERM``, exit 128 + signum)."""
    import typer

    if isinstance(exc, Terminated):
        raise Terminated(exc.signum)
    raise typer.Exit(128 + int(signal.SIGINT))


try:  # the recording layer's own error for a failed write (disk full), where it has one
    from hsa_cli.recording.errors import RecordingWriteError
except ImportError:  # pragma: no cover - older recording layer
    RecordingWriteError = None  # type: ignore[assignment,misc]

# ---------------------------------------------------------------------------------------
# Errors


def is_write_error(exc: BaseException | None) -> bool:
    """A failed write of the recording (disk full, I/O error), not a rig fault."""
    return isinstance(exc, OSError) or (
        RecordingWriteError is not None and isinstance(exc, RecordingWriteError)
    )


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
