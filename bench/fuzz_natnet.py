"""Fuzz the NatNet parser with mutated packets: no crash, no hang.

Seeds are valid packets of every supported version (frames, MODELDEFs, SERVERINFO) and the
real Motive captures in ../shared/natnet-captures when present. Each round picks a seed and
applies one mutation (bit flips, truncation, random bytes, length-field corruption, count or
size corruption, splicing), then parses it with a random version. Anything raised other than
NatNetParseError is a crash.

    python bench/fuzz_natnet.py [N=100000] [SEED=1]

prints counts, packets/s and the slowest single parse.
"""

from __future__ import annotations

import random
import struct
import sys
import time
from pathlib import Path

from hsa_cli.hardware import natnet_packets as P

CAPTURES = Path(__file__).resolve().parents[1] / ".." / "shared" / "natnet-captures"


def seed_packets() -> list[bytes]:
    """Valid packets to mutate: every version's rich frame and modeldef, plus captures."""
    seeds: list[bytes] = []
    rb = P.RigidBodyData(1, (0.1, 0.2, 0.3), (0.0, 0.0, 0.0, 1.0), 0.001, 1)
    lm = P.LabeledMarker((1 << 16) | 1, (0.1, 0.2, 0.3), 0.012, 10, 0.0002)
    for v in P.SUPPORTED_VERSIONS:
        frame = P.FrameOfData(
            frame_number=42,
            rigid_bodies=[rb, P.RigidBodyData(2, (0.0, 0.0, 0.1), (0.0, 0.0, 0.0, 1.0), 0.0, 1)],
            marker_sets=[P.MarkerSetData("base", [(0.1, 0.1, 0.1)] * 3)],
            unlabeled_markers_m=[(0.2, 0.2, 0.2)],
            skeletons=[P.SkeletonData(3, [rb])],
            assets=[P.AssetData(4, [rb], [lm])] if v >= (4, 1) else [],
            labeled_markers=[lm] * 3,
            force_plates=[P.AnalogData(1, [[1.0, 2.0]])],
            devices=[P.AnalogData(2, [[3.0]])],
            timestamp_s=1.5,
            params=2,
        )
        seeds.append(P.build_frame(frame, v))
        model = P.ModelDef(
            marker_sets=[P.MarkerSetDescription("base", ["a", "b"])],
            rigid_bodies=[
                P.RigidBodyDescription(
                    "base",
                    1,
                    -1,
                    (0, 0, 0),
                    (0, 0, 0, 1),
                    [(0.01, 0, 0)],
                    [0],
                    ["a"] if v >= (4, 0) else [],
                )
            ],
            cameras=[P.CameraDescription("cam", (1, 2, 3), (0, 0, 0, 1))],
            other=[(P.DS_DEVICE, P.device_description_bytes(5, "daq", "sn", ["ai0"]))],
        )
        seeds.append(P.build_modeldef(model, v))
    seeds.append(P.build_serverinfo(P.ServerInfo()))
    seeds.append(P.build_connect())
    if CAPTURES.is_dir():
        seeds.extend(p.read_bytes() for p in sorted(CAPTURES.glob("*.bin")))
    return seeds


def _fix_length(raw: bytearray) -> bytearray:
    """Rewrite the header size so the body parser, not the header check, meets the damage."""
    if len(raw) >= 4:
        raw[2:4] = struct.pack("<H", min(len(raw) - 4, 0xFFFF))
    return raw


