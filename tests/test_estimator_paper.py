"""The paper's method: one test per equation with hand-computed numbers, the constraints,
and the twelve readings per wall."""

from __future__ import annotations

import math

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
from sectormap.estimator.synthetic import synthetic_sweep
from sectormap.estimator.types import MapQuality, NodePose

C = 299_792_458.0
BW = 100e6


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
    # 2.998·0.7071·0.8499 = 1.8016 and 149.896e6·(20e-9·0.8499 + 10e-9)·0.7071 = 2.8615
    sweep = [_se(1, s, 20e-9) for s in range(8)]
    m = estimate_paper(sweep, [NodePose(1, 0.0, 0.0)])
    expected = (2.99792 + 4.49689 + 2 * 1.80164 + 2 * 2.86153) / 6.0
    assert m.walls_m[1] == pytest.approx(expected, abs=1e-3)  # right wall
    assert m.walls_m[0] == pytest.approx(-expected, abs=1e-3)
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
    # right wall between the nodes: all of node 1's right-wall readings are discarded
    poses = [NodePose(1, 0.0, 0.0), NodePose(2, 5.0, 0.0)]
    sweep = [_se(1, s, 20e-9) for s in range(8)] + [_se(2, s, 10e-9) for s in range(8)]
    m = estimate_paper(sweep, poses)
    right = [r for r in m.extras["readings"] if r["wall"] == 1]
    assert all(r["rejected"] == "constraint 2" for r in right if r["node_id"] == 1)
    kept = [r["coordinate_m"] for r in right if not r["rejected"]]
    assert kept and min(kept) >= 5.0
    assert m.walls_m[1] == pytest.approx(sum(kept) / len(kept))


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
    # survivors: radar 1.499 (0 + 10 ns), corner sector 1: (0·Cp + 10 ns)·c/2·√2/2 = 1.0599;
    # sector 7 (30 ns): 4.497·0.7071·0.8999 = 2.861 → rejected, 1.499·... see below
    kept = sorted(r["distance_m"] for r in right if not r["rejected"])
    assert kept[:2] == pytest.approx([1.0599, 1.4990], abs=1e-3)


def test_paper_method_on_synthetic_room_with_floor_binning_is_within_a_resolution_cell():
    walls = (-2.0, 3.1, -5.5, 1.8)
    poses = [NodePose(1, 0.0, 0.0), NodePose(2, 1.0, -2.5)]
    sweep = []
    for p in poses:
        sweep += synthetic_sweep(walls, p, rtt_binning="floor")
    m = estimate_paper(sweep, poses)
    for est, true in zip(m.walls_m, walls, strict=True):
        assert abs(est - true) < 1.5  # c/2B: the method's own resolution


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
