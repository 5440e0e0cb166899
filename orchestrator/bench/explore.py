"""`clusterslam bench explore`: how exploration scales with the fleet (issue 20).

For each world, fleet size N, seed 1..K and exploration strategy (``agent.robot.explore.strategy``,
the first of ``bench.explore.strategies`` is the default one) a lockstep run (``clusterslam run``
in a child process, at most ``bench.explore.parallel_runs`` at once) and from its folder:

- ``time_to_90_s``, ``time_to_95_s``: sim time until the best map covers 90 % and 95 % of the
  truth's reachable free space (its coverage series); the mean over the seeds only when every
  seed reached it, else null (and the table says how many did): never a mean of the lucky ones;
- ``fleet_time_to_95_s``: the same for every robot's map together (the coverage series'
  ``fleet_fraction``), as if the fleet were one cluster: what exploration alone achieved,
  against which ``time_to_95_s`` shows what waiting for the merges cost;
- ``speedup``: ``time_to_95_s`` of 1 robot over that of N robots, both means over the seeds
  (null where either is);
- ``idle_robot_s``: robot-seconds in windows longer than ``idle_window_s`` in which a robot
  neither moved ``idle_still_m`` nor turned ``idle_still_rad`` (its truth trajectory, poses at
  scan times), before the run reached its coverage target (``run.until_coverage``; the run's
  end if it never did), summed over the robots, mean over the seeds; ``idle_robots``: how many
  robots of all the seeds' runs had such a window;
- ``distance_m_mean``: path length of the truth trajectory, mean over the robots and seeds;
- ``wall_s_mean``: wall time of a run (its processes' start to its report), mean over the seeds.
"""

from __future__ import annotations

import argparse
import json
import signal
import statistics
import sys
import time
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from orchestrator import plots
from orchestrator.bench.command import Bench
from orchestrator.bench.pages import explore_page
from orchestrator.bench.params import BenchParams, ExploreBenchParams
from orchestrator.outputs import read_tum, write_json
from orchestrator.params import FleetParams, write_bench_params, write_fleet_params
from orchestrator.processes import Child, run_command, stop_children
from orchestrator.run import EXIT_COMPLETED, EXIT_NOT_COMPLETED
from orchestrator.scoring.motion import idle_windows, path_length_m
from orchestrator.scoring.trajectory import time_to_fraction
from protocol.flags import Flag
from protocol.run import RUN_FLAGS, LogSource
from worldsim.floorplan import FloorPlanError, builtin_names, load_world, starts_for

TARGETS = {"time_to_90_s": 0.9, "time_to_95_s": 0.95}  # the figures' coverage fractions
FLEET_KEY = "fleet_time_to_95_s"  # TARGETS' 95 % of every robot's map together
REACHING = {"time_to_90_s": "runs_reaching_90", "time_to_95_s": "runs_reaching_95"}  # how many seeds did
SPEEDUP_KEY = "time_to_95_s"  # the speedup compares these
POLL_S = 0.5  # wall s between looks at the running runs


@dataclass(frozen=True)
class RunSpec:
    """One run of the bench: ``world`` as the run takes it (a name or a file), its plan's
    ``world_name``, the ``strategy``, ``robots`` and ``seed``."""

    world: str
    world_name: str
    strategy: str
    robots: int
    seed: int

    @property
    def name(self) -> str:
        return f"{self.world_name}-{self.strategy}-{self.robots}r-s{self.seed}"


def world_names(worlds: tuple[str, ...], robots: int) -> dict[str, str]:
    """{world as the runs take it (a file by its full path): its plan's name}; FloorPlanError
    (one line) for a world that does not load, has room for fewer than ``robots`` starts, or
    shares its name with another."""
    names = {}
    for world in worlds:
        plan = load_world(world)
        starts_for(plan, robots, np.random.default_rng(0))  # room for the largest fleet
        if plan.name in names.values():
            raise FloorPlanError(f"{world}: a second world named {plan.name!r}")
        names[world if world in builtin_names() else str(Path(world).resolve())] = plan.name
    return names


def run_specs(names: dict[str, str], bench: ExploreBenchParams) -> list[RunSpec]:
    """Every run, world by world and fleet size by fleet size, the strategies of one seed
    side by side (so a slow spell of the machine hits them alike)."""
    return [
        RunSpec(world, name, strategy, n, seed)
        for world, name in names.items()
        for n in bench.robots
        for seed in range(1, bench.runs + 1)
        for strategy in bench.strategies
    ]


