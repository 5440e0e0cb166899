"""LogReplay: a CARMEN log played as robots, tick by tick (pure: no processes)."""

import math

import numpy as np
import pytest

from protocol.se2 import between, compose
from tests.harness.simlog import T0, record_log
from worldsim.params import WorldParams
from worldsim.replay import LogReplay, load_replay_log, reference_at, scan_line_of_sight


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    path = tmp_path_factory.mktemp("log") / "sim.log"
    return path, record_log(path, 120)


def _play(replay):
    outs = []
    for _ in range(replay.ticks):
        outs.append(replay.step({"r1": (1.0, 0.0)}))
    return outs


def test_one_robot_plays_every_scan_with_the_log_timing_and_truth(recorded):
    path, truth = recorded
    log, note = load_replay_log(str(path), poses_are_reference=True, rng=np.random.default_rng(3))
    assert "SYNTHESIZED" in note and log.odometry_synthetic
    replay = LogReplay(log, ["r1"], WorldParams(), np.random.default_rng(0))
    outs = _play(replay)
    assert replay.ticks == 120 and outs[-1].last and not any(o.last for o in outs[:-1])
    with pytest.raises(ValueError, match="end"):
        replay.step({})
    stamps = np.array([o.stamp for o in outs])
    np.testing.assert_allclose(np.diff(stamps), 0.1, atol=1e-5)  # the log's own rate
    source = np.array([o.truth.source_stamps[0] for o in outs])
    np.testing.assert_allclose(source, T0 + 0.1 * np.arange(1, 121), atol=1e-5)  # log timestamps
    np.testing.assert_allclose(np.array([o.truth.poses[0] for o in outs]), truth, atol=1e-5)
    np.testing.assert_allclose(outs[0].truth.odom_origins[0], truth[0], atol=1e-5)
    # Odometry starts at the origin and, through the origin, follows the truth with drift only.
    odom = np.array([o.scans["r1"].odom for o in outs])
    np.testing.assert_allclose(odom[0], 0.0, atol=1e-9)
    drift = np.hypot(*(compose(truth[0], odom)[:, :2] - truth[:, :2]).T)
    assert 0.0 < drift.max() < 1.0
    scan = outs[5].scans["r1"]
    assert scan.range_max == pytest.approx(10.0) and len(scan.ranges) == 181
    assert scan.angle_min == pytest.approx(-math.pi / 2) and scan.angle_increment == pytest.approx(
        math.pi / 180
    )


def test_two_robots_play_segments_in_their_own_frames(recorded):
    path, truth = recorded
    log, _ = load_replay_log(str(path), poses_are_reference=True, rng=np.random.default_rng(3))
    replay = LogReplay(log, ["r1", "r2"], WorldParams(), np.random.default_rng(0))
    outs = _play(replay)
    assert replay.ticks == 60 and replay.scans_not_played == 0
    first = outs[0]
    np.testing.assert_allclose([first.scans["r1"].odom, first.scans["r2"].odom], 0.0, atol=1e-12)
    np.testing.assert_allclose(first.truth.poses, truth[[0, 60]], atol=1e-5)
    np.testing.assert_allclose(first.truth.source_stamps, T0 + 0.1 * np.array([1, 61]), atol=1e-5)
    # The true relative transform between the two odometry frames is what merges are scored on.
    T_r1_r2 = between(first.truth.odom_origins[0], first.truth.odom_origins[1])
    np.testing.assert_allclose(T_r1_r2, between(truth[0], truth[60]), atol=1e-5)
    row = first.links["r1"].links[0]
    assert row.peer == "r2" and row.walls == 0
    assert row.distance_m == pytest.approx(float(np.hypot(*(truth[60, :2] - truth[0, :2]))), abs=1e-4)


def test_sight_needs_the_observers_beam_to_reach_the_peer():
    geometry = (np.full(3, -math.pi / 2), np.full(3, math.pi / 180), np.full(3, 181))
    poses = np.array([[0.0, 0.0, 0.0], [4.0, 0.0, math.pi], [0.0, 3.0, math.pi / 2]])
    open_ranges = np.full((3, 181), 10.0)
    seen = scan_line_of_sight(poses, open_ranges, *geometry, 0.25)
    assert seen[0, 1] and seen[0, 2] and seen[1, 0] and not seen[0, 0]
    assert not seen[2, 0]  # robot 0 is behind robot 2 (outside its 180 deg)
    blocked = open_ranges.copy()
    blocked[0, 90] = 2.0  # a wall 2 m ahead of robot 0
    assert not scan_line_of_sight(poses, blocked, *geometry, 0.25)[0, 1]


def test_sight_takes_each_robots_own_scan_geometry():
    # robot 0 scans only its left half (beams 0..90 from 0 rad): robot 1 straight ahead is at
    # its beam 0, robot 2 on its right is out of its view; robot 1's scan is 91 beams wide
    poses = np.array([[0.0, 0.0, 0.0], [4.0, 0.0, math.pi], [0.0, -3.0, math.pi / 2]])
    ranges = np.full((3, 181), np.nan)
    ranges[0, :91], ranges[1, :91], ranges[2] = 10.0, 10.0, 10.0
    angle_min = np.array([0.0, -math.pi / 4, -math.pi / 2])
    seen = scan_line_of_sight(
        poses, ranges, angle_min, np.full(3, math.pi / 180), np.array([91, 91, 181]), 0.25
    )
    assert seen[0, 1] and not seen[0, 2] and seen[1, 0] and seen[2, 0]


def test_reference_is_interpolated_between_sparse_poses(recorded):
    path, truth = recorded
    log, _ = load_replay_log(str(path), poses_are_reference=True, rng=np.random.default_rng(3))
    t = log.reference.t_s
    mid = reference_at(log, (t[:-1] + t[1:]) / 2)
    np.testing.assert_allclose(mid[:, :2], (truth[:-1, :2] + truth[1:, :2]) / 2, atol=1e-5)


def test_a_log_without_reference_uses_its_odometry_and_says_so(recorded):
    path, truth = recorded
    log, note = load_replay_log(str(path))
    assert "NO reference" in note
    np.testing.assert_allclose(log.reference.poses, truth, atol=1e-5)
