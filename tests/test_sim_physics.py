"""The channel simulator against closed forms: delays, link budget, noise, patterns."""

from __future__ import annotations

import math

import numpy as np
import pytest
from sim_scenes import box_room_scene, lone_wall_scene

from sectormap.firmware_iface.base import RadioConfig
from sectormap.firmware_iface.sim.antenna import OmniAntenna, SectorAntennas
from sectormap.firmware_iface.sim.channel import ChannelSimulator
from sectormap.firmware_iface.sim.materials import builtin_materials
from sectormap.firmware_iface.sim.scene import load_scene

C = 299_792_458.0  # independent of the package's constant on purpose
K_B = 1.380649e-23


def zadoff_chu(n: int, root: int = 1) -> np.ndarray:
    k = np.arange(n)
    return np.exp(-1j * np.pi * root * k * k / n)


def averaged_cir(sim: ChannelSimulator, sector: int, periods: int = 16) -> np.ndarray:
    """Correlate a simulated dwell with the sequence (independently of dsp/): average the
    periods after the first, circular cross-correlation, in units of the TX amplitude."""
    n = sim.radio.sequence_length
    x = zadoff_chu(n)
    dwell = sim.dwell(x, sector, periods + 1, start_sample=0)
    iq = dwell.iq.astype(np.float64)
    z = (iq[:, 0] + 1j * iq[:, 1]).reshape(periods + 1, n)[1:].mean(axis=0)
    cir = np.fft.ifft(np.fft.fft(z) / np.fft.fft(x))
    return cir / sim.adc_scale


@pytest.mark.parametrize("scenario", ["concrete-room", "paper-room", "skewed-room"])
@pytest.mark.parametrize("pair", [0, 7, 113])
def test_each_wall_echo_delay_is_twice_the_perpendicular_distance(scenario, pair):
    scene = load_scene(scenario)
    sim = ChannelSimulator(scene, pair=pair, node=1, noise=False)
    distances = dict(zip(("left", "right", "bottom", "top"), sim.truth.wall_distances_m,
                         strict=True))
    walls = [p for p in sim.paths if p.kind == "wall"]
    seen = {p.label for p in walls}
    # a wall hidden behind furniture has no echo; every other wall must have one
    assert len(seen) >= 3
    for p in walls:
        assert abs(p.delay_s - 2 * distances[p.label] / C) < 0.01e-9, p.label


def test_corner_echo_delay_is_twice_the_horizontal_corner_distance():
    scene = box_room_scene(4.0, 6.0, 2.8, (1.1, 4.3))
    sim = ChannelSimulator(scene, pair=0, node=1, noise=False)
    left, right, bottom, top = sim.truth.wall_distances_m
    corners = {frozenset(("left", "top")): math.hypot(left, top),
               frozenset(("right", "top")): math.hypot(right, top),
               frozenset(("left", "bottom")): math.hypot(left, bottom),
               frozenset(("right", "bottom")): math.hypot(right, bottom)}
    found = {}
    for p in sim.paths:
        if p.kind == "corner":
            found.setdefault(frozenset(p.label.split("+")), []).append(p)
    assert set(found) == set(corners)
    for key, paths in found.items():
        # (left, top) and (top, left) reflect the node to one image: one path
        assert len(paths) == 1
        for p in paths:
            assert abs(p.delay_s - 2 * corners[key] / C) < 0.01e-9
            assert abs(p.elevation_deg) < 1e-9


def test_lone_wall_echo_power_matches_the_two_way_image_link_budget():
    d = 2.0
    radio = RadioConfig()
    sim = ChannelSimulator(lone_wall_scene(d, "metal"), radio, pair=0, node=1, seed=3,
                           leakage_isolation_db=120.0)
    cir = averaged_cir(sim, sector=4)  # sector 4 points at the left wall (180 deg)
    delay_taps = (2 * d / C + sim.system_delay_s) * radio.sample_rate_hz
    centre = int(round(delay_taps))
    window = np.arange(centre - 12, centre + 13)
    measured_db = 10 * np.log10(np.sum(np.abs(cir[window]) ** 2))
    wavelength = C / radio.carrier_hz
    gamma = abs(builtin_materials()["metal"].reflection(1.0, radio.carrier_hz,
                                                        vertical_surface=True))
    g_rx_dbi = SectorAntennas().peak_gain_dbi
    g_tx_dbi = float(OmniAntenna().gain_dbi(0.0))
    expected_db = (g_rx_dbi + g_tx_dbi + 20 * math.log10(wavelength / (4 * math.pi * 2 * d))
                   + 20 * math.log10(gamma))
    assert abs(measured_db - expected_db) < 0.5


