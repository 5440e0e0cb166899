"""The 8 x 6 m test room the SLAM unit tests scan: a half wall, a box and a slanted wall."""

import math

import numpy as np

from agent.core.slam.mapping import LogOddsGrid, MappingParams, empty_grid, insert_scan
from worldsim.lidar import cast_rays

BEAMS = np.linspace(-math.pi / 2, math.pi / 2, 181)  # rad, robot frame
RANGE_MAX = 10.0  # m
ROOM = np.array(
    [
        (0, 0, 8, 0),
        (8, 0, 8, 6),
        (8, 6, 0, 6),
        (0, 6, 0, 0),
        (5, 0, 5, 2.5),
        (1.5, 4, 2.5, 4),
        (2.5, 4, 2.5, 4.6),
        (2.5, 4.6, 1.5, 4.6),
        (1.5, 4.6, 1.5, 4),
        (6, 6, 8, 4.5),
    ],
    float,
)  # walls (x1, y1, x2, y2), m


def noisy_scan(pose, rng: np.random.Generator, walls=ROOM) -> np.ndarray:
    """Ranges (m) from ``pose`` (x, y, theta), returns with 2 cm of Gaussian noise."""
    ranges = cast_rays(pose, BEAMS, RANGE_MAX, walls)
    hit = ranges < RANGE_MAX
    ranges[hit] += rng.normal(0.0, 0.02, hit.sum())
    return np.minimum(ranges, RANGE_MAX)


def room_grid(poses, rng: np.random.Generator) -> LogOddsGrid:
    """A 5 cm grid of the room scanned from ``poses``."""
    grid = empty_grid(0.05, (4.0, 3.0), 5.0)
    for pose in poses:
        grid, _ = insert_scan(grid, pose, noisy_scan(pose, rng), BEAMS, RANGE_MAX, MappingParams())
    return grid
