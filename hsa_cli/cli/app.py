"""The ``hsa`` Typer application: wires one module per command and maps errors to exits.

Each command module exposes ``register(app)``. Domain errors (``HsaError``) raised anywhere
below a command become one line on stderr and the error's exit code here, and only here.
Nothing here imports ``click``: typer 0.26+ vendors its own copy, so only typer's names are
used.
"""

from __future__ import annotations

import importlib
import sys
from typing import Annotated

import typer
from typer.core import TyperGroup

from hsa_cli import __version__
from hsa_cli.errors import HsaError
from hsa_cli.shutdown import Terminated, exit_code_for, stop_signals

# Command modules in the order `hsa --help` lists them (the lab's workflow order).
COMMAND_MODULES = [
    "demo",
    "calibrate",
    "sweep",
    "fit",
    "play",
    "evaluate",
    "log",
    "predict",
    "solve",
    "workspace",
    "ports",
    "move",
    "sim",
    "info",
    "recover",
    "export",
    "import_",
]


class HsaGroup(TyperGroup):
    """Turns HsaError into a one-line message and exit code; keeps workflow order in help."""

    def list_commands(self, ctx: typer.Context) -> list[str]:
        # typer adds sub-apps (fit, sim, export, import) after plain commands: restore the
        # workflow order of COMMAND_MODULES.
        order = [m.rstrip("_") for m in COMMAND_MODULES]
        return sorted(self.commands, key=lambda n: order.index(n) if n in order else len(order))

    def invoke(self, ctx: typer.Context):  # type: ignore[override]
        # SIGTERM/SIGHUP become KeyboardInterrupt (Terminated) for the whole command, so
        # every motion path that stops the servos on Ctrl-C also stops them on kill.
        try:
            with stop_signals():
                return super().invoke(ctx)
        except HsaError as exc:
            typer.echo(f"error: {exc}", err=True)
            raise typer.Exit(exc.exit_code) from None
        except Terminated as exc:
            typer.echo(f"stopped by {exc}", err=True)
            raise typer.Exit(exit_code_for(exc)) from None


app = typer.Typer(
    cls=HsaGroup,
    name="hsa",
    help="Calibrate, sweep, fit and evaluate a 2x2 HSA soft-robot platform "
    "(Pololu Maestro servos + OptiTrack NatNet), or its simulated twin.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
    context_settings={"help_option_names": ["-h", "--help"]},
)


def _version(value: bool) -> None:
    if value:
        typer.echo(f"hsa {__version__}")
        raise typer.Exit()


@app.callback()
def _root(
    version: Annotated[
        bool,
        typer.Option("--version", callback=_version, is_eager=True,
                     help="Print the version and exit."),
    ] = False,
) -> None:
    """Calibrate, sweep, fit and evaluate a 2x2 HSA platform, on hardware or the sim."""


for _name in COMMAND_MODULES:
    try:
        _mod = importlib.import_module(f"hsa_cli.cli.{_name}")
    except ModuleNotFoundError as _exc:  # a command whose module is not written yet
        if _exc.name != f"hsa_cli.cli.{_name}":
            raise
        continue
    _mod.register(app)


def main() -> None:
    """Console-script entry point."""
    try:
        app()
    except HsaError as exc:  # raised outside a command (e.g. while parsing)
        print(f"error: {exc}", file=sys.stderr)
        sys.exit(exc.exit_code)
