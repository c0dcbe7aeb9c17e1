"""Calibration of one node: full-duplex leakage templates, system delay and system gain.

(a) **Leakage.** Each sector's TX→RX coupling is measured in a calibration capture as a
short template: the CLEAN components of the calibration CIR within
:data:`LEAKAGE_WINDOW_S` of its strongest peak (the capture must be taken with no
reflector stronger than the leakage), fitted to convergence on the calibration spectrum
(:func:`_polish_template`: the detector's CLEAN stops at the noise, a 110 dB leakage's delay
10–20× its Cramér–Rao bound off). Every sweep, the template's complex gain ``a`` and
fractional delay shift ``δ`` are re-fitted to follow drift, and ``a·Q(f)·e^{−j2πf(τ₀+δ)}``
is subtracted coherently (:meth:`Calibration.apply`). The fit there is one linearised
least-squares step with precomputed bases (cheap, exact to O(δ²)); the echo detector then
re-fits the leakage jointly with the echoes (exact Newton steps), which is what takes the
residue to the noise floor when a wall is within 1/B of the leakage.

(b) **System delay.** ``system_delay_s`` is the fixed pipeline delay (converters, filters,
cables) removed from every CIR so that an RTT is the over-the-air round trip. Measured by
loopback (the leakage path itself, whose own delay ``loopback_delay_s`` is a property of
the board), or by a known reflector (an echo of known RTT in a given sector).

(c) **System gain.** The complex amplitude, in ADC full-scale units per unit sequence
amplitude, of a path of power gain 1 (0 dB) relative to the TX power. With it, ``|tap|**2``
is the power gain relative to TX power. Without it (``gain_calibrated: false``, gain 1)
taps stay in full-scale units.

(d) **Radio settings.** The RX gain (dB) and TX power (dBm) the calibration was measured
at. The leakage templates and the system gain are amplitudes at those settings: at another
gain or power every sweep's leakage fit leaves the template's gain ratio limits and every
echo is flagged, so a session at other settings is refused.

File format (JSON, UTF-8; ``schema`` ``"sectormap.dsp.calibration"``, ``version`` 2)::

    {"schema": "sectormap.dsp.calibration", "version": 2, "created_utc": "…",
     "device": "<serial or args string>", "sample_rate_hz": 1e8,
     "rx_gain_db": 10.0, "tx_power_dbm": 10.0,
     "sequence": {<SequenceSpec.to_dict()>}, "taper": "none",
     "system_delay_s": 4.73e-08, "system_delay_method": "loopback",
     "loopback_delay_s": 3e-10,
     "system_gain": {"re": …, "im": …}, "gain_calibrated": true,
     "leakage": [{"sector": 0, "components": [{"delay_s": 3e-10, "re": …, "im": …}, …]},
                 …]}

``delay_s`` of a component is its delay after the system delay is removed; its
``re``/``im`` the complex amplitude in the calibrated tap units at calibration time.
``rx_gain_db`` / ``tx_power_dbm`` are ``null`` when the radio settings were not known to
the measurement. A file of a newer version, or made for another sample rate, sequence,
taper, device, RX gain or TX power, is refused with a :class:`CalibrationError` naming both
values. A version-1 file (written before the radio settings were recorded) is read with
both unknown; a session accepts it with a logged warning that they cannot be checked.
"""

from __future__ import annotations

import datetime as _dt
import json
import logging
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import scipy.fft as sfft

from sectormap.dsp.correlate import (
    Correlator,
    make_correlator,
    noise_power_from_tail,
    stack_averages,
)
from sectormap.dsp.detect import DetectorConfig, detect_echoes
from sectormap.dsp.errors import CalibrationError, CaptureFormatError
from sectormap.dsp.fit import phase_ramp
from sectormap.dsp.leakage import LeakageModel
from sectormap.dsp.sequences import SequenceSpec
from sectormap.dsp.types import CIR
from sectormap.firmware_iface import base as k
from sectormap.firmware_iface.base import Capture, ConfigError

log = logging.getLogger(__name__)

