"""The map stream's wire schema: multipart ZeroMQ messages ``[topic, JSON header, frames…]``.

One message is a list of byte frames:

* frame 0: the topic, ASCII, one of :data:`TOPICS` (SUB sockets filter on it);
* frame 1: the header, a UTF-8 JSON object (see :func:`encode` and ``docs/stream.md``);
* frames 2…: raw little-endian array data, one frame per entry of ``header["frames"]``,
  each described by its name, numpy dtype string and C-order shape.

Nothing that arrives is unpickled or evaluated: the header is parsed with :func:`json.loads`
(NaN/Infinity rejected), every field is checked for type and range, every binary frame must
have a whitelisted dtype and exactly ``prod(shape) * itemsize`` bytes. Anything else raises
:class:`~sectormap.firmware_iface.errors.StreamError` naming the field and the bad value.

The typed helpers turn the values of the pipeline (``RoomMap``, ``NodePose``,
``SectorEchoes``, ``CIR``) into message bodies and back.
"""

from __future__ import annotations

import json
import math
import re
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from sectormap.dsp.types import CIR, Echo, EchoFlags, SectorEchoes
from sectormap.estimator.geometry import wrap_deg
from sectormap.estimator.types import WALL_NAMES, MapQuality, NodePose, RoomMap
from sectormap.tools.stream.errors import StreamError

# --- schema identity and limits (the one home of the stream's numbers) -------------------
SCHEMA_NAME = "sectormap.stream"
SCHEMA_MAJOR = 1  # incompatible changes bump this; decoders refuse other majors
SCHEMA_MINOR = 3  # compatible additions (new optional fields) bump this; 1: heartbeat "end";
#   2: a pose's heading_deg null (unknown), heading_sigma_deg on map and poses, room_axis_deg;
#   3: a pose's x_m, y_m null with its heading null (node 2's pose unknown), pose_sigma on
#   map and poses
MAX_HEADING_NODES = 64  # node entries a heading_sigma_deg object may hold

TOPIC_MAP = "map"
TOPIC_POSES = "poses"
TOPIC_ECHOES = "echoes"
TOPIC_CIRS = "cirs"
TOPIC_HEARTBEAT = "heartbeat"
TOPICS = (TOPIC_MAP, TOPIC_POSES, TOPIC_ECHOES, TOPIC_CIRS, TOPIC_HEARTBEAT)

MAX_HEADER_BYTES = 256 * 1024  # a map header is ~1 kB; anything near this is malformed
MAX_FRAMES = 16  # binary frames a message may carry
MAX_FRAME_BYTES = 64 * 1024 * 1024  # one binary frame (a CIR of 8 x 1024 c8 is 64 kB)
MAX_NDIM = 4
MAX_KEY_CHARS = 64
PUBLISHER_ID_HEX_CHARS = 32  # 128-bit random id, new on every publisher start

# Little-endian (or byte-order-free) plain numeric dtypes only: never object or void.
ALLOWED_DTYPES = frozenset({
    "|u1", "|i1", "|b1", "<u2", "<i2", "<u4", "<i4", "<u8", "<i8",
    "<f4", "<f8", "<c8", "<c16",
})

_PUBLISHER_RE = re.compile("^[0-9a-f]{" + str(PUBLISHER_ID_HEX_CHARS) + "}$")
_NAME_RE = re.compile(r"^[A-Za-z_][A-Za-z0-9_]{0,63}$")


@dataclass(frozen=True)
class Message:
    """One decoded stream message.

    ``seq`` counts messages of this ``topic`` from this ``publisher`` (1, 2, …, no gaps at
    the sender). ``t_mono_s`` is the publisher's ``time.monotonic()`` and ``t_wall_s`` its
    ``time.time()`` when the message was encoded, in seconds. ``key`` names the entity the
    message is about within its topic (``"node1"`` for per-node topics, ``""`` otherwise);
    a snapshot holds the latest message of every (topic, key). ``arrays`` maps each binary
    frame's name to a read-only numpy array of the dtype and shape the header declared.
    """

    topic: str
    publisher: str
    seq: int
    t_mono_s: float
    t_wall_s: float
    key: str = ""
    body: dict = field(default_factory=dict)
    arrays: dict[str, np.ndarray] = field(default_factory=dict, repr=False)
    minor: int = SCHEMA_MINOR


