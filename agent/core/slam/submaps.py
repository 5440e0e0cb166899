"""Submaps: small log-odds grids of consecutive scans (pure numpy); the global map is
rendered from them (``render``).

Two submaps are active at a time: a new one starts every ``nodes_per_submap / 2`` scan
nodes and is finished after ``nodes_per_submap``, so each node lands in one or two submaps
and tracking always has a submap of at least half a submap's scans to match against (the
older active one). A finished submap is cropped to its known cells.

Every submap lives in the robot's *local* frame (the frame of its scan-to-submap tracking,
which is never corrected), on the lattice of whole multiples of the resolution that every
``empty_grid`` of that frame shares. Its ``anchor`` is T_local_submap, the local pose of its
first scan: the pose graph moves the submap as a rigid body through the anchor, and
``T_map_local`` of a submap (the correction placing its grid in the map frame) is
T_map_submap * anchor^-1.

The map frame grid is the sum of the log-odds of a set of submaps that holds every scan
once, each resampled (nearest cell) into the map frame by its correction, then clamped
(``render``).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from agent.core.slam.mapping import (
    CellWindow,
    LogOddsGrid,
    MappingParams,
    ScanFootprint,
    apply_footprint,
    empty_grid,
)
from protocol.grid import GridGeometry
from protocol.params import Params, at_least, positive
from protocol.se2 import compose, inverse


@dataclass(frozen=True)
class SubmapParams(Params):
    """Submap settings; ``mapping`` says how a scan updates a grid."""

    resolution_m: float = positive(0.05)  # cell size, m
    initial_half_size_m: float = positive(6.0)  # a new submap: a square of side ~2x this, m (it grows)
    nodes_per_submap: int = at_least(40, 2)  # scan nodes per submap (a new one starts every half)
    # no-return beams clear at most 10 m: a real laser's max-range reading is no proof of free
    # space far off
    mapping: MappingParams = field(default_factory=lambda: MappingParams(no_return_free_range_m=10.0))


@dataclass(frozen=True)
class Submap:
    """``grid`` in the local frame; ``anchor`` T_local_submap; ``first_node`` the index of
    its first scan node; ``nodes`` how many scan nodes it holds."""

    grid: LogOddsGrid
    anchor: np.ndarray
    first_node: int
    nodes: int


def cropped(grid: LogOddsGrid) -> LogOddsGrid:
    """``grid`` cut to the bounding box of its known (nonzero) cells; cells keep their metric
    place. A grid with no known cell keeps one cell."""
    rows = np.flatnonzero(np.any(grid.logodds != 0.0, axis=1))
    cols = np.flatnonzero(np.any(grid.logodds != 0.0, axis=0))
    g = grid.geometry
    if len(rows) == 0:
        return LogOddsGrid(
            GridGeometry(g.resolution, g.origin_x, g.origin_y, 1, 1), np.zeros((1, 1), np.float32)
        )
    r0, r1, c0, c1 = rows[0], rows[-1] + 1, cols[0], cols[-1] + 1
    geometry = GridGeometry(
        g.resolution,
        g.origin_x + c0 * g.resolution,
        g.origin_y + r0 * g.resolution,
        int(r1 - r0),
        int(c1 - c0),
    )
    return LogOddsGrid(geometry, grid.logodds[r0:r1, c0:c1].copy())


def submap_correction(T_map_submap, anchor) -> np.ndarray:
    """T_map_local of a submap whose anchor (T_local_submap) the pose graph put at
    ``T_map_submap``."""
    return compose(T_map_submap, inverse(anchor))


def new_submap(T_local_robot, first_node: int, params: SubmapParams) -> Submap:
    """An empty submap anchored at ``T_local_robot`` whose first node will be ``first_node``."""
    anchor = np.array(T_local_robot, float)
    anchor.setflags(write=False)
    return Submap(
        empty_grid(params.resolution_m, anchor[:2], params.initial_half_size_m), anchor, first_node, 0
    )


def active(submaps: Sequence[Submap], params: SubmapParams) -> list[int]:
    """Indices of the submaps still taking scans (the last one or two), oldest first; the
    first is the one tracking matches against."""
    return [
        i for i in range(max(0, len(submaps) - 2), len(submaps)) if submaps[i].nodes < params.nodes_per_submap
    ]


def with_node(
    submaps: tuple[Submap, ...], footprint: ScanFootprint, node: int, T_local_robot, params: SubmapParams
) -> tuple[tuple[Submap, ...], CellWindow]:
    """The submaps after node ``node`` (taken at ``T_local_robot``, its scan's update
    ``footprint`` on the local lattice) joined them: a new submap starts when the newest
    holds half a submap; the node goes into every active submap; a submap that is full is
    finished (cropped). Returns the submaps and the window of cells that may have changed
    in the submap tracking matched against before this node."""
    submaps = list(submaps)
    if submaps[-1].nodes >= params.nodes_per_submap // 2:
        submaps.append(new_submap(T_local_robot, node, params))
    current = active(submaps, params)
    for i in current:
        submap = submaps[i]
        grid, changed = apply_footprint(submap.grid, footprint, params.mapping)
        if i == current[0]:
            tracked_changed = changed
        if submap.nodes + 1 == params.nodes_per_submap:
            grid = cropped(grid)
        submaps[i] = Submap(grid, submap.anchor, submap.first_node, submap.nodes + 1)
    return tuple(submaps), tracked_changed
