"""Frontier cells, clusters and goals on small hand-made grids (exact cells)."""

import numpy as np
import pytest

from agent.core.explore.frontiers import FrontierParams, find_frontiers, frontier_mask, frontier_work


def masks(picture: str):
    """(free, unknown, occupied) bool grids from rows of '.', '?', '#' (row 0 first)."""
    rows = [line.strip() for line in picture.strip().splitlines()]
    grid = np.array([list(r) for r in rows])
    return grid == ".", grid == "?", grid == "#"


def cells(mask) -> set:
    return {(int(r), int(c)) for r, c in zip(*np.nonzero(mask), strict=True)}


def test_frontier_cells_are_free_cells_with_an_unknown_4_neighbour():
    free, unknown, _ = masks("""
        #######
        #???..#
        #?....#
        #.....#
        #######
    """)
    # (1,4) is right of '?' (1,3); (2,2) and (2,3) lie under '?'; (3,1) under '?' (2,1).
    assert cells(frontier_mask(free, unknown)) == {(1, 4), (2, 2), (2, 3), (3, 1)}


def test_a_diagonal_unknown_neighbour_does_not_make_a_frontier():
    free, unknown, _ = masks("""
        ###
        #.#
        ##?
    """)
    assert not frontier_mask(free, unknown).any()


def test_cells_beyond_the_grid_count_as_unknown():
    free, unknown, _ = masks("""
        ...
        .#.
        ...
    """)
    assert cells(frontier_mask(free, unknown)) == cells(free)


def test_clusters_are_8_connected_and_small_ones_dropped():
    free, unknown, occupied = masks("""
        ?.#######
        #?.######
        ##.######
        #########
        #.?.?.?.#
    """)
    mask = frontier_mask(free, unknown)
    # (0,1) and (1,2) touch diagonally; (2,2) has no unknown 4-neighbour; the bottom ones are apart.
    assert cells(mask) == {(0, 1), (1, 2), (4, 1), (4, 3), (4, 5), (4, 7)}
    score = np.where(free, 1.0, np.inf)
    found = find_frontiers(
        free, unknown, ~occupied, score, FrontierParams(min_cluster_cells=2, goal_reach_cells=0)
    )
    assert found.count == 1
    assert cells(found.labels == 1) == {(0, 1), (1, 2)}
    assert found.sizes.tolist() == [2]
    found = find_frontiers(
        free, unknown, ~occupied, score, FrontierParams(min_cluster_cells=1, goal_reach_cells=0)
    )
    assert sorted(found.sizes.tolist()) == [1, 1, 1, 1, 2]


def test_goal_is_the_nearest_best_scored_cell_within_reach_and_not_across_walls():
    free, unknown, occupied = masks("""
        #???????#
        #.......#
        #.......#
        #########
        #.......#
        #########
    """)
    score = np.full(free.shape, np.inf)
    score[2, 6] = 3.0  # goal candidates one step below the frontier row
    score[2, 2] = 2.0
    score[4, 1] = 0.5  # cheapest, but across the wall from the frontier
    params = FrontierParams(min_cluster_cells=1, goal_reach_cells=3)  # row 4 is 3 steps away
    found = find_frontiers(free, unknown, ~occupied, score, params)
    assert found.count == 1 and found.sizes.tolist() == [7]
    assert (found.goal_rows[0], found.goal_cols[0], found.goal_scores[0]) == (2, 2, 2.0)
    # With no reach, only the frontier cells themselves (none scored) can be goals.
    found = find_frontiers(
        free, unknown, ~occupied, score, FrontierParams(min_cluster_cells=1, goal_reach_cells=0)
    )
    assert found.goal_rows[0] == -1 and found.goal_scores[0] == np.inf


def test_each_cluster_gets_its_own_goal_and_ties_go_to_the_lowest_index():
    free, unknown, occupied = masks("""
        #########
        ?...#...?
        ?...#...?
        #########
    """)
    score = np.where(free, 1.0, np.inf)
    score[1, 2] = 0.5  # cheaper, but a step back from the frontier: frontier cells go first
    score[1, 7] = np.inf  # the right cluster's upper cell cannot be a goal
    found = find_frontiers(
        free, unknown, ~occupied, score, FrontierParams(min_cluster_cells=1, goal_reach_cells=1)
    )
    assert found.count == 2 and found.sizes.tolist() == [2, 2]
    left, right = (found.labels[1, 1], found.labels[1, 7])
    assert {left, right} == {1, 2}
    assert (found.goal_rows[left - 1], found.goal_cols[left - 1]) == (1, 1)  # tie with (2, 1)
    assert (found.goal_rows[right - 1], found.goal_cols[right - 1]) == (2, 7)


def test_the_work_behind_a_frontier_is_the_unknown_space_the_walls_close_off():
    free, unknown, _ = masks("""
        ##########
        #...#????#
        #...#????#
        #...?????#
        #...##?###
        #....?#??#
        ##########
    """)
    labels = np.zeros(free.shape, np.int32)
    labels[3, 3] = 1  # before the door into a room of 3 x 4 cells
    labels[5, 4] = 2  # before a pocket of one cell (the room beyond its corner is no way on)
    # the door, the room and the cell below it; the pocket; (5, 7) and (5, 8) reach no frontier
    assert frontier_work(labels, unknown, 1.0, 20.0).tolist() == [14.0, 1.0]
    assert frontier_work(labels, unknown, 0.5, 1.0).tolist() == [0.5, 0.25]  # 2 steps of 0.5 m
    assert frontier_work(np.zeros((2, 2), np.int32), unknown[:2, :2], 1.0, 5.0).tolist() == []


def test_beyond_the_grid_is_unknown_work_and_a_cell_counts_to_the_nearer_cluster():
    free, unknown, _ = masks("""
        ?....
        ?....
        ?....
    """)
    labels = np.zeros(free.shape, np.int32)
    labels[:, 1] = 1  # before the unknown column on the left, and beyond the grid
    labels[:, 4] = 2  # the right edge: beyond the grid only
    work = frontier_work(labels, unknown, 1.0, 1.0)
    # one step: cluster 1 the unknown column (3) and the row above and below its own (1 + 1);
    # cluster 2 the column right of it (3) and above and below (1 + 1)
    assert work.tolist() == [5.0, 5.0]
    assert frontier_work(labels, unknown, 1.0, 3.0)[1] > work[1]


def test_bad_shapes_are_rejected():
    free, unknown, occupied = masks("...\n?..")
    with pytest.raises(ValueError, match="shape"):
        frontier_mask(free, unknown[:, :2])
    with pytest.raises(ValueError, match="one shape"):
        find_frontiers(free, unknown, ~occupied, np.zeros((1, 1)), FrontierParams())
    with pytest.raises(ValueError, match="differ in shape"):
        frontier_work(np.zeros((1, 1), np.int32), unknown, 1.0, 1.0)
    with pytest.raises(ValueError, match="min_cluster_cells"):
        FrontierParams(min_cluster_cells=0)
