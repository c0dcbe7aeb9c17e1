"""``method="paper"``: the estimator of Arambasic et al., exactly as the paper writes it.

Per node ``j`` and wall, the orthogonal sector's strongest-peak RTT gives two radar
readings (eq. 4) and each of the two corner sectors beside it gives two corner readings
(eq. 5), the RTT and RTT + 1/BW interval of eq. (3): six readings per node, twelve per wall
from two nodes. Constraint 1 (a node whose two orthogonal sectors and the corner sector
between them have their maximum energy at 0 ns is in that corner; its distances to those two
walls must lie in [0.25 m, 1.5 m]) and constraint 2 (no wall between the nodes) discard
readings; the wall is the mean of the survivors.

The readings are taken as written, including the √2/2 corner rule that assumes the node is
equidistant from both corner walls, and the "+1/BW" reading; see docs/estimator.md for what
this does on a band-limited receiver.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass, fields, replace

import numpy as np

from sectormap.dsp.types import EchoFlags, SectorEchoes
from sectormap.estimator.errors import EstimatorError
from sectormap.estimator.geometry import (
    CORNERS,
    corner_sector,
    heading_is_wall_aligned,
    node_wall_distances,
    orthogonal_sector,
    wall_from_distance,
)
from sectormap.estimator.inputs import index_echoes, strongest_echo
from sectormap.estimator.types import MapQuality, NodePose, RoomMap
from sectormap.firmware_iface import base as k

# Eq. (1): Cp(d) = 0.75 + d/30 for d <= 7.5 m, else 1 (paper's empirical corner correction).
CP_BASE = 0.75
CP_SLOPE_PER_M = 1.0 / 30.0
CP_KNEE_M = 7.5
# Constraint 1: a node in a corner is between these distances of both corner walls (m).
CORNER_MIN_DISTANCE_M = 0.25
CORNER_MAX_DISTANCE_M = 1.5


def corner_correction(distance_m: float) -> float:
    """Eq. (1): the empirical corner correction ``Cp(d)`` for a reading of ``distance_m``."""
    if distance_m <= CP_KNEE_M:
        return CP_BASE + distance_m * CP_SLOPE_PER_M
    return 1.0


def rtt_to_distance_m(rtt_s: float) -> float:
    """Eq. (2): ``d = RTT · c / 2`` in metres."""
    return rtt_s * k.SPEED_OF_LIGHT_M_S / 2.0


def rtt_interval_m(rtt_s: float, bandwidth_hz: float) -> tuple[float, float]:
    """Eq. (3): the interval ``<c/2 RTT, c/2 (RTT + 1/BW)>`` in metres."""
    return (rtt_to_distance_m(rtt_s), rtt_to_distance_m(rtt_s + 1.0 / bandwidth_hz))


def radar_readings_m(rtt_s: float, bandwidth_hz: float) -> tuple[float, float]:
    """Eq. (4): the two wall readings of an orthogonal sector, ``(d_1..2, d_3..4)`` in m."""
    return rtt_interval_m(rtt_s, bandwidth_hz)


def corner_readings_m(rtt_s: float, bandwidth_hz: float) -> tuple[float, float]:
    """Eq. (5): the two wall readings of a corner sector, ``(d_5..8, d_9..12)`` in metres.

    ``d_5..8 = c/2 RTT · √2/2 · Cp(d)``, ``d_9..12 = c/2 (RTT · Cp(d) + 1/BW) · √2/2`` with
    ``d = c/2 RTT`` (eq. 2).
    """
    d = rtt_to_distance_m(rtt_s)
    cp = corner_correction(d)
    half_sqrt2 = math.sqrt(2.0) / 2.0
    return (d * half_sqrt2 * cp,
            k.SPEED_OF_LIGHT_M_S / 2.0 * (rtt_s * cp + 1.0 / bandwidth_hz) * half_sqrt2)


@dataclass(frozen=True)
class Reading:
    """One of the twelve wall readings: which node, wall, sector and equation, its distance
    and implied wall coordinate (m, node-1 frame), and why it was discarded (or ``""``)."""

    node_id: int
    wall: int
    sector: int
    equation: str  # "4" radar or "5" corner
    distance_m: float
    coordinate_m: float
    rejected: str = ""


_READING_FIELDS = tuple(f.name for f in fields(Reading))


def _reading_dict(r: Reading) -> dict:
    """``dataclasses.asdict`` of a Reading (its fields are plain scalars: no deep copy)."""
    return {name: getattr(r, name) for name in _READING_FIELDS}


def _zero_delay_max(se: SectorEchoes | None, bandwidth_hz: float) -> bool:
    """The paper's corner test on one sector: maximum energy at 0 ns."""
    if se is None:
        return False
    if se.flags & EchoFlags.ZERO_DELAY_MAX:
        return True
    best = strongest_echo(se)
    return best is not None and best.rtt_s < 0.5 / bandwidth_hz


