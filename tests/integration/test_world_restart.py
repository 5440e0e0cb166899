"""A world process killed and started again mid-run: the new world resumes where the old one
left off, the agents carry on through it, and a lockstep run of a seed repeats."""

import json
import re
import subprocess
from pathlib import Path

import numpy as np
import pytest

from orchestrator.run import EXIT_NOT_COMPLETED
from tests.integration.conftest import pid_alive
from tests.integration.test_fleet_failures import _ready_agents, _run_cmd, _start_run, _wait_for
from tests.integration.test_fleet_runtime import _ctl, _refused

pytestmark = pytest.mark.integration

RESTART_AT_S, MAX_SIM_S = 8.0, 20.0
STEP_BOUND_M = 0.1  # two ticks at the top speed (0.5 m/s, 0.1 s ticks)


def _tum(path: Path) -> np.ndarray:
    """[n, 3]: stamp, x, y of a TUM trajectory."""
    return np.array([[float(v) for v in line.split()[:3]] for line in path.read_text().splitlines()])


def _run_processes(out: Path) -> list[int]:
    """Live processes whose command line names ``out`` (every child of the run does)."""
    found = []
    for cmdline in Path("/proc").glob("[0-9]*/cmdline"):
        try:
            if str(out) in cmdline.read_bytes().replace(b"\0", b" ").decode(errors="replace"):
                found.append(int(cmdline.parent.name))
        except OSError:
            continue
    return found


def test_a_world_restarted_mid_run_resumes_and_the_run_repeats_for_a_seed(tmp_path):
    scenario = tmp_path / "chaos.json"
    scenario.write_text(json.dumps({"action": [{"at_s": RESTART_AT_S, "do": "restart", "robot": "world"}]}))
    runs = [tmp_path / f"run{k}" for k in range(2)]
    for out in runs:
        cmd = _run_cmd(out, "--lockstep", "--max-sim-time", f"{MAX_SIM_S:g}", "--chaos", str(scenario))
        proc = subprocess.run(cmd, capture_output=True, text=True, timeout=180)
        assert proc.returncode == EXIT_NOT_COMPLETED, proc.stderr[-2000:]  # the sim time limit
    out = runs[0]
    rep = json.loads((out / "report.json").read_text())
    assert rep["exit_codes"] == {"world": 0, "r1": 0, "r2": 0}, rep["exit_codes"]
    (restarted,) = [e for e in rep["events"] if e["kind"] == "world-restarted"]
    at_s = restarted["t_s"]
    assert RESTART_AT_S <= at_s < RESTART_AT_S + 5.0  # at the hold after its time
    assert rep["sim_time_s"] == pytest.approx(MAX_SIM_S)  # the clock went on past the restart
    resume = json.loads((out / "world-resume.1.json").read_text())
    assert resume["seq"] == round(at_s / 0.1) and resume["stamp_s"] == at_s
    assert "restart 1: resuming after tick" in (out / "logs" / "world.2.log").read_text()
    for rid in ("r1", "r2"):
        log = (out / "logs" / f"{rid}.log").read_text()
        assert log.count("a new world (epoch") == 1, log[-2000:]
        est, truth = (
            _tum(out / "trajectories" / f"{rid}.tum"),
            _tum(out / "trajectories" / f"{rid}.truth.tum"),
        )
        assert np.all(np.diff(truth[:, 0]) > 0) and truth[-1, 0] == pytest.approx(MAX_SIM_S)
        k = int(np.searchsorted(truth[:, 0], at_s + 1e-6))  # the new world's first tick
        assert truth[k - 1, 0] == pytest.approx(at_s) and truth[k, 0] == pytest.approx(at_s + 0.1)
        truth_steps = np.hypot(*np.diff(truth[:, 1:], axis=0).T)
        assert truth_steps.max() < STEP_BOUND_M, rid  # the new world put every robot where it was
        j = int(np.searchsorted(est[:, 0], at_s + 1e-6))
        assert est[j - 1, 0] == pytest.approx(at_s) and est[j, 0] == pytest.approx(at_s + 0.1)
        jump = np.hypot(*(est[j, 1:] - est[j - 1, 1:]))
        assert jump < STEP_BOUND_M and abs(jump - truth_steps[k - 1]) < 0.05, (rid, jump)
        assert rep["per_robot"][rid]["ate_rmse_m"] < 0.1, rep["per_robot"][rid]
    killed = int(re.search(r"SIGKILL \(pid (\d+)\)", restarted["detail"]).group(1))
    assert not any(pid_alive(pid) for pid in [killed, *rep["pids"].values()])
    assert not _run_processes(out)
    for rid in ("r1", "r2"):
        for name in (f"{rid}.tum", f"{rid}.truth.tum"):
            a, b = ((r / "trajectories" / name).read_bytes() for r in runs)
            assert a == b, name


def test_ctl_restarts_the_world_of_a_running_fleet(tmp_path, procs):
    out = tmp_path / "run"
    p = _start_run(procs, out, "--lockstep", "--lockstep-max-speed", "3", "--max-sim-time", "60")
    assert _wait_for(lambda: (out / "control.json").exists() and _ready_agents(out) == 2, 60)
    assert _refused(_ctl(out, "kill", "world"), "robot: only a restart takes the world, not a kill")
    taken = _ctl(out, "restart", "world")
    assert taken.returncode == 0 and "restart world: taken" in taken.stdout, taken
    _, stderr = p.communicate(timeout=180)
    assert p.returncode == EXIT_NOT_COMPLETED, stderr[-2000:]
    rep = json.loads((out / "report.json").read_text())
    assert [e["kind"] for e in rep["events"]].count("world-restarted") == 1
    assert rep["exit_codes"] == {"world": 0, "r1": 0, "r2": 0} and rep["sim_time_s"] == pytest.approx(60.0)
    assert all(not pid_alive(pid) for pid in rep["pids"].values())
