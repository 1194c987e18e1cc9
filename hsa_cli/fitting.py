"""Fitting the coupling model ``L = beta0 @ theta + beta1`` from sweep states, and the
single-HSA characterisation (alpha0, alpha1) from force-displacement tests.

Pure numpy: arrays in, arrays/dataclasses out, no I/O, no printing. Lengths in mm, servo
angles in degrees, HSA order A, B, C, D everywhere.

Structures (see docs/fitting.md):

* ``full``      — per-HSA least squares with intercept: 16 + 4 coefficients. This is the
  paper's beta0,regression and beta1,regression.
* ``paper``     — the paper's symmetrisation of ``full``: beta0 made circulant by the mean of
  each wrapped diagonal, beta1 replaced by the mean of its four terms (5 free numbers).
* ``circulant`` — the same 5-parameter structure (circulant beta0, one common beta1) fitted
  directly by least squares on all 4N lengths.
* ``uncoupled`` — beta0 = alpha0 * I and one rest length, fitted (2 parameters).

Residuals are estimated minus observed, as everywhere in the tool.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from hsa_cli.errors import FitError
from hsa_cli.model import HSA_NAMES, Model

STRUCTURES = ("paper", "full", "circulant", "uncoupled")

# Free numbers in the final model of each structure (what the recommendation rule counts).
N_PARAMS = {"full": 20, "paper": 5, "circulant": 5, "uncoupled": 2}

# Fewest states accepted: the full regression has 5 coefficients per HSA, plus one so that
# residuals (and R^2) carry information.
MIN_STATES = 6

# A servo whose angle spans less than this never moved as far as the fit is concerned.
_MIN_SPAN_DEG = 1e-6


# ---------------------------------------------------------------------------------------
# Input checks


def _check_inputs(theta_deg: np.ndarray, lengths_mm: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    theta = np.asarray(theta_deg, dtype=float)
    lengths = np.asarray(lengths_mm, dtype=float)
    if theta.ndim != 2 or theta.shape[1] != 4:
        raise FitError(f"servo angles have shape {theta.shape}, expected (N, 4) in degrees")
    if lengths.shape != theta.shape:
        raise FitError(f"observed lengths have shape {lengths.shape}, expected {theta.shape} "
                       "(one length per HSA per state)")
    if not (np.all(np.isfinite(theta)) and np.all(np.isfinite(lengths))):
        bad = int(np.sum(~np.all(np.isfinite(theta), axis=1) | ~np.all(np.isfinite(lengths),
                                                                      axis=1)))
        raise FitError(f"{bad} state(s) have NaN or inf angles or lengths, expected finite "
                       "numbers (drop them before fitting)")
    n = theta.shape[0]
    if n < MIN_STATES:
        raise FitError(f"only {n} usable state(s), expected at least {MIN_STATES} (5 "
                       "coefficients per HSA plus one)")
    return theta, lengths


def _check_identifiable(theta: np.ndarray, structure: str) -> None:
    """Raise FitError naming why ``structure`` cannot be identified from these angles."""
    span = np.ptp(theta, axis=0)
    if structure in ("full", "paper"):
        still = [HSA_NAMES[j] for j in range(4) if span[j] < _MIN_SPAN_DEG]
        if still:
            which = ", ".join(f"{HSA_NAMES[j]} at {theta[0, j]:g} deg" for j in range(4)
                              if span[j] < _MIN_SPAN_DEG)
            raise FitError(
                f"servo {'/'.join(still)} never moves in the {theta.shape[0]} states ({which}): "
                f"the column of beta0 for {'/'.join(still)} cannot be identified (rank "
                "deficient); sweep every servo over at least two angles or use "
                "--structure circulant")
        x = design_matrix(theta)
        rank = int(np.linalg.matrix_rank(x))
        if rank < x.shape[1]:
            raise FitError(
                f"the servo angles of the {theta.shape[0]} states are linearly dependent (design "
                f"rank {rank} of {x.shape[1]}): e.g. two servos always commanded together; "
                "beta0 cannot be identified, expected a grid that moves the servos "
                "independently")
    else:
        x = circulant_design(theta) if structure == "circulant" else uncoupled_design(theta)
        rank = int(np.linalg.matrix_rank(x))
        if rank < x.shape[1]:
            raise FitError(
                f"the {structure} structure cannot be identified from these {theta.shape[0]} "
                f"states (design rank {rank} of {x.shape[1]}): expected servo angles that vary")


# ---------------------------------------------------------------------------------------
# Designs and the circulant structure


def design_matrix(theta_deg: np.ndarray) -> np.ndarray:
    """Per-HSA regression design ``[theta_A, theta_B, theta_C, theta_D, 1]``.

    theta_deg: (N, 4) deg -> (N, 5). The same design serves every HSA (``full``, ``paper``).
    """
    theta = np.asarray(theta_deg, dtype=float)
    return np.column_stack([theta, np.ones(theta.shape[0])])


def _wrapped_index() -> np.ndarray:
    """(4, 4) int: entry [i, k] = (i + k) mod 4, the servo on wrapped diagonal k of row i."""
    i = np.arange(4)
    return (i[:, None] + i[None, :]) % 4


def circulant_from_coefficients(c_mm_per_deg: np.ndarray) -> np.ndarray:
    """Circulant matrix with ``C[i, (i + k) mod 4] = c[k]``. c: (4,) -> (4, 4)."""
    c = np.asarray(c_mm_per_deg, dtype=float)
    if c.shape != (4,):
        raise FitError(f"circulant coefficients have shape {c.shape}, expected (4,)")
    out = np.empty((4, 4))
    idx = _wrapped_index()
    out[np.arange(4)[:, None], idx] = c[None, :]
    return out


def wrapped_diagonal_means(beta0_mm_per_deg: np.ndarray) -> np.ndarray:
    """``c[k] = mean_i B[i, (i + k) mod 4]``: the mean of each wrapped diagonal. (4,4) -> (4,)."""
    b = np.asarray(beta0_mm_per_deg, dtype=float)
    if b.shape != (4, 4):
        raise FitError(f"beta0 has shape {b.shape}, expected (4, 4)")
    return b[np.arange(4)[:, None], _wrapped_index()].mean(axis=0)


def symmetrise(beta0_mm_per_deg: np.ndarray, beta1_mm: np.ndarray
               ) -> tuple[np.ndarray, np.ndarray]:
    """The paper's symmetrisation: (circulant of the wrapped-diagonal means (4, 4),
    beta1 replaced by its mean (4,))."""
    b1 = np.asarray(beta1_mm, dtype=float)
    return (circulant_from_coefficients(wrapped_diagonal_means(beta0_mm_per_deg)),
            np.full(4, float(np.mean(b1))))


def circulant_design(theta_deg: np.ndarray) -> np.ndarray:
    """Stacked design of the circulant structure: row (n, i) is
    ``[theta[n, i], theta[n, i+1], theta[n, i+2], theta[n, i+3], 1]`` (indices mod 4), so that
    ``L[n, i] = sum_k c[k] theta[n, (i + k) mod 4] + b``. (N, 4) -> (4N, 5), state-major."""
    theta = np.asarray(theta_deg, dtype=float)
    n = theta.shape[0]
    rows = theta[:, _wrapped_index()]  # (N, 4 HSAs, 4 diagonals)
    return np.concatenate([rows.reshape(4 * n, 4), np.ones((4 * n, 1))], axis=1)


def uncoupled_design(theta_deg: np.ndarray) -> np.ndarray:
    """Stacked design ``[theta[n, i], 1]`` of ``L[n, i] = alpha0 theta[n, i] + rest``.
    (N, 4) -> (4N, 2), state-major."""
    theta = np.asarray(theta_deg, dtype=float)
    return np.column_stack([theta.reshape(-1), np.ones(theta.size)])


# ---------------------------------------------------------------------------------------
# Statistics


@dataclass(frozen=True)
class ResidualStats:
    """Residuals (estimated - observed, mm): per HSA (4,) arrays and pooled floats.
    sd is the sample standard deviation (ddof = 1)."""

    mean_mm: np.ndarray
    sd_mm: np.ndarray
    min_mm: np.ndarray
    max_mm: np.ndarray
    rms_mm: np.ndarray
    pooled_mean_mm: float
    pooled_sd_mm: float
    pooled_min_mm: float
    pooled_max_mm: float
    pooled_rms_mm: float

    def pooled(self) -> dict[str, float]:
        return {"mean": self.pooled_mean_mm, "sd": self.pooled_sd_mm,
                "min": self.pooled_min_mm, "max": self.pooled_max_mm,
                "rms": self.pooled_rms_mm}

    def per_hsa(self) -> dict[str, list[float]]:
        return {"mean": self.mean_mm.tolist(), "sd": self.sd_mm.tolist(),
                "min": self.min_mm.tolist(), "max": self.max_mm.tolist(),
                "rms": self.rms_mm.tolist()}


def residual_stats(residual_mm: np.ndarray) -> ResidualStats:
    """Statistics of residuals (N, 4) mm, per column and pooled over all N*4 values."""
    r = np.asarray(residual_mm, dtype=float)
    ddof = 1 if r.shape[0] > 1 else 0
    flat = r.reshape(-1)
    return ResidualStats(
        mean_mm=r.mean(axis=0), sd_mm=r.std(axis=0, ddof=ddof), min_mm=r.min(axis=0),
        max_mm=r.max(axis=0), rms_mm=np.sqrt(np.mean(r**2, axis=0)),
        pooled_mean_mm=float(flat.mean()),
        pooled_sd_mm=float(flat.std(ddof=1 if flat.size > 1 else 0)),
        pooled_min_mm=float(flat.min()), pooled_max_mm=float(flat.max()),
        pooled_rms_mm=float(np.sqrt(np.mean(flat**2))))


def r_squared(observed: np.ndarray, estimated: np.ndarray) -> np.ndarray:
    """Coefficient of determination per column: 1 - SS_res / SS_tot. (N, M) -> (M,).
    NaN for a column that never varies (SS_tot = 0); negative when worse than the mean."""
    obs = np.asarray(observed, dtype=float)
    est = np.asarray(estimated, dtype=float)
    ss_res = np.sum((est - obs) ** 2, axis=0)
    ss_tot = np.sum((obs - obs.mean(axis=0)) ** 2, axis=0)
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(ss_tot > 0, 1.0 - ss_res / np.where(ss_tot > 0, ss_tot, 1.0), np.nan)


# ---------------------------------------------------------------------------------------
# Fitting


@dataclass(frozen=True)
class FitResult:
    """One structure fitted to N states.

    beta0_mm_per_deg (4, 4), beta1_mm (4,): the model of this structure.
    beta0_regression / beta1_regression: the unconstrained per-HSA regression (``full``),
    kept with every structure because the paper reports it alongside.
    r2 (4,) per HSA; residuals: estimated - observed; condition_number: 2-norm condition
    number of this structure's design (raw degrees and a column of ones).
    """

    structure: str
    beta0_mm_per_deg: np.ndarray
    beta1_mm: np.ndarray
    beta0_regression: np.ndarray
    beta1_regression: np.ndarray
    n_params: int
    n_states: int
    r2: np.ndarray
    residuals: ResidualStats
    condition_number: float
    extra: dict[str, float] = field(default_factory=dict)  # e.g. alpha0 for uncoupled

    def model(self, hsa_spacing_mm: float) -> Model:
        return Model(hsa_spacing_mm, self.beta0_mm_per_deg.copy(), self.beta1_mm.copy())


def lengths_from_coupling(theta_deg: np.ndarray, beta0_mm_per_deg: np.ndarray,
                          beta1_mm: np.ndarray) -> np.ndarray:
    """``L = beta0 @ theta + beta1`` for every state: (N, 4) deg -> (N, 4) mm."""
    return np.asarray(theta_deg, float) @ np.asarray(beta0_mm_per_deg, float).T + beta1_mm


def _regression(theta: np.ndarray, lengths: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    coef, *_ = np.linalg.lstsq(design_matrix(theta), lengths, rcond=None)  # (5, 4)
    return coef[:4].T.copy(), coef[4].copy()


def _coefficients(theta: np.ndarray, lengths: np.ndarray, structure: str
                  ) -> tuple[np.ndarray, np.ndarray, dict[str, float]]:
    """(beta0, beta1, extra) of ``structure`` (inputs already checked)."""
    if structure == "full":
        b0, b1 = _regression(theta, lengths)
        return b0, b1, {}
    if structure == "paper":
        b0, b1 = symmetrise(*_regression(theta, lengths))
        return b0, b1, {}
    y = lengths.reshape(-1)  # state-major, matching the stacked designs
    if structure == "circulant":
        coef, *_ = np.linalg.lstsq(circulant_design(theta), y, rcond=None)
        return circulant_from_coefficients(coef[:4]), np.full(4, coef[4]), {}
    if structure == "uncoupled":
        coef, *_ = np.linalg.lstsq(uncoupled_design(theta), y, rcond=None)
        return (coef[0] * np.eye(4), np.full(4, coef[1]),
                {"alpha0_mm_per_deg": float(coef[0]), "rest_length_mm": float(coef[1])})
    raise FitError(f"unknown structure {structure!r}, expected one of {', '.join(STRUCTURES)}")


def _condition_number(theta: np.ndarray, structure: str) -> float:
    if structure in ("full", "paper"):
        x = design_matrix(theta)
    elif structure == "circulant":
        x = circulant_design(theta)
    else:
        x = uncoupled_design(theta)
    return float(np.linalg.cond(x))


def fit_structure(theta_deg: np.ndarray, lengths_mm: np.ndarray, structure: str = "paper"
                  ) -> FitResult:
    """Fit one structure to N states.

    theta_deg: (N, 4) servo angles, deg; lengths_mm: (N, 4) observed HSA lengths, mm.
    Raises FitError for too few states, non-finite data, an unknown structure, or angles that
    cannot identify the structure (e.g. a servo that never moves, for ``full``/``paper``).
    """
    if structure not in STRUCTURES:
        raise FitError(f"unknown structure {structure!r}, expected one of "
                       f"{', '.join(STRUCTURES)}")
    theta, lengths = _check_inputs(theta_deg, lengths_mm)
    _check_identifiable(theta, structure)
    if structure in ("full", "paper"):
        b0r, b1r = _regression(theta, lengths)
    else:
        # The regression is reported with every structure when it is identifiable.
        try:
            _check_identifiable(theta, "full")
            b0r, b1r = _regression(theta, lengths)
        except FitError:
            b0r, b1r = np.full((4, 4), np.nan), np.full(4, np.nan)
    b0, b1, extra = _coefficients(theta, lengths, structure)
    est = lengths_from_coupling(theta, b0, b1)
    return FitResult(
        structure=structure, beta0_mm_per_deg=b0, beta1_mm=b1, beta0_regression=b0r,
        beta1_regression=b1r, n_params=N_PARAMS[structure], n_states=theta.shape[0],
        r2=r_squared(lengths, est), residuals=residual_stats(est - lengths),
        condition_number=_condition_number(theta, structure), extra=extra)


def fit_all(theta_deg: np.ndarray, lengths_mm: np.ndarray,
            structures: tuple[str, ...] = STRUCTURES) -> dict[str, FitResult]:
    """``fit_structure`` for each structure; raises FitError if any cannot be fitted."""
    return {s: fit_structure(theta_deg, lengths_mm, s) for s in structures}


# ---------------------------------------------------------------------------------------
# Cross-validation


def fold_assignment(n_states: int, k: int, seed: int = 0) -> np.ndarray:
    """Fold index (0..k-1) of each state: a seeded random permutation dealt round-robin, so
    fold sizes differ by at most one. -> (n_states,) int."""
    if k < 2:
        raise FitError(f"--cv {k}: expected at least 2 folds")
    if k > n_states:
        raise FitError(f"--cv {k}: more folds than the {n_states} usable states")
    perm = np.random.default_rng(seed).permutation(n_states)
    folds = np.empty(n_states, dtype=int)
    folds[perm] = np.arange(n_states) % k
    return folds


@dataclass(frozen=True)
class StructureCV:
    """Held-out errors of one structure over all K folds (every state held out once).

    length_error_mm: (N, 4) estimated - observed on held-out states; position_error_mm:
    (N,) Euclidean distance of predicted to observed platform position, mm.
    fold_position_mean_mm: (K,) mean held-out position error per fold; position_se_mm: its
    standard error sd(fold means) / sqrt(K).
    """

    structure: str
    n_params: int
    length_error_mm: np.ndarray
    position_error_mm: np.ndarray
    fold_position_mean_mm: np.ndarray
    position_se_mm: float

    @property
    def length_rmse_mm(self) -> float:
        return float(np.sqrt(np.mean(self.length_error_mm**2)))

    @property
    def length_rmse_per_hsa_mm(self) -> np.ndarray:
        return np.sqrt(np.mean(self.length_error_mm**2, axis=0))

    @property
    def length_mae_mm(self) -> float:
        return float(np.mean(np.abs(self.length_error_mm)))

    @property
    def position_mean_mm(self) -> float:
        return float(np.mean(self.position_error_mm))

    @property
    def position_sd_mm(self) -> float:
        return float(np.std(self.position_error_mm, ddof=1))

    @property
    def position_max_mm(self) -> float:
        return float(np.max(self.position_error_mm))

    def summary(self) -> dict[str, object]:
        return {"n_params": self.n_params, "length_rmse_mm": self.length_rmse_mm,
                "length_mae_mm": self.length_mae_mm,
                "length_rmse_per_hsa_mm": self.length_rmse_per_hsa_mm.tolist(),
                "position_mean_mm": self.position_mean_mm,
                "position_sd_mm": self.position_sd_mm,
                "position_max_mm": self.position_max_mm,
                "position_se_mm": self.position_se_mm,
                "fold_position_mean_mm": self.fold_position_mean_mm.tolist()}


RECOMMENDATION_RULE = (
    "one-standard-error rule: among the structures whose mean held-out position error is "
    "within one standard error (over folds) of the lowest, take the one with the fewest "
    "parameters; ties go to the lower error")


@dataclass(frozen=True)
class CrossValidation:
    """K-fold cross-validation of several structures on the same folds."""

    k: int
    seed: int
    folds: np.ndarray  # (N,) fold of each state
    results: dict[str, StructureCV]
    recommended: str
    best: str  # lowest mean held-out position error
    rule: str = RECOMMENDATION_RULE

    def summary(self) -> dict[str, object]:
        return {"k": self.k, "seed": self.seed, "rule": self.rule,
                "recommended": self.recommended, "best": self.best,
                "fold_sizes": np.bincount(self.folds, minlength=self.k).tolist(),
                "structures": {s: r.summary() for s, r in self.results.items()}}


def recommend(results: dict[str, StructureCV]) -> tuple[str, str]:
    """(recommended, best) by RECOMMENDATION_RULE."""
    best = min(results, key=lambda s: results[s].position_mean_mm)
    limit = results[best].position_mean_mm + results[best].position_se_mm
    # Small tolerance so that an equal error (e.g. noise-free data) counts as within.
    within = [s for s in results
              if results[s].position_mean_mm <= limit + 1e-9 * max(1.0, limit)]
    chosen = min(within, key=lambda s: (results[s].n_params, results[s].position_mean_mm))
    return chosen, best


def cross_validate(theta_deg: np.ndarray, lengths_mm: np.ndarray, position_mm: np.ndarray,
                   hsa_spacing_mm: float, k: int = 5, seed: int = 0,
                   structures: tuple[str, ...] = STRUCTURES) -> CrossValidation:
    """K-fold cross-validation of every structure on the same seeded folds.

    theta_deg, lengths_mm: (N, 4); position_mm: (N, 3) observed platform positions in frame
    B, mm. Each fold's states are predicted (lengths, and position through the kinematics)
    by models fitted on the other folds. Raises FitError when a training set cannot
    identify a structure.
    """
    from hsa_cli import kinematics  # the kinematics module depends on nothing here

    theta, lengths = _check_inputs(theta_deg, lengths_mm)
    position = np.asarray(position_mm, dtype=float)
    if position.shape != (theta.shape[0], 3):
        raise FitError(f"observed positions have shape {position.shape}, expected "
                       f"({theta.shape[0]}, 3) mm")
    folds = fold_assignment(theta.shape[0], k, seed)
    results: dict[str, StructureCV] = {}
    for s in structures:
        if s not in STRUCTURES:
            raise FitError(f"unknown structure {s!r}, expected one of {', '.join(STRUCTURES)}")
        len_err = np.empty_like(lengths)
        pos_err = np.empty(theta.shape[0])
        for f in range(k):
            test = folds == f
            train = ~test
            if int(train.sum()) < MIN_STATES:
                raise FitError(f"cross-validation fold {f + 1} of {k} leaves only "
                               f"{int(train.sum())} training states, expected at least "
                               f"{MIN_STATES}; use fewer folds")
            try:
                _check_identifiable(theta[train], s)
            except FitError as exc:
                raise FitError(f"cross-validation fold {f + 1} of {k}: {exc}") from None
            b0, b1, _ = _coefficients(theta[train], lengths[train], s)
            len_err[test] = lengths_from_coupling(theta[test], b0, b1) - lengths[test]
            pred = kinematics.predict(theta[test], Model(hsa_spacing_mm, b0, b1))
            pos_err[test] = np.linalg.norm(np.asarray(pred.position_mm) - position[test],
                                           axis=1)
        fold_means = np.array([pos_err[folds == f].mean() for f in range(k)])
        results[s] = StructureCV(s, N_PARAMS[s], len_err, pos_err, fold_means,
                                 float(np.std(fold_means, ddof=1) / math.sqrt(k)))
    recommended, best = recommend(results)
    return CrossValidation(k, seed, folds, results, recommended, best)


# ---------------------------------------------------------------------------------------
# Recomputing a state from raw samples (``hsa fit --raw``)


def mean_quat_xyzw(quat_xyzw: np.ndarray) -> np.ndarray:
    """Mean orientation of (N, 4) unit quaternions x, y, z, w: the principal eigenvector of
    sum q q^T (Markley's mean; immune to the q / -q ambiguity), sign-aligned to w >= 0.
    -> (4,)."""
    q = np.asarray(quat_xyzw, dtype=float)
    q = q / np.linalg.norm(q, axis=1, keepdims=True)
    _, vecs = np.linalg.eigh(q.T @ q)
    m = vecs[:, -1]
    return m if m[3] >= 0 else -m


@dataclass(frozen=True)
class WindowPose:
    """One body's pose over a state's settled window: mean position (3,) m, mean
    quaternion (4,) xyzw, number of valid samples used and the valid fraction."""

    position_m: np.ndarray
    quat_xyzw: np.ndarray
    n_valid: int
    valid_fraction: float


def window_pose(time_s: np.ndarray, position_m: np.ndarray, quat_xyzw: np.ndarray,
                tracking_valid: np.ndarray, t_from_s: float, t_to_s: float) -> WindowPose:
    """Mean pose of the samples with ``t_from_s <= time_s <= t_to_s`` that are tracked.

    time_s (N,), position_m (N, 3), quat_xyzw (N, 4), tracking_valid (N,) bool. With no valid
    sample in the window the pose is NaN and n_valid 0 (the caller leaves the state out).
    """
    t = np.asarray(time_s, dtype=float)
    inside = (t >= t_from_s) & (t <= t_to_s)
    pos = np.asarray(position_m, dtype=float)[inside]
    quat = np.asarray(quat_xyzw, dtype=float)[inside]
    ok = (np.asarray(tracking_valid, dtype=bool)[inside] & np.all(np.isfinite(pos), axis=1)
          & np.all(np.isfinite(quat), axis=1))
    n_in = int(inside.sum())
    n_ok = int(ok.sum())
    frac = n_ok / n_in if n_in else 0.0
    if n_ok == 0:
        return WindowPose(np.full(3, np.nan), np.full(4, np.nan), 0, frac)
    return WindowPose(pos[ok].mean(axis=0), mean_quat_xyzw(quat[ok]), n_ok, frac)


# ---------------------------------------------------------------------------------------
# Single-HSA characterisation (Instron force-displacement at several servo angles)


@dataclass(frozen=True)
class HsaLengthFit:
    """``x0 = alpha0 * theta + alpha1`` through the zero-force points.

    angle_deg (M,), zero_force_mm (M,): one zero-force length (or displacement) per tested
    angle, ascending angle; n_crossings (M,): force sign changes found at that angle (more
    than one means loading and unloading, or noise: their mean is used).
    """

    angle_deg: np.ndarray
    zero_force_mm: np.ndarray
    n_crossings: np.ndarray
    alpha0_mm_per_deg: float
    alpha1_mm: float
    r2: float
    residual_mm: np.ndarray  # (M,) fitted - zero-force


def zero_force_crossings(x_mm: np.ndarray, force_n: np.ndarray) -> np.ndarray:
    """Every x where the force changes sign between consecutive samples (linear
    interpolation), or is exactly zero. x_mm, force_n: (S,) in test order -> (C,) mm."""
    x = np.asarray(x_mm, dtype=float)
    f = np.asarray(force_n, dtype=float)
    s = np.sign(f)
    exact = x[s == 0]
    i = np.nonzero(s[:-1] * s[1:] < 0)[0]
    interp = x[i] - f[i] * (x[i + 1] - x[i]) / (f[i + 1] - f[i])
    return np.concatenate([exact, interp])


def fit_hsa_length(angle_deg: np.ndarray, x_mm: np.ndarray, force_n: np.ndarray
                   ) -> HsaLengthFit:
    """The paper's single-HSA characterisation.

    angle_deg, x_mm, force_n: (S,) samples (servo angle held during the test, deg; Instron
    length or displacement, mm; force, N), in test order within each angle. For each angle,
    the zero-force x is interpolated at the force sign change(s); a line through them gives
    alpha0 (mm/deg) and alpha1 (mm, the zero-force x at 0 deg) and R^2.
    """
    a = np.asarray(angle_deg, dtype=float)
    x = np.asarray(x_mm, dtype=float)
    f = np.asarray(force_n, dtype=float)
    if not (a.ndim == 1 and a.shape == x.shape == f.shape):
        raise FitError(f"force-displacement columns have shapes {a.shape}, {x.shape}, "
                       f"{f.shape}, expected three equal-length columns")
    if not (np.all(np.isfinite(a)) and np.all(np.isfinite(x)) and np.all(np.isfinite(f))):
        raise FitError("force-displacement data contain NaN or inf, expected finite numbers")
    angles = np.unique(a)
    if angles.size < 3:
        raise FitError(f"force-displacement data at {angles.size} servo angle(s), expected at "
                       "least 3 (a line and its R^2)")
    zero = np.empty(angles.size)
    count = np.empty(angles.size, dtype=int)
    for m, ang in enumerate(angles):
        sel = a == ang
        cross = zero_force_crossings(x[sel], f[sel])
        if cross.size == 0:
            raise FitError(
                f"at {ang:g} deg the force never changes sign ({f[sel].min():.3g} to "
                f"{f[sel].max():.3g} N over {int(sel.sum())} samples): expected a test that "
                "spans the zero-force length")
        zero[m] = cross.mean()
        count[m] = cross.size
    x_design = np.column_stack([angles, np.ones(angles.size)])
    (alpha0, alpha1), *_ = np.linalg.lstsq(x_design, zero, rcond=None)
    est = alpha0 * angles + alpha1
    r2 = float(r_squared(zero[:, None], est[:, None])[0])
    return HsaLengthFit(angles, zero, count, float(alpha0), float(alpha1), r2, est - zero)
