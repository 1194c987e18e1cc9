"""SimRig: one twin behind the real Maestro driver and an in-process mocap source."""

from __future__ import annotations

import time

import numpy as np
import pytest

from hsa_cli.clock import FastClock, RealClock
from hsa_cli.hardware.servos import open_servos
from hsa_cli.mocap import MocapSource
from hsa_cli.model import load_rig
from hsa_cli.rotations import matrix_from_quat_tuple as matrix_from_quat
from hsa_cli.sim.config import load_sim_config
from hsa_cli.sim.rig import SimRig


@pytest.fixture()
def rig():
    return load_rig()


@pytest.fixture()
def sim(rig):
    s = SimRig(rig, load_sim_config(), FastClock())
    yield s
    s.close()


def _T(pose):
    T = np.eye(4)
    T[:3, :3] = matrix_from_quat(pose.quat_xyzw)
    T[:3, 3] = np.array(pose.position_m) * 1000.0
    return T


def test_real_driver_moves_the_twin(rig, sim):
    servos = open_servos(sim.port_url, rig, sim.clock)
    servos.move([120.0, 0.0, 60.0, 0.0])
    servos.wait_until_still()
    sim.clock.sleep(1.0)  # the shaft slews after the Maestro output
    theta = [sim.true_shaft_angle_deg(s.channel) for s in rig.servos]
    # close to the command, but not equal: the true pulse->angle map is not the nominal one
    assert theta == pytest.approx([120.0, 0.0, 60.0, 0.0], abs=8.0)
    assert theta[0] != pytest.approx(120.0, abs=1e-3)
    truth = sim.ground_truth()
    assert truth["lengths_mm"][0] > truth["lengths_mm"][2] > truth["lengths_mm"][1] - 10
    servos.close()


def test_mocap_source_protocol_and_timing(rig, sim):
    assert isinstance(sim.mocap, MocapSource)
    assert sim.mocap.body_names() == [rig.base_body, rig.platform_body]
    t_start = sim.clock.now()
    frames = sim.mocap.poll(timeout_s=1.0)  # advances the fast clock to the first frame
    assert frames and sim.clock.now() - t_start < 0.02
    f = frames[0]
    assert set(f.bodies) == {rig.base_body, rig.platform_body}
    assert f.host_time_s == pytest.approx(sim.t0_s + f.motive_time_s + sim.config.mocap_latency_s)
    # polling for a second of sim time yields ~120 frames with increasing numbers
    got = []
    end = sim.clock.now() + 1.0
    while sim.clock.now() < end:
        got += sim.mocap.poll(0.5)
    numbers = [g.frame_number for g in got]
    assert numbers == sorted(numbers) and 110 <= len(got) <= 121
    assert sim.mocap.poll(0.0) == []  # nothing new without time passing
    assert sim.mocap.stats.frames == len(frames) + len(got)


def test_observed_pose_follows_the_twin(rig, sim):
    servos = open_servos(sim.port_url, rig, sim.clock)
    servos.move([180.0, 30.0, 0.0, 90.0])
    servos.wait_until_still()
    sim.clock.sleep(3.0)
    frames = [
        f
        for f in sim.mocap.poll(0.5)[-60:]  # the settled end of the queue
        if all(b.tracking_valid for b in f.bodies.values())
    ]
    T = [np.linalg.inv(_T(f.bodies["base"])) @ _T(f.bodies["platform"]) for f in frames]
    pos = np.mean([t[:3, 3] for t in T], axis=0)
    truth = sim.ground_truth()
    np.testing.assert_allclose(pos, truth["position_mm"], atol=0.3)  # noise ~0.15 mm
    servos.close()


def test_poll_timeout_on_fast_clock(rig):
    cfg = load_sim_config().replace(mocap_rate_hz=1.0)
    with SimRig(rig, cfg, FastClock()) as sim:
        sim.mocap.poll(0.0)  # frame 0 at the start (after its latency)
        sim.mocap.poll(0.1)
        t = sim.clock.now()
        assert sim.mocap.poll(0.2) == []  # next frame is ~1 s away
        assert sim.clock.now() == pytest.approx(t + 0.2)


