"""`hsa import motive`: a Motive take becomes a recording that info, export csv and evaluate
read; one-line errors; `hsa import csv` points Motive files here."""

from __future__ import annotations

import json
from datetime import UTC, datetime
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from hsa_cli.cli.app import COMMANDS, app
from hsa_cli.recording import RecordingWriter, read_recording

DATA = Path(__file__).resolve().parents[1] / "data" / "motive"
V123 = DATA / "take_v123_meters.csv"
V121 = DATA / "take_v121_millimeters.csv"
V124 = DATA / "take_v124_centimeters.csv"
MAP = "HSA_Base=base,HSA_Top=platform"

runner = CliRunner()


def run(*argv: str):
    return runner.invoke(app, [str(a) for a in argv])


def one_line_error(res, *needles: str) -> None:
    assert res.exit_code == 2, res.output
    err = res.stderr.strip()
    assert len(err.splitlines()) == 1 and err.startswith("error: "), err
    assert "Traceback" not in res.output
    for n in needles:
        assert n in err, err


def test_import_v123_bodies_time_base_and_metadata(tmp_path) -> None:
    out = tmp_path / "take.mcap"
    res = run("import", "motive", V123, "-o", out, "--bodies", MAP, "--utc-offset", "+01:00")
    assert res.exit_code == 0, res.output
    assert "10 frames" in res.stdout and "platform (Motive 'HSA_Top'): 2 untracked" in res.stdout
    notes = res.stderr.strip().splitlines()
    assert notes == [
        "note: left out 14 column(s) that are not rigid-body poses (6 Marker, 8 Rigid Body Marker)"
    ]
    start = datetime(2026, 12, 17, 13, 41, 7, 512000, tzinfo=UTC).timestamp()
    with read_recording(out) as rec:
        assert rec.bodies() == ["base", "platform"]
        plat, base = rec.pose("platform"), rec.pose("base")
        np.testing.assert_allclose(plat.time_s, start + np.arange(10) / 120.0, atol=2e-6)
        np.testing.assert_allclose(plat.motive_time_s, np.arange(10) / 120.0, atol=1e-6)
        np.testing.assert_array_equal(plat.frame_number, np.arange(10))
        np.testing.assert_array_equal(plat.tracking_valid, [True] * 4 + [False] * 2 + [True] * 4)
        assert base.tracking_valid.all()
        # an untracked sample is written like the recorder writes one: origin, identity
        np.testing.assert_allclose(plat.position_m[4], 0.0)
        np.testing.assert_allclose(plat.quat_xyzw[4], [0, 0, 0, 1])
        np.testing.assert_allclose(plat.position_m[9], [0.013201, 0.170770, 0.000195])
        np.testing.assert_allclose(base.mean_error_m, 0.000142)
        m = rec.metadata
        assert m["source"] == "motive csv import"
        assert m["motive_take_name"] == "hsa_sweep_003"
        assert m["motive_format_version"] == "1.23"
        assert m["motive_length_units"] == "Meters"
        assert m["motive_capture_start_time"] == "2026-12-17 02.41.07.512 PM"
        assert m["start_utc"] == "2026-12-17T13:41:07.512000+00:00"
        assert m["utc_offset"] == "+01:00"
        assert json.loads(m["bodies"]) == {"base": "HSA_Base", "platform": "HSA_Top"}
        assert json.loads(m["motive_header"])["Export Frame Rate"] == "120.000000"
        assert rec.rig_toml  # the rig is attached like every hsa recording
        assert len(rec.servo_state) == 0


def test_bodies_keep_their_names_without_mapping(tmp_path) -> None:
    out = tmp_path / "take.mcap"
    res = run("import", "motive", V124, "-o", out, "--json", "--start", "1800000000")
    assert res.exit_code == 0, res.output
    r = json.loads(res.stdout)
    assert r["bodies"] == {"RB Platform": "RB Platform"} and r["frames"] == 4
    assert r["rig_bodies_missing"] == ["base", "platform"]
    assert r["ignored_columns"] == {"TimeCode": 1}
    with read_recording(out) as rec:
        assert rec.bodies() == ["RB Platform"]
        p = rec.pose("RB Platform")
        np.testing.assert_allclose(p.time_s, 1800000000 + np.array([0, 0.02, 0.04, 0.06]))
        np.testing.assert_allclose(p.position_m[:, 1], [0.17122, 0.17132, 0.17142, 0.17152])
        # exported at half the capture rate: Motive's frames 0 2 4 6 are frames 0..3 here
        np.testing.assert_array_equal(p.frame_number, [0, 1, 2, 3])
        assert rec.metadata["motive_frame_step"] == "2"
        assert rec.metadata["utc_offset"] == "from --start"
    res = run("info", out, "--json")
    assert res.exit_code == 0, res.output
    (body,) = json.loads(res.stdout)["bodies"]
    assert body["frames_missing"] == 0 and body["dropouts"] == 0  # no made-up dropouts


