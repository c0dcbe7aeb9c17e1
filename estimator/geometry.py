"""Room geometry in node 1's frame: walls, corners, sector directions and expected echoes.

Conventions (see ``docs/estimator.md``):

* Node 1 stands at the origin with heading 0; walls are axis-aligned in its frame and given
  as ``walls_m = (x_left, x_right, y_bottom, y_top)`` in metres.
* Sector ``k`` of a node with heading ``h`` points at azimuth ``h + k * 45°`` in node 1's
  frame (0° = +x, counter-clockwise).
* With TX and RX co-located, a wall echo's one-way range is the perpendicular distance
  ``d`` and arrives from the wall's normal; a corner (double-bounce) echo's range is the
  horizontal distance to the corner, ``sqrt(da**2 + db**2)``, arriving from the corner's
  direction; the flutter echo between two opposite walls has range equal to the room
  extent, whatever the node position.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from sectormap.estimator.errors import EstimatorError
from sectormap.estimator.types import WALL_NAMES, NodePose
from sectormap.firmware_iface import base as k

# Outward normal azimuth (deg, node-1 frame) of each wall, in WALL_NAMES order.
WALL_NORMAL_DEG = (180.0, 0.0, 270.0, 90.0)
# The four corners as (index of the x wall, index of the y wall) into WALL_NAMES order.
CORNERS = ((1, 3), (0, 3), (0, 2), (1, 2))  # (+x,+y), (-x,+y), (-x,-y), (+x,-y)
CORNER_NAMES = ("x_right/y_top", "x_left/y_top", "x_left/y_bottom", "x_right/y_bottom")
# Pose tolerances: a heading this close to a multiple of 90° counts as wall-aligned (deg),
# and two nodes closer than this are the same place (m).
HEADING_ALIGN_TOL_DEG = 5.0
MIN_NODE_SEPARATION_M = 0.05


def wrap_deg(angle_deg: float | np.ndarray) -> float | np.ndarray:
    """Angle wrapped into [-180, 180) degrees."""
    return (np.asarray(angle_deg) + 180.0) % 360.0 - 180.0


def sector_azimuth_deg(pose: NodePose, sector: int) -> float:
    """Boresight azimuth (deg, node-1 frame) of ``sector`` of the node at ``pose``."""
    return float((pose.heading_deg + sector * k.SECTOR_SPACING_DEG) % 360.0)


def sector_gain_db(delta_az_deg: float | np.ndarray, elevation_deg: float | np.ndarray = 0.0,
                   beamwidth_deg: float = k.DEFAULT_SECTOR_BEAMWIDTH_DEG,
                   elevation_beamwidth_deg: float = k.DEFAULT_ELEVATION_BEAMWIDTH_DEG,
                   sidelobe_db: float = k.DEFAULT_SIDELOBE_DB) -> np.ndarray:
    """Relative gain (dB, 0 at boresight) of a sector antenna, parabolic main lobe model.

    ``delta_az_deg``: angle from boresight in azimuth; ``elevation_deg``: elevation of the
    arrival. Attenuation is ``12 (Δ/HPBW)²`` in each plane, floored at the side-lobe level.
    This is the estimator's model of the pattern (used for weights and for which sectors can
    see a feature), not a measured pattern.
    """
    floor_db = abs(sidelobe_db)
    az = np.minimum(12.0 * (wrap_deg(delta_az_deg) / beamwidth_deg) ** 2, floor_db)
    el = np.minimum(12.0 * (np.asarray(elevation_deg) / elevation_beamwidth_deg) ** 2, floor_db)
    return -np.minimum(az + el, floor_db)


def node_wall_distances(walls_m: tuple[float, float, float, float],
                        pose: NodePose) -> tuple[float, float, float, float]:
    """Distances (m) of the node at ``pose`` to (left, right, bottom, top)."""
    x_left, x_right, y_bottom, y_top = walls_m
    return (pose.x_m - x_left, x_right - pose.x_m, pose.y_m - y_bottom, y_top - pose.y_m)


def wall_from_distance(wall: int, pose: NodePose, distance_m: float) -> float:
    """The wall coordinate (node-1 frame, m) implied by ``distance_m`` from ``pose``."""
    if wall == 0:
        return pose.x_m - distance_m
    if wall == 1:
        return pose.x_m + distance_m
    if wall == 2:
        return pose.y_m - distance_m
    if wall == 3:
        return pose.y_m + distance_m
    raise EstimatorError(f"wall index must be 0..3, got {wall!r}")


@dataclass(frozen=True)
class Feature:
    """One echo a hypothesised room predicts at a node.

    ``kind`` is ``"wall"``, ``"corner"`` or ``"flutter"``; ``index`` the wall index
    (WALL_NAMES order), the corner index (CORNERS order) or the axis (0 = x, 1 = y);
    ``range_m`` the one-way range; ``azimuth_deg`` the arrival azimuth in node-1 frame.
    """

    kind: str
    index: int
    range_m: float
    azimuth_deg: float


def expected_features(walls_m: tuple[float, float, float, float],
                      pose: NodePose) -> list[Feature]:
    """The first-order wall echoes, corner echoes and flutter echoes the room predicts.

    Returns 4 walls, 4 corners and 4 flutter features (each axis seen from both of its
    walls). Ranges in metres, azimuths in degrees (node-1 frame).
    """
    d = node_wall_distances(walls_m, pose)
    feats = [Feature("wall", w, d[w], WALL_NORMAL_DEG[w]) for w in range(4)]
    for c, (wx, wy) in enumerate(CORNERS):
        dx = walls_m[wx] - pose.x_m
        dy = walls_m[wy] - pose.y_m
        feats.append(Feature("corner", c, math.hypot(dx, dy),
                             math.degrees(math.atan2(dy, dx)) % 360.0))
    width = walls_m[1] - walls_m[0]
    length = walls_m[3] - walls_m[2]
    for w in range(4):
        feats.append(Feature("flutter", 0 if w < 2 else 1, width if w < 2 else length,
                             WALL_NORMAL_DEG[w]))
    return feats


def sectors_seeing(pose: NodePose, azimuth_deg: float, min_gain_db: float) -> list[int]:
    """Sectors of the node whose modelled gain toward ``azimuth_deg`` is >= ``min_gain_db``."""
    out = []
    for s in range(k.N_SECTORS):
        g = float(sector_gain_db(azimuth_deg - sector_azimuth_deg(pose, s)))
        if g >= min_gain_db:
            out.append(s)
    return out


def orthogonal_sector(pose: NodePose, wall: int) -> int:
    """The sector of the node whose boresight is nearest the wall's normal."""
    deltas = [abs(float(wrap_deg(WALL_NORMAL_DEG[wall] - sector_azimuth_deg(pose, s))))
              for s in range(k.N_SECTORS)]
    return int(np.argmin(deltas))


