"""Writer speed: microseconds per two-body mocap frame, hsa RecordingWriter vs a plain loop.

* baseline: the mcap library's ``Writer`` (zstd chunks) with ``json.dumps`` per message,
  writing the same messages the recording format v1 has per frame (a PoseInFrame, a
  FrameTransform and an hsa.Tracking per body);
* hsa: ``RecordingWriter.write_mocap_frame`` with a FastClock (so chunks close every 0.5 s
  of simulated time, as in a simulated sweep), plus a 50 Hz ``write_servo_state``.

Both files are checked by reading them back with the mcap library's own reader. Also
times ``write_sweep_state`` (schema check included) against ``jsonschema.validate``.
Prints us per frame, frames per second and the ratio (target: <= 12 us per frame).
Run: python bench/bench_write.py [--frames N]
"""

from __future__ import annotations

import argparse
import json
import math
import tempfile
import time
from pathlib import Path

import numpy as np
from mcap.reader import make_reader
from mcap.writer import CompressionType, Writer

from hsa_cli.clock import FastClock
from hsa_cli.mocap import BodyPose, MocapFrame
from hsa_cli.recording import RecordingWriter
from hsa_cli.recording.layouts import schema_text

TARGET_US = 12.0
T0 = 1_767_225_600.0


def frames(n: int) -> list[MocapFrame]:
    rng = np.random.default_rng(0)
    noise = rng.normal(0, 1e-4, (n, 2, 3)).tolist()
    out = []
    for i in range(n):
        a = 1e-4 * i
        out.append(
            MocapFrame(
                i,
                i / 120,
                T0 + i / 120,
                {
                    "base": BodyPose(
                        "base", 1, tuple(noise[i][0]), (0.0, 0.0, 0.0, 1.0), True, 1e-4
                    ),
                    "platform": BodyPose(
                        "platform",
                        2,
                        (noise[i][1][0], noise[i][1][1], 0.15),
                        (math.sin(a), 0.0, 0.0, math.cos(a)),
                        True,
                        2e-4,
                    ),
                },
            )
        )
    return out


