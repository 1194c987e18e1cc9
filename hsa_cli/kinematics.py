"""Kinematics of the 2x2 HSA platform: servo angles -> HSA lengths -> arc -> platform pose.

Pure numpy, vectorised over N samples (inputs of shape (4,) broadcast to (1, 4) and so on;
outputs keep a leading N axis). Lengths and positions in mm, angles in radians unless the
name ends in ``_deg``; servo angles theta are always in degrees (as the model's beta0 is
in mm/deg).

Geometry (DESIGN.md): frame B at the centre of the HSA bottoms, z up the HSAs, x towards the
A-B midpoint; HSA azimuths A +45, B -45, C -135, D +135 deg at radius d = spacing / sqrt(2).
The platform frame P sits at the centre of the HSA tops.

The paper's formulas are used in forms that are exact at kappa = 0 and stable near it:
(1 - cos(kappa s)) / kappa is written s sin(a/2) sinc(a/2) with a = kappa s, and
(2/kappa) asin(kappa l_S / 2) is written l_S asin(u)/u, both exact limits at 0. With
this geometry the arc formulas invert the corner-to-corner chords of a constant-curvature
deformation exactly (``lengths_from_arc``), which the tests check to 1e-9.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from hsa_cli.model import Model, Offset

HSA_AZIMUTH_RAD = np.deg2rad(np.array([45.0, -45.0, -135.0, 135.0]))
_SIGN_DIAGONAL = np.array([1.0, -1.0, 1.0, -1.0])  # A, C vs B, D (the two diagonal pairs)


# ---------------------------------------------------------------------------------------
# small numerics


def _sinc(x: np.ndarray) -> np.ndarray:
    """sin(x)/x, exactly 1 at 0. No cancellation: sin(x) keeps full relative precision
    near 0, so the plain ratio is accurate; only x == 0 needs the limit."""
    x = np.asarray(x, dtype=float)
    return np.divide(np.sin(x), x, out=np.ones_like(x), where=x != 0)


def _asin_over_x(u: np.ndarray) -> np.ndarray:
    """asin(u)/u for u in [0, 1] (-> 1 at 0; asin keeps full relative precision near 0)."""
    u = np.asarray(u, dtype=float)
    return np.divide(np.arcsin(u), u, out=np.ones_like(u), where=u != 0)


def wrap_angle_rad(angle_rad: np.ndarray | float) -> np.ndarray:
    """Angles wrapped to (-pi, pi]."""
    a = np.asarray(angle_rad, dtype=float)
    return a - 2.0 * np.pi * np.ceil((a - np.pi) / (2.0 * np.pi))


def _as_samples(x: np.ndarray | list | tuple, width: int, what: str) -> np.ndarray:
    arr = np.asarray(x, dtype=float)
    if arr.ndim == 1:
        arr = arr[None, :]
    if arr.ndim != 2 or arr.shape[1] != width:
        raise ValueError(f"{what} must have shape (N, {width}), got {arr.shape}")
    return arr


def corner_points_mm(d_mm: float) -> np.ndarray:
    """(4, 3) positions of the HSA axes A, B, C, D at radius d in their frame (z = 0)."""
    return np.stack([d_mm * np.cos(HSA_AZIMUTH_RAD), d_mm * np.sin(HSA_AZIMUTH_RAD),
                     np.zeros(4)], axis=1)


# ---------------------------------------------------------------------------------------
# forward: theta -> lengths -> arc -> pose


def lengths_from_angles(theta_deg: np.ndarray, beta0_mm_per_deg: np.ndarray,
                        beta1_mm: np.ndarray) -> np.ndarray:
    """HSA lengths L = beta0 @ theta + beta1.

    theta_deg: (N, 4) servo angles, deg; beta0_mm_per_deg: (4, 4); beta1_mm: (4,).
    Returns (N, 4) lengths in mm, order A, B, C, D.
    """
    theta = _as_samples(theta_deg, 4, "theta_deg")
    # (4,4) @ (4,N) is one large GEMM, and its transpose keeps each HSA's column contiguous
    # for arc_from_lengths; both several times faster than (N,4) @ (4,4) on big N.
    lengths_t = np.asarray(beta0_mm_per_deg, float) @ theta.T
    lengths_t += np.asarray(beta1_mm, float)[:, None]
    return lengths_t.T


def arc_from_lengths(lengths_mm: np.ndarray, d_mm: float
                     ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Arc parameters (kappa, phi, s) from the four HSA lengths (the paper's section IV-C).

    lengths_mm: (N, 4), all positive. Returns kappa_per_mm (N,) >= 0, phi_rad (N,) in
    (-pi, pi] (0 for a straight platform), s_mm (N,) the centre arc length.

    phi uses atan2(a - b, a + b) with a = (lC-lA)/(lC+lA), b = (lD-lB)/(lD+lB): identical to
    the paper's atan2(lB lC - lA lD, lC lD - lA lB) (both are those times 2(lA+lC)(lB+lD)/4)
    but free of the cancellation between products of nearly equal lengths. Chords longer
    than any arc of that curvature can span (kappa l_S / 2 > 1, outside any real workspace)
    are clipped to the half circle.
    """
    L = _as_samples(lengths_mm, 4, "lengths_mm")
    lA, lB, lC, lD = np.ascontiguousarray(L.T)  # contiguous rows: no strided arithmetic
    a = (lC - lA) / (lC + lA)
    b = (lD - lB) / (lD + lB)
    kappa = np.hypot(a, b)
    kappa /= d_mm
    phi = np.arctan2(a - b, a + b)
    l_s = lA + lB
    l_s += lC
    l_s += lD
    l_s *= 0.25  # == (lA + lC)/2 == (lB + lD)/2 for consistent chords
    u = kappa * l_s
    u *= 0.5
    np.clip(u, 0.0, 1.0, out=u)
    s = _asin_over_x(u)
    s *= l_s
    return kappa, phi, s


