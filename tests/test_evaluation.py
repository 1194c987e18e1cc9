"""Evaluation core: statistics by hand, alignment with a known lag, grouping, JSON shape."""

from __future__ import annotations

import math

import numpy as np
import pytest

from hsa_cli import evaluation as ev
from hsa_cli.errors import InputError, RecordingError
from hsa_cli.model import Model, load_rig

RIG = load_rig(None)
D_MM = RIG.d_mm
AZ = np.radians([45.0, -45.0, -135.0, 135.0])
CORNERS = D_MM * np.stack([np.cos(AZ), np.sin(AZ), np.zeros(4)], axis=1)  # (4, 3)


def _rz(a):
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])


def _ry(a):
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0, s], [0, 1.0, 0], [-s, 0, c]])


def _quat(R):
    """xyzw of a rotation matrix (trace branch; fine for the small rotations used here)."""
    w = math.sqrt(1.0 + R[0, 0] + R[1, 1] + R[2, 2]) / 2.0
    return np.array(
        [
            (R[2, 1] - R[1, 2]) / (4 * w),
            (R[0, 2] - R[2, 0]) / (4 * w),
            (R[1, 0] - R[0, 1]) / (4 * w),
            w,
        ]
    )


def _arc_pose(kappa, phi, s):
    """Platform pose in B for a constant-curvature arc (DESIGN.md formulas)."""
    if kappa == 0:
        return np.eye(3), np.array([0.0, 0.0, s])
    a = kappa * s
    p = np.array(
        [
            math.cos(phi) * (1 - math.cos(a)) / kappa,
            math.sin(phi) * (1 - math.cos(a)) / kappa,
            math.sin(a) / kappa,
        ]
    )
    return _rz(phi) @ _ry(a) @ _rz(-phi), p


def _chords(R, p):
    return np.linalg.norm(p + CORNERS @ R.T - CORNERS, axis=1)


def _predict_by_hand(theta, model):
    lA, lB, lC, lD = model.beta0_mm_per_deg @ theta + model.beta1_mm
    k = math.hypot((lC - lA) / (lC + lA), (lD - lB) / (lD + lB)) / D_MM
    phi = math.atan2(lB * lC - lA * lD, lC * lD - lA * lB)
    ls = (lA + lB + lC + lD) / 4
    s = ls if k < 1e-12 else 2 / k * math.asin(k * ls / 2)
    R, p = _arc_pose(k, phi, s)
    return np.array([lA, lB, lC, lD]), p, math.degrees(k * s), math.degrees(phi)


# ---------------------------------------------------------------------------------------
# Statistics


def test_stats_by_hand():
    s = ev.stats_of(np.array([1.0, -2.0, 3.0, 4.0]))
    assert s.mean == pytest.approx(1.5)
    assert s.sd == pytest.approx(math.sqrt(7.0))  # sum of squared deviations 21, ddof 1
    assert (s.min, s.max) == (-2.0, 4.0)
    assert s.rmse == pytest.approx(math.sqrt(7.5))
    assert s.p95 == pytest.approx(3.85)  # |x| sorted 1,2,3,4: 3 + 0.85 * (4 - 3)
    assert s.n == 4


def test_stats_empty_and_single():
    e = ev.stats_of(np.array([]))
    assert e.n == 0 and all(math.isnan(v) for v in e.as_dict().values())
    one = ev.stats_of(np.array([-2.0]))
    assert one.mean == -2.0 and math.isnan(one.sd) and one.p95 == 2.0 and one.rmse == 2.0


def test_wrapped_deg():
    got = ev.wrapped_deg(np.array([0.0, 180.0, -180.0, 190.0, -190.0, 540.0, 359.0]))
    np.testing.assert_allclose(got, [0.0, 180.0, 180.0, -170.0, 170.0, 180.0, -1.0])


# ---------------------------------------------------------------------------------------
# Alignment


