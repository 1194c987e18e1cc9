"""`hsa export csv` / `hsa import csv`: round trip through the CLI and one-line errors."""

from __future__ import annotations

import json

import numpy as np
from typer.testing import CliRunner

from hsa_cli.cli.app import app
from hsa_cli.recording import read_recording
from hsa_cli.recording.csv_table import HEADER
from tests.recording.test_csv_table import make_recording

runner = CliRunner()


def test_export_then_import(tmp_path):
    p = make_recording(tmp_path / "r.mcap")
    csv_path = tmp_path / "r.csv"
    res = runner.invoke(app, ["export", "csv", str(p), "-o", str(csv_path), "--json"])
    assert res.exit_code == 0, res.output
    r = json.loads(res.stdout)
    assert r["rows"] == 197 and r["left_out"]["outside_servo_range"] == 3
    assert csv_path.read_text().splitlines()[0] == ",".join([*HEADER, "state"])
    out = tmp_path / "back.mcap"
    res = runner.invoke(app, ["import", "csv", str(csv_path), "-o", str(out)])
    assert res.exit_code == 0, res.output
    assert "197 samples, 2 sweep states" in " ".join(res.stdout.split())
    back = read_recording(out)
    assert [s["index"] for s in back.sweep_states] == [0, 1]
    np.testing.assert_allclose(back.pose("platform").position_m[:, 2], 0.12)


def test_export_uses_config_bodies(tmp_path):
    p = make_recording(tmp_path / "r.mcap")
    cfg = tmp_path / "rig.toml"
    from hsa_cli.model import builtin_text
    cfg.write_text(builtin_text("rig.toml").replace('platform_body = "platform"',
                                                    'platform_body = "top"'))
    res = runner.invoke(app, ["export", "csv", str(p), "-o", str(tmp_path / "x.csv"),
                              "--config", str(cfg)])
    assert res.exit_code == 2 and "no rigid body 'top'" in res.stderr
    assert not (tmp_path / "x.csv").exists()


def test_export_import_errors(tmp_path):
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(b"PK\x03\x04 a zip file")
    res = runner.invoke(app, ["export", "csv", str(bad), "-o", str(tmp_path / "x.csv")])
    assert res.exit_code == 2 and "not an MCAP file" in res.stderr
    assert "Traceback" not in res.output
    csv_path = tmp_path / "in.csv"
    csv_path.write_text("time_s,theta_A_deg\n1,2\n")
    res = runner.invoke(app, ["import", "csv", str(csv_path), "-o", str(tmp_path / "o.mcap")])
    assert res.exit_code == 2 and "missing column(s) theta_B_deg" in res.stderr
    assert len(res.stderr.strip().splitlines()) == 1
    csv_path.write_text(",".join(HEADER) + "\n" + ",".join(["1"] * 18 + ["x1"]) + "\n")
    res = runner.invoke(app, ["import", "csv", str(csv_path), "-o", str(tmp_path / "o.mcap")])
    assert res.exit_code == 2
    assert "line 2, column platform_qw: 'x1' is not a number" in res.stderr
    assert not (tmp_path / "o.mcap").exists()
    res = runner.invoke(app, ["import", "csv", str(tmp_path / "none.csv"), "-o",
                              str(tmp_path / "o.mcap")])
    assert res.exit_code == 2 and "no such file" in res.stderr
