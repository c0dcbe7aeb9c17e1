"""Malformed messages over real sockets never crash a subscriber: they are counted and
dropped, and the valid messages around them still arrive in order."""

from __future__ import annotations

import json
import multiprocessing as mp
import queue
import random

import pytest
import zmq
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from sectormap.tools.stream import schema as s
from sectormap.tools.stream.net import StreamClient

pytestmark = pytest.mark.usefixtures("time_bound")
TIME_BOUND_S = 180  # a hang guard only: every wait below is for a message or a report
CTX = mp.get_context("spawn")
PUB_ID = "feedfacefeedfacefeedfacefeedface"


def _valid(seq: int) -> list[bytes]:
    return s.encode(s.TOPIC_MAP, publisher=PUB_ID, seq=seq, t_mono_s=1.0, t_wall_s=2.0,
                    body={"walls_m": [-1.0, 4.0, -2.0, 3.0], "n": seq})


def _corrupt(frames: list[bytes], rng: random.Random) -> list[bytes]:
    """A message derived from a valid one that no decoder may accept."""
    head = json.loads(frames[1])
    kind = rng.randrange(10)
    if kind == 0:
        return [rng.randbytes(rng.randrange(1, 40)) for _ in range(rng.randrange(1, 5))]
    if kind == 1:
        return [frames[0], frames[1][:rng.randrange(1, len(frames[1]) - 1)]]
    if kind == 2:
        return [frames[0] + rng.randbytes(3), frames[1]]
    if kind == 3:
        return [*frames, rng.randbytes(8)]
    if kind == 4:
        head["major"] = 2
    elif kind == 5:
        return [frames[0], frames[1].replace(b"-1.0", b"NaN", 1)]
    elif kind == 6:
        head["frames"] = [{"name": "x", "dtype": "<f8", "shape": [10**12]}]
        return [frames[0], json.dumps(head).encode(), b"\0" * 8]
    elif kind == 7:
        return [frames[0]]
    elif kind == 8:
        return [frames[0], json.dumps([head]).encode()]
    else:
        head["seq"] = -rng.randrange(1, 100)
    return [frames[0], json.dumps(head).encode()]


def hostile_publisher_main(n_valid: int, bad_per_valid: int, seed: int, out: mp.Queue,
                           done) -> None:
    """A raw XPUB that interleaves ``bad_per_valid`` corrupt messages after each valid one;
    it starts once the subscription to ``map`` is in and stays until ``done``."""
    ctx = zmq.Context()
    pub = ctx.socket(zmq.XPUB)
    pub.linger = 0
    pub.bind("tcp://127.0.0.1:*")
    out.put(pub.getsockopt_string(zmq.LAST_ENDPOINT))
    while pub.recv() != b"\x01" + s.TOPIC_MAP.encode():  # registered once it is read
        pass
    rng = random.Random(seed)
    passing_filter = 0  # corrupt messages a SUB to "map" lets through
    for seq in range(1, n_valid + 1):
        frames = _valid(seq)
        pub.send_multipart(frames)
        for _ in range(bad_per_valid):
            bad = _corrupt(frames, rng)
            passing_filter += bad[0].startswith(b"map")
            pub.send_multipart(bad)
    out.put(passing_filter)
    done.wait()
    ctx.destroy(linger=0)


def _get(out: mp.Queue, proc) -> object:
    """The publisher's next report, however long it takes; fails if it exits first."""
    while True:
        try:
            return out.get(timeout=0.1)
        except queue.Empty:
            if not proc.is_alive():
                raise AssertionError(f"hostile publisher exited ({proc.exitcode})") from None


