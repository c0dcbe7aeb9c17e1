"""Echo extraction from a calibrated CIR for the evaluation's fast path.

The evaluation can skip waveform synthesis and correlation and start from the channel
simulator's noise-free band-limited CIR plus complex Gaussian noise at the correct
post-correlation level (docs/estimator.md, "Evaluation"). This module turns such a CIR row
into :class:`SectorEchoes` in three ways:

* :func:`clean_echoes` — band-limited receiver, sub-sample RTTs: CLEAN with the known pulse
  shape (the receiver's flat band of ``bandwidth_hz`` sampled at ``sample_rate_hz``): find
  the strongest residual peak, fit its fractional delay and amplitude with the matched
  filter at fractional delays (no parabolic interpolation: it is biased on critically
  sampled peaks), subtract the fitted pulse exactly, repeat. σ of each RTT is the Cramér–Rao bound of a flat band at its SNR.
* :func:`strongest_tap_echo` — the paper's rule: the RTT of the strongest tap, on the tap
  grid, with the 0-ns flag when that is tap 0.
* :func:`binned_echoes` — for tap-binned CIRs (``--rtt-binning floor``): every tap above
  threshold is one echo at the tap's delay, σ of a uniform 1/f_s bin.

When the DSP package provides its own echo detector the evaluation can use it instead
(``sectormap evaluate --chain full``).
"""

from __future__ import annotations

import math
from functools import lru_cache

import numpy as np

from sectormap.dsp.fit import crb_delay
from sectormap.dsp.types import Echo, EchoFlags, SectorEchoes

# Detection: report echoes this far above the per-tap noise power (dB) ...
DETECT_SNR_DB = 13.0
# ... and no weaker than this below the sector's strongest echo (dB): residue of
# unresolved paths below it is not an echo.
DETECT_DYNAMIC_RANGE_DB = 50.0
MAX_ECHOES = 16
PRE_CURSOR_TAPS = 4  # negative-delay taps searched (pulse pre-cursors of near echoes)
COARSE_STEP_TAPS = 1.0 / 8.0  # delay search: coarse grid over ±1 tap ...
RELAX_SWEEPS = 2  # joint re-fit passes over all detected echoes
RELAX_SPAN_TAPS = 0.25  # re-fit search ±span around the previous delay, on this grid:
RELAX_STEP_TAPS = 1.0 / 16.0


@lru_cache(maxsize=8)
def _band(n_fft: int, sample_rate_hz: float, bandwidth_hz: float) -> tuple[np.ndarray, np.ndarray]:
    """(band mask [n_fft], normalised frequency of each FFT bin in cycles per sample)."""
    freq = np.fft.fftfreq(n_fft, 1.0 / sample_rate_hz)
    mask = (np.abs(freq) <= bandwidth_hz / 2 * (1 + 1e-9)).astype(float)
    return mask, np.fft.fftfreq(n_fft)


def _crb_sigma_s(snr_lin: float, bandwidth_hz: float) -> float:
    """Cramér–Rao bound (s) on the delay of one pulse of a flat band of ``bandwidth_hz``
    (Hz) at linear post-correlation SNR ``snr_lin`` (floored at 1e-3):
    :func:`sectormap.dsp.fit.crb_delay`, 1 / (2π B_rms sqrt(2 SNR)), with B_rms = B / sqrt(12)
    in Hz."""
    return crb_delay(max(snr_lin, 1e-3), bandwidth_hz / math.sqrt(12.0))


