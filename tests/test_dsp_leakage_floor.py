"""The CIR floor near zero delay after leakage removal, on simulated ADC dwells, against
the thermal noise the radio's physics predicts; and a wall echo inside the first tap of
the leakage (0.3–0.7 m) found with a ranging error consistent with its σ."""

from __future__ import annotations

import math

import numpy as np
import pytest
from test_dsp_calibration import one_wall_scene

from sectormap.dsp import SequenceSpec, measure_calibration, process_sweep
from sectormap.firmware_iface.base import ADC_FULL_SCALE_CODE, RadioConfig
from sectormap.firmware_iface.sim.channel import ChannelSimulator

pytestmark = pytest.mark.usefixtures("compiled_detector")

RADIO = RadioConfig()
N = RADIO.sequence_length
SPEC = SequenceSpec("zc", N, 1)
TX = SPEC.generate()
LATER = 10 * int(RADIO.sample_rate_hz)  # 10 s after the calibration: the leakage drifted
NEAR = np.r_[N - 4:N, 0:8]  # −40 ns … +80 ns: the leakage, a 0.3–0.7 m echo and their tails
FLOOR_DB = 3.0  # residual ≤ 2× thermal: leakage and echo misfit at most the noise itself
SIGMAS = 4.0


def thermal_per_tap(sim: ChannelSimulator) -> float:
    """Thermal noise power per calibrated CIR tap (power gain relative to TX): complex
    noise 2σ² codes² per sample, averaged over M periods and correlated over N samples of a
    unit-power sequence, over the system gain² in codes."""
    r = sim.radio
    return 2 * sim.noise_sigma_codes ** 2 / (r.periods * r.sequence_length * sim.adc_scale ** 2)


def sweep(distance_m: float, below_leak_db: float, seed: int):
    probe = ChannelSimulator(one_wall_scene(1e-3, distance_m), radio=RADIO, seed=seed)
    ratio = abs(probe.leakage_coupling[0]) ** 2 / abs(probe.path_gains[0, 0]) ** 2
    gain = 1e-3 * math.sqrt(ratio / 10 ** (below_leak_db / 10))
    sim = ChannelSimulator(one_wall_scene(gain, distance_m), radio=RADIO, seed=seed)
    twin = sim.without_room()
    cal = measure_calibration([twin.sweep_captures(TX, 0, 0)], SPEC, device="sim:node=1",
                              system_delay_s=sim.system_delay_s,
                              system_gain=sim.adc_scale / ADC_FULL_SCALE_CODE)
    return sim, process_sweep(sim.sweep_captures(TX, 7, LATER), SPEC, cal)


@pytest.mark.xfail(strict=True, reason="issue 13: the per-sweep leakage fit alternates with "
                   "an echo inside its tap (ρ ≈ 0.9) and its delay shift absorbs the echo: "
                   "the residue stands 30–90 dB over thermal and the echo is pulled by "
                   "decimetres with a σ of micrometres")
@pytest.mark.parametrize(("distance_m", "seed"), [(0.3, 1), (0.5, 2), (0.7, 3)])
def test_leakage_residue_near_zero_delay_is_within_3_db_of_thermal(distance_m, seed):
    sim, (cir, echoes) = sweep(distance_m, below_leak_db=20.0, seed=seed)
    thermal = thermal_per_tap(sim)
    # the premise: the leakage stands ~110 dB over thermal and the echo inside its tap
    assert 10 * np.log10(abs(sim.leakage_coupling[0]) ** 2 / thermal) > 100.0
    assert 2 * distance_m / 3e8 * RADIO.sample_rate_hz < 0.5
    floors = []
    for row, sector in enumerate(cir.sectors):
        ideal = sim.ideal_cir(sector, N)  # the echo alone: what should remain
        floors.append(10 * np.log10(np.mean(np.abs(cir.taps[row, NEAR] - ideal[NEAR]) ** 2)
                                    / thermal))
    assert max(floors) <= FLOOR_DB, np.round(floors, 1)
    true_m = sim.path_delays_m()[0][1]
    wall = [e for e in echoes[0].echoes if abs(e.range_m - true_m) < 0.5]
    assert len(wall) == 1
    sigma_m = wall[0].sigma_s * 3e8 / 2
    assert abs(wall[0].range_m - true_m) <= SIGMAS * sigma_m, (wall[0].range_m, sigma_m)
