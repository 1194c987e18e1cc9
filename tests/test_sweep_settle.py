"""The predictive settle in the sweep runner (SettleSettings.method "model", issue 15):
against the tick-by-tick twin, its fallback to waiting, "wait" unchanged, the summaries
(schema, both poses), resume and gather_states' pose_source."""

from __future__ import annotations

import copy
import dataclasses
import json
import math
from importlib import resources

import jsonschema
import numpy as np
import pytest

from hsa_cli.backends import open_rig
from hsa_cli.clock import FastClock
from hsa_cli.mocap import BodyPose, MocapFrame
from hsa_cli.model import load_rig
from hsa_cli.recording import RecordingWriter, read_recording
from hsa_cli.rotations import rotvec_relative
from hsa_cli.settle_model import CreepEstimator
from hsa_cli.sweep import (
    RunnerSettings,
    SettleSettings,
    SweepProgress,
    SweepRunner,
    completed_states,
    creep_from_states,
    grid_from_range,
    plan_sweep,
)
from hsa_cli.sweep_data import gather_states
from hsa_cli.sweep_recording import resume_piece, state_summary
from tests.test_sweep import FakeServos, FakeWriter

GRID90 = grid_from_range(0, 180, 90)  # 81 states


def _schema():
    text = (
        resources.files("hsa_cli.recording")
        .joinpath("schemas/hsa.SweepState.json")
        .read_text(encoding="utf-8")
    )
    return json.loads(text)


class _Truth(SweepProgress):
    """After each state: the platform's settled world pose, from a copy of the twin run on
    (tick by tick, the state's pulses) until its creep is over, and the summary."""

    def __init__(self, sim) -> None:
        self.sim = sim
        self.rows: list[tuple[dict, tuple]] = []

    def state_done(self, k, summary):
        twin = copy.deepcopy(self.sim.twin)
        dt = 1.0 / self.sim.config.tick_hz
        pulses = list(self.sim._pulses)
        for _ in range(int(4.0 / dt)):  # 13 time constants
            twin.step(dt, pulses)
        self.rows.append((summary, self.sim.mocap_model._platform_world(*twin.pose_in_base())))


class _Rows(SweepProgress):
    """The summaries, without the truth."""

    def __init__(self) -> None:
        self.rows: list[tuple[dict, tuple | None]] = []

    def state_done(self, k, summary):
        self.rows.append((summary, None))


def _errors(summary, truth, pose="platform"):
    """(position mm, rotation deg) of a summary's platform pose from the truth."""
    d = summary[pose] if pose == "platform" else summary["window_mean"]["platform"]
    pos = np.asarray(d["position_m"])
    e_pos = float(np.linalg.norm(pos - np.asarray(truth[0])) * 1000.0)
    e_rot = float(np.degrees(np.linalg.norm(rotvec_relative(truth[1], np.array([d["quat_xyzw"]])))))
    return e_pos, e_rot


def _twin_sweep(tmp_path, method, grid=GRID90, seed=2, tick_by_tick=True):
    """A sweep of ``grid`` at full speed on the default twin (creep tau 0.3 s, 0.15 mm
    noise, 120 Hz), tick by tick (no coasting) and with the true settled pose of every
    state, or (``tick_by_tick`` False) coasting and without, to an MCAP file."""
    rig = load_rig()
    handle = open_rig(rig_flag="sim", rig=rig, seed=seed)
    handle.sim.twin.coasting = not tick_by_tick
    truth = _Truth(handle.sim) if tick_by_tick else _Rows()
    plan = plan_sweep(grid, "gray")
    path = tmp_path / f"{method}.mcap"
    try:
        with RecordingWriter(
            path,
            rig=rig,
            simulated=True,
            clock=handle.clock,
            metadata={"sweep_grid": plan.grid.describe()},
        ) as w:
            runner = SweepRunner(
                plan,
                servos=handle.servos,
                mocap=handle.mocap,
                writer=w,
                clock=handle.clock,
                summarize=state_summary,
                base_body=rig.base_body,
                platform_body=rig.platform_body,
                settle=SettleSettings(method=method),
                settings=RunnerSettings(log_frames="window"),
                progress=truth,
            )
            result = runner.run()
    finally:
        handle.close()
    return result, truth.rows, path, runner


