"""Forward kinematics theta -> position: vectorised samples/s against a per-sample loop.

"vectorised" is the path `predict` uses (lengths -> position by the chord identity of
kinematics.position_from_lengths); "via arc" goes through (kappa, phi, s) explicitly.
"in blocks" shows each paper FK function before/after side by side: one pass over the whole
array (block > N) against blocks of kinematics.FK_BLOCK (16 k) samples whose temporaries stay
in cache; the bench asserts both give the same bits. With ``--baseline REV`` it also times
the same functions of hsa_cli/kinematics.py as of git revision REV (loaded from `git show`,
run interleaved with the current code, both blocked) and prints the largest relative
difference of their results (the kernels' rewrites stay within 1e-12; they are a few ulp).
"yaw-aware" is kinematics.pose_from_lengths_yaw (lengths + yaw -> arc, position and, with
rotation, R_arc Rz(psi)): Newton steps from the paper's closed form, in blocks of 16 k
samples, on the lengths of the same angles with a yaw of 0.14 deg per deg of tau (up to
+-50 deg, the real platform's range).

Run: python bench/bench_kinematics.py [N] [--baseline REV]
  e.g. --baseline abc7fe3 (the kernels before the issue-16 rewrite: hypot, arctan2 and
  masked divides)
Targets: paper FK >= 5 million samples/s, yaw-aware FK >= 1 million samples/s, on one core.
Pins BLAS to one thread and times CPU seconds, so the figures are per core.
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")

import argparse  # noqa: E402
import importlib.util  # noqa: E402
import math  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
import types  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

from hsa_cli.kinematics import (  # noqa: E402
    FK_BLOCK,
    arc_from_lengths,
    lengths_from_angles,
    lengths_from_arc_yaw,
    pose_from_lengths_yaw,
    position_from_arc,
    position_from_lengths,
    predict,
    rotation_from_arc,
    twist_sum_deg,
)
from hsa_cli.model import load_model  # noqa: E402


def per_sample(theta_deg: np.ndarray, beta0: np.ndarray, beta1: np.ndarray, d: float) -> list:
    """The same formulas written the obvious way, one sample at a time (the baseline)."""
    out = []
    for th in theta_deg.tolist():
        lA, lB, lC, lD = (sum(beta0[i][j] * th[j] for j in range(4)) + beta1[i] for i in range(4))
        a, b = (lC - lA) / (lC + lA), (lD - lB) / (lD + lB)
        kappa = math.hypot(a, b) / d
        phi = math.atan2(a - b, a + b)
        ls = (lA + lB + lC + lD) / 4
        if kappa < 1e-12:
            out.append((0.0, 0.0, ls))
            continue
        s = 2 / kappa * math.asin(kappa * ls / 2)
        r = (1 - math.cos(kappa * s)) / kappa
        out.append((r * math.cos(phi), r * math.sin(phi), math.sin(kappa * s) / kappa))
    return out


def _arrays(result) -> list:
    """The arrays of a result: a dataclass's fields, a tuple's items or the array itself."""
    if hasattr(result, "__dict__"):
        return list(result.__dict__.values())
    return list(result) if isinstance(result, tuple) else [result]


def best_of(fn, repeats: int) -> float:
    """Best CPU time (s) of this process over ``repeats`` runs: on the shared build machine
    the wall clock mostly measures the other jobs; BLAS is pinned to one thread, so CPU time
    is one core's time."""
    times = []
    for _ in range(repeats):
        t0 = time.process_time()
        fn()
        times.append(time.process_time() - t0)
    return min(times)


def baseline_module(rev: str) -> types.ModuleType:
    """hsa_cli/kinematics.py as of git revision ``rev``, imported as its own module."""
    repo = Path(__file__).resolve().parents[1]
    text = subprocess.run(
        ["git", "show", f"{rev}:hsa_cli/kinematics.py"],
        cwd=repo,
        capture_output=True,
        text=True,
        check=True,
    ).stdout
    spec = importlib.util.spec_from_loader("kinematics_baseline", loader=None)
    assert spec is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses look their module up there
    exec(compile(text, f"{rev}:hsa_cli/kinematics.py", "exec"), module.__dict__)
    return module


