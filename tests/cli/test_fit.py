"""`hsa fit` (recordings) and `hsa fit hsa-length` (Instron CSV) through the CLI."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from hsa_cli.cli.app import app

runner = CliRunner()


def run(*args):
    return runner.invoke(app, [str(a) for a in args])


# ---------------------------------------------------------------------------------------
# hsa fit hsa-length


def write_instron(
    path: Path,
    alpha0=0.124,
    alpha1=0.119,
    angles=range(0, 181, 30),
    x_column="displacement_mm",
    noise_mm=0.0,
    seed=0,
) -> Path:
    """A synthetic Instron export: at each servo angle a displacement ramp through the
    zero-force point x0 = alpha0 * angle + alpha1 with a linear spring force."""
    rng = np.random.default_rng(seed)
    lines = [f"time_s,angle_deg,{x_column},force_N"]
    t = 0.0
    for ang in angles:
        x0 = alpha0 * ang + alpha1 + (120.0 if x_column == "length_mm" else 0.0)
        for x in np.linspace(x0 - 3.0, x0 + 4.1, 29):
            xm = x + rng.normal(0.0, noise_mm)
            lines.append(f"{t:.2f},{ang},{xm:.6f},{0.9 * (x - x0):.6f}")
            t += 0.1
    path.write_text("\n".join(lines) + "\n", encoding="utf-8")
    return path


def test_hsa_length_json(tmp_path):
    csv_path = write_instron(tmp_path / "instron.csv")
    r = run("fit", "hsa-length", csv_path, "--json")
    assert r.exit_code == 0, r.output
    obj = json.loads(r.stdout)
    assert obj["alpha0_mm_per_deg"] == pytest.approx(0.124, abs=1e-9)
    assert obj["alpha1_mm"] == pytest.approx(0.119, abs=1e-6)
    assert obj["r2"] == pytest.approx(1.0, abs=1e-9)
    assert obj["x_column"] == "displacement_mm" and obj["n_samples"] == 7 * 29
    assert [p["angle_deg"] for p in obj["points"]] == [0, 30, 60, 90, 120, 150, 180]


def test_hsa_length_with_length_column_and_report(tmp_path):
    csv_path = write_instron(tmp_path / "instron.csv", x_column="length_mm", noise_mm=0.02)
    r = run("fit", "hsa-length", csv_path)
    assert r.exit_code == 0, r.output
    assert "alpha0 = 0.12" in r.stdout and "R^2 = 0.99" in r.stdout
    r = run("fit", "hsa-length", csv_path, "--json")
    obj = json.loads(r.stdout)
    assert obj["alpha1_mm"] == pytest.approx(120.119, abs=0.05)
    assert 0.99 < obj["r2"] < 1.0


@pytest.mark.parametrize(
    ("content", "match"),
    [
        ("angle_deg,force_N\n0,1\n", "no displacement_mm or length_mm column"),
        ("angle_deg,length_mm,displacement_mm,force_N\n0,1,1,1\n", "both displacement_mm"),
        ("angle_deg,length_mm\n0,1\n", "missing column(s) force_N"),
        ("angle_deg,length_mm,force_N\n0,abc,1\n", "row 2, column length_mm: 'abc'"),
        ("angle_deg,length_mm,force_N\n", "no data rows"),
        (
            "angle_deg,length_mm,force_N\n0,1,1\n0,2,2\n90,1,-1\n90,2,1\n180,1,-1\n180,2,1\n",
            "at 0 deg the force never changes sign",
        ),
        ("angle_deg,length_mm,force_N\n0,1,-1\n0,2,1\n90,1,-1\n90,2,1\n", "at 2 servo angle"),
    ],
)
def test_hsa_length_bad_csv_exit_2(tmp_path, content, match):
    p = tmp_path / "bad.csv"
    p.write_text(content, encoding="utf-8")
    r = run("fit", "hsa-length", p)
    assert r.exit_code == 2
    assert match in r.output and "Traceback" not in r.output
    assert len(r.output.strip().splitlines()) == 1


def test_hsa_length_missing_file(tmp_path):
    r = run("fit", "hsa-length", tmp_path / "nope.csv")
    assert r.exit_code == 2 and "no such file" in r.output


def test_fit_without_arguments_shows_both_forms():
    r = run("fit")
    assert "hsa-length" in r.output and "recordings" in r.output
    r = run("fit", "--help")
    assert r.exit_code == 0 and "hsa-length" in r.output


# ---------------------------------------------------------------------------------------
# Synthetic sweep recordings (exact poses from known lengths through the kinematics)

import itertools  # noqa: E402
import tomllib  # noqa: E402

from hsa_cli import fitting, kinematics  # noqa: E402
from hsa_cli.mocap import BodyPose, MocapFrame  # noqa: E402
from hsa_cli.model import Rig, load_model, load_rig  # noqa: E402
from hsa_cli.recording import RecordingWriter  # noqa: E402


def true_beta0() -> np.ndarray:
    """Coupled, non-circulant and arc-consistent (lA + lC == lB + lD for every theta)."""
    b = np.array(
        [
            [0.124, 0.020, -0.010, 0.015],
            [0.030, 0.118, 0.025, -0.005],
            [-0.012, 0.018, 0.130, 0.022],
            [0.0, 0.0, 0.0, 0.0],
        ]
    )
    b[3] = b[0] + b[2] - b[1]
    return b


BETA1 = np.array([121.8, 122.3, 122.2, 121.7])
# 3^4 = 81 states keeps the files small (the writer validates every sweep-state message).
GRID = np.array(list(itertools.product((0.0, 90.0, 180.0), repeat=4)))
BASE_T_MM = np.array([120.0, -35.0, 40.0])
ANG = 0.4  # base tilted about world x: observed_from_poses must undo it


def base_rotation() -> np.ndarray:
    c, s = np.cos(ANG), np.sin(ANG)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def world_poses(theta, beta0, beta1, d_mm):
    """(base_pos_m (3,), base_q (4,), plat_pos_m (N, 3), plat_q (N, 4))."""
    lengths = kinematics.lengths_from_angles(theta, beta0, beta1)
    kappa, phi, s = kinematics.arc_from_lengths(lengths, d_mm)
    r_w = base_rotation()
    p = BASE_T_MM + kinematics.position_from_arc(kappa, phi, s) @ r_w.T
    q = kinematics.quat_from_matrix(r_w[None] @ kinematics.rotation_from_arc(kappa, phi, s))
    bq = kinematics.quat_from_matrix(r_w[None])[0]
    return BASE_T_MM / 1000.0, bq, p / 1000.0, q


def _body(name, i, pos, q, valid=True):
    return BodyPose(name, i, tuple(float(v) for v in pos), tuple(float(v) for v in q), valid)


def write_sweep(
    path: Path,
    *,
    theta=GRID,
    beta0=None,
    beta1=BETA1,
    rig: Rig | None = None,
    attach_rig=True,
    status=None,
    valid_fraction=None,
    index_offset=0,
    samples=4,
    summary_shift_m=0.0,
    metadata=None,
    chunk_bytes=1 << 20,
) -> Path:
    """A sweep recording: per state `samples` mocap frames in its settled window plus the
    hsa.SweepState summary. status / valid_fraction: {state number: value} overrides.
    summary_shift_m moves the summary's platform position (not the raw samples) so that a
    test can tell --raw from the summaries."""
    rig = rig or load_rig()
    beta0 = true_beta0() if beta0 is None else beta0
    status = status or {}
    valid_fraction = valid_fraction or {}
    bp, bq, pp, pq = world_poses(theta, beta0, beta1, rig.d_mm)
    t0 = 1_700_000_000.0
    frame = 0
    with RecordingWriter(
        path,
        rig=rig if attach_rig else None,
        command="test sweep",
        metadata=metadata or {},
        simulated=True,
        seed=1,
        background_flush=False,
        chunk_bytes=chunk_bytes,
    ) as w:
        for i, th in enumerate(theta):
            ts = t0 + 2.0 * i
            t_set, t_end = ts + 0.5, ts + 0.5 + 0.1 * (samples - 1)
            for k in range(samples):
                frame += 1
                tk = t_set + 0.1 * k
                w.write_mocap_frame(
                    MocapFrame(
                        frame,
                        tk - t0,
                        tk,
                        {
                            rig.base_body: _body(rig.base_body, 1, bp, bq),
                            rig.platform_body: _body(rig.platform_body, 2, pp[i], pq[i]),
                        },
                    )
                )
            w.write_servo_state(t_end, th, [1500.0] * 4, False)
            vf = valid_fraction.get(i, 1.0)

            def summ(pos, q, vf=vf):
                return {
                    "position_m": list(pos),
                    "quat_xyzw": list(q),
                    "position_sd_m": [0.0, 0.0, 0.0],
                    "rotation_sd_rad": 0.0,
                    "valid_fraction": vf,
                }

            st = status.get(i, "settled")
            w.write_sweep_state(
                {
                    "index": index_offset + i,
                    "theta_deg": list(th),
                    "status": st,
                    "reason": "" if st == "settled" else "did not settle",
                    "attempts": 1,
                    "t_start_s": ts,
                    "t_settled_s": t_set if st == "settled" else None,
                    "t_end_s": t_end,
                    "n_samples": samples,
                    "base": summ(bp, bq),
                    "platform": summ(pp[i] + summary_shift_m, pq[i]),
                }
            )
    return path


@pytest.fixture(scope="module")
def default_sweep(tmp_path_factory):
    """The noise-free 81-state sweep, written once for the tests that only read it."""
    return write_sweep(tmp_path_factory.mktemp("sweep") / "sweep.mcap")


def test_fit_recovers_known_beta0_from_recording_json(default_sweep):
    rec = default_sweep
    r = run("fit", rec, "--structure", "full", "--json")
    assert r.exit_code == 0, r.output
    obj = json.loads(r.stdout)
    for key in (
        "beta0_regression",
        "beta1_regression",
        "beta0",
        "beta1",
        "structure",
        "r2",
        "residual_mm",
        "n_states",
    ):
        assert key in obj
    assert "cv" not in obj
    assert obj["structure"] == "full" and obj["n_states"] == 81
    np.testing.assert_allclose(obj["beta0"], true_beta0(), atol=1e-6)
    np.testing.assert_allclose(obj["beta0_regression"], true_beta0(), atol=1e-6)
    np.testing.assert_allclose(obj["beta1"], BETA1, atol=1e-4)
    assert np.array(obj["beta0"]).shape == (4, 4) and len(obj["r2"]) == 4
    assert set(obj["residual_mm"]) >= {"mean", "sd", "min", "max"}
    assert max(abs(obj["residual_mm"]["min"]), abs(obj["residual_mm"]["max"])) < 1e-4
    np.testing.assert_allclose(obj["r2"], 1.0, atol=1e-9)


def _states(obj):
    return obj["states"]


def test_fit_paper_with_cv_writes_model_with_provenance(tmp_path, default_sweep):
    import hashlib

    rec = default_sweep
    out = tmp_path / "model.toml"
    r = run("fit", rec, "--cv", "4", "--structure", "paper", "--out", out, "--json")
    assert r.exit_code == 0, r.output
    obj = json.loads(r.stdout)
    want0, want1 = fitting.symmetrise(true_beta0(), BETA1)
    assert obj["structure"] == "paper"
    np.testing.assert_allclose(obj["beta0"], want0, atol=1e-6)
    np.testing.assert_allclose(obj["beta1"], want1, atol=1e-4)
    cv = obj["cv"]
    assert cv["k"] == 4 and sum(cv["fold_sizes"]) == 81
    assert set(cv["structures"]) == {"symmetric", "paper", "full", "circulant", "uncoupled"}
    assert cv["structures"]["full"]["position_mean_mm"] < 1e-4
    assert cv["recommended"] == "full"  # the truth is coupled and not circulant

    model = load_model(out)
    np.testing.assert_allclose(model.beta0_mm_per_deg, want0, atol=1e-6)
    assert model.hsa_spacing_mm == pytest.approx(43.68)
    data = tomllib.loads(out.read_text())
    prov = data["provenance"]
    assert prov["structure"] == "paper"
    assert prov["inputs"][0]["sha256"] == hashlib.sha256(rec.read_bytes()).hexdigest()
    assert prov["states"]["used"] == 81 and "date_utc" in prov
    fit = data["fit"]
    assert fit["n_states"] == 81 and len(fit["r2"]) == 4
    assert fit["cv"]["recommended"] == "full"
    np.testing.assert_allclose(fit["beta0_regression_mm_per_deg"], true_beta0(), atol=1e-6)
    assert not list(tmp_path.glob(".model.toml.*"))  # no temp file left behind


def test_fit_report_tables(default_sweep):
    rec = default_sweep
    r = run("fit", rec, "--cv", "3", "--structure", "circulant")
    assert r.exit_code == 0, r.output
    for text in (
        "beta0,regression",
        "chosen: circulant",
        "R^2",
        "condition",
        "cond",
        "cross-validation",
        "recommended:",
        "nothing written",
    ):
        assert text in r.stdout, text


def test_bad_and_untracked_states_are_left_out_and_counted(tmp_path):
    rec = write_sweep(
        tmp_path / "sweep.mcap",
        status={3: "timeout", 7: "bad", 9: "timeout"},
        valid_fraction={10: 0.5, 11: 0.89, 12: 0.95},
    )
    r = run("fit", rec, "--structure", "full", "--json")
    assert r.exit_code == 0, r.output
    obj = json.loads(r.stdout)
    st = _states(obj)
    assert st["not_settled"] == 3 and st["low_tracking"] == 2 and st["used"] == 76
    assert st["by_status"] == {"settled": 78, "timeout": 2, "bad": 1}
    assert obj["n_states"] == 76
    np.testing.assert_allclose(obj["beta0"], true_beta0(), atol=1e-6)
    r = run("fit", rec, "--min-valid", "0.4", "--json")
    assert _states(json.loads(r.stdout))["low_tracking"] == 0


def test_resumed_sweep_settled_record_wins(tmp_path):
    # first file: states 0..49, the last ten timed out (the sweep was interrupted)
    a = write_sweep(
        tmp_path / "a.mcap", theta=GRID[:50], status={i: "timeout" for i in range(40, 50)}
    )
    # resumed: re-records 40..80
    b = write_sweep(tmp_path / "b.mcap", theta=GRID[40:], index_offset=40)
    r = run("fit", a, b, "--structure", "full", "--json")
    assert r.exit_code == 0, r.output
    obj = json.loads(r.stdout)
    st = _states(obj)
    assert st["records"] == 91 and st["duplicates_replaced"] == 10 and st["unique"] == 81
    assert st["not_settled"] == 0 and st["used"] == 81
    assert len(obj["inputs"]) == 2
    np.testing.assert_allclose(obj["beta0"], true_beta0(), atol=1e-6)
    # the other order: a settled record beats a timed-out one whichever file holds it
    # (the one merge rule, hsa_cli.sweep_pieces): the same 81 states are used
    obj = json.loads(run("fit", b, a, "--structure", "full", "--json").stdout)
    st = _states(obj)
    assert st["not_settled"] == 0 and st["used"] == 81 and st["duplicates_replaced"] == 10


def test_raw_recomputes_states_from_samples(tmp_path):
    rec = write_sweep(tmp_path / "sweep.mcap", summary_shift_m=0.002)
    summ = json.loads(run("fit", rec, "--structure", "full", "--json").stdout)
    assert np.max(np.abs(np.array(summ["beta1"]) - BETA1)) > 0.5  # the summaries are off
    r = run("fit", rec, "--structure", "full", "--raw", "--json")
    assert r.exit_code == 0, r.output
    raw = json.loads(r.stdout)
    assert raw["raw"] is True
    np.testing.assert_allclose(raw["beta0"], true_beta0(), atol=1e-6)
    np.testing.assert_allclose(raw["beta1"], BETA1, atol=1e-4)


def test_recording_without_rig_uses_config(tmp_path):
    text = load_rig().text.replace("hsa_spacing_mm = 43.68", "hsa_spacing_mm = 46.0")
    rig_path = tmp_path / "rig46.toml"
    rig_path.write_text(text)
    rig46 = Rig.from_dict(tomllib.loads(text), str(rig_path), text)
    rec = write_sweep(tmp_path / "sweep.mcap", rig=rig46, attach_rig=False)
    good = json.loads(run("fit", rec, "--config", rig_path, "--structure", "full", "--json").stdout)
    np.testing.assert_allclose(good["beta0"], true_beta0(), atol=1e-6)
    assert "rig46.toml" in good["rig"]
    wrong = json.loads(run("fit", rec, "--structure", "full", "--json").stdout)
    assert not np.allclose(wrong["beta0"], true_beta0(), atol=1e-4)


def test_recording_named_like_the_subcommand(tmp_path, monkeypatch, default_sweep):
    import shutil

    monkeypatch.chdir(tmp_path)
    shutil.copy(default_sweep, tmp_path / "hsa-length")
    r = run("fit", "./hsa-length", "--json")
    assert r.exit_code == 0, r.output
    assert json.loads(r.stdout)["n_states"] == 81
    r = run("fit", "recordings", "hsa-length", "--json")
    assert r.exit_code == 0 and json.loads(r.stdout)["structure"] == "symmetric"
    r = run("fit", "--json", str(tmp_path / "hsa-length"))  # options first, absolute path
    assert r.exit_code == 0 and json.loads(r.stdout)["n_states"] == 81


# ---------------------------------------------------------------------------------------
# Bad inputs: exit 2, one line, nothing written


def _refused(tmp_path, *args, match):
    out = tmp_path / "out" / "model.toml"
    out.parent.mkdir(exist_ok=True)
    r = run("fit", *args, "--out", out)
    assert r.exit_code == 2, r.output
    assert match in r.output, r.output
    assert "Traceback" not in r.output and len(r.output.strip().splitlines()) == 1
    assert list(out.parent.iterdir()) == []
    return r


def test_mixed_rigs_refused(tmp_path):
    text = load_rig().text.replace("us_per_deg = 0.64", "us_per_deg = 0.66", 1)
    other = Rig.from_dict(tomllib.loads(text), "other.toml", text)
    a = write_sweep(tmp_path / "a.mcap", theta=GRID[:40])
    b = write_sweep(tmp_path / "b.mcap", theta=GRID[40:], index_offset=40, rig=other)
    _refused(tmp_path, a, b, match="mixed rigs")
    _refused(tmp_path, a, b, match="servos.A.us_per_deg")


def test_same_index_other_angles_refused(tmp_path):
    a = write_sweep(tmp_path / "a.mcap", theta=GRID[:20])
    b = write_sweep(tmp_path / "b.mcap", theta=GRID[20:40])  # indices 0..19 again
    _refused(tmp_path, a, b, match="expected the files of one (resumed) sweep")


def test_too_few_states_refused(tmp_path):
    rec = write_sweep(
        tmp_path / "s.mcap", theta=GRID[:8], status={0: "bad", 1: "bad", 2: "timeout"}
    )
    _refused(tmp_path, rec, match="only 5 usable state")


def test_servo_that_never_moves_refused(tmp_path):
    rec = write_sweep(tmp_path / "s.mcap", theta=GRID[GRID[:, 2] == 90.0])
    _refused(tmp_path, rec, "--structure", "full", match="servo C never moves")


def test_all_states_lost_refused(tmp_path):
    rec = write_sweep(
        tmp_path / "s.mcap", theta=GRID[:10], valid_fraction={i: 0.1 for i in range(10)}
    )
    _refused(tmp_path, rec, match="no usable states")


def test_not_a_sweep_recording_refused(tmp_path):
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"not an mcap file at all")
    _refused(tmp_path, junk, match="junk.mcap")
    log = tmp_path / "log.mcap"
    with RecordingWriter(log, rig=load_rig(), command="test", background_flush=False) as w:
        w.write_servo_state(1.0, [0.0] * 4, [1500.0] * 4, False)
    _refused(tmp_path, log, match="no sweep-state messages")
    _refused(tmp_path, tmp_path / "missing.mcap", match="no such file")


@pytest.mark.parametrize(
    ("args", "match"),
    [
        (("--structure", "chiral"), "--structure 'chiral'"),
        (("--twist", "maybe"), "--twist 'maybe': expected one of auto, on, off"),
        (("--rigid-end", "-3"), "--rigid-end '-3': expected a length in mm (0..50) or 'auto'"),
        (("--rigid-end", "x"), "--rigid-end 'x'"),
        (("--cv", "1"), "--cv 1"),
        (("--cv", "300"), "more folds than"),
        (("--min-valid", "1.5"), "--min-valid 1.5"),
    ],
)
def test_bad_options_refused(tmp_path, args, match):
    rec = write_sweep(tmp_path / "s.mcap", theta=GRID[::5])
    _refused(tmp_path, rec, *args, match=match)


def test_out_in_missing_directory_refused(tmp_path):
    rec = write_sweep(tmp_path / "s.mcap", theta=GRID[::5])
    r = run("fit", rec, "--out", tmp_path / "nodir" / "m.toml")
    assert r.exit_code == 2 and "does not exist" in r.output
    assert not (tmp_path / "nodir").exists()


def test_fit_a_recording_made_by_import_csv(tmp_path):
    rig = load_rig()
    bp, bq, pp, pq = world_poses(GRID, true_beta0(), BETA1, rig.d_mm)
    head = (
        "time_s,theta_A_deg,theta_B_deg,theta_C_deg,theta_D_deg,base_x_mm,base_y_mm,"
        "base_z_mm,base_qx,base_qy,base_qz,base_qw,platform_x_mm,platform_y_mm,"
        "platform_z_mm,platform_qx,platform_qy,platform_qz,platform_qw,state"
    )
    lines = [head]
    for i, th in enumerate(GRID):
        for k in range(2):
            row = [1000.0 + i + 0.1 * k, *th, *(bp * 1000.0), *bq, *(pp[i] * 1000.0), *pq[i], i]
            lines.append(",".join(repr(float(v)) for v in row[:-1]) + f",{i}")
    csv_path = tmp_path / "samples.csv"
    csv_path.write_text("\n".join(lines) + "\n")
    rec = tmp_path / "imported.mcap"
    r = run("import", "csv", csv_path, "-o", rec)
    assert r.exit_code == 0, r.output
    for extra in ((), ("--raw",)):
        r = run("fit", rec, "--structure", "full", "--json", *extra)
        assert r.exit_code == 0, r.output
        obj = json.loads(r.stdout)
        assert obj["n_states"] == 81
        np.testing.assert_allclose(obj["beta0"], true_beta0(), atol=1e-6)


def test_config_overrides_attached_rig_and_says_so(tmp_path, default_sweep):
    text = load_rig().text.replace("hsa_spacing_mm = 43.68", "hsa_spacing_mm = 46.0")
    rig_path = tmp_path / "rig46.toml"
    rig_path.write_text(text)
    attached = json.loads(run("fit", default_sweep, "--structure", "full", "--json").stdout)
    np.testing.assert_allclose(attached["beta0"], true_beta0(), atol=1e-6)
    assert "attached rig.toml" in attached["rig"]
    obj = json.loads(
        run("fit", default_sweep, "--config", rig_path, "--structure", "full", "--json").stdout
    )
    # the other spacing changes the observed lengths, so the fit moves
    assert not np.allclose(obj["beta0"], true_beta0(), atol=1e-3)
    assert "rig46.toml (--config, overriding" in obj["rig"]


def test_truncated_recording_fits_the_states_it_kept(tmp_path):
    rec = write_sweep(tmp_path / "s.mcap", chunk_bytes=4096)
    data = rec.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: int(len(data) * 0.7)])
    r = run("fit", cut, "--structure", "full", "--json")
    assert r.exit_code == 0, r.output
    obj = json.loads(r.stdout)
    assert 20 < obj["n_states"] < 81
    assert "recovered" in obj["inputs"][0]
    np.testing.assert_allclose(obj["beta0"], true_beta0(), atol=1e-6)


# ---------------------------------------------------------------------------------------
# Trustworthy long runs: output policy, n of N states, the last line of --cv, folders


def _last_line(text: str) -> str:
    return [ln for ln in text.splitlines() if ln.strip()][-1]


def test_out_exists_is_kept_without_force(tmp_path, default_sweep):
    out = tmp_path / "model.toml"
    out.write_text("keep me\n")
    r = run("fit", default_sweep, "--out", out)
    assert r.exit_code == 2 and "exists (use --force" in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1
    assert out.read_text() == "keep me\n"
    r = run("fit", default_sweep, "--out", out, "--force")
    assert r.exit_code == 0, r.output
    assert load_model(out).beta0_mm_per_deg.shape == (4, 4)


def test_out_gets_umask_permissions(tmp_path, default_sweep):
    import os

    out = tmp_path / "model.toml"
    old = os.umask(0o022)
    try:
        r = run("fit", default_sweep, "--out", out)
    finally:
        os.umask(old)
    assert r.exit_code == 0, r.output
    assert out.stat().st_mode & 0o777 == 0o644  # readable by colleagues, not 0600


def test_a_folder_given_as_recording_is_named(tmp_path):
    folder = tmp_path / "sweeps"
    folder.mkdir()
    r = run("fit", folder)
    assert r.exit_code == 2
    assert f"{folder}: is a folder (expected sweep recordings .mcap" in r.stderr


def _planned(n_planned, skipped=0):
    return {"sweep_states_planned": n_planned, "sweep_states_skipped": skipped}


def test_sweep_missing_states_says_n_of_n_and_how_to_add_the_pieces(tmp_path):
    # an interrupted sweep: 81 planned, the first 30 recorded
    a = write_sweep(tmp_path / "a.mcap", theta=GRID[:30], metadata=_planned(81))
    r = run("fit", a, "--structure", "full")
    assert r.exit_code == 0, r.output
    flat = " ".join(r.stdout.split())
    assert "recorded 30 of 81 states (51 never recorded)" in flat
    assert f"hsa fit {a} RESUMED.mcap" in flat and f"--resume {a}" in flat
    obj = json.loads(run("fit", a, "--structure", "full", "--json").stdout)
    assert obj["states"]["planned"] == 81 and obj["states"]["missing"] == 51
    assert "30 of 81" in obj["coverage"]


def test_resumed_pieces_that_cover_the_plan_say_so(tmp_path):
    a = write_sweep(tmp_path / "a.mcap", theta=GRID[:30], metadata=_planned(81))
    b = write_sweep(
        tmp_path / "b.mcap", theta=GRID[30:], index_offset=30, metadata=_planned(51, skipped=30)
    )
    r = run("fit", a, b, "--structure", "full")
    assert r.exit_code == 0, r.output
    flat = " ".join(r.stdout.split())
    assert "the 2 files together cover all 81 planned states" in flat
    assert "never recorded" not in flat
    # the resumed piece alone lacks the first 30
    r = run("fit", b, "--structure", "full")
    assert "recorded 51 of 81 states (30 never recorded)" in " ".join(r.stdout.split())


def test_cv_last_line_names_the_structure_written_and_the_recommendation(tmp_path, default_sweep):
    out = tmp_path / "model.toml"
    # the truth is coupled and not circulant: the CV recommends full, --structure is paper
    r = run("fit", default_sweep, "--cv", "3", "--structure", "paper", "--out", out)
    assert r.exit_code == 0, r.output
    assert "recommended: full" in r.stdout
    last = _last_line(r.stdout)
    assert last.startswith(f"wrote the paper structure to {out}")
    assert "NOT the cross-validation's recommendation full" in last
    assert f"--structure full --out {out} --force" in last
    assert tomllib.loads(out.read_text())["provenance"]["structure"] == "paper"
    # writing the recommended one: the last line says it is the recommendation
    r = run("fit", default_sweep, "--cv", "3", "--structure", "full", "--out", out, "--force")
    last = _last_line(r.stdout)
    assert last.startswith(f"wrote the full structure to {out}")
    assert "full is the cross-validation's recommendation" in last
    obj = json.loads(run("fit", default_sweep, "--cv", "3", "--json").stdout)
    assert obj["out_structure"] is None and "NOT the cross-validation's" in obj["outcome"]


def test_real_sweep_cut_short_and_resumed(tmp_path):
    """hsa sweep on the simulated rig, then a copy of its file that keeps only the first 30
    states and the sweep's own metadata (an interrupted sweep), resumed into a second file:
    the cut file alone is n of 81, the two together cover the plan."""
    from hsa_cli.recording import read_recording

    a, b = tmp_path / "a.mcap", tmp_path / "b.mcap"
    r = run("sweep", "--rig", "sim", "--step", 90, "--log-frames", "none", "--out", a, "--json")
    assert r.exit_code == 0, r.output
    full = read_recording(a)
    assert full.metadata["sweep_states_planned"] == "81"
    cut = tmp_path / "cut.mcap"
    with RecordingWriter(
        cut,
        rig=load_rig(),
        command="cut",
        simulated=True,
        metadata={k: v for k, v in full.metadata.items() if k.startswith("sweep_")},
    ) as w:
        for st in full.sweep_states[:30]:
            w.write_sweep_state(st)
    r = run("fit", cut, "--json")
    assert r.exit_code == 0, r.output
    obj = json.loads(r.stdout)
    n = obj["states"]["unique"]
    assert 0 < n < 81 and obj["states"]["planned"] == 81
    assert f"recorded {n} of 81 states" in " ".join(r.stderr.split())
    r = run(
        "sweep",
        "--rig",
        "sim",
        "--step",
        90,
        "--log-frames",
        "none",
        "--resume",
        cut,
        "--out",
        b,
        "--json",
    )
    assert r.exit_code == 0, r.output
    r = run("fit", cut, b)
    assert r.exit_code == 0, r.output
    assert "the 2 files together cover all 81 planned states" in " ".join(r.stdout.split())


def test_out_that_is_an_input_recording_is_refused_even_with_force(tmp_path):
    rec = write_sweep(tmp_path / "s.mcap", theta=GRID[::5])
    before = rec.read_bytes()
    r = run("fit", rec, "--out", rec, "--force")
    assert r.exit_code == 2 and "is also one of the recordings" in r.stderr
    assert rec.read_bytes() == before


def test_empty_sweep_piece_is_left_out_with_a_notice(tmp_path, default_sweep):
    """A sweep killed before its first state, then resumed: `hsa fit a.mcap b.mcap` fits the
    piece with states and names the empty one (it used to refuse the whole chain)."""
    empty = tmp_path / "a.mcap"
    with RecordingWriter(
        empty,
        rig=load_rig(),
        command="hsa sweep",
        background_flush=False,
        metadata={"sweep_grid": '{"lo": 0}', "sweep_states_planned": 81},
    ) as w:
        w.write_servo_state(1.0, [0.0] * 4, [1500.0] * 4, False)
    r = run("fit", empty, default_sweep, "--json")
    assert r.exit_code == 0, r.output
    assert "a.mcap: a sweep piece with no completed state" in r.stderr
    assert json.loads(r.stdout)["states"]["used"] == 81
    r = run("fit", empty, empty)
    assert r.exit_code == 2 and "no completed sweep state in any" in r.stderr
    r = run("fit", empty)  # alone: the plain "not a sweep with states" refusal
    assert r.exit_code == 2 and "no sweep-state messages" in r.stderr


def test_model_file_and_json_are_cut_from_one_dict(tmp_path, default_sweep):
    """[fit] and [provenance] in the model file hold the --json object's values: one
    as_dict (hsa_cli.fit_output.FitOutcome) serves both."""
    from hsa_cli.fit_output import FIT_KEYS, PROVENANCE_KEYS, toml_safe

    out = tmp_path / "model.toml"
    r = run("fit", default_sweep, "--cv", "3", "--out", out, "--json")
    assert r.exit_code == 0, r.output
    obj = json.loads(r.stdout)
    data = tomllib.loads(out.read_text())
    assert set(data["fit"]) == {k for k in FIT_KEYS if obj.get(k) is not None}
    for k in data["fit"]:
        assert (
            data["fit"][k] == pytest.approx(toml_safe(obj[k]), nan_ok=True)
            if isinstance(obj[k], float)
            else data["fit"][k] == toml_safe(obj[k])
        ), k
    prov = data["provenance"]
    assert set(prov) == set(PROVENANCE_KEYS)
    for k in ("structure", "rigid_end_mm", "rig", "min_valid_fraction", "inputs", "states"):
        assert prov[k] == toml_safe(obj[k]), k
    assert prov["from_raw_samples"] is obj["raw"] is False
    assert prov["twist"] is obj["twist"]["on"]
    # the coefficients: {name: {value, se}} in both
    assert data["fit"]["coefficients"] == obj["coefficients"]
    assert set(obj["structures"]["symmetric"]) >= {
        "r2",
        "residual_mm",
        "condition_number",
        "n_params",
        "coefficients",
    }


# ---------------------------------------------------------------------------------------
# creep (--creep auto|off|SECONDS) and what the report stands on (issue 15)


@pytest.fixture(scope="module")
def twin_sweeps(tmp_path_factory):
    """The simulated rig's 16-state sweep, with every frame and with none."""
    folder = tmp_path_factory.mktemp("twin")
    paths = {}
    for frames in ("all", "none", "window"):
        p = folder / f"sweep_{frames}.mcap"
        r = run("sweep", "--rig", "sim", "--step", "180", "--log-frames", frames, "-o", p, "-q")
        assert r.exit_code == 0, r.output
        paths[frames] = p
    return paths


