"""Our messages as ROS 2 messages (orchestrator/ros_messages.py) and what a recording writes
when (orchestrator/recording.py): pure, no process, no file."""

import math
import subprocess
import sys

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap_ros2._dynamic import generate_dynamic

from orchestrator import ros_messages as ros
from orchestrator.params import RecordParams
from orchestrator.recorder import Recorder
from orchestrator.recording import Recording, floor_plan_record
from protocol import codec, se2
from protocol.grid import GridGeometry, free_mask, occupied_mask
from protocol.messages import AgentStatus, LaserScan, MapSnapshot, Odometry, TruthFrame


def _decoded(message, msgtype):
    """``message`` through CDR and back, by mcap-ros2-support's decoder (another implementation)."""
    return generate_dynamic(msgtype, ros.msgdef(msgtype))[msgtype](ros.serialize(message, msgtype))


def _yaw(q) -> float:
    return math.atan2(2 * (q.w * q.z + q.x * q.y), 1 - 2 * (q.y * q.y + q.z * q.z))


def _planar(t) -> np.ndarray:
    return np.array([t.translation.x, t.translation.y, _yaw(t.rotation)])


@pytest.mark.parametrize("theta", [0.0, 0.3, -1.2, math.pi / 2, 3.0, -3.1])
def test_quaternion_of_yaw_is_a_unit_rotation_about_z(theta):
    q = ros.quaternion_of_yaw(theta)
    assert (q.x, q.y) == (0.0, 0.0)
    assert q.x**2 + q.y**2 + q.z**2 + q.w**2 == pytest.approx(1.0)
    assert _yaw(q) == pytest.approx(theta)


def test_stamps_are_seconds_and_nanoseconds():
    t = ros.stamp(1.25)
    assert (t.sec, t.nanosec) == (1, 250_000_000)
    t = ros.stamp(57.9)
    assert (t.sec, t.nanosec) == (57, 900_000_000)


def test_occupancy_grid_keeps_our_row_order_and_values():
    occupancy = np.array([[-1, 0, 100], [50, -1, 7]], np.int8)  # row 0 is the lowest y
    grid = ros.occupancy_grid(occupancy, 0.05, (-10.0, -2.5), 3.5, "r1/map")
    back = _decoded(grid, ros.OCCUPANCY_GRID)
    assert (back.info.width, back.info.height) == (3, 2)
    assert back.info.resolution == pytest.approx(0.05)
    assert (back.info.origin.position.x, back.info.origin.position.y) == (-10.0, -2.5)
    assert back.info.origin.orientation.w == 1.0
    assert list(back.data) == [-1, 0, 100, 50, -1, 7]  # row-major from the origin cell
    assert back.header.frame_id == "r1/map"
    assert (back.header.stamp.sec, back.header.stamp.nanosec) == (3, 500_000_000)


def test_laser_scan_beams_and_no_returns():
    ranges = np.array([1.0, 10.0, 2.5, 10.0], np.float32)
    scan = LaserScan("r2", 7, 0.7, -1.5, 0.5, 10.0, ranges, (0.0, 0.0, 0.0))
    back = _decoded(ros.laser_scan(scan, 0.7, 0.1), ros.LASER_SCAN)
    assert back.header.frame_id == "r2/base_link"
    assert (back.angle_min, back.angle_increment) == (-1.5, 0.5)
    assert back.angle_max == pytest.approx(-1.5 + 3 * 0.5)
    assert (back.range_min, back.range_max, back.scan_time) == (0.0, 10.0, pytest.approx(0.1))
    assert list(back.ranges) == [1.0, math.inf, 2.5, math.inf]  # no return: +inf (REP 117)


def test_odometry_pose_in_odom_twist_in_base():
    back = _decoded(ros.odometry(Odometry("r1", 3, 0.3, (1.0, 2.0, 0.5), (0.4, -0.2)), 0.3), ros.ODOMETRY)
    assert (back.header.frame_id, back.child_frame_id) == ("r1/odom", "r1/base_link")
    p = back.pose.pose
    assert (p.position.x, p.position.y, _yaw(p.orientation)) == (1.0, 2.0, pytest.approx(0.5))
    assert (back.twist.twist.linear.x, back.twist.twist.angular.z) == (
        pytest.approx(0.4),
        pytest.approx(-0.2),
    )


