"""Echo detection: sub-sample RTT against the Cramér–Rao bound, resolution, CLEAN, OS-CFAR,
the paper's rule, flags and bad input.

Synthetic CIRs are built here, independently of the DSP: a band-limited pulse (every FFT
bin of a 100 Msps, N-tap CIR, i.e. a flat 100 MHz spectrum) delayed exactly in the
frequency domain, plus complex white Gaussian noise of variance σ² per tap. SNR is the
post-correlation SNR |a|²/σ² of the peak tap of an integer-delay pulse (= the pulse energy
SNR, since Σ_k |p[k]|² = 1 for this pulse).
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from sectormap.dsp import (
    CIR,
    DetectorConfig,
    EchoFlags,
    crb_delay,
    crb_delay_samples,
    detect_echoes,
    os_cfar_alpha,
    paper_rule,
)
from sectormap.dsp.detect import os_cfar_threshold
from sectormap.firmware_iface.base import DEFAULT_MAX_ECHO_RANGE_M, CaptureFlags, ConfigError
from sectormap.firmware_iface.base import SPEED_OF_LIGHT_M_S as C

FS = 100e6
N = 1024
FREQ = np.fft.fftfreq(N)  # cycles per sample
FLAT = np.ones(N, complex)  # the pulse spectrum the detector is told about
BETA = math.sqrt(np.mean(FREQ ** 2))  # RMS bandwidth of the flat spectrum, cycles/sample

pytestmark = pytest.mark.usefixtures("compiled_detector")


def pulse_taps(delay_samples: float, amp: complex) -> np.ndarray:
    return np.fft.ifft(amp * np.exp(-2j * np.pi * FREQ * delay_samples))


def make_cir(rows: list[np.ndarray], noise_power: float, flags: tuple[int, ...] = ()) -> CIR:
    taps = np.stack(rows).astype(np.complex64)
    return CIR(node_id=1, sweep_id=0, sectors=tuple(range(len(rows))), sample_rate_hz=FS,
               taps=taps, delay_s=np.arange(N) / FS,
               noise_power=np.full(len(rows), noise_power), flags=flags or (0,) * len(rows))


def noise(rng: np.random.Generator, sigma2: float, shape=(N,)) -> np.ndarray:
    return (rng.standard_normal(shape) + 1j * rng.standard_normal(shape)) * math.sqrt(sigma2 / 2)


@pytest.mark.parametrize("compiled", [True, False], ids=["compiled", "spectral"])
@pytest.mark.parametrize("snr_db", [15.0, 20.0, 30.0, 40.0])
def test_isolated_echo_rtt_spread_within_1p5_crb_and_bias_under_1cm(snr_db, compiled):
    rng = np.random.default_rng(int(snr_db))
    cfg = DetectorConfig(compiled=compiled)
    trials = 160
    sigma2 = 10 ** (-snr_db / 10)
    true_range_m = 4.321
    true_delay = 2 * true_range_m / C * FS
    errors_m = []
    missed = 0
    rows = []
    for _ in range(trials):
        amp = np.exp(1j * rng.uniform(0, 2 * np.pi))
        rows.append(pulse_taps(true_delay, amp) + noise(rng, sigma2))
    # 8 rows per call, as a sweep of 8 sectors
    for lo in range(0, trials, 8):
        found, _ = detect_echoes(make_cir(rows[lo:lo + 8], sigma2), FLAT, config=cfg)
        for se in found:
            near = [e for e in se.echoes if abs(e.range_m - true_range_m) < 0.75]
            if not near:
                missed += 1
                continue
            errors_m.append(max(near, key=lambda e: e.snr_db).range_m - true_range_m)
    errors_m = np.array(errors_m)
    crb_m = 1.0 / (2 * np.pi * BETA * math.sqrt(2 * 10 ** (snr_db / 10))) / FS * C / 2
    # detection probability at the default Pfa (1e-4 per cell): >= 95 % at 15 dB, >= 99 %
    # from 20 dB (the threshold sits 9.6 dB above the noise, the echo straddles cells)
    assert missed <= (trials * 5 // 100 if snr_db < 20 else trials // 100)
    assert np.std(errors_m) <= 1.5 * crb_m
    assert abs(np.mean(errors_m)) < 0.01


def test_reported_sigma_matches_the_crb_and_snr_is_the_post_correlation_snr():
    rng = np.random.default_rng(7)
    sigma2 = 1e-3  # 30 dB
    cir = make_cir([pulse_taps(37.25, 1.0) + noise(rng, sigma2)], sigma2)
    (se,), _ = detect_echoes(cir, FLAT)
    echo = max(se.echoes, key=lambda e: e.snr_db)
    # floor: median of 384 tail taps (~0.3 dB); |a|² at 30 dB: ~0.3 dB
    assert echo.snr_db == pytest.approx(30.0, abs=1.0)
    crb_s = 1.0 / (2 * np.pi * BETA * math.sqrt(2 * 10 ** (echo.snr_db / 10))) / FS
    assert echo.sigma_s == pytest.approx(crb_s, rel=1e-6)
    assert abs(echo.amplitude) == pytest.approx(1.0, abs=0.1)


def test_two_echoes_1p5_m_apart_are_both_detected():
    rng = np.random.default_rng(3)
    sigma2 = 10 ** (-40 / 10)
    r1, r2 = 3.2, 4.7  # 1.5 m: one 100 MHz resolution cell
    d1, d2 = (2 * r / C * FS for r in (r1, r2))
    taps = pulse_taps(d1, 1.0) + pulse_taps(d2, 0.6 * np.exp(1.1j)) + noise(rng, sigma2)
    (se,), _ = detect_echoes(make_cir([taps], sigma2), FLAT)
    ranges = sorted(e.range_m for e in se.echoes if e.snr_db > 20)
    assert len(ranges) == 2
    assert ranges[0] == pytest.approx(r1, abs=0.05)
    assert ranges[1] == pytest.approx(r2, abs=0.05)


def test_weak_echo_behind_a_strong_one_is_found_after_subtraction():
    rng = np.random.default_rng(11)
    sigma2 = 10 ** (-60 / 10)  # strong echo at 60 dB
    strong_d, weak_d = 20.5, 26.5  # the weak one sits on the strong one's sidelobes
    weak_amp = 10 ** (-35 / 20)  # 35 dB below: under the strong pulse's sidelobe level there
    taps = pulse_taps(strong_d, 1.0) + pulse_taps(weak_d, weak_amp) + noise(rng, sigma2)
    sidelobe_db = 20 * np.log10(abs(pulse_taps(strong_d, 1.0)[26]))
    assert sidelobe_db > -35.0  # the premise: the weak echo hides below the sidelobes
    (se,), _ = detect_echoes(make_cir([taps], sigma2), FLAT)
    delays = [e.rtt_s * FS for e in se.echoes]
    assert any(abs(d - weak_d) < 0.05 for d in delays)
    assert any(abs(d - strong_d) < 0.01 for d in delays)
    # and no ghost echo from the strong pulse's sidelobes
    assert all(abs(d - strong_d) < 0.1 or abs(d - weak_d) < 0.1 for d in delays
               if 0 < d < 100)


def test_paper_rule_gives_rtt_and_rtt_plus_one_over_bandwidth():
    taps = np.zeros(N, complex)
    taps[2] = 1.0  # strongest peak 20 ns
    taps[7] = 0.3
    cir = make_cir([taps], 1e-6)
    ((rtt, rtt_plus),) = paper_rule(cir, bandwidth_hz=100e6)
    assert rtt == 20e-9
    assert rtt_plus - rtt == pytest.approx(1.0 / 100e6, rel=1e-12)
    d1, d2 = C / 2 * rtt, C / 2 * rtt_plus
    # the paper: "RTT 20 ns ... between 3 m and 4.5 m" (with c = 3e8 m/s)
    assert d1 == pytest.approx(3.0, abs=0.01)
    assert d2 == pytest.approx(4.5, abs=0.01)
    assert d2 - d1 == pytest.approx(C / 2 / 100e6, abs=1e-12)  # 1.499 m interval


def test_paper_rule_can_skip_the_leakage_region():
    taps = np.zeros(N, complex)
    taps[0] = 10.0  # leakage at 0 ns
    taps[4] = 1.0
    ((rtt, _),) = paper_rule(make_cir([taps], 1e-6), bandwidth_hz=100e6, min_delay_s=5e-9)
    assert rtt == 40e-9


def test_os_cfar_false_alarm_rate_matches_its_design():
    rng = np.random.default_rng(5)
    pfa = 1e-2
    alpha = os_cfar_alpha(32, 24, pfa)
    power = rng.exponential(1.0, size=(40, N))
    thr = os_cfar_threshold(power, 16, 2, 24, alpha)
    rate = np.mean(power > thr)
    assert rate == pytest.approx(pfa, rel=0.2)


def test_noise_only_cir_gives_few_false_echoes():
    rng = np.random.default_rng(9)
    cfg = DetectorConfig(pfa=1e-4)
    found, _ = detect_echoes(make_cir([noise(rng, 1.0) for _ in range(8)], 1.0), FLAT,
                             config=cfg)
    n_false = sum(len(se.echoes) for se in found)
    # 8 rows × (N/2 + 1) search taps on a half-sample grid at Pfa 1e-4: ~0.8 expected
    assert n_false <= 4
    assert all(se.flags & EchoFlags.LOW_SNR for se in found if not se.echoes)


def test_noise_floor_is_reported_in_db():
    rng = np.random.default_rng(2)
    from sectormap.dsp import noise_power_from_tail
    est = noise_power_from_tail(noise(rng, 4e-6, (8, N)))
    # a median over 384 tail taps: ~0.3 dB standard error
    assert np.allclose(10 * np.log10(est), 10 * np.log10(4e-6), atol=1.0)


def test_flags_strongest_first_path_zero_delay_and_clipped():
    rng = np.random.default_rng(1)
    sigma2 = 1e-6
    row_a = pulse_taps(0.0, 3.0) + pulse_taps(30.3, 0.1) + noise(rng, sigma2)  # max at 0 ns
    row_b = pulse_taps(12.2, 0.05) + pulse_taps(30.3, 1.0) + noise(rng, sigma2)
    cir = make_cir([row_a, row_b], sigma2, flags=(0, int(CaptureFlags.CLIPPED)))
    (a, b), _ = detect_echoes(cir, FLAT)
    assert a.flags & EchoFlags.ZERO_DELAY_MAX
    strongest_a = [e for e in a.echoes if e.flags & EchoFlags.STRONGEST]
    assert len(strongest_a) == 1 and abs(strongest_a[0].rtt_s) < 1e-10
    assert not b.flags & EchoFlags.ZERO_DELAY_MAX
    first_b = [e for e in b.echoes if e.flags & EchoFlags.FIRST_PATH]
    assert len(first_b) == 1
    assert abs(first_b[0].rtt_s - 12.2 / FS) < 5 * first_b[0].sigma_s
    assert all(e.flags & EchoFlags.CLIPPED for e in b.echoes)
    assert b.flags & EchoFlags.CLIPPED and not a.flags & EchoFlags.CLIPPED
    assert [e.rtt_s for e in b.echoes] == sorted(e.rtt_s for e in b.echoes)


def test_low_snr_echo_is_flagged():
    rng = np.random.default_rng(4)
    sigma2 = 1.0
    taps = pulse_taps(50.0, math.sqrt(10 ** 1.25)) + noise(rng, sigma2)  # 12.5 dB
    (se,), _ = detect_echoes(make_cir([taps], sigma2), FLAT)
    near = [e for e in se.echoes if abs(e.rtt_s * FS - 50.0) < 0.5]
    assert near and near[0].flags & EchoFlags.LOW_SNR


def test_detector_config_rejects_nonsense():
    with pytest.raises(ConfigError):
        DetectorConfig(pfa=0.0)
    with pytest.raises(ConfigError):
        DetectorConfig(max_echoes=0)
    with pytest.raises(ConfigError):
        detect_echoes(make_cir([np.ones(N)], 1.0), np.ones(N - 1))


def test_all_zero_cir_gives_no_echo_and_a_low_snr_sector():
    (se,), _ = detect_echoes(make_cir([np.zeros(N)], 0.0), FLAT)
    assert se.echoes == ()
    assert se.flags & EchoFlags.LOW_SNR


# the default search reaches DEFAULT_MAX_ECHO_RANGE_M (150 m: 100 taps); max_delay_s=None
# searches the whole first half of the period
SEARCH_DEFAULT = DetectorConfig()
SEARCH_ALL = DetectorConfig(max_delay_s=None)


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(delay=st.floats(1.0, 400.0), snr_db=st.floats(25.0, 70.0),
       phase=st.floats(0.0, 6.28), seed=st.integers(0, 2 ** 16))
def test_any_single_echo_is_found_within_a_few_crb(delay, snr_db, phase, seed):
    rng = np.random.default_rng(seed)
    sigma2 = 10 ** (-snr_db / 10)
    taps = pulse_taps(delay, np.exp(1j * phase)) + noise(rng, sigma2)
    cfg = SEARCH_DEFAULT if delay < 2 * DEFAULT_MAX_ECHO_RANGE_M / C * FS - 1 else SEARCH_ALL
    (se,), _ = detect_echoes(make_cir([taps], sigma2), FLAT, config=cfg)
    best = max(se.echoes, key=lambda e: e.snr_db)
    crb = 1.0 / (2 * np.pi * BETA * math.sqrt(2 * 10 ** (snr_db / 10)))
    assert abs(best.rtt_s * FS - delay) < max(6 * crb, 1e-4)
    assert best.snr_db == pytest.approx(snr_db, abs=2.0)


def test_unresolved_flags_exactly_the_echoes_within_one_tap_of_a_stronger_one():
    # walls 1.0 m and 1.12 m (0.8 tap apart, 60 and 50 dB: CLEAN leaves residue beside
    # them) and a lone echo at 3 m
    rng = np.random.default_rng(11)
    sigma2 = 1e-6
    d_a, d_b, d_c = (2 * r / C * FS for r in (1.0, 1.12, 3.0))
    row = (pulse_taps(d_a, 1.0) + pulse_taps(d_b, 10 ** (-10 / 20) * 1j)
           + pulse_taps(d_c, 10 ** (-5 / 20)) + noise(rng, sigma2))
    (se,), _ = detect_echoes(make_cir([row], sigma2), FLAT)
    tap_s = 1.0 / FS
    for e in se.echoes:
        stronger_near = any(o.snr_db > e.snr_db and abs(o.rtt_s - e.rtt_s) < tap_s
                            for o in se.echoes)
        assert bool(e.flags & EchoFlags.UNRESOLVED) == stronger_near, e
    lone = [e for e in se.echoes if abs(e.range_m - 3.0) < 0.05]
    assert len(lone) == 1 and not lone[0].flags & EchoFlags.UNRESOLVED
    strongest = max(se.echoes, key=lambda e: e.snr_db)
    assert strongest.flags & EchoFlags.STRONGEST
    assert not strongest.flags & EchoFlags.UNRESOLVED


def test_reported_sigma_is_the_cramer_rao_bound_of_the_reported_snr():
    rng = np.random.default_rng(12)
    sigma2 = 1e-4
    row = pulse_taps(2 * 5.0 / C * FS, 1.0) + noise(rng, sigma2)
    (se,), _ = detect_echoes(make_cir([row], sigma2), FLAT)
    for e in se.echoes:
        snr = 10 ** (e.snr_db / 10)
        crb_s = 1.0 / (2 * math.pi * BETA * math.sqrt(2 * snr)) / FS
        assert e.sigma_s == pytest.approx(crb_s, rel=1e-9)


def test_the_crb_is_one_formula_for_one_echo_and_for_arrays():
    # 1/(2π·β·√(2·SNR)) written out here; the per-echo (scalar) and the array forms are the
    # same floating-point operations, so they agree bit for bit
    snr = np.concatenate([np.logspace(-3, 12, 301), [0.0, -1.0, np.nan]])
    arr = crb_delay_samples(snr, BETA)
    one = np.array([crb_delay(float(x), BETA) for x in snr])
    assert np.array_equal(arr, one)
    ok = snr > 0
    np.testing.assert_allclose(arr[ok], 1.0 / (2 * np.pi * BETA * np.sqrt(2 * snr[ok])),
                               rtol=1e-15)
    assert np.all(np.isinf(arr[~ok]))
    # in seconds for a bandwidth in Hz: a flat 100 MHz band at 40 dB, 28.9 MHz RMS
    assert crb_delay(1e4, 100e6 / math.sqrt(12)) == pytest.approx(
        math.sqrt(12) / (2 * math.pi * 100e6 * math.sqrt(2e4)), rel=1e-15)


def test_the_estimators_fast_path_states_the_same_crb():
    from sectormap.estimator.cir_echoes import _crb_sigma_s
    for snr in (10.0, 1e3, 1e6, 1e9):
        want = 1.0 / (2 * math.pi * (100e6 / math.sqrt(12)) * math.sqrt(2 * snr))
        assert _crb_sigma_s(snr, 100e6) == pytest.approx(want, rel=1e-15)
    # its SNR floor (1e-3): a finite σ for an echo of no power
    assert _crb_sigma_s(0.0, 100e6) == _crb_sigma_s(1e-3, 100e6)


def test_warm_up_holds_a_ctrl_c_back_until_the_kernels_are_compiled(monkeypatch):
    # an interrupt inside numba's compiler leaves a kernel half-built ("no compiled object
    # yet" on the next call): warm_up lets its compilations finish, then hands the
    # SIGINT to the handler that was in place (KeyboardInterrupt here) and restores it
    import os
    import signal

    from sectormap.dsp import detect as detect_mod

    finished = []

    def compile_interrupted() -> float:
        os.kill(os.getpid(), signal.SIGINT)  # Ctrl-C while "compiling"
        total = sum(range(100_000))  # bytecode on which Python runs pending handlers
        finished.append(total)
        return 1.0

    monkeypatch.setattr(detect_mod, "_warm_up", compile_interrupted)
    before = signal.getsignal(signal.SIGINT)
    with pytest.raises(KeyboardInterrupt):
        detect_mod.warm_up()
    assert finished == [sum(range(100_000))]  # the compilations ran to their end
    assert signal.getsignal(signal.SIGINT) is before
