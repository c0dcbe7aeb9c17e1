"""Errors of the simulator's inputs (scenes, materials, paths files)."""

from __future__ import annotations

from sectormap.firmware_iface.base import ConfigError


class SceneError(ConfigError):
    """A simulated scene or paths file is invalid (unknown material, node outside, …)."""
