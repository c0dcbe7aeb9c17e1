"""Echoes in CIRs: noise floor, OS-CFAR, CLEAN-style successive subtraction, sub-sample RTT
with its Cramér–Rao σ, flags; and the paper's strongest-peak rule.

Detection of one sweep (all sectors at once, rows of ``[S, N]`` arrays):

1. Noise power per tap σ² from the CIR tail (:func:`~sectormap.dsp.correlate.
   noise_power_from_tail`), so the floor never includes an echo.
2. CLEAN: the strongest local maximum of the residual |r|² is a candidate if it exceeds
   both the global threshold ``α_g·σ²`` (``α_g = −ln Pfa``: exponential noise power) and the
   OS-CFAR threshold of the residual around it (``α_os`` from Pfa for the rank-k order
   statistic of the training cells, Rohling 1983). Further local maxima within
   ``pick_within_db`` of it and ``min_separation`` taps apart are taken in the same
   iteration. Each candidate's delay and complex amplitude are fitted by Newton steps on
   the matched-filter statistic of the known pulse (ML in white noise; no parabolic bias),
   then the fitted pulse is subtracted from the residual spectrum. Weak echoes behind strong
   ones appear once the strong ones are gone.
3. Refinement: every component (and the leakage component, when a template is given) is
   re-fitted on the residual plus itself (Gauss–Seidel), which separates components closer
   than 1/B (leakage residue and a near wall, floor and wall).
4. Per echo: RTT = τ / f_s (circular: τ > N/2 is negative), SNR = |a|²·E_p/σ² with
   ``E_p = Σ_k |p[k]|²`` of the unit-peak pulse (the energy SNR; = peak SNR for a flat
   spectrum), σ = CRB ``1/(2πβ√(2·SNR))`` with β the pulse's RMS bandwidth; flags.

Two implementations of this schedule: the compiled one (:mod:`~sectormap.dsp.clean_flat`,
numba, on delay-domain residuals) for the flat pulse of a Zadoff–Chu period or a Golay pair
with a calibration's leakage template, the default; and the spectral one here (numpy, on
residual spectra), for any pulse, ``DetectorConfig(compiled=False)`` and installations
without numba. They agree to a fraction of the CRB on isolated echoes
(``tests/test_dsp_compiled.py``).
"""

from __future__ import annotations

import dataclasses
import logging
import math
import signal
import threading
import time
from dataclasses import dataclass
from functools import lru_cache
from typing import TYPE_CHECKING

import numpy as np
import scipy.fft as sfft

from sectormap.dsp.correlate import (
    TAIL_START_FRACTION,
    TAIL_STOP_FRACTION,
    _fused_sums,
    noise_power_from_tail,
)
from sectormap.dsp.fit import (
    MAX_NEWTON_STEP,
    TWO_PI,
    crb_delay,
    dirichlet,
    joint_crb,
    joint_crb_flat,
    newton_fit,
    phase_ramp,
    rms_bandwidth,
)
from sectormap.dsp.leakage import (
    JOINT_CLEAN_ITERATIONS,
    JOINT_ITERATIONS,
    JOINT_MAX_MOVE_TAPS,
    JOINT_MIN_LEAK_OFFSET_TAPS,
    JOINT_MIN_SEPARATION_TAPS,
    JOINT_STEP_TOL,
    MAX_DRIFT_SAMPLES,
    REANCHOR_SAMPLES,
    LeakageModel,
)
from sectormap.dsp.types import CIR, Echo, EchoFlags, SectorEchoes
from sectormap.firmware_iface import base as k
from sectormap.firmware_iface.base import BAD_CAPTURE_FLAGS, CaptureFlags, ConfigError

if TYPE_CHECKING:  # numba is imported only when the compiled path runs
    from sectormap.dsp.clean_flat import CleanParams

_log = logging.getLogger(__name__)

FFT_WORKERS = 1
FLAT_RMS_BANDWIDTH = 1.0 / math.sqrt(12.0)  # cycles per sample, the full band
CONVERGED_FRACTION = 0.1  # passes stop once every update changes less than 0.1 σ² a tap
SIDELOBE_MARGIN = 4.0  # a same-iteration pick must exceed 4× (6 dB) the sidelobe envelope
MIN_COMPILED_TAPS = 64  # shorter CIRs take the spectral path
WARM_UP_LOG_S = 2.0  # a warm-up still running after this is compiling: say so
FLAT_PULSE_TOLERANCE = 1e-12  # |P − 1| in every bin below this: the pulse is the flat one


@dataclass(frozen=True)
class DetectorConfig:
    """Settings of :func:`detect_echoes`.

    ``pfa``: false-alarm probability per tap (global and OS-CFAR thresholds);
    ``max_echoes``: echoes per sector at most; ``os_train``/``os_guard``: OS-CFAR training
    and guard cells on each side; ``os_rank_fraction``: order statistic k = fraction × cells;
    ``low_snr_db``: echoes below this SNR are flagged LOW_SNR; ``pick_within_db``,
    ``min_separation_taps``: several candidates per CLEAN iteration; ``max_delay_s``:
    search echoes up to this RTT (default: the round trip of
    ``constants.DEFAULT_MAX_ECHO_RANGE_M``, 150 m; None: half the period, 768 m at the
    defaults); ``negative_taps``: also search this many taps before 0 (pre-cursor /
    leakage residue); ``newton_iterations``, ``refine_passes``: Jacobi passes re-fitting
    every component (and the leakage) on the residual plus itself. ``compiled``: run the
    CLEAN compiled (:mod:`~sectormap.dsp.clean_flat`, numba) when the pulse is flat and
    the leakage model has its template's components; False, or any other pulse: the
    spectral reference implementation of the same schedule, several times slower;
    ``fit_window_taps``: the residual taps each side of a delay that a compiled fit sums
    (the fitted pulse itself is never truncated). ``joint_leakage``: fit the leakage (held
    at its calibrated delay) jointly with the echoes within ``leak_guard_taps`` of it, and
    give those echoes the joint Cramér–Rao σ and ``LEAKAGE_OVERLAP`` (docs/dsp.md, "Near
    zero delay"); on by default. False: the leakage and those echoes are fitted in turn
    (decimetres off for walls under a metre away on ADC dwells; 0.7× the echo time).
    """

    pfa: float = 1e-4
    max_echoes: int = 8
    os_train: int = 16
    os_guard: int = 2
    os_rank_fraction: float = 0.75
    low_snr_db: float = 15.0
    pick_within_db: float = 25.0
    min_separation_taps: float = 2.5
    max_delay_s: float | None = 2.0 * k.DEFAULT_MAX_ECHO_RANGE_M / k.SPEED_OF_LIGHT_M_S
    negative_taps: int = 0
    newton_iterations: int = 1
    leak_alternations: int = 2
    leak_coupling_taps: float = 3.0
    leak_guard_taps: float = 1.5
    refine_radius_taps: float = 2.0
    local_passes: int = 2
    pick_passes: int = 3
    refine_passes: int = 1
    compiled: bool = True
    fit_window_taps: int = 32
    joint_leakage: bool = True

    def __post_init__(self) -> None:
        if not (0.0 < self.pfa < 1.0):
            raise ConfigError(f"detector pfa must be in (0, 1), got {self.pfa!r}", key="pfa",
                              value=self.pfa)
        if not (isinstance(self.max_echoes, int) and self.max_echoes >= 1):
            raise ConfigError(f"max_echoes must be an integer >= 1, got {self.max_echoes!r}",
                              key="max_echoes", value=self.max_echoes)
        if not (isinstance(self.os_train, int) and self.os_train >= 2 and self.os_guard >= 0):
            raise ConfigError(f"os_train must be >= 2 and os_guard >= 0, got "
                              f"{self.os_train!r}, {self.os_guard!r}", key="os_train",
                              value=self.os_train)
        if not (isinstance(self.fit_window_taps, int) and self.fit_window_taps >= 4):
            raise ConfigError(f"fit_window_taps must be an integer >= 4, got "
                              f"{self.fit_window_taps!r}", key="fit_window_taps",
                              value=self.fit_window_taps)
        if self.max_delay_s is not None and not (math.isfinite(self.max_delay_s)
                                                 and self.max_delay_s > 0):
            raise ConfigError(f"max_delay_s must be positive (or None), got "
                              f"{self.max_delay_s!r}", key="max_delay_s",
                              value=self.max_delay_s)
        if not (0.0 < self.os_rank_fraction <= 1.0):
            raise ConfigError(f"os_rank_fraction must be in (0, 1], got "
                              f"{self.os_rank_fraction!r}", key="os_rank_fraction",
                              value=self.os_rank_fraction)

    @property
    def global_alpha(self) -> float:
        """Threshold over σ² for exponential noise power at ``pfa``: −ln Pfa."""
        return -math.log(self.pfa)

    @property
    def os_cells(self) -> int:
        return 2 * self.os_train

    @property
    def os_rank(self) -> int:
        return max(1, min(self.os_cells, round(self.os_rank_fraction * self.os_cells)))

    @property
    def os_alpha(self) -> float:
        return os_cfar_alpha(self.os_cells, self.os_rank, self.pfa)


