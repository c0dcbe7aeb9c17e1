"""The live pipeline as the user runs it: ``sectormap agent`` x 2 and ``sectormap fusion``
as separate processes on ephemeral 127.0.0.1 ports, read by a client, ``listen`` and
``view``."""

from __future__ import annotations

import json
import subprocess
import sys
import time

import numpy as np
import pytest

from sectormap.tools.bench.stream import _read_ready, _stop
from sectormap.tools.session.sources import SYNTHETIC_POSES, SYNTHETIC_WALLS_M
from sectormap.tools.stream import schema as s
from sectormap.tools.stream.net import StreamClient

EPHEMERAL = "tcp://127.0.0.1:*"
START_TIMEOUT_S = 30.0
# The paper's method on 100 MHz echoes: its Figs. 5-6 put the node-to-wall error under
# 1.2 m at p95; the built-in synthetic room has 5 cm range noise, so every wall within that.
WALL_TOLERANCE_M = 1.2


def _cli(*argv: str) -> list[str]:
    return [sys.executable, "-m", "sectormap.tools.cli", *argv]


@pytest.fixture(scope="module")
def pipeline():
    procs = []
    try:
        for node in (1, 2):
            procs.append(subprocess.Popen(
                _cli("agent", "--node", str(node), "--sweep-rate-hz", "20", "--seed", str(node),
                     "--pub", EPHEMERAL, "--snapshot", EPHEMERAL, "--heartbeat-s", "0.2",
                     "--duration", "60"),
                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True))
        agents = [_read_ready(p, f"agent {i + 1}", START_TIMEOUT_S)
                  for i, p in enumerate(procs)]
        argv = ["fusion", "--pub", EPHEMERAL, "--snapshot", EPHEMERAL, "--estimator", "paper",
                "--heartbeat-s", "0.2", "--duration", "60"]
        for a in agents:
            argv += ["--agent", f"{a['pub']},{a['snapshot']}"]
        procs.append(subprocess.Popen(_cli(*argv), stdout=subprocess.PIPE,
                                      stderr=subprocess.PIPE, text=True))
        fusion = _read_ready(procs[-1], "fusion", START_TIMEOUT_S)
        yield agents, fusion
    finally:
        _stop(procs)


def _next_map(client: StreamClient, timeout_s: float = 5.0):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        ev = client.recv(0.5)
        if ev is not None and ev.kind in ("update", "snapshot") and ev.topic == s.TOPIC_MAP:
            return ev.message
    raise AssertionError(f"no map within {timeout_s} s")


def test_fusion_publishes_maps_of_the_simulated_room_within_the_papers_error(pipeline):
    _, fusion = pipeline
    with StreamClient(fusion["pub"], fusion["snapshot"]) as c:
        c.sync(10.0)
        msgs = [_next_map(c) for _ in range(10)]
    seqs = [m.seq for m in msgs]
    assert seqs == sorted(set(seqs))
    for m in msgs:
        room = s.room_map_from_message(m)
        errors = np.subtract(room.walls_m, SYNTHETIC_WALLS_M)
        assert np.all(np.abs(errors) < WALL_TOLERANCE_M), errors
        truth_walls, truth_poses = s.truth_from_body(m.body)
        assert truth_walls == SYNTHETIC_WALLS_M and truth_poses == SYNTHETIC_POSES
        # the map comes after the sweep it used, and not much later on one machine
        assert 0.0 < m.t_wall_s - m.body["source_wall_s"] < 1.0
        assert {n for n, _ in room.sweeps} == {1, 2}


def test_agent_sends_cirs_only_for_the_sweeps_asked_for(pipeline):
    agents, _ = pipeline
    a = agents[0]
    with StreamClient(a["pub"], a["snapshot"], topics=(s.TOPIC_CIRS, s.TOPIC_ECHOES)) as c:
        c.sync(10.0)
        reply = c.request("CIRS?", {"sweeps": 3})
        assert reply["sweeps"] == 3 and reply["node_id"] == 1
        cirs, echo_sweeps = [], []
        deadline = time.monotonic() + 5.0
        while len(echo_sweeps) < 12 and time.monotonic() < deadline:
            ev = c.recv(0.5)
            if ev is None or ev.kind != "update":
                continue
            if ev.topic == s.TOPIC_CIRS:
                cirs.append(s.cir_from_message(ev.message))
            else:
                echo_sweeps.append(ev.message.body["sweep_id"])
        with pytest.raises(s.StreamError, match="1..1000"):
            c.request("CIRS?", {"sweeps": 0})
    assert len(cirs) == 3
    assert [x.sweep_id for x in cirs] == sorted({x.sweep_id for x in cirs})
    assert all(x.taps.shape == (8, 1024) and x.node_id == 1 for x in cirs)
    # node 1 is 5.0 m from the right wall (sector 0 faces +x): its echo at 2 x 5.0 m / c
    delay_s = cirs[0].delay_s
    sector0 = np.abs(cirs[0].taps[0])
    near_wall = np.abs(delay_s - 2 * 5.0 / 299_792_458.0) < 1.5e-8
    assert sector0[near_wall].max() > 10 * np.median(sector0)


