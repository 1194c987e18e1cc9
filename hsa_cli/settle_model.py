"""Predictive settle: a state's settled pose from the early creep decay (issue 15).

After the Maestro reports the servos still, the HSAs keep creeping towards their new
length (a first-order lag in the HSA material: the twin's ``creep_time_constant_s``, a
real rig's own). To first order each pose coordinate then decays as

    x_k(t) = c_k + A_k * exp(-(t - t0) / tau)        t >= t0, k = 1..K (K = 6)

with ONE time constant ``tau`` per rig (the material's), per-state offsets ``c_k`` (the
settled pose, what a sweep wants) and amplitudes ``A_k``. The coordinates are the
platform position in mm and its rotation vector in deg, both relative to a reference
sample of the state (:func:`pose_channels`).

* :func:`fit_fixed_tau` - with ``tau`` known the fit is linear in (c, A) per coordinate:
  closed-form sums, no iteration. It also gives the standard error of each ``c_k``, and
  with the uncertainty of ``tau`` propagated (the c of tau +- sd), the uncertainty of the
  predicted settled pose.
* :func:`fit_free_tau` - ``tau`` free (one shared value): the profile of the summed
  squared residuals over a log-spaced grid of tau, refined by a parabola; with its
  standard error from the profile's curvature. Used to learn the rig's tau from the first
  states (long decays) and to check every state's decay against the rig's.
* :class:`CreepEstimator` - the rig's running estimate of tau (the minimum of the summed
  chi^2 profiles of the states so far, with its standard error) and of the mocap noise
  per coordinate (median of each state's second-difference noise).
* :func:`predict_settled` - one decision: the estimate, its uncertainty, and whether the
  decay fits (else the reason to fall back to waiting).

All pure numpy; times in s, positions in mm, rotations in deg unless named otherwise.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field

import numpy as np

from hsa_cli.rotations import quat_multiply, rotvec_relative

# The tau grid of the free fit is TAU_GRID_N values log-spaced over [TAU_MIN_S, TAU_MAX_S].
TAU_MIN_S = 0.02
TAU_MAX_S = 20.0
TAU_GRID_N = 256

# A per-state tau feeds the rig's estimate only when determined to this relative sd.
TAU_WELL_DETERMINED = 0.25
# A state's tau differs from the rig's when outside [tau/F, tau*F] and significantly so.
TAU_FAR_FACTOR = 2.0
# The decay does not fit when the residual sd exceeds the noise by this factor (per
# coordinate; the noise is the rig's first-difference noise, see CreepEstimator).
RESIDUAL_FACTOR = 1.6
# ... and the rig's tau is rejected for the state's own when the chi^2 difference of the
# two fits exceeds this (3 sd for one parameter).
LIKELIHOOD_RATIO_LIMIT = 9.0
# A state's chi^2 profile over tau is clipped at this (5 sd) in the rig's running sum.
PROFILE_CLIP = 25.0


# ---------------------------------------------------------------------------------------
# Coordinates


def pose_channels(
    position_m: np.ndarray, quat_xyzw: np.ndarray, ref_position_m: np.ndarray, ref_quat_xyzw
) -> np.ndarray:
    """Pose samples as the model's coordinates: (N, 6) = position relative to
    ``ref_position_m`` (3,) in mm, rotation vector of ``ref^-1 q`` in deg.

    position_m (N, 3), quat_xyzw (N, 4) (valid samples only)."""
    pos = (np.asarray(position_m, float) - np.asarray(ref_position_m, float)) * 1000.0
    rot = np.degrees(rotvec_relative(ref_quat_xyzw, np.asarray(quat_xyzw, float)))
    return np.hstack([pos, rot])


def pose_from_channels(
    c: np.ndarray, ref_position_m: np.ndarray, ref_quat_xyzw: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """The inverse of :func:`pose_channels` for one point c (6,): (position_m (3,),
    quat_xyzw (4,)) = (ref + c[:3] mm, ref * exp(c[3:] deg))."""
    c = np.asarray(c, float)
    pos = np.asarray(ref_position_m, float) + c[:3] / 1000.0
    v = np.radians(c[3:])
    angle = float(np.linalg.norm(v))
    if angle < 1e-12:
        dq = np.array([0.0, 0.0, 0.0, 1.0])
    else:
        dq = np.concatenate([np.sin(angle / 2) * v / angle, [np.cos(angle / 2)]])
    q = quat_multiply(np.asarray(ref_quat_xyzw, float), dq)
    q = q / np.linalg.norm(q)
    return pos, q * (1.0 if q[3] >= 0 else -1.0)


def difference_noise(x: np.ndarray) -> np.ndarray:
    """Robust white-noise sd per coordinate (K,) of samples x (N, K) from their second
    differences (1.4826 * median |x[i-1] - 2 x[i] + x[i+1]| / sqrt 6): a smooth decay
    barely moves it (2.5 mm at tau 0.3 s, 120 Hz: 0.002 mm per second difference), so it
    measures the tracking noise even while the platform creeps. NaN with < 4 samples."""
    x = np.asarray(x, float)
    if len(x) < 4:
        return np.full(x.shape[1], np.nan)
    d2 = x[2:] - 2.0 * x[1:-1] + x[:-2]
    return 1.4826 * np.median(np.abs(d2), axis=0) / math.sqrt(6.0)


# ---------------------------------------------------------------------------------------
# Fits


@dataclass(frozen=True)
class DecayFit:
    """c + A exp(-(t - t0)/tau) fitted per coordinate: c, a, c_sd, resid_sd (K,) in the
    coordinates' units; tau_s the time constant used; n samples."""

    c: np.ndarray
    a: np.ndarray
    c_sd: np.ndarray
    resid_sd: np.ndarray
    tau_s: float
    n: int


