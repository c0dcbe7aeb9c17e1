"""Clone-pattern behaviour of the map stream between separate processes on 127.0.0.1.

A publisher process (:class:`StreamServer`) runs a scripted plan; this process is the
subscriber (:class:`StreamClient`). Every wait is for an event — a report of the publisher,
a message, the end of its stream — never for a span of time, so every assertion holds
however slowly either side runs; the module's time bound is only a hang guard. The
publisher is stopped (or killed) when the test ends.
"""

from __future__ import annotations

import multiprocessing as mp
import queue
import threading
import time

import numpy as np
import pytest

pytestmark = pytest.mark.usefixtures("time_bound")
TIME_BOUND_S = 180  # hang guard: a spawned interpreter imports numpy and zmq on a busy host
EPHEMERAL = "tcp://127.0.0.1:*"
SYNC_TIMEOUT_S = 60.0  # StreamClient.sync's own bound, far above any wait it should see
CTX = mp.get_context("spawn")


def _walls(k: int) -> tuple[float, float, float, float]:
    """The walls of the k-th map the test publisher sends (k = its sequence number)."""
    return (-1.0 - 1e-4 * k, 4.0, -2.0, 3.0)


def publisher_main(plan: dict, out: mp.Queue, go, stop) -> None:
    """Run ``plan``: bind, report endpoints, publish ``n`` maps per phase (reporting each
    phase's end), then, with ``plan["end"]``, end the stream; serve until told to stop."""
    from sectormap.estimator.types import NodePose, RoomMap
    from sectormap.tools.stream import schema as s
    from sectormap.tools.stream.net import StreamServer

    srv = StreamServer(plan.get("pub", EPHEMERAL), plan.get("snapshot", EPHEMERAL),
                       sndhwm=plan.get("sndhwm", 1000), sndbuf_bytes=plan.get("sndbuf_bytes"),
                       heartbeat_interval_s=plan["hb_s"])
    out.put({"pub": srv.pub_endpoint, "snapshot": srv.snapshot_endpoint,
             "publisher": srv.publisher_id})
    k = 0
    try:
        for i, phase in enumerate(plan["phases"]):
            if phase.get("wait_go"):
                while go.value < phase["wait_go"] and not stop.is_set():
                    srv.poll(0.01)
            if phase.get("wait_subscriber"):
                while srv.counters["subscriptions"] == 0 and not stop.is_set():
                    srv.poll(0.01)
            pad = np.zeros(phase.get("payload_bytes", 0), dtype=np.uint8)
            period = 1.0 / phase["rate_hz"] if phase.get("rate_hz") else 0.0
            next_t = time.monotonic()
            for _ in range(phase["n"]):
                k += 1
                room = RoomMap(walls_m=_walls(k), sigma_m=(0.1,) * 4,
                               poses=(NodePose(1, 0.0, 0.0),), wall_distances_m={},
                               method="test")
                srv.publish(s.TOPIC_MAP, s.room_map_body(room),
                            {"pad": pad} if pad.size else None)
                if period:
                    next_t += period
                    srv.poll(max(0.0, next_t - time.monotonic()))
            out.put({"phase": i, "last": k})
        if plan.get("end"):
            # one try first: did every subscriber take the end at once?
            out.put({"end_acknowledged_at_once": srv.end(0.0)})
            srv.end(None)  # then as long as it takes (the test's time bound guards it)
            out.put({"ended": dict(srv.last_seq), "counters": dict(srv.counters)})
        while not stop.is_set():
            srv.poll(0.02)
    finally:
        srv.close()


class Publisher:
    def __init__(self, plan: dict) -> None:
        self.out = CTX.Queue()
        self.go = CTX.Value("i", 0)  # a phase with wait_go=k starts once go >= k
        self.stop = CTX.Event()
        self.proc = CTX.Process(target=publisher_main, args=(plan, self.out, self.go,
                                                             self.stop), daemon=True)
        self.proc.start()
        self.info = self.get()

    def get(self) -> dict:
        """The publisher's next report, however long it takes; fails if it exits first."""
        while True:
            try:
                return self.out.get(timeout=0.1)
            except queue.Empty:
                if not self.proc.is_alive():
                    raise AssertionError(f"publisher exited (code {self.proc.exitcode}) "
                                         f"without its report") from None

    def report(self) -> dict | None:
        """The next report if one is queued, else ``None`` (no waiting)."""
        try:
            return self.out.get_nowait()
        except queue.Empty:
            return None

    def close(self) -> None:
        self.stop.set()
        self.proc.join(10.0)
        if self.proc.is_alive():
            self.proc.kill()
            self.proc.join(10.0)


