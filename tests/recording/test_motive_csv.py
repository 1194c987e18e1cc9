"""Motive's CSV export: parsing, units, occlusions, the time base, body names, bad files."""

from __future__ import annotations

import math
from datetime import UTC, datetime, timedelta, timezone
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from hsa_cli.errors import InputError, RecordingError
from hsa_cli.recording import motive_csv as M

DATA = Path(__file__).resolve().parents[1] / "data" / "motive"
V123 = DATA / "take_v123_meters.csv"
V121 = DATA / "take_v121_millimeters.csv"
V124 = DATA / "take_v124_centimeters.csv"


def text(path: Path) -> str:
    return path.read_bytes().decode("utf-8")


def write(tmp_path: Path, body: str, name: str = "t.csv") -> Path:
    p = tmp_path / name
    p.write_bytes(body.encode("utf-8"))
    return p


def lines(path: Path) -> list[str]:
    return text(path).split("\r\n")


def with_line(path: Path, index: int, new: str) -> str:
    ls = lines(path)
    ls[index] = new
    return "\r\n".join(ls)


# --- the fixtures as Motive writes them ------------------------------------------------


def test_v123_two_bodies_with_markers_and_quality() -> None:
    take = M.read_motive_csv(V123)
    assert take.format_version == "1.23" and take.take_name == "hsa_sweep_003"
    assert take.length_units == "Meters"
    assert take.capture_start == "2026-12-17 02.41.07.512 PM"
    assert list(take.bodies) == ["HSA_Base", "HSA_Top"]
    base, top = take.bodies["HSA_Base"], take.bodies["HSA_Top"]
    assert (base.body_id, top.body_id) == (1, 2)
    assert len(take) == 10
    np.testing.assert_array_equal(take.frame, np.arange(10))
    np.testing.assert_allclose(take.time_s, np.arange(10) / 120.0, atol=1e-6)
    np.testing.assert_allclose(base.position_m[0], [0.012301, 0.051220, -0.003405])
    np.testing.assert_allclose(top.position_m[9], [0.013201, 0.170770, 0.000195])
    # occluded rows (all seven cells empty) are untracked samples
    np.testing.assert_array_equal(np.flatnonzero(~top.tracked), [4, 5])
    assert base.tracked.all()
    assert np.isnan(top.position_m[4]).all() and np.isnan(top.quat_xyzw[5]).all()
    assert math.isnan(top.mean_error_m[4])
    np.testing.assert_allclose(base.mean_error_m, 0.000142)
    np.testing.assert_allclose(np.linalg.norm(top.quat_xyzw[top.tracked], axis=1), 1.0)
    # platform tilted 2 deg per frame about x
    ang = 2 * np.degrees(np.arccos(top.quat_xyzw[9, 3]))
    assert ang == pytest.approx(18.0, abs=1e-3)
    # markers, rigid-body markers and marker quality are left out and counted
    assert take.ignored == {"Marker": 6, "Rigid Body Marker": 8}


def test_v121_millimetres_working_range_and_occlusions() -> None:
    take = M.read_motive_csv(V121)
    assert take.format_version == "1.21" and take.length_units == "Millimeters"
    assert list(take.bodies) == ["base", "platform"]
    np.testing.assert_array_equal(take.frame, np.arange(600, 606))
    assert take.time_s[0] == pytest.approx(2.5)
    base, plat = take.bodies["base"], take.bodies["platform"]
    np.testing.assert_allclose(base.position_m[0], [-0.004512, 0.038221, 0.0129003])
    np.testing.assert_allclose(plat.position_m[0], [-0.004512, 0.160221, 0.0129003])
    np.testing.assert_array_equal(np.flatnonzero(~base.tracked), [3])
    np.testing.assert_array_equal(np.flatnonzero(~plat.tracked), [2])
    assert np.isnan(base.mean_error_m).all()  # no quality statistics exported
    assert take.ignored == {}


def test_v124_centimetres_parent_row_and_timecode() -> None:
    take = M.read_motive_csv(V124)
    assert take.format_version == "1.24" and list(take.bodies) == ["RB Platform"]
    body = take.bodies["RB Platform"]
    assert body.body_id == 3
    np.testing.assert_allclose(body.position_m[:, 1], [0.17122, 0.17132, 0.17142, 0.17152])
    np.testing.assert_allclose(body.mean_error_m, 0.000213)
    np.testing.assert_array_equal(take.frame, [0, 2, 4, 6])
    assert take.ignored == {"TimeCode": 1}


