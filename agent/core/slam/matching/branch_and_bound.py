"""Wide-window correlative scan matching by branch and bound (pure numpy; after Olson 2009
and Hess et al. 2016, "Real-time loop closure in 2D LIDAR SLAM").

A scan's endpoints are scored against a *score map*: per grid cell a value in [0, 1] (1 on
an obstacle, falling off with the distance to it), 0 outside the map. The score of a pose
is the mean score of the endpoints' cells. The search covers a lattice around a centre
pose: whole-cell shifts up to ``window_xy_m`` in x and y and heading steps up to
``window_theta_rad``. Exhaustive evaluation would cost (shifts x headings x points), so
shifts are grouped in square blocks of 2^k cells: a block's bound is the mean over the
points of the *maximum* score in the block under each point (precomputed max-pooled maps),
an upper bound of every pose in the block. A greedy descent gives a first exact score;
then every block whose bound beats the best exact score so far is split, level by level,
down to single cells. The answer is the exact best lattice pose (when ``max_candidates``
does not cap a level) with its score.

With a ``prior`` (std. devs. of the centre pose), every score is multiplied by the Gaussian
factor exp(-(d^2 / sigma_xy^2 + dtheta^2 / sigma_theta^2) / 2) of its offset from the centre,
so that a scan which leaves a direction unconstrained (a corridor, an open field) stays near
the prediction instead of sliding to an equally good pose at the window's edge. A block's
bound takes the factor of the block's point nearest the centre, so it stays an upper bound.

Score maps are uint8 (score x 255) to keep the pyramid small.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from protocol.grid import GridGeometry
from protocol.params import Params, at_least, non_negative, positive, within


@dataclass(frozen=True)
class CorrelativeParams(Params):
    """Branch-and-bound search settings."""

    window_xy_m: float = non_negative(0.5)  # search half-width in x and y, m (rounded to whole cells)
    window_theta_rad: float = non_negative(0.35)  # search half-width in heading, rad
    theta_step_rad: float = positive(0.0087)  # heading step, rad
    levels: int = within(4, 1, 8)  # block sizes 1, 2, .., 2^(levels-1) cells
    # most blocks expanded per level (keeps the worst case bounded; the best bounds are kept)
    max_candidates: int = at_least(4000, 1)


@dataclass(frozen=True)
class ScorePyramid:
    """Max-pooled score maps of one grid: ``maps[k][r, c]`` (uint8) is the largest score
    of the cells (r + i - margin, c + j - margin), 0 <= i, j < 2^k, of the original map
    (``geometry``), which is padded with zeros by ``margin`` cells on every side."""

    geometry: GridGeometry
    maps: tuple[np.ndarray, ...]
    margin: int


@dataclass(frozen=True)
class CorrelativeMatch:
    """``pose``: best lattice pose (frame of the score map); ``score``: its mean endpoint
    score (0..1); ``evaluated``: bounds and scores computed (a cost measure)."""

    pose: np.ndarray
    score: float
    evaluated: int


def score_map_from_distance(distance_m: np.ndarray, sigma_m: float) -> np.ndarray:
    """uint8 score 255 exp(-d^2 / (2 sigma^2)) of a distance-to-obstacle field (m)."""
    if not sigma_m > 0.0:
        raise ValueError("score_map_from_distance: sigma_m must be > 0")
    d = np.asarray(distance_m, np.float32) / np.float32(sigma_m)
    return np.rint(255.0 * np.exp(-0.5 * d * d)).astype(np.uint8)


def window_cells(geometry: GridGeometry, params: CorrelativeParams) -> int:
    """The search half-width in whole cells."""
    return int(math.ceil(params.window_xy_m / geometry.resolution - 1e-9))


def score_pyramid(score: np.ndarray, geometry: GridGeometry, params: CorrelativeParams) -> ScorePyramid:
    """The pyramid of ``score`` (uint8 [rows, cols] laid out by ``geometry``) for searches
    with ``params``'s window and levels."""
    if score.shape != geometry.shape or score.dtype != np.uint8:
        raise ValueError(
            f"score_pyramid: score must be uint8 {geometry.shape}, got {score.dtype} {score.shape}"
        )
    top = 1 << (params.levels - 1)
    margin = 2 * window_cells(geometry, params) + top + 1
    level = np.pad(score, margin)
    maps = [level]
    for k in range(1, params.levels):
        h = 1 << (k - 1)
        prev = maps[-1]
        level = prev.copy()
        np.maximum(level[:-h], prev[h:], out=level[:-h])
        grown = level.copy()
        np.maximum(grown[:, :-h], level[:, h:], out=grown[:, :-h])
        maps.append(grown)
    for m in maps:
        m.setflags(write=False)
    return ScorePyramid(geometry, tuple(maps), margin)


