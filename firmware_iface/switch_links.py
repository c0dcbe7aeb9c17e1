"""Transports of the SP8T switch: how one ASCII command reaches it and its reply comes back.

:class:`~sectormap.firmware_iface.switch.SectorSwitch` speaks the command set of
docs/protocol.md section 2 through one of these links, chosen by the address:

* :class:`SerialLink` — any pyserial URL or path (``/dev/ttyUSB0``, a pty, ``socket://``,
  ``sp8tsim://``): commands end with CR LF, replies are CR/LF-terminated lines;
* :class:`TelnetLink` — ``telnet://HOST[:PORT]`` (Ethernet RC models, port 23): commands end
  with CR LF, replies are framed ``CR LF <reply> LF CR``; Telnet option negotiation (IAC) is
  refused and stripped;
* :class:`HttpLink` — ``http://HOST[:PORT]`` (Ethernet RC models): one ``GET /<command>``
  a command, the reply is the response body; every reply is bound to its request;
* :class:`HidLink` — ``mcl-usb:[serial=…|bus=…,address=…]`` (USB models, VID ``0x20CE``,
  through pyusb and the libusb of ``libusb-package``) or ``mcl-sim:serial=…`` (the same
  driver on the simulated bus): a command is a 64-byte interrupt OUT report, byte 0 = 42
  (``*``) then the ASCII command, NUL-padded; the reply is a 64-byte interrupt IN report
  with the same layout.

A link delivers :class:`Reply` units and knows its *marker*: a query whose reply can be told
from every other reply by content (``SN?`` → ``SN=…`` on the ASCII links, the binary
serial-number report, code 41, on HID). The switch driver resynchronises by sending the
marker and discarding everything until its reply, so a late reply to an abandoned command
(the switch answers in order) can never be read as the answer to the next one.

Every link raises :class:`DeviceDisconnectedError` when its port or connection vanished and
:meth:`SwitchLink.reopen` opens it again (:class:`DeviceNotFoundError` while it is away).
"""

from __future__ import annotations

import array
import errno as errno_mod
import http.client
import select
import socket
import time
import urllib.parse
from dataclasses import dataclass

import serial
import usb.core
import usb.util

from sectormap.firmware_iface import protocol as p
from sectormap.firmware_iface.base import ConfigError
from sectormap.firmware_iface.errors import (
    DeviceBusyError,
    DeviceDisconnectedError,
    DeviceError,
    DeviceNotFoundError,
)

HID_KINDS = ("mcl-usb", "mcl-sim")
HID_ARG_KEYS = ("serial", "bus", "address")
HID_PROBE_TIMEOUT_S = 0.5  # the serial-number report while looking for a unit
CONNECT_TIMEOUT_S = 2.0  # TCP connect of the Ethernet links
MARKER_COMMAND = p.SWITCH_SERIAL_QUERY
MARKER_PREFIX = "SN="
# Telnet commands (RFC 854) a client must not read as data
IAC, DONT, DO, WONT, WILL, SB, SE = 255, 254, 253, 252, 251, 250, 240


@dataclass(frozen=True)
class Reply:
    """One reply unit as received: ``raw`` without framing, ``text`` its ASCII (``None``
    when it is not ASCII text), ``marker`` when it answers the link's marker query."""

    raw: bytes
    text: str | None
    marker: bool = False


def _ascii(raw: bytes) -> str | None:
    try:
        text = raw.decode("ascii")
    except UnicodeDecodeError:
        return None
    return text if text.isprintable() else None


def _text_reply(raw: bytes) -> Reply:
    text = _ascii(raw)
    text = text.strip() if text is not None else None
    return Reply(raw, text, marker=bool(text and text.startswith(MARKER_PREFIX)))


