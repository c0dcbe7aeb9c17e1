"""Errors of recordings."""

from __future__ import annotations

from sectormap.firmware_iface.base import SectormapError


class RecordingError(SectormapError):
    """A recording cannot be written or read (bad metadata, truncated data, wrong schema)."""
