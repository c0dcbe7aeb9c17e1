"""Independent synthetic echoes for the estimator tests: image sources of a rectangular room.

Written from first principles for the tests, *not* from ``sectormap.estimator.geometry`` or
``sectormap.estimator.synthetic`` (neither is imported): a sign or sector bug in the
estimator's geometry must not be reproduced by the echoes it is tested with.

Model
-----
* TX and RX are co-located at the node; the TX antenna is omnidirectional (0 dBi), the RX
  is one of eight sector antennas.
* **Image sources.** A specular wall at ``x = a`` mirrors the node at ``(x, y)`` to
  ``(2a - x, y)``; the echo's path is the straight line node → image, so its length is
  ``2 |a - x|`` and it arrives from the image's direction (the wall's normal). Mirroring that
  image in a ``y`` wall gives the double-bounce (corner) image ``(2a - x, 2b - y)``: path
  ``2 sqrt(da² + db²)``, arriving from the corner's direction. Mirroring in both ``x`` walls
  gives the flutter images ``x ± 2W``: path ``2W`` from ±x. The floor mirrors the node to
  ``z = -h`` (path ``2h``, from straight below), the ceiling at ``H`` to ``2H - h`` (path
  ``2(H - h)``, from straight above). A point scatterer at distance ``r`` gives path ``2r``
  from its direction. The *range* of an echo is half its path length, ``RTT = path / c``.
* **Sector antennas.** Sector ``k`` of a node with heading ``h`` has its boresight at azimuth
  ``h + 45°·k`` (0° = +x, counter-clockwise). Its power pattern is a Gaussian beam,
  ``exp(-4 ln 2 (θ/HPBW)²)`` in azimuth (HPBW 45°) times the same in elevation (HPBW 60°),
  i.e. -3 dB at ±HPBW/2, floored at -20 dB (side/back lobes); peak gain 10 dBi. An arrival
  from straight below or above has no azimuth: every sector sees it alike, at its elevation
  pattern's floor.
* **Which sector reports what.** A sector reports a horizontal arrival that reaches it
  through its main lobe, relative gain >= ``report_min_gain_db`` (default -15 dB, ±50° from
  boresight): on the -20 dB side-lobe plateau a sector sees the whole room at once, and a
  CLEAN detector with a few tens of dB of dynamic range below the main-lobe echoes drops it.
  Floor and ceiling echoes (the nearest reflectors, from straight below/above) are reported
  by every sector.
* **Amplitude** (Friis over the image path, specular): ``|a| = Γⁿ · λ / (4π·L) · √G_rx`` with
  ``L`` the path length, ``n`` the number of bounces, ``G_rx`` the sector's gain toward the
  arrival; phase ``-2π L / λ``. A point scatterer is given an effective reflectivity relative
  to a mirror at the same range.
* **Noise.** Each reported echo (every sector separately: each sector is its own capture)
  gets an independent Gaussian range error of ``range_sigma_m`` from the seeded RNG, and
  reports it as its σ (``sigma_s = 2 σ_r / c``). With ``rtt_binning="floor"`` the RTT is
  binned down to its 1/B tap, as a tap-binning ray tracer does, and σ includes the tap's
  uniform σ ``1/(B √12)``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from sectormap.dsp.types import Echo, EchoFlags, SectorEchoes


class NodePose(Protocol):
    """A node's pose in node 1's frame (``sectormap.estimator.types.NodePose`` fits; not
    imported, so that nothing of ``sectormap.estimator`` is loaded by the generator)."""

    node_id: int
    x_m: float
    y_m: float
    heading_deg: float

# --- the radio (the project's specification, written out here, not imported) -------------
C_M_S = 299_792_458.0  # speed of light (exact, m/s)
CARRIER_HZ = 3.5e9
BANDWIDTH_HZ = 100e6
N_SECTORS = 8
SECTOR_STEP_DEG = 45.0
AZ_HPBW_DEG = 45.0
EL_HPBW_DEG = 60.0
SIDELOBE_FLOOR_DB = -20.0
PEAK_GAIN_DBI = 10.0
NOISE_FLOOR_DB = -145.0  # post-correlation noise per tap, dB re TX (docs/estimator.md)
REPORT_MIN_GAIN_DB = -15.0
WAVELENGTH_M = C_M_S / CARRIER_HZ

WALL_LABELS = ("x_left", "x_right", "y_bottom", "y_top")


@dataclass(frozen=True)
class Scatterer:
    """A point scatterer (furniture) at ``(x_m, y_m)`` in node-1 frame; ``reflectivity`` is
    its amplitude relative to a mirror at the same range."""

    x_m: float
    y_m: float
    reflectivity: float


@dataclass(frozen=True)
class Arrival:
    """One echo path at a node, from its image source.

    ``kind``: ``"wall"``, ``"corner"``, ``"flutter"``, ``"floor"``, ``"ceiling"`` or
    ``"scatterer"``; ``label`` names the walls it bounced off (``"x_right"``,
    ``"x_right/y_top"``, ...); ``range_m`` is half the path length; ``azimuth_deg`` the
    arrival direction (node-1 frame, [0, 360), NaN for floor/ceiling); ``elevation_deg``
    ±90 for floor/ceiling, else 0; ``reflectivity`` the product of |Γ| over the bounces.
    """

    kind: str
    label: str
    range_m: float
    azimuth_deg: float
    elevation_deg: float
    reflectivity: float

    @property
    def vertical(self) -> bool:
        return abs(self.elevation_deg) >= 89.0

    @property
    def rtt_s(self) -> float:
        return 2.0 * self.range_m / C_M_S


def _towards(x: float, y: float, ix: float, iy: float) -> tuple[float, float]:
    """(range m = half the path length, azimuth deg in [0, 360)) of the path to an image."""
    dx, dy = ix - x, iy - y
    return math.hypot(dx, dy) / 2.0, math.degrees(math.atan2(dy, dx)) % 360.0


def image_sources(walls_m: tuple[float, float, float, float], pose: NodePose, *,
                  wall_reflectivity: float = 0.5, node_height_m: float | None = None,
                  ceiling_height_m: float | None = None, floor_reflectivity: float = 0.4,
                  ceiling_reflectivity: float | None = None,
                  scatterers: tuple[Scatterer, ...] = (), flutter: bool = False
                  ) -> list[Arrival]:
    """Every echo path of the node at ``pose`` in the room ``walls_m`` =
    (x_left, x_right, y_bottom, y_top) (node-1 frame, m), from its image sources."""
    x, y = pose.x_m, pose.y_m
    xl, xr, yb, yt = walls_m
    g = wall_reflectivity
    # single images: mirror the node's x in an x wall, its y in a y wall
    img_x = {"x_left": 2.0 * xl - x, "x_right": 2.0 * xr - x}
    img_y = {"y_bottom": 2.0 * yb - y, "y_top": 2.0 * yt - y}
    out: list[Arrival] = []
    for name, ix in img_x.items():
        out.append(Arrival("wall", name, *_towards(x, y, ix, y), 0.0, g))
    for name, iy in img_y.items():
        out.append(Arrival("wall", name, *_towards(x, y, x, iy), 0.0, g))
    # double images: the x image mirrored in a y wall (either order gives the same point)
    for xn, ix in img_x.items():
        for yn, iy in img_y.items():
            out.append(Arrival("corner", f"{xn}/{yn}", *_towards(x, y, ix, iy), 0.0, g * g))
    if flutter:
        # mirrored in one x wall, then the other: x + 2W (left first) and x - 2W
        w, ln = xr - xl, yt - yb
        out.append(Arrival("flutter", "x_left/x_right", *_towards(x, y, x + 2 * w, y), 0.0, g * g))
        out.append(Arrival("flutter", "x_right/x_left", *_towards(x, y, x - 2 * w, y), 0.0, g * g))
        out.append(Arrival("flutter", "y_bottom/y_top", *_towards(x, y, x, y + 2 * ln), 0.0, g * g))
        out.append(Arrival("flutter", "y_top/y_bottom", *_towards(x, y, x, y - 2 * ln), 0.0, g * g))
    if node_height_m is not None:
        # floor at z = 0 mirrors the node at z = h to -h: path 2h, from straight below
        out.append(Arrival("floor", "floor", node_height_m, math.nan, -90.0, floor_reflectivity))
        if ceiling_height_m is not None:
            refl = floor_reflectivity if ceiling_reflectivity is None else ceiling_reflectivity
            out.append(Arrival("ceiling", "ceiling", ceiling_height_m - node_height_m, math.nan,
                               90.0, refl))
    for i, sc in enumerate(scatterers):
        r2, az = _towards(x, y, 2.0 * sc.x_m - x, 2.0 * sc.y_m - y)  # path out and back
        out.append(Arrival("scatterer", f"scatterer {i}", r2, az, 0.0, sc.reflectivity))
    return out


def boresight_deg(pose: NodePose, sector: int) -> float:
    """Sector ``sector``'s boresight azimuth (deg, node-1 frame, [0, 360))."""
    return (pose.heading_deg + SECTOR_STEP_DEG * sector) % 360.0