def test_model_estimates_are_within_the_thresholds_of_the_twins_settled_pose(tmp_path):
    result, rows, path, runner = _twin_sweep(tmp_path, "model")
    assert result.complete and result.count("settled") == 81
    methods = [s["settle_method"] for s, _ in rows]
    # the first states teach the rig's time constant (waited for), then the model decides
    assert methods[:3] == ["fallback"] * 3 and methods.count("model") >= 70
    assert "learning the rig's creep time constant (1 of 3" in rows[0][0]["settle_model"]["reason"]
    assert runner.creep.tau_s == pytest.approx(0.3, rel=0.1)  # the twin's creep_time_constant_s
    model = [(s, t) for s, t in rows if s["settle_method"] == "model"]
    tol_mm, tol_deg = SettleSettings().model_tolerance()
    assert (tol_mm, tol_deg) == (0.25, 0.25)  # rate thresholds x record window
    err = np.array([_errors(s, t) for s, t in model])
    mean_err = np.array([_errors(s, t, "mean") for s, t in model])
    # the estimate of the settled pose: within the thresholds (accepted at 2 sd: ~95 %)
    assert np.mean(err[:, 0] <= tol_mm) >= 0.9 and np.all(err[:, 0] <= 1.5 * tol_mm)
    assert np.mean(err[:, 1] <= tol_deg) >= 0.9 and np.all(err[:, 1] <= 1.5 * tol_deg)
    # ... honest about it: within 3 sd of its own uncertainty
    sd = np.array([s["settle_model"]["position_sd_mm"] for s, _ in model])
    assert np.mean(err[:, 0] <= 2 * sd) >= 0.9 and np.all(err[:, 0] <= 3 * sd)
    # and the plain mean of the same window, still creeping, is far worse
    assert np.median(mean_err[:, 0]) > 5 * np.median(err[:, 0])
    for s, _ in model:
        m = s["settle_model"]
        assert m["reason"] == "" and 2 * m["position_sd_mm"] <= m["tolerance_mm"]
        # the fit window: from the shaft's arrival (at least 0.15 s after "still"), at
        # least 0.3 s and at most 1 s long
        assert s["t_settled_s"] - s["t_still_s"] >= 0.15 - 1e-6
        assert 0.3 - 0.01 <= s["t_end_s"] - s["t_settled_s"] <= 1.0 + 1e-6
    # every summary matches the schema; the file holds the window frames
    schema = _schema()
    for s in read_recording(path).sweep_states:
        jsonschema.validate(s, schema)


def test_wait_is_todays_behaviour_and_the_model_is_faster(tmp_path):
    wait, rows_w, _, runner_w = _twin_sweep(tmp_path, "wait", tick_by_tick=False)
    model, _rows_m, _, _ = _twin_sweep(tmp_path, "model", tick_by_tick=False)
    assert wait.complete and model.complete
    for s, _t in rows_w:
        assert s["settle_method"] == "wait" and s["settle_model"] is None
        assert s["platform"] == s["window_mean"]["platform"]  # the estimate is the mean
        assert s["t_end_s"] - s["t_settled_s"] == pytest.approx(0.5, abs=0.01)
    assert len(runner_w.creep.taus) == 0  # nothing fitted when waiting
    rig_w = wait.t_end_s - wait.t_start_s
    rig_m = model.t_end_s - model.t_start_s
    assert rig_m < 0.5 * rig_w


class DriftMocap:
    """120 Hz frames of a platform whose x follows the servos with a first-order lag
    (tau 0.3 s, 0.15 mm noise); at the target ``drift_theta`` something else too, for the
    first 1.2 s after the move (not a first-order decay, but it ends): ``drift`` "ramp"
    a steady 4 mm/s, "ring" a 4 Hz oscillation of 0.6 mm."""

    def __init__(self, clock, servos, tau_s=0.3, seed=0):
        self.clock, self.servos, self.tau_s = clock, servos, tau_s
        self.dt = 1 / 120
        self.t_last = clock.now()
        self.x_mm = 0.0
        self.n = 0
        self.rng = np.random.default_rng(seed)
        self.drift_theta = None
        self.drift = "ramp"

    def _frame(self, t):
        theta = self.servos.positions_deg()
        x_eq = 0.05 * theta.sum()
        self.x_mm = x_eq + (self.x_mm - x_eq) * math.exp(-self.dt / self.tau_s)
        x = self.x_mm
        if self.drift_theta is not None and np.allclose(self.servos.target, self.drift_theta):
            u = min(max(t - self.servos.t1, 0.0), 1.2)
            if self.drift == "ramp":
                x += 4.0 * u
            elif u < 1.2:
                x += 0.6 * math.sin(2 * math.pi * 4.0 * u)
        x += self.rng.normal(0, 0.15)
        self.n += 1
        pos = {"base": (0.0, 0.0, 0.0), "platform": (x / 1000.0, 0.0, 0.12)}
        return MocapFrame(
            self.n,
            t,
            t,
            {k: BodyPose(k, 1, p, (0.0, 0.0, 0.0, 1.0), True) for k, p in pos.items()},
        )

    def poll(self, timeout_s=0.0):
        nxt = self.t_last + self.dt
        if nxt > self.clock.now():
            if nxt > self.clock.now() + timeout_s:
                self.clock.sleep(timeout_s)
                return []
            self.clock.advance_to(nxt)
        frames = []
        while self.t_last + self.dt <= self.clock.now() + 1e-12:
            self.t_last += self.dt
            frames.append(self._frame(self.t_last))
        return frames


