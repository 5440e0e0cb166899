"""Log-odds grid: hand-checked insertion, clamping, the hit guard, joined endpoints, growth."""

from __future__ import annotations

import math

import numpy as np
import pytest

from agent.core.slam.mapping import LogOddsGrid, MappingParams, empty_grid, grown_to_cover, insert_scan
from protocol.grid import GridGeometry

PLAIN = MappingParams(hit_guard_cells=0, connect_hits_within_m=0.0)


def unit_grid(rows=6, cols=6) -> LogOddsGrid:
    """1 m cells, origin (0, 0): cell (r, c) covers x in [c, c+1), y in [r, r+1)."""
    return LogOddsGrid(GridGeometry(1.0, 0.0, 0.0, rows, cols), np.zeros((rows, cols), np.float32))


def test_one_beam_marks_cells_free_then_occupied_by_hand():
    # From (0.5, 0.5) along +x, a return at 3.2 m: cells x in [0,3) free, [3,4) occupied.
    grid, window = insert_scan(unit_grid(), [0.5, 0.5, 0.0], [3.2], [0.0], 10.0, PLAIN)
    expected = np.zeros((6, 6), np.float32)
    expected[0, 0:3] = PLAIN.free_logodds
    expected[0, 3] = PLAIN.occupied_logodds
    np.testing.assert_array_equal(grid.logodds, expected)
    assert (window.row0, window.row1, window.col0, window.col1) == (0, 1, 0, 4)


def test_no_return_clears_only_and_each_cell_is_updated_once_per_scan():
    # Three beams along +y from (0.5, 0.5): all no-return, capped at 2.5 m; they share every
    # cell they cross, which still gets one free update. A +x return ends in cell (0, 2).
    params = MappingParams(hit_guard_cells=0, connect_hits_within_m=0.0, no_return_free_range_m=2.5)
    grid, _ = insert_scan(
        unit_grid(),
        [0.5, 0.5, 0.0],
        [5.0, 5.0, 5.0, 2.1],
        [math.pi / 2, math.pi / 2 + 1e-3, math.pi / 2 - 1e-3, 0.0],
        5.0,
        params,
    )
    expected = np.zeros((6, 6), np.float32)
    expected[0:3, 0] = params.free_logodds
    expected[0, 1] = params.free_logodds
    expected[0, 2] = params.occupied_logodds
    np.testing.assert_array_equal(grid.logodds, expected)


def test_a_cell_hit_in_the_scan_gets_no_free_update_from_it():
    # Beam A ends in cell (0, 2); beam B passes through (0, 2) to end in (0, 4).
    grid, _ = insert_scan(unit_grid(), [0.5, 0.5, 0.0], [2.0, 4.0], [0.0, 0.0], 10.0, PLAIN)
    assert grid.logodds[0, 2] == pytest.approx(PLAIN.occupied_logodds)
    assert grid.logodds[0, 3] == pytest.approx(PLAIN.free_logodds)
    assert grid.logodds[0, 4] == pytest.approx(PLAIN.occupied_logodds)


def test_hit_guard_keeps_neighbours_of_hits_from_being_cleared():
    guarded = MappingParams(hit_guard_cells=1, connect_hits_within_m=0.0)
    grid, _ = insert_scan(unit_grid(), [0.5, 0.5, 0.0], [4.0], [0.0], 10.0, guarded)
    assert grid.logodds[0, 4] == pytest.approx(guarded.occupied_logodds)
    assert grid.logodds[0, 3] == 0.0  # next to the hit: untouched
    np.testing.assert_allclose(grid.logodds[0, 0:3], guarded.free_logodds)


def test_log_odds_are_clamped():
    params = MappingParams(hit_guard_cells=0, connect_hits_within_m=0.0, clamp_logodds=2.0)
    grid = unit_grid()
    for _ in range(10):
        grid, _ = insert_scan(grid, [0.5, 0.5, 0.0], [3.2], [0.0], 10.0, params)
    assert grid.logodds[0, 3] == pytest.approx(2.0)
    np.testing.assert_allclose(grid.logodds[0, 0:3], -2.0)