# --- encoding ----------------------------------------------------------------------------
def encode(topic: str, *, publisher: str, seq: int, t_mono_s: float, t_wall_s: float,
           body: dict | None = None, arrays: dict[str, np.ndarray] | None = None,
           key: str = "") -> list[bytes]:
    """Encode one message into its frames ``[topic, header, *binary frames]``.

    ``arrays`` values are converted to little-endian, C-contiguous data; their dtype must be
    one of :data:`ALLOWED_DTYPES` once made little-endian. ``body`` must be JSON-serialisable
    with finite floats. Raises :class:`StreamError` on anything the decoder would refuse.
    """
    _check_topic(topic)
    if not (isinstance(publisher, str) and _PUBLISHER_RE.fullmatch(publisher)):
        raise StreamError(f"publisher id must be {PUBLISHER_ID_HEX_CHARS} lower-case hex "
                          f"characters, got {publisher!r}")
    if not _is_int(seq) or seq < 0:
        raise StreamError(f"seq must be an integer >= 0, got {seq!r}")
    frames_meta = []
    payload = []
    for name, arr in (arrays or {}).items():
        if not (isinstance(name, str) and _NAME_RE.fullmatch(name)):
            raise StreamError(f"frame name must be an identifier, got {name!r}")
        a = np.asarray(arr)
        a = np.ascontiguousarray(a.astype(a.dtype.newbyteorder("<"), copy=False))
        dtype = a.dtype.str
        if dtype not in ALLOWED_DTYPES:
            raise StreamError(f"frame {name!r}: dtype {dtype!r} is not allowed "
                              f"(allowed: {sorted(ALLOWED_DTYPES)})")
        if a.ndim > MAX_NDIM:
            raise StreamError(f"frame {name!r}: {a.ndim} dimensions exceed {MAX_NDIM}")
        frames_meta.append({"name": name, "dtype": dtype, "shape": list(a.shape)})
        payload.append(a.tobytes())
    if len(payload) > MAX_FRAMES:
        raise StreamError(f"{len(payload)} binary frames exceed the limit of {MAX_FRAMES}")
    header = {
        "schema": SCHEMA_NAME, "major": SCHEMA_MAJOR, "minor": SCHEMA_MINOR,
        "topic": topic, "key": key, "publisher": publisher, "seq": int(seq),
        "t_mono_s": float(t_mono_s), "t_wall_s": float(t_wall_s),
        "frames": frames_meta, "body": body if body is not None else {},
    }
    try:
        text = json.dumps(header, allow_nan=False, separators=(",", ":"))
    except (TypeError, ValueError) as exc:
        raise StreamError(f"{topic} message body is not finite JSON: {exc}") from exc
    head = text.encode("utf-8")
    if len(head) > MAX_HEADER_BYTES:
        raise StreamError(f"{topic} header is {len(head)} bytes, above {MAX_HEADER_BYTES}")
    return [topic.encode("ascii"), head, *payload]


# --- decoding ----------------------------------------------------------------------------
def decode(frames: list[bytes] | tuple[bytes, ...]) -> Message:
    """Decode and validate the frames of one message. Raises :class:`StreamError`."""
    if not isinstance(frames, list | tuple) or len(frames) < 2:
        n = len(frames) if isinstance(frames, list | tuple) else type(frames).__name__
        raise StreamError(f"a message has at least 2 frames (topic, header), got {n}")
    frames = [bytes(f) for f in frames]
    try:
        topic = frames[0].decode("ascii")
    except UnicodeDecodeError as exc:
        raise StreamError(f"topic frame is not ASCII: {frames[0][:40]!r}") from exc
    _check_topic(topic)
    head = frames[1]
    if len(head) > MAX_HEADER_BYTES:
        raise StreamError(f"header is {len(head)} bytes, above {MAX_HEADER_BYTES}")
    try:
        header = json.loads(head.decode("utf-8"), parse_constant=_reject_constant)
    except (UnicodeDecodeError, ValueError, RecursionError) as exc:
        raise StreamError(f"header is not valid UTF-8 JSON: {exc}") from exc
    if not isinstance(header, dict):
        raise StreamError(f"header must be a JSON object, got {type(header).__name__}")
    if header.get("schema") != SCHEMA_NAME:
        raise StreamError(f"header.schema must be {SCHEMA_NAME!r}, got "
                          f"{header.get('schema')!r}")
    major = header.get("major")
    if major != SCHEMA_MAJOR or not _is_int(major):
        raise StreamError(f"header.major {major!r} is not supported (this decoder reads "
                          f"major {SCHEMA_MAJOR})")
    minor = header.get("minor")
    if not _is_int(minor) or minor < 0:
        raise StreamError(f"header.minor must be an integer >= 0, got {minor!r}")
    if header.get("topic") != topic:
        raise StreamError(f"header.topic {header.get('topic')!r} differs from the topic "
                          f"frame {topic!r}")
    publisher = header.get("publisher")
    if not (isinstance(publisher, str) and _PUBLISHER_RE.fullmatch(publisher)):
        raise StreamError(f"header.publisher must be {PUBLISHER_ID_HEX_CHARS} hex "
                          f"characters, got {publisher!r}")
    seq = header.get("seq")
    if not _is_int(seq) or seq < 0:
        raise StreamError(f"header.seq must be an integer >= 0, got {seq!r}")
    key = header.get("key", "")
    if not isinstance(key, str) or len(key) > MAX_KEY_CHARS:
        raise StreamError(f"header.key must be a string of at most {MAX_KEY_CHARS} "
                          f"characters, got {key!r}")
    t_mono_s = _finite(header.get("t_mono_s"), "header.t_mono_s")
    t_wall_s = _finite(header.get("t_wall_s"), "header.t_wall_s")
    body = header.get("body", {})
    if not isinstance(body, dict):
        raise StreamError(f"header.body must be a JSON object, got {type(body).__name__}")
    meta = header.get("frames", [])
    if not isinstance(meta, list) or len(meta) > MAX_FRAMES:
        raise StreamError(f"header.frames must be a list of at most {MAX_FRAMES} entries, "
                          f"got {meta!r:.80}")
    if len(meta) != len(frames) - 2:
        raise StreamError(f"header describes {len(meta)} binary frames but the message "
                          f"carries {len(frames) - 2}")
    arrays: dict[str, np.ndarray] = {}
    for i, (desc, data) in enumerate(zip(meta, frames[2:], strict=True)):
        name, arr = _decode_frame(i, desc, data)
        if name in arrays:
            raise StreamError(f"header.frames[{i}]: duplicate frame name {name!r}")
        arrays[name] = arr
    return Message(topic=topic, publisher=publisher, seq=seq, t_mono_s=t_mono_s,
                   t_wall_s=t_wall_s, key=key, body=body, arrays=arrays, minor=minor)


