"""The reference self-consistency check: a consistent reference barely moves, a displaced
pose moves back by about its displacement, and the re-matched poses score the relations the
displacement spoiled."""

import math
from pathlib import Path

import numpy as np
import pytest

from orchestrator.bench.datasets import LogSpec
from orchestrator.bench.params import BenchParams
from orchestrator.bench.slam_accuracy import reference_figures
from orchestrator.params import FleetParams
from orchestrator.scoring.reference_check import ReferenceCheckParams, reference_corrections, rematched_poses
from orchestrator.scoring.relations import relation_errors, relations_from_reference
from orchestrator.scoring.scan_check import SCAN_FIGURES
from tests.harness.room import BEAMS, noisy_scan

POSES = np.array(
    [(2.0, 1.5, 0.3), (2.8, 1.8, 0.5), (3.5, 2.3, 0.8), (3.9, 3.0, 1.2), (4.0, 3.8, 1.6), (3.6, 4.5, 2.2)]
)


def _scans(seed):
    rng = np.random.default_rng(seed)
    return np.array([noisy_scan(p, rng) for p in POSES])


def test_a_consistent_reference_barely_moves():
    step = reference_corrections(POSES, rematched_poses(_scans(1), BEAMS, POSES))
    assert step.shape == (len(POSES), 2)
    assert np.all(step[:, 0] < 0.02) and np.all(step[:, 1] < math.radians(0.5))


def test_a_displaced_reference_pose_moves_back():
    displaced = POSES.copy()
    displaced[2] += (0.1, -0.05, 0.0)
    rematched = rematched_poses(_scans(2), BEAMS, displaced, ReferenceCheckParams(neighbours=2))
    step = reference_corrections(displaced, rematched)
    assert step[2, 0] == pytest.approx(math.hypot(0.1, 0.05), abs=0.02)
    assert step[5, 0] < 0.02  # pose 5's map (poses 3 and 4) does not hold the displaced one


def test_the_rematched_poses_score_the_relations_a_displaced_pose_spoiled():
    """Relations built from a reference with one pose 0.11 m off are each that far off around
    it; the re-matched poses (near the truth) score about that, the reference itself 0."""
    t_s = np.arange(len(POSES), dtype=float)
    displaced = POSES.copy()
    displaced[2] += (0.1, -0.05, 0.0)
    relations = relations_from_reference(t_s, displaced)
    rematched = rematched_poses(_scans(3), BEAMS, displaced)
    assert np.abs(rematched[2, :2] - POSES[2, :2]).max() < 0.02
    spoiled = relation_errors(relations, t_s, rematched)
    assert relation_errors(relations, t_s, displaced).trans_error_mean_m < 1e-9
    assert spoiled.trans_error_mean_m == pytest.approx(2 * math.hypot(0.1, 0.05) / (len(POSES) - 1), abs=0.02)


def test_bad_input_is_named():
    with pytest.raises(ValueError, match="ranges"):
        rematched_poses(np.zeros((3, 5)), BEAMS, POSES[:3])
    with pytest.raises(ValueError, match="neighbours"):
        ReferenceCheckParams(neighbours=0)


def test_the_bench_reads_a_real_log_excerpt_and_its_corrected_reference():
    data = Path(__file__).resolve().parents[2] / "data" / "carmen"
    spec = LogSpec("mit-csail", "mit_csail_raw_excerpt.clf", "csail_corrected_excerpt.log.gz", False, 0.03)
    params = BenchParams()
    figures = reference_figures(FleetParams(), params.slam_accuracy, spec, data, estimate=None)
    scan_keys = {
        f"{prefix}_{key}" for prefix in ("scan_check", "reference_scan_check") for key in SCAN_FIGURES
    }
    assert (
        set(figures)
        == {
            "reference_inconsistency_mean_m",
            "reference_inconsistency_median_m",
            "reference_inconsistency_mean_deg",
            "reference_floor_trans_error_mean_m",
            "reference_floor_trans_error_std_m",
            "reference_floor_rot_error_mean_deg",
            "scan_relations",
        }
        | scan_keys
    )
    assert figures["scan_relations"] is None and all(figures[k] is None for k in scan_keys)  # no estimate
    assert 0.0 < figures["reference_inconsistency_mean_m"] < 0.2  # real corrected poses agree to cm
    assert 0.0 < figures["reference_inconsistency_mean_deg"] < 2.0
    assert figures["reference_floor_trans_error_mean_m"] is None  # the excerpt's 2 poses: 1 relation
