"""The map-frame grid rendered from parts (pure numpy): each part a log-odds grid in its own
frame with T_map_part, resampled at the map cells' centres (nearest cell), summed and
clamped. A ``Canvas`` keeps the unclamped sum, so that when a few parts move or change only
those are taken out at their old placement and put in at the new one (``repainted``).

The sum is kept in fixed point, int32 multiples of 2^-12 log-odds (each part's samples
rounded to that before adding: 1.2e-4 at most, where one percent of occupancy near 0.5 is
0.04), so that taking a part out and putting it back is exact: a repainted canvas equals
the canvas of the same parts drawn from scratch, cell for cell. It holds the sum of 100 000
parts clamped at 5 on one cell.

Cells are addressed on the map frame's lattice of whole multiples of the resolution (map
cell (i, j) of lattice row i and column j has its centre at ((j + 1/2) r, (i + 1/2) r)), so
a part's samples do not depend on how far the map happens to extend.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from agent.core.slam.mapping import CellWindow, LogOddsGrid
from protocol.grid import GridGeometry
from protocol.params import require
from protocol.se2 import inverse

Part = tuple[LogOddsGrid, np.ndarray]  # (grid in its own frame, T_map_part)


FIXED_POINT = 2.0**12  # the canvas sums log-odds in units of 1 / FIXED_POINT


@dataclass(frozen=True)
class Canvas:
    """``total`` int32 [rows, cols] the unclamped sum of ``parts`` (each (grid, T_map_part),
    as summed) in units of 1 / ``FIXED_POINT`` log-odds, laid out by ``geometry`` in the map
    frame; its cell edges fall on whole multiples of the resolution. ``total`` is read-only."""

    geometry: GridGeometry
    total: np.ndarray
    parts: tuple[Part, ...]

    def __post_init__(self):
        require(
            self.total.shape == self.geometry.shape and self.total.dtype == np.int32,
            f"Canvas: total must be int32 {self.geometry.shape}, got {self.total.dtype} {self.total.shape}",
        )
        self.total.setflags(write=False)

    def clamped(self, clamp_logodds: float) -> LogOddsGrid:
        """The map: the sum clamped to +-``clamp_logodds``."""
        logodds = self.total.astype(np.float32)
        logodds *= np.float32(1.0 / FIXED_POINT)
        np.clip(logodds, -clamp_logodds, clamp_logodds, out=logodds)
        return LogOddsGrid(self.geometry, logodds)


def _checked_parts(parts: Sequence[Part]) -> float:
    if not parts:
        raise ValueError("render: need at least one part")
    res = parts[0][0].geometry.resolution
    if any(not math.isclose(p.geometry.resolution, res) for p, _ in parts):
        raise ValueError("render: all parts must share one resolution")
    return res


def _is_identity_on_lattice(T, resolution: float) -> bool:
    shift = np.asarray(T[:2], float) / resolution
    return abs(float(T[2])) < 1e-12 and bool(np.all(np.abs(shift - np.rint(shift)) < 1e-9))


def _lattice_offset(part: Part) -> tuple[int, int]:
    """(row, col) on the map lattice of cell (0, 0) of a part placed on the lattice."""
    grid, T = part
    g = grid.geometry
    return int(round((g.origin_y + T[1]) / g.resolution)), int(round((g.origin_x + T[0]) / g.resolution))


def _box(part: Part) -> CellWindow:
    """The lattice window covering the part's grid placed by its transform."""
    grid, T = part
    g = grid.geometry
    if _is_identity_on_lattice(T, g.resolution):
        r, c = _lattice_offset(part)
        return CellWindow(r, r + g.rows, c, c + g.cols)
    x0, y0 = g.origin_x, g.origin_y
    x1, y1 = x0 + g.cols * g.resolution, y0 + g.rows * g.resolution
    corners = np.array([[x0, y0], [x1, y0], [x0, y1], [x1, y1]])
    cos, sin = math.cos(T[2]), math.sin(T[2])
    xs = T[0] + cos * corners[:, 0] - sin * corners[:, 1]
    ys = T[1] + sin * corners[:, 0] + cos * corners[:, 1]
    res = g.resolution
    return CellWindow(
        int(math.floor(ys.min() / res)),
        int(math.ceil(ys.max() / res)),
        int(math.floor(xs.min() / res)),
        int(math.ceil(xs.max() / res)),
    )


def _intersection(a: CellWindow, b: CellWindow) -> CellWindow | None:
    both = CellWindow(max(a.row0, b.row0), min(a.row1, b.row1), max(a.col0, b.col0), min(a.col1, b.col1))
    return both if both.row0 < both.row1 and both.col0 < both.col1 else None


def _hull(windows: Sequence[CellWindow]) -> CellWindow:
    return CellWindow(
        min(w.row0 for w in windows),
        max(w.row1 for w in windows),
        min(w.col0 for w in windows),
        max(w.col1 for w in windows),
    )


def _area(window: CellWindow) -> int:
    rows, cols = window.shape
    return rows * cols


