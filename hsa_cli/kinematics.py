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

Beyond the paper (issue 12; docs/kinematics.md, "Beyond the paper"): handedness and the
signed angle sum tau (``twist_sum_deg``), the platform's yaw by swing-twist decomposition
(``yaw_from_rotation``), chords to the yawed platform corners (``lengths_from_arc_yaw``),
the yaw-aware forward kinematics (``pose_from_lengths_yaw``), rigid ends
(``position_with_rigid_ends``, ``arc_position_from_pose``, ``rigid_end_mm`` of the
observed lengths) and the twist law (``TwistLaw``, ``predict_twist``). With no yaw and no
rigid ends all of it is the paper's model bit for bit. The inverse kinematics (pointing and
pose to servo angles) is in :mod:`hsa_cli.solving`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from hsa_cli.model import Model, Offset
from hsa_cli.rotations import (  # noqa: F401  (re-exported: kinematics.matrix_from_quat ...)
    matrix_from_quat,
    quat_from_matrix,
    rotation_about_z,
)

HSA_AZIMUTH_RAD = np.deg2rad(np.array([45.0, -45.0, -135.0, 135.0]))
_SIGN_DIAGONAL = np.array([1.0, -1.0, 1.0, -1.0])  # A, C vs B, D (the two diagonal pairs)
# Samples per block of the paper's forward kinematics: the temporaries of one block (a few
# (16 k,) float arrays) stay in the CPU cache; results are the same bits for any block size.
# The gain over whole-array passes on millions of samples is 1.1-1.7x here, not the 3.6-4.2x
# a memory-bound kernel gets: most of the time is libm's arctan, arcsin, sin and cos, which
# blocking cannot speed up (bench/bench_kinematics.py; docs in its header).
FK_BLOCK = 16_384
_TINY = float(np.finfo(float).tiny)  # the smallest normal double


# ---------------------------------------------------------------------------------------
# small numerics


def _sinc(x: np.ndarray) -> np.ndarray:
    """sin(x)/x, exactly 1 at 0. No cancellation: sin(x) keeps full relative precision
    near 0, so the plain ratio is accurate; only x == 0 needs the limit."""
    x = np.asarray(x, dtype=float)
    return _sin_over(np.sin(x), x)


def _sin_over(sin_x: np.ndarray, x: np.ndarray) -> np.ndarray:
    """sin(x)/x from sin(x), 1 where x == 0: the same bits as a masked divide, without its
    slow masked loop (sin(x) / 1 is 0 there, and adding the mask makes it 1)."""
    zero = x == 0
    out = np.divide(sin_x, np.where(zero, 1.0, x))
    out += zero
    return out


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
    return np.stack(
        [d_mm * np.cos(HSA_AZIMUTH_RAD), d_mm * np.sin(HSA_AZIMUTH_RAD), np.zeros(4)], axis=1
    )


# ---------------------------------------------------------------------------------------
# forward: theta -> lengths -> arc -> pose


def lengths_from_angles(
    theta_deg: np.ndarray, beta0_mm_per_deg: np.ndarray, beta1_mm: np.ndarray
) -> np.ndarray:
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


def _arc_block(
    lt: np.ndarray, d_mm: float, kappa: np.ndarray, phi: np.ndarray, s: np.ndarray
) -> None:
    """The kernel of :func:`arc_from_lengths` on a block: lengths (4, b) rows A..D, results
    written into ``kappa``, ``phi``, ``s`` (b,)."""
    _arc_from_terms(_chord_terms(lt), d_mm, kappa, phi, s)


