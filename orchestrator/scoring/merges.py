"""Scores of the merges and clusters of a run against ground truth (pure).

The agents report each step of a merge (``MergeReport``); this module counts them the way
thesis 5.2.1 does and checks every committed transform against the true relative transform
T_a_b = inverse(T_world_a) * T_world_b of the two map frames.

Where a transform is checked matters: no rigid T_a_b is right everywhere for two maps that
the SLAM bent (heading drift in an open hall), and a small turn moves a map's origin far
from where the maps overlap. So, where the trajectories give it, a merge is checked where
its robots met (``met_at``: each map frame placed by the part of its trajectory built in the
window before the commit, and the two robots' positions then), and elsewhere at b's origin.

When matters too: a merge joins the maps as they are at its commit, and each map's SLAM may
move that part later (a loop closed after the commit). A merge is judged on the maps it
joined (``met_at`` from the robots' beliefs then); a standing edge is judged again on the
final maps (``met_final_at``), carried there by its ends' anchor corrections as the fleet
carries it, and one that was right when made but is off there is stale, not false: its maps
moved under it and neither a re-alignment nor its anchors followed.
"""

from __future__ import annotations

import math
import statistics

import numpy as np

from agent.core.meeting.anchors import carried
from orchestrator.scoring.params import ScoringParams
from protocol import se2


def true_relative(T_world_a, T_world_b) -> np.ndarray:
    """T_a_b of two map frames given both in the world frame."""
    return se2.compose(se2.inverse(T_world_a), T_world_b)


def transform_error(T_est, T_true) -> tuple[float, float]:
    """(translation m, |rotation| rad) of T_est against T_true."""
    d = se2.between(T_true, T_est)
    return float(math.hypot(d[0], d[1])), float(abs(d[2]))


def local_placement(t_s, poses_map, truth_world, stamp: float, window_s: float):
    """(T_world_map, position) where the part of a map built in ``[stamp - window_s, stamp]``
    lies: the mean over that window's poses of truth * estimate^-1 (headings by their
    circular mean), and the robot's last estimated position (map frame) in it; None without
    a pose there. ``t_s`` [n], ``poses_map`` [n, 3] (map frame) and ``truth_world`` [n, 3]
    pose for pose."""
    t = np.asarray(t_s, float)
    inside = (t >= stamp - window_s) & (t <= stamp)
    if not inside.any():
        return None
    est = np.asarray(poses_map, float).reshape(-1, 3)[inside]
    T = se2.compose(np.asarray(truth_world, float).reshape(-1, 3)[inside], se2.inverse(est))
    heading = math.atan2(float(np.sin(T[:, 2]).mean()), float(np.cos(T[:, 2]).mean()))
    return np.array([T[:, 0].mean(), T[:, 1].mean(), heading]), est[-1, :2]


def meeting_error(T_a_b, met_a, met_b) -> tuple[float, float]:
    """(m, rad) of ``T_a_b`` where its robots met: ``met_a``, ``met_b`` their
    ``local_placement``; the larger displacement of the two robots' positions under T_a_b
    against the placements' relation, and the heading error."""
    (T_world_a, q_a), (T_world_b, q_b) = met_a, met_b
    T_true = true_relative(T_world_a, T_world_b)
    at_b = np.vstack([q_b, se2.transform_points(se2.inverse(T_true), np.asarray(q_a)[None, :])])
    shift = se2.transform_points(np.asarray(T_a_b, float), at_b) - se2.transform_points(T_true, at_b)
    d = se2.between(T_true, np.asarray(T_a_b, float))
    return float(np.max(np.hypot(shift[:, 0], shift[:, 1]))), float(abs(d[2]))


def canonical(robot: str, peer: str, T_robot_peer) -> tuple[str, str, np.ndarray]:
    """(a, b, T_a_b) of a robot's T_robot_peer, a before b: the same from either end."""
    if robot <= peer:
        return robot, peer, np.asarray(T_robot_peer, float)
    return peer, robot, se2.inverse(T_robot_peer)


def committed_edges(reports) -> list[tuple[str, str, np.ndarray, float]]:
    """Distinct committed merges (a, b, T_a_b, first stamp): both robots of a merge report
    the same edge; it counts once."""
    edges: dict[tuple, tuple] = {}
    for r in sorted(reports, key=lambda r: r.stamp):
        if r.kind != "committed":
            continue
        a, b, T = canonical(r.robot, r.peer, r.T_robot_peer)
        key = (a, b, round(float(T[0]), 2), round(float(T[1]), 2), round(float(T[2]), 2))
        edges.setdefault(key, (a, b, T, r.stamp))
    return list(edges.values())


