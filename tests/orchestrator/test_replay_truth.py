"""Where a replayed robot's map frame lies in the world (the truth its merges are scored on)."""

import math

import numpy as np

from orchestrator.replay_truth import ReplayTruth
from orchestrator.scoring.params import ScoringParams
from protocol.se2 import compose
from worldsim.carmen import ReferenceTrajectory


def _truth(ref_t, ref_poses):
    ref = ReferenceTrajectory(
        t_s=np.asarray(ref_t, float),
        poses=np.asarray(ref_poses, float),
        scan_index=np.arange(len(ref_t)),
        unmatched=0,
        source="test",
    )
    return ReplayTruth(references={"r1": ref}, note="test", scans=len(ref_t))


def _estimate(n):
    k = np.arange(n)
    return np.column_stack([0.3 * k, 2.0 * np.sin(0.2 * k), 0.05 * k])


def test_the_map_frame_is_placed_by_the_best_fit_of_the_estimate_to_the_reference():
    # The map frame is 10 deg off what (drifted) odometry says; the reference covers every
    # other scan from the fourth on; the estimate is exact up to 1 cm of noise.
    T_world_map = np.array([4.0, -1.0, math.radians(10.0)])
    t = np.arange(40.0)
    est = _estimate(40)
    rng = np.random.default_rng(0)
    truth = _truth(t[3::2], compose(T_world_map, est[3::2]) + rng.normal(0, 0.01, (len(t[3::2]), 3)))
    T, how = truth.map_placement("r1", t, est, (0.0, 0.0, 0.0))
    np.testing.assert_allclose(T[:2], T_world_map[:2], atol=0.02)
    assert abs(T[2] - T_world_map[2]) < math.radians(0.2)
    assert "best rigid fit" in how and "19 reference poses" in how


def test_too_few_matched_scans_keep_the_odometry_placement():
    t = np.arange(ScoringParams().min_placement_poses - 1.0)
    truth = _truth(t, np.zeros((len(t), 3)))
    T, how = truth.map_placement("r1", t, _estimate(len(t)), (1.0, 2.0, 0.5))
    np.testing.assert_allclose(T, [1.0, 2.0, 0.5])
    assert "odometry" in how
    T, _ = truth.map_placement("r1", np.zeros(0), np.zeros((0, 3)), (1.0, 2.0, 0.5))
    np.testing.assert_allclose(T, [1.0, 2.0, 0.5])
