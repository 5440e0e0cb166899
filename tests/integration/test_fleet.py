"""The world and two agents as real processes on loopback, driven by `clusterslam run`."""

import json
import subprocess
import sys

import pytest

from orchestrator.run import EXIT_NOT_COMPLETED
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
