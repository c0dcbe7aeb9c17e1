"""Built-in propagation model: 3D image sources for a monostatic node in a furnished room.

TX and RX antennas of a node are co-located, so every path starts and ends at the node.
Paths found:

* specular reflections from the room's walls, floor and ceiling up to ``max_order``
  bounces (order 1: wall, floor, ceiling; order 2: corner double reflections wall–wall,
  wall–floor, floor–ceiling, …; order 3: corner + floor, …);
* specular reflections from furniture faces (finite plates: only where the specular point
  lies on the face), alone and combined with one room surface (order ≤ 2);
* edge scattering from the vertical and top edges of furniture, as point scatterers with a
  radar cross-section, so furniture returns energy to a node that does not face it squarely.

Every path is validated by back-tracing its image: each specular point must lie on its
face, in front of it, and the segments must not cross furniture (an opaque material drops
the path; others add their penetration loss). Path amplitudes follow the image (Friis)
link budget ``lambda / (4 pi L) * prod(Gamma)`` and the radar equation for scatterers;
antenna gains are applied by the channel (they differ per sector).
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass

import numpy as np

from sectormap.firmware_iface.base import SPEED_OF_LIGHT_M_S
from sectormap.firmware_iface.sim.materials import Material
from sectormap.firmware_iface.sim.scene import WALLS, Box, NodePlacement, Scene

DEFAULT_MAX_ORDER = 3
FURNITURE_MAX_ORDER = 2
# Monostatic RCS of a furniture edge, for a metal edge; other materials scale by their
# normal-incidence power reflectivity. About a 90° wedge of 0.5 m seen broadside at 3.5 GHz.
EDGE_RCS_M2 = 0.1
_EPS = 1e-9
# Walls are extended past their ends by the path's first Fresnel-zone radius when a specular
# point is validated: a corner a fraction of a degree off square still returns its double
# bounce to a monostatic node (the ray misses the apex by much less than a Fresnel zone),
# where exact geometric optics would lose it.


@dataclass(frozen=True)
class Path:
    """One propagation path of a node's self-to-self channel.

    ``gain`` is the complex amplitude relative to the TX amplitude with isotropic antennas
    (carrier phase included); ``delay_s`` the round trip; angles in the ROOM frame (deg):
    azimuth CCW from +x, elevation above the horizon, for arrival at RX and departure at TX.
    ``order`` = number of interactions; ``kind`` in {"wall", "floor", "ceiling", "corner",
    "wall+floor", "wall+ceiling", "furniture", "scatter", "multi"}; ``label`` names the
    surfaces in order.
    """

    delay_s: float
    gain: complex
    azimuth_deg: float
    elevation_deg: float
    departure_azimuth_deg: float
    departure_elevation_deg: float
    order: int
    kind: str
    label: str

    @property
    def length_m(self) -> float:
        return self.delay_s * SPEED_OF_LIGHT_M_S


@dataclass(frozen=True)
class Face:
    """A bounded reflecting plane."""

    name: str
    point: np.ndarray  # a point on the plane
    normal: np.ndarray  # unit normal pointing to the reflecting side
    vertical: bool
    material: Material
    box: Box | None  # furniture the face belongs to
    contains: object  # callable(point) -> Material | None (None = outside the face)


def _room_faces(scene: Scene) -> list[Face]:
    room = scene.room
    fp = room.footprint
    corners = {"bottom": (fp[0], fp[1]), "right": (fp[1], fp[2]), "top": (fp[2], fp[3]),
               "left": (fp[3], fp[0])}
    centre = fp.mean(axis=0)
    faces = []
    for wall in WALLS:
        a, b = corners[wall]
        d = (b - a) / np.linalg.norm(b - a)
        n2 = np.array([-d[1], d[0]])
        if np.dot(centre - a, n2) < 0:
            n2 = -n2
        normal = np.array([n2[0], n2[1], 0.0])
        doors = [door for door in room.doors if door.wall == wall]
        # doors' offsets run from the wall's first corner: left/right from the bottom
        # (y = 0) end, bottom/top from the left (x = 0) end
        origin = {"left": fp[0], "right": fp[1], "bottom": fp[0], "top": fp[3]}[wall]
        length = float(np.linalg.norm(b - a))

        def contains(p: np.ndarray, margin: float = 0.0, a=a, d=d, length=length, doors=doors,
                     origin=origin, wall=wall) -> Material | None:
            t = float(np.dot(p[:2] - a, d))
            if not (-margin - _EPS <= t <= length + margin + _EPS
                    and -_EPS <= p[2] <= room.height_m + _EPS):
                return None
            s = float(np.linalg.norm(p[:2] - origin))
            for door in doors:
                if door.offset_m <= s <= door.offset_m + door.width_m and p[2] <= door.height_m:
                    return door.material
            return room.materials[wall]

        faces.append(Face(wall, np.array([a[0], a[1], 0.0]), normal, True,
                          room.materials[wall], None, contains))

    def in_footprint(p: np.ndarray, material: Material, margin: float = 0.0) -> Material | None:
        x, y = float(p[0]), float(p[1])
        return material if room.contains(x, y, -1e-6) else None

    faces.append(Face("floor", np.zeros(3), np.array([0.0, 0.0, 1.0]), False,
                      room.materials["floor"], None,
                      lambda p, margin=0.0, m=room.materials["floor"]: in_footprint(p, m)))
    faces.append(Face("ceiling", np.array([0.0, 0.0, room.height_m]), np.array([0.0, 0.0, -1.0]),
                      False, room.materials["ceiling"], None,
                      lambda p, margin=0.0, m=room.materials["ceiling"]: in_footprint(p, m)))
    return faces


def _box_faces(box: Box) -> list[Face]:
    lo, hi = np.array(box.lo), np.array(box.hi)
    faces = []
    for axis in range(3):
        for side, value in ((-1.0, lo[axis]), (1.0, hi[axis])):
            if axis == 2 and side < 0 and value <= _EPS:
                continue  # a face on the floor reflects nothing
            normal = np.zeros(3)
            normal[axis] = side
            point = np.zeros(3)
            point[axis] = value
            others = [i for i in range(3) if i != axis]

            def contains(p: np.ndarray, margin: float = 0.0, others=others,
                         m=box.material) -> Material | None:
                ok = all(lo[i] - _EPS <= p[i] <= hi[i] + _EPS for i in others)
                return m if ok else None

            faces.append(Face(f"{box.name}.{'xyz'[axis]}{'-+'[side > 0]}", point, normal,
                              axis != 2, box.material, box, contains))
    return faces


def _reflect(point: np.ndarray, face: Face) -> np.ndarray:
    return point - 2.0 * np.dot(point - face.point, face.normal) * face.normal


def _segment_loss_db(a: np.ndarray, b: np.ndarray, boxes: tuple[Box, ...],
                     skip: set[str]) -> float:
    """Penetration loss (dB) of segment a→b through furniture (inf when blocked)."""
    total = 0.0
    d = b - a
    for box in boxes:
        if box.name in skip:
            continue
        lo, hi = np.array(box.lo), np.array(box.hi)
        with np.errstate(divide="ignore", invalid="ignore"):
            t1 = (lo - a) / d
            t2 = (hi - a) / d
        tmin = np.where(d == 0, np.where((a >= lo) & (a <= hi), -np.inf, np.inf),
                        np.minimum(t1, t2))
        tmax = np.where(d == 0, np.where((a >= lo) & (a <= hi), np.inf, -np.inf),
                        np.maximum(t1, t2))
        enter, leave = float(np.max(tmin)), float(np.min(tmax))
        if enter < leave and leave > 1e-6 and enter < 1 - 1e-6:
            total += box.material.penetration_loss_db
            if math.isinf(total):
                return total
    return total


def _angles(v: np.ndarray) -> tuple[float, float]:
    horizontal = math.hypot(v[0], v[1])
    return math.degrees(math.atan2(v[1], v[0])), math.degrees(math.atan2(v[2], horizontal))


def _kind(faces: tuple[Face, ...]) -> str:
    names = [f.name for f in faces]
    if any(f.box is not None for f in faces):
        return "furniture"
    walls = [n for n in names if n in WALLS]
    if len(faces) == 1:
        return "wall" if walls else names[0]
    if len(walls) == 2 and len(faces) == 2:
        return "corner" if {"left", "right"} != set(walls) and {"bottom", "top"} != set(walls) \
            else "multi"
    if len(walls) == 1 and len(faces) == 2:
        return "wall+" + next(n for n in names if n not in WALLS)
    return "multi"


def trace_paths(scene: Scene, node: NodePlacement, carrier_hz: float,
                max_order: int = DEFAULT_MAX_ORDER) -> list[Path]:
    """All built-in model paths of ``node``'s self-to-self channel, sorted by delay."""
    wavelength = SPEED_OF_LIGHT_M_S / carrier_hz
    k0 = 2 * math.pi / wavelength
    room_faces = _room_faces(scene)
    furniture_faces = [f for box in scene.furniture for f in _box_faces(box)]
    all_faces = room_faces + furniture_faces
    x = node.position
    paths: list[Path] = []
    seen_images: set = set()

    def sequences():
        for order in range(1, max_order + 1):
            pool = all_faces if order <= FURNITURE_MAX_ORDER else room_faces
            for seq in itertools.product(pool, repeat=order):
                if any(a is b for a, b in itertools.pairwise(seq)):
                    continue
                if order > 1 and sum(f.box is not None for f in seq) > 1:
                    continue  # furniture–furniture bounces: negligible, and many
                yield seq

    for seq in sequences():
        images = [x]
        for face in seq:
            images.append(_reflect(images[-1], face))
        fresnel_m = math.sqrt(wavelength * float(np.linalg.norm(images[-1] - x)) / 4)
        # back-trace from the receiver (at x) to the last image, face by face
        points: list[np.ndarray] = []
        start = x
        valid = True
        gamma = 1.0 + 0j
        for j in range(len(seq) - 1, -1, -1):
            face, target = seq[j], images[j + 1]
            d = target - start
            denom = float(np.dot(d, face.normal))
            if denom >= -_EPS:  # the ray must travel toward the face's reflecting side
                valid = False
                break
            t = float(np.dot(face.point - start, face.normal)) / denom
            # t == 0: the previous bounce lies on this face too (a 90-degree corner seen by
            # a monostatic node: both bounces degenerate into the corner's apex); a corner
            # slightly off square puts it a little behind, within the Fresnel zone
            slack = fresnel_m / float(np.linalg.norm(d)) if face.box is None else 1e-9
            if not (-slack <= t < 1 - 1e-9):
                valid = False
                break
            p = start + t * d
            material = face.contains(p, fresnel_m if face.box is None else 0.0)
            if material is None:
                valid = False
                break
            cos_i = abs(denom) / float(np.linalg.norm(d))
            gamma *= complex(material.reflection(cos_i, carrier_hz,
                                                 vertical_surface=face.vertical))
            points.append(p)
            start = p
        if not valid:
            continue
        # the first bounce point must also see the transmitter from its reflecting side
        if np.dot(x - seq[0].point, seq[0].normal) <= _EPS:
            continue
        chain = [x] + points[::-1] + [x]  # TX -> P1 -> ... -> Pk -> RX
        loss_db = 0.0
        for j, (a, b) in enumerate(itertools.pairwise(chain)):
            skip = set()
            if j > 0 and seq[j - 1].box is not None:
                skip.add(seq[j - 1].box.name)
            if j < len(seq) and seq[j].box is not None:
                skip.add(seq[j].box.name)
            loss_db += _segment_loss_db(a, b, scene.furniture, skip)
            if math.isinf(loss_db):
                break
        if math.isinf(loss_db):
            continue
        # reflections across perpendicular planes commute: (left, top) and (top, left)
        # are one image, hence one path
        # and a corner of two adjacent walls a little off square gives two nearly equal
        # images that are one return: keep the first
        adjacent_walls = (len(seq) == 2 and all(f.name in WALLS for f in seq)
                          and abs(float(np.dot(seq[0].normal, seq[1].normal))) < 0.1)
        key = (None if adjacent_walls else tuple(np.round(images[-1], 9)),
               frozenset(f.name for f in seq))
        if key in seen_images:
            continue
        seen_images.add(key)
        length = float(np.linalg.norm(images[-1] - x))
        amplitude = wavelength / (4 * math.pi * length) * 10 ** (-loss_db / 20)
        gain = amplitude * gamma * np.exp(-1j * k0 * length)
        az, el = _angles(points[0] - x)  # arrival: from the last bounce point (reversed chain)
        daz, dele = _angles(chain[1] - x)
        # points[0] is the bounce nearest the receiver
        paths.append(Path(length / SPEED_OF_LIGHT_M_S, complex(gain), az, el, daz, dele,
                          len(seq), _kind(seq), "+".join(f.name for f in seq)))

    paths.extend(_edge_scatterers(scene, node, carrier_hz))
    paths.sort(key=lambda p: p.delay_s)
    return paths


