"""Seeded generators of rectangular rooms for evaluation (scene dicts for
:func:`~sectormap.firmware_iface.sim.scene.scene_from_dict`, one node pair each).

* :func:`random_room` (scenario ``random-rooms``): a room of 3.5–9 × 4–12 m with 0–4
  boxes of furniture and one pair from the scene's own pair generator.
* :func:`furnished_room` (scenario ``random-furnished``): a furnished room of 3 × 3 …
  12 × 8 m built to contain the traps of real furnished rooms (metal shelving and cabinets
  2–5 cm in front of a wall, a cabinet's end face in line with a node near a corner, a
  node 0.3–0.7 m from a wall, furniture–wall double bounces), with its node pair placed
  by one of the :data:`PLACEMENT_SHARES` rules. Distributions and reasons:
  ``docs/simulator.md`` ("Generated rooms").

Room seeds are split into disjoint sets (:data:`SEED_SETS`): ``tune`` for choosing
parameters, ``heldout`` for reporting figures once.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from sectormap.firmware_iface.base import DEFAULT_NODE_HEIGHT_M
from sectormap.firmware_iface.sim.errors import SceneError
from sectormap.firmware_iface.sim.scene import (
    PAIR_CORNER_MAX_M,
    PAIR_FURNITURE_CLEARANCE_M,
    PAIR_MAX_SEPARATION_M,
    PAIR_MIN_SEPARATION_M,
    PAIR_MIN_WALL_M,
    SCENE_SCHEMA,
    WALLS,
    Scene,
    scene_from_dict,
)

# ---------------------------------------------------------------------------------------
# random-rooms (unchanged: its rooms are bit-identical to those of earlier versions)
# ---------------------------------------------------------------------------------------
RANDOM_WIDTH_M = (3.5, 9.0)
RANDOM_LENGTH_M = (4.0, 12.0)
RANDOM_HEIGHT_M = (2.4, 3.4)
RANDOM_WALL_MATERIALS = ("concrete", "brick", "plasterboard", "glass")
RANDOM_FURNITURE_MATERIALS = ("wood", "chipboard", "metal")


def random_room(seed: int) -> dict:
    """A random furnished rectangular room with one generated node pair (scene dict)."""
    rng = np.random.default_rng(seed)
    w = float(rng.uniform(*RANDOM_WIDTH_M))
    length = float(rng.uniform(*RANDOM_LENGTH_M))
    h = float(rng.uniform(*RANDOM_HEIGHT_M))
    walls = {s: str(rng.choice(RANDOM_WALL_MATERIALS)) for s in ("left", "right", "bottom", "top")}
    furniture = []
    for i in range(int(rng.integers(0, 5))):
        mat = str(rng.choice(RANDOM_FURNITURE_MATERIALS))
        if rng.random() < 0.5:  # against a wall: a cabinet or bookcase
            depth = float(rng.uniform(0.3, 0.6))
            span = float(rng.uniform(0.8, 2.5))
            height = float(rng.uniform(0.8, 2.2))
            side = int(rng.integers(4))
            if side in (0, 1):
                y0 = float(rng.uniform(0, max(length - span, 0.01)))
                x0 = 0.0 if side == 0 else w - depth
                box = (x0, y0, 0.0, depth, min(span, length - y0), height)
            else:
                x0 = float(rng.uniform(0, max(w - span, 0.01)))
                y0 = 0.0 if side == 2 else length - depth
                box = (x0, y0, 0.0, min(span, w - x0), depth, height)
        else:  # a table top in the room
            sx, sy = float(rng.uniform(0.8, 1.8)), float(rng.uniform(0.6, 1.0))
            x0 = float(rng.uniform(0.3, max(w - sx - 0.3, 0.31)))
            y0 = float(rng.uniform(0.3, max(length - sy - 0.3, 0.31)))
            box = (x0, y0, 0.72, min(sx, w - x0), min(sy, length - y0), 0.04)
        furniture.append({"name": f"f{i}", "material": mat, "x_m": box[0], "y_m": box[1],
                          "z_m": box[2], "size_x_m": box[3], "size_y_m": box[4],
                          "size_z_m": box[5]})
    return {"schema": "sectormap.scene/1", "name": f"random-{seed}",
            "room": {"width_m": w, "length_m": length, "height_m": h,
                     "materials": {**walls, "floor": "concrete", "ceiling": "ceiling-board"}},
            "furniture": furniture,
            "pairs": {"generator": {"count": 1, "seed": int(seed % (2**31))}}}


# ---------------------------------------------------------------------------------------
# random-furnished
# ---------------------------------------------------------------------------------------
# Seed sets: disjoint ranges of room seeds. Parameters are chosen on ``tune`` only; the
# ``heldout`` rooms are evaluated once, to report.
SEED_SETS: dict[str, range] = {"tune": range(0, 1000),
                               "heldout": range(1_000_000, 2_000_000)}
# Stream tag mixed into each room's seed so that its draws share nothing with random_room's
# rooms of the same seed.
_FURNISHED_STREAM = 0x46524E

# Room: the long side log-uniform (small rooms are as common as large ones per octave),
# the short side uniform up to min(8 m, long side); 3 × 3 … 12 × 8 m.
FURNISHED_LONG_SIDE_M = (3.0, 12.0)
FURNISHED_SHORT_SIDE_M = (3.0, 8.0)
FURNISHED_HEIGHT_M = (2.4, 3.5)
# Wall materials (each wall independently): masonry, partitions and a share of glass.
FURNISHED_WALL_MATERIALS = {"concrete": 0.30, "brick": 0.25, "plasterboard": 0.35,
                            "glass": 0.10}
FURNISHED_CEILING_MATERIALS = {"ceiling-board": 0.6, "concrete": 0.4}
FURNISHED_DOORS = (0, 2)  # doors per room (wood, 0.9 × 2.1 m)
DOOR_WIDTH_M = 0.9
DOOR_HEIGHT_M = 2.1
FURNISHED_PIECES = (2, 8)
# Furniture standing against a wall keeps 2–5 cm from it (skirting boards, cables, a
# cabinet's back panel): the front face is depth + gap in front of the wall.
WALL_GAP_M = (0.02, 0.05)
FURNITURE_MAX_FLOOR_SHARE = 0.35  # furniture footprint at most this share of the floor
FURNITURE_SPACING_M = 0.05  # between pieces (no coincident faces)
FREE_STANDING_WALL_CLEARANCE_M = 0.5  # tables, desks and sofas in the room: chairs, passage
CORNER_ALIGNED_SHARE = 0.3  # wall pieces pushed into a corner (end 2–5 cm from the side wall)
FIRST_PIECE_METAL_SHARE = 0.85  # rooms whose first piece is metal shelving / a cabinet


@dataclass(frozen=True)
class FurnitureKind:
    """A kind of furniture: material, size ranges (m; depth is the size normal to its wall),
    base height, and where it stands (``wall``, ``free`` or a share against a wall)."""

    name: str
    material: str
    depth_m: tuple[float, float]
    width_m: tuple[float, float]
    height_m: tuple[float, float]
    z_m: tuple[float, float] = (0.0, 0.0)
    wall_share: float = 1.0  # share of pieces against a wall (the rest free-standing)


FURNITURE_KINDS: dict[str, FurnitureKind] = {k.name: k for k in (
    # steel shelving units (0.9–2 m: one or two bays), loaded: a metal plate at 3.5 GHz
    FurnitureKind("metal-shelving", "metal", (0.30, 0.50), (0.9, 2.0), (1.8, 2.2)),
    FurnitureKind("metal-cabinet", "metal", (0.40, 0.60), (0.8, 1.2), (1.0, 2.0)),
    FurnitureKind("bookcase", "wood", (0.28, 0.40), (0.8, 2.0), (1.8, 2.2)),
    FurnitureKind("wardrobe", "wood", (0.55, 0.62), (1.0, 2.0), (1.9, 2.2)),
    # desk and table: their tops (legs do not reflect much at 3.5 GHz)
    FurnitureKind("desk", "chipboard", (0.6, 0.8), (1.2, 1.8), (0.03, 0.03), (0.72, 0.72),
                  wall_share=0.5),
    FurnitureKind("table", "wood", (0.8, 1.0), (0.8, 2.0), (0.04, 0.04), (0.72, 0.76),
                  wall_share=0.0),
    FurnitureKind("sofa", "wood", (0.85, 0.95), (1.6, 2.2), (0.8, 0.9), wall_share=0.7),
)}
# Kinds of the second and later pieces (at most one sofa per room).
FURNITURE_WEIGHTS = {"metal-shelving": 0.18, "metal-cabinet": 0.18, "bookcase": 0.16,
                     "wardrobe": 0.08, "desk": 0.18, "table": 0.12, "sofa": 0.10}

# Node-pair placement rules and their shares (the "trap node" is the node the rule places;
# the other node is anywhere free, 1–4 m away; the pair's order is random).
PLACEMENT_SHARES = {"near-wall": 0.30, "corner": 0.15, "end-face": 0.20, "open": 0.35}
NEAR_WALL_M = (0.3, 0.7)  # near-wall: distance of the trap node to one wall
END_FACE_DISTANCE_M = (0.6, 2.5)  # end-face: trap node to the end face, along the wall
END_FACE_MIN_HEIGHT_M = 1.8  # the end face must stand well above the node (1.5 m)
END_FACE_KINDS = ("metal-shelving", "metal-cabinet")
_ATTEMPTS = 200  # layouts tried per room before giving up (never reached in practice)
_NODE_TRIES = 400


@dataclass(frozen=True)
class FurnishedRoom:
    """A generated furnished room: the scene dict (one explicit pair), the rule that placed
    its pair, which node (1 or 2) the rule placed (0 for ``open``), and per piece against a
    wall its wall and gap (m); ``end_face`` names the piece whose end face the trap node
    faces along its wall (``end-face`` rooms), ``corner_aligned`` the pieces pushed into a
    corner."""

    seed: int
    scene: dict
    placement: str
    trap_node: int
    wall_gaps_m: dict[str, tuple[str, float]]
    end_face: str | None = None
    corner_aligned: tuple[str, ...] = ()

    def to_scene(self) -> Scene:
        return scene_from_dict(self.scene, f"random-furnished-{self.seed}")


def furnished_scene(seed: int) -> Scene:
    """The :class:`Scene` of :func:`furnished_room` ``(seed)``."""
    return furnished_room(seed).to_scene()


def _choice(rng: np.random.Generator, weights: dict[str, float]) -> str:
    names = list(weights)
    p = np.array([weights[n] for n in names], dtype=float)
    return names[int(rng.choice(len(names), p=p / p.sum()))]


class _Layout:
    """Axis-aligned footprints placed so far, in the room's x/y frame."""

    def __init__(self, width: float, length: float, doors: list[dict]) -> None:
        self.w, self.l = width, length
        self.doors = doors
        self.boxes: list[dict] = []
        self.wall_gaps: dict[str, tuple[str, float]] = {}
        self.corner_aligned: list[str] = []

    def span(self, wall: str) -> float:
        return self.l if wall in ("left", "right") else self.w

    def footprint_share(self) -> float:
        return sum(b["size_x_m"] * b["size_y_m"] for b in self.boxes) / (self.w * self.l)

    def free_rect(self, x0: float, y0: float, sx: float, sy: float) -> bool:
        m = FURNITURE_SPACING_M
        if x0 < -1e-9 or y0 < -1e-9 or x0 + sx > self.w + 1e-9 or y0 + sy > self.l + 1e-9:
            return False
        for b in self.boxes:
            if (x0 < b["x_m"] + b["size_x_m"] + m and b["x_m"] < x0 + sx + m
                    and y0 < b["y_m"] + b["size_y_m"] + m and b["y_m"] < y0 + sy + m):
                return False
        return True

    def blocks_door(self, wall: str, t0: float, t1: float) -> bool:
        return any(d["wall"] == wall and t0 < d["offset_m"] + d["width_m"] + 0.1
                   and d["offset_m"] - 0.1 < t1 for d in self.doors)

    def against_wall(self, wall: str, t0: float, width: float, depth: float, gap: float
                     ) -> tuple[float, float, float, float]:
        """(x0, y0, size_x, size_y) of a piece ``gap`` in front of ``wall``, spanning
        ``t0 .. t0 + width`` along it (from its first corner: y = 0 or x = 0)."""
        if wall == "left":
            return gap, t0, depth, width
        if wall == "right":
            return self.w - gap - depth, t0, depth, width
        if wall == "bottom":
            return t0, gap, width, depth
        return t0, self.l - gap - depth, width, depth

    def add(self, name: str, kind: FurnitureKind, rect: tuple[float, float, float, float],
            z0: float, height: float) -> None:
        x0, y0, sx, sy = rect
        self.boxes.append({"name": name, "material": kind.material, "x_m": x0, "y_m": y0,
                           "z_m": z0, "size_x_m": sx, "size_y_m": sy, "size_z_m": height})


