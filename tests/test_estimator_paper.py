"""The paper's method: one test per equation with hand-computed numbers, the constraints,
and the twelve readings per wall.

Room inputs come from the tests' own image-source generator (``estimator_image_sources``),
and expected walls from the paper's equations and the known input: by hand where the
numbers are few, else from ``estimator_paper_reference`` (the paper's text written again
for the tests, independent of ``sectormap.estimator.paper`` and ``.geometry``). The method's
own arithmetic is compared to 1e-9 m.
"""

from __future__ import annotations

import math

import estimator_image_sources as isrc
import estimator_paper_reference as ref
import pytest

from sectormap.dsp.types import Echo, EchoFlags, SectorEchoes
from sectormap.estimator.errors import EstimatorError
from sectormap.estimator.paper import (
    corner_correction,
    corner_readings_m,
    estimate_paper,
    radar_readings_m,
    rtt_interval_m,
    rtt_to_distance_m,
)
from sectormap.estimator.types import MapQuality, NodePose

C = 299_792_458.0
BW = 100e6
ARITH_M = 1e-9  # floating-point arithmetic of a few operations on metre-sized numbers


def test_eq1_corner_correction_rises_linearly_to_one_at_7_5_m():
    assert corner_correction(0.0) == pytest.approx(0.75)
    assert corner_correction(3.0) == pytest.approx(0.85)  # 0.75 + 3/30
    assert corner_correction(7.5) == pytest.approx(1.0)  # 0.75 + 7.5/30
    assert corner_correction(9.0) == 1.0


def test_eq2_rtt_of_20_ns_is_2_998_m():
    assert rtt_to_distance_m(20e-9) == pytest.approx(2.99792458, abs=1e-9)


def test_eq3_interval_of_20_ns_at_100_mhz_is_3_to_4_5_m():
    lo, hi = rtt_interval_m(20e-9, BW)
    assert lo == pytest.approx(2.9979, abs=1e-4)
    assert hi == pytest.approx(4.4969, abs=1e-4)  # c/2 · 30 ns, the paper's example


def test_eq4_radar_readings_are_the_interval_ends():
    d1, d3 = radar_readings_m(40e-9, BW)
    assert d1 == pytest.approx(5.99585, abs=1e-5)
    assert d3 == pytest.approx(7.49481, abs=1e-5)


def test_eq5_corner_readings_use_sqrt2_over_2_and_cp():
    # RTT 40 ns: d = 5.99585 m, Cp = 0.75 + 5.99585/30 = 0.949862
    d5, d9 = corner_readings_m(40e-9, BW)
    assert d5 == pytest.approx(5.99585 * 0.70710678 * 0.949862, abs=1e-4)  # 4.02714
    # (c/2)(RTT·Cp + 1/BW)·√2/2 = 149.896229 · (37.99447 ns + 10 ns) · 0.70710678
    assert d9 == pytest.approx(149896229.0 * (40e-9 * 0.949862 + 10e-9) * 0.70710678, abs=1e-4)
    assert d9 == pytest.approx(5.0870, abs=1e-3)


def _se(node: int, sector: int, rtt_s: float | None, zero: bool = False) -> SectorEchoes:
    echoes = () if rtt_s is None else (Echo(sector, rtt_s, 1e-9, 30.0, 1e-3 + 0j,
                                            EchoFlags.STRONGEST),)
    return SectorEchoes(node, 0, sector, echoes, -140.0,
                        EchoFlags.ZERO_DELAY_MAX if zero else EchoFlags.NONE)


def test_single_node_wall_is_mean_of_its_six_readings():
    # node 1 only, every sector's strongest echo at 20 ns: radar 2.998/4.497, corners
    # 2.997925·0.707107·0.849931 = 1.801728 and
    # 149.896229e6·(20e-9·0.849931 + 10e-9)·0.707107 = 2.861655
    sweep = [_se(1, s, 20e-9) for s in range(8)]
    m = estimate_paper(sweep, [NodePose(1, 0.0, 0.0)])
    expected = (2.997925 + 4.496887 + 2 * 1.801728 + 2 * 2.861655) / 6.0  # 2.803596
    assert m.walls_m[1] == pytest.approx(expected, abs=1e-5)  # right wall
    assert m.walls_m[0] == pytest.approx(-expected, abs=1e-5)
    assert MapQuality.SINGLE_NODE in m.quality
    assert sum(1 for r in m.extras["readings"] if r["wall"] == 1) == 6


