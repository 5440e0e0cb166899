"""Loop consensus: right loops that agree across separate passes outvote a chain turned by a
heading error; loops of one pass, loops that disagree and loops barely violated are left to
the robust loss.

The scenario: a corridor along x driven east (pass A, nodes 0-39), a detour (40-99), west
back along the corridor (pass B, 100-139), and east again (pass C, 140-179), where tracking
makes a 9 degree heading error between two nodes. As in the SLAM, a submap starts every
``NEW_EVERY`` nodes and holds twice as many, so each node lies in two. Nodes of pass C after
the error are found in the submaps of passes A and B at their true relative poses.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from agent.core.slam.loop_consensus import ConsensusParams, trusted_loops
from agent.core.slam.pose_graph import GraphParams, first_graph, solved, with_loops, with_node, with_submap
from protocol.se2 import between, compose

STEP = 0.5  # m between nodes
NEW_EVERY = 20  # a submap starts every this many nodes and holds twice as many
GLITCH_NODE = 151  # tracking's increment into this node is turned ...
GLITCH_RAD = math.radians(9.0)  # ... by this much
NO_CONSENSUS = GraphParams(consensus=ConsensusParams(min_passes=99))


def true_poses() -> np.ndarray:
    east = [(STEP * i, 0.0, 0.0) for i in range(40)]  # nodes 0-39
    north = [(19.5, STEP * (i + 1), math.pi / 2) for i in range(30)]  # 40-69
    south = [(19.5, 15.0 - STEP * (i + 1), -math.pi / 2) for i in range(30)]  # 70-99
    west = [(19.5 - STEP * i, 0.0, math.pi) for i in range(40)]  # 100-139
    east_again = [(STEP * i, 0.0, 0.0) for i in range(40)]  # 140-179
    return np.array(east + north + south + west + east_again)


def tracked_poses(truth: np.ndarray) -> np.ndarray:
    """The local (tracking) poses: the true increments, one of them turned."""
    local = [truth[0]]
    for i in range(1, len(truth)):
        step = between(truth[i - 1], truth[i])
        if i == GLITCH_NODE:
            step = step + np.array([0.0, 0.0, GLITCH_RAD])
        local.append(compose(local[-1], step))
    return np.array(local)


def covering_submap(node: int) -> int:
    """The newest submap holding ``node``."""
    return node // NEW_EVERY


def corridor_graph(loop_nodes, to_a: bool, to_b: bool, params: GraphParams = GraphParams(), offsets=None):
    """The scenario's graph before its solve, with loops from ``loop_nodes`` to the pass A
    and / or pass B submap covering each node's place (their measurements moved by
    ``offsets``)."""
    truth = true_poses()
    local = tracked_poses(truth)
    empty = np.zeros((0, 2))
    graph = with_submap(first_graph(local[0], empty), local[0])
    for i in range(1, len(truth)):
        if i % NEW_EVERY == 0:
            graph = with_submap(graph, local[i])
        own = [s for s in (i // NEW_EVERY - 1, i // NEW_EVERY) if s >= 0]
        graph = with_node(graph, local[i], local[i], empty, [(s, local[NEW_EVERY * s]) for s in own], params)
    loops = []
    for node in loop_nodes:
        along = int(round(truth[node, 0] / STEP))  # the node's place: the along-th of 40
        for wanted, then in ((to_a, along), (to_b, 139 - along)):
            if wanted:
                submap = covering_submap(then)
                z = between(truth[NEW_EVERY * submap], truth[node])
                if offsets is not None:
                    z = z + offsets[len(loops)]
                loops.append((submap, node, z))
    return with_loops(graph, loops, params), truth, len(loops)


def end_error(graph, truth) -> float:
    """The largest position error (m) of the nodes after the glitch."""
    return float(np.max(np.hypot(*(graph.node_map[GLITCH_NODE:, :2] - truth[GLITCH_NODE:, :2]).T)))


LOOP_NODES = (166, 170, 174, 178)


def test_the_chain_outvotes_the_right_loops_without_consensus():
    graph, truth, _ = corridor_graph(LOOP_NODES, True, True, NO_CONSENSUS)
    assert end_error(solved(graph, NO_CONSENSUS), truth) > 0.5


def test_loops_agreeing_across_two_passes_are_trusted_and_undo_most_of_the_turn():
    graph, truth, count = corridor_graph(LOOP_NODES, True, True)
    result = solved(graph, GraphParams())
    untrusted = solved(corridor_graph(LOOP_NODES, True, True, NO_CONSENSUS)[0], NO_CONSENSUS)
    # the chain still resists (its tracking constraints claim 0.3 degrees), so not all of it
    assert end_error(result, truth) < 0.3 * end_error(untrusted, truth)
    loops = graph.constraints.robust
    assert np.count_nonzero(loops) == count and np.count_nonzero(result.constraints.robust) == 0


def test_loops_of_one_pass_are_not_trusted():
    graph, truth, _ = corridor_graph(LOOP_NODES, True, False)
    result = solved(graph, GraphParams())
    assert np.array_equal(result.constraints.robust, graph.constraints.robust)
    assert end_error(result, truth) > 0.5


def test_loops_that_disagree_are_not_trusted():
    rng = np.random.default_rng(3)
    offsets = np.column_stack([rng.uniform(-1.0, 1.0, (8, 2)), np.zeros(8)])
    graph, _, _ = corridor_graph(LOOP_NODES, True, True, offsets=offsets)
    result = solved(graph, GraphParams())
    assert np.array_equal(result.constraints.robust, graph.constraints.robust)


def test_trusted_loops_needs_the_group_violated_and_large_enough():
    graph, truth, count = corridor_graph(LOOP_NODES, True, True)
    c, travel = graph.constraints, graph.node_travel_m
    assert len(trusted_loops(truth, graph.submap_map, travel, c, ConsensusParams())) == 0  # they fit
    turned = graph.node_map  # the chain as tracked
    assert len(trusted_loops(turned, graph.submap_map, travel, c, ConsensusParams())) == count == 8
    assert len(trusted_loops(turned, graph.submap_map, travel, c, ConsensusParams(min_loops=9))) == 0


@pytest.mark.parametrize(
    "field, value",
    [("min_loops", 1), ("min_passes", 0), ("pass_gap", 0), ("min_sigmas", -1.0), ("tolerance_m", -0.1)],
)
def test_bad_params_are_named(field, value):
    with pytest.raises(ValueError, match=field):
        ConsensusParams(**{field: value})
