"""Self-test of the tests' independent echo generator (``tests/estimator_image_sources.py``)
against numbers computed by hand, so that the estimator tests driven by it stand on known
ground."""

from __future__ import annotations

import math

import estimator_image_sources as isrc
import numpy as np
import pytest

from sectormap.dsp.types import EchoFlags
from sectormap.estimator.types import NodePose

# A 4 m x 6 m room [0, 4] x [0, 6] with the node at (1, 2), heading 0, 1.2 m above the
# floor, ceiling at 3.0 m. In the node's frame the walls are x = -1, x = 3, y = -2, y = 4.
ROOM = (-1.0, 3.0, -2.0, 4.0)
NODE = NodePose(1, 0.0, 0.0)
# RTT = 2 r / c with 2/c = 6.671282 ns/m (c = 299 792 458 m/s), by hand:
#   left wall    r = 1                     ->  6.6713 ns, from 180°
#   bottom wall  r = 2                     -> 13.3426 ns, from 270°
#   right wall   r = 3                     -> 20.0138 ns, from   0°
#   top wall     r = 4                     -> 26.6851 ns, from  90°
#   corner right/top    r = √(3²+4²) = 5   -> 33.3564 ns, from atan2(4, 3)   =  53.13°
#   corner left/top     r = √17 = 4.12311  -> 27.5064 ns, from atan2(4, -1)  = 104.04°
#   corner left/bottom  r = √5  = 2.23607  -> 14.9174 ns, from atan2(-2, -1) = 243.43°
#   corner right/bottom r = √13 = 3.60555  -> 24.0536 ns, from atan2(-2, 3)  = 326.31°
#   floor        r = 1.2                   ->  8.0055 ns, from straight below
#   ceiling      r = 3.0 - 1.2 = 1.8       -> 12.0083 ns, from straight above
#   (the corner range is the horizontal distance to the corner, not 3/cos 45° = 4.24 m)
HAND_RTT_NS = {
    "x_left": 6.6713, "y_bottom": 13.3426, "x_right": 20.0138, "y_top": 26.6851,
    "x_right/y_top": 33.3564, "x_left/y_top": 27.5064, "x_left/y_bottom": 14.9174,
    "x_right/y_bottom": 24.0536, "floor": 8.0055, "ceiling": 12.0083,
}
HAND_AZ_DEG = {
    "x_left": 180.0, "y_bottom": 270.0, "x_right": 0.0, "y_top": 90.0,
    "x_right/y_top": 53.130, "x_left/y_top": 104.036, "x_left/y_bottom": 243.435,
    "x_right/y_bottom": 326.310,
}
# Which sector reports what (heading 0: sector k at 45°·k). Gaussian beam, HPBW 45°:
# gain = -12.04 dB · (Δ/45°)², reported at >= -15 dB (|Δ| <= 50.2°). Each wall at boresight
# of its sector (0 dB) and at the beam edge (Δ = 45°, -12.04 dB) of the two beside it; the
# corners at the Δ below (e.g. right/top 53.13°: sector 1 Δ 8.13° -0.39 dB, sector 2
# Δ 36.87° -8.08 dB, sector 0 Δ 53.13° -16.8 dB not reported). Floor and ceiling everywhere.
HAND_SECTORS = {
    0: {"x_right", "x_right/y_bottom"},  # corner Δ 33.69°: -6.75 dB
    1: {"x_right", "y_top", "x_right/y_top"},
    2: {"y_top", "x_left/y_top", "x_right/y_top"},  # left/top Δ 14.04°: -1.17 dB
    3: {"x_left", "y_top", "x_left/y_top"},  # left/top Δ 30.96°: -5.70 dB
    4: {"x_left"},  # left/top Δ 75.96°, left/bottom Δ 63.43°: not reported
    5: {"x_left", "y_bottom", "x_left/y_bottom"},  # Δ 18.43°: -2.02 dB
    6: {"y_bottom", "x_left/y_bottom"},  # Δ 26.57°: -4.20 dB
    7: {"x_right", "y_bottom", "x_right/y_bottom"},  # Δ 11.31°: -0.77 dB
}


def _arrivals():
    return isrc.image_sources(ROOM, NODE, node_height_m=1.2, ceiling_height_m=3.0)


def test_image_source_rtts_and_directions_match_the_hand_computed_room():
    arr = {a.label: a for a in _arrivals()}
    assert set(arr) == set(HAND_RTT_NS)
    for label, rtt_ns in HAND_RTT_NS.items():
        assert arr[label].rtt_s * 1e9 == pytest.approx(rtt_ns, abs=1e-4), label
    for label, az in HAND_AZ_DEG.items():
        assert arr[label].azimuth_deg == pytest.approx(az, abs=1e-3), label
    assert arr["floor"].elevation_deg == -90.0 and arr["ceiling"].elevation_deg == 90.0


def test_each_sector_reports_the_hand_computed_arrivals():
    sweep = isrc.node_sweep(ROOM, NODE, node_height_m=1.2, ceiling_height_m=3.0)
    rtt_to_label = {v: k for k, v in HAND_RTT_NS.items()}
    for se in sweep:
        labels = {rtt_to_label[round(e.rtt_s * 1e9, 4)] for e in se.echoes}
        assert labels == HAND_SECTORS[se.sector] | {"floor", "ceiling"}, se.sector
        assert [e.rtt_s for e in se.echoes] == sorted(e.rtt_s for e in se.echoes)
        assert sum(1 for e in se.echoes if e.flags & EchoFlags.STRONGEST) == 1


