"""The report.html of a bench folder: pure functions of the bench's report dict (as its
report.json holds it) and its figures' PNG bytes; each bench's ``main`` draws and writes."""

from __future__ import annotations

import os

from orchestrator.html_page import image, link, page, paragraph, section, table

THESIS_FIGURES = ("mapping_time", "effectiveness")  # thesis page: the charts, ours beside the thesis's


def _run_link(run_out: str, folder: str) -> str:
    """A link from the bench folder ``folder`` to a run's report.html."""
    return link(os.path.join(os.path.relpath(run_out, folder), "report.html"), os.path.basename(run_out))


def thesis_page(report: dict, figures: dict[str, bytes], folder: str) -> str:
    """``bench thesis``: the summary beside the thesis's (Figures 5.9 and 5.10), the charts
    (``THESIS_FIGURES``), and every run with a link to its own page."""
    summary = report["summary"]
    rows = [
        (
            area,
            mode,
            s["runs"],
            s["mapping_time_min"],
            s["thesis_mapping_time_min"],
            s["transformation_effectiveness"],
            s["thesis_transformation_effectiveness"],
            s["false_merges"],
            s["merge_time_ms_median"],
        )
        for area, modes in summary.items()
        for mode, s in modes.items()
    ]
    charts = [image(name, figures[name], name.replace("_", " ")) for name in THESIS_FIGURES]
    runs = []
    for area, modes in report["results"].items():
        for mode, results in modes.items():
            runs += [
                (
                    area,
                    mode,
                    r.get("robot", "both"),
                    r["seed"],
                    r["mapping_time_min"],
                    r["data_exchanges"],
                    r["successful_transformations"],
                    r["false_merges"],
                    r["exit"],
                    _run_link(r["out"], folder),
                )
                for r in results
            ]
    run_table = table(
        ("area", "mode", "robot", "seed", "mapping time (min)", "exchanges", "committed", "false", "exit")
        + ("run",),
        runs,
        digits=2,
    )
    return page(
        "clusterslam bench thesis",
        [
            section(
                "summary",
                "Ours beside the thesis (Figures 5.9 and 5.10)",
                paragraph(
                    f"{report['runs']} seed(s) per configuration; mapping time: sim time until the best "
                    "map covers the coverage target"
                ),
                table(
                    ("area", "mode", "runs", "mapping time (min)", "thesis (min)", "effectiveness")
                    + ("thesis", "false merges", "merge decision (ms, median)"),
                    rows,
                    digits=2,
                ),
                *charts,
            ),
            section("runs", "Every run", run_table),
        ],
        report,
    )


def merge_pairs_page(report: dict, figures: dict[str, bytes]) -> str:
    """``bench merge-pairs``: each strategy's figures, the chart of every proposal's error
    ('pair_errors'), the verdict of each strategy on each pair, and the replayed pairs."""
    strategies = [n for n, s in report["strategies"].items() if s["applicable"]]
    summary = [
        (
            name,
            f"{s['successes']}/{s['pairs']}" if s["applicable"] else "not applicable",
            s.get("wrong_accepted"),
            s.get("near_accepted"),
            s.get("gross_wrong_accepted"),
            s.get("median_time_s"),
            s.get("max_time_s"),
            "" if s["applicable"] else s["reason"],
        )
        for name, s in report["strategies"].items()
    ]
    verdicts = []
    for index, p in enumerate(report["pairs"]):
        for name in strategies:
            v = p["proposals"][name]
            verdicts.append(
                (
                    index,
                    f"{p['a']} / {p['b']}",
                    p["truth"]["mean_residual_px"],
                    name,
                    v["error_px"],
                    v["error_deg"],
                    v["class"],
                    "accepted" if v["accepted"] else "rejected",
                    v["reason"],
                )
            )
    tol, near = report["tolerance"], report["near"]
    sections = [
        section(
            "strategies",
            "Strategies",
            paragraph(
                f"{len(report['pairs'])} pairs of {report['data']}; right within {tol['px']:g} px and "
                f"{tol['deg']:g} deg, near within {near['px']:g} px and {near['deg']:g} deg"
            ),
            table(
                ("strategy", "right and accepted", "accepted wrong", "of them near", "of them gross")
                + ("median time (s)", "max time (s)", "note"),
                summary,
                digits=2,
            ),
            image("pair_errors", figures["pair_errors"], "error of every proposal, pair by pair"),
        ),
        section(
            "pairs",
            "Per-pair verdicts",
            table(
                ("pair", "maps a / b", "key-point fit residual (px)", "strategy", "error (px)")
                + ("error (deg)", "class", "verdict", "reason"),
                verdicts,
                digits=1,
            ),
        ),
    ]
    if "replays" in report:
        rows = [
            (
                log,
                name,
                p.get("error_m"),
                p.get("error_deg"),
                "accepted" if p["accepted"] else "rejected",
                "yes" if p["right"] else "no",
                p.get("time_s"),
                p["reason"],
            )
            for log, entry in report["replays"]["logs"].items()
            for name, p in entry["proposals"].items()
        ]
        sections.append(
            section(
                "replays",
                "Replayed logs cut into two robots",
                table(
                    ("log", "strategy", "error (m)", "error (deg)", "verdict", "right", "time (s)", "reason"),
                    rows,
                    digits=2,
                ),
            )
        )
    return page("clusterslam bench merge-pairs", sections, report)


