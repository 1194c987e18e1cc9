"""`hsa merge`: fit equivalence with the pieces, evaluate on a merged take + servo log,
overlap refusal, the output policy."""

from __future__ import annotations

import json

import numpy as np
from typer.testing import CliRunner

from hsa_cli.cli.app import app
from hsa_cli.mocap import MocapFrame
from hsa_cli.model import load_rig
from hsa_cli.recording import RecordingWriter, read_recording
from tests.cli.test_evaluate import TRUTH, write_run
from tests.cli.test_fit import BETA1, GRID, _body, true_beta0, world_poses, write_sweep

runner = CliRunner()


def run(*args):
    return runner.invoke(app, [str(a) for a in args])


# what necessarily differs between `hsa fit A B` and `hsa fit ALL`: the files named, and
# the counts of raw /sweep/state records (ALL holds the replaced ones on another topic).
_NAMES = {"inputs", "rig", "coverage", "states", "outcome"}


def _same_fit(pieces, merged, *, overlapping_times=False):
    """``overlapping_times``: the pieces were recorded over the same times (synthetic), so
    a state's rest in the merged file runs into the other piece's frames and the creep
    decay windows differ; only whether creep is on is compared then."""
    assert set(pieces) == set(merged)
    names = _NAMES | {"creep"} if overlapping_times else _NAMES
    for key in set(pieces) - names:
        assert pieces[key] == merged[key], key
    if overlapping_times and "creep" in pieces:
        assert pieces["creep"]["mode"] == merged["creep"]["mode"]
        assert pieces["creep"].get("on") == merged["creep"].get("on")
    a, b = dict(pieces["states"]), dict(merged["states"])
    assert b["records"] == a["records"] - a["duplicates_replaced"]
    assert b["duplicates_replaced"] == 0
    for key in ("records", "duplicates_replaced"):
        a.pop(key), b.pop(key)
    assert a == b


def sweep_piece(path, first, last, t0, timeout=(), metadata=None, samples=6):
    """States first..last-1 of GRID recorded from epoch ``t0`` on, as a resumed sweep's
    piece is (after the piece before it): per state a move (the platform creeping towards
    its pose), settled samples, the servo state and the hsa.SweepState summary."""
    rig = load_rig()
    bp, bq, pp, pq = world_poses(GRID, true_beta0(), BETA1, rig.d_mm)
    frame = 0
    with RecordingWriter(
        path, rig=rig, command="test sweep", metadata=metadata or {}, background_flush=False
    ) as w:
        for k, idx in enumerate(range(first, last)):
            ts = t0 + 2.0 * k
            t_set = ts + 0.5
            for j in range(samples):
                frame += 1
                tj = ts + 0.1 * (j + 1)
                creep = 0.001 * np.exp(-j / 2.0)  # m, decaying after the move
                w.write_mocap_frame(
                    MocapFrame(
                        frame,
                        tj - t0,
                        tj,
                        {
                            rig.base_body: _body(rig.base_body, 1, bp, bq),
                            rig.platform_body: _body(
                                rig.platform_body, 2, pp[idx] + [0.0, 0.0, creep], pq[idx]
                            ),
                        },
                    )
                )
            t_end = ts + 0.1 * samples
            w.write_servo_state(t_end, GRID[idx], [1500.0] * 4, False)
            status = "timeout" if idx in timeout else "settled"
            summ = {"position_sd_m": [0.0] * 3, "rotation_sd_rad": 0.0, "valid_fraction": 1.0}
            w.write_sweep_state(
                {
                    "index": idx,
                    "theta_deg": list(GRID[idx]),
                    "status": status,
                    "reason": "",
                    "attempts": 1,
                    "t_start_s": ts,
                    "t_settled_s": t_set if status == "settled" else None,
                    "t_end_s": t_end,
                    "n_samples": samples,
                    "base": {**summ, "position_m": list(bp), "quat_xyzw": list(bq)},
                    "platform": {**summ, "position_m": list(pp[idx]), "quat_xyzw": list(pq[idx])},
                }
            )
    return path


