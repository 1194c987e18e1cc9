"""Creep (hsa_cli.creep): the exact first-order lag for uneven sample spacing, the one
fixed- and free-tau decay fit both users of tau share, the per-state verdict and the robust
combination over states; the twin's creep recovered from a sweep recorded with frames."""

from __future__ import annotations

import math

import numpy as np
import pytest

from hsa_cli import creep


def reference_lag(t, u, tau):
    """The recurrence one sample at a time (the definition the vectorised filter must equal)."""
    t = np.asarray(t, float)
    u = np.asarray(u, float).reshape(len(t), -1)
    y = np.empty_like(u)
    y[0] = u[0]
    for k in range(1, len(t)):
        x = (t[k] - t[k - 1]) / tau
        a = math.exp(-x)
        w = 1.0 - (1.0 - a) / x if x > 0 else 0.0
        y[k] = a * y[k - 1] + (1.0 - a) * u[k - 1] + w * (u[k] - u[k - 1])
    return y


def test_filter_equals_the_recurrence_on_uneven_spacing():
    rng = np.random.default_rng(1)
    t = np.cumsum(rng.uniform(0.001, 0.05, 3000))
    u = rng.normal(100.0, 5.0, (3000, 5))
    y = creep.lag_filter(t, u, 0.3)
    assert y.shape == u.shape
    assert np.allclose(y, reference_lag(t, u, 0.3), rtol=0, atol=1e-9)
    # one column in, one column out
    y1 = creep.lag_filter(t, u[:, 2], 0.3)
    assert y1.shape == (3000,) and np.allclose(y1, y[:, 2], rtol=0, atol=1e-12)


def test_many_blocks_long_gaps_and_repeated_times():
    """A series of thousands of time constants (many blocks), a gap of 1000 tau (one step
    longer than a block) and two samples at one time."""
    rng = np.random.default_rng(2)
    t = np.cumsum(rng.uniform(0.005, 0.02, 200_000))  # ~2500 s: ~8000 tau
    t[50_000:] += 300.0  # a 300 s gap
    t[1000] = t[999]  # equal times
    u = rng.normal(0.0, 1.0, (t.size, 2))
    y = creep.lag_filter(t, u, 0.3)
    assert np.all(np.isfinite(y))
    assert np.allclose(y, reference_lag(t, u, 0.3), rtol=0, atol=1e-9)


def test_a_ramp_is_followed_exactly_tau_behind():
    """tau y' = r t - y, y(0) = 0: y = r (t - tau) + r tau e^(-t/tau), at any spacing."""
    tau, r = 0.3, 2.5
    t = np.concatenate([[0.0], np.sort(np.random.default_rng(3).uniform(0, 5, 400))])
    y = creep.lag_filter(t, r * t, tau)
    exact = r * (t - tau) + r * tau * np.exp(-t / tau)
    assert np.allclose(y, exact, rtol=0, atol=1e-10)


def test_a_step_decays_with_tau():
    tau = 0.25
    t = np.linspace(0.0, 3.0, 301)
    u = np.where(t >= 1.0, 10.0, 0.0)
    u[100] = 0.0  # the step between t = 1.00 and 1.01 (linear in between)
    y = creep.lag_filter(t, u, tau)
    late = t > 1.2
    # after the input settles at 10: 10 - y decays as exp(-(t - t1)/tau)
    ratio = (10.0 - y[late][1:]) / (10.0 - y[late][:-1])
    assert np.allclose(ratio, math.exp(-0.01 / tau), rtol=1e-9)
    assert y[0] == 0.0 and np.all(y[t < 1.0] == 0.0)


def test_segments_start_settled_and_are_independent_and_order_is_free():
    rng = np.random.default_rng(4)
    t = np.cumsum(rng.uniform(0.005, 0.02, 600))
    u = rng.normal(0.0, 1.0, 600)
    seg = np.repeat([0, 1, 2], 200)
    y = creep.lag_filter(t, u, 0.2, seg)
    for s in range(3):
        m = seg == s
        assert y[m][0] == u[m][0]
        assert np.allclose(y[m], creep.lag_filter(t[m], u[m], 0.2), rtol=0, atol=1e-12)
    perm = rng.permutation(600)  # shuffled samples: the same values for each sample
    assert np.allclose(creep.lag_filter(t[perm], u[perm], 0.2, seg[perm]), y[perm], atol=1e-12)


def test_no_creep_and_bad_arguments():
    t, u = np.arange(5.0), np.arange(5.0) ** 2
    assert np.array_equal(creep.lag_filter(t, u, 0.0), u)
    for bad in (-1.0, math.nan, math.inf):
        with pytest.raises(ValueError, match="tau_s"):
            creep.lag_filter(t, u, bad)
    with pytest.raises(ValueError, match="samples"):
        creep.lag_filter(t[:4], u, 0.3)


def decay(tau, n=240, dt=1 / 120, noise=0.15, amp=(4.0, -2.0, 1.0), seed=0):
    rng = np.random.default_rng(seed)
    t = 1000.0 + np.arange(n) * dt
    c = np.array([10.0, -5.0, 120.0])
    x = c + np.outer(np.exp(-(t - t[0]) / tau), amp) + rng.normal(0, noise, (n, 3))
    return t, x


