"""One sweep of captures → calibrated CIRs → echoes: the path used live and in replay.

:func:`process_sweep` is a pure function of its inputs: the same captures, sequence and
calibration give bit-for-bit the same CIR and echoes (single-threaded FFTs, no random
state), so a recording can be re-processed exactly.
"""

from __future__ import annotations

import dataclasses
from functools import lru_cache

import numpy as np
import scipy.fft as sfft

from sectormap.dsp.calibration import Calibration
from sectormap.dsp.correlate import (
    FFT_WORKERS,
    Correlator,
    _check_same_sweep,
    make_cir,
    make_correlator,
    noise_power_from_tail,
    stack_sums,
)
from sectormap.dsp.detect import DetectorConfig, detect_echoes
from sectormap.dsp.errors import CalibrationError, CaptureFormatError
from sectormap.dsp.leakage import LeakageModel
from sectormap.dsp.sequences import SequenceSpec
from sectormap.dsp.types import CIR, EchoFlags, SectorEchoes
from sectormap.firmware_iface.base import Capture


@dataclasses.dataclass(frozen=True)
class CalibratedSweep:
    """Intermediate result of :func:`calibrated_cirs`: the CIR, its spectrum
    (complex128 ``[S, N]``), the leakage model fitted to it and the per-sector misfit flags."""

    cir: CIR
    spectrum: np.ndarray
    correlator: Correlator
    leakage: LeakageModel | None
    leakage_misfit: np.ndarray


@lru_cache(maxsize=16)
def _plain_correlator(sequence: SequenceSpec, sample_rate_hz: float, taper: str) -> Correlator:
    return make_correlator(sequence, sample_rate_hz, taper=taper)


def calibrated_cirs(captures: list[Capture], sequence: SequenceSpec,
                    calibration: Calibration | None = None, *, taper: str = "none",
                    check_clipping: bool = True) -> CalibratedSweep:
    """Captures of one sweep → CIR ``[len(captures), N]`` with the leakage removed (one
    linearised re-fit per sector), system delay and gain applied when ``calibration`` is
    given. ``taper`` is used only without a calibration (a calibration fixes its own)."""
    if not captures:
        raise CaptureFormatError("no captures in the sweep")
    if sequence.length != captures[0].period_length:
        raise CaptureFormatError(f"the sequence has length {sequence.length}, capture "
                                 f"{captures[0].capture_id} has period_length "
                                 f"{captures[0].period_length}")
    if calibration is not None:
        calibration.check(sample_rate_hz=captures[0].sample_rate_hz, sequence=sequence)
        corr = calibration.correlator()
    else:
        corr = _plain_correlator(sequence, float(captures[0].sample_rate_hz), taper)
    _check_same_sweep(captures, corr)
    sectors = tuple(c.sector for c in captures)
    leak_model = None
    if calibration is not None and calibration.leakage:
        try:  # taken before the period sums stream the captures through the cache
            leak_model = calibration.leakage_model(sectors)
        except CalibrationError:
            leak_model = None  # apply() raises it, after the captures have been checked
    sums, scale, _clipped, flags = stack_sums(captures, corr.n, check_clipping=check_clipping,
                                              refuse_zero=True)
    if sums.dtype == np.complex64:
        # complex64 sums are exact integers: the FFT works on them in place and the average's
        # 1/(periods · full_scale) rides on the reference
        spec = sfft.fft(sums, axis=-1, workers=FFT_WORKERS, overwrite_x=True)
        if scale.min() == scale.max():
            spec *= corr.reference64_scaled(scale[0])
        else:
            spec *= scale.astype(np.float32)[:, None]
            spec *= corr.reference64
    else:
        spec = sfft.fft(sums * scale[:, None], axis=-1, workers=FFT_WORKERS)
        spec *= corr.reference
    leak = None
    misfit = np.zeros(len(captures), bool)
    if calibration is not None:
        spec, leak, misfit = calibration.apply(spec, sectors, model=leak_model)
    taps = sfft.ifft(spec, axis=-1, workers=FFT_WORKERS)
    return CalibratedSweep(make_cir(captures, corr, taps, flags), spec, corr, leak, misfit)


def process_sweep(captures: list[Capture], sequence: SequenceSpec,
                  calibration: Calibration | None = None, *,
                  detector: DetectorConfig | None = None, taper: str = "none",
                  check_clipping: bool = True) -> tuple[CIR, list[SectorEchoes]]:
    """Captures of one sweep → (CIR ``[sectors, N]`` complex64, echoes of every sector).

    With a calibration the leakage is fitted jointly with the echoes and the returned CIR
    holds the taps with that final leakage estimate removed. Sectors whose leakage did not
    match the calibration are flagged ``LEAKAGE_MISFIT | BAD_CAPTURE``.
    """
    cs = calibrated_cirs(captures, sequence, calibration, taper=taper,
                         check_clipping=check_clipping)
    echoes, leak_final = detect_echoes(cs.cir, cs.correlator.pulse, config=detector,
                                       leakage=cs.leakage, spectrum=cs.spectrum)
    cir = cs.cir
    if cs.leakage is not None and leak_final is not None:
        corrected = cs.spectrum.astype(np.complex128)
        corrected += cs.leakage.spectra() - leak_final.spectra()
        taps = sfft.ifft(corrected, axis=-1, workers=FFT_WORKERS)
        taps64 = np.ascontiguousarray(taps, dtype=np.complex64)
        cir = dataclasses.replace(cir, taps=taps64,
                                  noise_power=noise_power_from_tail(taps64).astype(np.float64))
    if cs.leakage_misfit.any():
        echoes = [_flag(se, EchoFlags.LEAKAGE_MISFIT | EchoFlags.BAD_CAPTURE) if bad else se
                  for se, bad in zip(echoes, cs.leakage_misfit, strict=True)]
    return cir, echoes


def _flag(se: SectorEchoes, flag: EchoFlags) -> SectorEchoes:
    return dataclasses.replace(
        se, flags=se.flags | flag,
        echoes=tuple(dataclasses.replace(e, flags=e.flags | flag) for e in se.echoes))
