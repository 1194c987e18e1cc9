"""Benchmark: `hsa sweep` timing against its lower bound, and servo travel gray vs lex.

1. Servo travel of the default 7^4 = 2401-state grid (and the bench grid) in Gray order
   against lexicographic order (pure computation).
2. A sweep of a small grid on the simulated rig in REAL time (wall clock, the twin's
   physics on its own thread, mocap at 120 Hz, the real Maestro driver against the byte
   emulator, a real MCAP file), with a short dwell. Its wall duration is compared with the
   lower bound: the sum of the servo moves at the set speed plus the minimum dwell
   (settle window + record window) per state. Target: within 10 %.

What the ratio measures: the runner's own overhead (serial round trips, writing and
flushing, frame quantisation of the settle decision) and the platform's physical settling
after the servos stop (the twin's HSAs creep with a 0.3 s time constant). At slow speeds
the HSAs follow the servos during the move and settle almost at once; at full speed the
creep tail adds about a second per state, which no sweep can avoid (shown with --speed-rpm
0 for full speed).

Run:  python bench/bench_sweep.py [--speed-rpm 2] [--max 30] [--step 30]
      [--settle-window 1.0] [--record-window 0.5] [--also-lex]
(16 states at 2 rpm take about a minute of wall time per order.)
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np

from hsa_cli.backends import open_rig
from hsa_cli.model import load_rig
from hsa_cli.recording.mcap_io import RecordingWriter, read_recording
from hsa_cli.sweep import (
    RunnerSettings,
    SettleSettings,
    SweepRunner,
    grid_from_range,
    order_indices,
    plan_sweep,
    travel_deg,
)

TARGET_RATIO = 1.10


def travel_report(grid, label: str) -> None:
    gray = travel_deg(grid.theta_from_index(order_indices(grid, "gray"))).sum()
    lex = travel_deg(grid.theta_from_index(order_indices(grid, "lex"))).sum()
    print(f"servo travel, {label} ({grid.n_states} states): gray {gray:,.0f} deg, lex "
          f"{lex:,.0f} deg, lex/gray = {lex / gray:.2f}")


def timed_sweep(order: str, args: argparse.Namespace, tmp: Path) -> dict:
    rig = load_rig()
    grid = grid_from_range(0, args.max, args.step)
    plan = plan_sweep(grid, order)
    speed = None if args.speed_rpm == 0 else args.speed_rpm
    settle = SettleSettings(window_s=args.settle_window, record_window_s=args.record_window,
                            max_dwell_s=args.max_dwell)
    handle = open_rig(rig_flag="sim", rig=rig, real_time=True, seed=args.seed)
    try:
        clock = handle.clock
        # Start at the first state, so the bound and the run both begin there.
        handle.servos.move(plan.theta_deg[0], wait=True)
        clock.sleep(3.0)  # the twin's first settling after power-up is not sweep time
        start = handle.servos.positions_deg()
        lo, _hi = plan.duration_bounds_s(speed, settle, start)
        path = tmp / f"bench_{order}.mcap"
        with RecordingWriter(path, rig=rig, simulated=True, clock=clock) as w:
            runner = SweepRunner(plan, servos=handle.servos, mocap=handle.mocap, writer=w,
                                 clock=clock, base_body=rig.base_body,
                                 platform_body=rig.platform_body, settle=settle,
                                 settings=RunnerSettings(speed_rpm=speed))
            t0 = time.perf_counter()
            result = runner.run()
            wall = time.perf_counter() - t0
    finally:
        handle.close()
    rec = read_recording(path)
    st = rec.servo_state
    measured_travel = float(np.nansum(np.abs(np.diff(st.theta_deg, axis=0)))) if len(st) else 0
    settle_s = [s["t_settled_s"] - s["t_still_s"] for s in result.summaries
                if s["status"] == "settled"]
    return {"order": order, "states": plan.n_states, "settled": result.count("settled"),
            "retried": result.retried, "wall_s": wall, "bound_s": lo, "ratio": wall / lo,
            "overhead_per_state_s": (wall - lo) / plan.n_states,
            "settle_after_stop_mean_s": float(np.mean(settle_s)) if settle_s else float("nan"),
            "plan_travel_deg": float(plan.travel_deg(start).sum()),
            "recorded_travel_deg": measured_travel, "frames": len(rec.pose(rig.platform_body))}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--speed-rpm", type=float, default=2.0, help="servo speed (0 = full)")
    ap.add_argument("--max", type=float, default=30.0, help="grid max, deg")
    ap.add_argument("--step", type=float, default=30.0, help="grid step, deg")
    ap.add_argument("--settle-window", type=float, default=1.0, help="s")
    ap.add_argument("--record-window", type=float, default=0.5, help="s")
    ap.add_argument("--max-dwell", type=float, default=10.0, help="s")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--also-lex", action="store_true", help="time a lex-order run too")
    args = ap.parse_args()
    import jsonschema  # noqa: F401 - the writer imports it on the first summary (~1 s); not sweep time

    travel_report(grid_from_range(0, 180, 30), "default grid 0..180 step 30")
    travel_report(grid_from_range(0, args.max, args.step),
                  f"bench grid 0..{args.max:g} step {args.step:g}")
    speed = "full speed" if args.speed_rpm == 0 else f"{args.speed_rpm:g} rpm"
    print(f"real-time sweep on the simulated rig at {speed}, min dwell "
          f"{args.settle_window + args.record_window:g} s (settle window "
          f"{args.settle_window:g} + record {args.record_window:g}):")
    with tempfile.TemporaryDirectory() as d:
        for order in ("gray", "lex") if args.also_lex else ("gray",):
            r = timed_sweep(order, args, Path(d))
            verdict = "OK" if r["ratio"] <= TARGET_RATIO else "ABOVE TARGET"
            print(f"  {order}: {r['states']} states ({r['settled']} settled, {r['retried']} "
                  f"retried) in {r['wall_s']:.1f} s; lower bound {r['bound_s']:.1f} s; "
                  f"ratio {r['ratio']:.3f} (target <= {TARGET_RATIO:.2f}: {verdict})")
            print(f"    overhead {r['overhead_per_state_s'] * 1000:.0f} ms/state; platform "
                  f"settled {r['settle_after_stop_mean_s']:.2f} s after the servos stopped "
                  f"(window {args.settle_window:g} s); travel planned "
                  f"{r['plan_travel_deg']:.0f} deg, recorded {r['recorded_travel_deg']:.0f} deg;"
                  f" {r['frames']} frames")


if __name__ == "__main__":
    main()
