"""Logging throughput: NatNet emulator at 1000 frames/s, two bodies, for 60 s, into MCAP.

Starts ``hsa_cli.sim.natnet_server.NatNetServer`` on loopback (NatNet 4.1, unicast by
default), connects the real ``NatNetClient`` and runs the same loop as ``hsa log``
(``run_log``, no live view) for the duration. Then reads the file back and prints: frames
the server sent, frames in the file, gaps in Motive frame numbers (dropped frames), the
client's malformed/foreign counters, and the writer's CPU share.

Run: python bench/bench_log.py [--seconds 60] [--rate 1000] [--multicast]
"""

from __future__ import annotations

import argparse
import math
import tempfile
import time
from pathlib import Path

import numpy as np

from hsa_cli.cli.log import run_log
from hsa_cli.hardware.natnet import NatNetClient
from hsa_cli.mocap import BodyPose
from hsa_cli.model import load_rig
from hsa_cli.recording import read_recording
from hsa_cli.sim.clock import RealClock
from hsa_cli.sim.natnet_server import NatNetServer


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=60.0)
    ap.add_argument("--rate", type=float, default=1000.0)
    ap.add_argument("--multicast", action="store_true")
    args = ap.parse_args()

    t_ref = time.monotonic()

    def poses() -> list[BodyPose]:
        a = time.monotonic() - t_ref
        return [BodyPose("base", 1, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0, 1.0), True, 1e-4),
                BodyPose("platform", 2, (0.01 * math.sin(a), 0.0, 0.15),
                         (0.0, 0.0, math.sin(a / 2), math.cos(a / 2)), True, 2e-4)]

    out = Path(tempfile.gettempdir()) / "hsa_bench_log.mcap"
    clock = RealClock()
    with NatNetServer(poses, rate_hz=args.rate, multicast=args.multicast,
                      bodies=[(1, "base"), (2, "platform")]) as server:
        client = NatNetClient.from_url(server.url, clock=clock)
        try:
            cpu0 = time.process_time()
            wall0 = time.perf_counter()
            res = run_log(out, client, clock, load_rig(), duration_s=args.seconds,
                          live=False, source=server.url)
            wall = time.perf_counter() - wall0
            cpu = time.process_time() - cpu0
            sent = server.frames_sent
        finally:
            client.close()
    rec = read_recording(out)
    fn = rec.pose("platform").frame_number
    gaps = np.diff(fn)
    missing = int(np.sum(gaps[gaps > 1] - 1))
    print(f"duration:          {wall:.1f} s at {args.rate:g} Hz target, 2 bodies "
          f"({'multicast' if args.multicast else 'unicast'})")
    print(f"server sent:       {sent} frames ({sent / wall:.0f}/s)")
    print(f"frames in file:    {len(fn)} (base {len(rec.pose('base'))})")
    print(f"dropped (gaps):    {missing} frames in {int(np.sum(gaps > 1))} gaps; "
          f"client counted {res['source'].get('dropped_frames', 0)}")
    print(f"malformed/foreign: {res['source'].get('malformed_packets', 0)}/"
          f"{res['source'].get('foreign_packets', 0)}")
    print(f"file:              {out} ({out.stat().st_size / 1e6:.1f} MB, "
          f"{rec.message_count} messages, finished={rec.recovered is None})")
    print(f"process CPU:       {cpu:.1f} s ({100 * cpu / wall:.0f}% of one core, incl. "
          "the emulator's threads)")
    print("result:            " + ("PASS zero drops" if missing == 0 and len(fn) > 0
                                   else "FAIL frames dropped"))


if __name__ == "__main__":
    main()
