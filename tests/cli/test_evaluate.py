"""`hsa evaluate` on small synthetic recordings whose truth is known exactly."""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from hsa_cli import kinematics
from hsa_cli.cli.app import app
from hsa_cli.mocap import BodyPose, MocapFrame
from hsa_cli.model import Model, load_rig

try:
    from hsa_cli.recording import RecordingWriter
except ImportError:  # the package __init__ re-exports it once the recording issue lands
    from hsa_cli.recording import RecordingWriter

RIG = load_rig(None)
T0 = 1_767_225_600.0
# The "true" platform: a coupled model the synthetic poses are made from.
TRUTH = Model(
    RIG.hsa_spacing_mm,
    0.11 * np.eye(4) + 0.004 * (np.ones((4, 4)) - np.eye(4)),
    np.array([121.0, 121.5, 121.2, 120.8]),
    source="<truth>",
)
BASE_Q = np.array([0.0, 0.0, math.sin(math.pi / 8), math.cos(math.pi / 8)])  # 45 deg about z
BASE_P_M = np.array([0.2, -0.1, 0.8])


def _theta(t):
    """(N, 4) a bend that turns round while extending: exercises alpha and phi."""
    t = np.atleast_1d(t)
    az = np.radians([45, -45, -135, 135])
    return 90 - 60 * np.cos(2 * math.pi * t[:, None] / 4.0 - az[None, :])


def _platform_world(theta):
    pred = kinematics.predict(theta, TRUTH)
    R = kinematics.rotation_from_arc(pred.kappa_per_mm, pred.phi_rad, pred.s_mm)
    Rb = kinematics.matrix_from_quat(BASE_Q[None, :])[0]
    pos_m = BASE_P_M + (pred.position_mm @ Rb.T) / 1000.0
    quat = kinematics.quat_from_matrix(Rb[None] @ R)
    return pos_m, quat


def write_run(
    path: Path,
    speed_rpm: float | None = 15.0,
    duration_s: float = 4.0,
    lag_s: float = 0.0,
    servo: bool = True,
    bodies=("base", "platform"),
    servo_offset_s: float = 0.0,
    play_completed: bool | None = None,
    start_s: float = 0.0,
):
    """A play-like recording: mocap at 100 Hz, servo states at 50 Hz. The platform shows
    the truth model at theta(t - lag_s). play_completed: add the ``hsa.play`` record that
    ``hsa play`` writes at the end (completed true/false), as an interrupted run has it."""
    t_m = T0 + start_s + np.arange(0.0, duration_s, 0.01)
    t_s = T0 + start_s + servo_offset_s + np.arange(-0.5, duration_s + 0.5, 0.02)
    pos, quat = _platform_world(_theta(t_m - T0 - start_s - lag_s))
    meta = {} if speed_rpm is None else {"speed_rpm": speed_rpm}
    if play_completed is not None:
        meta.update(trajectory="composite", keyframes=33)
    with RecordingWriter(
        path, rig=RIG, command="test", metadata=meta, simulated=True, background_flush=False
    ) as w:
        if play_completed is not None:
            w.add_metadata(
                "hsa.play",
                {
                    "completed": play_completed,
                    "keyframes_completed": 33 if play_completed else 12,
                    "speed_mode": "host",
                },
            )
        if servo:
            for ts, th in zip(t_s, _theta(t_s - T0 - start_s), strict=True):
                w.write_servo_state(ts, th, RIG.servos[0].pulse_from_theta(th), True)
        for i, tm in enumerate(t_m):
            poses = {
                "base": BodyPose("base", 1, tuple(BASE_P_M), tuple(BASE_Q)),
                "platform": BodyPose("platform", 2, tuple(pos[i]), tuple(quat[i])),
            }
            w.write_mocap_frame(
                MocapFrame(i, tm - T0, tm, {k: v for k, v in poses.items() if k in bodies})
            )


