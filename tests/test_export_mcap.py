"""``sectormap export REC --mcap OUT``: a real simulated recording's derived data read back
with the ``mcap`` package (protobuf messages decoded with ``mcap-protobuf-support``): every
topic, one message per derived entry, log times on the capture clock, the map's walls."""

from __future__ import annotations

import json
import math

import pytest

pytest.importorskip("foxglove")
from mcap.reader import make_reader  # noqa: E402
from mcap_protobuf.decoder import DecoderFactory  # noqa: E402

from sectormap.estimator.types import MapQuality, NodePose, RoomMap  # noqa: E402
from sectormap.tools.cli import main  # noqa: E402
from sectormap.tools.foxglove import messages as fm  # noqa: E402
from sectormap.tools.record.derived import load_derived  # noqa: E402
from sectormap.tools.record.reader import RecordingReader  # noqa: E402

pytestmark = pytest.mark.usefixtures("compiled_detector", "time_bound")
TIME_BOUND_S = 300
EXPORTED = {fm.TOPIC_ROOM, fm.TOPIC_MAP, fm.TOPIC_TF, fm.TOPIC_POSES, fm.TOPIC_RAYS,
            fm.TOPIC_ECHOES, fm.TOPIC_CIR}


@pytest.fixture(scope="module")
def recording(tmp_path_factory, compiled_detector):
    rec = tmp_path_factory.mktemp("export") / "R"
    assert main(["survey", "--sim", "--sweeps", "3", "--record", str(rec), "--no-stream"]) == 0
    return rec


@pytest.fixture(scope="module")
def exported(recording):
    out = recording.parent / "out.mcap"
    assert main(["export", str(recording), "--mcap", str(out)]) == 0
    return out


def _read(path):
    """``(summary, {topic: [(log_time, decoded)]})``: JSON messages parsed, protobuf ones
    decoded."""
    by_topic: dict[str, list] = {}
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        summary = reader.get_summary()
        for schema, channel, message in reader.iter_messages(log_time_order=False):
            if channel.message_encoding == "json":
                value = json.loads(message.data)  # strict JSON: no NaN
            else:
                assert channel.message_encoding == "protobuf"
                value = DecoderFactory().decoder_for("protobuf", schema)(message.data)
            by_topic.setdefault(channel.topic, []).append((message.log_time, value))
    return summary, by_topic


def _capture_times(rec):
    """{session_seq: the sweep's last dwell time (s)} from the raw recording."""
    times: dict[int, float] = {}
    for seg in RecordingReader(rec).segments:
        for a in seg.annotations:
            seq = a["sectormap:session_seq"]
            times[seq] = max(times.get(seq, 0.0), a["sectormap:timestamp_s"])
    return times


def test_every_topic_one_message_per_entry_at_its_capture_time(recording, exported):
    entries = load_derived(recording / "derived")
    sweeps = list(RecordingReader(recording).sweeps())
    assert len(entries) == len(sweeps) == 6  # 3 sweeps per node
    summary, msgs = _read(exported)
    assert {c.topic for c in summary.channels.values()} == EXPORTED
    schemas = {c.topic: summary.schemas[c.schema_id].name for c in summary.channels.values()}
    assert schemas[fm.TOPIC_ROOM] == schemas[fm.TOPIC_RAYS] == "foxglove.SceneUpdate"
    assert schemas[fm.TOPIC_TF] == "foxglove.FrameTransforms"
    assert schemas[fm.TOPIC_POSES] == "foxglove.PosesInFrame"
    with_map = [e for e in entries if e.room_map is not None]
    assert with_map
    expected = {fm.TOPIC_ECHOES: len(entries), fm.TOPIC_RAYS: len(entries),
                fm.TOPIC_CIR: len(entries), fm.TOPIC_MAP: len(with_map),
                fm.TOPIC_ROOM: len(with_map), fm.TOPIC_TF: len(with_map),
                fm.TOPIC_POSES: len(with_map)}
    assert {t: len(v) for t, v in msgs.items()} == expected
    counts = summary.statistics.channel_message_counts
    assert {c.topic: counts[c.id] for c in summary.channels.values()} == expected
    times = _capture_times(recording)
    for topic, items in msgs.items():
        stamps = [t for t, _ in items]
        assert stamps == sorted(stamps), topic
    assert [t for t, _ in msgs[fm.TOPIC_ECHOES]] == [
        fm.log_time_ns(times[e.session_seq]) for e in entries]
    assert [t for t, _ in msgs[fm.TOPIC_MAP]] == [
        fm.log_time_ns(times[e.session_seq]) for e in with_map]
    for (_, echo), e in zip(msgs[fm.TOPIC_ECHOES], entries, strict=True):
        assert (echo["node_id"], echo["sweep_id"]) == (e.node_id, e.sweep_id)
        assert sum(len(s["echoes"]) for s in echo["sectors"]) == sum(
            len(se.echoes) for se in e.sector_echoes)
    for (_, cir), e in zip(msgs[fm.TOPIC_CIR], entries, strict=True):
        assert (cir["node_id"], cir["sweep_id"]) == (e.node_id, e.sweep_id)
        assert [s["sector"] for s in cir["sectors"]] == list(e.cir.sectors)
        assert all(len(s["magnitude_db"]) == len(cir["range_m"]) > 0 for s in cir["sectors"])
        assert 0.0 <= min(cir["range_m"]) and max(cir["range_m"]) <= fm.DEFAULT_CIR_MAX_RANGE_M


