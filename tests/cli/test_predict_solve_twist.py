"""`hsa predict`, `hsa solve`, `hsa workspace` with a twist model (issue 12): the model
file's [twist] section and rigid ends are used, yaw is printed, extrapolation flagged,
and solve inverts predict."""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest
from typer.testing import CliRunner

from hsa_cli import kinematics
from hsa_cli.cli.app import app
from hsa_cli.model import Twist, load_model

runner = CliRunner()
BASE = load_model(None)
TWIST = BASE.replace(
    beta0_mm_per_deg=0.12 * np.eye(4) + 0.004 * (np.ones((4, 4)) - np.eye(4)),
    structure="symmetric",
    rigid_end_mm=6.0,
    twist=Twist(
        yaw_deg_per_deg=0.12,
        yaw0_deg=0.5,
        length_e_mm=(0.3, -0.2, 0.3, -0.2),
        length_c_mm=(0.5, 0.5, 0.5, 0.5),
    ),
    theta_min_deg=np.zeros(4),
    theta_max_deg=np.full(4, 150.0),
    tau_min_deg=-300.0,
    tau_max_deg=300.0,
)


def run(*args):
    return runner.invoke(app, [str(a) for a in args])


@pytest.fixture()
def twist_model(tmp_path):
    p = tmp_path / "twist_model.toml"
    p.write_text(TWIST.to_toml("a twist model"))
    return p


def test_predict_uses_the_twist_law_and_prints_yaw(twist_model):
    theta = [120.0, 40.0, 100.0, 60.0]
    r = run("predict", *theta, "--model", twist_model, "--json")
    assert r.exit_code == 0, r.output
    d = json.loads(r.stdout)
    pe = kinematics.predict_twist(np.array([theta]), TWIST, TWIST.law())
    tau = kinematics.twist_sum_deg(np.array([theta]))[0]
    assert d["yaw_deg"] == pytest.approx(0.12 * tau + 0.5)
    assert d["position_mm"] == pytest.approx(pe.position_mm[0].tolist(), abs=1e-9)
    assert d["lengths_mm"] == pytest.approx(pe.lengths_mm[0].tolist(), abs=1e-9)
    assert d["extrapolating"] is False and "extrapolating" not in r.stderr
    # the paper's kinematics would put the platform elsewhere (rigid ends, twist)
    assert (
        abs(d["position_mm"][2] - kinematics.predict(np.array([theta]), TWIST).position_mm[0, 2])
        > 5.0
    )
    r = run("predict", *theta, "--model", twist_model)
    assert r.exit_code == 0 and "yaw about the normal" in r.stdout and "twist-aware" in r.stdout


def test_predict_flags_extrapolation_in_json_table_and_csv(twist_model, tmp_path):
    r = run("predict", 170, 40, 100, 60, "--model", twist_model, "--json")
    assert r.exit_code == 0, r.output
    assert json.loads(r.stdout)["extrapolating"] is True
    notice = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert len(notice) == 1 and "extrapolating" in notice[0]
    assert "twist_model.toml" in notice[0] and "theta 0..150 deg" in notice[0]
    src = tmp_path / "in.csv"
    src.write_text(
        "theta_A_deg,theta_B_deg,theta_C_deg,theta_D_deg\n90,90,90,90\n170,40,100,60\n180,0,180,0\n"
    )
    out = tmp_path / "out.csv"
    r = run("predict", "--input", src, "--out", out, "--model", twist_model)
    assert r.exit_code == 0, r.output
    rows = list(csv.DictReader(out.open()))
    assert [row["extrapolating"] for row in rows] == ["0", "1", "1"]  # tau 360 > 300 too
    assert float(rows[2]["yaw_deg"]) == pytest.approx(0.12 * 360 + 0.5)
    assert "2 of 3 samples are outside the range" in r.stderr


def test_predict_without_twist_is_the_paper_model_with_zero_yaw():
    r = run("predict", 0, 90, 180, 45, "--json")
    d = json.loads(r.stdout)
    assert d["yaw_deg"] == 0.0 and d["extrapolating"] is False
    pr = kinematics.predict([0, 90, 180, 45], BASE)
    assert d["position_mm"] == pr.position_mm[0].tolist()  # bit for bit


@pytest.mark.parametrize(
    "theta", [[120.0, 40.0, 100.0, 60.0], [30.0, 140.0, 60.0, 100.0], [90.0, 90.0, 90.0, 90.0]]
)
def test_solve_inverts_predict_with_a_twist_model(twist_model, theta):
    p = json.loads(run("predict", *theta, "--model", twist_model, "--json").stdout)
    r = run(
        "solve",
        "--alpha",
        repr(p["alpha_deg"]),
        "--phi",
        repr(p["phi_deg"]),
        "--height",
        repr(p["position_mm"][2]),
        "--yaw",
        repr(p["yaw_deg"]),
        "--model",
        twist_model,
        "--json",
    )
    assert r.exit_code == 0, r.output
    s = json.loads(r.stdout)
    assert s["reachable"] is True and s["kinematics"] == "twist"
    assert s["theta_deg"] == pytest.approx(theta, abs=1e-6)
    assert s["position_mm"] == pytest.approx(p["position_mm"], abs=1e-6)
    assert s["yaw_deg"] == pytest.approx(p["yaw_deg"], abs=1e-6)
    # and predict of the answer is the pose asked for
    q = json.loads(run("predict", *s["theta_deg"], "--model", twist_model, "--json").stdout)
    assert q["alpha_deg"] == pytest.approx(p["alpha_deg"], abs=1e-6)
    assert q["position_mm"] == pytest.approx(p["position_mm"], abs=1e-6)


def test_solve_twist_without_yaw_meets_the_pointing_and_says_extrapolation(twist_model):
    r = run("solve", "--alpha", 8, "--phi", 20, "--model", twist_model, "--json")
    assert r.exit_code == 0, r.output
    s = json.loads(r.stdout)
    assert s["reachable"] and s["alpha_deg"] == pytest.approx(8.0, abs=1e-6)
    assert s["phi_deg"] == pytest.approx(20.0, abs=1e-6)
    pe = kinematics.predict_twist(np.array([s["theta_deg"]]), TWIST, TWIST.law())
    assert np.rad2deg(pe.yaw_rad[0]) == pytest.approx(s["yaw_deg"], abs=1e-9)
    assert s["extrapolating"] is False
    # a pointing that needs angles beyond the fitted 0..150 deg is flagged
    r = run("solve", "--alpha", 14, "--phi", 45, "--model", twist_model, "--json")
    s = json.loads(r.stdout)
    assert max(s["theta_deg"]) > 150.0 and s["extrapolating"] is True
    assert "extrapolating" in r.stderr


def test_solve_yaw_needs_a_twist_model():
    r = run("solve", "--alpha", 5, "--yaw", 3)
    assert r.exit_code == 2 and "has no [twist] section" in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1


def test_workspace_reports_the_yaw_range_of_a_twist_model(twist_model):
    r = run("workspace", "--model", twist_model, "--step", 30, "--json")
    assert r.exit_code == 0, r.output
    ws = json.loads(r.stdout)
    assert ws["kinematics"] == "twist"
    assert ws["yaw_deg"]["max"] == pytest.approx(0.12 * 360 + 0.5)
    assert ws["yaw_deg"]["min"] == pytest.approx(-0.12 * 360 + 0.5)
    assert ws["n_outside_fitted_range"] > 0
    r = run("workspace", "--step", 30, "--json")
    ws = json.loads(r.stdout)
    assert ws["yaw_deg"] == {"min": 0.0, "max": 0.0} and ws["n_outside_fitted_range"] is None