def test_alignment_with_known_lag():
    servo_t = np.arange(0.0, 10.0 + 1e-9, 0.02)  # 50 Hz
    servo_theta = np.stack(
        [10 * servo_t, 20 * servo_t, 180 - 10 * servo_t, np.full_like(servo_t, 45.0)], axis=1
    )
    mocap_t = np.arange(0.0, 10.0, 1 / 120) + 0.003  # 120 Hz, offset from the servo ticks
    lag = 0.25
    al = ev.aligned_angles(mocap_t, servo_t, servo_theta, lag_s=lag)
    expected_kept = mocap_t - lag >= 0.0
    np.testing.assert_array_equal(al.kept, expected_kept)
    assert al.n_dropped == int(np.count_nonzero(~expected_kept)) > 0
    tk = mocap_t[expected_kept] - lag
    np.testing.assert_allclose(al.theta_deg[:, 0], 10 * tk, atol=1e-9)
    np.testing.assert_allclose(al.theta_deg[:, 1], 20 * tk, atol=1e-9)
    np.testing.assert_allclose(al.theta_deg[:, 2], 180 - 10 * tk, atol=1e-9)
    np.testing.assert_allclose(al.theta_deg[:, 3], 45.0)
    # Without the lag the same samples pair with angles 2.5 deg ahead on channel A.
    al0 = ev.aligned_angles(mocap_t, servo_t, servo_theta)
    assert al0.n_dropped == 0
    np.testing.assert_allclose(al0.theta_deg[:, 0], 10 * mocap_t, atol=1e-9)


def test_alignment_drops_samples_after_servo_log_and_sorts():
    servo_t = np.array([2.0, 0.0, 1.0])  # out of order on purpose
    servo_theta = np.array([[20.0] * 4, [0.0] * 4, [10.0] * 4])
    al = ev.aligned_angles(np.array([-0.5, 0.5, 1.5, 2.0, 2.5]), servo_t, servo_theta)
    np.testing.assert_array_equal(al.kept, [False, True, True, True, False])
    np.testing.assert_allclose(al.theta_deg[:, 0], [5.0, 15.0, 20.0])
    assert al.n_dropped == 2


def test_alignment_ignores_servo_states_with_unknown_angles():
    servo_t = np.array([0.0, 1.0, 2.0, 3.0])
    servo_theta = np.array([[np.nan] * 4, [10.0] * 4, [20.0] * 4, [30.0] * 4])
    al = ev.aligned_angles(np.array([0.5, 1.5, 2.5]), servo_t, servo_theta)
    np.testing.assert_array_equal(al.kept, [False, True, True])
    np.testing.assert_allclose(al.theta_deg[:, 2], [15.0, 25.0])
    with pytest.raises(RecordingError, match="all four angles"):
        ev.aligned_angles(np.array([0.5]), servo_t[:1], servo_theta[:1])


def test_alignment_errors():
    with pytest.raises(RecordingError, match="do not overlap"):
        ev.aligned_angles(np.array([10.0, 11.0]), np.array([0.0, 1.0]), np.zeros((2, 4)))
    with pytest.raises(RecordingError, match="no servo angles"):
        ev.aligned_angles(np.array([0.0]), np.zeros(0), np.zeros((0, 4)))


def test_paired_indices_by_frame_number():
    ib, ip = ev.paired_indices(np.array([1, 2, 3, 5]), np.array([2, 3, 4, 5]))
    np.testing.assert_array_equal(ib, [1, 2, 3])
    np.testing.assert_array_equal(ip, [0, 1, 3])


# ---------------------------------------------------------------------------------------
# A small synthetic recording, evaluated end to end against hand-computed values


def _synthetic(model):
    """Five samples: straight at two heights, bent towards +x (phi 0) and towards phi 1 rad,
    and one barely bent (0.57 deg, below the phi threshold).

    Base rigid body sits at (0.1, 0.2, 0.05) m rotated 90 deg about z, so the world ->
    frame B transform is exercised. Returns the streams and the observed truth in B.
    """
    Rb = _rz(math.pi / 2)
    tb = np.array([100.0, 200.0, 50.0])  # mm
    truth = [
        (0.0, 0.0, 120.0),
        (0.0, 0.0, 123.0),
        (1 / 300.0, 0.0, 121.0),
        (1 / 400.0, 1.0, 121.0),
        (0.01 / 121.0, -2.0, 121.0),
    ]  # (kappa, phi, s)
    base_p, base_q, plat_p, plat_q, obs = [], [], [], [], []
    for k, phi, s in truth:
        R, p = _arc_pose(k, phi, s)
        base_p.append(tb / 1000.0)
        base_q.append(_quat(Rb))
        plat_p.append((tb + Rb @ p) / 1000.0)
        plat_q.append(_quat(Rb @ R))
        obs.append((_chords(R, p), p, math.degrees(k * s), math.degrees(phi)))
    return (np.array(base_p), np.array(base_q), np.array(plat_p), np.array(plat_q), obs)


