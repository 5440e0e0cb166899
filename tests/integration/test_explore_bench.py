"""`clusterslam bench explore` end to end: real runs (the world and agents as processes) of a
small two-room world, 1 and 2 robots at once, with the strategy that is not the default (the
params overlay reaches the runs; both strategies side by side: tests/orchestrator/bench)."""

import json
import subprocess
import sys

import pytest

from tests.harness.browser import open_offline

pytestmark = pytest.mark.integration

TWO_ROOMS = {
    "name": "two-rooms",
    "walls": [[0, 0, 10, 0], [10, 0, 10, 7], [10, 7, 0, 7], [0, 7, 0, 0], [5, 0, 5, 2.5], [5, 3.7, 5, 7]],
    "starts": [[2, 2, 0.3], [3, 5, -0.5]],
}


@pytest.fixture(scope="module")
def bench_folder(tmp_path_factory):
    folder = tmp_path_factory.mktemp("explore")
    world = folder / "two-rooms.json"
    world.write_text(json.dumps(TWO_ROOMS))
    out = folder / "bench"
    proc = subprocess.run(
        [sys.executable, "-m", "orchestrator.cli", "bench", "explore", "--world", str(world)]
        + ["--robots", "1,2", "--runs", "1", "--strategies", "avoid", "--parallel", "2"]
        + ["--max-sim-time", "60", "--out", str(out)],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    return out, proc


def test_the_report_has_the_figures_per_world_and_fleet_size(bench_folder):
    out, proc = bench_folder
    report = json.loads((out / "report.json").read_text())
    assert list(report["strategies"]) == ["avoid"] and report["default_strategy"] == "avoid"
    sizes = report["strategies"]["avoid"]["worlds"]["two-rooms"]
    assert list(sizes) == ["1", "2"]
    for figures in sizes.values():
        assert figures["runs"] == 1 and figures["failed_runs"] == 0
        assert 0 < figures["time_to_90_s"] <= figures["time_to_95_s"] <= 60.0
        assert figures["idle_robot_s"] >= 0.0 and figures["distance_m_mean"] > 0.5
    assert sizes["1"]["speedup"] == 1.0
    assert sizes["2"]["speedup"] == pytest.approx(sizes["1"]["time_to_95_s"] / sizes["2"]["time_to_95_s"])
    runs = {r["robots"]: r for r in report["results"]}
    assert set(runs) == {1, 2}
    for n, r in runs.items():
        run_params = (out / "runs" / f"two-rooms-avoid-{n}r-s1" / "params.toml").read_text()
        assert 'strategy = "avoid"' in run_params and f"robots = {n}\n" in run_params
        assert set(r["distance_m"]) == {f"r{k}" for k in range(1, n + 1)}
    assert "| avoid | 2 | 1 |" in (out / "table.md").read_text() and "| avoid | 1 | 1 |" in proc.stdout


def test_the_page_shows_the_speedup_chart(bench_folder):
    out, _ = bench_folder
    assert (out / "speedup.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    opened = open_offline(out / "report.html")
    assert opened.sections == ["summary", "runs"]
    assert [i["figure"] for i in opened.images] == ["speedup"]
    assert all(i["complete"] and i["width"] > 0 for i in opened.images)
    assert opened.requests == [] and opened.left_behind == set()