def test_corrupt_messages_between_processes_are_counted_and_valid_ones_all_arrive():
    n_valid, bad = 100, 3
    out, done = CTX.Queue(), CTX.Event()
    proc = CTX.Process(target=hostile_publisher_main, args=(n_valid, bad, 7, out, done),
                       daemon=True)
    proc.start()
    try:
        endpoint = _get(out, proc)
        with StreamClient(endpoint, None, topics=(s.TOPIC_MAP,)) as c:
            seqs = []
            # 400 messages, below the 1000-message high-water marks: none can be lost
            while len(seqs) < n_valid:
                ev = c.recv(0.5)
                if ev is not None and ev.kind == "update":
                    seqs.append(ev.message.seq)
                    assert ev.message.body["n"] == ev.message.seq
            expected_bad = _get(out, proc)
            assert expected_bad > 0.8 * n_valid * bad
            while c.counters["malformed"] < expected_bad:  # the last valid one's followers
                c.recv(0.1)
            c.events()
            assert seqs == list(range(1, n_valid + 1))
            assert c.counters["malformed"] == expected_bad
            assert c.counters["gaps"] == 0
    finally:
        done.set()
        proc.join(5.0)
        if proc.is_alive():
            proc.kill()
            proc.join(5.0)


@pytest.fixture(scope="module")
def socket_pair():
    ctx = zmq.Context()
    pub = ctx.socket(zmq.PUB)
    pub.linger = 0
    pub.bind("tcp://127.0.0.1:*")
    client = StreamClient(pub.getsockopt_string(zmq.LAST_ENDPOINT), None)
    seq = 0
    while client.counters["received"] == 0:  # wait until the subscription is live
        seq += 1
        pub.send_multipart(_valid(seq))
        client.recv(0.05)
    yield pub, client
    client.close()
    ctx.destroy(linger=0)


@settings(max_examples=200, deadline=None,
          suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])
@given(topic=st.sampled_from(s.TOPICS), suffix=st.binary(max_size=3),
       header=st.one_of(st.binary(max_size=200),
                        st.dictionaries(st.sampled_from(
                            ["schema", "major", "minor", "topic", "publisher", "seq", "key",
                             "t_mono_s", "t_wall_s", "frames", "body"]),
                            st.none() | st.integers() | st.text(max_size=40)
                            | st.lists(st.integers(), max_size=3), max_size=11).map(
                            lambda d: json.dumps(d).encode())),
       extra=st.lists(st.binary(max_size=32), max_size=3))
def test_fuzzed_frames_over_a_socket_never_crash_the_subscriber(socket_pair, topic, suffix,
                                                                header, extra):
    pub, client = socket_pair
    before = client.counters["malformed"] + client.counters["received"]
    pub.send_multipart([topic.encode() + suffix, header, *extra])
    while client.counters["malformed"] + client.counters["received"] == before:
        client.recv(0.02)  # it arrives: the subscription to every topic is live
    client.events()
    assert client.counters["malformed"] + client.counters["received"] == before + 1


def test_a_publisher_inventing_keys_cannot_grow_a_clients_state_without_bound():
    from sectormap.tools.stream.net import MAX_STATE_ENTRIES
    ctx = zmq.Context()
    try:
        pub = ctx.socket(zmq.PUB)
        pub.linger = 0
        pub.sndhwm = 10_000  # nothing dropped: every message must be accounted
        pub.bind("tcp://127.0.0.1:*")
        with StreamClient(pub.getsockopt_string(zmq.LAST_ENDPOINT), None,
                          topics=(s.TOPIC_ECHOES,), rcvhwm=10_000) as c:
            def send(seq: int) -> None:
                pub.send_multipart(s.encode(s.TOPIC_ECHOES, publisher=PUB_ID, seq=seq,
                                            t_mono_s=0.0, t_wall_s=0.0, key=f"k{seq}"))
            seq = 0
            while c.counters["received"] == 0:  # until the subscription is live
                seq += 1
                send(seq)
                c.recv(0.05)
            lost_before_live = seq - c.counters["received"]
            n_keys = MAX_STATE_ENTRIES + 200
            while seq < n_keys:
                seq += 1
                send(seq)
            while c.counters["received"] < seq - lost_before_live:
                c.recv(0.05)
            c.events()
            received = c.counters["received"]
            assert len(c.state) == MAX_STATE_ENTRIES
            assert c.counters["state_full"] == received - MAX_STATE_ENTRIES
    finally:
        ctx.destroy(linger=0)
