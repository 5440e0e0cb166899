"""Three robots standing in the test room (``tests.harness.room``), each in its own map frame
(its odometry frame, placed at ``ORIGINS`` in the world), in sight of one another: real SLAM
on ray-cast scans while each turns one full circle on its spot, then its last scan, its SLAM
state and its detector's sightings of the other two, fixed. A test that keeps stepping a
meeting coordinator with them (the scan restamped) has robots that stand still and meet.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np

from agent.core.robot import beam_angles, beams_off_peers
from agent.core.slam.step import SlamParams, SlamState, slam_step
from protocol.messages import LaserScan, PeerSighting
from protocol.se2 import between, compose, inverse, wrap
from tests.harness.room import BEAMS, RANGE_MAX, ROOM
from worldsim.lidar import cast_rays

NAMES = ("r1", "r2", "r3")
ORIGINS = {  # T_world_odom: where each robot stands, and its map frame
    "r1": np.array([2.5, 2.0, 0.3]),
    "r2": np.array([3.5, 3.5, 2.0]),
    "r3": np.array([6.5, 3.5, -2.5]),
}
TURN_RAD = 0.35  # per scan: one full turn in 18 scans
N_SCANS = 20
BODY_RADIUS_M = 0.25


@dataclass(frozen=True, eq=False)
class Standing:
    """A robot after its turn: ``scan`` its last scan, ``slam`` its SLAM state then,
    ``sightings`` of the other robots from its true pose then."""

    scan: LaserScan
    slam: SlamState
    sightings: tuple[PeerSighting, ...]


def true_pose(robot: str, k: int) -> np.ndarray:
    """T_world_robot at scan k."""
    o = ORIGINS[robot]
    return np.array([o[0], o[1], float(wrap(o[2] + TURN_RAD * k))])


def true_T(a: str, b: str) -> np.ndarray:
    """The true T_a_b between the map frames of robots ``a`` and ``b``."""
    return compose(inverse(ORIGINS[a]), ORIGINS[b])


def error_from_truth(a: str, b: str, T_a_b) -> tuple[float, float]:
    """How far ``T_a_b`` is from the true T_a_b: (translation m, |rotation| rad)."""
    d = between(true_T(a, b), np.asarray(T_a_b, float))
    return math.hypot(d[0], d[1]), abs(float(d[2]))


def sighting(robot: str, other: str, k: int) -> PeerSighting:
    p, q = true_pose(robot, k), true_pose(other, k)
    d = q[:2] - p[:2]
    return PeerSighting(other, float(np.hypot(*d)), float(wrap(math.atan2(d[1], d[0]) - p[2])))


def _turn(robot: str) -> Standing:
    rng = np.random.default_rng(NAMES.index(robot))
    others = [o for o in NAMES if o != robot]
    bodies = np.array([ORIGINS[o][:2] for o in others])
    slam = scan = seen = None
    for k in range(1, N_SCANS + 1):
        pose = true_pose(robot, k)
        ranges = cast_rays(pose, BEAMS, RANGE_MAX, ROOM, bodies, BODY_RADIUS_M)
        hit = ranges < RANGE_MAX
        ranges[hit] += rng.normal(0.0, 0.02, hit.sum())
        odom = tuple(float(v) for v in compose(inverse(ORIGINS[robot]), pose))
        scan = LaserScan(
            robot,
            k,
            round(0.1 * k, 6),
            float(BEAMS[0]),
            float(BEAMS[1] - BEAMS[0]),
            RANGE_MAX,
            np.minimum(ranges, RANGE_MAX).astype(np.float32),
            odom,
        )
        seen = tuple(sighting(robot, o, k) for o in others)
        angles = beam_angles(scan)
        keep = beams_off_peers(scan.ranges, angles, [(s.range_m, s.bearing) for s in seen], 0.45)
        slam = slam_step(slam, scan.ranges[keep], angles[keep], RANGE_MAX, scan.odom, SlamParams())
    return Standing(scan, slam, seen)


@functools.cache
def standing_robots() -> dict[str, Standing]:
    """Each robot of NAMES after its turn (built once per process)."""
    return {r: _turn(r) for r in NAMES}
