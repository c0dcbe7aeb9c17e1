"""The robust joint estimator on geometric echo lists: accuracy in metres, rejection of
floor/ceiling and furniture echoes, degraded inputs flagged, bad inputs refused."""

from __future__ import annotations

import math

import numpy as np
import pytest

from sectormap.dsp.types import Echo, EchoFlags, SectorEchoes
from sectormap.estimator.errors import EstimatorError
from sectormap.estimator.geometry import (
    corner_sector,
    expected_features,
    node_wall_distances,
    orthogonal_sector,
    room_to_node1_frame,
    sector_gain_db,
)
from sectormap.estimator.inputs import index_echoes
from sectormap.estimator.robust import build_table, estimate_robust
from sectormap.estimator.synthetic import Scatterer, synthetic_sweep
from sectormap.estimator.types import MapQuality, NodePose

WALLS = (-1.2, 3.9, -6.5, 0.8)  # a 5.1 m x 7.3 m room in node 1's frame
POSES = [NodePose(1, 0.0, 0.0), NodePose(2, 2.0, -3.5)]


def _ideal(echoes, poses):
    """The synthetic echo lists are an ideal detector's (exact path delays, no unresolved
    wall+floor companions), so the band-limited companion correction is off."""
    return estimate_robust(echoes, poses, companion_pull=False)


def _sweeps(walls=WALLS, poses=POSES, **kw):
    rng = np.random.default_rng(kw.pop("seed", 1))
    out = []
    for p in poses:
        out += synthetic_sweep(walls, p, rng=rng, **kw)
    return out


def test_geometry_corner_range_is_horizontal_distance_to_corner():
    feats = expected_features((-1.0, 3.0, -2.0, 4.0), NodePose(1, 0.0, 0.0))
    corner = next(f for f in feats if f.kind == "corner" and f.index == 0)  # (+x, +y)
    assert corner.range_m == pytest.approx(5.0)  # sqrt(3² + 4²), not 3/cos 45°
    assert corner.azimuth_deg == pytest.approx(math.degrees(math.atan2(4, 3)))


def test_geometry_sectors_and_distances_follow_the_heading():
    p = NodePose(2, 1.0, 1.0, heading_deg=90.0)
    assert orthogonal_sector(p, 1) == 6  # +x wall is at -90° from this node's sector 0
    assert corner_sector(p, 0) == 7
    assert node_wall_distances((-1.0, 3.0, -2.0, 4.0), p) == (2.0, 2.0, 3.0, 3.0)
    assert float(sector_gain_db(0.0)) == 0.0
    assert float(sector_gain_db(22.5)) == pytest.approx(-3.0)  # half-power at ±HPBW/2


def test_room_frame_to_node1_frame():
    assert room_to_node1_frame(5.0, 7.0, 1.0, 2.0) == (-1.0, 4.0, -2.0, 5.0)


def test_exact_echoes_give_walls_within_2_cm():
    m = _ideal(_sweeps(), POSES)
    for est, true in zip(m.walls_m, WALLS, strict=True):
        assert abs(est - true) < 0.02
    assert m.quality == MapQuality.NONE
    assert m.width_m == pytest.approx(5.1, abs=0.04)


def test_noisy_echoes_with_floor_ceiling_and_furniture_within_15_cm():
    furniture = (Scatterer(1.0, -1.5, 0.6), Scatterer(-0.5, -4.0, 0.5), Scatterer(3.0, -5.5, 0.4))
    m = _ideal(_sweeps(node_height_m=1.5, ceiling_height_m=2.4,
                                scatterers=furniture, range_sigma_m=0.05), POSES)
    for est, true in zip(m.walls_m, WALLS, strict=True):
        assert abs(est - true) < 0.15
    assert m.extras["vertical_rejected"] > 0  # floor/ceiling echoes were recognised


def test_floor_and_ceiling_echoes_stronger_than_walls_are_not_taken_for_walls():
    m = _ideal(_sweeps(node_height_m=1.5, ceiling_height_m=2.6,
                                vertical_reflectivity=3.0), POSES)
    for est, true in zip(m.walls_m, WALLS, strict=True):
        assert abs(est - true) < 0.1


def test_node_distances_and_sigma_are_reported_per_node():
    m = _ideal(_sweeps(range_sigma_m=0.03), POSES)
    truth = node_wall_distances(WALLS, POSES[1])
    for est, true in zip(m.wall_distances_m[2], truth, strict=True):
        assert abs(est - true) < 0.1
    assert all(0.0 < s < 0.5 for s in m.sigma_m)


