"""Cluster members' maps blended into mine (pure numpy).

A member's map is ROS int8 occupancy in its own map frame. Blended into my map frame with
``T_me_member`` (from the cluster transforms), it becomes a ``FusedLayer``: the sum of the
members' log-odds sampled (nearest cell) at the centres of cells on my grid's lattice. My
grid only ever grows by whole cells (``agent.core.slam.mapping``), so a layer built once stays
aligned with it; ``fused_logodds`` adds it to my current grid and clamps. The layer is rebuilt
only when a member map or a transform changes, not per scan.
"""

from __future__ import annotations

import hashlib
import math
from dataclasses import dataclass, field

import numpy as np

from agent.core.slam.mapping import LogOddsGrid
from protocol.grid import CLAMP_LOGODDS, GridGeometry, logodds_from_int8
from protocol.params import Params, at_least, positive
from protocol.schema import ProtocolError
from protocol.se2 import transform_points

ROTATED_BOX_AREA = 2  # a box turned by any angle fits in a box this many times its area


@dataclass(frozen=True)
class MapBounds(Params):
    """What a peer's map (a member's SharedMap, a bundle's map) may be, and what members'
    maps blended into mine may cost."""

    # m; every map lies within this of its map frame's origin in x and y, and so does a
    # member's map in mine (a campus is ~400 m; room for a log whose odometry starts far off)
    site_extent_m: float = positive(10_000.0)
    # cells of one peer map: 4096^2, a 205 m square at 5 cm (16 MB int8; its layer on my
    # grid costs ~40 bytes a cell while it is built)
    max_map_cells: int = at_least(4096 * 4096, 1)
    # cells of the members' layer on my grid (float32: 4 bytes a cell): four such maps side by side
    max_fused_cells: int = at_least(4 * 4096 * 4096, 1)


def check_peer_map(geometry: GridGeometry, resolution_m: float, bounds: MapBounds) -> None:
    """ProtocolError naming the field unless a peer's map of ``geometry`` has my grid's
    ``resolution_m`` (the fleet's cell size), at most ``max_map_cells`` cells, and lies
    within ``site_extent_m`` of its frame's origin."""
    if not math.isclose(geometry.resolution, resolution_m, rel_tol=1e-9):
        raise ProtocolError(
            "resolution", f"{geometry.resolution:g} m cells, the fleet's are {resolution_m:g} m"
        )
    cells = geometry.rows * geometry.cols
    if cells > bounds.max_map_cells:
        raise ProtocolError("occupancy", f"{cells} cells, more than {bounds.max_map_cells}")
    x1 = geometry.origin_x + geometry.cols * geometry.resolution
    y1 = geometry.origin_y + geometry.rows * geometry.resolution
    extent = max(abs(geometry.origin_x), abs(geometry.origin_y), abs(x1), abs(y1))
    if extent > bounds.site_extent_m:
        raise ProtocolError(
            "origin", f"the map reaches {extent:.0f} m out, the site is {bounds.site_extent_m:g} m"
        )


@dataclass(frozen=True, eq=False)
class MemberMap:
    """A member's map as last received: ``version``, int8 ``occupancy`` laid out by
    ``geometry`` (the member's map frame), its ``digest`` (``map_digest``) and the member's
    ``node_poses`` [N, 3] T_map_node it is drawn at (none from an exchange bundle) and its
    ``corrections`` {edge id: D} of the member's anchored edges at this map (none from a
    bundle)."""

    version: int
    occupancy: np.ndarray
    geometry: GridGeometry
    digest: str
    incarnation: int = 0  # the member's process start that made it
    node_poses: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    corrections: dict = field(default_factory=dict)


@dataclass(frozen=True, eq=False)
class MemberLayer:
    """One member's map resampled on my grid's lattice: log-odds on ``geometry`` (my map
    frame); ``key`` names the member map (digest, version, geometry) and T_me_member it was
    made from."""

    key: tuple
    geometry: GridGeometry
    logodds: np.ndarray


@dataclass(frozen=True, eq=False)
class FusedLayer:
    """Members' log-odds summed on ``geometry`` (my map frame, my grid's lattice); ``key``
    names the member maps and transforms it was built from, ``parts`` are their
    resampled layers (kept, so a rebuild resamples only the members that changed)."""

    key: tuple
    geometry: GridGeometry
    logodds: np.ndarray
    parts: tuple[MemberLayer, ...] = ()


