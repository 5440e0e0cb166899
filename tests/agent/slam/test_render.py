"""Rendering parts into the map frame: identity and rotated parts, clamping, and the
repainted canvas, which sums again only where changed parts lie and equals the canvas
drawn from scratch."""

from __future__ import annotations

import math

import numpy as np
import pytest

from agent.core.slam.mapping import LogOddsGrid
from agent.core.slam.render import FIXED_POINT, Canvas, painted, repainted
from protocol.grid import GridGeometry
from protocol.se2 import compose
from tests.agent.slam.test_submaps import grid_with


def test_parts_on_the_lattice_are_summed_in_place_and_clamped():
    a = grid_with([(3, 4), (10, 10)], 3.0)
    b = grid_with([(3, 4), (20, 30)], 3.0, GridGeometry(0.1, 0.5, 2.0, 40, 50))
    out = painted([(a, np.zeros(3)), (b, np.array([0.2, -0.3, 0.0]))]).clamped(5.0)

    def value_at(xy):
        r, c = out.geometry.cell_of(np.array(xy))
        return out.logodds[r, c]

    centre = a.geometry.center_of(3, 4)
    assert value_at(centre) == pytest.approx(3.0)
    assert value_at(a.geometry.center_of(10, 10)) == pytest.approx(3.0)
    assert value_at(b.geometry.center_of(3, 4) + [0.2, -0.3]) == pytest.approx(3.0)
    assert value_at(b.geometry.center_of(20, 30) + [0.2, -0.3]) == pytest.approx(3.0)
    assert np.count_nonzero(out.logodds) == 4
    # Two parts on one cell add up, then clamp.
    twice = painted([(a, np.zeros(3)), (a, np.zeros(3))]).clamped(5.0)
    assert twice.logodds.max() == pytest.approx(5.0)


def test_a_rotated_part_lands_where_its_transform_puts_it():
    cells = [(5, 5), (5, 30), (25, 12), (33, 44)]
    g = GridGeometry(0.05, 0.0, 0.0, 40, 50)
    part = grid_with(cells, 2.0, g)
    T = np.array([1.3, -0.7, 0.6])
    out = painted([(part, T)]).clamped(5.0)
    for r, c in cells:
        centre = g.center_of(r, c)
        x = T[0] + math.cos(T[2]) * centre[0] - math.sin(T[2]) * centre[1]
        y = T[1] + math.sin(T[2]) * centre[0] + math.cos(T[2]) * centre[1]
        rr, cc = out.geometry.cell_of(np.array([x, y]))
        assert out.logodds[rr, cc] == pytest.approx(2.0)
    assert out.geometry.origin_x / 0.05 == pytest.approx(round(out.geometry.origin_x / 0.05))
    assert 3 <= np.count_nonzero(out.logodds) <= 2 * len(cells)  # nearest cell: a cell may split


def random_part(rng, res=0.05) -> LogOddsGrid:
    g = GridGeometry(
        res,
        int(rng.integers(-100, 100)) * res,
        int(rng.integers(-100, 100)) * res,
        int(rng.integers(40, 160)),
        int(rng.integers(40, 160)),
    )
    logodds = rng.normal(0.0, 1.5, g.shape).astype(np.float32)
    logodds[rng.random(g.shape) < 0.6] = 0.0
    return LogOddsGrid(g, logodds)


def random_pose(rng, rotated=True) -> np.ndarray:
    return np.array([rng.normal(0, 4), rng.normal(0, 4), rng.normal(0, 1) if rotated else 0.0])


def placed_centre(part) -> np.ndarray:
    """Where a part's transform puts the centre of its grid (m, map frame)."""
    grid, T = part
    g = grid.geometry
    return compose(T, [g.origin_x + g.cols * g.resolution / 2, g.origin_y + g.rows * g.resolution / 2, 0.0])[
        :2
    ]


@pytest.mark.parametrize("seed", range(6))
def test_a_repainted_canvas_equals_the_canvas_drawn_from_scratch(seed):
    rng = np.random.default_rng(seed)
    parts = [(random_part(rng), random_pose(rng, rotated=i % 3 != 0)) for i in range(6)]
    canvas = painted(parts)
    changed = list(parts)
    changed[1] = (changed[1][0], changed[1][1] + rng.normal(0, 0.3, 3))  # moved
    changed[4] = (random_part(rng), changed[4][1])  # took scans
    changed.append((random_part(rng), random_pose(rng)))  # new
    changed.append((random_part(rng), np.array([0.15, -0.05, 0.0])))  # new, on the lattice
    again = repainted(canvas, changed)
    scratch = painted(changed)
    assert again.geometry == scratch.geometry
    np.testing.assert_array_equal(again.total, scratch.total)
    assert again.parts == tuple(changed)
    np.testing.assert_array_equal(
        again.clamped(2.0).logodds, np.clip(scratch.total / FIXED_POINT, -2.0, 2.0).astype(np.float32)
    )


def test_a_changed_part_is_taken_out_and_put_back_and_the_rest_is_kept():
    rng = np.random.default_rng(3)
    parts = [(random_part(rng), np.array([x, 0.0, 0.3])) for x in (0.0, 20.0, 40.0, 60.0)]
    canvas = painted(parts)
    # Mark every cell: a repaint that drew everything again would lose the marks.
    tampered = Canvas(canvas.geometry, canvas.total + 7, canvas.parts)
    moved = [parts[0], parts[1], (parts[2][0], parts[2][1] + [0.1, 0.0, 0.0]), parts[3]]
    again, scratch = repainted(tampered, moved), painted(moved)
    assert again.geometry == scratch.geometry == canvas.geometry
    np.testing.assert_array_equal(again.total, scratch.total + 7)
    # When most parts changed, drawing from scratch is less work.
    every = [(grid, T + [0.0, 0.05, 0.0]) for grid, T in parts]
    np.testing.assert_array_equal(repainted(tampered, every).total, painted(every).total)


def test_the_canvas_grows_and_shrinks_with_its_parts():
    rng = np.random.default_rng(5)
    parts = [(random_part(rng), np.array([0.0, 0.0, 0.2])), (random_part(rng), np.array([6.0, 0.0, -0.1]))]
    canvas = painted(parts)
    for T in ([30.0, -12.0, 1.0], [1.0, 0.5, 0.2]):  # out beyond the edge, then back over the first
        moved = [parts[0], (parts[1][0], np.array(T))]
        again = repainted(canvas, moved)
        scratch = painted(moved)
        assert again.geometry == scratch.geometry
        np.testing.assert_array_equal(again.total, scratch.total)
        canvas = again


def test_bad_input_is_named():
    with pytest.raises(ValueError, match="at least one"):
        painted([])
    with pytest.raises(ValueError, match="resolution"):
        painted(
            [(grid_with([]), np.zeros(3)), (grid_with([], 1.0, GridGeometry(0.05, 0, 0, 3, 3)), np.zeros(3))]
        )
    canvas = painted([(grid_with([(1, 1)]), np.zeros(3)), (grid_with([(2, 2)]), np.zeros(3))])
    with pytest.raises(ValueError, match="extend"):
        repainted(canvas, [(grid_with([(1, 1)]), np.zeros(3))])
