"""Test maps with a known relative transform, built from a floor plan without SLAM.

A robot's map in its own frame f is the occupancy grid of scans cast (``worldsim.lidar``)
from viewpoints in a region of the plan, inserted (``agent.core.slam.mapping.insert_scan``) at
the viewpoints expressed in frame f, optionally with pose noise. Two such maps of frames a
and b relate by the exact ``T_a_b = T_a_world * T_world_b``.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from agent.core.slam.mapping import MappingParams, empty_grid, insert_scan
from protocol.grid import GridGeometry, occupancy_int8
from protocol.se2 import compose, inverse, transform_points, wrap
from worldsim.floorplan import FloorPlan, robot_reachable_mask
from worldsim.lidar import cast_rays

BEAMS = np.linspace(-np.pi / 2, np.pi / 2, 181)  # the simulator's 180 degree laser
RANGE_MAX_M = 10.0


def viewpoints(
    plan: FloorPlan, center_xy, radius_m: float, n: int, rng: np.random.Generator, clearance_m: float = 0.4
) -> np.ndarray:
    """``n`` poses (x, y, theta) [n, 3], world frame, at reachable places within ``radius_m``
    of ``center_xy`` at least ``clearance_m`` from walls, headings uniform."""
    raster, clearance, reachable = robot_reachable_mask(plan)
    rows, cols = np.nonzero(reachable & (clearance >= clearance_m))
    xy = raster.geometry.center_of(rows, cols)
    near = np.hypot(xy[:, 0] - center_xy[0], xy[:, 1] - center_xy[1]) <= radius_m
    xy = xy[near]
    if len(xy) < n:
        raise ValueError(f"only {len(xy)} reachable cells within {radius_m} m of {center_xy}")
    pick = xy[rng.choice(len(xy), n, replace=False)]
    return np.column_stack([pick, rng.uniform(-np.pi, np.pi, n)])


def map_from_views(
    plan: FloorPlan,
    views_world: np.ndarray,
    T_f_world,
    rng: np.random.Generator,
    pose_noise=(0.0, 0.0),
    range_noise_m: float = 0.02,
    resolution_m: float = 0.05,
) -> tuple[np.ndarray, GridGeometry]:
    """ROS int8 map and geometry, in frame f, of scans from ``views_world`` [n, 3]; each pose
    is perturbed by Gaussian noise of std ``pose_noise`` = (xy m, theta rad) before insertion."""
    T_f_world = np.asarray(T_f_world, float)
    first = compose(T_f_world, views_world[0])
    grid = empty_grid(resolution_m, first[:2], 6.0)
    params = MappingParams()
    for view in views_world:
        ranges = cast_rays(view, BEAMS, RANGE_MAX_M, plan.walls)
        hit = ranges < RANGE_MAX_M
        ranges = np.where(hit, ranges + rng.normal(0.0, range_noise_m, len(ranges)), ranges)
        noise = np.array([*rng.normal(0.0, pose_noise[0], 2), rng.normal(0.0, pose_noise[1])])
        pose_f = compose(T_f_world, view) + noise
        grid, _ = insert_scan(grid, pose_f, ranges, BEAMS, RANGE_MAX_M, params)
    return occupancy_int8(grid.logodds), grid.geometry


def known_centre(occupancy: np.ndarray, geometry: GridGeometry) -> np.ndarray:
    """The mean of a map's known cell centres (m, the map's frame)."""
    rows, cols = np.nonzero(occupancy >= 0)
    return geometry.center_of(rows, cols).mean(axis=0)


def transform_error(T, T_true) -> tuple[float, float]:
    """How far T is from T_true: (translation m, |heading| degrees) of T_true^-1 T."""
    error = compose(inverse(np.asarray(T_true, float)), np.asarray(T, float))
    return math.hypot(error[0], error[1]), abs(math.degrees(float(wrap(error[2]))))


def relative(T_a_world, T_b_world) -> np.ndarray:
    """T_a_b of two frames given each frame's T_f_world."""
    return compose(np.asarray(T_a_world, float), inverse(np.asarray(T_b_world, float)))


def resampled_copy(
    occupancy: np.ndarray,
    geometry: GridGeometry,
    T_a_b,
    center_b,
    half_size_m: float,
    keep_radius_m: float,
    noise_fraction: float,
    rng: np.random.Generator,
):
    """Map a seen from frame b: a square grid of side 2 ``half_size_m`` around ``center_b``
    (m, frame b) whose cells take the value of a's cell under their centre moved by T_a_b
    (nearest cell), cropped to ``keep_radius_m`` around ``center_b`` (unknown beyond), with
    ``noise_fraction`` of the known cells given a random known value (free or occupied)."""
    res = geometry.resolution
    n = int(round(2 * half_size_m / res))
    geom_b = GridGeometry(res, center_b[0] - half_size_m, center_b[1] - half_size_m, n, n)
    rows, cols = np.mgrid[0:n, 0:n]
    centres_b = geom_b.center_of(rows.reshape(-1), cols.reshape(-1))
    r, c = geometry.cell_of(transform_points(T_a_b, centres_b))
    inside = geometry.inside(r, c)
    values = np.full(n * n, -1, np.int8)
    values[inside] = occupancy[r[inside], c[inside]]
    far = np.hypot(centres_b[:, 0] - center_b[0], centres_b[:, 1] - center_b[1]) > keep_radius_m
    values[far] = -1
    known = np.flatnonzero(values >= 0)
    noisy = rng.choice(known, int(noise_fraction * len(known)), replace=False)
    values[noisy] = np.where(rng.random(len(noisy)) < 0.5, 0, 100).astype(np.int8)
    return values.reshape(n, n), geom_b


class RobotMap(NamedTuple):
    """A robot's map in its own frame and where that frame lies."""

    occupancy: np.ndarray  # ROS int8 [rows, cols]
    geometry: GridGeometry
    T_map_world: np.ndarray  # (x m, y m, theta rad)
    views_world: np.ndarray  # [n, 3] the poses the map was seen from, world frame


def robot_map(plan, centre, radius_m: float, n: int, seed: int) -> RobotMap:
    """A map of ``n`` views within ``radius_m`` of ``centre`` (world frame, m), in the
    robot's own frame (its first view, at a random heading)."""
    rng = np.random.default_rng(seed)
    views = viewpoints(plan, centre, radius_m, n, rng)
    T_map_world = inverse(views[0])
    occupancy, geometry = map_from_views(plan, views, T_map_world, rng, pose_noise=(0.01, 0.003))
    return RobotMap(occupancy, geometry, T_map_world, views)