def position_from_lengths(lengths_mm: np.ndarray, d_mm: float) -> np.ndarray:
    """Platform centre in frame B, (N, 3) mm, straight from the four lengths.

    The same point as ``position_from_arc(*arc_from_lengths(L, d))`` without any
    trigonometry: the centre chord l_S leaves the origin at alpha/2 from z, and
    sin(alpha/2) = kappa l_S / 2, cos(phi) = (a + b) / (sqrt(2) kappa d),
    sin(phi) = (a - b) / (sqrt(2) kappa d), so
    p = [l_S^2 (a + b), l_S^2 (a - b)] / (2 sqrt(2) d) and z = l_S sqrt(1 - (kappa l_S / 2)^2).
    Exact at kappa = 0; the fast path for bulk forward kinematics.
    """
    L = _as_samples(lengths_mm, 4, "lengths_mm")
    lA, lB, lC, lD = np.ascontiguousarray(L.T)
    a = (lC - lA) / (lC + lA)
    b = (lD - lB) / (lD + lB)
    l_s = lA + lB
    l_s += lC
    l_s += lD
    l_s *= 0.25
    c = l_s * l_s
    c *= 1.0 / (2.0 * np.sqrt(2.0) * d_mm)
    out = np.empty((3, l_s.size))
    np.multiply(c, a + b, out=out[0])
    np.multiply(c, a - b, out=out[1])
    u2 = a * a
    u2 += b * b
    u2 *= c * c * (2.0 / (l_s * l_s))  # (kappa l_S / 2)^2 = (a^2 + b^2) l_S^2 / (4 d^2)
    np.subtract(1.0, u2, out=u2)
    np.maximum(u2, 0.0, out=u2)  # chords no arc can span: the half circle, as elsewhere
    np.sqrt(u2, out=u2)
    np.multiply(l_s, u2, out=out[2])
    return out.T


def alpha_from_arc(kappa_per_mm: np.ndarray, s_mm: np.ndarray) -> np.ndarray:
    """Bending angle alpha = kappa * s, (N,) rad."""
    return np.asarray(kappa_per_mm, float) * np.asarray(s_mm, float)


def position_from_arc(kappa_per_mm: np.ndarray, phi_rad: np.ndarray, s_mm: np.ndarray
                      ) -> np.ndarray:
    """Platform centre in frame B, (N, 3) mm: the translation of the paper's eq. (T).

    [cos(phi)(1 - cos(ks))/k, sin(phi)(1 - cos(ks))/k, sin(ks)/k], exact at k = 0.
    """
    kappa = np.atleast_1d(np.asarray(kappa_per_mm, float))
    phi = np.atleast_1d(np.asarray(phi_rad, float))
    s = np.atleast_1d(np.asarray(s_mm, float))
    half = kappa * s
    half *= 0.5
    sin_h, cos_h = np.sin(half), np.cos(half)
    s_sinc = np.divide(sin_h, half, out=np.ones_like(half), where=half != 0)
    s_sinc *= s
    # (1 - cos a)/k = s sin(a/2) sinc(a/2) and sin(a)/k = s sinc(a/2) cos(a/2): no 1 - cos
    radial = s_sinc * sin_h
    out = np.empty((3,) + half.shape)
    np.multiply(radial, np.cos(phi), out=out[0])
    np.multiply(radial, np.sin(phi), out=out[1])
    np.multiply(s_sinc, cos_h, out=out[2])
    return out.T


