"""Reader memory: peak RSS of reading a recording, for a short one and one 4x as long, old
reader vs new, side by side.

Writes (once, cached in /tmp) two recordings of 120 Hz two-body mocap frames plus 50 Hz
servo states with the real RecordingWriter: ``--frames`` frames and 4x as many. Each
measurement runs in a fresh subprocess, which reads the file the way ``hsa evaluate`` does
(``read_recording``, then ``pose()`` of both bodies and ``servo_state``) and reports its
peak RSS (VmHWM of /proc/self/status, counted from its exec: a child's ru_maxrss can start
at its parent's RSS, which grows while it writes the files) and the size of the arrays.

* old: the monolithic reader (``hsa_cli/recording/mcap_io.py`` at git revision ``--old``,
  which held the whole file and every decompressed chunk);
* new: ``hsa_cli.recording`` (streams chunk by chunk; holds the decoded arrays).

Run: python bench/bench_read_memory.py [--frames N] [--old REV]
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import math
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

OLD_REV = "98e9a1f"  # the last commit with the monolithic mcap_io reader
# modules it imports that have moved since: old name -> new
MOVED = {"hsa_cli.sim.clock": "hsa_cli.clock", "hsa_cli.recording.inputs": "hsa_cli.inputs"}
ROOT = Path(__file__).resolve().parents[1]


def write(path: Path, frames: int) -> None:
    from hsa_cli.clock import FastClock
    from hsa_cli.mocap import BodyPose, MocapFrame
    from hsa_cli.recording import RecordingWriter

    clock = FastClock()
    rng = np.random.default_rng(0)
    noise = rng.normal(0, 1e-4, (frames, 2, 3)).tolist()
    tmp = path.with_name(path.name + ".tmp")
    with RecordingWriter(
        tmp, clock=clock, command="bench_read_memory", background_flush=False, force=True
    ) as w:
        for i in range(frames):
            clock.sleep(1 / 120)
            t = clock.now()
            a = 1e-4 * i
            if i % 12 == 0:
                w.write_servo_state(t, [90.0, 91.0, 92.0, 93.0], [1500.0] * 4, False)
            w.write_mocap_frame(
                MocapFrame(
                    i,
                    i / 120,
                    t,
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
    os.replace(tmp, path)


def child(impl: str, path: str, old_file: str) -> None:
    if impl == "old":
        spec = importlib.util.spec_from_file_location("old_mcap_io", old_file)
        assert spec is not None and spec.loader is not None
        mod = importlib.util.module_from_spec(spec)
        sys.modules["old_mcap_io"] = mod  # dataclasses look their module up
        for was, now in MOVED.items():  # modules the old reader imports by their old names
            sys.modules.setdefault(was, importlib.import_module(now))
        spec.loader.exec_module(mod)
        read = mod.read_recording
    else:
        from hsa_cli.recording import read_recording as read
    t = time.perf_counter()
    rec = read(path)
    arrays = 0
    for body in ("base", "platform"):
        p = rec.pose(body)
        arrays += sum(getattr(p, f).nbytes for f in p.__dataclass_fields__)
    s = rec.servo_state
    arrays += sum(getattr(s, f).nbytes for f in s.__dataclass_fields__)
    dt = time.perf_counter() - t
    with open("/proc/self/status") as f:
        peak_kib = int(next(line for line in f if line.startswith("VmHWM:")).split()[1])
    print(json.dumps({"peak_mb": peak_kib / 1024, "arrays_mb": arrays / 2**20, "s": dt}))


def measure(impl: str, path: Path, old_file: Path) -> dict[str, float]:
    out = subprocess.run(
        [sys.executable, __file__, "--child", impl, str(path), str(old_file)],
        capture_output=True,
        text=True,
        check=True,
        cwd=ROOT,
    )
    return json.loads(out.stdout.strip().splitlines()[-1])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=100_000, help="frames of the short file")
    ap.add_argument("--old", default=OLD_REV, help="git revision of the old reader")
    ap.add_argument("--child", nargs=3, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        child(*args.child)
        return
    paths = []
    for n in (args.frames, 4 * args.frames):
        p = Path(f"/tmp/hsa_bench_mem_{n}.mcap")
        if not p.exists():
            write(p, n)
        paths.append((n, p))
    with tempfile.TemporaryDirectory() as d:
        old_file = Path(d) / "old_mcap_io.py"
        old_file.write_text(
            subprocess.run(
                ["git", "show", f"{args.old}:hsa_cli/recording/mcap_io.py"],
                cwd=ROOT,
                capture_output=True,
                text=True,
                check=True,
            ).stdout
        )
        print(
            f"{'frames':>9} {'file MB':>8} | {'old peak MB':>11} {'new peak MB':>11} | "
            f"{'arrays MB':>9} | {'old s':>6} {'new s':>6}"
        )
        for n, p in paths:
            old = measure("old", p, old_file)
            new = measure("new", p, old_file)
            print(
                f"{n:>9,} {p.stat().st_size / 1e6:>8.1f} | {old['peak_mb']:>11.0f} "
                f"{new['peak_mb']:>11.0f} | {new['arrays_mb']:>9.0f} | {old['s']:>6.2f} "
                f"{new['s']:>6.2f}"
            )


if __name__ == "__main__":
    main()