def write_sweep(path: Path):
    """A sweep-like recording: 9 settled states (+1 timed out) with mean poses."""
    thetas = np.array([[a, b, 180 - a, 180 - b] for a in (0, 90, 180) for b in (0, 90, 180)], float)
    pos, quat = _platform_world(thetas)
    with RecordingWriter(
        path, rig=RIG, command="test sweep", simulated=True, background_flush=False
    ) as w:
        for i, th in enumerate([*thetas, thetas[0]]):
            k = min(i, len(thetas) - 1)
            pose = {"position_sd_m": [0.0] * 3, "rotation_sd_rad": 0.0, "valid_fraction": 1.0}
            w.write_sweep_state(
                {
                    "index": i,
                    "theta_deg": th.tolist(),
                    "status": "settled" if i < len(thetas) else "timeout",
                    "reason": "",
                    "attempts": 1,
                    "t_start_s": T0 + i,
                    "t_settled_s": T0 + i + 0.5,
                    "t_end_s": T0 + i + 0.9,
                    "n_samples": 30,
                    "base": {**pose, "position_m": BASE_P_M.tolist(), "quat_xyzw": BASE_Q.tolist()},
                    "platform": {
                        **pose,
                        "position_m": pos[k].tolist(),
                        "quat_xyzw": quat[k].tolist(),
                    },
                }
            )


@pytest.fixture()
def truth_model(tmp_path):
    p = tmp_path / "truth.toml"
    p.write_text(TRUTH.to_toml("synthetic truth"))
    return p


def _run(*args):
    r = CliRunner().invoke(app, ["evaluate", *map(str, args)])
    return r


def test_json_truth_model_is_exact_and_baseline_is_not(tmp_path, truth_model):
    rec = tmp_path / "run.mcap"
    write_run(rec)
    r = _run(rec, "--model", truth_model, "--json")
    assert r.exit_code == 0, r.output
    d = json.loads(r.stdout)
    assert set(d) == {"models", "by_speed", "recordings", "creep"} and d["by_speed"] == {}
    assert d["creep"]["applied"] is False  # the truth model has no [creep]
    assert d["recordings"] == [
        {
            "name": "run.mcap",
            "path": str(rec),
            "kind": "run",
            "complete": True,
            "incomplete_reason": None,
            "included": True,
        }
    ]
    m, b = d["models"]["model"], d["models"]["baseline"]
    assert m["n_samples"] == b["n_samples"] == 400
    for key in (
        "length_error_mm",
        "position_error_mm",
        "position_error_pct",
        "alpha_error_deg",
        "phi_error_deg",
    ):
        assert set(m[key]) == {"mean", "sd", "min", "max", "rmse", "p95"}
        # Servo log at 50 Hz, linear interpolation of a smooth input: tiny errors only.
        assert m[key]["rmse"] < 0.05, key
    assert b["length_error_mm"]["rmse"] > 1.0  # the uncoupled 122 mm baseline is off
    assert b["position_error_pct"]["mean"] == pytest.approx(
        b["position_error_mm"]["mean"] * 100 / RIG.uncoupled_model().rest_length_mm
    )


def test_known_lag_is_recovered_with_lag_option(tmp_path, truth_model):
    rec = tmp_path / "lagged.mcap"
    write_run(rec, lag_s=0.2)
    off = json.loads(_run(rec, "--model", truth_model, "--json").stdout)
    on = json.loads(_run(rec, "--model", truth_model, "--json", "--lag", "0.2").stdout)
    assert off["models"]["model"]["position_error_mm"]["mean"] > 1.0
    assert on["models"]["model"]["position_error_mm"]["rmse"] < 0.05


def test_folder_groups_by_speed_and_tables(tmp_path, truth_model):
    folder = tmp_path / "recordings"
    folder.mkdir()
    for speed in (0.15, 5, 30):
        write_run(folder / f"run_{speed}rpm.mcap", speed_rpm=speed, duration_s=1.0)
    d = json.loads(_run(folder, "--model", truth_model, "--json").stdout)
    assert list(d["by_speed"]) == ["0.15", "5", "30"]
    for g in d["by_speed"].values():
        assert g["n_samples"] == 100 and set(g["models"]) == {"model", "baseline"}
    assert d["models"]["model"]["n_samples"] == 300
    r = _run(folder, "--model", truth_model)
    assert r.exit_code == 0, r.output
    for text in (
        "position mm",
        "HSA A mm",
        "phi deg",
        "By servo speed",
        "0.15",
        "samples left out",
    ):
        assert text in r.stdout


