"""Quaternion and rotation maths, in one place: quaternions are x, y, z, w (scalar last, as
MCAP, Foxglove, ROS and scipy store them); arrays are batched over a leading N axis.

Conventions:

* ``quat_from_matrix`` returns the representative with w >= 0.
* ``mean_quat_xyzw`` is Markley's mean (the principal eigenvector of sum q q^T, blind to
  each sample's sign) with ONE sign rule used everywhere (sweep summaries, ``hsa fit --raw``,
  ``hsa import csv``): the sign that agrees with the majority of the samples (positive
  summed dot product), w >= 0 on an exact tie. For samples all with w > 0 it is the w >= 0
  representative, so it stays next to the data when the data sit near w = 0.
* ``rotvec_relative`` and ``rotation_angle_rad`` take the shortest way (|angle| <= pi).

Speed (measured on 200 k quaternions, one core, scipy 1.17; rerun with
``python -m hsa_cli.rotations``): scipy's ``Rotation`` is used where it is faster —
quaternion -> matrix (4.7-6x faster than the numpy formula). The numpy forms stay where
scipy is slower: matrix -> quaternion (Shepperd's method, 2-2.7x faster than
``Rotation.from_matrix(...).as_quat()``), quaternion products (18-30x faster than composing
``Rotation`` objects), relative rotation vectors and the mean (both built on those).
scipy is imported lazily, so importing this module costs no start-up time.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

Quat = tuple[float, float, float, float]


def _as_quats(quat_xyzw: np.ndarray | Sequence[float] | Sequence[Sequence[float]]) -> np.ndarray:
    q = np.asarray(quat_xyzw, dtype=float)
    if q.ndim == 1:
        q = q[None, :]
    if q.ndim != 2 or q.shape[1] != 4:
        raise ValueError(f"quat_xyzw must have shape (N, 4), got {q.shape}")
    return q


# ---------------------------------------------------------------------------------------
# batched forms (N, ...)


def matrix_from_quat(quat_xyzw: np.ndarray | Sequence[float]) -> np.ndarray:
    """Rotation matrices (N, 3, 3) from quaternions (N, 4) x, y, z, w (normalised here).

    scipy's ``Rotation`` when every quaternion has a finite, non-zero norm; otherwise the
    numpy formula, which gives NaN rows for the bad ones instead of raising.
    """
    q = _as_quats(quat_xyzw)
    norm = np.linalg.norm(q, axis=1, keepdims=True)
    if q.shape[0] and np.all(np.isfinite(norm) & (norm > 0)):
        from scipy.spatial.transform import Rotation

        return np.asarray(Rotation.from_quat(q).as_matrix()).reshape(-1, 3, 3)
    return _matrix_from_quat_numpy(q / norm if q.shape[0] else q)


def _matrix_from_quat_numpy(q: np.ndarray) -> np.ndarray:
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
    """Quaternions (N, 4) x, y, z, w with w >= 0 from rotation matrices (N, 3, 3) (or one
    (3, 3)).

    Shepperd's method: pick the largest of w, x, y, z to divide by, so it is stable for
    every rotation. numpy, not scipy: 2-2.7x faster than ``Rotation.from_matrix``.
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
            q[m] = np.stack(
                [
                    (r[:, 2, 1] - r[:, 1, 2]) / t,
                    (r[:, 0, 2] - r[:, 2, 0]) / t,
                    (r[:, 1, 0] - r[:, 0, 1]) / t,
                    0.25 * t,
                ],
                axis=1,
            )
        elif case == 1:
            t = np.sqrt(1.0 + r[:, 0, 0] - r[:, 1, 1] - r[:, 2, 2]) * 2
            q[m] = np.stack(
                [
                    0.25 * t,
                    (r[:, 0, 1] + r[:, 1, 0]) / t,
                    (r[:, 0, 2] + r[:, 2, 0]) / t,
                    (r[:, 2, 1] - r[:, 1, 2]) / t,
                ],
                axis=1,
            )
        elif case == 2:
            t = np.sqrt(1.0 + r[:, 1, 1] - r[:, 0, 0] - r[:, 2, 2]) * 2
            q[m] = np.stack(
                [
                    (r[:, 0, 1] + r[:, 1, 0]) / t,
                    0.25 * t,
                    (r[:, 1, 2] + r[:, 2, 1]) / t,
                    (r[:, 0, 2] - r[:, 2, 0]) / t,
                ],
                axis=1,
            )
        else:
            t = np.sqrt(1.0 + r[:, 2, 2] - r[:, 0, 0] - r[:, 1, 1]) * 2
            q[m] = np.stack(
                [
                    (r[:, 0, 2] + r[:, 2, 0]) / t,
                    (r[:, 1, 2] + r[:, 2, 1]) / t,
                    0.25 * t,
                    (r[:, 1, 0] - r[:, 0, 1]) / t,
                ],
                axis=1,
            )
    q *= np.where(q[:, 3:4] < 0, -1.0, 1.0)
    return q / np.linalg.norm(q, axis=1, keepdims=True)


