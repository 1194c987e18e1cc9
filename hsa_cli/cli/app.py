"""The ``hsa`` Typer application: wires one module per command and maps errors to exits.

Each command module exposes ``register(app)``. Domain errors (``HsaError``) raised anywhere
below a command become one line on stderr and the error's exit code here, and only here.
Nothing here imports ``click``: typer 0.26+ vendors its own copy, so only typer's names are
used.
"""

from __future__ import annotations

import importlib
import inspect
import sys
import types
from collections.abc import Iterator, Mapping, MutableMapping, Sequence
from typing import Annotated, Any

import typer
import typer.core
import typer.main
from typer.core import TyperGroup

from hsa_cli import __version__
from hsa_cli.errors import HsaError
from hsa_cli.shutdown import (
    PIPE_CLOSED_EXIT,
    Terminated,
    exit_code_for,
    guard_output_pipes,
    output_pipe_closed,
    stop_signals,
)

# The parser's exception base, found through a public name: typer 0.26+ vendors click, older
# typer uses click itself, and both raise subclasses of a class named ClickException.
_ClickException: type[Exception] = next(
    c for c in typer.BadParameter.__mro__ if c.__name__ == "ClickException"
)

# The commands in the order `hsa --help` lists them (the lab's workflow order): name ->
# (module in hsa_cli.cli, the first paragraph of its help as the listing shows it). Modules
# are imported only when their command runs or its help is asked for, so `hsa --help` and a
# quick `hsa predict` do not pay for numpy, scipy, mcap and the simulator of every other
# command. tests/cli/test_cli_style.py keeps the listing equal to the commands' own help.
COMMANDS: dict[str, tuple[str, str]] = {
    "demo": (
        "demo",
        "Run the whole workflow on the simulated rig: calibrate, sweep, fit, play, evaluate.",
    ),
    "calibrate": (
        "calibrate",
        "Fit pulse <-> angle per servo (the paper's rod method) and write it to the rig file.",
    ),
    "sweep": (
        "sweep",
        "Sweep the servo-angle grid, recording motion capture and per-state summaries.",
    ),
    "fit": (
        "fit",
        "Fit the coupling L = beta0 theta + beta1 from sweep recordings (`hsa fit "
        "REC.mcap... \\[OPTIONS]`, the same as `hsa fit recordings ...`), or the "
        "single-HSA alpha0/alpha1 from an Instron CSV (`hsa fit hsa-length CSV`).",
    ),
    "play": (
        "play",
        "Play a trajectory at one or more servo speeds, logging poses and servo positions.",
    ),
    "evaluate": (
        "evaluate",
        "Error statistics (estimated - observed) of a model and a baseline on recordings.",
    ),
    "log": (
        "log",
        "Log every rigid body (and the servo positions with --port) to MCAP, "
        "with progress on stderr.",
    ),
    "predict": (
        "predict",
        "Forward kinematics: HSA lengths, arc (kappa, phi, s), platform position and alpha.",
    ),
    "solve": ("solve", "Inverse kinematics: four servo angles in range that point the platform."),
    "workspace": (
        "workspace",
        "Reachable bending angle per direction and height range, from the servo grid.",
    ),
    "ports": (
        "ports",
        "List serial ports; mark Pololu Maestros (USB vendor 0x1FFB) and their Command Port.",
    ),
    "move": ("move", "Move servos A B C D to the given angles (deg); prints the pulses sent."),
    "mocap": (
        "mocap",
        "The motion-capture stream: hsa mocap bodies lists its rigid bodies and tracking.",
    ),
    "sim": ("sim", "The simulated rig (physical twin) as a service: hsa sim serve."),
    "info": (
        "info",
        "Topics, counts, rates, gaps, dropouts, metadata and sweep states of a recording.",
    ),
    "merge": (
        "merge",
        "Merge a resumed sweep's pieces (or other recordings) into one recording file.",
    ),
    "recover": (
        "recover",
        "Rewrite a crashed (truncated) recording as a finished file, up to its last flush.",
    ),
    "export": (
        "export",
        "Export a recording to another format (`hsa export csv REC.mcap -o FILE.csv`, "
        "`hsa export ros2 REC.mcap -o OUT.mcap`).",
    ),
    "import": (
        "import_",
        "Import data from another format (`hsa import csv FILE.csv -o REC.mcap`, "
        "`hsa import motive TAKE.csv -o REC.mcap`).",
    ),
}
COMMAND_MODULES = [module for module, _ in COMMANDS.values()]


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


