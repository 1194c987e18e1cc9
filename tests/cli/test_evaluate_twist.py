"""`hsa evaluate`, issue 12: yaw statistics, the twist-aware model, --compare, the model
file's name in every output, statistics within / outside the fitted range. A synthetic
twisting run made by a known twist model (seeded)."""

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
from hsa_cli.model import Model, Twist, load_rig
from hsa_cli.recording import RecordingWriter

RIG = load_rig(None)
T0 = 1_767_225_600.0
PAPER = Model(
    RIG.hsa_spacing_mm,
    0.11 * np.eye(4) + 0.004 * (np.ones((4, 4)) - np.eye(4)),
    np.array([121.0, 121.5, 121.2, 120.8]),
    source="<paper>",
    structure="paper",
)
TRUTH = PAPER.replace(
    structure="symmetric",
    twist=Twist(yaw_deg_per_deg=0.1, yaw0_deg=0.0, length_e_mm=(0.5, -0.5, 0.5, -0.5)),
)
BASE_Q = np.array([0.0, 0.0, math.sin(math.pi / 8), math.cos(math.pi / 8)])
BASE_P_M = np.array([0.2, -0.1, 0.8])


def _theta(t):
    """(N, 4): the diagonal pairs in opposite senses (tau up to +-320 deg) with a bend."""
    t = np.atleast_1d(t)
    w = 2 * math.pi * t[:, None] / 4.0
    twist = 80.0 * np.sin(w) * np.array([1.0, -1.0, 1.0, -1.0])
    bend = 10.0 * np.cos(w + np.radians([45, -45, -135, 135]))
    return 90.0 + twist + bend


def write_twist_run(path: Path, duration_s: float = 4.0, speed_rpm: float = 15.0) -> None:
    t_m = T0 + np.arange(0.0, duration_s, 0.02)
    t_s = T0 + np.arange(-0.5, duration_s + 0.5, 0.02)
    pe = kinematics.predict_twist(_theta(t_m - T0), TRUTH, TRUTH.law())
    Rb = kinematics.matrix_from_quat(BASE_Q[None, :])[0]
    pos = BASE_P_M + (pe.position_mm @ Rb.T) / 1000.0
    quat = kinematics.quat_from_matrix(Rb[None] @ pe.rotation)
    with RecordingWriter(
        path,
        rig=RIG,
        command="test",
        metadata={"speed_rpm": speed_rpm},
        simulated=True,
        background_flush=False,
    ) as w:
        for ts, th in zip(t_s, _theta(t_s - T0), strict=True):
            w.write_servo_state(ts, th, RIG.servos[0].pulse_from_theta(th), True)
        for i, tm in enumerate(t_m):
            poses = {
                "base": BodyPose("base", 1, tuple(BASE_P_M), tuple(BASE_Q)),
                "platform": BodyPose("platform", 2, tuple(pos[i]), tuple(quat[i])),
            }
            w.write_mocap_frame(MocapFrame(i, tm - T0, tm, poses))


@pytest.fixture()
def files(tmp_path):
    rec = tmp_path / "twist_15rpm.mcap"
    write_twist_run(rec)
    model = tmp_path / "fitted_twist.toml"
    model.write_text(
        TRUTH.replace(theta_min_deg=np.full(4, 20.0), theta_max_deg=np.full(4, 160.0)).to_toml(
            "truth"
        )
    )
    paper = tmp_path / "fitted_paper.toml"
    paper.write_text(PAPER.to_toml("paper structure"))
    return rec, model, paper


def _run(*args):
    return CliRunner().invoke(app, ["evaluate", *map(str, args)])


def test_json_yaw_twist_model_exact_paper_model_sees_the_twist(files):
    rec, model, paper = files
    r = _run(rec, "--model", model, "--compare", paper, "--json")
    assert r.exit_code == 0, r.output
    d = json.loads(r.stdout)["models"]
    assert list(d) == ["model", "baseline", "compare_1"]
    assert [d[k]["name"] for k in d] == ["fitted_twist.toml", "uncoupled", "fitted_paper.toml"]
    assert d["model"]["twist"] is True and d["compare_1"]["structure"] == "paper"
    # the twist model made the poses: its position and yaw are exact
    assert d["model"]["position_error_mm"]["max"] < 1e-6
    assert abs(d["model"]["yaw_error_deg"]["max"]) < 1e-6
    # the paper structure predicts no yaw: its yaw error is minus the platform's twist
    tau = kinematics.twist_sum_deg(_theta(np.arange(0.0, 4.0, 0.02)))
    assert d["compare_1"]["yaw_error_deg"]["rmse"] == pytest.approx(
        np.sqrt(np.mean((0.1 * tau) ** 2)), rel=1e-6
    )
    assert d["compare_1"]["position_error_mm"]["mean"] > 0.5


