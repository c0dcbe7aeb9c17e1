"""The fusion's maps are reproducible: ``sectormap fusion --record DIR`` records every
estimator input (each node's echoes, the pose used, the sweep's capture time) with the map
that came out, and ``sectormap replay DIR`` feeds them to a new estimator of the same kind
and gets every map back bit for bit. Real processes and sockets on 127.0.0.1."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest
from processes import start, stop_all

from sectormap.tools.record.inputs import MANIFEST_NAME, read_inputs
from sectormap.tools.stream import schema as s
from sectormap.tools.stream.net import StreamClient

pytestmark = pytest.mark.usefixtures("time_bound")
TIME_BOUND_S = 180  # hang guard of a test (three processes, then a replay)
EPHEMERAL = "tcp://127.0.0.1:*"
MAPS = 12  # maps the subscriber waits for before the fusion is stopped
REPLAY_TIMEOUT_S = 120.0


def _replay(rec) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "sectormap.tools.cli", "replay", str(rec),
                           "--json"], capture_output=True, text=True, timeout=REPLAY_TIMEOUT_S)


def _record_fusion(rec, estimator: str) -> list[tuple[float, ...]]:
    """Run two synthetic agents and a recording fusion until a subscriber saw ``MAPS``
    maps; return the walls of the maps it saw, in order."""
    procs = []
    seen: list[tuple[float, ...]] = []
    try:
        agents = []
        for node in (1, 2):
            proc, ready = start("agent", "--node", str(node), "--seed", str(node),
                                "--sweep-rate-hz", "40", "--pub", EPHEMERAL, "--snapshot",
                                EPHEMERAL, "--heartbeat-s", "0.2", what=f"agent {node}")
            procs.append(proc)
            agents.append(ready)
        argv = ["fusion", "--pub", EPHEMERAL, "--snapshot", EPHEMERAL, "--estimator",
                estimator, "--record", str(rec), "--heartbeat-s", "0.2"]
        for a in agents:
            argv += ["--agent", f"{a['pub']},{a['snapshot']}"]
        proc, fusion = start(*argv, what="fusion")
        procs.append(proc)
        assert fusion["record"] == str(rec)
        with StreamClient(fusion["pub"], None, topics=(s.TOPIC_MAP,)) as client:
            while len(seen) < MAPS:
                ev = client.recv(1.0)
                if ev is not None and ev.kind == "update":
                    seen.append(s.room_map_from_message(ev.message).walls_m)
    finally:
        codes = stop_all(procs)  # SIGTERM: the fusion closes its recording on the way out
    assert codes == [0, 0, 0]
    return seen


@pytest.mark.parametrize("estimator", ["live", "live-robust", "paper"])
def test_a_recording_of_the_fusions_inputs_replays_to_the_same_maps_bit_for_bit(
        tmp_path, estimator):
    rec = tmp_path / "fusion-inputs"
    seen = _record_fusion(rec, estimator)
    recorded = read_inputs(rec)
    assert recorded.complete and recorded.estimator == estimator
    maps = [e.room_map.walls_m for e in recorded.entries if e.room_map is not None]
    # what the subscriber saw is what was recorded, in order (JSON floats round-trip exactly)
    start_at = maps.index(seen[0])
    assert maps[start_at:start_at + len(seen)] == seen
    out = _replay(rec)
    assert out.returncode == 0, out.stdout + out.stderr[-2000:]
    result = json.loads(out.stdout)
    assert result["entries"] == len(recorded.entries) >= MAPS
    assert result["identical"] == result["entries"]
    assert tuple(result["map"]["walls_m"]) == maps[-1]
    if estimator == "live-robust":
        # live, the fusion searched hypotheses between sweeps; replay, first in the next
        # update: the same maps, fitted under a kept hypothesis after the first
        counters = result["estimator_counters"]
        assert counters["refined_updates"] > 0 and counters["full_solves"] >= 1


def test_replay_says_so_when_the_recorded_maps_are_not_reproduced(tmp_path):
    rec = tmp_path / "fusion-inputs"
    _record_fusion(rec, "live")
    manifest = json.loads((rec / MANIFEST_NAME).read_text())
    manifest["estimator"] = "robust"  # another estimator cannot give the recorded maps
    (rec / MANIFEST_NAME).write_text(json.dumps(manifest))
    out = _replay(rec)
    assert out.returncode == 3, out.stdout + out.stderr[-2000:]
    result = json.loads(out.stdout)
    assert result["identical"] < result["entries"]
    assert result["mismatched_entries"]
