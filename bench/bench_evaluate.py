"""Benchmark: `hsa evaluate` on a one-hour recording at 120 Hz (issue 8: target < 5 s).

Builds (once, cached) a recording of 3600 s of motion capture at 120 Hz (432 000 frames,
base and platform bodies) with servo states at 50 Hz (180 000), the composite-like input
turning round, poses from a coupled "truth" model. Then times what `hsa evaluate REC
--json` does — reading included — stage by stage, and prints the figures.

Run:  python bench/bench_evaluate.py [--seconds 3600] [--rebuild] [--cache DIR]
"""

from __future__ import annotations

import argparse
import math
import tempfile
import time
from pathlib import Path

import numpy as np

from hsa_cli import evaluation as ev
from hsa_cli import evaluation_run as cli_eval
from hsa_cli import kinematics
from hsa_cli.mocap import BodyPose, MocapFrame
from hsa_cli.model import Model, load_rig
from hsa_cli.recording import RECORDING_FORMAT, RecordingWriter, read_recording

TARGET_S = 5.0
MOCAP_HZ = 120.0
SERVO_HZ = 50.0
T0 = 1_767_225_600.0


def build(path: Path, seconds: float) -> None:
    rig = load_rig(None)
    truth = Model(rig.hsa_spacing_mm, 0.11 * np.eye(4) + 0.004 * (1 - np.eye(4)), np.full(4, 121.0))
    az = np.radians([45, -45, -135, 135])

    def theta(t):
        return 90 - 60 * np.cos(2 * math.pi * t[:, None] / 40.0 - az[None, :])

    t_m = np.arange(0.0, seconds, 1 / MOCAP_HZ)
    t_s = np.arange(-0.1, seconds + 0.1, 1 / SERVO_HZ)
    pred = kinematics.predict(theta(t_m), truth)
    R = kinematics.rotation_from_arc(pred.kappa_per_mm, pred.phi_rad, pred.s_mm)
    rng = np.random.default_rng(1)
    pos_m = pred.position_mm / 1000.0 + rng.normal(0, 2e-4, (t_m.size, 3))
    quat = kinematics.quat_from_matrix(R)
    th_s = theta(t_s)
    pulse = np.stack([s.pulse_from_theta(th_s[:, j]) for j, s in enumerate(rig.servos)], 1)
    base = BodyPose("base", 1, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0, 1.0))
    tmp = path.with_suffix(".partial")
    t_build = time.perf_counter()
    with RecordingWriter(
        tmp,
        rig=rig,
        command="bench_evaluate",
        simulated=True,
        metadata={"speed_rpm": 15, "note": "synthetic benchmark"},
        background_flush=False,
    ) as w:
        j = 0
        for i in range(t_m.size):
            while j < t_s.size and t_s[j] <= t_m[i]:
                w.write_servo_state(T0 + t_s[j], th_s[j], pulse[j], True)
                j += 1
            w.write_mocap_frame(
                MocapFrame(
                    i,
                    t_m[i],
                    T0 + t_m[i],
                    {
                        "base": base,
                        "platform": BodyPose("platform", 2, tuple(pos_m[i]), tuple(quat[i])),
                    },
                )
            )
        for k in range(j, t_s.size):
            w.write_servo_state(T0 + t_s[k], th_s[k], pulse[k], True)
    tmp.replace(path)
    print(
        f"built {path} ({path.stat().st_size / 1e6:.1f} MB) in "
        f"{time.perf_counter() - t_build:.1f} s"
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=3600.0)
    ap.add_argument("--rebuild", action="store_true")
    ap.add_argument("--cache", type=Path, default=Path(tempfile.gettempdir()) / "hsa-bench")
    args = ap.parse_args()
    args.cache.mkdir(parents=True, exist_ok=True)
    # the format version in the name: a cached file from an older writer is not reused
    path = args.cache / f"evaluate_{int(args.seconds)}s_120hz_v{RECORDING_FORMAT}.mcap"
    if args.rebuild or not path.exists():
        build(path, args.seconds)

    rig = load_rig(None)
    t0 = time.perf_counter()
    rec = read_recording(path)
    t1 = time.perf_counter()
    # The reader's share, topic by topic, then the evaluation's own pairing and alignment
    # (what samples_from_recording does, on the decoded arrays).
    b = rec.pose(rig.base_body)
    p = rec.pose(rig.platform_body)
    ta = time.perf_counter()
    servo = rec.servo_state
    n_servo = len(servo)
    tb = time.perf_counter()
    samples, counts = ev.samples_from_streams(
        b.time_s,
        b.frame_number,
        b.position_m,
        b.quat_xyzw,
        b.tracking_valid,
        p.frame_number,
        p.position_m,
        p.quat_xyzw,
        p.tracking_valid,
        servo.time_s,
        servo.theta_deg,
        speed_rpm=15.0,
    )
    t2 = time.perf_counter()
    mine_align_s = t2 - tb
    models = {"model": rig.uncoupled_model(), "baseline": rig.uncoupled_model()}
    result = ev.evaluate(samples, models, rig.d_mm, rig.base_offset, rig.platform_offset)
    t3 = time.perf_counter()
    d = result.as_dict(by_speed=True)
    t4 = time.perf_counter()
    # End to end as the command runs it (fresh read, models loaded from config).
    t5 = time.perf_counter()
    cli_eval.run_evaluation([path], None, "uncoupled", None, 2.0, 0.0)[0].as_dict(True)
    t6 = time.perf_counter()
    # --csv: one row per sample (csv module for the header and names, numbers joined).
    with tempfile.TemporaryDirectory() as tmp_dir:
        csv_path = Path(tmp_dir) / "errors.csv"
        cli_eval.write_error_csv(csv_path, result, [path.name])
        t7 = time.perf_counter()
        csv_mb = csv_path.stat().st_size / 1e6

    n_frames = len(rec.pose("base"))
    print(
        f"recording: {n_frames} mocap frames x 2 bodies, {n_servo} servo states, {args.seconds:g} s"
    )
    print(f"  reader: open                     {t1 - t0:7.2f} s")
    print(f"  reader: decode two bodies' poses {ta - t1:7.2f} s")
    print(f"  reader: decode servo states      {tb - ta:7.2f} s")
    print(f"  pair, drop, align (evaluation)   {mine_align_s:7.2f} s")
    print(f"  observe + predict + errors (x2)  {t3 - t2:7.2f} s")
    print(f"  statistics (all + by speed)      {t4 - t3:7.2f} s")
    total = t4 - t0
    print(
        f"  total                            {total:7.2f} s   target < {TARGET_S:g} s  "
        f"ratio {total / TARGET_S:.2f}"
    )
    print(
        f"  of which evaluation (not reader) {mine_align_s + t4 - t2:7.2f} s   ratio "
        f"{(mine_align_s + t4 - t2) / TARGET_S:.2f}"
    )
    print(f"  end to end (run_evaluation)      {t6 - t5:7.2f} s   ratio {(t6 - t5) / TARGET_S:.2f}")
    print(
        f"  samples evaluated {d['models']['model']['n_samples']} (dropped outside servo "
        f"range {counts.outside_servo_range}, untracked {counts.untracked}); "
        f"position error mean {d['models']['model']['position_error_mm']['mean']:.2f} mm"
    )
    print(f"  throughput {n_frames / (t6 - t5):,.0f} frames/s")
    print(
        f"  --csv (write_error_csv)          {t7 - t6:7.2f} s   {len(result.samples)} rows, "
        f"{csv_mb:.0f} MB"
    )


if __name__ == "__main__":
    main()