def corner_sector(pose: NodePose, corner: int) -> int:
    """The sector of the node whose boresight is nearest the corner's 45° diagonal."""
    wx, wy = CORNERS[corner]
    diag = math.degrees(math.atan2(math.sin(math.radians(WALL_NORMAL_DEG[wy])),
                                   math.cos(math.radians(WALL_NORMAL_DEG[wx]))))
    deltas = [abs(float(wrap_deg(diag - sector_azimuth_deg(pose, s))))
              for s in range(k.N_SECTORS)]
    return int(np.argmin(deltas))


def validate_poses(poses: dict[int, NodePose] | tuple[NodePose, ...] | list[NodePose]
                   ) -> dict[int, NodePose]:
    """Check node poses and return them by node id.

    Raises :class:`EstimatorError` for a non-finite pose, duplicate node ids, node 1 not at
    the origin of its own frame, or two nodes at the same place. The frame's axes are the
    walls' directions; node headings are relative to them.

    A node other than node 1 may give its whole pose as unknown (``x_m``, ``y_m`` and
    ``heading_deg`` all None, :attr:`NodePose.unknown`): its pose relative to node 1 is then
    to be found, which needs node 1's heading unknown too (None). A pose given in part
    (position None with a heading, or one coordinate None) is refused.
    """
    items = list(poses.values()) if isinstance(poses, dict) else list(poses)
    by_id: dict[int, NodePose] = {}
    for p in items:
        if not isinstance(p, NodePose):
            raise EstimatorError(f"pose must be a NodePose, got {type(p).__name__}")
        if p.node_id != 1 and p.unknown:
            if p.node_id in by_id:
                raise EstimatorError(f"node id {p.node_id} has two poses")
            by_id[p.node_id] = p
            continue
        if p.x_m is None or p.y_m is None:
            raise EstimatorError(
                f"node {p.node_id} pose is half given (x_m {p.x_m!r}, y_m {p.y_m!r}, "
                f"heading_deg {p.heading_deg!r}): " +
                ("node 1 defines the frame and must be at (0, 0)" if p.node_id == 1 else
                 "give x_m, y_m and heading_deg, or all three None (pose relative to "
                 "node 1 unknown)"))
        for name in ("x_m", "y_m", "heading_deg"):
            v = getattr(p, name)
            if name == "heading_deg" and v is None and p.node_id == 1:
                continue  # the room's orientation unknown: the estimator finds it
            if not (isinstance(v, int | float) and math.isfinite(v)):
                raise EstimatorError(
                    f"node {p.node_id} pose {name} must be finite, got {v!r}" +
                    (" (only node 1's heading may be unknown: then node 2's pose is given "
                     "in node 1's own frame, or all of it None)"
                     if name == "heading_deg" and v is None else ""))
        if p.node_id in by_id:
            raise EstimatorError(f"node id {p.node_id} has two poses")
        by_id[p.node_id] = p
    if 1 in by_id:
        p1 = by_id[1]
        if abs(p1.x_m) > 1e-6 or abs(p1.y_m) > 1e-6:
            raise EstimatorError(
                f"node 1 defines the frame and must be at its origin (0, 0), got "
                f"({p1.x_m}, {p1.y_m})")
    unknown = sorted(n for n, p in by_id.items() if p.unknown)
    if unknown:
        if 1 not in by_id:
            raise EstimatorError(f"node {unknown[0]}'s pose is unknown relative to node 1, "
                                 "but node 1 has no pose")
        if by_id[1].heading_deg is not None:
            raise EstimatorError(
                f"node {unknown[0]}'s pose is unknown: node 1's heading must be unknown "
                f"(None) too, got {by_id[1].heading_deg!r} (the map is then given in the "
                "room's axes found from node 1's own frame)")
    ids = sorted(n for n, p in by_id.items() if not p.unknown)
    for i, a in enumerate(ids):
        for b in ids[i + 1:]:
            sep = math.hypot(by_id[a].x_m - by_id[b].x_m, by_id[a].y_m - by_id[b].y_m)
            if sep < MIN_NODE_SEPARATION_M:
                raise EstimatorError(
                    f"nodes {a} and {b} are {sep:.3f} m apart (< {MIN_NODE_SEPARATION_M} m): "
                    "impossible pose")
    return by_id


