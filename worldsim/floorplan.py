"""Floor plans: static wall segments plus robot start poses, and their ground-truth raster.

A world is a ``FloorPlan``: walls as segments (m, world frame), start poses (x, y, theta)
and the bounding box of the walls. Built-in worlds are JSON files in ``worldsim/worlds/``
(``area1``, ``area2``, after the thesis's section 5.1.3; ``office``, a 100 x 60 m floor for
exploration and scale runs with 64 starts); ``load_world`` also reads your
own JSON files and ROS map_server maps (``.yaml``, see ``worldsim.rosmap``).

JSON format (metres, radians)::

    {"name": "area9",                      # required, 1..64 characters
     "walls": [[x1, y1, x2, y2], ...],     # required, at least one non-zero-length segment
     "starts": [[x, y, theta], ...],       # required, at least one; robot i gets starts[i]
     "description": "free text"}           # optional

Every start must lie inside the walls' bounding box, at least ``START_WALL_CLEARANCE`` from
every wall and ``START_SEPARATION`` from the other starts. Any other field, a non-finite
number or a list of the wrong length is an error (``FloorPlanError``, one line naming the
file and the field, e.g. ``area9.json: walls[3]: expected 4 numbers``).
"""

from __future__ import annotations

import functools
import json
import math
import os
from dataclasses import dataclass
from importlib import resources

import numpy as np
from scipy import ndimage

from protocol.grid import GridGeometry

START_WALL_CLEARANCE = 0.3  # m, least distance from a plan's start to any wall
START_SEPARATION = 1.0  # m, least distance between two starts
SAMPLED_START_CLEARANCE = 0.5  # m, least wall distance of starts drawn by starts_for
ROBOT_PASSAGE_CLEARANCE = 0.3  # m, wall distance a robot's centre needs to pass (radius 0.25 + slack)
START_RASTER_RESOLUTION = 0.1  # m per cell of the raster starts_for samples from
WALL_THICKNESS = 0.05  # m, thickness of walls in the truth raster
_JSON_FIELDS = {"name", "walls", "starts", "description"}
_CHUNK_ELEMENTS = 1 << 20


class FloorPlanError(ValueError):
    """A world that cannot be loaded; the message is one line naming the file and field."""


@dataclass(frozen=True, eq=False)
class FloorPlan:
    """A static world. ``walls`` float64 [m, 4] (x1, y1, x2, y2) in m, read-only;
    ``starts`` ((x, y, theta), ...); ``bounds`` (xmin, ymin, xmax, ymax) of the walls."""

    name: str
    walls: np.ndarray
    starts: tuple
    bounds: tuple


@dataclass(frozen=True, eq=False)
class TruthRaster:
    """The plan rasterized on ``geometry``: ``occupied`` bool [rows, cols] (walls drawn
    ``WALL_THICKNESS`` thick, at least one cell), ``reachable_free`` bool [rows, cols] (free
    cells 4-connected to a start)."""

    geometry: GridGeometry
    occupied: np.ndarray
    reachable_free: np.ndarray


def builtin_names() -> tuple[str, ...]:
    folder = resources.files("worldsim") / "worlds"
    return tuple(sorted(p.name[:-5] for p in folder.iterdir() if p.name.endswith(".json")))


def load_world(name_or_path) -> FloorPlan:
    """A built-in world by name, or a ``.json`` plan file, or a ROS ``.yaml`` map."""
    text = os.fspath(name_or_path)
    if text in builtin_names():
        source = f"{text}.json"
        return plan_from_json((resources.files("worldsim") / "worlds" / source).read_text(), source)
    if text.endswith((".yaml", ".yml")):
        from worldsim.rosmap import load_rosmap

        return load_rosmap(text)
    if text.endswith(".json"):
        try:
            with open(text, encoding="utf-8") as f:
                data = f.read()
        except OSError as e:
            raise FloorPlanError(f"{text}: cannot read ({e.strerror})") from None
        return plan_from_json(data, os.path.basename(text))
    raise FloorPlanError(
        f"unknown world {text!r}: expected a built-in ({', '.join(builtin_names())}) or a .json / .yaml file"
    )