@pytest.mark.parametrize(
    ("units", "factor"), [("Meters", 1.0), ("Centimeters", 100.0), ("Millimeters", 1000.0)]
)
def test_every_length_unit_comes_out_in_metres(tmp_path, units, factor) -> None:
    ls = lines(V121)
    ls[0] = ls[0].replace("Length Units,Millimeters", f"Length Units,{units}")
    for i in range(7, len(ls)):
        if not ls[i]:
            continue
        cells = ls[i].split(",")
        for c in (6, 7, 8, 13, 14, 15):  # positions; rotations stay
            if cells[c]:
                cells[c] = f"{float(cells[c]) / 1000.0 * factor:.9f}"
        ls[i] = ",".join(cells)
    take = M.read_motive_csv(write(tmp_path, "\r\n".join(ls)))
    ref = M.read_motive_csv(V121)
    for name in ("base", "platform"):
        np.testing.assert_allclose(
            take.bodies[name].position_m, ref.bodies[name].position_m, rtol=1e-9, atol=1e-12
        )


def test_lf_line_ends_quoted_header_and_bom(tmp_path) -> None:
    body = text(V124).replace("\r\n", "\n")
    p = write(tmp_path, "\ufeff" + body)
    assert M.is_motive_csv(p)
    take = M.read_motive_csv(p)
    assert len(take) == 4


def test_a_bare_carriage_return_in_a_cell_is_named_as_such(tmp_path) -> None:
    """A take note with a bare CR (not quoted): one line saying so, not the csv module's
    advice to open the file in universal-newline mode."""
    p = write(tmp_path, text(V123).replace("Take Notes,,", "Take Notes,one\rtwo,", 1))
    with pytest.raises(RecordingError) as err:
        M.read_motive_csv(p)
    assert str(err.value) == (
        f"{p}: line 1: a carriage return (CR) inside a cell that is not quoted (expected a "
        "Motive CSV export: one row per line, lines ending in CRLF or LF)"
    )


def test_quaternion_within_tolerance_is_normalised(tmp_path) -> None:
    ls = lines(V124)
    cells = ls[8].split(",")
    cells[6] = "1.000500"  # W: norm off by ~5e-4
    ls[8] = ",".join(cells)
    take = M.read_motive_csv(write(tmp_path, "\r\n".join(ls)))
    q = take.bodies["RB Platform"].quat_xyzw
    np.testing.assert_allclose(np.linalg.norm(q, axis=1), 1.0, atol=1e-12)


def test_is_motive_csv(tmp_path) -> None:
    assert M.is_motive_csv(V123) and M.is_motive_csv(V121)
    samples = write(tmp_path, "time_s,theta_A_deg\n1,2\n", "s.csv")
    assert not M.is_motive_csv(samples)
    quoted = write(tmp_path, '"Format Version","1.23"\n', "q.csv")
    assert M.is_motive_csv(quoted)
    with pytest.raises(RecordingError, match="no such file"):
        M.is_motive_csv(tmp_path / "missing.csv")


# --- bad files: one line naming the line and column ------------------------------------


def _err(tmp_path: Path, body: str) -> str:
    with pytest.raises(RecordingError) as e:
        M.read_motive_csv(write(tmp_path, body))
    msg = str(e.value)
    assert "\n" not in msg
    return msg


def test_euler_rotation_is_refused(tmp_path) -> None:
    body = text(V121).replace("Rotation Type,Quaternion", "Rotation Type,XYZ")
    assert "export again with Rotation Type = Quaternion" in _err(tmp_path, body)
    # a file whose columns are Euler angles even though the header says otherwise
    ls = lines(V121)
    ls[6] = ls[6].replace("X,Y,Z,W,X,Y,Z,X,Y,Z,W", "X,Y,Z,Q,X,Y,Z,X,Y,Z,W")
    msg = _err(tmp_path, "\r\n".join(ls))
    assert "column 6" in msg and "'Rotation Q'" in msg and "Quaternion" in msg
    # Euler columns (Rotation X Y Z, no W) under a header that claims Quaternion
    ls = lines(V121)
    for i in (2, 3, 4, 5, 6):
        cells = ls[i].split(",")
        del cells[5]  # base Rotation W
        ls[i] = ",".join(cells)
    for i in range(7, 13):
        cells = ls[i].split(",")
        del cells[5]
        ls[i] = ",".join(cells)
    msg = _err(tmp_path, "\r\n".join(ls))
    assert "rigid body 'base' has Rotation X Y Z but no W (Euler angles" in msg


