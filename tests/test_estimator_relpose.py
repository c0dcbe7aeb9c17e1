"""Node 2's pose relative to node 1 found when it is not given (estimator/relpose.py).

Simulated full-chain pairs (ADC dwells → DSP → estimator) of turned nodes; the truth is the
simulator's, turned into the map's naming by whole quarter turns. Monostatic echoes of a
rectangle cannot tell node 2's pose from its 180° twin about the room's centre (heading
+180°), so without a guess the map must be flagged RELATIVE_POSE_AMBIGUOUS and list both."""

from __future__ import annotations

import math
from dataclasses import replace

import pytest

from sectormap.estimator import EstimatorError, MapQuality, NodePose, PoseGuess, estimate
from sectormap.estimator.evaluate import (
    _scene_for,
    body_frame_poses,
    node_echoes_full,
    run_evaluation,
)
from sectormap.estimator.geometry import (
    quarter_turns,
    relative_pose_unknown,
    turn_walls,
    validate_poses,
    wrap_deg,
)
from sectormap.estimator.synthetic import synthetic_sweep
from sectormap.firmware_iface.base import ConfigError, RadioConfig
from sectormap.firmware_iface.sim.channel import pair_simulators
from sectormap.firmware_iface.sim.scene import NodePlacement

UNKNOWN = NodePose(2, None, None, None)
# how many σ a found pose may be off (a 3σ miss is 0.3 % of a Gaussian's), and the least
# tolerance (the fit's σ can be optimistic when few echoes pin a coordinate)
N_SIGMA = 3.0
MIN_POSITION_TOL_M = 0.3
MIN_HEADING_TOL_DEG = 5.0


def _pair(headings: tuple[float, float], scene=None, index: int | None = None):
    """Simulators and full-chain echoes of empty-room pair 3 (every wall 1.3 m or more from
    both nodes), or of ``scene``'s pair ``index``."""
    if scene is None:
        scene, index, _ = _scene_for("empty-room", 3, 0, None)
    radio = RadioConfig()
    sims = pair_simulators(scene, radio, index, seed=11, headings_deg=headings)
    echoes = [e for sim in sims for e in node_echoes_full(sim, "robust", radio)]
    return sims, echoes


def _truth_node2(sims, room) -> tuple[float, float, float]:
    """Node 2's true (x m, y m, heading deg) in the naming of ``room``."""
    (_, x1, y1, h1), (_, x2, y2, h2) = sims[0].truth.poses
    turns = quarter_turns(h1, room.poses[0].heading_deg)
    x, y = x2 - x1, y2 - y1
    for _ in range(turns):
        x, y = y, -x
    return x, y, h2 - 90.0 * turns


def _within(pose: tuple[float, float, float], truth: tuple[float, float, float],
            sigma: tuple[float, float, float]) -> bool:
    """Position within N σ (radial, ≥ MIN_POSITION_TOL_M) and heading within N σ
    (≥ MIN_HEADING_TOL_DEG) of the truth."""
    pos = math.hypot(pose[0] - truth[0], pose[1] - truth[1])
    head = abs(float(wrap_deg(pose[2] - truth[2])))
    return (pos <= max(N_SIGMA * math.hypot(sigma[0], sigma[1]), MIN_POSITION_TOL_M)
            and head <= max(N_SIGMA * sigma[2], MIN_HEADING_TOL_DEG))


def _twin(pose: tuple[float, float, float], walls) -> tuple[float, float, float]:
    """The point reflection of a pose about the room's centre, heading + 180°."""
    cx, cy = (walls[0] + walls[1]) / 2.0, (walls[2] + walls[3]) / 2.0
    return 2 * cx - pose[0], 2 * cy - pose[1], pose[2] + 180.0