@lru_cache(maxsize=64)
def os_cfar_alpha(n_cells: int, rank: int, pfa: float) -> float:
    """Scale α of the OS-CFAR threshold ``α·x_(k)`` for exponential noise:
    ``Pfa = Π_{i=0}^{k−1} (n−i)/(n−i+α)``, solved by bisection (n cells, rank k, 1-based)."""
    if not (1 <= rank <= n_cells and 0 < pfa < 1):
        raise ConfigError(f"OS-CFAR needs 1 <= rank <= cells and 0 < pfa < 1, got rank "
                          f"{rank}, cells {n_cells}, pfa {pfa}", key="os_rank", value=rank)
    i = np.arange(rank)
    target = math.log(pfa)

    def log_pfa(alpha: float) -> float:
        return float(np.sum(np.log((n_cells - i) / (n_cells - i + alpha))))

    lo, hi = 0.0, 1.0
    while log_pfa(hi) > target:
        hi *= 2.0
    for _ in range(100):
        mid = 0.5 * (lo + hi)
        if log_pfa(mid) > target:
            lo = mid
        else:
            hi = mid
    return 0.5 * (lo + hi)


def os_cfar_threshold(power: np.ndarray, n_train: int, n_guard: int, rank: int,
                      alpha: float) -> np.ndarray:
    """OS-CFAR threshold for every tap of circular power profiles ``[..., N]``: α times the
    rank-th smallest of the ``n_train`` cells each side beyond ``n_guard`` guard cells.
    Returns float64 ``[..., N]``."""
    p = np.asarray(power, dtype=np.float64)
    n = p.shape[-1]
    offsets = np.concatenate([np.arange(-n_guard - n_train, -n_guard),
                              np.arange(n_guard + 1, n_guard + 1 + n_train)])
    idx = (np.arange(n)[:, None] + offsets[None, :]) % n
    cells = p[..., idx]  # [..., N, 2·n_train]
    kth = np.partition(cells, rank - 1, axis=-1)[..., rank - 1]
    return alpha * kth


def paper_rule(cir: CIR, *, bandwidth_hz: float, min_delay_s: float = 0.0
               ) -> list[tuple[float, float]]:
    """The paper's rule per sector: the RTT of the strongest tap (at or after
    ``min_delay_s``) and RTT + 1/BW. Returns ``[(rtt_s, rtt_s + 1/bandwidth_hz)]`` per row
    of ``cir.taps``; the distance interval is ``(c/2)·rtt`` … ``(c/2)·(rtt + 1/BW)``."""
    if not (np.isfinite(bandwidth_hz) and bandwidth_hz > 0):
        raise ConfigError(f"bandwidth_hz must be positive, got {bandwidth_hz!r}",
                          key="bandwidth_hz", value=bandwidth_hz)
    power = np.abs(cir.taps) ** 2
    usable = cir.delay_s >= min_delay_s
    if not usable.any():
        raise ConfigError(f"no tap at or after min_delay_s={min_delay_s!r}",
                          key="min_delay_s", value=min_delay_s)
    masked = np.where(usable[None, :], power, -1.0)
    k = np.argmax(masked, axis=-1)
    return [(float(cir.delay_s[i]), float(cir.delay_s[i] + 1.0 / bandwidth_hz)) for i in k]


def detect_echoes(cir: CIR, pulse: np.ndarray, *, config: DetectorConfig | None = None,
                  leakage: LeakageModel | None = None, spectrum: np.ndarray | None = None
                  ) -> tuple[list[SectorEchoes], LeakageModel | None]:
    """Echoes of every sector of ``cir``.

    ``pulse``: complex ``[N]`` spectrum of a unit path at delay 0 as it appears in the CIR
    (``Correlator.pulse``). ``leakage``: the leakage component to fit jointly (its taps must
    already be subtracted from ``cir``); ``spectrum``: ``fft(cir.taps)`` in complex128 if the
    caller has it. Returns the echo lists (one per row, sorted by RTT) and the re-fitted
    leakage model (None if none was given).
    """
    cfg = config or DetectorConfig()
    taps = cir.taps
    s_rows, n = taps.shape
    pulse = np.asarray(pulse, dtype=np.complex128)
    if pulse.shape != (n,):
        raise ConfigError(f"pulse must have shape ({n},), got {pulse.shape}", key="pulse",
                          value=pulse.shape)
    fs = cir.sample_rate_hz
    sigma2 = np.asarray(cir.noise_power, dtype=np.float64)
    # the separations and radii of the config are for a flat spectrum (main lobe ±1 tap);
    # a tapered pulse's wider main lobe stretches them
    pinfo = _pulse_info(pulse)
    width = pinfo.width
    if width > 1.0:
        cfg = dataclasses.replace(
            cfg, min_separation_taps=cfg.min_separation_taps * width,
            refine_radius_taps=cfg.refine_radius_taps * width,
            leak_coupling_taps=cfg.leak_coupling_taps * width,
            leak_guard_taps=cfg.leak_guard_taps * width)
    pulse_conj, pulse64 = pinfo.conj, pinfo.single  # None: flat, newton_fit skips the multiply
    pulse_energy = pinfo.energy
    e_p = pulse_energy / n  # Σ_k |p[k]|² (Parseval, numpy's ifft normalisation)
    beta = pinfo.beta

    max_tap = n // 2 if cfg.max_delay_s is None else min(n // 2, int(cfg.max_delay_s * fs) + 1)
    search = np.zeros(n, bool)
    search[:max_tap] = True
    if cfg.negative_taps:
        search[n - cfg.negative_taps:] = True
    alive = (sigma2 > 0) & np.isfinite(sigma2)

    leak = leakage.copy() if leakage is not None else None
    if (cfg.compiled and pulse_conj is None and cfg.newton_iterations == 1
            and n >= MIN_COMPILED_TAPS and (leak is None or leak.comp_delay is not None)
            and _compiled_available()):
        spec = (np.asarray(spectrum, dtype=np.complex128) if spectrum is not None
                else sfft.fft(taps, axis=-1, workers=FFT_WORKERS))
        comp_tau, comp_amp, sigma2 = _clean_compiled(spec, alive, search, max_tap, leak,
                                                     cfg)
        return _sector_echoes(cir, comp_tau, comp_amp, sigma2, e_p, beta, cfg,
                          leak if cfg.joint_leakage else None, pulse,
                              width), leak

    search2 = np.repeat(search, 2)  # on the 2× grid: cell 2k is tap k, 2k+1 is k + ½
    thr_global = cfg.global_alpha * sigma2  # [S]

    # the residual in single precision: rounding stays ~30 dB under the thermal floor even
    # beside a leakage 110 dB above it (the leakage projections are done in double)
    resid = (np.array(spectrum, dtype=np.complex64) if spectrum is not None
             else sfft.fft(taps, axis=-1, workers=FFT_WORKERS).astype(np.complex64))
    comps = _Components(s_rows, cfg.max_echoes, n)
    if leak is not None:
        rows = np.flatnonzero(leak.active)
        if rows.size:  # fit the leakage first, on the residual plus itself
            leak.fit_subtract(resid, rows)
            leak.reanchor(resid, rows)
            # the floor of the CIR handed in still holds the sidelobes of its leakage residue
            sigma2 = noise_power_from_tail(sfft.ifft(resid, axis=-1, workers=FFT_WORKERS))
            thr_global = cfg.global_alpha * sigma2
            alive = (sigma2 > 0) & np.isfinite(sigma2)

    counts = np.zeros(s_rows, int)
    sigma2 = np.array(sigma2, dtype=np.float64)  # own copy: rows are updated in place
    # the sectors still in CLEAN (lock-step): a row without picks in one pass has an
    # unchanged residual, so it would find none in any later pass either; it drops out
    act = np.arange(s_rows)
    for it in range(cfg.max_echoes):
        every = act.size == s_rows
        pw = _power_2x(resid if every else resid[act])
        if it:
            # the floor of the residual tail drops as misfit leakage residue and the
            # sidelobes of strong echoes are taken out: follow it
            sigma2[act] = _tail_floor(pw)
            thr_global = cfg.global_alpha * sigma2
        guard = None
        if it == 0 and leak is not None:
            # the leakage fit is still pulled by the echoes: its residue is not an echo yet
            guard = np.where(leak.active, leak.tau, np.nan)[act]
        picks = _pick(pw, search2, thr_global[act], alive[act], counts[act], cfg, guard)
        if not any(picks):
            break
        rows = np.array([r for i, r in enumerate(act.tolist()) for _ in picks[i]], dtype=int)
        tau0 = np.array([t for p in picks for t in p])
        act = np.unique(rows)
        # all picks of this iteration at once; picks are never sidelobes of each other
        # (see _pick) and the refinement below removes their mutual bias
        tau, amp, ramp = newton_fit(resid[rows], pulse_conj, pulse_energy, tau0,
                                    cfg.newton_iterations, single=True)
        contrib = _contrib(amp, ramp, pulse64)
        _scatter_sub(resid, rows, contrib)
        conv = CONVERGED_FRACTION * sigma2
        multi = np.flatnonzero(np.bincount(rows, minlength=s_rows)[rows] > 1)
        for _ in range(cfg.pick_passes - 1):
            if multi.size == 0:
                break
            # re-fit the picks that share a row with the others subtracted (Jacobi): their
            # mutual sidelobe pull would otherwise leave misfit residue for ghost picks
            moved = _refit_picks(resid, rows, multi, tau, amp, ramp, contrib, pulse_conj,
                                 pulse_energy, pulse64, cfg, conv)
            multi = multi[moved]
        if leak is not None:
            # leakage and the new echoes near it pull each other's fits; alternate until the
            # residue near 0 is gone, before CLEAN can mistake it for echoes
            tau, amp, ramp, contrib = _alternate_with_leak(
                resid, leak, rows, tau, amp, ramp, contrib, pulse_conj, pulse_energy,
                pulse64, cfg, conv)
        new = comps.add(rows, tau, amp, ramp, contrib)
        if leak is not None and cfg.joint_leakage:
            # the rows with a new component near their leakage: fitted jointly with it
            d = np.abs(tau - leak.tau[rows]) % n
            near_rows = np.unique(rows[np.minimum(d, n - d) < cfg.leak_guard_taps])
            _joint_with_leak(resid, leak, comps, near_rows, pulse64, cfg,
                             JOINT_CLEAN_ITERATIONS)
        counts += np.bincount(rows, minlength=s_rows)
        # echoes closer than ~2/B to an earlier one pull each other: Gauss–Seidel between
        # the new ones and their neighbours before the next pick can turn the misfit into
        # a ghost echo
        old = _neighbours(comps, new, cfg.refine_radius_taps, n)
        for _ in range(cfg.local_passes if old.size else 0):
            m_old = _refit(resid, comps, old, pulse, pulse_conj, pulse_energy, pulse64, cfg,
                           conv)
            m_new = _refit(resid, comps, new, pulse, pulse_conj, pulse_energy, pulse64, cfg,
                           conv)
            if not (m_old.any() or m_new.any()):
                break

    for _ in range(cfg.refine_passes):
        if leak is not None:
            leak.fit_subtract(resid, np.flatnonzero(leak.active), weighted=False)
        if comps.size == 0:
            continue
        # Jacobi pass over the components with no close neighbour, Gauss–Seidel (strongest
        # first) over those that have one: Jacobi can oscillate on strongly coupled pairs
        coupled = _neighbours(comps, comps.live, cfg.refine_radius_taps, n)
        free = np.setdiff1d(comps.live, coupled)
        conv = CONVERGED_FRACTION * sigma2
        _refit(resid, comps, free, pulse, pulse_conj, pulse_energy, pulse64, cfg, conv)
        # one component per row per step (rows do not interact), strongest first
        order = coupled[np.lexsort((-np.abs(comps.amp[coupled]), comps.rows[coupled]))]
        rank = np.zeros(order.size, int)
        for i in range(1, order.size):
            rank[i] = rank[i - 1] + 1 if comps.rows[order[i]] == comps.rows[order[i - 1]] else 0
        for r in range(int(rank.max()) + 1 if order.size else 0):
            _refit(resid, comps, np.sort(order[rank == r]), pulse, pulse_conj, pulse_energy,
                   pulse64, cfg, conv)
    if leak is not None and comps.size:
        rows = np.flatnonzero(leak.active)
        leak.fit_subtract(resid, rows, weighted=False)
        if cfg.joint_leakage:
            _joint_with_leak(resid, leak, comps, rows, pulse64, cfg)
        leak.reanchor(resid, rows)

    comp_tau: list[list[float]] = [[] for _ in range(s_rows)]
    comp_amp: list[list[complex]] = [[] for _ in range(s_rows)]
    live = comps.live
    for r, t, a in zip(comps.rows[live].tolist(), comps.tau[live].tolist(),
                       comps.amp[live].tolist(), strict=True):
        comp_tau[r].append(t)
        comp_amp[r].append(a)

    sigma2 = _tail_floor(_power_2x(resid))
    return _sector_echoes(cir, comp_tau, comp_amp, sigma2, e_p, beta, cfg,
                          leak if cfg.joint_leakage else None, pulse,
                          width), leak


