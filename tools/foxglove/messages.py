"""The Foxglove messages of sectormap's data, shared by the MCAP export and the live bridge.

:class:`FoxgloveChannels` owns one channel per topic in a foxglove-sdk ``Context`` (an MCAP
writer or a WebSocket server attached to that context receives them) and logs sectormap
values on them, each at a log time given in seconds since the epoch on the capture clock.

Frames: ``room`` is node 1's frame (x, y in metres, z up; the frame every map is estimated
in); ``node<N>`` is node N's frame, placed in ``room`` by ``/tf`` (its heading a rotation
about z). Topics, schemas and units: ``docs/foxglove.md``.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from typing import Any

import foxglove
import numpy as np
from foxglove.channels import (
    FrameTransformsChannel,
    PosesInFrameChannel,
    SceneUpdateChannel,
)
from foxglove.messages import (
    ArrowPrimitive,
    Color,
    CubePrimitive,
    FrameTransform,
    FrameTransforms,
    KeyValuePair,
    LinePrimitive,
    LinePrimitiveLineType,
    Point3,
    Pose,
    PosesInFrame,
    Quaternion,
    SceneEntity,
    SceneUpdate,
    TextPrimitive,
    Timestamp,
    Vector3,
)

from sectormap.estimator.types import WALL_NAMES, MapQuality, NodePose, RoomMap
from sectormap.firmware_iface import base as k

ROOM_FRAME = "room"
TOPIC_ROOM = "/room"  # foxglove.SceneUpdate: estimated walls, σ bands, true room, nodes
TOPIC_MAP = "/map"  # JSON sectormap.RoomMap: the map's numbers, for plots and tables
TOPIC_TF = "/tf"  # foxglove.FrameTransforms: room -> node<N>
TOPIC_POSES = "/poses"  # foxglove.PosesInFrame: every node's pose in the room frame
TOPIC_RAYS = "/rays"  # foxglove.SceneUpdate: each sector's strongest echo, coloured by SNR
TOPIC_ECHOES = "/echoes"  # JSON sectormap.Echoes: one node's echoes of one sweep
TOPIC_CIR = "/cir"  # JSON sectormap.CirMagnitude: per-sector CIR magnitude over range
TOPIC_STATUS = "/status"  # JSON sectormap.Status: stream counters (live only)
TOPICS = (TOPIC_ROOM, TOPIC_MAP, TOPIC_TF, TOPIC_POSES, TOPIC_RAYS, TOPIC_ECHOES, TOPIC_CIR,
          TOPIC_STATUS)

DEFAULT_CIR_MAX_RANGE_M = 30.0  # CIR taps kept: one-way range 0 … this (a tap is 1.5 m)
WALL_LINE_M = 0.04  # thickness of the estimated walls' lines
WALL_HEIGHT_M = 0.02  # the σ bands are flat boxes this tall at z = 0
DASH_M, GAP_M = 0.25, 0.15  # the true room's dashes
SNR_RANGE_DB = (0.0, 40.0)  # colour scale of the rays
_VIRIDIS = ((0.267, 0.005, 0.329), (0.229, 0.322, 0.546), (0.128, 0.567, 0.551),
            (0.369, 0.789, 0.383), (0.993, 0.906, 0.144))
_EST = Color(r=0.84, g=0.15, b=0.16, a=1.0)
_BAND = Color(r=0.84, g=0.15, b=0.16, a=0.25)
_TRUTH = Color(r=0.45, g=0.45, b=0.45, a=1.0)
_NODE = Color(r=0.1, g=0.1, b=0.1, a=1.0)


def _schema(title: str, description: str, properties: dict) -> dict:
    return {"title": title, "description": description, "type": "object",
            "properties": properties}


_NUM = {"type": ["number", "null"]}
_NUMS = {"type": "array", "items": _NUM}
_POSE = {"type": "object", "properties": {"node_id": {"type": "integer"}, "x_m": _NUM,
                                          "y_m": _NUM, "heading_deg": _NUM}}
MAP_SCHEMA = _schema("sectormap.RoomMap", "The room estimate in node 1's frame (m)", {
    "walls_m": {**_NUMS, "description": "x_left, x_right, y_bottom, y_top (null: unobserved)"},
    "sigma_m": {**_NUMS, "description": "1-sigma of each wall, same order"},
    "width_m": _NUM, "length_m": _NUM, "method": {"type": "string"},
    "quality": {"type": "integer"}, "quality_flags": {"type": "array",
                                                      "items": {"type": "string"}},
    "poses": {"type": "array", "items": _POSE},
    "node_id": {"type": ["integer", "null"]}, "sweep_id": {"type": ["integer", "null"]},
    "truth_walls_m": _NUMS, "error_m": {**_NUMS, "description": "estimate - truth per wall"},
    "seq": {"type": "integer", "description": "the map's stream sequence number (live)"},
})
ECHOES_SCHEMA = _schema("sectormap.Echoes", "One node's detected echoes of one sweep", {
    "node_id": {"type": "integer"}, "sweep_id": {"type": "integer"}, "pose": _POSE,
    "strongest_range_m": {**_NUMS, "description": "per sector 0..7, one-way range (m)"},
    "strongest_snr_db": {**_NUMS, "description": "per sector 0..7 (dB)"},
    "sectors": {"type": "array", "items": {"type": "object"}},
})
CIR_SCHEMA = _schema("sectormap.CirMagnitude", "Per-sector CIR magnitude over range", {
    "node_id": {"type": "integer"}, "sweep_id": {"type": "integer"},
    "range_m": {**_NUMS, "description": "one-way range of each tap (m)"},
    "sectors": {"type": "array", "items": {"type": "object", "properties": {
        "sector": {"type": "integer"}, "magnitude_db": _NUMS, "noise_db": _NUM}}},
})
STATUS_SCHEMA = _schema("sectormap.Status", "Map stream counters and quality", {
    "counters": {"type": "object"}, "last_seq": {"type": "object"},
    "client": {"type": "object"}, "quality_flags": {"type": "array"},
})


# --- small conversions ---------------------------------------------------------------------
def log_time_ns(t_s: float) -> int:
    """An MCAP log time (ns since the epoch) of a time in s since the epoch."""
    return int(round(t_s * 1e9))


def _ts(t_s: float) -> Timestamp:
    sec = math.floor(t_s)
    return Timestamp(sec, min(int(round((t_s - sec) * 1e9)), 999_999_999))


def _quat(heading_deg: float) -> Quaternion:
    h = math.radians(heading_deg) / 2.0
    return Quaternion(x=0.0, y=0.0, z=math.sin(h), w=math.cos(h))


def _pose(x: float, y: float, heading_deg: float = 0.0, z: float = 0.0) -> Pose:
    return Pose(position=Vector3(x=x, y=y, z=z), orientation=_quat(heading_deg))


def _num(v: float) -> float | None:
    """A float for JSON: NaN/inf become null (JSON has no NaN)."""
    v = float(v)
    return v if math.isfinite(v) else None


def pose_json(p: NodePose) -> dict:
    return {"node_id": int(p.node_id), "x_m": _num(p.x_m), "y_m": _num(p.y_m),
            "heading_deg": None if p.heading_deg is None else _num(p.heading_deg)}


def snr_color(snr_db: float, lo: float = SNR_RANGE_DB[0], hi: float = SNR_RANGE_DB[1]
              ) -> Color:
    """A viridis-like colour of an SNR on the scale ``lo`` … ``hi`` dB."""
    f = min(max((snr_db - lo) / (hi - lo), 0.0), 1.0) * (len(_VIRIDIS) - 1)
    i = min(int(f), len(_VIRIDIS) - 2)
    a, b, t = _VIRIDIS[i], _VIRIDIS[i + 1], f - i
    return Color(r=a[0] + t * (b[0] - a[0]), g=a[1] + t * (b[1] - a[1]),
                 b=a[2] + t * (b[2] - a[2]), a=1.0)


def _dashed(corners: Sequence[tuple[float, float]]) -> list[Point3]:
    """LineList points of a closed polygon drawn in dashes."""
    pts: list[Point3] = []
    for (xa, ya), (xb, yb) in zip(corners, [*corners[1:], corners[0]], strict=True):
        length = math.hypot(xb - xa, yb - ya)
        s = 0.0
        while s < length:
            e = min(s + DASH_M, length)
            for d in (s, e):
                pts.append(Point3(x=xa + (xb - xa) * d / length, y=ya + (yb - ya) * d / length,
                                  z=0.0))
            s = e + GAP_M
    return pts


# --- scene entities --------------------------------------------------------------------------
def room_entities(room: RoomMap, t_s: float, truth_walls: Sequence[float] | None = None
                  ) -> list[SceneEntity]:
    """The ``/room`` entities of a map: ``room`` (estimated walls as a closed line when all
    four are observed, a flat box of ±σ on every wall whose σ is known, a label per wall),
    ``truth`` (the true room, dashed, when known) and ``nodes`` (an arrow per node along its
    heading, labelled)."""
    ts = _ts(t_s)
    walls, sigma = room.walls_m, room.sigma_m
    lines, cubes, texts = [], [], []
    if all(math.isfinite(w) for w in walls):
        x0, x1, y0, y1 = walls
        lines.append(LinePrimitive(
            type=LinePrimitiveLineType.LineLoop, pose=_pose(0.0, 0.0), thickness=WALL_LINE_M,
            points=[Point3(x=x0, y=y0, z=0.0), Point3(x=x1, y=y0, z=0.0),
                    Point3(x=x1, y=y1, z=0.0), Point3(x=x0, y=y1, z=0.0)], color=_EST))
        for i, (w, sd) in enumerate(zip(walls, sigma, strict=True)):
            if i < 2:  # an x wall runs along y
                centre, size = (w, (y0 + y1) / 2), (2 * sd, y1 - y0)
            else:
                centre, size = ((x0 + x1) / 2, w), (x1 - x0, 2 * sd)
            if math.isfinite(sd) and sd > 0:
                cubes.append(CubePrimitive(pose=_pose(*centre),
                                           size=Vector3(x=size[0], y=size[1], z=WALL_HEIGHT_M),
                                           color=_BAND))
            texts.append(TextPrimitive(
                pose=_pose(*centre, z=0.05), billboard=True, font_size=12.0,
                scale_invariant=True, color=_EST,
                text=f"{WALL_NAMES[i]} {w:+.2f} ± {sd:.2f} m" if math.isfinite(sd)
                else f"{WALL_NAMES[i]} {w:+.2f} m"))
    quality = [f.name for f in MapQuality if f and f in room.quality]
    meta = [KeyValuePair(key="method", value=str(room.method)),
            KeyValuePair(key="quality", value=",".join(quality) or "OK")]
    meta += [KeyValuePair(key=f"{n}_m", value=repr(float(w)))
             for n, w in zip(WALL_NAMES, walls, strict=True)]
    meta += [KeyValuePair(key=f"{n}_sigma_m", value=repr(float(sd)))
             for n, sd in zip(WALL_NAMES, sigma, strict=True)]
    out = [SceneEntity(timestamp=ts, frame_id=ROOM_FRAME, id="room", lines=lines, cubes=cubes,
                       texts=texts, metadata=meta)]
    if truth_walls is not None:
        x0, x1, y0, y1 = truth_walls
        out.append(SceneEntity(timestamp=ts, frame_id=ROOM_FRAME, id="truth", lines=[
            LinePrimitive(type=LinePrimitiveLineType.LineList, pose=_pose(0.0, 0.0),
                          thickness=0.02, points=_dashed([(x0, y0), (x1, y0), (x1, y1),
                                                          (x0, y1)]), color=_TRUTH)]))
    out.append(node_entity(room.poses, t_s))
    return out


def node_entity(poses: Iterable[NodePose], t_s: float) -> SceneEntity:
    arrows, texts = [], []
    for p in poses:
        arrows.append(ArrowPrimitive(pose=_pose(p.x_m, p.y_m, p.heading_deg, 0.05),
                                     shaft_length=0.35, shaft_diameter=0.06, head_length=0.15,
                                     head_diameter=0.15, color=_NODE))
        texts.append(TextPrimitive(pose=_pose(p.x_m, p.y_m, z=0.3), billboard=True,
                                   font_size=14.0, scale_invariant=True, color=_NODE,
                                   text=f"node {p.node_id}"))
    return SceneEntity(timestamp=_ts(t_s), frame_id=ROOM_FRAME, id="nodes", arrows=arrows,
                       texts=texts)


def strongest(sectors: Iterable[Any]) -> dict[int, Any]:
    """Each sector's strongest echo of non-negative RTT (the leakage residue dropped)."""
    out = {}
    for se in sectors:
        echoes = [e for e in se.echoes if e.rtt_s >= 0]
        if echoes:
            out[int(se.sector)] = max(echoes, key=lambda e: abs(e.amplitude))
    return out


