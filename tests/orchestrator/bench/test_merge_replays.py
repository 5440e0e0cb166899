"""Merge figures on replayed logs: reading back the run folder's maps, the error measure,
and a two-robot replay giving both maps and the true relative transform."""

import math

import numpy as np
import pytest

from orchestrator.bench.datasets import LogSpec
from orchestrator.bench.merge_replays import error_at, read_ros_map, replay_pair
from orchestrator.outputs import write_ros_map
from orchestrator.params import FleetParams
from protocol.grid import GridGeometry
from protocol.se2 import between
from tests.harness.simlog import record_log


def test_a_written_map_reads_back_with_its_classes_and_geometry(tmp_path):
    occ = np.full((30, 40), -1, np.int8)
    occ[5:10, 5:30] = 0
    occ[12, 3:20] = 100
    occ[20:25, 30:35] = 80  # above the occupied threshold
    g = GridGeometry(0.05, -1.25, 2.5, 30, 40)
    write_ros_map(tmp_path / "r1", occ, g)
    back, gb = read_ros_map(tmp_path / "r1.yaml")
    assert back.shape == occ.shape and gb.resolution == pytest.approx(0.05)
    assert (gb.origin_x, gb.origin_y) == pytest.approx((-1.25, 2.5))
    np.testing.assert_array_equal(back == 0, occ == 0)
    np.testing.assert_array_equal(back == 100, occ >= 65)
    np.testing.assert_array_equal(back == -1, occ == -1)


def test_error_is_measured_at_the_pivot():
    T_true = np.array([1.0, 2.0, 0.3])
    assert error_at(T_true, T_true, (5.0, 5.0)) == (0.0, 0.0)
    e_m, e_rad = error_at(T_true + [0.1, 0.0, 0.0], T_true, (5.0, 5.0))
    assert e_m == pytest.approx(0.1) and e_rad == pytest.approx(0.0)
    turned = T_true + [0.0, 0.0, math.radians(2.0)]
    e_m, e_rad = error_at(turned, T_true, (0.0, 0.0))  # at b's origin only the heading differs
    assert e_m == pytest.approx(0.0, abs=1e-12) and math.degrees(e_rad) == pytest.approx(2.0)
    assert error_at(turned, T_true, (10.0, 0.0))[0] == pytest.approx(2 * 10.0 * math.sin(math.radians(1.0)))


@pytest.mark.integration
def test_a_log_replayed_as_two_robots_gives_two_maps_and_the_true_transform(tmp_path):
    truth = record_log(tmp_path / "sim.log", 160)
    pair = replay_pair(FleetParams(), LogSpec("sim", "sim.log", None, True, 0.05), tmp_path, tmp_path / "run")
    # Each map frame is placed by the best fit of its robot's trajectory to the reference,
    # so the truth is the true start-to-start transform up to the SLAM's own error.
    T_start = between(truth[0], truth[80])
    np.testing.assert_allclose(pair["T_true"][:2], T_start[:2], atol=0.03)
    assert abs(pair["T_true"][2] - T_start[2]) < math.radians(1.0)
    for occupancy, geometry in pair["maps"]:
        assert (occupancy == 100).sum() > 100 and (occupancy == 0).sum() > 1000
        assert geometry.resolution == pytest.approx(0.05)
