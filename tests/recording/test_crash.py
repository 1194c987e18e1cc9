"""kill -9 a real writer process, then read what it left: everything up to its last flush."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time

import numpy as np

from hsa_cli.recording import read_recording, rewrite_recording

CHILD = textwrap.dedent("""
    import sys, time
    from hsa_cli.mocap import BodyPose, MocapFrame
    from hsa_cli.recording import RecordingWriter
    path, mode = sys.argv[1], sys.argv[2]
    w = RecordingWriter(path, command="crash test", flush_interval_s=0.2)
    i = 0
    while True:
        w.write_mocap_frame(MocapFrame(i, i / 1000, time.time(), {
            "base": BodyPose("base", 1, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0, 1.0)),
            "platform": BodyPose("platform", 2, (i * 1e-6, 0.0, 0.1), (0.0, 0.0, 0.0, 1.0))}))
        i += 1
        if mode == "explicit" and i % 200 == 0:
            w.flush()
            print("F", i, flush=True)  # frames 0..i-1 are in the OS's hands now
        if mode == "idle" and i == 300:
            print("W", i, flush=True)
            time.sleep(600)  # only the background timer can flush now
""")


def _spawn(path, mode):
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([os.getcwd(), env.get("PYTHONPATH", "")])
    return subprocess.Popen(
        [sys.executable, "-c", CHILD, str(path), mode], stdout=subprocess.PIPE, text=True, env=env
    )


def _frames(rec):
    return rec.pose("platform").frame_number


def test_kill9_recovers_up_to_last_flush(tmp_path):
    path = tmp_path / "crash.mcap"
    child = _spawn(path, "explicit")
    try:
        last = 0
        for line in child.stdout:
            last = int(line.split()[1])
            if last >= 1000:
                break
        child.send_signal(signal.SIGKILL)  # while it keeps writing
        child.wait(timeout=30)
    finally:
        if child.poll() is None:
            child.kill()
    rec = read_recording(path)
    assert rec.recovered is not None
    info = rec.recovered
    assert info.bytes_used <= info.bytes_total and info.chunks > 0
    assert info.messages == rec.message_count
    frames = _frames(rec)
    # every frame up to the last reported flush, with no holes, both bodies
    assert len(frames) >= last
    np.testing.assert_array_equal(frames, np.arange(len(frames)))
    assert len(rec.pose("base")) == len(frames)
    np.testing.assert_allclose(rec.pose("platform").position_m[:, 0], frames * 1e-6)
    assert rec.metadata["command"] == "crash test"
    # and `recover` turns it into a finished file with the same content
    out = tmp_path / "fixed.mcap"
    assert rewrite_recording(rec, out) == rec.message_count
    fixed = read_recording(out)
    assert fixed.recovered is None
    np.testing.assert_array_equal(_frames(fixed), frames)


def test_idle_writer_is_flushed_by_its_timer(tmp_path):
    path = tmp_path / "idle.mcap"
    child = _spawn(path, "idle")
    try:
        assert child.stdout.readline().split() == ["W", "300"]
        # no explicit flush happened: the background timer must get all 300 frames out
        deadline = time.monotonic() + 30  # generous: the machine may be busy
        n = 0
        while time.monotonic() < deadline:
            rec = read_recording(path)
            n = len(_frames(rec)) if "platform" in rec.bodies() else 0
            if n == 300:
                break
            time.sleep(0.1)
        child.send_signal(signal.SIGKILL)
        child.wait(timeout=30)
    finally:
        if child.poll() is None:
            child.kill()
    assert n == 300
    rec = read_recording(path)
    assert rec.recovered is not None and "without a footer" in rec.recovered.reason
    assert len(_frames(rec)) == 300
