"""A reference trajectory from a relations file alone: the relations' pose graph, solved.

A benchmark that publishes relations (Kuemmerle et al. 2009) but no trajectory still fixes
where every relation's scan was, up to one rigid motion of the whole, wherever its relations
form a connected graph: the stamps are the nodes, each relation T_1_2 an edge, and the
least-squares solution of that graph (Gauss-Newton on the SE(2) pose-graph error
e = [R_1^T (t_2 - t_1) - t_12, wrap(theta_2 - theta_1 - theta_12)], unit weights in m and rad,
the first stamp held fixed) is a reference trajectory at those stamps. Only the largest
connected component is kept: a component without a relation to it floats, its placement
unknown (intel: 45 of 1791 stamps in three small islands).

What it can certify: where its loop relations tie distant stamps, the relative placement of
any two stamps to about the relations' own residuals after the solve (``residual_*``: a
relations file that contradicts itself shows there); what it cannot: stamps outside the
largest component, and the stiffness of a long chain without loops (its drift is only as
small as the chain's relations are exact).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import breadth_first_order, connected_components
from scipy.sparse.linalg import spsolve

from orchestrator.scoring.relations import Relations, relation_residuals
from protocol.params import Params, at_least, positive
from protocol.se2 import compose, inverse, wrap


@dataclass(frozen=True)
class RelationGraphParams(Params):
    iterations: int = at_least(20, 1)  # Gauss-Newton steps at most
    step_tolerance: float = positive(1e-10)  # stop once no pose moves more than this (m or rad)


@dataclass(frozen=True)
class RelationReference:
    """Poses [n, 3] T_ref_robot at stamps ``t_s`` [n] (s, increasing) of the largest connected
    component of a relations graph; ``dropped_stamps``: stamps outside it; ``residual_*``: the
    relations' errors (m, deg) against the solution, over the relations inside the component."""

    t_s: np.ndarray
    poses: np.ndarray
    dropped_stamps: int
    residual_trans_mean_m: float
    residual_trans_max_m: float
    residual_rot_mean_deg: float
    residual_rot_max_deg: float


def _spanning_tree_poses(n: int, first: np.ndarray, second: np.ndarray, T_1_2: np.ndarray) -> np.ndarray:
    """Poses [n, 3] chained along a breadth-first spanning tree from node 0 (connected graph)."""
    edge = {}  # (node, node) -> T between them, the first relation given for the pair
    for a, b, T in zip(first.tolist(), second.tolist(), T_1_2, strict=True):
        edge.setdefault((a, b), T)
        edge.setdefault((b, a), inverse(T))
    graph = coo_matrix((np.ones(len(first)), (first, second)), shape=(n, n))
    order, parent = breadth_first_order(graph, 0, directed=False)
    poses = np.zeros((n, 3))
    for node in order[1:]:
        poses[node] = compose(poses[parent[node]], edge[parent[node], node])
    return poses


def _gauss_newton_step(poses: np.ndarray, first: np.ndarray, second: np.ndarray, T_1_2: np.ndarray):
    """The increment [n, 3] of one Gauss-Newton step (node 0 held fixed)."""
    n, m = len(poses), len(first)
    c, s = np.cos(poses[first, 2]), np.sin(poses[first, 2])
    d = poses[second, :2] - poses[first, :2]
    error = np.column_stack(
        [
            c * d[:, 0] + s * d[:, 1] - T_1_2[:, 0],
            -s * d[:, 0] + c * d[:, 1] - T_1_2[:, 1],
            wrap(poses[second, 2] - poses[first, 2] - T_1_2[:, 2]),
        ]
    )
    rows, cols, values = [], [], []

    def put(row, node, var, value):
        rows.append(3 * np.arange(m) + row)
        cols.append(3 * node + var)
        values.append(np.broadcast_to(value, (m,)))

    for sign, node in ((-1.0, first), (1.0, second)):  # d e_t / d t_1 = -R_1^T, d t_2 = R_1^T
        put(0, node, 0, sign * c)
        put(0, node, 1, sign * s)
        put(1, node, 0, -sign * s)
        put(1, node, 1, sign * c)
        put(2, node, 2, sign)
    put(0, first, 2, -s * d[:, 0] + c * d[:, 1])  # d e_t / d theta_1
    put(1, first, 2, -c * d[:, 0] - s * d[:, 1])
    J = coo_matrix(
        (np.concatenate(values), (np.concatenate(rows), np.concatenate(cols))), shape=(3 * m, 3 * n)
    ).tocsc()[:, 3:]
    step = spsolve((J.T @ J).tocsc(), -(J.T @ error.ravel()))
    return np.vstack([np.zeros(3), np.asarray(step).reshape(-1, 3)])


def reference_from_relations(
    relations: Relations, params: RelationGraphParams = RelationGraphParams()
) -> RelationReference:
    """The relations' pose graph solved on its largest connected component (module docstring)."""
    stamps = np.unique(np.concatenate([relations.t1_s, relations.t2_s]))
    first, second = np.searchsorted(stamps, relations.t1_s), np.searchsorted(stamps, relations.t2_s)
    n = len(stamps)
    links = coo_matrix((np.ones(len(first)), (first, second)), shape=(n, n))
    _, label = connected_components(links, directed=False)
    largest = int(np.argmax(np.bincount(label)))
    keep = label == largest
    index = np.cumsum(keep) - 1
    inside = keep[first] & (first != second)
    first, second, T_1_2 = index[first[inside]], index[second[inside]], relations.T_1_2[inside]
    t_s = stamps[keep]
    if len(t_s) < 2:
        raise ValueError(f"{relations.source}: no two stamps are related")
    poses = _spanning_tree_poses(len(t_s), first, second, T_1_2)
    for _ in range(params.iterations):
        step = _gauss_newton_step(poses, first, second, T_1_2)
        poses = poses + step
        poses[:, 2] = wrap(poses[:, 2])
        if np.max(np.abs(step)) < params.step_tolerance:
            break
    kept = Relations(t_s[first], t_s[second], T_1_2, relations.kind[inside], relations.source)
    trans, rot_deg, _ = relation_residuals(kept, t_s, poses)
    return RelationReference(
        t_s=t_s,
        poses=poses,
        dropped_stamps=int(n - keep.sum()),
        residual_trans_mean_m=float(trans.mean()),
        residual_trans_max_m=float(trans.max()),
        residual_rot_mean_deg=float(rot_deg.mean()),
        residual_rot_max_deg=float(rot_deg.max()),
    )