def test_determinism_same_seed_same_frames(rig):
    def run(seed):
        with SimRig(rig, load_sim_config().replace(seed=seed), FastClock()) as sim:
            servos = open_servos(sim.port_url, rig, sim.clock)
            servos.move([90.0, 90.0, 0.0, 30.0])
            out = []
            end = sim.clock.now() + 2.0
            while sim.clock.now() < end:
                out += sim.mocap.poll(0.25)
            servos.close()
            return [(f.frame_number, f.bodies["platform"].position_m) for f in out]

    a, b, c = run(3), run(3), run(4)
    assert a == b
    assert a != c


def test_stats_count_drops_and_occlusions(rig):
    cfg = load_sim_config().replace(frame_drop_rate=0.05, untracked_fraction=0.05)
    with SimRig(rig, cfg, FastClock()) as sim:
        frames = []
        end = sim.clock.now() + 30.0
        while sim.clock.now() < end:
            frames += sim.mocap.poll(1.0)
        st = sim.mocap.stats
        numbers = [f.frame_number for f in frames]
        gaps = sum(b - a - 1 for a, b in zip(numbers, numbers[1:], strict=False))
        assert st.dropped_frames >= gaps > 0
        assert st.dropped_frames / (st.dropped_frames + len(frames)) == pytest.approx(
            0.05, abs=0.015
        )
        untracked = sum(not b.tracking_valid for f in frames for b in f.bodies.values())
        assert st.untracked_samples == untracked


def test_real_time_keeps_to_the_wall_clock(rig):
    cfg = load_sim_config()
    with SimRig(rig, cfg, RealClock()) as sim:
        wall0 = time.monotonic()
        sim0 = sim.sim_time_s
        frames = []
        while time.monotonic() - wall0 < 0.6:
            frames += sim.mocap.poll(0.1)
        wall = time.monotonic() - wall0
        ratio = (sim.sim_time_s - sim0) / wall
        assert 0.5 < ratio < 1.5, ratio  # loose: a shared machine
        assert frames
        # host times are on the wall clock (epoch seconds)
        assert abs(frames[-1].host_time_s - time.time()) < 0.5


def test_real_time_driver_round_trip(rig):
    with SimRig(rig, load_sim_config(), RealClock()) as sim:
        servos = open_servos(sim.port_url, rig, sim.clock)
        servos.move([30.0, 0.0, 0.0, 0.0])
        deadline = time.monotonic() + 3.0
        while sim.true_shaft_angle_deg(rig.servo("A").channel) < 25.0:
            assert time.monotonic() < deadline, "servo never moved in real time"
            time.sleep(0.02)
        servos.close()


def test_motive_frames_need_the_offsets(rig):
    with SimRig(rig, load_sim_config(), FastClock(), frames="motive") as sim:
        off = sim.rigid_body_offsets()
        assert np.linalg.norm(off["base_offset"]["position_mm"]) > 1.0
        assert off["base_offset"]["quat_xyzw"] != [0.0, 0.0, 0.0, 1.0]