def _draw_size(rng: np.random.Generator, kind: FurnitureKind) -> tuple[float, float, float, float]:
    """(depth, width, height, z0) of a piece."""
    return (float(rng.uniform(*kind.depth_m)), float(rng.uniform(*kind.width_m)),
            float(rng.uniform(*kind.height_m)), float(rng.uniform(*kind.z_m)))


def _place_wall_piece(rng: np.random.Generator, lay: _Layout, name: str, kind: FurnitureKind,
                      *, tries: int = 30) -> bool:
    """A piece against a wall (gap 2–5 cm), a share of them pushed into a corner."""
    walls = list(WALLS)
    weights = np.array([lay.span(w) for w in walls])
    for _ in range(tries):
        depth, width, height, z0 = _draw_size(rng, kind)
        wall = walls[int(rng.choice(4, p=weights / weights.sum()))]
        span = lay.span(wall)
        gap = float(rng.uniform(*WALL_GAP_M))
        if width > span - 2 * WALL_GAP_M[1]:
            continue
        cornered = rng.random() < CORNER_ALIGNED_SHARE
        if cornered:
            end_gap = float(rng.uniform(*WALL_GAP_M))
            t0 = end_gap if rng.random() < 0.5 else span - end_gap - width
        else:
            t0 = float(rng.uniform(WALL_GAP_M[1], span - WALL_GAP_M[1] - width))
        rect = lay.against_wall(wall, t0, width, depth, gap)
        if lay.blocks_door(wall, t0, t0 + width) or not lay.free_rect(*rect):
            continue
        lay.add(name, kind, rect, z0, height)
        lay.wall_gaps[name] = (wall, gap)
        if cornered:
            lay.corner_aligned.append(name)
        return True
    return False


