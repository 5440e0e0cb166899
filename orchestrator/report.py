"""report.json and the run folder: scores against ground truth, maps, trajectories."""

from __future__ import annotations

import math
from pathlib import Path
from typing import NamedTuple

import numpy as np

from agent.core.meeting.member_maps import MemberMap, fused_layer
from orchestrator import outputs, plots
from orchestrator.params import ReportParams
from orchestrator.run_page import run_page
from orchestrator.scoring import merges as merges_mod
from orchestrator.scoring import trajectory as scoring
from protocol import se2
from protocol.grid import CLAMP_LOGODDS, GridGeometry, occupancy_int8
from protocol.messages import MapSnapshot
from protocol.params import as_dict
from worldsim.floorplan import FloorPlan, truth_raster


def snapshot_geometry(s: MapSnapshot) -> GridGeometry:
    return GridGeometry(s.resolution, s.origin[0], s.origin[1], *s.occupancy.shape)


class Scorer:
    """Ground truth of one floor plan, for scoring maps (world frame)."""

    def __init__(self, plan: FloorPlan, resolution_m: float):
        self.raster = truth_raster(plan, resolution_m)
        rows, cols = np.nonzero(self.raster.reachable_free)
        self.free_xy = self.raster.geometry.center_of(rows, cols)

    def covered(self, snap: MapSnapshot, observer) -> np.ndarray:
        """Which truth free cells ``snap`` marks free (bool [n]), aligned through the truth."""
        T_world_map = map_origin(observer, snap.robot, snap.stamp)
        if T_world_map is None:
            return np.zeros(len(self.free_xy), bool)
        return scoring.covered_cells(self.free_xy, snap.occupancy, snapshot_geometry(snap), T_world_map)

    def coverage(self, snap: MapSnapshot, observer) -> float:
        return float(self.covered(snap, observer).mean()) if len(self.free_xy) else 0.0


class CoverageCurve:
    """Coverage of the best map over sim time, one point per snapshot slot (``map_every_s``).

    A cluster's map is its members' maps together: a truth cell counts if any member marks it
    free, with the membership each robot reported in its snapshot. ``fleet_fraction`` is the
    coverage of every robot's map together, as if the whole fleet were one cluster: what the
    fleet has explored, against which the best map shows what its merges made of it. A slot is
    scored once every robot has reported at or after it (a robot that skipped it counts with
    its previous map), so a lockstep run gives the same curve whatever the order snapshots
    arrive in."""

    def __init__(self, robots, map_every_s: float):
        self.robots, self.map_every_s = list(robots), map_every_s
        self.pending: dict[int, dict[str, tuple]] = {}
        self.latest: dict[str, tuple] = {}
        self.t_s: list[float] = []
        self.fraction: list[float] = []
        self.fleet_fraction: list[float] = []
        self.retired: set[str] = set()  # robots that died: their maps count only in a live cluster

    def retire(self, robot: str) -> None:
        """``robot`` reports no more: slots no longer wait for it, and its map counts only
        where a live robot's cluster holds it."""
        self.retired.add(robot)

    def add(self, robot: str, stamp: float, covered: np.ndarray, members) -> None:
        slot = int(round(stamp / self.map_every_s))
        self.pending.setdefault(slot, {})[robot] = (stamp, covered, tuple(members) or (robot,))

    def score(self, final: bool = False) -> None:
        """Score every slot that is complete (every pending slot when ``final``)."""
        reached = {
            r: math.inf
            if r in self.retired
            else max((s for s, e in self.pending.items() if r in e), default=-1)
            for r in self.robots
        }
        for slot in sorted(self.pending):
            if not final and any(reached[r] < slot for r in self.robots):
                break
            self.latest.update(self.pending.pop(slot))
            stamp = max(e[0] for e in self.latest.values())
            best = 0.0
            for rid, (_, _, members) in self.latest.items():
                if rid in self.retired:
                    continue
                union = np.zeros_like(self.latest[rid][1])
                for m in members:
                    if m in self.latest:
                        union |= self.latest[m][1]
                best = max(best, float(union.mean()) if len(union) else 0.0)
            explored = np.logical_or.reduce([e[1] for e in self.latest.values()])
            fleet = float(explored.mean()) if explored.size else 0.0
            if self.t_s and stamp <= self.t_s[-1]:
                self.fraction[-1] = max(self.fraction[-1], best)
                self.fleet_fraction[-1] = max(self.fleet_fraction[-1], fleet)
            else:
                self.t_s.append(float(stamp))
                self.fraction.append(best)
                self.fleet_fraction.append(fleet)


