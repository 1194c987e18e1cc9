"""One ``hsa sweep`` run: the plan's stages, one ``SweepRunner`` each, on one writer; what
the command's recording metadata says about it. The command (hsa_cli.cli.sweep) opens the
rig and the writer, draws the progress, prints; this is the rest.

- :func:`sweep_metadata` - the ``hsa`` metadata keys of a sweep recording
  (docs/sweep.md, "What a sweep recording holds").
- :func:`run_stages` - run the first stage, then ask the plan (``hsa_cli.sweep_plans.PlanRun``)
  for each further one (adaptive) with every state completed so far, on the same writer,
  steps numbered on; the rig's creep estimate is carried from the ``--resume`` pieces'
  summaries into the first runner and from each runner to the next.
- :func:`final_plan_metadata` - what the adaptive plan's metadata says once its states are
  known (written after the run as a later record of the same name).

Like hsa_cli.sweep it imports no recording layer, mcap, CLI or simulator
(tests/test_sweep_layers.py): the writer is a ``SweepSink``, the summaries come from an
injected ``StateSummarizer``.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Mapping, Sequence
from typing import Any, Protocol

from hsa_cli.errors import HsaError
from hsa_cli.protocols import Clock, MocapSource, ServoPort, SweepSink
from hsa_cli.servo_stop import stop_servos
from hsa_cli.sweep import (
    RunnerSettings,
    SettleSettings,
    StateSummarizer,
    SweepPlan,
    SweepProgress,
    SweepResult,
    SweepRunner,
    creep_from_states,
)


class StagePlan(Protocol):
    """A plan run in stages (``hsa_cli.sweep_plans.PlanRun``)."""

    name: str

    def next_stage(self, done: Mapping[int, Any]) -> SweepPlan | None: ...

    def describe(self) -> dict[str, Any]: ...

    def as_plan(self) -> SweepPlan: ...


class StageStop(Protocol):
    """A run's stop requests as the stage loop uses them (``hsa_cli.run_stop.StopRequests``):
    whether a signal came, and who decides when it stops the run (``defer_to``)."""

    @property
    def requested(self) -> bool: ...

    def defer_to(self, defer: Callable[[bool], bool] | None) -> None: ...


@dataclasses.dataclass(frozen=True)
class RigBodies:
    """What the runners need of the rig: the mocap body names and the servo stop mode
    (``servos.on_interrupt``: "hold" or "home")."""

    base_body: str
    platform_body: str
    on_interrupt: str


def sweep_metadata(
    plan: SweepPlan,
    settle: SettleSettings,
    settings: RunnerSettings,
    resumed_from: Sequence[str],
    plan_run: StagePlan | None = None,
) -> dict[str, Any]:
    """The sweep's keys of the recording's ``hsa`` metadata: the grid, order, settle
    criterion, retries, frames logged, servo rate, the states of ``plan`` (the first
    stage) and those skipped as done before, the ``--resume`` files used and, for a plan
    in stages, its description."""
    metadata: dict[str, Any] = {
        "sweep_grid": plan.grid.describe(),
        "sweep_order": plan.order,
        "sweep_settle": dataclasses.asdict(settle),
        "sweep_retries": settings.retries,
        "sweep_log_frames": settings.log_frames,
        "sweep_servo_hz": settings.servo_state_hz,
        "sweep_states_planned": plan.n_states,
        "sweep_states_skipped": plan.skipped,
        "resumed_from": list(resumed_from),
    }
    if plan_run is not None:
        metadata["sweep_plan"] = plan_run.describe()
    return metadata


def final_plan_metadata(plan_run: StagePlan | None) -> dict[str, Any] | None:
    """After the run: the adaptive plan's description and state counts, known only now (a
    later metadata record of the same name updates the keys); None for other plans."""
    if plan_run is None or plan_run.name != "adaptive":
        return None
    whole = plan_run.as_plan()
    return {
        "sweep_plan": plan_run.describe(),
        "sweep_states_planned": whole.n_states,
        "sweep_states_skipped": whole.skipped,
    }


def run_stages(
    plan: SweepPlan,
    *,
    servos: ServoPort,
    mocap: MocapSource,
    writer: SweepSink,
    clock: Clock,
    summarize: StateSummarizer,
    rig: RigBodies,
    settle: SettleSettings,
    settings: RunnerSettings,
    progress: SweepProgress,
    plan_run: StagePlan | None = None,
    done: Mapping[int, dict[str, Any]] | None = None,
    stop: StageStop | None = None,
) -> SweepResult:
    """Run ``plan`` and, with ``plan_run``, each further stage it asks for, each by a new
    SweepRunner on ``writer`` (its steps numbered on: ``step_offset``); the result holds
    every stage's summaries. ``done``: the states completed before (the ``--resume``
    pieces'); each stage is asked for with those and this run's, and the first runner
    starts from the creep those pieces' summaries tell.

    ``stop``: the command's signal handlers; during a stage a signal stops its runner at
    the next safe point (a second one, or one during a blocking move, at once), between
    stages it waits. A stage choice that fails or is stopped ends the run like a stop
    (the servos stopped per ``rig.on_interrupt``). Never raises for what a runner
    reports; the caller closes the writer."""
    done_so_far = dict(done or {})
    result: SweepResult | None = None
    stage: SweepPlan | None = plan
    # a resumed sweep starts from what the earlier pieces learnt of the rig's creep
    creep = (
        creep_from_states(done_so_far.values(), settle.model_learn_states) if done_so_far else None
    )
    while stage is not None:
        runner = SweepRunner(
            stage,
            servos=servos,
            mocap=mocap,
            writer=writer,
            clock=clock,
            summarize=summarize,
            base_body=rig.base_body,
            platform_body=rig.platform_body,
            settle=settle,
            settings=settings,
            progress=progress,
            # the servo array's own calibration (hsa play and hsa log use it too)
            pulse_to_theta=servos.degrees_from_pulses,
            on_interrupt=rig.on_interrupt,
            step_offset=0 if result is None else len(result.summaries),
            creep=creep,  # what earlier stages learnt of the rig's creep
        )
        creep = runner.creep
        if stop is not None:
            if stop.requested:  # a signal between two stages: stop at once
                runner.request_stop()
            stop.defer_to(_deferral(runner))
        try:
            part = runner.run()
        finally:
            if stop is not None:  # between stages / finishing: a signal waits
                stop.defer_to(lambda first: True)
        result = part if result is None else _joined(result, part)
        if not part.complete or plan_run is None:
            break
        done_so_far.update({int(s["index"]): s for s in part.summaries})
        try:
            stage = plan_run.next_stage(done_so_far)
        except (KeyboardInterrupt, HsaError, OSError) as exc:
            # choosing the next stage failed or was stopped: end like a stop
            if isinstance(exc, KeyboardInterrupt):
                result.interrupted = True
            else:
                result.error = exc
            stop_after_stage(servos, rig.on_interrupt, result)
            break
        if stage is not None:
            progress.add_stage(stage)
    assert result is not None
    return result


def stop_after_stage(servos: ServoPort, on_interrupt: str, result: SweepResult) -> None:
    """Stop the servos (``on_interrupt``) after a run ended between two stages; never
    raises (the link may be gone): ``result`` says whether it went out."""
    failure = stop_servos(servos, on_interrupt, result.error)
    result.servos_stopped = failure is None
    result.stop_failure = failure or ""


def _deferral(runner: SweepRunner) -> Callable[[bool], bool]:
    """A signal during ``runner``'s run stops it at its next safe point (False: at once)."""
    return lambda first: not runner.request_stop()


def _joined(first: SweepResult, then: SweepResult) -> SweepResult:
    """Two stages' results as one run's: the summaries in order, the later stage's end
    (its stop or error, and where: its steps are numbered on, ``step_offset``)."""
    return dataclasses.replace(
        then,
        summaries=first.summaries + then.summaries,
        planned=first.planned + then.planned,
        t_start_s=first.t_start_s,
    )