def quat_multiply(p: np.ndarray, q: np.ndarray) -> np.ndarray:
    """Hamilton product p q of quaternions (..., 4) xyzw, broadcast (numpy: ~30x faster
    than composing scipy ``Rotation`` objects)."""
    p = np.asarray(p, dtype=float)
    q = np.asarray(q, dtype=float)
    shape = np.broadcast_shapes(p.shape, q.shape)
    px, py, pz, pw = np.moveaxis(np.broadcast_to(p, shape), -1, 0)
    qx, qy, qz, qw = np.moveaxis(np.broadcast_to(q, shape), -1, 0)
    return np.stack(
        [
            pw * qx + px * qw + py * qz - pz * qy,
            pw * qy - px * qz + py * qw + pz * qx,
            pw * qz + px * qy - py * qx + pz * qw,
            pw * qw - px * qx - py * qy - pz * qz,
        ],
        axis=-1,
    )


def quat_conjugate(q: np.ndarray) -> np.ndarray:
    """Conjugate (the inverse of a unit quaternion), (..., 4) xyzw."""
    out = np.array(q, dtype=float)
    out[..., :3] *= -1.0
    return out


def mean_quat_xyzw(quat_xyzw: np.ndarray) -> np.ndarray:
    """Mean orientation (4,) of unit quaternions (N, 4) x, y, z, w (normalised here).

    Markley et al. 2007: the eigenvector of sum q q^T with the largest eigenvalue, blind to
    each sample's sign. Sign rule (the one used everywhere): agree with the majority of the
    samples (positive summed dot product), w >= 0 on a tie. NaN (4,) for no samples.
    """
    q = np.asarray(quat_xyzw, dtype=float).reshape(-1, 4)
    if q.shape[0] == 0:
        return np.full(4, np.nan)
    q = q / np.linalg.norm(q, axis=1, keepdims=True)
    _w, v = np.linalg.eigh(q.T @ q)
    mean = v[:, -1]
    s = float(np.sum(q @ mean))
    if s < 0 or (s == 0 and mean[3] < 0):
        mean = -mean
    return mean / np.linalg.norm(mean)


def rotation_angle_rad(quat_xyzw: np.ndarray, ref_xyzw: np.ndarray | Sequence[float]) -> np.ndarray:
    """Angle (N,) rad in [0, pi] of the rotation from ``ref_xyzw`` (4,) to each of
    ``quat_xyzw`` (N, 4) (normalised here; the reference must be a unit quaternion)."""
    q = np.asarray(quat_xyzw, dtype=float).reshape(-1, 4)
    q = q / np.linalg.norm(q, axis=1, keepdims=True)
    d = np.clip(np.abs(q @ np.asarray(ref_xyzw, dtype=float)), 0.0, 1.0)
    return 2.0 * np.arccos(d)


def rotvec_relative(q_ref_xyzw: Sequence[float] | np.ndarray, quat_xyzw: np.ndarray) -> np.ndarray:
    """Rotation vectors (N, 3) rad of quaternions (N, 4) xyzw relative to ``q_ref`` (4,),
    i.e. log(q_ref^-1 q), the shortest way (numpy; one matrix product)."""
    x, y, z, w = (float(v) for v in q_ref_xyzw)
    # conj(q_ref) * q as one matrix product: columns give (x, y, z, w) of the result
    M = np.array([[w, -z, y, x], [z, w, -x, y], [-y, x, w, z], [-x, -y, -z, w]])
    r = np.asarray(quat_xyzw, dtype=float).reshape(-1, 4) @ M
    r *= np.where(r[:, 3:4] < 0, -1.0, 1.0)
    v = r[:, :3]
    s = np.sqrt((v * v).sum(axis=1))
    small = s < 1e-12
    k = 2.0 * np.arctan2(s, r[:, 3]) / np.where(small, 1.0, s)
    k[small] = 2.0
    return v * k[:, None]


