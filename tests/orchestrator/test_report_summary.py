"""The run's closing summary (``orchestrator.report.summary``), built from a report dict."""

from pathlib import Path

from orchestrator.report import summary


def _report(final_clusters, stale=0):
    return {
        "mission_completed": True,
        "stop_reason": "coverage 0.952 >= 0.95",
        "sim_time_s": 57.9,
        "wall_time_s": 14.1,
        "events": [],
        "coverage": {"fraction": [0.952], "fleet_fraction": []},
        "time_to_coverage_s": {"0.95": 55.8},
        "per_robot": {},
        "exit_codes": {},
        "merges": {
            "data_exchanges": 1,
            "successful_transformations": 1,
            "false_merges": 0,
            "stale_edges": stale,
            "undone": 0,
        },
        "clusters": {"final": final_clusters, "time_to_single_cluster_s": 46.8},
    }


def _merges_line(rep) -> str:
    (line,) = [x for x in summary(rep, Path("run")).splitlines() if x.startswith("merges:")]
    return line


def test_the_summary_names_the_reporters_of_a_view_that_not_every_member_reports():
    """Two views of one cluster (a re-alignment still spreading at the end) are told apart by
    who reports each, as the progress lines do; an agreed view needs no names."""
    agreed = [{"members": ["r1", "r2"], "reported_by": ["r1", "r2"]}]
    assert _merges_line(_report(agreed)).endswith("; clusters r1+r2 (one cluster at 0.78 min)")
    split = [
        {"members": ["r1", "r2"], "reported_by": ["r1"]},
        {"members": ["r1", "r2"], "reported_by": ["r2"]},
    ]
    assert "; clusters r1+r2 (by r1), r1+r2 (by r2) (one cluster" in _merges_line(_report(split))


def test_the_summary_counts_stale_edges_apart_from_false_merges():
    line = _merges_line(_report([{"members": ["r1", "r2"], "reported_by": ["r1", "r2"]}], stale=1))
    assert "1 of 1 exchanges, 0 false, 1 right when made but off on the final maps (stale);" in line
    assert "stale" not in _merges_line(_report([{"members": ["r1", "r2"], "reported_by": ["r1", "r2"]}]))
