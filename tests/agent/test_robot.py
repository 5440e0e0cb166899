"""The robot step keeps other robots out of its map and keeps its trajectory by tick."""

import math

import numpy as np

from agent.core.robot import (
    RobotParams,
    beams_off_peers,
    robot_finished,
    robot_init,
    robot_map,
    robot_step,
    robot_trajectory,
)
from protocol.messages import LaserScan


def test_beams_ending_at_a_sighted_peer_are_masked():
    angles = np.radians([-10.0, 0.0, 10.0, 90.0])
    ranges = np.array([2.0, 1.75, 2.0, 2.0])
    keep = beams_off_peers(ranges, angles, [(2.0, 0.0)], 0.45)
    assert keep.tolist() == [False, False, False, True]
    assert beams_off_peers(ranges, angles, [], 0.45).all()


def test_a_sighted_peer_leaves_no_wall_in_the_map():
    # A wall 4 m ahead, and a peer 2 m ahead blocking the central beams.
    angles = -math.pi / 2 + math.pi / 180 * np.arange(181)
    wall = 4.0 / np.maximum(np.cos(angles), 1e-6)
    ranges = np.minimum(wall, 10.0).astype(np.float32)
    blocked = np.abs(angles) < math.atan2(0.25, 1.75)
    ranges[blocked] = 1.75
    scan = LaserScan(
        robot="r1",
        seq=1,
        stamp=0.1,
        angle_min=float(angles[0]),
        angle_increment=math.pi / 180,
        range_max=10.0,
        ranges=ranges,
        odom=(0.0, 0.0, 0.0),
    )
    params = RobotParams()
    with_peer, _, _ = robot_step(robot_init(), scan, params, sightings=[(2.0, 0.0)])
    blind, _, _ = robot_step(robot_init(), scan, params)
    for state, expect_occupied in ((with_peer, False), (blind, True)):
        occ, g = robot_map(state)
        r, c = g.cell_of(np.array([[1.8, 0.0]]))
        patch = occ[r[0] - 2 : r[0] + 3, c[0] - 2 : c[0] + 3]
        assert (patch >= 50).any() == expect_occupied


def test_the_trajectory_has_one_row_per_processed_scan_by_tick():
    angles = -math.pi / 2 + math.pi / 180 * np.arange(181)
    params = RobotParams(drive=False)
    state = robot_init()
    assert [len(a) for a in robot_trajectory(state)] == [0, 0, 0]
    for seq in (3, 4, 9):  # ticks 5-8 were dropped before SLAM saw them
        x = 0.05 * seq
        wall = (4.0 - x) / np.maximum(np.cos(angles), 1e-6)
        scan = LaserScan(
            robot="r1",
            seq=seq,
            stamp=0.1 * seq,
            angle_min=float(angles[0]),
            angle_increment=math.pi / 180,
            range_max=10.0,
            ranges=np.minimum(wall, 10.0).astype(np.float32),
            odom=(x, 0.0, 0.0),
        )
        state, _, _ = robot_step(state, scan, params)
    seqs, stamps, poses = robot_trajectory(state)
    assert seqs.tolist() == [3, 4, 9] and seqs.dtype == np.int64
    np.testing.assert_allclose(stamps, [0.3, 0.4, 0.9])
    np.testing.assert_allclose(poses[-1], state.slam.pose, atol=1e-9)
    assert poses[-1, 0] > poses[0, 0] + 0.2
    assert robot_finished(state, params) is state  # no loop waits: nothing to solve
    assert robot_finished(robot_init(), params) == robot_init()
