"""Map-stream sockets: the publisher with its clone-pattern snapshot server, and the client.

Server side (:class:`StreamServer`): an XPUB socket publishes every message with a
per-topic sequence number; a ROUTER socket answers snapshot requests with the latest
message of every (topic, key) followed by the last sequence number of every topic, as in
the ZeroMQ Guide's Clone pattern. A slow subscriber never slows the publisher: XPUB drops
for that subscriber at its high-water mark and the subscriber sees the gap in the sequence
numbers. Heartbeats carry the last sequence number of every topic, so trailing losses are
seen too; the publisher's last message, the end-of-stream heartbeat (:meth:`StreamServer.end`),
is repeated until every subscriber has acknowledged it, so a subscriber can account for every
update up to the very end. CURVE encryption and authentication are optional
(:class:`CurveServerKeys`).

Client side (:class:`StreamClient`): subscribe first, wait until the subscription is live,
ask for a snapshot, then apply only updates newer than it; report gaps, publisher restarts
(new publisher id), missing heartbeats, the end of the stream and malformed messages as
:class:`StreamEvent`. Every update from the snapshot on is either received (an ``update``)
or reported missing (a ``gap``) once a heartbeat or the end of the stream announces it.
"""

from __future__ import annotations

import collections
import json
import logging
import os
import secrets
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import zmq
import zmq.auth
from zmq.auth.thread import ThreadAuthenticator

from sectormap.firmware_iface.base import ConfigError
from sectormap.tools.stream import schema as s
from sectormap.tools.stream.errors import StreamError

log = logging.getLogger(__name__)

# Snapshot/request protocol on the ROUTER socket (frame 0 of a request or reply).
REQ_SNAPSHOT = b"SNAPSHOT?"
REP_SNAPSHOT_ITEM = b"SNAP"
REP_SNAPSHOT_END = b"END"
REP_OK = b"OK"
REP_ERROR = b"ERROR"
MAX_REQUEST_BYTES = 64 * 1024  # a request (its frames together); a longer one is refused
# What a socket reads from a peer. libzmq checks ZMQ_MAXMSGSIZE against every frame before it
# allocates the frame, and drops the connection of a peer that sends a longer one (the frame is
# never read, so it cannot be answered or counted).
# XPUB: the longest real subscription is 39 bytes (flag + "ended/" + 32 hex); the limit also
# applies to the handshake's frames (a CURVE INITIATE is about 300 bytes)
MAX_SUBSCRIPTION_BYTES = 1024
# XPUB: subscriptions queued per connection while the socket is not in use (libzmq stops
# reading the connection then; whenever the socket is used it moves them to its own queue)
SUBSCRIPTION_RCVHWM = 16
MAX_REQUEST_FRAME_BYTES = 1024 * 1024  # ROUTER: up to here a request is read and refused
REQUEST_RCVHWM = 8  # ROUTER: requests queued per connection before libzmq stops reading
MAX_REPLY_FRAME_BYTES = max(s.MAX_FRAME_BYTES, s.MAX_HEADER_BYTES)  # SUB, DEALER: the schema's
MAX_SUBSCRIPTIONS_PER_POLL = 1000  # (un)subscriptions read per poll; the rest wait for the next
MAX_REQUESTS_PER_POLL = 100
MAX_STATE_ENTRIES = 1024  # (topic, key) pairs a client keeps; keys come from the network
END_REPEAT_S = 0.01  # the end-of-stream heartbeat is repeated this often until acknowledged
END_LINGER_MS = 100  # a closing publisher whose end was not acknowledged by every subscriber
END_ACK_PREFIX = "ended/"  # + publisher id: the subscription that acknowledges the end
_HEARTBEAT_TOPIC = s.TOPIC_HEARTBEAT.encode("ascii")
_TOPIC_BYTES = tuple(t.encode("ascii") for t in s.TOPICS)


def subscription_delivers(prefix: bytes, topic: bytes | None = None) -> bool:
    """Whether a subscription to ``prefix`` delivers ``topic`` (``None``: any topic)."""
    return any(t.startswith(prefix) for t in (_TOPIC_BYTES if topic is None else (topic,)))


def end_ack_topic(publisher: str) -> bytes:
    """The subscription a client makes (and may drop at once) to acknowledge ``publisher``'s
    end of stream. No topic starts with it, so it delivers nothing."""
    return (END_ACK_PREFIX + publisher).encode("ascii")


