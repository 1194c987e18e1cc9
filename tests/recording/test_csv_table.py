"""CSV samples table: export interpolation and left-out rows, import with states, errors."""

from __future__ import annotations

import math

import numpy as np
import pytest

from hsa_cli.clock import FastClock
from hsa_cli.errors import RecordingError
from hsa_cli.mocap import BodyPose, MocapFrame
from hsa_cli.model import load_rig
from hsa_cli.recording import RecordingWriter, read_recording
from hsa_cli.recording.csv_table import (
    HEADER,
    export_samples_csv,
    import_samples_csv,
    read_samples_csv,
)
from hsa_cli.recording.summary import sweep_state_summary

T0 = 1_767_225_600.0


def make_recording(path, n=200, rate_hz=100.0, servo_every=4, states=True, untracked=()):
    """A recording like a sweep's: two bodies at ``rate_hz``, servo states every
    ``servo_every`` frames starting at frame 2 (so frames 0..1 precede the servo data),
    servo angle A ramping 0.5 deg per frame, and two settled sweep states."""
    clock = FastClock(T0)
    rig = load_rig()
    with RecordingWriter(path, rig=rig, clock=clock, simulated=True, seed=1, command="test") as w:
        for i in range(n):
            t = T0 + i / rate_hz
            clock.advance_to(t)
            w.write_mocap_frame(
                MocapFrame(
                    i,
                    i / rate_hz,
                    t,
                    {
                        "base": BodyPose("base", 1, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0, 1.0)),
                        "platform": BodyPose(
                            "platform",
                            2,
                            (0.001 * i, 0.0, 0.12),
                            (0.0, 0.0, 0.0, 1.0),
                            i not in untracked,
                            1e-4,
                        ),
                    },
                )
            )
            if i >= 2 and (i - 2) % servo_every == 0:
                th = [0.5 * i, 10.0, 20.0, 30.0]
                w.write_servo_state(t, th, [1500 + x for x in th], False)
        if states:
            rec_clock_end = T0 + (n - 1) / rate_hz
            for idx, (a, b) in enumerate([(10, 40), (100, 150)]):
                from hsa_cli.recording import PoseArrays

                k = np.arange(a, b)
                pa = PoseArrays(
                    T0 + k / rate_hz,
                    k / rate_hz,
                    k,
                    np.zeros((len(k), 3)),
                    np.tile([0, 0, 0, 1.0], (len(k), 1)),
                    np.ones(len(k), bool),
                    np.zeros(len(k)),
                )
                w.write_sweep_state(
                    sweep_state_summary(
                        idx,
                        [0, 0, 0, 0],
                        pa,
                        pa,
                        t_settled_s=T0 + a / rate_hz,
                        t_end_s=T0 + (b - 1) / rate_hz,
                    ),
                    time_s=rec_clock_end,
                )
    return path


def test_export_interpolates_and_leaves_out(tmp_path):
    rec = read_recording(make_recording(tmp_path / "r.mcap", untracked={50, 51}))
    out = tmp_path / "r.csv"
    rep = export_samples_csv(rec, out, "base", "platform")
    lines = out.read_text().splitlines()
    assert lines[0].split(",") == [*HEADER, "state"]
    # servo data spans frames 2..198; frames 0, 1 and 199 are outside; 50, 51 untracked
    assert rep.outside_servo_range == 3 and rep.not_tracked == 2 and rep.unpaired == 0
    assert rep.rows == 200 - 5 == len(lines) - 1
    cols = read_samples_csv(out)
    frames = np.round((cols["time_s"] - T0) * 100).astype(int)
    assert 50 not in frames and 0 not in frames and 199 not in frames
    # theta_A = 0.5 deg per frame exactly, also between servo samples (linear interpolation)
    # (float64 epoch seconds resolve ~0.24 us, hence 1e-4 deg)
    np.testing.assert_allclose(cols["theta_A_deg"], 0.5 * frames, atol=1e-4)
    np.testing.assert_allclose(cols["platform_x_mm"], frames * 1.0, atol=1e-5)
    np.testing.assert_allclose(cols["platform_z_mm"], 120.0)
    st = cols["state"]
    assert set(st[(frames >= 10) & (frames < 40)]) == {0}
    assert set(st[(frames >= 100) & (frames < 150)]) == {1}
    assert set(st[(frames > 40) & (frames < 100)]) == {-1}


