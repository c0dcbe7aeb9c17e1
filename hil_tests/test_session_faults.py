"""Faults during a recorded session are counted and survived (simulated devices).

Faults are injected into the simulated transceiver and switch through their fault plan;
the session runs through the driver layer exactly as `sectormap survey` does.
"""

from __future__ import annotations

import pytest

from sectormap.estimator.types import MapQuality
from sectormap.firmware_iface.base import RadioConfig
from sectormap.firmware_iface.sim import testbed
from sectormap.tools.record.reader import RecordingReader
from sectormap.tools.record.writer import SessionRecorder
from sectormap.tools.session import config as sc
from sectormap.tools.session.pipeline import (
    MAX_CONSECUTIVE_SWEEP_ERRORS,
    SessionPipeline,
    SweepProcessor,
    run_session,
    sequence_spec,
    session_estimator,
)
from sectormap.tools.session.setup import open_sim_nodes, session_calibrations
from sectormap.tools.session.sources import sim_serial

TIME_BOUND_S = 90  # per test (hil_tests/conftest.py time_bound)
pytestmark = pytest.mark.usefixtures("compiled_detector")  # conftest.py


@pytest.fixture()
def session(time_bound):
    cfg = sc.SessionConfig(radio=RadioConfig(periods=8), sim_pair=1)
    spec = sequence_spec(cfg.sequence, cfg.radio)
    setup = open_sim_nodes(cfg, spec)
    plans = {n.node_id: testbed.get_node(sim_serial(cfg.sim_scenario, cfg.sim_pair, n.node_id,
                                                    cfg.sim_seed)).faults
             for n in setup.sources}
    try:
        cals, _ = session_calibrations(cfg, setup, spec, simulated=True)
        pipeline = SessionPipeline(SweepProcessor(spec, cals),
                                   session_estimator("robust", cfg.radio, setup.poses),
                                   setup.poses)
        yield cfg, setup, pipeline, plans
    finally:
        for plan in plans.values():
            plan.clear()
        setup.close()


def test_transient_device_faults_are_retried_counted_and_every_sweep_recorded(session,
                                                                             tmp_path):
    cfg, setup, pipeline, plans = session
    plans[1].add("crc_error", after=5, times=2)
    plans[1].add("switch_no_reply", command="set", after=3)
    plans[2].add("sequence_gap", after=7)
    with SessionRecorder(tmp_path / "rec", radio=cfg.radio) as rec:
        summary = run_session(setup.sources, pipeline, recorder=rec, max_sweeps=3)
    assert all(f.fired for plan in plans.values() for f in plan.faults)  # faults happened
    assert summary["sweeps"] == {1: 3, 2: 3}
    assert summary["sweep_errors"] == {1: 0, 2: 0}
    assert summary["node_counters"]["1"]["retries"] >= 2
    assert summary["node_counters"]["2"]["retries"] >= 1
    sweeps = list(RecordingReader(tmp_path / "rec").sweeps())
    assert len(sweeps) == 6
    assert all(c.good for s in sweeps for c in s.captures)  # retried, not passed on bad


def test_a_node_that_keeps_failing_is_dropped_and_the_session_goes_on(session, tmp_path):
    cfg, setup, pipeline, plans = session
    plans[2].add("switch_wrong_state", command="set", times=10_000)
    with SessionRecorder(tmp_path / "rec", radio=cfg.radio) as rec:
        summary = run_session(setup.sources, pipeline, recorder=rec, max_sweeps=4)
    assert summary["dropped_nodes"] == [2]
    assert summary["sweep_errors"][2] == MAX_CONSECUTIVE_SWEEP_ERRORS
    assert summary["sweeps"] == {1: 4, 2: 0}
    room_map = summary["map"]
    assert room_map is not None and MapQuality.SINGLE_NODE in room_map.quality
    reader = RecordingReader(tmp_path / "rec")
    assert reader.node_ids == (1,)  # no capture under a wrong sector tag was recorded
    assert [s.sweep_id for s in reader.sweeps()] == list(range(
        reader.segments[0].annotations[0]["sectormap:sweep_id"], 4 +
        reader.segments[0].annotations[0]["sectormap:sweep_id"]))
