"""A live map stream served to Foxglove over its WebSocket protocol (``sectormap
foxglove``).

:class:`FoxgloveBridge` reads one or more sectormap streams (:class:`StreamClient`: a
``survey`` or ``fusion`` map stream, or an agent's) and logs what they carry on the
channels of :mod:`.messages`, in a foxglove-sdk context served by a WebSocket server
(subprotocol ``foxglove.sdk.v1``, formerly ``foxglove.websocket.v1``): ``map`` → ``/map``, ``/room`` (with the true room when the
stream carries truth), ``/tf``, ``/poses``; ``poses`` → ``/tf``, ``/poses``; ``echoes`` →
``/echoes``, ``/rays``; ``cirs`` → ``/cir``; every heartbeat and stream event (gap,
restart, end, silence) → ``/status`` with the publisher's and the client's counters and the
latest map's quality flags. A message is logged at its capture time (a map's
``source_wall_s``, an echo frame's ``sweep_end_wall_s``), else at its publication time.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Sequence

import foxglove

from sectormap.estimator.types import MapQuality, NodePose
from sectormap.tools.foxglove.messages import FoxgloveChannels
from sectormap.tools.stream import schema as s
from sectormap.tools.stream.errors import StreamError
from sectormap.tools.stream.net import StreamClient, StreamEvent

log = logging.getLogger(__name__)


class FoxgloveBridge:
    """Republishes the events of ``clients`` on ``channels`` (see the module doc)."""

    def __init__(self, clients: Sequence[StreamClient], channels: FoxgloveChannels) -> None:
        self.clients = list(clients)
        self.channels = channels
        self.poses: dict[int, NodePose] = {}
        self.found_headings = False  # the last map found the nodes' headings
        self.quality_flags: list[str] = []
        self.counters = {"maps": 0, "poses": 0, "echoes": 0, "cirs": 0, "heartbeats": 0,
                         "events": 0, "malformed": 0}

    def handle(self, client: StreamClient, ev: StreamEvent) -> None:
        """Log one event of ``client``."""
        m = ev.message
        try:
            if m is None:
                self.counters["events"] += 1
                self._status(client, time.time(), event={"event": ev.kind, **ev.detail})
            elif m.topic == s.TOPIC_MAP:
                self._map(m)
            elif m.topic == s.TOPIC_POSES:
                poses = s.poses_from_message(m)
                self.poses.update({p.node_id: p for p in poses})
                self.channels.log_poses(poses, m.t_wall_s)
                self.counters["poses"] += 1
            elif m.topic == s.TOPIC_ECHOES:
                f = s.echo_frame_from_message(m)
                # a map that found the headings places the node (an agent's pose is then
                # in node 1's own frame, not the room's)
                pose = self.poses.get(f.node_id) if self.found_headings else \
                    (f.pose or self.poses.get(f.node_id))
                self.channels.log_echoes(f.node_id, f.sweep_id, f.sectors, pose,
                                         f.sweep_end_wall_s)
                self.counters["echoes"] += 1
            elif m.topic == s.TOPIC_CIRS:
                self.channels.log_cir(s.cir_from_message(m), m.t_wall_s)
                self.counters["cirs"] += 1
            elif m.topic == s.TOPIC_HEARTBEAT:
                self.counters["heartbeats"] += 1
                self._status(client, m.t_wall_s, heartbeat=m)
        except StreamError as exc:
            self.counters["malformed"] += 1
            log.info("%s message #%s not shown: %s", m.topic if m else "?",
                     m.seq if m else "?", exc)

    def _map(self, m: s.Message) -> None:
        room = s.room_map_from_message(m)
        truth = s.truth_from_body(m.body)
        src = m.body.get("source_wall_s")
        t_s = src if isinstance(src, float) else m.t_wall_s
        last = room.sweeps[-1] if room.sweeps else (None, None)
        self.poses.update({p.node_id: p for p in room.poses})
        self.found_headings = bool(room.heading_sigma_deg)
        self.quality_flags = [f.name for f in MapQuality if f and f in room.quality]
        self.channels.log_map(room, t_s, truth_walls=None if truth is None else truth[0],
                              node_id=last[0], sweep_id=last[1],
                              extra={"seq": m.seq, "publisher": m.publisher})
        self.counters["maps"] += 1

    def _status(self, client: StreamClient, t_s: float, *, heartbeat: s.Message | None = None,
                event: dict | None = None) -> None:
        body: dict = {"stream": client.pub_endpoint, "publisher": client.publisher,
                      "ended": bool(client.ended), "quality_flags": self.quality_flags,
                      "client": dict(client.counters), "bridge": dict(self.counters)}
        if heartbeat is not None:
            body["last_seq"] = heartbeat.body.get("last_seq", {})
            body["counters"] = heartbeat.body.get("counters", {})
        if event is not None:
            body["event"] = event
        self.channels.log_status(body, t_s)

    def step(self, timeout_s: float) -> int:
        """Handle every event that arrives within ``timeout_s`` (split over the clients);
        return how many."""
        n = 0
        share = timeout_s / max(1, len(self.clients))
        for c in self.clients:
            ev = c.recv(share)
            while ev is not None:
                self.handle(c, ev)
                n += 1
                c.drain()
                events = c.events()
                for e in events:
                    self.handle(c, e)
                n += len(events)
                ev = None
        return n


def start_server(host: str, port: int, context: foxglove.Context
                 ) -> foxglove.WebSocketServer:
    """A Foxglove WebSocket server on ``host:port`` (0: a free port) for ``context``."""
    return foxglove.start_server(name="sectormap", host=host, port=port, context=context)
