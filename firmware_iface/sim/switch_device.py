"""The SP8T switch firmware, simulated: a command model and a real pty that serves it.

:class:`SwitchModel` holds the switch state (the selected port) and answers the
Mini-Circuits-compatible ASCII commands of docs/protocol.md section 2. The simulated
transceiver of the same node reads :meth:`SwitchModel.selected_sector` when a capture is
triggered, so the RF port the samples come from is whatever the switch really selected.

:class:`PtySwitch` puts the model behind a pseudo-terminal (``os.openpty``): a thread
reads command lines from the master side and writes the replies, and the host opens
``PtySwitch.port`` (the slave's ``/dev/pts/N``) with pyserial like any serial port. The
``sp8tsim://`` pyserial URL handler (:mod:`.protocol_sp8tsim`) serves the same model
without a pty.
"""

from __future__ import annotations

import logging
import os
import select
import threading
import time
import tty
from collections import deque

from sectormap.firmware_iface import base as k
from sectormap.firmware_iface import protocol as p
from sectormap.firmware_iface.sim.faults import FaultPlan, replug_after

log = logging.getLogger(__name__)

SWITCH_MODEL_NAME = "RC-1SP8T-A18"  # model string the simulated unit reports
GARBAGE_REPLY = b"\x8f?\xfe#~"  # what a disturbed line looks like to the host
PTY_POLL_S = 0.05  # how often the pty thread looks at its stop flag
HISTORY_LENGTH = 4096  # switch events kept for inspection (monotonic time, port)
DEFAULT_LATE_REPLY_S = 0.5  # switch_late_reply fault: reply this much late (> host timeout)
DEFAULT_REPLUG_S = 0.2  # switch_unplug fault: back after this long (None: stays away)


