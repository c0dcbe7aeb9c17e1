"""The room's orientation found when node 1's heading is unknown (estimator/heading.py).

Simulated full-chain pairs (ADC dwells → DSP → estimator) of turned nodes; the truth is the
simulator's, turned into the map's naming by whole quarter turns (a rectangle is the same
room after each)."""

from __future__ import annotations

import math

import pytest

from sectormap.estimator import EstimatorError, MapQuality, NodePose, estimate
from sectormap.estimator.evaluate import (
    body_frame_poses,
    node_echoes_full,
    pair_headings,
    run_evaluation,
)
from sectormap.estimator.geometry import (
    body_to_wall_frame,
    node_wall_distances,
    quarter_turns,
    turn_wall_distances,
    turn_walls,
    wrap_deg,
)
from sectormap.firmware_iface.base import ConfigError, RadioConfig
from sectormap.firmware_iface.sim.channel import pair_simulators
from sectormap.firmware_iface.sim.scene import load_scene


def _sims(scenario: str, pair: int, headings: tuple[float, float], seed: int = 3):
    radio = RadioConfig()
    sims = pair_simulators(load_scene(scenario), radio, pair, seed=seed, headings_deg=headings)
    echoes = [e for sim in sims for e in node_echoes_full(sim, "robust", radio)]
    return sims, echoes


def _truth_in_map_frame(sims, room):
    """The true walls and node-1 heading error in the naming of ``room``."""
    truth = sims[0].truth
    h_true = truth.poses[0][3]
    h_est = room.poses[0].heading_deg
    turns = quarter_turns(h_true, h_est)
    err = float(wrap_deg(h_est - (h_true - 90.0 * turns)))
    return turn_walls(truth.walls_node1_m, turns), err, turns


# --- frames -----------------------------------------------------------------------------
@pytest.mark.parametrize("turns", [0, 1, 2, 3, 5])
def test_turned_walls_are_the_same_room_seen_from_the_turned_frame(turns):
    """A node's distances to the turned walls, from its turned position, are its distances
    to the original walls renamed (left/right/bottom/top permuted by the turn)."""
    walls = (-1.3, 4.1, -2.2, 3.6)
    pose = NodePose(2, 1.7, -0.9, 10.0)
    turned_walls = turn_walls(walls, turns)
    # (x, y) is (y, −x) in the frame turned 90° CCW
    x, y = pose.x_m, pose.y_m
    for _ in range(turns % 4):
        x, y = y, -x
    got = node_wall_distances(turned_walls, NodePose(2, x, y, pose.heading_deg - 90 * turns))
    want = turn_wall_distances(node_wall_distances(walls, pose), turns)
    assert got == pytest.approx(want, abs=1e-12)
    # the room's extents swap on odd turns
    w, length = walls[1] - walls[0], walls[3] - walls[2]
    tw, tl = turned_walls[1] - turned_walls[0], turned_walls[3] - turned_walls[2]
    assert (tw, tl) == pytest.approx((w, length) if turns % 2 == 0 else (length, w))


def test_body_frame_poses_turn_back_into_the_walls_frame():
    truth = ((1, 0.0, 0.0, 212.0), (2, 1.4, -2.3, 35.0))
    body = {p.node_id: p for p in body_frame_poses(truth)}
    assert body[1].heading_deg is None and (body[1].x_m, body[1].y_m) == (0.0, 0.0)
    assert math.hypot(body[2].x_m, body[2].y_m) == pytest.approx(math.hypot(1.4, -2.3))
    back = body_to_wall_frame(body, 212.0)
    assert (back[2].x_m, back[2].y_m) == pytest.approx((1.4, -2.3), abs=1e-12)
    assert float(wrap_deg(back[2].heading_deg - 35.0)) == pytest.approx(0.0, abs=1e-9)
    assert back[1].heading_deg == pytest.approx(212.0)


def test_random_headings_are_seeded_and_differ_between_pairs():
    assert pair_headings("random", 5) == pair_headings("random", 5)
    assert pair_headings("random", 5) != pair_headings("random", 6)
    assert all(0.0 <= h < 360.0 for h in pair_headings("random", 5))
    assert pair_headings(22.5, 1) == (22.5, 22.5)
    assert pair_headings(None, 1) is None


