"""The twin's effects beyond the paper (issue 12): handedness and yaw from tau, rigid ends,
the bowed length law; and a physical range for every sim.toml number."""

from __future__ import annotations

import math
import tomllib

import numpy as np
import pytest

from hsa_cli import kinematics as k
from hsa_cli.errors import ConfigError
from hsa_cli.model import read_toml
from hsa_cli.sim.config import SimConfig, load_sim_config
from hsa_cli.sim.twin import Twin, pose_from_configuration, solve_equilibrium


def _exact_pose_mm(twin: Twin):
    """Pose of the exact equilibrium of the twin's current free lengths, rigid ends and all
    (full-precision Newton, nothing reused)."""
    F = tuple(twin.free_mm)
    psi, com = twin._twist(F)
    q = solve_equilibrium(
        twin._middle(F), twin.stiffness_n_per_mm().tolist(), twin.geometry, com_mm=com
    )
    return pose_from_configuration(*q, psi, twin.cfg.rigid_end_mm)


REALISTIC = dict(twist_deg_per_mm=1.1, rigid_end_mm=8.0, length_bow_mm=1.0)


@pytest.fixture(scope="module")
def cfg() -> SimConfig:
    return load_sim_config()


def settle(twin: Twin, theta_deg) -> None:
    twin.settle_to_pulses([twin.true_pulse_from_theta(j, t) for j, t in enumerate(theta_deg)])


def yaw_of(twin: Twin) -> float:
    return float(k.yaw_from_rotation(twin.platform_transform()[:3, :3])[0])


# -- yaw from tau ---------------------------------------------------------------------------


def test_yaw_is_proportional_to_tau(cfg):
    twin = Twin(cfg.replace(twist_deg_per_mm=1.1))
    rng = np.random.default_rng(0)
    theta = rng.uniform(0, 180, (60, 4))
    theta[:4] = [[180, 0, 180, 0], [0, 180, 0, 180], [90, 90, 90, 90], [0, 90, 180, 90]]
    psi = []
    for th in theta:
        settle(twin, th)
        psi.append(yaw_of(twin))
        assert psi[-1] == pytest.approx(twin.configuration[3], abs=1e-12)  # swing-twist
    psi = np.degrees(psi)
    tau = k.twist_sum_deg(np.array([twin.theta_deg]) * 0 + theta)  # true angles ~ commanded
    g, psi0 = np.polyfit(tau, psi, 1)
    resid = psi - (g * tau + psi0)
    # psi ~ 1.1 deg/mm * 0.124 mm/deg * tau = 0.136 deg per deg of tau (units vary 3 %)
    assert g == pytest.approx(1.1 * 0.124, rel=0.06)
    assert np.std(resid) < 0.05 * np.std(psi)
    assert abs(psi[0]) > 40 and psi[0] * psi[1] < 0  # +-50 deg at the twist extremes
    assert abs(psi[2]) < 3 and abs(psi[3]) < 3  # the composite's kind of states: tau = 0
    # the default twin's twist is the old, small one
    small = Twin(cfg)
    settle(small, [180, 0, 180, 0])
    assert 0.5 < math.degrees(yaw_of(small)) < 5


def test_handedness_sets_the_sense_of_the_yaw(cfg):
    a = Twin(cfg.replace(twist_deg_per_mm=1.0))
    b = Twin(cfg.replace(twist_deg_per_mm=1.0, handedness=(-1.0, 1.0, -1.0, 1.0)))
    for t in (a, b):
        settle(t, [160, 20, 150, 30])
    assert yaw_of(a) > 0.5 and yaw_of(b) == pytest.approx(-yaw_of(a), rel=1e-9)
    same = Twin(cfg.replace(twist_deg_per_mm=1.0, handedness=(1.0, 1.0, 1.0, 1.0)))
    settle(same, [160, 20, 150, 30])  # not a real platform, but the law is the signed sum
    assert abs(yaw_of(same)) != pytest.approx(abs(yaw_of(a)), rel=1e-3)


def test_yawed_chords_are_the_observed_lengths(cfg):
    """The twin's observed lengths are the chords to the YAWED corners: the yaw-aware FK
    recovers its arc and pose from them; the paper's closed form does not."""
    twin = Twin(cfg.replace(twist_deg_per_mm=1.1))
    settle(twin, [170, 10, 160, 20])
    L = twin.true_lengths_mm()[None]
    psi = twin.configuration[3]
    kappa, phi, s = twin.arc_parameters()
    pe = k.pose_from_lengths_yaw(L, psi, twin.cfg.d_mm)
    T = twin.platform_transform()
    assert np.allclose(pe.position_mm[0], T[:3, 3], atol=1e-9)
    assert np.allclose(pe.rotation[0], T[:3, :3], atol=1e-12)
    assert pe.s_mm[0] == pytest.approx(s, abs=1e-9)
    assert np.linalg.norm(k.position_from_lengths(L, twin.cfg.d_mm)[0] - T[:3, 3]) > 1.0