def _chord_terms(lt: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The terms the arc and the position share, from lengths (4, b) rows A..D: with
    a = (lC-lA)/(lC+lA), b = (lD-lB)/(lD+lB), returns (a + b, a - b, a^2 + b^2, l_S), (b,)
    each."""
    lA, lB, lC, lD = lt
    a = lC - lA
    a /= lC + lA
    b = lD - lB
    b /= lD + lB
    l_s = lA + lB
    l_s += lC
    l_s += lD
    l_s *= 0.25  # == (lA + lC)/2 == (lB + lD)/2 for consistent chords
    q = a * a
    a_plus_b = b * b
    q += a_plus_b
    np.add(a, b, out=a_plus_b)
    a -= b  # a - b from here on
    return a_plus_b, a, q, l_s


def _arc_from_terms(
    terms: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray],
    d_mm: float,
    kappa: np.ndarray,
    phi: np.ndarray,
    s: np.ndarray,
) -> None:
    """kappa, phi, s (b,) from :func:`_chord_terms` into ``kappa``, ``phi``, ``s``.

    The same quantities as hypot(a, b) / d, arctan2(a - b, a + b) and l_S asin(u)/u to a
    few ulp, in fewer, cheaper passes (numpy's hypot and arctan2 are scalar libm loops, 3-4x
    slower than sqrt and arctan): a and b are ratios in [-1, 1] of lengths at any scale, so
    a^2 + b^2 neither overflows nor loses precision to underflow; arctan2(y, x) is
    arctan(y/x), plus copysign(pi, y) where x < 0, and arctan2 itself where x == 0 (the
    straight platform, phi 0). asin(u)/u: u clipped to [tiny, 1], since asin(u) == u for
    every u below ~1e-8, so u = 0 gives exactly 1 with no masked divide.
    """
    x, y, q, l_s = terms
    np.sqrt(q, out=kappa)
    kappa /= d_mm
    on_axis = x == 0
    any_on_axis = bool(on_axis.any())
    if any_on_axis:
        with np.errstate(divide="ignore", invalid="ignore"):
            np.divide(y, x, out=phi)
    else:
        np.divide(y, x, out=phi)
    np.arctan(phi, out=phi)
    quadrant = np.copysign(np.pi, y)
    quadrant *= x < 0
    phi += quadrant
    if any_on_axis:
        phi[on_axis] = np.arctan2(y[on_axis], x[on_axis])
    u = np.multiply(kappa, l_s, out=quadrant)
    u *= 0.5
    np.clip(u, _TINY, 1.0, out=u)
    np.arcsin(u, out=s)
    s /= u
    s *= l_s


def _blocks(n: int, block: int = FK_BLOCK):
    """Slices of ``block`` samples covering 0..n (one slice for n <= block)."""
    return (slice(i, min(n, i + block)) for i in range(0, max(n, 1), block))


def arc_from_lengths(
    lengths_mm: np.ndarray, d_mm: float, *, block: int = FK_BLOCK
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Arc parameters (kappa, phi, s) from the four HSA lengths (the paper's section IV-C).

    lengths_mm: (N, 4), all positive. Returns kappa_per_mm (N,) >= 0, phi_rad (N,) in
    (-pi, pi] (0 for a straight platform), s_mm (N,) the centre arc length.

    phi uses atan2(a - b, a + b) with a = (lC-lA)/(lC+lA), b = (lD-lB)/(lD+lB): identical to
    the paper's atan2(lB lC - lA lD, lC lD - lA lB) (both are those times 2(lA+lC)(lB+lD)/4)
    but free of the cancellation between products of nearly equal lengths. Chords longer
    than any arc of that curvature can span (kappa l_S / 2 > 1, outside any real workspace)
    are clipped to the half circle. Computed in blocks of ``block`` samples (``FK_BLOCK``,
    so the temporaries stay in cache); every block size gives the same bits.
    """
    L = _as_samples(lengths_mm, 4, "lengths_mm")
    n = L.shape[0]
    kappa, phi, s = np.empty(n), np.empty(n), np.empty(n)
    Lt = L.T
    for sl in _blocks(n, block):
        _arc_block(np.ascontiguousarray(Lt[:, sl]), d_mm, kappa[sl], phi[sl], s[sl])
    return kappa, phi, s


def _position_block(lt: np.ndarray, d_mm: float, out: np.ndarray) -> None:
    """The kernel of :func:`position_from_lengths`: lengths (4, b) rows A..D -> ``out``
    (3, b) rows x, y, z."""
    _position_from_terms(_chord_terms(lt), d_mm, out)


def _position_from_terms(
    terms: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray], d_mm: float, out: np.ndarray
) -> None:
    """Position (3, b) rows x, y, z into ``out`` from :func:`_chord_terms` (which it
    leaves as they are)."""
    a_plus_b, a_minus_b, q, l_s = terms
    ll = l_s * l_s
    c = ll * (1.0 / (2.0 * np.sqrt(2.0) * d_mm))
    np.multiply(c, a_plus_b, out=out[0])
    np.multiply(c, a_minus_b, out=out[1])
    u2 = np.multiply(q, ll, out=c)
    u2 *= 1.0 / (4.0 * d_mm * d_mm)  # (kappa l_S / 2)^2 = (a^2 + b^2) l_S^2 / (4 d^2)
    np.subtract(1.0, u2, out=u2)
    np.maximum(u2, 0.0, out=u2)  # chords no arc can span: the half circle, as elsewhere
    np.sqrt(u2, out=u2)
    np.multiply(l_s, u2, out=out[2])


def position_from_lengths(
    lengths_mm: np.ndarray, d_mm: float, *, block: int = FK_BLOCK
) -> np.ndarray:
    """Platform centre in frame B, (N, 3) mm, straight from the four lengths.

    The same point as ``position_from_arc(*arc_from_lengths(L, d))`` without any
    trigonometry: the centre chord l_S leaves the origin at alpha/2 from z, and
    sin(alpha/2) = kappa l_S / 2, cos(phi) = (a + b) / (sqrt(2) kappa d),
    sin(phi) = (a - b) / (sqrt(2) kappa d), so
    p = [l_S^2 (a + b), l_S^2 (a - b)] / (2 sqrt(2) d) and z = l_S sqrt(1 - (kappa l_S / 2)^2).
    Exact at kappa = 0; the fast path for bulk forward kinematics. In blocks of ``block``
    samples (same bits for every block size).
    """
    L = _as_samples(lengths_mm, 4, "lengths_mm")
    n = L.shape[0]
    out = np.empty((3, n))
    Lt = L.T
    for sl in _blocks(n, block):
        _position_block(np.ascontiguousarray(Lt[:, sl]), d_mm, out[:, sl])
    return out.T


def alpha_from_arc(kappa_per_mm: np.ndarray, s_mm: np.ndarray) -> np.ndarray:
    """Bending angle alpha = kappa * s, (N,) rad."""
    return np.asarray(kappa_per_mm, float) * np.asarray(s_mm, float)


def _position_arc_block(kappa: np.ndarray, phi: np.ndarray, s: np.ndarray, out: np.ndarray) -> None:
    half = kappa * s
    half *= 0.5
    sin_h, cos_h = np.sin(half), np.cos(half)
    s_sinc = _sin_over(sin_h, half)
    s_sinc *= s
    # (1 - cos a)/k = s sin(a/2) sinc(a/2) and sin(a)/k = s sinc(a/2) cos(a/2): no 1 - cos
    radial = s_sinc * sin_h
    np.multiply(radial, np.cos(phi), out=out[0])
    np.multiply(radial, np.sin(phi), out=out[1])
    np.multiply(s_sinc, cos_h, out=out[2])


