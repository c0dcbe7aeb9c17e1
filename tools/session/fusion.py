"""The fusion process of the distributed session: the agents' echoes in, the map out.

:class:`Fusion` subscribes to every node agent (:mod:`.agent`), feeds each node's newest
echo frame to an :class:`~.estimators.Estimator` — clocked by the frame's capture time,
never by the host clock — and publishes the map (topic ``map``), the node poses
(``poses``) and the echoes it used (``echoes``) on its own stream, which is what
``sectormap listen`` and ``sectormap view`` read. When no input is waiting after the maps
went out it gives the estimator its idle time (:meth:`~.estimators.Estimator.idle`), which
the maps do not depend on. With an
:class:`~sectormap.tools.record.inputs.InputRecorder` it records every estimator input and
map, and :func:`replay_inputs` reproduces those maps from the recording bit for bit.
"""

from __future__ import annotations

import collections
import logging
import math
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass

import zmq

from sectormap.estimator.types import NodePose, RoomMap
from sectormap.firmware_iface.base import SectormapError
from sectormap.tools.record.derived import entry_digest
from sectormap.tools.record.inputs import InputRecorder, read_inputs
from sectormap.tools.session.agent import freeze_startup_objects
from sectormap.tools.session.estimators import Estimator, make_estimator
from sectormap.tools.session.pipeline import StepResult
from sectormap.tools.stream import schema as s
from sectormap.tools.stream.errors import StreamError
from sectormap.tools.stream.net import CurveClientKeys, StreamClient, StreamEvent, StreamServer

log = logging.getLogger(__name__)

INPUT_EVENT_KINDS = ("gap", "restart", "heartbeat_missing", "malformed")  # counted, not used


class Fusion:
    """Turns the agents' echo frames into maps on ``server``.

    ``clients``: one :class:`StreamClient` per agent (topic ``echoes``). ``poses``: known
    poses used when a frame carries none. ``forward_echoes``: republish the echo frames it
    used on the map stream (for viewers), after the map they went into. ``inputs``: record
    every estimator input and its map there. ``on_step``: called with every sweep the
    estimator took, as a :class:`~.pipeline.StepResult` (no CIR), and the true walls when
    the agents sent them (``None`` otherwise), e.g. a live Foxglove output.
    """

    def __init__(self, clients: list[StreamClient], server: StreamServer,
                 estimator: Estimator, *, poses: Iterable[NodePose] = (),
                 forward_echoes: bool = True, inputs: InputRecorder | None = None,
                 on_step: Callable[[StepResult, list[float] | None], None] | None = None
                 ) -> None:
        self.clients = clients
        self.server = server
        self.estimator = estimator
        self.poses = {q.node_id: q for q in poses}
        self.forward_echoes = forward_echoes
        self.inputs = inputs
        self.on_step = on_step
        self.counters: collections.Counter[str] = collections.Counter()
        server.counter_groups["fusion"] = self.counters
        self._truth_walls: list[float] | None = None
        self._truth_poses: dict[int, dict] = {}
        self._published_poses: tuple[tuple[NodePose, ...], dict, dict] | None = None
        self._published_wall_s: dict[int, float] = {}

    def step(self, timeout_s: float = 0.1) -> int:
        """Wait up to ``timeout_s`` for input, process all of it; return maps published."""
        poller = zmq.Poller()
        for c in self.clients:
            poller.register(c.sub, zmq.POLLIN)
        for sock in self.server.sockets():
            poller.register(sock, zmq.POLLIN)
        ready = dict(poller.poll(int(timeout_s * 1000)))
        self.server.handle_ready(ready)
        latest: dict[int, tuple[s.EchoFrame, s.Message]] = {}
        for c in self.clients:
            if c.sub in ready:
                c.drain()
            # a slow estimator must not build a backlog: the newest sweep of each node wins,
            # and the older ones are not even decoded
            queued = [m for m in map(self._echo_message, c.events()) if m is not None]
            for msg in reversed(queued):
                frame = self._decode(msg)
                if frame is None:
                    continue  # malformed: an older frame of the node may still be good
                if frame.node_id in latest:
                    self.counters["input_coalesced"] += 1
                else:
                    latest[frame.node_id] = (frame, msg)
        # oldest sweep first: the last map published holds every newest sweep
        order = sorted(latest.values(), key=lambda fm: fm[0].sweep_end_wall_s)
        maps = 0
        for frame, msg in order:
            self._published_wall_s[frame.node_id] = msg.t_wall_s
            maps += self._estimate(frame)
        if self.forward_echoes:  # after the maps: viewers can wait, the map should not
            for _, msg in order:
                self.server.publish(s.TOPIC_ECHOES, msg.body, dict(msg.arrays), key=msg.key)
        self.server.poll(0.0)
        if maps and not self._input_waiting():
            self.estimator.idle()  # between sweeps: the next update has less to do
        return maps

    def _input_waiting(self) -> bool:
        """Whether an agent's stream has input queued (the next step has work at once)."""
        return any(c.sub.poll(0, zmq.POLLIN) for c in self.clients)

    def _echo_message(self, ev: StreamEvent) -> s.Message | None:
        """The echoes message an event carries (``None`` for other events, counted)."""
        if ev.kind in INPUT_EVENT_KINDS:
            self.counters[f"input_{ev.kind}"] += 1
            log.info("fusion input %s: %s", ev.kind, ev.detail)
            return None
        if ev.kind not in ("update", "snapshot") or ev.message.topic != s.TOPIC_ECHOES:
            return None
        return ev.message

    def _decode(self, msg: s.Message) -> s.EchoFrame | None:
        try:
            return s.echo_frame_from_message(msg)
        except StreamError as exc:
            self.counters["input_malformed"] += 1
            log.info("fusion dropped an echo frame: %s", exc)
            return None

    def _estimate(self, frame: s.EchoFrame) -> int:
        if frame.truth is not None:
            self._absorb_truth(frame.truth)
        pose = frame.pose or self.poses.get(frame.node_id)
        if pose is not None:
            self.poses[frame.node_id] = pose
        try:
            room = self.estimator.update(frame.node_id, frame.sectors, pose,
                                         frame.sweep_end_wall_s)
        except SectormapError as exc:
            self.counters["estimator_errors"] += 1
            log.info("estimator refused sweep %d of node %d: %s", frame.sweep_id,
                     frame.node_id, exc)
            return 0
        if self.inputs is not None:
            self.inputs.add(node_id=frame.node_id, sweep_id=frame.sweep_id,
                            sector_echoes=frame.sectors, pose=pose,
                            time_s=frame.sweep_end_wall_s, room_map=room)
        if self.on_step is not None:
            self.on_step(StepResult(node_id=frame.node_id, sweep_id=frame.sweep_id,
                                    sweep_end_s=frame.sweep_end_wall_s, cir=None,
                                    sector_echoes=tuple(frame.sectors), room_map=room,
                                    pose=pose), self._truth_walls)
        self.server.counter_groups["estimator"] = collections.Counter(self.estimator.counters)
        if room is None:
            return 0
        truth = None
        if self._truth_walls is not None:
            truth = {"walls_m": self._truth_walls,
                     "poses": [self._truth_poses[n] for n in sorted(self._truth_poses)]}
        self.server.publish(s.TOPIC_MAP, s.room_map_body(
            room, source_wall_s=frame.sweep_end_wall_s, truth=truth,
            source_published_wall_s=self._published_wall_s.get(frame.node_id)))
        self.counters["maps"] += 1
        poses = (room.poses, room.heading_sigma_deg, room.pose_sigma)
        if poses != self._published_poses:  # the poses or their found σ changed
            self.server.publish(s.TOPIC_POSES, s.poses_body(*poses))
            self._published_poses = poses
        return 1

    def _absorb_truth(self, truth: dict) -> None:
        try:
            parsed = s.truth_from_body({"truth": truth})
        except StreamError:
            self.counters["input_malformed"] += 1
            return
        if parsed is not None:
            self._truth_walls = list(parsed[0])
            for q in parsed[1]:
                self._truth_poses[q.node_id] = s.pose_to_json(q)

    def run(self, *, duration_s: float | None = None,
            stop: Callable[[], bool] = lambda: False) -> None:
        """Fuse until ``stop()`` is true or ``duration_s`` passed."""
        t_end = time.monotonic() + duration_s if duration_s is not None else math.inf
        freeze_startup_objects()
        while not stop() and time.monotonic() < t_end:
            self.step(0.05)


