"""A reference and an estimate, both checked against the laser scans themselves.

The corrected logs' poses come from another SLAM (GMapping for csail-corrected), so a relation
error against them mixes the estimate's errors with the reference's. This check re-measures
every neighbour relation of the reference (consecutive reference scans i, i + 1) from the two
scans alone, with a matcher that shares nothing with the SLAM's (which matches scans to
submaps on a likelihood field): point-to-line ICP of scan i + 1's endpoints onto scan i's
(``icp_point_to_line``: nearest neighbours by scipy's cKDTree, normals from each endpoint's
``normal_neighbours`` nearest endpoints, Cauchy weights). ICP starts from two seeds, neither
of them the estimate: the reference's relative pose and the odometry's; the fit of the lower
residual is kept, and a pair whose fit leaves more than ``max_residual_m`` is left out (its
scans do not pin their motion).

Against these scan relations, both trajectories get the same relation error
(``relations.relation_errors``) and a count of the relations they miss by more than
``disagree_m`` or ``disagree_deg``. Where the reference is further from the scans than the
estimate is, its own errors dominate the relation error against it. Two scans ~1 m apart
pin their relative pose well indoors; in the open (fr-campus) about a quarter of the pairs
fit too loosely to count. Indicative, like ``reference_check``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from agent.core.slam.matching.scan_matcher import scan_points
from orchestrator.scoring.relations import KIND_NEIGHBOUR, Relations, relation_errors, relation_residuals
from protocol.params import Params, at_least, non_negative, positive
from protocol.se2 import between, transform_points, wrap


@dataclass(frozen=True)
class ScanCheckParams(Params):
    """Which endpoints the check uses, its ICP, which pairs count and when a trajectory
    disagrees with a scan relation."""

    range_max_m: float = positive(30.0)  # longer readings are left out (far, sparse endpoints)
    min_range_m: float = non_negative(0.1)  # shorter ones too (self-hits)
    normal_neighbours: int = at_least(6, 2)  # endpoints a normal is fitted to
    cauchy_scale_m: float = positive(0.05)  # Cauchy weight scale on point-to-line residuals
    max_pair_distance_m: float = positive(0.5)  # farther nearest neighbours carry no weight
    residual_cap_m: float = positive(0.1)  # a fit's residual: mean point-to-line distance capped here
    iterations: int = at_least(40, 1)  # most Gauss-Newton iterations
    tolerance: float = positive(1e-6)  # stop when a step is below this: |dx| + |dy| m + |dtheta| rad
    min_points: int = at_least(20, 3)  # a scan with fewer endpoints gives no relation
    # nor does a pair whose best fit leaves more residual (two scans that do not pin their
    # motion: outdoors, ~25 % of pairs)
    max_residual_m: float = positive(0.05)
    disagree_m: float = positive(0.1)  # a trajectory misses a scan relation by more than this ...
    disagree_deg: float = positive(3.0)  # ... or this


def line_normals(points: np.ndarray, tree: cKDTree, neighbours: int) -> np.ndarray:
    """Unit normals [n, 2] of the line through each point's ``neighbours`` nearest points
    (the smallest principal axis of their scatter); ``tree`` is built on ``points`` [n, 2]."""
    k = min(neighbours, len(points))
    _, index = tree.query(points, k=k)
    near = points[index.reshape(len(points), k)]
    centred = near - near.mean(axis=1, keepdims=True)
    _, vectors = np.linalg.eigh(np.einsum("nki,nkj->nij", centred, centred))
    return vectors[:, :, 0]


def _fit_residual(
    tree, points_a, normals_a, points_b, T_a_b, params
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    placed = transform_points(T_a_b, points_b)
    distance, j = tree.query(placed)
    residual = np.sum((placed - points_a[j]) * normals_a[j], axis=1)
    return placed, j, np.where(distance <= params.max_pair_distance_m, residual, np.nan)


def icp_point_to_line(
    points_a: np.ndarray,
    tree_a: cKDTree,
    normals_a: np.ndarray,
    points_b: np.ndarray,
    T_start,
    params: ScanCheckParams,
) -> tuple[np.ndarray, float]:
    """T_a_b (x m, y m, theta rad) placing ``points_b`` [m, 2] on the lines of ``points_a``
    [n, 2] (``tree_a`` and ``normals_a`` built on them), from ``T_start``; and the fit's
    residual: the mean |point-to-line distance| (m) of b's points, each capped at
    ``residual_cap_m`` (a point with no neighbour within ``max_pair_distance_m`` counts the cap)."""
    T = np.array(T_start, float)
    for _ in range(params.iterations):
        placed, j, r = _fit_residual(tree_a, points_a, normals_a, points_b, T, params)
        weight = np.where(np.isnan(r), 0.0, 1.0 / (1.0 + (np.nan_to_num(r) / params.cauchy_scale_m) ** 2))
        n = normals_a[j]
        c, s = math.cos(T[2]), math.sin(T[2])
        d_placed = np.column_stack(
            [-s * points_b[:, 0] - c * points_b[:, 1], c * points_b[:, 0] - s * points_b[:, 1]]
        )
        J = np.column_stack([n[:, 0], n[:, 1], np.sum(n * d_placed, axis=1)])
        H = (J * weight[:, None]).T @ J + 1e-9 * np.eye(3)
        step = -np.linalg.solve(H, (J * weight[:, None]).T @ np.nan_to_num(r))
        T += step
        T[2] = wrap(T[2])
        if abs(step[0]) + abs(step[1]) + abs(step[2]) < params.tolerance:
            break
    _, _, r = _fit_residual(tree_a, points_a, normals_a, points_b, T, params)
    return T, float(
        np.mean(np.minimum(np.nan_to_num(np.abs(r), nan=params.residual_cap_m), params.residual_cap_m))
    )


def scan_relations(
    ranges: np.ndarray,
    angles: np.ndarray,
    seeds: list[np.ndarray],
    params: ScanCheckParams = ScanCheckParams(),
) -> tuple[np.ndarray, np.ndarray]:
    """For consecutive scans (``ranges`` [n, k] m, ``angles`` [k] rad or each scan's own
    [n, k], laser at the robot origin): T_i_(i+1) [n - 1, 3] by ICP from each seed (each
    [n - 1, 3] relative poses), the lower residual kept; and whether each was measured (bool
    [n - 1]: both scans have ``min_points`` endpoints and the kept fit's residual is at most
    ``max_residual_m``)."""
    ranges = np.asarray(ranges, float)
    angles = np.asarray(angles, float)
    if ranges.ndim != 2 or angles.shape[-1] != ranges.shape[1] or not seeds:
        raise ValueError(
            f"scan_relations: need ranges [n, k] with k = {angles.shape[-1]} and a seed, got {ranges.shape}"
        )
    angles = np.broadcast_to(angles, ranges.shape)
    for seed in seeds:
        if np.shape(seed) != (len(ranges) - 1, 3):
            raise ValueError(
                f"scan_relations: each seed must be [{len(ranges) - 1}, 3], got {np.shape(seed)}"
            )
    points = [
        scan_points(r, a, params.range_max_m, params.min_range_m) for r, a in zip(ranges, angles, strict=True)
    ]
    out = np.zeros((max(len(ranges) - 1, 0), 3))
    measured = np.zeros(len(out), bool)
    for i in range(len(out)):
        a, b = points[i], points[i + 1]
        if len(a) < params.min_points or len(b) < params.min_points:
            continue
        tree = cKDTree(a)
        normals = line_normals(a, tree, params.normal_neighbours)
        fits = [icp_point_to_line(a, tree, normals, b, seed[i], params) for seed in seeds]
        out[i], residual = min(fits, key=lambda fit: fit[1])
        measured[i] = residual <= params.max_residual_m
    return out, measured


SCAN_FIGURES = (
    "trans_error_mean_m",
    "trans_error_median_m",
    "rot_error_mean_deg",
    "rot_error_median_deg",
    "disagreeing",
)


def _figures(relations: Relations, t_s, poses, params: ScanCheckParams) -> dict:
    """``SCAN_FIGURES`` of a trajectory against the scan relations: mean and median errors
    (m, deg) and how many relations it misses by more than the ``disagree_*`` bounds."""
    errors = relation_errors(relations, t_s, poses)
    trans, rot_deg, _ = relation_residuals(relations, t_s, poses)
    return {
        "trans_error_mean_m": errors.trans_error_mean_m,
        "trans_error_median_m": float(np.median(trans)),
        "rot_error_mean_deg": errors.rot_error_mean_deg,
        "rot_error_median_deg": float(np.median(rot_deg)),
        "disagreeing": int(np.count_nonzero((trans > params.disagree_m) | (rot_deg > params.disagree_deg))),
    }


def scan_check(
    ranges: np.ndarray,
    angles: np.ndarray,
    ref_t_s,
    ref_poses,
    odom_poses,
    est_t_s,
    est_poses,
    params: ScanCheckParams = ScanCheckParams(),
) -> dict:
    """The reference's and the estimate's relation errors against the scan relations of the
    reference scans (``ranges`` [n, k] m of the n reference scans, ``angles`` [k] rad or each
    scan's [n, k], ``ref_t_s`` [n] s and ``ref_poses`` [n, 3] of the reference, ``odom_poses``
    [n, 3] the odometry at those scans (a log without a reference passes its odometry as both:
    one seed); the estimate ``est_t_s`` [m] s, ``est_poses`` [m, 3] in any frame):
    ``{"relations", "estimate": {...}, "reference": {...}}`` (see ``_figures``)."""
    ref_poses, odom_poses = np.asarray(ref_poses, float), np.asarray(odom_poses, float)
    if len(ref_poses) < 3 or np.shape(odom_poses) != ref_poses.shape:
        raise ValueError(
            f"scan_check: need 3 or more reference poses and odometry of the same shape, got "
            f"{ref_poses.shape} and {np.shape(odom_poses)}"
        )
    seeds = [between(ref_poses[:-1], ref_poses[1:])]
    if not np.array_equal(ref_poses, odom_poses):
        seeds.append(between(odom_poses[:-1], odom_poses[1:]))
    T, measured = scan_relations(ranges, angles, seeds, params)
    ref_t_s = np.asarray(ref_t_s, float)
    relations = Relations(
        ref_t_s[:-1][measured],
        ref_t_s[1:][measured],
        T[measured],
        np.full(int(measured.sum()), KIND_NEIGHBOUR, np.int8),
        "scan relations",
    )
    return {
        "relations": len(relations),
        "estimate": _figures(relations, est_t_s, est_poses, params),
        "reference": _figures(relations, ref_t_s, ref_poses, params),
    }
