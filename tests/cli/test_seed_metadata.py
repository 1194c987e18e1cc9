"""Simulated recordings say which seed made them, also when it came from the sim config."""

from __future__ import annotations

from typer.testing import CliRunner

from hsa_cli.backends import open_rig
from hsa_cli.cli.app import app
from hsa_cli.model import load_rig
from hsa_cli.recording import read_recording
from hsa_cli.sim.config import load_sim_config

runner = CliRunner()


def test_rig_handle_reports_the_effective_seed():
    rig = load_rig()
    with open_rig(rig_flag="sim", rig=rig) as h:
        assert h.seed == load_sim_config().seed
    with open_rig(rig_flag="sim", rig=rig, seed=7) as h:
        assert h.seed == 7


def test_sweep_without_seed_option_records_the_sim_config_seed(tmp_path):
    out = tmp_path / "s.mcap"
    r = runner.invoke(app, ["sweep", "--rig", "sim", "--step", "180", "--out", str(out)])
    assert r.exit_code == 0, r.output
    meta = read_recording(out).metadata
    assert meta["simulated"] in ("true", True)
    assert str(meta["seed"]) == str(load_sim_config().seed)
