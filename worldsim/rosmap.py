"""A ROS map_server map (YAML + PGM/PNG image) as a world.

The YAML is read by a small strict parser: flat ``key: value`` lines, ``#`` comments, keys
``image`` (path relative to the YAML), ``resolution`` (m/pixel), ``origin`` ([x, y, yaw] of
the lower-left pixel, m and rad), ``negate`` (0/1), ``occupied_thresh``, ``free_thresh``
and ``mode`` (trinary | scale | raw, default trinary). Anything else is an error.

A pixel is occupied as in map_server: with p = (255 - v) / 255 (or v / 255 if ``negate``),
v the mean of its colour channels, occupied where p > occupied_thresh, free where
p < free_thresh. In ``raw`` mode v is the occupancy in percent (0..100): occupied where
v > 100 * occupied_thresh, free where v < 100 * free_thresh. Occupied pixels are merged
greedily into rectangles (maximal runs per row, stacked while identical rows follow), each
rectangle becoming 4 wall segments; the image's border is a wall as well, so robots cannot
leave the map. Starts are two seeded samples from the largest robot-reachable known-free
region (``starts_for`` draws more when needed).
"""

from __future__ import annotations

import math
import os
import re

import numpy as np
from PIL import Image
from scipy import ndimage

from worldsim.floorplan import (
    ROBOT_PASSAGE_CLEARANCE,
    SAMPLED_START_CLEARANCE,
    START_SEPARATION,
    FloorPlan,
    FloorPlanError,
    make_plan,
)

MAX_IMAGE_SIDE = 8192  # pixels
START_SEED = 0  # seed of the start sampling, so a map always gives the same starts
N_STARTS = 2
_KEYS = {"image", "resolution", "origin", "negate", "occupied_thresh", "free_thresh", "mode"}
_REQUIRED = ("image", "resolution", "origin", "occupied_thresh", "free_thresh")
_LINE_RE = re.compile(r"^([A-Za-z_][A-Za-z0-9_]*)\s*:\s*(.*)$")


def _strip_comment(line: str) -> str:
    quote = None
    for i, ch in enumerate(line):
        if ch in "'\"":
            quote = None if quote == ch else (quote or ch)
        elif ch == "#" and quote is None and (i == 0 or line[i - 1].isspace()):
            return line[:i]
    return line


