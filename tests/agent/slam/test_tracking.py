"""Tracking: the odometry prediction (stalls are not counted twice), the mapped-space
quality, the voxel filter, and recovery of a turn the odometry missed by the wide search."""

from __future__ import annotations

import math

import numpy as np
import pytest

from agent.core.slam.mapping import LogOddsGrid
from agent.core.slam.matching.scan_matcher import MatchParams, field_from_grid, scan_points
from agent.core.slam.tracking import (
    Prediction,
    TrackingParams,
    odometry_agrees,
    overlap_quality,
    predict,
    track,
    voxel_filtered,
    wide_prior,
    wide_window,
)
from protocol.grid import GridGeometry
from protocol.se2 import between, compose
from tests.harness.room import BEAMS, RANGE_MAX, noisy_scan, room_grid
from worldsim.lidar import cast_rays

PARAMS = TrackingParams()


@pytest.fixture(scope="module")
def room():
    grid = room_grid(
        [(2.0, 2.0, 0.0), (2.5, 2.2, 0.8), (3.0, 2.5, 1.6), (4.0, 3.5, 2.5), (6.5, 2.0, -2.5)],
        np.random.default_rng(4),
    )
    return grid, field_from_grid(grid, PARAMS.matching)


def test_prediction_follows_the_odometry_increment_from_the_anchor():
    anchor_odom, anchor_local = np.array([1.0, 1.0, 0.5]), np.array([-2.0, 0.0, 0.1])
    odom = compose(anchor_odom, [0.3, 0.1, 0.2])
    p = predict(anchor_odom, anchor_local, anchor_odom, anchor_local, odom, PARAMS)
    np.testing.assert_allclose(between(anchor_local, p.pose), [0.3, 0.1, 0.2], atol=1e-12)
    assert p.live and p.driven_m == pytest.approx(math.hypot(0.3, 0.1))
    assert p.sigma[0] > PARAMS.prior_sigma_xy_m and p.sigma[1] > PARAMS.prior_sigma_theta_rad


def test_stalled_odometry_predicts_no_motion_and_its_catch_up_is_not_counted_twice():
    # Odometry stops updating for two scans while tracking sees the robot turn 0.3 rad per
    # scan; then it catches up at once. The catch-up counts from the anchor, not from the
    # last tracked pose.
    anchor_odom, anchor_local = np.zeros(3), np.zeros(3)
    tracked = np.array([0.0, 0.0, 0.6])  # what tracking found during the stall
    stalled = predict(anchor_odom, anchor_local, anchor_odom, tracked, anchor_odom, PARAMS)
    assert not stalled.live and stalled.driven_m == 0.0
    np.testing.assert_allclose(stalled.pose, tracked)
    caught_up = predict(anchor_odom, anchor_local, anchor_odom, tracked, [0.0, 0.0, 0.9], PARAMS)
    assert caught_up.live
    np.testing.assert_allclose(caught_up.pose, [0.0, 0.0, 0.9], atol=1e-12)  # not 0.6 + 0.9


def test_endpoints_in_unknown_space_do_not_count_against_a_pose():
    g = GridGeometry(0.1, 0.0, 0.0, 20, 20)
    logodds = np.zeros(g.shape, np.float32)
    logodds[:, 10] = 3.0  # a wall at x in [1.0, 1.1)
    logodds[:, :10] = -1.0  # free space in front of it
    grid = LogOddsGrid(g, logodds)
    likelihood = field_from_grid(grid, MatchParams())
    on_wall = np.array([[1.05, y] for y in np.linspace(0.2, 1.8, 9)])
    in_front = np.array([[0.5, 1.0], [0.3, 1.2]])  # known free: contradicts the pose
    beyond = np.array([[1.6, 1.0], [1.8, 0.5], [1.9, 1.5]])  # unknown: no evidence
    q, mapped = overlap_quality(
        grid, likelihood, np.vstack([on_wall, beyond]), [0.0, 0.0, 0.0], MatchParams()
    )
    assert (q, mapped) == (1.0, 9)
    q, mapped = overlap_quality(
        grid, likelihood, np.vstack([on_wall, in_front]), [0.0, 0.0, 0.0], MatchParams()
    )
    assert mapped == 11 and q == pytest.approx(9 / 11)


