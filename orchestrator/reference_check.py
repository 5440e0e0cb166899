"""How self-consistent a reference trajectory is: an indicative floor of the relation error.

The corrected logs' poses come from another SLAM (GMapping for csail-corrected), so they carry
errors of their own, and a relation between two reference poses carries both. This check
measures them without any estimate: each reference scan is matched (Gauss-Newton on the
likelihood field, ``scanmatch.refine_pose``) to a small map of its ``neighbours`` reference
scans on each side drawn at their reference poses, starting at its own reference pose. The
distance and turn by which the match moves the pose say how well the reference pose fits the
poses around it. They include the matcher's own error and are indicative only: a relation
error near these figures is at what the reference can resolve.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from agent.core.mapping import MappingParams, empty_grid, insert_scan
from agent.core.scanmatch import MatchParams, field_from_grid, refine_pose, scan_points
from agent.core.se2 import between


@dataclass(frozen=True)
class ReferenceCheckParams:
    neighbours: int = 2              # reference scans on each side drawn into the map
    resolution_m: float = 0.05       # cell size of that map, m
    half_size_m: float = 8.0         # its half side around the checked pose, m
    range_max_m: float = 30.0        # longer readings count as no return, m
    prior_sigma_xy_m: float = 1.0    # a loose prior at the reference pose, m ...
    prior_sigma_theta_rad: float = 1.0  # ... rad

    def __post_init__(self):
        if self.neighbours < 1:
            raise ValueError("ReferenceCheckParams: neighbours must be >= 1")
        for name in ("resolution_m", "half_size_m", "range_max_m", "prior_sigma_xy_m", "prior_sigma_theta_rad"):
            if not getattr(self, name) > 0.0:
                raise ValueError(f"ReferenceCheckParams: {name} must be > 0")


def reference_corrections(ranges: np.ndarray, angles: np.ndarray, poses: np.ndarray,
                          params: ReferenceCheckParams = ReferenceCheckParams(),
                          matching: MatchParams = MatchParams()) -> np.ndarray:
    """Per reference pose, (distance m, |turn| rad) by which matching its scan to its
    neighbours' scans at their reference poses moves it. ``ranges`` [n, k] m of the reference
    scans, ``angles`` [k] rad (laser at the robot origin), ``poses`` [n, 3] T_map_robot."""
    ranges, poses = np.asarray(ranges, float), np.asarray(poses, float)
    if ranges.ndim != 2 or poses.shape != (len(ranges), 3) or ranges.shape[1] != len(angles):
        raise ValueError(f"reference_corrections: need ranges [n, k], angles [k] and poses [n, 3], got "
                         f"{ranges.shape}, {np.shape(angles)} and {poses.shape}")
    clipped = np.minimum(ranges, params.range_max_m)
    mapping = MappingParams()
    out = np.full((len(poses), 2), np.nan)
    for k in range(len(poses)):
        near = [j for j in range(k - params.neighbours, k + params.neighbours + 1) if j != k and 0 <= j < len(poses)]
        if not near:
            continue
        grid = empty_grid(params.resolution_m, poses[k, :2], params.half_size_m)
        for j in near:
            grid, _ = insert_scan(grid, poses[j], clipped[j], angles, params.range_max_m, mapping)
        points = scan_points(clipped[k], angles, params.range_max_m)
        if len(points) == 0:
            continue
        matched = refine_pose(field_from_grid(grid, matching), points, poses[k], poses[k],
                              (params.prior_sigma_xy_m, params.prior_sigma_theta_rad), matching)
        step = between(poses[k], matched)
        out[k] = (math.hypot(step[0], step[1]), abs(step[2]))
    return out
