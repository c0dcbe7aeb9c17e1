"""Sessions with node 1's heading unknown: the session file's and the command line's
``pose = [0, 0, "unknown"]`` / ``pose=0,0,unknown``, ``survey --sim --headings``, the
driver layer's turned simulated nodes, agents and fusion, recording and replay.

Through the real command (``main``) and, for the stream, agents and fusion, as separate
processes; every wait is for a line, a message or a process (the time bound is a hang
guard).
"""

from __future__ import annotations

import json
import math
import subprocess
import sys

import pytest
from processes import start_pair_and_fusion, stop_all, survey_stream

from sectormap.estimator.evaluate import pair_headings
from sectormap.estimator.types import NodePose
from sectormap.firmware_iface.base import ConfigError
from sectormap.firmware_iface.sim.channel import pair_simulators
from sectormap.firmware_iface.sim.scene import load_scene
from sectormap.tools.cli import main
from sectormap.tools.commands.survey import _parse_node_arg
from sectormap.tools.session import config as sc
from sectormap.tools.stream import schema as s
from sectormap.tools.stream.net import StreamClient

pytestmark = pytest.mark.usefixtures("compiled_detector", "time_bound")
TIME_BOUND_S = 240
SYNC_TIMEOUT_S = 60.0


# --- the session file and --node ----------------------------------------------------------
def test_session_file_pose_with_an_unknown_heading_round_trips(tmp_path):
    cfg = tmp_path / "s.toml"
    cfg.write_text('[[nodes]]\nid = 1\nradio = "usb:serial=A"\nswitch = "/dev/ttyUSB0"\n'
                   'pose = [0.0, 0.0, "unknown"]\n\n[[nodes]]\nid = 2\n'
                   'radio = "usb:serial=B"\nswitch = "/dev/ttyUSB1"\npose = [1.5, -3.0]\n')
    c = sc.load(cfg)
    assert c.nodes[0].pose == (0.0, 0.0, None)
    assert c.nodes[1].pose == (1.5, -3.0, 0.0)  # [x, y]: heading 0, as it always was
    d = c.to_dict()
    assert d["nodes"][0]["pose"] == [0.0, 0.0, "unknown"]
    assert sc.from_dict(json.loads(json.dumps(d))) == c  # a recording's copy reads back


@pytest.mark.parametrize(("pose", "needle"), [
    ('[1.0, 2.0, "unknown"]', "only node 1's heading may be unknown"),
    ('[1.0, 2.0, "north"]', "[x_m, y_m, 'unknown']"),
])
def test_session_file_refuses_node_2s_heading_unknown_naming_the_field(tmp_path, pose,
                                                                        needle):
    cfg = tmp_path / "s.toml"
    cfg.write_text(f'[[nodes]]\nid = 2\nradio = "usb:"\nswitch = "/dev/ttyUSB0"\n'
                   f'pose = {pose}\n')
    with pytest.raises(ConfigError, match=needle) as info:
        sc.load(cfg)
    assert info.value.key == "nodes[0].pose"


def test_node_option_takes_node_1s_heading_as_unknown():
    d = _parse_node_arg("1 radio=usb:serial=A,switch=/dev/ttyUSB0,pose=0,0,unknown")
    assert d["pose"] == [0.0, 0.0, "unknown"]
    assert _parse_node_arg("1 radio=usb:,switch=/dev/ttyUSB0,pose=0,0")["pose"] == [0.0, 0.0]
    with pytest.raises(ConfigError, match="'unknown' for node 1"):
        _parse_node_arg("1 radio=usb:,switch=/dev/ttyUSB0,pose=0,0,north")


def test_survey_refuses_node_2s_unknown_heading_before_opening_anything(capsys):
    assert main(["survey", "--node", "1", "radio=usb:serial=A,switch=/dev/null,"
                 "pose=0,0,unknown", "--node", "2", "radio=usb:serial=B,switch=/dev/null,"
                 "pose=1,2,unknown", "--sweeps", "1"]) == 1
    err = capsys.readouterr().err
    assert "nodes[1].pose (node 2)" in err and "only node 1's heading may be unknown" in err


@pytest.mark.parametrize(("argv", "needle"), [
    (["--sim", "--headings", "sideways"], "--headings must be 'random' or a heading"),
    (["--sim", "--headings", "30", "--method", "paper"], "needs the robust estimator"),
    (["--node", "1", "radio=usb:serial=A,switch=/dev/null,pose=0,0", "--headings", "30"],
     "turns the simulated nodes"),
])
def test_survey_refuses_heading_requests_it_cannot_serve(capsys, argv, needle):
    assert main(["survey", *argv, "--sweeps", "1", "--no-stream"]) == 1
    assert needle in capsys.readouterr().err


# --- survey --sim --headings ---------------------------------------------------------------
def _survey_json(capsys, *argv: str) -> dict:
    assert main(["survey", *argv, "--no-stream", "--json"]) == 0
    return json.loads(capsys.readouterr().out)