class SwitchLink:
    """One transport to one switch (see the module doc)."""

    kind = "link"
    #: every reply is bound to its request (HTTP): nothing can arrive late on another one
    bound_replies = False
    #: ``MN?``/``SN?`` replies carry their ``MN=``/``SN=`` prefix
    info_prefixed = True

    def __init__(self, url: str) -> None:
        self.url = url

    def send(self, command: str) -> None:
        raise NotImplementedError

    def recv(self, timeout_s: float) -> Reply | None:
        """The next reply unit within ``timeout_s`` (0: only what is there), else ``None``."""
        raise NotImplementedError

    def send_marker(self) -> None:
        self.send(MARKER_COMMAND)

    def discard_input(self) -> int:
        """Drop whatever has arrived and not been read; return how many bytes."""
        return 0

    def close(self) -> None:
        raise NotImplementedError

    def reopen(self) -> None:
        """Open the port or connection again (after :meth:`close`)."""
        raise NotImplementedError

    def _gone(self, what: str, exc: BaseException) -> DeviceDisconnectedError:
        return DeviceDisconnectedError(f"switch {self.url}: {what}: {exc}", device=self.url)


class _StreamLink(SwitchLink):
    """A byte stream whose replies are runs of bytes terminated by CR or LF.

    Empty runs are skipped, so ``1\\r\\n`` (serial) and ``\\r\\n1\\n\\r`` (Telnet) both give
    the reply ``1``; a run longer than :data:`protocol.SWITCH_MAX_REPLY_BYTES` without a
    terminator is delivered as it is (garbage).
    """

    def __init__(self, url: str) -> None:
        super().__init__(url)
        self._rx = bytearray()

    def _read_some(self, timeout_s: float) -> bytes:
        raise NotImplementedError

    def _take(self) -> Reply | None:
        buf = self._rx
        start = 0
        while start < len(buf) and buf[start] in b"\r\n":
            start += 1
        del buf[:start]
        ends = [i for i in (buf.find(b"\r"), buf.find(b"\n")) if i >= 0]
        if ends:
            end = min(ends)
            raw = bytes(buf[:end])
            del buf[:end + 1]
            return _text_reply(raw)
        if len(buf) > p.SWITCH_MAX_REPLY_BYTES:
            raw = bytes(buf)
            buf.clear()
            return Reply(raw, None)
        return None

    def recv(self, timeout_s: float) -> Reply | None:
        deadline = time.monotonic() + max(0.0, timeout_s)
        while True:
            reply = self._take()
            if reply is not None:
                return reply
            left = deadline - time.monotonic()
            chunk = self._read_some(max(0.0, left))
            if chunk:
                self._rx += chunk
            elif left <= 0:
                return None


class SerialLink(_StreamLink):
    """A pyserial port (path or URL), 8N1 at ``baudrate``."""

    kind = "serial"

    def __init__(self, url: str, *, baudrate: int = p.SWITCH_BAUDRATE,
                 write_timeout_s: float = 0.2) -> None:
        super().__init__(url)
        self.baudrate = baudrate
        self.write_timeout_s = write_timeout_s
        self._port: serial.SerialBase | None = None
        self.reopen()

    def reopen(self) -> None:
        from sectormap.firmware_iface.sim.protocol_sp8tsim import register_url_handler
        register_url_handler()  # adds the sp8tsim:// scheme to pyserial's URL handlers
        try:
            self._port = serial.serial_for_url(
                self.url, baudrate=self.baudrate, bytesize=serial.EIGHTBITS,
                parity=serial.PARITY_NONE, stopbits=serial.STOPBITS_ONE, timeout=0,
                write_timeout=self.write_timeout_s)
        except (serial.SerialException, ValueError, OSError) as exc:
            raise DeviceNotFoundError(f"cannot open switch {self.url!r}: {exc}",
                                      device=self.url) from exc
        self._rx.clear()
        try:
            self._port.reset_input_buffer()
        except (serial.SerialException, OSError) as exc:
            raise self._gone("serial port failed", exc) from exc

    @property
    def port(self) -> serial.SerialBase:
        if self._port is None:
            raise DeviceDisconnectedError(f"switch {self.url}: not open", device=self.url)
        return self._port

    def close(self) -> None:
        port, self._port = self._port, None
        if port is not None:
            try:
                port.close()
            except (serial.SerialException, OSError):
                pass

    def send(self, command: str) -> None:
        self._write(command.encode("ascii") + p.SWITCH_EOL)

    def send_marker(self) -> None:
        # a bare EOL first ends any half-sent command
        self._write(p.SWITCH_EOL + MARKER_COMMAND.encode("ascii") + p.SWITCH_EOL)

    def _write(self, data: bytes) -> None:
        try:
            self.port.write(data)
        except serial.SerialTimeoutException as exc:
            raise DeviceDisconnectedError(f"switch {self.url}: write timed out: {exc}",
                                          device=self.url) from exc
        except (serial.SerialException, OSError) as exc:
            raise self._gone("serial port failed", exc) from exc

    def _read_some(self, timeout_s: float) -> bytes:
        port = self.port
        try:
            if port.timeout != timeout_s:
                port.timeout = timeout_s
            data = port.read(1)
            if data:
                waiting = port.in_waiting
                if waiting:
                    data += port.read(waiting)
            return data
        except (serial.SerialException, OSError) as exc:
            raise self._gone("serial port failed", exc) from exc

    def discard_input(self) -> int:
        port = self.port
        try:
            n = len(self._rx) + port.in_waiting
            port.reset_input_buffer()
        except (serial.SerialException, OSError) as exc:
            raise self._gone("serial port failed", exc) from exc
        self._rx.clear()
        return n


