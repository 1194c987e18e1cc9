"""RecordingWriter under faults: an existing file, a missing folder, a start that fails,
a disk that fills up while writing (simulated in-process, and for real with a file-size
limit in a child process). Afterwards the file is a readable prefix that `hsa recover`
finishes, and the error is one line with exit code 1."""

from __future__ import annotations

import errno
import os
import subprocess
import sys
import textwrap
import time

import pytest
from typer.testing import CliRunner

from hsa_cli.cli.app import app
from hsa_cli.clock import FastClock
from hsa_cli.errors import HsaError, InputError
from hsa_cli.mocap import BodyPose, MocapFrame
from hsa_cli.recording import RecordingWriter, read_recording
from hsa_cli.recording import mcap_file as mio
from hsa_cli.recording.errors import RecordingWriteError

T0 = 1_767_225_600.0
runner = CliRunner()


def _frame(i: int, t: float) -> MocapFrame:
    return MocapFrame(
        i,
        i / 100,
        t,
        {
            "base": BodyPose("base", 1, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0, 1.0)),
            "platform": BodyPose("platform", 2, (1e-4 * i, 0.0, 0.12), (0.0, 0.0, 0.0, 1.0)),
        },
    )


def test_existing_file_is_refused_without_force(tmp_path):
    p = tmp_path / "r.mcap"
    p.write_bytes(b"precious")
    with pytest.raises(InputError, match=r"r\.mcap exists \(use --force to replace it\)"):
        RecordingWriter(p, background_flush=False)
    assert p.read_bytes() == b"precious"
    with RecordingWriter(p, background_flush=False, force=True) as w:
        w.write_mocap_frame(_frame(0, T0))
    assert len(read_recording(p).pose("base")) == 1


def test_label_names_the_option(tmp_path):
    p = tmp_path / "r.mcap"
    p.write_bytes(b"x")
    with pytest.raises(InputError, match=r"^--out .*r\.mcap: .* exists"):
        RecordingWriter(p, background_flush=False, label=f"--out {p}")


def test_missing_folder_is_the_files_error_and_creates_nothing(tmp_path):
    with pytest.raises(
        InputError,
        match=r"folder .*nodir does not exist \(expected an "
        r"existing folder",
    ):
        RecordingWriter(tmp_path / "nodir" / "r.mcap")
    assert list(tmp_path.iterdir()) == []


def _failing_write(after_bytes: int, err: int = errno.ENOSPC):
    """An os.write that accepts ``after_bytes`` bytes in total, then fails like a full
    disk (a partial write first, as the kernel does at the limit)."""
    left = [after_bytes]

    def write(fd: int, data) -> int:
        if left[0] <= 0:
            raise OSError(err, os.strerror(err))
        n = min(len(data), left[0])
        left[0] -= n
        return os.write(fd, data[:n])

    return write


def test_start_that_fails_leaves_no_file(tmp_path, monkeypatch):
    monkeypatch.setattr(mio, "_os_write", _failing_write(20))
    p = tmp_path / "r.mcap"
    with pytest.raises(
        RecordingWriteError,
        match=r"r\.mcap: cannot start the recording "
        r"\(No space left on device\)",
    ):
        RecordingWriter(p, command="test")
    assert not p.exists() and list(tmp_path.iterdir()) == []


def test_disk_full_while_writing(tmp_path, monkeypatch):
    """The write that hits the full disk raises a one-line RecordingWriteError (exit 1);
    the file is cut back to its last complete record; later writes raise the same; closing
    works and does not raise again; the file reads as a crash-cut recording and `hsa
    recover` finishes it."""
    p = tmp_path / "r.mcap"
    clock = FastClock(T0)
    good = 0
    with pytest.raises(RecordingWriteError) as info:  # noqa: PT012, SIM117
        with RecordingWriter(p, clock=clock, background_flush=False, chunk_bytes=8192) as w:
            for i in range(100):
                clock.sleep(0.01)
                w.write_mocap_frame(_frame(i, clock.now()))
            w.flush()
            good = 100
            size_ok = p.stat().st_size
            w._sink.write_fn = _failing_write(3000)
            for i in range(100, 10_000):
                clock.sleep(0.01)
                w.write_mocap_frame(_frame(i, clock.now()))
    err = info.value
    assert isinstance(err, HsaError) and err.exit_code == 1
    msg = str(err)
    assert "\n" not in msg and "cannot write the recording (No space left on device)" in msg
    assert "hsa recover" in msg
    assert w.failed
    with pytest.raises(RecordingWriteError, match="No space left"):
        w.write_mocap_frame(_frame(0, clock.now()))
    w.close()  # again: nothing to do, no second error
    size = p.stat().st_size
    assert size_ok < size <= size_ok + 3000
    rec = read_recording(p)
    assert rec.recovered is not None and "without a footer" in rec.recovered.reason
    assert rec.recovered.bytes_used == size  # ends exactly at a record boundary
    n = len(rec.pose("platform"))
    assert good <= n < 10_000
    out = tmp_path / "fixed.mcap"
    res = runner.invoke(app, ["recover", str(p), "-o", str(out)])
    assert res.exit_code == 0, res.output
    assert read_recording(out).recovered is None and len(read_recording(out).pose("base")) == n


