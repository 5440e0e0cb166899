"""Members' maps laid on my lattice (``agent.core.meeting.member_maps``): each of my cells
takes the member cell under its centre, checked cell for cell against a brute-force
resampling; reused parts equal fresh ones; the fused map clamps and covers both extents; the
digest follows the content."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from agent.core.meeting import member_maps
from agent.core.meeting.member_maps import (
    MapBounds,
    MemberMap,
    check_peer_map,
    fused_layer,
    fused_logodds,
    map_digest,
    member_layer,
)
from agent.core.slam.mapping import LogOddsGrid
from protocol.grid import CLAMP_LOGODDS, GridGeometry, logodds_from_int8
from protocol.schema import ProtocolError
from protocol.se2 import inverse, transform_points

RES = 0.05
LATTICE = GridGeometry(RES, -1.3, 0.45, 50, 60)  # my grid: its origin a whole number of cells off 0


def random_member(rng: np.random.Generator, rows=24, cols=30, resolution=RES, version=1) -> MemberMap:
    """A member map with unknown, free and occupied cells (and unknown margins), its origin
    anywhere in its own frame."""
    occupancy = rng.choice(np.array([-1, 0, 20, 70, 100], np.int8), size=(rows, cols))
    occupancy[:2, :] = -1
    occupancy[:, -3:] = -1
    geometry = GridGeometry(resolution, *rng.uniform(-1.0, 1.0, 2), rows, cols)
    return MemberMap(version, occupancy, geometry, map_digest(occupancy))


def brute_force(window: GridGeometry, m: MemberMap, T_me_member):
    """(values, ambiguous) on ``window``: per cell the member's log-odds at the member cell
    that holds the cell's centre carried into the member frame (0 off the member map), and
    where that centre lies within 1e-6 cells of a member cell edge (either cell may be
    meant)."""
    i, j = np.mgrid[0 : window.rows, 0 : window.cols]
    centres = np.stack(
        [window.origin_x + (j + 0.5) * window.resolution, window.origin_y + (i + 0.5) * window.resolution], -1
    ).reshape(-1, 2)
    q = transform_points(inverse(np.asarray(T_me_member, float)), centres)
    g = m.geometry
    fc, fr = (q[:, 0] - g.origin_x) / g.resolution, (q[:, 1] - g.origin_y) / g.resolution
    row, col = np.floor(fr).astype(int), np.floor(fc).astype(int)
    inside = (row >= 0) & (row < g.rows) & (col >= 0) & (col < g.cols)
    member_logodds = logodds_from_int8(m.occupancy)
    values = np.zeros(len(q), np.float32)
    values[inside] = member_logodds[row[inside], col[inside]]
    near_edge = np.minimum(np.abs(fr - np.rint(fr)), np.abs(fc - np.rint(fc))) < 1e-6
    return values.reshape(window.shape), near_edge.reshape(window.shape)


def padded(g: GridGeometry, cells: int) -> GridGeometry:
    return GridGeometry(
        g.resolution,
        g.origin_x - cells * g.resolution,
        g.origin_y - cells * g.resolution,
        g.rows + 2 * cells,
        g.cols + 2 * cells,
    )


def on_lattice(g: GridGeometry, lattice: GridGeometry) -> bool:
    offsets = ((g.origin_x - lattice.origin_x) / RES, (g.origin_y - lattice.origin_y) / RES)
    return g.resolution == lattice.resolution and all(abs(o - round(o)) < 1e-9 for o in offsets)


# ----------------------------------------------------------------------------- member_layer


@settings(max_examples=40, deadline=None)
@given(
    seed=st.integers(0, 2**32 - 1),
    x=st.floats(-2.0, 2.0),
    y=st.floats(-2.0, 2.0),
    theta=st.floats(-math.pi, math.pi),
    member_resolution=st.sampled_from([RES, 0.1, 0.025]),
)
def test_a_member_map_lands_where_the_transform_says_cell_for_cell(seed, x, y, theta, member_resolution):
    """Every cell of the layer, and every cell in a 3-cell margin around it (which must be
    0), matches the brute-force resampling of the member map under T_me_member."""
    m = random_member(np.random.default_rng(seed), resolution=member_resolution)
    T = (x, y, theta)
    layer = member_layer(LATTICE, m, T, key=("m", 1))
    assert on_lattice(layer.geometry, LATTICE) and layer.key == ("m", 1)
    window = padded(layer.geometry, 3)
    want, ambiguous = brute_force(window, m, T)
    got = np.zeros(window.shape, np.float32)
    got[3:-3, 3:-3] = layer.logodds
    assert ambiguous.mean() < 0.01
    assert np.array_equal(got[~ambiguous], want[~ambiguous])
    assert np.count_nonzero(want) > 0.3 * np.count_nonzero(m.occupancy >= 0) * (member_resolution / RES) ** 2


def test_an_axis_aligned_whole_cell_shift_copies_the_member_cells():
    """T = (whole cells, no turn) between lattices that share cell edges: the layer is the
    member's log-odds itself, shifted."""
    rng = np.random.default_rng(4)
    occupancy = rng.choice(np.array([-1, 0, 100], np.int8), size=(10, 12))
    occupancy[0, 0] = 100  # the known box is the whole map
    occupancy[-1, -1] = 0
    m = MemberMap(2, occupancy, GridGeometry(RES, 0.0, 0.0, 10, 12), map_digest(occupancy))
    T = (7 * RES + LATTICE.origin_x, 4 * RES + LATTICE.origin_y, 0.0)
    layer = member_layer(LATTICE, m, T, key=())
    g = layer.geometry
    r, c = round((T[1] - g.origin_y) / RES), round((T[0] - g.origin_x) / RES)
    assert on_lattice(g, LATTICE) and 0 <= r <= 1 and 0 <= c <= 1  # a rounding margin at most
    assert g.rows - r - 10 in (0, 1) and g.cols - c - 12 in (0, 1)
    want = np.zeros(g.shape, np.float32)
    want[r : r + 10, c : c + 12] = logodds_from_int8(occupancy)
    assert np.array_equal(layer.logodds, want)
    assert not layer.logodds.flags.writeable