def test_simulated_survey_with_turned_nodes_finds_the_rooms_orientation(capsys):
    out = _survey_json(capsys, "--sim", "paper-room", "--headings", "37", "--sweeps", "4")
    m = out["map"]
    assert out["truth"]["headings_deg"] == [37.0, 37.0]
    node1 = next(p for p in m["poses"] if p["node_id"] == 1)
    assert -90.0 < node1["heading_deg"] <= 0.0
    assert m["room_axis_deg"] == pytest.approx((-node1["heading_deg"]) % 90.0)
    sigma = m["heading_sigma_deg"]["1"]
    assert set(m["heading_sigma_deg"]) == {"1", "2"} and 0.0 < sigma < 10.0
    err = out["error"]
    assert abs(err["heading_error_deg"]) < 3.0 * sigma
    # the truth is compared as the map names its walls (turned by whole quarter turns):
    # every wall within 3 of its σ, and each of the room's two dimensions within 3 σ of
    # its two walls (4 sweeps a node; measured: 0.1-0.3 m off, 0.3-1.5 σ; a wall that one
    # node alone sees has σ ~0.9 m)
    tw = out["truth"]["map_walls_m"]
    assert sorted([tw[1] - tw[0], tw[3] - tw[2]]) == pytest.approx(
        sorted(out["truth"]["room_size_m"]), abs=1e-9)
    names = ("x_left", "x_right", "y_bottom", "y_top")
    sig = m["sigma_m"]
    for name, sw in zip(names, sig, strict=True):
        assert abs(err["wall_error_m"][name]) <= 3.0 * sw, (name, err["wall_error_m"], sig)
    for a, b in ((0, 1), (2, 3)):
        dim_err = err["wall_error_m"][names[b]] - err["wall_error_m"][names[a]]
        assert abs(dim_err) <= 3.0 * math.hypot(sig[a], sig[b])
    assert out["summary"]["estimator_counters"]["heading_searches"] >= 1


def test_random_headings_are_seeded_as_evaluate_seeds_them(capsys):
    out = _survey_json(capsys, "--sim", "--headings", "random", "--seed", "3", "--pair", "1",
                       "--sweeps", "1")
    assert out["truth"]["headings_deg"] == list(pair_headings("random", 3 + 1))
    assert out["map"]["room_axis_deg"] is not None


def test_a_turned_survey_recording_replays_bit_for_bit(tmp_path, capsys):
    rec = tmp_path / "rec"
    out = _survey_json(capsys, "--sim", "--headings", "200", "--sweeps", "3", "--record",
                       str(rec))
    assert out["map"]["room_axis_deg"] is not None
    assert main(["replay", str(rec), "--json"]) == 0
    r = json.loads(capsys.readouterr().out)
    assert r["identical"] == r["compared"] == r["recorded_entries"] == 6


# --- real nodes (simulated devices turned in the driver layer) addressed by --node ---------
def test_real_node_survey_with_node_1s_heading_unknown(capsys):
    h1, h2 = 37.0, 200.0
    common = "sim:scenario=paper-room,pair=0,seed=0,headings=37.0/200.0"
    # node 2's pose relative to node 1 (paper-room pair 0 turned to these headings)
    t = pair_simulators(load_scene("paper-room"), pair=0, headings_deg=(h1, h2))[0].truth
    (_, x1, y1, _), (_, x2, y2, _) = t.poses
    c, s_ = math.cos(math.radians(-h1)), math.sin(math.radians(-h1))
    rel = (c * (x2 - x1) - s_ * (y2 - y1), s_ * (x2 - x1) + c * (y2 - y1), h2 - h1)
    out = _survey_json(
        capsys, "--node", "1", f"radio={common},node=1,serial=HEAD1,switch=sp8tsim://HEAD1,"
        "pose=0,0,unknown", "--node", "2", f"radio={common},node=2,serial=HEAD2,"
        f"switch=sp8tsim://HEAD2,pose={rel[0]!r},{rel[1]!r},{rel[2]!r}", "--sweeps", "3",
        "--set", "calibration.run=true")
    m = out["map"]
    assert m["room_axis_deg"] is not None and set(m["heading_sigma_deg"]) == {"1", "2"}
    node1 = next(p for p in m["poses"] if p["node_id"] == 1)
    # 37° in the room: node 1's heading in the walls' frame is -53° modulo 90°
    sigma = m["heading_sigma_deg"]["1"]
    err = (node1["heading_deg"] - (h1 - 90.0) + 45.0) % 90.0 - 45.0
    assert abs(err) < 3.0 * sigma + 1.0


# --- the map stream of a turned survey, agents and fusion ----------------------------------
def _messages(c: StreamClient, want: set[str]) -> dict[str, s.Message]:
    """The first message of every topic in ``want`` (a map once it has found the headings
    of both nodes: the first maps can be node 1's alone, until node 2's sweeps arrive)."""
    got: dict[str, s.Message] = {}
    while not want <= set(got):
        ev = c.recv(1.0)
        if ev is None or ev.kind not in ("update", "snapshot") or ev.topic in got:
            continue
        if ev.topic == s.TOPIC_MAP and (ev.message.body.get("room_axis_deg") is None or
                                        len(ev.message.body.get("poses", [])) < 2):
            continue  # no map yet, or node 1's alone
        got[ev.topic] = ev.message
    return got


