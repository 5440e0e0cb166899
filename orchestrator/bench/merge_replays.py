"""Merge accuracy on maps the agents built from real logs: a log replayed as two robots (two
contiguous halves, each in its own frame, ``clusterslam replay --robots 2 --mode single``),
then every strategy on the two final maps from no prior; and the SLAM benchmark's raw bags
replayed as K robots merging as they go (``run_benchmark_merges``).

Truth: T_r1_r2 from the reference trajectory: each half's map frame placed in the
reference frame by the best rigid fit of its final trajectory to its reference poses
(``ReplayTruth.map_placement``, reported as ``per_robot.<id>.T_world_map``), the placement
its map's content has; the start pose alone carries the odometry's and the early SLAM's
heading drift (11.5 deg on mit-csail's first half). Right: within the fleet's false-merge bound (0.25 m and
3 degrees, ``orchestrator.scoring.merges``) of the truth; the error is measured at the centre of
map b's known cells, where an alignment matters.

The benchmark's bags (``run_benchmark_merges``): each bag replayed as K = 2, 3, 4 robots
(``clusterslam replay BAG --relations FILE --robots K --mode global``, lockstep, the radio
reaching every robot: the segments were logged at different times), scored by the fleet's
own merge scoring (``orchestrator.scoring.merges``: every committed transform against the
truth at b's map origin) on the placements ``ReplayTruth.map_placements`` takes from the
authors' relations between the segments; the goal (issue 18): one cluster, 0 false merges,
every committed merge within ``goal_error_m`` and ``goal_error_deg``, every search and
verification under ``goal_decision_cpu_s`` of CPU.
"""

from __future__ import annotations

import io
import json
import math
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
from PIL import Image

from agent.core.align import STRATEGIES
from orchestrator.bench.datasets import LOGS, LogSpec
from orchestrator.bench.params import BenchmarkMergeParams
from orchestrator.bench.slam_accuracy import benchmark_logs, replay_params, replaying
from orchestrator.outputs import read_tum
from orchestrator.params import FleetParams
from orchestrator.replay_truth import cross_poses, merge_error, pair_truth
from orchestrator.run import run_fleet
from orchestrator.scoring.merges import is_false_merge
from orchestrator.scoring.relations import LookupParams, Relations, read_relations
from protocol.grid import GridGeometry
from protocol.se2 import compose, inverse, transform_points, wrap
from worldsim.rosmap import classify_pixels, parse_map_yaml

REPLAYED = ("mit-csail", "intel")


def read_ros_map(yaml_path: Path) -> tuple[np.ndarray, GridGeometry]:
    """A map folder's ``<id>.yaml`` + image as ROS int8 occupancy (100 occupied, 0 free,
    -1 unknown) with its geometry (rows bottom-up)."""
    meta = parse_map_yaml(yaml_path.read_text(), str(yaml_path))
    pixels = np.asarray(Image.open(yaml_path.parent / meta["image"]).convert("L"))
    occupied, free = classify_pixels(pixels, meta)
    occupancy = np.full(pixels.shape, -1, np.int8)
    occupancy[free], occupancy[occupied] = 0, 100
    occupancy = np.flipud(occupancy).copy()
    return occupancy, GridGeometry(meta["resolution"], meta["origin"][0], meta["origin"][1], *occupancy.shape)


def error_at(T_est, T_true, pivot_b) -> tuple[float, float]:
    """(m, rad): how far apart T_est and T_true put ``pivot_b`` (a point of map b), and the
    heading difference."""
    p = np.asarray(pivot_b, float)[None]
    d = transform_points(np.asarray(T_est, float), p)[0] - transform_points(np.asarray(T_true, float), p)[0]
    return float(np.hypot(*d)), abs(float(wrap(T_est[2] - T_true[2])))