@pytest.mark.parametrize("tau", [0.05, 0.3, 0.8])
def test_fit_decay_recovers_tau_with_an_honest_standard_error(tau):
    errs = []
    for seed in range(20):
        f = creep.fit_decay(*decay(tau, n=int(max(240, 6 * tau * 120)), seed=seed))
        assert f.ok, f
        assert abs(f.tau_s - tau) < 5 * f.se_s
        assert f.noise_mm == pytest.approx(0.15, rel=0.2)
        errs.append((f.tau_s - tau) / f.se_s)
    # standardised errors: mean ~0, sd ~1 (the SE is neither far too small nor too large)
    assert abs(np.mean(errs)) < 0.8 and 0.5 < np.std(errs) < 1.6


def test_fit_decay_refuses_what_is_not_a_decay():
    t, x = decay(0.3, amp=(0.0, 0.0, 0.0))
    f = creep.fit_decay(t, x)
    assert not f.ok and f.reason in ("decay amplitude within the noise", "tau poorly determined")
    f = creep.fit_decay(t[:5], x[:5])
    assert not f.ok and "only 5 samples" in f.reason
    # a straight drift, no decay at all: tau runs to the grid's edge
    f = creep.fit_decay(t, np.outer(t - t[0], [1.0, 0.5, 0.0]))
    assert not f.ok


def test_combine_taus_median_and_robust_se():
    good = [creep.DecayFit(0.3 + 0.01 * k, 0.01, 5.0, 0.1, 200, True) for k in range(-5, 6)]
    bad = [creep.DecayFit(9.0, 1.0, 5.0, 0.1, 200, True)]  # one wild state
    poor = [creep.DecayFit(math.nan, math.nan, 0.1, 0.1, 200, False, "decay within the noise")]
    est = creep.combine_taus(good + bad + poor)
    assert est.n_states == 13 and est.n_used == 12
    assert est.tau_s == pytest.approx(0.305)  # the median: the outlier moves it half a step
    assert est.left_out == {"decay within the noise": 1}
    mad = np.median(np.abs(np.array([f.tau_s for f in good + bad]) - 0.305))
    assert est.se_s == pytest.approx(1.2533 * 1.4826 * mad / math.sqrt(12))
    empty = creep.combine_taus(poor)
    assert empty.n_used == 0 and math.isnan(empty.tau_s)
    assert empty.as_dict()["tau_s"] is None  # unknown is null, not NaN


def test_the_twins_creep_is_recovered_from_a_sweep(tmp_path):
    """The simulated rig's HSAs creep with tau = 0.3 s (configs/sim.toml): the decay after
    each move of a sweep recorded with frames gives it back."""
    from typer.testing import CliRunner

    from hsa_cli.cli.app import app
    from hsa_cli.creep_windows import decay_windows
    from hsa_cli.model import load_rig
    from hsa_cli.recording import read_recording

    out = tmp_path / "s.mcap"
    r = CliRunner().invoke(
        app, ["sweep", "--rig", "sim", "--step", "180", "--log-frames", "all", "-o", str(out), "-q"]
    )
    assert r.exit_code == 0, r.output
    rec = read_recording(out)
    windows = decay_windows(rec, load_rig())
    assert len(windows) == 15  # 16 states, the first has no known previous position
    est = creep.estimate_creep(windows)
    assert est.n_used >= 12
    assert est.tau_s == pytest.approx(0.3, abs=max(4 * est.se_s, 0.01))
    assert est.se_s < 0.01


# ---------------------------------------------------------------------------------------
# One estimator of a decay for both users of tau (hsa fit --creep auto, hsa sweep --settle
# model through hsa_cli.settle_model)


def decay6(tau, n=180, seed=0, noise=(0.15, 0.15, 0.15, 0.05, 0.05, 0.05)):
    """A sweep-like state: 6 coordinates (mm, mm, mm, deg, deg, deg) at 120 Hz, offset far
    from zero (positions in B ~120 mm up), c + A e^(-t/tau) + seeded white noise."""
    rng = np.random.default_rng(seed)
    t = 50.0 + np.arange(n) / 120.0
    c = np.array([3.0, -2.0, 121.0, 0.4, -0.2, 0.1])
    a = np.array([2.5, 1.0, -0.8, 1.5, 0.4, -0.3])
    x = c + np.outer(np.exp(-(t - t[0]) / tau), a) + rng.normal(0, 1, (n, 6)) * noise
    return t, x, c, a, np.asarray(noise)


