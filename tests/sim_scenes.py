"""Small scenes built in code for closed-form checks of the channel simulator."""

from __future__ import annotations

from sectormap.firmware_iface.sim.scene import scene_from_dict


def lone_wall_scene(distance_m: float = 2.0, material: str = "metal", *, height_m: float = 30.0,
                    size_m: float = 40.0) -> object:
    """A huge, tall room whose left wall is ``distance_m`` from the only node: every other
    surface is more than 14 m away, so the left-wall echo stands alone near the start of
    the CIR."""
    return scene_from_dict({
        "schema": "sectormap.scene/1", "name": "lone-wall",
        "room": {"width_m": size_m, "length_m": size_m, "height_m": height_m,
                 "materials": {"left": material, "right": "concrete", "bottom": "concrete",
                               "top": "concrete", "floor": "concrete", "ceiling": "concrete"}},
        "pairs": {"explicit": [[{"x_m": distance_m, "y_m": size_m / 2, "z_m": height_m / 2},
                                {"x_m": distance_m + 3.0, "y_m": size_m / 2, "z_m": height_m / 2}]]},
    }, "lone-wall")


def box_room_scene(width_m: float, length_m: float, height_m: float, node_xy: tuple[float, float],
                   **room_extra: object) -> object:
    """A bare concrete room with one explicit pair whose node 1 stands at ``node_xy``."""
    room = {"width_m": width_m, "length_m": length_m, "height_m": height_m}
    room.update(room_extra)
    return scene_from_dict({
        "schema": "sectormap.scene/1", "name": "box",
        "room": room,
        "pairs": {"explicit": [[{"x_m": node_xy[0], "y_m": node_xy[1]},
                                {"x_m": width_m / 2, "y_m": length_m / 2}]]},
    }, "box")