def _sums(t_s: np.ndarray, x: np.ndarray, e: np.ndarray):
    """Sums for the linear fits on basis rows e (G, N): n, Se (G,), See (G,), Sx (K,),
    Sex (G, K), Sxx (K,)."""
    n = float(len(t_s))
    return n, e.sum(axis=1), (e * e).sum(axis=1), x.sum(axis=0), e @ x, (x * x).sum(axis=0)


def _solve(n, se, see, sx, sex, sxx):
    """Least-squares (c, a, sse) per basis row and coordinate (G, K); rows whose basis is
    (nearly) constant fall back to c = mean, a = 0."""
    det = n * see - se * se  # (G,)
    ok = det > 1e-9 * np.maximum(n * see, 1e-300)
    d = np.where(ok, det, 1.0)[:, None]
    c = np.where(ok[:, None], (see[:, None] * sx - se[:, None] * sex) / d, sx / n)
    a = np.where(ok[:, None], (n * sex - se[:, None] * sx) / d, 0.0)
    # sse = sum (x - c - a e)^2 expanded
    sse = (
        sxx - 2 * c * sx - 2 * a * sex + n * c * c + 2 * c * a * se[:, None] + a * a * see[:, None]
    )
    return c, a, np.maximum(sse, 0.0), ok, det


def fit_fixed_tau(t_s: np.ndarray, x: np.ndarray, tau_s: float) -> DecayFit:
    """The linear fit of c + A exp(-(t - t[0])/tau) per coordinate; t_s (N,) s, x (N, K).

    ``c_sd`` is the standard error of c from the residual spread (N - 2 dof); a decay
    already over at t[0] (tau tiny against the window) fits c = mean."""
    t = np.asarray(t_s, float)
    x = np.asarray(x, float)
    e = np.exp(-(t - t[0]) / max(tau_s, 1e-9))[None, :]
    n, se, see, sx, sex, sxx = _sums(t, x, e)
    c, a, sse, ok, det = _solve(n, se, see, sx, sex, sxx)
    dof = max(len(t) - (2 if ok[0] else 1), 1)
    resid_sd = np.sqrt(sse[0] / dof)
    var_c = see[0] / det[0] if ok[0] else 1.0 / n
    return DecayFit(c[0], a[0], resid_sd * math.sqrt(var_c), resid_sd, float(tau_s), len(t))


