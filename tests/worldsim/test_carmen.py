"""CARMEN log reading, reference trajectories, synthetic odometry and per-robot segments."""

import gzip
import math
import shutil
from pathlib import Path

import numpy as np
import pytest

from protocol.se2 import between, compose, inverse
from worldsim.carmen import (
    CarmenError,
    CarmenParams,
    T_world_odom,
    attach_reference,
    from_corrected,
    parse_carmen,
    read_carmen,
    reference_from_corrected,
    split_log,
    with_synthetic_odometry,
)
from worldsim.sensors import OdometryParams

DATA = Path(__file__).resolve().parents[1] / "data" / "carmen"
DATASETS = (
    Path(__file__).resolve().parents[3] / "shared" / "datasets"
)  # ../shared/datasets beside the checkout
NO_NOISE = OdometryParams(alpha1=0.0, alpha2=0.0, alpha3=0.0, alpha4=0.0)


def _text_lines(path: Path) -> list[str]:
    data = path.read_bytes()
    return (gzip.decompress(data) if data[:2] == b"\x1f\x8b" else data).decode().splitlines()


def _flaser_fields(path: Path):
    """An independent reading of a fixture's FLASER lines: (ranges, laser pose, odom pose, ipc time)."""
    out = []
    for line in _text_lines(path):
        w = line.split()
        if w and w[0] == "FLASER":
            n = int(w[1])
            out.append(
                (
                    [float(v) for v in w[2 : 2 + n]],
                    [float(v) for v in w[2 + n : 5 + n]],
                    [float(v) for v in w[5 + n : 8 + n]],
                    float(w[8 + n]),
                )
            )
    return out


def test_raw_flaser_log_as_written():
    path = DATA / "mit_csail_raw_excerpt.clf"
    log = read_carmen(path)
    expected = _flaser_fields(path)
    assert log.scan_message == "FLASER" and log.n_scans == len(expected) == 4
    assert log.ranges.dtype == np.float32 and log.ranges.shape == (4, 361)
    np.testing.assert_array_equal(log.ranges, np.array([e[0] for e in expected], np.float32))
    np.testing.assert_array_equal(log.laser_poses, [e[1] for e in expected])
    np.testing.assert_array_equal(log.odom_poses, [e[2] for e in expected])
    # Unix timestamps, strictly increasing: used as they are
    assert log.time_source == "ipc_timestamp" and not log.synthetic_time and log.retimed_scans == 0
    np.testing.assert_array_equal(log.t_s, [e[3] for e in expected])
    # 361 readings: 0.5 degree apart from -90 to +90 degrees (CARMEN readlog.c)
    angles, range_max = log.fixed_geometry()
    assert angles[0] == pytest.approx(-math.pi / 2) and angles[-1] == pytest.approx(math.pi / 2)
    assert range_max == CarmenParams().flaser_range_max_m  # no PARAM in this file
    np.testing.assert_array_equal(log.beam_count, 361)
    assert len(log.odom_t_s) == 0 and log.skipped_lines == 0 and log.errors == ()


def test_corrected_logs_params_odom_stream_and_dropped_last_beam():
    intel = read_carmen(DATA / "intel_corrected_excerpt.log")
    lines = _text_lines(DATA / "intel_corrected_excerpt.log")
    odom_lines = [line.split() for line in lines if line.startswith("ODOM")]
    assert intel.ranges.shape == (2, 180)
    # 180 readings are 1 degree apart from -90 degrees: the 181st beam was dropped
    np.testing.assert_allclose(intel.angle_increment, math.radians(1.0))
    assert intel.param("robot_frontlaser_offset") == "0.0" and intel.param("no_such_param") is None
    np.testing.assert_array_equal(intel.odom_stream, [[float(v) for v in w[1:4]] for w in odom_lines])
    # the number of scans logged before each ODOM line, in file order
    order = [line.split()[0] for line in lines if line.split() and line.split()[0] in ("ODOM", "FLASER")]
    expected_index = [order[:i].count("FLASER") for i, kind in enumerate(order) if kind == "ODOM"]
    np.testing.assert_array_equal(intel.odom_scan_index, expected_index)
    csail = read_carmen(DATA / "csail_corrected_excerpt.log.gz")
    np.testing.assert_array_equal(csail.range_max, 50.0)  # PARAM robot_front_laser_max
    np.testing.assert_allclose(
        read_carmen(DATA / "fr_campus_corrected_excerpt.log.gz").angle_increment, math.pi / 360
    )