def sector_gain_db(pose: NodePose, sector: int, arrival: Arrival) -> float:
    """Relative gain (dB, 0 at boresight) of the sector toward the arrival: Gaussian beam in
    azimuth and elevation, floored at the side-lobe level."""
    def gauss_db(angle_deg: float, hpbw_deg: float) -> float:
        # 10 log10 exp(-4 ln2 (θ/HPBW)²): -3.01 dB at θ = HPBW/2
        return -10.0 * math.log10(math.e) * 4.0 * math.log(2.0) * (angle_deg / hpbw_deg) ** 2

    if arrival.vertical:
        az_db = 0.0  # no azimuth from straight below/above: every sector alike
    else:
        delta = (arrival.azimuth_deg - boresight_deg(pose, sector) + 180.0) % 360.0 - 180.0
        az_db = gauss_db(delta, AZ_HPBW_DEG)
    return max(az_db + gauss_db(arrival.elevation_deg, EL_HPBW_DEG), SIDELOBE_FLOOR_DB)


def reported(arrivals: list[Arrival], pose: NodePose, sector: int,
             report_min_gain_db: float = REPORT_MIN_GAIN_DB) -> list[tuple[Arrival, float]]:
    """The arrivals the sector reports, with its relative gain (dB) toward each."""
    out = []
    for a in arrivals:
        gain = sector_gain_db(pose, sector, a)
        if a.vertical or gain >= report_min_gain_db:
            out.append((a, gain))
    return out