def test_table_names_every_model_file_and_splits_by_the_fitted_range(files):
    rec, model, paper = files
    r = CliRunner().invoke(
        app,
        ["evaluate", str(rec), "--model", str(model), "--compare", str(paper)],
        env={"COLUMNS": "200"},
    )
    assert r.exit_code == 0, r.output
    out = r.stdout
    assert "model: fitted_twist.toml" in out and "compare_1: fitted_paper.toml" in out
    assert "baseline: uncoupled" in out and "yaw deg" in out
    assert "model = fitted_twist.toml (symmetric, twist)" in out
    # the range table: the model has theta 20..160, the run goes to 90 +- 90
    assert "Within / outside each model's fitted range" in out
    theta = _theta(np.arange(0.0, 4.0, 0.02))
    n_out = int(np.any((theta < 20.0) | (theta > 160.0), axis=1).sum())
    assert 0 < n_out < len(theta)
    assert f"{n_out} of {len(theta)} samples outside its fitted range" in out
    assert "no fitted range" in out  # the baseline and the paper file say none


def test_json_fitted_range_counts(files):
    rec, model, paper = files
    d = json.loads(_run(rec, "--model", model, "--json").stdout)["models"]
    theta = _theta(np.arange(0.0, 4.0, 0.02))
    outside = np.any((theta < 20.0) | (theta > 160.0), axis=1)
    fr = d["model"]["fitted_range"]
    assert (fr["n_within"], fr["n_outside"]) == (int((~outside).sum()), int(outside.sum()))
    assert fr["within"]["n_samples"] == fr["n_within"]
    assert d["baseline"]["fitted_range"]["known"] is False


def test_csv_has_yaw_and_extrapolating_per_model(files, tmp_path):
    rec, model, paper = files
    out = tmp_path / "e.csv"
    r = _run(rec, "--model", model, "--compare", paper, "--csv", out)
    assert r.exit_code == 0, r.output
    rows = list(csv.DictReader(out.open()))
    theta = _theta(np.arange(0.0, 4.0, 0.02))
    outside = np.any((theta < 20.0) | (theta > 160.0), axis=1)
    assert [row["model_extrapolating"] for row in rows] == [str(int(o)) for o in outside]
    assert {row["compare_1_extrapolating"] for row in rows} == {""}  # no [range]
    assert max(abs(float(row["model_yaw_error_deg"])) for row in rows) < 1e-6
    assert max(abs(float(row["compare_1_yaw_error_deg"])) for row in rows) > 20.0


def test_compare_errors_are_one_line(files, tmp_path):
    rec, model, _ = files
    r = _run(rec, "--model", model, "--compare", tmp_path / "missing.toml")
    assert r.exit_code == 2 and "--compare" in r.stderr and "missing.toml" in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1
    other = tmp_path / "other.toml"
    other.write_text(PAPER.replace(hsa_spacing_mm=50.0).to_toml())
    r = _run(rec, "--model", model, "--compare", other)
    assert r.exit_code == 2 and "hsa_spacing_mm" in r.stderr


def test_figures_name_the_model_files_and_show_yaw(files, tmp_path):
    pytest.importorskip("matplotlib")
    from hsa_cli import plots
    from hsa_cli.evaluation_run import run_evaluation

    rec, model, paper = files
    result = run_evaluation([rec], model, "uncoupled", None, 2.0, 0.0, compare=[paper])[0]
    plt = plots.require_matplotlib()

    def texts(fig):
        out = [t.get_text() for t in fig.texts]
        for ax in fig.axes:
            out += [ax.get_title(), ax.get_ylabel()]
        plt.close(fig)
        return " | ".join(out)

    t = texts(plots.length_error_figure(plt, result))
    assert "fitted_twist.toml" in t and "fitted_paper.toml" in t and "uncoupled" in t
    t = texts(plots.comparison_figure(plt, result, np.arange(len(result.samples)), "run"))
    assert "fitted_twist.toml" in t and "yaw" in t
    assert "fitted_twist.toml" in texts(plots.position_by_speed_figure(plt, result))
    r = _run(rec, "--model", model, "--compare", paper, "--plot", tmp_path / "figs")
    assert r.exit_code == 0, r.output
    assert (tmp_path / "figs" / "comparison_twist_15rpm.png").is_file()


def test_compare_is_repeatable_in_order_and_no_range_means_no_range_table(files, tmp_path):
    rec, model, paper = files
    other = tmp_path / "other.toml"
    other.write_text(PAPER.replace(beta1_mm=PAPER.beta1_mm + 1.0).to_toml())
    d = json.loads(
        _run(rec, "--model", paper, "--compare", other, "--compare", model, "--json").stdout
    )["models"]
    assert [(k, v["name"]) for k, v in d.items()] == [
        ("model", "fitted_paper.toml"),
        ("baseline", "uncoupled"),
        ("compare_1", "other.toml"),
        ("compare_2", "fitted_twist.toml"),
    ]
    assert d["compare_1"]["position_error_mm"]["mean"] > d["model"]["position_error_mm"]["mean"]
    r = CliRunner().invoke(
        app, ["evaluate", str(rec), "--model", str(paper)], env={"COLUMNS": "200"}
    )
    assert r.exit_code == 0, r.output
    assert "fitted range" not in r.stdout and "compare_1" not in r.stdout