def test_all_zero_timestamps_give_a_flagged_message_order_clock():
    path = DATA / "fr_campus_corrected_excerpt.log.gz"
    params = CarmenParams(nominal_message_period_s=0.25)
    log = read_carmen(path, params=params)
    assert log.synthetic_time and log.time_source == "message_order"
    kinds = [
        line.split()[0]
        for line in _text_lines(path)
        if line.split() and line.split()[0] in ("ODOM", "FLASER")
    ]
    odom_before = [kinds[:i].count("ODOM") for i, k in enumerate(kinds) if k == "FLASER"]
    np.testing.assert_allclose(log.t_s, 0.25 * np.array(odom_before))
    np.testing.assert_allclose(log.odom_t_s, 0.25 * np.arange(kinds.count("ODOM")))
    assert np.all(np.diff(log.t_s) > 0)


def test_ten_second_timestamps_are_replaced_but_a_few_steps_back_are_retimed():
    csail = read_carmen(DATA / "csail_corrected_excerpt.log.gz")  # both scans stamped 1.13486e+09
    assert csail.time_source == "message_order" and np.all(np.diff(csail.t_s) > 0)
    good = [line for line in _text_lines(DATA / "mit_csail_raw_excerpt.clf") if line.startswith("FLASER")]
    fields = [line.split() for line in good]
    stamps = [float(w[-3]) for w in fields]
    fields[2][-3] = f"{stamps[0] - 0.5:.6f}"  # scan 2 steps back in time
    lines = [" ".join(w) for w in fields]
    retimed = parse_carmen(
        lines, source="t", params=CarmenParams(max_retimed_fraction=0.25, retime_step_s=0.01)
    )
    assert retimed.time_source == "ipc_timestamp" and retimed.retimed_scans == 1
    np.testing.assert_allclose(retimed.t_s, [stamps[0], stamps[1], stamps[1] + 0.01, stamps[3]])
    strict = parse_carmen(lines, source="t", params=CarmenParams(max_retimed_fraction=0.0))
    assert strict.time_source == "message_order"
    # no ODOM lines at all: one nominal period per scan
    np.testing.assert_allclose(strict.t_s, CarmenParams().nominal_message_period_s * np.arange(4))


def test_gzip_is_detected_by_magic_bytes_not_by_name(tmp_path):
    plain_named_gz = tmp_path / "plain.log.gz"
    shutil.copy(DATA / "intel_corrected_excerpt.log", plain_named_gz)
    gz_named_plain = tmp_path / "compressed.log"
    shutil.copy(DATA / "fr_campus_corrected_excerpt.log.gz", gz_named_plain)
    np.testing.assert_array_equal(
        read_carmen(plain_named_gz).ranges, read_carmen(DATA / "intel_corrected_excerpt.log").ranges
    )
    np.testing.assert_array_equal(
        read_carmen(gz_named_plain).ranges, read_carmen(DATA / "fr_campus_corrected_excerpt.log.gz").ranges
    )


def test_robotlaser1_geometry_poses_and_preference_over_flaser():
    log = read_carmen(DATA / "robotlaser1_handmade.log")
    assert log.scan_message == "ROBOTLASER1" and log.n_scans == 3
    np.testing.assert_allclose([log.angle_min, log.angle_increment], [[-0.4] * 3, [0.2] * 3])
    np.testing.assert_array_equal(log.range_max, 8.0)  # the line's own, not the PARAM's 50
    np.testing.assert_allclose(log.ranges[1], [1.10, 1.11, 1.12, 1.13, 1.14], rtol=1e-6)
    np.testing.assert_allclose(log.laser_poses[:, 0] - log.odom_poses[:, 0], 0.1)  # laser 0.1 m ahead
    np.testing.assert_allclose(log.t_s, [100.0, 100.5, 101.0])
    # ODOM lines counted against ROBOTLASER1 scans (the FLASER line is not a scan of this log)
    np.testing.assert_array_equal(log.odom_scan_index, [0, 1])


MALFORMED = {
    6: "not finite",
    8: "needs 191 fields, got 190",
    9: "non-numeric ODOM field",
    10: "unknown message type",
    11: "not finite",
}


def test_malformed_lines_fail_with_source_and_line_number():
    path = DATA / "malformed.log"
    with pytest.raises(CarmenError) as info:
        read_carmen(path)
    message = str(info.value)
    assert message.startswith(f"{path}:6: ") and "nan" in message and "\n" not in message