def test_sweep_recording_each_settled_state_is_a_sample(tmp_path, truth_model):
    rec = tmp_path / "sweep.mcap"
    write_sweep(rec)
    d = json.loads(_run(rec, "--model", truth_model, "--json", "--by", "speed").stdout)
    m = d["models"]["model"]
    assert m["n_samples"] == 9  # the timed-out state is not a sample
    assert m["position_error_mm"]["max"] < 1e-6 and m["alpha_error_deg"]["rmse"] < 1e-6
    # Four model lengths need not lie exactly on a constant-curvature arc (3 dof), so the
    # observed chords differ from them by that small inconsistency only.
    assert m["length_error_mm"]["rmse"] < 0.1
    assert list(d["by_speed"]) == ["unknown"]


def test_csv_per_sample_errors(tmp_path, truth_model):
    rec = tmp_path / "run.mcap"
    write_run(rec, duration_s=1.0)
    out = tmp_path / "errors.csv"
    r = _run(rec, "--model", truth_model, "--csv", out)
    assert r.exit_code == 0, r.output
    rows = list(csv.DictReader(out.open()))
    assert len(rows) == 100
    assert rows[0]["recording"] == "run.mcap" and float(rows[0]["speed_rpm"]) == 15
    for key in (
        "model_length_A_error_mm",
        "baseline_position_error_pct",
        "model_phi_error_deg",
        "theta_D_deg",
    ):
        assert key in rows[0]
    assert abs(float(rows[50]["model_position_error_mm"])) < 0.05
    assert not list(tmp_path.glob(".errors.csv.*"))
    # epoch times keep sub-millisecond resolution: every sample has its own time
    times = [float(r["time_s"]) for r in rows]
    assert len(set(times)) == len(times) and times == sorted(times)


def test_plots_written(tmp_path, truth_model):
    folder = tmp_path / "recs"
    folder.mkdir()
    for speed in (1, 30):
        write_run(folder / f"r{speed}.mcap", speed_rpm=speed, duration_s=1.0)
    out = tmp_path / "figs"
    r = _run(folder, "--model", truth_model, "--plot", out)
    assert r.exit_code == 0, r.output
    names = sorted(p.name for p in out.iterdir())
    assert names == [
        "comparison_r1.png",
        "comparison_r30.png",
        "length_error.png",
        "position_error_by_speed.png",
    ]
    for p in out.iterdir():
        assert p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_plot_without_matplotlib_is_one_line(tmp_path, monkeypatch):
    import builtins

    real = builtins.__import__

    def fake(name, *a, **kw):
        if name == "matplotlib" or name.startswith("matplotlib."):
            raise ImportError(name)
        return real(name, *a, **kw)

    rec = tmp_path / "run.mcap"
    write_run(rec, duration_s=0.5)
    monkeypatch.setattr(builtins, "__import__", fake)
    r = _run(rec, "--plot", tmp_path / "figs")
    assert r.exit_code == 2
    assert "matplotlib" in r.stderr and "hsa[plot]" in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1
    assert not (tmp_path / "figs").exists()


@pytest.mark.parametrize(
    ("kind", "match"),
    [
        ("no_servo", "no servo angles"),
        ("no_platform", "no poses of rigid body 'platform'"),
        ("no_overlap", "time ranges do not overlap"),
        ("missing", "no such recording"),
    ],
)
def test_bad_recordings_one_line(tmp_path, kind, match):
    rec = tmp_path / "bad.mcap"
    if kind == "no_servo":
        write_run(rec, duration_s=0.5, servo=False)
    elif kind == "no_platform":
        write_run(rec, duration_s=0.5, bodies=("base",))
    elif kind == "no_overlap":
        write_run(rec, duration_s=0.5, servo_offset_s=100.0)
    r = _run(rec)
    assert r.exit_code == 2, r.output
    assert match in r.stderr and "Traceback" not in r.output
    assert len(r.stderr.strip().splitlines()) == 1