def search(
    pyramid: ScorePyramid,
    points: np.ndarray,
    T_center,
    params: CorrelativeParams,
    min_score: float = 0.0,
    prior: tuple[float, float] | None = None,
    exclude: tuple[np.ndarray, float] | None = None,
) -> CorrelativeMatch:
    """Best lattice pose around ``T_center`` (x, y, theta in the score map's frame) for the
    endpoints ``points`` [n, 2] (robot frame, m). Poses scoring below ``min_score`` are
    pruned; if none reaches it, the result has score 0 and ``pose`` = ``T_center``.
    ``prior`` (sigma_xy m, sigma_theta rad), if given, weighs each score by the Gaussian
    factor of the pose's offset from ``T_center``; the score returned includes that factor.
    ``exclude`` (xy [2] m, radius m), if given: no pose whose position lies within the
    radius of xy is returned (the best one elsewhere: the runner-up of an earlier search)."""
    center = np.asarray(T_center, float)
    points = np.asarray(points, float)
    if center.shape != (3,) or points.ndim != 2 or points.shape[1:] != (2,):
        raise ValueError(
            f"search: need a centre pose of 3 and points [n, 2], got {center.shape}, {points.shape}"
        )
    if prior is not None and not (prior[0] > 0.0 and prior[1] > 0.0):
        raise ValueError(f"search: prior std. devs. must be > 0, got {prior}")
    if len(points) == 0:
        return CorrelativeMatch(center.copy(), 0.0, 0)
    g = pyramid.geometry
    n_xy = window_cells(g, params)
    n_th = int(round(params.window_theta_rad / params.theta_step_rad))
    thetas = center[2] + np.arange(-n_th, n_th + 1) * params.theta_step_rad
    c, s = np.cos(thetas)[:, None], np.sin(thetas)[:, None]
    px = center[0] + c * points[:, 0] - s * points[:, 1]  # [A, n]
    py = center[1] + s * points[:, 0] + c * points[:, 1]
    top = 1 << (params.levels - 1)
    m = pyramid.margin
    reach = n_xy + top + 1  # a base cell this far outside sees only padding
    col = np.clip(np.floor((px - g.origin_x) / g.resolution).astype(np.int64), -reach, g.cols + reach - 1)
    row = np.clip(np.floor((py - g.origin_y) / g.resolution).astype(np.int64), -reach, g.rows + reach - 1)
    width = pyramid.maps[0].shape[1]
    base = (row + m) * width + (col + m)  # [A, n]
    n = points.shape[0]
    threshold = 255.0 * n * min_score

    # Top level: every block of every heading.
    starts = np.arange(-n_xy, n_xy + 1, top)
    dy, dx = (a.reshape(-1) for a in np.meshgrid(starts, starts, indexing="ij"))
    cand_a = np.repeat(np.arange(len(thetas)), len(dy))
    cand_dy, cand_dx = np.tile(dy, len(thetas)), np.tile(dx, len(thetas))
    evaluated = 0

    if prior is not None:
        cells_sq = (g.resolution / prior[0]) ** 2
        theta_factor = np.exp(-0.5 * ((thetas - center[2]) / prior[1]) ** 2)

    def bounds(level, a, yy, xx):
        flat = pyramid.maps[level].reshape(-1)
        total = flat[base[a] + (yy * width + xx)[:, None]].sum(axis=1, dtype=np.int64)
        if prior is None:
            return total
        last = (1 << level) - 1  # the block covers offsets yy..yy+last, xx..xx+last
        ny, nx = np.clip(0, yy, yy + last), np.clip(0, xx, xx + last)
        return total * (theta_factor[a] * np.exp(-0.5 * cells_sq * (ny * ny + nx * nx)))

    if exclude is not None:
        ex_y = (float(exclude[0][1]) - center[1]) / g.resolution
        ex_x = (float(exclude[0][0]) - center[0]) / g.resolution
        ex_r2 = (float(exclude[1]) / g.resolution) ** 2

    def scored(level, a, yy, xx):
        """``bounds``; at level 0 (single cells, exact scores) excluded candidates at -1."""
        total = bounds(level, a, yy, xx)
        if level == 0 and exclude is not None:
            total = np.where((yy - ex_y) ** 2 + (xx - ex_x) ** 2 <= ex_r2, -1, total)
        return total

    def children(a, yy, xx, level):
        h = 1 << (level - 1)
        ca = np.repeat(a, 4)
        cy = (yy[:, None] + np.array([0, 0, h, h])).reshape(-1)
        cx = (xx[:, None] + np.array([0, h, 0, h])).reshape(-1)
        keep = (cy <= n_xy) & (cx <= n_xy)
        return ca[keep], cy[keep], cx[keep]

    b = scored(params.levels - 1, cand_a, cand_dy, cand_dx)
    evaluated += len(b)
    # Greedy descent from the best top block: a first exact score to prune with.
    best_total, best = -1, None
    k = int(np.argmax(b))
    ga, gy, gx = cand_a[k : k + 1], cand_dy[k : k + 1], cand_dx[k : k + 1]
    for level in range(params.levels - 1, 0, -1):
        ga, gy, gx = children(ga, gy, gx, level)
        gb = scored(level - 1, ga, gy, gx)
        evaluated += len(gb)
        j = int(np.argmax(gb))
        ga, gy, gx = ga[j : j + 1], gy[j : j + 1], gx[j : j + 1]
        if level == 1:
            best_total, best = gb[j], (int(ga[0]), int(gy[0]), int(gx[0]))
    if params.levels == 1:
        best_total, best = b[k], (int(cand_a[k]), int(cand_dy[k]), int(cand_dx[k]))

    # Branch and bound, level by level.
    for level in range(params.levels - 1, 0, -1):
        keep = b > max(best_total, threshold - 0.5)
        cand_a, cand_dy, cand_dx, b = cand_a[keep], cand_dy[keep], cand_dx[keep], b[keep]
        if len(b) > params.max_candidates:
            order = np.argsort(-b, kind="stable")[: params.max_candidates]
            cand_a, cand_dy, cand_dx = cand_a[order], cand_dy[order], cand_dx[order]
        if len(cand_a) == 0:
            break
        cand_a, cand_dy, cand_dx = children(cand_a, cand_dy, cand_dx, level)
        b = scored(level - 1, cand_a, cand_dy, cand_dx)
        evaluated += len(b)
        if level == 1 and len(b):
            j = int(np.argmax(b))
            if b[j] > best_total:
                best_total, best = b[j], (int(cand_a[j]), int(cand_dy[j]), int(cand_dx[j]))

    if best_total < threshold:
        return CorrelativeMatch(center.copy(), 0.0, evaluated)
    a, yy, xx = best
    pose = np.array(
        [
            center[0] + xx * g.resolution,
            center[1] + yy * g.resolution,
            (thetas[a] + math.pi) % (2.0 * math.pi) - math.pi,
        ]
    )
    return CorrelativeMatch(pose, float(best_total) / (255.0 * n), evaluated)