def test_creep_auto_estimates_the_twins_tau_and_writes_it(tmp_path, twin_sweeps):
    import tomllib

    out = tmp_path / "m.toml"
    r = run("fit", twin_sweeps["all"], "--structure", "uncoupled", "-o", out, "--json")
    assert r.exit_code == 0, r.output
    c = json.loads(r.stdout)["creep"]
    assert c["mode"] == "auto" and c["applied"] is True
    est = c["estimate"]
    assert est["n_states"] == 15 and est["n_used"] >= 12  # what the estimate stands on
    assert est["se_s"] > 0 and c["tau_s"] == est["tau_s"]
    assert abs(c["tau_s"] - 0.3) < max(4 * est["se_s"], 0.01)  # the twin's tau
    data = tomllib.loads(out.read_text())
    assert data["creep"] == {"tau_s": c["tau_s"]}
    assert data["fit"]["creep"]["estimate"]["n_used"] == est["n_used"]
    r = run("fit", twin_sweeps["all"], "--structure", "uncoupled")
    line = next(x for x in r.stdout.splitlines() if x.startswith("creep:"))
    assert f"median of {est['n_used']} of 15 states" in line and "+-" in line


def test_creep_without_frames_is_left_off_and_said(tmp_path, twin_sweeps):
    out = tmp_path / "m.toml"
    r = run("fit", twin_sweeps["none"], "--structure", "uncoupled", "-o", out, "--json")
    assert r.exit_code == 0, r.output
    c = json.loads(r.stdout)["creep"]
    assert c["tau_s"] is None and c["applied"] is False
    assert "no mocap frames (--log-frames none)" in c["reason"]
    assert "no mocap frames" in r.stderr  # said on stderr with --json
    assert "[creep]" not in out.read_text().split("[provenance]")[0]
    r = run("fit", twin_sweeps["none"], "--structure", "uncoupled")
    assert "creep: off (not estimated: the sweep recordings have no mocap frames" in r.stdout


