"""Captures → channel impulse responses: period averaging and FFT circular correlation.

The received samples of one sector dwell are the channel convolved (circularly, once the
switch transient period is discarded) with the periodic sounding sequence. The CIR is

    c[k] = (1/N) Σ_n ȳ[n] · conj(x[n − k]),     ȳ = mean of the M kept periods,

computed as ``ifft(fft(ȳ) · R)`` with the reference spectrum ``R = conj(X) · T / N`` (X the
DFT of the unit-power sequence period, T an optional spectral taper with mean 1). A path of
complex amplitude ``g`` in ADC codes at integer delay ``d`` gives ``c[d] = g`` (zc: exactly;
mls: with a −g/N floor; golay: with the member's sidelobes until combined). Averaging first
(linear, exact for a static channel) makes one FFT pair per sector do the work of M.

Units of the taps: without a calibration, ``c / full_scale`` — "ADC full scale per unit
sequence amplitude". With a :class:`~sectormap.dsp.calibration.Calibration` the taps are
further divided by the calibrated system gain, so ``|tap|**2`` is the path power gain
relative to the TX power, and the system delay is removed (tap k is the over-the-air round
trip ``k / sample_rate``). The delay axis is circular: taps near N − 1 are small negative
delays (leakage residue, pre-cursor sidelobes).
"""

from __future__ import annotations

import math
import threading
from collections.abc import Callable
from dataclasses import dataclass, field
from functools import lru_cache

import numpy as np
import scipy.fft as sfft
from scipy.signal.windows import taylor

from sectormap.dsp.errors import CaptureFormatError
from sectormap.dsp.sequences import SequenceSpec
from sectormap.dsp.types import CIR
from sectormap.firmware_iface.base import INT16_MAX, Capture, CaptureFlags, ConfigError

TAPERS = ("none", "hann", "taylor")
TAYLOR_NBAR = 4  # Taylor taper: near-in sidelobes kept nearly level
TAYLOR_SLL_DB = 35.0  # Taylor taper: peak sidelobe level below the main lobe
# Noise floor from the CIR tail: taps with index in [N/2, N − N/8) hold no echo for any
# room (a 1024-period at 100 Msps puts N/2 at 768 m) and no negative-delay leakage residue.
TAIL_START_FRACTION = 0.5
TAIL_STOP_FRACTION = 0.875
_LN2 = float(np.log(2.0))
_CLIPPED = int(CaptureFlags.CLIPPED)  # plain int: enum arithmetic is slow in the hot path
FFT_WORKERS = 1  # single-threaded FFT: the DSP runs on one core per node
_MAX_SCALED_REFERENCES = 16  # cached scaled references per correlator (period counts seen)


def spectral_taper(n: int, taper: str = "none") -> np.ndarray:
    """Spectral weighting in FFT bin order, float64 ``[n]``, mean 1 (so a unit path at an
    integer delay keeps a unit peak). ``"hann"``: ~−31 dB sidelobes, main lobe ×2 wide;
    ``"taylor"``: −35 dB, n̄ = 4."""
    return _taper_cached(int(n), taper).copy()


@lru_cache(maxsize=16)
def _taper_cached(n: int, taper: str) -> np.ndarray:
    if taper == "none":
        w = np.ones(n)
    elif taper == "hann":
        w = np.hanning(n + 2)[1:-1]  # strictly positive over the band
    elif taper == "taylor":
        w = taylor(n, nbar=TAYLOR_NBAR, sll=TAYLOR_SLL_DB, norm=False)
    else:
        raise ConfigError(f"taper must be one of {TAPERS}, got {taper!r}", key="taper",
                          value=taper)
    w = np.fft.ifftshift(w / w.mean())  # centred window → FFT bin order (DC first)
    w.setflags(write=False)
    return w


