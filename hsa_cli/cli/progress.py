"""Progress of long runs on stderr (``hsa sweep``, ``hsa play``; meant for ``hsa log`` too).

One small object, :class:`RunProgress`, shows *done/total*, the elapsed wall time and an
ETA, plus a short status text:

* stderr is a terminal (as rich sees it): a rich progress bar, redrawn in place;
* stderr is not a terminal (a pipe, a log file, CI, ``nohup``): one plain, complete line
  every ``interval_s`` (default 10 s) or every ``percent_step`` % (default 10 %), whichever
  comes first, and a last line when the run ends. Never a half-drawn bar, never two
  messages on one line: every line is written whole, with its newline, straight to stderr
  (no re-wrapping at 80 columns);
* ``mode="off"`` (``-q/--quiet``, ``--json``): nothing at all.

Use::

    with progress_for("sweep", total=81, unit="states", quiet=q, verbose=v) as prog:
        ...
        prog.update(done=k + 1, status="settled 12  bad 0")   # cheap: call it often
        prog.detail("state 12/81 #1234 settled")               # only with -v/--verbose
        prog.info("0.15 rpm: 24 min 37 s (long)")              # unless quiet

``done``/``total`` are in the caller's units (states, keyframes, seconds of trajectory);
with ``unit="s"`` they print as h:mm:ss. ``total=None`` (a run with no known end, e.g. a log
until Ctrl-C) shows done and elapsed only. The ETA is the wall time still needed at the rate
done so far (so it is right on the simulated fast clock and on the rig alike); "-" until
something is done. Only the standard library is imported until a bar is drawn.
"""

from __future__ import annotations

import math
import sys
import time
from collections.abc import Callable
from typing import IO, Any

from hsa_cli.errors import InputError

MODES = ("auto", "bar", "lines", "off")
LINE_INTERVAL_S = 10.0
LINE_PERCENT_STEP = 10.0
BAR_REFRESH_S = 0.1  # rich redraws itself; updates closer than this only store the numbers


def hms(seconds: float) -> str:
    """``h:mm:ss`` (``-`` for an unknown or infinite time)."""
    if seconds is None or not math.isfinite(seconds):
        return "-"
    s = max(int(round(seconds)), 0)
    return f"{s // 3600:d}:{s % 3600 // 60:02d}:{s % 60:02d}"


def human_duration(seconds: float) -> str:
    """A duration for people: ``3 h 20 min``, ``24 min 37 s``, ``45 s``, ``0.4 s``."""
    if seconds is None or not math.isfinite(seconds):
        return "unknown"
    if seconds < 10:
        return f"{seconds:.1f} s"
    s = int(round(seconds))
    if s < 60:
        return f"{s} s"
    if s < 3600:
        return f"{s // 60} min {s % 60} s" if s % 60 else f"{s // 60} min"
    m = int(round(seconds / 60))
    return f"{m // 60} h {m % 60} min" if m % 60 else f"{m // 60} h"


def check_quiet_verbose(quiet: bool, verbose: bool) -> None:
    """``-q`` and ``-v`` together are a contradiction: an InputError naming both."""
    if quiet and verbose:
        raise InputError("-q/--quiet and -v/--verbose: expected at most one of the two")