def _number(text: str, where: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise FloorPlanError(f"{where}: expected a number, got {text!r}") from None
    if not math.isfinite(v):
        raise FloorPlanError(f"{where}: {text} is not a finite number")
    return v


def parse_map_yaml(text: str, source: str) -> dict:
    """The map_server keys of a YAML text as Python values (defaults filled in)."""
    raw: dict[str, tuple[int, str]] = {}
    for lineno, line in enumerate(text.splitlines(), 1):
        line = _strip_comment(line).rstrip()
        if not line.strip():
            continue
        m = _LINE_RE.match(line)
        if m is None:
            raise FloorPlanError(f"{source}: line {lineno}: expected 'key: value'")
        key, value = m.group(1), m.group(2).strip()
        if key not in _KEYS:
            raise FloorPlanError(
                f"{source}: line {lineno}: unknown key {key!r} (allowed: {', '.join(sorted(_KEYS))})"
            )
        if key in raw:
            raise FloorPlanError(f"{source}: line {lineno}: duplicate key {key!r}")
        raw[key] = (lineno, value)
    for key in _REQUIRED:
        if key not in raw:
            raise FloorPlanError(f"{source}: missing key {key!r}")

    def where(key):
        return f"{source}: line {raw[key][0]}: {key}"

    out = {}
    image = raw["image"][1]
    if len(image) >= 2 and image[0] == image[-1] and image[0] in "'\"":
        image = image[1:-1]
    if not image:
        raise FloorPlanError(f"{where('image')}: empty image path")
    out["image"] = image
    out["resolution"] = _number(raw["resolution"][1], where("resolution"))
    if out["resolution"] <= 0.0:
        raise FloorPlanError(f"{where('resolution')}: must be > 0")
    origin = raw["origin"][1]
    if not (origin.startswith("[") and origin.endswith("]")):
        raise FloorPlanError(f"{where('origin')}: expected [x, y, yaw]")
    parts = [p.strip() for p in origin[1:-1].split(",")]
    if len(parts) != 3:
        raise FloorPlanError(f"{where('origin')}: expected [x, y, yaw], got {len(parts)} values")
    out["origin"] = tuple(_number(p, where("origin")) for p in parts)
    for key in ("occupied_thresh", "free_thresh"):
        out[key] = _number(raw[key][1], where(key))
        if not 0.0 <= out[key] <= 1.0:
            raise FloorPlanError(f"{where(key)}: must be in [0, 1]")
    if out["free_thresh"] >= out["occupied_thresh"]:
        raise FloorPlanError(f"{where('free_thresh')}: must be below occupied_thresh")
    negate = raw.get("negate", (0, "0"))[1]
    if negate not in ("0", "1", "true", "false"):
        raise FloorPlanError(f"{where('negate')}: expected 0 or 1, got {negate!r}")
    out["negate"] = negate in ("1", "true")
    mode = raw.get("mode", (0, "trinary"))[1]
    if mode not in ("trinary", "scale", "raw"):
        raise FloorPlanError(f"{where('mode')}: expected trinary, scale or raw, got {mode!r}")
    out["mode"] = mode
    return out


def classify_pixels(values: np.ndarray, meta: dict) -> tuple[np.ndarray, np.ndarray]:
    """(occupied, free) bool masks of an image's mean channel values (0..255)."""
    v = np.asarray(values, float)
    if meta["mode"] == "raw":
        return ((v > 100.0 * meta["occupied_thresh"]) & (v <= 100.0), v < 100.0 * meta["free_thresh"])
    p = v / 255.0 if meta["negate"] else (255.0 - v) / 255.0
    return p > meta["occupied_thresh"], p < meta["free_thresh"]


def occupied_rectangles(occupied: np.ndarray) -> np.ndarray:
    """Greedy cover of the True cells by rectangles: int64 [k, 4] (row0, col0, row1, col1),
    ends exclusive. Maximal runs of each row are stacked while the next row has the same run."""
    occ = np.asarray(occupied, bool)
    edges = np.diff(np.pad(occ, ((0, 0), (1, 1))).astype(np.int8), axis=1)
    run_rows, run_c0 = np.nonzero(edges == 1)
    _, run_c1 = np.nonzero(edges == -1)
    bounds = np.searchsorted(run_rows, np.arange(occ.shape[0] + 1))
    open_runs: dict[tuple[int, int], int] = {}
    rects = []
    for r in range(occ.shape[0] + 1):
        lo, hi = (bounds[r], bounds[r + 1]) if r < occ.shape[0] else (0, 0)
        current = set(zip(run_c0[lo:hi].tolist(), run_c1[lo:hi].tolist(), strict=True))
        for key in [k for k in open_runs if k not in current]:
            rects.append((open_runs.pop(key), key[0], r, key[1]))
        for key in current:
            open_runs.setdefault(key, r)
    return np.array(rects, dtype=np.int64).reshape(-1, 4)


def rectangle_walls(rects: np.ndarray, resolution: float, origin) -> np.ndarray:
    """Rectangles in cells (row0, col0, row1, col1) -> float [4k, 4] segments in the world
    frame, given the map's resolution (m/cell) and origin (x, y, yaw) of cell (0, 0)'s corner."""
    r = np.asarray(rects, float).reshape(-1, 4) * resolution
    y0, x0, y1, x1 = r[:, 0], r[:, 1], r[:, 2], r[:, 3]
    segs = np.concatenate(
        [
            np.stack(s, axis=1)
            for s in ((x0, y0, x1, y0), (x1, y0, x1, y1), (x1, y1, x0, y1), (x0, y1, x0, y0))
        ]
    )
    ox, oy, yaw = origin
    c, s = math.cos(yaw), math.sin(yaw)
    out = np.empty_like(segs)
    for k in (0, 2):
        out[:, k] = ox + c * segs[:, k] - s * segs[:, k + 1]
        out[:, k + 1] = oy + s * segs[:, k] + c * segs[:, k + 1]
    return out


def _sample_starts(occupied, free, resolution, origin, rng) -> list[tuple]:
    # Pixels outside the image count as walls (the border is one).
    padded = np.pad(~occupied, 1, constant_values=False)
    clearance = (ndimage.distance_transform_edt(padded)[1:-1, 1:-1] - 1.0) * resolution
    passable = free & (clearance >= ROBOT_PASSAGE_CLEARANCE)
    labels, n = ndimage.label(passable)
    if n == 0:
        return []
    sizes = np.bincount(labels.ravel())[1:]
    region = (labels == 1 + int(np.argmax(sizes))) & (clearance >= SAMPLED_START_CLEARANCE + resolution)
    rows, cols = np.nonzero(region)
    ox, oy, yaw = origin
    c, s = math.cos(yaw), math.sin(yaw)
    starts: list[tuple] = []
    for k in rng.permutation(len(rows))[:1000]:
        mx, my = (cols[k] + 0.5) * resolution, (rows[k] + 0.5) * resolution
        x, y = ox + c * mx - s * my, oy + s * mx + c * my
        if all(math.hypot(x - p[0], y - p[1]) >= START_SEPARATION for p in starts):
            starts.append((x, y, float(rng.uniform(-math.pi, math.pi))))
            if len(starts) == N_STARTS:
                break
    return starts


def load_rosmap(yaml_path) -> FloorPlan:
    """Load a map_server YAML (and its image) as a ``FloorPlan`` named after the YAML file."""
    yaml_path = os.fspath(yaml_path)
    source = os.path.basename(yaml_path)
    try:
        with open(yaml_path, encoding="utf-8") as f:
            meta = parse_map_yaml(f.read(), source)
    except (OSError, UnicodeDecodeError) as e:
        raise FloorPlanError(f"{yaml_path}: cannot read ({getattr(e, 'strerror', None) or e})") from None
    image_path = os.path.join(os.path.dirname(yaml_path), meta["image"])
    try:
        with Image.open(image_path) as img:
            if img.mode not in ("1", "L", "LA", "P", "RGB", "RGBA"):
                raise FloorPlanError(f"{source}: image: unsupported pixel mode {img.mode}")
            if max(img.size) > MAX_IMAGE_SIDE:
                raise FloorPlanError(
                    f"{source}: image: {img.size[0]}x{img.size[1]} pixels, "
                    f"more than {MAX_IMAGE_SIDE} per side"
                )
            pixels = np.asarray(img.convert("RGB"), float).mean(axis=2)
    except OSError as e:
        raise FloorPlanError(f"{source}: image: cannot read {meta['image']} ({e})") from None
    occupied, free = classify_pixels(pixels[::-1], meta)  # row 0 = lowest y, as in grid.py
    rows, cols = occupied.shape
    border = np.array([[0, 0, rows, cols]])
    walls = rectangle_walls(
        np.vstack([border, occupied_rectangles(occupied)]), meta["resolution"], meta["origin"]
    )
    starts = _sample_starts(
        occupied, free, meta["resolution"], meta["origin"], np.random.default_rng(START_SEED)
    )
    if not starts:
        raise FloorPlanError(
            f"{source}: no free space with {SAMPLED_START_CLEARANCE} m clearance for a robot start"
        )
    name = os.path.splitext(source)[0][:64] or "rosmap"
    return make_plan(name, walls, starts, source)
