"""ROS map_server maps as worlds: the strict YAML parser, rectangle merging, loading."""

import math

import numpy as np
import pytest
from PIL import Image

from worldsim.floorplan import FloorPlanError, distance_to_walls, load_world, truth_raster
from worldsim.rosmap import classify_pixels, occupied_rectangles, parse_map_yaml, rectangle_walls

GOOD = """# a map
image: room.pgm
resolution: 0.05   # m per pixel
origin: [-1.0, 2.0, 0.0]
negate: 0
occupied_thresh: 0.65
free_thresh: 0.196
"""


def test_parse_reads_the_flat_keys_with_defaults():
    meta = parse_map_yaml(GOOD, "room.yaml")
    assert meta == {
        "image": "room.pgm",
        "resolution": 0.05,
        "origin": (-1.0, 2.0, 0.0),
        "negate": False,
        "occupied_thresh": 0.65,
        "free_thresh": 0.196,
        "mode": "trinary",
    }
    assert parse_map_yaml(GOOD.replace("room.pgm", "'my #1.png'"), "r")["image"] == "my #1.png"


@pytest.mark.parametrize(
    "change, message",
    [
        (("negate: 0", "colour: red"), "room.yaml: line 5: unknown key 'colour'"),
        (("negate: 0", "resolution: 0.1"), "room.yaml: line 5: duplicate key 'resolution'"),
        (("image: room.pgm\n", ""), "room.yaml: missing key 'image'"),
        (("[-1.0, 2.0, 0.0]", "[-1.0, 2.0]"), "room.yaml: line 4: origin: expected [x, y, yaw], got 2"),
        (("[-1.0, 2.0, 0.0]", "-1.0, 2.0, 0.0"), "room.yaml: line 4: origin: expected [x, y, yaw]"),
        (("[-1.0, 2.0, 0.0]", "[-1.0, nan, 0.0]"), "room.yaml: line 4: origin: nan is not a finite"),
        (("0.05", "fine"), "room.yaml: line 3: resolution: expected a number, got 'fine'"),
        (("0.05", "-0.05"), "room.yaml: line 3: resolution: must be > 0"),
        (("free_thresh: 0.196", "free_thresh: 0.7"), "room.yaml: line 7: free_thresh: must be below"),
        (("negate: 0", "negate: 2"), "room.yaml: line 5: negate: expected 0 or 1"),
        (("negate: 0", "mode: fancy"), "room.yaml: line 5: mode: expected trinary, scale or raw"),
        (("negate: 0", "- item"), "room.yaml: line 5: expected 'key: value'"),
    ],
)
def test_parse_errors_are_one_line_and_name_the_field(change, message):
    with pytest.raises(FloorPlanError) as err:
        parse_map_yaml(GOOD.replace(*change), "room.yaml")
    assert str(err.value).startswith(message) and "\n" not in str(err.value)


def test_classify_follows_map_server_thresholds_and_negate():
    v = np.array([0.0, 60.0, 128.0, 230.0, 254.0])
    meta = {"mode": "trinary", "negate": False, "occupied_thresh": 0.65, "free_thresh": 0.196}
    occ, free = classify_pixels(v, meta)
    assert occ.tolist() == [True, True, False, False, False]
    assert free.tolist() == [False, False, False, True, True]
    occ, free = classify_pixels(v, {**meta, "negate": True})
    assert occ.tolist() == [False, False, False, True, True]
    occ, free = classify_pixels(np.array([0.0, 100.0, 255.0]), {**meta, "mode": "raw"})
    assert occ.tolist() == [False, True, False] and free.tolist() == [True, False, False]


def test_rectangles_cover_exactly_the_occupied_cells_without_overlap():
    rng = np.random.default_rng(2)
    occ = rng.random((60, 70)) < 0.3
    occ[10:30, 5:40] = True  # a big block merges into few rectangles
    rects = occupied_rectangles(occ)
    cover = np.zeros(occ.shape, int)
    for r0, c0, r1, c1 in rects:
        cover[r0:r1, c0:c1] += 1
    assert (cover == occ).all()
    assert len(rects) < occ.sum() / 2
    assert occupied_rectangles(np.zeros((5, 5), bool)).shape == (0, 4)


def test_rectangle_walls_apply_resolution_and_origin_rotation():
    walls = rectangle_walls(np.array([[0, 0, 2, 4]]), 0.5, (1.0, 1.0, math.pi / 2))
    # the 2 x 1 m rectangle (x 0..2, y 0..1) turned by 90 deg about the origin, then shifted
    corners = np.round(walls[:, :2], 9)
    assert sorted(map(tuple, corners)) == [(0.0, 1.0), (0.0, 3.0), (1.0, 1.0), (1.0, 3.0)]


def _write_map(tmp_path, pixels, yaml=GOOD):
    Image.fromarray(pixels).save(tmp_path / "room.pgm")
    (tmp_path / "room.yaml").write_text(yaml)
    return tmp_path / "room.yaml"


def test_a_map_loads_as_a_world_with_merged_walls_and_free_starts(tmp_path):
    px = np.full((80, 120), 254, np.uint8)  # 6 x 4 m at 5 cm
    px[:3, :] = px[-3:, :] = px[:, :3] = px[:, -3:] = 0  # outer walls, 15 cm thick
    px[30:80, 60:63] = 0  # a partition from the bottom edge (image rows go down)
    px[:, 100:] = 205  # an unknown strip on the right
    plan = load_world(_write_map(tmp_path, px))
    assert plan.name == "room" and len(plan.walls) <= 4 * 6
    assert plan.bounds == pytest.approx((-1.0, 2.0, 5.0, 6.0))
    # The partition runs from world y = 2 (image bottom) up to 2 + 50 * 0.05.
    assert distance_to_walls(np.array([[2.0 + 0.075, 3.0]]), plan.walls)[0] < 0.1
    assert distance_to_walls(np.array([[2.0 + 0.075, 5.0]]), plan.walls)[0] > 0.3
    xy = np.array([s[:2] for s in plan.starts])
    assert len(plan.starts) == 2 and distance_to_walls(xy, plan.walls).min() >= 0.5
    assert (xy[:, 0] < -1.0 + 100 * 0.05).all()  # in known free space
    raster = truth_raster(plan, 0.05)
    cells = raster.geometry.cell_of(xy)
    assert raster.reachable_free[cells].all()
    assert plan.starts == load_world(tmp_path / "room.yaml").starts  # same map, same starts


def test_map_errors_name_the_file(tmp_path):
    with pytest.raises(FloorPlanError, match="room.yaml: image: cannot read room.pgm"):
        (tmp_path / "room.yaml").write_text(GOOD)
        load_world(tmp_path / "room.yaml")
    solid = np.zeros((40, 40), np.uint8)
    with pytest.raises(FloorPlanError, match="room.yaml: no free space"):
        load_world(_write_map(tmp_path, solid))
