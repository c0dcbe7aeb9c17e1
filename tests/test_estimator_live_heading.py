"""The live estimator with node 1's heading unknown (the room's orientation to be found).

Two sources of sweeps: the full simulated chain of a turned pair (ADC samples → DSP →
echoes, ``estimator.evaluate.node_echoes_full``), compared with the batch estimate of the
same merged echoes and with the simulator's truth; and the tests' own image-source
generator (``estimator_image_sources``) for a room whose wall moves, which makes the live
estimator redo its search from the current heading.
"""

from __future__ import annotations

import math

import estimator_image_sources as isrc
import numpy as np
import pytest

from sectormap.estimator import estimate
from sectormap.estimator.errors import EstimatorError
from sectormap.estimator.evaluate import body_frame_poses, node_echoes_full
from sectormap.estimator.geometry import body_to_wall_frame, quarter_turns, wrap_deg
from sectormap.estimator.live import LiveEstimator
from sectormap.estimator.types import MapQuality, NodePose, PoseGuess
from sectormap.firmware_iface.base import RadioConfig
from sectormap.firmware_iface.sim.channel import pair_simulators
from sectormap.firmware_iface.sim.scene import load_scene
from sectormap.tools.record.derived import entry_digest

SWEEPS = 10  # node sweeps fed, alternating node 1, node 2
# (seed, room-frame headings of node 1 and node 2)
TURNED = [(0, (37.0, 200.0)), (3, (110.0, 20.0))]


def _heading(room_map, node_id: int = 1) -> float:
    return next(p.heading_deg for p in room_map.poses if p.node_id == node_id)


def _merged_echoes(live: LiveEstimator) -> list:
    return [se for n in sorted(live._merged) for se in live._merged[n].values()]