@dataclass(frozen=True)
class Correlator:
    """Everything precomputed to turn averaged periods into CIRs for one sequence.

    ``reference``: complex128 ``[N]`` reference spectrum including the taper, the 1/N, the
    system-delay phase ramp and the gain normalisation; ``pulse``: complex128 ``[N]``, the
    spectrum of a unit path at zero delay as it appears in the CIR (the system response
    used by the sub-sample fit and by successive subtraction).
    """

    sequence: SequenceSpec
    sample_rate_hz: float
    taper: str
    system_delay_s: float
    scale: complex  # taps are divided by this (full_scale × system gain)
    reference: np.ndarray
    pulse: np.ndarray
    _r64: dict = field(default_factory=dict, repr=False, compare=False, hash=False)

    @property
    def n(self) -> int:
        return self.sequence.length

    @property
    def reference64(self) -> np.ndarray:
        """``reference`` as complex64 (for the single-precision fast path)."""
        r = self._r64.get("r")
        if r is None:
            r = self.reference.astype(np.complex64)
            r.setflags(write=False)
            self._r64["r"] = r
        return r

    def delay_axis(self) -> np.ndarray:
        """Round-trip delay of every tap, float64 ``[N]`` in seconds (a fresh copy)."""
        d = self._r64.get("delay")
        if d is None:
            d = np.arange(self.n, dtype=np.float64) / self.sample_rate_hz
            self._r64["delay"] = d
        return d.copy()

    def reference64_scaled(self, scale: float) -> np.ndarray:
        """``reference · scale`` as complex64 (cached per scale): the reference for spectra of
        period *sums*, with the 1/(periods · full_scale) of the average folded in."""
        key = ("scaled", float(scale))
        r = self._r64.get(key)
        if r is None:
            if len(self._r64) > _MAX_SCALED_REFERENCES:
                self._r64.clear()
            r = (self.reference * float(scale)).astype(np.complex64)
            r.setflags(write=False)
            self._r64[key] = r
        return r


def make_correlator(sequence: SequenceSpec, sample_rate_hz: float, *, taper: str = "none",
                    system_delay_s: float = 0.0, system_gain: complex = 1.0,
                    system_response: np.ndarray | None = None) -> Correlator:
    """Precompute the reference spectrum for ``sequence`` at ``sample_rate_hz``.

    ``system_delay_s`` is removed from every CIR; ``system_gain`` (complex amplitude, in
    ADC full-scale units, of a 0 dB path) normalises the taps; ``system_response`` (complex
    ``[N]``, FFT bin order, mean 1) is a measured front-end response to use as the pulse
    shape instead of the ideal one.
    """
    if not (np.isfinite(sample_rate_hz) and sample_rate_hz > 0):
        raise ConfigError(f"sample_rate_hz must be positive, got {sample_rate_hz!r}",
                          key="sample_rate_hz", value=sample_rate_hz)
    gain = complex(system_gain)
    if not (np.isfinite(gain.real) and np.isfinite(gain.imag) and abs(gain) > 0):
        raise ConfigError(f"system_gain must be finite and non-zero, got {system_gain!r}",
                          key="system_gain", value=system_gain)
    n = sequence.length
    x_f = sequence.spectrum()
    t = _taper_cached(n, taper)
    f_norm = np.fft.fftfreq(n)  # cycles per sample
    ramp = np.exp(2j * np.pi * f_norm * (system_delay_s * sample_rate_hz))
    reference = np.conj(x_f) * t * ramp / n / gain
    # pulse: |X|^2/N is N·(periodic autocorrelation spectrum)/N; for zc it is 1 in every bin
    pulse = (np.abs(x_f) ** 2 / n) * t
    if system_response is not None:
        resp = np.asarray(system_response, dtype=np.complex128)
        if resp.shape != (n,) or not np.all(np.isfinite(resp)):
            raise ConfigError(f"system_response must be finite complex [{n}], got shape "
                              f"{resp.shape}", key="system_response", value=resp.shape)
        pulse = pulse * resp
    reference.setflags(write=False)
    pulse.setflags(write=False)
    return Correlator(sequence=sequence, sample_rate_hz=float(sample_rate_hz), taper=taper,
                      system_delay_s=float(system_delay_s), scale=gain, reference=reference,
                      pulse=pulse)


