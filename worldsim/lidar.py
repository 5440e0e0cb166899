"""Ray casting of a planar laser against wall segments and circular robots (numpy, float64).

Agrees with pymunk's ``segment_query_first`` to ~1e-12 m (tests/worldsim/test_lidar.py) and is
several times faster because all beams of a robot are cast at once against the walls within
range. Pure: no pymunk, no state.
"""

from __future__ import annotations

import numpy as np


def cast_rays(
    pose,
    angles,
    max_range: float,
    walls: np.ndarray,
    circles: np.ndarray | None = None,
    circle_radius: float = 0.25,
) -> np.ndarray:
    """Ranges (m) of beams from ``pose`` (x, y, theta; world frame).

    ``angles`` [k] beam directions in the sensor frame (rad); ``walls`` [m, 4] segments
    (x1, y1, x2, y2); ``circles`` [n, 2] centres of other robots (exclude the sensing robot).
    A beam with no hit within ``max_range`` returns ``max_range``.
    """
    x, y, th = float(pose[0]), float(pose[1]), float(pose[2])
    walls = np.asarray(walls, float).reshape(-1, 4)
    # Only segments whose bounding box comes within max_range of the sensor can be hit.
    near = (
        (np.minimum(walls[:, 0], walls[:, 2]) <= x + max_range)
        & (np.maximum(walls[:, 0], walls[:, 2]) >= x - max_range)
        & (np.minimum(walls[:, 1], walls[:, 3]) <= y + max_range)
        & (np.maximum(walls[:, 1], walls[:, 3]) >= y - max_range)
    )
    w = walls[near]
    phi = th + np.asarray(angles, float)
    dx, dy = np.cos(phi)[:, None], np.sin(phi)[:, None]  # [k, 1]
    ranges = np.full(phi.shape, float(max_range))
    if len(w):
        ax, ay = w[:, 0] - x, w[:, 1] - y  # [m]
        ex, ey = w[:, 2] - w[:, 0], w[:, 3] - w[:, 1]
        den = dx * ey - dy * ex  # [k, m]
        with np.errstate(divide="ignore", invalid="ignore"):
            t = (ax * ey - ay * ex) / den
            u = (ax * dy - ay * dx) / den
        ok = (t >= 0.0) & (u >= 0.0) & (u <= 1.0)
        ranges = np.minimum(ranges, np.where(ok, t, np.inf).min(axis=1))
    if circles is not None and len(circles):
        c = np.asarray(circles, float).reshape(-1, 2)
        fx, fy = x - c[:, 0], y - c[:, 1]  # [n]
        b = dx * fx + dy * fy  # [k, n]
        disc = b * b - (fx * fx + fy * fy - circle_radius**2)
        with np.errstate(invalid="ignore"):
            tc = -b - np.sqrt(disc)
        okc = (disc >= 0.0) & (tc >= 0.0)
        ranges = np.minimum(ranges, np.where(okc, tc, np.inf).min(axis=1))
    return ranges
