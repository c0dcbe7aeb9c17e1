"""The live estimator: improves with sweeps, survives bad sweeps, flags dropouts.

Sweeps come from the tests' own image-source generator (``estimator_image_sources``), not
from ``sectormap.estimator.synthetic`` (built on the estimator's own geometry). Tolerances
follow from the per-echo range noise σ_r and the number of echoes averaged (see each test).
"""

from __future__ import annotations

import math

import estimator_image_sources as isrc
import estimator_paper_reference as ref
import numpy as np
import pytest

from sectormap.dsp.types import Echo, EchoFlags, SectorEchoes
from sectormap.estimator.errors import EstimatorError
from sectormap.estimator.inputs import index_echoes
from sectormap.estimator.live import LiveEstimator, merge_sweeps
from sectormap.estimator.robust import refine_hypothesis, solve
from sectormap.estimator.types import MapQuality, NodePose
from sectormap.tools.record.derived import entry_digest

WALLS = (-1.5, 3.5, -5.0, 1.0)
POSES = [NodePose(1, 0.0, 0.0), NodePose(2, 1.5, -2.5)]
C = 299_792_458.0


def _sweep(node: int, sweep_id: int, rng, sigma_m=0.08, sectors=tuple(range(8))):
    return isrc.node_sweep(WALLS, POSES[node - 1], sweep_id=sweep_id, rng=rng,
                           range_sigma_m=sigma_m, sectors=sectors)


def _rms_error(m) -> float:
    return float(np.sqrt(np.mean((np.array(m.walls_m) - np.array(WALLS)) ** 2)))


def test_merge_averages_persistent_echoes_and_drops_one_off_spurs():
    rng = np.random.default_rng(3)
    sigma_r = 0.05
    sweeps = [_sweep(1, i, rng, sigma_m=sigma_r) for i in range(6)]
    # sector 0 of node 1 sees the right wall (3.5 m) and the right/top corner (3.64 m);
    # a spur at 40 ns (6.0 m) replaces it in the seventh sweep
    spur = SectorEchoes(1, 6, 0, (Echo(0, 40e-9, 1e-10, 20.0, 1e-4 + 0j),), -140.0)
    sweeps.append([spur] + [se for se in _sweep(1, 6, rng, sigma_r) if se.sector != 0])
    merged = merge_sweeps(sweeps)
    ranges = [e.range_m for e in merged[0].echoes]
    assert all(abs(r - 6.0) > 0.2 for r in ranges)  # 40 ns (6.0 m) seen once: dropped
    assert len(ranges) == 2  # the wall and the corner, each seen in 6 of 7 sweeps
    wall = min(merged[0].echoes, key=lambda e: abs(e.range_m - 3.5))
    # 6 sweeps of 5 cm noise: the mean has σ = 0.05/√6 = 2.0 cm; within 4σ
    sigma_mean = sigma_r / math.sqrt(6)
    assert abs(wall.range_m - 3.5) < 4 * sigma_mean
    # its stated σ: the combined σ 0.05/√6, or the spread over √6 when larger; the spread
    # of 6 samples exceeds its σ by 2.0x with probability 1e-3 (χ²₅)
    sigma_stated = wall.sigma_s * C / 2
    assert sigma_mean * (1 - 1e-9) <= sigma_stated < 2.1 * sigma_mean


