"""The bench folders' report.html as their writers leave them, opened offline in headless
chromium: every section there and every figure decoded."""

import numpy as np
import pytest

from orchestrator.bench import merge_pairs, slam_accuracy, thesis
from orchestrator.outputs import write_tum
from orchestrator.params import FleetParams
from tests.harness.browser import open_offline
from tests.orchestrator.bench.test_pages import pairs_report, thesis_report

pytestmark = pytest.mark.integration


def _all_drawn(opened) -> bool:
    return bool(opened.images) and all(i["complete"] and i["width"] > 0 for i in opened.images)


def test_the_thesis_page_shows_both_charts(tmp_path):
    thesis.write_page(tmp_path, thesis_report(str(tmp_path)), FleetParams().report)
    opened = open_offline(tmp_path / "report.html")
    assert opened.sections == ["summary", "runs"]
    assert [i["figure"] for i in opened.images] == ["mapping_time", "effectiveness"]
    assert _all_drawn(opened) and opened.requests == [] and opened.left_behind == set()
    assert (tmp_path / "mapping_time.png").stat().st_size > 0


def test_the_merge_pairs_page_shows_the_error_chart(tmp_path):
    merge_pairs.write_page(tmp_path, pairs_report("accepted"), FleetParams().report)
    opened = open_offline(tmp_path / "report.html")
    assert opened.sections == ["strategies", "pairs"]
    assert [i["figure"] for i in opened.images] == ["pair_errors"] and _all_drawn(opened)
    assert opened.requests == [] and opened.left_behind == set()


def test_the_slam_accuracy_page_draws_each_logs_error_over_time(tmp_path):
    """A replay's run folder as the bench leaves it: the final trajectory and the reference
    (here the reference bent by a small drift), scored on the reference's relations."""
    run = tmp_path / "runs" / "mit-csail"
    (run / "trajectories").mkdir(parents=True)
    t = np.arange(200) * 0.5
    reference = np.column_stack([np.cos(t / 10) * 5, np.sin(t / 10) * 5, t / 10])
    estimate = reference + np.column_stack([t * 1e-3, np.zeros_like(t), np.zeros_like(t)])
    write_tum(run / "trajectories" / "r1.reference.tum", t, reference)
    write_tum(run / "trajectories" / "r1.tum", t, estimate)
    figures = {"relations": 199, "trans_error_mean_m": 0.0005, "trans_error_std_m": 0.0}
    figures |= {"rot_error_mean_deg": 0.0, "rot_error_std_deg": 0.0, "realtime_factor": 10.0}
    figures |= {"max_rss_mb": 150.0, "exit": 0, "run": str(run)}
    report = {"logs": {"mit-csail": figures}, "benchmark": {}}
    slam_accuracy.write_page(tmp_path, report, {}, FleetParams())
    opened = open_offline(tmp_path / "report.html")
    assert opened.sections == ["accuracy", "errors"]
    assert [i["figure"] for i in opened.images] == ["errors/log mit-csail"] and _all_drawn(opened)
    assert opened.requests == [] and opened.left_behind == set()


def test_the_browser_refuses_the_network_and_the_check_sees_a_missing_figure(tmp_path):
    """What the checks above rely on: a figure that is not inline is refused and not drawn."""
    (tmp_path / "page.html").write_text(
        '<section id="s"><figure data-figure="f"><img src="http://127.0.0.1:9/x.png"></figure></section>'
        '<script type="application/json" id="data">{}</script>'
    )
    opened = open_offline(tmp_path / "page.html")
    assert opened.requests == ["http://127.0.0.1:9/x.png"]
    assert not _all_drawn(opened)