def test_export_without_servo_data_has_empty_theta(tmp_path):
    """A log without servos exports (empty theta cells: no angle), instead of refusing."""
    p = tmp_path / "n.mcap"
    with RecordingWriter(p, clock=FastClock()) as w:
        w.write_mocap_frame(
            MocapFrame(
                0,
                0,
                T0,
                {
                    "base": BodyPose("base", 1, (0, 0, 0), (0, 0, 0, 1)),
                    "platform": BodyPose("platform", 2, (0, 0, 0.1), (0, 0, 0, 1)),
                },
            )
        )
    rep = export_samples_csv(read_recording(p), tmp_path / "x.csv", "base", "platform")
    assert rep.rows == 1 and rep.outside_servo_range == 0
    row = (tmp_path / "x.csv").read_text().splitlines()[1].split(",")
    assert row[1:5] == ["", "", "", ""] and row[5:8] == ["0.000000"] * 3


def test_round_trip_import(tmp_path):
    rec = read_recording(make_recording(tmp_path / "r.mcap"))
    csv_path = tmp_path / "r.csv"
    export_samples_csv(rec, csv_path, "base", "platform")
    rig = load_rig()
    out = tmp_path / "back.mcap"
    rep = import_samples_csv(csv_path, out, rig)
    assert rep.states == 2
    back = read_recording(out)
    assert back.recovered is None and back.metadata["source"] == "csv import"
    p = back.pose("platform")
    assert len(p) == rep.rows == 197
    np.testing.assert_allclose(
        p.position_m[:, 0], rec.pose("platform").position_m[2:199, 0], atol=1e-9
    )
    np.testing.assert_allclose(p.time_s, rec.pose("platform").time_s[2:199], atol=1e-6)
    s = back.servo_state
    np.testing.assert_allclose(s.theta_deg[:, 0], 0.5 * np.arange(2, 199), atol=1e-4)
    np.testing.assert_allclose(s.pulse_us[:, 0], rig.servos[0].pulse_from_theta(s.theta_deg[:, 0]))
    states = back.sweep_states
    assert [x["index"] for x in states] == [0, 1]
    assert states[0]["n_samples"] == 30 and states[1]["n_samples"] == 50
    assert states[0]["status"] == "settled"
    np.testing.assert_allclose(
        states[1]["platform"]["position_m"],
        [np.mean(np.arange(100, 150)) * 1e-3, 0, 0.12],
        atol=1e-9,
    )


def _write_csv(tmp_path, text):
    p = tmp_path / "in.csv"
    p.write_text(text)
    return p


GOOD_ROW = "1.0,0,0,0,0,0,0,0,0,0,0,1,0,0,120,0,0,0,1"


