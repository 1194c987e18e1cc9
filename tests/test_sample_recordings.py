"""The sample recordings in recordings/ are what the README says: simulated, seeded, and the
README's fit and evaluate commands run on them."""

from __future__ import annotations

import json

import pytest
from typer.testing import CliRunner

from hsa_cli.cli.app import app
from hsa_cli.recording import read_recording

from .conftest import REPO

SAMPLES = REPO / "recordings"
runner = CliRunner()


@pytest.fixture(scope="module")
def sweep():
    return read_recording(SAMPLES / "sweep_sim.mcap")


def test_sweep_is_the_full_simulated_grid(sweep):
    assert sweep.metadata["simulated"] in ("true", True) and "seed" in sweep.metadata
    states = sweep.sweep_states
    assert len(states) == 2401 and len({s["index"] for s in states}) == 2401
    assert all(s["status"] == "settled" for s in states)
    assert sweep.rig_toml


def test_the_folder_stays_a_few_mb():
    total = sum(p.stat().st_size for p in SAMPLES.rglob("*") if p.is_file())
    assert total < 4_000_000, f"recordings/ is {total / 1e6:.1f} MB"


def test_readme_fit_and_evaluate_on_the_samples(tmp_path):
    model = tmp_path / "model.toml"
    r = runner.invoke(app, ["fit", str(SAMPLES / "sweep_sim.mcap"), "--out", str(model), "--json"])
    assert r.exit_code == 0, r.output
    assert json.loads(r.stdout)["n_states"] == 2401
    r = runner.invoke(
        app, ["evaluate", str(SAMPLES / "plays"), "--model", str(model), "--by", "speed", "--json"]
    )
    assert r.exit_code == 0, r.output
    out = json.loads(r.stdout)
    fitted = out["models"]["model"]["position_error_mm"]["mean"]
    baseline = out["models"]["baseline"]["position_error_mm"]["mean"]
    assert fitted < baseline  # the coupled fit beats the uncoupled model, as in the paper
    assert len(out["by_speed"]) == 3
    for name in ("composite_5rpm", "composite_15rpm", "composite_30rpm"):
        meta = read_recording(SAMPLES / "plays" / f"{name}.mcap").metadata
        assert meta["simulated"] in ("true", True) and "seed" in meta