def _drop_flag_metavars_root(group: Any) -> None:
    """The root's own flags (--version, --help); its commands get theirs when loaded."""
    ctx = typer.Context(group, help_option_names=["-h", "--help"])
    for param in [*group.params, group.get_help_option(ctx)]:
        if param is not None and getattr(param, "is_flag", False) and param.metavar is None:
            param.metavar = ""


# typer's rich help formatter (typer.rich_utils) imports rich.markdown (markdown_it) and
# rich.traceback (pygments) at its top, about half of `hsa --help`'s start-up, for help in
# markdown mode and pretty tracebacks, neither of which hsa uses (rich markup; pretty
# exceptions off). It is imported with those two names deferred: each stands for its class
# and imports the real module on first use, so nothing is lost if one is ever needed.
_DEFERRED_FOR_HELP = (("rich.markdown", "Markdown"), ("rich.traceback", "Traceback"))


def _deferred_class(module: str, name: str) -> type:
    """A stand-in for the class ``module.name``: calling it, its attributes (classmethods
    such as ``Traceback.from_exception``) and isinstance checks import the real class."""

    def real() -> Any:
        return getattr(importlib.import_module(module), name)

    class Deferred(type):
        def __call__(cls, *args: Any, **kwargs: Any) -> Any:
            return real()(*args, **kwargs)

        def __getattr__(cls, attr: str) -> Any:
            return getattr(real(), attr)

        def __instancecheck__(cls, obj: Any) -> bool:
            return isinstance(obj, real())

    return Deferred(name, (), {"__module__": module})


def import_help_formatter() -> None:
    """Import typer.rich_utils (once) with rich.markdown and rich.traceback deferred."""
    if "typer.rich_utils" in sys.modules:
        return
    stand_ins = {}
    for module, name in _DEFERRED_FOR_HELP:
        if module not in sys.modules:
            stand_in = types.ModuleType(module)
            setattr(stand_in, name, _deferred_class(module, name))
            stand_ins[module] = stand_in
    sys.modules.update(stand_ins)
    try:
        importlib.import_module("typer.rich_utils")
    finally:
        for module in stand_ins:  # a later import of either gets the real module
            if sys.modules.get(module) is stand_ins[module]:
                del sys.modules[module]


def _asks_for_help(args: Sequence[str] | None) -> bool:
    argv = sys.argv[1:] if args is None else list(args)
    return not argv or any(a in ("-h", "--help") for a in argv)


def unwrapped_help(text: str) -> str:
    """A docstring's paragraphs each on one line, so that the help formatter wraps them to
    the terminal (typer's rich help keeps a docstring's own line breaks, which then fold a
    second time at 80 columns: ragged one-word lines). A paragraph with a list item,
    indented lines or click's no-rewrap mark is kept as written."""
    out = []
    for para in inspect.cleandoc(text).split("\n\n"):
        lines = para.split("\n")
        keep = para.startswith("\b") or any(
            ln[:1].isspace() or ln.lstrip().startswith(("- ", "* ", "$ ")) for ln in lines
        )
        out.append(para if keep else " ".join(para.split()))
    return "\n\n".join(out)


def _unwrap_helps(command: Any) -> None:
    if getattr(command, "help", None):
        command.help = unwrapped_help(command.help)
    for sub in getattr(command, "commands", {}).values():
        _unwrap_helps(sub)


def load_command(name: str) -> Any:
    """Import command ``name``'s module and build its click command (a group for sub-apps)."""
    module = importlib.import_module(f"hsa_cli.cli.{COMMANDS[name][0]}")
    holder = typer.Typer()
    module.register(holder)
    command = typer.main.get_group(holder).commands[name]
    _drop_flag_metavars(command)
    _unwrap_helps(command)
    return command


