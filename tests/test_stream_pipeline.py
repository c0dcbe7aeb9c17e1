"""The live pipeline as the user runs it: ``sectormap agent`` x 2 and ``sectormap fusion``
as separate processes on ephemeral 127.0.0.1 ports, read by a client, ``listen`` and
``view``."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from sectormap.estimator.types import NodePose
from sectormap.firmware_iface.base import SPEED_OF_LIGHT_M_S, RadioConfig
from sectormap.tools.bench.stream import _read_ready, _stop
from sectormap.tools.session.estimators import LatestSweepEstimator
from sectormap.tools.session.sources import SYNTHETIC_POSES, SYNTHETIC_WALLS_M
from sectormap.tools.stream import schema as s
from sectormap.tools.stream.net import StreamClient

pytestmark = pytest.mark.usefixtures("time_bound")
TIME_BOUND_S = 120  # hang guard only: every wait below is for a message or a process
EPHEMERAL = "tcp://127.0.0.1:*"
START_TIMEOUT_S = 120.0  # bench helper's bound on a `ready` line (a hang guard)
SYNC_TIMEOUT_S = 60.0  # StreamClient's own bound on a snapshot or a reply (a hang guard)
RADIO = RadioConfig()  # the agents' and the fusion's radio: 100 MHz, 100 Msps
# What is checked, and why these tolerances:
# * A map needs none. The fusion runs the paper's method (--estimator paper), which is
#   deterministic, and republishes the sweeps a map used, so the test re-makes each map
#   from them and compares to the bit. A tolerance against the true room would be the
#   estimator's own accuracy — e.g. its "+1/BW" reading puts half of its radar readings
#   one 1.5 m range bin (c/2B at 100 MHz) beyond the wall — which the estimator's tests
#   derive; it is not what a pipeline test can pin down.
# * The echoes are the room's: the synthetic detector's range error is Gaussian with the
#   5 cm (SYNTHETIC_RANGE_SIGMA_M) it reports as each echo's sigma, so the wall's echo lies
#   within 5 sigma of the geometry (two-sided tail 6e-7 per echo).
ECHO_SIGMAS = 5.0
# * A band-limited echo is a sinc of the bandwidth B, main lobe |tau - rtt| < 1/B (10 ns,
#   one range bin). The CIR's taps are 1/fs = 10 ns apart, so one lies within 5 ns of the
#   wall echo and carries >= sinc(1/2) = 2/pi of its amplitude; the sector's other echoes
#   (8 dB and more weaker) cannot lift a tap outside the lobe above that, so the strongest
#   tap lies within 1/B of the wall echo's own round-trip time (no range noise to add:
#   the CIR is made from that very echo).
MAIN_LOBE_S = 1.0 / RADIO.bandwidth_hz


def _cli(*argv: str) -> list[str]:
    return [sys.executable, "-m", "sectormap.tools.cli", *argv]


def _next_map(client: StreamClient):
    """The next map (snapshot or update), however long it takes."""
    while True:
        ev = client.recv(1.0)
        if ev is not None and ev.kind in ("update", "snapshot") and ev.topic == s.TOPIC_MAP:
            return ev.message


@pytest.fixture(scope="module")
def pipeline():
    procs = []
    try:
        for node in (1, 2):
            procs.append(subprocess.Popen(
                _cli("agent", "--node", str(node), "--sweep-rate-hz", "20", "--seed", str(node),
                     "--pub", EPHEMERAL, "--snapshot", EPHEMERAL, "--heartbeat-s", "0.2",
                     "--duration", "300"),
                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True))
        agents = [_read_ready(p, f"agent {i + 1}", START_TIMEOUT_S)
                  for i, p in enumerate(procs)]
        argv = ["fusion", "--pub", EPHEMERAL, "--snapshot", EPHEMERAL, "--estimator", "paper",
                "--heartbeat-s", "0.2", "--duration", "300"]
        for a in agents:
            argv += ["--agent", f"{a['pub']},{a['snapshot']}"]
        procs.append(subprocess.Popen(_cli(*argv), stdout=subprocess.PIPE,
                                      stderr=subprocess.PIPE, text=True))
        fusion = _read_ready(procs[-1], "fusion", START_TIMEOUT_S)
        with StreamClient(fusion["pub"], fusion["snapshot"], topics=(s.TOPIC_MAP,)) as c:
            c.sync(SYNC_TIMEOUT_S)
            _next_map(c)  # a map exists: every test's snapshot holds one
        yield agents, fusion
    finally:
        _stop(procs)


def _orthogonal_distances_m(pose: NodePose) -> dict[int, float]:
    """True distance from a node (heading 0) to the wall each orthogonal sector faces."""
    x0, x1, y0, y1 = SYNTHETIC_WALLS_M
    return {0: x1 - pose.x_m, 2: y1 - pose.y_m, 4: pose.x_m - x0, 6: pose.y_m - y0}


def _strongest(frame: s.EchoFrame, sector: int):
    se = next(se for se in frame.sectors if se.sector == sector)
    return max(se.echoes, key=lambda e: abs(e.amplitude))


def test_fusion_publishes_the_paper_methods_map_of_the_echoes_it_forwards(pipeline):
    """Each map is exactly what the paper's method makes of the sweeps it names, and those
    sweeps (forwarded by the fusion after the map) are echoes of the synthetic room."""
    _, fusion = pipeline
    maps, frames = [], {}  # frames by (node, sweep): the snapshot's and the forwarded ones
    with StreamClient(fusion["pub"], fusion["snapshot"],
                      topics=(s.TOPIC_MAP, s.TOPIC_ECHOES)) as c:
        c.sync(SYNC_TIMEOUT_S)

        def complete() -> list:
            return [m for m in maps if all(tuple(k) in frames for k in m.body["sweeps"])]
        while len(complete()) < 10:
            ev = c.recv(1.0)
            if ev is None or ev.kind not in ("update", "snapshot"):
                continue
            if ev.topic == s.TOPIC_MAP:
                maps.append(ev.message)
            elif ev.topic == s.TOPIC_ECHOES:
                f = s.echo_frame_from_message(ev.message)
                frames[(f.node_id, f.sweep_id)] = f
        assert c.counters["missing"] == 0  # a few hundred messages: below any high-water mark
    used = complete()
    assert [m.seq for m in used] == sorted({m.seq for m in used})
    for m in used:
        room = s.room_map_from_message(m)
        truth_walls, truth_poses = s.truth_from_body(m.body)
        assert truth_walls == SYNTHETIC_WALLS_M and truth_poses == SYNTHETIC_POSES
        assert {n for n, _ in room.sweeps} == {1, 2}
        sweeps = [frames[k] for k in sorted(room.sweeps)]
        # the map names the sweep that made it, and comes after it left its agent
        assert m.body["source_wall_s"] in {f.sweep_end_wall_s for f in sweeps}
        assert m.body["source_wall_s"] <= m.body["source_published_wall_s"] <= m.t_wall_s
        # the estimator the fusion runs (--estimator paper), on those sweeps: the same map,
        # to the last bit (JSON carries every float exactly); no tolerance needed
        est = LatestSweepEstimator("paper", radio=RADIO)
        again = [est.update(f.node_id, f.sectors, f.pose, f.sweep_end_wall_s) for f in sweeps]
        assert again[-1] is not None
        np.testing.assert_array_equal(room.walls_m, again[-1].walls_m)
        np.testing.assert_array_equal(room.sigma_m, again[-1].sigma_m)
        # the echoes are the room's: each orthogonal sector's strongest echo is its wall,
        # within 5 of the echo's own sigma (the synthetic detector's 5 cm range noise)
        for f in sweeps:
            assert f.pose == SYNTHETIC_POSES[f.node_id - 1]
            for sector, d_m in _orthogonal_distances_m(f.pose).items():
                e = _strongest(f, sector)
                sigma_m = e.sigma_s * SPEED_OF_LIGHT_M_S / 2
                assert abs(e.range_m - d_m) <= ECHO_SIGMAS * sigma_m, (f.node_id, sector, e)


def test_agent_sends_cirs_only_for_the_sweeps_asked_for(pipeline):
    agents, _ = pipeline
    a = agents[0]
    cirs, frames = [], {}
    with StreamClient(a["pub"], a["snapshot"], topics=(s.TOPIC_CIRS, s.TOPIC_ECHOES)) as c:
        c.sync(SYNC_TIMEOUT_S)
        reply = c.request("CIRS?", {"sweeps": 3}, timeout_s=SYNC_TIMEOUT_S)
        assert reply["sweeps"] == 3 and reply["node_id"] == 1
        # An agent publishes a sweep's CIRs right after its echoes, on one ordered socket:
        # once the echoes of three sweeps after the third CIR arrived, a fourth CIR (for
        # one of them) would have arrived before them.
        while len(cirs) < 3 or max(frames) < cirs[-1].sweep_id + 3:
            ev = c.recv(1.0)
            if ev is None or ev.kind != "update":
                continue
            if ev.topic == s.TOPIC_CIRS:
                cirs.append(s.cir_from_message(ev.message))
            else:
                f = s.echo_frame_from_message(ev.message)
                frames[f.sweep_id] = f
        with pytest.raises(s.StreamError, match="1..1000"):
            c.request("CIRS?", {"sweeps": 0}, timeout_s=SYNC_TIMEOUT_S)
        assert c.counters["missing"] == 0
    assert len(cirs) == 3
    first = cirs[0].sweep_id
    assert [x.sweep_id for x in cirs] == [first, first + 1, first + 2]  # the next three
    assert all(x.taps.shape == (8, RADIO.sequence_length) and x.node_id == 1 for x in cirs)
    for cir in cirs:
        # node 1 faces the right wall (x = 5.0 m) with sector 0: its strongest echo is that
        # wall, within 5 sigma of 5.0 m; the CIR peaks inside that echo's sinc main lobe
        wall = _strongest(frames[cir.sweep_id], 0)
        assert abs(wall.range_m - 5.0) <= ECHO_SIGMAS * wall.sigma_s * SPEED_OF_LIGHT_M_S / 2
        peak_s = cir.delay_s[np.abs(cir.taps[0]).argmax()]
        assert abs(peak_s - wall.rtt_s) < MAIN_LOBE_S, (peak_s, wall.rtt_s)


def test_listen_json_prints_parseable_map_records(pipeline, capsys):
    from sectormap.tools.cli import main
    _, fusion = pipeline
    assert main(["listen", "--endpoint", fusion["pub"], "--snapshot", fusion["snapshot"],
                 "--topics", "map", "--json", "--count", "3"]) == 0
    records = [json.loads(line) for line in capsys.readouterr().out.splitlines()]
    assert [r["event"] for r in records] == ["snapshot", "update", "update"]
    assert all(r["topic"] == "map" and len(r["body"]["walls_m"]) == 4 for r in records)
    assert records[1]["seq"] < records[2]["seq"]
    assert records[2]["latency_ms"] > 0.0  # decoded after the sweep it shows ended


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
    from sectormap.tools.stream.view import gif_frame_count
    _, fusion = pipeline
    gif = tmp_path / "map.gif"
    duration_s, interval_s = 1.0, 0.25
    assert main(["view", "--endpoint", fusion["pub"], "--snapshot", fusion["snapshot"],
                 "--save", str(gif), "--duration", str(duration_s),
                 "--frame-interval", str(interval_s)]) == 0  # returns: --duration ends it
    # frames at 0, 0.25, 0.5, 0.75 and 1.0 s, however slowly this host draws them; each is
    # labelled with its time, so no two are alike (a GIF writer merges identical ones)
    assert gif_frame_count(duration_s, interval_s) == 5
    with Image.open(gif) as im:
        assert im.format == "GIF"
        assert im.n_frames == 5
        durations = []
        for i in range(im.n_frames):
            im.seek(i)
            durations.append(im.info["duration"])
    assert durations == [250] * 5  # it plays at the stream's pace


def test_gif_frame_count_is_one_per_whole_interval_plus_the_first():
    from sectormap.firmware_iface.base import ConfigError
    from sectormap.tools.stream.view import gif_frame_count
    assert gif_frame_count(1.0, 0.25) == 5
    assert gif_frame_count(0.3, 0.1) == 4  # 0.3 / 0.1 is 2.9999999999999996 in floats
    assert gif_frame_count(0.99, 0.25) == 4
    assert gif_frame_count(0.0, 0.5) == 1
    with pytest.raises(ConfigError, match="frame-interval"):
        gif_frame_count(1.0, 0.0)
    with pytest.raises(ConfigError, match="duration"):
        gif_frame_count(-1.0, 0.5)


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
        while not kept or kept[-1][0] != b"heartbeat":  # step 2: wait for a heartbeat
            kept.append(sub.recv_multipart())
        dealer = ctx.socket(zmq.DEALER)
        dealer.connect(fusion["snapshot"])
        dealer.send_multipart([b"SNAPSHOT?", b"map"])
        snap = []
        while True:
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
