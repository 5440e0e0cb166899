"""Scan matcher: the field against scipy's EDT, windowed refresh against a full rebuild, the
correlative search against brute force, and recovery of planted pose offsets."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import ndimage

from agent.core.slam.mapping import MappingParams, empty_grid, insert_scan
from agent.core.slam.matching.scan_matcher import (
    MatchParams,
    correlative_search,
    field_from_grid,
    match_quality,
    match_scan,
    refreshed_field,
    scan_points,
    truncated_distance_cells,
)
from protocol.grid import OCC_ABOVE
from protocol.se2 import compose, transform_points, wrap
from tests.harness.room import BEAMS, RANGE_MAX, noisy_scan, room_grid

PARAMS = MatchParams()
TIGHT = (0.01, 0.005)  # prior std. devs. (m, rad) of a normal step
MAP_POSES = [
    (1.0, 1.0, 0.3),
    (3.0, 2.0, 1.2),
    (6.5, 3.0, 2.8),
    (4.0, 4.5, -1.0),
    (2.0, 2.5, -0.5),
    (7.0, 1.5, 1.9),
]


@pytest.fixture(scope="module")
def room_map():
    grid = room_grid(MAP_POSES, np.random.default_rng(5))
    return grid, field_from_grid(grid, PARAMS)


@pytest.mark.parametrize("max_cells", [1, 4, 6, 10, 11, 17])
def test_truncated_distance_equals_scipy_edt(max_cells):
    rng = np.random.default_rng(max_cells)
    obstacle = rng.random((47, 61)) < 0.01
    obstacle[20, 5:40] = True
    got = truncated_distance_cells(obstacle, max_cells)
    want = np.minimum(ndimage.distance_transform_edt(~obstacle), max_cells)
    assert got.dtype == np.float32
    np.testing.assert_allclose(got, want, atol=1e-5)


def test_truncated_distance_without_obstacles_is_the_truncation():
    np.testing.assert_array_equal(truncated_distance_cells(np.zeros((5, 7), bool), 6), 6.0)


def test_windowed_refresh_equals_a_full_rebuild_including_growth():
    rng = np.random.default_rng(1)
    grid = empty_grid(0.05, (1.0, 1.0), 1.5)
    field = field_from_grid(grid, PARAMS)
    grew = False
    for pose in MAP_POSES + [(1.2, 1.1, 0.35), (1.25, 1.1, 0.4)]:
        before = grid.geometry
        grid, changed = insert_scan(grid, pose, noisy_scan(pose, rng), BEAMS, RANGE_MAX, MappingParams())
        grew |= grid.geometry != before
        field = refreshed_field(field, grid, changed, PARAMS)
        full = field_from_grid(grid, PARAMS)
        assert field.geometry == full.geometry
        np.testing.assert_array_equal(field.distance, full.distance)
    assert grew
    assert (field.distance == 0).sum() == (grid.logodds > OCC_ABOVE).sum()


def brute_force_cost(field, points, pose):
    """Summed nearest-cell field distance of the points placed at ``pose``."""
    g = field.geometry
    rows, cols = g.cell_of(transform_points(pose, points))
    inside = g.inside(rows, cols)
    values = np.full(len(points), field.max_distance_m)
    values[inside] = field.distance[rows[inside], cols[inside]]
    return values.sum()


def test_correlative_search_returns_the_brute_force_minimum(room_map):
    _, field = room_map
    rng = np.random.default_rng(2)
    truth = np.array([3.0, 3.0, 0.4])
    points = scan_points(noisy_scan(truth, rng), BEAMS, RANGE_MAX)
    params = MatchParams(search_xy_m=0.15, search_theta_rad=0.05, search_theta_step_rad=0.01)
    prior = compose(truth, [0.07, -0.04, 0.02])
    found = correlative_search(field, points, prior, params)
    lattice = [
        np.array([prior[0] + dx * 0.05, prior[1] + dy * 0.05, prior[2] + k * 0.01])
        for dx in range(-3, 4)
        for dy in range(-3, 4)
        for k in range(-5, 6)
    ]
    costs = [brute_force_cost(field, points, pose) for pose in lattice]
    assert brute_force_cost(field, points, found) == pytest.approx(min(costs), abs=1e-3)
    assert min(np.max(np.abs(found - pose)) for pose in lattice) < 1e-9  # on the lattice


def test_correlative_search_near_the_border_agrees_with_brute_force(room_map):
    _, field = room_map
    g = field.geometry
    # Points straddling the west border of the grid: part of each shift falls outside.
    points = np.array([[0.0, y] for y in np.linspace(-1.0, 1.0, 21)])
    prior = np.array([g.origin_x + 0.02, 3.0, 0.0])
    params = MatchParams(search_xy_m=0.1, search_theta_rad=0.0)
    found = correlative_search(field, points, prior, params)
    costs = [
        brute_force_cost(field, points, [prior[0] + dx * 0.05, prior[1] + dy * 0.05, 0.0])
        for dx in range(-2, 3)
        for dy in range(-2, 3)
    ]
    assert brute_force_cost(field, points, found) == pytest.approx(min(costs), abs=1e-4)


OFFSETS = [(0.15, 0.0, math.radians(3)), (-0.1, 0.12, -math.radians(3)), (0.0, -0.15, math.radians(2))]
TRUTHS = ([3.5, 3.0, 0.2], [6.0, 2.0, 2.5], [2.0, 1.5, -1.2])


def assert_recovered(result, truth):
    assert math.hypot(*(result.pose[:2] - truth[:2])) < 0.02
    assert abs(wrap(result.pose[2] - truth[2])) < math.radians(0.6)
    assert result.quality > 0.9


@pytest.mark.parametrize("offset", OFFSETS)
def test_match_recovers_a_planted_offset_within_its_prior(room_map, offset):
    _, field = room_map
    rng = np.random.default_rng(3)
    for truth in TRUTHS:
        points = scan_points(noisy_scan(truth, rng), BEAMS, RANGE_MAX)
        assert_recovered(match_scan(field, points, compose(truth, offset), (0.15, 0.05), PARAMS), truth)


@pytest.mark.parametrize("offset", OFFSETS)
def test_the_correlative_search_recovers_a_planted_offset_outside_a_tight_prior(room_map, offset):
    _, field = room_map
    rng = np.random.default_rng(3)
    always_search = MatchParams(search_below_quality=1.01)
    for truth in TRUTHS:
        points = scan_points(noisy_scan(truth, rng), BEAMS, RANGE_MAX)
        result = match_scan(field, points, compose(truth, offset), TIGHT, always_search)
        assert result.searched
        assert_recovered(result, truth)


def test_a_small_offset_is_refined_without_searching(room_map):
    _, field = room_map
    rng = np.random.default_rng(4)
    truth = np.array([4.0, 2.0, 1.0])
    points = scan_points(noisy_scan(truth, rng), BEAMS, RANGE_MAX)
    result = match_scan(field, points, compose(truth, [0.01, -0.01, 0.005]), TIGHT, PARAMS)
    assert not result.searched
    assert math.hypot(*(result.pose[:2] - truth[:2])) < 0.015
    assert abs(wrap(result.pose[2] - truth[2])) < math.radians(0.3)


def test_quality_is_high_at_the_truth_and_low_far_from_it(room_map):
    _, field = room_map
    rng = np.random.default_rng(6)
    truth = np.array([3.0, 3.0, 0.0])
    points = scan_points(noisy_scan(truth, rng), BEAMS, RANGE_MAX)
    assert match_quality(field, points, truth, PARAMS) > 0.95
    assert match_quality(field, points, compose(truth, [0.5, 0.4, 0.3]), PARAMS) < 0.4
    assert match_quality(field, points[:0], truth, PARAMS) == 0.0


def test_an_empty_scan_returns_the_prior_with_zero_quality(room_map):
    _, field = room_map
    result = match_scan(field, np.zeros((0, 2)), [1.0, 2.0, 0.3], TIGHT, PARAMS)
    np.testing.assert_array_equal(result.pose, [1.0, 2.0, 0.3])
    assert result.quality == 0.0 and not result.searched


def test_scan_points_keep_returns_only():
    points = scan_points([1.0, 10.0, 0.05, 2.0], [0.0, 0.1, 0.2, math.pi / 2], 10.0, min_range_m=0.1)
    np.testing.assert_allclose(points, [[1.0, 0.0], [0.0, 2.0]], atol=1e-12)


def test_bad_parameters_are_named(room_map):
    grid, field = room_map
    with pytest.raises(ValueError, match="robust_scale_m"):
        MatchParams(robust_scale_m=0.0)
    with pytest.raises(ValueError, match="field_max_distance_m"):
        field_from_grid(grid, MatchParams(field_max_distance_m=6.0))
    with pytest.raises(ValueError, match="prior_sigma"):
        match_scan(field, np.ones((3, 2)), [0.0, 0.0, 0.0], (0.0, 0.01), PARAMS)
