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
        ab, na, block = plan
        # the phases of both short exponentials in one outer product, cos and sin written
        # straight into the real and imaginary parts (no complex exp, no conversion)
        ph = np.multiply.outer(tau * (TWO_PI / n), ab)
        short_dtype = np.complex64 if dtype == np.complex64 else np.complex128
        e = np.empty(ph.shape, short_dtype)
        np.cos(ph, out=e.real, casting="same_kind")
        np.sin(ph, out=e.imag, casting="same_kind")
        out = np.empty((tau.size, na, block), short_dtype)
        np.multiply(e[:, :na, None], e[:, None, na:], out=out)
        return out.reshape(tau.size, n).astype(dtype, copy=False)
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
def _ramp_plan(n: int) -> tuple[np.ndarray, int, int] | None:
    """(bin indices of the outer factor × B followed by those of the inner one, number of
    outer indices, B) for even n, or None (running product)."""
    if n % 2 or n < 64:
        return None
    half = n // 2
    block = max((b for b in range(1, int(math.isqrt(n)) + 1) if half % b == 0), default=1)
    if block < 8:
        return None
    na = half // block
    a_idx = np.concatenate([np.arange(na), np.arange(-na, 0)]).astype(np.float64)
    b_idx = np.arange(block, dtype=np.float64)
    ab = np.concatenate([a_idx * block, b_idx])
    ab.setflags(write=False)
    return ab, 2 * na, block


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


