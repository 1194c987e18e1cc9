"""`hsa fit` on the twin: the symmetric default, the twist model, --rigid-end, --validate on
held-out plays (read by `hsa evaluate`'s own recording -> samples path), the written model."""

from __future__ import annotations

import json
import tomllib

import numpy as np
import pytest

from hsa_cli.model import load_model

from .test_fit import _last_line, run, write_sweep

TWIN_YAW_DEG_PER_DEG = 0.05 * 0.124  # configs/sim.toml: twist_deg_per_mm * slope_mm_per_deg


@pytest.fixture(scope="module")
def twin(tmp_path_factory):
    """A coarse twin sweep (3^4 states) and a held-out play of the twisting trajectory."""
    d = tmp_path_factory.mktemp("twin")
    sweep, play = d / "sweep.mcap", d / "twist.mcap"
    r = run("sweep", "--rig", "sim", "--step", 90, "--log-frames", "none", "--out", sweep, "-q")
    assert r.exit_code == 0, r.output
    # the same twin as the sweep (its seed draws the units: another seed, another platform)
    r = run("play", "twist", "--rig", "sim", "--out", play, "-q")
    assert r.exit_code == 0, r.output
    return sweep, play


def test_twin_sweep_default_is_symmetric_with_twist(twin, tmp_path):
    sweep, _ = twin
    out = tmp_path / "m.toml"
    r = run("fit", sweep, "--out", out, "--json")
    assert r.exit_code == 0, r.output
    obj = json.loads(r.stdout)
    assert obj["structure"] == "symmetric" and obj["twist"]["on"]
    assert obj["twist"]["reason"].startswith("auto: tau spans 720 deg")
    law = obj["twist"]["observed_yaw_law"]
    assert law["yaw_deg_per_deg"] == pytest.approx(TWIN_YAW_DEG_PER_DEG, rel=0.05)
    co = {k: v["value"] for k, v in obj["coefficients"].items()}
    se = {k: v["se"] for k, v in obj["coefficients"].items()}
    # the twin's platform is an arc: its chords obey lA + lC = lB + lD, which a symmetric
    # beta0 keeps only with g_s + g_d = 2 g_a
    assert abs(co["g_s"] + co["g_d"] - 2 * co["g_a"]) < 5 * (se["g_s"] + se["g_d"])
    # all four servos together extend the HSAs by about the twin's slope (0.124 mm/deg)
    assert 0.11 < co["g_s"] + 2 * co["g_a"] + co["g_d"] < 0.16
    assert all(v["se"] > 0 for v in obj["coefficients"].values())
    m = load_model(out)
    assert m.structure == "symmetric" and m.has_twist and m.has_range
    assert m.twist.yaw_deg_per_deg == pytest.approx(law["yaw_deg_per_deg"])
    np.testing.assert_allclose(m.theta_min_deg, 0.0)
    np.testing.assert_allclose(m.theta_max_deg, 180.0)
    assert (m.tau_min_deg, m.tau_max_deg) == (-360.0, 360.0)
    text = out.read_text()
    assert "[twist]" in text and "[range]" in text
    assert tomllib.loads(text)["fit"]["twist"]["on"] is True
    # --twist off writes no [twist]; paper is always in the comparison
    r = run("fit", sweep, "--twist", "off", "--out", out, "--force", "--json")
    obj = json.loads(r.stdout)
    assert not load_model(out).has_twist and obj["twist"]["reason"] == "--twist off"
    assert "paper" in obj["structures"]


def test_validate_ranks_candidates_and_writes_the_best(twin, tmp_path):
    sweep, play = twin
    out = tmp_path / "m.toml"
    r = run(
        "fit", sweep, "--validate", play, "--rigid-end", "auto", "--cv", 3, "--out", out, "--json"
    )
    assert r.exit_code == 0, r.output
    obj = json.loads(r.stdout)
    ranking = obj["validation"]["ranking"]
    errs = [x["position_mean_mm"] for x in ranking]
    assert errs == sorted(errs)
    # 5 structures x twist on/off x 16 rigid ends
    assert len(ranking) == 5 * 2 * 16
    best = ranking[0]
    m = load_model(out)
    assert (m.structure, m.has_twist, m.rigid_end_mm) == (
        best["structure"],
        best["twist"],
        best["rigid_end_mm"],
    )
    assert obj["rigid_end"]["mode"] == "auto" and len(obj["rigid_end"]["curve_mm"]) == 16
    assert obj["rigid_end"]["judged_on"].startswith("validation on 1 recording(s)")
    # the twisting play: the twist model wins over the same structure without it
    on = min(x["position_mean_mm"] for x in ranking if x["twist"])
    off = min(x["position_mean_mm"] for x in ranking if not x["twist"])
    assert on < off
    assert any(x["structure"] == "paper" for x in ranking)
    # what was written is in the outcome, and the in-sweep CV's recommendation beside it
    assert obj["outcome"].startswith(f"wrote the {best['structure']} structure to {out}")
    if obj["cv"]["recommended"] != best["structure"]:
        assert "NOT the cross-validation's recommendation" in obj["outcome"]
    r = run("fit", sweep, "--validate", play, "--structure", "paper")
    assert r.exit_code == 0, r.output
    assert "models ranked by position error" in r.stdout
    assert _last_line(r.stdout).startswith("nothing written (no --out given; the fit above: paper")


def test_rigid_end_options(tmp_path):
    rec = write_sweep(tmp_path / "s.mcap")  # synthetic: no yaw, no rigid ends
    out = tmp_path / "m.toml"
    r = run("fit", rec, "--rigid-end", "5", "--out", out, "--json")
    assert r.exit_code == 0, r.output
    assert load_model(out).rigid_end_mm == 5.0 and json.loads(r.stdout)["rigid_end_mm"] == 5
    r = run("fit", rec, "--rigid-end", "auto")
    assert r.exit_code == 0, r.output
    flat = " ".join(r.stdout.split())
    assert "rigid end a vs mean position error (held-out states of the sweep (5-fold" in flat
    assert "no --validate recordings given" in flat
    r = run("fit", rec, "--rigid-end", "auto", "--json")
    curve = json.loads(r.stdout)["rigid_end"]["curve_mm"]
    assert [a for a, _ in curve] == list(range(0, 31, 2))
    # the truth has no rigid ends (poses from the paper's arc): the curve says 0
    assert min(curve, key=lambda c: c[1])[0] == 0
    assert json.loads(r.stdout)["rigid_end_mm"] == 0


def test_twist_on_without_yaw_says_so_and_auto_stays_off(tmp_path):
    rec = write_sweep(tmp_path / "s.mcap")
    obj = json.loads(run("fit", rec, "--json").stdout)
    assert not obj["twist"]["on"] and "yaw spans only" in obj["twist"]["reason"]
    obj = json.loads(run("fit", rec, "--twist", "on", "--json").stdout)
    assert obj["twist"]["on"] and obj["twist"]["reason"].startswith("--twist on (although")
    assert obj["twist_terms"]["yaw_deg_per_deg"] == pytest.approx(0.0, abs=1e-9)


def test_validate_refuses_an_incomplete_or_missing_recording(tmp_path, twin):
    sweep, play = twin
    r = run("fit", sweep, "--validate", tmp_path / "nope.mcap")
    assert r.exit_code == 2 and "nope.mcap" in r.output and "Traceback" not in r.output
    before = play.read_bytes()
    r = run("fit", sweep, "--validate", play, "--out", play, "--force")
    assert r.exit_code == 2 and "is also one of the recordings" in r.output
    assert play.read_bytes() == before
