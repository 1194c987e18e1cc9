"""Every way a process is asked to end stops the servos the way Ctrl-C does.

Each command already handles ``KeyboardInterrupt`` on its motion paths (the servos stop per
``rig.on_interrupt`` and the recording is finished). SIGTERM (``kill``, systemd, a closing
job runner) and SIGHUP (a closed terminal or SSH session) would otherwise end the process
at once, leaving the Maestro driving on towards its last target. :func:`stop_signals`
turns both into :class:`Terminated`, a ``KeyboardInterrupt``, so the same paths run.

Only the first such signal raises; later ones while the process is already stopping are
counted and ignored so the servo stop and the file's end are not cut in half (SIGKILL is
still there for a process that must die at once). Ctrl-C keeps Python's own behaviour.

A reader that goes away (``hsa ... | head -1``) is a stop too. Python ignores SIGPIPE, so a
write to the closed pipe raises ``BrokenPipeError`` wherever it happens (inside a run's
progress line it used to pass for a failed recording write). The console script calls
:func:`guard_output_pipes` first: a stdout or stderr that is a pipe or a socket then never
raises ``BrokenPipeError``. The first write that finds the reader gone points the stream's
file descriptor at ``os.devnull`` (Python's "Note on SIGPIPE": so the final flush cannot
fail again, and no "Exception ignored ... BrokenPipeError" at shutdown) and hands the
command's stop handler the signal number SIGPIPE, exactly as a SIGTERM would reach it: a
recording run (``run_stop.StopRequests``) stops at its next safe point, servos stopped and
the file finished and marked "stopped by SIGPIPE"; anywhere else ``Terminated(SIGPIPE)``
is raised at once, through the same Ctrl-C paths. :func:`stop_signals` turns that stop into
a quiet exit 141 (128 + SIGPIPE, what coreutils and git give), and the console script exits
141 whenever an output pipe closed. No handler is ever installed for the real SIGPIPE: the
kernel sends it for any socket or pipe (a live viewer that disconnects), and only the
standard streams' readers going away should end a run.
"""

from __future__ import annotations

import contextlib
import io
import os
import signal
import stat
import sys
import threading
from collections.abc import Iterator
from typing import Any

STOP_SIGNALS: tuple[signal.Signals, ...] = tuple(
    getattr(signal, name) for name in ("SIGTERM", "SIGHUP") if hasattr(signal, name)
)
# A closed output pipe stops a command as this signal would (None: no SIGPIPE, Windows).
SIGPIPE: int | None = int(signal.SIGPIPE) if hasattr(signal, "SIGPIPE") else None
PIPE_CLOSED_EXIT = 128 + (SIGPIPE or 13)  # 141, the shell's status for "killed by SIGPIPE"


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

    A stop for a closed output pipe (``Terminated(SIGPIPE)``, see the module doc) leaves the
    block as ``SystemExit(141)``, so the CLI prints no "stopped by" line for it. A no-op
    outside the main thread (signal handlers can only be set there), so library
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
    except Terminated as exc:
        if SIGPIPE is not None and exc.signum == SIGPIPE:
            # the reader went away: nobody to tell (and no "stopped by" line), exit 141
            raise SystemExit(PIPE_CLOSED_EXIT) from None
        raise
    finally:
        for sig, handler in old.items():
            signal.signal(sig, handler)


# ---------------------------------------------------------------------------------------
# Output pipes whose reader went away


class _Pipes:
    def __init__(self) -> None:
        self.closed: list[str] = []  # "stdout" / "stderr": streams whose reader went away
        self.stop_delivered = False  # the command's stop handler has been given SIGPIPE
        self.guarded = False  # guard_output_pipes has run


_pipes = _Pipes()


def output_pipe_closed() -> bool:
    """True once a guarded stdout or stderr found its reader gone (the exit is then 141)."""
    return bool(_pipes.closed)


