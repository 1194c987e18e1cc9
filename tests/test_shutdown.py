"""SIGTERM and SIGHUP become KeyboardInterrupt (Terminated) inside stop_signals()."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time

import pytest

from hsa_cli.shutdown import Terminated, exit_code_for, stop_signals


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGHUP])
def test_signal_raises_terminated_once(sig: signal.Signals) -> None:
    with stop_signals():
        with pytest.raises(Terminated) as info:
            os.kill(os.getpid(), sig)
            time.sleep(1)
        assert info.value.signum == sig
        assert isinstance(info.value, KeyboardInterrupt)
        os.kill(os.getpid(), sig)  # a second one while stopping is ignored
        time.sleep(0.01)
    assert exit_code_for(info.value) == 128 + sig


def test_handlers_restored() -> None:
    before = signal.getsignal(signal.SIGTERM)
    with stop_signals():
        assert signal.getsignal(signal.SIGTERM) is not before
    assert signal.getsignal(signal.SIGTERM) is before


def test_cli_exit_code_on_sigterm() -> None:
    """A command killed with SIGTERM leaves through the CLI's stop path (exit 143)."""
    code = textwrap.dedent("""
        import os, signal, sys, threading, time
        import typer
        from hsa_cli.cli.app import app
        @app.command("zz-wait")
        def _wait():
            print("ready", flush=True)
            time.sleep(30)
        app(["zz-wait"])
    """)
    p = subprocess.Popen(
        [sys.executable, "-c", code], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
    )
    assert p.stdout.readline().strip() == "ready"
    p.send_signal(signal.SIGTERM)
    _, err = p.communicate(timeout=20)
    assert p.returncode == 143, err
    assert "stopped by SIGTERM" in err