# --- the channels ------------------------------------------------------------------------------
class FoxgloveChannels:
    """One channel per topic of :data:`TOPICS` in ``context``; ``log_*`` log a value.

    ``status``: create the ``/status`` channel (the live bridge's counters)."""

    def __init__(self, context: foxglove.Context, *, status: bool = False,
                 cir_max_range_m: float = DEFAULT_CIR_MAX_RANGE_M) -> None:
        self.cir_max_range_m = float(cir_max_range_m)
        self.room = SceneUpdateChannel(TOPIC_ROOM, context=context)
        self.map = foxglove.Channel(TOPIC_MAP, schema=MAP_SCHEMA, context=context)
        self.tf = FrameTransformsChannel(TOPIC_TF, context=context)
        self.poses = PosesInFrameChannel(TOPIC_POSES, context=context)
        self.rays = SceneUpdateChannel(TOPIC_RAYS, context=context)
        self.echoes = foxglove.Channel(TOPIC_ECHOES, schema=ECHOES_SCHEMA, context=context)
        self.cir = foxglove.Channel(TOPIC_CIR, schema=CIR_SCHEMA, context=context)
        self.status = (foxglove.Channel(TOPIC_STATUS, schema=STATUS_SCHEMA, context=context)
                       if status else None)
        self.counts = dict.fromkeys(TOPICS, 0)

    def _count(self, *topics: str) -> None:
        for t in topics:
            self.counts[t] += 1

    def log_sweep(self, node_id: int, sweep_id: int, t_s: float, *,
                  sector_echoes: Sequence[Any] | None = None, cir: Any = None,
                  room_map: RoomMap | None = None, pose: NodePose | None = None,
                  truth_walls: Sequence[float] | None = None) -> None:
        """Everything one node's processed sweep becomes, the one rule of the export and
        of a live session: ``/echoes`` and ``/rays`` of its echoes, ``/cir`` of its CIR and,
        when the estimator made a map with it, ``/map``, ``/room``, ``/tf`` and ``/poses``,
        all at ``t_s`` (the sweep's end on the capture clock). ``pose``: the node's known
        pose, else its pose in ``room_map`` — which it is also when the map found the
        headings (the known pose is then in node 1's own frame, not the room's). A pose
        wholly unknown (node 2's, to be found) places nothing until a map found it."""
        if pose is not None and pose.unknown:
            pose = None
        if room_map is not None and (pose is None or room_map.heading_sigma_deg):
            pose = next((p for p in room_map.poses if p.node_id == node_id), None)
        if sector_echoes is not None:
            self.log_echoes(node_id, sweep_id, sector_echoes, pose, t_s)
        if cir is not None:
            self.log_cir(cir, t_s)
        if room_map is not None:
            self.log_map(room_map, t_s, truth_walls=truth_walls, node_id=node_id,
                         sweep_id=sweep_id)

    def log_map(self, room: RoomMap, t_s: float, *, truth_walls: Sequence[float] | None = None,
                node_id: int | None = None, sweep_id: int | None = None,
                extra: dict | None = None) -> None:
        """``/map``, ``/room``, ``/tf`` and ``/poses`` of one map (``node_id``, ``sweep_id``:
        the sweep it was made with; ``extra``: more fields of ``/map``)."""
        ns = log_time_ns(t_s)
        body = {"walls_m": [_num(w) for w in room.walls_m],
                "sigma_m": [_num(v) for v in room.sigma_m],
                "width_m": _num(room.width_m), "length_m": _num(room.length_m),
                "method": str(room.method), "quality": int(room.quality),
                "quality_flags": [f.name for f in MapQuality if f and f in room.quality],
                "poses": [pose_json(p) for p in room.poses],
                "node_id": node_id, "sweep_id": sweep_id}
        if truth_walls is not None:
            body["truth_walls_m"] = [float(w) for w in truth_walls]
            body["error_m"] = [_num(w - t) for w, t in zip(room.walls_m, truth_walls,
                                                           strict=True)]
        body.update(extra or {})
        self.map.log(body, log_time=ns)
        self.room.log(SceneUpdate(entities=room_entities(room, t_s, truth_walls)), log_time=ns)
        self._count(TOPIC_MAP, TOPIC_ROOM)
        self.log_poses(room.poses, t_s)

    def log_poses(self, poses: Sequence[NodePose], t_s: float) -> None:
        """``/tf`` (room → node<N>) and ``/poses`` of the nodes' poses (a pose wholly unknown,
        node 2's to be found, is left out)."""
        poses = [p for p in poses if not p.unknown]
        if not poses:
            return
        ns, ts = log_time_ns(t_s), _ts(t_s)
        self.tf.log(FrameTransforms(transforms=[
            FrameTransform(timestamp=ts, parent_frame_id=ROOM_FRAME,
                           child_frame_id=f"node{p.node_id}",
                           translation=Vector3(x=p.x_m, y=p.y_m, z=0.0),
                           rotation=_quat(p.heading_deg)) for p in poses]), log_time=ns)
        self.poses.log(PosesInFrame(timestamp=ts, frame_id=ROOM_FRAME, poses=[
            _pose(p.x_m, p.y_m, p.heading_deg) for p in poses]), log_time=ns)
        self._count(TOPIC_TF, TOPIC_POSES)

    def log_echoes(self, node_id: int, sweep_id: int, sectors: Sequence[Any],
                   pose: NodePose | None, t_s: float) -> None:
        """``/echoes`` of one node's sweep, and ``/rays`` when its pose is known: from the
        node, a line per sector to its strongest echo's range along the sector's boresight,
        coloured by the echo's SNR (:data:`SNR_RANGE_DB`). A pose wholly unknown is no
        pose: no rays."""
        if pose is not None and pose.unknown:
            pose = None
        ns = log_time_ns(t_s)
        best = strongest(sectors)
        body = {
            "node_id": int(node_id), "sweep_id": int(sweep_id),
            "pose": None if pose is None else pose_json(pose),
            "strongest_range_m": [_num(best[i].range_m) if i in best else None
                                  for i in range(k.N_SECTORS)],
            "strongest_snr_db": [_num(best[i].snr_db) if i in best else None
                                 for i in range(k.N_SECTORS)],
            "sectors": [{"sector": int(se.sector), "noise_floor_db": _num(se.noise_floor_db),
                         "flags": int(se.flags), "echoes": [
                             {"rtt_s": _num(e.rtt_s), "range_m": _num(e.range_m),
                              "sigma_s": _num(e.sigma_s), "snr_db": _num(e.snr_db),
                              "amplitude_db": _num(20 * math.log10(max(abs(e.amplitude),
                                                                       1e-30))),
                              "flags": int(e.flags)} for e in se.echoes]}
                        for se in sectors]}
        self.echoes.log(body, log_time=ns)
        self._count(TOPIC_ECHOES)
        if pose is None or pose.heading_deg is None:  # not placed in the room (yet)
            return
        pts, colors = [], []
        for sector, e in sorted(best.items()):
            az = math.radians(pose.heading_deg + sector * k.SECTOR_SPACING_DEG)
            c = snr_color(e.snr_db)
            pts += [Point3(x=pose.x_m, y=pose.y_m, z=0.0),
                    Point3(x=pose.x_m + e.range_m * math.cos(az),
                           y=pose.y_m + e.range_m * math.sin(az), z=0.0)]
            colors += [c, c]
        entity = SceneEntity(timestamp=_ts(t_s), frame_id=ROOM_FRAME, id=f"rays/node{node_id}",
                             lines=[LinePrimitive(type=LinePrimitiveLineType.LineList,
                                                  pose=_pose(0.0, 0.0), thickness=0.03,
                                                  points=pts, colors=colors)] if pts else [])
        self.rays.log(SceneUpdate(entities=[entity]), log_time=ns)
        self._count(TOPIC_RAYS)

    def log_cir(self, cir: Any, t_s: float) -> None:
        """``/cir``: |taps| in dB (power gain relative to TX) of every sector, over the taps
        of one-way range 0 … ``cir_max_range_m``, in range order."""
        rng = np.asarray(cir.delay_s, dtype=float) * k.SPEED_OF_LIGHT_M_S / 2.0
        keep = np.flatnonzero((rng >= 0) & (rng <= self.cir_max_range_m))
        keep = keep[np.argsort(rng[keep], kind="stable")]
        taps = np.asarray(cir.taps)[:, keep]
        mag_db = 20.0 * np.log10(np.maximum(np.abs(taps), 1e-30))
        noise = np.asarray(cir.noise_power, dtype=float).reshape(-1)
        body = {"node_id": int(cir.node_id), "sweep_id": int(cir.sweep_id),
                "range_m": [round(float(r), 4) for r in rng[keep]],
                "sectors": [{"sector": int(s),
                             "magnitude_db": [round(float(v), 3) for v in mag_db[i]],
                             "noise_db": _num(10 * math.log10(noise[i])) if i < len(noise)
                             and noise[i] > 0 else None}
                            for i, s in enumerate(cir.sectors)]}
        self.cir.log(body, log_time=log_time_ns(t_s))
        self._count(TOPIC_CIR)

    def log_status(self, body: dict, t_s: float) -> None:
        if self.status is None:
            return
        self.status.log(body, log_time=log_time_ns(t_s))
        self._count(TOPIC_STATUS)