def test_single_node_is_flagged_and_still_close():
    m = _ideal(_sweeps(poses=[POSES[0]]), [POSES[0]])
    assert MapQuality.SINGLE_NODE in m.quality
    for est, true in zip(m.walls_m, WALLS, strict=True):
        assert abs(est - true) < 0.05


def test_missing_sectors_are_flagged_degraded():
    sweeps = [se for se in _sweeps() if not (se.node_id == 1 and se.sector in (0, 1))]
    m = _ideal(sweeps, POSES)
    assert MapQuality.DEGRADED in m.quality
    assert abs(m.walls_m[1] - WALLS[1]) < 0.1  # node 2 still sees the right wall


def test_wall_nothing_sees_is_nan_and_flagged():
    # one node with only the sectors facing -x: no wall or corner echo places the right wall
    sweeps = [se for se in _sweeps(poses=[POSES[0]]) if se.sector in (3, 4, 5)]
    m = _ideal(sweeps, [POSES[0]])
    assert MapQuality.WALL_UNOBSERVED in m.quality
    assert math.isnan(m.walls_m[1])
    assert abs(m.walls_m[0] - WALLS[0]) < 0.05


@pytest.mark.parametrize("rtt", [math.nan, math.inf])
def test_non_finite_rtt_is_refused_naming_the_value(rtt):
    sweeps = _sweeps()
    bad = SectorEchoes(1, 0, 3, (Echo(3, rtt, 1e-10, 30.0, 1e-4 + 0j, EchoFlags.NONE),),
                       -140.0)
    sweeps = [se for se in sweeps if not (se.node_id == 1 and se.sector == 3)] + [bad]
    with pytest.raises(EstimatorError, match="RTT"):
        estimate_robust(sweeps, POSES)


def test_clearly_negative_rtt_is_dropped_and_the_map_flagged_degraded():
    sweeps = _sweeps()
    se = next(s for s in sweeps if s.node_id == 1 and s.sector == 3)
    bad = Echo(3, -50e-9, 1e-10, 30.0, 1e-3 + 0j, EchoFlags.NONE)
    sweeps = [s for s in sweeps if s is not se] + [
        SectorEchoes(1, 0, 3, (bad,) + se.echoes, se.noise_floor_db, se.flags)]
    m = _ideal(sweeps, POSES)
    assert MapQuality.DEGRADED in m.quality
    assert any("-5e-08" in n for n in m.extras["notes"])
    for est, true in zip(m.walls_m, WALLS, strict=True):
        assert abs(est - true) < 0.02


@pytest.mark.parametrize("poses, match", [
    ([NodePose(1, 0.0, 0.0), NodePose(2, 0.0, 0.01)], "impossible"),
    ([NodePose(1, 0.5, 0.0), NodePose(2, 2.0, 0.0)], "origin"),
    ([NodePose(1, 0.0, 0.0), NodePose(2, math.nan, 0.0)], "finite"),
])
def test_impossible_poses_are_refused(poses, match):
    with pytest.raises(EstimatorError, match=match):
        estimate_robust(_sweeps(), poses)


def test_echoes_from_a_node_without_pose_are_refused():
    with pytest.raises(EstimatorError, match="no pose"):
        estimate_robust(_sweeps(), [POSES[0]])


def test_no_echo_at_all_is_an_error():
    empty = [SectorEchoes(1, 0, s, (), -140.0) for s in range(8)]
    with pytest.raises(EstimatorError):
        estimate_robust(empty, [POSES[0]])


def test_rotated_second_node_is_handled():
    poses = [NodePose(1, 0.0, 0.0), NodePose(2, 2.0, -3.5, heading_deg=90.0)]
    m = _ideal(_sweeps(poses=poses), poses)
    for est, true in zip(m.walls_m, WALLS, strict=True):
        assert abs(est - true) < 0.05


def test_leakage_residue_just_below_zero_delay_is_ignored_and_noted():
    sweeps = _sweeps()
    se = next(s for s in sweeps if s.node_id == 1 and s.sector == 3)
    residue = Echo(3, -2e-9, 1e-10, 30.0, 1e-3 + 0j, EchoFlags.NONE)
    sweeps = [s for s in sweeps if s is not se] + [
        SectorEchoes(1, 0, 3, (residue,) + se.echoes, se.noise_floor_db, se.flags)]
    m = _ideal(sweeps, POSES)
    assert any("leakage-residue" in n for n in m.extras["notes"])
    for est, true in zip(m.walls_m, WALLS, strict=True):
        assert abs(est - true) < 0.02


