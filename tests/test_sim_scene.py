"""Scenes, pair generation, paths files and their validation."""

from __future__ import annotations

import json
import math
import subprocess
import sys

import numpy as np
import pytest

from sectormap.firmware_iface.sim.channel import ChannelSimulator
from sectormap.firmware_iface.sim.errors import SceneError
from sectormap.firmware_iface.sim.paths import export_paths
from sectormap.firmware_iface.sim.scene import SCENARIO_NAMES, load_scene, scene_from_dict

BASE = {"schema": "sectormap.scene/1", "name": "t",
        "room": {"width_m": 4.0, "length_m": 5.0, "height_m": 2.5},
        "pairs": {"explicit": [[{"x_m": 1.0, "y_m": 1.0}, {"x_m": 2.0, "y_m": 3.0}]]}}


def with_changes(**changes) -> dict:
    doc = json.loads(json.dumps(BASE))
    for dotted, value in changes.items():
        target = doc
        keys = dotted.split("__")
        for key in keys[:-1]:
            target = target.setdefault(key, {})
        target[keys[-1]] = value
    return doc


# share of pairs with a node within 1 m of two walls: about the generator's 0.2 in the
# large rooms; the 3 x 3.4 m store room puts many more nodes near a corner by its size alone
CORNER_SHARE = {"storeroom": (0.2, 0.7)}
NEAR_WALL_SCENES = ("storeroom", "furnished-hall")  # near_wall_fraction = 0.3


@pytest.mark.parametrize("name", SCENARIO_NAMES)
def test_shipped_scenarios_offer_at_least_200_valid_pairs(name):
    scene = load_scene(name)
    assert scene.pair_count >= 200
    corner = near_wall = 0
    for i in range(scene.pair_count):
        a, b = scene.pair(i)
        for node in (a, b):
            assert min(scene.room.wall_distances(node.x_m, node.y_m)) >= 0.3 - 1e-9
            assert not any(box.contains_xy(node.x_m, node.y_m) and box.hi[2] > 0.3
                           for box in scene.furniture)
        if i > 0:  # the explicit pair 0 is hand-placed; the generator's pairs obey 1-4 m
            assert 1.0 - 1e-9 <= math.hypot(a.x_m - b.x_m, a.y_m - b.y_m) <= 4.0 + 1e-9
        dists = [sorted(scene.room.wall_distances(n.x_m, n.y_m)) for n in (a, b)]
        corner += any(d[1] <= 1.0 for d in dists)
        near_wall += any(d[0] <= 0.7 for d in dists)
    lo, hi = CORNER_SHARE.get(name, (0.15, 0.4))
    assert lo <= corner / scene.pair_count <= hi
    if name in NEAR_WALL_SCENES:
        assert near_wall / scene.pair_count >= 0.3


@pytest.mark.parametrize(("name", "pair150"), [
    ("paper-room", (3.7369412656379737, 4.44864244877228, 0.7615590989006304, 5.406350235121559)),
    ("office", (4.702468529650278, 1.0655653287497602, 3.2146498144372098, 3.520589856058015)),
    ("skewed-room", (2.3594741955991902, 4.001561990269187, 4.519629008929475,
                     0.9521823290880411)),
    ("concrete-room", (2.4192395671960867, 3.183464686764534, 2.2329214352249633,
                       1.201571715947043)),
])
def test_the_original_scenarios_keep_their_generated_pairs(name, pair150):
    # placements drawn before near_wall_fraction existed: the setting draws nothing at 0
    a, b = load_scene(name).pair(150)
    assert (a.x_m, a.y_m, b.x_m, b.y_m) == pytest.approx(pair150, abs=1e-12)


def _near_wall_pairs(fraction: float) -> int:
    doc = with_changes(pairs={"generator": {"count": 200, "seed": 3, "corner_fraction": 0.0,
                                            "near_wall_fraction": fraction}})
    doc["room"].update(width_m=8.0, length_m=10.0)
    scene = scene_from_dict(doc, "test-scene")
    return sum(any(min(scene.room.wall_distances(n.x_m, n.y_m)) <= 0.7 for n in scene.pair(i))
               for i in range(1, scene.pair_count))


def test_near_wall_fraction_puts_that_share_of_pairs_next_to_one_wall():
    by_chance, with_half = _near_wall_pairs(0.0), _near_wall_pairs(0.5)
    # in an 8 x 10 m room a pair has a node 0.3-0.7 m from a wall by chance about a
    # quarter of the time (the 0.4 m strip along the walls is ~19 % of the free floor, per
    # node); half the pairs placed there give 100 + ~25 of 199
    assert 0.15 <= by_chance / 199 <= 0.35
    assert with_half >= 100
    assert with_half <= 100 + 0.35 * 99 + 15  # the other 99 at most at the chance share, +3 sd


@pytest.mark.parametrize(("name", "node", "sector", "face"), [
    ("storeroom", 1, 2, "shelving.y-"), ("furnished-hall", 1, 2, "cabinet-1.y-")])