def test_two_nodes_give_twelve_readings_per_wall():
    poses = [NodePose(1, 0.0, 0.0), NodePose(2, 1.0, 0.5)]
    sweep = [_se(n, s, 30e-9) for n in (1, 2) for s in range(8)]
    m = estimate_paper(sweep, poses)
    for wall in range(4):
        assert sum(1 for r in m.extras["readings"] if r["wall"] == wall) == 12


def test_constraint_2_drops_readings_that_put_a_wall_between_the_nodes():
    # node 2 is 5 m to the right; a 20 ns reading from node 1 (3-4.5 m) would put the
    # right wall between the nodes: all of node 1's right-wall readings are discarded, and
    # likewise all of node 2's left-wall readings (10 ns: 1.5-3 m to its left, x = 2-3.5 m)
    poses = [NodePose(1, 0.0, 0.0), NodePose(2, 5.0, 0.0)]
    sweep = [_se(1, s, 20e-9) for s in range(8)] + [_se(2, s, 10e-9) for s in range(8)]
    m = estimate_paper(sweep, poses)
    readings = m.extras["readings"]
    assert all(r["rejected"] == "constraint 2" for r in readings
               if r["wall"] == 1 and r["node_id"] == 1)
    assert all(r["rejected"] == "constraint 2" for r in readings
               if r["wall"] == 0 and r["node_id"] == 2)
    # node 2's six right-wall readings, by hand from RTT = 10 ns (d = 1.498962 m):
    # eq. 4: 1.498962, 2.997925; eq. 5 (Cp = 0.75 + 1.498962/30 = 0.799965), twice:
    # 1.498962·0.707107·0.799965 = 0.847904 and 149896229·(10 ns·0.799965 + 10 ns)·0.707107
    # = 1.907831. Right wall at 5 m + their mean.
    d = (1.498962, 2.997925, 0.847904, 0.847904, 1.907831, 1.907831)
    assert m.walls_m[1] == pytest.approx(5.0 + sum(d) / 6, abs=1e-5)  # 6.668061
    # node 1's six left-wall readings (20 ns, as in test_single_node_wall_...): 2.99792,
    # 4.496887, 1.801728 twice, 2.861655 twice: mean 2.803596
    assert m.walls_m[0] == pytest.approx(-2.803596, abs=1e-5)


def test_constraint_1_keeps_only_corner_readings_between_0_25_and_1_5_m():
    # node 1 with max energy at 0 ns in sectors 0 (right), 2 (top) and 1 (between): it is
    # in the right/top corner; its readings of those walls must be in [0.25, 1.5] m
    sweep = [_se(1, s, 0.0, zero=True) for s in (0, 1, 2)]
    sweep += [_se(1, s, 30e-9) for s in (3, 4, 5, 6, 7)]
    m = estimate_paper(sweep, [NodePose(1, 0.0, 0.0)])
    assert m.extras["corners_occupied"][1] == [0]
    right = [r for r in m.extras["readings"] if r["wall"] == 1]
    for r in right:
        ok = 0.25 <= r["distance_m"] <= 1.5
        assert (r["rejected"] == "") == ok, r
    # right-wall readings, by hand: sector 0 (0 ns) radar 0 (rejected) and 1.49896 (kept);
    # corner sector 1 (0 ns): 0 (rejected) and c/2·(0·Cp + 10 ns)·√2/2 = 1.05993 (kept);
    # corner sector 7 (30 ns, d = 4.49689, Cp = 0.89990): 4.49689·0.70711·0.89990 = 2.86147
    # and 149896229·(30 ns·0.89990 + 10 ns)·0.70711 = 3.92140, both > 1.5 m: rejected
    kept = sorted(r["distance_m"] for r in right if not r["rejected"])
    assert kept == pytest.approx([1.05993, 1.49896], abs=1e-5)
    assert m.walls_m[1] == pytest.approx((1.05993 + 1.49896) / 2, abs=1e-5)


