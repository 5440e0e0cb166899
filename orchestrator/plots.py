"""The charts of the report pages, drawn by matplotlib on its Agg canvas (no display): each
function takes plain figures and returns PNG bytes.

matplotlib is imported inside ``_figure``, not with this module: the orchestrator imports
this module, agent processes never draw, and a run that writes no page pays nothing for it.
"""

from __future__ import annotations

import io
import math

import numpy as np

from orchestrator.params import ReportParams

# How the merge timeline draws each kind of event (marker, colour); others are drawn as dots
TIMELINE_STYLE = {
    "exchange": ("o", "tab:blue"),
    "attempt": ("x", "tab:gray"),
    "accepted": ("^", "tab:cyan"),
    "verified": ("v", "tab:cyan"),
    "committed": ("*", "tab:green"),
    "rejected": ("X", "tab:orange"),
    "rechecked": ("d", "tab:purple"),
    "undone": ("P", "tab:red"),
    "refined": ("*", "tab:olive"),
    "killed": ("s", "black"),
    "died": ("s", "black"),
    "restarted": ("D", "tab:olive"),
}
OURS, THEIRS = "tab:blue", "tab:gray"


def _figure(params: ReportParams, panels: int = 1, height_scale: float = 1.0):
    """A matplotlib Figure with ``panels`` axes stacked, on the Agg canvas."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    size = (params.chart_width_in, params.chart_height_in * panels * height_scale)
    fig = Figure(figsize=size, dpi=params.chart_dpi, layout="constrained")
    FigureCanvasAgg(fig)
    axes = fig.subplots(panels, 1, squeeze=False)[:, 0]
    return fig, list(axes)


def _png(fig) -> bytes:
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png")
    return buffer.getvalue()


def coverage_chart(t_s, fraction, targets, commits_s, params: ReportParams) -> bytes:
    """Coverage (%) of the best map over sim time (min), the targets as dashed lines and each
    committed merge as a dotted vertical line."""
    fig, (ax,) = _figure(params)
    t_min = np.asarray(t_s, float) / 60.0
    ax.plot(t_min, 100.0 * np.asarray(fraction, float), color=OURS, label="best map")
    for i, target in enumerate(targets):
        ax.axhline(100.0 * target, color="tab:gray", ls="--", lw=0.8, label="targets" if i == 0 else None)
    for i, t in enumerate(commits_s):
        ax.axvline(t / 60.0, color="tab:green", ls=":", lw=1.0, label="merge committed" if i == 0 else None)
    ax.set(xlabel="sim time (min)", ylabel="reachable free space covered (%)", ylim=(0, 100))
    ax.set_title("coverage over time")
    ax.grid(alpha=0.3)
    ax.legend(loc="lower right")
    return _png(fig)


def merge_timeline_chart(robots, merge_events, run_events, end_s: float, params: ReportParams) -> bytes:
    """Each robot's merge steps (report.json ``merges.events``: robot, stamp s, kind) and run
    events (``events``: who, t_s, kind) over the run's sim time, 0 to ``end_s`` (s), one row
    per robot."""
    rows = {rid: i for i, rid in enumerate(robots)}
    points: dict[str, list[tuple[float, int]]] = {}
    for e in merge_events:
        if e["robot"] in rows:
            points.setdefault(e["kind"], []).append((e["stamp"], rows[e["robot"]]))
    for e in run_events:
        if e["who"] in rows:
            points.setdefault(e["kind"], []).append((e["t_s"], rows[e["who"]]))
    fig, (ax,) = _figure(params, height_scale=max(0.6, 0.25 * len(rows)))
    for kind, xy in sorted(points.items()):
        marker, colour = TIMELINE_STYLE.get(kind, (".", "tab:brown"))
        x, y = zip(*xy, strict=True)
        ax.scatter(x, y, marker=marker, color=colour, s=45, label=f"{kind} ({len(xy)})", zorder=3)
    ax.set_xlim(0.0, max(end_s, 1.0))
    ax.set_yticks(range(len(rows)), list(rows))
    ax.set_ylim(-0.6, len(rows) - 0.4)
    ax.invert_yaxis()
    ax.set(xlabel="sim time (s)", ylabel="robot")
    ax.set_title("merge timeline")
    ax.grid(axis="x", alpha=0.3)
    if points:
        ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize="small")
    else:
        ax.text(0.5, 0.5, "no merge step and no event", transform=ax.transAxes, ha="center")
    return _png(fig)


def position_error_chart(series: dict[str, tuple], params: ReportParams) -> bytes:
    """Each robot's position error (m) against the truth over sim time (s): ``series``
    {robot: (t_s [n], error_m [n])}."""
    fig, (ax,) = _figure(params)
    for rid, (t_s, error_m) in series.items():
        ax.plot(t_s, error_m, label=rid, lw=1.0)
    ax.set(xlabel="sim time (s)", ylabel="position error (m)")
    ax.set_title("estimated position against the truth (through the known start pose)")
    ax.grid(alpha=0.3)
    if series:
        ax.legend(loc="upper left", ncols=min(8, len(series)), fontsize="small")
    return _png(fig)


def ours_and_thesis_bars(
    title: str,
    ylabel: str,
    bars: dict[str, tuple[float | None, float | None]],
    missing: str,
    params: ReportParams,
) -> bytes:
    """Grouped bars, ours beside the thesis's: ``bars`` {group label: (ours, thesis)}; a
    missing value is marked ``missing`` at the axis."""
    fig, (ax,) = _figure(params)
    x = np.arange(len(bars))
    width = 0.38
    for offset, index, label, colour in (
        (-width / 2, 0, "ours", OURS),
        (width / 2, 1, "thesis (Soleimani 2010)", THEIRS),
    ):
        values = [v[index] for v in bars.values()]
        heights = [0.0 if v is None else v for v in values]
        drawn = ax.bar(x + offset, heights, width, label=label, color=colour)
        ax.bar_label(drawn, [missing if v is None else f"{v:.2f}" for v in values], fontsize="small")
    ax.set_xticks(x, list(bars), rotation=0, fontsize="small")
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    ax.margins(y=0.15)
    ax.grid(axis="y", alpha=0.3)
    ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize="small")
    return _png(fig)


def relation_error_chart(title: str, t_s, trans_m, rot_deg, params: ReportParams) -> bytes:
    """A log's relation errors over its time: translation (m) and rotation (deg), one point
    per relation at its first pose's time (s since the log's first scan)."""
    fig, (top, bottom) = _figure(params, panels=2, height_scale=0.75)
    t_s = np.asarray(t_s, float)
    for ax, values, label in (
        (top, trans_m, "translation error (m)"),
        (bottom, rot_deg, "rotation error (deg)"),
    ):
        ax.scatter(t_s, values, s=4, color=OURS, alpha=0.6)
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
    bottom.set_xlabel("time since the log's first scan (s)")
    top.set_title(title)
    return _png(fig)


def pair_errors_chart(
    pairs: list[dict], strategies, tolerance_px: float, near_px: float, params: ReportParams
) -> bytes:
    """merge-pairs: each strategy's error (px, log scale) on each pair, filled where the
    proposal was accepted and hollow where rejected, with the right and near bounds."""
    fig, (ax,) = _figure(params)
    x = np.arange(len(pairs))
    for i, name in enumerate(strategies):
        colour = f"C{i}"
        error = np.array(
            [p["proposals"][name]["error_px"] if name in p["proposals"] else math.nan for p in pairs]
        )
        accepted = np.array([bool(p["proposals"].get(name, {}).get("accepted")) for p in pairs])
        shown = np.maximum(error, 0.1)  # 0 px on a log axis
        ax.scatter(x[accepted], shown[accepted], color=colour, s=18, label=f"{name} accepted")
        ax.scatter(
            x[~accepted],
            shown[~accepted],
            facecolors="none",
            edgecolors=colour,
            s=18,
            label=f"{name} rejected",
        )
    ax.axhline(tolerance_px, color="tab:green", ls="--", lw=0.8, label=f"right ({tolerance_px:g} px)")
    ax.axhline(near_px, color="tab:orange", ls="--", lw=0.8, label=f"near ({near_px:g} px)")
    ax.set_yscale("log")
    ax.set(xlabel="map pair (index in the table below)", ylabel="error at b's key-point centroid (px)")
    ax.set_title("merge-pairs: error of each proposal")
    ax.grid(alpha=0.3)
    ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize="small")
    return _png(fig)


def speedup_chart(series: dict[str, list[tuple[int, float | None]]], params: ReportParams) -> bytes:
    """Speedup over one robot against fleet size: ``series`` {label: [(N, speedup or None)]}
    (a None is left out of its line), and the ideal speedup N dashed."""
    fig, (ax,) = _figure(params)
    sizes = sorted({n for points in series.values() for n, _ in points})
    ax.plot(sizes, sizes, color="tab:gray", ls="--", lw=0.8, label="ideal (N)")
    for label, points in series.items():
        known = [(n, s) for n, s in points if s is not None]
        ax.plot([n for n, _ in known], [s for _, s in known], marker="o", label=label)
    ax.set_xticks(sizes)
    ax.set(xlabel="robots", ylabel="speedup over one robot (95 % coverage)")
    ax.set_title("speedup against fleet size")
    ax.grid(alpha=0.3)
    ax.legend(loc="upper left", fontsize="small")
    return _png(fig)
