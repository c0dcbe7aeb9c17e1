"""The map stream's wire schema: round trips of every topic, and refusal of bad messages."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from sectormap.dsp.types import CIR, Echo, EchoFlags, SectorEchoes
from sectormap.estimator.types import MapQuality, NodePose, RoomMap
from sectormap.tools.stream import schema as s
from sectormap.tools.stream.errors import StreamError

PUB = "0123456789abcdef0123456789abcdef"


def _room(walls=(-2.0, 5.0, -1.5, 4.0)) -> RoomMap:
    return RoomMap(walls_m=walls, sigma_m=(0.1, 0.2, 0.3, 0.4),
                   poses=(NodePose(1, 0.0, 0.0), NodePose(2, 2.2, 1.1, 90.0)),
                   wall_distances_m={1: (2.0, 5.0, 1.5, 4.0), 2: (4.2, 2.8, 2.6, 2.9)},
                   method="paper", sweeps=((1, 7), (2, 7)),
                   quality=MapQuality.DEGRADED | MapQuality.INCONSISTENT,
                   extras={"notes": ["a"], "cost": np.float64(1.5)})


def _frames(topic, body=None, arrays=None, seq=1, key=""):
    return s.encode(topic, publisher=PUB, seq=seq, t_mono_s=10.0, t_wall_s=1.7e9,
                    body=body, arrays=arrays, key=key)


def _header(frames) -> dict:
    return json.loads(frames[1])


def _with_header(frames, /, **changes):
    h = _header(frames)
    h.update(changes)
    return [frames[0], json.dumps(h).encode(), *frames[2:]]


def test_map_message_round_trips_every_roommap_field():
    room = _room()
    msg = s.decode(_frames(s.TOPIC_MAP, s.room_map_body(room, source_wall_s=1.7e9 + 0.25)))
    back = s.room_map_from_message(msg)
    assert back.walls_m == room.walls_m
    assert back.sigma_m == room.sigma_m
    assert back.poses == room.poses
    assert back.wall_distances_m == room.wall_distances_m
    assert back.sweeps == room.sweeps
    assert back.quality == room.quality
    assert back.method == "paper"
    assert back.extras["cost"] == 1.5
    assert msg.body["source_wall_s"] == 1.7e9 + 0.25
    assert (msg.topic, msg.publisher, msg.seq, msg.t_mono_s) == ("map", PUB, 1, 10.0)


def test_unobserved_wall_travels_as_null_and_comes_back_nan():
    room = _room(walls=(-2.0, float("nan"), -1.5, 4.0))
    frames = _frames(s.TOPIC_MAP, s.room_map_body(room))
    assert _header(frames)["body"]["walls_m"][1] is None
    back = s.room_map_from_message(s.decode(frames))
    assert math.isnan(back.walls_m[1]) and back.walls_m[0] == -2.0


def test_echo_frame_round_trips_every_echo():
    sectors = tuple(
        SectorEchoes(node_id=2, sweep_id=9, sector=k, noise_floor_db=-120.0 - k,
                     flags=EchoFlags.LOW_SNR if k == 3 else EchoFlags.NONE,
                     echoes=tuple(Echo(sector=k, rtt_s=(10 + 5 * j + k) * 1e-9, sigma_s=1e-10,
                                       snr_db=30.0 - j, amplitude=complex(1e-3, -2e-4 * j),
                                       flags=EchoFlags.STRONGEST if j == 0 else
                                       EchoFlags.NONE) for j in range(k % 3)))
        for k in range(8))
    frame = s.EchoFrame(node_id=2, sweep_id=9, sweep_end_wall_s=1.7e9, sectors=sectors,
                        pose=NodePose(2, 2.2, 1.1))
    body, arrays = s.echoes_message_parts(frame)
    back = s.echo_frame_from_message(s.decode(_frames(s.TOPIC_ECHOES, body, arrays)))
    assert back.pose == frame.pose and back.sweep_id == 9
    assert len(back.sectors) == 8
    for a, b in zip(back.sectors, sectors, strict=True):
        assert (a.sector, a.noise_floor_db, a.flags) == (b.sector, b.noise_floor_db, b.flags)
        assert len(a.echoes) == len(b.echoes)
        for ea, eb in zip(a.echoes, b.echoes, strict=True):
            assert ea.rtt_s == eb.rtt_s and ea.snr_db == eb.snr_db and ea.flags == eb.flags
            # amplitude travels as complex64: 24-bit mantissa, ~1e-7 relative
            assert abs(ea.amplitude - eb.amplitude) <= 1e-7 * abs(eb.amplitude)


def test_cir_message_keeps_taps_bit_exact():
    rng = np.random.default_rng(3)
    taps = (rng.standard_normal((8, 64)) + 1j * rng.standard_normal((8, 64))).astype(np.complex64)
    cir = CIR(node_id=1, sweep_id=4, sectors=tuple(range(8)), sample_rate_hz=100e6, taps=taps,
              delay_s=np.arange(64) / 100e6, noise_power=np.full(8, 1e-12),
              flags=(0, 0, 1, 0, 0, 0, 0, 0))
    body, arrays = s.cir_message_parts(cir)
    frames = _frames(s.TOPIC_CIRS, body, arrays)
    assert _header(frames)["frames"][0] == {"name": "taps", "dtype": "<c8", "shape": [8, 64]}
    back = s.cir_from_message(s.decode(frames))
    assert np.array_equal(back.taps, taps)
    assert np.array_equal(back.delay_s, cir.delay_s)
    assert back.flags == cir.flags and back.sample_rate_hz == 100e6


def test_big_endian_arrays_are_sent_little_endian_with_the_same_values():
    a = np.arange(5, dtype=">f8")
    msg = s.decode(_frames(s.TOPIC_CIRS, {}, {"x": a}))
    assert msg.arrays["x"].dtype.str == "<f8"
    assert list(msg.arrays["x"]) == [0.0, 1.0, 2.0, 3.0, 4.0]


@pytest.mark.parametrize("change, needle", [
    ({"schema": "other"}, "schema"),
    ({"major": 2}, "major 2"),
    ({"major": True}, "major"),
    ({"topic": "poses"}, "differs from the topic"),
    ({"publisher": "XYZ"}, "publisher"),
    ({"publisher": PUB + "\n"}, "publisher"),
    ({"seq": -1}, "seq"),
    ({"seq": 1.5}, "seq"),
    ({"seq": True}, "seq"),
    ({"t_wall_s": "now"}, "t_wall_s"),
    ({"body": []}, "body"),
    ({"key": "k" * 100}, "key"),
    ({"frames": [{"name": "x", "dtype": "|O", "shape": [1]}]}, "dtype"),
])
def test_bad_header_field_is_refused_naming_the_field(change, needle):
    frames = _with_header(_frames(s.TOPIC_MAP, {"a": 1}), **change) + [b"\0" * 8]
    if "frames" not in change:
        frames = frames[:2]
    with pytest.raises(StreamError, match=needle):
        s.decode(frames)


def test_nan_in_header_json_is_refused():
    frames = _frames(s.TOPIC_MAP, {"a": 1})
    bad = frames[1].replace(b'"a":1', b'"a":NaN')
    with pytest.raises(StreamError, match="NaN"):
        s.decode([frames[0], bad])


def test_frame_size_must_match_dtype_and_shape():
    frames = _frames(s.TOPIC_CIRS, {}, {"x": np.zeros(4, "<f4")})
    with pytest.raises(StreamError, match="needs 16 bytes, the frame has 15"):
        s.decode([frames[0], frames[1], frames[2][:-1]])
    with pytest.raises(StreamError, match="describes 1 binary frames but the message carries 0"):
        s.decode(frames[:2])


def test_unknown_topic_and_short_messages_are_refused():
    with pytest.raises(StreamError, match="unknown topic"):
        s.decode([b"mapx", b"{}"])
    with pytest.raises(StreamError, match="at least 2 frames"):
        s.decode([b"map"])
    with pytest.raises(StreamError, match="unknown topic"):
        s.encode("nope", publisher=PUB, seq=1, t_mono_s=0.0, t_wall_s=0.0)


def test_encoder_refuses_object_arrays_and_non_finite_bodies():
    with pytest.raises(StreamError, match="dtype"):
        _frames(s.TOPIC_CIRS, {}, {"x": np.array([object()])})
    with pytest.raises(StreamError, match="finite JSON"):
        _frames(s.TOPIC_MAP, {"x": float("inf")})


def test_heartbeat_reports_last_sequence_numbers():
    body = s.heartbeat_body({"map": 41, "echoes": 7}, 0.5, {"sent_map": 41})
    last, interval = s.heartbeat_fields(s.decode(_frames(s.TOPIC_HEARTBEAT, body)))
    assert last == {"map": 41, "echoes": 7} and interval == 0.5


def test_end_of_stream_is_a_heartbeat_flag_absent_meaning_false():
    plain = s.decode(_frames(s.TOPIC_HEARTBEAT, s.heartbeat_body({"map": 3}, 1.0, {})))
    end = s.decode(_frames(s.TOPIC_HEARTBEAT, s.heartbeat_body({"map": 3}, 1.0, {},
                                                                end=True)))
    assert not s.heartbeat_is_end(plain) and "end" not in plain.body
    assert s.heartbeat_is_end(end) and s.heartbeat_fields(end) == ({"map": 3}, 1.0)
    bad = s.decode(_frames(s.TOPIC_HEARTBEAT, {**end.body, "end": "yes"}))
    with pytest.raises(StreamError, match="end"):
        s.heartbeat_is_end(bad)
    assert s.SCHEMA_MINOR >= 1 and end.minor == s.SCHEMA_MINOR


def _turned_room(sigma_deg=2.5) -> RoomMap:
    """A map whose node-1 heading the estimator found (-53.2° in the walls' frame)."""
    return RoomMap(walls_m=(-6.69, 1.06, -4.07, 0.60), sigma_m=(0.18, 0.16, 0.18, 0.82),
                   poses=(NodePose(1, 0.0, 0.0, -53.2), NodePose(2, -3.0, -1.5, 109.8)),
                   wall_distances_m={1: (6.69, 1.06, 4.07, 0.6), 2: (3.69, 4.06, 2.57, 2.1)},
                   method="robust", quality=MapQuality.HEADING_UNCERTAIN,
                   heading_sigma_deg={1: sigma_deg, 2: sigma_deg})


def test_map_and_poses_carry_the_found_headings_their_sigma_and_the_room_axis():
    room = _turned_room()
    frames = _frames(s.TOPIC_MAP, s.room_map_body(room))
    body = _header(frames)["body"]
    assert body["heading_sigma_deg"] == {"1": 2.5, "2": 2.5}
    assert body["room_axis_deg"] == pytest.approx(53.2)
    assert body["quality_flags"] == ["HEADING_UNCERTAIN"]
    back = s.room_map_from_message(s.decode(frames))
    assert back.poses == room.poses and back.heading_sigma_deg == room.heading_sigma_deg
    assert back.room_axis_deg == room.room_axis_deg and back.quality == room.quality
    pmsg = s.decode(_frames(s.TOPIC_POSES, s.poses_body(room.poses, room.heading_sigma_deg)))
    assert s.poses_from_message(pmsg) == room.poses
    assert s.poses_heading_sigma(pmsg) == {1: 2.5, 2: 2.5}
    # no bound on the heading (the fit failed): null on the wire, ∞ back
    unbounded = s.room_map_from_message(s.decode(_frames(
        s.TOPIC_MAP, s.room_map_body(_turned_room(math.inf)))))
    assert unbounded.heading_sigma_deg == {1: math.inf, 2: math.inf}


def test_messages_without_heading_fields_still_parse_as_given_headings():
    body = s.room_map_body(_room())
    assert body["heading_sigma_deg"] == {} and body["room_axis_deg"] is None
    for key in ("heading_sigma_deg", "room_axis_deg"):
        del body[key]
    for p in body["poses"]:
        del p["heading_deg"]  # minor 0: a pose without a heading is wall-aligned
    back = s.room_map_from_message(s.decode(_frames(s.TOPIC_MAP, body)))
    assert back.heading_sigma_deg == {} and back.room_axis_deg is None
    assert all(p.heading_deg == 0.0 for p in back.poses)
    pmsg = s.decode(_frames(s.TOPIC_POSES, s.poses_body(_room().poses)))
    assert "heading_sigma_deg" not in pmsg.body and s.poses_heading_sigma(pmsg) == {}


def test_an_unknown_heading_travels_as_null():
    sectors = (SectorEchoes(1, 0, 0, (Echo(0, 1e-8, 1e-10, 20.0, 1e-3),), -120.0),)
    frame = s.EchoFrame(1, 0, 1.0, sectors, NodePose(1, 0.0, 0.0, None))
    body, arrays = s.echoes_message_parts(frame)
    assert body["pose"]["heading_deg"] is None
    back = s.echo_frame_from_message(s.decode(_frames(s.TOPIC_ECHOES, body, arrays)))
    assert back.pose == NodePose(1, 0.0, 0.0, None)


@pytest.mark.parametrize(("change", "needle"), [
    ({"room_axis_deg": 95.0}, "room_axis_deg must be in"),
    ({"room_axis_deg": 10.0}, "disagrees"),
    ({"room_axis_deg": "53"}, "room_axis_deg must be a finite number"),
    ({"heading_sigma_deg": {"1": -1.0}}, ">= 0"),
    ({"heading_sigma_deg": {"x": 1.0}}, "must be a node id"),
    ({"heading_sigma_deg": {"3": 1.0}, "room_axis_deg": None}, "without a heading"),
    ({"heading_sigma_deg": [1.0]}, "must be an object"),
    ({"heading_sigma_deg": {str(i): 1.0 for i in range(s.MAX_HEADING_NODES + 1)}},
     "at most"),
])
def test_bad_heading_fields_are_refused_naming_them(change, needle):
    body = {**s.room_map_body(_turned_room()), **change}
    with pytest.raises(StreamError, match=needle):
        s.room_map_from_message(s.decode(_frames(s.TOPIC_MAP, body)))


def test_echo_frame_with_sectors_claiming_more_echoes_than_sent_is_refused():
    sectors = (SectorEchoes(1, 0, 0, (Echo(0, 1e-8, 1e-10, 20.0, 1e-3),), -120.0),)
    body, arrays = s.echoes_message_parts(s.EchoFrame(1, 0, 1.0, sectors))
    body["sectors"][0]["n_echoes"] = 2
    with pytest.raises(StreamError, match="more echoes"):
        s.echo_frame_from_message(s.decode(_frames(s.TOPIC_ECHOES, body, arrays)))


# --- fuzzing: nothing but StreamError ever comes out of the decoders -----------------------
_TYPED = (s.room_map_from_message, s.echo_frame_from_message, s.cir_from_message,
          s.poses_from_message, s.poses_heading_sigma, s.heartbeat_fields, s.heartbeat_is_end,
          s.truth_from_body)

json_values = st.recursive(
    st.none() | st.booleans() | st.integers() | st.floats(allow_nan=False) | st.text(max_size=8),
    lambda kids: st.lists(kids, max_size=4) | st.dictionaries(st.text(max_size=8), kids,
                                                               max_size=4),
    max_leaves=20)

_VALID = {
    s.TOPIC_MAP: _frames(s.TOPIC_MAP, s.room_map_body(_turned_room())),
    s.TOPIC_POSES: _frames(s.TOPIC_POSES, s.poses_body(_turned_room().poses, {1: 2.0})),
    s.TOPIC_ECHOES: _frames(s.TOPIC_ECHOES, *s.echoes_message_parts(s.EchoFrame(
        1, 0, 1.0, (SectorEchoes(1, 0, 0, (Echo(0, 1e-8, 1e-10, 20.0, 1e-3),), -120.0),),
        NodePose(1, 0.0, 0.0)))),
}


def _decode_all(frames) -> None:
    try:
        msg = s.decode(frames)
    except StreamError:
        return
    for fn in _TYPED:
        try:
            fn(msg.body) if fn is s.truth_from_body else fn(msg)
        except StreamError:
            pass


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(st.binary(max_size=64), max_size=5))
def test_random_frames_never_raise_anything_but_stream_error(frames):
    _decode_all(frames)


