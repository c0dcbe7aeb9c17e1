"""The CIR floor near zero delay after leakage removal, on simulated ADC dwells, against
the thermal noise the radio's physics predicts; and a wall echo inside the first tap of
the leakage (0.3–0.7 m) found with a ranging error consistent with its σ.

An echo inside the leakage's first tap trades against the leakage's gain: one sweep cannot
tell a little more leakage from a little more echo. What is left of the leakage after the
joint fit (leakage gain, echo amplitude and delay) is then bounded by the Cramér–Rao bound
of that gain, not by the thermal floor alone: 10·log10(1 + ε) with ε the gain's bound times
the template's energy over the window, per tap over thermal — 14 dB at 0.3 m, 5.7 dB at
0.5 m, 2.4 dB at 0.7 m (it depends on the geometry only, not on the echo's strength). The
test holds the residue to 3 dB (misfit at most the noise itself) over thermal plus that
bound."""

from __future__ import annotations

import math

import numpy as np
import pytest
from test_dsp_calibration import one_wall_scene

from sectormap.dsp import (
    DetectorConfig,
    EchoFlags,
    SequenceSpec,
    measure_calibration,
    process_sweep,
)
from sectormap.dsp.fit import crb_delay
from sectormap.firmware_iface.base import ADC_FULL_SCALE_CODE, RadioConfig
from sectormap.firmware_iface.sim.channel import ChannelSimulator

pytestmark = pytest.mark.usefixtures("compiled_detector")

RADIO = RadioConfig()
N = RADIO.sequence_length
SPEC = SequenceSpec("zc", N, 1)
TX = SPEC.generate()
LATER = 10 * int(RADIO.sample_rate_hz)  # 10 s after the calibration: the leakage drifted
NEAR = np.r_[N - 4:N, 0:8]  # −40 ns … +80 ns: the leakage, a 0.3–0.7 m echo and their tails
FLOOR_DB = 3.0  # residual ≤ 2× thermal (misfit at most the noise) + the leakage gain's CRB
# the mean over 8 sectors of an exponential error (the complex gain error's power) exceeds
# 2.5× its expectation with probability < 10⁻³ (χ² of 16 degrees of freedom over 40)
GAIN_ERROR_SPREAD = 2.5
SIGMAS = 4.0


def leakage_gain_excess(sim: ChannelSimulator, sector: int, thermal: float) -> float:
    """Expected power per tap over ``NEAR`` (over thermal) of the leakage's gain error in
    the joint model (leakage gain, echo amplitude and delay; white noise of ``thermal`` per
    tap): the Fisher information of the real parameters (2/(N·σ²))·Re(GᴴG) over the N
    bins, inverted, its leakage-gain entries, times the leakage pulse's energy on NEAR."""
    f = np.fft.fftfreq(N)
    lead = np.exp(-2j * np.pi * f * sim.leakage_delay_s * RADIO.sample_rate_hz)
    tau = sim.path_delays_m()[0][1] * 2 / 3e8 * RADIO.sample_rate_hz
    a = complex(sim.path_gains[sector, 0])
    col = np.exp(-2j * np.pi * f * tau)
    g = np.array([lead, 1j * lead, col, 1j * col, a * (-2j * np.pi * f) * col])
    cov = np.linalg.inv((2 / (N * thermal)) * (g.conj() @ g.T).real)
    energy = np.sum(np.abs(np.fft.ifft(lead)[NEAR]) ** 2)
    return (cov[0, 0] + cov[1, 1]) * energy / (NEAR.size * thermal)


def thermal_per_tap(sim: ChannelSimulator) -> float:
    """Thermal noise power per calibrated CIR tap (power gain relative to TX): complex
    noise 2σ² codes² per sample, averaged over M periods and correlated over N samples of a
    unit-power sequence, over the system gain² in codes."""
    r = sim.radio
    return 2 * sim.noise_sigma_codes ** 2 / (r.periods * r.sequence_length * sim.adc_scale ** 2)


def sweep(distance_m: float, below_leak_db: float, seed: int, joint: bool = True):
    probe = ChannelSimulator(one_wall_scene(1e-3, distance_m), radio=RADIO, seed=seed)
    ratio = abs(probe.leakage_coupling[0]) ** 2 / abs(probe.path_gains[0, 0]) ** 2
    gain = 1e-3 * math.sqrt(ratio / 10 ** (below_leak_db / 10))
    sim = ChannelSimulator(one_wall_scene(gain, distance_m), radio=RADIO, seed=seed)
    twin = sim.without_room()
    cal = measure_calibration([twin.sweep_captures(TX, 0, 0)], SPEC, device="sim:node=1",
                              system_delay_s=sim.system_delay_s,
                              system_gain=sim.adc_scale / ADC_FULL_SCALE_CODE)
    return sim, process_sweep(sim.sweep_captures(TX, 7, LATER), SPEC, cal,
                              detector=DetectorConfig(joint_leakage=joint))


