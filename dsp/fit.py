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
from functools import lru_cache

import numpy as np

TWO_PI = 2.0 * math.pi
MAX_NEWTON_STEP = 0.5  # samples: beyond this the quadratic model of the peak is unreliable


def phase_ramp(tau: np.ndarray, n: int, dtype: type = np.complex128) -> np.ndarray:
    """``exp(+j2π f τ)`` for f = fftfreq(n), complex128 ``[len(tau), n]``.

    For even n with a block size B | n/2 near √n, the bin index m = a·B + b splits the ramp
    into an outer product of two short exponentials (one complex multiply per element);
    otherwise a running product of ``exp(j2πτ/n)``. Error < 1e-13 either way.
    """
    tau = np.asarray(tau, dtype=np.float64).reshape(-1)
    plan = _ramp_plan(n)
    if plan is not None:
        a_idx, b_idx, block = plan
        outer = np.exp((1j * TWO_PI * block / n) * np.multiply.outer(tau, a_idx))
        inner = np.exp((1j * TWO_PI / n) * np.multiply.outer(tau, b_idx))
        if dtype != np.complex128:
            outer, inner = outer.astype(dtype), inner.astype(dtype)
        return (outer[:, :, None] * inner[:, None, :]).reshape(tau.size, n)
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
    return out.astype(dtype, copy=False)


@lru_cache(maxsize=8)
def _ramp_plan(n: int) -> tuple[np.ndarray, np.ndarray, int] | None:
    if n % 2 or n < 64:
        return None
    half = n // 2
    block = max((b for b in range(1, int(math.isqrt(n)) + 1) if half % b == 0), default=1)
    if block < 8:
        return None
    na = half // block
    a_idx = np.concatenate([np.arange(na), np.arange(-na, 0)]).astype(np.float64)
    b_idx = np.arange(block, dtype=np.float64)
    return a_idx, b_idx, block


@lru_cache(maxsize=8)
def freq_weights(n: int) -> tuple[np.ndarray, np.ndarray]:
    """(f, M) for f = fftfreq(n): f float ``[n]`` and M complex ``[n, 3]`` with columns
    1, j2πf, −(2πf)² (the weights of a sum and its first two τ-derivatives). Cached."""
    f = np.fft.fftfreq(n)
    m = np.empty((n, 3), np.complex128)
    m[:, 0] = 1.0
    m[:, 1] = 1j * TWO_PI * f
    m[:, 2] = -(TWO_PI * f) ** 2
    f.setflags(write=False)
    m.setflags(write=False)
    return f, m


CHUNK_ROWS = 16  # rows per block: keeps the [rows, N] temporaries in cache


def newton_fit(x: np.ndarray, q_conj: np.ndarray | None, q_energy: np.ndarray | float,
               tau0: np.ndarray, n_iter: int = 3, *, ramp0: np.ndarray | None = None,
               single: bool = False) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Refine the delays of one component per row by Newton steps on the matched-filter
    power ``J(τ) = |Σ_f x(f)·conj(Q(f))·e^{j2πfτ}|²`` (the ML statistic in white noise).

    ``x``: complex ``[R, N]`` spectra holding the component (plus anything else);
    ``q_conj``: ``conj(Q)``, ``[N]`` or ``[R, N]`` (None: Q = 1 in every bin); ``q_energy``: ``Σ_f |Q|²``, scalar or
    ``[R]``; ``tau0``: float ``[R]`` starting delays in samples (within ~0.3 sample);
    ``ramp0``: ``phase_ramp(tau0)`` if the caller has it; ``single``: work in complex64
    (relative precision ~1e-7: for echoes, not for a leakage 100 dB above the noise).
    Returns (τ ``[R]`` samples, amplitude ``[R]`` complex128, ``e^{j2πfτ}`` ``[R, N]`` at
    τ, complex64 if ``single``).
    """
    n = x.shape[-1]
    rows = x.shape[0]
    tau_all = np.array(tau0, dtype=np.float64).reshape(-1)
    amp_all = np.empty(rows, np.complex128)
    ctype = np.complex64 if single else np.complex128
    ramp_all = np.empty((rows, n), ctype)
    qc = None if q_conj is None else np.asarray(q_conj)
    qe = np.broadcast_to(np.asarray(q_energy, dtype=np.float64), (rows,))
    d1, d2 = _deriv_weights(n, single)
    if single and qc is not None:
        qc = qc.astype(np.complex64)
    for lo in range(0, rows, CHUNK_ROWS):
        hi = min(rows, lo + CHUNK_ROWS)
        if qc is None:  # flat pulse (untapered ZC): conj(Q) = 1
            w = x[lo:hi].astype(ctype, copy=False)
        else:
            w = x[lo:hi].astype(ctype, copy=False) * (qc[lo:hi] if qc.ndim == 2 else qc)
        tau = tau_all[lo:hi]
        ramp = ramp0[lo:hi].astype(ctype, copy=False) if ramp0 is not None else \
            phase_ramp(tau, n, ctype)
        for _ in range(n_iter):
            v = w * ramp
            z = v.sum(axis=-1).astype(np.complex128)  # no BLAS: single-threaded, exact order
            z1 = np.einsum("ij,j->i", v, d1).astype(np.complex128)
            z2 = np.einsum("ij,j->i", v, d2).astype(np.complex128)
            g = 2.0 * (z.real * z1.real + z.imag * z1.imag)
            h = 2.0 * (np.abs(z1) ** 2 + (z.real * z2.real + z.imag * z2.imag))
            # at a maximum h < 0; elsewhere step uphill by at most MAX_NEWTON_STEP
            step = np.where(h < 0, -g / np.where(h < 0, h, -1.0), np.sign(g) * MAX_NEWTON_STEP)
            tau = tau + np.clip(step, -MAX_NEWTON_STEP, MAX_NEWTON_STEP)
            ramp = phase_ramp(tau, n, ctype)
        z = np.einsum("ij,ij->i", w, ramp).astype(np.complex128)
        tau_all[lo:hi] = tau
        amp_all[lo:hi] = z / qe[lo:hi]
        ramp_all[lo:hi] = ramp
    return tau_all, amp_all, ramp_all


@lru_cache(maxsize=8)
def _deriv_weights(n: int, single: bool) -> tuple[np.ndarray, np.ndarray]:
    m3 = freq_weights(n)[1]
    d1 = np.ascontiguousarray(m3[:, 1])
    d2 = np.ascontiguousarray(m3[:, 2])
    if single:
        d1, d2 = d1.astype(np.complex64), d2.astype(np.complex64)
    d1.setflags(write=False)
    d2.setflags(write=False)
    return d1, d2


def rms_bandwidth(q: np.ndarray) -> float:
    """RMS bandwidth β of a pulse spectrum ``q`` ``[N]`` in cycles per sample:
    ``β² = Σ f²|Q|² / Σ |Q|²`` (f = fftfreq(N))."""
    f = freq_weights(q.size)[0]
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