@lru_cache(maxsize=1)
def _compiled_available() -> bool:
    """Whether the compiled CLEAN can run (numba imports); logged once if not."""
    try:
        from sectormap.dsp import clean_flat  # noqa: F401 - does numba import?
    except ImportError as e:
        _log.warning("numba is not available (%s): echoes are detected by the spectral "
                     "implementation, several times slower", e)
        return False
    return True


def warm_up() -> float:
    """Compile the echo detector and the CIR stage's period sums now (or load them from
    numba's on-disk cache) rather than on the first sweep: one detection of a small
    synthetic CIR with a leakage model, one period sum. The first call of an installation
    compiles for 20–30 s (a warning says so after :data:`WARM_UP_LOG_S`); later processes
    load the cache in under a second. Returns the seconds it took (0 without numba).

    Called from the main thread, it holds back SIGINT while it compiles: an interrupt
    inside numba's compiler leaves the kernels half-built (the next call fails with
    "no compiled object yet"), so a Ctrl-C now is handed to the handler that was in place
    (KeyboardInterrupt by default) once the kernels are whole."""
    if not _compiled_available():
        return 0.0
    if threading.current_thread() is not threading.main_thread():
        return _warm_up()  # signals are handled on the main thread only
    held: list[int] = []
    previous = signal.signal(signal.SIGINT, lambda signum, _frame: held.append(signum))
    try:
        return _warm_up()
    finally:
        signal.signal(signal.SIGINT, previous)
        if held:  # to the handler that was in place
            signal.raise_signal(signal.SIGINT)


def _warm_up() -> float:
    """The compilations of :func:`warm_up`; the seconds they took."""
    t0 = time.perf_counter()
    # loading from the cache takes well under a second: if this is still running after
    # WARM_UP_LOG_S it is compiling, and the caller should know why nothing happens
    notice = threading.Timer(WARM_UP_LOG_S, _log.warning,
                             ("compiling the echo detector (the first use after an install "
                              "takes 20–30 s, once)",))
    notice.daemon = True
    notice.start()
    n = MIN_COMPILED_TAPS
    taps = np.zeros((1, n), np.complex64)
    taps[0, 3] = 1.0
    taps[0, 1::7] += 1e-3
    cir = CIR(node_id=1, sweep_id=0, sectors=(0,), sample_rate_hz=1.0, taps=taps,
              delay_s=np.arange(n, dtype=np.float64), noise_power=np.array([1e-6]),
              flags=(0,))
    pulse = np.ones(n, complex)
    leak = LeakageModel.build(pulse[None, :], np.array([0.0]), np.array([True]),
                              c1=np.array([0.0j]),
                              components=(np.zeros((1, 1)), np.ones((1, 1), complex)))
    detect_echoes(cir, pulse, leakage=leak, config=DetectorConfig(max_delay_s=None))
    from sectormap.dsp.clean_flat import joint_crb_flat_nb  # the joint bound near the leakage
    joint_crb_flat_nb(np.zeros(1), np.ones(1, complex), np.array([0.5]), np.ones(1, complex),
                      1.0, n)
    fused = _fused_sums()  # and the CIR stage's compiled period sums
    if fused is not None:
        fused(np.zeros((2, 4), np.int16), np.zeros(4, np.float32), np.zeros(4, np.int32))
    notice.cancel()
    took = time.perf_counter() - t0
    if took > WARM_UP_LOG_S:
        _log.warning("compiled the echo detector in %.0f s (numba caches it: later runs "
                     "load it in under a second)", took)
    return took