def cluster_maps(final_maps: dict[str, MapSnapshot], observer) -> dict[str, tuple]:
    """``fuse_clusters`` of the final maps, with the robots' latest statuses."""
    with observer.lock:
        status = dict(observer.latest_status)
    return fuse_clusters(final_maps, status)


def fuse_clusters(maps: dict[str, MapSnapshot], status: dict) -> dict[str, tuple]:
    """{frame robot: (occupancy int8, GridGeometry, members)}: each cluster's members' maps
    fused in the cluster frame through the transforms the robots reported in ``status``
    (robot -> its AgentStatus); a cluster of fewer than two maps is left out."""
    clusters: dict[str, list] = {}
    for rid, snap in sorted(maps.items()):
        s = status.get(rid)
        frame = s.cluster_frame if s is not None and s.cluster_frame else rid
        T = s.T_frame_robot if s is not None else (0.0, 0.0, 0.0)
        g = snapshot_geometry(snap)
        clusters.setdefault(frame, []).append((rid, MemberMap(snap.seq, snap.occupancy, g, ""), T))
    out = {}
    for frame, members in clusters.items():
        if len(members) < 2:
            continue
        res = members[0][1].geometry.resolution
        layer, _ = fused_layer(GridGeometry(res, 0.0, 0.0, 1, 1), [(m, T) for _, m, T in members], (frame,))
        if layer is not None:
            logodds = np.clip(layer.logodds, -CLAMP_LOGODDS, CLAMP_LOGODDS)
            out[frame] = (occupancy_int8(logodds), layer.geometry, [r for r, _, _ in members])
    return out


def odom_origin(observer, robot: str, stamp: float = math.inf):
    """T_world_odom of the start of ``robot``'s agent that was running at sim time ``stamp``
    (by default the latest): its odometry frame, from the truth (the map frame of its first
    start, which is its odometry frame at its first scan; a restart's odometry starts again,
    so a later start's is the truth's at that start's first status)."""
    with observer.lock:  # a robot spawned into the running world is in the frames from then on
        starts = _starts_by(observer, robot, stamp)
        frame = observer.truth.get(starts[-1][1]) if len(starts) > 1 else None
        if frame is None or robot not in frame.robots:
            frame = next((f for _, f in sorted(observer.truth.items()) if robot in f.robots), None)
    if frame is None:
        return None
    return frame.odom_origins[frame.robots.index(robot)]


def _starts_by(observer, robot: str, stamp: float) -> list:
    """``robot``'s process starts up to sim time ``stamp`` (at least its first); hold the lock."""
    every = observer.starts.get(robot, [])
    return [s for s in every if s[2] <= stamp] or every[:1]


def map_origin(observer, robot: str, stamp: float = math.inf):
    """T_world_map of the start of ``robot``'s agent that was running at sim time ``stamp``
    (by default the latest): the first start's is its odometry frame; a later start's map
    frame is where it put its first scan, T_world_robot (true, at that tick) * T_map_robot^-1."""
    with observer.lock:
        starts = _starts_by(observer, robot, stamp)
        start = starts[-1] if len(starts) > 1 else None
        frame = observer.truth.get(start[1]) if start is not None else None
    if start is None:
        return odom_origin(observer, robot, stamp)
    if frame is None or robot not in frame.robots:
        return None
    return se2.compose(frame.poses[frame.robots.index(robot)], se2.inverse(np.asarray(start[3], float)))