def map_digest(occupancy: np.ndarray) -> str:
    """16 hex digits of blake2b over the map's shape and int8 bytes."""
    h = hashlib.blake2b(digest_size=8)
    h.update(np.asarray(occupancy.shape, np.int64).tobytes())
    h.update(np.ascontiguousarray(occupancy, np.int8).tobytes())
    return h.hexdigest()


def _known_box(m: MemberMap):
    """(x0, y0, x1, y1) m of the member's known cells in its frame, or None."""
    known = m.occupancy >= 0
    rows, cols = np.flatnonzero(known.any(axis=1)), np.flatnonzero(known.any(axis=0))
    if len(rows) == 0:
        return None
    g = m.geometry
    return (
        g.origin_x + cols[0] * g.resolution,
        g.origin_y + rows[0] * g.resolution,
        g.origin_x + (cols[-1] + 1) * g.resolution,
        g.origin_y + (rows[-1] + 1) * g.resolution,
    )


def _on_lattice(lattice: GridGeometry, g: GridGeometry) -> bool:
    """Whether ``g``'s cells are cells of ``lattice`` (same size, origin a whole number of cells off)."""
    if g.resolution != lattice.resolution:
        return False
    offsets = ((g.origin_x - lattice.origin_x) / g.resolution, (g.origin_y - lattice.origin_y) / g.resolution)
    return all(abs(o - round(o)) < 1e-6 for o in offsets)


def member_layer(
    lattice: GridGeometry, m: MemberMap, T_me_member, key: tuple, bounds: MapBounds = MapBounds()
) -> MemberLayer | None:
    """Member map ``m`` on the cell lattice of ``lattice`` (my map frame): each cell takes the
    log-odds of the member cell under its centre (nearest cell; 0 off the member's map),
    within the site (``bounds.site_extent_m`` of my frame's origin); None if ``m`` has no
    known cell there. ValueError if its window would hold more than ``ROTATED_BOX_AREA``
    times ``bounds.max_map_cells`` cells (a member map of another cell size)."""
    box = _known_box(m)
    if box is None:
        return None
    T = np.asarray(T_me_member, float)
    x0, y0, x1, y1 = box
    corners = transform_points(T, np.array([[x0, y0], [x1, y0], [x0, y1], [x1, y1]]))
    res = lattice.resolution
    c = (corners[:, 0] - lattice.origin_x) / res
    r = (corners[:, 1] - lattice.origin_y) / res
    r0, r1, c0, c1 = math.floor(r.min()), math.ceil(r.max()), math.floor(c.min()), math.ceil(c.max())
    site = bounds.site_extent_m  # the window, clipped to the site's cells
    r0, c0 = (
        max(r0, math.floor((-site - lattice.origin_y) / res)),
        max(c0, math.floor((-site - lattice.origin_x) / res)),
    )
    r1, c1 = (
        min(r1, math.ceil((site - lattice.origin_y) / res)),
        min(c1, math.ceil((site - lattice.origin_x) / res)),
    )
    if r1 <= r0 or c1 <= c0:
        return None
    cells, budget = (r1 - r0) * (c1 - c0), ROTATED_BOX_AREA * bounds.max_map_cells
    if cells > budget:
        raise ValueError(f"its window on my grid has {cells} cells, more than {budget}")
    geometry = GridGeometry(res, lattice.origin_x + c0 * res, lattice.origin_y + r0 * res, r1 - r0, c1 - c0)
    # My cell (i, j) has its centre p = a + (j, i) res (a: the window's first centre); the
    # member cell under it is floor((T^-1 p - member origin) / member res), affine in (i, j).
    cos, sin = math.cos(T[2]), math.sin(T[2])
    mg = m.geometry
    k = res / mg.resolution
    ax, ay = geometry.origin_x + 0.5 * res - T[0], geometry.origin_y + 0.5 * res - T[1]
    i = np.arange(geometry.rows, dtype=np.float64)[:, None]
    j = np.arange(geometry.cols, dtype=np.float64)[None, :]
    row = np.floor(cos * k * i - sin * k * j + (-sin * ax + cos * ay - mg.origin_y) / mg.resolution)
    col = np.floor(sin * k * i + cos * k * j + (cos * ax + sin * ay - mg.origin_x) / mg.resolution)
    # Off-map cells land on a zero border around the member's log-odds.
    np.clip(row, -1, mg.rows, out=row)
    np.clip(col, -1, mg.cols, out=col)
    padded = np.zeros((mg.rows + 2, mg.cols + 2), np.float32)
    padded[1:-1, 1:-1] = logodds_from_int8(m.occupancy)
    values = padded.ravel()[(row.astype(np.int64) + 1) * (mg.cols + 2) + (col.astype(np.int64) + 1)]
    values.setflags(write=False)
    return MemberLayer(key, geometry, values)


