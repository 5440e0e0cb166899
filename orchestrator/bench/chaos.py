"""``clusterslam bench chaos``: the fleet under churn and faults, scenario by scenario.

Each scenario is a real run (``clusterslam run`` in a child process, its own seed) with a chaos
scenario file (``protocol.chaos``) or a fault the bench injects itself (the orchestrator's
``kill -9``). From each run's report.json and a scan of the processes it leaves:

- ``converged``: no two live robots that were in radio contact in the last 10 s of the run
  (the world's link table, loss at most 0.5) end holding different edges (``edges_digest``:
  their vetoes follow from the edges); ``all_agree``: every final cluster's live members
  report its one digest, whether in contact or not;
- ``time_to_converge_after_heal_s``: after the last link fault heals (its ``healed`` event),
  the sim time until every robot reports one digest (``clusters.agreed_since_s``);
- ``longest_disagreement_in_contact_s`` (and ``..._after_heal_s``, of the episodes that
  last past the heal): the longest time two robots in radio contact held different edges
  (``clusters.contact_disagreements``): how long anti-entropy takes once they can talk;
- a late joiner's ``joined`` (its final view holds every live robot, and every live robot
  reports it), ``time_to_join_s`` (from its spawn to its first committed merge) and
  ``time_to_converge_after_join_s`` (from its spawn until every robot reports one digest);
- ``false_merges_in_views``: robots whose final view puts their map frame beyond the
  false-merge bound (0.25 m, 3 deg) in their cluster's frame, plus committed false merges;
- ``false_merges_in_views`` counts a committed false merge only if it was not undone;
- ``longest_false_view_s``: the longest time a robot's view was false at any status of the run
  (``clusters.false_view_episodes``), e.g. a wrong edge until it is undone;
- ``vetoed_edges``: the most any robot's state vetoes (the cycle rule's and the undone);
- ``undone_edges``, ``undone_right_merges``: edges undone by their ends' rechecks after the
  commit, and how many of them were right merges (a loss);
- ``orphans``: processes of the run still alive 10 s after its orchestrator ended;
- ``max_rss_mb``: the largest agent;
- ``lost_committed_edges``: committed merges (not undone) of two robots that were both still
  the same incarnation and alive at the end, whose ends end in different clusters;
- ``mission_completed``: the best map reached 95 % coverage (the runs go on to their sim
  time limit, so that every fault happens and the fleet settles);
- ``kernel_dropped_fraction``: in a ``--netns`` run, the fraction of the robot pairs' packets
  the kernel dropped (report.json ``kernel``);
- ``world_restarts``: the world processes killed and started again (``world-restarted`` events).

``kill-mid-transfer`` and ``kill-mid-negotiation`` plant a death (``agent.node.death_plant``):
the agent SIGKILLs itself in the middle of its first map bundle's transfer, or right after its
first merge verdict, moments an outside kill cannot pick. ``world-restart`` kills the world
process and starts a new one that resumes (its exit code in report.json ``exit_codes.world``
is the new world's; the world is no robot, so the figures count robots only). ``wrong-merge``
plants a wrong merge (``agent.meeting.plant``, a params file the bench writes) to show that
the rechecks after the commit undo it; ``kernel-loss-30`` runs in a ``--netns`` namespace
where the kernel's nftables rules are the only radio loss.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

from orchestrator.bench.command import Bench
from orchestrator.bench.params import CHAOS_SCENARIOS
from orchestrator.outputs import write_json
from orchestrator.params import write_bench_params
from orchestrator.processes import run_command
from orchestrator.scoring.merges import edge_id_of
from protocol.flags import Flag

ORPHAN_WAIT_S = 10.0  # wall s the bench waits for a run's processes to end before counting orphans


@dataclass(frozen=True)
class Scenario:
    """A run of ``robots`` on ``world`` to ``max_sim_s`` (no coverage stop, so every fault
    happens and the fleet has SETTLE_S after the last one), with chaos ``actions``; at least
    MISSION_SIM_S, so that the mission can complete."""

    name: str
    description: str
    robots: int
    actions: tuple = ()  # chaos actions (dicts, as a scenario file has them)
    max_sim_s: float = 120.0
    pacing: tuple = ("--lockstep",)
    world: str = "area2"
    on_crash: str = "continue"
    joiner: str = ""  # the robot a spawn adds
    params: tuple = ()  # (section path, table) pairs of a params file for the run, e.g. a plant
    kill_orchestrator_after_s: float | None = None  # wall s after every agent is up
    run_flags: tuple = ()  # more flags of the run (e.g. a private network namespace)

    @property
    def sim_s(self) -> float:
        """How long the run goes: to ``max_sim_s``, and at least MISSION_SIM_S."""
        return max(self.max_sim_s, MISSION_SIM_S)


SETTLE_S = 60.0  # sim s every scenario runs on after its last fault
# sim s every scenario runs at least: 3 robots without faults cover 95 % of area2 in 100-130 s
MISSION_SIM_S = 180.0


def _churn(robots, every_s, down_s):
    return tuple(
        a
        for k, rid in enumerate(robots)
        for a in (
            {"at_s": every_s * (k + 1), "do": "kill", "robot": rid},
            {"at_s": every_s * (k + 1) + down_s, "do": "start", "robot": rid},
        )
    )


SCENARIOS = (
    Scenario(
        "kill",
        "3 robots; r3 killed at 20 s, the run goes on",
        3,
        ({"at_s": 20.0, "do": "kill", "robot": "r3"},),
        max_sim_s=20.0 + SETTLE_S,
    ),
    Scenario(
        "kill-mid-transfer",
        "3 robots; r2 SIGKILLs itself after sending 2 chunks of its first map bundle "
        "(agent.node.death_plant), the run goes on",
        3,
        max_sim_s=120.0,
        params=(("agent.node.death_plant", {"robot": "r2", "at": "transfer", "after_chunks": 2}),),
    ),
    Scenario(
        "kill-mid-negotiation",
        "3 robots; r2 SIGKILLs itself right after its first merge verdict (agent.node.death_plant) "
        "and is started again at the next hold (--on-crash restart)",
        3,
        max_sim_s=120.0,
        on_crash="restart",
        params=(("agent.node.death_plant", {"robot": "r2", "at": "negotiation"}),),
    ),
    Scenario(
        "kill-restart-20s",
        "3 robots; r2 killed at 15 s and started again at 30 s",
        3,
        ({"at_s": 15.0, "do": "kill", "robot": "r2"}, {"at_s": 30.0, "do": "start", "robot": "r2"}),
        max_sim_s=30.0 + SETTLE_S,
    ),
    Scenario(
        "restart-after-merge",
        "3 robots; r2 restarted under the same id at 60 s, after its first merges",
        3,
        ({"at_s": 60.0, "do": "restart", "robot": "r2"},),
        max_sim_s=60.0 + SETTLE_S,
    ),
    Scenario(
        "freeze-lockstep",
        "3 robots, lockstep; r2 frozen (SIGSTOP) at 20 s for 30 s",
        3,
        ({"at_s": 20.0, "do": "freeze", "robot": "r2", "for_s": 30.0},),
        max_sim_s=50.0 + SETTLE_S,
    ),
    Scenario(
        "freeze-realtime",
        "3 robots at twice real time; r2 frozen at 20 s for 30 s",
        3,
        ({"at_s": 20.0, "do": "freeze", "robot": "r2", "for_s": 30.0},),
        max_sim_s=50.0 + SETTLE_S,
        pacing=("--speed", "2"),
    ),
    Scenario(
        "orchestrator-kill",
        "3 robots; the orchestrator killed with -9 5 s after its fleet is up",
        3,
        kill_orchestrator_after_s=5.0,
    ),
    Scenario(
        "partition",
        "4 robots; a runtime partition r1,r2/r3,r4 at 20 s for 60 s, then healed",
        4,
        ({"at_s": 20.0, "do": "partition", "sides": "r1,r2/r3,r4", "for_s": 60.0},),
        max_sim_s=80.0 + SETTLE_S,
    ),
    Scenario(
        "late-joiner",
        "3 robots; r4 spawned at 40 s at r1's start (12, 9.5)",
        3,
        ({"at_s": 40.0, "do": "spawn", "robot": "r4", "pose": [12.0, 9.5, 0.0]},),
        max_sim_s=40.0 + SETTLE_S,
        joiner="r4",
    ),
    Scenario(
        "churn-10",
        "10 robots; r2, r4, r6, r8 killed at 20, 40, 60, 80 s, each started again 10 s later",
        10,
        _churn(("r2", "r4", "r6", "r8"), 20.0, 10.0),
        max_sim_s=90.0 + SETTLE_S,
    ),
    Scenario(
        "wrong-merge",
        "3 robots; r1-r2's first merge planted 1 m wrong (agent.meeting.plant) among the others' merges",
        3,
        max_sim_s=120.0,
        params=(("agent.meeting.plant", {"pair": "r1:r2", "offset_x_m": 1.0}),),
    ),
    Scenario(
        "kernel-loss-30",
        "4 robots in a private network namespace; the kernel drops 30 % of the packets of every "
        "robot pair (nftables), the only radio loss (--radio kernel); not byte-identical run to run",
        4,
        max_sim_s=SETTLE_S + 60.0,
        run_flags=("--netns", "--radio", "kernel", "--kernel-loss", "30", "--kernel-loss-from", "fixed"),
    ),
    Scenario(
        "world-restart",
        "3 robots; the world process killed at 40 s and started again, resuming where it was",
        3,
        ({"at_s": 40.0, "do": "restart", "robot": "world"},),
        max_sim_s=40.0 + SETTLE_S,
    ),
)


def _params_file(s: Scenario, folder: Path) -> Path | None:
    if not s.params:
        return None
    table: dict = {}
    for path, values in s.params:
        node = table
        for key in path.split("."):
            node = node.setdefault(key, {})
        node.update(values)
    path = folder / f"{s.name}.params.json"
    path.write_text(json.dumps(table, indent=1))
    return path


def _scenario_file(s: Scenario, folder: Path) -> Path | None:
    if not s.actions:
        return None
    path = folder / f"{s.name}.json"
    path.write_text(json.dumps({"action": list(s.actions)}, indent=1))
    return path


def _processes_of(out: Path) -> list[int]:
    """Pids of live processes whose command line names ``out`` (every child of the run gets
    its params file there)."""
    found = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit() or int(entry.name) == os.getpid():
            continue
        try:
            cmdline = (entry / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
        except OSError:
            continue
        if str(out) in cmdline:
            found.append(int(entry.name))
    return found


def _wait_gone(out: Path, timeout_s: float) -> list[int]:
    deadline = time.monotonic() + timeout_s
    while (left := _processes_of(out)) and time.monotonic() < deadline:
        time.sleep(0.2)
    return left


def _run(s: Scenario, seed: int, out: Path, folder: Path, log) -> dict:
    scenario_file, params_file = _scenario_file(s, folder), _params_file(s, folder)
    cmd = run_command(
        "--robots",
        str(s.robots),
        "--seed",
        str(seed),
        "--world",
        s.world,
        "--max-sim-time",
        f"{s.sim_s:g}",
        "--until-coverage",
        "1",
        "--on-crash",
        s.on_crash,
        *s.pacing,
        *(["--chaos", str(scenario_file)] if scenario_file else []),
        *(["--params", str(params_file)] if params_file else []),
        *s.run_flags,
        "--out",
        str(out),
    )
    t0 = time.monotonic()
    proc = subprocess.Popen(
        cmd, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True
    )
    if s.kill_orchestrator_after_s is not None:
        ready = _wait_ready(out, s.robots, 120.0)
        time.sleep(s.kill_orchestrator_after_s if ready else 0.0)
        proc.send_signal(signal.SIGKILL)  # the process this bench started
    try:
        _, stderr = proc.communicate(timeout=1800)
    except subprocess.TimeoutExpired:
        proc.kill()
        _, stderr = proc.communicate()
    wall_s = time.monotonic() - t0
    orphans = _wait_gone(out, ORPHAN_WAIT_S)
    for pid in orphans:  # counted; then ended, so the bench leaves nothing behind
        try:
            os.kill(pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
    row = {"seed": seed, "exit": proc.returncode, "wall_s": wall_s, "orphans": len(orphans)}
    report = out / "report.json"
    if not report.is_file():
        print(
            f"  {s.name} seed {seed}: no report (exit {proc.returncode}); {stderr.strip()[-200:]}", file=log
        )
        return row
    return {**row, **figures(json.loads(report.read_text()), s)}


def _wait_ready(out: Path, robots: int, timeout_s: float) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        logs = [out / "logs" / f"r{k}.log" for k in range(1, robots + 1)]
        if all(p.is_file() and "ready" in p.read_text(errors="replace") for p in logs):
            return True
        time.sleep(0.2)
    return False


def figures(rep: dict, s: Scenario) -> dict:
    """A scenario run's figures from its report (see the module docstring)."""
    live = {rid for rid, code in rep["exit_codes"].items() if rid != "world" and code == 0}
    final = rep["clusters"]["final"]
    all_agree = all(  # a view only dead robots hold does not count
        (set(c["members"]) & live) <= set(c["reported_by"]) for c in final if set(c["reported_by"]) & live
    )
    agreed = rep["clusters"].get("agreed_since_s")
    heals = [e["t_s"] for e in rep["events"] if e["kind"] == "healed"]
    changed = {}  # robot -> sim s of its last death or restart
    for e in rep["events"]:
        if e["kind"] in ("died", "restarted", "killed"):
            changed[e["who"]] = e["t_s"]
    cluster_of = {r: tuple(c["members"]) for c in final for r in c["reported_by"]}
    undone_ids = {_edge_id(e) for e in rep["merges"]["events"] if e["kind"] == "undone"}
    lost = 0
    for e in rep["merges"]["events"]:
        if e["kind"] != "committed" or _edge_id(e) in undone_ids:  # an undone edge is meant to split
            continue
        a, b = e["robot"], e["peer"]
        if a in live and b in live and max(changed.get(a, -1.0), changed.get(b, -1.0)) < e["stamp"]:
            lost += b not in cluster_of.get(a, (a,)) or a not in cluster_of.get(b, (b,))
    rss = [p["max_rss_mb"] for p in rep["per_robot"].values() if p.get("max_rss_mb")]
    undone = rep["merges"].get("undone_details", [])
    return {
        "converged": not rep["clusters"]["disagreeing_in_contact"],
        "all_agree": all_agree,
        "time_to_converge_after_heal_s": _wait(agreed, max(heals, default=None)),
        **_in_contact_figures(rep["clusters"].get("contact_disagreements", []), max(heals, default=None)),
        **(_joiner_figures(rep, s.joiner, live, agreed) if s.joiner else {}),
        # committed false merges that were not undone, and final views beyond the bound
        "false_merges_in_views": len(rep["clusters"].get("false_views", []))
        + max(0, rep["merges"]["false_merges"] - sum(u["was_false"] for u in undone)),
        "longest_false_view_s": max(
            (e["until_s"] - e["from_s"] for e in rep["clusters"].get("false_view_episodes", [])), default=0.0
        ),
        "undone_edges": len(undone),
        "undone_right_merges": rep["merges"].get("undone_right_merges", 0),
        "vetoed_edges": max((p.get("vetoed_edges", 0) for p in rep["per_robot"].values()), default=0),
        "max_rss_mb": max(rss, default=None),
        "lost_committed_edges": lost,
        "mission_completed": rep["time_to_coverage_s"].get("0.95") is not None,
        "sim_time_s": rep["sim_time_s"],
        "world_restarts": sum(e["kind"] == "world-restarted" for e in rep["events"]),
        "events": len(rep["events"]),
        "kernel_dropped_fraction": rep["kernel"]["dropped_fraction"] if "kernel" in rep else None,
    }


