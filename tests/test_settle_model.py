"""The predictive settle's maths (hsa_cli.settle_model) on synthetic decays."""

from __future__ import annotations

import math

import numpy as np
import pytest

from hsa_cli import settle_model as sm
from hsa_cli.rotations import rotation_angle_rad

RATE_HZ = 120.0


def _decay(tau_s, c, a, t_s, noise, seed=0):
    """Samples (N, K) of c + a e^(-t/tau) + white noise (K,) sd."""
    rng = np.random.default_rng(seed)
    c, a, noise = (np.asarray(v, float) for v in (c, a, noise))
    return c + a * np.exp(-t_s[:, None] / tau_s) + rng.normal(0, 1, (len(t_s), len(c))) * noise


T = np.arange(0, 0.4, 1 / RATE_HZ)  # a 0.4 s fit window
C = np.array([1.0, -2.0, 0.5, 0.3, -0.2, 0.1])  # mm, mm, mm, deg, deg, deg
A = np.array([2.5, 1.0, -0.8, 1.5, 0.4, -0.3])
NOISE = np.array([0.15, 0.15, 0.15, 0.05, 0.05, 0.05])


def _creep(tau_s=0.3, noise=NOISE, n=5):
    creep = sm.CreepEstimator(min_states=3)
    for _ in range(n):
        creep.add_tau(sm.FreeTauFit(tau_s, 0.03 * tau_s, 0.0, 100))
        creep.add_noise(noise)
    return creep


def test_fixed_tau_fit_is_exact_without_noise_and_its_sd_is_calibrated():
    fit = sm.fit_fixed_tau(T + 5.0, _decay(0.3, C, A, T, np.zeros(6)), 0.3)
    assert np.allclose(fit.c, C, atol=1e-9) and np.allclose(fit.a, A, atol=1e-9)
    assert np.all(fit.resid_sd < 1e-6) and fit.n == len(T)
    # over many noise draws the spread of c is what c_sd says (within 15 %)
    cs, sds = [], []
    for seed in range(300):
        f = sm.fit_fixed_tau(T, _decay(0.3, C, A, T, NOISE, seed), 0.3)
        cs.append(f.c)
        sds.append(f.c_sd)
    ratio = np.std(cs, axis=0) / np.mean(sds, axis=0)
    assert np.all((ratio > 0.85) & (ratio < 1.15)), ratio
    # a decay already over (tau tiny against the window): c = the mean, no NaN
    f = sm.fit_fixed_tau(T, _decay(0.3, C, A, T, NOISE), 1e-4)
    assert np.all(np.isfinite(f.c_sd))


def test_free_tau_fit_finds_the_time_constant_with_a_calibrated_sd():
    t = np.arange(0, 1.5, 1 / RATE_HZ)
    taus, sds = [], []
    for seed in range(60):
        f = sm.fit_free_tau(t, _decay(0.3, C, A, t, NOISE, seed), NOISE)
        taus.append(f.tau_s)
        sds.append(f.tau_sd_s)
    assert np.median(taus) == pytest.approx(0.3, rel=0.02)
    assert 0.6 < np.std(taus) / np.mean(sds) < 1.5
    # no decay at all: tau is not determined (sd NaN or huge), never "well determined"
    flat = sm.fit_free_tau(t, _decay(0.3, C, 0 * A, t, NOISE), NOISE)
    assert not (math.isfinite(flat.tau_sd_s) and flat.tau_sd_s < 0.25 * flat.tau_s)


