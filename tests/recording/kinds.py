"""Recordings shaped like each kind hsa writes, for round-trip tests: a log with servos, a
log without servos, a sweep (settled states, a retried and a bad one) and a play (servo
targets with a speed). Each has what real rigs give: servos off at first (pulse 0, no
angle), untracked samples, frames Motive sent without a finite pose."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from hsa_cli.clock import FastClock
from hsa_cli.mocap import BodyPose, MocapFrame
from hsa_cli.model import load_rig
from hsa_cli.recording import PoseArrays, RecordingWriter
from hsa_cli.recording.summary import sweep_state_summary

T0 = 1_767_225_600.0
KINDS = ("log_servos", "log_no_servos", "sweep", "play")


def _quat(i: int) -> tuple[float, float, float, float]:
    a = 0.002 * i
    return (math.sin(a) * 0.6, math.sin(a) * 0.8, 0.0, math.cos(a))


def make_kind(kind: str, path: Path, n: int = 240) -> Path:
    """Write a recording of ``kind`` (one of KINDS) at ``path``; 120 Hz frames."""
    assert kind in KINDS
    clock = FastClock(T0)
    rig = load_rig()
    meta = {"speed_rpm": 15.0} if kind == "play" else {}
    with RecordingWriter(
        path,
        rig=rig,
        clock=clock,
        simulated=True,
        seed=3,
        command=f"test {kind}",
        background_flush=False,
        **meta,
    ) as w:
        for i in range(n):
            t = T0 + i / 120
            clock.advance_to(t)
            plat_ok = i % 23 != 7
            plat_pos = (0.001 * i, -0.0005 * i, 0.12 + 1e-5 * i)
            if i == 50:
                plat_pos = (math.nan, 0.0, 0.0)  # a frame Motive sent without a pose
            w.write_mocap_frame(
                MocapFrame(
                    1000 + i,
                    10 + i / 120,
                    t,
                    {
                        "base": BodyPose(
                            "base", 1, (0.01, 0.02, 0.001), (0.0, 0.0, 0.0, 1.0), i % 31 != 3, 1e-4
                        ),
                        "platform": BodyPose("platform", 2, plat_pos, _quat(i), plat_ok, 2e-4),
                        "tool": BodyPose("tool", 3, (0.5, 0.5, 0.5), (0.0, 0.0, 0.0, 1.0)),
                    },
                )
            )
            if kind == "log_no_servos" or i % 2:
                continue
            # servos: all off for the first 20 frames, channel C off until frame 60
            theta = [10 + 0.25 * i, 20.0, 30.0 + 0.1 * i if i >= 60 else math.nan, 40.0]
            pulse = [
                float(p)
                for p in np.array(
                    [s.pulse_from_theta(x) for s, x in zip(rig.servos, theta, strict=True)]
                )
            ]
            if i < 60:
                pulse[2] = 0.0
            if i < 20:
                theta, pulse = [math.nan] * 4, [0.0] * 4
            w.write_servo_state(t, theta, pulse, moving=i >= 20)
            if kind == "play" and i % 40 == 0:
                w.write_servo_targets(t, theta, pulse, 15.0)
        if kind == "sweep":
            for idx, (a, b, status) in enumerate(
                [(70, 110, "settled"), (120, 160, "bad"), (170, 230, "settled")]
            ):
                k = np.arange(a, b)
                pa = PoseArrays(
                    T0 + k / 120,
                    k / 120,
                    k,
                    np.zeros((len(k), 3)),
                    np.tile([0, 0, 0, 1.0], (len(k), 1)),
                    np.ones(len(k), bool),
                    np.zeros(len(k)),
                )
                w.write_sweep_state(
                    sweep_state_summary(
                        idx,
                        [0, 30, 60, 90],
                        pa,
                        pa,
                        status=status,
                        attempts=2 if idx else 1,
                        t_settled_s=T0 + a / 120,
                        t_end_s=T0 + (b - 1) / 120,
                    ),
                    time_s=T0 + (b - 1) / 120,
                )
    return path
