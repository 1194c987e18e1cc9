"""Benchmark: does the default model hold on held-out plays? (issue 12 targets)

On the twin (``hsa sweep --rig sim``, fast virtual clock, a coarse grid):

1. a sweep is recorded and fitted twice with ``hsa fit``: the DEFAULT (symmetric structure,
   twist model auto, the rig's rigid end) and the PAPER structure (``--structure paper
   --twist off``, the paper's model);
2. held-out plays of configs/trajectories composite and twist (on the same twin, i.e. the
   same seed: another seed draws other units, another platform) are read by the same
   recording -> samples path as ``hsa evaluate`` and each model's mean position error
   (mm) and mean |yaw error| (deg) is printed, with the ratios
   default / paper. Targets: <= 0.8 on composite, <= 0.5 on twist, yaw error <= 2 deg;
3. with and without creep: ``hsa fit`` estimates the HSAs' creep (``[creep] tau_s``) from
   the decay after each move (the sweep is recorded with ``--log-frames all`` for that), and
   every figure is printed twice, predicted through the creep lag ("creep") and statically
   ("static", ``hsa evaluate --no-creep``), plus the default with creep against the paper's
   model as published (static): what part creep plays is the difference;
4. optionally (``--validate``) ``hsa fit --validate`` on a FIRST pair of plays chooses
   among every structure / twist / rigid end (``--rigid-end auto``) on a pair of plays at
   10 rpm, and the chosen model is judged on the 15 rpm pair (so that its figure is not the
   one it was chosen on).

``--twin real`` runs the same on a twin with the settings configs/sim.toml names for a
real platform (yaw_stretches_hsas = true, twist_deg_per_mm = 1.1 (about +-50 deg of yaw at
tau = +-360 deg), rigid_end_mm = 8, length_bow_mm = 1), written to a temporary sim config;
``--twin default`` (the default) uses configs/sim.toml as it is. Nothing is tuned: the
figures are what the fits give.

Run:  python bench/bench_model.py [--step 60] [--twin default|real|both] [--validate]
(--step 60: 256 states, about a minute per twin on one core; --step 30: 2401 states.)
``--log-frames none`` records the sweep without frames as before (creep then stays off).
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
REAL_TWIN = {
    "yaw_stretches_hsas": "true",
    "twist_deg_per_mm": "1.1",
    "rigid_end_mm": "8.0",
    "length_bow_mm": "1.0",
}


def hsa(*args: object) -> None:
    cmd = [sys.executable, "-m", "hsa_cli", *[str(a) for a in args]]
    r = subprocess.run(cmd, capture_output=True, text=True, cwd=REPO)
    if r.returncode != 0:
        raise SystemExit(f"{' '.join(cmd)} failed ({r.returncode}):\n{r.stderr or r.stdout}")


def sim_config(kind: str, folder: Path) -> Path:
    text = (REPO / "configs" / "sim.toml").read_text()
    if kind == "real":
        lines = []
        for line in text.splitlines():
            key = line.split("=")[0].strip()
            if key in REAL_TWIN and "=" in line and not line.lstrip().startswith("#"):
                line = f"{key} = {REAL_TWIN[key]}"
            lines.append(line)
        text = "\n".join(lines) + "\n"
        missing = [k for k in REAL_TWIN if f"{k} = {REAL_TWIN[k]}" not in text]
        if missing:
            raise SystemExit(
                f"configs/sim.toml has no key(s) {', '.join(missing)}: this twin "
                "cannot be set up like a real platform"
            )
    p = folder / f"sim_{kind}.toml"
    p.write_text(text)
    return p


def judge(model_path: Path, recording: Path, rig, creep: bool) -> tuple[float, float, int]:
    """(mean position error mm, mean |yaw error| deg, samples) of a model on a recording,
    through the model's creep lag (``creep``) or statically, as ``hsa evaluate`` does."""
    from hsa_cli.model import load_model
    from hsa_cli.model_selection import read_validation, validation_errors

    model = load_model(model_path)
    val = read_validation([recording], rig)
    pos, yaw = validation_errors(model, val, model.creep_tau_s if creep else None)
    return float(pos.mean()), float(np.mean(np.abs(yaw))), int(pos.size)