def _status(robot, seq, pose, odom_pose, frame="", members=(), T=(0.0, 0.0, 0.0), pid=1):
    return AgentStatus(
        robot, seq, seq / 10, "exploring", pose, odom_pose, 1, 1, seq, 0, 0, 0.0, 0.0, pid,
        cluster_frame=frame, cluster_members=members, T_frame_robot=T,
    )  # fmt: skip


def test_robot_transforms_chain_to_the_estimate_in_the_world():
    T_world_map = np.array([12.0, 9.0, 0.4])
    status = _status("r2", 5, (1.0, 0.5, 0.3), (0.8, 0.7, 0.1), "r1", ("r1", "r2"), (3.0, -1.0, 0.2))
    tfs = ros.robot_transforms(status, 0.5, T_world_map)
    edges = {(t.header.frame_id, t.child_frame_id): _planar(t.transform) for t in tfs}
    assert set(edges) == {
        ("world", "r2/map"),
        ("r2/map", "r2/odom"),
        ("r2/odom", "r2/base_link"),
        ("clusters/r1/map", "clusters/r1/r2/map"),
    }
    T_world_base = se2.compose(
        se2.compose(edges[("world", "r2/map")], edges[("r2/map", "r2/odom")]),
        edges[("r2/odom", "r2/base_link")],
    )
    np.testing.assert_allclose(T_world_base, se2.compose(T_world_map, np.array(status.pose)), atol=1e-12)
    np.testing.assert_allclose(edges[("clusters/r1/map", "clusters/r1/r2/map")], (3.0, -1.0, 0.2), atol=1e-12)
    alone = ros.robot_transforms(_status("r2", 5, (1.0, 0.5, 0.3), (0.8, 0.7, 0.1)), 0.5, None)
    assert [(t.header.frame_id, t.child_frame_id) for t in alone] == [
        ("r2/map", "r2/odom"),
        ("r2/odom", "r2/base_link"),
    ]


def _truth(seq, robots, source_stamps):
    n = len(robots)
    return TruthFrame(
        seq, seq / 10, robots, np.zeros((n, 3)), np.zeros((n, 3)), np.array(source_stamps, float)
    )


def _scan(robot, seq):
    return LaserScan(robot, seq, seq / 10, -1.0, 0.5, 10.0, np.ones(5, np.float32), (0.0, 0.0, 0.0))


def test_a_tick_waits_for_its_truth_and_a_replay_takes_the_log_stamps():
    rec = Recording(lambda robot, sim_s: np.zeros(3), 0.0, 2.0, replay=True)
    assert rec.take("scan", _scan("r2", 1)) == []  # the world sends a tick's truth after its scans
    out = rec.take("truth", _truth(1, ("r1", "r2"), [1000.5, 2000.25]))
    assert [(r.topic, r.t_s) for r in out] == [
        ("/r1/truth/pose", 1000.5),
        ("/r2/truth/pose", 2000.25),
        ("/r2/scan", 2000.25),
    ]
    (late,) = rec.take("scan", _scan("r1", 1))  # its truth is in: written at once
    assert (late.topic, late.t_s, late.message.header.stamp.sec) == ("/r1/scan", 1000.5, 1000)
    assert rec.take("truth", _truth(1, ("r1", "r2"), [1000.5, 2000.25])) == []  # sent again: taken once
    assert rec.take("scan", _scan("r1", 1)) == []
    sim = Recording(lambda robot, sim_s: None, 0.1, 2.0, replay=False)
    sim.take("truth", _truth(1, ("r1",), [1000.5]))
    assert [r.t_s for r in sim.take("scan", _scan("r1", 1))] == [0.1]


def _snapshot(robot, seq, occupancy, members):
    return MapSnapshot(robot, seq, seq / 10, 0.1, (0.0, 0.0), occupancy, members)