CALIBRATION_SCHEMA = "sectormap.dsp.calibration"
CALIBRATION_VERSION = 2  # 2: rx_gain_db and tx_power_dbm recorded (1: not recorded)
LEAKAGE_WINDOW_S = 2e-9  # leakage components: within this of the strongest peak (cm paths)
# A sweep's re-fitted leakage gain outside this ratio of the template's says the capture
# does not carry the calibrated sequence (or the RF path changed): the sector is flagged.
LEAKAGE_GAIN_RATIO_LIMITS = (0.25, 4.0)
RATE_TOLERANCE = 1e-9  # relative: sample rates must match to this
RADIO_DB_TOLERANCE = 1e-6  # dB: RX gain and TX power must match to this


@dataclass(frozen=True)
class LeakageTemplate:
    """Leakage of one sector: components at ``delays_s`` (system delay removed) with
    complex amplitudes ``gains`` in calibrated tap units, as measured."""

    sector: int
    delays_s: tuple[float, ...]
    gains: tuple[complex, ...]


@dataclass(frozen=True)
class Calibration:
    """A node's calibration (see module doc). Build with :func:`measure_calibration`, store
    with :meth:`save`, read with :func:`load_calibration`."""

    device: str
    sample_rate_hz: float
    sequence: SequenceSpec
    taper: str = "none"
    system_delay_s: float = 0.0
    system_delay_method: str = "given"
    loopback_delay_s: float = 0.0
    system_gain: complex = 1.0
    gain_calibrated: bool = False
    leakage: tuple[LeakageTemplate, ...] = ()
    rx_gain_db: float | None = None  # RX gain at calibration time (None: unknown)
    tx_power_dbm: float | None = None  # TX power at calibration time (None: unknown)
    created_utc: str = ""
    version: int = CALIBRATION_VERSION
    _cache: dict = field(default_factory=dict, repr=False, compare=False, hash=False)

    # --- checks --------------------------------------------------------------------------
    def check(self, *, sample_rate_hz: float | None = None,
              sequence: SequenceSpec | None = None, device: str | None = None,
              taper: str | None = None, rx_gain_db: float | None = None,
              tx_power_dbm: float | None = None) -> None:
        """Raise :class:`CalibrationError` if this calibration was made for other settings
        (each given setting is checked; an RX gain or TX power the calibration does not
        record is accepted with a logged warning)."""
        if sample_rate_hz is not None and abs(sample_rate_hz - self.sample_rate_hz) > \
                RATE_TOLERANCE * self.sample_rate_hz:
            raise CalibrationError(f"calibration was made at sample rate {self.sample_rate_hz:g}"
                                   f" Hz, the captures are at {sample_rate_hz:g} Hz")
        if sequence is not None and sequence != self.sequence:
            raise CalibrationError(f"calibration was made for sequence "
                                   f"{self.sequence.to_dict()}, the session uses "
                                   f"{sequence.to_dict()}")
        if device is not None and self.device and device != self.device:
            raise CalibrationError(f"calibration was made for device {self.device!r}, not "
                                   f"{device!r}")
        if taper is not None and taper != self.taper:
            raise CalibrationError(f"calibration was made with taper {self.taper!r}, not "
                                   f"{taper!r}")
        for what, unit, made, used in (("RX gain", "dB", self.rx_gain_db, rx_gain_db),
                                       ("TX power", "dBm", self.tx_power_dbm, tx_power_dbm)):
            if used is None:
                continue
            if made is None:
                log.warning("calibration of device %r does not record the %s it was made at "
                            "(version %d file): it cannot be checked against the session's "
                            "%g %s", self.device, what, self.version, used, unit)
            elif abs(float(used) - made) > RADIO_DB_TOLERANCE:
                raise CalibrationError(f"calibration was made at {what} {made:g} {unit}, the "
                                       f"session uses {float(used):g} {unit}")

    # --- use -----------------------------------------------------------------------------
    def correlator(self) -> Correlator:
        """The correlator with this calibration's delay and gain (cached)."""
        c = self._cache.get("correlator")
        if c is None:
            c = make_correlator(self.sequence, self.sample_rate_hz, taper=self.taper,
                                system_delay_s=self.system_delay_s,
                                system_gain=self.system_gain)
            self._cache["correlator"] = c
        return c

    def template(self, sector: int) -> LeakageTemplate | None:
        for t in self.leakage:
            if t.sector == sector:
                return t
        return None

    def leakage_model(self, sectors: tuple[int, ...]) -> LeakageModel:
        """The leakage templates of ``sectors`` as a fit model (bases cached per tuple;
        a fresh copy every call)."""
        key = ("leak", sectors)
        m = self._cache.get(key)
        if m is None:
            m = _leak_template_model(self, sectors)
            self._cache[key] = m
        return m.copy()

    def apply(self, spectrum: np.ndarray, sectors: tuple[int, ...], *,
              model: LeakageModel | None = None
              ) -> tuple[np.ndarray, LeakageModel | None, np.ndarray]:
        """Subtract the re-fitted leakage from CIR spectra ``[S, N]`` (complex64 or
        complex128, modified in place and returned) of ``sectors``. ``model``: a fresh
        ``leakage_model(sectors)`` taken earlier (it is fitted in place), else one is taken.

        Returns (spectra, the fitted :class:`LeakageModel` — what was subtracted — for the
        detector's joint fit, or None without templates; bool ``[S]``: sectors whose
        leakage gain left :data:`LEAKAGE_GAIN_RATIO_LIMITS` of the template's).
        """
        if not self.leakage:
            return spectrum, None, np.zeros(len(sectors), bool)
        sectors = tuple(sectors)
        if model is None:
            model = self.leakage_model(sectors)
        amp0 = model.c1.copy()
        model.c1[:] = 0.0
        model.fit_subtract(spectrum, np.arange(len(sectors)))
        ratio = np.abs(model.c1) / np.abs(amp0)
        lo, hi = LEAKAGE_GAIN_RATIO_LIMITS
        misfit = ~((ratio >= lo) & (ratio <= hi))
        return spectrum, model, misfit

    # --- file ----------------------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        g = complex(self.system_gain)
        return {
            "schema": CALIBRATION_SCHEMA, "version": self.version,
            "created_utc": self.created_utc, "device": self.device,
            "sample_rate_hz": self.sample_rate_hz,
            "rx_gain_db": self.rx_gain_db, "tx_power_dbm": self.tx_power_dbm,
            "sequence": self.sequence.to_dict(),
            "taper": self.taper, "system_delay_s": self.system_delay_s,
            "system_delay_method": self.system_delay_method,
            "loopback_delay_s": self.loopback_delay_s,
            "system_gain": {"re": g.real, "im": g.imag},
            "gain_calibrated": self.gain_calibrated,
            "leakage": [{"sector": t.sector,
                         "components": [{"delay_s": d, "re": complex(a).real,
                                         "im": complex(a).imag}
                                        for d, a in zip(t.delays_s, t.gains, strict=True)]}
                        for t in self.leakage],
        }

    @classmethod
    def from_dict(cls, d: Any) -> Calibration:
        """Inverse of :meth:`to_dict`; CalibrationError naming the bad field."""
        if not isinstance(d, dict):
            raise CalibrationError(f"calibration must be a JSON object, got {type(d).__name__}")
        if d.get("schema") != CALIBRATION_SCHEMA:
            raise CalibrationError(f"not a calibration file: schema {d.get('schema')!r}, "
                                   f"expected {CALIBRATION_SCHEMA!r}")
        version = d.get("version")
        if not isinstance(version, int) or version < 1 or version > CALIBRATION_VERSION:
            raise CalibrationError(f"calibration version {version!r} is not supported (this "
                                   f"software reads versions 1..{CALIBRATION_VERSION})")
        try:
            seq = SequenceSpec.from_dict(d["sequence"])
            gain = complex(float(d["system_gain"]["re"]), float(d["system_gain"]["im"]))
            leak = tuple(
                LeakageTemplate(int(t["sector"]),
                                tuple(float(c["delay_s"]) for c in t["components"]),
                                tuple(complex(float(c["re"]), float(c["im"]))
                                      for c in t["components"]))
                for t in d.get("leakage", []))
            # version 1 predates the radio settings: unknown; version 2 names them (or null)
            radio = {name: (None if version < 2 or d[name] is None else float(d[name]))
                     for name in ("rx_gain_db", "tx_power_dbm")}
            cal = cls(device=str(d.get("device", "")), sample_rate_hz=float(d["sample_rate_hz"]),
                      sequence=seq, taper=str(d.get("taper", "none")),
                      system_delay_s=float(d["system_delay_s"]),
                      system_delay_method=str(d.get("system_delay_method", "given")),
                      loopback_delay_s=float(d.get("loopback_delay_s", 0.0)),
                      system_gain=gain, gain_calibrated=bool(d.get("gain_calibrated", False)),
                      leakage=leak, created_utc=str(d.get("created_utc", "")), version=version,
                      **radio)
        except (KeyError, TypeError, ValueError) as exc:
            raise CalibrationError(f"calibration field missing or invalid: {exc!r}") from exc
        cal._validate()
        return cal

    def _validate(self) -> None:
        vals = [self.sample_rate_hz, self.system_delay_s, self.system_gain.real,
                self.system_gain.imag]
        vals += [x for t in self.leakage for x in t.delays_s]
        vals += [v for t in self.leakage for g in t.gains for v in (g.real, g.imag)]
        vals += [v for v in (self.rx_gain_db, self.tx_power_dbm) if v is not None]
        if not all(math.isfinite(v) for v in vals):
            raise CalibrationError("calibration holds a non-finite number")
        if self.sample_rate_hz <= 0 or abs(self.system_gain) == 0:
            raise CalibrationError(f"calibration sample rate {self.sample_rate_hz!r} and system "
                                   f"gain {self.system_gain!r} must be non-zero")
        try:
            make_correlator(self.sequence, self.sample_rate_hz, taper=self.taper)
        except ConfigError as exc:
            raise CalibrationError(f"calibration taper or sequence invalid: {exc}") from exc
        sectors = [t.sector for t in self.leakage]
        if len(set(sectors)) != len(sectors):
            raise CalibrationError(f"calibration lists a sector twice: {sectors}")
        for t in self.leakage:
            if not t.delays_s:
                raise CalibrationError(f"leakage template of sector {t.sector} is empty")

    def save(self, path: str | Path) -> None:
        """Write the calibration file (JSON)."""
        p = Path(path)
        try:
            p.write_text(json.dumps(self.to_dict(), indent=1) + "\n", encoding="utf-8")
        except OSError as exc:
            raise CalibrationError(f"cannot write calibration file {p}: {exc.strerror}") from exc


