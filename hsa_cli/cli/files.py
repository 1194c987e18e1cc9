"""Writing output files the way every command must: whole or not at all."""

from __future__ import annotations

import contextlib
import os
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import TextIO

from hsa_cli.errors import InputError


@contextlib.contextmanager
def atomic_text_file(path: Path, label: str, *, newline: str | None = None,
                     fsync: bool = False) -> Iterator[TextIO]:
    """Open a temp file beside ``path`` for writing and rename it over ``path`` on success.

    Any failure removes the temp file, so a failed command leaves no half-written output.
    ``label`` names the output in error messages (e.g. "--csv out.csv"); a missing folder
    or an OSError becomes a one-line InputError.
    """
    path = Path(path)
    directory = path.parent if str(path.parent) else Path(".")
    if not directory.is_dir():
        raise InputError(f"{label}: directory {directory} does not exist")
    try:
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=directory)
    except OSError as exc:
        raise InputError(f"{label}: cannot write ({exc.strerror or exc})") from None
    try:
        with os.fdopen(fd, "w", encoding="utf-8", newline=newline) as fh:
            yield fh
            if fsync:
                fh.flush()
                os.fsync(fh.fileno())
        os.replace(tmp, path)
    except OSError as exc:
        Path(tmp).unlink(missing_ok=True)
        raise InputError(f"{label}: cannot write ({exc.strerror or exc})") from None
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