def test_sector_from_a_bad_capture_is_not_used_and_the_map_flagged():
    sweeps = _sweeps()
    se = next(s for s in sweeps if s.node_id == 1 and s.sector == 0)
    # a bad capture whose echo would put the right wall 2 m too far
    bogus = SectorEchoes(1, 0, 0, (Echo(0, 2 * 5.9 / 299_792_458.0, 1e-10, 40.0, 1e-2 + 0j,
                                        EchoFlags.STRONGEST | EchoFlags.BAD_CAPTURE),),
                         se.noise_floor_db, EchoFlags.BAD_CAPTURE)
    sweeps = [s for s in sweeps if s is not se] + [bogus]
    m = _ideal(sweeps, POSES)
    assert MapQuality.DEGRADED in m.quality
    assert any("bad capture" in n for n in m.extras["notes"])
    assert abs(m.walls_m[1] - WALLS[1]) < 0.05



def test_walls_at_the_ceiling_echo_range_stand_out_above_its_quietest_sectors():
    # after a measured case: a node 2.0 m from two walls and 2.0 m below the ceiling; the walls'
    # echoes (sectors 2, 4) and their beam edges (1, 3) join the ceiling echo's range
    # cluster in 6 of 8 sectors, so the cluster's median is no longer the ceiling's level
    c = 299_792_458.0
    power_db = {1: -58.0, 2: -49.0, 3: -55.0, 4: -51.0, 5: -60.0, 6: -63.0}
    ranges_m = {1: 2.04, 2: 2.08, 3: 2.20, 4: 2.02, 5: 2.11, 6: 2.22}
    sweep = []
    for s in range(8):
        echoes = ()
        if s in power_db:
            echoes = (Echo(0, 2 * ranges_m[s] / c, 1e-10, 30.0,
                           10 ** (power_db[s] / 20) + 0j),)
        sweep.append(SectorEchoes(1, 0, s, echoes, -140.0))
    index, by_id, _, _ = index_echoes(sweep, [POSES[0]])
    t = build_table(index, by_id, companion_pull=False)
    vertical = {int(s): bool(v) for s, v in zip(t.sector, t.vertical, strict=True)}
    # the two walls stand 12-14 dB above the quietest sector's ceiling echo (-63 dB)
    assert not vertical[2] and not vertical[4]
    # echoes within 6 dB of the quietest are the ceiling's
    assert vertical[5] and vertical[6]


def test_companion_pull_moves_far_walls_earlier_by_at_most_8_cm_and_near_walls_not():
    # with floor and ceiling seen, every echo is taken as pulled late by its unresolved
    # wall+floor / wall+ceiling companions: 1.5 cm per metre beyond 1 m, at most 8 cm
    kw = {"node_height_m": 1.5, "ceiling_height_m": 2.8}
    ideal = _ideal(_sweeps(**kw), POSES)
    pulled = estimate_robust(_sweeps(**kw), POSES)
    d_ideal = ideal.wall_distances_m[1]
    d_pulled = pulled.wall_distances_m[1]
    # every wall is 1.9-6.5 m from at least one node: each moves 1-8.5 cm earlier, never
    # later and never beyond the 8 cm cap
    for di, dp in zip(d_ideal, d_pulled, strict=True):
        assert 0.01 < di - dp < 0.085


def test_late_echoes_in_beam_edge_sectors_do_not_pull_the_wall():
    # sectors 45° off a wall's normal see it only at their beam edge (-12 dB), behind the
    # oblique paths they face; echoes there 0.35 m behind the wall (node 1's right wall at
    # 3.9 m, seen by sectors 1 and 7) must not move the wall, fitted from sector 0
    c = 299_792_458.0
    sweeps = _sweeps()
    out = []
    for se in sweeps:
        if se.node_id == 1 and se.sector in (1, 7):
            late = Echo(0, 2 * 4.25 / c, 1e-10, 30.0, 10 ** (-58 / 20) + 0j)
            se = SectorEchoes(se.node_id, se.sweep_id, se.sector,
                              tuple(sorted(se.echoes + (late,), key=lambda e: e.rtt_s)),
                              se.noise_floor_db, se.flags)
        out.append(se)
    m = _ideal(out, POSES)
    assert abs(m.walls_m[1] - WALLS[1]) < 0.03

