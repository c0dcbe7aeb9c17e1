"""Node agent and fusion in one process over real 127.0.0.1 sockets: the agent's sources,
CIR requests, and a fusion that never builds a backlog behind a slow estimator."""

from __future__ import annotations

import time

import pytest

from sectormap.estimator.inputs import LEAKAGE_RESIDUE_RTT_S
from sectormap.firmware_iface.base import ConfigError
from sectormap.tools.session.agent import NodeAgent
from sectormap.tools.session.estimators import Estimator, LatestSweepEstimator, make_estimator
from sectormap.tools.session.fusion import Fusion, connect_agents
from sectormap.tools.session.sources import (
    SYNTHETIC_POSES,
    SYNTHETIC_WALLS_M,
    Sweep,
    SweepSource,
    SyntheticSweepSource,
    open_source,
)
from sectormap.tools.stream import schema as s
from sectormap.tools.stream.net import StreamClient, StreamServer

# the simulated node's DSP is compiled outside the time bounds; the bound is a hang guard
pytestmark = pytest.mark.usefixtures("compiled_detector", "time_bound")
TIME_BOUND_S = 120
EPHEMERAL = "tcp://127.0.0.1:*"
C_M_S = 299_792_458.0


class SlowEstimator(Estimator):
    """Counts the sweeps it is given and takes ``delay_s`` over each."""

    def __init__(self, delay_s: float) -> None:
        self.delay_s = delay_s
        self.inner = LatestSweepEstimator("paper")
        self.calls: list[tuple[int, int]] = []

    def update(self, node_id, sector_echoes, pose, now_s):
        self.calls.append((node_id, sector_echoes[0].sweep_id))
        time.sleep(self.delay_s)
        return self.inner.update(node_id, sector_echoes, pose, now_s)


class FlakySource(SweepSource):
    """Every third sweep of a synthetic source fails with a device timeout."""

    def __init__(self) -> None:
        self.good = SyntheticSweepSource(1, sweep_rate_hz=1000.0)
        self.node_id = 1
        self.calls = 0

    def sweep(self, want_cir=False):
        from sectormap.firmware_iface.errors import DeviceTimeoutError
        self.calls += 1
        if self.calls % 3 == 0:
            raise DeviceTimeoutError("bulk read timed out", device="SIM0001")
        return self.good.sweep(want_cir)


def _wait(pred, step) -> None:
    """Run ``step`` until ``pred()`` holds: a wait for an event (the time bound guards it)."""
    while not pred():
        step()


def _until_end(c: StreamClient) -> list:
    """Every event of ``c`` up to and including its publisher's end of stream."""
    events = []
    while not events or events[-1].kind != "end":
        ev = c.recv(1.0)
        if ev is not None:
            events.append(ev)
    return events


def test_fusion_skips_to_the_newest_sweep_of_each_node_instead_of_queueing():
    agents = [StreamServer(EPHEMERAL, EPHEMERAL, heartbeat_interval_s=0.1) for _ in (1, 2)]
    fusion_srv = StreamServer(EPHEMERAL, EPHEMERAL, heartbeat_interval_s=0.1)
    sources = {n: SyntheticSweepSource(n, sweep_rate_hz=1000.0) for n in (1, 2)}
    clients = []
    try:
        for a in agents:
            a.poll(0.0)
        clients = [StreamClient(a.pub_endpoint, None, topics=(s.TOPIC_ECHOES,))
                   for a in agents]
        # live once each agent's welcome heartbeat arrived
        _wait(lambda: all(c.sub.poll(0) for c in clients),
              lambda: [a.poll(0.01) for a in agents])
        est = SlowEstimator(0.02)
        fusion = Fusion(clients, fusion_srv, est)
        for node in (1, 2):  # five sweeps of each node arrive while fusion is busy
            agent = NodeAgent(node, sources[node], agents[node - 1])
            for _ in range(5):
                agent.step()
        # all ten frames are at the fusion's inputs (read into their clients' queues, where
        # its next step finds them), however long their way took
        _wait(lambda: all(c.counters["updates_echoes"] == 5 for c in clients),
              lambda: [c.sub.poll(100) and c.drain() for c in clients])
        maps = fusion.step(0.0)
        assert sorted(est.calls) == [(1, 4), (2, 4)], est.calls
        assert fusion.counters["input_coalesced"] == 8
        assert maps == 1  # node 1 alone is not a map; node 1 + node 2 is
    finally:
        for c in clients:
            c.close()
        for srv in (*agents, fusion_srv):
            srv.close()


def test_agent_publishes_cirs_only_for_requested_sweeps_in_process():
    with StreamServer(EPHEMERAL, EPHEMERAL, heartbeat_interval_s=0.1) as srv:
        agent = NodeAgent(1, SyntheticSweepSource(1, sweep_rate_hz=200.0), srv)
        with StreamClient(srv.pub_endpoint, srv.snapshot_endpoint,
                          topics=(s.TOPIC_CIRS, s.TOPIC_ECHOES)) as c:
            _wait(lambda: c.sub.poll(0), lambda: agent.step())
            # the request is answered from the agent's loop; run it while we wait
            import threading
            result: dict = {}
            t = threading.Thread(target=lambda: result.update(
                c.request("CIRS?", {"sweeps": 2}, timeout_s=60.0)))
            t.start()
            while t.is_alive():
                srv.poll(0.01)
            t.join()
            assert result == {"node_id": 1, "sweeps": 2, "granted": 2, "pending": 2,
                              "pending_total": 2, "cap": 1000}
            for _ in range(6):
                agent.step()
            srv.end(0.0)  # its last message: once it is in, so is everything before it
            cirs = [s.cir_from_message(ev.message) for ev in _until_end(c)
                    if ev.kind == "update" and ev.topic == s.TOPIC_CIRS]
    assert len(cirs) == 2
    assert agent.cir_sweeps_pending == 0
    # node 1 faces the right wall (x = 5.0 m) with sector 0: its echo at 2 x 5.0 m / c
    cir = cirs[0]
    peak_delay_s = cir.delay_s[abs(cir.taps[0][cir.delay_s > 20e-9]).argmax()
                               + (cir.delay_s <= 20e-9).sum()]
    assert abs(peak_delay_s * C_M_S / 2 - SYNTHETIC_WALLS_M[1]) < 0.75  # half a 1.5 m bin


