"""The servo stop after an early end and its one failure wording (hsa_cli.servo_stop), the
same for the sweep runner, the sweep's stop between plan stages and hsa play."""

from __future__ import annotations

import pytest

from hsa_cli.errors import HardwareError, SerialTimeoutError
from hsa_cli.servo_stop import MAX_FAILURE_CHARS, stop_failure_text, stop_servos
from hsa_cli.sweep import SweepResult
from hsa_cli.sweep_run import stop_after_stage


class Servos:
    def __init__(self, fails: BaseException | None = None) -> None:
        self.fails = fails
        self.stops: list[str] = []

    def stop(self, mode: str) -> None:
        self.stops.append(mode)
        if self.fails is not None:
            raise self.fails


def test_failure_text():
    gone = HardwareError("port /dev/ttyACM0 vanished; reconnect it")
    assert stop_failure_text(gone, None) == "port /dev/ttyACM0 vanished"
    assert stop_failure_text(gone, HardwareError("the first")) == "the same fault"
    # another type, or a Ctrl-C that ended the run, is said as it is
    assert stop_failure_text(gone, SerialTimeoutError("x")) == "port /dev/ttyACM0 vanished"
    assert stop_failure_text(KeyboardInterrupt(), KeyboardInterrupt()) == "KeyboardInterrupt"
    long = stop_failure_text(HardwareError("x" * 500), None)
    assert len(long) == MAX_FAILURE_CHARS and long.endswith("...")


def test_stop_servos_never_raises():
    ok = Servos()
    assert stop_servos(ok, "home") is None and ok.stops == ["home"]
    assert stop_servos(Servos(KeyboardInterrupt()), "hold") == "KeyboardInterrupt"
    cause = HardwareError("link lost")
    assert stop_servos(Servos(HardwareError("again")), "hold", cause) == "the same fault"


@pytest.mark.parametrize(
    ("cause", "want"),
    [(None, "no reply"), (HardwareError("choosing the stage failed"), "the same fault")],
)
def test_the_stop_between_plan_stages_words_it_as_the_runner_does(cause, want):
    """hsa sweep's stop after a failed next stage said the raw text even when the stop
    failed with the error that ended the run; the runner and hsa play say 'the same
    fault' there."""
    result = SweepResult(error=cause)
    stop_after_stage(Servos(HardwareError("no reply; check the cable")), "hold", result)
    assert result.servos_stopped is False and result.stop_failure == want
    result = SweepResult(error=cause)
    stop_after_stage(Servos(), "hold", result)
    assert result.servos_stopped is True and result.stop_failure == ""
