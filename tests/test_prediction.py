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


# ---------------------------------------------------------------------------------------
# time series with the model's creep


def twisting() -> Model:
    m = coupled()
    return m.replace(
        twist=Twist(0.06, 0.5, 360.0, (0.1, -0.2, 0.3, -0.4), (1.0, 2.0, 3.0, 4.0)),
        rigid_end_mm=5.0,
    )


def test_series_without_creep_is_model_pose_exactly():
    from hsa_cli.prediction import model_pose_series

    t = np.arange(len(THETA)) * 0.01
    for m in (coupled(), twisting()):
        a = model_pose(THETA, m, rotation=False)
        for b in (
            model_pose_series(t, THETA, m),  # no [creep]
            model_pose_series(t, THETA, m.replace(creep_tau_s=0.0)),
            model_pose_series(t, THETA, m.replace(creep_tau_s=0.3), tau_s=0.0),
        ):
            for name in ("lengths_mm", "yaw_rad", "alpha_rad", "phi_rad", "position_mm"):
                assert np.array_equal(getattr(a, name), getattr(b, name)), name


def test_series_with_creep_lags_the_static_lengths_and_yaw():
    """The lengths and yaw the forward kinematics gets are the static ones through the lag;
    the pose is the same kinematics of those (so a settled input gives the static pose)."""
    from hsa_cli import creep
    from hsa_cli.prediction import model_pose_series, static_lengths_yaw

    t = np.cumsum(RNG.uniform(0.005, 0.02, len(THETA)))
    seg = np.repeat([0, 1], len(THETA) // 2)
    for m in (coupled(), twisting()):
        m = m.replace(creep_tau_s=0.25)
        pe = model_pose_series(t, THETA, m, segment=seg)
        L, psi = static_lengths_yaw(THETA, m)
        assert np.allclose(pe.lengths_mm, creep.lag_filter(t, L, 0.25, seg), atol=1e-12)
        assert np.allclose(pe.yaw_rad, creep.lag_filter(t, psi, 0.25, seg), atol=1e-12)
        ref = kinematics.pose_from_lengths_yaw(
            pe.lengths_mm, pe.yaw_rad, m.d_mm, m.rigid_end_mm, rotation=False
        )
        assert np.array_equal(ref.position_mm, pe.position_mm)
        # the first sample of each segment is settled: the static pose there
        st = model_pose(THETA[[0, len(THETA) // 2]], m, rotation=False)
        assert np.allclose(pe.position_mm[[0, len(THETA) // 2]], st.position_mm, atol=1e-9)
        # a held state converges to the static pose
        hold = np.repeat(THETA[:2], 200, axis=0)
        th = np.arange(400) * 0.02
        ph = model_pose_series(th, hold, m)
        assert np.allclose(ph.position_mm[-1], model_pose(THETA[1:2], m).position_mm[0])
        assert not np.allclose(ph.position_mm[201], model_pose(THETA[1:2], m).position_mm[0])


def test_a_single_state_is_settled_creep_does_not_change_model_pose():
    """hsa predict / solve / workspace predict states without history: [creep] is ignored."""
    for m in (coupled(), twisting()):
        a = model_pose(THETA, m, rotation=False)
        b = model_pose(THETA, m.replace(creep_tau_s=0.3), rotation=False)
        assert np.array_equal(a.position_mm, b.position_mm)
        assert np.array_equal(a.lengths_mm, b.lengths_mm)