def trajectories(observer, robot: str, final=None):
    """Matched (t, estimated map-frame, odometry, true world-frame) poses by tick; t (s) is
    the source's time: the sim time, or a replay's log timestamps. The estimate is the
    robot's ``final`` Trajectory (its pose graph's last solution) where given, else its
    online belief at each scan's time (its status)."""
    with observer.lock:
        status = dict(observer.status.get(robot, {}))
        truth = dict(observer.truth)
    seqs = sorted(s for s in status if s in truth)
    if final is not None:
        row = {int(q): i for i, q in enumerate(final.seqs)}
        seqs = [s for s in seqs if s in row]
        est = final.poses[[row[s] for s in seqs]].reshape(-1, 3)
    else:
        est = np.array([status[s].pose for s in seqs]).reshape(-1, 3)
    t = np.array([truth[s].source_stamps[truth[s].robots.index(robot)] for s in seqs])
    odo = np.array([status[s].odom_pose for s in seqs]).reshape(-1, 3)
    tru = np.array([truth[s].poses[truth[s].robots.index(robot)] for s in seqs]).reshape(-1, 3)
    return t, est, odo, tru


class Tracks(NamedTuple):
    """A robot's matched poses (``trajectories``): ``scored`` is its final trajectory where it
    answered (``estimate`` 'final'), else its online belief; ``online`` always the latter."""

    estimate: str
    scored: tuple
    online: tuple


def robot_tracks(observer, ids, final_trajectories) -> dict[str, Tracks]:
    """``Tracks`` per robot, read once from the observer for the report and the run folder."""
    out = {}
    for rid in ids:
        final = final_trajectories.get(rid)
        out[rid] = Tracks(
            "final" if final is not None else "online",
            trajectories(observer, rid, final),
            trajectories(observer, rid),
        )
    return out


def _content_placement(T_world_map, placed: str, est, tru, replay, score) -> tuple:
    """(T_world_content, how it was found): where ``est``'s map content lies in the world,
    which its merges and views are scored on. A replay's T_world_map is that already; a fleet
    robot's is its true start pose, and its content the best rigid fit of its trajectory
    (``scoring.content_placement``) where that is well posed."""
    if replay is not None or T_world_map is None:
        return T_world_map, placed
    T = scoring.content_placement(est, tru, score.min_placement_poses, score.min_placement_spread_m)
    if T is None:
        return T_world_map, f"{placed} (too short a trajectory to fit)"
    rmse = scoring.ate_rmse(se2.transform_points(T, np.asarray(est)[:, :2]), np.asarray(tru)[:, :2])
    return T, f"best rigid fit of the trajectory to the truth at {len(est)} scans (rmse {rmse:.3f} m)"


def json_params(table):
    """A params table for JSON, which has no infinity: an infinite value is written "inf" or
    "-inf" (the run folder's params.toml keeps it as a number)."""
    if isinstance(table, dict):
        return {k: json_params(v) for k, v in table.items()}
    if isinstance(table, list):
        return [json_params(v) for v in table]
    if isinstance(table, float) and math.isinf(table):
        return "inf" if table > 0 else "-inf"
    return table


def finite_or_none(x):
    return None if x is None or (isinstance(x, float) and not math.isfinite(x)) else x


