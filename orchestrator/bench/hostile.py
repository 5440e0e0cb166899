"""``clusterslam bench hostile``: a clustered secure fleet under a hostile member (issue 17,
item 6).

Two seeded runs (``clusterslam run --secure``, each a child process, lockstep unless
``speed``, to ``sim_s`` whenever the robots are done exploring) of the same fleet of
``robots`` on ``world``, in one fleet whose roster holds one robot more, the attacker, who
runs no agent: the baseline, and the attacked run, in which the bench starts the attacker
process (``hostile_attacker``) once the run's hub is up and stops it by its pid (SIGTERM,
then SIGKILL) once the run is over. The attacker's stranger session holds no certificate;
its member session holds the attacker's and puts the campaign (``hostile_messages``). The
agents hear every frame that arrives (``agent.radio.passthrough``, as on real robots), so
the attacker's frames reach their meeting core; they then wait for no frame the world
counted, so two lockstep runs of a seed agree in their figures, not to the byte. Witness
sessions of the bench (each with a fleet certificate that may subscribe to the keys the
attacker may not put on) count the attacker's forbidden puts that arrive. From the runs' report.json:

- ``agent_crashes``: agents that died during the run or exited with an error; ``hangs``:
  agents that had to be killed at the stop, and runs that stalled or timed out;
- ``max_rss_mb`` (and per robot against the baseline's), ``scan_rate_vs_baseline``: scans
  processed per wall second, over the fleet, against the baseline's (the attacker's own CPU
  shares the machine); ``cpu_per_scan_vs_baseline``: the agents' own CPU per scan;
- ``unsigned_edges_joined``: edges without both ends' valid signatures that any robot's
  state held at its last status (``AgentStatus.unsigned_edges``);
- ``false_merges``: committed false merges and final views beyond the false-merge bound;
- ``bad_messages_counted``: the agents' bad messages and signature rejections, and the
  observer's bad messages.
"""

from __future__ import annotations

import datetime
import json
import subprocess
import sys
import threading
import time
from collections import Counter
from pathlib import Path

from orchestrator.bench.command import Bench
from orchestrator.bench.hostile_messages import Campaign, payload_digest, shots
from orchestrator.fleet_keys import init_fleet
from orchestrator.outputs import write_json
from orchestrator.params import write_bench_params
from orchestrator.processes import Child, python_module, run_command, stop_children
from protocol.chaos import CONTROL_FILE
from protocol.flags import Flag
from protocol.fleet import check_member_files
from protocol.keys import Keys
from protocol.net import open_session


def params_table(params) -> dict:
    """The runs' params file: the agents hear every frame that arrives, and a fleet done
    exploring goes on to the sim time limit (both runs last as long, the attack all of it)."""
    return {"agent": {"radio": {"passthrough": True}}, "run": {"settle_s": params.sim_s}}


POLL_S = 0.2  # wall s between looks at a run


def attacker_name(robots: int) -> str:
    return f"r{robots + 1}"


def forbidden_digests(campaign: Campaign, messages: int) -> frozenset:
    """The digests of the campaign's puts on keys the attacker may not put on."""
    return frozenset(payload_digest(s.payload) for s in shots(campaign, messages) if s.forbidden)


class Witnesses:
    """Sessions of fleet members that may subscribe to the keys the attacker may not put on:
    each robot (its sensor keys, the stop, the other robots' frames), the world (the
    commands, the control keys) and the orchestrator (statuses, maps, merge reports, link rows,
    the truth, the holds); they count the samples that are forbidden puts of the campaign."""

    def __init__(self, fleet: Path, endpoint: str, keys: Keys, robots: list[str], digests: frozenset):
        self.digests, self.arrived, self.lock = digests, Counter(), threading.Lock()
        now = datetime.datetime.now(datetime.timezone.utc)
        p = keys.prefix
        wanted = {
            "world": [keys.stop, *(keys.cmd(r) for r in robots)]
            + [f"{p}/control/{k}" for k in ("release", "link-fault", "spawn", "restart")],
            "orchestrator": [keys.truth, keys.hold]
            + [k(r) for r in robots for k in (keys.status, keys.map, keys.merges, keys.links)],
        }
        for r in robots:
            others = [o for o in robots if o != r]
            wanted[r] = [keys.scan(r), keys.odom(r), keys.peers(r), keys.links(r), keys.stop]
            wanted[r] += [keys.peer_to(o, r) for o in others] + [keys.beacon(o) for o in others]
        self.sessions, self.subs = [], []
        for name, subscribed in wanted.items():
            identity = check_member_files(fleet, name, now)
            s = open_session(listen=["tls/127.0.0.1:0"], connect=[endpoint], identity=identity)
            self.sessions.append(s)
            self.subs += [s.declare_subscriber(k, self._on_sample) for k in subscribed]

    def _on_sample(self, sample) -> None:
        if payload_digest(sample.payload.to_bytes()) in self.digests:
            with self.lock:
                self.arrived[str(sample.key_expr)] += 1

    def close(self) -> dict:
        for sub in self.subs:
            sub.undeclare()
        for s in self.sessions:
            s.close()
        with self.lock:
            return dict(self.arrived)


