"""Scan-to-submap tracking: predict a scan's pose from odometry, match it to the tracked
submap, recover when the match is poor (pure numpy).

Frames: everything here is in the robot's local frame (the submaps' frame); poses are
T_local_robot.

Prediction: from the last scan whose odometry had moved (the *anchor*), so odometry that
stalls (repeats its pose) and then catches up does not count the motion tracked meanwhile
twice. The prediction's standard deviations grow with the odometry increment.

Matching (``track``): Gauss-Newton on the submap's likelihood field with the small
correlative search of ``scan_matcher.match_scan``; when that search had to run or the result
still scores below ``wide_search_below_quality``, a wide branch-and-bound search
(``branch_and_bound.search``) around the prediction, whose window grows with the distance
driven since the last good match (a robot that lost track searches wider). The wide search
weighs positions by a Gaussian prior at the prediction (``wide_prior``): where the scan
leaves a direction open (a corridor, an open field), the pose stays where odometry put it
instead of sliding to the window's edge.
Quality is the inlier fraction of the endpoints that fall in *mapped* space: endpoints in
unknown space say nothing for or against a pose, and a robot entering new ground sees many.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np

from agent.core.slam.mapping import LogOddsGrid
from agent.core.slam.matching.branch_and_bound import (
    CorrelativeParams,
    score_map_from_distance,
    score_pyramid,
    search,
)
from agent.core.slam.matching.scan_matcher import LikelihoodField, MatchParams, match_scan, refine_pose
from protocol.grid import FREE_BELOW, OCC_ABOVE
from protocol.params import Params, at_least, fraction, nested, non_negative, positive
from protocol.se2 import between, compose, transform_points


@dataclass(frozen=True)
class TrackingParams(Params):
    """Tracking settings; ``matching`` and ``wide_search`` hold the matchers' own."""

    prior_sigma_xy_m: float = positive(0.01)  # std. dev. of the predicted position at zero motion, m
    prior_sigma_theta_rad: float = positive(0.005)  # std. dev. of the predicted heading at zero motion, rad
    # the prediction's std. devs. grow by this fraction of the odometry increment (m per m,
    # rad per rad) ...
    odom_error_fraction: float = non_negative(0.1)
    odom_heading_error_per_m: float = non_negative(0.07)  # ... and the heading's by this per m driven, rad/m
    # fewer endpoints (or mapped endpoints) than this: the pose follows odometry
    min_match_points: int = at_least(20, 1)
    # below this quality the match is rejected and the pose follows odometry
    min_match_quality: float = fraction(0.4)
    # a match at least this good may extend the map and ends a "lost" stretch
    good_match_quality: float = fraction(0.5)
    # a match scoring below this, or one for which the matcher's own small search ran (the
    # prediction looked wrong), gets the wide search
    wide_search_below_quality: float = fraction(0.8)
    # the wide search at no lost travel
    wide_search: CorrelativeParams = field(
        default_factory=lambda: CorrelativeParams(
            window_xy_m=0.5, window_theta_rad=0.4, theta_step_rad=0.0087, levels=4
        )
    )
    # the wide search weighs positions by a Gaussian prior at the prediction, this many times
    # the prediction's std. dev. (plus the lost window's growth); 0: none
    wide_search_prior_factor: float = non_negative(3.0)
    # ... and never tighter than this, m: the wide search runs when the prediction looked wrong
    wide_search_prior_min_m: float = positive(0.25)
    # the wide search's score falls as exp(-d^2 / 2 sigma^2) with the distance d to the nearest
    # obstacle, m
    wide_search_sigma_m: float = positive(0.1)
    # the wide search's half-width grows by this per m driven since the last good match, m/m ...
    lost_window_xy_per_m: float = non_negative(0.5)
    lost_window_xy_max_m: float = non_negative(2.0)  # ... up to this, m
    lost_window_theta_per_m: float = non_negative(0.2)  # its heading half-width grows by this, rad/m ...
    lost_window_theta_max_rad: float = non_negative(0.7)  # ... up to this, rad
    search_voxel_m: float = positive(0.1)  # endpoints the wide search scores: one per voxel, m
    # a scan whose match lies more than this many of the prediction's std. devs. from it (in
    # position or heading) does not anchor the next prediction, unless the scan before was
    # held back too; 0: every scan whose odometry moved anchors it
    anchor_gate_sigmas: float = non_negative(10.0)
    matching: MatchParams = nested(MatchParams)


