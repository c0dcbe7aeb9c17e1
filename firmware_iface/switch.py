"""Host driver of the SP8T sector switch, docs/protocol.md section 2.

:class:`SectorSwitch` opens the switch at any address :func:`.switch_links.open_link`
knows — a pyserial path or URL (``/dev/ttyUSB0``, ``socket://host:port``,
``sp8tsim://node1``), a Mini-Circuits USB model (``mcl-usb:serial=…``, ``mcl-sim:serial=…``
for the simulated bus), an Ethernet model by ``http://HOST`` or ``telnet://HOST[:PORT]`` —
and selects sectors with acknowledged commands: a set is done when the switch has answered
``1`` (never a fixed sleep), then optionally read back.

Every wait has a window: :attr:`SectorSwitch.timeout_s` for a reply, :attr:`resync_s` for
a resynchronisation. A lost reply or garbage leaves the line *unsynchronised*: before the
next command the driver sends the link's marker query and discards everything until the
marker's reply (the switch answers in order), so a late reply to an abandoned command is
never read as the answer to the next one. Each attempt of an operation fails at most one
window; an operation makes ``retries + 1`` attempts, and ``fault_budget`` (set by a node
for one sweep) caps the failed windows across operations. After the last attempt a typed
error names what was asked for and what was seen. A vanished port or connection raises
:class:`DeviceDisconnectedError`; :meth:`SectorSwitch.reconnect` opens it again.
"""

from __future__ import annotations

import logging
import time
from collections import Counter
from collections.abc import Callable

from sectormap.firmware_iface import base as k
from sectormap.firmware_iface import protocol as p
from sectormap.firmware_iface.base import ConfigError
from sectormap.firmware_iface.errors import (
    DeviceDisconnectedError,
    DeviceNotFoundError,
    DeviceTimeoutError,
    ProtocolError,
    SwitchStateError,
)
from sectormap.firmware_iface.switch_links import SwitchLink, open_link

log = logging.getLogger(__name__)

DEFAULT_SWITCH_TIMEOUT_S = 0.2  # one command's reply (a 115200 Bd round trip is ~2 ms)
DEFAULT_SWITCH_RETRIES = 3
# A resynchronisation waits this many reply timeouts for the marker's reply: room for a
# reply still on its way ahead of it.
RESYNC_TIMEOUTS = 2
DEFAULT_RECONNECT_TIMEOUT_S = 5.0
RECONNECT_POLL_S = 0.05

COUNTER_NAMES = ("commands", "sets", "timeouts", "garbage", "naks", "mismatches", "retries",
                 "resyncs", "resync_failures", "late_bytes", "abandoned", "disconnects",
                 "reconnects")

#: ``on_wait(kind, window_s)``: called before every wait for the switch, ``kind`` ``"reply"``
#: (window ``timeout_s``) or ``"resync"`` (window ``resync_s``)
WaitHook = Callable[[str, float], None]


class _NoReply(Exception):
    pass


class _Garbage(Exception):
    pass


def worst_case_wait_s(timeout_s: float = DEFAULT_SWITCH_TIMEOUT_S,
                      retries: int = DEFAULT_SWITCH_RETRIES, *, verify: bool = True,
                      resync_timeouts: int = RESYNC_TIMEOUTS) -> float:
    """The longest one operation (a set with read-back) can wait before its typed error:
    ``retries + 1`` attempts, each at most a resynchronisation and its command windows."""
    commands = 2 if verify else 1
    return (retries + 1) * (resync_timeouts * timeout_s + commands * timeout_s)