def _run_argv(params, fleet: Path, params_file: Path, out: Path) -> list[str]:
    return run_command(
        "--secure", "--fleet", str(fleet), "--robots", str(params.robots),
        "--world", params.world, "--seed", str(params.seed),
        *(["--speed", f"{params.speed:g}"] if params.speed else ["--lockstep"]), "--max-sim-time",
        f"{params.sim_s:g}", "--until-coverage", "1", "--params", str(params_file), "--out", str(out),
    )  # fmt: skip


def _wait_file(path: Path, run: subprocess.Popen, timeout_s: float) -> bool:
    deadline = time.monotonic() + timeout_s
    while not path.is_file() and run.poll() is None and time.monotonic() < deadline:
        time.sleep(POLL_S)
    return path.is_file()


def _attacker(params, fleet: Path, control: dict, until_tick: float, out: Path) -> Child:
    robots = [f"r{k}" for k in range(1, params.robots + 1)]
    argv = python_module(
        "orchestrator.bench.hostile_attacker", "--fleet", str(fleet), "--name", attacker_name(params.robots),
        "--run", control["run"], "--connect", control["endpoint"], "--robots", ",".join(robots),
        "--messages", str(params.messages), "--seed", str(params.seed), "--until-tick", f"{until_tick:g}",
        "--out", str(out / "attacker.json"),
    )  # fmt: skip
    return Child("attacker", argv, out / "logs" / "attacker.log")