def _samples(part: Part, window: CellWindow) -> np.ndarray:
    """float32 [rows, cols] of ``window`` (lattice cells inside the part's box): the part's
    log-odds at each cell centre."""
    grid, T = part
    g, res = grid.geometry, grid.geometry.resolution
    r0, r1, c0, c1 = window.row0, window.row1, window.col0, window.col1
    if _is_identity_on_lattice(T, res):
        gr0, gc0 = _lattice_offset(part)
        return grid.logodds[r0 - gr0 : r1 - gr0, c0 - gc0 : c1 - gc0]
    xs = (np.arange(c0, c1) + 0.5) * res
    ys = (np.arange(r0, r1) + 0.5) * res
    T_part_map = inverse(T)
    cos, sin = math.cos(T_part_map[2]), math.sin(T_part_map[2])
    # Source cell of each map cell centre, separably: u = a + cos x - sin y, v = b + sin x + cos y.
    u = (T_part_map[0] - g.origin_x) / res + (cos / res) * xs[None, :] - (sin / res) * ys[:, None]
    v = (T_part_map[1] - g.origin_y) / res + (sin / res) * xs[None, :] + (cos / res) * ys[:, None]
    # floor(u) lies in [0, cols) exactly when u does, and equals int(u) there; a centre
    # outside the part reads the unknown cell appended after its last one.
    outside = (u < 0.0) | (u >= g.cols) | (v < 0.0) | (v >= g.rows)
    source = v.astype(np.int64)
    source *= g.cols
    source += u.astype(np.int64)
    source[outside] = g.rows * g.cols
    values = np.append(grid.logodds.reshape(-1), np.float32(0.0))[source]
    # Nearest-cell sampling of a rotated grid skips some cells: make sure every occupied
    # cell lands where its centre goes, so thin walls keep no gaps.
    occ_r, occ_c = np.nonzero(grid.logodds > 0.0)
    centres = g.center_of(occ_r, occ_c)
    cos, sin = math.cos(T[2]), math.sin(T[2])
    tc = np.floor((T[0] + cos * centres[:, 0] - sin * centres[:, 1]) / res).astype(np.int64)
    tr = np.floor((T[1] + sin * centres[:, 0] + cos * centres[:, 1]) / res).astype(np.int64)
    keep = (tr >= r0) & (tr < r1) & (tc >= c0) & (tc < c1)
    np.maximum.at(values, (tr[keep] - r0, tc[keep] - c0), grid.logodds[occ_r[keep], occ_c[keep]])
    return values


def _add(total: np.ndarray, at: CellWindow, part: Part, box: CellWindow, sign: int) -> None:
    """Add (``sign`` 1) or take out (-1) ``part``, whose box is ``box``, in fixed point, over
    the cells of its box inside ``total`` (the lattice window ``at``)."""
    window = _intersection(box, at)
    if window is None:
        return
    fixed = np.rint(_samples(part, window) * np.float32(FIXED_POINT)).astype(np.int32)
    out = total[window.slices_in(at)]
    if sign > 0:
        out += fixed
    else:
        out -= fixed


def _canvas(total: np.ndarray, at: CellWindow, res: float, parts: Sequence[Part]) -> Canvas:
    return Canvas(GridGeometry(res, at.col0 * res, at.row0 * res, *at.shape), total, tuple(parts))


def painted(parts: Sequence[Part]) -> Canvas:
    """The canvas of ``parts`` (grid, T_map_part) of one resolution, drawn from scratch: their
    log-odds resampled at the map cells' centres (nearest cell; every occupied cell of a part
    also reaches the map cell its centre falls in, at least with its value) and summed. It
    covers every part."""
    res = _checked_parts(parts)
    boxes = [_box(p) for p in parts]
    at = _hull(boxes)
    total = np.zeros(at.shape, np.int32)
    for part, box in zip(parts, boxes, strict=True):
        _add(total, at, part, box, 1)
    return _canvas(total, at, res, parts)


def repainted(canvas: Canvas, parts: Sequence[Part]) -> Canvas:
    """``canvas`` with ``parts`` (the canvas's parts, some replaced, perhaps more appended; a
    part is the same when it is the same grid object at an equal transform) in place of its
    own: each changed part is taken out where it was and put in where it is now. Equals
    ``painted(parts)`` cell for cell; drawn from scratch instead when that is less work."""
    res = _checked_parts(parts)
    if len(parts) < len(canvas.parts) or not math.isclose(res, canvas.geometry.resolution):
        raise ValueError("repainted: the parts must extend the canvas's parts at its resolution")
    boxes = [_box(p) for p in parts]
    changed = [
        i
        for i, part in enumerate(parts)
        if i >= len(canvas.parts)
        or not (canvas.parts[i][0] is part[0] and np.array_equal(canvas.parts[i][1], part[1]))
    ]
    old_boxes = {i: _box(canvas.parts[i]) for i in changed if i < len(canvas.parts)}
    if sum(map(_area, old_boxes.values())) + sum(_area(boxes[i]) for i in changed) >= sum(map(_area, boxes)):
        return painted(parts)
    at = _hull(boxes)
    g = canvas.geometry
    old_r0, old_c0 = int(round(g.origin_y / res)), int(round(g.origin_x / res))
    old_at = CellWindow(old_r0, old_r0 + g.rows, old_c0, old_c0 + g.cols)
    total = np.zeros(at.shape, np.int32)
    kept = _intersection(old_at, at)
    if kept is not None:
        total[kept.slices_in(at)] = canvas.total[kept.slices_in(old_at)]
    for i in changed:
        if i in old_boxes:
            _add(total, at, canvas.parts[i], old_boxes[i], -1)
        _add(total, at, parts[i], boxes[i], 1)
    return _canvas(total, at, res, parts)