class SectorSwitch:
    """An opened SP8T switch. ``verify`` reads every set back (default on)."""

    def __init__(self, link: SwitchLink, url: str, *, retries: int = DEFAULT_SWITCH_RETRIES,
                 verify: bool = True, timeout_s: float = DEFAULT_SWITCH_TIMEOUT_S) -> None:
        if not (isinstance(retries, int) and retries >= 0):
            raise ConfigError(f"switch retries must be an integer >= 0, got {retries!r}",
                              key="retries", value=retries)
        if not timeout_s > 0:
            raise ConfigError(f"switch timeout_s must be > 0, got {timeout_s!r}",
                              key="timeout_s", value=timeout_s)
        self._link = link
        self.url = url
        self.retries = retries
        self.verify = verify
        self.timeout_s = timeout_s
        self.resync_s = RESYNC_TIMEOUTS * timeout_s
        self.counters: Counter[str] = Counter({name: 0 for name in COUNTER_NAMES})
        #: failed windows still allowed (``None``: no limit); a node sets it per sweep
        self.fault_budget: int | None = None
        self.on_wait: WaitHook | None = None
        self._sector: int | None = None
        self._pending_set: tuple[int, int] | None = None  # (sector, epoch)
        self._set_reply: str | None = None  # a pending set's reply, read with a read-back
        self._readback: tuple[int | None, int] | None = None  # (expected sector, epoch)
        self._synced = link.bound_replies  # the line's state is unknown when opened
        self._epoch = 0  # +1 at every loss of synchronisation

    @classmethod
    def open(cls, url: str, *, baudrate: int = p.SWITCH_BAUDRATE,
             timeout_s: float = DEFAULT_SWITCH_TIMEOUT_S, retries: int = DEFAULT_SWITCH_RETRIES,
             verify: bool = True) -> SectorSwitch:
        """Open the switch at ``url`` (any address form; ``baudrate`` for serial lines)."""
        if not timeout_s > 0:
            raise ConfigError(f"switch timeout_s must be > 0, got {timeout_s!r}",
                              key="timeout_s", value=timeout_s)
        link = open_link(url, baudrate=baudrate, write_timeout_s=timeout_s)
        try:
            return cls(link, url, retries=retries, verify=verify, timeout_s=timeout_s)
        except BaseException:
            link.close()
            raise

    def __enter__(self) -> SectorSwitch:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        self._link.close()

    @property
    def link(self) -> SwitchLink:
        """The transport (:mod:`.switch_links`)."""
        return self._link

    @property
    def sector(self) -> int | None:
        """The sector last selected and (with ``verify``) confirmed, else ``None``."""
        return self._sector

    @property
    def synced(self) -> bool:
        """No reply of an abandoned command can still be on its way."""
        return self._synced

    def worst_case_wait_s(self, *, verify: bool | None = None) -> float:
        """:func:`worst_case_wait_s` of this switch's settings."""
        return worst_case_wait_s(self.timeout_s, self.retries,
                                 verify=self.verify if verify is None else verify)

    # --- reconnect --------------------------------------------------------------------
    def reconnect(self, timeout_s: float = DEFAULT_RECONNECT_TIMEOUT_S) -> None:
        """Open the vanished port or connection again, polling until ``timeout_s``.

        The position is unknown afterwards (``sector`` is ``None``) and the next command
        resynchronises first. :class:`DeviceDisconnectedError` if it does not come back.
        """
        self._link.close()
        self._drop_state()
        deadline = time.monotonic() + timeout_s
        budget, self.fault_budget = self.fault_budget, None  # waiting here is not a fault
        try:
            while True:
                try:
                    self._link.reopen()
                    if self._resync():  # it answers again, on a clean line
                        break
                    problem: Exception = DeviceTimeoutError("no answer to the "
                                                            "resynchronisation")
                except (DeviceNotFoundError, DeviceDisconnectedError) as exc:
                    problem = exc
                self._link.close()
                self._drop_state()
                if time.monotonic() >= deadline:
                    raise DeviceDisconnectedError(f"switch {self.url}: did not come back "
                                                  f"within {timeout_s:.2f} s: {problem}",
                                                  device=self.url) from problem
                time.sleep(RECONNECT_POLL_S)
        finally:
            self.fault_budget = budget
        self.counters["reconnects"] += 1
        log.info("switch %s: reconnected", self.url)

    def _drop_state(self) -> None:
        self._sector = None
        self._pending_set = None
        self._set_reply = None
        self._readback = None
        self._desync()
        self._synced = self._link.bound_replies

    def _lost(self, exc: DeviceDisconnectedError) -> DeviceDisconnectedError:
        self.counters["disconnects"] += 1
        self._drop_state()
        return exc

    # --- waiting ----------------------------------------------------------------------
    def _notify(self, kind: str, window_s: float) -> None:
        if self.on_wait is not None:
            self.on_wait(kind, window_s)

    def _fault(self) -> None:
        if self.fault_budget is not None:
            self.fault_budget = max(0, self.fault_budget - 1)

    @property
    def budget_exhausted(self) -> bool:
        return self.fault_budget == 0

    def _desync(self) -> None:
        if not self._link.bound_replies:
            self._synced = False
            self._epoch += 1

    def _send(self, command: str) -> None:
        self.counters["commands"] += 1
        try:
            self._link.send(command)
        except DeviceDisconnectedError as exc:
            raise self._lost(exc) from exc

    def _recv(self, window_s: float, start: float):
        left = window_s - (time.monotonic() - start)
        try:
            return self._link.recv(max(0.0, left))
        except DeviceDisconnectedError as exc:
            raise self._lost(exc) from exc

    def _wait_reply(self, what: str, valid: Callable[[str], bool], *,
                    marker_ok: bool = False) -> str:
        """The reply to the command just sent (or the oldest one in flight), within
        ``timeout_s``; stray marker replies are dropped. :class:`_NoReply` or
        :class:`_Garbage` (the line is then unsynchronised)."""
        self._notify("reply", self.timeout_s)
        start = time.monotonic()
        while True:
            reply = self._recv(self.timeout_s, start)
            if reply is None:
                self._desync()
                raise _NoReply(f"no reply to {what}")
            if reply.marker and not marker_ok:
                self.counters["late_bytes"] += len(reply.raw)
                continue
            if reply.text is None or not valid(reply.text):
                self._desync()
                raise _Garbage(f"{what} answered {reply.raw!r}")
            return reply.text

    def _resync(self) -> bool:
        """Send the marker and drop everything up to its reply (within ``resync_s``).

        On failure :attr:`_resync_problem` says why: no reply, or only garbage."""
        self._resync_problem: Exception = _NoReply("no answer to the resynchronisation")
        if self._link.bound_replies:
            self._synced = True
            return True
        self.counters["resyncs"] += 1
        try:
            self.counters["late_bytes"] += self._link.discard_input()
            self._link.send_marker()
        except DeviceDisconnectedError as exc:
            raise self._lost(exc) from exc
        self._notify("resync", self.resync_s)
        start = time.monotonic()
        while True:
            reply = self._recv(self.resync_s, start)
            if reply is None:
                self.counters["resync_failures"] += 1
                self._fault()
                return False
            if reply.marker:
                self._synced = True
                return True
            if reply.text is None:
                self.counters["garbage"] += 1
                self._resync_problem = _Garbage(f"the resynchronisation answered "
                                                f"{reply.raw!r}")
            self.counters["late_bytes"] += len(reply.raw)

    def _ensure_synced(self, what: str) -> None:
        """For a command sent without waiting: resynchronise first if needed."""
        if not self._synced and not self._resync():
            raise DeviceTimeoutError(f"switch {self.url}: {what}: no answer to the "
                                     f"resynchronisation", device=self.url)

    # --- operations with retries --------------------------------------------------------
    def _transact(self, command: str, what: str, valid: Callable[[str], bool], *,
                  marker_ok: bool = False) -> str:
        self._send(command)
        return self._wait_reply(what, valid, marker_ok=marker_ok)

    def _retrying(self, what: str, attempt_fn):
        last: Exception | None = None
        tries = 0
        for attempt in range(self.retries + 1):
            if attempt:
                self.counters["retries"] += 1
            tries += 1
            if not self._synced and not self._resync():
                last = self._resync_problem
            else:
                try:
                    return attempt_fn()
                except _NoReply as exc:
                    self.counters["timeouts"] += 1
                    self._fault()
                    last = exc
                except _Garbage as exc:
                    self.counters["garbage"] += 1
                    self._fault()
                    last = exc
                except SwitchStateError as exc:
                    last = exc
            if self.budget_exhausted:
                break
        limit = " (the sweep's switch fault limit is reached)" if self.budget_exhausted else ""
        if isinstance(last, _NoReply):
            raise DeviceTimeoutError(f"switch {self.url}: {what}: {last} after {tries} "
                                     f"attempt(s){limit}", device=self.url) from last
        if isinstance(last, _Garbage):
            raise ProtocolError(f"switch {self.url}: {what}: {last} after {tries} "
                                f"attempt(s){limit}", device=self.url) from last
        raise SwitchStateError(f"switch {self.url}: {what}: {last} after {tries} attempt(s)"
                               f"{limit}", device=self.url) from last

    def _one_attempt(self, what: str, fn):
        """Run ``fn`` once (a reply read for a command sent earlier) with typed errors."""
        try:
            return fn()
        except _NoReply as exc:
            self.counters["timeouts"] += 1
            self._fault()
            raise DeviceTimeoutError(f"switch {self.url}: {exc}", device=self.url) from exc
        except _Garbage as exc:
            self.counters["garbage"] += 1
            self._fault()
            raise ProtocolError(f"switch {self.url}: {exc}", device=self.url) from exc

    def _query_port(self) -> int:
        return int(self._transact(p.SWITCH_QUERY, "the state query", _is_port))

    # --- commands ---------------------------------------------------------------------
    def set_sector(self, sector: int, *, verify: bool | None = None) -> None:
        """Select ``sector`` (0..7 -> port 1..8); acknowledged and, with ``verify``
        (default: the switch's ``verify``), read back.

        Raises :class:`SwitchStateError` when the switch refuses or reads back another port
        on every attempt, :class:`DeviceTimeoutError` when it never answers.
        """
        if not (isinstance(sector, int) and 0 <= sector < k.N_SECTORS):
            raise ConfigError(f"sector must be 0..{k.N_SECTORS - 1}, got {sector!r}",
                              key="sector", value=sector)
        port = p.sector_to_port(sector)
        verify = self.verify if verify is None else verify
        self.abandon_set()
        self._sector = None

        def attempt() -> None:
            reply = self._transact(p.SWITCH_SET.format(port=port), f"the set of port {port}",
                                   lambda r: r in (p.SWITCH_ACK, p.SWITCH_NAK))
            if reply == p.SWITCH_NAK:
                self.counters["naks"] += 1
                raise SwitchStateError(f"port {port} (sector {sector}) refused")
            if verify:
                seen = self._query_port()
                if seen != port:
                    self.counters["mismatches"] += 1
                    raise SwitchStateError(f"asked for port {port} (sector {sector}), read "
                                           f"back port {seen}")

        self._retrying(f"select sector {sector}", attempt)
        self.counters["sets"] += 1
        self._sector = sector

    def begin_readback(self) -> None:
        """Send the state query without waiting: the reply is read by :meth:`end_readback`.

        Lets the host read the switch back while a capture runs instead of before it.
        """
        self._ensure_synced("the state query")
        self._send(p.SWITCH_QUERY)
        self._readback = (self._sector, self._epoch)

    def end_readback(self) -> int | None:
        """The sector the query of :meth:`begin_readback` read back.

        One attempt (the caller redoes the capture on failure): :class:`DeviceTimeoutError`
        without a reply, :class:`ProtocolError` for garbage; both leave the line to be
        resynchronised before the next command.
        """
        readback, self._readback = self._readback, None
        if readback is None:
            raise SwitchStateError(f"switch {self.url}: no read-back in flight",
                                   device=self.url)
        expected, epoch = readback
        if epoch != self._epoch:  # its reply went with an earlier loss of synchronisation
            self.counters["abandoned"] += 1
            raise DeviceTimeoutError(f"switch {self.url}: the state query was abandoned",
                                     device=self.url)
        pending = self._pending_set
        if pending is not None and pending[1] == self._epoch and not self._link.bound_replies:
            # a set went after the query: read both replies. With one reply only, the
            # other was lost: a port other than 0/1 can only be the query's (the set is
            # then lost), but a "0" or "1" could be either's, so both are given up.
            def both() -> str:
                first = self._wait_reply("the state query", _is_port)
                try:
                    self._set_reply = self._wait_reply(
                        f"the set of sector {pending[0]}",
                        lambda r: r in (p.SWITCH_ACK, p.SWITCH_NAK))
                except _NoReply as exc:
                    if first in (p.SWITCH_ACK, p.SWITCH_NAK):
                        raise _NoReply(f"{exc}: the one reply {first!r} could be the "
                                       f"set's") from exc
                    self.counters["timeouts"] += 1  # the set's loss; end_set says so
                    self._fault()
                return first
            port = int(self._one_attempt("the state query", both))
        else:
            port = int(self._one_attempt("the state query",
                                         lambda: self._wait_reply("the state query",
                                                                  _is_port)))
        if expected is not None and port != p.sector_to_port(expected):
            self.counters["mismatches"] += 1
        return p.port_to_sector(port)

    # --- pipelined set: command now, acknowledgement later ----------------------------
    @property
    def pending_set(self) -> int | None:
        """The sector of a set sent by :meth:`begin_set` whose acknowledgement is unread."""
        return None if self._pending_set is None else self._pending_set[0]

    def begin_set(self, sector: int) -> None:
        """Send the set command for ``sector`` without waiting; see :meth:`end_set`.

        Lets the host switch to the next sector while the last capture's frames are still
        on the USB bus (the capture's air time must be over).
        """
        if not (isinstance(sector, int) and 0 <= sector < k.N_SECTORS):
            raise ConfigError(f"sector must be 0..{k.N_SECTORS - 1}, got {sector!r}",
                              key="sector", value=sector)
        self._ensure_synced(f"the set of sector {sector}")
        self._sector = None
        self._set_reply = None
        self._send(p.SWITCH_SET.format(port=p.sector_to_port(sector)))
        self._pending_set = (sector, self._epoch)

    def abandon_set(self) -> None:
        """Collect and drop the acknowledgement of a set in flight, if any (never raises
        for the switch's answer; the next set starts on a clean line)."""
        if self._pending_set is None:
            return
        try:
            self.end_set()
        except (DeviceTimeoutError, ProtocolError, SwitchStateError):
            pass

    def end_set(self) -> int:
        """Read the acknowledgement of :meth:`begin_set`; returns the sector now selected.

        One attempt: :class:`DeviceTimeoutError` (no reply, or abandoned with an earlier
        loss of synchronisation), :class:`ProtocolError` (garbage) or
        :class:`SwitchStateError` (refused).
        """
        pending, self._pending_set = self._pending_set, None
        if pending is None:
            raise SwitchStateError(f"switch {self.url}: no set in flight", device=self.url)
        sector, epoch = pending
        if epoch != self._epoch:
            self.counters["abandoned"] += 1
            raise DeviceTimeoutError(f"switch {self.url}: the set of sector {sector} was "
                                     f"abandoned", device=self.url)
        what = f"the set of sector {sector}"
        reply, self._set_reply = self._set_reply, None
        if reply is None:
            reply = self._one_attempt(what, lambda: self._wait_reply(
                what, lambda r: r in (p.SWITCH_ACK, p.SWITCH_NAK)))
        if reply == p.SWITCH_NAK:
            self.counters["naks"] += 1
            raise SwitchStateError(f"switch {self.url}: port {p.sector_to_port(sector)} "
                                   f"(sector {sector}) refused", device=self.url)
        self.counters["sets"] += 1
        self._sector = sector
        return sector

    def get_sector(self) -> int | None:
        """Read the selected sector back (``None`` when all ports are off)."""
        return p.port_to_sector(self._retrying("read state", self._query_port))

    def model(self) -> str:
        return self._info(p.SWITCH_MODEL_QUERY, "MN=")

    def serial_number(self) -> str:
        return self._info(p.SWITCH_SERIAL_QUERY, "SN=")

    def _info(self, command: str, prefix: str) -> str:
        prefixed = self._link.info_prefixed

        def valid(reply: str) -> bool:
            return reply.startswith(prefix) if prefixed else bool(reply)

        def attempt() -> str:
            reply = self._transact(command, command, valid,
                                   marker_ok=command == p.SWITCH_SERIAL_QUERY)
            return reply[len(prefix):] if reply.startswith(prefix) else reply
        return self._retrying(command, attempt)


def _is_port(reply: str) -> bool:
    """A state-query answer: a port number 0 (all off) .. N_SECTORS."""
    return reply.isdigit() and 0 <= int(reply) <= k.N_SECTORS