def _decode_frame(i: int, desc: Any, data: bytes) -> tuple[str, np.ndarray]:
    if not isinstance(desc, dict):
        raise StreamError(f"header.frames[{i}] must be an object, got {desc!r:.80}")
    name = desc.get("name")
    if not (isinstance(name, str) and _NAME_RE.fullmatch(name)):
        raise StreamError(f"header.frames[{i}].name must be an identifier, got {name!r:.80}")
    dtype = desc.get("dtype")
    if dtype not in ALLOWED_DTYPES:
        raise StreamError(f"frame {name!r}: dtype {dtype!r:.40} is not allowed "
                          f"(allowed: {sorted(ALLOWED_DTYPES)})")
    shape = desc.get("shape")
    if (not isinstance(shape, list) or len(shape) > MAX_NDIM
            or not all(_is_int(n) and 0 <= n <= MAX_FRAME_BYTES for n in shape)):
        raise StreamError(f"frame {name!r}: shape must be a list of at most {MAX_NDIM} "
                          f"integers >= 0, got {shape!r:.80}")
    itemsize = np.dtype(dtype).itemsize
    expected = math.prod(shape) * itemsize
    if expected > MAX_FRAME_BYTES:
        raise StreamError(f"frame {name!r}: {expected} bytes exceed {MAX_FRAME_BYTES}")
    if len(data) != expected:
        raise StreamError(f"frame {name!r}: dtype {dtype} shape {shape} needs {expected} "
                          f"bytes, the frame has {len(data)}")
    arr = np.frombuffer(data, dtype=np.dtype(dtype)).reshape(shape)
    return name, arr


def _reject_constant(name: str) -> None:
    raise ValueError(f"non-finite number {name} in JSON")


def _check_topic(topic: object) -> None:
    if topic not in TOPICS:
        raise StreamError(f"unknown topic {topic!r:.60}; topics are {', '.join(TOPICS)}")


def _is_int(v: object) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _is_num(v: object) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool)


def _finite(v: object, what: str) -> float:
    if not _is_num(v) or not math.isfinite(v):
        raise StreamError(f"{what} must be a finite number, got {v!r:.60}")
    return float(v)


def _get(body: dict, name: str, what: str) -> Any:
    if name not in body:
        raise StreamError(f"{what}: field {name!r} is missing")
    return body[name]


def _floats(v: object, n: int | None, what: str, nullable: bool = False) -> tuple[float, ...]:
    """A list of finite numbers (``null`` read as NaN when ``nullable``)."""
    if not isinstance(v, list) or (n is not None and len(v) != n):
        raise StreamError(f"{what} must be a list of {n if n is not None else 'N'} numbers, "
                          f"got {v!r:.80}")
    return tuple(math.nan if (x is None and nullable) else _finite(x, what) for x in v)


def _null_if_nan(v: float) -> float | None:
    """A finite float, or ``None`` (JSON null) for NaN and ±inf: "not known"."""
    return float(v) if math.isfinite(v) else None


def _finite_or_nan(v: object, what: str) -> float:
    return math.nan if v is None else _finite(v, what)


def _int(v: object, what: str, lo: int = 0) -> int:
    if not _is_int(v) or v < lo:
        raise StreamError(f"{what} must be an integer >= {lo}, got {v!r:.60}")
    return int(v)


def _array(msg: Message, name: str, dtype: str, ndim: int) -> np.ndarray:
    arr = msg.arrays.get(name)
    if arr is None:
        raise StreamError(f"{msg.topic} message: binary frame {name!r} is missing")
    if arr.dtype.str != dtype or arr.ndim != ndim:
        raise StreamError(f"{msg.topic} message: frame {name!r} must be {dtype} with {ndim} "
                          f"dimensions, got {arr.dtype.str} shape {list(arr.shape)}")
    return arr


# --- typed bodies ------------------------------------------------------------------------
def node_key(node_id: int) -> str:
    """The ``key`` of a per-node message (``"node1"``)."""
    return f"node{int(node_id)}"


def pose_to_json(pose: NodePose) -> dict:
    """A pose's JSON object; ``heading_deg`` null when unknown (node 1's, minor 2);
    ``x_m``, ``y_m`` and ``heading_deg`` all null when the whole pose is unknown (node 2's
    relative to node 1, minor 3)."""
    return {"node_id": int(pose.node_id),
            "x_m": None if pose.x_m is None else float(pose.x_m),
            "y_m": None if pose.y_m is None else float(pose.y_m),
            "heading_deg": None if pose.heading_deg is None else float(pose.heading_deg)}


