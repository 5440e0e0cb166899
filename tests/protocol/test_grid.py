"""Grid geometry and occupancy conventions (protocol.grid): cells and points, the ROS int8
occupancy of log-odds and back, free and occupied masks."""

from __future__ import annotations

import math

import numpy as np
from hypothesis import given
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from protocol.grid import (
    CLAMP_LOGODDS,
    FREE_BELOW,
    OCC_ABOVE,
    GridGeometry,
    free_mask,
    logodds_from_int8,
    occupancy_int8,
    occupied_mask,
)

geometries = st.builds(
    GridGeometry,
    st.floats(0.01, 1.0),
    st.floats(-50.0, 50.0),
    st.floats(-50.0, 50.0),
    st.integers(1, 200),
    st.integers(1, 200),
)
cells = st.lists(st.tuples(st.integers(-10, 210), st.integers(-10, 210)), min_size=1, max_size=20)
logodds_grids = arrays(
    np.float32, st.tuples(st.integers(1, 8), st.integers(1, 8)), elements=st.floats(-5.0, 5.0, width=32)
)


@given(geometries, cells)
def test_a_cell_centre_maps_back_to_its_cell_inside_the_grid_or_out(geometry, rows_cols):
    rows, cols = (np.array(side) for side in zip(*rows_cols, strict=True))
    centres = geometry.center_of(rows, cols)
    assert centres.shape == (len(rows), 2)
    back_rows, back_cols = geometry.cell_of(centres)
    np.testing.assert_array_equal(back_rows, rows)
    np.testing.assert_array_equal(back_cols, cols)
    inside = (rows >= 0) & (rows < geometry.rows) & (cols >= 0) & (cols < geometry.cols)
    np.testing.assert_array_equal(geometry.inside(rows, cols), inside)
    assert geometry.shape == (geometry.rows, geometry.cols)


@given(geometries, st.lists(st.tuples(st.floats(-100.0, 100.0), st.floats(-100.0, 100.0)), min_size=1))
def test_a_point_lies_in_the_cell_it_maps_to(geometry, points):
    xy = np.array(points)
    rows, cols = geometry.cell_of(xy)
    assert rows.dtype == np.int64 and cols.dtype == np.int64
    offset = xy - geometry.center_of(rows, cols)
    assert np.all(np.abs(offset) <= 0.5 * geometry.resolution + 1e-9)
    row, col = geometry.cell_of(xy[0])  # one point alone
    assert (row, col) == (rows[0], cols[0])


def test_cell_0_0_starts_at_the_origin_and_row_0_is_the_lowest_y():
    geometry = GridGeometry(0.5, -1.0, 2.0, 3, 4)
    np.testing.assert_allclose(geometry.center_of(0, 0), [-0.75, 2.25])
    np.testing.assert_allclose(geometry.center_of(2, 3), [0.75, 3.25])
    rows, cols = geometry.cell_of([[-1.0, 2.0], [-0.51, 2.49], [0.999, 3.499], [-1.001, 3.6]])
    assert list(rows) == [0, 0, 2, 3] and list(cols) == [0, 0, 3, -1]


@given(logodds_grids)
def test_occupancy_int8_is_rounded_percent_with_a_band_of_unknown_around_zero(logodds):
    occ = occupancy_int8(logodds)
    assert occ.dtype == np.int8 and occ.shape == logodds.shape
    unknown = (logodds > FREE_BELOW) & (logodds < OCC_ABOVE)
    assert np.all(occ[unknown] == -1)
    percent = np.rint(100.0 / (1.0 + np.exp(-logodds[~unknown].astype(np.float64))))
    np.testing.assert_allclose(occ[~unknown], percent, atol=1)  # float32 rounding at .5
    assert np.all((occ[logodds <= FREE_BELOW] >= 0) & (occ[logodds <= FREE_BELOW] <= 45))
    assert np.all((occ[logodds >= OCC_ABOVE] >= 55) & (occ[logodds >= OCC_ABOVE] <= 100))
    np.testing.assert_array_equal(free_mask(occ), logodds <= FREE_BELOW)
    np.testing.assert_array_equal(occupied_mask(occ), logodds >= OCC_ABOVE)


def test_occupancy_int8_by_hand():
    logodds = np.array([0.0, FREE_BELOW, OCC_ABOVE, -0.19, 0.19, CLAMP_LOGODDS, -CLAMP_LOGODDS], np.float32)
    np.testing.assert_array_equal(occupancy_int8(logodds), [-1, 45, 55, -1, -1, 99, 1])


def test_int8_occupancy_reads_back_to_itself_outside_the_unknown_band():
    occ = np.arange(-128, 128).astype(np.int8)
    logodds = logodds_from_int8(occ)
    assert logodds.dtype == np.float32
    assert np.all(logodds[occ < 0] == 0.0)  # unknown (-1, and anything negative)
    known = (occ >= 0) & (occ <= 100)
    np.testing.assert_allclose(
        logodds[known],
        [math.log(p / (1 - p)) for p in np.clip(occ[known] / 100.0, 0.005, 0.995)],
        rtol=0.0,
        atol=1e-5,  # float32, and 1 - p loses digits near 100 %
    )
    back = occupancy_int8(logodds)
    keeps = known & ((occ <= 45) | (occ >= 55))
    np.testing.assert_array_equal(back[keeps], occ[keeps])
    assert np.all(back[(occ >= 46) & (occ <= 54)] == -1)  # too near 50 % to count as known
    assert np.all(back[occ > 100] == 100)  # clipped to 99.5 %
    grid = occ[128:].reshape(4, 32)  # 0..127 as a 2-D grid keeps its shape
    np.testing.assert_array_equal(logodds_from_int8(grid), logodds[128:].reshape(4, 32))


def test_free_and_occupied_masks_split_known_cells_at_50_percent():
    occ = np.array([-1, 0, 49, 50, 100], np.int8)
    np.testing.assert_array_equal(free_mask(occ), [False, True, True, False, False])
    np.testing.assert_array_equal(occupied_mask(occ), [False, False, False, True, True])
