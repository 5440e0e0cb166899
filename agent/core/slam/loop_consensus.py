"""Loop consensus: loop closures that agree with one another outvote the chain (pure numpy).

The pose graph's loop constraints carry a Huber loss, so one wrong loop pulls with a bounded
force. The same loss also lets a long, stiff chain of tracking constraints outvote right
loops: a heading error of a few degrees at one poorly matched scan turns everything after it
(intel, seed 1: 9 degrees at one scan, 1.3 m off 15 m later), and the loops that would undo
it stay violated at the solution.

``trusted_loops`` finds such loops: after a solve, the loop constraints violated by more
than ``min_sigmas`` (whitened residual norm) whose nodes lie close along the path, pairwise
*consistent*: for loops k and l (submap s -> node n), the motion from node n_k to node n_l
implied by the two loops (T_map_s_k * z_k to T_map_s_l * z_l) matches the motion the solved
chain has between the two nodes, within ``tolerance_m`` (+ ``tolerance_per_m`` per m of path
between them) and ``tolerance_rad``. A short stretch of the chain is accurate even when the
drift it carries since its last anchored node is large, so this test sees no drift. The
largest consistent group (a greedy clique) is trusted when it holds ``min_loops`` loops and
its submaps come from ``min_passes`` separate passes (indices at least ``pass_gap`` apart:
submaps i and i + 1 share nodes). One pass of a corridor can alias consistently: on
mit-csail five loops to three adjacent submaps all put their nodes 2.3 m along a corridor,
and trusting them raised its error from 0.034 to 0.045 m. Matches against maps built on
separate visits that agree are independent evidence.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from agent.core.slam.optimizer import Constraints, whitened_residuals
from protocol.params import Params, at_least, non_negative
from protocol.se2 import between, compose, wrap


@dataclass(frozen=True)
class ConsensusParams(Params):
    """When violated loops that agree are trusted (see the module docstring)."""

    # a loop violated by more than this (norm of its whitened residual) is a candidate
    min_sigmas: float = non_negative(10.0)
    min_loops: int = at_least(4, 2)  # a trusted group holds at least this many loops ...
    min_passes: int = at_least(2, 1)  # ... to submaps of at least this many separate passes
    pass_gap: int = at_least(3, 1)  # submaps this many indices apart belong to separate passes
    # two loops are compared when their nodes are this close along the path, m
    max_path_m: float = non_negative(30.0)
    # consistent: the implied and the chain's motion between the two nodes differ by at most
    # this, m ...
    tolerance_m: float = non_negative(0.1)
    tolerance_per_m: float = non_negative(0.01)  # ... plus this per m of path between them, m/m ...
    tolerance_rad: float = non_negative(0.035)  # ... and at most this in heading, rad


def _consistent_pairs(
    implied: np.ndarray, chain: np.ndarray, path_m: np.ndarray, params: ConsensusParams
) -> np.ndarray:
    """[m, m] bool: loops k and l agree (see the module docstring). ``implied`` [m, 3] the
    nodes' map poses the loops imply, ``chain`` [m, 3] their solved poses, ``path_m`` [m]
    the distance travelled at each node."""
    agree = np.zeros((len(implied), len(implied)), bool)
    for k in range(len(implied)):
        by_loops, by_chain = between(implied[k], implied), between(chain[k], chain)
        apart = np.abs(path_m - path_m[k])
        off = np.hypot(*(by_loops[:, :2] - by_chain[:, :2]).T)
        turn = np.abs(wrap(by_loops[:, 2] - by_chain[:, 2]))
        agree[k] = (
            (apart <= params.max_path_m)
            & (off <= params.tolerance_m + params.tolerance_per_m * apart)
            & (turn <= params.tolerance_rad)
        )
    return agree & agree.T


def _largest_clique(agree: np.ndarray) -> list[int]:
    """A large set of mutually agreeing members (greedy, from each of the best connected)."""
    degree = agree.sum(axis=1)
    order = np.argsort(-degree, kind="stable")
    best: list[int] = []
    for seed in order[:10]:
        clique = [int(seed)]
        for j in order:
            if j != seed and agree[j, clique].all():
                clique.append(int(j))
        if len(clique) > len(best):
            best = clique
    return best


def _passes(submaps: np.ndarray, gap: int) -> int:
    """How many separate passes the submap indices cover (runs with gaps under ``gap``)."""
    indices = np.unique(submaps)
    return 1 + int(np.count_nonzero(np.diff(indices) >= gap))


def trusted_loops(
    node_map: np.ndarray,
    submap_map: np.ndarray,
    node_travel_m: np.ndarray,
    constraints: Constraints,
    params: ConsensusParams,
) -> np.ndarray:
    """Indices into ``constraints`` of the loop constraints to trust (empty when no group
    qualifies). ``constraints`` in the SLAM graph's numbering (``pose_graph``: a node is its
    index, submap s is -1 - s; loops are the robust ones from a submap to a node);
    ``node_map`` [N, 3] and ``submap_map`` [S, 3] the solved poses, ``node_travel_m`` [N]."""
    candidate = np.flatnonzero(constraints.robust & (constraints.a < 0) & (constraints.b >= 0))
    if len(candidate) < params.min_loops:
        return np.zeros(0, np.int64)
    submap, node = -1 - constraints.a[candidate], constraints.b[candidate]
    poses = np.vstack([node_map, submap_map])
    n = len(node_map)
    loops = Constraints(
        n + submap,
        node,
        constraints.z[candidate],
        constraints.sqrt_info[candidate],
        constraints.robust[candidate],
    )
    violated = np.linalg.norm(whitened_residuals(poses, loops), axis=1) > params.min_sigmas
    if np.count_nonzero(violated) < params.min_loops:
        return np.zeros(0, np.int64)
    candidate, submap, node = candidate[violated], submap[violated], node[violated]
    implied = compose(submap_map[submap], constraints.z[candidate])
    group = _largest_clique(_consistent_pairs(implied, node_map[node], node_travel_m[node], params))
    if len(group) < params.min_loops or _passes(submap[group], params.pass_gap) < params.min_passes:
        return np.zeros(0, np.int64)
    return np.sort(candidate[group])