def pose_from_json(d: object, what: str = "pose") -> NodePose:
    """The :class:`NodePose` of a pose object: ``heading_deg`` absent is 0 (minor 0-1),
    null is unknown (``None``: the room's orientation is to be found); ``x_m`` and ``y_m``
    null (both, and only with ``heading_deg`` null: minor 3) is a pose wholly unknown."""
    if not isinstance(d, dict):
        raise StreamError(f"{what} must be an object, got {d!r:.60}")
    heading = d.get("heading_deg", 0.0)
    node_id = _int(_get(d, "node_id", what), f"{what}.node_id")
    x, y = _get(d, "x_m", what), _get(d, "y_m", what)
    if x is None or y is None:
        if not (x is None and y is None and heading is None):
            raise StreamError(f"{what}: x_m and y_m may be null only both and with "
                              f"heading_deg null (a pose wholly unknown), got x_m {x!r:.20}, "
                              f"y_m {y!r:.20}, heading_deg {heading!r:.20}")
        return NodePose(node_id=node_id, x_m=None, y_m=None, heading_deg=None)
    return NodePose(node_id=node_id,
                    x_m=_finite(_get(d, "x_m", what), f"{what}.x_m"),
                    y_m=_finite(_get(d, "y_m", what), f"{what}.y_m"),
                    heading_deg=None if heading is None else
                    _finite(heading, f"{what}.heading_deg"))


def heading_sigma_json(sigma_deg: dict[int, float]) -> dict[str, float | None]:
    """``heading_sigma_deg`` on the wire: node id (a string) → 1-σ (deg), ``null`` when the
    fit gave no bound (∞)."""
    return {str(int(n)): _null_if_nan(float(v)) for n, v in sorted(sigma_deg.items())}


def _node_keyed(body: dict, name: str, what: str) -> list[tuple[str, object]]:
    """The (node id string, value) items of the optional object ``body[name]`` keyed by
    node id (``heading_sigma_deg``, ``pose_sigma``): at most :data:`MAX_HEADING_NODES`,
    each key a decimal node id."""
    raw = body.get(name, {})
    if not isinstance(raw, dict) or len(raw) > MAX_HEADING_NODES:
        raise StreamError(f"{what}.{name} must be an object of at most "
                          f"{MAX_HEADING_NODES} node ids, got {raw!r:.60}")
    for key in raw:
        if not (key.isascii() and key.isdigit() and len(key) <= 9):
            raise StreamError(f"{what}.{name} key must be a node id, got {key!r:.20}")
    return list(raw.items())


def heading_sigma_from_body(body: dict, what: str) -> dict[int, float]:
    """The ``heading_sigma_deg`` of a map or poses body (absent: ``{}``, the headings were
    given); ``null`` values read as ∞."""
    out = {}
    for key, v in _node_keyed(body, "heading_sigma_deg", what):
        sigma = math.inf if v is None else _finite(v, f"{what}.heading_sigma_deg[{key}]")
        if sigma < 0:
            raise StreamError(f"{what}.heading_sigma_deg[{key}] must be >= 0, got {sigma}")
        out[int(key)] = sigma
    return out


def pose_sigma_json(pose_sigma: dict[int, tuple[float, float, float]]
                    ) -> dict[str, list[float | None]]:
    """``pose_sigma`` on the wire: node id (a string) → ``[σx_m, σy_m, σheading_deg]`` of a
    pose the estimator found, ``null`` for a σ the fit gave no bound (∞)."""
    return {str(int(n)): [_null_if_nan(float(v)) for v in sig]
            for n, sig in sorted(pose_sigma.items())}


def pose_sigma_from_body(body: dict, what: str) -> dict[int, tuple[float, float, float]]:
    """The ``pose_sigma`` of a map or poses body (minor 3; absent: ``{}``, every pose was
    given); ``null`` values read as ∞."""
    out = {}
    for key, v in _node_keyed(body, "pose_sigma", what):
        sig = tuple(math.inf if x is None else x
                    for x in (v if isinstance(v, list) else [None] * 4))
        if len(sig) != 3 or not all(_is_num(x) and not math.isnan(x) and x >= 0
                                    for x in sig):
            raise StreamError(f"{what}.pose_sigma[{key}] must be [σx_m, σy_m, "
                              f"σheading_deg], each >= 0 or null, got {v!r:.60}")
        out[int(key)] = (float(sig[0]), float(sig[1]), float(sig[2]))
    return out