@dataclass(frozen=True)
class FreeTauFit:
    """tau free: its value and standard error (s; sd NaN when not determined: the best
    tau at an end of the grid, or a flat profile), the weighted sum of squared residuals
    (chi^2 with the weights given) at the best tau, the number of samples, and the scale
    of chi^2 (its reduced value at the best tau, at least 1)."""

    tau_s: float
    tau_sd_s: float
    sse: float
    n: int
    scale: float = 1.0
    # the profile (TAU_GRID_N,) over tau_grid_s(): chi^2 / scale minus its minimum
    profile: np.ndarray | None = None


def tau_grid_s() -> np.ndarray:
    """The tau values (TAU_GRID_N,) s the free fit profiles over (log-spaced)."""
    return np.exp(np.linspace(math.log(TAU_MIN_S), math.log(TAU_MAX_S), TAU_GRID_N))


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
    if curv <= 0:
        return g, math.nan, math.nan
    return g, float(np.clip(0.5 * (y0 - y2) / (y0 - 2 * y1 + y2), -1.0, 1.0)), float(curv)


def _profile_minimum(prof: np.ndarray) -> tuple[float, float]:
    """(tau s, sd s) at the minimum of a chi^2 profile over tau_grid_s() (parabola in log
    tau through the lowest point and its neighbours; sd by the chi^2 + 1 rule); NaN sd
    when the minimum is at an end or the profile is flat there."""
    log_tau = np.log(tau_grid_s())
    g, u, curv = _parabola(prof, log_tau)
    if math.isnan(u):
        return float(math.exp(log_tau[g])), math.nan
    tau = math.exp(log_tau[g] + u * (log_tau[1] - log_tau[0]))
    return tau, tau * math.sqrt(2.0 / curv)


def fit_free_tau(
    t_s: np.ndarray, x: np.ndarray, noise: np.ndarray, tau_bounds_s=(TAU_MIN_S, TAU_MAX_S)
) -> FreeTauFit:
    """One shared tau for all coordinates, by profiling: for each tau of a log grid the
    per-coordinate linear fits, summed squared residuals weighted by 1/noise^2 (K,);
    the minimum refined by a parabola in log tau. The standard error comes from the
    profile's curvature (chi^2 + 1 rule, the weights scaled so the best fit's reduced
    chi^2 is at least 1). t_s (N,) s, x (N, K)."""
    t = np.asarray(t_s, float)
    w = 1.0 / np.maximum(np.asarray(noise, float), 1e-9)
    x = np.asarray(x, float) * w
    lo, hi = tau_bounds_s
    log_tau = np.linspace(math.log(lo), math.log(hi), TAU_GRID_N)
    e = np.exp(-(t - t[0])[None, :] / np.exp(log_tau)[:, None])
    sums = _sums(t, x, e)
    _c, _a, sse, _ok, _det = _solve(*sums)
    prof = sse.sum(axis=1)  # (G,)
    g, u, curv = _parabola(prof, log_tau)
    n_par = 2 * x.shape[1] + 1
    dof = max(len(t) * x.shape[1] - n_par, 1)
    scale = max(prof[g] / dof, 1.0)  # chi^2 units when the noise is right
    rel = (prof - prof[g]) / scale
    if math.isnan(u):  # at an end of the grid, or not convex there: tau undetermined
        tau_g = float(math.exp(log_tau[g]))
        return FreeTauFit(tau_g, math.nan, float(prof[g]), len(t), scale, rel)
    y0, y1, y2 = prof[g - 1], prof[g], prof[g + 1]
    tau = math.exp(log_tau[g] + u * (log_tau[1] - log_tau[0]))
    sse_min = float(y1 - 0.25 * (y0 - y2) * u)  # the parabola's minimum
    sd_log = math.sqrt(2.0 * scale / curv)  # d2(chi2)/d(log tau)^2 = 2 / var(log tau)
    return FreeTauFit(tau, tau * sd_log, min(sse_min, float(y1)), len(t), scale, rel)


# ---------------------------------------------------------------------------------------
# The rig's running estimate