def rotation_about_z(yaw_rad: np.ndarray | float) -> np.ndarray:
    """Rz(psi), (N, 3, 3), for yaw angles psi (N,) rad."""
    psi = np.atleast_1d(np.asarray(yaw_rad, float))
    c, s = np.cos(psi), np.sin(psi)
    R = np.zeros(psi.shape + (3, 3))
    R[:, 0, 0] = c
    R[:, 0, 1] = -s
    R[:, 1, 0] = s
    R[:, 1, 1] = c
    R[:, 2, 2] = 1.0
    return R


# ---------------------------------------------------------------------------------------
# one quaternion as a plain tuple (per-frame code: ~20x cheaper than a (1, 4) array)


def quat_mul(p: Sequence[float], q: Sequence[float]) -> Quat:
    """Hamilton product p q of two quaternions (x, y, z, w)."""
    px, py, pz, pw = p
    qx, qy, qz, qw = q
    return (
        pw * qx + px * qw + py * qz - pz * qy,
        pw * qy - px * qz + py * qw + pz * qx,
        pw * qz + px * qy - py * qx + pz * qw,
        pw * qw - px * qx - py * qy - pz * qz,
    )


def quat_rotate(q: Sequence[float], v: Sequence[float]) -> tuple[float, float, float]:
    """The vector v (3,) rotated by the unit quaternion q (x, y, z, w)."""
    x, y, z, w = q
    vx, vy, vz = v
    # v + 2 w (q x v) + 2 q x (q x v)
    tx = 2 * (y * vz - z * vy)
    ty = 2 * (z * vx - x * vz)
    tz = 2 * (x * vy - y * vx)
    return (
        vx + w * tx + y * tz - z * ty,
        vy + w * ty + z * tx - x * tz,
        vz + w * tz + x * ty - y * tx,
    )


def quat_conj(q: Sequence[float]) -> Quat:
    """Conjugate of one quaternion (x, y, z, w)."""
    return (-q[0], -q[1], -q[2], q[3])


def rotvec_relative_one(
    q_ref_xyzw: Sequence[float], q_xyzw: Sequence[float]
) -> tuple[float, float, float]:
    """``rotvec_relative`` for one quaternion, on plain floats."""
    x1, y1, z1, w1 = q_ref_xyzw
    x2, y2, z2, w2 = q_xyzw
    w = w1 * w2 + x1 * x2 + y1 * y2 + z1 * z2
    x = w1 * x2 - x1 * w2 - y1 * z2 + z1 * y2
    y = w1 * y2 + x1 * z2 - y1 * w2 - z1 * x2
    z = w1 * z2 - x1 * y2 + y1 * x2 - z1 * w2
    if w < 0:
        w, x, y, z = -w, -x, -y, -z
    s = math.sqrt(x * x + y * y + z * z)
    if s < 1e-12:
        return (2 * x, 2 * y, 2 * z)
    k = 2.0 * math.atan2(s, w) / s
    return (k * x, k * y, k * z)


def quat_tuple_from_matrix(R: np.ndarray) -> Quat:
    """Unit quaternion (x, y, z, w), w >= 0, of one rotation matrix (3, 3)."""
    x, y, z, w = quat_from_matrix(R)[0]
    return float(x), float(y), float(z), float(w)


def matrix_from_quat_tuple(q: Sequence[float]) -> np.ndarray:
    """Rotation matrix (3, 3) of one unit quaternion (x, y, z, w) (not normalised)."""
    return _matrix_from_quat_numpy(np.asarray(q, dtype=float).reshape(1, 4))[0]


def _bench(n: int = 200_000) -> None:  # python -m hsa_cli.rotations
    import time

    from scipy.spatial.transform import Rotation

    q = np.random.default_rng(0).normal(size=(n, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    R = _matrix_from_quat_numpy(q)

    def best(fn) -> float:
        out = []
        for _ in range(3):
            t0 = time.process_time()
            fn()
            out.append(time.process_time() - t0)
        return min(out) * 1e3

    rows = [
        (
            "quat -> matrix",
            lambda: _matrix_from_quat_numpy(q),
            lambda: Rotation.from_quat(q).as_matrix(),
        ),
        ("matrix -> quat", lambda: quat_from_matrix(R), lambda: Rotation.from_matrix(R).as_quat()),
        (
            "product",
            lambda: quat_multiply(q, q[::-1]),
            lambda: (Rotation.from_quat(q) * Rotation.from_quat(q[::-1])).as_quat(),
        ),
    ]
    print(f"{n:,} quaternions, CPU ms (best of 3)")
    for name, f_np, f_sp in rows:
        print(f"  {name:15s} numpy {best(f_np):8.1f}   scipy {best(f_sp):8.1f}")


if __name__ == "__main__":
    _bench()
