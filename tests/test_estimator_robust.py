"""The robust joint estimator on geometric echo lists: accuracy in metres, rejection of
floor/ceiling and furniture echoes, degraded inputs flagged, bad inputs refused.

The echoes come from the tests' own image-source generator (``estimator_image_sources``),
not from ``sectormap.estimator.synthetic``: that one is built on the estimator's own
``expected_features`` / ``sector_gain_db``, so a sign or sector bug there would cancel out.

Tolerances:

* exact echoes (no range noise): at the true walls every residual is zero, so the fit
  returns them to the solver's tolerance; 1 mm (``EXACT_M``) is far above that and far
  below what any geometric error does (a wrong corner range, an echo put in the wrong
  sector or a sign: centimetres to metres);
* Gaussian range noise σ_r per echo: each wall is fitted from the echo of the sector
  facing it at each node (n = 2 nodes), so its error has σ ≤ σ_r/√n (corner echoes only
  add information); the bound is 4 σ_r/√n (a 4σ event: < 1e-4 per wall).
"""

from __future__ import annotations

import math

import estimator_image_sources as isrc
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
from sectormap.estimator.types import MapQuality, NodePose

C = 299_792_458.0
WALLS = (-1.2, 3.9, -6.5, 0.8)  # a 5.1 m x 7.3 m room in node 1's frame
POSES = [NodePose(1, 0.0, 0.0), NodePose(2, 2.0, -3.5)]
EXACT_M = 1e-3  # exact echoes: solver tolerance (see the module docstring)
# The stated σ has a 0.10 m model floor (docs/estimator.md: unresolved wall+floor paths of
# a band-limited receiver, which ideal echoes do not have)
MODEL_SIGMA_FLOOR_M = 0.10


def _ideal(echoes, poses):
    """The generated echo lists are an ideal detector's (exact path delays, no unresolved
    wall+floor companions), so the band-limited companion correction is off."""
    return estimate_robust(echoes, poses, companion_pull=False)


def _sweeps(walls=WALLS, poses=POSES, **kw):
    return isrc.sweeps(walls, poses, **kw)


def _errors(m, walls=WALLS) -> np.ndarray:
    return np.array(m.walls_m) - np.array(walls)


def _noise_bound(range_sigma_m: float, n_echoes: int = 2) -> float:
    """4σ of a wall fitted from ``n_echoes`` independent echoes of σ ``range_sigma_m``."""
    return 4.0 * range_sigma_m / math.sqrt(n_echoes)


# --- the estimator's geometry against hand-computed numbers ------------------------------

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


# --- sign and sector conventions, end to end --------------------------------------------

# (left, right, bottom, top) facing sectors by hand: sector k points at heading + 45°·k
FACING = {0.0: (4, 0, 6, 2), 90.0: (2, 6, 4, 0), 180.0: (0, 4, 2, 6), 270.0: (6, 2, 0, 4)}


@pytest.mark.parametrize("heading", sorted(FACING))
def test_a_lone_echo_in_each_facing_sector_places_the_wall_it_faces(heading):
    # hand-made input, no generator: node 2 at (1.0, -0.5) is 1.3 / 2.1 / 0.9 / 2.9 m from
    # the left / right / bottom / top walls, so the walls are at x = -0.3, 3.1, y = -1.4,
    # 2.4; one echo per wall, in the sector that faces it at this heading (e.g. heading
    # 90°: the right wall in sector 6). A sector or sign error swaps or mirrors walls.
    pose = NodePose(2, 1.0, -0.5, heading)
    dist = (1.3, 2.1, 0.9, 2.9)
    rtt = {s: 2 * d / C for s, d in zip(FACING[heading], dist, strict=True)}
    sweep = [SectorEchoes(2, 0, s, (Echo(s, rtt[s], 0.0, 40.0, 1e-3 + 0j,
                                         EchoFlags.STRONGEST),) if s in rtt else (), -145.0)
             for s in range(8)]
    m = _ideal(sweep, [pose])
    assert m.walls_m == pytest.approx((-0.3, 3.1, -1.4, 2.4), abs=EXACT_M)


