"""Simulated scenes: a rectangular room (with optional imperfections), its materials,
doors, furniture and node placements, read from TOML or JSON files.

Coordinates are the ROOM frame: origin at the room's lower-left floor corner, x along the
width (left wall x = 0, right wall x = width), y along the length (bottom wall y = 0, top
wall y = length), z up (floor z = 0). Schema: ``docs/simulator.md``.
"""

from __future__ import annotations

import json
import math
import tomllib
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path

import numpy as np

from sectormap.firmware_iface.base import DEFAULT_NODE_HEIGHT_M
from sectormap.firmware_iface.sim.antenna import DEFAULT_TX_NULL_FILL_DB
from sectormap.firmware_iface.sim.errors import SceneError
from sectormap.firmware_iface.sim.materials import Material, material_table

SCENE_SCHEMA = "sectormap.scene/1"
WALLS = ("left", "right", "bottom", "top")
SURFACES = WALLS + ("floor", "ceiling")
SCENARIO_NAMES = ("paper-room", "concrete-room", "office", "skewed-room", "storeroom",
                  "furnished-hall")

# Pair generator defaults (issue: both nodes >= 0.3 m from walls, outside furniture, 1–4 m
# apart, about a fifth with one node near a corner)
PAIR_MIN_WALL_M = 0.3
PAIR_MIN_SEPARATION_M = 1.0
PAIR_MAX_SEPARATION_M = 4.0
PAIR_CORNER_FRACTION = 0.2
PAIR_CORNER_MAX_M = 1.0  # "near a corner": within this of both corner walls
PAIR_FURNITURE_CLEARANCE_M = 0.15
PAIR_NEAR_WALL_FRACTION = 0.0  # share of pairs with one node close to one wall (opt-in)
PAIR_NEAR_WALL_MAX_M = 0.7  # "close to a wall": min_wall_m .. this from it


@dataclass(frozen=True)
class NodePlacement:
    """A node's antenna position in the room frame (m) and heading (deg, CCW from +x)."""

    x_m: float
    y_m: float
    z_m: float = DEFAULT_NODE_HEIGHT_M
    heading_deg: float = 0.0

    @property
    def position(self) -> np.ndarray:
        return np.array([self.x_m, self.y_m, self.z_m])


@dataclass(frozen=True)
class Door:
    """A panel of another material set into a wall; ``offset_m`` along the wall from its
    first corner (left/right walls: from y = 0; bottom/top walls: from x = 0)."""

    wall: str
    offset_m: float
    width_m: float
    height_m: float
    material: Material


@dataclass(frozen=True)
class Box:
    """An axis-aligned box of furniture: min corner (x, y, z) and size, in metres."""

    name: str
    lo: tuple[float, float, float]
    size: tuple[float, float, float]
    material: Material

    @property
    def hi(self) -> tuple[float, float, float]:
        return tuple(a + s for a, s in zip(self.lo, self.size, strict=True))

    def contains_xy(self, x: float, y: float, margin: float = 0.0) -> bool:
        (x0, y0, _), (x1, y1, _) = self.lo, self.hi
        return x0 - margin <= x <= x1 + margin and y0 - margin <= y <= y1 + margin