def _fake_run(plan, settle, *, drift_theta=None, drift="ramp", **kw):
    clock = FastClock()
    servos = FakeServos(clock)
    mocap = DriftMocap(clock, servos)
    mocap.drift_theta, mocap.drift = drift_theta, drift
    writer = FakeWriter()
    runner = SweepRunner(
        plan,
        servos=servos,
        mocap=mocap,
        writer=writer,
        clock=clock,
        summarize=state_summary,
        base_body="base",
        platform_body="platform",
        settle=settle,
        **kw,
    )
    return runner.run(), writer, runner


SMALL = grid_from_range(0, 60, 30)  # 81 states


@pytest.mark.parametrize(
    ("drift", "why"),
    [
        ("ramp", ("far from the rig's",)),
        ("ring", ("not a first-order decay", "far from the rig's")),
    ],
)
def test_a_decay_that_is_not_first_order_falls_back_to_waiting(drift, why):
    plan = plan_sweep(SMALL, "gray")
    k_drift = 20
    creep = CreepEstimator(min_states=3)
    fitted = []  # states in the rig's tau estimate after each state

    class Count(SweepProgress):
        def state_done(self, k, summary):
            fitted.append(len(creep.profiles))

    result, writer, _ = _fake_run(
        plan,
        SettleSettings(),
        drift_theta=plan.theta_deg[k_drift],
        drift=drift,
        creep=creep,
        progress=Count(),
    )
    assert result.complete and result.count("settled") == 81
    assert fitted[k_drift] == fitted[k_drift - 1]  # a decay that did not fit teaches nothing
    s = writer.states[k_drift]
    assert s["settle_method"] == "fallback" and s["status"] == "settled"
    assert any(w in s["settle_model"]["reason"] for w in why), s["settle_model"]
    # waited until the drift criterion held (for the ramp: after it ended, 1.2 s on)
    assert s["t_end_s"] - s["t_settled_s"] == pytest.approx(0.5, abs=0.01)  # record window
    assert s["t_settled_s"] - s["t_still_s"] > (1.2 if drift == "ramp" else 0.5)
    # its pose is the plain mean of the wait's record window, not an extrapolation
    assert s["platform"] == s["window_mean"]["platform"]
    others = [x["settle_method"] for i, x in enumerate(writer.states) if i not in (k_drift,)]
    assert others[:3] == ["fallback"] * 3 and others[3:].count("model") >= len(others) - 6


def test_step_offset_and_a_shared_creep_estimate_across_runs():
    plan = plan_sweep(SMALL, "gray")
    first, w1, r1 = _fake_run(plan_sweep(SMALL, "gray", plan.indices[40:]), SettleSettings())
    assert [s["step"] for s in w1.states] == list(range(40))
    # a later stage on the same rig: numbered on, and the time constant already known
    second, w2, _ = _fake_run(
        plan_sweep(SMALL, "gray", plan.indices[:40]),
        SettleSettings(),
        step_offset=40,
        creep=r1.creep,
    )
    assert [s["step"] for s in w2.states] == list(range(40, 81))
    assert w2.states[0]["settle_method"] == "model"
    assert first.complete and second.complete


def test_the_summary_keeps_both_poses_and_the_schema_holds(tmp_path):
    plan = plan_sweep(SMALL, "gray")
    _, writer, _ = _fake_run(plan, SettleSettings())
    schema = _schema()
    for s in writer.states:
        jsonschema.validate(json.loads(json.dumps(s)), schema)
    m = [s for s in writer.states if s["settle_method"] == "model"]
    assert m
    z = []
    for s in m:
        est, mean = s["platform"], s["window_mean"]["platform"]
        assert est["position_m"] != mean["position_m"]  # the estimate, not the mean
        assert est["valid_fraction"] == mean["valid_fraction"]
        assert s["base"] == s["window_mean"]["base"]
        # the estimate is the settled x (0.05 mm per deg of the angle sum)
        x_true_mm = 0.05 * sum(s["theta_deg"])
        z.append((est["position_m"][0] * 1000 - x_true_mm) / s["settle_model"]["position_sd_mm"])
    z = np.abs(z)  # errors in units of the estimate's own sd: a calibrated uncertainty
    assert np.mean(z <= 2) >= 0.9 and np.all(z <= 4) and 0.5 < np.sqrt(np.mean(z**2)) < 1.5


