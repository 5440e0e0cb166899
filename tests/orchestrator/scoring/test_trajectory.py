"""Scoring against ground truth: ATE, alignment, coverage, time to coverage; TUM and ROS files."""

import math

import numpy as np
import pytest
from PIL import Image

from orchestrator import outputs
from orchestrator.scoring import trajectory as scoring
from protocol import se2
from protocol.grid import GridGeometry


def test_align_recovers_a_planted_rigid_transform():
    rng = np.random.default_rng(3)
    est = rng.uniform(-5, 5, (50, 2))
    T = np.array([1.5, -2.0, 0.7])
    truth = se2.transform_points(T, est)
    assert np.allclose(scoring.align_se2(est, truth), T, atol=1e-9)


def test_trajectory_errors_known_start_and_aligned():
    truth = np.array([[1.0, 1.0, 0.0], [2.0, 1.0, 0.0], [3.0, 1.0, 0.1]])
    T_world_map = np.array([1.0, 1.0, 0.0])
    est_map = se2.compose(se2.inverse(T_world_map)[None, :], truth)
    e = scoring.trajectory_errors(T_world_map, est_map, truth)
    assert e["known_start"] == pytest.approx(0.0, abs=1e-12)
    shifted = est_map + np.array([0.0, 0.3, 0.0])
    e = scoring.trajectory_errors(T_world_map, shifted, truth)
    assert e["known_start"] == pytest.approx(0.3)
    assert e["aligned"] == pytest.approx(0.0, abs=1e-9)


def test_coverage_counts_cells_marked_free_through_the_frame():
    g = GridGeometry(0.5, 0.0, 0.0, 4, 4)  # map frame
    occ = np.full((4, 4), -1, np.int8)
    occ[:2, :] = 0  # lower half free
    occ[2, 0] = 100  # one occupied
    T_world_map = np.array([10.0, 0.0, 0.0])
    truth = g.center_of(*np.nonzero(np.ones((4, 4), bool))) + np.array([10.0, 0.0])
    assert scoring.covered_cells(truth, occ, g, T_world_map).mean() == pytest.approx(0.5)
    # a truth cell outside the map counts as not covered
    truth2 = np.vstack([truth, [[100.0, 100.0]]])
    assert scoring.covered_cells(truth2, occ, g, T_world_map).mean() == pytest.approx(8 / 17)


def test_time_to_fraction():
    assert scoring.time_to_fraction([1, 2, 3], [0.1, 0.92, 0.97], 0.9) == 2.0
    assert scoring.time_to_fraction([1, 2], [0.1, 0.2], 0.9) is None


def test_tum_lines(tmp_path):
    p = tmp_path / "r1.tum"
    outputs.write_tum(p, [0.0, 0.1], [(1.0, 2.0, 0.0), (1.5, 2.0, math.pi / 2)])
    rows = [list(map(float, line.split())) for line in p.read_text().splitlines()]
    assert len(rows) == 2 and all(len(r) == 8 for r in rows)
    t, x, y, z, qx, qy, qz, qw = rows[1]
    assert (t, x, y, z, qx, qy) == (0.1, 1.5, 2.0, 0.0, 0.0, 0.0)
    assert 2 * math.atan2(qz, qw) == pytest.approx(math.pi / 2, abs=1e-8)


def test_ros_map_files(tmp_path):
    g = GridGeometry(0.05, -1.0, -2.0, 3, 2)
    occ = np.array([[0, 100], [-1, -1], [0, 0]], np.int8)  # row 0 is the lowest y
    outputs.write_ros_map(tmp_path / "r1", occ, g)
    img = np.array(Image.open(tmp_path / "r1.pgm"))
    assert img.shape == (3, 2)
    assert img[2].tolist() == [254, 0]  # bottom image row = row 0
    assert img[1].tolist() == [205, 205]
    yaml = (tmp_path / "r1.yaml").read_text()
    assert "image: r1.pgm" in yaml and "origin: [-1.000000, -2.000000, 0.0]" in yaml
    assert (tmp_path / "r1.png").exists()


def test_coverage_curve_is_independent_of_arrival_order():
    from orchestrator.report import CoverageCurve

    rng = np.random.default_rng(1)
    masks = {(r, s): rng.random(100) < 0.2 * s for r in ("r1", "r2") for s in (1, 2, 3)}
    members = {1: (), 2: ("r1", "r2"), 3: ("r1", "r2")}
    # each robot's snapshots arrive in order (one publisher); robots interleave any way
    events = [(r, s) for s in (1, 2, 3) for r in ("r1", "r2")]
    r1_first = [(r, s) for r in ("r1", "r2") for s in (1, 2, 3)]
    r2_first = [(r, s) for r in ("r2", "r1") for s in (1, 2, 3)]
    curves = []
    for order in (events, r1_first, r2_first):
        c = CoverageCurve(["r1", "r2"], 2.0)
        for r, s in order:
            c.add(r, 2.0 * s, masks[(r, s)], members[s])
            c.score()
        c.score(final=True)
        curves.append((c.t_s, c.fraction, c.fleet_fraction))
    assert curves[0] == curves[1] == curves[2]
    t, f, fleet = curves[0]
    assert t == [2.0, 4.0, 6.0]
    assert f[0] == max(masks[("r1", 1)].mean(), masks[("r2", 1)].mean())  # alone: the best map
    assert f[1] == (masks[("r1", 2)] | masks[("r2", 2)]).mean()  # merged: both maps
    # every robot's map together, merged or not
    assert fleet == [(masks[("r1", s)] | masks[("r2", s)]).mean() for s in (1, 2, 3)]
    assert fleet[0] > f[0]


def test_a_map_turned_by_early_heading_drift_is_placed_where_its_content_lies():
    # the robot starts at T_world_start, but its SLAM turned the map 0.5 deg about the start
    # before it settled: the content lies at T_world_start * turn, not at the start pose
    T_world_start, turn = np.array([3.0, -2.0, 0.4]), np.array([0.0, 0.0, math.radians(0.5)])
    s = np.linspace(0.0, 1.0, 200)
    truth = np.stack([3.0 + 8.0 * s, -2.0 + 3.0 * np.sin(4.0 * s), 0.1 * s], axis=1)
    est = se2.compose(se2.inverse(se2.compose(T_world_start, turn))[None, :], truth)
    T = scoring.content_placement(est, truth, min_poses=10, min_spread_m=1.0)
    assert np.allclose(T, se2.compose(T_world_start, turn), atol=1e-9)
    assert not np.allclose(T, T_world_start, atol=1e-3)


@pytest.mark.parametrize("n, length_m", [(5, 8.0), (200, 0.5)])
def test_too_short_a_trajectory_fixes_no_placement(n, length_m):
    s = np.linspace(0.0, 1.0, n)
    truth = np.stack([length_m * s, np.zeros(n), np.zeros(n)], axis=1)
    assert scoring.content_placement(truth, truth, min_poses=10, min_spread_m=1.0) is None