def rotation_from_arc(kappa_per_mm: np.ndarray, phi_rad: np.ndarray, s_mm: np.ndarray
                      ) -> np.ndarray:
    """Platform rotation Rz(phi) Ry(alpha) Rz(-phi), (N, 3, 3): a rotation by alpha about
    the horizontal axis (-sin phi, cos phi, 0)."""
    alpha = np.atleast_1d(alpha_from_arc(kappa_per_mm, s_mm))
    phi = np.broadcast_to(np.atleast_1d(np.asarray(phi_rad, float)), alpha.shape)
    c, s_, cp, sp = np.cos(alpha), np.sin(alpha), np.cos(phi), np.sin(phi)
    v = 1.0 - c
    R = np.empty(alpha.shape + (3, 3))
    R[:, 0, 0] = c + v * sp * sp
    R[:, 0, 1] = -v * cp * sp
    R[:, 0, 2] = s_ * cp
    R[:, 1, 0] = -v * cp * sp
    R[:, 1, 1] = c + v * cp * cp
    R[:, 1, 2] = s_ * sp
    R[:, 2, 0] = -s_ * cp
    R[:, 2, 1] = -s_ * sp
    R[:, 2, 2] = c
    return R


def lengths_from_arc(kappa_per_mm: np.ndarray, phi_rad: np.ndarray, s_mm: np.ndarray,
                     d_mm: float) -> np.ndarray:
    """Exact corner-to-corner chord lengths of a constant-curvature deformation, (N, 4) mm.

    HSA J sits at bending-direction offset delta_J = d cos(psi_J - phi); its chord is
    2 sin(a/2) (1/k - delta_J) = s sinc(a/2) - 2 sin(a/2) delta_J with a = k s.
    """
    kappa = np.atleast_1d(np.asarray(kappa_per_mm, float))
    phi = np.atleast_1d(np.asarray(phi_rad, float))
    s = np.atleast_1d(np.asarray(s_mm, float))
    alpha = kappa * s
    delta = d_mm * np.cos(HSA_AZIMUTH_RAD[None, :] - phi[:, None])
    return (s * _sinc(alpha / 2.0))[:, None] - (2.0 * np.sin(alpha / 2.0))[:, None] * delta


