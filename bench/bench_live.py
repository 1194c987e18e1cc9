"""What --live costs: CPU (user + sys) and wall time of a fast simulated `hsa log`, without
--live, with --live and no client, and with a Foxglove protocol client subscribed to every
topic; medians of interleaved rounds. Also checks that the file has every message and says
how many the client got (it may lose the oldest of its queue: the SDK drops them for a
client that does not keep up, never the recording's).

Run: python bench/bench_live.py [--duration 300] [--rounds 3]   (docs/live.md, "Cost")
"""

from __future__ import annotations

import argparse
import json
import re
import resource
import struct
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

from websockets.sync.client import connect


def _client(url: str, stop: threading.Event, got: list[int]) -> None:
    """Subscribe to every channel as it is advertised; count the messageData received."""
    with connect(url, subprotocols=["foxglove.sdk.v1"]) as ws:  # type: ignore[list-item]
        n_sub = 0
        while not stop.is_set():
            try:
                frame = ws.recv(timeout=0.2)
            except TimeoutError:
                continue
            except Exception:  # noqa: BLE001 - the server went away: the run is over
                return
            if isinstance(frame, bytes):
                if frame[0] == 1 and len(frame) >= 13:
                    struct.unpack_from("<IQ", frame, 1)
                    got[0] += 1
                continue
            msg = json.loads(frame)
            if msg.get("op") == "advertise":
                subs = []
                for ch in msg["channels"]:
                    n_sub += 1
                    subs.append({"id": n_sub, "channelId": ch["id"]})
                ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))


def run(mode: str, duration: str, out: Path) -> tuple[float, float, int, int | None, int]:
    out.unlink(missing_ok=True)
    args = ["hsa", "log", "--rig", "sim", "--fast", "--duration", duration, "-o", str(out)]
    args += ["--json"] + (["--live-at", "127.0.0.1:0"] if mode != "off" else [])
    r0 = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    p = subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    got, stop, th = [0], threading.Event(), None
    if mode == "client":
        assert p.stderr is not None
        line = p.stderr.readline()
        while line and not line.startswith("live view"):
            line = p.stderr.readline()
        m = re.search(r"(ws://\S+)", line)
        assert m is not None, line
        th = threading.Thread(target=_client, args=(m.group(1), stop, got), daemon=True)
        th.start()
    stdout, _ = p.communicate()
    wall = time.perf_counter() - t0
    r1 = resource.getrusage(resource.RUSAGE_CHILDREN)
    if th is not None:
        stop.set()
        th.join(timeout=5)
    doc = json.loads(stdout)
    cpu = (r1.ru_utime - r0.ru_utime) + (r1.ru_stime - r0.ru_stime)
    return wall, cpu, doc["messages"], doc.get("live", {}).get("messages"), got[0]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", default="300", help="rig seconds logged per run")
    ap.add_argument("--rounds", type=int, default=3)
    a = ap.parse_args()
    modes = ("off", "live", "client")
    res: dict[str, list[tuple[float, float, int, int | None, int]]] = {m: [] for m in modes}
    with tempfile.TemporaryDirectory() as d:
        for _ in range(a.rounds):
            for m in modes:
                res[m].append(run(m, a.duration, Path(d) / "l.mcap"))
    base = sorted(r[1] for r in res["off"])[a.rounds // 2]
    for m in modes:
        rows = res[m]
        wall = sorted(r[0] for r in rows)[a.rounds // 2]
        cpu = sorted(r[1] for r in rows)[a.rounds // 2]
        msgs = rows[0][2]
        extra = (cpu - base) / msgs * 1e6 if m != "off" else 0.0
        print(
            f"{m:7s} cpu {cpu:6.2f} s  wall {wall:6.2f} s  (+{extra:4.1f} us/message)  "
            f"file {msgs} messages, live {rows[0][3]}, client got {rows[-1][4]}"
        )
    sys.exit(0)


if __name__ == "__main__":
    main()