def run_twin(
    kind: str, step: float, validate: bool, folder: Path, log_frames: str = "all"
) -> dict[str, object]:
    from hsa_cli.model import load_rig

    cfg = sim_config(kind, folder)
    sweep = folder / f"{kind}_sweep.mcap"
    t0 = time.perf_counter()
    hsa(
        "sweep",
        "--rig",
        "sim",
        "--sim-config",
        cfg,
        "--step",
        step,
        "--log-frames",
        log_frames,
        "--out",
        sweep,
        "-q",
    )
    t_sweep = time.perf_counter() - t0
    plays: dict[tuple[str, int], Path] = {}
    trajectories = ["composite"]
    if (REPO / "configs" / "trajectories" / "twist.toml").is_file():
        trajectories.append("twist")
    else:
        print("  note: configs/trajectories/twist.toml is missing: the twist target is skipped")
    # The plays run on the SAME twin as the sweep (its seed draws the units' variation, so
    # another seed would be another platform); the second pair (--validate) runs at another
    # speed, so it is another recording of the same platform.
    speeds = (15.0, 10.0) if validate else (15.0,)
    for traj in trajectories:
        for k, rpm in enumerate(speeds):
            p = folder / f"{kind}_{traj}_{rpm:g}rpm.mcap"
            hsa(
                "play",
                traj,
                "--rig",
                "sim",
                "--sim-config",
                cfg,
                "--speed-rpm",
                rpm,
                "--out",
                p,
                "-q",
            )
            plays[traj, k] = p
    default, paper = folder / f"{kind}_default.toml", folder / f"{kind}_paper.toml"
    t0 = time.perf_counter()
    hsa("fit", sweep, "--out", default)
    t_fit = time.perf_counter() - t0
    hsa("fit", sweep, "--structure", "paper", "--twist", "off", "--out", paper)
    models = {"default": default, "paper": paper}
    if validate:
        chosen = folder / f"{kind}_validated.toml"
        val_args = [a for t in trajectories for a in ("--validate", plays[t, 1])]
        hsa("fit", sweep, *val_args, "--rigid-end", "auto", "--out", chosen)
        models["validated"] = chosen
    rig = load_rig(REPO / "configs" / "rig.toml")
    from hsa_cli.model import load_model

    print(
        f"\ntwin '{kind}' ({cfg.name}), sweep --step {step:g} --log-frames {log_frames}: "
        f"{t_sweep:.1f} s, fit {t_fit:.1f} s"
    )
    for name, p in models.items():
        m = load_model(p)
        creep = f"creep tau {m.creep_tau_s:.4g} s" if m.has_creep else "no creep"
        print(
            f"  {name:9s} model: {m.structure}, twist "
            f"{'on' if m.has_twist else 'off'}, rigid end {m.rigid_end_mm:g} mm, {creep}"
        )
    results: dict[str, object] = {}
    cols = [f"{n} {how}" for how in ("creep", "static") for n in models]
    print(
        f"  {'held-out play':14s} {'samples':>7s} "
        + " ".join(f"{c + ' mm':>17s}" for c in cols)
        + f" {'ratio creep':>11s} {'ratio static':>12s} {'def+creep/paper':>15s} {'target':>6s}"
        f" {'yaw deg (default, paper; creep)':>32s}"
    )
    for traj in trajectories:
        rec = plays[traj, 0]
        row = {
            (n, how): judge(p, rec, rig, how == "creep")
            for how in ("creep", "static")
            for n, p in models.items()
        }
        ratio_c = row["default", "creep"][0] / row["paper", "creep"][0]
        ratio_s = row["default", "static"][0] / row["paper", "static"][0]
        ratio_x = row["default", "creep"][0] / row["paper", "static"][0]
        target = 0.8 if traj == "composite" else 0.5
        results[traj] = {
            "errors": {f"{n} {how}": v for (n, how), v in row.items()},
            "ratio_creep": ratio_c,
            "ratio_static": ratio_s,
            "ratio_default_creep_vs_paper_static": ratio_x,
            "target": target,
            "yaw_default_deg": row["default", "creep"][1],
        }
        print(
            f"  {traj:14s} {row['default', 'creep'][2]:7d} "
            + " ".join(f"{row[n, how][0]:17.3f}" for how in ("creep", "static") for n in models)
            + f" {ratio_c:11.3f} {ratio_s:12.3f} {ratio_x:15.3f} {target:6.1f}"
            f" {row['default', 'creep'][1]:16.2f} {row['paper', 'creep'][1]:15.2f}"
        )
        if "validated" in models:
            results[traj]["validated_ratio_creep"] = (
                row["validated", "creep"][0] / row["paper", "creep"][0]
            )
    for key, what in (
        ("ratio_creep", "both with creep"),
        ("ratio_static", "both static"),
        ("ratio_default_creep_vs_paper_static", "default with creep vs paper static"),
    ):
        ok = all(r[key] <= r["target"] for r in results.values())  # type: ignore[index]
        print(f"  targets, position ratio ({what}): {'met' if ok else 'NOT met'}")
    yaw_ok = all(r["yaw_default_deg"] <= 2.0 for r in results.values())  # type: ignore
    print(f"  target, default yaw error <= 2 deg (creep): {'met' if yaw_ok else 'NOT met'}")
    return results


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--step", type=float, default=60.0, help="sweep grid step, deg")
    ap.add_argument(
        "--twin",
        choices=("default", "real", "both"),
        default="default",
        help="configs/sim.toml as it is, or set up like a real platform",
    )
    ap.add_argument(
        "--validate",
        action="store_true",
        help="also hsa fit --validate on one pair of plays, judged on another",
    )
    ap.add_argument(
        "--log-frames",
        choices=("all", "none"),
        default="all",
        help="the sweep's frames: all (creep is estimated from them) or none (creep off)",
    )
    args = ap.parse_args()
    kinds = ("default", "real") if args.twin == "both" else (args.twin,)
    with tempfile.TemporaryDirectory() as tmp:
        for kind in kinds:
            run_twin(kind, args.step, args.validate, Path(tmp), args.log_frames)


if __name__ == "__main__":
    main()