@pytest.mark.xfail(strict=True, reason="issue 13: with the joint fit converged, both "
                   "detectors give the same floors (to 0.1 dB in most sectors) and both "
                   "exceed the bound: mean residue 20.0 dB over thermal at 0.3 m against "
                   "18.0 dB (26.8 dB in one sector) and 7.2 dB (compiled) / 9.0 dB "
                   "(spectral) at 0.7 m against 5.9 dB; at 0.3 and 0.5 m a second "
                   "component 35–36 dB over the floor at 0.37–0.43 tap is kept beside the "
                   "echo in one sector: the converged joint least-squares fit itself "
                   "falls short, not one detector")
@pytest.mark.parametrize(("distance_m", "seed"), [(0.3, 1), (0.5, 2), (0.7, 3)])
def test_leakage_residue_near_zero_delay_is_within_3_db_of_thermal_and_the_gain_bound(
        distance_m, seed):
    sim, (cir, echoes) = sweep(distance_m, below_leak_db=20.0, seed=seed)
    thermal = thermal_per_tap(sim)
    # the premise: the leakage stands ~110 dB over thermal and the echo inside its tap
    assert 10 * np.log10(abs(sim.leakage_coupling[0]) ** 2 / thermal) > 100.0
    assert 2 * distance_m / 3e8 * RADIO.sample_rate_hz < 0.5
    floors, excess = [], []
    for row, sector in enumerate(cir.sectors):
        ideal = sim.ideal_cir(sector, N)  # the echo alone: what should remain
        floors.append(np.mean(np.abs(cir.taps[row, NEAR] - ideal[NEAR]) ** 2) / thermal)
        excess.append(leakage_gain_excess(sim, sector, thermal))
    bound = 10 ** (FLOOR_DB / 10) + GAIN_ERROR_SPREAD * np.mean(excess)
    assert np.mean(floors) <= bound, (np.round(10 * np.log10(floors), 1),
                                      10 * np.log10(bound))
    true_m = sim.path_delays_m()[0][1]
    wall = [e for e in echoes[0].echoes if abs(e.range_m - true_m) < 0.5]
    assert len(wall) == 1
    sigma_m = wall[0].sigma_s * 3e8 / 2
    assert abs(wall[0].range_m - true_m) <= SIGMAS * sigma_m, (wall[0].range_m, sigma_m)
    # it overlaps the leakage: flagged, and its σ the joint bound (above the single-path one)
    assert wall[0].flags & EchoFlags.LEAKAGE_OVERLAP
    snr = 10 ** (wall[0].snr_db / 10)
    assert wall[0].sigma_s > 1.5 * crb_delay(snr, RADIO.sample_rate_hz / math.sqrt(12))


@pytest.mark.parametrize(("distance_m", "seed"), [(0.3, 1), (0.5, 2), (0.7, 3)])
def test_the_joint_fit_finds_an_echo_inside_the_leakages_tap_within_its_joint_sigma(
        distance_m, seed):
    # the echo of the sector facing the wall, 20 dB under the leakage and inside its first
    # tap: with the joint fit (DetectorConfig.joint_leakage) it is found within 4 σ of its
    # true range, flagged LEAKAGE_OVERLAP, its σ the joint bound (above the single-path
    # one); without it, the leakage fit's free delay shift absorbs part of the echo
    sim, (_, echoes) = sweep(distance_m, below_leak_db=20.0, seed=seed)
    true_m = sim.path_delays_m()[0][1]
    near = [e for e in echoes[0].echoes if abs(e.range_m - true_m) < 0.5]
    assert near
    wall = max(near, key=lambda e: e.snr_db)
    sigma_m = wall.sigma_s * 3e8 / 2
    assert abs(wall.range_m - true_m) <= SIGMAS * sigma_m, (wall.range_m, true_m, sigma_m)
    assert wall.flags & EchoFlags.LEAKAGE_OVERLAP
    snr = 10 ** (wall.snr_db / 10)
    assert wall.sigma_s > 1.5 * crb_delay(snr, RADIO.sample_rate_hz / math.sqrt(12))
    _, (_, plain) = sweep(distance_m, below_leak_db=20.0, seed=seed, joint=False)
    before = [e for e in plain[0].echoes if abs(e.range_m - true_m) < 0.5]
    assert not before or all(abs(e.range_m - true_m) > SIGMAS * e.sigma_s * 3e8 / 2
                             for e in before)


def test_an_echo_the_joint_fit_cannot_tell_from_the_leakage_gets_a_finite_sigma():
    # concrete-room pair 3 (full chain): node 1's sector 4 holds an echo so close to the
    # leakage that the joint Fisher information is singular; its σ is the guard's uniform
    # spread (2 · 1.5 taps / √12 = 0.87 tap), the pair is estimated, no wall left unseen
    from sectormap.estimator.evaluate import evaluate_pair

    r = evaluate_pair("concrete-room", 3, "robust", joint_leakage=True)
    assert not r.error, r.error
    assert all(math.isfinite(w) for w in r.walls_m)
