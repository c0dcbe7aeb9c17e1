"""``sectormap foxglove`` serves a live map stream over the Foxglove WebSocket protocol.

A simulated survey publishes in one process, ``sectormap foxglove`` bridges it in another,
and this test is a Foxglove client (subprotocol ``foxglove.sdk.v1``, the
``websockets`` package): it subscribes to every channel and decodes the JSON and protobuf
messages. Completeness is by events: the survey is stopped after two maps reached the
client, and the test reads until the bridge reports the stream's end on ``/status``."""

from __future__ import annotations

import asyncio
import base64
import json
import signal
import struct

import numpy as np
import pytest

pytest.importorskip("foxglove")
websockets = pytest.importorskip("websockets")
from mcap.records import Schema  # noqa: E402
from mcap_protobuf.decoder import DecoderFactory  # noqa: E402

from sectormap.tools.foxglove import messages as fm  # noqa: E402
from sectormap.tools.stream import schema as s  # noqa: E402
from sectormap.tools.stream.net import StreamClient  # noqa: E402
from tests.processes import start, stop_all  # noqa: E402
from tests.test_stream_survey import _survey as stream_survey  # noqa: E402

pytestmark = pytest.mark.usefixtures("compiled_detector", "time_bound")
TIME_BOUND_S = 240
EPHEMERAL = "tcp://127.0.0.1:*"
# foxglove-sdk 0.30's server speaks the Foxglove WebSocket protocol under its current name
# foxglove.sdk.v1 (formerly foxglove.websocket.v1, which it no longer accepts)
SUBPROTOCOLS = ("foxglove.sdk.v1", "foxglove.websocket.v1")
MESSAGE_DATA = 0x01  # binary opcode: subscription id u32, receive time u64, payload


def _decoder(channel: dict):
    if channel["encoding"] == "json":
        return lambda data: json.loads(data)
    assert channel["encoding"] == "protobuf" and channel["schemaEncoding"] == "protobuf"
    schema = Schema(id=channel["id"], name=channel["schemaName"], encoding="protobuf",
                    data=base64.b64decode(channel["schema"]))
    return DecoderFactory().decoder_for("protobuf", schema)


async def _client(url: str, done, *, until_closed: bool = False) -> dict[str, list]:
    """Subscribe to every advertised channel and decode what arrives, by topic, until
    ``done(topic, value, got)`` (run in a thread: it may wait on processes) is true, or with
    ``until_closed`` also until the server closes the connection."""
    got: dict[str, list] = {}
    loop = asyncio.get_running_loop()
    async with websockets.connect(url, subprotocols=list(SUBPROTOCOLS), max_size=None) as ws:
        assert ws.subprotocol in SUBPROTOCOLS
        subs: dict[int, tuple[str, object]] = {}
        try:
            while True:
                frame = await ws.recv()
                if isinstance(frame, str):
                    op = json.loads(frame)
                    if op["op"] == "advertise":
                        new = []
                        for ch in op["channels"]:
                            sub_id = len(subs) + 1
                            subs[sub_id] = (ch["topic"], _decoder(ch))
                            new.append({"id": sub_id, "channelId": ch["id"]})
                        await ws.send(json.dumps({"op": "subscribe", "subscriptions": new}))
                    continue
                assert frame[0] == MESSAGE_DATA
                sub_id, _t_ns = struct.unpack_from("<IQ", frame, 1)
                topic, decode = subs[sub_id]
                value = decode(frame[13:])
                got.setdefault(topic, []).append(value)
                if await loop.run_in_executor(None, done, topic, value, got):
                    return got
        except websockets.ConnectionClosed:
            if not until_closed:
                raise
            return got


