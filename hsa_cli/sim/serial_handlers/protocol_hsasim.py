"""pyserial URL handler ``hsasim://NAME``: a serial port wired to a registered emulator.

Writes go straight into ``emulator.process``; its reply bytes wait in a receive buffer.
The emulator answers synchronously, so ``read`` never waits on the wall clock: bytes that
are not there now will never come (a dropped reply shows up at once as a short read, which
keeps tests on a virtual clock fast).
"""

from __future__ import annotations

import threading
import urllib.parse
from typing import TYPE_CHECKING

from serial.serialutil import PortNotOpenError, SerialBase, SerialException

if TYPE_CHECKING:
    from hsa_cli.protocols import EmulatedDevice


class Serial(SerialBase):
    """A pyserial port whose far end is a ``MaestroEmulator`` (any ``EmulatedDevice``)."""

    is_open: bool  # set by SerialBase.__init__ (pyserial has no type stubs)
    _emulator: EmulatedDevice

    def open(self) -> None:
        if self._port is None:
            raise SerialException("Port must be configured before it can be used.")
        if self.is_open:
            raise SerialException("Port is already open.")
        self._emulator = self.from_url(self.portstr)
        self._rx = bytearray()
        self._rx_lock = threading.Lock()
        self.is_open = True

    def from_url(self, url: str) -> EmulatedDevice:
        from hsa_cli.sim.serial_sim import lookup_emulator

        parts = urllib.parse.urlsplit(url)
        if parts.scheme != "hsasim":
            raise SerialException(f"expected a URL of the form hsasim://NAME, not {url!r}")
        return lookup_emulator(parts.netloc or parts.path.lstrip("/"))

    def close(self) -> None:
        self.is_open = False

    def _reconfigure_port(self) -> None:
        pass  # baud rate and framing mean nothing to an in-process link

    @property
    def in_waiting(self) -> int:
        if not self.is_open:
            raise PortNotOpenError()
        return len(self._rx)

    def read(self, size: int = 1) -> bytes:
        if not self.is_open:
            raise PortNotOpenError()
        if self._emulator.vanished and not self._rx:
            raise SerialException(
                "device reports readiness to read but returned no data "
                "(device disconnected or multiple access on port?)"
            )
        with self._rx_lock:
            out = bytes(self._rx[:size])
            del self._rx[:size]
        return out

    def write(self, data: bytes) -> int:
        if not self.is_open:
            raise PortNotOpenError()
        data = bytes(data)
        reply = self._emulator.process(data)  # raises SerialException when vanished
        with self._rx_lock:
            self._rx += reply
        return len(data)

    def flush(self) -> None:
        pass

    def reset_input_buffer(self) -> None:
        if not self.is_open:
            raise PortNotOpenError()
        with self._rx_lock:
            self._rx.clear()

    def reset_output_buffer(self) -> None:
        if not self.is_open:
            raise PortNotOpenError()

    @property
    def out_waiting(self) -> int:
        return 0

    def _update_break_state(self) -> None:
        pass

    def _update_rts_state(self) -> None:
        pass

    def _update_dtr_state(self) -> None:
        pass

    @property
    def cts(self) -> bool:
        return True

    @property
    def dsr(self) -> bool:
        return True

    @property
    def ri(self) -> bool:
        return False

    @property
    def cd(self) -> bool:
        return True
