"""Fitting the coupling model ``L = beta0 @ theta + beta1`` from sweep states, and the
single-HSA characterisation (alpha0, alpha1) from force-displacement tests.

Pure numpy: arrays in, arrays/dataclasses out, no I/O, no printing. Lengths in mm, servo
angles in degrees, HSA order A, B, C, D everywhere.

Structures (see docs/fitting.md):

* ``symmetric`` (default) — beta0 = g_s I + g_a Adj + g_d Diag (self, edge neighbour,
  diagonal partner: the only coupling the platform's symmetries allow) and one rest length
  per HSA, by ordinary least squares on the stacked 4N length equations: 3 + 4 numbers.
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
from hsa_cli.model import HSA_NAMES, Model, as_four
from hsa_cli.pose_window import WindowPose, window_pose  # noqa: F401  (hsa fit --raw)
from hsa_cli.rotations import mean_quat_xyzw  # noqa: F401  (fitting.mean_quat_xyzw)

STRUCTURES = ("symmetric", "paper", "full", "circulant", "uncoupled")
DEFAULT_STRUCTURE = "symmetric"

# Free numbers in the final model of each structure (what the recommendation rule counts).
N_PARAMS = {"symmetric": 7, "full": 20, "paper": 5, "circulant": 5, "uncoupled": 2}

# The platform's handedness pattern (A, C one hand; B, D the other) as +-1.
_H = np.array([1.0, -1.0, 1.0, -1.0])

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
        raise FitError(
            f"observed lengths have shape {lengths.shape}, expected {theta.shape} "
            "(one length per HSA per state)"
        )
    if not (np.all(np.isfinite(theta)) and np.all(np.isfinite(lengths))):
        bad = int(
            np.sum(~np.all(np.isfinite(theta), axis=1) | ~np.all(np.isfinite(lengths), axis=1))
        )
        raise FitError(
            f"{bad} state(s) have NaN or inf angles or lengths, expected finite "
            "numbers (drop them before fitting)"
        )
    n = theta.shape[0]
    if n < MIN_STATES:
        raise FitError(
            f"only {n} usable state(s), expected at least {MIN_STATES} (5 "
            "coefficients per HSA plus one)"
        )
    return theta, lengths


def _check_identifiable(theta: np.ndarray, structure: str) -> None:
    """Raise FitError naming why ``structure`` cannot be identified from these angles."""
    span = np.ptp(theta, axis=0)
    if structure in ("full", "paper"):
        still = [HSA_NAMES[j] for j in range(4) if span[j] < _MIN_SPAN_DEG]
        if still:
            which = ", ".join(
                f"{HSA_NAMES[j]} at {theta[0, j]:g} deg"
                for j in range(4)
                if span[j] < _MIN_SPAN_DEG
            )
            raise FitError(
                f"servo {'/'.join(still)} never moves in the {theta.shape[0]} states ({which}): "
                f"the column of beta0 for {'/'.join(still)} cannot be identified (rank "
                "deficient); sweep every servo over at least two angles or use "
                "--structure circulant"
            )
        x = design_matrix(theta)
        rank = int(np.linalg.matrix_rank(x))
        if rank < x.shape[1]:
            raise FitError(
                f"the servo angles of the {theta.shape[0]} states are linearly dependent (design "
                f"rank {rank} of {x.shape[1]}): e.g. two servos always commanded together; "
                "beta0 cannot be identified, expected a grid that moves the servos "
                "independently"
            )
    else:
        x = stacked_design(theta, structure)
        rank = int(np.linalg.matrix_rank(x))
        if rank < x.shape[1]:
            raise FitError(
                f"the {structure} structure cannot be identified from these {theta.shape[0]} "
                f"states (design rank {rank} of {x.shape[1]}): expected servo angles that vary"
            )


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


def symmetrise(beta0_mm_per_deg: np.ndarray, beta1_mm: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The paper's symmetrisation: (circulant of the wrapped-diagonal means (4, 4),
    beta1 replaced by its mean (4,))."""
    b1 = np.asarray(beta1_mm, dtype=float)
    return (
        circulant_from_coefficients(wrapped_diagonal_means(beta0_mm_per_deg)),
        np.full(4, float(np.mean(b1))),
    )


def circulant_design(theta_deg: np.ndarray) -> np.ndarray:
    """Stacked design of the circulant structure: row (n, i) is
    ``[theta[n, i], theta[n, i+1], theta[n, i+2], theta[n, i+3], 1]`` (indices mod 4), so that
    ``L[n, i] = sum_k c[k] theta[n, (i + k) mod 4] + b``. (N, 4) -> (4N, 5), state-major."""
    theta = np.asarray(theta_deg, dtype=float)
    n = theta.shape[0]
    rows = theta[:, _wrapped_index()]  # (N, 4 HSAs, 4 diagonals)
    return np.concatenate([rows.reshape(4 * n, 4), np.ones((4 * n, 1))], axis=1)