def test_creep_with_record_windows_only_is_left_off_and_said(twin_sweeps):
    r = run("fit", twin_sweeps["window"], "--structure", "uncoupled", "--json")
    assert r.exit_code == 0, r.output
    c = json.loads(r.stdout)["creep"]
    assert c["tau_s"] is None and "only each state's record window" in c["reason"]


def test_creep_off_and_set(tmp_path, twin_sweeps):
    from hsa_cli.model import load_model

    r = run("fit", twin_sweeps["all"], "-s", "uncoupled", "--creep", "off", "-o", tmp_path / "a")
    assert r.exit_code == 0, r.output
    assert load_model(tmp_path / "a").creep_tau_s is None
    assert "creep: off (--creep off)" in r.stdout
    r = run("fit", twin_sweeps["none"], "-s", "uncoupled", "--creep", "0.5", "-o", tmp_path / "b")
    assert r.exit_code == 0, r.output
    assert load_model(tmp_path / "b").creep_tau_s == 0.5
    assert "creep: tau = 0.5 s (--creep 0.5 (set, not estimated))" in r.stdout


@pytest.mark.parametrize("value", ["x", "-1", "61", "nan", "inf"])
def test_bad_creep_option_is_one_line(tmp_path, value):
    r = run("fit", tmp_path / "none.mcap", "--creep", value)
    assert r.exit_code == 2
    assert f"--creep {value!r}: expected auto, off or a time constant in seconds" in r.stderr
    assert "Traceback" not in r.output


