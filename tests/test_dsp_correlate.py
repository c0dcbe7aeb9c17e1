"""Captures → CIRs: averaging, FFT correlation, units, delay axis, tapers and bad input."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from sectormap.dsp import (
    SequenceSpec,
    average_periods,
    calibrated_cirs,
    cir_per_period,
    combine_complementary,
    correlate_captures,
    make_correlator,
    spectral_taper,
)
from sectormap.dsp.errors import CaptureFormatError
from sectormap.firmware_iface.base import SPEED_OF_LIGHT_M_S, Capture, CaptureFlags

pytestmark = pytest.mark.usefixtures("compiled_detector")

FS = 100e6
FULL_SCALE = 32767.0


def received(spec: SequenceSpec, paths: list[tuple[int, complex]], periods: int,
             discard: int, noise_codes: float = 0.0, seed: int = 0,
             transient_codes: float = 0.0) -> np.ndarray:
    """int16 [(discard+periods)·N, 2]: Σ a·x[n − d] per period (codes), plus noise; the
    discarded periods carry an extra switch transient."""
    x = spec.generate()
    one = sum(a * np.roll(x, d) for d, a in paths)
    y = np.tile(one, discard + periods)
    rng = np.random.default_rng(seed)
    y = y + noise_codes * (rng.standard_normal(y.size) + 1j * rng.standard_normal(y.size))
    y[: discard * spec.length] += transient_codes * np.exp(1j * rng.uniform(0, 6, discard *
                                                                             spec.length))
    return np.stack([np.rint(y.real), np.rint(y.imag)], axis=-1).astype(np.int16)


def capture(samples: np.ndarray, spec: SequenceSpec, *, sector: int = 0, periods: int,
            discard: int, fmt: str = "ci16", sweep: int = 0,
            flags: CaptureFlags = CaptureFlags.NONE, rate: float = FS) -> Capture:
    return Capture(node_id=1, sector=sector, sweep_id=sweep, capture_id=sector,
                   sample_offset=0, timestamp_s=0.0, sample_rate_hz=rate, format=fmt,
                   period_length=spec.length, periods=periods, discard_periods=discard,
                   full_scale=FULL_SCALE, samples=samples, flags=flags)


SPEC = SequenceSpec("zc", 64, 1)


def test_path_at_integer_delay_gives_its_amplitude_in_full_scale_units():
    amp = 1200.0 - 500.0j  # ADC codes
    s = received(SPEC, [(5, amp)], periods=8, discard=1)
    cir = correlate_captures([capture(s, SPEC, periods=8, discard=1)],
                             make_correlator(SPEC, FS))
    taps = cir.taps[0]
    # rounding to integer codes limits the match to ~1 code / sqrt(N·M)
    assert abs(taps[5] * FULL_SCALE - amp) < 1.0
    others = np.delete(np.abs(taps) * FULL_SCALE, 5)
    assert others.max() < 1.0
    assert cir.delay_s[5] == pytest.approx(50e-9)
    assert cir.range_m[5] == pytest.approx(SPEED_OF_LIGHT_M_S * 50e-9 / 2)
    assert cir.taps.dtype == np.complex64 and cir.taps.shape == (1, 64)


def test_discarded_period_does_not_reach_the_cir():
    clean = received(SPEC, [(3, 800.0)], periods=4, discard=1)
    dirty = received(SPEC, [(3, 800.0)], periods=4, discard=1, transient_codes=9000.0)
    corr = make_correlator(SPEC, FS)
    a = correlate_captures([capture(clean, SPEC, periods=4, discard=1)], corr).taps
    b = correlate_captures([capture(dirty, SPEC, periods=4, discard=1)], corr).taps
    assert np.array_equal(a, b)


def test_ci32_accumulation_gives_the_same_cir_as_raw_ci16():
    s16 = received(SPEC, [(2, 500.0), (9, 300j)], periods=6, discard=1, noise_codes=5.0)
    acc = s16[SPEC.length:].astype(np.int32).reshape(6, SPEC.length, 2).sum(
        axis=0, dtype=np.int32)
    corr = make_correlator(SPEC, FS)
    a = correlate_captures([capture(s16, SPEC, periods=6, discard=1)], corr).taps
    b = correlate_captures([capture(acc, SPEC, periods=6, discard=0, fmt="ci32")], corr).taps
    assert np.allclose(a, b, atol=1e-7)


def test_average_of_periods_is_exact_integer_mean():
    s = received(SPEC, [(0, 1000.0)], periods=4, discard=2, noise_codes=30.0, seed=4)
    y, clipped = average_periods(capture(s, SPEC, periods=4, discard=2))
    kept = s[2 * SPEC.length:].astype(np.float64).reshape(4, SPEC.length, 2).mean(axis=0)
    assert np.array_equal(y.real, kept[:, 0]) and np.array_equal(y.imag, kept[:, 1])
    assert not clipped


def test_system_delay_and_gain_are_removed_by_the_correlator():
    # a path 20 ns after a 40 ns system delay, gain 0.5 full scale per unit path
    s = received(SPEC, [(6, 0.5 * 0.25 * FULL_SCALE)], periods=4, discard=1)
    corr = make_correlator(SPEC, FS, system_delay_s=40e-9, system_gain=0.5)
    taps = correlate_captures([capture(s, SPEC, periods=4, discard=1)], corr).taps[0]
    assert int(np.argmax(np.abs(taps))) == 2
    assert abs(taps[2]) == pytest.approx(0.25, rel=1e-3)


def test_per_period_cirs_average_to_the_averaged_cir():
    s = received(SPEC, [(4, 700.0)], periods=5, discard=1, noise_codes=8.0)
    cap = capture(s, SPEC, periods=5, discard=1)
    corr = make_correlator(SPEC, FS)
    per = cir_per_period(cap, corr)
    assert per.shape == (5, 64) and per.dtype == np.complex64
    avg = correlate_captures([cap], corr).taps[0]
    assert np.allclose(per.mean(axis=0), avg, atol=1e-6)
    acc = s[64:].astype(np.int32).reshape(5, 64, 2).sum(axis=0, dtype=np.int32)
    with pytest.raises(CaptureFormatError, match="ci32"):
        cir_per_period(capture(acc, SPEC, periods=5, discard=0, fmt="ci32"), corr)


@pytest.mark.parametrize("taper", ["hann", "taylor"])
def test_taper_keeps_unit_peak_and_lowers_far_sidelobes(taper):
    n = 256
    t = spectral_taper(n, taper)
    assert t.mean() == pytest.approx(1.0)
    f = np.fft.fftfreq(n)
    half = 0.5  # a half-sample delay: the worst case for sidelobes
    flat = np.abs(np.fft.ifft(np.exp(-2j * np.pi * f * (10 + half))))
    tapered = np.abs(np.fft.ifft(t * np.exp(-2j * np.pi * f * (10 + half))))
    far = np.r_[20:200]
    assert 20 * np.log10(tapered[far].max() / tapered.max()) < -30.0
    assert 20 * np.log10(flat[far].max() / flat.max()) > -30.0
    assert np.abs(np.fft.ifft(t))[0] == pytest.approx(1.0)


def test_golay_members_combine_into_a_sidelobe_free_cir():
    a_spec = SequenceSpec("golay", 64, member="a")
    b_spec = a_spec.complement()
    paths = [(3, 900.0), (11, -400.0j)]
    cir_a = correlate_captures(
        [capture(received(a_spec, paths, 4, 1), a_spec, periods=4, discard=1)],
        make_correlator(a_spec, FS))
    cir_b = correlate_captures(
        [capture(received(b_spec, paths, 4, 1), b_spec, periods=4, discard=1)],
        make_correlator(b_spec, FS))
    both = combine_complementary(cir_a, cir_b).taps[0] * FULL_SCALE
    assert abs(both[3] - 900.0) < 1.0 and abs(both[11] + 400.0j) < 1.0
    assert np.delete(np.abs(both), [3, 11]).max() < 1.0
    assert np.delete(np.abs(cir_a.taps[0] * FULL_SCALE), [3, 11]).max() > 10.0


# --- bad input -----------------------------------------------------------------------
GOOD = received(SPEC, [(1, 1000.0)], periods=4, discard=1, noise_codes=4.0)


@pytest.mark.parametrize("samples, fmt, match", [
    (GOOD.astype(np.float32), "ci16", "int16"),
    (GOOD.astype(np.int32), "ci16", "int16"),
    (GOOD[:-1], "ci16", "shape"),
    (GOOD.reshape(-1), "ci16", "shape"),
    (GOOD[:, :1], "ci16", "shape"),
    (GOOD, "cf32", "format"),
    (GOOD.astype(np.int32), "ci32", "shape"),
])
def test_malformed_samples_raise_capture_format_error(samples, fmt, match):
    with pytest.raises(CaptureFormatError, match=match):
        correlate_captures([capture(samples, SPEC, periods=4, discard=1, fmt=fmt)],
                           make_correlator(SPEC, FS))


def test_sequence_of_another_length_is_refused():
    other = SequenceSpec("zc", 128, 1)
    with pytest.raises(CaptureFormatError, match="128"):
        correlate_captures([capture(GOOD, SPEC, periods=4, discard=1)],
                           make_correlator(other, FS))
    with pytest.raises(CaptureFormatError, match="128"):
        calibrated_cirs([capture(GOOD, SPEC, periods=4, discard=1)], other)


def test_all_zero_capture_is_refused_naming_it():
    zero = np.zeros_like(GOOD)
    with pytest.raises(CaptureFormatError, match="all zero"):
        correlate_captures([capture(zero, SPEC, periods=4, discard=1, sector=3)],
                           make_correlator(SPEC, FS))


def test_nan_in_averaged_periods_is_refused():
    from sectormap.dsp import cir_from_periods
    y = np.ones(64, complex)
    y[7] = np.nan
    with pytest.raises(CaptureFormatError, match="NaN"):
        cir_from_periods(y, make_correlator(SPEC, FS))


def test_saturated_capture_is_flagged_clipped():
    sat = np.clip(received(SPEC, [(1, 1.0)], periods=4, discard=1).astype(np.int64) * 40000,
                  -32768, 32767).astype(np.int16)
    cir = correlate_captures([capture(sat, SPEC, periods=4, discard=1)],
                             make_correlator(SPEC, FS))
    assert CaptureFlags(cir.flags[0]) & CaptureFlags.CLIPPED


def test_mixed_sweeps_or_rates_are_refused():
    corr = make_correlator(SPEC, FS)
    a = capture(GOOD, SPEC, periods=4, discard=1, sector=0, sweep=1)
    b = capture(GOOD, SPEC, periods=4, discard=1, sector=1, sweep=2)
    with pytest.raises(CaptureFormatError, match="sweep"):
        correlate_captures([a, b], corr)
    c = capture(GOOD, SPEC, periods=4, discard=1, rate=50e6)
    with pytest.raises(CaptureFormatError, match="Hz"):
        correlate_captures([c], corr)
    with pytest.raises(CaptureFormatError, match="twice"):
        correlate_captures([a, a], corr)


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(rows=st.integers(0, 400), cols=st.integers(1, 3),
       dtype=st.sampled_from([np.int16, np.int32, np.float32, np.uint8]),
       periods=st.integers(-1, 6), discard=st.integers(-1, 2), fmt=st.sampled_from(
           ["ci16", "ci32", "bad"]), fill=st.integers(-32768, 32767))
def test_entry_point_gives_a_cir_or_a_typed_error(rows, cols, dtype, periods, discard, fmt,
                                                  fill):
    samples = np.full((rows, cols), fill).astype(dtype)
    cap = capture(samples, SPEC, periods=periods, discard=discard, fmt=fmt)
    try:
        cir = correlate_captures([cap], make_correlator(SPEC, FS))
    except CaptureFormatError:
        return
    assert cir.taps.shape == (1, 64)
    assert np.all(np.isfinite(cir.taps))


@settings(max_examples=40, deadline=None)
@given(periods=st.integers(1, 70), n=st.sampled_from([4, 16, 64]),
       peak=st.sampled_from([1, 8191, 8192, 16383, 16384, 32767]), seed=st.integers(0, 2 ** 16))
def test_int16_period_sum_is_exact_at_every_halving_bound(periods, n, peak, seed):
    from sectormap.dsp import correlate
    rng = np.random.default_rng(seed)
    codes = rng.integers(-peak, peak + 1, size=(periods * n, 2), dtype=np.int64)
    codes[rng.integers(codes.shape[0]), 0] = -peak  # the extreme codes are present
    codes[rng.integers(codes.shape[0]), 1] = peak
    kept = codes.astype(np.int16)
    # reference: int64 sum written out independently of the int16 halving
    ref = codes.reshape(periods, 2 * n).sum(axis=0)
    fused = correlate._fused_sums
    assert fused() is not None  # the compiled one-pass sum is installed
    try:
        for path in (fused, lambda: None):  # compiled, then the numpy halving tree
            correlate._fused_sums = path
            for dtype in (np.int32, np.float32):
                out = np.empty(2 * n, dtype)
                hi, lo = correlate.sum_periods_ci16(kept, periods, out)
                assert (hi, lo) == (peak, -peak)
                assert np.array_equal(out, ref)
    finally:
        correlate._fused_sums = fused


def test_captures_with_different_period_counts_each_give_their_path_amplitude():
    """One sweep whose dwells averaged 4 and 16 periods: each row is scaled by its own
    1/(periods · full scale), so both show the path at its amplitude in full-scale units."""
    amp = 900.0 + 300.0j  # ADC codes
    caps = [capture(received(SPEC, [(7, amp)], periods=p, discard=1), SPEC, sector=i,
                    periods=p, discard=1) for i, p in enumerate((4, 16))]
    cir = calibrated_cirs(caps, SPEC).cir
    for row in cir.taps:
        assert abs(row[7] * FULL_SCALE - amp) < 1.0  # integer rounding of the codes: < 1 code
        assert np.delete(np.abs(row) * FULL_SCALE, 7).max() < 1.0


def test_all_zero_capture_among_good_ones_is_refused_by_the_calibrated_path():
    good = received(SPEC, [(3, 500.0)], periods=4, discard=1, noise_codes=3.0)
    caps = [capture(good, SPEC, sector=0, periods=4, discard=1),
            capture(np.zeros_like(good), SPEC, sector=1, periods=4, discard=1)]
    with pytest.raises(CaptureFormatError, match=r"capture 1 \(sector 1\) is all zero"):
        calibrated_cirs(caps, SPEC)