def test_estimate_improves_as_sweeps_accumulate():
    # 15 cm noise per echo; after one sweep of each node a wall rests on 2 echoes (σ 0.15/√2
    # = 10.6 cm), after 6 sweeps of each on 12 (σ 0.15/√12 = 4.3 cm): pure averaging gives
    # a ratio of 1/√6 = 0.41. The estimator's inward bias of 1-3 cm
    # (test_estimator_robust.py::test_noisy_echoes_give_unbiased_walls) does not average
    # away (measured ratio 0.52), so the bound is 0.6 (a merge that did not average would
    # stay near 1) and the final error at most twice the averaged σ.
    errors_first, errors_last = [], []
    for seed in range(5):
        rng = np.random.default_rng(seed)
        live = LiveEstimator(POSES, history_sweeps=6, companion_pull=False)  # ideal echoes
        m = None
        for i in range(12):
            m = live.update(_sweep(1 + i % 2, i // 2, rng, sigma_m=0.15), now_s=float(i))
            if i == 1:
                errors_first.append(_rms_error(m))
        errors_last.append(_rms_error(m))
    assert np.mean(errors_last) < 0.6 * np.mean(errors_first)
    assert np.mean(errors_last) < 2 * 0.15 / math.sqrt(12)


def test_node_dropout_is_flagged_not_wrong():
    rng = np.random.default_rng(1)
    live = LiveEstimator(POSES, stale_after_s=2.0, companion_pull=False)  # ideal echoes
    for i in range(2):
        live.update(_sweep(1, i, rng), now_s=float(i))
        live.update(_sweep(2, i, rng), now_s=float(i))
    assert live.current.quality == MapQuality.NONE
    # node 2 goes silent; node 1 keeps sweeping
    for i in range(2, 6):
        m = live.update(_sweep(1, i, rng), now_s=float(i))
    assert MapQuality.SINGLE_NODE in m.quality and MapQuality.DEGRADED in m.quality
    assert m.extras["sweeps_per_node"] == {1: 6}
    # node 1 alone, 6 sweeps of 8 cm noise: each wall from 6 facing echoes, σ = 0.08/√6 =
    # 3.3 cm; the rms over 4 walls of unbiased Gaussian errors exceeds 2.2σ with p < 1e-3
    assert _rms_error(m) < 2.2 * 0.08 / math.sqrt(6)


def test_sector_dropout_is_flagged():
    rng = np.random.default_rng(2)
    live = LiveEstimator(POSES)
    m = None
    for i in range(2):
        live.update(_sweep(1, i, rng, sectors=(1, 2, 3, 4, 5, 6, 7)), now_s=float(i))
        m = live.update(_sweep(2, i, rng), now_s=float(i))
    assert MapQuality.DEGRADED in m.quality
    assert any("sectors [0] missing" in n for n in m.extras["notes"])


def test_bad_sweep_is_counted_and_the_previous_map_kept():
    rng = np.random.default_rng(4)
    live = LiveEstimator(POSES)
    live.update(_sweep(1, 0, rng), now_s=0.0)
    before = live.update(_sweep(2, 0, rng), now_s=0.0)
    bad = [SectorEchoes(2, 1, 0, (Echo(0, math.nan, 1e-10, 20.0, 1e-4 + 0j,
                                       EchoFlags.NONE),), -140.0)]
    after = live.update(bad, now_s=1.0)
    assert after is before
    assert live.counters["rejected_sweeps"] == 1
    negative = [SectorEchoes(2, 2, 0, (Echo(0, -30e-9, 1e-10, 20.0, 1e-4 + 0j),), -140.0)]
    m = live.update(negative, now_s=1.5)
    assert live.counters["negative_rtt_dropped"] == 1
    assert MapQuality.DEGRADED in m.quality
    unknown = [SectorEchoes(7, 0, 0, (), -140.0)]
    assert live.update(unknown, now_s=1.0) is m
    assert live.counters["rejected_sweeps"] == 2


def test_bad_configuration_is_refused():
    with pytest.raises(EstimatorError):
        LiveEstimator(POSES, method="magic")
    with pytest.raises(EstimatorError):
        LiveEstimator(POSES, history_sweeps=0)


def test_paper_method_runs_live():
    # one exact sweep per node: the merged history is that sweep, so the live map is the
    # paper's method on it, computed here from the paper's equations (estimator_paper_
    # reference) to floating-point precision. The 1.5 m (c/2B) interval of eq. (3) holds
    # only for the orthogonal sector's two readings: with exact RTTs they are the true
    # distance and the true distance + 1.5 m; the corner readings (√2/2·Cp) and so the
    # walls have no such bound (the walls here are 0.31-0.42 m off: the +1/BW readings).
    rng = np.random.default_rng(5)
    live = LiveEstimator(POSES, method="paper")
    s1 = _sweep(1, 0, rng, sigma_m=0.0)
    s2 = _sweep(2, 0, rng, sigma_m=0.0)
    live.update(s1, now_s=0.0)
    m = live.update(s2, now_s=0.0)
    assert m.method == "paper"
    expected, _ = ref.paper_estimate(s1 + s2, POSES)
    assert m.walls_m == pytest.approx(expected, abs=1e-9)
    for p in POSES:
        true_d = isrc.wall_distances(WALLS, p)
        for w in range(4):
            lo, hi = sorted(r["distance_m"] for r in m.extras["readings"]
                            if r["node_id"] == p.node_id and r["wall"] == w
                            and r["equation"] == "4")
            assert lo == pytest.approx(true_d[w], abs=1e-9)
            assert hi == pytest.approx(true_d[w] + C / (2 * 100e6), abs=1e-9)


def test_bad_capture_sectors_count_as_missing():
    rng = np.random.default_rng(6)
    live = LiveEstimator(POSES)
    sweep = _sweep(1, 0, rng)
    sweep = [se if se.sector != 2 else SectorEchoes(se.node_id, se.sweep_id, 2, se.echoes,
                                                    se.noise_floor_db, EchoFlags.BAD_CAPTURE)
             for se in sweep]
    live.update(sweep, now_s=0.0)
    m = live.update(_sweep(2, 0, rng), now_s=0.0)
    assert live.counters["bad_capture_sectors"] == 1
    assert MapQuality.DEGRADED in m.quality
    assert any("sectors [2] missing" in n for n in m.extras["notes"])


@pytest.mark.parametrize("method", ["paper", "robust"])
def test_map_after_interleaved_updates_equals_a_fresh_estimate_of_the_held_sweeps(method):
    # each node's merged history is kept between updates; it must follow every new sweep
    rng = np.random.default_rng(7)
    sweeps = [(1 + i % 3 % 2, _sweep(1 + i % 3 % 2, i, rng, sigma_m=0.1)) for i in range(14)]
    live = LiveEstimator(POSES, method, history_sweeps=3)
    for i, (_node, sw) in enumerate(sweeps):
        m = live.update(sw, now_s=float(i))
    fresh = LiveEstimator(POSES, method, history_sweeps=3)
    held = [sw for node in (1, 2) for sw in [x for n, x in sweeps if n == node][-3:]]
    for sw in held:
        m_fresh = fresh.update(sw, now_s=13.0)
    assert live._merged == fresh._merged  # the same held sweeps merge to the same echoes
    if method == "paper":
        assert m.walls_m == m_fresh.walls_m  # ... and give the same walls, exactly
        assert m.sigma_m == m_fresh.sigma_m
    else:
        # the live map is the fit of the hypothesis it kept, started from the last map; the
        # fresh one a full solve: the same walls to the fit's convergence (~1e-9 m here)
        assert live.counters["refined_updates"] > 0
        np.testing.assert_allclose(m.walls_m, m_fresh.walls_m, rtol=0, atol=1e-6)
        np.testing.assert_allclose(m.sigma_m, m_fresh.sigma_m, rtol=1e-6, atol=0)
        assert m.quality == m_fresh.quality


def test_refined_fit_of_a_solves_own_echoes_is_that_solve():
    rng = np.random.default_rng(11)
    echoes = [se for node in (1, 2) for se in _sweep(node, 0, rng, sigma_m=0.05)]
    index, by_id, quality, notes = index_echoes(echoes, POSES)
    m = solve(index, by_id, quality, list(notes))
    again = refine_hypothesis(index, by_id, quality, list(notes), m)
    assert again.walls_m == m.walls_m and again.sigma_m == m.sigma_m
    assert again.quality == m.quality and again.extras == m.extras


MOVED = (-1.5, 4.3, -5.0, 1.0)  # WALLS with the right wall 0.8 m farther


def _moving_room_updates(rng):
    """Sweeps of both nodes in WALLS, then in MOVED (the right wall 0.8 m farther)."""
    out = []
    for i in range(24):
        walls = WALLS if i < 8 else MOVED
        node = 1 + i % 2
        out.append(isrc.node_sweep(walls, POSES[node - 1], sweep_id=i // 2, rng=rng,
                                   range_sigma_m=0.05))
    return out


def test_robust_live_keeps_its_hypothesis_while_echoes_agree_and_follows_a_moved_wall():
    live = LiveEstimator(POSES, history_sweeps=4, companion_pull=False)  # ideal echoes
    maps = [live.update(sw, now_s=float(i))
            for i, sw in enumerate(_moving_room_updates(np.random.default_rng(5)))]
    c = live.counters
    # the first map of node 1 alone and the first of both nodes are full solves, the other
    # 22 refined fits; echoes that changed (history filling, the moved wall) had the
    # hypothesis searched again between updates
    assert c["refined_updates"] == 22
    assert c["full_solves"] >= 3
    assert abs(maps[7].walls_m[1] - WALLS[1]) < 0.05
    # the history (4 sweeps a node) holds only the moved room after 8 more updates
    final = maps[-1]
    assert abs(final.walls_m[1] - MOVED[1]) < 0.05
    assert np.max(np.abs(np.array(final.walls_m) - np.array(MOVED))) < 0.05
    # and it is the map a full solve of the held echoes gives, to the fit's convergence
    m_full = solve({n: dict(live._merged[n]) for n in (1, 2)}, {q.node_id: q for q in POSES},
                   MapQuality.NONE, [], companion_pull=False)
    np.testing.assert_allclose(final.walls_m, m_full.walls_m, rtol=0, atol=1e-6)


def test_robust_live_maps_do_not_depend_on_when_the_search_runs():
    updates = _moving_room_updates(np.random.default_rng(9))
    eager = LiveEstimator(POSES, history_sweeps=4, companion_pull=False)
    lazy = LiveEstimator(POSES, history_sweeps=4, companion_pull=False)
    for i, sw in enumerate(updates):
        a = eager.update(sw, now_s=float(i))
        eager.prepare()  # between sweeps, as the fusion does when it has time
        b = lazy.update(sw, now_s=float(i))  # the next update does it first
        assert entry_digest(None, None, a) == entry_digest(None, None, b)
    assert eager.counters["full_solves"] >= 2
    lazy.prepare()
    assert eager.counters == lazy.counters
