"""Frontiers: known-free cells next to unknown ones, clustered, each with a reachable goal.

Works on boolean masks of any one grid (the explorer uses the planning grid of
``agent.core.explore.planner``). A frontier cell is a free cell with an unknown 4-neighbour (cells
beyond the grid count as unknown: the map grows there). Frontier cells are clustered
8-connected (``scipy.ndimage.label``); clusters smaller than ``min_cluster_cells`` are
dropped as noise. A cluster's goal is a cell with a finite ``goal_score`` (e.g. reachable) as
few 4-connected steps from the cluster (through passable cells, at most
``goal_reach_cells``) as possible, the least scored of those: a frontier cell itself when one
is reachable, else one a little back (frontier cells often hug walls, inside the inflation).

The work behind a cluster (``frontier_work``): the unknown area within ``reach_m`` of its
frontier cells along 4-connected paths through unknown cells (the map's walls bound it;
beyond the grid is unknown), each unknown cell counted to the cluster nearest to it: a
doorway into an unmapped room gets the room, a corridor's end the corridor ahead, a gap in
a mapped wall little.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import ndimage

from protocol.params import Params, at_least, non_negative

_EIGHT_CONNECTED = np.ones((3, 3), bool)


@dataclass(frozen=True)
class FrontierParams(Params):
    """How frontier cells become clusters with goals (cells of the grid used)."""

    min_cluster_cells: int = at_least(5, 1)  # clusters with fewer frontier cells are dropped
    # a goal lies at most this many 4-connected steps from its cluster
    goal_reach_cells: int = non_negative(3)


@dataclass(frozen=True, eq=False)
class Frontiers:
    """Clusters found on one grid. ``labels`` int32 [rows, cols] (0: no frontier, k: cluster
    k); per cluster k (index k - 1): ``sizes`` int [n] frontier cells, ``goal_rows`` /
    ``goal_cols`` int [n] (-1 where no goal is reachable), ``goal_scores`` float [n] (inf
    where none)."""

    labels: np.ndarray
    sizes: np.ndarray
    goal_rows: np.ndarray
    goal_cols: np.ndarray
    goal_scores: np.ndarray

    @property
    def count(self) -> int:
        return len(self.sizes)


def frontier_mask(free: np.ndarray, unknown: np.ndarray) -> np.ndarray:
    """bool [rows, cols]: free cells with an unknown 4-neighbour (outside the grid is unknown)."""
    if free.shape != unknown.shape:
        raise ValueError(f"free {free.shape} and unknown {unknown.shape} masks differ in shape")
    padded = np.pad(unknown, 1, constant_values=True)
    near_unknown = padded[:-2, 1:-1] | padded[2:, 1:-1] | padded[1:-1, :-2] | padded[1:-1, 2:]
    return free & near_unknown


def _grow_labels(labels: np.ndarray, passable: np.ndarray, steps: int) -> tuple[np.ndarray, np.ndarray]:
    """(``labels`` spread ``steps`` 4-connected steps into unlabelled passable cells, the
    larger label winning where two meet; int steps taken to reach each labelled cell)."""
    grown = labels
    taken = np.zeros(labels.shape, np.int32)
    for step in range(1, steps + 1):
        padded = np.pad(grown, 1)
        neighbour = np.maximum(
            np.maximum(padded[:-2, 1:-1], padded[2:, 1:-1]), np.maximum(padded[1:-1, :-2], padded[1:-1, 2:])
        )
        new = (grown == 0) & passable & (neighbour > 0)
        grown = np.where(new, neighbour, grown)
        taken[new] = step
    return grown, taken


def find_frontiers(
    free: np.ndarray,
    unknown: np.ndarray,
    passable: np.ndarray,
    goal_score: np.ndarray,
    params: FrontierParams,
) -> Frontiers:
    """Frontier clusters of a grid and their goals.

    ``free``, ``unknown``, ``passable`` bool [rows, cols]; ``passable`` cells are those a
    goal search may cross (not occupied). ``goal_score`` float [rows, cols]: finite at the
    cells that may be goals (reachable), lower is better (e.g. path cost, m). Among the cells
    fewest steps from a cluster the least score wins; ties go to the lowest flat index.
    """
    if not free.shape == unknown.shape == passable.shape == goal_score.shape:
        raise ValueError("find_frontiers: free, unknown, passable and goal_score must have one shape")
    labels, count = ndimage.label(frontier_mask(free, unknown), structure=_EIGHT_CONNECTED)
    sizes = np.bincount(labels.ravel(), minlength=count + 1)[1:]
    kept = sizes >= params.min_cluster_cells
    relabel = np.zeros(count + 1, np.int32)
    relabel[1:][kept] = np.arange(1, int(kept.sum()) + 1, dtype=np.int32)
    labels = relabel[labels]
    sizes = sizes[kept]
    n = len(sizes)

    grown, taken = _grow_labels(labels, passable, params.goal_reach_cells)
    candidates = np.flatnonzero((grown > 0) & np.isfinite(goal_score))
    candidate_labels = grown.ravel()[candidates]
    order = np.lexsort((goal_score.ravel()[candidates], taken.ravel()[candidates], candidate_labels))
    best_labels, first = np.unique(candidate_labels[order], return_index=True)
    best = candidates[order[first]]

    goal_rows = np.full(n, -1, np.int64)
    goal_cols = np.full(n, -1, np.int64)
    goal_scores = np.full(n, np.inf)
    goal_rows[best_labels - 1], goal_cols[best_labels - 1] = np.divmod(best, free.shape[1])
    goal_scores[best_labels - 1] = goal_score.ravel()[best]
    return Frontiers(
        labels=labels, sizes=sizes, goal_rows=goal_rows, goal_cols=goal_cols, goal_scores=goal_scores
    )


def frontier_work(labels: np.ndarray, unknown: np.ndarray, resolution: float, reach_m: float) -> np.ndarray:
    """float [n] m^2: per cluster of ``labels`` (int [rows, cols], 0: none, k: cluster k) the
    unknown area (``unknown`` bool [rows, cols], cells ``resolution`` m wide) within
    ``reach_m`` of the cluster's cells along 4-connected paths through unknown cells, beyond
    the grid counting as unknown; a cell within reach of several clusters counts to the
    nearest (the larger label on a tie)."""
    if labels.shape != unknown.shape:
        raise ValueError(f"frontier_work: labels {labels.shape} and unknown {unknown.shape} differ in shape")
    count = int(labels.max(initial=0))
    if count == 0:
        return np.zeros(count)
    steps = int(reach_m / resolution)
    rows, cols = np.nonzero(labels)
    # the cells within reach: the clusters' bounding box grown by ``steps`` (padded beyond the grid)
    window = np.s_[rows.min() : rows.max() + 2 * steps + 1, cols.min() : cols.max() + 2 * steps + 1]
    near_labels = np.pad(labels, steps)[window]
    near_unknown = np.pad(unknown, steps, constant_values=True)[window] & (near_labels == 0)
    grown, _ = _grow_labels(near_labels, near_unknown, steps)
    return np.bincount(grown[near_unknown], minlength=count + 1)[1:] * resolution**2
