"""Robot physics: contact with walls and robots, speed and acceleration limits, determinism."""

import math

import numpy as np
import pytest

from worldsim.physics import Physics, PhysicsParams

BOX = np.array([[0, 0, 10, 0], [10, 0, 10, 10], [10, 10, 0, 10], [0, 10, 0, 0]], float)


def _drive(physics, command, seconds, tick=0.1, substeps=4):
    cmd = np.broadcast_to(np.asarray(command, float), (len(physics.bodies), 2))
    for _ in range(int(round(seconds / tick))):
        physics.step(cmd, tick, substeps)
    return physics.poses()


@pytest.mark.parametrize("speed", [0.5, 3.0])
def test_a_robot_driven_into_a_wall_stops_at_contact(speed):
    params = PhysicsParams(max_speed_mps=speed, max_accel_mps2=10.0)
    physics = Physics(BOX, [[5.0, 5.0, 0.0]], params)
    pose = _drive(physics, (speed, 0.0), 12.0)
    assert pose[0, 0] == pytest.approx(10.0 - params.robot_radius_m, abs=0.02)
    assert abs(pose[0, 1] - 5.0) < 0.01


def test_a_robot_slides_along_a_wall_it_meets_at_an_angle_but_never_passes_it():
    physics = Physics(BOX, [[5.0, 5.0, math.radians(30)]], PhysicsParams())
    poses = [_drive(physics, (0.5, 0.0), 1.0)[0] for _ in range(20)]
    xs = np.array([p[0] for p in poses])
    assert xs.max() <= 10.0 - 0.25 + 0.02 and (np.array([p[1] for p in poses]) <= 9.77).all()


def test_two_robots_driving_head_on_stop_at_contact():
    physics = Physics(BOX, [[3.0, 5.0, 0.0], [7.0, 5.0, math.pi]], PhysicsParams())
    poses = _drive(physics, (0.5, 0.0), 8.0)
    gap = math.hypot(*(poses[0, :2] - poses[1, :2]))
    assert gap == pytest.approx(0.5, abs=0.03)
    assert poses[0, 0] == pytest.approx(5.0 - 0.25, abs=0.05)  # symmetric push: they meet halfway


def test_speed_and_acceleration_limits():
    params = PhysicsParams(
        max_speed_mps=0.5, max_turn_rate_radps=1.5, max_accel_mps2=1.0, max_turn_accel_radps2=4.0
    )
    substep = 0.1 / 4  # positions lag the velocity by at most one substep
    physics = Physics(BOX, [[2.0, 5.0, 0.0]], params)
    # 5 m/s asked: accelerate at 1 m/s^2 for 0.5 s (0.125 m), then 0.5 m/s for 1.5 s (0.75 m)
    pose = _drive(physics, (5.0, 0.0), 2.0)
    assert pose[0, 0] - 2.0 == pytest.approx(0.875, abs=0.5 * substep)
    assert physics.bodies[0].velocity.x == pytest.approx(0.5)
    physics.step(np.array([[0.0, 0.0]]), 0.1, 4)
    assert physics.bodies[0].velocity.x == pytest.approx(0.4)  # braking at 1 m/s^2
    physics = Physics(BOX, [[5.0, 5.0, 0.0]], params)
    # 10 rad/s asked: ramp to 1.5 rad/s in 0.375 s, then 1.5 rad/s: 0.28125 + 0.9375 rad after 1 s
    pose = _drive(physics, (0.0, 10.0), 1.0)
    assert pose[0, 2] == pytest.approx(0.28125 + 0.9375, abs=1.5 * substep)
    assert physics.bodies[0].angular_velocity == pytest.approx(1.5)
    assert np.hypot(pose[0, 0] - 5.0, pose[0, 1] - 5.0) < 1e-6


def test_physics_is_deterministic():
    def run():
        physics = Physics(BOX, [[2.0, 2.0, 0.3], [4.0, 2.5, 2.0], [3.0, 6.0, -1.0]], PhysicsParams())
        out = []
        for k in range(80):
            cmd = np.array([[0.5, math.sin(k / 7)], [0.5, -0.4], [0.3, 0.9]])
            physics.step(cmd, 0.1, 4)
            out.append(physics.poses())
        return np.array(out)

    assert np.array_equal(run(), run())