def _ref_check(sweep, poses):
    """The estimator's walls and surviving readings against the paper reference."""
    m = estimate_paper(sweep, poses)
    expected, readings = ref.paper_estimate(sweep, poses, BW)
    assert m.walls_m == pytest.approx(expected, abs=ARITH_M, nan_ok=True)
    for w, name in enumerate(ref.WALLS):
        got = sorted(r["coordinate_m"] for r in m.extras["readings"]
                     if r["wall"] == w and not r["rejected"])
        want = sorted(r.coordinate_m for r in readings if r.wall == name and r.kept)
        assert got == pytest.approx(want, abs=ARITH_M), name
    return m, readings


def test_paper_method_on_an_ideal_centred_node_by_hand():
    # one node at the centre of a 4 m x 4 m room, exact echoes. Orthogonal sectors: the wall
    # at 2 m (13.3426 ns), eq. 4: 2.0 and 3.498962 m. Corner sectors: the corner echo at
    # 2√2 = 2.828427 m on boresight (|Γ|² / 5.657 m path = 0.0442) beats the walls at their
    # beam edge (|Γ| · 0.25 / 4 m = 0.0313); eq. 5 with Cp = 0.75 + 2.828427/30 = 0.844281:
    # 2.828427·0.707107·0.844281 = 1.688562 and (2.828427·0.844281 + 1.498962)·0.707107
    # = 2.748492. Wall: (2.0 + 3.498962 + 2·1.688562 + 2·2.748492)/6 = 2.395512 m: the
    # method reads the 4 m room as 4.79 m (+20 %) even from perfect echoes.
    pose = NodePose(1, 0.0, 0.0)
    sweep = isrc.node_sweep((-2.0, 2.0, -2.0, 2.0), pose)
    m, _ = _ref_check(sweep, [pose])
    assert m.walls_m == pytest.approx((-2.395512, 2.395512, -2.395512, 2.395512), abs=1e-5)


def test_constraint_1_on_a_node_in_a_corner_keeps_1_5_m_and_1_06_m_by_hand():
    # one node 0.5 m from the left and top walls (room x -0.5..3.5, y -4.5..0.5), RTTs
    # floor-binned to 10 ns: left, top and the corner (0.707 m) all in the 0 ns tap, so
    # sectors 4, 2 and 3 have their maximum at 0 ns: the node is in the left/top corner.
    # Its left-wall readings: sector 4 (0 ns) eq. 4: 0 (rejected, < 0.25 m) and 1.498962;
    # sector 3 (0 ns) eq. 5: 0 (rejected) and 1.059926; sector 5, whose strongest echo is
    # the left wall at its beam edge (0.5 m, 0 ns), the same: 0 and 1.059926. Wall at
    # -(1.498962 + 2·1.059926)/3 = -1.206272 m: 0.71 m off, whatever the true 0.5 m.
    pose = NodePose(1, 0.0, 0.0)
    sweep = isrc.node_sweep((-0.5, 3.5, -4.5, 0.5), pose, rtt_binning="floor")
    m, _ = _ref_check(sweep, [pose])
    assert m.extras["corners_occupied"][1] == [1]  # CORNERS order: (x_left, y_top)
    assert m.walls_m[0] == pytest.approx(-1.206272, abs=1e-6)
    assert m.walls_m[3] == pytest.approx(1.206272, abs=1e-6)


