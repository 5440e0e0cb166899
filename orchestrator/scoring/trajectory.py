"""Scores of a run against ground truth (pure; for evaluation only, never fed to agents).

Frames: ``world`` is the simulator's frame; each robot's ``map`` frame is its pose at its
first scan, so ``T_world_map`` is the robot's true pose at that tick.
"""

from __future__ import annotations

import math

import numpy as np

from protocol import se2
from protocol.grid import GridGeometry, free_mask


def covered_cells(
    truth_free_xy: np.ndarray, occupancy: np.ndarray, geometry: GridGeometry, T_world_map
) -> np.ndarray:
    """Which of the truth's reachable free cells (centres ``truth_free_xy`` [n, 2], world
    frame) a map (ROS int8 ``occupancy`` on ``geometry``, map frame) marks free: bool [n]."""
    pts_map = se2.transform_points(se2.inverse(T_world_map), truth_free_xy)
    row, col = geometry.cell_of(pts_map)
    inside = geometry.inside(row, col)
    free = np.zeros(len(pts_map), bool)
    free[inside] = free_mask(occupancy[row[inside], col[inside]])
    return free


def time_to_fraction(t_s, fraction, target: float):
    """First time (s) at which ``fraction`` reaches ``target``, or None."""
    for t, f in zip(t_s, fraction, strict=True):
        if f >= target:
            return float(t)
    return None


def ate_rmse(est_xy: np.ndarray, truth_xy: np.ndarray) -> float:
    """Absolute trajectory error RMSE (m) between matched positions [n, 2] in one frame."""
    if len(est_xy) == 0:
        return float("nan")
    d = np.asarray(est_xy, float) - np.asarray(truth_xy, float)
    return float(np.sqrt((d * d).sum(axis=1).mean()))


def align_se2(est_xy: np.ndarray, truth_xy: np.ndarray) -> np.ndarray:
    """The rigid transform T_truth_est (x, y, theta) minimizing the squared position error
    (Umeyama/Horn without scale), as ``evo_ape --align`` computes it."""
    a, b = np.asarray(est_xy, float), np.asarray(truth_xy, float)
    ca, cb = a.mean(axis=0), b.mean(axis=0)
    h = (a - ca).T @ (b - cb)
    theta = np.arctan2(h[0, 1] - h[1, 0], h[0, 0] + h[1, 1])
    c, s = np.cos(theta), np.sin(theta)
    t = cb - np.array([[c, -s], [s, c]]) @ ca
    return np.array([t[0], t[1], theta])


def content_placement(poses_map: np.ndarray, truth_world: np.ndarray, min_poses: int, min_spread_m: float):
    """T_world_map where a map's content lies: the best rigid fit (``align_se2``) of the
    trajectory it was built from (``poses_map`` [n, 3], map frame) to the true positions. The
    map frame is the robot's start pose, but the SLAM's heading drift before its first loop
    closure turns the whole map about it, so a merge that aligns two maps' content is off
    their start poses' relation by both turns. None with fewer than ``min_poses`` poses or
    positions spread (RMS about their centre) less than ``min_spread_m``: too little to fix
    the rotation."""
    est_xy = np.asarray(poses_map, float).reshape(-1, 3)[:, :2]
    if len(est_xy) < min_poses:
        return None
    if math.sqrt(float(np.mean(np.sum((est_xy - est_xy.mean(axis=0)) ** 2, axis=1)))) < min_spread_m:
        return None
    return align_se2(est_xy, np.asarray(truth_world, float).reshape(-1, 3)[:, :2])


def trajectory_errors(T_world_map, poses_map: np.ndarray, truth_world: np.ndarray) -> dict:
    """ATE of a trajectory ``poses_map`` [n, 3] (map frame) against ``truth_world`` [n, 3]:
    ``known_start`` expresses it in the world through the known start pose (the strict
    figure), ``aligned`` after the best rigid alignment."""
    est_world = se2.compose(np.asarray(T_world_map, float)[None, :], poses_map)
    T = align_se2(poses_map[:, :2], truth_world[:, :2]) if len(poses_map) > 1 else np.zeros(3)
    aligned = se2.transform_points(T, poses_map[:, :2]) if len(poses_map) else poses_map[:, :2]
    return {
        "known_start": ate_rmse(est_world[:, :2], truth_world[:, :2]),
        "aligned": ate_rmse(aligned, truth_world[:, :2]),
        "est_world": est_world,
    }
