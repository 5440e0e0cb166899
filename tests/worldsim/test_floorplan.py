"""Floor plans: strict loading, the built-in worlds, start sampling, the truth raster."""

import json

import numpy as np
import pytest
from scipy import ndimage

from worldsim.floorplan import (
    FloorPlanError,
    builtin_names,
    distance_to_walls,
    load_world,
    plan_from_json,
    robot_reachable_mask,
    standing_problem,
    starts_for,
    truth_raster,
)

BOX = [[0, 0, 10, 0], [10, 0, 10, 8], [10, 8, 0, 8], [0, 8, 0, 0]]


def _plan_text(**overrides):
    data = {"name": "area9", "walls": BOX + [[5, 0, 5, 5]], "starts": [[2, 2, 0], [8, 6, 1.0]]}
    data.update(overrides)
    return json.dumps(data)


@pytest.mark.parametrize(
    "text, message",
    [
        ("{nope", "area9.json: not valid JSON"),
        ("[1, 2]", "area9.json: expected a JSON object"),
        (_plan_text(colour="red"), "area9.json: unknown field 'colour'"),
        (json.dumps({"name": "x", "walls": BOX}), "area9.json: missing field 'starts'"),
        (_plan_text(name=""), "area9.json: name: expected a string"),
        (_plan_text(walls=[]), "area9.json: walls: expected a non-empty list"),
        (_plan_text(walls=BOX + [[1, 2, 3]]), "area9.json: walls[4]: expected 4 numbers"),
        (_plan_text(walls=BOX + [[1, 2, 3, "4"]]), "area9.json: walls[4]: expected 4 numbers, got str"),
        (_plan_text(walls=BOX + [[1, 2, 3, True]]), "area9.json: walls[4]: expected 4 numbers, got bool"),
        (
            _plan_text(walls=BOX + [[1, 2, 3, float("nan")]]),
            "area9.json: walls[4]: nan is not a finite number",
        ),
        (_plan_text(walls=BOX + [[1, 1e999, 3, 4]]), "area9.json: walls[4]: inf is not a finite number"),
        (_plan_text(walls=BOX + [[3, 3, 3, 3]]), "area9.json: walls[4]: zero-length wall"),
        (_plan_text(starts=[]), "area9.json: starts: expected a non-empty list"),
        (_plan_text(starts=[[2, 2]]), "area9.json: starts[0]: expected 3 numbers"),
        (_plan_text(starts=[[2, 2, 0], [12, 4, 0]]), "area9.json: starts[1]: (12, 4) is outside the bounds"),
        (_plan_text(starts=[[2, 2, 0], [5.2, 2, 0]]), "area9.json: starts[1]: 0.20 m from a wall"),
        (
            _plan_text(starts=[[2, 2, 0], [2.5, 2.5, 0]]),
            "area9.json: starts[1]: closer than 1.0 m to starts[0]",
        ),
        (_plan_text(description=3), "area9.json: description: expected a string"),
    ],
)
def test_bad_plans_give_one_line_errors_naming_file_and_field(text, message):
    with pytest.raises(FloorPlanError) as err:
        plan_from_json(text, "area9.json")
    assert str(err.value).startswith(message)
    assert "\n" not in str(err.value)


def test_a_good_plan_loads_from_a_file(tmp_path):
    path = tmp_path / "mine.json"
    path.write_text(_plan_text(description="a box with one wall"))
    plan = load_world(path)
    assert plan.name == "area9" and plan.walls.shape == (5, 4) and plan.bounds == (0, 0, 10, 8)
    assert plan.starts == ((2.0, 2.0, 0.0), (8.0, 6.0, 1.0))
    with pytest.raises(ValueError):
        plan.walls[0, 0] = 1.0  # frozen


def test_unknown_names_and_missing_files_are_clear():
    with pytest.raises(FloorPlanError, match=r"unknown world 'area7'.*area1, area2"):
        load_world("area7")
    with pytest.raises(FloorPlanError, match=r"/nowhere/x.json: cannot read"):
        load_world("/nowhere/x.json")


BUILTIN_STARTS = {"area1": 2, "area2": 2, "office": 64}


@pytest.fixture(scope="module", params=sorted(BUILTIN_STARTS))
def builtin(request):
    return load_world(request.param)


def test_builtins_have_their_dimensions():
    assert set(builtin_names()) == set(BUILTIN_STARTS)
    assert load_world("area1").bounds == (0.0, 0.0, 24.0, 18.0)  # the thesis's
    assert load_world("area2").bounds == (0.0, 0.0, 36.0, 27.0)
    assert load_world("office").bounds == (0.0, 0.0, 100.0, 60.0)