def test_round_trip_through_export_csv_and_info(tmp_path) -> None:
    out = tmp_path / "take.mcap"
    res = run("import", "motive", V121, "-o", out, "--utc-offset", "Z")
    assert res.exit_code == 0, res.output
    assert res.stderr == ""  # no markers, bodies named as the rig wants: no notes
    csv_path = tmp_path / "take.csv"
    res = run("export", "csv", out, "-o", csv_path, "--json")
    assert res.exit_code == 0, res.output
    r = json.loads(res.stdout)
    assert r["rows"] == 4 and r["left_out"]["not_tracked"] == 2  # one occlusion each
    rows = [ln.split(",") for ln in csv_path.read_text().splitlines()[1:]]
    start = datetime(2025, 3, 4, 11, 58, 40, 20000, tzinfo=UTC).timestamp()
    t = np.array([float(r[0]) for r in rows])
    np.testing.assert_allclose(t - start, np.array([600, 601, 604, 605]) / 240.0, atol=2e-6)
    # millimetres in the file, millimetres in the samples table, metres in between
    assert rows[0][5:8] == ["-4.512000", "38.221000", "12.900300"]
    assert rows[1][12:15] == ["-4.412000", "160.201000", "12.600300"]
    assert rows[0][8:12] == ["0.000000000", "0.000000000", "0.000000000", "1.000000000"]
    res = run("info", out, "--json")
    assert res.exit_code == 0, res.output
    info = json.loads(res.stdout)
    text = json.dumps(info)
    assert "platform" in text and "motive csv import" in text
    res = run("info", out)
    assert res.exit_code == 0 and "untracked" in res.stdout


def _servo_log(path: Path, t0: float, t1: float) -> Path:
    """An hsa recording with servo angles only (hsa log --port without mocap)."""
    from hsa_cli.model import load_rig

    rig = load_rig(None)
    with RecordingWriter(path, rig=rig, command="test servo log", background_flush=False) as w:
        for k, t in enumerate(np.arange(t0, t1, 0.01)):
            theta = np.full(4, 30.0 + 0.1 * k)
            pulses = [
                s.pulse_from_theta(np.array([v]))[0] for s, v in zip(rig.servos, theta, strict=True)
            ]
            w.write_servo_state(float(t), theta, pulses, k > 0)
        w.write_servo_targets(t0, np.full(4, 30.0), pulses, 15.0)
    return path


def test_with_servo_log_evaluate_reads_it(tmp_path) -> None:
    start = 1_800_000_000.0
    log = _servo_log(tmp_path / "servo.mcap", start + 2.0, start + 3.0)
    out = tmp_path / "run.mcap"
    res = run("import", "motive", V121, "-o", out, "--start", str(start), "--servo", log, "--json")
    assert res.exit_code == 0, res.output
    assert json.loads(res.stdout)["servo_states"] == 100
    with read_recording(out) as rec:
        assert len(rec.servo_state) == 100 and len(rec.servo_targets) == 1
        assert rec.metadata["servo_from"] == str(log)
        assert rec.servo_targets.speed_rpm[0] == 15.0
    res = run("evaluate", out, "--json")
    assert res.exit_code == 0, res.output
    r = json.loads(res.stdout)
    assert r["models"]["model"]["n_samples"] == 4  # the frames with both bodies tracked
    # a log of another time (wrong zone): refused, naming both spans
    late = _servo_log(tmp_path / "late.mcap", start + 3600.0, start + 3601.0)
    res = run("import", "motive", V121, "-o", tmp_path / "x.mcap", "--start", str(start))
    assert res.exit_code == 0
    res = run(
        "import", "motive", V121, "-o", tmp_path / "y.mcap", "--start", str(start), "--servo", late
    )
    one_line_error(res, "do not overlap the take", "--utc-offset")
    assert not (tmp_path / "y.mcap").exists()
    # a recording without servo angles
    res = run("import", "motive", V121, "-o", tmp_path / "z.mcap", "--servo", tmp_path / "x.mcap")
    one_line_error(res, "no servo angles")


