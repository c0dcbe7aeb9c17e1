"""Radio settings shared by the drivers, the simulator and the DSP."""

from __future__ import annotations

import math
from dataclasses import dataclass

from . import constants as k
from .errors import ConfigError


@dataclass(frozen=True)
class RadioConfig:
    """Settings of one transceiver. All frequencies in Hz, powers in dBm, gains in dB.

    ``sequence_length`` is the sounding period N in samples; a sector dwell holds
    ``discard_periods + periods`` periods.
    """

    carrier_hz: float = k.DEFAULT_CARRIER_HZ
    sample_rate_hz: float = k.DEFAULT_SAMPLE_RATE_HZ
    bandwidth_hz: float = k.DEFAULT_BANDWIDTH_HZ
    tx_power_dbm: float = k.DEFAULT_TX_POWER_DBM
    rx_gain_db: float = k.DEFAULT_RX_GAIN_DB
    noise_figure_db: float = k.DEFAULT_NOISE_FIGURE_DB
    sequence_length: int = k.DEFAULT_SEQUENCE_LENGTH
    periods: int = k.DEFAULT_PERIODS
    discard_periods: int = k.DEFAULT_DISCARD_PERIODS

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
        for name in ("tx_power_dbm", "rx_gain_db", "noise_figure_db"):
            value = getattr(self, name)
            if not (isinstance(value, int | float) and math.isfinite(value)):
                raise ConfigError(f"radio.{name} must be a finite number, got {value!r}",
                                  key=name, value=value)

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
        return self.sequence_length / self.sample_rate_hz * k.SPEED_OF_LIGHT_M_S / 2.0
