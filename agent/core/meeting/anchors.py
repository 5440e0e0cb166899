"""An edge anchored to its two maps' pose-graph nodes (pure numpy).

A committed edge's transform is fixed, and each map keeps moving under it as its SLAM closes
loops (intel's halves: a loop closed after the commit moved one map about 0.6 m at once where
the two maps meet). So each end of an edge anchors it: the nodes of each end's trajectory that
lie where the two trajectories meet under the edge, with their poses when
the edge was anchored. Later each anchor's correction D = T_map_node(now) T_map_node(then)^-1
(``correction``: one rigid motion fitted to all its nodes) carries the edge to where its maps
are now: T_a_b(now) = D_a T_a_b D_b^-1 (``anchored``). The edge in the cluster state stays as
committed; the anchored transform is where a recheck judges and re-aligns it
(``agent.core.meeting.recheck``), so a re-alignment follows the maps' own corrections. Node
poses: mine from my SLAM, the other end's from its shared maps (``SharedMap.node_poses``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from protocol.se2 import compose, inverse, transform_points, wrap

IDENTITY = (0.0, 0.0, 0.0)


@dataclass(frozen=True, eq=False)
class EdgeAnchor:
    """An edge's anchors, seen from its end ``me``: my anchor nodes (indices) and their poses
    T_map_node then ([n, 3], my map frame), and the other end's (its map frame)."""

    my_nodes: np.ndarray
    my_then: np.ndarray
    other_nodes: np.ndarray
    other_then: np.ndarray


def nodes_near(poses: np.ndarray, others_xy: np.ndarray, radius_m: float) -> np.ndarray:
    """Indices of the nodes ``poses`` [n, 3] at most ``radius_m`` farther from the nearest of
    the points ``others_xy`` [m, 2] (one frame) than the node nearest to them: where the two
    trajectories meet (all of their common stretch when they run together)."""
    if len(poses) == 0 or len(others_xy) == 0:
        return np.zeros(0, np.int64)
    distances, _ = cKDTree(others_xy).query(np.asarray(poses, float)[:, :2])
    return np.flatnonzero(distances <= distances.min() + radius_m)


def anchor_edge(T_me_other, my_poses, other_poses, radius_m: float) -> EdgeAnchor:
    """The anchors of an edge T_me_other from both ends' node poses now (each in its own map
    frame): each end's nodes where the two trajectories meet under the edge (``nodes_near``)."""
    T = np.asarray(T_me_other, float)
    my_poses, other_poses = np.asarray(my_poses, float), np.asarray(other_poses, float)
    mine = nodes_near(my_poses, transform_points(T, other_poses[:, :2]), radius_m)
    theirs = nodes_near(other_poses, transform_points(inverse(T), my_poses[:, :2]), radius_m)
    return EdgeAnchor(mine, my_poses[mine], theirs, other_poses[theirs])


def correction(then: np.ndarray, now: np.ndarray) -> tuple:
    """D (x m, y m, theta rad), the rigid motion that carries nodes from their poses ``then``
    to ``now`` (both [n, 3], one map frame): the circular mean of the heading changes, and
    the translation that maps the nodes' mean position then onto now. Identity without nodes."""
    if len(then) == 0:
        return IDENTITY
    dtheta = wrap(now[:, 2] - then[:, 2])
    theta = float(np.arctan2(np.sin(dtheta).mean(), np.cos(dtheta).mean()))
    c, s = np.cos(theta), np.sin(theta)
    mean_then, mean_now = then[:, :2].mean(axis=0), now[:, :2].mean(axis=0)
    x = mean_now[0] - (c * mean_then[0] - s * mean_then[1])
    y = mean_now[1] - (s * mean_then[0] + c * mean_then[1])
    return float(x), float(y), theta


def _moved(nodes: np.ndarray, then: np.ndarray, poses_now: np.ndarray) -> tuple:
    """The correction of an anchor whose nodes all still exist in ``poses_now`` (else identity:
    a map that lost nodes is another map)."""
    if len(nodes) == 0 or nodes.max() >= len(poses_now):
        return IDENTITY
    return correction(then, np.asarray(poses_now, float)[nodes])


def carried(T_a_b, D_a, D_b) -> tuple:
    """T_a_b(now) = D_a T_a_b D_b^-1: an edge carried by its ends' corrections."""
    T = compose(compose(np.asarray(D_a, float), np.asarray(T_a_b, float)), inverse(np.asarray(D_b, float)))
    return tuple(float(v) for v in T)


def anchored(T_me_other, anchor: EdgeAnchor, my_poses_now, other_poses_now) -> tuple:
    """T_me_other(now): the edge carried by each end's anchor correction to where its maps
    are now."""
    D_me = _moved(anchor.my_nodes, anchor.my_then, my_poses_now)
    D_other = _moved(anchor.other_nodes, anchor.other_then, other_poses_now)
    return carried(T_me_other, D_me, D_other)


def my_corrections(anchors: dict, my_poses_now) -> dict:
    """{edge id: D} my end's correction of each anchored edge (``anchors``: edge id ->
    EdgeAnchor) at my nodes' poses now: what my map's shares carry, so that every member
    holding the map can carry my edges to where it lies (``cluster.anchored_transforms_from``)."""
    return {edge: _moved(a.my_nodes, a.my_then, my_poses_now) for edge, a in sorted(anchors.items())}
