"""Planning on the coarse inflated grid: blocks, inflation, unknown space, costs, paths."""

import heapq
import math
from dataclasses import replace

import numpy as np
import pytest

from agent.core.explore.planner import (
    PlannerParams,
    block_classes,
    block_layout,
    build_planning_grid,
    cost_field,
    cost_fields,
    opened_at,
    path_cells,
    plan_path,
    with_robots,
)
from protocol.grid import GridGeometry

RES = 0.05
FREE, OCC = -2.0, 2.0
PARAMS = PlannerParams()


def room(width_m: float, height_m: float, fill: float = FREE):
    """A walled room (one-cell walls on the border) with origin (0, 0)."""
    geometry = GridGeometry(RES, 0.0, 0.0, round(height_m / RES), round(width_m / RES))
    logodds = np.full(geometry.shape, fill, np.float32)
    logodds[[0, -1], :] = OCC
    logodds[:, [0, -1]] = OCC
    return geometry, logodds


def paint(logodds, x0, y0, x1, y1, value):
    """Set the cells whose centres lie in [x0, x1] x [y0, y1] (m)."""
    cols = np.arange(logodds.shape[1])
    rows = np.arange(logodds.shape[0])
    cx, cy = (cols + 0.5) * RES, (rows + 0.5) * RES
    logodds[np.ix_((cy >= y0) & (cy <= y1), (cx >= x0) & (cx <= x1))] = value


def occupied_centres(geometry, logodds):
    rows, cols = np.nonzero(logodds > 0.2)
    return geometry.center_of(rows, cols)


def clearance_of(points, obstacles):
    points = np.asarray(points, float).reshape(-1, 2)
    return np.hypot(
        points[:, None, 0] - obstacles[None, :, 0], points[:, None, 1] - obstacles[None, :, 1]
    ).min(axis=1)


def densify(path, step=0.02):
    out = [path[0]]
    for a, b in zip(path[:-1], path[1:], strict=True):
        n = max(1, int(math.ceil(np.hypot(*(b - a)) / step)))
        out.extend(a + (b - a) * (np.arange(1, n + 1)[:, None] / n))
    return np.vstack(out)


def plan(geometry, logodds, start, goal, params=PARAMS, obstacle_xy=None, robot_xy=()):
    """Waypoints from start to the block of goal, or None when unreachable; ``robot_xy``:
    scan hits on other robots."""
    grid = with_robots(build_planning_grid(logodds, geometry, start, params, obstacle_xy), robot_xy, params)
    field = cost_field(grid)
    goal_cell = tuple(int(v) for v in grid.geometry.cell_of(np.asarray(goal, float)))
    if not np.isfinite(field.cost[goal_cell]):
        return None
    return plan_path(grid, field, goal_cell, start, params)


def crossing_y(path, x):
    """y where the path first crosses the vertical line at x."""
    for a, b in zip(path[:-1], path[1:], strict=True):
        if (a[0] - x) * (b[0] - x) <= 0 and a[0] != b[0]:
            return a[1] + (x - a[0]) / (b[0] - a[0]) * (b[1] - a[1])
    raise AssertionError("path does not cross x")


def test_block_classes_pool_occupied_first_then_free():
    logodds = np.zeros((4, 7), np.float32)
    logodds[0, 0] = FREE  # block (0, 0): one free cell -> free
    logodds[1, 4], logodds[2, 5] = FREE, OCC  # block (0, 1): free and occupied -> occupied
    logodds[3, 6] = FREE  # block (1, 2) is mostly beyond the array -> free
    free, occupied, unknown = block_classes(logodds, 3)
    assert free.shape == (2, 3)
    assert free.tolist() == [[True, False, False], [False, False, True]]
    assert occupied.tolist() == [[False, True, False], [False, False, False]]
    assert unknown.tolist() == [[False, False, True], [True, True, False]]
    # With a lead of (1, 1), block (R, C) covers rows [3R - 1, 3R + 2), cols [3C - 1, 3C + 2).
    free, occupied, _ = block_classes(logodds, 3, lead=(1, 1))
    assert free.shape == (2, 3)
    assert free.tolist() == [[True, True, False], [False, False, False]]
    assert occupied.tolist() == [[False, False, False], [False, False, True]]


