"""Captures: the samples of one sector dwell, tagged as they leave the driver layer."""

from __future__ import annotations

import enum
from dataclasses import dataclass, field

import numpy as np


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
    sample_offset: int  # device sample counter at the first sample; -1 when unknown
    timestamp_s: float  # host wall-clock time (s since epoch) the capture completed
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