def room_map_body(room: RoomMap, *, source_wall_s: float | None = None,
                  truth: dict | None = None, source_published_wall_s: float | None = None
                  ) -> dict:
    """Body of a ``map`` message.

    ``source_wall_s``: wall-clock time (s since epoch) of the last sample of the newest
    sweep the map used, so a subscriber can measure end-to-end latency;
    ``source_published_wall_s``: when that sweep's echoes were published by its agent.
    ``truth``: ground truth when the source is simulated,
    ``{"walls_m": [4], "poses": [pose…]}``.
    """
    # the fields of RoomMap.to_dict(), built directly (asdict deep-copies: ~1 ms a map);
    # an unobserved wall is NaN in a RoomMap and null on the wire (JSON has no NaN)
    body = {
        "walls_m": [_null_if_nan(v) for v in room.walls_m],
        "sigma_m": [_null_if_nan(v) for v in room.sigma_m],
        "width_m": _null_if_nan(room.width_m),
        "length_m": _null_if_nan(room.length_m),
        "poses": [pose_to_json(p) for p in room.poses],
        "wall_distances_m": {str(n): [_null_if_nan(v) for v in d]
                             for n, d in room.wall_distances_m.items()},
        "method": str(room.method),
        "sweeps": [[int(n), int(s)] for n, s in room.sweeps],
        "quality": int(room.quality),
        "quality_flags": [f.name for f in MapQuality if f and f in room.quality],
        "extras": _jsonable(room.extras),
        "heading_sigma_deg": heading_sigma_json(room.heading_sigma_deg),
        "room_axis_deg": room.room_axis_deg,
    }
    if room.pose_sigma:  # minor 3: node 2's pose was found
        body["pose_sigma"] = pose_sigma_json(room.pose_sigma)
    if source_wall_s is not None:
        body["source_wall_s"] = float(source_wall_s)
    if source_published_wall_s is not None:
        body["source_published_wall_s"] = float(source_published_wall_s)
    if truth is not None:
        body["truth"] = truth
    return body


def room_map_from_message(msg: Message) -> RoomMap:
    """The :class:`RoomMap` carried by a ``map`` message (validated)."""
    if msg.topic != TOPIC_MAP:
        raise StreamError(f"expected a {TOPIC_MAP} message, got {msg.topic}")
    b, what = msg.body, "map body"
    walls = _floats(_get(b, "walls_m", what), 4, f"{what}.walls_m", nullable=True)
    sigma = _floats(_get(b, "sigma_m", what), 4, f"{what}.sigma_m", nullable=True)
    if any(s < 0 for s in sigma):
        raise StreamError(f"{what}.sigma_m must be >= 0, got {list(sigma)}")
    poses_raw = _get(b, "poses", what)
    if not isinstance(poses_raw, list):
        raise StreamError(f"{what}.poses must be a list, got {poses_raw!r:.60}")
    poses = tuple(pose_from_json(p, f"{what}.poses[{i}]") for i, p in enumerate(poses_raw))
    wd_raw = b.get("wall_distances_m", {})
    if not isinstance(wd_raw, dict):
        raise StreamError(f"{what}.wall_distances_m must be an object, got {wd_raw!r:.60}")
    wall_distances = {}
    for k, v in wd_raw.items():
        if not (k.isascii() and k.isdigit()):
            raise StreamError(f"{what}.wall_distances_m key must be a node id, got {k!r:.20}")
        wall_distances[int(k)] = _floats(v, 4, f"{what}.wall_distances_m[{k}]",
                                         nullable=True)
    method = _get(b, "method", what)
    if not isinstance(method, str):
        raise StreamError(f"{what}.method must be a string, got {method!r:.60}")
    sweeps_raw = b.get("sweeps", [])
    if not isinstance(sweeps_raw, list) or not all(
            isinstance(p, list) and len(p) == 2 and all(_is_int(x) for x in p)
            for p in sweeps_raw):
        raise StreamError(f"{what}.sweeps must be a list of [node_id, sweep_id], got "
                          f"{sweeps_raw!r:.80}")
    quality = _int(b.get("quality", 0), f"{what}.quality")
    extras = b.get("extras", {})
    if not isinstance(extras, dict):
        raise StreamError(f"{what}.extras must be an object, got {extras!r:.60}")
    heading_sigma = heading_sigma_from_body(b, what)
    ids = {p.node_id for p in poses}
    if not set(heading_sigma) <= ids or any(
            p.heading_deg is None for p in poses if p.node_id in heading_sigma):
        raise StreamError(f"{what}.heading_sigma_deg names node(s) {sorted(heading_sigma)} "
                          f"without a heading among the poses {sorted(ids)}")
    pose_sigma = _checked_pose_sigma(b, what, poses)
    room = RoomMap(walls_m=walls, sigma_m=sigma, poses=poses,  # type: ignore[arg-type]
                   wall_distances_m=wall_distances, method=method,  # type: ignore[arg-type]
                   sweeps=tuple((int(n), int(s)) for n, s in sweeps_raw),
                   quality=MapQuality(quality & _ALL_QUALITY), extras=extras,
                   heading_sigma_deg=heading_sigma, pose_sigma=pose_sigma)
    axis = b.get("room_axis_deg")
    if axis is not None:
        axis = _finite(axis, f"{what}.room_axis_deg")
        if not 0.0 <= axis < 90.0:
            raise StreamError(f"{what}.room_axis_deg must be in [0, 90), got {axis}")
        found = room.room_axis_deg
        if found is None or abs(float(wrap_deg((axis - found) * 4.0))) > 4e-6:
            raise StreamError(f"{what}.room_axis_deg {axis} disagrees with node 1's found "
                              f"heading ({found})")
    return room


_ALL_QUALITY = sum(int(f) for f in MapQuality)


def _checked_pose_sigma(body: dict, what: str, poses: tuple[NodePose, ...]
                        ) -> dict[int, tuple[float, float, float]]:
    """``pose_sigma`` of a body, naming only nodes whose pose it carries (found: known)."""
    pose_sigma = pose_sigma_from_body(body, what)
    known = {p.node_id for p in poses if not p.unknown}
    if not set(pose_sigma) <= known:
        raise StreamError(f"{what}.pose_sigma names node(s) {sorted(pose_sigma)} without a "
                          f"found pose among the poses {sorted(known)}")
    return pose_sigma


