"""Benchmark: the sweep plans (full, quick, adaptive) on the simulated rig, fast clock.

For each plan: `hsa sweep --plan P` (rig minutes on the twin's clock, states), `hsa fit`
of the default model on that sweep alone, and the held-out play error of that model
(`hsa evaluate`: mean platform position error, mm, over composite-trajectory plays that
no fit saw), printed side by side with the ratios to the full grid. The lab workflow is
driven the way `hsa demo` drives it: each step is the real command run in-process on
``--rig sim`` against one calibrated rig file.

Targets (issue 15): quick <= 10 rig-minutes and its play error within 3 % of the full
grid's.

Run:  python bench/bench_plans.py [--plans full,quick,adaptive] [--speeds 5,15,30]
      [--settle model|wait] [--quick] [--keep DIR]
(--quick: one play speed, 30 rpm, instead of three. The full grid's sweep is most of the
run: about a minute of CPU.)
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import shutil
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from typer.main import get_command

from hsa_cli.cli.app import app
from hsa_cli.evaluation_run import run_evaluation
from hsa_cli.model import builtin_text

QUICK_MAX_RIG_MIN = 10.0
QUICK_MAX_ERROR_RATIO = 1.03


def hsa(*args: str) -> str:
    """Run one hsa command in-process; its stdout (exit code != 0 raises)."""
    root = get_command(app)
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        try:
            code = root.main(list(args), prog_name="hsa", standalone_mode=False)
        except SystemExit as exc:
            code = exc.code
    if code not in (None, 0):
        sys.stderr.write(out.getvalue())
        raise SystemExit(f"hsa {' '.join(args)} failed with exit code {code}")
    return out.getvalue()


def position_error_mm(plays: Path, model: Path, rig: Path) -> float:
    """Mean platform position error (mm) of ``model`` over every play in ``plays``."""
    ev = run_evaluation([plays], model, "uncoupled", rig, 2.0, 0.0, keep="stats")[0]
    return float(ev.reports()["model"].position_error_mm.mean)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--plans", default="full,quick,adaptive")
    ap.add_argument("--speeds", default="5,15,30", help="play speeds, rpm")
    ap.add_argument("--settle", default=None, help="--settle of every sweep (default: hsa's)")
    ap.add_argument("--quick", action="store_true", help="one play speed (30 rpm)")
    ap.add_argument("--keep", type=Path, default=None, help="keep the files in this folder")
    a = ap.parse_args()
    plans = [p.strip() for p in a.plans.split(",") if p.strip()]
    speeds = "30" if a.quick else a.speeds
    work = Path(tempfile.mkdtemp(prefix="bench-plans-"))
    try:
        rig = work / "rig.toml"
        rig.write_text(builtin_text("rig.toml"))
        cfg = ["--config", str(rig)]
        t0 = time.perf_counter()
        hsa("calibrate", "--port", "sim", "--reference", "sim", *cfg, "--out", str(rig), "--force")
        plays = work / "plays"
        hsa("play", "composite", "--rig", "sim", *cfg, "--speeds", speeds, "--out", str(plays))
        print(
            f"calibrated and played composite at {speeds} rpm in {time.perf_counter() - t0:.0f} s"
        )
        rows: dict[str, dict[str, Any]] = {}
        settle = ["--settle", a.settle] if a.settle else []
        for plan in plans:
            t1 = time.perf_counter()
            rec, model = work / f"{plan}.mcap", work / f"{plan}.toml"
            got = json.loads(
                hsa(
                    "sweep",
                    "--rig",
                    "sim",
                    *cfg,
                    "--plan",
                    plan,
                    *settle,
                    "--log-frames",
                    "window",
                    "--json",
                    "-o",
                    str(rec),
                )
            )["result"]
            t_sweep = time.perf_counter() - t1
            hsa("fit", "recordings", str(rec), *cfg, "--out", str(model))
            rows[plan] = {
                "states": got["done"],
                "settled": got["settled"],
                "rig_min": got["timing_s"]["elapsed_s"] / 60.0,
                "error_mm": position_error_mm(plays, model, rig),
                "travel_deg": got["travel_total_deg"],
                "cpu_s": time.perf_counter() - t1,
                "sweep_cpu_s": t_sweep,
                "plan": got.get("plan", {}),
            }
            r = rows[plan]
            print(
                f"  {plan}: {r['states']} states, {r['rig_min']:.1f} rig-min, play error "
                f"{r['error_mm']:.3f} mm ({r['cpu_s']:.0f} s)",
                flush=True,
            )
        print()
        ref = rows.get("full")
        head = (
            f"{'plan':<9} {'states':>6} {'rig min':>8} {'x full':>7} {'travel deg':>11} "
            f"{'play err mm':>12} {'x full':>7}"
        )
        print(head)
        print("-" * len(head))
        for plan, r in rows.items():
            tr = f"{r['rig_min'] / ref['rig_min']:.3f}" if ref else "-"
            er = f"{r['error_mm'] / ref['error_mm']:.3f}" if ref else "-"
            print(
                f"{plan:<9} {r['states']:>6} {r['rig_min']:>8.1f} {tr:>7} "
                f"{r['travel_deg']:>11,.0f} {r['error_mm']:>12.3f} {er:>7}"
            )
        ad = rows.get("adaptive", {}).get("plan", {}).get("adaptive")
        if ad:
            print(f"\nadaptive stopped: {ad['stopped_because']}")
            for st in ad["stages"]:
                e = st["predicted_rmse_mm"]
                print(
                    f"  {st['label']}: {st['states']} states, predicted held-out length "
                    f"error {'-' if e is None else f'{e:.3f} mm'}"
                )
        if "quick" in rows:
            q = rows["quick"]
            ok_t = q["rig_min"] <= QUICK_MAX_RIG_MIN
            print(
                f"\ntarget quick <= {QUICK_MAX_RIG_MIN:g} rig-min: {q['rig_min']:.1f} "
                f"{'met' if ok_t else 'NOT met'}"
            )
            if ref:
                ratio = q["error_mm"] / ref["error_mm"]
                ok_e = ratio <= QUICK_MAX_ERROR_RATIO
                print(
                    f"target quick play error <= {QUICK_MAX_ERROR_RATIO:g} x full: "
                    f"{ratio:.3f} {'met' if ok_e else 'NOT met'}"
                )
        print(f"\ntotal {time.perf_counter() - t0:.0f} s of CPU/wall")
    finally:
        if a.keep is not None:
            shutil.copytree(work, a.keep, dirs_exist_ok=True)
        shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