@pytest.mark.parametrize(
    "text,match",
    [
        ("", "empty file"),
        (
            ",".join(HEADER[:-2]) + "\n" + GOOD_ROW + "\n",
            "missing column.*platform_qz, platform_qw",
        ),
        (",".join(HEADER) + "\n", "no data rows"),
        (
            ",".join(HEADER)
            + "\n"
            + GOOD_ROW
            + "\n"
            + GOOD_ROW.replace("0,0,0,0,0,0", "0,abc,0,0,0,0", 1)
            + "\n",
            r"line 3, column theta_A_deg: 'abc' is not a number",
        ),
        (",".join(HEADER) + "\n" + GOOD_ROW + ",7\n", "line 2 has 20 cells, expected 19"),
        (
            ",".join(HEADER) + "\n2.0" + GOOD_ROW[3:] + "\n" + GOOD_ROW + "\n",
            "line 3, column time_s.*earlier",
        ),
        (",".join([*HEADER, "state"]) + "\n" + GOOD_ROW + ",1.5\n", "line 2, column state"),
        (",".join(HEADER) + "\n" + "nan" + GOOD_ROW[3:] + "\n", "line 2, column time_s: 'nan'"),
        (",".join(HEADER) + "\n" + GOOD_ROW[3:] + "\n", "line 2, column time_s: the cell is empty"),
    ],
)
def test_import_errors(tmp_path, text, match):
    p = _write_csv(tmp_path, text)
    out = tmp_path / "o.mcap"
    with pytest.raises(RecordingError, match=match):
        import_samples_csv(p, out, load_rig())
    assert list(tmp_path.iterdir()) == [p]  # no output, no temp file


def _row(**cells: str) -> str:
    """GOOD_ROW with some cells replaced, by column name (state/speed_rpm appended)."""
    names = [*HEADER, "state", "speed_rpm"]
    vals = dict(zip(names, [*GOOD_ROW.split(","), "", ""], strict=True))
    vals.update(cells)
    return ",".join(vals[c] for c in names)


HEAD = ",".join([*HEADER, "state", "speed_rpm"])


@pytest.mark.parametrize(
    "column", ["time_s", "theta_B_deg", "base_y_mm", "platform_qz", "state", "speed_rpm"]
)
@pytest.mark.parametrize(
    "value", ["nan", "NaN", "inf", "-inf", "Infinity", "1e999", "0x10", "1_000", "--1"]
)
def test_nan_and_inf_are_not_numbers(tmp_path, column, value):
    """nan/inf are refused like any other non-number, in every column (pose cells used to
    take 'nan' as untracked, and 1e999 parsed as inf)."""
    p = _write_csv(tmp_path, HEAD + "\n" + _row() + "\n" + _row(**{column: value}) + "\n")
    with pytest.raises(RecordingError) as info:
        read_samples_csv(p)
    msg = str(info.value)
    assert msg.startswith(f"{p}: line 3, column {column}: ") and "\n" not in msg
    assert "not a number" in msg or "not a finite number" in msg


@pytest.mark.parametrize(
    "cells,match",
    [
        (
            {"base_x_mm": "100000.5"},
            r"line 3, column base_x_mm: 100000.5 is out of range "
            r"\(expected a position within \+-100000 mm",
        ),
        ({"platform_z_mm": "-1e6"}, "line 3, column platform_z_mm: -1000000 is out of range"),
        ({"theta_C_deg": "4000"}, "line 3, column theta_C_deg: 4000 is out of range"),
        ({"state": "-1"}, "line 3, column state: -1 is not a sweep-state index"),
        ({"state": "2.5"}, "line 3, column state: 2.5 is not a sweep-state index"),
        ({"state": "1e12"}, "line 3, column state: 1e\\+12 is not a sweep-state index"),
        ({"speed_rpm": "-3"}, "line 3, column speed_rpm: -3 is out of range"),
        ({"speed_rpm": "5000"}, "line 3, column speed_rpm: 5000 is out of range"),
        ({"time_s": "1e11"}, "line 3, column time_s: 100000000000 is out of range"),
        (
            {"platform_qw": "0.5"},
            r"line 3, columns platform_qx..platform_qw: the quaternion's "
            r"norm is 0.5 \(expected a unit quaternion",
        ),
        ({"base_qx": "1", "base_qw": "1"}, "line 3, columns base_qx..base_qw: .* norm is 1.41421"),
        ({"platform_qw": "0"}, "norm is 0 "),
        (
            {"base_x_mm": "", "base_qw": ""},
            "line 3: base pose has empty cell.s. base_x_mm, base_qw but not all seven",
        ),
    ],
)
def test_bounds(tmp_path, cells, match):
    p = _write_csv(tmp_path, HEAD + "\n" + _row(time_s="0.5") + "\n" + _row(**cells) + "\n")
    with pytest.raises(RecordingError, match=match):
        read_samples_csv(p)


