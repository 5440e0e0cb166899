"""`clusterslam bench slam-accuracy`: the unchanged agent on real laser logs, scored by the
relation-based error of Kuemmerle et al. 2009 (``orchestrator.scoring.relations``).

Each log is replayed as one robot in lockstep through the real processes (``clusterslam
replay``); its run folder (report.json, maps, TUM trajectories with the log's timestamps and
the reference) lands in ``DIR/runs/<log>``. Relations: built from the reference trajectory,
neighbouring reference poses and loop-like revisits (see ``relations_from_reference``).
``realtime_factor`` = the log's duration / the replay's wall time, the final solve included
(above 1: faster than real time; the agent runs on one core, the replay process on another).
The error figures score the robot's final trajectory (its pose graph's last solution, as
Cartographer's evaluator scores its optimized trajectory); ``online_*`` its belief at each
scan's time.

``reference_inconsistency_*``: how far each reference pose moves when its scan is matched to
its neighbours' scans at their reference poses; ``reference_floor_*``: the relation error of
those re-matched poses against the same relations (``reference_check``): what a trajectory
whose every scan agrees with its neighbours' scans scores, an indicative floor of what
relations built from that reference can resolve. ``scan_check_*`` and
``reference_scan_check_*`` (``scan_check``): the estimate's and the reference's relation
errors against the neighbour relations re-measured from the scans alone by an ICP that
shares nothing with the SLAM, seeded by the reference and the odometry (never the
estimate); ``*_disagreeing``: relations missed by more than 0.1 m or 3 deg. Where the
reference is further from its scans than the estimate is, the relation error against it
measures the reference as much as the estimate.

The benchmark (``--benchmark DIR``, Kuemmerle et al. 2009): every ``NAME.bag`` or
``NAME.orig.bag`` with a ``NAME.relations`` in DIR, the raw log with its real odometry,
replayed as one robot in lockstep and scored on the authors' relations (``benchmark.<NAME>``
in the report, beside Cartographer's published figures, ``CARTOGRAPHER_TABLE_II``). A bad bag
message is skipped and counted (``benchmark_on_error``, ``skipped_messages``). The bag has no
reference, so its scan check is seeded by the odometry alone; ``odometry_scan_check_*`` is the
raw odometry against the same scan relations.
"""

from __future__ import annotations

import io
import json
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from orchestrator import plots
from orchestrator.bench.command import Bench
from orchestrator.bench.datasets import LOGS, LogSpec
from orchestrator.bench.pages import slam_accuracy_page
from orchestrator.bench.params import BenchParams, SlamAccuracyBenchParams
from orchestrator.outputs import read_tum, write_json
from orchestrator.params import REPLAY_DEFAULTS, FleetParams, write_bench_params
from orchestrator.run import run_fleet
from orchestrator.scoring.reference_check import reference_corrections, rematched_poses
from orchestrator.scoring.relations import (
    read_relations,
    relation_errors,
    relation_residuals,
    relations_from_reference,
)
from orchestrator.scoring.scan_check import SCAN_FIGURES, scan_check
from protocol.flags import Flag
from protocol.params import overlaid
from protocol.run import RUN_FLAGS
from worldsim.replay import load_replay_log

CARTOGRAPHER_TABLE_II = {  # Hess et al. 2016 (ICRA), Table II: on the benchmark's relations
    "intel": {
        "trans_error_mean_m": 0.0229,
        "trans_error_std_m": 0.0239,
        "rot_error_mean_deg": 0.453,
        "rot_error_std_deg": 1.335,
    },
    "mit-csail": {
        "trans_error_mean_m": 0.0319,
        "trans_error_std_m": 0.0363,
        "rot_error_mean_deg": 0.369,
        "rot_error_std_deg": 0.365,
    },
}


def replaying(base: FleetParams, robots: int, **source) -> FleetParams:
    """``base`` replaying the log ``source`` (``LogSource`` fields) as ``robots`` robots, as
    ``clusterslam replay`` does (lockstep, the whole log, no merging, the robots driven by the log)."""
    base = overlaid(base, REPLAY_DEFAULTS)
    replay = replace(base.run.replay, **source)
    return replace(base, run=replace(base.run, robots=robots, replay=replay))


