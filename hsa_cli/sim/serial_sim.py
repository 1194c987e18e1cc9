"""Make a Maestro emulator reachable by the real, unchanged driver.

Two ways:

* ``register_emulator(emulator) -> "hsasim://NAME"``: a pyserial URL protocol handler (the
  package ``hsa_cli.sim.serial_handlers`` is added to ``serial.protocol_handler_packages``
  when this module is imported), so ``serial.serial_for_url(url)`` - and therefore
  ``Maestro(url)`` - talks to the emulator in-process. ``--port sim`` uses this.
* ``PtyBridge(emulator)``: a pseudo-terminal; ``bridge.port`` (e.g. ``/dev/pts/5``) is a
  device path any pyserial program, in this process or another, can open. A thread pumps
  bytes between the master side and the emulator. End-to-end tests and ``hsa sim serve``
  use this.
"""

from __future__ import annotations

import contextlib
import itertools
import os
import select
import threading
import tty
from typing import Any

import serial

HANDLER_PACKAGE = "hsa_cli.sim.serial_handlers"
if HANDLER_PACKAGE not in serial.protocol_handler_packages:
    serial.protocol_handler_packages.append(HANDLER_PACKAGE)

_registry: dict[str, Any] = {}
_registry_lock = threading.Lock()
_names = itertools.count(1)


def register_emulator(emulator: Any, name: str | None = None) -> str:
    """Register ``emulator`` under ``name`` (default: a fresh ``maestroN``); return its URL."""
    with _registry_lock:
        if name is None:
            name = f"maestro{next(_names)}"
            while name in _registry:
                name = f"maestro{next(_names)}"
        _registry[name] = emulator
    return f"hsasim://{name}"


def unregister_emulator(url_or_name: str) -> None:
    name = url_or_name.removeprefix("hsasim://")
    with _registry_lock:
        _registry.pop(name, None)


def lookup_emulator(name: str) -> Any:
    with _registry_lock:
        emulator = _registry.get(name)
    if emulator is None:
        raise serial.SerialException(
            f"no simulated Maestro registered as hsasim://{name} (register_emulator first)"
        )
    return emulator


class PtyBridge:
    """A pseudo-terminal whose slave path (``port``) is served by ``emulator``.

    The bridge holds the slave open itself so clients may open and close it repeatedly.
    If the emulator vanishes, the master side is closed and clients see an I/O error.
    """

    def __init__(self, emulator: Any) -> None:
        self.emulator = emulator
        self._master, self._slave = os.openpty()
        tty.setraw(self._slave)  # no echo, no line editing: bytes pass as they are
        self.port = os.ttyname(self._slave)
        self._wake_r, self._wake_w = os.pipe()
        self._stop = threading.Event()
        self.error: BaseException | None = None
        self._thread = threading.Thread(
            target=self._pump, name=f"pty-bridge {self.port}", daemon=True
        )
        self._thread.start()

    def _pump(self) -> None:
        try:
            while not self._stop.is_set():
                ready, _, _ = select.select([self._master, self._wake_r], [], [], 0.5)
                if self._wake_r in ready or self._stop.is_set():
                    break
                if self._master not in ready:
                    continue
                try:
                    data = os.read(self._master, 4096)
                except OSError:
                    break
                if not data:
                    break
                try:
                    reply = self.emulator.process(data)
                except serial.SerialException as exc:  # the emulated port vanished
                    self.error = exc
                    self._close_master()
                    break
                if reply:
                    os.write(self._master, reply)
        except BaseException as exc:  # keep the failure for the owner to see
            self.error = exc

    def _close_master(self) -> None:
        if self._master >= 0:
            with contextlib.suppress(OSError):
                os.close(self._master)
            self._master = -1

    def close(self) -> None:
        if self._stop.is_set():
            return
        self._stop.set()
        os.write(self._wake_w, b"x")
        self._thread.join(timeout=2.0)
        self._close_master()
        for fd in (self._slave, self._wake_r, self._wake_w):
            with contextlib.suppress(OSError):
                os.close(fd)

    def __enter__(self) -> PtyBridge:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def open_emulated_port(port: str, rig: Any, clock: Any) -> tuple[str, Any]:
    """The ``sim`` servo back-end (registered in ``hsa_cli.backends.SERVO_PORTS``): a fresh
    in-process Maestro emulator for ``rig`` on ``clock``, with the rig's servos at home.

    Returns the ``hsasim://`` URL the real driver opens and the emulator (kept on the
    ServoArray as ``.emulator`` for fault injection and tests).
    """
    from hsa_cli.hardware.servos import sim_home_us
    from hsa_cli.sim.maestro_emulator import MaestroEmulator

    n = max(12, max(rig.channels) + 1)
    emulator = MaestroEmulator(
        clock,
        n_channels=n,
        device_number=rig.maestro_device_number,
        crc=rig.maestro_crc,
        home_us=sim_home_us(rig, n),
    )
    return register_emulator(emulator), emulator
