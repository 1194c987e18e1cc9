"""hsa_cli.cli.stopping: a run stops at its safe point on the first signal, at once on a
second, and never while it is already stopping."""

from __future__ import annotations

import signal

import pytest
import typer

from hsa_cli.cli.stopping import (
    FIRST_ONLY,
    StopRequests,
    exit_for,
    interrupt_for,
    with_context,
)
from hsa_cli.errors import HsaError, InputError, SerialTimeoutError
from hsa_cli.shutdown import Terminated


def test_first_signal_waits_for_the_safe_point_then_later_ones_are_ignored():
    with StopRequests() as stop:
        stop.defer_to(FIRST_ONLY)
        signal.raise_signal(signal.SIGTERM)  # recorded, not raised here
        assert stop.requested and stop.signum == signal.SIGTERM
        with pytest.raises(Terminated) as info:
            stop.check()  # the run's safe point
        assert info.value.signum == signal.SIGTERM
        signal.raise_signal(signal.SIGINT)  # while stopping: ignored
        signal.raise_signal(signal.SIGTERM)
        assert stop.ignored == 2
        stop.check()  # raised once only
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler  # restored


def test_second_signal_raises_at_once_and_no_deferral_raises_at_once():
    with StopRequests() as stop:
        stop.defer_to(FIRST_ONLY)
        signal.raise_signal(signal.SIGINT)
        with pytest.raises(KeyboardInterrupt) as info:
            signal.raise_signal(signal.SIGINT)  # a run stuck without safe points
        assert not isinstance(info.value, Terminated)
    with StopRequests() as stop, pytest.raises(Terminated):
        signal.raise_signal(signal.SIGTERM)  # outside a deferring run: at once


def test_exit_codes_and_error_context():
    with pytest.raises(typer.Exit) as info:
        exit_for(KeyboardInterrupt())
    assert info.value.exit_code == 130
    with pytest.raises(Terminated):
        exit_for(interrupt_for(signal.SIGTERM))
    e = with_context(SerialTimeoutError("no reply; 12 exchanges had succeeded"), "at state 3")
    assert isinstance(e, SerialTimeoutError) and e.exit_code == 1
    assert str(e) == "no reply; 12 exchanges had succeeded; at state 3"
    e = with_context(OSError(28, "No space left on device", "a.mcap"), "stopped")
    assert isinstance(e, HsaError) and e.exit_code == 1
    assert str(e) == "a.mcap: cannot write the recording (No space left on device); stopped"
    assert with_context(InputError("bad"), "x").exit_code == 2