def clean_echoes(cir: np.ndarray, noise_power: float, *, node_id: int, sweep_id: int,
                 sector: int, sample_rate_hz: float, bandwidth_hz: float, n_taps: int
                 ) -> SectorEchoes:
    """CLEAN echo list of one full periodic CIR row (complex ``[N]``, tap m at RTT m / f_s,
    circular: taps near N are small negative delays), searching RTTs below ``n_taps`` taps.

    The matched filter of the residual against the band's pulse at fractional delay x is
    ``c(x) = Σ_n R[n] W[n] exp(j2π n x / N) / Σ W`` (R the residual's spectrum, W the band
    mask); its peak is the echo's delay and amplitude, and the pulse is subtracted exactly
    (full length, no truncated template). ``noise_power``: per-tap noise power (|tap|²).
    Echoes fitted at negative delay are pulse residue, subtracted and not reported.
    """
    n = len(cir)
    mask, k_norm = _band(n, sample_rate_hz, bandwidth_hz)
    wsum = float(mask.sum())
    spec = np.fft.fft(cir) * mask
    window = np.arange(-PRE_CURSOR_TAPS, n_taps) % n
    noise_power = max(float(noise_power), 1e-300)
    found: list[tuple[float, complex, float]] = []
    strongest = 0.0

    def matched(x: np.ndarray, spectrum: np.ndarray) -> np.ndarray:
        return (np.exp(2j * np.pi * np.outer(x, k_norm)) @ spectrum) / wsum

    def pulse(x: float) -> np.ndarray:
        return mask * np.exp(-2j * np.pi * k_norm * x)

    def fit(spectrum: np.ndarray, centre: float, half_span: float, step: float
            ) -> tuple[float, complex]:
        """Peak of |c(x)| near ``centre``: grid, then two parabolic refinements."""
        grid = centre + np.arange(-half_span, half_span + 1e-9, step)
        c = np.abs(matched(grid, spectrum))
        x = float(grid[int(np.argmax(c))])
        for h in (step / 2.0, step / 8.0):
            c3 = np.abs(matched(np.array([x - h, x, x + h]), spectrum))
            den = c3[0] - 2.0 * c3[1] + c3[2]
            if den < 0:
                x += float(np.clip(0.5 * h * (c3[0] - c3[2]) / den, -h, h))
        return x, complex(matched(np.array([x]), spectrum)[0])

    fits: list[list] = []  # [delay_taps, amplitude]
    for _ in range(MAX_ECHOES):
        r = np.fft.ifft(spec)
        mag2 = np.abs(r[window]) ** 2
        i = int(np.argmax(mag2))
        if mag2[i] < noise_power * 10 ** (DETECT_SNR_DB / 10):
            break
        if strongest and mag2[i] < strongest * 10 ** (-DETECT_DYNAMIC_RANGE_DB / 10):
            break
        x, amp = fit(spec, float(i - PRE_CURSOR_TAPS), 1.0, COARSE_STEP_TAPS)
        spec = spec - amp * pulse(x)
        strongest = max(strongest, abs(amp) ** 2)
        fits.append([x, amp])
    # RELAX: re-fit each echo with every other one removed, so a strong echo's fit error
    # does not leave residue that displaces the weaker ones
    for _ in range(RELAX_SWEEPS):
        for f in fits:
            spec = spec + f[1] * pulse(f[0])
            f[0], f[1] = fit(spec, f[0], RELAX_SPAN_TAPS, RELAX_STEP_TAPS)
            spec = spec - f[1] * pulse(f[0])
    for x, amp in fits:
        if x >= 0.0:
            found.append((x, amp, abs(amp) ** 2 / noise_power))
    found.sort(key=lambda f: f[0])
    ib = int(np.argmax([abs(f[1]) for f in found])) if found else -1
    echoes = []
    for j, (d, a, snr) in enumerate(found):
        flags = EchoFlags.STRONGEST if j == ib else EchoFlags.NONE
        if j == 0:
            flags |= EchoFlags.FIRST_PATH
        echoes.append(Echo(sector, d / sample_rate_hz, _crb_sigma_s(snr, bandwidth_hz),
                           10 * math.log10(snr), a, flags))
    se_flags = EchoFlags.NONE
    if n and int(np.argmax(np.abs(cir[:n_taps]))) == 0:
        se_flags |= EchoFlags.ZERO_DELAY_MAX
    return SectorEchoes(node_id, sweep_id, sector, tuple(echoes),
                        10 * math.log10(noise_power), se_flags)


def strongest_tap_echo(cir: np.ndarray, noise_power: float, *, node_id: int, sweep_id: int,
                       sector: int, sample_rate_hz: float) -> SectorEchoes:
    """The paper's reading of one CIR row: one echo at the strongest tap's delay."""
    mag2 = np.abs(cir) ** 2
    m = int(np.argmax(mag2))
    noise_power = max(float(noise_power), 1e-300)
    snr = float(mag2[m] / noise_power)
    flags = EchoFlags.ZERO_DELAY_MAX if m == 0 else EchoFlags.NONE
    e = Echo(sector, m / sample_rate_hz, 1.0 / (sample_rate_hz * math.sqrt(12.0)),
             10 * math.log10(max(snr, 1e-30)), complex(cir[m]), EchoFlags.STRONGEST)
    return SectorEchoes(node_id, sweep_id, sector, (e,), 10 * math.log10(noise_power), flags)


def binned_echoes(cir: np.ndarray, noise_power: float, *, node_id: int, sweep_id: int,
                  sector: int, sample_rate_hz: float) -> SectorEchoes:
    """Echoes of a tap-binned CIR (each path's delay floored to its tap): every tap above
    threshold is one echo at the bin centre ``(m + 0.5) / f_s``, σ = 1 / (f_s sqrt(12))."""
    mag2 = np.abs(cir) ** 2
    noise_power = max(float(noise_power), 1e-300)
    peak = float(mag2.max()) if len(mag2) else 0.0
    thr = max(noise_power * 10 ** (DETECT_SNR_DB / 10),
              peak * 10 ** (-DETECT_DYNAMIC_RANGE_DB / 10))
    idx = np.flatnonzero(mag2 >= thr)
    ib = int(np.argmax(mag2)) if len(mag2) else -1
    echoes = tuple(
        Echo(sector, (m + 0.5) / sample_rate_hz, 1.0 / (sample_rate_hz * math.sqrt(12.0)),
             10 * math.log10(mag2[m] / noise_power), complex(cir[m]),
             EchoFlags.STRONGEST if m == ib else EchoFlags.NONE) for m in idx)
    flags = EchoFlags.ZERO_DELAY_MAX if ib == 0 else EchoFlags.NONE
    return SectorEchoes(node_id, sweep_id, sector, echoes, 10 * math.log10(noise_power), flags)
