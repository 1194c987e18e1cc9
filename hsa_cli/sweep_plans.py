"""Sweep plans: which states of the sweep's grid are visited, in what order (``full``,
``quick``, ``adaptive``), and what fit uncertainty each plan predicts.

Every plan is a subset of the sweep's grid (hsa_cli.sweep.Grid) with the grid's own state
numbering (lexicographic index), so ``--resume``, ``hsa fit`` and merging pieces work
unchanged whichever plan made a recording.

* ``full`` - every grid state (the paper's 7^4 = 2401), in ``--order``.
* ``quick`` - the coarse grid: per servo ``QUICK_LEVELS`` evenly spaced grid angles
  (0/60/120/180 deg on the default 0..180 step 30 grid: 4^4 = 256 states), in Gray order on
  the coarse digits (every move turns one servo one coarse step).
* ``adaptive`` - a coarser grid first (``AdaptiveSettings.coarse_levels``, 0/90/180: 81
  states), then batches of states added greedily where they most increase the
  D-criterion (log det of the information matrix) of the linear length model
  ``L = beta0 theta + beta1`` with the default symmetric structure (hsa_cli.fitting), each
  batch ordered for least travel, until the predicted held-out length error (from the
  states recorded so far) stops improving by ``min_gain`` or ``max_states`` is reached.

Pure numpy and plain data: no I/O, no clock, no recording layer (like hsa_cli.sweep).
Coefficient order of the symmetric structure: g_s, g_a, g_d (mm/deg), b_A..b_D (mm).
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from hsa_cli import fitting
from hsa_cli.errors import InputError
from hsa_cli.sweep import (
    ORDERS,
    Grid,
    SweepPlan,
    gray_digits,
    index_from_digits,
    lex_digits,
    order_indices,
)

PLANS = ("full", "quick", "adaptive")
DEFAULT_PLAN = "full"
QUICK_LEVELS = 4  # angles per servo of the quick plan (0/60/120/180 deg: 4^4 = 256 states)

# The structure the plans are designed for (hsa fit's default) and its coefficient names.
DESIGN_STRUCTURE = fitting.DEFAULT_STRUCTURE
COEFFICIENTS = ("g_s", "g_a", "g_d", "b_A", "b_B", "b_C", "b_D")
COEFFICIENT_UNITS = ("mm/deg",) * 3 + ("mm",) * 4

# Per-state scatter of an observed HSA length about the fitted model, mm, assumed by the
# dry run's predicted coefficient uncertainties (they scale with it): the RMS length
# residual of hsa fit's default model on a full sweep of the twin (docs/sweep-plans.md;
# mostly the linear model's misfit, the mocap noise alone is ~0.02 mm per state). On a
# real rig, scale the figures by your own fit's residual_mm rms over this.
ASSUMED_LENGTH_SD_MM = 0.95


def check_order(order: str) -> str:
    if order not in ORDERS:
        raise InputError(f"--order {order!r}: expected one of {', '.join(ORDERS)}")
    return order


def check_plan(plan: str) -> str:
    if plan not in PLANS:
        raise InputError(f"--plan {plan!r}: expected one of {', '.join(PLANS)}")
    return plan


@dataclass(frozen=True)
class AdaptiveSettings:
    """How the adaptive plan grows.

    coarse_levels: angles per servo of the first, coarse stage (3: 0/90/180 deg, 81
      states). batch_states: states added per stage. max_states: the plan never grows past
      this many states. min_gain: stop once a stage improves the predicted held-out length
      error by less than this fraction. seed: breaks exact ties of the D-criterion gain
      (the symmetric structure makes many states equally informative): the same seed
      gives the same plan.
    """

    coarse_levels: int = 3
    batch_states: int = 48
    max_states: int = 81 + 4 * 48
    min_gain: float = 0.01
    seed: int = 0

    def __post_init__(self) -> None:
        if self.coarse_levels < 2:
            raise InputError(f"adaptive coarse_levels = {self.coarse_levels}: expected 2 or more")
        if self.batch_states < 1:
            raise InputError(f"adaptive batch_states = {self.batch_states}: expected 1 or more")
        if self.max_states < 1:
            raise InputError(f"adaptive max_states = {self.max_states}: expected 1 or more")
        if not (math.isfinite(self.min_gain) and 0.0 <= self.min_gain < 1.0):
            raise InputError(f"adaptive min_gain = {self.min_gain!r}: expected 0 <= gain < 1")


# ---------------------------------------------------------------------------------------
# State sets


def coarse_levels(radix: int, levels: int) -> np.ndarray:
    """Grid digits (ascending, unique) of ``levels`` evenly spaced angles out of ``radix``,
    both ends included: (7, 4) -> [0, 2, 4, 6]; (7, 3) -> [0, 3, 6]. All digits when the
    grid has no more than ``levels`` angles."""
    if radix <= levels:
        return np.arange(radix, dtype=np.int64)
    return np.unique(np.round(np.linspace(0, radix - 1, levels)).astype(np.int64))


def coarse_indices(grid: Grid, levels: int, order: str = "gray") -> np.ndarray:
    """Grid indices (M,) of the coarse sub-grid with ``levels`` angles per servo, in
    ``order`` on the coarse digits (gray: consecutive states differ in one servo by one
    coarse step)."""
    sub = [coarse_levels(r, levels) for r in grid.radices]
    radices = tuple(len(s) for s in sub)
    if order == "gray":
        d = gray_digits(radices)
    elif order == "lex":
        d = lex_digits(radices)
    else:
        raise InputError(f"--order {order!r}: expected one of {', '.join(ORDERS)}")
    fine = np.stack([sub[j][d[:, j]] for j in range(4)], axis=1)
    return index_from_digits(fine, grid.radices)


def plan_indices(grid: Grid, plan: str, order: str = "gray") -> np.ndarray:
    """The grid indices of a fixed plan in visiting order (``adaptive``: its first, coarse
    stage; the rest depends on the data)."""
    check_plan(plan)
    if plan == "full":
        return order_indices(grid, order)
    if plan == "quick":
        return coarse_indices(grid, QUICK_LEVELS, order)
    return coarse_indices(grid, AdaptiveSettings().coarse_levels, order)


def sweep_plan_of(
    grid: Grid, order: str, indices: np.ndarray, completed: Mapping[int, Any] | Sequence[int] = ()
) -> SweepPlan:
    """A SweepPlan of ``indices`` (visiting order) leaving out the completed ones."""
    indices = np.asarray(indices, dtype=np.int64)
    done = np.fromiter((int(i) for i in completed), dtype=np.int64)
    keep = ~np.isin(indices, done)
    kept = indices[keep]
    return SweepPlan(
        grid,
        order,
        kept,
        grid.theta_from_index(kept) if len(kept) else np.zeros((0, 4)),
        int((~keep).sum()),
    )


# ---------------------------------------------------------------------------------------
# Design criteria of the linear length model


def information_matrix(theta_deg: np.ndarray, structure: str = DESIGN_STRUCTURE) -> np.ndarray:
    """X^T X (p, p) of the stacked length design for states ``theta_deg`` (N, 4) deg."""
    x = fitting.stacked_design(np.asarray(theta_deg, dtype=float).reshape(-1, 4), structure)
    return x.T @ x


def d_criterion(theta_deg: np.ndarray, structure: str = DESIGN_STRUCTURE) -> float:
    """log det X^T X of the states (N, 4) deg; -inf when the model is not identifiable."""
    sign, logdet = np.linalg.slogdet(information_matrix(theta_deg, structure))
    return float(logdet) if sign > 0 else -math.inf


def coefficient_se(
    theta_deg: np.ndarray,
    length_sd_mm: float = ASSUMED_LENGTH_SD_MM,
    structure: str = DESIGN_STRUCTURE,
) -> np.ndarray:
    """Predicted standard error of each coefficient (p,) (COEFFICIENTS order; mm/deg, mm)
    for a fit to states ``theta_deg`` (N, 4) with independent length scatter
    ``length_sd_mm``: sd * sqrt(diag((X^T X)^-1)). NaN when not identifiable."""
    m = information_matrix(theta_deg, structure)
    if len(np.atleast_2d(theta_deg)) == 0 or np.linalg.matrix_rank(m) < m.shape[0]:
        return np.full(m.shape[0], np.nan)
    return length_sd_mm * np.sqrt(np.diag(np.linalg.inv(m)))


def d_optimal_sequence(
    grid: Grid,
    start: Sequence[int] | np.ndarray,
    n_add: int,
    seed: int = 0,
    structure: str = DESIGN_STRUCTURE,
) -> np.ndarray:
    """Greedy D-optimal additions (up to ``n_add`` grid indices, in order of choice) to the
    states ``start``: each step adds the grid state that most increases log det X^T X,
    log det(I + X_c M^-1 X_c^T) by the determinant lemma (X_c the state's 4 design rows).
    Exact ties (the structure's symmetry makes many) go to the state ranked first by a
    permutation drawn from ``seed``. The start set must identify the model."""
    start = np.asarray(start, dtype=np.int64)
    cand = np.setdiff1d(np.arange(grid.n_states, dtype=np.int64), start)
    if n_add <= 0 or len(cand) == 0:
        return np.zeros(0, dtype=np.int64)
    m = information_matrix(grid.theta_from_index(start), structure)
    if np.linalg.matrix_rank(m) < m.shape[0]:
        raise InputError("adaptive plan: the coarse states do not identify the length model")
    xc = fitting.stacked_design(grid.theta_from_index(cand), structure).reshape(len(cand), 4, -1)
    rank = np.random.default_rng(seed).permutation(len(cand))
    alive = np.ones(len(cand), dtype=bool)
    eye = np.eye(4)
    chosen: list[int] = []
    for _ in range(min(n_add, len(cand))):
        minv = np.linalg.inv(m)
        a = np.einsum("cip,pq,cjq->cij", xc, minv, xc, optimize=True)
        gain = np.linalg.slogdet(eye[None] + a)[1]
        gain[~alive] = -np.inf
        best = gain.max()
        tied = gain >= best - 1e-9 * max(1.0, abs(best))
        c = int(np.argmin(np.where(tied, rank, len(cand))))
        chosen.append(int(cand[c]))
        alive[c] = False
        m = m + xc[c].T @ xc[c]
    return np.asarray(chosen, dtype=np.int64)


def travel_order(theta_deg: np.ndarray, start_theta_deg: np.ndarray | None = None) -> np.ndarray:
    """A visiting order (permutation of the N rows of ``theta_deg`` (N, 4) deg) for little
    travel: nearest neighbour from ``start_theta_deg`` (4,) (default: the first row), the
    distance being the move time (the largest single-servo step) with the total servo
    travel breaking ties; the lowest row wins a remaining tie."""
    theta = np.asarray(theta_deg, dtype=float)
    n = len(theta)
    if n == 0:
        return np.zeros(0, dtype=np.int64)
    left = np.ones(n, dtype=bool)
    order = []
    here = theta[0] if start_theta_deg is None else np.asarray(start_theta_deg, dtype=float)
    for _ in range(n):
        step = np.abs(theta - here[None, :])
        cost = step.max(axis=1) * 1e3 + step.sum(axis=1)
        cost[~left] = np.inf
        k = int(np.argmin(cost))
        order.append(k)
        left[k] = False
        here = theta[k]
    return np.asarray(order, dtype=np.int64)


def batches_in_order(
    grid: Grid, first: np.ndarray, additions: np.ndarray, batch_states: int
) -> np.ndarray:
    """``first`` (visiting order) then ``additions`` in batches of ``batch_states``, each
    batch in :func:`travel_order` from the last state before it: the adaptive plan's
    visiting order when every batch runs (grid indices)."""
    out = [np.asarray(first, dtype=np.int64)]
    last = int(out[0][-1])
    for b in range(0, len(additions), batch_states):
        batch = np.asarray(additions[b : b + batch_states], dtype=np.int64)
        batch = batch[travel_order(grid.theta_from_index(batch), grid.theta_from_index(last)[0])]
        out.append(batch)
        last = int(batch[-1])
    return np.concatenate(out)


def predicted_holdout_rmse_mm(
    theta_deg: np.ndarray,
    lengths_mm: np.ndarray,
    grid_theta_deg: np.ndarray,
    structure: str = DESIGN_STRUCTURE,
) -> float:
    """Predicted RMS error of the fitted lengths at a new state drawn from the grid, mm:
    sqrt(s^2 (1 + mean leverage)), s^2 the residual variance of the least-squares fit to
    the recorded states (theta (N, 4) deg, lengths (N, 4) mm; misfit and noise together)
    and the mean leverage x^T (X^T X)^-1 x over the grid states' design rows
    ``grid_theta_deg`` (G, 4). NaN when the states cannot identify the model with residual
    degrees of freedom left."""
    theta = np.asarray(theta_deg, dtype=float).reshape(-1, 4)
    y = np.asarray(lengths_mm, dtype=float).reshape(-1)
    x = fitting.stacked_design(theta, structure)
    p = x.shape[1]
    if len(y) <= p or np.linalg.matrix_rank(x) < p:
        return math.nan
    beta, *_ = np.linalg.lstsq(x, y, rcond=None)
    resid = y - x @ beta
    s2 = float(resid @ resid) / (len(y) - p)
    minv = np.linalg.inv(x.T @ x)
    xg = fitting.stacked_design(np.asarray(grid_theta_deg, dtype=float).reshape(-1, 4), structure)
    lev = float(np.einsum("ip,pq,iq->i", xg, minv, xg, optimize=True).mean())
    return math.sqrt(s2 * (1.0 + lev))


# ---------------------------------------------------------------------------------------
# A plan's run as successive stages

# What the adaptive plan needs from recorded states: settled summaries -> the states'
# angles (N, 4) deg and observed HSA lengths (N, 4) mm (rows with a bad pose left out).
Observe = Callable[[Sequence[dict[str, Any]]], tuple[np.ndarray, np.ndarray]]


@dataclass
class StageRecord:
    """One stage of a plan's run: its label, grid indices (visiting order), how many of them
    were run (not done before) and, for the adaptive plan, the predicted held-out length
    error after it (mm; NaN when it could not be estimated)."""

    label: str
    indices: list[int]
    run_indices: list[int]  # the stage's states not done before, visiting order
    predicted_rmse_mm: float = math.nan

    @property
    def to_run(self) -> int:
        return len(self.run_indices)


@dataclass
class PlanRun:
    """The stages of one plan's run, one ``SweepPlan`` at a time.

    ``next_stage(done)`` takes every completed state so far (grid index -> hsa.SweepState
    summary: the ``--resume`` pieces' and this run's) and returns the next SweepPlan to
    run (the stage's states not done yet, never empty), or None when the plan is finished.
    ``full`` and ``quick`` have one stage; ``adaptive`` a coarse stage, then batches chosen
    by :func:`d_optimal_sequence` in order of :func:`travel_order` from the previous
    stage's last state, while the predicted held-out length error improves. A stage whose
    states were all done before (resume) is passed over, its stop check included, so a
    resumed adaptive run picks up where the interrupted one was.
    """

    grid: Grid
    name: str
    order: str = "gray"
    observe: Observe | None = None
    adaptive: AdaptiveSettings = field(default_factory=AdaptiveSettings)
    stages: list[StageRecord] = field(default_factory=list)
    stopped_because: str = ""
    _sequence: np.ndarray | None = None
    _finished: bool = False

    def __post_init__(self) -> None:
        check_plan(self.name)
        check_order(self.order)
        if self.name == "adaptive" and self.observe is None:
            raise InputError("adaptive plan: needs an observe function (summaries -> lengths)")
        if self.name == "adaptive":
            m = information_matrix(self.grid.theta_from_index(self.first_indices()))
            if np.linalg.matrix_rank(m) < m.shape[0]:
                raise InputError(
                    "--plan adaptive: this grid's coarse states cannot identify the length "
                    f"model (radices {'x'.join(map(str, self.grid.radices))}); expected at "
                    "least 2 angles per servo"
                )

    # -- what is planned so far ------------------------------------------------------
    @property
    def planned_indices(self) -> list[int]:
        """Grid indices of every stage issued so far, in order."""
        return [i for s in self.stages for i in s.indices]

    @property
    def finished(self) -> bool:
        """No further stage will be issued (full and quick: once their one stage is)."""
        return self._finished

    def as_plan(self) -> SweepPlan:
        """Every stage issued so far as one SweepPlan: the states run, in order, and how
        many of the plan's states were done before (``skipped``)."""
        run = np.array([i for s in self.stages for i in s.run_indices], dtype=np.int64)
        skipped = sum(len(s.indices) - s.to_run for s in self.stages)
        return SweepPlan(
            self.grid,
            self.order,
            run,
            self.grid.theta_from_index(run) if len(run) else np.zeros((0, 4)),
            skipped,
        )

    def first_indices(self) -> np.ndarray:
        """The first stage's grid indices, visiting order (the whole plan unless adaptive)."""
        if self.name == "adaptive":
            return coarse_indices(self.grid, self.adaptive.coarse_levels, self.order)
        return plan_indices(self.grid, self.name, self.order)

    def describe(self) -> dict[str, Any]:
        """Plain data for the recording metadata (``sweep_plan``)."""
        planned = self.planned_indices
        out: dict[str, Any] = {
            "name": self.name,
            "order": self.order,
            "states": len(planned),
            "finished": self._finished,
        }
        if self.name != "full":
            out["indices"] = planned
        if self.name == "adaptive":
            a = self.adaptive
            out["adaptive"] = {
                "coarse_levels": a.coarse_levels,
                "batch_states": a.batch_states,
                "max_states": a.max_states,
                "min_gain": a.min_gain,
                "seed": a.seed,
                "criterion": f"D-optimal, {DESIGN_STRUCTURE} length model",
                "stages": [
                    {
                        "label": s.label,
                        "states": len(s.indices),
                        "predicted_rmse_mm": None
                        if math.isnan(s.predicted_rmse_mm)
                        else s.predicted_rmse_mm,
                    }
                    for s in self.stages
                ],
                "stopped_because": self.stopped_because,
            }
        return out

    # -- stages ----------------------------------------------------------------------
    def next_stage(self, done: Mapping[int, dict[str, Any]]) -> SweepPlan | None:
        while not self._finished:
            indices, label = self._next_indices(done)
            if indices is None:
                self._finished = True
                return None
            plan = sweep_plan_of(self.grid, self.order, indices, done)
            self.stages.append(
                StageRecord(label, [int(i) for i in indices], [int(i) for i in plan.indices])
            )
            if self.name != "adaptive":  # a one-stage plan: nothing more to issue
                self._finished = True
            if plan.n_states:
                return plan
            # every state done before (resume): its stop check now, then the next stage
        return None

    def _next_indices(self, done: Mapping[int, dict[str, Any]]) -> tuple[np.ndarray | None, str]:
        if not self.stages:
            return self.first_indices(), "coarse" if self.name == "adaptive" else self.name
        if self.name != "adaptive":
            return None, ""
        return self._next_batch(done)

    def _next_batch(self, done: Mapping[int, dict[str, Any]]) -> tuple[np.ndarray | None, str]:
        a = self.adaptive
        planned = self.planned_indices
        last = self.stages[-1]
        last.predicted_rmse_mm = self._predicted(done, planned)
        if len(self.stages) >= 2:
            prev = self.stages[-2].predicted_rmse_mm
            now = last.predicted_rmse_mm
            if math.isfinite(prev) and math.isfinite(now) and now > prev * (1.0 - a.min_gain):
                self.stopped_because = (
                    f"predicted held-out length error {now:.3f} mm after {len(planned)} "
                    f"states improved by less than {a.min_gain:.0%} on {prev:.3f} mm"
                )
                return None, ""
        if len(planned) >= self.grid.n_states:
            self.stopped_because = f"every state of the grid is planned ({len(planned)})"
            return None, ""
        if len(planned) >= a.max_states:
            self.stopped_because = f"reached the plan's maximum of {len(planned)} states"
            return None, ""
        if self._sequence is None:
            coarse = self.stages[0].indices
            self._sequence = d_optimal_sequence(
                self.grid, coarse, a.max_states - len(coarse), seed=a.seed
            )
        n_batches = len(self.stages) - 1
        batch = self._sequence[n_batches * a.batch_states : (n_batches + 1) * a.batch_states]
        if len(batch) == 0:
            self.stopped_because = "no grid state left to add"
            return None, ""
        start = self.grid.theta_from_index(last.indices[-1])[0]
        batch = batch[travel_order(self.grid.theta_from_index(batch), start)]
        return batch, f"batch {n_batches + 1}"

    def _predicted(self, done: Mapping[int, dict[str, Any]], planned: Sequence[int]) -> float:
        assert self.observe is not None
        got = [done[i] for i in planned if i in done and done[i].get("status") == "settled"]
        if not got:
            return math.nan
        theta, lengths = self.observe(got)
        every = self.grid.theta_from_index(np.arange(self.grid.n_states))
        return predicted_holdout_rmse_mm(theta, lengths, every)


def recorded_plan(metadata: Mapping[str, Any]) -> str:
    """The plan a sweep recording was made with, from its metadata (``sweep_plan``);
    "full" for recordings made before plans existed (or with unreadable plan data)."""
    raw = metadata.get("sweep_plan")
    try:
        name = json.loads(raw)["name"] if isinstance(raw, str) else None
    except (ValueError, KeyError, TypeError):
        name = None
    return name if name in PLANS else "full"


def observe_with_rig(rig: Any) -> Observe:
    """An Observe for ``rig`` (d_mm and the mocap offsets): the summaries' mean base and
    platform poses -> observed HSA lengths (corner to corner), as hsa fit computes them."""
    from hsa_cli import kinematics

    def pose(s: dict[str, Any], body: str) -> tuple[np.ndarray, np.ndarray]:
        d = s.get(body) or {}
        p = d.get("position_m") if isinstance(d, dict) else None
        q = d.get("quat_xyzw") if isinstance(d, dict) else None
        if not (isinstance(p, list) and len(p) == 3 and isinstance(q, list) and len(q) == 4):
            return np.full(3, np.nan), np.full(4, np.nan)
        return (
            np.array([np.nan if v is None else float(v) for v in p]),
            np.array([np.nan if v is None else float(v) for v in q]),
        )

    def observe(summaries: Sequence[dict[str, Any]]) -> tuple[np.ndarray, np.ndarray]:
        rows = [(s["theta_deg"], pose(s, "base"), pose(s, "platform")) for s in summaries]
        rows = [
            r
            for r in rows
            if all(np.all(np.isfinite(a)) for a in (*r[1], *r[2])) and len(r[0]) == 4
        ]
        if not rows:
            return np.zeros((0, 4)), np.zeros((0, 4))
        theta = np.array([r[0] for r in rows], dtype=float)
        bp = np.array([r[1][0] for r in rows]) * 1000.0
        bq = np.array([r[1][1] for r in rows])
        pp = np.array([r[2][0] for r in rows]) * 1000.0
        pq = np.array([r[2][1] for r in rows])
        rot, pos = kinematics.relative_pose(bp, bq, pp, pq, rig.base_offset, rig.platform_offset)
        obs = kinematics.observed_from_relative(rot, pos, rig.d_mm)
        return theta, np.asarray(obs.lengths_mm, dtype=float)

    return observe


# ---------------------------------------------------------------------------------------
# Dry-run predictions per plan


def plan_prediction(
    grid: Grid,
    name: str,
    order: str,
    durations: Callable[[SweepPlan], tuple[float, float]],
    completed: Mapping[int, Any] | Sequence[int] = (),
    length_sd_mm: float = ASSUMED_LENGTH_SD_MM,
    adaptive: AdaptiveSettings | None = None,
) -> dict[str, Any]:
    """What ``--dry-run`` shows for one plan: states (all, and to run after ``completed``),
    rig time bounds (``durations(plan)`` -> (min, max) s of the states to run), servo travel
    and the predicted standard error of each coefficient of a fit to the plan's states.
    For ``adaptive`` both ends: the coarse stage alone and the plan grown to max_states
    (the states in between depend on the data)."""
    a = adaptive or AdaptiveSettings()
    first = (
        coarse_indices(grid, a.coarse_levels, order)
        if name == "adaptive"
        else plan_indices(grid, name, order)
    )
    variants = [("states", first)]
    if name == "adaptive":
        extra = d_optimal_sequence(grid, first, a.max_states - len(first), seed=a.seed)
        variants.append(("max", batches_in_order(grid, first, extra, a.batch_states)))
    out: dict[str, Any] = {"plan": name}
    for key, idx in variants:
        plan = sweep_plan_of(grid, order, idx, completed)
        lo, hi = durations(plan)
        se = coefficient_se(grid.theta_from_index(idx), length_sd_mm)
        out[key] = {
            "states": len(idx),
            "to_run": plan.n_states,
            "rig_time_s": {"min": lo, "max": hi},
            "travel_total_deg": float(plan.travel_deg().sum()),
            "coefficient_se": {
                c: (None if math.isnan(v) else float(v))
                for c, v in zip(COEFFICIENTS, se, strict=True)
            },
            "d_criterion": d_criterion(grid.theta_from_index(idx)),
        }
    out["length_sd_mm"] = length_sd_mm
    return out