def plan_from_json(text: str, source: str) -> FloorPlan:
    """Parse and validate a JSON plan; ``source`` names the file in error messages."""
    try:
        data = json.loads(text)
    except json.JSONDecodeError as e:
        raise FloorPlanError(f"{source}: not valid JSON ({e.msg} at line {e.lineno})") from None
    if not isinstance(data, dict):
        raise FloorPlanError(f"{source}: expected a JSON object")
    unknown = sorted(set(data) - _JSON_FIELDS)
    if unknown:
        raise FloorPlanError(
            f"{source}: unknown field {unknown[0]!r} (allowed: {', '.join(sorted(_JSON_FIELDS))})"
        )
    for key in ("name", "walls", "starts"):
        if key not in data:
            raise FloorPlanError(f"{source}: missing field {key!r}")
    if "description" in data and not isinstance(data["description"], str):
        raise FloorPlanError(f"{source}: description: expected a string")
    return make_plan(data["name"], data["walls"], data["starts"], source)


def _numbers(item, n: int, where: str) -> list[float]:
    if not isinstance(item, (list, tuple)) or len(item) != n:
        raise FloorPlanError(f"{where}: expected {n} numbers")
    out = []
    for v in item:
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            raise FloorPlanError(f"{where}: expected {n} numbers, got {type(v).__name__}")
        if not math.isfinite(v):
            raise FloorPlanError(f"{where}: {v} is not a finite number")
        out.append(float(v))
    return out


def make_plan(name, walls, starts, source: str) -> FloorPlan:
    """Validate raw name / walls / starts (lists or arrays) into a ``FloorPlan``."""
    if not isinstance(name, str) or not 1 <= len(name) <= 64:
        raise FloorPlanError(f"{source}: name: expected a string of 1 to 64 characters")
    if not isinstance(walls, (list, tuple, np.ndarray)) or len(walls) == 0:
        raise FloorPlanError(f"{source}: walls: expected a non-empty list of [x1, y1, x2, y2]")
    if not isinstance(starts, (list, tuple, np.ndarray)) or len(starts) == 0:
        raise FloorPlanError(f"{source}: starts: expected a non-empty list of [x, y, theta]")
    if isinstance(walls, np.ndarray):  # from a loader that built the array itself
        w = np.array(walls, dtype=float)
        if w.ndim != 2 or w.shape[1] != 4:
            raise FloorPlanError(f"{source}: walls: expected an array [m, 4], got shape {w.shape}")
        if not np.isfinite(w).all():
            i = int(np.argmin(np.isfinite(w).all(axis=1)))
            raise FloorPlanError(f"{source}: walls[{i}]: not finite numbers")
    else:
        w = np.array([_numbers(item, 4, f"{source}: walls[{i}]") for i, item in enumerate(walls)])
    lengths = np.hypot(w[:, 2] - w[:, 0], w[:, 3] - w[:, 1])
    if np.any(lengths <= 1e-9):
        raise FloorPlanError(f"{source}: walls[{int(np.argmax(lengths <= 1e-9))}]: zero-length wall")
    bounds = (
        float(min(w[:, 0].min(), w[:, 2].min())),
        float(min(w[:, 1].min(), w[:, 3].min())),
        float(max(w[:, 0].max(), w[:, 2].max())),
        float(max(w[:, 1].max(), w[:, 3].max())),
    )
    s = [tuple(_numbers(item, 3, f"{source}: starts[{i}]")) for i, item in enumerate(starts)]
    clearance = distance_to_walls(np.array([p[:2] for p in s]), w)
    for i, (x, y, _) in enumerate(s):
        if not (bounds[0] < x < bounds[2] and bounds[1] < y < bounds[3]):
            raise FloorPlanError(
                f"{source}: starts[{i}]: ({x:g}, {y:g}) is outside the bounds "
                f"({', '.join(f'{b:g}' for b in bounds)})"
            )
        if clearance[i] < START_WALL_CLEARANCE:
            raise FloorPlanError(
                f"{source}: starts[{i}]: {clearance[i]:.2f} m from a wall, "
                f"closer than {START_WALL_CLEARANCE} m"
            )
        for j in range(i):
            if math.hypot(x - s[j][0], y - s[j][1]) < START_SEPARATION:
                raise FloorPlanError(
                    f"{source}: starts[{i}]: closer than {START_SEPARATION} m to starts[{j}]"
                )
    w.flags.writeable = False
    return FloorPlan(name=name, walls=w, starts=tuple(s), bounds=bounds)


