"""Start-up time of `hsa --help` and `hsa predict` against `python -c "import numpy"`.

Each command runs in a fresh interpreter, round after round, the commands interleaved within
a round (so a load spike on the shared machine hits every command alike, not one of them).
Printed per command, for the wall time and for the child's CPU time (user + system, much
less disturbed by other jobs than the wall time): the median, the spread (25th-75th
percentile and the fastest run) and the ratio to the numpy baseline's median (issue 16,
"House in order": within 1.5x).

Bytecode: an installed package has its modules compiled (pip compiles wheels at install), so
by default the runs use a private, warmed bytecode cache (PYTHONPYCACHEPREFIX in a temporary
folder; PYTHONDONTWRITEBYTECODE dropped for them), whatever this shell sets; the work tree
gets no __pycache__. `--no-bytecode` measures an editable tree with no cache instead (every
hsa module compiled from source on every run).

BLAS threads: numpy's OpenBLAS starts a worker thread per core at import, and it spins while
idle, so the baseline's CPU time is more than its wall time and swings with the machine's
load. `--blas-threads 1` sets OPENBLAS_NUM_THREADS (and OMP_NUM_THREADS) for every command
alike, taking that spin out of the CPU comparison; the wall times hardly change.

Usage: python bench/bench_startup.py [--runs 21] [--no-bytecode] [--blas-threads 1]
To try another typer without touching the environment:
  pip install --no-deps --target /tmp/typer-X typer==X; PYTHONPATH=/tmp/typer-X python bench/...
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import tempfile
import time

PREDICT = [sys.executable, "-m", "hsa_cli", "predict", "0", "90", "180", "45"]
CASES = {
    "python -c 'import numpy' (baseline)": [sys.executable, "-c", "import numpy"],
    "hsa --help": [sys.executable, "-m", "hsa_cli", "--help"],
    "hsa predict 0 90 180 45": PREDICT,
    "hsa predict ... --json": [*PREDICT, "--json"],
}


def run_once(argv: list[str], env: dict[str, str]) -> tuple[float, float]:
    """(wall s, CPU s = user + system of the child) of one run."""
    t0 = time.perf_counter()
    child = subprocess.Popen(argv, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env)
    _, status, usage = os.wait4(child.pid, 0)
    wall = time.perf_counter() - t0
    child.returncode = os.waitstatus_to_exitcode(status)
    if child.returncode != 0:
        raise SystemExit(f"{' '.join(argv)} exited {child.returncode}")
    return wall, usage.ru_utime + usage.ru_stime


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=21, help="rounds (each command once a round)")
    ap.add_argument(
        "--no-bytecode",
        action="store_true",
        help="no bytecode cache: hsa's modules compiled from source on every run",
    )
    ap.add_argument(
        "--blas-threads",
        type=int,
        default=None,
        help="OPENBLAS_NUM_THREADS / OMP_NUM_THREADS for every command (default: as set)",
    )
    args = ap.parse_args()
    env = dict(os.environ)
    if args.blas_threads is not None:
        env["OPENBLAS_NUM_THREADS"] = env["OMP_NUM_THREADS"] = str(args.blas_threads)
    with tempfile.TemporaryDirectory(prefix="hsa-bench-pyc-") as cache:
        if args.no_bytecode:
            env["PYTHONDONTWRITEBYTECODE"] = "1"
        else:
            env.pop("PYTHONDONTWRITEBYTECODE", None)
            env["PYTHONPYCACHEPREFIX"] = cache
        for argv in CASES.values():  # warm-up: page cache, and the bytecode cache if used
            run_once(argv, env)
        wall: dict[str, list[float]] = {name: [] for name in CASES}
        cpu: dict[str, list[float]] = {name: [] for name in CASES}
        for _ in range(args.runs):
            for name, argv in CASES.items():
                w, c = run_once(argv, env)
                wall[name].append(w)
                cpu[name].append(c)
    import typer

    print(
        f"python {sys.version.split()[0]}, typer {typer.__version__}, {args.runs} rounds, "
        f"bytecode {'off' if args.no_bytecode else 'cached'}, "
        f"BLAS threads {env.get('OPENBLAS_NUM_THREADS', 'default')}, "
        f"load {os.getloadavg()[0]:.2f}"
    )
    print(
        "wall = elapsed time (the user's wait; inflated by other jobs on a loaded machine); "
        "CPU = the child's user + system time (what the command itself costs)"
    )
    for label, times in (("wall", wall), ("CPU", cpu)):
        print(f"{label + ' ms':38s} {'median':>8s} {'p25-p75':>13s} {'min':>7s} {'x numpy':>8s}")
        base = None
        for name, ts in times.items():
            med = statistics.median(ts)
            q = statistics.quantiles(ts, n=4)
            base = base or med
            print(
                f"  {name:36s} {med * 1e3:8.1f} {q[0] * 1e3:6.1f}-{q[2] * 1e3:6.1f} "
                f"{min(ts) * 1e3:7.1f} {med / base:8.2f}"
            )


if __name__ == "__main__":
    main()