def _model_sweep_file(tmp_path, name, plan, rig, handle, progress=None):
    path = tmp_path / name
    with RecordingWriter(
        path,
        rig=rig,
        simulated=True,
        clock=handle.clock,
        metadata={"sweep_grid": plan.grid.describe()},
    ) as w:
        result = SweepRunner(
            plan,
            servos=handle.servos,
            mocap=handle.mocap,
            writer=w,
            clock=handle.clock,
            summarize=state_summary,
            base_body=rig.base_body,
            platform_body=rig.platform_body,
            settings=RunnerSettings(log_frames="none"),
            progress=progress,
        ).run()
    return path, result


def test_resume_a_model_sweep_and_fit_data_from_estimate_or_mean(tmp_path):
    rig = load_rig()
    handle = open_rig(rig_flag="sim", rig=rig, seed=5)

    class CtrlC(SweepProgress):
        def state_started(self, k, index, theta, attempt):
            if k == 30:
                raise KeyboardInterrupt

    try:
        a, first = _model_sweep_file(
            tmp_path, "a.mcap", plan_sweep(GRID90, "gray"), rig, handle, CtrlC()
        )
        assert first.interrupted and len(first.summaries) == 30
        done = completed_states([resume_piece(read_recording(a))], GRID90)
        assert len(done) == 30
        rest = plan_sweep(GRID90, "gray", done)
        b, second = _model_sweep_file(tmp_path, "b.mcap", rest, rig, handle)
    finally:
        handle.close()
    assert second.complete and rest.skipped == 30
    # the time constant of the first piece, for a resumed run to start from
    creep = creep_from_states(done.values())
    assert creep.known and creep.tau_s == pytest.approx(0.3, rel=0.1)
    assert not creep_from_states([{"settle_method": "wait", "settle_model": None}]).known
    assert not creep_from_states(
        [{"settle_method": "model", "settle_model": {"tau_free_s": "x"}}]
    ).profiles
    est = gather_states([a, b], None, False, 0.5)
    mean = gather_states([a, b], None, False, 0.5, pose_source="mean")
    assert est.counts.used == mean.counts.used == 81
    assert np.array_equal(est.index, mean.index)
    # where the model decided, the fit data differ by the creep the window still had
    d = np.linalg.norm(est.position_mm - mean.position_mm, axis=1)
    states = {s["index"]: s for p in (a, b) for s in read_recording(p).sweep_states}
    is_model = np.array([states[i]["settle_method"] == "model" for i in est.index])
    assert is_model.sum() > 60
    assert np.all(d[~is_model] < 1e-9) and np.median(d[is_model]) > 0.3
    with pytest.raises(Exception, match="--state-pose 'median': expected one of estimate, mean"):
        gather_states([a, b], None, False, 0.5, pose_source="median")


def test_mean_pose_source_reads_summaries_without_a_window_mean(tmp_path):
    """Recordings from before issue 15 have only the body fields (the window mean)."""
    rig = load_rig()
    handle = open_rig(rig_flag="sim", rig=rig, seed=6)
    try:
        path = tmp_path / "old.mcap"
        grid = grid_from_range(0, 180, 180)
        plan = plan_sweep(grid, "gray")

        def old_summary(*a, **k):
            s = state_summary(*a, **k)
            for key in ("window_mean", "settle_method", "settle_model"):
                s.pop(key)
            return s

        with RecordingWriter(
            path,
            rig=rig,
            simulated=True,
            clock=handle.clock,
            metadata={"sweep_grid": grid.describe()},
        ) as w:
            SweepRunner(
                plan,
                servos=handle.servos,
                mocap=handle.mocap,
                writer=w,
                clock=handle.clock,
                summarize=old_summary,
                base_body=rig.base_body,
                platform_body=rig.platform_body,
                settle=dataclasses.replace(SettleSettings(), method="wait"),
                settings=RunnerSettings(log_frames="none"),
            ).run()
    finally:
        handle.close()
    est = gather_states([path], None, False, 0.5)
    mean = gather_states([path], None, False, 0.5, pose_source="mean")
    assert est.counts.used == 16 and np.array_equal(est.position_mm, mean.position_mm)


def test_creep_estimator_default_follows_the_settings():
    r = SweepRunner(
        plan_sweep(SMALL, "gray"),
        servos=None,  # type: ignore[arg-type]
        mocap=None,  # type: ignore[arg-type]
        writer=FakeWriter(),
        clock=FastClock(),
        summarize=state_summary,
        base_body="base",
        platform_body="platform",
        settle=SettleSettings(model_learn_states=5),
    )
    assert isinstance(r.creep, CreepEstimator) and r.creep.min_states == 5
