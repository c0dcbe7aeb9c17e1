"""Clone-pattern behaviour of the map stream between separate processes on 127.0.0.1.

A publisher process (:class:`StreamServer`) runs a scripted plan; this process is the
subscriber (:class:`StreamClient`). Every wait is bounded; the publisher is killed if it
does not stop.
"""

from __future__ import annotations

import multiprocessing as mp
import queue
import time

import numpy as np
import pytest

EPHEMERAL = "tcp://127.0.0.1:*"
START_TIMEOUT_S = 20.0  # a spawned interpreter imports numpy and zmq on a busy machine
CTX = mp.get_context("spawn")


def _walls(k: int) -> tuple[float, float, float, float]:
    """The walls of the k-th map the test publisher sends (k = its sequence number)."""
    return (-1.0 - 1e-4 * k, 4.0, -2.0, 3.0)


def publisher_main(plan: dict, out: mp.Queue, go, stop) -> None:
    """Run ``plan``: bind, report endpoints, then each phase publishes ``n`` maps."""
    from sectormap.estimator.types import NodePose, RoomMap
    from sectormap.tools.stream import schema as s
    from sectormap.tools.stream.net import StreamServer

    srv = StreamServer(plan.get("pub", EPHEMERAL), plan.get("snapshot", EPHEMERAL),
                       sndhwm=plan.get("sndhwm", 1000), heartbeat_interval_s=plan["hb_s"])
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
            t0 = time.perf_counter()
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
            out.put({"phase": i, "elapsed_s": time.perf_counter() - t0, "last": k})
        t_end = time.monotonic() + plan.get("linger_s", 60.0)
        while not stop.is_set() and time.monotonic() < t_end:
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
        self.info = self.get(START_TIMEOUT_S)

    def get(self, timeout_s: float) -> dict:
        try:
            return self.out.get(timeout=timeout_s)
        except queue.Empty:
            raise AssertionError(f"publisher said nothing within {timeout_s} s") from None

    def close(self) -> None:
        self.stop.set()
        self.proc.join(5.0)
        if self.proc.is_alive():
            self.proc.kill()
            self.proc.join(5.0)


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


def test_late_joiner_gets_snapshot_then_every_later_update_without_gap_or_duplicate(publisher):
    from sectormap.tools.stream import schema as s
    from sectormap.tools.stream.net import StreamClient

    n_maps = 800
    pub = publisher({"hb_s": 0.2, "phases": [{"n": 200, "rate_hz": 500},
                                             {"n": n_maps - 200, "rate_hz": 500}]})
    assert pub.get(10.0)["last"] == 200  # join only once the publisher is well under way
    with StreamClient(pub.info["pub"], pub.info["snapshot"], topics=(s.TOPIC_MAP,)) as c:
        snap = c.sync(5.0)
        assert [m.topic for m in snap] == [s.TOPIC_MAP]
        snap_seq = snap[0].seq
        assert 200 <= snap_seq < n_maps
        assert s.room_map_from_message(snap[0]).walls_m == _walls(snap_seq)
        seqs, kinds = [], []
        deadline = time.monotonic() + 15.0
        while (not seqs or seqs[-1] < n_maps) and time.monotonic() < deadline:
            ev = c.recv(0.5)
            if ev is None:
                continue
            kinds.append(ev.kind)
            if ev.kind == "update" and ev.topic == s.TOPIC_MAP:
                seqs.append(ev.message.seq)
                assert s.room_map_from_message(ev.message).walls_m == _walls(ev.message.seq)
        assert seqs == list(range(snap_seq + 1, n_maps + 1))
        assert "gap" not in kinds and c.counters["missing"] == 0
        assert c.counters["malformed"] == 0


