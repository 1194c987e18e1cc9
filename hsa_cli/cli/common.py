"""Options and helpers shared by the command modules."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Annotated, Any

import typer

from hsa_cli.jsonable import jsonable

ConfigOpt = Annotated[
    Path | None,
    typer.Option(
        "--config",
        "-c",
        help="Rig config TOML (default: ./configs/rig.toml if present, else the built-in rig).",
        show_default=False,
    ),
]
ModelOpt = Annotated[
    Path | None,
    typer.Option(
        "--model",
        "-m",
        help="Model TOML (default: ./configs/model.toml if present, "
        "else the built-in uncoupled model).",
        show_default=False,
    ),
]
# The rig back-ends of the commands that drive the platform and watch it (sweep, play).
RigFlagOpt = Annotated[
    str | None,
    typer.Option(
        "--rig",
        help="'sim': the simulated rig (servos and motion capture of one "
        "twin, on a fast virtual clock).",
        show_default=False,
    ),
]
PortOpt = Annotated[
    str | None,
    typer.Option(
        "--port",
        "-p",
        help="Maestro serial port: a device path, a pyserial URL, or 'sim'.",
        show_default=False,
    ),
]
MocapOpt = Annotated[
    str | None,
    typer.Option(
        "--mocap", help="Motion capture: natnet://SERVER?... or 'sim'.", show_default=False
    ),
]
# The recording commands (log, sweep, play): /tf duplicates the pose topics for Foxglove.
TfOpt = Annotated[
    bool,
    typer.Option(
        "--tf/--no-tf",
        help="Also write each frame's transforms on /tf "
        "(Foxglove's named frames). --no-tf keeps the pose topics, which "
        "Foxglove's 3D panel shows on their own, and makes the file about a "
        "fifth smaller.",
    ),
]
# The live view of the recording commands (log, sweep, play): hsa_cli.live, docs/live.md.
LiveOpt = Annotated[
    bool,
    typer.Option(
        "--live",
        help="Also serve every message as it is recorded over the Foxglove WebSocket "
        "protocol on 127.0.0.1:8765 (open it in Foxglove: Open connection > Foxglove "
        "WebSocket); needs pip install 'hsa\\[live]'.",
    ),
]
LiveAtOpt = Annotated[
    str | None,
    typer.Option(
        "--live-at",
        metavar="[HOST:]PORT",
        help="Serve the live view here instead (implies --live): e.g. 9000, "
        "0.0.0.0:8765 (every network: anyone who can reach the machine can watch), "
        "127.0.0.1:0 (any free port, printed).",
        show_default=False,
    ),
]
JsonOpt = Annotated[
    bool, typer.Option("--json", help="Print exactly one JSON object on stdout instead of tables.")
]

# One spelling per concept (issue "Trustworthy long runs"): every command that writes a file
# refuses to replace it without --force; commands that print progress take -q/-v.
ForceOpt = Annotated[
    bool,
    typer.Option(
        "--force",
        help="Replace output files that already exist (without it, "
        "an existing file is never touched).",
    ),
]
QuietOpt = Annotated[
    bool,
    typer.Option("--quiet", "-q", help="Print only errors and the final summary (no progress)."),
]
VerboseOpt = Annotated[
    bool,
    typer.Option(
        "--verbose", "-v", help="Also print details as the run goes (each state, retry or notice)."
    ),
]

# The simulated rig's options of the commands that drive it (sweep, play).
SimSeedOpt = Annotated[
    int | None,
    typer.Option(
        "--seed",
        help="Seed of the simulated rig (noise, per-unit variation).",
        show_default=False,
    ),
]
SimConfigOpt = Annotated[
    Path | None,
    typer.Option(
        "--sim-config",
        help="Simulated rig's physics TOML (default: ./configs/sim.toml or the built-in twin).",
        show_default=False,
    ),
]

_consoles: dict[str, Any] = {}


def __getattr__(name: str) -> Any:
    """``console`` and ``err_console``: rich Consoles made on first use, so that a command
    printing only JSON or CSV (`hsa predict --json`) does not import rich.console (~0.15x
    of `import numpy` at start-up; bench/bench_startup.py)."""
    if name in ("console", "err_console"):
        if name not in _consoles:
            from rich.console import Console

            # emoji off: a path like "run:ok:.mcap" is printed as it is, not as an emoji
            _consoles[name] = Console(stderr=name == "err_console", emoji=False)
        return _consoles[name]
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def print_json(obj: Any) -> None:
    """Write one JSON object to stdout (nothing else may go to stdout with --json)."""
    import json  # here: only --json needs it (start-up of every command)

    typer.echo(json.dumps(jsonable(obj), indent=2))


def live_address(live: bool, live_at: str | None) -> Any:
    """The live view's LiveAddress from --live / --live-at (None: no live view)."""
    from hsa_cli.live import LiveAddress, parse_live_address

    if live_at is not None:
        return parse_live_address(live_at, "--live-at")
    return LiveAddress() if live else None


def check_not_an_input(out: Path, inputs: dict[str, Path | None], label: str) -> None:
    """InputError when the output ``out`` is one of the command's input files (``inputs``:
    option or argument name -> path, None for one not given), even with --force: replacing
    it would destroy the data being converted (hsa merge refuses the same)."""
    from hsa_cli.errors import InputError

    if not out.exists():
        return
    for what, path in inputs.items():
        if path is not None and path.exists() and os.path.samefile(path, out):
            raise InputError(f"{label}: is also the {what} (expected a new path)")
