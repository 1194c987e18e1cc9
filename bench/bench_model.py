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
3. optionally (``--validate``) ``hsa fit --validate`` on a FIRST pair of plays chooses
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


def judge(model_path: Path, recording: Path, rig) -> tuple[float, float, int]:
    """(mean position error mm, mean |yaw error| deg, samples) of a model on a recording."""
    from hsa_cli import fitting
    from hsa_cli.model import load_model
    from hsa_cli.model_selection import read_validation

    val = read_validation([recording], rig)
    pos, yaw = fitting.pose_errors(
        load_model(model_path), val.theta_deg, val.position_mm, val.yaw_deg
    )
    return float(pos.mean()), float(np.mean(np.abs(yaw))), int(pos.size)


def run_twin(kind: str, step: float, validate: bool, folder: Path) -> dict[str, object]:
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
        "none",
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
        f"\ntwin '{kind}' ({cfg.name}), sweep --step {step:g}: {t_sweep:.1f} s, fit {t_fit:.1f} s"
    )
    for name, p in models.items():
        m = load_model(p)
        print(
            f"  {name:9s} model: {m.structure}, twist "
            f"{'on' if m.has_twist else 'off'}, rigid end {m.rigid_end_mm:g} mm"
        )
    results: dict[str, object] = {}
    print(
        f"  {'held-out play':14s} {'samples':>8s} "
        + " ".join(f"{n + ' mm':>13s}" for n in models)
        + f" {'default/paper':>14s} {'target':>7s} "
        f"{'yaw deg (default, paper)':>26s}"
    )
    for traj in trajectories:
        rec = plays[traj, 0]
        row = {n: judge(p, rec, rig) for n, p in models.items()}
        ratio = row["default"][0] / row["paper"][0]
        target = 0.8 if traj == "composite" else 0.5
        results[traj] = {"errors": row, "ratio": ratio, "target": target}
        print(
            f"  {traj:14s} {row['default'][2]:8d} "
            + " ".join(f"{row[n][0]:13.3f}" for n in models)
            + f" {ratio:14.3f} {target:7.1f} "
            f"{row['default'][1]:13.2f} {row['paper'][1]:12.2f}"
        )
        if "validated" in row:
            results[traj]["validated_ratio"] = row["validated"][0] / row["paper"][0]
    ok = all(r["ratio"] <= r["target"] for r in results.values())  # type: ignore[index]
    yaw_ok = all(r["errors"]["default"][1] <= 2.0 for r in results.values())  # type: ignore
    print(
        f"  targets: position ratios {'met' if ok else 'NOT met'}; yaw error <= 2 deg "
        f"{'met' if yaw_ok else 'NOT met'}"
    )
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
    args = ap.parse_args()
    kinds = ("default", "real") if args.twin == "both" else (args.twin,)
    with tempfile.TemporaryDirectory() as tmp:
        for kind in kinds:
            run_twin(kind, args.step, args.validate, Path(tmp))


if __name__ == "__main__":
    main()
