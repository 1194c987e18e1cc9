"""`--live` / `--live-at` on `hsa log` and `hsa play`: a real Foxglove protocol client
watches a run of the simulated rig; bad addresses, taken ports and a missing extra are
one-line errors before anything opens."""

from __future__ import annotations

import json
import re
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Iterator

import pytest
from typer.testing import CliRunner

from hsa_cli.cli.app import app
from hsa_cli.recording import read_recording
from hsa_cli.rotations import quat_rotate
from tests.test_live import FoxgloveClient

SHORT = """name = "short"
[[keyframe]]
label = "start"
theta_deg = [90, 90, 90, 90]
duration_s = 0.3
[[keyframe]]
label = "extend"
theta_deg = [120, 120, 120, 120]
duration_s = 0.3
"""


def _run(*args):
    return CliRunner().invoke(app, list(map(str, args)))


@pytest.fixture()
def taken_port() -> Iterator[int]:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        yield s.getsockname()[1]


def _wait_for(cond, timeout_s: float) -> None:
    end = time.monotonic() + timeout_s
    while not cond():
        if time.monotonic() > end:
            raise AssertionError("timed out")
        time.sleep(0.05)


def test_a_foxglove_client_watches_hsa_log_on_the_simulated_rig(tmp_path):
    """The whole path: `hsa log --rig sim --live-at 127.0.0.1:0` in its own process (real
    time), a protocol client subscribes to a pose channel, the static Z-up frame and the
    servo state, decodes binary messageData; Ctrl-C ends the run with a finished file that
    holds every message the client got, byte for byte."""
    out = tmp_path / "live.mcap"
    proc = subprocess.Popen(
        [sys.executable, "-m", "hsa_cli", "log", "--rig", "sim", "-o", str(out)]
        + ["--live-at", "127.0.0.1:0"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    lines: list[str] = []
    reader = threading.Thread(target=lambda: lines.extend(proc.stderr), daemon=True)
    reader.start()
    try:
        _wait_for(lambda: any(x.startswith("live view: ws://") for x in lines), 60.0)
        (line,) = [x for x in lines if x.startswith("live view: ")]
        m = re.match(r"live view: (ws://127\.0\.0\.1:(\d+)) \(.*display frame world_zup\)", line)
        assert m is not None, line
        with FoxgloveClient(m.group(1), timeout_s=60.0) as client:
            try:
                assert client.server_info["op"] == "serverInfo"
                for topic in ("/tf_static", "/mocap/platform/pose", "/mocap/base/pose"):
                    client.subscribe(topic)
                client.subscribe("/servo/state")
                poses = client.wait_messages("/mocap/platform/pose", 20)
                bases = client.wait_messages("/mocap/base/pose", 1)
                states = client.wait_messages("/servo/state", 3)
                static = client.wait_messages("/tf_static", 1)
            except AssertionError as exc:  # once in CI no pose came in 30 s: say what hsa did
                got = {t: len(v) for t, v in client.got.items()}
                got["channels"] = {t: c["id"] for t, c in client.channels.items()}  # type: ignore[assignment]
                got["subs"] = dict(client.subs)  # type: ignore[assignment]
                got["notes"] = client.notes[-5:]  # type: ignore[assignment]
                raise AssertionError(
                    f"{exc}; got {got}; child alive: {proc.poll() is None}; "
                    f"hsa log said: {''.join(lines)[-3000:]!r}"
                ) from None
            assert client.channels["/mocap/platform/pose"]["schemaName"] == "foxglove.PoseInFrame"
        proc.send_signal(signal.SIGINT)
        proc.wait(timeout=30)
        stdout = proc.stdout.read() if proc.stdout else ""
    finally:
        if proc.poll() is None:
            proc.kill()
    reader.join(timeout=5)
    assert proc.returncode == 0, "".join(lines)
    assert stdout.startswith(f"wrote {out}") and "Traceback" not in "".join(lines)
    rec = read_recording(out)
    assert rec.recovered is None and rec.metadata["up_axis"] == "y"
    for topic, got in (("/mocap/platform/pose", poses), ("/servo/state", states)):
        t_ns, raw = rec.raw_messages(topic)
        in_file = dict(zip(t_ns.tolist(), map(bytes, raw), strict=True))
        for t, data in got:
            assert in_file[t] == data, topic
    (tr,) = json.loads(static[0][1])["transforms"]
    assert (tr["parent_frame_id"], tr["child_frame_id"]) == ("world_zup", "world")
    # what a viewer in world_zup sees: the simulated rig streams Y-up like Motive, and
    # the platform stands ~12 cm above its base along world_zup's z
    q = [tr["rotation"][k] for k in "xyzw"]
    plat, base = (json.loads(m[-1][1]) for m in (poses, bases))
    assert plat["frame_id"] == base["frame_id"] == "world"
    height = [quat_rotate(q, [p["pose"]["position"][k] for k in "xyz"])[2] for p in (plat, base)]
    assert 0.08 < height[0] - height[1] < 0.2


def test_log_live_json_counts_every_message_of_the_file(tmp_path):
    out = tmp_path / "fast.mcap"
    r = _run("log", "--rig", "sim", "--fast", "--duration", 1, "--live", "--json", "-o", out)
    if r.exit_code == 1 and "cannot start the live view" in r.stderr:
        pytest.skip("port 8765 is busy on this machine")  # --live's default port
    assert r.exit_code == 0, r.output
    doc = json.loads(r.stdout)
    rec = read_recording(out)
    assert doc["live"]["port"] == 8765 and doc["live"]["url"] == "ws://127.0.0.1:8765"
    assert doc["live"]["messages"] == doc["messages"] == rec.message_count
    assert doc["live"]["errors"] == 0 and rec.has_topic("/tf_static")
    assert "live view: ws://127.0.0.1:8765" in r.stderr


def test_play_live_tees_every_run_into_one_server(tmp_path):
    traj = tmp_path / "short.toml"
    traj.write_text(SHORT)
    r = _run(
        "play", traj, "--rig", "sim", "--speeds", "30,40", "-o", tmp_path / "runs",
        "--live-at", "127.0.0.1:0", "--json",
    )  # fmt: skip
    assert r.exit_code == 0, r.output
    doc = json.loads(r.stdout)
    files = [read_recording(run["path"]) for run in doc["runs"]]
    assert len(files) == 2 and all(f.has_topic("/tf_static") for f in files)
    assert doc["live"]["messages"] == sum(f.message_count for f in files)
    assert doc["live"]["port"] > 0 and doc["live"]["errors"] == 0
    assert "live view" not in r.stderr  # --json: the address is in the document


@pytest.mark.parametrize("command", ["log", "play"])
def test_a_bad_address_is_a_one_line_input_error(tmp_path, command):
    args = ["log", "--rig", "sim", "--fast", "--duration", 1] if command == "log" else ["play"]
    if command == "play":
        traj = tmp_path / "short.toml"
        traj.write_text(SHORT)
        args += [traj, "--rig", "sim"]
    r = _run(*args, "-o", tmp_path / "x.mcap", "--live-at", "somewhere")
    assert r.exit_code == 2, r.output
    assert r.stderr.strip() == (
        "error: --live-at 'somewhere': expected [HOST:]PORT, e.g. 8765, 0.0.0.0:8765 or [::1]:8765"
    )
    assert not (tmp_path / "x.mcap").exists()


@pytest.mark.parametrize("command", ["log", "play"])
def test_a_taken_port_stops_before_anything_opens(tmp_path, taken_port, command):
    args = ["log", "--rig", "sim", "--fast", "--duration", 1] if command == "log" else ["play"]
    if command == "play":
        traj = tmp_path / "short.toml"
        traj.write_text(SHORT)
        args += [traj, "--rig", "sim"]
    r = _run(*args, "-o", tmp_path / "x.mcap", "--live-at", f"127.0.0.1:{taken_port}")
    assert r.exit_code == 1, r.output
    text = r.stderr.strip()
    assert len(text.splitlines()) == 1 and "Traceback" not in r.output
    assert text.startswith(f"error: --live 127.0.0.1:{taken_port}: cannot start the live view")
    assert "in use" in text
    assert not (tmp_path / "x.mcap").exists()


def test_without_the_extra_it_says_what_to_install(tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "foxglove", None)  # import foxglove -> ImportError
    r = _run("log", "--rig", "sim", "--fast", "--duration", 1, "--live", "-o", tmp_path / "x.mcap")
    assert r.exit_code == 1, r.output
    assert r.stderr.strip() == (
        "error: --live needs foxglove-sdk, which is not installed (install the optional "
        "extra: pip install 'hsa[live]')"
    )
    assert not (tmp_path / "x.mcap").exists()


@pytest.mark.parametrize("command", ["log", "play"])
def test_help_shows_the_live_options(command):
    r = _run(command, "--help")
    assert r.exit_code == 0
    assert "--live " in r.stdout and "--live-at" in r.stdout and "[HOST:]PORT" in r.stdout
    words = " ".join(re.sub("[│╭╮╰╯─]", " ", r.stdout).split())  # unwrapped
    assert "pip install 'hsa[live]'" in words  # the brackets survive rich markup


# --------------------------------------------------------------------------- hsa sweep


def test_sweep_live_serves_every_message_of_its_file(tmp_path):
    out = tmp_path / "sweep.mcap"
    r = _run(
        "sweep", "--rig", "sim", "--step", 180, "-o", out, "--live-at", "127.0.0.1:0", "--json"
    )
    assert r.exit_code == 0, r.output
    live = json.loads(r.stdout)["result"]["live"]
    rec = read_recording(out)
    assert len(rec.sweep_states) == 16 and rec.has_topic("/tf_static")
    assert live["messages"] == rec.message_count and live["errors"] == 0


def test_sweep_live_on_a_taken_port_moves_nothing(tmp_path, taken_port):
    out = tmp_path / "sweep.mcap"
    r = _run("sweep", "--rig", "sim", "--step", 180, "-o", out, "--live-at", taken_port)
    assert r.exit_code == 1, r.output
    assert "cannot start the live view" in r.stderr and len(r.stderr.strip().splitlines()) <= 2
    assert not out.exists()