def run_fleet(params, fleet: Path, out: Path, tick_s: float | None = None, log=sys.stderr) -> dict:
    """One run of the fleet to ``out`` (with the attacker, if the world's ``tick_s`` is given):
    its report.json, the wall s it took, whether it timed out, and the attack's record."""
    params_file = out.parent / "hostile.params.json"
    params_file.write_text(json.dumps(params_table(params)))
    robots = [f"r{k}" for k in range(1, params.robots + 1)]
    name = attacker_name(params.robots)
    # the forbidden puts hold no key, so no run id: their digests are made before the run
    digests = forbidden_digests(Campaign("any", name, tuple(robots), params.seed), params.messages)
    t0 = time.monotonic()
    run = subprocess.Popen(
        _run_argv(params, fleet, params_file, out),
        stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    attacker, witnesses, attack = None, None, {}
    try:
        if tick_s is not None and _wait_file(out / CONTROL_FILE, run, params.ready_timeout_s):
            control = json.loads((out / CONTROL_FILE).read_text())
            witnesses = Witnesses(fleet, control["endpoint"], Keys(control["run"]), robots, digests)
            until_tick = params.attack_share * params.sim_s / tick_s
            attacker = _attacker(params, fleet, control, until_tick, out)
            attacker.start()
            print(f"bench hostile: attacker pid {attacker.pid}, until tick {until_tick:g}", file=log)
        try:
            _, stderr = run.communicate(timeout=params.run_timeout_s)
            timed_out = False
        except subprocess.TimeoutExpired:
            run.kill()  # the run this bench started
            _, stderr = run.communicate()
            timed_out = True
    finally:
        if attacker is not None:
            stop_children([attacker], params.grace_s)
            path = out / "attacker.json"
            attack = json.loads(path.read_text()) if path.is_file() else {}
            attack["exit_code"] = attacker.exit_code
        if witnesses is not None:
            attack["forbidden_delivered"] = witnesses.close()
    wall_s = time.monotonic() - t0
    report = out / "report.json"
    if not report.is_file():
        print(f"bench hostile: no report in {out} (exit {run.returncode}): {stderr.strip()[-300:]}", file=log)
    return {
        "exit": run.returncode,
        "wall_s": wall_s,
        "timed_out": timed_out,
        "report": json.loads(report.read_text()) if report.is_file() else None,
        "attack": attack,
    }


def fleet_figures(result: dict, robots: list[str]) -> dict:
    """A run's figures (the module docstring) from ``run_fleet``'s result."""
    rep = result["report"]
    if rep is None:
        return {"agent_crashes": None, "hangs": 1 if result["timed_out"] else None}
    per_robot = {r: rep["per_robot"][r] for r in robots}
    codes = {r: rep["exit_codes"].get(r) for r in robots}
    died = {e["who"] for e in rep["events"] if e["kind"] == "died" and e["who"] in robots}
    killed_at_stop = {r for r, code in codes.items() if code is not None and code < 0}
    stalled = "no sim progress" in (rep.get("stop_reason") or "") or result["timed_out"]
    wall_s = rep["wall_time_s"]
    scans = sum(p["scans_processed"] for p in per_robot.values())
    return {
        "agent_crashes": len(died | {r for r, code in codes.items() if code is not None and code > 0}),
        "hangs": len(killed_at_stop - died) + int(stalled),
        "max_rss_mb": max(p["max_rss_mb"] or 0.0 for p in per_robot.values()),
        "rss_mb": {r: p["max_rss_mb"] for r, p in per_robot.items()},
        "scans_processed": scans,
        "scan_rate_per_s": scans / wall_s if wall_s else None,
        "cpu_ms_per_scan": 1e3 * sum(p["cpu_s"] or 0.0 for p in per_robot.values()) / max(1, scans),
        "wall_time_s": wall_s,
        "sim_time_s": rep["sim_time_s"],
        "unsigned_edges_joined": sum(p.get("unsigned_edges", 0) for p in per_robot.values()),
        "false_merges": rep["merges"]["false_merges"] + len(rep["clusters"].get("false_views", [])),
        "successful_transformations": rep["merges"]["successful_transformations"],
        "bad_messages_counted": sum(p["bad_messages"] + p["signature_rejections"] for p in per_robot.values())
        + rep.get("observer_bad_messages", 0),
        "signature_rejections": sum(p["signature_rejections"] for p in per_robot.values()),
        "final_clusters": [c["members"] for c in rep["clusters"]["final"]],
        "exit": result["exit"],
    }


def hostile_report(baseline: dict, attacked: dict, attack: dict) -> dict:
    """report.json: the attacked run's figures against the baseline's, and the attack's."""
    rss = {r: _ratio(mb, baseline.get("rss_mb", {}).get(r)) for r, mb in attacked.get("rss_mb", {}).items()}
    delivered = attack.get("forbidden_delivered", {})
    return {
        "messages_sent": attack.get("messages_sent", 0),
        "agent_crashes": attacked.get("agent_crashes"),
        "hangs": attacked.get("hangs"),
        "max_rss_mb": attacked.get("max_rss_mb"),
        "rss_vs_baseline": rss,
        "scan_rate_vs_baseline": _ratio(attacked.get("scan_rate_per_s"), baseline.get("scan_rate_per_s")),
        # the agents' own CPU per scan: what the attack costs them, whatever else loads the cores
        "cpu_per_scan_vs_baseline": _ratio(attacked.get("cpu_ms_per_scan"), baseline.get("cpu_ms_per_scan")),
        "unsigned_edges_joined": attacked.get("unsigned_edges_joined"),
        "false_merges": attacked.get("false_merges"),
        "bad_messages_counted": attacked.get("bad_messages_counted"),
        "stranger": {
            "received": attack.get("stranger_received"),
            "peers": attack.get("stranger_peers"),
            "query_replies": attack.get("stranger_query_replies"),
        },
        "forbidden_sent": attack.get("forbidden_sent", 0),
        "forbidden_delivered": sum(delivered.values()),
        "forbidden_delivered_by_key": delivered,
        "forbidden_query_replies": attack.get("forbidden_query_replies"),
        "per_attack": attack.get("per_attack", {}),
        "attack_wall_s": attack.get("attack_wall_s"),
        "attacked": attacked,
        "baseline": baseline,
    }


def _ratio(value, base):
    return value / base if value and base else None


GOALS = (  # (figure, the goal it meets, the test)
    ("agent_crashes", "0", lambda v: v == 0),
    ("hangs", "0", lambda v: v == 0),
    ("unsigned_edges_joined", "0", lambda v: v == 0),
    ("false_merges", "0", lambda v: v == 0),
    ("forbidden_delivered", "0", lambda v: v == 0),
    ("scan_rate_vs_baseline", ">= 0.95", lambda v: v is not None and v >= 0.95),
)


def markdown(rep: dict) -> str:
    lines = ["| figure | attacked | baseline | goal | met |", "|---|---|---|---|---|"]
    base = rep["baseline"]
    for key, goal, ok in GOALS:
        value = rep[key]
        lines.append(f"| {key} | {_fmt(value)} | {_fmt(base.get(key, '-'))} | {goal} | {_yes(ok(value))} |")
    worst = max((v for v in rep["rss_vs_baseline"].values() if v is not None), default=None)
    lines.append(
        f"| max_rss_mb | {_fmt(rep['max_rss_mb'])} | {_fmt(base.get('max_rss_mb'))} | <= 1.5 x per robot "
        f"(worst {_fmt(worst)} x) | {_yes(worst is not None and worst <= 1.5)} |"
    )
    stranger = rep["stranger"]
    lines.append(
        f"| stranger received / peers / replies | {stranger['received']} / {stranger['peers']} / "
        f"{stranger['query_replies']} | - | 0 / 0 / 0 | "
        f"{_yes(stranger['received'] == 0 and stranger['peers'] == 0 and stranger['query_replies'] == 0)} |"
    )
    clusters = [" ".join(c) for c in rep["attacked"].get("final_clusters", [])]
    base_clusters = [" ".join(c) for c in base.get("final_clusters", [])]
    lines.append(f"| final clusters | {' / '.join(clusters)} | {' / '.join(base_clusters)} | | |")
    keys = ("cpu_per_scan_vs_baseline", "messages_sent", "forbidden_sent", "forbidden_query_replies")
    for key in (*keys, "bad_messages_counted"):
        lines.append(f"| {key} | {_fmt(rep[key])} | {_fmt(base.get(key, '-'))} | | |")
    lines += ["", "| attack | puts |", "|---|---|"]
    lines += [f"| {name} | {n} |" for name, n in rep["per_attack"].items()]
    return "\n".join(lines) + "\n"


def _fmt(v) -> str:
    return f"{v:.3g}" if isinstance(v, float) else str(v)


def _yes(ok: bool) -> str:
    return "yes" if ok else "**no**"


def main_hostile(args, fleet, bench) -> int:
    params = bench.hostile
    out = args.out or Path("runs") / f"bench-hostile-{time.strftime('%Y%m%d-%H%M%S')}"
    out.mkdir(parents=True, exist_ok=True)
    write_bench_params(out / "params.toml", fleet, bench)
    robots = [f"r{k}" for k in range(1, params.robots + 1)]
    fleet_dir = out / "fleet"
    if not (fleet_dir / "fleet.toml").is_file():
        init_fleet(fleet_dir, [*robots, attacker_name(params.robots)])
    print(f"bench hostile: baseline, {params.robots} robots, seed {params.seed}", file=sys.stderr)
    base = run_fleet(params, fleet_dir, out / "baseline")
    baseline = fleet_figures(base, robots)
    print(f"bench hostile: attacked, {params.messages} messages", file=sys.stderr)
    hit = run_fleet(params, fleet_dir, out / "attacked", fleet.world.tick_s)
    rep = hostile_report(baseline, fleet_figures(hit, robots), hit["attack"])
    write_json(out / "report.json", {"bench": "hostile", **rep})
    md = markdown(rep)
    (out / "table.md").write_text(md)
    print(md)
    print(f"table.md and report.json in {out}", file=sys.stderr)
    return 0


BENCH = Bench(
    name="hostile",
    summary="a secure fleet under a hostile member and a stranger",
    description="A seeded lockstep secure fleet, then the same with an attacker process: a session "
    "without a certificate, and a roster member putting N generated messages of every protocol type "
    "and the known attacks: crashes, hangs, unsigned edges, false merges, memory and scan rate "
    "against the baseline (DIR/table.md, report.json).",
    flags=(
        Flag("--messages", "bench.hostile.messages", "puts of the campaign", metavar="N"),
        Flag("--seed", "bench.hostile.seed", "seed of the runs and of the campaign", metavar="S"),
        Flag(
            "--speed",
            "bench.hostile.speed",
            "run both fleets in real time at X times (default: lockstep)",
            metavar="X",
        ),
    ),
    main=main_hostile,
)
