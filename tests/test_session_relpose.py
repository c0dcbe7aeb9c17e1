"""Sessions with node 2's pose unknown relative to node 1 (issue 15, live): the session
file's ``pose = "unknown"``, ``--node 2 …,pose=unknown``, ``agent --pose unknown``,
``survey --sim --headings … --relative-pose unknown|guess``, the stream's minor 3 (a pose's
``x_m``/``y_m`` null, ``pose_sigma``), recording, replay and the MCAP export.

Through the real command (``main``) and, for the stream, a survey as a separate process;
every wait is for a line, a message or a process (the time bound is a hang guard).
"""

from __future__ import annotations

import contextlib
import io
import json
import math
import re
import subprocess
import sys

import pytest
from processes import start_pair_and_fusion, stop_all, survey_stream

from sectormap.estimator.evaluate import body_frame_poses, pose_guess_for
from sectormap.estimator.types import MapQuality, NodePose, RoomMap
from sectormap.firmware_iface.base import ConfigError
from sectormap.tools.cli import main
from sectormap.tools.commands.survey import _parse_node_arg
from sectormap.tools.session import config as sc
from sectormap.tools.stream import schema as s
from sectormap.tools.stream.errors import StreamError
from sectormap.tools.stream.net import StreamClient

pytestmark = pytest.mark.usefixtures("compiled_detector", "time_bound")
TIME_BOUND_S = 300
SYNC_TIMEOUT_S = 60.0
PUB = "0123456789abcdef0123456789abcdef"
SWEEPS = 4  # sweeps per node of the simulated survey (node 2's pose is searched once)
HEADING_DEG = 37.0
# node 2's found pose, paper-room pair 0 turned to 37°, seed 0, 4 sweeps a node, with the
# seeded guess (0.5 m per axis, 20° off at most a few σ): measured 0.15-0.3 m and 0.6-1.9°
# from the truth on a quiet machine, 0.16-0.78 m beside two busy loops (a pose search that
# outlasts the stale time on the capture clock leaves a node out, and node 2's pose is
# searched again on fewer merged sweeps), with σ ~0.5 m / 0.5 m / 8°. The bounds reject
# what they are for, a wrong candidate (the 180° twin is metres away, a quarter turn 90°
# off), on a loaded machine too.
NODE2_POSITION_TOL_M = 1.2
NODE2_HEADING_TOL_DEG = 20.0


# --- the session file and --node ----------------------------------------------------------
def _two_real_nodes(pose1: str, pose2: str) -> str:
    return (f'[[nodes]]\nid = 1\nradio = "usb:serial=A"\nswitch = "/dev/ttyUSB0"\n'
            f'pose = {pose1}\n\n[[nodes]]\nid = 2\nradio = "usb:serial=B"\n'
            f'switch = "/dev/ttyUSB1"\npose = {pose2}\n')


def test_session_file_with_node_2s_pose_unknown_round_trips(tmp_path):
    cfg = tmp_path / "s.toml"
    cfg.write_text(_two_real_nodes('[0.0, 0.0, "unknown"]', '"unknown"'))
    c = sc.load(cfg)
    assert c.nodes[0].pose == (0.0, 0.0, None)
    assert c.nodes[1].pose == (None, None, None)
    d = c.to_dict()
    assert d["nodes"][1]["pose"] == "unknown"
    assert sc.from_dict(json.loads(json.dumps(d))) == c  # a recording's copy reads back


def test_session_file_sim_relative_pose_round_trips():
    c = sc.from_dict({"sim": {"headings": "random", "relative_pose": "guess"}})
    assert c.sim_relative_pose == "guess"
    assert sc.from_dict(json.loads(json.dumps(c.to_dict()))) == c
    assert sc.from_dict({}).sim_relative_pose is None
    assert "relative_pose" not in sc.from_dict({}).to_dict()["sim"]