def _host_port(url: str, scheme: str, default_port: int) -> tuple[str, int]:
    parts = urllib.parse.urlsplit(url)
    if parts.scheme != scheme or not parts.hostname or parts.path not in ("", "/") \
            or parts.query:
        raise ConfigError(f"switch address {url!r}: expected {scheme}://HOST[:PORT]",
                          key="switch", value=url)
    try:
        port = parts.port or default_port
    except ValueError as exc:
        raise ConfigError(f"switch address {url!r}: bad port", key="switch",
                          value=url) from exc
    return parts.hostname, port


class TelnetLink(_StreamLink):
    """A Telnet session (TCP, default port 23) to an Ethernet switch."""

    kind = "telnet"

    def __init__(self, url: str) -> None:
        super().__init__(url)
        self.host, self.port = _host_port(url, "telnet", p.TELNET_PORT)
        self._sock: socket.socket | None = None
        self._iac = bytearray()  # an incomplete Telnet command at the end of a chunk
        self.refused_options = 0
        self.reopen()

    def reopen(self) -> None:
        try:
            self._sock = socket.create_connection((self.host, self.port),
                                                  timeout=CONNECT_TIMEOUT_S)
        except OSError as exc:
            raise DeviceNotFoundError(f"cannot connect to switch {self.url}: {exc}",
                                      device=self.url) from exc
        self._sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self._rx.clear()
        self._iac.clear()

    def close(self) -> None:
        sock, self._sock = self._sock, None
        if sock is not None:
            try:
                sock.close()
            except OSError:
                pass

    @property
    def sock(self) -> socket.socket:
        if self._sock is None:
            raise DeviceDisconnectedError(f"switch {self.url}: not connected", device=self.url)
        return self._sock

    def send(self, command: str) -> None:
        try:
            self.sock.sendall(command.encode("ascii") + p.TELNET_EOL)
        except OSError as exc:
            raise self._gone("connection failed", exc) from exc

    def _read_some(self, timeout_s: float) -> bytes:
        sock = self.sock
        try:
            ready, _, _ = select.select([sock], [], [], timeout_s)
            if not ready:
                return b""
            data = sock.recv(4096)
        except OSError as exc:
            raise self._gone("connection failed", exc) from exc
        if not data:
            raise self._gone("connection closed", ConnectionResetError("closed by the switch"))
        return self._strip_telnet(data)

    def _strip_telnet(self, data: bytes) -> bytes:
        """Data bytes of ``data``; option requests are refused (DO → WONT, WILL → DONT)."""
        buf = bytes(self._iac) + data
        self._iac.clear()
        out = bytearray()
        answers = bytearray()
        i = 0
        while i < len(buf):
            b = buf[i]
            if b != IAC:
                out.append(b)
                i += 1
                continue
            if i + 1 >= len(buf):
                self._iac += buf[i:]
                break
            cmd = buf[i + 1]
            if cmd == IAC:  # an escaped 0xFF data byte
                out.append(IAC)
                i += 2
            elif cmd in (DO, DONT, WILL, WONT):
                if i + 2 >= len(buf):
                    self._iac += buf[i:]
                    break
                if cmd in (DO, WILL):
                    answers += bytes((IAC, WONT if cmd == DO else DONT, buf[i + 2]))
                    self.refused_options += 1
                i += 3
            elif cmd == SB:  # subnegotiation: skip to IAC SE
                end = buf.find(bytes((IAC, SE)), i + 2)
                if end < 0:
                    self._iac += buf[i:]
                    break
                i = end + 2
            else:
                i += 2
        if answers:
            try:
                self.sock.sendall(bytes(answers))
            except OSError as exc:
                raise self._gone("connection failed", exc) from exc
        return bytes(out)

    def discard_input(self) -> int:
        n = len(self._rx)
        self._rx.clear()
        while True:
            chunk = self._read_some(0.0)
            if not chunk:
                return n
            n += len(chunk)


