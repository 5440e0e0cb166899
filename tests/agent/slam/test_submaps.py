"""Submaps: cropping, the correction, and the two-active life cycle (every node in one or
two submaps, the even ones hold each node once)."""

from __future__ import annotations

import numpy as np
import pytest

from agent.core.slam.mapping import LogOddsGrid, MappingParams, scan_footprint
from agent.core.slam.submaps import SubmapParams, active, cropped, new_submap, submap_correction, with_node
from protocol.grid import GridGeometry
from protocol.se2 import compose


def grid_with(cells, value=2.0, geometry=GridGeometry(0.1, -1.0, 2.0, 40, 50)) -> LogOddsGrid:
    logodds = np.zeros(geometry.shape, np.float32)
    for r, c in cells:
        logodds[r, c] = value
    return LogOddsGrid(geometry, logodds)


def test_cropping_keeps_every_known_cell_in_its_metric_place():
    g = GridGeometry(0.05, 1.0, -2.0, 60, 70)
    part = grid_with([(12, 20), (40, 55), (30, 33)], 1.5, g)
    small = cropped(part)
    assert small.geometry.shape == (40 - 12 + 1, 55 - 20 + 1)
    for r, c in [(12, 20), (40, 55), (30, 33)]:
        rr, cc = small.geometry.cell_of(g.center_of(r, c))
        assert small.logodds[rr, cc] == pytest.approx(1.5)
    assert cropped(grid_with([], 0.0, g)).geometry.shape == (1, 1)


def test_the_correction_maps_the_submap_grid_into_the_map():
    anchor = np.array([2.0, 1.0, 0.4])  # T_local_submap
    T_map_submap = np.array([-1.0, 3.0, 1.1])
    T_map_local = submap_correction(T_map_submap, anchor)
    np.testing.assert_allclose(compose(T_map_local, anchor), T_map_submap, atol=1e-12)


def test_every_node_is_in_one_or_two_submaps_and_the_even_ones_hold_it_once():
    params = SubmapParams(nodes_per_submap=6, initial_half_size_m=1.0)
    angles = np.linspace(-1.5, 1.5, 31)
    submaps = (new_submap([0.0, 0.0, 0.0], 0, params),)
    for node in range(23):
        pose = np.array([0.1 * node, 0.0, 0.02 * node])
        fp = scan_footprint(submaps[-1].grid.geometry, pose, np.full(31, 2.0), angles, 5.0, MappingParams())
        before = active(submaps, params)
        submaps, changed = with_node(submaps, fp, node, pose, params)
        assert len(active(submaps, params)) <= 2
        assert changed.row1 > changed.row0 and before[0] in range(len(submaps))
    holders = [
        [i for i, s in enumerate(submaps) if s.first_node <= n < s.first_node + s.nodes] for n in range(23)
    ]
    assert all(1 <= len(h) <= 2 for h in holders)
    assert all(sum(1 for i in h if i % 2 == 0) == 1 for h in holders)
    finished = [s for s in submaps if s.nodes == params.nodes_per_submap]
    assert len(finished) >= 5
    assert all(s.first_node == 3 * i for i, s in enumerate(submaps))
    # A finished submap is cropped to its known cells.
    for s in finished:
        known = s.grid.logodds != 0
        assert known[0].any() and known[-1].any() and known[:, 0].any() and known[:, -1].any()


def test_bad_input_is_named():
    with pytest.raises(ValueError, match="nodes_per_submap"):
        SubmapParams(nodes_per_submap=1)
