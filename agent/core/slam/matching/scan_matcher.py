"""Scan-to-map matching on a likelihood field (pure numpy).

The field holds, per grid cell, the Euclidean distance (m) from the cell centre to the
nearest obstacle cell, truncated at ``field_max_distance_m``. A scan is matched by
Gauss-Newton on the bilinearly interpolated distances of its endpoints, started from the
predicted pose and weighted by a Gaussian prior around it; when that match is poor or had
to move the pose implausibly far, a correlative (exhaustive lattice) search around the
prediction finds a better start. The result carries a quality (inlier fraction) so the
caller can fall back to odometry.

The field is kept fresh by ``refreshed_field``, which recomputes only the cells within
reach of the obstacle cells that changed; it gives exactly what ``field_from_grid`` would.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from agent.core.slam.mapping import CellWindow, LogOddsGrid
from agent.core.slam.matching.branch_and_bound import rotated_scans
from protocol.grid import OCC_ABOVE, GridGeometry
from protocol.params import Params, at_least, non_negative, positive
from protocol.se2 import wrap


@dataclass(frozen=True)
class MatchParams(Params):
    """Scan matcher settings."""

    occupied_above: float = OCC_ABOVE  # a cell with log-odds above this is an obstacle
    field_max_distance_m: float = positive(0.3)  # field distances are truncated here, m (<= 100 cells)
    search_xy_m: float = non_negative(0.2)  # correlative search half-width in x and y, m (whole cells)
    search_theta_rad: float = non_negative(0.07)  # correlative search half-width in heading, rad
    search_theta_step_rad: float = positive(0.0087)  # heading step of the correlative search, rad
    refine_iterations: int = at_least(12, 1)  # most Gauss-Newton iterations per refinement
    # stop when a step is below this: |dx, dy| m + |dtheta| rad
    refine_tolerance_m: float = positive(1e-4)
    point_sigma_m: float = positive(0.05)  # expected distance of a matched endpoint to the map, m
    robust_scale_m: float = positive(0.03)  # final Cauchy weight scale on endpoint distances, m
    robust_scale_start_m: float = positive(0.2)  # first iteration's Cauchy scale, halved per iteration, m
    inlier_distance_m: float = positive(0.1)  # an endpoint this close to an obstacle is an inlier, m
    # search when refining from the prior scores below this (above 1: always) ...
    search_below_quality: float = 0.7
    search_beyond_sigmas: float = positive(3.0)  # ... or moves the pose more than this many prior sigmas


@dataclass(frozen=True)
class LikelihoodField:
    """Truncated distance (m, float32 [rows, cols]) from each cell centre to the nearest
    obstacle cell of a grid with the same ``geometry``; ``max_distance_m`` is the truncation.
    The field owns its array and makes it read-only on construction."""

    geometry: GridGeometry
    distance: np.ndarray
    max_distance_m: float

    def __post_init__(self):
        self.distance.setflags(write=False)


@dataclass(frozen=True)
class MatchResult:
    """``pose``: matched T_map_robot; ``quality``: fraction of endpoints within
    ``inlier_distance_m`` of an obstacle (0..1); ``searched``: the correlative search ran."""

    pose: np.ndarray
    quality: float
    searched: bool


def _max_cells(resolution_m: float, params: MatchParams) -> int:
    cells = int(round(params.field_max_distance_m / resolution_m))
    if not 1 <= cells <= 100:
        raise ValueError(f"MatchParams: field_max_distance_m is {cells} cells, need 1..100")
    return cells


def truncated_distance_cells(obstacle: np.ndarray, max_cells: int) -> np.ndarray:
    """Euclidean distance (in cells, float32) from each cell to the nearest ``True`` cell of
    ``obstacle`` [rows, cols], truncated at ``max_cells``. Exact: a 1-D pass down the columns
    then a lower envelope over at most ``max_cells`` rows either side along each row."""
    dtype = np.uint8 if (max_cells + 1) ** 2 + max_cells**2 <= 255 else np.uint32
    beyond = dtype(max_cells + 1)
    along = np.where(obstacle, dtype(0), beyond)
    one = dtype(1)
    for _ in range(max_cells):  # exact 1-D distance, truncated
        np.minimum(along[1:], along[:-1] + one, out=along[1:])
        np.minimum(along[:-1], along[1:] + one, out=along[:-1])
    squared = along * along
    best = squared.copy()
    for j in range(1, max_cells + 1):
        jj = dtype(j * j)
        np.minimum(best[:, j:], squared[:, :-j] + jj, out=best[:, j:])
        np.minimum(best[:, :-j], squared[:, j:] + jj, out=best[:, :-j])
    out = np.sqrt(best, dtype=np.float32)
    np.minimum(out, np.float32(max_cells), out=out)
    return out


def field_from_grid(grid: LogOddsGrid, params: MatchParams) -> LikelihoodField:
    """The likelihood field of the whole grid."""
    res = grid.geometry.resolution
    cells = _max_cells(res, params)
    distance = truncated_distance_cells(grid.logodds > params.occupied_above, cells) * np.float32(res)
    return LikelihoodField(grid.geometry, distance, cells * res)


def refreshed_field(
    field: LikelihoodField, grid: LogOddsGrid, changed: CellWindow, params: MatchParams
) -> LikelihoodField:
    """The field of ``grid`` given that ``field`` was the field of a grid differing from it
    only inside ``changed``. Recomputes only around the cells whose obstacle status flipped;
    rebuilds everything if the grid geometry changed (growth)."""
    if field.geometry != grid.geometry:
        return field_from_grid(grid, params)
    g = grid.geometry
    cells = _max_cells(g.resolution, params)
    rows, cols = changed.slices
    flipped = (grid.logodds[rows, cols] > params.occupied_above) != (field.distance[rows, cols] == 0.0)
    r_idx, c_idx = np.nonzero(flipped)
    if len(r_idx) == 0:
        return field

    def span(lo, hi, margin, n):
        return max(lo - margin, 0), min(hi + margin, n)

    # Cells within `cells` of a flipped cell may change; they depend on obstacles within
    # `cells` of themselves.
    out_r = span(changed.row0 + r_idx.min(), changed.row0 + r_idx.max() + 1, cells, g.rows)
    out_c = span(changed.col0 + c_idx.min(), changed.col0 + c_idx.max() + 1, cells, g.cols)
    in_r = span(*out_r, cells, g.rows)
    in_c = span(*out_c, cells, g.cols)
    obstacle = grid.logodds[in_r[0] : in_r[1], in_c[0] : in_c[1]] > params.occupied_above
    local = truncated_distance_cells(obstacle, cells) * np.float32(g.resolution)
    distance = field.distance.copy()
    distance[out_r[0] : out_r[1], out_c[0] : out_c[1]] = local[
        out_r[0] - in_r[0] : out_r[1] - in_r[0], out_c[0] - in_c[0] : out_c[1] - in_c[0]
    ]
    return LikelihoodField(g, distance, field.max_distance_m)


def scan_points(ranges, angles, range_max: float, min_range_m: float = 0.0) -> np.ndarray:
    """Endpoints [n, 2] (robot frame, m) of the beams with a return (min_range_m <= r < range_max)."""
    ranges = np.asarray(ranges, float)
    angles = np.asarray(angles, float)
    keep = (ranges >= min_range_m) & (ranges < range_max)
    r, a = ranges[keep], angles[keep]
    return np.stack([r * np.cos(a), r * np.sin(a)], axis=-1)


def _sample(field: LikelihoodField, x: np.ndarray, y: np.ndarray):
    """Bilinear distance (m) and its gradient (d/dx, d/dy) at map points; outside the
    field the distance is the truncation value and the gradient zero."""
    g = field.geometry
    u = (x - g.origin_x) / g.resolution - 0.5
    v = (y - g.origin_y) / g.resolution - 0.5
    c0 = np.floor(u)
    r0 = np.floor(v)
    inside = (c0 >= 0) & (c0 < g.cols - 1) & (r0 >= 0) & (r0 < g.rows - 1)
    fu = np.where(inside, u - c0, 0.0)
    fv = np.where(inside, v - r0, 0.0)
    flat = np.where(inside, r0 * g.cols + c0, 0).astype(np.int64)
    D = field.distance.reshape(-1)
    d00, d01 = D[flat], D[flat + 1]
    d10, d11 = D[flat + g.cols], D[flat + g.cols + 1]
    d = (1 - fv) * ((1 - fu) * d00 + fu * d01) + fv * ((1 - fu) * d10 + fu * d11)
    ddx = ((1 - fv) * (d01 - d00) + fv * (d11 - d10)) / g.resolution
    ddy = ((1 - fu) * (d10 - d00) + fu * (d11 - d01)) / g.resolution
    return (np.where(inside, d, field.max_distance_m), np.where(inside, ddx, 0.0), np.where(inside, ddy, 0.0))


def _rotated(points: np.ndarray, theta: float):
    cos, sin = math.cos(theta), math.sin(theta)
    return cos * points[:, 0] - sin * points[:, 1], sin * points[:, 0] + cos * points[:, 1]


def match_quality(field: LikelihoodField, points: np.ndarray, T_map_robot, params: MatchParams) -> float:
    """Fraction of ``points`` (robot frame) lying within ``inlier_distance_m`` of an obstacle
    when placed at ``T_map_robot``; 0 for an empty scan."""
    if len(points) == 0:
        return 0.0
    rx, ry = _rotated(points, float(T_map_robot[2]))
    d, _, _ = _sample(field, T_map_robot[0] + rx, T_map_robot[1] + ry)
    return float(np.mean(d < params.inlier_distance_m))


def _normal_equations(
    field: LikelihoodField, points: np.ndarray, pose: np.ndarray, scale: float, params: MatchParams
) -> tuple[np.ndarray, np.ndarray]:
    """Gauss-Newton system (H [3, 3], b [3]) of the endpoint distances at ``pose`` with
    Cauchy weights of ``scale`` (m)."""
    rx, ry = _rotated(points, pose[2])
    d, gx, gy = _sample(field, pose[0] + rx, pose[1] + ry)
    weights = params.point_sigma_m**-2 / (1.0 + (d / scale) ** 2)
    J = np.empty((3, len(d)))  # rows: d/dx, d/dy, d/dtheta of each distance
    J[0], J[1], J[2] = gx, gy, gy * rx - gx * ry
    Jw = J * weights
    return Jw @ J.T, Jw @ d


def _information(sigma) -> np.ndarray:
    sigma_xy_m, sigma_theta_rad = (float(v) for v in sigma)
    if not (sigma_xy_m > 0.0 and sigma_theta_rad > 0.0):
        raise ValueError(f"prior_sigma must be two positive numbers (m, rad), got {sigma!r}")
    return np.diag([sigma_xy_m**-2, sigma_xy_m**-2, sigma_theta_rad**-2])


def refine_pose(
    field: LikelihoodField, points: np.ndarray, T_start, T_prior, prior_sigma, params: MatchParams
) -> np.ndarray:
    """Gauss-Newton on the endpoint distances from ``T_start`` with Cauchy weights whose
    scale halves each iteration from ``robust_scale_start_m`` down to ``robust_scale_m`` (a
    wide basin first, outliers ignored at the end), plus a Gaussian prior at ``T_prior``
    with standard deviations ``prior_sigma`` = (xy in m, theta in rad). ``points`` [n, 2]
    in the robot frame. Returns the refined T_map_robot."""
    pose = np.array(T_start, float)
    prior = np.asarray(T_prior, float)
    prior_info = _information(prior_sigma)
    scale = max(params.robust_scale_start_m, params.robust_scale_m)
    for _ in range(params.refine_iterations):
        H, b = _normal_equations(field, points, pose, scale, params)
        error = pose - prior
        error[2] = wrap(error[2])
        step = -np.linalg.solve(H + prior_info, b + prior_info @ error)
        pose += step
        pose[2] = wrap(pose[2])
        if scale > params.robust_scale_m:
            scale = max(0.5 * scale, params.robust_scale_m)
        elif math.hypot(step[0], step[1]) + abs(step[2]) < params.refine_tolerance_m:
            break
    return pose


def correlative_search(
    field: LikelihoodField, points: np.ndarray, T_prior, params: MatchParams
) -> np.ndarray:
    """The pose on the lattice around ``T_prior`` (whole-cell shifts up to ``search_xy_m``,
    heading steps up to ``search_theta_rad``) minimising the summed truncated distance of
    the endpoints (nearest cell; outside the grid counts as the truncation distance).

    Fast path: per heading the endpoint cells are computed once and every shift is an integer
    offset into the field padded by twice the shift range."""
    g = field.geometry
    prior = np.asarray(T_prior, float)
    n_xy = int(round(params.search_xy_m / g.resolution))
    rotated = rotated_scans(points, prior, params.search_theta_rad, params.search_theta_step_rad)
    col = np.floor((rotated.x - g.origin_x) / g.resolution).astype(np.int64) + 2 * n_xy  # [A, n]
    row = np.floor((rotated.y - g.origin_y) / g.resolution).astype(np.int64) + 2 * n_xy
    padded = np.pad(field.distance, 2 * n_xy, constant_values=np.float32(field.max_distance_m))
    width = padded.shape[1]
    # A base cell farther than n_xy from the grid sees only the outside whatever the shift.
    near = (row >= n_xy) & (row < g.rows + 3 * n_xy) & (col >= n_xy) & (col < g.cols + 3 * n_xy)
    base = np.where(near, row * width + col, n_xy * width + n_xy)  # any cell with a full margin
    shifts = np.arange(-n_xy, n_xy + 1)
    offsets = (shifts[:, None] * width + shifts[None, :]).reshape(-1)  # [dy, dx] flattened
    values = padded.reshape(-1)[base[:, :, None] + offsets]  # [A, n, S]
    values = np.where(near[:, :, None], values, np.float32(field.max_distance_m))
    cost = values.sum(axis=1, dtype=np.float64)  # [A, S]
    a, k = np.unravel_index(int(np.argmin(cost)), cost.shape)
    dy, dx = shifts[k // len(shifts)], shifts[k % len(shifts)]
    return np.array([prior[0] + dx * g.resolution, prior[1] + dy * g.resolution, wrap(rotated.thetas[a])])


def match_scan(
    field: LikelihoodField, points: np.ndarray, T_prior, prior_sigma, params: MatchParams
) -> MatchResult:
    """Match endpoints ``points`` [n, 2] (robot frame, m) to the field. ``T_prior`` is the
    predicted T_map_robot, ``prior_sigma`` its standard deviations (xy in m, theta in rad).
    Refines from the prior; if that scores below ``search_below_quality`` or had to move
    the pose more than ``search_beyond_sigmas`` prior standard deviations, the prior is
    suspect:
    search the lattice around it, refine from the best cell with the prior widened to the
    search window, and keep the better of the two matches."""
    prior = np.asarray(T_prior, float)
    if len(points) == 0:
        return MatchResult(prior.copy(), 0.0, False)
    pose = refine_pose(field, points, prior, prior, prior_sigma, params)
    quality = match_quality(field, points, pose, params)
    correction = pose - prior
    pulled = max(
        math.hypot(correction[0], correction[1]) / float(prior_sigma[0]),
        abs(float(wrap(correction[2]))) / float(prior_sigma[1]),
    )
    if quality >= params.search_below_quality and pulled <= params.search_beyond_sigmas:
        return MatchResult(pose, quality, False)
    start = correlative_search(field, points, prior, params)
    wide = (
        max(float(prior_sigma[0]), params.search_xy_m),
        max(float(prior_sigma[1]), params.search_theta_rad),
    )
    searched_pose = refine_pose(field, points, start, prior, wide, params)
    searched_quality = match_quality(field, points, searched_pose, params)
    if searched_quality > quality:
        return MatchResult(searched_pose, searched_quality, True)
    return MatchResult(pose, quality, True)