@pytest.fixture
def publisher():
    made = []

    def start(plan: dict) -> Publisher:
        p = Publisher(plan)
        made.append(p)
        return p
    yield start
    for p in made:
        p.close()


class Account:
    """What a subscriber saw of one topic: sequence numbers received and reported missing."""

    def __init__(self, topic: str) -> None:
        self.topic = topic
        self.received: list[int] = []
        self.missing: list[int] = []
        self.events: list = []
        self.end = None

    @property
    def kinds(self) -> list[str]:
        return [e.kind for e in self.events]

    def take(self, ev, delay_s: float = 0.0) -> None:
        if ev is None:
            return
        self.events.append(ev)
        if ev.kind == "update" and ev.topic == self.topic:
            self.received.append(ev.message.seq)
            if delay_s:
                time.sleep(delay_s)  # a slow reader: its pace is not what is checked
        elif ev.kind == "gap" and ev.detail["topic"] == self.topic:
            self.missing += range(ev.detail["first"], ev.detail["last"] + 1)
        elif ev.kind == "end":
            self.end = ev

    def until_end(self, c, delay_s: float = 0.0) -> None:
        """Read until the publisher's end of stream arrives (its event, after every event
        queued before it)."""
        while self.end is None:
            self.take(c.recv(1.0), delay_s)


def test_late_joiner_gets_snapshot_then_every_later_update_without_gap_or_duplicate(publisher):
    from sectormap.tools.stream import schema as s
    from sectormap.tools.stream.net import StreamClient

    n_maps = 800
    pub = publisher({"hb_s": 0.2, "end": True,
                     "phases": [{"n": 200}, {"n": n_maps - 200, "rate_hz": 500, "wait_go": 1}]})
    assert pub.get()["last"] == 200  # join only once the publisher is well under way
    with StreamClient(pub.info["pub"], pub.info["snapshot"], topics=(s.TOPIC_MAP,)) as c:
        pub.go.value = 1  # it goes on publishing while we join
        snap = c.sync(SYNC_TIMEOUT_S)
        assert [m.topic for m in snap] == [s.TOPIC_MAP]
        snap_seq = snap[0].seq
        assert 200 <= snap_seq <= n_maps  # wherever the publisher was when we asked
        assert s.room_map_from_message(snap[0]).walls_m == _walls(snap_seq)
        acc = Account(s.TOPIC_MAP)
        while acc.end is None:
            ev = c.recv(1.0)
            acc.take(ev)
            if ev is not None and ev.kind == "update":
                assert s.room_map_from_message(ev.message).walls_m == _walls(ev.message.seq)
    # At most 600 maps and a few heartbeats are ever queued for us, below the 1000-message
    # high-water marks, so nothing can be lost however slowly we read: every map after the
    # snapshot arrives, once, in order, and the ones before it are never applied.
    assert acc.received == list(range(snap_seq + 1, n_maps + 1))
    assert "gap" not in acc.kinds and c.counters["missing"] == 0
    assert acc.end.detail["last_seq"][s.TOPIC_MAP] == n_maps
    assert c.counters["malformed"] == 0