def _place_free_piece(rng: np.random.Generator, lay: _Layout, name: str, kind: FurnitureKind,
                      *, tries: int = 30) -> bool:
    """A free-standing piece, >= 0.5 m from every wall, either way round."""
    c = FREE_STANDING_WALL_CLEARANCE_M
    for _ in range(tries):
        depth, width, height, z0 = _draw_size(rng, kind)
        sx, sy = (width, depth) if rng.random() < 0.5 else (depth, width)
        if sx > lay.w - 2 * c or sy > lay.l - 2 * c:
            continue
        x0 = float(rng.uniform(c, lay.w - c - sx))
        y0 = float(rng.uniform(c, lay.l - c - sy))
        if lay.free_rect(x0, y0, sx, sy):
            lay.add(name, kind, (x0, y0, sx, sy), z0, height)
            return True
    return False


def _place_end_face_piece(rng: np.random.Generator, lay: _Layout, index: int
                          ) -> tuple[str, str, int, float, float, float] | None:
    """A tall metal piece along a wall whose end face looks at a corner from 0.9–3.5 m:
    returns (name, wall, corner end 0/1, gap, depth, distance of the end face from the
    corner's side wall) with the piece added, or None."""
    walls = list(WALLS)
    weights = np.array([lay.span(w) for w in walls])
    for _ in range(30):
        kind = FURNITURE_KINDS[str(rng.choice(END_FACE_KINDS))]
        name = f"{kind.name}-{index}"
        depth, width, height, z0 = _draw_size(rng, kind)
        depth = max(depth, 0.35)  # the node (>= 0.3 m from the wall) must be in line
        height = max(height, END_FACE_MIN_HEIGHT_M)
        wall = walls[int(rng.choice(4, p=weights / weights.sum()))]
        span = lay.span(wall)
        gap = float(rng.uniform(*WALL_GAP_M))
        corner_end = int(rng.integers(2))
        # the node stands 0.3–1.0 m from the side wall, the end face 0.6–2.5 m beyond it
        near = float(rng.uniform(PAIR_MIN_WALL_M, PAIR_CORNER_MAX_M)) \
            + float(rng.uniform(*END_FACE_DISTANCE_M))
        width = min(width, span - near - WALL_GAP_M[1])
        if width < kind.width_m[0]:
            continue
        t0 = near if corner_end == 0 else span - near - width
        rect = lay.against_wall(wall, t0, width, depth, gap)
        if lay.blocks_door(wall, t0, t0 + width) or not lay.free_rect(*rect):
            continue
        lay.add(name, kind, rect, z0, height)
        lay.wall_gaps[name] = (wall, gap)
        return name, wall, corner_end, gap, depth, near
    return None


