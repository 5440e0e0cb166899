"""`clusterslam ctl` on a running fleet: radio faults in the world's link table, and a robot
that joins the running world."""

import json
import subprocess
import sys

import pytest

from orchestrator.run import EXIT_NOT_COMPLETED
from tests.integration.conftest import pid_alive
from tests.integration.test_fleet_failures import _ready_agents, _start_run, _wait_for

pytestmark = pytest.mark.integration


def _ctl(out, *args):
    cmd = [sys.executable, "-m", "orchestrator.cli", "ctl", str(out), *args]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=60)


def _refused(result, needle: str) -> bool:
    lines = result.stderr.strip().splitlines()
    return result.returncode == 2 and len(lines) == 1 and needle in lines[0]


def test_a_ctl_partition_keeps_the_sides_from_exchanging_maps_until_it_heals(tmp_path, procs):
    """Without faults r1 and r2 of this seed first exchange maps at 46.5 s; a 45 s partition
    taken before that holds it off until its heal, and they exchange after it."""
    out = tmp_path / "run"
    p = _start_run(
        procs, out, "--seed", "1", "--lockstep", "--lockstep-max-speed", "3", "--max-sim-time", "100"
    )
    assert _wait_for(lambda: (out / "control.json").exists() and _ready_agents(out) == 2, 60)
    taken = _ctl(out, "partition", "r1/r2", "--for", "45")
    assert taken.returncode == 0 and "partition r1/r2: taken" in taken.stdout, taken
    bad = {
        ("cut", "r1r2", "--for", "5"): "PAIR: expected a pair A:B, got 'r1r2'",
        ("cut", "r1:r2"): "for_s: a cut needs for_s > 0",
        ("loss", "r1:r2", "1.5"): "loss must be <= 1",
        ("loss", "r1:r2"): "P: a loss takes its fraction P",
        ("partition", "r1/r9", "--for", "5"): "refused: partition: sides: 'r9' is not a robot of this run",
    }
    for args, needle in bad.items():
        result = _ctl(out, *args)
        assert _refused(result, needle), (args, result)
    _, stderr = p.communicate(timeout=240)
    assert p.returncode == EXIT_NOT_COMPLETED, stderr[-2000:]
    rep = json.loads((out / "report.json").read_text())
    (partition,) = [e for e in rep["events"] if e["kind"] == "partition"]
    (healed,) = [e for e in rep["events"] if e["kind"] == "healed"]
    assert partition["who"] == healed["who"] == "r1/r2" and partition["t_s"] < 40.0
    assert healed["t_s"] == pytest.approx(partition["t_s"] + 45.0)
    exchanges = [e["stamp"] for e in rep["merges"]["events"] if e["kind"] == "exchange"]
    assert exchanges and min(exchanges) >= healed["t_s"], exchanges
    assert all(not pid_alive(pid) for pid in rep["pids"].values())


def test_a_ctl_spawn_adds_a_robot_whose_agent_maps_and_is_scored(tmp_path, procs):
    out = tmp_path / "run"
    assert _refused(_ctl(out, "spawn", "r3", "--at", "13.5,9,0"), "no fleet runs there")  # not yet
    p = _start_run(
        procs, out, "--seed", "1", "--lockstep", "--lockstep-max-speed", "3", "--max-sim-time", "60"
    )
    assert _wait_for(lambda: (out / "control.json").exists() and _ready_agents(out) == 2, 60)
    taken = _ctl(out, "spawn", "r3", "--at", "13.5,9,0")
    assert taken.returncode == 0 and "spawn r3: taken" in taken.stdout, taken
    assert _refused(_ctl(out, "spawn", "r4", "--at", "0,0,0"), "pose: (0, 0) is in a wall")
    assert _refused(_ctl(out, "spawn", "r4", "--at=-30,5,0"), "pose: (-30, 5) is outside area1")
    assert _refused(_ctl(out, "spawn", "r3", "--at", "5,9,0"), "robot: 'r3' is a robot of this run")
    assert _refused(_ctl(out, "spawn", "r4", "--at", "13.5,9"), "--at: expected 3 comma-separated")
    _, stderr = p.communicate(timeout=240)
    assert p.returncode == EXIT_NOT_COMPLETED, stderr[-2000:]
    rep = json.loads((out / "report.json").read_text())
    assert rep["robots"] == ["r1", "r2", "r3"] and rep["exit_codes"]["r3"] == 0
    (spawned,) = [e for e in rep["events"] if e["kind"] == "spawned"]
    assert spawned["who"] == "r3" and spawned["t_s"] < 30.0
    r3 = rep["per_robot"]["r3"]
    assert r3["scans_processed"] > 150 and r3["ate_rmse_m"] < 0.1, r3
    stamps = [float(line.split()[0]) for line in (out / "trajectories" / "r3.tum").read_text().splitlines()]
    assert stamps[0] >= spawned["t_s"]  # scored from its own start, in its own map frame
    assert (out / "maps" / "r3.png").is_file()
    assert all(not pid_alive(pid) for pid in rep["pids"].values())