def _clean_compiled(resid: np.ndarray, alive: np.ndarray, search: np.ndarray, max_tap: int,
                    leak: LeakageModel | None, cfg: DetectorConfig
                    ) -> tuple[list[list[float]], list[list[complex]], np.ndarray]:
    """The CLEAN schedule of :func:`detect_echoes` for the flat pulse, compiled
    (:mod:`~sectormap.dsp.clean_flat`): the residual spectrum ``resid`` ``[S, N]`` goes to
    the delay domain (taps and half-sample delays), every row is cleaned, the leakage
    ``leak`` re-fitted (and re-anchored) in place. Returns the components (delays in
    samples, amplitudes) of every row and the final noise floor per row ``[S]``."""
    from sectormap.dsp import clean_flat

    s_rows, n = resid.shape
    half = _half_sample_shift(n)
    x = np.empty((2 * s_rows, n), np.complex128)
    x[:s_rows] = resid
    np.multiply(resid, half, out=x[s_rows:])
    x = sfft.ifft(x, axis=-1, workers=FFT_WORKERS, overwrite_x=True)
    # real and imaginary planes [S, 2, N] (contiguous rows for the compiled loops)
    planes = np.empty((2 * s_rows, 2, n))
    planes[:, 0], planes[:, 1] = x.real, x.imag
    r, h = planes[:s_rows], planes[s_rows:]
    if leak is not None:
        active = leak.active.copy()
        comp_delay, comp_gain = leak.comp_delay, leak.comp_gain
        anchor = leak.anchor.copy()
        c1, c2, tau0 = leak.c1, leak.c2, leak.tau0
    else:
        active = np.zeros(s_rows, bool)
        # read-only like a LeakageModel's (read-only arrays are another numba type: a
        # writable pair would compile the kernel a second time)
        comp_delay = np.zeros((s_rows, 1))
        comp_gain = np.zeros((s_rows, 1), np.complex128)
        comp_delay.setflags(write=False)
        comp_gain.setflags(write=False)
        c1 = np.zeros(s_rows, np.complex128)
        c2 = np.zeros(s_rows, np.complex128)
        anchor = np.zeros(s_rows)
        tau0 = np.zeros(s_rows)
    slots = cfg.max_echoes
    out = clean_flat.KernelOutput(tau=np.zeros((s_rows, slots)),
                                  amp=np.zeros((s_rows, slots), np.complex128),
                                  count=np.zeros(s_rows, np.int64), sigma2=np.zeros(s_rows))
    clean_flat.clean(
        clean_flat.KernelData(taps=r, half=h, alive=np.asarray(alive, np.bool_),
                              search=np.asarray(search, np.bool_)),
        clean_flat.KernelLeakage(active=active, comp_delay=comp_delay, comp_gain=comp_gain,
                                 c1=c1, c2=c2, anchor=anchor, tau0=tau0),
        out, _clean_params(cfg, n, max_tap), joint_leakage=cfg.joint_leakage)
    if leak is not None:
        moved = np.flatnonzero(active & (anchor != leak.anchor))
        if moved.size:  # the kernel re-linearised these rows: their bases follow
            leak.move_anchor(moved, anchor[moved], lazy=True)
    counts = out.count.tolist()
    tau_rows, amp_rows = out.tau.tolist(), out.amp.tolist()  # one conversion each
    taus = [row[:c] for row, c in zip(tau_rows, counts, strict=True)]
    amps = [row[:c] for row, c in zip(amp_rows, counts, strict=True)]
    return taus, amps, out.sigma2