def build_report(
    *,
    params,
    plan_name,
    ids,
    observer,
    scorer,
    final_maps,
    tracks,
    coverage,
    wall_time_s,
    exit_codes,
    pids,
    stop_reason,
    mission_completed=False,
    replay=None,
) -> dict:
    """The report of a run; ``scorer`` (a floor plan's truth) is None for a log replay, whose
    ``replay`` (ReplayTruth) scores trajectories by the relation-based error instead. A
    robot's trajectory figures score ``tracks[rid].scored`` (its final trajectory, the pose
    graph's last solution, when it answered), the ``*_online`` ones its belief at each scan."""
    run = params.run
    t_s, frac, fleet_frac = coverage
    per_robot = {}
    odom_origins = {rid: odom_origin(observer, rid) for rid in ids}
    placements, pair_truths = {}, {}
    if replay is not None:
        estimates = {rid: tracks[rid].scored[:2] for rid in ids if odom_origins[rid] is not None}
        placements = replay.map_placements(estimates, odom_origins)
        pair_truths = replay.pair_truths(estimates)
    for rid in ids:
        s = observer.latest_status.get(rid)
        T_world_odom, T_world_map = odom_origins[rid], map_origin(observer, rid)
        (t, est, odo, tru), (t_on, est_on, _, tru_on) = tracks[rid].scored, tracks[rid].online
        placed = "odometry frame at the first scan"
        if rid in placements:
            T_world_map, placed = placements[rid]
        T_world_content, content_from = _content_placement(
            T_world_map, placed, est, tru, replay, params.score
        )
        ate = odo_ate = ate_aligned = ate_online = None
        # a reference solved from relations is not the world's truth frame (the odometry's)
        world_truth = replay is None or replay.relation_reference is None
        if T_world_map is not None and len(t) and world_truth:
            e = scoring.trajectory_errors(T_world_map, est, tru)
            ate, ate_aligned = e["known_start"], e["aligned"]
            odo_ate = scoring.trajectory_errors(T_world_odom, odo, tru)["known_start"]
            ate_online = scoring.trajectory_errors(T_world_map, est_on, tru_on)["known_start"]
        per_robot[rid] = {
            "estimate": tracks[rid].estimate,
            "ate_rmse_m": finite_or_none(ate),
            "ate_rmse_aligned_m": finite_or_none(ate_aligned),
            "ate_rmse_online_m": finite_or_none(ate_online),
            "odometry_ate_rmse_m": finite_or_none(odo_ate),
            "scans_processed": s.scans_processed if s else 0,
            "scans_dropped": s.scans_dropped if s else 0,
            "dropped_fraction": (s.scans_dropped / max(1, s.scans_processed + s.scans_dropped))
            if s
            else None,
            "bad_messages": s.bad_messages if s else 0,
            "vetoed_edges": s.vetoed_edges if s else 0,
            "rechecks": s.rechecks if s else 0,
            "signature_rejections": s.signature_rejections if s else 0,
            "unsigned_edges": s.unsigned_edges if s else 0,
            # its end's last correction of each edge it anchored (edge id: T_now_then)
            "anchor_corrections": {c.edge_id: list(c.T_now_then) for c in s.anchor_corrections} if s else {},
            "edges_digest": s.edges_digest if s else "",
            "cpu_s": s.cpu_s if s else None,
            "max_rss_mb": s.max_rss_mb if s else None,
            "pid": pids.get(rid),
            "final_state": s.state if s else None,
            "T_world_map": None if T_world_map is None else [float(v) for v in T_world_map],
            "T_world_odom": None if T_world_odom is None else [float(v) for v in T_world_odom],
            "T_world_map_from": placed,
            "T_world_content": None if T_world_content is None else [float(v) for v in T_world_content],
            "T_world_content_from": content_from,
            "coverage": (
                finite_or_none(scorer.coverage(final_maps[rid], observer))
                if rid in final_maps and scorer is not None
                else None
            ),
        }
        if replay is not None:
            per_robot[rid]["relations"] = replay.errors(rid, t, est)
            per_robot[rid]["relations_online"] = replay.errors(rid, t_on, est_on)
    with observer.lock:
        sim_time = max((m.stamp for m in observer.truth.values()), default=0.0)
        reports = list(observer.merges)
        contact = dict(observer.contact)
        contact_seqs = {pair: set(seqs) for pair, seqs in observer.contact_seqs.items()}
        history = {rid: dict(observer.status.get(rid, {})) for rid in ids}
    origins = {  # merges and views are scored where the maps' content lies
        rid: np.asarray(p["T_world_content"])
        for rid, p in per_robot.items()
        if p["T_world_content"] is not None
    }
    with observer.lock:  # a restarted robot's latest start: since when its final trajectory is
        latest_start_s = {rid: starts[-1][2] for rid, starts in observer.starts.items() if len(starts) > 1}
    fitted_latest = {rid for rid in latest_start_s if tracks[rid].estimate == "final"}

    def origin_at(robot: str, stamp: float):
        """The map frame a merge at ``stamp`` joined, where its content lies: a restarted
        robot's of the start then (an earlier start's at its start pose: no trajectory of it
        is kept)."""
        if robot not in latest_start_s:
            return origins.get(robot)
        if robot in fitted_latest and stamp >= latest_start_s[robot] and robot in origins:
            return origins[robot]
        return map_origin(observer, robot, stamp)

    def met_at(robot: str, stamp: float):
        """Where the robot's map lay in the world while it met a peer at ``stamp``, as its map
        was then (its beliefs just before; a simulated run's truth only)."""
        t, est, _, tru = tracks[robot].online
        return merges_mod.local_placement(t, est, tru, stamp, params.score.meeting_window_s)

    def met_final_at(robot: str, stamp: float):
        """The same part of the robot's map where its final map holds it."""
        t, est, _, tru = tracks[robot].scored
        return merges_mod.local_placement(t, est, tru, stamp, params.score.meeting_window_s)

    def where_maps_meet(frame: str, robot: str):
        """Where a replay's merge of, or view of, ``robot``'s map in ``frame``'s is judged:
        where the two maps meet, the middle of the robot's poses related to the frame robot's
        (``PairTruth.centroid_b``); None (at the robot's origin) without such relations or in
        a simulated run."""
        truth = pair_truths.get((frame, robot))
        return None if truth is None else truth.centroid_b

    sent = {
        rid: (observer.latest_status[rid].radio_bytes_sent if rid in observer.latest_status else 0)
        for rid in ids
    }
    final_corrections = {  # each end's last word on how its SLAM moved its edges' anchors
        (edge_id, rid): tuple(D)
        for rid, p in per_robot.items()
        for edge_id, D in p["anchor_corrections"].items()
    }
    rep = {
        "world": plan_name,
        "robots": ids,
        "seed": run.seed,
        "timing": "lockstep" if run.lockstep else f"speed x{run.speed:g}",
        "sim_time_s": sim_time,
        "wall_time_s": wall_time_s,
        "stop_reason": stop_reason,
        "mission_completed": mission_completed,
        "events": list(observer.events),
        "coverage": {"t_s": t_s, "fraction": frac, "fleet_fraction": fleet_frac},
        "time_to_coverage_s": {
            f"{k:g}": scoring.time_to_fraction(t_s, frac, k) for k in params.score.coverage_targets
        },
        "time_to_fleet_coverage_s": {
            f"{k:g}": scoring.time_to_fraction(t_s, fleet_frac, k) for k in params.score.coverage_targets
        },
        "per_robot": per_robot,
        "mode": params.agent.meeting.mode,
        "params": json_params(as_dict(params)),
        "merges": merges_mod.score_merges(
            reports,
            origin_at,
            sent,
            params.score,
            met_at=met_at if scorer is not None else None,
            met_final_at=met_final_at if scorer is not None else None,
            overlap_at=where_maps_meet,
            corrections=final_corrections if params.agent.meeting.recheck.follow_anchors else {},
        ),
        "clusters": {
            **merges_mod.score_clusters(history, ids),
            "false_views": merges_mod.score_views(history, origin_at, params.score, where_maps_meet),
            "false_view_episodes": merges_mod.false_view_episodes(
                history, origin_at, params.score, where_maps_meet
            ),
            "agreed_since_s": merges_mod.agreed_since(history),
            "disagreeing_in_contact": merges_mod.disagreeing_in_contact(
                history,
                {rid for rid in ids if exit_codes.get(rid) in (None, 0)},
                contact,
                sim_time,
                params.score.contact_window_s,
            ),
            "contact_disagreements": merges_mod.contact_disagreements(history, contact_seqs),
        },
        "exit_codes": exit_codes,
        "pids": pids,
        "observer_bad_messages": observer.bad_messages,
        "frames": "trajectories/*.tum are in the world frame (estimated ones through "
        "per_robot.<id>.T_world_map, found as T_world_map_from says); "
        "<robot>.tum is the final trajectory (the pose graph's last solution), <robot>.online.tum "
        "the belief at each scan's time",
    }
    if replay is not None:
        rep["replay"] = {
            "log": run.replay.log,
            "scans": replay.scans,
            "source": replay.note,
            "time": "trajectories/*.tum carry the log's timestamps",
        }
    return rep


