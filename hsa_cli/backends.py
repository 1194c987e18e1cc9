"""Choose and open the rig's back-ends from the command line's URLs.

Every hardware command calls :func:`open_rig` with its ``--port``, ``--mocap`` and ``--rig``
values and gets one handle::

    with open_rig(port=port, mocap=mocap, rig_flag=rig_flag, rig=rig) as h:
        h.servos   # ServoArray (or None with need_servos=False)
        h.mocap    # MocapSource (or None with need_mocap=False)
        h.sim      # SimRig or None (ground truth for simulated runs)
        h.clock    # the clock every wait must use
        h.emulator # the in-process Maestro behind the servos (an EmulatedDevice) or None

The handle is typed by what was needed (``RigHandle[ServoArray, MocapSource]`` by default,
``open_rig``'s overloads), so mypy checks a command's use of its servos and source.

Back-ends by value:

* ``--rig sim``: one simulated rig (one twin) behind both the Maestro emulator and the mocap
  source, on a FastClock (as fast as the CPU allows) unless ``real_time=True``;
* ``--port sim`` alone: a Maestro emulator only (no physics), on a FastClock;
* ``--mocap sim`` alone: a simulated rig used for its motion capture;
* ``--port sim --mocap sim``: the same as ``--rig sim`` (one twin behind both);
* ``--mocap natnet://...``: :class:`hsa_cli.hardware.natnet.NatNetClient`;
* any other ``--port`` (device path, pyserial URL): :func:`hsa_cli.hardware.servos.open_servos`.
Real hardware always runs on the wall clock.

Back-ends come from one table per kind, the way python-can's interface registry works: a
name or URL scheme maps to a ``"module:attribute"`` opener imported only when used, so
``hsa_cli.hardware`` imports no simulator and a plug-in back-end is one
:func:`register_backend` call. ``SERVO_PORTS`` openers take ``(port, rig, clock)`` and
return ``(pyserial URL, emulator or None)`` for the real driver; ``MOCAP_SOURCES`` openers
take ``(url, clock=clock)`` and return a connected ``MocapSource``. ``--mocap sim`` is not a
table entry: it is the :class:`~hsa_cli.sim.rig.SimRig` (one twin shared with ``--port
sim`` under ``--rig sim``).
"""

from __future__ import annotations

import contextlib
import importlib
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any, Generic, Literal, TypedDict, TypeVar, Unpack, overload

from hsa_cli.clock import Clock, FastClock, RealClock
from hsa_cli.errors import InputError
from hsa_cli.model import Rig
from hsa_cli.protocols import EmulatedDevice, MocapSource

if TYPE_CHECKING:
    from hsa_cli.hardware.servos import ServoArray
    from hsa_cli.sim.config import SimConfig
    from hsa_cli.sim.rig import SimRig

# what a SERVO_PORTS opener returns: the pyserial URL the Maestro driver opens, and the
# in-process device behind it (None for a real port)
ServoPortOpener = Callable[[str, Rig, Clock], tuple[str, EmulatedDevice | None]]
MocapSourceOpener = Callable[..., MocapSource]  # (url, clock=clock) -> a connected source

# a name ("sim") or a URL scheme ("natnet://") -> "module:attribute" or a callable
# (python-can's BACKENDS table)
SERVO_PORTS: dict[str, str | Callable[..., Any]] = {
    "sim": "hsa_cli.sim.serial_sim:open_emulated_port",
}
MOCAP_SOURCES: dict[str, str | Callable[..., Any]] = {
    "natnet://": "hsa_cli.hardware.natnet:NatNetClient.from_url",
}
_TABLES = {"servo": SERVO_PORTS, "mocap": MOCAP_SOURCES}


def register_backend(kind: str, name: str, opener: str | Callable[..., Any]) -> None:
    """Add a back-end: ``kind`` "servo" or "mocap"; ``name`` a whole --port/--mocap value
    ("sim") or a URL scheme ending in "://" ("natnet://"); ``opener`` a callable or a
    lazily imported "module:attr"."""
    if kind not in _TABLES:
        raise ValueError(f"back-end kind {kind!r}, expected one of {', '.join(_TABLES)}")
    _TABLES[kind][name] = opener


