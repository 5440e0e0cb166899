"""Coarse T_a_b hypotheses (``agent.core.align.hypotheses``): headings from edge-normal
histograms, translations by FFT cross-correlation of signed rasters."""

import math

import numpy as np
import pytest

from agent.core.align.hypotheses import (
    HypothesisParams,
    SignedRaster,
    heading_candidates,
    heading_histogram,
    hypotheses,
    rotated_values,
    signed_raster,
)
from protocol.grid import GridGeometry
from protocol.params import ParamsError
from protocol.se2 import inverse, transform_points, wrap
from tests.harness.synthmaps import known_centre, relative, resampled_copy, robot_map
from worldsim.floorplan import load_world

PARAMS = HypothesisParams()


def _miss(T, T_true, point_b) -> tuple[float, float]:
    """How far T lands ``point_b`` (m, frame b) from where T_true does (m), and its heading
    error (degrees)."""
    landed = transform_points(T, point_b[None])[0] - transform_points(T_true, point_b[None])[0]
    return float(np.hypot(*landed)), abs(math.degrees(float(wrap(T[2] - T_true[2]))))


def _headings(map_a, geom_a, map_b, geom_b, count: int) -> np.ndarray:
    """The best ``count`` heading candidates of T_a_b (rad) with the default parameters."""
    return heading_candidates(
        heading_histogram(map_a, geom_a, PARAMS.heading_cell_m, PARAMS.heading_bins),
        heading_histogram(map_b, geom_b, PARAMS.heading_cell_m, PARAMS.heading_bins),
        count,
        PARAMS.heading_smooth_bins,
    )


def _l_shaped_room(turn_rad: float) -> tuple[np.ndarray, GridGeometry]:
    """An L-shaped free room (unknown around it) turned by ``turn_rad`` about (5, 5) m."""
    geom = GridGeometry(0.05, 0.0, 0.0, 200, 200)
    rows, cols = np.mgrid[0:200, 0:200]
    local = transform_points(inverse([5.0, 5.0, turn_rad]), geom.center_of(rows.ravel(), cols.ravel()))
    inside = (np.abs(local) < 3.5).all(axis=1) & ~((local[:, 0] > 0.5) & (local[:, 1] > 0.5))
    occupancy = np.full(200 * 200, -1, np.int8)
    occupancy[inside] = 0
    return occupancy.reshape(200, 200), geom


# --- whole maps ------------------------------------------------------------------------


@pytest.mark.parametrize(
    "dx_m, dy_m, theta_deg",
    [
        (0.8, -1.4, 0.0),
        (-2.0, 3.0, 33.0),
        (9.0, 11.0, 137.0),
        (1.0, -0.6, -90.0),
        (8.0, 12.0, -64.0),
        (-5.0, -7.0, 179.0),
    ],
)
def test_a_copy_moved_by_a_known_transform_is_the_first_hypothesis(pair, dx_m, dy_m, theta_deg):
    """A cropped copy of map a (1 % of its known cells noise) seen from a frame b that T_a_b
    moves by (dx, dy, theta): the best hypothesis is T_a_b within the coarse stage's grain,
    one raster cell at b's centre and a heading bin and a half."""
    (map_a, geom_a, *_), _, _ = pair
    T_a_b = np.array([dx_m, dy_m, math.radians(theta_deg)])
    centre_b = transform_points(inverse(T_a_b), known_centre(map_a, geom_a)[None] + 0.5)[0]
    map_b, geom_b = resampled_copy(map_a, geom_a, T_a_b, centre_b, 5.0, 4.5, 0.01, np.random.default_rng(3))
    found, scores = hypotheses(map_a, geom_a, map_b, geom_b, PARAMS)
    assert 0 < len(found) <= PARAMS.headings * PARAMS.peaks_per_heading
    assert np.all(np.diff(scores) <= 0.0)  # best first
    metres, degrees = _miss(found[0], T_a_b, centre_b)
    assert metres <= PARAMS.cell_m and degrees <= 1.5 * 360.0 / PARAMS.heading_bins, (metres, degrees)


def test_a_copy_shifted_without_a_turn_is_found_exactly(pair):
    """The same cells in a frame whose origin lies (0.37, -1.13) m off: no resampling, so
    the correlation peak is the shift itself, at heading 0."""
    (map_a, geom_a, *_), _, _ = pair
    geom_b = GridGeometry(
        geom_a.resolution, geom_a.origin_x + 0.37, geom_a.origin_y - 1.13, geom_a.rows, geom_a.cols
    )
    found, _ = hypotheses(map_a, geom_a, map_a, geom_b, PARAMS)
    np.testing.assert_allclose(found[0], [-0.37, 1.13, 0.0], atol=1e-9)