def write_run_folder(
    out: Path,
    rep: dict,
    observer,
    scorer: Scorer | None,
    final_maps,
    tracks,
    page_params: ReportParams,
    replay=None,
) -> None:
    (out / "maps").mkdir(parents=True, exist_ok=True)
    (out / "trajectories").mkdir(parents=True, exist_ok=True)
    for rid, snap in final_maps.items():
        outputs.write_ros_map(out / "maps" / rid, snap.occupancy, snapshot_geometry(snap))
    for frame, (occ, geometry, _members) in cluster_maps(final_maps, observer).items():
        outputs.write_ros_map(out / "maps" / f"cluster-{frame}", occ, geometry)
    drawn, errors = {}, {}  # errors: {robot: (t_s, position error m)}
    for rid in rep["robots"]:
        T_world_map = rep["per_robot"][rid]["T_world_map"]
        (t, est, _, tru), (t_on, est_on, _, _) = tracks[rid].scored, tracks[rid].online
        if T_world_map is None or not len(t):
            continue
        est_world = se2.compose(np.asarray(T_world_map)[None, :], est)
        outputs.write_tum(out / "trajectories" / f"{rid}.tum", t, est_world)
        outputs.write_tum(
            out / "trajectories" / f"{rid}.online.tum",
            t_on,
            se2.compose(np.asarray(T_world_map)[None, :], est_on),
        )
        if replay is None:
            outputs.write_tum(out / "trajectories" / f"{rid}.truth.tum", t, tru)
        drawn[rid] = (tru[:, :2], est_world[:, :2])
        if replay is None:
            errors[rid] = (t, np.linalg.norm(est_world[:, :2] - tru[:, :2], axis=1))
    if replay is not None:
        for rid, ref in replay.references.items():
            outputs.write_tum(out / "trajectories" / f"{rid}.reference.tum", ref.t_s, ref.poses)
    if scorer is not None:
        r = scorer.raster
        outputs.write_truth_png(out / "truth.png", r.occupied, r.reachable_free, r.geometry, drawn)
    outputs.write_json(out / "report.json", rep)
    write_report_page(out, rep, errors, page_params)


