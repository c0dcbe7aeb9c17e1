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


@dataclass(frozen=True)
class NodePose:
    """A node's pose in node 1's frame: position in metres, heading in degrees (CCW from +x)."""

    node_id: int
    x_m: float
    y_m: float
    heading_deg: float = 0.0


WALL_NAMES = ("x_left", "x_right", "y_bottom", "y_top")


@dataclass(frozen=True)
class RoomMap:
    """The estimated room in node 1's frame (metres), with 1-σ uncertainties.

    ``walls_m`` = (x_left, x_right, y_bottom, y_top); ``sigma_m`` the same order.
    ``wall_distances_m[node_id]`` = distances of that node to (left, right, bottom, top).
    ``sweeps`` lists the (node_id, sweep_id) pairs the estimate used.
    """

    walls_m: tuple[float, float, float, float]
    sigma_m: tuple[float, float, float, float]
    poses: tuple[NodePose, ...]
    wall_distances_m: dict[int, tuple[float, float, float, float]]
    method: str
    sweeps: tuple[tuple[int, int], ...] = ()
    quality: MapQuality = MapQuality.NONE
    extras: dict = field(default_factory=dict)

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
        d["quality"] = int(self.quality)
        d["quality_flags"] = [f.name for f in MapQuality if f and f in self.quality]
        d["width_m"] = self.width_m
        d["length_m"] = self.length_m
        return d