# --- inputs -----------------------------------------------------------------------------
def test_an_unknown_pose_is_accepted_only_whole_and_with_node_1s_heading_unknown():
    by_id = validate_poses([NodePose(1, 0.0, 0.0, None), UNKNOWN])
    assert by_id[2].unknown and relative_pose_unknown(by_id)
    assert not relative_pose_unknown([NodePose(1, 0.0, 0.0, None), NodePose(2, 1.0, 2.0, 0.0)])
    with pytest.raises(EstimatorError, match="node 2 pose is half given"):
        validate_poses([NodePose(1, 0.0, 0.0, None), NodePose(2, None, None, 30.0)])
    with pytest.raises(EstimatorError, match="node 2 pose is half given"):
        validate_poses([NodePose(1, 0.0, 0.0, None), NodePose(2, 1.0, None, None)])
    with pytest.raises(EstimatorError, match="node 1's heading must be unknown"):
        validate_poses([NodePose(1, 0.0, 0.0, 0.0), UNKNOWN])
    with pytest.raises(EstimatorError, match="node 1 defines the frame"):
        validate_poses([NodePose(1, None, None, None), UNKNOWN])
    # a known pose with only the heading missing keeps its message
    with pytest.raises(EstimatorError, match="only node 1's heading may be unknown"):
        validate_poses([NodePose(1, 0.0, 0.0, 0.0), NodePose(2, 1.0, 1.0, None)])


def _synthetic_echoes():
    walls = (-1.5, 3.5, -2.0, 4.0)
    return (synthetic_sweep(walls, NodePose(1, 0.0, 0.0, 0.0))
            + synthetic_sweep(walls, NodePose(2, 1.0, 1.5, 0.0)))


def test_a_guess_without_an_unknown_pose_and_the_paper_method_are_refused_by_name():
    echoes = _synthetic_echoes()
    with pytest.raises(EstimatorError, match="pose_guess chooses among candidate poses"):
        estimate(echoes, [NodePose(1, 0.0, 0.0, 0.0), NodePose(2, 1.0, 1.5, 0.0)],
                 pose_guess=PoseGuess(2, 1.0, 1.5, 0.0))
    with pytest.raises(EstimatorError, match="paper method needs node 2's pose"):
        estimate(echoes, [NodePose(1, 0.0, 0.0, None), UNKNOWN], method="paper")
    with pytest.raises(EstimatorError, match="pose_guess sigma_m must be finite"):
        estimate(echoes, [NodePose(1, 0.0, 0.0, None), UNKNOWN],
                 pose_guess=PoseGuess(2, 1.0, 1.5, 0.0, sigma_m=math.nan))


# --- the estimate -----------------------------------------------------------------------
@pytest.fixture(scope="module")
def turned_pair():
    return _pair((37.0, 211.0))


def test_node_2s_pose_is_found_up_to_its_180_degree_twin_and_flagged(turned_pair):
    """No guess: the found pose is the truth or its twin within N σ, the map is flagged
    RELATIVE_POSE_AMBIGUOUS, and both twins are listed as tied candidates."""
    sims, echoes = turned_pair
    room = estimate(echoes, [body_frame_poses(sims[0].truth.poses)[0], UNKNOWN])
    truth = _truth_node2(sims, room)
    p2 = room.poses[1]
    found = (p2.x_m, p2.y_m, p2.heading_deg)
    sigma = room.pose_sigma[2]
    assert all(0 < s < math.inf for s in sigma)
    twin = _twin(truth, room.walls_m)
    assert _within(found, truth, sigma) or _within(found, twin, sigma), (found, truth, sigma)
    assert room.quality & MapQuality.RELATIVE_POSE_AMBIGUOUS
    listed = room.extras["relative_pose"]["candidates"]
    tied = [c for c in listed if c["tied"]]
    assert len(tied) >= 2 and sum(c["chosen"] for c in listed) == 1
    assert all(c["score"] is not None for c in tied)
    for want in (truth, twin):  # the truth and its twin are both among the tied
        assert any(_within((c["x_m"], c["y_m"], c["heading_deg"]), want, c["sigma"][1:])
                   for c in tied), want
    # node 1's heading (the room's orientation) still found: within 3σ and 5° of the truth
    h1 = sims[0].truth.poses[0][3]
    err = float(wrap_deg(room.poses[0].heading_deg
                         - (h1 - 90.0 * quarter_turns(h1, room.poses[0].heading_deg))))
    assert abs(err) <= max(N_SIGMA * room.heading_sigma_deg[1], 1.0) and abs(err) <= 5.0
    # the walls within half a metre of the truth in the map's naming: with node 2's pose
    # known and only the heading found, this pair's left wall is 0.22 m off; now node 2's
    # position is fitted along with the walls (measured: 0.46 m)
    walls = turn_walls(sims[0].truth.walls_node1_m, quarter_turns(h1, room.poses[0].heading_deg))
    assert max(abs(a - b) for a, b in zip(room.walls_m, walls, strict=True)) <= 0.5
    d = room.to_dict()
    assert "RELATIVE_POSE_AMBIGUOUS" in d["quality_flags"]
    assert d["pose_sigma"]["2"] == pytest.approx(list(sigma))