def position_from_arc(
    kappa_per_mm: np.ndarray, phi_rad: np.ndarray, s_mm: np.ndarray, *, block: int = FK_BLOCK
) -> np.ndarray:
    """Platform centre in frame B, (N, 3) mm: the translation of the paper's eq. (T).

    [cos(phi)(1 - cos(ks))/k, sin(phi)(1 - cos(ks))/k, sin(ks)/k], exact at k = 0. In
    blocks of ``block`` samples.
    """
    kappa, phi, s = np.broadcast_arrays(
        np.atleast_1d(np.asarray(kappa_per_mm, float)),
        np.atleast_1d(np.asarray(phi_rad, float)),
        np.atleast_1d(np.asarray(s_mm, float)),
    )
    out = np.empty((3,) + kappa.shape)
    if kappa.ndim != 1:
        _position_arc_block(kappa, phi, s, out)
        return out.T
    for sl in _blocks(kappa.shape[0], block):
        _position_arc_block(kappa[sl], phi[sl], s[sl], out[:, sl])
    return out.T


def _rotation_arc_block(alpha: np.ndarray, phi: np.ndarray, R: np.ndarray) -> None:
    """R (b, 3, 3) of angles (b,): each product computed once and written in place (the
    trigonometry is most of the time; the rest is kept to one pass per entry)."""
    c, s_, cp, sp = np.cos(alpha), np.sin(alpha), np.cos(phi), np.sin(phi)
    v = np.subtract(1.0, c)
    t = v * sp
    np.multiply(t, sp, out=R[:, 0, 0])
    R[:, 0, 0] += c
    t *= cp  # v cp sp
    np.negative(t, out=R[:, 0, 1])
    R[:, 1, 0] = R[:, 0, 1]
    np.multiply(v, cp, out=t)
    t *= cp
    np.add(c, t, out=R[:, 1, 1])
    np.multiply(s_, cp, out=R[:, 0, 2])
    np.multiply(s_, sp, out=R[:, 1, 2])
    np.negative(R[:, 0, 2], out=R[:, 2, 0])
    np.negative(R[:, 1, 2], out=R[:, 2, 1])
    R[:, 2, 2] = c


def rotation_from_arc(
    kappa_per_mm: np.ndarray, phi_rad: np.ndarray, s_mm: np.ndarray, *, block: int = FK_BLOCK
) -> np.ndarray:
    """Platform rotation Rz(phi) Ry(alpha) Rz(-phi), (N, 3, 3): a rotation by alpha about
    the horizontal axis (-sin phi, cos phi, 0). In blocks of ``block`` samples."""
    alpha = np.atleast_1d(alpha_from_arc(kappa_per_mm, s_mm))
    phi = np.broadcast_to(np.atleast_1d(np.asarray(phi_rad, float)), alpha.shape)
    R = np.empty(alpha.shape + (3, 3))
    if alpha.ndim != 1:
        _rotation_arc_block(alpha, phi, R)
        return R
    for sl in _blocks(alpha.shape[0], block):
        _rotation_arc_block(alpha[sl], phi[sl], R[sl])
    return R


def lengths_from_arc(
    kappa_per_mm: np.ndarray, phi_rad: np.ndarray, s_mm: np.ndarray, d_mm: float
) -> np.ndarray:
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


@dataclass(frozen=True, eq=False)  # arrays: == is identity
class Prediction:
    """Model prediction for N samples (mm, rad)."""

    theta_deg: np.ndarray  # (N, 4)
    lengths_mm: np.ndarray  # (N, 4)
    kappa_per_mm: np.ndarray  # (N,)
    phi_rad: np.ndarray  # (N,)
    s_mm: np.ndarray  # (N,)
    position_mm: np.ndarray  # (N, 3)
    alpha_rad: np.ndarray  # (N,)


def predict(theta_deg: np.ndarray, model: Model, *, block: int = FK_BLOCK) -> Prediction:
    """Forward kinematics of ``model`` for servo angles (N, 4) deg.

    One pass per block of ``block`` samples (lengths, arc and position of a block while it
    is in cache); the same bits as the unblocked chain ``lengths_from_angles`` ->
    ``arc_from_lengths``, ``position_from_lengths``, ``alpha_from_arc``.
    """
    theta = _as_samples(theta_deg, 4, "theta_deg")
    n = theta.shape[0]
    beta0 = np.asarray(model.beta0_mm_per_deg, float)
    beta1 = np.asarray(model.beta1_mm, float)[:, None]
    d = model.d_mm
    lengths_t = np.empty((4, n))
    kappa, phi, s = np.empty(n), np.empty(n), np.empty(n)
    pos_t = np.empty((3, n))
    for sl in _blocks(n, block):
        lt = lengths_t[:, sl]
        np.matmul(beta0, theta[sl].T, out=lt)  # (4, b), as lengths_from_angles
        lt += beta1
        terms = _chord_terms(lt)  # shared by the arc and the position
        _arc_from_terms(terms, d, kappa[sl], phi[sl], s[sl])
        _position_from_terms(terms, d, pos_t[:, sl])
    return Prediction(theta, lengths_t.T, kappa, phi, s, pos_t.T, alpha_from_arc(kappa, s))


# ---------------------------------------------------------------------------------------
# observed: rigid-body poses -> position, alpha, phi, lengths


def _apply_offset(
    R_world_body: np.ndarray, t_world_body_mm: np.ndarray, offset: Offset | None
) -> tuple[np.ndarray, np.ndarray]:
    """World pose of a model frame given its rigid body's pose and the frame's offset
    (its pose in the body's frame)."""
    if offset is None:
        return R_world_body, t_world_body_mm
    R_off = matrix_from_quat(offset.quat_xyzw)[0]
    t = t_world_body_mm + R_world_body @ np.asarray(offset.position_mm, float)
    return R_world_body @ R_off, t


