"""`hsa fit` (recordings) and `hsa fit hsa-length` (Instron CSV) through the CLI."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from hsa_cli.cli.app import app

runner = CliRunner()


def run(*args):
    return runner.invoke(app, [str(a) for a in args])


# ---------------------------------------------------------------------------------------
# hsa fit hsa-length


def write_instron(path: Path, alpha0=0.124, alpha1=0.119, angles=range(0, 181, 30),
                  x_column="displacement_mm", noise_mm=0.0, seed=0) -> Path:
    """A synthetic Instron export: at each servo angle a displacement ramp through the
    zero-force point x0 = alpha0 * angle + alpha1 with a linear spring force."""
    rng = np.random.default_rng(seed)
    lines = [f"time_s,angle_deg,{x_column},force_N"]
    t = 0.0
    for ang in angles:
        x0 = alpha0 * ang + alpha1 + (120.0 if x_column == "length_mm" else 0.0)
        for x in np.linspace(x0 - 3.0, x0 + 4.1, 29):
            xm = x + rng.normal(0.0, noise_mm)
            lines.append(f"{t:.2f},{ang},{xm:.6f},{0.9 * (x - x0):.6f}")
            t += 0.1
    path.write_text("\n".join(lines) + "\n", encoding="utf-8")
    return path


def test_hsa_length_json(tmp_path):
    csv_path = write_instron(tmp_path / "instron.csv")
    r = run("fit", "hsa-length", csv_path, "--json")
    assert r.exit_code == 0, r.output
    obj = json.loads(r.stdout)
    assert obj["alpha0_mm_per_deg"] == pytest.approx(0.124, abs=1e-9)
    assert obj["alpha1_mm"] == pytest.approx(0.119, abs=1e-6)
    assert obj["r2"] == pytest.approx(1.0, abs=1e-9)
    assert obj["x_column"] == "displacement_mm" and obj["n_samples"] == 7 * 29
    assert [p["angle_deg"] for p in obj["points"]] == [0, 30, 60, 90, 120, 150, 180]


def test_hsa_length_with_length_column_and_report(tmp_path):
    csv_path = write_instron(tmp_path / "instron.csv", x_column="length_mm", noise_mm=0.02)
    r = run("fit", "hsa-length", csv_path)
    assert r.exit_code == 0, r.output
    assert "alpha0 = 0.12" in r.stdout and "R^2 = 0.99" in r.stdout
    r = run("fit", "hsa-length", csv_path, "--json")
    obj = json.loads(r.stdout)
    assert obj["alpha1_mm"] == pytest.approx(120.119, abs=0.05)
    assert 0.99 < obj["r2"] < 1.0


@pytest.mark.parametrize(("content", "match"), [
    ("angle_deg,force_N\n0,1\n", "no displacement_mm or length_mm column"),
    ("angle_deg,length_mm,displacement_mm,force_N\n0,1,1,1\n", "both displacement_mm"),
    ("angle_deg,length_mm\n0,1\n", "missing column(s) force_N"),
    ("angle_deg,length_mm,force_N\n0,abc,1\n", "row 2, column length_mm: 'abc'"),
    ("angle_deg,length_mm,force_N\n", "no data rows"),
    ("angle_deg,length_mm,force_N\n0,1,1\n0,2,2\n90,1,-1\n90,2,1\n180,1,-1\n180,2,1\n",
     "at 0 deg the force never changes sign"),
    ("angle_deg,length_mm,force_N\n0,1,-1\n0,2,1\n90,1,-1\n90,2,1\n",
     "at 2 servo angle"),
])
def test_hsa_length_bad_csv_exit_2(tmp_path, content, match):
    p = tmp_path / "bad.csv"
    p.write_text(content, encoding="utf-8")
    r = run("fit", "hsa-length", p)
    assert r.exit_code == 2
    assert match in r.output and "Traceback" not in r.output
    assert len(r.output.strip().splitlines()) == 1


def test_hsa_length_missing_file(tmp_path):
    r = run("fit", "hsa-length", tmp_path / "nope.csv")
    assert r.exit_code == 2 and "no such file" in r.output


def test_fit_without_arguments_shows_both_forms():
    r = run("fit")
    assert "hsa-length" in r.output and "recordings" in r.output
    r = run("fit", "--help")
    assert r.exit_code == 0 and "hsa-length" in r.output
