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

3. The FAST-clock sweep (``hsa sweep --rig sim``: default twin, default settle criterion,
   a real MCAP file), the figure of issues 5/6 ("a full 2401-state sweep in seconds"):
   wall and CPU time, frames, and the per-frame CPU split between the simulated rig
   (physics + mocap samples), the MCAP writer and the rest (runner, settle detector,
   Maestro driver and emulator), for --log-frames all and window. ``--fast-step 30``
   runs the full 2401-state grid; the default (60: 256 states) is projected to 2401
   states by the state count.

4. The progress display (hsa_cli.cli.progress, what `hsa sweep`/`hsa play` draw on stderr):
   CPU per update call in plain-line and bar mode, and what the runner's two updates per
   state cost a full 2401-state sweep.

5. Predictive settle against waiting (issue 15), side by side in the same run: a
   fast-clock sweep of the ``--compare-step`` grid (30: the full 2401 states) with
   ``--settle wait`` and ``--settle model`` on the same twin (same seed), each fitted with
   ``hsa fit`` (default model), both evaluated with ``hsa evaluate``'s library on the
   same held-out ``hsa play composite`` runs: rig minutes (target: model <= 30 for the
   full grid, from 76.9), how the states were decided, and the held-out mean position
   error of each fit (target: model within 2 % of wait).

The real-time sweep (2.) runs with both settle methods too, each against its own lower
bound (the model's least dwell is the fit's start plus its shortest window), and the model
once more with the rig's time constant known from that run (`SweepRunner(creep=)`, as a
plan run in stages does): a short bench run is otherwise dominated by the first states,
which wait while the time constant is learnt.

Run:  python bench/bench_sweep.py [--speed-rpm 0] [--max 30] [--step 30]
      [--settle-window 0.5] [--record-window 0.5] [--also-lex] [--fast-step 60]
      [--compare-step 30] [--play-speeds 5,30] [--no-compare] [--no-real-time]