@dataclass(frozen=True)
class Room:
    """The room: nominal rectangle, materials per surface, wall rotations (deg) about each
    wall's midpoint, doors. ``footprint`` is the actual (possibly skewed) floor polygon."""

    width_m: float
    length_m: float
    height_m: float
    materials: dict[str, Material]
    wall_rotation_deg: dict[str, float] = field(default_factory=dict)
    doors: tuple[Door, ...] = ()

    @property
    def footprint(self) -> np.ndarray:
        """Corners of the floor polygon, shape ``[4, 2]`` (m), counter-clockwise from the
        lower-left: left∩bottom, bottom∩right, right∩top, top∩left."""
        lines = {w: self.wall_line(w) for w in WALLS}
        order = (("left", "bottom"), ("bottom", "right"), ("right", "top"), ("top", "left"))
        return np.array([_intersect(lines[a], lines[b]) for a, b in order])

    def wall_line(self, wall: str) -> tuple[np.ndarray, np.ndarray]:
        """(point, unit direction) of a wall's line in the floor plane, rotation applied."""
        w, length = self.width_m, self.length_m
        mid, direction = {
            "left": ((0.0, length / 2), (0.0, 1.0)),
            "right": ((w, length / 2), (0.0, 1.0)),
            "bottom": ((w / 2, 0.0), (1.0, 0.0)),
            "top": ((w / 2, length), (1.0, 0.0)),
        }[wall]
        a = math.radians(self.wall_rotation_deg.get(wall, 0.0))
        d = np.array([direction[0] * math.cos(a) - direction[1] * math.sin(a),
                      direction[0] * math.sin(a) + direction[1] * math.cos(a)])
        return np.array(mid), d

    def contains(self, x: float, y: float, margin: float = 0.0) -> bool:
        """True when (x, y) is inside the footprint, at least ``margin`` m from every wall."""
        return min(self.wall_distances(x, y)) >= margin

    def wall_distances(self, x: float, y: float) -> tuple[float, float, float, float]:
        """Signed perpendicular distances (m) from (x, y) to the left, right, bottom and top
        walls, positive inside the room."""
        centre = np.array([self.width_m / 2, self.length_m / 2])
        q = np.array([x, y], dtype=float)
        out = []
        for wall in WALLS:
            p, d = self.wall_line(wall)
            normal = np.array([-d[1], d[0]])
            if np.dot(centre - p, normal) < 0:
                normal = -normal
            out.append(float(np.dot(q - p, normal)))
        return tuple(out)


def _intersect(l1: tuple[np.ndarray, np.ndarray], l2: tuple[np.ndarray, np.ndarray]) -> np.ndarray:
    (p1, d1), (p2, d2) = l1, l2
    m = np.array([d1, -d2]).T
    t = np.linalg.solve(m, p2 - p1)
    return p1 + t[0] * d1


@dataclass(frozen=True)
class AntennaParams:
    """Antenna pattern parameters (docs/simulator.md, Antennas)."""

    sector_peak_gain_dbi: float
    sector_beamwidth_deg: float
    sector_elevation_beamwidth_deg: float
    sidelobe_db: float
    tx_null_fill_db: float


@dataclass(frozen=True)
class Scene:
    """A complete simulated scene. ``pairs`` are the explicit placements (pair 0 first);
    ``generated_pairs`` more pairs from the seeded generator."""

    name: str
    description: str
    room: Room
    furniture: tuple[Box, ...]
    explicit_pairs: tuple[tuple[NodePlacement, NodePlacement], ...]
    generator: dict
    antenna: AntennaParams | None = None
    source: str = ""
    external_paths: object | None = None  # PathsFile when the scene comes from a paths file
    _generated: list = field(default_factory=list, repr=False, compare=False)

    @property
    def pair_count(self) -> int:
        return len(self.explicit_pairs) + int(self.generator.get("count", 0))

    def pair(self, index: int) -> tuple[NodePlacement, NodePlacement]:
        """Node placements of pair ``index`` (0-based); explicit pairs first, then generated."""
        if not (isinstance(index, int | np.integer) and 0 <= index < self.pair_count):
            raise SceneError(f"{self.name}: pair {index!r} out of range 0..{self.pair_count - 1}",
                             key="pair", value=index)
        if index < len(self.explicit_pairs):
            return self.explicit_pairs[index]
        if not self._generated:
            self._generated.extend(generate_pairs(self))
        return self._generated[index - len(self.explicit_pairs)]


# ---------------------------------------------------------------------------------------
# loading
# ---------------------------------------------------------------------------------------
def load_scene(name_or_path: str | Path) -> Scene:
    """Load a shipped scenario by name (:data:`SCENARIO_NAMES`) or a scene/paths file
    (``.toml`` or ``.json``). Raises :class:`SceneError` naming the bad field and value."""
    text: str
    source = str(name_or_path)
    if isinstance(name_or_path, str) and name_or_path in SCENARIO_NAMES:
        text = resources.files(__package__).joinpath(f"scenarios/{name_or_path}.toml").read_text()
        source = f"scenario {name_or_path}"
        suffix = ".toml"
    else:
        path = Path(name_or_path)
        if not path.is_file():
            raise SceneError(f"no scenario named {source!r} (shipped: {', '.join(SCENARIO_NAMES)}) "
                             f"and no such file", key="scenario", value=source)
        text = path.read_text()
        suffix = path.suffix.lower()
    try:
        data = json.loads(text) if suffix == ".json" else tomllib.loads(text)
    except (json.JSONDecodeError, tomllib.TOMLDecodeError) as exc:
        raise SceneError(f"{source}: not valid {'JSON' if suffix == '.json' else 'TOML'}: {exc}",
                         key="file", value=source) from exc
    if isinstance(data, dict) and str(data.get("schema", "")).startswith("sectormap.paths/"):
        from sectormap.firmware_iface.sim.paths import scene_from_paths
        return scene_from_paths(data, source)
    return scene_from_dict(data, source)