def replay_params(base: FleetParams, spec: LogSpec, data: Path, robots: int) -> FleetParams:
    """``base`` replaying ``spec``'s log from ``data`` as ``robots`` robots."""
    return replaying(
        base,
        robots,
        log=str(data / spec.log),
        reference=spec.reference_path(data) or "",
        poses_are_reference=spec.poses_are_reference,
    )


def replay_figures(params: FleetParams, out: Path) -> tuple[dict, dict]:
    """Run the one-robot replay ``params`` into ``out``; its figures, and its robot's report."""
    code = run_fleet(params, out, progress=io.StringIO(), summary_out=io.StringIO())
    rep = json.loads((out / "report.json").read_text())
    robot = rep["per_robot"]["r1"]
    rel = robot.get("relations") or {}
    duration = rep["sim_time_s"]
    return {
        "exit": code,
        "odometry": rep["replay"]["source"],
        "scans": robot["scans_processed"],
        "log_duration_s": duration,
        "wall_time_s": rep["wall_time_s"],
        "agent_cpu_s": robot["cpu_s"],
        "max_rss_mb": robot["max_rss_mb"],
        "realtime_factor": duration / rep["wall_time_s"] if rep["wall_time_s"] else None,
        "relations": rel.get("count"),
        "relations_missing": rel.get("missing"),
        "trans_error_mean_m": rel.get("trans_error_mean_m"),
        "trans_error_std_m": rel.get("trans_error_std_m"),
        "rot_error_mean_deg": rel.get("rot_error_mean_deg"),
        "rot_error_std_deg": rel.get("rot_error_std_deg"),
        "estimate": robot.get("estimate"),
        "run": str(out),
    }, robot


def run_log(base: FleetParams, spec: LogSpec, data: Path, out: Path) -> dict:
    """Replay one log as one robot (lockstep) and read its figures from the run's report."""
    figures, robot = replay_figures(replay_params(base, spec, data, robots=1), out)
    online = robot.get("relations_online") or {}
    return {
        **figures,
        "online_trans_error_mean_m": online.get("trans_error_mean_m"),
        "online_trans_error_std_m": online.get("trans_error_std_m"),
        "online_rot_error_mean_deg": online.get("rot_error_mean_deg"),
        "goal_m": spec.goal_m,
    }


def benchmark_logs(folder: Path) -> dict[str, tuple[Path, Path]]:
    """{NAME: (bag, relations)} for every ``NAME.bag`` or ``NAME.orig.bag`` in ``folder``
    with a ``NAME.relations`` beside it (NAME.bag first where both are there)."""
    found = {}
    for bag in sorted(folder.glob("*.bag")):
        name = bag.name.removesuffix(".bag").removesuffix(".orig")
        relations = folder / f"{name}.relations"
        if relations.is_file():
            found.setdefault(name, (bag, relations))
    return found


def run_benchmark_log(
    base: FleetParams, bench: SlamAccuracyBenchParams, name: str, bag: Path, relations: Path, out: Path
) -> dict:
    """Replay the raw ``bag`` as one robot (lockstep), scored on the authors' ``relations``;
    its figures, the messages the replay skipped, its scan check (seeded by the odometry: a
    bag has no reference; None without an estimate) and Cartographer's figures (None: not
    published for ``name``)."""
    on_error = bench.benchmark_on_error
    params = replaying(
        base,
        1,
        log=str(bag),
        relations=str(relations),
        reference="",
        poses_are_reference=False,
        on_error=on_error,
    )
    figures, _ = replay_figures(params, out)
    log, _ = load_replay_log(str(bag), on_error=on_error, topics=params.run.replay.bag, params=params.world)
    figures.update(
        skipped_messages=log.skipped_lines,
        skip_reasons=list(log.errors),
        cartographer=CARTOGRAPHER_TABLE_II.get(name),
        scan_relations=None,
        **{
            f"{prefix}_{key}": None
            for prefix in ("scan_check", "odometry_scan_check")
            for key in SCAN_FIGURES
        },
    )
    tum = out / "trajectories" / "r1.tum"
    if tum.is_file() and log.n_scans >= 3:
        ranges = np.minimum(log.ranges, log.range_max[:, None])
        angles = log.angle_min[:, None] + log.angle_increment[:, None] * np.arange(ranges.shape[1])
        checked = scan_check(
            ranges, angles, log.t_s, log.odom_poses, log.odom_poses, *read_tum(tum), bench.scan_check
        )
        figures["scan_relations"] = checked["relations"]
        for who, prefix in (("estimate", "scan_check"), ("reference", "odometry_scan_check")):
            figures.update({f"{prefix}_{key}": checked[who][key] for key in SCAN_FIGURES})
    return figures