def new_publisher_id() -> str:
    """A fresh random 128-bit publisher id (32 hex characters)."""
    return secrets.token_hex(s.PUBLISHER_ID_HEX_CHARS // 2)


# --- CURVE ---------------------------------------------------------------------------------
@dataclass(frozen=True)
class CurveServerKeys:
    """CURVE settings of a server: its secret certificate file (``NAME.key_secret`` as
    written by ``sectormap keys``) and the directory of authorised clients' public
    certificates (``*.key``)."""

    secret_file: Path
    authorized_dir: Path


@dataclass(frozen=True)
class CurveClientKeys:
    """CURVE settings of a client: its own secret certificate file and the server's public
    certificate file."""

    secret_file: Path
    server_public_file: Path


def create_key_pair(key_dir: str | os.PathLike, name: str) -> tuple[Path, Path]:
    """Write ``NAME.key`` (public) and ``NAME.key_secret`` into ``key_dir``; return both paths.

    Refuses to overwrite an existing pair (raises :class:`ConfigError`).
    """
    d = Path(key_dir)
    if not name or "/" in name or name.startswith("."):
        raise ConfigError(f"key name must be a plain file name, got {name!r}", key="name",
                          value=name)
    pub, sec = d / f"{name}.key", d / f"{name}.key_secret"
    if pub.exists() or sec.exists():
        raise ConfigError(f"key pair {name!r} already exists in {d}", key="name", value=name)
    d.mkdir(parents=True, exist_ok=True)
    pub_s, sec_s = zmq.auth.create_certificates(d, name)
    os.chmod(sec_s, 0o600)
    return Path(pub_s), Path(sec_s)


def _load_secret(path: Path) -> tuple[bytes, bytes]:
    try:
        public, secret = zmq.auth.load_certificate(path)
    except (OSError, ValueError) as exc:
        raise ConfigError(f"cannot read CURVE certificate {path}: {exc}", key="curve",
                          value=str(path)) from exc
    if not secret:
        raise ConfigError(f"{path} holds no secret key; give the NAME.key_secret file",
                          key="curve", value=str(path))
    return public, secret


def _load_public(path: Path) -> bytes:
    try:
        public, _ = zmq.auth.load_certificate(path)
    except (OSError, ValueError) as exc:
        raise ConfigError(f"cannot read CURVE certificate {path}: {exc}", key="curve",
                          value=str(path)) from exc
    return public


def _apply_client_curve(sock: zmq.Socket, curve: CurveClientKeys | None) -> None:
    if curve is None:
        return
    public, secret = _load_secret(Path(curve.secret_file))
    sock.curve_publickey = public
    sock.curve_secretkey = secret
    sock.curve_serverkey = _load_public(Path(curve.server_public_file))


# --- server --------------------------------------------------------------------------------
RequestHandler = Callable[[str, dict, bytes], dict]


class StreamServer:
    """Publisher (XPUB) plus snapshot/request server (ROUTER) of one stream.

    ``pub_endpoint`` / ``snapshot_endpoint``: ZeroMQ endpoints to bind (``tcp://127.0.0.1:*``
    picks a free port; read :attr:`pub_endpoint` afterwards). ``snapshot_endpoint=None``
    runs without a snapshot server. ``sndhwm``: messages queued per subscriber before the
    socket drops for that subscriber. ``heartbeat_interval_s``: time between heartbeats (one
    per interval; see :meth:`poll`). ``request_handler(name, payload, client) -> reply``
    answers requests other than snapshots; ``client`` is the requesting connection's
    routing id (opaque bytes, new for every connection); it raises :class:`StreamError`,
    :class:`ConfigError` or :class:`ValueError` to refuse a request.
    ``sndbuf_bytes``: the kernel send buffer of each subscriber connection (``None``: the
    system's). ``end_timeout_s``: how long :meth:`close` waits for the end-of-stream
    message (see :meth:`end`).

    Not thread-safe: call :meth:`publish` and :meth:`poll` from one thread.
    """

    def __init__(self, pub_endpoint: str = s.DEFAULT_MAP_ENDPOINT,
                 snapshot_endpoint: str | None = s.DEFAULT_MAP_SNAPSHOT_ENDPOINT, *,
                 sndhwm: int = s.DEFAULT_SNDHWM,
                 heartbeat_interval_s: float = s.DEFAULT_HEARTBEAT_INTERVAL_S,
                 curve: CurveServerKeys | None = None,
                 request_handler: RequestHandler | None = None,
                 snapshot_topics: Iterable[str] = (s.TOPIC_MAP, s.TOPIC_POSES, s.TOPIC_ECHOES,
                                                   s.TOPIC_CIRS),
                 sndbuf_bytes: int | None = None,
                 end_timeout_s: float = s.DEFAULT_END_TIMEOUT_S) -> None:
        if not heartbeat_interval_s > 0:
            raise ConfigError(f"heartbeat_interval_s must be > 0, got {heartbeat_interval_s!r}",
                              key="heartbeat_interval_s", value=heartbeat_interval_s)
        if not (isinstance(sndhwm, int) and sndhwm >= 1):
            raise ConfigError(f"sndhwm must be an integer >= 1, got {sndhwm!r}", key="sndhwm",
                              value=sndhwm)
        if not end_timeout_s >= 0:
            raise ConfigError(f"end_timeout_s must be >= 0, got {end_timeout_s!r}",
                              key="end_timeout_s", value=end_timeout_s)
        self.publisher_id = new_publisher_id()
        self.heartbeat_interval_s = float(heartbeat_interval_s)
        self.end_timeout_s = float(end_timeout_s)
        self.ended = False  # the end-of-stream message went out: nothing more is published
        self._end_frames: list[bytes] = []
        self._end_ack_topic = end_ack_topic(self.publisher_id)
        self._end_acks = 0  # subscribers (still connected) that acknowledged the end
        self._heartbeat_subscribers = 0  # subscriptions to heartbeat less unsubscriptions
        self._closed = False
        self.request_handler = request_handler
        self.snapshot_topics = frozenset(snapshot_topics)
        self.last_seq: dict[str, int] = {t: 0 for t in s.TOPICS}
        self.counters: collections.Counter[str] = collections.Counter()
        # further counters the heartbeat reports, by group (the agent's, the fusion's)
        self.counter_groups: dict[str, collections.Counter[str]] = {}
        self._latest: dict[tuple[str, str], list[bytes]] = {}
        self._next_heartbeat = 0.0  # when the next heartbeat is due (a grid of the interval)
        self._heartbeat_ahead = False  # the heartbeat due then went out early (a welcome)
        self._welcome_wanted = False  # a new subscription waits for a heartbeat
        self._ctx = zmq.Context()
        self._auth: ThreadAuthenticator | None = None
        try:
            self.xpub = self._ctx.socket(zmq.XPUB)
            self.xpub.linger = 0
            self.xpub.sndhwm = sndhwm
            if sndbuf_bytes is not None:
                self.xpub.setsockopt(zmq.SNDBUF, sndbuf_bytes)
            self.xpub.setsockopt(zmq.XPUB_VERBOSER, 1)
            # a subscription is a topic prefix: a longer one is a peer's attack on memory
            # (libzmq keeps every subscription, a few dozen bytes for each byte of it)
            self.xpub.setsockopt(zmq.MAXMSGSIZE, MAX_SUBSCRIPTION_BYTES)
            self.xpub.rcvhwm = SUBSCRIPTION_RCVHWM
            self.router = None
            if snapshot_endpoint is not None:
                self.router = self._ctx.socket(zmq.ROUTER)
                self.router.linger = 0
                self.router.rcvhwm = REQUEST_RCVHWM
                self.router.setsockopt(zmq.MAXMSGSIZE, MAX_REQUEST_FRAME_BYTES)
            if curve is not None:
                self._start_curve(curve)
            self.pub_endpoint = _bind(self.xpub, pub_endpoint)
            self.snapshot_endpoint = (_bind(self.router, snapshot_endpoint)
                                      if self.router is not None else None)
        except BaseException:
            self.close()
            raise
        log.info("stream publisher %s on %s (snapshot %s)", self.publisher_id,
                 self.pub_endpoint, self.snapshot_endpoint)

    def _start_curve(self, curve: CurveServerKeys) -> None:
        public, secret = _load_secret(Path(curve.secret_file))
        if not Path(curve.authorized_dir).is_dir():
            raise ConfigError(f"authorised-keys directory {curve.authorized_dir} does not "
                              f"exist", key="authorized_dir", value=str(curve.authorized_dir))
        self._auth = ThreadAuthenticator(self._ctx, log=logging.getLogger(__name__ + ".auth"))
        self._auth.start()
        self._auth.configure_curve(domain="*", location=str(curve.authorized_dir))
        for sock in (self.xpub, self.router):
            if sock is None:
                continue
            sock.curve_secretkey = secret
            sock.curve_publickey = public
            sock.curve_server = True

    # -- publishing --
    def publish(self, topic: str, body: dict | None = None,
                arrays: dict[str, np.ndarray] | None = None, *, key: str = "") -> int:
        """Encode and send one message; return its sequence number.

        Never blocks: a subscriber whose queue is full misses the message (it sees the gap);
        a send the socket refuses outright is counted in ``counters["send_dropped"]``.
        Raises :class:`StreamError` after :meth:`end`.
        """
        s._check_topic(topic)
        if self.ended:
            raise StreamError(f"stream {self.publisher_id} has ended: nothing more is published")
        seq = self.last_seq[topic] + 1
        frames = s.encode(topic, publisher=self.publisher_id, seq=seq,
                          t_mono_s=time.monotonic(), t_wall_s=time.time(), body=body,
                          arrays=arrays, key=key)
        self.last_seq[topic] = seq
        self._send(frames)
        self.counters[f"sent_{topic}"] += 1
        if topic in self.snapshot_topics:
            self._latest[(topic, key)] = frames
        if topic != s.TOPIC_HEARTBEAT:
            self._heartbeat_if_due()
        return seq

    def _send(self, frames: list[bytes]) -> None:
        try:
            self.xpub.send_multipart(frames, flags=zmq.NOBLOCK, copy=len(frames[-1]) < 65536)
        except zmq.Again:
            self.counters["send_dropped"] += 1

    def _heartbeat_body(self, end: bool = False) -> dict:
        last = dict(self.last_seq)
        last[s.TOPIC_HEARTBEAT] += 1  # the heartbeat's own number
        counters = {"stream": dict(self.counters),
                    **{name: dict(c) for name, c in self.counter_groups.items()}}
        return s.heartbeat_body(last, self.heartbeat_interval_s, counters, end=end)

    def heartbeat(self) -> int:
        """Send a heartbeat now (it carries every topic's last sequence number); the next
        one is due an interval later."""
        self._next_heartbeat = time.monotonic() + self.heartbeat_interval_s
        self._heartbeat_ahead = self._welcome_wanted = False
        return self.publish(s.TOPIC_HEARTBEAT, self._heartbeat_body())

    def _heartbeat_if_due(self) -> None:
        """The periodic heartbeat: due every ``heartbeat_interval_s`` on a fixed grid (a late
        one does not delay the next; missed ones are skipped, never sent in a burst). When
        the one due now already went out early for a new subscriber, it is not sent again,
        unless another subscriber waits for one: then it goes out now, early for the next."""
        now = time.monotonic()
        if self.ended or now < self._next_heartbeat:
            return
        self._next_heartbeat += self.heartbeat_interval_s
        if self._next_heartbeat <= now:
            self._next_heartbeat = now + self.heartbeat_interval_s
        if self._heartbeat_ahead:
            self._heartbeat_ahead = False
            if not self._welcome_wanted:
                return
            self._heartbeat_ahead = True
            self.counters["heartbeats_early"] += 1
        self._welcome_wanted = False
        self.publish(s.TOPIC_HEARTBEAT, self._heartbeat_body())

    def _welcome(self) -> None:
        """A new subscription to heartbeats wants one at once (its arrival proves the
        subscription live). It gets the next interval's heartbeat early, unless that went out
        early already: then it waits for the one after, which is sent when it is due. So
        subscription churn never raises the rate above one heartbeat per interval (plus
        the one sent early)."""
        if self.ended:
            return
        if self._heartbeat_ahead:
            self._welcome_wanted = True
            return
        self._heartbeat_ahead = True
        self._welcome_wanted = False
        self.counters["heartbeats_early"] += 1
        self.publish(s.TOPIC_HEARTBEAT, self._heartbeat_body())

    def end(self, timeout_s: float | None = None) -> bool:
        """End the stream with the end-of-stream heartbeat (``body.end`` true, the final
        ``last_seq`` of every topic) and make sure every subscriber gets it.

        The first call sends it; from then on :meth:`publish` refuses and no heartbeat is
        sent. A subscriber whose queue is full misses it like any message, so it is
        repeated (every :data:`END_REPEAT_S`) until every subscriber of ``heartbeat`` has
        acknowledged it (subscribed to ``ended/<publisher>``, as :class:`StreamClient` does
        on receipt) or left, for up to ``timeout_s`` seconds (``None``: as long as it
        takes), serving subscriptions and snapshot requests meanwhile. Returns ``True``
        when every one has; ``False`` when some had not by then (call again to wait
        longer). The publisher never waits for a subscriber before its end.
        """
        if timeout_s is not None and not timeout_s >= 0:
            raise ConfigError(f"end timeout must be >= 0 s, got {timeout_s!r}", key="timeout_s",
                              value=timeout_s)
        deadline = None if timeout_s is None else time.monotonic() + timeout_s
        if not self.ended:
            self._end_frames = s.encode(
                s.TOPIC_HEARTBEAT, publisher=self.publisher_id,
                seq=self.last_seq[s.TOPIC_HEARTBEAT] + 1, t_mono_s=time.monotonic(),
                t_wall_s=time.time(), body=self._heartbeat_body(end=True))
            self.ended = True
            self.last_seq[s.TOPIC_HEARTBEAT] += 1
            self.counters["sent_heartbeat"] += 1
            self._send(self._end_frames)
            log.info("stream publisher %s ended at %s", self.publisher_id, self.last_seq)
        while True:
            self._drain_subscriptions()
            if self._end_acks >= self._heartbeat_subscribers:
                return True
            if deadline is not None and time.monotonic() >= deadline:
                return False
            self._serve(END_REPEAT_S)
            self.counters["end_repeats"] += 1
            self._send(self._end_frames)

    @property
    def subscribers(self) -> int:
        """Subscribers connected now, as their subscriptions to ``heartbeat`` count them
        (as of the last time the subscriptions were read: :meth:`poll`, :meth:`end`)."""
        return self._heartbeat_subscribers

    @property
    def end_pending(self) -> int:
        """Subscribers of ``heartbeat`` that have not acknowledged the end (0 before it)."""
        if not self.ended:
            return 0
        return max(0, self._heartbeat_subscribers - self._end_acks)

    # -- serving --
    def sockets(self) -> list[zmq.Socket]:
        """The sockets to register with a caller's :class:`zmq.Poller` (POLLIN)."""
        return [sock for sock in (self.xpub, self.router) if sock is not None]

    def poll(self, timeout_s: float = 0.0) -> None:
        """Serve snapshot requests and subscriptions, waiting up to ``timeout_s`` seconds;
        send a heartbeat when one is due (none after :meth:`end`).

        Heartbeats are due every ``heartbeat_interval_s``. A new subscription that delivers
        heartbeats (``heartbeat`` or a prefix of it) gets one at once, in place of the next
        one due; when that one went out early already, the subscriber gets the next due. At
        most one heartbeat per interval goes out however subscribers come and go (plus
        one sent early), and two are at most two intervals apart."""
        now = time.monotonic()
        wait = timeout_s if self.ended else max(0.0, min(timeout_s, self._next_heartbeat - now))
        self._serve(wait)
        self._heartbeat_if_due()

    def _serve(self, wait_s: float) -> None:
        poller = zmq.Poller()
        for sock in self.sockets():
            poller.register(sock, zmq.POLLIN)
        self.handle_ready(dict(poller.poll(int(wait_s * 1000))))

    def handle_ready(self, ready: dict) -> None:
        """Service the sockets a caller's poller reported readable."""
        if self.xpub in ready:
            self._drain_subscriptions()
        if self.router is not None and self.router in ready:
            for _ in range(MAX_REQUESTS_PER_POLL):
                try:
                    msg = self.router.recv_multipart(zmq.NOBLOCK)
                except zmq.Again:
                    break
                self._handle_request(msg)

    def _drain_subscriptions(self) -> None:
        welcome = False
        for _ in range(MAX_SUBSCRIPTIONS_PER_POLL):
            try:
                sub = self.xpub.recv(zmq.NOBLOCK)
            except zmq.Again:
                break
            # XPUB_VERBOSER: every (un)subscription of every subscriber, also the ones a
            # leaving subscriber's connection drops, so these counts are exact for clients
            # that subscribe to a topic once (as StreamClient does)
            flag, topic = sub[:1], sub[1:]
            if flag not in (b"\x00", b"\x01"):  # a message, not a subscription
                self.counters["subscriptions_ignored"] += 1
            elif topic == self._end_ack_topic:  # kept by the subscriber while it stays
                self._end_acks = max(0, self._end_acks + (1 if flag == b"\x01" else -1))
            elif not subscription_delivers(topic):  # no topic starts with it
                self.counters["subscriptions_ignored"] += 1
            elif flag == b"\x01":
                self.counters["subscriptions"] += 1
                if topic == _HEARTBEAT_TOPIC:
                    self._heartbeat_subscribers += 1
                # only a subscriber that receives heartbeats can use one
                welcome = welcome or subscription_delivers(topic, _HEARTBEAT_TOPIC)
            elif topic == _HEARTBEAT_TOPIC:
                self._heartbeat_subscribers = max(0, self._heartbeat_subscribers - 1)
        if welcome:
            # A new subscriber: a heartbeat tells it its subscription is live and gives it
            # the last sequence numbers (at once, or at the next interval: see poll).
            self._welcome()

    def _handle_request(self, msg: list[bytes]) -> None:
        if len(msg) < 2:
            self.counters["bad_requests"] += 1
            return
        ident, name = msg[0], msg[1]
        size = sum(len(f) for f in msg[1:])
        if size > MAX_REQUEST_BYTES:
            self.counters["bad_requests"] += 1
            self.counters["oversized_requests"] += 1
            self._reply(ident, REP_ERROR, {"error": f"request of {size} bytes exceeds the "
                                                    f"limit of {MAX_REQUEST_BYTES} bytes",
                                           "limit": MAX_REQUEST_BYTES})
            return
        if name == REQ_SNAPSHOT:
            topics = None
            if len(msg) > 2 and msg[2]:
                topics = set(msg[2].decode("ascii", "replace").split(","))
            self._send_snapshot(ident, topics)
            return
        try:
            payload = json.loads(msg[2].decode("utf-8"), parse_constant=s._reject_constant) \
                if len(msg) > 2 and msg[2] else {}
            if not isinstance(payload, dict):
                raise ValueError("request payload must be a JSON object")
            if self.request_handler is None:
                raise StreamError(f"unknown request {name[:40]!r}")
            reply = self.request_handler(name.decode("ascii"), payload, ident)
            self._reply(ident, REP_OK, reply)
            self.counters["requests"] += 1
        except (ValueError, RecursionError, StreamError, ConfigError) as exc:
            self.counters["bad_requests"] += 1
            self._reply(ident, REP_ERROR, {"error": str(exc)})

    def _reply(self, ident: bytes, status: bytes, payload: dict) -> None:
        try:
            self.router.send_multipart([ident, status, json.dumps(payload).encode()],
                                       flags=zmq.NOBLOCK)
        except zmq.ZMQError:
            self.counters["reply_dropped"] += 1

    def _send_snapshot(self, ident: bytes, topics: set[str] | None) -> None:
        items = [f for (t, _), f in sorted(self._latest.items())
                 if topics is None or t in topics]
        try:
            for frames in items:
                self.router.send_multipart([ident, REP_SNAPSHOT_ITEM, *frames],
                                           flags=zmq.NOBLOCK)
            end = {"publisher": self.publisher_id, "last_seq": dict(self.last_seq),
                   "count": len(items)}
            self.router.send_multipart([ident, REP_SNAPSHOT_END, json.dumps(end).encode()],
                                       flags=zmq.NOBLOCK)
            self.counters["snapshots"] += 1
        except zmq.ZMQError:
            self.counters["reply_dropped"] += 1

    def close(self) -> None:
        """End the stream (:meth:`end` with ``end_timeout_s``), close the sockets (giving
        a subscriber that did not acknowledge the end :data:`END_LINGER_MS` more to take
        it), stop the authenticator and terminate the context. Idempotent."""
        if self._closed:
            return
        self._closed = True
        xpub = getattr(self, "xpub", None)
        bound = getattr(self, "pub_endpoint", None) is not None
        acked = False
        try:
            if xpub is not None and bound:
                acked = self.end(self.end_timeout_s)
                if not acked:
                    log.info("stream publisher %s: %d subscriber(s) did not acknowledge its end "
                             "within %.1f s", self.publisher_id, self.end_pending,
                             self.end_timeout_s)
        finally:
            router = getattr(self, "router", None)
            if router is not None:
                router.close(linger=0)
            if xpub is not None:
                # every subscriber has the end: nothing left to deliver; else a last chance
                xpub.close(linger=0 if acked or not bound else END_LINGER_MS)
            if self._auth is not None:
                self._auth.stop()
                self._auth = None
            self._ctx.term()  # returns once the queued messages left or the linger passed

    def __enter__(self) -> StreamServer:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _bind(sock: zmq.Socket, endpoint: str) -> str:
    try:
        sock.bind(endpoint)
    except zmq.ZMQError as exc:
        raise StreamError(f"cannot bind stream socket to {endpoint}: {exc}") from exc
    return sock.getsockopt_string(zmq.LAST_ENDPOINT)


# --- client --------------------------------------------------------------------------------
@dataclass(frozen=True)
class StreamEvent:
    """Something a client saw.

    ``kind``: ``"snapshot"`` (a message from the snapshot), ``"update"`` (a new message in
    sequence), ``"heartbeat"`` (only when asked for), ``"gap"`` (``detail``: topic, first,
    last, count of missing sequence numbers), ``"end"`` (the publisher ended its stream; the
    end-of-stream heartbeat, ``detail``: publisher, last_seq; any tail it announced was
    reported as a gap just before), ``"restart"`` (new publisher id; ``detail``: old, new),
    ``"heartbeat_missing"`` (``detail``: silent_s), ``"heartbeat_resumed"``, ``"malformed"``
    (``detail``: error).
    """

    kind: str
    message: s.Message | None = None
    detail: dict = field(default_factory=dict)

    @property
    def topic(self) -> str | None:
        if self.message is not None:
            return self.message.topic
        return self.detail.get("topic")


class StreamClient:
    """Subscriber of one stream with clone-pattern synchronisation and loss reporting.

    ``pub_endpoint``: the publisher's endpoint; ``snapshot_endpoint``: its ROUTER (``None``
    to skip snapshots). ``topics``: topics to subscribe to. ``rcvhwm``: messages queued in
    this process before ZeroMQ drops. ``heartbeat_events``: also report every heartbeat as
    a ``"heartbeat"`` event (they are always used for liveness and loss accounting, and the
    last one is in :attr:`last_heartbeat`). Call :meth:`sync` once (snapshot), then
    :meth:`recv`.
    ``state`` holds the latest message of every (topic, key) seen. ``ended`` is true once
    the publisher ended its stream (an ``"end"`` event); from then on, for every subscribed
    topic, the updates received after the snapshot (``counters["updates_<topic>"]``) plus
    those reported missing (``counters["missing_<topic>"]``) are exactly the updates it
    published after the snapshot.
    """

    def __init__(self, pub_endpoint: str = s.DEFAULT_MAP_ENDPOINT,
                 snapshot_endpoint: str | None = s.DEFAULT_MAP_SNAPSHOT_ENDPOINT, *,
                 topics: Iterable[str] = s.TOPICS, rcvhwm: int = s.DEFAULT_RCVHWM,
                 curve: CurveClientKeys | None = None,
                 rcvbuf_bytes: int | None = None, heartbeat_events: bool = False) -> None:
        topics = tuple(topics)
        for t in topics:
            s._check_topic(t)
        # heartbeat is always subscribed, and last: its arrival then proves every earlier
        # subscription live (one ordered pipe), which sync() relies on
        self.topics = tuple(t for t in topics if t != s.TOPIC_HEARTBEAT) + (s.TOPIC_HEARTBEAT,)
        self.pub_endpoint = pub_endpoint
        self.snapshot_endpoint = snapshot_endpoint
        self.publisher: str | None = None
        self.last_seq: dict[str, int] = {}
        self.state: dict[tuple[str, str], s.Message] = {}
        self.counters: collections.Counter[str] = collections.Counter()
        self.heartbeat_interval_s = s.DEFAULT_HEARTBEAT_INTERVAL_S
        self.last_heartbeat: s.Message | None = None  # its body has the publisher's counters
        self._last_heartbeat = time.monotonic()
        self._heartbeat_missing = False
        self.ended = False
        self._acked: bytes | None = None  # the end acknowledgement subscribed to
        self._events: collections.deque[StreamEvent] = collections.deque()
        self._synced = snapshot_endpoint is None
        self._curve = curve
        self._heartbeat_events = heartbeat_events
        self._ctx = zmq.Context()
        try:
            self.sub = self._ctx.socket(zmq.SUB)
            self.sub.linger = 0
            self.sub.rcvhwm = rcvhwm
            if rcvbuf_bytes is not None:
                self.sub.setsockopt(zmq.RCVBUF, rcvbuf_bytes)
            self.sub.setsockopt(zmq.MAXMSGSIZE, MAX_REPLY_FRAME_BYTES)
            _apply_client_curve(self.sub, curve)
            for t in self.topics:
                self.sub.setsockopt(zmq.SUBSCRIBE, t.encode("ascii"))
            self.sub.connect(pub_endpoint)
            self.dealer = None
            if snapshot_endpoint is not None:
                self.dealer = self._ctx.socket(zmq.DEALER)
                self.dealer.linger = 0
                self.dealer.setsockopt(zmq.MAXMSGSIZE, MAX_REPLY_FRAME_BYTES)
                _apply_client_curve(self.dealer, curve)
                self.dealer.connect(snapshot_endpoint)
        except zmq.ZMQError as exc:
            self.close()
            raise StreamError(f"cannot connect to stream {pub_endpoint}: {exc}") from exc
        except BaseException:
            self.close()
            raise

    # -- snapshot --
    def sync(self, timeout_s: float = s.DEFAULT_SNAPSHOT_TIMEOUT_S) -> list[s.Message]:
        """Clone-pattern start: wait until the subscription is live (a heartbeat arrived,
        normally the one the publisher sends on a new subscription), request a snapshot, and queue its messages as
        ``"snapshot"`` events; later updates are applied only if newer. Returns the snapshot
        messages. Raises :class:`StreamError` (a ``TimeoutError`` cause) on timeout."""
        if self.dealer is None:
            self._synced = True
            return []
        deadline = time.monotonic() + timeout_s
        pending: list[list[bytes]] = []
        live = False
        while not live:
            left = deadline - time.monotonic()
            if left <= 0 or not self.sub.poll(int(left * 1000)):
                raise StreamError(f"no heartbeat from {self.pub_endpoint} within {timeout_s} s "
                                  f"(publisher down, or this client is not authorised)") \
                    from TimeoutError(timeout_s)
            pending.append(self.sub.recv_multipart())
            live = pending[-1][0] == s.TOPIC_HEARTBEAT.encode()
        try:
            self.dealer.send_multipart([REQ_SNAPSHOT, ",".join(self.topics).encode("ascii")],
                                       flags=zmq.NOBLOCK)
        except zmq.Again as exc:
            raise StreamError(f"no connection to snapshot server {self.snapshot_endpoint} "
                              f"(server down, or this client is not authorised)") from exc
        items: list[s.Message] = []
        while True:
            left = deadline - time.monotonic()
            if left <= 0 or not self.dealer.poll(int(left * 1000)):
                raise StreamError(f"no snapshot from {self.snapshot_endpoint} within "
                                  f"{timeout_s} s") from TimeoutError(timeout_s)
            # keep draining updates meanwhile so the SUB queue never overflows
            while self.sub.poll(0):
                pending.append(self.sub.recv_multipart())
            reply = self.dealer.recv_multipart()
            if reply[0] == REP_SNAPSHOT_ITEM:
                try:
                    items.append(s.decode(reply[1:]))
                except StreamError as exc:
                    self.counters["malformed"] += 1
                    log.debug("malformed snapshot item: %s", exc)
            elif reply[0] == REP_SNAPSHOT_END:
                end = self._parse_end(reply)
                break
            else:
                self.counters["malformed"] += 1
        self._apply_snapshot(end, items)
        for frames in pending:
            self._ingest(frames)
        return items

    def _parse_end(self, reply: list[bytes]) -> dict:
        try:
            end = json.loads(reply[1].decode("utf-8"), parse_constant=s._reject_constant)
            publisher = end["publisher"]
            last = {t: int(v) for t, v in end["last_seq"].items() if t in s.TOPICS
                    and isinstance(v, int) and not isinstance(v, bool) and v >= 0}
            if not (isinstance(publisher, str) and s._PUBLISHER_RE.fullmatch(publisher)):
                raise ValueError(f"bad publisher {publisher!r}")
        except (IndexError, KeyError, TypeError, AttributeError, ValueError,
                RecursionError) as exc:
            raise StreamError(f"malformed snapshot end from {self.snapshot_endpoint}: "
                              f"{exc}") from exc
        return {"publisher": publisher, "last_seq": last}

    def _apply_snapshot(self, end: dict, items: list[s.Message]) -> None:
        if self.publisher is not None and self.publisher != end["publisher"]:
            self._restart(end["publisher"])
        self.publisher = end["publisher"]
        self.last_seq = {t: end["last_seq"].get(t, 0) for t in self.topics}
        self.counters["snapshots"] += 1
        for m in items:
            if m.publisher != self.publisher:
                self.counters["malformed"] += 1
                continue
            self._store(m)
            self._events.append(StreamEvent("snapshot", m))
        self._synced = True

    # -- receiving --
    def recv(self, timeout_s: float = 1.0) -> StreamEvent | None:
        """The next event, waiting up to ``timeout_s`` seconds; ``None`` if nothing came."""
        deadline = time.monotonic() + timeout_s
        while True:
            if self._events:
                return self._events.popleft()
            self._check_heartbeat()
            if self._events:
                return self._events.popleft()
            left = deadline - time.monotonic()
            if left <= 0:
                return None
            wait = min(left, self.heartbeat_interval_s)
            if self.sub.poll(int(wait * 1000) + 1):
                self.drain()

    def drain(self, max_messages: int = 1000) -> int:
        """Read every message already queued (at most ``max_messages``) into events."""
        n = 0
        while n < max_messages:
            try:
                frames = self.sub.recv_multipart(zmq.NOBLOCK)
            except zmq.Again:
                break
            self._ingest(frames)
            n += 1
        return n

    def events(self) -> list[StreamEvent]:
        """Every event queued so far (without waiting), oldest first."""
        self._check_heartbeat()
        out = list(self._events)
        self._events.clear()
        return out

    def _ingest(self, frames: list[bytes]) -> None:
        try:
            msg = s.decode(frames)
        except StreamError as exc:
            self.counters["malformed"] += 1
            self._events.append(StreamEvent("malformed", detail={"error": str(exc)}))
            return
        self.counters["received"] += 1
        if self.publisher is None:
            self.publisher = msg.publisher
        elif msg.publisher != self.publisher:
            self._restart(msg.publisher)
        if msg.topic == s.TOPIC_HEARTBEAT:
            self._on_heartbeat(msg)
            return
        if not self._sequence(msg.topic, msg.seq):
            return
        self._store(msg)
        self.counters[f"updates_{msg.topic}"] += 1
        self._events.append(StreamEvent("update", msg))

    def _store(self, msg: s.Message) -> None:
        k = (msg.topic, msg.key)
        if k in self.state or len(self.state) < MAX_STATE_ENTRIES:
            self.state[k] = msg
        else:
            self.counters["state_full"] += 1

    def _sequence(self, topic: str, seq: int) -> bool:
        """Account ``seq`` of ``topic``; False when it is not newer than the last one."""
        last = self.last_seq.get(topic)
        if last is not None and seq <= last:
            self.counters["stale"] += 1
            return False
        if last is not None and seq > last + 1:
            self._gap(topic, last + 1, seq - 1)
        self.last_seq[topic] = seq
        return True

    def _gap(self, topic: str, first: int, last: int) -> None:
        count = last - first + 1
        self.counters["gaps"] += 1
        self.counters["missing"] += count
        self.counters[f"missing_{topic}"] += count
        self._events.append(StreamEvent("gap", detail={"topic": topic, "first": first,
                                                       "last": last, "count": count}))

    def _on_heartbeat(self, msg: s.Message) -> None:
        try:
            last, interval = s.heartbeat_fields(msg)
            end = s.heartbeat_is_end(msg)
        except StreamError as exc:
            self.counters["malformed"] += 1
            self._events.append(StreamEvent("malformed", detail={"error": str(exc)}))
            return
        if end and self.ended:
            # a repeat: acknowledged once already (the publisher counts acknowledgements
            # against subscriptions, so one each)
            self.counters["end_repeats"] += 1
            return
        # heartbeats are not data: a lost one is not a gap (silence is reported instead)
        self.last_seq[s.TOPIC_HEARTBEAT] = max(msg.seq, self.last_seq.get(s.TOPIC_HEARTBEAT, 0))
        self.counters["heartbeats"] += 1
        self.last_heartbeat = msg
        if self._heartbeat_events:
            self._events.append(StreamEvent("heartbeat", msg))
        self.heartbeat_interval_s = interval
        self._last_heartbeat = time.monotonic()
        if self._heartbeat_missing:
            self._heartbeat_missing = False
            self._events.append(StreamEvent("heartbeat_resumed", msg))
        if self._synced:  # (else the snapshot's sequence numbers will set the baseline)
            for topic in self.topics:
                if topic == s.TOPIC_HEARTBEAT or topic not in last:
                    continue
                mine = self.last_seq.get(topic)
                if mine is None:
                    self.last_seq[topic] = last[topic]  # joined late: earlier ones are not gaps
                elif last[topic] > mine:
                    self._gap(topic, mine + 1, last[topic])  # lost at the tail, seen only now
                    self.last_seq[topic] = last[topic]
        if end:
            # the publisher's last message: every update it sent is accounted for now
            self.ended = True
            self.counters["ends"] += 1
            self._ack_end(msg.publisher)
            self._events.append(StreamEvent("end", msg, detail={"publisher": msg.publisher,
                                                                "last_seq": dict(last)}))

    def _ack_end(self, publisher: str) -> None:
        """Tell the publisher its end arrived: subscribe to its ``ended/<id>`` topic, which
        it sees (no topic starts with it: it delivers nothing). The subscription stays until
        the next publisher: the publisher counts the acknowledgements of the subscribers
        still connected against their subscriptions to ``heartbeat``."""
        self._unack_end()
        self._acked = end_ack_topic(publisher)
        try:
            self.sub.setsockopt(zmq.SUBSCRIBE, self._acked)
        except zmq.ZMQError as exc:
            log.debug("cannot acknowledge the end of %s: %s", publisher, exc)

    def _unack_end(self) -> None:
        if self._acked is None:
            return
        try:
            self.sub.setsockopt(zmq.UNSUBSCRIBE, self._acked)
        except zmq.ZMQError as exc:
            log.debug("cannot drop the acknowledgement %r: %s", self._acked, exc)
        self._acked = None

    def _restart(self, new: str) -> None:
        old = self.publisher
        self.counters["restarts"] += 1
        self.publisher = new
        # a restarted publisher counts from 1 again; anything before its first message
        # that we did not see is a gap
        self.last_seq = {t: 0 for t in self.topics}
        self.state.clear()
        self.ended = False
        self._unack_end()  # the old publisher's: nothing for the new one to count
        self._events.append(StreamEvent("restart", detail={"old": old, "new": new}))

    def _check_heartbeat(self) -> None:
        if self.ended:
            return  # an ended stream is silent by design
        silent_s = time.monotonic() - self._last_heartbeat
        if (not self._heartbeat_missing
                and silent_s > s.HEARTBEAT_MISSING_FACTOR * self.heartbeat_interval_s):
            self._heartbeat_missing = True
            self.counters["heartbeats_missing"] += 1
            self._events.append(StreamEvent("heartbeat_missing",
                                            detail={"silent_s": round(silent_s, 3)}))

    # -- requests --
    def request(self, name: str, payload: dict | None = None,
                timeout_s: float = s.DEFAULT_SNAPSHOT_TIMEOUT_S) -> dict:
        """Send a request (e.g. ``"CIRS?"``) to the server's ROUTER and return its reply.

        Raises :class:`StreamError` if the server refuses it or does not answer in time."""
        if self.dealer is None:
            raise StreamError("this client has no snapshot/request endpoint")
        try:
            self.dealer.send_multipart([name.encode("ascii"),
                                        json.dumps(payload or {}).encode("utf-8")],
                                       flags=zmq.NOBLOCK)
        except zmq.Again as exc:
            raise StreamError(f"no reply to {name}: no connection to {self.snapshot_endpoint} "
                              f"(server down, or this client is not authorised)") from exc
        deadline = time.monotonic() + timeout_s
        while True:
            left = deadline - time.monotonic()
            if left <= 0 or not self.dealer.poll(int(left * 1000)):
                raise StreamError(f"no reply to {name} from {self.snapshot_endpoint} within "
                                  f"{timeout_s} s") from TimeoutError(timeout_s)
            reply = self.dealer.recv_multipart()
            if reply[0] in (REP_OK, REP_ERROR) and len(reply) == 2:
                break
        try:
            data = json.loads(reply[1].decode("utf-8"))
        except (UnicodeDecodeError, ValueError) as exc:
            raise StreamError(f"malformed reply to {name}: {exc}") from exc
        if reply[0] == REP_ERROR:
            raise StreamError(f"{name} refused by {self.snapshot_endpoint}: "
                              f"{data.get('error') if isinstance(data, dict) else data}")
        return data if isinstance(data, dict) else {"reply": data}

    def close(self) -> None:
        self._ctx.destroy(linger=0)

    def __enter__(self) -> StreamClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