def connect_agents(endpoints: list[tuple[str, str | None]], *,
                   curve: CurveClientKeys | None = None,
                   sync_timeout_s: float = s.DEFAULT_SNAPSHOT_TIMEOUT_S) -> list[StreamClient]:
    """One echoes client per agent ``(pub, snapshot)`` endpoint, synchronised where the
    agent answers within ``sync_timeout_s`` (an agent that does not is used once it
    publishes)."""
    clients = []
    try:
        for pub, snap in endpoints:
            c = StreamClient(pub, snap, topics=(s.TOPIC_ECHOES,), curve=curve)
            clients.append(c)
        for c in clients:
            try:
                c.sync(sync_timeout_s)
            except StreamError as exc:
                # an agent not up yet is not fatal: its updates are used once it publishes
                log.warning("agent %s: no snapshot (%s); continuing without", c.pub_endpoint,
                            exc)
    except BaseException:
        for c in clients:
            c.close()
        raise
    return clients


@dataclass(frozen=True)
class InputReplay:
    """The outcome of replaying an estimator-input recording."""

    entries: int
    identical: int
    mismatched: tuple[int, ...]  # entry numbers whose map differs
    final_map: RoomMap | None
    estimator_counters: dict


def replay_inputs(path: str) -> InputReplay:
    """Feed a recording's estimator inputs, in order, to a new estimator of the recorded
    kind and compare every map with the recorded one, bit for bit."""
    rec = read_inputs(path)
    estimator = make_estimator(rec.estimator, poses=rec.poses, radio=rec.radio)
    identical = 0
    mismatched: list[int] = []
    room = None
    for e in rec.entries:
        assert e.time_s is not None and e.sector_echoes is not None  # read_inputs checks
        out = estimator.update(e.node_id, e.sector_echoes, e.pose, e.time_s)
        room = out if out is not None else room
        if entry_digest(None, None, out) == entry_digest(None, None, e.room_map):
            identical += 1
        else:
            mismatched.append(e.session_seq)
    return InputReplay(entries=len(rec.entries), identical=identical,
                       mismatched=tuple(mismatched), final_map=room,
                       estimator_counters=estimator.counters)
