"""`hsa demo`: the whole workflow on the simulated rig, on a coarse grid to stay quick."""

from __future__ import annotations

import numpy as np
import pytest
from typer.testing import CliRunner

from hsa_cli.cli import demo
from hsa_cli.cli.app import app
from hsa_cli.evaluation_run import run_evaluation
from hsa_cli.model import load_model, load_rig
from hsa_cli.recording import read_recording

runner = CliRunner()


def test_demo_runs_every_step_and_leaves_its_files(tmp_path):
    out = tmp_path / "demo"
    r = runner.invoke(
        app, ["demo", "--out", str(out), "--step", "90", "--speeds", "30"], env={"COLUMNS": "200"}
    )
    assert r.exit_code == 0, r.output
    for step in ("calibrate", "sweep", "fit", "play", "evaluate"):
        assert f"$ hsa {step}" in r.stdout
    assert "skipped" not in r.stdout
    # the default and the paper structure, each fitted into its own file
    assert "--structure paper" in r.stdout and "$ hsa play twist" in r.stdout
    paper = load_model(out / "model_paper.toml")
    default = load_model(out / "model.toml")
    assert paper.structure == "paper" and not paper.has_twist
    assert default.structure == "symmetric"
    assert (out / "twist" / "twist_30rpm.mcap").is_file()
    # both evaluated on the held-out plays, the files named in the tables
    assert (
        sum("--compare" in ln for ln in r.stdout.splitlines() if ln.startswith("$ ")) == 2
        and "compare_1: model_paper.toml" in r.stdout
    )
    # ... ending with one comparison table whose numbers are evaluate's
    tail = r.stdout[r.stdout.index("Held-out plays: default vs paper structure") :]
    rows = demo.comparison_rows(
        [
            (
                label,
                run_evaluation(
                    [out / folder],
                    out / "model.toml",
                    "uncoupled",
                    out / "rig.toml",
                    2.0,
                    0.0,
                    compare=[out / "model_paper.toml"],
                )[0],
            )
            for label, folder in (("composite", "plays"), ("twist", "twist"))
        ]
    )
    for row in rows:
        line = next(ln for ln in tail.splitlines() if ln.strip().startswith(row["plays"]))
        assert f"{row['default']['position_error_mm']:.2f}" in line
        assert f"{row['paper']['position_error_mm']:.2f}" in line
        assert f"{row['default_over_paper']:.2f}" in line
        assert row["default_over_paper"] == pytest.approx(
            row["default"]["position_error_mm"] / row["paper"]["position_error_mm"]
        )
    # the calibration rewrote the demo's own rig copy, away from the nominal defaults
    rig = load_rig(out / "rig.toml")
    nominal = load_rig()
    assert any(
        abs(a.pulse_at_0deg_us - b.pulse_at_0deg_us) > 0.05
        for a, b in zip(rig.servos, nominal.servos, strict=True)
    )
    sweep = read_recording(out / "sweep.mcap")
    assert len(sweep.sweep_states) == 3**4
    assert sweep.metadata.get("simulated") in ("true", True)
    model = load_model(out / "model.toml")
    assert not np.allclose(model.beta0_mm_per_deg, np.diag(np.diag(model.beta0_mm_per_deg)))
    assert (out / "plays" / "composite_30rpm.mcap").is_file()
    assert "baseline" in r.stdout and "position" in r.stdout


def test_demo_refuses_a_non_empty_folder(tmp_path):
    (tmp_path / "x").write_text("keep me")
    r = runner.invoke(app, ["demo", "--out", str(tmp_path)])
    assert r.exit_code == 2 and "folder is not empty" in r.stderr
    assert (tmp_path / "x").read_text() == "keep me"


def test_a_step_that_is_not_built_is_skipped_and_said(tmp_path, monkeypatch):
    calls = []

    class Root:
        commands = {"calibrate": object()}

        def main(self, args, **kw):
            calls.append(args[0])
            return 0

    ran, why = demo._run_step(Root(), "x", ["sweep", "--rig", "sim"])
    assert not ran and "`hsa sweep` is not built" in why and calls == []
    ran, _ = demo._run_step(Root(), "x", ["calibrate"])
    assert ran and calls == ["calibrate"]


def test_demo_out_a_file_is_one_line_not_a_traceback(tmp_path):
    f = tmp_path / "notes.txt"
    f.write_text("keep me")
    r = runner.invoke(app, ["demo", "--out", str(f), "--step", "90", "--speeds", "30"])
    assert r.exit_code == 2, r.output
    assert "not a folder" in r.stderr and isinstance(r.exception, SystemExit)
    assert len(r.stderr.strip().splitlines()) == 1 and "Traceback" not in r.output
    assert f.read_text() == "keep me"


