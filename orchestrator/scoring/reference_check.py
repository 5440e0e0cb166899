"""How self-consistent a reference trajectory is: an indicative floor of the relation error.

The corrected logs' poses come from another SLAM (GMapping for csail-corrected), so they carry
errors of their own, and a relation between two reference poses carries both. This check
measures them without any estimate: each reference scan is matched (Gauss-Newton on the
likelihood field, ``scan_matcher.refine_pose``) to a small map of its ``neighbours`` reference
scans on each side drawn at their reference poses, starting at its own reference pose
(``rematched_poses``). Two figures follow:

- ``reference_corrections``: the distance and turn by which the match moves each pose, how
  well the reference pose fits the poses around it;
- the relation error of the re-matched poses against the reference's own relations (the
  bench's ``reference_floor_*``): what a trajectory in which every scan agrees with its
  neighbours' scans scores against the reference. An estimate that good locally scores about
  this, so a relation error near it is at what the reference can resolve.

Both include the matcher's own error and are indicative only.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from agent.core.slam.mapping import MappingParams, ScanFootprint, apply_footprint, empty_grid, scan_footprint
from agent.core.slam.matching.scan_matcher import MatchParams, field_from_grid, refine_pose, scan_points
from protocol.grid import GridGeometry
from protocol.params import Params, at_least, positive
from protocol.se2 import between


@dataclass(frozen=True)
class ReferenceCheckParams(Params):
    neighbours: int = at_least(8, 1)  # reference scans on each side drawn into the map
    resolution_m: float = positive(0.05)  # cell size of that map
    half_size_m: float = positive(8.0)  # its half side around the checked pose
    range_max_m: float = positive(30.0)  # longer readings count as no return
    prior_sigma_xy_m: float = positive(1.0)  # a loose prior at the reference pose ...
    prior_sigma_theta_rad: float = positive(1.0)  # ... and in heading


def rematched_poses(
    ranges: np.ndarray,
    angles: np.ndarray,
    poses: np.ndarray,
    params: ReferenceCheckParams = ReferenceCheckParams(),
    matching: MatchParams = MatchParams(),
) -> np.ndarray:
    """Each reference pose [n, 3] (T_map_robot) re-matched to its neighbours' scans drawn at
    their reference poses; nan for a pose with no neighbour or no endpoint.
    ``ranges`` [n, k] m of the reference scans, ``angles`` [k] rad (laser at the robot origin)."""
    ranges, poses = np.asarray(ranges, float), np.asarray(poses, float)
    if ranges.ndim != 2 or poses.shape != (len(ranges), 3) or ranges.shape[1] != len(angles):
        raise ValueError(
            f"rematched_poses: need ranges [n, k], angles [k] and poses [n, 3], got "
            f"{ranges.shape}, {np.shape(angles)} and {poses.shape}"
        )
    clipped = np.minimum(ranges, params.range_max_m)
    mapping = MappingParams()
    lattice = GridGeometry(params.resolution_m, 0.0, 0.0, 1, 1)  # empty_grid puts every grid on it
    footprints: dict[int, ScanFootprint] = {}  # the scans of the sliding window, each drawn once
    out = np.full_like(poses, np.nan)
    for k in range(len(poses)):
        near = [
            j
            for j in range(k - params.neighbours, k + params.neighbours + 1)
            if j != k and 0 <= j < len(poses)
        ]
        for j in [j for j in footprints if j < k - params.neighbours]:
            del footprints[j]
        points = scan_points(clipped[k], angles, params.range_max_m)
        if not near or len(points) == 0:
            continue
        grid = empty_grid(params.resolution_m, poses[k, :2], params.half_size_m)
        for j in near:
            if j not in footprints:
                footprints[j] = scan_footprint(
                    lattice, poses[j], clipped[j], angles, params.range_max_m, mapping
                )
            grid, _ = apply_footprint(grid, footprints[j], mapping)
        out[k] = refine_pose(
            field_from_grid(grid, matching),
            points,
            poses[k],
            poses[k],
            (params.prior_sigma_xy_m, params.prior_sigma_theta_rad),
            matching,
        )
    return out


def reference_corrections(poses: np.ndarray, rematched: np.ndarray) -> np.ndarray:
    """Per reference pose, (distance m, |turn| rad) from ``poses`` [n, 3] to ``rematched``
    [n, 3] (``rematched_poses`` of them)."""
    step = between(np.asarray(poses, float), np.asarray(rematched, float)).reshape(-1, 3)
    return np.column_stack([np.hypot(step[:, 0], step[:, 1]), np.abs(step[:, 2])])
