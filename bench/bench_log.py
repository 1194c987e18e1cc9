"""Logging throughput: NatNet emulator at 1000 frames/s, two bodies, for 60 s, into MCAP,
with a competing CPU-bound process; before (the OS's default receive buffer, as the client
had) and after (the client's 8 MiB buffer), side by side.

For each configuration it starts ``hsa_cli.sim.natnet_server.NatNetServer`` on loopback in
its own process (NatNet 4.1, unicast by default; Motive is another machine, so its CPU is not
this process's GIL), starts a busy-loop process (``--burners``, one by default: "a competing
CPU-bound process on the other core"), connects the real ``NatNetClient`` and runs the same
code as ``hsa log`` (``run_log``, no progress) for the duration. Then it reads the file back
and prints, per configuration: frames the server sent, frames in the file, gaps in frame
numbers (dropped frames) and what the client counted (gaps, kernel drops, foreign,
malformed), the receive buffer the OS granted, and the process CPU.

Run: python bench/bench_log.py [--seconds 60] [--rate 1000] [--multicast] [--burners 1]
     [--only before|after]
"""

from __future__ import annotations

import argparse
import math
import multiprocessing as mp
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from hsa_cli.cli.log import run_log
from hsa_cli.clock import RealClock
from hsa_cli.hardware.natnet import DEFAULT_RCVBUF_BYTES, NatNetClient
from hsa_cli.mocap import BodyPose
from hsa_cli.model import load_rig
from hsa_cli.recording import read_recording
from hsa_cli.sim.natnet_server import NatNetServer

CONFIGS = {"before": 0, "after": DEFAULT_RCVBUF_BYTES}  # rcvbuf_bytes (0: OS default)


def _poses() -> list[BodyPose]:
    a = time.monotonic()
    return [
        BodyPose("base", 1, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0, 1.0), True, 1e-4),
        BodyPose(
            "platform",
            2,
            (0.01 * math.sin(a), 0.0, 0.15),
            (0.0, 0.0, math.sin(a / 2), math.cos(a / 2)),
            True,
            2e-4,
        ),
    ]


def _serve(conn, rate_hz: float, multicast: bool) -> None:
    """The server process: send the URL, stream until told to stop, send frames_sent."""
    with NatNetServer(
        _poses, rate_hz=rate_hz, multicast=multicast, bodies=[(1, "base"), (2, "platform")]
    ) as server:
        conn.send(server.url)
        conn.recv()  # stop
        conn.send(server.frames_sent)


def run_one(
    rcvbuf_bytes: int, seconds: float, rate_hz: float, multicast: bool, burners: int
) -> dict:
    ctx = mp.get_context("spawn")
    parent, child = ctx.Pipe()
    proc = ctx.Process(target=_serve, args=(child, rate_hz, multicast), daemon=True)
    proc.start()
    burn = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(burners)]
    out = Path(tempfile.gettempdir()) / f"hsa_bench_log_{rcvbuf_bytes}.mcap"
    try:
        url = parent.recv()
        clock = RealClock()
        client = NatNetClient.from_url(url, clock=clock, rcvbuf_bytes=rcvbuf_bytes)
        try:
            cpu0 = time.process_time()
            wall0 = time.perf_counter()
            res = run_log(
                out,
                client,
                clock,
                load_rig(),
                duration_s=seconds,
                live=False,
                source=url,
                force=True,
                stream_timeout_s=0,
            )
            wall = time.perf_counter() - wall0
            cpu = time.process_time() - cpu0
            granted = dict(client.rcvbuf_granted)
        finally:
            client.close()
        parent.send("stop")
        sent = parent.recv()
    finally:
        for b in burn:
            b.kill()
            b.wait()
        proc.join(timeout=5)
        if proc.is_alive():
            proc.kill()
    rec = read_recording(out)
    fn = rec.pose("platform").frame_number
    gaps = np.diff(fn)
    return {
        "wall_s": wall,
        "sent": sent,
        "in_file": len(fn),
        "missing": int(np.sum(gaps[gaps > 1] - 1)),
        "gaps": int(np.sum(gaps > 1)),
        "client_dropped": res["source"].get("dropped_frames", 0),
        "kernel_drops": res["source"].get("kernel_drops", 0),
        "foreign": res["source"].get("foreign_packets", 0),
        "malformed": res["source"].get("malformed_packets", 0),
        "rcvbuf_mib": max(granted.values(), default=0) / 2**20,
        "cpu_pct": 100 * cpu / wall,
        "finished": rec.recovered is None,
        "size_mb": out.stat().st_size / 1e6,
    }


def _verdict(r: dict, rate_hz: float) -> str:
    if r["missing"] or r["kernel_drops"] or not r["in_file"]:
        return "FAIL frames dropped"
    if r["sent"] < 0.95 * rate_hz * r["wall_s"]:  # a starved sender proves nothing
        return f"INVALID sender {r['sent'] / r['wall_s']:.0f}/s"
    return "PASS 0 dropped"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=60.0)
    ap.add_argument("--rate", type=float, default=1000.0)
    ap.add_argument("--multicast", action="store_true")
    ap.add_argument("--burners", type=int, default=1, help="competing busy-loop processes")
    ap.add_argument("--only", choices=sorted(CONFIGS), help="run one configuration")
    args = ap.parse_args()

    names = [args.only] if args.only else list(CONFIGS)
    results = {
        n: run_one(CONFIGS[n], args.seconds, args.rate, args.multicast, args.burners) for n in names
    }
    print(
        f"hsa log bench: {args.seconds:g} s at {args.rate:g} frames/s, 2 bodies, "
        f"{'multicast' if args.multicast else 'unicast'}, {args.burners} competing "
        "CPU-bound process(es)"
    )
    rows = [
        ("receive buffer (granted)", lambda r: f"{r['rcvbuf_mib']:.2f} MiB"),
        ("server sent", lambda r: f"{r['sent']} ({r['sent'] / r['wall_s']:.0f}/s)"),
        ("frames in file", lambda r: str(r["in_file"])),
        ("dropped (gaps in file)", lambda r: f"{r['missing']} in {r['gaps']} gaps"),
        ("client: dropped / kernel", lambda r: f"{r['client_dropped']} / {r['kernel_drops']}"),
        ("foreign / malformed", lambda r: f"{r['foreign']} / {r['malformed']}"),
        ("file", lambda r: f"{r['size_mb']:.1f} MB, finished={r['finished']}"),
        ("process CPU", lambda r: f"{r['cpu_pct']:.0f}% of one core"),
        ("result", lambda r: _verdict(r, args.rate)),
    ]
    head = "".join(
        f"{n + (' (OS default buffer)' if n == 'before' else ' (8 MiB)'):>28}" for n in names
    )
    print(f"{'':26}{head}")
    for label, fmt in rows:
        print(f"{label:26}" + "".join(f"{fmt(results[n]):>28}" for n in names))


if __name__ == "__main__":
    main()
