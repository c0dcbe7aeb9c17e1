"""Estimator-input recordings: entries with pose and capture time read back bit for bit,
replay in process to the same maps, and a damaged manifest gives an error naming it."""

from __future__ import annotations

import json

import numpy as np
import pytest

from sectormap.estimator.synthetic import synthetic_sweep
from sectormap.estimator.types import NodePose
from sectormap.firmware_iface.base import ConfigError, RadioConfig
from sectormap.tools.record.derived import entry_digest
from sectormap.tools.record.errors import RecordingError
from sectormap.tools.record.inputs import MANIFEST_NAME, InputRecorder, read_inputs
from sectormap.tools.session.estimators import make_estimator
from sectormap.tools.session.fusion import replay_inputs

WALLS = (-2.0, 4.5, -1.5, 5.0)
POSES = {1: NodePose(1, 0.0, 0.0, 0.0), 2: NodePose(2, 1.5, 1.0, 0.0)}


def _record(path, estimator: str = "live", steps: int = 10) -> list:
    """Feed ``steps`` alternating sweeps to ``estimator`` while recording its inputs; the
    first sweep of each node comes without a pose and the pose arrives with the next."""
    est = make_estimator(estimator)
    maps = []
    with InputRecorder(path, estimator=estimator, radio=RadioConfig(), flush_entries=3,
                       durable=False) as rec:
        for i in range(steps):
            node = 1 + i % 2
            echoes = synthetic_sweep(WALLS, POSES[node], sweep_id=i // 2, range_sigma_m=0.03,
                                     rng=np.random.default_rng(i))
            pose = POSES[node] if i >= 2 else None
            t = 1_700_000_000.0 + 0.05 * i
            room = est.update(node, echoes, pose, t)
            rec.add(node_id=node, sweep_id=i // 2, sector_echoes=echoes, pose=pose, time_s=t,
                    room_map=room)
            maps.append(room)
    return maps


@pytest.mark.parametrize("estimator", ["live", "live-robust", "paper", "robust"])
def test_recorded_inputs_replay_to_the_same_maps_in_process(tmp_path, estimator):
    maps = _record(tmp_path / "rec", estimator)
    assert sum(m is not None for m in maps) >= 5  # maps once both poses are known
    rec = read_inputs(tmp_path / "rec")
    assert rec.complete and len(rec.entries) == len(maps)
    assert [e.pose for e in rec.entries[:2]] == [None, None]
    assert rec.entries[2].pose == POSES[1] and rec.entries[5].time_s == 1_700_000_000.25
    for e, m in zip(rec.entries, maps, strict=True):
        assert entry_digest(None, None, e.room_map) == entry_digest(None, None, m)
    r = replay_inputs(str(tmp_path / "rec"))
    assert (r.entries, r.identical, r.mismatched) == (len(maps), len(maps), ())


def test_an_interrupted_recording_replays_what_its_chunks_hold(tmp_path):
    rec = InputRecorder(tmp_path / "rec", estimator="live", radio=RadioConfig(),
                        flush_entries=4, durable=False)
    est = make_estimator("live")
    for i in range(6):  # one chunk of 4 written, 2 entries pending when the process dies
        node = 1 + i % 2
        echoes = synthetic_sweep(WALLS, POSES[node], sweep_id=i // 2)
        rec.add(node_id=node, sweep_id=i // 2, sector_echoes=echoes, pose=POSES[node],
                time_s=10.0 + i, room_map=est.update(node, echoes, POSES[node], 10.0 + i))
    read = read_inputs(tmp_path / "rec")  # never closed
    assert not read.complete and len(read.entries) == 4
    assert replay_inputs(str(tmp_path / "rec")).identical == 4


@pytest.mark.parametrize(("edit", "message"), [
    (lambda m: m.update(schema="other"), "not an estimator-input recording"),
    (lambda m: m.update(schema_version="2.0"), "schema version '2.0'"),
    (lambda m: m["radio"].update(carrier_hz=-1.0), "carrier_hz"),
    (lambda m: m.update(estimator=7), "estimator must be a string"),
])
def test_a_damaged_manifest_is_refused_naming_the_file_and_field(tmp_path, edit, message):
    _record(tmp_path / "rec", steps=2)
    path = tmp_path / "rec" / MANIFEST_NAME
    manifest = json.loads(path.read_text())
    edit(manifest)
    path.write_text(json.dumps(manifest))
    with pytest.raises(RecordingError, match=message) as info:
        read_inputs(tmp_path / "rec")
    assert MANIFEST_NAME in str(info.value)


def test_an_unknown_estimator_name_in_the_manifest_is_a_clear_error(tmp_path):
    _record(tmp_path / "rec", steps=2)
    path = tmp_path / "rec" / MANIFEST_NAME
    manifest = json.loads(path.read_text())
    manifest["estimator"] = "magic"
    path.write_text(json.dumps(manifest))
    with pytest.raises(ConfigError, match="unknown estimator 'magic'"):
        replay_inputs(str(tmp_path / "rec"))


def test_a_recording_directory_that_exists_is_refused(tmp_path):
    (tmp_path / "rec").mkdir()
    with pytest.raises(RecordingError, match="already exists"):
        InputRecorder(tmp_path / "rec", estimator="live", radio=RadioConfig())
