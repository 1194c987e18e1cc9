"""Evaluation core, issue 12: yaw statistics, twist-aware predictions, rigid-end lengths,
the fitted range, model names. Synthetic poses made by a known twist model (seeded)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from hsa_cli import evaluation as ev
from hsa_cli import kinematics
from hsa_cli.model import Model, Twist, load_rig

RIG = load_rig(None)
D_MM = RIG.d_mm
BASE_P_MM = np.array([200.0, -100.0, 800.0])
BASE_R = kinematics.rotation_about_z(np.array([math.radians(30.0)]))[0]

PAPER = Model(
    RIG.hsa_spacing_mm,
    0.11 * np.eye(4) + 0.004 * (np.ones((4, 4)) - np.eye(4)),
    np.array([121.0, 121.5, 121.2, 120.8]),
    source="/lab/models/paper.toml",
    structure="paper",
)
TWIST = PAPER.replace(
    source="/lab/models/model.toml",
    structure="symmetric",
    twist=Twist(
        yaw_deg_per_deg=0.12,
        yaw0_deg=1.5,
        length_e_mm=(0.4, -0.3, 0.4, -0.3),
        length_c_mm=(0.6, 0.5, 0.6, 0.5),
    ),
    rigid_end_mm=7.0,
)


def _samples_of(theta, truth):
    """Samples whose world poses are exactly what ``truth`` predicts (twist and rigid ends
    included), seen through a base body that is turned and moved in the world."""
    pe = kinematics.predict_twist(theta, truth, truth.law())
    n = len(theta)
    plat_p = BASE_P_MM + pe.position_mm @ BASE_R.T
    plat_q = kinematics.quat_from_matrix(BASE_R[None] @ pe.rotation)
    base_q = np.repeat(kinematics.quat_from_matrix(BASE_R[None]), n, axis=0)
    return ev.Samples(
        np.arange(n, dtype=float),
        np.asarray(theta, float),
        np.repeat(BASE_P_MM[None], n, axis=0),
        base_q,
        plat_p,
        plat_q,
        np.full(n, 15.0),
        np.zeros(n, dtype=np.int64),
    ), pe


def _theta(n=60, seed=3, hi=180.0):
    return np.random.default_rng(seed).uniform(0.0, hi, size=(n, 4))


def test_observed_yaw_is_the_swing_twist_yaw_and_a_model_without_twist_predicts_zero():
    theta = _theta()
    samples, pe = _samples_of(theta, TWIST)
    result = ev.evaluate(samples, {"model": TWIST, "baseline": PAPER}, D_MM)
    np.testing.assert_allclose(result.observed.yaw_deg, np.degrees(pe.yaw_rad), atol=1e-9)
    # the twist model is the truth: position, alpha and yaw are exact
    e = result.errors["model"]
    assert np.max(np.abs(e.yaw_deg)) < 1e-9
    assert np.max(e.position_mm) < 1e-9 and np.max(np.abs(e.alpha_deg)) < 1e-9
    # the paper model has no twist law: its yaw is 0, so its error is minus the observed
    np.testing.assert_allclose(result.predicted["baseline"].yaw_deg, 0.0)
    np.testing.assert_allclose(
        result.errors["baseline"].yaw_deg, -np.degrees(pe.yaw_rad), atol=1e-9
    )
    d = result.as_dict()["models"]
    want = ev.stats_of(-np.degrees(pe.yaw_rad)).as_dict()
    assert d["baseline"]["yaw_error_deg"] == pytest.approx(want)
    assert abs(d["model"]["yaw_error_deg"]["mean"]) < 1e-9
    assert np.max(np.abs(result.errors["baseline"].yaw_deg)) > 5.0  # the twist was seen


def test_yaw_error_is_wrapped_to_plus_minus_180():
    pred = ev.Quantities(
        np.zeros((3, 4)),
        np.zeros((3, 3)),
        np.zeros(3),
        np.zeros(3),
        np.array([-170.0, 179.0, 180.0]),
    )
    obs = ev.Quantities(
        np.zeros((3, 4)),
        np.zeros((3, 3)),
        np.zeros(3),
        np.zeros(3),
        np.array([170.0, -179.0, -180.0]),
    )
    e = ev.errors_of(pred, obs, 120.0)
    np.testing.assert_allclose(e.yaw_deg, [20.0, -2.0, 0.0])


def test_rigid_end_model_is_judged_on_the_chords_of_its_bending_middles():
    samples, pe = _samples_of(_theta(), TWIST)
    result = ev.evaluate(samples, {"model": TWIST, "baseline": PAPER}, D_MM)
    # the model's observed lengths are its middles' chords (its own a = 7 mm) ...
    middles = kinematics.lengths_from_arc_yaw(
        pe.kappa_per_mm, pe.phi_rad, pe.s_mm, pe.yaw_rad, D_MM
    )
    np.testing.assert_allclose(result.observed_for("model").lengths_mm, middles, atol=1e-9)
    # ... the paper model (no rigid ends) is judged on the corner-to-corner distances
    assert result.observed_for("baseline") is result.observed
    assert np.min(result.observed.lengths_mm - middles) > 10.0  # about 2 a longer


def test_statistics_within_and_outside_the_fitted_range():
    theta = _theta(80, seed=5)
    ranged = PAPER.replace(
        theta_min_deg=np.zeros(4),
        theta_max_deg=np.full(4, 150.0),
        tau_min_deg=-1440.0,
        tau_max_deg=1440.0,
    )
    samples, _ = _samples_of(theta, TWIST)
    result = ev.evaluate(samples, {"model": ranged, "baseline": PAPER}, D_MM)
    outside = np.any(theta > 150.0, axis=1)
    assert 0 < outside.sum() < len(theta)
    np.testing.assert_array_equal(result.outside_range["model"], outside)
    assert result.outside_range["baseline"] is None
    rr = result.range_reports()["model"]
    assert (rr.n_within, rr.n_outside) == (int((~outside).sum()), int(outside.sum()))
    pos = result.errors["model"].position_mm
    assert rr.within.position_error_mm.mean == pytest.approx(pos[~outside].mean())
    assert rr.outside.position_error_mm.mean == pytest.approx(pos[outside].mean())
    d = result.as_dict()["models"]
    fr = d["model"]["fitted_range"]
    assert fr["known"] is True and fr["n_within"] == rr.n_within
    assert fr["n_outside"] == rr.n_outside
    assert fr["outside"]["position_error_mm"]["mean"] == pytest.approx(pos[outside].mean())
    assert fr["within"]["yaw_error_deg"]["mean"] == pytest.approx(
        result.errors["model"].yaw_deg[~outside].mean()
    )
    assert d["baseline"]["fitted_range"] == {
        "known": False,
        "n_within": None,
        "n_outside": None,
        "within": None,
        "outside": None,
    }
    # tau bounds count too: a tau range that excludes the strongly twisted samples
    tau = kinematics.twist_sum_deg(theta)
    tight = ranged.replace(theta_max_deg=np.full(4, 180.0), tau_min_deg=-100.0, tau_max_deg=100.0)
    r2 = ev.evaluate(samples, {"model": tight}, D_MM)
    np.testing.assert_array_equal(r2.outside_range["model"], np.abs(tau) > 100.0)


def test_every_model_carries_its_file_name_in_json_and_csv_columns():
    samples, _ = _samples_of(_theta(10), TWIST)
    result = ev.evaluate(
        samples, {"model": TWIST, "baseline": RIG.uncoupled_model(), "compare_1": PAPER}, D_MM
    )
    d = result.as_dict()["models"]
    assert [d[k]["name"] for k in ("model", "baseline", "compare_1")] == [
        "model.toml",
        "uncoupled",
        "paper.toml",
    ]
    assert d["model"]["source"] == "/lab/models/model.toml"
    assert (d["model"]["structure"], d["model"]["twist"]) == ("symmetric", True)
    assert (d["compare_1"]["structure"], d["compare_1"]["twist"]) == ("paper", False)
    names, table = ev.error_columns(result)
    for role in ("model", "baseline", "compare_1"):
        assert f"{role}_yaw_error_deg" in names and f"{role}_extrapolating" in names
    col = names.index("baseline_yaw_error_deg")
    np.testing.assert_allclose(table[:, col], result.errors["baseline"].yaw_deg)
    assert np.all(np.isnan(table[:, names.index("model_extrapolating")]))  # no [range]


def test_model_name():
    assert ev.model_name(PAPER) == "paper.toml"
    assert ev.model_name(RIG.uncoupled_model()) == "uncoupled"
    assert ev.model_name(PAPER.replace(source="<built-in model.toml>")) == "<built-in model.toml>"