def test_a_take_cut_short_is_imported_with_a_note(tmp_path) -> None:
    cut = tmp_path / "cut.csv"
    cut.write_bytes(b"\r\n".join(V121.read_bytes().split(b"\r\n")[:11]) + b"\r\n")
    res = run("import", "motive", cut, "-o", tmp_path / "cut.mcap", "--json")
    assert res.exit_code == 0, res.output
    assert json.loads(res.stdout)["frames"] == 4
    assert res.stderr.strip() == (
        f"note: {cut} has 4 frame rows but its header says Total Exported Frames 6 "
        "(a file cut short?)"
    )


def test_no_tf_leaves_out_the_transforms(tmp_path) -> None:
    out = tmp_path / "take.mcap"
    assert run("import", "motive", V121, "-o", out, "--no-tf").exit_code == 0
    with read_recording(out) as rec:
        topics = [t.topic for t in rec.topics()]
        assert "/tf" not in topics and "/mocap/base/pose" in topics
        assert rec.metadata["tf"] == "false"
    out2 = tmp_path / "take2.mcap"
    assert run("import", "motive", V121, "-o", out2).exit_code == 0
    with read_recording(out2) as rec:
        assert "/tf" in [t.topic for t in rec.topics()]


def test_existing_output_needs_force(tmp_path) -> None:
    out = tmp_path / "take.mcap"
    out.write_bytes(b"keep me")
    res = run("import", "motive", V121, "-o", out)
    one_line_error(res, "exists (use --force")
    assert out.read_bytes() == b"keep me"
    res = run("import", "motive", V121, "-o", out, "--force")
    assert res.exit_code == 0, res.output
    with read_recording(out) as rec:
        assert rec.bodies() == ["base", "platform"]


@pytest.mark.parametrize(
    ("edit", "needles"),
    [
        (("Rotation Type,Quaternion", "Rotation Type,XYZ"), ["Rotation Type = Quaternion"]),
        (("Length Units,Millimeters", "Length Units,Parsecs"), ["Length Units is 'Parsecs'"]),
        (("-4.512000,38.221000", "-4.512000,oops"), ["line 8, column 8", "'oops'"]),
    ],
)
def test_bad_files_are_one_line_exit_2_and_leave_nothing(tmp_path, edit, needles) -> None:
    bad = tmp_path / "bad.csv"
    bad.write_bytes(V121.read_bytes().replace(edit[0].encode(), edit[1].encode(), 1))
    out = tmp_path / "out.mcap"
    one_line_error(run("import", "motive", bad, "-o", out), *needles)
    assert not out.exists() and list(tmp_path.iterdir()) == [bad]


@pytest.mark.parametrize(
    ("args", "needles"),
    [
        (["--bodies", "HSA_Base"], ["--bodies", "NAME=HSA_NAME"]),
        (["--bodies", "Nope=base"], ["no rigid body 'Nope'", "'HSA_Base', 'HSA_Top'"]),
        (["--utc-offset", "CET"], ["--utc-offset", "+01:00"]),
        (["--start", "noon"], ["--start", "ISO 8601"]),
    ],
)
def test_bad_options(tmp_path, args, needles) -> None:
    out = tmp_path / "out.mcap"
    one_line_error(run("import", "motive", V123, "-o", out, *args), *needles)
    assert not out.exists()


def test_missing_file_and_not_motive(tmp_path) -> None:
    one_line_error(
        run("import", "motive", tmp_path / "none.csv", "-o", tmp_path / "o.mcap"), "no such file"
    )
    samples = tmp_path / "s.csv"
    samples.write_text("time_s,theta_A_deg\n1,2\n")
    one_line_error(
        run("import", "motive", samples, "-o", tmp_path / "o.mcap"),
        "does not start with 'Format Version'",
    )


def test_import_csv_points_motive_files_to_import_motive(tmp_path) -> None:
    out = tmp_path / "o.mcap"
    res = run("import", "csv", V123, "-o", out)
    one_line_error(res, "a Motive CSV export", f"hsa import motive {V123} -o {out}")
    assert not out.exists()


