"""The SLAM's pose graph: scan nodes and submaps, their constraints, and its solution (pure).

Variables: every node's pose T_map_node and every submap's anchor pose T_map_submap.
Constraints (``optimizer.Constraints``, a node is its index, submap s is ``-1 - s``):

- consecutive nodes: the relative pose tracking measured between them (local frame);
- node in submap: the node's pose in each submap it was inserted into, as tracking put it;
- loop closure: a node found in an older submap by the search (robust: Huber loss).

Solving holds node 0 fixed (the map frame is the odometry frame at the first scan). After a
solve, a group of violated loops that agree with one another across separate passes
(``loop_consensus``) loses the robust loss for good, and the graph is solved again.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from agent.core.slam.loop_consensus import ConsensusParams, trusted_loops
from agent.core.slam.optimizer import Constraints, PoseGraphParams, concatenated, diagonal_sqrt_info, optimize
from protocol.params import Params, at_least, nested, non_negative, positive
from protocol.se2 import between


@dataclass(frozen=True)
class GraphParams(Params):
    """Constraint weights and when to solve; ``solver`` holds the optimiser's own."""

    # std of tracking's relative poses (node to node, node to submap), m
    node_sigma_xy_m: float = positive(0.02)
    node_sigma_theta_rad: float = positive(0.005)  # ... and in heading, rad
    loop_sigma_xy_m: float = positive(0.03)  # std of a loop-closure constraint, m
    loop_sigma_theta_rad: float = positive(0.01)  # ... and in heading, rad
    # with new loop constraints, solve once the robot has travelled this far since the last
    # solve, m ...
    optimize_every_m: float = non_negative(1.0)
    optimize_every_nodes: int = at_least(2, 1)  # ... and at least this many nodes ...
    # ... and this fraction of all nodes (a solve costs about linear time in the graph: this
    # bounds its amortised cost per node)
    optimize_every_fraction: float = non_negative(0.01)
    solver: PoseGraphParams = nested(PoseGraphParams)
    consensus: ConsensusParams = nested(ConsensusParams)  # when violated loops are trusted


def frozen(a) -> np.ndarray:
    """A read-only float64 copy of ``a`` (states share arrays, so none may be written)."""
    out = np.array(a, float)
    out.setflags(write=False)
    return out


@dataclass(frozen=True)
class SlamGraph:
    """``node_local`` [N, 3] T_local_node; ``node_map`` [N, 3] T_map_node; ``node_travel_m``
    [N] distance travelled at each node (m, local frame); ``node_points`` each node's
    endpoints kept for loop search (robot frame, m); ``submap_map`` [S, 3] T_map_submap;
    ``submap_last_loop`` [S] the last node with a loop constraint to each submap (-1: none);
    ``constraints``; ``loops`` accepted loop constraints; ``pending_loops`` those since the
    last solve; ``solved_at`` the newest node at the last solve."""

    node_local: np.ndarray
    node_map: np.ndarray
    node_travel_m: np.ndarray
    node_points: tuple[np.ndarray, ...]
    submap_map: np.ndarray
    submap_last_loop: np.ndarray
    constraints: Constraints
    loops: int = 0
    pending_loops: int = 0
    solved_at: int = 0

    @property
    def nodes(self) -> int:
        return len(self.node_local)


def _one(a: int, b: int, z, sigma_xy_m: float, sigma_theta_rad: float, robust: bool) -> Constraints:
    return Constraints(
        np.array([a]),
        np.array([b]),
        np.asarray(z, float).reshape(1, 3),
        diagonal_sqrt_info(sigma_xy_m, sigma_theta_rad),
        np.array([robust]),
    )


def first_graph(T_local_robot, points: np.ndarray) -> SlamGraph:
    """A graph of one node at ``T_local_robot`` (= T_map_robot: the frames start equal)."""
    none = Constraints(
        np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros((0, 3)), np.zeros((0, 3, 3)), np.zeros(0, bool)
    )
    pose = frozen([T_local_robot])
    return SlamGraph(
        node_local=pose,
        node_map=pose,
        node_travel_m=frozen([0.0]),
        node_points=(points,),
        submap_map=frozen(np.zeros((0, 3))),
        submap_last_loop=np.zeros(0, np.int64),
        constraints=none,
    )