def test_synthetic_recording_statistics_by_hand():
    model = RIG.uncoupled_model()
    coupled = Model(
        model.hsa_spacing_mm, model.beta0_mm_per_deg + 0.01, model.beta1_mm - 2.0, source="<test>"
    )
    bp, bq, pp, pq, obs = _synthetic(model)
    t = np.array([1.0, 2.0, 3.0, 4.0, 5.0])
    frames = np.arange(5)
    # Servo log at other times: linear ramps, so the interpolated angles are exact.
    servo_t = np.array([0.5, 5.5])
    servo_theta = np.array([[0.0, 5.0, 10.0, 0.0], [100.0, 55.0, 10.0, 50.0]])
    theta_at = servo_theta[0] + (t[:, None] - 0.5) / 5.0 * (servo_theta[1] - servo_theta[0])
    samples, counts = ev.samples_from_streams(
        t,
        frames,
        bp,
        bq,
        np.ones(5, bool),
        frames,
        pp,
        pq,
        np.ones(5, bool),
        servo_t,
        servo_theta,
        speed_rpm=15.0,
    )
    assert counts == ev.SampleCounts(paired=5, untracked=0, outside_servo_range=0)
    np.testing.assert_allclose(samples.theta_deg, theta_at)
    result = ev.evaluate(samples, {"model": coupled, "baseline": model}, D_MM)

    for name, m in (("model", coupled), ("baseline", model)):
        le, pe, ae, fe = [], [], [], []
        for i, (l_obs, p_obs, a_obs, f_obs) in enumerate(obs):
            l_pred, p_pred, a_pred, f_pred = _predict_by_hand(theta_at[i], m)
            le.append(l_pred - l_obs)
            pe.append(np.linalg.norm(p_pred - p_obs))
            ae.append(a_pred - a_obs)
            if a_obs > 2.0:
                fe.append((f_pred - f_obs + 180.0) % 360.0 - 180.0)
        le, pe, ae = np.array(le), np.array(pe), np.array(ae)
        got = result.as_dict()["models"][name]
        for key, vals in (
            ("length_error_mm", le.ravel()),
            ("position_error_mm", pe),
            ("position_error_pct", pe * 100 / m.rest_length_mm),
            ("alpha_error_deg", ae),
            ("phi_error_deg", np.array(fe)),
        ):
            want = ev.stats_of(vals).as_dict()
            for stat, v in want.items():
                assert got[key][stat] == pytest.approx(v, abs=1e-6), (name, key, stat)
                assert math.isfinite(v)
        assert got["n_samples"] == 5
        assert got["n_phi_excluded"] == 3  # only the 23 and 17 deg bends count for phi
        np.testing.assert_allclose(
            got["length_error_by_hsa_mm"]["C"]["mean"], le[:, 2].mean(), atol=1e-6
        )
    # A few statistics checked against plain numbers, not only against stats_of:
    base = result.as_dict()["models"]["baseline"]
    # Sample 0: angles (10, 10, 10, 5) deg -> 122.119 + 0.124 * theta mm, observed 120 mm.
    np.testing.assert_allclose(
        result.errors["baseline"].length_mm[0], [3.359, 3.359, 3.359, 2.739], atol=1e-9
    )
    assert result.errors["baseline"].position_mm[0] == pytest.approx(
        np.linalg.norm(_predict_by_hand(theta_at[0], model)[1] - [0, 0, 120.0])
    )
    assert base["phi_error_deg"]["min"] < base["phi_error_deg"]["max"]


def test_untracked_samples_are_dropped_and_counted():
    model = RIG.uncoupled_model()
    bp, bq, pp, pq, _obs = _synthetic(model)
    frames = np.arange(5)
    valid = np.array([True, False, True, True, True])
    samples, counts = ev.samples_from_streams(
        np.arange(5.0),
        frames,
        bp,
        bq,
        valid,
        frames,
        pp,
        pq,
        np.ones(5, bool),
        np.array([0.0, 2.5]),
        np.zeros((2, 4)),
    )
    assert counts.untracked == 1 and counts.outside_servo_range == 2
    np.testing.assert_allclose(samples.time_s, [0.0, 2.0])
    np.testing.assert_allclose(samples.base_position_mm[0], [100.0, 200.0, 50.0])


