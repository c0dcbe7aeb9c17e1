"""The Ethernet switch, simulated: an HTTP and a Telnet server on 127.0.0.1 for one model.

Both serve a :class:`.switch_device.SwitchModel` the way the Ethernet (RC) models answer
(docs/protocol.md section 2.1), on an ephemeral loopback port by default:

* :class:`HttpSwitchServer` — ``GET /<command>`` (e.g. ``/:SP8T:STATE:3``, ``/MN?``), the
  reply as the body (``1``, ``MN=RC-1SP8T-A18``); one request at a time, like the unit's
  embedded server. A lost reply keeps the connection open without an answer until the
  client gives up; a late one answers after its delay.
* :class:`TelnetSwitchServer` — a Telnet session: commands end with CR LF, each reply is
  framed ``CR LF <reply> LF CR``; answers leave in order.

The model's faults apply, and ``switch_unplug`` drops every connection (HTTP refuses new
ones: their sockets are closed unanswered) until the model is plugged in again.
"""

from __future__ import annotations

import http.server
import logging
import select
import socket
import socketserver
import threading
import time

from sectormap.firmware_iface import protocol as p
from sectormap.firmware_iface.sim.switch_device import SwitchModel

log = logging.getLogger(__name__)

HOST = "127.0.0.1"
POLL_S = 0.02  # how often a server thread looks at its stop flag and the model's plug
NO_REPLY_HOLD_S = 10.0  # a swallowed request is held open at most this long
MAX_LINE_BYTES = 1024


class _Server:
    scheme = ""

    def __init__(self, model: SwitchModel) -> None:
        self.model = model
        self._stop = threading.Event()

    @property
    def url(self) -> str:
        host, port = self._address()
        return f"{self.scheme}://{host}:{port}"

    def _address(self) -> tuple[str, int]:
        raise NotImplementedError

    def __enter__(self):
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        raise NotImplementedError


# --- HTTP ------------------------------------------------------------------------------------
class _HttpHandler(http.server.BaseHTTPRequestHandler):
    server_version = "sectormap-sim"
    sys_version = ""
    protocol_version = "HTTP/1.0"

    def log_message(self, format: str, *args: object) -> None:  # noqa: A002
        log.debug("http switch: " + format, *args)

    def do_GET(self) -> None:  # noqa: N802
        owner: HttpSwitchServer = self.server.owner  # type: ignore[attr-defined]
        model = owner.model
        owner.paths.append(self.path)
        if not model.plugged:
            self.close_connection = True
            return
        command = self.path[1:] if self.path.startswith("/") else self.path
        reply, delay_s = model.answer(command.encode("latin-1"))
        if reply is None:  # swallowed (or unplugged by the command): no answer
            self._hold()
            return
        if delay_s:
            time.sleep(delay_s)
        if not model.plugged:
            return
        body = reply.rstrip(b"\r\n")
        try:
            self.send_response(200)
            self.send_header("Content-Type", "text/html")
            self.send_header("Content-Length", str(len(body)))
            self.end_headers()
            self.wfile.write(body)
        except OSError:
            log.debug("http switch %s: reply lost, the client is gone", model.serial)

    def _hold(self) -> None:
        """Say nothing until the client gives up (or the hold ends)."""
        end = time.monotonic() + NO_REPLY_HOLD_S
        while time.monotonic() < end and not self.server.owner._stop.is_set():  # type: ignore
            ready, _, _ = select.select([self.connection], [], [], POLL_S)
            if ready:
                try:
                    if not self.connection.recv(1024):
                        return
                except OSError:
                    return


class HttpSwitchServer(_Server):
    """The model behind an HTTP server on ``host`` (ephemeral ``port`` by default)."""

    scheme = "http"

    def __init__(self, model: SwitchModel, *, host: str = HOST, port: int = 0) -> None:
        super().__init__(model)
        self.paths: list[str] = []  # every request target, for byte-level tests
        self._httpd = http.server.HTTPServer((host, port), _HttpHandler)
        self._httpd.owner = self  # type: ignore[attr-defined]
        self._httpd.timeout = POLL_S
        self._thread = threading.Thread(target=self._serve, name=f"http-switch-{model.serial}",
                                        daemon=True)
        self._thread.start()

    def _address(self) -> tuple[str, int]:
        host, port = self._httpd.server_address[:2]
        return str(host), int(port)

    def _serve(self) -> None:
        self._httpd.serve_forever(poll_interval=POLL_S)

    def close(self) -> None:
        self._stop.set()
        self._httpd.shutdown()
        self._httpd.server_close()
        self._thread.join(2.0)


# --- Telnet ----------------------------------------------------------------------------------
class _TelnetHandler(socketserver.BaseRequestHandler):
    def handle(self) -> None:
        owner: TelnetSwitchServer = self.server.owner  # type: ignore[attr-defined]
        model = owner.model
        if not model.plugged:
            return
        generation = model.generation
        sock: socket.socket = self.request
        pending = b""
        while not owner._stop.is_set():
            if model.generation != generation:
                return  # unplugged: the session is dropped
            ready, _, _ = select.select([sock], [], [], POLL_S)
            if not ready:
                continue
            try:
                chunk = sock.recv(4096)
            except OSError:
                return
            if not chunk:
                return
            owner.received += chunk
            pending += chunk
            while True:
                cuts = [i for i in (pending.find(b"\r"), pending.find(b"\n")) if i >= 0]
                if not cuts:
                    if len(pending) > MAX_LINE_BYTES:
                        pending = b""
                    break
                cut = min(cuts)
                line, pending = pending[:cut], pending[cut + 1:]
                reply, delay_s = model.answer(line)
                if model.generation != generation:
                    return
                if reply is None:
                    continue
                if delay_s:
                    time.sleep(delay_s)
                frame = p.TELNET_REPLY_START + reply.rstrip(b"\r\n") + p.TELNET_REPLY_END
                try:
                    sock.sendall(frame)
                except OSError:
                    return
                owner.sent += frame


class _ThreadingTCPServer(socketserver.ThreadingTCPServer):
    daemon_threads = True
    allow_reuse_address = True


class TelnetSwitchServer(_Server):
    """The model behind a Telnet server on ``host`` (ephemeral ``port`` by default)."""

    scheme = "telnet"

    def __init__(self, model: SwitchModel, *, host: str = HOST, port: int = 0) -> None:
        super().__init__(model)
        self.received = b""  # every byte from the clients, for byte-level tests
        self.sent = b""  # every reply frame sent
        self._tcp = _ThreadingTCPServer((host, port), _TelnetHandler)
        self._tcp.owner = self  # type: ignore[attr-defined]
        self._thread = threading.Thread(target=self._tcp.serve_forever, args=(POLL_S,),
                                        name=f"telnet-switch-{model.serial}", daemon=True)
        self._thread.start()

    def _address(self) -> tuple[str, int]:
        host, port = self._tcp.server_address[:2]
        return str(host), int(port)

    def close(self) -> None:
        self._stop.set()
        self._tcp.shutdown()
        self._tcp.server_close()
        self._thread.join(2.0)


SERVERS = {"http": HttpSwitchServer, "telnet": TelnetSwitchServer}
