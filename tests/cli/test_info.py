"""`hsa info`: counts, rates, gaps, dropouts, sweep states, recovered files, bad input."""

from __future__ import annotations

import json

from typer.testing import CliRunner

from hsa_cli.cli.app import app
from hsa_cli.clock import FastClock
from hsa_cli.mocap import BodyPose, MocapFrame
from hsa_cli.recording import RecordingWriter
from tests.recording.test_csv_table import make_recording

runner = CliRunner()


def test_info_json(tmp_path):
    p = make_recording(tmp_path / "r.mcap", untracked={5, 6, 7})
    res = runner.invoke(app, ["info", str(p), "--json"])
    assert res.exit_code == 0, res.output
    info = json.loads(res.stdout)
    assert info["finished"] and info["recording_format"] == "2"
    topics = {t["topic"]: t for t in info["topics"]}
    assert topics["/mocap/platform/pose"]["count"] == 200
    assert abs(topics["/mocap/platform/pose"]["rate_hz"] - 100) < 0.1
    assert topics["/tf"]["count"] == 200  # one FrameTransforms per frame
    assert topics["/servo/state"]["count"] == 50
    bodies = {b["body"]: b for b in info["bodies"]}
    assert bodies["platform"]["untracked"] == 3 and bodies["base"]["untracked"] == 0
    assert info["sweep"] == {
        "states": 2,
        "distinct": 2,
        "settled": 2,
        "timeout": 0,
        "bad": 0,
        "retried": 0,
        "settle_methods": {},  # summaries from before the predictive settle
        "plan": None,
    }
    assert info["metadata"]["hsa"]["simulated"] == "true"
    assert info["attachments"]["rig.toml"] > 0
    assert abs(info["duration_s"] - 1.99) < 1e-3
    assert info["data_crc"] == "ok"  # the reader's check of the DataEnd record


def test_info_gaps_and_dropouts(tmp_path):
    p = tmp_path / "g.mcap"
    clock = FastClock()
    with RecordingWriter(p, clock=clock) as w:
        frame = 0
        for i in range(100):
            frame += 3 if i == 50 else 1  # two frames lost at i == 50
            t = 1e9 + i * 0.01 + (0.5 if i >= 70 else 0.0)  # a 0.5 s hole at i == 70
            w.write_mocap_frame(
                MocapFrame(
                    frame, frame / 100, t, {"tool": BodyPose("tool", 3, (0, 0, 0), (0, 0, 0, 1))}
                )
            )
    res = runner.invoke(app, ["info", str(p), "--json"])
    info = json.loads(res.stdout)
    (body,) = info["bodies"]
    assert body["frames_missing"] == 2 and body["dropouts"] == 1
    pose = next(t for t in info["topics"] if t["topic"] == "/mocap/tool/pose")
    assert pose["gaps"] == 1 and abs(pose["max_dt_s"] - 0.51) < 1e-6
    assert info["sweep"] is None


def test_info_table_output(tmp_path):
    p = make_recording(tmp_path / "r.mcap")
    res = runner.invoke(app, ["info", str(p)])
    assert res.exit_code == 0
    text = " ".join(res.stdout.split())
    assert "finished file" in text and "2 settled" in text
    assert "recording_format" in " ".join(res.stdout.split())


def test_info_truncated(tmp_path):
    p = make_recording(tmp_path / "r.mcap", n=400)
    data = p.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) // 2])
    res = runner.invoke(app, ["info", str(cut), "--json"])
    assert res.exit_code == 0, res.output
    info = json.loads(res.stdout)
    assert not info["finished"] and info["recovered"]["messages"] > 0
    assert info["data_crc"] == "absent"  # cut before the DataEnd record
    res = runner.invoke(app, ["info", str(cut)])
    assert "not finished" in " ".join(res.stdout.split())


def test_info_bad_files(tmp_path):
    for content, match in [(None, "no such file"), (b"hello, I am a CSV\n", "not an MCAP file")]:
        p = tmp_path / "x.mcap"
        if content is not None:
            p.write_bytes(content)
        res = runner.invoke(app, ["info", str(p)])
        assert res.exit_code == 2
        assert match in res.stderr and "Traceback" not in res.output
        assert len(res.stderr.strip().splitlines()) == 1


def test_info_shows_names_with_brackets_literally(tmp_path):
    """Topic, body and metadata text is shown as it is: rich markup in it ('[/]' in a
    command line, a body named '[red]x') used to be interpreted (or crash the render)."""
    p = tmp_path / "m.mcap"
    with RecordingWriter(
        p, clock=FastClock(), command="hsa log --note '[/] [bold]x'", background_flush=False
    ) as w:
        w.write_mocap_frame(
            MocapFrame(
                1, 0.0, 1e9, {"[red]tool": BodyPose("[red]tool", 3, (0, 0, 0), (0, 0, 0, 1))}
            )
        )
    res = runner.invoke(app, ["info", str(p)], env={"COLUMNS": "200"})
    assert res.exit_code == 0, res.output
    assert "[red]tool" in res.stdout and "'[/] [bold]x'" in res.stdout


def test_info_says_the_sweep_plan_and_how_states_were_settled(tmp_path):
    """`hsa info` of a sweep: which plan it ran and how many states the predictive settle
    decided (model), waited for after all (fallback) or waited for (--settle wait)."""
    p = tmp_path / "sweep.mcap"
    r = runner.invoke(app, ["sweep", "--rig", "sim", "--step", "180", "-q", "-o", str(p)])
    assert r.exit_code == 0, r.output
    r = runner.invoke(app, ["info", str(p), "--json"])
    assert r.exit_code == 0, r.output
    sweep = json.loads(r.stdout)["sweep"]
    assert sweep["plan"] == {"name": "full", "states": 16}
    methods = sweep["settle_methods"]
    assert set(methods) <= {"model", "fallback"} and sum(methods.values()) == 16
    assert methods["fallback"] >= 3  # the first states wait while tau is learnt
    r = runner.invoke(app, ["info", str(p)])
    flat = " ".join(r.stdout.split())
    said = ", ".join(f"{m} {n}" for m, n in methods.items())
    assert f"plan full (16 states); settled by {said}" in flat