def test_model_for_another_geometry(tmp_path):
    rec = tmp_path / "run.mcap"
    write_run(rec, duration_s=0.5)
    other = tmp_path / "other.toml"
    other.write_text(Model(50.0, TRUTH.beta0_mm_per_deg, TRUTH.beta1_mm).to_toml())
    for args in (["--model", other], ["--baseline", other]):
        r = _run(rec, *args)
        assert r.exit_code == 2
        assert "hsa_spacing_mm = 50" in r.stderr and "43.68" in r.stderr
    r = _run(rec, "--baseline", "coupled-ish")
    assert r.exit_code == 2 and "expected 'uncoupled' or a model TOML" in r.stderr


def test_folder_without_recordings(tmp_path):
    (tmp_path / "empty").mkdir()
    r = _run(tmp_path / "empty")
    assert r.exit_code == 2 and "no .mcap" in r.stderr


def test_phi_threshold_option_and_option_errors(tmp_path, truth_model):
    rec = tmp_path / "run.mcap"
    write_run(rec, duration_s=1.0)
    lo = json.loads(_run(rec, "--json").stdout)["models"]["model"]
    hi = json.loads(_run(rec, "--json", "--phi-min-alpha", "90").stdout)["models"]["model"]
    assert lo["n_phi_excluded"] == 0 and hi["n_phi_excluded"] == 100
    assert hi["phi_error_deg"]["mean"] is None and lo["phi_error_deg"]["mean"] is not None
    for args, match in (
        (["--by", "colour"], "expected 'speed'"),
        (["--csv", tmp_path / "nowhere" / "e.csv"], "does not exist"),
        (["--phi-min-alpha", "-1"], "expected >= 0"),
    ):
        r = _run(rec, *args)
        assert r.exit_code == 2 and match in r.stderr, (args, r.output)


def test_real_sim_sweep_is_a_valid_input(tmp_path):
    """A sweep made by `hsa sweep --rig sim`: one sample per settled state."""
    from hsa_cli.recording import read_recording

    rec = tmp_path / "sweep.mcap"
    r = CliRunner().invoke(
        app, ["sweep", "--rig", "sim", "--out", str(rec), "--step", "180", "--json"]
    )
    assert r.exit_code == 0, r.output
    settled = sum(s["status"] == "settled" for s in read_recording(rec).sweep_states)
    assert settled > 0
    d = json.loads(_run(rec, "--json").stdout)
    assert d["models"]["model"]["n_samples"] == settled
    assert 0 < d["models"]["baseline"]["position_error_mm"]["mean"] < 30


# ---------------------------------------------------------------------------------------
# Trustworthy long runs: incomplete runs, the CSV, the output policy


@pytest.mark.parametrize("name", ["run,5rpm.mcap", 'run "5" rpm.mcap', "run\nx.mcap"])
def test_csv_is_quoted_when_a_recording_name_has_a_comma(tmp_path, truth_model, name):
    rec = tmp_path / name
    write_run(rec, duration_s=0.5)
    out = tmp_path / "errors.csv"
    r = _run(rec, "--model", truth_model, "--csv", out)
    assert r.exit_code == 0, r.output
    rows = list(csv.reader(out.open(newline="")))
    header, body = rows[0], rows[1:]
    assert len(body) == 50
    assert all(len(row) == len(header) for row in body)  # no field too many
    assert {row[0] for row in body} == {name}


