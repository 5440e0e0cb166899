"""`clusterslam bench thesis` and `bench alpha`: the thesis's experiments (chapter 5) with real
fleets (the world and agents as processes, lockstep, so every run is reproducible).

Collective mapping time is the sim time until the best map (a cluster's maps together)
covers 95 % of the building's reachable free space. 'single' runs one robot alone from each
thesis start (Tables 5.2 and 5.5 list Robot1 and Robot2); 'basic' and 'clustered' run both.
"""

from __future__ import annotations

import io
import json
import statistics
import sys
import time
from dataclasses import replace
from pathlib import Path

from orchestrator import plots
from orchestrator.bench.command import Bench
from orchestrator.bench.pages import thesis_page
from orchestrator.bench.params import BenchParams
from orchestrator.outputs import write_json
from orchestrator.params import FleetParams, ReportParams, write_bench_params
from orchestrator.run import run_fleet
from orchestrator.scoring.trajectory import time_to_fraction
from protocol.flags import Flag
from protocol.run import RUN_FLAGS, LogSource
from worldsim.floorplan import load_world

THESIS_AREAS = ("area1", "area2")  # the thesis's two buildings
THESIS_MODES = ("single", "basic", "clustered")  # the merging modes the thesis compares
THESIS = {  # thesis Figures 5.9 and 5.10
    "area1": {"single": (16.05, None), "basic": (13.56, 0.61), "clustered": (11.45, 0.84)},
    "area2": {"single": (34.31, None), "basic": (23.90, 0.71), "clustered": (21.36, 0.86)},
}
ALPHAS = range(1, 11)  # thesis Table 5.1


def _world_from_start(area: str, start: int, folder: Path) -> str:
    """A floor-plan file of ``area`` whose only start is the thesis's start ``start``."""
    plan = load_world(area)
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / f"{area}-start{start + 1}.json"
    path.write_text(
        json.dumps(
            {
                "name": f"{area}-start{start + 1}",
                "walls": plan.walls.tolist(),
                "starts": [list(plan.starts[start])],
            }
        )
    )
    return str(path)


def _one_run(base: FleetParams, world: str, robots: int, mode: str, seed: int, out: Path, alpha=None) -> dict:
    """One lockstep run of ``base`` in ``world`` with ``robots`` robots merging by ``mode``."""
    meeting = replace(base.agent.meeting, mode=mode)
    if alpha is not None:
        meeting = replace(meeting, clustered=replace(meeting.clustered, alpha=alpha))
    params = replace(
        base,
        run=replace(base.run, world=world, robots=robots, seed=seed, lockstep=True, replay=LogSource()),
        agent=replace(base.agent, meeting=meeting),
    )
    code = run_fleet(params, out, progress=io.StringIO(), summary_out=io.StringIO())
    rep = json.loads((out / "report.json").read_text())
    t = time_to_fraction(rep["coverage"]["t_s"], rep["coverage"]["fraction"], base.run.until_coverage)
    m = rep["merges"]
    return {
        "exit": code,
        "seed": seed,
        "mode": mode,
        "mapping_time_min": None if t is None else t / 60.0,
        "data_exchanges": m["data_exchanges"],
        "successful_transformations": m["successful_transformations"],
        "false_merges": m["false_merges"],
        "merge_time_ms": m["merge_time_ms"],
        "merge_error_m": m["merge_error_m"],
        "out": str(out),
    }


def _mean(xs):
    xs = [x for x in xs if x is not None]
    return statistics.fmean(xs) if xs else None


def _fmt(x, digits=2):
    return "-" if x is None else f"{x:.{digits}f}"


def run_thesis(base: FleetParams, runs: int, out: Path, log=sys.stderr) -> dict:
    results: dict = {a: {m: [] for m in THESIS_MODES} for a in THESIS_AREAS}
    for area in THESIS_AREAS:
        for mode in THESIS_MODES:
            for k in range(runs):
                seed = k + 1
                if mode == "single":
                    for start in (0, 1):
                        world = _world_from_start(area, start, out / "worlds")
                        r = _one_run(
                            base,
                            world,
                            1,
                            mode,
                            seed,
                            out / "runs" / f"{area}-{mode}-start{start + 1}-s{seed}",
                        )
                        r["robot"] = f"Robot{start + 1}"
                        results[area][mode].append(r)
                        print(
                            f"{area} {mode} Robot{start + 1} seed {seed}: {_fmt(r['mapping_time_min'])} min",
                            file=log,
                        )
                else:
                    r = _one_run(base, area, 2, mode, seed, out / "runs" / f"{area}-{mode}-s{seed}")
                    results[area][mode].append(r)
                    print(
                        f"{area} {mode} seed {seed}: {_fmt(r['mapping_time_min'])} min, exchanges "
                        f"{r['data_exchanges']}, successes {r['successful_transformations']}, "
                        f"false {r['false_merges']}",
                        file=log,
                    )
    return results


