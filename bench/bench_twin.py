"""Benchmark: the simulated rig's hot path and the projected fast-clock 2401-state sweep.

Prints (best of ``--repeat`` runs, since the build machine is shared):
* physics ticks per second of ``Twin.step``: settling (a new state every 0.5 s: servo
  slewing, creep running), sweep-like states (a new state every 225 ticks: a short slew,
  then coasting, the closed-form creep-only path) and at rest (the exact skip);
* a coasting tick plus a mocap sample (what most of a sweep's frames cost in the twin);
* warm-started equilibrium solves per second, mocap samples per second (at rest);
* a sweep-like consumer on ``--rig sim`` (move, wait until the Maestro is still, then
  through the dwell sleep ``--batch`` s on the clock and poll once, as ``hsa sweep``
  does), WITHOUT recording, over ``--states`` states of the paper's grid
  in Gray order: wall time per state and per frame, and the projection to all 2401 states.

``--realistic`` switches on the effects beyond the paper at their realistic values
(``REALISTIC``: large yaw, yaw stretching the HSAs, rigid ends, a bowed length law; see
docs/simulator.md) to show what they cost.

Run:  python bench/bench_twin.py [--states 120] [--dwell 1.5] [--batch 0.25] [--repeat 3]
                                 [--realistic]
"""

from __future__ import annotations

import argparse
import itertools
import time

from hsa_cli.backends import open_rig
from hsa_cli.model import load_rig
from hsa_cli.sim.config import load_sim_config
from hsa_cli.sim.twin import MocapModel, Twin, solve_equilibrium

GRID_STATES = 2401
# the effects of issue 12 at the values that make the twin behave like a real platform
REALISTIC = {
    "twist_deg_per_mm": 1.1,
    "yaw_stretches_hsas": True,
    "rigid_end_mm": 8.0,
    "length_bow_mm": 1.0,
}
BUDGET_S = 10.0  # "a full 2401-state sweep on the fast clock takes seconds"


def best_rate(fn, n: int, repeat: int) -> float:
    """Best calls per second of ``fn(i)`` over ``repeat`` runs of ``n`` calls."""
    best = 0.0
    for _ in range(repeat):
        t = time.perf_counter()
        for i in range(n):
            fn(i)
        best = max(best, n / (time.perf_counter() - t))
    return best


