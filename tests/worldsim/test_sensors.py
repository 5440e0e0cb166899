"""Simulated laser, wheel odometry and peer detector."""

import math

import numpy as np
import pytest

from protocol.se2 import between, compose
from worldsim.sensors import (
    LaserParams,
    OdometryParams,
    PeerParams,
    detect_peers,
    laser_ranges,
    odometry_step,
)

BOX = np.array([[0, 0, 10, 0], [10, 0, 10, 10], [10, 10, 0, 10], [0, 10, 0, 0]], float)
NO_NOISE = OdometryParams(alpha1=0.0, alpha2=0.0, alpha3=0.0, alpha4=0.0)


def test_laser_geometry_other_robots_and_no_return_beams():
    exact = LaserParams(range_noise_std_m=0.0)
    angles = exact.beam_angles()
    assert len(angles) == 181 and angles[0] == pytest.approx(-math.pi / 2)
    assert angles[1] - angles[0] == pytest.approx(math.radians(1.0))
    r = laser_ranges((5.0, 5.0, 0.0), np.empty((0, 2)), BOX, exact, 0.25, np.random.default_rng(0))
    assert r.dtype == np.float32
    assert r[90] == pytest.approx(5.0) and r[0] == pytest.approx(5.0) and r[180] == pytest.approx(5.0)
    assert r[135] == pytest.approx(5.0 * math.sqrt(2), rel=1e-6)
    r = laser_ranges((5.0, 5.0, 0.0), np.array([[7.0, 5.0]]), BOX, exact, 0.25, np.random.default_rng(0))
    assert r[90] == pytest.approx(1.75)
    short = LaserParams(range_max_m=3.0)  # noisy, but no beam returns
    r = laser_ranges((5.0, 5.0, 0.3), np.empty((0, 2)), BOX, short, 0.25, np.random.default_rng(0))
    assert (r == 3.0).all()


def test_laser_noise_has_the_configured_spread():
    params = LaserParams()
    rng = np.random.default_rng(1)
    pose = (3.0, 4.0, 0.7)
    truth = laser_ranges(pose, np.empty((0, 2)), BOX, LaserParams(range_noise_std_m=0.0), 0.25, rng)
    errors = np.array(
        [laser_ranges(pose, np.empty((0, 2)), BOX, params, 0.25, rng) - truth for _ in range(100)]
    )
    assert abs(errors.mean()) < 0.001
    assert errors.std() == pytest.approx(params.range_noise_std_m, rel=0.05)


def _random_trajectory(rng, n_robots, n_steps):
    """True poses [steps + 1, n, 3]: forward, reverse, turns in place and arcs."""
    poses = [np.column_stack([rng.uniform(-5, 5, (n_robots, 2)), rng.uniform(-3, 3, n_robots)])]
    for _ in range(n_steps):
        v = rng.choice([0.05, -0.03, 0.0, 0.004]) * np.ones(n_robots)
        w = rng.uniform(-0.15, 0.15, n_robots)
        p = poses[-1]
        poses.append(
            np.column_stack(
                [p[:, 0] + v * np.cos(p[:, 2] + w / 2), p[:, 1] + v * np.sin(p[:, 2] + w / 2), p[:, 2] + w]
            )
        )
    return np.array(poses)


def test_odometry_without_noise_is_the_true_motion_in_the_odom_frame():
    rng = np.random.default_rng(2)
    traj = _random_trajectory(rng, 5, 200)
    odom = np.zeros((5, 3))
    for k in range(200):
        odom, twist = odometry_step(odom, traj[k], traj[k + 1], 0.1, NO_NOISE, rng)
        expected = between(traj[0], traj[k + 1])
        assert np.allclose(odom[:, :2], expected[:, :2], atol=1e-9)
        assert np.allclose(np.angle(np.exp(1j * (odom[:, 2] - expected[:, 2]))), 0.0, atol=1e-9)
    assert np.allclose(compose(traj[0], odom), compose(traj[0], between(traj[0], traj[-1])), atol=1e-9)


@pytest.mark.parametrize("direction", [1.0, -1.0])
def test_odometry_drift_on_a_straight_line_has_the_model_statistics(direction):
    params = OdometryParams()
    rng = np.random.default_rng(3)
    n, steps, step = 4000, 20, 0.05  # 4000 robots drive 1 m each
    odom = np.zeros((n, 3))
    for k in range(steps):
        before = np.column_stack([np.full(n, direction * k * step), np.zeros(n), np.zeros(n)])
        after = before + [direction * step, 0.0, 0.0]
        odom, twist = odometry_step(odom, before, after, 0.1, params, rng)
    along = direction * odom[:, 0]
    assert along.mean() == pytest.approx(1.0, abs=0.003)
    assert along.var() == pytest.approx(steps * params.alpha3 * step**2, rel=0.1)
    assert odom[:, 2].var() == pytest.approx(steps * 2 * params.alpha2 * step**2, rel=0.1)
    assert twist[:, 0].mean() == pytest.approx(direction * 0.5, rel=0.01)  # signed speed


def test_odometry_drift_when_turning_in_place_scales_with_rotation():
    params = OdometryParams()
    rng = np.random.default_rng(4)
    n, steps, dtheta = 4000, 10, 0.15
    odom = np.zeros((n, 3))
    for k in range(steps):
        before = np.column_stack([np.zeros(n), np.zeros(n), np.full(n, k * dtheta)])
        odom, twist = odometry_step(odom, before, before + [0, 0, dtheta], 0.1, params, rng)
    assert odom[:, 2].mean() == pytest.approx(steps * dtheta, abs=0.003)
    assert odom[:, 2].var() == pytest.approx(steps * params.alpha1 * dtheta**2, rel=0.1)
    assert twist[:, 1].mean() == pytest.approx(1.5, rel=0.01)


def test_peer_detection_respects_range_and_walls():
    walls = np.array([[0.0, 6.5, 1.8, 6.5]])
    poses = np.array(
        [
            [1.0, 5.0, 0.0],  # 0
            [3.0, 5.0, math.pi / 2],  # 1: 2 m east of 0
            [8.0, 5.0, 0.0],  # 2: 7 m east of 0, 5 m from 1
            [1.0, 8.0, 0.0],
        ]
    )  # 3: behind the wall from 0
    exact = PeerParams(max_range_m=5.0, range_noise_std_m=0.0, bearing_noise_std_rad=0.0)
    seen = detect_peers(poses, walls, exact, np.random.default_rng(0))
    assert [j for j, _, _ in seen[0]] == [1]
    assert [j for j, _, _ in seen[1]] == [0, 2, 3]  # 5 m is still in range
    assert [j for j, _, _ in seen[3]] == [1]  # the line to robot 1 passes beside the wall
    j, r, b = seen[1][0]
    assert r == pytest.approx(2.0) and b == pytest.approx(math.pi / 2)  # robot 0 is to 1's left
    assert seen[0][0][2] == pytest.approx(0.0)
    rng = np.random.default_rng(1)
    noisy = [detect_peers(poses, walls, PeerParams(), rng)[0][0] for _ in range(500)]
    ranges, bearings = np.array([x[1] for x in noisy]), np.array([x[2] for x in noisy])
    assert ranges.std() == pytest.approx(0.05, rel=0.15) and abs(ranges.mean() - 2.0) < 0.01
    assert bearings.std() == pytest.approx(0.02, rel=0.15)
