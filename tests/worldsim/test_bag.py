"""ROS bags as replay input (worldsim.bag): ROS 1 and ROS 2 bags and MCAP files the tests
write themselves (tests/harness/simbag.py), each scan's own geometry, odometry interpolated
at the scans' header stamps, the laser's mounting, and every malformed case as one line
naming the file, the topic and the message."""

import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from protocol.run import BagTopics
from protocol.se2 import compose
from tests.harness.simbag import GEOMETRIES, RANGE_MAX_M, T_BASE_LASER, record_bag, scan_times
from worldsim.bag import (
    ODOMETRY_TYPE,
    SCAN_TYPE,
    TF_TYPE,
    BagError,
    BagParams,
    choose_sources,
    odometry_at,
    read_bag,
)
from worldsim.params import WorldParams
from worldsim.replay import LogReplay, load_replay_log

TICKS = 12
SHARED = Path(__file__).resolve().parents[3] / "shared" / "datasets" / "slam-benchmark"


@pytest.fixture(scope="module")
def ros1_bag(tmp_path_factory):
    path = tmp_path_factory.mktemp("bags") / "run.bag"
    return path, record_bag(path, TICKS)


def _geometry(k):
    return GEOMETRIES[k % len(GEOMETRIES)]


def test_ros1_bag_gives_each_scan_its_geometry_header_stamp_and_mounted_odometry(ros1_bag):
    path, truth = ros1_bag
    log, note = read_bag(path)
    assert log.n_scans == TICKS and log.skipped_lines == 0
    assert log.time_source == "header_stamp" and not log.synthetic_time
    np.testing.assert_allclose(log.t_s, scan_times(TICKS), atol=1e-6)  # not the bag's receive times
    for k in range(TICKS):
        angle_min, increment, beams = _geometry(k)
        assert log.beam_count[k] == beams and len(log.scan_ranges(k)) == beams
        assert log.angle_min[k] == pytest.approx(angle_min, abs=1e-6)
        assert log.angle_increment[k] == pytest.approx(increment, abs=1e-7)
        assert np.all(np.isnan(log.ranges[k, beams:]))
    np.testing.assert_array_equal(log.range_max, RANGE_MAX_M)
    with pytest.raises(ValueError, match="geometry changes between scans"):
        log.fixed_geometry()
    # the replayed robot is the laser: odometry (here the true base pose) times the mounting
    np.testing.assert_allclose(log.odom_poses, compose(truth, T_BASE_LASER), atol=1e-6)
    np.testing.assert_allclose(log.laser_poses, log.odom_poses)
    assert "base_link -> laser from /tf_static: (0.100 m, 0.000 m, 0.00 deg)" in note
    assert "odometry /odom (23 samples" in note


@pytest.mark.parametrize("mcap", [False, True], ids=["sqlite3", "mcap"])
def test_ros2_bag_with_odometry_on_tf_and_no_mounting(tmp_path, mcap):
    path = tmp_path / "run"
    truth = record_bag(path, TICKS, ros2=True, mcap=mcap, odometry="tf", mounted=False)
    source = next(path.glob("*.mcap")) if mcap else path  # an MCAP file read on its own
    log, note = read_bag(source)
    assert log.n_scans == TICKS and list(log.beam_count[:4]) == [g[2] for g in GEOMETRIES]
    np.testing.assert_allclose(log.odom_poses, truth, atol=1e-6)
    assert "odometry /tf odom -> base_link" in note
    assert "laser mounting identity (no /tf_static chain base_link -> laser)" in note


def test_odometry_is_interpolated_at_the_stamp_along_the_shorter_arc():
    odom_t = np.array([10.0, 11.0, 13.0])
    odom = np.array([[0.0, 0.0, 3.0], [1.0, 2.0, -3.0], [1.0, 4.0, -3.0]])
    poses = odometry_at(np.array([10.0, 10.5, 11.0, 12.5, 13.0]), odom_t, odom)
    np.testing.assert_allclose(poses[[0, 2, 4]], odom)  # at a sample: the sample
    np.testing.assert_allclose(poses[1, :2], [0.5, 1.0])
    assert abs(math.remainder(poses[1, 2] - math.pi, 2 * math.pi)) < 1e-9  # across +-pi, not through 0
    np.testing.assert_allclose(poses[3], [1.0, 3.5, -3.0])


