"""Pose-graph optimiser: exact constraints are met, a loop closure removes drift, a robust
constraint bounds a wrong loop's pull, the fixed pose stays, bad input is named."""

from __future__ import annotations

import math

import numpy as np
import pytest

from agent.core.slam.optimizer import (
    Constraints,
    PoseGraphParams,
    concatenated,
    diagonal_sqrt_info,
    optimize,
    whitened_residuals,
)
from protocol.se2 import between, compose, wrap

PARAMS = PoseGraphParams()


def square_loop(n_side=10, side_m=4.0):
    """True poses around a square, counter-clockwise, ``n_side`` per side."""
    poses, pose = [], np.zeros(3)
    for _ in range(4):
        for _ in range(n_side):
            poses.append(pose.copy())
            pose = compose(pose, [side_m / n_side, 0.0, 0.0])
        pose = compose(pose, [0.0, 0.0, math.pi / 2])
    return np.array(poses)


def chain(a, b, z, sigma_xy=0.02, sigma_theta=0.005, robust=False) -> Constraints:
    a, b = np.atleast_1d(a), np.atleast_1d(b)
    return Constraints(
        a,
        b,
        np.asarray(z, float).reshape(-1, 3),
        diagonal_sqrt_info(sigma_xy, sigma_theta, len(a)),
        np.full(len(a), robust),
    )


def odometry(truth, rng, bias=0.01):
    """Relative poses of consecutive true poses with a heading bias and noise."""
    z = between(truth[:-1], truth[1:])
    z[:, 2] += bias + rng.normal(0.0, 0.002, len(z))
    z[:, :2] += rng.normal(0.0, 0.005, (len(z), 2))
    return z


def dead_reckoned(start, z):
    out = [np.asarray(start, float)]
    for step in z:
        out.append(compose(out[-1], step))
    return np.array(out)


def test_consistent_constraints_are_met_exactly_and_the_fixed_pose_stays():
    truth = square_loop()
    n = len(truth)
    c = chain(np.arange(n - 1), np.arange(1, n), between(truth[:-1], truth[1:]))
    start = truth + np.random.default_rng(0).normal(0.0, 0.05, truth.shape)
    start[0] = truth[0]
    solved = optimize(start, c, 0, PARAMS)
    np.testing.assert_allclose(solved[0], truth[0])
    np.testing.assert_allclose(whitened_residuals(solved, c), 0.0, atol=1e-6)
    np.testing.assert_allclose(solved, truth, atol=1e-6)


def test_a_loop_closure_removes_most_of_the_drift():
    rng = np.random.default_rng(1)
    truth = square_loop()
    n = len(truth)
    odo = chain(np.arange(n - 1), np.arange(1, n), odometry(truth, rng))
    start = dead_reckoned(truth[0], odo.z)
    loop = chain([n - 1], [0], [between(truth[-1], truth[0])], 0.01, 0.002)
    solved = optimize(start, concatenated(odo, loop), 0, PARAMS)
    drift = np.hypot(*(start - truth)[:, :2].T).max()
    left = np.hypot(*(solved - truth)[:, :2].T).max()
    assert drift > 0.3
    assert left < drift / 5
    assert np.abs(wrap(solved[:, 2] - truth[:, 2])).max() < 0.05


def test_a_wrong_robust_loop_constraint_pulls_with_a_bounded_force():
    # A wrong loop constraint 2, 8 then 32 m off: with a quadratic loss the error it causes
    # grows with it; with the Huber loss it stays bounded (bounded influence).
    rng = np.random.default_rng(2)
    truth = square_loop()
    n = len(truth)
    odo = chain(np.arange(n - 1), np.arange(1, n), odometry(truth, rng, bias=0.0))
    start = dead_reckoned(truth[0], odo.z)
    right = chain([n - 1], [0], [between(truth[-1], truth[0])], 0.01, 0.002)
    errors = {False: [], True: []}
    for robust in (False, True):
        for size in (2.0, 8.0, 32.0):
            wrong = chain(
                [20],
                [5],
                [compose(between(truth[20], truth[5]), [size, -size / 2, 0.0])],
                0.01,
                0.002,
                robust=robust,
            )
            solved = optimize(start, concatenated(odo, right, wrong), 0, PARAMS)
            errors[robust].append(np.hypot(*(solved - truth)[:, :2].T).max())
    quadratic, huber = errors[False], errors[True]
    assert quadratic[2] > 10 * quadratic[0]
    assert huber[2] < 1.5 * huber[0]
    assert huber[2] < 0.1 * quadratic[2]


def test_no_constraints_leave_the_poses_alone():
    poses = square_loop()[:5]
    empty = Constraints(
        np.zeros(0, int), np.zeros(0, int), np.zeros((0, 3)), np.zeros((0, 3, 3)), np.zeros(0, bool)
    )
    np.testing.assert_array_equal(optimize(poses, empty, 0, PARAMS), poses)


def test_bad_input_is_named():
    poses = square_loop()[:4]
    c = chain([0], [7], [[1.0, 0.0, 0.0]])
    with pytest.raises(ValueError, match="outside"):
        optimize(poses, c, 0, PARAMS)
    with pytest.raises(ValueError, match="fixed"):
        optimize(poses, chain([0], [1], [[1.0, 0.0, 0.0]]), 9, PARAMS)
    with pytest.raises(ValueError, match="shapes"):
        Constraints(
            np.zeros(2, int), np.zeros(1, int), np.zeros((2, 3)), np.zeros((2, 3, 3)), np.zeros(2, bool)
        )
    with pytest.raises(ValueError, match="huber_scale"):
        PoseGraphParams(huber_scale=0.0)