# -- rigid ends ------------------------------------------------------------------------------


def test_rigid_ends_pose_and_chords(cfg):
    a = 8.0
    twin = Twin(cfg.replace(rigid_end_mm=a, twist_deg_per_mm=0.8))
    settle(twin, [20, 150, 170, 60])
    T = twin.platform_transform()
    R, t = T[:3, :3], T[:3, 3]
    kappa, phi, s = twin.arc_parameters()
    psi = twin.configuration[3]
    p_arc = k.position_from_arc(kappa, phi, s)[0]
    # position = a e_z + p_arc + a n
    assert np.allclose(t, p_arc + a * R[:, 2] + [0, 0, a], atol=1e-9)
    # the raised/lowered corners' chords are the arc's yawed chords
    obs = k.observed_from_relative(R[None], t[None], twin.cfg.d_mm, rigid_end_mm=a)
    chords = k.lengths_from_arc_yaw(kappa, phi, s, psi, twin.cfg.d_mm)
    assert np.allclose(obs.lengths_mm, chords, atol=1e-9)
    # ... and the corner-to-corner lengths (what the mocap sees) are longer
    assert np.all(twin.true_lengths_mm() > chords[0] + 2 * a - 0.5)
    # the yaw-aware FK with the rigid ends puts the platform back
    pe = k.pose_from_lengths_yaw(obs.lengths_mm, obs.yaw_rad, twin.cfg.d_mm, rigid_end_mm=a)
    assert np.allclose(pe.position_mm[0], t, atol=1e-9)
    # the springs of the middles: the equilibrium of F - 2a with the weight's lever r longer
    F = twin._middle(tuple(twin.free_mm))
    assert np.allclose(F, np.array(twin.free_mm) - 2 * a)
    psi2, com = twin._twist(tuple(twin.free_mm))
    q = solve_equilibrium(F, twin.stiffness_n_per_mm().tolist(), twin.geometry, com_mm=com)
    assert np.allclose(twin.configuration[:3], q, atol=1e-9)
    assert twin.com_mm[2] == pytest.approx(cfg.com_offset_mm[2])


def test_rigid_ends_leave_a_straight_weightless_platform_where_it_was(cfg):
    base = cfg.replace(
        mass_kg=0.0,
        rest_length_sd_mm=0.0,
        slope_rel_sd=0.0,
        offset_sd_mm=0.0,
        com_offset_mm=np.zeros(3),
    )
    plain, ends = Twin(base), Twin(base.replace(rigid_end_mm=10.0))
    for t in (plain, ends):
        settle(t, [90, 90, 90, 90])
    assert ends.platform_transform()[2, 3] == pytest.approx(
        plain.platform_transform()[2, 3], abs=1e-9
    )
    assert ends.arc_parameters()[2] == pytest.approx(plain.arc_parameters()[2] - 20.0, abs=1e-9)
    # bent, the rigid ends change where the platform goes (they do not bend)
    for t in (plain, ends):
        settle(t, [0, 90, 180, 90])
    assert (
        np.linalg.norm(ends.platform_transform()[:3, 3] - plain.platform_transform()[:3, 3]) > 0.2
    )


def test_pose_from_configuration_with_rigid_ends_is_the_formula():
    a_, b_, s, psi, r = 0.12, -0.2, 110.0, 0.3, 7.0
    pos0, q0 = pose_from_configuration(a_, b_, s, psi)
    pos, q = pose_from_configuration(a_, b_, s, psi, r)
    assert q == q0
    alpha = math.hypot(a_, b_)
    n = np.array([a_ / alpha * math.sin(alpha), b_ / alpha * math.sin(alpha), math.cos(alpha)])
    assert np.allclose(pos, np.array(pos0) + r * n + [0, 0, r], atol=1e-10)


# -- the bowed length law -----------------------------------------------------------------