def max_rel_diff(a: np.ndarray, b: np.ndarray) -> float:
    """Largest |a - b| / max(|a|, |b|) over the entries (0 where both are 0)."""
    den = np.maximum(np.abs(a), np.abs(b))
    diff = np.abs(a - b)
    nz = den > 0
    return float(np.max(diff[nz] / den[nz])) if nz.any() else 0.0


def against_baseline(rev: str, cases: dict, repeats: int = 5) -> None:
    """Each case ``fn(module)`` timed on the baseline and the current module, interleaved
    (a load spike on the shared machine hits both), best CPU time of ``repeats``."""
    import hsa_cli.kinematics as current

    old = baseline_module(rev)
    print(f"paper FK, current against {rev} (both blocked; best of {repeats}, interleaved)")
    print(f"  {'function':22s} {rev[:10]:>10s} {'current':>10s} {'speed-up':>9s}  max rel diff")
    for name, fn in cases.items():
        diff = max(
            max_rel_diff(np.asarray(x), np.asarray(y))
            for x, y in zip(_arrays(fn(old)), _arrays(fn(current)), strict=True)
        )
        t_old, t_new = [], []
        for _ in range(repeats):
            t_old.append(best_of(lambda fn=fn: fn(old), 1))
            t_new.append(best_of(lambda fn=fn: fn(current), 1))
        a, b = min(t_old), min(t_new)
        print(f"  {name:22s} {a * 1e3:7.0f} ms {b * 1e3:7.0f} ms {a / b:8.2f}x  {diff:.1e}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("n", nargs="?", type=int, default=2_000_000, help="samples")
    ap.add_argument("--baseline", metavar="REV", help="also time kinematics.py as of git REV")
    args = ap.parse_args()
    n = args.n
    model = load_model()
    rng = np.random.default_rng(0)
    theta = rng.uniform(0, 180, (n, 4))

    def vectorised():
        L = lengths_from_angles(theta, model.beta0_mm_per_deg, model.beta1_mm)
        return position_from_lengths(L, model.d_mm)

    def via_arc():  # the paper's chain step by step: lengths -> (kappa, phi, s) -> position
        L = lengths_from_angles(theta, model.beta0_mm_per_deg, model.beta1_mm)
        k, p, s = arc_from_lengths(L, model.d_mm)
        return position_from_arc(k, p, s)

    n_loop = min(n, 100_000)
    b0, b1 = model.beta0_mm_per_deg.tolist(), model.beta1_mm.tolist()
    t_vec = best_of(vectorised, 3)
    t_arc = best_of(via_arc, 3)
    t_loop = best_of(lambda: per_sample(theta[:n_loop], b0, b1, model.d_mm), 1)
    ref = np.array(per_sample(theta[:1000], b0, b1, model.d_mm))
    assert np.allclose(vectorised()[:1000], ref, atol=1e-9), "vectorised and loop disagree"
    assert np.allclose(via_arc()[:1000], ref, atol=1e-9), "arc path and loop disagree"
    vec_rate, loop_rate = n / t_vec, n_loop / t_loop
    print(f"forward kinematics theta -> position, {n:,} samples (loop: {n_loop:,})")
    print(f"  vectorised : {vec_rate / 1e6:8.2f} M samples/s  ({t_vec * 1e3:.0f} ms)")
    print(
        f"  via arc    : {n / t_arc / 1e6:8.2f} M samples/s  ({t_arc * 1e3:.0f} ms)"
        "  (lengths -> kappa, phi, s -> position)"
    )
    print(f"  per-sample : {loop_rate / 1e6:8.2f} M samples/s  ({t_loop * 1e3:.0f} ms)")
    print(f"  ratio      : {vec_rate / loop_rate:8.1f} x")
    target = 5e6
    print(
        f"  target     : >= {target / 1e6:.0f} M samples/s -> "
        f"{'MET' if vec_rate >= target else 'NOT MET'}"
    )

    # the paper FK in blocks: before (one whole-array pass) / after (FK_BLOCK samples)
    whole = n + 1
    L = lengths_from_angles(theta, model.beta0_mm_per_deg, model.beta1_mm)
    k_, p_, s_ = arc_from_lengths(L, model.d_mm)
    cases = [
        ("predict", lambda b: predict(theta, model, block=b)),
        ("position_from_lengths", lambda b: position_from_lengths(L, model.d_mm, block=b)),
        ("arc_from_lengths", lambda b: arc_from_lengths(L, model.d_mm, block=b)),
        ("position_from_arc", lambda b: position_from_arc(k_, p_, s_, block=b)),
        ("rotation_from_arc", lambda b: rotation_from_arc(k_, p_, s_, block=b)),
    ]
    print(
        f"paper FK in blocks of {FK_BLOCK:,} samples, {n:,} samples (before: one whole-array pass)"
    )
    print(f"  {'function':22s} {'before':>10s} {'after':>10s} {'speed-up':>9s}  same bits")
    for name, fn in cases:
        a, b = fn(whole), fn(FK_BLOCK)
        same = all(np.array_equal(x, y) for x, y in zip(_arrays(a), _arrays(b), strict=True))
        assert same, f"{name}: blocked and whole-array results differ"
        t_before = best_of(lambda fn=fn: fn(whole), 3)
        t_after = best_of(lambda fn=fn: fn(FK_BLOCK), 3)
        print(
            f"  {name:22s} {t_before * 1e3:8.0f} ms {t_after * 1e3:8.0f} ms "
            f"{t_before / t_after:8.2f}x  {'yes' if same else 'NO'}"
        )

    if args.baseline:
        against_baseline(
            args.baseline,
            {
                "predict": lambda k: k.predict(theta, model),
                "position_from_lengths": lambda k: k.position_from_lengths(L, model.d_mm),
                "arc_from_lengths": lambda k: k.arc_from_lengths(L, model.d_mm),
                "position_from_arc": lambda k: k.position_from_arc(k_, p_, s_),
                "rotation_from_arc": lambda k: k.rotation_from_arc(k_, p_, s_),
            },
        )

    # yaw-aware forward kinematics: lengths + yaw -> arc, position (and rotation)
    L = lengths_from_angles(theta, model.beta0_mm_per_deg, model.beta1_mm)
    yaw = np.deg2rad(0.14 * twist_sum_deg(theta))
    # check: the exact yawed chords of the answer's arcs give those arcs back
    pe = pose_from_lengths_yaw(L[:1000], yaw[:1000], model.d_mm)
    exact = lengths_from_arc_yaw(pe.kappa_per_mm, pe.phi_rad, pe.s_mm, yaw[:1000], model.d_mm)
    back = pose_from_lengths_yaw(exact, yaw[:1000], model.d_mm)
    assert np.allclose(back.s_mm, pe.s_mm, atol=1e-9), "yaw-aware FK does not invert chords"
    t_pos = best_of(lambda: pose_from_lengths_yaw(L, yaw, model.d_mm, rotation=False), 3)
    t_rot = best_of(lambda: pose_from_lengths_yaw(L, yaw, model.d_mm), 3)
    t_lsq = best_of(
        lambda: pose_from_lengths_yaw(
            L, yaw, model.d_mm, rotation=False, estimator="least_squares"
        ),
        3,
    )
    pos_rate = n / t_pos
    print(f"yaw-aware forward kinematics lengths + yaw -> arc, pose, {n:,} samples")
    print(
        f"  position   : {pos_rate / 1e6:8.2f} M samples/s  ({t_pos * 1e3:.0f} ms)"
        "  (estimator 'paper', the default)"
    )
    print(
        f"  + rotation : {n / t_rot / 1e6:8.2f} M samples/s  ({t_rot * 1e3:.0f} ms)"
        "  (R_arc Rz(psi) as (N, 3, 3))"
    )
    print(
        f"  lsq        : {n / t_lsq / 1e6:8.2f} M samples/s  ({t_lsq * 1e3:.0f} ms)"
        "  (estimator 'least_squares', position)"
    )
    print(f"  paper FK   : {vec_rate / 1e6:8.2f} M samples/s  (above, for comparison)")
    target = 1e6
    print(
        f"  target     : >= {target / 1e6:.0f} M samples/s -> "
        f"{'MET' if pos_rate >= target else 'NOT MET'}"
    )


if __name__ == "__main__":
    main()
