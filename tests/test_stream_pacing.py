"""Pipeline shape of the live stream: the nodes of a pair take turns on a shared wall-clock
grid, the simulated radio captures the next sweep while the host processes the last one
(on a thread of lower priority), and the fusion publishes a map before the echoes it used."""

from __future__ import annotations

import os
import threading
import time

import pytest

from sectormap.firmware_iface.base import ConfigError
from sectormap.tools.session.agent import NodeAgent
from sectormap.tools.session.estimators import LatestSweepEstimator
from sectormap.tools.session.fusion import Fusion
from sectormap.tools.session.sources import (
    SIM_RADIO_THREAD_NICE,
    SweepClock,
    SyntheticSweepSource,
    open_source,
)
from sectormap.tools.stream import schema as s
from sectormap.tools.stream.net import StreamClient, StreamServer

pytestmark = pytest.mark.usefixtures("time_bound")
TIME_BOUND_S = 30
EPHEMERAL = "tcp://127.0.0.1:*"
PERIOD_S = 0.04
SLEEP_SLACK_S = 0.015  # how late a sleeping thread may wake on a loaded 2-core machine


GRID_TOL_S = 1e-5  # wall-clock times near 1.7e9 s carry ~0.2 µs of float rounding


def _off_grid_s(t_wall_s: float, period_s: float, offset_s: float) -> float:
    """How far ``t_wall_s`` is from the nearest ``k * period_s + offset_s``."""
    x = (t_wall_s - offset_s) / period_s
    return abs(x - round(x)) * period_s


def test_pair_nodes_sweep_half_a_period_apart_on_the_wall_clock():
    c1, c2 = SweepClock(PERIOD_S, 1), SweepClock(PERIOD_S, 2)
    slots1, slots2 = [], []
    for _ in range(3):
        slots1.append(c1.wait())
        assert time.time() >= slots1[-1]  # never starts before its slot
        slots2.append(c2.wait())
        assert time.time() >= slots2[-1]
    # consecutive slots of one node are one period apart
    steps = [b - a for a, b in zip(slots1, slots1[1:], strict=False)]
    assert steps == pytest.approx([PERIOD_S] * 2, abs=GRID_TOL_S)
    # node 1 at the start of each period, node 2 half a period (20 ms) later
    assert all(_off_grid_s(t, PERIOD_S, 0.0) < GRID_TOL_S for t in slots1)
    assert all(_off_grid_s(t, PERIOD_S, PERIOD_S / 2) < GRID_TOL_S for t in slots2)


def test_node_behind_by_less_than_a_period_sweeps_at_once():
    c = SweepClock(PERIOD_S, 1)
    first = c.wait()
    time.sleep(first + PERIOD_S * 1.5 - time.time())  # half a period past the next slot
    t0 = time.monotonic()
    slot = c.wait()
    assert time.monotonic() - t0 < SLEEP_SLACK_S  # no waiting: it is late already
    assert slot == pytest.approx(first + PERIOD_S, abs=GRID_TOL_S)


def test_node_behind_by_more_than_a_period_skips_to_its_next_slot_instead_of_bursting():
    c = SweepClock(PERIOD_S, 2)
    first = c.wait()
    time.sleep(first + PERIOD_S * 3.3 - time.time())  # three slots missed
    before = time.time()
    slot = c.wait()
    assert before <= slot <= before + PERIOD_S  # the next slot from now, not a missed one
    assert time.time() >= slot - 1e-3
    assert c.wait() == pytest.approx(slot + PERIOD_S, abs=GRID_TOL_S)


@pytest.mark.parametrize("period_s", [0.0, -0.1, float("nan"), float("inf")])
def test_sweep_clock_refuses_a_period_that_is_not_positive_and_finite(period_s):
    with pytest.raises(ConfigError, match="sweep period"):
        SweepClock(period_s, 1)


def test_simulated_radio_captures_the_next_sweep_in_its_slot_while_the_host_computes():
    src = open_source("sim", 1, sweep_rate_hz=20.0, radio_thread=True)  # a slot every 50 ms
    try:
        first = src.sweep()
        radio = [t for t in threading.enumerate() if t.name.startswith("radio-node1")]
        assert len(radio) == 1
        main_nice = os.getpriority(os.PRIO_PROCESS, threading.get_native_id())
        assert os.getpriority(os.PRIO_PROCESS, radio[0].native_id) == min(
            19, main_nice + SIM_RADIO_THREAD_NICE)
        time.sleep(0.3)  # the host is busy elsewhere: the next slot and its sweep come sooner
        asked_wall_s = time.time()
        second = src.sweep()
    finally:
        src.close()
    assert second.sweep_id == first.sweep_id + 1
    # its last sample was captured before the host asked for it
    assert second.end_s < asked_wall_s


def test_fusion_publishes_the_map_before_the_echoes_it_used_and_forwards_only_those():
    agents = [StreamServer(EPHEMERAL, None, heartbeat_interval_s=0.1) for _ in (1, 2)]
    fusion_srv = StreamServer(EPHEMERAL, None, heartbeat_interval_s=0.1)
    clients: list[StreamClient] = []
    try:
        clients = [StreamClient(a.pub_endpoint, None, topics=(s.TOPIC_ECHOES,))
                   for a in agents]
        deadline = time.monotonic() + 5.0
        while not all(c.sub.poll(0) for c in clients):
            assert time.monotonic() < deadline
            for a in agents:
                a.poll(0.01)
        fusion = Fusion(clients, fusion_srv, LatestSweepEstimator("paper"))
        with StreamClient(fusion_srv.pub_endpoint, None,
                          topics=(s.TOPIC_MAP, s.TOPIC_ECHOES)) as viewer:
            while not viewer.sub.poll(0):
                assert time.monotonic() < deadline
                fusion_srv.poll(0.01)
            for node in (1, 2):  # three sweeps of each node queue up before fusion runs
                agent = NodeAgent(node, SyntheticSweepSource(node, sweep_rate_hz=1000.0),
                                  agents[node - 1])
                for _ in range(3):
                    agent.step()
            time.sleep(0.2)
            while fusion.step(0.1) == 0:
                assert time.monotonic() < deadline
            seen = []
            while (ev := viewer.recv(0.3)) is not None:
                if ev.kind == "update":
                    m = ev.message
                    seen.append((m.topic, m.body.get("node_id"), m.body.get("sweep_id")))
    finally:
        for c in clients:
            c.close()
        for srv in (*agents, fusion_srv):
            srv.close()
    # node 1 alone gives no map (the estimator needs both nodes); node 2's newest sweep does
    assert seen[0][0] == s.TOPIC_MAP
    forwarded = [(n, i) for t, n, i in seen if t == s.TOPIC_ECHOES]
    assert sorted(forwarded) == [(1, 2), (2, 2)]  # the newest sweep of each node only
    assert [t for t, _, _ in seen].count(s.TOPIC_MAP) == 1
