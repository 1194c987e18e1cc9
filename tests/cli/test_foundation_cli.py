"""CLI: predict, solve, workspace, --version, help text everywhere, errors as one line."""

from __future__ import annotations

import json
import math
import subprocess
import sys

import numpy as np
import pytest
from typer.main import get_command
from typer.testing import CliRunner

from hsa_cli import __version__
from hsa_cli.cli.app import app
from hsa_cli.kinematics import predict
from hsa_cli.model import load_model

runner = CliRunner()


def run(*args):
    return runner.invoke(app, [str(a) for a in args])


def test_version():
    r = run("--version")
    assert r.exit_code == 0 and r.stdout.strip() == f"hsa {__version__}"


def test_python_m_entry_point():
    out = subprocess.run(
        [sys.executable, "-m", "hsa_cli", "--version"], capture_output=True, text=True, check=True
    )
    assert out.stdout.strip() == f"hsa {__version__}"


def _all_commands(cmd, path=()):
    yield path, cmd
    if hasattr(cmd, "commands"):  # a group (typer vendors click: no isinstance on click)
        for name, sub in cmd.commands.items():
            yield from _all_commands(sub, path + (name,))


def test_every_command_and_option_has_help():
    root = get_command(app)
    missing = []
    n_commands = 0
    for path, cmd in _all_commands(root):
        n_commands += 1
        if path and not (cmd.help or cmd.short_help):
            missing.append(" ".join(path))
        for p in cmd.params:
            if p.param_type_name == "option" and not p.help:
                missing.append(f"{' '.join(path)} {p.opts[0]}")
            if p.param_type_name == "argument" and not getattr(p, "help", None):
                missing.append(f"{' '.join(path)} argument {p.name}")
    assert not missing, f"no help text: {missing}"
    assert n_commands >= 15, "expected every command of the workflow to be registered"


def test_predict_json_is_exactly_one_object():
    r = run("predict", 0, 90, 180, 45, "--json")
    assert r.exit_code == 0, r.output
    obj = json.loads(r.stdout)
    assert set(obj) == {
        "theta_deg",
        "lengths_mm",
        "kappa_per_mm",
        "phi_deg",
        "arc_length_mm",
        "position_mm",
        "alpha_deg",
        "yaw_deg",
        "extrapolating",
    }
    pr = predict([0, 90, 180, 45], load_model())
    assert obj["lengths_mm"] == pytest.approx(pr.lengths_mm[0].tolist())
    assert obj["position_mm"] == pytest.approx(pr.position_mm[0].tolist())
    assert obj["alpha_deg"] == pytest.approx(math.degrees(pr.alpha_rad[0]))


def test_predict_table():
    r = run("predict", 0, 0, 0, 0)
    assert r.exit_code == 0 and "122.119" in r.stdout and "alpha" in r.stdout


def test_predict_csv_in_and_out(tmp_path):
    src = tmp_path / "in.csv"
    src.write_text("theta_A_deg,theta_B_deg,theta_C_deg,theta_D_deg,note\n0,0,0,0,a\n180,0,0,0,b\n")
    out = tmp_path / "out.csv"
    r = run("predict", "--input", src, "--out", out)
    assert r.exit_code == 0, r.output
    lines = out.read_text().splitlines()
    assert lines[0].startswith("theta_A_deg,theta_B_deg,theta_C_deg,theta_D_deg,length_A_mm")
    assert len(lines) == 3
    row = [float(x) for x in lines[2].split(",")]
    assert row[4] == pytest.approx(122.119 + 0.124 * 180)


@pytest.mark.parametrize(
    "args,fragment",
    [
        (("predict", 0, 0, 0), "expected 4 servo angles"),
        (("predict", 0, 0, 0, 190), "theta_D = 190 deg is outside the servo range 0..180"),
        (("predict", 0, 0, "nan", 0), "theta_C = nan, expected a finite angle"),
        (("predict", 0, 0, 0, 0, "--model", "missing.toml"), "missing.toml: no such file"),
        (("solve", "--alpha", 200), "expected 0 <= alpha < 180"),
        (("solve", "--alpha", 5, "--height", -3), "expected a positive height"),
        (("workspace", "--step", 0), "expected 0 < step"),
    ],
)
def test_bad_input_is_one_line_exit_2(args, fragment):
    r = run(*args)
    assert r.exit_code == 2, r.output
    assert fragment in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1 and "Traceback" not in r.output


def test_predict_csv_errors_name_row_and_column(tmp_path):
    src = tmp_path / "bad.csv"
    src.write_text("theta_A_deg,theta_B_deg,theta_C_deg,theta_D_deg\n0,0,0,0\n0,x,0,0\n")
    r = run("predict", "--input", src)
    assert r.exit_code == 2 and "row 3, column theta_B_deg: 'x' is not a number" in r.stderr
    src.write_text("theta_A_deg,theta_B_deg\n0,0\n")
    r = run("predict", "--input", src)
    assert r.exit_code == 2 and "missing column(s) theta_C_deg, theta_D_deg" in r.stderr