def _lookup(table: dict[str, Any], value: str) -> Any:
    """The entry for a --port/--mocap value: the value itself (a name like "sim"), else its
    URL scheme with "://" (a key like "natnet://"); None if neither is registered."""
    if value in table:
        return table[value]
    head, sep, _ = value.partition("://")
    return table.get(head + sep) if sep else None


def _resolve(entry: str | Callable[..., Any]) -> Callable[..., Any]:
    if callable(entry):
        return entry
    module, _, attr = entry.partition(":")
    obj: Any = importlib.import_module(module)
    for part in attr.split("."):
        obj = getattr(obj, part)
    return obj


def servo_port_opener(port: str) -> ServoPortOpener | None:
    """The registered opener for ``port`` (by name, e.g. "sim", or URL scheme), or None
    for a device path or pyserial URL the Maestro driver opens itself."""
    entry = _lookup(SERVO_PORTS, port)
    return None if entry is None else _resolve(entry)


def mocap_source_opener(url: str) -> MocapSourceOpener | None:
    """The registered opener for a --mocap URL's scheme (``natnet``), or None."""
    entry = _lookup(MOCAP_SOURCES, url)
    return None if entry is None else _resolve(entry)


# What a handle holds: ServoArray, or ServoArray | None when the command did not need
# servos (open_rig's overloads say which); the same for the motion capture.
_Servos = TypeVar("_Servos", bound="ServoArray | None", covariant=True)
_Mocap = TypeVar("_Mocap", bound="MocapSource | None", covariant=True)


class RigHandle(Generic[_Servos, _Mocap]):
    """The opened back-ends of one command; closes all of them (also as a context manager).

    ``servos`` (a ServoArray) and ``mocap`` (a MocapSource) are typed by what
    :func:`open_rig` guarantees: not None when the command needed them (``need_servos``,
    ``need_mocap``, the defaults), else possibly None. ``sim``: the SimRig or None.
    """

    def __init__(
        self,
        servos: _Servos,
        mocap: _Mocap,
        sim: SimRig | None,
        clock: Clock,
        emulator: EmulatedDevice | None = None,
    ) -> None:
        self.servos: _Servos = servos
        self.mocap: _Mocap = mocap
        self.sim = sim
        self.clock = clock
        # The Maestro emulator behind the servos when there is one (fault injection, tests):
        # the simulated rig's under --rig sim, the servo back-end's under --port sim.
        self.emulator = emulator
        self._closed = False

    @property
    def seed(self) -> int | None:
        """The simulated rig's effective seed (from --seed or its sim config), else None:
        recordings carry it so a simulated run can be reproduced."""
        return None if self.sim is None else int(self.sim.config.seed)

    @property
    def simulated(self) -> bool:
        """True when any part of the rig is simulated (recordings say so)."""
        return self.sim is not None or self.emulator is not None

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        _close_all(self.servos, self.mocap, self.sim)

    def __enter__(self) -> RigHandle[_Servos, _Mocap]:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _close_all(servos: ServoArray | None, mocap: MocapSource | None, sim: SimRig | None) -> None:
    """Close each part that is open, best effort (the way out of a command or a failure)."""
    for part in (servos, mocap, sim):
        if part is not None:
            with contextlib.suppress(Exception):
                part.close()


def _sim_config(sim_config: SimConfig | str | Path | None, seed: int | None) -> SimConfig:
    from hsa_cli.sim.config import SimConfig, load_sim_config

    cfg = (
        sim_config
        if isinstance(sim_config, SimConfig)
        else load_sim_config(sim_config if isinstance(sim_config, str | Path) else None)
    )
    if seed is not None:
        if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
            raise InputError(f"--seed {seed!r}: expected a non-negative integer")
        cfg = cfg.replace(seed=seed)
    return cfg


class RigOptions(TypedDict, total=False):
    """The keywords of :func:`open_rig` other than ``rig`` and the two ``need_*``."""

    port: str | None
    mocap: str | None
    rig_flag: str | None
    clock: Clock | None
    sim_config: SimConfig | str | Path | None
    seed: int | None
    real_time: bool
    frames: str | None


@overload
def open_rig(
    *,
    rig: Rig,
    need_servos: Literal[True] = True,
    need_mocap: Literal[True] = True,
    **options: Unpack[RigOptions],
) -> RigHandle[ServoArray, MocapSource]: ...


