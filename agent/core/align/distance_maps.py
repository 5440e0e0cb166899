"""Distance maps (thesis eq. 1) and the multi-resolution view of a map used to match it.

Eq. (1): ``d-map_c[p] = min { md(p, q) | m[q] = c }``, the Manhattan (taxicab) distance in
cells from each cell to the nearest cell of class c. Both classes are used, c = occupied
and c = free (eq. 2 sums over c). The search needs the distances only up to a cap (a
robust bound on the contribution of a cell with no counterpart), so distance maps are
stored capped, as small unsigned integers.

One departure from the thesis, a parameter (``LevelSpec.unknown_cap_cells``): on cells the
map has not seen, distances are capped lower than on known ones. With eq. 2 as it stands, a
cell of the other map that has no counterpart costs the same whether it lies in unseen
space (no evidence) or in seen free space (evidence against), and partial overlaps lose to
wrong alignments that merely overlap more; on our test pairs the thesis's form found the
right transform in 0 of 10 partial-overlap pairs from no prior, a cap of 2 cells on unknown
ground in 6 of 10. ``unknown_cap_cells = cap_cells`` is the thesis's eq. 2.

A ``MapLevel`` is one resolution of one map ready for the picture distance: its class
distance maps (with a border of unknown cells, so any point outside reads the unknown cap)
and the metric centres of its occupied and free cells (a deterministic subset when there
are too many). ``map_levels`` builds them, coarse to fine, from a ROS int8 map; coarse
cells are blocks of ``factor x factor`` native cells, occupied if any native cell is, else
free if any is.
"""

from __future__ import annotations

from dataclasses import MISSING, dataclass, field

import numpy as np

from protocol.grid import GridGeometry, free_mask, occupied_mask
from protocol.params import Params, at_least, non_negative, positive, require, within

MAX_CAP_CELLS = 255  # capped distances are stored as uint8 (the cap + 1 must fit)


def manhattan_distance_map(mask: np.ndarray, cap_cells: int) -> np.ndarray:
    """Eq. (1): uint8 [rows, cols], the Manhattan distance (cells) from each cell to the
    nearest ``True`` cell of ``mask``, capped at ``cap_cells``; all ``cap_cells`` when
    ``mask`` has no ``True`` cell.

    The taxicab distance is separable: exact 1-D distances down the columns, then along the
    rows ``min_j (|c - j| + d_column(r, j))``; each pass relaxes one cell per sweep, so
    ``cap_cells`` sweeps per axis give the distance exactly up to the cap."""
    mask = np.asarray(mask, bool)
    if mask.ndim != 2:
        raise ValueError(f"manhattan_distance_map: need a 2-D mask, got shape {mask.shape}")
    if not 1 <= cap_cells <= MAX_CAP_CELLS - 1:
        raise ValueError(f"manhattan_distance_map: cap_cells must be 1..{MAX_CAP_CELLS - 1}, got {cap_cells}")
    distance = np.where(mask, np.uint8(0), np.uint8(cap_cells))
    one = np.uint8(1)
    for _ in range(cap_cells):
        np.minimum(distance[1:], distance[:-1] + one, out=distance[1:])
        np.minimum(distance[:-1], distance[1:] + one, out=distance[:-1])
    for _ in range(cap_cells):
        np.minimum(distance[:, 1:], distance[:, :-1] + one, out=distance[:, 1:])
        np.minimum(distance[:, :-1], distance[:, 1:] + one, out=distance[:, :-1])
    return distance


@dataclass(frozen=True, eq=False)
class MapLevel:
    """One resolution of a map, in the map's own frame.

    ``geometry``: the grid of ``distance`` including its one-cell border (cell size
    ``geometry.resolution`` m). ``distance``: uint8 [2, rows, cols], eq. (1) in cells,
    capped at ``cap_cells`` and, on cells the map has not seen (the border too), at the
    level's unknown cap: ``distance[0]`` to the nearest occupied cell, ``distance[1]`` to
    the nearest free cell; 0 exactly on the cells of that class. ``occupied_points`` /
    ``free_points``: float64 [n, 2] metric centres (m, map frame) of this level's occupied /
    free cells, at most the requested number (when there are more: an even, deterministic
    subset, walls thinned along their raster order, free space on a square lattice);
    ``occupied_count`` / ``free_count``: how many such cells there are in all. ``points``:
    float32 [n + m, 2], both sets, occupied first."""

    geometry: GridGeometry
    distance: np.ndarray
    cap_cells: int
    occupied_points: np.ndarray
    free_points: np.ndarray
    occupied_count: int
    free_count: int
    points: np.ndarray = field(init=False)

    def __post_init__(self):
        points = np.concatenate([self.occupied_points, self.free_points]).astype(np.float32)
        object.__setattr__(self, "points", points)
        for array in (self.distance, self.occupied_points, self.free_points, points):
            array.setflags(write=False)


