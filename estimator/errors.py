"""Errors of the estimator stage."""

from __future__ import annotations

from sectormap.firmware_iface.base import SectormapError


class EstimatorError(SectormapError, ValueError):
    """The estimator cannot produce a map from the given inputs."""
