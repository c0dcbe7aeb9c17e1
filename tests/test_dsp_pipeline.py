"""process_sweep end to end on simulated captures: ranges against the simulator's truth,
bit-for-bit determinism for replay, ci32 accumulation, clipping, and bad input."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from sectormap.dsp import (
    DetectorConfig,
    EchoFlags,
    SequenceSpec,
    measure_calibration,
    process_sweep,
)
from sectormap.dsp.errors import CalibrationError, CaptureFormatError
from sectormap.firmware_iface.base import SPEED_OF_LIGHT_M_S as C
from sectormap.firmware_iface.base import CaptureFlags, RadioConfig
from sectormap.firmware_iface.sim.channel import ChannelSimulator
from sectormap.firmware_iface.sim.paths import scene_from_paths
from sectormap.firmware_iface.sim.scene import load_scene

pytestmark = pytest.mark.usefixtures("compiled_detector")

RADIO = RadioConfig()
N = RADIO.sequence_length
DWELL = (RADIO.discard_periods + RADIO.periods) * N
SPEC = SequenceSpec("zc", N, 1)
TX = SPEC.generate()


def two_wall_scene(tx_gain: float = 1.0):
    """Node 1 with a wall 2.2 m ahead (sector 0) and one 5.1 m to the left (sector 2)."""
    paths = [{"delay_s": 2 * 2.2 / C, "gain_re": 2e-3 * tx_gain, "gain_im": 1e-3 * tx_gain,
              "azimuth_deg": 0.0, "elevation_deg": 0.0, "kind": "wall"},
             {"delay_s": 2 * 5.1 / C, "gain_re": 0.0, "gain_im": -8e-4 * tx_gain,
              "azimuth_deg": 90.0, "elevation_deg": 0.0, "kind": "wall"}]
    return scene_from_paths({
        "schema": "sectormap.paths/1", "name": "two-walls", "carrier_hz": RADIO.carrier_hz,
        "room": {"width_m": 9.0, "length_m": 9.0, "height_m": 3.0},
        "pairs": [{"nodes": [{"x_m": 4.0, "y_m": 4.0, "z_m": 1.5, "paths": paths},
                             {"x_m": 5.0, "y_m": 4.0, "z_m": 1.5, "paths": []}]}]})


@pytest.fixture(scope="module")
def setup():
    sim = ChannelSimulator(two_wall_scene(), radio=RADIO, seed=11)
    twin = sim.without_room()
    cal = measure_calibration([twin.sweep_captures(TX, i, i * 8 * DWELL)
                               for i in range(2)], SPEC, device="sim:node=1",
                              system_gain=sim.adc_scale / 32767.0)
    caps = sim.sweep_captures(TX, 5, 3 * int(RADIO.sample_rate_hz))
    return sim, cal, caps


def test_wall_ranges_match_the_simulated_truth_within_a_centimetre(setup):
    sim, cal, caps = setup
    cir, echoes = process_sweep(caps, SPEC, cal)
    assert cir.taps.shape == (8, N) and cir.sectors == tuple(range(8))
    for sector, wall_m in ((0, 2.2), (2, 5.1)):
        best = max(echoes[sector].echoes, key=lambda e: e.snr_db)
        assert best.range_m == pytest.approx(wall_m, abs=0.01)
        assert best.flags & EchoFlags.STRONGEST
        assert best.sigma_s * C / 2 < 0.001  # > 40 dB SNR: sub-millimetre CRB


def test_same_captures_and_calibration_give_bit_identical_results(setup):
    _, cal, caps = setup
    a_cir, a_echoes = process_sweep(caps, SPEC, cal)
    b_cir, b_echoes = process_sweep([dataclasses.replace(c) for c in caps], SPEC, cal)
    assert a_cir.taps.tobytes() == b_cir.taps.tobytes()
    assert a_cir.noise_power.tobytes() == b_cir.noise_power.tobytes()
    assert a_echoes == b_echoes


def test_on_device_accumulation_gives_the_same_echoes(setup):
    _, cal, caps = setup
    acc = []
    for c in caps:
        s = c.samples[c.discard_periods * N:].astype(np.int32).reshape(c.periods, N, 2)
        acc.append(dataclasses.replace(c, format="ci32", discard_periods=0,
                                       samples=s.sum(axis=0, dtype=np.int32),
                                       flags=c.flags | CaptureFlags.ACCUMULATED))
    raw_cir, raw_echoes = process_sweep(caps, SPEC, cal)
    acc_cir, acc_echoes = process_sweep(acc, SPEC, cal)
    # the same sums reach the FFT (ci16 in single, ci32 in double precision): the CIRs agree
    # to -80 dB of the strongest tap and the strongest echoes far inside their own uncertainty
    scale = np.abs(raw_cir.taps).max()
    assert np.max(np.abs(raw_cir.taps - acc_cir.taps)) < 1e-4 * scale  # -80 dB
    for a, b in zip(raw_echoes, acc_echoes, strict=True):
        ea = max(a.echoes, key=lambda e: e.snr_db)
        eb = max(b.echoes, key=lambda e: e.snr_db)
        # within 5 % of σ, or 0.5 mm where σ is below the fit's convergence (~1e-4 sample)
        assert abs(ea.rtt_s - eb.rtt_s) < max(0.05 * ea.sigma_s, 2 * 0.5e-3 / C)
        assert ea.snr_db == pytest.approx(eb.snr_db, abs=0.05)


def test_without_calibration_the_leakage_is_the_zero_delay_echo(setup):
    sim, _, caps = setup
    cir, echoes = process_sweep(caps, SPEC, None)
    # uncalibrated: the system delay is still in, so the leakage sits at 47.6 ns
    for se in echoes:
        strongest = max(se.echoes, key=lambda e: abs(e.amplitude))
        assert strongest.rtt_s == pytest.approx(sim.system_delay_s + sim.leakage_delay_s,
                                                abs=1e-11)


def test_clipped_dwell_flags_its_echoes(setup):
    sim, cal, _ = setup
    loud = ChannelSimulator(two_wall_scene(), radio=dataclasses.replace(RADIO, rx_gain_db=40.0),
                            seed=11)
    caps = loud.sweep_captures(TX, 1, 0)
    assert any(c.flags & CaptureFlags.CLIPPED for c in caps)
    stripped = [dataclasses.replace(c, flags=CaptureFlags.NONE) for c in caps]
    _, echoes = process_sweep(stripped, SPEC, None)  # found by scanning the codes
    assert all(se.flags & EchoFlags.CLIPPED for se in echoes)
    assert all(e.flags & EchoFlags.CLIPPED for se in echoes for e in se.echoes)


def test_paper_room_sweep_runs_and_finds_the_near_walls():
    scene = load_scene("paper-room")
    sim = ChannelSimulator(scene, radio=RADIO, pair=0, node=1, seed=0)
    cal = measure_calibration([sim.without_room().sweep_captures(TX, 0, 0)], SPEC,
                              system_gain=sim.adc_scale / 32767.0)
    cir, echoes = process_sweep(sim.sweep_captures(TX, 3, 10**9), SPEC, cal)
    walls = sorted(sim.truth.wall_distances_m)[:2]  # the two nearest walls
    ranges = [e.range_m for se in echoes for e in se.echoes if e.snr_db > 20]
    for w in walls:
        assert min(abs(r - w) for r in ranges) < 0.15
    assert all(len(se.echoes) <= 8 for se in echoes)
    assert all(math.isfinite(e.sigma_s) for se in echoes for e in se.echoes)


def test_mismatched_sequence_length_or_rate_is_a_typed_error(setup):
    _, cal, caps = setup
    with pytest.raises(CaptureFormatError, match="length 512"):
        process_sweep(caps, SequenceSpec("zc", 512, 1), None)
    with pytest.raises(CalibrationError):
        process_sweep([dataclasses.replace(c, sample_rate_hz=61.44e6) for c in caps], SPEC, cal)
    with pytest.raises(CaptureFormatError):
        process_sweep([], SPEC, cal)


@settings(max_examples=30, deadline=None, suppress_health_check=[HealthCheck.too_slow,
                                                                  HealthCheck.function_scoped_fixture])
@given(which=st.integers(0, 7), kind=st.sampled_from(
    ["dtype", "truncate", "zeros", "periods", "format", "swap_sector", "saturate", "none"]))
def test_corrupted_sweep_gives_typed_error_or_flagged_result(setup, which, kind):
    _, cal, caps = setup
    caps = list(caps)
    c = caps[which]
    if kind == "dtype":
        caps[which] = dataclasses.replace(c, samples=c.samples.astype(np.float32))
    elif kind == "truncate":
        caps[which] = dataclasses.replace(c, samples=c.samples[:-7])
    elif kind == "zeros":
        caps[which] = dataclasses.replace(c, samples=np.zeros_like(c.samples))
    elif kind == "periods":
        caps[which] = dataclasses.replace(c, periods=c.periods + 1)
    elif kind == "format":
        caps[which] = dataclasses.replace(c, format="cf32")
    elif kind == "swap_sector":
        caps[which] = dataclasses.replace(c, sector=caps[(which + 1) % 8].sector)
    elif kind == "saturate":
        caps[which] = dataclasses.replace(c, samples=np.full_like(c.samples, 32767))
    try:
        cir, echoes = process_sweep(caps, SPEC, cal)
    except (CaptureFormatError, CalibrationError):
        assert kind in ("dtype", "truncate", "zeros", "periods", "format", "swap_sector")
        return
    assert kind in ("none", "saturate")
    if kind == "saturate":
        assert echoes[which].flags & (EchoFlags.CLIPPED | EchoFlags.BAD_CAPTURE)
    assert np.all(np.isfinite(cir.taps))


def test_mls_sounding_ranges_the_wall_too():
    mls = SequenceSpec("mls", 1023)
    radio = dataclasses.replace(RADIO, sequence_length=mls.length)
    sim = ChannelSimulator(two_wall_scene(), radio=radio, seed=11)
    tx = mls.generate()
    dwell = (radio.discard_periods + radio.periods) * radio.sequence_length
    cal = measure_calibration([sim.without_room().sweep_captures(tx, i, i * 8 * dwell)
                               for i in range(2)], mls, system_gain=sim.adc_scale / 32767.0)
    _, echoes = process_sweep(sim.sweep_captures(tx, 4, 10**8), mls, cal)
    best = max(echoes[0].echoes, key=lambda e: e.snr_db)
    assert best.range_m == pytest.approx(2.2, abs=0.01)


def test_golay_pair_sweeps_combine_into_a_clean_cir_for_detection():
    from sectormap.dsp import (
        combine_complementary,
        correlate_captures,
        detect_echoes,
        make_correlator,
    )
    a = SequenceSpec("golay", N, member="a")
    b = a.complement()
    sim = ChannelSimulator(two_wall_scene(), radio=RADIO, seed=11)
    cirs = []
    for i, spec in enumerate((a, b)):
        corr = make_correlator(spec, RADIO.sample_rate_hz, system_delay_s=sim.system_delay_s,
                               system_gain=sim.adc_scale / 32767.0)
        caps = sim.sweep_captures(spec.generate(), i, i * 8 * DWELL)
        cirs.append(correlate_captures(caps, corr))
    both = combine_complementary(*cirs)
    # searched over the whole period: member a's sidelobes are strongest near 500 m
    whole = DetectorConfig(max_delay_s=None)
    alone, _ = detect_echoes(cirs[0], np.ones(N, complex), config=whole)
    found, _ = detect_echoes(both, np.ones(N, complex), config=whole)  # |A|²+|B|² = 2N: flat
    far = [e for e in found[0].echoes if e.range_m > 20.0]
    assert far == []  # member a alone has periodic sidelobes that look like far echoes
    assert any(e.range_m > 20.0 for se in alone for e in se.echoes)
    wall = [e for e in found[0].echoes if abs(e.range_m - 2.2) < 0.05]
    assert len(wall) == 1 and abs(wall[0].range_m - 2.2) < 0.01