def replay_pair(base: FleetParams, spec: LogSpec, data: Path, out: Path) -> dict:
    """Replay ``spec`` as two robots; their final maps and the true T_r1_r2."""
    run_fleet(
        replay_params(base, spec, data, robots=2), out, progress=io.StringIO(), summary_out=io.StringIO()
    )
    rep = json.loads((out / "report.json").read_text())
    T = {rid: rep["per_robot"][rid]["T_world_map"] for rid in ("r1", "r2")}
    if None in T.values() or not all((out / "maps" / f"{rid}.yaml").is_file() for rid in T):
        raise RuntimeError(f"replay of {spec.log} gave no maps or no truth (see {out})")
    return {
        "maps": [read_ros_map(out / "maps" / f"{rid}.yaml") for rid in ("r1", "r2")],
        "T_true": compose(inverse(np.asarray(T["r1"])), np.asarray(T["r2"])),
        "run": str(out),
    }


def run_merge_replays(base: FleetParams, data: Path, out: Path, strategies, log) -> dict:
    """Per replayed log and strategy: the proposal, its error, verdict and time."""
    results, seed = {}, base.run.seed
    for spec in (s for s in LOGS if s.name in REPLAYED):
        pair = replay_pair(base, spec, data, out / "runs" / f"{spec.name}-2r")
        (map_a, geom_a), (map_b, geom_b) = pair["maps"]
        rows, cols = np.nonzero(map_b >= 0)
        pivot_b = geom_b.center_of(rows, cols).mean(axis=0)
        entry = {"run": pair["run"], "truth": [float(v) for v in pair["T_true"]], "proposals": {}}
        for name in strategies:
            strategy = STRATEGIES[name]
            start, start_cpu = time.perf_counter(), time.process_time()
            try:
                d = strategy.propose(
                    map_a,
                    geom_a,
                    map_b,
                    geom_b,
                    None,
                    strategy.params_type(),
                    np.random.default_rng([seed, 7]),
                )
            except ValueError as e:
                entry["proposals"][name] = {"accepted": False, "right": False, "reason": str(e)}
                continue
            elapsed, cpu = time.perf_counter() - start, time.process_time() - start_cpu
            e_m, e_rad = error_at(d.T_a_b, pair["T_true"], pivot_b)
            right = not is_false_merge(e_m, e_rad, base.score)
            entry["proposals"][name] = {
                "accepted": bool(d.accepted),
                "right": right,
                "error_m": e_m,
                "error_deg": math.degrees(e_rad),
                "time_s": elapsed,
                "cpu_s": cpu,
                "reason": d.reason,
            }
            print(
                f"{spec.name} halves, {name}: {e_m:.2f} m {math.degrees(e_rad):.2f} deg, "
                f"{'accepted' if d.accepted else 'rejected'} ({d.reason}), {elapsed:.2f} s",
                file=log,
            )
        results[spec.name] = entry
    right_within = {"m": base.score.false_merge_m, "deg": base.score.false_merge_deg}
    return {"right_within": right_within, "logs": results}


def benchmark_merge_params(
    base: FleetParams, bag: Path, relations: Path, robots: int, params: BenchmarkMergeParams
) -> FleetParams:
    """``base`` replaying ``bag`` as ``robots`` robots merging in ``--mode global``."""
    fleet = replaying(
        base, robots, log=str(bag), relations=str(relations), reference="", poses_are_reference=False
    )
    fleet = replace(fleet, run=replace(fleet.run, replay=replace(fleet.run.replay, on_error=params.on_error)))
    meeting = replace(fleet.agent.meeting, mode="global")
    link = replace(fleet.world.link, radio_range_m=params.radio_range_m)
    return replace(
        fleet,
        agent=replace(fleet.agent, meeting=meeting),
        world=replace(fleet.world, link=link),
    )


def map_frame_estimates(rep: dict, run: Path) -> dict:
    """{robot: (log times [n] s, final poses [n, 3] in its map frame)} from a run folder."""
    found = {}
    for rid, p in rep["per_robot"].items():
        tum = run / "trajectories" / f"{rid}.tum"
        if p["T_world_map"] is not None and tum.is_file():
            t, poses_world = read_tum(tum)
            found[rid] = (t, compose(inverse(np.asarray(p["T_world_map"]))[None, :], poses_world))
    return found