def run_params(fleet: FleetParams, spec: RunSpec, bench: ExploreBenchParams) -> FleetParams:
    """``fleet`` as ``spec``'s lockstep run."""
    robot = fleet.agent.robot
    return replace(
        fleet,
        run=replace(
            fleet.run,
            world=spec.world,
            robots=spec.robots,
            seed=spec.seed,
            lockstep=True,
            max_sim_time_s=bench.max_sim_time_s,
            replay=LogSource(),
        ),
        agent=replace(
            fleet.agent, robot=replace(robot, explore=replace(robot.explore, strategy=spec.strategy))
        ),
    )


def run_figures(report: dict, truth: dict, bench: ExploreBenchParams, target: float) -> dict:
    """A run's figures from its report.json and its robots' truth trajectories ``truth``
    {robot: (t s [n], poses [n, 3])}; idle until the run reached ``target`` (or its end)."""
    t_s, fraction = report["coverage"]["t_s"], report["coverage"]["fraction"]
    reached_s = time_to_fraction(t_s, fraction, target)
    until_s = report["sim_time_s"] if reached_s is None else reached_s
    idle, distance = {}, {}
    for rid, (t, poses) in sorted(truth.items()):
        windows = idle_windows(
            t, poses, until_s, bench.idle_window_s, bench.idle_still_m, bench.idle_still_rad
        )
        if windows:
            idle[rid] = windows
        distance[rid] = path_length_m(poses)
    return {
        **{key: time_to_fraction(t_s, fraction, f) for key, f in TARGETS.items()},
        FLEET_KEY: time_to_fraction(t_s, report["coverage"]["fleet_fraction"], TARGETS["time_to_95_s"]),
        "target_s": reached_s,
        "idle_robot_s": sum(b - a for ws in idle.values() for a, b in ws),
        "idle_robots": len(idle),
        "idle_windows": idle,
        "distance_m": distance,
        "distance_m_mean": statistics.fmean(distance.values()) if distance else None,
        "sim_time_s": report["sim_time_s"],
        "stop_reason": report["stop_reason"],
    }


def _read_run(out: Path, bench: ExploreBenchParams, target: float) -> dict:
    report = json.loads((out / "report.json").read_text())
    truth = {
        rid: read_tum(out / "trajectories" / f"{rid}.truth.tum")
        for rid in report["per_robot"]
        if (out / "trajectories" / f"{rid}.truth.tum").is_file()
    }
    return run_figures(report, truth, bench, target)


def run_all(specs: list[RunSpec], fleet: FleetParams, bench: ExploreBenchParams, out: Path, log=sys.stderr):
    """Run ``specs`` as ``clusterslam run`` children, ``bench.parallel_runs`` at once; one row
    per run (its spec, exit code, wall time and ``run_figures``), in ``specs``' order."""
    waiting, running, rows = list(specs), {}, {}
    try:
        while waiting or running:
            while waiting and len(running) < bench.parallel_runs:
                spec = waiting.pop(0)
                params_file = out / "params" / f"{spec.name}.toml"
                params_file.parent.mkdir(parents=True, exist_ok=True)
                write_fleet_params(params_file, run_params(fleet, spec, bench))
                run_out = out / "runs" / spec.name
                child = Child(
                    spec.name,
                    run_command("--params", str(params_file), "--out", str(run_out)),
                    out / "logs" / f"{spec.name}.log",
                )
                child.start()
                running[spec] = (child, time.monotonic())
            time.sleep(POLL_S)
            for spec, (child, started) in list(running.items()):
                late = time.monotonic() - started > bench.run_timeout_s
                if child.poll() is None and not late:
                    continue
                stop_children([child], bench.stop_grace_s)
                del running[spec]
                rows[spec] = _row(
                    spec, child, time.monotonic() - started, out, bench, fleet.run.until_coverage
                ) | {"timed_out": late}
                print(_progress(rows[spec]), file=log)
    finally:
        stop_children([child for child, _ in running.values()], bench.stop_grace_s)
    return [rows[s] for s in specs]