(Defaults: full speed and the sweep's default windows, the issue-15 target; the figures
of issues 5/6 were taken with --speed-rpm 2 --settle-window 1.0. 16 states at full speed
take ~30 s of wall time with wait and ~15 s with model; at 2 rpm about a minute each; the
settle comparison on the full grid about two to three minutes.)
"""

from __future__ import annotations

import argparse
import dataclasses
import tempfile
import time
from collections import Counter
from pathlib import Path

import numpy as np

from hsa_cli.backends import open_rig
from hsa_cli.model import load_rig
from hsa_cli.recording import RecordingWriter, read_recording
from hsa_cli.sweep import (
    RunnerSettings,
    SettleSettings,
    SweepRunner,
    grid_from_range,
    move_times_s,
    order_indices,
    plan_sweep,
    travel_deg,
)
from hsa_cli.sweep_recording import state_summary

TARGET_RATIO = 1.15  # issue 15 (today 1.45 at full speed)
FULL_GRID_STATES = 2401


class _Timed:
    """Wraps a callable and accumulates the CPU time spent inside it."""

    def __init__(self, fn) -> None:
        self.fn = fn
        self.cpu_s = 0.0

    def __call__(self, *a, **k):
        t = time.process_time()
        try:
            return self.fn(*a, **k)
        finally:
            self.cpu_s += time.process_time() - t


def fast_sweep(step_deg: float, log_frames: str, tmp: Path, seed: int) -> dict:
    """One fast-clock sweep as `hsa sweep --rig sim` runs it, with the CPU split."""
    rig = load_rig()
    plan = plan_sweep(grid_from_range(0, 180, step_deg), "gray")
    handle = open_rig(rig_flag="sim", rig=rig, seed=seed)
    path = tmp / f"fast_{log_frames}.mcap"
    try:
        sim = handle.sim
        sim._advance = adv = _Timed(sim._advance)  # the clock listener calls this attribute
        clock = handle.clock
        clock._listeners[:] = [lambda a, b: adv(b)]
        with RecordingWriter(path, rig=rig, simulated=True, clock=clock) as w:
            wr = [
                _Timed(getattr(w, n))
                for n in (
                    "write_mocap_frame",
                    "write_mocap_frames",
                    "write_servo_state",
                    "write_servo_targets",
                    "write_sweep_state",
                    "flush",
                )
                if hasattr(w, n)
            ]
            for t in wr:
                setattr(w, t.fn.__name__, t)
            runner = SweepRunner(
                plan,
                servos=handle.servos,
                mocap=handle.mocap,
                writer=w,
                summarize=state_summary,
                clock=clock,
                base_body=rig.base_body,
                platform_body=rig.platform_body,
                settings=RunnerSettings(log_frames=log_frames),
            )
            t0, c0, s0 = time.perf_counter(), time.process_time(), clock.now()
            result = runner.run()
            cpu, wall, sim_s = time.process_time() - c0, time.perf_counter() - t0, clock.now() - s0
            frames = handle.mocap.stats.frames
    finally:
        handle.close()
    write_s = sum(t.cpu_s for t in wr)
    return {
        "states": plan.n_states,
        "settled": result.count("settled"),
        "wall_s": wall,
        "cpu_s": cpu,
        "sim_time_s": sim_s,
        "frames": frames,
        "frames_written": runner.frames_written,
        "sim_cpu_s": adv.cpu_s,
        "write_cpu_s": write_s,
        "rest_cpu_s": cpu - adv.cpu_s - write_s,
        "sim_per_state_s": sim_s / max(plan.n_states, 1),
        "mb": path.stat().st_size / 1e6,
    }


def fast_report(args: argparse.Namespace, tmp: Path) -> None:
    scale = FULL_GRID_STATES / grid_from_range(0, 180, args.fast_step).n_states
    what = (
        "full 2401-state grid"
        if scale == 1
        else f"step {args.fast_step:g} grid, projected x{scale:.2f} to 2401 states"
    )
    print(f"fast-clock sweep on the simulated rig, default twin and settle criterion ({what}):")
    for mode in ("all", "window"):
        r = fast_sweep(args.fast_step, mode, tmp, args.seed)
        f = max(r["frames"], 1)
        print(
            f"  --log-frames {mode:6s}: {r['states']} states ({r['settled']} settled), "
            f"{r['sim_time_s'] / r['states']:.2f} s sim/state, {r['frames']:,} frames "
            f"({r['frames_written']:,} written, {r['mb']:.1f} MB); wall {r['wall_s']:.1f} s, "
            f"CPU {r['cpu_s']:.1f} s -> 2401 states: wall {r['wall_s'] * scale:.1f} s, "
            f"CPU {r['cpu_s'] * scale:.1f} s, {r['mb'] * scale:.0f} MB"
        )
        print(
            f"    CPU per frame received: {1e6 * r['cpu_s'] / f:.1f} us = sim "
            f"{1e6 * r['sim_cpu_s'] / f:.1f} + recording writer (frames, servo state, "
            f"summaries, flushes) {1e6 * r['write_cpu_s'] / f:.1f}"
            f" + runner/settle detector/Maestro driver {1e6 * r['rest_cpu_s'] / f:.1f}"
        )


def progress_report(n_calls: int = 200_000) -> None:
    """CPU per RunProgress.update (lines written to a null stream; the bar to a terminal-
    like null stream, redrawn by rich's own thread at most 10 times a second)."""
    import io

    from hsa_cli.cli.progress import RunProgress

    class Null(io.StringIO):
        def __init__(self, tty: bool) -> None:
            super().__init__()
            self.tty = tty

        def isatty(self) -> bool:
            return self.tty

        def write(self, s: str) -> int:
            return len(s)

    print("progress display (hsa_cli.cli.progress):")
    for mode, tty in (("lines", False), ("bar", True)):
        with RunProgress("sweep", n_calls, unit="states", stream=Null(tty)) as p:
            t = time.process_time()
            for k in range(n_calls):
                p.update(done=k + 1, status="settled 1  retried 0  timeout 0  bad 0")
            cpu = time.process_time() - t
        per = cpu / n_calls
        print(
            f"  {mode:5s}: {per * 1e6:.2f} us CPU per update; a 2401-state sweep (2 "
            f"updates per state): {2 * FULL_GRID_STATES * per * 1e3:.1f} ms"
            + (f"; {p.lines_written} lines for {n_calls:,} updates" if mode == "lines" else "")
        )


def travel_report(grid, label: str) -> None:
    gray = travel_deg(grid.theta_from_index(order_indices(grid, "gray"))).sum()
    lex = travel_deg(grid.theta_from_index(order_indices(grid, "lex"))).sum()
    print(
        f"servo travel, {label} ({grid.n_states} states): gray {gray:,.0f} deg, lex "
        f"{lex:,.0f} deg, lex/gray = {lex / gray:.2f}"
    )


def timed_sweep(
    order: str, args: argparse.Namespace, tmp: Path, method: str = "wait", creep=None
) -> dict:
    """One real-time sweep; ``creep``: a CreepEstimator from an earlier run on the rig
    (the model then needs no learning states)."""
    rig = load_rig()
    grid = grid_from_range(0, args.max, args.step)
    plan = plan_sweep(grid, order)
    speed = None if args.speed_rpm == 0 else args.speed_rpm
    settle = SettleSettings(
        window_s=args.settle_window,
        record_window_s=args.record_window,
        max_dwell_s=args.max_dwell,
        method=method,
    )
    handle = open_rig(rig_flag="sim", rig=rig, real_time=True, seed=args.seed)
    try:
        clock = handle.clock
        # Start at the first state, so the bound and the run both begin there.
        handle.servos.move(plan.theta_deg[0], wait=True)
        clock.sleep(3.0)  # the twin's first settling after power-up is not sweep time
        start = handle.servos.positions_deg()
        lo, _hi = plan.duration_bounds_s(speed, settle, start)
        path = tmp / f"bench_{order}_{method}{'_known' if creep is not None else ''}.mcap"
        with RecordingWriter(path, rig=rig, simulated=True, clock=clock) as w:
            runner = SweepRunner(
                plan,
                servos=handle.servos,
                mocap=handle.mocap,
                writer=w,
                summarize=state_summary,
                clock=clock,
                base_body=rig.base_body,
                platform_body=rig.platform_body,
                settle=settle,
                settings=RunnerSettings(speed_rpm=speed),
                creep=creep,
            )
            t0 = time.perf_counter()
            result = runner.run()
            wall = time.perf_counter() - t0
    finally:
        handle.close()
    rec = read_recording(path)
    st = rec.servo_state
    measured_travel = float(np.nansum(np.abs(np.diff(st.theta_deg, axis=0)))) if len(st) else 0
    settle_s = [
        s["t_settled_s"] - s["t_still_s"] for s in result.summaries if s["status"] == "settled"
    ]
    # Per state: from the end of the previous state (the run's start for the first) to its
    # own end, against its share of the bound (SweepPlan.state_bounds_s); "steady" = the
    # states the model decided (the first few states of a run wait while the rig's time
    # constant is learnt: a 16-state bench run is dominated by them, a 2401-state sweep not)
    moves = move_times_s(plan.theta_deg, speed, start)
    ends = [result.t_start_s] + [s["t_end_s"] for s in result.summaries]
    dur = np.diff(np.asarray(ends, dtype=float))
    share = plan.state_bounds_s(speed, settle, start)[: len(dur)]
    steady = np.array([s.get("settle_method") == "model" for s in result.summaries])
    wait_bound = float(moves.sum()) + plan.n_states * settle.min_dwell_s
    return {
        "order": order,
        "method": method,
        "methods": dict(Counter(s.get("settle_method") for s in result.summaries)),
        "states": plan.n_states,
        "settled": result.count("settled"),
        "retried": result.retried,
        "wall_s": wall,
        "bound_s": lo,
        "ratio": wall / lo,
        "overhead_per_state_s": (wall - lo) / plan.n_states,
        "settle_after_stop_mean_s": float(np.mean(settle_s)) if settle_s else float("nan"),
        "plan_travel_deg": float(plan.travel_deg(start).sum()),
        "recorded_travel_deg": measured_travel,
        "frames": len(rec.pose(rig.platform_body)),
        "wait_bound_s": wait_bound,
        "ratio_to_wait_bound": wall / wait_bound,
        "steady_states": int(steady.sum()),
        "steady_ratio": float(dur[steady].sum() / share[steady].sum()) if steady.any() else None,
        "creep": runner.creep,
    }


def _hsa(args: list[str]) -> None:
    """Run an hsa command in-process (as `hsa demo` does); raise on a non-zero exit."""
    from typer.testing import CliRunner

    from hsa_cli.cli.app import app

    r = CliRunner().invoke(app, args)
    if r.exit_code != 0:
        raise SystemExit(f"hsa {' '.join(args)} failed ({r.exit_code}): {r.output[-400:]}")


def settle_sweep(method: str, step_deg: float, tmp: Path, seed: int) -> dict:
    """One fast-clock sweep with ``--settle method`` to an MCAP file: rig time and how
    the states were decided."""
    rig = load_rig()
    plan = plan_sweep(grid_from_range(0, 180, step_deg), "gray")
    handle = open_rig(rig_flag="sim", rig=rig, seed=seed)
    path = tmp / f"sweep_{method}.mcap"
    try:
        with RecordingWriter(
            path,
            rig=rig,
            simulated=True,
            clock=handle.clock,
            metadata={"sweep_grid": plan.grid.describe()},
        ) as w:
            runner = SweepRunner(
                plan,
                servos=handle.servos,
                mocap=handle.mocap,
                writer=w,
                summarize=state_summary,
                clock=handle.clock,
                base_body=rig.base_body,
                platform_body=rig.platform_body,
                settle=dataclasses.replace(SettleSettings(), method=method),
                settings=RunnerSettings(log_frames="none"),
            )
            t0 = time.perf_counter()
            result = runner.run()
            wall = time.perf_counter() - t0
    finally:
        handle.close()
    return {
        "path": path,
        "states": plan.n_states,
        "settled": result.count("settled"),
        "rig_min": (result.t_end_s - result.t_start_s) / 60.0,
        "wall_s": wall,
        "methods": dict(Counter(s["settle_method"] for s in result.summaries)),
        "tau_s": runner.creep.tau_s,
    }


def compare_report(args: argparse.Namespace, tmp: Path) -> None:
    from hsa_cli.evaluation_run import run_evaluation

    n = grid_from_range(0, 180, args.compare_step).n_states
    print(
        f"settle model vs wait: fast-clock sweeps of {n} states (step {args.compare_step:g}), "
        f"hsa fit, held-out hsa play composite at {args.play_speeds} rpm, seed {args.seed}:"
    )
    plays = tmp / "plays"
    _hsa(
        [
            "play",
            "composite",
            "--rig",
            "sim",
            "--seed",
            str(args.seed + 100),
            "--speeds",
            args.play_speeds,
            "--out",
            str(plays),
            "--quiet",
        ]
    )
    rows = {}
    for method in ("wait", "model"):
        r = settle_sweep(method, args.compare_step, tmp, args.seed)
        model_path = tmp / f"model_{method}.toml"
        _hsa(["fit", "recordings", str(r["path"]), "--out", str(model_path)])
        ev = run_evaluation([plays], model_path, "uncoupled", None, 2.0, 0.0, keep="stats")[0]
        rep = ev.reports()["model"]
        r["play_error_mm"] = rep.position_error_mm.mean
        r["play_samples"] = len(ev.samples)
        rows[method] = r
    for method, r in rows.items():
        decided = ", ".join(f"{k} {v}" for k, v in sorted(r["methods"].items()))
        print(
            f"  --settle {method:5s}: {r['rig_min']:6.1f} rig-min ({r['settled']}/{r['states']} "
            f"settled; {decided}; wall {r['wall_s']:.0f} s); held-out play position error "
            f"{r['play_error_mm']:.4f} mm mean over {r['play_samples']} samples"
        )
    w, m = rows["wait"], rows["model"]
    rel = m["play_error_mm"] / w["play_error_mm"] - 1.0
    scale = FULL_GRID_STATES / n
    print(
        f"  model/wait: rig time x{m['rig_min'] / w['rig_min']:.2f} "
        f"({m['rig_min'] * scale:.1f} vs {w['rig_min'] * scale:.1f} rig-min for 2401 states; "
        f"target <= 30: {'OK' if m['rig_min'] * scale <= 30 else 'ABOVE TARGET'}); play error "
        f"{rel:+.2%} (target within 2 %: {'OK' if abs(rel) <= 0.02 else 'OUTSIDE TARGET'}); "
        f"rig creep tau learnt {m['tau_s']:.3f} s"
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--speed-rpm", type=float, default=0.0, help="servo speed (0 = full)")
    ap.add_argument("--max", type=float, default=30.0, help="grid max, deg")
    ap.add_argument("--step", type=float, default=30.0, help="grid step, deg")
    ap.add_argument("--settle-window", type=float, default=0.5, help="s")
    ap.add_argument("--record-window", type=float, default=0.5, help="s")
    ap.add_argument("--max-dwell", type=float, default=10.0, help="s")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--also-lex", action="store_true", help="time a lex-order run too")
    ap.add_argument(
        "--fast-step",
        type=float,
        default=60.0,
        help="grid step of the fast-clock sweep (30 = the full 2401 states)",
    )
    ap.add_argument("--no-real-time", action="store_true", help="skip the real-time sweep")
    ap.add_argument(
        "--compare-step",
        type=float,
        default=30.0,
        help="grid step of the settle model-vs-wait comparison (30 = the full 2401 states)",
    )
    ap.add_argument("--play-speeds", default="5,30", help="held-out play speeds, rpm")
    ap.add_argument("--no-compare", action="store_true", help="skip the settle comparison")
    ap.add_argument("--skip-fast", action="store_true", help="skip the fast-clock CPU split")
    args = ap.parse_args()

    travel_report(grid_from_range(0, 180, 30), "default grid 0..180 step 30")
    travel_report(
        grid_from_range(0, args.max, args.step), f"bench grid 0..{args.max:g} step {args.step:g}"
    )
    progress_report()
    if not args.skip_fast:
        with tempfile.TemporaryDirectory() as d:
            fast_report(args, Path(d))
    if not args.no_compare:
        with tempfile.TemporaryDirectory() as d:
            compare_report(args, Path(d))
    if args.no_real_time:
        return
    speed = "full speed" if args.speed_rpm == 0 else f"{args.speed_rpm:g} rpm"
    print(
        f"real-time sweep on the simulated rig at {speed}, min dwell "
        f"{args.settle_window + args.record_window:g} s (settle window "
        f"{args.settle_window:g} + record {args.record_window:g}):"
    )
    with tempfile.TemporaryDirectory() as d:
        runs = [
            (o, m)
            for o in (("gray", "lex") if args.also_lex else ("gray",))
            for m in ("wait", "model", "model, tau known")
        ]
        creep = None
        for order, label in runs:
            method = label.split(",")[0]
            known = creep if label == "model, tau known" else None
            r = timed_sweep(order, args, Path(d), method, known)
            if method == "model":
                creep = r["creep"]  # the next run on this rig starts from what it learnt
            method = label
            verdict = "OK" if r["ratio"] <= TARGET_RATIO else "ABOVE TARGET"
            decided = ", ".join(f"{k} {v}" for k, v in sorted(r["methods"].items()))
            print(
                f"  {order} --settle {method}: {r['states']} states ({r['settled']} settled, "
                f"{r['retried']} retried; {decided}) in {r['wall_s']:.1f} s; lower bound "
                f"{r['bound_s']:.1f} s; ratio {r['ratio']:.3f} (target <= {TARGET_RATIO:.2f}: "
                f"{verdict})"
            )
            if method.startswith("model"):
                steady = f"{r['steady_ratio']:.3f}" if r["steady_ratio"] is not None else "n/a"
                print(
                    f"    against the wait's lower bound (moves + min dwell "
                    f"{r['wait_bound_s']:.1f} s, the bound of --settle wait above): ratio "
                    f"{r['ratio_to_wait_bound']:.3f}; the {r['steady_states']} states the "
                    f"model decided, against their own share of the bound: ratio "
                    f"{steady}"
                )
            print(
                f"    overhead {r['overhead_per_state_s'] * 1000:.0f} ms/state; platform "
                f"settled {r['settle_after_stop_mean_s']:.2f} s after the servos stopped "
                f"(window {args.settle_window:g} s); travel planned "
                f"{r['plan_travel_deg']:.0f} deg, recorded {r['recorded_travel_deg']:.0f} deg;"
                f" {r['frames']} frames"
            )


if __name__ == "__main__":
    main()