def test_a_cluster_map_is_fused_when_the_next_interval_of_snapshots_starts():
    rec = Recording(lambda robot, sim_s: np.zeros(3), 0.1, 2.0, replay=False)
    rec.take("truth", _truth(40, ("r1", "r2"), [4.0, 4.0]))
    left = np.full((10, 10), -1, np.int8)
    left[:, :5] = 0
    right = np.full((10, 10), -1, np.int8)
    right[:, 5:] = 100
    for robot in ("r1", "r2"):
        rec.take("status", _status(robot, 20, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), "r1", ("r1", "r2")))
    first = rec.take("map", _snapshot("r1", 20, left, ("r1", "r2")))
    first += rec.take("map", _snapshot("r2", 20, right, ("r1", "r2")))
    assert [r.topic for r in first] == ["/r1/map", "/r2/map"]
    after = rec.take("map", _snapshot("r1", 40, left, ("r1", "r2")))
    assert [r.topic for r in after] == ["/clusters/r1/map", "/r1/map"]
    grid = after[0].message
    assert (grid.header.frame_id, after[0].t_s, after[0].latched) == ("clusters/r1/map", 2.0, True)
    cells = np.asarray(grid.data).reshape(grid.info.height, grid.info.width)
    assert free_mask(cells[:, :5]).all() and occupied_mask(cells[:, 5:]).all()  # both members' cells
    assert [r.topic for r in rec.finish({})] == ["/clusters/r1/map"]  # r1's newer map
    assert rec.finish({}) == []


def test_a_full_queue_drops_and_counts_and_the_file_is_still_finished(tmp_path):
    path = tmp_path / "run.mcap"
    recorder = Recorder(open(path, "wb"), RecordParams(queue_messages=2), 0.1, replay=False)
    for kind in ("scan", "odom", "scan", "map"):  # no writer thread yet: the third and fourth find it full
        recorder.offer(kind, b"")
    summary = recorder.close({})
    assert summary["dropped"] == {"scan": 1, "map": 1} and summary["dropped_messages"] == 2
    with open(path, "rb") as f:
        assert make_reader(f).get_summary() is not None


def test_the_floor_plan_marks_walls_reachable_floor_and_the_rest_unknown():
    occupied = np.array([[True, True, True], [True, False, False]])
    reachable = np.array([[False, False, False], [False, True, False]])
    record = floor_plan_record(occupied, reachable, GridGeometry(0.1, -1.0, -2.0, 2, 3))
    assert (record.topic, record.t_s, record.latched) == ("/truth/map", 0.0, True)
    back = _decoded(record.message, ros.OCCUPANCY_GRID)
    assert back.header.frame_id == "world" and (back.info.width, back.info.height) == (3, 2)
    assert (back.info.origin.position.x, back.info.origin.position.y) == (-1.0, -2.0)
    assert list(back.data) == [100, 100, 100, 100, 0, -1]


def test_a_start_s_map_frame_is_placed_once():
    asked = []
    rec = Recording(lambda robot, sim_s: asked.append(robot) or np.zeros(3), 0.1, 2.0, replay=False)
    rec.take("truth", _truth(9, ("r1",), [0.9]))
    for seq in range(1, 5):
        (_, tf) = rec.take("status", _status("r1", seq, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0)))
        assert ("world", "r1/map") in {(t.header.frame_id, t.child_frame_id) for t in tf.message.transforms}
    rec.take(
        "status", _status("r1", 5, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), pid=2)
    )  # a restart: a new map frame
    assert asked == ["r1", "r1"]


def test_a_run_that_does_not_record_does_not_load_the_recorder():
    code = (
        "import sys, orchestrator.cli, orchestrator.run, agent.shell.node, worldsim.process\n"
        "loaded = ('mcap', 'orchestrator.recorder', 'orchestrator.ros_messages')\n"
        "print(sorted(m for m in loaded if m in sys.modules))"
    )
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip() == "[]"


def test_a_map_snapshot_naming_another_robot_than_its_key_is_not_recorded(tmp_path):
    path = tmp_path / "run.mcap"
    recorder = Recorder(open(path, "wb"), RecordParams(), 0.1, replay=False)
    recorder.start(observer=None)  # maps only: no map frame to place
    snap = codec.encode(_snapshot("r1", 20, np.zeros((4, 4), np.int8), ("r1",)))
    recorder.offer("map", ("r2", snap))  # on r2's key, naming r1
    recorder.offer("map", ("r1", snap))
    summary = recorder.close({})
    assert summary["bad_payloads"] == {"map": 1}
    assert summary["topics"] == {"/r1/map": {"type": "nav_msgs/msg/OccupancyGrid", "messages": 1}}