def test_consecutive_endpoints_on_one_wall_are_joined_and_far_ones_are_not():
    # A wall at x = 3.02 m seen from (0.05, 0.05) at 5 cm cells by three beams.
    geometry = GridGeometry(0.05, 0.0, 0.0, 100, 100)
    grid = LogOddsGrid(geometry, np.zeros(geometry.shape, np.float32))
    sensor = np.array([0.05, 0.05])
    targets = np.array([[3.02, 1.01], [3.02, 1.21], [3.02, 2.51]])  # gaps 0.2 m, then 1.3 m
    d = targets - sensor
    joined, _ = insert_scan(
        grid,
        [*sensor, 0.0],
        np.hypot(*d.T),
        np.arctan2(d[:, 1], d[:, 0]),
        10.0,
        MappingParams(connect_hits_within_m=0.25),
    )
    wall = joined.logodds[:, 60] > 0  # x in [3.00, 3.05)
    assert wall[20:25].all()  # y 1.01 .. 1.21: filled
    assert not wall[25:50].any()  # y 1.21 .. 2.51: not
    assert wall[50]
    apart, _ = insert_scan(
        grid,
        [*sensor, 0.0],
        np.hypot(*d.T),
        np.arctan2(d[:, 1], d[:, 0]),
        10.0,
        MappingParams(connect_hits_within_m=0.0),
    )
    assert (apart.logodds > 0).sum() == 3


def test_growth_keeps_every_cell_at_its_metric_place():
    rng = np.random.default_rng(0)
    g0 = empty_grid(0.05, (0.0, 0.0), 1.0).geometry
    grid = LogOddsGrid(g0, rng.uniform(-1, 1, g0.shape).astype(np.float32))
    grown = grown_to_cover(grid, (-3.0, -0.5), (0.5, 2.7), 4.0)
    g1 = grown.geometry
    chunk = round(4.0 / 0.05)
    assert (g1.cols - g0.cols, g1.rows - g0.rows) == (chunk, chunk)  # one chunk west, one north
    assert g1.origin_x <= -3.0 and g1.origin_y + g1.rows * g1.resolution >= 2.7
    rows, cols = np.meshgrid(np.arange(g0.rows), np.arange(g0.cols), indexing="ij")
    new_rows, new_cols = g1.cell_of(g0.center_of(rows.ravel(), cols.ravel()))
    np.testing.assert_array_equal(grown.logodds[new_rows, new_cols], grid.logodds.ravel())
    assert grown.logodds.sum() == pytest.approx(grid.logodds.sum(), abs=1e-3)  # the rest is unknown


def test_a_scan_past_the_border_grows_the_grid_and_lands_there():
    grid = empty_grid(0.05, (0.0, 0.0), 1.0)
    grown, window = insert_scan(grid, [0.01, 0.01, 0.0], [3.0, 2.0], [0.0, -math.pi / 2], 10.0, PLAIN)
    g = grown.geometry
    assert g.shape != grid.geometry.shape
    for end in ([3.01, 0.01], [0.01, -1.99]):
        r, c = g.cell_of(np.array([end]))
        assert grown.logodds[r[0], c[0]] == pytest.approx(PLAIN.occupied_logodds)
        assert window.row0 <= r[0] < window.row1 and window.col0 <= c[0] < window.col1


def test_grown_to_cover_returns_the_grid_when_already_covering():
    grid = empty_grid(0.05, (1.0, 2.0), 3.0)
    assert grown_to_cover(grid, (0.0, 0.0), (3.0, 4.0), 4.0) is grid


def test_empty_grid_cells_align_with_whole_multiples_of_the_resolution():
    g = empty_grid(0.05, (1.234, -5.678), 2.0).geometry
    assert g.origin_x / g.resolution == pytest.approx(round(g.origin_x / g.resolution))
    assert g.origin_y / g.resolution == pytest.approx(round(g.origin_y / g.resolution))
    assert g.origin_x <= 1.234 - 2.0 and g.origin_x + g.cols * g.resolution >= 1.234 + 2.0