def write_report_page(out: Path, rep: dict, errors: dict, params: ReportParams) -> None:
    """``out``/report.html: the charts drawn from ``rep`` and ``errors`` ({robot: (t_s,
    position error m)}), the maps and truth.png the folder already holds."""
    commits_s = [e["stamp"] for e in rep["merges"]["events"] if e["kind"] == "committed"]
    timeline = plots.merge_timeline_chart(
        rep["robots"], rep["merges"]["events"], rep["events"], rep["sim_time_s"], params
    )
    figures = {"timeline": timeline}
    if "replay" not in rep:
        cov = rep["coverage"]
        targets = [float(k) for k in rep["time_to_coverage_s"]]
        figures["coverage"] = plots.coverage_chart(cov["t_s"], cov["fraction"], targets, commits_s, params)
    if errors:
        figures["position_error"] = plots.position_error_chart(errors, params)
    if (out / "truth.png").is_file():
        figures["truth"] = (out / "truth.png").read_bytes()
    for png in sorted((out / "maps").glob("*.png")):
        figures[f"maps/{png.stem}"] = png.read_bytes()
    (out / "report.html").write_text(run_page(rep, figures), encoding="utf-8")


SUMMARY_EVENTS = (
    "killed",
    "frozen",
    "thawed",
    "died",
    "restarted",
    "silent",
    "answering",
    "chaos",
)  # the rest stays in report.json


