"""Errors of the DSP stage."""

from __future__ import annotations

from sectormap.firmware_iface.base import SectormapError


class CaptureFormatError(SectormapError, ValueError):
    """Captured samples have the wrong dtype, shape, length or contents for the DSP."""


class CalibrationError(SectormapError):
    """A calibration file is invalid or was made for other radio settings."""