def newton_fit(x: np.ndarray, q_conj: np.ndarray | None, q_energy: np.ndarray | float,
               tau0: np.ndarray, n_iter: int = 3, *, ramp0: np.ndarray | None = None,
               single: bool = False) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Refine the delays of one component per row by Newton steps on the matched-filter
    power ``J(τ) = |Σ_f x(f)·conj(Q(f))·e^{j2πfτ}|²`` (the ML statistic in white noise).

    ``x``: complex ``[R, N]`` spectra holding the component (plus anything else);
    ``q_conj``: ``conj(Q)``, ``[N]`` or ``[R, N]`` (None: Q = 1 in every bin); ``q_energy``:
    ``Σ_f |Q|²``, scalar or ``[R]``; ``tau0``: float ``[R]`` starting delays in samples
    (within ~0.3 sample); ``ramp0``: ``phase_ramp(tau0)`` if the caller has it; ``single``:
    work in complex64 (relative precision ~1e-7: for echoes, not for a leakage 100 dB above
    the noise). Returns (τ ``[R]`` samples, amplitude ``[R]`` complex128, ``e^{j2πfτ}``
    ``[R, N]`` at τ, complex64 if ``single``).

    All rows in one pass (no per-row or per-block loop): the statistic and its two
    τ-derivatives are one reduction against the weights ``[3, N]`` (1, j2πf, −(2πf)²).
    """
    n = x.shape[-1]
    ctype = np.complex64 if single else np.complex128
    tau = np.array(tau0, dtype=np.float64).reshape(-1)
    w = x.astype(ctype, copy=False)
    if q_conj is not None:
        w = w * np.asarray(q_conj).astype(ctype, copy=False)
    ramp = ramp0.astype(ctype, copy=False) if ramp0 is not None else phase_ramp(tau, n, ctype)
    fpow = _freq_powers(n, single)
    for _ in range(n_iter):
        v = w * ramp
        # Σ v·f^k, k = 0, 1, 2, as real reductions of the real and imaginary parts (real
        # einsum is several times faster than complex; no BLAS: single-threaded, exact order)
        # (the interleaved re, im of v against weights zero on the other part: no copy)
        s = np.einsum("ij,kj->ik", v.view(fpow.dtype), fpow).astype(np.float64)
        a0, a1, a2, b0, b1, b2 = s.T
        # z = Σv, z′ = j2π·Σv·f, z″ = −4π²·Σv·f²; J′ = 2·Re(z*·z′) = 4π·num and
        # J″ = 2·(|z′|² + Re(z*·z″)) = −8π²·den, so the Newton step −J′/J″ = num / (2π·den)
        num = a1 * b0 - a0 * b1
        den = (a0 * a2 + b0 * b2) - (a1 * a1 + b1 * b1)
        # at a maximum J″ < 0 (den > 0); elsewhere step uphill by at most MAX_NEWTON_STEP
        pos = den > 0
        step = np.where(pos, num / (TWO_PI * np.where(pos, den, 1.0)),
                        np.sign(num) * MAX_NEWTON_STEP)
        tau = tau + np.maximum(np.minimum(step, MAX_NEWTON_STEP), -MAX_NEWTON_STEP)
        ramp = phase_ramp(tau, n, ctype)
    z = (w * ramp).sum(axis=-1).astype(np.complex128)
    return tau, z / np.asarray(q_energy, dtype=np.float64), ramp


@lru_cache(maxsize=8)
def _freq_powers(n: int, single: bool) -> np.ndarray:
    """Weights ``[6, 2n]`` on interleaved (re, im) pairs: rows 0–2 pick the real parts times
    1, f, f², rows 3–5 the imaginary parts (f = fftfreq(n); float32 if ``single``)."""
    f = freq_weights(n)[0]
    fk = np.stack([np.ones(n), f, f * f])
    fp = np.zeros((6, n, 2))
    fp[:3, :, 0] = fk
    fp[3:, :, 1] = fk
    fp = fp.reshape(6, 2 * n).astype(np.float32 if single else np.float64)
    fp.setflags(write=False)
    return fp


def rms_bandwidth(q: np.ndarray) -> float:
    """RMS bandwidth β of a pulse spectrum ``q`` ``[N]`` in cycles per sample:
    ``β² = Σ f²|Q|² / Σ |Q|²`` (f = fftfreq(N))."""
    f = freq_weights(q.size)[0]
    p = np.abs(q) ** 2
    return float(math.sqrt(np.sum(f * f * p) / np.sum(p)))


def crb_delay(snr_linear: float, rms_bandwidth: float) -> float:
    """Cramér–Rao bound on the delay of one path with unknown complex amplitude in white
    complex Gaussian noise, for one value: ``σ_τ = 1 / (2π·β·√(2·SNR))``, in the reciprocal
    unit of the RMS bandwidth β (samples for β in cycles per sample, seconds for β in Hz;
    a flat band B has β = B/√12). SNR is the linear post-correlation energy SNR
    ``|a|²·Σ_k|p[k]|² / σ²`` (for a flat spectrum, the peak-tap SNR); SNR ≤ 0 (or NaN)
    gives ``inf``. This is the one home of the formula: :func:`crb_delay_samples` is its
    array form (the same floating-point operations element by element); this plain-float
    form is for per-echo loops (~0.1 µs a call, no numpy)."""
    if snr_linear > 0.0:
        return 1.0 / (TWO_PI * rms_bandwidth * math.sqrt(2.0 * snr_linear))
    return math.inf


def crb_delay_samples(snr_linear: np.ndarray | float, beta_cycles_per_sample: float
                      ) -> np.ndarray:
    """:func:`crb_delay` of every SNR of ``snr_linear`` (linear, any shape), β in cycles
    per sample: float64 array of the same shape, in samples (``inf`` where SNR ≤ 0 or NaN).
    The same floating-point operations as :func:`crb_delay`, so equal to it bit for bit."""
    snr = np.asarray(snr_linear, dtype=np.float64)
    with np.errstate(divide="ignore"):
        return 1.0 / (TWO_PI * beta_cycles_per_sample
                      * np.sqrt(2.0 * np.where(snr > 0.0, snr, 0.0)))


def joint_crb(lead: np.ndarray, pulse: np.ndarray, tau: np.ndarray, amp: np.ndarray,
              sigma2: float) -> tuple[np.ndarray, float]:
    """Cramér–Rao bounds of the joint model ``c·L(f) + Σ_j a_j·P(f)·e^{−j2πfτ_j}`` in white
    complex Gaussian noise of power ``sigma2`` per tap: a nuisance component ``lead``
    (spectrum ``[N]``, e.g. the leakage template at its calibrated delay) of unknown complex
    gain c, and paths of unknown complex amplitudes ``amp`` and delays ``tau`` (samples),
    pulse spectrum ``pulse`` ``[N]``. The Fisher information of the real parameters
    (Re c, Im c, Re a_j, Im a_j, τ_j) is ``(2/(N·σ²))·Re(GᴴG)``, G the model's derivatives
    over the N bins (noise power N·σ² per bin); its inverse's delay entries are returned as
    σ_τ ``[k]`` (samples; ``inf`` where the information is singular), with the variance of
    c (``E|ĉ − c|²``, tap units²). With no nuisance overlap the delay entry is the
    single-path :func:`crb_delay` (the amplitude is orthogonal to the delay derivative)."""
    n = pulse.size
    tau = np.asarray(tau, np.float64).reshape(-1)
    amp = np.asarray(amp, np.complex128).reshape(-1)
    k = tau.size
    f = freq_weights(n)[0]
    cols = np.asarray(pulse, np.complex128)[None, :] * np.conj(phase_ramp(tau, n))
    # the complex Gram matrix of the 1 + 2k distinct columns (lead, paths, delay
    # derivatives); a column times j only rotates its products. einsum, not a BLAS matmul:
    # a multi-threaded BLAS on a process pinned to one CPU costs ~1 ms per call here
    v = np.empty((1 + 2 * k, n), np.complex128)
    v[0] = lead
    v[1:1 + k] = cols
    v[1 + k:] = (amp[:, None] * (-1j * TWO_PI) * f[None, :]) * cols
    m = np.einsum("in,jn->ij", v.conj(), v)
    # real parameters (Re c, Im c, Re a_j, Im a_j, τ_j): column index into v and the
    # factor (1 or j) it carries
    idx = np.r_[0, 0, 1:1 + k, 1:1 + k, 1 + k:1 + 2 * k]
    rot = np.r_[1.0, 1j, np.ones(k), np.full(k, 1j), np.ones(k)]
    fim = (2.0 / (n * sigma2)) * (np.conj(rot)[:, None] * rot[None, :]
                                  * m[idx[:, None], idx[None, :]]).real
    return _crb_from_fim(fim, k)


def _crb_from_fim(fim: np.ndarray, k: int) -> tuple[np.ndarray, float]:
    """The delay σ ``[k]`` and the nuisance gain's variance of :func:`joint_crb` from the
    Fisher information of (Re c, Im c, Re a_j, Im a_j, τ_j)."""
    try:
        cov = np.linalg.inv(fim)
    except np.linalg.LinAlgError:
        return np.full(k, math.inf), math.inf
    d = np.diag(cov)
    if not np.all(np.isfinite(d)) or np.any(d <= 0):
        return np.full(k, math.inf), math.inf
    return np.sqrt(d[2 + 2 * k:]), float(d[0] + d[1])


def dirichlet(d: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The flat band's pulse in the delay domain, the periodic Dirichlet kernel
    ``D(d) = (1/N)·Σ_f e^{j2πfd}`` over f = fftfreq(N) (``e^{−jπd/N}·sin(πd)/(N·sin(πd/N))``
    for N even), and its first two derivatives, at delays ``d`` (samples, any shape; wrapped
    into [−N/2, N/2)); the closed form of :func:`sectormap.dsp.clean_flat._kernel_point`."""
    d = (np.asarray(d, np.float64) + 0.5 * n) % n - 0.5 * n
    u = math.pi / n
    a = math.pi ** 2 - u * u
    small = np.abs(d) < 1e-3
    ds = np.where(small, 1.0, d)
    b = n * np.sin(u * ds)
    ucot = n * u * np.cos(u * ds) / b
    g = np.sin(math.pi * ds) / b
    g1 = (math.pi * np.cos(math.pi * ds) - g * n * u * np.cos(u * ds)) / b
    g2 = -a * g - 2.0 * ucot * g1
    g = np.where(small, 1.0 - a * d * d / 6.0, g)
    g1 = np.where(small, -a * d / 3.0, g1)
    g2 = np.where(small, -a / 3.0, g2)
    if n % 2:
        return g.astype(np.complex128), g1.astype(np.complex128), g2.astype(np.complex128)
    h = np.exp(-1j * u * d)
    return h * g, h * (g1 - 1j * u * g), h * (g2 - u * u * g - 2j * u * g1)