def mutate(raw: bytes, rng: random.Random, seeds: list[bytes]) -> tuple[str, bytes]:
    """One mutated packet and the name of the mutation."""
    b = bytearray(raw)
    kind = rng.choice(("bitflip", "truncate", "random", "length", "count", "splice", "bytes"))
    if kind == "bitflip":
        for _ in range(rng.randint(1, 8)):
            i = rng.randrange(len(b))
            b[i] ^= 1 << rng.randrange(8)
        if rng.random() < 0.7:
            _fix_length(b)
    elif kind == "truncate":
        b = b[: rng.randrange(len(b))]
        if rng.random() < 0.7:
            _fix_length(b)
    elif kind == "random":
        b = bytearray(rng.randbytes(rng.randint(0, 600)))
        if rng.random() < 0.5 and len(b) >= 4:
            b[0:2] = struct.pack(
                "<H", rng.choice((P.NAT_FRAMEOFDATA, P.NAT_MODELDEF, P.NAT_SERVERINFO))
            )
            _fix_length(b)
    elif kind == "length":
        b[2:4] = struct.pack("<H", rng.randrange(0x10000))
    elif kind == "count":
        # Overwrite an aligned i32 in the body with a hostile count or size.
        if len(b) > 8:
            i = 4 + 4 * rng.randrange((len(b) - 8) // 4 + 1)
            val = rng.choice((-1, -(2**31), 2**31 - 1, 0x10000, 1000, rng.randrange(-100, 100)))
            b[i : i + 4] = struct.pack("<i", val)
    elif kind == "splice":
        other = rng.choice(seeds)
        cut = rng.randrange(len(b))
        b = b[:cut] + bytearray(other[rng.randrange(len(other)) :])
        _fix_length(b)
    else:  # insert or delete a few bytes
        i = rng.randrange(len(b) + 1)
        if rng.random() < 0.5:
            b[i:i] = rng.randbytes(rng.randint(1, 8))
        else:
            del b[i : i + rng.randint(1, 8)]
        _fix_length(b)
    return kind, bytes(b)


def run_fuzz(n: int, rng: random.Random | None = None) -> dict:
    """Parse ``n`` mutated packets; counts of outcomes, crashes and the slowest parse."""
    rng = rng or random.Random(1)
    seeds = seed_packets()
    counts = {"packets": 0, "parsed": 0, "parse_errors": 0, "crashes": 0, "max_parse_s": 0.0}
    crash_examples: list[str] = []
    for _ in range(n):
        kind, pkt = mutate(rng.choice(seeds), rng, seeds)
        version = rng.choice(P.SUPPORTED_VERSIONS)
        t0 = time.perf_counter()
        try:
            P.parse_message(pkt, version)
            counts["parsed"] += 1
        except P.NatNetParseError:
            counts["parse_errors"] += 1
        except Exception as exc:  # noqa: BLE001 - a crash is exactly what we are counting
            counts["crashes"] += 1
            if len(crash_examples) < 5:
                crash_examples.append(
                    f"{kind} v{version}: {type(exc).__name__}: {exc} :: {pkt[:40].hex()}"
                )
        dt = time.perf_counter() - t0
        counts["max_parse_s"] = max(counts["max_parse_s"], dt)
        counts["packets"] += 1
    counts["crash_examples"] = crash_examples
    return counts


def main(argv: list[str]) -> int:
    n = int(argv[1]) if len(argv) > 1 else 100_000
    seed = int(argv[2]) if len(argv) > 2 else 1
    t0 = time.perf_counter()
    c = run_fuzz(n, random.Random(seed))
    wall = time.perf_counter() - t0
    print(f"NatNet parser fuzz: {c['packets']} mutated packets, seed {seed}")
    print(f"  parsed (still valid)    : {c['parsed']}")
    print(f"  NatNetParseError        : {c['parse_errors']}")
    print(f"  crashes (other errors)  : {c['crashes']}")
    for ex in c["crash_examples"]:
        print(f"    {ex}")
    print(f"  throughput              : {c['packets'] / wall:,.0f} packets/s ({wall:.1f} s)")
    print(f"  slowest single parse    : {c['max_parse_s'] * 1e3:.2f} ms (no hang)")
    return 1 if c["crashes"] else 0


if __name__ == "__main__":
    sys.exit(main(sys.argv))