@overload
def open_rig(  # type: ignore[overload-overlap]  # both True: the first overload's
    *,
    rig: Rig,
    need_servos: Literal[True] = True,
    need_mocap: bool,
    **options: Unpack[RigOptions],
) -> RigHandle[ServoArray, MocapSource | None]: ...


@overload
def open_rig(
    *,
    rig: Rig,
    need_servos: bool,
    need_mocap: Literal[True] = True,
    **options: Unpack[RigOptions],
) -> RigHandle[ServoArray | None, MocapSource]: ...


@overload
def open_rig(
    *, rig: Rig, need_servos: bool, need_mocap: bool, **options: Unpack[RigOptions]
) -> RigHandle[ServoArray | None, MocapSource | None]: ...


def open_rig(
    *,
    port: str | None = None,
    mocap: str | None = None,
    rig_flag: str | None = None,
    rig: Rig,
    clock: Clock | None = None,
    sim_config: SimConfig | str | Path | None = None,
    seed: int | None = None,
    real_time: bool = False,
    frames: str | None = None,
    need_servos: bool = True,
    need_mocap: bool = True,
) -> RigHandle[ServoArray | None, MocapSource | None]:
    """Open servos and/or motion capture for a command (see the module doc for the values).

    ``sim_config``: a SimConfig, a path to a sim TOML, or None (./configs/sim.toml or the
    built-in); ``seed`` overrides its seed; ``frames`` its rigid-body placement ("model" or
    "motive"). ``need_servos``/``need_mocap``: whether the command cannot run without that
    part (an InputError names the missing option); a part that is given is opened even when
    not needed (e.g. ``hsa log`` records servo states when a port is given).
    """
    if rig_flag is not None and rig_flag != "sim":
        raise InputError(f"--rig {rig_flag!r}: expected 'sim' (or give --port and --mocap)")
    if rig_flag == "sim":
        bad = []
        if port not in (None, "sim"):
            bad.append(f"--port {port}")
        if mocap not in (None, "sim"):
            bad.append(f"--mocap {mocap}")
        if bad:
            raise InputError(
                f"--rig sim drives both the servos and the motion capture of one "
                f"simulated rig; expected no {' or '.join(bad)} with it"
            )
    both_sim = rig_flag == "sim" or (port == "sim" and mocap == "sim")
    if not both_sim:
        if need_servos and port is None:
            raise InputError(
                "this command drives the servos: expected --port PORT (device "
                "path, pyserial URL or 'sim') or --rig sim"
            )
        if need_mocap and mocap is None:
            raise InputError(
                "this command needs motion capture: expected --mocap "
                "natnet://SERVER?... or 'sim', or --rig sim"
            )
        if mocap is not None and mocap != "sim" and mocap_source_opener(mocap) is None:
            raise InputError(f"--mocap {mocap!r}: expected natnet://SERVER?local=IP&... or 'sim'")
    hardware = (port is not None and port != "sim") or (mocap is not None and mocap != "sim")
    if clock is None:
        clock = RealClock() if hardware or real_time else FastClock()
    elif hardware and isinstance(clock, FastClock):
        raise InputError(
            "real hardware cannot run on the simulated fast clock; drop the fast "
            "clock or use --rig sim"
        )

    servos: ServoArray | None = None
    mocap_source: MocapSource | None = None
    sim: SimRig | None = None
    emulator: EmulatedDevice | None = None
    try:
        if both_sim:
            from hsa_cli.hardware.servos import open_servos
            from hsa_cli.sim.rig import SimRig

            sim = SimRig(rig, _sim_config(sim_config, seed), clock, frames=frames)
            servos = open_servos(sim.port_url, rig, clock)
            mocap_source = sim.mocap
            return RigHandle(servos, mocap_source, sim, clock, sim.emulator)
        if port is not None:
            from hsa_cli.hardware.servos import open_servos

            servos = open_servos(port, rig, clock)
            emulator = servos.emulator
        if mocap == "sim":
            from hsa_cli.sim.rig import SimRig

            sim = SimRig(rig, _sim_config(sim_config, seed), clock, frames=frames)
            mocap_source = sim.mocap
        elif mocap is not None:
            open_mocap = mocap_source_opener(mocap)
            assert open_mocap is not None  # checked above
            mocap_source = open_mocap(mocap, clock=clock)
        return RigHandle(servos, mocap_source, sim, clock, emulator)
    except BaseException:
        _close_all(servos, mocap_source, sim)
        raise
