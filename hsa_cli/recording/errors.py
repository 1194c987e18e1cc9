"""Errors of the recording layer that are not bad input.

``RecordingWriteError`` is a failure of the run, not of the user's input: the disk filled
up or the file system refused a write while a recording was being written (``hsa log``,
``sweep``, ``play``, ``import``). Exit code 1, like a rig fault. The file written so far
stays a readable prefix (every chunk up to the last complete write; ``hsa recover``
finishes it). It could move to ``hsa_cli/errors.py`` beside the other classes.
"""

from __future__ import annotations

from hsa_cli.errors import HsaError


class RecordingWriteError(HsaError):
    """Writing a recording failed part way (disk full, I/O error, file size limit)."""

    exit_code = 1


__all__ = ["RecordingWriteError"]
