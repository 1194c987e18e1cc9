"""Start-up time of `hsa --help` and `hsa predict` against `python -c "import numpy"`.

Each command is run N times in a fresh interpreter; the median wall time is printed with its
ratio to the numpy baseline measured in the same run (issue "House in order": within 1.5x).
Usage: python bench/bench_startup.py [--runs 15]
"""

from __future__ import annotations

import argparse
import statistics
import subprocess
import sys
import time

CASES = {
    "python -c 'import numpy' (baseline)": [sys.executable, "-c", "import numpy"],
    "hsa --help": [sys.executable, "-m", "hsa_cli", "--help"],
    "hsa predict 0 90 180 45": [sys.executable, "-m", "hsa_cli", "predict", "0", "90", "180", "45"],
    "hsa predict ... --json": [
        sys.executable,
        "-m",
        "hsa_cli",
        "predict",
        "0",
        "90",
        "180",
        "45",
        "--json",
    ],
}


def median_s(argv: list[str], runs: int) -> float:
    times = []
    for _ in range(runs):
        t0 = time.perf_counter()
        subprocess.run(argv, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, check=True)
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=15, help="runs per command (median taken)")
    args = ap.parse_args()
    base = None
    print(f"{'command':40s} {'median ms':>10s} {'x numpy':>8s}")
    for name, argv in CASES.items():
        t = median_s(argv, args.runs)
        base = base or t
        print(f"{name:40s} {t * 1e3:10.1f} {t / base:8.2f}")


if __name__ == "__main__":
    main()