def test_slow_subscriber_never_holds_the_publisher_back_and_accounts_for_every_update(
        publisher):
    """received + reported missing = published, exactly, up to the publisher's end."""
    from sectormap.tools.stream import schema as s
    from sectormap.tools.stream.net import StreamClient

    n = 10_000
    hwm, buf = 50, 16384
    pub = publisher({"hb_s": 0.1, "sndhwm": hwm, "sndbuf_bytes": buf, "end": True, "phases": [
        {"n": n, "payload_bytes": 4096, "wait_go": 1},  # read at 1 ms an update meanwhile
        {"n": n, "payload_bytes": 4096, "wait_go": 2}]})  # not read at all meanwhile
    with StreamClient(pub.info["pub"], pub.info["snapshot"], topics=(s.TOPIC_MAP,),
                      rcvhwm=hwm, rcvbuf_bytes=buf) as c:
        assert c.sync(SYNC_TIMEOUT_S) == []  # nothing published yet: the account starts at 0
        acc = Account(s.TOPIC_MAP)
        # phase 1: a reader taking 1 ms an update while the publisher goes flat out
        pub.go.value = 1
        while (report := pub.report()) is None:
            acc.take(c.recv(0.05), delay_s=0.001)
        assert report == {"phase": 0, "last": n}
        # phase 2: the subscriber reads nothing until the publisher says it published all n
        before = len(acc.received)
        pub.go.value = 2
        assert pub.get() == {"phase": 1, "last": 2 * n}  # the publisher never waited for us
        # its end found our queue full: we could not have acknowledged it yet
        assert pub.get() == {"end_acknowledged_at_once": False}
        acc.until_end(c, delay_s=0.001)  # the end reaches us however far behind we are
        ended = pub.get()
    assert acc.received == sorted(set(acc.received)), "duplicates or reordering"
    assert sorted(acc.received + acc.missing) == list(range(1, 2 * n + 1)), \
        "received and reported-missing do not partition the published updates exactly"
    assert acc.end.detail["last_seq"][s.TOPIC_MAP] == ended["ended"][s.TOPIC_MAP] == 2 * n
    assert ended["counters"]["sent_map"] == 2 * n
    assert ended["counters"]["end_repeats"] >= 1  # our copy of the first end was dropped
    assert c.counters["updates_map"] == len(acc.received)
    assert c.counters["missing_map"] == len(acc.missing)
    # While we did not read, at most what the queues hold can have waited for us: two
    # ZeroMQ pipes of `hwm` messages and two 16 kB socket buffers (32 kB each once the
    # kernel doubles them) of 4 kB messages, ~120 in all; 1000 leaves room for a host's
    # buffer accounting. The rest of phase 2 must have been reported missing.
    phase2 = [q for q in acc.received[before:] if q > n]
    assert len(phase2) <= 1000, len(phase2)
    assert len([q for q in acc.missing if q > n]) >= n - 1000


def test_publisher_restart_and_missing_heartbeats_are_reported(publisher):
    from sectormap.tools.stream import schema as s
    from sectormap.tools.stream.net import StreamClient

    first = publisher({"hb_s": 0.1, "phases": [{"n": 20, "wait_go": 1}]})
    with StreamClient(first.info["pub"], first.info["snapshot"]) as c:
        c.sync(SYNC_TIMEOUT_S)
        first.go.value = 1
        assert first.get() == {"phase": 0, "last": 20}
        before = Account(s.TOPIC_MAP)
        while c.last_seq.get(s.TOPIC_MAP, 0) < 20:  # 20 maps: far below any high-water mark
            before.take(c.recv(1.0))
        first.proc.kill()  # gone without a word (no end of stream)
        first.proc.join()
        while "heartbeat_missing" not in before.kinds:
            before.take(c.recv(1.0))
        second = publisher({"hb_s": 0.1, "pub": first.info["pub"],
                            "snapshot": first.info["snapshot"], "end": True,
                            "phases": [{"n": 5, "wait_subscriber": True}]})
        assert second.info["publisher"] != first.info["publisher"]
        after = Account(s.TOPIC_MAP)
        after.until_end(c)
    assert before.received == list(range(1, 21)) and "end" not in before.kinds
    kinds = after.kinds
    restart = after.events[kinds.index("restart")]
    assert restart.detail == {"old": first.info["publisher"], "new": second.info["publisher"]}
    assert kinds.index("restart") < kinds.index("update")
    assert "heartbeat_resumed" in kinds
    assert "gap" not in kinds
    assert after.received == [1, 2, 3, 4, 5]
    assert after.end.detail["publisher"] == second.info["publisher"]
    assert after.end.detail["last_seq"][s.TOPIC_MAP] == 5
    assert c.counters["restarts"] == 1 and c.counters["heartbeats_missing"] == 1


