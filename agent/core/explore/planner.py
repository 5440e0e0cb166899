"""Path planning for exploration on a coarse, inflated copy of the occupancy grid.

The log-odds map (e.g. 5 cm) is pooled into blocks of ``factor x factor`` cells
(``plan_resolution_m``, default 15 cm). A block is *occupied* if any of its cells is, *free* if
none is occupied and at least one is free, *unknown* otherwise. Blocks lie on a fixed lattice
of the map frame (``BlockLayout``), so a map that grows keeps its blocks; the planning grid
is rebuilt from the map at every replan, so a new origin or shape needs nothing special.

Clearance of a block is the distance between its centre and the nearest occupied block
centre (``distance_transform_edt``) minus the largest offset of a map cell centre from its
block centre, ``(f - 1) / 2 * res * sqrt(2)``: a lower bound (m) of the distance from the block
centre to any occupied map cell centre. A block is traversable when it is free and its
clearance is at least ``inflation_radius_m``; near the robot, unknown blocks and blocks inside
the inflation (but clear of the robot's own radius) are traversable too, so a robot that
starts in unknown space or close to a wall can move. The bound is conservative: with the
defaults (15 cm blocks on a 5 cm map, 0.35 m inflation) a block centre needs 3 whole free
blocks each side, so an opening with less than 0.75 m of free cells is never passed, one of
0.85 m or more always is, and in between it depends on how the opening lies against the
blocks (tests/agent/explore/test_planner.py).

One Dijkstra (``scipy.sparse.csgraph``) from the robot's block over the 8-connected grid
gives the cost to every block at once; an edge costs its length (m) times the mean cell cost
of its two ends, and the cell cost rises from 1 to ``1 + wall_cost_gain`` towards walls.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from dataclasses import dataclass

import numpy as np
from scipy import ndimage
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import dijkstra

from protocol.grid import FREE_BELOW, OCC_ABOVE, GridGeometry
from protocol.params import Params, non_negative, positive, require


@dataclass(frozen=True)
class PlannerParams(Params):
    """How exploration paths are planned."""

    robot_radius_m: float = positive(0.25)  # radius of the (disc) robot body
    # least clearance of a planned block centre from occupied cell centres
    inflation_radius_m: float = positive(0.35)
    # m per planning block (rounded to a whole multiple of the map's cells)
    plan_resolution_m: float = positive(0.15)
    # beyond inflation_radius_m, the extra wall cost falls to 0 over this distance
    wall_cost_distance_m: float = positive(0.5)
    wall_cost_gain: float = non_negative(3.0)  # extra cell cost at inflation_radius_m (1 in the open)
    # around the robot, unknown / inflated (not lethal) blocks are traversable
    start_free_radius_m: float = non_negative(0.5)
    # clearance above inflation_radius_m a shortcut segment keeps at every point
    shortcut_margin_m: float = non_negative(0.05)
    # extra cell cost within inflation_radius_m of a scan hit on another robot (1 in the
    # open): a robot is no wall, paths go round it where there is room and on behind it
    # (it moves, the safety checks keep the distance) where there is none
    robot_cost_gain: float = non_negative(20.0)

    def check(self):
        require(self.inflation_radius_m >= self.robot_radius_m, "need inflation_radius_m >= robot_radius_m")


@dataclass(frozen=True, eq=False)
class PlanningGrid:
    """The coarse grid one plan is made on. All arrays are [rows, cols] of ``geometry``
    (map frame); ``start`` is the robot's block (row, col)."""

    geometry: GridGeometry  # planning blocks, map frame, same origin as the map
    factor: int  # map cells per block side
    free: np.ndarray  # bool, known free (no occupied cell, at least one free cell)
    occupied: np.ndarray  # bool, some occupied cell (or a given obstacle point)
    unknown: np.ndarray  # bool, neither
    clearance: np.ndarray  # float64 m, lower bound of the distance to occupied map cells
    traversable: np.ndarray  # bool, a robot centre may be planned here
    cell_cost: np.ndarray  # float64, >= 1 where traversable, inf elsewhere
    start: tuple[int, int]