def test_trap_scenes_put_an_end_face_in_line_with_the_corner_node(name, node, sector, face):
    scene = load_scene(name)
    sim = ChannelSimulator(scene, pair=0, node=node, noise=False)
    strongest = sim.paths[int(np.argmax(np.abs(sim.path_gains[sector])))]
    assert strongest.label == face


@pytest.mark.parametrize("name", ["storeroom", "furnished-hall"])
def test_trap_scenes_stand_their_wall_furniture_2_to_5_cm_off_the_wall(name):
    scene = load_scene(name)
    w, length = scene.room.width_m, scene.room.length_m
    metal_flush = 0
    for box in scene.furniture:
        gaps = (box.lo[0], w - box.hi[0], box.lo[1], length - box.hi[1])
        near = [g for g in gaps if g < 0.3]
        assert all(0.02 - 1e-9 <= g <= 0.05 + 1e-9 for g in near), (box.name, gaps)
        metal_flush += bool(near) and box.material.name == "metal"
    assert metal_flush >= 2


def test_pair_generation_is_seeded_and_repeatable():
    assert load_scene("paper-room").pair(150) == load_scene("paper-room").pair(150)


def test_paper_pair_has_one_node_near_the_upper_left_corner_and_one_near_the_centre():
    scene = load_scene("paper-room")
    upper, centre = scene.pair(0)
    left, _, _, top = scene.room.wall_distances(upper.x_m, upper.y_m)
    assert left < 1.2 and top < 1.2
    assert abs(centre.x_m - scene.room.width_m / 2) < 0.5
    assert abs(centre.y_m - scene.room.length_m / 2) < 0.5


@pytest.mark.parametrize(("changes", "key"), [
    ({"room__materials": {"left": "unobtainium"}}, "room.materials.left"),
    ({"room__width_m": -3.0}, "room.width_m"),
    ({"room__height_m": 0}, "room.height_m"),
    ({"room__length_m": "long"}, "room.length_m"),
    ({"pairs": {"explicit": [[{"x_m": 9.0, "y_m": 1.0}, {"x_m": 2.0, "y_m": 3.0}]]}},
     "pairs.explicit[0][0]"),
    ({"furniture": [{"name": "box", "material": "metal", "x_m": 0.5, "y_m": 0.5, "z_m": 0.0,
                     "size_x_m": 1.0, "size_y_m": 1.0, "size_z_m": 2.0}]},
     "pairs.explicit[0][0]"),
    ({"furniture": [{"name": "big", "material": "wood", "x_m": 3.5, "y_m": 0.5, "z_m": 0.0,
                     "size_x_m": 1.0, "size_y_m": 1.0, "size_z_m": 1.0}]}, "furniture[0]"),
    ({"room__wall_rotation_deg": {"left": 30.0}}, "room.wall_rotation_deg.left"),
    ({"room__doors": [{"wall": "north", "offset_m": 0, "width_m": 1, "height_m": 2,
                       "material": "wood"}]}, "room.doors[0].wall"),
    ({"schema": "sectormap.scene/9"}, "schema"),
    ({"room__wall_rotation_deg": 5}, "room.wall_rotation_deg"),
    ({"room__doors": ["x"]}, "room.doors[0]"),
    ({"antenna": 3}, "antenna"),
    ({"pairs": [1]}, "pairs"),
    ({"pairs": {"explicit": [[{"x_m": 1.0, "y_m": 1.0}, {"x_m": 2.0, "y_m": 3.0}]],
               "generator": {"count": 5, "corner_fraction": 2}}}, "pairs.generator.corner_fraction"),
    ({"pairs": {"explicit": [[{"x_m": 1.0, "y_m": 1.0}, {"x_m": 2.0, "y_m": 3.0}]],
               "generator": {"count": 5, "min_separation_m": "far"}}},
     "pairs.generator.min_separation_m"),
    ({"pairs": {"explicit": [[{"x_m": 1.0, "y_m": 1.0}, {"x_m": 2.0, "y_m": 3.0}]],
               "generator": {"count": 5, "min_separation_m": 3.0, "max_separation_m": 2.0}}},
     "pairs.generator.max_separation_m"),
    ({"pairs": {"explicit": [[{"x_m": 1.0, "y_m": 1.0}, {"x_m": 2.0, "y_m": 3.0}]],
               "generator": {"count": -2}}}, "pairs.generator.count"),
    ({"pairs": {"explicit": [[{"x_m": 1.0, "y_m": 1.0}, {"x_m": 2.0, "y_m": 3.0}]],
               "generator": {"count": 5, "corner_fraction": 0.6, "near_wall_fraction": 0.6}}},
     "pairs.generator.near_wall_fraction"),
    ({"pairs": {"explicit": [[{"x_m": 1.0, "y_m": 1.0}, {"x_m": 2.0, "y_m": 3.0}]],
               "generator": {"count": 5, "near_wall_fraction": 0.3, "min_wall_m": 0.8}}},
     "pairs.generator.min_wall_m"),
])
def test_invalid_scene_names_the_field_and_value(changes, key):
    with pytest.raises(SceneError) as info:
        scene_from_dict(with_changes(**changes), "test-scene")
    assert info.value.key == key
    assert key.split(".")[-1].split("[")[0] in str(info.value)


