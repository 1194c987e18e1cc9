"""The physical twin of the 2x2 HSA platform: servos, compliant HSAs, a rigid platform, mocap.

The twin is a model of the physics, not a replay of the paper's equations (see
docs/simulator.md for the derivation):

* Servos: each unit's TRUE pulse->angle map differs from the nominal one (offset, slope);
  the shaft slews at the HS-785HB's rate and ignores commands inside its deadband.
* HSAs: the free (zero-force) length of HSA J follows its shaft angle,
  ``x_J = rest_J + offset_J + slope_J * theta_J``, through a play operator (hysteresis) and
  a first-order lag (creep). Axial stiffness ``k_J = k0_J (1 + gain theta_J / 180)``.
* Platform: rigid, of weight W with its centre of mass at ``c`` in P. Its configuration is
  the constant-curvature family ``(a, b, sigma) = (s kappa_x, s kappa_y, s)`` plus a small
  twist ``psi`` about its own z. Fibre J (offset ``delta_J = b_J . (cos phi, sin phi)`` from
  the centre line) has arc length ``s_J = s (1 - kappa delta_J) = sigma - a bx_J - b by_J``,
  linear in the configuration, so the elastic energy is exactly quadratic.
* Pose: the elastic equilibrium, the minimum over (a, b, sigma) of
  ``E = sum_J k_J/2 (s_J - F_J)^2 + W z_com + K_b/2 kappa^2 s``. Four springs, three degrees
  of freedom: the coupling between HSAs emerges from that over-constraint, the weight and
  the stiffness that varies with twist.
* Mocap: base and platform rigid bodies in a Y-up world, noise, latency (applied by the
  rig), dropped frames and untracked samples (:class:`MocapModel`).

The hot path (:meth:`Twin.step`, :func:`solve_equilibrium`) is plain Python floats: a
warm-started Newton on the 3-DOF problem, skipped while the free lengths do not move.
While the servos are idle with unchanged pulses (most of a sweep) the twin *coasts*: the
creep has a closed form and the equilibrium along it is interpolated from a few exact
solves (see ``_Coast``), so a tick costs a few multiply-adds and the mocap model reads the
platform's world pose from a table. ``Twin.coasting = False`` keeps the tick-by-tick path,
the reference the tests compare the coasting path with. The independent reference of the
equilibrium (scipy on an energy written from the pose geometry) is test code:
tests/sim/twin_reference.py.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from hsa_cli.errors import InputError
from hsa_cli.mocap import BodyPose
from hsa_cli.model import pulse_from_theta_us, theta_from_pulse_deg
from hsa_cli.rotations import matrix_from_quat_tuple as matrix_from_quat
from hsa_cli.rotations import quat_conj, quat_mul, quat_multiply, quat_rotate
from hsa_cli.rotations import quat_tuple_from_matrix as quat_from_matrix
from hsa_cli.sim.config import SimConfig

HSA_AZIMUTH_DEG = (45.0, -45.0, -135.0, 135.0)  # A, B, C, D about z of B
HANDEDNESS = (1.0, -1.0, 1.0, -1.0)  # A/C one hand, B/D the other


# BodyPose is a frozen dataclass whose __init__ costs ~4 us; at 120 Hz over a 2401-state
# sweep that is a large share of the budget. Its slots' descriptors (hsa_cli.mocap declares
# it slots=True) fill it in ~1 us with exactly the same result (frozenness only guards
# __setattr__). The setters are inlined in the per-frame hot path (MocapModel.sample).
_new = object.__new__
(_set_name, _set_id, _set_pos, _set_quat, _set_valid, _set_err) = (
    getattr(BodyPose, n).__set__
    for n in ("name", "body_id", "position_m", "quat_xyzw", "tracking_valid", "mean_error_m")
)


def _make_body_pose_factory():
    s0, s1, s2, s3, s4, s5 = _set_name, _set_id, _set_pos, _set_quat, _set_valid, _set_err
    new = _new

    def make(name, body_id, position_m, quat_xyzw, tracking_valid=True, mean_error_m=0.0):
        o = new(BodyPose)
        s0(o, name)
        s1(o, body_id)
        s2(o, position_m)
        s3(o, quat_xyzw)
        s4(o, tracking_valid)
        s5(o, mean_error_m)
        return o

    return make


_body_pose = _make_body_pose_factory()  # BodyPose(...), without its __init__

# ---------------------------------------------------------------------------------------
# Series of the functions of w = alpha^2 the pose needs; smooth at alpha = 0 (no NaN), and
# accurate to < 1e-9 for alpha below 90 deg, far beyond this platform's reach.
#   f(w) = sin(alpha)/alpha, g(w) = cos(alpha), h(w) = (1 - cos(alpha))/alpha^2


def _f012(w: float) -> tuple[float, float, float]:
    f = 1 + w * (
        -1 / 6
        + w * (1 / 120 + w * (-1 / 5040 + w * (1 / 362880 + w * (-1 / 39916800 + w / 6227020800))))
    )
    f1 = -1 / 6 + w * (
        2 / 120 + w * (-3 / 5040 + w * (4 / 362880 + w * (-5 / 39916800 + w * 6 / 6227020800)))
    )
    f2 = 2 / 120 + w * (-6 / 5040 + w * (12 / 362880 + w * (-20 / 39916800 + w * 30 / 6227020800)))
    return f, f1, f2


def _g12(w: float) -> tuple[float, float]:
    g1 = -1 / 2 + w * (
        2 / 24 + w * (-3 / 720 + w * (4 / 40320 + w * (-5 / 3628800 + w * 6 / 479001600)))
    )
    g2 = 2 / 24 + w * (-6 / 720 + w * (12 / 40320 + w * (-20 / 3628800 + w * 30 / 479001600)))
    return g1, g2


def _h(w: float) -> float:
    return 1 / 2 + w * (
        -1 / 24 + w * (1 / 720 + w * (-1 / 40320 + w * (1 / 3628800 + w * (-1 / 479001600))))
    )


# ---------------------------------------------------------------------------------------
# Coasting: the creep-only interval after the servos stopped, in closed form
#
# With the servos idle and the pulses unchanged, the play operator's output y is constant
# and the lag gives F_n = y + (F_0 - y) lam^n exactly (lam = 1 - c, the per-tick factor).
# The equilibrium along that line of free lengths is a smooth function of the scalar
# t = lam^n in [0, 1]: it is interpolated by a polynomial of degree _COAST_DEG through exact
# (full-precision) solves at Chebyshev-Lobatto nodes, and the interpolant is checked against
# exact solves at _COAST_CHECKS; a segment whose check fails is stepped tick by tick.

_COAST_DEG = 5
_COAST_NODES = tuple(
    0.5 - 0.5 * math.cos(math.pi * i / _COAST_DEG) for i in range(_COAST_DEG + 1)
)  # 0 ... 1
# (the interpolation error peaks in the end intervals)
_COAST_CHECKS = (0.5 * _COAST_NODES[1], 0.5 * (_COAST_NODES[-2] + 1.0))
# monomial coefficients (low order first) = _COAST_VINV @ values at the nodes
_COAST_VINV = np.linalg.inv(np.vander(np.array(_COAST_NODES), _COAST_DEG + 1, increasing=True))
COAST_POSITION_TOL_MM = 1e-6  # largest interpolation error accepted (mm; rad x 1e-3 for q)
COAST_QUAT_TOL = 1e-9


def _poly_fit(values: list) -> list:
    """Per component, the monomial coefficients (low order first) of the interpolant
    through ``values`` (one row of components per node)."""
    return (_COAST_VINV @ np.array(values, dtype=float)).T.tolist()


def _poly_eval(coef, t: float) -> float:
    v = 0.0
    for c in reversed(coef):
        v = v * t + c
    return v


class _Coast:
    """One coasting segment of a :class:`Twin` (see above)."""

    __slots__ = (
        "pulses",
        "dt",
        "y",
        "e",
        "lam",
        "emax",
        "n",
        "t",
        "coef",
        "poses",
        "check_poses",
        "ok",
        "synced",
        "q_end",
    )
    pulses: list[float]  # the Maestro outputs the segment was made for, us
    dt: float  # tick, s
    y: tuple[float, ...]  # lagged free lengths at the start, mm
    e: tuple[float, ...]  # their distance to the free lengths, mm
    lam: float  # lag factor per tick
    emax: float
    n: int  # ticks coasted so far
    t: float  # lam ** n
    coef: list[Any]  # polynomial in t per state component
    poses: list[Any]  # exact poses at the nodes
    check_poses: list[tuple[float, Any]]
    ok: bool
    synced: int
    q_end: tuple[float, float, float]  # the equilibrium at t = 0


# ---------------------------------------------------------------------------------------
# Equilibrium


@dataclass(frozen=True)
class Geometry:
    """What the energy needs besides free lengths and stiffnesses (mm, N)."""

    bx_mm: tuple[float, ...]  # (4,) HSA axis positions in B (radius d)
    by_mm: tuple[float, ...]  # (4,)
    weight_n: float
    com_mm: tuple[float, ...]  # (3,) centre of mass in P (after the twist)
    bending_n_mm2: float


def geometry_from_config(
    cfg: SimConfig, com_mm: tuple[float, float, float] | None = None
) -> Geometry:
    d = cfg.d_mm
    az = [math.radians(a) for a in HSA_AZIMUTH_DEG]
    com = com_mm if com_mm is not None else tuple(float(x) for x in cfg.com_offset_mm)
    return Geometry(
        tuple(d * math.cos(a) for a in az),
        tuple(d * math.sin(a) for a in az),
        cfg.mass_kg * cfg.gravity_m_s2,
        com,
        cfg.bending_stiffness_n_mm2,
    )


class EquilibriumError(InputError):
    """The energy has no stable minimum near the start (parameters make the platform buckle)."""


def solve_equilibrium(
    free_mm,
    stiffness_n_per_mm,
    geo: Geometry,
    start: tuple[float, float, float] | None = None,
    com_mm: tuple[float, float, float] | None = None,
    tol: float = 1e-10,
    max_iter: int = 30,
    accept: float = 0.0,
    hessian_out: list | None = None,
) -> tuple[float, float, float]:
    """Configuration (a, b, sigma) = (s kappa_x, s kappa_y, s) minimising the energy.

    free_mm, stiffness_n_per_mm: 4 floats (A, B, C, D). Newton with the analytic Hessian,
    warm-started from ``start`` (typically the previous solution): 1-3 iterations per call.
    ``com_mm`` overrides ``geo.com_mm`` (the twin rotates it by the twist each tick).
    Units: a, b dimensionless (they are kappa*s components, radians), sigma in mm.
    Stops when a step is below ``tol`` (sigma: 100 tol), or, with ``accept`` > 0, after any
    step smaller than ``accept`` mm in sigma and ``accept``/100 in a, b: the energy is
    quadratic up to the small weight terms, so the error left after such a Newton step is
    tiny (the hot path uses accept = 0.1: one iteration per tick, leaving ~1e-5 mm, four
    orders below the mocap noise; settled states are polished to full precision).
    ``hessian_out``: a list that receives the last iteration's inverse Hessian as
    (adjugate entries c00, c01, c02, c11, c12, c22, determinant), for :func:`chord_step`.
    """
    F0, F1, F2, F3 = free_mm
    k0, k1, k2, k3 = stiffness_n_per_mm
    bx0, bx1, bx2, bx3 = geo.bx_mm
    by0, by1, by2, by3 = geo.by_mm
    W = geo.weight_n
    cx, cy, h = geo.com_mm if com_mm is None else com_mm
    Kb = geo.bending_n_mm2
    # Elastic sums depend on k only: the elastic part of the Hessian is constant.
    S0 = k0 + k1 + k2 + k3
    Sx = k0 * bx0 + k1 * bx1 + k2 * bx2 + k3 * bx3
    Sy = k0 * by0 + k1 * by1 + k2 * by2 + k3 * by3
    Sxx = k0 * bx0 * bx0 + k1 * bx1 * bx1 + k2 * bx2 * bx2 + k3 * bx3 * bx3
    Syy = k0 * by0 * by0 + k1 * by1 * by1 + k2 * by2 * by2 + k3 * by3 * by3
    Sxy = k0 * bx0 * by0 + k1 * bx1 * by1 + k2 * bx2 * by2 + k3 * bx3 * by3
    SF = k0 * F0 + k1 * F1 + k2 * F2 + k3 * F3
    SFx = k0 * F0 * bx0 + k1 * F1 * bx1 + k2 * F2 * bx2 + k3 * F3 * bx3
    SFy = k0 * F0 * by0 + k1 * F1 * by1 + k2 * F2 * by2 + k3 * F3 * by3
    if start is None:
        a, b, s = 0.0, 0.0, (SF - W) / S0
    else:
        a, b, s = start
    for _ in range(max_iter):
        kr = S0 * s - Sx * a - Sy * b - SF  # sum k_J r_J, r_J = s_J - F_J
        krx = Sx * s - Sxx * a - Sxy * b - SFx
        kry = Sy * s - Sxy * a - Syy * b - SFy
        w = a * a + b * b
        f, f1, f2 = _f012(w)
        g1, g2 = _g12(w)
        u = s - cx * a - cy * b
        p1 = u * f1 + h * g1
        p2 = u * f2 + h * g2
        inv_s = 1.0 / s
        ga = -krx + W * (-cx * f + 2 * a * p1) + Kb * a * inv_s
        gb = -kry + W * (-cy * f + 2 * b * p1) + Kb * b * inv_s
        gs = kr + W * f - 0.5 * Kb * w * inv_s * inv_s
        Haa = Sxx + W * (-4 * cx * a * f1 + 4 * a * a * p2 + 2 * p1) + Kb * inv_s
        Hbb = Syy + W * (-4 * cy * b * f1 + 4 * b * b * p2 + 2 * p1) + Kb * inv_s
        Hab = Sxy + W * (-2 * (cx * b + cy * a) * f1 + 4 * a * b * p2)
        Has = -Sx + W * 2 * a * f1 - Kb * a * inv_s * inv_s
        Hbs = -Sy + W * 2 * b * f1 - Kb * b * inv_s * inv_s
        Hss = S0 + Kb * w * inv_s * inv_s * inv_s
        c00 = Hbb * Hss - Hbs * Hbs
        c01 = Has * Hbs - Hab * Hss
        c02 = Hab * Hbs - Hbb * Has
        c11 = Haa * Hss - Has * Has
        c12 = Hab * Has - Haa * Hbs
        c22 = Haa * Hbb - Hab * Hab
        det = Haa * c00 + Hab * c01 + Has * c02
        if Haa <= 0 or c22 <= 0 or det <= 0:
            raise EquilibriumError(
                "simulated platform has no stable equilibrium (Hessian not positive definite); "
                "check sim.toml platform.mass_kg, hsa.stiffness_n_per_mm, "
                "hsa.bending_stiffness_n_mm2"
            )
        da = (c00 * ga + c01 * gb + c02 * gs) / det
        db = (c01 * ga + c11 * gb + c12 * gs) / det
        ds = (c02 * ga + c12 * gb + c22 * gs) / det
        a -= da
        b -= db
        s -= ds
        if (abs(da) < tol and abs(db) < tol and abs(ds) < tol * 100) or (
            abs(ds) < accept and abs(da) < accept * 0.01 and abs(db) < accept * 0.01
        ):
            if hessian_out is not None:
                hessian_out[:] = (c00, c01, c02, c11, c12, c22, det)
            return a, b, s
    raise EquilibriumError("simulated platform equilibrium did not converge")


def chord_step(
    free_mm,
    stiffness_n_per_mm,
    geo: Geometry,
    q: tuple[float, float, float],
    com_mm: tuple[float, float, float],
    hessian: list,
) -> tuple[float, float, float, float]:
    """One chord-Newton step: the exact gradient at ``q`` with a Hessian kept from an earlier
    :func:`solve_equilibrium` (``hessian_out``). Used while only creep moves the free lengths
    (stiffnesses fixed): the Hessian then barely changes, so the step converges like Newton's
    at about half the cost. Returns (a, b, sigma, largest |step| scaled like ``accept``)."""
    F0, F1, F2, F3 = free_mm
    k0, k1, k2, k3 = stiffness_n_per_mm
    bx0, bx1, bx2, bx3 = geo.bx_mm
    by0, by1, by2, by3 = geo.by_mm
    W = geo.weight_n
    cx, cy, h = com_mm
    Kb = geo.bending_n_mm2
    a, b, s = q
    r0 = s - a * bx0 - b * by0 - F0
    r1 = s - a * bx1 - b * by1 - F1
    r2 = s - a * bx2 - b * by2 - F2
    r3 = s - a * bx3 - b * by3 - F3
    kr0, kr1, kr2, kr3 = k0 * r0, k1 * r1, k2 * r2, k3 * r3
    kr = kr0 + kr1 + kr2 + kr3
    krx = kr0 * bx0 + kr1 * bx1 + kr2 * bx2 + kr3 * bx3
    kry = kr0 * by0 + kr1 * by1 + kr2 * by2 + kr3 * by3
    w = a * a + b * b
    f, f1, _ = _f012(w)
    g1, _ = _g12(w)
    p1 = (s - cx * a - cy * b) * f1 + h * g1
    inv_s = 1.0 / s
    ga = -krx + W * (-cx * f + 2 * a * p1) + Kb * a * inv_s
    gb = -kry + W * (-cy * f + 2 * b * p1) + Kb * b * inv_s
    gs = kr + W * f - 0.5 * Kb * w * inv_s * inv_s
    c00, c01, c02, c11, c12, c22, det = hessian
    da = (c00 * ga + c01 * gb + c02 * gs) / det
    db = (c01 * ga + c11 * gb + c12 * gs) / det
    ds = (c02 * ga + c12 * gb + c22 * gs) / det
    return a - da, b - db, s - ds, max(abs(ds), 100.0 * abs(da), 100.0 * abs(db))


def _rz(t: float) -> np.ndarray:
    c, s = math.cos(t), math.sin(t)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _ry(t: float) -> np.ndarray:
    c, s = math.cos(t), math.sin(t)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def _rx(t: float) -> np.ndarray:
    c, s = math.cos(t), math.sin(t)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def pose_from_configuration(
    a: float, b: float, s: float, psi: float, rigid_end_mm: float = 0.0
) -> tuple[tuple[float, float, float], tuple[float, float, float, float]]:
    """Platform pose in B: position (mm) and quaternion (x, y, z, w) from (a, b, sigma, psi).

    Bending is a rotation by alpha = |(a, b)| about (-sin phi, cos phi, 0), then psi about z.
    With rigid ends r the arc (of the bending middle) starts at r e_z and the platform
    centre is r further along the platform normal n: position r e_z + p_arc + r n.
    """
    w = a * a + b * b
    hw = _h(w)
    f, _, _ = _f012(w)
    if rigid_end_mm:
        r = rigid_end_mm
        # n = (a sin(alpha)/alpha, b sin(alpha)/alpha, cos alpha), cos alpha = 1 - w h(w)
        pos = (a * (s * hw + r * f), b * (s * hw + r * f), s * f + r * (2.0 - w * hw))
    else:
        pos = (a * s * hw, b * s * hw, s * f)
    alpha = math.sqrt(w)
    if alpha > 1e-12:
        k = math.sin(0.5 * alpha) / alpha
        cw = math.cos(0.5 * alpha)
    else:
        k, cw = 0.5, 1.0
    bx_, by_, bw = -b * k, a * k, cw  # bending quaternion (z component 0)
    tz, tw = math.sin(0.5 * psi), math.cos(0.5 * psi)
    # q_bend * q_twist
    quat = (bx_ * tw + by_ * tz, by_ * tw - bx_ * tz, bw * tz, bw * tw)
    return pos, quat


# ---------------------------------------------------------------------------------------
# The twin


class Twin:
    """Servos, HSAs and platform of one simulated rig; advanced by :meth:`step`.

    ``channels`` are the Maestro channels of servos A, B, C, D (from the rig). Per-unit
    variation is drawn once from ``cfg.seed``. All state is plain floats in HSA order.
    """

    def __init__(self, cfg: SimConfig, channels: tuple[int, ...] = (0, 1, 2, 3)) -> None:
        if len(channels) != 4 or len(set(channels)) != 4:
            raise InputError(f"twin needs four different servo channels, got {channels}")
        self.cfg = cfg
        self.channels = tuple(int(c) for c in channels)
        rng = np.random.default_rng([cfg.seed, 0])  # unit variation: its own stream
        n = rng.standard_normal((7, 4))
        self.rest_mm = (cfg.rest_length_mm + cfg.rest_length_sd_mm * n[0]).tolist()
        self.slope_mm_per_deg = (cfg.slope_mm_per_deg * (1 + cfg.slope_rel_sd * n[1])).tolist()
        self.offset_mm = (cfg.offset_mm + cfg.offset_sd_mm * n[2]).tolist()
        self.k0_n_per_mm = (
            cfg.stiffness_n_per_mm * np.clip(1 + cfg.stiffness_rel_sd * n[3], 0.5, 1.5)
        ).tolist()
        self.servo_pulse_at_0deg_us = (
            cfg.servo_pulse_at_0deg_us + cfg.servo_pulse_offset_sd_us * n[4]
        ).tolist()
        self.servo_us_per_deg = (
            cfg.servo_us_per_deg * np.clip(1 + cfg.servo_slope_rel_sd * n[5], 0.5, 1.5)
        ).tolist()
        self.geometry = geometry_from_config(cfg)
        self.geometry_d_mm = cfg.d_mm
        cx, cy, cz = (float(x) for x in cfg.com_offset_mm)
        # the arc ends r below P: the weight's lever from the arc's end is r longer
        self._com_p = (cx, cy, cz + float(cfg.rigid_end_mm))
        self._rate_deg_s = 360.0 / cfg.servo_seconds_per_turn
        self._half_db_us = 0.5 * cfg.servo_deadband_us
        self._theta_lo, self._theta_hi = (float(x) for x in cfg.servo_theta_limits_deg)
        self._half_play = 0.5 * cfg.hysteresis_mm
        self._tau = cfg.creep_time_constant_s
        self._gain = cfg.stiffness_gain / 180.0
        self._twist_rad_per_mm = math.radians(cfg.twist_deg_per_mm)
        self.handedness = tuple(float(h) for h in cfg.handedness)  # +1 right, -1 left
        self._rigid = float(cfg.rigid_end_mm)  # straight end segments (mm each)
        self._bow = float(cfg.length_bow_mm) / 8100.0  # x += bow theta (180 - theta)
        self._yaw_loads = bool(cfg.yaw_stretches_hsas)  # springs span to the yawed corners
        self._yaw_geo: tuple = (None, None)  # (psi, Geometry of the fibre midpoints)
        self._tol = cfg.resolve_tolerance_mm
        self._accept = 0.1
        self._lag_dt = -1.0
        self._lag_c = 1.0
        th0 = min(max(cfg.servo_initial_theta_deg, self._theta_lo), self._theta_hi)
        self.theta_deg = [th0] * 4
        self.moving = [False] * 4
        self._quiet = False
        self._quiet_pulses: list[float] = []
        self._servos_idle = False
        self._idle_pulses: list[float] = []
        self.time_s = 0.0
        x = self._free_target(self.theta_deg)
        self.play_mm = list(x)
        self.free_mm = list(x)
        self._free_ref = [r + o for r, o in zip(self.rest_mm, self.offset_mm, strict=True)]
        self._free_base_mm = tuple(self._free_ref)  # free length at theta = 0
        self.solves = 0
        self.pose_version = 0  # changes whenever the pose may have changed
        self.coast_segments = 0  # coasting segments started (see _Coast)
        self._coast: _Coast | None = None
        self._q: tuple[float, float, float] | None = None
        self._hessian: list = []
        self._th_solved: tuple = ()
        self._resolve()

    # -- parameters -------------------------------------------------------------------
    def _free_target(self, theta_deg) -> list[float]:
        """Free-length targets x_J = rest + offset + slope theta (+ the bow), mm."""
        x = [
            r + o + m * t
            for r, o, m, t in zip(
                self.rest_mm, self.offset_mm, self.slope_mm_per_deg, theta_deg, strict=True
            )
        ]
        bow = self._bow
        if bow:
            x = [xj + bow * t * (180.0 - t) for xj, t in zip(x, theta_deg, strict=True)]
        return x

    def _spring_inputs(self, F, psi: float) -> tuple[tuple, Geometry]:
        """Free lengths and fibre geometry the equilibrium solver works with.

        Rigid ends: the springs are the bending middles, free length F - 2 r. With
        ``yaw_stretches_hsas`` each HSA spans from its base corner to its YAWED top corner:
        to first order in the bend its length is sigma - (a, b) . m_J + delta, m_J the
        midpoint of the two corners' offsets and delta = sqrt(s0^2 + c^2) - s0 the
        lengthening of a straight chord by the corners' separation c = 2 d sin(psi/2)
        (s0 the mean free length): still linear in (a, b, sigma), so the solver is the
        same with the midpoints for the corners and F - delta for F.
        """
        Fm = self._middle(F) if self._rigid else F
        if not self._yaw_loads or psi == 0.0:
            return Fm, self.geometry
        cached_psi, geo = self._yaw_geo
        if cached_psi != psi:
            c, s_ = math.cos(psi), math.sin(psi)
            g0 = self.geometry
            mx = tuple(
                0.5 * ((1.0 + c) * x - s_ * y) for x, y in zip(g0.bx_mm, g0.by_mm, strict=True)
            )
            my = tuple(
                0.5 * ((1.0 + c) * y + s_ * x) for x, y in zip(g0.bx_mm, g0.by_mm, strict=True)
            )
            geo = Geometry(mx, my, g0.weight_n, g0.com_mm, g0.bending_n_mm2)
            self._yaw_geo = (psi, geo)
        h = 2.0 * self.geometry_d_mm * math.sin(0.5 * psi)
        s0 = 0.25 * (Fm[0] + Fm[1] + Fm[2] + Fm[3])
        dl = h * h / (math.sqrt(s0 * s0 + h * h) + s0)
        return (Fm[0] - dl, Fm[1] - dl, Fm[2] - dl, Fm[3] - dl), geo

    def _middle(self, F) -> tuple:
        """Free lengths of the bending middles (what the springs of the arc see): F - 2 r."""
        r2 = 2.0 * self._rigid
        if not r2:
            return F if isinstance(F, tuple) else tuple(F)
        return (F[0] - r2, F[1] - r2, F[2] - r2, F[3] - r2)

    def _stiffness(self, theta_deg) -> list[float]:
        g = self._gain
        return [k * (1.0 + g * t) for k, t in zip(self.k0_n_per_mm, theta_deg, strict=True)]

    def true_theta_from_pulse(self, hsa: int, pulse_us: float) -> float:
        """The angle (deg, unclamped) the shaft of HSA index ``hsa`` goes to for a pulse:
        the driver's calibration formula with this unit's true constants."""
        return theta_from_pulse_deg(
            pulse_us, self.servo_pulse_at_0deg_us[hsa], self.servo_us_per_deg[hsa]
        )

    def true_pulse_from_theta(self, hsa: int, theta_deg: float) -> float:
        """The pulse (us) that sends the shaft of HSA index ``hsa`` to ``theta_deg``."""
        return pulse_from_theta_us(
            theta_deg, self.servo_pulse_at_0deg_us[hsa], self.servo_us_per_deg[hsa]
        )

    def hsa_index(self, channel: int) -> int:
        try:
            return self.channels.index(int(channel))
        except ValueError:
            raise InputError(
                f"channel {channel} drives no HSA of the simulated rig "
                f"(channels {list(self.channels)})"
            ) from None

    def true_shaft_angle_deg(self, channel: int) -> float:
        """Ground truth: the shaft angle (deg, the rig's theta convention) of a channel."""
        return self.theta_deg[self.hsa_index(channel)]

    # -- dynamics ---------------------------------------------------------------------
    def step(self, dt_s: float, pulse_us) -> None:
        """Advance by ``dt_s`` with the 4 pulses (us, HSA order; 0 = no pulse) as inputs."""
        if self._quiet and pulse_us == self._quiet_pulses:
            # Nothing moves, creep has converged and the inputs are the same: the step
            # would change nothing (exactly), so skip it.
            self.time_s += dt_s
            return
        co = self._coast
        if co is not None:
            if pulse_us == co.pulses and dt_s == co.dt:
                if co.ok:
                    self.coast_tick()
                    return
                # (a segment the interpolant was refused for: tick by tick below)
            else:
                self._end_coast()
        elif (
            self._servos_idle
            and dt_s == self._lag_dt
            and pulse_us == self._idle_pulses
            and self.coasting
            and self._start_coast(pulse_us, dt_s)
        ):
            self.step(dt_s, pulse_us)
            return
        th = self.theta_deg
        mv = self.moving
        if not self._servos_idle or pulse_us != self._idle_pulses:
            # (a servo at rest with unchanged inputs stays at rest: skipping is exact)
            self._step_servos(dt_s, pulse_us)
        if dt_s != self._lag_dt:
            self._lag_dt = dt_s
            self._lag_c = 1.0 - math.exp(-dt_s / self._tau) if self._tau > 0 else 1.0
        c = self._lag_c
        r = self._half_play
        y = self.play_mm
        F = self.free_mm
        xb = self._free_base_mm
        m = self.slope_mm_per_deg
        # free-length target -> play operator (hysteresis) -> first-order lag (creep); only
        # while a servo moves or the inputs changed (coasting covers the creep-only ticks)
        bow = self._bow
        for j in range(4):
            x = xb[j] + m[j] * th[j]
            if bow:
                x += bow * th[j] * (180.0 - th[j])
            yj = min(max(y[j], x - r), x + r)
            y[j] = yj
            F[j] += (yj - F[j]) * c
        self.time_s += dt_s
        if not (mv[0] or mv[1] or mv[2] or mv[3]) and (
            abs(y[0] - F[0]) < 1e-7
            and abs(y[1] - F[1]) < 1e-7
            and abs(y[2] - F[2]) < 1e-7
            and abs(y[3] - F[3]) < 1e-7
        ):
            F[:] = y  # creep done (to 0.1 nm): snap, far below the re-solve tolerance
            self._quiet = True
            self._quiet_pulses = list(pulse_us)
            self._polish()
            return
        Fs = self._Fs
        ts = self._th_solved
        tol = self._tol
        # a shaft move changes stiffness; a tol-sized angle change is far below anything seen
        if (
            abs(F[0] - Fs[0]) > tol
            or abs(F[1] - Fs[1]) > tol
            or abs(F[2] - Fs[2]) > tol
            or abs(F[3] - Fs[3]) > tol
            or th[0] != ts[0]
            or th[1] != ts[1]
            or th[2] != ts[2]
            or th[3] != ts[3]
        ):
            self._resolve()

    def _step_servos(self, dt_s: float, pulse_us) -> None:
        """Slew each shaft toward its true target angle; deadband; limp without pulse."""
        th = self.theta_deg
        mv = self.moving
        max_step = self._rate_deg_s * dt_s
        hdb = self._half_db_us
        lo, hi = self._theta_lo, self._theta_hi
        p0 = self.servo_pulse_at_0deg_us
        upd = self.servo_us_per_deg
        for j in range(4):
            p = pulse_us[j]
            if p <= 0:  # no pulse: the servo is limp and stays where it is
                mv[j] = False
                continue
            tgt = theta_from_pulse_deg(p, p0[j], upd[j])
            tgt = lo if tgt < lo else (hi if tgt > hi else tgt)
            err = tgt - th[j]
            if mv[j] or abs(err * upd[j]) > hdb:
                if abs(err) <= max_step:
                    th[j] = tgt
                    mv[j] = False
                else:
                    th[j] += max_step if err > 0 else -max_step
                    mv[j] = True
        self._servos_idle = not (mv[0] or mv[1] or mv[2] or mv[3])
        self._idle_pulses = list(pulse_us)

    # -- coasting (see _Coast) -----------------------------------------------------------
    def _start_coast(self, pulse_us, dt_s: float) -> bool:
        """Begin a coasting segment from the current state: the servos are idle with these
        inputs, so y is already what the play operator gives for them and only creep moves.
        False when creep is about to converge anyway (the tick-by-tick path snaps)."""
        y = tuple(self.play_mm)
        F = self.free_mm
        e = (F[0] - y[0], F[1] - y[1], F[2] - y[2], F[3] - y[3])
        emax = max(abs(e[0]), abs(e[1]), abs(e[2]), abs(e[3]))
        lam = 1.0 - self._lag_c
        if emax * lam < 1e-7:
            return False
        co = _Coast()
        co.pulses = list(pulse_us)
        co.dt = dt_s
        co.y, co.e, co.lam, co.emax = y, e, lam, emax
        co.n, co.t, co.synced = 0, 1.0, -1
        th = self.theta_deg
        k = self._stiffness(th)
        geo = self.geometry
        spring_inputs = self._rigid or self._yaw_loads
        q = self._q
        hess: list = []

        def exact(t):
            nonlocal q
            Ft = (y[0] + e[0] * t, y[1] + e[1] * t, y[2] + e[2] * t, y[3] + e[3] * t)
            psi, com = self._twist(Ft)
            Fs, geo_t = self._spring_inputs(Ft, psi) if spring_inputs else (Ft, geo)
            # accept 1e-3: the step after that leaves < 1e-9 mm (quadratic convergence)
            q = solve_equilibrium(Fs, k, geo_t, q, com, accept=1e-3, hessian_out=hess)
            pos, quat = pose_from_configuration(q[0], q[1], q[2], psi, self._rigid)
            return (*q, *pos, *quat), (pos, quat)

        rows, poses = [], []
        for t in reversed(_COAST_NODES):  # from the current state (t = 1) down
            row, pose = exact(t)
            rows.append(row)
            poses.append(pose)
        rows.reverse()
        poses.reverse()
        co.q_end = (rows[0][0], rows[0][1], rows[0][2])  # the equilibrium at F = y (t = 0)
        co.coef = _poly_fit(rows)
        co.poses = poses
        co.check_poses = []
        ok = True
        for t in _COAST_CHECKS:
            row, pose = exact(t)
            co.check_poses.append((t, pose))
            fit = [_poly_eval(c, t) for c in co.coef]
            s_mm = row[2]
            if (
                abs(fit[0] - row[0]) * s_mm > COAST_POSITION_TOL_MM
                or abs(fit[1] - row[1]) * s_mm > COAST_POSITION_TOL_MM
                or max(abs(fit[i] - row[i]) for i in (2, 3, 4, 5)) > COAST_POSITION_TOL_MM
                or max(abs(fit[i] - row[i]) for i in (6, 7, 8, 9)) > COAST_QUAT_TOL
            ):
                ok = False
        co.ok = ok
        if ok:
            self._hessian[:] = hess  # same stiffness: valid for chord steps after the coast
        self._coast = co
        self.coast_segments += 1
        return ok

    coasting = True  # False: tick by tick always (the reference the coast is tested against)

    def coast_tick(self) -> None:
        """One tick of the current coasting segment (most of a sweep's ticks): closed-form
        creep; the pose is the segment's interpolant, evaluated only when someone looks.
        Only valid while coasting with the segment's own inputs (``step`` checks that; the
        rig calls this directly when it knows the inputs did not change)."""
        co = self._coast
        n = co.n + 1  # type: ignore[union-attr]
        co.n = n  # type: ignore[union-attr]
        t = co.t = co.lam**n  # type: ignore[union-attr]
        y = co.y  # type: ignore[union-attr]
        e = co.e  # type: ignore[union-attr]
        F = self.free_mm
        F[0] = y[0] + e[0] * t
        F[1] = y[1] + e[1] * t
        F[2] = y[2] + e[2] * t
        F[3] = y[3] + e[3] * t
        self.time_s += co.dt  # type: ignore[union-attr]
        self.pose_version += 1
        if co.emax * t < 1e-7:  # type: ignore[union-attr]
            self._finish_coast(co, co.pulses)  # type: ignore[arg-type, union-attr]

    def _sync(self) -> None:
        """While coasting: materialise the equilibrium of the current free lengths (the
        configuration from the interpolant, the pose exactly from it) as a solve would."""
        co = self._coast
        if co is None or not co.ok or co.synced == co.n:
            return
        co.synced = co.n
        t = co.t
        c = co.coef
        q = (_poly_eval(c[0], t), _poly_eval(c[1], t), _poly_eval(c[2], t))
        F = tuple(self.free_mm)
        psi, com = self._twist(F)
        self._q = q
        self._psi = psi
        self._com = com
        self._Fs = F
        self._th_solved = tuple(self.theta_deg)
        self._pose = pose_from_configuration(q[0], q[1], q[2], psi, self._rigid)

    def _end_coast(self) -> None:
        """Leave the coasting segment (inputs changed): its state becomes the solved one."""
        self._sync()
        if self._coast is not None and self._coast.ok:
            self.pose_version += 1
        self._coast = None

    def _finish_coast(self, co: _Coast, pulse_us) -> None:
        """Creep converged (to 0.1 nm) during a coast: snap and polish, as step() does."""
        self._coast = None
        self.free_mm[:] = co.y
        self._quiet = True
        self._quiet_pulses = list(pulse_us)
        self._q = co.q_end  # the exact equilibrium at F = y: the polish is one iteration
        self._polish()

    def _twist(self, F) -> tuple[float, tuple[float, float, float]]:
        """Twist psi (rad) for free lengths F, and the centre of mass it rotates (in P; with
        rigid ends r its height is counted from the arc's end, r below P)."""
        r = self._free_ref
        h0, h1, h2, h3 = self.handedness
        # the handedness-signed free-length change: ~ slope * tau (tau = sum h_J theta_J)
        psi = self._twist_rad_per_mm * (
            h0 * (F[0] - r[0]) + h1 * (F[1] - r[1]) + h2 * (F[2] - r[2]) + h3 * (F[3] - r[3])
        )
        if self._bow:  # the bow lengthens the HSAs, it does not twist them
            th = self.theta_deg
            psi -= (
                self._twist_rad_per_mm
                * self._bow
                * sum(h * t * (180.0 - t) for h, t in zip(self.handedness, th, strict=True))
            )
        cz, sz = math.cos(psi), math.sin(psi)
        cx, cy, h = self._com_p
        return psi, (cz * cx - sz * cy, sz * cx + cz * cy, h)

    @property
    def _F_solved(self) -> tuple:
        """The free lengths the current pose is the equilibrium of."""
        self._sync()
        return self._Fs

    def _polish(self) -> None:
        """Full-precision Newton on the settled state (the hot path stops at ~1e-6)."""
        self._hessian.clear()
        acc = self._accept
        self._accept = 0.0
        try:
            self._resolve()
        finally:
            self._accept = acc

    def settle_to_pulses(self, pulse_us) -> None:
        """Jump to the fully settled state for these pulses (no creep left, play centred on
        the approach from the current side). For tests and quick ground truth."""
        self._end_coast()
        self._quiet = False
        self._servos_idle = False
        for j in range(4):
            if pulse_us[j] > 0:
                t = self.true_theta_from_pulse(j, pulse_us[j])
                self.theta_deg[j] = min(max(t, self._theta_lo), self._theta_hi)
            self.moving[j] = False
        r = self._half_play
        for j, x in enumerate(self._free_target(self.theta_deg)):
            self.play_mm[j] = min(max(self.play_mm[j], x - r), x + r)
            self.free_mm[j] = self.play_mm[j]
        self._polish()

    def _resolve(self) -> None:
        F = tuple(self.free_mm)
        th = tuple(self.theta_deg)
        g = self._gain
        k0 = self.k0_n_per_mm
        k = (
            k0[0] * (1.0 + g * th[0]),
            k0[1] * (1.0 + g * th[1]),
            k0[2] * (1.0 + g * th[2]),
            k0[3] * (1.0 + g * th[3]),
        )
        # net free-length imbalance of the two handed pairs twists the platform
        psi, com = self._twist(F)
        self._com = com
        if self._rigid or self._yaw_loads:
            Fm, geo = self._spring_inputs(F, psi)
        else:
            Fm, geo = F, self.geometry
        if th == self._th_solved and self._hessian and self._q is not None:
            # only creep moved the free lengths: stiffness unchanged, reuse the Hessian
            a, b, sg, step = chord_step(Fm, k, geo, self._q, com, self._hessian)
            if step < self._accept:
                self._q = (a, b, sg)
            else:
                self._q = solve_equilibrium(
                    Fm, k, geo, self._q, com, accept=self._accept, hessian_out=self._hessian
                )
        else:
            self._q = solve_equilibrium(
                Fm, k, geo, self._q, com, accept=self._accept, hessian_out=self._hessian
            )
        self._psi = psi
        self._Fs = F
        self._th_solved = th
        self.solves += 1
        self.pose_version += 1
        self._pose = pose_from_configuration(self._q[0], self._q[1], self._q[2], psi, self._rigid)

    # -- ground truth -----------------------------------------------------------------
    @property
    def com_mm(self) -> tuple[float, float, float]:
        """Centre of mass in P (mm) as the last solve used it (rotated by the twist)."""
        self._sync()
        cx, cy, cz = self._com
        return (cx, cy, cz - self._rigid) if self._rigid else self._com

    @property
    def configuration(self) -> tuple[float, float, float, float]:
        """(a, b, sigma_mm, psi_rad) of the current equilibrium."""
        self._sync()
        a, b, s = self._q  # type: ignore[misc]
        return a, b, s, self._psi

    def pose_in_base(self) -> tuple[tuple[float, float, float], tuple[float, float, float, float]]:
        """Platform frame P in base frame B: position (mm), quaternion (x, y, z, w)."""
        self._sync()
        return self._pose

    def platform_transform(self) -> np.ndarray:
        """4x4 T_BP (mm)."""
        pos, q = self.pose_in_base()
        T = np.eye(4)
        T[:3, :3] = matrix_from_quat(q)
        T[:3, 3] = pos
        return T

    def arc_parameters(self) -> tuple[float, float, float]:
        """(kappa 1/mm, phi rad, s mm) of the equilibrium (phi 0 when straight)."""
        self._sync()
        a, b, s = self._q  # type: ignore[misc]
        alpha = math.hypot(a, b)
        return alpha / s, (math.atan2(b, a) if alpha > 0 else 0.0), s

    def free_lengths_mm(self) -> np.ndarray:
        return np.array(self.free_mm)

    def stiffness_n_per_mm(self) -> np.ndarray:
        return np.array(self._stiffness(self.theta_deg))

    def arc_lengths_mm(self) -> np.ndarray:
        """Axial length of each HSA's spring (4,): its fibre arc (of the bending middle with
        rigid ends; to the yawed corner with ``yaw_stretches_hsas``), what the spring feels."""
        self._sync()
        a, b, s = self._q  # type: ignore[misc]
        F = self._Fs
        Fs, geo = self._spring_inputs(F, self._psi)
        mid = self._middle(F)
        return np.array(
            [
                s - a * bx - b * by + (mj - fj)
                for bx, by, mj, fj in zip(geo.bx_mm, geo.by_mm, mid, Fs, strict=True)
            ]
        )

    def bottom_corners_mm(self) -> np.ndarray:
        """(4, 3) HSA bottoms in B (radius d at the azimuths)."""
        g = self.geometry
        return np.column_stack([g.bx_mm, g.by_mm, np.zeros(4)])

    def true_lengths_mm(self) -> np.ndarray:
        """Observed-style lengths (4,): distance from each HSA's bottom (in B) to its top (in
        P), as DESIGN.md defines the mocap-observed length."""
        T = self.platform_transform()
        bottoms = self.bottom_corners_mm()
        tops = bottoms @ T[:3, :3].T + T[:3, 3]
        return np.linalg.norm(tops - bottoms, axis=1)

    def settled_lengths_mm(self, theta_deg: np.ndarray) -> np.ndarray:
        """Quasi-static observed lengths (N, 4) for true shaft angles (N, 4) in degrees, with
        no creep or hysteresis left: the twin's static map theta -> L (for fits and tests).
        Leaves the twin's state as it was."""
        theta = np.atleast_2d(np.asarray(theta_deg, dtype=float))
        if theta.shape[-1] != 4:
            raise InputError(f"theta_deg must have 4 columns (A, B, C, D), got {theta.shape}")
        self._end_coast()  # (the next step starts a new segment from the same state)
        saved = (
            list(self.theta_deg),
            list(self.play_mm),
            list(self.free_mm),
            self._q,
            self._psi,
            self._Fs,
            self._th_solved,
            self._pose,
            self.solves,
            list(self._hessian),
            self._com,
            self.pose_version,
        )
        out = np.empty_like(theta)
        try:
            for i, row in enumerate(theta.tolist()):
                self.theta_deg[:] = row
                self.free_mm[:] = self._free_target(row)
                self._polish()
                out[i] = self.true_lengths_mm()
        finally:
            (
                self.theta_deg[:],
                self.play_mm[:],
                self.free_mm[:],
                self._q,
                self._psi,
                self._Fs,
                self._th_solved,
                self._pose,
                self.solves,
                self._hessian[:],
                self._com,
                self.pose_version,
            ) = saved
        return out


# ---------------------------------------------------------------------------------------
# Motion capture


class MocapModel:
    """Turns the twin's pose into rigid-body samples as OptiTrack would report them.

    World: Motive's Y-up frame. Frame B sits at ``base_position_m`` with its z along the
    world's +y, yawed about the world's y and slightly tilted. The rigid bodies are frames B
    and P (``frames = "model"``) or Motive-created bodies (``"motive"``: pivot at the marker
    centroid, axes of the world at creation, i.e. at the twin's start pose).
    Noise and dropouts come from their own random stream (``[seed, 1]``), one block of
    random numbers per frame index, so they do not depend on how often anyone polls.
    """

    _BLOCK = 2048

    def __init__(
        self, cfg: SimConfig, twin: Twin, base_name: str = "base", platform_name: str = "platform"
    ) -> None:
        self.cfg = cfg
        self.base_name = base_name
        self.platform_name = platform_name
        R0 = _rx(-math.pi / 2)  # B's z (up the HSAs) -> the world's +y
        tilt_x, tilt_z = (math.radians(float(t)) for t in cfg.base_tilt_deg)
        R_wb = _rz(tilt_z) @ _rx(tilt_x) @ _ry(math.radians(cfg.base_yaw_deg)) @ R0
        self.q_wb = quat_from_matrix(R_wb)
        self.t_wb_mm = tuple(float(x) * 1000.0 for x in cfg.base_position_m)
        if cfg.frames == "model":
            self.q_b_body = (0.0, 0.0, 0.0, 1.0)
            self.t_b_body_mm = (0.0, 0.0, 0.0)
            self.q_p_body = (0.0, 0.0, 0.0, 1.0)
            self.t_p_body_mm = (0.0, 0.0, 0.0)
        else:
            # Body axes = world axes at creation, pivot at the marker centroid.
            self.q_b_body = quat_conj(self.q_wb)  # R_B_body = R_WB^T
            cb = cfg.base_markers_centroid_mm
            self.t_b_body_mm = (float(cb[0]), float(cb[1]), float(cb[2]))
            pos_p, q_p = twin.pose_in_base()
            q_wp0 = quat_mul(self.q_wb, q_p)
            self.q_p_body = quat_conj(q_wp0)
            cp = cfg.platform_markers_centroid_mm
            self.t_p_body_mm = (float(cp[0]), float(cp[1]), float(cp[2]))
        self.base_world = self._to_world(
            (0.0, 0.0, 0.0), (0.0, 0.0, 0.0, 1.0), self.t_b_body_mm, self.q_b_body
        )
        self._rng = np.random.default_rng([cfg.seed, 1])
        self._block_start = -self._BLOCK
        self._block: list[list[float]] = []
        self._sig_p = cfg.position_noise_mm / 1000.0
        self._sig_r = math.radians(cfg.rotation_noise_deg)
        self._drop = cfg.frame_drop_rate
        p_end = 1.0 / cfg.untracked_mean_frames
        f = cfg.untracked_fraction
        self._p_end = p_end
        self._p_start = f * p_end / (1.0 - f) if f > 0 else 0.0
        self._untracked = [False, False]
        self._last: list[BodyPose | None] = [None, None]
        self._err_m = cfg.mean_error_mm / 1000.0
        self._cache_version = -1
        self._plat_world = self.base_world
        self._identity_p_body = self.t_p_body_mm == (0.0, 0.0, 0.0) and self.q_p_body == (
            0.0,
            0.0,
            0.0,
            1.0,
        )
        self._coast: _Coast | None = None  # the twin's segment the world fit is for
        self._coast_world: np.ndarray | None = None  # its (deg + 1, 7) coefficients
        self._table: list = []  # world poses at the segment's ticks _table_start, ...
        self._table_start = 0

    def _to_world(self, pos_mm, quat, t_body_mm, q_body):
        """World pose (m, quat) of a body whose frame is (t_body, q_body) in a model frame
        that sits at (pos_mm, quat) in B."""
        p = quat_rotate(quat, t_body_mm)
        p = (pos_mm[0] + p[0], pos_mm[1] + p[1], pos_mm[2] + p[2])
        pw = quat_rotate(self.q_wb, p)
        q = quat_mul(quat_mul(self.q_wb, quat), q_body)
        t = self.t_wb_mm
        return ((t[0] + pw[0]) / 1000.0, (t[1] + pw[1]) / 1000.0, (t[2] + pw[2]) / 1000.0), q

    def rigid_body_offsets(self) -> dict[str, dict[str, list[float]]]:
        """The rig.toml ``[mocap.base_offset]``/``[mocap.platform_offset]`` values (pose of B
        in the base body, of P in the platform body: mm, quaternion xyzw) for this
        placement."""
        out = {}
        for key, t, q in (
            ("base_offset", self.t_b_body_mm, self.q_b_body),
            ("platform_offset", self.t_p_body_mm, self.q_p_body),
        ):
            qi = quat_conj(q)
            ti = quat_rotate(qi, t)
            out[key] = {"position_mm": [-ti[0], -ti[1], -ti[2]], "quat_xyzw": list(qi)}
        return out

    def _platform_world(self, pos, q):
        if self._identity_p_body:
            # the body is frame P itself: only B -> world (bitwise what _to_world gives)
            pw = quat_rotate(self.q_wb, pos)
            t = self.t_wb_mm
            return (
                ((t[0] + pw[0]) / 1000.0, (t[1] + pw[1]) / 1000.0, (t[2] + pw[2]) / 1000.0),
                quat_mul(self.q_wb, q),
            )
        return self._to_world(pos, q, self.t_p_body_mm, self.q_p_body)

    def world_poses(self, twin: Twin):
        """Noise-free world poses (position m, quat xyzw) of the base and platform bodies."""
        if twin.pose_version != self._cache_version:
            self._plat_world = self._platform_world(*twin.pose_in_base())
            self._cache_version = twin.pose_version
        return self.base_world, self._plat_world

    def _fit_coast(self, co: _Coast) -> None:
        """The platform body's world pose over a coasting segment of the twin, interpolated
        like the twin's pose (same nodes), checked at the twin's check points."""
        self._coast = co
        rows = []
        for pos, q in co.poses:
            p, qw = self._platform_world(pos, q)
            rows.append((*p, *qw))
        coef = _poly_fit(rows)
        # With the platform body = frame P the world pose is a linear map of the twin's
        # pose, so its interpolant is that map of the twin's (already checked) interpolant.
        for t, (pos, q) in [] if self._identity_p_body else co.check_poses:
            p, qw = self._platform_world(pos, q)
            fit = [_poly_eval(c, t) for c in coef]
            if (
                max(abs(fit[i] - p[i]) for i in range(3)) > 1e-3 * COAST_POSITION_TOL_MM
                or max(abs(fit[3 + i] - qw[i]) for i in range(4)) > COAST_QUAT_TOL
            ):
                self._coast_world = None  # exact per frame instead (twin.pose_in_base)
                return
        self._coast_world = np.array(coef).T
        self._table = []
        self._table_start = 0

    _TABLE_TICKS = 128

    def _coast_table(self, co: _Coast) -> None:
        """World poses (px, py, pz, qx, qy, qz, qw) of the platform body at the next
        _TABLE_TICKS ticks of the coasting segment from its current tick, from the
        interpolant in one vectorised evaluation (a Horner per frame costs more)."""
        n = np.arange(co.n, co.n + self._TABLE_TICKS)
        t = co.lam ** n.astype(float)
        powers = t[:, None] ** np.arange(_COAST_DEG + 1)
        coef = self._coast_world
        assert coef is not None  # only called while a coasting segment's table is set
        self._table = list(map(tuple, (powers @ coef).tolist()))
        self._table_start = co.n

    def _row(self, frame_index: int) -> list:
        i = frame_index - self._block_start
        if i < 0 or i >= self._BLOCK:
            if frame_index < self._block_start:
                raise InputError("mocap frames must be sampled in increasing order")
            self._block_start += self._BLOCK * ((frame_index - self._block_start) // self._BLOCK)
            self._block = self._make_block()
            i = frame_index - self._block_start
        return self._block[i]

    def _make_block(self) -> list:
        """Random numbers of the next block of frames, vectorised: per frame the noisy base
        pose (it never moves), the platform's position noise and unit noise quaternion, and
        three uniforms (frame drop, occlusion of each body)."""
        n = self._rng.standard_normal((self._BLOCK, 12))
        u = self._rng.random((self._BLOCK, 3))
        half = 0.5 * self._sig_r

        def noise_quat(v: np.ndarray) -> np.ndarray:
            q = np.column_stack([half * v, np.ones(len(v))])
            return q / np.linalg.norm(q, axis=1, keepdims=True)

        (bx, by, bz), bq = self.base_world
        base_pos = np.array([bx, by, bz]) + self._sig_p * n[:, 0:3]
        base_q = quat_multiply(np.array(bq), noise_quat(n[:, 3:6]))
        base_q *= np.where(base_q[:, 3:4] < 0, -1.0, 1.0)
        # per frame: (drop, occlusion A, B uniforms, base position, base quaternion,
        # platform position noise x, y, z, platform noise quaternion x, y, z, w); built
        # column-wise (one list per column, tuples zipped in C: tolist dominates; the
        # columns have the same length by construction, and strict=True costs 0.2 us/frame)
        c = np.ascontiguousarray(
            np.concatenate(
                [u, base_pos, base_q, self._sig_p * n[:, 6:9], noise_quat(n[:, 9:12])], axis=1
            ).T
        ).tolist()
        return list(
            zip(
                c[0],
                c[1],
                c[2],
                zip(c[3], c[4], c[5], strict=False),
                zip(c[6], c[7], c[8], c[9], strict=False),
                *c[10:],
                strict=False,
            )
        )

    def sample(self, frame_index: int, twin: Twin) -> tuple[BodyPose, BodyPose] | None:
        """The two body samples of frame ``frame_index`` (None when the frame is dropped)."""
        i = frame_index - self._block_start
        u_drop, u0, u1, bpos, bquat, nx, ny, nz, qx, qy, qz, qw = (
            self._block[i] if 0 <= i < self._BLOCK else self._row(frame_index)
        )
        # Occlusion episodes advance even on dropped frames (they are physical).
        unt = self._untracked
        unt0, unt1 = unt
        if unt0:
            if u0 < self._p_end:
                unt[0] = unt0 = False
        elif u0 < self._p_start:
            unt[0] = unt0 = True
        if unt1:
            if u1 < self._p_end:
                unt[1] = unt1 = False
        elif u1 < self._p_start:
            unt[1] = unt1 = True
        if u_drop < self._drop:
            return None
        last = self._last
        o = _new(BodyPose)  # the base body (inline _body_pose: once per frame)
        _set_name(o, self.base_name)
        _set_id(o, 1)
        if not unt0:
            _set_pos(o, bpos)
            _set_quat(o, bquat)
            _set_valid(o, True)
            _set_err(o, self._err_m)
            last[0] = o
        elif last[0] is not None:
            _set_pos(o, last[0].position_m)
            _set_quat(o, last[0].quat_xyzw)
            _set_valid(o, False)
            _set_err(o, 0.0)
        else:
            _set_pos(o, bpos)
            _set_quat(o, bquat)
            _set_valid(o, False)
            _set_err(o, self._err_m)
        base = o
        if unt1 and last[1] is not None:
            return base, _body_pose(
                self.platform_name, 2, last[1].position_m, last[1].quat_xyzw, False, 0.0
            )
        co = twin._coast
        if co is not None and co.ok:
            if co is not self._coast:
                self._fit_coast(co)
            if self._coast_world is not None:
                # coasting: the world pose at the twin's tick, from the segment's table
                i = co.n - self._table_start
                if not 0 <= i < len(self._table):
                    self._coast_table(co)
                    i = 0
                px, py, pz, x, y, z, w = self._table[i]
            else:
                (px, py, pz), (x, y, z, w) = self.world_poses(twin)[1]
        else:
            if twin.pose_version != self._cache_version:
                self.world_poses(twin)
            (px, py, pz), (x, y, z, w) = self._plat_world
        rx, ry, rz, rw = quat_mul((x, y, z, w), (qx, qy, qz, qw))  # the noise after the pose
        o = _new(BodyPose)
        _set_name(o, self.platform_name)
        _set_id(o, 2)
        _set_pos(o, (px + nx, py + ny, pz + nz))
        _set_quat(o, (rx, ry, rz, rw) if rw >= 0 else (-rx, -ry, -rz, -rw))
        _set_valid(o, not unt1)
        _set_err(o, self._err_m)
        if not unt1:
            last[1] = o
        return base, o