@pytest.mark.parametrize(("text", "key", "needle"), [
    (_two_real_nodes("[0.0, 0.0, 0.0]", '"unknown"'), "nodes[1].pose",
     "only with node 1's heading unknown"),
    (_two_real_nodes('"unknown"', "[1.0, 2.0, 0.0]"), "nodes[0].pose",
     "node 1's pose can never be unknown"),
    ('[[nodes]]\nid = 2\nradio = "usb:"\nswitch = "/dev/ttyUSB0"\npose = "unknown"\n',
     "nodes[0].pose", "only with node 1's heading unknown"),
    ('[sim]\nrelative_pose = "unknown"\n', "sim.relative_pose", "needs sim.headings"),
    ('[sim]\nheadings = 30\nrelative_pose = "maybe"\n', "sim.relative_pose", "'guess'"),
])
def test_session_file_refuses_unknown_poses_it_cannot_serve_by_name(tmp_path, text, key,
                                                                    needle):
    cfg = tmp_path / "s.toml"
    cfg.write_text(text)
    with pytest.raises(ConfigError, match=re.escape(needle)) as info:
        sc.load(cfg)
    assert info.value.key == key


def test_node_option_takes_node_2s_pose_as_unknown():
    d = _parse_node_arg("2 radio=usb:serial=B,switch=/dev/ttyUSB1,pose=unknown")
    assert d["pose"] == "unknown"
    nodes = [_parse_node_arg("1 radio=usb:serial=A,switch=/dev/ttyUSB0,pose=0,0,unknown"), d]
    assert sc.from_dict({"nodes": nodes}).nodes[1].pose == (None, None, None)


@pytest.mark.parametrize(("argv", "needle"), [
    (["--sim", "--relative-pose", "unknown"], "needs sim.headings"),
    (["--sim", "--headings", "30", "--relative-pose", "guess", "--method", "paper"],
     "needs the robust estimator"),
    (["--node", "1", "radio=usb:serial=A,switch=/dev/null,pose=0,0,unknown", "--node", "2",
      "radio=usb:serial=B,switch=/dev/null,pose=1,2,0", "--headings", "30",
      "--relative-pose", "unknown"], "--relative-pose / sim.relative_pose hides"),
    (["--node", "1", "radio=usb:serial=A,switch=/dev/null,pose=0,0,0", "--node", "2",
      "radio=usb:serial=B,switch=/dev/null,pose=unknown"], "nodes[1].pose (node 2)"),
    (["--node", "1", "radio=usb:serial=A,switch=/dev/null,pose=unknown"],
     "node 1's pose can never be unknown"),
])
def test_survey_refuses_relative_pose_requests_it_cannot_serve(capsys, argv, needle):
    assert main(["survey", *argv, "--sweeps", "1", "--no-stream"]) == 1
    assert needle in capsys.readouterr().err


def test_survey_refuses_relative_pose_with_real_nodes_by_name(tmp_path, capsys):
    cfg = tmp_path / "s.toml"
    cfg.write_text('[sim]\nheadings = 30\nrelative_pose = "unknown"\n' +
                   _two_real_nodes('[0.0, 0.0, "unknown"]', '"unknown"'))
    assert main(["survey", "--config", str(cfg), "--sweeps", "1", "--no-stream"]) == 1
    err = capsys.readouterr().err
    assert "sim.relative_pose hides the simulated pair's relative pose" in err


@pytest.mark.parametrize(("argv", "message"), [
    (["--node", "1", "--source", "node", "--radio", "usb:serial=X", "--switch", "/dev/null",
      "--pose", "unknown"], "node 1's pose can never be unknown"),
    (["--node", "2", "--source", "sim", "--relative-pose", "unknown"],
     "--relative-pose hides the simulated pair's relative pose"),
    (["--node", "2", "--source", "sim", "--headings", "30", "--known-headings",
      "--relative-pose", "unknown"], "not --known-headings"),
])
def test_agent_refuses_relative_pose_options_it_cannot_serve(argv, message):
    run = subprocess.run([sys.executable, "-m", "sectormap.tools.cli", "agent", *argv],
                         capture_output=True, text=True, timeout=60)
    assert run.returncode == 1
    assert message in run.stderr and "Traceback" not in run.stderr


def test_a_sim_source_with_relative_pose_unknown_hides_node_2s_pose(sim_bench):
    from sectormap.tools.session.sources import open_source
    kw = dict(scenario="paper-room", pair=0, seed=0, headings_deg=(37.0, 200.0))
    with open_source("sim", 1, **kw, relative_pose="guess") as one, \
            open_source("sim", 2, **kw, relative_pose="guess") as two:
        assert one.pose == NodePose(1, 0.0, 0.0, None) and one.pose_guess is None
        assert two.pose == NodePose(2, None, None, None) and two.pose.unknown
        truth = [(q.node_id, q.x_m, q.y_m, q.heading_deg) for q in one.truth.poses]
        # the guess is evaluate's for this pair (the same function, seed + pair)
        assert two.pose_guess == pose_guess_for(body_frame_poses(truth)[1], 0)
    with open_source("sim", 2, **kw, relative_pose="unknown") as bare:
        assert bare.pose.unknown and bare.pose_guess is None


