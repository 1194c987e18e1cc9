"""`hsa evaluate` memory: peak RSS for 1 x F, 4 x F and 1 x 4F frames, baseline vs current.

Writes (once, cached in --cache) two synthetic play-like recordings with the real
RecordingWriter: F frames and 4F frames of 120 Hz two-body motion capture (poses made by a
coupled "truth" model, the composite-like input turning round, 0.2 mm noise) and 60 Hz
servo states. The folders evaluated: one F-frame recording, four of them (hard links to the
same file) and one 4F-frame recording. Each measurement runs ``python -m hsa_cli evaluate
FOLDER --json`` (plus ``--args``) in a fresh child process, which reports its own peak RSS
(VmHWM, Linux): the current checkout, and ``--baseline REV`` checked out into a temporary
git worktree (removed afterwards), interleaved. Both must print the same JSON.

Per frame (and per hour of 120 Hz, 432 000 frames): what a further F frames cost, as more
recordings (4 x F - 1 x F) and as a longer recording (1 x 4F - 1 x F), over 3F frames.

Run: python bench/bench_evaluate_memory.py [--frames F] [--baseline REV] [--runs N]
     [--args "--csv /tmp/e.csv --force"] [--cache DIR]
glibc's malloc keeps some freed memory (its mmap threshold grows with the arrays freed);
``MALLOC_MMAP_THRESHOLD_=131072 python bench/...`` measures without that (children inherit it).
"""

from __future__ import annotations

import argparse
import math
import os
import shlex
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
BASELINE_REV = "0251cbe"  # the last commit before evaluate went one recording at a time
MOCAP_HZ = 120.0
SERVO_HZ = 60.0
FRAMES_PER_HOUR = int(3600 * MOCAP_HZ)
T0 = 1_767_225_600.0


def build(path: Path, frames: int) -> None:
    """A play-like recording of ``frames`` mocap frames (see the module docstring)."""
    from hsa_cli import kinematics
    from hsa_cli.clock import FastClock
    from hsa_cli.mocap import BodyPose, MocapFrame
    from hsa_cli.model import Model, load_rig
    from hsa_cli.recording import RecordingWriter

    rig = load_rig(None)
    truth = Model(rig.hsa_spacing_mm, 0.11 * np.eye(4) + 0.004 * (1 - np.eye(4)), np.full(4, 121.0))
    az = np.radians([45, -45, -135, 135])

    def theta(t: np.ndarray) -> np.ndarray:
        return 90 - 60 * np.cos(2 * math.pi * t[:, None] / 40.0 - az[None, :])

    t_m = np.arange(frames) / MOCAP_HZ
    t_s = np.arange(-0.1, t_m[-1] + 0.1, 1 / SERVO_HZ)
    pred = kinematics.predict(theta(t_m), truth)
    rot = kinematics.rotation_from_arc(pred.kappa_per_mm, pred.phi_rad, pred.s_mm)
    rng = np.random.default_rng(1)
    pos = (pred.position_mm / 1000.0 + rng.normal(0, 2e-4, (frames, 3))).tolist()
    quat = kinematics.quat_from_matrix(rot).tolist()
    th = theta(t_s)
    pulse = np.stack([s.pulse_from_theta(th[:, j]) for j, s in enumerate(rig.servos)], 1).tolist()
    th_l, ts_l, tm_l = th.tolist(), (T0 + t_s).tolist(), (T0 + t_m).tolist()
    base = BodyPose("base", 1, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0, 1.0))
    tmp = path.with_name(path.name + ".partial")
    t_build = time.perf_counter()
    with RecordingWriter(
        tmp,
        rig=rig,
        command="bench_evaluate_memory",
        simulated=True,
        metadata={"speed_rpm": 15, "note": "synthetic benchmark"},
        background_flush=False,
        clock=FastClock(),
        force=True,
    ) as w:
        j = 0
        for i in range(frames):
            while j < len(ts_l) and ts_l[j] <= tm_l[i]:
                w.write_servo_state(ts_l[j], th_l[j], pulse[j], True)
                j += 1
            bodies = {
                "base": base,
                "platform": BodyPose("platform", 2, tuple(pos[i]), tuple(quat[i])),
            }
            w.write_mocap_frame(MocapFrame(i, t_m[i], tm_l[i], bodies))
        for k in range(j, len(ts_l)):
            w.write_servo_state(ts_l[k], th_l[k], pulse[k], True)
    os.replace(tmp, path)
    print(
        f"built {path} ({path.stat().st_size / 1e6:.0f} MB) in "
        f"{time.perf_counter() - t_build:.0f} s",
        file=sys.stderr,
    )