def benchmark_merge_figures(rep: dict, run: Path, relations: Relations, params: BenchmarkMergeParams) -> dict:
    """The goal's figures of one K-robot run's report and folder: per committed merge its
    error at b's origin (the report's ``origin_error_*``, on ``ReplayTruth.map_placements``)
    and where the two maps meet, against the fit to the relations between the two segments
    (``replay_truth.pair_truth``, ``merge_error``), which the goal is judged on (and the
    report's false merges and views, since it judges them there too)."""
    merges, clusters = rep["merges"], rep["clusters"]
    estimates = map_frame_estimates(rep, run)
    truths = {
        pair: pair_truth(P_a, P_b)
        for pair, (P_a, P_b) in cross_poses(relations, estimates, LookupParams()).items()
    }
    committed = []
    for c in merges["edges"]:
        truth = truths.get((c["a"], c["b"]))
        at_overlap = as_committed = None
        if truth is not None:
            e_m, e_rad = merge_error(truth, c["T_a_b"])
            at_overlap = {"error_m": e_m, "error_deg": math.degrees(e_rad), "relations": truth.relations}
            at_overlap["truth_rmse_m"] = truth.rmse_m
            e_m, e_rad = merge_error(truth, c["T_a_b_committed"])
            as_committed = {"error_m": e_m, "error_deg": math.degrees(e_rad)}
        committed.append({**c, "at_overlap": at_overlap, "as_committed_at_overlap": as_committed})
    worst_m, worst_deg = _worst([c["at_overlap"] for c in committed])
    first_m, first_deg = _worst([c["as_committed_at_overlap"] for c in committed])
    standing_m, standing_deg = _worst([c["at_overlap"] for c in committed if c["standing"]])
    worst_origin_m = max((c["origin_error_m"] for c in committed), default=None)
    worst_origin_deg = max((c["origin_error_deg"] for c in committed), default=None)
    worst_cpu_s = None if merges["merge_time_max_ms"] is None else merges["merge_time_max_ms"] / 1e3
    one_cluster = len(clusters["final"]) == 1 and set(clusters["final"][0]["members"]) == set(rep["robots"])
    met = (
        one_cluster
        and merges["false_merges"] == 0
        and not clusters["false_views"]
        and worst_m is not None
        and worst_m <= params.goal_error_m
        and worst_deg <= params.goal_error_deg
        and worst_cpu_s is not None
        and worst_cpu_s < params.goal_decision_cpu_s
    )
    return {
        "clusters": len(clusters["final"]),
        "one_cluster": one_cluster,
        "time_to_single_cluster_s": clusters["time_to_single_cluster_s"],
        "committed": len(committed),
        "false_merges": merges["false_merges"],
        "false_views": len(clusters["false_views"]),
        "undone": sum(not c["standing"] for c in committed),
        "merge_error_max_m": worst_m,
        "merge_error_max_deg": worst_deg,
        "as_committed_error_max_m": first_m,
        "as_committed_error_max_deg": first_deg,
        "realignments": merges["realignments"],
        "standing_error_max_m": standing_m,
        "standing_error_max_deg": standing_deg,
        "origin_error_max_m": worst_origin_m,
        "origin_error_max_deg": worst_origin_deg,
        "merge_errors": committed,
        "decision_cpu_max_s": worst_cpu_s,
        "attempts": merges["merge_attempts"],
        "placements": {rid: p["T_world_map_from"] for rid, p in rep["per_robot"].items()},
        "goal_met": met,
    }


def _worst(errors: list) -> tuple[float | None, float | None]:
    """The largest error (m) and heading error (deg) of merges' ``at_overlap`` errors; None
    when there is none, or one has no truth."""
    if not errors or None in errors:
        return None, None
    return max(e["error_m"] for e in errors), max(e["error_deg"] for e in errors)


