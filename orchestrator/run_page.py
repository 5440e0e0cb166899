"""A run folder's report.html: a pure function of report.json's dict and the figures' PNG
bytes (``run_page``); ``report.write_run_folder`` draws the figures and writes the file."""

from __future__ import annotations

from orchestrator.html_page import fields, flat_params, folded, image, page, paragraph, section, table

SECTIONS = ("result", "merges", "robots", "maps", "truth", "params")  # the page's sections, in order


def _duration(seconds) -> str:
    return "-" if seconds is None else f"{seconds:.1f} s ({seconds / 60:.2f} min)"


def _result(rep: dict, figures: dict) -> str:
    done = rep["mission_completed"]
    verdict = paragraph(
        f"{'mission completed' if done else 'mission not completed'} ({rep['stop_reason']})",
        "verdict " + ("ok" if done else "bad"),
    )
    frac = rep["coverage"]["fraction"]
    rows = [
        ("world", rep["world"]),
        ("robots", ", ".join(rep["robots"])),
        ("merging", rep["mode"]),
        ("timing", rep["timing"]),
        ("seed", rep["seed"]),
        ("sim time", _duration(rep["sim_time_s"])),
        ("wall time", f"{rep['wall_time_s']:.1f} s"),
    ]
    if "replay" in rep:
        rows.append(("log", rep["replay"]["log"]))
    else:
        rows.append(("final coverage", f"{100 * frac[-1]:.1f} %" if frac else "no map received"))
        rows += [(f"time to {float(k):.0%}", _duration(v)) for k, v in rep["time_to_coverage_s"].items()]
    rows.append(("one cluster at", _duration(rep["clusters"].get("time_to_single_cluster_s"))))
    parts = [verdict, fields(rows)]
    if "coverage" in figures:
        parts.append(image("coverage", figures["coverage"], "coverage of the best map over sim time"))
    return section("result", "Result", *parts)


def _merges(rep: dict, figures: dict) -> str:
    m = rep["merges"]
    counts = table(
        (
            "data exchanges",
            "attempts",
            "committed",
            "refused",
            "false merges",
            "stale edges",
            "undone",
            "merge error (m)",
            "merge error (deg)",
            "decision (ms, median)",
        ),
        [
            (
                m["data_exchanges"],
                m["merge_attempts"],
                m["successful_transformations"],
                m["rejected"],
                m["false_merges"],
                m["stale_edges"],
                m["undone"],
                m["merge_error_m"],
                m["merge_error_deg"],
                m["merge_time_ms"],
            )
        ],
    )
    edges = table(
        ("sim time (s)", "robot", "peer", "error (m)", "error (deg)", "on the final maps (m)", "(deg)"),
        [
            (
                e["stamp"],
                e["a"],
                e["b"],
                e["error_m"],
                e["error_deg"],
                e["final_error_m"],
                e["final_error_deg"],
            )
            for e in m["edges"]
        ],
    )
    steps = sorted(
        [(e["stamp"], e["robot"], e["kind"], e["peer"], e["reason"]) for e in m["events"]]
        + [(e["t_s"], e["who"], e["kind"], "", e["detail"]) for e in rep["events"]],
        key=lambda row: row[0],
    )
    clusters = table(
        ("frame", "members", "digest"),
        [(c["frame"], " + ".join(c["members"]), c["digest"]) for c in rep["clusters"]["final"]],
    )
    return section(
        "merges",
        "Merges and events",
        counts,
        image("timeline", figures["timeline"], "merge steps and run events per robot over sim time"),
        "<h3>Committed edges, scored against the truth</h3>",
        edges,
        "<h3>Final clusters</h3>",
        clusters,
        "<h3>Every merge step and run event</h3>",
        table(("sim time (s)", "robot", "kind", "peer", "reason or detail"), steps, digits=2),
    )


def _robots(rep: dict, figures: dict) -> str:
    rows = []
    relations = []
    for rid, p in rep["per_robot"].items():
        rows.append(
            (
                rid,
                p["estimate"],
                p["ate_rmse_m"],
                p["ate_rmse_aligned_m"],
                p["ate_rmse_online_m"],
                p["odometry_ate_rmse_m"],
                p["scans_processed"],
                p["scans_dropped"],
                p["cpu_s"],
                p["max_rss_mb"],
                rep["exit_codes"].get(rid),
            )
        )
        for label in ("relations", "relations_online"):
            rel = p.get(label)
            if rel:
                relations.append(
                    (
                        rid,
                        "final" if label == "relations" else "online",
                        rel["count"],
                        rel["missing"],
                        rel["trans_error_mean_m"],
                        rel["trans_error_std_m"],
                        rel["rot_error_mean_deg"],
                        rel["rot_error_std_deg"],
                    )
                )
    parts = [
        table(
            (
                "robot",
                "estimate",
                "ATE (m)",
                "ATE aligned (m)",
                "ATE online (m)",
                "odometry ATE (m)",
                "scans",
                "dropped",
                "CPU (s)",
                "peak RSS (MB)",
                "exit",
            ),
            rows,
        )
    ]
    if relations:
        parts += [
            "<h3>Relation errors (Kuemmerle et al. 2009)</h3>",
            table(
                ("robot", "trajectory", "relations", "not covered", "trans. mean (m)", "trans. std (m)")
                + ("rot. mean (deg)", "rot. std (deg)"),
                relations,
            ),
        ]
    if "position_error" in figures:
        parts.append(
            image(
                "position_error",
                figures["position_error"],
                "position error of the final trajectory over sim time",
            )
        )
    return section("robots", "Per robot: trajectory errors and load", *parts)


def _maps(figures: dict) -> str:
    maps = sorted(k for k in figures if k.startswith("maps/"))
    parts = [image(k, figures[k], k.removeprefix("maps/")) for k in maps]
    return section("maps", "Final maps and cluster maps", *(parts or [paragraph("no map received")]))


def _truth(figures: dict) -> str:
    if "truth" not in figures:
        return section("truth", "Truth", paragraph("a log replay: no floor plan (trajectories/ holds them)"))
    caption = "the true floor plan, true trajectories (bold) and estimated ones (thin)"
    return section("truth", "Truth and trajectories", image("truth", figures["truth"], caption))


def run_page(rep: dict, figures: dict[str, bytes]) -> str:
    """report.html of a run: ``rep`` is report.json's dict; ``figures`` {name: PNG bytes}:
    'timeline', and where there are any 'coverage', 'position_error', 'truth' and
    'maps/<name>' per map file."""
    count = len(rep["robots"])
    title = f"clusterslam run: {rep['world']}, {count} robot{'s' if count != 1 else ''}, seed {rep['seed']}"
    params = section(
        "params",
        "Parameters",
        paragraph("as in params.toml: `clusterslam run --params params.toml` repeats the run"),
        folded("every field", table(("field", "value"), flat_params(rep["params"]))),
    )
    return page(
        title,
        [
            _result(rep, figures),
            _merges(rep, figures),
            _robots(rep, figures),
            _maps(figures),
            _truth(figures),
            params,
        ],
        rep,
    )