def test_paths_traced_at_another_carrier_are_refused(tmp_path):
    out = tmp_path / "paths.json"
    export_paths(load_scene("concrete-room"), [0], 28e9, out, max_order=1)
    with pytest.raises(SceneError, match="carrier_hz = 2.8e"):
        ChannelSimulator(load_scene(out), pair=0, node=1)


def test_unknown_scenario_and_malformed_file_are_clear_errors(tmp_path):
    with pytest.raises(SceneError, match="no scenario named 'paper-rom'"):
        load_scene("paper-rom")
    bad = tmp_path / "bad.toml"
    bad.write_text("[room\nwidth_m = 3")
    with pytest.raises(SceneError, match="not valid TOML"):
        load_scene(bad)


@pytest.mark.parametrize("scenario", ["concrete-room", "paper-room"])
def test_exported_paths_drive_the_simulator_to_the_same_channel(tmp_path, scenario):
    scene = load_scene(scenario)
    out = tmp_path / "paths.json"
    export_paths(scene, [0, 5], 3.5e9, out)
    external = load_scene(out)
    assert external.external_paths is not None and external.pair_count == 2
    for ext_pair, pair in ((0, 0), (1, 5)):
        for node in (1, 2):
            a = ChannelSimulator(scene, pair=pair, node=node, noise=False)
            b = ChannelSimulator(external, pair=ext_pair, node=node, noise=False)
            assert np.max(np.abs(a.ideal_cir(3, 200) - b.ideal_cir(3, 200))) < 1e-12
            # the paths file's ground truth is the nominal rectangle: exact for a square
            # room; paper-room's right wall is 0.6 deg off square, which moves it by at most
            # length/2 * tan(0.6 deg) = 3.8 cm at the node
            tolerance = 1e-9 if not scene.room.wall_rotation_deg else (
                scene.room.length_m / 2 * math.tan(math.radians(0.6)) + 1e-9)
            assert a.truth.wall_distances_m == pytest.approx(b.truth.wall_distances_m,
                                                             abs=tolerance)


@pytest.mark.parametrize(("mutate", "key"), [
    (lambda d: d.update(schema="sectormap.paths/0"), "schema"),
    (lambda d: d["pairs"][0]["nodes"][0]["paths"][0].update(delay_s=-1e-9),
     "pairs[0].nodes[0].paths[0].delay_s"),
    (lambda d: d["pairs"][0]["nodes"][0]["paths"][0].update(gain_re="x"),
     "pairs[0].nodes[0].paths[0].gain_re"),
    (lambda d: d["pairs"][0]["nodes"][1]["paths"][0].update(elevation_deg=120.0),
     "pairs[0].nodes[1].paths[0].elevation_deg"),
    (lambda d: d["pairs"][0]["nodes"].pop(), "pairs[0].nodes"),
    (lambda d: d["pairs"][0]["nodes"][0].update(x_m=99.0), "pairs[0].nodes[0]"),
])
def test_malformed_paths_file_names_the_field(tmp_path, mutate, key):
    out = tmp_path / "paths.json"
    export_paths(load_scene("concrete-room"), [0], 3.5e9, out, max_order=1)
    doc = json.loads(out.read_text())
    mutate(doc)
    out.write_text(json.dumps(doc))
    with pytest.raises(SceneError) as info:
        load_scene(out)
    assert info.value.key == key


def test_sim_command_reports_truth_as_json_and_draws_figure_2(tmp_path):
    png = tmp_path / "fig2.png"
    res = subprocess.run([sys.executable, "-m", "sectormap.tools.cli", "sim", "--scenario",
                          "paper-room", "--pair", "0", "--plot", str(png), "--json"],
                         capture_output=True, text=True, timeout=120, check=True)
    doc = json.loads(res.stdout)
    scene = load_scene("paper-room")
    node = scene.pair(0)[0]
    assert doc["wall_distances_m"] == pytest.approx(
        list(scene.room.wall_distances(node.x_m, node.y_m)))
    assert any(p["kind"] == "corner" for p in doc["paths"])
    data = png.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n"
    import matplotlib.image as mpimg
    img = mpimg.imread(png)
    assert img.shape[0] > 500 and img.shape[1] > 700
    assert img[..., :3].std() > 0.05  # drawn, not blank


def test_sim_command_reports_an_unwritable_plot_path_without_a_traceback(tmp_path):
    target = tmp_path / "missing-dir" / "fig.png"
    res = subprocess.run([sys.executable, "-m", "sectormap.tools.cli", "sim", "--plot",
                          str(target)], capture_output=True, text=True, timeout=120)
    assert res.returncode == 1
    assert str(target) in res.stderr and "Traceback" not in res.stderr


def test_sim_command_rejects_a_bad_scenario_with_a_clear_message():
    res = subprocess.run([sys.executable, "-m", "sectormap.tools.cli", "sim", "--scenario",
                          "nowhere"], capture_output=True, text=True, timeout=60)
    assert res.returncode == 1
    assert "no scenario named 'nowhere'" in res.stderr
    assert "Traceback" not in res.stderr
