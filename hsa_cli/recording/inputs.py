"""Opening input files so that a wrong kind of path fails at once with one line.

A named pipe (FIFO) opened for reading blocks until someone writes to it, a device such as
``/dev/zero`` never ends: given as a recording or a CSV, either would hang the command or
fill the memory. ``open_input`` opens without blocking, checks with ``fstat`` that the
path is a regular file (the check and the read are on the same open file, so a path
swapped in between cannot slip through) and only then reads.
"""

from __future__ import annotations

import os
import stat
from pathlib import Path
from typing import BinaryIO

from hsa_cli.errors import RecordingError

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


__all__ = ["open_input"]