def test_turned_survey_streams_found_headings_and_node_1s_unknown_pose():
    proc, pub, snapshot = survey_stream("--headings", "37")
    try:
        with StreamClient(pub, snapshot) as c:
            c.sync(SYNC_TIMEOUT_S)
            got = _messages(c, {s.TOPIC_MAP, s.TOPIC_POSES, s.TOPIC_ECHOES})
    finally:
        proc.send_signal(2)
        proc.communicate()
    assert proc.returncode == 0
    room = s.room_map_from_message(got[s.TOPIC_MAP])
    assert room.room_axis_deg is not None and set(room.heading_sigma_deg) == {1, 2}
    # the poses topic: the found headings and their σ (node 1's at least: the first map
    # may have been node 1's alone)
    poses = {p.node_id: p for p in s.poses_from_message(got[s.TOPIC_POSES])}
    assert 1 in s.poses_heading_sigma(got[s.TOPIC_POSES]) and -90 < poses[1].heading_deg <= 0
    frame = s.echo_frame_from_message(got[s.TOPIC_ECHOES])
    if frame.node_id == 1:
        assert frame.pose == NodePose(1, 0.0, 0.0, None)
    else:
        assert frame.pose is not None and frame.pose.heading_deg == pytest.approx(0.0)
    # the truth stays in the room's axes, node 1 at its true heading
    truth = s.truth_from_body(got[s.TOPIC_MAP].body)
    assert truth is not None and truth[1][0].heading_deg == 37.0


def test_agents_of_a_turned_pair_and_the_fusion_find_the_heading():
    procs: list = []
    try:
        fusion = start_pair_and_fusion(("--source", "sim", "--headings", "37,200",
                                        "--sweep-rate-hz", "10"), procs)
        with StreamClient(fusion["pub"], fusion["snapshot"]) as c:
            c.sync(SYNC_TIMEOUT_S)
            got = _messages(c, {s.TOPIC_MAP, s.TOPIC_POSES})
    finally:
        codes = stop_all(procs)
    assert codes == [0, 0, 0]
    room = s.room_map_from_message(got[s.TOPIC_MAP])
    assert room.room_axis_deg is not None and set(room.heading_sigma_deg) == {1, 2}
    node1 = next(p for p in room.poses if p.node_id == 1)
    err = (node1.heading_deg - (37.0 - 90.0) + 45.0) % 90.0 - 45.0
    assert abs(err) < 3.0 * room.heading_sigma_deg[1] + 1.0
    assert s.poses_heading_sigma(got[s.TOPIC_POSES])  # the poses topic carries σ too


@pytest.mark.parametrize(("argv", "message"), [
    (["--node", "2", "--source", "node", "--radio", "usb:serial=X", "--switch", "/dev/null",
      "--pose", "1,2,unknown"], "only node 1's heading may be unknown"),
    (["--node", "1", "--source", "synthetic", "--headings", "30"],
     "--headings turns the simulated pair"),
    (["--node", "1", "--source", "sim", "--headings", "north"], "--headings must be DEG"),
])
def test_agent_refuses_heading_options_it_cannot_serve(argv, message):
    run = subprocess.run([sys.executable, "-m", "sectormap.tools.cli", "agent", *argv],
                         capture_output=True, text=True, timeout=60)
    assert run.returncode == 1
    assert message in run.stderr and "Traceback" not in run.stderr


def test_a_turned_sim_source_gives_its_pose_in_node_1s_frame_unless_headings_are_known(
        sim_bench):
    from sectormap.tools.session.sources import open_source
    kw = dict(scenario="paper-room", pair=0, seed=0, headings_deg=(37.0, 200.0))
    with open_source("sim", 1, **kw) as one, open_source("sim", 2, **kw) as two:
        assert one.pose == NodePose(1, 0.0, 0.0, None)
        truth = {q.node_id: q for q in one.truth.poses}
        assert truth[1].heading_deg == 37.0 and truth[2].heading_deg == 200.0
        assert two.pose.heading_deg == pytest.approx(163.0)
        assert math.hypot(two.pose.x_m, two.pose.y_m) == pytest.approx(
            math.hypot(truth[2].x_m, truth[2].y_m))
        # the driver layer's node is turned too: its args say so
        assert "headings=37.0/200.0" in one.node.transceiver.args
    with open_source("sim", 2, **kw, known_headings=True) as known:
        assert known.pose == truth[2]


def test_bench_stream_unknown_heading_needs_the_simulated_source(capsys):
    assert main(["bench", "stream", "--source", "synthetic", "--unknown-heading",
                 "--json"]) == 1
    assert "--unknown-heading turns the simulated nodes" in capsys.readouterr().err