def test_fit_of_the_merged_file_is_the_fit_of_the_pieces(tmp_path):
    """An interrupted sweep (its last ten states timed out) resumed into a second file that
    re-records them: `hsa fit ALL.mcap` is `hsa fit a.mcap b.mcap`, from the summaries and
    from the raw samples (--raw), in either order of the pieces."""
    t0 = 1_700_000_000.0
    a = sweep_piece(
        tmp_path / "a.mcap", 0, 50, t0, timeout=range(40, 50), metadata={"sweep_states_planned": 81}
    )
    b = sweep_piece(
        tmp_path / "b.mcap",
        40,
        81,
        t0 + 200.0,
        metadata={"sweep_states_planned": 41, "sweep_states_skipped": 40},
    )
    out = tmp_path / "all.mcap"
    r = run("merge", a, b, "-o", out)
    assert r.exit_code == 0, r.output
    assert "81 sweep states from 2 piece(s) (10 re-recorded state(s) replaced" in " ".join(
        r.stdout.split()
    )
    assert "81 of 81 planned states" in " ".join(r.stdout.split())
    for extra in ([], ["--raw"], ["--structure", "full"]):
        pieces = json.loads(run("fit", a, b, "--json", *extra).stdout)
        merged = json.loads(run("fit", out, "--json", *extra).stdout)
        _same_fit(pieces, merged)
        assert merged["states"]["planned"] == 81 and merged["states"]["missing"] == 0
    # the other order: the settled records still beat the later timeouts (a settled state
    # wins whichever piece holds it), in the pieces and in the merged file
    out2 = tmp_path / "ba.mcap"
    assert run("merge", b, a, "-o", out2).exit_code == 0
    pieces = json.loads(run("fit", b, a, "--json").stdout)
    merged = json.loads(run("fit", out2, "--json").stdout)
    _same_fit(pieces, merged)
    assert merged["states"]["not_settled"] == pieces["states"]["not_settled"] == 0


def test_interrupted_piece_is_flagged_like_the_fit_does(tmp_path):
    a = write_sweep(tmp_path / "a.mcap", theta=GRID[:40], chunk_bytes=4096)
    data = a.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: int(len(data) * 0.7)])
    b = write_sweep(tmp_path / "b.mcap", theta=GRID[30:], index_offset=30)
    out = tmp_path / "all.mcap"
    r = run("merge", cut, b, "-o", out)
    assert r.exit_code == 0, r.output
    flat = " ".join(r.stderr.split())
    assert f"note: {cut}: recovered" in flat and "merged the messages it kept" in flat
    fit = json.loads(run("fit", cut, b, "--json").stdout)
    assert "recovered" in fit["inputs"][0]  # what the fit says of the piece...
    src = json.loads(read_recording(out).metadata["merged_from"])
    assert src[0]["recovered"] == fit["inputs"][0]["recovered"]  # ...the merge records
    _same_fit(fit, json.loads(run("fit", out, "--json").stdout), overlapping_times=True)


def test_take_and_servo_log_merge_into_one_evaluable_recording(tmp_path):
    """A mocap-only recording (as `hsa import motive` makes) and a servo log of the same
    run: merged, `hsa evaluate` reads both together and gives what it gives for the run
    recorded in one file."""
    truth_model = tmp_path / "truth.toml"
    truth_model.write_text(TRUTH.to_toml("synthetic truth"))
    whole = tmp_path / "whole.mcap"
    write_run(whole)
    take = tmp_path / "take.mcap"
    write_run(take, servo=False)
    servo = tmp_path / "servo.mcap"
    write_run(servo, bodies=())
    out = tmp_path / "merged.mcap"
    r = run("evaluate", servo, "--model", truth_model, "--json")
    assert r.exit_code != 0  # no poses: not evaluable alone
    r = run("merge", take, servo, "-o", out, "--json")
    assert r.exit_code == 0, r.output
    obj = json.loads(r.stdout)
    assert obj["sweep"] is None and obj["topics"]["/servo/state"] > 0
    e_whole = json.loads(run("evaluate", whole, "--model", truth_model, "--json").stdout)
    r = run("evaluate", out, "--model", truth_model, "--json")
    assert r.exit_code == 0, r.output
    e_merged = json.loads(r.stdout)

    def numbers(obj):
        if isinstance(obj, dict):
            return {
                k: numbers(v) for k, v in obj.items() if k not in ("path", "input", "file", "name")
            }
        if isinstance(obj, list):
            return [numbers(v) for v in obj]
        return obj

    flat_w = json.dumps(numbers(e_whole), sort_keys=True).replace(str(whole), "X")
    flat_m = json.dumps(numbers(e_merged), sort_keys=True).replace(str(out), "X")
    assert flat_w == flat_m


