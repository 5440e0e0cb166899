"""Rigid-body physics of the robots (pymunk): static walls, circular differential-drive robots.

The only module besides tests that imports pymunk. Robots are dynamic circles driven through
``velocity_func``, which pymunk calls inside ``step`` before the contact solver, so walls and
other robots always get the last word (setting ``body.velocity`` from outside before
``step`` lets fast robots tunnel; see shared/notes/stack.md section 2). Each call moves the
robot's forward speed and turn rate toward its command within the acceleration limits,
starting from the body's actual (contact-limited) motion, and removes sideways slip.
Deterministic: the same walls, poses and commands give the same trajectory.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pymunk

from protocol.params import Params, non_negative, positive

WALL_CATEGORY = 0b01
ROBOT_CATEGORY = 0b10


@dataclass(frozen=True)
class PhysicsParams(Params):
    robot_radius_m: float = positive(0.25)  # Pioneer 3-DX footprint, ~0.5 m diameter
    robot_mass_kg: float = positive(9.0)  # Pioneer 3-DX
    max_speed_mps: float = positive(0.5)  # limit of |v| (mapping speed)
    max_turn_rate_radps: float = positive(1.5)  # limit of |w|
    max_accel_mps2: float = positive(1.0)  # limit of |dv/dt| (speeding up and braking)
    max_turn_accel_radps2: float = positive(4.0)  # limit of |dw/dt|
    friction: float = non_negative(0.2)  # Coulomb friction coefficient of contacts (walls, robots)
    collision_slop_m: float = non_negative(0.005)  # overlap pymunk tolerates before pushing shapes apart


class Physics:
    """A pymunk space of ``walls`` float [m, 4] (m) and one robot per start pose [n, 3]."""

    def __init__(self, walls: np.ndarray, poses: np.ndarray, params: PhysicsParams):
        self.params = params
        self.space = pymunk.Space()
        self.space.collision_slop = params.collision_slop_m
        wall_filter = pymunk.ShapeFilter(categories=WALL_CATEGORY)
        for x1, y1, x2, y2 in np.asarray(walls, float):
            seg = pymunk.Segment(self.space.static_body, (x1, y1), (x2, y2), 0.0)
            seg.friction = params.friction
            seg.filter = wall_filter
            self.space.add(seg)
        self._commands = np.zeros((0, 2))
        self.bodies: list[pymunk.Body] = []
        for pose in np.asarray(poses, float).reshape(-1, 3):
            self.add_robot(pose)

    def add_robot(self, pose) -> None:
        """One more robot at ``pose`` (x m, y m, theta rad), standing still; it is the last."""
        p, i = self.params, len(self.bodies)
        x, y, theta = (float(v) for v in pose)
        self._commands = np.vstack([self._commands, np.zeros((1, 2))])
        body = pymunk.Body(p.robot_mass_kg, pymunk.moment_for_circle(p.robot_mass_kg, 0.0, p.robot_radius_m))
        body.position = (x, y)
        body.angle = theta
        body.velocity_func = self._drive(i)
        shape = pymunk.Circle(body, p.robot_radius_m)
        shape.friction = p.friction
        shape.filter = pymunk.ShapeFilter(group=i + 1, categories=ROBOT_CATEGORY)
        self.space.add(body, shape)
        self.bodies.append(body)

    def _drive(self, i: int):
        p = self.params

        def velocity_func(body, gravity, damping, dt):
            c, s = math.cos(body.angle), math.sin(body.angle)
            vx, vy = body.velocity
            v_now, w_now = vx * c + vy * s, body.angular_velocity
            v_cmd, w_cmd = self._commands[i]
            dv, dw = p.max_accel_mps2 * dt, p.max_turn_accel_radps2 * dt
            v = v_now + min(max(v_cmd - v_now, -dv), dv)
            w = w_now + min(max(w_cmd - w_now, -dw), dw)
            body.velocity = (v * c, v * s)
            body.angular_velocity = w

        return velocity_func

    def step(self, commands: np.ndarray, dt: float, substeps: int) -> None:
        """Advance ``dt`` seconds in ``substeps`` equal steps, commands float [n, 2] (v m/s,
        w rad/s; clipped to the speed limits) held constant throughout."""
        cmd = np.asarray(commands, float).reshape(self._commands.shape)
        self._commands[:, 0] = np.clip(cmd[:, 0], -self.params.max_speed_mps, self.params.max_speed_mps)
        self._commands[:, 1] = np.clip(
            cmd[:, 1], -self.params.max_turn_rate_radps, self.params.max_turn_rate_radps
        )
        h = dt / substeps
        for _ in range(substeps):
            self.space.step(h)

    def poses(self) -> np.ndarray:
        """True poses float [n, 3] (x m, y m, theta rad wrapped to [-pi, pi)), world frame."""
        out = np.array([(b.position.x, b.position.y, b.angle) for b in self.bodies], float)
        out = out.reshape(-1, 3)
        out[:, 2] = (out[:, 2] + math.pi) % (2.0 * math.pi) - math.pi
        return out