def test_a_map_without_a_known_cell_makes_no_layer():
    m = MemberMap(1, np.full((5, 5), -1, np.int8), GridGeometry(RES, 0.0, 0.0, 5, 5), "x")
    assert member_layer(LATTICE, m, (0.0, 0.0, 0.0), key=()) is None
    assert fused_layer(LATTICE, [(m, (0.0, 0.0, 0.0))], key=()) == (None, ())


# ----------------------------------------------------------------------------- fused_layer


def test_the_fused_layer_sums_its_parts_where_each_lies():
    rng = np.random.default_rng(11)
    members = [(random_member(rng), (0.3, -0.2, 0.4)), (random_member(rng, 20, 18), (1.1, 0.9, -2.0))]
    layer, _ = fused_layer(LATTICE, members, key=("k",))
    assert on_lattice(layer.geometry, LATTICE) and layer.key == ("k",) and len(layer.parts) == 2
    want = np.zeros(layer.geometry.shape, np.float32)
    for part, (m, T) in zip(layer.parts, members, strict=True):
        r = round((part.geometry.origin_y - layer.geometry.origin_y) / RES)
        c = round((part.geometry.origin_x - layer.geometry.origin_x) / RES)
        want[r : r + part.geometry.rows, c : c + part.geometry.cols] += part.logodds
        alone = member_layer(LATTICE, m, T, key=part.key)
        assert alone.geometry == part.geometry and np.array_equal(alone.logodds, part.logodds)
    assert np.array_equal(layer.logodds, want)
    parts = [p.geometry for p in layer.parts]  # the layer is their bounding box, no more
    g = layer.geometry
    assert g.origin_x == min(p.origin_x for p in parts) and g.origin_y == min(p.origin_y for p in parts)
    assert g.origin_x + g.cols * RES == pytest.approx(max(p.origin_x + p.cols * RES for p in parts))
    assert g.origin_y + g.rows * RES == pytest.approx(max(p.origin_y + p.rows * RES for p in parts))


