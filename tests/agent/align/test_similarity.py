"""Picture distance (eq. 2), acceptance index (eq. 4) and the other merge evidence."""

import math

import numpy as np
import pytest

from agent.core.align.distance_maps import LevelSpec, map_levels
from agent.core.align.similarity import acceptance_index, least_constraint_m, merge_evidence, picture_distance
from protocol.grid import GridGeometry
from protocol.se2 import inverse

RES = 0.05


def _level(occ, origin=(0.0, 0.0), cap=10, unknown_cap=None):
    spec = LevelSpec(
        cell_m=RES,
        cap_cells=cap,
        max_occupied_points=100000,
        max_free_points=100000,
        unknown_cap_cells=cap if unknown_cap is None else unknown_cap,
    )
    geom = GridGeometry(RES, origin[0], origin[1], *occ.shape)
    return map_levels(np.asarray(occ, np.int8), geom, (spec,))[0]


def _evidence(a, b, T, tolerance=2, depth=None):
    depth = tolerance if depth is None else depth
    return merge_evidence(a, b, np.asarray(T, float), tolerance, depth, 0.25, math.radians(3))


def test_picture_distance_of_one_cell_shift_computed_by_hand():
    # a: one wall cell at (2, 2) in a free 5x5 room; b: the same with the wall at (2, 3).
    a, b = np.zeros((5, 5)), np.zeros((5, 5))
    a[2, 2] = 100
    b[2, 3] = 100
    # d(b, a, occ) = 1 (b's wall is one cell from a's), d(a, b, occ) = 1,
    # d(b, a, free) = 1/24 (b's free cell on a's wall is one cell from a's free space), same back.
    expected_cells = 1 + 1 + 1 / 24 + 1 / 24
    psi = picture_distance(_level(a), _level(b), np.zeros((1, 3)))
    assert psi[0] == pytest.approx(expected_cells * RES, rel=1e-6)


def test_picture_distance_is_zero_for_the_aligning_transform_only():
    a = np.full((12, 12), -1)
    a[2:10, 2:10] = 0
    a[2, 2:10] = a[2:10, 2] = 100  # an L-shaped corner
    b_origin = (1.0, -2.0)  # the same map, another frame
    level_a, level_b = _level(a), _level(a, origin=b_origin)
    T_true = np.array([[-b_origin[0], -b_origin[1], 0.0]])
    assert picture_distance(level_a, level_b, T_true)[0] == pytest.approx(0.0, abs=1e-12)
    moved = T_true + np.array([[RES, 0.0, 0.0], [0.0, -2 * RES, 0.0], [0.0, 0.0, 0.1]])
    assert np.all(picture_distance(level_a, level_b, moved) > 0.0)


def test_picture_distance_is_symmetric_in_the_two_maps():
    rng = np.random.default_rng(3)
    a = np.where(rng.random((20, 24)) < 0.2, 100, 0)
    b = np.where(rng.random((18, 20)) < 0.2, 100, 0)
    b[rng.random(b.shape) < 0.3] = -1
    level_a, level_b = _level(a), _level(b, origin=(0.3, 0.1))
    T = np.array([[0.2, -0.15, math.pi / 2], [0.05, 0.1, 0.0]])
    np.testing.assert_allclose(
        picture_distance(level_a, level_b, T), picture_distance(level_b, level_a, inverse(T)), rtol=1e-9
    )


def test_acceptance_index_example_by_hand():
    # a row of four cells: a = [wall, free, free, unknown], b = [wall, wall, free, free].
    a = np.array([[100, 0, 0, -1]])
    b = np.array([[100, 100, 0, 0]])
    e = _evidence(_level(a), _level(b), (0, 0, 0), tolerance=0)
    # b into a: wall-wall agrees, wall-free disagrees, free-free agrees, free-unknown not counted;
    # a into b: wall-wall agrees, free-wall disagrees, free-free agrees.
    assert (e.agreement_cells, e.disagreement_cells) == (4, 2)
    assert e.acceptance_index == pytest.approx(4 / 6)
    assert e.overlap_m2 == pytest.approx(3 * RES * RES)  # 3 cells known in both
    assert e.shared_wall_m == pytest.approx(0.5 * (2 + 1) * RES)
    # b's second wall cell lies on a's free space: 1 of b's 2 walls, 0 of a's 1 (the larger counts)
    assert e.wall_contradiction_rate == pytest.approx(1 / 2)
    # one cell of tolerance forgives that wall cell: it is next to a's wall
    assert _evidence(_level(a), _level(b), (0, 0, 0), tolerance=1).wall_contradiction_rate == 0.0


