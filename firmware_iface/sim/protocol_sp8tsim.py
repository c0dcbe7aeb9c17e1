"""pyserial URL handler ``sp8tsim://<name>``: the simulated SP8T switch without a pty.

pyserial finds this module through ``serial.protocol_handler_packages`` (the package
``sectormap.firmware_iface.sim`` is registered by :func:`register_url_handler`), so
``serial.serial_for_url("sp8tsim://node1")`` opens the switch of the simulated node named
``node1`` (or with that serial) and shares its state with that node's simulated
transceiver. The line is modelled like a real UART at the port's baud rate: written bytes
leave one after the other on the TX line (a command written while an earlier one is
still being sent waits for it), a command takes effect when its last byte has arrived,
and replies come back one after the other on the RX line. Read and write timeouts are
honoured.
"""

from __future__ import annotations

import threading
import time
import urllib.parse

import serial
from serial.serialutil import PortNotOpenError, SerialBase, SerialException

HANDLER_PACKAGE = "sectormap.firmware_iface.sim"
SCHEME = "sp8tsim"


def register_url_handler() -> None:
    """Make ``sp8tsim://`` URLs known to ``serial.serial_for_url`` (idempotent)."""
    if HANDLER_PACKAGE not in serial.protocol_handler_packages:
        serial.protocol_handler_packages.append(HANDLER_PACKAGE)


class Serial(SerialBase):
    """A pyserial port connected to a simulated switch model."""

    BAUDRATES = (9600, 19200, 38400, 57600, 115200, 230400, 460800, 921600)

    def __init__(self, *args, **kwargs) -> None:
        self._model = None
        self._cond = threading.Condition()
        self._rx = bytearray()  # replies readable now
        self._scheduled: list[tuple[float, bytes]] = []  # replies still on the wire
        self._line = b""
        self._line_model = True
        self._tx_free_at = 0.0  # monotonic s when the TX line has sent all written bytes
        self._rx_free_at = 0.0  # monotonic s when the RX line has delivered every reply
        super().__init__(*args, **kwargs)

    # --- open / close -------------------------------------------------------------------
    def open(self) -> None:
        if self.is_open:
            raise SerialException("Port is already open.")
        if self._port is None:
            raise SerialException("Port must be configured before it can be used.")
        self._model = self._lookup(self.portstr)
        if not self._model.plugged:
            raise SerialException(f"sp8tsim: {self.portstr} is unplugged")
        self._generation = self._model.generation
        self.is_open = True
        self.reset_input_buffer()

    def _lookup(self, url: str):
        parts = urllib.parse.urlsplit(url)
        if parts.scheme != SCHEME or not parts.netloc:
            raise SerialException(f"expected sp8tsim://<name>[?line=0], got {url!r}")
        for option, values in urllib.parse.parse_qs(parts.query, True).items():
            if option == "line":
                self._line_model = values[0] not in ("0", "false", "off")
            else:
                raise SerialException(f"sp8tsim: unknown option {option!r} in {url!r}")
        from sectormap.firmware_iface.sim.testbed import find_switch
        model = find_switch(parts.netloc)
        if model is None:
            raise SerialException(f"sp8tsim: no simulated switch named {parts.netloc!r}")
        return model

    def close(self) -> None:
        with self._cond:
            self.is_open = False
            self._cond.notify_all()
        super().close()

    def _reconfigure_port(self) -> None:
        if not (isinstance(self._baudrate, int) and 0 < self._baudrate < 2 ** 32):
            raise ValueError(f"invalid baudrate: {self._baudrate!r}")

    # --- data ---------------------------------------------------------------------------
    def _check_plugged(self) -> None:
        """A port whose switch was unplugged fails like a vanished USB-serial adapter."""
        if not self.is_open:
            raise PortNotOpenError()
        if self._model.generation != self._generation or not self._model.plugged:
            raise SerialException(f"sp8tsim: {self.portstr}: device disconnected")

    def _wire_time_s(self, n_bytes: int) -> float:
        return 10.0 * n_bytes / self._baudrate if self._line_model else 0.0

    def _promote(self, now: float) -> float | None:
        """Move arrived replies to the receive buffer; return the next arrival time."""
        while self._scheduled and self._scheduled[0][0] <= now:
            self._rx += self._scheduled.pop(0)[1]
        return self._scheduled[0][0] if self._scheduled else None

    @property
    def in_waiting(self) -> int:
        self._check_plugged()
        with self._cond:
            self._promote(time.monotonic())
            return len(self._rx)

    def read(self, size: int = 1) -> bytes:
        self._check_plugged()
        deadline = None if self._timeout is None else time.monotonic() + self._timeout
        with self._cond:
            while True:
                now = time.monotonic()
                next_arrival = self._promote(now)
                if len(self._rx) >= size or not self.is_open:
                    break
                if self._model.generation != self._generation:
                    raise SerialException(f"sp8tsim: {self.portstr}: device disconnected")
                if deadline is not None and now >= deadline:
                    break
                waits = [t - now for t in (deadline, next_arrival) if t is not None]
                self._cond.wait(max(0.0, min(waits)) if waits else None)
            data = bytes(self._rx[:size])
            del self._rx[:size]
        return data

    def write(self, data) -> int:
        """Queue ``data`` on the modelled TX line; each complete command line reaches the
        switch when its last byte has been sent (after everything written before it), and
        its reply follows on the RX line after the replies before it."""
        self._check_plugged()
        data = bytes(data)
        now = time.monotonic()
        tx_start = max(now, self._tx_free_at)
        self._tx_free_at = tx_start + self._wire_time_s(len(data))
        pending = self._line
        buf = pending + data
        pos = 0
        while True:
            cuts = [i for i in (buf.find(b"\r", pos), buf.find(b"\n", pos)) if i >= 0]
            if not cuts:
                break
            cut = min(cuts)
            line = buf[pos:cut]
            pos = cut + 1
            # the line's last byte is byte (cut - len(pending)) of this write
            arrived = tx_start + self._wire_time_s(max(0, cut - len(pending)) + 1)
            reply, delay_s = self._model.answer(line, at_s=arrived if self._line_model
                                                else None)
            if reply:
                with self._cond:
                    start = max(arrived + delay_s, self._rx_free_at)
                    self._rx_free_at = start + self._wire_time_s(len(reply))
                    self._scheduled.append((self._rx_free_at, reply))
                    self._cond.notify_all()
        self._line = buf[pos:]
        return len(data)

    def flush(self) -> None:
        """Wait until the written bytes are on the wire (the line model's send time)."""
        wait_s = self._tx_free_at - time.monotonic()
        if wait_s > 0:
            time.sleep(wait_s)

    def reset_input_buffer(self) -> None:
        self._check_plugged()
        with self._cond:
            self._promote(time.monotonic())
            self._rx.clear()

    def reset_output_buffer(self) -> None:
        if not self.is_open:
            raise PortNotOpenError()
        self._line = b""

    @property
    def out_waiting(self) -> int:
        return 0

    def _update_rts_state(self) -> None:
        pass

    def _update_dtr_state(self) -> None:
        pass

    def _update_break_state(self) -> None:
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


__all__ = ["SCHEME", "Serial", "register_url_handler"]