def test_the_fixed_tau_fit_is_the_least_squares_of_c_plus_a_decay():
    """Against numpy's least squares on [1, e^-(t-t0)/tau], per coordinate, with a large
    offset (the sums are centred) and for a decay over before the window (tau tiny)."""
    t, x, _c, _a, _n = decay6(0.3, seed=1)
    for tau in (0.3, 0.05, 2.0, 1e-4):
        f = creep.fit_fixed_tau(t, x, tau)
        basis = np.column_stack([np.ones(t.size), np.exp(-(t - t[0]) / tau)])
        coef, rss, *_ = np.linalg.lstsq(basis, x, rcond=None)
        assert np.allclose(f.c, coef[0], rtol=0, atol=1e-9)
        assert np.allclose(f.a, coef[1], rtol=0, atol=1e-7)
        assert np.allclose(f.resid_sd, np.sqrt(rss / (t.size - 2)), rtol=1e-7)
        cov = np.linalg.inv(basis.T @ basis)  # c's sd = resid sd * sqrt((B'B)^-1 [0, 0])
        assert np.allclose(f.c_sd, f.resid_sd * math.sqrt(cov[0, 0]), rtol=1e-7)
    # one sample time only: no decay to fit, c is the mean, nothing is NaN
    f = creep.fit_fixed_tau(np.full(10, 3.0), x[:10], 0.3)
    assert np.allclose(f.c, x[:10].mean(axis=0)) and np.all(np.isfinite(f.c_sd))


def test_the_free_fit_profiles_the_fixed_fit_over_the_grid():
    """The free fit's profile is the fixed fit's chi^2 at each grid tau (relative to its
    minimum, in its scale), and its tau lies within one grid step of the best point."""
    t, x, _c, _a, noise = decay6(0.3, seed=2)
    f = creep.fit_free_tau(t, x, noise)
    assert f.profile is not None and f.profile.shape == creep.TAU_GRID_S.shape

    def chi2(tau_s):
        fx = creep.fit_fixed_tau(t, x, tau_s)
        return float(np.sum(fx.resid_sd**2 * (t.size - 2) / noise**2))

    best = int(np.argmin(f.profile))
    assert creep.TAU_GRID_S[best - 1] < f.tau_s < creep.TAU_GRID_S[best + 1]
    assert f.sse <= chi2(creep.TAU_GRID_S[best]) + 1e-9  # the parabola's minimum, below
    G = creep.TAU_GRID_S.size
    for g in (G // 12, best - 1, best + 1, G * 7 // 12, G - 1):
        rel = (chi2(creep.TAU_GRID_S[g]) - chi2(creep.TAU_GRID_S[best])) / f.scale
        assert rel == pytest.approx(f.profile[g], rel=1e-6, abs=1e-6)


@pytest.mark.parametrize("tau", [0.1, 0.3, 1.0])
def test_both_callers_agree_with_the_one_decay_fit(tau):
    """hsa fit --creep auto (creep.fit_decay) and the sweep's predictive settle
    (settle_model.predict_settled, and ModelSettle.learn_from through sm.fit_free_tau) are
    the same fits on the same decay: fit_decay's tau and SE are fit_free_tau's unweighted,
    the sweep's free tau is fit_free_tau's noise-weighted one and its settled pose
    fit_fixed_tau's at the rig's tau. With one noise on the three positions weighted and
    unweighted give one tau, and each recovers the true tau (seeded noise) within its SE."""
    from hsa_cli import settle_model as sm

    assert sm.fit_free_tau is creep.fit_free_tau and sm.fit_fixed_tau is creep.fit_fixed_tau
    assert sm.FreeTauFit is creep.FreeTauFit
    rig = sm.CreepEstimator(min_states=1)
    rig.add_tau(creep.FreeTauFit(tau, 0.01 * tau, 0.0, 100))
    z_fit, z_sweep = [], []
    for seed in range(12):
        t, x, c, _a, noise = decay6(tau, n=int(max(120, 5 * tau * 120)), seed=seed)
        rig.noises.clear()
        rig.add_noise(noise)  # the rig's tracking noise: the state's own
        # hsa fit's caller, on the positions (mm) of the state
        d = creep.fit_decay(t, x[:, :3])
        free_unweighted = creep.fit_free_tau(t, x[:, :3])
        assert d.ok, d
        assert d.tau_s == free_unweighted.tau_s and d.se_s == free_unweighted.tau_sd_s
        # one tracking noise on the three positions: the weights change no tau
        free_weighted = creep.fit_free_tau(t, x[:, :3], noise[:3])
        assert free_weighted.tau_s == pytest.approx(d.tau_s, rel=1e-9)
        # the sweep's caller, on all six coordinates
        p = sm.predict_settled(t, x - x[0], rig)
        free6 = creep.fit_free_tau(t, x - x[0], noise)
        assert p.tau_free is not None and p.tau_free.tau_s == free6.tau_s
        assert p.tau_free.tau_sd_s == free6.tau_sd_s
        assert np.array_equal(p.c, creep.fit_fixed_tau(t, x - x[0], p.tau_s).c)
        assert p.fits and np.allclose(p.c + x[0], c, atol=5 * p.position_sd_mm)
        z_fit.append((d.tau_s - tau) / d.se_s)
        z_sweep.append((free6.tau_s - tau) / free6.tau_sd_s)
    for z in (np.array(z_fit), np.array(z_sweep)):
        assert np.all(np.abs(z) < 4.5) and abs(np.mean(z)) < 1.0, z
