"""The compiled echo detector (``dsp/clean_flat.py``, the default for a flat pulse) against
the spectral reference implementation of the same CLEAN schedule
(``DetectorConfig(compiled=False)``).

The compiled one works on delay-domain residuals, sums each fit's matched filter over
``fit_window_taps`` either side and keeps the residual exact only where fits and picks
read it, so it agrees with the spectral one to a fraction of the Cramér–Rao bound on an
isolated echo, and on every echo of resolvable reflectors down to 40 dB below a sector's
strongest: the walls and corners the estimator uses. On dense paper-room clusters (several
paths within one tap, where the decomposition into echoes is ill-conditioned: both splits
fit the data as well) they agree to millimetres on the strongest echo and to a centimetre
or so on the others.
"""

from __future__ import annotations

import logging
import math
import sys

import numpy as np
import pytest
from test_dsp_detect import FLAT, FS, N, make_cir, noise, pulse_taps
from test_dsp_reference import RADIO, SPEC, calibrated_sweep, external_scene

import sectormap.dsp
from sectormap.dsp import DetectorConfig, EchoFlags, detect_echoes, process_sweep
from sectormap.dsp import detect as detect_mod
from sectormap.firmware_iface.base import SPEED_OF_LIGHT_M_S as C
from sectormap.firmware_iface.sim.channel import ChannelSimulator
from sectormap.firmware_iface.sim.scene import load_scene

pytestmark = pytest.mark.usefixtures("compiled_detector")

SPECTRAL = DetectorConfig(compiled=False)
RANGE_PER_TAP_M = 1.5  # c / (2·100 MHz)


def _strongest(se):
    return max(se.echoes, key=lambda e: e.snr_db)


@pytest.mark.parametrize("seed", range(12))
def test_isolated_echo_matches_the_spectral_detector_within_a_quarter_of_the_crb(seed):
    rng = np.random.default_rng(seed)
    snr_db = rng.uniform(15.0, 60.0)
    delay = rng.uniform(1.0, 95.0)
    sigma2 = 10 ** (-snr_db / 10)
    taps = pulse_taps(delay, np.exp(1j * rng.uniform(0, 2 * np.pi))) + noise(rng, sigma2)
    cir = make_cir([taps], sigma2)
    (ref,), _ = detect_echoes(cir, FLAT, config=SPECTRAL)
    (got,), _ = detect_echoes(cir, FLAT)
    a, b = _strongest(ref), _strongest(got)
    assert abs(a.rtt_s - b.rtt_s) < 0.3 * a.sigma_s
    assert abs(a.snr_db - b.snr_db) < 0.1
    assert abs(b.rtt_s * FS - delay) < 6 * a.sigma_s * FS


def test_echoes_one_tap_apart_are_found_as_often_and_as_accurately_as_by_the_spectral_one():
    # two walls 1.5 m apart (1/B), 6 dB apart, 15–60 dB: what each detector misses and how
    # far its delays land from the truth (m of range)
    missed = {"spectral": 0, "compiled": 0}
    errors: dict[str, list[float]] = {"spectral": [], "compiled": []}
    for seed in range(60):
        rng = np.random.default_rng(1000 + seed)
        sigma2 = 10 ** (-rng.uniform(15.0, 60.0) / 10)
        delay = rng.uniform(1.0, 95.0)
        taps = (pulse_taps(delay, 1.0)
                + pulse_taps(delay + 1.0, 0.5 * np.exp(1j * rng.uniform(0, 2 * np.pi)))
                + noise(rng, sigma2))
        cir = make_cir([taps], sigma2)
        for name, cfg in (("spectral", SPECTRAL), ("compiled", DetectorConfig())):
            (se,), _ = detect_echoes(cir, FLAT, config=cfg)
            t = np.array([e.rtt_s * FS for e in se.echoes])
            for true in (delay, delay + 1.0):
                d = float(np.min(np.abs(t - true))) if t.size else np.inf
                if d > 0.3:
                    missed[name] += 1
                else:
                    errors[name].append(d * RANGE_PER_TAP_M)
    assert missed["compiled"] <= missed["spectral"] + 2
    med_s, med_c = np.median(errors["spectral"]), np.median(errors["compiled"])
    assert med_c < 1.1 * med_s + 0.005  # within 10 % (or 5 mm) of the reference's median