@pytest.mark.parametrize("heading", [0.0, 90.0, 180.0, 270.0, 45.0, 135.0])
def test_one_node_at_any_heading_places_the_walls_from_its_image_sources(heading):
    # an asymmetric room seen by one off-centre node: a mirrored axis, a rotated sector
    # index or a wrong corner azimuth moves walls by metres; exact echoes: solver tolerance
    pose = NodePose(2, 2.0, -3.5, heading)
    m = _ideal(_sweeps(poses=[pose]), [pose])
    assert MapQuality.SINGLE_NODE in m.quality
    assert np.all(np.abs(_errors(m)) < EXACT_M)


def test_a_wall_only_a_corner_echo_sees_is_placed_at_the_horizontal_corner_distance():
    # node 1 in walls (-2.5, 3.0, -4.0, 2.0) with sectors 1, 2, 3 missing: no sector left
    # faces the top wall (sector 0 sees its normal at -20 dB). The right/top corner
    # (3, 2) at √13 = 3.6056 m, azimuth 33.7°, is in sector 0 (-6.8 dB); the left/top corner
    # (-2.5, 2) at √10.25 = 3.2016 m, azimuth 141.3°, in sector 4 (-8.9 dB). With the right
    # wall at 3 m and the left at 2.5 m these give the top wall at √(13 - 9) = √(10.25 - 6.25)
    # = 2.0 m. Taking the corner range as d/cos 45° instead would not.
    walls = (-2.5, 3.0, -4.0, 2.0)
    pose = NodePose(1, 0.0, 0.0)
    sweep = isrc.node_sweep(walls, pose, sectors=(0, 4, 5, 6, 7))
    m = _ideal(sweep, [pose])
    assert any("wall 3: only corner echoes" in n for n in m.extras["notes"])
    assert np.all(np.abs(_errors(m, walls)) < EXACT_M)


# --- accuracy ---------------------------------------------------------------------------

def test_exact_echoes_give_walls_to_a_millimetre():
    m = _ideal(_sweeps(), POSES)
    assert np.all(np.abs(_errors(m)) < EXACT_M)
    assert m.quality == MapQuality.NONE
    assert m.width_m == pytest.approx(5.1, abs=2 * EXACT_M)
    assert m.length_m == pytest.approx(7.3, abs=2 * EXACT_M)


def test_rotated_second_node_is_handled():
    poses = [NodePose(1, 0.0, 0.0), NodePose(2, 2.0, -3.5, heading_deg=90.0)]
    m = _ideal(_sweeps(poses=poses), poses)
    assert np.all(np.abs(_errors(m)) < EXACT_M)


# Furniture for the noisy test: a table between the nodes and two pieces more than 1 m in
# front of every wall; each stands >= 0.8 m in range from every wall and corner echo in the
# sectors that see it (checked below), i.e. beyond the estimator's 3σ association gate
# (σ = 0.10 m + 0.03 m/m: 0.6-0.8 m at 3-5 m).
FURNITURE_CLEAR = (isrc.Scatterer(1.0, -1.5, 0.6), isrc.Scatterer(1.2, -5.0, 0.5),
                   isrc.Scatterer(2.6, -0.5, 0.4))


def _min_separation_from_walls_and_corners(scatterers) -> float:
    sep = math.inf
    for p in POSES:
        arr = isrc.image_sources(WALLS, p, scatterers=scatterers)
        for s in range(8):
            rep = [a for a, _ in isrc.reported(arr, p, s)]
            for f in (a for a in rep if a.kind == "scatterer"):
                for w in (a for a in rep if a.kind in ("wall", "corner")):
                    sep = min(sep, abs(f.range_m - w.range_m))
    return sep