def test_acceptance_index_function():
    assert acceptance_index(0, 0) == 0.0 and acceptance_index(0, 7) == 0.0
    assert acceptance_index(98, 2) == pytest.approx(0.98)
    with pytest.raises(ValueError, match="counts"):
        acceptance_index(-1, 2)


def test_disjoint_maps_share_nothing():
    a = np.zeros((10, 10))
    a[0, :] = 100
    level = _level(a)
    e = _evidence(level, level, (5.0, 5.0, 0.0))
    assert e.overlap_m2 == 0.0 and e.shared_wall_m == 0.0 and e.acceptance_index == 0.0
    assert e.wall_contradiction_rate == 1.0 and e.least_constraint_m == 0.0


def test_wall_in_free_space_is_a_contradiction_beyond_the_tolerance():
    room = np.zeros((40, 40))
    room[0, :] = room[:, 0] = 100
    level = _level(room)
    assert _evidence(level, level, (0, 0, 0)).wall_contradiction_rate == 0.0
    # moved 0.25 m (5 cells) diagonally, every wall of either map not on the other's wall
    # lies in its free space, farther than 2 cells from its walls
    moved = _evidence(level, level, (0.25, 0.25, 0.0))
    assert moved.wall_contradiction_rate > 0.8


def test_a_wall_contradicts_only_deeper_in_free_space_than_the_depth_and_matches_by_the_tolerance():
    """The depth of a contradiction and the tolerance of a match are two numbers: walls 3
    cells apart (0.15 m) contradict at a depth of 2 cells, not at 4, and match at neither
    tolerance 2 nor 1 (the constraint does not change with the depth)."""
    room = np.zeros((40, 40))
    room[0, :] = room[:, 0] = 100
    level = _level(room)
    T = (0.15, 0.15, 0.0)
    shallow, deep = _evidence(level, level, T, depth=2), _evidence(level, level, T, depth=4)
    assert shallow.wall_contradiction_rate > 0.8 and deep.wall_contradiction_rate == 0.0
    assert shallow.least_constraint_m == deep.least_constraint_m
    assert shallow.acceptance_index == deep.acceptance_index


def test_straight_wall_is_weakly_constrained_a_corner_is_not():
    straight = np.zeros((30, 160))
    straight[15, :] = 100  # an 8 m wall in free space
    crossed = straight.copy()
    crossed[0:30, 80] = 100  # plus a 1.5 m wall across it
    # sliding along the straight wall loses only its ends (3 cells beyond the tolerance, per map)
    for occ, low, high in ((straight, 0.1, 0.2), (crossed, 1.0, 2.0)):
        level = _level(occ)
        value = least_constraint_m(level, level, np.zeros(3), 2, 0.25, math.radians(3))
        assert low <= value <= high


def test_evidence_rejects_bad_input():
    level = _level(np.zeros((4, 4)))
    with pytest.raises(ValueError, match="T_a_b"):
        _evidence(level, level, (0.0, math.nan, 0.0))
    coarse = map_levels(
        np.zeros((4, 4), np.int8),
        GridGeometry(0.1, 0, 0, 4, 4),
        (
            LevelSpec(
                cell_m=0.1, cap_cells=10, max_occupied_points=10, max_free_points=10, unknown_cap_cells=10
            ),
        ),
    )[0]
    with pytest.raises(ValueError, match="cell sizes differ"):
        _evidence(level, coarse, (0, 0, 0))
    with pytest.raises(ValueError, match="tolerance"):
        merge_evidence(level, level, np.zeros(3), 10, 2, 0.25, 0.05)
    with pytest.raises(ValueError, match="contradiction_depth_cells"):
        merge_evidence(level, level, np.zeros(3), 2, 10, 0.25, 0.05)
