"""Log-odds occupancy grid of one robot: scan insertion and growth (pure numpy).

A ``LogOddsGrid`` is a frozen pair (``GridGeometry``, float32 log-odds array) in the map
frame. Its array is read-only: every update returns a new grid, so a grid held by a caller
never changes under it. The grid grows in whole cells, in chunks, when a scan reaches past
its border; an existing cell keeps its metric place exactly (only the origin moves, by whole
cells). Blending another grid in (a peer's, given ``T_map_peer``) is then: grow to cover the
peer's transformed bounds, sample the peer's log-odds at this grid's cell centres mapped
into the peer frame, add, clamp.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from protocol.grid import CLAMP_LOGODDS, FREE_LOGODDS, OCC_LOGODDS, GridGeometry
from protocol.params import Params, non_negative, positive, require, within


@dataclass(frozen=True)
class MappingParams(Params):
    """How a scan updates the grid."""

    free_logodds: float = FREE_LOGODDS  # log-odds added to a cell a beam passes through (< 0)
    occupied_logodds: float = positive(OCC_LOGODDS)  # log-odds added to the cell a beam ends in
    clamp_logodds: float = positive(CLAMP_LOGODDS)  # |log-odds| is clamped to this after each update
    # a no-return beam clears up to min(range_max, this), m
    no_return_free_range_m: float = non_negative(math.inf, finite=False)
    ray_step_cells: float = within(0.5, 0.0, 1.0, lo_open=True)  # spacing of the samples along a beam, cells
    growth_chunk_m: float = positive(4.0)  # the grid grows by whole multiples of this per side, m
    # cells this close (Chebyshev) to a hit of the scan get no free update from it, cells
    hit_guard_cells: int = non_negative(1)
    # endpoints of consecutive beams closer than this are joined by a line of occupied cells,
    # m (0: off)
    connect_hits_within_m: float = non_negative(0.25)

    def check(self):
        require(self.free_logodds < 0.0, "need free_logodds < 0")


@dataclass(frozen=True)
class LogOddsGrid:
    """Occupancy log-odds (float32 [rows, cols], 0 = unknown) laid out by ``geometry`` in
    the map frame. The grid owns its array and makes it read-only on construction."""

    geometry: GridGeometry
    logodds: np.ndarray

    def __post_init__(self):
        require(
            self.logodds.shape == self.geometry.shape and self.logodds.dtype == np.float32,
            f"LogOddsGrid: logodds must be float32 {self.geometry.shape}, "
            f"got {self.logodds.dtype} {self.logodds.shape}",
        )
        self.logodds.setflags(write=False)


@dataclass(frozen=True)
class CellWindow:
    """A rectangle of cells, rows ``[row0, row1)`` and columns ``[col0, col1)``."""

    row0: int
    row1: int
    col0: int
    col1: int

    @property
    def slices(self) -> tuple[slice, slice]:
        return slice(self.row0, self.row1), slice(self.col0, self.col1)

    @property
    def shape(self) -> tuple[int, int]:
        return self.row1 - self.row0, self.col1 - self.col0

    def slices_in(self, outer: CellWindow) -> tuple[slice, slice]:
        """Its cells in an array that covers the window ``outer``."""
        return (
            slice(self.row0 - outer.row0, self.row1 - outer.row0),
            slice(self.col0 - outer.col0, self.col1 - outer.col0),
        )


def empty_grid(resolution_m: float, center_xy, half_size_m: float) -> LogOddsGrid:
    """An all-unknown square grid of side ~2 ``half_size_m`` around ``center_xy`` (map frame,
    m). Cell edges fall on whole multiples of the resolution, so grids of one resolution
    built in the same frame share cell boundaries."""
    if not resolution_m > 0.0 or not half_size_m > 0.0:
        raise ValueError("empty_grid: resolution_m and half_size_m must be > 0")
    cx, cy = float(center_xy[0]), float(center_xy[1])
    col0 = math.floor((cx - half_size_m) / resolution_m)
    row0 = math.floor((cy - half_size_m) / resolution_m)
    n = math.ceil(2.0 * half_size_m / resolution_m) + 1
    geometry = GridGeometry(resolution_m, col0 * resolution_m, row0 * resolution_m, n, n)
    return LogOddsGrid(geometry, np.zeros(geometry.shape, np.float32))


def grown_to_cover(grid: LogOddsGrid, lo_xy, hi_xy, chunk_m: float) -> LogOddsGrid:
    """``grid`` padded with unknown cells, in whole chunks of ``chunk_m`` per side, so that
    the box [lo_xy, hi_xy] (map frame, m) lies inside it. Returns ``grid`` itself when it
    already covers the box. Existing cells keep their metric place."""
    g = grid.geometry
    (r_lo, c_lo), (r_hi, c_hi) = (g.cell_of(np.asarray(p, float)) for p in (lo_xy, hi_xy))
    chunk = max(1, math.ceil(chunk_m / g.resolution))

    def pad(missing) -> int:
        return 0 if missing <= 0 else chunk * math.ceil(missing / chunk)

    left, right = pad(-int(c_lo)), pad(int(c_hi) - (g.cols - 1))
    down, up = pad(-int(r_lo)), pad(int(r_hi) - (g.rows - 1))
    if left == right == down == up == 0:
        return grid
    geometry = GridGeometry(
        g.resolution,
        g.origin_x - left * g.resolution,
        g.origin_y - down * g.resolution,
        g.rows + down + up,
        g.cols + left + right,
    )
    logodds = np.zeros(geometry.shape, np.float32)
    logodds[down : down + g.rows, left : left + g.cols] = grid.logodds
    return LogOddsGrid(geometry, logodds)


def _segment_cells(
    geometry: GridGeometry, starts: np.ndarray, stops: np.ndarray, step: float
) -> tuple[np.ndarray, np.ndarray]:
    """(rows, cols) [k] of the points at distances 0, step, 2 step, ... short of each stop
    from its start (at least the start itself), for segments [n, 2] at once: only the
    points there are, segment after segment (a scan's beams differ in length)."""
    delta = stops - starts
    length = np.hypot(delta[:, 0], delta[:, 1])
    counts = np.maximum(np.ceil(length / step).astype(np.int64), 1)
    segment = np.repeat(np.arange(len(starts)), counts)
    j = np.arange(int(counts.sum())) - np.repeat(np.cumsum(counts) - counts, counts)
    per_step = (np.where(length > 0.0, step / np.maximum(length, 1e-300), 0.0) / geometry.resolution)[segment]
    cols = np.floor(
        (starts[segment, 0] - geometry.origin_x) / geometry.resolution + j * (delta[segment, 0] * per_step)
    ).astype(np.int64)
    rows = np.floor(
        (starts[segment, 1] - geometry.origin_y) / geometry.resolution + j * (delta[segment, 1] * per_step)
    ).astype(np.int64)
    return rows, cols


def _dilated(mask: np.ndarray, cells: int) -> np.ndarray:
    """``mask`` [rows, cols] grown by ``cells`` in each direction (a square neighbourhood)."""
    out = mask.copy()
    for _ in range(cells):
        grown = out.copy()
        grown[1:] |= out[:-1]
        grown[:-1] |= out[1:]
        out = grown.copy()
        out[:, 1:] |= grown[:, :-1]
        out[:, :-1] |= grown[:, 1:]
    return out


@dataclass(frozen=True)
class ScanFootprint:
    """One scan's update of any grid on one cell lattice: ``delta`` (float32 [h, w]) is added
    to the cells (``row0`` + i, ``col0`` + j) of ``lattice`` (a geometry whose origin and
    resolution fix the cell edges; its shape plays no part). Grids whose origins lie whole
    cells away from the lattice's take the same footprint."""

    lattice: GridGeometry
    row0: int
    col0: int
    delta: np.ndarray


def scan_footprint(
    lattice: GridGeometry, T_map_robot, ranges, angles, range_max: float, params: MappingParams
) -> ScanFootprint:
    """The update ``insert_scan`` makes for one scan, on the cells of ``lattice`` (see there)."""
    T = np.asarray(T_map_robot, float)
    ranges = np.asarray(ranges, float)
    angles = np.asarray(angles, float)
    if T.shape != (3,) or ranges.ndim != 1 or ranges.shape != angles.shape:
        raise ValueError(
            f"insert_scan: need a pose of 3 and equal 1-D ranges/angles, got "
            f"{T.shape}, {ranges.shape}, {angles.shape}"
        )
    hit = ranges < range_max
    free_len = np.where(hit, ranges, min(range_max, params.no_return_free_range_m))
    phi = T[2] + angles
    dirs = np.stack([np.cos(phi), np.sin(phi)], axis=-1)
    ends = T[:2] + free_len[:, None] * dirs
    g = lattice
    step = params.ray_step_cells * g.resolution
    sensor = np.broadcast_to(T[:2], ends.shape)
    free_rows, free_cols = _segment_cells(g, sensor, ends, step)
    sensor_row, sensor_col = g.cell_of(T[:2])
    free_rows = np.append(free_rows, sensor_row)  # the sensor's own cell is free
    free_cols = np.append(free_cols, sensor_col)
    hits = ends[hit]
    hit_rows, hit_cols = g.cell_of(hits)
    if params.connect_hits_within_m > 0.0 and len(hits) > 1:
        near = np.linalg.norm(hits[1:] - hits[:-1], axis=1) <= params.connect_hits_within_m
        line_rows, line_cols = _segment_cells(g, hits[:-1][near], hits[1:][near], step)
        hit_rows = np.concatenate([hit_rows, line_rows])
        hit_cols = np.concatenate([hit_cols, line_cols])

    all_rows = np.concatenate([free_rows, hit_rows])
    all_cols = np.concatenate([free_cols, hit_cols])
    row0, col0 = int(all_rows.min()), int(all_cols.min())
    height, width = int(all_rows.max()) + 1 - row0, int(all_cols.max()) + 1 - col0
    size = height * width
    is_hit = np.zeros(size, bool)
    is_hit[(hit_rows - row0) * width + (hit_cols - col0)] = True
    is_free = np.zeros(size, bool)
    is_free[(free_rows - row0) * width + (free_cols - col0)] = True
    is_free &= ~_dilated(is_hit.reshape(-1, width), params.hit_guard_cells).reshape(-1)
    delta = is_free * np.float32(params.free_logodds) + is_hit * np.float32(params.occupied_logodds)
    return ScanFootprint(lattice, row0, col0, delta.reshape(height, width))


def _placed(grid: LogOddsGrid, footprint: ScanFootprint) -> CellWindow:
    """The window of ``grid`` (which covers it) that ``footprint`` updates."""
    lat, g = footprint.lattice, grid.geometry
    shift = np.array([(lat.origin_y - g.origin_y) / g.resolution, (lat.origin_x - g.origin_x) / g.resolution])
    if not math.isclose(lat.resolution, g.resolution) or np.any(np.abs(shift - np.rint(shift)) > 1e-6):
        raise ValueError("apply_footprint: the grid is not on the footprint's cell lattice")
    height, width = footprint.delta.shape
    row0, col0 = footprint.row0 + int(round(shift[0])), footprint.col0 + int(round(shift[1]))
    return CellWindow(row0, row0 + height, col0, col0 + width)


def _corners(footprint: ScanFootprint) -> np.ndarray:
    """Metric centres [2, 2] of the footprint's first and last cells."""
    height, width = footprint.delta.shape
    return footprint.lattice.center_of(
        np.array([footprint.row0, footprint.row0 + height - 1]),
        np.array([footprint.col0, footprint.col0 + width - 1]),
    )


def apply_footprints(
    grid: LogOddsGrid, footprints: Sequence[ScanFootprint], params: MappingParams
) -> tuple[LogOddsGrid, list[CellWindow]]:
    """``grid`` grown to hold the ``footprints`` (in whole chunks), updated by each in turn and
    clamped after each, with one copy of the grid; and the window of cells each may have
    changed. ``grid`` itself when there are none. The same as applying them one at a time
    (``apply_footprint``), cell for cell and in extent."""
    if not footprints:
        return grid, []
    corners = np.vstack([_corners(f) for f in footprints])
    grid = grown_to_cover(grid, corners.min(axis=0), corners.max(axis=0), params.growth_chunk_m)
    windows = [_placed(grid, f) for f in footprints]
    logodds = grid.logodds.copy()
    for footprint, window in zip(footprints, windows, strict=True):
        rows, cols = window.slices
        patch = logodds[rows, cols] + footprint.delta
        np.clip(patch, -params.clamp_logodds, params.clamp_logodds, out=patch)
        logodds[rows, cols] = patch
    return LogOddsGrid(grid.geometry, logodds), windows


def apply_footprint(
    grid: LogOddsGrid, footprint: ScanFootprint, params: MappingParams
) -> tuple[LogOddsGrid, CellWindow]:
    """``grid`` grown to hold ``footprint`` (in whole chunks), updated by it and clamped, and
    the window of cells that may have changed. The grid's origin must lie whole cells away
    from the footprint's lattice origin."""
    grid, (window,) = apply_footprints(grid, (footprint,), params)
    return grid, window


def insert_scan(
    grid: LogOddsGrid, T_map_robot, ranges, angles, range_max: float, params: MappingParams
) -> tuple[LogOddsGrid, CellWindow]:
    """Integrate one scan taken at pose ``T_map_robot`` (x, y, theta; sensor at the robot
    origin). ``ranges`` [k] m and ``angles`` [k] rad (robot frame) of the beams to use, in
    scan order; a beam reading ``range_max`` or more had no return and only clears free
    space (up to ``min(range_max, params.no_return_free_range_m)``).

    Per scan each cell gets at most one update of each kind: ``occupied_logodds`` if a beam
    ends in it, or on the straight line joining the endpoints of consecutive beams less than
    ``connect_hits_within_m`` apart (one surface: the line fills the gaps between beams that
    would otherwise alias in scan matching); ``free_logodds`` if a beam passes through it,
    unless it lies within ``hit_guard_cells`` of a cell hit in this scan (so beams grazing a
    wall do not erode it). Log-odds are then clamped. Returns the new grid (grown if the
    scan reached past the border) and the window of cells that may have changed.
    """
    return apply_footprint(
        grid, scan_footprint(grid.geometry, T_map_robot, ranges, angles, range_max, params), params
    )