@pytest.mark.parametrize("heading2", [0.0, 90.0, 180.0, 270.0])
def test_paper_method_on_a_floor_binned_room_follows_its_equations(heading2):
    # two nodes, node 2 at any wall-aligned heading (at 90° its right-facing sector is 6):
    # the estimator's readings and walls are those of the paper reference on the same
    # echoes, with floor and ceiling echoes present
    walls = (-2.0, 3.1, -5.5, 1.8)
    poses = [NodePose(1, 0.0, 0.0), NodePose(2, 1.0, -2.5, heading2)]
    sweep = isrc.sweeps(walls, poses, rtt_binning="floor", node_height_m=1.5,
                        ceiling_height_m=2.4)
    m, _ = _ref_check(sweep, poses)
    # Where the paper's c/2B = 1.5 m resolution is a bound: floor binning puts each RTT in
    # the tap at or below the true delay, so eq. (4)'s two readings of the orthogonal
    # sector, RTT and RTT + 1/BW, bracket the true distance whenever that sector's
    # strongest echo is the wall (here it always is: the floor and ceiling echoes, at the
    # -20 dB elevation floor, stay >= 6.2 dB below each facing wall's echo). That is the
    # only place the 1.5 m interval holds: the corner readings (eq. 5, √2/2·Cp) assume the
    # node is equidistant from both walls of the corner and have no such bound (node 1 is
    # 3.1 m from the right and 1.8 m from the top wall), so the mean of the twelve has none
    # either; its value is checked against the reference above instead.
    for p in poses:
        true_d = isrc.wall_distances(walls, p)
        for w in range(4):
            lo, hi = sorted(r["distance_m"] for r in m.extras["readings"]
                            if r["node_id"] == p.node_id and r["wall"] == w
                            and r["equation"] == "4")
            assert hi - lo == pytest.approx(C / (2 * BW), abs=ARITH_M)
            assert lo <= true_d[w] < hi, (p.node_id, w, lo, true_d[w], hi)


@pytest.mark.parametrize("heading, facing", [
    # (left, right, bottom, top) facing sectors by hand: sector k points at heading + 45°·k
    (0.0, (4, 0, 6, 2)), (90.0, (2, 6, 4, 0)), (180.0, (0, 4, 2, 6)), (270.0, (6, 2, 0, 4)),
])
def test_the_orthogonal_sector_follows_the_heading(heading, facing):
    # node 2 at (1.0, -0.5), 1.3 / 2.1 / 0.9 / 2.9 m from the left / right / bottom / top
    # walls; one echo per wall in the sector facing it, the corner sectors empty. Eq. (4)
    # alone: each wall at distance d + c/(4 BW) = d + 0.749481 m (the mean of d and
    # d + 1.498962), i.e. x = 1.0 - 2.049481, 1.0 + 2.849481, y = -0.5 - 1.649481,
    # -0.5 + 3.649481. A sector or sign error reads another wall's echo.
    pose = NodePose(2, 1.0, -0.5, heading)
    dist = (1.3, 2.1, 0.9, 2.9)
    rtt = dict(zip(facing, (2 * d / C for d in dist), strict=True))
    sweep = [_se(2, s, rtt.get(s)) for s in range(8)]
    m = estimate_paper(sweep, [pose])
    assert m.walls_m == pytest.approx((-1.049481, 3.849481, -2.149481, 3.149481), abs=1e-6)


def test_paper_method_refuses_headings_off_the_walls():
    poses = [NodePose(1, 0.0, 0.0), NodePose(2, 1.0, 1.0, heading_deg=30.0)]
    sweep = [_se(n, s, 20e-9) for n in (1, 2) for s in range(8)]
    with pytest.raises(EstimatorError, match="heading"):
        estimate_paper(sweep, poses)


def test_paper_method_rejects_nan_rtt_and_flags_negative_rtt():
    poses = [NodePose(1, 0.0, 0.0)]
    sweep = [_se(1, s, 20e-9) for s in range(7)] + [_se(1, 7, math.nan)]
    with pytest.raises(EstimatorError, match="RTT"):
        estimate_paper(sweep, poses)
    sweep = [_se(1, s, 20e-9) for s in range(7)] + [_se(1, 7, -40e-9)]
    m = estimate_paper(sweep, poses)
    assert MapQuality.DEGRADED in m.quality
    assert any("negative RTT" in n for n in m.extras["notes"])


def test_paper_method_flags_missing_sectors_and_unobserved_walls():
    # sectors 7, 0 and 1 (everything that sees the right wall) missing
    sweep = [_se(1, s, 20e-9) for s in (2, 3, 4, 5, 6)]
    m = estimate_paper(sweep, [NodePose(1, 0.0, 0.0)])
    assert MapQuality.DEGRADED in m.quality
    assert MapQuality.WALL_UNOBSERVED in m.quality
    assert math.isnan(m.walls_m[1])