# --- survey --sim --headings 37 --relative-pose guess --------------------------------------
@pytest.fixture(scope="module")
def guessed_survey(tmp_path_factory) -> tuple[dict, str]:
    """One simulated survey with node 2's pose unknown (and guessed), recorded: its JSON
    result and the recording's path."""
    rec = str(tmp_path_factory.mktemp("relpose") / "rec")
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        assert main(["survey", "--sim", "paper-room", "--headings", str(HEADING_DEG),
                     "--relative-pose", "guess", "--sweeps", str(SWEEPS), "--no-stream",
                     "--json", "--record", rec]) == 0
    return json.loads(out.getvalue()), rec


def test_simulated_survey_finds_node_2s_pose(guessed_survey):
    out, _ = guessed_survey
    m, err = out["map"], out["error"]
    assert out["truth"]["relative_pose"] == "guess" and len(out["truth"]["pose_guess"]) == 3
    assert set(m["pose_sigma"]) == {"2"} and set(m["heading_sigma_deg"]) == {"1", "2"}
    node2 = next(p for p in m["poses"] if p["node_id"] == 2)
    assert all(math.isfinite(node2[k]) for k in ("x_m", "y_m", "heading_deg"))
    # compared in the map's naming (the truth turned by the map's quarter turns)
    assert err["node2_position_error_m"] < NODE2_POSITION_TOL_M
    assert abs(err["node2_heading_error_deg"]) < NODE2_HEADING_TOL_DEG
    sx, sy, sh = m["pose_sigma"]["2"]
    assert err["node2_position_error_m"] < 3.0 * math.hypot(sx, sy)
    assert abs(err["node2_heading_error_deg"]) < 3.0 * sh
    assert abs(err["heading_error_deg"]) < 3.0 * m["heading_sigma_deg"]["1"]
    counters = out["summary"]["estimator_counters"]
    # node 2's pose searched (once on a quiet machine; again whenever a search outlasts the
    # stale time on the capture clock and a node is left out for a while, so not counted
    # exactly here: the hold is tested by events in test_estimator_live_heading.py)
    assert counters["pose_searches"] >= 1
    assert counters["full_solves"] >= counters["pose_searches"] + counters["pose_holds"]
    # flag names are MapQuality's own (RELATIVE_POSE_AMBIGUOUS = 128 among them when set)
    assert m["quality_flags"] == [f.name for f in MapQuality
                                  if f and f in MapQuality(m["quality"])]


def test_a_relative_pose_survey_recording_replays_bit_for_bit(guessed_survey, capsys):
    _, rec = guessed_survey
    meta = json.loads(next(__import__("pathlib").Path(rec).glob("*.sigmf-meta")).read_text())
    poses = {q["node_id"]: q for q in meta["global"]["sectormap:poses"]}
    assert poses[2]["x_m"] is None and poses[2]["heading_deg"] is None
    assert meta["global"]["sectormap:pose_guess"]["node_id"] == 2
    assert main(["replay", rec, "--json"]) == 0
    r = json.loads(capsys.readouterr().out)
    assert r["identical"] == r["compared"] == r["recorded_entries"] == 2 * SWEEPS


def test_a_relative_pose_recording_validates_against_the_published_schema(guessed_survey):
    import pathlib

    import jsonschema
    schema = json.loads((pathlib.Path(__file__).parents[1] / "docs" /
                         "sigmf-sectormap.schema.json").read_text())
    _, rec = guessed_survey
    metas = sorted(pathlib.Path(rec).glob("*.sigmf-meta"))
    assert metas
    for path in metas:
        meta = json.loads(path.read_text())
        jsonschema.validate(meta["global"], {**schema, "$ref": "#/$defs/global"})
    # not vacuous: a guess without its σ is refused
    guess = dict(meta["global"]["sectormap:pose_guess"])
    del guess["sigma_m"]
    with pytest.raises(jsonschema.ValidationError):
        jsonschema.validate(dict(meta["global"], **{"sectormap:pose_guess": guess}),
                            {**schema, "$ref": "#/$defs/global"})


