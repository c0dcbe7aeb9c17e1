"""Values the estimator hands on: the room map and node poses."""

from __future__ import annotations

import enum
from dataclasses import asdict, dataclass, field


class MapQuality(enum.IntFlag):
    NONE = 0
    DEGRADED = 1 << 0  # some inputs missing (a node or sectors dropped out)
    SINGLE_NODE = 1 << 1  # only one node contributed
    WALL_UNOBSERVED = 1 << 2  # at least one wall has no surviving observation
    INCONSISTENT = 1 << 3  # nodes disagree beyond their σ
    NOT_CONVERGED = 1 << 4  # solver did not converge
    AMBIGUOUS = 1 << 5  # a wall only one node sees, or that won a near-tie (σ covers it)
    HEADING_UNCERTAIN = 1 << 6  # the estimated heading's σ or a rival heading says it may be off
    # node 2's pose was found (not given) and other candidate poses explain the echoes as
    # well: the 180° twin about the room's centre, any quarter turn of a square room
    # (every candidate in extras["relative_pose"])
    RELATIVE_POSE_AMBIGUOUS = 1 << 7


@dataclass(frozen=True)
class NodePose:
    """A node's pose in node 1's frame: position in metres, heading in degrees (CCW from +x).

    Node 1's frame has its axes along the walls. ``heading_deg=None`` on node 1 says the
    room's orientation is unknown: then every pose is given in node 1's own frame (node 1
    at the origin facing +x; node 2's position and heading relative to it) and the robust
    estimator finds the orientation (``docs/estimator.md``, "Unknown heading").

    Node 2 with ``x_m``, ``y_m`` and ``heading_deg`` all None says its pose relative to
    node 1 is unknown too (node 1's heading must then be None): the robust estimator finds
    it (``docs/estimator.md``, "Unknown relative pose"). A pose given in part is refused.
    """

    node_id: int
    x_m: float | None
    y_m: float | None
    heading_deg: float | None = 0.0

    @property
    def unknown(self) -> bool:
        """True when position and heading are all None (the pose is to be found)."""
        return self.x_m is None and self.y_m is None and self.heading_deg is None


@dataclass(frozen=True)
class PoseGuess:
    """A coarse guess of node 2's pose relative to node 1 (e.g. a robot's odometry), in
    node 1's own frame (node 1 at the origin facing +x): position (m) and heading (deg) with
    their 1-σ. The estimator uses it only to choose among candidate poses the echoes cannot
    tell apart (``docs/estimator.md``, "Unknown relative pose"), never in the fit."""

    node_id: int
    x_m: float
    y_m: float
    heading_deg: float
    sigma_m: float = 1.0
    sigma_deg: float = 30.0


WALL_NAMES = ("x_left", "x_right", "y_bottom", "y_top")


@dataclass(frozen=True)
class RoomMap:
    """The estimated room in node 1's frame (metres), with 1-σ uncertainties.

    ``walls_m`` = (x_left, x_right, y_bottom, y_top); ``sigma_m`` the same order.
    ``wall_distances_m[node_id]`` = distances of that node to (left, right, bottom, top).
    ``sweeps`` lists the (node_id, sweep_id) pairs the estimate used.
    ``heading_sigma_deg[node_id]``: 1-σ (deg) of a heading the estimator found (node 1's
    given as unknown; node 2's too when its pose was unknown); empty when every heading was
    given. The poses then hold the found
    headings: node 1's is ``-room_axis_deg``.
    ``pose_sigma[node_id]`` = (σx m, σy m, σheading deg) of a pose the estimator found
    (node 2's given as unknown), in the map's frame; empty when every pose was given.
    """

    walls_m: tuple[float, float, float, float]
    sigma_m: tuple[float, float, float, float]
    poses: tuple[NodePose, ...]
    wall_distances_m: dict[int, tuple[float, float, float, float]]
    method: str
    sweeps: tuple[tuple[int, int], ...] = ()
    quality: MapQuality = MapQuality.NONE
    extras: dict = field(default_factory=dict)
    heading_sigma_deg: dict[int, float] = field(default_factory=dict)
    pose_sigma: dict[int, tuple[float, float, float]] = field(default_factory=dict)

    @property
    def room_axis_deg(self) -> float | None:
        """The room's x axis in node 1's own frame (deg in [0, 90)) when the estimator found
        it, else None."""
        if 1 not in self.heading_sigma_deg:
            return None
        p1 = next(p for p in self.poses if p.node_id == 1)
        return float((-p1.heading_deg) % 90.0)

    @property
    def width_m(self) -> float:
        """Room extent along x (m)."""
        return self.walls_m[1] - self.walls_m[0]

    @property
    def length_m(self) -> float:
        """Room extent along y (m)."""
        return self.walls_m[3] - self.walls_m[2]

    def to_dict(self) -> dict:
        """A JSON-ready dict (no numpy types)."""
        d = asdict(self)
        d["wall_distances_m"] = {str(k): list(v) for k, v in self.wall_distances_m.items()}
        d["heading_sigma_deg"] = {str(k): v for k, v in self.heading_sigma_deg.items()}
        d["pose_sigma"] = {str(k): list(v) for k, v in self.pose_sigma.items()}
        d["room_axis_deg"] = self.room_axis_deg
        d["quality"] = int(self.quality)
        d["quality_flags"] = [f.name for f in MapQuality if f and f in self.quality]
        d["width_m"] = self.width_m
        d["length_m"] = self.length_m
        return d