def test_interrupted_play_run_is_left_out_with_a_notice(tmp_path, truth_model):
    folder = tmp_path / "plays"
    folder.mkdir()
    write_run(folder / "composite_5rpm.mcap", speed_rpm=5, duration_s=1.0, play_completed=True)
    write_run(folder / "composite_30rpm.mcap", speed_rpm=30, duration_s=0.5, play_completed=False)
    r = _run(folder, "--model", truth_model, "--json")
    assert r.exit_code == 0, r.output
    d = json.loads(r.stdout)
    assert d["models"]["model"]["n_samples"] == 100  # only the complete run
    assert list(d["by_speed"]) == ["5"]
    notice = [ln for ln in r.stderr.splitlines() if "incomplete" in ln]
    assert len(notice) == 1 and "composite_30rpm.mcap" in notice[0]
    assert "12 of 33 keyframes" in notice[0] and "--include-incomplete" in notice[0]
    by_name = {x["name"]: x for x in d["recordings"]}
    assert by_name["composite_30rpm.mcap"]["complete"] is False
    # figures and CSV leave it out too
    figs, out = tmp_path / "figs", tmp_path / "e.csv"
    r = _run(folder, "--model", truth_model, "--plot", figs, "--csv", out)
    assert r.exit_code == 0, r.output
    assert not (figs / "comparison_composite_30rpm.png").exists()
    assert (figs / "comparison_composite_5rpm.png").exists()
    assert {row["recording"] for row in csv.DictReader(out.open())} == {"composite_5rpm.mcap"}
    assert "left out 1 incomplete recording" in " ".join(r.stderr.split())


def test_include_incomplete_keeps_and_marks_them(tmp_path, truth_model):
    folder = tmp_path / "plays"
    folder.mkdir()
    write_run(folder / "composite_5rpm.mcap", speed_rpm=5, duration_s=1.0, play_completed=True)
    write_run(folder / "composite_30rpm.mcap", speed_rpm=30, duration_s=0.5, play_completed=False)
    d = json.loads(_run(folder, "--model", truth_model, "--json", "--include-incomplete").stdout)
    assert d["models"]["model"]["n_samples"] == 150
    inc = [x for x in d["recordings"] if not x["complete"]]
    assert [x["name"] for x in inc] == ["composite_30rpm.mcap"]
    assert "12 of 33 keyframes" in inc[0]["incomplete_reason"]
    out = tmp_path / "e.csv"
    r = _run(folder, "--model", truth_model, "--csv", out, "--include-incomplete")
    assert r.exit_code == 0, r.output
    assert "incomplete: composite_30rpm.mcap" in " ".join(r.stdout.split())
    marks = {(row["recording"], row["complete"]) for row in csv.DictReader(out.open())}
    assert marks == {("composite_5rpm.mcap", "1"), ("composite_30rpm.mcap", "0")}


def test_only_incomplete_runs_is_a_one_line_error(tmp_path):
    rec = tmp_path / "cut.mcap"
    write_run(rec, duration_s=0.5, play_completed=False)
    r = _run(rec)
    assert r.exit_code == 2
    assert "incomplete" in r.stderr and "--include-incomplete" in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1


def test_csv_and_figures_are_kept_without_force(tmp_path, truth_model):
    rec = tmp_path / "run.mcap"
    write_run(rec, duration_s=0.5)
    out = tmp_path / "errors.csv"
    out.write_text("keep me\n")
    r = _run(rec, "--csv", out)
    assert r.exit_code == 2 and "exists (use --force" in r.stderr
    assert out.read_text() == "keep me\n"
    figs = tmp_path / "figs"
    figs.mkdir()
    (figs / "length_error.png").write_text("keep me\n")
    r = _run(rec, "--plot", figs)
    assert r.exit_code == 2 and "length_error.png exists (use --force" in r.stderr
    assert (figs / "length_error.png").read_text() == "keep me\n"
    assert sorted(p.name for p in figs.iterdir()) == ["length_error.png"]  # nothing else
    r = _run(rec, "--plot", figs, "--csv", out, "--force")
    assert r.exit_code == 0, r.output
    assert (figs / "length_error.png").read_bytes()[:4] == b"\x89PNG"
    assert out.read_text().startswith("recording,")