@dataclass
class CreepEstimator:
    """The rig's creep time constant and tracking noise, learnt as the sweep goes.

    ``add_tau`` takes a state's free fit (a decay that fitted); the rig's tau is the
    minimum of the SUM of the last ``keep`` states' chi^2 profiles over tau (each in its
    own chi^2 units, clipped at PROFILE_CLIP), so every state adds what it knows, a long
    decay much, a short or small one little, and an odd state cannot outvote the rest; its
    sd by the chi^2 + 1 rule on the sum, floored at 2 % of tau (the
    first-order model is not exact). A fit without a profile counts as a parabola from
    its tau and sd. ``known`` once ``min_states`` states with a well-determined tau of
    their own (sd below TAU_WELL_DETERMINED of it) are in. ``add_noise`` takes a state's
    second-difference noise (K,); the rig noise is the per-coordinate median.
    """

    min_states: int = 3
    keep: int = 400
    taus: list = field(default_factory=list)  # the well-determined per-state taus, s
    profiles: deque = field(default_factory=lambda: deque(maxlen=400))
    noises: deque = field(default_factory=lambda: deque(maxlen=101))
    _cache: tuple[float, float] | None = None
    _noise_cache: np.ndarray | None = None

    def add_tau(self, fit: FreeTauFit) -> bool:
        """Take a state's free fit; returns whether its tau was well determined."""
        if not (math.isfinite(fit.tau_sd_s) and TAU_MIN_S < fit.tau_s < TAU_MAX_S):
            return False
        prof = fit.profile
        if prof is None:
            log_tau = np.log(tau_grid_s())
            prof = ((log_tau - math.log(fit.tau_s)) / (fit.tau_sd_s / fit.tau_s)) ** 2
        if self.profiles.maxlen != self.keep:
            self.profiles = deque(self.profiles, maxlen=self.keep)
        # clipped: beyond 5 sd a state says "not here" but no louder (one odd state
        # cannot outvote the others)
        self.profiles.append(np.minimum(np.asarray(prof, float), PROFILE_CLIP))
        self._cache = None
        good = fit.tau_sd_s < TAU_WELL_DETERMINED * fit.tau_s
        if good:
            self.taus.append(fit.tau_s)
        return good

    def add_noise(self, noise: np.ndarray) -> None:
        if np.all(np.isfinite(noise)):
            self.noises.append(np.asarray(noise, float))
            self._noise_cache = None

    def _estimate(self) -> tuple[float, float]:
        if self._cache is None:
            if not self.profiles:
                self._cache = (math.nan, math.nan)
            else:
                tau, sd = _profile_minimum(np.sum(np.stack(self.profiles), axis=0))
                self._cache = (tau, max(sd, 0.02 * tau) if math.isfinite(sd) else math.nan)
        return self._cache

    @property
    def known(self) -> bool:
        return len(self.taus) >= self.min_states and math.isfinite(self._estimate()[1])

    @property
    def tau_s(self) -> float:
        return self._estimate()[0]

    @property
    def tau_sd_s(self) -> float:
        return self._estimate()[1]

    def noise(self) -> np.ndarray | None:
        """Per-coordinate tracking noise (K,), or None before any state."""
        if self._noise_cache is None and self.noises:
            self._noise_cache = np.median(np.stack(self.noises), axis=0)
        return self._noise_cache


# ---------------------------------------------------------------------------------------
# One decision


@dataclass(frozen=True)
class SettlePrediction:
    """The outcome of :func:`predict_settled` for one window of one state.

    c (6,) the settled pose (coordinates of :func:`pose_channels`); position_sd_mm and
    rotation_sd_deg the uncertainty of c (norm of the three per-axis sds, with tau's
    uncertainty propagated); fits: whether the decay is first order with the rig's tau;
    reason: why not (empty if it fits); tau_s, tau_sd_s the rig's values used; tau_free
    the state's own free fit (None when not determined); resid_sd (6,); rate (the
    position and rotation drift left at the window's end, mm/s and deg/s)."""

    c: np.ndarray
    position_sd_mm: float
    rotation_sd_deg: float
    fits: bool
    reason: str
    tau_s: float
    tau_sd_s: float
    tau_free: FreeTauFit | None
    resid_sd: np.ndarray
    n: int
    position_rate_mm_s: float
    rotation_rate_deg_s: float