def relative_pose_unknown(poses: dict[int, NodePose] | tuple[NodePose, ...] | list[NodePose]
                          ) -> bool:
    """True when a node other than node 1 gives its pose as unknown (all None): its pose
    relative to node 1 is to be found (``relpose.py``)."""
    items = poses.values() if isinstance(poses, dict) else poses
    return any(p.node_id != 1 and p.unknown for p in items)


def heading_unknown(poses: dict[int, NodePose] | tuple[NodePose, ...] | list[NodePose]) -> bool:
    """True when node 1's heading is given as unknown (None): the poses are in node 1's own
    frame and the room's orientation is to be found."""
    items = poses.values() if isinstance(poses, dict) else poses
    return any(p.node_id == 1 and p.heading_deg is None for p in items)


def body_to_wall_frame(poses: dict[int, NodePose], node1_heading_deg: float
                       ) -> dict[int, NodePose]:
    """Poses given in node 1's own frame (node 1 at the origin facing +x) in the walls'
    frame where node 1's heading is ``node1_heading_deg``: positions turned by it, headings
    increased by it."""
    c, s = math.cos(math.radians(node1_heading_deg)), math.sin(math.radians(node1_heading_deg))
    return {n: NodePose(n, c * p.x_m - s * p.y_m, s * p.x_m + c * p.y_m,
                        float(node1_heading_deg) + (p.heading_deg or 0.0))
            for n, p in poses.items()}


