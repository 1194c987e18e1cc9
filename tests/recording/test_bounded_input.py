"""Bounded input: a FIFO or a device given as a recording fails at once; a file whose
records claim far more than it holds (a 33 KB file declaring a 1 GiB chunk, which zstd
would really inflate to 1 GiB) is one line of RecordingError, quickly, without the memory
-- in the reader, `hsa info` and `hsa recover`."""

from __future__ import annotations

import os
import struct
import subprocess
import sys
import tracemalloc
from pathlib import Path

import pytest
from typer.testing import CliRunner

from hsa_cli.cli.app import app
from hsa_cli.errors import RecordingError
from hsa_cli.recording import read_recording
from hsa_cli.recording.mcap_file import MAGIC

from ..conftest import REPO

runner = CliRunner()
GIB = 1 << 30


def _record(op: int, body: bytes) -> bytes:
    return struct.pack("<BQ", op, len(body)) + body


def _s(text: str) -> bytes:
    return struct.pack("<I", len(text)) + text.encode()


def _header() -> bytes:
    return MAGIC + _record(1, _s("") + _s("crafted"))


def _zero_bomb(size: int) -> bytes:
    """A valid zstd frame that decompresses to ``size`` zero bytes: RLE blocks of 128 KiB,
    4 bytes each (1 GiB in ~32 KB)."""
    block = 1 << 17
    n = size // block
    head = struct.pack("<I", 0xFD2FB528) + bytes([0xE0]) + struct.pack("<Q", size)
    return head + b"".join(
        struct.pack("<I", (i == n - 1) | (1 << 1) | (block << 3))[:3] + b"\x00" for i in range(n)
    )


def _finish(data: bytes) -> bytes:
    return (
        data + _record(15, struct.pack("<I", 0)) + _record(2, struct.pack("<QQI", 0, 0, 0)) + MAGIC
    )


def bomb_file(path: Path) -> Path:
    frame = _zero_bomb(GIB)
    chunk = struct.pack("<QQQI", 0, 0, GIB, 0) + _s("zstd") + struct.pack("<Q", len(frame)) + frame
    path.write_bytes(_finish(_header() + _record(6, chunk)))
    return path


def big_claim_file(path: Path) -> Path:
    """A record header claiming 1 GiB, then 33 KB: not a crash (no writer got that far)."""
    path.write_bytes(_header() + struct.pack("<BQ", 6, GIB) + b"\x00" * 33_000)
    return path


def test_bomb_is_real():
    import zstandard

    frame = _zero_bomb(1 << 24)
    assert len(frame) < 1000
    assert zstandard.ZstdDecompressor().decompress(frame) == bytes(1 << 24)


@pytest.mark.parametrize(
    "make,match",
    [
        (
            bomb_file,
            r"chunk at byte \d+ claims 1,073,741,824 bytes uncompressed from 32,7\d\d "
            r"compressed \(over 1000x: corrupt or a decompression bomb",
        ),
        (
            big_claim_file,
            r"record \(opcode 0x06\) at byte \d+ claims 1,073,741,824 bytes but the "
            r"file holds only 33,000 after it",
        ),
    ],
)
def test_claims_beyond_the_file_are_refused(tmp_path, make, match):
    p = make(tmp_path / "x.mcap")
    assert p.stat().st_size < 40_000
    tracemalloc.start()
    try:
        with pytest.raises(RecordingError, match=match) as info:
            read_recording(p)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak < 5_000_000, peak
    assert "\n" not in str(info.value)
    for args in (["info", str(p)], ["recover", str(p), "-o", str(tmp_path / "out.mcap")]):
        res = runner.invoke(app, args)
        assert res.exit_code == 2, res.output
        assert len(res.stderr.strip().splitlines()) == 1 and "Traceback" not in res.output
        assert "claims 1,073,741,824 bytes" in res.stderr
    assert not (tmp_path / "out.mcap").exists()


def test_a_crash_cut_chunk_is_still_a_truncated_file(tmp_path):
    """The bound does not catch real crashes: the chunk being written when the writer died
    is cut by less than the file holds."""
    from .test_csv_table import make_recording

    p = make_recording(tmp_path / "r.mcap", n=2000)
    data = p.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) // 2])
    rec = read_recording(cut)
    assert rec.recovered is not None and rec.message_count > 0


def _hsa(*args: str, timeout: float = 60) -> subprocess.CompletedProcess:
    """`hsa ARGS` in a child with 2 GiB of address space at most (a reader that swallowed
    /dev/zero would fail there, not take the machine's memory)."""
    code = (
        "import resource, sys; resource.setrlimit(resource.RLIMIT_AS, (2 << 30, 2 << 30));"
        "from hsa_cli.cli.app import main; sys.argv = ['hsa', *sys.argv[1:]]; main()"
    )
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(REPO), env.get("PYTHONPATH", "")])
    return subprocess.run(
        [sys.executable, "-c", code, *args],
        capture_output=True,
        text=True,
        timeout=timeout,
        env=env,
        stdin=subprocess.DEVNULL,
    )


def test_fifo_and_device_are_refused_at_once(tmp_path):
    fifo = tmp_path / "pipe.mcap"
    os.mkfifo(fifo)
    with pytest.raises(
        RecordingError,
        match=r"pipe.mcap: is a named pipe \(FIFO\), not a "
        r"regular file \(expected an .mcap recording\)",
    ):
        read_recording(fifo)
    with pytest.raises(RecordingError, match="/dev/zero: is a character device"):
        read_recording("/dev/zero")
    for path, what in ((fifo, "named pipe"), ("/dev/zero", "character device")):
        r = _hsa("info", str(path))
        assert r.returncode == 2, r.stderr
        assert what in r.stderr and len(r.stderr.strip().splitlines()) == 1
    r = _hsa("recover", "/dev/zero", "-o", str(tmp_path / "o.mcap"))
    assert r.returncode == 2 and "character device" in r.stderr
