"""Inverse kinematics with a model file's own kinematics (`hsa solve`): the servo angles
that point the platform at (alpha, phi), at a height, and (for a twist model) at a yaw.

The paper's pointing IK (``angles_from_pointing``) gives the answer for a model without
``[twist]`` and rigid ends, and the starting angles (most servo margin) otherwise; then
``angles_from_pose_twist`` meets the platform centre of that pointing and height and the
wanted yaw (default: the yaw the twist law gives at the start) exactly. Both invert the
forward kinematics of :mod:`hsa_cli.kinematics`, which needs none of this (so `hsa
predict`, which imports kinematics on every start, does not load the inverse).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from hsa_cli import kinematics
from hsa_cli.kinematics import (
    _SIGN_DIAGONAL,
    HSA_AZIMUTH_RAD,
    TwistLaw,
    _rigid_end,
    arc_from_position,
    lengths_from_arc_yaw,
    predict,
    predict_twist,
    rotation_from_arc,
    wrap_angle_rad,
)
from hsa_cli.model import Model

# ---------------------------------------------------------------------------------------
# inverse kinematics: angles for a wanted pointing (alpha, phi) and height


@dataclass(frozen=True, eq=False)  # arrays: == is identity
class Solution:
    """Result of ``angles_from_pointing``. Achieved values come from the forward model."""

    theta_deg: np.ndarray  # (4,)
    reachable: bool
    alpha_rad: float  # achieved
    phi_rad: float  # achieved
    position_mm: np.ndarray  # (3,) achieved
    pointing_error_rad: float  # angle between achieved and wanted platform normals
    height_error_mm: float  # achieved z - wanted z (0 when no height was asked)
    height_range_mm: tuple[float, float] | None  # reachable heights for this pointing
    margin_deg: float  # smallest distance of any servo from its range limits


def _normal(alpha: np.ndarray | float, phi: np.ndarray | float) -> np.ndarray:
    return np.stack(
        [np.cos(phi) * np.sin(alpha), np.sin(phi) * np.sin(alpha), np.cos(alpha)], axis=-1
    )


class _Fibre:
    """For a fixed pointing, the servo angles theta(m, t) = beta0^-1 (L(m, t) - beta1).

    m is the chord (== mean length l_S, == height / cos(alpha/2)); t moves length between the
    diagonal pairs (lA + lC vs lB + lD) without changing the arc, which leaves one free
    parameter per height that the solver spends on servo margin.
    """

    def __init__(self, alpha: float, phi: float, model: Model, lo: float, hi: float):
        self.sin_half = np.sin(alpha / 2.0)
        self.delta = model.d_mm * np.cos(HSA_AZIMUTH_RAD - phi)
        self.beta0_inv = np.linalg.inv(model.beta0_mm_per_deg)
        self.beta1 = model.beta1_mm
        self.lo, self.hi = lo, hi

    def lines(self, m: float) -> tuple[np.ndarray, np.ndarray]:
        """theta(m, t) = p + q t at fixed m: returns p (4,), q (4,)."""
        g = 1.0 - 2.0 * self.sin_half * self.delta / m
        p = self.beta0_inv @ (m * g - self.beta1)
        q = self.beta0_inv @ (_SIGN_DIAGONAL * g)
        return p, q

    def best_t(self, m: float) -> tuple[float, float]:
        """max over t of the smallest servo margin at chord m: returns (margin_deg, t)."""
        p, q = self.lines(m)
        c = np.concatenate([p - self.lo, self.hi - p])  # margins are c + e t
        e = np.concatenate([q, -q])
        t_cand = [0.0, -0.99 * m, 0.99 * m]
        de = e[:, None] - e[None, :]
        with np.errstate(divide="ignore", invalid="ignore"):
            tt = (c[None, :] - c[:, None]) / de
        tt = tt[np.isfinite(tt) & (np.abs(tt) < 0.99 * m)]
        t_all = np.concatenate([t_cand, tt])
        margins = np.min(c[:, None] + e[:, None] * t_all[None, :], axis=0)
        i = int(np.argmax(margins))
        return float(margins[i]), float(t_all[i])

    def theta(self, m: float, t: float) -> np.ndarray:
        p, q = self.lines(m)
        return p + q * t


def angles_from_pointing(
    alpha_rad: float,
    phi_rad: float,
    model: Model,
    theta_min_deg: float,
    theta_max_deg: float,
    height_mm: float | None = None,
) -> Solution:
    """Servo angles inside [theta_min, theta_max] that point the platform at (alpha, phi).

    With ``height_mm`` the platform centre's z is held there if reachable, else the closest
    reachable height is used. Without it the height with the most servo margin is chosen.
    Of the one-parameter family of angle sets that give the same arc, the one with the most
    margin to the servo limits is returned. When no height reaches the pointing, the
    closest reachable pointing is found by bounded least squares and ``reachable`` is False.
    alpha_rad must be in [0, pi).
    """
    from scipy.optimize import brentq, least_squares, minimize_scalar

    alpha = float(alpha_rad)
    phi = float(phi_rad)
    if not 0.0 <= alpha < np.pi:
        raise ValueError("alpha_rad must be in [0, pi)")
    if abs(np.linalg.det(model.beta0_mm_per_deg)) < 1e-12:
        raise ValueError("the model's beta0 is singular: it cannot be inverted")
    lo, hi = float(theta_min_deg), float(theta_max_deg)
    fib = _Fibre(alpha, phi, model, lo, hi)
    cos_half = np.cos(alpha / 2.0)

    # The chord m equals the mean length, which is linear in theta: its exact range.
    col = model.beta0_mm_per_deg.mean(axis=0)
    m_min = model.beta1_mm.mean() + np.sum(np.minimum(col * lo, col * hi))
    m_max = model.beta1_mm.mean() + np.sum(np.maximum(col * lo, col * hi))
    grid = np.linspace(m_min, m_max, 241)
    g = np.array([fib.best_t(m)[0] for m in grid])

    def finish(theta: np.ndarray, height_range: tuple[float, float] | None) -> Solution:
        pr = predict(theta, model)
        want_n, got_n = _normal(alpha, phi), _normal(pr.alpha_rad[0], pr.phi_rad[0])
        err = float(np.arctan2(np.linalg.norm(np.cross(want_n, got_n)), want_n @ got_n))
        dz = 0.0 if height_mm is None else float(pr.position_mm[0, 2] - height_mm)
        ok = err < 1e-6 and abs(dz) < 1e-6
        margin = float(min(np.min(theta - lo), np.min(hi - theta)))
        return Solution(
            theta,
            ok,
            float(pr.alpha_rad[0]),
            float(pr.phi_rad[0]),
            pr.position_mm[0],
            err,
            dz,
            height_range,
            margin,
        )

    feasible = g >= 0
    if np.any(feasible):
        # Reachable heights: refine the feasible set's ends to the exact boundary.
        idx = np.flatnonzero(feasible)
        i0, i1 = idx[0], idx[-1]
        f = lambda m: fib.best_t(m)[0]  # noqa: E731
        m_lo = grid[i0] if i0 == 0 else brentq(f, grid[i0 - 1], grid[i0], xtol=1e-10)
        m_hi = grid[i1] if i1 == len(grid) - 1 else brentq(f, grid[i1], grid[i1 + 1], xtol=1e-10)
        height_range = (float(m_lo * cos_half), float(m_hi * cos_half))
        if height_mm is None:
            k = int(np.argmax(g))
            a, b = grid[max(k - 1, 0)], grid[min(k + 1, len(grid) - 1)]
            res = minimize_scalar(
                lambda m: -f(m), bounds=(a, b), method="bounded", options={"xatol": 1e-9}
            )
            m = float(res.x) if -res.fun >= g[k] else float(grid[k])
        else:
            m_want = height_mm / cos_half
            if f(m_want) >= 0:
                m = m_want
            else:  # the nearest reachable height
                cands = [m_lo, m_hi] + [float(x) for x in grid[feasible]]
                m = min(cands, key=lambda x: abs(x - m_want))
        _, t = fib.best_t(m)
        theta = np.clip(fib.theta(m, t), lo, hi)
        return finish(theta, height_range)

    # Not reachable at any height: the closest pointing the servo box allows.
    want_n = _normal(alpha, phi)
    z_scale = 100.0  # mm of height error weighed like one radian of pointing error

    def residual(theta: np.ndarray) -> np.ndarray:
        pr = predict(theta, model)
        r = _normal(pr.alpha_rad, pr.phi_rad)[0] - want_n
        if height_mm is not None:
            r = np.append(r, 1e-3 * (pr.position_mm[0, 2] - height_mm) / z_scale)
        return r

    coarse = np.array(np.meshgrid(*[np.linspace(lo, hi, 7)] * 4, indexing="ij")).reshape(4, -1).T
    pr = predict(coarse, model)
    start = coarse[
        int(np.argmin(np.linalg.norm(_normal(pr.alpha_rad, pr.phi_rad) - want_n, axis=1)))
    ]
    sol = least_squares(
        residual, start, bounds=(np.full(4, lo), np.full(4, hi)), xtol=1e-12, ftol=1e-12
    )
    return finish(np.clip(sol.x, lo, hi), None)


# ---------------------------------------------------------------------------------------
# inverse kinematics with twist: angles for a wanted platform position and yaw


@dataclass(frozen=True, eq=False)  # arrays: == is identity
class PoseSolution:
    """Result of ``angles_from_pose_twist``. Achieved values come from ``predict_twist``."""

    theta_deg: np.ndarray  # (4,)
    reachable: bool  # the pose is met (position within 1e-6 mm, yaw within 1e-8 rad)
    position_mm: np.ndarray  # (3,) achieved
    yaw_rad: float  # achieved
    alpha_rad: float  # achieved
    phi_rad: float  # achieved
    position_error_mm: float  # |achieved - wanted|
    yaw_error_rad: float  # achieved - wanted, wrapped
    margin_deg: float  # smallest distance of any servo from its range limits


def position_from_pointing(
    alpha_rad: float, phi_rad: float, height_mm: float, rigid_end_mm: float = 0.0
) -> np.ndarray:
    """(3,) platform centre in B, mm, of the arc pointing at (alpha, phi) whose centre is at
    height ``height_mm`` (z, with the rigid ends a): chord m = (z - a - a cos alpha) /
    cos(alpha/2), p = a e_z + m (sin(alpha/2) cos phi, sin(alpha/2) sin phi, cos(alpha/2))
    + a n."""
    a = _rigid_end(rigid_end_mm)
    n = _normal(np.float64(alpha_rad), np.float64(phi_rad))
    m = (float(height_mm) - a - a * n[2]) / np.cos(alpha_rad / 2.0)
    sh = np.sin(alpha_rad / 2.0)
    p = np.array([m * sh * np.cos(phi_rad), m * sh * np.sin(phi_rad), m * np.cos(alpha_rad / 2.0)])
    return p + a * n + np.array([0.0, 0.0, a])


def angles_from_pose_twist(
    position_mm,
    yaw_rad: float,
    model: Model,
    law: TwistLaw,
    theta_min_deg: float,
    theta_max_deg: float,
    theta_start_deg=None,
) -> PoseSolution:
    """Servo angles inside [theta_min, theta_max] whose predicted pose (``predict_twist``)
    has its centre at ``position_mm`` (3,) and yaw ``yaw_rad``.

    Four servos, four degrees of freedom (an arc's end point fixes its pointing; the yaw
    fixes what the paper's IK leaves free, the length moved between the diagonal pairs,
    which is exactly the twist direction of tau). Bounded least squares on position (mm)
    and yaw (rad x 100 mm), started from ``theta_start_deg`` or from the paper's inverse of
    the untwisted chords. ``reachable`` is False when the servo box does not reach the pose;
    the answer is then the closest pose it reaches.
    """
    from scipy.optimize import least_squares

    want_p = np.asarray(position_mm, float).reshape(3)
    want_psi = float(yaw_rad)
    lo, hi = float(theta_min_deg), float(theta_max_deg)
    yaw_scale_mm = 100.0

    def residual(theta: np.ndarray) -> np.ndarray:
        pe = predict_twist(theta, model, law, estimator="paper")
        r = pe.position_mm[0] - want_p
        dpsi = float(wrap_angle_rad(pe.yaw_rad[0] - want_psi))
        return np.append(r, dpsi * yaw_scale_mm)

    if theta_start_deg is None:
        # the paper's IK on the untwisted chords of the arc through the target, then servo
        # space through beta0 (clipped): close enough for the least squares to converge
        start = _twist_start(want_p, want_psi, model, law, lo, hi)
    else:
        start = np.clip(np.asarray(theta_start_deg, float).reshape(4), lo, hi)
    sol = least_squares(
        residual,
        start,
        bounds=(np.full(4, lo), np.full(4, hi)),
        xtol=1e-14,
        ftol=1e-14,
        gtol=1e-14,
        x_scale=10.0,
    )
    theta = np.clip(sol.x, lo, hi)
    pe = predict_twist(theta, model, law)
    err_p = float(np.linalg.norm(pe.position_mm[0] - want_p))
    err_psi = float(wrap_angle_rad(pe.yaw_rad[0] - want_psi))
    margin = float(min(np.min(theta - lo), np.min(hi - theta)))
    return PoseSolution(
        theta,
        err_p < 1e-6 and abs(err_psi) < 1e-8,
        pe.position_mm[0],
        float(pe.yaw_rad[0]),
        float(pe.alpha_rad[0]),
        float(pe.phi_rad[0]),
        err_p,
        err_psi,
        margin,
    )


def _twist_start(want_p, want_psi, model: Model, law: TwistLaw, lo, hi) -> np.ndarray:
    a = law.rigid_end_mm
    # the arc end: p - a e_z - a n, n from the arc through p (two fixed-point passes)
    p_arc = want_p - np.array([0.0, 0.0, a])
    for _ in range(3):
        kap, phi, s = arc_from_position(p_arc)
        n = rotation_from_arc(kap, phi, s)[0, :, 2]
        p_arc = want_p - a * n - np.array([0.0, 0.0, a])
    L = lengths_from_arc_yaw(kap, phi, s, np.array([want_psi]), model.d_mm)[0]
    try:
        theta = np.linalg.solve(model.beta0_mm_per_deg, L - model.beta1_mm)
    except np.linalg.LinAlgError:
        theta = np.full(4, 0.5 * (lo + hi))
    return np.clip(theta, lo, hi)


@dataclass(frozen=True)
class Answer:
    """What ``hsa solve`` reports (angles in deg, lengths in mm)."""

    theta_deg: np.ndarray  # (4,)
    reachable: bool
    alpha_deg: float  # achieved
    phi_deg: float
    yaw_deg: float
    position_mm: np.ndarray  # (3,)
    pointing_error_deg: float
    height_error_mm: float
    yaw_error_deg: float | None  # achieved - wanted (None: no yaw was solved for)
    height_range_mm: tuple[float, float] | None
    margin_deg: float
    kinematics: str  # "paper" or "twist"


def solve_pointing(
    alpha_deg: float,
    phi_deg: float,
    height_mm: float | None,
    model: Model,
    theta_min_deg: float,
    theta_max_deg: float,
    yaw_deg: float | None = None,
) -> Answer:
    """Servo angles pointing the platform at (alpha, phi) (and height, and yaw for a twist
    model) with the model file's own kinematics."""
    alpha, phi = np.deg2rad(alpha_deg), np.deg2rad(phi_deg)
    sol = angles_from_pointing(alpha, phi, model, theta_min_deg, theta_max_deg, height_mm)
    if not (model.has_twist or model.rigid_end_mm):
        return Answer(
            sol.theta_deg,
            bool(sol.reachable),
            float(np.rad2deg(sol.alpha_rad)),
            float(np.rad2deg(sol.phi_rad)),
            0.0,
            sol.position_mm,
            float(np.rad2deg(sol.pointing_error_rad)),
            float(sol.height_error_mm),
            None,
            sol.height_range_mm,
            float(sol.margin_deg),
            "paper",
        )
    from hsa_cli.prediction import model_pose

    law = model.law()
    theta0 = sol.theta_deg
    z = (
        float(height_mm)
        if height_mm is not None
        else float(model_pose(theta0, model, rotation=False).position_mm[0, 2])
    )
    psi = (
        float(kinematics.yaw_from_angles(theta0, law)[0])
        if yaw_deg is None
        else float(np.deg2rad(yaw_deg))
    )
    want_p = position_from_pointing(alpha, phi, z, law.rigid_end_mm)
    ps = angles_from_pose_twist(
        want_p, psi, model, law, theta_min_deg, theta_max_deg, theta_start_deg=theta0
    )
    want_n, got_n = _normal(alpha, phi), _normal(ps.alpha_rad, ps.phi_rad)
    err = float(np.arctan2(np.linalg.norm(np.cross(want_n, got_n)), want_n @ got_n))
    dz = 0.0 if height_mm is None else float(ps.position_mm[2] - height_mm)
    ok = bool(ps.reachable) and err < 1e-6 and abs(dz) < 1e-6
    return Answer(
        ps.theta_deg,
        ok,
        float(np.rad2deg(ps.alpha_rad)),
        float(np.rad2deg(ps.phi_rad)),
        float(np.rad2deg(ps.yaw_rad)),
        ps.position_mm,
        float(np.rad2deg(err)),
        dz,
        float(np.rad2deg(ps.yaw_error_rad)),
        None,
        float(ps.margin_deg),
        "twist",
    )
