"""Opening input files so that a wrong kind of path fails at once with one line: the
recordings, and the CSVs of `hsa predict -i`, `hsa fit hsa-length` and the importers.
Standard library only (it is on the start-up path of the commands that read a CSV).

A named pipe (FIFO) opened for reading blocks until someone writes to it, a device such as
``/dev/zero`` never ends: given as a recording or a CSV, either would hang the command or
fill the memory. ``open_input`` opens without blocking, checks with ``fstat`` that the
path is a regular file (the check and the read are on the same open file, so a path
swapped in between cannot slip through) and only then reads.
"""

from __future__ import annotations

import contextlib
import os
import stat
from collections.abc import Iterator
from pathlib import Path
from typing import BinaryIO

from hsa_cli.errors import InputError, RecordingError

_KINDS = (
    (stat.S_ISDIR, "is a directory"),
    (stat.S_ISFIFO, "is a named pipe (FIFO)"),
    (stat.S_ISCHR, "is a character device"),
    (stat.S_ISBLK, "is a block device"),
    (stat.S_ISSOCK, "is a socket"),
)


def open_input(path: str | Path, expected: str) -> BinaryIO:
    """``path`` opened for binary reading, or a one-line RecordingError naming it and what
    was ``expected`` (e.g. ``"an .mcap recording"``) when it is missing, unreadable or
    not a regular file."""
    p = Path(path)
    flags = os.O_RDONLY | getattr(os, "O_NONBLOCK", 0) | getattr(os, "O_CLOEXEC", 0)
    try:
        fd = os.open(p, flags)
    except FileNotFoundError:
        raise RecordingError(f"{p}: no such file (expected {expected})") from None
    except IsADirectoryError:
        raise RecordingError(f"{p}: is a directory (expected {expected})") from None
    except OSError as exc:
        raise RecordingError(
            f"{p}: cannot read ({exc.strerror or exc}; expected {expected})"
        ) from None
    try:
        mode = os.fstat(fd).st_mode
        if not stat.S_ISREG(mode):
            what = next((w for test, w in _KINDS if test(mode)), "is not a regular file")
            raise RecordingError(f"{p}: {what}, not a regular file (expected {expected})")
        if hasattr(os, "set_blocking"):
            os.set_blocking(fd, True)
        return os.fdopen(fd, "rb")
    except BaseException:
        os.close(fd)
        raise


class BoundedLines:
    """The physical lines of a text file opened with :func:`open_input`, each at most
    ``max_line_bytes``: a longer one is a one-line RecordingError after reading at most
    that much of it, as is a line that is not text. UTF-8 (a BOM on the first line is
    skipped); ``fallback`` ("cp1252": what Windows tools may write) is tried for a line
    that is not UTF-8. ``n`` is the number of the line last read (1-based); ``expected``
    says in the errors what the file should have been."""

    def __init__(
        self,
        raw: BinaryIO,
        path: Path,
        *,
        max_line_bytes: int,
        expected: str,
        fallback: str | None = None,
    ) -> None:
        self.raw, self.path, self.n = raw, path, 0
        self.max_line_bytes, self.expected, self.fallback = max_line_bytes, expected, fallback

    def __iter__(self) -> Iterator[str]:
        limit = self.max_line_bytes
        while True:
            line = self.raw.readline(limit + 1)
            if not line:
                return
            self.n += 1
            if len(line) > limit:
                raise RecordingError(
                    f"{self.path}: line {self.n} is longer than {limit:,} bytes "
                    f"(expected {self.expected})"
                )
            text, reason = _decoded(line, "utf-8-sig" if self.n == 1 else "utf-8")
            if text is None and self.fallback is not None:
                text, reason = _decoded(line, self.fallback)
            if text is None:
                what = "text" if self.fallback is not None else "UTF-8 text"
                raise RecordingError(
                    f"{self.path}: line {self.n} is not {what} ({reason}; expected {self.expected})"
                )
            yield text


def _decoded(line: bytes, encoding: str) -> tuple[str | None, str]:
    """``line`` decoded, or None and why not."""
    try:
        return line.decode(encoding), ""
    except UnicodeDecodeError as exc:
        return None, exc.reason


MAX_CSV_LINE_BYTES = 1 << 16  # a row of a few dozen numbers needs < 1 KiB


def shown_cell(cell: str) -> str:
    """A CSV cell for a one-line error: repr, cut to 40 characters."""
    return repr(cell if len(cell) <= 40 else cell[:40] + "...")


@contextlib.contextmanager
def field_limit(limit: int) -> Iterator[None]:
    """csv's field size limit set to ``limit`` for the block (one field may fill a line
    of BoundedLines), the old limit back after it."""
    import csv

    old = csv.field_size_limit(limit)
    try:
        yield
    finally:
        csv.field_size_limit(old)


@contextlib.contextmanager
def csv_rows(
    path: str | Path, expected: str, *, max_line_bytes: int = MAX_CSV_LINE_BYTES
) -> Iterator[tuple[list[str], Iterator[tuple[int, dict[str, str]]]]]:
    """The header (names stripped) and the rows of a CSV file as ``(line number, {column:
    cell})``, read through :func:`open_input` and :class:`BoundedLines` (a FIFO, a device,
    an over-long line or a line that is not UTF-8 text is a one-line error naming the file
    and ``expected``, never a hang or a traceback); a malformed CSV is an InputError too.
    A row shorter than the header has "" for the missing cells."""
    import csv  # here: only the commands that read a CSV pay for it at start-up

    p = Path(path)
    with open_input(p, expected) as raw:
        lines = BoundedLines(raw, p, max_line_bytes=max_line_bytes, expected=expected)
        reader = csv.reader(lines, strict=True)  # a stray quote is an error, not a field

        def rows(header: list[str]) -> Iterator[tuple[int, dict[str, str]]]:
            try:
                for row in reader:
                    if row:
                        cells = dict(zip(header, row, strict=False))
                        yield reader.line_num, {h: cells.get(h, "") for h in header}
            except csv.Error as exc:
                raise InputError(f"{p}: malformed CSV ({exc}; expected {expected})") from None
            except OSError as exc:
                raise InputError(f"{p}: cannot read ({exc.strerror or exc})") from None

        with field_limit(max_line_bytes):
            try:
                header = [h.strip() for h in next(reader, [])]
            except csv.Error as exc:
                raise InputError(f"{p}: malformed CSV ({exc}; expected {expected})") from None
            yield header, rows(header)
