"""Distance maps (thesis eq. 1) and map levels."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays
from scipy import ndimage

from agent.core.align.distance_maps import LevelSpec, manhattan_distance_map, map_levels, within_disc
from protocol.grid import GridGeometry


def test_square_room_outline_like_thesis_figure_4_7():
    room = np.ones((5, 5), bool)
    room[1:-1, 1:-1] = False
    expected = np.array([[0, 0, 0, 0, 0], [0, 1, 1, 1, 0], [0, 1, 2, 1, 0], [0, 1, 1, 1, 0], [0, 0, 0, 0, 0]])
    np.testing.assert_array_equal(manhattan_distance_map(room, 10), expected)


def test_l_shaped_obstacle_hand_computed_and_capped():
    grid = np.zeros((4, 5), bool)
    grid[0:3, 0] = True
    grid[2, 1] = True
    expected = np.array([[0, 1, 2, 3, 4], [0, 1, 2, 3, 4], [0, 0, 1, 2, 3], [1, 1, 2, 3, 4]])
    np.testing.assert_array_equal(manhattan_distance_map(grid, 10), expected)
    np.testing.assert_array_equal(manhattan_distance_map(grid, 3), np.minimum(expected, 3))


def test_no_target_cell_reads_the_cap_everywhere():
    out = manhattan_distance_map(np.zeros((3, 4), bool), 7)
    assert out.dtype == np.uint8 and np.all(out == 7)


@settings(max_examples=60, deadline=None)
@given(arrays(bool, st.tuples(st.integers(1, 25), st.integers(1, 25))), st.integers(1, 40))
def test_equals_scipy_taxicab_transform_capped(mask, cap):
    expected = (
        np.full(mask.shape, cap)
        if not mask.any()
        else np.minimum(ndimage.distance_transform_cdt(~mask, metric="taxicab"), cap)
    )
    np.testing.assert_array_equal(manhattan_distance_map(mask, cap), expected)


@pytest.mark.parametrize("cap", [0, 255])
def test_bad_cap_is_a_clear_error(cap):
    with pytest.raises(ValueError, match="cap_cells"):
        manhattan_distance_map(np.ones((2, 2), bool), cap)


def _spec(cell_m, cap=10, unknown_cap=None, occ=1000, free=1000):
    return LevelSpec(
        cell_m=cell_m,
        cap_cells=cap,
        max_occupied_points=occ,
        max_free_points=free,
        unknown_cap_cells=cap if unknown_cap is None else unknown_cap,
    )


def test_native_level_holds_every_cell_and_reads_distances_at_cell_centres():
    occ = np.full((6, 8), -1, np.int8)
    occ[1:5, 1:7] = 0
    occ[1, 1:7] = 100  # a wall along row 1
    geom = GridGeometry(0.1, 2.0, -1.0, 6, 8)
    (level,) = map_levels(occ, geom, (_spec(0.1),))
    assert level.occupied_count == 6 and level.free_count == 18
    # the wall cells' centres are the occupied points; each reads 0 on the occupied plane
    np.testing.assert_allclose(np.sort(level.occupied_points[:, 0]), 2.0 + 0.1 * (np.arange(1, 7) + 0.5))
    np.testing.assert_allclose(level.occupied_points[:, 1], -1.0 + 0.15)
    g = level.geometry
    r, c = g.cell_of(level.occupied_points)
    assert np.all(level.distance[0][r, c] == 0)
    # a free cell 3 rows above the wall is 3 cells from it
    r, c = g.cell_of(np.array([[2.0 + 0.35, -1.0 + 0.45]]))
    assert level.distance[0][r[0], c[0]] == 3
    # far outside the known box everything reads the cap
    assert level.distance[0][0, 0] == 10 and level.distance[1][-1, -1] == 10


def test_unknown_cells_read_the_lower_unknown_cap():
    occ = np.full((3, 30), -1, np.int8)
    occ[1, 0] = 100
    occ[1, 1:10] = 0  # free to 9 cells, then unseen
    (level,) = map_levels(occ, GridGeometry(0.05, 0.0, 0.0, 3, 30), (_spec(0.05, cap=12, unknown_cap=2),))
    g = level.geometry
    r, c = g.cell_of(np.array([[0.05 * 8.5, 0.075], [0.05 * 20.5, 0.075]]))
    assert level.distance[0][r[0], c[0]] == 8  # known free: the true distance
    assert level.distance[0][r[1], c[1]] == 2  # unseen: capped at 2


def test_coarse_cell_is_occupied_if_any_native_cell_is_else_free_if_any():
    occ = np.full((8, 8), -1, np.int8)
    occ[0:4, 0:4] = 0
    occ[2, 2] = 100  # block (0, 0) of 4x4: occupied
    occ[4:8, 4] = 0  # block (1, 1): one free column -> free
    (level,) = map_levels(occ, GridGeometry(0.05, 0.0, 0.0, 8, 8), (_spec(0.2),))
    assert level.geometry.resolution == pytest.approx(0.2)
    assert level.occupied_count == 1 and level.free_count == 1
    np.testing.assert_allclose(level.occupied_points, [[0.1, 0.1]])
    np.testing.assert_allclose(level.free_points, [[0.3, 0.3]])


def test_point_sets_are_limited_and_spread_over_the_map():
    occ = np.zeros((100, 100), np.int8)
    occ[::10, :] = 100  # 10 walls of 100 cells
    (level,) = map_levels(occ, GridGeometry(0.05, 0.0, 0.0, 100, 100), (_spec(0.05, occ=50, free=40),))
    assert len(level.occupied_points) == 50 and len(level.free_points) <= 40
    assert level.occupied_count == 1000 and level.free_count == 9000
    assert len(np.unique(level.occupied_points[:, 1])) == 10  # every wall is represented
    assert np.ptp(level.free_points[:, 0]) > 3.0 and np.ptp(level.free_points[:, 1]) > 3.0


def test_bad_maps_are_clear_errors():
    geom = GridGeometry(0.05, 0.0, 0.0, 2, 2)
    with pytest.raises(ValueError, match="no known cell"):
        map_levels(np.full((2, 2), -1, np.int8), geom, (_spec(0.05),))
    with pytest.raises(ValueError, match="does not match its geometry"):
        map_levels(np.zeros((3, 2), np.int8), geom, (_spec(0.05),))
    with pytest.raises(ValueError, match="int8"):
        map_levels(np.zeros((2, 2), np.float32), geom, (_spec(0.05),))
    with pytest.raises(ValueError, match="unknown_cap_cells"):
        _spec(0.05, cap=4, unknown_cap=5)


def test_within_disc_keeps_the_cells_whose_centres_lie_in_the_disc():
    geometry = GridGeometry(0.5, -1.0, 2.0, 4, 6)  # cell centres x -0.75..1.75, y 2.25..3.75
    occupancy = np.full(geometry.shape, 100, np.int8)
    cut = within_disc(occupancy, geometry, (0.25, 2.25), 0.6)
    kept = np.argwhere(cut >= 0)
    # the centre's cell (row 0, col 2), its neighbours at 0.5 m (cols 1 and 3, row 1); not the
    # diagonal ones at 0.71 m
    np.testing.assert_array_equal(kept, [[0, 1], [0, 2], [0, 3], [1, 2]])
    assert (cut[cut >= 0] == 100).all() and (occupancy == 100).all()  # a copy
