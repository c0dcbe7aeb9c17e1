"""The shared vocabulary of every stage: constants, the error root, radio settings, captures.

This is the one base module of sectormap; it imports numpy only, so every layer (driver,
DSP, estimator, tools) can use it without pulling in another stage.

* **Constants**: physical constants and the radio defaults, the one home of every number.
  Units are in the names; other modules import from here instead of writing a literal.
* **Errors**: :class:`SectormapError`, the root of every error sectormap raises on
  purpose, and :class:`ConfigError`, shared by every stage that reads settings. Each
  stage's own errors live with the stage (``firmware_iface.errors``, ``dsp.errors``,
  ``estimator.errors``, ``tools.record.errors``, ``tools.stream.errors``).
* :class:`RadioConfig`: the settings of one transceiver.
* :class:`Capture`: the samples of one sector dwell, tagged as they leave the driver layer.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass, field

import numpy as np

# --- physics -----------------------------------------------------------------------------
SPEED_OF_LIGHT_M_S = 299_792_458.0
BOLTZMANN_J_PER_K = 1.380_649e-23
REFERENCE_TEMPERATURE_K = 290.0  # IEEE standard noise temperature for kTB
VACUUM_PERMITTIVITY_F_PER_M = 8.854_187_8128e-12

# --- radio defaults (docs/protocol.md, ../README.md) --------------------------------------
DEFAULT_CARRIER_HZ = 3.5e9
DEFAULT_SAMPLE_RATE_HZ = 100e6
DEFAULT_BANDWIDTH_HZ = 100e6
DEFAULT_TX_POWER_DBM = 10.0
DEFAULT_RX_GAIN_DB = 10.0
DEFAULT_NOISE_FIGURE_DB = 7.0
DEFAULT_LEAKAGE_ISOLATION_DB = 35.0  # TX port to RX port, full-duplex self-interference
DEFAULT_LEAKAGE_DELAY_S = 0.3e-9  # coupling path length, a few centimetres
DEFAULT_SYSTEM_DELAY_S = 47.3e-9  # fixed pipeline delay of the simulated radio
ADC_FULL_SCALE_DBM = 0.0  # power at the ADC input (after RX gain) of a full-scale complex tone
INT16_MIN = -32768
INT16_MAX = 32767
ADC_FULL_SCALE_CODE = INT16_MAX  # int16 full scale

# Physically plausible settings of any radio (a device checks its own, narrower limits when
# configured): outside these a value is a typing error, not a setting (e.g. 1e6 dBm).
TX_POWER_RANGE_DBM = (-100.0, 60.0)
RX_GAIN_RANGE_DB = (-50.0, 120.0)
NOISE_FIGURE_RANGE_DB = (0.0, 50.0)
MAX_CARRIER_HZ = 1e12
MAX_SAMPLE_RATE_HZ = 1e11

# --- sounding defaults -------------------------------------------------------------------
DEFAULT_SEQUENCE_LENGTH = 1024
DEFAULT_ZC_ROOT = 1
DEFAULT_PERIODS = 64  # coherently averaged periods a sector dwell
DEFAULT_DISCARD_PERIODS = 1  # periods dropped after a sector switch
# echoes are searched up to this one-way range: every path of a 50 m hall to third order
# and its pulse tail; the rest of the CIR (to 768 m at N = 1024) only holds noise
DEFAULT_MAX_ECHO_RANGE_M = 150.0

# --- antenna and geometry ----------------------------------------------------------------
N_SECTORS = 8
SECTOR_SPACING_DEG = 360.0 / N_SECTORS
DEFAULT_SECTOR_BEAMWIDTH_DEG = 45.0  # azimuth half-power beamwidth
DEFAULT_SIDELOBE_DB = -20.0  # side/back-lobe floor relative to boresight
DEFAULT_SECTOR_PEAK_GAIN_DBI = 10.0
DEFAULT_ELEVATION_BEAMWIDTH_DEG = 60.0
DEFAULT_NODE_HEIGHT_M = 1.5
WALL_SECTORS = (0, 2, 4, 6)  # face walls under the paper's orientation assumption
CORNER_SECTORS = (1, 3, 5, 7)


# --- errors ------------------------------------------------------------------------------
class SectormapError(Exception):
    """Base of every error sectormap raises on purpose."""


class ConfigError(SectormapError, ValueError):
    """A configuration value is invalid. The message names the key and the bad value."""

    def __init__(self, message: str, *, key: str | None = None, value: object = None) -> None:
        super().__init__(message)
        self.key = key
        self.value = value


# --- radio settings ----------------------------------------------------------------------
@dataclass(frozen=True)
class RadioConfig:
    """Settings of one transceiver. All frequencies in Hz, powers in dBm, gains in dB.

    ``sequence_length`` is the sounding period N in samples; a sector dwell holds
    ``discard_periods + periods`` periods.
    """

    carrier_hz: float = DEFAULT_CARRIER_HZ
    sample_rate_hz: float = DEFAULT_SAMPLE_RATE_HZ
    bandwidth_hz: float = DEFAULT_BANDWIDTH_HZ
    tx_power_dbm: float = DEFAULT_TX_POWER_DBM
    rx_gain_db: float = DEFAULT_RX_GAIN_DB
    noise_figure_db: float = DEFAULT_NOISE_FIGURE_DB
    sequence_length: int = DEFAULT_SEQUENCE_LENGTH
    periods: int = DEFAULT_PERIODS
    discard_periods: int = DEFAULT_DISCARD_PERIODS

    def __post_init__(self) -> None:
        for name in ("carrier_hz", "sample_rate_hz", "bandwidth_hz"):
            value = getattr(self, name)
            if not (isinstance(value, int | float) and math.isfinite(value) and value > 0):
                raise ConfigError(f"radio.{name} must be a positive number, got {value!r}",
                                  key=name, value=value)
        if self.bandwidth_hz > self.sample_rate_hz * 1.0000001:
            raise ConfigError(
                f"radio.bandwidth_hz ({self.bandwidth_hz:g}) exceeds sample_rate_hz "
                f"({self.sample_rate_hz:g}); complex sampling needs bandwidth <= rate",
                key="bandwidth_hz", value=self.bandwidth_hz)
        for name in ("sequence_length", "periods"):
            value = getattr(self, name)
            if not (isinstance(value, int) and value >= 1):
                raise ConfigError(f"radio.{name} must be an integer >= 1, got {value!r}",
                                  key=name, value=value)
        if not (isinstance(self.discard_periods, int) and self.discard_periods >= 0):
            raise ConfigError(f"radio.discard_periods must be an integer >= 0, got "
                              f"{self.discard_periods!r}", key="discard_periods",
                              value=self.discard_periods)
        for name, (lo, hi) in (("tx_power_dbm", TX_POWER_RANGE_DBM),
                               ("rx_gain_db", RX_GAIN_RANGE_DB),
                               ("noise_figure_db", NOISE_FIGURE_RANGE_DB)):
            value = getattr(self, name)
            if not (isinstance(value, int | float) and not isinstance(value, bool)
                    and math.isfinite(value) and lo <= value <= hi):
                raise ConfigError(f"radio.{name} must be a number in [{lo:g}, {hi:g}], got "
                                  f"{value!r}", key=name, value=value)
        for name, hi in (("carrier_hz", MAX_CARRIER_HZ), ("sample_rate_hz", MAX_SAMPLE_RATE_HZ)):
            if getattr(self, name) > hi:
                raise ConfigError(f"radio.{name} must be at most {hi:g} Hz, got "
                                  f"{getattr(self, name)!r}", key=name, value=getattr(self, name))

    @property
    def dwell_samples(self) -> int:
        """Samples in one sector dwell, discarded periods included."""
        return (self.discard_periods + self.periods) * self.sequence_length

    @property
    def dwell_s(self) -> float:
        """Air time of one sector dwell in seconds."""
        return self.dwell_samples / self.sample_rate_hz

    @property
    def unambiguous_range_m(self) -> float:
        """One-way range at which an echo aliases onto the next period, in metres."""
        return self.sequence_length / self.sample_rate_hz * SPEED_OF_LIGHT_M_S / 2.0


# --- captures ----------------------------------------------------------------------------
class CaptureFlags(enum.IntFlag):
    """Conditions of a capture. Any flag in :data:`BAD_CAPTURE_FLAGS` makes it not good."""

    NONE = 0
    OVERFLOW = 1 << 0  # device dropped samples (FIFO overflow)
    CLIPPED = 1 << 1  # ADC codes at full scale
    SEQUENCE_GAP = 1 << 2  # bulk frames missing between this and the previous one
    SHORT_READ = 1 << 3  # fewer samples than requested
    CRC_ERROR = 1 << 4  # a frame failed its CRC
    SECTOR_UNVERIFIED = 1 << 5  # switch position not read back
    SECTOR_MISMATCH = 1 << 6  # switch read back another sector than tagged
    ACCUMULATED = 1 << 7  # on-device accumulation (ci32), not raw periods
    RETRIED = 1 << 8  # recovered after a fault; see the node's counters
    CLOCK_RESTART = 1 << 9  # the device's sample counter restarted before this capture


BAD_CAPTURE_FLAGS = (CaptureFlags.OVERFLOW | CaptureFlags.SEQUENCE_GAP | CaptureFlags.SHORT_READ
                     | CaptureFlags.CRC_ERROR | CaptureFlags.SECTOR_MISMATCH)


@dataclass(frozen=True)
class Capture:
    """One sector dwell as delivered by a node.

    ``samples`` holds interleaved I/Q in the device's native format:

    * ``format == "ci16"``: int16, shape ``[(discard_periods + periods) * period_length, 2]``,
      raw ADC codes, full scale ``full_scale``.
    * ``format == "ci32"``: int32, shape ``[period_length, 2]``, the sum over ``periods``
      periods accumulated on the device (discarded periods already dropped).
    """

    node_id: int
    sector: int
    sweep_id: int
    capture_id: int
    # device sample counter at the first sample, continued across counter restarts so that
    # it never goes backwards (CLOCK_RESTART marks the first capture after one); -1 unknown
    sample_offset: int
    # wall-clock time (s since epoch) of the capture's last sample, on the device's sample
    # clock tied to the host's wall clock (the host's time of reading when unknown)
    timestamp_s: float
    sample_rate_hz: float
    format: str
    period_length: int
    periods: int
    discard_periods: int
    full_scale: float
    samples: np.ndarray = field(repr=False)
    flags: CaptureFlags = CaptureFlags.NONE

    @property
    def good(self) -> bool:
        """True when no flag in :data:`BAD_CAPTURE_FLAGS` is set and the sector is verified."""
        return not (self.flags & BAD_CAPTURE_FLAGS) and not (
            self.flags & CaptureFlags.SECTOR_UNVERIFIED)