class SwitchModel:
    """State and command handling of one simulated SP8T switch (thread-safe).

    ``baudrate`` models the serial line: a reply is held back for the time the command and
    the reply take on the wire at 10 bits a byte, so a switch round trip costs what it costs
    on a real 115200 Bd line, and a set takes effect when its command has arrived
    (``answer(at_s=…)``). ``baudrate=None`` answers at once.
    """

    def __init__(self, serial: str, *, faults: FaultPlan | None = None,
                 baudrate: int | None = p.SWITCH_BAUDRATE, model: str = SWITCH_MODEL_NAME,
                 initial_port: int = p.SWITCH_ALL_OFF) -> None:
        self.serial = serial
        self.model = model
        self.faults = faults if faults is not None else FaultPlan()
        self.baudrate = baudrate
        self._lock = threading.Lock()
        self._port = initial_port
        self._pending: deque[tuple[float, int]] = deque()  # (effective time, port) of sets
        self.commands = 0
        self.switches = 0
        self.history: deque[tuple[float, int]] = deque(maxlen=HISTORY_LENGTH)  # (t, port)
        #: every transport serving this model drops its port or connection when this
        #: changes (an unplug) and serves again while ``plugged``
        self.generation = 0
        self.plugged = True
        self._plug_changed = threading.Condition(self._lock)

    # --- unplug / replug ----------------------------------------------------------------
    def unplug(self, replug_after_s: float | None = DEFAULT_REPLUG_S) -> None:
        """Vanish (every port and connection to it fails); back after ``replug_after_s``."""
        with self._lock:
            self.plugged = False
            self.generation += 1
            self._plug_changed.notify_all()
        log.debug("switch %s unplugged (back after %s s)", self.serial, replug_after_s)
        replug_after(replug_after_s, self.replug)

    def replug(self) -> None:
        with self._lock:
            self.plugged = True
            self._plug_changed.notify_all()
        log.debug("switch %s replugged", self.serial)

    def wait_plugged(self, timeout_s: float) -> bool:
        """Wait until the switch is plugged in (``True``) or ``timeout_s`` has passed."""
        with self._lock:
            return self._plug_changed.wait_for(lambda: self.plugged, timeout_s)

    @property
    def port(self) -> int:
        """The selected RF port, 1..8, or 0 when all are off (now)."""
        with self._lock:
            self._apply_pending(time.monotonic())
            return self._port

    def selected_sector(self) -> int | None:
        """The sector whose antenna is connected now (``None`` when all ports are off)."""
        return p.port_to_sector(self.port)

    def line_time_s(self, n_bytes: int) -> float:
        """Time ``n_bytes`` take on the serial line, in seconds (0 without a line model)."""
        return 0.0 if not self.baudrate else 10.0 * n_bytes / self.baudrate

    def _apply_pending(self, t: float) -> None:
        """Carry out the sets whose command has fully arrived by time ``t`` (lock held)."""
        while self._pending and self._pending[0][0] <= t:
            self._port = self._pending.popleft()[1]

    def handle_line(self, line: bytes, *, at_s: float | None = None) -> bytes | None:
        """Execute one command line (without EOL); return the reply bytes or ``None``.

        See :meth:`answer` for ``at_s``; a late reply's delay is dropped here.
        """
        return self.answer(line, at_s=at_s)[0]

    def answer(self, line: bytes, *, at_s: float | None = None) -> tuple[bytes | None, float]:
        """Execute one command line; return ``(reply bytes or None, extra delay in s)``.

        ``at_s`` (monotonic s) is when the command's last byte reaches the switch; a set
        takes effect then (default: now), and a query answers with the port selected then.
        Commands of one line must come in arrival order. The extra delay is that of a
        ``switch_late_reply`` fault: the transport sends the reply that much later.
        """
        text = line.decode("ascii", errors="replace").strip()
        if not text:
            return None, 0.0  # a bare EOL (the host's resynchronisation) is ignored
        if not self.plugged:
            return None, 0.0
        kind = self._command_kind(text)
        fault = self.faults.check("switch", command=kind)
        if fault is not None and fault.kind == "switch_unplug":
            self.unplug(fault.params.get("replug_after_s", DEFAULT_REPLUG_S))
            return None, 0.0
        with self._lock:
            now = time.monotonic()
            at = now if at_s is None else max(at_s, now)
            self._apply_pending(now)
            self.commands += 1
            reply = self._execute(text, fault, at)
        if fault is not None and fault.kind == "switch_no_reply":
            return None, 0.0
        if fault is not None and fault.kind == "switch_garbage":
            return bytes(fault.params.get("garbage", GARBAGE_REPLY)) + p.SWITCH_EOL, 0.0
        delay_s = 0.0
        if fault is not None and fault.kind == "switch_late_reply":
            delay_s = float(fault.params.get("delay_s", DEFAULT_LATE_REPLY_S))
        return reply.encode("ascii") + p.SWITCH_EOL, delay_s

    @staticmethod
    def _normal(text: str) -> str:
        """Upper case; ``:MN?``/``:SN?`` are ``MN?``/``SN?`` (SCPI's optional root colon)."""
        upper = text.upper()
        return upper[1:] if upper in (":" + p.SWITCH_MODEL_QUERY,
                                      ":" + p.SWITCH_SERIAL_QUERY) else upper

    @classmethod
    def _command_kind(cls, text: str) -> str | None:
        upper = cls._normal(text)
        if upper.startswith(":SP8T:STATE:"):
            return "set"
        if upper == p.SWITCH_QUERY:
            return "query"
        if upper in (p.SWITCH_MODEL_QUERY, p.SWITCH_SERIAL_QUERY):
            return "info"
        return None

    def _port_at(self, t: float) -> int:
        """The port selected at time ``t`` given the sets still on their way (lock held)."""
        port = self._port
        for when, pending_port in self._pending:
            if when <= t:
                port = pending_port
        return port

    def _execute(self, text: str, fault, at: float) -> str:
        upper = self._normal(text)
        if upper.startswith(":SP8T:STATE:"):
            try:
                port = int(upper.rsplit(":", 1)[1])
            except ValueError:
                return p.SWITCH_NAK
            if not 0 <= port <= k.N_SECTORS:
                return p.SWITCH_NAK
            if fault is not None and fault.kind == "switch_wrong_state":
                wrong = fault.params.get("port")
                port = int(wrong) if wrong is not None else port % k.N_SECTORS + 1
            if at <= time.monotonic():
                self._port = port
            else:
                self._pending.append((at, port))
            self.switches += 1
            self.history.append((at, port))
            return p.SWITCH_ACK
        if upper == p.SWITCH_QUERY:
            return str(self._port_at(at))
        if upper == p.SWITCH_MODEL_QUERY:
            return f"MN={self.model}"
        if upper == p.SWITCH_SERIAL_QUERY:
            return f"SN={self.serial}"
        return p.SWITCH_NAK


