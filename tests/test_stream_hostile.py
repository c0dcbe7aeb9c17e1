"""The stream against a hostile or careless local user, over real 127.0.0.1 sockets.

The attacker is a plain TCP socket speaking ZMTP 3.0 (:class:`RawPeer`): it sends frames of
any size and any content, as a user with a few lines of Python would, without a libzmq
socket's own bookkeeping (a libzmq SUB would keep a copy of a 64 MiB subscription itself).
Every wait below is for an event (a message, a closed connection, a counter); the module's
time bound is a hang guard only.

* every socket that reads from a peer has a frame limit, and a frame past it cuts the
  connection before it is read: the publisher's XPUB and ROUTER, the client's SUB and DEALER;
* a request over :data:`MAX_REQUEST_BYTES` is answered with an error and counted;
* the CIRs a client can make an agent publish are capped, per client and in total;
* subscriptions get a heartbeat only when they can receive one, and churn does not raise
  the heartbeat rate;
* acceptance: a publisher in its own process keeps its memory and its heartbeat rate while a
  local peer sends a 64 MiB subscription, a 64 MiB request and 10 000 subscribe/unsubscribe
  pairs.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import struct
import threading
import time
from pathlib import Path

import pytest
import zmq
from processes import start, stop_all

from sectormap.tools.session.agent import MAX_CIR_CLIENTS, MAX_CIR_PENDING, NodeAgent
from sectormap.tools.session.sources import SyntheticSweepSource
from sectormap.tools.stream import schema as s
from sectormap.tools.stream.errors import StreamError
from sectormap.tools.stream.net import (
    MAX_REPLY_FRAME_BYTES,
    MAX_REQUEST_BYTES,
    MAX_REQUEST_FRAME_BYTES,
    MAX_SUBSCRIPTION_BYTES,
    REP_ERROR,
    REP_OK,
    REQ_SNAPSHOT,
    StreamClient,
    StreamServer,
)

pytestmark = pytest.mark.usefixtures("time_bound")
TIME_BOUND_S = 180  # a hang guard: a spawned agent imports numpy and zmq on a loaded host
EPHEMERAL = "tcp://127.0.0.1:*"
MiB = 1024 * 1024
HEARTBEAT_TOPIC = s.TOPIC_HEARTBEAT.encode()
SYNC_TIMEOUT_S = 60.0  # StreamClient's bound on a heartbeat or a reply (a hang guard)


# --- a hostile peer ------------------------------------------------------------------------
class RawPeer:
    """A ZMTP 3.0 peer (NULL security) on a plain TCP socket: greeting, READY with
    ``socket_type``, then whatever frames the test writes."""

    def __init__(self, endpoint: str, socket_type: bytes) -> None:
        host, port = endpoint.split("://", 1)[1].rsplit(":", 1)
        self.sock = socket.create_connection((host, int(port)))
        self.sock.sendall(b"\xff" + b"\x00" * 8 + b"\x7f" + bytes([3, 0])
                          + b"NULL".ljust(20, b"\x00") + b"\x00" + b"\x00" * 31)
        self._exact(64)
        self.send(b"\x05READY\x0bSocket-Type" + struct.pack(">I", len(socket_type))
                  + socket_type, command=True)
        while not self._frame()[0]:  # up to the server's READY
            pass

    @staticmethod
    def header(size: int, *, more: bool = False, command: bool = False) -> bytes:
        flags = (1 if more else 0) | (4 if command else 0)
        if size > 255:
            return bytes([flags | 2]) + struct.pack(">Q", size)
        return bytes([flags, size])

    def send(self, data: bytes, *, more: bool = False, command: bool = False) -> None:
        self.sock.sendall(self.header(len(data), more=more, command=command) + data)

    def send_big(self, size: int, start: bytes = b"", *, more: bool = False) -> int:
        """One frame of ``size`` bytes beginning with ``start``, streamed 1 MiB at a time;
        returns how much of it went out before the server cut the connection."""
        sent = 0
        zeros = bytes(MiB)
        try:
            self.sock.sendall(self.header(size, more=more) + start)
            sent = len(start)
            while sent < size:
                n = min(MiB, size - sent)
                self.sock.sendall(zeros[:n])
                sent += n
        except (BrokenPipeError, ConnectionResetError):
            pass
        return sent

    def _exact(self, n: int) -> bytes:
        buf = bytearray()
        while len(buf) < n:
            chunk = self.sock.recv(n - len(buf))
            if not chunk:
                raise ConnectionError("closed by the server")
            buf += chunk
        return bytes(buf)

    def _frame(self) -> tuple[bool, bool, bytes]:
        flags = self._exact(1)[0]
        size = struct.unpack(">Q", self._exact(8))[0] if flags & 2 else self._exact(1)[0]
        return bool(flags & 4), bool(flags & 1), self._exact(size)

    def message(self) -> list[bytes] | None:
        """The next message from the server; ``None`` once the server closed the
        connection."""
        frames: list[bytes] = []
        try:
            while True:
                command, more, data = self._frame()
                if command:
                    continue
                frames.append(data)
                if not more:
                    return frames
        except (ConnectionError, OSError):
            return None

    def close(self) -> None:
        self.sock.close()


def subscribe(topic: bytes) -> bytes:
    return RawPeer.header(len(topic) + 1) + b"\x01" + topic


def unsubscribe(topic: bytes) -> bytes:
    return RawPeer.header(len(topic) + 1) + b"\x00" + topic


def _serve_until(srv: StreamServer, pred) -> None:
    """Serve ``srv`` until ``pred()`` holds (an event; the time bound guards it)."""
    while not pred():
        srv.poll(0.01)


# --- 1. a frame limit on every socket that reads from a peer -------------------------------
def test_the_publisher_cuts_off_a_subscription_longer_than_its_limit():
    with StreamServer(EPHEMERAL, None, heartbeat_interval_s=0.05) as srv:
        srv.poll(0.0)
        peer = RawPeer(srv.pub_endpoint, b"SUB")
        try:
            # one byte past the limit, then a real subscription on the same connection
            peer.sock.sendall(RawPeer.header(MAX_SUBSCRIPTION_BYTES + 1) + b"\x01"
                              + b"x" * MAX_SUBSCRIPTION_BYTES + subscribe(HEARTBEAT_TOPIC))
            got: list = []
            thread = threading.Thread(target=lambda: got.append(peer.message()))
            thread.start()
            while thread.is_alive():  # a heartbeat, if the connection survived; or its end
                srv.poll(0.01)
            thread.join()
        finally:
            peer.close()
        assert got == [None], "the connection survived an oversized subscription"
        assert srv.counters["subscriptions"] == 0
        # a subscription at the limit is read (and, delivering nothing, ignored)
        peer = RawPeer(srv.pub_endpoint, b"SUB")
        try:
            peer.sock.sendall(RawPeer.header(MAX_SUBSCRIPTION_BYTES) + b"\x01"
                              + b"x" * (MAX_SUBSCRIPTION_BYTES - 1))
            _serve_until(srv, lambda: srv.counters["subscriptions_ignored"] == 1)
        finally:
            peer.close()


def test_the_request_socket_cuts_off_a_frame_past_its_read_limit():
    with StreamServer(EPHEMERAL, EPHEMERAL, heartbeat_interval_s=0.05) as srv:
        peer = RawPeer(srv.snapshot_endpoint, b"DEALER")
        try:
            sent = peer.send_big(MAX_REQUEST_FRAME_BYTES + 1, REQ_SNAPSHOT)
            got: list = []
            thread = threading.Thread(target=lambda: got.append(peer.message()))
            thread.start()
            while thread.is_alive():
                srv.poll(0.01)
            thread.join()
        finally:
            peer.close()
        assert got == [None]  # no snapshot: the frame was never read
        assert sent <= MAX_REQUEST_FRAME_BYTES + 1
        assert srv.counters["snapshots"] == 0


def test_a_request_over_the_limit_is_refused_with_an_error_and_counted():
    with StreamServer(EPHEMERAL, EPHEMERAL, heartbeat_interval_s=0.05) as srv:
        result: dict = {}

        def ask(payload: dict) -> None:
            try:
                result["reply"] = c.request("CIRS?", payload, timeout_s=SYNC_TIMEOUT_S)
            except StreamError as exc:
                result["error"] = str(exc)

        with StreamClient(srv.pub_endpoint, srv.snapshot_endpoint) as c:
            for size in (MAX_REQUEST_BYTES + 1, MAX_REQUEST_FRAME_BYTES - 64):
                result.clear()
                thread = threading.Thread(target=ask, args=({"pad": "x" * size},))
                thread.start()
                while thread.is_alive():
                    srv.poll(0.01)
                thread.join()
                assert "exceeds the limit of 65536 bytes" in result.get("error", ""), result
            # a request below the limit is still answered (here: no handler, an error)
            result.clear()
            thread = threading.Thread(target=ask, args=({"pad": "x" * 1000},))
            thread.start()
            while thread.is_alive():
                srv.poll(0.01)
            thread.join()
            assert "unknown request" in result["error"]
        assert srv.counters["oversized_requests"] == 2
        assert srv.counters["bad_requests"] == 3


def _disconnected_or_read(monitor: zmq.Socket, client: StreamClient, sock: zmq.Socket) -> bool:
    """Wait until the hostile server sees the client leave (``True``) or the client has
    something to read (``False``)."""
    poller = zmq.Poller()
    poller.register(monitor, zmq.POLLIN)
    poller.register(sock, zmq.POLLIN)
    ready = dict(poller.poll())
    return monitor in ready and sock not in ready


def test_a_client_drops_a_publisher_that_sends_a_frame_past_the_schema_limit():
    ctx = zmq.Context()
    try:
        pub = ctx.socket(zmq.XPUB)
        pub.linger = 0
        pub.bind(EPHEMERAL)
        monitor = pub.get_monitor_socket(zmq.EVENT_DISCONNECTED)
        with StreamClient(pub.getsockopt_string(zmq.LAST_ENDPOINT), None,
                          topics=(s.TOPIC_MAP,)) as c:
            while pub.recv() != b"\x01" + s.TOPIC_MAP.encode():  # the subscription is in
                pass
            pub.send_multipart([s.TOPIC_MAP.encode(), bytes(MAX_REPLY_FRAME_BYTES + 1)],
                               copy=False)
            # the client cuts the connection at the frame's header (libzmq: a protocol
            # error, so it does not reconnect to this publisher); had it read the frame, it
            # would have counted it malformed
            assert _disconnected_or_read(monitor, c, c.sub), "the client read the frame"
            c.drain()
            assert c.counters["malformed"] == 0 and c.counters["received"] == 0
    finally:
        ctx.destroy(linger=0)


def test_a_client_drops_a_snapshot_server_that_sends_a_frame_past_the_schema_limit():
    ctx = zmq.Context()
    try:
        router = ctx.socket(zmq.ROUTER)
        router.linger = 0
        router.bind(EPHEMERAL)
        monitor = router.get_monitor_socket(zmq.EVENT_DISCONNECTED)
        endpoint = router.getsockopt_string(zmq.LAST_ENDPOINT)
        with StreamClient("tcp://127.0.0.1:1", endpoint, topics=(s.TOPIC_MAP,)) as c:
            c.dealer.send_multipart([b"CIRS?", b"{}"])
            ident, *_ = router.recv_multipart()
            router.send_multipart([ident, REP_OK, json.dumps({"x": "y" * MAX_REPLY_FRAME_BYTES})
                                  .encode()], copy=False)
            assert _disconnected_or_read(monitor, c, c.dealer), "the client read the reply"
    finally:
        ctx.destroy(linger=0)


# --- 2. CIRs on request: capped per client and in total ------------------------------------
def _ask(srv: StreamServer, dealer: zmq.Socket, sweeps: int) -> tuple[bytes, dict]:
    dealer.send_multipart([b"CIRS?", json.dumps({"sweeps": sweeps}).encode()])
    _serve_until(srv, lambda: dealer.poll(0))
    status, body = dealer.recv_multipart()
    return status, json.loads(body)


def test_cir_requests_are_capped_per_client_and_in_total():
    ctx = zmq.Context()
    try:
        with StreamServer(EPHEMERAL, EPHEMERAL, heartbeat_interval_s=0.05) as srv:
            agent = NodeAgent(1, SyntheticSweepSource(1, sweep_rate_hz=1000.0), srv)
            dealers = []
            for _ in range(MAX_CIR_CLIENTS + 8):
                d = ctx.socket(zmq.DEALER)
                d.linger = 0
                d.connect(srv.snapshot_endpoint)
                dealers.append(d)
            # one client asks 200 times for 1000 sweeps: the first request is granted whole,
            # the other 199 are refused and say why
            status, reply = _ask(srv, dealers[0], 1000)
            assert status == REP_OK
            assert reply == {"node_id": 1, "sweeps": 1000, "granted": MAX_CIR_PENDING,
                             "pending": MAX_CIR_PENDING, "pending_total": MAX_CIR_PENDING,
                             "cap": MAX_CIR_PENDING}
            for _ in range(199):
                status, reply = _ask(srv, dealers[0], 1000)
                assert status == REP_ERROR
                assert f"granted 0 of 1000; this client has {MAX_CIR_PENDING} sweeps " \
                       f"pending, the cap is {MAX_CIR_PENDING}" in reply["error"]
            # many clients: each gets the CIRs it asked for, and they overlap (every CIR
            # goes to every subscriber), so the agent's total never exceeds the cap
            for d in dealers[1:]:
                status, reply = _ask(srv, d, 1000)
                assert status == REP_OK and reply["granted"] == MAX_CIR_PENDING, reply
                assert reply["pending_total"] == MAX_CIR_PENDING
            assert agent.cir_sweeps_pending == MAX_CIR_PENDING
            assert agent.counters["cir_requests_refused"] == 199
            # a client's own requests add up to the cap
            status, reply = _ask(srv, dealers[1], 1)
            assert status == REP_ERROR
            for _ in range(3):
                agent.step()
            assert agent.cir_sweeps_pending == MAX_CIR_PENDING - 3
            status, reply = _ask(srv, dealers[1], 10)
            assert status == REP_OK
            assert (reply["granted"], reply["pending"]) == (3, MAX_CIR_PENDING)
            assert agent.cir_sweeps_pending == MAX_CIR_PENDING
            assert srv.counters["sent_cirs"] == 3
    finally:
        ctx.destroy(linger=0)


# --- 3. heartbeats on subscription: only when useful, at most one per interval -------------
def test_subscriptions_get_a_heartbeat_only_when_they_can_receive_one_and_churn_adds_none():
    # an interval long enough that no heartbeat falls due during the test: every heartbeat
    # after the first is one sent for a subscription
    with StreamServer(EPHEMERAL, None, heartbeat_interval_s=3600.0) as srv:
        srv.poll(0.0)
        assert srv.counters["sent_heartbeat"] == 1
        a = RawPeer(srv.pub_endpoint, b"SUB")
        b = RawPeer(srv.pub_endpoint, b"SUB")
        try:
            # unknown topics, a message that is no subscription, a topic without heartbeats
            a.sock.sendall(subscribe(b"bogus") + subscribe(b"mapx") + RawPeer.header(3)
                           + b"\x05hi" + subscribe(b"map") + unsubscribe(b"bogus"))
            a.sock.sendall(subscribe(HEARTBEAT_TOPIC))  # then heartbeats: one, at once
            thread = threading.Thread(target=lambda: got.append(a.message()))
            got: list = []
            thread.start()
            while thread.is_alive():
                srv.poll(0.01)
            thread.join()
            assert got[0][0] == HEARTBEAT_TOPIC
            assert srv.counters["subscriptions_ignored"] == 4
            assert srv.counters["subscriptions"] == 2  # map, heartbeat
            assert srv.counters["sent_heartbeat"] == 2
            # 500 subscribe/unsubscribe pairs, another subscriber, the same subscription
            # twice: the heartbeat that went out early stands for all of them
            b.sock.sendall((subscribe(HEARTBEAT_TOPIC) + unsubscribe(HEARTBEAT_TOPIC)) * 500
                           + subscribe(b"") + subscribe(HEARTBEAT_TOPIC)
                           + subscribe(HEARTBEAT_TOPIC))
            _serve_until(srv, lambda: srv.counters["subscriptions"] == 2 + 500 + 3)
            assert srv.counters["sent_heartbeat"] == 2
            assert srv.counters["heartbeats_early"] == 1
        finally:
            a.close()
            b.close()


# --- 4. the survey takes the stream options ------------------------------------------------
# (tests/test_stream_survey.py)


# --- acceptance: memory and heartbeats of a publisher process under attack -----------------
HEARTBEAT_S = 0.2
ATTACK_PAIRS = 10_000
RSS_BOUND_MB = 50.0
RSS_ABORT_MB = 300.0  # the attack is stopped (the publisher killed) past this: a guard
SMALL_ATTACK_WINDOW_S = 3.0  # the pairs are spread over at least this long


def _status(pid: int, field: str) -> float:
    """``field`` (VmRSS, VmHWM) of process ``pid`` in MB."""
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith(field + ":"):
            return int(line.split()[1]) / 1024
    raise AssertionError(f"no {field} in /proc/{pid}/status")


class RssWatch(threading.Thread):
    """Samples a process's RSS; kills it when it passes ``abort_mb`` (the attack would
    take the machine's memory otherwise)."""

    def __init__(self, pid: int, abort_mb: float) -> None:
        super().__init__(daemon=True)
        self.pid, self.abort_mb = pid, abort_mb
        self.peak = 0.0
        self.killed = False
        self.done = threading.Event()

    def run(self) -> None:
        while not self.done.is_set():
            try:
                rss = _status(self.pid, "VmRSS")
            except (OSError, AssertionError):
                return
            self.peak = max(self.peak, rss)
            if rss > self.abort_mb:
                self.killed = True
                os.kill(self.pid, signal.SIGKILL)
                return
            self.done.wait(0.002)


