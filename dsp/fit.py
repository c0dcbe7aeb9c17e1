"""Sub-sample fitting of known pulse shapes in a CIR spectrum (the maximum-likelihood delay
and complex amplitude of one path in white Gaussian noise).

Every function works on spectra in FFT bin order, ``[rows, N]``; delays are in samples
(fractional), the bin frequencies are ``numpy.fft.fftfreq(N)`` cycles per sample. A
component of delay τ, amplitude a and shape spectrum Q contributes ``a·Q(f)·e^{−j2πfτ}``;
``Q`` is normalised so that ``ifft(Q)`` has a unit peak at 0 (a pulse at an integer
delay has tap value a).
"""

from __future__ import annotations

import math

import numpy as np

TWO_PI = 2.0 * math.pi
MAX_NEWTON_STEP = 0.5  # samples: beyond this the quadratic model of the peak is unreliable


def phase_ramp(tau: np.ndarray, n: int) -> np.ndarray:
    """``exp(+j2π f τ)`` for f = fftfreq(n), complex128 ``[len(tau), n]``.

    Computed by a running product of ``exp(j2πτ/n)`` (about 7× faster than ``np.exp`` on the
    full array; error < 1e-13 for n ≤ 65536).
    """
    tau = np.asarray(tau, dtype=np.float64).reshape(-1)
    rows = tau.size
    half = n // 2
    u = np.exp(1j * (TWO_PI / n) * tau)
    powers = np.empty((rows, half + 1), np.complex128)
    powers[:, 0] = 1.0
    powers[:, 1:] = u[:, None]
    np.cumprod(powers[:, 1:], axis=1, out=powers[:, 1:])
    out = np.empty((rows, n), np.complex128)
    npos = (n + 1) // 2
    out[:, :npos] = powers[:, :npos]
    out[:, npos:] = np.conj(powers[:, half:0:-1])
    return out


def newton_fit(x: np.ndarray, q_conj: np.ndarray, q_energy: np.ndarray | float,
               tau0: np.ndarray, n_iter: int = 3) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Refine the delays of one component per row by Newton steps on the matched-filter
    power ``J(τ) = |Σ_f x(f)·conj(Q(f))·e^{j2πfτ}|²`` (the ML statistic in white noise).

    ``x``: complex ``[R, N]`` spectra holding the component (plus anything else);
    ``q_conj``: ``conj(Q)``, ``[N]`` or ``[R, N]``; ``q_energy``: ``Σ_f |Q|²``, scalar or
    ``[R]``; ``tau0``: float ``[R]`` starting delays in samples (within ~0.3 sample).
    Returns (τ ``[R]`` samples, amplitude ``[R]`` complex, ``e^{j2πfτ}`` ``[R, N]`` at τ).
    """
    n = x.shape[-1]
    f = np.fft.fftfreq(n)
    w = x * q_conj
    w1 = w * (1j * TWO_PI * f)
    w2 = w * (-(TWO_PI * f) ** 2)
    tau = np.array(tau0, dtype=np.float64).reshape(-1)
    ramp = phase_ramp(tau, n)
    for _ in range(n_iter):
        z = np.einsum("ij,ij->i", w, ramp)
        z1 = np.einsum("ij,ij->i", w1, ramp)
        z2 = np.einsum("ij,ij->i", w2, ramp)
        g = 2.0 * (z.real * z1.real + z.imag * z1.imag)
        h = 2.0 * (np.abs(z1) ** 2 + (z.real * z2.real + z.imag * z2.imag))
        # at a maximum h < 0; elsewhere step uphill by at most MAX_NEWTON_STEP
        step = np.where(h < 0, -g / np.where(h < 0, h, -1.0), np.sign(g) * MAX_NEWTON_STEP)
        tau = tau + np.clip(step, -MAX_NEWTON_STEP, MAX_NEWTON_STEP)
        ramp = phase_ramp(tau, n)
    z = np.einsum("ij,ij->i", w, ramp)
    amp = z / q_energy
    return tau, amp, ramp


def rms_bandwidth(q: np.ndarray) -> float:
    """RMS bandwidth β of a pulse spectrum ``q`` ``[N]`` in cycles per sample:
    ``β² = Σ f²|Q|² / Σ |Q|²`` (f = fftfreq(N))."""
    f = np.fft.fftfreq(q.size)
    p = np.abs(q) ** 2
    return float(math.sqrt(np.sum(f * f * p) / np.sum(p)))


def crb_delay_samples(snr_linear: np.ndarray | float, beta_cycles_per_sample: float
                      ) -> np.ndarray:
    """Cramér–Rao bound on the delay of one path with unknown complex amplitude in white
    complex Gaussian noise: ``σ_τ = 1 / (2π β √(2·SNR))`` samples, SNR the post-correlation
    energy SNR ``|a|²·Σ_k|p[k]|² / σ²`` (for a flat spectrum, the peak-tap SNR)."""
    snr = np.asarray(snr_linear, dtype=np.float64)
    with np.errstate(divide="ignore"):
        return 1.0 / (TWO_PI * beta_cycles_per_sample * np.sqrt(2.0 * np.maximum(snr, 0.0)))
