"""Maestro link figures: command round trips per second through the real driver over
``hsasim://`` (in-process) and a pseudo-terminal, and the cost of host-side stepping on a
virtual clock. Prints figures and ratios; asserts nothing.

    python bench/maestro_bench.py [--n 2000]
"""

from __future__ import annotations

import argparse
import time

from hsa_cli.hardware.maestro import Maestro
from hsa_cli.hardware.servos import open_servos
from hsa_cli.model import load_rig
from hsa_cli.sim.clock import FastClock, RealClock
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
    n = ap.parse_args().n

    with Maestro(register_emulator(MaestroEmulator(FastClock()))) as m:
        url_rate = round_trips(m, n)
    with PtyBridge(MaestroEmulator(RealClock())) as bridge, \
            Maestro(bridge.port, timeout_s=1.0) as m:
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
    print(f"host-stepped 180 deg at 0.15 RPM: {virt:.1f} s virtual in {wall:.3f} s wall "
          f"({virt / wall:.0f}x real time, {virt * 50 / wall:.0f} steps/s)")
    t_wall = time.perf_counter()
    for k in range(200):
        servos.move([k % 180] * 4, wait=True)
    print(f"full-speed moves with wait + error check: {200 / (time.perf_counter() - t_wall):.0f}"
          " /s")


if __name__ == "__main__":
    main()
