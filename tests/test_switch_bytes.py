"""Each switch transport against the manufacturer's documented bytes (docs/protocol.md
section 2.1): scripted peers on 127.0.0.1 that check what the driver sends byte for byte and
answer exactly as the references show, and the simulated HID unit's reports."""

from __future__ import annotations

import socket
import threading

import pytest

from sectormap.firmware_iface import protocol as p
from sectormap.firmware_iface.sim import testbed
from sectormap.firmware_iface.switch import SectorSwitch
from sectormap.firmware_iface.switch_links import DO, IAC, WONT

TIME_BOUND_S = 20
ECHO = 1  # a Telnet option a server may ask for

pytestmark = pytest.mark.usefixtures("sim_bench")


class ScriptedPeer:
    """A TCP peer that reads exactly the expected bytes for each step and then answers the
    scripted reply; what it received is kept (``received``) and mismatches are recorded."""

    def __init__(self, script: list[tuple[bytes, bytes]], *, greeting: bytes = b"",
                 per_connection: bool = False) -> None:
        self.script = list(script)
        self.greeting = greeting
        self.per_connection = per_connection
        self.received: list[bytes] = []
        self.extra = b""
        self._server = socket.create_server(("127.0.0.1", 0))
        self._server.settimeout(5.0)
        self.port = self._server.getsockname()[1]
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _read_exactly(self, conn: socket.socket, n: int) -> bytes:
        """``n`` data bytes; Telnet commands (IAC + 2 bytes) in between go to ``extra``."""
        data = b""
        while len(data) < n:
            chunk = conn.recv(1)
            if not chunk:
                break
            if chunk[0] == IAC:
                self.extra += chunk + conn.recv(1) + conn.recv(1)
                continue
            data += chunk
        return data

    def _run(self) -> None:
        conn = None
        try:
            for expected, reply in self.script:
                if conn is None or self.per_connection:
                    if conn is not None:
                        conn.close()
                    conn, _ = self._server.accept()
                    conn.settimeout(5.0)
                    if self.greeting:
                        conn.sendall(self.greeting)
                got = self._read_exactly(conn, len(expected))
                self.received.append(got)
                if got != expected:
                    return
                conn.sendall(reply)
        except OSError:
            return
        finally:
            if conn is not None:
                conn.close()

    def close(self) -> None:
        self._thread.join(5.0)
        self._server.close()


def test_serial_line_sends_crlf_commands_and_reads_crlf_replies():
    # socket:// is a raw byte stream, as a USB-serial line: the driver's marker first (a
    # bare CR LF, then SN?), then the set, each ended with CR LF; replies end with CR LF
    peer = ScriptedPeer([(b"\r\nSN?\r\n", b"SN=12345\r\n"),
                         (b":SP8T:STATE:3\r\n", b"1\r\n"),
                         (b":SP8T:STATE?\r\n", b"3\r\n")])
    with SectorSwitch.open(f"socket://127.0.0.1:{peer.port}", timeout_s=1.0) as sw:
        sw.set_sector(2)
        assert sw.sector == 2
    peer.close()
    assert peer.received == [b"\r\nSN?\r\n", b":SP8T:STATE:3\r\n", b":SP8T:STATE?\r\n"]


def test_telnet_framed_replies_are_read_and_options_refused():
    # the RC models' Telnet framing: CR LF <reply> LF CR (a raw socket:// read them as '')
    peer = ScriptedPeer([(b"SN?\r\n", b"\r\nSN=11710240017\n\r"),
                         (b":SP8T:STATE:8\r\n", b"\r\n1\n\r"),
                         (b":SP8T:STATE?\r\n", b"\r\n8\n\r"),
                         (b"MN?\r\n", b"\r\nMN=RC-1SP8T-A60\n\r")],
                        greeting=bytes((IAC, DO, ECHO)))
    with SectorSwitch.open(f"telnet://127.0.0.1:{peer.port}", timeout_s=1.0) as sw:
        sw.set_sector(7)
        assert sw.model() == "RC-1SP8T-A60"
    peer.close()
    assert peer.extra == bytes((IAC, WONT, ECHO))  # refused, and not read as a reply
    assert peer.received[1:] == [b":SP8T:STATE:8\r\n", b":SP8T:STATE?\r\n", b"MN?\r\n"]


def test_socket_url_reads_a_telnet_framed_reply_too():
    peer = ScriptedPeer([(b"\r\nSN?\r\n", b"\r\nSN=1\n\r"), (b":SP8T:STATE:1\r\n", b"\r\n1\n\r")])
    with SectorSwitch.open(f"socket://127.0.0.1:{peer.port}", timeout_s=1.0) as sw:
        sw.set_sector(0, verify=False)  # before: "set answered ''" after 4 attempts
        assert sw.sector == 0 and sw.counters["retries"] == 0
    peer.close()


def _http(body: bytes) -> bytes:
    return b"HTTP/1.0 200 OK\r\nContent-Type: text/html\r\nContent-Length: " + \
        str(len(body)).encode() + b"\r\n\r\n" + body


def test_http_gets_the_command_as_the_path_and_reads_the_body():
    host = "127.0.0.1"
    peer = ScriptedPeer([(b"GET /SN? HTTP/1.1\r\n", _http(b"SN=11710240017")),
                         (b"GET /:SP8T:STATE:5 HTTP/1.1\r\n", _http(b"1")),
                         (b"GET /:SP8T:STATE? HTTP/1.1\r\n", _http(b"5"))],
                        per_connection=True)
    with SectorSwitch.open(f"http://{host}:{peer.port}", timeout_s=1.0) as sw:
        sw.set_sector(4)
        assert sw.sector == 4
    peer.close()
    assert [r.split(b"\r\n")[0] for r in peer.received] == [
        b"GET /SN? HTTP/1.1", b"GET /:SP8T:STATE:5 HTTP/1.1", b"GET /:SP8T:STATE? HTTP/1.1"]


def test_hid_reports_carry_code_42_and_the_ascii_command_nul_padded_to_64_bytes():
    node = testbed.create_node(serial="11905170001", name="hidbytes", scenario="noise")
    dev = testbed.hid_backend().find(node.switch)
    with SectorSwitch.open("mcl-sim:serial=11905170001") as sw:
        sw.set_sector(2)
        assert sw.model() == "RC-1SP8T-A18" and sw.serial_number() == "11905170001"
    sent = dev.reports_out
    assert all(len(r) == p.HID_REPORT_BYTES for r in sent)
    # found by its serial-number report (code 41), then resynchronised with it
    assert sent[0] == bytes((41,)) + bytes(63)
    set_report = next(r for r in sent if r[0] == 42)
    assert set_report == b"*:SP8T:STATE:3" + bytes(64 - 14)
    assert b"*:SP8T:STATE?" + bytes(64 - 13) in sent
    assert b"*MN?" + bytes(60) in sent


def test_simulated_hid_unit_answers_with_the_reports_of_the_references():
    node = testbed.create_node(serial="12308130012", name="hidref", scenario="noise")
    dev = testbed.hid_backend().find(node.switch)
    for out, expected in [(b"*:SP8T:STATE:2", b"*1"), (b"*:SP8T:STATE?", b"*2"),
                          (b"*:SP8T:STATE:9", b"*0"), (b"*:MN?", b"*RC-1SP8T-A18"),
                          (bytes((41,)), b")12308130012"), (bytes((40,)), b"(RC-1SP8T-A18")]:
        dev.write_report(out.ljust(64, b"\0"))
        reply = dev.read_report(1.0)
        assert reply == expected.ljust(64, b"\0"), out