def test_figures_get_umask_permissions_and_plot_parent_must_exist(tmp_path):
    import os

    rec = tmp_path / "run.mcap"
    write_run(rec, duration_s=0.5)
    figs = tmp_path / "figs"
    old = os.umask(0o022)
    try:
        r = _run(rec, "--plot", figs)
    finally:
        os.umask(old)
    assert r.exit_code == 0, r.output
    for p in figs.iterdir():
        assert p.stat().st_mode & 0o777 == 0o644, p  # mkstemp alone leaves 0600
    r = _run(rec, "--plot", tmp_path / "no" / "figs")
    assert r.exit_code == 2 and "does not exist" in r.stderr
    assert not (tmp_path / "no").exists()
    (tmp_path / "afile").write_text("x")
    r = _run(rec, "--plot", tmp_path / "afile")
    assert r.exit_code == 2 and "not a folder" in r.stderr


def test_two_recordings_with_one_name_get_two_figures(tmp_path):
    for sub in ("a", "b"):
        (tmp_path / sub).mkdir()
        write_run(tmp_path / sub / "run.mcap", duration_s=0.5)
    figs = tmp_path / "figs"
    r = _run(tmp_path / "a" / "run.mcap", tmp_path / "b" / "run.mcap", "--plot", figs)
    assert r.exit_code == 0, r.output
    assert sorted(p.name for p in figs.glob("comparison_*")) == [
        "comparison_run.png",
        "comparison_run_2.png",
    ]


def test_a_real_interrupted_hsa_play_recording(tmp_path, monkeypatch):
    """hsa play on the simulated rig, interrupted (Ctrl-C) at the 4th keyframe: the file it
    leaves says completed = false, and evaluate leaves it out unless told otherwise."""
    from hsa_cli.hardware import servos as sv

    real, calls = sv.ServoArray.move, []

    def move(self, *a, **kw):
        calls.append(1)
        if len(calls) == 4:
            raise KeyboardInterrupt
        return real(self, *a, **kw)

    monkeypatch.setattr(sv.ServoArray, "move", move)
    rec = tmp_path / "cut.mcap"
    r = CliRunner().invoke(
        app, ["play", "composite", "--rig", "sim", "--speed-rpm", "30", "--out", str(rec)]
    )
    assert r.exit_code == 130, r.output
    monkeypatch.setattr(sv.ServoArray, "move", real)
    r = _run(rec, "--json")
    assert r.exit_code == 2 and "cut.mcap: interrupted hsa play: 3 of 33 keyframes" in r.stderr
    r = _run(rec, "--json", "--include-incomplete")
    assert r.exit_code == 0, r.output
    d = json.loads(r.stdout)
    assert d["recordings"][0]["complete"] is False and d["models"]["model"]["n_samples"] > 0


def test_csv_that_is_an_input_recording_is_refused_even_with_force(tmp_path):
    rec = tmp_path / "run.mcap"
    write_run(rec, duration_s=0.5)
    before = rec.read_bytes()
    for arg in (rec, tmp_path):  # the file itself, or a folder holding it
        r = _run(arg, "--csv", rec, "--force")
        assert r.exit_code == 2 and "is also one of the recordings" in r.stderr
    assert rec.read_bytes() == before


def test_csv_time_keeps_microseconds(tmp_path, truth_model):
    """The time column was formatted into the width of the widest %.9g cell (a fixed-width
    numpy string array), so epoch times lost their digits after the 2nd decimal."""
    rec = tmp_path / "run.mcap"
    write_run(rec, duration_s=0.2, start_s=0.000123)
    out = tmp_path / "errors.csv"
    r = _run(rec, "--model", truth_model, "--csv", out)
    assert r.exit_code == 0, r.output
    times = [float(row["time_s"]) for row in csv.DictReader(out.open())]
    want = T0 + 0.000123 + 0.01 * np.arange(len(times))
    np.testing.assert_allclose(times, want, rtol=0, atol=2e-6)