def fused_layer(
    lattice: GridGeometry,
    members: list[tuple[MemberMap, tuple]],
    key: tuple,
    previous: FusedLayer | None = None,
    bounds: MapBounds = MapBounds(),
) -> tuple[FusedLayer | None, tuple]:
    """(layer, refused): the layer of ``members`` ((MemberMap, T_me_member) pairs) on the
    cell lattice of ``lattice`` (my grid's geometry; my map frame), None if no member map has
    a known cell, and (index in ``members``, why) of the member maps left out.
    Parts of ``previous`` made from the same member map version and transform, on the same
    lattice, are reused instead of resampled. A member map whose part cannot be made (too
    large, out of memory) or would grow the layer beyond ``bounds.max_fused_cells`` is left
    out."""
    kept = {
        p.key: p for p in (previous.parts if previous is not None else ()) if _on_lattice(lattice, p.geometry)
    }
    res = lattice.resolution
    parts, offsets, refused, box = [], [], [], None
    for index, (m, T) in enumerate(members):
        part_key = (m.digest, m.version, m.geometry, tuple(float(v) for v in T))
        try:
            part = kept.get(part_key) or member_layer(lattice, m, T, part_key, bounds)
        except (ValueError, MemoryError) as err:
            refused.append((index, f"{type(err).__name__}: {err}"))
            continue
        if part is None:
            continue
        r = round((part.geometry.origin_y - lattice.origin_y) / res)
        c = round((part.geometry.origin_x - lattice.origin_x) / res)
        grown = (r, c, r + part.geometry.rows, c + part.geometry.cols)
        if box is not None:
            grown = (
                min(box[0], grown[0]),
                min(box[1], grown[1]),
                max(box[2], grown[2]),
                max(box[3], grown[3]),
            )
        cells = (grown[2] - grown[0]) * (grown[3] - grown[1])
        if cells > bounds.max_fused_cells:
            refused.append((index, f"the layer would have {cells} cells, more than {bounds.max_fused_cells}"))
            continue
        parts.append(part)
        offsets.append((r, c))
        box = grown
    if not parts:
        return None, tuple(refused)
    r0, c0, r1, c1 = box
    geometry = GridGeometry(res, lattice.origin_x + c0 * res, lattice.origin_y + r0 * res, r1 - r0, c1 - c0)
    layer = np.zeros(geometry.shape, np.float32)
    for (r, c), p in zip(offsets, parts, strict=True):
        layer[r - r0 : r - r0 + p.geometry.rows, c - c0 : c - c0 + p.geometry.cols] += p.logodds
    layer.setflags(write=False)
    return FusedLayer(key, geometry, layer, tuple(parts)), tuple(refused)


def fused_logodds(grid: LogOddsGrid, layer: FusedLayer | None) -> tuple[np.ndarray, GridGeometry]:
    """My grid plus the layer on the union of both extents (float32 log-odds, clamped to
    +-CLAMP_LOGODDS; my map frame). Without a layer: my grid's own (read-only) array."""
    g = grid.geometry
    if layer is None:
        return grid.logodds, g
    lg = layer.geometry
    dc = (lg.origin_x - g.origin_x) / g.resolution
    dr = (lg.origin_y - g.origin_y) / g.resolution
    if abs(dc - round(dc)) > 1e-6 or abs(dr - round(dr)) > 1e-6 or lg.resolution != g.resolution:
        raise ValueError("fused_logodds: the layer is not on my grid's cell lattice")
    dc, dr = int(round(dc)), int(round(dr))
    r0, c0 = min(0, dr), min(0, dc)
    r1, c1 = max(g.rows, dr + lg.rows), max(g.cols, dc + lg.cols)
    out = np.zeros((r1 - r0, c1 - c0), np.float32)
    out[-r0 : -r0 + g.rows, -c0 : -c0 + g.cols] = grid.logodds
    out[dr - r0 : dr - r0 + lg.rows, dc - c0 : dc - c0 + lg.cols] += layer.logodds
    np.clip(out, -CLAMP_LOGODDS, CLAMP_LOGODDS, out=out)
    return out, GridGeometry(
        g.resolution, g.origin_x + c0 * g.resolution, g.origin_y + r0 * g.resolution, r1 - r0, c1 - c0
    )