def test_length_bow_is_a_mild_nonlinearity(cfg):
    lin, bow = Twin(cfg), Twin(cfg.replace(length_bow_mm=1.0))
    th = [0.0, 90.0, 180.0, 45.0]
    diff = np.subtract(bow._free_target(th), lin._free_target(th))
    assert np.allclose(diff, [0.0, 1.0, 0.0, 0.75], atol=1e-12)
    # the tick-by-tick path uses the same law: it settles where settle_to_pulses puts it
    pulses = [bow.true_pulse_from_theta(j, t) for j, t in enumerate((60, 120, 30, 150))]
    stepped = Twin(cfg.replace(length_bow_mm=1.0, hysteresis_mm=0.0))
    for _ in range(3000):
        stepped.step(1 / 120, pulses)
        if stepped._quiet:
            break
    assert stepped._quiet
    ref = Twin(cfg.replace(length_bow_mm=1.0, hysteresis_mm=0.0))
    ref.settle_to_pulses(pulses)
    assert np.allclose(stepped.free_mm, ref.free_mm, atol=1e-9)


def test_coasting_with_the_new_effects_matches_tick_by_tick(cfg):
    c = cfg.replace(**REALISTIC)
    fast, ref = Twin(c), Twin(c)
    ref.coasting = False
    for th in [(150, 20, 80, 0), (0, 180, 30, 120)]:
        pulses = [fast.true_pulse_from_theta(j, a) for j, a in enumerate(th)]
        for _ in range(300):
            fast.step(1 / 120, pulses)
            ref.step(1 / 120, pulses)
            np.testing.assert_allclose(fast.free_mm, ref.free_mm, rtol=0, atol=1e-9)
            np.testing.assert_allclose(
                fast.pose_in_base()[0], ref.pose_in_base()[0], rtol=0, atol=0.03
            )
            if fast._coast is not None and fast._coast.ok:
                np.testing.assert_allclose(
                    fast.pose_in_base()[0], _exact_pose_mm(fast)[0], rtol=0, atol=1e-6
                )
    assert fast.coast_segments >= 2
    for _ in range(3000):  # until both have settled: polished, the same state
        fast.step(1 / 120, pulses)
        ref.step(1 / 120, pulses)
        if fast._quiet and ref._quiet:
            break
    assert fast._quiet and ref._quiet
    np.testing.assert_allclose(fast.configuration, ref.configuration, rtol=0, atol=1e-10)


def test_defaults_are_the_old_twin(cfg):
    """The new keys default to the twin before them: same pose for the same state."""
    assert cfg.rigid_end_mm == 0.0 and cfg.length_bow_mm == 0.0
    assert cfg.handedness == (1.0, -1.0, 1.0, -1.0)
    twin = Twin(cfg)
    settle(twin, [30, 150, 100, 10])
    F = tuple(twin.free_mm)
    psi, com = twin._twist(F)
    r = twin._free_ref
    assert psi == math.radians(cfg.twist_deg_per_mm) * (
        (F[0] - r[0]) - (F[1] - r[1]) + (F[2] - r[2]) - (F[3] - r[3])
    )


# -- config: new keys and a physical range for every number ---------------------------------


def _text() -> str:
    return read_toml(None, "sim.toml")[1]


def _numeric_keys(data: dict, prefix: str = "") -> list[tuple[str, object]]:
    out = []
    for key, v in data.items():
        name = f"{prefix}{key}"
        if isinstance(v, dict):
            out += _numeric_keys(v, name + ".")
        elif (
            isinstance(v, int | float)
            and not isinstance(v, bool)
            or (isinstance(v, list) and v and all(isinstance(x, int | float) for x in v))
        ):
            out.append((name, v))
    return out


def _with(data: dict, key: str, value) -> dict:
    import copy

    d = copy.deepcopy(data)
    node = d
    *parents, leaf = key.split(".")
    for p in parents:
        node = node[p]
    node[leaf] = value
    return d


def test_every_number_has_a_physical_range():
    data = tomllib.loads(_text())
    keys = _numeric_keys(data)
    assert len(keys) >= 44  # every number in the file (the test sees new ones too)
    for key, v in keys:
        for bad in (1e12, -1e12, float("nan"), float("inf"), "12", True):
            value = [bad] * len(v) if isinstance(v, list) else bad
            if key == "seed" and isinstance(bad, float) and not math.isfinite(bad):
                value = bad
            with pytest.raises(ConfigError) as e:
                SimConfig.from_dict(_with(data, key, value), "configs/sim.toml")
            msg = str(e.value)
            assert msg.startswith(f"configs/sim.toml: key '{key}'") and "\n" not in msg, msg
            assert "expected" in msg, msg


