"""Geometric echo lists for a known room: a quick, noise-controlled input for the estimator.

This is not the channel simulator (``firmware_iface/sim``): it skips waveforms and DSP and
writes the echoes a perfect detector would report — walls, corners, floor and ceiling,
point scatterers (furniture) — with a chosen range error. Tests and the documentation use
it to check the estimators' geometry and their rejection of floor, ceiling and furniture.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from sectormap.dsp.types import Echo, EchoFlags, SectorEchoes
from sectormap.estimator.geometry import expected_features, sector_azimuth_deg, sector_gain_db
from sectormap.estimator.types import NodePose
from sectormap.firmware_iface import base as k

# a sector whose modelled gain toward an arrival is below this does not report it (dB)
REPORT_MIN_GAIN_DB = -15.0


@dataclass(frozen=True)
class Scatterer:
    """A point scatterer (furniture) at ``(x_m, y_m)`` in node-1 frame with an effective
    reflectivity ``reflectivity`` (amplitude relative to a mirror at the same range)."""

    x_m: float
    y_m: float
    reflectivity: float


def _echo_amplitude(range_m: float, reflectivity: float, gain_db: float,
                    wavelength_m: float) -> float:
    """|amplitude| of a specular echo: Γ · λ / (4π · 2r) · √(G_tx · G_rx)."""
    g = 10.0 ** ((gain_db + k.DEFAULT_SECTOR_PEAK_GAIN_DBI) / 20.0)
    return reflectivity * wavelength_m / (4.0 * math.pi * 2.0 * range_m) * g


def synthetic_sweep(walls_m: tuple[float, float, float, float], pose: NodePose, *,
                    sweep_id: int = 0, wall_reflectivity: float = 0.5,
                    node_height_m: float | None = None, ceiling_height_m: float | None = None,
                    vertical_reflectivity: float = 0.4,
                    scatterers: tuple[Scatterer, ...] = (),
                    range_sigma_m: float = 0.0, rng: np.random.Generator | None = None,
                    sectors: tuple[int, ...] = tuple(range(k.N_SECTORS)),
                    rtt_binning: str | None = None,
                    bandwidth_hz: float = k.DEFAULT_BANDWIDTH_HZ,
                    carrier_hz: float = k.DEFAULT_CARRIER_HZ) -> list[SectorEchoes]:
    """The SectorEchoes of one sweep of the node at ``pose`` in the given room.

    ``range_sigma_m``: Gaussian range error added to every echo (and reported as its σ).
    ``rtt_binning="floor"`` reports every RTT floored to the 1/``bandwidth_hz`` grid (as a
    tap-binning ray tracer would). Floor and ceiling echoes appear in every sector at the
    node height and at ceiling − node height, attenuated by the sector's elevation pattern.
    """
    rng = rng or np.random.default_rng(0)
    wavelength_m = k.SPEED_OF_LIGHT_M_S / carrier_hz
    arrivals: list[tuple[float, float, float, float]] = []  # (range, az, elevation, refl)
    for f in expected_features(walls_m, pose):
        if f.kind == "wall":
            arrivals.append((f.range_m, f.azimuth_deg, 0.0, wall_reflectivity))
        elif f.kind == "corner":
            arrivals.append((f.range_m, f.azimuth_deg, 0.0, wall_reflectivity ** 2))
    if node_height_m is not None:
        arrivals.append((node_height_m, 0.0, -90.0, vertical_reflectivity))
        if ceiling_height_m is not None:
            arrivals.append((ceiling_height_m - node_height_m, 0.0, 90.0,
                             vertical_reflectivity))
    for sc in scatterers:
        dx, dy = sc.x_m - pose.x_m, sc.y_m - pose.y_m
        arrivals.append((math.hypot(dx, dy), math.degrees(math.atan2(dy, dx)), 0.0,
                         sc.reflectivity))
    out = []
    sigma_s = range_sigma_m * 2.0 / k.SPEED_OF_LIGHT_M_S
    for s in sectors:
        boresight = sector_azimuth_deg(pose, s)
        echoes = []
        for r, az, el, refl in arrivals:
            delta = 0.0 if abs(el) >= 89.0 else az - boresight
            g = float(sector_gain_db(delta, el))
            if g < REPORT_MIN_GAIN_DB or r <= 0:
                continue
            rr = r + (rng.normal(0.0, range_sigma_m) if range_sigma_m > 0 else 0.0)
            rtt = max(rr, 0.0) * 2.0 / k.SPEED_OF_LIGHT_M_S
            if rtt_binning == "floor":
                rtt = math.floor(rtt * bandwidth_hz) / bandwidth_hz
            a = _echo_amplitude(max(r, 0.05), refl, g, wavelength_m)
            echoes.append((rtt, a))
        echoes.sort()
        best = max(range(len(echoes)), key=lambda i: echoes[i][1]) if echoes else -1
        flags = EchoFlags.NONE
        if best >= 0 and echoes[best][0] < 0.5 / bandwidth_hz:
            flags |= EchoFlags.ZERO_DELAY_MAX
        out.append(SectorEchoes(
            node_id=pose.node_id, sweep_id=sweep_id, sector=s,
            echoes=tuple(Echo(s, rtt, sigma_s, 40.0, complex(a),
                              EchoFlags.STRONGEST if i == best else EchoFlags.NONE)
                         for i, (rtt, a) in enumerate(echoes)),
            noise_floor_db=-150.0, flags=flags))
    return out