def test_noisy_echoes_with_floor_ceiling_and_furniture_within_their_noise():
    assert _min_separation_from_walls_and_corners(FURNITURE_CLEAR) >= 0.8
    sigma_r = 0.05
    m = _ideal(_sweeps(node_height_m=1.5, ceiling_height_m=2.4, scatterers=FURNITURE_CLEAR,
                       range_sigma_m=sigma_r), POSES)
    err = np.abs(_errors(m))
    assert np.all(err < _noise_bound(sigma_r))  # 0.14 m: 4 σ_r/√2
    sigma = np.array(m.sigma_m)
    assert np.all(err < 3 * sigma)
    # σ is plausible: not below the ideal wall σ σ_r/√2 = 3.5 cm (not overconfident), not
    # 10x above it (it is ~4x: the 0.10 m + 0.03 m/m model floor is for band-limited echoes)
    assert np.all(sigma >= sigma_r / math.sqrt(2))
    assert np.all(sigma < 10 * sigma_r / math.sqrt(2))
    assert m.extras["vertical_rejected"] >= 2 * 8 * 2  # every floor and ceiling echo


def test_furniture_in_front_of_a_wall_does_not_take_its_place():
    # a cabinet 0.7 m in front of the left wall and one 0.9 m from the right and 1.0 m
    # from the bottom wall, inside the 3σ gate of those walls' echoes: the fit is pulled
    # toward them (docs: "What falls short"), but the wall must stay nearer its true place
    # than the furniture: error < half the nearest furniture-to-wall distance, 0.35 m
    # (measured worst over these 10 seeds: 0.28 m, the left wall)
    furniture = (isrc.Scatterer(1.0, -1.5, 0.6), isrc.Scatterer(-0.5, -4.0, 0.5),
                 isrc.Scatterer(3.0, -5.5, 0.4))
    worst = 0.0
    for seed in range(10):
        m = _ideal(_sweeps(node_height_m=1.5, ceiling_height_m=2.4, scatterers=furniture,
                           range_sigma_m=0.05, seed=seed), POSES)
        worst = max(worst, float(np.max(np.abs(_errors(m)))))
    assert worst < 0.35


def test_floor_and_ceiling_echoes_are_marked_and_walls_facing_sectors_kept():
    # node height 1.5 m, ceiling 2.4 m: floor at 1.5 m and ceiling at 0.9 m in all 16
    # sectors; node 1's left wall (1.2 m) and top wall (0.8 m) are within the 0.25 m
    # cluster tolerance of them but 19-27 dB stronger in their facing sectors
    sweep = _sweeps(node_height_m=1.5, ceiling_height_m=2.4)
    index, by_id, _, _ = index_echoes(sweep, POSES)
    t = build_table(index, by_id, companion_pull=False)
    for i in range(len(t)):
        r = float(t.range_m[i])
        if min(abs(r - 1.5), abs(r - 0.9)) < 1e-9:
            assert t.vertical[i], (t.node[i], t.sector[i], r)
    facing = {(p.node_id, s, round(d, 6)) for p in POSES
              for s, d in zip(FACING[0.0], isrc.wall_distances(WALLS, p), strict=True)}
    for i in range(len(t)):
        key = (int(t.node[i]), int(t.sector[i]), round(float(t.range_m[i]), 6))
        if key in facing:
            assert not t.vertical[i], key


def test_floor_and_ceiling_echoes_stronger_than_walls_are_not_taken_for_walls():
    # |Γ| = 3 (unphysical, > 1): floor and ceiling 15 dB above a real floor's; exact echoes
    m = _ideal(_sweeps(node_height_m=1.5, ceiling_height_m=2.6, floor_reflectivity=3.0),
               POSES)
    assert np.all(np.abs(_errors(m)) < EXACT_M)