def test_group_help_lists_both_imports() -> None:
    listed = COMMANDS["import"][1]
    assert listed == (
        "Import data from another format (`hsa import csv FILE.csv -o REC.mcap`, "
        "`hsa import motive TAKE.csv -o REC.mcap`)."
    )
    res = runner.invoke(app, ["import", "--help"], terminal_width=200)
    assert res.exit_code == 0 and "motive" in res.stdout and "Motive take" in res.stdout
    res = runner.invoke(app, ["import", "motive", "--help"], terminal_width=200)
    for opt in ("--out", "--bodies", "--utc-offset", "--start", "--servo", "--force"):
        assert opt in res.stdout


def test_a_fifo_is_refused_without_blocking(tmp_path) -> None:
    import os

    fifo = tmp_path / "take.csv"
    os.mkfifo(fifo)
    for sub in ("motive", "csv"):
        res = run("import", sub, fifo, "-o", tmp_path / "o.mcap")
        one_line_error(res, "is a named pipe (FIFO)")
    assert not (tmp_path / "o.mcap").exists()


def test_the_mcap_library_reads_it_and_every_message_fits_its_embedded_schema(tmp_path) -> None:
    """What Foxglove's reader sees: a finished MCAP whose JSON messages (poses, tracking
    with untracked samples, /tf, servo states) all validate against the schemas in the file."""
    import jsonschema
    from mcap.reader import make_reader

    start = 1_800_000_000.0
    log = _servo_log(tmp_path / "servo.mcap", start + 2.4, start + 2.6)
    out = tmp_path / "run.mcap"
    res = run("import", "motive", V121, "-o", out, "--start", str(start), "--servo", log)
    assert res.exit_code == 0, res.output
    validators: dict[int, jsonschema.Draft7Validator] = {}
    topics: dict[str, int] = {}
    with open(out, "rb") as fh:
        reader = make_reader(fh)
        for sch, ch, msg in reader.iter_messages():
            assert ch.message_encoding == "json" and sch is not None
            assert sch.encoding == "jsonschema"
            if sch.id not in validators:
                validators[sch.id] = jsonschema.Draft7Validator(json.loads(sch.data))
            validators[sch.id].validate(json.loads(msg.data))
            topics[ch.topic] = topics.get(ch.topic, 0) + 1
    assert topics["/mocap/base/pose"] == topics["/mocap/platform/tracking"] == 6
    assert topics["/tf"] == 6 and topics["/servo/state"] == 20


def test_an_input_is_never_the_output_even_with_force(tmp_path) -> None:
    """--force replaces an older output, never the take or the servo log being read (the
    take would be lost: hsa merge refuses the same); a hard link is the same file too."""
    import os
    import shutil

    take = tmp_path / "take.csv"
    shutil.copy(V121, take)
    before = take.read_bytes()
    res = run("import", "motive", take, "-o", take, "--force")
    one_line_error(res, f"--out {take}", "is also the Motive take", "expected a new path")
    link = tmp_path / "link.csv"
    os.link(take, link)
    res = run("import", "motive", take, "-o", link, "--force")
    one_line_error(res, "is also the Motive take")
    start = 1_800_000_000.0
    log = _servo_log(tmp_path / "servo.mcap", start + 2.0, start + 3.0)
    log_bytes = log.read_bytes()
    res = run("import", "motive", take, "-o", log, "--servo", log, "--start", str(start), "--force")
    one_line_error(res, "is also the --servo log")
    assert take.read_bytes() == before and log.read_bytes() == log_bytes
    samples = tmp_path / "samples.csv"
    samples.write_text("time_s\n")
    res = run("import", "csv", samples, "-o", samples, "--force")
    one_line_error(res, "is also the CSV file")
    assert samples.read_text() == "time_s\n"


def test_json_says_which_zone_the_capture_start_was_read_in(tmp_path) -> None:
    """--json carries the offset used, as the metadata does: a wrong zone is the usual
    reason a take and a servo log do not line up."""
    out = tmp_path / "take.mcap"
    res = run("import", "motive", V121, "-o", out, "--utc-offset", "+01:00", "--json")
    assert res.exit_code == 0, res.output
    r = json.loads(res.stdout)
    assert r["utc_offset"] == "+01:00" == read_recording(out).metadata["utc_offset"]
    assert r["start_utc"].startswith("2025-03-04T10:58:40")