class PtySwitch:
    """A :class:`SwitchModel` served on a real pseudo-terminal by a background thread.

    Use as a context manager or call :meth:`close`; ``port`` is the path to open. With
    ``link`` (a path for a symbolic link, like udev's ``/dev/serial/by-id/…``) ``port`` is
    that link: an unplugged switch closes its pty (the host's port fails), and on replug a
    new pty appears and the link points at it, so the host reopens the same path.
    """

    def __init__(self, model: SwitchModel, *, link: str | None = None) -> None:
        self.model = model
        self.link = link
        self._master = self._slave = -1
        self.pty_path = ""
        self._open_pty()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._serve, name=f"pty-switch-{model.serial}",
                                        daemon=True)
        self._thread.start()

    @property
    def port(self) -> str:
        return self.link or self.pty_path

    def _open_pty(self) -> None:
        self._generation = self.model.generation
        self._master, self._slave = os.openpty()
        tty.setraw(self._slave)  # no echo, no line discipline: bytes as on a real UART
        self.pty_path = os.ttyname(self._slave)
        if self.link:
            tmp = f"{self.link}.new"
            if os.path.lexists(tmp):
                os.unlink(tmp)
            os.symlink(self.pty_path, tmp)
            os.replace(tmp, self.link)

    def _close_pty(self) -> None:
        for fd in (self._master, self._slave):
            if fd >= 0:
                try:
                    os.close(fd)
                except OSError:
                    pass
        self._master = self._slave = -1

    def __enter__(self) -> PtySwitch:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self, timeout_s: float = 2.0) -> None:
        """Stop the thread (joined within ``timeout_s``) and close both pty ends."""
        self._stop.set()
        self._thread.join(timeout_s)
        self._close_pty()
        if self.link and os.path.lexists(self.link):
            os.unlink(self.link)

    def _serve(self) -> None:
        pending = b""
        while not self._stop.is_set():
            if self.model.generation != self._generation:  # unplugged: the pty goes away
                self._close_pty()
                pending = b""
                while not self._stop.is_set() and not self.model.wait_plugged(PTY_POLL_S):
                    pass
                if self._stop.is_set():
                    return
                self._open_pty()
                continue
            try:
                ready, _, _ = select.select([self._master], [], [], PTY_POLL_S)
                if not ready:
                    continue
                chunk = os.read(self._master, 4096)
            except OSError:
                if self.model.generation != self._generation:
                    continue
                return  # closed under us
            if not chunk:
                return
            pending += chunk
            while True:
                cut = _find_eol(pending)
                if cut < 0:
                    break
                line, pending = pending[:cut], pending[cut + 1:]
                self._answer(line)

    def _answer(self, line: bytes) -> None:
        # the command's bytes are still on the modelled line: it takes effect when they end
        arrived = time.monotonic() + self.model.line_time_s(len(line) + len(p.SWITCH_EOL))
        reply, delay_s = self.model.answer(line, at_s=arrived)
        reply_at = arrived + delay_s + self.model.line_time_s(len(reply) if reply else 0)
        wait_s = reply_at - time.monotonic()
        if wait_s > 0:
            time.sleep(wait_s)
        if reply and self.model.generation == self._generation:
            try:
                os.write(self._master, reply)
            except OSError:
                log.debug("pty switch %s: reply lost, pty closed", self.model.serial)


def _find_eol(buf: bytes) -> int:
    """Index of the first CR or LF in ``buf``, -1 when there is none."""
    idx = [i for i in (buf.find(b"\r"), buf.find(b"\n")) if i >= 0]
    return min(idx) if idx else -1