def test_a_guess_near_the_truth_chooses_the_right_twin_and_clears_the_flag(turned_pair):
    sims, echoes = turned_pair
    body = body_frame_poses(sims[0].truth.poses)
    b2 = body[1]
    # a rough odometry guess: 0.6 m and 25° off, stated with its default 1 m / 30° σ
    guess = PoseGuess(2, b2.x_m + 0.4, b2.y_m - 0.45, b2.heading_deg + 25.0)
    room = estimate(echoes, [body[0], UNKNOWN], pose_guess=guess)
    truth = _truth_node2(sims, room)
    p2 = room.poses[1]
    assert _within((p2.x_m, p2.y_m, p2.heading_deg), truth, room.pose_sigma[2])
    assert not room.quality & MapQuality.RELATIVE_POSE_AMBIGUOUS
    assert room.extras["relative_pose"]["guess"]["heading_deg"] == guess.heading_deg
    # the same echoes with a guess at the twin choose the twin: the guess decides
    twin_room = estimate(echoes, [body[0], UNKNOWN],
                         pose_guess=PoseGuess(2, *_twin_in_body(room, sims)))
    tp = twin_room.poses[1]
    twin = _twin(_truth_node2(sims, twin_room), twin_room.walls_m)
    assert _within((tp.x_m, tp.y_m, tp.heading_deg), twin, twin_room.pose_sigma[2])
    assert not twin_room.quality & MapQuality.RELATIVE_POSE_AMBIGUOUS


def _twin_in_body(room, sims) -> tuple[float, float, float]:
    """The true pose's 180° twin in node 1's own frame (a guess for it)."""
    x, y, h = _twin(_truth_node2(sims, room), room.walls_m)
    phi = room.poses[0].heading_deg
    c, s = math.cos(math.radians(-phi)), math.sin(math.radians(-phi))
    return c * x - s * y, s * x + c * y, float(wrap_deg(h - phi))


def test_a_square_room_keeps_every_quarter_turn_and_is_flagged():
    """A 5.1 m square, empty: the room's dimensions cannot name node 2's walls, so all four
    quarter turns are fitted and tie, the map is flagged, and the truth is among the tied.
    (A placement whose single-node solves find each node's heading within the joint fit's
    reach; where node 2's own solve is 40° off, e.g. nodes at (1.6, 1.5) and (3.3, 3.6)
    turned 12° and 250°, no candidate is near the truth: docs/estimator.md.)"""
    base, _, _ = _scene_for("empty-room", 0, 0, None)
    room_sq = replace(base.room, length_m=base.room.width_m, doors=(), wall_rotation_deg={})
    scene = replace(base, room=room_sq, name="square-room", generator={"count": 0},
                    _generated=[],
                    explicit_pairs=((NodePlacement(2.0, 1.4), NodePlacement(3.2, 3.7)),))
    sims, echoes = _pair((100.0, 10.0), scene, 0)
    assert min(d for sim in sims for d in sim.truth.wall_distances_m) >= 1.3
    room = estimate(echoes, [body_frame_poses(sims[0].truth.poses)[0], UNKNOWN])
    assert room.quality & MapQuality.RELATIVE_POSE_AMBIGUOUS
    listed = room.extras["relative_pose"]["candidates"]
    tied = [c for c in listed if c["tied"]]
    assert {c["quarter_turn"] for c in tied} == {0, 1, 2, 3}
    truth = _truth_node2(sims, room)
    assert any(_within((c["x_m"], c["y_m"], c["heading_deg"]), truth, c["sigma"][1:])
               for c in tied)