def node_readings(node_id: int, pose: NodePose, sectors: dict[int, SectorEchoes],
                  bandwidth_hz: float) -> list[Reading]:
    """The radar and corner readings (eqs. 4, 5) of one node for all four walls."""
    out: list[Reading] = []
    for wall in range(4):
        s_o = orthogonal_sector(pose, wall)
        for sector, eq in ((s_o, "4"), ((s_o + 1) % k.N_SECTORS, "5"),
                           ((s_o - 1) % k.N_SECTORS, "5")):
            se = sectors.get(sector)
            best = strongest_echo(se) if se is not None else None
            if best is None:
                continue
            pair = (radar_readings_m(best.rtt_s, bandwidth_hz) if eq == "4"
                    else corner_readings_m(best.rtt_s, bandwidth_hz))
            for d in pair:
                out.append(Reading(node_id, wall, sector, eq, d,
                                   wall_from_distance(wall, pose, d)))
    return out


def corners_occupied(pose: NodePose, sectors: dict[int, SectorEchoes],
                     bandwidth_hz: float) -> list[int]:
    """Constraint 1's test: the corners (CORNERS order) the node is judged to stand in."""
    out = []
    for c, (wx, wy) in enumerate(CORNERS):
        tested = (orthogonal_sector(pose, wx), orthogonal_sector(pose, wy), corner_sector(pose, c))
        if all(_zero_delay_max(sectors.get(s), bandwidth_hz) for s in tested):
            out.append(c)
    return out


def apply_constraints(readings: list[Reading], poses: dict[int, NodePose],
                      occupied: dict[int, list[int]]) -> list[Reading]:
    """Constraints 1 and 2; returns the readings with ``rejected`` filled in."""
    xs = [p.x_m for p in poses.values()]
    ys = [p.y_m for p in poses.values()]
    bounds = (min(xs), max(xs), min(ys), max(ys))
    out = []
    for r in readings:
        reason = ""
        corner_walls = {w for c in occupied.get(r.node_id, []) for w in CORNERS[c]}
        if r.wall in corner_walls and not (
                CORNER_MIN_DISTANCE_M <= r.distance_m <= CORNER_MAX_DISTANCE_M):
            reason = "constraint 1"
        elif (r.wall in (0, 2) and r.coordinate_m > bounds[r.wall]) or (
                r.wall in (1, 3) and r.coordinate_m < bounds[r.wall]):
            reason = "constraint 2"
        out.append(replace(r, rejected=reason))
    return out


def estimate_paper(sector_echoes: Iterable[SectorEchoes], poses: Iterable[NodePose],
                   bandwidth_hz: float = k.DEFAULT_BANDWIDTH_HZ) -> RoomMap:
    """The paper's estimate of the four walls from one sweep of each node.

    ``sector_echoes``: the SectorEchoes of every node (sectors 0..7 each); ``poses``: every
    node's pose in node 1's frame (node 1 at the origin, heading 0). The paper assumes the
    sectors face the walls, so every heading must be a multiple of 90°. Walls with no
    surviving reading are NaN and flagged WALL_UNOBSERVED.
    """
    if not (math.isfinite(bandwidth_hz) and bandwidth_hz > 0):
        raise EstimatorError(f"bandwidth_hz must be positive, got {bandwidth_hz!r}")
    index, by_id, quality, notes = index_echoes(sector_echoes, poses)
    for p in by_id.values():
        if not heading_is_wall_aligned(p):
            raise EstimatorError(
                f"node {p.node_id} heading {p.heading_deg}° is not a multiple of 90°: the "
                "paper method needs sectors facing the walls (use method='robust')")
    readings: list[Reading] = []
    occupied: dict[int, list[int]] = {}
    for node_id, sectors in sorted(index.items()):
        readings += node_readings(node_id, by_id[node_id], sectors, bandwidth_hz)
        occupied[node_id] = corners_occupied(by_id[node_id], sectors, bandwidth_hz)
    readings = apply_constraints(readings, by_id, occupied)
    walls = []
    sigmas = []
    resolution_m = rtt_to_distance_m(1.0 / bandwidth_hz)
    for wall in range(4):
        kept = [r.coordinate_m for r in readings if r.wall == wall and not r.rejected]
        if not kept:
            walls.append(float("nan"))
            sigmas.append(float("nan"))
            quality |= MapQuality.WALL_UNOBSERVED | MapQuality.DEGRADED
            notes.append(f"wall {wall}: no surviving reading")
            continue
        walls.append(float(np.mean(kept)))
        # spread of the surviving readings; one reading: the RTT interval's uniform σ
        sigmas.append(float(np.std(kept, ddof=1)) if len(kept) > 1
                      else resolution_m / math.sqrt(12.0))
    walls_t = (walls[0], walls[1], walls[2], walls[3])
    poses_t = tuple(by_id[n] for n in sorted(by_id))
    sweeps = tuple(sorted({(se.node_id, se.sweep_id) for s in index.values()
                           for se in s.values()}))
    return RoomMap(
        walls_m=walls_t, sigma_m=(sigmas[0], sigmas[1], sigmas[2], sigmas[3]),
        poses=poses_t,
        wall_distances_m={n: node_wall_distances(walls_t, p) for n, p in by_id.items()},
        method="paper", sweeps=sweeps, quality=quality,
        extras={"readings": [_reading_dict(r) for r in readings], "corners_occupied": occupied,
                "notes": notes})