def folders(cache: Path, frames: int) -> dict[str, Path]:
    """The three folders evaluated: 1 x F, 4 x F (hard links), 1 x 4F."""
    from hsa_cli.recording import RECORDING_FORMAT

    out = {}
    for n in (frames, 4 * frames):
        rec = cache / f"play_{n}_v{RECORDING_FORMAT}.mcap"
        if not rec.exists():
            build(rec, n)
        out[n] = rec
    dirs = {
        "1 x F": [out[frames]],
        "4 x F": [out[frames]] * 4,
        "1 x 4F": [out[4 * frames]],
    }
    made = {}
    for label, files in dirs.items():
        d = cache / f"{label.replace(' ', '')}_{frames}"
        if d.exists():
            shutil.rmtree(d)
        d.mkdir()
        for k, f in enumerate(files):
            os.link(f, d / f"run{k + 1}.mcap")
        made[label] = d
    return made


# The child reports its own peak (VmHWM: the high-water mark of this process image since
# exec). ru_maxrss from wait4 is not it: a child's starts at its parent's RSS at the fork.
CHILD = """
import atexit, os, runpy, sys
def _report():
    with open("/proc/self/status") as f:
        hwm = next(line for line in f if line.startswith("VmHWM:"))
    with open(os.environ["HSA_BENCH_HWM"], "w") as out:
        out.write(hwm.split()[1])
atexit.register(_report)
sys.argv = ["hsa", *sys.argv[1:]]
runpy.run_module("hsa_cli", run_name="__main__")
"""


def measure(tree: Path, folder: Path, extra: list[str]) -> tuple[float, float, str]:
    """(peak RSS MB, wall s, stdout) of ``hsa evaluate FOLDER --json`` run from ``tree``."""
    with tempfile.TemporaryDirectory() as d:
        hwm = Path(d) / "hwm"
        env = dict(os.environ, PYTHONPATH=str(tree), HSA_BENCH_HWM=str(hwm))
        cmd = [sys.executable, "-c", CHILD, "evaluate", str(folder), "--json", *extra]
        t = time.perf_counter()
        out = subprocess.run(cmd, cwd=tree, env=env, capture_output=True, text=True)
        wall = time.perf_counter() - t
        if out.returncode != 0:
            raise SystemExit(
                f"hsa {shlex.join(cmd[3:])} (in {tree}) exited {out.returncode}: "
                + out.stderr[-2000:]
            )
        return int(hwm.read_text()) / 1024, wall, out.stdout  # kB


def worktree(rev: str, where: Path) -> Path:
    subprocess.run(
        ["git", "worktree", "add", "--detach", "--quiet", str(where), rev],
        cwd=ROOT,
        check=True,
    )
    return where


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=100_000, help="F, frames of the short file")
    ap.add_argument("--baseline", default=BASELINE_REV, help="git revision to compare with")
    ap.add_argument("--runs", type=int, default=1, help="runs of each (the smallest peak)")
    ap.add_argument("--args", default="", help="more hsa evaluate arguments, e.g. '--csv X'")
    ap.add_argument(
        "--cache", type=Path, default=Path(tempfile.gettempdir()) / "hsa-bench-evaluate-memory"
    )
    args = ap.parse_args()
    args.cache.mkdir(parents=True, exist_ok=True)
    dirs = folders(args.cache, args.frames)
    extra = shlex.split(args.args)
    tmp = Path(tempfile.mkdtemp(prefix="hsa-bench-baseline-"))
    base_tree = tmp / "tree"
    try:
        worktree(args.baseline, base_tree)
        trees = {args.baseline: base_tree, "current": ROOT}
        peak: dict[tuple[str, str], float] = {}
        wall: dict[tuple[str, str], float] = {}
        for label, d in dirs.items():
            outputs = {}
            for _ in range(args.runs):
                for name, tree in trees.items():  # interleaved: a busy moment hits both
                    mb, s, out = measure(tree, d, extra)
                    peak[name, label] = min(mb, peak.get((name, label), math.inf))
                    wall[name, label] = min(s, wall.get((name, label), math.inf))
                    outputs[name] = out
            same = outputs[args.baseline] == outputs["current"]
            old, new = peak[args.baseline, label], peak["current", label]
            print(
                f"{label:>7}: peak RSS {args.baseline} {old:6.0f} MB, current {new:6.0f} MB, "
                f"ratio {old / new:4.2f}x; wall {wall[args.baseline, label]:5.1f} s / "
                f"{wall['current', label]:5.1f} s; same JSON: {'yes' if same else 'NO'}"
            )
    finally:
        subprocess.run(
            ["git", "worktree", "remove", "--force", str(base_tree)], cwd=ROOT, check=False
        )
        shutil.rmtree(tmp, ignore_errors=True)
    f3 = 3 * args.frames
    print(f"a further {f3:,} frames (peak RSS; an hour of 120 Hz is {FRAMES_PER_HOUR:,} frames):")
    for name in trees:
        more = (peak[name, "4 x F"] - peak[name, "1 x F"]) * 2**20 / f3
        longer = (peak[name, "1 x 4F"] - peak[name, "1 x F"]) * 2**20 / f3
        print(
            f"  {name:>8}: as more recordings {more:6.0f} B/frame "
            f"({more * FRAMES_PER_HOUR / 2**20:5.0f} MB per hour), as a longer recording "
            f"{longer:6.0f} B/frame ({longer * FRAMES_PER_HOUR / 2**20:5.0f} MB per hour)"
        )


if __name__ == "__main__":
    main()
