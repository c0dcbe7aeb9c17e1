"""Both echo detectors against physical truth: the channel simulator's paths.

The simulator (``firmware_iface/sim/channel.py``) synthesises every sector's samples from
a list of propagation paths, each with a round-trip delay ``delay_s`` and a complex gain;
it applies the TX antenna and the sector's RX pattern (``ChannelSimulator.path_gains``
``[8, P]``: the path's complex amplitude relative to the TX amplitude as that sector
receives it, carrier phase included), the leakage, the pipeline delay, thermal noise and
the ADC. A calibration measured on its free-space twin (``without_room``: same radio and
leakage, no paths) with the simulator's system gain makes ``|tap|²`` the path power gain
relative to TX power and the delay axis the over-the-air round trip (``docs/dsp.md``). So a
path should come out of either detector (compiled: ``DetectorConfig()``; spectral:
``DetectorConfig(compiled=False)``) as an echo at ``rtt_s = delay_s`` with amplitude
``path_gains[sector, path]``. Tolerances:

* **RTT**: |error| ≤ 4σ + :data:`FIT_FLOOR_SAMPLES` + (room only) the companion bias
  below, σ the echo's Cramér–Rao σ. 4σ: a Gaussian error beyond it has probability 6e-5.
  :data:`FIT_FLOOR_SAMPLES` (1e-4 samples, 1 ps, 0.15 mm of range): the sub-sample fit's
  convergence floor (one Newton step a pass), which is what limits an echo tens of dB
  above the noise, and what limits the calibration's own loopback delay (checked here).
* **Power**: the ML amplitude at the fitted delay has a complex Gaussian error of variance
  σ²/E_p (E_p = 1 for the flat pulse), i.e. a relative 1/√(2·SNR) along the phasor: the
  power must lie within ``20·log10(1 ± 4/√(2·SNR))`` dB of the path's, the phase within
  4/√(2·SNR) rad (the system gain is the simulator's, exact).
* **Room (companion bias)**: at 100 MHz (1.5 m of range a tap) a wall's echo merges with
  its wall+floor and wall+ceiling companions (a few tens of centimetres longer) and with
  whatever else lies within half a tap. For a pulse a₀ at τ₀ and weaker ones ε_c·a₀ at
  τ₀ + Δ_c, the single-path fit moves to first order by Re(Σ ε_c Δ_c / (1 + Σ ε_c)), at
  most ``B = Σ|ε_c||Δ_c| / (1 − Σ|ε_c|)``; with 25 % margin (the bound holds to within 10 %
  for Δ up to a tap, checked numerically for up to three companions of total relative
  amplitude ≤ 0.5 at random phases). Only walls whose cluster they dominate are checked
  (Σ|ε| ≤ 0.5 within half a tap, nothing above 0.3 of the wall from ½ to 1½ taps away,
  where CLEAN neither merges nor cleanly separates); the power bound widens by Σ|ε| of
  amplitude.

Scenes are chosen where the paths are resolvable, from each other and from the leakage
(the TX→RX coupling at 0.3 ns, 35 dB below the TX and 40–60 dB above these walls): every
checked path is at least 2.6 taps (4 m) from it. Nearer, its re-fitted residue pulls the
wall (measured: 1.5 taps, 2.2 m: +2 cm, 70σ at 66 dB), and within a tap of zero delay that
residue is itself reported as echoes of up to ~25 dB (the ghost check leaves that tap out).
The two-wall scene keeps its strongest echoes under 50 dB: at 60 dB a strong echo with one
20 dB weaker 4–6 taps away is off by 3–5σ in both detectors (the weaker one, found a CLEAN
iteration later and farther than ``refine_radius_taps``, is not re-fitted against it; the
misfit becomes a component of its own) — a limit of the schedule, not of the channel.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from sectormap.dsp import (
    DetectorConfig,
    EchoFlags,
    SequenceSpec,
    measure_calibration,
    process_sweep,
)
from sectormap.firmware_iface.base import ADC_FULL_SCALE_CODE, RadioConfig
from sectormap.firmware_iface.base import SPEED_OF_LIGHT_M_S as C
from sectormap.firmware_iface.sim.channel import ChannelSimulator
from sectormap.firmware_iface.sim.paths import scene_from_paths
from sectormap.firmware_iface.sim.scene import load_scene, scene_from_dict

pytestmark = pytest.mark.usefixtures("compiled_detector")

RADIO = RadioConfig()
N = RADIO.sequence_length
FS = RADIO.sample_rate_hz
DWELL = (RADIO.discard_periods + RADIO.periods) * N
SPEC = SequenceSpec("zc", N, 1)
TX = SPEC.generate()
FIT_FLOOR_SAMPLES = 1e-4  # the sub-sample fit's convergence floor (see the module doc)
N_SIGMA = 4.0
MIN_SNR_DB = 20.0  # paths checked: at least this far above the sector's noise floor
BIAS_MARGIN = 1.25  # on the first-order companion bound (see the module doc)
MERGE_TAPS = 0.5  # companions this close merge with the wall in one fit
NEIGHBOUR_TAPS = 1.5  # ... and from here on CLEAN separates them
DETECTORS = {"compiled": DetectorConfig(), "spectral": DetectorConfig(compiled=False)}


def external_scene(paths: list[tuple[float, complex, float]]):
    """Node 1 alone with the given paths, each (one-way range m, complex isotropic gain,
    azimuth deg); nothing else (no floor, no ceiling: the paths file replaces the model)."""
    entries = [{"delay_s": 2.0 * r / C, "gain_re": g.real, "gain_im": g.imag,
                "azimuth_deg": az, "elevation_deg": 0.0, "kind": "wall"} for r, g, az in paths]
    return scene_from_paths({
        "schema": "sectormap.paths/1", "name": "walls", "carrier_hz": RADIO.carrier_hz,
        "room": {"width_m": 20.0, "length_m": 20.0, "height_m": 3.0},
        "pairs": [{"nodes": [{"x_m": 10.0, "y_m": 10.0, "z_m": 1.5, "paths": entries},
                             {"x_m": 11.0, "y_m": 10.0, "z_m": 1.5, "paths": []}]}]})


SINGLE_WALL = [(4.0, 3e-5 + 1e-5j, 0.0)]  # 4 m ahead of sector 0 (2.67 taps)
# 4.5 m ahead of sector 0 and 10.5 m at 135° (sector 3): 40 ns apart, each resolvable
TWO_WALLS = [(4.5, 2e-6 - 2e-6j, 0.0), (10.5, -4e-6j, 135.0)]


# a bare 7 × 8 × 2.8 m room (concrete walls and floor, a ceiling-board ceiling), traced by
# the built-in image-source model to third order: two placements that face two walls each
# at 2.2–3.0 m, the other two 4–6 m away (their clusters are dense and not checked)
ROOM = scene_from_dict({
    "name": "test-room",
    "room": {"width_m": 7.0, "length_m": 8.0, "height_m": 2.8,
             "materials": {"left": "concrete", "right": "concrete", "bottom": "concrete",
                           "top": "concrete", "floor": "concrete",
                           "ceiling": "ceiling-board"}},
    "pairs": {"explicit": [[{"x_m": 2.4, "y_m": 3.0}, {"x_m": 4.8, "y_m": 5.4}]]}})
ROOM_WALLS = {0: "right", 2: "top", 4: "left", 6: "bottom"}  # sector facing each wall


def calibrated_sweep(sim: ChannelSimulator, sweep_id: int = 7):
    """A calibration on the free-space twin (two sweeps), and a sweep 2 s later."""
    twin = sim.without_room()
    cal = measure_calibration([twin.sweep_captures(TX, i, i * 8 * DWELL) for i in range(2)],
                              SPEC, device=f"sim:node={sim.node_id}",
                              system_gain=sim.adc_scale / ADC_FULL_SCALE_CODE)
    caps = sim.sweep_captures(TX, sweep_id, 2 * int(FS))
    return cal, caps


def amplitude_tolerance(snr_db: float) -> float:
    """4σ relative amplitude error of the ML amplitude at SNR ``snr_db``: 4/√(2·SNR)."""
    return N_SIGMA / math.sqrt(2.0 * 10.0 ** (snr_db / 10.0))


def check_path(se, delay_s: float, gain: complex, bias_samples: float = 0.0,
               amp_slack: float = 0.0) -> None:
    """The strongest echo of sector echoes ``se`` within one tap of ``delay_s`` is at the
    path's delay (4σ + fit floor + ``bias_samples``) with its power and phase (4σ, widened
    by ``amp_slack`` of relative amplitude)."""
    near = [e for e in se.echoes if abs(e.rtt_s - delay_s) < 1.0 / FS]
    assert near, f"sector {se.sector}: no echo within a tap of {delay_s * 1e9:.3f} ns"
    e = max(near, key=lambda x: x.snr_db)
    tol_s = N_SIGMA * e.sigma_s + (FIT_FLOOR_SAMPLES + bias_samples) / FS
    err = e.rtt_s - delay_s
    assert abs(err) <= tol_s, (f"sector {se.sector}: RTT off by {err * 1e12:.2f} ps "
                               f"({err * C / 2 * 1e3:.3f} mm), tolerance {tol_s * 1e12:.2f} ps")
    k = amplitude_tolerance(e.snr_db) + amp_slack
    ratio = abs(e.amplitude) / abs(gain)
    assert 1.0 - k <= ratio <= 1.0 + k, (
        f"sector {se.sector}: power {20 * math.log10(ratio):+.3f} dB off the path's, "
        f"tolerance {20 * math.log10(1 - k):+.3f} … {20 * math.log10(1 + k):+.3f} dB")
    if amp_slack == 0.0:
        dphi = abs(np.angle(e.amplitude / gain))
        assert dphi <= k, f"sector {se.sector}: phase off by {dphi:.4f} rad, tolerance {k:.4f}"


def check_no_ghost(se, delays_s: list[float]) -> None:
    """Every echo above the LOW_SNR threshold, beyond the leakage's tap, is one of the paths
    (within a tap): no sidelobe, misfit or noise is reported as an echo."""
    for e in se.echoes:
        if e.flags & EchoFlags.LOW_SNR or abs(e.rtt_s) < 1.0 / FS:
            continue
        assert min(abs(e.rtt_s - d) for d in delays_s) < 1.0 / FS, (
            f"sector {se.sector}: echo at {e.rtt_s * 1e9:.3f} ns ({e.snr_db:.1f} dB) is "
            "no path")


def test_the_calibration_recovers_the_system_delay_to_the_fit_floor():
    sim = ChannelSimulator(external_scene(SINGLE_WALL), radio=RADIO, seed=5)
    cal, _ = calibrated_sweep(sim)
    # the loopback delay of the calibration is the simulator's leakage path delay (0.3 ns)
    assert abs(cal.system_delay_s - sim.system_delay_s) <= FIT_FLOOR_SAMPLES / FS


@pytest.mark.parametrize("detector", sorted(DETECTORS))
def test_a_single_wall_is_found_at_its_delay_and_power_in_every_sector(detector):
    # every sector sees the wall through its pattern (boresight +10 dBi, 3 dB down at 45°,
    # the -20 dB floor beyond): 47–68 dB above the noise
    sim = ChannelSimulator(external_scene(SINGLE_WALL), radio=RADIO, seed=5)
    cal, caps = calibrated_sweep(sim)
    _, echoes = process_sweep(caps, SPEC, cal, detector=DETECTORS[detector])
    (path,) = sim.paths
    checked = 0
    for k, se in enumerate(echoes):
        gain = complex(sim.path_gains[k, 0])
        snr_db = 20 * math.log10(abs(gain)) - se.noise_floor_db
        if snr_db >= MIN_SNR_DB:
            check_path(se, path.delay_s, gain)
            checked += 1
        check_no_ghost(se, [path.delay_s])
    assert checked == 8


@pytest.mark.parametrize("detector", sorted(DETECTORS))
def test_two_walls_far_apart_are_each_found_at_their_delay_and_power(detector):
    # every sector sees both, at gains set by its pattern: 26–50 dB above the noise
    sim = ChannelSimulator(external_scene(TWO_WALLS), radio=RADIO, seed=11)
    cal, caps = calibrated_sweep(sim)
    _, echoes = process_sweep(caps, SPEC, cal, detector=DETECTORS[detector])
    delays = [p.delay_s for p in sim.paths]
    assert [round(d * C / 2, 6) for d in delays] == [4.5, 10.5]  # the premise
    checked = 0
    for k, se in enumerate(echoes):
        for i, d in enumerate(delays):
            gain = complex(sim.path_gains[k, i])
            if 20 * math.log10(abs(gain)) - se.noise_floor_db >= MIN_SNR_DB:
                check_path(se, d, gain)
                checked += 1
        check_no_ghost(se, delays)
    assert checked == 16


def dominated_walls(sim: ChannelSimulator) -> list[tuple[int, int, float, float]]:
    """(sector, path index, companion bias bound B·margin in samples, Σ|ε|) of every wall
    whose merged cluster it dominates, in the sector facing it (see the module doc)."""
    delay = np.array([p.delay_s * FS for p in sim.paths])
    out = []
    for sector, wall in ROOM_WALLS.items():
        p = next(i for i, q in enumerate(sim.paths) if q.label == wall)
        rel = np.abs(sim.path_gains[sector]) / abs(sim.path_gains[sector, p])
        dd = delay - delay[p]
        merged = (np.abs(dd) < MERGE_TAPS) & (np.arange(delay.size) != p)
        between = (np.abs(dd) >= MERGE_TAPS) & (np.abs(dd) < NEIGHBOUR_TAPS)
        eps = float(rel[merged].sum())
        if eps <= 0.5 and rel[between].max(initial=0.0) <= 0.3:
            bias = BIAS_MARGIN * float((rel[merged] * np.abs(dd[merged])).sum()) / (1.0 - eps)
            out.append((sector, p, bias, eps))
    return out


@pytest.mark.parametrize("detector", sorted(DETECTORS))
@pytest.mark.parametrize("node", [1, 2])
def test_room_walls_are_found_within_their_companion_bias(detector, node):
    sim = ChannelSimulator(ROOM, radio=RADIO, node=node, seed=3)
    walls = dominated_walls(sim)
    assert len(walls) == 2  # each placement faces two near walls (the premise)
    cal, caps = calibrated_sweep(sim)
    _, echoes = process_sweep(caps, SPEC, cal, detector=DETECTORS[detector])
    for sector, p, bias, eps in walls:
        # the wall+floor and wall+ceiling companions are in the merged cluster
        assert any(q.label in (f"{ROOM_WALLS[sector]}+floor", f"{ROOM_WALLS[sector]}+ceiling")
                   and abs(q.delay_s - sim.paths[p].delay_s) * FS < MERGE_TAPS
                   for q in sim.paths)
        check_path(echoes[sector], sim.paths[p].delay_s, complex(sim.path_gains[sector, p]),
                   bias_samples=bias, amp_slack=eps)


def test_paper_room_sweep_gives_bit_identical_echoes_twice():
    # replay relies on it: the same captures and calibration give the same echoes
    sim = ChannelSimulator(load_scene("paper-room"), radio=RADIO, pair=0, node=1, seed=0)
    cal, caps = calibrated_sweep(sim)
    cir_a, a = process_sweep(caps, SPEC, cal)
    cir_b, b = process_sweep(caps, SPEC, cal)
    assert a == b
    assert cir_a.taps.tobytes() == cir_b.taps.tobytes()