def test_node_distances_and_sigma_are_reported_per_node():
    sigma_r = 0.03
    m = _ideal(_sweeps(range_sigma_m=sigma_r), POSES)
    for n, pose in ((1, POSES[0]), (2, POSES[1])):
        truth = isrc.wall_distances(WALLS, pose)
        err = np.abs(np.array(m.wall_distances_m[n]) - np.array(truth))
        assert np.all(err < _noise_bound(sigma_r))  # 8.5 cm
    # the stated σ: its documented 0.10 m model floor, plus a fit σ well below 0.5 m
    assert all(MODEL_SIGMA_FLOOR_M <= s < 0.5 for s in m.sigma_m)


def test_stated_sigma_covers_the_error_when_the_echo_noise_dominates():
    # 30 cm per-echo noise (beyond the 0.10 m + 0.03 m/m model σ): the stated σ must grow
    # with it. Over 30 seeds x 4 walls a Gaussian error with honest σ has 68 % / 95 % within
    # 1σ / 2σ; allow 3 binomial standard deviations (4.3 % / 2.0 %) below that.
    errs, sigmas = [], []
    for seed in range(30):
        m = _ideal(_sweeps(range_sigma_m=0.3, seed=seed), POSES)
        errs.append(np.abs(_errors(m)))
        sigmas.append(m.sigma_m)
    z = np.array(errs) / np.array(sigmas)
    assert np.mean(z < 1.0) >= 0.68 - 3 * 0.043
    assert np.mean(z < 2.0) >= 0.95 - 3 * 0.020
    # and not 10x too large: ideal wall σ 0.3/√2 = 0.21 m
    assert np.max(sigmas) < 10 * 0.3 / math.sqrt(2)


@pytest.mark.xfail(strict=True, reason=(
    "estimator bug: with honest per-echo noise (5 cm, stated as σ) the wall's own echoes in "
    "the two beam-edge sectors (45° off its normal, -12 dB) miss robust.EDGE_CLAIM_SIGMA "
    "(0.05σ ≈ 1 cm) and are associated with the neighbouring corners in _associate, whose "
    "predicted range hypot(da, db) is longer: the fit pulls every wall inward by 1-2.7 cm "
    "(mean over 60 seeds: +0.011, -0.019, +0.010, -0.027 m; 3-7 standard errors)"))
def test_noisy_echoes_give_unbiased_walls():
    # deterministic reproducer of the cause: exact echoes, but node 1's right-wall echo in
    # its beam-edge sector 1 (3.9 m) moved 3 cm later: it is then fitted as the right/top
    # corner (predicted 3.98 m; observations_used 23 -> 24) and the right wall moves
    # *inward* by 2.8 mm; moved 3 cm earlier, inward by 6.1 mm; within 1 cm (the claim):
    # nothing moves. Either sign of a wall echo's error pulls the walls inward.
    # 60 seeds of 5 cm Gaussian range noise: each wall's error has σ <= 0.05/√2 = 3.5 cm,
    # so its mean over 60 seeds has a standard error <= 4.6 mm; unbiased within 4 of them
    errs = np.array([_errors(_ideal(_sweeps(range_sigma_m=0.05, seed=seed), POSES))
                     for seed in range(60)])
    sem = 0.05 / math.sqrt(2) / math.sqrt(len(errs))
    assert np.all(np.abs(errs.mean(axis=0)) < 4 * sem), errs.mean(axis=0)


def test_single_node_is_flagged_and_still_exact():
    m = _ideal(_sweeps(poses=[POSES[0]]), [POSES[0]])
    assert MapQuality.SINGLE_NODE in m.quality
    assert np.all(np.abs(_errors(m)) < EXACT_M)


def test_missing_sectors_are_flagged_degraded():
    sweeps = [se for se in _sweeps() if not (se.node_id == 1 and se.sector in (0, 1))]
    m = _ideal(sweeps, POSES)
    assert MapQuality.DEGRADED in m.quality
    assert abs(m.walls_m[1] - WALLS[1]) < EXACT_M  # node 2 still sees the right wall


