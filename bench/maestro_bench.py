"""Maestro link figures: command round trips per second through the real driver over
``hsasim://`` (in-process) and a pseudo-terminal, and the cost of host-side stepping on a
virtual clock, the cost of a checked servo-state read (``pulses_us``: every position is
validated), and a seeded fault campaign (lost, cut-short, late and bit-flipped replies at
the given rate per reply) on a long host-stepped move. Prints figures; asserts nothing.

    python bench/maestro_bench.py [--n 2000] [--fault-rate 0.001] [--seed 1]
"""

from __future__ import annotations

import argparse
import time

from hsa_cli.clock import FastClock, RealClock
from hsa_cli.errors import MaestroError, SerialTimeoutError
from hsa_cli.hardware.maestro import Maestro
from hsa_cli.hardware.servos import open_servos
from hsa_cli.model import load_rig
from hsa_cli.sim.maestro_emulator import MaestroEmulator
from hsa_cli.sim.serial_sim import PtyBridge, register_emulator


def round_trips(maestro: Maestro, n: int) -> float:
    maestro.set_target(0, 1500)
    t0 = time.perf_counter()
    for _ in range(n):
        maestro.get_position(0)
    return n / (time.perf_counter() - t0)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--n", type=int, default=2000, help="Get Position round trips per link")
    ap.add_argument(
        "--fault-rate",
        type=float,
        default=0.001,
        help="probability per reply of each reply fault in the campaign",
    )
    ap.add_argument("--seed", type=int, default=1, help="seed of the fault campaign")
    args = ap.parse_args()
    n = args.n

    with Maestro(register_emulator(MaestroEmulator(FastClock()))) as m:
        url_rate = round_trips(m, n)
    with (
        PtyBridge(MaestroEmulator(RealClock())) as bridge,
        Maestro(bridge.port, timeout_s=1.0) as m,
    ):
        pty_rate = round_trips(m, n)
    print(f"Get Position round trips, hsasim:// in-process: {url_rate:10.0f} /s")
    print(f"Get Position round trips, pseudo-terminal:      {pty_rate:10.0f} /s")
    print(f"ratio in-process / pty: {url_rate / pty_rate:.1f}")

    rig = load_rig(None)
    clock = FastClock()
    servos = open_servos("sim", rig, clock)
    servos.move([0, 0, 0, 0])
    t_wall, t_virt = time.perf_counter(), clock.now()
    servos.move([180, 180, 180, 180], speed_rpm=0.15)  # 200 s of 50 Hz stepping
    wall = time.perf_counter() - t_wall
    virt = clock.now() - t_virt
    print(
        f"host-stepped 180 deg at 0.15 RPM: {virt:.1f} s virtual in {wall:.3f} s wall "
        f"({virt / wall:.0f}x real time, {virt * 50 / wall:.0f} steps/s)"
    )
    t_wall = time.perf_counter()
    for k in range(200):
        servos.move([k % 180] * 4, wait=True)
    print(
        f"full-speed moves with wait + error check: {200 / (time.perf_counter() - t_wall):.0f} /s"
    )
    t_wall = time.perf_counter()
    for _ in range(n // 4):
        servos.pulses_us()
    print(
        f"servo-state reads (pulses_us, 4 checked positions): "
        f"{n // 4 / (time.perf_counter() - t_wall):.0f} /s"
    )

    if not hasattr(MaestroEmulator, "set_fault_rates"):
        return
    servos = open_servos("sim", rig, FastClock())
    emu = servos.emulator
    servos.move([0, 0, 0, 0])
    rate = args.fault_rate
    emu.set_fault_rates(
        {"drop_reply": rate, "timeout": rate, "delay_reply": rate, "bit_flip": rate}, seed=args.seed
    )
    t_wall = time.perf_counter()
    done = failed = 0
    for k in range(100):  # 100 host-stepped moves of 30 deg at 2 RPM (2.5 s, 125 steps)
        theta = [30.0 * ((k + 1) % 7)] * 4
        try:
            servos.move(theta, speed_rpm=2.0, on_tick=lambda t: servos.pulses_us())
            done += 1
        except (MaestroError, SerialTimeoutError):
            failed += 1  # what a sweep would retry (a bit flip can fake an error bit)
    wall = time.perf_counter() - t_wall
    stats = servos.link_stats()
    print(
        f"fault campaign (rate {rate:g} per reply for each of 4 kinds, seed {args.seed}): "
        f"{sum(emu.fault_counts.values())} faults {dict(emu.fault_counts)} in "
        f"{stats['exchanges_ok']} exchanges; {done} of 100 moves done, {failed} failed "
        f"(would be retried); retries {stats['retries']}, garbled {stats['garbled']}, "
        f"timeouts {stats['timeouts']}, garbled positions {stats['garbled_positions']}, "
        f"lost error replies {stats['lost_error_replies']} ({wall:.2f} s wall)"
    )


if __name__ == "__main__":
    main()
