"""Errors of the map stream."""

from __future__ import annotations

from sectormap.firmware_iface.base import SectormapError


class StreamError(SectormapError):
    """A map-stream message is malformed or a stream endpoint failed."""