def test_reused_parts_are_identical_to_fresh_ones():
    """After my grid grew by whole cells, an unchanged member's part is reused and equals a
    freshly resampled one; a new version, a moved transform or another lattice resamples."""
    rng = np.random.default_rng(5)
    a, b = random_member(rng), random_member(rng, version=3)
    T_a, T_b = (0.4, -0.2, 0.7), (-0.5, 0.8, 2.5)
    first, _ = fused_layer(LATTICE, [(a, T_a), (b, T_b)], ("first",))
    grown = GridGeometry(RES, LATTICE.origin_x - 7 * RES, LATTICE.origin_y - 2 * RES, 80, 90)
    b4 = MemberMap(4, b.occupancy.copy(), b.geometry, b.digest)
    again, _ = fused_layer(grown, [(a, T_a), (b4, T_b)], ("again",), previous=first)
    fresh, _ = fused_layer(grown, [(a, T_a), (b4, T_b)], ("again",))
    assert again.parts[0] is first.parts[0] and again.parts[1] is not first.parts[1]
    for reused, new in zip(again.parts, fresh.parts, strict=True):
        assert reused.key == new.key and reused.geometry == new.geometry
        assert np.array_equal(reused.logodds, new.logodds)
    assert again.geometry == fresh.geometry and np.array_equal(again.logodds, fresh.logodds)
    moved, _ = fused_layer(grown, [(a, (0.4, -0.2, 0.71))], ("moved",), previous=first)
    assert moved.parts[0] is not first.parts[0]
    shifted = GridGeometry(RES, LATTICE.origin_x + 0.3 * RES, LATTICE.origin_y, 50, 60)
    other, _ = fused_layer(shifted, [(a, T_a)], ("shifted",), previous=first)
    assert other.parts[0] is not first.parts[0] and on_lattice(other.geometry, shifted)


# ----------------------------------------------------------------------------- fused_logodds


def my_grid(rng) -> LogOddsGrid:
    logodds = rng.uniform(-CLAMP_LOGODDS, CLAMP_LOGODDS, LATTICE.shape).astype(np.float32)
    return LogOddsGrid(LATTICE, logodds)


def test_fused_logodds_covers_the_union_adds_and_clamps():
    rng = np.random.default_rng(2)
    grid = my_grid(rng)
    occupancy = np.full((30, 40), 100, np.int8)  # saturated: grid + layer leaves the clamp range
    occupancy[:, :20] = 0
    m = MemberMap(1, occupancy, GridGeometry(RES, 0.0, 0.0, 30, 40), map_digest(occupancy))
    # half on my grid, half beyond its top right corner
    T = (LATTICE.origin_x + 45 * RES, LATTICE.origin_y + 40 * RES, 0.0)
    layer, _ = fused_layer(LATTICE, [(m, T)], ("k",))
    out, g = fused_logodds(grid, layer)
    assert out.dtype == np.float32 and out.shape == g.shape and on_lattice(g, LATTICE)
    assert (g.origin_x, g.origin_y) == (LATTICE.origin_x, LATTICE.origin_y)
    assert (g.rows, g.cols) == (40 + 30, 45 + 40)  # the union of both extents
    want = np.zeros(g.shape, np.float32)
    want[: LATTICE.rows, : LATTICE.cols] = grid.logodds
    want[40:70, 45:85] += layer.logodds
    assert np.allclose(out, np.clip(want, -CLAMP_LOGODDS, CLAMP_LOGODDS), atol=1e-6)
    assert np.abs(out).max() <= CLAMP_LOGODDS and np.abs(want).max() > CLAMP_LOGODDS + 1.0


def test_fused_logodds_without_a_layer_is_my_grid_and_off_lattice_layers_are_refused():
    grid = my_grid(np.random.default_rng(3))
    out, g = fused_logodds(grid, None)
    assert out is grid.logodds and g == grid.geometry
    m = random_member(np.random.default_rng(1))
    off, _ = fused_layer(GridGeometry(RES, LATTICE.origin_x + 0.5 * RES, 0.0, 10, 10), [(m, (0, 0, 0))], ())
    with pytest.raises(ValueError, match="lattice"):
        fused_logodds(grid, off)