@pytest.mark.parametrize(
    ("old", "new", "expected"),
    [
        ("Length Units,Millimeters", "Length Units,Furlongs", "Length Units is 'Furlongs'"),
        ("Length Units,Millimeters,", "", "Length Units is None"),
        ("Format Version,1.21", "Format Version,1.1", "Format Version '1.1' is not supported"),
        ("Coordinate Space,Global", "Coordinate Space,Local", "Coordinate Space = Global"),
    ],
)
def test_bad_export_settings(tmp_path, old, new, expected) -> None:
    body = text(V121).replace(old, new)
    msg = _err(tmp_path, body)
    assert expected in msg and "line 1" in msg


@pytest.mark.parametrize(
    ("row", "col", "value", "expected"),
    [
        (8, 6, "abc", "line 9, column 7 (base Position X): 'abc' is not a number"),
        (9, 3, "nan", "line 10, column 4 (base Rotation Y): 'nan' is not a number"),
        (9, 14, "inf", "line 10, column 15 (platform Position Y): 'inf' is not a number"),
        (8, 7, "1e400", "line 9, column 8 (base Position Y): '1e400' is not a finite number"),
        (8, 0, "", "line 9, column 1 (Frame): the cell is empty"),
        (8, 0, "1.5", "line 9, column 1 (Frame): 1.5 is out of range"),
        (8, 1, "-1", "line 9, column 2 (Time (Seconds)): -1 is out of range"),
        (8, 6, "200000", "line 9, column 7 (base Position X): 200000 is out of range"),
    ],
)
def test_bad_cells_name_line_and_column(tmp_path, row, col, value, expected) -> None:
    ls = lines(V121)
    cells = ls[row].split(",")
    cells[col] = value
    ls[row] = ",".join(cells)
    assert expected in _err(tmp_path, "\r\n".join(ls))


def test_partly_empty_body_and_bad_quaternion(tmp_path) -> None:
    ls = lines(V121)
    cells = ls[8].split(",")
    cells[6] = ""
    msg = _err(tmp_path, with_line(V121, 8, ",".join(cells)))
    assert "line 9: rigid body 'base' has empty Position X but not all" in msg
    cells = ls[8].split(",")
    cells[5] = "0.5"  # W of base: norm 0.5
    msg = _err(tmp_path, with_line(V121, 8, ",".join(cells)))
    assert "line 9, columns 3..6 (base Rotation X Y Z W): the quaternion's norm is 0.5" in msg


def test_times_backwards_and_ragged_rows(tmp_path) -> None:
    ls = lines(V121)
    cells = ls[10].split(",")
    cells[1] = "2.4"
    assert "line 11, column 2 (Time (Seconds)): 2.4 is earlier" in _err(
        tmp_path, with_line(V121, 10, ",".join(cells))
    )
    assert "line 9 has 15 cells, expected 16" in _err(
        tmp_path, with_line(V121, 8, ls[8].rsplit(",", 1)[0])
    )
    assert "line 9 has 17 cells, expected 16" in _err(tmp_path, with_line(V121, 8, ls[8] + ",1"))
    # one trailing empty cell more (a trailing comma) is fine
    M.read_motive_csv(write(tmp_path, with_line(V121, 8, ls[8] + ",")))


def test_structure_errors(tmp_path) -> None:
    assert "empty file" in _err(tmp_path, "")
    assert "does not start with 'Format Version'" in _err(tmp_path, "time_s,x\n1,2\n")
    header = lines(V121)[0]
    assert "no 'Frame,Time (Seconds),...' row" in _err(tmp_path, header + "\r\n\r\n")
    assert "no data rows" in _err(tmp_path, "\r\n".join(lines(V121)[:7]))
    no_type = [ln for i, ln in enumerate(lines(V121)) if i != 2]
    assert "no Type row" in _err(tmp_path, "\r\n".join(no_type))
    no_comp = [ln for i, ln in enumerate(lines(V121)) if i != 5]
    assert "no Rotation/Position row" in _err(tmp_path, "\r\n".join(no_comp))
    many = lines(V121)[:2] + [",Name,x"] * 20
    assert "within 12 rows" in _err(tmp_path, "\r\n".join(many))


