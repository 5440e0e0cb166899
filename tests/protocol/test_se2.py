"""SE(2) transforms (protocol.se2): the group laws, between, points, and angle wrapping."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from protocol.se2 import between, compose, inverse, transform_points, wrap

coordinates = st.floats(-100.0, 100.0)
headings = st.floats(-math.pi, math.pi, exclude_max=True)
poses = st.tuples(coordinates, coordinates, headings).map(np.array)
IDENTITY = np.zeros(3)


def assert_same_pose(a, b, atol: float = 1e-9):
    """Equal positions (m) and headings equal modulo 2 pi (rad)."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    np.testing.assert_allclose(a[..., :2], b[..., :2], rtol=0.0, atol=atol)
    np.testing.assert_allclose(wrap(a[..., 2] - b[..., 2]), 0.0, rtol=0.0, atol=atol)


@given(poses, poses, poses)
def test_compose_is_associative(a, b, c):
    assert_same_pose(compose(compose(a, b), c), compose(a, compose(b, c)))


@given(poses)
def test_the_inverse_undoes_a_transform_from_either_side(a):
    assert_same_pose(compose(a, inverse(a)), IDENTITY)
    assert_same_pose(compose(inverse(a), a), IDENTITY)
    assert_same_pose(inverse(inverse(a)), a)


@given(poses, poses)
def test_between_is_the_motion_from_a_to_b(a, b):
    np.testing.assert_array_equal(between(a, b), compose(inverse(a), b))
    assert_same_pose(compose(a, between(a, b)), b)


@given(st.lists(st.tuples(poses, poses), min_size=1, max_size=5))
def test_compose_broadcasts_over_leading_dimensions(pairs):
    a, b = (np.array(side) for side in zip(*pairs, strict=True))
    np.testing.assert_allclose(compose(a, b), [compose(x, y) for x, y in pairs], rtol=0.0, atol=1e-12)
    np.testing.assert_allclose(compose(a[0], b), [compose(a[0], y) for y in b], rtol=0.0, atol=1e-12)


@given(poses, arrays(float, st.tuples(st.integers(0, 6), st.just(2)), elements=coordinates))
def test_transform_points_agrees_with_compose(T, points):
    moved = transform_points(T, points)
    as_poses = np.column_stack([points, np.zeros(len(points))])
    np.testing.assert_array_equal(moved, compose(T, as_poses)[:, :2].reshape(-1, 2))
    np.testing.assert_allclose(transform_points(inverse(T), moved), points, rtol=0.0, atol=1e-9)


def test_a_quarter_turn_by_hand():
    T_a_b = np.array([1.0, 2.0, math.pi / 2])
    np.testing.assert_allclose(transform_points(T_a_b, [[1.0, 0.0], [0.0, 1.0]]), [[1.0, 3.0], [0.0, 2.0]])
    np.testing.assert_allclose(inverse(T_a_b), [-2.0, 1.0, -math.pi / 2])
    np.testing.assert_allclose(compose(T_a_b, T_a_b), [-1.0, 3.0, -math.pi], atol=1e-12)  # pi wraps to -pi


@given(st.floats(-1e4, 1e4))
def test_wrap_lands_in_minus_pi_to_pi_and_keeps_the_direction(theta):
    wrapped = float(wrap(theta))
    assert -math.pi <= wrapped <= math.pi
    if wrapped == math.pi:  # only where theta lies a rounding error below an odd multiple of -pi
        assert abs(math.remainder(theta + math.pi, 2.0 * math.pi)) < 1e-11
    else:
        assert wrapped < math.pi
    assert math.cos(wrapped) == pytest.approx(math.cos(theta), abs=1e-11)
    assert math.sin(wrapped) == pytest.approx(math.sin(theta), abs=1e-11)


def test_wrap_maps_pi_to_minus_pi_and_keeps_the_interior():
    np.testing.assert_array_equal(
        wrap([math.pi, -math.pi, 0.0, 1.0, -1.0]), [-math.pi, -math.pi, 0.0, 1.0, -1.0]
    )
    np.testing.assert_allclose(
        wrap([3 * math.pi / 2, -3 * math.pi / 2, 7.0]), [-math.pi / 2, math.pi / 2, 7.0 - 2 * math.pi]
    )


@pytest.mark.xfail(
    strict=True,
    reason="wrap: (theta + pi) % 2pi rounds to 2pi for theta one ulp below -pi, so wrap returns +pi",
)
def test_wrap_stays_below_pi_one_ulp_under_minus_pi():
    assert wrap(np.nextafter(-math.pi, -math.inf)) < math.pi