def gray_states(n: int) -> list[list[float]]:
    """The first n states of a 4-digit base-7 reflected Gray order (one servo, one step)."""
    angles = [0.0, 30.0, 60.0, 90.0, 120.0, 150.0, 180.0]
    out = []
    for idx in itertools.islice(itertools.count(), n):
        digits, x = [], idx
        for _ in range(4):
            digits.append(x % 7)
            x //= 7
        digits.reverse()
        # reflect each digit when the prefix sum is odd
        g, s = [], 0
        for d in digits:
            g.append(6 - d if s % 2 else d)
            s += d
        out.append([angles[k] for k in g])
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--states", type=int, default=120, help="states of the grid to run")
    ap.add_argument(
        "--dwell",
        type=float,
        default=1.5,
        help="sim seconds polled per state after motion stops (sweep default 1.5)",
    )
    ap.add_argument("--repeat", type=int, default=3, help="repeats; the best is reported")
    ap.add_argument(
        "--batch",
        type=float,
        default=0.25,
        help="sim seconds slept between polls in the dwell, as hsa sweep's "
        "batch_s (0: poll(0.05) per frame, the pre-batching consumer)",
    )
    ap.add_argument(
        "--realistic",
        action="store_true",
        help="twin with the effects beyond the paper at realistic values",
    )
    args = ap.parse_args()
    cfg = load_sim_config()
    if args.realistic:
        cfg = cfg.replace(**REALISTIC)
        print("twin with", ", ".join(f"{k} = {v}" for k, v in REALISTIC.items()))
    rig = load_rig()
    dt = 1.0 / cfg.tick_hz

    twin = Twin(cfg)
    targets = [[twin.true_pulse_from_theta(j, a) for j, a in enumerate(s)] for s in gray_states(50)]
    # settling: a new state every 0.5 s, so every tick has slewing or creep to solve
    settle_rate = best_rate(lambda i: twin.step(dt, targets[(i // 60) % 50]), 30000, args.repeat)
    # a sweep's states: a new one every 225 ticks (1.9 s, as hsa sweep's mean), i.e. a
    # short slew, then the servos idle and creep running (the coasting segment)
    sweep_rate = best_rate(lambda i: twin.step(dt, targets[(i // 225) % 50]), 225 * 50, args.repeat)
    # tick + mocap sample while coasting only (segments started outside the timing)
    coast_twin = Twin(cfg)
    coast_mocap = MocapModel(cfg, coast_twin)
    frame = itertools.count()

    def coast_frame(i: int) -> None:
        k = i % 200
        if k == 0:  # next state: slew there and start coasting, untimed
            global_t = time.perf_counter()
            p = targets[(i // 200) % 50 + 1]
            coast_twin.step(dt, p)  # (ends the previous state's segment)
            coast_mocap.sample(next(frame), coast_twin)
            while any(coast_twin.moving) or getattr(coast_twin, "_coast", 0) is None:
                coast_twin.step(dt, p)
                coast_mocap.sample(next(frame), coast_twin)
            coast_frame.untimed += time.perf_counter() - global_t  # type: ignore[attr-defined]
        coast_twin.step(dt, targets[(i // 200) % 50 + 1])
        coast_mocap.sample(next(frame), coast_twin)

    coast_rate = 0.0
    for _ in range(args.repeat):
        coast_frame.untimed = 0.0  # type: ignore[attr-defined]
        t = time.perf_counter()
        for i in range(200 * 40):
            coast_frame(i)
        el = time.perf_counter() - t - coast_frame.untimed  # type: ignore[attr-defined]
        coast_rate = max(coast_rate, 200 * 40 / el)
    twin.settle_to_pulses(targets[0])
    for _ in range(2000):
        twin.step(dt, targets[0])
    rest_rate = best_rate(lambda i: twin.step(dt, targets[0]), 50000, args.repeat)
    F, k, geo = twin.free_mm, twin.stiffness_n_per_mm().tolist(), twin.geometry
    q = twin.configuration[:3]
    solve_rate = best_rate(
        lambda i: solve_equilibrium(  # (the plain solver either way)
            [f + 1e-3 * (i % 7) for f in F], k, geo, q, accept=0.1
        ),
        30000,
        args.repeat,
    )
    mocap = MocapModel(cfg, twin)
    counter = itertools.count()
    sample_rate = best_rate(lambda i: mocap.sample(next(counter), twin), 30000, args.repeat)

    print(
        f"Twin.step while settling : {settle_rate:12,.0f} ticks/s "
        f"({1e6 / settle_rate:6.1f} us/tick)"
    )
    print(
        f"Twin.step, sweep states  : {sweep_rate:12,.0f} ticks/s "
        f"({1e6 / sweep_rate:6.1f} us/tick; 225-tick states: slew, then coast)"
    )
    print(
        f"coasting tick + sample   : {coast_rate:12,.0f} frames/s "
        f"({1e6 / coast_rate:6.1f} us/frame)"
    )
    print(f"Twin.step at rest        : {rest_rate:12,.0f} ticks/s ({1e6 / rest_rate:6.1f} us/tick)")
    print(
        f"equilibrium solve (warm) : {solve_rate:12,.0f} solves/s "
        f"({1e6 / solve_rate:6.1f} us/solve)"
    )
    print(
        f"mocap sample at rest     : {sample_rate:12,.0f} frames/s "
        f"({1e6 / sample_rate:6.1f} us/frame)"
    )

    states = gray_states(args.states)
    best_wall, best_cpu, frames, sim_s = float("inf"), float("inf"), 0, 0.0
    for _ in range(args.repeat):
        with open_rig(rig_flag="sim", rig=rig, sim_config=cfg) as h:
            clock = h.clock
            t_sim0 = clock.now()
            n = 0
            t = time.perf_counter()
            c = time.process_time()
            for s in states:
                h.servos.move(s)
                h.servos.wait_until_still()
                end = clock.now() + args.dwell
                while clock.now() < end:
                    if args.batch > 0:  # as hsa sweep does: sleep on the clock, poll once
                        clock.sleep(min(args.batch, end - clock.now()))
                        n += len(h.mocap.poll(0.0))
                    else:  # one poll per frame
                        n += len(h.mocap.poll(0.05))
            wall = time.perf_counter() - t
            best_cpu = min(best_cpu, time.process_time() - c)
            if wall < best_wall:
                best_wall, frames, sim_s = wall, n, clock.now() - t_sim0
    per_state = best_wall / len(states)
    projected = per_state * GRID_STATES
    projected_cpu = best_cpu / len(states) * GRID_STATES
    print(
        f"sweep-like loop ({len(states)} states, dwell {args.dwell} s, batch {args.batch} s, "
        "no recording): "
        f"{best_wall:.2f} s wall for {sim_s:.0f} s sim, {frames} frames "
        f"({1e6 * best_wall / max(frames, 1):.1f} us/frame, "
        f"{sim_s / best_wall:,.0f}x real time); CPU {best_cpu:.2f} s "
        f"({1e6 * best_cpu / max(frames, 1):.1f} us/frame)"
    )
    print(
        f"projected 2401-state fast-clock sweep (sim only): {projected:.1f} s wall, "
        f"~{frames / len(states) * GRID_STATES:,.0f} frames; budget {BUDGET_S:.0f} s: "
        f"ratio {projected / BUDGET_S:.2f}; CPU-time projection {projected_cpu:.1f} s "
        f"(the machine is shared: CPU time is the fairer figure)"
    )


if __name__ == "__main__":
    main()