def test_topics_are_found_by_type_or_named():
    both = {"/scan": SCAN_TYPE, "/odom": ODOMETRY_TYPE, "/tf": TF_TYPE}
    p = BagParams()
    assert choose_sources("b", both, BagTopics(), p)[:3] == ("/scan", "/odom", "/odom")
    by_tf = choose_sources("b", both, BagTopics(odom_frame="world", base_frame="robot"), p)
    assert by_tf[1:] == ("/tf world -> robot", "/tf", ("world", "robot"))
    assert choose_sources("b", {"/scan": SCAN_TYPE, "/tf": TF_TYPE}, BagTopics(), p)[2] == "/tf"
    two = {**both, "/scan2": SCAN_TYPE}
    with pytest.raises(BagError, match=r"^b: 2 sensor_msgs/msg/LaserScan topics \(/scan, /scan2\): choose"):
        choose_sources("b", two, BagTopics(), p)
    assert choose_sources("b", two, BagTopics(scan_topic="/scan2"), p)[0] == "/scan2"
    with pytest.raises(BagError, match="^b: no topic /nope"):
        choose_sources("b", both, BagTopics(scan_topic="/nope"), p)
    with pytest.raises(BagError, match="^b: topic /odom is nav_msgs/msg/Odometry, not sensor_msgs"):
        choose_sources("b", both, BagTopics(scan_topic="/odom"), p)
    with pytest.raises(BagError, match="^b: no sensor_msgs/msg/LaserScan topic"):
        choose_sources("b", {"/odom": ODOMETRY_TYPE}, BagTopics(), p)
    with pytest.raises(BagError, match="^b: no odometry: no nav_msgs/msg/Odometry topic and no /tf"):
        choose_sources("b", {"/scan": SCAN_TYPE}, BagTopics(), p)


def test_odometry_frames_not_on_tf_are_one_line(ros1_bag, tmp_path):
    path, _ = ros1_bag
    with pytest.raises(
        BagError, match=r"run\.bag: no /tf \(tf2_msgs/msg/TFMessage\) for the odometry map -> base_link"
    ):
        read_bag(path, BagTopics(odom_frame="map"))
    on_tf = tmp_path / "tf.bag"
    record_bag(on_tf, TICKS, odometry="tf")
    with pytest.raises(BagError, match=r"tf\.bag: no odometry on /tf map -> base_link$"):
        read_bag(on_tf, BagTopics(odom_frame="map"))


def _nan_pose(fields):
    fields["pose"].pose.position.x = math.nan
    return fields


def _range(beam, value):
    def edit(fields):
        fields["ranges"] = fields["ranges"].copy()
        fields["ranges"][beam] = value
        return fields

    return edit


MALFORMED = {
    "nan pose": (("/odom", 5), _nan_pose, r"/odom message 5: pose not finite"),
    "range below range_min": (
        ("/scan", 3),
        _range(7, 0.01),
        r"/scan message 3: range 0\.01 at beam 7 outside the message's limits \[0\.05, 10\]",
    ),
    "nan range": (("/scan", 4), _range(0, math.nan), r"/scan message 4: range nan at beam 0 outside"),
    "zero increment": (
        ("/scan", 2),
        lambda f: {**f, "angle_increment": 0.0},
        r"/scan message 2: bad geometry: angle_min .*, angle_increment 0\.0",
    ),
    "stamp before the odometry": (
        ("/scan", 0),
        lambda f: replace_stamp(f, -1.0),
        r"/scan message 0: stamp \d+\.\d+ s outside the odometry's",
    ),
}


def replace_stamp(fields, shift_s):
    stamp = fields["header"].stamp
    fields["header"].stamp = type(stamp)(sec=stamp.sec + int(shift_s), nanosec=stamp.nanosec)
    return fields