def predict_settled(
    t_s: np.ndarray, x: np.ndarray, creep: CreepEstimator, *, checks: bool = True
) -> SettlePrediction:
    """The settled pose from a window of one state's decay: t_s (N,) s (the window's
    first sample is t0), x (N, 6) (:func:`pose_channels`), the rig's ``creep`` (known).

    ``checks=False`` skips the free fit and the checks below (``fits`` True, no tau_free):
    the cheap estimate and uncertainty alone, for deciding whether to look closer yet.

    Falls back (``fits`` False, with the reason) when the residuals are above the noise
    (not a first-order decay), or the state's own tau is well determined and far from the
    rig's (outside a factor TAU_FAR_FACTOR, and the rig's tau rejected by the chi^2 ratio
    of the two fits at LIKELIHOOD_RATIO_LIMIT)."""
    t = np.asarray(t_s, float)
    x = np.asarray(x, float)
    tau, tau_sd = creep.tau_s, creep.tau_sd_s
    fit = fit_fixed_tau(t, x, tau)
    noise_state = difference_noise(x)
    rig_noise = creep.noise()
    noise = rig_noise if rig_noise is not None else noise_state
    # the c of tau -/+ sd: how much tau's uncertainty moves the prediction
    lo = fit_fixed_tau(t, x, max(tau - tau_sd, 1e-3)).c
    hi = fit_fixed_tau(t, x, tau + tau_sd).c
    # the larger of the residual spread and the rig's noise: a lucky quiet window must
    # not look more certain than the tracking allows
    c_sd = fit.c_sd * np.maximum(1.0, noise / np.maximum(fit.resid_sd, 1e-12))
    sd = np.sqrt(c_sd**2 + (0.5 * (hi - lo)) ** 2)
    e_end = math.exp(-(t[-1] - t[0]) / tau)
    rate = np.abs(fit.a) * e_end / tau
    if not checks:
        return SettlePrediction(
            fit.c,
            float(np.linalg.norm(sd[:3])),
            float(np.linalg.norm(sd[3:])),
            True,
            "",
            tau,
            tau_sd,
            None,
            fit.resid_sd,
            fit.n,
            float(np.linalg.norm(rate[:3])),
            float(np.linalg.norm(rate[3:])),
        )
    free = fit_free_tau(t, x, noise)
    tau_free = free if math.isfinite(free.tau_sd_s) else None
    # the likelihood ratio of the rig's tau against the state's best: rejected at about
    # 3 sd (also when the best is "no decay at all", a straight drift, at the grid's end
    # where tau has no sd)
    w = 1.0 / np.maximum(noise, 1e-9) ** 2
    chi2_rig = float((fit.resid_sd**2 * max(fit.n - 2, 1) * w).sum())
    delta = (chi2_rig - free.sse) / free.scale
    far = not (tau / TAU_FAR_FACTOR <= free.tau_s <= tau * TAU_FAR_FACTOR)
    ratio = fit.resid_sd / np.maximum(noise, 1e-9)
    reason = ""
    if far and delta > LIKELIHOOD_RATIO_LIMIT:
        bound = f"sd {free.tau_sd_s:.2g} s" if tau_free is not None else "not bounded"
        reason = (
            f"decay time constant {free.tau_s:.3g} s ({bound}) is far from the rig's {tau:.3g} s"
        )
    elif np.any(ratio > RESIDUAL_FACTOR):
        k = int(np.argmax(ratio))
        unit = "mm" if k < 3 else "deg"
        reason = (
            f"not a first-order decay: residual sd {fit.resid_sd[k]:.3g} {unit} is "
            f"{ratio[k]:.1f}x the tracking noise ({'xyz'[k % 3]} "
            f"{'position' if k < 3 else 'rotation'})"
        )
    return SettlePrediction(
        fit.c,
        float(np.linalg.norm(sd[:3])),
        float(np.linalg.norm(sd[3:])),
        reason == "",
        reason,
        tau,
        tau_sd,
        tau_free,
        fit.resid_sd,
        fit.n,
        float(np.linalg.norm(rate[:3])),
        float(np.linalg.norm(rate[3:])),
    )