def edge_id_of(reason: str) -> str | None:
    """The edge a committed, refined or undone report names ("edge <id>" ...), None if none."""
    words = reason.split()
    return words[1] if len(words) > 1 and words[0] == "edge" else None


def realignments(reports) -> dict[str, tuple[str, str, str, np.ndarray, float]]:
    """{superseded edge id: (its successor's id, a, b, T_a_b, stamp)} from the 'refined'
    reports ("edge <new> supersedes <old> ..."): a committed edge re-aligned on its grown maps."""
    found = {}
    for r in sorted((r for r in reports if r.kind == "refined"), key=lambda r: r.stamp):
        words = r.reason.split()
        new = edge_id_of(r.reason)
        a, b, T = canonical(r.robot, r.peer, r.T_robot_peer)
        if new is None or len(words) < 4 or words[2] != "supersedes":
            continue
        for old in words[3:]:
            found.setdefault(old, (new, a, b, T, r.stamp))
    return found


def lineage(edge_id: str | None, successors: dict) -> list[tuple[str, str, str, np.ndarray, float]]:
    """The re-alignments that followed edge ``edge_id``, in order (each superseding the one
    before; a cycle of ids, which no honest fleet makes, ends the chain)."""
    chain, seen = [], {edge_id}
    while edge_id in successors:
        step = successors[edge_id]
        edge_id = step[0]
        if edge_id in seen:
            break
        seen.add(edge_id)
        chain.append(step)
    return chain


def is_false_merge(error_m: float, error_rad: float, params: ScoringParams) -> bool:
    """Whether a committed transform ``error_m`` (m) and ``error_rad`` (rad) off the truth is a
    false merge (``false_merge_m``, ``false_merge_deg``)."""
    return error_m > params.false_merge_m or error_rad > math.radians(params.false_merge_deg)


def error_at_point(T_est, T_true, point_b) -> float:
    """m: how far apart ``T_est`` and ``T_true`` put the point ``point_b`` (m, frame b)."""
    at = np.asarray(point_b, float)[None]
    shift = se2.transform_points(np.asarray(T_est, float), at) - se2.transform_points(T_true, at)
    return float(np.hypot(*shift[0]))


def carried_edge(T_a_b, edge_id, a: str, b: str, corrections: dict) -> tuple:
    """T_a_b carried by its ends' anchor corrections ``corrections`` {(edge id, robot): D}
    (a robot's latest status's; missing ones the identity): where the fleet places the edge's
    maps at the end."""
    identity = (0.0, 0.0, 0.0)
    return carried(T_a_b, corrections.get((edge_id, a), identity), corrections.get((edge_id, b), identity))