def reference_figures(
    base: FleetParams,
    bench: SlamAccuracyBenchParams,
    spec: LogSpec,
    data: Path,
    estimate: tuple[np.ndarray, np.ndarray] | None,
) -> dict:
    """Mean and median (m, deg) of ``reference_corrections`` over the log's reference poses,
    and the relation error of the re-matched poses (a pose that cannot be matched keeps its
    reference pose) against the relations built from the reference (None below 3 poses);
    and the ``scan_check`` of the reference and of ``estimate`` (times [n] s, poses [n, 3];
    None: a run that left no trajectory, no check)."""
    log, _ = load_replay_log(
        str(data / spec.log),
        reference=spec.reference_path(data),
        poses_are_reference=spec.poses_are_reference,
        params=base.world,
        rng=np.random.default_rng(base.run.seed),
    )
    ref = log.reference
    angles, range_max = log.fixed_geometry()
    ranges = np.minimum(log.ranges[ref.scan_index], range_max)
    rematched = rematched_poses(
        ranges, angles, ref.poses, bench.reference_check, base.agent.robot.slam.matching
    )
    step = reference_corrections(ref.poses, rematched)
    figures = {
        "reference_inconsistency_mean_m": float(np.nanmean(step[:, 0])),
        "reference_inconsistency_median_m": float(np.nanmedian(step[:, 0])),
        "reference_inconsistency_mean_deg": float(np.degrees(np.nanmean(step[:, 1]))),
        "reference_floor_trans_error_mean_m": None,
        "reference_floor_trans_error_std_m": None,
        "reference_floor_rot_error_mean_deg": None,
        "scan_relations": None,
        **{
            f"{prefix}_{key}": None
            for prefix in ("scan_check", "reference_scan_check")
            for key in SCAN_FIGURES
        },
    }
    if len(ref.poses) >= 3:
        floor = relation_errors(
            relations_from_reference(ref.t_s, ref.poses, base.score.relations),
            ref.t_s,
            np.where(np.isnan(rematched), ref.poses, rematched),
            base.score.lookup,
        )
        figures.update(
            reference_floor_trans_error_mean_m=floor.trans_error_mean_m,
            reference_floor_trans_error_std_m=floor.trans_error_std_m,
            reference_floor_rot_error_mean_deg=floor.rot_error_mean_deg,
        )
    if len(ref.poses) >= 3 and estimate is not None:
        checked = scan_check(
            ranges,
            angles,
            ref.t_s,
            ref.poses,
            log.odom_poses[ref.scan_index],
            *estimate,
            bench.scan_check,
        )
        figures["scan_relations"] = checked["relations"]
        for who, prefix in (("estimate", "scan_check"), ("reference", "reference_scan_check")):
            figures.update({f"{prefix}_{key}": checked[who][key] for key in SCAN_FIGURES})
    return figures


def error_series(run: Path, relations_file: Path | None, score) -> tuple | None:
    """(relation times, s since the trajectory's first pose; translation errors m; rotation
    errors deg) of the final trajectory ``run``/trajectories/r1.tum against
    ``relations_file``, or else against the relations built from the run's reference
    trajectory (r1.reference.tum); None without them."""
    tum, reference = run / "trajectories" / "r1.tum", run / "trajectories" / "r1.reference.tum"
    if not tum.is_file() or not (relations_file is not None or reference.is_file()):
        return None
    if relations_file is not None:
        relations = read_relations(relations_file)
    else:
        relations = relations_from_reference(*read_tum(reference), score.relations)
    t_s, poses = read_tum(tum)
    trans_m, rot_deg, covered = relation_residuals(relations, t_s, poses, score.lookup)
    return relations.t1_s[covered] - t_s[0], trans_m, rot_deg