def baseline(path: Path, fr: list[MocapFrame]) -> float:
    t = time.perf_counter()
    with open(path, "wb") as fh:
        w = Writer(fh, compression=CompressionType.ZSTD)
        w.start(profile="", library="bench")
        sids = {
            n: w.register_schema(n, "jsonschema", schema_text(n).encode())
            for n in ("foxglove.PoseInFrame", "foxglove.FrameTransform", "hsa.Tracking")
        }
        tf = w.register_channel("/tf", "json", sids["foxglove.FrameTransform"])
        chans = {
            b: (
                w.register_channel(f"/mocap/{b}/pose", "json", sids["foxglove.PoseInFrame"]),
                w.register_channel(f"/mocap/{b}/tracking", "json", sids["hsa.Tracking"]),
            )
            for b in ("base", "platform")
        }
        dumps = json.dumps
        for f in fr:
            t_ns = round(f.host_time_s * 1e9)
            stamp = {"sec": t_ns // 1_000_000_000, "nsec": t_ns % 1_000_000_000}
            for name, b in f.bodies.items():
                pos = dict(zip("xyz", b.position_m, strict=True))
                rot = dict(zip("xyzw", b.quat_xyzw, strict=True))
                pc, tc = chans[name]
                w.add_message(
                    pc,
                    t_ns,
                    dumps(
                        {
                            "timestamp": stamp,
                            "frame_id": "world",
                            "pose": {"position": pos, "orientation": rot},
                        }
                    ).encode(),
                    t_ns,
                )
                w.add_message(
                    tf,
                    t_ns,
                    dumps(
                        {
                            "timestamp": stamp,
                            "parent_frame_id": "world",
                            "child_frame_id": name,
                            "translation": pos,
                            "rotation": rot,
                        }
                    ).encode(),
                    t_ns,
                )
                w.add_message(
                    tc,
                    t_ns,
                    dumps(
                        {
                            "timestamp": stamp,
                            "body": name,
                            "body_id": b.body_id,
                            "valid": b.tracking_valid,
                            "mean_error_m": b.mean_error_m,
                            "frame_number": f.frame_number,
                            "motive_time_s": f.motive_time_s,
                        }
                    ).encode(),
                    t_ns,
                )
        w.finish()
    return time.perf_counter() - t


def ours(path: Path, fr: list[MocapFrame]) -> float:
    clock = FastClock(T0)
    theta = [90.0, 91.0, 92.0, 93.0]
    pulse = [1500.0, 1510.0, 1520.0, 1530.0]
    t = time.perf_counter()
    with RecordingWriter(path, clock=clock, command="bench_write", background_flush=False) as w:
        for i, f in enumerate(fr):
            clock.advance_to(f.host_time_s)
            if i % 12 == 0:  # ~50 Hz servo state beside 120 Hz mocap, as in a sweep
                w.write_servo_state(f.host_time_s, theta, pulse, False)
            w.write_mocap_frame(f)
    return time.perf_counter() - t


def sweep_states(d: Path) -> tuple[float, float]:
    """ms per write_sweep_state (its dependency-free schema check, recording/jsoncheck.py,
    included) and per jsonschema.validate (what the writer once did)."""
    import jsonschema

    from hsa_cli.jsonable import jsonable
    from hsa_cli.recording import PoseArrays, sweep_state_summary
    from hsa_cli.recording.layouts import schema

    n = 60
    p = PoseArrays(
        T0 + np.arange(n) / 120,
        np.zeros(n),
        np.arange(n),
        np.full((n, 3), 0.1),
        np.tile([0.0, 0.0, 0.0, 1.0], (n, 1)),
        np.ones(n, bool),
        np.zeros(n),
    )
    st = sweep_state_summary(1, [90.0] * 4, p, p, t_start_s=T0, t_end_s=T0 + 1)
    with RecordingWriter(d / "states.mcap", background_flush=False) as w:
        t = time.perf_counter()
        for _ in range(200):
            w.write_sweep_state(st)
        ours = (time.perf_counter() - t) / 200
    t = time.perf_counter()
    for _ in range(20):
        jsonschema.validate(jsonable(dict(st)), schema("hsa.SweepState"))
    return ours * 1e3, (time.perf_counter() - t) / 20 * 1e3


def count(path: Path) -> int:
    with open(path, "rb") as fh:
        return sum(1 for _ in make_reader(fh).iter_messages())


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=50_000)
    args = ap.parse_args()
    fr = frames(args.frames)
    with tempfile.TemporaryDirectory() as d:
        pb, po = Path(d) / "baseline.mcap", Path(d) / "hsa.mcap"
        t_base = baseline(pb, fr)
        t_ours = ours(po, fr)
        n_base, n_ours = count(pb), count(po)
        sb, so = pb.stat().st_size, po.stat().st_size
        ms_state, ms_validate = sweep_states(Path(d))
    n = args.frames
    print(f"two-body mocap frames: {n:,}")
    print(
        f"mcap Writer + json.dumps: {t_base:7.2f} s  {t_base / n * 1e6:6.1f} us/frame  "
        f"({n_base:,} messages, {sb / 1e6:.1f} MB)"
    )
    print(
        f"hsa RecordingWriter:      {t_ours:7.2f} s  {t_ours / n * 1e6:6.1f} us/frame  "
        f"({n_ours:,} messages incl. servo state, {so / 1e6:.1f} MB)"
    )
    print(
        f"ratio: {t_base / t_ours:.1f}x faster; {t_ours / n * 1e6 / TARGET_US:.2f} of the "
        f"{TARGET_US:g} us/frame target"
    )
    print(
        f"write_sweep_state: {ms_state:.2f} ms per state (jsonschema.validate alone, as "
        f"before: {ms_validate:.2f} ms)"
    )


if __name__ == "__main__":
    main()
