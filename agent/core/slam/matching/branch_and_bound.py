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
from typing import NamedTuple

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
    for pooled in maps:
        pooled.setflags(write=False)
    return ScorePyramid(geometry, tuple(maps), margin)


class RotatedScans(NamedTuple):
    """A scan at every heading of a lattice: ``thetas`` [A] the headings (rad), ``x`` and
    ``y`` [A, n] the endpoints placed at the centre's position and each heading (m)."""

    thetas: np.ndarray
    x: np.ndarray
    y: np.ndarray


def rotated_scans(
    points: np.ndarray, center: np.ndarray, half_width_rad: float, step_rad: float
) -> RotatedScans:
    """The endpoints ``points`` [n, 2] (robot frame, m) at ``center``'s position, turned to
    every heading ``center[2]`` + k ``step_rad`` within ``half_width_rad``."""
    n_th = int(round(half_width_rad / step_rad))
    thetas = center[2] + np.arange(-n_th, n_th + 1) * step_rad
    cos, sin = np.cos(thetas)[:, None], np.sin(thetas)[:, None]
    x = center[0] + cos * points[:, 0] - sin * points[:, 1]  # [A, n]
    y = center[1] + sin * points[:, 0] + cos * points[:, 1]
    return RotatedScans(thetas, x, y)


class DiscreteScans(NamedTuple):
    """The scan on the search lattice: ``thetas`` [A] the headings; ``base`` [A, n] each
    endpoint's cell at zero shift, a flat index into the pyramid's maps (rows of ``width``
    cells); ``window_cells`` the largest shift in x and y, cells."""

    thetas: np.ndarray
    base: np.ndarray
    width: int
    window_cells: int


class Candidates(NamedTuple):
    """Blocks of lattice poses: ``heading`` [k] an index into the headings, (``dy``, ``dx``)
    [k] the shift (cells) of each block's first pose; a block of level L covers the shifts
    dy .. dy + 2^L - 1 and dx .. dx + 2^L - 1 at its heading."""

    heading: np.ndarray
    dy: np.ndarray
    dx: np.ndarray

    def taken(self, index) -> Candidates:
        """The candidates at ``index`` (a mask, a slice or indices)."""
        return Candidates(self.heading[index], self.dy[index], self.dx[index])


class Prior(NamedTuple):
    """The Gaussian factor of a pose's offset from the centre: ``theta_factor`` [A] that of
    each heading, ``cells_sq`` (resolution / sigma_xy)^2, the exponent's weight per squared
    cell of shift."""

    theta_factor: np.ndarray
    cells_sq: float


class Exclusion(NamedTuple):
    """Shifts within ``radius_sq_cells`` (cells^2) of the shift (``y_cells``, ``x_cells``)
    are not returned."""

    y_cells: float
    x_cells: float
    radius_sq_cells: float


class Scoring(NamedTuple):
    """What a search scores its candidates with."""

    pyramid: ScorePyramid
    scans: DiscreteScans
    prior: Prior | None
    exclusion: Exclusion | None


class Best(NamedTuple):
    """The best single pose so far: ``score`` (the endpoints' summed score x 255, times the
    prior's factor) and the pose, ``heading`` index and shift (``dy``, ``dx``) in cells."""

    score: float
    heading: int
    dy: int
    dx: int


def discrete_scans(
    pyramid: ScorePyramid, points: np.ndarray, center: np.ndarray, params: CorrelativeParams
) -> DiscreteScans:
    """The endpoints ``points`` [n, 2] at every heading of the window around ``center``, as
    cells of the pyramid's maps (a cell far outside the map is clamped to one that sees only
    padding at every shift)."""
    g = pyramid.geometry
    n_xy = window_cells(g, params)
    rotated = rotated_scans(points, center, params.window_theta_rad, params.theta_step_rad)
    top = 1 << (params.levels - 1)
    reach = n_xy + top + 1  # a base cell this far outside sees only padding
    col = np.clip(
        np.floor((rotated.x - g.origin_x) / g.resolution).astype(np.int64), -reach, g.cols + reach - 1
    )
    row = np.clip(
        np.floor((rotated.y - g.origin_y) / g.resolution).astype(np.int64), -reach, g.rows + reach - 1
    )
    width = pyramid.maps[0].shape[1]
    base = (row + pyramid.margin) * width + (col + pyramid.margin)  # [A, n]
    return DiscreteScans(rotated.thetas, base, width, n_xy)


def top_candidates(scans: DiscreteScans, levels: int) -> Candidates:
    """Every block of the coarsest level (``levels`` - 1), at every heading."""
    starts = np.arange(-scans.window_cells, scans.window_cells + 1, 1 << (levels - 1))
    dy, dx = (a.reshape(-1) for a in np.meshgrid(starts, starts, indexing="ij"))
    headings = len(scans.thetas)
    return Candidates(np.repeat(np.arange(headings), len(dy)), np.tile(dy, headings), np.tile(dx, headings))


def children(candidates: Candidates, level: int, window_cells: int) -> Candidates:
    """The blocks of level ``level`` - 1 that make up each block of ``level``, within the
    window."""
    half = 1 << (level - 1)
    heading = np.repeat(candidates.heading, 4)
    dy = (candidates.dy[:, None] + np.array([0, 0, half, half])).reshape(-1)
    dx = (candidates.dx[:, None] + np.array([0, half, 0, half])).reshape(-1)
    keep = (dy <= window_cells) & (dx <= window_cells)
    return Candidates(heading[keep], dy[keep], dx[keep])