def write_page(out: Path, report: dict, benchmark: dict, fleet: FleetParams) -> None:
    """``out``/report.html with each log's and bag's relation error over time."""
    figures = {}
    for kind, runs in (("log", report["logs"]), ("benchmark", report["benchmark"])):
        for name, r in runs.items():
            relations_file = benchmark[name][1] if kind == "benchmark" else None
            series = error_series(Path(r["run"]), relations_file, fleet.score)
            if series is not None:
                title = f"{kind} {name}: relation error of the final trajectory"
                figures[f"errors/{kind} {name}"] = plots.relation_error_chart(title, *series, fleet.report)
    (out / "report.html").write_text(slam_accuracy_page(report, figures, str(out)), encoding="utf-8")


def _fmt(x, digits=3):
    return "-" if x is None else f"{x:.{digits}f}"


def _benchmark_row(name: str, r: dict) -> str:
    published = r["cartographer"]
    cartographer = (
        "-"
        if published is None
        else f"{published['trans_error_mean_m']} +- {published['trans_error_std_m']} m, "
        f"{published['rot_error_mean_deg']} +- {published['rot_error_std_deg']} deg"
    )
    return (
        f"| {name} | {r['relations']} | "
        f"{_fmt(r['trans_error_mean_m'], 4)} +- {_fmt(r['trans_error_std_m'], 4)} | "
        f"{_fmt(r['rot_error_mean_deg'], 3)} +- {_fmt(r['rot_error_std_deg'], 3)} | {cartographer} | "
        f"{_fmt(r['realtime_factor'], 1)} | {_fmt(r['max_rss_mb'], 0)} | {r['skipped_messages']} | "
        f"{_fmt(r['scan_check_trans_error_mean_m'])} ({_fmt(r['scan_check_trans_error_median_m'])}) / "
        f"{_fmt(r['odometry_scan_check_trans_error_mean_m'])} "
        f"({_fmt(r['odometry_scan_check_trans_error_median_m'])}) |"
    )


def _print_figures(name: str, r: dict) -> None:
    print(
        f"{name}: {_fmt(r['trans_error_mean_m'])} +- {_fmt(r['trans_error_std_m'])} m, "
        f"{_fmt(r['rot_error_mean_deg'], 2)} +- {_fmt(r['rot_error_std_deg'], 2)} deg over "
        f"{r['relations']} relations; {r['scans']} scans, realtime x{_fmt(r['realtime_factor'], 2)}",
        file=sys.stderr,
    )


