"""Values the DSP layer hands on: CIRs and echoes. Frozen, with documented shapes and units."""

from __future__ import annotations

import enum
from dataclasses import dataclass, field

import numpy as np

from sectormap.firmware_iface.base import SPEED_OF_LIGHT_M_S


class EchoFlags(enum.IntFlag):
    """Conditions of one detected echo or of a sector's echo list."""

    NONE = 0
    ZERO_DELAY_MAX = 1 << 0  # the sector's maximum energy is at 0 ns (paper's corner test)
    CLIPPED = 1 << 1  # capture clipped at the ADC
    LOW_SNR = 1 << 2  # below the reporting SNR
    UNRESOLVED = 1 << 3  # closer than 1/B to a stronger echo; estimate less reliable
    FIRST_PATH = 1 << 4  # earliest echo above threshold
    STRONGEST = 1 << 5  # strongest echo of the sector
    BAD_CAPTURE = 1 << 6  # the capture behind it was flagged (gap, overflow, …)
    LEAKAGE_MISFIT = 1 << 7  # leakage re-fit far from the calibration: another sequence in
    #                          the capture than the one processed, or the RF path changed
    LEAKAGE_OVERLAP = 1 << 8  # within one tap (the pulse's main lobe) of the leakage: fitted
    #                           jointly with it, σ the joint Cramér–Rao bound (leakage gain,
    #                           echo amplitude and delay), which grows fast as it nears 0


@dataclass(frozen=True)
class CIR:
    """Channel impulse responses of one sweep of one node.

    ``taps``: complex64, shape ``[len(sectors), n_delay]``. With a calibration: leakage
    removed, system delay taken out and normalised by the calibrated system gain so that
    ``|taps|**2`` is the path power gain relative to the TX power (dimensionless, 1.0 =
    0 dB). Without one: in ADC full scale per unit sequence amplitude, system delay still
    in (see ``docs/dsp.md``). ``delay_s``: float64, shape ``[n_delay]``, the round-trip
    delay of each tap in seconds (circular: taps near ``n_delay`` are small negative
    delays).
    """

    node_id: int
    sweep_id: int
    sectors: tuple[int, ...]
    sample_rate_hz: float
    taps: np.ndarray = field(repr=False)
    delay_s: np.ndarray = field(repr=False)
    noise_power: np.ndarray = field(repr=False)  # per sector, same units as |taps|**2
    flags: tuple[int, ...] = ()  # per sector, CaptureFlags of the capture behind each row

    @property
    def range_m(self) -> np.ndarray:
        """One-way range of each tap (c·delay/2) in metres, shape ``[n_delay]``."""
        return self.delay_s * SPEED_OF_LIGHT_M_S / 2.0


@dataclass(frozen=True)
class Echo:
    """One echo in one sector's CIR.

    ``rtt_s`` is the over-the-air round trip in seconds, ``sigma_s`` its 1-σ uncertainty,
    ``snr_db`` the post-correlation peak SNR, ``amplitude`` the complex tap amplitude at the
    estimated delay (√ of the power gain relative to TX power).
    """

    sector: int
    rtt_s: float
    sigma_s: float
    snr_db: float
    amplitude: complex
    flags: EchoFlags = EchoFlags.NONE

    @property
    def range_m(self) -> float:
        return self.rtt_s * SPEED_OF_LIGHT_M_S / 2.0


@dataclass(frozen=True)
class SectorEchoes:
    """Every echo detected in one sector of one sweep, sorted by ``rtt_s``."""

    node_id: int
    sweep_id: int
    sector: int
    echoes: tuple[Echo, ...]
    noise_floor_db: float  # noise power per tap, dB relative to TX power
    flags: EchoFlags = EchoFlags.NONE