@lru_cache(maxsize=32)
def _clean_params(cfg: DetectorConfig, n: int, max_tap: int) -> CleanParams:
    """The compiled CLEAN's settings for ``cfg`` on N = ``n`` taps searched up to tap
    ``max_tap`` (built and validated once per configuration). The pick region is the search
    region with the OS-CFAR reference cells and the parabola neighbours around it."""
    from sectormap.dsp import clean_flat

    reach = cfg.os_guard + cfg.os_train + 2
    neg = cfg.negative_taps
    return clean_flat.CleanParams(
        n_taps=n, tail_lo=int(n * TAIL_START_FRACTION), tail_hi=int(n * TAIL_STOP_FRACTION),
        pick_start=(-neg - reach) % n, pick_length=min(n, max_tap + neg + 2 * reach),
        max_echoes=cfg.max_echoes, fit_window_taps=min(cfg.fit_window_taps, (n - 1) // 2),
        os_guard_cells=cfg.os_guard, os_train_cells=cfg.os_train, os_rank=cfg.os_rank,
        pick_passes=cfg.pick_passes, leak_alternations=cfg.leak_alternations,
        local_passes=cfg.local_passes, refine_passes=cfg.refine_passes,
        max_drift_samples=MAX_DRIFT_SAMPLES, reanchor_samples=REANCHOR_SAMPLES,
        global_alpha=cfg.global_alpha, os_alpha=cfg.os_alpha,
        pick_within_fraction=10.0 ** (-cfg.pick_within_db / 10.0),
        min_separation_cells=2.0 * cfg.min_separation_taps,
        leak_guard_taps=float(cfg.leak_guard_taps), sidelobe_margin=SIDELOBE_MARGIN,
        leak_coupling_taps=float(cfg.leak_coupling_taps),
        refine_radius_taps=float(cfg.refine_radius_taps),
        converged_fraction=CONVERGED_FRACTION, max_newton_step_samples=MAX_NEWTON_STEP,
        two_pi_beta=2.0 * math.pi * FLAT_RMS_BANDWIDTH)


@lru_cache(maxsize=8)
def _half_sample_shift(n: int) -> np.ndarray:
    """``e^{jπf}`` for f = fftfreq(n): the spectrum of a signal advanced by half a sample
    (the band-limited value at k + ½ lands on tap k), complex128 ``[n]``."""
    out = np.exp(1j * math.pi * np.fft.fftfreq(n))
    out.setflags(write=False)
    return out


class _Components:
    """The fitted echo components of a sweep in fixed slots, ``max_per_row`` per row
    (sector index): slot ``row·K + i`` holds the row's i-th component in the order they
    were added, so sorted slot indices are sorted by row. τ (samples), amplitude, their
    ramps ``e^{j2πfτ}`` and spectra ``[S·K, N]`` (complex64, what was subtracted from the
    residual); preallocated once per sweep (no re-concatenation as components are added)."""

    def __init__(self, s_rows: int, max_per_row: int, n: int) -> None:
        self.per_row = max_per_row
        cap = s_rows * max_per_row
        self.rows = np.repeat(np.arange(s_rows), max_per_row)
        self.tau = np.zeros(cap)
        self.amp = np.zeros(cap, complex)
        self.ramp = np.empty((cap, n), np.complex64)
        self.contrib = np.empty((cap, n), np.complex64)
        self.counts = np.zeros(s_rows, int)
        self.live = np.zeros(0, int)  # sorted slot indices in use

    @property
    def size(self) -> int:
        return int(self.live.size)

    def add(self, rows: np.ndarray, tau: np.ndarray, amp: np.ndarray, ramp: np.ndarray,
            contrib: np.ndarray) -> np.ndarray:
        """Insert components (``rows`` sorted); returns their slot indices (sorted)."""
        start = np.searchsorted(rows, rows, side="left")
        slots = rows * self.per_row + self.counts[rows] + (np.arange(rows.size) - start)
        self.tau[slots], self.amp[slots] = tau, amp
        self.ramp[slots], self.contrib[slots] = ramp, contrib
        self.counts += np.bincount(rows, minlength=self.counts.size)
        self.live = np.union1d(self.live, slots)
        return slots


def _neighbours(comps: _Components, idx: np.ndarray, radius: float, n: int) -> np.ndarray:
    """Slots of components, other than ``idx``, within ``radius`` samples of one of ``idx``
    in the same row; when ``idx`` is every component, the coupled ones."""
    live = comps.live
    if idx.size == 0 or live.size < 2:
        return np.zeros(0, int)
    same = comps.rows[idx][:, None] == comps.rows[live][None, :]
    d = np.abs(comps.tau[idx][:, None] - comps.tau[live][None, :]) % n
    close = same & (np.minimum(d, n - d) < radius) & (idx[:, None] != live[None, :])
    hit = live[close.any(axis=0)]
    if idx.size == live.size:
        return hit
    return np.setdiff1d(hit, idx)


def _refit(resid: np.ndarray, comps: _Components, idx: np.ndarray, pulse: np.ndarray,
           pulse_conj: np.ndarray, pulse_energy: float, pulse64: np.ndarray,
           cfg: DetectorConfig, conv: np.ndarray) -> np.ndarray:
    """Re-fit components ``idx`` (Jacobi among them) on the residual plus themselves;
    returns which of them moved by more than ``conv[row]`` (see :func:`_moved`)."""
    if idx.size == 0:
        return np.zeros(0, bool)
    rows = comps.rows[idx]
    c_old, t_old, a_old = comps.contrib[idx], comps.tau[idx], comps.amp[idx]
    x = resid[rows]
    x += c_old
    tau, amp, ramp = newton_fit(x, pulse_conj, pulse_energy, t_old, cfg.newton_iterations,
                                ramp0=comps.ramp[idx], single=True)
    contrib = _contrib(amp, ramp, pulse64)
    np.subtract(contrib, c_old, out=c_old)
    _scatter_sub(resid, rows, c_old)
    moved = _moved(a_old, amp, t_old, tau, conv[rows])
    comps.tau[idx], comps.amp[idx], comps.ramp[idx], comps.contrib[idx] = (tau, amp, ramp,
                                                                            contrib)
    return moved


def _moved(a_old: np.ndarray, a_new: np.ndarray, t_old: np.ndarray, t_new: np.ndarray,
           conv: np.ndarray) -> np.ndarray:
    """Did a re-fit change the component's pulse by more than ``conv`` (power per tap)?
    The change is ``|Δa|² + |a|²·(2πβ·Δτ)²`` with β of the flat spectrum (an upper bound
    for tapered ones): once it is a fraction of the noise, further passes gain nothing."""
    dt = (t_new - t_old) * (2.0 * math.pi * FLAT_RMS_BANDWIDTH)
    change = np.abs(a_new - a_old) ** 2 + np.abs(a_new) ** 2 * dt * dt
    return change > conv


def _contrib(amp: np.ndarray, ramp: np.ndarray, pulse64: np.ndarray | None) -> np.ndarray:
    """Spectra ``a·P·e^{−j2πfτ}`` ``[R, N]`` complex64 of fitted components (P = 1 if
    ``pulse64`` is None)."""
    out = np.conj(ramp)
    out *= amp.astype(np.complex64)[:, None]
    if pulse64 is not None:
        out *= pulse64
    return out


def _scatter_sub(resid: np.ndarray, rows: np.ndarray, values: np.ndarray) -> None:
    """``resid[rows[i]] -= values[i]`` for every i (``rows`` may repeat)."""
    for i, r in enumerate(rows.tolist()):  # in place, row by row (no gather and scatter)
        resid[r] -= values[i]


def _refit_picks(resid: np.ndarray, rows: np.ndarray, sub: np.ndarray, tau: np.ndarray,
                 amp: np.ndarray, ramp: np.ndarray, contrib: np.ndarray,
                 pulse_conj: np.ndarray | None, pulse_energy: float,
                 pulse64: np.ndarray | None, cfg: DetectorConfig, conv: np.ndarray
                 ) -> np.ndarray:
    """Re-fit the picks ``sub`` of this CLEAN iteration (indices into ``rows``, ``tau``…,
    Jacobi among them) on the residual plus themselves; the residual and the pick arrays
    are updated in place. Returns which of them moved by more than ``conv[row]``."""
    r = rows[sub]
    x = resid[r] + contrib[sub]
    t2, a2, ramp2 = newton_fit(x, pulse_conj, pulse_energy, tau[sub], cfg.newton_iterations,
                               ramp0=ramp[sub], single=True)
    c2 = _contrib(a2, ramp2, pulse64)
    _scatter_sub(resid, r, c2 - contrib[sub])
    moved = _moved(amp[sub], a2, tau[sub], t2, conv[r])
    tau[sub], amp[sub], ramp[sub], contrib[sub] = t2, a2, ramp2, c2
    return moved


def _alternate_with_leak(resid: np.ndarray, leak: LeakageModel, rows: np.ndarray,
                         tau: np.ndarray, amp: np.ndarray, ramp: np.ndarray,
                         contrib: np.ndarray, pulse_conj: np.ndarray, pulse_energy: float,
                         pulse64: np.ndarray, cfg: DetectorConfig, conv: np.ndarray
                         ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Gauss–Seidel between the leakage and the components just fitted within
    ``leak_coupling_taps`` of it (``rows``/``tau``… of this CLEAN iteration, sorted by
    row; ``resid`` has them subtracted). Returns the updated components."""
    n = resid.shape[-1]
    if not leak.active[rows].any():
        return tau, amp, ramp, contrib
    d = np.abs(tau - leak.tau[rows]) % n
    near = np.flatnonzero(np.minimum(d, n - d) < cfg.leak_coupling_taps)
    if near.size == 0:
        return tau, amp, ramp, contrib
    r_near = rows[near]
    lrows = np.unique(r_near[leak.active[r_near]])  # active leakage rows with one near it
    for _ in range(cfg.leak_alternations):
        leak.fit_subtract(resid, lrows, weighted=False)
        if near.size == 0:
            break
        # the arrays are this iteration's own (fresh from newton_fit): updated in place
        if not _refit_picks(resid, rows, near, tau, amp, ramp, contrib, pulse_conj,
                            pulse_energy, pulse64, cfg, conv).any():
            break
    if near.size:
        leak.fit_subtract(resid, lrows, weighted=False)
    return tau, amp, ramp, contrib


def _joint_with_leak(resid: np.ndarray, leak: LeakageModel, comps: _Components,
                     rows: np.ndarray, pulse64: np.ndarray | None, cfg: DetectorConfig,
                     iterations: int = JOINT_ITERATIONS) -> None:
    """Joint least-squares fit of the leakage of each of ``rows`` and its components within
    ``leak_guard_taps`` of it, over the whole spectrum (the spectral form of
    :func:`sectormap.dsp.clean_flat._joint_near`): the leakage re-anchored at its
    calibrated delay ``tau0`` (its delay shift trades against a near echo's delay and is not
    identifiable from the row), its gain and the components' amplitudes solved together
    for given delays, the components' delays by Gauss–Newton steps with the amplitudes
    projected out (variable projection, Kaufman's Jacobian). Alternating single fits
    converges as ρ² per pass (ρ ≈ 0.9 at 0.3 taps); this converges in a few steps."""
    n = resid.shape[-1]
    live = comps.live
    if live.size == 0:
        return
    f = np.fft.fftfreq(n)
    two_pi_f = TWO_PI * f
    pulse = np.ones(n) if pulse64 is None else pulse64.astype(np.complex128)
    # the flat pulse and a template of pulses: the compiled detector's step, term by term
    flat = pulse64 is None and leak.comp_delay is not None
    window = min(cfg.fit_window_taps, (n - 1) // 2)
    for r in rows.tolist():
        if not leak.active[r] or leak.c1[r] == 0:
            continue
        mine = live[comps.rows[live] == r]
        d = np.abs(comps.tau[mine] - leak.tau[r]) % n
        idx = mine[np.minimum(d, n - d) < cfg.leak_guard_taps]
        if idx.size == 0:
            continue
        if flat:
            rt = sfft.ifft(resid[r].astype(np.complex128), workers=FFT_WORKERS)
            kept = _joint_row_flat(resid, rt, leak, comps, r, idx, window, two_pi_f,
                                   iterations)
        else:
            kept = _joint_row(resid, leak, comps, r, idx, pulse, pulse64, two_pi_f,
                              iterations)
        if not kept and idx.size > 1:
            # two of them not resolvable: the strongest alone, the others held as they are
            strongest = idx[np.argmax(np.abs(comps.amp[idx]))]
            if flat:
                _joint_row_flat(resid, rt, leak, comps, r, np.array([strongest]), window,
                                two_pi_f, iterations)
            else:
                _joint_row(resid, leak, comps, r, np.array([strongest]), pulse, pulse64,
                           two_pi_f, iterations)


def _joint_row(resid: np.ndarray, leak: LeakageModel, comps: _Components, r: int,
               idx: np.ndarray, pulse: np.ndarray, pulse64: np.ndarray | None,
               two_pi_f: np.ndarray, iterations: int = JOINT_ITERATIONS) -> bool:
    """The joint fit of row ``r``'s leakage and its components ``idx`` (see
    :func:`_joint_with_leak`); whether it was kept."""
    n = resid.shape[-1]
    one = np.array([r])
    y = resid[r].astype(np.complex128)
    y += leak.spectra(one)[0]
    y += comps.contrib[idx].astype(np.complex128).sum(axis=0)
    # the leakage at its calibrated delay (the model is moved there if the fit is kept)
    b1 = leak.shape[r] * np.conj(phase_ramp(leak.tau0[one], n))[0]
    t = comps.tau[idx].copy()
    done = False
    t_fit, x_fit, cols_fit = None, None, None
    best = math.inf
    try:
        for it in range(iterations + 1):
            cols = np.vstack([b1, pulse[None, :]
                              * np.exp(-1j * two_pi_f[None, :] * t[:, None])])
            g = np.einsum("cn,dn->cd", cols.conj(), cols)
            x = np.linalg.solve(g, np.einsum("cn,n->c", cols.conj(), y))
            e = y - np.einsum("c,cn->n", x, cols)
            # the iterate of least misfit is kept (a Gauss–Newton step on two
            # components under a tap apart can overshoot)
            cost = float(np.vdot(e, e).real)
            if cost < best:
                best, t_fit, x_fit, cols_fit = cost, t.copy(), x, cols
            if it == iterations or done:
                break
            jac = x[1:, None] * (-1j * two_pi_f[None, :]) * cols[1:]
            w = np.linalg.solve(g, np.einsum("cn,jn->cj", cols.conj(), jac))
            jac -= np.einsum("cj,cn->jn", w, cols)
            h = np.einsum("jn,ln->jl", jac.conj(), jac).real
            step = np.linalg.solve(h, np.einsum("jn,n->j", jac.conj(), e).real)
            step = np.clip(step, -MAX_NEWTON_STEP, MAX_NEWTON_STEP)
            t = t + step
            done = bool(np.max(np.abs(step)) < JOINT_STEP_TOL)
    except np.linalg.LinAlgError:
        pass
    if t_fit is None:
        # two components merged: the model as it was, the leakage at its new anchor
        t_fit = comps.tau[idx].copy()
        x_fit = np.concatenate(([leak.c1[r]], comps.amp[idx]))
        cols_fit = np.vstack([b1, pulse[None, :]
                              * np.exp(-1j * two_pi_f[None, :] * t_fit[:, None])])
    if not _joint_kept(t_fit, comps.tau[idx], float(leak.tau0[r]), n,
                       _others(comps, r, idx)):
        return False  # the model as it was
    leak.move_anchor(one, leak.tau0[one])
    resid[r] = (y - np.einsum("c,cn->n", x_fit, cols_fit)).astype(resid.dtype)
    leak.c1[r], leak.c2[r] = x_fit[0], 0.0
    ramp = np.exp(1j * two_pi_f[None, :] * t_fit[:, None]).astype(np.complex64)
    comps.tau[idx], comps.amp[idx], comps.ramp[idx] = t_fit, x_fit[1:], ramp
    comps.contrib[idx] = _contrib(x_fit[1:], ramp, pulse64)
    return True


def _others(comps: _Components, r: int, idx: np.ndarray) -> np.ndarray:
    """Delays of row ``r``'s live components other than ``idx``."""
    live = comps.live
    mine = live[comps.rows[live] == r]
    return comps.tau[np.setdiff1d(mine, idx)]


def _window_products(rt: np.ndarray, t: float, window: int) -> tuple[complex, complex]:
    """⟨P_t, r⟩ and ⟨∂_t P_t, r⟩ of the delay-domain residual ``rt`` ``[N]`` summed over the
    taps within ``window`` of t's nearest tap (the sums of
    :func:`sectormap.dsp.clean_flat._window_sums`)."""
    n = rt.size
    k = math.floor(t + 0.5) + np.arange(-window, window + 1)
    d0, d1, _ = dirichlet(k - t, n)
    x = rt[k % n]
    return complex(np.sum(np.conj(d0) * x)), complex(-np.sum(np.conj(d1) * x))


def _joint_row_flat(resid: np.ndarray, rt: np.ndarray, leak: LeakageModel,
                    comps: _Components, r: int, idx: np.ndarray, window: int,
                    two_pi_f: np.ndarray, iterations: int = JOINT_ITERATIONS) -> bool:
    """:func:`_joint_row` for the flat pulse and a leakage template of pulses: the steps of
    :func:`sectormap.dsp.clean_flat._joint_near`, term by term — products of two model
    columns in closed form (:func:`~sectormap.dsp.fit.dirichlet`, equal to their products
    over the bins), products with the residual (``rt``: the row's residual in the delay
    domain) over ±``window`` taps of each pulse (:func:`_window_products`). Whether the fit
    was kept (the model updated as :func:`_joint_row` does)."""
    n = resid.shape[-1]
    dl = leak.comp_delay[r]
    gl = leak.comp_gain[r]
    live = gl != 0
    dl, gl = dl[live], gl[live]
    a_old, o1, o2 = float(leak.anchor[r]), complex(leak.c1[r]), complex(leak.c2[r])
    lt0 = float(leak.tau0[r])
    t_old = comps.tau[idx].astype(np.float64)
    x_old = comps.amp[idx].astype(np.complex128)
    kk = idx.size
    m = kk + 1

    def leak_dot(x: float, a: float, c1: complex, c2: complex) -> tuple[complex, complex]:
        d0, d1, d2 = dirichlet(x - a - dl, n)
        return (complex(np.sum(gl * (c1 * d0 - c2 * d1))),
                complex(np.sum(gl * (c1 * d1 - c2 * d2))))

    g00 = 0j
    hy0 = 0j
    for di, gi in zip(dl.tolist(), gl.tolist(), strict=True):
        t_i = lt0 + di
        g00 += np.conj(gi) * leak_dot(t_i, lt0, 1.0, 0.0)[0]
        zr, _ = _window_products(rt, t_i, window)
        hy0 += np.conj(gi) * (leak_dot(t_i, a_old, o1, o2)[0] + zr)
        hy0 += np.conj(gi) * np.sum(dirichlet(t_i - t_old, n)[0] * x_old)
    t = t_old.copy()
    t_best, x_best, best = t_old.copy(), None, math.inf
    done = False
    try:
        for it in range(iterations + 1):
            g = np.empty((m, m), np.complex128)
            hy = np.empty(m, np.complex128)
            qy = np.empty(kk, np.complex128)
            aq = np.empty((m, kk), np.complex128)
            g[0, 0], hy[0] = g00, hy0
            for j in range(kk):
                zp, zq = leak_dot(t[j], lt0, 1.0, 0.0)
                g[0, j + 1], g[j + 1, 0], aq[0, j] = np.conj(zp), zp, np.conj(zq)
                z0, z1 = _window_products(rt, t[j], window)
                lp, lq = leak_dot(t[j], a_old, o1, o2)
                e0, e1, _ = dirichlet(t[j] - t_old, n)
                hy[j + 1] = z0 + lp + np.sum(e0 * x_old)
                qy[j] = z1 + lq + np.sum(e1 * x_old)
            p0, p1, p2 = dirichlet(t[:, None] - t[None, :], n)
            g[1:, 1:] = p0
            aq[1:, :] = -p1
            x = np.linalg.solve(g, hy)
            cost = -float(np.sum(np.conj(hy) * x).real)  # |e|² − |y|²
            if cost < best:
                best, t_best, x_best = cost, t.copy(), x.copy()
            if it == iterations or done:
                break
            w = np.linalg.solve(g, aq)
            e = qy - np.sum(np.conj(aq) * x[:, None], axis=0)
            q = (np.conj(x[1:]) * e).real
            hh = (np.conj(x[1:])[:, None] * x[None, 1:]
                  * (-p2 - np.einsum("uj,ul->jl", np.conj(aq), w))).real
            step = np.clip(np.linalg.solve(hh, q), -MAX_NEWTON_STEP, MAX_NEWTON_STEP)
            t = t + step
            done = bool(np.max(np.abs(step)) < JOINT_STEP_TOL)
    except np.linalg.LinAlgError:
        pass
    if x_best is None:
        # two components merged: the model as it was, the leakage at its new anchor
        t_best = t_old.copy()
        x_best = np.concatenate(([o1], x_old))
    if not _joint_kept(t_best, t_old, lt0, n, _others(comps, r, idx)):
        return False  # the model as it was
    one = np.array([r])
    y = resid[r].astype(np.complex128)
    y += leak.spectra(one)[0]
    y += comps.contrib[idx].astype(np.complex128).sum(axis=0)
    b1 = leak.shape[r] * np.conj(phase_ramp(leak.tau0[one], n))[0]
    cols = np.exp(-1j * two_pi_f[None, :] * t_best[:, None])
    leak.move_anchor(one, leak.tau0[one])
    resid[r] = (y - x_best[0] * b1 - np.einsum("j,jn->n", x_best[1:], cols)).astype(resid.dtype)
    leak.c1[r], leak.c2[r] = x_best[0], 0.0
    ramp = np.exp(1j * two_pi_f[None, :] * t_best[:, None]).astype(np.complex64)
    comps.tau[idx], comps.amp[idx], comps.ramp[idx] = t_best, x_best[1:], ramp
    comps.contrib[idx] = _contrib(x_best[1:], ramp, None)
    return True


def _joint_kept(t: np.ndarray, t_start: np.ndarray, leak_tau: float, n: int,
                others: np.ndarray) -> bool:
    """Whether a joint fit's delays ``t`` (from ``t_start``, leakage at ``leak_tau``) stay
    resolvable, also from the row's other components ``others`` (delays; the same test as
    :func:`sectormap.dsp.clean_flat._joint_kept`)."""
    def dist(a: float, b: float) -> float:
        d = abs(a - b) % n
        return min(d, n - d)
    tl, ts = t.tolist(), t_start.tolist()
    for j, tj in enumerate(tl):
        if dist(tj, leak_tau) < JOINT_MIN_LEAK_OFFSET_TAPS or abs(tj - ts[j]) > JOINT_MAX_MOVE_TAPS:
            return False
        if any(dist(tj, tl[i]) < JOINT_MIN_SEPARATION_TAPS for i in range(j)):
            return False
        if any(dist(tj, o) < JOINT_MIN_SEPARATION_TAPS <= dist(ts[j], o)
               for o in others.tolist()):
            return False  # moved onto another component
    return True


@dataclass(frozen=True)
class _PulseInfo:
    """What the detector derives from a pulse spectrum, computed once per distinct pulse:
    main-lobe half-width (taps), ``conj(P)`` and ``P`` in complex64 (None for the flat
    pulse), energy ``Σ_f |P|²`` and RMS bandwidth (cycles per sample)."""

    width: float
    conj: np.ndarray | None
    single: np.ndarray | None
    energy: float
    beta: float


_PULSE_CACHE: dict[bytes, _PulseInfo] = {}
PULSE_CACHE_SIZE = 8  # distinct pulses kept (one per sequence, taper and system response)


def _pulse_info(pulse: np.ndarray) -> _PulseInfo:
    key = pulse.tobytes()
    info = _PULSE_CACHE.get(key)
    if info is None:
        # flat: every bin 1 to rounding (a ZC period's |X|²/N is 1 ± 1e-15): no multiplies
        flat = bool(np.all(np.abs(pulse - 1.0) <= FLAT_PULSE_TOLERANCE))
        conj = None if flat else np.conj(pulse)
        single = None if flat else pulse.astype(np.complex64)
        for a in (conj, single):
            if a is not None:
                a.setflags(write=False)
        info = _PulseInfo(_mainlobe_taps(pulse), conj, single,
                          float(np.sum(np.abs(pulse) ** 2)), rms_bandwidth(pulse))
        if len(_PULSE_CACHE) >= PULSE_CACHE_SIZE:
            _PULSE_CACHE.pop(next(iter(_PULSE_CACHE)))
        _PULSE_CACHE[key] = info
    return info


def _mainlobe_taps(pulse: np.ndarray) -> float:
    """Half-width of the pulse's main lobe in taps (first minimum of |p| on a 1/8-tap grid;
    1.0 for a flat spectrum, 2.0 for Hann)."""
    n = pulse.size
    up = 8
    spec = np.zeros(n * up, complex)
    half = n // 2
    spec[:half] = pulse[:half]
    spec[-(n - half):] = pulse[half:]
    p = np.abs(np.fft.ifft(spec))[: 8 * up]
    k = int(np.argmax(np.diff(p) > 0)) if np.any(np.diff(p) > 0) else p.size
    return max(1.0, k / up)


def _tail_floor(pw: np.ndarray) -> np.ndarray:
    """Noise power per tap ``[S]`` from the integer-tap cells of a half-sample power grid
    ``[S, 2N]`` (same tail and median estimator as ``noise_power_from_tail``)."""
    n = pw.shape[-1] // 2
    lo, hi = int(n * TAIL_START_FRACTION), int(n * TAIL_STOP_FRACTION)
    tail = pw[:, 2 * lo:2 * hi:2].astype(np.float64)
    m = tail.shape[-1]
    half = np.partition(tail, [(m - 1) // 2, m // 2], axis=-1)  # the median, as np.median
    return 0.5 * (half[:, (m - 1) // 2] + half[:, m // 2]) / math.log(2.0)


def _power_2x(resid: np.ndarray) -> np.ndarray:
    """|r|² of the residual on a half-sample grid, float32 ``[S, 2N]`` (straddle loss
    ≤ 0.9 dB instead of 3.9 dB at integer taps only): cell m is delay m/2. One 2N-point
    inverse FFT of the spectrum zero-padded between its positive and negative frequencies
    (bins of fftfreq(N) keep their frequency, so cell 2k is tap k and 2k+1 is the residual
    interpolated at k + ½), in grid order. Single precision: it only ranks."""
    s_rows, n = resid.shape
    npos = (n + 1) // 2  # bins 0 … npos−1 have f ≥ 0 (fftfreq), the rest f < 0
    pad = np.zeros((s_rows, 2 * n), np.complex64)
    pad[:, :npos] = resid[:, :npos]
    pad[:, n + npos:] = resid[:, npos:]
    r = sfft.ifft(pad, axis=-1, workers=FFT_WORKERS, overwrite_x=True)
    v = r.view(np.float32)
    out = v[:, 0::2] * v[:, 0::2]
    out += v[:, 1::2] * v[:, 1::2]
    out *= 4.0  # the 2N-point transform's 1/(2N) against the CIR's 1/N, squared
    return out


def _pick(pw: np.ndarray, search: np.ndarray, thr_global: np.ndarray, alive: np.ndarray,
          counts: np.ndarray, cfg: DetectorConfig, guard: np.ndarray | None = None
          ) -> list[list[float]]:
    """Candidates of one CLEAN iteration on the half-sample grid ``pw`` ``[S, 2N]``: per
    row, starting delays in samples, strongest first. ``guard`` ``[S]``: within
    ``leak_guard_taps`` of this delay (NaN: none) take no peak but the row's strongest."""
    n2 = pw.shape[-1]
    left = np.roll(pw, 1, axis=-1)
    right = np.roll(pw, -1, axis=-1)
    ok = (pw >= left) & (pw > right) & search[None, :] & (pw > thr_global[:, None]) \
        & alive[:, None]
    # the guard delay of every row (None: no guard), tested only on the candidates
    guard_tau = ([None if math.isnan(g) else g for g in guard.tolist()] if guard is not None
                 else [None] * pw.shape[0])
    half_n = n2 / 2
    guard_taps = cfg.leak_guard_taps
    within = 10.0 ** (-cfg.pick_within_db / 10.0)
    sep2 = 2.0 * cfg.min_separation_taps
    sel_rows: list[int] = []
    sel_cells: list[int] = []
    room_all = cfg.max_echoes - counts
    act = np.flatnonzero(ok.any(axis=-1) & (room_all > 0))
    # the candidates of every active row at once, sorted by row, then strongest first
    ok_act, pw_act = ok[act], pw[act]
    # only peaks within pick_within_db of the row's strongest can be taken: drop the rest
    # before sorting (the greedy pass below stops at the first one under that floor)
    floor_all = np.where(ok_act, pw_act, 0.0).max(axis=-1).astype(np.float64) * within
    flat_idx = np.flatnonzero(ok_act & (pw_act >= floor_all[:, None]))
    rr, cc = flat_idx // n2, flat_idx % n2  # (row-major: same order as np.nonzero)
    pv = pw_act[rr, cc].astype(np.float64)
    order = np.lexsort((-pv, rr))
    bounds = np.searchsorted(rr, np.arange(act.size + 1)).tolist()
    cells_all = cc[order].tolist()
    powers_all = pv[order].tolist()
    for i, (s, room) in enumerate(zip(act.tolist(), room_all[act].tolist(), strict=True)):
        lo = bounds[i]
        hi = min(bounds[i + 1], lo + 4 * room)  # the row's 4·room strongest
        cells = cells_all[lo:hi]
        powers = powers_all[lo:hi]
        g_tau = guard_tau[s]
        floor = powers[0] * within
        chosen: list[int] = []
        chosen_p: list[float] = []
        for kk, pk in zip(cells, powers, strict=True):
            if pk < floor or len(chosen) >= room:
                break
            if chosen and g_tau is not None:
                dg = abs(kk * 0.5 - g_tau) % half_n
                if min(dg, half_n - dg) < guard_taps:
                    continue  # near the leakage only the row's strongest peak, this iteration
            ok_pick = True
            envelope = 0.0
            for c, pc in zip(chosen, chosen_p, strict=True):
                d = abs(kk - c)
                d = min(d, n2 - d)
                if d < sep2:
                    ok_pick = False
                    break
                envelope += pc / (math.pi * 0.5 * d) ** 2
            # not a sidelobe of a stronger pick: above the flat-spectrum sidelobe envelope
            # 1/(π·d)² of every pick made so far, with margin
            if ok_pick and pk > SIDELOBE_MARGIN * envelope:
                chosen.append(kk)
                chosen_p.append(pk)
        sel_rows += [s] * len(chosen)
        sel_cells += chosen
    out: list[list[float]] = [[] for _ in range(pw.shape[0])]
    if not sel_rows:
        return out
    rows = np.array(sel_rows)
    cells = np.array(sel_cells)
    # OS-CFAR on the residual around every pick (same-parity cells = integer-tap spacing)
    g, t = cfg.os_guard, cfg.os_train
    offs = 2 * np.concatenate([np.arange(-g - t, -g), np.arange(g + 1, g + 1 + t)])
    ref = pw[rows[:, None], (cells[:, None] + offs[None, :]) % n2].astype(np.float64)
    kth = np.partition(ref, cfg.os_rank - 1, axis=-1)[:, cfg.os_rank - 1]
    centre = pw[rows, cells].astype(np.float64)
    passed = centre > cfg.os_alpha * kth
    pm = pw[rows, cells - 1].astype(np.float64)
    pp = pw[rows, (cells + 1) % n2].astype(np.float64)
    offs_v = _parabolic_v(pm, centre, pp)
    for r, c, o, keep in zip(rows.tolist(), cells.tolist(), offs_v.tolist(), passed.tolist(),
                             strict=True):
        if keep:
            out[r].append(0.5 * (c + o))
    return out


def _parabolic_v(pm: np.ndarray, p0: np.ndarray, pp: np.ndarray) -> np.ndarray:
    """Vertex offsets (cells, |·| ≤ 0.5) of parabolas through three amplitude samples."""
    am, a0, ap = np.sqrt(pm), np.sqrt(p0), np.sqrt(pp)
    den = am - 2.0 * a0 + ap
    safe = np.where(den < 0, den, -1.0)
    return np.where(den < 0, np.clip(0.5 * (am - ap) / safe, -0.5, 0.5), 0.0)


_F_CLIPPED = int(EchoFlags.CLIPPED)
_F_BAD = int(EchoFlags.BAD_CAPTURE)
_F_ZERO = int(EchoFlags.ZERO_DELAY_MAX)
_F_LOW = int(EchoFlags.LOW_SNR)
_F_STRONG = int(EchoFlags.STRONGEST)
_F_FIRST = int(EchoFlags.FIRST_PATH)
_F_UNRES = int(EchoFlags.UNRESOLVED)
_F_OVERLAP = int(EchoFlags.LEAKAGE_OVERLAP)
_C_CLIPPED = int(CaptureFlags.CLIPPED)
_C_BAD = int(BAD_CAPTURE_FLAGS | CaptureFlags.SECTOR_UNVERIFIED)


def _overlap_sigma(leak: LeakageModel, row: int, leak_tau: float, pulse: np.ndarray,
                   taus: list[float], amps: list[complex], sigma2: float, flat: bool
                   ) -> np.ndarray:
    """Delay σ (samples) of components fitted jointly with row ``row``'s leakage: the
    Cramér–Rao bound of the joint model (the leakage template at its delay ``leak_tau``
    with a free complex gain, the components' complex amplitudes and delays;
    :func:`~sectormap.dsp.fit.joint_crb`). An echo 0.2–0.5 taps from the leakage is
    2–7× less certain than alone: its amplitude and delay trade against the leakage gain."""
    n = pulse.size
    if flat and leak.comp_delay is not None:
        # the flat pulse and a template of pulses: the same bound in closed form
        gain = leak.comp_gain[row]
        live = gain != 0
        args = (leak_tau + leak.comp_delay[row][live], gain[live],
                np.array(taus, np.float64), np.array(amps, np.complex128), sigma2, n)
        if _compiled_available():
            from sectormap.dsp.clean_flat import joint_crb_flat_nb
            return joint_crb_flat_nb(*args)[:-1]
        return joint_crb_flat(*args)[0]
    lead = leak.shape[row] * np.conj(phase_ramp(np.array([leak_tau]), n))[0]
    sig, _ = joint_crb(lead, pulse, np.array(taus), np.array(amps, np.complex128), sigma2)
    return sig


@lru_cache(maxsize=256)
def _echo_flags(value: int) -> EchoFlags:
    """``EchoFlags(value)``, cached (a flag value is built once, not once per echo)."""
    return EchoFlags(value)


def _sector_echoes(cir: CIR, comp_tau: list[list[float]], comp_amp: list[list[complex]],
                   sigma2: np.ndarray, e_p: float, beta: float, cfg: DetectorConfig,
                   leak: LeakageModel | None = None, pulse: np.ndarray | None = None,
                   width: float = 1.0) -> list[SectorEchoes]:
    """The echo list of every row: components (delays in samples, amplitudes) per row,
    noise power per tap ``sigma2`` ``[S]``, pulse energy ``e_p`` and RMS bandwidth ``beta``
    (cycles per sample). RTT = τ / f_s (circular: τ > N/2 is negative), SNR = |a|²·E_p/σ²,
    σ the Cramér–Rao bound; flags as documented in :class:`EchoFlags`. With the re-fitted
    leakage ``leak`` and the pulse spectrum ``pulse``, the components within
    ``leak_guard_taps`` of a row's leakage (fitted jointly with it) take the joint bound
    (:func:`_overlap_sigma`), and those within ``width`` taps (the pulse's main lobe) are
    flagged ``LEAKAGE_OVERLAP``."""
    fs = cir.sample_rate_hz
    taps = cir.taps
    n = taps.shape[-1]
    leak_tau = leak.tau if leak is not None and pulse is not None else None  # once: [S]
    flat = pulse is not None and bool(np.all(np.abs(pulse - 1.0) <= FLAT_PULSE_TOLERANCE))
    p_tap = taps.real ** 2 + taps.imag ** 2
    k_max = np.argmax(p_tap, axis=-1).tolist()
    last_wins = (p_tap[:, -1] > p_tap[:, 0]).tolist()
    low_snr = 10.0 ** (cfg.low_snr_db / 10.0)
    out = []
    for s, (taus, amps) in enumerate(zip(comp_tau, comp_amp, strict=True)):
        cap_flags = int(cir.flags[s]) if s < len(cir.flags) else 0
        base = ((_F_CLIPPED if cap_flags & _C_CLIPPED else 0)
                | (_F_BAD if cap_flags & _C_BAD else 0))
        zero_delay = k_max[s] == 0 or (k_max[s] == n - 1 and last_wins[s])
        sector_flags = base | (_F_ZERO if zero_delay else 0)
        sig2 = float(sigma2[s])
        tau = [t - n if t > n / 2 else t for t in taus]
        power = [a.real * a.real + a.imag * a.imag for a in amps]
        snr = [p * e_p / sig2 if sig2 > 0 else math.inf for p in power]
        flags = [base | (_F_LOW if x < low_snr else 0) for x in snr]
        m = len(tau)
        if m:
            strongest = max(range(m), key=power.__getitem__)
            flags[strongest] |= _F_STRONG
            if zero_delay or abs(tau[strongest]) < 0.5:
                flags[strongest] |= _F_ZERO
            for i in range(m):
                ti, pi = tau[i], power[i]
                for j in range(m):
                    if power[j] > pi and abs(ti - tau[j]) < 1.0:
                        flags[i] |= _F_UNRES
                        break
        order = sorted(range(m), key=tau.__getitem__)
        sig = [crb_delay(x, beta) / fs for x in snr]  # the Cramér–Rao σ, seconds
        if m and leak_tau is not None and leak.active[s] and sig2 > 0:
            lt = float(leak_tau[s])
            dist = [abs((t - lt + n / 2) % n - n / 2) for t in taus]
            near = [i for i in range(m) if dist[i] < cfg.leak_guard_taps]
            if near:
                joint = _overlap_sigma(leak, s, lt, pulse, [taus[i] for i in near],
                                       [amps[i] for i in near], sig2, flat)
                # where the joint information is singular (the echo cannot be told from
                # the leakage) the delay is known only to lie within the guard: a uniform
                # spread over ±leak_guard_taps, σ = 2·guard/√12 samples
                cap = 2.0 * cfg.leak_guard_taps / math.sqrt(12.0)
                for i, sj in zip(near, joint, strict=True):
                    sj = float(sj)
                    sig[i] = max(sig[i], (sj if math.isfinite(sj) and sj < cap else cap) / fs)
                    if dist[i] < width:
                        flags[i] |= _F_OVERLAP
        for i in order:
            if not flags[i] & _F_LOW and tau[i] >= -0.5:
                flags[i] |= _F_FIRST
                break
        sector = cir.sectors[s]
        echoes = tuple(
            Echo(sector=sector, rtt_s=tau[i] / fs,
                 sigma_s=sig[i],
                 snr_db=10.0 * math.log10(snr[i]) if snr[i] > 0 else -math.inf,
                 amplitude=complex(amps[i]), flags=_echo_flags(flags[i]))
            for i in order)
        if not echoes or all(f & _F_LOW for f in flags):
            sector_flags |= _F_LOW
        out.append(SectorEchoes(node_id=cir.node_id, sweep_id=cir.sweep_id, sector=sector,
                                echoes=echoes,
                                noise_floor_db=10.0 * math.log10(sig2) if sig2 > 0
                                else -math.inf,
                                flags=_echo_flags(sector_flags)))
    return out
