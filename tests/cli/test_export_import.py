"""`hsa export csv` / `hsa import csv`: round trip through the CLI and one-line errors."""

from __future__ import annotations

import json

import numpy as np
import pytest
from typer.testing import CliRunner

from hsa_cli.cli.app import app
from hsa_cli.recording import read_recording
from hsa_cli.recording.csv_table import HEADER
from tests.recording.kinds import KINDS, make_kind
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


# ---------------------------------------------------------------------------------------
# Output policy: --force, temp files that cannot be hijacked, round trips of every kind


def _csv_of(tmp_path):
    p = make_recording(tmp_path / "r.mcap")
    out = tmp_path / "r.csv"
    assert runner.invoke(app, ["export", "csv", str(p), "-o", str(out)]).exit_code == 0
    return p, out


def test_export_refuses_an_existing_file_without_force(tmp_path):
    p = make_recording(tmp_path / "r.mcap")
    out = tmp_path / "r.csv"
    out.write_text("my notes\n")
    res = runner.invoke(app, ["export", "csv", str(p), "-o", str(out)])
    assert res.exit_code == 2 and "r.csv exists (use --force to replace it)" in res.stderr
    assert len(res.stderr.strip().splitlines()) == 1 and out.read_text() == "my notes\n"
    res = runner.invoke(app, ["export", "csv", str(p), "-o", str(out), "--force"])
    assert res.exit_code == 0, res.output
    assert out.read_text().startswith("time_s,")


def test_import_refuses_an_existing_file_without_force(tmp_path):
    _p, csv_path = _csv_of(tmp_path)
    out = tmp_path / "o.mcap"
    out.write_bytes(b"keep me")
    res = runner.invoke(app, ["import", "csv", str(csv_path), "-o", str(out)])
    assert res.exit_code == 2 and "o.mcap exists (use --force to replace it)" in res.stderr
    assert out.read_bytes() == b"keep me"
    res = runner.invoke(app, ["import", "csv", str(csv_path), "-o", str(out), "--force"])
    assert res.exit_code == 0, res.output
    assert len(read_recording(out).pose("platform")) == 197


def test_missing_output_folder(tmp_path):
    p, csv_path = _csv_of(tmp_path)
    for args in (["export", "csv", str(p)], ["import", "csv", str(csv_path)]):
        res = runner.invoke(app, [*args, "-o", str(tmp_path / "nodir" / "x")])
        assert res.exit_code == 2 and "nodir does not exist" in res.stderr
        assert not (tmp_path / "nodir").exists()


def test_planted_temp_symlink_is_not_followed(tmp_path):
    """The old fixed OUT.tmp name followed a symlink planted there: the victim file was
    overwritten (and OUT became that symlink). The temp file now has a random name made
    with O_EXCL, so the planted link and its target stay as they were."""
    p, csv_path = _csv_of(tmp_path)
    victim = tmp_path / "victim.txt"
    for args, out in ((["export", "csv", str(p)], tmp_path / "new.csv"),
                      (["import", "csv", str(csv_path)], tmp_path / "new.mcap")):
        victim.write_text("do not touch")
        planted = out.with_name(out.name + ".tmp")
        planted.symlink_to(victim)
        res = runner.invoke(app, [*args, "-o", str(out)])
        assert res.exit_code == 0, res.output
        assert victim.read_text() == "do not touch"
        assert out.is_file() and not out.is_symlink()
        assert planted.is_symlink()
        assert not [q for q in tmp_path.iterdir() if q.name.startswith(f".{out.name}.")]


@pytest.mark.parametrize("kind", KINDS)
def test_cli_round_trip_every_kind(kind, tmp_path):
    src = make_kind(kind, tmp_path / f"{kind}.mcap")
    first, back, second = tmp_path / "a.csv", tmp_path / "b.mcap", tmp_path / "c.csv"
    res = runner.invoke(app, ["export", "csv", str(src), "-o", str(first), "--json"])
    assert res.exit_code == 0, res.output
    rows = json.loads(res.stdout)["rows"]
    res = runner.invoke(app, ["import", "csv", str(first), "-o", str(back), "--json"])
    assert res.exit_code == 0, res.output
    assert json.loads(res.stdout)["rows"] == rows
    res = runner.invoke(app, ["export", "csv", str(back), "-o", str(second)])
    assert res.exit_code == 0, res.output
    assert second.read_text() == first.read_text()


def test_import_nan_is_a_one_line_error(tmp_path):
    _p, csv_path = _csv_of(tmp_path)
    lines = csv_path.read_text().splitlines()
    cells = lines[5].split(",")
    cells[HEADER.index("platform_x_mm")] = "nan"
    lines[5] = ",".join(cells)
    csv_path.write_text("\n".join(lines) + "\n")
    res = runner.invoke(app, ["import", "csv", str(csv_path), "-o", str(tmp_path / "o.mcap")])
    assert res.exit_code == 2
    assert f"{csv_path}: line 6, column platform_x_mm: 'nan' is not a number" in res.stderr
    assert len(res.stderr.strip().splitlines()) == 1 and not (tmp_path / "o.mcap").exists()


def test_import_disk_full_is_exit_1_and_leaves_nothing(tmp_path, monkeypatch):
    from hsa_cli.recording import mcap_io

    _p, csv_path = _csv_of(tmp_path)

    def full(fd, data):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(mcap_io, "_os_write", full)
    out = tmp_path / "o.mcap"
    res = runner.invoke(app, ["import", "csv", str(csv_path), "-o", str(out)])
    assert res.exit_code == 1, res.output
    assert "cannot start the recording (No space left on device)" in res.stderr
    assert len(res.stderr.strip().splitlines()) == 1
    assert sorted(q.name for q in tmp_path.iterdir()) == ["r.csv", "r.mcap"]
