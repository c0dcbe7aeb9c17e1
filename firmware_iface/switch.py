"""Host driver of the SP8T sector switch over serial (pyserial), docs/protocol.md section 2.

:class:`SectorSwitch` opens any pyserial URL (``/dev/ttyUSB0``, ``socket://host:23``,
``sp8tsim://node1``) and selects sectors with acknowledged commands: a set is done when
the switch has answered ``1`` (never a fixed sleep), then optionally read back. A lost
reply, garbage on the line or a read-back of another port leads to a resynchronisation
and a retry, each counted; after the last retry a typed error names what was asked for
and what was seen.
"""

from __future__ import annotations

import logging
import time
from collections import Counter

import serial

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

log = logging.getLogger(__name__)

DEFAULT_SWITCH_TIMEOUT_S = 0.2  # one command's reply (a 115200 Bd round trip is ~2 ms)
DEFAULT_SWITCH_RETRIES = 3
# A resynchronisation drains the line until it has been quiet for this many reply timeouts,
# so a reply that comes after its timeout is discarded instead of answering the next
# command; the drain gives up after RESYNC_DRAIN_MAX_TIMEOUTS (a line that never stops).
RESYNC_QUIET_TIMEOUTS = 2
RESYNC_DRAIN_MAX_TIMEOUTS = 10
RESYNC_POLL_S = 0.002

COUNTER_NAMES = ("commands", "sets", "timeouts", "garbage", "naks", "mismatches", "retries",
                 "resyncs", "late_bytes")


class _NoReply(Exception):
    pass


class _Garbage(Exception):
    pass


