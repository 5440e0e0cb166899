"""Simulated sensors as pure functions of true poses, walls and a passed-in Generator.

- Laser: a planar scanner at the robot's centre (beams counter-clockwise, robot frame x
  forward), hitting walls and other robots; Gaussian range noise on returns, beams without
  a return read ``range_max_m``. It fires once per world tick (0.1 s, 10 Hz by default).
- Wheel odometry: the odometry motion model of Thrun, Burgard and Fox (Probabilistic
  Robotics, table 5.6): the true motion of each tick is decomposed into (rot1, trans, rot2),
  each perturbed by zero-mean Gaussian noise with variances
  ``alpha1*rot1^2 + alpha2*trans^2``, ``alpha3*trans^2 + alpha4*(rot1^2 + rot2^2)`` and
  ``alpha1*rot2^2 + alpha2*trans^2``, then integrated into the odom-frame pose. As in ROS
  AMCL, the variances use rotations taken modulo pi (so reversing is not a half turn) and
  treat a tick with less than ``min_translation_m`` of travel as a turn in place.
- Peer detector: range and bearing of every other robot within ``max_range_m`` in line of
  sight (no wall crossed, the radio model's crossing kernel), with small Gaussian noise.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from protocol.params import Params, at_least, non_negative, positive, within
from worldsim.lidar import cast_rays
from worldsim.radio import pairwise_walls_crossed


def _wrap(a):
    return (np.asarray(a) + np.pi) % (2.0 * np.pi) - np.pi


@dataclass(frozen=True)
class LaserParams(Params):
    fov_rad: float = within(math.pi, 0.0, 2.0 * math.pi, lo_open=True)  # field of view about the heading
    n_beams: int = at_least(181, 2)  # beams, evenly spaced across the field of view (1 deg apart)
    range_max_m: float = positive(10.0)  # beams with no return within it read range_max_m
    range_noise_std_m: float = non_negative(0.02)  # std of the Gaussian noise added to each return

    @property
    def angle_min(self) -> float:
        return -self.fov_rad / 2.0

    @property
    def angle_increment(self) -> float:
        return self.fov_rad / (self.n_beams - 1)

    def beam_angles(self) -> np.ndarray:
        """Beam directions (rad, robot frame) float [n_beams]."""
        return self.angle_min + self.angle_increment * np.arange(self.n_beams)


@dataclass(frozen=True)
class OdometryParams(Params):
    """The odometry motion model's noise (Probabilistic Robotics, table 5.6)."""

    alpha1: float = non_negative(0.005)  # rad^2 rotation variance per rad^2 of rotation (~2 deg per 90 deg)
    alpha2: float = non_negative(0.005)  # rad^2 rotation variance per m^2 of translation (~1 deg per m)
    alpha3: float = non_negative(0.01)  # m^2 translation variance per m^2 of translation (~2 % of distance)
    alpha4: float = non_negative(0.001)  # m^2 translation variance per rad^2 of rotation
    min_translation_m: float = non_negative(0.01)  # per tick; less travel counts as a turn in place


@dataclass(frozen=True)
class PeerParams(Params):
    # robots farther away are not detected; the laser's range, as the thesis's robots are
    # 'visible' within sensor range (4.1)
    max_range_m: float = positive(10.0)
    range_noise_std_m: float = non_negative(0.05)  # std of the range noise
    bearing_noise_std_rad: float = non_negative(0.02)  # std of the bearing noise


def laser_ranges(
    pose,
    other_positions: np.ndarray,
    walls: np.ndarray,
    params: LaserParams,
    robot_radius: float,
    rng: np.random.Generator,
) -> np.ndarray:
    """One scan (float32 [n_beams], m) from true ``pose`` (x, y, theta; world frame) among
    ``walls`` [m, 4] and the other robots' centres [k, 2] (circles of ``robot_radius``)."""
    true = cast_rays(pose, params.beam_angles(), params.range_max_m, walls, other_positions, robot_radius)
    noise = rng.standard_normal(params.n_beams) * params.range_noise_std_m
    hit = true < params.range_max_m
    ranges = np.where(hit, np.clip(true + noise, 0.0, params.range_max_m), params.range_max_m)
    return ranges.astype(np.float32)


