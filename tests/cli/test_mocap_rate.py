"""Frame rates: `hsa mocap bodies` and `hsa log`'s progress report 120 Hz for a 120 Hz stream.

`hsa mocap bodies` said 121.9 Hz for the NatNet emulator's 120 Hz: it divided the frames
by the span of their *receipt* times, and frames that arrive in a burst (a receiver thread
scheduled late, a server catching up, the frames queued during the handshake) shorten that
span. The stream's rate comes from the server's own clock: frame numbers over Motive's
timestamps. `hsa log`'s progress divided the frames of the last second by a whole second
before a second had passed (12 fps at 0.1 s of a 120 Hz stream) and counted a frame on
both edges of its window.
"""

from __future__ import annotations

import json
import time

import pytest
from typer.testing import CliRunner

from hsa_cli.cli.app import app
from hsa_cli.clock import FastClock
from hsa_cli.mocap import BodyPose, BodySurvey, MocapFrame, MocapStats
from hsa_cli.recording.logger import log_session
from hsa_cli.sim.natnet_server import NatNetServer

runner = CliRunner()
RATE_HZ = 120.0


def _pose(name: str, body_id: int) -> BodyPose:
    return BodyPose(name, body_id, (0.1, 0.2, 0.1 * body_id), (0.0, 0.0, 0.0, 1.0), True, 1e-4)


def _frame(n: int, host_time_s: float, motive_time_s: float | None = None) -> MocapFrame:
    motive = n / RATE_HZ if motive_time_s is None else motive_time_s
    return MocapFrame(n, motive, host_time_s, {"base": _pose("base", 1)})


# -- BodySurvey.rate_hz ------------------------------------------------------------------


def test_frames_received_in_a_burst_do_not_raise_the_rate():
    """1 s of a 120 Hz stream whose first 12 frames were received together, 0.1 s late
    (what a receiver that was not scheduled sees): the receipt span is 0.9 s, not 1 s."""
    survey = BodySurvey()
    t0 = 1000.0
    for n in range(121):
        survey.add(_frame(n, t0 + max(n / RATE_HZ, 0.1)))
    assert survey.frames == 121
    assert survey.rate_hz == pytest.approx(RATE_HZ, abs=1e-9)


def test_lost_frames_do_not_lower_the_stream_rate():
    """Every third frame lost on the way: the stream still runs at 120 Hz (the listing
    counts the frames received; the source's stats count the lost ones)."""
    survey = BodySurvey()
    kept = [n for n in range(360) if n % 3 != 2]
    for n in kept:
        survey.add(_frame(n, 50.0 + n / RATE_HZ + 0.002 * (n % 5)))
    assert survey.frames == len(kept)
    assert survey.rate_hz == pytest.approx(RATE_HZ, abs=1e-9)


def test_a_restarted_server_clock_is_skipped_not_averaged_in():
    """Motive restarted mid-watch: frame numbers and timestamps start again from 0; the
    jump back is no interval of the stream."""
    survey = BodySurvey()
    for n in range(100):
        survey.add(_frame(5000 + n, 10.0 + n / RATE_HZ, 400.0 + n / RATE_HZ))
    for n in range(100):
        survey.add(_frame(n, 11.5 + n / RATE_HZ))
    assert survey.rate_hz == pytest.approx(RATE_HZ, abs=1e-9)


def test_without_server_timestamps_the_receipt_times_count_intervals():
    """A source with no timestamps of its own (all zero): n frames over the span of their
    n - 1 intervals of receipt time."""
    survey = BodySurvey()
    for n in range(240):
        survey.add(_frame(n, 7.0 + n / RATE_HZ, motive_time_s=0.0))
    assert survey.rate_hz == pytest.approx(RATE_HZ, abs=1e-9)


def test_one_frame_has_no_rate():
    survey = BodySurvey()
    assert survey.rate_hz is None
    survey.add(_frame(1, 3.0))
    assert survey.rate_hz is None


# -- hsa mocap bodies --------------------------------------------------------------------


