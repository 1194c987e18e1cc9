"""Pure fitting core: structures, symmetrisation, cross-validation, single-HSA fit."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from hsa_cli import fitting, kinematics
from hsa_cli.errors import FitError
from hsa_cli.model import Model

SPACING_MM = 43.68
D_MM = SPACING_MM / np.sqrt(2.0)


def grid_deg(values=(0.0, 60.0, 120.0, 180.0)) -> np.ndarray:
    """Every combination of ``values`` on the four servos, (len^4, 4) deg."""
    return np.array(list(itertools.product(values, repeat=4)), dtype=float)


def consistent_beta0() -> np.ndarray:
    """A coupled, non-circulant beta0 whose lengths are the chords of a real arc.

    Constant-curvature chords satisfy lA + lC = lB + lD, so row D = row A + row C - row B.
    """
    b = np.array(
        [
            [0.124, 0.020, -0.010, 0.015],
            [0.030, 0.118, 0.025, -0.005],
            [-0.012, 0.018, 0.130, 0.022],
            [0.0, 0.0, 0.0, 0.0],
        ]
    )
    b[3] = b[0] + b[2] - b[1]
    return b


BETA1_MM = np.array([121.8, 122.3, 122.2, 121.7])  # A + C == B + D


def synthetic_poses(theta_deg, beta0, beta1):
    """Exact world poses (mm, xyzw) of base and platform for L = beta0 theta + beta1, with
    the base at an arbitrary world pose (so the relative-pose maths is exercised)."""
    lengths = kinematics.lengths_from_angles(theta_deg, beta0, beta1)
    kappa, phi, s = kinematics.arc_from_lengths(lengths, D_MM)
    p_b = kinematics.position_from_arc(kappa, phi, s)
    r_b = kinematics.rotation_from_arc(kappa, phi, s)
    ang = 0.7
    r_w = np.array(
        [[np.cos(ang), 0.0, np.sin(ang)], [0.0, 1.0, 0.0], [-np.sin(ang), 0.0, np.cos(ang)]]
    )
    t_w = np.array([250.0, -40.0, 900.0])
    n = len(theta_deg)
    base_pos = np.tile(t_w, (n, 1))
    base_q = np.tile(kinematics.quat_from_matrix(r_w[None])[0], (n, 1))
    plat_pos = t_w + p_b @ r_w.T
    plat_q = kinematics.quat_from_matrix(r_w[None] @ r_b)
    return lengths, base_pos, base_q, plat_pos, plat_q


def observed_sweep(theta_deg, beta0, beta1):
    lengths, bp, bq, pp, pq = synthetic_poses(theta_deg, beta0, beta1)
    return lengths, kinematics.observed_from_poses(bp, bq, pp, pq, D_MM)


# ---------------------------------------------------------------------------------------
# Recovering a known beta0


def test_observed_lengths_from_exact_poses_equal_the_model_lengths():
    theta = grid_deg()
    lengths, obs = observed_sweep(theta, consistent_beta0(), BETA1_MM)
    np.testing.assert_allclose(obs.lengths_mm, lengths, atol=1e-9)


def test_full_recovers_known_beta0_exactly_from_noise_free_sweep():
    theta = grid_deg()
    b0 = consistent_beta0()
    _, obs = observed_sweep(theta, b0, BETA1_MM)
    res = fitting.fit_structure(theta, obs.lengths_mm, "full")
    np.testing.assert_allclose(res.beta0_mm_per_deg, b0, atol=1e-10)
    np.testing.assert_allclose(res.beta1_mm, BETA1_MM, atol=1e-8)
    np.testing.assert_allclose(res.beta0_regression, b0, atol=1e-10)
    np.testing.assert_allclose(res.r2, 1.0, atol=1e-12)
    assert abs(res.residuals.pooled_max_mm) < 1e-8 and abs(res.residuals.pooled_min_mm) < 1e-8
    assert res.n_states == 256 and res.n_params == 20


def test_paper_structure_is_the_symmetrised_regression():
    theta = grid_deg()
    b0 = consistent_beta0()
    _, obs = observed_sweep(theta, b0, BETA1_MM)
    res = fitting.fit_structure(theta, obs.lengths_mm, "paper")
    want0, want1 = fitting.symmetrise(b0, BETA1_MM)
    np.testing.assert_allclose(res.beta0_mm_per_deg, want0, atol=1e-10)
    np.testing.assert_allclose(res.beta1_mm, want1, atol=1e-8)
    np.testing.assert_allclose(res.beta0_regression, b0, atol=1e-10)
    assert res.n_params == 5
    # The symmetrised model no longer fits this non-circulant truth exactly.
    assert np.all(res.r2 < 1.0)


def test_circulant_and_uncoupled_recover_their_own_truth_exactly():
    theta = grid_deg()
    c = np.array([0.124, 0.021, -0.008, 0.035])
    b0 = fitting.circulant_from_coefficients(c)
    lengths = fitting.lengths_from_coupling(theta, b0, np.full(4, 122.0))
    res = fitting.fit_structure(theta, lengths, "circulant")
    np.testing.assert_allclose(res.beta0_mm_per_deg, b0, atol=1e-10)
    np.testing.assert_allclose(res.beta1_mm, 122.0, atol=1e-8)
    paper = fitting.fit_structure(theta, lengths, "paper")
    np.testing.assert_allclose(paper.beta0_mm_per_deg, b0, atol=1e-10)

    lengths_u = fitting.lengths_from_coupling(theta, 0.124 * np.eye(4), np.full(4, 122.119))
    unc = fitting.fit_structure(theta, lengths_u, "uncoupled")
    np.testing.assert_allclose(unc.beta0_mm_per_deg, 0.124 * np.eye(4), atol=1e-12)
    np.testing.assert_allclose(unc.beta1_mm, 122.119, atol=1e-9)
    assert unc.extra["alpha0_mm_per_deg"] == pytest.approx(0.124)
    assert unc.n_params == 2


def test_noisy_fit_statistics_are_consistent():
    rng = np.random.default_rng(3)
    theta = grid_deg((0.0, 45.0, 90.0, 135.0, 180.0))
    b0 = consistent_beta0()
    truth = fitting.lengths_from_coupling(theta, b0, BETA1_MM)
    obs = truth + rng.normal(0.0, 0.2, truth.shape)
    res = fitting.fit_structure(theta, obs, "full")
    resid = fitting.lengths_from_coupling(theta, res.beta0_mm_per_deg, res.beta1_mm) - obs
    # OLS with an intercept: residuals of every HSA have zero mean.
    np.testing.assert_allclose(res.residuals.mean_mm, 0.0, atol=1e-9)
    np.testing.assert_allclose(res.residuals.sd_mm, resid.std(axis=0, ddof=1))
    np.testing.assert_allclose(res.residuals.min_mm, resid.min(axis=0))
    np.testing.assert_allclose(res.residuals.max_mm, resid.max(axis=0))
    assert res.residuals.pooled_sd_mm == pytest.approx(resid.std(ddof=1))
    assert res.residuals.pooled_sd_mm == pytest.approx(0.2, rel=0.1)
    ss_tot = np.sum((obs - obs.mean(axis=0)) ** 2, axis=0)
    np.testing.assert_allclose(res.r2, 1 - np.sum(resid**2, axis=0) / ss_tot)
    assert np.all((res.r2 > 0.9) & (res.r2 < 1.0))
    np.testing.assert_allclose(res.beta0_mm_per_deg, b0, atol=0.01)
    assert res.condition_number == pytest.approx(np.linalg.cond(fitting.design_matrix(theta)))
    circ = fitting.fit_structure(theta, obs, "circulant")
    assert circ.condition_number == pytest.approx(np.linalg.cond(fitting.circulant_design(theta)))


# ---------------------------------------------------------------------------------------
# The symmetrisation, by hand


B_HAND = np.array(
    [
        [0.12, 0.02, -0.01, 0.03],
        [0.04, 0.10, 0.05, 0.00],
        [0.00, 0.02, 0.14, 0.06],
        [0.01, -0.02, 0.03, 0.08],
    ]
)
# c0 = (.12+.10+.14+.08)/4; c1 = (B01+B12+B23+B30)/4 = (.02+.05+.06+.01)/4;
# c2 = (B02+B13+B20+B31)/4 = (-.01+0+0-.02)/4; c3 = (B03+B10+B21+B32)/4 = (.03+.04+.02+.03)/4
C_HAND = np.array(
    [
        [0.11, 0.035, -0.0075, 0.03],
        [0.03, 0.11, 0.035, -0.0075],
        [-0.0075, 0.03, 0.11, 0.035],
        [0.035, -0.0075, 0.03, 0.11],
    ]
)


def test_symmetrisation_matches_hand_computed_matrix():
    np.testing.assert_allclose(
        fitting.wrapped_diagonal_means(B_HAND), [0.11, 0.035, -0.0075, 0.03], atol=1e-15
    )
    b0, b1 = fitting.symmetrise(B_HAND, np.array([120.0, 121.0, 122.0, 125.0]))
    np.testing.assert_allclose(b0, C_HAND, atol=1e-15)
    np.testing.assert_allclose(b1, [122.0] * 4)


def test_symmetrisation_of_a_circulant_is_itself_and_of_identity_is_identity():
    np.testing.assert_allclose(fitting.symmetrise(C_HAND, np.ones(4))[0], C_HAND, atol=1e-15)
    np.testing.assert_allclose(fitting.symmetrise(0.3 * np.eye(4), np.ones(4))[0], 0.3 * np.eye(4))
    # An anti-diagonal-ish matrix: the wrapped diagonal k=2 holds (0,2),(1,3),(2,0),(3,1).
    b = np.zeros((4, 4))
    b[0, 2] = b[1, 3] = 4.0
    want = np.zeros((4, 4))
    for i in range(4):
        want[i, (i + 2) % 4] = 2.0
    np.testing.assert_allclose(fitting.symmetrise(b, np.ones(4))[0], want)


def test_circulant_design_matches_circulant_matrix_product():
    rng = np.random.default_rng(0)
    theta = rng.uniform(0, 180, (7, 4))
    c = rng.normal(size=4)
    x = fitting.circulant_design(theta)
    want = theta @ fitting.circulant_from_coefficients(c).T + 2.0
    np.testing.assert_allclose(x @ np.append(c, 2.0), want.reshape(-1))


# ---------------------------------------------------------------------------------------
# Cross-validation


@pytest.mark.parametrize(("n", "k"), [(256, 5), (10, 3), (6, 6), (2401, 10)])
def test_folds_partition_the_states(n, k):
    folds = fitting.fold_assignment(n, k, seed=4)
    assert folds.shape == (n,)
    assert set(folds.tolist()) == set(range(k))
    sizes = np.bincount(folds, minlength=k)
    assert sizes.sum() == n and sizes.max() - sizes.min() <= 1
    np.testing.assert_array_equal(folds, fitting.fold_assignment(n, k, seed=4))


def test_folds_depend_on_the_seed_and_are_not_contiguous():
    a = fitting.fold_assignment(256, 5, seed=0)
    b = fitting.fold_assignment(256, 5, seed=1)
    assert not np.array_equal(a, b)
    assert not np.array_equal(a, np.sort(a))


def _cv_inputs(beta0, beta1, noise_mm=0.0, seed=0):
    theta = grid_deg()
    _, obs = observed_sweep(theta, beta0, beta1)
    rng = np.random.default_rng(seed)
    lengths = obs.lengths_mm + rng.normal(0.0, noise_mm, obs.lengths_mm.shape)
    pos = obs.position_mm + rng.normal(0.0, noise_mm, obs.position_mm.shape)
    return theta, lengths, pos


def test_cv_noise_free_coupled_truth_recommends_full():
    theta, lengths, pos = _cv_inputs(consistent_beta0(), BETA1_MM)
    cv = fitting.cross_validate(theta, lengths, pos, SPACING_MM, k=4, seed=2)
    assert set(cv.results) == set(fitting.STRUCTURES)
    full = cv.results["full"]
    assert full.length_rmse_mm < 1e-8 and full.position_mean_mm < 1e-8
    assert cv.results["uncoupled"].position_mean_mm > 1.0
    assert cv.results["paper"].position_mean_mm > 0.1
    assert cv.best == "full" and cv.recommended == "full"
    # Every state held out exactly once: errors defined everywhere.
    assert np.all(np.isfinite(cv.results["paper"].position_error_mm))
    assert cv.summary()["fold_sizes"] == [64, 64, 64, 64]


def test_cv_prefers_fewer_parameters_within_noise():
    c = np.array([0.124, 0.02, -0.01, 0.094])  # c0 + c2 == c1 + c3: a consistent circulant
    b0 = fitting.circulant_from_coefficients(c)
    theta, lengths, pos = _cv_inputs(b0, np.full(4, 122.0), noise_mm=0.3, seed=5)
    cv = fitting.cross_validate(theta, lengths, pos, SPACING_MM, k=5, seed=0)
    # full (20 parameters) may edge out by noise, but a 5-parameter structure is within 1 SE.
    assert cv.recommended in ("paper", "circulant")
    assert cv.results["uncoupled"].position_mean_mm > cv.results[cv.recommended].position_mean_mm


def test_recommend_rule_on_hand_made_results():
    def r(name, n_params, mean, se):
        err = np.full(4, mean)
        return fitting.StructureCV(name, n_params, np.zeros((4, 4)), err, np.full(2, mean), se)

    res = {
        "full": r("full", 20, 1.00, 0.10),
        "paper": r("paper", 5, 1.05, 0.1),
        "circulant": r("circulant", 5, 1.08, 0.1),
        "uncoupled": r("uncoupled", 2, 1.5, 0.1),
    }
    assert fitting.recommend(res) == ("paper", "full")
    res["paper"] = r("paper", 5, 1.2, 0.1)
    res["circulant"] = r("circulant", 5, 1.11, 0.1)
    assert fitting.recommend(res) == ("full", "full")
    res["uncoupled"] = r("uncoupled", 2, 1.09, 0.1)
    assert fitting.recommend(res) == ("uncoupled", "full")


# ---------------------------------------------------------------------------------------
# Bad inputs


def test_too_few_states():
    theta = grid_deg()[:5]
    with pytest.raises(FitError, match="only 5 usable state"):
        fitting.fit_structure(theta, np.ones((5, 4)) * 120, "full")


def test_servo_that_never_moves_cannot_identify_its_column():
    theta = grid_deg()
    theta[:, 2] = 90.0
    lengths = fitting.lengths_from_coupling(theta, 0.12 * np.eye(4), np.full(4, 120.0))
    for s in ("full", "paper"):
        with pytest.raises(FitError, match=r"servo C never moves.*rank deficient"):
            fitting.fit_structure(theta, lengths, s)
    # The circulant structure shares coefficients across HSAs and is still identifiable.
    res = fitting.fit_structure(theta, lengths, "circulant")
    assert np.isnan(res.beta0_regression).all()
    assert np.all(np.isfinite(res.beta0_mm_per_deg))


def test_servos_always_moving_together_are_rank_deficient():
    theta = grid_deg()
    theta[:, 1] = theta[:, 0]
    lengths = np.full(theta.shape, 120.0) + theta * 0.1
    with pytest.raises(FitError, match="linearly dependent"):
        fitting.fit_structure(theta, lengths, "full")


def test_no_servo_moves_at_all():
    theta = np.zeros((10, 4))
    with pytest.raises(FitError, match="cannot be identified"):
        fitting.fit_structure(theta, np.full((10, 4), 120.0), "uncoupled")


@pytest.mark.parametrize(
    ("theta", "lengths", "match"),
    [
        (np.zeros((10, 3)), np.zeros((10, 3)), r"expected \(N, 4\)"),
        (np.zeros((10, 4)), np.zeros((9, 4)), "one length per HSA"),
        (np.full((10, 4), np.nan), np.zeros((10, 4)), "NaN or inf"),
    ],
)
def test_malformed_arrays(theta, lengths, match):
    with pytest.raises(FitError, match=match):
        fitting.fit_structure(theta, lengths, "full")


def test_unknown_structure():
    with pytest.raises(FitError, match="expected one of symmetric, paper, full"):
        fitting.fit_structure(grid_deg(), np.ones((256, 4)), "chiral")


def test_bad_fold_counts():
    with pytest.raises(FitError, match="at least 2 folds"):
        fitting.fold_assignment(10, 1)
    with pytest.raises(FitError, match="more folds than"):
        fitting.fold_assignment(10, 11)
    theta = np.random.default_rng(0).uniform(0.0, 180.0, (10, 4))
    with pytest.raises(FitError, match="leaves only 5 training states"):
        fitting.cross_validate(theta, np.ones((10, 4)), np.ones((10, 3)), SPACING_MM, k=2)


def test_cv_fold_that_loses_identifiability_is_named():
    theta = grid_deg()
    theta[:, 3] = 0.0
    theta[0, 3] = 30.0  # D moves in one state only: any fold holding it out is deficient
    lengths = fitting.lengths_from_coupling(theta, 0.12 * np.eye(4), np.full(4, 120.0))
    model = Model(SPACING_MM, 0.12 * np.eye(4), np.full(4, 120.0))
    pos = kinematics.predict(theta, model).position_mm
    fitting.fit_structure(theta, lengths, "full")  # identifiable on all states
    with pytest.raises(FitError, match=r"cross-validation fold \d of 4: servo D never moves"):
        fitting.cross_validate(theta, lengths, pos, SPACING_MM, k=4, structures=("full",))


# ---------------------------------------------------------------------------------------
# Single-HSA characterisation


def instron_samples(
    alpha0=0.124, alpha1=0.119, angles=range(0, 181, 30), unload=False, stiffness=0.8
):
    """Displacement sweeps through the zero-force point at each angle, linear force."""
    a, x, f = [], [], []
    for ang in angles:
        x0 = alpha0 * ang + alpha1
        xs = np.linspace(x0 - 4.0, x0 + 5.3, 37)  # no sample lands on zero force
        if unload:
            xs = np.concatenate([xs, xs[::-1]])
        a.append(np.full(xs.size, float(ang)))
        x.append(xs)
        f.append(stiffness * (xs - x0))
    return np.concatenate(a), np.concatenate(x), np.concatenate(f)


def test_hsa_length_recovers_alpha_exactly():
    fit = fitting.fit_hsa_length(*instron_samples())
    assert fit.alpha0_mm_per_deg == pytest.approx(0.124, abs=1e-12)
    assert fit.alpha1_mm == pytest.approx(0.119, abs=1e-10)
    assert fit.r2 == pytest.approx(1.0, abs=1e-12)
    np.testing.assert_allclose(fit.angle_deg, np.arange(0, 181, 30))
    np.testing.assert_allclose(fit.zero_force_mm, 0.124 * fit.angle_deg + 0.119, atol=1e-12)
    assert (fit.n_crossings == 1).all()


def test_hsa_length_loading_and_unloading_average_the_crossings():
    a, x, f = instron_samples(unload=True)
    f = f + np.where(np.arange(f.size) % 74 < 37, -0.2, 0.2)  # hysteresis: loading below
    fit = fitting.fit_hsa_length(a, x, f)
    assert (fit.n_crossings == 2).all()
    # the two crossings are x0 +- 0.25 mm, so their mean is x0
    assert fit.alpha0_mm_per_deg == pytest.approx(0.124, abs=1e-12)
    assert fit.alpha1_mm == pytest.approx(0.119, abs=1e-10)


def test_hsa_length_noisy_r2_below_one():
    a, x, f = instron_samples()
    rng = np.random.default_rng(1)
    fit = fitting.fit_hsa_length(a, x + rng.normal(0, 0.05, x.size), f)
    assert 0.95 < fit.r2 < 1.0
    assert fit.alpha0_mm_per_deg == pytest.approx(0.124, abs=0.005)


def test_zero_force_crossing_exact_zero_sample():
    np.testing.assert_allclose(
        fitting.zero_force_crossings([1.0, 2.0, 3.0], [-1.0, 0.0, 1.0]), [2.0]
    )
    np.testing.assert_allclose(fitting.zero_force_crossings([1.0, 2.0], [-1.0, 3.0]), [1.25])


def test_hsa_length_bad_inputs():
    a, x, f = instron_samples(angles=(0, 90))
    with pytest.raises(FitError, match="at 2 servo angle"):
        fitting.fit_hsa_length(a, x, f)
    a, x, f = instron_samples()
    f[a == 60] = np.abs(f[a == 60]) + 0.1
    with pytest.raises(FitError, match="at 60 deg the force never changes sign"):
        fitting.fit_hsa_length(a, x, f)
    with pytest.raises(FitError, match="equal-length"):
        fitting.fit_hsa_length(a, x[:-1], f)
    x[3] = np.nan
    with pytest.raises(FitError, match="NaN"):
        fitting.fit_hsa_length(a, x, f)


# ---------------------------------------------------------------------------------------
# Raw-window averaging


def test_mean_quat_handles_sign_flips_and_small_spread():
    ang = np.array([0.09, 0.1, 0.11])
    q = np.column_stack([np.zeros(3), np.sin(ang / 2), np.zeros(3), np.cos(ang / 2)])
    q[1] *= -1.0  # same rotation, opposite sign
    m = fitting.mean_quat_xyzw(q)
    assert m[3] > 0
    np.testing.assert_allclose(m, [0.0, np.sin(0.05), 0.0, np.cos(0.05)], atol=1e-5)


def test_window_pose_uses_only_tracked_samples_inside_the_window():
    t = np.arange(10.0)
    pos = np.column_stack([t, np.zeros(10), np.zeros(10)])
    quat = np.tile([0.0, 0.0, 0.0, 1.0], (10, 1))
    valid = np.ones(10, bool)
    valid[5] = False
    w = fitting.window_pose(t, pos, quat, valid, 3.0, 6.0)  # samples 3, 4, (5), 6
    assert w.n_valid == 3 and w.valid_fraction == pytest.approx(0.75)
    np.testing.assert_allclose(w.position_m, [13.0 / 3.0, 0.0, 0.0])
    empty = fitting.window_pose(t, pos, quat, valid, 20.0, 30.0)
    assert empty.n_valid == 0 and np.isnan(empty.position_m).all()


def test_paper_equals_direct_circulant_on_a_full_factorial_grid_only():
    # On a balanced full grid the servo columns are orthogonal with equal variance, so the
    # mean of each wrapped diagonal of the regression IS the least-squares circulant.
    rng = np.random.default_rng(7)
    theta = grid_deg()
    obs = fitting.lengths_from_coupling(theta, B_HAND, BETA1_MM) + rng.normal(0, 0.3, theta.shape)
    paper = fitting.fit_structure(theta, obs, "paper")
    circ = fitting.fit_structure(theta, obs, "circulant")
    np.testing.assert_allclose(paper.beta0_mm_per_deg, circ.beta0_mm_per_deg, atol=1e-12)
    np.testing.assert_allclose(paper.beta1_mm, circ.beta1_mm, atol=1e-9)
    # Drop states unevenly: the two estimators part.
    keep = rng.random(len(theta)) < 0.6
    keep &= ~((theta[:, 0] == 180.0) & (theta[:, 1] > 0))
    paper = fitting.fit_structure(theta[keep], obs[keep], "paper")
    circ = fitting.fit_structure(theta[keep], obs[keep], "circulant")
    assert np.max(np.abs(paper.beta0_mm_per_deg - circ.beta0_mm_per_deg)) > 1e-4
    assert circ.residuals.pooled_rms_mm <= paper.residuals.pooled_rms_mm + 1e-12