def quarter_turns(from_heading_deg: float, to_heading_deg: float) -> int:
    """How many 90° turns of the frame (CCW, 0..3) bring a node whose heading is
    ``from_heading_deg`` nearest ``to_heading_deg`` (a rectangle looks the same after each)."""
    return int(round((from_heading_deg - to_heading_deg) / 90.0)) % 4


def turn_walls(walls_m: tuple[float, float, float, float], turns: int
               ) -> tuple[float, float, float, float]:
    """Walls (x_left, x_right, y_bottom, y_top; m, node 1 at the origin) in the frame turned
    ``turns`` × 90° CCW: a point (x, y) is (y, −x) there, and headings are 90° less."""
    xl, xr, yb, yt = walls_m
    for _ in range(turns % 4):
        xl, xr, yb, yt = yb, yt, -xr, -xl
    return (xl, xr, yb, yt)


def turn_wall_distances(distances_m: Sequence[float], turns: int
                        ) -> tuple[float, float, float, float]:
    """A node's distances to (left, right, bottom, top) in the frame of :func:`turn_walls`."""
    left, right, bottom, top = distances_m
    for _ in range(turns % 4):
        left, right, bottom, top = bottom, top, right, left
    return (left, right, bottom, top)


def heading_is_wall_aligned(pose: NodePose) -> bool:
    """True when the node's heading is within tolerance of a multiple of 90°."""
    r = pose.heading_deg % 90.0
    return min(r, 90.0 - r) <= HEADING_ALIGN_TOL_DEG


def walls_contain_nodes(walls_m: tuple[float, float, float, float],
                        poses: list[NodePose], margin_m: float = 0.0) -> bool:
    """True when every node lies inside the walls by at least ``margin_m``."""
    return all(min(node_wall_distances(walls_m, p)) >= margin_m for p in poses)


def room_to_node1_frame(width_m: float, length_m: float, node1_x_m: float, node1_y_m: float,
                        node1_heading_deg: float = 0.0) -> tuple[float, float, float, float]:
    """Walls in node 1's frame for a room ``[0, width] x [0, length]`` (room frame).

    Only headings that are multiples of 90° keep the walls axis-aligned; others raise
    :class:`EstimatorError`.
    """
    h = round(node1_heading_deg / 90.0) % 4
    if abs(float(wrap_deg(node1_heading_deg - 90.0 * h))) > 1e-6:
        raise EstimatorError(f"node 1 heading {node1_heading_deg}° is not a multiple of 90°")
    # room-frame wall offsets from node 1 along room +x, -x, +y, -y
    e = {"+x": width_m - node1_x_m, "-x": node1_x_m, "+y": length_m - node1_y_m,
         "-y": node1_y_m}
    # node-1 frame +x is room direction rotated by heading
    order = ["+x", "+y", "-x", "-y"]
    right = e[order[h]]
    top = e[order[(h + 1) % 4]]
    left = e[order[(h + 2) % 4]]
    bottom = e[order[(h + 3) % 4]]
    return (-left, right, -bottom, top)


__all__ = [
    "CORNERS", "CORNER_NAMES", "WALL_NAMES", "WALL_NORMAL_DEG", "Feature", "body_to_wall_frame",
    "corner_sector", "expected_features", "heading_is_wall_aligned", "heading_unknown",
    "quarter_turns", "relative_pose_unknown", "turn_wall_distances", "turn_walls",
    "node_wall_distances", "orthogonal_sector",
    "room_to_node1_frame", "sector_azimuth_deg", "sector_gain_db", "sectors_seeing",
    "validate_poses", "wall_from_distance", "walls_contain_nodes", "wrap_deg",
]