class Feed:
    """The emulator's source: two tracked bodies; with ``stall_s``, the first call after a
    client has connected takes that long, so the emulator sends the frames it owes in one
    burst (as a loaded server or network does), received all at once."""

    def __init__(self, stall_s: float = 0.0) -> None:
        self.stall_s = stall_s
        self.server: NatNetServer | None = None

    def __call__(self):
        if self.stall_s and self.server is not None and self.server.clients:
            time.sleep(self.stall_s)
            self.stall_s = 0.0
        return [_pose("base", 1), _pose("platform", 2)]


@pytest.mark.parametrize("stall_s", [0.0, 0.2], ids=["steady", "burst"])
def test_emulator_at_120_hz_reports_120(stall_s):
    feed = Feed(stall_s)
    with NatNetServer(feed, bodies=[(1, "base"), (2, "platform")], rate_hz=RATE_HZ) as server:
        feed.server = server
        r = runner.invoke(
            app, ["mocap", "bodies", "--mocap", server.url, "--seconds", "1", "--json"]
        )
    assert r.exit_code == 0, r.output
    obj = json.loads(r.stdout)
    assert obj["frames"] > 60
    assert obj["rate_hz"] == pytest.approx(RATE_HZ, abs=0.5)


def test_simulated_rig_reports_its_120_hz():
    """The simulated rig's stream (120 Hz, with its dropouts): the rate is the stream's,
    not lowered by the frames it drops (119.6 Hz before)."""
    r = runner.invoke(app, ["mocap", "bodies", "--mocap", "sim", "--seconds", "5", "--json"])
    assert r.exit_code == 0, r.output
    obj = json.loads(r.stdout)
    assert obj["rate_hz"] == pytest.approx(RATE_HZ, abs=0.05)
    r = runner.invoke(app, ["mocap", "bodies", "--mocap", "sim", "--seconds", "5"])
    head = r.stdout.splitlines()[0]
    dropped = obj["stats"]["dropped_frames"]
    assert f"{obj['frames']} frames in 5 s (120.0 Hz" in head
    if dropped:
        assert f"{dropped} dropped" in head


# -- hsa log's progress ------------------------------------------------------------------


class StreamAt:
    """A MocapSource at ``rate_hz`` on a FastClock, frames on an exact grid."""

    def __init__(self, clock: FastClock, rate_hz: float) -> None:
        self.clock = clock
        self.dt = 1.0 / rate_hz
        self.t0 = clock.now()
        self.n = 0
        self.stats = MocapStats()

    def body_names(self):
        return ["base", "platform"]

    def poll(self, timeout_s: float = 0.0):
        t_next = self.t0 + (self.n + 1) * self.dt
        if self.clock.now() < t_next:
            self.clock.advance_to(min(t_next, self.clock.now() + timeout_s))
        out = []
        while self.t0 + (self.n + 1) * self.dt <= self.clock.now():
            self.n += 1
            t = self.t0 + self.n * self.dt
            out.append(MocapFrame(self.n, self.n * self.dt, t, {"base": _pose("base", 1)}))
        self.stats.frames += len(out)
        return out

    def close(self):
        pass


class _NullWriter:
    path = "null.mcap"

    def write_mocap_frame(self, f):
        pass

    def write_servo_state(self, *a):
        pass


def test_log_progress_reports_the_stream_rate_from_the_first_status():
    clock = FastClock()
    seen: list[tuple[float, float]] = []
    st = log_session(
        _NullWriter(),
        StreamAt(clock, RATE_HZ),
        clock,
        duration_s=3.0,
        status_interval_s=0.25,
        on_status=lambda s: seen.append((s.elapsed_s, s.frame_rate_hz)),
    )
    assert st.stopped_by == "duration"
    later = [(t, hz) for t, hz in seen if t >= 0.2]
    assert len(later) >= 8
    for t, hz in later:
        assert hz == pytest.approx(RATE_HZ, abs=0.5), (t, hz)
    assert st.frame_rate_hz == pytest.approx(RATE_HZ, abs=0.5)