@pytest.mark.parametrize("number", sorted(MALFORMED))
def test_each_malformed_line_is_named(number):
    lines = _text_lines(DATA / "malformed.log")
    keep = lines[:4] + [lines[number - 1]]  # the header and just this bad line
    with pytest.raises(CarmenError, match=rf"^x:5: .*{MALFORMED[number]}"):
        parse_carmen(keep, source="x")


def test_skip_policy_counts_bad_lines_and_keeps_the_good_ones():
    path = DATA / "malformed.log"
    log = read_carmen(path, on_error="skip", params=CarmenParams(max_reported_errors=3))
    assert log.skipped_lines == len(MALFORMED)
    assert [e.split(":")[1] for e in log.errors] == ["6", "8", "9"]
    good = _flaser_fields(DATA / "intel_corrected_excerpt.log")
    np.testing.assert_array_equal(log.ranges, np.array([g[0] for g in good], np.float32))
    assert len(log.odom_t_s) == 1
    with pytest.raises(ValueError, match="on_error"):
        read_carmen(path, on_error="ignore")


def test_truncated_plain_and_gzip_logs():
    last = len(_text_lines(DATA / "truncated.log"))  # the cut line is the last one
    with pytest.raises(
        CarmenError, match=rf"truncated\.log:{last}: FLASER with 180 readings needs 191 fields.*truncated"
    ):
        read_carmen(DATA / "truncated.log")
    skipped = read_carmen(DATA / "truncated.log", on_error="skip")
    assert skipped.n_scans == 1 and skipped.skipped_lines == 1
    with pytest.raises(CarmenError, match="compressed stream truncated or corrupt"):
        read_carmen(DATA / "truncated.log.gz")
    partial = read_carmen(DATA / "truncated.log.gz", on_error="skip")
    assert partial.skipped_lines >= 1 and "truncated" in partial.errors[-1]


def test_geometry_change_and_logs_without_scans_are_errors():
    lines = _text_lines(DATA / "intel_corrected_excerpt.log")
    raw = [line for line in _text_lines(DATA / "mit_csail_raw_excerpt.clf") if line.startswith("FLASER")]
    with pytest.raises(CarmenError, match="geometry .* differs"):
        parse_carmen(lines + raw[:1], source="mixed")
    with pytest.raises(CarmenError, match="no laser scans"):
        parse_carmen([line for line in lines if not line.startswith("FLASER")], source="empty")
    with pytest.raises(CarmenError, match="negative range"):
        words = raw[0].split()
        parse_carmen([" ".join(words[:2] + ["-" + words[2]] + words[3:])], source="neg")


def test_attach_reference_matches_identical_range_arrays():
    raw = read_carmen(DATA / "mit_csail_raw_excerpt.clf")
    corrected = read_carmen(DATA / "csail_corrected_excerpt.log.gz")
    replay = attach_reference(raw, corrected)
    ref = replay.reference
    # the excerpt's corrected scans are raw scans #61 and #64, i.e. 0 and 3 of the raw excerpt
    np.testing.assert_array_equal(ref.scan_index, [0, 3])
    np.testing.assert_array_equal(ref.t_s, raw.t_s[[0, 3]])
    np.testing.assert_array_equal(ref.poses, corrected.laser_poses)
    assert ref.unmatched == 0 and replay.odom_poses is raw.odom_poses and not replay.odometry_synthetic
    # a corrected scan found nowhere in the raw log is counted, not guessed
    lines = _text_lines(DATA / "csail_corrected_excerpt.log.gz")
    altered = [line.replace("FLASER 361 6.08", "FLASER 361 6.09", 1) for line in lines]
    partial = attach_reference(raw, parse_carmen(altered, source="altered"))
    assert partial.reference.unmatched == 1 and list(partial.reference.scan_index) == [0]


@pytest.mark.skipif(not DATASETS.is_dir(), reason="shared datasets not present")
def test_full_mit_csail_reference_attaches_all_406_scans():
    raw = read_carmen(DATASETS / "mit-csail" / "mit-csail.clf")
    corrected = read_carmen(DATASETS / "mit-csail" / "csail-corrected.log.gz")
    ref = attach_reference(raw, corrected).reference
    assert (raw.n_scans, corrected.n_scans, len(ref.t_s), ref.unmatched) == (1988, 406, 406, 0)
    assert list(ref.scan_index[:6]) == [61, 64, 67, 70, 76, 83]  # SOURCE.md section 3