# ----------------------------------------------------------------------------- map_digest


def test_map_digest_follows_the_content_and_the_shape():
    rng = np.random.default_rng(8)
    occupancy = rng.choice(np.array([-1, 0, 100], np.int8), size=(12, 10))
    d = map_digest(occupancy)
    assert len(d) == 16 and int(d, 16) >= 0
    assert map_digest(occupancy.copy()) == d
    assert map_digest(np.asfortranarray(occupancy)) == d  # the layout in memory does not count
    changed = occupancy.copy()
    changed[5, 7] = 50 if changed[5, 7] != 50 else 0
    assert map_digest(changed) != d
    assert map_digest(occupancy.reshape(10, 12)) != d  # the same bytes in another shape
    assert len({map_digest(rng.choice(np.array([-1, 0, 100], np.int8), (12, 10))) for _ in range(20)}) == 20


# ----------------------------------------------------------------------------- bounds


def test_a_peer_map_off_the_fleets_cells_outside_the_site_or_too_large_is_named():
    bounds = MapBounds()
    check_peer_map(GridGeometry(RES, -20.0, -30.0, 800, 900), RES, bounds)
    for geometry, field in (
        (GridGeometry(10.0, 0.0, 0.0, 8192, 8192), "resolution"),
        (GridGeometry(RES, 0.0, 0.0, 4097, 4096), "occupancy"),
        (GridGeometry(RES, 1e7, 0.0, 10, 10), "origin"),
        (GridGeometry(RES, bounds.site_extent_m - 0.1, 0.0, 10, 10), "origin"),  # its far edge is out
    ):
        with pytest.raises(ProtocolError) as err:
            check_peer_map(geometry, RES, bounds)
        assert err.value.field == field


def test_a_member_map_too_large_for_the_budgets_is_left_out_and_named():
    rng = np.random.default_rng(5)
    small, other = random_member(rng), random_member(rng)
    coarse = random_member(rng, 40, 40, resolution=1.0)  # a window of 20x20 my cells per cell
    bounds = MapBounds(max_map_cells=2000, max_fused_cells=3000)
    far = (60.0, 0.0, 0.0)  # beside the first: together wider than the layer may be
    layer, refused = fused_layer(
        LATTICE, [(small, (0, 0, 0)), (coarse, (0, 0, 0)), (other, far)], (), bounds=bounds
    )
    assert len(layer.parts) == 1
    assert [i for i, _ in refused] == [1, 2]
    assert "window" in refused[0][1] and "layer would have" in refused[1][1]


def test_a_member_map_that_runs_out_of_memory_is_left_out(monkeypatch):
    def no_memory(occupancy):
        raise MemoryError("Unable to allocate 19.5 TiB")

    monkeypatch.setattr(member_maps, "logodds_from_int8", no_memory)
    m = random_member(np.random.default_rng(6))
    assert fused_layer(LATTICE, [(m, (0, 0, 0))], ()) == (
        None,
        ((0, "MemoryError: Unable to allocate 19.5 TiB"),),
    )


def test_a_member_map_beyond_the_site_is_clipped_to_it():
    rng = np.random.default_rng(8)
    m = random_member(rng)
    bounds = MapBounds(site_extent_m=3.0)
    whole = member_layer(LATTICE, m, (2.0, 0.0, 0.0), ())
    layer = member_layer(LATTICE, m, (2.0, 0.0, 0.0), (), bounds)
    g = layer.geometry
    assert whole.geometry.origin_x + whole.geometry.cols * RES > 3.0 + RES  # it reaches beyond the site
    assert g.origin_x == whole.geometry.origin_x and 3.0 <= g.origin_x + g.cols * RES <= 3.0 + RES
    assert member_layer(LATTICE, m, (50.0, 0.0, 0.0), (), bounds) is None