def _in_contact_figures(episodes: list, healed_s: float | None) -> dict:
    """The longest time two robots in radio contact held different edges, over the run and
    from the last heal on (how long anti-entropy takes once robots can talk)."""

    def longest(chosen):
        return max((e["until_s"] - e["from_s"] for e in chosen), default=0.0)

    return {
        "longest_disagreement_in_contact_s": longest(episodes),
        "longest_disagreement_in_contact_after_heal_s": None
        if healed_s is None
        else longest([e for e in episodes if e["until_s"] >= healed_s]),
    }


def _edge_id(merge_event: dict) -> str:
    """The edge a 'committed' or 'undone' merge event names ("" if none)."""
    return edge_id_of(merge_event.get("reason", "")) or ""


def _wait(agreed_s: float | None, since_s: float | None) -> float | None:
    """Sim s from ``since_s`` until every robot reported one digest (0 if they already did)."""
    return None if agreed_s is None or since_s is None else max(0.0, agreed_s - since_s)


def _joiner_figures(rep: dict, joiner: str, live: set, agreed: float | None) -> dict:
    spawned = next((e["t_s"] for e in rep["events"] if e["kind"] == "spawned" and e["who"] == joiner), None)
    commits = [
        e["stamp"]
        for e in rep["merges"]["events"]
        if e["kind"] == "committed" and joiner in (e["robot"], e["peer"])
    ]
    view = next((c for c in rep["clusters"]["final"] if joiner in c["reported_by"]), None)
    return {
        "joined": view is not None and live <= set(view["members"]) and live <= set(view["reported_by"]),
        "time_to_join_s": _wait(min(commits), spawned) if commits else None,
        "time_to_converge_after_join_s": _wait(agreed, spawned),
    }


