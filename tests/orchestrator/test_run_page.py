"""report.html of a run, built from a report dict and figure bytes (pure: no files)."""

import base64
import json
import re

from orchestrator.run_page import SECTIONS, run_page

PNG = b"\x89PNG\r\n\x1a\nnot-decoded-here"
HOSTILE_ROBOT = 'r<b>1</b>&"'
HOSTILE_REASON = "</script><script>alert(1)</script> & <img src=x onerror=alert(2)>"


def report(robots=("r1", "r2"), reason="accepted: omega 0.99", completed=True, replay=False) -> dict:
    per_robot = {
        rid: {
            "estimate": "final",
            "ate_rmse_m": 0.013,
            "ate_rmse_aligned_m": 0.01,
            "ate_rmse_online_m": 0.02,
            "odometry_ate_rmse_m": 0.3,
            "scans_processed": 579,
            "scans_dropped": 0,
            "cpu_s": 2.6,
            "max_rss_mb": 160.0,
        }
        for rid in robots
    }
    rep = {
        "world": "area1",
        "robots": list(robots),
        "seed": 1,
        "timing": "lockstep",
        "mode": "clustered",
        "sim_time_s": 57.9,
        "wall_time_s": 21.8,
        "stop_reason": "coverage 0.952 >= 0.95",
        "mission_completed": completed,
        "events": [{"t_s": 30.0, "kind": "died", "who": robots[1], "detail": "exit -9"}],
        "coverage": {"t_s": [0.0, 30.0, 57.9], "fraction": [0.1, 0.6, 0.952]},
        "time_to_coverage_s": {"0.9": 48.0, "0.95": None},
        "per_robot": per_robot,
        "params": {"run": {"world": "area1", "max_sim_time_s": "inf"}, "score": {"coverage_targets": [0.9]}},
        "merges": {
            "data_exchanges": 1,
            "merge_attempts": 1,
            "successful_transformations": 1,
            "rejected": 1,
            "false_merges": 0,
            "stale_edges": 0,
            "undone": 0,
            "merge_error_m": 0.02,
            "merge_error_deg": 0.2,
            "merge_time_ms": 34.0,
            "edges": [
                {
                    "a": robots[0],
                    "b": robots[1],
                    "stamp": 46.9,
                    "error_m": 0.02,
                    "error_deg": 0.2,
                    "final_error_m": 0.03,
                    "final_error_deg": 0.1,
                }
            ],
            "events": [
                {"robot": robots[0], "stamp": 46.5, "kind": "exchange", "peer": robots[1], "reason": "x"},
                {"robot": robots[0], "stamp": 46.7, "kind": "rejected", "peer": robots[1], "reason": reason},
                {"robot": robots[0], "stamp": 46.9, "kind": "committed", "peer": robots[1], "reason": "edge"},
            ],
        },
        "clusters": {
            "final": [{"frame": robots[0], "members": list(robots), "digest": "40e3"}],
            "time_to_single_cluster_s": 47.0,
        },
        "exit_codes": {rid: 0 for rid in robots},
    }
    if replay:
        rep["replay"] = {"log": "mit-csail.clf"}
        per_robot[robots[0]]["relations"] = {
            "count": 10,
            "missing": 0,
            "trans_error_mean_m": 0.033,
            "trans_error_std_m": 0.03,
            "rot_error_mean_deg": 0.6,
            "rot_error_std_deg": 1.8,
        }
    return rep


FIGURES = {"timeline": PNG, "coverage": PNG, "position_error": PNG, "truth": PNG, "maps/r1": PNG}


def _section_ids(html: str) -> list[str]:
    return re.findall(r'<section id="([^"]+)"', html)


def _data(html: str) -> dict:
    blob = re.search(r'<script type="application/json" id="data">(.*?)</script>', html, re.S).group(1)
    return json.loads(blob)


def test_the_page_has_every_section_in_order_and_opens_with_the_result():
    html = run_page(report(), FIGURES)
    assert _section_ids(html) == list(SECTIONS)
    result = html[html.index('<section id="result"') : html.index('<section id="merges"')]
    assert "mission completed (coverage 0.952 &gt;= 0.95)" in result
    assert "48.0 s (0.80 min)" in result and "time to 95%</th><td>-" in result
    assert 'data-figure="coverage"' in result


def test_every_figure_is_inline_and_named():
    html = run_page(report(), FIGURES)
    data_uri = "data:image/png;base64," + base64.b64encode(PNG).decode()
    for name in FIGURES:
        assert f'data-figure="{name}"' in html
    assert html.count(data_uri) == len(FIGURES)
    assert "http://" not in html and "https://" not in html  # nothing to fetch


def test_robot_ids_and_reasons_are_escaped_in_the_text_and_the_data_block():
    html = run_page(report(robots=(HOSTILE_ROBOT, "r2"), reason=HOSTILE_REASON), FIGURES)
    assert HOSTILE_REASON not in html and HOSTILE_ROBOT not in html
    assert "&lt;/script&gt;&lt;script&gt;alert(1)" in html
    assert "r&lt;b&gt;1&lt;/b&gt;&amp;&quot;" in html
    assert html.count("</script>") == 1  # the data block's own end: nothing in it closes it early
    assert html.count("<script") == 1
    data = _data(html)
    assert data["merges"]["events"][1]["reason"] == HOSTILE_REASON  # the data survive intact
    assert data["robots"][0] == HOSTILE_ROBOT


def test_the_timeline_lists_merge_steps_and_run_events_in_time_order():
    html = run_page(report(), FIGURES)
    merges = html[html.index('<section id="merges"') : html.index('<section id="robots"')]
    died, exchange, committed = (
        merges.index(k) for k in ("<td>died</td>", "<td>exchange</td>", "<td>committed</td>")
    )
    assert died < exchange < committed


def test_a_mission_not_completed_says_so():
    html = run_page(report(completed=False), FIGURES)
    assert 'class="verdict bad">mission not completed' in html


def test_a_replay_shows_relation_errors_and_no_truth():
    figures = {k: v for k, v in FIGURES.items() if k not in ("coverage", "truth", "position_error")}
    html = run_page(report(replay=True), figures)
    assert _section_ids(html) == list(SECTIONS)
    assert "Relation errors" in html and "0.033" in html
    assert "a log replay: no floor plan" in html
    assert "final coverage" not in html and 'data-figure="coverage"' not in html