def test_noise_power_matches_ktbf():
    radio = RadioConfig(noise_figure_db=6.0, rx_gain_db=20.0)
    sim = ChannelSimulator(lone_wall_scene(), radio, pair=0, node=1, seed=11)
    n, periods = radio.sequence_length, 33
    dwell = sim.dwell(zadoff_chu(n), 0, periods, start_sample=10_000)
    iq = dwell.iq.astype(np.float64)
    z = (iq[:, 0] + 1j * iq[:, 1]).reshape(periods, n)[1:]
    residual = z - z.mean(axis=0)  # the periodic signal cancels, noise remains
    measured_codes2 = np.mean(np.abs(residual) ** 2) * (periods - 1) / (periods - 2)
    ktbf_mw = K_B * 290.0 * 10 ** (6.0 / 10) * radio.bandwidth_hz * 1e3
    codes_per_sqrt_mw = math.sqrt(10 ** (20.0 / 10) / 1.0) * 32767  # ADC full scale 0 dBm
    expected_codes2 = ktbf_mw * codes_per_sqrt_mw**2
    assert abs(10 * math.log10(measured_codes2 / expected_codes2)) < 0.5


def test_sector_patterns_cover_the_full_azimuth_within_3_db_ripple():
    antennas = SectorAntennas()
    az = np.arange(0.0, 360.0, 0.05)
    gains = antennas.all_gains_dbi(az, np.zeros_like(az))
    best = gains.max(axis=0)
    assert best.max() == pytest.approx(antennas.peak_gain_dbi, abs=1e-9)
    assert best.min() >= antennas.peak_gain_dbi - 3.0 - 1e-6
    # each sector's boresight is k * 45 deg and its back lobe sits at the side-lobe floor
    for k in range(8):
        assert az[np.argmax(gains[k])] == pytest.approx(45.0 * k, abs=0.05)
        back = antennas.gain_dbi(k, 45.0 * k + 180.0, 0.0)
        assert float(back) == pytest.approx(antennas.peak_gain_dbi + antennas.sidelobe_db)


def test_floor_echo_is_attenuated_but_present_in_every_sector():
    scene = box_room_scene(6.0, 6.0, 3.0, (3.0, 3.0))
    sim = ChannelSimulator(scene, pair=0, node=1, noise=False)
    floor = next(i for i, p in enumerate(sim.paths) if p.kind == "floor")
    wall = next(i for i, p in enumerate(sim.paths) if p.label == "right")
    g = np.abs(sim.path_gains)
    # identical in all 8 sectors (straight below) ...
    assert np.ptp(20 * np.log10(g[:, floor])) < 1e-6
    # ... and at least 15 dB below the boresight gain a wall echo gets, relative to the
    # isotropic path gain
    floor_att = 20 * np.log10(g[0, floor] / abs(sim.paths[floor].gain))
    wall_att = 20 * np.log10(g[0, wall] / abs(sim.paths[wall].gain))
    assert wall_att - floor_att > 15.0


def test_fractional_delay_synthesis_is_the_exact_band_limited_response():
    # every path at its fractional delay: the simulator's ideal CIR must equal the direct sum
    # h[m] = sum_p a_p / N * sum_n exp(j 2 pi f_n (m / fs - tau_p)) over the in-band bins
    radio = RadioConfig(sequence_length=256, sample_rate_hz=122.88e6, bandwidth_hz=100e6)
    sim = ChannelSimulator(lone_wall_scene(2.345), radio, pair=0, node=1, noise=False,
                           max_order=1)
    n, fs = 256, 122.88e6
    f = np.fft.fftfreq(n, 1 / fs)
    f = f[np.abs(f) <= 50e6]
    m = np.arange(40)
    direct = np.zeros(40, complex)
    for a, path in zip(sim.path_gains[4], sim.paths, strict=True):
        direct += a / n * np.exp(2j * np.pi * f[None, :] * (m[:, None] / fs - path.delay_s)
                                 ).sum(axis=1)
    got = sim.ideal_cir(4, 40)
    assert np.max(np.abs(got - direct)) < 1e-9 * np.max(np.abs(direct))
    # the wall at 2.345 m falls between taps (15.64 samples): the peak sits on the nearest tap
    assert int(np.argmax(np.abs(got))) == round(2 * 2.345 / C * fs)


def test_noise_power_matches_ktbf_when_sampling_faster_than_the_bandwidth():
    radio = RadioConfig(sample_rate_hz=122.88e6, bandwidth_hz=100e6, noise_figure_db=7.0)
    sim = ChannelSimulator(lone_wall_scene(), radio, pair=0, node=1, seed=4)
    n, periods = radio.sequence_length, 33
    dwell = sim.dwell(zadoff_chu(n), 0, periods, start_sample=0)
    iq = dwell.iq.astype(np.float64)
    z = (iq[:, 0] + 1j * iq[:, 1]).reshape(periods, n)[1:]
    residual = z - z.mean(axis=0)
    measured = np.mean(np.abs(residual) ** 2) * (periods - 1) / (periods - 2)
    codes_per_sqrt_mw = math.sqrt(10 ** (radio.rx_gain_db / 10)) * 32767
    expected = K_B * 290.0 * 10 ** 0.7 * 100e6 * 1e3 * codes_per_sqrt_mw**2
    assert abs(10 * math.log10(measured / expected)) < 0.5
    # and nothing outside +-B/2: the out-of-band bins hold only quantisation noise
    spectrum = np.mean(np.abs(np.fft.fft(residual, axis=1)) ** 2, axis=0)
    freq = np.fft.fftfreq(n, 1 / 122.88e6)
    in_band = spectrum[np.abs(freq) < 45e6].mean()
    out_band = spectrum[np.abs(freq) > 55e6].mean()
    assert 10 * math.log10(in_band / out_band) > 15.0