def check_capture(capture: Capture, n: int | None = None) -> None:
    """Raise :class:`CaptureFormatError` naming the problem if ``capture`` cannot be
    correlated with a period of ``n`` samples (dtype, shape, length, format, counts)."""
    s = capture.samples
    if not isinstance(s, np.ndarray):
        raise CaptureFormatError(f"{_where(capture)}: samples must be a numpy array, got "
                                 f"{type(s).__name__}")
    if n is not None and capture.period_length != n:
        raise CaptureFormatError(f"{_where(capture)}: period_length {capture.period_length} "
                                 f"does not match the sequence length {n}")
    if not (isinstance(capture.periods, int) and capture.periods >= 1):
        raise CaptureFormatError(f"{_where(capture)}: periods must be >= 1, got "
                                 f"{capture.periods!r}")
    if not (isinstance(capture.discard_periods, int) and capture.discard_periods >= 0):
        raise CaptureFormatError(f"{_where(capture)}: discard_periods must be >= 0, got "
                                 f"{capture.discard_periods!r}")
    if not (_is_finite(capture.full_scale) and capture.full_scale > 0):
        raise CaptureFormatError(f"{_where(capture)}: full_scale must be positive, got "
                                 f"{capture.full_scale!r}")
    n_per = capture.period_length
    if capture.format == "ci16":
        want_dtype, want_rows = _INT16, (capture.discard_periods + capture.periods)
    elif capture.format == "ci32":
        want_dtype, want_rows = _INT32, 1
    else:
        raise CaptureFormatError(f"{_where(capture)}: format must be 'ci16' or 'ci32', got "
                                 f"{capture.format!r}")
    if s.dtype != want_dtype:
        raise CaptureFormatError(f"{_where(capture)}: {capture.format} samples must be "
                                 f"{want_dtype}, got {s.dtype}")
    want_shape = (want_rows * n_per, 2)
    if s.shape != want_shape:
        raise CaptureFormatError(f"{_where(capture)}: {capture.format} samples must have shape "
                                 f"{want_shape}, got {s.shape}")


def _where(capture: Capture) -> str:
    return f"capture {capture.capture_id} (sector {capture.sector})"


def _is_finite(x: object) -> bool:
    try:
        return math.isfinite(x)  # type: ignore[arg-type]
    except TypeError:
        return bool(np.isfinite(x))


_INT16 = np.dtype(np.int16)
_INT32 = np.dtype(np.int32)


def average_periods(capture: Capture, *, check_clipping: bool = True
                    ) -> tuple[np.ndarray, bool]:
    """Mean of the kept periods of one capture, in ADC codes.

    Returns (complex128 ``[N]``, clipped). ``ci16``: the first ``discard_periods`` periods
    are dropped and the rest summed in int32 (exact); ``ci32``: the on-device sum divided by
    ``periods``. ``clipped`` is True when the capture is flagged CLIPPED or (ci16,
    ``check_clipping``) any code reaches ±full scale.
    """
    check_capture(capture)
    n = capture.period_length
    s = capture.samples
    clipped = bool(int(capture.flags) & _CLIPPED)
    if capture.format == "ci16":
        kept = s[capture.discard_periods * n:]
        if check_clipping and not clipped:
            fs_code = capture.full_scale
            clipped = bool(kept.max() >= fs_code or kept.min() <= -fs_code)
        acc = np.add.reduce(kept.reshape(capture.periods, 2 * n), axis=0, dtype=np.int32)
    else:
        acc = s.reshape(2 * n)
    acc = acc.reshape(n, 2)
    y = np.empty(n, np.complex128)
    y.real = acc[:, 0]
    y.imag = acc[:, 1]
    y *= 1.0 / capture.periods
    return y, clipped


def correlate_spectrum(periods_avg: np.ndarray, correlator: Correlator) -> np.ndarray:
    """Spectrum of the CIR of averaged periods, complex128 ``[..., N]`` from ``[..., N]``.

    Divides by the capture full scale only if the caller already did (the taps are in the
    units of ``periods_avg`` divided by ``correlator.scale``).
    """
    y = np.asarray(periods_avg)
    if y.shape[-1] != correlator.n:
        raise CaptureFormatError(f"averaged period has {y.shape[-1]} samples, the sequence "
                                 f"{correlator.sequence.kind} has {correlator.n}")
    if not np.all(np.isfinite(y)):
        raise CaptureFormatError("averaged period contains NaN or infinite samples")
    return sfft.fft(y, axis=-1, workers=FFT_WORKERS) * correlator.reference


def cir_from_periods(periods_avg: np.ndarray, correlator: Correlator) -> np.ndarray:
    """CIR taps complex128 ``[..., N]`` of averaged periods ``[..., N]`` (complex, any unit)."""
    return sfft.ifft(correlate_spectrum(periods_avg, correlator), axis=-1, workers=FFT_WORKERS)