def _node_free(lay: _Layout, x: float, y: float) -> bool:
    """At least 0.3 m from every wall and clear of every piece of furniture by 0.15 m."""
    if min(x, lay.w - x, y, lay.l - y) < PAIR_MIN_WALL_M:
        return False
    c = PAIR_FURNITURE_CLEARANCE_M
    return not any(b["x_m"] - c <= x <= b["x_m"] + b["size_x_m"] + c
                   and b["y_m"] - c <= y <= b["y_m"] + b["size_y_m"] + c for b in lay.boxes)


def _along_wall_point(lay: _Layout, wall: str, normal_m: float, along_m: float
                      ) -> tuple[float, float]:
    """The point ``normal_m`` in front of ``wall``, ``along_m`` from its first corner."""
    return {"left": (normal_m, along_m), "right": (lay.w - normal_m, along_m),
            "bottom": (along_m, normal_m), "top": (along_m, lay.l - normal_m)}[wall]


def _trap_node(rng: np.random.Generator, lay: _Layout, placement: str,
               end_face: tuple[str, str, int, float, float, float] | None
               ) -> tuple[float, float] | None:
    """The node the placement rule puts (near a wall, in a corner, in line with an end
    face, or anywhere), clear of furniture; None when no try succeeds."""
    for _ in range(_NODE_TRIES):
        if placement == "near-wall":
            walls = list(WALLS)
            weights = np.array([lay.span(w) for w in walls])
            wall = walls[int(rng.choice(4, p=weights / weights.sum()))]
            span = lay.span(wall)
            p = _along_wall_point(lay, wall, float(rng.uniform(*NEAR_WALL_M)),
                                  float(rng.uniform(PAIR_MIN_WALL_M, span - PAIR_MIN_WALL_M)))
        elif placement == "corner":
            sx, sy = rng.uniform(PAIR_MIN_WALL_M, PAIR_CORNER_MAX_M, size=2)
            x = float(sx) if rng.random() < 0.5 else lay.w - float(sx)
            y = float(sy) if rng.random() < 0.5 else lay.l - float(sy)
            p = (x, y)
        elif placement == "end-face":
            _, wall, corner_end, gap, depth, face_m = end_face
            span = lay.span(wall)
            # in line with the end face (between the wall and the face's front edge), near
            # the corner, 0.6 m or more in front of the face
            normal = float(rng.uniform(PAIR_MIN_WALL_M, min(NEAR_WALL_M[1], gap + depth - 0.05)))
            side = float(rng.uniform(PAIR_MIN_WALL_M,
                                     min(PAIR_CORNER_MAX_M, face_m - END_FACE_DISTANCE_M[0])))
            p = _along_wall_point(lay, wall, normal, side if corner_end == 0 else span - side)
        else:
            p = (float(rng.uniform(0, lay.w)), float(rng.uniform(0, lay.l)))
        if _node_free(lay, *p):
            return p
    return None


