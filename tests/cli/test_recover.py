"""`hsa recover`: a truncated file rewritten whole, finished files, bad input."""

from __future__ import annotations

import json

from typer.testing import CliRunner

from hsa_cli.cli.app import app
from hsa_cli.recording import read_recording
from tests.recording.test_csv_table import make_recording

runner = CliRunner()


def test_recover_truncated(tmp_path):
    p = make_recording(tmp_path / "r.mcap", n=2000)
    data = p.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: int(len(data) * 0.6)])
    before = read_recording(cut)
    assert before.recovered is not None
    out = tmp_path / "fixed.mcap"
    res = runner.invoke(app, ["recover", str(cut), "-o", str(out), "--json"])
    assert res.exit_code == 0, res.output
    r = json.loads(res.stdout)
    assert not r["was_finished"] and r["messages"] == before.message_count > 0
    after = read_recording(out)
    assert after.recovered is None
    assert len(after.pose("platform")) == len(before.pose("platform"))
    assert after.metadata["recording_format"] == "2"
    assert after.rig_toml == before.rig_toml
    assert after.metadata_records["hsa.recovered"]["from"] == str(cut)
    res = runner.invoke(app, ["recover", str(cut), "-o", str(tmp_path / "f2.mcap")])
    text = " ".join(res.stdout.split())
    assert "recovered" in text and "finished file" in text


def test_recover_finished_and_errors(tmp_path):
    p = make_recording(tmp_path / "r.mcap")
    res = runner.invoke(app, ["recover", str(p), "-o", str(tmp_path / "o.mcap")])
    assert res.exit_code == 0 and "already finished" in " ".join(res.stdout.split())
    res = runner.invoke(app, ["recover", str(p), "-o", str(p)])
    assert res.exit_code == 2 and "same file" in res.stderr
    bad = tmp_path / "bad.mcap"
    bad.write_text("not mcap")
    res = runner.invoke(app, ["recover", str(bad), "-o", str(tmp_path / "o2.mcap")])
    assert res.exit_code == 2 and "not an MCAP file" in res.stderr
    assert not (tmp_path / "o2.mcap").exists()
    res = runner.invoke(app, ["recover", str(p), "-o", str(tmp_path / "nodir" / "x" / "o.mcap")])
    assert res.exit_code == 2 and "folder" in res.stderr and "does not exist" in res.stderr