def test_marker_only_and_duplicate_bodies(tmp_path) -> None:
    ls = lines(V121)
    ls[2] = ls[2].replace("Rigid Body", "Marker")
    assert "no rigid bodies in the file (columns: Marker;" in _err(tmp_path, "\r\n".join(ls))
    ls = lines(V121)
    ls[3] = ls[3].replace("platform", "base")
    assert "two rigid bodies are named 'base'" in _err(tmp_path, "\r\n".join(ls))
    ls = lines(V121)
    ls[6] = ls[6].replace("X,Y,Z,W,X,Y,Z", "X,Y,Z,W,X,Y,Y", 1)
    assert "has Position Y twice" in _err(tmp_path, "\r\n".join(ls))
    ls = lines(V121)
    ls[2] = ls[2].rsplit(",", 1)[0] + ",Marker"  # the platform loses Position Z
    assert "rigid body 'platform' has no Position Z column" in _err(tmp_path, "\r\n".join(ls))


def test_bounded_size_line_length_and_encoding(tmp_path, monkeypatch) -> None:
    with pytest.raises(RecordingError, match=r"is more than the 1,000 a Motive CSV may have"):
        M.read_motive_csv(V123, max_bytes=1000)
    monkeypatch.setattr(M, "MAX_LINE_BYTES", 600)
    msg = _err(tmp_path, text(V121).replace("Global", "Global" + "," * 700))
    assert "line 1 is longer than 600 bytes" in msg
    monkeypatch.undo()
    p = tmp_path / "bin.csv"
    p.write_bytes(b"Format Version,1.23,Take Name,\x81\x8d\r\n")
    with pytest.raises(RecordingError, match="line 1 is not text"):
        M.read_motive_csv(p)
    # a Windows-1252 take name (Motive on Windows) is read
    p.write_bytes(text(V124).replace("platform_only", "Pr\u00fcfstand").encode("cp1252"))
    assert M.read_motive_csv(p).take_name == "Pr\u00fcfstand"
    with pytest.raises(RecordingError, match="is a directory"):
        M.read_motive_csv(tmp_path)


# --- time base -------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("raw", "expected"),
    [
        ("2026-12-17 02.41.07.512 PM", datetime(2026, 12, 17, 14, 41, 7, 512000)),
        ("2025-03-04 12.05.03.445 A.M.", datetime(2025, 3, 4, 0, 5, 3, 445000)),
        ("2025-03-04 12.05.03.445 P.M.", datetime(2025, 3, 4, 12, 5, 3, 445000)),
        ("2025-03-04 09.05.03 AM", datetime(2025, 3, 4, 9, 5, 3)),
        ("2026-06-30 16.05.59.999", datetime(2026, 6, 30, 16, 5, 59, 999000)),
        ("2026-06-30 16:05:59.5", datetime(2026, 6, 30, 16, 5, 59, 500000)),
    ],
)
def test_capture_start_forms(raw, expected) -> None:
    assert M.parse_capture_start(raw) == expected


@pytest.mark.parametrize("raw", ["yesterday", "2026-13-01 01.00.00 PM", "2026-01-01 13.00.00 PM"])
def test_capture_start_rejects(raw) -> None:
    with pytest.raises(ValueError):
        M.parse_capture_start(raw)


def test_utc_offsets() -> None:
    assert M.parse_utc_offset(None) is None and M.parse_utc_offset("local") is None
    assert M.parse_utc_offset("Z") is UTC
    assert M.parse_utc_offset("+01:00") == timezone(timedelta(hours=1))
    assert M.parse_utc_offset("-0530") == timezone(-timedelta(hours=5, minutes=30))
    assert M.parse_utc_offset("+9") == timezone(timedelta(hours=9))
    for bad in ("+15:00", "1:00", "CET", "+01:75"):
        with pytest.raises(InputError, match="--utc-offset"):
            M.parse_utc_offset(bad)


def test_start_epoch_from_capture_start_and_offset() -> None:
    take = M.read_motive_csv(V123)
    epoch, iso = M.start_epoch_s(take, utc_offset="+01:00")
    want = datetime(2026, 12, 17, 13, 41, 7, 512000, tzinfo=UTC).timestamp()
    assert epoch == pytest.approx(want, abs=1e-6)
    assert iso == "2026-12-17T13:41:07.512000+00:00"
    epoch_utc, _ = M.start_epoch_s(take, utc_offset="Z")
    assert epoch_utc - epoch == pytest.approx(3600.0)
    # default: this computer's zone at that date
    local, _ = M.start_epoch_s(take)
    assert local == pytest.approx(
        datetime(2026, 12, 17, 14, 41, 7, 512000).astimezone().timestamp()
    )