class RunProgress:
    """Progress of one long run on stderr; a context manager (see the module doc).

    label: what runs ("sweep", "play composite"). total: the amount of work in ``unit``
    (None: unknown). mode: "auto" (bar on a terminal, else lines), "bar", "lines", "off".
    verbose: :meth:`detail` lines are shown. stream: where lines go (default: the current
    ``sys.stderr``, looked up at each write). wall: the wall clock for elapsed and ETA
    (injectable for tests).
    """

    def __init__(
        self,
        label: str,
        total: float | None = None,
        *,
        unit: str = "",
        mode: str = "auto",
        verbose: bool = False,
        interval_s: float = LINE_INTERVAL_S,
        percent_step: float = LINE_PERCENT_STEP,
        stream: IO[str] | None = None,
        wall: Callable[[], float] = time.monotonic,
    ) -> None:
        if mode not in MODES:
            raise InputError(f"progress mode {mode!r}: expected one of {', '.join(MODES)}")
        self.label = label
        self.total = None if total is None else float(total)
        self.unit = unit
        self.verbose = verbose
        self.interval_s = float(interval_s)
        self.percent_step = float(percent_step)
        self._stream = stream
        self._wall = wall
        self.done = 0.0
        self.status = ""
        self.lines_written = 0
        if mode == "auto":
            mode = "bar" if self._is_terminal() else "lines"
        self.mode = mode
        self._t0 = math.nan
        self._last_line_t = math.nan
        self._last_line_done: float | None = None
        self._next_pct = self.percent_step
        self._bar: Any = None
        self._task: Any = None
        self._last_bar_t = -math.inf
        self._closed = False

    # -- where things go -----------------------------------------------------------------
    def _out(self) -> IO[str]:
        return self._stream if self._stream is not None else sys.stderr

    def _is_terminal(self) -> bool:
        if self._stream is not None:
            isatty = getattr(self._stream, "isatty", None)
            try:
                return bool(isatty()) if isatty is not None else False
            except ValueError:
                return False
        from hsa_cli.cli.common import err_console

        return err_console.is_terminal

    def _write_line(self, text: str) -> None:
        if self._bar is not None:  # above the bar, which rich redraws below it
            self._bar.console.print(text, soft_wrap=True, highlight=False, markup=False)
            return
        out = self._out()
        out.write(text.rstrip("\n") + "\n")
        out.flush()

    # -- life cycle ----------------------------------------------------------------------
    def __enter__(self) -> RunProgress:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def start(self) -> None:
        """Start the clock (and draw the bar). Called by ``with``."""
        self._t0 = self._wall()
        self._last_line_t = self._t0
        if self.mode == "bar":
            from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

            from hsa_cli.cli.common import err_console

            console = err_console
            if self._stream is not None:
                from rich.console import Console

                console = Console(file=self._stream, force_terminal=True)
            self._bar = Progress(
                TextColumn("[bold]{task.description}"),
                BarColumn(),
                TextColumn("{task.fields[count]}"),
                TimeElapsedColumn(),
                TextColumn("ETA {task.fields[eta]}"),
                TextColumn("{task.fields[status]}"),
                console=console,
                transient=False,
            )
            self._task = self._bar.add_task(
                self.label, total=self.total, count=self._count(), eta="-", status=""
            )
            self._bar.start()

    def close(self) -> None:
        """Stop the bar, or write the last line (done, elapsed). Idempotent."""
        if self._closed:
            return
        self._closed = True
        if self._bar is not None:
            self._refresh_bar(force=True)
            self._bar.stop()
            self._bar = None
        elif (
            self.mode == "lines"
            and math.isfinite(self._t0)
            and (self._last_line_done != self.done or self.lines_written == 0)
        ):
            self._emit()

    # -- numbers -------------------------------------------------------------------------
    def elapsed_s(self) -> float:
        return self._wall() - self._t0 if math.isfinite(self._t0) else 0.0

    def eta_s(self) -> float:
        """Wall time still needed at the rate so far (NaN: unknown)."""
        if self.total is None or self.done <= 0:
            return math.nan
        left = max(self.total - self.done, 0.0)
        return self.elapsed_s() * left / self.done

    def percent(self) -> float | None:
        if self.total is None or self.total <= 0:
            return None
        return min(100.0, 100.0 * self.done / self.total)

    def _amount(self, x: float) -> str:
        if self.unit == "s":
            return hms(x)
        return f"{x:,.0f}" if float(x).is_integer() else f"{x:,.1f}"

    def _count(self) -> str:
        unit = "" if self.unit in ("", "s") else f" {self.unit}"
        if self.total is None:
            return f"{self._amount(self.done)}{unit}"
        return f"{self._amount(self.done)}/{self._amount(self.total)}{unit}"

    def line(self) -> str:
        """The plain progress line as it would be written now."""
        pct = self.percent()
        parts = [
            f"{self.label}: {self._count()}" + (f" ({pct:.0f}%)" if pct is not None else ""),
            f"elapsed {hms(self.elapsed_s())}",
        ]
        if self.total is not None:
            parts.append(f"ETA {hms(self.eta_s())}")
        if self.status:
            parts.append(self.status)
        return "  ".join(parts)

    # -- updates -------------------------------------------------------------------------
    def update(
        self,
        done: float | None = None,
        *,
        advance: float = 0.0,
        status: str | None = None,
        total: float | None = None,
    ) -> None:
        """Set ``done`` (or add ``advance``), the status text, a new total. Cheap: callers
        may call it on every step; a line is written only when one is due."""
        if done is not None:
            self.done = float(done)
        self.done += advance
        if status is not None:
            self.status = status
        if total is not None:
            self.total = float(total)
        if self.mode == "lines":
            now = self._wall()
            pct = self.percent()
            if now - self._last_line_t >= self.interval_s or (
                pct is not None and pct >= self._next_pct
            ):
                self._emit()
        elif self._bar is not None:
            self._refresh_bar()

    def _emit(self) -> None:
        self._write_line(self.line())
        self.lines_written += 1
        self._last_line_t = self._wall()
        self._last_line_done = self.done
        pct = self.percent()
        if pct is not None and self.percent_step > 0:
            self._next_pct = (math.floor(pct / self.percent_step) + 1) * self.percent_step

    def _refresh_bar(self, force: bool = False) -> None:
        now = self._wall()
        if not force and now - self._last_bar_t < BAR_REFRESH_S:
            return
        self._last_bar_t = now
        self._bar.update(
            self._task,
            completed=self.done,
            total=self.total,
            count=self._count(),
            eta=hms(self.eta_s()),
            status=self.status,
        )

    def info(self, text: str) -> None:
        """A line for the user (a notice), unless the progress is off (quiet)."""
        if self.mode != "off":
            self._write_line(text)

    def detail(self, text: str) -> None:
        """A line shown only with -v/--verbose (per state, per keyframe, each retry)."""
        if self.verbose and self.mode != "off":
            self._write_line(text)


def progress_for(
    label: str,
    total: float | None = None,
    *,
    unit: str = "",
    quiet: bool = False,
    verbose: bool = False,
    json_out: bool = False,
    **kwargs: Any,
) -> RunProgress:
    """The progress of a command's run from its -q/-v/--json options (quiet or --json: off;
    -q with -v: an InputError). Other keyword arguments go to :class:`RunProgress`."""
    check_quiet_verbose(quiet, verbose)
    mode = "off" if quiet or json_out else kwargs.pop("mode", "auto")
    kwargs.pop("mode", None)
    return RunProgress(label, total, unit=unit, mode=mode, verbose=verbose, **kwargs)