def test_creep_estimator_is_robust_and_weighs_states_by_what_they_know():
    creep = sm.CreepEstimator(min_states=3)
    assert not creep.known and math.isnan(creep.tau_s) and creep.noise() is None
    assert not creep.add_tau(sm.FreeTauFit(0.3, 0.2, 0.0, 50))  # sd 67 %: not counted
    assert not creep.add_tau(sm.FreeTauFit(0.3, math.nan, 0.0, 50))  # not taken at all
    assert not creep.known and len(creep.profiles) == 1
    for tau in (0.29, 0.31, 0.30, 0.30, 3.0):  # one odd state
        assert creep.add_tau(sm.FreeTauFit(tau, 0.01, 0.0, 50))
    assert creep.known and creep.tau_s == pytest.approx(0.30, abs=0.003)
    assert creep.tau_sd_s == pytest.approx(0.02 * creep.tau_s)  # the floor
    # weak states add little: a very uncertain one far off barely moves the estimate
    before = creep.tau_s
    assert not creep.add_tau(sm.FreeTauFit(0.6, 0.5, 0.0, 50))
    assert creep.tau_s == pytest.approx(before, abs=0.002)
    creep.add_noise(np.array([0.1, 0.2]))
    creep.add_noise(np.array([0.3, 0.2]))
    creep.add_noise(np.array([np.nan, 9.0]))  # ignored
    assert np.allclose(creep.noise(), [0.2, 0.2])


def test_pose_channels_round_trip():
    rng = np.random.default_rng(4)
    ref_p = np.array([0.1, 0.2, 0.3])
    ref_q = np.array([0.1, 0.2, 0.3, 0.9]) / np.linalg.norm([0.1, 0.2, 0.3, 0.9])
    c = np.concatenate([rng.normal(0, 2, 3), rng.normal(0, 3, 3)])
    pos, q = sm.pose_from_channels(c, ref_p, ref_q)
    back = sm.pose_channels(pos[None], q[None], ref_p, ref_q)[0]
    assert np.allclose(back, c, atol=1e-9)
    assert np.allclose(sm.pose_from_channels(np.zeros(6), ref_p, ref_q)[1], ref_q)
    assert rotation_angle_rad(q[None], ref_q)[0] == pytest.approx(
        math.radians(np.linalg.norm(c[3:]))
    )


def test_difference_noise_ignores_a_smooth_decay():
    t = np.arange(0, 0.5, 1 / RATE_HZ)
    x = _decay(0.3, C, 10 * A, t, NOISE, seed=2)
    assert np.allclose(sm.difference_noise(x), NOISE, rtol=0.3)


def test_prediction_of_a_first_order_decay_is_within_its_uncertainty():
    creep = _creep()
    errs, sds = [], []
    for seed in range(50):
        p = sm.predict_settled(T + 100.0, _decay(0.3, C, A, T, NOISE, seed), creep)
        assert p.fits and p.reason == ""
        errs.append(np.linalg.norm(p.c[:3] - C[:3]))
        sds.append(p.position_sd_mm)
    assert np.median(errs) < np.median(sds) * 1.5  # the uncertainty is honest
    assert np.median(sds) < 0.2


def test_a_linear_drift_is_not_a_first_order_decay():
    creep = _creep()
    t = T
    # the platform keeps creeping at a steady 3 mm/s (no exponential at all)
    x = C + np.outer(t, [3.0, 0, 0, 0, 0, 0]) + _decay(0.3, 0 * C, 0 * A, t, NOISE)
    p = sm.predict_settled(t, x, creep)
    assert not p.fits and "far from the rig's" in p.reason


def test_a_wobble_is_not_a_first_order_decay():
    creep = _creep()
    x = _decay(0.3, C, A, T, NOISE, seed=3)
    x[:, 1] += 1.0 * np.sin(2 * math.pi * 6.0 * T)  # a 6 Hz oscillation of 1 mm
    p = sm.predict_settled(T, x, creep)
    assert not p.fits and "not a first-order decay" in p.reason and "y position" in p.reason


def test_a_decay_with_another_time_constant_falls_back():
    creep = _creep(tau_s=0.3)
    t = np.arange(0, 0.6, 1 / RATE_HZ)
    p = sm.predict_settled(t, _decay(2.0, C, 4 * A, t, NOISE, seed=5), creep)
    assert not p.fits and "far from the rig's 0.3 s" in p.reason