@dataclass(frozen=True)
class LevelSpec(Params):
    """How to build one level of a map for matching."""

    cell_m: float = positive(MISSING)  # cell size of the level (rounded to whole native cells)
    cap_cells: int = within(MISSING, 1, MAX_CAP_CELLS - 1)  # distance maps are capped here, level cells
    max_occupied_points: int = at_least(MISSING, 1)  # occupied cell centres taking part, per map, at most
    max_free_points: int = non_negative(MISSING)  # free cell centres taking part, per map, at most
    # distances read on the map's unseen cells are capped here instead, level cells (= cap_cells:
    # eq. 2 as the thesis)
    unknown_cap_cells: int = at_least(MISSING, 1)

    def check(self):
        require(self.unknown_cap_cells <= self.cap_cells, "need unknown_cap_cells <= cap_cells")


def class_masks(occupancy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """ROS int8 occupancy -> (occupied, free) boolean masks; unknown cells are in neither."""
    occupancy = np.asarray(occupancy)
    if occupancy.ndim != 2 or occupancy.dtype != np.int8:
        raise ValueError(f"need a 2-D int8 ROS occupancy grid, got {occupancy.dtype} {occupancy.shape}")
    return occupied_mask(occupancy), free_mask(occupancy)


def known_window(occupancy: np.ndarray) -> tuple[slice, slice] | None:
    """Row and column slices of the smallest box holding every known cell, None if none."""
    known = occupancy >= 0
    rows, cols = np.flatnonzero(known.any(axis=1)), np.flatnonzero(known.any(axis=0))
    if len(rows) == 0:
        return None
    return slice(int(rows[0]), int(rows[-1]) + 1), slice(int(cols[0]), int(cols[-1]) + 1)


def within_disc(occupancy: np.ndarray, geometry: GridGeometry, centre_xy, radius_m: float) -> np.ndarray:
    """A copy of ROS int8 map ``occupancy`` (laid out by ``geometry``) with every cell whose
    centre lies farther than ``radius_m`` (m) from ``centre_xy`` (m, the map's frame) unknown."""
    cx, cy = (float(v) for v in centre_xy)
    xs = geometry.origin_x + (np.arange(geometry.cols) + 0.5) * geometry.resolution - cx
    ys = geometry.origin_y + (np.arange(geometry.rows) + 0.5) * geometry.resolution - cy
    out = np.array(occupancy, np.int8)
    out[ys[:, None] ** 2 + xs[None, :] ** 2 > radius_m * radius_m] = -1
    return out


def _block_any(mask: np.ndarray, factor: int) -> np.ndarray:
    """[ceil(rows / factor), ceil(cols / factor)]: whether any cell of each block is True."""
    if factor == 1:
        return mask
    rows, cols = mask.shape
    padded = np.zeros((-(-rows // factor) * factor, -(-cols // factor) * factor), bool)
    padded[:rows, :cols] = mask
    by_rows = padded[0::factor].copy()
    for i in range(1, factor):
        by_rows |= padded[i::factor]
    out = by_rows[:, 0::factor].copy()
    for i in range(1, factor):
        out |= by_rows[:, i::factor]
    return out


def _even_subset(rows: np.ndarray, cols: np.ndarray, limit: int):
    """At most ``limit`` of the cells (row, col), evenly spread through their raster order."""
    if len(rows) <= limit:
        return rows, cols
    pick = (np.arange(limit) * (len(rows) / limit)).astype(np.int64)
    return rows[pick], cols[pick]


def _lattice_cells(mask: np.ndarray, count: int, limit: int):
    """At most ``limit`` of the ``count`` True cells of 2-D ``mask``: those on a square
    lattice of the stride that keeps about ``limit``, evenly thinned to ``limit``. Suits
    areas (free space); for thin structures use ``_even_subset``."""
    if limit == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    stride = max(1, int(np.sqrt(count / limit)))
    rows, cols = np.nonzero(mask[::stride, ::stride])
    return _even_subset(rows * stride, cols * stride, limit)


def map_level(
    occupied: np.ndarray, free: np.ndarray, geometry: GridGeometry, factor: int, spec: LevelSpec
) -> MapLevel:
    """The level of a map given as native class masks laid out by ``geometry``, with cells
    of ``factor`` native cells a side. Distances near the masks' edge are exact only if
    they hold a margin of ``spec.cap_cells`` unknown level cells around every known cell;
    outside the masks everything reads the unknown cap."""
    if factor < 1:
        raise ValueError(f"map_level: factor must be >= 1, got {factor}")
    occ = _block_any(occupied, factor)
    fre = _block_any(free, factor) & ~occ
    res = geometry.resolution * factor
    level_rows, level_cols = occ.shape
    cap = spec.cap_cells
    unknown = ~(occ | fre)
    distance = np.full((2, level_rows + 2, level_cols + 2), spec.unknown_cap_cells, np.uint8)
    for cls, mask in enumerate((occ, fre)):
        d = manhattan_distance_map(mask, cap)
        if spec.unknown_cap_cells < cap:
            np.minimum(d, spec.unknown_cap_cells, out=d, where=unknown)
        distance[cls, 1:-1, 1:-1] = d
    bordered = GridGeometry(
        res, geometry.origin_x - res, geometry.origin_y - res, level_rows + 2, level_cols + 2
    )
    inner = GridGeometry(res, geometry.origin_x, geometry.origin_y, level_rows, level_cols)
    occ_rows, occ_cols = np.nonzero(occ)
    free_count = int(np.count_nonzero(fre))
    occ_points = inner.center_of(*_even_subset(occ_rows, occ_cols, spec.max_occupied_points))
    free_points = inner.center_of(*_lattice_cells(fre, free_count, spec.max_free_points))
    return MapLevel(
        geometry=bordered,
        distance=distance,
        cap_cells=cap,
        occupied_points=occ_points.reshape(-1, 2),
        free_points=free_points.reshape(-1, 2),
        occupied_count=len(occ_rows),
        free_count=free_count,
    )


def map_levels(
    occupancy: np.ndarray, geometry: GridGeometry, specs: tuple[LevelSpec, ...]
) -> tuple[MapLevel, ...]:
    """The levels of ROS int8 map ``occupancy`` laid out by ``geometry``, one per spec, in
    the order given. Only the box of known cells (plus a capped-distance margin) is used."""
    occupancy = np.asarray(occupancy)
    if occupancy.shape != geometry.shape:
        raise ValueError(f"map shape {occupancy.shape} does not match its geometry {geometry.shape}")
    occupied, free = class_masks(occupancy)
    window = known_window(occupancy)
    if window is None:
        raise ValueError("the map has no known cell")
    factors = [max(1, int(round(s.cell_m / geometry.resolution))) for s in specs]
    rows, cols = window
    levels = []
    for spec, factor in zip(specs, factors, strict=True):
        margin = (spec.cap_cells + 1) * factor
        # Keep the level's cells aligned to whole blocks of the native grid.
        r0 = (rows.start - margin) // factor * factor
        c0 = (cols.start - margin) // factor * factor
        r1, c1 = rows.stop + margin, cols.stop + margin
        occ = np.zeros((r1 - r0, c1 - c0), bool)
        fre = np.zeros_like(occ)
        src_r = slice(max(r0, 0), min(r1, geometry.rows))
        src_c = slice(max(c0, 0), min(c1, geometry.cols))
        dst_r = slice(src_r.start - r0, src_r.stop - r0)
        dst_c = slice(src_c.start - c0, src_c.stop - c0)
        occ[dst_r, dst_c] = occupied[src_r, src_c]
        fre[dst_r, dst_c] = free[src_r, src_c]
        sub = GridGeometry(
            geometry.resolution,
            geometry.origin_x + c0 * geometry.resolution,
            geometry.origin_y + r0 * geometry.resolution,
            r1 - r0,
            c1 - c0,
        )
        levels.append(map_level(occ, fre, sub, factor, spec))
    return tuple(levels)