def odometry_step(
    odom: np.ndarray,
    true_before: np.ndarray,
    true_after: np.ndarray,
    dt: float,
    params: OdometryParams,
    rng: np.random.Generator,
):
    """Integrate one tick of noisy wheel odometry for n robots.

    ``odom`` float [n, 3]: odom-frame poses before the tick; ``true_before``/``true_after``
    float [n, 3]: true world-frame poses around the tick of ``dt`` s. Returns
    ``(odom_after [n, 3], twist [n, 2])`` with twist (v m/s signed, w rad/s) as measured.
    """
    odom = np.asarray(odom, float).reshape(-1, 3)
    a = np.asarray(true_before, float).reshape(-1, 3)
    b = np.asarray(true_after, float).reshape(-1, 3)
    dx, dy = b[:, 0] - a[:, 0], b[:, 1] - a[:, 1]
    trans = np.hypot(dx, dy)
    rot1 = np.where(trans > 1e-12, _wrap(np.arctan2(dy, dx) - a[:, 2]), 0.0)
    rot2 = _wrap(b[:, 2] - a[:, 2] - rot1)
    moving = trans >= params.min_translation_m
    r1 = np.where(moving, np.minimum(np.abs(rot1), np.abs(_wrap(rot1 - np.pi))), 0.0)
    r2 = np.where(
        moving, np.minimum(np.abs(rot2), np.abs(_wrap(rot2 - np.pi))), np.abs(_wrap(b[:, 2] - a[:, 2]))
    )
    std = np.sqrt(
        np.stack(
            [
                params.alpha1 * r1**2 + params.alpha2 * trans**2,
                params.alpha3 * trans**2 + params.alpha4 * (r1**2 + r2**2),
                params.alpha1 * r2**2 + params.alpha2 * trans**2,
            ],
            axis=1,
        )
    )
    noisy = np.stack([rot1, trans, rot2], axis=1) + std * rng.standard_normal((len(odom), 3))
    heading = odom[:, 2] + noisy[:, 0]
    out = np.stack(
        [
            odom[:, 0] + noisy[:, 1] * np.cos(heading),
            odom[:, 1] + noisy[:, 1] * np.sin(heading),
            _wrap(heading + noisy[:, 2]),
        ],
        axis=1,
    )
    forward = np.where(np.abs(rot1) <= np.pi / 2, 1.0, -1.0)
    twist = np.stack([forward * noisy[:, 1] / dt, _wrap(noisy[:, 0] + noisy[:, 2]) / dt], axis=1)
    return out, twist


def detect_peers(
    poses: np.ndarray, walls: np.ndarray, params: PeerParams, rng: np.random.Generator
) -> list[list[tuple[int, float, float]]]:
    """For each robot i, ``[(j, range m, bearing rad in i's frame), ...]`` of the robots j
    within ``max_range_m`` with no wall on the straight line between them (true poses [n, 3])."""
    poses = np.asarray(poses, float).reshape(-1, 3)
    return detections(poses, pairwise_walls_crossed(poses[:, :2], walls) == 0, params, rng)


def detections(
    poses: np.ndarray, line_of_sight: np.ndarray, params: PeerParams, rng: np.random.Generator
) -> list[list[tuple[int, float, float]]]:
    """``detect_peers`` with line of sight given: ``line_of_sight[i, j]`` bool [n, n] says
    whether i could see j were it in range (poses [n, 3], world frame)."""
    n = len(poses)
    delta = poses[None, :, :2] - poses[:, None, :2]  # [i, j, 2]: j seen from i
    distance = np.hypot(delta[..., 0], delta[..., 1])
    bearing = np.arctan2(delta[..., 1], delta[..., 0]) - poses[:, None, 2]
    noise = rng.standard_normal((n, n, 2))
    visible = (distance <= params.max_range_m) & ~np.eye(n, dtype=bool) & line_of_sight
    ranges = np.maximum(distance + params.range_noise_std_m * noise[..., 0], 0.0)
    bearings = _wrap(bearing + params.bearing_noise_std_rad * noise[..., 1])
    return [
        [(int(j), float(ranges[i, j]), float(bearings[i, j])) for j in np.nonzero(visible[i])[0]]
        for i in range(n)
    ]