@dataclass(frozen=True, eq=False)
class CostField:
    """Result of one Dijkstra from ``PlanningGrid.start``: ``cost`` float64 [rows, cols]
    (metre-equivalents, inf where unreachable) and ``predecessors`` int [rows * cols] (flat
    index of the previous block on the cheapest path, negative at the start/unreachable)."""

    cost: np.ndarray
    predecessors: np.ndarray


def planning_factor(map_resolution: float, params: PlannerParams) -> int:
    """Map cells per planning block side: ``plan_resolution_m / map_resolution``, rounded, >= 1."""
    return max(1, int(round(params.plan_resolution_m / map_resolution)))


@dataclass(frozen=True)
class BlockLayout:
    """Where the planning blocks of a map lie. Blocks sit on a fixed lattice of the map frame
    (edges at whole multiples of ``factor`` map cells from the frame origin), so a map that
    grows keeps its blocks; the first block row / column starts ``lead_rows`` /
    ``lead_cols`` map cells before map row / column 0."""

    factor: int
    lead_rows: int
    lead_cols: int
    geometry: GridGeometry  # the blocks, map frame


def block_layout(geometry: GridGeometry, params: PlannerParams) -> BlockLayout:
    """The planning blocks of a map laid out by ``geometry``."""
    factor = planning_factor(geometry.resolution, params)
    res = geometry.resolution
    lead_cols = int(round(geometry.origin_x / res)) % factor
    lead_rows = int(round(geometry.origin_y / res)) % factor
    blocks = GridGeometry(
        res * factor,
        geometry.origin_x - lead_cols * res,
        geometry.origin_y - lead_rows * res,
        -(-(geometry.rows + lead_rows) // factor),
        -(-(geometry.cols + lead_cols) // factor),
    )
    return BlockLayout(factor=factor, lead_rows=lead_rows, lead_cols=lead_cols, geometry=blocks)


def block_classes(
    logodds: np.ndarray, factor: int, lead: tuple[int, int] = (0, 0)
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(free, occupied, unknown) bool block grids of a log-odds array pooled in ``factor x
    factor`` blocks, the first block row / column starting ``lead`` (rows, cols) cells before
    the array; cells beyond the array count as unknown."""
    rows, cols = logodds.shape
    lead_rows, lead_cols = lead
    block_rows, block_cols = -(-(rows + lead_rows) // factor), -(-(cols + lead_cols) // factor)

    def pooled_any(mask: np.ndarray) -> np.ndarray:
        if mask.shape != (block_rows * factor, block_cols * factor):
            padded = np.zeros((block_rows * factor, block_cols * factor), bool)
            padded[lead_rows : lead_rows + rows, lead_cols : lead_cols + cols] = mask
            mask = padded
        across_rows = mask[0::factor].copy()  # strided ORs: ~15x faster than .any(axis=(1, 3))
        for i in range(1, factor):
            across_rows |= mask[i::factor]
        blocks = across_rows.reshape(block_rows, block_cols, factor)
        out = blocks[:, :, 0].copy()
        for j in range(1, factor):
            out |= blocks[:, :, j]
        return out

    occupied = pooled_any(logodds > OCC_ABOVE)
    free = pooled_any(logodds < FREE_BELOW) & ~occupied
    return free, occupied, ~(free | occupied)


def build_planning_grid(
    logodds: np.ndarray, geometry: GridGeometry, robot_xy, params: PlannerParams, obstacle_xy=None
) -> PlanningGrid:
    """The planning grid of a log-odds map (float [rows, cols] laid out by ``geometry``) for a
    robot at ``robot_xy`` (map frame, m). ``obstacle_xy`` [n, 2] (map frame, m): extra
    obstacle points, e.g. the latest scan's hits, so other robots are planned around."""
    if logodds.shape != geometry.shape:
        raise ValueError(f"logodds shape {logodds.shape} does not match geometry {geometry.shape}")
    layout = block_layout(geometry, params)
    factor, coarse = layout.factor, layout.geometry
    free, occupied, _ = block_classes(logodds, factor, (layout.lead_rows, layout.lead_cols))
    if obstacle_xy is not None and len(obstacle_xy):
        rows, cols = coarse.cell_of(np.asarray(obstacle_xy, float).reshape(-1, 2))
        inside = coarse.inside(rows, cols)
        occupied[rows[inside], cols[inside]] = True
        free[rows[inside], cols[inside]] = False
    unknown = ~(free | occupied)

    slack = (factor - 1) / 2.0 * geometry.resolution * math.sqrt(2.0)
    if occupied.any():
        clearance = ndimage.distance_transform_edt(~occupied, sampling=coarse.resolution) - slack
    else:
        clearance = np.full(coarse.shape, np.inf)
    traversable = free & (clearance >= params.inflation_radius_m)

    start_row, start_col = (int(v) for v in coarse.cell_of(np.asarray(robot_xy, float)[:2]))
    if not coarse.inside(start_row, start_col):
        raise ValueError(f"robot position ({robot_xy[0]:.2f}, {robot_xy[1]:.2f}) m lies outside the map grid")
    _open_start(traversable, occupied, clearance, coarse, robot_xy, params)
    return PlanningGrid(
        geometry=coarse,
        factor=factor,
        free=free,
        occupied=occupied,
        unknown=unknown,
        clearance=clearance,
        traversable=traversable,
        cell_cost=_cell_cost(traversable, clearance, params),
        start=(start_row, start_col),
    )


def _cell_cost(traversable: np.ndarray, clearance: np.ndarray, params: PlannerParams) -> np.ndarray:
    """>= 1 where traversable (rising towards walls), inf elsewhere."""
    closeness = np.clip(1.0 - (clearance - params.inflation_radius_m) / params.wall_cost_distance_m, 0.0, 1.0)
    return np.where(traversable, 1.0 + params.wall_cost_gain * closeness, np.inf)


def _open_start(traversable, occupied, clearance, coarse: GridGeometry, xy, params: PlannerParams) -> None:
    """Make the blocks within ``start_free_radius_m`` of ``xy`` that are not occupied and
    clear of the robot's own radius traversable (in place), and ``xy``'s own block."""
    start_row, start_col = (int(v) for v in coarse.cell_of(np.asarray(xy, float)[:2]))
    reach = int(math.ceil(params.start_free_radius_m / coarse.resolution))
    r0, r1 = max(start_row - reach, 0), min(start_row + reach + 1, coarse.rows)
    c0, c1 = max(start_col - reach, 0), min(start_col + reach + 1, coarse.cols)
    r1, c1 = max(r1, r0), max(c1, c0)  # a point off the grid (another robot's) opens nothing
    centre_x = coarse.origin_x + (np.arange(c0, c1)[None, :] + 0.5) * coarse.resolution
    centre_y = coarse.origin_y + (np.arange(r0, r1)[:, None] + 0.5) * coarse.resolution
    near = np.hypot(centre_x - xy[0], centre_y - xy[1]) <= params.start_free_radius_m
    window = np.s_[r0:r1, c0:c1]
    traversable[window] |= near & ~occupied[window] & (clearance[window] >= params.robot_radius_m)
    if coarse.inside(start_row, start_col):
        traversable[start_row, start_col] = True


def opened_at(grid: PlanningGrid, xys, params: PlannerParams) -> PlanningGrid:
    """``grid`` with the start rule of ``build_planning_grid`` applied around each of
    ``xys`` [n, 2] (map frame, m) too: other robots' starts, for their cost fields."""
    traversable = grid.traversable.copy()
    for xy in np.asarray(xys, float).reshape(-1, 2):
        _open_start(traversable, grid.occupied, grid.clearance, grid.geometry, xy, params)
    return dataclasses.replace(
        grid, traversable=traversable, cell_cost=_cell_cost(traversable, grid.clearance, params)
    )


def with_robots(grid: PlanningGrid, robot_hits_xy, params: PlannerParams) -> PlanningGrid:
    """``grid`` with ``robot_cost_gain`` added to the cell cost of the traversable blocks
    whose centres lie within ``inflation_radius_m`` of ``robot_hits_xy`` [n, 2] (map frame,
    m): scan hits on other robots, a cost, not an obstacle; their distance bounds the
    clearance too, so a shortcut keeps off them as off walls."""
    hits = np.asarray(robot_hits_xy, float).reshape(-1, 2)
    if not len(hits) or params.robot_cost_gain == 0.0:
        return grid
    near = np.zeros(grid.geometry.shape, bool)
    rows, cols = grid.geometry.cell_of(hits)
    inside = grid.geometry.inside(rows, cols)
    near[rows[inside], cols[inside]] = True
    if not near.any():
        return grid
    distance = ndimage.distance_transform_edt(~near, sampling=grid.geometry.resolution)
    extra = np.where(distance <= params.inflation_radius_m, params.robot_cost_gain, 0.0)
    return dataclasses.replace(
        grid, clearance=np.minimum(grid.clearance, distance), cell_cost=grid.cell_cost + extra
    )


_OFFSETS = ((-1, -1), (-1, 0), (-1, 1), (0, -1), (0, 1), (1, -1), (1, 0), (1, 1))
_STEP_LENGTHS = np.array([math.hypot(dr, dc) for dr, dc in _OFFSETS])


@functools.lru_cache(maxsize=4)
def _neighbour_indices(rows: int, cols: int) -> np.ndarray:
    """int32 [rows * cols * 8]: flat index of each block's 8 neighbours (clamped at the
    border, where the edge then gets an infinite cost), in CSR order. Read-only."""
    out = np.empty((rows, cols, 8), np.int32)
    r, c = np.arange(rows)[:, None], np.arange(cols)[None, :]
    for k, (dr, dc) in enumerate(_OFFSETS):
        out[:, :, k] = np.clip(r + dr, 0, rows - 1) * cols + np.clip(c + dc, 0, cols - 1)
    out = out.reshape(-1)
    out.setflags(write=False)
    return out


def _graph(grid: PlanningGrid) -> csr_matrix:
    """The 8-connected block graph of ``grid``: an edge costs its length times the mean cell
    cost of its ends (inf into or out of a block that is not traversable)."""
    rows, cols = grid.geometry.shape
    padded = np.full((rows + 2, cols + 2), np.inf)
    padded[1:-1, 1:-1] = grid.cell_cost
    weights = np.empty((rows, cols, 8))
    for k, (dr, dc) in enumerate(_OFFSETS):
        np.add(padded[1 + dr : rows + 1 + dr, 1 + dc : cols + 1 + dc], grid.cell_cost, out=weights[:, :, k])
    weights *= 0.5 * grid.geometry.resolution * _STEP_LENGTHS
    n = rows * cols
    return csr_matrix(
        (weights.reshape(-1), _neighbour_indices(rows, cols), np.arange(0, 8 * n + 1, 8, dtype=np.int32)),
        shape=(n, n),
    )


def cost_field(grid: PlanningGrid) -> CostField:
    """Cheapest path cost from the robot's block to every block (one Dijkstra)."""
    rows, cols = grid.geometry.shape
    start = grid.start[0] * cols + grid.start[1]
    cost, predecessors = dijkstra(_graph(grid), directed=True, indices=start, return_predecessors=True)
    return CostField(cost.reshape(rows, cols), predecessors)


def cost_fields(grid: PlanningGrid, xys) -> np.ndarray:
    """float64 [n, rows, cols]: the cheapest path cost from each of ``xys`` [n, 2] (map frame,
    m) to every block (inf where unreachable, and everywhere for a point outside the grid or
    on a block that is not traversable); one Dijkstra call for all."""
    rows, cols = grid.geometry.shape
    xys = np.asarray(xys, float).reshape(-1, 2)
    out = np.full((len(xys), rows, cols), np.inf)
    r, c = grid.geometry.cell_of(xys)
    usable = np.flatnonzero(grid.geometry.inside(r, c))
    usable = usable[grid.traversable[r[usable], c[usable]]]
    if len(usable):
        starts = r[usable] * cols + c[usable]
        out[usable] = dijkstra(_graph(grid), directed=True, indices=starts).reshape(len(usable), rows, cols)
    return out


def path_cells(field: CostField, goal: tuple[int, int]) -> np.ndarray:
    """int [n, 2] (row, col) blocks of the cheapest path from the start to ``goal``."""
    rows, cols = field.cost.shape
    goal_row, goal_col = int(goal[0]), int(goal[1])
    if not (0 <= goal_row < rows and 0 <= goal_col < cols) or not np.isfinite(field.cost[goal_row, goal_col]):
        raise ValueError(f"goal block ({goal_row}, {goal_col}) is not reachable")
    flat = [goal_row * cols + goal_col]
    while field.predecessors[flat[-1]] >= 0:
        flat.append(int(field.predecessors[flat[-1]]))
    flat = np.array(flat[::-1])
    return np.stack([flat // cols, flat % cols], axis=1)


def _segment_clear(grid: PlanningGrid, a, b, least_clearance: float) -> bool:
    """Whether the straight line between the centres of blocks a and b crosses traversable
    blocks only and keeps ``least_clearance`` (m) everywhere: each sample (every 1/4 block) is
    credited its block's clearance less its distance from that block's centre."""
    steps = int(4 * max(abs(b[0] - a[0]), abs(b[1] - a[1]))) + 1
    t = np.linspace(0.0, 1.0, steps + 1)
    row_f = a[0] + 0.5 + t * (b[0] - a[0])  # sample positions in block units
    col_f = a[1] + 0.5 + t * (b[1] - a[1])
    rows, cols = np.floor(row_f).astype(np.intp), np.floor(col_f).astype(np.intp)
    if not grid.traversable[rows, cols].all():
        return False
    off_centre = np.hypot(row_f - rows - 0.5, col_f - cols - 0.5) * grid.geometry.resolution
    return bool((grid.clearance[rows, cols] - off_centre >= least_clearance).all())


def simplify_cells(grid: PlanningGrid, cells: np.ndarray, params: PlannerParams) -> np.ndarray:
    """Line-of-sight shortcutting of a block path: from each kept block, jump to the furthest
    later block (galloping then bisection) whose straight segment keeps ``inflation_radius_m +
    shortcut_margin_m`` of clearance at every point; consecutive blocks are always kept as a
    fallback."""
    least = params.inflation_radius_m + params.shortcut_margin_m
    n = len(cells)
    kept = [0]
    i = 0
    while i < n - 1:
        good, probe = i + 1, 2
        while i + probe < n and _segment_clear(grid, cells[i], cells[i + probe], least):
            good, probe = i + probe, probe * 2
        bad = min(i + probe, n)
        while bad - good > 1:
            mid = (good + bad) // 2
            if _segment_clear(grid, cells[i], cells[mid], least):
                good = mid
            else:
                bad = mid
        kept.append(good)
        i = good
    return cells[kept]


def plan_path(
    grid: PlanningGrid, field: CostField, goal: tuple[int, int], robot_xy, params: PlannerParams
) -> np.ndarray:
    """Waypoints float [n, 2] (map frame, m) from ``robot_xy`` to the centre of block
    ``goal``: cheapest path, shortcut; the first waypoint is the robot position itself."""
    cells = simplify_cells(grid, path_cells(field, goal), params)
    xy = grid.geometry.center_of(cells[:, 0], cells[:, 1])
    xy[0] = np.asarray(robot_xy, float)[:2]
    return xy