def _row(spec: RunSpec, child: Child, wall_s: float, out: Path, bench, target: float) -> dict:
    run_out = out / "runs" / spec.name
    row = {
        "world": spec.world_name,
        "strategy": spec.strategy,
        "robots": spec.robots,
        "seed": spec.seed,
        "exit": child.exit_code,
        "wall_s": wall_s,
        "out": str(run_out),
    }
    if not (run_out / "report.json").is_file():
        return {**row, "error": child.last_lines()}
    return {**row, **_read_run(run_out, bench, target)}


def _progress(row: dict) -> str:
    what = f"{row['world']} {row['strategy']} {row['robots']} robots seed {row['seed']}"
    ended = f"exit {row['exit']}" + (", timed out" if row["timed_out"] else "")
    if "error" in row:
        return f"{what}: no report ({ended}): {row['error']}"
    return (
        f"{what}: 90 % {_fmt(row['time_to_90_s'])} s, 95 % {_fmt(row['time_to_95_s'])} s, idle "
        f"{row['idle_robot_s']:.1f} robot-s ({row['idle_robots']} robots), {row['wall_s']:.0f} s wall, "
        + ended
    )


def _mean_if_all(values):
    """The mean of ``values``, or None if any is None (or there are none)."""
    values = list(values)
    return None if not values or any(v is None for v in values) else statistics.fmean(values)


def failed(row: dict) -> bool:
    """A run that left no report, whose processes failed (exit 1) or that was stopped: its
    figures count for nothing."""
    return "error" in row or row["exit"] not in (EXIT_COMPLETED, EXIT_NOT_COMPLETED) or row["timed_out"]


def _figures_of(runs: list[dict]) -> dict:
    """The figures of one world, strategy and fleet size from its seeds' rows."""

    def each(key):  # a failed run's figure is None
        return [None if failed(r) else r[key] for r in runs]

    return {
        "runs": len(runs),
        "failed_runs": sum(failed(r) for r in runs),
        **{key: _mean_if_all(each(key)) for key in (*TARGETS, FLEET_KEY, "idle_robot_s")},
        **{REACHING[key]: sum(v is not None for v in each(key)) for key in TARGETS},
        f"{SPEEDUP_KEY}_per_seed": each(SPEEDUP_KEY),
        "idle_robots": sum(r["idle_robots"] for r in runs if not failed(r)),
        "distance_m_mean": _mean_if_all(each("distance_m_mean")),
        "wall_s_mean": statistics.fmean(r["wall_s"] for r in runs) if runs else None,
    }


def summarize(rows: list[dict], bench: ExploreBenchParams) -> dict:
    """``strategies.<name>.worlds.<world>.<N>`` figures (the module docstring) from the runs' rows."""
    summary: dict = {}
    for strategy in bench.strategies:
        worlds = summary.setdefault(strategy, {"worlds": {}})["worlds"]
        for world in dict.fromkeys(r["world"] for r in rows):
            sizes = {
                str(n): _figures_of(
                    [r for r in rows if (r["world"], r["strategy"], r["robots"]) == (world, strategy, n)]
                )
                for n in bench.robots
            }
            one = sizes.get("1", {}).get(SPEEDUP_KEY)
            for figures in sizes.values():
                t = figures[SPEEDUP_KEY]
                figures["speedup"] = None if one is None or t is None else one / t
            worlds[world] = sizes
    return summary


def _fmt(x, digits=1):
    return "-" if x is None else f"{x:.{digits}f}"


def _time_cell(figures: dict, key: str) -> str:
    if figures[key] is not None:
        return _fmt(figures[key])
    return f"not reached ({figures[REACHING[key]]} of {figures['runs']} runs did)"


def markdown(summary: dict) -> str:
    lines = []
    worlds = dict.fromkeys(w for s in summary.values() for w in s["worlds"])
    for world in worlds:
        lines += [
            f"### {world}",
            "",
            "| strategy | robots | runs | 90 % (sim s) | 95 % (sim s) | 95 %, all maps (sim s) | speedup "
            "| idle (robot-s) | idle robots | distance per robot (m) | wall per run (s) |",
            "|---|---|---|---|---|---|---|---|---|---|---|",
        ]
        for strategy, s in summary.items():
            for n, f in s["worlds"][world].items():
                failed = f" ({f['failed_runs']} failed)" if f["failed_runs"] else ""
                lines.append(
                    f"| {strategy} | {n} | {f['runs']}{failed} "
                    f"| {_time_cell(f, 'time_to_90_s')} | {_time_cell(f, 'time_to_95_s')} "
                    f"| {_fmt(f[FLEET_KEY])} | {_fmt(f['speedup'], 2)} | {_fmt(f['idle_robot_s'])} "
                    f"| {f['idle_robots']} "
                    f"| {_fmt(f['distance_m_mean'])} | {_fmt(f['wall_s_mean'], 0)} |"
                )
        lines.append("")
    lines += [
        "Times: means over the seeds, only where every seed reached the coverage ('all maps': every "
        "robot's map together, as if the fleet were one cluster); speedup: 95 % time "
        "of 1 robot over that of N (means over the seeds; '-' where either was not reached); idle: "
        "robot-seconds standing still (summed over the robots, mean over the seeds) before the run's "
        "coverage target; idle robots: over all the seeds' runs.",
    ]
    return "\n".join(lines) + "\n"