class HttpLink(SwitchLink):
    """HTTP GET to an Ethernet switch: ``GET /<command>``, the body is the reply.

    Each command has its own connection (``Connection: close``), kept in order until its
    reply is read, so a reply can only ever answer its own request.
    """

    kind = "http"
    bound_replies = True

    def __init__(self, url: str) -> None:
        super().__init__(url)
        self.host, self.port = _host_port(url, "http", p.HTTP_PORT)
        self._inflight: list[http.client.HTTPConnection] = []
        self.reopen()

    def reopen(self) -> None:
        """Check that the switch answers (its serial number); :class:`DeviceNotFoundError`."""
        self.close()
        try:
            self.send(MARKER_COMMAND)
            reply = self.recv(CONNECT_TIMEOUT_S)
        except DeviceDisconnectedError as exc:
            raise DeviceNotFoundError(f"cannot reach switch {self.url}: {exc}",
                                      device=self.url) from exc
        finally:
            self.close()
        if reply is None or not reply.marker:
            raise DeviceNotFoundError(f"switch {self.url} does not answer {MARKER_COMMAND} "
                                      f"(got {reply.raw if reply else None!r})",
                                      device=self.url)

    def close(self) -> None:
        for conn in self._inflight:
            conn.close()
        self._inflight.clear()

    @staticmethod
    def path(command: str) -> str:
        """The request target of ``command``: ``/`` then the command as it is written."""
        return "/" + command

    def send(self, command: str) -> None:
        conn = http.client.HTTPConnection(self.host, self.port, timeout=CONNECT_TIMEOUT_S)
        try:
            conn.request("GET", self.path(command), headers={"Connection": "close"})
        except OSError as exc:
            conn.close()
            raise self._gone("connection failed", exc) from exc
        self._inflight.append(conn)

    def send_marker(self) -> None:  # never needed: replies are bound to their requests
        pass

    def recv(self, timeout_s: float) -> Reply | None:
        if not self._inflight:
            return None
        conn = self._inflight.pop(0)
        try:
            if conn.sock is not None:
                conn.sock.settimeout(max(timeout_s, 1e-3))
            response = conn.getresponse()
            body = response.read()
        except TimeoutError:
            return None
        except (http.client.HTTPException, OSError) as exc:
            raise self._gone("connection failed", exc) from exc
        finally:
            conn.close()
        if response.status != 200:
            return Reply(f"HTTP {response.status} ".encode() + body, None)
        return _text_reply(body.strip(b"\r\n"))


# --- USB HID -------------------------------------------------------------------------------
def parse_hid_address(address: str) -> tuple[str, dict[str, str]]:
    """``mcl-usb:serial=…`` / ``mcl-sim:serial=…`` → (kind, keys); :class:`ConfigError`."""
    kind, _, rest = address.partition(":")
    kind = kind.strip().lower()
    if kind not in HID_KINDS:
        raise ConfigError(f"switch address {address!r}: kind must be one of {HID_KINDS}",
                          key="switch", value=address)
    params: dict[str, str] = {}
    for item in filter(None, (s.strip() for s in rest.split(","))):
        key, eq, value = item.partition("=")
        key = key.strip().lower()
        if not eq or key not in HID_ARG_KEYS:
            raise ConfigError(f"switch address {address!r}: {item!r} is not one of "
                              f"{'=…, '.join(HID_ARG_KEYS)}=…", key="switch", value=address)
        params[key] = value.strip()
    return kind, params