def score_merges(
    reports,
    origin_at,
    bytes_sent: dict,
    params: ScoringParams,
    met_at=None,
    met_final_at=None,
    overlap_at=None,
    corrections=None,
) -> dict:
    """``reports`` MergeReport list; ``origin_at(robot, stamp)`` the T_world_map of the robot's
    map frame at sim time ``stamp`` (None if unknown); ``met_at(robot, stamp)`` its
    ``local_placement`` on its map as it was then, ``met_final_at`` on its final map (each
    None if unknown; the function None: none is); ``overlap_at(a, b)`` where a replay's maps
    of a and b meet (m, frame b; None if unknown); ``bytes_sent`` {robot: bytes}. A merge's
    error is where its robots met where both placements are known, else where the maps meet
    where that is known, else at b's origin (``ruler``; ``origin_error_*`` always); a
    standing edge's ``final_error_*`` is where its robots met on the final maps, the edge
    carried by its ends' ``corrections`` {(edge id, robot): D} (``carried_edge``). A data
    exchange is counted by the pair's proposer ('exchange'); a successful transformation is
    a committed merge; the decision time is per search ('attempt')."""

    def error_of(a, b, T_a_b, stamp, placed_at=met_at):
        """(error m, rad, ruler, origin error m, rad) of a transform, None if the truth lacks."""
        T_world_a, T_world_b = origin_at(a, stamp), origin_at(b, stamp)
        if T_world_a is None or T_world_b is None:
            return None
        T_true = true_relative(T_world_a, T_world_b)
        o_m, o_rad = transform_error(T_a_b, T_true)
        met_a, met_b = (None, None) if placed_at is None else (placed_at(a, stamp), placed_at(b, stamp))
        if met_a is not None and met_b is not None:
            return *meeting_error(T_a_b, met_a, met_b), "met", o_m, o_rad
        point = None if overlap_at is None else overlap_at(a, b)
        if point is not None:
            return error_at_point(T_a_b, T_true, point), o_rad, "overlap", o_m, o_rad
        return o_m, o_rad, "origin", o_m, o_rad

    def met_final(a, b, T_a_b, stamp):
        """The error of a transform where its robots met on the final maps (None elsewhere)."""
        found = None if met_final_at is None else error_of(a, b, T_a_b, stamp, met_final_at)
        return found if found is not None and found[2] == "met" else None

    exchanges = [r for r in reports if r.kind == "exchange"]
    attempts = [r for r in reports if r.kind == "attempt"]
    decisions = [r for r in reports if r.kind in ("attempt", "verified", "realign")]
    edges = committed_edges(reports)
    edge_ids = {
        (r.stamp, *sorted((r.robot, r.peer))): edge_id_of(r.reason) for r in reports if r.kind == "committed"
    }
    undone_ids = {edge_id_of(r.reason) for r in reports if r.kind == "undone"} - {None}
    committed_at = {}  # edge id: the stamp of its first commit, or of the re-alignment it is
    for r in sorted((r for r in reports if r.kind in ("committed", "refined")), key=lambda r: r.stamp):
        committed_at.setdefault(edge_id_of(r.reason), r.stamp)
    successors = realignments(reports)
    errors = []
    scored = []  # every committed edge the truth can place, with its error
    for a, b, T, stamp in edges:
        # a merge is scored as the fleet holds it last: its latest re-alignment, if any
        edge_id = edge_ids.get((stamp, a, b))
        chain = lineage(edge_id, successors)
        last_id, _, _, T_last, stamp_last = chain[-1] if chain else (edge_id, a, b, T, stamp)
        error, first_error = error_of(a, b, T_last, stamp_last), error_of(a, b, T, stamp)
        if error is not None and first_error is not None:
            e_m, e_rad, ruler, o_m, o_rad = error
            e0_m, e0_rad = first_error[:2]
            T_carried = carried_edge(T_last, last_id, a, b, corrections or {})
            final, final_committed = (met_final(a, b, T, stamp_last) for T in (T_carried, T_last))
            errors.append((e_m, e_rad))
            scored.append(
                {
                    "a": a,
                    "b": b,
                    "stamp": stamp,
                    "edge_id": last_id,  # as the fleet holds it last (its latest re-alignment)
                    "standing": last_id not in undone_ids,  # not undone by the end
                    # where its robots met on the final maps, as the fleet places them there:
                    # carried by its ends' final anchor corrections ('T_a_b_final'); and as
                    # committed, not carried
                    "final_error_m": None if final is None else final[0],
                    "final_error_deg": None if final is None else math.degrees(final[1]),
                    "T_a_b_final": [float(v) for v in T_carried],
                    "final_committed_error_m": None if final_committed is None else final_committed[0],
                    "final_committed_error_deg": None
                    if final_committed is None
                    else math.degrees(final_committed[1]),
                    "T_a_b": [float(v) for v in T_last],
                    "error_m": e_m,
                    "error_deg": math.degrees(e_rad),
                    "ruler": ruler,
                    "origin_error_m": o_m,
                    "origin_error_deg": math.degrees(o_rad),
                    # the transform as first committed, before its re-alignments
                    "realignments": len(chain),
                    "T_a_b_committed": [float(v) for v in T],
                    "committed_error_m": e0_m,
                    "committed_error_deg": math.degrees(e0_rad),
                }
            )
    false = [
        {k: e[k] for k in ("a", "b", "stamp", "error_m", "error_deg")}
        for e in scored
        if is_false_merge(e["error_m"], math.radians(e["error_deg"]), params)
    ]
    stale = [
        {k: e[k] for k in ("a", "b", "stamp", "error_m", "error_deg", "final_error_m", "final_error_deg")}
        for e in scored
        if e["standing"]
        and e["final_error_m"] is not None
        and not is_false_merge(e["error_m"], math.radians(e["error_deg"]), params)
        and is_false_merge(e["final_error_m"], math.radians(e["final_error_deg"]), params)
    ]
    undone = []
    for r in sorted((r for r in reports if r.kind == "undone"), key=lambda r: (r.stamp, r.robot)):
        # judged as committed: where the robots met then (the stamp of its commit)
        error = error_of(r.robot, r.peer, r.T_robot_peer, committed_at.get(edge_id_of(r.reason), r.stamp))
        if error is not None:
            e_m, e_rad = error[:2]
            undone.append(
                {
                    "robot": r.robot,
                    "peer": r.peer,
                    "stamp": r.stamp,
                    "error_m": e_m,
                    "error_deg": math.degrees(e_rad),
                    "was_false": is_false_merge(e_m, e_rad, params),
                }
            )
    n_ex = len(exchanges)
    return {
        "data_exchanges": n_ex,
        "successful_transformations": len(edges),
        "transformation_effectiveness": (len(edges) / n_ex) if n_ex else None,
        "false_merges": len(false),
        "false_merge_details": false,
        # right when made, beyond the bound on the final maps: the maps moved under the edge
        "stale_edges": len(stale),
        "stale_edge_details": stale,
        "edges": scored,
        "merge_error_m": statistics.fmean(e for e, _ in errors) if errors else None,
        "merge_error_deg": statistics.fmean(math.degrees(r) for _, r in errors) if errors else None,
        "merge_time_ms": statistics.median(r.cpu_ms for r in attempts) if attempts else None,
        # the slowest decision: a proposer's search, a verifier's check or a re-alignment
        "merge_time_max_ms": max((r.cpu_ms for r in decisions), default=None),
        "merge_attempts": len(attempts),
        "rejected": sum(r.kind == "rejected" for r in reports),
        # verification after the commit: rechecks that disagreed, and the edges undone (each
        # against the truth: undoing a false merge is right, undoing a right one is a loss)
        "rechecks_disagreeing": sum(r.kind == "rechecked" for r in reports),
        "undone": len(undone),
        "undone_right_merges": sum(not u["was_false"] for u in undone),
        "undone_details": undone,
        # committed edges re-aligned on their grown maps ('refined': the same merge, following them)
        "realignments": sum(r.kind == "refined" for r in reports),
        "radio_bytes": dict(bytes_sent),
        "events": [
            {
                "robot": r.robot,
                "stamp": r.stamp,
                "kind": r.kind,
                "peer": r.peer,
                "omega": r.omega,
                "reason": r.reason,
                # the step's transform (robot's map frame from the peer's): a refused proposal's too
                "T_robot_peer": [float(v) for v in r.T_robot_peer],
            }
            for r in sorted(reports, key=lambda r: (r.stamp, r.robot))
        ],
    }