# --- evaluation -------------------------------------------------------------------------
def test_evaluate_reports_node_2s_pose_errors():
    summary, results = run_evaluation("empty-room", 2, "robust", headings="random",
                                      relative_pose="guess", progress=None)
    n2 = summary["node2_pose_error"]
    assert summary["relative_pose"] == "guess" and n2["pairs"] == 2
    assert all(r.node2_position_error_m is not None and r.node2_heading_error_deg is not None
               and "pose_guess" in r.extras for r in results)
    assert n2["position_m"]["max"] == pytest.approx(max(r.node2_position_error_m
                                                        for r in results))
    # with the guess choosing the twin, an empty room's node 2 within a metre and 15°
    assert n2["ambiguous_pairs"] == 0 and n2["unflagged"]["pairs"] == 2
    assert n2["position_m"]["max"] <= 1.0 and n2["heading_deg"]["max"] <= 15.0
    unknown, ures = run_evaluation("empty-room", 2, "robust", headings="random",
                                   relative_pose="unknown", progress=None)
    # without it every pair is flagged (the twin is not broken), and the nearest candidate
    # is as good as the guess's choice
    assert unknown["node2_pose_error"]["ambiguous_pairs"] == 2
    assert unknown["node2_pose_error"]["nearest_candidate_position_m"]["max"] <= 1.0
    assert all("pose_guess" not in r.extras for r in ures)


@pytest.mark.parametrize("kwargs, match", [
    ({"relative_pose": "sideways", "headings": "random"}, "relative_pose must be one of"),
    ({"relative_pose": "unknown"}, "needs headings"),
    ({"relative_pose": "guess", "headings": "random", "known_headings": True},
     "needs headings with node 1's heading unknown"),
    ({"relative_pose": "unknown", "headings": 0.0, "method": "paper"},
     "paper method needs node 2's pose given"),
])
def test_evaluate_refuses_relative_pose_options_it_cannot_honour(kwargs, match):
    method = kwargs.pop("method", "robust")
    with pytest.raises(ConfigError, match=match):
        run_evaluation("paper-room", 1, method, progress=None, **kwargs)


def test_one_node_alone_finds_the_rooms_orientation_and_its_walls(turned_pair):
    """Stage 1 of relpose: node 1's echoes alone (node 1 at the origin, heading unknown):
    its heading within 5° of the truth and its walls within 0.3 m in the map's naming
    (measured on this pair: 1.9° and 0.18 m)."""
    from sectormap.estimator.heading import solve_unknown_heading
    from sectormap.estimator.inputs import index_echoes

    sims, echoes = turned_pair
    mine = [e for e in echoes if e.node_id == 1]
    index, by_id, quality, notes = index_echoes(mine, [NodePose(1, 0.0, 0.0, None)])
    room = solve_unknown_heading(index, by_id, quality, notes)
    assert quality & MapQuality.SINGLE_NODE and len(room.poses) == 1
    h1 = sims[0].truth.poses[0][3]
    turns = quarter_turns(h1, room.poses[0].heading_deg)
    assert abs(float(wrap_deg(room.poses[0].heading_deg - (h1 - 90.0 * turns)))) <= 5.0
    walls = turn_walls(sims[0].truth.walls_node1_m, turns)
    assert max(abs(a - b) for a, b in zip(room.walls_m, walls, strict=True)) <= 0.3
