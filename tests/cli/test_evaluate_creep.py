"""`hsa evaluate` with the model's creep ([creep] tau_s): applied to runs (the model, and the
baseline / --compare models unless their file says otherwise), never to sweep states,
switched off by --no-creep, reported in the tables and the JSON. On the simulated rig, whose
HSAs creep (tau = 0.3 s), it must make the held-out run's error smaller."""

from __future__ import annotations

import json

import pytest
from typer.testing import CliRunner

from hsa_cli.cli.app import app
from hsa_cli.model import load_model

runner = CliRunner()

TRAJECTORY = """\
schema_version = 1
name = "quick"
description = "quick moves and short holds: the platform lags the servos by its creep"

[[keyframe]]
theta_deg = [90.0, 90.0, 90.0, 90.0]
duration_s = 1
hold_s = 0.5

[[keyframe]]
theta_deg = [180.0, 0.0, 0.0, 180.0]
duration_s = 0.6
hold_s = 0.4

[[keyframe]]
theta_deg = [0.0, 180.0, 180.0, 0.0]
duration_s = 0.6
hold_s = 0.4

[[keyframe]]
theta_deg = [180.0, 180.0, 0.0, 0.0]
duration_s = 0.6
hold_s = 0.4

[[keyframe]]
theta_deg = [90.0, 90.0, 90.0, 90.0]
duration_s = 0.6
hold_s = 1.0
"""


def run(*args):
    return runner.invoke(app, [str(a) for a in args])


@pytest.fixture(scope="module")
def twin(tmp_path_factory):
    """A sweep of the simulated rig (every frame, so hsa fit estimates the creep), the
    model fitted on it, and a held-out run of quick moves on the same rig."""
    d = tmp_path_factory.mktemp("creep")
    sweep, model, play = d / "sweep.mcap", d / "model.toml", d / "play.mcap"
    r = run("sweep", "--rig", "sim", "--step", "90", "--log-frames", "all", "-o", sweep, "-q")
    assert r.exit_code == 0, r.output
    r = run("fit", sweep, "--structure", "symmetric", "--twist", "off", "-o", model)
    assert r.exit_code == 0, r.output
    traj = d / "quick.toml"
    traj.write_text(TRAJECTORY)
    r = run("play", traj, "--rig", "sim", "-o", play, "-q")
    assert r.exit_code == 0, r.output
    return {"sweep": sweep, "model": model, "play": play, "dir": d}


def _json(*args):
    r = run("evaluate", *args, "--json")
    assert r.exit_code == 0, r.output
    return json.loads(r.stdout)


def test_creep_makes_the_held_out_run_better_and_no_creep_switches_it_off(twin):
    m = load_model(twin["model"])
    assert m.has_creep and m.creep_tau_s == pytest.approx(0.3, abs=0.02)
    on = _json(twin["play"], "--model", twin["model"])
    off = _json(twin["play"], "--model", twin["model"], "--no-creep")
    e_on = on["models"]["model"]["position_error_mm"]["mean"]
    e_off = off["models"]["model"]["position_error_mm"]["mean"]
    assert e_on < 0.7 * e_off, (e_on, e_off)  # the lag is most of the error while moving
    assert on["creep"]["applied"] is True and off["creep"]["applied"] is False
    assert on["models"]["model"]["creep_tau_s"] == m.creep_tau_s
    assert off["models"]["model"]["creep_tau_s"] is None
    assert on["creep"]["roles"]["model"] == {"tau_s": m.creep_tau_s, "from": "own"}
    # the uncoupled baseline has no model file: the model's creep (the HSAs' property)
    assert on["creep"]["roles"]["baseline"] == {"tau_s": m.creep_tau_s, "from": "model"}
    assert on["creep"]["series_samples"] == on["models"]["model"]["n_samples"]
    assert off["creep"]["reason"] == "not applied (--no-creep)"


