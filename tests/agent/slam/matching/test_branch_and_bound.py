"""Branch-and-bound correlative search: the pyramid bounds, agreement with brute force,
recovery of planted offsets, pruning by the least score, bad input."""

from __future__ import annotations

import math

import numpy as np
import pytest

from agent.core.slam.matching.branch_and_bound import (
    Candidates,
    CorrelativeParams,
    Scoring,
    children,
    discrete_scans,
    greedy_descent,
    score_map_from_distance,
    score_pyramid,
    scores,
    search,
    top_candidates,
    window_cells,
)
from agent.core.slam.matching.scan_matcher import MatchParams, field_from_grid, scan_points
from protocol.grid import GridGeometry
from protocol.se2 import compose
from tests.harness.room import BEAMS, RANGE_MAX, noisy_scan, room_grid


@pytest.fixture(scope="module")
def room():
    grid = room_grid(
        [(1.0, 1.0, 0.3), (3.0, 2.0, 1.2), (6.5, 3.0, 2.8), (4.0, 4.5, -1.0)], np.random.default_rng(3)
    )
    lf = field_from_grid(grid, MatchParams())
    return lf, score_map_from_distance(lf.distance, 0.1)


def brute_force(score, g: GridGeometry, points, center, params, prior=None, exclude=None):
    """Every lattice pose's exact score (times the prior's Gaussian factor), the slow way;
    positions within ``exclude`` (xy, radius m) skipped."""
    n_xy = window_cells(g, params)
    n_th = int(round(params.window_theta_rad / params.theta_step_rad))
    best = (-1, None)
    for a in range(-n_th, n_th + 1):
        th = center[2] + a * params.theta_step_rad
        c, s = math.cos(th), math.sin(th)
        px = center[0] + c * points[:, 0] - s * points[:, 1]
        py = center[1] + s * points[:, 0] + c * points[:, 1]
        col = np.floor((px - g.origin_x) / g.resolution).astype(int)
        row = np.floor((py - g.origin_y) / g.resolution).astype(int)
        for dy in range(-n_xy, n_xy + 1):
            for dx in range(-n_xy, n_xy + 1):
                if (
                    exclude is not None
                    and math.hypot(
                        center[0] + dx * g.resolution - exclude[0][0],
                        center[1] + dy * g.resolution - exclude[0][1],
                    )
                    <= exclude[1]
                ):
                    continue
                r, q = row + dy, col + dx
                ok = (r >= 0) & (r < g.rows) & (q >= 0) & (q < g.cols)
                total = int(
                    np.where(ok, score[np.clip(r, 0, g.rows - 1), np.clip(q, 0, g.cols - 1)], 0).sum()
                )
                if prior is not None:
                    d2 = (dx * dx + dy * dy) * g.resolution**2
                    total *= math.exp(
                        -0.5 * (d2 / prior[0] ** 2 + (a * params.theta_step_rad / prior[1]) ** 2)
                    )
                if total > best[0]:
                    best = (total, (a, dy, dx))
    return best[0] / (255.0 * len(points))


def test_each_pyramid_level_bounds_the_blocks_below_it():
    rng = np.random.default_rng(1)
    score = rng.integers(0, 256, (23, 31)).astype(np.uint8)
    params = CorrelativeParams(window_xy_m=0.2, levels=4)
    pyr = score_pyramid(score, GridGeometry(0.05, 0.0, 0.0, 23, 31), params)
    m = pyr.margin
    for k in range(1, params.levels):
        size = 1 << k
        level = pyr.maps[k]
        for r, c in [(m, m), (m + 5, m + 7), (m + 20, m + 28), (m - 3, m + 2)]:
            block = pyr.maps[0][r : r + size, c : c + size]
            assert level[r, c] == block.max()


