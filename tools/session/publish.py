"""A session's results on the map stream: echoes per sweep, the map, the poses."""

from __future__ import annotations

from collections.abc import Mapping

from sectormap.estimator.types import NodePose
from sectormap.tools.session.pipeline import StepResult
from sectormap.tools.session.sources import Truth
from sectormap.tools.stream import schema as s
from sectormap.tools.stream.net import StreamServer


def truth_json(truth: Truth | None) -> dict | None:
    """The stream's ``truth`` object of a simulated room (``None`` when not simulated)."""
    return None if truth is None else s.truth_body(truth.walls_m, list(truth.poses))


class MapPublisher:
    """Publishes each step's echoes, map and poses on a :class:`StreamServer` (the survey's
    and the replay's ``--stream``)."""

    def __init__(self, server: StreamServer, *, truth: Truth | None,
                 poses: Mapping[int, NodePose]) -> None:
        self.server = server
        self.truth = truth_json(truth)
        self.poses = dict(poses)
        self._published_poses: tuple[tuple[NodePose, ...], dict, dict] | None = None

    def __call__(self, r: StepResult) -> None:
        frame = s.EchoFrame(node_id=r.node_id, sweep_id=r.sweep_id,
                            sweep_end_wall_s=r.sweep_end_s, sectors=tuple(r.sector_echoes),
                            pose=self.poses.get(r.node_id), truth=self.truth)
        body, arrays = s.echoes_message_parts(frame)
        self.server.publish(s.TOPIC_ECHOES, body, arrays, key=s.node_key(r.node_id))
        if r.room_map is not None:
            self.server.publish(s.TOPIC_MAP, s.room_map_body(
                r.room_map, source_wall_s=r.sweep_end_s, truth=self.truth))
            poses = (r.room_map.poses, r.room_map.heading_sigma_deg, r.room_map.pose_sigma)
            if poses != self._published_poses:  # the poses or their found σ changed
                self.server.publish(s.TOPIC_POSES, s.poses_body(*poses))
                self._published_poses = poses
        self.server.poll(0.0)

    def close(self) -> None:
        self.server.close()
