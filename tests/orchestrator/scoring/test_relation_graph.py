"""A reference trajectory from relations alone, and the truth of segment placements and merges
taken from the relations between two robots' segments."""

import math

import numpy as np
import pytest

from orchestrator.replay_truth import cross_poses, merge_error, pair_truth
from orchestrator.scoring.relation_graph import reference_from_relations
from orchestrator.scoring.relations import KIND_FILE, LookupParams, Relations
from orchestrator.scoring.trajectory import align_se2
from protocol.se2 import between, compose, inverse, transform_points


def _loop(n: int) -> np.ndarray:
    """Poses [n, 3] around a 10 m x 6 m rectangle-ish loop, twice."""
    s = np.linspace(0.0, 4.0 * math.pi, n)
    xy = np.column_stack([5.0 * np.cos(s), 3.0 * np.sin(s)])
    heading = np.arctan2(3.0 * np.cos(s), -5.0 * np.sin(s))
    return np.column_stack([xy, heading])


def _relations(t_s, poses, pairs, rng=None, noise=(0.0, 0.0)) -> Relations:
    first, second = np.array(pairs).T
    T = between(poses[first], poses[second])
    if rng is not None:
        T = T + rng.normal(0.0, 1.0, T.shape) * [noise[0], noise[0], noise[1]]
    return Relations(t_s[first], t_s[second], T, np.full(len(first), KIND_FILE, np.int8), "test")


def _worst_after_fit(solved_xy, true_xy) -> float:
    placed = transform_points(align_se2(solved_xy, true_xy), solved_xy)
    return float(np.max(np.hypot(*(placed - true_xy).T)))


def test_the_solved_graph_is_the_trajectory_up_to_one_rigid_motion():
    poses = _loop(200)
    t_s = 100.0 + np.arange(200) * 0.5
    chain = [(i, i + 1) for i in range(199)]
    loops = [(i, i + 100) for i in range(0, 100, 7)]
    noise = (0.005, 0.002)  # m, rad per relation
    solved = reference_from_relations(_relations(t_s, poses, chain + loops, np.random.default_rng(3), noise))
    assert solved.dropped_stamps == 0 and len(solved.t_s) == 200
    np.testing.assert_array_equal(solved.t_s, t_s)
    assert solved.residual_trans_mean_m < 0.01 and solved.residual_rot_max_deg < 1.0
    chained = reference_from_relations(_relations(t_s, poses, chain, np.random.default_rng(3), noise))
    # the loop relations pin what the chain alone lets drift
    assert _worst_after_fit(solved.poses[:, :2], poses[:, :2]) < 0.05
    assert _worst_after_fit(chained.poses[:, :2], poses[:, :2]) > 2 * _worst_after_fit(
        solved.poses[:, :2], poses[:, :2]
    )


def test_exact_relations_solve_exactly_even_from_a_noisy_spanning_tree():
    poses = _loop(60)
    t_s = np.arange(60.0)
    pairs = [(i, i + 1) for i in range(59)] + [(0, 30), (10, 40), (59, 29)]
    solved = reference_from_relations(_relations(t_s, poses, pairs))
    assert solved.residual_trans_max_m < 1e-8 and solved.residual_rot_max_deg < 1e-6
    np.testing.assert_allclose(between(solved.poses[0], solved.poses), between(poses[0], poses), atol=1e-8)


def test_stamps_unrelated_to_the_largest_component_are_dropped():
    poses = _loop(40)
    t_s = np.arange(40.0)
    pairs = [(i, i + 1) for i in range(29)] + [(32, 33), (33, 34)]  # 30, 31, 35..39 unrelated
    solved = reference_from_relations(_relations(t_s, poses, pairs))
    assert len(solved.t_s) == 30 and solved.dropped_stamps == 3
    np.testing.assert_array_equal(solved.t_s, t_s[:30])


def _two_robots(T_world_map2, n=120):
    """The loop's first and second halves as two robots, each estimate exact in its own map
    frame (robot 1's map frame = the world), and relations within and between them."""
    poses = _loop(n)
    t_s = np.arange(float(n))
    half = n // 2
    estimates = {
        "r1": (t_s[:half], poses[:half]),
        "r2": (t_s[half:], compose(inverse(T_world_map2)[None, :], poses[half:])),
    }
    pairs = [(i, i + 1) for i in range(n - 1)] + [(i, i + half) for i in range(0, half, 5)]
    return estimates, _relations(t_s, poses, pairs)


def test_relations_between_two_segments_place_one_map_frame_in_the_other():
    T_world_map2 = np.array([3.0, -2.0, 0.7])
    estimates, relations = _two_robots(T_world_map2)
    found = cross_poses(relations, estimates, LookupParams())
    assert len(found["r1", "r2"][0]) == 13  # 12 loop relations and the one across the cut
    truth = pair_truth(*found["r1", "r2"])
    np.testing.assert_allclose(truth.T_a_b, T_world_map2, atol=1e-9)
    assert truth.relations == 13 and truth.rmse_m < 1e-9
    np.testing.assert_allclose(pair_truth(*found["r2", "r1"]).T_a_b, inverse(T_world_map2), atol=1e-9)
    apart = {"r1": estimates["r1"], "r2": (estimates["r2"][0] + 1000.0, estimates["r2"][1])}
    assert pair_truth(*cross_poses(relations, apart, LookupParams())["r1", "r2"]) is None


def test_a_merge_is_scored_where_the_two_maps_meet():
    T_world_map2 = np.array([3.0, -2.0, 0.7])
    estimates, relations = _two_robots(T_world_map2)
    truth = pair_truth(*cross_poses(relations, estimates, LookupParams())["r1", "r2"])
    assert merge_error(truth, T_world_map2) == pytest.approx((0.0, 0.0), abs=1e-9)
    assert merge_error(truth, T_world_map2 + [0.1, 0.0, 0.0]) == pytest.approx((0.1, 0.0), abs=1e-9)
    # turned about b's origin: at the maps' meeting place the turn's lever arm shows
    turn = math.radians(0.5)
    e_m, e_rad = merge_error(truth, T_world_map2 + [0.0, 0.0, turn])
    assert e_rad == pytest.approx(turn)
    assert e_m == pytest.approx(2.0 * np.hypot(*truth.centroid_b) * math.sin(turn / 2.0))
