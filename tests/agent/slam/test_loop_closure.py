"""Loop closure: a scan is found in an older submap from a drifted guess, a scan of another
place is not, nor one that fits as well a door period along a corridor, the window grows
with travel, and the candidate rules (own and recent submaps, cooldown, radius)."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from agent.core.slam.loop_closure import LoopParams, find_in_submap, loop_candidates, search_window
from agent.core.slam.mapping import MappingParams, empty_grid, insert_scan
from agent.core.slam.matching.scan_matcher import MatchParams, scan_points
from agent.core.slam.pose_graph import GraphParams, first_graph, with_loops, with_submap
from agent.core.slam.submaps import Submap
from protocol.se2 import compose
from tests.harness.room import BEAMS, RANGE_MAX, noisy_scan, room_grid

PARAMS = LoopParams()


@pytest.fixture(scope="module")
def submap_grid():
    return room_grid(
        [(1.5, 1.5, 0.2), (3.0, 1.8, 0.9), (4.0, 3.5, 2.4), (6.5, 3.0, -2.8), (2.0, 3.0, -0.6)],
        np.random.default_rng(6),
    )


def test_a_revisit_is_found_from_a_drifted_guess(submap_grid):
    rng = np.random.default_rng(7)
    truth = np.array([3.6, 2.7, 1.7])
    points = scan_points(noisy_scan(truth, rng), BEAMS, RANGE_MAX)
    guess = compose(truth, [0.6, -0.5, 0.12])  # drift after ~20 m of travel
    match = find_in_submap(submap_grid, points, guess, 20.0, PARAMS, MatchParams())
    assert match is not None
    assert np.hypot(*(match.pose[:2] - truth[:2])) < 0.03 and abs(match.pose[2] - truth[2]) < 0.01
    assert match.score >= PARAMS.min_score and match.quality >= PARAMS.min_quality


def test_a_scan_of_another_place_is_not_accepted(submap_grid):
    rng = np.random.default_rng(8)
    corridor = np.array([(0, 0, 20, 0), (0, 1.6, 20, 1.6), (6, 0, 6, 0.4), (11, 1.2, 11, 1.6)], float)
    points = scan_points(noisy_scan([3.0, 0.8, 0.1], rng, corridor), BEAMS, RANGE_MAX)
    assert find_in_submap(submap_grid, points, [3.0, 3.0, 0.1], 30.0, PARAMS, MatchParams()) is None


def test_a_match_that_fits_as_well_elsewhere_is_ambiguous_and_not_accepted():
    # A corridor beyond the laser's reach at both ends, a door every 1.5 m on one side: a scan
    # fits its true place and the places a door period along about as well.
    rng = np.random.default_rng(10)
    doors = [(x, 0.0, x + 0.9, 0.0) for x in np.arange(0.0, 40.0, 1.5)]
    corridor = np.array([(0, 2.0, 40, 2.0)] + doors, float)
    grid = empty_grid(0.05, (20.0, 1.0), 12.0)
    for x in (14.0, 17.0, 20.0, 23.0, 26.0):
        pose = np.array([x, 1.0, 0.0])
        grid, _ = insert_scan(grid, pose, noisy_scan(pose, rng, corridor), BEAMS, RANGE_MAX, MappingParams())
    truth = np.array([20.4, 1.0, 0.0])
    points = scan_points(noisy_scan(truth, rng, corridor), BEAMS, RANGE_MAX)
    guess = compose(truth, [0.5, 0.05, 0.02])
    assert find_in_submap(grid, points, guess, 40.0, PARAMS, MatchParams()) is None
    alone = find_in_submap(grid, points, guess, 40.0, replace(PARAMS, max_runner_up_ratio=1.0), MatchParams())
    assert alone is not None  # it is the runner-up test that refuses it


def test_the_window_grows_with_travel_up_to_the_caps():
    near, far, huge = (search_window(d, PARAMS, 0.05) for d in (0.0, 20.0, 1e6))
    assert near.window_xy_m == PARAMS.window_xy_base_m
    assert near.window_xy_m < far.window_xy_m < huge.window_xy_m == PARAMS.search.window_xy_m
    assert huge.window_theta_rad == PARAMS.search.window_theta_rad
    assert near.levels <= far.levels <= PARAMS.search.levels


def line_graph(n_submaps=6, nodes_per=4):
    """Nodes every 1 m along x; submap s holds nodes [2s, 2s + nodes_per)."""
    node_map = np.array([[float(k), 0.0, 0.0] for k in range(2 * n_submaps + 2)])
    graph = replace(
        first_graph(np.zeros(3), np.zeros((0, 2))),
        node_local=node_map,
        node_map=node_map,
        node_travel_m=node_map[:, 0].copy(),
        node_points=tuple(np.zeros((0, 2)) for _ in node_map),
    )
    submaps = []
    for index in range(n_submaps):
        graph = with_submap(graph, node_map[2 * index])
        submaps.append(Submap(empty_grid(0.05, (0, 0), 1.0), node_map[2 * index], 2 * index, nodes_per))
    return graph, submaps


def test_candidates_skip_own_and_recent_submaps_and_far_ones_nearest_first():
    graph, submaps = line_graph()
    params = LoopParams(every_nodes=1, searches_per_node=10, radius_m=6.0, skip_recent_submaps=1)
    # Node 11 lies in submap 5 (nodes 10..13); submap 4 is its recent neighbour.
    found = loop_candidates(graph, submaps, 11, own=[5], full_nodes=4, params=params)
    assert found == [3, 2]  # centres at x 7.5, 5.5 m: 3.5, 5.5 m away; submap 1 is 7.5 m away
    assert (
        loop_candidates(
            graph,
            submaps,
            11,
            own=[5],
            full_nodes=4,
            params=LoopParams(every_nodes=2, searches_per_node=10, radius_m=6.0),
        )
        == []
    )


def test_a_submap_just_closed_against_waits_for_its_cooldown():
    graph, submaps = line_graph()
    graph = with_loops(graph, [(3, 10, np.zeros(3))], GraphParams())
    params = LoopParams(every_nodes=1, searches_per_node=10, radius_m=6.0, cooldown_nodes=3)
    assert 3 not in loop_candidates(graph, submaps, 11, own=[5], full_nodes=4, params=params)
    assert 3 in loop_candidates(graph, submaps, 13, own=[5], full_nodes=4, params=params)


def test_bad_params_are_named():
    with pytest.raises(ValueError, match="every_nodes"):
        LoopParams(every_nodes=0)
    with pytest.raises(ValueError, match="min_score"):
        LoopParams(min_score=2.0)
