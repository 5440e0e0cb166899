"""The scan check: ICP between two scans, scan relations, and the figures of a reference
with a planted error against an estimate without it; the TUM reader it reads estimates with."""

import math

import numpy as np
import pytest
from scipy.spatial import cKDTree

from agent.core.slam.matching.scan_matcher import scan_points
from orchestrator import outputs
from orchestrator.scoring.scan_check import (
    ScanCheckParams,
    icp_point_to_line,
    line_normals,
    scan_check,
    scan_relations,
)
from protocol.se2 import between, compose
from worldsim.lidar import cast_rays

# A 10 m x 6 m room with a pillar and a wall stub: no symmetry leaves a pose ambiguous.
WALLS = np.array(
    [
        [0, 0, 10, 0],
        [10, 0, 10, 6],
        [10, 6, 0, 6],
        [0, 6, 0, 0],
        [4, 2, 5, 2],
        [5, 2, 5, 3],
        [5, 3, 4, 3],
        [4, 3, 4, 2],
        [7, 6, 7, 4.5],
    ],
    float,
)
ANGLES = np.radians(np.arange(-90.0, 90.25, 0.5))
RANGE_MAX = 30.0


def scan(pose) -> np.ndarray:
    return cast_rays(pose, ANGLES, RANGE_MAX, WALLS)


def path(n: int) -> np.ndarray:
    """Poses along a gentle arc through the room, ~0.3 m and ~5 deg apart."""
    s = np.arange(n)
    return np.column_stack([1.5 + 0.3 * s, 1.0 + 0.15 * s, 0.3 + np.radians(5.0) * np.sin(0.7 * s)])


def test_line_normals_are_perpendicular_to_a_line():
    points = np.column_stack([np.linspace(0, 3, 30), np.full(30, 2.0)])
    normals = line_normals(points, cKDTree(points), 6)
    assert np.allclose(np.abs(normals[:, 1]), 1.0) and np.allclose(normals[:, 0], 0.0, atol=1e-9)


def test_icp_recovers_the_motion_between_two_scans_from_a_wrong_start():
    pose_a, pose_b = np.array([2.0, 1.5, 0.2]), np.array([2.6, 1.8, 0.35])
    params = ScanCheckParams()
    a = scan_points(scan(pose_a), ANGLES, RANGE_MAX)
    b = scan_points(scan(pose_b), ANGLES, RANGE_MAX)
    tree = cKDTree(a)
    truth = between(pose_a, pose_b)
    T, residual = icp_point_to_line(
        a, tree, line_normals(a, tree, 6), b, truth + [0.12, -0.08, math.radians(4)], params
    )
    assert math.hypot(*(T[:2] - truth[:2])) < 0.01 and abs(T[2] - truth[2]) < math.radians(0.2)
    assert residual < 0.01
    _, stuck = icp_point_to_line(
        a, tree, line_normals(a, tree, 6), b, truth + [0.0, 0.0, math.radians(40)], params
    )
    assert stuck > residual  # a far start converges elsewhere, and the residual says so


def test_scan_relations_keep_the_seed_that_fits_better():
    poses = path(4)
    ranges = np.array([scan(p) for p in poses])
    truth = between(poses[:-1], poses[1:])
    wrong = truth + [0.0, 0.0, math.radians(35.0)]  # too far for ICP to come back from
    T, measured = scan_relations(ranges, ANGLES, [wrong, truth + [0.05, 0.03, 0.02]])
    assert measured.all()
    assert np.allclose(T, truth, atol=0.01)


def test_a_planted_reference_error_shows_against_the_scans_and_the_estimate_does_not():
    truth = path(8)
    t = np.arange(8) * 1.0
    ranges = np.array([scan(p) for p in truth])
    reference = truth.copy()
    reference[4] = compose(truth[4], [0.0, 0.0, math.radians(8.0)])  # one pose turned 8 degrees
    rng = np.random.default_rng(5)
    odometry = truth + rng.normal(0.0, [0.03, 0.03, 0.02], truth.shape)
    estimate = compose([3.0, -1.0, 0.5], truth)  # the truth in another frame
    checked = scan_check(ranges, ANGLES, t, reference, odometry, t, estimate)
    assert checked["relations"] == 7
    assert checked["estimate"]["trans_error_mean_m"] < 0.01 and checked["estimate"]["disagreeing"] == 0
    assert checked["reference"]["disagreeing"] == 2  # the relations into and out of pose 4
    assert checked["reference"]["rot_error_mean_deg"] == pytest.approx(2 * 8.0 / 7, abs=0.3)


def test_scan_check_names_bad_input():
    with pytest.raises(ValueError, match="seed"):
        scan_relations(np.zeros((3, len(ANGLES))), ANGLES, [np.zeros((1, 3))])
    with pytest.raises(ValueError, match="3 or more"):
        scan_check(
            np.zeros((2, len(ANGLES))),
            ANGLES,
            [0, 1],
            np.zeros((2, 3)),
            np.zeros((2, 3)),
            [0, 1],
            np.zeros((2, 3)),
        )
    with pytest.raises(ValueError, match="cauchy_scale_m"):
        ScanCheckParams(cauchy_scale_m=0.0)


def test_scans_of_two_different_places_give_no_relation():
    here, elsewhere = np.array([2.0, 1.5, 0.2]), np.array([8.5, 5.0, 2.8])
    ranges = np.array([scan(here), scan(elsewhere)])
    _, measured = scan_relations(ranges, ANGLES, [np.zeros((1, 3))])
    assert measured.tolist() == [False]  # the best fit leaves too much residual
    _, loose = scan_relations(ranges, ANGLES, [np.zeros((1, 3))], ScanCheckParams(max_residual_m=1.0))
    assert loose.tolist() == [True]


def test_a_scan_without_returns_gives_no_relation():
    poses = path(3)
    ranges = np.array([scan(p) for p in poses])
    ranges[1] = RANGE_MAX  # no return at all
    T, measured = scan_relations(ranges, ANGLES, [between(poses[:-1], poses[1:])])
    assert measured.tolist() == [False, False]


def test_read_tum_round_trips_and_names_a_bad_line(tmp_path):
    p = tmp_path / "r1.tum"
    poses = np.array([[1.0, 2.0, 0.0], [1.5, 2.0, math.pi / 2], [2.0, 2.5, -3.0]])
    outputs.write_tum(p, [0.0, 0.1, 0.2], poses)
    t, read = outputs.read_tum(p)
    assert np.allclose(t, [0.0, 0.1, 0.2]) and np.allclose(read, poses, atol=1e-6)
    p.write_text(p.read_text() + "0.3 1 2 0 0 0\n")
    with pytest.raises(ValueError, match=r"r1.tum:4: a TUM line is 8 numbers"):
        outputs.read_tum(p)