@pytest.mark.parametrize("case", MALFORMED, ids=list(MALFORMED))
def test_a_malformed_message_is_one_line_or_skipped_and_counted(tmp_path, case):
    where, edit, message = MALFORMED[case]
    path = tmp_path / "bad.bag"
    truth = record_bag(path, TICKS, tamper={where: edit})
    with pytest.raises(BagError, match=rf"^{path}: {message}") as error:
        read_bag(path)
    assert "\n" not in str(error.value)
    log, _ = read_bag(path, on_error="skip")
    assert log.skipped_lines == 1 and len(log.errors) == 1 and str(path) in log.errors[0]
    if where[0] == "/scan":
        assert log.n_scans == TICKS - 1 and where[1] not in _kept_scans(log)
    else:  # the bad odometry sample is left out; its neighbours still bracket every scan
        assert log.n_scans == TICKS
        np.testing.assert_allclose(log.odom_poses, compose(truth, T_BASE_LASER), atol=1e-6)


def _kept_scans(log):
    return {int(round((t - scan_times(1)[0]) / 0.1)) for t in log.t_s}


def test_readings_above_range_max_are_no_returns_the_replay_clips(tmp_path):
    path = tmp_path / "far.bag"
    record_bag(path, TICKS, tamper={("/scan", 1): _range(5, 12.0)})
    log, _ = read_bag(path)
    assert log.ranges[1, 5] == 12.0 and np.isinf(log.ranges[0]).any()  # as logged
    log, _ = load_replay_log(str(path))
    scan = LogReplay(log, ["r1"], WorldParams(), np.random.default_rng(0)).step({})  # scan 0
    assert np.all(scan.scans["r1"].ranges <= RANGE_MAX_M) and scan.scans["r1"].ranges.max() == RANGE_MAX_M


@pytest.mark.parametrize("damage", ["truncated", "garbage"])
def test_an_unreadable_bag_is_one_line_naming_the_file(ros1_bag, tmp_path, damage):
    path, _ = ros1_bag
    bad = tmp_path / "bad.bag"
    data = path.read_bytes()
    bad.write_bytes(data[: len(data) // 2] if damage == "truncated" else b"not a bag at all\n")
    with pytest.raises(BagError, match=rf"^{bad}: cannot read the bag: ") as error:
        read_bag(bad)
    assert "\n" not in str(error.value)


def test_the_replay_sends_each_scans_own_geometry_and_the_bags_stamps(ros1_bag):
    path, _ = ros1_bag
    log, note = load_replay_log(str(path))
    assert note.startswith("scans /scan (12)") and "NO reference" in note
    replay = LogReplay(log, ["r1", "r2"], WorldParams(), np.random.default_rng(0))
    outs = [replay.step({}) for _ in range(replay.ticks)]
    for k, out in enumerate(outs):
        for rid, first in (("r1", 0), ("r2", TICKS // 2)):
            angle_min, increment, beams = _geometry(first + k)
            scan = out.scans[rid]
            assert len(scan.ranges) == beams and scan.angle_min == pytest.approx(angle_min, abs=1e-6)
            assert scan.angle_increment == pytest.approx(increment, abs=1e-7)
        np.testing.assert_allclose(out.truth.source_stamps, scan_times(TICKS)[[k, TICKS // 2 + k]], atol=1e-6)


@pytest.mark.skipif(not SHARED.is_dir(), reason=f"the shared benchmark bags are not here ({SHARED})")
def test_the_shared_mit_csail_bag_reads_whole():
    log, note = read_bag(SHARED / "mit-csail.orig.bag")
    assert log.n_scans == 1988 and set(log.beam_count) == {361} and log.skipped_lines == 0
    assert log.t_s[0] == pytest.approx(1134864629.895, abs=1e-3)
    assert "odometry /odom (1988 samples" in note and "base_link -> laser from /tf_static" in note


def test_bag_params_reach_the_world_params():
    assert WorldParams().replay.bag == BagParams()
    assert replace(BagParams(), default_odom_frame="map").default_odom_frame == "map"
