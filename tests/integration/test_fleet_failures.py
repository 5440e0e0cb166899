"""`clusterslam run` when things go wrong: Ctrl-C, a crashed agent, a killed orchestrator; and
lockstep determinism."""

import json
import os
import re
import select
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from orchestrator.run import EXIT_NOT_COMPLETED
from tests.integration.conftest import pid_alive

pytestmark = pytest.mark.integration


def _run_cmd(out: Path, *extra):
    return [
        sys.executable,
        "-m",
        "orchestrator.cli",
        "run",
        "--world",
        "area1",
        "--robots",
        "2",
        "--seed",
        "5",
        "--until-coverage",
        "1.0",
        "--out",
        str(out),
        *extra,
    ]


def _ready_agents(out: Path) -> int:
    return sum("ready" in log.read_text(errors="replace") for log in (out / "logs").glob("r*.log"))


def _start_run(procs, out: Path, *flags):
    """``clusterslam run`` with ``flags`` as a process of this test, its output piped."""
    return procs.start(*_run_cmd(out, *flags)[1:], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _wait_for(pred, timeout_s):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if pred():
            return True
        time.sleep(0.1)
    return False


def test_ctrl_c_stops_every_process_and_writes_the_report(tmp_path, procs):
    out = tmp_path / "run"
    p = _start_run(procs, out, "--lockstep", "--max-sim-time", "600")
    assert _wait_for(lambda: _ready_agents(out) == 2, 60), "agents never became ready"
    time.sleep(2.0)
    p.send_signal(signal.SIGINT)
    stdout, stderr = p.communicate(timeout=60)
    assert p.returncode == 130, stderr[-2000:]
    rep = json.loads((out / "report.json").read_text())
    assert rep["stop_reason"] == "interrupted"
    # a child SIGKILLed after its grace has its threads' stacks at the end of its log
    logs = {
        name: (out / "logs" / f"{name}.log").read_text(errors="replace")[-4000:] for name in rep["exit_codes"]
    }
    assert rep["exit_codes"] == {"world": 0, "r1": 0, "r2": 0}, logs
    assert len(rep["pids"]) == 3 and all(not pid_alive(pid) for pid in rep["pids"].values())


def _kill_r2_when_ready(out: Path) -> int:
    assert _wait_for(
        lambda: (out / "logs" / "r2.log").exists() and "ready" in (out / "logs" / "r2.log").read_text(), 60
    )
    victim = int(re.search(r"pid (\d+)", (out / "logs" / "r2.log").read_text()).group(1))
    time.sleep(1.0)
    os.kill(victim, signal.SIGKILL)  # a process this test's run started
    return victim


def _read_until(p, marker: bytes, timeout_s: float) -> bytes:
    """The run's stderr up to and including ``marker`` (at most ``timeout_s``), read from its
    pipe as it comes; the rest stays in the pipe for ``communicate``."""
    fd, seen, deadline = p.stderr.fileno(), b"", time.monotonic() + timeout_s
    while marker not in seen and time.monotonic() < deadline and p.poll() is None:
        ready, _, _ = select.select([fd], [], [], 0.5)
        if ready:
            seen += os.read(fd, 1 << 16)
    return seen


def _run_killing_r2(procs, out: Path, *flags, timeout_s: float):
    """A run with ``flags`` whose agent r2 this test kills with -9 once the run has started
    (its "ready:" line: a death before it is the run's failure to start, on a loaded machine
    too): (the run's process, r2's pid, the run's stderr)."""
    p = _start_run(procs, out, *flags)
    started = _read_until(p, b"\nready: world", 60)
    assert b"\nready: world" in started, started.decode(errors="replace")[-2000:]
    victim = _kill_r2_when_ready(out)
    _, stderr = p.communicate(timeout=timeout_s)
    return p, victim, started.decode(errors="replace") + stderr


def test_a_killed_agent_is_reported_and_the_run_goes_on(tmp_path, procs):
    out = tmp_path / "run"
    p, victim, stderr = _run_killing_r2(procs, out, "--lockstep", "--max-sim-time", "40", timeout_s=240)
    assert p.returncode == EXIT_NOT_COMPLETED, stderr[-2000:]  # the sim time limit came before full coverage
    assert re.search(
        rf"agent r2 \(pid {victim}\) killed by signal 9 \(SIGKILL\); log \S+r2.log; the run goes on", stderr
    )
    rep = json.loads((out / "report.json").read_text())
    assert rep["stop_reason"] == "sim time limit 40 s" and rep["mission_completed"] is False
    assert rep["exit_codes"] == {"world": 0, "r1": 0, "r2": -9}
    died = [e for e in rep["events"] if e["kind"] == "died"]
    assert len(died) == 1 and died[0]["who"] == "r2" and "signal 9" in died[0]["detail"]
    assert 0.0 <= died[0]["t_s"] < 40.0
    assert any(e["kind"] == "lost" and e["who"] == "r2" for e in rep["events"])
    assert rep["per_robot"]["r1"]["scans_processed"] >= 390  # r1 went on to the end
    assert len(rep["pids"]) == 3 and all(not pid_alive(pid) for pid in rep["pids"].values())


def test_with_on_crash_restart_a_killed_agent_comes_back_as_a_new_incarnation(tmp_path, procs):
    out = tmp_path / "run"
    p, victim, stderr = _run_killing_r2(
        procs, out, "--lockstep", "--max-sim-time", "40", "--on-crash", "restart", timeout_s=240
    )
    assert p.returncode == EXIT_NOT_COMPLETED, stderr[-2000:]
    assert re.search(rf"agent r2 \(pid {victim}\) killed by signal 9 .*; started it again", stderr)
    rep = json.loads((out / "report.json").read_text())
    died = [e for e in rep["events"] if e["kind"] == "died"]
    restarted = [e for e in rep["events"] if e["kind"] == "restarted"]
    assert [e["who"] for e in died] == ["r2"] and [e["who"] for e in restarted] == ["r2"]
    new_pid = rep["pids"]["r2"]
    assert new_pid != victim and f"pid {new_pid}" in restarted[0]["detail"]
    first, second = ((out / "logs" / name).read_text() for name in ("r2.log", "r2.2.log"))
    incarnations = [int(re.search(r"incarnation ([0-9a-f]+)", log).group(1), 16) for log in (first, second)]
    assert [i >> 24 for i in incarnations] == [1, 2]  # the orchestrator counts the starts
    assert rep["exit_codes"]["r2"] == 0 and rep["per_robot"]["r2"]["scans_processed"] > 50
    stamps = [float(line.split()[0]) for line in (out / "trajectories" / "r2.tum").read_text().splitlines()]
    assert stamps and stamps[0] >= died[0]["t_s"] - 1.0  # the new start's own trajectory
    # fresh odometry: the new start's odometry frame is where the robot stood at the restart
    # (it stands still without an agent), so its map frame is that frame
    T_world_odom, T_world_map = (np.array(rep["per_robot"]["r2"][k]) for k in ("T_world_odom", "T_world_map"))
    assert np.hypot(*(T_world_odom - T_world_map)[:2]) < 0.1, (T_world_odom, T_world_map)
    assert "odometry starts again" in (out / "logs" / "world.log").read_text()
    assert rep["per_robot"]["r2"]["odometry_ate_rmse_m"] < 0.5
    assert not pid_alive(victim) and all(not pid_alive(pid) for pid in rep["pids"].values())


def test_a_chaos_scenario_in_lockstep_gives_the_same_run_twice(tmp_path):
    """A kill at 10 s, link faults (a loss from the start, a cut, a partition), a spawn and a
    restart of the spawned robot: the orchestrator takes each at the world's hold after its
    time (the world waits for the spawned and the restarted agent), so both runs lose r2 at
    the same tick, the link faults hold the same ticks, r3 joins and restarts at the same
    ticks and r1's and r3's (new start's) trajectories are the same bytes."""
    scenario = tmp_path / "chaos.toml"
    scenario.write_text(
        '[[action]]\nat_s = 10.0\ndo = "kill"\nrobot = "r2"\n\n'
        '[[action]]\nat_s = 2.0\ndo = "cut"\nrobot = "r1"\npeer = "r2"\nfor_s = 3.0\n\n'
        '[[action]]\nat_s = 0.0\ndo = "loss"\nrobot = "r1"\npeer = "r2"\nloss = 0.2\n\n'
        '[[action]]\nat_s = 6.0\ndo = "partition"\nsides = "r1/r2,r3"\nfor_s = 2.0\n\n'
        '[[action]]\nat_s = 4.0\ndo = "spawn"\nrobot = "r3"\npose = [13.5, 9.0, 0.0]\n\n'
        '[[action]]\nat_s = 16.0\ndo = "restart"\nrobot = "r3"\n'
    )
    runs = []
    for k in range(2):
        out = tmp_path / f"run{k}"
        cmd = _run_cmd(out, "--lockstep", "--max-sim-time", "30", "--chaos", str(scenario))
        proc = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
        assert proc.returncode == EXIT_NOT_COMPLETED, proc.stderr[-2000:]
        runs.append(json.loads((out / "report.json").read_text()))
    for rep in runs:
        kinds = [(e["kind"], e["who"]) for e in rep["events"]]
        assert ("killed", "r2") in kinds and ("died", "r2") in kinds
        assert rep["params"]["run"]["chaos"] == str(scenario.resolve())
    killed = [[e["t_s"] for e in rep["events"] if e["kind"] == "killed"] for rep in runs]
    assert killed[0] == killed[1] and 10.0 <= killed[0][0] < 12.0  # the hold after 10 s
    faults = [
        [
            (e["kind"], e["who"], e["t_s"])
            for e in rep["events"]
            if e["kind"] in ("loss", "cut", "partition", "healed")
        ]
        for rep in runs
    ]
    assert faults[0] == faults[1], faults
    kinds = [(kind, who) for kind, who, _ in faults[0]]
    assert kinds == [
        ("loss", "r1/r2"),
        ("cut", "r1/r2"),
        ("healed", "r1/r2"),
        ("partition", "r1/r2,r3"),
        ("healed", "r1/r2,r3"),
    ]
    cut_at, cut_healed = faults[0][1][2], faults[0][2][2]
    assert 2.0 <= cut_at < 4.0 and cut_healed == pytest.approx(cut_at + 3.0)
    spawned = [[e["t_s"] for e in rep["events"] if e["kind"] == "spawned"] for rep in runs]
    assert spawned[0] == spawned[1] and 4.0 <= spawned[0][0] < 6.0
    restarted = [[e["t_s"] for e in rep["events"] if e["kind"] == "restarted"] for rep in runs]
    assert restarted[0] == restarted[1] and 16.0 <= restarted[0][0] < 18.0
    for rid, scans in (("r1", 290), ("r3", 110)):
        a, b = ((tmp_path / f"run{k}" / "trajectories" / f"{rid}.tum").read_bytes() for k in range(2))
        assert a == b and len(a.splitlines()) >= scans, rid
    bad = tmp_path / "bad.toml"
    for text, needle in (
        ('[[action]]\nat_s = 1\ndo = "kill"\nrobot = "r7"\n', "action[0].robot: 'r7'"),
        ('[[action]]\ndo = "spawn"\nrobot = "r3"\npose = [0, 0, 0]\n', "action[0].pose: (0, 0) is in a wall"),
    ):
        bad.write_text(text)
        proc = subprocess.run(
            _run_cmd(tmp_path / "no", "--chaos", str(bad)), capture_output=True, text=True, timeout=60
        )
        lines = proc.stderr.strip().splitlines()
        assert proc.returncode == 2 and len(lines) == 1 and needle in lines[0], proc.stderr
        assert not (tmp_path / "no").exists()


def test_ctl_kills_a_robot_of_a_running_fleet_and_refuses_a_stranger(tmp_path, procs):
    out = tmp_path / "run"
    p = _start_run(
        procs, out, "--lockstep", "--lockstep-max-speed", "3", "--max-sim-time", "40", "--on-crash", "restart"
    )
    assert _wait_for(lambda: (out / "control.json").exists() and _ready_agents(out) == 2, 60)

    def ctl(*args):
        # the answer may take a loaded machine's while: the test asks what is done, not how fast
        cmd = [sys.executable, "-m", "orchestrator.cli", "ctl", str(out), *args, "--timeout", "50"]
        return subprocess.run(cmd, capture_output=True, text=True, timeout=60)

    refused = ctl("kill", "r9")
    assert (
        refused.returncode == 2 and "refused: kill: robot: 'r9' is not a robot of this run" in refused.stderr
    )
    assert len(refused.stderr.strip().splitlines()) == 1, refused
    taken = ctl("kill", "r2")
    assert taken.returncode == 0 and "kill r2" in taken.stdout, taken
    _, stderr = p.communicate(timeout=240)
    assert p.returncode == EXIT_NOT_COMPLETED, stderr[-2000:]
    rep = json.loads((out / "report.json").read_text())
    kinds = [(e["kind"], e["who"]) for e in rep["events"]]
    assert ("killed", "r2") in kinds and ("died", "r2") in kinds and ("restarted", "r2") in kinds
    assert not (out / "control.json").exists()  # only while it runs
    assert ctl("kill", "r1").returncode == 2


def test_with_on_crash_stop_a_killed_agent_is_named_and_everything_stops(tmp_path, procs):
    out = tmp_path / "run"
    p, victim, stderr = _run_killing_r2(
        procs, out, "--speed", "1", "--max-sim-time", "600", "--on-crash", "stop", timeout_s=60
    )
    assert p.returncode == 1
    assert re.search(
        rf"error: agent r2 \(pid {victim}\) killed by signal 9 \(SIGKILL\); log \S+r2.log$", stderr.strip()
    ), stderr[-2000:]
    rep = json.loads((out / "report.json").read_text())
    assert rep["exit_codes"]["r2"] == -9
    assert rep["exit_codes"]["world"] == 0 and rep["exit_codes"]["r1"] == 0
    assert len(rep["pids"]) == 3 and all(not pid_alive(pid) for pid in rep["pids"].values())


def _children_of(pid: int) -> list[int]:
    """The pids whose parent is ``pid``, read from /proc."""
    kids = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().split(")")[-1].split()
        except OSError:
            continue
        if int(fields[1]) == pid:
            kids.append(int(stat.parent.name))
    return kids


def test_no_child_outlives_a_killed_orchestrator(tmp_path, procs):
    out = tmp_path / "run"
    p = procs.start(
        *_run_cmd(out, "--speed", "1", "--max-sim-time", "600")[1:],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    assert _wait_for(lambda: _ready_agents(out) == 2, 60), "agents never became ready"
    children = _children_of(p.pid)
    assert len(children) == 3, children  # the world and two agents
    try:
        p.kill()  # kill -9: the orchestrator gets no chance to stop its children
        p.wait(timeout=10)
        assert _wait_for(lambda: not any(pid_alive(c) for c in children), 10), [
            c for c in children if pid_alive(c)
        ]
    finally:
        for c in children:  # processes this test's run started
            if pid_alive(c):
                os.kill(c, signal.SIGKILL)


def test_a_bench_s_run_and_its_fleet_stop_when_the_bench_is_killed(tmp_path, procs):
    """A bench (here a small stand-in) starts its run with ``run_command`` and is killed with
    SIGKILL: the run gets SIGTERM from the kernel, stops its fleet in order and ends."""
    out = tmp_path / "run"
    bench = (
        "import subprocess, sys, time\n"
        "from orchestrator.processes import run_command\n"
        f"argv = run_command(*{_run_cmd(out, '--speed', '1', '--max-sim-time', '600')[4:]!r})\n"
        "run = subprocess.Popen(argv, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)\n"
        "print(run.pid, flush=True)\n"
        "time.sleep(600)\n"
    )
    p = procs.start("-c", bench, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    run_pid = int(p.stdout.readline())
    fleet = []
    try:
        assert _wait_for(lambda: _ready_agents(out) == 2, 60), "agents never became ready"
        fleet = [run_pid, *_children_of(run_pid)]
        assert len(fleet) == 4, fleet  # the run, its world and two agents
        p.kill()  # the bench dies without a word to its run
        p.wait(timeout=10)
        assert _wait_for(lambda: not any(pid_alive(c) for c in fleet), 60), [c for c in fleet if pid_alive(c)]
    finally:
        for c in fleet:  # processes this test's bench started
            if pid_alive(c):
                os.kill(c, signal.SIGKILL)


def test_a_run_whose_starter_is_already_gone_starts_nothing(tmp_path):
    """``--exit-with-parent=PID`` naming a process that is not the run's parent (its starter
    died before the run could ask the kernel to follow it): one line, exit 1, no fleet."""
    gone = subprocess.Popen([sys.executable, "-c", "pass"])
    gone.wait(timeout=30)  # a pid that has ended
    out = tmp_path / "run"
    proc = subprocess.run(
        [*_run_cmd(out, "--lockstep", "--max-sim-time", "5"), f"--exit-with-parent={gone.pid}"],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert proc.returncode == 1 and "the process that started it is gone" in proc.stderr, proc.stderr
    assert not (out / "logs").exists()


def test_lockstep_same_seed_same_run_merges_and_stop_included(tmp_path):
    """Two lockstep runs of a seed that end at the coverage target: the same stop tick, the
    same merges, and the same final trajectories and maps, byte for byte."""
    runs = []
    for k in range(2):
        out = tmp_path / f"run{k}"
        cmd = _run_cmd(
            out, "--lockstep", "--max-sim-time", "150", "--until-coverage", "0.95", "--mode", "clustered"
        )
        cmd[cmd.index("--seed") + 1] = "1"
        proc = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
        assert proc.returncode == 0, proc.stderr[-2000:]  # the coverage target: the mission completed
        runs.append(out)
    reps = [json.loads((r / "report.json").read_text()) for r in runs]
    assert reps[0]["merges"]["successful_transformations"] >= 1  # radio traffic was part of the run
    assert reps[0]["stop_reason"].startswith("coverage") and reps[0]["sim_time_s"] < 149.0
    for rep in reps:
        for measured in ("merge_time_ms", "merge_time_max_ms"):  # CPU times: measured, not simulated
            rep["merges"].pop(measured)
    for key in ("merges", "clusters", "coverage", "sim_time_s", "stop_reason"):
        assert reps[0][key] == reps[1][key], key
    for rid in ("r1", "r2"):
        a, b = ((r / "trajectories" / f"{rid}.tum").read_text() for r in runs)
        assert len(a.splitlines()) >= 500 and a == b
        assert (runs[0] / "maps" / f"{rid}.pgm").read_bytes() == (
            runs[1] / "maps" / f"{rid}.pgm"
        ).read_bytes()


def _planted_death_run(out: Path, at: str, sim_s: int) -> dict:
    """2 robots in lockstep, r2 planted to SIGKILL itself at ``at`` (agent.node.death_plant) in
    its first start and started again at the next hold (--on-crash restart)."""
    params = out.parent / f"{out.name}.plant.toml"
    params.write_text(f'[agent.node.death_plant]\nrobot = "r2"\nat = "{at}"\n')
    cmd = _run_cmd(
        out, "--lockstep", "--max-sim-time", str(sim_s), "--on-crash", "restart", "--params", str(params)
    )
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert proc.returncode == EXIT_NOT_COMPLETED, proc.stderr[-2000:]
    rep = json.loads((out / "report.json").read_text())
    assert f"planted death ({at}" in (out / "logs" / "r2.log").read_text()
    assert "planted death" not in (out / "logs" / "r2.2.log").read_text()  # the new start lives
    kinds = [(e["kind"], e["who"]) for e in rep["events"]]
    assert ("died", "r2") in kinds and ("restarted", "r2") in kinds
    assert rep["exit_codes"] == {"world": 0, "r1": 0, "r2": 0}
    assert rep["merges"]["false_merges"] == 0 and rep["clusters"]["false_views"] == []
    return rep


def test_a_death_mid_negotiation_repeats_for_a_seed_and_the_pair_merges_again(tmp_path):
    """r2 dies right after its first verdict, so r1 commits to a start that is gone; the new
    start is a new frame: r1 retires the edge, and the two merge again by a new meeting. Both
    runs lose and restart r2 at the same tick and end with the same trajectories."""
    reps = [_planted_death_run(tmp_path / f"run{k}", "negotiation", 80) for k in range(2)]
    for rep in reps:
        commits = [e for e in rep["merges"]["events"] if e["kind"] == "committed"]
        died = next(e["t_s"] for e in rep["events"] if e["kind"] == "died")
        # committed to the dead start (at the hold that finds it dead), then to the new one
        assert commits[0]["stamp"] < died + 1.0 < commits[-1]["stamp"]
        assert [c["members"] for c in rep["clusters"]["final"]] == [["r1", "r2"]]
    # the same events at the same ticks; two seen at one tick (the process's exit and its
    # liveliness token's loss) come in the order the orchestrator happens to notice them. A
    # liveliness change ('lost', 'back') is zenoh's news, stamped with the latest tick the
    # observer has when it arrives: the same change, within a tick (CI: 'back' at 18.0 in
    # one run, 18.1 in the other); every other event at the same tick
    tick_s = 0.1
    liveliness = ("lost", "back")
    r2_events = [sorted((e["t_s"], e["kind"]) for e in rep["events"] if e["who"] == "r2") for rep in reps]
    steps = [[e for e in events if e[1] not in liveliness] for events in r2_events]
    assert steps[0] == steps[1]
    seen = [[e for e in events if e[1] in liveliness] for events in r2_events]
    assert [k for _, k in seen[0]] == [k for _, k in seen[1]], seen
    assert all(abs(a - b) <= tick_s + 1e-6 for (a, _), (b, _) in zip(*seen, strict=True)), seen
    for rid in ("r1", "r2"):
        a, b = ((tmp_path / f"run{k}" / "trajectories" / f"{rid}.tum").read_bytes() for k in range(2))
        assert a == b and len(a.splitlines()) >= 400, rid


def test_a_death_mid_transfer_leaves_the_peer_a_part_and_the_new_start_merges(tmp_path):
    """r2 dies after 2 chunks of its first map bundle to r1: r1 holds part of a transfer whose
    sender is gone, goes on, and merges with r2's new start."""
    # 110 s: robots of two clusters steer clear of each other's claimed goals, so after the
    # refused first meeting this pair (seed 5) meets again only at 94 s (at 49 s without)
    rep = _planted_death_run(tmp_path / "run", "transfer", 110)
    died = next(e["t_s"] for e in rep["events"] if e["kind"] == "died")
    commits = [e for e in rep["merges"]["events"] if e["kind"] == "committed"]
    assert commits and all(c["stamp"] > died for c in commits)  # only with the new start
    assert [c["members"] for c in rep["clusters"]["final"]] == [["r1", "r2"]]
