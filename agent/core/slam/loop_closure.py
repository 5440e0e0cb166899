"""Loop closure: find a new scan node in older, finished submaps (pure numpy).

Which submaps (``loop_candidates``): at every ``every_nodes``-th node, the finished submaps
whose centre (mean of their nodes' map positions) lies within ``radius_m`` of the node,
other than the node's own submaps and the ``skip_recent_submaps`` before them (tracking
links those already), and not given a loop constraint in the last ``cooldown_nodes`` nodes
(one pass through a place needs few); the ``searches_per_node`` nearest.

How (``find_in_submap``): a branch-and-bound search (``branch_and_bound.search``) of the node's
endpoints in the submap, around the pose the graph predicts, in a window that grows with
the distance travelled between the submap and the node (the drift the graph could not have
corrected yet), up to a cap. A match is accepted only if its score reaches ``min_score``,
no match farther than ``distinct_m`` from it in the window scores ``max_runner_up_ratio``
of it (a scan that fits about as well elsewhere, as along a corridor of evenly spaced
doors, says nothing about which place it is), and, after Gauss-Newton refinement on the
submap's likelihood field, at least ``min_quality`` of the endpoints lie on the submap's
obstacles.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field, replace

import numpy as np

from agent.core.slam.mapping import LogOddsGrid
from agent.core.slam.matching.branch_and_bound import (
    CorrelativeParams,
    score_map_from_distance,
    score_pyramid,
    search,
)
from agent.core.slam.matching.scan_matcher import MatchParams, field_from_grid, match_quality, refine_pose
from agent.core.slam.pose_graph import SlamGraph
from agent.core.slam.submaps import Submap
from protocol.params import Params, at_least, fraction, non_negative, positive
from protocol.se2 import between, compose


@dataclass(frozen=True)
class LoopParams(Params):
    """Loop-closure settings."""

    every_nodes: int = at_least(3, 1)  # search at every this many nodes
    searches_per_node: int = non_negative(2)  # at most this many submaps searched then
    radius_m: float = non_negative(8.0)  # submaps whose centre lies this close to the node, m
    skip_recent_submaps: int = non_negative(1)  # finished submaps this recent are not searched
    # a submap with a loop constraint this few nodes ago is not searched again
    cooldown_nodes: int = non_negative(6)
    # branch and bound (its windows are the caps)
    search: CorrelativeParams = field(
        default_factory=lambda: CorrelativeParams(
            window_xy_m=3.0, window_theta_rad=0.35, theta_step_rad=0.0087, levels=6
        )
    )
    window_xy_base_m: float = non_negative(0.5)  # search half-width at no travel, m
    window_xy_per_m: float = non_negative(0.05)  # ... plus this per m travelled since the submap, m/m
    window_theta_base_rad: float = non_negative(0.1)  # heading half-width at no travel, rad
    window_theta_per_m: float = non_negative(0.005)  # ... plus this per m travelled, rad/m
    # score falls as exp(-d^2 / 2 sigma^2) with the distance to the nearest obstacle, m
    score_sigma_m: float = positive(0.1)
    min_score: float = fraction(0.55)  # least branch-and-bound score
    min_quality: float = fraction(0.6)  # least inlier fraction after refinement
    distinct_m: float = non_negative(0.5)  # a runner-up match lies farther than this from the best, m
    # ambiguous (rejected) when the runner-up scores at least this fraction of the best (1: no test)
    max_runner_up_ratio: float = fraction(0.9)
    refine_sigma_xy_m: float = positive(0.1)  # prior std of the refinement around the match, m
    refine_sigma_theta_rad: float = positive(0.05)  # prior std of the refinement in heading, rad


@dataclass(frozen=True)
class LoopMatch:
    """``pose``: the scan's pose in the submap grid's frame; ``score`` (branch and bound)
    and ``quality`` (inlier fraction) of the match; ``evaluated``: search cost."""

    pose: np.ndarray
    score: float
    quality: float
    evaluated: int


def search_window(travelled_m: float, params: LoopParams, resolution_m: float) -> CorrelativeParams:
    """The branch-and-bound settings for a scan ``travelled_m`` (m) after the submap: the
    window grows with the travel up to the caps, with just enough levels for it."""
    cap = params.search
    xy = min(cap.window_xy_m, params.window_xy_base_m + params.window_xy_per_m * travelled_m)
    theta = min(cap.window_theta_rad, params.window_theta_base_rad + params.window_theta_per_m * travelled_m)
    levels = min(cap.levels, max(1, math.ceil(math.log2(max(2.0 * xy / resolution_m, 1.0))) - 1))
    return replace(cap, window_xy_m=xy, window_theta_rad=theta, levels=levels)


def find_in_submap(
    grid: LogOddsGrid,
    points: np.ndarray,
    T_guess,
    travelled_m: float,
    params: LoopParams,
    matching: MatchParams,
) -> LoopMatch | None:
    """Match endpoints ``points`` [n, 2] (robot frame, m) in submap ``grid`` around
    ``T_guess`` (the scan's predicted pose in the grid's frame). None when not verified."""
    window = search_window(travelled_m, params, grid.geometry.resolution)
    likelihood = field_from_grid(grid, matching)
    pyramid = score_pyramid(
        score_map_from_distance(likelihood.distance, params.score_sigma_m), likelihood.geometry, window
    )
    found = search(pyramid, points, T_guess, window, params.min_score)
    if found.score < params.min_score:
        return None
    evaluated = found.evaluated
    if params.max_runner_up_ratio < 1.0:
        bar = params.max_runner_up_ratio * found.score
        runner_up = search(pyramid, points, T_guess, window, bar, exclude=(found.pose[:2], params.distinct_m))
        evaluated += runner_up.evaluated
        if runner_up.score >= bar:
            return None
    pose = refine_pose(
        likelihood,
        points,
        found.pose,
        found.pose,
        (params.refine_sigma_xy_m, params.refine_sigma_theta_rad),
        matching,
    )
    quality = match_quality(likelihood, points, pose, matching)
    if quality < params.min_quality:
        return None
    return LoopMatch(pose, found.score, quality, evaluated)


def loop_candidates(
    graph: SlamGraph,
    submaps: Sequence[Submap],
    node: int,
    own: Sequence[int],
    full_nodes: int,
    params: LoopParams,
) -> list[int]:
    """The submaps to search for ``node`` (see the module docstring); ``own`` the node's
    submaps, ``full_nodes`` the node count of a finished submap."""
    if node % params.every_nodes or params.searches_per_node == 0:
        return []
    here = graph.node_map[node, :2]
    found = []
    for i, submap in enumerate(submaps):
        if submap.nodes < full_nodes or i >= min(own) - params.skip_recent_submaps:
            continue
        if graph.submap_last_loop[i] >= 0 and node - graph.submap_last_loop[i] < params.cooldown_nodes:
            continue
        centre = graph.node_map[submap.first_node : submap.first_node + submap.nodes, :2].mean(axis=0)
        distance = float(np.hypot(*(centre - here)))
        if distance <= params.radius_m:
            found.append((distance, i))
    return [i for _, i in sorted(found)[: params.searches_per_node]]


def closed_loops(
    graph: SlamGraph,
    submaps: Sequence[Submap],
    node: int,
    own: Sequence[int],
    full_nodes: int,
    params: LoopParams,
    matching: MatchParams,
) -> list[tuple[int, int, np.ndarray]]:
    """Verified loop constraints (submap index, node, measured T_submap_node) of ``node``."""
    out = []
    for i in loop_candidates(graph, submaps, node, own, full_nodes, params):
        submap = submaps[i]
        guess = compose(submap.anchor, between(graph.submap_map[i], graph.node_map[node]))  # grid frame
        travelled_m = float(graph.node_travel_m[node] - graph.node_travel_m[submap.first_node])
        match = find_in_submap(submap.grid, graph.node_points[node], guess, travelled_m, params, matching)
        if match is not None:
            out.append((i, node, between(submap.anchor, match.pose)))
    return out