def summarize(results: dict) -> dict:
    summary = {}
    for area, modes in results.items():
        summary[area] = {}
        for mode, rs in modes.items():
            ex = sum(r["data_exchanges"] for r in rs)
            ok = sum(r["successful_transformations"] for r in rs)
            summary[area][mode] = {
                "runs": len(rs),
                "mapping_time_min": _mean(r["mapping_time_min"] for r in rs),
                "unfinished_runs": sum(r["mapping_time_min"] is None for r in rs),
                "data_exchanges": _mean(r["data_exchanges"] for r in rs),
                "successful_transformations": _mean(r["successful_transformations"] for r in rs),
                "transformation_effectiveness": (ok / ex) if ex else None,
                "false_merges": sum(r["false_merges"] for r in rs),
                "merge_time_ms_median": _median(r["merge_time_ms"] for r in rs),
                "thesis_mapping_time_min": THESIS[area][mode][0],
                "thesis_transformation_effectiveness": THESIS[area][mode][1],
            }
    return summary


def _median(xs):
    xs = [x for x in xs if x is not None]
    return statistics.median(xs) if xs else None


def markdown(results: dict, summary: dict) -> str:
    lines = []
    n = {"area1": ("5.2", "5.3", "5.4"), "area2": ("5.5", "5.6", "5.7")}
    for area in THESIS_AREAS:
        t_single, t_basic, t_clustered = n[area]
        lines += [
            f"### {area}: single robot mapping time (as thesis Table {t_single})",
            "",
            "| run | robot | mapping time (min) |",
            "|---|---|---|",
        ]
        for r in results[area]["single"]:
            lines.append(f"| seed {r['seed']} | {r['robot']} | {_fmt(r['mapping_time_min'])} |")
        lines += [f"| average | | {_fmt(summary[area]['single']['mapping_time_min'])} |", ""]
        for mode, table in (("basic", t_basic), ("clustered", t_clustered)):
            lines += [
                f"### {area}: {mode} (as thesis Table {table})",
                "",
                "| run | data exchanges | successful transformations | false merges "
                "| collective mapping time (min) |",
                "|---|---|---|---|---|",
            ]
            for r in results[area][mode]:
                lines.append(
                    f"| seed {r['seed']} | {r['data_exchanges']} | {r['successful_transformations']} | "
                    f"{r['false_merges']} | {_fmt(r['mapping_time_min'])} |"
                )
            s = summary[area][mode]
            lines += [
                f"| average | {_fmt(s['data_exchanges'], 1)} | {_fmt(s['successful_transformations'], 1)} | "
                f"{s['false_merges']} (total) | {_fmt(s['mapping_time_min'])} |",
                "",
            ]
    lines += [
        "### Summary (as thesis Figures 5.9 and 5.10)",
        "",
        "| area | mode | mapping time (min) | thesis | effectiveness | thesis | false merges |",
        "|---|---|---|---|---|---|---|",
    ]
    for area in THESIS_AREAS:
        for mode in THESIS_MODES:
            s = summary[area][mode]
            lines.append(
                f"| {area} | {mode} | {_fmt(s['mapping_time_min'])} | {_fmt(s['thesis_mapping_time_min'])} | "
                f"{_fmt(s['transformation_effectiveness'])} | "
                f"{_fmt(s['thesis_transformation_effectiveness'])} | "
                f"{s['false_merges']} |"
            )
    return "\n".join(lines) + "\n"


def thesis_charts(summary: dict, params: ReportParams) -> dict[str, bytes]:
    """The charts of Figures 5.9 and 5.10, ours beside the thesis's (``pages.THESIS_FIGURES``)."""

    def bars(key: str, modes) -> dict:
        return {
            f"{a}\n{m}": (summary[a][m][key], summary[a][m][f"thesis_{key}"])
            for a in THESIS_AREAS
            for m in modes
        }

    return {
        "mapping_time": plots.ours_and_thesis_bars(
            "collective mapping time (thesis Figure 5.9)",
            "sim time to the coverage target (min)",
            bars("mapping_time_min", THESIS_MODES),
            "not reached",
            params,
        ),
        "effectiveness": plots.ours_and_thesis_bars(
            "transformation effectiveness (thesis Figure 5.10)",
            "committed merges / data exchanges",
            bars("transformation_effectiveness", ("basic", "clustered")),
            "no exchange",
            params,
        ),
    }


