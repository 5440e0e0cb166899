"""`clusterslam bench slam`: one agent's SLAM step in scans per CPU second on recorded scans,
and the world's sim seconds per wall second for several fleet sizes (prints the figures and
writes DIR/report.json)."""

from __future__ import annotations

import sys
import time

import numpy as np

from agent.core.robot import RobotParams, beam_angles, robot_init, robot_step
from agent.core.slam.step import slam_step
from orchestrator.bench.command import Bench
from orchestrator.bench.params import BenchParams, SlamBenchParams
from orchestrator.outputs import write_json
from orchestrator.params import FleetParams, write_bench_params
from protocol.flags import Flag
from protocol.run import RUN_FLAGS
from worldsim.bench import bench_world
from worldsim.floorplan import load_world
from worldsim.params import WorldParams
from worldsim.world import World


def record_scans(world: str, n_scans: int, seed: int, world_params: WorldParams, params: RobotParams):
    """Drive one robot with the real agent core in-process (no zenoh) and keep every scan."""
    plan = load_world(world)
    sim = World(plan, ["r1"], world_params, np.random.default_rng(seed))
    state, cmd, scans = robot_init(), (0.0, 0.0), []
    for _ in range(n_scans):
        out = sim.step({"r1": cmd})
        scan = out.scans["r1"]
        scans.append(scan)
        state, v, w = robot_step(state, scan, params)
        cmd = (v, w)
    return scans


def _best_cpu_s(fn, repeats: int) -> float:
    """Least CPU time (s) of ``repeats`` calls: the figure least disturbed by other load."""
    best = float("inf")
    for _ in range(repeats):
        c0 = time.process_time()
        fn()
        best = min(best, time.process_time() - c0)
    return best


def time_slam(scans, params: RobotParams, repeats: int) -> dict:
    """Replay recorded scans through the SLAM step alone and through the whole robot step."""
    angles = [beam_angles(s) for s in scans]
    final = {}

    def slam_only():
        state = None
        for s, a in zip(scans, angles, strict=True):
            state = slam_step(state, s.ranges, a, s.range_max, s.odom, params.slam)
        final["cells"] = int(np.prod(state.grid.geometry.shape))

    def whole_robot():
        state = robot_init()
        for s in scans:
            state, _, _ = robot_step(state, s, params)

    slam_cpu = _best_cpu_s(slam_only, repeats)
    robot_cpu = _best_cpu_s(whole_robot, repeats)
    return {
        "scans": len(scans),
        "beams": int(len(scans[0].ranges)),
        "slam_scans_per_cpu_s": len(scans) / slam_cpu,
        "slam_ms_per_scan": 1e3 * slam_cpu / len(scans),
        "robot_step_scans_per_cpu_s": len(scans) / robot_cpu,
        "robot_step_ms_per_scan": 1e3 * robot_cpu / len(scans),
        "map_cells": final["cells"],
    }


def bench_slam(fleet: FleetParams, bench: SlamBenchParams) -> dict:
    figures = {}
    seed, robot = fleet.run.seed, fleet.agent.robot
    for world in ("area1", "area2"):
        scans = record_scans(world, bench.scans, seed, fleet.world, robot)
        figures[world] = time_slam(scans, robot, bench.repeats)
        f = figures[world]
        print(
            f"slam {world}: {f['scans']} recorded scans of {f['beams']} beams: "
            f"{f['slam_scans_per_cpu_s']:.0f} scans per CPU second ({f['slam_ms_per_scan']:.2f} ms); "
            f"with exploration {f['robot_step_scans_per_cpu_s']:.0f} ({f['robot_step_ms_per_scan']:.2f} ms); "
            f"map {f['map_cells']} cells"
        )
    worlds = {}
    for n in bench.fleet_sizes:
        w = bench_world(n, bench.world_sim_s, seed, "area2", fleet.world)
        worlds[str(n)] = w
        print(
            f"world area2, {n:2d} robots: {w['sim_per_wall']:.1f} sim s per wall s "
            f"({w['ms_per_tick']:.2f} ms per tick)"
        )
    return {"bench": "slam", "slam": figures, "world_sim_per_wall": worlds}


def main(args, fleet: FleetParams, bench: BenchParams) -> int:
    t0 = time.monotonic()
    rep = bench_slam(fleet, bench.slam)
    rep["wall_time_s"] = time.monotonic() - t0
    if args.out is not None:
        args.out.mkdir(parents=True, exist_ok=True)
        write_json(args.out / "report.json", rep)
        write_bench_params(args.out / "params.toml", fleet, bench)
        print(f"figures written to {args.out / 'report.json'}", file=sys.stderr)
    return 0


BENCH = Bench(
    name="slam",
    summary="the SLAM step in scans per CPU second, and the world's speed",
    description=__doc__,
    flags=(
        Flag("--scans", "bench.slam.scans", "recorded scans to time the SLAM on", metavar="N"),
        Flag(
            "--world-sim-s",
            "bench.slam.world_sim_s",
            "sim seconds the world benchmark runs per fleet size",
            metavar="SEC",
        ),
        RUN_FLAGS["--seed"],
    ),
    main=main,
)