def main(args, fleet: FleetParams, params: BenchParams) -> int:
    bench = params.slam_accuracy
    data = Path(bench.data)
    specs = [] if bench.benchmark_only else [s for s in LOGS if s.name in bench.logs]
    missing = [str(data / s.log) for s in specs if not (data / s.log).is_file()]
    if missing:
        print(
            f"clusterslam bench slam-accuracy: error: no such log: {missing[0]} (point --data at a folder "
            f"laid out like ../shared/datasets)",
            file=sys.stderr,
        )
        return 2
    folder = Path(bench.benchmark)
    benchmark = benchmark_logs(folder) if folder.is_dir() else {}
    if not benchmark:
        problem = f"no benchmark bags: {folder} holds no NAME.bag or NAME.orig.bag with a NAME.relations"
        if not specs:
            print(f"clusterslam bench slam-accuracy: error: {problem}", file=sys.stderr)
            return 2
        print(f"clusterslam bench slam-accuracy: {problem}; going on without the benchmark", file=sys.stderr)
    out = args.out or Path("runs") / f"bench-slam-accuracy-{time.strftime('%Y%m%d-%H%M%S')}"
    out.mkdir(parents=True, exist_ok=True)
    write_bench_params(out / "params.toml", fleet, params)
    logs = {}
    for spec in specs:
        run = run_log(fleet, spec, data, out / "runs" / spec.name)
        tum = out / "runs" / spec.name / "trajectories" / "r1.tum"
        estimate = read_tum(tum) if tum.is_file() else None
        logs[spec.name] = {**run, **reference_figures(fleet, bench, spec, data, estimate)}
        _print_figures(spec.name, logs[spec.name])
    scored = {}
    for name, (bag, relations) in benchmark.items():
        scored[name] = run_benchmark_log(
            fleet, bench, name, bag, relations, out / "runs" / "benchmark" / name
        )
        _print_figures(f"benchmark {name}", scored[name])
    lines = []
    if logs:
        lines += [
            "| log | odometry | relations | trans. error (m) | rot. error (deg) | online trans. error (m) "
            "| goal (m) | realtime factor | reference self-inconsistency (m) | reference floor (m) "
            "| vs scan relations, estimate / reference: mean (median) m |",
            "|---|---|---|---|---|---|---|---|---|---|---|",
        ]
    for name, r in logs.items():
        odo = "synthetic" if "SYNTHESIZED" in r["odometry"] else "raw"
        lines.append(
            f"| {name} | {odo} | {r['relations']} | {_fmt(r['trans_error_mean_m'])} +- "
            f"{_fmt(r['trans_error_std_m'])} | {_fmt(r['rot_error_mean_deg'], 2)} +- "
            f"{_fmt(r['rot_error_std_deg'], 2)} | {_fmt(r['online_trans_error_mean_m'])} +- "
            f"{_fmt(r['online_trans_error_std_m'])} | {r['goal_m']} | {_fmt(r['realtime_factor'], 2)} | "
            f"{_fmt(r['reference_inconsistency_mean_m'])} | "
            f"{_fmt(r['reference_floor_trans_error_mean_m'])} | "
            f"{_fmt(r['scan_check_trans_error_mean_m'])} ({_fmt(r['scan_check_trans_error_median_m'])}) / "
            f"{_fmt(r['reference_scan_check_trans_error_mean_m'])} "
            f"({_fmt(r['reference_scan_check_trans_error_median_m'])}) |"
        )
    if scored:
        lines += [
            *([""] if logs else []),
            "| benchmark log (raw odometry, the authors' relations) | relations | trans. error (m) "
            "| rot. error (deg) | Cartographer (Hess et al. 2016, Table II) | realtime factor | max RSS (MB) "
            "| skipped messages | vs scan relations, estimate / odometry: mean (median) m |",
            "|---|---|---|---|---|---|---|---|---|",
            *(_benchmark_row(name, r) for name, r in scored.items()),
        ]
    table = "\n".join(lines) + "\n"
    print(table, end="")
    (out / "table.md").write_text(table)
    report = {
        "bench": "slam-accuracy",
        "seed": fleet.run.seed,
        "logs": logs,
        "benchmark": scored,
        "published_cartographer": CARTOGRAPHER_TABLE_II,
    }
    write_json(out / "report.json", report)
    write_page(out, report, benchmark, fleet)
    print(f"figures written to {out / 'report.json'}", file=sys.stderr)
    return 0 if all(r["exit"] == 0 for r in (*logs.values(), *scored.values())) else 1


BENCH = Bench(
    name="slam-accuracy",
    summary="the agent on the real laser logs, relation error",
    description="The agent on the real laser logs (mit-csail, intel, fr-campus), one robot each, lockstep: "
    "the relation-based error (Kuemmerle et al. 2009) of its final trajectory against each log's "
    "reference, beside what the reference itself resolves (its floor and the scan check); and on "
    "the SLAM benchmark's raw bags, scored on the authors' relations beside Cartographer's "
    "published figures.",
    flags=(
        Flag("--data", "bench.slam_accuracy.data", "the datasets folder", metavar="DIR"),
        Flag("--logs", "bench.slam_accuracy.logs", "only these logs", metavar="NAME", many=True),
        Flag(
            "--benchmark",
            "bench.slam_accuracy.benchmark",
            "the SLAM benchmark's folder: NAME.bag or NAME.orig.bag (raw logs) beside NAME.relations",
            metavar="DIR",
        ),
        Flag(
            "--benchmark-only",
            "bench.slam_accuracy.benchmark_only",
            "replay only the benchmark's bags",
            const=True,
        ),
        Flag(
            "--benchmark-on-error",
            "bench.slam_accuracy.benchmark_on_error",
            "a bad bag message stops the replay (fail) or is skipped and counted (skip)",
        ),
        RUN_FLAGS["--seed"],
    ),
    main=main,
)