def symmetric_from_coefficients(g_s: float, g_a: float, g_d: float) -> np.ndarray:
    """beta0 = g_s I + g_a Adj + g_d Diag: (4, 4). Adj joins edge neighbours (A-B, B-C,
    C-D, D-A), Diag the diagonal partners (A-C, B-D)."""
    return circulant_from_coefficients(np.array([g_s, g_a, g_d, g_a], dtype=float))


def symmetric_design(theta_deg: np.ndarray) -> np.ndarray:
    """Stacked design of the symmetric structure: row (n, i) is ``[theta_i, theta_(i+1) +
    theta_(i+3), theta_(i+2), e_i]`` (indices mod 4, e_i the indicator of HSA i: one rest
    length per HSA), so ``L[n, i] = g_s theta_i + g_a (edge neighbours) + g_d (diagonal) +
    b_i``. (N, 4) -> (4N, 7), state-major."""
    theta = np.asarray(theta_deg, dtype=float)
    n = theta.shape[0]
    rows = theta[:, _wrapped_index()]  # (N, 4 HSAs, 4 wrapped diagonals)
    x = np.empty((n, 4, 7))
    x[:, :, 0] = rows[:, :, 0]
    x[:, :, 1] = rows[:, :, 1] + rows[:, :, 3]
    x[:, :, 2] = rows[:, :, 2]
    x[:, :, 3:] = np.eye(4)[None, :, :]
    return x.reshape(4 * n, 7)


def stacked_design(theta_deg: np.ndarray, structure: str) -> np.ndarray:
    """The stacked (4N, p) design of ``symmetric``, ``circulant`` or ``uncoupled``."""
    if structure == "symmetric":
        return symmetric_design(theta_deg)
    if structure == "circulant":
        return circulant_design(theta_deg)
    if structure == "uncoupled":
        return uncoupled_design(theta_deg)
    raise FitError(
        f"{structure!r} has no stacked design (expected symmetric, circulant or uncoupled)"
    )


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
        return {
            "mean": self.pooled_mean_mm,
            "sd": self.pooled_sd_mm,
            "min": self.pooled_min_mm,
            "max": self.pooled_max_mm,
            "rms": self.pooled_rms_mm,
        }

    def per_hsa(self) -> dict[str, list[float]]:
        return {
            "mean": self.mean_mm.tolist(),
            "sd": self.sd_mm.tolist(),
            "min": self.min_mm.tolist(),
            "max": self.max_mm.tolist(),
            "rms": self.rms_mm.tolist(),
        }


def residual_stats(residual_mm: np.ndarray) -> ResidualStats:
    """Statistics of residuals (N, 4) mm, per column and pooled over all N*4 values."""
    r = np.asarray(residual_mm, dtype=float)
    ddof = 1 if r.shape[0] > 1 else 0
    flat = r.reshape(-1)
    return ResidualStats(
        mean_mm=r.mean(axis=0),
        sd_mm=r.std(axis=0, ddof=ddof),
        min_mm=r.min(axis=0),
        max_mm=r.max(axis=0),
        rms_mm=np.sqrt(np.mean(r**2, axis=0)),
        pooled_mean_mm=float(flat.mean()),
        pooled_sd_mm=float(flat.std(ddof=1 if flat.size > 1 else 0)),
        pooled_min_mm=float(flat.min()),
        pooled_max_mm=float(flat.max()),
        pooled_rms_mm=float(np.sqrt(np.mean(flat**2))),
    )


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
class TwistTerms:
    """Per-HSA twist terms in the lengths: e_i t + c_i t^2 with t = tau / tau_scale_deg and
    tau = sum_i h_i theta_i (``kinematics.twist_sum_deg``)."""

    tau_scale_deg: float = 360.0
    handedness: tuple[float, float, float, float] = (1.0, -1.0, 1.0, -1.0)

    def t(self, theta_deg: np.ndarray) -> np.ndarray:
        return (
            np.asarray(theta_deg, float)
            @ np.asarray(self.handedness, float)
            / float(self.tau_scale_deg)
        )