def test_the_simulator_turns_the_nodes_and_its_truth_follows():
    sims = pair_simulators(load_scene("paper-room"), RadioConfig(), 0, headings_deg=(33.0, 250.0))
    assert [p[3] for p in sims[0].truth.poses] == [33.0, 250.0]
    assert sims[1].placement.heading_deg == 250.0
    with pytest.raises(ConfigError, match="headings_deg"):
        pair_simulators(load_scene("paper-room"), RadioConfig(), 0,
                        headings_deg=(math.nan, 0.0))


# --- inputs -----------------------------------------------------------------------------
def test_only_node_1s_heading_may_be_unknown():
    _, echoes = _sims("paper-room", 0, (0.0, 0.0))
    with pytest.raises(EstimatorError, match="only node 1's heading may be unknown"):
        estimate(echoes, [NodePose(1, 0.0, 0.0, 0.0), NodePose(2, 1.0, 1.0, None)])


def test_the_paper_method_refuses_an_unknown_heading_by_name():
    _, echoes = _sims("paper-room", 0, (0.0, 0.0))
    with pytest.raises(EstimatorError, match="paper method needs the nodes' headings"):
        estimate(echoes, [NodePose(1, 0.0, 0.0, None), NodePose(2, 1.0, 1.0, 0.0)],
                 method="paper")


# --- the estimate -----------------------------------------------------------------------
@pytest.mark.parametrize("headings", [(37.0, 211.0), (22.5, 22.5), (0.0, 90.0)])
def test_an_unknown_heading_is_found_and_the_map_named_from_it(headings):
    """Empty room (no furniture), a pair whose walls are all 1.3 m or more from both nodes
    (walls inside the leakage taps are a separate problem): the heading within 3 σ and 4°,
    walls within 0.35 m of the truth in the map's naming, node 2 placed by its found pose."""
    scene = "empty-room"
    from sectormap.estimator.evaluate import _scene_for
    sc, index, _ = _scene_for(scene, 3, 0, None)
    radio = RadioConfig()
    sims = pair_simulators(sc, radio, index, seed=11, headings_deg=headings)
    assert min(d for sim in sims for d in sim.truth.wall_distances_m) >= 1.3
    echoes = [e for sim in sims for e in node_echoes_full(sim, "robust", radio)]
    room = estimate(echoes, body_frame_poses(sims[0].truth.poses))
    walls, err, _ = _truth_in_map_frame(sims, room)
    sigma = room.heading_sigma_deg[1]
    assert 0 < sigma < 10
    assert abs(err) <= max(3 * sigma, 0.5) and abs(err) <= 4.0, (err, sigma)
    assert -90.0 < room.poses[0].heading_deg <= 0.0
    assert room.room_axis_deg == pytest.approx(-room.poses[0].heading_deg % 90.0)
    assert max(abs(a - b) for a, b in zip(room.walls_m, walls, strict=True)) <= 0.35
    p2 = sims[0].truth.poses[1]
    turns = quarter_turns(sims[0].truth.poses[0][3], room.poses[0].heading_deg)
    x, y = p2[1], p2[2]
    for _ in range(turns):
        x, y = y, -x
    # node 2's found position: its baseline turned by the heading error
    assert math.hypot(room.poses[1].x_m - x, room.poses[1].y_m - y) <= \
        math.hypot(x, y) * math.radians(4.0) + 1e-6


def test_a_known_heading_map_is_unchanged_by_the_heading_machinery():
    """The same echoes with the true heading given: no heading σ, no HEADING_UNCERTAIN, the
    frame's heading the one given."""
    sims, echoes = _sims("paper-room", 1, (30.0, 120.0))
    poses = [NodePose(n, x, y, h) for n, x, y, h in sims[0].truth.poses]
    room = estimate(echoes, poses)
    assert room.heading_sigma_deg == {} and room.room_axis_deg is None
    assert not room.quality & MapQuality.HEADING_UNCERTAIN
    assert room.poses[0].heading_deg == 30.0


# --- evaluation -------------------------------------------------------------------------
def test_evaluate_reports_heading_errors_against_the_truth():
    summary, results = run_evaluation("empty-room", 2, "robust", headings="random",
                                      progress=None)
    h = summary["heading_error_deg"]
    assert h["count"] == 2 and summary["headings"] == "random"
    assert all(r.heading_error_deg is not None and abs(r.heading_error_deg) <= 45.0
               for r in results)
    assert h["max"] == pytest.approx(max(abs(r.heading_error_deg) for r in results))
    # the room statistics compare the map with the truth in the map's naming: an empty
    # room's walls within half a metre
    assert summary["wall_error_m"]["max"] <= 0.5
    known, kres = run_evaluation("empty-room", 2, "robust", headings="random",
                                 known_headings=True, progress=None)
    assert "heading_error_deg" not in known and all(r.heading_error_deg is None for r in kres)
    assert [r.extras["headings_deg"] for r in kres] == [r.extras["headings_deg"]
                                                        for r in results]