def truth_body(walls_m: tuple[float, float, float, float], poses: list[NodePose]) -> dict:
    """The ``truth`` object of a simulated source: true walls and poses in node-1 frame."""
    return {"walls_m": [float(w) for w in walls_m], "poses": [pose_to_json(p) for p in poses]}


def truth_from_body(body: dict) -> tuple[tuple[float, ...], tuple[NodePose, ...]] | None:
    """``(walls_m, poses)`` of a ``truth`` object, or ``None`` when the body has none."""
    t = body.get("truth")
    if t is None:
        return None
    if not isinstance(t, dict):
        raise StreamError(f"truth must be an object, got {t!r:.60}")
    walls = _floats(_get(t, "walls_m", "truth"), 4, "truth.walls_m")
    poses_raw = t.get("poses", [])
    if not isinstance(poses_raw, list):
        raise StreamError(f"truth.poses must be a list, got {poses_raw!r:.60}")
    return walls, tuple(pose_from_json(p, "truth.poses") for p in poses_raw)


def poses_body(poses: list[NodePose] | tuple[NodePose, ...],
               heading_sigma_deg: dict[int, float] | None = None,
               pose_sigma: dict[int, tuple[float, float, float]] | None = None) -> dict:
    """Body of a ``poses`` message; ``heading_sigma_deg``: the 1-σ of the headings the
    estimator found (a map's), omitted when none was; ``pose_sigma``: (σx m, σy m,
    σheading deg) of the poses it found (node 2's given as unknown; minor 3), omitted when
    none was."""
    body: dict = {"poses": [pose_to_json(p) for p in poses]}
    if heading_sigma_deg:
        body["heading_sigma_deg"] = heading_sigma_json(heading_sigma_deg)
    if pose_sigma:
        body["pose_sigma"] = pose_sigma_json(pose_sigma)
    return body


def poses_from_message(msg: Message) -> tuple[NodePose, ...]:
    if msg.topic != TOPIC_POSES:
        raise StreamError(f"expected a {TOPIC_POSES} message, got {msg.topic}")
    raw = _get(msg.body, "poses", "poses body")
    if not isinstance(raw, list):
        raise StreamError(f"poses body.poses must be a list, got {raw!r:.60}")
    return tuple(pose_from_json(p, f"poses[{i}]") for i, p in enumerate(raw))


def poses_heading_sigma(msg: Message) -> dict[int, float]:
    """The ``heading_sigma_deg`` of a ``poses`` message (``{}``: the headings were given)."""
    if msg.topic != TOPIC_POSES:
        raise StreamError(f"expected a {TOPIC_POSES} message, got {msg.topic}")
    return heading_sigma_from_body(msg.body, "poses body")


def poses_pose_sigma(msg: Message) -> dict[int, tuple[float, float, float]]:
    """The ``pose_sigma`` of a ``poses`` message (minor 3; ``{}``: every pose was given)."""
    return _checked_pose_sigma(msg.body, "poses body", poses_from_message(msg))


@dataclass(frozen=True)
class EchoFrame:
    """One node's echoes of one sweep as carried by an ``echoes`` message.

    ``sweep_end_wall_s``: wall-clock time (s since epoch) the last sample of the sweep was
    captured. ``pose``: the node's pose in node 1's frame when known.
    """

    node_id: int
    sweep_id: int
    sweep_end_wall_s: float
    sectors: tuple[SectorEchoes, ...]
    pose: NodePose | None = None
    truth: dict | None = None


def echoes_message_parts(frame: EchoFrame) -> tuple[dict, dict[str, np.ndarray]]:
    """``(body, arrays)`` of an ``echoes`` message (a non-finite noise floor travels as
    ``null``; every echo value must be finite).

    Arrays, one entry per echo over all sectors (``E`` echoes): ``sector`` <i2 [E],
    ``rtt_s`` <f8 [E], ``sigma_s`` <f8 [E], ``snr_db`` <f8 [E], ``amplitude`` <c8 [E],
    ``flags`` <u4 [E]. The body lists the sectors in order with their echo counts.
    """
    rows = [e for se in frame.sectors for e in se.echoes]
    arrays = {
        "sector": np.array([e.sector for e in rows], dtype="<i2"),
        "rtt_s": np.array([e.rtt_s for e in rows], dtype="<f8"),
        "sigma_s": np.array([e.sigma_s for e in rows], dtype="<f8"),
        "snr_db": np.array([e.snr_db for e in rows], dtype="<f8"),
        "amplitude": np.array([e.amplitude for e in rows], dtype="<c8"),
        "flags": np.array([int(e.flags) for e in rows], dtype="<u4"),
    }
    body = {
        "node_id": int(frame.node_id), "sweep_id": int(frame.sweep_id),
        "sweep_end_wall_s": float(frame.sweep_end_wall_s),
        "pose": pose_to_json(frame.pose) if frame.pose is not None else None,
        "sectors": [{"sector": int(se.sector), "n_echoes": len(se.echoes),
                     "noise_floor_db": _null_if_nan(se.noise_floor_db), "flags": int(se.flags)}
                    for se in frame.sectors],
    }
    if frame.truth is not None:
        body["truth"] = frame.truth
    return body, arrays


