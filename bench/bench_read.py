"""Reader speed: one million pose messages into numpy arrays, hsa reader vs a plain loop.

Writes (once, cached in /tmp) a recording of 500 000 mocap frames with two bodies, i.e.
1 000 000 foxglove.PoseInFrame messages (plus their /tf and hsa.Tracking messages), with
the real RecordingWriter. Then times:

* baseline: the mcap library's ``make_reader(f).iter_messages(topics=<the two pose
  topics>)`` with ``json.loads`` per message, appending position and quaternion to lists,
  then ``np.array`` -- positions and quaternions only;
* hsa, same output: ``read_recording(path)`` and ``rec.positions(body)`` for both bodies --
  positions and quaternions (the ratio is taken on this);
* hsa, full: ``rec.pose(body)`` -- also the tracking flags, errors, frame numbers and Motive
  times joined in from /mocap/<body>/tracking (twice the messages decoded).

Prints both times, messages per second and the ratio (target >= 3x).
Run: python bench/bench_read.py [--frames N] [--rewrite]
"""

from __future__ import annotations

import argparse
import json
import math
import os
import time
from pathlib import Path

import numpy as np
from mcap.reader import make_reader

from hsa_cli.clock import FastClock
from hsa_cli.mocap import BodyPose, MocapFrame
from hsa_cli.recording import RECORDING_FORMAT, RecordingWriter, read_recording


def write(path: Path, frames: int) -> None:
    clock = FastClock()
    rng = np.random.default_rng(0)
    noise = rng.normal(0, 1e-4, (frames, 2, 3))
    tmp = path.with_name(path.name + ".tmp")
    with RecordingWriter(
        tmp,
        clock=clock,
        command="bench_read",
        metadata={"bench_frames": str(frames)},
        background_flush=False,
        force=True,
    ) as w:
        for i in range(frames):
            clock.sleep(0.001)
            a = 1e-4 * i
            q = (math.sin(a), 0.0, 0.0, math.cos(a))
            w.write_mocap_frame(
                MocapFrame(
                    i,
                    i / 1000,
                    clock.now(),
                    {
                        "base": BodyPose(
                            "base", 1, tuple(noise[i, 0]), (0.0, 0.0, 0.0, 1.0), True, 1e-4
                        ),
                        "platform": BodyPose(
                            "platform", 2, tuple(noise[i, 1] + (0, 0, 0.15)), q, i % 97 != 0, 2e-4
                        ),
                    },
                )
            )
    os.replace(tmp, path)


def baseline(path: Path) -> dict[str, np.ndarray]:
    pos: dict[str, list] = {"/mocap/base/pose": [], "/mocap/platform/pose": []}
    quat: dict[str, list] = {"/mocap/base/pose": [], "/mocap/platform/pose": []}
    with open(path, "rb") as fh:
        for _schema, channel, message in make_reader(fh).iter_messages(topics=list(pos)):
            m = json.loads(message.data)
            p, o = m["pose"]["position"], m["pose"]["orientation"]
            pos[channel.topic].append((p["x"], p["y"], p["z"]))
            quat[channel.topic].append((o["x"], o["y"], o["z"], o["w"]))
    return {t: np.array(v) for t, v in pos.items()} | {
        t + "#q": np.array(v) for t, v in quat.items()
    }


def ours(path: Path, full: bool = False) -> dict[str, np.ndarray]:
    rec = read_recording(path)
    out = {}
    for body in ("base", "platform"):
        if full:
            p = rec.pose(body)
            pos, quat = p.position_m, p.quat_xyzw
        else:
            _t, pos, quat = rec.positions(body)
        out[f"/mocap/{body}/pose"] = pos
        out[f"/mocap/{body}/pose#q"] = quat
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=500_000, help="mocap frames (2 poses each)")
    ap.add_argument("--rewrite", action="store_true", help="rewrite the cached file")
    ap.add_argument("--path", default=None, help="where to cache the recording")
    args = ap.parse_args()
    path = Path(args.path or f"/tmp/hsa_bench_read_{args.frames}_v{RECORDING_FORMAT}.mcap")
    if args.rewrite or not path.exists():
        t = time.perf_counter()
        write(path, args.frames)
        print(
            f"wrote {path} ({path.stat().st_size / 1e6:.1f} MB) in {time.perf_counter() - t:.1f} s"
        )
    n = 2 * args.frames
    t = time.perf_counter()
    mine = ours(path)
    t_ours = time.perf_counter() - t
    crc = read_recording(path).data_crc  # checked while reading; "absent" in older files
    t = time.perf_counter()
    full = ours(path, full=True)
    t_full = time.perf_counter() - t
    t = time.perf_counter()
    base = baseline(path)
    t_base = time.perf_counter() - t
    for k in base:
        assert np.allclose(base[k], mine[k]) and np.allclose(base[k], full[k]), k
    print(f"pose messages:        {n:,}  (data-section CRC: {crc})")
    print(f"iter_messages + json: {t_base:8.2f} s  ({n / t_base:,.0f} msg/s)")
    print(f"hsa positions():      {t_ours:8.2f} s  ({n / t_ours:,.0f} msg/s)")
    print(f"hsa pose() + tracking:{t_full:8.2f} s  ({n / t_full:,.0f} pose msg/s)")
    print(f"ratio (same output):  {t_base / t_ours:8.1f}x  (target >= 3x)")
    print(f"ratio (with tracking):{t_base / t_full:8.1f}x")


if __name__ == "__main__":
    main()