def test_grids_are_read_only_and_insertion_leaves_the_old_grid_alone():
    grid = unit_grid()
    new, _ = insert_scan(grid, [0.5, 0.5, 0.0], [3.2], [0.0], 10.0, PLAIN)
    assert not grid.logodds.any() and new.logodds.any()
    with pytest.raises(ValueError):
        new.logodds[0, 0] = 1.0


def test_bad_input_is_named():
    with pytest.raises(ValueError, match="equal 1-D"):
        insert_scan(unit_grid(), [0.5, 0.5, 0.0], [1.0, 2.0], [0.0], 10.0, PLAIN)
    with pytest.raises(ValueError, match="free_logodds"):
        MappingParams(free_logodds=0.1)
    with pytest.raises(ValueError, match="float32"):
        LogOddsGrid(GridGeometry(1.0, 0.0, 0.0, 2, 2), np.zeros((2, 2)))


def test_one_footprint_updates_grids_on_the_same_lattice_as_insert_scan_would():
    from agent.core.slam.mapping import apply_footprint, scan_footprint

    a = empty_grid(0.05, (0.0, 0.0), 2.0)
    b = empty_grid(0.05, (1.3, -0.4), 1.0)  # another origin, whole cells away
    pose, ranges, angles = [0.1, 0.2, 0.3], np.array([1.5, 2.5, 10.0, 0.8]), np.array([-1.0, 0.0, 0.5, 1.2])
    fp = scan_footprint(a.geometry, pose, ranges, angles, 10.0, MappingParams())
    via_a, _ = apply_footprint(a, fp, MappingParams())
    np.testing.assert_array_equal(
        via_a.logodds, insert_scan(a, pose, ranges, angles, 10.0, MappingParams())[0].logodds
    )
    # On b the cell edges are the same lines computed from another origin: floating point may
    # put a sample lying exactly on an edge in the other cell, nothing more.
    via_b, _ = apply_footprint(b, fp, MappingParams())
    direct_b, _ = insert_scan(b, pose, ranges, angles, 10.0, MappingParams())
    assert via_b.geometry == direct_b.geometry
    differ = via_b.logodds != direct_b.logodds
    assert differ.sum() <= 2 and np.count_nonzero(direct_b.logodds) > 100


def test_a_footprint_does_not_fit_a_grid_off_its_lattice():
    from agent.core.slam.mapping import apply_footprint, scan_footprint

    fp = scan_footprint(
        empty_grid(0.05, (0.0, 0.0), 1.0).geometry, [0, 0, 0], [1.0], [0.0], 5.0, MappingParams()
    )
    off = LogOddsGrid(GridGeometry(0.05, 0.012, 0.0, 10, 10), np.zeros((10, 10), np.float32))
    with pytest.raises(ValueError, match="lattice"):
        apply_footprint(off, fp, MappingParams())


def test_footprints_applied_together_equal_them_applied_one_at_a_time():
    """One copy for several scans (a map read now and then) gives the same cells and the same
    growth as drawing them one by one, the later clamped over the earlier."""
    from agent.core.slam.mapping import apply_footprint, apply_footprints, scan_footprint

    rng = np.random.default_rng(4)
    grid = empty_grid(0.05, (0.0, 0.0), 1.0)
    angles = np.linspace(-1.5, 1.5, 60)
    poses = [(0.2, 0.1, 0.0), (3.0, -2.5, 1.0), (-4.2, 1.7, 2.5), (0.5, 0.4, -0.7)]  # two grow the grid
    footprints = [
        scan_footprint(grid.geometry, p, rng.uniform(0.5, 6.0, 60), angles, 8.0, MappingParams())
        for p in poses
    ]
    one_by_one = grid
    for fp in footprints:
        one_by_one, _ = apply_footprint(one_by_one, fp, MappingParams(clamp_logodds=1.0))
    together, windows = apply_footprints(grid, footprints, MappingParams(clamp_logodds=1.0))
    assert together.geometry == one_by_one.geometry and together.geometry.rows > grid.geometry.rows
    np.testing.assert_array_equal(together.logodds, one_by_one.logodds)
    assert len(windows) == 4 and np.abs(together.logodds).max() == pytest.approx(1.0)
    assert apply_footprints(grid, [], MappingParams())[0] is grid
