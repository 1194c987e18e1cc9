"""One output policy for every command that writes a file.

The rules (docs/reliability.md and the README say the same to users):

* An existing file is never replaced without ``--force`` (:func:`check_new_output`).
* The folder a file goes into must exist: a missing parent folder is an error naming that
  folder, the same for every command (an output *folder* a command fills, such as
  ``hsa play --out DIR``, is created, but its own parent must exist: :func:`ensure_output_dir`).
* A file that is produced in one go is written whole or not at all: a temp file made with
  :mod:`tempfile` in the target's folder (never a fixed ``OUT.tmp`` name that could follow a
  planted symlink), then renamed over the target (:func:`atomic_write`).
* The result gets the permissions the user's umask gives a new file (``mkstemp`` alone
  would leave 0600, so colleagues could not read a model or a calibrated rig).

Streaming recordings (``log``, ``sweep``, ``play``) cannot be renamed into place at the end
without losing the crash-safety of writing as they go; they use :func:`open_new_stream`,
which applies the same refusal and folder rules and creates no file until it can start.
Only the standard library is imported here: this module is on every command's start-up path.
"""

from __future__ import annotations

import contextlib
import os
import stat
from collections.abc import Iterator
from pathlib import Path
from typing import IO, Any

from hsa_cli.errors import InputError


def umask_mode(base: int = 0o666) -> int:
    """The permission bits a new file gets under the process umask (``base & ~umask``)."""
    mask = os.umask(0)
    os.umask(mask)
    return base & ~mask


def _label(path: Path, label: str | None) -> str:
    return label if label else str(path)


def check_output_folder(path: str | Path, label: str | None = None) -> Path:
    """The folder ``path`` goes into; an InputError naming it when it does not exist."""
    path = Path(path)
    folder = path.parent if str(path.parent) else Path(".")
    if not folder.is_dir():
        what = "is not a folder" if folder.exists() else "does not exist"
        raise InputError(
            f"{_label(path, label)}: folder {folder} {what} "
            "(expected an existing folder to write into; create it first)"
        )
    return folder


def check_new_output(path: str | Path, *, force: bool, label: str | None = None) -> Path:
    """Check that ``path`` may be written: its folder exists, it is not a folder, and it
    does not exist unless ``force``. Returns ``path`` as a Path; raises InputError."""
    path = Path(path)
    check_output_folder(path, label)
    if path.is_dir():
        raise InputError(f"{_label(path, label)}: {path} is a folder (expected a file name)")
    if path.is_symlink() and not path.exists():
        raise InputError(
            f"{_label(path, label)}: {path} is a dangling symbolic link "
            "(expected a plain file name)"
        )
    if path.exists() and not force:
        raise InputError(f"{_label(path, label)}: {path} exists (use --force to replace it)")
    if path.exists() and not path.is_file():
        raise InputError(
            f"{_label(path, label)}: {path} is not a regular file (expected a file name)"
        )
    return path


def ensure_output_dir(path: str | Path, label: str | None = None) -> Path:
    """Create the output folder ``path`` if needed (its parent must exist)."""
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise InputError(
            f"{_label(path, label)}: {path} exists and is not a folder "
            "(expected a folder for the output files)"
        )
    if not path.exists():
        check_output_folder(path, label)
        try:
            path.mkdir()
        except FileExistsError:
            pass
        except OSError as exc:
            raise InputError(
                f"{_label(path, label)}: cannot create folder ({exc.strerror or exc})"
            ) from None
    return path


def _oserror(label: str, exc: OSError) -> InputError:
    return InputError(f"{label}: cannot write ({exc.strerror or exc})")


@contextlib.contextmanager
def atomic_write(
    path: str | Path,
    *,
    force: bool = True,
    label: str | None = None,
    binary: bool = False,
    newline: str | None = None,
    fsync: bool = True,
    error: type[InputError] = InputError,
) -> Iterator[IO[Any]]:
    """Open a temp file beside ``path``; on success give it the umask's permissions and
    rename it over ``path``. Any failure removes the temp file and leaves ``path`` as it was.

    ``force=False`` refuses an existing ``path`` (checked before anything is written, and
    again at the rename so a file that appeared meanwhile is not replaced). An OSError
    becomes a one-line ``error`` naming ``label`` (default: the path).
    """
    path = Path(path)
    name = _label(path, label)
    check_new_output(path, force=force, label=name)
    folder = path.parent if str(path.parent) else Path(".")
    import tempfile  # here, not at the top: ~4 ms of start-up only writing commands need

    try:
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=folder)
    except OSError as exc:
        raise error(_oserror(name, exc).args[0]) from None
    try:
        fh: IO[Any] = (
            os.fdopen(fd, "wb") if binary else os.fdopen(fd, "w", encoding="utf-8", newline=newline)
        )
        with fh:
            yield fh
            fh.flush()
            if fsync:
                os.fsync(fh.fileno())
        os.chmod(tmp, umask_mode())
        if force:
            os.replace(tmp, path)
        else:
            # link() fails if the target appeared meanwhile: never replace without --force.
            try:
                os.link(tmp, path)
            except FileExistsError:
                raise InputError(f"{name}: {path} exists (use --force to replace it)") from None
            except OSError:  # file systems without hard links: best effort
                if path.exists():
                    raise InputError(f"{name}: {path} exists (use --force to replace it)") from None
                os.replace(tmp, path)
            else:
                os.unlink(tmp)
    except OSError as exc:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise error(_oserror(name, exc).args[0]) from None
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise


def write_text(
    path: str | Path,
    text: str,
    *,
    force: bool = True,
    label: str | None = None,
    newline: str | None = None,
) -> None:
    """Write ``text`` to ``path`` whole or not at all (:func:`atomic_write`)."""
    with atomic_write(path, force=force, label=label, newline=newline) as fh:
        fh.write(text)


def open_new_stream(path: str | Path, *, force: bool, label: str | None = None) -> IO[bytes]:
    """Open ``path`` for a streaming binary write (a recording written as it goes).

    Same rules as :func:`check_new_output`; without ``force`` the file is created with
    ``O_EXCL``, so a file that appeared since the check is not replaced either. The file
    gets the umask's permissions. A recording that then fails to start must be removed by
    the caller (:func:`discard_stream`), so no 0-byte file is left behind.
    """
    path = Path(path)
    name = _label(path, label)
    check_new_output(path, force=force, label=name)
    flags = os.O_WRONLY | os.O_CREAT | (os.O_TRUNC if force else os.O_EXCL)
    flags |= getattr(os, "O_NOFOLLOW", 0) if not force else 0
    try:
        fd = os.open(path, flags, 0o666)
    except FileExistsError:
        raise InputError(f"{name}: {path} exists (use --force to replace it)") from None
    except OSError as exc:
        raise _oserror(name, exc) from None
    try:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode):
            raise InputError(f"{name}: {path} is not a regular file (expected a file name)")
        return os.fdopen(fd, "wb")
    except BaseException:
        os.close(fd)
        raise


def discard_stream(fh: IO[bytes], path: str | Path) -> None:
    """Close and remove a stream opened by :func:`open_new_stream` that never started."""
    with contextlib.suppress(OSError):
        fh.close()
    with contextlib.suppress(OSError):
        os.unlink(path)