def test_offset_used_for_the_metadata() -> None:
    take = M.read_motive_csv(V123)
    assert M.offset_used(take, None, "+01:00") == "+01:00"
    off = datetime(2026, 12, 17, 14, 41, 7).astimezone().utcoffset()
    assert off is not None
    m = int(off.total_seconds() // 60)
    local = f"local ({'-' if m < 0 else '+'}{abs(m) // 60:02d}:{abs(m) % 60:02d})"
    assert M.offset_used(take, None, None) == M.offset_used(take, None, "local") == local
    assert M.offset_used(take, "2026-12-17T14:00:00+02:00", "-05:00") == "from --start"
    assert M.offset_used(take, "1800000000", None) == "from --start"
    assert M.offset_used(take, "2026-12-17 14:00:00", "-05:00") == "-05:00"


def test_start_option_overrides() -> None:
    take = M.read_motive_csv(V121)
    e1, _ = M.start_epoch_s(take, start="2025-03-04T10:00:00+02:00")
    assert e1 == datetime(2025, 3, 4, 8, tzinfo=UTC).timestamp()
    e2, _ = M.start_epoch_s(take, start="2025-03-04 10:00:00", utc_offset="-05:00")
    assert e2 == datetime(2025, 3, 4, 15, tzinfo=UTC).timestamp()
    e3, _ = M.start_epoch_s(take, start="1741082400.25")
    assert e3 == 1741082400.25
    for bad in ("soon", "-3"):
        with pytest.raises(InputError, match="--start"):
            M.start_epoch_s(take, start=bad)


def test_missing_or_odd_capture_start(tmp_path) -> None:
    body = text(V124).replace("Capture Start Time,2026-06-30 16.05.59.999,", "")
    take = M.read_motive_csv(write(tmp_path, body))
    with pytest.raises(RecordingError, match="no Capture Start Time.*--start"):
        M.start_epoch_s(take)
    assert M.start_epoch_s(take, start="0")[0] == 0.0
    body = text(V124).replace("2026-06-30 16.05.59.999", "30.06.2026 16:05")
    take = M.read_motive_csv(write(tmp_path, body))
    with pytest.raises(RecordingError, match=r"Capture Start Time '30.06.2026 16:05' is not"):
        M.start_epoch_s(take)


def test_frame_step_from_the_rates(tmp_path) -> None:
    assert M.frame_step(M.read_motive_csv(V123)) == 1  # 120 of 120 Hz
    assert M.frame_step(M.read_motive_csv(V124)) == 2  # 50 of 100 Hz
    for capture, export, step in (("240", "60", 4), ("120", "50", 1), ("x", "60", 1)):
        body = (
            text(V124)
            .replace("Capture Frame Rate,100.000000", f"Capture Frame Rate,{capture}")
            .replace("Export Frame Rate,50.000000", f"Export Frame Rate,{export}")
        )
        assert M.frame_step(M.read_motive_csv(write(tmp_path, body))) == step


# --- body names ------------------------------------------------------------------------


def test_body_map_and_rename() -> None:
    take = M.read_motive_csv(V123)
    mapping = M.parse_body_map("HSA_Base=base, HSA_Top = platform")
    assert mapping == {"HSA_Base": "base", "HSA_Top": "platform"}
    named = M.rename_bodies(take, mapping)
    assert list(named) == ["base", "platform"] and named["base"].name == "HSA_Base"
    assert list(M.rename_bodies(take, {"HSA_Top": "platform"})) == ["HSA_Base", "platform"]
    assert M.parse_body_map(None) == {} and M.parse_body_map(" ") == {}


@pytest.mark.parametrize(
    ("text_", "expected"),
    [
        ("HSA_Base", "is not NAME=HSA_NAME"),
        ("=base", "is not NAME=HSA_NAME"),
        ("a=base,a=platform", "'a' is mapped twice"),
        ("a=base,b=base", "two bodies would be named 'base'"),
    ],
)
def test_body_map_errors(text_, expected) -> None:
    with pytest.raises(InputError, match=expected):
        M.parse_body_map(text_)


def test_rename_errors() -> None:
    take = M.read_motive_csv(V123)
    with pytest.raises(InputError, match="has no rigid body 'Nope'.*'HSA_Base', 'HSA_Top'"):
        M.rename_bodies(take, {"Nope": "base"})
    with pytest.raises(InputError, match="two bodies would be named 'HSA_Top'"):
        M.rename_bodies(take, {"HSA_Base": "HSA_Top"})
    with pytest.raises(InputError, match="cannot name a body"):
        M.rename_bodies(take, {"HSA_Base": "a/b"})


# --- blocks ----------------------------------------------------------------------------


def test_small_blocks_give_the_same_take_and_recording(tmp_path, monkeypatch) -> None:
    """Rows are converted and written in blocks: block edges change nothing."""
    from hsa_cli.recording import read_recording

    ref = M.read_motive_csv(V123)
    M.write_motive_recording(
        ref, tmp_path / "a.mcap", bodies=ref.bodies, start_s=1.8e9, start_utc="-"
    )
    monkeypatch.setattr(M, "_BLOCK_ROWS", 3)
    take = M.read_motive_csv(V123)
    np.testing.assert_array_equal(take.frame, ref.frame)
    for name, body in ref.bodies.items():
        got = take.bodies[name]
        np.testing.assert_array_equal(got.tracked, body.tracked)
        np.testing.assert_array_equal(got.position_m, body.position_m)
        np.testing.assert_array_equal(got.mean_error_m, body.mean_error_m)
    M.write_motive_recording(
        take, tmp_path / "b.mcap", bodies=take.bodies, start_s=1.8e9, start_utc="-"
    )
    with read_recording(tmp_path / "a.mcap") as a, read_recording(tmp_path / "b.mcap") as b:
        for name in ("HSA_Base", "HSA_Top"):
            pa, pb = a.pose(name), b.pose(name)
            assert len(pa) == len(pb) == 10
            np.testing.assert_array_equal(pa.time_s, pb.time_s)
            np.testing.assert_array_equal(pa.position_m, pb.position_m)
            np.testing.assert_array_equal(pa.tracking_valid, pb.tracking_valid)
    # a bad cell in a later block is still named by its own line
    ls = lines(V121)
    cells = ls[12].split(",")
    cells[9] = "x"
    ls[12] = ",".join(cells)
    assert "line 13, column 10 (platform Rotation X): 'x'" in _err(tmp_path, "\r\n".join(ls))


def test_blocks_are_bounded_by_text_too(monkeypatch) -> None:
    """A block ends when its kept cells hold _BLOCK_CHARS characters (long cells cannot
    pile up 8192 rows' worth); the result is the same."""
    ref = M.read_motive_csv(V123)
    monkeypatch.setattr(M, "_BLOCK_CHARS", 40)
    calls = []
    real = M._convert
    monkeypatch.setattr(M, "_convert", lambda *a: calls.append(a[2]) or real(*a))
    take = M.read_motive_csv(V123)
    assert calls.count(0) == 10  # one block per row: each row keeps > 40 characters
    for name, body in ref.bodies.items():
        np.testing.assert_array_equal(take.bodies[name].position_m, body.position_m)


# --- hostile bytes ---------------------------------------------------------------------

_FIXTURE_BYTES = {p.name: p.read_bytes() for p in (V121, V123, V124)}


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    name=st.sampled_from(sorted(_FIXTURE_BYTES)),
    edits=st.lists(
        st.tuples(st.floats(0, 1, exclude_max=True), st.integers(0, 8), st.binary(max_size=6)),
        min_size=1,
        max_size=4,
    ),
)
def test_mutated_files_parse_or_fail_with_one_line(tmp_path_factory, name, edits) -> None:
    """Cut, dropped and inserted bytes anywhere: either a take or one RecordingError line,
    never another exception; what parses keeps its promises (finite, unit quaternions)."""
    data = bytearray(_FIXTURE_BYTES[name])
    for where, drop, insert in edits:
        i = int(where * len(data))
        data[i : i + drop] = insert
    p = tmp_path_factory.mktemp("fuzz") / "t.csv"
    p.write_bytes(bytes(data))
    try:
        take = M.read_motive_csv(p)
    except RecordingError as exc:
        assert "\n" not in str(exc) and str(exc).startswith(str(p))
        return
    assert take.bodies and len(take) > 0
    assert np.all(np.isfinite(take.time_s)) and np.all(np.diff(take.time_s) >= 0)
    for body in take.bodies.values():
        q = body.quat_xyzw[body.tracked]
        np.testing.assert_allclose(np.linalg.norm(q, axis=1), 1.0, atol=1e-9)
        assert np.all(np.abs(body.position_m[body.tracked]) <= M.MAX_POSITION_M)
        assert np.isnan(body.position_m[~body.tracked]).all()
