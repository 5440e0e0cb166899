"""The relation error over time that bench slam-accuracy's page draws, from a run folder's files."""

import numpy as np

from orchestrator.bench.slam_accuracy import error_series
from orchestrator.outputs import write_tum
from orchestrator.params import FleetParams
from orchestrator.scoring.relations import relation_errors, relations_from_reference


def test_the_series_is_the_relation_error_the_report_gives(tmp_path):
    (tmp_path / "trajectories").mkdir()
    t = 1000.0 + np.arange(300) * 0.5
    reference = np.column_stack([np.cos(t / 20) * 6, np.sin(t / 20) * 6, t / 20])
    estimate = reference + np.column_stack([np.sin(t) * 0.01, np.zeros_like(t), np.cos(t) * 0.002])
    write_tum(tmp_path / "trajectories" / "r1.reference.tum", t, reference)
    write_tum(tmp_path / "trajectories" / "r1.tum", t, estimate)
    score = FleetParams().score
    times, trans_m, rot_deg = error_series(tmp_path, None, score)
    expected = relation_errors(
        relations_from_reference(t, reference, score.relations), t, estimate, score.lookup
    )
    assert len(times) == expected.count and times.min() >= 0.0 and times.max() <= t[-1] - t[0]
    assert abs(trans_m.mean() - expected.trans_error_mean_m) < 1e-6
    assert abs(rot_deg.mean() - expected.rot_error_mean_deg) < 1e-4


def test_no_trajectory_no_series(tmp_path):
    assert error_series(tmp_path, None, FleetParams().score) is None
