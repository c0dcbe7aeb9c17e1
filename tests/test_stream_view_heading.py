"""``sectormap view`` of a map that found node 1's heading: what it draws, as data.

A room 6 m × 4 m, turned so that node 1 (at the origin) faces 37° from the room's x axis.
The estimator names the walls from the heading it found (node 1 at −53° in the walls'
frame, a quarter turn from 37°); drawn in node 1's own frame the estimated room and the
true one are the same rectangle, whatever the naming.
"""

from __future__ import annotations

import math

import pytest

from sectormap.estimator.geometry import body_to_wall_frame, node_wall_distances
from sectormap.estimator.types import MapQuality, NodePose, RoomMap
from sectormap.tools.stream import schema as s
from sectormap.tools.stream.frames import room_corners, truth_as_named_by
from sectormap.tools.stream.view import draw_state, map_geometry

PUB = "0123456789abcdef0123456789abcdef"
H1_ROOM = 37.0  # node 1's true heading in the room's axes
TRUE_WALLS = (-2.0, 4.0, -1.5, 2.5)  # room axes, node 1 at the origin
BODY = {1: NodePose(1, 0.0, 0.0, None), 2: NodePose(2, 1.0, -2.0, 90.0)}


def _rotate(x: float, y: float, deg: float) -> tuple[float, float]:
    c, s_ = math.cos(math.radians(deg)), math.sin(math.radians(deg))
    return (c * x - s_ * y, s_ * x + c * y)


def _found_map(phi_deg: float) -> RoomMap:
    """The perfect map of the room with node 1's heading found at ``phi_deg`` (walls'
    frame, ≡ 37° modulo 90°): the true walls renamed by the quarter turn."""
    poses = body_to_wall_frame(BODY, phi_deg)
    truth_poses = (NodePose(1, 0.0, 0.0, H1_ROOM), NodePose(2, 0.0, 0.0, 0.0))
    placeholder = RoomMap(TRUE_WALLS, (0.0,) * 4, tuple(poses.values()), {}, "robust",
                          heading_sigma_deg={1: 2.0, 2: 2.0})
    walls, _ = truth_as_named_by(placeholder, TRUE_WALLS, truth_poses[0].heading_deg)
    return RoomMap(walls, (0.1, 0.1, 0.2, 0.2), tuple(poses[n] for n in (1, 2)),
                   {n: node_wall_distances(walls, poses[n]) for n in (1, 2)}, "robust",
                   quality=MapQuality.HEADING_UNCERTAIN, heading_sigma_deg={1: 2.0, 2: 2.0})


def _truth() -> tuple:
    x2, y2 = _rotate(BODY[2].x_m, BODY[2].y_m, H1_ROOM)
    return (TRUE_WALLS, (NodePose(1, 0.0, 0.0, H1_ROOM), NodePose(2, x2, y2, H1_ROOM + 90.0)))


def _same_rectangle(a, b, tol=1e-9) -> bool:
    return all(min(math.dist(p, q) for q in b) < tol for p in a)


def test_a_found_heading_draws_the_room_turned_in_node_1s_own_frame():
    room = _found_map(H1_ROOM - 90.0)
    assert room.room_axis_deg == pytest.approx(53.0)
    geo = map_geometry(room, _truth())
    assert geo.frame == "node1" and geo.room_axis_deg == pytest.approx(53.0)
    # node 1 at the origin facing +x; node 2 where it was given, relative to node 1
    assert geo.poses[1].x_m == pytest.approx(0.0) and geo.poses[1].y_m == pytest.approx(0.0)
    assert geo.poses[1].heading_deg == pytest.approx(0.0, abs=1e-9)
    assert (geo.poses[2].x_m, geo.poses[2].y_m) == pytest.approx((1.0, -2.0))
    assert geo.poses[2].heading_deg == pytest.approx(90.0)
    # the room's edges run along room_axis_deg (and 90° from it)
    (a, b, c, _d) = geo.room
    edge = math.degrees(math.atan2(b[1] - a[1], b[0] - a[0]))
    assert min((edge - 53.0) % 90.0, 90.0 - (edge - 53.0) % 90.0) == pytest.approx(0.0,
                                                                                    abs=1e-9)
    assert math.dist(a, b) * math.dist(b, c) == pytest.approx(6.0 * 4.0)
    # ... and the estimate coincides with the true room turned by node 1's true heading
    assert _same_rectangle(geo.room, geo.truth)
    assert geo.truth == room_corners(TRUE_WALLS, -H1_ROOM)
    assert [c for p in geo.truth_poses for c in (p.x_m, p.y_m)] == pytest.approx(
        [0.0, 0.0, 1.0, -2.0])
    # every σ band is a turned rectangle along its wall
    assert len(geo.bands) == 4
    for band in geo.bands:
        e = math.degrees(math.atan2(band[1][1] - band[0][1], band[1][0] - band[0][0]))
        assert min((e - 53.0) % 90.0, 90.0 - (e - 53.0) % 90.0) == pytest.approx(0.0,
                                                                                  abs=1e-9)


def test_the_drawn_room_does_not_depend_on_how_the_map_names_its_walls():
    # a heading found a quarter turn further names every wall differently: the same room
    drawn = [map_geometry(_found_map(phi), _truth()).room for phi in (-53.0, -143.0, 37.0)]
    for other in drawn[1:]:
        assert _same_rectangle(drawn[0], other)


def test_given_headings_draw_in_the_walls_frame_as_before():
    room = RoomMap((-2.0, 4.0, -1.5, 2.5), (0.1,) * 4,
                   (NodePose(1, 0.0, 0.0), NodePose(2, 1.0, 1.0, 90.0)), {}, "robust")
    geo = map_geometry(room, ((-2.0, 4.0, -1.5, 2.5), (NodePose(1, 0.0, 0.0),)))
    assert geo.frame == "walls" and geo.room_axis_deg is None
    assert geo.room == [(-2.0, -1.5), (4.0, -1.5), (4.0, 2.5), (-2.0, 2.5)]
    assert geo.truth == geo.room and geo.poses[2] == NodePose(2, 1.0, 1.0, 90.0)


def test_draw_state_of_a_turned_map_message_draws_that_geometry():
    import matplotlib
    matplotlib.use("Agg")
    from matplotlib.figure import Figure

    room = _found_map(H1_ROOM - 90.0)
    truth = s.truth_body(*_truth())
    msg = s.decode(s.encode(s.TOPIC_MAP, publisher=PUB, seq=3, t_mono_s=1.0, t_wall_s=2.0,
                            body=s.room_map_body(room, truth=truth)))
    out = draw_state(Figure(), {(s.TOPIC_MAP, ""): msg})
    assert out["map_seq"] == 3
    geo = out["geometry"]
    assert geo.frame == "node1" and _same_rectangle(geo.room, geo.truth, tol=1e-6)
    # the error against the truth is taken as the map names its walls: a perfect map
    assert out["errors"]["max_abs_wall_error_m"] == pytest.approx(0.0, abs=1e-6)
    assert out["errors"]["heading_error_deg"] == pytest.approx(0.0, abs=1e-6)