def run_benchmark_merges(base: FleetParams, params: BenchmarkMergeParams, out: Path, log) -> dict:
    """Per benchmark bag and K in ``params.robots``: the K-robot global-mode replay's figures."""
    results = {}
    for name, (bag, relations) in benchmark_logs(Path(params.folder)).items():
        for robots in params.robots:
            run = out / "runs" / f"{name}-{robots}r"
            code = run_fleet(
                benchmark_merge_params(base, bag, relations, robots, params),
                run,
                progress=io.StringIO(),
                summary_out=io.StringIO(),
            )
            rep = json.loads((run / "report.json").read_text())
            figures = {
                "exit": code,
                "run": str(run),
                **benchmark_merge_figures(rep, run, read_relations(relations), params),
            }
            results[f"{name}-{robots}r"] = {"log": name, "robots": robots, **figures}
            worst = f"{_fmt(figures['merge_error_max_m'], 3)} m {_fmt(figures['merge_error_max_deg'], 2)} deg"
            print(
                f"{name} as {robots} robots: {figures['clusters']} cluster(s), {figures['committed']} "
                f"merges, {figures['false_merges']} false, worst {worst}, slowest "
                f"{_fmt(figures['decision_cpu_max_s'], 2)} s",
                file=log,
            )
    goal = {"m": params.goal_error_m, "deg": params.goal_error_deg, "cpu_s": params.goal_decision_cpu_s}
    return {"goal": goal, "radio_range_m": params.radio_range_m, "runs": results}


def _fmt(x, digits):
    return "-" if x is None else f"{x:.{digits}f}"


def benchmark_markdown(report: dict) -> str:
    goal = report["goal"]
    lines = [
        "The SLAM benchmark's raw bags replayed as K robots, merging as they go "
        "(`clusterslam replay BAG --relations FILE --robots K --mode global`, lockstep, radio range "
        f"{report['radio_range_m']:g} m; goal: one cluster, 0 false merges, every merge within "
        f"{goal['m']} m and {goal['deg']} deg of the truth from the relations, every decision under "
        f"{goal['cpu_s']} s CPU):",
        "",
        "| log | K | clusters | merges (undone) | re-alignments | false "
        "| worst merge error where the maps meet (m, deg) | ... of the merges standing at the end "
        "| ... as first committed, before re-alignment "
        "| worst error at b's origin (m, deg) | slowest decision (CPU s) | goal |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in report["runs"].values():
        lines.append(
            f"| {r['log']} | {r['robots']} | {r['clusters']} | {r['committed']} ({r['undone']}) | "
            f"{r['realignments']} | {r['false_merges']} | "
            f"{_fmt(r['merge_error_max_m'], 3)}, {_fmt(r['merge_error_max_deg'], 2)} | "
            f"{_fmt(r['standing_error_max_m'], 3)}, {_fmt(r['standing_error_max_deg'], 2)} | "
            f"{_fmt(r['as_committed_error_max_m'], 3)}, {_fmt(r['as_committed_error_max_deg'], 2)} | "
            f"{_fmt(r['origin_error_max_m'], 3)}, {_fmt(r['origin_error_max_deg'], 2)} | "
            f"{_fmt(r['decision_cpu_max_s'], 2)} | {'met' if r['goal_met'] else 'not met'} |"
        )
    return "\n".join(lines) + "\n"


def markdown(report: dict) -> str:
    lines = [
        "Replays cut into two robots (their final maps, from no prior; right within "
        f"{report['right_within']['m']} m and {report['right_within']['deg']:g} deg):",
        "",
        "| log | strategy | error (m, deg) | verdict | right | time (s) |",
        "|---|---|---|---|---|---|",
    ]
    for name, entry in report["logs"].items():
        for strategy, p in entry["proposals"].items():
            err = f"{p['error_m']:.2f}, {p['error_deg']:.2f}" if "error_m" in p else "-"
            lines.append(
                f"| {name} | {strategy} | {err} | {'accepted' if p['accepted'] else 'rejected'} | "
                f"{'yes' if p['right'] else 'no'} | {p.get('time_s', 0.0):.2f} |"
            )
    return "\n".join(lines) + "\n"