def summary(rep: dict, out: Path) -> str:
    mission = "mission completed" if rep["mission_completed"] else "mission not completed"
    lines = [
        f"run finished ({rep['stop_reason']}; {mission}): sim {rep['sim_time_s']:.1f} s = "
        f"{rep['sim_time_s'] / 60:.2f} min, wall {rep['wall_time_s']:.1f} s"
    ]
    for e in rep["events"]:
        if e["kind"] in SUMMARY_EVENTS:
            lines.append(f"  at {e['t_s']:.1f} s: {e['who']} {e['kind']}: {e['detail']}")
    frac = rep["coverage"]["fraction"]
    ttc = rep["time_to_coverage_s"]
    if "replay" not in rep:
        lines.append(f"coverage {100 * frac[-1]:.1f}%" if frac else "coverage: no map received")
        fleet = rep["coverage"]["fleet_fraction"]
        parts = [("", ttc)]
        if fleet:
            parts.append(
                (f"every robot's map together {100 * fleet[-1]:.1f}%, ", rep["time_to_fleet_coverage_s"])
            )
        for what, times in parts:
            lines[-1] += f"; {what}time to " + ", ".join(
                f"{float(k):.0%}: {'-' if v is None else f'{v / 60:.2f} min'}" for k, v in times.items()
            )
    for rid, p in rep["per_robot"].items():
        ate = "-" if p["ate_rmse_m"] is None else f"{p['ate_rmse_m']:.3f} m"
        odo = "-" if p["odometry_ate_rmse_m"] is None else f"{p['odometry_ate_rmse_m']:.3f} m"
        lines.append(
            f"  {rid}: ATE {ate} ({p['estimate']}; odometry alone {odo}), {p['scans_processed']} scans, "
            f"{p['scans_dropped']} dropped, cpu {p['cpu_s'] or 0:.1f} s, "
            f"rss {p['max_rss_mb'] or 0:.0f} MB, exit {rep['exit_codes'].get(rid)}"
        )
        scored = [(p["estimate"], p.get("relations"))]
        if p["estimate"] != "online":
            scored.append(("online", p.get("relations_online")))
        for label, rel in scored:
            if rel:
                lines.append(
                    f"      relation error ({label}) {rel['trans_error_mean_m']:.3f} +- "
                    f"{rel['trans_error_std_m']:.3f} m, {rel['rot_error_mean_deg']:.2f} +- "
                    f"{rel['rot_error_std_deg']:.2f} deg ({rel['count']} relations, "
                    f"{rel['missing']} not covered)"
                )
    m = rep["merges"]
    if m["data_exchanges"] or m["successful_transformations"]:
        # a view that not every member reports names its reporters, as the progress lines do
        clusters = ", ".join(
            "+".join(c["members"])
            + ("" if set(c["reported_by"]) == set(c["members"]) else f" (by {', '.join(c['reported_by'])})")
            for c in rep["clusters"]["final"]
        )
        t1 = rep["clusters"]["time_to_single_cluster_s"]
        lines.append(
            f"merges: {m['successful_transformations']} of {m['data_exchanges']} exchanges, "
            f"{m['false_merges']} false"
            + (
                f", {m['stale_edges']} right when made but off on the final maps (stale)"
                if m.get("stale_edges")
                else ""
            )
            + (
                f", {m['undone']} undone after the commit ({m['undone_right_merges']} of them right)"
                if m.get("undone")
                else ""
            )
            + f"; clusters {clusters}"
            + (f" (one cluster at {t1 / 60:.2f} min)" if t1 else "")
        )
    kernel = rep.get("kernel")
    if kernel is not None:
        frac = kernel["dropped_fraction"]
        lines.append(
            f"kernel: dropped {kernel['dropped_packets']} of {kernel['seen_packets']} robot-pair packets"
            + (f" ({frac:.3f})" if frac is not None else "")
            + f", {kernel['robot_link']} links, loss from {kernel['loss_from']}"
        )
    recording = rep.get("recording")
    if recording is not None:
        lines.append(
            f"recording: {recording['file']}: {recording['messages']} messages on {len(recording['topics'])} "
            f"topics, {recording['dropped_messages']} dropped"
            + (f"; failed: {recording['error']}" if recording["error"] else "")
        )
    truth = (
        f"  truth: {out / 'truth.png'}" if "replay" not in rep else f"  trajectories: {out / 'trajectories'}"
    )
    lines.append(f"page: {out / 'report.html'}")
    lines.append(f"report: {out / 'report.json'}  maps: {out / 'maps'}{truth}")
    return "\n".join(lines)
