"""Compiled CLEAN of one sweep on delay-domain residuals, for the flat pulse.

The detector's schedule (:mod:`~sectormap.dsp.detect`) needs hundreds of sub-sample fits a
sweep; in numpy each fit is a dozen passes over 1024-bin spectra. Here the same schedule
runs per sector in compiled loops (numba) on the residual in the delay domain:

* the pulse of a flat band (every FFT bin 1: a periodic Zadoff–Chu period, a Golay pair) is
  the periodic Dirichlet kernel ``D(d) = e^{−jπd/N}·sin(πd)/(N·sin(πd/N))`` (N even;
  without the phase for N odd), evaluated exactly in closed form (angle addition on
  tabulated sin/cos of πm/N: no transcendental per tap; the inner loops vectorise);
* a component's fit is the Newton step of the matched filter on the residual plus the
  component itself: the residual part is summed over ±``window`` taps, the component's own
  part is its exact autocorrelation (D itself), so nothing of the fitted pulse is
  truncated;
* the residual is kept exact (data minus model, float64) only on each row's *fit region*:
  the taps the fit windows of its echoes and of its leakage read, grown as echoes are
  found. Picks, the noise floor of the CIR tail and any new part of the fit region are
  rebuilt from the data when they are needed (the data minus every component in closed
  form), so a fit changes ~80 taps instead of the row;
* the leakage is the calibration's template as components (delays, gains) in the same
  closed form, linearised about an anchor (``c1·b1 + c2·b2``, as
  :class:`~sectormap.dsp.leakage.LeakageModel`) and re-anchored in place when its shift
  grows past the re-linearisation threshold.

Layout: data and residual as float64 (re, im) planes ``[S, 2, N]`` at the taps (``r``)
and at the half-sample delays k + ½ (``h``); delays in samples. The first call of an
installation compiles for 20–30 s; numba caches the machine code next to this file.
"""

from __future__ import annotations

import math
from dataclasses import Field, dataclass, fields
from typing import NamedTuple

import numpy as np
from numba import njit, uint64

from sectormap.dsp import leakage as _leakage
from sectormap.firmware_iface.base import ConfigError

# LLVM fast-math flags of the inner loops: no NaN/Inf, signed zeros ignored, reciprocals,
# contraction to FMA, approximate library functions. Not "reassoc": reassociation lets
# the vectoriser reorder sums differently in a fresh compilation and a cached build, and
# replay must get the same bits from both (tests/test_replay_tolerance.py).
FASTMATH = {"nnan", "ninf", "nsz", "arcp", "contract", "afn"}
PI = math.pi
FIT_MARGIN_TAPS = 4  # the fit region reaches this far beyond every fit window
SERIES_BELOW = 1e-3  # |d| under this (samples): the kernel from its Taylor series


# integer and boolean arguments as numpy scalars: a Python literal argument makes numba
# compile the callee once more for that literal value (Literal[int](0) is its own type)
_ZERO = np.int64(0)
_ONE = np.int64(1)
_NO_DS = np.int64(-1)
_YES = np.bool_(True)
_NO = np.bool_(False)


# --- the kernel's arguments, by name -----------------------------------------------------
# The kernel takes four records instead of ~40 positional scalars and arrays, so that no two
# values of the same type can be exchanged by position: a frozen, keyword-only, validated
# :class:`CleanParams` (every scalar named, typed and checked against its physical range),
# converted by name into the :class:`KernelParams` the kernel reads (``p.max_drift_samples``;
# plain int and float: one numba type whatever the caller passed), and the arrays in the
# NamedTuples :class:`KernelData`, :class:`KernelLeakage`, :class:`KernelOutput`, built by
# name. :func:`clean` checks the arrays against the parameters and runs the kernel.

MAX_PASSES = 100  # a schedule's pass counts: more than this is a mistake, not a setting
MAX_SLOTS = 256  # echoes per row at most
MAX_DRIFT_BOUND_SAMPLES = 0.05  # 500 ps at 100 Msps: 10× the design bound of a board path
MAX_ALPHA = 745.2  # −ln of the smallest positive double: Pfa ≥ 5e−324
MAX_SIDELOBE_MARGIN = 1e4  # 40 dB
ALPHA_REL_TOL = 1e-9  # os_alpha against the OS-CFAR scale of global_alpha's Pfa