def scores(scoring: Scoring, candidates: Candidates, level: int) -> np.ndarray:
    """Each candidate block's bound at ``level``: the endpoints' summed max-pooled scores,
    times the prior's factor at the block's pose nearest the centre; at level 0 (single
    poses, exact scores) an excluded pose scores -1."""
    scans, prior, exclusion = scoring.scans, scoring.prior, scoring.exclusion
    flat = scoring.pyramid.maps[level].reshape(-1)
    shift = candidates.dy * scans.width + candidates.dx
    total = flat[scans.base[candidates.heading] + shift[:, None]].sum(axis=1, dtype=np.int64)
    if prior is not None:
        last = (1 << level) - 1  # the block covers offsets dy..dy+last, dx..dx+last
        nearest_dy = np.clip(0, candidates.dy, candidates.dy + last)
        nearest_dx = np.clip(0, candidates.dx, candidates.dx + last)
        offset_sq = nearest_dy * nearest_dy + nearest_dx * nearest_dx
        total = total * (prior.theta_factor[candidates.heading] * np.exp(-0.5 * prior.cells_sq * offset_sq))
    if level == 0 and exclusion is not None:
        apart_sq = (candidates.dy - exclusion.y_cells) ** 2 + (candidates.dx - exclusion.x_cells) ** 2
        total = np.where(apart_sq <= exclusion.radius_sq_cells, -1, total)
    return total


def _best_of(candidates: Candidates, candidate_scores: np.ndarray, k: int) -> Best:
    return Best(candidate_scores[k], int(candidates.heading[k]), int(candidates.dy[k]), int(candidates.dx[k]))


def greedy_descent(
    scoring: Scoring, top: Candidates, top_scores: np.ndarray, levels: int
) -> tuple[Best, int]:
    """A first exact score to prune with: from the best top block into its best child, level
    by level, down to a single pose. (that pose, bounds computed)"""
    k = int(np.argmax(top_scores))
    if levels == 1:
        return _best_of(top, top_scores, k), 0
    path, evaluated = top.taken(slice(k, k + 1)), 0
    for level in range(levels - 1, 0, -1):
        path = children(path, level, scoring.scans.window_cells)
        path_scores = scores(scoring, path, level - 1)
        evaluated += len(path_scores)
        j = int(np.argmax(path_scores))
        path, path_scores = path.taken(slice(j, j + 1)), path_scores[j : j + 1]
    return _best_of(path, path_scores, 0), evaluated


def branch_and_bound(
    scoring: Scoring,
    top: Candidates,
    top_scores: np.ndarray,
    levels: int,
    best: Best,
    threshold: float,
    max_candidates: int,
) -> tuple[Best, int]:
    """Level by level from the top: every block whose bound beats the best exact score so far
    and ``threshold`` (the least score, x 255 n) is split (the ``max_candidates`` best
    bounds of a level at the most); the best single pose of level 0 if it beats ``best``.
    (best pose, bounds and scores computed)"""
    candidates, candidate_scores, evaluated = top, top_scores, 0
    for level in range(levels - 1, 0, -1):
        keep = candidate_scores > max(best.score, threshold - 0.5)
        candidates, candidate_scores = candidates.taken(keep), candidate_scores[keep]
        if len(candidate_scores) > max_candidates:
            order = np.argsort(-candidate_scores, kind="stable")[:max_candidates]
            candidates, candidate_scores = candidates.taken(order), candidate_scores[order]
        if len(candidate_scores) == 0:
            break
        candidates = children(candidates, level, scoring.scans.window_cells)
        candidate_scores = scores(scoring, candidates, level - 1)
        evaluated += len(candidate_scores)
        if level == 1 and len(candidate_scores):
            j = int(np.argmax(candidate_scores))
            if candidate_scores[j] > best.score:
                best = _best_of(candidates, candidate_scores, j)
    return best, evaluated


def _prior(prior: tuple[float, float] | None, thetas: np.ndarray, center: np.ndarray, resolution: float):
    if prior is None:
        return None
    return Prior(np.exp(-0.5 * ((thetas - center[2]) / prior[1]) ** 2), (resolution / prior[0]) ** 2)


def _exclusion(exclude: tuple[np.ndarray, float] | None, center: np.ndarray, resolution: float):
    if exclude is None:
        return None
    return Exclusion(
        (float(exclude[0][1]) - center[1]) / resolution,
        (float(exclude[0][0]) - center[0]) / resolution,
        (float(exclude[1]) / resolution) ** 2,
    )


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
    radius of xy is returned (the best one elsewhere: the runner-up of an earlier search).

    The steps: the scan on the lattice (``discrete_scans``), the coarsest blocks
    (``top_candidates``) and their bounds (``scores``), a first exact score
    (``greedy_descent``), then ``branch_and_bound`` down to the best single pose."""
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
    resolution = pyramid.geometry.resolution
    scans = discrete_scans(pyramid, points, center, params)
    scoring = Scoring(
        pyramid,
        scans,
        _prior(prior, scans.thetas, center, resolution),
        _exclusion(exclude, center, resolution),
    )
    threshold = 255.0 * len(points) * min_score
    top = top_candidates(scans, params.levels)
    top_scores = scores(scoring, top, params.levels - 1)
    first, descended = greedy_descent(scoring, top, top_scores, params.levels)
    best, branched = branch_and_bound(
        scoring, top, top_scores, params.levels, first, threshold, params.max_candidates
    )
    evaluated = len(top_scores) + descended + branched
    if best.score < threshold:
        return CorrelativeMatch(center.copy(), 0.0, evaluated)
    pose = np.array(
        [
            center[0] + best.dx * resolution,
            center[1] + best.dy * resolution,
            (scans.thetas[best.heading] + math.pi) % (2.0 * math.pi) - math.pi,
        ]
    )
    return CorrelativeMatch(pose, float(best.score) / (255.0 * len(points)), evaluated)