def _num(table: dict, key: str, prefix: str, source: str, *, positive: bool = False,
         default: float | None = None, minimum: float | None = None) -> float:
    if key not in table:
        if default is not None:
            return default
        raise SceneError(f"{source}: missing {prefix}{key}", key=prefix + key, value=None)
    value = table[key]
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        raise SceneError(f"{source}: {prefix}{key} must be a finite number, got {value!r}",
                         key=prefix + key, value=value)
    if positive and value <= 0:
        raise SceneError(f"{source}: {prefix}{key} must be > 0, got {value!r}",
                         key=prefix + key, value=value)
    if minimum is not None and value < minimum:
        raise SceneError(f"{source}: {prefix}{key} must be >= {minimum}, got {value!r}",
                         key=prefix + key, value=value)
    return float(value)


def _table(value: object, key: str, source: str, default: object = None) -> dict:
    """``value`` as a table (dict), or a SceneError naming ``key``."""
    if value is None:
        value = {} if default is None else default
    if not isinstance(value, dict):
        raise SceneError(f"{source}: {key} must be a table, got {value!r}", key=key, value=value)
    return value


def _list(value: object, key: str, source: str) -> list:
    """``value`` as a list, or a SceneError naming ``key``."""
    if value is None:
        return []
    if not isinstance(value, list | tuple):
        raise SceneError(f"{source}: {key} must be a list, got {value!r}", key=key, value=value)
    return list(value)


def _material(materials: dict[str, Material], name: object, key: str, source: str) -> Material:
    if not isinstance(name, str) or name not in materials:
        raise SceneError(f"{source}: {key} = {name!r} is not a known material "
                         f"(known: {', '.join(sorted(materials))})", key=key, value=name)
    return materials[name]