def load_calibration(path: str | Path) -> Calibration:
    """Read a calibration file; CalibrationError if unreadable, malformed or unsupported."""
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except OSError as exc:
        raise CalibrationError(f"cannot read calibration file {p}: {exc.strerror}") from exc
    try:
        d = json.loads(text)
    except json.JSONDecodeError as exc:
        raise CalibrationError(f"calibration file {p} is not JSON: {exc}") from exc
    return Calibration.from_dict(d)


load = load_calibration


def _leak_template_model(cal: Calibration, sectors: tuple[int, ...]) -> LeakageModel:
    """The calibration's leakage of ``sectors`` as a :class:`LeakageModel` anchored at the
    template delays, coefficients = the calibrated amplitudes."""
    corr = cal.correlator()
    n, fs = corr.n, cal.sample_rate_hz
    s_rows = len(sectors)
    shape = np.zeros((s_rows, n), np.complex128)
    tau0 = np.zeros(s_rows)
    amp0 = np.zeros(s_rows, np.complex128)
    width = max(len(t.delays_s) for t in cal.leakage)
    comp_delay = np.zeros((s_rows, width))
    comp_gain = np.zeros((s_rows, width), np.complex128)
    for i, s in enumerate(sectors):
        t = cal.template(s)
        if t is None:
            raise CalibrationError(f"calibration has no leakage template for sector {s} "
                                   f"(it covers sectors {[x.sector for x in cal.leakage]})")
        d = np.array(t.delays_s) * fs
        g = np.array(t.gains, np.complex128)
        ref = int(np.argmax(np.abs(g)))
        rel = (g / g[ref])[:, None] * np.conj(phase_ramp(d - d[ref], n))
        shape[i] = corr.pulse * rel.sum(axis=0)
        tau0[i], amp0[i] = d[ref], g[ref]
        comp_delay[i, :d.size], comp_gain[i, :d.size] = d - d[ref], g / g[ref]
    return LeakageModel.build(shape, tau0, np.ones(s_rows, bool), c1=amp0,
                              components=(comp_delay, comp_gain))