def _stops_the_command(handler: Any) -> bool:
    """Whether ``handler`` (the SIGTERM handler in place) is one of the two that stop a
    command: :func:`stop_signals`' or a recording run's ``StopRequests``. Others (SIG_DFL
    outside a command, the short hold-back while a servo stop is sent) are not given the
    stop: it waits for the next write."""
    if handler is _handler:
        return True
    from hsa_cli.run_stop import StopRequests  # here: run_stop imports this module

    return isinstance(getattr(handler, "__self__", None), StopRequests)


def _deliver_stop() -> None:
    """Give the command's stop handler SIGPIPE, once, from the main thread (a write from
    another thread leaves it to the main thread's next write). May raise Terminated."""
    if _pipes.stop_delivered or SIGPIPE is None:
        return
    if threading.current_thread() is not threading.main_thread():
        return
    handler = signal.getsignal(signal.SIGTERM)
    if not callable(handler) or not _stops_the_command(handler):
        return
    _pipes.stop_delivered = True
    handler(SIGPIPE, None)


class _PipeEnd(io.RawIOBase):
    """The write end of stdout or stderr when it is a pipe or socket: writes all of every
    buffer; when the reader has gone, dup2s ``os.devnull`` over the descriptor, records it
    and delivers the stop (:func:`_deliver_stop`) instead of raising BrokenPipeError. Never
    closes the descriptor (the interpreter's own stream object owns it)."""

    def __init__(self, fd: int, name: str) -> None:
        super().__init__()
        self._fd = fd
        self.stream_name = name
        self.gone = False

    @property
    def name(self) -> str:
        return f"<{self.stream_name}>"

    def fileno(self) -> int:
        return self._fd

    def writable(self) -> bool:
        return True

    def isatty(self) -> bool:
        return False  # a pipe or a socket

    def write(self, b: Any) -> int:
        view = memoryview(b).cast("B")
        n = view.nbytes
        if self.gone:
            _deliver_stop()  # not delivered yet if no command was running at the time
            return n
        done = 0
        try:
            while done < n:
                done += os.write(self._fd, view[done:])
        except BrokenPipeError:
            self._reader_gone()
        return n

    def _reader_gone(self) -> None:
        self.gone = True
        devnull = os.open(os.devnull, os.O_WRONLY)
        try:
            os.dup2(devnull, self._fd)  # later writes (ours, C code's, the final flush): void
        finally:
            os.close(devnull)
        if self.stream_name not in _pipes.closed:
            _pipes.closed.append(self.stream_name)
        _deliver_stop()


def _guarded(stream: Any, name: str) -> io.TextIOWrapper | None:
    """``stream`` (sys.stdout or sys.stderr) rebuilt over a :class:`_PipeEnd` with the same
    encoding, errors and buffering, or None when it is not a pipe or socket (a terminal or
    a file: a broken pipe cannot happen there) or has no descriptor."""
    try:
        fd = stream.fileno()
        mode = os.fstat(fd).st_mode
    except (AttributeError, OSError, ValueError):
        return None
    if not (stat.S_ISFIFO(mode) or stat.S_ISSOCK(mode)):
        return None
    stream.flush()
    raw = _PipeEnd(fd, name)
    write_through = bool(getattr(stream, "write_through", False))
    # unbuffered (python -u): the text layer writes straight to the pipe, as before
    buffer: Any = raw if write_through else io.BufferedWriter(raw)
    return io.TextIOWrapper(
        buffer,
        encoding=stream.encoding,
        errors=stream.errors,
        newline="\n",
        line_buffering=bool(getattr(stream, "line_buffering", False)),
        write_through=write_through,
    )


def guard_output_pipes() -> None:
    """For the console script, before anything is written: sys.stdout and sys.stderr, when
    they are pipes or sockets, stop the command instead of raising BrokenPipeError once
    their reader has gone (module doc). Once per process; a no-op where there is no
    SIGPIPE (Windows)."""
    if SIGPIPE is None or _pipes.guarded:
        return
    _pipes.guarded = True
    for name in ("stdout", "stderr"):
        stream = getattr(sys, name, None)
        guarded = None if stream is None else _guarded(stream, name)
        if guarded is not None:
            setattr(sys, name, guarded)