def scene_from_dict(data: dict, source: str = "scene") -> Scene:
    """Build and validate a :class:`Scene` from parsed TOML/JSON (schema: ``docs/simulator.md``)."""
    if not isinstance(data, dict):
        raise SceneError(f"{source}: a scene must be a table/object", key="", value=type(data))
    schema = data.get("schema", SCENE_SCHEMA)
    if schema != SCENE_SCHEMA:
        raise SceneError(f"{source}: schema {schema!r} is not {SCENE_SCHEMA!r}", key="schema",
                         value=schema)
    materials = material_table(_table(data.get("materials"), "materials", source), source)
    r = data.get("room")
    if not isinstance(r, dict):
        raise SceneError(f"{source}: missing [room] table", key="room", value=r)
    width = _num(r, "width_m", "room.", source, positive=True)
    length = _num(r, "length_m", "room.", source, positive=True)
    height = _num(r, "height_m", "room.", source, positive=True)
    mats_in = _table(r.get("materials"), "room.materials", source)
    for key in mats_in:
        if key not in SURFACES:
            raise SceneError(f"{source}: room.materials.{key} is not a surface "
                             f"({', '.join(SURFACES)})", key=f"room.materials.{key}", value=key)
    surface_materials = {s: _material(materials, mats_in.get(s, "concrete"),
                                      f"room.materials.{s}", source) for s in SURFACES}
    rotation = {}
    for wall, angle in _table(r.get("wall_rotation_deg"), "room.wall_rotation_deg",
                              source).items():
        if wall not in WALLS:
            raise SceneError(f"{source}: room.wall_rotation_deg.{wall} is not a wall",
                             key=f"room.wall_rotation_deg.{wall}", value=wall)
        value = _num({wall: angle}, wall, "room.wall_rotation_deg.", source)
        if abs(value) > 10.0:
            raise SceneError(f"{source}: room.wall_rotation_deg.{wall} = {value} is not a small "
                             "angle (|angle| <= 10 deg)", key=f"room.wall_rotation_deg.{wall}",
                             value=value)
        rotation[wall] = value
    doors = []
    for i, d in enumerate(_list(r.get("doors"), "room.doors", source)):
        prefix = f"room.doors[{i}]."
        d = _table(d, prefix[:-1], source)
        wall = d.get("wall")
        if wall not in WALLS:
            raise SceneError(f"{source}: {prefix}wall = {wall!r} is not one of {WALLS}",
                             key=prefix + "wall", value=wall)
        door = Door(wall, _num(d, "offset_m", prefix, source, minimum=0.0),
                    _num(d, "width_m", prefix, source, positive=True),
                    _num(d, "height_m", prefix, source, positive=True),
                    _material(materials, d.get("material"), prefix + "material", source))
        span = length if wall in ("left", "right") else width
        if door.offset_m + door.width_m > span + 1e-9 or door.height_m > height + 1e-9:
            raise SceneError(f"{source}: {prefix[:-1]} does not fit in the {wall} wall "
                             f"({span} m x {height} m)", key=prefix[:-1], value=d)
        doors.append(door)
    room = Room(width, length, height, surface_materials, rotation, tuple(doors))

    furniture = []
    for i, f in enumerate(_list(data.get("furniture"), "furniture", source)):
        prefix = f"furniture[{i}]."
        f = _table(f, prefix[:-1], source)
        lo = tuple(_num(f, k, prefix, source, minimum=0.0) for k in ("x_m", "y_m", "z_m"))
        size = tuple(_num(f, k, prefix, source, positive=True)
                     for k in ("size_x_m", "size_y_m", "size_z_m"))
        box = Box(str(f.get("name", f"furniture{i}")), lo, size,
                  _material(materials, f.get("material"), prefix + "material", source))
        hi = box.hi
        if hi[0] > width + 1e-9 or hi[1] > length + 1e-9 or hi[2] > height + 1e-9:
            raise SceneError(f"{source}: {prefix[:-1]} ({box.name}) extends outside the room "
                             f"(max corner {hi})", key=prefix[:-1], value=f)
        furniture.append(box)

    ant = data.get("antenna")
    antenna = None
    if ant is not None:
        ant = _table(ant, "antenna", source)
        from sectormap.firmware_iface.base import (
            DEFAULT_ELEVATION_BEAMWIDTH_DEG,
            DEFAULT_SECTOR_BEAMWIDTH_DEG,
            DEFAULT_SECTOR_PEAK_GAIN_DBI,
            DEFAULT_SIDELOBE_DB,
        )
        antenna = AntennaParams(
            _num(ant, "sector_peak_gain_dbi", "antenna.", source,
                 default=DEFAULT_SECTOR_PEAK_GAIN_DBI),
            _num(ant, "sector_beamwidth_deg", "antenna.", source, positive=True,
                 default=DEFAULT_SECTOR_BEAMWIDTH_DEG),
            _num(ant, "sector_elevation_beamwidth_deg", "antenna.", source, positive=True,
                 default=DEFAULT_ELEVATION_BEAMWIDTH_DEG),
            _num(ant, "sidelobe_db", "antenna.", source, default=DEFAULT_SIDELOBE_DB),
            _num(ant, "tx_null_fill_db", "antenna.", source, default=DEFAULT_TX_NULL_FILL_DB))

    pairs_in = _table(data.get("pairs"), "pairs", source)
    generator = _table(pairs_in.get("generator"), "pairs.generator", source)
    scene = Scene(str(data.get("name", source)), str(data.get("description", "")), room,
                  tuple(furniture), (), dict(generator), antenna, source)
    pairs = []
    for i, pair in enumerate(_list(pairs_in.get("explicit"), "pairs.explicit", source)):
        if not (isinstance(pair, list | tuple) and len(pair) == 2):
            raise SceneError(f"{source}: pairs.explicit[{i}] must be two nodes",
                             key=f"pairs.explicit[{i}]", value=pair)
        nodes = tuple(_placement(n, f"pairs.explicit[{i}][{j}].", source)
                      for j, n in enumerate(pair))
        for j, node in enumerate(nodes):
            validate_placement(scene, node, f"pairs.explicit[{i}][{j}]")
        pairs.append(nodes)
    _validate_generator(scene.generator, source)
    return Scene(scene.name, scene.description, room, scene.furniture, tuple(pairs),
                 scene.generator, antenna, source)


