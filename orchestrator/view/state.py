"""What the live page shows, built from what the orchestrator has seen (pure: no clock, no
network, no lock). ``Look`` is one copy of the observer's state (``feed.Feed.look``);
``state`` turns it into the page's ``/state.json``, ``timeline_entry`` a merge report or an
observer event into a clickable timeline entry with its evidence, ``world`` the floor plan
into ``/world.json``. Poses are (x m, y m, theta rad): the truth in the world frame, a
robot's estimate in its own map frame with ``T_world_map`` (where that frame lies, by the
truth's start poses) and ``T_frame_robot`` (its map frame in its cluster's frame); the page
composes them into the frame it draws.
"""

from __future__ import annotations

import zlib
from dataclasses import dataclass

import numpy as np

from orchestrator.progress import MERGE_LINE_KINDS, event_line, merge_line, partition, start_pose_error

DIGITS = 3  # decimals of the metres and radians the page gets
TRANSFORM_KINDS = (
    "attempt",
    "accepted",
    "verified",
    "committed",
    "rechecked",
    "undone",
    "realign",
    "refined",
)


@dataclass(frozen=True)
class Look:
    """The observer's state at one look: ``truth`` the truth frames of the trail window,
    oldest first; ``statuses`` robot -> its statuses of the window of its latest start, oldest
    first (the last its latest); ``links`` robot -> its latest LinkRow; ``T_world_map`` robot
    -> where its map frame lies (None: unknown); ``map_versions`` robot -> how many map
    snapshots of it have come; ``coverage`` (t_s, fraction)."""

    sim_s: float
    robots: tuple
    alive: frozenset
    dead: frozenset
    truth: tuple
    statuses: dict
    links: dict
    T_world_map: dict
    map_versions: dict
    coverage: tuple


def _r(values) -> list:
    """Numbers (a vector, or rows of them) rounded to ``DIGITS``, as lists for JSON."""
    return np.round(np.asarray(values, float), DIGITS).tolist()


def thinned(items: list, n: int) -> list:
    """At most ``n`` of ``items``, evenly spaced, the last always kept."""
    if len(items) <= n:
        return list(items)
    step = (len(items) - 1) / (n - 1)
    return [items[round(i * step)] for i in range(n)]


def truth_trail(frames, robot: str, n: int) -> list[list[float]]:
    """``robot``'s true (x, y) in ``frames`` (TruthFrames, oldest first), at most ``n``."""
    frames = thinned([f for f in frames if robot in f.robots], n)
    return _r([f.poses[f.robots.index(robot)][:2] for f in frames]) if frames else []


def robot_row(look: Look, robot: str, trail_points: int) -> dict:
    """One robot as the page draws and lists it."""
    statuses = look.statuses.get(robot, ())
    s = statuses[-1] if statuses else None
    last_truth = next((f for f in reversed(look.truth) if robot in f.robots), None)
    T_world_map = look.T_world_map.get(robot)
    row = {
        "id": robot,
        "alive": robot in look.alive and robot not in look.dead,
        "truth": None if last_truth is None else _r(last_truth.poses[last_truth.robots.index(robot)]),
        "truth_trail": truth_trail(look.truth, robot, trail_points),
        "T_world_map": None if T_world_map is None else _r(T_world_map),
        "map_version": look.map_versions.get(robot, 0),
    }
    if s is None:
        return row | {"estimate": None, "estimate_trail": [], "state": "-", "cluster_frame": robot}
    return row | {
        "estimate": _r(s.pose),
        "estimate_trail": _r([st.pose[:2] for st in thinned(list(statuses), trail_points)]),
        "state": s.state,
        "scans": s.scans_processed,
        "dropped": s.scans_dropped,
        "cpu_s": round(s.cpu_s, 2),
        "rss_mb": round(s.max_rss_mb, 1),
        "cluster_frame": s.cluster_frame or robot,
        "members": list(s.cluster_members) or [robot],
        "T_frame_robot": _r(s.T_frame_robot),
        "vetoed_edges": s.vetoed_edges,
    }


def link_rows(links: dict, sight_range_m: float) -> list[dict]:
    """Each robot pair the world's link rows name (``links``: robot -> LinkRow): its loss
    each way (``loss_ab`` what a hears of b), distance, walls between, and whether the two see
    each other (no wall within ``sight_range_m``, as the world's peer detector)."""
    pairs: dict[tuple[str, str], dict] = {}
    for robot, row in sorted(links.items()):
        for e in row.links:
            a, b = sorted((robot, e.peer))
            pair = pairs.setdefault((a, b), {"a": a, "b": b, "loss_ab": None, "loss_ba": None})
            pair["loss_ab" if robot == a else "loss_ba"] = round(e.loss, DIGITS)
            pair["distance_m"] = round(e.distance_m, DIGITS)
            pair["walls"] = e.walls
            pair["in_sight"] = e.walls == 0 and e.distance_m <= sight_range_m
    return list(pairs.values())