def test_synthetic_source_reports_truth_and_pose():
    src = SyntheticSweepSource(2, sweep_rate_hz=1000.0)
    r = src.sweep(False)
    assert src.pose == SYNTHETIC_POSES[1] and r.cir is None and r.captures == ()
    assert src.truth.walls_m == SYNTHETIC_WALLS_M
    assert [se.sector for se in r.sectors] == list(range(8))
    assert src.sweep(False).sweep_id == r.sweep_id + 1


def test_unknown_source_and_estimator_names_are_refused_by_name():
    with pytest.raises(ConfigError, match="'radar'"):
        open_source("radar", 1)
    with pytest.raises(ConfigError, match="'magic'"):
        make_estimator("magic")


def test_simulated_node_source_sends_driver_and_dsp_echoes_of_the_paper_room():
    # on the calling thread: the radio thread's lowered priority is test_stream_pacing's
    # subject, and on a loaded host its synthesis could outlast the default capture bound
    src = open_source("sim", 1)
    try:
        with StreamServer(EPHEMERAL, EPHEMERAL, heartbeat_interval_s=0.1) as srv:
            agent = NodeAgent(1, src, srv)
            with connect_agents([(srv.pub_endpoint, None)])[0] as c:
                _wait(lambda: c.sub.poll(0), lambda: srv.poll(0.01))
                _wait(lambda: agent.step(), lambda: None)  # one sweep through driver and DSP
                srv.end(0.0)
                frames = [s.echo_frame_from_message(ev.message) for ev in _until_end(c)
                          if ev.kind == "update"]
    finally:
        src.close()
    f = frames[-1]
    assert f.node_id == 1 and len(f.sectors) == 8
    assert f.pose is not None and f.truth is not None and len(f.truth["walls_m"]) == 4
    assert f.sweep_end_wall_s <= time.time()
    # what the DSP found before time zero is the leakage's residue, within one tap
    assert all(e.rtt_s >= -LEAKAGE_RESIDUE_RTT_S for se in f.sectors for e in se.echoes)
    assert sum(len(se.echoes) for se in f.sectors) > 0


def test_agent_survives_failing_sweeps_and_reports_them_in_its_heartbeat():
    with StreamServer(EPHEMERAL, None, heartbeat_interval_s=0.05) as srv:
        agent = NodeAgent(1, FlakySource(), srv)
        with StreamClient(srv.pub_endpoint, None, topics=(s.TOPIC_ECHOES,)) as c:
            _wait(lambda: c.sub.poll(0), lambda: srv.poll(0.01))
            for _ in range(9):
                agent.step()
            srv.end(0.0)  # the end of stream is a heartbeat too: it carries the counters
            updates = sum(ev.kind == "update" for ev in _until_end(c))
            hb = c.last_heartbeat
    assert agent.counters["sweep_errors"] == 3 and agent.counters["sweeps"] == 6
    assert updates == 6
    assert hb is not None
    assert hb.body["counters"]["agent"] == {"sweeps": 6, "sweep_errors": 3}
    assert hb.body["counters"]["stream"]["sent_echoes"] == 6


def test_agent_drops_non_finite_echoes_and_sends_an_unknown_noise_floor_as_null():
    import math

    from sectormap.dsp.types import Echo, SectorEchoes

    class OneSweep(SweepSource):
        node_id = 1
        pose = SYNTHETIC_POSES[0]

        def sweep(self, want_cir=False):
            good = Echo(0, 33.4e-9, 1e-10, 25.0, 1e-3 + 0j)
            bad = Echo(0, 40.0e-9, 1e-10, math.inf, 1e-3 + 0j)
            se = SectorEchoes(1, 0, 0, (good, bad), noise_floor_db=-math.inf)
            return Sweep(1, 0, time.time(), sectors=(se,))

    with StreamServer(EPHEMERAL, None, heartbeat_interval_s=0.05) as srv:
        agent = NodeAgent(1, OneSweep(), srv)
        with StreamClient(srv.pub_endpoint, None, topics=(s.TOPIC_ECHOES,)) as c:
            _wait(lambda: c.sub.poll(0), lambda: srv.poll(0.01))
            agent.step()
            ev = None
            while ev is None or ev.kind != "update":
                ev = c.recv(1.0)
    frame = s.echo_frame_from_message(ev.message)
    assert ev.message.body["sectors"][0]["noise_floor_db"] is None
    assert math.isnan(frame.sectors[0].noise_floor_db)
    assert [e.rtt_s for e in frame.sectors[0].echoes] == [33.4e-9]
    assert agent.counters["nonfinite_echoes_dropped"] == 1 and agent.counters["sweeps"] == 1