# six reflectors 3 m apart in range (2.7 … 12.7 taps: resolvable, and clear of the
# leakage): "walls" at the sector boresights 0, 90, 180, 270°, "corners" at 45 and 225°,
# each (range m, complex isotropic gain, azimuth deg). Every sector sees all six through
# its pattern, from its boresight wall down to 40 dB below it.
REFLECTORS = [((2.7 + 2.0 * i) / FS * C / 2,
               (1.5e-5 if az % 90 == 0 else 5e-6) * (4.0 / ((2.7 + 2.0 * i) / FS * C / 2))
               * complex(math.cos(0.7 + 2.3 * i), math.sin(0.7 + 2.3 * i)), az)
              for i, az in enumerate((0.0, 45.0, 90.0, 180.0, 225.0, 270.0))]
COMPARED_SNR_DB = 20.0  # echoes compared: 5 dB over the LOW_SNR flag (false alarms are
#                         below it: at Pfa 1e-4 a noise cell exceeds 20 dB with e^-100)
MATCH_TAPS = 0.25  # an echo's counterpart: the other detector's echo within a quarter tap
SAME_SPLIT_TAPS = 0.1  # two echo lists are one decomposition: same count, each this close
FLOOR_DB = 0.1  # the two detectors' noise floors: medians of the same residual tail


def _unmatched(a, b, min_snr_db: float) -> list:
    """Echoes of sector echoes ``a`` at or above ``min_snr_db`` (beyond the leakage's tap)
    without a counterpart in ``b`` within :data:`MATCH_TAPS`."""
    return [e for e in a.echoes if e.snr_db >= min_snr_db and abs(e.rtt_s) * FS >= 1.0
            and min((abs(o.rtt_s - e.rtt_s) for o in b.echoes), default=math.inf) * FS
            > MATCH_TAPS]


def test_every_echo_of_walls_and_corners_matches_the_spectral_detector():
    sim = ChannelSimulator(external_scene(REFLECTORS), radio=RADIO, seed=0)
    cal, caps = calibrated_sweep(sim)
    _, ref = process_sweep(caps, SPEC, cal, detector=SPECTRAL)
    _, got = process_sweep(caps, SPEC, cal)
    delay_sigmas = []
    levels = []
    same_split = 0
    for a, b in zip(ref, got, strict=True):
        # neither misses an echo the other finds 20 dB over the noise
        assert not _unmatched(a, b, COMPARED_SNR_DB), f"sector {a.sector}: compiled misses"
        assert not _unmatched(b, a, COMPARED_SNR_DB), f"sector {a.sector}: spectral misses"
        assert abs(a.noise_floor_db - b.noise_floor_db) <= FLOOR_DB
        # echoes are compared one to one where both split the sector the same way (where
        # one keeps a sub-threshold component the other has not, it shares a neighbour's
        # energy: that sector is not a like-for-like comparison)
        if len(a.echoes) != len(b.echoes) or any(
                abs(p.rtt_s - q.rtt_s) * FS >= SAME_SPLIT_TAPS
                for p, q in zip(a.echoes, b.echoes, strict=True)):
            continue
        same_split += 1
        strongest = max(e.snr_db for e in a.echoes)
        for p, q in zip(a.echoes, b.echoes, strict=True):
            if p.snr_db < COMPARED_SNR_DB or abs(p.rtt_s) * FS < 1.0:
                continue
            delay_sigmas.append(abs(q.rtt_s - p.rtt_s) / p.sigma_s)
            levels.append(strongest - p.snr_db)
            # SNR: within one amplitude σ (relative 1/√(2·SNR)) and the floors' difference
            snr_tol = 20 * math.log10(1 + 1 / math.sqrt(2 * 10 ** (p.snr_db / 10))) + FLOOR_DB
            assert abs(q.snr_db - p.snr_db) <= snr_tol, (
                f"sector {a.sector}, {p.rtt_s * 1e9:.3f} ns: SNR {q.snr_db:.3f} vs "
                f"{p.snr_db:.3f} dB (tolerance {snr_tol:.3f})")
    assert same_split >= 6  # of 8 sectors
    levels = np.array(levels)
    # the premise: walls and corners 20–40 dB under their sector's strongest are compared
    assert np.count_nonzero((levels >= 20.0) & (levels <= 40.0)) >= 8
    d = np.array(delay_sigmas)
    assert np.median(d) <= 0.2  # σ: a fifth of the CRB for half of them
    assert np.percentile(d, 95) <= 0.5  # half the CRB for 95 %
    assert d.max() <= 2.0  # and no echo beyond two (the tail: a neighbour fitted late)