_ALL_ECHO_FLAGS = sum(int(f) for f in EchoFlags)


def echo_frame_from_message(msg: Message) -> EchoFrame:
    """The :class:`EchoFrame` carried by an ``echoes`` message (validated)."""
    if msg.topic != TOPIC_ECHOES:
        raise StreamError(f"expected an {TOPIC_ECHOES} message, got {msg.topic}")
    b, what = msg.body, "echoes body"
    node_id = _int(_get(b, "node_id", what), f"{what}.node_id")
    sweep_id = _int(_get(b, "sweep_id", what), f"{what}.sweep_id")
    end_s = _finite(_get(b, "sweep_end_wall_s", what), f"{what}.sweep_end_wall_s")
    pose = b.get("pose")
    pose = pose_from_json(pose, f"{what}.pose") if pose is not None else None
    sectors_raw = _get(b, "sectors", what)
    if not isinstance(sectors_raw, list):
        raise StreamError(f"{what}.sectors must be a list, got {sectors_raw!r:.60}")
    cols = {name: _array(msg, name, dt, 1) for name, dt in (
        ("sector", "<i2"), ("rtt_s", "<f8"), ("sigma_s", "<f8"), ("snr_db", "<f8"),
        ("amplitude", "<c8"), ("flags", "<u4"))}
    n_rows = {len(c) for c in cols.values()}
    if len(n_rows) != 1:
        raise StreamError(f"{what}: echo columns differ in length: "
                          f"{ {k: len(v) for k, v in cols.items()} }")
    total = n_rows.pop()
    out, row = [], 0
    for i, s in enumerate(sectors_raw):
        w = f"{what}.sectors[{i}]"
        if not isinstance(s, dict):
            raise StreamError(f"{w} must be an object, got {s!r:.60}")
        sector = _int(_get(s, "sector", w), f"{w}.sector")
        n = _int(_get(s, "n_echoes", w), f"{w}.n_echoes")
        if row + n > total:
            raise StreamError(f"{what}: sectors declare more echoes than the {total} sent")
        echoes = []
        for j in range(row, row + n):
            if int(cols["sector"][j]) != sector:
                raise StreamError(f"{what}: echo {j} is tagged sector "
                                  f"{int(cols['sector'][j])}, listed under sector {sector}")
            vals = [float(cols[c][j]) for c in ("rtt_s", "sigma_s", "snr_db")]
            amp = complex(cols["amplitude"][j])
            if not all(math.isfinite(v) for v in vals) or not (
                    math.isfinite(amp.real) and math.isfinite(amp.imag)):
                raise StreamError(f"{what}: echo {j} has a non-finite value")
            echoes.append(Echo(sector=sector, rtt_s=vals[0], sigma_s=vals[1], snr_db=vals[2],
                               amplitude=amp,
                               flags=EchoFlags(int(cols["flags"][j]) & _ALL_ECHO_FLAGS)))
        row += n
        out.append(SectorEchoes(
            node_id=node_id, sweep_id=sweep_id, sector=sector, echoes=tuple(echoes),
            noise_floor_db=_finite_or_nan(_get(s, "noise_floor_db", w), f"{w}.noise_floor_db"),
            flags=EchoFlags(_int(s.get("flags", 0), f"{w}.flags") & _ALL_ECHO_FLAGS)))
    if row != total:
        raise StreamError(f"{what}: {total} echoes sent, sectors list {row}")
    truth = b.get("truth")
    if truth is not None and not isinstance(truth, dict):
        raise StreamError(f"{what}.truth must be an object, got {truth!r:.60}")
    return EchoFrame(node_id=node_id, sweep_id=sweep_id, sweep_end_wall_s=end_s,
                     sectors=tuple(out), pose=pose, truth=truth)


def cir_message_parts(cir: CIR) -> tuple[dict, dict[str, np.ndarray]]:
    """``(body, arrays)`` of a ``cirs`` message.

    Arrays: ``taps`` <c8 [S, D], ``delay_s`` <f8 [D], ``noise_power`` <f8 [S], ``flags``
    <u4 [S] for S sectors and D delay taps.
    """
    taps = np.asarray(cir.taps, dtype=np.complex64)
    arrays = {"taps": taps, "delay_s": np.asarray(cir.delay_s, dtype="<f8"),
              "noise_power": np.asarray(cir.noise_power, dtype="<f8").reshape(-1),
              "flags": np.asarray(cir.flags or [0] * taps.shape[0], dtype="<u4")}
    body = {"node_id": int(cir.node_id), "sweep_id": int(cir.sweep_id),
            "sectors": [int(s) for s in cir.sectors],
            "sample_rate_hz": float(cir.sample_rate_hz)}
    return body, arrays


