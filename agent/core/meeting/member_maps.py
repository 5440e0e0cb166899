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
from dataclasses import dataclass

import numpy as np

from agent.core.slam.mapping import LogOddsGrid
from protocol.grid import CLAMP_LOGODDS, GridGeometry, logodds_from_int8
from protocol.se2 import transform_points


@dataclass(frozen=True, eq=False)
class MemberMap:
    """A member's map as last received: ``version``, int8 ``occupancy`` laid out by
    ``geometry`` (the member's map frame) and its ``digest`` (``map_digest``)."""

    version: int
    occupancy: np.ndarray
    geometry: GridGeometry
    digest: str
    incarnation: int = 0  # the member's process start that made it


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


def member_layer(lattice: GridGeometry, m: MemberMap, T_me_member, key: tuple) -> MemberLayer | None:
    """Member map ``m`` on the cell lattice of ``lattice`` (my map frame): each cell takes the
    log-odds of the member cell under its centre (nearest cell; 0 off the member's map);
    None if ``m`` has no known cell."""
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
) -> FusedLayer | None:
    """The layer of ``members`` ((MemberMap, T_me_member) pairs) on the cell lattice of
    ``lattice`` (my grid's geometry; my map frame); None if no member map has a known cell.
    Parts of ``previous`` made from the same member map version and transform, on the same
    lattice, are reused instead of resampled."""
    kept = {
        p.key: p for p in (previous.parts if previous is not None else ()) if _on_lattice(lattice, p.geometry)
    }
    parts = []
    for m, T in members:
        part_key = (m.digest, m.version, m.geometry, tuple(float(v) for v in T))
        part = kept.get(part_key) or member_layer(lattice, m, T, part_key)
        if part is not None:
            parts.append(part)
    if not parts:
        return None
    res = lattice.resolution
    offsets = [
        (
            round((p.geometry.origin_y - lattice.origin_y) / res),
            round((p.geometry.origin_x - lattice.origin_x) / res),
        )
        for p in parts
    ]
    r0 = min(r for r, _ in offsets)
    c0 = min(c for _, c in offsets)
    r1 = max(r + p.geometry.rows for (r, _), p in zip(offsets, parts, strict=True))
    c1 = max(c + p.geometry.cols for (_, c), p in zip(offsets, parts, strict=True))
    geometry = GridGeometry(res, lattice.origin_x + c0 * res, lattice.origin_y + r0 * res, r1 - r0, c1 - c0)
    layer = np.zeros(geometry.shape, np.float32)
    for (r, c), p in zip(offsets, parts, strict=True):
        layer[r - r0 : r - r0 + p.geometry.rows, c - c0 : c - c0 + p.geometry.cols] += p.logodds
    layer.setflags(write=False)
    return FusedLayer(key, geometry, layer, tuple(parts))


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
