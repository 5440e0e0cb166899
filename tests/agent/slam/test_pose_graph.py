"""The SLAM's pose graph: what each step adds, when a solve is due, and what a solve does
(a loop constraint pulls nodes that tracking let drift back; node 0 stays put).

The scenario: a 4 m square driven once around, a node every 0.5 m (33 nodes, the last back
at the start), tracking turning each increment by ``BIAS_RAD`` too much; as in the SLAM, a
submap starts every ``NEW_EVERY`` nodes and holds twice as many.
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from agent.core.slam.pose_graph import (
    GraphParams,
    due,
    first_graph,
    solved,
    with_loops,
    with_node,
    with_submap,
)
from protocol.se2 import between, compose

STEP_M = 0.5  # between nodes
NEW_EVERY = 4  # a submap starts every this many nodes and holds twice as many
BIAS_RAD = 0.002  # tracking turns every increment by this much too far
NO_POINTS = np.zeros((0, 2))
PARAMS = GraphParams()


def square_truth() -> np.ndarray:
    """[33, 3] true poses: 8 steps along each side of a 4 m square, turning left at the corners."""
    poses = [np.zeros(3)]
    for _ in range(4):
        for k in range(8):
            poses.append(compose(poses[-1], [STEP_M, 0.0, math.pi / 2 if k == 7 else 0.0]))
    return np.array(poses)


def tracked(truth: np.ndarray, bias_rad: float) -> np.ndarray:
    """The local poses tracking gives: the true increments, each turned by ``bias_rad``."""
    local = [truth[0]]
    for i in range(1, len(truth)):
        local.append(compose(local[-1], between(truth[i - 1], truth[i]) + [0.0, 0.0, bias_rad]))
    return np.array(local)


def own_submaps(node: int) -> list[int]:
    newest = node // NEW_EVERY
    return [s for s in (newest - 1, newest) if s >= 0 and s * NEW_EVERY <= node < (s + 2) * NEW_EVERY]


def graph_of(local: np.ndarray, params: GraphParams = PARAMS):
    """The graph as the SLAM builds it, in a map frame still equal to the local one."""
    graph = with_submap(first_graph(local[0], NO_POINTS), local[0])
    for i in range(1, len(local)):
        if i % NEW_EVERY == 0:
            graph = with_submap(graph, local[i])
        in_submaps = [(s, local[NEW_EVERY * s]) for s in own_submaps(i)]
        graph = with_node(graph, local[i], local[i], NO_POINTS, in_submaps, params)
    return graph


def test_a_node_brings_its_chain_and_submap_constraints_and_its_travel():
    graph = with_submap(first_graph([1.0, 2.0, 0.0], NO_POINTS), [1.0, 2.0, 0.0])
    assert graph.nodes == 1 and graph.submap_map.shape == (1, 3) and list(graph.submap_last_loop) == [-1]
    step = with_node(graph, [4.0, 6.0, 0.5], [4.0, 6.0, 0.5], np.ones((3, 2)), [(0, [1.0, 2.0, 0.0])], PARAMS)
    assert step.nodes == 2 and len(step.node_points) == 2 and len(step.node_points[1]) == 3
    np.testing.assert_array_equal(step.node_travel_m, [0.0, 5.0])  # 3-4-5 m along the local frame
    constraints = step.constraints
    assert list(constraints.a) == [0, -1] and list(constraints.b) == [1, 1]  # from node 0, from submap 0
    assert not constraints.robust.any()
    np.testing.assert_allclose(constraints.z, [[3.0, 4.0, 0.5], [3.0, 4.0, 0.5]])
    np.testing.assert_allclose(constraints.sqrt_info[0], np.diag([1 / 0.02, 1 / 0.02, 1 / 0.005]))
    assert step.loops == step.pending_loops == 0 and graph.nodes == 1  # the old graph is unchanged
    with pytest.raises(ValueError):
        step.node_map[0, 0] = 9.0  # read-only: states share these arrays


def test_loops_are_robust_constraints_from_their_submap_and_wait_for_a_solve():
    graph = graph_of(tracked(square_truth(), 0.0))
    assert with_loops(graph, [], PARAMS) is graph
    looped = with_loops(graph, [(0, 32, np.zeros(3)), (1, 30, np.zeros(3)), (0, 31, np.zeros(3))], PARAMS)
    added = slice(len(graph.constraints.a), None)
    assert list(looped.constraints.a[added]) == [-1, -2, -1]  # submaps 0, 1, 0
    assert list(looped.constraints.b[added]) == [32, 30, 31]
    assert looped.constraints.robust[added].all()
    np.testing.assert_allclose(looped.constraints.sqrt_info[-1], np.diag([1 / 0.03, 1 / 0.03, 1 / 0.01]))
    assert looped.loops == looped.pending_loops == 3
    assert list(looped.submap_last_loop[:3]) == [32, 30, -1]  # the newest node per submap


def straight(nodes: int, step_m: float):
    """A graph of ``nodes`` nodes ``step_m`` apart along x, no submaps."""
    graph = first_graph(np.zeros(3), NO_POINTS)
    for i in range(1, nodes):
        pose = [i * step_m, 0.0, 0.0]
        graph = with_node(graph, pose, pose, NO_POINTS, [], PARAMS)
    return graph


def test_a_solve_is_due_with_waiting_loops_after_enough_nodes_and_travel():
    params = GraphParams(optimize_every_m=1.0, optimize_every_nodes=2, optimize_every_fraction=0.5)
    loop = [(0, 1, np.zeros(3))]

    def waiting(graph):
        return with_loops(with_submap(graph, np.zeros(3)), loop, params)

    assert not due(with_submap(straight(3, 0.5), np.zeros(3)), params)  # no loop waits
    assert due(waiting(straight(3, 0.5)), params)  # 2 nodes and 1.0 m since the solve at node 0
    assert not due(waiting(straight(2, 1.0)), params)  # 1.0 m, but only 1 node
    assert not due(waiting(straight(3, 0.49)), params)  # 2 nodes, but 0.98 m
    nine = waiting(straight(9, 0.5))  # the fraction asks for 0.5 * 9 = 4.5 nodes since the solve
    assert due(replace(nine, solved_at=3), params)  # 5 nodes, 2.5 m
    assert not due(replace(nine, solved_at=4), params)  # 4 nodes, 2.0 m
    assert not due(nine, replace(params, optimize_every_fraction=1.0))  # 8 nodes < 9
    assert not due(waiting(straight(30, 1.0)), replace(params, optimize_every_m=1e9))
    assert not due(solved(nine, params), params)  # the solve took the loop in


def test_a_loop_pulls_the_drifted_nodes_back_and_node_0_stays():
    truth = square_truth()
    graph = graph_of(tracked(truth, BIAS_RAD))
    before = np.hypot(*(graph.node_map[:, :2] - truth[:, :2]).T)
    assert before[-1] > 0.15  # the drift carried the last node away from the start
    # Without a loop the chain already agrees with every constraint: a solve leaves it.
    np.testing.assert_allclose(solved(graph, PARAMS).node_map, graph.node_map, atol=1e-9)

    loop = (0, graph.nodes - 1, between(truth[0], truth[-1]))  # the last node, found in submap 0
    looped = with_loops(graph, [loop], PARAMS)
    result = solved(looped, PARAMS)
    after = np.hypot(*(result.node_map[:, :2] - truth[:, :2]).T)
    assert after[-1] < 0.3 * before[-1] and after.mean() < 0.7 * before.mean()
    np.testing.assert_array_equal(result.node_map[0], graph.node_map[0])  # the map frame's anchor
    assert result.pending_loops == 0 and result.solved_at == graph.nodes - 1 and result.loops == 1
    assert result.node_local is looped.node_local  # tracking's poses are left as measured
    assert result.constraints.robust[-1]  # one loop alone is not trusted beyond its robust loss
    assert not result.node_map.flags.writeable and not result.submap_map.flags.writeable