def test_listen_json_prints_parseable_map_records(pipeline, capsys):
    from sectormap.tools.cli import main
    _, fusion = pipeline
    assert main(["listen", "--endpoint", fusion["pub"], "--snapshot", fusion["snapshot"],
                 "--topics", "map", "--json", "--count", "3"]) == 0
    records = [json.loads(line) for line in capsys.readouterr().out.splitlines()]
    assert [r["event"] for r in records] == ["snapshot", "update", "update"]
    assert all(r["topic"] == "map" and len(r["body"]["walls_m"]) == 4 for r in records)
    assert records[1]["seq"] < records[2]["seq"]
    assert 0.0 < records[2]["latency_ms"] < 1000.0


def test_view_save_writes_a_png_showing_the_room(pipeline, tmp_path, caplog):
    import matplotlib.image as mpimg

    from sectormap.tools.cli import main
    _, fusion = pipeline
    png = tmp_path / "map.png"
    assert main(["view", "--endpoint", fusion["pub"], "--snapshot", fusion["snapshot"],
                 "--save", str(png), "--duration", "0.5"]) == 0
    img = mpimg.imread(png)
    assert img.shape[0] > 400 and img.shape[1] > 400
    rgb = img[..., :3]
    # the estimate is drawn in matplotlib's C3 red (0.84, 0.15, 0.16)
    red = (np.abs(rgb[..., 0] - 0.84) < 0.08) & (rgb[..., 1] < 0.3) & (rgb[..., 2] < 0.3)
    assert red.sum() > 500
    assert "no map arrived" not in caplog.text


def test_view_save_gif_holds_one_frame_per_interval(pipeline, tmp_path):
    from PIL import Image

    from sectormap.tools.cli import main
    _, fusion = pipeline
    gif = tmp_path / "map.gif"
    assert main(["view", "--endpoint", fusion["pub"], "--snapshot", fusion["snapshot"],
                 "--save", str(gif), "--duration", "1.0", "--frame-interval", "0.25"]) == 0
    with Image.open(gif) as im:
        assert im.format == "GIF"
        # 1.0 s at 0.25 s a frame: 4 or 5 frames plus the final one
        assert 4 <= im.n_frames <= 6


def test_a_plain_zmq_client_following_docs_stream_md_gets_snapshot_and_updates(pipeline):
    """The documented protocol, spoken with bare pyzmq and json: no sectormap code."""
    import zmq
    _, fusion = pipeline
    ctx = zmq.Context()
    try:
        sub = ctx.socket(zmq.SUB)
        sub.connect(fusion["pub"])
        for topic in (b"map", b"heartbeat"):
            sub.setsockopt(zmq.SUBSCRIBE, topic)
        kept = []
        deadline = time.monotonic() + 10.0
        while not kept or kept[-1][0] != b"heartbeat":  # step 2: wait for a heartbeat
            assert time.monotonic() < deadline and sub.poll(1000)
            kept.append(sub.recv_multipart())
        dealer = ctx.socket(zmq.DEALER)
        dealer.connect(fusion["snapshot"])
        dealer.send_multipart([b"SNAPSHOT?", b"map"])
        snap = []
        while True:
            assert dealer.poll(5000), "no snapshot reply"
            reply = dealer.recv_multipart()
            if reply[0] == b"END":
                end = json.loads(reply[1])
                break
            assert reply[0] == b"SNAP"
            snap.append(reply[1:])
        assert [f[0] for f in snap] == [b"map"]
        head = json.loads(snap[0][1])
        assert head["schema"] == "sectormap.stream" and head["major"] == 1
        assert head["publisher"] == end["publisher"] == fusion["publisher"]
        assert head["seq"] == end["last_seq"]["map"]
        later = []
        while len(later) < 3:  # step 5: only newer maps apply
            assert time.monotonic() < deadline and sub.poll(1000)
            topic, raw, *frames = sub.recv_multipart()
            h = json.loads(raw)
            if topic == b"map" and h["seq"] > end["last_seq"]["map"]:
                later.append(h["seq"])
                assert len(h["body"]["walls_m"]) == 4 and frames == []
        assert later == [end["last_seq"]["map"] + i for i in (1, 2, 3)]  # no gap after it
    finally:
        ctx.destroy(linger=0)


def test_view_refuses_an_unknown_image_type(tmp_path, capsys):
    from sectormap.tools.cli import main
    assert main(["view", "--save", str(tmp_path / "map.jpg")]) == 1
    assert "map.jpg" in capsys.readouterr().err


def test_listen_lines_name_what_each_event_carries():
    from sectormap.tools.commands.listen import _event_line, event_record
    from sectormap.tools.stream.net import StreamEvent
    pub = "ab" * 16
    hb = s.decode(s.encode(s.TOPIC_HEARTBEAT, publisher=pub, seq=7, t_mono_s=1.0, t_wall_s=2.0,
                           body=s.heartbeat_body({"map": 41, "heartbeat": 7}, 1.0,
                                                 {"stream": {}, "fusion": {"maps": 41}})))
    line = _event_line(StreamEvent("heartbeat", hb))
    assert "#7" in line and "map=41" in line and "fusion: maps=41" in line
    gap = StreamEvent("gap", detail={"topic": "map", "first": 3, "last": 5, "count": 3})
    assert _event_line(gap) == "gap: topic=map, first=3, last=5, count=3"
    assert event_record(gap) == {"event": "gap", "topic": "map", "first": 3, "last": 5,
                                 "count": 3}