def _view_error(rid: str, status, origin_at, view_point=None) -> tuple[str, float, float] | None:
    """(the cluster frame, m, rad): how far ``status``'s view puts ``rid``'s map frame from
    where the truth has it in that frame, at ``rid``'s origin or, where ``view_point(frame,
    rid)`` gives one (m, ``rid``'s frame; None: none), there; None if ``rid`` is its own frame
    or the truth lacks a start."""
    frame = status.cluster_frame or rid
    T_world_frame, T_world_robot = origin_at(frame, status.stamp), origin_at(rid, status.stamp)
    if frame == rid or T_world_frame is None or T_world_robot is None:
        return None
    T_true = true_relative(T_world_frame, T_world_robot)
    e_m, e_rad = transform_error(status.T_frame_robot, T_true)
    point = None if view_point is None else view_point(frame, rid)
    if point is not None:
        e_m = error_at_point(status.T_frame_robot, T_true, point)
    return frame, e_m, e_rad


def score_views(status_by_robot: dict, origin_at, params: ScoringParams, view_point=None) -> list[dict]:
    """The robots whose last view puts their own map frame more than the false-merge bound
    from where the truth has it in their cluster's frame (``T_frame_robot`` of the last status
    against ``origin_at``, as in ``score_merges``; at ``view_point`` where it gives one, see
    ``_view_error``)."""
    false = []
    for rid, history in sorted(status_by_robot.items()):
        seen = _view_error(rid, history[max(history)], origin_at, view_point) if history else None
        if seen is not None and is_false_merge(seen[1], seen[2], params):
            frame, e_m, e_rad = seen
            false.append({"robot": rid, "frame": frame, "error_m": e_m, "error_deg": math.degrees(e_rad)})
    return false


def false_view_episodes(
    status_by_robot: dict, origin_at, params: ScoringParams, view_point=None
) -> list[dict]:
    """Each time a robot's view was false (its map frame beyond the false-merge bound in its
    cluster's frame, as in ``score_views``), at any status of the run: from the first such
    status to the last one in a row (``until_s``), the largest error, and whether it lasted to
    the robot's last status (``at_end``). A wrong edge that is undone shows as an episode that
    ends; one that no check catches, as one that lasts."""
    episodes = []
    for rid, history in sorted(status_by_robot.items()):
        episode = None
        for seq in sorted(history):
            status = history[seq]
            seen = _view_error(rid, status, origin_at, view_point)
            if seen is None or not is_false_merge(seen[1], seen[2], params):
                episode = None
                continue
            frame, e_m, e_rad = seen
            if episode is None or episode["frame"] != frame:
                episode = {"robot": rid, "frame": frame, "from_s": status.stamp, "at_end": False}
                episode.update(max_error_m=0.0, max_error_deg=0.0)
                episodes.append(episode)
            episode["until_s"] = status.stamp
            episode["max_error_m"] = max(episode["max_error_m"], e_m)
            episode["max_error_deg"] = max(episode["max_error_deg"], math.degrees(e_rad))
        if episode is not None:
            episode["at_end"] = True
    return episodes


