"""The one run loop's Recorder (hsa_cli.recorder): servo schedule, extras, frame draining."""

from __future__ import annotations

import numpy as np
import pytest

from hsa_cli.clock import FastClock, RealClock
from hsa_cli.hardware.servos import ServoArray
from hsa_cli.mocap import BodyPose, MocapFrame, MocapStats
from hsa_cli.protocols import (
    MocapSource,
    RecordingSink,
    ServoPort,
    ServoReader,
    SweepSink,
    VirtualClock,
)
from hsa_cli.recorder import Recorder


class Servos:
    def __init__(self, clock):
        self.clock, self.reads = clock, 0

    def pulses_us(self):
        self.reads += 1
        return np.full(4, 1500.0)

    def positions_deg(self):
        return np.full(4, 90.0)

    def is_moving(self):
        return True


class Mocap:
    """One frame per poll at the current clock time (after waiting the timeout)."""

    def __init__(self, clock):
        self.clock, self.n, self.stats = clock, 0, MocapStats()

    def poll(self, timeout_s=0.0):
        self.clock.sleep(timeout_s)
        self.n += 1
        t = self.clock.now()
        return [MocapFrame(self.n, t, t, {"base": BodyPose("base", 1, (0, 0, 0), (0, 0, 0, 1))})]

    def body_names(self):
        return ["base"]

    def close(self):
        pass


class Sink:
    def __init__(self):
        self.frames, self.servo = [], []

    def write_mocap_frame(self, f):
        self.frames.append(f)

    def write_servo_state(self, t, theta, pulse, moving):
        self.servo.append((t, np.asarray(theta), np.asarray(pulse), moving))


def _rec(**kw):
    clock = FastClock(start_s=1000.0)
    servos, mocap, sink = Servos(clock), Mocap(clock), Sink()
    return clock, servos, sink, Recorder(sink, mocap, clock, servos=servos, **kw)


def test_servo_samples_keep_a_fixed_grid_and_extras_do_not_move_it():
    clock, servos, sink, rec = _rec(servo_hz=10.0)
    rec.sample_servos()  # t = 1000.0: the grid starts here
    assert rec.next_servo_s == pytest.approx(1000.1)
    clock.sleep(0.03)
    rec.sample_servos(False, extra=True)  # a state change at 1000.03: off the grid
    assert rec.next_servo_s == pytest.approx(1000.1) and not rec.moving
    clock.sleep(0.08)  # 1000.11: due
    assert rec.sample_if_due()
    assert rec.next_servo_s == pytest.approx(1000.2)  # still on the grid, no drift
    assert [round(t, 3) for t, *_ in sink.servo] == [1000.0, 1000.03, 1000.11]
    assert rec.servo_samples == 3 and rec.last_servo_s == pytest.approx(1000.11)


def test_a_stall_resumes_the_grid_from_now_without_a_burst():
    clock, servos, sink, rec = _rec(servo_hz=10.0)
    rec.sample_servos()
    clock.sleep(1.05)  # ten periods missed
    assert rec.sample_if_due() and not rec.sample_if_due()
    assert rec.next_servo_s == pytest.approx(1001.15)
    assert len(sink.servo) == 2


def test_pulse_to_theta_saves_the_second_read_and_matches_the_pulses():
    clock, servos, sink, rec = _rec(pulse_to_theta=lambda p: (p - 1500.0) / 10.0)
    rec.sample_servos()
    t, theta, pulse, moving = sink.servo[0]
    assert np.all(theta == 0.0) and np.all(pulse == 1500.0) and moving
    _, servos2, sink2, rec2 = _rec()
    rec2.sample_servos()
    assert np.all(sink2.servo[0][1] == 90.0)  # positions_deg without pulse_to_theta


def test_drain_writes_counts_and_stamps_frames_and_checks_for_a_stop_first():
    calls = []
    clock, servos, sink, rec = _rec(before_look=lambda: calls.append("look"))
    frames = rec.look(0.25)
    assert len(frames) == 1 and sink.frames == frames and rec.frames_written == 1
    assert rec.last_frame_s == clock.now() and calls == ["look"] and len(sink.servo) == 1
    _, _, sink2, rec2 = _rec(write_frames=False)
    got = rec2.drain()
    assert sink2.frames == [] and rec2.frames == 1 and rec2.frames_written == 0
    rec2.write_frames(got)  # the caller keeps what it wants (the sweep's window)
    assert sink2.frames == got and rec2.frames_written == 1

    def stop():
        raise KeyboardInterrupt

    _, _, sink3, rec3 = _rec(before_look=stop)
    with pytest.raises(KeyboardInterrupt):
        rec3.look(0.0)
    assert sink3.frames == [] and sink3.servo == []  # the stop comes before any write


def _members(proto):
    """A protocol's methods and attributes (its own and its bases')."""
    out = set()
    for c in proto.__mro__:
        if c.__module__ == "hsa_cli.protocols" or c.__name__ == "Clock":
            out |= {n for n in vars(c) if not n.startswith("_")}
            out |= set(vars(c).get("__annotations__", {}))
    return out


def test_the_real_classes_satisfy_the_protocols():
    from hsa_cli.recording import RecordingWriter
    from hsa_cli.sim.rig import SimMocapSource

    assert isinstance(FastClock(), VirtualClock) and not isinstance(RealClock(), VirtualClock)
    assert {"now", "sleep", "advance_to"} <= _members(VirtualClock)
    for cls, proto, attrs in (
        (ServoArray, ServoPort, {"last_mode"}),
        (ServoArray, ServoReader, set()),
        (RecordingWriter, SweepSink, set()),
        (RecordingWriter, RecordingSink, set()),
        (SimMocapSource, MocapSource, {"stats"}),
    ):
        members = _members(proto)
        assert members and attrs <= members
        missing = sorted(n for n in members - attrs if not callable(getattr(cls, n, None)))
        assert missing == [], (cls.__name__, proto.__name__, missing)