def test_predict_output_not_written_on_error(tmp_path):
    src = tmp_path / "in.csv"
    src.write_text("theta_A_deg,theta_B_deg,theta_C_deg,theta_D_deg\n0,0,0,0\n0,0,0,500\n")
    out = tmp_path / "out.csv"
    r = run("predict", "--input", src, "--out", out)
    assert r.exit_code == 2 and not out.exists()
    assert list(tmp_path.iterdir()) == [src]


def test_bad_model_file_is_reported(tmp_path):
    p = tmp_path / "m.toml"
    p.write_text("[geometry]\nhsa_spacing_mm = 43.68\n[coupling]\nbeta1_mm = [1,2,3,4]\n")
    r = run("predict", 0, 0, 0, 0, "--model", p)
    assert r.exit_code == 2 and "missing key 'coupling.beta0_mm_per_deg'" in r.stderr


def test_solve_json_round_trips_through_predict():
    r = run("solve", "--alpha", 8, "--phi", -60, "--json")
    assert r.exit_code == 0, r.output
    obj = json.loads(r.stdout)
    assert {"theta_deg", "alpha_deg", "phi_deg", "position_mm", "reachable", "residual"} <= set(obj)
    assert obj["reachable"] is True
    pr = predict(obj["theta_deg"], load_model())
    assert math.degrees(pr.alpha_rad[0]) == pytest.approx(8, abs=1e-6)
    assert math.degrees(pr.phi_rad[0]) == pytest.approx(-60, abs=1e-6)
    assert all(0 <= t <= 180 for t in obj["theta_deg"])


def test_solve_height_and_unreachable():
    r = run("solve", "--alpha", 5, "--phi", 10, "--height", 130, "--json")
    obj = json.loads(r.stdout)
    assert obj["reachable"] and obj["position_mm"][2] == pytest.approx(130, abs=1e-6)
    r = run("solve", "--alpha", 70, "--phi", 10, "--json")
    obj = json.loads(r.stdout)  # the closest reachable answer, still one JSON object
    assert r.exit_code == 1 and obj["reachable"] is False and obj["residual"]["pointing_deg"] > 10
    assert len(obj["theta_deg"]) == 4 and all(0 <= t <= 180 for t in obj["theta_deg"])
    r = run("solve", "--alpha", 70, "--phi", 10)
    assert r.exit_code == 1  # a script must not take the closest answer for the target
    assert "not reachable" in r.stdout and "closest reachable" in r.stdout
    assert "Traceback" not in r.output
    r = run("solve", "--alpha", 5, "--phi", 10, "--height", 400)  # pointing ok, height not
    assert r.exit_code == 1 and "not reachable" in r.stdout


def test_workspace_json():
    r = run("workspace", "--step", 30, "--json")
    assert r.exit_code == 0, r.output
    ws = json.loads(r.stdout)
    assert ws["n_states"] == 7**4
    assert ws["height_mm"]["min"] == pytest.approx(122.119)
    assert ws["height_mm"]["max"] == pytest.approx(122.119 + 0.124 * 180)
    # the grid's largest alpha: one HSA at 180, the opposite at 0 -> check against predict
    axis = np.arange(0, 181, 30.0)
    grid = np.stack(np.meshgrid(axis, axis, axis, axis, indexing="ij"), -1).reshape(-1, 4)
    assert ws["alpha_max_deg"] == pytest.approx(
        np.rad2deg(predict(grid, load_model()).alpha_rad.max())
    )
    assert len(ws["by_phi"]) == 24


def test_predict_out_is_the_spelling_and_output_is_gone(tmp_path):
    out = tmp_path / "p.csv"
    r = run("predict", 0, 0, 0, 0, "-o", out)
    assert r.exit_code == 0, r.output and out.is_file()
    r = run("predict", 0, 0, 0, 0, "--output", tmp_path / "q.csv")
    assert r.exit_code == 2 and not (tmp_path / "q.csv").exists()


def test_predict_out_is_kept_without_force(tmp_path):
    import os

    src = tmp_path / "in.csv"
    src.write_text("theta_A_deg,theta_B_deg,theta_C_deg,theta_D_deg\n0,0,0,0\n")
    out = tmp_path / "out.csv"
    out.write_text("keep me\n")
    r = run("predict", "--input", src, "--out", out)
    assert r.exit_code == 2 and "exists (use --force" in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1
    assert out.read_text() == "keep me\n"
    old = os.umask(0o022)
    try:
        r = run("predict", "--input", src, "--out", out, "--force")
    finally:
        os.umask(old)
    assert r.exit_code == 0, r.output
    assert out.read_text().startswith("theta_A_deg,")
    assert out.stat().st_mode & 0o777 == 0o644
    r = run("predict", "--input", src, "--out", tmp_path / "nodir" / "o.csv")
    assert r.exit_code == 2 and "does not exist" in r.stderr