def with_submap(graph: SlamGraph, T_map_submap) -> SlamGraph:
    """``graph`` with one more submap, anchored at ``T_map_submap``."""
    return replace(
        graph,
        submap_map=frozen(np.vstack([graph.submap_map.reshape(-1, 3), T_map_submap])),
        submap_last_loop=np.append(graph.submap_last_loop, -1),
    )


def with_node(
    graph: SlamGraph,
    T_local_robot,
    T_map_robot,
    points: np.ndarray,
    in_submaps: list[tuple[int, np.ndarray]],
    params: GraphParams,
) -> SlamGraph:
    """``graph`` with a new node: ``points`` its endpoints, ``in_submaps`` (submap index,
    anchor T_local_submap) of the submaps it was inserted into."""
    node = graph.nodes
    previous = graph.node_local[-1]
    new = [
        _one(
            node - 1,
            node,
            between(previous, T_local_robot),
            params.node_sigma_xy_m,
            params.node_sigma_theta_rad,
            False,
        )
    ]
    new += [
        _one(
            -1 - i,
            node,
            between(anchor, T_local_robot),
            params.node_sigma_xy_m,
            params.node_sigma_theta_rad,
            False,
        )
        for i, anchor in in_submaps
    ]
    travel_m = graph.node_travel_m[-1] + float(np.hypot(*between(previous, T_local_robot)[:2]))
    return replace(
        graph,
        node_local=frozen(np.vstack([graph.node_local, T_local_robot])),
        node_map=frozen(np.vstack([graph.node_map, T_map_robot])),
        node_travel_m=frozen(np.append(graph.node_travel_m, travel_m)),
        node_points=graph.node_points + (points,),
        constraints=concatenated(graph.constraints, *new),
    )


def with_loops(graph: SlamGraph, loops: list[tuple[int, int, np.ndarray]], params: GraphParams) -> SlamGraph:
    """``graph`` with loop constraints (submap index, node, measured T_submap_node)."""
    if not loops:
        return graph
    new = [
        _one(-1 - s, node, z, params.loop_sigma_xy_m, params.loop_sigma_theta_rad, True)
        for s, node, z in loops
    ]
    last = graph.submap_last_loop.copy()
    for s, node, _ in loops:
        last[s] = max(last[s], node)
    return replace(
        graph,
        submap_last_loop=last,
        constraints=concatenated(graph.constraints, *new),
        loops=graph.loops + len(loops),
        pending_loops=graph.pending_loops + len(loops),
    )


def due(graph: SlamGraph, params: GraphParams) -> bool:
    """New loop constraints wait and the last solve is old enough (``GraphParams``)."""
    wait = max(params.optimize_every_nodes, params.optimize_every_fraction * graph.nodes)
    travelled_m = graph.node_travel_m[-1] - graph.node_travel_m[graph.solved_at]
    return (
        graph.pending_loops > 0
        and graph.nodes - 1 - graph.solved_at >= wait
        and travelled_m >= params.optimize_every_m
    )


def solved(graph: SlamGraph, params: GraphParams) -> SlamGraph:
    """``graph`` with every pose optimised (node 0 fixed), the loops ``trusted_loops`` picks
    at that solution made non-robust and the graph solved again."""
    n = graph.nodes

    def index(k):
        return np.where(k >= 0, k, n - 1 - k)  # submap s (k = -1 - s) -> n + s

    def optimized(poses, constraints: Constraints) -> np.ndarray:
        numbered = replace(constraints, a=index(constraints.a), b=index(constraints.b))
        return optimize(poses, numbered, 0, params.solver)

    constraints = graph.constraints
    out = optimized(np.vstack([graph.node_map, graph.submap_map.reshape(-1, 3)]), constraints)
    trusted = trusted_loops(out[:n], out[n:], graph.node_travel_m, constraints, params.consensus)
    if len(trusted):
        robust = constraints.robust.copy()
        robust[trusted] = False
        constraints = replace(constraints, robust=robust)
        out = optimized(out, constraints)
    return replace(
        graph,
        node_map=frozen(out[:n]),
        submap_map=frozen(out[n:]),
        constraints=constraints,
        pending_loops=0,
        solved_at=n - 1,
    )