class _LazyCommands(MutableMapping[str, Any]):
    """The root group's command table: loads a command's module on first access.

    While the root help is being formatted it hands out light stand-ins carrying only the
    listing's text, so `hsa --help` imports no command module.
    """

    def __init__(self, extra: Mapping[str, Any]) -> None:
        self.loaded: dict[str, Any] = dict(extra)  # commands added directly (tests, plugins)
        self.listing = False

    def __getitem__(self, name: str) -> Any:
        if name in self.loaded:
            return self.loaded[name]
        if name not in COMMANDS:
            raise KeyError(name)
        if self.listing:
            return typer.core.TyperCommand(name, help=COMMANDS[name][1])
        self.loaded[name] = command = load_command(name)
        return command

    def __iter__(self) -> Iterator[str]:
        yield from COMMANDS
        yield from (n for n in self.loaded if n not in COMMANDS)

    def __len__(self) -> int:
        return len(set(COMMANDS) | set(self.loaded))

    def __setitem__(self, name: str, command: Any) -> None:
        self.loaded[name] = command

    def __delitem__(self, name: str) -> None:
        del self.loaded[name]


class HsaGroup(TyperGroup):
    """Turns HsaError into a one-line message and exit code; keeps workflow order in help;
    loads command modules lazily (:class:`_LazyCommands`)."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self.commands = _LazyCommands(self.commands)  # type: ignore[assignment]

    def format_help(self, ctx: Any, formatter: Any) -> None:
        import_help_formatter()
        commands = self.commands
        if isinstance(commands, _LazyCommands):
            commands.listing = True
        try:
            super().format_help(ctx, formatter)
        finally:
            if isinstance(commands, _LazyCommands):
                commands.listing = False

    def list_commands(self, ctx: Any) -> list[str]:
        # typer adds sub-apps (fit, sim, export, import) after plain commands: restore the
        # workflow order of COMMAND_MODULES.
        order = [m.rstrip("_") for m in COMMAND_MODULES]
        return sorted(self.commands, key=lambda n: order.index(n) if n in order else len(order))

    def main(
        self,
        args: Sequence[str] | None = None,
        prog_name: str | None = None,
        complete_var: str | None = None,
        standalone_mode: bool = True,
        windows_expand_args: bool = True,
        **kwargs: Any,
    ) -> Any:
        """Parse errors in the same one-line ``error: …`` style as every other error."""
        if _asks_for_help(args):  # a command's help is formatted by typer, not format_help
            import_help_formatter()
        if not standalone_mode:
            return super().main(
                args=args,
                prog_name=prog_name,
                complete_var=complete_var,
                standalone_mode=False,
                windows_expand_args=windows_expand_args,
                **kwargs,
            )
        _drop_flag_metavars_root(self)
        try:
            rv = super().main(
                args=args,
                prog_name=prog_name,
                complete_var=complete_var,
                standalone_mode=False,
                windows_expand_args=windows_expand_args,
                **kwargs,
            )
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
        typer.Option(
            "--version", callback=_version, is_eager=True, help="Print the version and exit."
        ),
    ] = False,
) -> None:
    """Calibrate, sweep, fit and evaluate a 2x2 HSA platform, on hardware or the sim."""


def main() -> None:
    """Console-script entry point.

    A stdout or stderr pipe whose reader went away (``hsa ... | head -1``) ends the command
    as a stop signal would, through the same paths (servos stopped, recordings finished),
    and the exit is then 141 (128 + SIGPIPE), with no traceback and no message; see
    hsa_cli.shutdown.guard_output_pipes and docs/reliability.md ("Exit codes").
    """
    guard_output_pipes()
    try:
        try:
            app(prog_name="hsa")
        except HsaError as exc:  # raised outside a command (e.g. while parsing)
            print(f"error: {exc}", file=sys.stderr)
            sys.exit(exc.exit_code)
    except SystemExit:
        if output_pipe_closed():
            sys.exit(PIPE_CLOSED_EXIT)
        raise
    if output_pipe_closed():
        sys.exit(PIPE_CLOSED_EXIT)
