"""Test-only reference implementations of the twin's equilibrium (moved out of
hsa_cli.sim.twin, which used none of them): the energy written from the pose geometry with
closed-form trigonometry, scipy's minimum of it, and DESIGN.md's constant-curvature
transform. Independent of :func:`hsa_cli.sim.twin.solve_equilibrium`'s series, gradient
and Hessian, so the tests can compare the two."""

from __future__ import annotations

import math

import numpy as np

from hsa_cli.sim.twin import Geometry


def _rz(t: float) -> np.ndarray:
    c, s = math.cos(t), math.sin(t)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _ry(t: float) -> np.ndarray:
    c, s = math.cos(t), math.sin(t)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def transform_from_arc(kappa: float, phi: float, s_mm: float, psi: float = 0.0) -> np.ndarray:
    """4x4 T_BP (mm) of the constant-curvature pose (DESIGN.md), then a twist psi about P's z."""
    ks = kappa * s_mm
    if kappa * s_mm < 1e-9:
        p = np.array([0.0, 0.0, s_mm])
    else:
        p = np.array(
            [
                math.cos(phi) * (1 - math.cos(ks)) / kappa,
                math.sin(phi) * (1 - math.cos(ks)) / kappa,
                math.sin(ks) / kappa,
            ]
        )
    T = np.eye(4)
    T[:3, :3] = _rz(phi) @ _ry(ks) @ _rz(-phi) @ _rz(psi)
    T[:3, 3] = p
    return T


def energy_reference(q, free_mm, stiffness_n_per_mm, geo: Geometry) -> float:
    """Total energy (N mm) at the configuration q = (a, b, sigma), written from the pose
    geometry with closed-form trigonometry: free_mm and stiffness_n_per_mm (4,)."""
    a, b, s = (float(x) for x in q)
    alpha = math.hypot(a, b)
    kappa = alpha / s
    phi = math.atan2(b, a)
    bx = np.array(geo.bx_mm)
    by = np.array(geo.by_mm)
    delta = bx * math.cos(phi) + by * math.sin(phi)
    arcs = s * (1.0 - kappa * delta)
    T = transform_from_arc(kappa, phi, s)
    com = T[:3, :3] @ np.array(geo.com_mm) + T[:3, 3]
    elastic = 0.5 * float(np.sum(np.asarray(stiffness_n_per_mm) * (arcs - free_mm) ** 2))
    return elastic + geo.weight_n * float(com[2]) + 0.5 * geo.bending_n_mm2 * kappa**2 * s


def solve_equilibrium_scipy(
    free_mm, stiffness_n_per_mm, geo: Geometry
) -> tuple[float, float, float]:
    """Reference solution (a, b, sigma): scipy.optimize.minimize on :func:`energy_reference`
    (Nelder-Mead, then BFGS from there)."""
    from scipy.optimize import minimize

    free = np.asarray(free_mm, dtype=float)
    k = np.asarray(stiffness_n_per_mm, dtype=float)
    x0 = np.array([1e-3, 1e-3, float(np.mean(free))])
    scale = np.array([1e-2, 1e-2, 1.0])  # a, b ~ 0.1 rad; sigma ~ 100 mm
    res = minimize(
        lambda z: energy_reference(z * scale, free, k, geo),
        x0 / scale,
        method="Nelder-Mead",
        options={"xatol": 1e-9, "fatol": 1e-13, "maxiter": 20000, "maxfev": 40000},
    )
    res = minimize(
        lambda z: energy_reference(z * scale, free, k, geo),
        res.x,
        method="BFGS",
        options={"gtol": 1e-10},
    )
    a, b, s = res.x * scale
    return float(a), float(b), float(s)