def test_wall_nothing_sees_is_nan_and_flagged():
    # one node with only the sectors facing -x: no wall or corner echo places the right wall
    sweeps = [se for se in _sweeps(poses=[POSES[0]]) if se.sector in (3, 4, 5)]
    m = _ideal(sweeps, [POSES[0]])
    assert MapQuality.WALL_UNOBSERVED in m.quality
    assert math.isnan(m.walls_m[1])
    assert abs(m.walls_m[0] - WALLS[0]) < EXACT_M


# --- bad and degraded inputs --------------------------------------------------------------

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
    assert np.all(np.abs(_errors(m)) < EXACT_M)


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


def test_leakage_residue_just_below_zero_delay_is_ignored_and_noted():
    sweeps = _sweeps()
    se = next(s for s in sweeps if s.node_id == 1 and s.sector == 3)
    residue = Echo(3, -2e-9, 1e-10, 30.0, 1e-3 + 0j, EchoFlags.NONE)
    sweeps = [s for s in sweeps if s is not se] + [
        SectorEchoes(1, 0, 3, (residue,) + se.echoes, se.noise_floor_db, se.flags)]
    m = _ideal(sweeps, POSES)
    assert any("leakage-residue" in n for n in m.extras["notes"])
    assert np.all(np.abs(_errors(m)) < EXACT_M)


def test_sector_from_a_bad_capture_is_not_used_and_the_map_flagged():
    sweeps = _sweeps()
    se = next(s for s in sweeps if s.node_id == 1 and s.sector == 0)
    # a bad capture whose echo would put the right wall 2 m too far
    bogus = SectorEchoes(1, 0, 0, (Echo(0, 2 * 5.9 / C, 1e-10, 40.0, 1e-2 + 0j,
                                        EchoFlags.STRONGEST | EchoFlags.BAD_CAPTURE),),
                         se.noise_floor_db, EchoFlags.BAD_CAPTURE)
    sweeps = [s for s in sweeps if s is not se] + [bogus]
    m = _ideal(sweeps, POSES)
    assert MapQuality.DEGRADED in m.quality
    assert any("bad capture" in n for n in m.extras["notes"])
    assert abs(m.walls_m[1] - WALLS[1]) < EXACT_M


def test_walls_at_the_ceiling_echo_range_stand_out_above_its_quietest_sectors():
    # after a measured case: a node 2.0 m from two walls and 2.0 m below the ceiling; the walls'
    # echoes (sectors 2, 4) and their beam edges (1, 3) join the ceiling echo's range
    # cluster in 6 of 8 sectors, so the cluster's median is no longer the ceiling's level
    power_db = {1: -58.0, 2: -49.0, 3: -55.0, 4: -51.0, 5: -60.0, 6: -63.0}
    ranges_m = {1: 2.04, 2: 2.08, 3: 2.20, 4: 2.02, 5: 2.11, 6: 2.22}
    sweep = []
    for s in range(8):
        echoes = ()
        if s in power_db:
            echoes = (Echo(0, 2 * ranges_m[s] / C, 1e-10, 30.0,
                           10 ** (power_db[s] / 20) + 0j),)
        sweep.append(SectorEchoes(1, 0, s, echoes, -140.0))
    index, by_id, _, _ = index_echoes(sweep, [POSES[0]])
    t = build_table(index, by_id, companion_pull=False)
    vertical = {int(s): bool(v) for s, v in zip(t.sector, t.vertical, strict=True)}
    # the two walls stand 12-14 dB above the quietest sector's ceiling echo (-63 dB)
    assert not vertical[2] and not vertical[4]
    # echoes within 6 dB of the quietest are the ceiling's
    assert vertical[5] and vertical[6]


def _companion_pull_m(r: float) -> float:
    """docs/estimator.md: every echo of a node that sees floor or ceiling echoes is moved
    earlier by min(0.015 (r - 1 m), 0.08 m)."""
    return min(0.015 * max(r - 1.0, 0.0), 0.08)