def _placement(n: object, prefix: str, source: str) -> NodePlacement:
    if not isinstance(n, dict):
        raise SceneError(f"{source}: {prefix[:-1]} must be a table with x_m, y_m",
                         key=prefix[:-1], value=n)
    return NodePlacement(_num(n, "x_m", prefix, source), _num(n, "y_m", prefix, source),
                         _num(n, "z_m", prefix, source, default=DEFAULT_NODE_HEIGHT_M),
                         _num(n, "heading_deg", prefix, source, default=0.0))


def validate_placement(scene: Scene, node: NodePlacement, key: str) -> None:
    """Raise :class:`SceneError` when a node is outside the room or inside furniture."""
    room = scene.room
    if not room.contains(node.x_m, node.y_m, 0.0) or not 0.0 < node.z_m < room.height_m:
        raise SceneError(f"{scene.source}: {key} at ({node.x_m}, {node.y_m}, {node.z_m}) m is "
                         f"outside the room", key=key, value=(node.x_m, node.y_m, node.z_m))
    for box in scene.furniture:
        if box.contains_xy(node.x_m, node.y_m) and box.lo[2] <= node.z_m <= box.hi[2]:
            raise SceneError(f"{scene.source}: {key} at ({node.x_m}, {node.y_m}, {node.z_m}) m is "
                             f"inside furniture {box.name!r}", key=key,
                             value=(node.x_m, node.y_m, node.z_m))


def _validate_generator(gen: dict, source: str) -> None:
    """Type- and range-check the pair generator's settings (they are used lazily)."""
    prefix = "pairs.generator."
    for key in gen:
        if key not in ("count", "seed", "corner_fraction", "near_wall_fraction", "min_wall_m",
                       "min_separation_m", "max_separation_m"):
            raise SceneError(f"{source}: {prefix}{key} is not a generator setting",
                             key=prefix + key, value=gen[key])
    for key in ("count", "seed"):
        value = gen.get(key, 0)
        if isinstance(value, bool) or not (isinstance(value, int) and value >= 0):
            raise SceneError(f"{source}: {prefix}{key} must be an integer >= 0, got {value!r}",
                             key=prefix + key, value=value)
    fraction = _num(gen, "corner_fraction", prefix, source, default=PAIR_CORNER_FRACTION,
                    minimum=0.0)
    if fraction > 1.0:
        raise SceneError(f"{source}: {prefix}corner_fraction must be in [0, 1], got {fraction}",
                         key=prefix + "corner_fraction", value=fraction)
    near = _num(gen, "near_wall_fraction", prefix, source, default=PAIR_NEAR_WALL_FRACTION,
                minimum=0.0)
    if near + fraction > 1.0:
        raise SceneError(f"{source}: {prefix}near_wall_fraction + corner_fraction must be <= 1, "
                         f"got {near} + {fraction}", key=prefix + "near_wall_fraction", value=near)
    min_wall = _num(gen, "min_wall_m", prefix, source, default=PAIR_MIN_WALL_M, minimum=0.0)
    if near > 0 and min_wall >= PAIR_NEAR_WALL_MAX_M:
        raise SceneError(f"{source}: {prefix}min_wall_m ({min_wall}) leaves no room for "
                         f"near-wall nodes ({PAIR_NEAR_WALL_MAX_M} m from a wall)",
                         key=prefix + "min_wall_m", value=min_wall)
    lo = _num(gen, "min_separation_m", prefix, source, default=PAIR_MIN_SEPARATION_M,
              minimum=0.0)
    hi = _num(gen, "max_separation_m", prefix, source, default=PAIR_MAX_SEPARATION_M,
              positive=True)
    if hi < lo:
        raise SceneError(f"{source}: {prefix}max_separation_m ({hi}) is less than "
                         f"min_separation_m ({lo})", key=prefix + "max_separation_m", value=hi)