def arc_from_position(position_mm: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The arc (kappa, phi, s) whose end is at ``position_mm`` (N, 3), tangent to z at 0.

    The chord from the origin to p makes the angle alpha/2 with z, so alpha = 2 atan2(r, z),
    s = |p| / sinc(alpha/2), kappa = alpha / s. Exact at r = 0 (kappa = 0, phi = 0).
    """
    p = _as_samples(position_mm, 3, "position_mm")
    r = np.hypot(p[:, 0], p[:, 1])
    phi = np.arctan2(p[:, 1], p[:, 0])
    chord = np.linalg.norm(p, axis=1)
    alpha = 2.0 * np.arctan2(r, p[:, 2])
    s = chord / _sinc(alpha / 2.0)
    kappa = np.divide(alpha, s, out=np.zeros_like(alpha), where=s > 0)
    return kappa, phi, s


@dataclass(frozen=True)
class Prediction:
    """Model prediction for N samples (mm, rad)."""

    theta_deg: np.ndarray  # (N, 4)
    lengths_mm: np.ndarray  # (N, 4)
    kappa_per_mm: np.ndarray  # (N,)
    phi_rad: np.ndarray  # (N,)
    s_mm: np.ndarray  # (N,)
    position_mm: np.ndarray  # (N, 3)
    alpha_rad: np.ndarray  # (N,)


def predict(theta_deg: np.ndarray, model: Model) -> Prediction:
    """Forward kinematics of ``model`` for servo angles (N, 4) deg."""
    theta = _as_samples(theta_deg, 4, "theta_deg")
    lengths = lengths_from_angles(theta, model.beta0_mm_per_deg, model.beta1_mm)
    kappa, phi, s = arc_from_lengths(lengths, model.d_mm)
    return Prediction(theta, lengths, kappa, phi, s, position_from_lengths(lengths, model.d_mm),
                      alpha_from_arc(kappa, s))


# ---------------------------------------------------------------------------------------
# observed: rigid-body poses -> position, alpha, phi, lengths


def matrix_from_quat(quat_xyzw: np.ndarray) -> np.ndarray:
    """Rotation matrices (N, 3, 3) from quaternions (N, 4) x, y, z, w (normalised here)."""
    q = _as_samples(quat_xyzw, 4, "quat_xyzw")
    q = q / np.linalg.norm(q, axis=1, keepdims=True)
    x, y, z, w = q[:, 0], q[:, 1], q[:, 2], q[:, 3]
    R = np.empty((q.shape[0], 3, 3))
    R[:, 0, 0] = 1 - 2 * (y * y + z * z)
    R[:, 0, 1] = 2 * (x * y - z * w)
    R[:, 0, 2] = 2 * (x * z + y * w)
    R[:, 1, 0] = 2 * (x * y + z * w)
    R[:, 1, 1] = 1 - 2 * (x * x + z * z)
    R[:, 1, 2] = 2 * (y * z - x * w)
    R[:, 2, 0] = 2 * (x * z - y * w)
    R[:, 2, 1] = 2 * (y * z + x * w)
    R[:, 2, 2] = 1 - 2 * (x * x + y * y)
    return R


def quat_from_matrix(R: np.ndarray) -> np.ndarray:
    """Quaternions (N, 4) x, y, z, w with w >= 0 from rotation matrices (N, 3, 3).

    Shepperd's method: pick the largest of w, x, y, z to divide by, so it is stable for
    every rotation.
    """
    R = np.asarray(R, dtype=float).reshape(-1, 3, 3)
    tr = R[:, 0, 0] + R[:, 1, 1] + R[:, 2, 2]
    cand = np.stack([tr, R[:, 0, 0], R[:, 1, 1], R[:, 2, 2]], axis=1)
    k = np.argmax(cand, axis=1)
    q = np.empty((R.shape[0], 4))
    for case in range(4):
        m = k == case
        if not np.any(m):
            continue
        r = R[m]
        if case == 0:
            t = np.sqrt(1.0 + tr[m]) * 2
            q[m] = np.stack([(r[:, 2, 1] - r[:, 1, 2]) / t, (r[:, 0, 2] - r[:, 2, 0]) / t,
                             (r[:, 1, 0] - r[:, 0, 1]) / t, 0.25 * t], axis=1)
        elif case == 1:
            t = np.sqrt(1.0 + r[:, 0, 0] - r[:, 1, 1] - r[:, 2, 2]) * 2
            q[m] = np.stack([0.25 * t, (r[:, 0, 1] + r[:, 1, 0]) / t,
                             (r[:, 0, 2] + r[:, 2, 0]) / t, (r[:, 2, 1] - r[:, 1, 2]) / t], axis=1)
        elif case == 2:
            t = np.sqrt(1.0 + r[:, 1, 1] - r[:, 0, 0] - r[:, 2, 2]) * 2
            q[m] = np.stack([(r[:, 0, 1] + r[:, 1, 0]) / t, 0.25 * t,
                             (r[:, 1, 2] + r[:, 2, 1]) / t, (r[:, 0, 2] - r[:, 2, 0]) / t], axis=1)
        else:
            t = np.sqrt(1.0 + r[:, 2, 2] - r[:, 0, 0] - r[:, 1, 1]) * 2
            q[m] = np.stack([(r[:, 0, 2] + r[:, 2, 0]) / t, (r[:, 1, 2] + r[:, 2, 1]) / t,
                             0.25 * t, (r[:, 1, 0] - r[:, 0, 1]) / t], axis=1)
    q *= np.where(q[:, 3:4] < 0, -1.0, 1.0)
    return q / np.linalg.norm(q, axis=1, keepdims=True)


def _apply_offset(R_world_body: np.ndarray, t_world_body_mm: np.ndarray,
                  offset: Offset | None) -> tuple[np.ndarray, np.ndarray]:
    """World pose of a model frame given its rigid body's pose and the frame's offset
    (its pose in the body's frame)."""
    if offset is None:
        return R_world_body, t_world_body_mm
    R_off = matrix_from_quat(offset.quat_xyzw)[0]
    t = t_world_body_mm + R_world_body @ np.asarray(offset.position_mm, float)
    return R_world_body @ R_off, t


def relative_pose(base_position_mm: np.ndarray, base_quat_xyzw: np.ndarray,
                  platform_position_mm: np.ndarray, platform_quat_xyzw: np.ndarray,
                  base_offset: Offset | None = None, platform_offset: Offset | None = None
                  ) -> tuple[np.ndarray, np.ndarray]:
    """Pose of frame P in frame B, T = T_B^-1 T_P, from world poses of the two bodies.

    Positions (N, 3) mm and quaternions (N, 4) xyzw in the mocap world frame; offsets are
    the rig's (pose of B in the base body's frame, of P in the platform body's frame).
    Returns R (N, 3, 3) and t_mm (N, 3).
    """
    Rb, tb = _apply_offset(matrix_from_quat(base_quat_xyzw),
                           _as_samples(base_position_mm, 3, "base_position_mm"), base_offset)
    Rp, tp = _apply_offset(matrix_from_quat(platform_quat_xyzw),
                           _as_samples(platform_position_mm, 3, "platform_position_mm"),
                           platform_offset)
    RbT = np.swapaxes(Rb, 1, 2)
    R = RbT @ Rp
    t = np.einsum("nij,nj->ni", RbT, tp - tb)
    return R, t


@dataclass(frozen=True)
class Observed:
    """What the motion capture says, per sample (mm, rad), in frame B."""

    position_mm: np.ndarray  # (N, 3)
    alpha_rad: np.ndarray  # (N,) angle between the platform's z and the base's z
    phi_rad: np.ndarray  # (N,) atan2(y, x) of the position
    lengths_mm: np.ndarray  # (N, 4) bottom-corner to top-corner distances


def observed_from_relative(R: np.ndarray, t_mm: np.ndarray, d_mm: float) -> Observed:
    """Observed quantities from the pose of P in B (R (N, 3, 3), t_mm (N, 3))."""
    R = np.asarray(R, float).reshape(-1, 3, 3)
    t = _as_samples(t_mm, 3, "t_mm")
    alpha = np.arctan2(np.hypot(R[:, 0, 2], R[:, 1, 2]), R[:, 2, 2])
    phi = np.arctan2(t[:, 1], t[:, 0])
    corners = corner_points_mm(d_mm)  # (4, 3)
    tops = t[:, None, :] + np.einsum("nij,kj->nki", R, corners)
    lengths = np.linalg.norm(tops - corners[None, :, :], axis=2)
    return Observed(t, alpha, phi, lengths)


def observed_from_poses(base_position_mm: np.ndarray, base_quat_xyzw: np.ndarray,
                        platform_position_mm: np.ndarray, platform_quat_xyzw: np.ndarray,
                        d_mm: float, base_offset: Offset | None = None,
                        platform_offset: Offset | None = None) -> Observed:
    """Observed position, alpha, phi and the four lengths from base/platform world poses.

    Positions (N, 3) in mm (recordings store metres: multiply by 1000 first), quaternions
    (N, 4) xyzw. See ``relative_pose`` for the offsets.
    """
    R, t = relative_pose(base_position_mm, base_quat_xyzw, platform_position_mm,
                         platform_quat_xyzw, base_offset, platform_offset)
    return observed_from_relative(R, t, d_mm)


# ---------------------------------------------------------------------------------------
# inverse kinematics: angles for a wanted pointing (alpha, phi) and height


@dataclass(frozen=True)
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


def _normal(alpha: np.ndarray, phi: np.ndarray) -> np.ndarray:
    return np.stack([np.cos(phi) * np.sin(alpha), np.sin(phi) * np.sin(alpha), np.cos(alpha)],
                    axis=-1)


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


def angles_from_pointing(alpha_rad: float, phi_rad: float, model: Model,
                         theta_min_deg: float, theta_max_deg: float,
                         height_mm: float | None = None) -> Solution:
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
        return Solution(theta, ok, float(pr.alpha_rad[0]), float(pr.phi_rad[0]),
                        pr.position_mm[0], err, dz, height_range, margin)

    feasible = g >= 0
    if np.any(feasible):
        # Reachable heights: refine the feasible set's ends to the exact boundary.
        idx = np.flatnonzero(feasible)
        i0, i1 = idx[0], idx[-1]
        f = lambda m: fib.best_t(m)[0]  # noqa: E731
        m_lo = grid[i0] if i0 == 0 else brentq(f, grid[i0 - 1], grid[i0], xtol=1e-10)
        m_hi = grid[i1] if i1 == len(grid) - 1 else brentq(f, grid[i1], grid[i1 + 1],
                                                           xtol=1e-10)
        height_range = (float(m_lo * cos_half), float(m_hi * cos_half))
        if height_mm is None:
            k = int(np.argmax(g))
            a, b = grid[max(k - 1, 0)], grid[min(k + 1, len(grid) - 1)]
            res = minimize_scalar(lambda m: -f(m), bounds=(a, b), method="bounded",
                                  options={"xatol": 1e-9})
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
    start = coarse[int(np.argmin(np.linalg.norm(_normal(pr.alpha_rad, pr.phi_rad) - want_n,
                                                axis=1)))]
    sol = least_squares(residual, start, bounds=(np.full(4, lo), np.full(4, hi)),
                        xtol=1e-12, ftol=1e-12)
    return finish(np.clip(sol.x, lo, hi), None)
