"""Faults for the run tests of sweep and play: a disk that fills up, servo stops seen."""

from __future__ import annotations

import errno
import os
from pathlib import Path
from typing import Any


class FullDisk:
    """``os.write`` into the file at ``path`` takes ``room_bytes`` in all, then fails with
    ENOSPC (a partial write first, as a real file system does); every other file
    descriptor writes as usual. The file is found by its inode, so it works however the
    recording layer opens it (its sink's own reference to os.write is replaced too)."""

    def __init__(self, monkeypatch: Any, path: Path, room_bytes: int) -> None:
        self.path = Path(path)
        self.room_bytes = int(room_bytes)
        self.written = 0
        self.refused = 0
        self._real = os.write
        monkeypatch.setattr(os, "write", self._write)
        from hsa_cli.recording import mcap_file

        if hasattr(mcap_file, "_os_write"):  # the writer's sink binds os.write at import
            monkeypatch.setattr(mcap_file, "_os_write", self._write)

    def _ours(self, fd: int) -> bool:
        try:
            a, b = os.fstat(fd), os.stat(self.path)
        except OSError:
            return False
        return (a.st_dev, a.st_ino) == (b.st_dev, b.st_ino)

    def _write(self, fd: int, data: Any) -> int:
        if not self._ours(fd):
            return self._real(fd, data)
        room = self.room_bytes - self.written
        if room <= 0:
            self.refused += 1
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        n = self._real(fd, bytes(memoryview(data)[:room]))
        self.written += n
        return n


class StopLog:
    """Records every ServoArray.stop(mode) (and still stops)."""

    def __init__(self, monkeypatch: Any) -> None:
        from hsa_cli.hardware.servos import ServoArray

        self.modes: list[str] = []
        real = ServoArray.stop

        def stop(array: Any, mode: str = "hold") -> None:
            self.modes.append(mode)
            return real(array, mode)

        monkeypatch.setattr(ServoArray, "stop", stop)
