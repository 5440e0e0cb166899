"""Anchors of an edge: its ends' nodes where they met and how their SLAM moved them since."""

from __future__ import annotations

import numpy as np

from agent.core.meeting.anchors import EdgeAnchor, anchor_edge, anchored, correction, nodes_near
from protocol.se2 import compose, inverse


def _path(n: int, rng: np.random.Generator) -> np.ndarray:
    """[n, 3] poses along a wiggly path (m, rad)."""
    xy = np.cumsum(rng.normal(0.0, 0.3, (n, 2)), axis=0)
    return np.column_stack([xy, rng.uniform(-np.pi, np.pi, n)])


def _moved(poses: np.ndarray, D) -> np.ndarray:
    return np.array([compose(np.asarray(D, float), p) for p in poses])


def test_the_correction_of_nodes_moved_rigidly_is_that_motion():
    rng = np.random.default_rng(1)
    then = _path(30, rng)
    D = (0.45, -0.2, 0.03)
    np.testing.assert_allclose(correction(then, _moved(then, D)), D, atol=1e-12)
    assert correction(then[:0], then[:0]) == (0.0, 0.0, 0.0)


def test_the_correction_is_the_mean_motion_of_nodes_moved_unevenly():
    """Nodes moved by two motions, half each: the mean heading change, and the mean position
    carried to the mean position."""
    rng = np.random.default_rng(2)
    then = _path(20, rng)
    now = np.concatenate([_moved(then[:10], (0.2, 0.0, 0.02)), _moved(then[10:], (0.4, 0.0, 0.04))])
    x, y, theta = correction(then, now)
    assert abs(theta - 0.03) < 1e-12
    c, s = np.cos(theta), np.sin(theta)
    carried = np.array([[c, -s], [s, c]]) @ then[:, :2].mean(axis=0) + (x, y)
    np.testing.assert_allclose(carried, now[:, :2].mean(axis=0), atol=1e-12)


def test_the_anchor_nodes_are_where_the_trajectories_meet():
    mine = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [5.0, 0.0, 0.0], [9.0, 0.0, 0.0]])
    others = np.array([[10.0, 0.5], [11.0, 0.5]])
    np.testing.assert_array_equal(nodes_near(mine, others, 4.5), [2, 3])
    np.testing.assert_array_equal(nodes_near(mine, others, 1.0), [3])
    assert len(nodes_near(mine, others[:0], 1.0)) == 0


def test_an_anchored_edge_follows_both_maps_corrections():
    """b's map frame is T_a_b from a's; both SLAMs then move their nodes near the meeting
    (loops closed): the anchored edge maps b's nodes now onto where a's map has them now."""
    rng = np.random.default_rng(3)
    T_a_b = np.array([3.0, -2.0, 0.7])
    world_a = _path(40, rng)  # a's nodes, a's frame
    world_b = _path(40, rng)  # b's nodes, a's frame
    b_in_b = np.array([compose(inverse(T_a_b), p) for p in world_b])  # b's nodes, b's frame
    anchor = anchor_edge(T_a_b, world_a, b_in_b, 3.0)
    assert len(anchor.my_nodes) > 0 and len(anchor.other_nodes) > 0
    D_a, D_b = (0.3, 0.1, 0.02), (-0.5, 0.2, -0.03)
    T_now = anchored(T_a_b, anchor, _moved(world_a, D_a), _moved(b_in_b, D_b))
    # a point of b's map near the meeting, now in b's frame, lands where a's map has it now
    p_b = b_in_b[anchor.other_nodes[0]]
    np.testing.assert_allclose(
        compose(np.asarray(T_now), compose(np.asarray(D_b), p_b)),
        compose(np.asarray(D_a), compose(T_a_b, p_b)),
        atol=1e-9,
    )
    # nodes unmoved: the edge as it is; an anchor whose nodes are gone (another map): unmoved
    np.testing.assert_allclose(anchored(T_a_b, anchor, world_a, b_in_b), T_a_b, atol=1e-12)
    gone = EdgeAnchor(anchor.my_nodes, anchor.my_then, np.array([10_000]), anchor.other_then[:1])
    np.testing.assert_allclose(anchored(T_a_b, gone, world_a, b_in_b), T_a_b, atol=1e-12)
