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

    cfg.write_text(
        builtin_text("rig.toml").replace('platform_body = "platform"', 'platform_body = "top"')
    )
    res = runner.invoke(
        app, ["export", "csv", str(p), "-o", str(tmp_path / "x.csv"), "--config", str(cfg)]
    )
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
    res = runner.invoke(
        app, ["import", "csv", str(tmp_path / "none.csv"), "-o", str(tmp_path / "o.mcap")]
    )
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


def test_recover_refuses_an_existing_file_without_force(tmp_path):
    p = make_recording(tmp_path / "r.mcap")
    out = tmp_path / "o.mcap"
    out.write_bytes(b"keep me")
    res = runner.invoke(app, ["recover", str(p), "-o", str(out)])
    assert res.exit_code == 2 and "o.mcap exists (use --force to replace it)" in res.stderr
    assert out.read_bytes() == b"keep me" and len(res.stderr.strip().splitlines()) == 1
    res = runner.invoke(app, ["recover", str(p), "-o", str(out), "--force"])
    assert res.exit_code == 0, res.output
    assert read_recording(out).recovered is None
    res = runner.invoke(app, ["recover", str(p), "-o", str(p), "--force"])
    assert res.exit_code == 2 and "same file as the input" in res.stderr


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
    for args, out in (
        (["export", "csv", str(p)], tmp_path / "new.csv"),
        (["import", "csv", str(csv_path)], tmp_path / "new.mcap"),
        (["recover", str(p)], tmp_path / "fixed.mcap"),
    ):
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
    from hsa_cli.recording import mcap_file

    _p, csv_path = _csv_of(tmp_path)

    def full(fd, data):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(mcap_file, "_os_write", full)
    out = tmp_path / "o.mcap"
    res = runner.invoke(app, ["import", "csv", str(csv_path), "-o", str(out)])
    assert res.exit_code == 1, res.output
    assert "cannot start the recording (No space left on device)" in res.stderr
    assert len(res.stderr.strip().splitlines()) == 1
    assert sorted(q.name for q in tmp_path.iterdir()) == ["r.csv", "r.mcap"]


def test_sigterm_during_import_leaves_nothing(tmp_path):
    """A real SIGTERM while `hsa import csv` writes: exit 128+15 with one line, and neither
    the output nor a temp file is left (the import is whole or nothing)."""
    import os
    import signal
    import subprocess
    import sys
    import time

    from tests.conftest import REPO

    n = 20_000
    row = ",0,0,0,0,0,0,0,0,0,0,1,0,0,120,0,0,0,1\n"
    csv_path = tmp_path / "big.csv"
    csv_path.write_text(
        ",".join(HEADER) + "\n" + "".join(f"{1e9 + i * 0.01:.2f}" + row for i in range(n))
    )
    out = tmp_path / "o.mcap"
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(REPO), env.get("PYTHONPATH", "")])
    code = "import sys; from hsa_cli.cli.app import main; sys.argv = ['hsa', *sys.argv[1:]]; main()"
    child = subprocess.Popen(
        [sys.executable, "-c", code, "import", "csv", str(csv_path), "-o", str(out)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=env,
    )
    try:
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and child.poll() is None:
            if any(q.name.startswith(".o.mcap.") for q in tmp_path.iterdir()):
                break  # writing has begun
            time.sleep(0.005)
        assert child.poll() is None, "the import ended before it could be stopped"
        time.sleep(0.05)
        child.send_signal(signal.SIGTERM)
        _stdout, stderr = child.communicate(timeout=60)
    finally:
        if child.poll() is None:
            child.kill()
    assert child.returncode == 128 + signal.SIGTERM, stderr
    assert "SIGTERM" in stderr and "Traceback" not in stderr
    assert sorted(q.name for q in tmp_path.iterdir()) == ["big.csv"]