def test_builtin_starts_are_reachable_distinct_and_in_open_space(builtin):
    raster = truth_raster(builtin, 0.05)
    xy = np.array([s[:2] for s in builtin.starts])
    rows, cols = raster.geometry.cell_of(xy)
    assert raster.reachable_free[rows, cols].all()
    assert all(standing_problem(builtin, s) is None for s in builtin.starts)  # a robot's centre reaches it
    assert len(builtin.starts) == BUILTIN_STARTS[builtin.name]
    assert len({(x, y) for x, y in xy.tolist()}) == len(xy)
    assert distance_to_walls(xy, builtin.walls).min() >= 1.0


def test_the_office_fleet_spreads_round_robin_over_its_four_entry_points():
    office = load_world("office")
    first = np.array([s[:2] for s in starts_for(office, 4, np.random.default_rng(1))])
    apart = np.hypot(*(first[:, None] - first[None]).transpose(2, 0, 1))
    assert apart[np.triu_indices(4, 1)].min() > 20.0  # robots r1..r4 each at another entry point
    groups = np.array([s[:2] for s in office.starts]).reshape(16, 4, 2)  # rK at entry point (K - 1) mod 4
    assert (np.hypot(*(groups - groups.mean(axis=0)).transpose(2, 0, 1)) < 4.5).all()


def test_builtin_free_space_is_one_region_joined_by_passages_of_at_least_1_1_m(builtin):
    raster = truth_raster(builtin, 0.1)
    rows, cols = np.nonzero(raster.reachable_free)
    clearance = np.zeros(raster.reachable_free.shape)
    clearance[rows, cols] = distance_to_walls(raster.geometry.center_of(rows, cols), builtin.walls)
    # Cells where a 1.1 m wide disc fits form one 4-connected region ...
    labels, n = ndimage.label(raster.reachable_free & (clearance >= 0.549))
    assert n == 1
    # ... from which every free cell is within a metre: nothing is hidden behind narrow gaps.
    far = ndimage.distance_transform_edt(labels == 0) * 0.1
    assert far[raster.reachable_free].max() <= 1.0
    # And the free area is the building's (no leak to the outside).
    area = raster.reachable_free.sum() * 0.01
    w, h = builtin.bounds[2], builtin.bounds[3]
    assert 0.85 * w * h * (0.62 if builtin.name == "area2" else 1.0) < area < w * h


def test_truth_raster_marks_walls_and_keeps_the_outside_unreachable(builtin):
    raster = truth_raster(builtin, 0.05)
    along = np.linspace(0.0, 1.0, 11)[:, None, None]
    points = (builtin.walls[:, :2] * (1 - along) + builtin.walls[:, 2:] * along).reshape(-1, 2)
    rows, cols = raster.geometry.cell_of(points)
    assert ndimage.binary_dilation(raster.occupied, np.ones((3, 3)))[
        rows, cols
    ].all()  # within a cell of every wall
    assert raster.occupied.mean() < 0.05  # and thin
    outside = raster.geometry.cell_of(np.array([builtin.bounds[0] - 0.05, builtin.bounds[1] - 0.05]))
    assert not raster.reachable_free[outside]
    assert not (raster.occupied & raster.reachable_free).any()
    g = raster.geometry
    assert g.origin_x < builtin.bounds[0] and g.origin_x + g.cols * g.resolution > builtin.bounds[2]


def test_starts_for_puts_plan_starts_first_then_spread_out_reachable_ones(builtin):
    k = len(builtin.starts)
    n = k + 14
    starts = starts_for(builtin, n, np.random.default_rng(5))
    assert starts[:k] == list(builtin.starts)
    xy = np.array([s[:2] for s in starts])
    gaps = np.hypot(*(xy[:, None] - xy[None]).transpose(2, 0, 1)) + np.eye(n) * 99
    assert gaps.min() >= 1.0
    assert distance_to_walls(xy, builtin.walls)[k:].min() >= 0.5
    raster, _, reachable = robot_reachable_mask(builtin)
    assert reachable[raster.geometry.cell_of(xy)].all()
    assert starts == starts_for(builtin, n, np.random.default_rng(5))
    assert starts != starts_for(builtin, n, np.random.default_rng(6))
    assert starts_for(builtin, 1, np.random.default_rng(5)) == [builtin.starts[0]]


def test_starts_for_says_when_the_world_is_full():
    tiny = plan_from_json(
        json.dumps(
            {
                "name": "tiny",
                "walls": [[0, 0, 2, 0], [2, 0, 2, 2], [2, 2, 0, 2], [0, 2, 0, 0]],
                "starts": [[1, 1, 0]],
            }
        ),
        "t",
    )
    with pytest.raises(FloorPlanError, match="room for only 1 robot starts, 3 requested"):
        starts_for(tiny, 3, np.random.default_rng(0))
