"""``hsa sim``: the simulated rig as a service for other programs.

``hsa sim serve`` runs the twin in real time behind a pseudo-terminal Maestro and a
loopback NatNet server, prints the ``--port`` and ``--mocap`` values another terminal
passes to any hardware command, and serves until Ctrl-C. The real drivers run unchanged.
"""

from __future__ import annotations

import collections
import contextlib
import threading
import time
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any

import typer

from hsa_cli.cli.common import ConfigOpt, JsonOpt, console, print_json
from hsa_cli.clock import RealClock
from hsa_cli.errors import HardwareError, HsaError, InputError
from hsa_cli.model import Rig, load_rig
from hsa_cli.sim.config import SimConfig, load_sim_config

if TYPE_CHECKING:
    from hsa_cli.mocap import MocapFrame
    from hsa_cli.protocols import MocapSource
    from hsa_cli.sim.natnet_server import NatNetServer
    from hsa_cli.sim.serial_sim import PtyBridge

sim_app = typer.Typer(help="The simulated rig (physical twin) as a service.", no_args_is_help=True)

SimConfigOpt = Annotated[
    Path | None,
    typer.Option(
        "--sim-config",
        help="Simulated rig TOML (default: ./configs/sim.toml if present, else the built-in twin).",
        show_default=False,
    ),
]


def parse_natnet_version(text: str) -> tuple[int, int]:
    """'4.1' -> (4, 1); InputError naming the value otherwise."""
    from hsa_cli.hardware import natnet_packets as P

    try:
        major, minor = (int(p) for p in text.strip().split("."))
    except ValueError:
        raise InputError(f"--natnet-version {text!r}: expected MAJOR.MINOR such as 4.1") from None
    supported = sorted({tuple(v[:2]) for v in P.SUPPORTED_VERSIONS})
    if (major, minor) not in supported:
        raise InputError(
            f"--natnet-version {text}: expected one of "
            f"{', '.join(f'{a}.{b}' for a, b in supported)}"
        )
    return major, minor


class _FrameFeed:
    """The NatNet server's frame source: hands out the twin's frames one per server tick,
    oldest first, skipping ahead if the server falls behind (as Motive would)."""

    MAX_BEHIND = 4

    def __init__(self, mocap: MocapSource) -> None:
        self.mocap = mocap
        self.buffer: collections.deque[MocapFrame] = collections.deque()

    def __call__(self) -> MocapFrame | None:
        self.buffer.extend(self.mocap.poll(0.0))
        while len(self.buffer) > self.MAX_BEHIND:
            self.buffer.popleft()
        return self.buffer.popleft() if self.buffer else None


class ServeSession:
    """A running ``hsa sim serve``: SimRig on the wall clock, a pty Maestro, a NatNet server.

    ``port`` is the pseudo-terminal path for ``--port``; ``mocap_url`` the natnet:// URL for
    ``--mocap``. ``close()`` stops everything.
    """

    def __init__(
        self,
        rig: Rig,
        sim_config: SimConfig | None = None,
        *,
        natnet_version: tuple[int, int] = (4, 1),
        host: str = "127.0.0.1",
        command_port: int = 0,
        seed: int | None = None,
        frames: str | None = None,
    ) -> None:
        from hsa_cli.sim.natnet_server import NatNetServer
        from hsa_cli.sim.rig import SimRig
        from hsa_cli.sim.serial_sim import PtyBridge

        cfg = sim_config if sim_config is not None else load_sim_config()
        if seed is not None:
            cfg = cfg.replace(seed=seed)
        self.sim = SimRig(rig, cfg, RealClock(), frames=frames)
        self.bridge: PtyBridge | None = None
        self.server: NatNetServer | None = None
        try:
            self.bridge = PtyBridge(self.sim.emulator)
            self.server = NatNetServer(
                _FrameFeed(self.sim.mocap),
                natnet_version=natnet_version,
                rate_hz=cfg.mocap_rate_hz,
                host=host,
                command_port=command_port,
                bodies=[(1, rig.base_body), (2, rig.platform_body)],
                seed=cfg.seed,
            )
            self.server.start()
        except BaseException:
            self.close()
            raise
        self.port = self.bridge.port
        self.mocap_url = self.server.url

    def close(self) -> None:
        # best effort on the way out: the server first (no client sees a dead Maestro
        # while frames still flow), then the pseudo-terminal, then the rig
        if self.server is not None:
            with contextlib.suppress(Exception):
                self.server.stop()
        if self.bridge is not None:
            with contextlib.suppress(Exception):
                self.bridge.close()
        self.sim.close()

    def __enter__(self) -> ServeSession:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


