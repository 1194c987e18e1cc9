"""hsa evaluate one recording at a time (issue 16: memory flat with the number of
recordings): the same numbers as one evaluation of everything, what each ``keep`` level
holds, the blocks, and a generous bound on what each further recording adds (tracemalloc:
Python and numpy allocations, not the process's RSS, so it does not depend on the machine)."""

from __future__ import annotations

import gc
import math
import shutil
import tracemalloc
from pathlib import Path

import numpy as np
import pytest

from hsa_cli import evaluation as ev
from hsa_cli import evaluation_run, kinematics
from hsa_cli.evaluation_run import run_evaluation, write_error_csv
from hsa_cli.model import load_model, load_rig
from hsa_cli.recording import read_recording
from hsa_cli.samples import samples_from_recording

ROOT = Path(__file__).resolve().parents[1]
PLAYS = ROOT / "recordings" / "plays"
SWEEP = ROOT / "recordings" / "sweep_sim.mcap"
PLAY = PLAYS / "composite_30rpm.mcap"
ERROR_FIELDS = ("length_mm", "position_mm", "position_pct", "alpha_deg", "phi_deg", "yaw_deg")


@pytest.fixture(scope="module")
def models(tmp_path_factory):
    """The shipped model with a creep lag (predicted over whole series) and a rigid-end
    twist model (its own observed lengths), beside the rig's uncoupled baseline."""
    d = tmp_path_factory.mktemp("models")
    text = (ROOT / "configs" / "model.toml").read_text()
    creep = d / "creep.toml"
    creep.write_text(text + "\n[creep]\ntau_s = 2.5\n")
    ends = d / "ends.toml"
    ends.write_text(
        text.replace("[geometry]\n", "[geometry]\nrigid_end_mm = 6.0\n", 1)
        + "\n[twist]\nyaw_deg_per_deg = 0.05\n"
    )
    assert load_model(ends).rigid_end_mm == 6.0 and load_model(ends).has_twist
    return creep, ends


def _one_evaluation_of_all(paths, model, compare, keep="all"):
    """What run_evaluation did before: every recording's samples joined, one evaluate."""
    rig = load_rig(None)
    parts, kinds = [], []
    for i, p in enumerate(paths):
        s, _c, kind = samples_from_recording(read_recording(p), rig, i)
        parts.append(s)
        kinds.append(kind)
    samples = ev.Samples.concat(parts)
    models = {"model": load_model(model), "baseline": rig.uncoupled_model()}
    models.update({f"compare_{i + 1}": load_model(c) for i, c in enumerate(compare)})
    plan = evaluation_run.creep_plan(models)
    return ev.evaluate(
        samples,
        models,
        rig.d_mm,
        rig.base_offset,
        rig.platform_offset,
        creep_tau_s={r: v["tau_s"] for r, v in plan["roles"].items()},
        series=np.asarray([k == "run" for k in kinds])[samples.source],
        keep=keep,
    )


def _assert_same_errors(a: ev.Evaluation, b: ev.Evaluation) -> None:
    assert list(a.errors) == list(b.errors)
    for role in a.errors:
        for f in ERROR_FIELDS + ("phi_valid",):
            np.testing.assert_array_equal(getattr(a.errors[role], f), getattr(b.errors[role], f))
        ma, mb = a.outside_range[role], b.outside_range[role]
        assert (ma is None) == (mb is None)
        if ma is not None:
            np.testing.assert_array_equal(ma, mb)
    np.testing.assert_array_equal(a.samples.source, b.samples.source)
    np.testing.assert_array_equal(a.samples.speed_rpm, b.samples.speed_rpm)


