"""hsa_cli.sweep_plans: the plans' state sets and order, the D-optimal additions, the
adaptive plan's stages, stop rule and resume (pure: no rig)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hsa_cli import fitting
from hsa_cli.errors import InputError
from hsa_cli.sweep import Grid, grid_from_range, order_indices, travel_deg
from hsa_cli.sweep_plans import (
    PLANS,
    AdaptiveSettings,
    PlanRun,
    batches_in_order,
    coarse_indices,
    coarse_levels,
    coefficient_se,
    d_criterion,
    d_optimal_sequence,
    plan_indices,
    plan_prediction,
    predicted_holdout_rmse_mm,
    recorded_plan,
    sweep_plan_of,
    travel_order,
)

GRID = grid_from_range(0, 180, 30)


def test_coarse_levels_are_evenly_spaced_grid_digits_with_both_ends():
    assert coarse_levels(7, 4).tolist() == [0, 2, 4, 6]
    assert coarse_levels(7, 3).tolist() == [0, 3, 6]
    assert coarse_levels(5, 4).tolist() == [0, 1, 3, 4]
    assert coarse_levels(3, 4).tolist() == [0, 1, 2]  # fewer angles than levels: all


def test_full_plan_is_the_grid_in_the_given_order():
    for order in ("gray", "lex"):
        assert np.array_equal(plan_indices(GRID, "full", order), order_indices(GRID, order))


def test_quick_plan_is_the_4x4x4x4_subgrid_in_gray_order_one_servo_per_move():
    idx = plan_indices(GRID, "quick")
    assert len(idx) == 256 == len(set(idx.tolist()))
    theta = GRID.theta_from_index(idx)
    # the same state numbering as the full grid: each index names its angles there
    assert np.array_equal(GRID.index_from_theta(theta), idx)
    assert set(np.unique(theta).tolist()) == {0.0, 60.0, 120.0, 180.0}
    steps = np.abs(np.diff(theta, axis=0))
    assert np.all((steps > 0).sum(axis=1) == 1)  # every transition moves one servo
    assert np.all(steps.max(axis=1) == 60.0)  # by one coarse step
    assert theta[0].tolist() == [0, 0, 0, 0]
    # far less travel than the full grid (72,000 deg in Gray order)
    assert travel_deg(theta).sum() == pytest.approx(15_300)


@settings(max_examples=60, deadline=None)
@given(st.lists(st.integers(1, 9), min_size=4, max_size=4), st.integers(2, 5))
def test_coarse_plans_of_any_grid_are_gray_ordered_sub_grids(radices, levels):
    grid = Grid(tuple(np.arange(r) * 10.0 for r in radices))  # type: ignore[arg-type]
    idx = coarse_indices(grid, levels)
    sub = [coarse_levels(r, levels) for r in radices]
    assert len(idx) == int(np.prod([len(x) for x in sub])) == len(set(idx.tolist()))
    assert idx.min() >= 0 and idx.max() < grid.n_states
    theta = grid.theta_from_index(idx)
    for j in range(4):  # every servo visits exactly its coarse angles
        assert set(np.unique(theta[:, j]).tolist()) == set((sub[j] * 10.0).tolist())
    if len(idx) > 1:
        d = np.diff(grid.index_from_theta(theta))  # (the state numbering is the grid's)
        assert np.all(d != 0)
        moved = np.diff(theta, axis=0) != 0
        assert np.all(moved.sum(axis=1) == 1)  # one servo per move ...
        for j in range(4):  # ... by one coarse step (to the next coarse angle)
            level = np.searchsorted(sub[j] * 10.0, theta[:, j])
            assert np.all(np.abs(np.diff(level))[moved[:, j]] == 1)


def test_quick_plan_lex_order_is_the_same_set():
    gray, lex = plan_indices(GRID, "quick", "gray"), plan_indices(GRID, "quick", "lex")
    assert sorted(gray.tolist()) == lex.tolist()


def test_adaptive_first_stage_is_the_3x3x3x3_subgrid():
    idx = plan_indices(GRID, "adaptive")
    assert len(idx) == 81
    assert set(np.unique(GRID.theta_from_index(idx)).tolist()) == {0.0, 90.0, 180.0}
    assert np.array_equal(idx, coarse_indices(GRID, 3))


def test_unknown_plan_or_order_is_an_input_error():
    with pytest.raises(InputError, match=r"--plan 'fast': expected one of full, quick, adaptive"):
        plan_indices(GRID, "fast")
    with pytest.raises(InputError, match="--order 'zigzag'"):
        PlanRun(GRID, "quick", "zigzag")


def test_sweep_plan_of_leaves_out_completed_states_and_counts_them():
    idx = plan_indices(GRID, "quick")
    plan = sweep_plan_of(GRID, "gray", idx, {int(idx[0]): {}, int(idx[5]): {}, 1: {}})
    assert plan.n_states == 254 and plan.skipped == 2  # state 1 is not in the plan
    assert np.array_equal(plan.indices, np.delete(idx, [0, 5]))
    assert np.array_equal(plan.theta_deg, GRID.theta_from_index(plan.indices))


# ---------------------------------------------------------------------------------------
# Design criteria


def test_d_optimal_additions_are_deterministic_for_a_seed_and_beat_random_ones():
    coarse = coarse_indices(GRID, 3)
    a = d_optimal_sequence(GRID, coarse, 48, seed=3)
    b = d_optimal_sequence(GRID, coarse, 48, seed=3)
    assert np.array_equal(a, b)
    assert len(set(a.tolist())) == 48 and not set(a.tolist()) & set(coarse.tolist())
    base = d_criterion(GRID.theta_from_index(coarse))
    greedy = d_criterion(GRID.theta_from_index(np.r_[coarse, a]))
    assert greedy > base
    rest = np.setdiff1d(np.arange(GRID.n_states), coarse)
    rng = np.random.default_rng(0)
    for _ in range(20):
        r = rng.choice(rest, 48, replace=False)
        assert greedy > d_criterion(GRID.theta_from_index(np.r_[coarse, r]))
    # each greedy step is the best single addition (checked for the first one)
    gains = [d_criterion(GRID.theta_from_index(np.r_[coarse, c])) for c in rest]
    assert d_criterion(GRID.theta_from_index(np.r_[coarse, a[0]])) == pytest.approx(max(gains))


def test_d_optimal_seed_only_breaks_ties():
    coarse = coarse_indices(GRID, 3)
    a = d_optimal_sequence(GRID, coarse, 24, seed=0)
    b = d_optimal_sequence(GRID, coarse, 24, seed=1)
    # another seed may pick other (equally good) states, never a worse design
    da = d_criterion(GRID.theta_from_index(np.r_[coarse, a[:1]]))
    db = d_criterion(GRID.theta_from_index(np.r_[coarse, b[:1]]))
    assert da == pytest.approx(db)


def test_coefficient_se_is_the_least_squares_standard_error():
    theta = GRID.theta_from_index(plan_indices(GRID, "quick"))
    x = fitting.stacked_design(theta, "symmetric")
    want = 0.3 * np.sqrt(np.diag(np.linalg.inv(x.T @ x)))
    assert np.allclose(coefficient_se(theta, 0.3), want)
    # and it is what repeated noisy fits scatter by (Monte Carlo, 400 fits)
    rng = np.random.default_rng(1)
    beta = np.array([0.12, 0.01, -0.005, 120, 121, 122, 123])
    fits = []
    for _ in range(400):
        y = x @ beta + rng.normal(0, 0.3, len(x))
        fits.append(np.linalg.lstsq(x, y, rcond=None)[0])
    assert np.allclose(np.std(fits, axis=0), want, rtol=0.15)


def test_more_states_predict_smaller_coefficient_errors():
    se = {name: coefficient_se(GRID.theta_from_index(plan_indices(GRID, name))) for name in PLANS}
    assert np.all(se["full"] < se["quick"]) and np.all(se["quick"] < se["adaptive"])
    assert np.all(np.isnan(coefficient_se(np.zeros((3, 4)))))  # not identifiable


def test_travel_order_is_a_permutation_with_less_travel():
    rng = np.random.default_rng(2)
    theta = GRID.theta_from_index(rng.choice(GRID.n_states, 40, replace=False))
    start = np.zeros(4)
    order = travel_order(theta, start)
    assert sorted(order.tolist()) == list(range(40))
    assert travel_deg(theta[order], start).sum() < 0.7 * travel_deg(theta, start).sum()
    assert travel_order(np.zeros((0, 4))).tolist() == []


def test_predicted_holdout_error_of_a_linear_rig_is_the_noise_inflated_by_leverage():
    theta = GRID.theta_from_index(plan_indices(GRID, "quick"))
    x = fitting.stacked_design(theta, "symmetric")
    beta = np.array([0.12, 0.01, -0.005, 120, 121, 122, 123])
    rng = np.random.default_rng(4)
    y = (x @ beta + rng.normal(0, 0.2, len(x))).reshape(-1, 4)
    every = GRID.theta_from_index(np.arange(GRID.n_states))
    got = predicted_holdout_rmse_mm(theta, y, every)
    assert got == pytest.approx(0.2, rel=0.1)
    # ... and on data it was not fitted to, the fit errs by about that much
    xe = fitting.stacked_design(every, "symmetric")
    fit = np.linalg.lstsq(x, y.reshape(-1), rcond=None)[0]
    new = xe @ beta + rng.normal(0, 0.2, len(xe))
    assert np.sqrt(np.mean((xe @ fit - new) ** 2)) == pytest.approx(got, rel=0.1)
    assert math.isnan(predicted_holdout_rmse_mm(theta[:1], y[:1], every))


# ---------------------------------------------------------------------------------------
# A plan's run in stages


def _linear_observe(noise_mm: float, seed: int = 0, bend: float = 0.0):
    """An Observe for a rig whose lengths are linear in theta (plus ``bend`` times a
    wiggle the linear model cannot follow, zero at 0/90/180 deg) with Gaussian noise,
    the same for a state whenever it is observed (a state measured once)."""
    beta = np.array([0.12, 0.01, -0.005, 120, 121, 122, 123])
    noise = np.random.default_rng(seed).normal(0, noise_mm, (GRID.n_states, 4))

    def observe(summaries):
        theta = np.array([s["theta_deg"] for s in summaries], float)
        y = fitting.stacked_design(theta, "symmetric") @ beta
        y = y.reshape(-1, 4) + bend * np.sin(np.radians(theta) * 2.0)
        return theta, y + noise[GRID.index_from_theta(theta)]

    return observe


def _run(plan_run, done=None, fail_after=None):
    """Drive ``plan_run`` like hsa sweep does; every state settles. Returns the states run
    in order (stops early after ``fail_after`` states: an interrupted run)."""
    done = dict(done or {})
    ran = []
    stage = plan_run.next_stage(done)
    while stage is not None:
        for i, th in zip(stage.indices, stage.theta_deg, strict=True):
            if fail_after is not None and len(ran) == fail_after:
                return ran, done
            done[int(i)] = {"index": int(i), "theta_deg": th.tolist(), "status": "settled"}
            ran.append(int(i))
        stage = plan_run.next_stage(done)
    return ran, done


def test_full_and_quick_runs_are_one_stage():
    for name, n in (("full", 2401), ("quick", 256)):
        run = PlanRun(GRID, name)
        ran, _ = _run(run)
        assert len(ran) == n and run.finished and len(run.stages) == 1
        assert run.as_plan().n_states == n and run.describe()["states"] == n
    assert "indices" not in PlanRun(GRID, "full").describe()  # 2401 numbers: the name says it


def test_adaptive_grows_in_batches_until_the_prediction_stops_improving():
    settings = AdaptiveSettings(batch_states=20, max_states=81 + 10 * 20, min_gain=0.01)
    run = PlanRun(GRID, "adaptive", observe=_linear_observe(0.2), adaptive=settings)
    ran, _ = _run(run)
    coarse = coarse_indices(GRID, 3)
    assert ran[:81] == coarse.tolist()
    assert len(ran) == len(set(ran)) and (len(ran) - 81) % 20 == 0 and len(ran) > 81
    # the additions are the D-optimal sequence, each batch reordered for travel
    seq = d_optimal_sequence(GRID, coarse, len(ran) - 81)
    for b in range(0, len(ran) - 81, 20):
        assert sorted(ran[81 + b : 101 + b]) == sorted(seq[b : b + 20].tolist())
    preds = [s.predicted_rmse_mm for s in run.stages]
    assert all(math.isfinite(p) for p in preds)
    if len(ran) < settings.max_states:  # stopped by the rule: the last gain was small
        assert preds[-1] > preds[-2] * (1 - settings.min_gain)
        assert "improved by less than 1%" in run.stopped_because
    assert all(
        b < a * (1 - settings.min_gain) for a, b in zip(preds[:-2], preds[1:-1], strict=True)
    )
    d = run.describe()
    assert d["indices"] == ran and d["states"] == len(ran) and d["finished"]
    assert [s["states"] for s in d["adaptive"]["stages"]] == [81] + [20] * (len(ran) // 20 - 4)


def test_adaptive_stops_at_its_maximum():
    settings = AdaptiveSettings(batch_states=10, max_states=101, min_gain=0.0)
    run = PlanRun(GRID, "adaptive", observe=_linear_observe(0.2), adaptive=settings)
    ran, _ = _run(run)
    assert len(ran) == 101 and "maximum of 101" in run.stopped_because


def test_adaptive_stops_when_added_states_make_the_prediction_worse():
    # a rig the linear model cannot follow between the coarse angles: the states added
    # there expose the misfit, the prediction gets worse, the plan stops
    run = PlanRun(GRID, "adaptive", observe=_linear_observe(0.05, bend=3.0))
    ran, _ = _run(run)
    assert len(ran) == 81 + AdaptiveSettings().batch_states
    assert run.stages[1].predicted_rmse_mm > run.stages[0].predicted_rmse_mm


def test_adaptive_plan_is_deterministic_for_the_same_data_and_seed():
    a, _ = _run(PlanRun(GRID, "adaptive", observe=_linear_observe(0.2, seed=5)))
    b, _ = _run(PlanRun(GRID, "adaptive", observe=_linear_observe(0.2, seed=5)))
    assert a == b


def test_adaptive_resume_runs_the_rest_of_the_plan_only():
    settings = AdaptiveSettings(batch_states=20, max_states=81 + 3 * 20, min_gain=0.0)
    whole, _ = _run(PlanRun(GRID, "adaptive", observe=_linear_observe(0.2), adaptive=settings))
    assert len(whole) == 141
    # interrupted in the second batch; a resumed run does the rest, nothing twice
    first, done = _run(
        PlanRun(GRID, "adaptive", observe=_linear_observe(0.2), adaptive=settings),
        fail_after=110,
    )
    resumed = PlanRun(GRID, "adaptive", observe=_linear_observe(0.2), adaptive=settings)
    rest, _ = _run(resumed, done)
    assert first == whole[:110] and rest == whole[110:]
    assert resumed.as_plan().skipped == 110 and resumed.as_plan().n_states == 31
    # everything done: nothing to run
    again = PlanRun(GRID, "adaptive", observe=_linear_observe(0.2), adaptive=settings)
    all_done = {i: {"index": i, "theta_deg": [], "status": "settled"} for i in whole}
    for i in whole:
        all_done[i]["theta_deg"] = GRID.theta_from_index(i)[0].tolist()
    assert again.next_stage(all_done) is None and again.stopped_because == resumed.stopped_because
    assert again.as_plan().n_states == 0 and again.as_plan().skipped == 141


def test_quick_resume_runs_only_the_quick_states_left():
    done = {
        int(i): {"index": int(i), "status": "settled"} for i in plan_indices(GRID, "quick")[:100]
    }
    done[1] = {"index": 1, "status": "settled"}  # a full-grid state: not the plan's
    run = PlanRun(GRID, "quick")
    plan = run.next_stage(done)
    assert plan is not None
    assert plan.n_states == 156 and plan.skipped == 100
    assert np.array_equal(plan.indices, plan_indices(GRID, "quick")[100:])
    assert run.next_stage(done) is None


def test_adaptive_needs_an_observe_function():
    with pytest.raises(InputError, match="observe"):
        PlanRun(GRID, "adaptive")


def test_plan_prediction_has_both_ends_for_adaptive():
    """The adaptive max row is the plan with every batch run, in its visiting order."""

    def durations(plan):
        return plan.n_states * 1.0, plan.n_states * 10.0

    rep = plan_prediction(GRID, "adaptive", "gray", durations)
    assert rep["states"]["states"] == 81 and rep["max"]["states"] == AdaptiveSettings().max_states
    assert rep["states"]["rig_time_s"] == {"min": 81.0, "max": 810.0}
    assert rep["max"]["coefficient_se"]["g_s"] < rep["states"]["coefficient_se"]["g_s"]
    a = AdaptiveSettings()
    coarse = coarse_indices(GRID, 3)
    every = batches_in_order(
        GRID, coarse, d_optimal_sequence(GRID, coarse, a.max_states - 81), a.batch_states
    )
    assert rep["max"]["travel_total_deg"] == pytest.approx(
        travel_deg(GRID.theta_from_index(every)).sum()
    )
    # ... the order a run visits them in, as far as it goes
    ran, _ = _run(PlanRun(GRID, "adaptive", observe=_linear_observe(0.2)))
    assert len(ran) > 81 and ran == every[: len(ran)].tolist()
    q = plan_prediction(GRID, "quick", "gray", durations, completed=range(2401))
    assert q["states"]["states"] == 256 and q["states"]["to_run"] == 0 and "max" not in q


def test_recorded_plan_reads_the_metadata_and_defaults_to_full():
    assert recorded_plan({"sweep_plan": '{"name": "quick", "states": 256}'}) == "quick"
    assert recorded_plan({}) == "full"  # made before plans existed
    assert recorded_plan({"sweep_plan": "not json"}) == "full"
    assert recorded_plan({"sweep_plan": '{"name": "other"}'}) == "full"


def test_adaptive_on_a_grid_too_small_to_identify_the_model_is_refused_up_front():
    with pytest.raises(InputError, match="expected at least 2 angles per servo"):
        PlanRun(grid_from_range(90, 90, 30), "adaptive", observe=_linear_observe(0.1))
    run = PlanRun(grid_from_range(0, 180, 90), "adaptive", observe=_linear_observe(0.1))
    ran, _ = _run(run)  # 3 angles: the coarse stage is the whole grid
    assert len(ran) == 81 and "every state of the grid is planned" in run.stopped_because