@pytest.fixture(scope="module", params=TURNED, ids=lambda t: f"seed{t[0]}-h{t[1][0]:g}")
def turned_pair_run(request, compiled_detector):
    """The full simulated chain of pair 0 of paper-room with its nodes turned, fed to a
    live estimator one node sweep at a time: (truth, body poses, live, maps, batch
    estimate of the echoes merged after the second sweep, the estimator's full solves
    counted after each update)."""
    seed, headings = request.param
    radio = RadioConfig()
    sims = pair_simulators(load_scene("paper-room"), radio, 0, seed=seed,
                           headings_deg=headings)
    truth = sims[0].truth
    body = body_frame_poses(truth.poses)
    live = LiveEstimator(body)
    maps, batch_second, solves = [], None, []
    for i in range(SWEEPS):
        sweep = node_echoes_full(sims[i % 2], "robust", radio, sweep_id=i // 2)
        maps.append(live.update(sweep, now_s=float(i)))
        solves.append(live.counters["full_solves"])
        if i == 1:
            batch_second = estimate(_merged_echoes(live), body)
    return truth, body, live, maps, batch_second, solves


def test_body_frame_poses_are_what_the_live_estimator_gets(turned_pair_run):
    truth, body, live, _maps, _, _ = turned_pair_run
    assert body[0] == NodePose(1, 0.0, 0.0, None)
    assert live.heading_unknown
    # node 2 turned back into the room frame by node 1's true heading is the truth's node 2
    h1 = truth.poses[0][3]
    back = body_to_wall_frame({p.node_id: p for p in body}, h1)[2]
    assert back.x_m == pytest.approx(truth.poses[1][1], abs=1e-9)
    assert back.y_m == pytest.approx(truth.poses[1][2], abs=1e-9)


def test_live_map_of_a_turned_pair_equals_the_batch_estimate(turned_pair_run):
    _truth, body, live, maps, batch_second, _ = turned_pair_run
    # the first map of both nodes is the full solve with the coarse heading search on the
    # merged echoes: the batch estimate of those echoes is the same computation, bit for bit
    m2 = maps[1]
    assert m2.walls_m == batch_second.walls_m and m2.sigma_m == batch_second.sigma_m
    assert m2.poses == batch_second.poses
    assert m2.heading_sigma_deg == batch_second.heading_sigma_deg
    # the last map: the hypothesis's fit refined on the held echoes at its heading; the
    # batch estimate searches again from scratch. Measured: walls within 0.3 mm, node 1's
    # heading within 0.01° (the fine fit's convergence on slightly different echoes)
    final = maps[-1]
    batch = estimate(_merged_echoes(live), body)
    np.testing.assert_allclose(final.walls_m, batch.walls_m, rtol=0, atol=0.01)
    assert abs(wrap_deg(_heading(final) - _heading(batch))) < 0.1
    assert final.quality & MapQuality.HEADING_UNCERTAIN == \
        batch.quality & MapQuality.HEADING_UNCERTAIN
    # the live estimator searched the whole period once per node set (node 1 alone, then
    # both nodes); every later map is a refined fit (a search that echoes which moved
    # asked for runs before it, started at the map's heading: a refit, or a hold once a
    # refit left the heading where it started)
    c = live.counters
    assert c["heading_searches"] == 2
    assert c["full_solves"] == 2 + c["heading_refits"] + c["heading_holds"]
    assert c["refined_updates"] == SWEEPS - 2


def test_live_heading_matches_the_truth_within_its_sigma(turned_pair_run):
    truth, _body, _live, maps, _, _ = turned_pair_run
    final = maps[-1]
    h_est, h_true = _heading(final), truth.poses[0][3]
    assert -90.0 < h_est <= 0.0
    # the map names its walls from the estimated heading: compare modulo quarter turns
    turns = quarter_turns(h_true, h_est)
    err = float(wrap_deg(h_est - (h_true - 90.0 * turns)))
    sigma = final.heading_sigma_deg[1]
    assert 0.0 < sigma < 10.0
    assert abs(err) < 3.0 * sigma, (err, sigma)
    assert final.room_axis_deg == pytest.approx((-h_est) % 90.0)
    # node 2's heading is node 1's plus the relative heading it was given
    rel = truth.poses[1][3] - truth.poses[0][3]
    assert wrap_deg(_heading(final, 2) - h_est - rel) == pytest.approx(0.0, abs=1e-9)


def test_every_live_map_carries_the_found_poses_and_heading_sigma(turned_pair_run):
    _truth, body, _live, maps, _, solves = turned_pair_run
    by_id = {p.node_id: p for p in body}
    for i, m in enumerate(maps):
        assert m is not None
        nodes = {p.node_id for p in m.poses}
        assert nodes == ({1} if i == 0 else {1, 2})
        assert set(m.heading_sigma_deg) == nodes
        # the poses are the given ones turned into the walls' frame at the found heading
        assert {p.node_id: p for p in m.poses} == body_to_wall_frame(
            {n: by_id[n] for n in nodes}, _heading(m))
    # the refined maps keep their hypothesis's heading, σ and HEADING_UNCERTAIN flag; a
    # search started at the map's heading (a refit) may move it, by far less than its σ
    found = maps[1]  # the map of the hypothesis in force
    for i in range(2, SWEEPS):
        m = maps[i]
        if solves[i] != solves[i - 1]:  # a search before this map: a new hypothesis
            moved = abs(float(wrap_deg(_heading(m) - _heading(found))))
            assert moved <= 0.5 * found.heading_sigma_deg[1]
            found = m
            continue
        assert _heading(m) == _heading(found)
        assert m.heading_sigma_deg == found.heading_sigma_deg
        assert m.quality & MapQuality.HEADING_UNCERTAIN == \
            found.quality & MapQuality.HEADING_UNCERTAIN
        # and the walls' share of σ that the heading's σ gave the full solve
        assert all(s >= s1 - 0.05 for s, s1 in zip(m.sigma_m, found.sigma_m, strict=True))


# --- a moved wall: the search redone from the current heading (image-source echoes) --------
WALLS = (-1.5, 3.5, -5.0, 1.0)
MOVED = (-1.5, 4.3, -5.0, 1.0)  # the right wall 0.8 m farther
PHI = -25.0  # node 1's true heading in the walls' frame
WALL_POSES = [NodePose(1, 0.0, 0.0, PHI), NodePose(2, 1.5, -2.5, PHI + 120.0)]


def _body_poses() -> list[NodePose]:
    c, s = math.cos(math.radians(-PHI)), math.sin(math.radians(-PHI))
    x, y = WALL_POSES[1].x_m, WALL_POSES[1].y_m
    return [NodePose(1, 0.0, 0.0, None), NodePose(2, c * x - s * y, s * x + c * y, 120.0)]


def _moving_room_updates(rng) -> list:
    out = []
    for i in range(24):
        node = 1 + i % 2
        out.append(isrc.node_sweep(WALLS if i < 8 else MOVED, WALL_POSES[node - 1],
                                   sweep_id=i // 2, rng=rng, range_sigma_m=0.05))
    return out


def test_live_unknown_heading_follows_a_moved_wall_searching_from_the_current_heading():
    updates = _moving_room_updates(np.random.default_rng(5))
    eager = LiveEstimator(_body_poses(), history_sweeps=4, companion_pull=False)
    lazy = LiveEstimator(_body_poses(), history_sweeps=4, companion_pull=False)
    maps = []
    for i, sw in enumerate(updates):
        a = eager.update(sw, now_s=float(i))
        eager.prepare()  # between sweeps, as the fusion does when it has time
        b = lazy.update(sw, now_s=float(i))  # the next update does it first
        assert entry_digest(None, None, a) == entry_digest(None, None, b)
        maps.append(a)
    lazy.prepare()
    assert eager.counters == lazy.counters
    c = eager.counters
    # the whole period searched for node 1 alone and for both nodes; every later search
    # (echoes that moved on: the history filling, the moved wall) from the current heading,
    # and once a refit left it where it was, at the settled heading
    assert c["heading_searches"] == 2
    assert c["heading_refits"] >= 1 and c["heading_holds"] >= 1
    assert c["full_solves"] == c["heading_searches"] + c["heading_refits"] + \
        c["heading_holds"]
    assert c["refined_updates"] == 22
    # exact echoes of σ 5 cm: the room and the heading to a few cm and degrees
    for m, walls in ((maps[7], WALLS), (maps[-1], MOVED)):
        assert np.max(np.abs(np.array(m.walls_m) - np.array(walls))) < 0.08
        assert abs(_heading(m) - PHI) < 3.0 * m.heading_sigma_deg[1] + 0.5


def test_known_headings_keep_the_known_heading_path():
    rng = np.random.default_rng(1)
    poses = [NodePose(1, 0.0, 0.0), NodePose(2, 1.5, -2.5)]
    live = LiveEstimator(poses, history_sweeps=4, companion_pull=False)
    for i in range(4):
        m = live.update(isrc.node_sweep(WALLS, poses[i % 2], sweep_id=i // 2, rng=rng,
                                        range_sigma_m=0.05), now_s=float(i))
    assert not live.heading_unknown
    assert m.heading_sigma_deg == {} and m.room_axis_deg is None
    assert m.poses == tuple(poses)
    assert "heading_searches" not in live.counters and "heading_refits" not in live.counters


def test_unknown_heading_needs_the_robust_method():
    with pytest.raises(EstimatorError, match="paper method needs"):
        LiveEstimator(_body_poses(), "paper")
    with pytest.raises(EstimatorError, match="only node 1's heading may be unknown"):
        LiveEstimator([NodePose(1, 0.0, 0.0, None), NodePose(2, 1.0, 1.0, None)])


# --- node 2's pose unknown too (relpose.py), live -----------------------------------------
def _unknown_pose_run(pose_guess):
    rng = np.random.default_rng(5)
    live = LiveEstimator([NodePose(1, 0.0, 0.0, None), NodePose(2, None, None, None)],
                         history_sweeps=4, companion_pull=False, pose_guess=pose_guess)
    maps = []
    for i in range(12):
        node = 1 + i % 2
        maps.append(live.update(isrc.node_sweep(WALLS, WALL_POSES[node - 1], sweep_id=i // 2,
                                                rng=rng, range_sigma_m=0.05), now_s=float(i)))
        live.prepare()
    return live, maps


def test_live_finds_node_2s_pose_once_and_holds_it():
    body2 = _body_poses()[1]
    guess = PoseGuess(2, body2.x_m + 0.4, body2.y_m - 0.3, body2.heading_deg + 15.0)
    live, maps = _unknown_pose_run(guess)
    c = live.counters
    # node 1 alone first (its heading searched), then node 2's pose found once with both
    # nodes' echoes; later searches of the same nodes hold it
    assert c["pose_searches"] == 1 and c["failed_estimates"] == 0
    assert c["full_solves"] == c["heading_searches"] + c["heading_refits"] + \
        c["heading_holds"] + c["pose_searches"] + c["pose_holds"]
    assert [p.node_id for p in maps[0].poses] == [1]
    assert maps[0].quality & MapQuality.SINGLE_NODE
    truth = WALL_POSES[1]
    for m in maps[1:]:
        assert [p.node_id for p in m.poses] == [1, 2]
        sx, sy, sh = m.pose_sigma[2]
        assert 0 < sx < 1.0 and 0 < sy < 1.0 and 0 < sh < 10.0
        assert set(m.heading_sigma_deg) == {1, 2}
        assert not m.quality & MapQuality.RELATIVE_POSE_AMBIGUOUS  # the guess decided
    final = maps[-1]
    p2 = final.poses[1]
    sx, sy, sh = final.pose_sigma[2]
    # exact echoes of σ 5 cm: node 2 within 3 σ (+5 cm, +0.5° of model error) of the truth
    assert abs(p2.x_m - truth.x_m) <= 3 * sx + 0.05 and abs(p2.y_m - truth.y_m) <= 3 * sy + 0.05
    assert abs(wrap_deg(p2.heading_deg - truth.heading_deg)) <= 3 * sh + 0.5
    assert np.max(np.abs(np.array(final.walls_m) - np.array(WALLS))) < 0.08


def test_live_unknown_pose_without_a_guess_is_flagged_and_is_the_truth_or_its_twin():
    live, maps = _unknown_pose_run(None)
    final = maps[-1]
    assert final.quality & MapQuality.RELATIVE_POSE_AMBIGUOUS
    # the half turn about the room's centre is a symmetry of the rectangle: node 2 there,
    # turned 180°, sees the same echoes
    cx, cy = (WALLS[0] + WALLS[1]) / 2, (WALLS[2] + WALLS[3]) / 2
    truth = WALL_POSES[1]
    twins = [(truth.x_m, truth.y_m), (2 * cx - truth.x_m, 2 * cy - truth.y_m)]
    p2 = final.poses[1]
    assert min(math.hypot(p2.x_m - x, p2.y_m - y) for x, y in twins) < 0.3
    assert len(final.extras["relative_pose"]["candidates"]) >= 2


def test_a_pose_guess_needs_node_2s_pose_unknown():
    with pytest.raises(EstimatorError, match="pose_guess chooses"):
        LiveEstimator(_body_poses(), pose_guess=PoseGuess(2, 1.0, 1.0, 0.0))


def test_node_2s_unknown_pose_waits_for_node_1():
    """Node 2's sweeps before node 1's: no frame to place node 2 in, so no map and no failed
    estimate until node 1 contributes; then both (node 2's sweeps are held)."""
    rng = np.random.default_rng(7)
    live = LiveEstimator([NodePose(1, 0.0, 0.0, None), NodePose(2, None, None, None)],
                         history_sweeps=4, companion_pull=False)
    order = [2, 2, 1, 2]
    maps = [live.update(isrc.node_sweep(WALLS, WALL_POSES[n - 1], sweep_id=i, rng=rng,
                                        range_sigma_m=0.05), now_s=float(i))
            for i, n in enumerate(order)]
    assert maps[0] is None and maps[1] is None
    assert live.counters["failed_estimates"] == 0 and live.counters["estimates"] == 2
    assert [p.node_id for p in maps[2].poses] == [1, 2]
    assert [p.node_id for p in maps[3].poses] == [1, 2] and live.counters["pose_searches"] == 1