def test_overlapping_topic_is_refused_in_one_line(tmp_path):
    a = tmp_path / "a.mcap"
    write_run(a)
    b = tmp_path / "b.mcap"
    write_run(b, start_s=2.0)
    out = tmp_path / "all.mcap"
    r = run("merge", a, b, "-o", out)
    assert r.exit_code == 2
    assert len(r.stderr.strip().splitlines()) == 1 and "overlapping times" in r.stderr
    assert "Traceback" not in r.output and not out.exists()
    # one run after the other: one longer recording
    c = tmp_path / "c.mcap"
    write_run(c, start_s=10.0)
    assert run("merge", a, c, "-o", out).exit_code == 0
    rec = read_recording(out)
    t = rec.pose("platform").time_s
    assert np.all(np.diff(t) > 0) and len(t) == 2 * len(read_recording(a).pose("platform"))


def test_existing_output_needs_force(tmp_path):
    a = tmp_path / "a.mcap"
    write_run(a, servo=False, duration_s=0.5)
    b = tmp_path / "b.mcap"
    write_run(b, bodies=(), duration_s=0.5)
    out = tmp_path / "all.mcap"
    out.write_bytes(b"keep me")
    r = run("merge", a, b, "-o", out)
    assert r.exit_code == 2 and "exists (use --force" in r.stderr
    assert out.read_bytes() == b"keep me"
    r = run("merge", a, b, "-o", out, "--force")
    assert r.exit_code == 0, r.output
    assert read_recording(out).metadata["merged"] == "true"
    r = run("info", out)
    assert r.exit_code == 0 and "merged_from" in r.stdout
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]  # no temp left


def test_bad_arguments_are_one_line(tmp_path):
    a = tmp_path / "a.mcap"
    write_run(a, duration_s=0.2)
    for args, match in (
        ([a], "expected two or more"),
        ([a, tmp_path / "missing.mcap"], "no such file"),
        ([a, tmp_path], "is a folder"),
    ):
        r = run("merge", *args, "-o", tmp_path / "out.mcap")
        assert r.exit_code == 2, r.output
        assert match in r.stderr and len(r.stderr.strip().splitlines()) == 1
    (tmp_path / "junk.mcap").write_text("not mcap")
    r = run("merge", a, tmp_path / "junk.mcap", "-o", tmp_path / "out.mcap")
    assert r.exit_code == 2 and "not an MCAP file" in r.stderr
    assert not (tmp_path / "out.mcap").exists()


def test_a_motive_take_and_a_log_with_poses_point_to_import_motive_servo(tmp_path):
    """A Motive take (hsa import motive) and a play log that has poses of its own over the
    same times: refused in one line that names the command doing what was meant."""
    from tests.cli.test_evaluate import T0
    from tests.cli.test_import_motive import V121

    take = tmp_path / "take.mcap"  # its bodies are named base and platform
    r = run("import", "motive", V121, "-o", take, "--start", T0)
    assert r.exit_code == 0, r.output
    log = tmp_path / "play.mcap"
    write_run(log)
    out = tmp_path / "all.mcap"
    r = run("merge", take, log, "-o", out)
    assert r.exit_code == 2 and not out.exists()
    err = r.stderr.strip()
    assert len(err.splitlines()) == 1 and "overlapping times" in err, err
    assert err.endswith(
        f"(a Motive take and a log that has poses of its own: hsa import motive TAKE.csv "
        f"--servo {log} takes the log's servo angles)"
    )
    # two hsa logs: no such hint
    other = tmp_path / "other.mcap"
    write_run(other, start_s=2.0)
    r = run("merge", log, other, "-o", out)
    assert r.exit_code == 2 and "import motive" not in r.stderr