def test_a_foxglove_client_sees_the_surveys_map_live():
    survey, pub, snapshot = stream_survey("--pub", EPHEMERAL, "--snapshot", EPHEMERAL,
                                          "--heartbeat-s", "0.5")
    procs = [survey]
    own = StreamClient(pub, snapshot, topics=[s.TOPIC_MAP, s.TOPIC_POSES])
    try:
        own.sync(60.0)
        bridge, ready = start("foxglove", "--stream", f"{pub},{snapshot}", "--port", "0",
                              what="foxglove")
        procs.append(bridge)
        assert ready["role"] == "foxglove" and ready["url"].startswith("ws://127.0.0.1:")
        stopped = []

        def done(topic: str, value: object, got: dict) -> bool:
            if not stopped and len(got.get(fm.TOPIC_MAP, [])) >= 2:
                survey.send_signal(signal.SIGINT)  # it ends its stream: end-of-stream heartbeat
                stopped.append(True)
            return bool(stopped) and topic == fm.TOPIC_STATUS and value["ended"]
        got = asyncio.run(asyncio.wait_for(_client(ready["url"], done), 200))
        events = []
        while not own.ended:
            ev = own.recv(1.0)
            events += [ev, *own.events()] if ev is not None else []
        maps = {ev.message.seq: ev.message for ev in events
                if ev.message is not None and ev.topic == s.TOPIC_MAP}
        survey.wait(60)  # it finalises after its stream ended; a hang guard only
    finally:
        own.close()
        codes = stop_all(procs)
    assert codes[0] == 0 and codes[1] == 0, codes
    assert len(got[fm.TOPIC_MAP]) >= 2
    for m in got[fm.TOPIC_MAP]:
        published = s.room_map_from_message(maps[m["seq"]])
        assert m["walls_m"] == list(published.walls_m)  # metres, exactly
        assert m["sigma_m"] == list(published.sigma_m)
        truth = s.truth_from_body(maps[m["seq"]].body)
        assert m["truth_walls_m"] == list(truth[0])
    scenes = got[fm.TOPIC_ROOM]
    assert len(scenes) == len(got[fm.TOPIC_MAP])
    last = s.room_map_from_message(maps[got[fm.TOPIC_MAP][-1]["seq"]])
    room = next(e for e in scenes[-1].entities if e.id == "room")
    xs = sorted({p.x for p in room.lines[0].points})
    ys = sorted({p.y for p in room.lines[0].points})
    assert (xs[0], xs[1], ys[0], ys[1]) == last.walls_m
    assert {e.id for e in scenes[-1].entities} == {"room", "truth", "nodes"}
    tf = got[fm.TOPIC_TF][-1]
    assert {t.child_frame_id: (t.translation.x, t.translation.y) for t in tf.transforms} == {
        f"node{p.node_id}": (p.x_m, p.y_m) for p in last.poses}
    assert got[fm.TOPIC_POSES][-1].frame_id == fm.ROOM_FRAME
    assert got[fm.TOPIC_ECHOES] and got[fm.TOPIC_RAYS]
    rays = got[fm.TOPIC_RAYS][-1].entities[0]
    assert rays.id.startswith("rays/node") and len(rays.lines[0].colors) == len(
        rays.lines[0].points) > 0
    assert got[fm.TOPIC_STATUS][-1]["ended"] is True


def test_an_agents_cirs_reach_foxglove_as_magnitudes_over_range():
    agent, ready = start("agent", "--node", "1", "--source", "sim", "--pub", EPHEMERAL,
                         "--snapshot", EPHEMERAL, what="agent")
    procs = [agent]
    own = StreamClient(ready["pub"], ready["snapshot"], topics=[s.TOPIC_CIRS])
    try:
        own.sync(60.0)
        bridge, bready = start("foxglove", "--stream", f"{ready['pub']},{ready['snapshot']}",
                               "--port", "0", "--cirs", "4", what="foxglove")
        procs.append(bridge)
        got = asyncio.run(asyncio.wait_for(_client(
            bready["url"], lambda topic, value, got: len(got.get(fm.TOPIC_CIR, [])) >= 2), 200))
        cirs = {}
        wanted = {c["sweep_id"] for c in got[fm.TOPIC_CIR]}
        while not wanted <= set(cirs):  # the same CIRs reach every subscriber of cirs
            ev = own.recv(1.0)
            if ev is not None and ev.message is not None and ev.topic == s.TOPIC_CIRS:
                c = s.cir_from_message(ev.message)
                cirs[c.sweep_id] = c
    finally:
        own.close()
        codes = stop_all(procs)
    assert codes == [0, 0]
    for m in got[fm.TOPIC_CIR]:
        c = cirs[m["sweep_id"]]
        assert m["node_id"] == 1 and [x["sector"] for x in m["sectors"]] == list(c.sectors)
        rng = c.delay_s * 299_792_458.0 / 2
        keep = (rng >= 0) & (rng <= fm.DEFAULT_CIR_MAX_RANGE_M)
        assert m["range_m"] == pytest.approx(rng[keep], abs=1e-4)
        for i, sec in enumerate(m["sectors"]):
            mag = 20 * np.log10(np.maximum(np.abs(c.taps[i][keep]), 1e-30))
            assert sec["magnitude_db"] == pytest.approx(mag, abs=1e-3)
    assert got[fm.TOPIC_ECHOES] and all(e["node_id"] == 1 for e in got[fm.TOPIC_ECHOES])