def amplitude(arrival: Arrival, gain_db: float) -> complex:
    """Complex echo amplitude (√ of the power gain re TX) of a specular image path."""
    path_m = 2.0 * arrival.range_m
    mag = (arrival.reflectivity * WAVELENGTH_M / (4.0 * math.pi * max(path_m, 0.1))
           * 10.0 ** ((PEAK_GAIN_DBI + gain_db) / 20.0))
    return mag * complex(math.cos(-2 * math.pi * path_m / WAVELENGTH_M),
                         math.sin(-2 * math.pi * path_m / WAVELENGTH_M))


def node_sweep(walls_m: tuple[float, float, float, float], pose: NodePose, *,
               sweep_id: int = 0, range_sigma_m: float = 0.0,
               rng: np.random.Generator | None = None,
               sectors: tuple[int, ...] = tuple(range(N_SECTORS)),
               rtt_binning: str | None = None,
               report_min_gain_db: float = REPORT_MIN_GAIN_DB,
               **room) -> list[SectorEchoes]:
    """One sweep (a SectorEchoes per sector in ``sectors``) of the node at ``pose``.

    ``room``: keyword arguments of :func:`image_sources` (reflectivities, floor/ceiling,
    scatterers, flutter). ``range_sigma_m``: independent Gaussian range error of every echo,
    reported as its σ. ``rtt_binning="floor"``: RTTs binned down to the 1/B grid.
    """
    if rtt_binning not in (None, "floor"):
        raise ValueError(f"rtt_binning must be None or 'floor', got {rtt_binning!r}")
    if range_sigma_m > 0 and rng is None:
        raise ValueError("range noise needs a seeded rng")
    arrivals = image_sources(walls_m, pose, **room)
    sigma_s = 2.0 * range_sigma_m / C_M_S
    if rtt_binning == "floor":
        sigma_s = math.hypot(sigma_s, 1.0 / (BANDWIDTH_HZ * math.sqrt(12.0)))
    out = []
    for s in sectors:
        rows = []
        for a, gain in reported(arrivals, pose, s, report_min_gain_db):
            r = a.range_m + (float(rng.normal(0.0, range_sigma_m)) if range_sigma_m > 0 else 0.0)
            rtt = 2.0 * max(r, 0.0) / C_M_S
            if rtt_binning == "floor":
                rtt = math.floor(rtt * BANDWIDTH_HZ) / BANDWIDTH_HZ
            rows.append((rtt, amplitude(a, gain)))
        rows.sort(key=lambda row: row[0])
        best = max(range(len(rows)), key=lambda i: abs(rows[i][1])) if rows else -1
        flags = EchoFlags.NONE
        if best >= 0 and round(rows[best][0] * BANDWIDTH_HZ) == 0:
            flags |= EchoFlags.ZERO_DELAY_MAX  # the maximum energy is in the 0 ns tap
        echoes = tuple(
            Echo(s, rtt, sigma_s, 20.0 * math.log10(abs(amp)) - NOISE_FLOOR_DB, amp,
                 EchoFlags.STRONGEST if i == best else EchoFlags.NONE)
            for i, (rtt, amp) in enumerate(rows))
        out.append(SectorEchoes(pose.node_id, sweep_id, s, echoes, NOISE_FLOOR_DB, flags))
    return out


def sweeps(walls_m: tuple[float, float, float, float], poses: list[NodePose], *,
           seed: int = 1, **kw) -> list[SectorEchoes]:
    """One sweep of every node in ``poses`` (one RNG, seeded, shared in pose order)."""
    rng = np.random.default_rng(seed)
    out: list[SectorEchoes] = []
    for p in poses:
        out += node_sweep(walls_m, p, rng=rng, **kw)
    return out


def wall_distances(walls_m: tuple[float, float, float, float],
                   pose: NodePose) -> tuple[float, float, float, float]:
    """The node's perpendicular distances to (x_left, x_right, y_bottom, y_top)."""
    xl, xr, yb, yt = walls_m
    return (pose.x_m - xl, xr - pose.x_m, pose.y_m - yb, yt - pose.y_m)