@dataclass(frozen=True, kw_only=True)
class CleanParams:
    """The settings of one compiled CLEAN (:func:`clean`), every one named, typed and
    checked against its physical range on construction (:class:`ConfigError` naming the
    field and the value). Keyword-only: no value can land in another's place by position.

    Integers (``int`` or a numpy integer; not bool):

    * ``n_taps``: CIR length N (taps), ≥ 16;
    * ``tail_lo``, ``tail_hi``: the noise-floor taps ``[tail_lo, tail_hi)``,
      0 ≤ lo < hi ≤ N;
    * ``pick_start``, ``pick_length``: the pick region (taps, circular: the search region
      with the OS-CFAR reach around it), 0 ≤ start < N, 1 ≤ length ≤ N;
    * ``max_echoes``: component slots per row, 1 … :data:`MAX_SLOTS`;
    * ``fit_window_taps``: residual taps each side of a delay a fit sums, 4 … (N − 1)//2;
    * ``os_guard_cells``, ``os_train_cells``, ``os_rank``: OS-CFAR guard and training cells
      each side and the rank (1-based) of the order statistic, guard ≥ 0, training ≥ 1,
      guard + training < N/2, 1 ≤ rank ≤ 2·training;
    * ``pick_passes``, ``leak_alternations``, ``local_passes``, ``refine_passes``: pass
      counts of the schedule, 0 … :data:`MAX_PASSES`.

    Floats (``float`` or a numpy float, finite):

    * ``max_drift_samples``: bound on the leakage's delay change from its calibration
      (samples), (0, :data:`MAX_DRIFT_BOUND_SAMPLES`]: a board coupling path drifts by
      picoseconds;
    * ``reanchor_samples``: re-linearise the leakage once its shift passes this (samples),
      (0, ``max_drift_samples``): at or above the drift bound it could never trigger;
    * ``global_alpha``: the global threshold over σ², −ln Pfa, (0, :data:`MAX_ALPHA`];
    * ``os_alpha``: the OS-CFAR threshold over the order statistic: the scale
      :func:`~sectormap.dsp.detect.os_cfar_alpha` gives for the same Pfa, training cells
      and rank (to :data:`ALPHA_REL_TOL`) — both thresholds are for one false-alarm rate;
    * ``pick_within_fraction``: same-iteration picks above this fraction of the row's
      strongest (a power ratio), (0, 1];
    * ``min_separation_cells``: same-iteration picks at least this far apart, in
      half-sample cells (2 per tap), [2, N]: closer than one tap, two picks are on one
      main lobe of the flat pulse;
    * ``leak_guard_taps``, ``leak_coupling_taps``, ``refine_radius_taps``: distances
      (taps) within which a pick near the leakage waits, an echo alternates with the
      leakage fit, components are re-fitted together; [0, ``fit_window_taps``]: a fit sees
      nothing farther;
    * ``sidelobe_margin``: a pick must exceed this times the sidelobe envelope of the
      stronger ones (a power ratio), [1, :data:`MAX_SIDELOBE_MARGIN`];
    * ``converged_fraction``: passes stop once every update changes less than this
      fraction of σ² a tap, (0, 1];
    * ``max_newton_step_samples``: largest Newton step (samples), [¼, 1]: the one step
      from a pick (on the half-sample grid, parabola-interpolated: within ¼ sample of the
      peak) must be able to reach the peak, and beyond one sample the quadratic model of
      the peak fails;
    * ``two_pi_beta``: 2π × the pulse's RMS bandwidth (radians per sample), (0, π]: β is
      at most Nyquist, ½ cycle per sample (π/√3 for the flat band).
    """

    n_taps: int
    tail_lo: int
    tail_hi: int
    pick_start: int
    pick_length: int
    max_echoes: int
    fit_window_taps: int
    os_guard_cells: int
    os_train_cells: int
    os_rank: int
    pick_passes: int
    leak_alternations: int
    local_passes: int
    refine_passes: int
    max_drift_samples: float
    reanchor_samples: float
    global_alpha: float
    os_alpha: float
    pick_within_fraction: float
    min_separation_cells: float
    leak_guard_taps: float
    sidelobe_margin: float
    leak_coupling_taps: float
    refine_radius_taps: float
    converged_fraction: float
    max_newton_step_samples: float
    two_pi_beta: float

    def __post_init__(self) -> None:
        for f in fields(self):
            v = getattr(self, f.name)
            if _is_int(f):
                ok = isinstance(v, int | np.integer) and not isinstance(v, bool | np.bool_)
            else:
                ok = isinstance(v, float | np.floating) and math.isfinite(v)
            if not ok:
                kind = "an integer" if _is_int(f) else "a finite float"
                raise ConfigError(f"clean parameter {f.name} must be {kind}, got "
                                  f"{type(v).__name__} {v!r}", key=f.name, value=v)
        n = self.n_taps
        w = self.fit_window_taps
        self._range("n_taps", 16, None)
        self._range("tail_lo", 0, self.tail_hi, hi_open=True)
        self._range("tail_hi", self.tail_lo, n, lo_open=True)
        self._range("pick_start", 0, n, hi_open=True)
        self._range("pick_length", 1, n)
        self._range("max_echoes", 1, MAX_SLOTS)
        self._range("fit_window_taps", 4, (n - 1) // 2)
        self._range("os_guard_cells", 0, None)
        self._range("os_train_cells", 1, n / 2 - self.os_guard_cells, hi_open=True)
        self._range("os_rank", 1, 2 * self.os_train_cells)
        for name in ("pick_passes", "leak_alternations", "local_passes", "refine_passes"):
            self._range(name, 0, MAX_PASSES)
        self._range("max_drift_samples", 0.0, MAX_DRIFT_BOUND_SAMPLES, lo_open=True)
        self._range("reanchor_samples", 0.0, self.max_drift_samples, lo_open=True,
                    hi_open=True)
        self._range("global_alpha", 0.0, MAX_ALPHA, lo_open=True)
        self._range("os_alpha", 0.0, None, lo_open=True)
        from sectormap.dsp.detect import os_cfar_alpha  # (detect imports this module lazily)
        want = os_cfar_alpha(2 * self.os_train_cells, self.os_rank,
                             math.exp(-self.global_alpha))
        if not abs(self.os_alpha - want) <= ALPHA_REL_TOL * want:
            raise ConfigError(f"clean parameter os_alpha must be the OS-CFAR scale of the "
                              f"false-alarm rate of global_alpha={self.global_alpha!r} "
                              f"({self.os_train_cells} training cells each side, rank "
                              f"{self.os_rank}): {want!r}, got {self.os_alpha!r}",
                              key="os_alpha", value=self.os_alpha)
        self._range("pick_within_fraction", 0.0, 1.0, lo_open=True)
        self._range("min_separation_cells", 2.0, n)
        for name in ("leak_guard_taps", "leak_coupling_taps", "refine_radius_taps"):
            self._range(name, 0.0, w)
        self._range("sidelobe_margin", 1.0, MAX_SIDELOBE_MARGIN)
        self._range("converged_fraction", 0.0, 1.0, lo_open=True)
        self._range("max_newton_step_samples", 0.25, 1.0)
        self._range("two_pi_beta", 0.0, PI, lo_open=True)
        # the kernel's record, by name (plain int and float: one numba type)
        kp = KernelParams(**{f.name: (int if _is_int(f) else float)(getattr(self, f.name))
                             for f in fields(self)})
        object.__setattr__(self, "_kernel", kp)
        object.__setattr__(self, "_kernel_tuple", tuple(kp))

    def _range(self, name: str, lo: float | None, hi: float | None, *, lo_open: bool = False,
               hi_open: bool = False) -> None:
        """Raise :class:`ConfigError` unless field ``name`` lies in the interval (None: no
        bound on that side)."""
        v = getattr(self, name)
        if ((lo is None or (v > lo if lo_open else v >= lo))
                and (hi is None or (v < hi if hi_open else v <= hi))):
            return
        interval = (("(" if lo_open else "[") + ("−∞" if lo is None else f"{lo:g}") + ", "
                    + ("∞" if hi is None else f"{hi:g}") + (")" if hi_open else "]"))
        raise ConfigError(f"clean parameter {name} must be in {interval}, got {v!r}",
                          key=name, value=v)

    def kernel(self) -> KernelParams:
        """The kernel's record of these settings (built once, on construction)."""
        return self._kernel

    def kernel_tuple(self) -> tuple:
        """``tuple(self.kernel())``: the record's values in its own field order, as they
        cross into compiled code (see :func:`_clean`)."""
        return self._kernel_tuple


def _is_int(f: Field) -> bool:
    """Whether a :class:`CleanParams` field is an integer one (else a float one)."""
    return f.type in ("int", int)


# The scalars of the compiled CLEAN as the kernel reads them (``p.max_echoes``): the fields
# of CleanParams in their order, each a plain int or float (one numba type whatever the
# caller passed). Built only by CleanParams.kernel; fields, units and ranges documented there.
KernelParams = NamedTuple("KernelParams", [(f.name, int if _is_int(f) else float)
                                           for f in fields(CleanParams)])


class KernelData(NamedTuple):
    """The CIR of a sweep for :func:`clean`: ``taps``, ``half`` float64 ``[S, 2, N]`` — the
    data (re, im planes) at the taps and at the half-sample delays k + ½, the leakage model
    subtracted; ``taps`` is overwritten (the residual over the fit regions and the CIR
    tail), ``half`` is read only. ``alive`` bool ``[S]``: rows with a usable noise floor;
    ``search`` bool ``[N]``: the taps searched for echoes."""

    taps: np.ndarray
    half: np.ndarray
    alive: np.ndarray
    search: np.ndarray


class KernelLeakage(NamedTuple):
    """Each row's leakage model for :func:`clean` (``S`` rows, ``C`` template components):
    ``active`` bool ``[S]``; ``comp_delay`` float64 ``[S, C]`` (samples, relative to the
    anchor) and ``comp_gain`` complex128 ``[S, C]`` (0 pads) — the template, read only;
    ``c1``, ``c2`` complex128 ``[S]`` and ``anchor`` float64 ``[S]`` (samples) — the linear
    model ``c1·b1 + c2·b2`` about the anchor, re-fitted in place; ``tau0`` float64 ``[S]`` —
    the calibrated delay (samples) the drift is bounded from."""

    active: np.ndarray
    comp_delay: np.ndarray
    comp_gain: np.ndarray
    c1: np.ndarray
    c2: np.ndarray
    anchor: np.ndarray
    tau0: np.ndarray


class KernelOutput(NamedTuple):
    """What :func:`clean` writes: ``tau`` float64 ``[S, max_echoes]`` (samples) and ``amp``
    complex128 ``[S, max_echoes]`` — each row's components in the order found; ``count``
    int64 ``[S]`` — how many; ``sigma2`` float64 ``[S]`` — the final noise power per tap."""

    tau: np.ndarray
    amp: np.ndarray
    count: np.ndarray
    sigma2: np.ndarray


_F64 = np.dtype(np.float64)
_C128 = np.dtype(np.complex128)
_I64 = np.dtype(np.int64)
_BOOL = np.dtype(np.bool_)


def joint_settings(enabled: bool = True) -> np.ndarray:
    """The settings of the joint leakage fit (:mod:`sectormap.dsp.leakage`: ``JOINT_*``)
    as the kernel reads them, float64 ``[7]``: Gauss–Newton steps at most, the step that
    ends them (samples), and the distances (taps) of :func:`_joint_kept` — the least from
    the leakage, the least between two components, the most from where CLEAN put one —,
    1.0 when the joint fit runs at all (``DetectorConfig.joint_leakage``), else 0.0, and
    the steps at most of the fits inside the CLEAN loop. Read
    at each call and passed in, not compiled in: numba's cache does not see a changed
    constant of another module."""
    return np.array([_leakage.JOINT_ITERATIONS, _leakage.JOINT_STEP_TOL,
                     _leakage.JOINT_MIN_LEAK_OFFSET_TAPS, _leakage.JOINT_MIN_SEPARATION_TAPS,
                     _leakage.JOINT_MAX_MOVE_TAPS, 1.0 if enabled else 0.0,
                     _leakage.JOINT_CLEAN_ITERATIONS], np.float64)


def clean(data: KernelData, leakage: KernelLeakage, out: KernelOutput,
          params: CleanParams, *, joint_leakage: bool = True) -> None:
    """CLEAN of every row of a sweep with the schedule of
    :func:`sectormap.dsp.detect.detect_echoes`, compiled: ``data`` is cleaned (its taps
    overwritten by the residual), ``leakage`` re-fitted in place (re-linearised when its
    shift exceeds ``params.reanchor_samples``), the components and noise floors written to
    ``out``. The arrays' shapes and dtypes are checked against ``params`` first
    (:class:`ConfigError` naming the array). ``joint_leakage``: fit the leakage jointly
    with the components near it (:func:`_joint_near`)."""
    s_rows = data.taps.shape[0]
    n = params.n_taps
    k = params.max_echoes
    m = leakage.comp_delay.shape[-1]
    for name, a, shape, dtype in (
            ("data.taps", data.taps, (s_rows, 2, n), _F64),
            ("data.half", data.half, (s_rows, 2, n), _F64),
            ("data.alive", data.alive, (s_rows,), _BOOL),
            ("data.search", data.search, (n,), _BOOL),
            ("leakage.active", leakage.active, (s_rows,), _BOOL),
            ("leakage.comp_delay", leakage.comp_delay, (s_rows, m), _F64),
            ("leakage.comp_gain", leakage.comp_gain, (s_rows, m), _C128),
            ("leakage.c1", leakage.c1, (s_rows,), _C128),
            ("leakage.c2", leakage.c2, (s_rows,), _C128),
            ("leakage.anchor", leakage.anchor, (s_rows,), _F64),
            ("leakage.tau0", leakage.tau0, (s_rows,), _F64),
            ("out.tau", out.tau, (s_rows, k), _F64),
            ("out.amp", out.amp, (s_rows, k), _C128),
            ("out.count", out.count, (s_rows,), _I64),
            ("out.sigma2", out.sigma2, (s_rows,), _F64)):
        if a.shape != shape or a.dtype != dtype:
            raise ConfigError(f"clean: {name} must be {dtype.name} {shape}, got "
                              f"{a.dtype.name} {a.shape}", key=name, value=a.shape)
    _clean(tuple(data), tuple(leakage), tuple(out), params.kernel_tuple(),
           joint_settings(joint_leakage))


@njit(cache=True, error_model="numpy")
def _kernel_point(d: float, n: int, even: bool) -> tuple[complex, complex, complex]:
    """D(d), D′(d), D″(d) at one delay d (samples, |d| < N/2)."""
    u = PI / n
    a = PI * PI - u * u
    if abs(d) < SERIES_BELOW:
        g = 1.0 - a * d * d / 6.0
        g1 = -a * d / 3.0
        g2 = -a / 3.0
    else:
        s_pi = math.sin(PI * d)
        b = n * math.sin(u * d)
        ucot = n * u * math.cos(u * d) / b
        g = s_pi / b
        g1 = (PI * math.cos(PI * d) - g * n * u * math.cos(u * d)) / b
        g2 = -a * g - 2.0 * ucot * g1
    if not even:
        return complex(g, 0.0), complex(g1, 0.0), complex(g2, 0.0)
    h = complex(math.cos(u * d), -math.sin(u * d))
    return (h * g, h * complex(g1, -u * g),
            h * complex(g2 - u * u * g, -2.0 * u * g1))


@njit(cache=True, error_model="numpy")
def _offset(t: float, n: int) -> tuple[int, float, float, float, float, float]:
    """A delay ``t`` (samples) as its nearest tap k0 (mod N) and offset δ = t − k0, with
    sin πδ, cos πδ, cos(πδ/N), sin(πδ/N): what the kernel loops combine with their tables."""
    u = PI / n
    k = math.floor(t + 0.5)
    delta = t - k
    return (int(k) % n, delta, math.sin(PI * delta), math.cos(PI * delta),
            math.cos(u * delta), math.sin(u * delta))


@njit(cache=True, fastmath=FASTMATH, error_model="numpy")
def _run(out: np.ndarray, row: int, k: int, sn: np.ndarray, cs: np.ndarray,
         par: np.ndarray, m: int, length: int, sd: float, cu: float, su: float, cr: float,
         ci: float, even: bool) -> None:
    """The inner loop of :func:`_accumulate` over ``length`` contiguous taps from ``k`` and
    table entries from ``m``: unsigned indices (no negative-index test), so it vectorises;
    no array views (no reference counting)."""
    ur = uint64(row)
    uk = uint64(k)
    um = uint64(m)
    if even:
        for j in range(uint64(length)):
            s_m = sn[um + j]
            c_m = cs[um + j]
            # sin(π(m − δ)) = −(−1)^m sin(πδ); sin, cos of u(m − δ) by angle addition
            g = -par[um + j] * sd / (s_m * cu - c_m * su)
            pr = g * (c_m * cu + s_m * su)
            pi_ = g * (c_m * su - s_m * cu)
            out[ur, 0, uk + j] += cr * pr - ci * pi_
            out[ur, 1, uk + j] += cr * pi_ + ci * pr
    else:
        for j in range(uint64(length)):
            g = -par[um + j] * sd / (sn[um + j] * cu - cs[um + j] * su)
            out[ur, 0, uk + j] += cr * g
            out[ur, 1, uk + j] += ci * g


@njit(cache=True, error_model="numpy")
def _accumulate(out: np.ndarray, row: int, k_start: int, length: int, coef: complex,
                t: float, sn: np.ndarray, cs: np.ndarray, par: np.ndarray, even: bool) -> None:
    """``out[row, k] += coef·D(k − t)`` for the ``length`` taps k from ``k_start`` on
    (circularly). ``sn``, ``cs``, ``par``: the tables of :func:`_tables_nb` (offset m at
    index m + N)."""
    n = out.shape[2]
    u = PI / n
    k0, delta, sd, _cd, cu, su = _offset(t, n)
    sd /= n
    cr, ci = coef.real, coef.imag
    tiny = abs(delta) < SERIES_BELOW
    k = k_start % n
    i = 0
    while i < length:
        run = min(length - i, n - k)  # until the tap index wraps
        m = k - k0  # offset of tap k from the pulse, in (−N, N)
        if tiny and m <= 0 < m + run:
            # the tap at offset 0 from its Taylor series (the closed form is 0/0 there)
            run = -m
            if run == 0:
                a = PI * PI - u * u
                g0 = 1.0 - a * delta * delta / 6.0
                v0 = coef * (complex(g0 * cu, g0 * su) if even else complex(g0, 0.0))
                out[row, 0, k] += v0.real
                out[row, 1, k] += v0.imag
                run = 1
                i += run
                k = (k + run) % n
                continue
        _run(out, row, k, sn, cs, par, m + n, run, sd, cu, su, cr, ci, even)
        i += run
        k = (k + run) % n


@njit(cache=True, error_model="numpy")
def _add_pulse(r: np.ndarray, row: int, coef: complex, tau: float, sn: np.ndarray,
               cs: np.ndarray, par: np.ndarray, even: bool, reg: np.ndarray) -> None:
    """``r[row, k] += coef·D(k − τ)`` over the row's fit region (see :func:`clean`)."""
    _accumulate(r, row, reg[0], reg[1], coef, tau, sn, cs, par, even)


@njit(cache=True, fastmath=FASTMATH, error_model="numpy")
def _wsum_run(r: np.ndarray, row: int, k: int, sn: np.ndarray, cs: np.ndarray,
              par: np.ndarray, mo: int, length: int, sd: float, cd: float, cu: float,
              su: float, n: int, even: bool, deriv: bool
              ) -> tuple[float, float, float, float, float, float]:
    """The inner loop of :func:`_window_sums` over ``length`` contiguous residual taps from
    ``k`` (kernel tables from ``mo``), in real arithmetic with unsigned indices so that it
    vectorises: Re, Im of Σx·conj(D), Σx·conj(D′), Σx·conj(D″)."""
    u = PI / n
    a = PI * PI - u * u
    nu = n * u
    s0r = s0i = s1r = s1i = s2r = s2i = 0.0
    ur = uint64(row)
    uk = uint64(k)
    um = uint64(mo)
    if not deriv:
        for j in range(uint64(length)):
            s_m = sn[um + j]
            c_m = cs[um + j]
            s_ud = s_m * cu - c_m * su  # sin(u·d), d = m − δ
            c_ud = c_m * cu + s_m * su  # cos(u·d)
            g = -par[um + j] * sd / (n * s_ud)
            hr, hi = (c_ud, -s_ud) if even else (1.0, 0.0)
            dr = hr * g
            di = hi * g
            xr = r[ur, 0, uk + j]
            xi = r[ur, 1, uk + j]
            s0r += xr * dr + xi * di
            s0i += xi * dr - xr * di
        return s0r, s0i, s1r, s1i, s2r, s2i
    for j in range(uint64(length)):
        xr = r[ur, 0, uk + j]
        xi = r[ur, 1, uk + j]
        s_m = sn[um + j]
        c_m = cs[um + j]
        p_m = par[um + j]
        s_ud = s_m * cu - c_m * su
        c_ud = c_m * cu + s_m * su
        ib = 1.0 / (n * s_ud)
        g = -p_m * sd * ib
        g1 = (PI * p_m * cd - g * nu * c_ud) * ib
        g2 = -a * g - 2.0 * (nu * c_ud * ib) * g1
        if even:
            hr = c_ud
            hi = -s_ud
            e1i = -u * g
            e2r = g2 - u * u * g
            e2i = -2.0 * u * g1
        else:
            hr = 1.0
            hi = 0.0
            e1i = 0.0
            e2r = g2
            e2i = 0.0
        dr = hr * g
        di = hi * g
        d1r = hr * g1 - hi * e1i
        d1i = hr * e1i + hi * g1
        d2r = hr * e2r - hi * e2i
        d2i = hr * e2i + hi * e2r
        s0r += xr * dr + xi * di
        s0i += xi * dr - xr * di
        s1r += xr * d1r + xi * d1i
        s1i += xi * d1r - xr * d1i
        s2r += xr * d2r + xi * d2i
        s2i += xi * d2r - xr * d2i
    return s0r, s0i, s1r, s1i, s2r, s2i


@njit(cache=True, error_model="numpy")
def _window_sums(r: np.ndarray, row: int, tau: float, window: int, sn: np.ndarray,
                 cs: np.ndarray, par: np.ndarray, even: bool, deriv: bool
                 ) -> tuple[complex, complex, complex]:
    """Σ r[k]·conj(D(k − τ)), −Σ r[k]·conj(D′(k − τ)), Σ r[k]·conj(D″(k − τ)) over the taps
    within ``window`` of τ (the matched filter and its first two τ-derivatives; only the
    first if not ``deriv``)."""
    n = r.shape[2]
    k0, delta, sd, cd, cu, su = _offset(tau, n)
    tiny = abs(delta) < SERIES_BELOW
    s0r = s0i = s1r = s1i = s2r = s2i = 0.0
    # offsets m = −window … window in runs over which the tap index k0 + m does not wrap
    # (and, when δ is tiny, without m = 0: from its Taylor series below)
    m = -window
    while m <= window:
        k = (k0 + m) % n
        run = min(window + 1 - m, n - k)
        if tiny and m <= 0 < m + run:
            run = -m
            if run == 0:
                x = complex(r[row, 0, k], r[row, 1, k])
                v, d1, d2 = _kernel_point(-delta, n, even)
                z = x * v.conjugate()
                s0r += z.real
                s0i += z.imag
                if deriv:
                    z = x * d1.conjugate()
                    s1r += z.real
                    s1i += z.imag
                    z = x * d2.conjugate()
                    s2r += z.real
                    s2i += z.imag
                m += 1
                continue
        t0r, t0i, t1r, t1i, t2r, t2i = _wsum_run(r, row, k, sn, cs, par, m + n, run, sd, cd,
                                                 cu, su, n, even, deriv)
        s0r += t0r
        s0i += t0i
        s1r += t1r
        s1i += t1i
        s2r += t2r
        s2i += t2i
        m += run
    return complex(s0r, s0i), -complex(s1r, s1i), complex(s2r, s2i)


@njit(cache=True, error_model="numpy")
def _newton(r: np.ndarray, row: int, tau: float, self_tau: np.ndarray, self_amp: np.ndarray,
            window: int, sn: np.ndarray, cs: np.ndarray, par: np.ndarray, even: bool,
            max_step: float) -> tuple[float, complex]:
    """One Newton step from ``tau`` on |Z(τ)|², Z the matched filter of the residual plus
    the pulses (``self_tau``, ``self_amp``) already subtracted from it (the component being
    fitted, and for picks the other picks of the same iteration: they are added back
    exactly, so no pulse is truncated by the window); returns the new (τ, amplitude)."""
    n = r.shape[2]
    z0, z1, z2 = _window_sums(r, row, tau, window, sn, cs, par, even, _YES)
    for i in range(self_tau.size):
        s0, s1, s2 = _kernel_point(_wrap(tau - self_tau[i], n), n, even)
        z0 += self_amp[i] * s0
        z1 += self_amp[i] * s1
        z2 += self_amp[i] * s2
    jp = (z0.conjugate() * z1).real
    jpp = (z1.real * z1.real + z1.imag * z1.imag) + (z0.conjugate() * z2).real
    if jpp < 0.0:
        step = -jp / jpp
    else:
        step = max_step if jp > 0 else -max_step
    step = min(max(step, -max_step), max_step)
    t_new = tau + step
    y0, _, _ = _window_sums(r, row, t_new, window, sn, cs, par, even, _NO)
    for i in range(self_tau.size):
        k0, _, _ = _kernel_point(_wrap(t_new - self_tau[i], n), n, even)
        y0 += self_amp[i] * k0
    return t_new, y0


@njit(cache=True, error_model="numpy")
def _wrap(d: float, n: int) -> float:
    """``d`` modulo ``n`` into [−n/2, n/2)."""
    return (d + 0.5 * n) % n - 0.5 * n


@njit(cache=True, error_model="numpy")
def _move(r: np.ndarray, row: int, a_old: complex, t_old: float,
          a_new: complex, t_new: float, sn: np.ndarray, cs: np.ndarray, par: np.ndarray,
          even: bool, reg: np.ndarray) -> None:
    """Residual update of a component moved from (t_old, a_old) to (t_new, a_new)."""
    if a_old != 0:
        _add_pulse(r, row, a_old, t_old, sn, cs, par, even, reg)
    _add_pulse(r, row, -a_new, t_new, sn, cs, par, even, reg)


@njit(cache=True, error_model="numpy")
def _moved(a_old: complex, a_new: complex, t_old: float, t_new: float, conv: float,
           beta2pi: float) -> bool:
    dt = (t_new - t_old) * beta2pi
    da = a_new - a_old
    return (da.real * da.real + da.imag * da.imag) + \
        (a_new.real * a_new.real + a_new.imag * a_new.imag) * dt * dt > conv


@njit(cache=True, error_model="numpy")
def _order_desc(v: np.ndarray) -> np.ndarray:
    """Indices of ``v`` by decreasing value, ties in index order (stable insertion sort:
    the arrays here hold a few dozen values)."""
    m = v.size
    idx = np.empty(m, np.int64)
    for i in range(m):
        j = i
        while j > 0 and v[idx[j - 1]] < v[i]:
            idx[j] = idx[j - 1]
            j -= 1
        idx[j] = i
    return idx


@njit(cache=True, error_model="numpy")
def _kth_smallest(v: np.ndarray, k: int) -> float:
    """The k-th smallest value of ``v`` (0-based; ``v`` is reordered): quickselect."""
    lo = 0
    hi = v.size - 1
    while lo < hi:
        pivot = v[(lo + hi) // 2]
        i = lo
        j = hi
        while i <= j:
            while v[i] < pivot:
                i += 1
            while v[j] > pivot:
                j -= 1
            if i <= j:
                t = v[i]
                v[i] = v[j]
                v[j] = t
                i += 1
                j -= 1
        if k <= j:
            hi = j
        elif k >= i:
            lo = i
        else:
            break
    return v[k]


@njit(cache=True, error_model="numpy")
def _tail_floor(r: np.ndarray, row: int, lo: int, hi: int) -> float:
    """Noise power per tap: median of |r|² over taps lo … hi−1, divided by ln 2."""
    p = np.empty(hi - lo)
    for k in range(lo, hi):
        p[k - lo] = r[row, 0, k] * r[row, 0, k] + r[row, 1, k] * r[row, 1, k]
    m = p.size
    upper = _kth_smallest(p, m // 2)
    if m % 2:
        return upper / math.log(2.0)
    lower = p[0]
    for i in range(m // 2):  # after the selection, p[:m//2] holds the m//2 smallest
        if p[i] > lower:
            lower = p[i]
    return 0.5 * (lower + upper) / math.log(2.0)


@njit(cache=True, fastmath=FASTMATH, error_model="numpy")
def _run2(out: np.ndarray, row: int, k: int, sn: np.ndarray, cs: np.ndarray,
          par: np.ndarray, mo: int, length: int, sd: float, cd: float, cu: float, su: float,
          n: int, coef: complex, coef_d: complex, even: bool) -> None:
    """The inner loop of :func:`_accumulate2` over ``length`` contiguous taps from ``k``
    (kernel tables from ``mo``), in real arithmetic with unsigned indices, so that it
    vectorises."""
    u = PI / n
    nu = n * u
    ar, ai = coef.real, coef.imag
    br, bi = coef_d.real, coef_d.imag
    ur = uint64(row)
    uk = uint64(k)
    um = uint64(mo)
    for j in range(uint64(length)):
        s_m = sn[um + j]
        c_m = cs[um + j]
        p_m = par[um + j]
        s_ud = s_m * cu - c_m * su  # sin(u·(m − δ))
        c_ud = c_m * cu + s_m * su  # cos(u·(m − δ))
        ib = 1.0 / (n * s_ud)
        g = -p_m * sd * ib  # sin(π(m − δ)) = −(−1)^m sin(πδ)
        g1 = (PI * p_m * cd - g * nu * c_ud) * ib
        if even:
            # D = h·g, D′ = h·(g1 − j·u·g), h = cos − j·sin of u(m − δ)
            vr = c_ud * g
            vi = -s_ud * g
            dr = c_ud * g1 - s_ud * u * g
            di = -c_ud * u * g - s_ud * g1
        else:
            vr = g
            vi = 0.0
            dr = g1
            di = 0.0
        out[ur, 0, uk + j] += ar * vr - ai * vi + br * dr - bi * di
        out[ur, 1, uk + j] += ar * vi + ai * vr + br * di + bi * dr


@njit(cache=True, error_model="numpy")
def _accumulate2(out: np.ndarray, row: int, k_start: int, length: int, coef: complex,
                 coef_d: complex, t: float, sn: np.ndarray, cs: np.ndarray, par: np.ndarray,
                 even: bool) -> None:
    """``out[row, k] += coef·D(k − t) + coef_d·D′(k − t)`` for the ``length`` taps k from
    ``k_start`` on (circularly); D′ the derivative of the kernel in its argument."""
    n = out.shape[2]
    k0, delta, sd, cd, cu, su = _offset(t, n)
    tiny = abs(delta) < SERIES_BELOW
    k = k_start % n
    i = 0
    while i < length:
        run = min(length - i, n - k)
        m = k - k0
        if tiny and m <= 0 < m + run:
            run = -m
            if run == 0:
                v, d1, _d2 = _kernel_point(-delta, n, even)
                w = coef * v + coef_d * d1
                out[row, 0, k] += w.real
                out[row, 1, k] += w.imag
                i += 1
                k = (k + 1) % n
                continue
        _run2(out, row, k, sn, cs, par, m + n, run, sd, cd, cu, su, n, coef, coef_d, even)
        i += run
        k = (k + run) % n


@njit(cache=True, error_model="numpy")
def _leak_sub(out: np.ndarray, row: int, k_start: int, length: int, shift: float, s: int,
              lk: tuple, sn: np.ndarray, cs: np.ndarray, par: np.ndarray, even: bool) -> None:
    """``out[row] −=`` the change of row ``s``'s leakage model since the data were taken,
    at taps k + ``shift`` for the ``length`` taps from ``k_start``. The model of anchor a
    and coefficients (c1, c2) is ``Σ_i g_i·(c1·D(x − a − Δ_i) − c2·D′(x − a − Δ_i))`` over
    the template's components (delays Δ_i relative to the anchor, gains g_i): its bases
    ``b1 = Q·e^{−j2πfa}`` and ``b2 = −j2πf·b1`` in the delay domain, in closed form."""
    if lk[2][s] == lk[5][s] and lk[3][s] == lk[6][s] and lk[4][s] == lk[7][s]:
        return  # unchanged (tested before the tuple is unpacked)
    cdl, cgn, anchor, c1, c2, anchor0, c10, c20 = lk
    same = anchor[s] == anchor0[s]
    for i in range(cdl.shape[1]):
        g = cgn[s, i]
        if g == 0:
            continue
        if same:
            _accumulate2(out, row, k_start, length, -g * (c1[s] - c10[s]),
                         g * (c2[s] - c20[s]), anchor[s] + cdl[s, i] - shift, sn, cs, par,
                         even)
        else:
            _accumulate2(out, row, k_start, length, -g * c1[s], g * c2[s],
                         anchor[s] + cdl[s, i] - shift, sn, cs, par, even)
            _accumulate2(out, row, k_start, length, g * c10[s], -g * c20[s],
                         anchor0[s] + cdl[s, i] - shift, sn, cs, par, even)


@njit(cache=True, fastmath=FASTMATH, error_model="numpy")
def _leak_basis(bases: np.ndarray, s: int, reg: np.ndarray, lk: tuple, sn: np.ndarray,
                cs: np.ndarray, par: np.ndarray, even: bool) -> None:
    """Row ``s``'s leakage bases b1 (``bases[0]``) and b2 (``bases[1]``) at its current
    anchor over the fit region (re, im planes)."""
    cdl, cgn, anchor = lk[0], lk[1], lk[2]
    n = bases.shape[2]
    for i in range(reg[1]):
        k = (reg[0] + i) % n
        bases[0, 0, k] = 0.0
        bases[0, 1, k] = 0.0
        bases[1, 0, k] = 0.0
        bases[1, 1, k] = 0.0
    for i in range(cdl.shape[1]):
        g = cgn[s, i]
        if g == 0:
            continue
        t = anchor[s] + cdl[s, i]
        _accumulate2(bases, _ZERO, reg[0], reg[1], g, 0j, t, sn, cs, par, even)
        _accumulate2(bases, _ONE, reg[0], reg[1], 0j, -g, t, sn, cs, par, even)


@njit(cache=True, fastmath=FASTMATH, error_model="numpy")
def _roi_gram(bases: np.ndarray, reg: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Gram matrix of the leakage bases over the fit region, and its inverse (complex
    ``[2, 2]``)."""
    n = bases.shape[2]
    g = np.zeros((2, 2), np.complex128)
    for i in range(reg[1]):
        k = (reg[0] + i) % n
        a = complex(bases[0, 0, k], bases[0, 1, k])
        b = complex(bases[1, 0, k], bases[1, 1, k])
        g[0, 0] += a.conjugate() * a
        g[0, 1] += a.conjugate() * b
        g[1, 0] += b.conjugate() * a
        g[1, 1] += b.conjugate() * b
    det = g[0, 0] * g[1, 1] - g[0, 1] * g[1, 0]
    inv = np.zeros((2, 2), np.complex128)
    if det != 0:
        inv[0, 0] = g[1, 1] / det
        inv[1, 1] = g[0, 0] / det
        inv[0, 1] = -g[0, 1] / det
        inv[1, 0] = -g[1, 0] / det
    return g, inv


@njit(cache=True, fastmath=FASTMATH, error_model="numpy")
def _rebuild_leak_bases(bases: np.ndarray, gram: np.ndarray, gram_inv: np.ndarray, s: int,
                        reg: np.ndarray, lk: tuple, sn: np.ndarray, cs: np.ndarray,
                        par: np.ndarray, even: bool) -> None:
    """Row ``s``'s leakage bases at its current anchor (:func:`_leak_basis`) and their Gram
    matrix and inverse over the fit region (:func:`_roi_gram`), in place: after the
    anchor or the region moved."""
    _leak_basis(bases, s, reg, lk, sn, cs, par, even)
    g2, inv = _roi_gram(bases, reg)
    gram[:, :] = g2
    gram_inv[:, :] = inv


@njit(cache=True, error_model="numpy")
def _leak_fit(r: np.ndarray, s: int, lk: tuple, tau0: np.ndarray, bases: np.ndarray,
              gram: np.ndarray, gram_inv: np.ndarray, max_drift: float, reg: np.ndarray
              ) -> None:
    """Plain least-squares re-fit of row ``s``'s leakage (c1·b1 + c2·b2, real delay shift
    δ = Re(c2/c1) bounded by ``max_drift`` from the calibration) on the fit region
    (``gram``: the bases' Gram matrix over it), residual updated there."""
    c1, c2, anchor = lk[3], lk[4], lk[2]
    n = r.shape[2]
    o1 = c1[s]
    o2 = c2[s]
    p1 = 0j
    p2 = 0j
    for i in range(reg[1]):
        k = (reg[0] + i) % n
        x = complex(r[s, 0, k], r[s, 1, k])
        p1 += complex(bases[0, 0, k], -bases[0, 1, k]) * x
        p2 += complex(bases[1, 0, k], -bases[1, 1, k]) * x
    g00 = gram[0, 0]
    g01 = gram[0, 1]
    g10 = gram[1, 0]
    g11 = gram[1, 1]
    r0 = p1 + (g00 * o1 + g01 * o2)
    r1 = p2 + (g10 * o1 + g11 * o2)
    k0 = gram_inv[0, 0] * r0 + gram_inv[0, 1] * r1
    k1 = gram_inv[1, 0] * r0 + gram_inv[1, 1] * r1
    dl = (k1 / k0).real if k0 != 0 else 0.0
    base = anchor[s] - tau0[s]
    dl = min(max(dl, -max_drift - base), max_drift - base)
    num = r0 + dl * r1
    den = g00 + dl * (g01 + g10) + dl * dl * g11
    n1 = num / den.real
    n2 = n1 * dl
    d1 = n1 - o1
    d2 = n2 - o2
    for i in range(reg[1]):
        k = (reg[0] + i) % n
        v = d1 * complex(bases[0, 0, k], bases[0, 1, k]) + \
            d2 * complex(bases[1, 0, k], bases[1, 1, k])
        r[s, 0, k] -= v.real
        r[s, 1, k] -= v.imag
    c1[s] = n1
    c2[s] = n2


@njit(cache=True, error_model="numpy")
def _reanchor(r: np.ndarray, s: int, lk: tuple, bases: np.ndarray, gram: np.ndarray,
              gram_inv: np.ndarray, reg: np.ndarray, threshold: float, sn: np.ndarray,
              cs: np.ndarray, par: np.ndarray, even: bool) -> bool:
    """Re-linearise row ``s``'s leakage when its shift δ = Re(c2/c1) exceeds ``threshold``:
    anchor a → a + δ, c2 → 0 (the exact shift of the linear model), the residual over the
    fit region updated by the model's change, bases and Gram matrix rebuilt there.
    Returns whether it re-linearised."""
    cdl, cgn, anchor, c1, c2 = lk[0], lk[1], lk[2], lk[3], lk[4]
    if c1[s] == 0:
        return False
    dl = (c2[s] / c1[s]).real
    if abs(dl) <= threshold:
        return False
    for i in range(cdl.shape[1]):
        g = cgn[s, i]
        if g == 0:
            continue
        _accumulate2(r, s, reg[0], reg[1], -g * c1[s], 0j, anchor[s] + dl + cdl[s, i], sn,
                     cs, par, even)
        _accumulate2(r, s, reg[0], reg[1], g * c1[s], -g * c2[s], anchor[s] + cdl[s, i],
                     sn, cs, par, even)
    anchor[s] += dl
    c2[s] = 0j
    _rebuild_leak_bases(bases, gram, gram_inv, s, reg, lk, sn, cs, par, even)
    return True


@njit(cache=True, error_model="numpy")
def _rebuild(out: np.ndarray, data: np.ndarray, s: int, k_start: int, length: int,
             tau: np.ndarray, amp: np.ndarray, count: int, shift: float, lk: tuple,
             sn: np.ndarray, cs: np.ndarray, par: np.ndarray, even: bool, row: int,
             ds: int) -> None:
    """``out[row]`` over taps ``k_start`` … ``k_start + length − 1`` (circularly) = row
    ``s`` of ``data`` minus the leakage change and every component, each evaluated at
    k + ``shift`` (0: taps, ½: half-sample grid). ``ds`` ≥ 0: take row ``ds`` of ``data``,
    which already has the leakage change of row ``s`` removed (:func:`_refresh`); −1: row
    ``s``, leakage change subtracted here."""
    n = data.shape[2]
    src = s if ds < 0 else ds
    for i in range(length):
        k = (k_start + i) % n
        out[row, 0, k] = data[src, 0, k]
        out[row, 1, k] = data[src, 1, k]
    if ds < 0:
        _leak_sub(out, row, k_start, length, shift, s, lk, sn, cs, par, even)
    for j in range(count):
        _accumulate(out, row, k_start, length, -amp[j], tau[j] - shift, sn, cs, par, even)


@njit(cache=True, error_model="numpy")
def _refresh(dr: np.ndarray, dh: np.ndarray, snap: np.ndarray, r0: np.ndarray,
             h0: np.ndarray, s: int, reg: np.ndarray, tail_lo: int, tail_hi: int, lk: tuple,
             sn: np.ndarray, cs: np.ndarray, par: np.ndarray, even: bool) -> None:
    """``dr``/``dh`` ``[1, 2, N]``: row ``s`` of the data (taps, half-sample grid) minus its
    leakage change, over the pick region (both grids) and the tail (taps), recomputed only
    when the leakage model changed since ``snap`` (anchor, c1, c2; updated)."""
    anchor, c1, c2 = lk[2], lk[3], lk[4]
    if snap[0] == anchor[s] and snap[1] == c1[s] and snap[2] == c2[s]:
        return
    # no components (writable empty arrays: the type of every other call's)
    no_tau = np.empty(0)
    no_amp = np.empty(0, np.complex128)
    _rebuild(dr, r0, s, reg[2], reg[3], no_tau, no_amp, _ZERO, 0.0, lk, sn, cs, par,
             even, _ZERO, _NO_DS)
    _rebuild(dh, h0, s, reg[2], reg[3], no_tau, no_amp, _ZERO, 0.5, lk, sn, cs, par,
             even, _ZERO, _NO_DS)
    _rebuild(dr, r0, s, tail_lo, tail_hi - tail_lo, no_tau, no_amp, _ZERO, 0.0, lk, sn,
             cs, par, even, _ZERO, _NO_DS)
    snap[0] = anchor[s]
    snap[1] = c1[s]
    snap[2] = c2[s]


@njit(cache=True, error_model="numpy")
def _materialize(r: np.ndarray, r0: np.ndarray, s: int, k_lo: int, k_hi: int,
                 reg: np.ndarray, tau: np.ndarray, amp: np.ndarray, count: int, lk: tuple,
                 sn: np.ndarray, cs: np.ndarray, par: np.ndarray, even: bool,
                 ds: int) -> None:
    """The exact residual at the taps k_lo … k_hi−1 outside the fit region (where it is
    not kept up to date), rebuilt from the data (``ds``: see :func:`_rebuild`)."""
    n = r.shape[2]
    k = k_lo
    while k < k_hi:
        if (k - reg[0]) % n < reg[1]:
            k += 1
            continue
        run = k + 1
        while run < k_hi and (run - reg[0]) % n >= reg[1]:
            run += 1
        _rebuild(r, r0, s, k, run - k, tau, amp, count, 0.0, lk, sn, cs, par, even, s, ds)
        k = run


@njit(cache=True, error_model="numpy")
def _extend(r: np.ndarray, r0: np.ndarray, s: int, lo: int, hi: int, reg: np.ndarray,
            tau: np.ndarray, amp: np.ndarray, count: int, lk: tuple, sn: np.ndarray,
            cs: np.ndarray, par: np.ndarray, even: bool) -> bool:
    """Grow row ``s``'s fit region ``[reg[0], reg[0] + reg[1])`` (taps, unwrapped; the
    residual is exact there) to cover ``[lo, hi)``, the new taps rebuilt from the data;
    returns whether it grew."""
    n = r.shape[2]
    f_lo = reg[0]
    f_len = reg[1]
    if f_len >= n:
        return False
    if f_len == 0:
        length = min(hi - lo, n)
        _rebuild(r, r0, s, lo, length, tau, amp, count, 0.0, lk, sn, cs, par, even, s,
                 _NO_DS)
        reg[0] = lo
        reg[1] = length
        return True
    # the image of [lo, hi) nearest to the region
    mid = f_lo + 0.5 * f_len
    shift = n * math.floor((mid - 0.5 * (lo + hi)) / n + 0.5)
    lo += shift
    hi += shift
    f_hi = f_lo + f_len
    new_lo = min(lo, f_lo)
    new_hi = max(hi, f_hi)
    if new_lo == f_lo and new_hi == f_hi:
        return False
    if new_hi - new_lo >= n:
        new_hi = new_lo + n
    if new_lo < f_lo:
        _rebuild(r, r0, s, new_lo, f_lo - new_lo, tau, amp, count, 0.0, lk, sn, cs, par,
                 even, s, _NO_DS)
    if new_hi > f_hi:
        _rebuild(r, r0, s, f_hi, new_hi - f_hi, tau, amp, count, 0.0, lk, sn, cs, par,
                 even, s, _NO_DS)
    reg[0] = new_lo
    reg[1] = new_hi - new_lo
    return True


@njit(cache=True, error_model="numpy")
def _covered(reg: np.ndarray, t_lo: float, t_hi: float, window: int, n: int
             ) -> tuple[bool, int, int]:
    """Whether the fit region ``reg[:2]`` holds the fit windows of delays ``t_lo`` …
    ``t_hi`` with :data:`FIT_MARGIN_TAPS` to spare, and the taps [lo, hi) they need."""
    lo = int(math.floor(t_lo)) - window - FIT_MARGIN_TAPS
    hi = int(math.ceil(t_hi)) + window + FIT_MARGIN_TAPS + 1
    f_lo = reg[0]
    f_len = reg[1]
    return f_len >= n or (f_len > 0 and (lo - f_lo) % n + (hi - lo) <= f_len), lo, hi


@njit(cache=True, error_model="numpy")
def _cover(r: np.ndarray, r0: np.ndarray, s: int, t_lo: float, t_hi: float,
           reg: np.ndarray, tau: np.ndarray, amp: np.ndarray, count: int, lk: tuple,
           active: bool, bases: np.ndarray, gram: np.ndarray, gram_inv: np.ndarray,
           window: int, sn: np.ndarray, cs: np.ndarray, par: np.ndarray, even: bool) -> None:
    """Make the fit region of row ``s`` cover the fit windows of delays ``t_lo`` … ``t_hi``
    (with :data:`FIT_MARGIN_TAPS` to spare); the leakage bases and their Gram matrix
    follow it."""
    inside, lo, hi = _covered(reg, t_lo, t_hi, window, r.shape[2])
    if inside:
        return
    if _extend(r, r0, s, lo, hi, reg, tau, amp, count, lk, sn, cs, par, even) and active:
        _rebuild_leak_bases(bases, gram, gram_inv, s, reg, lk, sn, cs, par, even)


@njit(cache=True, error_model="numpy")
def _csolve(g: np.ndarray, b: np.ndarray) -> bool:
    """Solve the small complex system ``g·x = b`` in place (``b`` becomes x) by Gaussian
    elimination with partial pivoting; False (nothing solved) when ``g`` is singular to
    working precision."""
    m = b.size
    scale = 0.0
    for i in range(m):
        scale = max(scale, abs(g[i, i]))
    if scale == 0.0:
        return False
    for c in range(m):
        piv = c
        for i in range(c + 1, m):
            if abs(g[i, c]) > abs(g[piv, c]):
                piv = i
        if abs(g[piv, c]) <= 1e-13 * scale:
            return False
        if piv != c:
            for j in range(m):
                t = g[c, j]
                g[c, j] = g[piv, j]
                g[piv, j] = t
            t = b[c]
            b[c] = b[piv]
            b[piv] = t
        for i in range(c + 1, m):
            f = g[i, c] / g[c, c]
            for j in range(c, m):
                g[i, j] -= f * g[c, j]
            b[i] -= f * b[c]
    for c in range(m - 1, -1, -1):
        v = b[c]
        for j in range(c + 1, m):
            v -= g[c, j] * b[j]
        b[c] = v / g[c, c]
    return True


@njit(cache=True, error_model="numpy")
def _joint_kept(t: np.ndarray, t_start: np.ndarray, lt: float, n: int, jp: np.ndarray,
                tau: np.ndarray, count: int, near: np.ndarray) -> bool:
    """Whether a joint fit's delays ``t`` (from ``t_start``, leakage at ``lt``) stay
    resolvable (``jp``: see :func:`joint_settings`): from the leakage, from each other, and
    none moved onto one of the row's other components (``tau[:count]`` but ``near``, held
    as they are: within the least separation of one it started outside of — it would be
    fitting that echo's misfit, not an echo)."""
    for j in range(t.size):
        if _circ_dist(t[j], lt, n) < jp[2] or abs(t[j] - t_start[j]) > jp[4]:
            return False
        for i in range(j):
            if _circ_dist(t[j], t[i], n) < jp[3]:
                return False
        for i in range(count):
            other = True
            for u in range(near.size):
                if near[u] == i:
                    other = False
                    break
            if (other and _circ_dist(t[j], tau[i], n) < jp[3]
                    and _circ_dist(t_start[j], tau[i], n) >= jp[3]):
                return False
    return True


@njit(cache=True, error_model="numpy")
def _near_leak(s: int, tau: np.ndarray, count: int, lk: tuple, radius: float, n: int
               ) -> np.ndarray:
    """Indices (ascending) of row ``s``'s first ``count`` components within ``radius`` taps
    of its leakage."""
    lt = _leak_tau(s, lk[3], lk[4], lk[2])
    idx = np.empty(count, np.int64)
    m = 0
    for j in range(count):
        if _circ_dist(tau[j], lt, n) < radius:
            idx[m] = j
            m += 1
    return idx[:m]


@njit(cache=True, error_model="numpy")
def _leak_dot(s: int, x: float, lk: tuple, a: float, c1: complex, c2: complex, n: int,
              even: bool) -> tuple[complex, complex]:
    """⟨P_x, L⟩ and ⟨Q_x, L⟩ over all N taps, in closed form: P_x = D(· − x) the pulse at
    delay x, Q_x = ∂P_x/∂x = −D′(· − x), L = Σ_i g_i·(c1·P_{a+Δ_i} + c2·Q_{a+Δ_i}) row
    ``s``'s leakage template (delays Δ_i, gains g_i) about anchor ``a``. For the flat band
    the pulse's circular autocorrelation is the kernel itself: ⟨P_x, P_t⟩ = D(x − t),
    ⟨P_x, Q_t⟩ = −D′(x − t), ⟨Q_x, P_t⟩ = D′(x − t), ⟨Q_x, Q_t⟩ = −D″(x − t)."""
    cdl, cgn = lk[0], lk[1]
    z0 = 0j
    z1 = 0j
    for i in range(cdl.shape[1]):
        g = cgn[s, i]
        if g == 0:
            continue
        d0, d1, d2 = _kernel_point(_wrap(x - a - cdl[s, i], n), n, even)
        z0 += g * (c1 * d0 - c2 * d1)
        z1 += g * (c1 * d1 - c2 * d2)
    return z0, z1


@njit(cache=True, error_model="numpy")
def _joint_near(r: np.ndarray, s: int, lk: tuple, bases: np.ndarray, gram: np.ndarray,
                gram_inv: np.ndarray, reg: np.ndarray, tau: np.ndarray, amp: np.ndarray,
                near: np.ndarray, count: int, max_step: float, tau0: np.ndarray,
                window: int, jp: np.ndarray, sn: np.ndarray, cs: np.ndarray, par: np.ndarray
                ) -> bool:
    """Joint least-squares fit of row ``s``'s leakage and the components ``near`` (within
    a few taps of it): the model of :func:`sectormap.dsp.detect._joint_row`, the same steps
    from the same start. The leakage is held at its calibrated delay ``tau0`` (with an echo
    inside a tap its delay shift trades against the echo's delay and is not identifiable
    from the row; a board's coupling path drifts by far less than the resolution this would
    need), its gain free. For given delays the amplitudes are solved together; the
    components' delays take Gauss–Newton steps on the residual with the amplitudes
    projected out (variable projection, Kaufman's Jacobian).

    The system is tiny (1 + k unknowns, k ≤ a few) and is built without forming any
    column: the Gram matrix and every product of two model columns (pulses, their delay
    derivatives, the leakage template) in closed form from the kernel's autocorrelation
    (:func:`_leak_dot`: over all N taps, as the spectral form's products over the bins);
    the products with the residual (data minus the whole model: small) are the
    matched-filter sums over ±``window`` taps of each pulse (:func:`_window_sums`), as in
    every other fit here, and the spectral form takes the same sums. The pulse's energy
    beyond ±``window`` taps is 2/(π²·window) of it (sidelobes 1/(π·d)): 0.6 % at 32 taps,
    so the truncated products miss ~8 % of the residual's own (noise) amplitude on each
    column, and both forms miss the same. The model parts it re-fits are added back exactly
    in the products. Residual (over the fit region), leakage and components are updated
    only when the fit is kept (:func:`_joint_kept`)."""
    c1, c2, anchor = lk[3], lk[4], lk[2]
    if c1[s] == 0 or near.size == 0:
        return True
    n = r.shape[2]
    even = n % 2 == 0
    cdl, cgn = lk[0], lk[1]
    kk = near.size
    m = kk + 1  # amplitudes: the leakage's, then the components'
    a_old = anchor[s]
    o1 = c1[s]
    o2 = c2[s]
    lt0 = tau0[s]
    t_old = np.empty(kk)
    x_old = np.empty(kk, np.complex128)
    for j in range(kk):
        t_old[j] = tau[near[j]]
        x_old[j] = amp[near[j]]
    # the leakage column b1 at tau0: ⟨b1, b1⟩, ⟨b1, y⟩ (y: the residual plus the model
    # parts re-fitted here — the leakage as it is and the components `near`)
    g00 = 0j
    hy0 = 0j
    for i in range(cdl.shape[1]):
        g = cgn[s, i]
        if g == 0:
            continue
        t_i = lt0 + cdl[s, i]
        z, _ = _leak_dot(s, t_i, lk, lt0, 1.0 + 0j, 0j, n, even)
        g00 += g.conjugate() * z
        z, _ = _leak_dot(s, t_i, lk, a_old, o1, o2, n, even)
        zr, _, _ = _window_sums(r, s, t_i, window, sn, cs, par, even, _NO)
        hy0 += g.conjugate() * (z + zr)
        for j in range(kk):
            d0, _, _ = _kernel_point(_wrap(t_i - t_old[j], n), n, even)
            hy0 += g.conjugate() * d0 * x_old[j]
    g = np.empty((m, m), np.complex128)
    gs = np.empty((m, m), np.complex128)
    hy = np.empty(m, np.complex128)  # ⟨c_u, y⟩
    x = np.empty(m, np.complex128)
    qy = np.empty(kk, np.complex128)  # ⟨Q_j, y⟩
    aq = np.empty((m, kk), np.complex128)  # ⟨c_u, Q_j⟩
    w = np.empty((m, kk), np.complex128)
    col = np.empty(m, np.complex128)
    hh = np.empty((kk, kk), np.complex128)
    q = np.empty(kk, np.complex128)
    t = t_old.copy()
    t_best = t_old.copy()
    x_best = np.empty(m, np.complex128)
    best = math.inf
    it = 0
    done = False
    failed = False
    n_iter = int(jp[0])
    while True:
        g[0, 0] = g00
        hy[0] = hy0
        for j in range(kk):
            # the leakage column against the pulse at t_j and its derivative
            zp, zq = _leak_dot(s, t[j], lk, lt0, 1.0 + 0j, 0j, n, even)
            g[0, j + 1] = zp.conjugate()
            g[j + 1, 0] = zp
            aq[0, j] = zq.conjugate()
            # against the residual and the re-fitted model parts
            z0, z1, _ = _window_sums(r, s, t[j], window, sn, cs, par, even, _YES)
            lp, lq = _leak_dot(s, t[j], lk, a_old, o1, o2, n, even)
            z0 += lp
            z1 += lq
            for l2 in range(kk):
                d0, d1, _ = _kernel_point(_wrap(t[j] - t_old[l2], n), n, even)
                z0 += d0 * x_old[l2]
                z1 += d1 * x_old[l2]
            hy[j + 1] = z0
            qy[j] = z1
            for l2 in range(kk):
                d0, d1, d2 = _kernel_point(_wrap(t[j] - t[l2], n), n, even)
                g[j + 1, l2 + 1] = d0  # ⟨P_j, P_l⟩
                aq[j + 1, l2] = -d1  # ⟨P_j, Q_l⟩
                hh[j, l2] = -d2  # ⟨Q_j, Q_l⟩ (scaled by the amplitudes below)
        gs[:, :] = g
        for u in range(m):
            x[u] = hy[u]
        if not _csolve(gs, x):
            failed = True
            break
        # the iterate of least misfit is kept (a Gauss–Newton step on two components
        # under a tap apart can overshoot): |e|² = |y|² − Re⟨hy, x⟩, |y|² fixed
        cost = 0.0
        for u in range(m):
            cost -= (hy[u].conjugate() * x[u]).real
        if cost < best:
            best = cost
            for j in range(kk):
                t_best[j] = t[j]
            for u in range(m):
                x_best[u] = x[u]
        if done or it == n_iter:
            break
        # Kaufman's Jacobian J_j = P⊥·(x_j·Q_j): JᴴJ = x̄_j·x_l·(⟨Q_j, Q_l⟩ −
        # ⟨c, Q_j⟩ᴴ·G⁻¹·⟨c, Q_l⟩), Jᴴe = x̄_j·(⟨Q_j, y⟩ − Σ_u ⟨Q_j, c_u⟩·x_u)
        for l2 in range(kk):
            gs[:, :] = g
            for u in range(m):
                col[u] = aq[u, l2]
            if not _csolve(gs, col):
                failed = True
                break
            for u in range(m):
                w[u, l2] = col[u]
        if failed:
            break
        for j in range(kk):
            e = qy[j]
            for u in range(m):
                e -= aq[u, j].conjugate() * x[u]
            q[j] = (x[j + 1].conjugate() * e).real
            for l2 in range(kk):
                v = hh[j, l2]
                for u in range(m):
                    v -= aq[u, j].conjugate() * w[u, l2]
                hh[j, l2] = (x[j + 1].conjugate() * x[l2 + 1] * v).real
        if not _csolve(hh, q):
            failed = True
            break
        big = 0.0
        for j in range(kk):
            st = min(max(q[j].real, -max_step), max_step)
            t[j] += st
            big = max(big, abs(st))
        done = big < jp[1]  # one more amplitude solve at the final delays, then stop
        it += 1
    if failed and best == math.inf:  # the model as it was (the leakage at its new anchor)
        x_best[0] = o1
        for j in range(kk):
            t_best[j] = t_old[j]
            x_best[j + 1] = x_old[j]
    if not _joint_kept(t_best, t_old, lt0, n, jp, tau, count, near):
        return False
    # the residual over the fit region: the re-fitted parts as they were added back, the
    # fit subtracted
    for i in range(cdl.shape[1]):
        gi = cgn[s, i]
        if gi == 0:
            continue
        _accumulate2(r, s, reg[0], reg[1], gi * o1, -gi * o2, a_old + cdl[s, i], sn, cs,
                     par, even)
        _accumulate2(r, s, reg[0], reg[1], -gi * x_best[0], 0j, lt0 + cdl[s, i], sn, cs,
                     par, even)
    for j in range(kk):
        _move(r, s, x_old[j], t_old[j], x_best[j + 1], t_best[j], sn, cs, par, even, reg)
        tau[near[j]] = t_best[j]
        amp[near[j]] = x_best[j + 1]
    c1[s] = x_best[0]
    c2[s] = 0j
    if anchor[s] != lt0:
        anchor[s] = lt0
        _rebuild_leak_bases(bases, gram, gram_inv, s, reg, lk, sn, cs, par, even)
    return True


@njit(cache=True, error_model="numpy")
def _joint_leak(r: np.ndarray, s: int, lk: tuple, bases: np.ndarray, gram: np.ndarray,
                gram_inv: np.ndarray, reg: np.ndarray, tau: np.ndarray, amp: np.ndarray,
                near: np.ndarray, count: int, max_step: float, tau0: np.ndarray,
                window: int, jp: np.ndarray, sn: np.ndarray, cs: np.ndarray, par: np.ndarray
                ) -> None:
    """:func:`_joint_near` of the components ``near``; if that fit is not kept (two of them
    not resolvable), of the strongest of them alone (the others held as they are)."""
    if _joint_near(r, s, lk, bases, gram, gram_inv, reg, tau, amp, near, count, max_step,
                   tau0, window, jp, sn, cs, par) or near.size < 2:
        return
    best = near[0]
    for j in near:
        if abs(amp[j]) > abs(amp[best]):
            best = j
    one = np.empty(1, np.int64)
    one[0] = best
    _joint_near(r, s, lk, bases, gram, gram_inv, reg, tau, amp, one, count, max_step, tau0,
                window, jp, sn, cs, par)

@njit(cache=True, error_model="numpy")
def _leak_tau(s: int, c1: np.ndarray, c2: np.ndarray, anchor: np.ndarray) -> float:
    if c1[s] == 0:
        return anchor[s]
    return anchor[s] + (c2[s] / c1[s]).real


@njit(cache=True, error_model="numpy")
def _pick(pr: np.ndarray, ph: np.ndarray, n: int, search: np.ndarray, thr: float,
          room: int, guard: float, within: float, sep2: float, guard_taps: float,
          sidelobe: float, os_g: int, os_t: int, os_rank: int, os_alpha: float,
          out: np.ndarray, reg: np.ndarray) -> int:
    """Candidates of one CLEAN iteration of a row on the half-sample grid (cell 2k is tap
    k, 2k+1 is k + ½), from its residual ``pr`` (taps) and ``ph`` (half-sample delays)
    ``[1, 2, N]`` over the pick region: delays written to ``out``, strongest first;
    returns how many. Same rules as :func:`sectormap.dsp.detect._pick`."""
    n2 = 2 * n
    if room <= 0:
        return 0
    # the power on both grids over the pick region (the search region with the OS-CFAR
    # reach around it)
    h_start, h_len = reg[2], reg[3]
    pw = np.zeros(n2)
    for i in range(h_len):
        k = (h_start + i) % n
        pw[2 * k] = pr[0, 0, k] * pr[0, 0, k] + pr[0, 1, k] * pr[0, 1, k]
        pw[2 * k + 1] = ph[0, 0, k] * ph[0, 0, k] + ph[0, 1, k] * ph[0, 1, k]
    cand = np.empty(2 * h_len, np.int64)
    nc = 0
    pmax = 0.0
    for i in range(h_len):
        k = (h_start + i) % n
        if not search[k]:
            continue
        for c in (2 * k, 2 * k + 1):
            p = pw[c]
            if p > thr and p >= pw[c - 1] and p > pw[(c + 1) % n2]:
                cand[nc] = c
                nc += 1
                if p > pmax:
                    pmax = p
    if nc == 0:
        return 0
    floor = pmax * within
    keep = np.empty(nc, np.int64)
    nk = 0
    for i in range(nc):
        if pw[cand[i]] >= floor:
            keep[nk] = cand[i]
            nk += 1
    keep = keep[:nk]
    order = _order_desc(pw[keep])
    limit = min(nk, 4 * room)
    chosen = np.empty(room, np.int64)
    nch = 0
    for oi in range(limit):
        kk = keep[order[oi]]
        pk = pw[kk]
        if pk < floor or nch >= room:
            break
        if nch > 0 and guard == guard:  # not NaN
            dg = abs(kk * 0.5 - guard) % n
            if min(dg, n - dg) < guard_taps:
                continue
        ok = True
        envelope = 0.0
        for j in range(nch):
            d = abs(kk - chosen[j])
            d = min(d, n2 - d)
            if d < sep2:
                ok = False
                break
            envelope += pw[chosen[j]] / (PI * 0.5 * d) ** 2
        if ok and pk > sidelobe * envelope:
            chosen[nch] = kk
            nch += 1
    ref = np.empty(2 * os_t)
    npass = 0
    for j in range(nch):
        c = chosen[j]
        i = 0
        for o in range(-os_g - os_t, -os_g):
            ref[i] = pw[(c + 2 * o) % n2]
            i += 1
        for o in range(os_g + 1, os_g + 1 + os_t):
            ref[i] = pw[(c + 2 * o) % n2]
            i += 1
        kth = _kth_smallest(ref, os_rank - 1)
        if not pw[c] > os_alpha * kth:
            continue
        am = math.sqrt(pw[c - 1])
        a0 = math.sqrt(pw[c])
        ap = math.sqrt(pw[(c + 1) % n2])
        den = am - 2.0 * a0 + ap
        off = min(max(0.5 * (am - ap) / den, -0.5), 0.5) if den < 0 else 0.0
        out[npass] = 0.5 * (c + off)
        npass += 1
    return npass


@njit(cache=True, error_model="numpy")
def _refit(r: np.ndarray, s: int, tau: np.ndarray, amp: np.ndarray,
           idx: np.ndarray, jacobi: bool, window: int, sn: np.ndarray, cs: np.ndarray,
           par: np.ndarray, even: bool, max_step: float, conv: float, beta2pi: float,
           reg: np.ndarray, ctx: tuple) -> bool:
    """Re-fit components ``idx`` of row ``s`` (Jacobi among them, or Gauss–Seidel in the
    order given); returns whether any moved by more than ``conv``. ``ctx``: what
    :func:`_cover` needs besides (data, count, leakage state and bases, Gram matrices)."""
    n = r.shape[2]
    for i in range(idx.size):
        t = tau[idx[i]]
        # tested here first: the common case (inside already) passes no arrays on
        if not _covered(reg, t, t, window, n)[0]:
            _cover(r, ctx[0], s, t, t, reg, tau, amp, ctx[1], ctx[2], ctx[3], ctx[4],
                   ctx[5], ctx[6], window, sn, cs, par, even)
    m = idx.size
    t_new = np.empty(m)
    a_new = np.empty(m, np.complex128)
    moved = False
    st = np.empty(1)
    sa = np.empty(1, np.complex128)
    for i in range(m):
        j = idx[i]
        st[0] = tau[j]
        sa[0] = amp[j]
        t, a = _newton(r, s, tau[j], st, sa, window, sn, cs, par, even, max_step)
        if jacobi:
            t_new[i] = t
            a_new[i] = a
        else:
            _move(r, s, amp[j], tau[j], a, t, sn, cs, par, even, reg)
            moved |= _moved(amp[j], a, tau[j], t, conv, beta2pi)
            tau[j] = t
            amp[j] = a
    if jacobi:
        for i in range(m):
            j = idx[i]
            _move(r, s, amp[j], tau[j], a_new[i], t_new[i], sn, cs, par, even, reg)
            moved |= _moved(amp[j], a_new[i], tau[j], t_new[i], conv, beta2pi)
            tau[j] = t_new[i]
            amp[j] = a_new[i]
    return moved


@njit(cache=True, error_model="numpy")
def _circ_dist(a: float, b: float, n: int) -> float:
    d = abs(a - b) % n
    return min(d, n - d)


@njit(cache=True, error_model="numpy")
def _clean(data_t: tuple, leak_t: tuple, out_t: tuple, p_t: tuple, jp: np.ndarray
           ) -> None:
    """CLEAN of every row with the schedule of :func:`sectormap.dsp.detect.detect_echoes`
    (the compiled kernel behind :func:`clean`, which checks its arguments; see there). The
    records arrive as plain tuples of their fields in their own order and are rebuilt by
    their classes here: numba types a NamedTuple argument in Python, field by field, but a
    plain tuple in C."""
    data = KernelData(*data_t)
    leak = KernelLeakage(*leak_t)
    out = KernelOutput(*out_t)
    p = KernelParams(*p_t)
    r, h = data.taps, data.half
    c1, c2, anchor, tau0 = leak.c1, leak.c2, leak.anchor, leak.tau0
    s_rows, n = r.shape[0], r.shape[2]
    window = p.fit_window_taps
    max_step = p.max_newton_step_samples
    joint = jp[5] > 0.0  # DetectorConfig.joint_leakage
    jp_clean = jp.copy()  # the fits inside the CLEAN loop: a start for the last one
    jp_clean[0] = jp[6]
    sn, cs, par = _tables_nb(n)
    even = n % 2 == 0
    picks = np.empty(p.max_echoes)
    r0 = r.copy()  # the data: the residual outside the fit region is rebuilt from it
    h0 = h  # the half-sample grid is never updated: rebuilt over the pick region per pick
    pr = np.empty((1, 2, n))
    ph = np.empty((1, 2, n))
    bases = np.zeros((2, 2, n))  # the row's leakage bases over its fit region
    # the row's data minus its leakage change over the pick region and the tail (kept
    # for the model it was computed with: `snap`)
    dr = np.empty((1, 2, n))
    dh = np.empty((1, 2, n))
    snap = np.empty(3, np.complex128)
    # the leakage model the data were taken with, and the model as it is re-fitted
    lk = (leak.comp_delay, leak.comp_gain, anchor, c1, c2, anchor.copy(), c1.copy(),
          c2.copy())
    for s in range(s_rows):
        tau = out.tau[s]
        amp = out.amp[s]
        count = _ZERO
        active = leak.active[s]
        # the Gram matrix of the leakage bases over the fit region (set as it grows)
        gram = np.zeros((2, 2), np.complex128)
        gram_inv = np.zeros((2, 2), np.complex128)
        # reg_s[:2]: the fit region, empty until the leakage or a pick needs it; reg_s[2:]:
        # the pick region (the search region with the OS-CFAR reach around it)
        reg_s = np.empty(4, np.int64)
        reg_s[0] = 0
        reg_s[1] = 0
        reg_s[2] = p.pick_start
        reg_s[3] = p.pick_length
        ctx = (r0, count, lk, active, bases, gram, gram_inv)
        if active:
            lt = _leak_tau(s, c1, c2, anchor)
            # the fit region holds the fit windows of every template component (the joint
            # fit's products with the residual are summed there), from tau0 and the anchor
            d_lo = min(0.0, tau0[s] - lt) if joint else 0.0
            d_hi = max(0.0, tau0[s] - lt) if joint else 0.0
            for i in range(leak.comp_delay.shape[1] if joint else 0):
                if leak.comp_gain[s, i] != 0:
                    d_lo = min(d_lo, leak.comp_delay[s, i] + min(0.0, tau0[s] - lt))
                    d_hi = max(d_hi, leak.comp_delay[s, i] + max(0.0, tau0[s] - lt))
            _cover(r, r0, s, lt + d_lo, lt + d_hi, reg_s, tau, amp, count, lk, active, bases,
                   gram, gram_inv, window, sn, cs, par, even)
            _reanchor(r, s, lk, bases, gram, gram_inv, reg_s, p.reanchor_samples, sn, cs,
                      par, even)
        snap[0] = math.nan
        for it in range(p.max_echoes):
            _refresh(dr, dh, snap, r0, h0, s, reg_s, p.tail_lo, p.tail_hi, lk, sn, cs, par,
                     even)
            _materialize(r, dr, s, p.tail_lo, p.tail_hi, reg_s, tau, amp, count, lk, sn, cs,
                         par, even, _ZERO)
            sig2 = _tail_floor(r, s, p.tail_lo, p.tail_hi)
            ok = data.alive[s] and sig2 > 0 and math.isfinite(sig2)
            if not ok:
                break
            thr = p.global_alpha * sig2
            conv = p.converged_fraction * sig2
            guard = _leak_tau(s, c1, c2, anchor) if (it == 0 and active) else math.nan
            _rebuild(pr, dr, s, reg_s[2], reg_s[3], tau, amp, count, 0.0, lk, sn, cs, par,
                     even, _ZERO, _ZERO)
            _rebuild(ph, dh, s, reg_s[2], reg_s[3], tau, amp, count, 0.5, lk, sn, cs, par,
                     even, _ZERO, _ZERO)
            npk = _pick(pr, ph, n, data.search, thr, p.max_echoes - count, guard,
                        p.pick_within_fraction, p.min_separation_cells, p.leak_guard_taps,
                        p.sidelobe_margin, p.os_guard_cells, p.os_train_cells, p.os_rank,
                        p.os_alpha, picks, reg_s)
            if npk == 0:
                break
            new = np.arange(count, count + npk)
            # all picks fitted on the same residual (their pulses still in it), then all
            # subtracted; picks that share the row re-fitted against each other
            # (first amplitudes at the picks subtracted, then added back exactly in the
            # fits: the same as fitting on the residual that still holds every pick)
            p_tau = picks[:npk].copy()
            _cover(r, r0, s, p_tau.min(), p_tau.max(), reg_s, tau, amp, count, lk, active,
                   bases, gram, gram_inv, window, sn, cs, par, even)
            # what a re-fit needs to grow the fit region (the picks are in the residual's
            # model from here on)
            ctx = (r0, count + npk, lk, active, bases, gram, gram_inv)
            p_amp = np.empty(npk, np.complex128)
            for i in range(npk):
                p_amp[i], _, _ = _window_sums(r, s, p_tau[i], window, sn, cs, par, even,
                                              _NO)
            for i in range(npk):
                _add_pulse(r, s, -p_amp[i], p_tau[i], sn, cs, par, even, reg_s)
            for i in range(npk):
                t, a = _newton(r, s, p_tau[i], p_tau, p_amp, window, sn, cs, par, even,
                               max_step)
                tau[count + i] = t
                amp[count + i] = a
            for i in range(npk):
                _move(r, s, p_amp[i], p_tau[i], amp[count + i], tau[count + i], sn, cs,
                      par, even, reg_s)
            moved = True
            for _ in range(p.pick_passes - 1):
                if npk < 2 or not moved:
                    break
                moved = _refit(r, s, tau, amp, new, _YES, window, sn, cs, par, even,
                               max_step, conv, p.two_pi_beta, reg_s, ctx)
            if active:
                lt = _leak_tau(s, c1, c2, anchor)
                nn = 0
                near = np.empty(npk, np.int64)
                for i in range(npk):
                    if _circ_dist(tau[count + i], lt, n) < p.leak_coupling_taps:
                        near[nn] = count + i
                        nn += 1
                if nn:
                    near = near[:nn]
                    for _ in range(p.leak_alternations):
                        _leak_fit(r, s, lk, tau0, bases, gram, gram_inv, p.max_drift_samples,
                                  reg_s)
                        if not _refit(r, s, tau, amp, near, _YES, window, sn, cs, par,
                                      even, max_step, conv, p.two_pi_beta, reg_s, ctx):
                            break
                    _leak_fit(r, s, lk, tau0, bases, gram, gram_inv, p.max_drift_samples,
                              reg_s)
                    # jointly with the leakage, when a new component lies within
                    # leak_guard_taps of it (the spectral form's rows)
                    jn = (_near_leak(s, tau, count + npk, lk, p.leak_guard_taps, n) if joint
                          else np.empty(0, np.int64))
                    if jn.size and jn[-1] >= count:
                        _joint_leak(r, s, lk, bases, gram, gram_inv, reg_s, tau, amp, jn,
                                    count + npk, max_step, tau0, window, jp_clean, sn, cs,
                                    par)
            # earlier components within refine_radius_taps of a new one
            old = np.empty(count, np.int64)
            no = 0
            for j in range(count):
                for i in range(npk):
                    if _circ_dist(tau[j], tau[count + i], n) < p.refine_radius_taps:
                        old[no] = j
                        no += 1
                        break
            count += npk
            if no:
                old = old[:no]
                for _ in range(p.local_passes):
                    m_old = _refit(r, s, tau, amp, old, _YES, window, sn, cs, par, even,
                                   max_step, conv, p.two_pi_beta, reg_s, ctx)
                    m_new = _refit(r, s, tau, amp, new, _YES, window, sn, cs, par, even,
                                   max_step, conv, p.two_pi_beta, reg_s, ctx)
                    if not (m_old or m_new):
                        break
        conv = p.converged_fraction * sig2
        ctx = (r0, count, lk, active, bases, gram, gram_inv)
        for _ in range(p.refine_passes):
            if active:
                _leak_fit(r, s, lk, tau0, bases, gram, gram_inv, p.max_drift_samples, reg_s)
            if count == 0:
                continue
            coupled = np.zeros(count, np.bool_)
            for j in range(count):
                for i in range(count):
                    if i != j and _circ_dist(tau[j], tau[i], n) < p.refine_radius_taps:
                        coupled[j] = True
                        break
            free = np.flatnonzero(~coupled)
            _refit(r, s, tau, amp, free, _YES, window, sn, cs, par, even, max_step,
                   conv, p.two_pi_beta, reg_s, ctx)
            cpl = np.flatnonzero(coupled)
            if cpl.size:
                mag = np.empty(cpl.size)
                for i in range(cpl.size):
                    mag[i] = -abs(amp[cpl[i]])
                cpl = cpl[_order_desc(-mag)]
                _refit(r, s, tau, amp, cpl, _NO, window, sn, cs, par, even, max_step,
                       conv, p.two_pi_beta, reg_s, ctx)
        if active:
            _leak_fit(r, s, lk, tau0, bases, gram, gram_inv, p.max_drift_samples, reg_s)
            if joint:
                _joint_leak(r, s, lk, bases, gram, gram_inv, reg_s, tau, amp,
                            _near_leak(s, tau, count, lk, p.leak_guard_taps, n), count,
                            max_step, tau0, window, jp, sn, cs, par)
            if _reanchor(r, s, lk, bases, gram, gram_inv, reg_s, p.reanchor_samples, sn, cs,
                         par, even):
                # the shift was fitted on the linear model: once more at the new anchor
                _leak_fit(r, s, lk, tau0, bases, gram, gram_inv, p.max_drift_samples, reg_s)
        out.count[s] = count
        _refresh(dr, dh, snap, r0, h0, s, reg_s, p.tail_lo, p.tail_hi, lk, sn, cs, par, even)
        _materialize(r, dr, s, p.tail_lo, p.tail_hi, reg_s, tau, amp, count, lk, sn, cs, par,
                     even, _ZERO)
        out.sigma2[s] = _tail_floor(r, s, p.tail_lo, p.tail_hi)


@njit(cache=True, error_model="numpy")
def _tables_nb(n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """sin(πm/N), cos(πm/N) and (−1)^m for the offsets m = −N … N − 1, at index m + N
    (float64 ``[2N]`` each): the runs of the kernel loops read them contiguously."""
    sn = np.empty(2 * n)
    cs = np.empty(2 * n)
    par = np.empty(2 * n)
    u = PI / n
    for i in range(2 * n):
        m = i - n
        sn[i] = math.sin(u * m)
        cs[i] = math.cos(u * m)
        par[i] = 1.0 if m % 2 == 0 else -1.0
    return sn, cs, par


@njit(cache=True, error_model="numpy")
def joint_crb_flat_nb(lead_delay: np.ndarray, lead_gain: np.ndarray, tau: np.ndarray,
                      amp: np.ndarray, sigma2: float, n: int) -> np.ndarray:
    """:func:`sectormap.dsp.fit.joint_crb_flat` compiled (the same closed form, the kernel
    from :func:`_kernel_point`): σ_τ ``[k]`` (samples, ``inf`` where the information is
    singular) and, as entry k, the nuisance gain's variance."""
    even = n % 2 == 0
    k = tau.size
    c = lead_delay.size
    mc = 1 + 2 * k
    # the complex Gram matrix of the lead, the paths and their amplitude × delay derivatives
    m = np.zeros((mc, mc), np.complex128)
    for i in range(c):
        for j in range(c):
            d0, _, _ = _kernel_point(_wrap(lead_delay[i] - lead_delay[j], n), n, even)
            m[0, 0] += lead_gain[i].conjugate() * d0 * lead_gain[j]
        for j in range(k):
            d0, d1, _ = _kernel_point(_wrap(lead_delay[i] - tau[j], n), n, even)
            m[0, 1 + j] += lead_gain[i].conjugate() * d0
            m[0, 1 + k + j] -= lead_gain[i].conjugate() * d1 * amp[j]
    for i in range(k):
        for j in range(k):
            d0, d1, d2 = _kernel_point(_wrap(tau[i] - tau[j], n), n, even)
            m[1 + i, 1 + j] = d0
            m[1 + i, 1 + k + j] = -d1 * amp[j]
            m[1 + k + i, 1 + k + j] = -d2 * amp[i].conjugate() * amp[j]
    for i in range(mc):
        for j in range(i):
            m[i, j] = m[j, i].conjugate()
    # the real parameters (Re c, Im c, Re a_j, Im a_j, τ_j): column of m and factor 1 or j
    p = 2 + 3 * k
    col = np.empty(p, np.int64)
    rot = np.empty(p, np.complex128)
    col[0] = 0
    rot[0] = 1.0
    col[1] = 0
    rot[1] = 1j
    for j in range(k):
        col[2 + j] = 1 + j
        rot[2 + j] = 1.0
        col[2 + k + j] = 1 + j
        rot[2 + k + j] = 1j
        col[2 + 2 * k + j] = 1 + k + j
        rot[2 + 2 * k + j] = 1.0
    a = np.empty((p, 2 * p))
    for i in range(p):
        for j in range(p):
            a[i, j] = (2.0 / sigma2) * (rot[i].conjugate() * rot[j] * m[col[i], col[j]]).real
            a[i, p + j] = 1.0 if i == j else 0.0
    out = np.full(k + 1, np.inf)
    # Gauss–Jordan with partial pivoting
    for cc in range(p):
        piv = cc
        for i in range(cc + 1, p):
            if abs(a[i, cc]) > abs(a[piv, cc]):
                piv = i
        if a[piv, cc] == 0.0:
            return out
        if piv != cc:
            for j in range(2 * p):
                t = a[cc, j]
                a[cc, j] = a[piv, j]
                a[piv, j] = t
        f = 1.0 / a[cc, cc]
        for j in range(2 * p):
            a[cc, j] *= f
        for i in range(p):
            if i != cc and a[i, cc] != 0.0:
                g = a[i, cc]
                for j in range(2 * p):
                    a[i, j] -= g * a[cc, j]
    for i in range(p):
        d = a[i, p + i]
        if not (math.isfinite(d) and d > 0.0):
            return out
    for j in range(k):
        out[j] = math.sqrt(a[2 + 2 * k + j, p + 2 + 2 * k + j])
    out[k] = a[0, p] + a[1, p + 1]
    return out