def test_companion_pull_moves_each_wall_by_the_documented_correction_of_its_echoes():
    # with floor and ceiling seen, every echo is taken as pulled late by its unresolved
    # companions and moved earlier by the documented correction at its range. Each wall is
    # fitted from the two nodes' facing echoes (and corners), so it moves by a weighted
    # mean: between the corrections at the two nodes' true distances to it (computed here
    # from the known room), e.g. the bottom wall between 0.030 m (node 2, 3.0 m) and the
    # 0.080 m cap (node 1, 6.5 m). 2 mm slack for the corners, corrected at their own ranges.
    kw = {"node_height_m": 1.5, "ceiling_height_m": 2.8}
    ideal = _ideal(_sweeps(**kw), POSES)
    pulled = estimate_robust(_sweeps(**kw), POSES)
    shift = np.array(ideal.wall_distances_m[1]) - np.array(pulled.wall_distances_m[1])
    for w in range(4):
        corr = [_companion_pull_m(isrc.wall_distances(WALLS, p)[w]) for p in POSES]
        assert min(corr) - 0.002 <= shift[w] <= max(corr) + 0.002, (w, shift[w], corr)


def test_late_echoes_in_beam_edge_sectors_do_not_pull_the_wall():
    # sectors 45° off a wall's normal see it only at their beam edge (-12 dB), behind the
    # oblique paths they face; echoes there 0.35 m behind the wall must not move the wall,
    # fitted from the facing sector. Node 2's right wall (1.9 m, facing sector 0): late
    # echoes at 2.25 m in its sectors 1 and 7, more than 1.2 m from every corner range of
    # node 2 (3.55 m, 4.70 m), so nothing else can take them: the wall stays exact. (Were
    # the beam-edge sectors fitted, the wall would move out by several cm: measured 7.5 cm
    # with the estimator's FIT_WALL_MIN_GAIN_DB at -13 dB.) At node 1 the same test (4.25 m
    # behind its right wall at 3.9 m) lands within the right/top corner's gate (3.98 m) and
    # is fitted as that corner: 1.6 cm, a corner association, not this test's subject.
    sweeps = _sweeps()
    out = []
    for se in sweeps:
        if se.node_id == 2 and se.sector in (1, 7):
            late = Echo(se.sector, 2 * 2.25 / C, 0.0, 30.0, 10 ** (-58 / 20) + 0j)
            se = SectorEchoes(se.node_id, se.sweep_id, se.sector,
                              tuple(sorted(se.echoes + (late,), key=lambda e: e.rtt_s)),
                              se.noise_floor_db, se.flags)
        out.append(se)
    m = _ideal(out, POSES)
    assert np.all(np.abs(_errors(m)) < EXACT_M)


def test_flutter_echoes_are_not_taken_for_walls():
    # the flutter echoes (node -> wall -> opposite wall -> node) at the room extent (5.1 m
    # along x, 7.3 m along y), from both normals of each axis. Taking one for a wall moves
    # that wall by 0.8 m or more (node 1's bottom wall at 6.5 m vs the 7.3 m flutter). The
    # refinement does not model flutter: a flutter echo inside a wall's or corner's 3σ gate
    # is fitted as one (measured: up to 3.3 cm on exact echoes), so the bound is the stated σ.
    m = _ideal(_sweeps(flutter=True), POSES)
    assert np.all(np.abs(_errors(m)) < np.array(m.sigma_m))
    assert np.all(np.abs(_errors(m)) < 0.8 / 2)


def test_a_heading_between_the_sectors_keeps_walls_within_their_stated_sigma():
    # heading 30°: every wall normal is 15° or 30° off a boresight. Measured: exact echoes
    # give up to 3.5 cm (node 2's bottom wall): the right/bottom corner echo at 3.55 m
    # reaches sector 5 at -13.3 dB, just below the estimator's -13 dB view of the corner,
    # so it is fitted as the bottom wall (3.0 m, 2.7σ) that sector views. Bound: the stated σ.
    poses = [NodePose(1, 0.0, 0.0), NodePose(2, 2.0, -3.5, 30.0)]
    m = _ideal(_sweeps(poses=poses), poses)
    assert np.all(np.abs(_errors(m)) < np.array(m.sigma_m))


