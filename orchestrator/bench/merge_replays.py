"""Merge accuracy on maps the agents built from real logs: a log replayed as two robots (two
contiguous halves, each in its own frame, ``clusterslam replay --robots 2 --mode single``),
then every strategy on the two final maps from no prior.

Truth: T_r1_r2 from the reference trajectory: each half's map frame placed in the
reference frame by the best rigid fit of its final trajectory to its reference poses
(``ReplayTruth.map_placement``, reported as ``per_robot.<id>.T_world_map``), the placement
its map's content has; the start pose alone carries the odometry's and the early SLAM's
heading drift (11.5 deg on mit-csail's first half). Right: within the fleet's false-merge bound (0.25 m and
3 degrees, ``orchestrator.scoring.merges``) of the truth; the error is measured at the centre of
map b's known cells, where an alignment matters.
"""

from __future__ import annotations

import io
import json
import math
import time
from pathlib import Path

import numpy as np
from PIL import Image

from agent.core.align import STRATEGIES
from orchestrator.bench.datasets import LOGS, LogSpec
from orchestrator.bench.slam_accuracy import replay_params
from orchestrator.params import FleetParams
from orchestrator.run import run_fleet
from orchestrator.scoring.merges import is_false_merge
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