def test_range_messages_name_file_key_value_range(tmp_path):
    bad = tmp_path / "sim.toml"
    cases = [
        (
            "rate_hz = 120.0",
            "rate_hz = 20000.0",
            "key 'mocap.rate_hz' = 20000.0, expected (0, 10000] Hz",
        ),
        ("tick_hz = 120.0", "tick_hz = 0.0", "key 'physics.tick_hz' = 0.0, expected (0, "),
        (
            "position_noise_mm = 0.15",
            "position_noise_mm = -0.1",
            "key 'mocap.position_noise_mm' = -0.1, expected [0, 50] mm",
        ),
        (
            "rigid_end_mm = 0.0",
            "rigid_end_mm = 31.0",
            "key 'hsa.rigid_end_mm' = 31.0, expected [0, 30] mm",
        ),
        ("rigid_end_mm = 0.0", "rigid_end_mm = nan", "key 'hsa.rigid_end_mm' = nan"),
        ("length_bow_mm = 0.0", "length_bow_mm = '1'", "key 'hsa.length_bow_mm' = '1'"),
        (
            'handedness = ["right", "left", "right", "left"]',
            'handedness = ["right", "left", "up", "left"]',
            "key 'geometry.handedness'",
        ),
        (
            'handedness = ["right", "left", "right", "left"]',
            'handedness = ["right"]',
            "key 'geometry.handedness'",
        ),
    ]
    for old, new, want in cases:
        text = _text()
        assert old in text, old
        bad.write_text(text.replace(old, new))
        with pytest.raises(
            ConfigError,
            match="^"
            + str(bad).replace("\\", "\\\\")
            + ": "
            + want.replace("(", r"\(").replace(")", r"\)").replace("[", r"\[").replace("]", r"\]"),
        ):
            load_sim_config(bad)
    # rigid ends may not eat the HSA
    bad.write_text(
        _text()
        .replace("rigid_end_mm = 0.0", "rigid_end_mm = 30.0")
        .replace("rest_length_mm = 122.0", "rest_length_mm = 100.0")
    )
    with pytest.raises(ConfigError, match="a quarter of hsa.rest_length_mm"):
        load_sim_config(bad)


def test_new_keys_are_optional_for_older_files(tmp_path):
    text = "\n".join(
        line
        for line in _text().splitlines()
        if not line.startswith(("handedness", "rigid_end_mm", "length_bow_mm"))
    )
    old = tmp_path / "sim.toml"
    old.write_text(text)
    c = load_sim_config(old)
    assert c.rigid_end_mm == 0.0 and c.length_bow_mm == 0.0
    assert c.handedness == (1.0, -1.0, 1.0, -1.0)


def test_shipped_and_builtin_sim_configs_are_identical():
    from ..conftest import REPO

    assert (REPO / "configs" / "sim.toml").read_text() == (
        REPO / "hsa_cli" / "data" / "sim.toml"
    ).read_text()


def test_sim_rig_ground_truth_reports_yaw_and_tau(cfg):
    from hsa_cli.clock import FastClock
    from hsa_cli.model import load_rig
    from hsa_cli.sim.rig import SimRig

    with SimRig(load_rig(), cfg.replace(twist_deg_per_mm=1.1), FastClock()) as sim:
        sim.twin.settle_to_pulses(
            [sim.twin.true_pulse_from_theta(j, t) for j, t in enumerate((170, 10, 160, 20))]
        )
        gt = sim.ground_truth()
    th = gt["theta_deg"]
    assert gt["tau_deg"] == pytest.approx(th[0] - th[1] + th[2] - th[3])
    R = k.matrix_from_quat(np.array(gt["quat_xyzw"]))
    assert gt["yaw_rad"] == pytest.approx(k.yaw_from_rotation(R)[0], abs=1e-12)
    assert math.degrees(gt["yaw_rad"]) > 30


def test_yaw_stretches_hsas_makes_the_springs_span_the_yawed_chords(cfg):
    """On: an HSA's spring length is (to first order) its chord to the yawed corner, so the
    observed chords are what the springs feel and a yaw pulls the platform down. Off (the
    older twin): the chords are longer than the springs by the yaw's lengthening."""
    on = Twin(cfg.replace(twist_deg_per_mm=1.1, yaw_stretches_hsas=True))
    off = Twin(cfg.replace(twist_deg_per_mm=1.1))
    for t in (on, off):
        settle(t, [180, 0, 180, 0])
        assert math.degrees(abs(t.configuration[3])) > 40
    assert np.max(np.abs(on.true_lengths_mm() - on.arc_lengths_mm())) < 0.1
    assert np.min(off.true_lengths_mm() - off.arc_lengths_mm()) > 2.0
    assert off.platform_transform()[2, 3] - on.platform_transform()[2, 3] > 2.0
    # no yaw, no difference
    for t in (on, off):
        settle(t, [90, 90, 90, 90])
    assert abs(on.platform_transform()[2, 3] - off.platform_transform()[2, 3]) < 0.5
