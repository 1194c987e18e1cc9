"""Deprecated shim: the output policy lives in :mod:`hsa_cli.files` (kept until the last
caller moves over)."""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from pathlib import Path
from typing import TextIO

from hsa_cli.files import atomic_write


@contextlib.contextmanager
def atomic_text_file(path: Path, label: str, *, newline: str | None = None,
                     fsync: bool = False, force: bool = True) -> Iterator[TextIO]:
    """:func:`hsa_cli.files.atomic_write` for text."""
    with atomic_write(path, force=force, label=label, newline=newline, fsync=fsync) as fh:
        yield fh  # type: ignore[misc]