@dataclass(frozen=True)
class FitResult:
    """One structure fitted to N states.

    beta0_mm_per_deg (4, 4), beta1_mm (4,): the model of this structure.
    beta0_regression / beta1_regression: the unconstrained per-HSA regression (``full``),
    kept with every structure because the paper reports it alongside.
    r2 (4,) per HSA; residuals: estimated - observed; condition_number: 2-norm condition
    number of this structure's design (raw degrees and a column of ones).
    coefficients: name -> (value, standard error) of every free number (OLS standard
    errors sigma^2 (X^T X)^-1 with sigma^2 = RSS / (rows - params); for ``paper`` those of
    the means of the regression's coefficients, treating the HSAs' residuals as
    independent). twist_e_mm / twist_c_mm (4,): the per-HSA twist length terms when the fit
    had them (``twist``), else None.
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
    coefficients: dict[str, tuple[float, float]] = field(default_factory=dict)
    twist: TwistTerms | None = None
    twist_e_mm: np.ndarray | None = None
    twist_c_mm: np.ndarray | None = None

    def model(self, hsa_spacing_mm: float) -> Model:
        return Model(
            hsa_spacing_mm,
            self.beta0_mm_per_deg.copy(),
            self.beta1_mm.copy(),
            structure=self.structure,
        )

    def lengths(self, theta_deg: np.ndarray) -> np.ndarray:
        """This fit's lengths for servo angles (N, 4) deg, twist terms included."""
        L = lengths_from_coupling(theta_deg, self.beta0_mm_per_deg, self.beta1_mm)
        if self.twist is not None:
            t = self.twist.t(theta_deg)[:, None]
            L = L + t * self.twist_e_mm + t * t * self.twist_c_mm
        return L


def lengths_from_coupling(
    theta_deg: np.ndarray, beta0_mm_per_deg: np.ndarray, beta1_mm: np.ndarray
) -> np.ndarray:
    """``L = beta0 @ theta + beta1`` for every state: (N, 4) deg -> (N, 4) mm."""
    return np.asarray(theta_deg, float) @ np.asarray(beta0_mm_per_deg, float).T + beta1_mm


