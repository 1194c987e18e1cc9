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
* :func:`fit_free_tau` - ``tau`` free (one shared value), weighted by the rig's tracking
  noise: the profile of the summed chi^2 over a log-spaced grid of tau, refined by a
  parabola; with its standard error from the profile's curvature. Used to learn the rig's
  tau from the first states (long decays) and to check every state's decay against the
  rig's.

  Both fits are :mod:`hsa_cli.creep`'s (the ones ``hsa fit --creep auto`` runs on each
  state's decay), imported here: one estimator of a decay for the whole tool.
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

from hsa_cli.creep import (
    TAU_GRID_N,
    TAU_GRID_S,
    TAU_MAX_S,
    TAU_MIN_S,
    FixedTauFit,
    FreeTauFit,
    fit_fixed_tau,
    fit_free_tau,
    profile_minimum,
)
from hsa_cli.rotations import quat_multiply, rotvec_relative

# The fits themselves (fit_fixed_tau, fit_free_tau, their results and the tau grid) are
# hsa_cli.creep's, the same ones `hsa fit --creep auto` uses; named here too for the sweep.
__all__ = [
    "TAU_GRID_N",
    "TAU_GRID_S",
    "TAU_MAX_S",
    "TAU_MIN_S",
    "CreepEstimator",
    "FixedTauFit",
    "FreeTauFit",
    "SettlePrediction",
    "difference_noise",
    "fit_fixed_tau",
    "fit_free_tau",
    "pose_channels",
    "pose_from_channels",
    "predict_settled",
]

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

    Why not ``hsa fit``'s median over states (:func:`hsa_cli.creep.combine_taus`): the
    sweep must decide with the first few states and update after each one, cheaply (one
    profile added, one parabola), from fit windows of 0.3 s to 2 s whose information
    differs by orders of magnitude; a median would count a short small move's tau as much
    as a long decay's, and it has no sd to propagate into each state's prediction. The
    summed profiles give both.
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
        if prof is None or len(prof) != TAU_GRID_N:  # no profile over the rig's grid
            log_tau = np.log(TAU_GRID_S)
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
                tau, sd = profile_minimum(np.sum(np.stack(self.profiles), axis=0))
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