def _end_face_in_view(lay: _Layout, node: tuple[float, float], piece: str) -> bool:
    """True when nothing stands between the trap node and the end face it looks at."""
    box = next(b for b in lay.boxes if b["name"] == piece)
    x, y = node
    x0, y0 = box["x_m"], box["y_m"]
    x1, y1 = x0 + box["size_x_m"], y0 + box["size_y_m"]
    wall = lay.wall_gaps[piece][0]
    if wall in ("left", "right"):  # the node looks along y at the face y = y0 or y1
        ya, yb = (y, y0) if y < y0 else (y1, y)
        strip = (x - 0.01, ya, 0.02, yb - ya)
    else:
        xa, xb = (x, x0) if x < x0 else (x1, x)
        strip = (xa, y - 0.01, xb - xa, 0.02)
    sx0, sy0, ssx, ssy = strip
    return not any(b["name"] != piece and sx0 < b["x_m"] + b["size_x_m"] and b["x_m"] < sx0 + ssx
                   and sy0 < b["y_m"] + b["size_y_m"] and b["y_m"] < sy0 + ssy
                   and b["z_m"] <= DEFAULT_NODE_HEIGHT_M <= b["z_m"] + b["size_z_m"]
                   for b in lay.boxes)


def _partner(rng: np.random.Generator, lay: _Layout, a: tuple[float, float]
             ) -> tuple[float, float] | None:
    for _ in range(_NODE_TRIES):
        angle = float(rng.uniform(0, 2 * math.pi))
        sep = float(rng.uniform(PAIR_MIN_SEPARATION_M, PAIR_MAX_SEPARATION_M))
        b = (a[0] + sep * math.cos(angle), a[1] + sep * math.sin(angle))
        if _node_free(lay, *b):
            return b
    return None