def test_blocks_stay_on_a_fixed_lattice_when_the_map_grows():
    geometry = GridGeometry(RES, 1.0, -0.5, 40, 50)
    grown = GridGeometry(RES, 1.0 - 7 * RES, -0.5 - 4 * RES, 60, 70)
    a, b = block_layout(geometry, PARAMS).geometry, block_layout(grown, PARAMS).geometry
    assert a.resolution == pytest.approx(0.15)
    for origin in ((a.origin_x, b.origin_x), (a.origin_y, b.origin_y)):
        steps = (origin[0] - origin[1]) / a.resolution
        assert steps == pytest.approx(round(steps), abs=1e-9)


def test_path_goes_around_an_obstacle_and_keeps_the_inflation_clearance():
    geometry, logodds = room(6.0, 5.0)
    paint(logodds, 2.8, 0.0, 3.2, 3.0, OCC)  # a wall from the bottom, 1.95 m gap above it
    start, goal = (1.0, 1.0), (5.0, 1.0)
    path = plan(geometry, logodds, start, goal)
    assert path is not None
    assert np.allclose(path[0], start) and np.hypot(*(path[-1] - goal)) < 0.15
    assert crossing_y(path, 3.0) > 3.0
    obstacles = occupied_centres(geometry, logodds)
    assert clearance_of(path[1:], obstacles).min() >= PARAMS.inflation_radius_m
    # Shortcut segments (longer than a block step) keep inflation + margin at every point;
    # a step between neighbouring blocks stays within half a block diagonal of their centres.
    step = PARAMS.plan_resolution_m * math.sqrt(2.0) + 1e-9
    for a, b in zip(path[1:-1], path[2:], strict=True):
        least = clearance_of(densify(np.array([a, b])), obstacles).min()
        if np.hypot(*(b - a)) > step:
            assert least >= PARAMS.inflation_radius_m + PARAMS.shortcut_margin_m
        else:
            assert least >= PARAMS.inflation_radius_m - step / 2
    assert len(path) <= 6  # shortcutting leaves a few waypoints


@pytest.mark.parametrize("offset", [0.0, 0.05, 0.1])
def test_never_through_a_gap_narrower_than_twice_the_inflation(offset):
    """Openings up to 2 x 0.35 m wide are closed; from 0.85 m (0.7 m plus the conservative
    block quantization) open, wherever they lie against the planning blocks."""
    geometry, logodds = room(6.0, 4.0)
    start, goal = (1.0, 2.0), (5.0, 2.0)
    y0 = 1.7 + offset
    for gap, passable in ((0.5, False), (0.7, False), (0.85, True), (1.2, True)):
        world = logodds.copy()
        paint(world, 2.9, 0.0, 3.1, 4.0, OCC)
        paint(world, 2.9, y0, 3.1, y0 + gap, FREE)
        opening = np.count_nonzero(world[:, int(3.0 / RES)] < 0) * RES
        assert opening == pytest.approx(gap, abs=RES)
        path = plan(geometry, world, start, goal)
        assert (path is not None) == passable, gap
        if passable:
            assert y0 < crossing_y(path, 3.0) < y0 + gap


def test_unknown_space_is_not_traversed():
    geometry, logodds = room(6.0, 3.0)
    paint(logodds, 2.5, 0.0, 3.5, 3.0, 0.0)  # an unknown band across the room
    assert plan(geometry, logodds, (1.0, 1.5), (5.0, 1.5)) is None
    paint(logodds, 2.5, 0.05, 3.5, 2.95, FREE)
    assert plan(geometry, logodds, (1.0, 1.5), (5.0, 1.5)) is not None