def test_a_match_agrees_with_odometry_within_the_gate_in_position_and_heading():
    prediction = Prediction(np.array([1.0, 2.0, 0.5]), (0.02, 0.01), 0.1, True)
    gate = PARAMS.anchor_gate_sigmas
    assert odometry_agrees(prediction, compose(prediction.pose, [0.9 * gate * 0.02, 0.0, 0.0]), PARAMS)
    assert odometry_agrees(prediction, compose(prediction.pose, [0.0, 0.0, -0.9 * gate * 0.01]), PARAMS)
    assert not odometry_agrees(prediction, compose(prediction.pose, [0.0, 1.1 * gate * 0.02, 0.0]), PARAMS)
    assert not odometry_agrees(prediction, compose(prediction.pose, [0.0, 0.0, 1.1 * gate * 0.01]), PARAMS)
    off = TrackingParams(anchor_gate_sigmas=0.0)
    assert odometry_agrees(prediction, compose(prediction.pose, [3.0, 0.0, 2.0]), off)


def test_the_voxel_filter_keeps_the_first_point_per_voxel_in_order():
    pts = np.array([[0.01, 0.01], [0.05, 0.02], [0.31, 0.0], [0.02, 0.09], [-0.05, 0.0], [0.33, 0.05]])
    np.testing.assert_array_equal(voxel_filtered(pts, 0.1), pts[[0, 2, 4]])
    assert voxel_filtered(np.zeros((0, 2)), 0.1).shape == (0, 2)


def test_a_turn_the_odometry_missed_is_recovered_by_the_wide_search(room):
    grid, likelihood = room
    rng = np.random.default_rng(5)
    truth = np.array([3.2, 2.6, 0.9])
    points = scan_points(noisy_scan(truth, rng), BEAMS, RANGE_MAX)
    wrong = compose(truth, [0.25, -0.15, -0.3])  # 17 degrees off, a tight prior around it
    result = track(grid, likelihood, points, Prediction(wrong, (0.02, 0.01), 0.2, True), 0.0, PARAMS)
    assert result.pose is not None and result.searched >= 1
    assert np.hypot(*(result.pose[:2] - truth[:2])) < 0.03
    assert abs(result.pose[2] - truth[2]) < 0.01
    assert result.quality > 0.9


def test_a_scan_of_another_place_is_rejected(room):
    grid, likelihood = room
    other = np.array([(0, 0, 3, 0), (3, 0, 3, 1), (0, 2, 10, 2)], float)  # a different room
    ranges = np.minimum(cast_rays([1.0, 1.0, 0.0], BEAMS, RANGE_MAX, other), RANGE_MAX)
    points = scan_points(ranges, BEAMS, RANGE_MAX)
    result = track(
        grid, likelihood, points, Prediction(np.array([4.0, 3.0, 0.0]), (0.02, 0.01), 0.1, True), 0.0, PARAMS
    )
    assert result.pose is None


def test_the_wide_window_grows_with_lost_travel_up_to_its_caps():
    assert wide_window(0.0, PARAMS) == PARAMS.wide_search
    grown = wide_window(1.0, PARAMS)
    assert grown.window_xy_m > PARAMS.wide_search.window_xy_m
    capped = wide_window(1e6, PARAMS)
    assert (capped.window_xy_m, capped.window_theta_rad) == (
        PARAMS.lost_window_xy_max_m,
        PARAMS.lost_window_theta_max_rad,
    )


def test_the_wide_search_prior_follows_the_prediction_and_lost_travel():
    confident = Prediction(np.zeros(3), (0.01, 0.005), 0.0, True)
    uncertain = Prediction(np.zeros(3), (0.15, 0.05), 1.4, True)
    assert wide_prior(confident, 0.0, PARAMS) == (PARAMS.wide_search_prior_min_m, math.inf)  # the floor
    sigma_xy, sigma_theta = wide_prior(uncertain, 0.0, PARAMS)
    assert sigma_xy == pytest.approx(PARAMS.wide_search_prior_factor * 0.15) and sigma_theta == math.inf
    assert wide_prior(uncertain, 2.0, PARAMS)[0] == pytest.approx(
        sigma_xy + 2.0 * PARAMS.lost_window_xy_per_m
    )
    assert wide_prior(uncertain, 0.0, TrackingParams(wide_search_prior_factor=0.0)) is None


def test_bad_params_are_named():
    with pytest.raises(ValueError, match="min_match_quality"):
        TrackingParams(min_match_quality=1.5)
    with pytest.raises(ValueError, match="prior_sigma_xy_m"):
        TrackingParams(prior_sigma_xy_m=0.0)
    with pytest.raises(ValueError, match="wide_search_prior_factor"):
        TrackingParams(wide_search_prior_factor=-1.0)
