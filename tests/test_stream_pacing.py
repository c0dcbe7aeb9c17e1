"""Pipeline shape of the live stream: the nodes of a pair take turns on a shared wall-clock
grid, the simulated radio captures the next sweep while the host processes the last one
(on a thread of lower priority), and the fusion publishes a map before the echoes it used."""

from __future__ import annotations

import os
import threading
import time

import pytest

from sectormap.firmware_iface.base import ConfigError, RadioConfig
from sectormap.firmware_iface.node import Node
from sectormap.tools.session.agent import NodeAgent
from sectormap.tools.session.estimators import LatestSweepEstimator
from sectormap.tools.session.fusion import Fusion
from sectormap.tools.session.sources import (
    SIM_RADIO_THREAD_NICE,
    NodeSweepSource,
    SweepClock,
    SyntheticSweepSource,
    default_sequence,
    sim_radio_args,
    sim_serial,
)
from sectormap.tools.stream import schema as s
from sectormap.tools.stream.net import StreamClient, StreamServer

pytestmark = pytest.mark.usefixtures("time_bound")
TIME_BOUND_S = 60  # hang guard only: no assertion below depends on how long anything takes
EPHEMERAL = "tcp://127.0.0.1:*"
# A period and an epoch that binary floating point holds exactly (1/16 s; a whole second
# near 2027), so the clock's slot arithmetic can be checked with ==, not a tolerance.
PERIOD_S = 0.0625
T0_S = 1_800_000_000.0
# Capture bound of the simulated node below: its sample synthesis runs on the radio's
# lowered-priority thread and, on a loaded host, can take longer than the driver's default
# (air time + 0.25 s). This is a hang guard, not a measurement.
SIM_CAPTURE_TIMEOUT_S = 30.0


class VirtualClock:
    """A wall clock that moves only when slept on (or set): SweepClock's ``now``/``sleep``."""

    def __init__(self, t_s: float) -> None:
        self.t_s = t_s
        self.sleeps: list[float] = []

    def now(self) -> float:
        return self.t_s

    def sleep(self, dt_s: float) -> None:
        assert dt_s >= 0.0
        self.sleeps.append(dt_s)
        self.t_s += dt_s


def _clock(node_id: int, vc: VirtualClock) -> SweepClock:
    return SweepClock(PERIOD_S, node_id, now=vc.now, sleep=vc.sleep)


def test_pair_nodes_sweep_half_a_period_apart_on_the_wall_clock():
    vc = VirtualClock(T0_S + 1 / 128)  # a little after a period starts
    c1, c2 = _clock(1, vc), _clock(2, vc)
    slots1, slots2 = [], []
    for _ in range(3):
        slots1.append(c1.wait())
        assert vc.t_s == slots1[-1]  # it waited exactly until its slot: never before
        slots2.append(c2.wait())
        assert vc.t_s == slots2[-1]
    # node 1 at the start of each period, node 2 half a period later; one period apart
    assert slots1 == [T0_S + PERIOD_S * k for k in (1, 2, 3)]
    assert slots2 == [s1 + PERIOD_S / 2 for s1 in slots1]
    assert vc.sleeps == [PERIOD_S - 1 / 128] + [PERIOD_S / 2] * 5


def test_sweep_clock_runs_on_the_host_wall_clock_by_default():
    """By default ``time.time`` and ``time.sleep``: its slots lie on node 2's grid of the
    host's wall clock, the first one not before the call, the next one later."""
    c = SweepClock(PERIOD_S, 2)
    before = time.time()
    slot = c.wait()
    later = c.wait()
    for t_s in (slot, later):
        k = (t_s - PERIOD_S / 2) / PERIOD_S
        assert k == round(k)  # on the grid: whole periods plus half a period
    assert slot >= before and later > slot


def test_node_behind_by_less_than_a_period_sweeps_at_once():
    vc = VirtualClock(T0_S)
    c = _clock(1, vc)
    first = c.wait()
    vc.t_s = first + PERIOD_S * 1.5  # the host was busy: half a period past the next slot
    slept = len(vc.sleeps)
    slot = c.wait()
    assert len(vc.sleeps) == slept  # no waiting: it is late already
    assert slot == first + PERIOD_S  # that slot, not a later one
    assert c.wait() == first + 2 * PERIOD_S  # and back on the grid at once


def test_node_behind_by_more_than_a_period_skips_to_its_next_slot_instead_of_bursting():
    vc = VirtualClock(T0_S)
    c = _clock(2, vc)
    first = c.wait()
    vc.t_s = first + PERIOD_S * 3.25  # three slots missed
    before = vc.t_s
    slot = c.wait()
    assert slot == first + 4 * PERIOD_S  # the next slot from now, not a missed one
    assert vc.sleeps[-1] == slot - before and vc.t_s == slot
    assert c.wait() == slot + PERIOD_S


def test_node_exactly_on_its_slot_does_not_sleep():
    vc = VirtualClock(T0_S + PERIOD_S / 2)  # node 2's slot
    c = _clock(2, vc)
    assert c.wait() == vc.t_s and vc.sleeps == []