def test_a_robot_in_unknown_space_can_move_nearby_only():
    geometry = GridGeometry(RES, 0.0, 0.0, 80, 80)
    logodds = np.zeros(geometry.shape, np.float32)
    grid = build_planning_grid(logodds, geometry, (2.0, 2.0), PARAMS)
    field = cost_field(grid)
    centres = grid.geometry.center_of(*np.nonzero(np.isfinite(field.cost)))
    reach = np.hypot(centres[:, 0] - 2.0, centres[:, 1] - 2.0)
    assert len(centres) > 9 and reach.max() <= PARAMS.start_free_radius_m + 1e-9


def test_a_robot_inside_the_inflation_can_still_leave():
    geometry, logodds = room(4.0, 4.0)
    start = (0.35, 2.0)  # 0.3 m from the wall: inside the inflation
    path = plan(geometry, logodds, start, (3.0, 2.0))
    assert path is not None and np.allclose(path[0], start)


def test_wall_cost_prefers_the_roomier_opening():
    geometry, logodds = room(8.0, 6.0)
    paint(logodds, 3.8, 0.0, 4.2, 6.0, OCC)
    paint(logodds, 3.8, 2.0, 4.2, 3.05, FREE)  # narrow opening on the straight line
    paint(logodds, 3.8, 3.6, 4.2, 5.6, FREE)  # wide opening, a detour
    start, goal = (2.0, 2.5), (6.0, 2.5)
    direct = plan(geometry, logodds, start, goal, PlannerParams(wall_cost_gain=0.0))
    roomy = plan(geometry, logodds, start, goal, PlannerParams(wall_cost_gain=10.0))
    assert 2.0 < crossing_y(direct, 4.0) < 3.05
    assert 3.6 < crossing_y(roomy, 4.0) < 5.6


def reference_costs(cell_cost, start, resolution):
    """Textbook Dijkstra with heapq on the 8-connected grid."""
    rows, cols = cell_cost.shape
    best = np.full(cell_cost.shape, np.inf)
    best[start] = 0.0
    queue = [(0.0, start)]
    while queue:
        d, (r, c) = heapq.heappop(queue)
        if d > best[r, c]:
            continue
        for dr in (-1, 0, 1):
            for dc in (-1, 0, 1):
                nr, nc = r + dr, c + dc
                if (dr or dc) and 0 <= nr < rows and 0 <= nc < cols and np.isfinite(cell_cost[nr, nc]):
                    nd = d + math.hypot(dr, dc) * resolution * 0.5 * (cell_cost[r, c] + cell_cost[nr, nc])
                    if nd < best[nr, nc]:
                        best[nr, nc] = nd
                        heapq.heappush(queue, (nd, (nr, nc)))
    return best


def test_cost_field_matches_a_reference_dijkstra():
    rng = np.random.default_rng(7)
    geometry = GridGeometry(0.15, 0.0, 0.0, 23, 31)
    logodds = np.where(rng.random(geometry.shape) < 0.08, OCC, FREE).astype(np.float32)
    params = PlannerParams(plan_resolution_m=0.15, inflation_radius_m=0.25, start_free_radius_m=0.0)
    grid = build_planning_grid(logodds, geometry, (2.3, 1.6), params)
    assert grid.factor == 1
    field = cost_field(grid)
    expected = reference_costs(grid.cell_cost, grid.start, 0.15)
    assert np.array_equal(np.isfinite(field.cost), np.isfinite(expected))
    assert np.isfinite(expected).sum() > 100
    finite = np.isfinite(expected)
    assert np.allclose(field.cost[finite], expected[finite])
    goal = tuple(np.argwhere(finite)[-1])
    cells = path_cells(field, goal)
    assert tuple(cells[0]) == grid.start and tuple(cells[-1]) == goal
    assert np.abs(np.diff(cells, axis=0)).max() == 1