def run_chaos(runs: int, out: Path, only: tuple[str, ...] = CHAOS_SCENARIOS, log=sys.stderr) -> dict:
    folder = out / "scenarios"
    folder.mkdir(parents=True, exist_ok=True)
    results = {}
    for s in SCENARIOS:
        if s.name not in only:
            continue
        rows = []
        for k in range(runs):
            print(f"bench chaos: {s.name}, seed {k + 1}", file=log)
            rows.append(_run(s, k + 1, out / "runs" / f"{s.name}-s{k + 1}", folder, log))
        results[s.name] = {"description": s.description, "runs": rows}
    return results


def _cell(rows, key, fmt="{:g}"):
    values = [r.get(key) for r in rows]
    if all(v is None for v in values):
        return "-"
    return " / ".join(
        "-" if v is None else (str(v).lower() if isinstance(v, bool) else fmt.format(v)) for v in values
    )


def markdown(results: dict) -> str:
    cols = [
        ("converged", "converged", "{}"),
        ("all_agree", "all agree", "{}"),
        ("time_to_converge_after_heal_s", "after heal (s)", "{:.1f}"),
        ("longest_disagreement_in_contact_s", "in contact, apart (s)", "{:.1f}"),
        ("longest_disagreement_in_contact_after_heal_s", "... after heal (s)", "{:.1f}"),
        ("joined", "joiner in", "{}"),
        ("time_to_join_s", "join (s)", "{:.1f}"),
        ("time_to_converge_after_join_s", "after join (s)", "{:.1f}"),
        ("false_merges_in_views", "false in views", "{}"),
        ("longest_false_view_s", "false view, longest (s)", "{:.1f}"),
        ("vetoed_edges", "vetoed", "{}"),
        ("undone_edges", "undone", "{}"),
        ("undone_right_merges", "right undone", "{}"),
        ("orphans", "orphans", "{}"),
        ("max_rss_mb", "max rss (MB)", "{:.0f}"),
        ("lost_committed_edges", "lost edges", "{}"),
        ("mission_completed", "mission", "{}"),
        ("kernel_dropped_fraction", "kernel drops", "{:.3f}"),
        ("world_restarts", "world restarts", "{}"),
        ("exit", "exit", "{}"),
    ]
    lines = [
        "| scenario | " + " | ".join(title for _, title, _ in cols) + " |",
        "|---|" + "---|" * len(cols),
    ]
    for name, r in results.items():
        lines.append(f"| {name} | " + " | ".join(_cell(r["runs"], key, fmt) for key, _, fmt in cols) + " |")
    lines.append("")
    lines.append("One value per seed.")
    return "\n".join(lines) + "\n"