def _ols(x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Least squares coefficients (p,) or (p, m) and their standard errors (same shape)."""
    coef, *_ = np.linalg.lstsq(x, y, rcond=None)
    dof = x.shape[0] - x.shape[1]
    rss = np.sum((x @ coef - y) ** 2, axis=0)
    sigma2 = rss / dof if dof > 0 else np.full_like(rss, np.nan)
    diag = np.diag(np.linalg.pinv(x.T @ x))
    se = np.sqrt(np.outer(diag, sigma2)) if coef.ndim == 2 else np.sqrt(diag * sigma2)
    return coef, se


def _twist_basis(structure: str, handedness: np.ndarray) -> np.ndarray:
    """(4, k) basis of the linear twist terms e a structure can identify: e t with e = h
    is g (I - Adj + Diag) theta, already a symmetric/circulant beta0, so those structures
    get e orthogonal to h (k = 3); uncoupled all four; full/paper none (e h^T is any
    rank-one beta0 term, absorbed by the regression)."""
    if structure in ("full", "paper"):
        return np.zeros((4, 0))
    if structure == "uncoupled":
        return np.eye(4)
    h = np.asarray(handedness, float) / 2.0
    q, _ = np.linalg.qr(np.column_stack([h, np.eye(4)]))
    return q[:, 1:4]


def _regression(
    theta: np.ndarray, lengths: np.ndarray, extra_cols: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Per-HSA regression on [theta, 1, extra...]: (beta0 (4,4), beta1 (4,), extra coef
    (k, 4), standard errors (5 + k, 4))."""
    x = design_matrix(theta)
    if extra_cols is not None:
        x = np.column_stack([x, extra_cols])
    coef, se = _ols(x, lengths)  # (5 + k, 4)
    return coef[:4].T.copy(), coef[4].copy(), coef[5:].copy(), se


@dataclass(frozen=True)
class _Coef:
    beta0: np.ndarray
    beta1: np.ndarray
    extra: dict[str, float]
    coefficients: dict[str, tuple[float, float]]
    e_mm: np.ndarray | None
    c_mm: np.ndarray | None


def _coefficients(
    theta: np.ndarray, lengths: np.ndarray, structure: str, twist: TwistTerms | None = None
) -> _Coef:
    """Coefficients of ``structure`` (inputs already checked), with per-HSA twist terms
    e_i t + c_i t^2 when ``twist`` is given."""
    t = twist.t(theta) if twist is not None else None
    names = HSA_NAMES
    if structure in ("full", "paper"):
        b0, b1, ex, se = _regression(theta, lengths, None if t is None else (t * t)[:, None])
        c_mm = ex[0].copy() if t is not None else None
        e_mm = np.zeros(4) if t is not None else None
        coefs: dict[str, tuple[float, float]] = {}
        if structure == "full":
            for i, ni in enumerate(names):
                for j, nj in enumerate(names):
                    coefs[f"beta0_{ni}{nj}"] = (float(b0[i, j]), float(se[j, i]))
                coefs[f"beta1_{ni}"] = (float(b1[i]), float(se[4, i]))
        else:
            idx = _wrapped_index()
            c = b0[np.arange(4)[:, None], idx].mean(axis=0)
            se_c = np.sqrt(np.sum(se[:4][idx.T, np.arange(4)[None, :]] ** 2, axis=1)) / 4.0
            for k in range(4):
                coefs[f"c{k}"] = (float(c[k]), float(se_c[k]))
            coefs["beta1"] = (float(b1.mean()), float(np.sqrt(np.sum(se[4] ** 2)) / 4.0))
            b0, b1 = circulant_from_coefficients(c), np.full(4, float(b1.mean()))
        if c_mm is not None:  # == t is not None
            for i, ni in enumerate(names):
                coefs[f"c_{ni}"] = (float(c_mm[i]), float(se[5, i]))
        return _Coef(b0, b1, {}, coefs, e_mm, c_mm)
    x = stacked_design(theta, structure)
    n_base = x.shape[1]
    basis = None
    if twist is not None and t is not None:  # t is None exactly when twist is
        basis = _twist_basis(structure, np.asarray(twist.handedness, float))
        onehot = np.tile(np.eye(4), (theta.shape[0], 1))  # (4N, 4) state-major
        tt = np.repeat(t, 4)[:, None]
        x = np.column_stack([x, (tt * onehot) @ basis, tt * tt * onehot])
    y = lengths.reshape(-1)  # state-major, matching the stacked designs
    coef, se = _ols(x, y)
    e_mm = c_mm = None
    coefs = {}
    if basis is not None:  # == t is not None
        k = basis.shape[1]
        z = coef[n_base : n_base + k]
        e_mm = basis @ z
        cov = np.linalg.pinv(x.T @ x)[n_base : n_base + k, n_base : n_base + k]
        dof = x.shape[0] - x.shape[1]
        sigma2 = float(np.sum((x @ coef - y) ** 2) / dof) if dof > 0 else np.nan
        se_e = np.sqrt(np.maximum(np.diag(basis @ cov @ basis.T), 0.0) * sigma2)
        c_mm = coef[n_base + k : n_base + k + 4].copy()
        se_c = se[n_base + k : n_base + k + 4]
    if structure == "symmetric":
        g = coef[:3]
        b0, b1 = symmetric_from_coefficients(*g), coef[3:7].copy()
        for i, name in enumerate(("g_s", "g_a", "g_d")):
            coefs[name] = (float(g[i]), float(se[i]))
        for i, ni in enumerate(names):
            coefs[f"beta1_{ni}"] = (float(b1[i]), float(se[3 + i]))
        extra = {
            "g_s_mm_per_deg": float(g[0]),
            "g_a_mm_per_deg": float(g[1]),
            "g_d_mm_per_deg": float(g[2]),
        }
    elif structure == "circulant":
        b0, b1 = circulant_from_coefficients(coef[:4]), np.full(4, coef[4])
        for k_ in range(4):
            coefs[f"c{k_}"] = (float(coef[k_]), float(se[k_]))
        coefs["beta1"] = (float(coef[4]), float(se[4]))
        extra = {}
    elif structure == "uncoupled":
        b0, b1 = coef[0] * np.eye(4), np.full(4, coef[1])
        coefs["alpha0"] = (float(coef[0]), float(se[0]))
        coefs["rest_length"] = (float(coef[1]), float(se[1]))
        extra = {"alpha0_mm_per_deg": float(coef[0]), "rest_length_mm": float(coef[1])}
    else:
        raise FitError(f"unknown structure {structure!r}, expected one of {', '.join(STRUCTURES)}")
    if e_mm is not None and c_mm is not None:  # == t is not None
        for i, ni in enumerate(names):
            coefs[f"e_{ni}"] = (float(e_mm[i]), float(se_e[i]))
        for i, ni in enumerate(names):
            coefs[f"c_{ni}"] = (float(c_mm[i]), float(se_c[i]))
    return _Coef(b0, b1, extra, coefs, e_mm, c_mm)


def _condition_number(theta: np.ndarray, structure: str) -> float:
    full = structure in ("full", "paper")
    return float(np.linalg.cond(design_matrix(theta) if full else stacked_design(theta, structure)))


def fit_structure(
    theta_deg: np.ndarray,
    lengths_mm: np.ndarray,
    structure: str = DEFAULT_STRUCTURE,
    *,
    twist: TwistTerms | None = None,
) -> FitResult:
    """Fit one structure to N states.

    theta_deg: (N, 4) servo angles, deg; lengths_mm: (N, 4) observed HSA lengths, mm.
    ``twist``: also fit per-HSA twist terms e_i t + c_i t^2 (t = tau / tau_scale).
    Raises FitError for too few states, non-finite data, an unknown structure, or angles that
    cannot identify the structure (e.g. a servo that never moves, for ``full``/``paper``).
    """
    if structure not in STRUCTURES:
        raise FitError(f"unknown structure {structure!r}, expected one of {', '.join(STRUCTURES)}")
    theta, lengths = _check_inputs(theta_deg, lengths_mm)
    _check_identifiable(theta, structure)
    if twist is not None:
        t = twist.t(theta)
        if np.ptp(t) * float(twist.tau_scale_deg) < _MIN_SPAN_DEG:
            raise FitError(
                "the twist sum tau never varies in these states: the twist terms "
                "cannot be identified (use --twist off)"
            )
    if structure in ("full", "paper"):
        b0r, b1r = _regression(theta, lengths)[:2]
    else:
        # The regression is reported with every structure when it is identifiable.
        try:
            _check_identifiable(theta, "full")
            b0r, b1r = _regression(theta, lengths)[:2]
        except FitError:
            b0r, b1r = np.full((4, 4), np.nan), np.full(4, np.nan)
    co = _coefficients(theta, lengths, structure, twist)
    n_twist = 0
    if twist is not None:
        n_twist = 4 + _twist_basis(structure, np.asarray(twist.handedness)).shape[1]
    res = FitResult(
        structure=structure,
        beta0_mm_per_deg=co.beta0,
        beta1_mm=co.beta1,
        beta0_regression=b0r,
        beta1_regression=b1r,
        n_params=N_PARAMS[structure] + n_twist,
        n_states=theta.shape[0],
        r2=np.zeros(4),
        residuals=residual_stats(np.zeros((1, 4))),
        condition_number=_condition_number(theta, structure),
        extra=co.extra,
        coefficients=co.coefficients,
        twist=twist,
        twist_e_mm=co.e_mm,
        twist_c_mm=co.c_mm,
    )
    est = res.lengths(theta)
    import dataclasses

    return dataclasses.replace(
        res, r2=r_squared(lengths, est), residuals=residual_stats(est - lengths)
    )


def fit_all(
    theta_deg: np.ndarray, lengths_mm: np.ndarray, structures: tuple[str, ...] = STRUCTURES
) -> dict[str, FitResult]:
    """``fit_structure`` for each structure; raises FitError if any cannot be fitted."""
    return {s: fit_structure(theta_deg, lengths_mm, s) for s in structures}


# ---------------------------------------------------------------------------------------
# The yaw law psi = g tau + psi0 (observed yaw by swing-twist, kinematics.yaw_from_rotation)

# Twist is identifiable (``--twist auto`` turns it on) when tau spans at least this much
# and the observed yaw at least YAW_MIN_SPAN_DEG, with a slope g of at least
# YAW_MIN_T_STAT standard errors.
TAU_MIN_SPAN_DEG = 30.0
YAW_MIN_SPAN_DEG = 0.5
YAW_MIN_T_STAT = 5.0


@dataclass(frozen=True)
class YawFit:
    """psi = yaw_deg_per_deg * tau + yaw0_deg fitted by least squares on N states."""

    yaw_deg_per_deg: float
    yaw0_deg: float
    se_yaw_deg_per_deg: float
    se_yaw0_deg: float
    r2: float
    rms_deg: float
    n_states: int
    tau_span_deg: float
    yaw_span_deg: float

    def as_dict(self) -> dict[str, float]:
        return {
            "yaw_deg_per_deg": self.yaw_deg_per_deg,
            "yaw0_deg": self.yaw0_deg,
            "se_yaw_deg_per_deg": self.se_yaw_deg_per_deg,
            "se_yaw0_deg": self.se_yaw0_deg,
            "r2": self.r2,
            "rms_deg": self.rms_deg,
            "n_states": self.n_states,
            "tau_span_deg": self.tau_span_deg,
            "yaw_span_deg": self.yaw_span_deg,
        }


def fit_yaw_law(tau_deg: np.ndarray, yaw_deg: np.ndarray) -> YawFit:
    """Least squares of the observed yaw (N,) deg on the twist sum tau (N,) deg.

    The yaw is unwrapped first along increasing tau (a yaw law through +-180 deg stays one
    line), then shifted by whole turns so that its mean lies in (-180, 180]."""
    tau = np.asarray(tau_deg, float).reshape(-1)
    yaw = np.asarray(yaw_deg, float).reshape(-1)
    if tau.shape != yaw.shape or tau.size < 3:
        raise FitError(
            f"yaw law: {tau.size} tau and {yaw.size} yaw values, expected the same "
            "number, at least 3"
        )
    order = np.argsort(tau, kind="stable")
    unwrapped = np.empty_like(yaw)
    unwrapped[order] = np.degrees(np.unwrap(np.radians(yaw[order])))
    yaw = unwrapped - 360.0 * np.round(np.mean(unwrapped) / 360.0)
    x = np.column_stack([tau, np.ones_like(tau)])
    coef, se = _ols(x, yaw)
    est = x @ coef
    r2 = float(r_squared(yaw[:, None], est[:, None])[0])
    return YawFit(
        float(coef[0]),
        float(coef[1]),
        float(se[0]),
        float(se[1]),
        r2,
        float(np.sqrt(np.mean((est - yaw) ** 2))),
        int(tau.size),
        float(np.ptp(tau)),
        float(np.ptp(yaw)),
    )


def twist_identifiable(law: YawFit) -> tuple[bool, str]:
    """(identifiable, why): tau spans a useful range and the observed yaw follows it."""
    if law.tau_span_deg < TAU_MIN_SPAN_DEG:
        return False, (
            f"tau spans only {law.tau_span_deg:.3g} deg (< {TAU_MIN_SPAN_DEG:g}): "
            "the sweep never twists the platform"
        )
    if law.yaw_span_deg < YAW_MIN_SPAN_DEG:
        return False, (
            f"the observed yaw spans only {law.yaw_span_deg:.3g} deg (< {YAW_MIN_SPAN_DEG:g})"
        )
    tstat = (
        abs(law.yaw_deg_per_deg) / law.se_yaw_deg_per_deg
        if law.se_yaw_deg_per_deg > 0
        else math.inf
    )
    if tstat < YAW_MIN_T_STAT:
        return False, (
            f"the yaw does not follow tau (slope {law.yaw_deg_per_deg:.3g} deg/deg "
            f"is {tstat:.2g} standard errors, < {YAW_MIN_T_STAT:g})"
        )
    return True, (
        f"tau spans {law.tau_span_deg:.0f} deg and the yaw {law.yaw_span_deg:.2f} "
        f"deg (slope {tstat:.0f} standard errors)"
    )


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
        return {
            "n_params": self.n_params,
            "length_rmse_mm": self.length_rmse_mm,
            "length_mae_mm": self.length_mae_mm,
            "length_rmse_per_hsa_mm": self.length_rmse_per_hsa_mm.tolist(),
            "position_mean_mm": self.position_mean_mm,
            "position_sd_mm": self.position_sd_mm,
            "position_max_mm": self.position_max_mm,
            "position_se_mm": self.position_se_mm,
            "fold_position_mean_mm": self.fold_position_mean_mm.tolist(),
        }


RECOMMENDATION_RULE = (
    "one-standard-error rule: among the structures whose mean held-out position error is "
    "within one standard error (over folds) of the lowest, take the one with the fewest "
    "parameters; ties go to the lower error"
)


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
        return {
            "k": self.k,
            "seed": self.seed,
            "rule": self.rule,
            "recommended": self.recommended,
            "best": self.best,
            "fold_sizes": np.bincount(self.folds, minlength=self.k).tolist(),
            "structures": {s: r.summary() for s, r in self.results.items()},
        }


def recommend(results: dict[str, StructureCV]) -> tuple[str, str]:
    """(recommended, best) by RECOMMENDATION_RULE."""
    best = min(results, key=lambda s: results[s].position_mean_mm)
    limit = results[best].position_mean_mm + results[best].position_se_mm
    # Small tolerance so that an equal error (e.g. noise-free data) counts as within.
    within = [s for s in results if results[s].position_mean_mm <= limit + 1e-9 * max(1.0, limit)]
    chosen = min(within, key=lambda s: (results[s].n_params, results[s].position_mean_mm))
    return chosen, best


def cross_validate(
    theta_deg: np.ndarray,
    lengths_mm: np.ndarray,
    position_mm: np.ndarray,
    hsa_spacing_mm: float,
    k: int = 5,
    seed: int = 0,
    structures: tuple[str, ...] = STRUCTURES,
    rigid_end_mm: float = 0.0,
) -> CrossValidation:
    """K-fold cross-validation of every structure on the same seeded folds.

    theta_deg, lengths_mm: (N, 4); position_mm: (N, 3) observed platform positions in frame
    B, mm. Each fold's states are predicted (lengths, and position through the kinematics,
    with rigid ends ``rigid_end_mm`` when the lengths are those of the bending middles) by
    models fitted on the other folds. Raises FitError when a training set cannot
    identify a structure.
    """
    from hsa_cli import prediction  # the kinematics module depends on nothing here

    theta, lengths = _check_inputs(theta_deg, lengths_mm)
    position = np.asarray(position_mm, dtype=float)
    if position.shape != (theta.shape[0], 3):
        raise FitError(
            f"observed positions have shape {position.shape}, expected ({theta.shape[0]}, 3) mm"
        )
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
                raise FitError(
                    f"cross-validation fold {f + 1} of {k} leaves only "
                    f"{int(train.sum())} training states, expected at least "
                    f"{MIN_STATES}; use fewer folds"
                )
            try:
                _check_identifiable(theta[train], s)
            except FitError as exc:
                raise FitError(f"cross-validation fold {f + 1} of {k}: {exc}") from None
            co = _coefficients(theta[train], lengths[train], s)
            b0, b1 = co.beta0, co.beta1
            len_err[test] = lengths_from_coupling(theta[test], b0, b1) - lengths[test]
            pred = prediction.model_pose(
                theta[test],
                Model(hsa_spacing_mm, b0, b1, rigid_end_mm=float(rigid_end_mm)),
                rotation=False,
            )
            pos_err[test] = np.linalg.norm(np.asarray(pred.position_mm) - position[test], axis=1)
        fold_means = np.array([pos_err[folds == f].mean() for f in range(k)])
        results[s] = StructureCV(
            s,
            N_PARAMS[s],
            len_err,
            pos_err,
            fold_means,
            float(np.std(fold_means, ddof=1) / math.sqrt(k)),
        )
    recommended, best = recommend(results)
    return CrossValidation(k, seed, folds, results, recommended, best)


# ---------------------------------------------------------------------------------------
# Candidate models: a structure, with or without the twist model, with rigid ends a


@dataclass(frozen=True)
class Candidate:
    """One model choice ``hsa fit`` can write: structure, twist model on/off, rigid end."""

    structure: str
    twist: bool = False
    rigid_end_mm: float = 0.0

    @property
    def label(self) -> str:
        return self.structure + ("+twist" if self.twist else "") + f" a={self.rigid_end_mm:g}"


@dataclass
class SweepObservations:
    """What the fit needs of N sweep states: commanded angles theta_deg (N, 4), the pose of
    P in B (rotation (N, 3, 3), position_mm (N, 3)), the HSA radius d_mm and the rig's
    handedness. Observed lengths depend on the rigid end a (``lengths``, cached)."""

    theta_deg: np.ndarray
    rotation: np.ndarray
    position_mm: np.ndarray
    d_mm: float
    handedness: tuple[float, float, float, float] = (1.0, -1.0, 1.0, -1.0)
    _cache: dict[float, np.ndarray] = field(default_factory=dict, repr=False)

    def lengths(self, rigid_end_mm: float = 0.0) -> np.ndarray:
        """(N, 4) chords of the bending middles with rigid ends a (0: corner to corner)."""
        from hsa_cli import kinematics

        a = float(rigid_end_mm)
        if a not in self._cache:
            self._cache[a] = np.asarray(
                kinematics.observed_from_relative(
                    self.rotation, self.position_mm, self.d_mm, a
                ).lengths_mm
            )
        return self._cache[a]

    @property
    def yaw_deg(self) -> np.ndarray:
        from hsa_cli import kinematics

        return np.degrees(kinematics.yaw_from_rotation(self.rotation))

    @property
    def tau_deg(self) -> np.ndarray:
        return np.asarray(self.theta_deg, float) @ np.asarray(self.handedness, float)


@dataclass(frozen=True)
class FittedCandidate:
    candidate: Candidate
    fit: FitResult
    yaw: YawFit | None
    model: Model


def fit_candidate(
    obs: SweepObservations,
    cand: Candidate,
    hsa_spacing_mm: float,
    tau_scale_deg: float = 360.0,
    index: np.ndarray | None = None,
) -> FittedCandidate:
    """Fit ``cand`` to the states ``index`` (all when None) and build its model: the
    coupling, rigid ends, handedness, [twist] (yaw law and length terms) when
    ``cand.twist``, and the fitted range (min/max of each servo angle and of tau)."""
    from hsa_cli.model import Twist

    sel = slice(None) if index is None else index
    theta = np.asarray(obs.theta_deg, float)[sel]
    lengths = obs.lengths(cand.rigid_end_mm)[sel]
    terms = TwistTerms(tau_scale_deg, as_four(obs.handedness)) if cand.twist else None
    fit = fit_structure(theta, lengths, cand.structure, twist=terms)
    tau = theta @ np.asarray(obs.handedness, float)
    yaw = fit_yaw_law(tau, obs.yaw_deg[sel]) if cand.twist else None
    twist = None
    if yaw is not None:  # == cand.twist
        assert fit.twist_e_mm is not None and fit.twist_c_mm is not None  # fitted with terms
        twist = Twist(
            yaw.yaw_deg_per_deg,
            yaw.yaw0_deg,
            float(tau_scale_deg),
            as_four(fit.twist_e_mm),
            as_four(fit.twist_c_mm),
        )
    model = Model(
        hsa_spacing_mm,
        fit.beta0_mm_per_deg.copy(),
        fit.beta1_mm.copy(),
        rigid_end_mm=float(cand.rigid_end_mm),
        handedness=as_four(obs.handedness),
        structure=cand.structure,
        twist=twist,
        theta_min_deg=theta.min(axis=0),
        theta_max_deg=theta.max(axis=0),
        tau_min_deg=float(tau.min()),
        tau_max_deg=float(tau.max()),
    )
    return FittedCandidate(cand, fit, yaw, model)


def pose_errors(
    model: Model, theta_deg: np.ndarray, position_mm: np.ndarray, yaw_deg: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray | None]:
    """(position error (N,) mm, yaw error (N,) deg wrapped to +-180 or None) of ``model``'s
    prediction (``prediction.model_pose``) against observed positions and yaw."""
    from hsa_cli import prediction

    pe = prediction.model_pose(theta_deg, model, rotation=False)
    pos = np.linalg.norm(pe.position_mm - np.asarray(position_mm, float), axis=1)
    if yaw_deg is None:
        return pos, None
    d = np.degrees(pe.yaw_rad) - np.asarray(yaw_deg, float)
    return pos, (d + 180.0) % 360.0 - 180.0


def holdout_errors(
    obs: SweepObservations,
    cand: Candidate,
    hsa_spacing_mm: float,
    k: int = 5,
    seed: int = 0,
    tau_scale_deg: float = 360.0,
) -> np.ndarray:
    """(N,) position error of every state predicted by ``cand`` fitted on the other folds
    (seeded K-fold, the folds of ``cross_validate``)."""
    n = obs.theta_deg.shape[0]
    folds = fold_assignment(n, k, seed)
    err = np.empty(n)
    for f in range(k):
        test = folds == f
        fc = fit_candidate(obs, cand, hsa_spacing_mm, tau_scale_deg, np.flatnonzero(~test))
        err[test] = pose_errors(fc.model, obs.theta_deg[test], obs.position_mm[test])[0]
    return err


RIGID_END_GRID_MM = tuple(float(a) for a in range(0, 31, 2))  # --rigid-end auto: 0..30 mm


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


def fit_hsa_length(angle_deg: np.ndarray, x_mm: np.ndarray, force_n: np.ndarray) -> HsaLengthFit:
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
        raise FitError(
            f"force-displacement columns have shapes {a.shape}, {x.shape}, "
            f"{f.shape}, expected three equal-length columns"
        )
    if not (np.all(np.isfinite(a)) and np.all(np.isfinite(x)) and np.all(np.isfinite(f))):
        raise FitError("force-displacement data contain NaN or inf, expected finite numbers")
    angles = np.unique(a)
    if angles.size < 3:
        raise FitError(
            f"force-displacement data at {angles.size} servo angle(s), expected at "
            "least 3 (a line and its R^2)"
        )
    zero = np.empty(angles.size)
    count = np.empty(angles.size, dtype=int)
    for m, ang in enumerate(angles):
        sel = a == ang
        cross = zero_force_crossings(x[sel], f[sel])
        if cross.size == 0:
            raise FitError(
                f"at {ang:g} deg the force never changes sign ({f[sel].min():.3g} to "
                f"{f[sel].max():.3g} N over {int(sel.sum())} samples): expected a test that "
                "spans the zero-force length"
            )
        zero[m] = cross.mean()
        count[m] = cross.size
    x_design = np.column_stack([angles, np.ones(angles.size)])
    (alpha0, alpha1), *_ = np.linalg.lstsq(x_design, zero, rcond=None)
    est = alpha0 * angles + alpha1
    r2 = float(r_squared(zero[:, None], est[:, None])[0])
    return HsaLengthFit(angles, zero, count, float(alpha0), float(alpha1), r2, est - zero)
