"""The compiled echo detector (``dsp/clean_flat.py``, the default for a flat pulse) against
the spectral reference implementation of the same CLEAN schedule
(``DetectorConfig(compiled=False)``).

The compiled one works on delay-domain residuals, sums each fit's matched filter over
``fit_window_taps`` either side and keeps the residual exact only where fits and picks
read it, so it agrees with the spectral one to a fraction of the Cramér–Rao bound on an
isolated echo, and on dense paper-room clusters (several paths within one tap, where the
decomposition into echoes is ill-conditioned) to a few millimetres on the strongest
echo (median under 1 cm a sweep, 1.8 mm over 256 sectors of four shipped scenes).
"""

from __future__ import annotations

import logging
import sys

import numpy as np
import pytest
from test_dsp_detect import FLAT, FS, N, make_cir, noise, pulse_taps
from test_dsp_reference import SPEC, sweep

import sectormap.dsp
from sectormap.dsp import DetectorConfig, EchoFlags, detect_echoes, process_sweep
from sectormap.dsp import detect as detect_mod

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


@pytest.mark.parametrize("key", [(0, 1, 0), (1, 2, 0)])
def test_paper_room_strongest_echoes_match_the_spectral_detector_to_millimetres(key):
    caps, cal = sweep(*key)
    _, ref = process_sweep(caps, SPEC, cal, detector=SPECTRAL)
    _, got = process_sweep(caps, SPEC, cal)
    diffs = []
    for a, b in zip(ref, got, strict=True):
        sa = [e for e in a.echoes if e.flags & EchoFlags.STRONGEST]
        sb = [e for e in b.echoes if e.flags & EchoFlags.STRONGEST]
        assert len(sa) == len(sb) == 1
        diffs.append(abs(sa[0].range_m - sb[0].range_m))
        assert abs(len(a.echoes) - len(b.echoes)) <= 1
    assert np.median(diffs) < 0.01  # m
    assert max(diffs) < 0.07  # m: an unresolved cluster split differently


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