def main_chaos(args, fleet, bench) -> int:
    out = args.out or Path("runs") / f"bench-chaos-{time.strftime('%Y%m%d-%H%M%S')}"
    out.mkdir(parents=True, exist_ok=True)
    write_bench_params(out / "params.toml", fleet, bench)
    results = run_chaos(bench.chaos.runs, out, bench.chaos.scenarios)
    md = markdown(results)
    (out / "tables.md").write_text(md)
    scenarios = {
        name: {key: [row.get(key) for row in r["runs"]] for key in r["runs"][0]}
        for name, r in results.items()
    }
    write_json(out / "report.json", {"bench": "chaos", "runs": bench.chaos.runs, "scenarios": scenarios})
    print(md)
    print(f"tables.md and report.json in {out}", file=sys.stderr)
    return 0


BENCH = Bench(
    name="chaos",
    summary="the fleet under churn and faults, scenario by scenario",
    description="Each scenario a real seeded run with faults at sim times (kills, restarts, freezes, "
    "partitions, the orchestrator's kill -9): convergence, false merges in views, vetoes, "
    "orphans, memory, lost edges and whether the mission completed (DIR/tables.md, report.json).",
    flags=(
        Flag("--runs", "bench.chaos.runs", "seeds per scenario", metavar="K"),
        Flag(
            "--scenarios",
            "bench.chaos.scenarios",
            "which scenarios (default: all)",
            metavar="NAME",
            many=True,
        ),
    ),
    main=main_chaos,
)
