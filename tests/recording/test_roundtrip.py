"""export csv -> import csv -> export csv, for every kind of recording: the second table
is the first one to the character, and the imported recording holds what the table said
(servo-off samples as empty theta cells and NaN angles, no servo topic for a log without
servos, settled sweep states, the play's speed)."""

from __future__ import annotations

import numpy as np
import pytest

from hsa_cli.model import load_rig
from hsa_cli.recording import read_recording
from hsa_cli.recording.csv_table import (
    HEADER,
    THETA_COLS,
    export_samples_csv,
    import_samples_csv,
    read_samples_csv,
)

from ..conftest import REPO
from .kinds import KINDS, make_kind
from .test_validity import invalid_messages

PLAYS = sorted((REPO / "recordings" / "plays").glob("*.mcap"))


def _round_trip(src, tmp_path):
    rec = read_recording(src)
    rig = load_rig()
    first = tmp_path / "first.csv"
    rep1 = export_samples_csv(rec, first, "base", "platform")
    back = tmp_path / "back.mcap"
    rep = import_samples_csv(first, back, rig)
    assert rep.rows == rep1.rows > 0
    second = tmp_path / "second.csv"
    rep2 = export_samples_csv(read_recording(back), second, "base", "platform")
    assert rep2.outside_servo_range == rep2.not_tracked == rep2.unpaired == 0
    assert second.read_text() == first.read_text()
    return rec, read_samples_csv(first), read_recording(back), first


@pytest.mark.parametrize("kind", KINDS)
def test_round_trip_every_kind(kind, tmp_path):
    src = make_kind(kind, tmp_path / f"{kind}.mcap")
    rec, cols, back, first = _round_trip(src, tmp_path)
    header = first.read_text().splitlines()[0].split(",")
    assert header[: len(HEADER)] == HEADER
    assert invalid_messages(back.path) == {}
    theta = np.stack([cols[c] for c in THETA_COLS], 1)
    if kind == "log_no_servos":
        assert np.isnan(theta).all() and not back.has_topic("/servo/state")
        assert header == HEADER
    else:
        # frames 0..19: every servo off; channel C off until frame 60
        off = np.isnan(theta).all(1)
        assert off.sum() >= 15 and np.isnan(theta[:, 2]).sum() > off.sum()
        s = back.servo_state
        np.testing.assert_array_equal(np.isnan(s.theta_deg), np.isnan(theta))
        np.testing.assert_allclose(s.theta_deg[~off, 0], theta[~off, 0])
        assert s.moving[1:].any()
    # what export left out (untracked, no pose) is not in the table: every row tracked
    p = back.pose("platform")
    assert p.tracking_valid.all() and len(p) == len(cols["time_s"])
    np.testing.assert_allclose(
        p.position_m * 1000,
        np.stack([cols[f"platform_{c}"] for c in ("x_mm", "y_mm", "z_mm")], 1),
        atol=1e-6,
    )
    np.testing.assert_allclose(p.time_s, cols["time_s"], atol=1e-6)
    if kind == "sweep":
        assert header[-1] == "state"
        assert {s["index"] for s in back.sweep_states} == {0, 2}  # the settled ones
        assert set(np.unique(cols["state"]).tolist()) == {-1, 0, 2}
    if kind == "play":
        assert header[-1] == "speed_rpm"
        fin = cols["speed_rpm"][np.isfinite(cols["speed_rpm"])]
        assert fin.size and (fin == 15.0).all()
        assert back.metadata["speed_rpm"] == "15.0"
        assert np.nanmax(back.servo_targets.speed_rpm) == 15.0


@pytest.mark.parametrize("path", PLAYS, ids=[p.name for p in PLAYS])
def test_round_trip_committed_plays(path, tmp_path):
    """The sample plays made by `hsa play` on the simulated rig (real servo-off samples at
    the start, real dropouts)."""
    rec, cols, back, _first = _round_trip(path, tmp_path)
    assert np.isfinite(cols["speed_rpm"]).any()
    assert back.metadata["speed_rpm"] == rec.metadata["speed_rpm"]
    assert invalid_messages(back.path) == {}


def test_there_are_committed_plays():
    assert len(PLAYS) == 3