def test_a_wall_only_one_node_sees_gets_a_wide_sigma_and_flags_the_map():
    # exact echoes plus, for node 1 only, a strong point scatterer 1.0 m in front of the
    # bottom wall on its normal (a metal cabinet's face): node 1 alone sees it, node 2 sees
    # the real wall. A wall off by more than 0.5 m must come with σ >= 0.3 m (the single-view
    # σ: the depth of a piece standing against a wall) and the map flagged AMBIGUOUS; a wall
    # within 0.5 m must be within 3σ. (Measured: the bottom wall lands 0.81 m inward, between
    # the cabinet and the wall, σ 0.37 m, flagged: not yet at the real wall.)
    cabinet = (isrc.Scatterer(0.0, WALLS[2] + 1.0, 3.0),)
    sweeps = [se for se in _sweeps(scatterers=cabinet) if se.node_id == 1]
    sweeps += [se for se in _sweeps() if se.node_id == 2]
    m = _ideal(sweeps, POSES)
    err = np.abs(_errors(m))
    for w in range(4):
        if err[w] > 0.5:
            assert m.sigma_m[w] >= 0.3, (w, err[w], m.sigma_m[w])
            assert MapQuality.AMBIGUOUS in m.quality
        else:
            assert err[w] < 3 * m.sigma_m[w], (w, err[w], m.sigma_m[w])


def test_a_wall_echo_behind_a_cabinet_is_not_explained_by_a_corner_its_sector_faces_away_from():
    """Office, full chain, pair 20 of the seeds from 5000: both nodes see the dihedral of a
    metal cabinet's face and the wall it stands against, 10-30° off the bottom wall's
    normal and 12 dB stronger than the brick wall 2.6 m behind it, and the robust choice
    puts the bottom wall at the cabinet. Node 2's sector facing the wall has the brick
    wall's echo at boresight; the fitted room's corner at that range lies 46° off that
    boresight (-12 dB): it does not explain the echo, which contradicts the wall. The map
    is flagged and the wall's σ covers the error."""
    from sectormap.estimator.evaluate import evaluate_pair
    r = evaluate_pair("office", 20, "robust", seed=5000)
    err = [abs(a - b) for a, b in zip(r.walls_m, r.truth_walls_m, strict=True)]
    assert max(err) > 1.5  # the trap: a wall more than 1.5 m off
    assert r.quality & MapQuality.AMBIGUOUS
    for w in range(4):
        if err[w] > 1.0:
            assert r.sigma_m[w] >= 0.5 * err[w], (w, err[w], r.sigma_m[w])


def test_furnished_rooms_never_give_an_unflagged_wall_1m_off_with_a_small_sigma():
    # random furnished rooms (tune seeds 0-23: metal shelving and cabinets 2-5 cm off the
    # walls, nodes near walls, in corners and in line with end faces), the fast CIR chain:
    # a wall more than 1 m off must either have a σ of 0.3 m or more or its map a quality
    # flag (on these seeds 5 of the 96 walls are more than 1 m off, every one of them in a
    # flagged map with σ >= 0.5 m)
    from sectormap.estimator.evaluate import evaluate_pair
    over = 0
    for pair in range(24):
        r = evaluate_pair("random-furnished", pair, "robust", chain="cir")
        for w in range(4):
            err = abs(r.walls_m[w] - r.truth_walls_m[w])
            if err > 1.0:
                over += 1
                assert r.quality != 0 and r.sigma_m[w] >= 0.3, (pair, w, err, r.sigma_m[w])
    assert over >= 1  # the seeds hold the failure this test is about