def test_a_relative_pose_recording_exports_to_mcap(guessed_survey, tmp_path, capsys):
    _, rec = guessed_survey
    out = tmp_path / "x.mcap"
    assert main(["export", rec, "--mcap", str(out), "--json"]) == 0
    assert out.stat().st_size > 0
    summary = json.loads(capsys.readouterr().out)
    # every entry exported; maps (with node 2's found pose) and poses among the messages
    assert summary["entries"] == 2 * SWEEPS
    assert summary["messages"].get("/map", 0) >= 1 and summary["messages"].get("/poses", 0) >= 1


# --- the stream's minor 3 ------------------------------------------------------------------
def _msg(topic: str, body: dict) -> s.Message:
    return s.decode(s.encode(topic, publisher=PUB, seq=1, t_mono_s=1.0, t_wall_s=1.7e9,
                             body=body))


def _found_room() -> RoomMap:
    return RoomMap(walls_m=(-1.0, 4.0, -2.0, 3.0), sigma_m=(0.1, 0.1, 0.1, 0.1),
                   poses=(NodePose(1, 0.0, 0.0, -53.0), NodePose(2, 2.0, 1.0, 110.0)),
                   wall_distances_m={1: (1.0, 4.0, 2.0, 3.0), 2: (3.0, 2.0, 3.0, 2.0)},
                   method="robust", quality=MapQuality.RELATIVE_POSE_AMBIGUOUS,
                   heading_sigma_deg={1: 1.5, 2: 4.0}, pose_sigma={2: (0.2, 0.3, 4.0)})


def test_schema_carries_an_unknown_pose_and_pose_sigma():
    assert s.SCHEMA_MINOR == 3
    unknown = NodePose(2, None, None, None)
    assert s.pose_to_json(unknown) == {"node_id": 2, "x_m": None, "y_m": None,
                                       "heading_deg": None}
    assert s.pose_from_json(s.pose_to_json(unknown)) == unknown
    room = _found_room()
    msg = _msg(s.TOPIC_MAP, s.room_map_body(room))
    assert msg.body["pose_sigma"] == {"2": [0.2, 0.3, 4.0]}
    assert msg.body["quality_flags"] == ["RELATIVE_POSE_AMBIGUOUS"]
    back = s.room_map_from_message(msg)
    assert back.pose_sigma == {2: (0.2, 0.3, 4.0)} and back.poses == room.poses
    assert back.quality == MapQuality.RELATIVE_POSE_AMBIGUOUS
    p = _msg(s.TOPIC_POSES, s.poses_body(room.poses, room.heading_sigma_deg, room.pose_sigma))
    assert s.poses_pose_sigma(p) == {2: (0.2, 0.3, 4.0)}
    # optional: a map of given poses has none, and reads back with {}
    plain = _msg(s.TOPIC_MAP, s.room_map_body(RoomMap(**{**room.__dict__, "pose_sigma": {}})))
    assert "pose_sigma" not in plain.body and s.room_map_from_message(plain).pose_sigma == {}


@pytest.mark.parametrize("pose", [
    {"node_id": 2, "x_m": None, "y_m": None, "heading_deg": 30.0},
    {"node_id": 2, "x_m": None, "y_m": 1.0, "heading_deg": None},
    {"node_id": 2, "x_m": None, "y_m": None},  # heading absent is 0 (minor 0-1)
])
def test_schema_refuses_null_position_with_a_heading_or_half_a_position(pose):
    with pytest.raises(StreamError, match="may be null only both and with heading_deg null"):
        s.pose_from_json(pose)


@pytest.mark.parametrize(("change", "needle"), [
    ({"pose_sigma": {"3": [0.1, 0.1, 1.0]}}, "without a found pose"),
    ({"pose_sigma": {"2": [0.1, 0.1]}}, "must be [σx_m, σy_m, σheading_deg]"),
    ({"pose_sigma": {"2": [0.1, -0.1, 1.0]}}, "must be [σx_m, σy_m, σheading_deg]"),
    ({"pose_sigma": [1]}, "must be an object"),
])
def test_schema_refuses_bad_pose_sigma(change, needle):
    body = {**s.room_map_body(_found_room()), **change}
    with pytest.raises(StreamError, match=re.escape(needle)):
        s.room_map_from_message(_msg(s.TOPIC_MAP, body))


