"""Maps whose node-1 heading the estimator found (the room's orientation was unknown).

Such a map is in the walls' frame: node 1 at the origin, axes along the walls, node 1's
found heading ``φ`` in its poses and ``room_axis_deg`` = ``θ`` = ``−φ`` modulo 90°. Node 1
itself knows its own frame (node 1 facing +x): :func:`room_corners` gives the room's
rectangle there, turned by ``θ``, and :func:`to_node1_frame` any point of the map.

A simulated truth is in the room's axes (node 1 at the origin, its true heading in its
pose); a rectangle is the same room after a quarter turn, so the map names its walls from
the heading it found: :func:`truth_as_named_by` turns the true walls to that naming before
they are compared (as ``sectormap evaluate --headings`` does).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

from sectormap.estimator.geometry import quarter_turns, turn_walls, wrap_deg
from sectormap.estimator.types import NodePose, RoomMap


def node1_heading_deg(poses: Sequence[NodePose]) -> float | None:
    """Node 1's heading among ``poses`` (``None`` when node 1 is absent or unknown)."""
    return next((p.heading_deg for p in poses if p.node_id == 1), None)


def to_node1_frame(x_m: float, y_m: float, room_axis_deg: float) -> tuple[float, float]:
    """A point of the walls' frame in node 1's own frame: turned by ``room_axis_deg``."""
    c, s = math.cos(math.radians(room_axis_deg)), math.sin(math.radians(room_axis_deg))
    return (c * x_m - s * y_m, s * x_m + c * y_m)


def room_corners(walls_m: Sequence[float], room_axis_deg: float | None = None
                 ) -> list[tuple[float, float]]:
    """The room rectangle's corners (x_left/y_bottom, x_right/y_bottom, x_right/y_top,
    x_left/y_top), in the walls' frame, or in node 1's own frame when ``room_axis_deg``
    is given (the rectangle turned by it about node 1, the origin)."""
    x0, x1, y0, y1 = (float(w) for w in walls_m)
    corners = [(x0, y0), (x1, y0), (x1, y1), (x0, y1)]
    if room_axis_deg is None:
        return corners
    return [to_node1_frame(x, y, room_axis_deg) for x, y in corners]


def pose_in_node1_frame(pose: NodePose, room_axis_deg: float) -> NodePose:
    """A pose of the walls' frame in node 1's own frame (heading less node 1's found one)."""
    x, y = to_node1_frame(pose.x_m, pose.y_m, room_axis_deg)
    heading = None if pose.heading_deg is None else \
        float(wrap_deg(pose.heading_deg + room_axis_deg))
    return NodePose(pose.node_id, x, y, heading)


def truth_as_named_by(room_map: RoomMap, truth_walls_m: Sequence[float],
                      truth_node1_heading_deg: float
                      ) -> tuple[tuple[float, float, float, float], int]:
    """The true walls (room axes, node 1 at the origin) named as ``room_map`` names its
    walls from node 1's found heading, and the quarter turns that took; the walls as they
    are (0 turns) when the map's heading was given."""
    walls = tuple(float(w) for w in truth_walls_m)
    h_est = node1_heading_deg(room_map.poses)
    if room_map.room_axis_deg is None or h_est is None:
        return walls, 0  # type: ignore[return-value]
    turns = quarter_turns(truth_node1_heading_deg, h_est)
    return turn_walls(walls, turns), turns  # type: ignore[arg-type]


def heading_error_deg(room_map: RoomMap, truth_node1_heading_deg: float) -> float | None:
    """Node 1's found heading less the true one, modulo the quarter turns the map's naming
    took (deg, in (−45, 45]); ``None`` when the map's heading was given."""
    h_est = node1_heading_deg(room_map.poses)
    if room_map.room_axis_deg is None or h_est is None:
        return None
    turns = quarter_turns(truth_node1_heading_deg, h_est)
    return float(wrap_deg(h_est - (truth_node1_heading_deg - 90.0 * turns)))


def relative_pose_error(room_map: RoomMap, truth_poses: Sequence[NodePose], turns: int,
                        node_id: int = 2) -> tuple[float, float]:
    """Node ``node_id``'s found pose in ``room_map`` less its true one (room axes, node 1
    at the origin), the truth turned ``turns`` quarter turns into the map's naming
    (:func:`truth_as_named_by`): position error (m) and heading error (deg, in (−180,
    180]), as ``sectormap evaluate --relative-pose`` compares them."""
    t1 = next(q for q in truth_poses if q.node_id == 1)
    t2 = next(q for q in truth_poses if q.node_id == node_id)
    x, y = t2.x_m - t1.x_m, t2.y_m - t1.y_m
    for _ in range(turns % 4):
        x, y = y, -x
    found = next(p for p in room_map.poses if p.node_id == node_id)
    return (math.hypot(found.x_m - x, found.y_m - y),
            float(wrap_deg(found.heading_deg - (t2.heading_deg - 90.0 * turns))))