def cir_from_message(msg: Message) -> CIR:
    """The :class:`CIR` carried by a ``cirs`` message (validated shapes)."""
    if msg.topic != TOPIC_CIRS:
        raise StreamError(f"expected a {TOPIC_CIRS} message, got {msg.topic}")
    b, what = msg.body, "cirs body"
    sectors = _get(b, "sectors", what)
    if not isinstance(sectors, list) or not all(_is_int(s) and s >= 0 for s in sectors):
        raise StreamError(f"{what}.sectors must be a list of sector numbers, got "
                          f"{sectors!r:.60}")
    taps = _array(msg, "taps", "<c8", 2)
    delay = _array(msg, "delay_s", "<f8", 1)
    noise = _array(msg, "noise_power", "<f8", 1)
    flags = _array(msg, "flags", "<u4", 1)
    s, d = taps.shape
    if s != len(sectors) or len(delay) != d or len(noise) != s or len(flags) != s:
        raise StreamError(f"{what}: taps {list(taps.shape)}, delay_s [{len(delay)}], "
                          f"noise_power [{len(noise)}], flags [{len(flags)}] do not agree "
                          f"with {len(sectors)} sectors")
    rate = _finite(_get(b, "sample_rate_hz", what), f"{what}.sample_rate_hz")
    if rate <= 0:
        raise StreamError(f"{what}.sample_rate_hz must be > 0, got {rate}")
    return CIR(node_id=_int(_get(b, "node_id", what), f"{what}.node_id"),
               sweep_id=_int(_get(b, "sweep_id", what), f"{what}.sweep_id"),
               sectors=tuple(sectors), sample_rate_hz=rate, taps=taps, delay_s=delay,
               noise_power=noise, flags=tuple(int(f) for f in flags))


def heartbeat_body(last_seq: dict[str, int], interval_s: float, counters: dict, *,
                   end: bool = False) -> dict:
    """Body of a ``heartbeat`` message: the last ``seq`` sent on every topic, the interval
    to the next heartbeat (s) and the publisher's counters. ``end``: this is the
    publisher's last message (end of stream, minor 1): its ``last_seq`` is final."""
    body = {"last_seq": {t: int(s) for t, s in last_seq.items()},
            "interval_s": float(interval_s), "counters": _jsonable(counters)}
    if end:
        body["end"] = True
    return body


def heartbeat_fields(msg: Message) -> tuple[dict[str, int], float]:
    """``(last_seq, interval_s)`` of a ``heartbeat`` message (validated)."""
    if msg.topic != TOPIC_HEARTBEAT:
        raise StreamError(f"expected a {TOPIC_HEARTBEAT} message, got {msg.topic}")
    raw = _get(msg.body, "last_seq", "heartbeat body")
    if not isinstance(raw, dict):
        raise StreamError(f"heartbeat body.last_seq must be an object, got {raw!r:.60}")
    last = {}
    for t, s in raw.items():
        if t in TOPICS:
            last[t] = _int(s, f"heartbeat last_seq[{t}]")
    interval = _finite(_get(msg.body, "interval_s", "heartbeat body"), "heartbeat interval_s")
    if interval <= 0:
        raise StreamError(f"heartbeat interval_s must be > 0, got {interval}")
    return last, interval


def heartbeat_is_end(msg: Message) -> bool:
    """Whether a ``heartbeat`` message ends its publisher's stream (``body.end``, minor 1;
    absent means ``false``)."""
    if msg.topic != TOPIC_HEARTBEAT:
        raise StreamError(f"expected a {TOPIC_HEARTBEAT} message, got {msg.topic}")
    end = msg.body.get("end", False)
    if not isinstance(end, bool):
        raise StreamError(f"heartbeat body.end must be true or false, got {end!r:.60}")
    return end


def _jsonable(obj: Any) -> Any:
    """Plain JSON types from numpy scalars/arrays, tuples, enums (finite floats kept)."""
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return _jsonable(obj.tolist())
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, bool | int | str) or obj is None:
        return int(obj) if isinstance(obj, int) and not isinstance(obj, bool) else obj
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, complex):
        return [obj.real, obj.imag]
    return str(obj)


WALLS = WALL_NAMES  # re-exported for clients that label walls

# --- endpoints and timing defaults (127.0.0.1 only unless the user says otherwise) ---------
DEFAULT_MAP_ENDPOINT = "tcp://127.0.0.1:5556"  # fusion's map stream (XPUB)
DEFAULT_MAP_SNAPSHOT_ENDPOINT = "tcp://127.0.0.1:5557"  # fusion's snapshot/request ROUTER
DEFAULT_AGENT_BASE_PORT = 5560  # node n: PUB on base + 2(n-1), ROUTER on base + 2(n-1) + 1
DEFAULT_SNDHWM = 1000  # messages queued per subscriber before the publisher drops for it
DEFAULT_RCVHWM = 1000
DEFAULT_HEARTBEAT_INTERVAL_S = 1.0
HEARTBEAT_MISSING_FACTOR = 3.0  # heartbeat reported missing after this many intervals
DEFAULT_SNAPSHOT_TIMEOUT_S = 5.0
# how long a closing publisher waits for every subscriber to have room for its end-of-stream
# message, and then for the queued messages to leave (each bound; see StreamServer.end)
DEFAULT_END_TIMEOUT_S = 1.0


def agent_endpoints(node_id: int, host: str = "127.0.0.1",
                    base_port: int = DEFAULT_AGENT_BASE_PORT) -> tuple[str, str]:
    """Default ``(pub, snapshot)`` endpoints of the agent of node ``node_id``."""
    port = base_port + 2 * (int(node_id) - 1)
    return f"tcp://{host}:{port}", f"tcp://{host}:{port + 1}"