def test_wall_amplitude_is_the_friis_image_path():
    # right wall, sector 0: |Γ| λ / (4π · 6 m) · √10 (10 dBi) with λ = c / 3.5 GHz =
    # 0.0856550 m: 0.5 · 0.0856550 / 75.398 · 3.16228 = 1.7962e-3 (-54.91 dB re TX)
    se = isrc.node_sweep(ROOM, NODE)[0]
    wall = next(e for e in se.echoes if round(e.rtt_s * 1e9, 4) == 20.0138)
    assert abs(wall.amplitude) == pytest.approx(1.7962e-3, rel=1e-4)
    assert wall.flags & EchoFlags.STRONGEST
    # beam edge (sector 1, Δ = 45°): 12.04 dB lower in power, so amplitude × 0.2500
    edge = next(e for e in isrc.node_sweep(ROOM, NODE)[1].echoes
                if round(e.rtt_s * 1e9, 4) == 20.0138)
    assert abs(edge.amplitude) / abs(wall.amplitude) == pytest.approx(10 ** (-12.041 / 20),
                                                                      rel=1e-3)


def test_floor_and_ceiling_are_seen_alike_by_every_sector():
    sweep = isrc.node_sweep(ROOM, NODE, node_height_m=1.2, ceiling_height_m=3.0)
    for rtt_ns in (8.0055, 12.0083):
        amps = [abs(e.amplitude) for se in sweep for e in se.echoes
                if round(e.rtt_s * 1e9, 4) == rtt_ns]
        assert len(amps) == 8
        assert max(amps) == pytest.approx(min(amps), rel=1e-12)


@pytest.mark.parametrize("heading, sectors", [
    # (left, right, bottom, top) facing sectors, by hand: sector k points at heading + 45°·k
    (0.0, (4, 0, 6, 2)),
    (90.0, (2, 6, 4, 0)),  # the right wall (0°) is 90° + 270°: sector 6
    (180.0, (0, 4, 2, 6)),
    (270.0, (6, 2, 0, 4)),
])
def test_the_heading_moves_each_wall_to_the_hand_computed_sector(heading, sectors):
    pose = NodePose(2, 0.0, 0.0, heading)
    arr = {a.label: a for a in isrc.image_sources(ROOM, pose)}
    for wall, s in zip(("x_left", "x_right", "y_bottom", "y_top"), sectors, strict=True):
        assert isrc.sector_gain_db(pose, s, arr[wall]) == pytest.approx(0.0, abs=1e-12)
        # the sector opposite sees it at the side-lobe floor and does not report it
        assert isrc.sector_gain_db(pose, (s + 4) % 8, arr[wall]) == -20.0
        assert wall not in {a.label for a, _ in isrc.reported(list(arr.values()), pose,
                                                               (s + 4) % 8)}


def test_range_noise_is_gaussian_with_the_stated_sigma():
    rng = np.random.default_rng(11)
    exact = {s.sector: [e.rtt_s for e in s.echoes] for s in isrc.node_sweep(ROOM, NODE)}
    dev = []
    for i in range(200):
        for se in isrc.node_sweep(ROOM, NODE, sweep_id=i, range_sigma_m=0.05, rng=rng):
            assert all(e.sigma_s == pytest.approx(2 * 0.05 / isrc.C_M_S) for e in se.echoes)
            # the order of a sector's echoes can change under noise: compare sorted lists
            got = sorted(e.rtt_s for e in se.echoes)
            dev += [(g - x) * isrc.C_M_S / 2 for g, x in zip(got, sorted(exact[se.sector]),
                                                              strict=True)]
    dev = np.array(dev)
    # ~4400 deviations (sorting swaps only echoes > 0.8 m apart, far beyond 5 cm noise):
    # mean within 4 standard errors of 0, sample σ within 5 % of 0.05 m
    assert abs(dev.mean()) < 4 * 0.05 / math.sqrt(len(dev))
    assert dev.std(ddof=1) == pytest.approx(0.05, rel=0.05)


def test_floor_binning_puts_each_rtt_at_or_below_its_delay_on_the_tap_grid():
    exact = isrc.node_sweep(ROOM, NODE)
    binned = isrc.node_sweep(ROOM, NODE, rtt_binning="floor")
    for se_x, se_b in zip(exact, binned, strict=True):
        for ex, eb in zip(se_x.echoes, se_b.echoes, strict=True):
            taps = eb.rtt_s * 1e8
            assert taps == pytest.approx(round(taps), abs=1e-9)
            assert eb.rtt_s <= ex.rtt_s + 1e-18 < eb.rtt_s + 10e-9
            assert eb.sigma_s == pytest.approx(10e-9 / math.sqrt(12))


def test_a_node_in_a_corner_has_its_maximum_energy_at_0_ns_in_the_three_corner_sectors():
    # 0.5 m from the left and top walls: left and top echoes at 3.34 ns, the corner at
    # √0.5 = 0.707 m, 4.72 ns: all in the 0 ns tap (nearest tap: < 5 ns). Sectors 1 and 5
    # see the top / left wall at their beam edge (-12 dB, amplitude ∝ 0.25 / 1 m path),
    # still stronger than anything else they see (right/top corner at 4.03 m, -8.7 dB,
    # ∝ 0.25² · 0.37 / 8.06 m): their maximum is at 0 ns too. Sectors 0, 6, 7 face 3.5 m
    # and 4.5 m walls.
    room = (-0.5, 3.5, -4.5, 0.5)
    sweep = isrc.node_sweep(room, NODE)
    zero = {se.sector for se in sweep if se.flags & EchoFlags.ZERO_DELAY_MAX}
    assert zero == {1, 2, 3, 4, 5}