def slam_accuracy_page(report: dict, figures: dict[str, bytes], folder: str) -> str:
    """``bench slam-accuracy``: the relation error of each log and benchmark bag (beside
    Cartographer's published figures where there are any), and each one's error over time
    (figures 'errors/<name>', where its run left a trajectory)."""
    rows = []
    for kind, runs in (("log", report["logs"]), ("benchmark", report["benchmark"])):
        for name, r in runs.items():
            published = r.get("cartographer")
            rows.append(
                (
                    f"{kind} {name}",
                    r["relations"],
                    r["trans_error_mean_m"],
                    r["trans_error_std_m"],
                    r["rot_error_mean_deg"],
                    r["rot_error_std_deg"],
                    None if published is None else published["trans_error_mean_m"],
                    r["realtime_factor"],
                    r["max_rss_mb"],
                    r["exit"],
                    _run_link(r["run"], folder),
                )
            )
    charts = [
        image(k, figures[k], k.removeprefix("errors/")) for k in sorted(figures) if k.startswith("errors/")
    ]
    return page(
        "clusterslam bench slam-accuracy",
        [
            section(
                "accuracy",
                "Relation error of the final trajectory (Kuemmerle et al. 2009)",
                table(
                    ("log", "relations", "trans. mean (m)", "trans. std (m)", "rot. mean (deg)")
                    + ("rot. std (deg)", "Cartographer trans. mean (m)", "realtime factor", "peak RSS (MB)")
                    + ("exit", "run"),
                    rows,
                ),
            ),
            section(
                "errors",
                "Error over time, per log",
                *(charts or [paragraph("no run left a trajectory")]),
            ),
        ],
        report,
    )


def explore_page(report: dict, speedup_png: bytes, folder: str) -> str:
    """``bench explore``: each strategy's figures per world and fleet size, the speedup chart,
    and every run with a link to its own page."""
    rows = [
        (
            strategy,
            world,
            int(n),
            f["runs"],
            f["time_to_90_s"],
            f["time_to_95_s"],
            f["fleet_time_to_95_s"],
            f["speedup"],
            f["idle_robot_s"],
            f["idle_robots"],
            f["distance_m_mean"],
            f["wall_s_mean"],
        )
        for strategy, s in report["strategies"].items()
        for world, sizes in s["worlds"].items()
        for n, f in sizes.items()
    ]
    runs = [
        (
            r["world"],
            r["strategy"],
            r["robots"],
            r["seed"],
            r.get("time_to_90_s"),
            r.get("time_to_95_s"),
            r.get("fleet_time_to_95_s"),
            r.get("idle_robot_s"),
            r.get("distance_m_mean"),
            r["wall_s"],
            r["exit"],
            _run_link(r["out"], folder) if "error" not in r else r["error"],
        )
        for r in report["results"]
    ]
    return page(
        "clusterslam bench explore",
        [
            section(
                "summary",
                "Exploration against fleet size",
                paragraph(
                    f"{report['runs']} seed(s) each, lockstep; default strategy "
                    f"{report['default_strategy']}; "
                    "times are means over the seeds where every seed reached the coverage (else -), the "
                    "speedup is 1 robot's 95 % time over N robots'"
                ),
                table(
                    ("strategy", "world", "robots", "runs", "90 % (sim s)", "95 % (sim s)")
                    + ("95 %, all maps (sim s)", "speedup", "idle (robot-s)", "idle robots")
                    + ("distance per robot (m)", "wall per run (s)"),
                    rows,
                    digits=1,
                ),
                image("speedup", speedup_png, "speedup over one robot against fleet size"),
            ),
            section(
                "runs",
                "Every run",
                table(
                    ("world", "strategy", "robots", "seed", "90 % (sim s)", "95 % (sim s)")
                    + ("95 %, all maps (sim s)", "idle (robot-s)", "distance per robot (m)", "wall (s)")
                    + ("exit", "run"),
                    runs,
                    digits=1,
                ),
            ),
        ],
        report,
    )