@pytest.mark.parametrize("period_s", [0.0, -0.1, float("nan"), float("inf")])
def test_sweep_clock_refuses_a_period_that_is_not_positive_and_finite(period_s):
    with pytest.raises(ConfigError, match="sweep period"):
        SweepClock(period_s, 1)


def _sim_source(node_id: int, *, sweep_rate_hz: float) -> NodeSweepSource:
    """Node ``node_id`` of the built-in simulated pair, as ``open_source("sim", …,
    radio_thread=True)`` opens it, with a capture bound that does not fail a busy host."""
    radio = RadioConfig()
    spec = default_sequence(radio)
    serial = sim_serial("paper-room", 0, node_id, 0)
    node = Node.open(node_id, sim_radio_args("paper-room", 0, node_id, 0),
                     f"sp8tsim://{serial}", capture_timeout_s=SIM_CAPTURE_TIMEOUT_S)
    try:
        node.configure(radio, spec.generate())
    except BaseException:
        node.close()
        raise
    return NodeSweepSource(node, spec, sweep_rate_hz=sweep_rate_hz, radio_thread=True)


def test_simulated_radio_captures_the_next_sweep_in_its_slot_while_the_host_computes():
    src = _sim_source(1, sweep_rate_hz=20.0)  # a slot every 50 ms
    try:
        first = src.sweep()
        radio = [t for t in threading.enumerate() if t.name.startswith("radio-node1")]
        assert len(radio) == 1
        main_nice = os.getpriority(os.PRIO_PROCESS, threading.get_native_id())
        assert os.getpriority(os.PRIO_PROCESS, radio[0].native_id) == min(
            19, main_nice + SIM_RADIO_THREAD_NICE)
        # The host is busy elsewhere and asks for nothing: the radio thread sweeps on its
        # own. Wait for that event (the node's sweep count), not for a span of time.
        while src.counters["sweeps"] < 2:
            time.sleep(0.005)
        asked_wall_s = time.time()
        second = src.sweep()
    finally:
        src.close()
    assert second.sweep_id == first.sweep_id + 1
    # its last sample was captured before the host asked for it
    assert second.end_s <= asked_wall_s
    assert second.end_s > first.end_s


def _until(pred, step) -> None:
    """Run ``step`` until ``pred()`` holds (the module's time bound guards a hang)."""
    while not pred():
        step()


def test_fusion_publishes_the_map_before_the_echoes_it_used_and_forwards_only_those():
    agents = [StreamServer(EPHEMERAL, None, heartbeat_interval_s=0.1) for _ in (1, 2)]
    fusion_srv = StreamServer(EPHEMERAL, None, heartbeat_interval_s=0.1)
    clients: list[StreamClient] = []
    try:
        clients = [StreamClient(a.pub_endpoint, None, topics=(s.TOPIC_ECHOES,))
                   for a in agents]
        # live once each agent's welcome heartbeat arrived
        _until(lambda: all(c.sub.poll(0) for c in clients),
               lambda: [a.poll(0.01) for a in agents])
        fusion = Fusion(clients, fusion_srv, LatestSweepEstimator("paper"))
        with StreamClient(fusion_srv.pub_endpoint, None,
                          topics=(s.TOPIC_MAP, s.TOPIC_ECHOES)) as viewer:
            _until(lambda: viewer.sub.poll(0), lambda: fusion_srv.poll(0.01))
            for node in (1, 2):  # three sweeps of each node queue up before fusion runs
                agent = NodeAgent(node, SyntheticSweepSource(node, sweep_rate_hz=1000.0),
                                  agents[node - 1])
                for _ in range(3):
                    agent.step()
            # all six frames are at the fusion's inputs (read into their clients' queues,
            # where the fusion's next step finds them), however long their way took
            _until(lambda: all(c.counters["updates_echoes"] == 3 for c in clients),
                   lambda: [c.sub.poll(100) and c.drain() for c in clients])
            assert fusion.step(0.0) == 1  # node 1 alone gives no map; node 1 + node 2 does
            fusion_srv.end(0.0)  # its last message: the viewer has everything once it is in
            seen, ended = [], False
            while not ended:
                ev = viewer.recv(1.0)
                ended = ev is not None and ev.kind == "end"
                if ev is not None and ev.kind == "update":
                    m = ev.message
                    seen.append((m.topic, m.body.get("node_id"), m.body.get("sweep_id")))
    finally:
        for c in clients:
            c.close()
        for srv in (*agents, fusion_srv):
            srv.close()
    assert viewer.counters["missing"] == 0
    assert fusion.counters["input_coalesced"] == 4  # two older sweeps of each node
    # the map first, then the echoes it used: the newest sweep of each node, and only those
    assert [t for t, _, _ in seen] == [s.TOPIC_MAP, s.TOPIC_ECHOES, s.TOPIC_ECHOES]
    assert sorted((n, i) for t, n, i in seen if t == s.TOPIC_ECHOES) == [(1, 2), (2, 2)]
