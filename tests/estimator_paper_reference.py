"""The paper's method written again from the paper's text, for the tests' expected values.

Arambasic et al., "Self-positioning and mapping of rectangular rooms with sectorized
narrowband antennas", section 3: eq. (1) ``Cp(d) = 0.75 + d/30`` (d <= 7.5 m, else 1),
eq. (2) ``d = RTT·c/2``, eq. (3) the interval ``<c/2 RTT, c/2 (RTT + 1/BW)>``, eq. (4) the
orthogonal sector's two readings, eq. (5) each corner sector's two readings
``c/2 RTT √2/2 Cp(d)`` and ``c/2 (RTT Cp(d) + 1/BW) √2/2``; RTT = the strongest peak;
constraint 1 (a node whose two orthogonal sectors and the corner sector between them have
their maximum energy at 0 ns is in that corner: its distances to those two walls lie in
[0.25 m, 1.5 m]) and constraint 2 (no wall between the two nodes); the wall is the mean of
the surviving readings.

Independent of ``sectormap.estimator.paper`` and ``sectormap.estimator.geometry`` (neither is
imported): the sector facing a wall is worked out here from the heading.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from estimator_image_sources import NodePose  # a typing Protocol, nothing of the estimator

from sectormap.dsp.types import EchoFlags, SectorEchoes

C_M_S = 299_792_458.0
WALLS = ("x_left", "x_right", "y_bottom", "y_top")
# direction (deg) from a node toward each wall, i.e. the wall's outward normal
NORMAL_DEG = {"x_left": 180.0, "x_right": 0.0, "y_bottom": 270.0, "y_top": 90.0}
CORNER_WALLS = (("x_right", "y_top"), ("x_left", "y_top"), ("x_left", "y_bottom"),
                ("x_right", "y_bottom"))


def cp(d_m: float) -> float:
    """Eq. (1)."""
    return 0.75 + d_m / 30.0 if d_m <= 7.5 else 1.0


def eq4(rtt_s: float, bw_hz: float) -> tuple[float, float]:
    """Eq. (4): ``c/2 RTT`` and ``c/2 (RTT + 1/BW)``."""
    return C_M_S / 2 * rtt_s, C_M_S / 2 * (rtt_s + 1 / bw_hz)


def eq5(rtt_s: float, bw_hz: float) -> tuple[float, float]:
    """Eq. (5), with ``d`` from eq. (2)."""
    c = cp(C_M_S / 2 * rtt_s)
    h = math.sqrt(2.0) / 2.0
    return C_M_S / 2 * rtt_s * h * c, C_M_S / 2 * (rtt_s * c + 1 / bw_hz) * h


def facing_sector(pose: NodePose, wall: str) -> int:
    """The sector whose boresight (heading + 45°·k) is the wall's normal."""
    k = (NORMAL_DEG[wall] - pose.heading_deg) / 45.0
    if abs(k - round(k)) > 1e-6 or round(k) % 2:
        raise ValueError(f"heading {pose.heading_deg} does not face the walls")
    return round(k) % 8


def between_sector(s_a: int, s_b: int) -> int:
    """The corner sector between two orthogonal sectors (two apart)."""
    return (s_a + 1) % 8 if (s_a + 2) % 8 == s_b else (s_a - 1) % 8


def strongest(se: SectorEchoes | None):
    if se is None or not se.echoes:
        return None
    return max(se.echoes, key=lambda e: abs(e.amplitude))


def max_energy_at_zero(se: SectorEchoes | None, bw_hz: float) -> bool:
    """The sector's strongest peak is in the 0 ns tap of the 1/BW grid."""
    if se is None:
        return False
    best = strongest(se)
    return bool(se.flags & EchoFlags.ZERO_DELAY_MAX) or (
        best is not None and round(best.rtt_s * bw_hz) == 0)


@dataclass(frozen=True)
class RefReading:
    node_id: int
    wall: str
    sector: int
    equation: str
    distance_m: float
    coordinate_m: float
    kept: bool


def coordinate(wall: str, pose: NodePose, d_m: float) -> float:
    """The wall coordinate (node-1 frame) a distance from the node gives."""
    return {"x_left": pose.x_m - d_m, "x_right": pose.x_m + d_m,
            "y_bottom": pose.y_m - d_m, "y_top": pose.y_m + d_m}[wall]


def paper_estimate(sector_echoes: list[SectorEchoes], poses: list[NodePose],
                   bw_hz: float = 100e6) -> tuple[tuple[float, ...], list[RefReading]]:
    """The paper's walls (x_left, x_right, y_bottom, y_top; NaN where nothing survives)
    and every reading with whether it survived the constraints."""
    by_node: dict[int, dict[int, SectorEchoes]] = {}
    for se in sector_echoes:
        by_node.setdefault(se.node_id, {})[se.sector] = se
    pose_of = {p.node_id: p for p in poses}
    xs = [p.x_m for p in poses]
    ys = [p.y_m for p in poses]
    readings: list[RefReading] = []
    for node_id, sectors in sorted(by_node.items()):
        p = pose_of[node_id]
        in_corner_walls: set[str] = set()
        for wx, wy in CORNER_WALLS:
            sx, sy = facing_sector(p, wx), facing_sector(p, wy)
            if all(max_energy_at_zero(sectors.get(s), bw_hz)
                   for s in (sx, sy, between_sector(sx, sy))):
                in_corner_walls |= {wx, wy}
        for wall in WALLS:
            s_o = facing_sector(p, wall)
            for s, eq in ((s_o, "4"), ((s_o + 1) % 8, "5"), ((s_o - 1) % 8, "5")):
                best = strongest(sectors.get(s))
                if best is None:
                    continue
                pair = eq4(best.rtt_s, bw_hz) if eq == "4" else eq5(best.rtt_s, bw_hz)
                for d in pair:
                    c = coordinate(wall, p, d)
                    ok = True
                    if wall in in_corner_walls and not 0.25 <= d <= 1.5:
                        ok = False  # constraint 1
                    between = {"x_left": c > min(xs), "x_right": c < max(xs),
                               "y_bottom": c > min(ys), "y_top": c < max(ys)}[wall]
                    if between:
                        ok = False  # constraint 2
                    readings.append(RefReading(node_id, wall, s, eq, d, c, ok))
    walls = []
    for wall in WALLS:
        kept = [r.coordinate_m for r in readings if r.wall == wall and r.kept]
        walls.append(sum(kept) / len(kept) if kept else math.nan)
    return tuple(walls), readings