@dataclass(frozen=True)
class Prediction:
    """``pose`` predicted T_local_robot; ``sigma`` its (xy m, theta rad) std. devs.;
    ``driven_m`` odometry distance since the anchor; ``live``: the odometry moved since
    the previous scan (so this scan becomes the new anchor)."""

    pose: np.ndarray
    sigma: tuple[float, float]
    driven_m: float
    live: bool


def predict(
    anchor_odom, anchor_local, previous_odom, previous_local, odom, params: TrackingParams
) -> Prediction:
    """The pose of a scan with odometry pose ``odom``, given the anchor (odometry and local
    poses of the last scan whose odometry moved) and the previous scan's (odometry, local)
    poses. Odometry that repeats the previous pose predicts no motion."""
    odom = np.asarray(odom, float)
    if not np.any(odom != np.asarray(previous_odom, float)):
        return Prediction(
            np.array(previous_local, float),
            (params.prior_sigma_xy_m, params.prior_sigma_theta_rad),
            0.0,
            False,
        )
    increment = between(anchor_odom, odom)
    driven = math.hypot(increment[0], increment[1])
    sigma = (
        params.prior_sigma_xy_m + params.odom_error_fraction * driven,
        params.prior_sigma_theta_rad
        + params.odom_error_fraction * abs(float(increment[2]))
        + params.odom_heading_error_per_m * driven,
    )
    return Prediction(compose(anchor_local, increment), sigma, driven, True)


def odometry_agrees(prediction: Prediction, T_local_robot, params: TrackingParams) -> bool:
    """The scan's pose ``T_local_robot`` lies within ``anchor_gate_sigmas`` of the
    prediction's std. devs. of it, in position and in heading (always, when the gate is 0).
    A scan that does not is a glitch of odometry or of the scan (real logs re-send stale
    messages under new stamps: intel replays a scan from 9 scans earlier mid-turn), and
    anchoring on it carries that glitch into the next prediction."""
    gate = params.anchor_gate_sigmas
    if gate == 0.0:
        return True
    innovation = between(prediction.pose, T_local_robot)
    return bool(
        math.hypot(innovation[0], innovation[1]) <= gate * prediction.sigma[0]
        and abs(float(innovation[2])) <= gate * prediction.sigma[1]
    )


def voxel_filtered(points: np.ndarray, voxel_m: float) -> np.ndarray:
    """The first point of ``points`` [n, 2] in each square voxel of side ``voxel_m`` (m), in
    their order."""
    if len(points) == 0:
        return points
    keys = np.floor(points / voxel_m).astype(np.int64)
    _, first = np.unique(keys[:, 0] * 4_000_037 + keys[:, 1], return_index=True)
    return points[np.sort(first)]


def overlap_quality(
    grid: LogOddsGrid, likelihood: LikelihoodField, points: np.ndarray, T_grid_robot, params: MatchParams
) -> tuple[float, int]:
    """(inlier fraction, mapped count) of endpoints ``points`` [n, 2] (robot frame, m) placed
    at ``T_grid_robot``: an endpoint is mapped when its cell is known (free or occupied) or
    it lies within ``inlier_distance_m`` of an obstacle (an inlier). ``likelihood`` is ``grid``'s
    likelihood field."""
    g = grid.geometry
    rows, cols = g.cell_of(transform_points(T_grid_robot, points))
    inside = g.inside(rows, cols)
    r, c = rows[inside], cols[inside]
    inlier = likelihood.distance[r, c] < params.inlier_distance_m
    cell = grid.logodds[r, c]
    mapped = int(np.count_nonzero(inlier | (cell <= FREE_BELOW) | (cell >= OCC_ABOVE)))
    return (float(np.count_nonzero(inlier)) / mapped if mapped else 0.0), mapped