def test_each_score_is_the_cross_correlation_at_its_shift(pair):
    """The FFT scores equal the direct sum over cells of a * (b turned and shifted by the
    hypothesis), for every hypothesis of the real pair."""
    (map_a, geom_a, *_), (map_b, geom_b, *_), _ = pair
    raster_a = signed_raster(map_a, geom_a, PARAMS.cell_m, PARAMS.wall_weight, PARAMS.wall_dilation_cells)
    raster_b = signed_raster(map_b, geom_b, PARAMS.cell_m, PARAMS.wall_weight, PARAMS.wall_dilation_cells)
    found, scores = hypotheses(map_a, geom_a, map_b, geom_b, PARAMS)
    values_a = raster_a.values.astype(np.float64)
    for T, score in zip(found, scores, strict=True):
        values_b, lo_b = rotated_values(raster_b, float(T[2]))
        # b's cell (row, col) lies on a's cell (row + shift_row, col + shift_col)
        shift_col, shift_row = np.rint((T[:2] + lo_b - raster_a.origin_xy) / raster_a.cell_m).astype(int)
        rows = slice(max(shift_row, 0), min(values_a.shape[0], values_b.shape[0] + shift_row))
        cols = slice(max(shift_col, 0), min(values_a.shape[1], values_b.shape[1] + shift_col))
        moved_b = values_b[
            rows.start - shift_row : rows.stop - shift_row, cols.start - shift_col : cols.stop - shift_col
        ]
        direct = float(np.sum(values_a[rows, cols] * moved_b))
        assert score == pytest.approx(direct, rel=1e-4, abs=1e-2)


def test_unrelated_maps_score_below_the_real_pairs_true_peak(pair):
    """Map a against maps of another building, each with at least as many known cells as
    map b: their best peak stays well below the real pair's peak at the true transform."""
    (map_a, geom_a, *_), (map_b, geom_b, *_), T_true = pair
    found, scores = hypotheses(map_a, geom_a, map_b, geom_b, PARAMS)
    metres, degrees = _miss(found[0], T_true, known_centre(map_b, geom_b))
    assert metres <= 2 * PARAMS.cell_m and degrees <= 1.5, (metres, degrees)  # the true peak comes first
    area1 = load_world("area1")
    for centre, seed in (((12.0, 9.0), 5), ((8.0, 6.0), 6), ((20.0, 12.0), 7)):
        other = robot_map(area1, centre, 5.0, 40, seed)
        assert np.count_nonzero(other.occupancy >= 0) >= np.count_nonzero(map_b >= 0)
        _, other_scores = hypotheses(map_a, geom_a, other.occupancy, other.geometry, PARAMS)
        assert other_scores[0] < 0.75 * scores[0], (centre, other_scores[0], scores[0])


# --- headings --------------------------------------------------------------------------


def _families(thetas: np.ndarray, theta_true: float) -> tuple[np.ndarray, list[int]]:
    """Each heading's offset (degrees) from the nearest of theta_true + k 90 degrees, and k."""
    quarters = np.degrees(wrap(np.asarray(thetas) - theta_true)) / 90.0
    nearest = np.rint(quarters)
    return np.abs(quarters - nearest) * 90.0, sorted(int(k) % 4 for k in nearest)


def test_heading_candidates_of_right_angled_maps_come_in_90_degree_families(pair):
    """Walls at right angles vote for four headings 90 degrees apart: the best four
    candidates are one heading and its three quarter turns, each once."""
    a, b, T_true = pair
    (still, room_geom), (turned, _) = _l_shaped_room(0.0), _l_shaped_room(math.radians(30.0))
    other = robot_map(load_world("area1"), (12.0, 9.0), 5.0, 40, 5)
    other_heading = float(relative(a.T_map_world, other.T_map_world)[2])  # as if one world
    cases = [
        (turned, room_geom, still, room_geom, math.radians(30.0)),
        (a.occupancy, a.geometry, b.occupancy, b.geometry, float(T_true[2])),
        # another building, also axis-aligned in its world: the family of the world headings
        (a.occupancy, a.geometry, other.occupancy, other.geometry, other_heading),
    ]
    for map_1, geom_1, map_2, geom_2, theta in cases:
        offsets, quarters = _families(_headings(map_1, geom_1, map_2, geom_2, 4), theta)
        assert offsets.max() < 2.0 and quarters == [0, 1, 2, 3], (np.degrees(theta), offsets, quarters)