def test_obstacle_points_close_a_corridor():
    geometry, logodds = room(6.0, 1.6)
    start, goal = (1.0, 0.8), (5.0, 0.8)
    assert plan(geometry, logodds, start, goal) is not None
    robot = np.column_stack([np.full(9, 3.0), np.linspace(0.6, 1.0, 9)])  # another robot, seen by the laser
    assert plan(geometry, logodds, start, goal, obstacle_xy=robot) is None


def test_hits_on_a_robot_are_a_cost_round_it_where_there_is_room_through_where_not():
    robot = np.column_stack([np.full(9, 3.0), np.linspace(0.6, 1.0, 9)])  # seen by the laser
    geometry, logodds = room(6.0, 1.6)  # a corridor: on behind it
    path = plan(geometry, logodds, (1.0, 0.8), (5.0, 0.8), robot_xy=robot)
    assert path is not None and np.isclose(crossing_y(path, 3.0), 0.8, atol=0.2)
    geometry, logodds = room(6.0, 4.0)  # a hall: round it, clear of the robot's inflation
    robot[:, 1] += 1.2
    path = plan(geometry, logodds, (1.0, 2.0), (5.0, 2.0), robot_xy=robot)
    assert clearance_of(densify(path), robot).min() > PARAMS.inflation_radius_m
    free = replace(PARAMS, robot_cost_gain=0.0)  # no cost: straight through
    path = plan(geometry, logodds, (1.0, 2.0), (5.0, 2.0), free, robot_xy=robot)
    assert clearance_of(densify(path), robot).min() < 0.1


@pytest.mark.parametrize("far", [(-5.0, 10.0), (10.0, -5.0), (-5.0, -5.0), (40.0, 10.0), (-1e9, 1e9)])
def test_other_robots_off_the_grid_open_nothing_and_cost_nothing(far):
    """A robot elsewhere (a neighbour not on my map): its start opens no block of mine, its
    cost field is all unreachable, and mine is as without it."""
    geometry, logodds = room(20.0, 20.0)
    grid = build_planning_grid(logodds, geometry, (10.0, 10.0), PARAMS)
    opened = opened_at(grid, [far], PARAMS)
    assert np.array_equal(opened.traversable, grid.traversable)
    fields = cost_fields(opened, [(10.0, 10.0), far])
    assert np.isinf(fields[1]).all()
    assert np.array_equal(fields[0], cost_field(grid).cost)


def test_a_grown_map_gives_the_same_plan():
    geometry, logodds = room(6.0, 5.0)
    paint(logodds, 2.8, 0.0, 3.2, 3.0, OCC)
    grown_geometry = GridGeometry(RES, -80 * RES, -40 * RES, geometry.rows + 40 + 13, geometry.cols + 80 + 7)
    grown = np.zeros(grown_geometry.shape, np.float32)
    grown[40 : 40 + geometry.rows, 80 : 80 + geometry.cols] = logodds
    start, goal = (1.0, 1.0), (5.0, 1.0)
    assert np.allclose(plan(geometry, logodds, start, goal), plan(grown_geometry, grown, start, goal))


def test_bad_input_is_rejected():
    geometry, logodds = room(2.0, 2.0)
    with pytest.raises(ValueError, match="outside the map"):
        build_planning_grid(logodds, geometry, (5.0, 1.0), PARAMS)
    with pytest.raises(ValueError, match="does not match"):
        build_planning_grid(logodds[:, :-1], geometry, (1.0, 1.0), PARAMS)
    with pytest.raises(ValueError, match="inflation_radius_m"):
        PlannerParams(inflation_radius_m=0.2)
    grid = build_planning_grid(logodds, geometry, (1.0, 1.0), PARAMS)
    with pytest.raises(ValueError, match="not reachable"):
        path_cells(cost_field(grid), (0, 0))