def test_near_unit_quaternions_are_normalised(tmp_path):
    p = _write_csv(
        tmp_path,
        HEAD
        + "\n"
        + _row(platform_qw="1.0009")
        + "\n"
        + _row(platform_qx="0.6", platform_qy="0.8", platform_qw="0.0000001", time_s="2")
        + "\n",
    )
    cols = read_samples_csv(p)
    assert cols["platform_qw"][0] == 1.0
    assert cols["platform_qx"][1] == 0.6 and cols["platform_qy"][1] == 0.8  # kept as written
    ok = _row(state="7", speed_rpm="0", theta_A_deg="-3600", base_x_mm="-100000")
    cols = read_samples_csv(_write_csv(tmp_path, HEAD + "\n" + ok + "\n"))
    assert cols["state"][0] == 7 and cols["speed_rpm"][0] == 0


def test_empty_theta_cells_are_no_angle(tmp_path):
    rows = [
        _row(theta_A_deg="", theta_B_deg="", theta_C_deg="", theta_D_deg=""),
        _row(time_s="1.5", theta_C_deg=""),
        _row(time_s="2"),
    ]
    p = _write_csv(tmp_path, HEAD + "\n" + "\n".join(rows) + "\n")
    out = tmp_path / "o.mcap"
    import_samples_csv(p, out, load_rig())
    s = read_recording(out).servo_state
    assert np.isnan(s.theta_deg[0]).all() and np.isnan(s.theta_deg[1, 2])
    assert np.isfinite(s.theta_deg[2]).all() and list(s.moving) == [False, True, True]


@pytest.mark.parametrize("shape", ["cell", "line", "quoted"])
def test_huge_cells_fail_fast_with_bounded_memory(tmp_path, shape):
    """A 10 MB cell (or a 10 MB line without a newline, or a quoted cell spanning many
    lines) is one line of error after reading at most ~64 KiB of it."""
    import tracemalloc

    p = tmp_path / "big.csv"
    with open(p, "w") as fh:
        fh.write(HEAD + "\n" + _row() + "\n")
        if shape == "cell":
            fh.write("1" * 10_000_000 + "," + _row()[4:] + "\n")
        elif shape == "line":
            fh.write("1," * 5_000_000)
        else:
            fh.write('"' + "1\n" * 5_000_000 + '",' + _row()[4:] + "\n")
    tracemalloc.start()
    try:
        with pytest.raises(RecordingError) as info:
            read_samples_csv(p)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    msg = str(info.value)
    assert "\n" not in msg and msg.startswith(f"{p}: line ")
    assert "longer than 65,536 bytes" in msg or "field larger than field limit" in msg
    assert peak < 2_000_000, peak


def test_fifo_and_devices_are_refused_at_once(tmp_path):
    import os

    fifo = tmp_path / "pipe.csv"
    os.mkfifo(fifo)
    with pytest.raises(
        RecordingError,
        match=r"pipe.csv: is a named pipe \(FIFO\), not a "
        r"regular file \(expected a samples-table CSV\)",
    ):
        read_samples_csv(fifo)
    with pytest.raises(RecordingError, match="is a character device"):
        read_samples_csv("/dev/zero")
    with pytest.raises(RecordingError, match="is a directory"):
        read_samples_csv(tmp_path)


def test_not_utf8(tmp_path):
    p = tmp_path / "x.csv"
    p.write_bytes(HEAD.encode() + b"\n" + _row().encode() + b"\n\xff\xfe,1\n")
    with pytest.raises(RecordingError, match="line 3 is not UTF-8 text"):
        read_samples_csv(p)


