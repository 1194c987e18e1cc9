"""Issue 12 in the fit: the symmetric structure (exact least squares, standard errors), the
twist model (yaw law, per-HSA twist terms), rigid ends and the fitted range, recovered from
synthetic data with known parameters."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from hsa_cli import fitting, kinematics
from hsa_cli.errors import FitError
from hsa_cli.model import Model, Twist
from hsa_cli.prediction import model_pose

SPACING_MM = 43.68
H = np.array([1.0, -1.0, 1.0, -1.0])
G_TRUE = (0.121, 0.012, -0.007)
B1_TRUE = np.array([121.6, 122.4, 122.0, 121.1])


def grid(step=30.0):
    ax = np.arange(0.0, 180.0 + 1e-9, step)
    return np.array(list(itertools.product(ax, repeat=4)))


def test_symmetric_matrix_has_the_platforms_pattern():
    b = fitting.symmetric_from_coefficients(1.0, 2.0, 3.0)
    # A's edge neighbours are B and D, its diagonal partner C
    np.testing.assert_array_equal(b, [[1, 2, 3, 2], [2, 1, 2, 3], [3, 2, 1, 2], [2, 3, 2, 1]])
    assert np.array_equal(b, b.T)


def test_symmetric_recovers_known_coefficients_within_their_standard_errors():
    rng = np.random.default_rng(20261217)
    theta = grid(30.0)
    noise = 0.05
    lengths = theta @ fitting.symmetric_from_coefficients(*G_TRUE).T + B1_TRUE
    lengths = lengths + rng.normal(0.0, noise, lengths.shape)
    res = fitting.fit_structure(theta, lengths, "symmetric")
    assert res.n_params == 7 and res.structure == "symmetric"
    co = res.coefficients
    for name, want in zip(("g_s", "g_a", "g_d"), G_TRUE, strict=True):
        value, se = co[name]
        assert 0 < se < 1e-4 and abs(value - want) < 4 * se, (name, value, se)
    for i, n in enumerate("ABCD"):
        value, se = co[f"beta1_{n}"]
        assert abs(value - B1_TRUE[i]) < 4 * se, (n, value, se)
    np.testing.assert_allclose(
        res.beta0_mm_per_deg, fitting.symmetric_from_coefficients(*G_TRUE), atol=1e-3
    )
    assert res.residuals.pooled_sd_mm == pytest.approx(noise, rel=0.05)
    assert np.all(res.r2 > 0.999) and res.condition_number > 1


def test_symmetric_is_the_least_squares_answer_of_its_structure():
    # a partial, unbalanced set of states: the exact least squares over the 7 numbers
    # (brute force through scipy) agrees; the paper's average of the regression does not
    from scipy.optimize import least_squares

    rng = np.random.default_rng(5)
    theta = grid(30.0)[rng.random(2401) < 0.2]
    b0 = np.array(
        [
            [0.12, 0.02, -0.01, 0.03],
            [0.04, 0.10, 0.05, 0.0],
            [0.0, 0.02, 0.14, 0.06],
            [0.01, -0.02, 0.03, 0.08],
        ]
    )
    lengths = theta @ b0.T + 121.0 + rng.normal(0, 0.1, (len(theta), 4))
    res = fitting.fit_structure(theta, lengths, "symmetric")

    def resid(p):
        return (theta @ fitting.symmetric_from_coefficients(*p[:3]).T + p[3:] - lengths).ravel()

    sol = least_squares(resid, np.r_[0.1, 0, 0, np.full(4, 120.0)], xtol=1e-14, ftol=1e-14)
    got = np.r_[[res.coefficients[k][0] for k in ("g_s", "g_a", "g_d")], res.beta1_mm]
    np.testing.assert_allclose(got, sol.x, rtol=1e-6, atol=1e-8)
    paper = fitting.fit_structure(theta, lengths, "paper")
    circ = fitting.fit_structure(theta, lengths, "circulant")
    assert np.abs(paper.beta0_mm_per_deg - circ.beta0_mm_per_deg).max() > 1e-4


def test_every_stacked_structure_reports_standard_errors():
    rng = np.random.default_rng(1)
    theta = grid(45.0)
    lengths = theta @ (0.12 * np.eye(4)).T + 120 + rng.normal(0, 0.05, (len(theta), 4))
    for s in fitting.STRUCTURES:
        res = fitting.fit_structure(theta, lengths, s)
        assert res.coefficients, s
        assert all(np.isfinite(se) and se > 0 for _, se in res.coefficients.values()), s
    assert set(fitting.fit_structure(theta, lengths, "paper").coefficients) == {
        "c0",
        "c1",
        "c2",
        "c3",
        "beta1",
    }
    assert len(fitting.fit_structure(theta, lengths, "full").coefficients) == 20


# ---------------------------------------------------------------------------------------
# twist


def test_twist_length_terms_are_recovered():
    rng = np.random.default_rng(7)
    theta = grid(30.0)
    terms = fitting.TwistTerms(360.0, tuple(H))
    t = terms.t(theta)[:, None]
    e = np.array([0.4, 0.4, -0.4, -0.4])  # orthogonal to h: what the structure can see
    c = np.array([1.5, -0.5, 0.8, 0.2])
    lengths = (
        theta @ fitting.symmetric_from_coefficients(*G_TRUE).T
        + B1_TRUE
        + t * e
        + t * t * c
        + rng.normal(0, 0.02, (len(theta), 4))
    )
    res = fitting.fit_structure(theta, lengths, "symmetric", twist=terms)
    np.testing.assert_allclose(res.twist_e_mm, e, atol=0.01)
    np.testing.assert_allclose(res.twist_c_mm, c, atol=0.01)
    assert res.n_params == 7 + 3 + 4
    for n in "ABCD":
        assert res.coefficients[f"e_{n}"][1] > 0 and res.coefficients[f"c_{n}"][1] > 0
    np.testing.assert_allclose(res.lengths(theta), lengths, atol=0.1)
    # e along h is g (I - Adj + Diag): it is the structure's own and stays in beta0
    res2 = fitting.fit_structure(theta, lengths + t * 0.7 * H, "symmetric", twist=terms)
    np.testing.assert_allclose(res2.twist_e_mm, e, atol=0.01)
    assert res2.coefficients["g_s"][0] == pytest.approx(G_TRUE[0] + 0.7 / 360, abs=1e-4)
    # a sweep without any twist cannot identify the terms
    flat = theta[np.abs(theta @ H) < 1e-9]
    with pytest.raises(FitError, match="tau never varies"):
        fitting.fit_structure(flat, flat @ (0.12 * np.eye(4)).T + 120, "uncoupled", twist=terms)
    # (nor the symmetric structure itself: with tau = 0, g (I - Adj + Diag) theta = 0)
    with pytest.raises(FitError, match="design rank 6 of 7"):
        fitting.fit_structure(flat, flat @ (0.12 * np.eye(4)).T + 120, "symmetric")


def test_yaw_law_recovery_and_identifiability():
    rng = np.random.default_rng(3)
    tau = rng.uniform(-360, 360, 400)
    yaw = 0.071 * tau - 2.5 + rng.normal(0, 0.2, tau.size)
    law = fitting.fit_yaw_law(tau, yaw)
    assert abs(law.yaw_deg_per_deg - 0.071) < 4 * law.se_yaw_deg_per_deg
    assert abs(law.yaw0_deg + 2.5) < 4 * law.se_yaw0_deg
    assert law.rms_deg == pytest.approx(0.2, rel=0.1) and law.r2 > 0.99
    assert fitting.twist_identifiable(law)[0]
    # a yaw that wraps through 180 deg is unwrapped first
    wrapped = (0.4 * tau + 170.0 + 180.0) % 360.0 - 180.0
    assert fitting.fit_yaw_law(tau, wrapped).yaw_deg_per_deg == pytest.approx(0.4)
    ok, why = fitting.twist_identifiable(fitting.fit_yaw_law(tau * 0.01, yaw))
    assert not ok and "tau spans only" in why
    ok, why = fitting.twist_identifiable(fitting.fit_yaw_law(tau, rng.normal(0, 0.01, 400)))
    assert not ok and "yaw spans only" in why
    ok, why = fitting.twist_identifiable(fitting.fit_yaw_law(tau, rng.normal(0, 1.0, 400)))
    assert not ok and "does not follow tau" in why


def _observations(model: Model, theta: np.ndarray, noise_mm: float = 0.0, seed: int = 0):
    pe = model_pose(theta, model)
    pos = pe.position_mm + np.random.default_rng(seed).normal(0, noise_mm, pe.position_mm.shape)
    return fitting.SweepObservations(theta, pe.rotation, pos, model.d_mm), pe


def test_twist_model_is_recovered_through_the_kinematics():
    theta = grid(30.0)
    truth = Model(
        SPACING_MM,
        fitting.symmetric_from_coefficients(*G_TRUE),
        B1_TRUE,
        twist=Twist(0.09, 1.5, 360.0, (0.4, 0.4, -0.4, -0.4), (0.0,) * 4),
    )
    obs, pe = _observations(truth, theta)
    np.testing.assert_allclose(obs.yaw_deg, 0.09 * (theta @ H) + 1.5, atol=1e-9)
    fc = fitting.fit_candidate(obs, fitting.Candidate("symmetric", True, 0.0), SPACING_MM)
    assert fc.yaw.yaw_deg_per_deg == pytest.approx(0.09, abs=1e-9)
    assert fc.yaw.yaw0_deg == pytest.approx(1.5, abs=1e-7)
    m = fc.model
    assert m.has_twist and m.twist.yaw_deg_per_deg == pytest.approx(0.09)
    np.testing.assert_allclose(m.twist.length_e_mm, [0.4, 0.4, -0.4, -0.4], atol=0.05)
    pos, yaw = fitting.pose_errors(m, theta, pe.position_mm, np.degrees(pe.yaw_rad))
    assert np.max(np.abs(yaw)) < 1e-6
    # without the twist model the same data leave a large position error
    off = fitting.fit_candidate(obs, fitting.Candidate("symmetric", False, 0.0), SPACING_MM)
    pos_off, _ = fitting.pose_errors(off.model, theta, pe.position_mm)
    assert pos.mean() < 0.5 * pos_off.mean()


def test_rigid_end_is_recovered_by_held_out_error():
    theta = grid(30.0)
    truth = Model(
        SPACING_MM, fitting.symmetric_from_coefficients(*G_TRUE), B1_TRUE, rigid_end_mm=8.0
    )
    obs, _ = _observations(truth, theta, noise_mm=0.02, seed=4)
    curve = {
        a: fitting.holdout_errors(
            obs, fitting.Candidate("symmetric", False, a), SPACING_MM, k=5, seed=0
        ).mean()
        for a in (0.0, 4.0, 8.0, 12.0, 16.0)
    }
    assert min(curve, key=curve.get) == 8.0, curve
    assert curve[0.0] > curve[8.0] and curve[16.0] > curve[8.0]
    fc = fitting.fit_candidate(obs, fitting.Candidate("symmetric", False, 8.0), SPACING_MM)
    assert fc.model.rigid_end_mm == 8.0 and not fc.model.has_twist


def test_the_fitted_range_is_the_sweeps():
    theta = grid(60.0)[:-10] * 0.5 + 10.0
    truth = Model(SPACING_MM, 0.12 * np.eye(4), np.full(4, 121.0))
    obs, _ = _observations(truth, theta)
    m = fitting.fit_candidate(obs, fitting.Candidate("symmetric"), SPACING_MM).model
    np.testing.assert_array_equal(m.theta_min_deg, theta.min(axis=0))
    np.testing.assert_array_equal(m.theta_max_deg, theta.max(axis=0))
    tau = theta @ H
    assert (m.tau_min_deg, m.tau_max_deg) == (tau.min(), tau.max())
    assert m.handedness == (1.0, -1.0, 1.0, -1.0) and m.structure == "symmetric"


def test_candidate_models_round_trip_through_the_file(tmp_path):
    theta = grid(45.0)
    truth = Model(
        SPACING_MM,
        fitting.symmetric_from_coefficients(*G_TRUE),
        B1_TRUE,
        rigid_end_mm=5.0,
        twist=Twist(0.05, 0.0, 360.0, (0.0,) * 4, (0.0,) * 4),
    )
    obs, _ = _observations(truth, theta)
    m = fitting.fit_candidate(obs, fitting.Candidate("symmetric", True, 5.0), SPACING_MM).model
    from hsa_cli.model import load_model

    p = tmp_path / "m.toml"
    p.write_text(m.to_toml())
    back = load_model(p)
    a = kinematics.predict_twist(theta, m, m.law()).position_mm
    b = model_pose(theta, back).position_mm
    np.testing.assert_allclose(a, b, atol=1e-9)


def test_cross_validation_predicts_with_the_rigid_ends_of_its_lengths():
    # lengths of the bending middles (a = 8) must be predicted with the rigid ends: without
    # them every held-out position is off by about 2a along z
    theta = grid(45.0)
    truth = Model(
        SPACING_MM, fitting.symmetric_from_coefficients(*G_TRUE), B1_TRUE, rigid_end_mm=8.0
    )
    obs, pe = _observations(truth, theta)
    lengths = obs.lengths(8.0)
    cv = fitting.cross_validate(
        theta,
        lengths,
        pe.position_mm,
        SPACING_MM,
        k=3,
        structures=("full", "symmetric"),
        rigid_end_mm=8.0,
    )
    assert cv.results["full"].position_mean_mm < 0.5
    wrong = fitting.cross_validate(
        theta, lengths, pe.position_mm, SPACING_MM, k=3, structures=("full",)
    )
    assert wrong.results["full"].position_mean_mm > 10.0