def test_geometry_check():
    rig_model = RIG.uncoupled_model()
    ev.check_geometry(rig_model, RIG.hsa_spacing_mm)
    other = Model(50.0, rig_model.beta0_mm_per_deg, rig_model.beta1_mm, source="other.toml")
    with pytest.raises(InputError, match="other.toml.*hsa_spacing_mm = 50"):
        ev.check_geometry(other, RIG.hsa_spacing_mm)


# ---------------------------------------------------------------------------------------
# Grouping by speed and the JSON shape


def _two_speed_evaluation():
    model = RIG.uncoupled_model()
    bp, bq, pp, pq, _obs = _synthetic(model)
    parts = []
    for src, (speed, theta) in enumerate(((30.0, 0.0), (0.15, 20.0), (math.nan, 5.0))):
        frames = np.arange(5)
        s, _ = ev.samples_from_streams(
            np.arange(5.0),
            frames,
            bp,
            bq,
            np.ones(5, bool),
            frames,
            pp,
            pq,
            np.ones(5, bool),
            np.array([0.0, 4.0]),
            np.full((2, 4), theta),
            speed_rpm=speed,
            source=src,
        )
        parts.append(s)
    samples = ev.Samples.concat(parts)
    return ev.evaluate(samples, {"model": model, "baseline": model}, D_MM), parts


def test_speed_groups():
    groups = ev.speed_groups(np.array([30.0, 0.15, 30.0, np.nan, 1.0]))
    assert list(groups) == ["0.15", "1", "30", "unknown"]
    np.testing.assert_array_equal(groups["30"], [0, 2])
    np.testing.assert_array_equal(groups["unknown"], [3])


def test_by_speed_statistics_match_each_group_alone():
    result, parts = _two_speed_evaluation()
    d = result.as_dict(by_speed=True)
    assert list(d["by_speed"]) == ["0.15", "30", "unknown"]
    slow = d["by_speed"]["0.15"]
    assert slow["speed_rpm"] == 0.15 and slow["n_samples"] == 5
    alone = ev.evaluate(parts[1], {"model": RIG.uncoupled_model()}, D_MM).as_dict()
    assert slow["models"]["model"]["position_error_mm"] == pytest.approx(
        alone["models"]["model"]["position_error_mm"]
    )
    assert d["by_speed"]["unknown"]["speed_rpm"] is None
    # Different angles per speed give different errors: the groups really are separate.
    fast = d["by_speed"]["30"]["models"]["model"]["position_error_mm"]["mean"]
    assert fast != pytest.approx(slow["models"]["model"]["position_error_mm"]["mean"])
    assert result.as_dict()["by_speed"] == {}


def test_json_shape():
    result, _ = _two_speed_evaluation()
    d = result.as_dict(by_speed=True)
    assert set(d) == {"models", "by_speed"}
    assert set(d["models"]) == {"model", "baseline"}
    stat_keys = {"mean", "sd", "min", "max", "rmse", "p95"}
    for m in [d["models"]["model"], *(g["models"]["baseline"] for g in d["by_speed"].values())]:
        for key in (
            "length_error_mm",
            "position_error_mm",
            "position_error_pct",
            "alpha_error_deg",
            "phi_error_deg",
        ):
            assert set(m[key]) == stat_keys
            assert all(isinstance(v, float) for v in m[key].values())
        assert isinstance(m["n_samples"], int)
        assert set(m["length_error_by_hsa_mm"]) == {"A", "B", "C", "D"}


def test_error_columns():
    result, _ = _two_speed_evaluation()
    names, table = ev.error_columns(result)
    assert table.shape == (15, len(names))
    assert names[:7] == [
        "source",
        "time_s",
        "speed_rpm",
        "theta_A_deg",
        "theta_B_deg",
        "theta_C_deg",
        "theta_D_deg",
    ]
    col = names.index("baseline_position_error_mm")
    np.testing.assert_allclose(table[:, col], result.errors["baseline"].position_mm)