def test_many_rows_convert_in_blocks(tmp_path):
    """More rows than one conversion block, with an error far down named by its line."""
    from hsa_cli.recording import csv_table

    n = csv_table._BLOCK_ROWS * 2 + 10
    rows = [_row(time_s=f"{i * 0.01:.2f}", theta_A_deg=f"{i % 90}") for i in range(n)]
    cols = read_samples_csv(_write_csv(tmp_path, HEAD + "\n" + "\n".join(rows) + "\n"))
    assert len(cols["time_s"]) == n and cols["theta_A_deg"][-1] == (n - 1) % 90
    rows[n - 3] = _row(time_s=f"{(n - 3) * 0.01:.2f}", base_qy="nan")
    with pytest.raises(RecordingError, match=f"line {n - 1}, column base_qy: 'nan'"):
        read_samples_csv(_write_csv(tmp_path, HEAD + "\n" + "\n".join(rows) + "\n"))


def test_import_empty_pose_cells_are_untracked(tmp_path):
    row2 = "2.0,0,0,0,0,,,,,,,,0,0,120,0,0,0,1"
    p = _write_csv(
        tmp_path, ",".join([*HEADER, "speed_rpm"]) + "\n" + GOOD_ROW + ",3\n" + row2 + ",3\n"
    )
    out = tmp_path / "o.mcap"
    import_samples_csv(p, out, load_rig())
    rec = read_recording(out)
    np.testing.assert_array_equal(rec.pose("base").tracking_valid, [True, False])
    assert rec.pose("platform").tracking_valid.all()
    assert rec.metadata["speed_rpm"] == "3.0"
    assert not math.isnan(rec.pose("platform").position_m[1, 2])


def test_rig_choice_matches_evaluate(tmp_path):
    """export picks the rig as evaluate does (one rule, hsa_cli.rig_choice): --config if
    given, else the rig attached to the recording, else the usual lookup."""
    from hsa_cli.model import builtin_text
    from hsa_cli.rig_choice import rig_for_recording

    text = builtin_text("rig.toml").replace('platform_body = "platform"', 'platform_body = "top"')
    cfg = tmp_path / "other.toml"
    cfg.write_text(text)
    p = tmp_path / "r.mcap"
    with RecordingWriter(p, rig=load_rig(cfg), command="test", background_flush=False):
        pass
    rec = read_recording(p)
    attached = rig_for_recording(rec, None)
    assert attached.platform_body == "top" and "attached rig.toml" in attached.source
    builtin = tmp_path / "builtin.toml"
    builtin.write_text(builtin_text("rig.toml"))
    assert rig_for_recording(rec, builtin).platform_body == "platform"
    bare = tmp_path / "bare.mcap"
    with RecordingWriter(bare, command="test", background_flush=False):
        pass
    assert rig_for_recording(read_recording(bare), None).source == load_rig(None).source


@pytest.mark.parametrize(
    "hostile",
    ["a = " + "[" * 50_000 + "]" * 50_000 + "\n", "x" + ".x" * 200_000 + " = 1\n", "not toml ["],
)
def test_a_hostile_attached_rig_counts_as_none(tmp_path, hostile):
    """export reads the recording's own rig.toml through hsa_cli.model.parse_toml: one
    nested 50 000 deep (tomllib: RecursionError) or with a 400 kB dotted key (quadratic
    memory) falls back to the usual lookup, like one that does not parse."""
    import dataclasses

    from hsa_cli.rig_choice import rig_for_recording

    rig = dataclasses.replace(load_rig(None), text=hostile, source="hostile")
    p = tmp_path / "h.mcap"
    with RecordingWriter(p, rig=rig, clock=FastClock(T0), background_flush=False) as w:
        w.write_mocap_frame(
            MocapFrame(
                0,
                0,
                T0,
                {
                    "base": BodyPose("base", 1, (0, 0, 0), (0, 0, 0, 1)),
                    "platform": BodyPose("platform", 2, (0, 0, 0.1), (0, 0, 0, 1)),
                },
            )
        )
    rec = read_recording(p)
    assert rec.rig_toml == hostile
    assert rig_for_recording(rec, None).source == load_rig(None).source