def furnished_room(seed: int) -> FurnishedRoom:
    """A seeded furnished rectangular room with one node pair (see the module doc and
    ``docs/simulator.md``). The same seed always gives the same room."""
    if isinstance(seed, bool) or not (isinstance(seed, int | np.integer) and seed >= 0):
        raise SceneError(f"room seed must be an integer >= 0, got {seed!r}", key="seed",
                         value=seed)
    rng = np.random.default_rng([int(seed), _FURNISHED_STREAM])
    placement = _choice(rng, PLACEMENT_SHARES)
    long_side = float(math.exp(rng.uniform(*np.log(FURNISHED_LONG_SIDE_M))))
    short_side = float(rng.uniform(FURNISHED_SHORT_SIDE_M[0],
                                   min(FURNISHED_SHORT_SIDE_M[1], long_side)))
    width, length = (long_side, short_side) if rng.random() < 0.5 else (short_side, long_side)
    height = float(rng.uniform(*FURNISHED_HEIGHT_M))
    materials = {w: _choice(rng, FURNISHED_WALL_MATERIALS) for w in WALLS}
    materials["floor"] = "concrete"
    materials["ceiling"] = _choice(rng, FURNISHED_CEILING_MATERIALS)
    doors = []
    for _ in range(int(rng.integers(FURNISHED_DOORS[0], FURNISHED_DOORS[1] + 1))):
        wall = WALLS[int(rng.integers(4))]
        span = length if wall in ("left", "right") else width
        offset = float(rng.uniform(0.1, span - DOOR_WIDTH_M - 0.1))
        if any(d["wall"] == wall and abs(d["offset_m"] - offset) < DOOR_WIDTH_M + 0.2
               for d in doors):
            continue
        doors.append({"wall": wall, "offset_m": offset, "width_m": DOOR_WIDTH_M,
                      "height_m": DOOR_HEIGHT_M, "material": "wood"})
    area = width * length
    # 2 pieces in a 3 x 3 m room, up to 8 from about 48 m² on
    n_pieces = int(rng.integers(FURNISHED_PIECES[0],
                                min(FURNISHED_PIECES[1], 2 + int(area // 8)) + 1))
    for _attempt in range(_ATTEMPTS):
        lay = _Layout(width, length, doors)
        end_face = None
        if placement == "end-face":
            end_face = _place_end_face_piece(rng, lay, 0)
            if end_face is None:
                continue
        elif rng.random() < FIRST_PIECE_METAL_SHARE:
            kind = FURNITURE_KINDS[str(rng.choice(("metal-shelving", "metal-cabinet")))]
            _place_wall_piece(rng, lay, f"{kind.name}-0", kind)
        else:
            _place_wall_piece(rng, lay, "bookcase-0", FURNITURE_KINDS["bookcase"])
        sofa = False
        for i in range(len(lay.boxes), n_pieces):
            kind = FURNITURE_KINDS[_choice(rng, {k: v for k, v in FURNITURE_WEIGHTS.items()
                                                 if not (sofa and k == "sofa")})]
            sofa |= kind.name == "sofa"
            if lay.footprint_share() > FURNITURE_MAX_FLOOR_SHARE:
                break
            if rng.random() < kind.wall_share:
                _place_wall_piece(rng, lay, f"{kind.name}-{i}", kind)
            else:
                _place_free_piece(rng, lay, f"{kind.name}-{i}", kind)
        if len(lay.boxes) < FURNISHED_PIECES[0]:
            continue
        a = _trap_node(rng, lay, placement, end_face)
        if a is None:
            continue
        if placement == "end-face" and not _end_face_in_view(lay, a, end_face[0]):
            continue
        b = _partner(rng, lay, a)
        if b is None:
            continue
        trap_node = 0 if placement == "open" else 1
        if rng.random() < 0.5:
            a, b = b, a
            trap_node = 0 if placement == "open" else 2
        scene = {"schema": SCENE_SCHEMA, "name": f"random-furnished-{seed}",
                 "description": f"generated furnished room (seed {seed}, {placement} pair)",
                 "room": {"width_m": width, "length_m": length, "height_m": height,
                          "materials": materials, "doors": doors},
                 "furniture": lay.boxes,
                 "pairs": {"explicit": [[{"x_m": a[0], "y_m": a[1]},
                                         {"x_m": b[0], "y_m": b[1]}]]}}
        return FurnishedRoom(int(seed), scene, placement, trap_node, dict(lay.wall_gaps),
                             end_face[0] if end_face else None,
                             tuple(lay.corner_aligned))
    raise SceneError(f"random-furnished: no layout for room seed {seed} after {_ATTEMPTS} "
                     "attempts", key="seed", value=seed)