@pytest.fixture(scope="module")
def random_heading_pairs():
    """Twelve empty-room pairs on the full chain, random headings: (summary, results)."""
    return run_evaluation("empty-room", 12, "robust", headings="random", seed=700,
                          progress=None)


def test_the_heading_sigma_is_honest_over_random_pairs(random_heading_pairs):
    """Half the pairs within 3°, at least half within 1 σ, and at most one of the twelve
    beyond 3 σ (a Gaussian puts 0.3 % there; the heading's tail is heavier:
    docs/results.md, issue 15, unflagged maxima of 5.3-10.6° at σ of 1.5-3°)."""
    summary, results = random_heading_pairs
    z = [abs(r.heading_error_deg) / r.heading_sigma_deg for r in results]
    assert sum(v <= 1.0 for v in z) >= 6
    assert sum(v > 3.0 for v in z) <= 1
    assert summary["heading_error_deg"]["p50"] <= 3.0


@pytest.mark.xfail(strict=True, reason="issue 15: a heading more than 5 deg off is not "
                   "always flagged (pair 9 of these: 6.4 deg off, sigma 1.7 deg, unflagged; "
                   "200 pairs: unflagged maxima 5.3-10.6 deg)")
def test_a_heading_more_than_5_degrees_off_is_flagged(random_heading_pairs):
    _summary, results = random_heading_pairs
    assert all(r.quality & MapQuality.HEADING_UNCERTAIN
               for r in results if abs(r.heading_error_deg) > 5.0)


def test_evaluate_plots_the_heading_cdf_beside_the_room_cdfs(tmp_path, capsys):
    import json

    from sectormap.tools.cli import main
    assert main(["evaluate", "--scenario", "empty-room", "--pairs", "2", "--headings",
                 "random", "--json", "--quiet", "--plot", str(tmp_path)]) == 0
    out = json.loads(capsys.readouterr().out)
    names = sorted(p.rsplit("/", 1)[-1] for p in out["plots"])
    assert names == [f"{fig}-empty-room-robust-none-tune-headings-random.png"
                     for fig in ("fig5", "fig6", "heading")]
    for name in out["plots"]:
        with open(name, "rb") as fh:
            assert fh.read(8) == b"\x89PNG\r\n\x1a\n"


def test_evaluate_takes_a_scenario_files_per_pair_headings(tmp_path):
    """A scenario file whose pair turns its nodes (heading_deg 30° and 250°): 'scene' keeps
    those headings, hidden from the estimator, and the heading found matches them."""
    from importlib import resources
    toml = resources.files("sectormap.firmware_iface.sim").joinpath(
        "scenarios/paper-room.toml").read_text()
    explicit = "explicit = [[{ x_m = 0.9, y_m = 6.5 }, { x_m = 2.4, y_m = 3.5 }]]"
    assert explicit in toml
    path = tmp_path / "turned.toml"
    path.write_text(toml.replace(explicit, "explicit = [[{ x_m = 0.9, y_m = 6.5, heading_deg = "
                                           "30.0 }, { x_m = 2.4, y_m = 3.5, heading_deg = "
                                           "250.0 }]]"))
    summary, results = run_evaluation(str(path), 1, "robust", headings="scene", progress=None)
    assert results[0].extras["headings_deg"] == [30.0, 250.0]
    assert summary["headings"] == "scene"
    err, sigma = results[0].heading_error_deg, results[0].heading_sigma_deg
    assert abs(err) <= 3.0 * sigma and abs(err) <= 10.0, (err, sigma)


@pytest.mark.parametrize("kwargs, match", [
    ({"headings": "sideways"}, "headings must be one of"),
    ({"known_headings": True}, "give headings too"),
    ({"headings": "random", "method": "paper"}, "paper method needs known, wall-aligned"),
    ({"headings": 22.5, "known_headings": True, "method": "paper"}, "wall-aligned"),
])
def test_evaluate_refuses_heading_options_it_cannot_honour(kwargs, match):
    method = kwargs.pop("method", "robust")
    with pytest.raises(ConfigError, match=match):
        run_evaluation("paper-room", 1, method, progress=None, **kwargs)
