"""Creep: the HSAs' viscoelastic lag, as a first-order lag on the model's predictions.

A real HSA creeps: after a servo move its length keeps approaching the new static length
for a while (the simulated twin has the same physics: a first-order lag, time constant tau,
on each HSA's free length). The model's ``[creep] tau_s`` says how: the effective lengths
(and yaw) follow the static prediction through a first-order lag in time,

    tau dL_eff/dt = L_static(theta(t)) - L_eff(t),

applied wherever predictions are made on a time series with known sample times (`hsa
evaluate` on a play; `hsa fit --validate` scoring). A single state (`hsa predict`) has no
history: it is taken as settled (L_eff = L_static).

The parts, pure numpy:

* :func:`lag_filter`: the exact discretisation of that lag for uneven sample spacing, with
  the input linear between samples (first-order hold; the servo angles of a run are
  interpolated linearly between servo states too). With a = exp(-dt/tau), x = dt/tau:

      y_k = a y_{k-1} + (1 - a) u_{k-1} + (1 - (1 - a)/x) (u_k - u_{k-1}),

  exact for piecewise-linear u (a ramp u = r t is followed at r (t - tau), exactly).
  Vectorised: within a block of samples spanning at most ``_BLOCK_DECAY`` time constants
  the recurrence is the closed form y_k = e^-(T_k - T_s) (y_s + sum_j e^(T_j - T_s) b_j)
  (T = t / tau, one cumulative sum); blocks carry the exact end value to the next.
  Each segment (a recording) starts settled, y_0 = u_0.
* :func:`fit_fixed_tau` and :func:`fit_free_tau`: THE fits of a decay
  c_k + A_k exp(-(t - t0) / tau) (one tau, per coordinate c_k and A_k), for both users of
  tau (``hsa fit --creep auto`` below, and ``hsa sweep --settle model`` through
  :mod:`hsa_cli.settle_model`). With tau fixed the fit is linear in (c, A): closed-form
  sums. With tau free, variable projection: that closed form on each tau of a log grid
  (``TAU_GRID_S``), the summed (optionally noise-weighted) squared residuals profiled over
  log tau, a parabola through the best three points; the standard error from the
  profile's curvature.
* :func:`fit_decay` and :func:`combine_taus`: tau from sweep states. After a move has
  ended only creep moves the platform, so each coordinate of its position decays with one
  tau; :func:`fit_decay` is the free fit on one state plus the verdict whether the state
  tells tau (amplitude, grid edge, relative SE); the states' estimates are combined by
  their median, with a robust standard error (1.2533 * 1.4826 MAD / sqrt(n)).

:func:`hsa_cli.creep_windows.decay_windows` cuts the decay windows out of a sweep
recording (it reads a Recording, so it lives outside this pure-numpy module).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

# A block of the vectorised filter spans at most this many time constants: e^500 ~ 1e217,
# so e^(T_j - T_s) b_j stays far from overflow for any length in mm.
_BLOCK_DECAY = 500.0

# tau's search grid of the free fit (both callers; the sweep's running estimate sums its
# states' profiles over it): TAU_GRID_N values log-spaced over [TAU_MIN_S, TAU_MAX_S],
# 3.0 % apart. The parabola through the best three points makes the step cheap: halving
# it (512 values) moves hsa fit's median tau on the twin by 1e-4 s, 1/40 of its SE, and
# doubles the cost of every free fit (the sweep runs one per state).
TAU_MIN_S = 0.01
TAU_MAX_S = 20.0
TAU_GRID_N = 256
TAU_GRID_S = np.geomspace(TAU_MIN_S, TAU_MAX_S, TAU_GRID_N)
TAU_GRID_S.flags.writeable = False
# A state's decay is used when its amplitude is at least this many noise SDs, tau lies
# strictly inside the grid and its relative standard error is below MAX_REL_SE.
MIN_AMPLITUDE_SNR = 8.0
MAX_REL_SE = 0.5
MIN_WINDOW_SAMPLES = 12
# The fit starts this long after the move has ended (mocap latency, servo deceleration).
MOVE_MARGIN_S = 0.05


# ---------------------------------------------------------------------------------------
# The lag


def _lag_one(t: np.ndarray, u: np.ndarray, tau_s: float) -> np.ndarray:
    """The lag on one segment: t (n,) increasing s, u (n, K); starts settled."""
    n = t.shape[0]
    y = np.empty_like(u)
    y[0] = u[0]
    if n == 1:
        return y
    T = (t - t[0]) / tau_s
    x = np.diff(T)  # (n-1,) dt / tau >= 0
    one_minus_a = -np.expm1(-x)  # 1 - a, exact for small x
    # w = 1 - (1 - a)/x: x/2 - x^2/6 + x^3/24 for small x (the quotient cancels there)
    small = x < 1e-4
    xs = np.where(small, 1.0, x)
    w = np.where(small, x / 2.0 - x * x / 6.0 + x**3 / 24.0, 1.0 - one_minus_a / xs)
    du = np.diff(u, axis=0)
    b = one_minus_a[:, None] * u[:-1] + w[:, None] * du  # (n-1, K): y_k = a y_{k-1} + b_k
    s = 0
    while s < n - 1:
        # the block: samples s+1 .. e with T_e - T_s <= _BLOCK_DECAY (at least one sample)
        e = int(np.searchsorted(T, T[s] + _BLOCK_DECAY, side="right")) - 1
        e = min(max(e, s + 1), n - 1)
        rel = T[s + 1 : e + 1] - T[s]  # (m,)
        if rel[-1] > _BLOCK_DECAY:  # one step longer than the block: settled there
            y[e] = (1.0 - one_minus_a[e - 1]) * y[s] + b[e - 1]
        else:
            acc = np.cumsum(np.exp(rel)[:, None] * b[s:e], axis=0)
            y[s + 1 : e + 1] = np.exp(-rel)[:, None] * (y[s] + acc)
        s = e
    return y


def lag_filter(
    t_s: np.ndarray,
    u: np.ndarray,
    tau_s: float,
    segment: np.ndarray | None = None,
) -> np.ndarray:
    """First-order lag of ``u`` in time: tau dy/dt = u - y, exactly discretised.

    t_s: (N,) sample times, s (any order within a segment; equal times are fine);
    u: (N,) or (N, K) the static input at those times (e.g. lengths mm, yaw rad);
    tau_s: time constant, s (0: no lag, y = u); segment: (N,) labels of independent series
    (e.g. the recording index); each starts settled at its first sample (y = u there).
    Returns y with u's shape. The input is taken linear between samples (first-order hold).
    """
    u_arr = np.asarray(u, dtype=float)
    t = np.asarray(t_s, dtype=float).ravel()
    flat = u_arr.ndim == 1
    u2 = u_arr[:, None] if flat else u_arr.reshape(u_arr.shape[0], -1)
    if u2.shape[0] != t.size:
        raise ValueError(f"t_s has {t.size} samples, u has {u2.shape[0]}")
    if not (math.isfinite(tau_s) and tau_s >= 0):
        raise ValueError(f"tau_s = {tau_s}, expected a time constant >= 0 s")
    if tau_s == 0 or t.size == 0:
        return u_arr.copy()
    if not np.all(np.isfinite(t)):
        raise ValueError("t_s has non-finite sample times")
    out = np.empty_like(u2)
    if segment is None:
        groups: list[np.ndarray | slice] = [slice(0, t.size)]
    else:
        seg = np.asarray(segment).ravel()
        if seg.size != t.size:
            raise ValueError(f"segment has {seg.size} labels, expected {t.size}")
        groups = []
        for g in np.unique(seg):
            idx = np.flatnonzero(seg == g)
            contiguous = idx[-1] - idx[0] + 1 == idx.size  # the usual: one recording's rows
            groups.append(slice(int(idx[0]), int(idx[-1]) + 1) if contiguous else idx)
    for sel in groups:
        ti = t[sel]
        if np.all(ti[1:] >= ti[:-1]):  # in time order already (the usual): no reordering
            out[sel] = _lag_one(ti, u2[sel], float(tau_s))
            continue
        idx = np.arange(t.size)[sel]
        order = np.argsort(ti, kind="stable")
        sorted_idx = idx[order]
        out[sorted_idx] = _lag_one(ti[order], u2[sorted_idx], float(tau_s))
    return out[:, 0] if flat else out.reshape(u_arr.shape)


# ---------------------------------------------------------------------------------------
# The decay c + A exp(-(t - t0)/tau): one fixed-tau fit and one free-tau fit, for both
# callers (hsa fit --creep auto here, hsa sweep --settle model in hsa_cli.settle_model)


@dataclass(frozen=True)
class FixedTauFit:
    """c + A exp(-(t - t0)/tau) fitted per coordinate with tau fixed: c, a, c_sd, resid_sd
    (K,) in the coordinates' units (c_sd the standard error of c, resid_sd the residual
    sd, N - 2 dof); tau_s the time constant used, s; n samples."""

    c: np.ndarray
    a: np.ndarray
    c_sd: np.ndarray
    resid_sd: np.ndarray
    tau_s: float
    n: int


@dataclass(frozen=True)
class FreeTauFit:
    """tau free: its value and standard error (s; sd NaN when not determined: the best
    tau at an end of the grid, or a profile not convex there), the weighted sum of squared
    residuals (chi^2 with the weights given; plain RSS in the coordinates' units without
    them) at the best tau, the number of samples, and the scale of chi^2 (its reduced value
    at the best tau; at least 1 when the noise was given)."""

    tau_s: float
    tau_sd_s: float
    sse: float
    n: int
    scale: float = 1.0
    # the profile (G,) over the grid fitted on (TAU_GRID_S by default): chi^2 / scale
    # minus its minimum
    profile: np.ndarray | None = None


def _linear_fits(e: np.ndarray, x: np.ndarray):
    """The least squares of x (N, K) on [1, e_g] for every basis row e_g of e (G, N), in
    closed form from sums (x centred on its mean first, so that large offsets such as a
    position 120 mm up do not cancel in the sums).

    Returns c, a, sse (G, K) in x's units, ok (G,) (False where the basis is (nearly)
    constant: there c = the mean and a = 0) and var_c (G,), the variance of c per unit
    residual variance."""
    n = float(x.shape[0])
    mean = x.mean(axis=0)
    xc = x - mean
    se, see = e.sum(axis=1), np.einsum("gn,gn->g", e, e)
    sx, sxx = xc.sum(axis=0), (xc * xc).sum(axis=0)
    sex = e @ xc  # (G, K)
    det = n * see - se * se  # (G,)
    ok = det > 1e-9 * np.maximum(n * see, 1e-300)
    d = np.where(ok, det, 1.0)
    a = np.where(ok[:, None], (n * sex - se[:, None] * sx) / d[:, None], 0.0)
    c = (sx - a * se[:, None]) / n  # the normal equation of c (the mean where a = 0)
    # at the least squares the residuals r satisfy sum r = sum r e = 0: RSS = sum r x
    sse = sxx - c * sx - a * sex
    var_c = np.where(ok, see / d, 1.0 / n)
    return c + mean, a, np.maximum(sse, 0.0), ok, var_c


def fit_fixed_tau(t_s: np.ndarray, x: np.ndarray, tau_s: float) -> FixedTauFit:
    """The linear fit of c + A exp(-(t - t[0])/tau) per coordinate; t_s (N,) s, x (N, K)
    (or (N,)), tau_s s. ``c_sd`` is the standard error of c from the residual spread
    (N - 2 dof); a decay already over at t[0] (tau tiny against the window) fits c = the
    mean of the later samples, a basis that does not change (no time span) c = the mean."""
    t = np.asarray(t_s, dtype=float).ravel()
    x2 = np.asarray(x, dtype=float).reshape(t.size, -1)
    e = np.exp(-(t - t[0]) / max(float(tau_s), 1e-9))[None, :]
    c, a, sse, ok, var_c = _linear_fits(e, x2)
    dof = max(t.size - (2 if ok[0] else 1), 1)
    resid_sd = np.sqrt(sse[0] / dof)
    return FixedTauFit(c[0], a[0], resid_sd * math.sqrt(var_c[0]), resid_sd, float(tau_s), t.size)


def _parabola(prof: np.ndarray, log_tau: np.ndarray) -> tuple[int, float, float]:
    """The lowest grid point g of a chi^2 profile over log tau, the parabola's minimum as
    an offset u in grid steps (clipped to +-1) and its curvature per (log tau)^2; u and
    the curvature NaN when the minimum is at an end or the profile is not convex there."""
    g = int(np.argmin(prof))
    if g == 0 or g == len(prof) - 1:
        return g, math.nan, math.nan
    y0, y1, y2 = prof[g - 1], prof[g], prof[g + 1]
    h = log_tau[1] - log_tau[0]
    curv = (y0 - 2 * y1 + y2) / (h * h)
    if not curv > 0:
        return g, math.nan, math.nan
    return g, float(np.clip(0.5 * (y0 - y2) / (y0 - 2 * y1 + y2), -1.0, 1.0)), float(curv)


def profile_minimum(prof: np.ndarray, tau_grid_s: np.ndarray = TAU_GRID_S) -> tuple[float, float]:
    """(tau s, sd s) at the minimum of a chi^2 profile (G,) over ``tau_grid_s`` (G,),
    log-spaced: a parabola in log tau through the lowest point and its neighbours, the sd
    by the chi^2 + 1 rule; NaN sd when the minimum is at an end or the profile is not
    convex there. The free fit's step, and the sweep's on its summed profiles."""
    log_tau = np.log(np.asarray(tau_grid_s, dtype=float))
    g, u, curv = _parabola(prof, log_tau)
    if math.isnan(u):
        return float(math.exp(log_tau[g])), math.nan
    tau = math.exp(log_tau[g] + u * (log_tau[1] - log_tau[0]))
    return tau, tau * math.sqrt(2.0 / curv)


def fit_free_tau(
    t_s: np.ndarray,
    x: np.ndarray,
    noise: np.ndarray | None = None,
    tau_grid_s: np.ndarray = TAU_GRID_S,
) -> FreeTauFit:
    """One tau shared by all coordinates of x (N, K) (or (N,)) at times t_s (N,) s, by
    variable projection: for each tau of the log-spaced ``tau_grid_s`` (G,) s the closed-form
    (c, A) of every coordinate (:func:`fit_fixed_tau`'s sums), the squared residuals summed
    over the coordinates, each weighted by 1/noise^2 (noise (K,) in x's units); the
    minimum of that profile refined by a parabola in log tau. The standard error comes from
    the profile's curvature (chi^2 + 1 rule: d2 chi^2 / d(log tau)^2 = 2 / var(log tau),
    the same as the Gauss-Newton one to first order).

    ``noise`` given (the sweep: the rig's tracking noise): chi^2 is in its units and scaled
    by the reduced chi^2 only when that is above 1 (more scatter than the noise widens the
    sd, a lucky quiet window never narrows it). ``noise`` None (hsa fit: positions of equal
    noise, its size unknown): unit weights, and the residual variance estimated from the
    fit sets the scale (the usual sigma^2 = RSS / dof)."""
    t = np.asarray(t_s, dtype=float).ravel()
    x2 = np.asarray(x, dtype=float).reshape(t.size, -1)
    k = x2.shape[1]
    if noise is not None:
        x2 = x2 / np.maximum(np.asarray(noise, dtype=float), 1e-9)
    grid = np.asarray(tau_grid_s, dtype=float)
    log_tau = np.log(grid)
    e = np.exp(-(t - t[0])[None, :] / grid[:, None])  # (G, N)
    _c, _a, sse, _ok, _v = _linear_fits(e, x2)
    prof = sse.sum(axis=1)  # (G,)
    g, u, curv = _parabola(prof, log_tau)
    dof = max(t.size * k - (2 * k + 1), 1)
    reduced = float(prof[g]) / dof
    scale = max(reduced, 1.0) if noise is not None else max(reduced, 1e-300)
    rel = (prof - prof[g]) / scale
    if math.isnan(u):  # at an end of the grid, or not convex there: tau undetermined
        return FreeTauFit(float(grid[g]), math.nan, float(prof[g]), t.size, scale, rel)
    y0, y1, y2 = prof[g - 1], prof[g], prof[g + 1]
    tau = math.exp(log_tau[g] + u * (log_tau[1] - log_tau[0]))
    sse_min = float(y1 - 0.25 * (y0 - y2) * u)  # the parabola's minimum
    sd_log = math.sqrt(2.0 * scale / curv)
    return FreeTauFit(tau, tau * sd_log, min(sse_min, float(y1)), t.size, scale, rel)


# ---------------------------------------------------------------------------------------
# tau from a sweep recording's decays (hsa fit --creep auto)


@dataclass(frozen=True)
class DecayFit:
    """One state's decay c + A exp(-(t - t0)/tau) fitted to its positions (n, K).

    tau_s and se_s (s); amplitude_mm = |A| at t0 (the window's first sample); noise_mm =
    the residual SD per coordinate; ok and why not (reason, "" when ok)."""

    tau_s: float
    se_s: float
    amplitude_mm: float
    noise_mm: float
    n: int
    ok: bool
    reason: str = ""


def fit_decay(t_s: np.ndarray, x: np.ndarray, tau_grid_s: np.ndarray = TAU_GRID_S) -> DecayFit:
    """Fit c_k + A_k exp(-(t - t0)/tau) (one tau, per coordinate c_k and A_k) to positions
    x (n, K) mm at times t_s (n,) s, t0 = t_s[0]: :func:`fit_free_tau` without weights
    (the position coordinates share one tracking noise; its SD is estimated from the
    residuals), then the verdict whether the state tells tau (module docstring)."""
    t = np.asarray(t_s, dtype=float).ravel()
    x2 = np.asarray(x, dtype=float).reshape(t.size, -1)
    n, k = x2.shape
    nan = math.nan
    if n < MIN_WINDOW_SAMPLES:
        return DecayFit(nan, nan, nan, nan, n, False, f"only {n} samples after the move")
    if not np.ptp(t) > 0:
        return DecayFit(nan, nan, nan, nan, n, False, "the samples span no time")
    free = fit_free_tau(t, x2, None, tau_grid_s)
    sigma = math.sqrt(free.sse / (n * k - (2 * k + 1)))
    amp = float(np.linalg.norm(fit_fixed_tau(t, x2, free.tau_s).a))
    g = int(np.argmin(free.profile)) if free.profile is not None else 0
    if g == 0 or g == len(tau_grid_s) - 1:
        return DecayFit(free.tau_s, nan, amp, sigma, n, False, "tau at the edge of the search grid")
    tau, se = free.tau_s, free.tau_sd_s
    if not (math.isfinite(sigma) and amp >= MIN_AMPLITUDE_SNR * sigma):
        return DecayFit(tau, se, amp, sigma, n, False, "decay amplitude within the noise")
    if not (math.isfinite(se) and se <= MAX_REL_SE * tau):
        return DecayFit(tau, se, amp, sigma, n, False, "tau poorly determined")
    return DecayFit(tau, se, amp, sigma, n, True)


@dataclass(frozen=True)
class CreepEstimate:
    """tau from a sweep: the median of the states' decay fits and its robust standard
    error; n_states windows tried, n_used fitted well; spread_s = 1.4826 MAD (the
    states' scatter); left_out counts the reasons of the others."""

    tau_s: float
    se_s: float
    spread_s: float
    n_states: int
    n_used: int
    left_out: dict[str, int] = field(default_factory=dict)

    def as_dict(self) -> dict[str, Any]:
        """Plain data; an unknown number (NaN) is None."""

        def num(x: float) -> float | None:
            return float(x) if math.isfinite(x) else None

        return {
            "tau_s": num(self.tau_s),
            "se_s": num(self.se_s),
            "spread_s": num(self.spread_s),
            "n_states": self.n_states,
            "n_used": self.n_used,
            "left_out": dict(self.left_out),
        }


def combine_taus(fits: list[DecayFit]) -> CreepEstimate:
    """The median tau of the fits that are ok, with its robust standard error
    1.2533 * 1.4826 MAD / sqrt(n) (NaN with fewer than 3 usable states).

    Not the sweep's rule (:class:`hsa_cli.settle_model.CreepEstimator`: the minimum of
    the states' summed, clipped chi^2 profiles, sd floored at 2 %), on purpose: ``hsa fit``
    has every state of the recording at once, each decay up to the next command, and
    reports tau once, so it takes the plain robust location of the per-state values, an
    uncertainty from their actual scatter (no floor, no noise model) and the count of the
    states left out and why. The sweep needs an estimate after its first few states,
    updated state by state, with an sd to propagate into each prediction. On the same
    windows the two agree (the twin's 256-state sweep: 0.2980 s either way)."""
    left: dict[str, int] = {}
    for f in fits:
        if not f.ok:
            left[f.reason] = left.get(f.reason, 0) + 1
    taus = np.array([f.tau_s for f in fits if f.ok], dtype=float)
    n = int(taus.size)
    if n == 0:
        return CreepEstimate(math.nan, math.nan, math.nan, len(fits), 0, left)
    med = float(np.median(taus))
    spread = float(1.4826 * np.median(np.abs(taus - med))) if n > 1 else math.nan
    se = 1.2533 * spread / math.sqrt(n) if n >= 3 else math.nan
    return CreepEstimate(med, se, spread, len(fits), n, left)


# ---------------------------------------------------------------------------------------
# Decay windows of a sweep recording


@dataclass(frozen=True)
class DecayWindow:
    """The frames of one settled state after its move ended: times (n,) s and platform
    positions in frame B (n, 3) mm."""

    index: int
    time_s: np.ndarray
    position_mm: np.ndarray


def move_end_s(state: dict[str, Any], previous_theta_deg: np.ndarray, speed_rpm: float) -> float:
    """When the state's move ended: the Maestro's "still" (``t_still_s``), or, when the
    Maestro did not limit the speed (it reports "still" at once then), the command time
    plus the largest angle step at ``speed_rpm`` (the servo's own top speed)."""
    theta = np.asarray(state["theta_deg"], dtype=float)
    step = float(np.max(np.abs(theta - previous_theta_deg)))
    t_start = float(state["t_start_s"])
    t_still = float(state.get("t_still_s") or t_start)
    return max(t_still, t_start + step / (speed_rpm * 6.0))


def estimate_creep(windows: list[DecayWindow]) -> CreepEstimate:
    """tau from decay windows: :func:`fit_decay` on each, :func:`combine_taus` over all."""
    return combine_taus([fit_decay(w.time_s, w.position_mm) for w in windows])