def distance_to_walls(points: np.ndarray, walls: np.ndarray) -> np.ndarray:
    """Exact distance (m) from each point [k, 2] to the nearest wall segment [m, 4]."""
    points = np.asarray(points, float).reshape(-1, 2)
    walls = np.asarray(walls, float).reshape(-1, 4)
    out = np.full(len(points), np.inf)
    a, e = walls[:, :2], walls[:, 2:] - walls[:, :2]
    ee = np.maximum(np.einsum("ij,ij->i", e, e), 1e-18)
    step = max(1, _CHUNK_ELEMENTS // max(1, len(walls)))
    for lo in range(0, len(points), step):
        p = points[lo : lo + step, None, :] - a[None]  # [c, m, 2]
        t = np.clip((p[..., 0] * e[:, 0] + p[..., 1] * e[:, 1]) / ee, 0.0, 1.0)
        dx, dy = p[..., 0] - t * e[:, 0], p[..., 1] - t * e[:, 1]
        out[lo : lo + step] = np.sqrt((dx * dx + dy * dy).min(axis=1))
    return out


def _raster_geometry(plan: FloorPlan, resolution: float) -> GridGeometry:
    margin = 2 * resolution + WALL_THICKNESS
    xmin, ymin, xmax, ymax = plan.bounds
    return GridGeometry(
        resolution=float(resolution),
        origin_x=xmin - margin,
        origin_y=ymin - margin,
        rows=int(math.ceil((ymax - ymin + 2 * margin) / resolution)),
        cols=int(math.ceil((xmax - xmin + 2 * margin) / resolution)),
    )


def rasterize_walls(walls: np.ndarray, geometry: GridGeometry, half_width: float) -> np.ndarray:
    """bool [rows, cols]: cells whose centre lies within ``half_width`` (m) of a wall.
    With ``half_width > resolution / 2`` every wall is a gap-free 4-connected barrier."""
    occ = np.zeros(geometry.shape, dtype=bool)
    res = geometry.resolution
    for x1, y1, x2, y2 in np.asarray(walls, float):
        r0, c0 = geometry.cell_of(np.array([min(x1, x2) - half_width, min(y1, y2) - half_width]))
        r1, c1 = geometry.cell_of(np.array([max(x1, x2) + half_width, max(y1, y2) + half_width]))
        r0, c0 = max(int(r0), 0), max(int(c0), 0)
        r1, c1 = min(int(r1), geometry.rows - 1), min(int(c1), geometry.cols - 1)
        if r1 < r0 or c1 < c0:
            continue
        ys = geometry.origin_y + (np.arange(r0, r1 + 1) + 0.5) * res
        xs = geometry.origin_x + (np.arange(c0, c1 + 1) + 0.5) * res
        ex, ey = x2 - x1, y2 - y1
        px, py = xs[None, :] - x1, ys[:, None] - y1
        t = np.clip((px * ex + py * ey) / (ex * ex + ey * ey), 0.0, 1.0)
        near = np.hypot(px - t * ex, py - t * ey) <= half_width
        occ[r0 : r1 + 1, c0 : c1 + 1] |= near
    return occ


def truth_raster(plan: FloorPlan, resolution: float = 0.05) -> TruthRaster:
    """Ground truth for scoring: the walls rasterized at ``resolution`` m per cell and the
    free cells a robot could see from its start (4-connected to one of the plan's starts)."""
    if not resolution > 0.0:
        raise ValueError(f"resolution must be > 0 m, got {resolution}")
    geometry = _raster_geometry(plan, resolution)
    occupied = rasterize_walls(plan.walls, geometry, max(WALL_THICKNESS / 2, 0.51 * resolution))
    labels, _ = ndimage.label(~occupied)
    rows, cols = geometry.cell_of(np.array([s[:2] for s in plan.starts]))
    start_labels = np.unique(labels[rows, cols])
    reachable = np.isin(labels, start_labels[start_labels > 0])
    occupied.flags.writeable = False
    reachable.flags.writeable = False
    return TruthRaster(geometry=geometry, occupied=occupied, reachable_free=reachable)


def robot_reachable_mask(plan: FloorPlan, resolution: float = START_RASTER_RESOLUTION):
    """(raster, clearance m [rows, cols], bool [rows, cols]): cells a robot centre can reach
    from the plan's starts, keeping ``ROBOT_PASSAGE_CLEARANCE`` from walls. Clearance is a
    conservative (under-)estimate from the raster's distance transform."""
    raster = truth_raster(plan, resolution)
    clearance = (ndimage.distance_transform_edt(~raster.occupied) - 1.0) * resolution
    labels, _ = ndimage.label(raster.reachable_free & (clearance >= ROBOT_PASSAGE_CLEARANCE))
    rows, cols = raster.geometry.cell_of(np.array([s[:2] for s in plan.starts]))
    ids = np.unique(labels[rows, cols])
    return raster, clearance, np.isin(labels, ids[ids > 0])


@functools.lru_cache(maxsize=4)
def _reachable(plan: FloorPlan):
    return robot_reachable_mask(plan)


def standing_problem(plan: FloorPlan, pose) -> str | None:
    """What keeps a robot from standing at ``pose`` (x m, y m, theta rad): not three finite
    numbers, within ``ROBOT_PASSAGE_CLEARANCE`` of a wall, or outside the space robots reach
    from the plan's starts; None if it can stand there."""
    values = np.asarray(pose, float).ravel()
    if values.shape != (3,) or not np.all(np.isfinite(values)):
        return f"a pose is three finite numbers X,Y,THETA, got {list(pose)}"
    xy = values[:2]
    where = f"({xy[0]:g}, {xy[1]:g})"
    wall_m = float(distance_to_walls(xy[None], plan.walls)[0])
    if wall_m < ROBOT_PASSAGE_CLEARANCE:
        return f"{where} is in a wall ({wall_m:.2f} m from one; a robot needs {ROBOT_PASSAGE_CLEARANCE:g} m)"
    raster, _, reachable = _reachable(plan)
    row, col = raster.geometry.cell_of(xy)
    if not (raster.geometry.inside(row, col) and reachable[row, col]):
        return f"{where} is outside {plan.name} (not reachable from its starts)"
    return None


def starts_for(plan: FloorPlan, n: int, rng: np.random.Generator) -> list[tuple]:
    """``n`` start poses (x, y, theta): the plan's own starts first, then random ones drawn
    with ``rng`` from the space robots can reach from the plan's starts, at least
    ``SAMPLED_START_CLEARANCE`` from walls and ``START_SEPARATION`` from the other starts."""
    if n < 0:
        raise ValueError(f"number of starts must be >= 0, got {n}")
    starts = [tuple(float(v) for v in s) for s in plan.starts[:n]]
    if len(starts) == n:
        return starts
    raster, clearance, reachable = robot_reachable_mask(plan)
    res = raster.geometry.resolution
    rows, cols = np.nonzero(reachable & (clearance >= SAMPLED_START_CLEARANCE + res))
    order = rng.permutation(len(rows))
    centres = raster.geometry.center_of(rows[order], cols[order])
    centres = centres + rng.uniform(-res / 2, res / 2, size=centres.shape)
    chosen = np.array([s[:2] for s in starts]).reshape(-1, 2)
    for xy in centres:
        if len(chosen) and np.min(np.hypot(*(chosen - xy).T)) < START_SEPARATION:
            continue
        if distance_to_walls(xy[None], plan.walls)[0] < SAMPLED_START_CLEARANCE:
            continue
        starts.append((float(xy[0]), float(xy[1]), float(rng.uniform(-math.pi, math.pi))))
        chosen = np.vstack([chosen, xy])
        if len(starts) == n:
            return starts
    raise FloorPlanError(f"{plan.name}: room for only {len(starts)} robot starts, {n} requested")