def speedup_series(summary: dict) -> dict[str, list[tuple[int, float | None]]]:
    """{'<strategy> <world>': [(N, speedup or None), ...]} for the chart."""
    return {
        f"{strategy} {world}": [(int(n), f["speedup"]) for n, f in sizes.items()]
        for strategy, s in summary.items()
        for world, sizes in s["worlds"].items()
    }


def main_explore(args, fleet: FleetParams, bench: BenchParams) -> int:
    params = bench.explore
    try:
        names = world_names(params.worlds, max(params.robots))
    except FloorPlanError as e:
        print(f"clusterslam bench explore: error: {e}", file=sys.stderr)
        return 2
    out = args.out or Path("runs") / f"bench-explore-{time.strftime('%Y%m%d-%H%M%S')}"
    out.mkdir(parents=True, exist_ok=True)
    write_bench_params(out / "params.toml", fleet, bench)
    # SIGTERM ends the bench as Ctrl-C does: run_all stops the runs it started (each in its
    # own session) before the bench exits
    old_handler = signal.signal(signal.SIGTERM, lambda *_: sys.exit(128 + signal.SIGTERM))
    try:
        rows = run_all(run_specs(names, params), fleet, params, out)
    finally:
        signal.signal(signal.SIGTERM, old_handler)
    summary = summarize(rows, params)
    md = markdown(summary)
    (out / "table.md").write_text(md)
    report = {
        "bench": "explore",
        "runs": params.runs,
        "default_strategy": params.strategies[0],
        "strategies": summary,
        "results": rows,
    }
    write_json(out / "report.json", report)
    chart = plots.speedup_chart(speedup_series(summary), fleet.report)
    (out / "speedup.png").write_bytes(chart)
    (out / "report.html").write_text(explore_page(report, chart, str(out)), encoding="utf-8")
    print(md)
    print(f"table.md, speedup.png, report.json and report.html in {out}", file=sys.stderr)
    return 1 if any(failed(r) for r in rows) else 0


def _fleet_sizes(text: str) -> tuple[int, ...]:
    """``--robots 1,2,4``: comma-separated fleet sizes of 1 or more."""
    try:
        sizes = tuple(int(part) for part in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected fleet sizes like 1,2,4,8, got {text!r}") from None
    if min(sizes) < 1:
        raise argparse.ArgumentTypeError(f"fleet sizes are 1 or more, got {text!r}")
    return sizes


BENCH = Bench(
    name="explore",
    summary="exploration against fleet size: time to 90 and 95 percent coverage, speedup, idle robots",
    description="Lockstep runs of each fleet size in each world, per exploration strategy, K seeds: sim "
    "time to 90 and 95 % coverage, the speedup over one robot, idle robot-seconds before the coverage "
    "target, distance driven per robot (DIR/table.md, speedup.png, report.json, report.html).",
    flags=(
        Flag("--robots", "bench.explore.robots", "fleet sizes", metavar="N,N,...", parse=_fleet_sizes),
        Flag(
            "--world",
            "bench.explore.worlds",
            "worlds: built-in names or floor-plan files",
            metavar="W",
            many=True,
        ),
        Flag("--runs", "bench.explore.runs", "seeds per world, fleet size and strategy", metavar="K"),
        Flag("--strategies", "bench.explore.strategies", "exploration strategies", metavar="NAME", many=True),
        Flag("--parallel", "bench.explore.parallel_runs", "runs at once", metavar="P"),
        Flag("--max-sim-time", "bench.explore.max_sim_time_s", "sim s a run may last", metavar="SEC"),
        RUN_FLAGS["--until-coverage"],
    ),
    main=main_explore,
)