def write_page(out: Path, report: dict, params: ReportParams) -> None:
    """``out``/mapping_time.png, effectiveness.png and report.html of a thesis bench."""
    charts = thesis_charts(report["summary"], params)
    for name, png in charts.items():
        (out / f"{name}.png").write_bytes(png)
    (out / "report.html").write_text(thesis_page(report, charts, str(out)), encoding="utf-8")


def main_thesis(args, fleet: FleetParams, bench: BenchParams) -> int:
    out = args.out or Path("runs") / f"bench-thesis-{time.strftime('%Y%m%d-%H%M%S')}"
    out.mkdir(parents=True, exist_ok=True)
    write_bench_params(out / "params.toml", fleet, bench)
    runs = bench.thesis.runs
    results = run_thesis(fleet, runs, out)
    summary = summarize(results)
    md = markdown(results, summary)
    (out / "tables.md").write_text(md)
    report = {"bench": "thesis", "runs": runs, "summary": summary, "results": results}
    write_json(out / "report.json", report)
    write_page(out, report, fleet.report)
    print(md)
    print(f"tables, charts, report.json and report.html in {out}", file=sys.stderr)
    return 0


def main_alpha(args, fleet: FleetParams, bench: BenchParams) -> int:
    """Thesis Table 5.1: weighted throughput per alpha (clustered, area2, 2 robots)."""
    out = args.out or Path("runs") / f"bench-alpha-{time.strftime('%Y%m%d-%H%M%S')}"
    out.mkdir(parents=True, exist_ok=True)
    write_bench_params(out / "params.toml", fleet, bench)
    runs = bench.alpha.runs
    rows = {}
    for alpha in ALPHAS:
        rows[alpha] = [
            _one_run(
                fleet, "area2", 2, "clustered", k + 1, out / "runs" / f"alpha{alpha}-s{k + 1}", float(alpha)
            )
            for k in range(runs)
        ]
    total_ok = sum(r["successful_transformations"] for rs in rows.values() for r in rs) or 1
    table = {}
    lines = [
        "| alpha | " + " | ".join(f"run {k + 1}" for k in range(runs)) + " | average |",
        "|---|" + "---|" * (runs + 1),
    ]
    for alpha, rs in rows.items():
        wt = [
            ((r["successful_transformations"] / r["data_exchanges"]) if r["data_exchanges"] else 0.0)
            * r["successful_transformations"]
            / total_ok
            for r in rs
        ]
        table[str(alpha)] = {
            "weighted_throughput": wt,
            "average": statistics.fmean(wt),
            "false_merges": sum(r["false_merges"] for r in rs),
        }
        lines.append(
            f"| {alpha} | " + " | ".join(f"{x:.3f}" for x in wt) + f" | {statistics.fmean(wt):.3f} |"
        )
    md = "\n".join(lines) + "\n"
    (out / "alpha.md").write_text(md)
    write_json(out / "report.json", {"bench": "alpha", "runs": runs, "alpha": table})
    print(md)
    return 0


THESIS_BENCH = Bench(
    name="thesis",
    summary="thesis Tables 5.2-5.7, Figures 5.9-5.10",
    description="area1 and area2 x {single, basic, clustered} x K seeds, lockstep: collective mapping time "
    "to the run's coverage target, data exchanges, successful transformations, false merges "
    "(thesis Tables 5.2-5.7, Figures 5.9 and 5.10).",
    flags=(
        Flag("--runs", "bench.thesis.runs", "seeds per configuration", metavar="K"),
        RUN_FLAGS["--max-sim-time"],
    ),
    main=main_thesis,
)
ALPHA_BENCH = Bench(
    name="alpha",
    summary="thesis Table 5.1: the gate's alpha = 1..10",
    description="The clustered gate's alpha = 1..10 on area2 with 2 robots, K seeds each: the weighted "
    "throughput of each alpha (thesis Table 5.1).",
    flags=(
        Flag("--runs", "bench.alpha.runs", "seeds per alpha", metavar="K"),
        RUN_FLAGS["--max-sim-time"],
    ),
    main=main_alpha,
)
