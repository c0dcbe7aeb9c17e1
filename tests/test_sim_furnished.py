"""The furnished-room generator (``random-furnished``): determinism per seed, the
constraints every room satisfies, the shares of the trap placements, the traps' physics
(an end face in line with a corner node is the strongest return of the sector looking
along the wall; furniture–wall double bounces), and the disjoint seed sets."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest

from sectormap.firmware_iface.sim.channel import ChannelSimulator
from sectormap.firmware_iface.sim.errors import SceneError
from sectormap.firmware_iface.sim.generate import (
    END_FACE_DISTANCE_M,
    FURNISHED_HEIGHT_M,
    FURNISHED_PIECES,
    NEAR_WALL_M,
    PLACEMENT_SHARES,
    SEED_SETS,
    WALL_GAP_M,
    furnished_room,
)
from sectormap.firmware_iface.sim.scene import WALLS

SEEDS = range(0, 1000)  # the tune set: the generator's own checks never need held-out rooms
TOL = 1e-9


@pytest.fixture(scope="module")
def rooms():
    return [furnished_room(s) for s in SEEDS]


def _wall_distance(box, wall: str, width: float, length: float) -> float:
    """Gap (m) between a box and a wall of the room."""
    return {"left": box.lo[0], "right": width - box.hi[0], "bottom": box.lo[1],
            "top": length - box.hi[1]}[wall]


def test_the_same_seed_gives_the_same_room_whatever_was_drawn_before():
    first = [furnished_room(s).scene for s in (5, 17, 123)]
    again = [furnished_room(s).scene for s in (123, 17, 5)][::-1]
    assert first == again
    assert furnished_room(5).scene != furnished_room(6).scene


def test_a_negative_or_non_integer_seed_is_refused():
    with pytest.raises(SceneError, match="seed"):
        furnished_room(-1)
    with pytest.raises(SceneError, match="seed"):
        furnished_room(1.5)


def test_rooms_are_3x3_to_12x8_m_with_2_to_8_pieces_inside(rooms):
    for room in rooms:
        scene = room.to_scene()
        w, length, h = scene.room.width_m, scene.room.length_m, scene.room.height_m
        assert 3.0 - TOL <= min(w, length) and max(w, length) <= 12.0 + TOL
        assert min(w, length) <= 8.0 + TOL
        assert FURNISHED_HEIGHT_M[0] - TOL <= h <= FURNISHED_HEIGHT_M[1] + TOL
        assert FURNISHED_PIECES[0] <= len(scene.furniture) <= FURNISHED_PIECES[1]
        for box in scene.furniture:
            assert min(box.lo) >= -TOL
            assert box.hi[0] <= w + TOL and box.hi[1] <= length + TOL and box.hi[2] <= h + TOL
        for a, b in itertools.combinations(scene.furniture, 2):  # footprints do not overlap
            overlap_x = min(a.hi[0], b.hi[0]) - max(a.lo[0], b.lo[0])
            overlap_y = min(a.hi[1], b.hi[1]) - max(a.lo[1], b.lo[1])
            assert overlap_x <= 0 or overlap_y <= 0, (room.seed, a.name, b.name)


def test_furniture_against_a_wall_stands_2_to_5_cm_from_it_and_the_rest_half_a_metre(rooms):
    flush_metal_rooms = 0
    for room in rooms:
        scene = room.to_scene()
        w, length = scene.room.width_m, scene.room.length_m
        metal_flush = False
        for box in scene.furniture:
            gaps = {wall: _wall_distance(box, wall, w, length) for wall in WALLS}
            if box.name in room.wall_gaps_m:
                wall, gap = room.wall_gaps_m[box.name]
                assert gaps[wall] == pytest.approx(gap, abs=1e-12)
                assert WALL_GAP_M[0] - TOL <= gap <= WALL_GAP_M[1] + TOL
                metal_flush |= box.material.name == "metal"
            # nothing is closer to any wall than the gap; free-standing pieces keep 0.5 m
            assert min(gaps.values()) >= WALL_GAP_M[0] - TOL, (room.seed, box.name, gaps)
            if box.name not in room.wall_gaps_m:
                assert min(gaps.values()) >= 0.5 - TOL, (room.seed, box.name, gaps)
        flush_metal_rooms += metal_flush
    # the first piece is metal against a wall in 20 % (end-face rooms) + 80 % x 85 % of the
    # rooms, when it fits; later pieces add more
    assert flush_metal_rooms / len(rooms) >= 0.8


def test_nodes_are_in_the_room_clear_of_furniture_and_1_to_4_m_apart(rooms):
    for room in rooms:
        scene = room.to_scene()
        a, b = scene.pair(0)
        for node in (a, b):
            assert min(scene.room.wall_distances(node.x_m, node.y_m)) >= 0.3 - TOL
            assert not any(box.contains_xy(node.x_m, node.y_m, 0.15 - TOL)
                           for box in scene.furniture), (room.seed, node)
        assert 1.0 - TOL <= math.hypot(a.x_m - b.x_m, a.y_m - b.y_m) <= 4.0 + TOL


def test_placement_rules_appear_in_their_shares_and_place_their_node(rooms):
    counts = {name: 0 for name in PLACEMENT_SHARES}
    near_wall = corner = 0
    for room in rooms:
        counts[room.placement] += 1
        scene = room.to_scene()
        nodes = scene.pair(0)
        dists = [sorted(scene.room.wall_distances(n.x_m, n.y_m)) for n in nodes]
        near_wall += any(NEAR_WALL_M[0] - TOL <= d[0] <= NEAR_WALL_M[1] + TOL for d in dists)
        corner += any(d[1] <= 1.0 + TOL for d in dists)
        if room.placement == "open":
            assert room.trap_node == 0
            continue
        d = dists[room.trap_node - 1]
        if room.placement == "near-wall":
            assert NEAR_WALL_M[0] - TOL <= d[0] <= NEAR_WALL_M[1] + TOL
        else:  # corner and end-face: within 1 m of two walls
            assert d[1] <= 1.0 + TOL
    n = len(rooms)
    for name, share in PLACEMENT_SHARES.items():
        # binomial: sd = sqrt(p (1 - p) / n) <= 1.6 % for n = 1000; 5 % is > 3 sd
        assert abs(counts[name] / n - share) < 0.05, (name, counts[name])
    # near-wall and end-face rooms guarantee a node 0.3-0.7 m from a wall, corner and
    # end-face rooms a node near a corner; open placements add some of both
    assert near_wall / n >= PLACEMENT_SHARES["near-wall"] + PLACEMENT_SHARES["end-face"]
    assert corner / n >= PLACEMENT_SHARES["corner"] + PLACEMENT_SHARES["end-face"]


def _end_face(room):
    """(scene, trap node placement, end-face box, sector looking at it, face label)."""
    scene = room.to_scene()
    node = scene.pair(0)[room.trap_node - 1]
    box = next(b for b in scene.furniture if b.name == room.end_face)
    wall, _ = room.wall_gaps_m[room.end_face]
    if wall in ("left", "right"):
        sector = 2 if box.lo[1] > node.y_m else 6  # +y or -y
        label = f"{box.name}.y{'-' if sector == 2 else '+'}"
    else:
        sector = 0 if box.lo[0] > node.x_m else 4  # +x or -x
        label = f"{box.name}.x{'-' if sector == 0 else '+'}"
    return scene, node, box, wall, sector, label


def test_end_face_rooms_put_a_tall_metal_end_face_in_line_with_the_corner_node(rooms):
    checked = 0
    for room in rooms:
        if room.placement != "end-face":
            continue
        scene, node, box, wall, sector, _ = _end_face(room)
        assert box.material.name == "metal" and box.hi[2] > node.z_m + 0.2
        along = 1 if wall in ("left", "right") else 0  # the axis along the wall
        across = 1 - along
        # in line: the node's distance from the wall lies within the face's extent
        assert box.lo[across] - TOL <= node.position[across] <= box.hi[across] + TOL
        ahead = (box.lo[along] - node.position[along] if sector in (0, 2)
                 else node.position[along] - box.hi[along])
        assert END_FACE_DISTANCE_M[0] - TOL <= ahead <= END_FACE_DISTANCE_M[1] + 0.7 + TOL
        checked += 1
    assert checked > 100


def test_the_end_face_is_the_strongest_return_of_the_sector_looking_along_the_wall(rooms):
    end_face_rooms = [r for r in rooms if r.placement == "end-face"][:40]
    for room in end_face_rooms:
        scene, _, _, _, sector, label = _end_face(room)
        sim = ChannelSimulator(scene, pair=0, node=room.trap_node, noise=False)
        strongest = sim.paths[int(np.argmax(np.abs(sim.path_gains[sector])))]
        assert strongest.label == label, (room.seed, strongest.label, label)


def test_furniture_wall_double_bounces_outshine_the_walls_in_some_sectors(rooms):
    """In a share of nodes a furniture face + wall double bounce is stronger, in some
    sector, than every direct wall echo of that sector (the model finds 30 % on seeds
    0-79; a fifth is the floor this asserts)."""
    outshone = nodes = 0
    for room in rooms[:80]:
        scene = room.to_scene()
        for node in (1, 2):
            sim = ChannelSimulator(scene, pair=0, node=node, noise=False)
            power = np.abs(sim.path_gains) ** 2
            double = [k for k, p in enumerate(sim.paths) if p.order == 2
                      and p.kind == "furniture" and set(p.label.split("+")) & set(WALLS)]
            walls = [k for k, p in enumerate(sim.paths) if p.kind == "wall"]
            nodes += 1
            if double and walls:
                outshone += bool(np.any(power[:, double].max(axis=1)
                                        > power[:, walls].max(axis=1)))
    assert outshone / nodes >= 0.2


def test_seed_sets_are_disjoint_and_start_where_documented():
    tune, heldout = SEED_SETS["tune"], SEED_SETS["heldout"]
    assert (tune.start, tune.stop) == (0, 1000)
    assert heldout.start == 1_000_000
    assert tune.stop <= heldout.start  # disjoint ranges
    assert not set(tune) & set(range(heldout.start, heldout.start + 1000))