def test_disk_full_while_finishing(tmp_path):
    p = tmp_path / "r.mcap"
    clock = FastClock(T0)
    w = RecordingWriter(p, clock=clock, background_flush=False)
    for i in range(50):
        clock.sleep(0.01)
        w.write_mocap_frame(_frame(i, clock.now()))
    w.flush()
    w._sink.write_fn = _failing_write(100)
    with pytest.raises(RecordingWriteError, match="No space left"):
        w.close()
    w.close()
    rec = read_recording(p)
    assert rec.recovered is not None and len(rec.pose("base")) == 50


def test_disk_full_in_the_background_flush_is_raised_by_the_next_call(tmp_path):
    p = tmp_path / "r.mcap"
    w = RecordingWriter(p, flush_interval_s=0.02)
    w.write_mocap_frame(_frame(0, T0))
    w.flush()
    w._sink.write_fn = _failing_write(0, errno.EIO)
    w.write_mocap_frame(_frame(1, T0 + 0.01))  # buffered; the flush thread writes it
    deadline = time.monotonic() + 10
    while not w.failed and time.monotonic() < deadline:
        time.sleep(0.01)
    assert w.failed
    with pytest.raises(RecordingWriteError, match="Input/output error"):
        w.write_servo_state(T0 + 0.02, [0, 0, 0, 0], [1500] * 4, False)
    w.close()
    # not heard by any call yet: close() raises it
    q = tmp_path / "q.mcap"
    w = RecordingWriter(q, flush_interval_s=0.02)
    w.write_mocap_frame(_frame(0, T0))
    w._sink.write_fn = _failing_write(0)
    deadline = time.monotonic() + 10
    while not w.failed and time.monotonic() < deadline:
        time.sleep(0.01)
    with pytest.raises(RecordingWriteError):
        w.close()
    assert read_recording(q).recovered is not None


def test_an_error_on_its_way_out_is_not_replaced(tmp_path):
    """Inside `with`, another error (the rig failing, Ctrl-C) stays the error even when
    finishing the file fails too."""
    p = tmp_path / "r.mcap"
    with pytest.raises(KeyboardInterrupt):  # noqa: PT012, SIM117
        with RecordingWriter(p, background_flush=False) as w:
            w.write_mocap_frame(_frame(0, T0))
            w._sink.write_fn = _failing_write(0)
            raise KeyboardInterrupt
    assert w.failed and read_recording(p).recovered is not None


# ---------------------------------------------------------------------------------------
# A real limit: RLIMIT_FSIZE makes the kernel refuse writes past a size (EFBIG), as a
# full disk refuses them (ENOSPC): no simulation in the writer's code path.

CHILD = textwrap.dedent("""
    import resource, signal, sys
    signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # get EFBIG instead of being killed
    limit = int(sys.argv[2])
    resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit))
    from hsa_cli.mocap import BodyPose, MocapFrame
    from hsa_cli.recording import RecordingWriter
    from hsa_cli.clock import FastClock
    clock = FastClock(1_767_225_600.0)
    try:
        with RecordingWriter(sys.argv[1], clock=clock, background_flush=False,
                             chunk_bytes=4096) as w:
            for i in range(100_000):
                clock.sleep(0.01)
                w.write_mocap_frame(MocapFrame(i, i / 100, clock.now(), {
                    "b": BodyPose("b", 1, (i * 1e-6, 0.0, 0.1), (0.0, 0.0, 0.0, 1.0))}))
    except Exception as exc:
        print(type(exc).__name__, getattr(exc, "exit_code", None), exc)
""")


def _child(*args: str, code: str = CHILD) -> subprocess.CompletedProcess:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([os.getcwd(), env.get("PYTHONPATH", "")])
    return subprocess.run(
        [sys.executable, "-c", code, *args], capture_output=True, text=True, env=env, timeout=120
    )


@pytest.fixture()
def repo_cwd(monkeypatch):
    from ..conftest import REPO

    monkeypatch.chdir(REPO)


def test_file_size_limit_in_a_real_process(tmp_path, repo_cwd):
    p = tmp_path / "r.mcap"
    r = _child(str(p), "60000")
    assert r.stderr == "", r.stderr
    name, code, msg = r.stdout.strip().split(" ", 2)
    assert name == "RecordingWriteError" and code == "1"
    assert "cannot write the recording (File too large)" in msg
    assert 0 < p.stat().st_size <= 60000
    rec = read_recording(p)
    assert rec.recovered is not None and rec.recovered.bytes_used == p.stat().st_size
    assert len(rec.pose("b")) > 100


def test_file_size_limit_at_start_leaves_no_file(tmp_path, repo_cwd):
    p = tmp_path / "r.mcap"
    r = _child(str(p), "40")
    assert "RecordingWriteError 1" in r.stdout and "cannot start the recording" in r.stdout
    assert not p.exists()


def test_a_write_that_takes_nothing_is_a_full_disk(tmp_path):
    p = tmp_path / "r.mcap"
    w = RecordingWriter(p, background_flush=False)
    w.write_mocap_frame(_frame(0, T0))
    w._sink.write_fn = lambda fd, data: 0
    with pytest.raises(RecordingWriteError, match="No space left on device"):
        w.flush()
    w.close()
    assert read_recording(p).recovered is not None