@sim_app.command("serve")
def serve(
    sim_config: SimConfigOpt = None,
    config: ConfigOpt = None,
    natnet_version: Annotated[
        str,
        typer.Option(
            "--natnet-version",
            help="NatNet protocol version the server speaks (3.0, 3.1, 4.0, 4.1 or 4.2).",
        ),
    ] = "4.1",
    host: Annotated[
        str, typer.Option("--host", help="Loopback address the NatNet server binds (127.0.0.0/8).")
    ] = "127.0.0.1",
    command_port: Annotated[
        int,
        typer.Option(
            "--command-port",
            help="NatNet command port (0 = any free port; Motive uses 1510).",
            min=0,
            max=65535,
        ),
    ] = 0,
    seed: Annotated[
        int | None,
        typer.Option("--seed", help="Override the sim config's seed.", min=0, show_default=False),
    ] = None,
    frames: Annotated[
        str | None,
        typer.Option(
            "--frames",
            help="Rigid-body placement: 'model' (bodies are frames B and P) or "
            "'motive' (as Motive creates them; prints the rig.toml offsets to use).",
            show_default=False,
        ),
    ] = None,
    duration_s: Annotated[
        float | None,
        typer.Option(
            "--duration",
            help="Stop after this many seconds instead of waiting for Ctrl-C.",
            min=0.0,
            show_default=False,
        ),
    ] = None,
    json_out: JsonOpt = False,
) -> None:
    """Run the twin in real time behind a pty Maestro and a loopback NatNet server.

    Prints the --port and --mocap values to use from another terminal, then serves until
    Ctrl-C (or --duration).
    """
    if not host.startswith("127."):
        raise InputError(
            f"--host {host}: expected a loopback address (127.x.x.x); the "
            "simulated rig serves this machine only"
        )
    if frames is not None and frames not in ("model", "motive"):
        raise InputError(f"--frames {frames!r}: expected 'model' or 'motive'")
    version = parse_natnet_version(natnet_version)
    rig = load_rig(config)
    cfg = load_sim_config(sim_config)
    with ServeSession(
        rig,
        cfg,
        natnet_version=version,
        host=host,
        command_port=command_port,
        seed=seed,
        frames=frames,
    ) as session:
        info: dict[str, Any] = {
            "port": session.port,
            "mocap": session.mocap_url,
            "natnet_version": f"{version[0]}.{version[1]}",
            "seed": session.sim.config.seed,
            "sim_config": cfg.source,
            "frames": session.sim.config.frames,
            "rig_offsets": session.sim.rigid_body_offsets(),
        }
        if json_out:
            print_json(info)
        else:
            console.print(
                f"simulated HSA rig running in real time (seed {info['seed']}, "
                f"{cfg.source}, NatNet {info['natnet_version']})"
            )
            console.print(f"  --port {session.port}", highlight=False, soft_wrap=True)
            console.print(f"  --mocap '{session.mocap_url}'", highlight=False, soft_wrap=True)
            console.print(
                "e.g.: hsa sweep --port "
                f"{session.port} --mocap "
                f"'{session.mocap_url}' --out sweep.mcap",
                highlight=False,
                soft_wrap=True,
            )
            if session.sim.config.frames == "motive":
                console.print("rigid bodies placed as Motive creates them; put these in rig.toml:")
                for key, off in info["rig_offsets"].items():
                    pos = ", ".join(f"{x:.4f}" for x in off["position_mm"])
                    quat = ", ".join(f"{x:.6f}" for x in off["quat_xyzw"])
                    console.print(
                        f"[mocap.{key}]\nposition_mm = [{pos}]\nquat_xyzw = [{quat}]",
                        markup=False,
                        highlight=False,
                        soft_wrap=True,
                    )
            console.print("serving; Ctrl-C to stop", highlight=False)
        _serve_until(session, duration_s)


def _as_hsa_error(what: str, exc: BaseException) -> BaseException:
    """A failure of a serving thread as the one-line error the CLI prints (HsaErrors and
    interrupts pass through unchanged)."""
    if isinstance(exc, HsaError | KeyboardInterrupt):
        return exc
    return HardwareError(
        f"hsa sim serve: the {what} stopped ({type(exc).__name__}: "
        f"{' '.join(str(exc).split())[:200]})"
    )


def _serve_until(session: ServeSession, duration_s: float | None) -> None:
    stop = threading.Event()
    end = None if duration_s is None else time.monotonic() + duration_s
    try:
        while not stop.is_set():
            if session.sim.error is not None:
                raise _as_hsa_error("simulated rig", session.sim.error)
            if session.bridge is not None and session.bridge.error is not None:
                # e.g. the emulated Maestro vanished (a fault injected on purpose): one line
                raise _as_hsa_error("pseudo-terminal Maestro", session.bridge.error)
            if end is not None and time.monotonic() >= end:
                break
            stop.wait(0.2 if end is None else min(0.2, max(end - time.monotonic(), 0.0)))
    except KeyboardInterrupt:
        console.print("stopped")


def register(app: typer.Typer) -> None:
    app.add_typer(
        sim_app, name="sim", help="The simulated rig (physical twin) as a service: hsa sim serve."
    )