@pytest.mark.parametrize(
    "offset, levels, prior",
    [
        ((0.3, -0.2, 0.1), 4, None),
        ((-0.45, 0.35, -0.25), 5, None),
        ((0.1, 0.1, 0.0), 1, None),
        ((0.3, -0.2, 0.1), 4, (0.2, 0.1)),
        ((-0.45, 0.35, -0.25), 5, (0.3, math.inf)),
        ((0.1, 0.1, 0.0), 1, (0.05, 0.05)),
    ],
)
def test_the_search_returns_the_brute_force_best(room, offset, levels, prior):
    lf, score = room
    rng = np.random.default_rng(7)
    truth = np.array([3.5, 2.2, 0.7])
    points = scan_points(noisy_scan(truth, rng), BEAMS, RANGE_MAX)[::3]
    params = CorrelativeParams(window_xy_m=0.5, window_theta_rad=0.3, theta_step_rad=0.02, levels=levels)
    center = compose(truth, offset)
    found = search(score_pyramid(score, lf.geometry, params), points, center, params, prior=prior)
    assert found.score == pytest.approx(
        brute_force(score, lf.geometry, points, center, params, prior), abs=1e-9
    )
    if prior is None:
        assert np.hypot(*(found.pose[:2] - truth[:2])) < 0.1
        assert abs(found.pose[2] - truth[2]) < 0.03


@pytest.mark.parametrize("levels", [1, 4])
def test_excluding_the_best_returns_the_runner_up_elsewhere(room, levels):
    lf, score = room
    rng = np.random.default_rng(9)
    truth = np.array([3.5, 2.2, 0.7])
    points = scan_points(noisy_scan(truth, rng), BEAMS, RANGE_MAX)[::3]
    params = CorrelativeParams(window_xy_m=0.5, window_theta_rad=0.2, theta_step_rad=0.02, levels=levels)
    center = compose(truth, (0.1, -0.1, 0.05))
    pyramid = score_pyramid(score, lf.geometry, params)
    best = search(pyramid, points, center, params)
    exclude = (best.pose[:2], 0.22)  # 4.4 cells: no lattice position on its edge
    runner_up = search(pyramid, points, center, params, exclude=exclude)
    assert np.hypot(*(runner_up.pose[:2] - best.pose[:2])) > 0.22
    assert runner_up.score < best.score
    assert runner_up.score == pytest.approx(
        brute_force(score, lf.geometry, points, center, params, exclude=exclude), abs=1e-9
    )


@pytest.mark.parametrize("levels", [1, 2, 3, 5])
def test_the_blocks_split_level_by_level_tile_the_window_once(room, levels):
    lf, score = room
    params = CorrelativeParams(window_xy_m=0.35, window_theta_rad=0.04, theta_step_rad=0.02, levels=levels)
    scans = discrete_scans(score_pyramid(score, lf.geometry, params), np.ones((3, 2)), np.zeros(3), params)
    n_xy, headings = scans.window_cells, len(scans.thetas)
    assert n_xy == 7 and headings == 5
    blocks = top_candidates(scans, levels)
    for level in range(levels - 1, 0, -1):
        blocks = children(blocks, level, n_xy)
    cells = sorted(zip(blocks.heading.tolist(), blocks.dy.tolist(), blocks.dx.tolist(), strict=True))
    shifts = range(-n_xy, n_xy + 1)
    assert cells == [(a, dy, dx) for a in range(headings) for dy in shifts for dx in shifts]


def test_the_greedy_descent_ends_on_an_exact_score_no_better_than_the_search(room):
    lf, score = room
    rng = np.random.default_rng(5)
    truth = np.array([3.5, 2.2, 0.7])
    points = scan_points(noisy_scan(truth, rng), BEAMS, RANGE_MAX)[::3]
    params = CorrelativeParams(window_xy_m=0.5, window_theta_rad=0.2, theta_step_rad=0.02, levels=4)
    center = compose(truth, (0.3, -0.2, 0.1))
    pyramid = score_pyramid(score, lf.geometry, params)
    scoring = Scoring(pyramid, discrete_scans(pyramid, points, center, params), None, None)
    top = top_candidates(scoring.scans, params.levels)
    top_scores = scores(scoring, top, params.levels - 1)
    first, evaluated = greedy_descent(scoring, top, top_scores, params.levels)
    assert evaluated > 0 and top_scores.max() >= first.score  # a block's bound holds for its poses
    one = Candidates(np.array([first.heading]), np.array([first.dy]), np.array([first.dx]))
    assert scores(scoring, one, 0)[0] == first.score  # an exact score of a single pose
    found = search(pyramid, points, center, params)
    assert first.score / (255.0 * len(points)) <= found.score