def test_motive_frames_with_rig_offsets_observe_the_true_lengths(rig):
    """Through rig.toml-style offsets and the kinematics module's observed quantities,
    Motive-placed bodies give the twin's true lengths (DESIGN.md's definition)."""
    import dataclasses

    from hsa_cli.kinematics import observed_from_poses
    from hsa_cli.model import Offset

    with SimRig(rig, load_sim_config(), FastClock(), frames="motive") as sim:
        off = sim.rigid_body_offsets()
        rig_off = dataclasses.replace(
            rig,
            **{
                k: Offset(np.array(v["position_mm"]), np.array(v["quat_xyzw"]))
                for k, v in off.items()
            },
        )
        servos = open_servos(sim.port_url, rig_off, sim.clock)
        servos.move([150.0, 60.0, 0.0, 30.0])
        servos.wait_until_still()
        sim.clock.sleep(4.0)
        frames = [
            f
            for f in sim.mocap.poll(0.2)[-100:]
            if all(b.tracking_valid for b in f.bodies.values())
        ]
        base = [f.bodies[rig.base_body] for f in frames]
        plat = [f.bodies[rig.platform_body] for f in frames]
        obs = observed_from_poses(
            np.array([b.position_m for b in base]) * 1000.0,
            np.array([b.quat_xyzw for b in base]),
            np.array([p.position_m for p in plat]) * 1000.0,
            np.array([p.quat_xyzw for p in plat]),
            rig.d_mm,
            rig_off.base_offset,
            rig_off.platform_offset,
        )
        truth = sim.ground_truth()["lengths_mm"]
        np.testing.assert_allclose(obs.lengths_mm.mean(axis=0), truth, atol=0.1)
        # without the offsets the same frames are far off
        wrong = observed_from_poses(
            np.array([b.position_m for b in base]) * 1000.0,
            np.array([b.quat_xyzw for b in base]),
            np.array([p.position_m for p in plat]) * 1000.0,
            np.array([p.quat_xyzw for p in plat]),
            rig.d_mm,
        )
        assert np.max(np.abs(wrong.lengths_mm.mean(axis=0) - truth)) > 2.0
        servos.close()


@pytest.mark.parametrize("frames", ["model", "motive"])
def test_coasting_frames_match_the_tick_by_tick_path(rig, frames, monkeypatch):
    """The rig's coasting fast path (closed-form creep, interpolated poses) against the
    per-tick reference path (Twin.coasting False): the same frames, flags and noise, with
    platform positions within the reference's re-solve lag (0.01 mm of free length)."""
    from hsa_cli.sim.twin import Twin

    def run(coasting):
        monkeypatch.setattr(Twin, "coasting", coasting)
        cfg = load_sim_config().replace(frame_drop_rate=0.02, untracked_fraction=0.02)
        with SimRig(rig, cfg, FastClock(), frames=frames) as sim:
            servos = open_servos(sim.port_url, rig, sim.clock)
            out = []
            for target in ([90.0, 0.0, 0.0, 0.0], [90.0, 30.0, 0.0, 0.0], [0.0, 180.0, 60.0, 30.0]):
                servos.move(target)
                servos.wait_until_still()
                end = sim.clock.now() + 2.0
                while sim.clock.now() < end:
                    sim.clock.sleep(0.25)
                    out += sim.mocap.poll(0.0)
            servos.close()
            return out, sim.twin.coast_segments, sim.ground_truth()

    fast, n_fast, truth_fast = run(True)
    ref, n_ref, truth_ref = run(False)
    assert n_fast >= 3 and n_ref == 0
    assert [f.frame_number for f in fast] == [f.frame_number for f in ref]
    assert [f.host_time_s for f in fast] == [f.host_time_s for f in ref]
    dp = 0.0
    for a, b in zip(fast, ref, strict=True):
        assert a.bodies["base"] == b.bodies["base"]  # base noise: the same random block
        pa, pb = a.bodies["platform"], b.bodies["platform"]
        assert pa.tracking_valid == pb.tracking_valid
        dp = max(dp, float(np.max(np.abs(np.subtract(pa.position_m, pb.position_m)))))
        np.testing.assert_allclose(pa.quat_xyzw, pb.quat_xyzw, atol=1e-4)
    assert dp * 1000.0 < 0.03, dp
    np.testing.assert_allclose(
        truth_fast["free_lengths_mm"], truth_ref["free_lengths_mm"], atol=1e-9
    )
    np.testing.assert_allclose(truth_fast["position_mm"], truth_ref["position_mm"], atol=0.03)