def generate_pairs(scene: Scene) -> list[tuple[NodePlacement, NodePlacement]]:
    """The seeded pair generator: nodes >= ``min_wall_m`` from walls and clear of
    furniture, ``min_separation_m``..``max_separation_m`` apart, a ``corner_fraction`` of
    pairs with one node within :data:`PAIR_CORNER_MAX_M` of two walls, and (opt-in) a
    ``near_wall_fraction`` with one node ``min_wall_m``..:data:`PAIR_NEAR_WALL_MAX_M` from
    one wall. With ``near_wall_fraction`` = 0 (the default) the generator draws exactly what
    it drew before the setting existed."""
    gen = scene.generator
    count = int(gen.get("count", 0))
    rng = np.random.default_rng(int(gen.get("seed", 0)))
    min_wall = float(gen.get("min_wall_m", PAIR_MIN_WALL_M))
    min_sep = float(gen.get("min_separation_m", PAIR_MIN_SEPARATION_M))
    max_sep = float(gen.get("max_separation_m", PAIR_MAX_SEPARATION_M))
    corner_fraction = float(gen.get("corner_fraction", PAIR_CORNER_FRACTION))
    near_fraction = float(gen.get("near_wall_fraction", PAIR_NEAR_WALL_FRACTION))
    room = scene.room
    fp = room.footprint
    xmin, ymin = fp.min(axis=0)
    xmax, ymax = fp.max(axis=0)

    def free(x: float, y: float) -> bool:
        if not room.contains(x, y, min_wall):
            return False
        return not any(b.contains_xy(x, y, PAIR_FURNITURE_CLEARANCE_M) and b.hi[2] > 0.3
                       for b in scene.furniture)

    def random_point() -> tuple[float, float]:
        return float(rng.uniform(xmin, xmax)), float(rng.uniform(ymin, ymax))

    def corner_point() -> tuple[float, float]:
        cx, cy = fp[int(rng.integers(4))]
        sx = 1.0 if cx < (xmin + xmax) / 2 else -1.0
        sy = 1.0 if cy < (ymin + ymax) / 2 else -1.0
        return (float(cx + sx * rng.uniform(min_wall, PAIR_CORNER_MAX_M)),
                float(cy + sy * rng.uniform(min_wall, PAIR_CORNER_MAX_M)))

    def near_wall_point() -> tuple[float, float]:
        # a point min_wall .. PAIR_NEAR_WALL_MAX_M in front of a wall (along its own line,
        # so a wall off square is followed)
        wall = WALLS[int(rng.integers(4))]
        p, d = room.wall_line(wall)
        normal = np.array([-d[1], d[0]])
        if np.dot(np.array([room.width_m / 2, room.length_m / 2]) - p, normal) < 0:
            normal = -normal
        span = room.length_m if wall in ("left", "right") else room.width_m
        along = rng.uniform(-span / 2 + min_wall, span / 2 - min_wall)
        q = p + along * d + rng.uniform(min_wall, PAIR_NEAR_WALL_MAX_M) * normal
        return float(q[0]), float(q[1])

    pairs = []
    n_corner = round(count * corner_fraction)
    corner_slots = set(rng.choice(count, size=n_corner, replace=False).tolist()) if count else set()
    near_slots: set[int] = set()
    n_near = round(count * near_fraction)
    if n_near:
        rest = np.array(sorted(set(range(count)) - corner_slots))
        near_slots = set(rng.choice(rest, size=min(n_near, len(rest)), replace=False).tolist())
    attempts = 0
    while len(pairs) < count:
        attempts += 1
        if attempts > 200_000:
            raise SceneError(f"{scene.source}: the pair generator cannot place {count} pairs "
                             "with these constraints", key="pairs.generator", value=gen)
        slot = len(pairs)
        a = (corner_point() if slot in corner_slots else
             near_wall_point() if slot in near_slots else random_point())
        if not free(*a):
            continue
        angle = rng.uniform(0, 2 * math.pi)
        sep = rng.uniform(min_sep, max_sep)
        b = (a[0] + sep * math.cos(angle), a[1] + sep * math.sin(angle))
        if not free(*b):
            continue
        first, second = (a, b) if rng.random() < 0.5 else (b, a)
        pairs.append((NodePlacement(*first), NodePlacement(*second)))
    return pairs