def _attack(pub: str, snapshot: str, report: dict) -> None:
    """A 64 MiB subscription, a 64 MiB request, then 10 000 subscribe/unsubscribe pairs of
    ``heartbeat`` (spread over a few seconds), then a subscription whose first heartbeat
    marks the end of the attack (the publisher has read every earlier one by then)."""
    peer = RawPeer(pub, b"SUB")
    report["subscription_sent"] = peer.send_big(64 * MiB, b"\x01heartbeat")
    peer.close()
    peer = RawPeer(snapshot, b"DEALER")
    peer.send(b"CIRS?", more=True)
    report["request_sent"] = peer.send_big(64 * MiB, b'{"sweeps": 1, "pad": "')
    peer.close()
    peer = RawPeer(pub, b"SUB")
    batches = 100
    pair = subscribe(HEARTBEAT_TOPIC) + unsubscribe(HEARTBEAT_TOPIC)
    t0 = time.monotonic()
    for k in range(batches):
        peer.sock.sendall(pair * (ATTACK_PAIRS // batches))
        time.sleep(max(0.0, t0 + (k + 1) * SMALL_ATTACK_WINDOW_S / batches - time.monotonic()))
    marked = time.monotonic()
    peer.sock.sendall(subscribe(HEARTBEAT_TOPIC))
    while True:
        msg = peer.message()
        if msg is None:
            report["end"] = None
            break
        if msg[0] == HEARTBEAT_TOPIC and json.loads(msg[1])["t_mono_s"] >= marked:
            report["end"] = json.loads(msg[1])["t_mono_s"]
            break
    peer.close()


def test_a_publisher_process_keeps_its_memory_and_heartbeat_rate_under_a_local_attack():
    proc, ready = start("agent", "--node", "1", "--source", "synthetic", "--pub", EPHEMERAL,
                        "--snapshot", EPHEMERAL, "--heartbeat-s", str(HEARTBEAT_S),
                        what="agent")
    watch = None
    try:
        with StreamClient(ready["pub"], ready["snapshot"], topics=(s.TOPIC_ECHOES,),
                          heartbeat_events=True) as honest:
            honest.sync(SYNC_TIMEOUT_S)
            beats: list[float] = []
            while len(beats) < 10:  # the agent at work before the baseline
                ev = honest.recv(1.0)
                if ev is not None and ev.kind == "heartbeat":
                    beats.append(ev.message.t_mono_s)
            baseline = _status(proc.pid, "VmRSS")
            Path(f"/proc/{proc.pid}/clear_refs").write_text("5")  # VmHWM := VmRSS
            watch = RssWatch(proc.pid, baseline + RSS_ABORT_MB)
            watch.start()
            report: dict = {}
            t_start = time.monotonic()
            attacker = threading.Thread(target=_attack, args=(ready["pub"], ready["snapshot"],
                                                              report), daemon=True)
            attacker.start()
            while attacker.is_alive():  # the honest subscriber reads all along
                ev = honest.recv(0.05)
                if ev is not None and ev.kind == "heartbeat":
                    beats.append(ev.message.t_mono_s)
                if watch.killed:
                    break
            attacker.join(SYNC_TIMEOUT_S)
            assert not watch.killed, f"publisher RSS passed {RSS_ABORT_MB} MB over baseline"
            peak = max(_status(proc.pid, "VmHWM"), watch.peak)
            t_end = report["end"]
            assert t_end is not None, "the publisher dropped the attacker's last connection"
            while not beats or beats[-1] < t_end:  # every heartbeat up to the marker
                ev = honest.recv(1.0)
                if ev is not None and ev.kind == "heartbeat":
                    beats.append(ev.message.t_mono_s)
            gaps = honest.counters["gaps"]
        watch.done.set()
        window = t_end - t_start
        in_window = sum(t_start <= t <= t_end for t in beats)
        expected = window / HEARTBEAT_S
        print(f"baseline {baseline:.1f} MB, peak +{peak - baseline:.1f} MB; subscription "
              f"sent {report['subscription_sent']} B, request sent {report['request_sent']} B; "
              f"{in_window} heartbeats in {window:.2f} s (expected {expected:.1f})")
        assert peak - baseline <= RSS_BOUND_MB
        # amplification is the fault: never more than one heartbeat per interval (+ the
        # one sent early for a subscription, + one for the window's edges); a publisher
        # starved by a loaded machine may skip some, but never goes silent for long
        assert in_window <= expected + 2
        assert in_window >= expected / 4
        assert gaps == 0
        # the oversized frames were cut off at their header, not read
        assert report["subscription_sent"] < 64 * MiB and report["request_sent"] < 64 * MiB
    finally:
        if watch is not None:
            watch.done.set()
        codes = stop_all([proc])
    assert codes == [0]