@dataclass(frozen=True)
class Tracked:
    """``pose`` matched T_local_robot (None: rejected, follow the prediction); ``quality``
    and ``mapped`` of the best match (``overlap_quality``); ``searched`` correlative searches
    run."""

    pose: np.ndarray | None
    quality: float
    mapped: int
    searched: int


def wide_window(lost_travel_m: float, params: TrackingParams) -> CorrelativeParams:
    """The wide search's settings after ``lost_travel_m`` m without a good match."""
    base = params.wide_search
    return replace(
        base,
        window_xy_m=min(
            base.window_xy_m + params.lost_window_xy_per_m * lost_travel_m,
            max(params.lost_window_xy_max_m, base.window_xy_m),
        ),
        window_theta_rad=min(
            base.window_theta_rad + params.lost_window_theta_per_m * lost_travel_m,
            max(params.lost_window_theta_max_rad, base.window_theta_rad),
        ),
    )


def wide_prior(
    prediction: Prediction, lost_travel_m: float, params: TrackingParams
) -> tuple[float, float] | None:
    """The wide search's prior (sigma_xy m, sigma_theta rad) around ``prediction``: the
    prediction's position std. dev. times ``wide_search_prior_factor`` (at least
    ``wide_search_prior_min_m``), widened as the window is after ``lost_travel_m`` m without a
    good match; None when the factor is 0. The heading is left free (sigma_theta infinite):
    odometry's heading errors are heavy-tailed (a turn in place, a wheel slipping), and a scan
    pins its heading far better than its position along a corridor, which is what the prior
    is for."""
    factor = params.wide_search_prior_factor
    if factor == 0.0:
        return None
    sigma_xy_m = max(factor * prediction.sigma[0], params.wide_search_prior_min_m)
    return (sigma_xy_m + params.lost_window_xy_per_m * lost_travel_m, math.inf)


def track(
    grid: LogOddsGrid,
    likelihood: LikelihoodField,
    points: np.ndarray,
    prediction: Prediction,
    lost_travel_m: float,
    params: TrackingParams,
) -> Tracked:
    """Match endpoints ``points`` [n, 2] (robot frame, m) to the submap ``grid`` (whose field
    is ``likelihood``) around ``prediction``."""
    if len(points) < params.min_match_points:
        return Tracked(None, 0.0, 0, 0)
    match = match_scan(likelihood, points, prediction.pose, prediction.sigma, params.matching)
    pose, searched = match.pose, int(match.searched)
    quality, mapped = overlap_quality(grid, likelihood, points, pose, params.matching)
    if quality < params.wide_search_below_quality or match.searched:
        window = wide_window(lost_travel_m, params)
        pyramid = score_pyramid(
            score_map_from_distance(likelihood.distance, params.wide_search_sigma_m),
            likelihood.geometry,
            window,
        )
        found = search(
            pyramid,
            voxel_filtered(points, params.search_voxel_m),
            prediction.pose,
            window,
            prior=wide_prior(prediction, lost_travel_m, params),
        )
        if found.score > 0.0:
            # A weak prior at the prediction settles what the scan leaves ambiguous.
            refined = refine_pose(
                likelihood,
                points,
                found.pose,
                prediction.pose,
                (0.5 * window.window_xy_m, 0.5 * window.window_theta_rad),
                params.matching,
            )
            refined_quality, refined_mapped = overlap_quality(
                grid, likelihood, points, refined, params.matching
            )
            if refined_quality > quality:
                pose, quality, mapped = refined, refined_quality, refined_mapped
        searched += 1
    if quality < params.min_match_quality or mapped < params.min_match_points:
        return Tracked(None, quality, mapped, searched)
    return Tracked(pose, quality, mapped, searched)
