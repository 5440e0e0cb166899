"""The bench folders' report.html, built from their report dicts (pure: no files)."""

import re

from orchestrator.bench.pages import THESIS_FIGURES, merge_pairs_page, slam_accuracy_page, thesis_page
from orchestrator.bench.thesis import summarize

PNG = b"\x89PNG\r\n\x1a\nnot-decoded-here"


def _sections(html: str) -> list[str]:
    return re.findall(r'<section id="([^"]+)"', html)


def _run(mode: str, mapping_time_min, out: str, **extra) -> dict:
    return {
        "exit": 0,
        "seed": 1,
        "mode": mode,
        "mapping_time_min": mapping_time_min,
        "data_exchanges": 2,
        "successful_transformations": 1,
        "false_merges": 0,
        "merge_time_ms": 30.0,
        "merge_error_m": 0.02,
        "out": out,
        **extra,
    }


def thesis_report(folder: str) -> dict:
    results = {
        area: {
            "single": [_run("single", 1.9, f"{folder}/runs/{area}-single-start1-s1", robot="Robot1")],
            "basic": [_run("basic", None, f"{folder}/runs/{area}-basic-s1")],
            "clustered": [_run("clustered", 0.93, f"{folder}/runs/{area}-clustered-s1")],
        }
        for area in ("area1", "area2")
    }
    return {"bench": "thesis", "runs": 1, "summary": summarize(results), "results": results}


def test_the_thesis_page_sets_our_figures_beside_the_thesis_and_links_every_run():
    folder = "/data/bench-thesis"
    html = thesis_page(thesis_report(folder), dict.fromkeys(THESIS_FIGURES, PNG), folder)
    assert _sections(html) == ["summary", "runs"]
    for name in THESIS_FIGURES:
        assert f'data-figure="{name}"' in html
    row = re.search(r"<tr><td>area2</td><td>single</td>.*?</tr>", html).group(0)
    assert "<td>1.90</td><td>34.31</td>" in row  # ours, then the thesis's Figure 5.9 value
    assert html.count('<a href="runs/') == 6 and '<a href="runs/area1-basic-s1/report.html">' in html


def pairs_report(reason: str) -> dict:
    proposal = {"error_px": 3.2, "error_deg": 0.4, "class": "right", "accepted": True, "reason": reason}
    return {
        "data": "halmstad",
        "tolerance": {"px": 10.0, "deg": 2.0},
        "near": {"px": 40.0, "deg": 5.0},
        "strategies": {
            "global": {
                "applicable": True,
                "successes": 1,
                "pairs": 1,
                "wrong_accepted": 0,
                "near_accepted": 0,
            }
            | {"gross_wrong_accepted": 0, "median_time_s": 0.2, "max_time_s": 0.3},
            "clustered": {"applicable": False, "reason": "needs a MeetingPrior"},
        },
        "pairs": [
            {
                "a": "E5_01",
                "b": "E5_02",
                "truth": {"mean_residual_px": 7.0},
                "proposals": {"global": proposal},
            }
        ],
    }


def test_the_merge_pairs_page_gives_each_pairs_verdict_and_escapes_reasons():
    html = merge_pairs_page(pairs_report("omega <0.98> & walls"), {"pair_errors": PNG})
    assert _sections(html) == ["strategies", "pairs"]
    verdict = re.search(r"<tr><td>0</td><td>E5_01 / E5_02</td>.*?</tr>", html).group(0)
    assert "<td>global</td><td>3.2</td><td>0.4</td><td>right</td><td>accepted</td>" in verdict
    assert "omega &lt;0.98&gt; &amp; walls" in verdict
    assert "not applicable" in html and 'data-figure="pair_errors"' in html


def test_the_slam_accuracy_page_shows_error_over_time_per_log():
    folder = "/data/bench-slam"
    figures = {"log": 1, "relations": 10, "trans_error_mean_m": 0.033, "trans_error_std_m": 0.03}
    figures |= {"rot_error_mean_deg": 0.6, "rot_error_std_deg": 1.9, "realtime_factor": 11.0}
    figures |= {"max_rss_mb": 200.0, "exit": 0, "run": f"{folder}/runs/mit-csail"}
    bag = figures | {"run": f"{folder}/runs/benchmark/intel", "cartographer": {"trans_error_mean_m": 0.0229}}
    report = {"logs": {"mit-csail": figures}, "benchmark": {"intel": bag}}
    html = slam_accuracy_page(report, {"errors/log mit-csail": PNG, "errors/benchmark intel": PNG}, folder)
    assert _sections(html) == ["accuracy", "errors"]
    assert 'data-figure="errors/log mit-csail"' in html and 'data-figure="errors/benchmark intel"' in html
    assert "<td>0.023</td>" in html  # Cartographer's figure beside ours
    assert '<a href="runs/benchmark/intel/report.html">' in html