def test_one_recording_at_a_time_gives_the_same_bits(models):
    creep, ends = models
    paths = sorted(PLAYS.glob("*.mcap")) + [SWEEP]
    old = _one_evaluation_of_all(paths, creep, [ends])
    result, folder, sources, counts = run_evaluation(
        [PLAYS, SWEEP], creep, "uncoupled", None, 2.0, 0.0, compare=[ends]
    )
    assert not folder or sources == [p.name for p in paths]
    assert counts["creep"]["applied"] and counts["creep"]["series_samples"] > 0
    _assert_same_errors(result, old)
    assert result.as_dict(by_speed=True) == old.as_dict(by_speed=True)
    np.testing.assert_array_equal(result.samples.time_s, old.samples.time_s)
    np.testing.assert_array_equal(result.samples.theta_deg, old.samples.theta_deg)
    for role in old.predicted:  # keep="all" (the default): the figures' quantities too
        for f in ("lengths_mm", "position_mm", "alpha_deg", "phi_deg", "yaw_deg"):
            np.testing.assert_array_equal(
                getattr(result.predicted[role], f), getattr(old.predicted[role], f)
            )
            np.testing.assert_array_equal(
                getattr(result.observed_for(role), f), getattr(old.observed_for(role), f)
            )
    assert result.observed_for("compare_1") is not result.observed  # rigid ends: its own
    assert result.observed_for("baseline") is result.observed


def test_keep_levels_hold_what_they_say_and_report_alike(tmp_path):
    got = {
        keep: run_evaluation([PLAYS], None, "uncoupled", None, 2.0, 0.0, keep=keep)
        for keep in ev.KEEP_LEVELS
    }
    dicts = {k: r[0].as_dict(by_speed=True) for k, r in got.items()}
    assert dicts["stats"] == dicts["rows"] == dicts["all"]
    stats, rows, everything = (got[k][0] for k in ("stats", "rows", "all"))
    assert not stats.samples.has_inputs and stats.observed is None and stats.predicted == {}
    with pytest.raises(ValueError, match="keep='rows'"):
        _ = stats.samples.time_s
    with pytest.raises(ValueError, match="keep='all'"):
        rows.observed_for("model")
    with pytest.raises(ValueError, match="keep='rows'"):
        write_error_csv(tmp_path / "no.csv", stats, got["stats"][2])
    write_error_csv(tmp_path / "rows.csv", rows, got["rows"][2])
    write_error_csv(tmp_path / "all.csv", everything, got["all"][2])
    assert (tmp_path / "rows.csv").read_bytes() == (tmp_path / "all.csv").read_bytes()
    with pytest.raises(ValueError, match="keep"):
        run_evaluation([PLAY], None, "uncoupled", None, 2.0, 0.0, keep="some")


def test_the_csv_written_in_blocks_is_the_same_file(tmp_path, monkeypatch):
    result, _f, sources, counts = run_evaluation([PLAYS], None, "uncoupled", None, 2.0, 0.0)
    write_error_csv(tmp_path / "whole.csv", result, sources, counts["complete"])
    monkeypatch.setattr(evaluation_run, "CSV_BLOCK", 7)  # blocks straddle the recordings
    write_error_csv(tmp_path / "blocks.csv", result, sources, counts["complete"])
    whole = (tmp_path / "whole.csv").read_bytes()
    assert whole == (tmp_path / "blocks.csv").read_bytes()
    assert whole.count(b"\n") == len(result.samples) + 1


def test_the_blocks_do_not_change_a_bit(models, monkeypatch):
    assert ev.EVAL_BLOCK % kinematics.FK_BLOCK == 0 and ev.EVAL_BLOCK % kinematics.YAW_BLOCK == 0
    creep, ends = models
    whole = _one_evaluation_of_all([PLAY], creep, [])
    monkeypatch.setattr(ev, "EVAL_BLOCK", 100)  # the paper's kinematics: elementwise
    blocks = _one_evaluation_of_all([PLAY], creep, [])
    _assert_same_errors(whole, blocks)
    for f in ("lengths_mm", "position_mm", "alpha_deg", "phi_deg", "yaw_deg"):
        np.testing.assert_array_equal(getattr(whole.observed, f), getattr(blocks.observed, f))
    # the twist-aware kinematics iterate per block (to 1e-7 mm steps): the same to 1e-12
    twist_whole = _one_evaluation_of_all([PLAY], ends, [])
    monkeypatch.setattr(ev, "EVAL_BLOCK", 333)
    twist_blocks = _one_evaluation_of_all([PLAY], ends, [])
    for f in ERROR_FIELDS:
        np.testing.assert_allclose(
            getattr(twist_blocks.errors["model"], f),
            getattr(twist_whole.errors["model"], f),
            rtol=0,
            atol=1e-12,
        )


