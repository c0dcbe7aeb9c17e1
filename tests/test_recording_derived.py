"""Derived data beside a recording, and live/replay equivalence of the session loop."""

from __future__ import annotations

import json
import math
import zipfile

import numpy as np
import pytest

from sectormap.estimator.synthetic import synthetic_sweep
from sectormap.estimator.types import MapQuality, NodePose, RoomMap
from sectormap.firmware_iface.base import RadioConfig
from sectormap.tools.record.derived import (
    DerivedWriter,
    derived_summary,
    entry_digest,
    load_derived,
)
from sectormap.tools.record.errors import RecordingError
from sectormap.tools.record.reader import RecordingReader
from sectormap.tools.record.writer import SessionRecorder
from sectormap.tools.session import config as sc
from sectormap.tools.session.pipeline import (
    SessionPipeline,
    SweepProcessor,
    replay_pipeline,
    run_session,
    sequence_spec,
    session_estimator,
)
from sectormap.tools.session.setup import open_sim_nodes, session_calibrations
from sectormap.tools.session.sources import Sweep

pytestmark = pytest.mark.usefixtures("compiled_detector")  # conftest.py
WALLS = (-2.0, 4.5, -1.5, 5.0)
POSES = {1: NodePose(1, 0.0, 0.0, 0.0), 2: NodePose(2, 1.5, 1.0, 0.0)}
RADIO = RadioConfig(periods=4)