def test_a_prior_keeps_a_corridor_scan_at_the_prediction():
    """Two long parallel walls: a scan of them fixes y and the heading but not x. Without a
    prior the search may return any x in its window; with one, the prediction's."""
    g = GridGeometry(0.05, 0.0, 0.0, 80, 200)  # 10 m x 4 m
    walls = np.ones(g.shape, bool)
    walls[[20, 60], :] = False  # walls at y = 1.0 m and 3.0 m
    from scipy.ndimage import distance_transform_edt

    score = score_map_from_distance(distance_transform_edt(walls) * g.resolution, 0.1)
    xs = np.arange(-2.0, 2.0, 0.05)
    points = np.concatenate(
        [np.column_stack([xs, np.full_like(xs, -0.975)]), np.column_stack([xs, np.full_like(xs, 1.025)])]
    )  # robot at y = 2 m
    params = CorrelativeParams(window_xy_m=0.6, window_theta_rad=0.1, theta_step_rad=0.01, levels=4)
    pyramid = score_pyramid(score, g, params)
    center = np.array([5.0, 2.1, 0.02])  # off in y and heading, right in x
    found = search(pyramid, points, center, params, prior=(0.2, math.inf))
    assert abs(found.pose[0] - 5.0) < 1e-9 and abs(found.pose[1] - 2.0) < 0.03 and abs(found.pose[2]) < 0.011
    unweighted = search(pyramid, points, center, params)
    assert abs(unweighted.pose[1] - 2.0) < 0.03 and unweighted.score >= found.score


def test_branch_and_bound_evaluates_far_fewer_poses_than_the_lattice(room):
    lf, score = room
    rng = np.random.default_rng(8)
    truth = np.array([2.0, 3.0, -0.4])
    points = scan_points(noisy_scan(truth, rng), BEAMS, RANGE_MAX)
    params = CorrelativeParams(window_xy_m=1.5, window_theta_rad=0.4, theta_step_rad=0.0087, levels=6)
    found = search(
        score_pyramid(score, lf.geometry, params), points, compose(truth, [1.0, -0.8, 0.3]), params
    )
    lattice = (2 * window_cells(lf.geometry, params) + 1) ** 2 * (2 * round(0.4 / 0.0087) + 1)
    assert np.hypot(*(found.pose[:2] - truth[:2])) < 0.08 and abs(found.pose[2] - truth[2]) < 0.02
    assert found.evaluated < lattice / 20


def test_a_pose_below_the_least_score_is_not_returned(room):
    lf, score = room
    params = CorrelativeParams(window_xy_m=0.3, window_theta_rad=0.1, levels=3)
    far_away = np.array([[40.0, 40.0], [41.0, 40.0], [40.0, 41.0]])  # lands outside the map
    center = np.array([4.0, 3.0, 0.0])
    found = search(score_pyramid(score, lf.geometry, params), far_away, center, params, min_score=0.2)
    assert found.score == 0.0
    np.testing.assert_array_equal(found.pose, center)


def test_bad_input_is_named(room):
    lf, score = room
    params = CorrelativeParams()
    with pytest.raises(ValueError, match="uint8"):
        score_pyramid(score.astype(np.float32), lf.geometry, params)
    with pytest.raises(ValueError, match="points"):
        search(score_pyramid(score, lf.geometry, params), np.zeros((4, 3)), [0, 0, 0], params)
    with pytest.raises(ValueError, match="levels"):
        CorrelativeParams(levels=0)
    with pytest.raises(ValueError, match="prior"):
        search(
            score_pyramid(score, lf.geometry, params), np.zeros((4, 2)), [0, 0, 0], params, prior=(0.0, 1.0)
        )
    with pytest.raises(ValueError, match="sigma"):
        score_map_from_distance(lf.distance, 0.0)