def test_dwell_is_deterministic_for_a_seed_and_differs_across_seeds():
    scene = load_scene("paper-room")
    x = zadoff_chu(1024)
    a = ChannelSimulator(scene, pair=3, node=2, seed=5).dwell(x, 2, 3, start_sample=777)
    b = ChannelSimulator(scene, pair=3, node=2, seed=5).dwell(x, 2, 3, start_sample=777)
    c = ChannelSimulator(scene, pair=3, node=2, seed=6).dwell(x, 2, 3, start_sample=777)
    assert np.array_equal(a.iq, b.iq)
    assert not np.array_equal(a.iq, c.iq)
    assert a.iq.dtype == np.int16 and a.iq.shape == (3 * 1024, 2)


def test_high_rx_gain_clips_and_reports_it():
    sim = ChannelSimulator(load_scene("paper-room"), RadioConfig(rx_gain_db=45.0))
    res = sim.dwell(zadoff_chu(1024), 4, 2)
    assert res.clipped and res.clip_count > 0
    assert res.iq.max() == 32767 or res.iq.min() == -32768
    quiet = ChannelSimulator(load_scene("paper-room")).dwell(zadoff_chu(1024), 4, 2)
    assert not quiet.clipped


def test_leakage_sits_near_zero_delay_at_the_isolation_and_drifts():
    radio = RadioConfig()
    sim = ChannelSimulator(lone_wall_scene(), radio, pair=0, node=1, noise=False,
                           leakage_isolation_db=30.0)
    g0 = sim.leakage_gain(0, 0)
    g10 = sim.leakage_gain(0, int(10 * radio.sample_rate_hz))
    # per-sector coupling spreads a few dB around the isolation
    assert -40.0 < 20 * math.log10(abs(g0)) < -20.0
    # ten seconds later the phase has moved by degrees, enough to need a re-fit
    assert abs(np.angle(g10 / g0, deg=True)) > 5.0
    cir = averaged_cir(sim, 0)
    peak = int(np.argmax(np.abs(cir)))
    expected = (sim.system_delay_s + sim.leakage_delay_s) * radio.sample_rate_hz
    assert abs(peak - expected) <= 0.5 + 1e-9


def test_first_period_carries_the_switch_transient_and_later_periods_repeat():
    sim = ChannelSimulator(load_scene("paper-room"), noise=False)
    res = sim.dwell(zadoff_chu(1024), 1, 3)
    z = res.iq.astype(float)
    p0, p1, p2 = z[:1024], z[1024:2048], z[2048:]
    assert np.array_equal(p1, p2)
    assert np.abs(p0[:10]).max() < np.abs(p1[:10]).max()


def test_node_heading_rotates_which_sector_sees_a_wall():
    # heading 90 deg: the node's sector 2 (90 deg in the node frame) points along room -x,
    # at the left wall
    scene = load_scene("concrete-room")
    a, b = scene.pair(0)
    from dataclasses import replace

    from sectormap.firmware_iface.sim.scene import Scene
    turned = Scene(scene.name, scene.description, scene.room, scene.furniture,
                   ((replace(a, heading_deg=90.0), b),), {}, None, scene.source)
    sim = ChannelSimulator(turned, pair=0, node=1, noise=False)
    left = next(i for i, p in enumerate(sim.paths) if p.label == "left")
    gains_db = 20 * np.log10(np.abs(sim.path_gains[:, left]))
    assert int(np.argmax(gains_db)) == 2
    straight = ChannelSimulator(scene, pair=0, node=1, noise=False)
    left0 = next(i for i, p in enumerate(straight.paths) if p.label == "left")
    assert int(np.argmax(np.abs(straight.path_gains[:, left0]))) == 4


def test_without_room_keeps_the_leakage_and_drops_every_path():
    radio = RadioConfig()
    sim = ChannelSimulator(load_scene("paper-room"), radio, pair=0, node=1, noise=False)
    empty = sim.without_room()
    x = zadoff_chu(1024)
    full = sim.rx_period(x, 2, 5000)
    leak = empty.rx_period(x, 2, 5000)
    assert not empty.paths and np.all(empty.ideal_cir(2, 64) == 0)
    # what is left is exactly the leakage: the full channel minus the paths' response
    paths_only = np.fft.ifft(np.fft.fft(x) * sim.h_paths[2] * sim.sys_phase) * sim.adc_scale
    assert np.max(np.abs(full - paths_only - leak)) < 1e-6 * np.max(np.abs(leak))
    assert len(sim.paths) > 10  # the original is untouched