def _consume(c, topic: str, last: int, delay_s: float, timeout_s: float):
    """Receive until ``topic`` is accounted up to ``last``; sleep ``delay_s`` per update.
    Returns (received seqs, reported missing seqs)."""
    received, missing = [], []
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        ev = c.recv(0.5)
        if ev is None:
            if c.last_seq.get(topic, 0) >= last:
                break
            continue
        if ev.kind == "update" and ev.topic == topic:
            received.append(ev.message.seq)
            if delay_s:
                time.sleep(delay_s)
        elif ev.kind == "gap" and ev.detail["topic"] == topic:
            missing += range(ev.detail["first"], ev.detail["last"] + 1)
    return received, missing


def test_slow_subscriber_does_not_slow_publisher_and_every_gap_is_exact(publisher):
    from sectormap.tools.stream import schema as s
    from sectormap.tools.stream.net import StreamClient

    n = 10_000
    pub = publisher({"hb_s": 0.1, "sndhwm": 50, "phases": [
        {"n": n, "payload_bytes": 4096, "wait_go": 1},  # read as fast as we can
        {"n": n, "payload_bytes": 4096, "wait_go": 2}]})  # read at 1 ms an update
    with StreamClient(pub.info["pub"], pub.info["snapshot"], topics=(s.TOPIC_MAP,),
                      rcvhwm=50, rcvbuf_bytes=16384) as c:
        c.sync(5.0)
        pub.go.value = 1
        fast_rx, fast_missing = _consume(c, s.TOPIC_MAP, n, 0.0, 30.0)
        fast = pub.get(30.0)
        pub.go.value = 2
        slow_rx, slow_missing = _consume(c, s.TOPIC_MAP, 2 * n, 0.001, 40.0)
        slow = pub.get(30.0)
    for rx, missing, first in ((fast_rx, fast_missing, 1), (slow_rx, slow_missing, n + 1)):
        assert rx == sorted(set(rx)), "duplicates or reordering"
        assert sorted(rx + missing) == list(range(first, first + n)), \
            "received and reported-missing do not partition the updates exactly"
    assert len(slow_missing) > n / 2, "the slow subscriber never fell behind: nothing shown"
    assert c.counters["missing_map"] == len(fast_missing) + len(slow_missing)
    # Same sockets, same messages; only the reader's speed differs. A publisher paced by a
    # 1 ms/update reader would need >= n x 1 ms = 10 s.
    assert slow["elapsed_s"] < 1.5 * fast["elapsed_s"] + 0.25, (fast, slow)


def test_publisher_restart_and_missing_heartbeats_are_reported(publisher):
    from sectormap.tools.stream.net import StreamClient

    first = publisher({"hb_s": 0.1, "linger_s": 0.3, "phases": [{"n": 20, "rate_hz": 200}]})
    with StreamClient(first.info["pub"], first.info["snapshot"]) as c:
        c.sync(5.0)
        events = []
        deadline = time.monotonic() + 10.0
        while "heartbeat_missing" not in [e.kind for e in events]:
            assert time.monotonic() < deadline, [e.kind for e in events]
            ev = c.recv(0.5)
            if ev is not None:
                events.append(ev)
        first.proc.join(5.0)
        second = publisher({"hb_s": 0.1, "pub": first.info["pub"],
                            "snapshot": first.info["snapshot"],
                            "phases": [{"n": 5, "wait_subscriber": True}]})
        assert second.info["publisher"] != first.info["publisher"]
        after = []
        deadline = time.monotonic() + 10.0
        while len([e for e in after if e.kind == "update"]) < 5:
            assert time.monotonic() < deadline, [e.kind for e in after]
            ev = c.recv(0.5)
            if ev is not None:
                after.append(ev)
    kinds = [e.kind for e in after]
    restart = after[kinds.index("restart")]
    assert restart.detail == {"old": first.info["publisher"], "new": second.info["publisher"]}
    assert "heartbeat_resumed" in kinds
    assert "gap" not in kinds
    assert [e.message.seq for e in after if e.kind == "update"] == [1, 2, 3, 4, 5]
    assert c.counters["restarts"] == 1 and c.counters["heartbeats_missing"] == 1
