"""How a robot moved, from its true poses at scan times: the distance it drove and the windows
in which it stood idle (neither moved nor turned). Pure functions of arrays."""

from __future__ import annotations

import math

import numpy as np

from protocol.se2 import wrap


def path_length_m(poses: np.ndarray) -> float:
    """Length (m) of the polyline through the positions of ``poses`` [n, 3] (x m, y m, theta)."""
    xy = np.asarray(poses, float).reshape(-1, 3)[:, :2]
    return float(np.hypot(*np.diff(xy, axis=0).T).sum()) if len(xy) > 1 else 0.0


def idle_windows(
    t_s: np.ndarray, poses: np.ndarray, until_s: float, min_window_s: float, still_m: float, still_rad: float
) -> list[tuple[float, float]]:
    """The (from s, to s) windows before ``until_s`` longer than ``min_window_s`` in which the
    robot stayed within ``still_m`` of where the window began and within ``still_rad`` of its
    heading then. A window begins at a pose and ends at the last pose before one that left
    those bounds (or at the last pose before ``until_s``); the next one begins at that pose."""
    t = np.asarray(t_s, float).ravel()
    p = np.asarray(poses, float).reshape(-1, 3)
    windows = []
    begin = 0
    for i in range(1, len(t) + 1):
        ends = i == len(t) or t[i] > until_s
        if not ends:
            dx, dy = p[i, :2] - p[begin, :2]
            if math.hypot(dx, dy) < still_m and abs(wrap(p[i, 2] - p[begin, 2])) < still_rad:
                continue
        if t[i - 1] - t[begin] > min_window_s:
            windows.append((float(t[begin]), float(t[i - 1])))
        if ends:
            break
        begin = i
    return windows
