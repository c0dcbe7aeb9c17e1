"""Room and node-position estimation from the echoes of two sectorized nodes.

Typical use (one sweep of each node, node 2's pose known relative to node 1)::

    from sectormap.estimator import NodePose, estimate
    room = estimate(echoes_node1 + echoes_node2,
                    [NodePose(1, 0.0, 0.0), NodePose(2, 1.8, -2.5)])
    room.walls_m, room.sigma_m, room.wall_distances_m[2], room.quality

``method="robust"`` (default) is the joint robust estimator, ``method="paper"`` the
paper's equations (1)–(5) with its two constraints; :class:`LiveEstimator` updates the map
one sweep at a time. See ``docs/estimator.md``.
"""

from __future__ import annotations

from collections.abc import Iterable

from sectormap.dsp.types import SectorEchoes
from sectormap.estimator.errors import EstimatorError
from sectormap.estimator.geometry import heading_unknown, relative_pose_unknown
from sectormap.estimator.live import LiveEstimator
from sectormap.estimator.paper import estimate_paper
from sectormap.estimator.robust import estimate_robust
from sectormap.estimator.types import WALL_NAMES, MapQuality, NodePose, PoseGuess, RoomMap
from sectormap.firmware_iface import base as _k

METHODS = ("robust", "paper")


def estimate(sector_echoes: Iterable[SectorEchoes], poses: Iterable[NodePose],
             method: str = "robust", *, carrier_hz: float = _k.DEFAULT_CARRIER_HZ,
             bandwidth_hz: float = _k.DEFAULT_BANDWIDTH_HZ,
             pose_guess: PoseGuess | None = None) -> RoomMap:
    """The room from one sweep of each node (SectorEchoes of sectors 0..7 per node) and the
    nodes' poses in node 1's frame, by ``method`` ("robust" or "paper").

    Node 1's heading None (:class:`NodePose`): the poses are in node 1's own frame and the
    robust method finds the room's orientation (the paper method needs it given). Node 2's
    pose all None too: the robust method finds it, ``pose_guess`` (a coarse guess in node
    1's own frame) only choosing among candidates the echoes cannot tell apart."""
    poses = list(poses)
    if method == "robust":
        return estimate_robust(sector_echoes, poses, carrier_hz=carrier_hz,
                               pose_guess=pose_guess)
    if method == "paper":
        if relative_pose_unknown(poses) or pose_guess is not None:
            raise EstimatorError("the paper method needs node 2's pose given; an unknown "
                                 "relative pose is found by method 'robust'")
        if heading_unknown(poses):
            raise EstimatorError("the paper method needs the nodes' headings (wall-aligned); "
                                 "an unknown heading is found by method 'robust'")
        return estimate_paper(sector_echoes, poses, bandwidth_hz=bandwidth_hz)
    raise EstimatorError(f"method must be one of {METHODS}, got {method!r}")


__all__ = ["METHODS", "WALL_NAMES", "LiveEstimator", "MapQuality", "NodePose", "PoseGuess",
           "RoomMap",
           "estimate", "estimate_paper", "estimate_robust"]