def noise_power_from_tail(taps: np.ndarray) -> np.ndarray:
    """Noise power per tap, ``[...]`` from taps ``[..., N]``: median of |c|² over the tail
    (indices N/2 … 7N/8) divided by ln 2 (complex Gaussian noise: |c|² is exponential)."""
    n = taps.shape[-1]
    lo, hi = int(n * TAIL_START_FRACTION), int(n * TAIL_STOP_FRACTION)
    tail = taps[..., lo:hi]
    if np.iscomplexobj(tail) and tail.strides[-1] == tail.itemsize:
        parts = tail.view(tail.real.dtype)  # interleaved (re, im): re² + im² in two passes
        sq = parts * parts
        p = sq[..., 0::2] + sq[..., 1::2]
    else:
        p = tail.real ** 2 + tail.imag ** 2
    m = p.shape[-1]
    upper = m // 2
    # one selection: element m//2 in place, everything before it no larger, so the lower
    # middle element (m even) is the largest of those
    p.partition(upper, axis=-1)
    median = p[..., upper]
    if m % 2 == 0:
        median = 0.5 * (p[..., :upper].max(axis=-1) + median)
    return np.asarray(median, dtype=np.float64) / _LN2


EXACT_FLOAT32_PERIODS = 512  # int16 sums of up to 512 periods fit float32's 24-bit mantissa


def sum_periods_ci16(kept: np.ndarray, periods: int, out: np.ndarray,
                     work: np.ndarray | None = None) -> tuple[int, int]:
    """Exact sum of the ``periods`` rows of int16 ``kept`` ``[periods·N, 2]`` into the int32
    or int64 row ``out`` ``[2N]``; returns (largest code, smallest code). ``work``: an int16
    scratch array of at least ``periods//2 · 2N`` elements to reuse (a fresh one of that
    size is mapped from the OS and page-faulted on every call).

    With numba (:mod:`~sectormap.dsp.period_sums`): extremes and sum in one compiled pass.
    Otherwise one scan gives the extreme codes (the clip check needs them anyway); while the
    codes are small enough that the sum of two never leaves int16 (``2·max|code| ≤ 32767``),
    the two halves of the period block are added in int16 (contiguous SIMD adds, no
    widening), which halves the rows that the widening reduction has to cast. Integer
    arithmetic throughout: the result is bit-for-bit the plain int32 sum either way.
    """
    k = kept.reshape(periods, -1)
    fused = _fused_sums()
    if fused is not None and periods <= MAX_INT32_PERIODS:
        hi, lo = fused(k, out, _scratch_int32(k.shape[1]))
        return int(hi), int(lo)
    hi = int(k.max())
    lo = int(k.min())
    bound = max(hi, -lo)
    rows = periods
    src = k
    if rows >= 2 and rows % 2 == 0 and 2 * bound <= INT16_MAX:
        half = rows // 2
        buf = None
        if work is not None and work.size >= half * k.shape[1]:
            buf = work.reshape(-1)[:half * k.shape[1]].reshape(half, k.shape[1])
        src = np.add(k[:half], k[half:], out=buf)
        rows, bound = half, 2 * bound
        while rows >= 2 and rows % 2 == 0 and 2 * bound <= INT16_MAX:
            half = rows // 2
            np.add(src[:half], src[half:rows], out=src[:half])
            rows, bound = half, 2 * bound
        src = src[:rows]
    np.add.reduce(src, axis=0, dtype=out.dtype, out=out)
    return hi, lo


