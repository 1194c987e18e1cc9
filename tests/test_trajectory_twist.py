"""The shipped twisting trajectory (issue 12): diagonal pairs in opposite senses, large |tau|."""

from __future__ import annotations

import numpy as np

from hsa_cli.kinematics import twist_sum_deg
from hsa_cli.trajectory import builtin_trajectory_names, load_trajectory

from .conftest import REPO


def test_twist_trajectory_loads_and_twists(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # the built-in copy, not ./configs
    assert "twist" in builtin_trajectory_names()
    t = load_trajectory("twist")
    assert t.source == "<built-in trajectory twist>" and t.name == "twist"
    tau = twist_sum_deg(t.theta_deg)
    assert np.max(tau) == 360.0 and np.min(tau) == -360.0  # the extremes of the servo box
    assert np.mean(np.abs(tau)) > 150.0
    # the extremes are the diagonal pairs A/C and B/D driven in opposite senses
    assert [0.0, 180.0, 0.0, 180.0] in t.theta_deg.tolist()
    assert [180.0, 0.0, 180.0, 0.0] in t.theta_deg.tolist()
    assert np.all((t.theta_deg >= 0) & (t.theta_deg <= 180))
    t.check_range(0.0, 180.0)
    assert 30.0 < t.nominal_duration_s < 90.0
    # the paper's composite movement, by contrast, never twists
    assert np.max(np.abs(twist_sum_deg(load_trajectory("composite").theta_deg))) == 0.0


def test_shipped_and_builtin_twist_are_identical():
    shipped = REPO / "configs" / "trajectories" / "twist.toml"
    builtin = REPO / "hsa_cli" / "data" / "trajectories" / "twist.toml"
    assert shipped.read_bytes() == builtin.read_bytes()
