"""The ``hsa`` Typer application: wires one module per command and maps errors to exits.

Each command module exposes ``register(app)``. Domain errors (``HsaError``) raised anywhere
below a command become one line on stderr and the error's exit code here, and only here.
Nothing here imports ``click``: typer 0.26+ vendors its own copy, so only typer's names are
used.
"""

from __future__ import annotations

import importlib
import sys
from typing import Annotated, Any

import typer
from typer.core import TyperGroup

from hsa_cli import __version__
from hsa_cli.errors import HsaError
from hsa_cli.shutdown import Terminated, exit_code_for, stop_signals

# The parser's exception base, found through a public name: typer 0.26+ vendors click, older
# typer uses click itself, and both raise subclasses of a class named ClickException.
_ClickException: type[Exception] = next(
    c for c in typer.BadParameter.__mro__ if c.__name__ == "ClickException")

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


def _drop_flag_metavars(command: Any) -> None:
    """Flags take no value: show none in help (typer would print ``<bool>`` beside them)."""
    ctx = typer.Context(command, help_option_names=["-h", "--help"])
    params = list(getattr(command, "params", []))
    help_option = command.get_help_option(ctx)
    if help_option is not None:
        params.append(help_option)
    for param in params:
        if getattr(param, "is_flag", False) and getattr(param, "metavar", "") is None:
            param.metavar = ""
    for sub in getattr(command, "commands", {}).values():
        _drop_flag_metavars(sub)


class HsaGroup(TyperGroup):
    """Turns HsaError into a one-line message and exit code; keeps workflow order in help."""

    def list_commands(self, ctx: typer.Context) -> list[str]:
        # typer adds sub-apps (fit, sim, export, import) after plain commands: restore the
        # workflow order of COMMAND_MODULES.
        order = [m.rstrip("_") for m in COMMAND_MODULES]
        return sorted(self.commands, key=lambda n: order.index(n) if n in order else len(order))

    def main(self, *args: Any, standalone_mode: bool = True, **kwargs: Any) -> Any:
        """Parse errors in the same one-line ``error: …`` style as every other error."""
        _drop_flag_metavars(self)
        if not standalone_mode:
            return super().main(*args, standalone_mode=False, **kwargs)
        try:
            rv = super().main(*args, standalone_mode=False, **kwargs)
        except _ClickException as exc:
            if type(exc).__name__ == "NoArgsIsHelpError":  # the help was printed already
                sys.exit(exc.exit_code)  # type: ignore[attr-defined]
            ctx = getattr(exc, "ctx", None)
            where = f" (see '{ctx.command_path} --help')" if ctx is not None else ""
            message = " ".join(exc.format_message().split())  # type: ignore[attr-defined]
            print(f"error: {message}{where}", file=sys.stderr)
            sys.exit(exc.exit_code)  # type: ignore[attr-defined]
        except typer.Abort:
            print("error: aborted", file=sys.stderr)
            sys.exit(1)
        # Non-standalone main returns a typer.Exit's code, or the command's return value.
        sys.exit(rv if isinstance(rv, int) else 0)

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
        app(prog_name="hsa")
    except HsaError as exc:  # raised outside a command (e.g. while parsing)
        print(f"error: {exc}", file=sys.stderr)
        sys.exit(exc.exit_code)