def stack_sums(captures: list[Capture], n: int, *, check_clipping: bool = True,
               refuse_zero: bool = False
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray, list[int]]:
    """Exact sum of the kept periods of every capture, in ADC codes.

    Returns (sums ``[len(captures), N]``: complex64 when every capture is ci16 with at most
    :data:`EXACT_FLOAT32_PERIODS` periods (the integer sums are then exact in float32),
    complex128 otherwise; float64 ``[len]`` scale ``1 / (periods · full_scale)`` that turns
    a row into the full-scale mean; bool ``[len]`` clipped; CaptureFlags per capture as ints
    with CLIPPED added where found). ci16 sums: :func:`sum_periods_ci16`; ci32 captures
    already hold the sum. ``refuse_zero``: a capture whose sum is all zero raises
    :class:`CaptureFormatError` (checked on each row while it is in cache).
    """
    s_rows = len(captures)
    for cap in captures:
        check_capture(cap, n)
    all16 = all(c.format == "ci16" for c in captures)
    float32_exact = all16 and max(c.periods for c in captures) <= EXACT_FLOAT32_PERIODS
    acc = np.empty((s_rows, 2 * n), np.float32 if float32_exact
                   else (np.int32 if all16 else np.int64))
    clipped = np.zeros(s_rows, bool)
    scale = np.empty(s_rows)
    flags: list[int] = []
    most = max((c.periods for c in captures if c.format == "ci16"), default=0)
    work = _scratch_int16((most // 2) * 2 * n) if most >= 2 else None
    for i, cap in enumerate(captures):
        clip = bool(int(cap.flags) & _CLIPPED)
        if cap.format == "ci16":
            hi, lo = sum_periods_ci16(cap.samples[cap.discard_periods * n:], cap.periods,
                                      acc[i], work)
            if check_clipping and not clip:
                clip = hi >= cap.full_scale or lo <= -cap.full_scale
        else:
            acc[i] = cap.samples.reshape(2 * n)
        if refuse_zero and not acc[i].any():
            _refuse_zero(cap)
        scale[i] = 1.0 / (cap.periods * cap.full_scale)
        clipped[i] = clip
        flags.append(int(cap.flags) | (_CLIPPED if clip else 0))
    if float32_exact:
        sums = acc.view(np.complex64)
    else:
        sums = acc.astype(np.float64).view(np.complex128)
    return sums, scale, clipped, flags


_SCRATCH = threading.local()  # per-thread int16 scratch of the period sums (reused, so
#                               its pages are not mapped and faulted in on every sweep)
MAX_INT32_PERIODS = 65536  # int16 codes summed over at most this many periods fit int32


@lru_cache(maxsize=1)
def _fused_sums() -> Callable[..., tuple[int, int]] | None:
    """The compiled one-pass period sum, or None without numba."""
    try:
        from sectormap.dsp.period_sums import sum_extremes
    except ImportError:
        return None
    return sum_extremes


def _scratch_int32(size: int) -> np.ndarray:
    buf = getattr(_SCRATCH, "int32", None)
    if buf is None or buf.size < size:
        buf = np.empty(size, np.int32)
        _SCRATCH.int32 = buf
    return buf[:size]


def _scratch_int16(size: int) -> np.ndarray:
    buf = getattr(_SCRATCH, "int16", None)
    if buf is None or buf.size < size:
        buf = np.empty(size, np.int16)
        _SCRATCH.int16 = buf
    return buf


def stack_averages(captures: list[Capture], n: int, *, check_clipping: bool = True,
                   dtype: type = np.complex128) -> tuple[np.ndarray, np.ndarray, list[int]]:
    """Average every capture and divide by its full scale.

    Returns (``dtype`` ``[len(captures), N]`` in full-scale units, bool ``[len]`` clipped,
    CaptureFlags per capture as ints with CLIPPED added where found). The period sums are
    exact integers (:func:`stack_sums`); ``complex64`` is exact for ci16 sums of up to
    :data:`EXACT_FLOAT32_PERIODS` periods, otherwise complex128 is used.
    """
    sums, scale, clipped, flags = stack_sums(captures, n, check_clipping=check_clipping)
    if np.dtype(dtype) == np.complex64 and sums.dtype == np.complex64:
        y = sums
        y *= scale.astype(np.float32)[:, None]
    else:
        y = sums.astype(np.complex128)
        y *= scale[:, None]
    return y, clipped, flags


def correlate_captures(captures: list[Capture], correlator: Correlator, *,
                       check_clipping: bool = True) -> CIR:
    """Uncalibrated-leakage CIR of one sweep: ``[len(captures), N]`` complex64.

    The captures must share node, sweep and sample rate. Leakage is *not* removed here (see
    :func:`sectormap.dsp.calibration.Calibration.apply` / :func:`sectormap.dsp.pipeline.
    process_sweep`); the system delay and gain of ``correlator`` are.
    """
    if not captures:
        raise CaptureFormatError("no captures to correlate")
    _check_same_sweep(captures, correlator)
    y, _clipped, flags = stack_averages(captures, correlator.n, check_clipping=check_clipping)
    _check_not_zero(y, captures)
    taps = sfft.ifft(sfft.fft(y, axis=-1, workers=FFT_WORKERS) * correlator.reference,
                     axis=-1, workers=FFT_WORKERS)
    return make_cir(captures, correlator, taps, flags)


def make_cir(captures: list[Capture], correlator: Correlator, taps: np.ndarray,
             flags: list[int]) -> CIR:
    """Wrap taps ``[S, N]`` of ``captures`` into a :class:`CIR` with delay axis and noise."""
    taps64 = np.ascontiguousarray(taps, dtype=np.complex64)
    delay_s = correlator.delay_axis()
    return CIR(node_id=captures[0].node_id, sweep_id=captures[0].sweep_id,
               sectors=tuple(c.sector for c in captures),
               sample_rate_hz=correlator.sample_rate_hz, taps=taps64, delay_s=delay_s,
               noise_power=noise_power_from_tail(taps64).astype(np.float64),
               flags=tuple(flags))


def cir_per_period(capture: Capture, correlator: Correlator) -> np.ndarray:
    """CIR of every kept period of a ci16 capture, complex64 ``[periods, N]`` in the units of
    :func:`correlate_captures` (no leakage removal). For drift and Doppler diagnostics: the
    phase of a path's tap across periods is its Doppler, its spread the phase noise."""
    check_capture(capture, correlator.n)
    if capture.format != "ci16":
        raise CaptureFormatError(f"capture {capture.capture_id}: per-period CIRs need raw ci16 "
                                 f"periods, got {capture.format} (already accumulated)")
    n = correlator.n
    kept = capture.samples[capture.discard_periods * n:].astype(np.float64)
    y = (kept[:, 0] + 1j * kept[:, 1]).reshape(capture.periods, n) / capture.full_scale
    return cir_from_periods(y, correlator).astype(np.complex64)


def combine_complementary(cir_a: CIR, cir_b: CIR) -> CIR:
    """Sum of the CIRs of a Golay pair's members (same sectors, one sounded with each
    member), halved: the complementary sidelobes cancel and a unit path keeps a unit peak."""
    if cir_a.sectors != cir_b.sectors or cir_a.taps.shape != cir_b.taps.shape:
        raise CaptureFormatError(f"Golay halves differ: sectors {cir_a.sectors} vs "
                                 f"{cir_b.sectors}, shapes {cir_a.taps.shape} vs "
                                 f"{cir_b.taps.shape}")
    taps = ((cir_a.taps.astype(np.complex128) + cir_b.taps) * 0.5).astype(np.complex64)
    return CIR(node_id=cir_a.node_id, sweep_id=cir_a.sweep_id, sectors=cir_a.sectors,
               sample_rate_hz=cir_a.sample_rate_hz, taps=taps, delay_s=cir_a.delay_s,
               noise_power=noise_power_from_tail(taps).astype(np.float64),
               flags=tuple(a | b for a, b in zip(cir_a.flags, cir_b.flags, strict=False)))


def _check_same_sweep(captures: list[Capture], correlator: Correlator) -> None:
    c0 = captures[0]
    for c in captures:
        if c.node_id != c0.node_id or c.sweep_id != c0.sweep_id:
            raise CaptureFormatError(
                f"captures of one sweep must share node and sweep: capture {c.capture_id} is "
                f"node {c.node_id} sweep {c.sweep_id}, capture {c0.capture_id} is node "
                f"{c0.node_id} sweep {c0.sweep_id}")
        if abs(c.sample_rate_hz - correlator.sample_rate_hz) > 1e-6 * correlator.sample_rate_hz:
            raise CaptureFormatError(
                f"capture {c.capture_id} was taken at {c.sample_rate_hz:g} Hz, the sequence "
                f"reference is for {correlator.sample_rate_hz:g} Hz")
    sectors = [c.sector for c in captures]
    if len(set(sectors)) != len(sectors):
        raise CaptureFormatError(f"a sector appears twice in one sweep: {sectors}")


def _check_not_zero(y: np.ndarray, captures: list[Capture]) -> None:
    # a real view has a fast any(); a complex array has none
    parts = y.view(y.real.dtype) if np.iscomplexobj(y) and y.flags.c_contiguous else y
    nonzero = parts.any(axis=-1)
    if nonzero.all():
        return
    _refuse_zero(captures[int(np.flatnonzero(~nonzero)[0])])


def _refuse_zero(c: Capture) -> None:
    raise CaptureFormatError(f"capture {c.capture_id} (sector {c.sector}) is all zero: no "
                             f"signal and no noise reached the ADC")