def test_synthetic_odometry_follows_reference_increments():
    corrected = read_carmen(DATA / "fr_campus_corrected_excerpt.log.gz")
    reference = reference_from_corrected(corrected)
    exact = from_corrected(corrected, NO_NOISE, np.random.default_rng(0))
    assert exact.odometry_synthetic and exact.reference.source == reference.source
    np.testing.assert_array_equal(exact.reference.poses, corrected.laser_poses)
    # without noise the odometry is the reference seen from its first pose
    np.testing.assert_allclose(
        exact.odom_poses, between(corrected.laser_poses[0], corrected.laser_poses), atol=1e-9
    )
    np.testing.assert_array_equal(exact.laser_poses, exact.odom_poses)
    noisy = [
        from_corrected(corrected, OdometryParams(), np.random.default_rng(seed)).odom_poses
        for seed in (1, 1, 2)
    ]
    np.testing.assert_array_equal(noisy[0], noisy[1])
    assert not np.allclose(noisy[0], noisy[2])
    np.testing.assert_array_equal(noisy[0][0], [0.0, 0.0, 0.0])


def test_synthetic_odometry_refuses_logs_it_would_get_wrong():
    raw = read_carmen(DATA / "mit_csail_raw_excerpt.clf")
    sparse = attach_reference(raw, read_carmen(DATA / "csail_corrected_excerpt.log.gz"))  # 2 of 4 scans
    with pytest.raises(CarmenError, match="reference pose for every scan"):
        with_synthetic_odometry(sparse, NO_NOISE, np.random.default_rng(0))
    with pytest.raises(CarmenError, match="laser and robot poses differ"):
        from_corrected(read_carmen(DATA / "robotlaser1_handmade.log"), NO_NOISE, np.random.default_rng(0))


def test_split_log_rebases_each_segment_and_keeps_the_reference_in_world():
    log = from_corrected(
        read_carmen(DATA / "fr_campus_corrected_excerpt.log.gz"), OdometryParams(), np.random.default_rng(5)
    )
    raw = attach_reference(
        read_carmen(DATA / "mit_csail_raw_excerpt.clf"), read_carmen(DATA / "csail_corrected_excerpt.log.gz")
    )
    for source, k in ((log, 2), (log, 3), (raw, 2)):
        segments = split_log(source, k)
        assert [s.first_scan for s in segments] == list(np.cumsum([0] + [s.n_scans for s in segments[:-1]]))
        np.testing.assert_array_equal(np.concatenate([s.t_s for s in segments]), source.t_s)
        np.testing.assert_array_equal(np.concatenate([s.ranges for s in segments]), source.ranges)
        for s in segments:
            a = s.first_scan
            np.testing.assert_allclose(s.odom_poses[0], [0.0, 0.0, 0.0], atol=1e-12)
            # relative motion inside the segment is the log's
            np.testing.assert_allclose(
                between(s.odom_poses[:-1], s.odom_poses[1:]),
                between(source.odom_poses[a : a + s.n_scans - 1], source.odom_poses[a + 1 : a + s.n_scans]),
                atol=1e-9,
            )
            keep = (source.reference.scan_index >= a) & (source.reference.scan_index < a + s.n_scans)
            np.testing.assert_array_equal(s.reference.poses, source.reference.poses[keep])
            np.testing.assert_array_equal(s.reference.scan_index + a, source.reference.scan_index[keep])
    # with synthetic odometry every scan has a reference: the segment frame sits at its first reference pose
    for s in split_log(log, 3):
        np.testing.assert_allclose(T_world_odom(s), s.reference.poses[0], atol=1e-12)
        np.testing.assert_allclose(
            compose(T_world_odom(s), s.odom_poses[:1])[0], s.reference.poses[0], atol=1e-12
        )
    with pytest.raises(ValueError, match="cannot cut"):
        split_log(log, log.n_scans + 1)


def test_split_log_keeps_the_odom_lines_between_a_segments_scans():
    intel = read_carmen(DATA / "intel_corrected_excerpt.log")
    first, second = split_log(intel, 2)  # one scan each: no ODOM line lies between first and last scan
    assert len(first.odom_t_s) == len(second.odom_t_s) == 0
    whole = split_log(intel, 1)[0]
    between_scans = (intel.odom_scan_index > 0) & (intel.odom_scan_index < 2)
    assert 0 < between_scans.sum() < len(intel.odom_t_s)
    np.testing.assert_array_equal(whole.odom_t_s, intel.odom_t_s[between_scans])
    np.testing.assert_allclose(
        whole.odom_stream, compose(inverse(intel.odom_poses[0]), intel.odom_stream[between_scans]), atol=1e-12
    )