def cluster_rows(statuses: dict, map_versions: dict, ids) -> list[dict]:
    """Each cluster of two or more robots by the frames the robots report (robot -> its
    latest status; the grouping ``report.fuse_clusters`` fuses), with a version that changes
    when a member's map or placement does (the page asks for the merged map again then)."""
    frames: dict[str, list[str]] = {}
    for members, _ in partition(statuses, ids):
        for rid in members:
            if rid in statuses:
                frames.setdefault(statuses[rid].cluster_frame or rid, []).append(rid)
    out = []
    for frame, members in sorted(frames.items()):
        if len(members) < 2:
            continue
        key = ";".join(f"{m}:{map_versions.get(m, 0)}:{_r(statuses[m].T_frame_robot)}" for m in members)
        out.append({"frame": frame, "members": members, "version": f"{zlib.crc32(key.encode()):08x}"})
    return out


def merge_entry(report, origin_at, truth_known: bool) -> dict:
    """A merge report as a timeline entry: its line, and its fields as the evidence (with the
    transform's error against the start poses where the truth is known)."""
    T = _r(report.T_robot_peer)
    evidence = {
        "robot": report.robot,
        "peer": report.peer,
        "kind": report.kind,
        "sim_s": round(report.stamp, DIGITS),
        "T_robot_peer": T if report.kind in TRANSFORM_KINDS else None,
        "omega": round(report.omega, DIGITS),
        "reason": report.reason,
        "cpu_ms": round(report.cpu_ms, 1),
    }
    if report.kind in TRANSFORM_KINDS and truth_known:
        error = start_pose_error(report, origin_at)
        if error is not None:
            evidence |= {"error_m": round(error[0], DIGITS), "error_deg": round(error[1], 2)}
    if report.kind in MERGE_LINE_KINDS:
        text = merge_line(report, origin_at, truth_known)
    else:
        text = f"{report.kind}: {report.robot} with {report.peer}" + (
            f": {report.reason}" if report.reason else ""
        )
    return {
        "t_s": evidence["sim_s"],
        "kind": report.kind,
        "who": report.robot,
        "text": text,
        "evidence": evidence,
    }


def event_entry(event: dict) -> dict:
    """An observer event (a death, a restart, a fault, a silence...) as a timeline entry."""
    return {
        "t_s": event["t_s"],
        "kind": event["kind"],
        "who": event["who"],
        "text": event_line(event),
        "evidence": event,
    }


def veto_entries(before: dict, statuses: dict, sim_s: float) -> list[dict]:
    """A timeline entry per robot whose count of vetoed edges (``AgentStatus.vetoed_edges``)
    changed since ``before`` (robot -> the count seen last; 0 if never seen)."""
    out = []
    for rid, s in sorted(statuses.items()):
        was = before.get(rid, 0)
        if s.vetoed_edges != was:
            text = f"at sim {s.stamp:.1f} s: {rid} vetoes {s.vetoed_edges} edges its state holds (was {was})"
            evidence = {
                "robot": rid,
                "vetoed_edges": s.vetoed_edges,
                "before": was,
                "sim_s": round(s.stamp, DIGITS),
            }
            out.append(
                {
                    "t_s": round(s.stamp, DIGITS),
                    "kind": "veto",
                    "who": rid,
                    "text": text,
                    "evidence": evidence,
                }
            )
    return out


def state(look: Look, timeline: list, since: int, params, sight_range_m: float) -> dict:
    """The page's ``/state.json``: the robots, their links and clusters, the coverage so far
    and the timeline entries past index ``since``, at most ``params.timeline_entries``
    (``next``: where the next answer starts); ``params`` the ViewParams."""
    entries = timeline[since : since + params.timeline_entries]
    latest = {rid: st[-1] for rid, st in look.statuses.items() if st and rid not in look.dead}
    t_s, fraction = look.coverage
    n = min(len(t_s), len(fraction))
    return {
        "sim_s": round(look.sim_s, DIGITS),
        "robots": [robot_row(look, rid, params.trail_points) for rid in look.robots],
        "links": link_rows(look.links, sight_range_m),
        "clusters": cluster_rows(latest, look.map_versions, look.robots),
        "coverage": {"t_s": _r(t_s[:n]), "fraction": [round(float(f), 4) for f in fraction[:n]]},
        "timeline": entries,
        "next": since + len(entries),
    }


def world(plan, colours, poll_hz: float, truth_known: bool) -> dict:
    """The page's ``/world.json``, fetched once: the floor plan's walls (None: a log replay),
    the robots' colours and how often to ask for the state."""
    return {
        "name": None if plan is None else plan.name,
        "walls": None if plan is None else _r(plan.walls),
        "bounds": None if plan is None else _r(plan.bounds),
        "colours": [f"rgb({r},{g},{b})" for r, g, b in colours],
        "poll_hz": poll_hz,
        "truth_known": truth_known,
    }