def test_the_walls_decoded_are_the_recordings_map_walls(recording, exported):
    with_map = [e for e in load_derived(recording / "derived") if e.room_map is not None]
    _, msgs = _read(exported)
    truth = RecordingReader(recording).global_info["sectormap:session_config"]["truth"]
    for (_, m), (_, scene), (_, tf), e in zip(msgs[fm.TOPIC_MAP], msgs[fm.TOPIC_ROOM],
                                              msgs[fm.TOPIC_TF], with_map, strict=True):
        r = e.room_map
        assert m["walls_m"] == list(r.walls_m)  # JSON floats round-trip exactly (metres)
        assert m["sigma_m"] == list(r.sigma_m)
        assert m["truth_walls_m"] == truth["walls_m"]
        ents = {x.id: x for x in scene.entities}
        assert set(ents) == {"room", "truth", "nodes"}
        room = ents["room"]
        assert room.frame_id == fm.ROOM_FRAME
        (loop,) = room.lines
        xs = sorted({p.x for p in loop.points})
        ys = sorted({p.y for p in loop.points})
        assert (xs[0], xs[1], ys[0], ys[1]) == r.walls_m
        bands = sorted((c.size.x, c.size.y) for c in room.cubes)
        assert len(bands) == 4
        widths = sorted(min(b) for b in bands)
        assert widths == pytest.approx(sorted(2 * s for s in r.sigma_m))
        t = {p.x for p in ents["truth"].lines[0].points} | {p.y for p in ents["truth"].lines[0].points}
        assert all(any(math.isclose(w, v, abs_tol=1e-9) for v in t) for w in truth["walls_m"])
        poses = {x.child_frame_id: (x.translation.x, x.translation.y) for x in tf.transforms}
        assert poses == {f"node{p.node_id}": (p.x_m, p.y_m) for p in r.poses}


def test_export_refuses_an_existing_file_unless_forced(recording, exported, capsys):
    size = exported.stat().st_size
    assert main(["export", str(recording), "--mcap", str(exported)]) == 1
    assert "exists" in capsys.readouterr().err
    assert exported.stat().st_size == size
    assert main(["export", str(recording), "--mcap", str(exported), "--force", "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["entries"] == 6 and summary["messages"][fm.TOPIC_MAP] >= 1
    assert main(["export", str(recording.parent / "nothing"), "--mcap",
                 str(recording.parent / "x.mcap")]) == 1


def test_an_unobserved_wall_is_null_and_draws_no_room(tmp_path):
    import foxglove
    ctx = foxglove.Context()
    out = tmp_path / "nan.mcap"
    room = RoomMap(walls_m=(-1.0, float("nan"), -2.0, 3.0), sigma_m=(0.1, float("nan"), 0.2, 0.3),
                   poses=(NodePose(1, 0.0, 0.0), NodePose(2, 1.0, -1.0, 90.0)),
                   wall_distances_m={}, method="robust", quality=MapQuality.WALL_UNOBSERVED)
    with foxglove.open_mcap(out, context=ctx):
        ch = fm.FoxgloveChannels(ctx)
        ch.log_map(room, 1.8e9)
    _, msgs = _read(out)
    (_, m), = msgs[fm.TOPIC_MAP]
    assert m["walls_m"] == [-1.0, None, -2.0, 3.0] and m["quality_flags"] == ["WALL_UNOBSERVED"]
    (_, scene), = msgs[fm.TOPIC_ROOM]
    room_entity = next(e for e in scene.entities if e.id == "room")
    assert not room_entity.lines and not room_entity.cubes
    (_, tf), = msgs[fm.TOPIC_TF]
    node2 = next(t for t in tf.transforms if t.child_frame_id == "node2")
    assert node2.rotation.z == pytest.approx(math.sin(math.pi / 4))