@settings(max_examples=400, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(topic=st.sampled_from(list(_VALID)), field=st.sampled_from(
    ["schema", "major", "minor", "topic", "publisher", "seq", "key", "t_mono_s", "t_wall_s",
     "frames", "body"]), value=json_values, drop_frame=st.booleans())
def test_any_header_field_replaced_by_any_json_never_crashes(topic, field, value, drop_frame):
    frames = _with_header(_VALID[topic], **{field: value})
    if drop_frame and len(frames) > 2:
        frames = frames[:-1]
    _decode_all(frames)


@settings(max_examples=400, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(topic=st.sampled_from(list(_VALID)), path=st.lists(st.text(max_size=12), min_size=1,
                                                           max_size=3), value=json_values)
def test_any_body_value_replaced_by_any_json_never_crashes(topic, path, value):
    h = _header(_VALID[topic])
    node = h["body"]
    for p in path[:-1]:
        nxt = node.get(p) if isinstance(node, dict) else None
        if not isinstance(nxt, dict):
            break
        node = nxt
    node[path[-1]] = value
    for name in list(h["body"])[:2]:  # also hit real fields, not only new keys
        h["body"][name] = value
    _decode_all([_VALID[topic][0], json.dumps(h).encode(), *_VALID[topic][2:]])


@settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(dtype=st.sampled_from(sorted(s.ALLOWED_DTYPES) + ["|O", "<V8", ">f8", "float64", "<U4"]),
       shape=st.lists(st.integers(-3, 2**40), max_size=6), data=st.binary(max_size=64))
def test_any_frame_description_never_crashes(dtype, shape, data):
    h = {"schema": s.SCHEMA_NAME, "major": 1, "minor": 0, "topic": "cirs", "key": "",
         "publisher": PUB, "seq": 1, "t_mono_s": 0.0, "t_wall_s": 0.0, "body": {},
         "frames": [{"name": "taps", "dtype": dtype, "shape": shape}]}
    _decode_all([b"cirs", json.dumps(h).encode(), data])