def hid_report(code: int, text: bytes = b"") -> bytes:
    """A 64-byte report: ``code``, then ``text``, NUL-padded."""
    if len(text) > p.HID_REPORT_BYTES - 2:
        raise ConfigError(f"switch command {text!r} is longer than a HID report holds",
                          key="command", value=text)
    return bytes((code,)) + text + bytes(p.HID_REPORT_BYTES - 1 - len(text))


def hid_payload(report: bytes) -> bytes:
    """The text of a report: bytes 1.. up to the first NUL."""
    return bytes(report[1:]).split(b"\0", 1)[0]


class HidLink(SwitchLink):
    """A Mini-Circuits USB switch through pyusb: interrupt reports on endpoints 0x01/0x81.

    Opening detaches the kernel's HID driver from the interface if it is bound (and
    :meth:`close` gives it back); a unit is identified by the serial number its serial
    report (code 41) gives, as the manufacturer's examples do.
    """

    kind = "hid"
    info_prefixed = False  # the USB models answer MN?/SN? without MN=/SN=

    def __init__(self, url: str) -> None:
        super().__init__(url)
        self.hid_kind, self.params = parse_hid_address(url)
        self._dev: usb.core.Device | None = None
        self._detached = False
        self._backend = None
        self.serial: str | None = None
        self.reopen()

    def _find_backend(self):
        if self.hid_kind == "mcl-sim":
            from sectormap.firmware_iface.sim import testbed
            return testbed.hid_backend()
        from sectormap.firmware_iface.devices import libusb_backend
        return libusb_backend()

    def reopen(self) -> None:
        if self._backend is None:
            self._backend = self._find_backend()
        try:
            found = list(usb.core.find(find_all=True, backend=self._backend,
                                       idVendor=p.MCL_VENDOR_ID,
                                       idProduct=p.MCL_SWITCH_PRODUCT_ID))
        except usb.core.USBError as exc:
            raise DeviceError(f"switch {self.url}: USB enumeration failed: {exc}",
                              device=self.url) from exc
        for key in ("bus", "address"):
            if key in self.params:
                found = [d for d in found if str(getattr(d, key)) == self.params[key]]
        want = self.params.get("serial")
        for dev in found:
            try:
                self._attach(dev)
                serial_number = self._serial_of()
            except DeviceError:
                self._release()
                continue
            if want is None or serial_number == want:
                self.serial = serial_number
                return
            self._release()
        raise DeviceNotFoundError(
            f"no Mini-Circuits USB switch matches {self.url!r} (VID:PID "
            f"{p.MCL_VENDOR_ID:04x}:{p.MCL_SWITCH_PRODUCT_ID:04x}); check the cable and the "
            f"udev rules (docs/protocol.md section 4)", device=self.url)

    def _attach(self, dev: usb.core.Device) -> None:
        self._dev = dev
        try:
            try:
                cfg = dev.get_active_configuration()
            except usb.core.USBError:
                cfg = None
            if cfg is None:
                dev.set_configuration()
            try:
                if dev.is_kernel_driver_active(p.HID_INTERFACE):
                    dev.detach_kernel_driver(p.HID_INTERFACE)
                    self._detached = True
            except NotImplementedError:
                pass  # backends without kernel drivers
            usb.util.claim_interface(dev, p.HID_INTERFACE)
        except usb.core.USBError as exc:
            raise self._translate(exc, "claiming the interface") from exc

    def _serial_of(self) -> str:
        self._write(hid_report(p.HID_CODE_SERIAL))
        deadline = time.monotonic() + HID_PROBE_TIMEOUT_S
        while True:
            report = self._read(max(0.0, deadline - time.monotonic()))
            if report is None:
                raise DeviceError(f"switch {self.url}: no serial-number report",
                                  device=self.url)
            if report[0] == p.HID_CODE_SERIAL:
                return hid_payload(report).decode("ascii", errors="replace")

    def _release(self) -> None:
        dev, self._dev = self._dev, None
        if dev is None:
            return
        try:
            usb.util.release_interface(dev, p.HID_INTERFACE)
        except (usb.core.USBError, ValueError):
            pass
        if self._detached:
            try:
                dev.attach_kernel_driver(p.HID_INTERFACE)  # give the interface back
            except (usb.core.USBError, NotImplementedError):
                pass
            self._detached = False
        try:
            usb.util.dispose_resources(dev)
        except usb.core.USBError:
            pass

    def close(self) -> None:
        self._release()

    def _translate(self, exc: usb.core.USBError, what: str) -> DeviceError:
        code = getattr(exc, "backend_error_code", None)
        if code == p.LIBUSB_ERROR_NO_DEVICE or exc.errno == errno_mod.ENODEV:
            return DeviceDisconnectedError(f"switch {self.url}: device disconnected while "
                                           f"{what}", device=self.url)
        if code == p.LIBUSB_ERROR_BUSY or exc.errno == errno_mod.EBUSY:
            return DeviceBusyError(f"switch {self.url}: busy while {what}", device=self.url)
        if code == p.LIBUSB_ERROR_ACCESS or exc.errno == errno_mod.EACCES:
            return DeviceError(f"switch {self.url}: access denied while {what}; install the "
                               f"udev rules (docs/protocol.md section 4)", device=self.url)
        return DeviceError(f"switch {self.url}: USB error while {what}: {exc}",
                           device=self.url)

    @property
    def dev(self) -> usb.core.Device:
        if self._dev is None:
            raise DeviceDisconnectedError(f"switch {self.url}: not open", device=self.url)
        return self._dev

    def _write(self, report: bytes) -> None:
        try:
            self.dev.write(p.HID_EP_OUT, report, timeout=int(CONNECT_TIMEOUT_S * 1000))
        except usb.core.USBError as exc:
            raise self._translate(exc, "writing a report") from exc

    def _read(self, timeout_s: float) -> bytes | None:
        buf = array.array("B", bytes(p.HID_REPORT_BYTES))
        try:
            n = self.dev.read(p.HID_EP_IN, buf, timeout=max(1, int(timeout_s * 1000)))
        except usb.core.USBTimeoutError:
            return None
        except usb.core.USBError as exc:
            if getattr(exc, "backend_error_code", None) == p.LIBUSB_ERROR_TIMEOUT:
                return None
            raise self._translate(exc, "reading a report") from exc
        return bytes(buf[:n])

    def send(self, command: str) -> None:
        self._write(hid_report(p.HID_CODE_SCPI, command.encode("ascii")))

    def send_marker(self) -> None:
        self._write(hid_report(p.HID_CODE_SERIAL))

    def recv(self, timeout_s: float) -> Reply | None:
        report = self._read(timeout_s)
        if report is None:
            return None
        if not report:
            return Reply(b"", None)
        payload = hid_payload(report)
        text = _ascii(payload)
        if report[0] == p.HID_CODE_SERIAL:
            return Reply(report, text, marker=True)
        if report[0] != p.HID_CODE_SCPI:
            return Reply(report, None)
        return Reply(report, text.strip() if text is not None else None)

    def discard_input(self) -> int:
        n = 0
        while (report := self._read(0.0)) is not None:
            n += len(report)
        return n


def open_link(address: str, *, baudrate: int = p.SWITCH_BAUDRATE,
              write_timeout_s: float = 0.2) -> SwitchLink:
    """The link an address names (see the module doc)."""
    if not isinstance(address, str) or not address.strip():
        raise ConfigError(f"switch address must be a non-empty string, got {address!r}",
                          key="switch", value=address)
    lower = address.strip().lower()
    if lower.startswith(tuple(kind + ":" for kind in HID_KINDS)):
        return HidLink(address.strip())
    if lower.startswith("http://"):
        return HttpLink(address.strip())
    if lower.startswith("telnet://"):
        return TelnetLink(address.strip())
    return SerialLink(address, baudrate=baudrate, write_timeout_s=write_timeout_s)
