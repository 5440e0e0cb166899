"""How well map b, moved into frame a by ``T_a_b``, fits map a (pure numpy).

Picture distance (thesis eq. 2, after Birk and Carpin):
``psi = sum_c d(a, b, c) + d(b, a, c)`` over c in {occupied, free}, where ``d(m1, m2, c)``
is the mean, over the cells of class c of m1, of the Manhattan distance to the nearest
cell of class c of m2 (eq. 1). It is evaluated by moving m1's cell centres into m2's grid
and reading m2's distance map at the cell they land in; distances are capped, lower on
m2's unseen cells (see ``distance_maps``), and reported in metres (cells x cell size). Lower is
better, 0 is a perfect fit.

Acceptance index (eq. 4): over cell pairs known in both maps, ``agr`` counts
occupied-on-occupied and free-on-free, ``dis`` occupied-on-free (either way round);
``omega = agr / (agr + dis)``, 0 when ``agr`` is 0. Every count here is taken both ways
(b's cells into a's grid and a's cells into b's grid) and summed, so the evidence of
(a, b, T_a_b) equals that of (b, a, T_b_a).

The index alone does not tell right from wrong merges (thin walls one cell off count as
disagreement; a small overlap of free space agrees with anything), so ``MergeEvidence``
carries more: the overlap area, the length of wall in the overlap, the rate of walls of
one map lying in the other's free space farther than a tolerance from any of its walls,
how firmly the walls pin the transform down (``least_constraint_m``), and, filled in by a
search, the margin over the best distinct other solution and the distance from the prior.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy import ndimage

from agent.core.align.distance_maps import MapLevel
from protocol.se2 import compose, inverse, transform_points

OCCUPIED, FREE = 0, 1  # class index of MapLevel.distance


def landing_cells(level_to: MapLevel, points_from: np.ndarray, T_to_from: np.ndarray) -> np.ndarray:
    """Flat cell indices int32 [K, n] (into one class plane of ``level_to.distance``) where
    points [n, 2] (m, frame "from") land under each of the transforms [K, 3] T_to_from. A
    point outside the grid lands on the nearest border cell (unknown ground)."""
    g = level_to.geometry
    T = np.asarray(T_to_from, np.float64).reshape(-1, 3)
    inv = 1.0 / g.resolution
    c, s = np.cos(T[:, 2]) * inv, np.sin(T[:, 2]) * inv
    points_t = np.asarray(points_from, np.float32).T  # [2, n]
    col = np.column_stack([c, -s]).astype(np.float32) @ points_t  # [K, n] grid columns
    col += ((T[:, 0] - g.origin_x) * inv).astype(np.float32)[:, None]
    row = np.column_stack([s, c]).astype(np.float32) @ points_t
    row += ((T[:, 1] - g.origin_y) * inv).astype(np.float32)[:, None]
    flat = np.empty(col.shape, np.int32)
    col_index = np.empty(col.shape, np.int32)
    np.clip(row, 0, g.rows - 1, out=flat, casting="unsafe")  # truncation = floor here
    np.clip(col, 0, g.cols - 1, out=col_index, casting="unsafe")
    flat *= g.cols
    flat += col_index
    return flat


def one_way_distance(level_to: MapLevel, level_from: MapLevel, T_to_from: np.ndarray) -> np.ndarray:
    """``sum_c d(from, to, c)`` for transforms [K, 3] T_to_from -> float64 [K], metres: the
    per-class mean capped distance from ``level_from``'s points to the nearest cell of the
    same class of ``level_to``. A class with no points in ``level_from`` adds 0."""
    flat = landing_cells(level_to, level_from.points, T_to_from)
    n_occ = len(level_from.occupied_points)
    flat[:, n_occ:] += level_to.geometry.rows * level_to.geometry.cols  # the free plane
    values = level_to.distance.reshape(-1)[flat]
    total = np.zeros(len(flat))
    for part in (values[:, :n_occ], values[:, n_occ:]):
        if part.shape[1]:
            total += part.sum(axis=1, dtype=np.int64) / part.shape[1]
    return total * level_to.geometry.resolution


def picture_distance(level_a: MapLevel, level_b: MapLevel, T_a_b: np.ndarray) -> np.ndarray:
    """Eq. (2) [K] (m) of ``level_b`` moved by each of the transforms [K, 3] T_a_b against
    ``level_a``, both ways and both classes."""
    T_a_b = np.asarray(T_a_b, np.float64).reshape(-1, 3)
    return one_way_distance(level_a, level_b, T_a_b) + one_way_distance(level_b, level_a, inverse(T_a_b))


@dataclass(frozen=True)
class OverlapCounts:
    """Cell counts of one map's known cells moved into another map's grid ("one way")."""

    occupied_on_occupied: int
    free_on_free: int
    occupied_on_free: int  # a wall of "from" on free space of "to" (any distance to its walls)
    free_on_occupied: int
    free_on_known: int  # free cells of "from" landing on known cells of "to"
    occupied_on_known: int  # occupied cells of "from" landing on known cells of "to"
    wall_contradictions: int  # occupied cells of "from" on free cells of "to" farther than the
    # tolerance from every occupied cell of "to"
    distance_sum_cells: tuple[float, float]  # sum over occupied / free cells of "from" of the
    # capped distance to the same class of "to", cells
    class_cells: tuple[int, int]  # how many occupied / free cells "from" has


def class_cells(level: MapLevel) -> tuple[np.ndarray, np.ndarray]:
    """Metric centres (float32 [n, 2], m, the level's frame) of every occupied and every
    free cell of ``level``."""
    g = level.geometry
    out = []
    for cls in (OCCUPIED, FREE):
        flat = np.flatnonzero(level.distance[cls].reshape(-1) == 0)
        xy = np.empty((len(flat), 2), np.float32)
        xy[:, 0] = g.origin_x + (flat % g.cols + 0.5) * g.resolution
        xy[:, 1] = g.origin_y + (flat // g.cols + 0.5) * g.resolution
        out.append(xy)
    return out[0], out[1]


def overlap_counts(
    level_to: MapLevel, cells_from: tuple[np.ndarray, np.ndarray], T_to_from, tolerance_cells: int
) -> OverlapCounts:
    """Counts of the occupied and free cells ``cells_from`` (``class_cells`` of the other
    level) moved by T_to_from [3] into ``level_to``."""
    to_occ = level_to.distance[OCCUPIED].reshape(-1)
    to_free = level_to.distance[FREE].reshape(-1)
    walls = landing_cells(level_to, cells_from[OCCUPIED], T_to_from)[0]
    floor = landing_cells(level_to, cells_from[FREE], T_to_from)[0]
    walls_on_occ, walls_on_free = to_occ[walls] == 0, to_free[walls] == 0
    floor_on_occ, floor_on_free = to_occ[floor] == 0, to_free[floor] == 0
    return OverlapCounts(
        occupied_on_occupied=int(walls_on_occ.sum()),
        free_on_free=int(floor_on_free.sum()),
        occupied_on_free=int(walls_on_free.sum()),
        free_on_occupied=int(floor_on_occ.sum()),
        free_on_known=int((floor_on_occ | floor_on_free).sum()),
        occupied_on_known=int((walls_on_occ | walls_on_free).sum()),
        wall_contradictions=int((walls_on_free & (to_occ[walls] > tolerance_cells)).sum()),
        distance_sum_cells=(
            float(to_occ[walls].sum(dtype=np.int64)),
            float(to_free[floor].sum(dtype=np.int64)),
        ),
        class_cells=(len(walls), len(floor)),
    )


def _matched_walls(level_to: MapLevel, walls: np.ndarray, T_to_from, tolerance_cells: int) -> np.ndarray:
    """The wall centres ``walls`` [n, 2] (m, frame "from") lying within the tolerance of a
    wall of "to" under T_to_from [3]."""
    flat = landing_cells(level_to, walls, T_to_from)[0]
    return walls[level_to.distance[OCCUPIED].reshape(-1)[flat] <= tolerance_cells]


def _moves(pivot_xy: np.ndarray, shift_m: float, turn_rad: float) -> np.ndarray:
    """Small motions [10, 3] of frame a: ``shift_m`` along 8 directions and +-``turn_rad``
    about ``pivot_xy`` (m, frame a)."""
    angles = np.arange(8) * (np.pi / 4)
    shifts = np.column_stack([shift_m * np.cos(angles), shift_m * np.sin(angles), np.zeros(8)])
    turns = []
    for turn in (turn_rad, -turn_rad):
        c, s = math.cos(turn), math.sin(turn)
        turns.append(
            [
                pivot_xy[0] - (c * pivot_xy[0] - s * pivot_xy[1]),
                pivot_xy[1] - (s * pivot_xy[0] + c * pivot_xy[1]),
                turn,
            ]
        )
    return np.vstack([shifts, np.array(turns)])


def least_constraint_m(
    level_a: MapLevel,
    level_b: MapLevel,
    T_a_b,
    tolerance_cells: int,
    shift_m: float,
    turn_rad: float,
    walls_a=None,
    walls_b=None,
) -> float:
    """How firmly the walls pin T_a_b [3] down, m: of the walls of either map lying within
    the tolerance of the other's walls, the length (m, mean of the two ways) that no longer
    does when frame b moves ``shift_m`` (m) in any of 8 directions or turns +-``turn_rad``
    (rad) about the matched walls' centre, for the motion that keeps the most. Near 0: some
    motion keeps the fit (a featureless corridor); 0 when no wall matches. ``walls_a`` /
    ``walls_b``: the levels' occupied ``class_cells`` when already known."""
    T_a_b = np.asarray(T_a_b, np.float64)
    walls_a = class_cells(level_a)[OCCUPIED] if walls_a is None else walls_a
    walls_b = class_cells(level_b)[OCCUPIED] if walls_b is None else walls_b
    walls_b = _matched_walls(level_a, walls_b, T_a_b, tolerance_cells)
    walls_a = _matched_walls(level_b, walls_a, inverse(T_a_b), tolerance_cells)
    total = len(walls_a) + len(walls_b)
    if total == 0:
        return 0.0
    pivot = np.vstack([walls_a, transform_points(T_a_b, walls_b)]).mean(axis=0)
    moved = compose(_moves(pivot, shift_m, turn_rad), T_a_b)  # [10, 3] moved T_a_b
    still = np.zeros(len(moved))
    if len(walls_b):
        flat = landing_cells(level_a, walls_b, moved)
        still += (level_a.distance[OCCUPIED].reshape(-1)[flat] <= tolerance_cells).sum(axis=1)
    if len(walls_a):
        flat = landing_cells(level_b, walls_a, inverse(moved))
        still += (level_b.distance[OCCUPIED].reshape(-1)[flat] <= tolerance_cells).sum(axis=1)
    return float(0.5 * (total - still.max()) * level_a.geometry.resolution)


@dataclass(frozen=True)
class MergeEvidence:
    """Every number behind a merge verdict for T_a_b; "both ways" = b's cells into a's grid
    and a's cells into b's grid.

    - acceptance_index: omega of eq. 4, 0..1.
    - agreement_cells / disagreement_cells: its agr and dis, cell pairs summed both ways.
    - overlap_m2: area known in both maps, m^2 (mean of the two ways).
    - shared_wall_m: length of one map's walls lying on the other's known cells, m (mean of
      the two ways; cells x cell size).
    - wall_contradiction_rate: of one map's walls on the other's known cells, the fraction
      on its free space farther than the tolerance from any of its walls; the larger of the
      two ways, 0..1 (1 when no wall lies on known cells). With map a's robot's path: one
      way, b's walls on the known cells of a near that path (``observed_near``), where
      enough of them land.
    - least_constraint_m: ``least_constraint_m``, m.
    - picture_distance_m: eq. 2 on every cell at the evidence level (the maps' own cells), m.
    - runner_up_picture_distance_m: the search's eq. 2 (on its point subsets, m) of the best
      solution distinct from the chosen one; nan when none was found or without search.
    - ambiguity_margin: (runner-up - best) / runner-up of the search's eq. 2, 0..1; 1 when
      no distinct solution was found; nan without search.
    - prior_sigmas: Mahalanobis distance of the transform from the centre of the search's
      gate, sigmas; nan without search or without gate.
    - candidates_evaluated: transforms the search scored (0 without search).
    - meeting_contradiction_rate: ``wall_contradiction_rate`` of the two maps cut to the
      disc around the point where the robots met (``strategies.meeting_contradictions``);
      nan without a meeting point, or with too little wall in the disc to judge."""

    acceptance_index: float
    agreement_cells: int
    disagreement_cells: int
    overlap_m2: float
    shared_wall_m: float
    wall_contradiction_rate: float
    least_constraint_m: float
    picture_distance_m: float
    runner_up_picture_distance_m: float = math.nan
    ambiguity_margin: float = math.nan
    prior_sigmas: float = math.nan
    candidates_evaluated: int = 0
    meeting_contradiction_rate: float = math.nan


def acceptance_index(agreement: int, disagreement: int) -> float:
    """Eq. (4): agr / (agr + dis), 0 when agr is 0."""
    if agreement < 0 or disagreement < 0:
        raise ValueError(f"acceptance_index: counts must be >= 0, got {agreement}, {disagreement}")
    return 0.0 if agreement == 0 else agreement / (agreement + disagreement)


def observed_near(level: MapLevel, path_xy: np.ndarray, within_m: float) -> np.ndarray:
    """bool [rows, cols]: the level's cells within ``within_m`` (m) of a position of
    ``path_xy`` [n, 2] (m, the level's frame), where the map's robot has been: seen from
    close by and from many viewpoints, where a free cell is free (no long ray through a gap,
    past a corner or through glass), unless the place itself changed."""
    g = level.geometry
    xy = np.asarray(path_xy, float).reshape(-1, 2)
    col = np.floor((xy[:, 0] - g.origin_x) / g.resolution).astype(np.int64)
    row = np.floor((xy[:, 1] - g.origin_y) / g.resolution).astype(np.int64)
    inside = (col >= 0) & (col < g.cols) & (row >= 0) & (row < g.rows)
    if not inside.any():
        return np.zeros((g.rows, g.cols), bool)
    away = np.ones((g.rows, g.cols), bool)
    away[row[inside], col[inside]] = False
    return ndimage.distance_transform_edt(away) * g.resolution <= within_m


def observed_contradictions(
    level_to: MapLevel, walls_from: np.ndarray, T_to_from, tolerance_cells: int, observed: np.ndarray
) -> tuple[int, int]:
    """(contradictions, walls): of the walls ``walls_from`` [n, 2] (m, frame "from"), how
    many land on known cells of ``level_to`` marked ``observed`` (``observed_near``), and how
    many of those on its free space farther than the tolerance from any of its walls."""
    flat = landing_cells(level_to, walls_from, T_to_from)[0]
    near = observed.reshape(-1)[flat]
    to_occ = level_to.distance[OCCUPIED].reshape(-1)[flat]
    on_free = level_to.distance[FREE].reshape(-1)[flat] == 0
    known = near & (on_free | (to_occ == 0))
    return int((known & on_free & (to_occ > tolerance_cells)).sum()), int(known.sum())


def merge_evidence(
    level_a: MapLevel,
    level_b: MapLevel,
    T_a_b,
    tolerance_cells: int,
    contradiction_depth_cells: int,
    probe_shift_m: float,
    probe_turn_rad: float,
    observed_a: np.ndarray | None = None,
    observed_min_walls: int = 1,
) -> MergeEvidence:
    """The evidence (no search numbers) of T_a_b [3] from every cell of the two levels,
    which must have the same cell size (normally the maps' own). ``tolerance_cells``: a wall
    this close (Manhattan, cells) to a wall of the other map matches it;
    ``contradiction_depth_cells``: a wall on the other map's free space contradicts it only
    farther than this (Manhattan, cells) from every wall of the other map; ``probe_shift_m``
    (m) / ``probe_turn_rad`` (rad): the motions of ``least_constraint_m``. ``observed_a``
    (bool [rows, cols] of level a, ``observed_near`` its robot's path): the wall
    contradictions are taken one way, b's walls on a's free space where a's robot has been
    (the other end judges the other way on its own path), not both ways on every cell; but
    both ways on every cell when fewer than ``observed_min_walls`` of b's walls land there."""
    T_a_b = np.asarray(T_a_b, np.float64)
    if T_a_b.shape != (3,) or not np.all(np.isfinite(T_a_b)):
        raise ValueError(f"T_a_b must be 3 finite numbers (x m, y m, theta rad), got {T_a_b!r}")
    res = level_a.geometry.resolution
    if not math.isclose(res, level_b.geometry.resolution, rel_tol=1e-9):
        raise ValueError(f"merge_evidence: cell sizes differ ({res} m vs {level_b.geometry.resolution} m)")
    cap = min(level_a.cap_cells, level_b.cap_cells)
    for name, cells in (
        ("tolerance_cells", tolerance_cells),
        ("contradiction_depth_cells", contradiction_depth_cells),
    ):
        if not 0 <= cells < cap:
            raise ValueError(f"merge_evidence: {name} must be 0..cap-1 ({cap - 1}), got {cells}")
    cells_a, cells_b = class_cells(level_a), class_cells(level_b)
    ba = overlap_counts(level_a, cells_b, T_a_b, contradiction_depth_cells)
    ab = overlap_counts(level_b, cells_a, inverse(T_a_b), contradiction_depth_cells)
    agreement = sum(w.occupied_on_occupied + w.free_on_free for w in (ba, ab))
    disagreement = sum(w.occupied_on_free + w.free_on_occupied for w in (ba, ab))
    walls_on_known = ba.occupied_on_known + ab.occupied_on_known
    rates = [w.wall_contradictions / w.occupied_on_known for w in (ba, ab) if w.occupied_on_known]
    contradiction_rate = max(rates) if rates else 1.0
    if observed_a is not None:
        near, walls = observed_contradictions(
            level_a, cells_b[OCCUPIED], T_a_b, contradiction_depth_cells, observed_a
        )
        if walls >= max(1, observed_min_walls):
            contradiction_rate = near / walls
    psi = sum(
        total / count
        for w in (ba, ab)
        for total, count in zip(w.distance_sum_cells, w.class_cells, strict=True)
        if count > 0
    )
    return MergeEvidence(
        acceptance_index=acceptance_index(agreement, disagreement),
        agreement_cells=agreement,
        disagreement_cells=disagreement,
        overlap_m2=0.5
        * (ba.free_on_known + ba.occupied_on_known + ab.free_on_known + ab.occupied_on_known)
        * res
        * res,
        shared_wall_m=0.5 * walls_on_known * res,
        wall_contradiction_rate=contradiction_rate,
        least_constraint_m=least_constraint_m(
            level_a,
            level_b,
            T_a_b,
            tolerance_cells,
            probe_shift_m,
            probe_turn_rad,
            cells_a[OCCUPIED],
            cells_b[OCCUPIED],
        ),
        picture_distance_m=psi * res,
    )
