"""hsa_cli.prediction: the model file's forward kinematics and its extrapolation flag."""

from __future__ import annotations

import numpy as np

from hsa_cli import kinematics
from hsa_cli.model import Model, Twist
from hsa_cli.prediction import extrapolating, model_pose

RNG = np.random.default_rng(12)
THETA = RNG.uniform(0, 180, (500, 4))


def coupled() -> Model:
    beta0 = 0.12 * np.eye(4) + 0.01 * RNG.standard_normal((4, 4))
    return Model(43.68, beta0, np.array([121.0, 122.5, 120.7, 123.0]))


def test_without_twist_it_is_the_papers_predict_exactly():
    m = coupled()
    pe = model_pose(THETA, m)
    p = kinematics.predict(THETA, m)
    for name in ("lengths_mm", "kappa_per_mm", "phi_rad", "s_mm", "alpha_rad", "position_mm"):
        assert np.array_equal(getattr(pe, name), getattr(p, name)), name
    assert np.array_equal(pe.yaw_rad, np.zeros(len(THETA)))
    assert np.array_equal(
        pe.rotation, kinematics.rotation_from_arc(p.kappa_per_mm, p.phi_rad, p.s_mm)
    )
    assert model_pose(THETA, m, rotation=False).rotation is None
    # a [twist] of zeros is twist-aware in form and the same model in substance
    z = model_pose(THETA, m.replace(twist=Twist()))
    assert np.allclose(z.position_mm, p.position_mm, atol=1e-9)
    assert np.allclose(z.yaw_rad, 0.0)


def test_with_twist_and_rigid_ends_it_is_predict_twist_with_the_models_law():
    m = coupled().replace(
        rigid_end_mm=5.0, twist=Twist(0.06, 2.0, 360.0, (1, -1, 1, -1), (0.5, 0.5, -0.5, -0.5))
    )
    pe = model_pose(THETA, m)
    ref = kinematics.predict_twist(THETA, m, m.law())
    assert np.array_equal(pe.position_mm, ref.position_mm)
    assert np.array_equal(pe.yaw_rad, ref.yaw_rad)
    assert np.array_equal(pe.rotation, ref.rotation)
    tau = kinematics.twist_sum_deg(THETA)
    assert np.allclose(np.rad2deg(pe.yaw_rad), 0.06 * tau + 2.0)
    # and it differs from the paper's model (the twist moves the platform)
    assert np.max(np.abs(pe.position_mm - kinematics.predict(THETA, m).position_mm)) > 1.0
    # rigid ends alone are enough to leave the paper's path
    r = model_pose(THETA, coupled().replace(rigid_end_mm=5.0))
    assert np.allclose(r.yaw_rad, 0.0)


def test_extrapolating():
    m = coupled()
    assert not extrapolating(THETA, m).any()  # no [range]: never
    m = m.replace(
        theta_min_deg=np.full(4, 10.0),
        theta_max_deg=np.full(4, 170.0),
        tau_min_deg=-100.0,
        tau_max_deg=100.0,
    )
    theta = np.array(
        [
            [10.0, 10.0, 10.0, 10.0],  # on the edge: inside
            [9.0, 10.0, 10.0, 10.0],  # A below
            [10.0, 10.0, 10.0, 171.0],  # D above
            [150.0, 10.0, 60.0, 10.0],  # tau = 190 > 100
            [170.0 + 1e-9, 60.0, 10.0 - 1e-9, 60.0],  # rounding at the edge: inside
            [170.12, 60.0, 9.8, 60.0],
        ]
    )  # servo read-back at the edge: inside
    assert extrapolating(theta, m).tolist() == [False, True, True, True, False, False]
    assert extrapolating(theta[0], m).tolist() == [False]