class SectorSwitch:
    """An opened SP8T switch. ``verify`` reads every set back (default on)."""

    def __init__(self, port: serial.SerialBase, url: str, *, retries: int = DEFAULT_SWITCH_RETRIES,
                 verify: bool = True) -> None:
        if not (isinstance(retries, int) and retries >= 0):
            raise ConfigError(f"switch retries must be an integer >= 0, got {retries!r}",
                              key="retries", value=retries)
        self._port = port
        self.url = url
        self.retries = retries
        self.verify = verify
        self.counters: Counter[str] = Counter({name: 0 for name in COUNTER_NAMES})
        self._sector: int | None = None
        self._pending_set: int | None = None
        self._readback_expect: int | None = None

    @classmethod
    def open(cls, url: str, *, baudrate: int = p.SWITCH_BAUDRATE,
             timeout_s: float = DEFAULT_SWITCH_TIMEOUT_S, retries: int = DEFAULT_SWITCH_RETRIES,
             verify: bool = True) -> SectorSwitch:
        """Open the switch at pyserial URL or device path ``url`` (8N1)."""
        if not timeout_s > 0:
            raise ConfigError(f"switch timeout_s must be > 0, got {timeout_s!r}",
                              key="timeout_s", value=timeout_s)
        from sectormap.firmware_iface.sim.protocol_sp8tsim import register_url_handler
        register_url_handler()  # adds the sp8tsim:// scheme to pyserial's URL handlers
        try:
            port = serial.serial_for_url(url, baudrate=baudrate, bytesize=serial.EIGHTBITS,
                                         parity=serial.PARITY_NONE, stopbits=serial.STOPBITS_ONE,
                                         timeout=timeout_s, write_timeout=timeout_s)
        except (serial.SerialException, ValueError, OSError) as exc:
            raise DeviceNotFoundError(f"cannot open switch {url!r}: {exc}", device=url) from exc
        sw = cls(port, url, retries=retries, verify=verify)
        try:
            sw._resync(drain=False)  # nothing of ours is in flight yet
        except BaseException:
            sw.close()
            raise
        return sw

    def __enter__(self) -> SectorSwitch:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        try:
            self._port.close()
        except (serial.SerialException, OSError):
            pass

    @property
    def sector(self) -> int | None:
        """The sector last selected and (with ``verify``) confirmed, else ``None``."""
        return self._sector

    # --- line level -------------------------------------------------------------------
    def _transact(self, command: str) -> str:
        """Send one command, return its reply line without EOL (_NoReply/_Garbage)."""
        self.counters["commands"] += 1
        try:
            self._port.write(command.encode("ascii") + p.SWITCH_EOL)
            line = self._port.read_until(b"\n", p.SWITCH_MAX_REPLY_BYTES)
        except serial.SerialTimeoutException as exc:
            raise _NoReply(f"write timed out: {exc}") from exc
        except (serial.SerialException, OSError) as exc:
            raise DeviceDisconnectedError(f"switch {self.url}: serial port failed: {exc}",
                                          device=self.url) from exc
        if not line:
            raise _NoReply("no reply")
        if not line.endswith(b"\n"):
            raise _Garbage(f"unterminated reply {line!r}")
        try:
            return line.decode("ascii").strip()
        except UnicodeDecodeError as exc:
            raise _Garbage(f"non-ASCII reply {line!r}") from exc

    def _resync(self, *, drain: bool = True) -> None:
        """Drop whatever is on the line, end any half-sent command with a bare EOL and (with
        ``drain``) discard everything that arrives until the line has been quiet for
        :data:`RESYNC_QUIET_TIMEOUTS` reply timeouts: a late reply to an abandoned command
        must not be read as the answer to the next one."""
        self.counters["resyncs"] += 1
        try:
            self._port.reset_input_buffer()
            self._port.write(p.SWITCH_EOL)
            if drain:
                self._drain()
            self._port.reset_input_buffer()
        except (serial.SerialException, OSError) as exc:
            raise DeviceDisconnectedError(f"switch {self.url}: serial port failed: {exc}",
                                          device=self.url) from exc

    def _drain(self) -> None:
        timeout_s = self._port.timeout or DEFAULT_SWITCH_TIMEOUT_S
        now = time.monotonic()
        quiet_until = now + RESYNC_QUIET_TIMEOUTS * timeout_s
        give_up = now + RESYNC_DRAIN_MAX_TIMEOUTS * timeout_s
        while now < quiet_until and now < give_up:
            waiting = self._port.in_waiting
            if waiting:
                self.counters["late_bytes"] += len(self._port.read(waiting))
                quiet_until = time.monotonic() + RESYNC_QUIET_TIMEOUTS * timeout_s
            else:
                time.sleep(min(RESYNC_POLL_S, max(0.0, quiet_until - now)))
            now = time.monotonic()

    def _read_reply(self, what: str, expected) -> str:
        """Read one reply line for a command sent without waiting (one attempt).

        ``expected(reply) -> bool`` says whether a decoded, stripped reply is a valid
        answer. No reply: :class:`DeviceTimeoutError`; not a valid answer (or not
        terminated): :class:`ProtocolError`; the line is resynced after both.
        """
        try:
            line = self._port.read_until(b"\n", p.SWITCH_MAX_REPLY_BYTES)
        except (serial.SerialException, OSError) as exc:
            raise DeviceDisconnectedError(f"switch {self.url}: serial port failed: {exc}",
                                          device=self.url) from exc
        reply = line.decode("ascii", errors="replace").strip()
        if not line:
            self.counters["timeouts"] += 1
            self._resync()
            raise DeviceTimeoutError(f"switch {self.url}: no reply to {what}",
                                     device=self.url)
        if not line.endswith(b"\n") or not expected(reply):
            self.counters["garbage"] += 1
            self._resync()
            raise ProtocolError(f"switch {self.url}: {what} answered {line!r}",
                                device=self.url)
        return reply

    def _query_port(self) -> int:
        reply = self._transact(p.SWITCH_QUERY)
        if not _is_port(reply):
            raise _Garbage(f"state query answered {reply!r}")
        return int(reply)

    def _retrying(self, what: str, attempt_fn):
        last: Exception | None = None
        for attempt in range(self.retries + 1):
            if attempt:
                self.counters["retries"] += 1
                self._resync()
            try:
                return attempt_fn()
            except _NoReply as exc:
                self.counters["timeouts"] += 1
                last = exc
            except _Garbage as exc:
                self.counters["garbage"] += 1
                last = exc
            except SwitchStateError as exc:
                last = exc
        tries = self.retries + 1
        try:
            self._resync()  # leave a clean line: a late reply must not answer the next command
        except DeviceDisconnectedError as exc:
            log.debug("switch %s: resync after the last attempt failed: %s", self.url, exc)
        if isinstance(last, _NoReply):
            raise DeviceTimeoutError(f"switch {self.url}: {what}: no reply after {tries} "
                                     f"attempt(s)", device=self.url) from last
        if isinstance(last, _Garbage):
            raise ProtocolError(f"switch {self.url}: {what}: {last} after {tries} attempt(s)",
                                device=self.url) from last
        raise SwitchStateError(f"switch {self.url}: {what}: {last} after {tries} attempt(s)",
                               device=self.url) from last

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
            reply = self._transact(p.SWITCH_SET.format(port=port))
            if reply == p.SWITCH_NAK:
                self.counters["naks"] += 1
                raise SwitchStateError(f"port {port} (sector {sector}) refused")
            if reply != p.SWITCH_ACK:
                raise _Garbage(f"set answered {reply!r}")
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
        self.counters["commands"] += 1
        self._readback_expect = self._sector
        try:
            self._port.write(p.SWITCH_QUERY.encode("ascii") + p.SWITCH_EOL)
        except (serial.SerialException, OSError) as exc:
            raise DeviceDisconnectedError(f"switch {self.url}: serial port failed: {exc}",
                                          device=self.url) from exc

    def end_readback(self) -> int | None:
        """The sector the query of :meth:`begin_readback` read back.

        One attempt (the caller redoes the capture on failure): :class:`DeviceTimeoutError`
        without a reply, :class:`ProtocolError` for garbage; both leave the line resynced.
        """
        reply = self._read_reply("the state query", _is_port)
        port = int(reply)
        expected = self._readback_expect
        if expected is not None and port != p.sector_to_port(expected):
            self.counters["mismatches"] += 1
        return p.port_to_sector(port)

    # --- pipelined set: command now, acknowledgement later ----------------------------
    @property
    def pending_set(self) -> int | None:
        """The sector of a set sent by :meth:`begin_set` whose acknowledgement is unread."""
        return self._pending_set

    def begin_set(self, sector: int) -> None:
        """Send the set command for ``sector`` without waiting; see :meth:`end_set`.

        Lets the host switch to the next sector while the last capture's frames are still
        on the USB bus (the capture's air time must be over).
        """
        if not (isinstance(sector, int) and 0 <= sector < k.N_SECTORS):
            raise ConfigError(f"sector must be 0..{k.N_SECTORS - 1}, got {sector!r}",
                              key="sector", value=sector)
        self.counters["commands"] += 1
        self._sector = None
        try:
            self._port.write(p.SWITCH_SET.format(port=p.sector_to_port(sector)).encode("ascii")
                             + p.SWITCH_EOL)
        except (serial.SerialException, OSError) as exc:
            raise DeviceDisconnectedError(f"switch {self.url}: serial port failed: {exc}",
                                          device=self.url) from exc
        self._pending_set = sector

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

        One attempt: :class:`DeviceTimeoutError` (no reply), :class:`ProtocolError`
        (garbage) or :class:`SwitchStateError` (refused); the line is resynced after each.
        """
        sector, self._pending_set = self._pending_set, None
        if sector is None:
            raise SwitchStateError(f"switch {self.url}: no set in flight", device=self.url)
        reply = self._read_reply(f"the set of sector {sector}",
                                 lambda r: r in (p.SWITCH_ACK, p.SWITCH_NAK))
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
        def attempt() -> str:
            reply = self._transact(command)
            if not reply.startswith(prefix):
                raise _Garbage(f"{command} answered {reply!r}")
            return reply[len(prefix):]
        return self._retrying(command, attempt)


def _is_port(reply: str) -> bool:
    """A state-query answer: a port number 0 (all off) .. N_SECTORS."""
    return reply.isdigit() and 0 <= int(reply) <= k.N_SECTORS