def _entries(n: int):
    est = session_estimator("robust", RADIO, POSES)
    out = []
    for i in range(n):
        node = 1 + i % 2
        echoes = synthetic_sweep(WALLS, POSES[node], sweep_id=i // 2, range_sigma_m=0.02,
                                 rng=np.random.default_rng(i))
        room_map = est.update(node, echoes, POSES[node], 100.0 + i)
        out.append((node, i // 2, i, echoes, room_map))
    return out


def test_entries_read_back_equal_to_the_last_bit(tmp_path):
    entries = _entries(5)
    w = DerivedWriter(tmp_path / "derived", flush_entries=2, software_version="t",
                      session_id="s")
    for node, sweep, seq, echoes, room_map in entries:
        w.add(node_id=node, sweep_id=sweep, session_seq=seq, sector_echoes=echoes,
              room_map=room_map)
    w.close()
    got = load_derived(tmp_path / "derived")
    assert [(e.node_id, e.sweep_id, e.session_seq) for e in got] == \
        [(n, s, q) for n, s, q, _, _ in entries]
    for e, (_, _, _, echoes, room_map) in zip(got, entries, strict=True):
        assert list(e.sector_echoes) == list(echoes)  # dataclass equality, float by float
        assert e.room_map.walls_m == room_map.walls_m or np.allclose(
            e.room_map.walls_m, room_map.walls_m, equal_nan=True, rtol=0, atol=0)
        assert entry_digest(None, e.sector_echoes, e.room_map) == \
            entry_digest(None, echoes, room_map)
    assert derived_summary(tmp_path / "derived")["chunks"] == 3
    assert derived_summary(tmp_path / "derived")["entries"] == 5


def test_a_map_with_found_headings_reads_back_with_its_heading_sigma(tmp_path):
    # node 1's heading unknown: the map's poses hold the found headings, heading_sigma_deg
    # their σ (∞ when the fit gave no bound), and the pose the estimator got has None
    room = RoomMap(walls_m=(-6.7, 1.1, -4.1, 0.6), sigma_m=(0.2, 0.2, 0.2, 0.8),
                   poses=(NodePose(1, 0.0, 0.0, -53.2), NodePose(2, -3.0, -1.5, 109.8)),
                   wall_distances_m={1: (6.7, 1.1, 4.1, 0.6), 2: (3.7, 4.1, 2.6, 2.1)},
                   method="robust", quality=MapQuality.HEADING_UNCERTAIN,
                   heading_sigma_deg={1: 2.5, 2: math.inf})
    w = DerivedWriter(tmp_path / "derived", flush_entries=1)
    w.add(node_id=1, sweep_id=0, session_seq=0, room_map=room,
          pose=NodePose(1, 0.0, 0.0, None), time_s=1.0)
    w.close()
    (e,) = load_derived(tmp_path / "derived")
    assert e.room_map == room and e.room_map.room_axis_deg == pytest.approx(53.2)
    assert e.pose == NodePose(1, 0.0, 0.0, None)


def test_chunks_open_with_numpy_without_pickle_and_carry_a_versioned_manifest(tmp_path):
    cfg = sc.SessionConfig(radio=RADIO)
    spec = sequence_spec(cfg.sequence, cfg.radio)
    setup = open_sim_nodes(cfg, spec)
    try:
        cir, _ = SweepProcessor(spec, {})(setup.sources[0].sweep())
    finally:
        setup.close()
    w = DerivedWriter(tmp_path / "derived", flush_entries=1)
    w.add(node_id=1, sweep_id=0, session_seq=0, cir=cir)
    path = next((tmp_path / "derived").iterdir())
    with np.load(path, allow_pickle=False) as npz:
        manifest = json.loads(npz["manifest.json"])
        taps = npz["e0_cir_taps"]
    assert manifest["schema"] == "sectormap.derived"
    assert manifest["schema_version"].split(".")[0] == "1"
    assert manifest["entries"][0]["cir"]["taps"] == {"__array__": "e0_cir_taps"}
    assert taps.dtype == np.complex64 and taps.shape == (8, RADIO.sequence_length)
    assert taps.tobytes() == cir.taps.tobytes()
    back = load_derived(tmp_path / "derived")[0].cir
    assert back.sectors == cir.sectors and back.flags == cir.flags
    assert back.delay_s.tobytes() == cir.delay_s.tobytes()


def _rewrite_manifest(path, fn):
    with zipfile.ZipFile(path) as zf:
        members = {n: zf.read(n) for n in zf.namelist()}
    manifest = json.loads(members["manifest.json"])
    fn(manifest)
    members["manifest.json"] = json.dumps(manifest).encode()
    with zipfile.ZipFile(path, "w") as zf:
        for n, b in members.items():
            zf.writestr(n, b)


@pytest.mark.parametrize("edit, message", [
    (lambda m: m.__setitem__("schema_version", "2.0"), "derived schema version '2.0'"),
    (lambda m: m.__setitem__("schema", "other"), "expected 'sectormap.derived'"),
    (lambda m: m["entries"][0]["sector_echoes"][0].pop("noise_floor_db"),
     "'noise_floor_db' is missing"),
    (lambda m: m["entries"][0].pop("session_seq"), "session_seq"),
])
def test_bad_derived_chunks_raise_recording_error(tmp_path, edit, message):
    w = DerivedWriter(tmp_path / "derived", flush_entries=1)
    (node, sweep, seq, echoes, room_map), = _entries(1)
    w.add(node_id=node, sweep_id=sweep, session_seq=seq, sector_echoes=echoes,
          room_map=room_map)
    path = next((tmp_path / "derived").iterdir())
    _rewrite_manifest(path, edit)
    with pytest.raises(RecordingError, match=message):
        load_derived(tmp_path / "derived")


def test_truncated_chunk_is_a_recording_error(tmp_path):
    w = DerivedWriter(tmp_path / "derived", flush_entries=1)
    (node, sweep, seq, echoes, room_map), = _entries(1)
    w.add(node_id=node, sweep_id=sweep, session_seq=seq, sector_echoes=echoes,
          room_map=room_map)
    path = next((tmp_path / "derived").iterdir())
    path.write_bytes(path.read_bytes()[:100])
    with pytest.raises(RecordingError, match="cannot read derived chunk"):
        load_derived(tmp_path / "derived")


@pytest.mark.usefixtures("sim_bench")  # time bound and clean simulated bench (conftest)
def test_replay_of_a_recorded_session_reproduces_live_results_bit_for_bit(tmp_path):
    # the live session path (driver-layer nodes on the simulated radio, calibration measured
    # at start, DSP process_sweep, live estimator) against replay_pipeline, which rebuilds
    # everything from the recording's metadata alone
    cfg = sc.SessionConfig(radio=RADIO)
    spec = sequence_spec(cfg.sequence, cfg.radio)
    setup = open_sim_nodes(cfg, spec)
    try:
        cals, cal_ref = session_calibrations(cfg, setup, spec, simulated=True)
        live = SessionPipeline(SweepProcessor(spec, cals),
                               session_estimator("robust", RADIO, setup.poses), setup.poses)
        with SessionRecorder(tmp_path / "rec", radio=RADIO, sequence=spec.to_dict(),
                             poses=setup.poses, calibration=cal_ref,
                             session_config=cfg.to_dict(), derived_flush_entries=3) as rec:
            summary = run_session(setup.sources, live, recorder=rec, max_sweeps=3)
    finally:
        setup.close()
    assert summary["sweeps"] == {1: 3, 2: 3}
    recorded = {e.session_seq: e for e in load_derived(tmp_path / "rec" / "derived")}
    assert sorted(recorded) == list(range(6))
    reader = RecordingReader(tmp_path / "rec")
    replay = replay_pipeline(reader)
    for sweep in reader.sweeps():
        r = replay.step(Sweep.of_captures(sweep.captures))
        e = recorded[sweep.session_seq]
        assert (r.node_id, r.sweep_id) == (e.node_id, e.sweep_id)
        assert r.cir.taps.tobytes() == e.cir.taps.tobytes()
        assert entry_digest(r.cir, r.sector_echoes, r.room_map) == \
            entry_digest(e.cir, e.sector_echoes, e.room_map)


def test_a_flushed_chunk_is_fsynced_and_so_is_its_directory(tmp_path, monkeypatch):
    import os
    import stat
    synced: list[bool] = []  # True for a directory
    real_fsync = os.fsync

    def recording_fsync(fd: int) -> None:
        synced.append(stat.S_ISDIR(os.fstat(fd).st_mode))
        real_fsync(fd)
    monkeypatch.setattr(os, "fsync", recording_fsync)
    w = DerivedWriter(tmp_path / "derived", flush_entries=1, durable=True)
    (node, sweep, seq, echoes, room_map), = _entries(1)
    w.add(node_id=node, sweep_id=sweep, session_seq=seq, sector_echoes=echoes,
          room_map=room_map)
    assert synced == [False, True]  # the chunk, then the directory holding its new name
    assert not list((tmp_path / "derived").glob(".*.tmp"))