def test_joining_empties_the_parts_and_equals_one_evaluation(models):
    _creep, ends = models
    rig = load_rig(None)
    plays = sorted(PLAYS.glob("*.mcap"))
    parts_s = [samples_from_recording(read_recording(p), rig, i)[0] for i, p in enumerate(plays)]
    mods = {"model": load_model(ends), "baseline": rig.uncoupled_model()}
    one = ev.evaluate(ev.Samples.concat(parts_s), mods, rig.d_mm, keep="all")
    parts = [ev.evaluate(s, mods, rig.d_mm, keep="all") for s in parts_s]
    joined = ev.concat_evaluations(parts)
    _assert_same_errors(joined, one)
    assert all(not p.errors and not p.predicted and p.observed is None for p in parts)
    np.testing.assert_array_equal(
        joined.observed_for("model").lengths_mm, one.observed_for("model").lengths_mm
    )
    assert joined.as_dict(by_speed=True) == one.as_dict(by_speed=True)


def test_sample_rows_keep_speeds_and_sources_small_and_exact():
    speed = np.array([30.0, 30.0, np.nan, 0.15, np.nan, 5.0])
    rows = ev.SampleRows(np.array([0, 0, 1, 2, 3, 300]), speed)
    np.testing.assert_array_equal(rows.speed_rpm, speed)
    assert rows.source.dtype.itemsize <= 2 and len(rows) == 6 and not rows.has_inputs
    sub = rows.take(np.array([5, 2, 0]))
    np.testing.assert_array_equal(sub.speed_rpm, speed[[5, 2, 0]])
    one = ev.SampleRows(
        np.zeros(3, np.int64), np.full(3, math.nan), np.arange(3.0), np.ones((3, 4))
    )
    both = ev.SampleRows.concat([rows.take(slice(0, 4)), one, rows.take(slice(4, None))])
    np.testing.assert_array_equal(
        both.speed_rpm, np.concatenate([speed[:4], np.full(3, math.nan), speed[4:]])
    )
    np.testing.assert_array_equal(both.source, [0, 0, 1, 2, 0, 0, 0, 3, 300])
    assert not both.has_inputs  # not every part kept them


def _traced_peak(paths, keep):
    gc.collect()
    tracemalloc.start()
    try:
        run_evaluation(paths, None, "uncoupled", None, 2.0, 0.0, keep=keep)
        return tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()


def test_each_further_recording_adds_only_what_is_kept_of_it(tmp_path):
    one = tmp_path / "one"
    four = tmp_path / "four"
    one.mkdir()
    four.mkdir()
    shutil.copy(PLAY, one / "a.mcap")
    for name in "abcd":
        shutil.copy(PLAY, four / f"{name}.mcap")
    frames = len(read_recording(PLAY).pose("platform"))
    run_evaluation([one], None, "uncoupled", None, 2.0, 0.0, keep="stats")  # warm (imports)
    for keep, per_frame in (("stats", 300), ("all", 600)):
        grown = _traced_peak([four], keep) - _traced_peak([one], keep)
        # kept per frame: ~135 B ("stats": two models' errors), ~415 B ("all"); before,
        # every recording stayed open with its arrays: ~810 B per frame of this sample
        assert grown < 3 * frames * per_frame, (keep, grown / (3 * frames))
