"""The world and two agents as real processes on loopback, driven by `clusterslam run`."""

import json
import subprocess
import sys

import pytest

from orchestrator.run import EXIT_NOT_COMPLETED
from orchestrator.run_page import SECTIONS
from tests.harness.browser import open_offline
from tests.integration.conftest import pid_alive

pytestmark = pytest.mark.integration


@pytest.fixture(scope="module")
def lockstep_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("run")
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "orchestrator.cli",
            "run",
            "--world",
            "area1",
            "--robots",
            "2",
            "--seed",
            "3",
            "--lockstep",
            "--max-sim-time",
            "60",
            "--until-coverage",
            "1.0",
            "--out",
            str(out),
        ],
        capture_output=True,
        text=True,
        timeout=600,
    )
    return proc, out


def test_run_exits_cleanly_and_writes_the_folder(lockstep_run):
    proc, out = lockstep_run
    assert proc.returncode == EXIT_NOT_COMPLETED, proc.stderr[-3000:]  # the 60 s limit came first
    rep = json.loads((out / "report.json").read_text())
    assert rep["exit_codes"] == {"world": 0, "r1": 0, "r2": 0}
    assert rep["robots"] == ["r1", "r2"]
    assert 59.0 <= rep["sim_time_s"] <= 61.0
    for rid in ("r1", "r2"):
        for suffix in (".png", ".pgm", ".yaml"):
            assert (out / "maps" / f"{rid}{suffix}").stat().st_size > 0
        tum = (out / "trajectories" / f"{rid}.tum").read_text().splitlines()
        truth = (out / "trajectories" / f"{rid}.truth.tum").read_text().splitlines()
        assert len(tum) == len(truth) >= 500  # 10 Hz for ~60 s
        assert all(len(line.split()) == 8 for line in tum[:50])
    assert (out / "truth.png").stat().st_size > 0


def test_no_process_remains(lockstep_run):
    proc, out = lockstep_run
    rep = json.loads((out / "report.json").read_text())
    pids = [p["pid"] for p in rep["per_robot"].values()]
    assert pids and all(not pid_alive(pid) for pid in pids)


def test_maps_grow_and_ate_stays_bounded(lockstep_run):
    proc, out = lockstep_run
    rep = json.loads((out / "report.json").read_text())
    frac = rep["coverage"]["fraction"]
    assert len(frac) >= 10
    assert frac[-1] > frac[0] + 0.1  # the robots mapped more of the building
    for rid, p in rep["per_robot"].items():
        assert p["scans_processed"] >= 550
        assert p["scans_dropped"] == 0  # lockstep drops nothing
        assert p["bad_messages"] == 0
        assert p["ate_rmse_m"] is not None and p["ate_rmse_m"] < 0.15, (rid, p)


def test_the_report_page_opens_offline_with_every_figure(lockstep_run, tmp_path):
    proc, out = lockstep_run
    shot = tmp_path / "report.png"
    opened = open_offline(out / "report.html", screenshot=shot)
    assert opened.sections == list(SECTIONS)
    figures = [i["figure"] for i in opened.images]
    maps = sorted(f"maps/{p.stem}" for p in (out / "maps").glob("*.png"))
    assert figures == ["coverage", "timeline", "position_error", *maps, "truth"]
    assert "maps/cluster-r1" in maps  # the merged map is on the page
    assert all(i["complete"] and i["width"] > 0 and i["height"] > 0 for i in opened.images), opened.images
    assert opened.data["robots"] == ["r1", "r2"]  # the inline data parse in the browser
    assert opened.requests == [] and opened.left_behind == set()
    assert shot.stat().st_size > 0