def test_the_report_says_whether_creep_was_applied(twin):
    r = run("evaluate", twin["play"], "--model", twin["model"])
    assert r.exit_code == 0, r.output
    text = " ".join(r.stdout.split())
    tau = load_model(twin["model"]).creep_tau_s
    assert f"creep: applied: tau {tau:.4g} s from model.toml [creep]" in text
    assert f"creep tau {tau:.4g} s" in text  # in the model's description
    r = run("evaluate", twin["play"], "--model", twin["model"], "--no-creep")
    assert "creep: not applied (--no-creep)" in " ".join(r.stdout.split())


def test_a_compare_model_with_its_own_creep_keeps_it(twin):
    d = twin["dir"]
    m = load_model(twin["model"])
    (d / "none.toml").write_text(m.replace(creep_tau_s=0.0).to_toml())
    (d / "plain.toml").write_text(m.replace(creep_tau_s=None).to_toml())
    got = _json(
        twin["play"], "--model", twin["model"], "--compare", d / "none.toml", "--compare",
        d / "plain.toml",
    )  # fmt: skip
    roles = got["creep"]["roles"]
    assert roles["compare_1"] == {"tau_s": None, "from": "own"}  # its file says tau 0
    assert roles["compare_2"] == {"tau_s": m.creep_tau_s, "from": "model"}
    # the same coupling with creep and without: the numbers of the on / off runs
    models = got["models"]
    assert models["compare_2"]["position_error_mm"] == models["model"]["position_error_mm"]
    off = _json(twin["play"], "--model", twin["model"], "--no-creep")
    assert models["compare_1"]["position_error_mm"] == off["models"]["model"]["position_error_mm"]


def test_a_model_without_creep_is_evaluated_as_before(twin):
    d = twin["dir"]
    plain = d / "plain_model.toml"
    plain.write_text(load_model(twin["model"]).replace(creep_tau_s=None).to_toml())
    a = _json(twin["play"], "--model", plain)
    b = _json(twin["play"], "--model", twin["model"], "--no-creep")
    assert a["creep"]["applied"] is False
    assert "no [creep] section" in a["creep"]["reason"]
    assert a["models"]["model"]["position_error_mm"] == b["models"]["model"]["position_error_mm"]


def test_sweep_states_are_settled_no_creep_there(twin):
    """A sweep recording's samples are settled states: the lag is not applied to them."""
    on = _json(twin["sweep"], "--model", twin["model"])
    off = _json(twin["sweep"], "--model", twin["model"], "--no-creep")
    assert on["creep"]["series_samples"] == 0
    assert on["models"]["model"]["position_error_mm"] == off["models"]["model"]["position_error_mm"]
    # mixed: the run gets it, the sweep's states do not
    both = _json(twin["sweep"], twin["play"], "--model", twin["model"])
    n_run = _json(twin["play"], "--model", twin["model"])["models"]["model"]["n_samples"]
    assert both["creep"]["series_samples"] == n_run


def test_fit_validate_judges_through_the_same_creep(twin):
    """hsa fit --validate ranks the candidates through the creep it writes: the chosen
    candidate's figure is what hsa evaluate then reports for the written model."""
    out = twin["dir"] / "validated.toml"
    r = run(
        "fit", twin["sweep"], "--structure", "symmetric", "--twist", "off",
        "--validate", twin["play"], "-o", out, "--json",
    )  # fmt: skip
    assert r.exit_code == 0, r.output
    obj = json.loads(r.stdout)
    best = obj["validation"]["ranking"][0]
    assert f"runs through creep tau {obj['creep']['tau_s']:.4g} s" in obj["validation"]["judged_on"]
    assert load_model(out).creep_tau_s == obj["creep"]["tau_s"]
    got = _json(twin["play"], "--model", out)
    assert best["position_mean_mm"] == pytest.approx(
        got["models"]["model"]["position_error_mm"]["mean"], rel=1e-9
    )
    static = _json(twin["play"], "--model", out, "--no-creep")
    assert best["position_mean_mm"] < static["models"]["model"]["position_error_mm"]["mean"]
