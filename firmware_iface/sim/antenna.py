"""Antenna patterns of a node: one omnidirectional TX antenna, eight 45° RX sectors.

Sector pattern (3GPP TR 38.901 §7.3 element model, which real sector panels follow well):

    A_h(phi)   = -min(12 (phi / phi_3dB)^2, SLL)
    A_v(theta) = -min(12 (theta / theta_3dB)^2, SLL)
    A(phi, theta) = -min(-(A_h + A_v), SLL)
    G = G_peak + A                                   [dBi]

with phi the azimuth from the sector's boresight (sector k at k·45° in the node frame) and
theta the elevation above the horizon. With phi_3dB = 45° adjacent sectors cross at
-3 dB, so the eight sectors cover the full azimuth with 3 dB ripple; SLL (default 20 dB) is
the side/back-lobe floor, which also sets how strongly floor and ceiling echoes (theta =
∓90°) are received: attenuated but present.

TX: a vertical dipole-like omni, ``2.15 dBi + 20 log10|cos(pi/2 sin theta) / cos theta|``,
with its zenith/nadir nulls filled to ``null_fill_db`` below the peak (mounting and ground
plane fill them in practice). Plots: ``docs/simulator.md``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from sectormap.firmware_iface.base import (
    DEFAULT_ELEVATION_BEAMWIDTH_DEG,
    DEFAULT_SECTOR_BEAMWIDTH_DEG,
    DEFAULT_SECTOR_PEAK_GAIN_DBI,
    DEFAULT_SIDELOBE_DB,
    N_SECTORS,
    SECTOR_SPACING_DEG,
)

DIPOLE_PEAK_GAIN_DBI = 2.15
DEFAULT_TX_NULL_FILL_DB = -10.0


def wrap_deg(angle_deg: np.ndarray | float) -> np.ndarray:
    """Wrap angles to [-180, 180) degrees."""
    return (np.asarray(angle_deg, dtype=float) + 180.0) % 360.0 - 180.0


@dataclass(frozen=True)
class SectorAntennas:
    """The eight RX sectors. ``sidelobe_db`` is negative (e.g. -20)."""

    peak_gain_dbi: float = DEFAULT_SECTOR_PEAK_GAIN_DBI
    beamwidth_deg: float = DEFAULT_SECTOR_BEAMWIDTH_DEG
    elevation_beamwidth_deg: float = DEFAULT_ELEVATION_BEAMWIDTH_DEG
    sidelobe_db: float = DEFAULT_SIDELOBE_DB

    def boresight_deg(self, sector: int) -> float:
        """Boresight azimuth of ``sector`` in the node frame (deg, CCW from +x)."""
        return sector * SECTOR_SPACING_DEG

    def gain_dbi(self, sector: int | np.ndarray, azimuth_deg: np.ndarray | float,
                 elevation_deg: np.ndarray | float = 0.0) -> np.ndarray:
        """Gain (dBi) of ``sector`` toward (azimuth, elevation) in the node frame (deg).

        Broadcasts: ``sector`` shape ``[S, 1]`` with angles ``[P]`` gives ``[S, P]``.
        """
        sll = -self.sidelobe_db
        phi = wrap_deg(np.asarray(azimuth_deg) - np.asarray(sector) * SECTOR_SPACING_DEG)
        a_h = -np.minimum(12.0 * (phi / self.beamwidth_deg) ** 2, sll)
        a_v = -np.minimum(12.0 * (np.asarray(elevation_deg) / self.elevation_beamwidth_deg) ** 2,
                          sll)
        return self.peak_gain_dbi - np.minimum(-(a_h + a_v), sll)

    def all_gains_dbi(self, azimuth_deg: np.ndarray, elevation_deg: np.ndarray) -> np.ndarray:
        """Gains of all sectors, shape ``[N_SECTORS, P]`` for angle arrays of shape ``[P]``."""
        sectors = np.arange(N_SECTORS)[:, None]
        return self.gain_dbi(sectors, np.atleast_1d(azimuth_deg)[None, :],
                             np.atleast_1d(elevation_deg)[None, :])


@dataclass(frozen=True)
class OmniAntenna:
    """The omnidirectional TX antenna (azimuth-independent)."""

    null_fill_db: float = DEFAULT_TX_NULL_FILL_DB

    def gain_dbi(self, elevation_deg: np.ndarray | float) -> np.ndarray:
        """Gain (dBi) toward elevation ``elevation_deg`` (deg above the horizon)."""
        el = np.radians(np.asarray(elevation_deg, dtype=float))
        with np.errstate(divide="ignore", invalid="ignore"):
            pattern = np.abs(np.cos(np.pi / 2 * np.sin(el)) / np.cos(el))
            pattern_db = 20 * np.log10(np.where(np.cos(el) > 1e-12, pattern, 0.0))
        return DIPOLE_PEAK_GAIN_DBI + np.maximum(pattern_db, self.null_fill_db)