def relative_pose(
    base_position_mm: np.ndarray,
    base_quat_xyzw: np.ndarray,
    platform_position_mm: np.ndarray,
    platform_quat_xyzw: np.ndarray,
    base_offset: Offset | None = None,
    platform_offset: Offset | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Pose of frame P in frame B, T = T_B^-1 T_P, from world poses of the two bodies.

    Positions (N, 3) mm and quaternions (N, 4) xyzw in the mocap world frame; offsets are
    the rig's (pose of B in the base body's frame, of P in the platform body's frame).
    Returns R (N, 3, 3) and t_mm (N, 3).
    """
    Rb, tb = _apply_offset(
        matrix_from_quat(base_quat_xyzw),
        _as_samples(base_position_mm, 3, "base_position_mm"),
        base_offset,
    )
    Rp, tp = _apply_offset(
        matrix_from_quat(platform_quat_xyzw),
        _as_samples(platform_position_mm, 3, "platform_position_mm"),
        platform_offset,
    )
    RbT = np.swapaxes(Rb, 1, 2)
    R = RbT @ Rp
    t = np.einsum("nij,nj->ni", RbT, tp - tb)
    return R, t


@dataclass(frozen=True, eq=False)  # arrays: == is identity
class Observed:
    """What the motion capture says, per sample (mm, rad), in frame B."""

    position_mm: np.ndarray  # (N, 3)
    alpha_rad: np.ndarray  # (N,) angle between the platform's z and the base's z
    phi_rad: np.ndarray  # (N,) atan2(y, x) of the position
    lengths_mm: np.ndarray  # (N, 4) bottom-corner to top-corner distances (see rigid ends)
    yaw_rad: np.ndarray | None = None  # (N,) swing-twist yaw about B's z (yaw_from_rotation)


def observed_from_relative(
    R: np.ndarray, t_mm: np.ndarray, d_mm: float, rigid_end_mm: float = 0.0
) -> Observed:
    """Observed quantities from the pose of P in B (R (N, 3, 3), t_mm (N, 3)).

    With ``rigid_end_mm`` = a > 0 the lengths are the chords of the bending middle of each
    HSA: from its bottom corner raised by a along B's z to its top corner lowered by a along
    P's z (see ``arc_position_from_pose``); a = 0 gives the corner-to-corner distances.
    """
    R = np.asarray(R, float).reshape(-1, 3, 3)
    t = _as_samples(t_mm, 3, "t_mm")
    alpha = np.arctan2(np.hypot(R[:, 0, 2], R[:, 1, 2]), R[:, 2, 2])
    phi = np.arctan2(t[:, 1], t[:, 0])
    corners = corner_points_mm(d_mm)  # (4, 3)
    tops = t[:, None, :] + np.einsum("nij,kj->nki", R, corners)
    a = _rigid_end(rigid_end_mm)
    if a:
        tops -= a * R[:, None, :, 2]  # top corners lowered along the platform normal
        tops[:, :, 2] -= a  # == bottoms raised along B's z
    lengths = np.linalg.norm(tops - corners[None, :, :], axis=2)
    return Observed(t, alpha, phi, lengths, yaw_from_rotation(R))


def observed_from_poses(
    base_position_mm: np.ndarray,
    base_quat_xyzw: np.ndarray,
    platform_position_mm: np.ndarray,
    platform_quat_xyzw: np.ndarray,
    d_mm: float,
    base_offset: Offset | None = None,
    platform_offset: Offset | None = None,
    rigid_end_mm: float = 0.0,
) -> Observed:
    """Observed position, alpha, phi, yaw and the four lengths from base/platform world poses.

    Positions (N, 3) in mm (recordings store metres: multiply by 1000 first), quaternions
    (N, 4) xyzw. See ``relative_pose`` for the offsets, ``observed_from_relative`` for
    ``rigid_end_mm``.
    """
    R, t = relative_pose(
        base_position_mm,
        base_quat_xyzw,
        platform_position_mm,
        platform_quat_xyzw,
        base_offset,
        platform_offset,
    )
    return observed_from_relative(R, t, d_mm, rigid_end_mm)


# ---------------------------------------------------------------------------------------
# beyond the paper: handedness, platform yaw, rigid ends (docs/kinematics.md, "Twist")
#
# The HSAs alternate in handedness (A/C one hand, B/D the other). The platform yaws about
# its own normal by psi, roughly in proportion to the handedness-signed angle sum
# tau = sum_i h_i theta_i; the HSA lengths are then the chords from the base corners to the
# YAWED platform corners, and the platform's rotation is R_arc Rz(psi). Each HSA may have
# straight rigid ends of length a at both ends: the arc covers the middle only, from the
# base corner raised by a along B's z to the platform corner lowered by a along P's z, and
# the platform centre is a e_z + p_arc + a n (n = the platform normal).
#
# Internally the arc is written as (m, w): m the centre chord (= l_S of the paper), w the
# horizontal vector sin(alpha/2) (cos phi, sin phi). Then p_arc = (m w, m sqrt(1 - |w|^2)),
# the rotation R_arc has quaternion (-w_y, w_x, 0, sqrt(1 - |w|^2)), and with
# u_i = w . c_i (c_i the unit corner direction), e_i = w . (Rz(psi) c_i - c_i) and
# c0_i = m - 2 d u_i (the untwisted chord, exactly lengths_from_arc) every yawed chord is
#   chord_i^2 = c0_i^2 - 2 d e_i c0_i + 2 d^2 (1 - cos psi),
# a polynomial in (m, w): cheap values and an analytic Jacobian.

HANDEDNESS_SIGNS = _SIGN_DIAGONAL.copy()  # the paper's arrangement: A, C right; B, D left
HAND_SIGN = {"right": 1.0, "left": -1.0}
_CX = np.cos(HSA_AZIMUTH_RAD)[:, None]  # (4, 1) unit corner directions (for (4, n) blocks)
_CY = np.sin(HSA_AZIMUTH_RAD)[:, None]
YAW_BLOCK = 16_384  # samples per block of the yaw-aware forward kinematics (stays in cache)


def handedness_signs(hands) -> np.ndarray:
    """(4,) signs h of HSAs A..D from four names "right" (+1) / "left" (-1) or four +-1.

    Raises ValueError naming the bad entry.
    """
    vals = list(hands) if not isinstance(hands, str) else [hands]
    if len(vals) != 4:
        raise ValueError(f"handedness must name 4 HSAs (A, B, C, D), got {len(vals)}")
    out = np.empty(4)
    for i, v in enumerate(vals):
        if isinstance(v, str) and v in HAND_SIGN:
            out[i] = HAND_SIGN[v]
        elif not isinstance(v, str | bool) and v in (1, -1):
            out[i] = float(v)
        else:
            raise ValueError(f"handedness of HSA {'ABCD'[i]} = {v!r}, expected 'left' or 'right'")
    return out


def twist_sum_deg(theta_deg: np.ndarray, handedness: np.ndarray | None = None) -> np.ndarray:
    """Handedness-signed angle sum tau = sum_i h_i theta_i, (N,) deg.

    theta_deg: (N, 4) servo angles A..D, deg; handedness: (4,) signs +-1 (default the
    paper's alternating arrangement ``HANDEDNESS_SIGNS``: A, C +1; B, D -1). |tau| is
    largest when the diagonal pairs are driven in opposite senses.
    """
    theta = _as_samples(theta_deg, 4, "theta_deg")
    h = HANDEDNESS_SIGNS if handedness is None else np.asarray(handedness, float)
    if h.shape != (4,):
        raise ValueError(f"handedness must have shape (4,), got {h.shape}")
    return theta @ h


def yaw_from_rotation(R: np.ndarray) -> np.ndarray:
    """Yaw psi (N,) rad in (-pi, pi] of rotations R (N, 3, 3) about the base normal z.

    Swing-twist decomposition R = R_swing Rz(psi), R_swing a rotation about a horizontal
    axis: with R's quaternion (x, y, z, w), psi = 2 atan2(z, w). Written on the matrix as
    atan2(R10 - R01, R00 + R11) (= atan2(4 w z, 2 (w^2 - z^2)), the same angle), which is
    well conditioned for every yaw; undefined only for a swing of 180 deg. For the arc's
    R_arc Rz(psi) it returns psi exactly (R_arc has no twist).
    """
    R = np.asarray(R, float).reshape(-1, 3, 3)
    return np.arctan2(R[:, 1, 0] - R[:, 0, 1], R[:, 0, 0] + R[:, 1, 1])


def _rigid_end(rigid_end_mm: float) -> float:
    a = float(rigid_end_mm)
    if not (np.isfinite(a) and a >= 0.0):
        raise ValueError(f"rigid_end_mm = {rigid_end_mm!r}, expected a length >= 0 in mm")
    return a


def arc_position_from_pose(R: np.ndarray, t_mm: np.ndarray, rigid_end_mm: float) -> np.ndarray:
    """End of the bending middle, p_arc = t - a e_z - a n, (N, 3) mm, from the pose of P in
    B (R (N, 3, 3), t (N, 3) mm) with rigid ends a mm (n = R's third column)."""
    R = np.asarray(R, float).reshape(-1, 3, 3)
    t = _as_samples(t_mm, 3, "t_mm")
    a = _rigid_end(rigid_end_mm)
    p = t - a * R[:, :, 2]
    p[:, 2] -= a
    return p


def position_with_rigid_ends(
    arc_position_mm: np.ndarray, R: np.ndarray, rigid_end_mm: float
) -> np.ndarray:
    """Platform centre a e_z + p_arc + a n, (N, 3) mm: the inverse of
    ``arc_position_from_pose``. a = 0 returns ``arc_position_mm`` unchanged."""
    p = _as_samples(arc_position_mm, 3, "arc_position_mm")
    a = _rigid_end(rigid_end_mm)
    if not a:
        return p
    R = np.asarray(R, float).reshape(-1, 3, 3)
    out = p + a * R[:, :, 2]
    out[:, 2] += a
    return out


def rotation_from_arc_yaw(
    kappa_per_mm: np.ndarray, phi_rad: np.ndarray, s_mm: np.ndarray, yaw_rad: np.ndarray
) -> np.ndarray:
    """Platform rotation R_arc Rz(psi), (N, 3, 3). psi = 0 gives ``rotation_from_arc``
    bit for bit."""
    R = rotation_from_arc(kappa_per_mm, phi_rad, s_mm)
    return _apply_yaw(R, np.broadcast_to(np.atleast_1d(np.asarray(yaw_rad, float)), R.shape[:1]))


def _apply_yaw(R: np.ndarray, psi: np.ndarray) -> np.ndarray:
    """R Rz(psi) in place on R's first two columns (exact for psi = 0)."""
    c, s = np.cos(psi)[:, None], np.sin(psi)[:, None]
    x, y = R[:, :, 0].copy(), R[:, :, 1]
    R[:, :, 0] = x * c + y * s
    R[:, :, 1] = y * c - x * s
    return R


def _yaw_terms(psi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(1 - cos psi, sin psi) without cancellation: 1 - cos psi = 2 sin^2(psi/2)."""
    h = np.sin(0.5 * psi)
    return 2.0 * h * h, np.sin(psi)


def _mw_from_arc(kappa, phi, s):
    kappa = np.atleast_1d(np.asarray(kappa, float))
    phi = np.atleast_1d(np.asarray(phi, float))
    s = np.atleast_1d(np.asarray(s, float))
    half = 0.5 * kappa * s
    sig = np.sin(half)
    return s * _sinc(half), sig * np.cos(phi), sig * np.sin(phi)


def lengths_from_arc_yaw(
    kappa_per_mm: np.ndarray,
    phi_rad: np.ndarray,
    s_mm: np.ndarray,
    yaw_rad: np.ndarray,
    d_mm: float,
) -> np.ndarray:
    """Chords (N, 4) mm from the base corners to the platform corners of the arc
    (kappa, phi, s) followed by a yaw psi about P's z: |p_arc + R_arc Rz(psi) c_i - c_i|.

    With rigid ends these are the chords of the bending middles (the corners raised and
    lowered by a; a does not enter). psi = 0 gives ``lengths_from_arc`` (to rounding).
    """
    m, wx, wy = _mw_from_arc(kappa_per_mm, phi_rad, s_mm)
    psi = np.broadcast_to(np.atleast_1d(np.asarray(yaw_rad, float)), m.shape)
    ch, sp = _yaw_terms(psi)
    u = _CX * wx + _CY * wy
    e = -ch * u + sp * (_CX * wy - _CY * wx)
    c0 = m - 2.0 * d_mm * u
    return np.sqrt(c0 * c0 - 2.0 * d_mm * e * c0 + 2.0 * d_mm * d_mm * ch).T


def _closed_form_mw(lA, lB, lC, lD, d_mm):
    """The paper's closed form in (m, w) coordinates, with the pieces its Jacobian needs."""
    sac, sbd = lA + lC, lB + lD
    a = (lC - lA) / sac
    b = (lD - lB) / sbd
    m = 0.25 * (sac + sbd)
    k = m * (1.0 / (2.0 * np.sqrt(2.0) * d_mm))
    return m, k * (a + b), k * (a - b), a, b, sac, sbd


def _solve3(M, r):
    """Solve the (3, 3, n) systems M x = r (r (3, n)) by Cramer's rule, vectorised."""
    (a, b, c), (d, e, f), (g, h, i) = M
    A = e * i - f * h
    B = f * g - d * i
    C = d * h - e * g
    det = a * A + b * B + c * C
    r0, r1, r2 = r
    x0 = (A * r0 + (c * h - b * i) * r1 + (b * f - c * e) * r2) / det
    x1 = (B * r0 + (a * i - c * g) * r1 + (c * d - a * f) * r2) / det
    x2 = (C * r0 + (b * g - a * h) * r1 + (a * e - b * d) * r2) / det
    return x0, x1, x2


def _yaw_gradients(ch, sp):
    """d e_i / d w_x and d e_i / d w_y, (4, n): they depend on the yaw only."""
    return -ch * _CX - sp * _CY, -ch * _CY + sp * _CX


def _yaw_chord_parts(m, wx, wy, ch, gx, gy, d):
    """e, c0, chord^2 - c0^2 and the yawed chords c, all (4, n)."""
    e = gx * wx
    e += gy * wy
    c0 = _CX * wx
    c0 += _CY * wy
    c0 *= -2.0 * d
    c0 += m
    D = e * c0
    D -= d * ch
    D *= -2.0 * d  # chord^2 - c0^2 = 2 d (d (1 - cos psi) - e c0)
    c = c0 * c0
    c += D
    np.sqrt(c, out=c)
    return e, c0, D, c


def _arc_mw_yaw_paper(L, psi, d, tol_mm, max_iter):
    """(m, wx, wy) and the twist-corrected lengths L' (4, n) of the 'paper' estimator."""
    lA, lB, lC, lD = L
    m, wx, wy = _closed_form_mw(lA, lB, lC, lD, d)[:3]
    ch, sp = _yaw_terms(psi)
    if not np.any(psi):
        return m, wx, wy, L
    K = 1.0 / (2.0 * np.sqrt(2.0) * d)
    gx, gy = _yaw_gradients(ch, sp)
    for _ in range(max_iter):
        e, c0, D, c = _yaw_chord_parts(m, wx, wy, ch, gx, gy, d)
        delta = D / (c + c0)  # yawed minus untwisted chord, without cancellation
        Lp = L - delta
        pA, pB, pC, pD = Lp
        m1, wx1, wy1, a, b, sac, sbd = _closed_form_mw(pA, pB, pC, pD, d)
        r = (m - m1, wx - wx1, wy - wy1)  # G(x) = x - P(L - delta(x))
        # Jacobian G' = I + P'(L') delta'(x): delta' analytic (4 x 3), P' of the closed form
        q = (c0 - d * e) / c - 1.0  # d delta / d m
        t = d * c0 / c
        dDx = -2.0 * d * q * _CX - t * gx  # d delta / d wx
        dDy = -2.0 * d * q * _CY - t * gy
        # P': dm/dL_i = 1/4; dw/dL_i = K [(a +- b)/4 + m (da_i +- db_i)]
        ia, ib = 2.0 / (sac * sac), 2.0 / (sbd * sbd)
        da = (-ia * pC, 0.0, ia * pA, 0.0)
        db = (0.0, -ib * pD, 0.0, ib * pB)
        apb, amb = 0.25 * (a + b), 0.25 * (a - b)
        M = [
            [1.0 + 0.25 * q.sum(axis=0), 0.25 * dDx.sum(axis=0), 0.25 * dDy.sum(axis=0)],
            [0.0, 1.0, 0.0],
            [0.0, 0.0, 1.0],
        ]
        for j in range(4):
            px = K * (apb + m1 * (da[j] + db[j]))
            py = K * (amb + m1 * (da[j] - db[j]))
            M[1][0] = M[1][0] + px * q[j]
            M[1][1] = M[1][1] + px * dDx[j]
            M[1][2] = M[1][2] + px * dDy[j]
            M[2][0] = M[2][0] + py * q[j]
            M[2][1] = M[2][1] + py * dDx[j]
            M[2][2] = M[2][2] + py * dDy[j]
        sm, sx, sy = _solve3(M, r)
        m = m - sm
        wx = wx - sx
        wy = wy - sy
        if np.max(np.abs(sm)) < tol_mm and np.max(np.abs(sx) + np.abs(sy)) * d < tol_mm:
            break
    e, c0, D, c = _yaw_chord_parts(m, wx, wy, ch, gx, gy, d)
    return m, wx, wy, L - D / (c + c0)


def _arc_mw_yaw_lsq(L, psi, d, tol_mm, max_iter):
    """(m, wx, wy) minimising sum_i (yawed chord_i - L_i)^2 by Gauss-Newton."""
    lA, lB, lC, lD = L
    m, wx, wy = _closed_form_mw(lA, lB, lC, lD, d)[:3]
    ch, sp = _yaw_terms(psi)
    gx, gy = _yaw_gradients(ch, sp)
    for _ in range(max_iter):
        e, c0, D, c = _yaw_chord_parts(m, wx, wy, ch, gx, gy, d)
        res = c - L
        q = (c0 - d * e) / c
        t = d * c0 / c
        jm = q
        jx = -2.0 * d * q * _CX - t * gx
        jy = -2.0 * d * q * _CY - t * gy
        mm, mx, my = (jm * jm).sum(0), (jm * jx).sum(0), (jm * jy).sum(0)
        xx, xy, yy = (jx * jx).sum(0), (jx * jy).sum(0), (jy * jy).sum(0)
        M = [[mm, mx, my], [mx, xx, xy], [my, xy, yy]]
        sm, sx, sy = _solve3(M, ((jm * res).sum(0), (jx * res).sum(0), (jy * res).sum(0)))
        m = m - sm
        wx = wx - sx
        wy = wy - sy
        if np.max(np.abs(sm)) < tol_mm and np.max(np.abs(sx) + np.abs(sy)) * d < tol_mm:
            break
    return m, wx, wy


ESTIMATORS = ("paper", "least_squares")


@dataclass(frozen=True, eq=False)  # arrays: == is identity
class PoseEstimate:
    """Arc and platform pose for N samples (mm, rad): the yaw-aware forward kinematics."""

    lengths_mm: np.ndarray  # (N, 4) the lengths it was given
    yaw_rad: np.ndarray  # (N,) psi, about P's z after the bend
    kappa_per_mm: np.ndarray  # (N,)
    phi_rad: np.ndarray  # (N,)
    s_mm: np.ndarray  # (N,) centre arc length of the bending middle
    alpha_rad: np.ndarray  # (N,) bending angle kappa s
    position_mm: np.ndarray  # (N, 3) platform centre (with the rigid ends)
    rotation: np.ndarray | None  # (N, 3, 3) R_arc Rz(psi), or None when not asked for


def pose_from_lengths_yaw(
    lengths_mm: np.ndarray,
    yaw_rad: np.ndarray | float,
    d_mm: float,
    rigid_end_mm: float = 0.0,
    *,
    estimator: str = "paper",
    rotation: bool = True,
    tol_mm: float = 1e-7,
    max_iter: int = 12,
) -> PoseEstimate:
    """Yaw-aware forward kinematics: the arc, position and rotation for HSA lengths L
    (N, 4) mm (chords of the bending middles) and platform yaw psi (N,) rad (or a scalar).

    ``estimator``:

    * ``"paper"`` (default): the paper's closed form applied to the lengths with the yaw's
      effect removed, i.e. the arc x with x = P(L - (chord_psi(x) - chord_0(x))), P the
      closed form (``arc_from_lengths``), solved by Newton steps from x = P(L) with the
      analytic Jacobian. Lengths that are the exact yawed chords of an arc give that arc
      (the least-squares minimiser, at zero residual); with psi = 0 (and a = 0) everything
      is the paper's model bit for bit (``arc_from_lengths``, ``position_from_lengths``,
      ``rotation_from_arc``).
    * ``"least_squares"``: the arc minimising sum_i (|p + R_arc Rz(psi) c_i - c_i| - L_i)^2
      by Gauss-Newton from the same start. Equal to "paper" for consistent lengths; for
      lengths no arc fits exactly (any L from a linear model, whose l_A + l_C != l_B + l_D)
      it differs from the paper's closed form even at psi = 0 (by about the relative pair
      imbalance, ~1 % of w), so it does NOT reduce to the paper's model.

    Position = a e_z + p_arc + a n with rigid ends a = ``rigid_end_mm``; rotation
    R_arc Rz(psi) (skipped with ``rotation=False``, the bulk path). Processed in blocks of
    ``YAW_BLOCK`` samples so the Newton iterations stay in cache; iterations stop after the
    step in which the largest change of a block was below ``tol_mm`` (mm of length; Newton
    converges quadratically, so what is left is ~1e-13 mm) or after ``max_iter``.
    """
    if estimator not in ESTIMATORS:
        raise ValueError(f"estimator = {estimator!r}, expected one of {', '.join(ESTIMATORS)}")
    L = _as_samples(lengths_mm, 4, "lengths_mm")
    n = L.shape[0]
    psi = np.ascontiguousarray(
        np.broadcast_to(np.atleast_1d(np.asarray(yaw_rad, float)), (n,)), dtype=float
    )
    a = _rigid_end(rigid_end_mm)
    kappa, phi, s = np.empty(n), np.empty(n), np.empty(n)
    pos = np.empty((n, 3))
    Rout = np.empty((n, 3, 3)) if rotation else None
    Lt = L.T
    for i0 in range(0, n, YAW_BLOCK):
        sl = slice(i0, min(n, i0 + YAW_BLOCK))
        Lb = np.ascontiguousarray(Lt[:, sl])
        pb = psi[sl]
        if estimator == "paper":
            _, _, _, Lp = _arc_mw_yaw_paper(Lb, pb, d_mm, tol_mm, max_iter)
            Lp_rows = Lp.T
            kappa[sl], phi[sl], s[sl] = arc_from_lengths(Lp_rows, d_mm)
            p_arc = position_from_lengths(Lp_rows, d_mm)
        else:
            m, wx, wy = _arc_mw_yaw_lsq(Lb, pb, d_mm, tol_mm, max_iter)
            sig = np.minimum(np.hypot(wx, wy), 1.0)
            s[sl] = m * _asin_over_x(sig)
            kappa[sl] = 2.0 * sig / m
            phi[sl] = np.arctan2(wy, wx)
            p_arc = np.stack([m * wx, m * wy, m * np.sqrt(1.0 - sig * sig)], axis=1)
        if rotation or a:
            Rb = rotation_from_arc(kappa[sl], phi[sl], s[sl])
            if a:
                p_arc = position_with_rigid_ends(p_arc, Rb, a)
            if Rout is not None:
                Rout[sl] = _apply_yaw(Rb, pb)
        pos[sl] = p_arc
    return PoseEstimate(L, psi, kappa, phi, s, kappa * s, pos, Rout)


def arc_from_lengths_yaw(
    lengths_mm: np.ndarray, yaw_rad: np.ndarray | float, d_mm: float, *, estimator: str = "paper"
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Arc (kappa (N,) 1/mm, phi (N,) rad, s (N,) mm) for lengths (N, 4) mm and yaw psi (N,)
    rad: ``pose_from_lengths_yaw`` without the pose. psi = 0 gives ``arc_from_lengths``."""
    pe = pose_from_lengths_yaw(lengths_mm, yaw_rad, d_mm, estimator=estimator, rotation=False)
    return pe.kappa_per_mm, pe.phi_rad, pe.s_mm


# ---------------------------------------------------------------------------------------
# the twist law: theta -> (lengths, yaw) with per-HSA twist terms


@dataclass(frozen=True)
class TwistLaw:
    """Twist terms of a model beyond the paper (phase 2 stores them in the model file).

    With t = tau / tau_scale_deg (tau = ``twist_sum_deg``, so t is O(1)):
    lengths L = beta0 theta + beta1 + e_mm t + c_mm t^2 (mm), yaw psi = yaw_deg_per_deg tau
    + yaw0_deg (deg), and rigid ends rigid_end_mm at both ends of every HSA.
    ``TwistLaw()`` (all zero) is the paper's model exactly.
    """

    yaw_deg_per_deg: float = 0.0
    yaw0_deg: float = 0.0
    e_mm: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)
    c_mm: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)
    tau_scale_deg: float = 360.0
    rigid_end_mm: float = 0.0
    handedness: tuple[float, float, float, float] = (1.0, -1.0, 1.0, -1.0)


def yaw_from_angles(theta_deg: np.ndarray, law: TwistLaw) -> np.ndarray:
    """Platform yaw psi = g tau + psi0, (N,) rad, for servo angles (N, 4) deg."""
    tau = twist_sum_deg(theta_deg, np.asarray(law.handedness, float))
    return np.deg2rad(law.yaw_deg_per_deg * tau + law.yaw0_deg)


def lengths_from_angles_twist(
    theta_deg: np.ndarray, beta0_mm_per_deg: np.ndarray, beta1_mm: np.ndarray, law: TwistLaw
) -> np.ndarray:
    """HSA lengths (N, 4) mm: beta0 theta + beta1 + e t + c t^2 with t = tau / tau_scale."""
    theta = _as_samples(theta_deg, 4, "theta_deg")
    L = lengths_from_angles(theta, beta0_mm_per_deg, beta1_mm)
    if any(law.e_mm) or any(law.c_mm):
        t = twist_sum_deg(theta, np.asarray(law.handedness, float)) / law.tau_scale_deg
        L = (
            L
            + t[:, None] * np.asarray(law.e_mm, float)
            + (t * t)[:, None] * np.asarray(law.c_mm, float)
        )
    return L


def predict_twist(
    theta_deg: np.ndarray,
    model: Model,
    law: TwistLaw,
    *,
    estimator: str = "paper",
    rotation: bool = True,
) -> PoseEstimate:
    """Forward kinematics with twist and rigid ends for servo angles (N, 4) deg.

    ``TwistLaw()`` reproduces ``predict`` bit for bit (lengths, kappa, phi, s, position,
    alpha) and gives R = ``rotation_from_arc``. ``rotation=False`` computes no (N, 3, 3)
    rotations (``PoseEstimate.rotation`` is None; everything else the same bits).
    """
    theta = _as_samples(theta_deg, 4, "theta_deg")
    L = lengths_from_angles_twist(theta, model.beta0_mm_per_deg, model.beta1_mm, law)
    return pose_from_lengths_yaw(
        L,
        yaw_from_angles(theta, law),
        model.d_mm,
        law.rigid_end_mm,
        estimator=estimator,
        rotation=rotation,
    )