def test_report_says_how_many_states_and_the_standard_errors(default_sweep):
    """Issue 15: the fit report says how many states it stands on and the uncertainty (SE)
    of every coefficient, in the human report and in --json."""
    r = run("fit", default_sweep, "--structure", "symmetric", "--twist", "off")
    assert r.exit_code == 0, r.output
    text = " ".join(r.stdout.split())  # table titles wrap at the terminal's width
    assert "fit per HSA on 81 states" in text
    assert "coefficients and standard errors (mm, deg; 81 states, 7 parameters)" in text
    r = run("fit", default_sweep, "--structure", "symmetric", "--twist", "off", "--json")
    obj = json.loads(r.stdout)
    assert obj["n_states"] == 81 and obj["states"]["used"] == 81
    assert set(obj["coefficients"]) == {
        "g_s",
        "g_a",
        "g_d",
        *(f"beta1_{n}" for n in "ABCD"),
    }
    for v in obj["coefficients"].values():
        assert set(v) == {"value", "se"} and v["se"] is not None and v["se"] >= 0


def test_state_pose_estimate_or_mean(tmp_path, twin_sweeps):
    """--state-pose passes through to gather_states: the sweep's predictive-settle estimate
    (the default) or the plain window mean; the choice is in --json and [provenance]."""
    import tomllib

    sweep = twin_sweeps["none"]
    got = {}
    for args in ([], ["--state-pose", "estimate"], ["--state-pose", "mean"]):
        out = tmp_path / f"m{len(got)}.toml"
        r = run("fit", sweep, "-s", "uncoupled", *args, "-o", out, "--json")
        assert r.exit_code == 0, r.output
        obj = json.loads(r.stdout)
        got[tuple(args)] = obj
        assert tomllib.loads(out.read_text())["provenance"]["state_pose"] == obj["state_pose"]
    default, est, mean = got.values()
    assert default["state_pose"] == est["state_pose"] == "estimate"
    assert mean["state_pose"] == "mean"
    assert default["coefficients"] == est["coefficients"]
    # the summaries' estimate and window mean differ (the sweep settled by the model)
    assert mean["coefficients"]["alpha0"] != est["coefficients"]["alpha0"]
    r = run("fit", sweep, "--state-pose", "median")
    assert r.exit_code == 2 and "--state-pose 'median': expected one of estimate, mean" in r.stderr
    r = run("fit", sweep, "-s", "uncoupled", "--state-pose", "mean")
    assert "state poses: the plain mean over each record window" in " ".join(r.stdout.split())