def _edge_scatterers(scene: Scene, node: NodePlacement, carrier_hz: float) -> list[Path]:
    """Point scatterers on furniture edges: the point of each vertical edge at node height
    (clamped to the edge) and the nearest point of each top edge."""
    wavelength = SPEED_OF_LIGHT_M_S / carrier_hz
    k0 = 2 * math.pi / wavelength
    x = node.position
    out = []
    for box in scene.furniture:
        (x0, y0, z0), (x1, y1, z1) = box.lo, box.hi
        reflectivity = abs(complex(box.material.reflection(1.0, carrier_hz,
                                                           vertical_surface=True))) ** 2
        rcs = EDGE_RCS_M2 * reflectivity
        zc = min(max(x[2], z0), z1)
        points = [np.array([cx, cy, zc]) for cx in (x0, x1) for cy in (y0, y1)]
        for (ax, ay), (bx, by) in (((x0, y0), (x1, y0)), ((x1, y0), (x1, y1)),
                                   ((x1, y1), (x0, y1)), ((x0, y1), (x0, y0))):
            a, b = np.array([ax, ay, z1]), np.array([bx, by, z1])
            d = b - a
            t = min(max(float(np.dot(x - a, d) / np.dot(d, d)), 0.0), 1.0)
            points.append(a + t * d)
        unique = {tuple(np.round(p, 4)): p for p in points}
        for p in unique.values():
            # only edges the node can see: the segment must not cross this or another box
            v = p - x
            r = float(np.linalg.norm(v))
            probe = x + v * (1 - 1e-3 / max(r, 1e-3))
            loss_db = 2 * _segment_loss_db(x, probe, scene.furniture, set())
            if math.isinf(loss_db) or r < 0.05:
                continue
            amplitude = math.sqrt(wavelength**2 * rcs / ((4 * math.pi) ** 3 * r**4))
            amplitude *= 10 ** (-loss_db / 20)
            gain = amplitude * np.exp(-1j * (2 * k0 * r + math.pi / 2))
            az, el = _angles(v)
            out.append(Path(2 * r / SPEED_OF_LIGHT_M_S, complex(gain), az, el, az, el, 1,
                            "scatter", f"{box.name}.edge"))
    return out