# --- the map stream of a survey with node 2's pose unknown --------------------------------
def test_survey_streams_node_2s_found_pose_and_its_sigma():
    proc, pub, snapshot = survey_stream("--headings", str(HEADING_DEG),
                                          "--relative-pose", "guess")
    got: dict[str, s.Message] = {}
    try:
        with StreamClient(pub, snapshot) as c:
            c.sync(SYNC_TIMEOUT_S)
            while not {s.TOPIC_MAP, s.TOPIC_POSES, s.TOPIC_ECHOES} <= set(got):
                ev = c.recv(1.0)
                if ev is None or ev.kind not in ("update", "snapshot") or ev.topic in got:
                    continue
                b = ev.message.body
                if ev.topic in (s.TOPIC_MAP, s.TOPIC_POSES) and "2" not in b.get(
                        "pose_sigma", {}):
                    continue  # node 1 alone is mapped until node 2's pose is found
                if ev.topic == s.TOPIC_ECHOES and ev.message.key != s.node_key(2):
                    continue
                got[ev.topic] = ev.message
    finally:
        proc.send_signal(2)
        proc.communicate()
    assert proc.returncode == 0
    room = s.room_map_from_message(got[s.TOPIC_MAP])
    node2 = next(p for p in room.poses if p.node_id == 2)
    assert not node2.unknown and math.isfinite(node2.x_m) and math.isfinite(node2.heading_deg)
    assert set(room.pose_sigma) == {2} and all(v > 0 for v in room.pose_sigma[2])
    names = got[s.TOPIC_MAP].body["quality_flags"]
    assert ("RELATIVE_POSE_AMBIGUOUS" in names) == bool(
        room.quality & MapQuality.RELATIVE_POSE_AMBIGUOUS)
    assert set(s.poses_pose_sigma(got[s.TOPIC_POSES])) == {2}
    # node 2's echoes carry its pose as given: wholly unknown (minor 3)
    frame = s.echo_frame_from_message(got[s.TOPIC_ECHOES])
    assert frame.node_id == 2 and frame.pose == NodePose(2, None, None, None)


# --- two agents and the fusion, node 2's pose unknown -------------------------------------
def test_agents_and_the_fusion_find_node_2s_pose():
    """Agents of the turned pair as separate processes, node 2's agent publishing its pose
    as unknown, the fusion's live estimator finding it: a map of both nodes with node 2's
    found pose, its σ and RELATIVE_POSE_AMBIGUOUS (no guess travels on the echoes stream, so
    the 180° twin stays undecided) with every candidate listed."""
    procs: list = []
    got: dict[str, s.Message] = {}
    try:
        fusion = start_pair_and_fusion(("--source", "sim", "--headings", "37,200",
                                        "--relative-pose", "unknown", "--sweep-rate-hz",
                                        "10"), procs)
        with StreamClient(fusion["pub"], fusion["snapshot"]) as c:
            c.sync(SYNC_TIMEOUT_S)
            while not {s.TOPIC_MAP, s.TOPIC_ECHOES} <= set(got):
                ev = c.recv(1.0)
                if ev is None or ev.kind not in ("update", "snapshot") or ev.topic in got:
                    continue
                if ev.topic == s.TOPIC_MAP and "2" not in ev.message.body.get("pose_sigma", {}):
                    continue  # node 1 alone until node 2's pose is found
                if ev.topic == s.TOPIC_ECHOES and ev.message.key != s.node_key(2):
                    continue
                got[ev.topic] = ev.message
    finally:
        codes = stop_all(procs)
    assert codes == [0, 0, 0]
    assert got[s.TOPIC_ECHOES].body["pose"] == {"node_id": 2, "x_m": None, "y_m": None,
                                                 "heading_deg": None}
    room = s.room_map_from_message(got[s.TOPIC_MAP])
    assert room.quality & MapQuality.RELATIVE_POSE_AMBIGUOUS
    assert set(room.heading_sigma_deg) == {1, 2} and all(v > 0 for v in room.pose_sigma[2])
    assert len(room.extras["relative_pose"]["candidates"]) >= 2
