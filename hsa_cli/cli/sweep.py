"""`hsa sweep`: drive every state of the servo-angle grid, wait for each to settle, record.

Thin: parse the options, build the plan (hsa_cli.sweep_plans: full, quick, adaptive) and
the settle criterion (hsa_cli.sweep), open the rig back-ends (hsa_cli.backends) and the
recording writer, run the plan's stages on it with a progress bar (hsa_cli.sweep_run:
one SweepRunner per stage, the metadata), print what happened. ``--dry-run`` prints the
plan, its servo travel and expected duration, and every plan's rig time and predicted fit
uncertainty side by side; it opens nothing.
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
from pathlib import Path
from typing import Annotated, Any

import numpy as np
import typer
from rich import box
from rich.table import Table

from hsa_cli.backends import open_rig
from hsa_cli.cli.common import (
    ConfigOpt,
    ForceOpt,
    JsonOpt,
    LiveAtOpt,
    LiveOpt,
    MocapOpt,
    PortOpt,
    QuietOpt,
    RigFlagOpt,
    SimConfigOpt,
    SimSeedOpt,
    TfOpt,
    VerboseOpt,
    console,
    err_console,
    live_address,
    print_json,
)
from hsa_cli.cli.progress import RunProgress, check_quiet_verbose, hms, progress_for
from hsa_cli.cli.stopping import (
    StopRequests,
    exit_for,
    is_write_error,
    signal_name,
    with_context,
)
from hsa_cli.errors import HsaError, InputError
from hsa_cli.files import check_new_output
from hsa_cli.model import load_rig
from hsa_cli.sweep import (
    LOG_FRAMES,
    NOMINAL_FULL_SPEED_RPM,
    ORDERS,
    SETTLE_METHODS,
    RunnerSettings,
    SettleSettings,
    SweepPlan,
    SweepProgress,
    SweepResult,
    check_grid_safe,
    dwell_settings,
    grid_from_range,
    order_indices,
    resume_set,
    travel_deg,
)
from hsa_cli.sweep_plans import (
    COEFFICIENTS,
    DEFAULT_PLAN,
    PLANS,
    PlanRun,
    check_plan,
    observe_with_rig,
    plan_prediction,
    recorded_plan,
    sweep_plan_of,
)
from hsa_cli.sweep_run import RigBodies, final_plan_metadata, run_stages, sweep_metadata

MAX_BAD_ROWS = 20


_hms = hms


def _theta_text(theta: Any) -> str:
    return "(" + ", ".join(f"{x:g}" for x in theta) + ")"


def settle_from_options(
    dwell: str | None,
    settle_window: float | None,
    record_window: float | None,
    max_dwell: float | None,
    position_rate: float | None,
    rotation_rate: float | None,
) -> SettleSettings:
    """Defaults, then ``--dwell MIN:MAX``, then the individual options (which win)."""
    settle = SettleSettings()
    if dwell is not None:
        settle = dwell_settings(dwell, settle)
    changes: dict[str, Any] = {
        k: v
        for k, v in (
            ("window_s", settle_window),
            ("record_window_s", record_window),
            ("max_dwell_s", max_dwell),
            ("position_rate_mm_s", position_rate),
            ("rotation_rate_deg_s", rotation_rate),
        )
        if v is not None
    }
    return dataclasses.replace(settle, **changes) if changes else settle


def plan_report(plan: SweepPlan, speed_rpm: float | None, settle: SettleSettings) -> dict[str, Any]:
    """What --dry-run prints (and --json returns): the plan, travel, expected duration."""
    grid = plan.grid
    lo, hi = plan.duration_bounds_s(speed_rpm, settle)
    other = "lex" if plan.order == "gray" else "gray"
    other_travel = (
        travel_deg(grid.theta_from_index(order_indices(grid, other)))
        if grid.n_states > 1
        else np.zeros(4)
    )
    travel = plan.travel_deg()
    return {
        "grid_values_deg": {n: v.tolist() for n, v in zip("ABCD", grid.values_deg, strict=True)},
        "grid_states": grid.n_states,
        "order": plan.order,
        "states": plan.n_states,
        "skipped_completed": plan.skipped,
        "travel_deg": {n: float(t) for n, t in zip("ABCD", travel, strict=True)},
        "travel_total_deg": float(travel.sum()),
        f"travel_total_deg_{other}_full_grid": float(other_travel.sum()),
        "speed_rpm": speed_rpm,
        "planning_speed_rpm": NOMINAL_FULL_SPEED_RPM if speed_rpm is None else speed_rpm,
        "expected_duration_s": {"min": lo, "max": hi},
        "settle": dataclasses.asdict(settle),
        "first_states": [
            {"index": int(i), "theta_deg": t.tolist()}
            for i, t in zip(plan.indices[:5], plan.theta_deg[:5], strict=True)
        ],
    }


def plans_report(
    grid: Any,
    order: str,
    completed: dict[int, Any],
    speed_rpm: float | None,
    settle: SettleSettings,
) -> dict[str, Any]:
    """Every plan side by side (--dry-run): states, rig time, travel and the predicted
    standard error of each coefficient of the default length model (sweep_plans)."""
    return {
        name: plan_prediction(
            grid, name, order, lambda p: p.duration_bounds_s(speed_rpm, settle), completed
        )
        for name in PLANS
    }


def _print_plans(plans: dict[str, Any], chosen: str) -> None:
    sd = next(iter(plans.values()))["length_sd_mm"]
    rows = [
        (name, key, rep[key])
        for name, rep in plans.items()
        for key in ("states", "max")
        if key in rep
    ]
    resumed = any(v["to_run"] != v["states"] for _, _, v in rows)
    t = Table(
        title="plans side by side (predicted standard errors of the fitted coefficients "
        f"for {sd:g} mm of per-state length scatter: they scale with it)",
        title_justify="left",
        box=box.SIMPLE_HEAD,
        pad_edge=False,
    )
    t.add_column("plan", no_wrap=True)
    t.add_column("states", justify="right")
    if resumed:
        t.add_column("to run", justify="right")
    t.add_column("rig minutes", justify="right")
    t.add_column("travel deg", justify="right")
    t.add_column("se g_s, g_a, g_d\num/deg", justify="right", no_wrap=True)
    t.add_column("se b_i\num", justify="right", no_wrap=True)
    for name, key, v in rows:
        label = {"states": name, "max": f"{name} max"}[key]
        se = v["coefficient_se"]

        def um(c: str, se: dict[str, Any] = se) -> str:
            return "-" if se[c] is None else f"{1000 * se[c]:.3f}"

        t.add_row(
            label + (" *" if name == chosen and key == "states" else ""),
            str(v["states"]),
            *([str(v["to_run"])] if resumed else []),
            f"{v['rig_time_s']['min'] / 60:.1f}..{v['rig_time_s']['max'] / 60:.0f}",
            f"{v['travel_total_deg']:,.0f}",
            " ".join(um(c) for c in COEFFICIENTS[:3]),
            f"{1000 * se['b_A']:.1f}" if se["b_A"] is not None else "-",
        )
    console.print(t)
    console.print(
        "* = --plan. adaptive: its first, coarse stage; then D-optimal batches while the "
        "predicted held-out length error improves, up to adaptive max (docs/sweep-plans.md). "
        "Rig minutes: every state settling at once .. timing out. b_i: each HSA's rest "
        "length (all four alike).",
        soft_wrap=True,
        highlight=False,
    )


def _print_plan(rep: dict[str, Any]) -> None:
    t = Table(title="hsa sweep plan (dry run: nothing moves)", show_header=False)
    t.add_column("what", style="bold")
    t.add_column("value")
    vals = rep["grid_values_deg"]
    if all(v == vals["A"] for v in vals.values()):
        a = vals["A"]
        step = f" step {a[1] - a[0]:g}" if len(a) > 1 else ""
        t.add_row(
            "grid",
            f"{a[0]:g}..{a[-1]:g} deg{step} on each servo ({len(a)}^4 = "
            f"{rep['grid_states']} states)",
        )
    else:
        for n, v in vals.items():
            t.add_row(f"grid {n}", ", ".join(f"{x:g}" for x in v) + " deg")
    if "plan" in rep:
        more = (
            " (its first, coarse stage below; batches follow)" if rep["plan"] == "adaptive" else ""
        )
        t.add_row("plan", rep["plan"] + more)
    t.add_row("order", rep["order"])
    t.add_row(
        "states to run",
        f"{rep['states']}"
        + (
            f" ({rep['skipped_completed']} already completed, skipped)"
            if rep["skipped_completed"]
            else ""
        ),
    )
    tr = rep["travel_deg"]
    t.add_row(
        "servo travel",
        f"{rep['travel_total_deg']:,.0f} deg  (A {tr['A']:,.0f}, B "
        f"{tr['B']:,.0f}, C {tr['C']:,.0f}, D {tr['D']:,.0f})",
    )
    other = [k for k in rep if k.startswith("travel_total_deg_")][0]
    t.add_row(f"travel in {other.split('_')[3]} order", f"{rep[other]:,.0f} deg (full grid)")
    sp = rep["speed_rpm"]
    t.add_row(
        "speed",
        f"{sp:g} rpm"
        if sp is not None
        else f"full speed (planned at {rep['planning_speed_rpm']:g} rpm, HS-785HB nominal)",
    )
    s = rep["settle"]
    wait = (
        f"drift < {s['position_rate_mm_s']:g} mm/s and "
        f"{s['rotation_rate_deg_s']:g} deg/s over {s['window_s']:g} s; record "
        f"{s['record_window_s']:g} s; max dwell {s['max_dwell_s']:g} s"
    )
    t.add_row(
        "settle",
        "model: the settled pose estimated from the creep decay (docs/sweep.md); "
        f"where it does not fit, wait: {wait}"
        if s.get("method", "wait") == "model"
        else f"wait: {wait}",
    )
    d = rep["expected_duration_s"]
    t.add_row(
        "expected duration",
        f"{_hms(d['min'])} (every state settles at once) .. "
        f"{_hms(d['max'])} (every state times out); retries not included",
    )
    for st in rep["first_states"][:3]:
        t.add_row(f"state #{st['index']}", _theta_text(st["theta_deg"]) + " deg")
    console.print(t)


class SweepBar(SweepProgress):
    """The runner's hooks drawn as a RunProgress (hsa_cli.cli.progress): states done,
    elapsed, ETA and the counts; with -v one line per state and per retry. Remembers the
    state in flight for the messages after the run. A plan of several stages (adaptive)
    runs one runner per stage: the bar counts the states itself and ``add_stage`` grows
    its total."""

    def __init__(self, plan: SweepPlan, progress: RunProgress) -> None:
        self.plan = plan
        self.progress = progress
        self.total = plan.n_states
        self.n_done = 0
        self.counts = {"settled": 0, "timeout": 0, "bad": 0, "retried": 0}
        self.current: tuple[int, int, np.ndarray, int] | None = None

    def add_stage(self, stage: SweepPlan) -> None:
        """A further stage's states join the run (the first stage is the bar's plan)."""
        self.total += stage.n_states
        self.progress.update(total=self.total)

    def _status(self) -> str:
        c = self.counts
        return (
            f"settled {c['settled']}  retried {c['retried']}  timeout {c['timeout']}  "
            f"bad {c['bad']}"
        )

    def state_started(self, k: int, index: int, theta_deg: np.ndarray, attempt: int) -> None:
        self.current = (k, index, theta_deg, attempt)
        if attempt > 1:
            self.progress.detail(
                f"state {self.n_done + 1}/{self.total} #{index} "
                f"{_theta_text(theta_deg)} deg: attempt {attempt}"
            )
        self.progress.update(status=self._status())

    def state_done(self, k: int, summary: dict[str, Any]) -> None:
        self.n_done += 1
        self.counts[summary["status"]] += 1
        self.counts["retried"] += summary["attempts"] > 1
        if self.progress.verbose:
            tries = f", {summary['attempts']} attempts" if summary["attempts"] > 1 else ""
            why = f": {summary['reason']}" if summary["status"] != "settled" else ""
            t0, t1 = summary.get("t_start_s"), summary.get("t_end_s")
            took = f" in {t1 - t0:.1f} s" if t0 is not None and t1 is not None else ""
            self.progress.detail(
                f"state {self.n_done}/{self.total} #{summary['index']} "
                f"{_theta_text(summary['theta_deg'])} deg: "
                f"{summary['status']}{took}{tries}{why}"
            )
        self.progress.update(done=self.n_done, status=self._status())


def result_report(result: SweepResult, plan: SweepPlan, out: Path) -> dict[str, Any]:
    """What happened, as plain data (the final table, or --json)."""
    travel = (
        travel_deg(np.array([s["theta_deg"] for s in result.summaries]))
        if len(result.summaries) > 1
        else np.zeros(4)
    )
    not_good = [
        {
            "index": s["index"],
            "theta_deg": s["theta_deg"],
            "status": s["status"],
            "attempts": s["attempts"],
            "reason": s["reason"],
        }
        for s in result.summaries
        if s["status"] != "settled"
    ]
    return {
        "out": str(out),
        "planned": plan.n_states,
        "skipped_completed": plan.skipped,
        "done": len(result.summaries),
        "settled": result.count("settled"),
        "retried": result.retried,
        "timeout": result.count("timeout"),
        "bad": result.count("bad"),
        "complete": result.complete,
        "interrupted": result.interrupted,
        "error": str(result.error) if result.error is not None else None,
        "stopped_at": result.stopped_at,
        "servos_stopped": result.servos_stopped,
        "timing_s": result.timing(),
        "travel_total_deg": float(travel.sum()),
        "not_settled": not_good,
    }


def plan_text(plan: dict[str, Any]) -> str:
    """One line on the plan that ran (sweep_plans.PlanRun.describe())."""
    text = f"{plan['name']}, {plan['states']} states"
    ad = plan.get("adaptive")
    if ad:
        stages = ad["stages"]
        text += f" (coarse {stages[0]['states']}" if stages else " ("
        if len(stages) > 1:
            text += f" + {len(stages) - 1} batch{'es' if len(stages) > 2 else ''}"
        text += ")"
        if ad.get("stopped_because"):
            text += f"; stopped: {ad['stopped_because']}"
    return text


def _print_result(rep: dict[str, Any]) -> None:
    t = Table(title=f"hsa sweep: {rep['out']}", show_header=False)
    t.add_column("what", style="bold")
    t.add_column("value", justify="right")
    t.add_row(
        "states planned",
        str(rep["planned"])
        + (f" (+{rep['skipped_completed']} done before)" if rep["skipped_completed"] else ""),
    )
    if "plan" in rep:
        t.add_row("plan", plan_text(rep["plan"]))
    t.add_row("states done", str(rep["done"]))
    t.add_row("settled", f"[green]{rep['settled']}[/]")
    t.add_row("retried (any outcome)", str(rep["retried"]))
    t.add_row("timed out", f"[yellow]{rep['timeout']}[/]" if rep["timeout"] else "0")
    t.add_row("bad", f"[red]{rep['bad']}[/]" if rep["bad"] else "0")
    tm = rep["timing_s"]
    t.add_row("elapsed (rig clock)", _hms(tm.get("elapsed_s", math.nan)))
    if "settle_mean_s" in tm:
        t.add_row(
            "settle time after motion, mean / max",
            f"{tm['settle_mean_s']:.2f} / {tm['settle_max_s']:.2f} s",
        )
    if "state_mean_s" in tm:
        t.add_row(
            "time per state, mean / max", f"{tm['state_mean_s']:.2f} / {tm['state_max_s']:.2f} s"
        )
    t.add_row("servo travel", f"{rep['travel_total_deg']:,.0f} deg")
    console.print(t)
    if rep["not_settled"]:
        b = Table(title="states not settled (fit ignores them)")
        for col in ("index", "theta deg", "status", "tries", "reason"):
            b.add_column(col)
        for s in rep["not_settled"][:MAX_BAD_ROWS]:
            b.add_row(
                str(s["index"]),
                _theta_text(s["theta_deg"]),
                s["status"],
                str(s["attempts"]),
                s["reason"],
            )
        if len(rep["not_settled"]) > MAX_BAD_ROWS:
            b.add_row(
                "...",
                "",
                "",
                "",
                f"{len(rep['not_settled']) - MAX_BAD_ROWS} more (hsa info shows all)",
            )
        console.print(b)


def readable_states(path: Path) -> int | None:
    """How many sweep states a (possibly cut-off) recording gives back; None if unreadable."""
    from hsa_cli.recording import read_recording

    try:
        return len(read_recording(path).sweep_states)
    except (HsaError, OSError):
        return None


def resumed_sim_clock(
    port: str | None, mocap: str | None, rig_flag: str | None, resume_end_s: float | None
) -> Any:
    """The simulated rig's fast clock for a ``--resume`` run: it starts after the pieces'
    last message, as the wall clock would, so the pieces of a sweep never overlap in time
    (a merged file shows them one after the other, and creep decays read each piece's own
    frames). None otherwise (open_rig's default clock)."""
    if resume_end_s is None or not (rig_flag == "sim" or (port == "sim" and mocap == "sim")):
        return None
    from hsa_cli.clock import FastClock

    return FastClock(start_s=math.floor(resume_end_s) + 1.0)


def run_sweep(
    handle: Any,
    plan: SweepPlan,
    rig: Any,
    settle: SettleSettings,
    settings: RunnerSettings,
    out: Path,
    resume: list[Path],
    seed: int | None,
    show_progress: bool = True,
    tf: bool = True,
    *,
    verbose: bool = False,
    force: bool = False,
    stop: StopRequests | None = None,
    bar: SweepBar | None = None,
    plan_run: PlanRun | None = None,
    done: dict[int, dict[str, Any]] | None = None,
    live: Any = None,
) -> SweepResult:
    """Run ``plan`` on an opened rig ``handle`` (servos, mocap, sim, clock) into ``out``: the
    writer (metadata from :func:`hsa_cli.sweep_run.sweep_metadata`) around
    :func:`hsa_cli.sweep_run.run_stages`.

    ``plan_run``: the plan's stages (hsa_cli.sweep_plans), ``plan`` being its first; each
    further stage (adaptive) is asked for with every state completed so far (``done``:
    the --resume pieces', then this run's) and run by a new SweepRunner on the same writer,
    its steps numbered on (``step_offset``). The result holds every stage's summaries.
    ``stop``: the command's signal handlers; the first Ctrl-C/SIGTERM/SIGHUP then stops
    the runner at its next safe point (a second, or one during a blocking move, at once);
    signals while the file is being finished wait for it. Always: the servos are stopped
    (rig.on_interrupt) and the file finished before this returns; a failed write or
    finish is ``result.error``. A run that recorded no state leaves no file."""
    from hsa_cli.recording import RecordingWriter
    from hsa_cli.recording.layouts import META_NAME
    from hsa_cli.sweep_recording import state_summary

    servos, mocap, clock = handle.servos, handle.mocap, handle.clock
    if servos is None or mocap is None:
        raise InputError(
            "hsa sweep needs both servos and motion capture: expected --rig sim "
            "or --port PORT --mocap URL"
        )
    metadata = sweep_metadata(plan, settle, settings, [str(p) for p in resume], plan_run)
    if bar is None:
        bar = SweepBar(
            plan,
            progress_for(
                "sweep", plan.n_states, unit="states", quiet=not show_progress, verbose=verbose
            ),
        )
    writer = None
    closed = False
    result: SweepResult | None = None
    try:
        writer = RecordingWriter(
            out,
            rig=rig,
            metadata=metadata,
            simulated=bool(handle.simulated),
            seed=seed if seed is not None else handle.seed,
            speed_rpm=settings.speed_rpm,
            clock=clock,
            tf=tf,
            force=force,
            live=live,  # the live view (hsa_cli.live.LiveServer) gets every message too
        )
        with bar.progress:
            result = run_stages(
                plan,
                servos=servos,
                mocap=mocap,
                writer=writer,
                clock=clock,
                summarize=state_summary,
                rig=RigBodies(rig.base_body, rig.platform_body, rig.on_interrupt),
                settle=settle,
                settings=settings,
                progress=bar,
                plan_run=plan_run,
                done=done,
                stop=stop,
            )
        final = final_plan_metadata(plan_run)
        if final is not None:
            writer.add_metadata(META_NAME, final)
        closed = True
        try:
            writer.close()
        except (HsaError, OSError) as exc:
            if result is not None and result.error is None:
                result.error = exc
    finally:
        if writer is not None and not closed:  # interrupted at once: still finish it
            with contextlib.suppress(HsaError, OSError):
                writer.close()
        # (a stop signal from here on waits too: the rig is closed, the command reports
        # and then exits with the signal's code)
        handle.close()
        if writer is not None and (
            result is None or (not result.summaries and not result.complete)
        ):
            # Stopped before any state was done (e.g. the preflight check): the file holds
            # nothing worth keeping, and leaving it would block the same command next time
            # (and give --resume an empty piece).
            out.unlink(missing_ok=True)
    assert result is not None
    return result


def register(app: typer.Typer) -> None:
    @app.command("sweep")
    def sweep_cmd(
        out: Annotated[
            Path | None,
            typer.Option(
                "--out",
                "-o",
                help="Output recording (.mcap). Written as the sweep runs, flushed "
                "after every state (on the simulated fast clock: every 0.5 s), so an "
                "interrupted sweep keeps its completed states.",
                show_default=False,
            ),
        ] = None,
        rig_flag: RigFlagOpt = None,
        port: PortOpt = None,
        mocap: MocapOpt = None,
        config: ConfigOpt = None,
        min_deg: Annotated[
            float, typer.Option("--min", help="Lowest servo angle of the grid, deg (every servo).")
        ] = 0.0,
        max_deg: Annotated[
            float,
            typer.Option("--max", help="Highest servo angle of the grid, deg (never exceeded)."),
        ] = 180.0,
        step_deg: Annotated[
            float,
            typer.Option(
                "--step", help="Grid step, deg (0..180 in 30 = 7 angles: 7^4 = 2401 states)."
            ),
        ] = 30.0,
        plan_name: Annotated[
            str,
            typer.Option(
                "--plan",
                metavar="|".join(PLANS),
                help="Which grid states: 'full' (every one: 7^4 = 2401 by default), "
                "'quick' (4 angles per servo, 0/60/120/180 by default: 256 states, Gray "
                "order) or 'adaptive' (0/90/180 first, then D-optimal batches for the "
                "length fit while its predicted held-out error improves). --dry-run "
                "compares them.",
            ),
        ] = DEFAULT_PLAN,
        order: Annotated[
            str,
            typer.Option(
                "--order",
                metavar="|".join(ORDERS),
                help="Visiting order: 'gray' (each move turns one servo one step: least "
                "travel) or 'lex'.",
            ),
        ] = "gray",
        speed_rpm: Annotated[
            float | None,
            typer.Option(
                "--speed-rpm",
                help="Servo speed, rpm of the shaft (default: full speed).",
                show_default=False,
            ),
        ] = None,
        dwell: Annotated[
            str | None,
            typer.Option(
                "--dwell",
                metavar="MIN:MAX",
                help="Dwell per state after motion stops, s: MIN "
                "is split evenly into the settle window and the record window, MAX is the "
                "max dwell (default "
                f"{SettleSettings().min_dwell_s:g}:{SettleSettings().max_dwell_s:g}).",
                show_default=False,
            ),
        ] = None,
        settle_method: Annotated[
            str,
            typer.Option(
                "--settle",
                metavar="|".join(SETTLE_METHODS),
                help="How a state is settled: 'model' (estimate the settled pose from "
                "the early creep decay, falling back to waiting when it does not fit) or "
                "'wait' (wait until the drift is below the thresholds).",
            ),
        ] = SettleSettings().method,
        settle_window: Annotated[
            float | None,
            typer.Option(
                "--settle-window",
                help="Window the platform must be still across, s (default 0.5).",
                show_default=False,
            ),
        ] = None,
        record_window: Annotated[
            float | None,
            typer.Option(
                "--record-window",
                help="Samples recorded per settled state, s (default "
                f"{SettleSettings().record_window_s:g}).",
                show_default=False,
            ),
        ] = None,
        max_dwell: Annotated[
            float | None,
            typer.Option(
                "--max-dwell",
                help="Give up settling after this long, s (default 10).",
                show_default=False,
            ),
        ] = None,
        position_rate: Annotated[
            float | None,
            typer.Option(
                "--settle-position-rate",
                help="Settled: platform position drift below this, mm/s (default 0.5).",
                show_default=False,
            ),
        ] = None,
        rotation_rate: Annotated[
            float | None,
            typer.Option(
                "--settle-rotation-rate",
                help="Settled: platform rotation drift below this, deg/s (default 0.5).",
                show_default=False,
            ),
        ] = None,
        retries: Annotated[
            int,
            typer.Option(
                "--retries", help="Extra attempts for a faulty state before it is marked bad."
            ),
        ] = 2,
        dry_run: Annotated[
            bool,
            typer.Option(
                "--dry-run",
                help="Print the plan, servo travel and expected duration; move nothing.",
            ),
        ] = False,
        resume: Annotated[
            list[Path] | None,
            typer.Option(
                "--resume",
                metavar="REC.mcap",
                help="Earlier (possibly interrupted) "
                "recording(s) of this sweep: their completed states are skipped; the rest go to "
                "--out, a new file. "
                "Repeatable.",
                show_default=False,
            ),
        ] = None,
        redo_bad: Annotated[
            bool,
            typer.Option(
                "--redo-bad",
                help="With --resume: run again the states that ended bad or "
                "timed out (default: only states with no summary are run).",
            ),
        ] = False,
        log_frames: Annotated[
            str,
            typer.Option(
                "--log-frames",
                metavar="|".join(LOG_FRAMES),
                help="Mocap frames written: 'all' (every frame received, moves and settling "
                "included), 'window' (only each state's record window, the samples its "
                "summary and hsa fit --raw use: about a quarter of the frames) or 'none' "
                "(only the per-state summaries hsa fit uses, and servo state: about 1 MB for "
                "2401 states).",
            ),
        ] = "all",
        servo_hz: Annotated[
            float,
            typer.Option(
                "--servo-hz",
                help="How often the servo positions are polled and logged while "
                "the servos move, Hz (each state's start and end are logged as well).",
            ),
        ] = RunnerSettings().servo_state_hz,
        tf: TfOpt = True,
        live_flag: LiveOpt = False,
        live_at: LiveAtOpt = None,
        force: ForceOpt = False,
        quiet: QuietOpt = False,
        verbose: VerboseOpt = False,
        seed: SimSeedOpt = None,
        sim_config: SimConfigOpt = None,
        json_out: JsonOpt = False,
    ) -> None:
        """Sweep the servo-angle grid, recording motion capture and per-state summaries.

        Each state is held until its settled pose is known: estimated from the platform's
        creep decay (--settle model, the default) or waited for (--settle wait, and where
        the decay does not fit). That pose and the plain mean of its record window go into
        an hsa.SweepState summary, and the frames into the MCAP file (--log-frames).
        --plan quick or adaptive visits fewer states; --dry-run compares the plans.
        """
        check_quiet_verbose(quiet, verbose)
        check_plan(plan_name)
        rig = load_rig(config)
        grid = grid_from_range(min_deg, max_deg, step_deg)
        check_grid_safe(grid, rig)
        settle = settle_from_options(
            dwell, settle_window, record_window, max_dwell, position_rate, rotation_rate
        )
        settle = dataclasses.replace(settle, method=settle_method)
        settings = RunnerSettings(
            speed_rpm=speed_rpm, retries=retries, log_frames=log_frames, servo_state_hz=servo_hz
        )
        resume = list(resume or [])
        completed: dict[int, dict[str, Any]] = {}
        resume_end_s: float | None = None  # where the --resume pieces' recording ended
        if resume:
            from hsa_cli.sweep_recording import read_resume_pieces

            labels = [str(p) for p in resume]
            read = read_resume_pieces(resume)
            pieces = resume_set(read, grid, redo_bad=redo_bad)
            for piece in read:
                theirs = recorded_plan(piece.metadata)
                if theirs != plan_name and piece.label in pieces.used:
                    err_console.print(
                        f"notice: --resume {piece.label} was recorded with --plan {theirs}; "
                        f"this run does the {plan_name} plan's states not done yet",
                        soft_wrap=True,
                        highlight=False,
                    )
            for label in pieces.empty:
                err_console.print(
                    f"notice: --resume {label}: no completed state in it (the "
                    "sweep stopped before its first state); nothing to resume "
                    "from it, ignored: leave it out of hsa fit",
                    soft_wrap=True,
                    highlight=False,
                )
            resume = [p for p, label in zip(resume, labels, strict=True) if label in pieces.used]
            completed = pieces.done
            resume_end_s = pieces.end_s
        plan_run = PlanRun(
            grid,
            plan_name,
            order,
            observe=observe_with_rig(rig) if plan_name == "adaptive" else None,
        )

        if dry_run:
            first = sweep_plan_of(grid, plan_run.order, plan_run.first_indices(), completed)
            rep = {"plan": plan_name} | plan_report(first, speed_rpm, settle)
            plans = plans_report(grid, plan_run.order, completed, speed_rpm, settle)
            if json_out:
                print_json({"dry_run": True, "plan": rep, "plans": plans})
            else:
                _print_plan(rep)
                _print_plans(plans, plan_name)
            return

        if out is None:
            raise InputError("--out: missing, expected the output recording path (.mcap)")
        if any(out.resolve() == p.resolve() for p in resume):
            raise InputError(
                f"--out {out}: is also a --resume recording; expected a new file "
                "(fit reads the recordings together)"
            )
        check_new_output(out, force=force, label="--out")
        plan = plan_run.next_stage(completed)
        if plan is None:
            err_console.print(
                f"nothing to do: every state of the {plan_name} plan is already "
                "completed in the --resume recording(s)"
                + (f" ({plan_run.stopped_because})" if plan_run.stopped_because else ""),
                soft_wrap=True,
                highlight=False,
            )
            return

        bar = SweepBar(
            plan,
            progress_for(
                "sweep",
                plan.n_states,
                unit="states",
                quiet=quiet,
                verbose=verbose,
                json_out=json_out,
            ),
        )
        if not quiet and not json_out:  # up front: what the run will take (--json: in it)
            lo, hi = plan.duration_bounds_s(speed_rpm, settle)
            first_what = (
                "the coarse stage: more follow while the fit improves, "
                if plan_name == "adaptive"
                else ""
            )
            err_console.print(
                ("sweep plan" if plan_name == "full" else f"sweep plan {plan_name}")
                + f": {plan.n_states} states ({first_what}"
                f"{plan.order} order"
                + (f", {plan.skipped} done before" if plan.skipped else "")
                + f"), expected {_hms(lo)} .. {_hms(hi)} of rig time (every "
                "state settling at once .. every state timing out)",
                soft_wrap=True,
                highlight=False,
                markup=False,
            )
        from hsa_cli.live import live_view

        address = live_address(live_flag, live_at)
        # the live view before the rig: a taken port is one line before anything moves
        with (
            StopRequests() as stop,
            live_view(
                address,
                up_axis=rig.up_axis,
                quiet=quiet or json_out,
                bodies=(rig.base_body, rig.platform_body),
            ) as server,
        ):
            try:
                # a signal while the rig opens raises at once: nothing is recorded yet
                handle = open_rig(
                    port=port,
                    mocap=mocap,
                    rig_flag=rig_flag,
                    rig=rig,
                    seed=seed,
                    sim_config=sim_config,
                    clock=resumed_sim_clock(port, mocap, rig_flag, resume_end_s),
                )
                result = run_sweep(
                    handle,
                    plan,
                    rig,
                    settle,
                    settings,
                    out,
                    resume,
                    seed,
                    tf=tf,
                    force=force,
                    stop=stop,
                    bar=bar,
                    plan_run=plan_run,
                    done=completed,
                    live=server,
                )
            except KeyboardInterrupt as exc:
                err_console.print(
                    f"interrupted ({signal_name(stop.signum)}) before the first "
                    "state was done; nothing was recorded",
                    soft_wrap=True,
                )
                exit_for(exc)
        plan = plan_run.as_plan()  # every stage that was issued
        report = result_report(result, plan, out) | {"plan": plan_run.describe()}
        if server is not None:
            report["live"] = server.summary()
        if json_out:
            print_json(
                {
                    "plan": {"plan": plan_name} | plan_report(plan, speed_rpm, settle),
                    "result": report,
                }
            )
        else:
            _print_result(report)
        if result.error is not None:
            raise with_context(result.error, _stop_context(result, plan, out, rig))
        if result.interrupted:
            how = signal_name(stop.signum)
            if result.summaries:
                flight = ""
                if result.stopped_at is not None:
                    st = result.stopped_at
                    flight = (
                        f" (state {st['step'] + 1}, #{st['index']} at "
                        f"{_theta_text(st['theta_deg'])} deg, was in flight: it runs "
                        "again on resume)"
                    )
                err_console.print(
                    f"interrupted ({how}) after {report['done']} of "
                    f"{report['planned']} states{flight}; every completed state "
                    f"is in {out}. Continue with: hsa sweep ... --resume {out} "
                    "--out NEW.mcap",
                    soft_wrap=True,
                    highlight=False,
                )
            else:
                err_console.print(
                    f"interrupted ({how}) before the first state was done; nothing was recorded",
                    soft_wrap=True,
                )
            exit_for(stop.exception())
        if stop.requested:  # a signal while the finished run's file was being closed
            exit_for(stop.exception())


def _stop_context(result: SweepResult, plan: SweepPlan, out: Path, rig: Any) -> str:
    """Where a sweep that ended on an error stopped, and what its file keeps (one line)."""
    done = len(result.summaries)
    if result.stopped_at is not None:
        st = result.stopped_at
        where = (
            f"sweep stopped at state {st['step'] + 1} of {plan.n_states} (#{st['index']} "
            f"at {_theta_text(st['theta_deg'])} deg)"
        )
    else:
        where = f"sweep stopped after state {done} of {plan.n_states}"
    if result.servos_stopped is False:
        where += (
            f"; stopping the servos failed too ({result.stop_failure}): check them "
            f"(servos.on_interrupt = {rig.on_interrupt})"
        )
    else:
        where += f"; the servos were stopped (servos.on_interrupt = {rig.on_interrupt})"
    if not out.exists():
        return f"{where}; nothing was recorded"
    kept = done
    if is_write_error(result.error):
        got = readable_states(out)
        kept_text = (
            f"{got} of the {done} completed states are readable in {out}"
            if got is not None
            else f"{out} could not be read back"
        )
    else:
        kept_text = f"the {kept} completed states are in {out}"
    redo = result.count("bad") + result.count("timeout")
    hint = f"resume with --resume {out}" + (
        f" --redo-bad (runs the {redo} bad or timed-out states again)" if redo else ""
    )
    return f"{where}; {kept_text}; {hint}"