def joint_crb_flat(lead_delay: np.ndarray, lead_gain: np.ndarray, tau: np.ndarray,
                   amp: np.ndarray, sigma2: float, n: int) -> tuple[np.ndarray, float]:
    """:func:`joint_crb` for the flat pulse (every bin 1) and a nuisance made of pulses
    (``lead_delay`` samples, ``lead_gain``: e.g. the leakage template's components at its
    delay), in closed form: the products of two model columns over the N bins are N times
    their products over the taps, which for the flat band are the kernel's own values —
    ``⟨P_s, P_t⟩ = D(s − t)``, ``⟨P_s, ∂_t P_t⟩ = −D′(s − t)``,
    ``⟨∂_s P_s, ∂_t P_t⟩ = −D″(s − t)`` (:func:`dirichlet`). No N-bin array is formed (and
    no BLAS call made)."""
    tau = np.asarray(tau, np.float64).reshape(-1)
    amp = np.asarray(amp, np.complex128).reshape(-1)
    ld = np.asarray(lead_delay, np.float64).reshape(-1)
    lg = np.asarray(lead_gain, np.complex128).reshape(-1)
    k = tau.size
    # the 1 + 2k distinct columns (lead, paths, amplitude × delay derivatives): Gram matrix
    m = np.empty((1 + 2 * k, 1 + 2 * k), np.complex128)
    d0, _, _ = dirichlet(ld[:, None] - ld[None, :], n)
    m[0, 0] = np.sum(lg.conj()[:, None] * d0 * lg[None, :])
    e0, e1, _ = dirichlet(ld[:, None] - tau[None, :], n)  # [C, k]
    m[0, 1:1 + k] = np.sum(lg.conj()[:, None] * e0, axis=0)
    m[0, 1 + k:] = -np.sum(lg.conj()[:, None] * e1, axis=0) * amp
    p0, p1, p2 = dirichlet(tau[:, None] - tau[None, :], n)
    m[1:1 + k, 1:1 + k] = p0
    m[1:1 + k, 1 + k:] = -p1 * amp[None, :]
    m[1 + k:, 1 + k:] = -p2 * (amp.conj()[:, None] * amp[None, :])
    low = np.tril_indices(1 + 2 * k, -1)
    m[low] = m.T[low].conj()
    idx = np.r_[0, 0, 1:1 + k, 1:1 + k, 1 + k:1 + 2 * k]
    rot = np.r_[1.0, 1j, np.ones(k), np.full(k, 1j), np.ones(k)]
    fim = (2.0 / sigma2) * (np.conj(rot)[:, None] * rot[None, :]
                            * m[idx[:, None], idx[None, :]]).real
    return _crb_from_fim(fim, k)