def test_heading_candidates_find_a_rolled_histogram():
    rng = np.random.default_rng(0)
    hist_b = rng.random(360) ** 4
    for lag in (0, 37, 90, 271):
        theta = heading_candidates(np.roll(hist_b, lag), hist_b, 3, 0.0)
        assert math.isclose(float(theta[0]), float(wrap(math.radians(lag))), abs_tol=1e-9)
    with pytest.raises(ValueError, match="histograms differ"):
        heading_candidates(hist_b, hist_b[:180], 3, 0.0)


def test_heading_histogram_turns_with_the_map():
    (still, geom), (turned, _) = _l_shaped_room(0.0), _l_shaped_room(math.radians(30.0))
    hist_still, hist_turned = (
        heading_histogram(still, geom, 0.1, 360),
        heading_histogram(turned, geom, 0.1, 360),
    )
    assert hist_still.shape == (360,) and hist_still.sum() > 0.0
    best = math.degrees(float(heading_candidates(hist_turned, hist_still, 4, 1.0)[0]))
    assert abs((best - 30.0 + 45.0) % 90.0 - 45.0) < 2.0, best  # 30 degrees, up to the right angles


# --- rasters ---------------------------------------------------------------------------


def test_signed_raster_marks_free_walls_and_unknown():
    occupancy = np.full((40, 40), -1, np.int8)
    occupancy[8:32, 8:32] = 0
    occupancy[8:32, 8:11] = 100  # a wall 15 cm thick: most of its raster cells
    raster = signed_raster(occupancy, GridGeometry(0.05, 1.0, 2.0, 40, 40), 0.2, 4.0, 0)
    assert raster.cell_m == pytest.approx(0.2)
    np.testing.assert_allclose(raster.origin_xy, [1.0 + 8 * 0.05, 2.0 + 8 * 0.05])  # the known box, aligned
    assert raster.values.shape == (6, 6)
    assert np.all(raster.values[:, 0] < 0.0)  # the wall column
    assert np.all(raster.values[:, 1:] == pytest.approx(1.0))  # free
    with pytest.raises(ValueError, match="no known cell"):
        signed_raster(np.full((5, 5), -1, np.int8), GridGeometry(0.05, 0, 0, 5, 5), 0.2, 4.0, 0)


def test_walls_spread_onto_unknown_cells_but_not_onto_free_ones():
    """Raster columns of 4 map cells: free, unknown, a wall one map cell thick in unknown
    space (a whole wall), then free; walls spread one raster cell."""
    occupancy = np.full((24, 24), -1, np.int8)
    occupancy[:, 0:4] = 0
    occupancy[:, 9] = 100
    occupancy[:, 12:] = 0
    geometry = GridGeometry(0.05, 0.0, 0.0, 24, 24)
    kept = signed_raster(occupancy, geometry, 0.2, 4.0, 0).values
    spread = signed_raster(occupancy, geometry, 0.2, 4.0, 1).values
    assert kept.shape == spread.shape == (6, 6)
    np.testing.assert_allclose(kept, np.tile([1.0, 0.0, -4.0, 1.0, 1.0, 1.0], (6, 1)))
    np.testing.assert_allclose(spread, np.tile([1.0, -4.0, -4.0, 1.0, 1.0, 1.0], (6, 1)))


def test_rotated_values_keep_a_cell_where_the_turn_puts_it():
    values = np.zeros((10, 20), np.float32)
    values[2, 15] = 1.0
    raster = SignedRaster(values, np.array([1.0, -2.0]), 0.5)
    turned, lo = rotated_values(raster, math.pi / 2)
    row, col = np.unravel_index(np.argmax(turned), turned.shape)
    expected = transform_points([0.0, 0.0, math.pi / 2], np.array([[1.0 + 15.5 * 0.5, -2.0 + 2.5 * 0.5]]))[0]
    np.testing.assert_allclose(lo + (np.array([col, row]) + 0.5) * 0.5, expected, atol=1e-6)


def test_params_bounds():
    with pytest.raises(ParamsError, match="HypothesisParams.peaks_per_heading must be >= 1"):
        HypothesisParams(peaks_per_heading=0)
    with pytest.raises(ParamsError, match="HypothesisParams.heading_bins must be >= 8"):
        HypothesisParams(heading_bins=4)
