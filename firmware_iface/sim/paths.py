"""External propagation: a paths file that replaces the built-in model.

A ray tracer (Sionna RT, the WHERE2 ray-tracing data, …) writes, for every node of every
pair placement, the self-to-self paths it found; the simulated radio then applies the
sector patterns, leakage, noise and ADC to them exactly as to the built-in model's paths.
Schema ``sectormap.paths/1`` (JSON), documented in ``docs/simulator.md``::

    {"schema": "sectormap.paths/1", "name": "...", "carrier_hz": 3.5e9,
     "room": {"width_m": 5.1, "length_m": 7.3, "height_m": 2.4},
     "pairs": [{"nodes": [{"x_m": 0.9, "y_m": 6.5, "z_m": 1.5, "heading_deg": 0.0,
                           "paths": [{"delay_s": 8.0e-9, "gain_re": 1e-3, "gain_im": 0.0,
                                      "azimuth_deg": 180.0, "elevation_deg": 0.0,
                                      "departure_azimuth_deg": 180.0,
                                      "departure_elevation_deg": 0.0,
                                      "order": 1, "kind": "wall"}, ...]},
                          {...node 2...}]}, ...]}

Coordinates are the room frame (origin at the lower-left floor corner; the room rectangle
is the ground truth for evaluation). ``gain`` is the complex path amplitude relative to the
TX amplitude for isotropic antennas, carrier phase included; angles in degrees in the room
frame, arrival at the RX and departure at the TX (departure defaults to arrival, as for a
specular monostatic path); ``delay_s`` the round trip.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path as FilePath

from sectormap.firmware_iface.base import DEFAULT_NODE_HEIGHT_M, SPEED_OF_LIGHT_M_S
from sectormap.firmware_iface.sim.errors import SceneError
from sectormap.firmware_iface.sim.materials import builtin_materials
from sectormap.firmware_iface.sim.propagation import Path
from sectormap.firmware_iface.sim.scene import (
    SURFACES,
    NodePlacement,
    Room,
    Scene,
    validate_placement,
)

PATHS_SCHEMA = "sectormap.paths/1"


@dataclass(frozen=True)
class PathsFile:
    """Parsed external paths: per pair, per node, a placement and its paths."""

    name: str
    carrier_hz: float
    pairs: tuple[tuple[tuple[NodePlacement, tuple[Path, ...]], ...], ...]

    def placements(self, pair: int) -> tuple[NodePlacement, NodePlacement]:
        self._check(pair)
        a, b = self.pairs[pair]
        return a[0], b[0]

    def node_paths(self, pair: int, node: int) -> list[Path]:
        self._check(pair)
        return list(self.pairs[pair][node - 1][1])

    def _check(self, pair: int) -> None:
        if not (isinstance(pair, int) and 0 <= pair < len(self.pairs)):
            raise SceneError(f"{self.name}: pair {pair!r} out of range 0..{len(self.pairs) - 1}",
                             key="pair", value=pair)


# a round trip beyond this (3 km one way) is no indoor path but a unit error
MAX_PATH_DELAY_S = 20e-6


def _finite(entry: dict, key: str, where: str, source: str, default: float | None = None,
            positive: bool = False) -> float:
    value = entry.get(key, default)
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        raise SceneError(f"{source}: {where}.{key} must be a finite number, got {value!r}",
                         key=f"{where}.{key}", value=value)
    if positive and value <= 0:
        raise SceneError(f"{source}: {where}.{key} must be > 0, got {value!r}",
                         key=f"{where}.{key}", value=value)
    return float(value)


def parse_paths(data: dict, source: str = "paths") -> tuple[PathsFile, Room]:
    """Validate a ``sectormap.paths/1`` document; returns the paths and the room."""
    if not isinstance(data, dict) or data.get("schema") != PATHS_SCHEMA:
        raise SceneError(f"{source}: schema must be {PATHS_SCHEMA!r}, got "
                         f"{data.get('schema') if isinstance(data, dict) else data!r}",
                         key="schema", value=data.get("schema") if isinstance(data, dict) else None)
    carrier = _finite(data, "carrier_hz", "", source, positive=True)
    room_in = data.get("room")
    if not isinstance(room_in, dict):
        raise SceneError(f"{source}: missing room object", key="room", value=room_in)
    concrete = builtin_materials()["concrete"]
    room = Room(_finite(room_in, "width_m", "room", source, positive=True),
                _finite(room_in, "length_m", "room", source, positive=True),
                _finite(room_in, "height_m", "room", source, positive=True),
                {s: concrete for s in SURFACES})
    pairs_in = data.get("pairs")
    if not isinstance(pairs_in, list) or not pairs_in:
        raise SceneError(f"{source}: pairs must be a non-empty list", key="pairs", value=pairs_in)
    pairs = []
    for i, pair in enumerate(pairs_in):
        nodes = pair.get("nodes") if isinstance(pair, dict) else None
        if not isinstance(nodes, list) or len(nodes) != 2:
            raise SceneError(f"{source}: pairs[{i}].nodes must list two nodes",
                             key=f"pairs[{i}].nodes", value=nodes)
        out_nodes = []
        for j, node in enumerate(nodes):
            where = f"pairs[{i}].nodes[{j}]"
            if not isinstance(node, dict):
                raise SceneError(f"{source}: {where} must be an object", key=where, value=node)
            placement = NodePlacement(_finite(node, "x_m", where, source),
                                      _finite(node, "y_m", where, source),
                                      _finite(node, "z_m", where, source, default=DEFAULT_NODE_HEIGHT_M),
                                      _finite(node, "heading_deg", where, source, default=0.0))
            paths_in = node.get("paths")
            if not isinstance(paths_in, list):
                raise SceneError(f"{source}: {where}.paths must be a list", key=f"{where}.paths",
                                 value=paths_in)
            paths = []
            for k, p in enumerate(paths_in):
                pw = f"{where}.paths[{k}]"
                if not isinstance(p, dict):
                    raise SceneError(f"{source}: {pw} must be an object", key=pw, value=p)
                az = _finite(p, "azimuth_deg", pw, source)
                el = _finite(p, "elevation_deg", pw, source)
                dep_az = _finite(p, "departure_azimuth_deg", pw, source, default=az)
                dep_el = _finite(p, "departure_elevation_deg", pw, source, default=el)
                for key, v, bound in (("azimuth_deg", az, 360.0), ("elevation_deg", el, 90.0),
                                      ("departure_azimuth_deg", dep_az, 360.0),
                                      ("departure_elevation_deg", dep_el, 90.0)):
                    if not -bound <= v <= bound:
                        raise SceneError(f"{source}: {pw}.{key} must be in [-{bound:g}, "
                                         f"{bound:g}] degrees, got {v}", key=f"{pw}.{key}",
                                         value=v)
                delay = _finite(p, "delay_s", pw, source, positive=True)
                if delay > MAX_PATH_DELAY_S:
                    raise SceneError(f"{source}: {pw}.delay_s {delay!r} s is a round trip of "
                                     f"{delay * SPEED_OF_LIGHT_M_S / 2e3:.4g} km: beyond any indoor "
                                     f"path (at most {MAX_PATH_DELAY_S:g} s; a delay in ns?)",
                                     key=f"{pw}.delay_s", value=delay)
                gain = complex(_finite(p, "gain_re", pw, source),
                               _finite(p, "gain_im", pw, source))
                if abs(gain) > 1.0:
                    raise SceneError(f"{source}: {pw} gain |{gain}| = {abs(gain):.4g} exceeds 1: "
                                     f"a passive path cannot return more than the TX amplitude",
                                     key=f"{pw}.gain", value=gain)
                order = p.get("order", 1)
                if not (isinstance(order, int) and order >= 0):
                    raise SceneError(f"{source}: {pw}.order must be an integer >= 0, got "
                                     f"{order!r}", key=f"{pw}.order", value=order)
                paths.append(Path(delay, gain, az, el, dep_az, dep_el, order,
                                  str(p.get("kind", "external")),
                                  str(p.get("label", p.get("kind", "")))))
            paths.sort(key=lambda q: q.delay_s)
            out_nodes.append((placement, tuple(paths)))
        pairs.append(tuple(out_nodes))
    return PathsFile(str(data.get("name", source)), carrier, tuple(pairs)), room


def scene_from_paths(data: dict, source: str = "paths") -> Scene:
    """A :class:`Scene` whose propagation is the given external paths."""
    paths_file, room = parse_paths(data, source)
    scene = Scene(paths_file.name, f"external paths from {source}", room, (), (), {}, None,
                  source, paths_file)
    for i, pair in enumerate(paths_file.pairs):
        for j, (placement, _) in enumerate(pair):
            validate_placement(scene, placement, f"pairs[{i}].nodes[{j}]")
    return Scene(scene.name, scene.description, room, (),
                 tuple(paths_file.placements(i) for i in range(len(paths_file.pairs))), {},
                 None, source, paths_file)


def export_paths(scene: Scene, pairs: list[int], carrier_hz: float, out: str | FilePath,
                 max_order: int | None = None) -> None:
    """Write the built-in model's paths of ``pairs`` of ``scene`` as a paths file."""
    from sectormap.firmware_iface.sim.propagation import DEFAULT_MAX_ORDER, trace_paths
    doc = {"schema": PATHS_SCHEMA, "name": f"{scene.name} (built-in model)",
           "carrier_hz": carrier_hz,
           "room": {"width_m": scene.room.width_m, "length_m": scene.room.length_m,
                    "height_m": scene.room.height_m}, "pairs": []}
    for index in pairs:
        nodes = []
        for placement in scene.pair(index):
            paths = trace_paths(scene, placement, carrier_hz, max_order or DEFAULT_MAX_ORDER)
            nodes.append({"x_m": placement.x_m, "y_m": placement.y_m, "z_m": placement.z_m,
                          "heading_deg": placement.heading_deg,
                          "paths": [{"delay_s": p.delay_s, "gain_re": p.gain.real,
                                     "gain_im": p.gain.imag, "azimuth_deg": p.azimuth_deg,
                                     "elevation_deg": p.elevation_deg,
                                     "departure_azimuth_deg": p.departure_azimuth_deg,
                                     "departure_elevation_deg": p.departure_elevation_deg,
                                     "order": p.order, "kind": p.kind, "label": p.label}
                                    for p in paths]})
        doc["pairs"].append({"nodes": nodes})
    FilePath(out).write_text(json.dumps(doc, indent=1))