def disagreeing_in_contact(status_by_robot: dict, live, contact: dict, end_s: float, window_s: float) -> list:
    """Pairs of ``live`` robots whose last statuses hold different edge sets (``edges_digest``)
    although they were in radio contact (``contact``: pair -> last sim s) within ``window_s``
    of the end: anti-entropy had the chance and they still disagree."""
    last = {
        rid: history[max(history)].edges_digest
        for rid, history in status_by_robot.items()
        if history and rid in live
    }
    return [
        [a, b]
        for (a, b), t in sorted(contact.items())
        if a in last and b in last and last[a] != last[b] and t >= end_s - window_s
    ]


def contact_disagreements(status_by_robot: dict, contact_seqs: dict) -> list[dict]:
    """Each time two robots in radio contact held different edges (``edges_digest``): per
    pair, from the first tick of contact with different edges to the first tick in contact
    with the same (``resolved``), to the tick contact was lost (``interrupted``) or to the
    end (neither). ``contact_seqs``: pair -> the ticks the world had it in contact. Only
    ticks at which both reported a status count; a new start of either (its pid changes)
    interrupts an episode at its last status before, so a dead robot's time is not counted."""
    episodes = []
    for (a, b), in_contact in sorted(contact_seqs.items()):
        ha, hb = status_by_robot.get(a, {}), status_by_robot.get(b, {})
        start = last = pids = None
        for seq in sorted(set(ha) & set(hb)):
            stamp, differ = ha[seq].stamp, ha[seq].edges_digest != hb[seq].edges_digest
            started_again, pids = pids not in (None, (ha[seq].pid, hb[seq].pid)), (ha[seq].pid, hb[seq].pid)
            if started_again and start is not None:
                episodes.append(_episode(a, b, start, last, False, True))
                start = None
            if seq in in_contact and differ:
                start = stamp if start is None else start
            elif start is not None:
                resolved = seq in in_contact
                episodes.append(_episode(a, b, start, stamp, resolved, not resolved))
                start = None
            last = stamp
        if start is not None:
            episodes.append(_episode(a, b, start, last, False, False))
    return sorted(episodes, key=lambda e: (e["from_s"], e["pair"]))


def _episode(a, b, from_s, until_s, resolved, interrupted) -> dict:
    return {
        "pair": [a, b],
        "from_s": from_s,
        "until_s": until_s,
        "resolved": resolved,
        "interrupted": interrupted,
    }


def agreed_since(status_by_robot: dict) -> float | None:
    """The sim time from which every robot reporting a tick reported one cluster digest at it,
    to the end (None if they disagree at the last tick)."""
    by_seq: dict[int, tuple[float, set]] = {}
    for history in status_by_robot.values():
        for seq, status in history.items():
            stamp, digests = by_seq.setdefault(seq, (status.stamp, set()))
            digests.add(status.cluster_digest)
    since = None
    for seq in sorted(by_seq):
        stamp, digests = by_seq[seq]
        since = (stamp if since is None else since) if len(digests) == 1 else None
    return since


def score_clusters(status_by_robot: dict, robots: list[str]) -> dict:
    """Final clusters (from each robot's last status; members that disagree on the cluster's
    digest show as separate entries) and the first sim time at which every robot reported one
    cluster holding all of them."""
    final = {}
    for rid in robots:
        history = status_by_robot.get(rid, {})
        if not history:
            continue
        last = history[max(history)]
        members = tuple(last.cluster_members) or (rid,)
        final.setdefault((last.cluster_frame or rid, members, last.cluster_digest), []).append(rid)
    clusters = [
        {"frame": frame, "members": list(members), "digest": dig, "reported_by": sorted(by)}
        for (frame, members, dig), by in sorted(final.items())
    ]
    everyone = set(robots)
    seqs = set.intersection(*(set(status_by_robot.get(r, {})) for r in robots)) if robots else set()
    single = None
    for seq in sorted(seqs):
        if all(set(status_by_robot[r][seq].cluster_members) == everyone for r in robots):
            single = status_by_robot[robots[0]][seq].stamp
            break
    return {"final": clusters, "time_to_single_cluster_s": single if len(robots) > 1 else 0.0}