def paper_room_sweep(pair: int, node: int, k: int):
    """A calibration on the free-space twin and sweep ``100 + k`` 10 s later (the bench's
    setup) of ``node`` in paper-room placement ``pair``."""
    sim = ChannelSimulator(load_scene("paper-room"), radio=RADIO, pair=pair, node=node, seed=0)
    cal, _ = calibrated_sweep(sim)
    dwell = (RADIO.discard_periods + RADIO.periods) * RADIO.sequence_length
    caps = sim.sweep_captures(SPEC.generate(), 100 + k,
                              10 * int(RADIO.sample_rate_hz) + k * 8 * dwell)
    return caps, cal


def _within(se, db: float) -> int:
    """How many echoes of sector echoes ``se`` are within ``db`` of its strongest."""
    top = max(e.snr_db for e in se.echoes)
    return sum(1 for e in se.echoes if e.snr_db >= top - db)


@pytest.mark.parametrize("key", [(0, 1, 0), (1, 2, 0)])
def test_paper_room_strongest_echoes_match_the_spectral_detector_to_millimetres(key):
    caps, cal = paper_room_sweep(*key)
    _, ref = process_sweep(caps, SPEC, cal, detector=SPECTRAL)
    _, got = process_sweep(caps, SPEC, cal)
    diffs = []
    for a, b in zip(ref, got, strict=True):
        sa = [e for e in a.echoes if e.flags & EchoFlags.STRONGEST]
        sb = [e for e in b.echoes if e.flags & EchoFlags.STRONGEST]
        assert len(sa) == len(sb) == 1
        diffs.append(abs(sa[0].range_m - sb[0].range_m))
        # the echoes within 40 dB of the strongest (the walls and corners): the two split
        # them into as many components, give or take one; fainter ones beside a dense
        # cluster depend on how its residue was shared and are not compared
        assert abs(_within(a, 40.0) - _within(b, 40.0)) <= 1
    assert np.median(diffs) < 0.01  # m
    assert max(diffs) < 0.07  # m: an unresolved cluster split differently


@pytest.mark.parametrize("key", [(0, 1, 0), (1, 2, 0)])
def test_paper_room_every_echo_has_a_spectral_counterpart_within_centimetres(key):
    # dense clusters: the split into echoes is ill-conditioned (several paths within a
    # tap), so the two agree in centimetres, not in CRB σ (which is sub-millimetre here)
    caps, cal = paper_room_sweep(*key)
    _, ref = process_sweep(caps, SPEC, cal, detector=SPECTRAL)
    _, got = process_sweep(caps, SPEC, cal)
    found, diffs = 0, []
    for a, b in zip(ref, got, strict=True):
        for x, y in ((a, b), (b, a)):
            for e in x.echoes:
                if e.snr_db < 30.0:  # 30 dB: every wall and corner echo of the room
                    continue
                m = min(y.echoes, key=lambda o: abs(o.rtt_s - e.rtt_s))
                found += 1
                if abs(m.rtt_s - e.rtt_s) * FS <= MATCH_TAPS:
                    diffs.append(abs(m.range_m - e.range_m))
    assert len(diffs) >= 0.95 * found  # each finds 95 % of the other's echoes
    assert np.median(diffs) < 0.02  # m
    assert np.percentile(diffs, 90) < 0.10  # m


def test_non_flat_pulse_takes_the_spectral_path():
    rng = np.random.default_rng(5)
    taper = np.fft.ifftshift(np.hanning(N)) * 2.0  # a Hann-shaped pulse spectrum
    taps = np.fft.ifft(taper * np.exp(-2j * np.pi * np.fft.fftfreq(N) * 20.3)) * N / taper.sum()
    cir = make_cir([taps + noise(rng, 1e-6)], 1e-6)
    a, _ = detect_echoes(cir, taper, config=SPECTRAL)
    b, _ = detect_echoes(cir, taper)
    assert a == b


def test_without_numba_the_spectral_path_runs_and_says_so(monkeypatch, caplog):
    rng = np.random.default_rng(6)
    taps = pulse_taps(30.4, 1.0) + noise(rng, 1e-4)
    cir = make_cir([taps], 1e-4)
    ref, _ = detect_echoes(cir, FLAT, config=SPECTRAL)
    detect_mod._compiled_available.cache_clear()
    monkeypatch.setitem(sys.modules, "sectormap.dsp.clean_flat", None)  # import fails
    monkeypatch.delattr(sectormap.dsp, "clean_flat", raising=False)
    try:
        with caplog.at_level(logging.WARNING, logger="sectormap.dsp.detect"):
            got, _ = detect_echoes(cir, FLAT)
    finally:
        detect_mod._compiled_available.cache_clear()
    assert got == ref
    assert any("numba is not available" in r.getMessage() for r in caplog.records)