POLISH_ITERATIONS = 20  # Gauss–Newton steps of the template fit (converges in 2–4)


def _polish_template(spectrum: np.ndarray, pulse: np.ndarray, delays: np.ndarray,
                     gains: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The leakage components of one sector (``delays`` in samples, complex ``gains``)
    fitted to convergence on the calibration spectrum ``[N]`` over every bin: the ML fit
    of those paths in white noise (variable projection: the gains solved jointly for given
    delays, Gauss–Newton steps on the delays). The detector stops its Newton steps once a
    step moves a component by less than the noise, which leaves a ~110 dB leakage's delay
    10–20 × its Cramér–Rao bound off (10⁻⁵ samples); every sweep's leakage fit takes the
    template's delay as given, so that error would stand 20 dB above the noise. Returned
    unchanged if the fit is singular (components merged) or does not improve the residual."""
    n = spectrum.size
    f = np.fft.fftfreq(n)
    y = np.asarray(spectrum, np.complex128)
    d = np.array(delays, np.float64)
    best = (d.copy(), np.array(gains, np.complex128), np.inf)
    for _ in range(POLISH_ITERATIONS + 1):
        cols = pulse[None, :] * np.exp(-2j * np.pi * f[None, :] * d[:, None])  # [C, N]
        dcols = -2j * np.pi * f[None, :] * cols
        g = np.einsum("cn,dn->cd", cols.conj(), cols)
        try:
            x = np.linalg.solve(g, np.einsum("cn,n->c", cols.conj(), y))
        except np.linalg.LinAlgError:
            break
        e = y - np.einsum("c,cn->n", x, cols)
        cost = float(np.vdot(e, e).real)
        if not cost < best[2]:
            break
        best = (d.copy(), x, cost)
        jac = x[:, None] * dcols
        w = np.linalg.solve(g, np.einsum("cn,jn->cj", cols.conj(), jac))
        jac = jac - np.einsum("cj,cn->jn", w, cols)
        h = np.einsum("jn,ln->jl", jac.conj(), jac).real
        try:
            step = np.linalg.solve(h, np.einsum("jn,n->j", jac.conj(), e).real)
        except np.linalg.LinAlgError:
            break
        d = d + np.clip(step, -0.25, 0.25)
        if np.max(np.abs(step)) < 1e-10:
            cols = pulse[None, :] * np.exp(-2j * np.pi * f[None, :] * d[:, None])
            x = np.linalg.solve(np.einsum("cn,dn->cd", cols.conj(), cols),
                                np.einsum("cn,n->c", cols.conj(), y))
            e = y - np.einsum("c,cn->n", x, cols)
            if float(np.vdot(e, e).real) < best[2]:
                best = (d.copy(), x, 0.0)
            break
    return best[0], best[1]


def measure_calibration(sweeps: Sequence[Sequence[Capture]], sequence: SequenceSpec, *,
                        device: str = "", taper: str = "none",
                        loopback_delay_s: float | None = k.DEFAULT_LEAKAGE_DELAY_S,
                        reflector: tuple[int, float] | None = None,
                        system_delay_s: float | None = None,
                        system_gain: complex | None = None,
                        rx_gain_db: float | None = None, tx_power_dbm: float | None = None,
                        detector: DetectorConfig | None = None) -> Calibration:
    """Measure a calibration from one or more calibration sweeps (lists of captures, each
    sector at most once per sweep; every sweep's dwell of a sector is averaged).

    System delay: given (``system_delay_s``), by a known reflector (``reflector`` =
    (sector, true RTT in s): the strongest non-leakage echo of that sector), or by loopback
    (default: the leakage path itself has delay ``loopback_delay_s``). ``system_gain``:
    complex amplitude in ADC full-scale units of a 0 dB path (None: uncalibrated, 1).
    ``rx_gain_db`` / ``tx_power_dbm``: the radio's settings during the sweeps (recorded and
    checked against a session; None: unknown).
    """
    if not sweeps or not all(sweeps):
        raise CalibrationError("calibration needs at least one sweep of captures")
    first = sweeps[0][0]
    fs = float(first.sample_rate_hz)
    n = sequence.length
    by_sector: dict[int, list[np.ndarray]] = {}
    for sweep in sweeps:
        for cap in sweep:
            if abs(cap.sample_rate_hz - fs) > RATE_TOLERANCE * fs:
                raise CalibrationError(f"calibration captures mix sample rates {fs:g} and "
                                       f"{cap.sample_rate_hz:g} Hz")
            if cap.period_length != n:
                raise CaptureFormatError(f"capture {cap.capture_id}: period_length "
                                         f"{cap.period_length} does not match the sequence "
                                         f"length {n}")
            y, _, _ = stack_averages([cap], n)
            by_sector.setdefault(cap.sector, []).append(y[0])
    sectors = tuple(sorted(by_sector))
    y = np.stack([np.mean(by_sector[s], axis=0) for s in sectors])
    gain = complex(system_gain) if system_gain is not None else 1.0 + 0j
    raw = make_correlator(sequence, fs, taper=taper, system_delay_s=0.0, system_gain=gain)
    spec = sfft.fft(y, axis=-1) * raw.reference
    taps = sfft.ifft(spec, axis=-1)
    noise = noise_power_from_tail(taps)
    if np.any(noise <= 0):
        raise CalibrationError("calibration capture has no noise floor (all-zero samples?)")
    cir = CIR(node_id=first.node_id, sweep_id=first.sweep_id, sectors=sectors,
              sample_rate_hz=fs, taps=taps.astype(np.complex64), delay_s=np.arange(n) / fs,
              noise_power=noise, flags=tuple(0 for _ in sectors))
    det = detector or DetectorConfig(max_echoes=12, negative_taps=0)
    found, _ = detect_echoes(cir, raw.pulse, config=det, spectrum=spec)
    templates_raw: list[tuple[int, np.ndarray, np.ndarray]] = []
    for s, se in zip(sectors, found, strict=True):
        if not se.echoes:
            raise CalibrationError(f"no leakage found in the calibration capture of sector {s}")
        strongest = max(se.echoes, key=lambda e: abs(e.amplitude))
        comps = [e for e in se.echoes if abs(e.rtt_s - strongest.rtt_s) <= LEAKAGE_WINDOW_S]
        templates_raw.append((s, np.array([e.rtt_s for e in comps]),
                              np.array([e.amplitude for e in comps])))
    templates_raw = [(s, *_polish_template(spec[sectors.index(s)], raw.pulse, dl * fs, al))
                     for s, dl, al in templates_raw]
    templates_raw = [(s, dl / fs, al) for s, dl, al in templates_raw]
    leak_delays_raw = np.array([t[1][np.argmax(np.abs(t[2]))] for t in templates_raw])
    if system_delay_s is not None:
        sys_delay, method = float(system_delay_s), "given"
    elif reflector is not None:
        r_sector, r_rtt = reflector
        if r_sector not in sectors:
            raise CalibrationError(f"reflector sector {r_sector} is not in the calibration "
                                   f"sweeps (sectors {list(sectors)})")
        se = found[sectors.index(r_sector)]
        leak_t = leak_delays_raw[sectors.index(r_sector)]
        echoes = [e for e in se.echoes if abs(e.rtt_s - leak_t) > LEAKAGE_WINDOW_S]
        if not echoes:
            raise CalibrationError(f"no reflector echo found in sector {r_sector}")
        best = max(echoes, key=lambda e: abs(e.amplitude))
        sys_delay, method = best.rtt_s - float(r_rtt), "reflector"
    else:
        if loopback_delay_s is None:
            raise CalibrationError("give system_delay_s, reflector or loopback_delay_s")
        sys_delay = float(np.median(leak_delays_raw)) - float(loopback_delay_s)
        method = "loopback"
    spread = float(np.ptp(leak_delays_raw))
    if spread > 1.0 / fs:
        log.warning("leakage delays differ by %.3g ns between sectors", spread * 1e9)
    templates = tuple(LeakageTemplate(s, tuple(float(d - sys_delay) for d in dl),
                                      tuple(complex(a) for a in al))
                      for s, dl, al in templates_raw)
    # re-reference the amplitudes to the calibrated CIR (the system-delay ramp is a pure
    # delay, so amplitudes at the shifted delays are unchanged)
    return Calibration(device=device, sample_rate_hz=fs, sequence=sequence, taper=taper,
                       system_delay_s=sys_delay, system_delay_method=method,
                       loopback_delay_s=float(loopback_delay_s or 0.0), system_gain=gain,
                       gain_calibrated=system_gain is not None, leakage=templates,
                       rx_gain_db=None if rx_gain_db is None else float(rx_gain_db),
                       tx_power_dbm=None if tx_power_dbm is None else float(tx_power_dbm),
                       created_utc=_dt.datetime.now(_dt.UTC).isoformat(timespec="seconds"))