def test_closing_publisher_ends_its_stream_and_an_ended_stream_is_not_reported_silent():
    """In one process: ``StreamServer.close()`` sends the end and waits for the reading
    subscriber's acknowledgement; after the end the client reports no silence."""
    from sectormap.tools.stream import schema as s
    from sectormap.tools.stream.net import StreamClient, StreamServer

    srv = StreamServer(EPHEMERAL, EPHEMERAL, heartbeat_interval_s=0.1, end_timeout_s=60.0)
    try:
        with StreamClient(srv.pub_endpoint, srv.snapshot_endpoint, topics=(s.TOPIC_MAP,)) as c:
            syncing = threading.Thread(target=c.sync, args=(SYNC_TIMEOUT_S,))
            syncing.start()
            while syncing.is_alive():
                srv.poll(0.01)
            for k in range(1, 11):
                srv.publish(s.TOPIC_MAP, {"k": k})
            closing = threading.Thread(target=srv.close)  # from here on only it uses srv
            closing.start()
            acc = Account(s.TOPIC_MAP)
            acc.until_end(c)
            closing.join()
            # a second of silence after the end: three heartbeat intervals and more
            quiet = c.recv(1.0)
    finally:
        srv.close()
    assert acc.received == list(range(1, 11)) and acc.missing == []
    assert acc.end.detail["last_seq"][s.TOPIC_MAP] == 10
    assert srv.ended and srv.end_pending == 0  # the subscriber acknowledged it
    assert quiet is None and c.counters["heartbeats_missing"] == 0
    with pytest.raises(s.StreamError, match="ended"):
        srv.publish(s.TOPIC_MAP, {"k": 11})


def test_the_end_waits_for_every_subscriber_and_each_accounts_for_every_update():
    """Two subscribers, one reading and one stalled behind a full queue: the first
    acknowledges the end at once and leaves, the second only once it reads again; the
    publisher waits for it all the same, and both account for all 2000 updates."""
    from sectormap.tools.stream import schema as s
    from sectormap.tools.stream.net import StreamClient, StreamServer

    n, pad = 2000, np.zeros(4096, dtype=np.uint8)
    srv = StreamServer(EPHEMERAL, EPHEMERAL, heartbeat_interval_s=0.1, sndhwm=20,
                       sndbuf_bytes=16384)
    a = b = None
    try:
        a = StreamClient(srv.pub_endpoint, srv.snapshot_endpoint, topics=(s.TOPIC_MAP,))
        b = StreamClient(srv.pub_endpoint, srv.snapshot_endpoint, topics=(s.TOPIC_MAP,),
                         rcvhwm=20, rcvbuf_bytes=16384)
        for c in (a, b):
            syncing = threading.Thread(target=c.sync, args=(SYNC_TIMEOUT_S,))
            syncing.start()
            while syncing.is_alive():
                srv.poll(0.01)
        assert srv.subscribers == 2
        for k in range(1, n + 1):
            srv.publish(s.TOPIC_MAP, {"k": k}, {"pad": pad})
        assert srv.end(0.0) is False  # nobody has read anything yet
        acc_a, acc_b = Account(s.TOPIC_MAP), Account(s.TOPIC_MAP)
        while acc_a.end is None:  # a reads; the publisher repeats its end meanwhile
            srv.end(0.01)
            for ev in [a.recv(0.01), *a.events()]:
                acc_a.take(ev)
        while srv.end_pending != 1:  # a's acknowledgement is in; b's cannot be
            srv.end(0.01)
        a.close()  # a leaves, and takes its subscription and its acknowledgement along
        while srv.subscribers != 1:
            srv.end(0.01)
        assert srv.end_pending == 1 and srv.end(0.0) is False  # still waiting for b
        while acc_b.end is None:  # now b reads too: a repeat gets through to it
            srv.end(0.01)
            for ev in [b.recv(0.01), *b.events()]:
                acc_b.take(ev)
        assert srv.end(None) is True and srv.end_pending == 0
    finally:
        for c in (a, b):
            if c is not None:
                c.close()
        srv.close()
    for acc, c in ((acc_a, a), (acc_b, b)):
        assert sorted(acc.received + acc.missing) == list(range(1, n + 1))
        assert acc.end.detail["last_seq"][s.TOPIC_MAP] == n
        assert c.counters["updates_map"] + c.counters["missing_map"] == n
    assert acc_b.missing  # the stalled one did fall behind