def test_demo_out_parent_must_exist(tmp_path):
    r = runner.invoke(app, ["demo", "--out", str(tmp_path / "no" / "demo")])
    assert r.exit_code == 2 and "does not exist" in r.stderr
    assert not (tmp_path / "no").exists()


def test_demo_quiet_prints_only_the_summary_and_force_redoes_a_folder(tmp_path, monkeypatch):
    # without the twisting trajectory the demo compares on the composite plays only
    monkeypatch.setattr(demo, "trajectory_available", lambda name: False)
    out = tmp_path / "demo"
    r = runner.invoke(
        app,
        ["demo", "-q", "--out", str(out), "--step", "90", "--speeds", "30"],
        env={"COLUMNS": "200"},
    )
    assert r.exit_code == 0, r.output
    assert "$ hsa" not in r.stdout and "estimated - observed" not in r.stdout  # no step output
    assert "no 'twist' trajectory" in r.stderr and not (out / "twist").exists()
    summary = r.stdout[r.stdout.index("Held-out plays") :].splitlines()
    rows = [ln.split()[0] for ln in summary if ln.split()[:1] in (["composite"], ["twist"])]
    assert rows == ["composite"]
    lines = [ln for ln in r.stdout.splitlines() if ln.strip()]
    assert len(lines) <= 10 and "demo finished" in r.stdout and str(out) in r.stdout
    first = (out / "model.toml").read_text()
    # again into the same folder: refused without --force, redone with it
    r = runner.invoke(app, ["demo", "-q", "--out", str(out), "--step", "90", "--speeds", "30"])
    assert r.exit_code == 2 and "--force" in r.stderr
    assert (out / "model.toml").read_text() == first
    r = runner.invoke(
        app, ["demo", "-q", "--force", "--out", str(out), "--step", "90", "--speeds", "30"]
    )
    assert r.exit_code == 0, r.output
    assert (out / "model.toml").is_file() and (out / "plays" / "composite_30rpm.mcap").is_file()


def test_sigterm_stops_the_demo_with_the_signal_status(tmp_path):
    """A real SIGTERM to `hsa demo` in a subprocess: the running step stops, the demo exits
    143 (128 + SIGTERM) with one "stopped by SIGTERM" line, no traceback and no second
    error of its own; the files so far stay."""
    import signal
    import subprocess
    import sys
    import time

    out = tmp_path / "demo"
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "hsa_cli",
            "demo",
            "-q",
            "--out",
            str(out),
            "--step",
            "60",
            "--speeds",
            "30",
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        cwd=tmp_path,
    )
    sweep = out / "sweep.mcap"
    # Poll until the sweep has flushed its first chunk of states (at most two minutes): a
    # sweep stopped before its first state leaves no file at all (by design), so a signal
    # right after the header (written at once) would make this test racy on a slow machine.
    start_size = None
    for _ in range(2400):
        if proc.poll() is not None:
            break
        size = sweep.stat().st_size if sweep.exists() else 0
        if size and start_size is None:
            start_size = size
        if start_size is not None and size > start_size:
            break
        time.sleep(0.05)
    assert proc.poll() is None, proc.communicate()
    proc.send_signal(signal.SIGTERM)
    stdout, stderr = proc.communicate(timeout=120)
    assert proc.returncode == 128 + signal.SIGTERM, (stdout, stderr)
    assert stderr.count("stopped by SIGTERM") == 1 and "Traceback" not in stderr
    assert "failed with exit code" not in stderr and "demo stopped during" in stderr
    assert (out / "rig.toml").is_file() and sweep.is_file()


def test_comparison_table_fits_80_columns_without_cutting_labels():
    """The demo's last table, as a lab terminal shows it: no label cut to "composi…"."""
    import io

    from rich.console import Console

    from hsa_cli.cli.demo import comparison_table

    def side(name, pos, yaw=None):
        return {"name": name, "position_error_mm": pos, "yaw_error_rmse_deg": yaw}

    rows = [
        {
            "plays": plays,
            "n_samples": 8176,
            "default": side("model.toml", 1.26, 0.09),
            "paper": side("model_paper.toml", 2.08, 1.36),
            "uncoupled": side("uncoupled", 4.93),
            "default_over_paper": 0.61,
        }
        for plays in ("composite", "twist")
    ]
    buf = io.StringIO()
    Console(file=buf, width=80).print(comparison_table(rows))
    text = buf.getvalue()
    assert "…" not in text
    assert "composite" in text and "uncoupled" in text and "default" in text
