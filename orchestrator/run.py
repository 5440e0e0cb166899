"""`clusterslam run`: launch the world and N agents as processes, watch, stop, report."""

from __future__ import annotations

import signal
import sys
import time
import uuid
from dataclasses import dataclass
from pathlib import Path

from orchestrator import report as report_mod
from orchestrator.observer import Observer
from orchestrator.processes import Child, python_module, stop_children
from orchestrator.replay_truth import ReplayTruth
from protocol import codec
from protocol.keys import Keys
from protocol.messages import MapSnapshot
from protocol.schema import ProtocolError
from worldsim.floorplan import load_world


@dataclass(frozen=True)
class RunConfig:
    """What `clusterslam run` was asked to do."""

    world: str  # built-in name or floor-plan file
    robots: int  # fleet size, ids r1..rN
    seed: int  # seeds the world (all randomness of the run)
    lockstep: bool  # deterministic: a tick advances when every agent has acted
    speed: float  # times real time, when not lockstep
    max_sim_time: float  # s of sim time
    until_coverage: float | None  # stop when the best map covers this fraction
    out: Path
    mode: str = "single"  # merging: single (none), basic (Birk and Carpin), clustered (the thesis)
    alpha: float = 7.0  # clustered: gate std k = alpha * grid cell size (thesis Table 5.1)
    radio_loss: float = 0.02  # packet loss of every radio link at short range in line of sight
    radio_range: float = 15.0  # m
    sight_range: float = 10.0  # m, range of the peer detector in line of sight
    cuts: tuple = ()  # chaos: (a, b, from s, until s) radio cuts between robot pairs
    log: str | None = None  # replay this CARMEN log instead of simulating ``world``
    reference: str | None = None  # replay: a corrected log of the same run (the reference)
    poses_are_reference: bool = False  # replay: the log is corrected; synthesize its odometry
    on_error: str = "fail"  # replay: malformed log lines stop the run (fail) or are skipped
    relations: str | None = None  # replay: a Kuemmerle relations file to score on (else built)
    map_every_s: float | None = None  # sim s between map snapshots; None: SIM_MAP_EVERY_S, or
    # REPLAY_MAP_EVERY_S in a replay
    ready_timeout_s: float = 60.0
    stall_timeout_s: float = 60.0  # wall s without sim progress before giving up
    grace_s: float = 5.0  # SIGTERM -> SIGKILL
    settle_s: float = 10.0  # sim s the world runs on once every robot is done, so map shares
    # and cluster states in flight arrive before the stop


SIM_MAP_EVERY_S = 2.0  # the coverage curve's sampling
REPLAY_MAP_EVERY_S = 30.0  # a replay has no coverage to sample (no floor plan): its snapshots
# only serve a live view, and at 2 s of a sparse log's time they cost
# a fifth of the agent's CPU (intel: a snapshot at nearly every scan)


def snapshot_interval_s(cfg: RunConfig) -> float:
    """Sim s between the agents' map snapshots in the run ``cfg``."""
    if cfg.map_every_s is not None:
        return cfg.map_every_s
    return REPLAY_MAP_EVERY_S if cfg.log else SIM_MAP_EVERY_S


def robot_ids(n: int) -> list[str]:
    return [f"r{i}" for i in range(1, n + 1)]


class _Interrupted:
    def __init__(self):
        self.flag = False

    def __call__(self, signum, frame):
        self.flag = True


def run_fleet(cfg: RunConfig, progress=sys.stderr, summary_out=sys.stdout) -> int:
    # A bad floor plan or log raises (FloorPlanError, CarmenError) before anything starts.
    plan = None if cfg.log else load_world(cfg.world)
    replay = ReplayTruth.load(cfg) if cfg.log else None
    source_name = plan.name if plan else Path(cfg.log).name
    ids = robot_ids(cfg.robots)
    keys = Keys(uuid.uuid4().hex[:12])
    cfg.out.mkdir(parents=True, exist_ok=True)
    scorer = report_mod.Scorer(plan) if plan else None
    observer = Observer(keys)
    common = ["--run", keys.run, "--connect", observer.endpoint]
    if cfg.log:
        world_args = ["--log", cfg.log, "--on-error", cfg.on_error]
        world_args += ["--reference", cfg.reference] if cfg.reference else []
        world_args += ["--poses-are-reference"] if cfg.poses_are_reference else []
    else:
        world_args = ["--world", cfg.world]
    world_args += [
        "--robots",
        str(cfg.robots),
        "--seed",
        str(cfg.seed),
        "--max-sim-time",
        str(cfg.max_sim_time),
        "--await-observer",
        "--ready-timeout",
        str(cfg.ready_timeout_s),
        "--radio-loss",
        str(cfg.radio_loss),
        "--radio-range",
        str(cfg.radio_range),
        "--sight-range",
        str(cfg.sight_range),
    ]
    for a, b, t0, t1 in cfg.cuts:
        world_args += ["--cut", f"{a}:{b}:{t0:g}:{t1:g}"]
    world_args += ["--lockstep"] if cfg.lockstep else ["--speed", str(cfg.speed)]
    children = [
        Child(
            "world", python_module("worldsim.process", *world_args, *common), cfg.out / "logs" / "world.log"
        )
    ]
    for rid in ids:
        children.append(
            Child(
                rid,
                python_module(
                    "agent.shell.node",
                    "--id",
                    rid,
                    "--map-every",
                    str(snapshot_interval_s(cfg)),
                    "--mode",
                    cfg.mode,
                    "--alpha",
                    str(cfg.alpha),
                    "--seed",
                    str(cfg.seed * 1000 + int(rid[1:])),
                    *(["--no-explore"] if cfg.log else []),
                    *(["--lockstep"] if cfg.lockstep else []),
                    *common,
                ),
                cfg.out / "logs" / f"{rid}.log",
            )
        )

    interrupted = _Interrupted()
    old_int = signal.signal(signal.SIGINT, interrupted)
    old_term = signal.signal(signal.SIGTERM, interrupted)
    t0 = time.monotonic()
    stop_reason, failure = "", None
    curve = report_mod.CoverageCurve(ids, snapshot_interval_s(cfg))

    def score(rid, snap):
        if scorer is not None:
            curve.add(rid, snap.stamp, scorer.covered(snap, observer), snap.cluster_members)

    try:
        for c in children:
            c.start()
        if replay:
            print(f"replay of {cfg.log}: {replay.scans} scans; {replay.note}", file=progress)
        print(
            f"clusterslam run: {source_name}, robots {', '.join(ids)}, mode {cfg.mode}, seed {cfg.seed}, "
            f"{'lockstep' if cfg.lockstep else f'speed x{cfg.speed:g}'}; logs in {cfg.out / 'logs'}",
            file=progress,
        )
        failure = _wait_ready(observer, children, ["world", *ids], cfg.ready_timeout_s, interrupted)
        if failure is None and not interrupted.flag:
            print(f"ready: world and {len(ids)} agents up after {time.monotonic() - t0:.1f} s", file=progress)
        last_print, last_progress, last_sim = 0.0, time.monotonic(), -1.0
        done_at = None  # sim s at which every robot was first seen done
        while failure is None and not interrupted.flag:
            time.sleep(0.1)
            for rid, payload in observer.take_maps():
                snap = _decode_map(payload)
                if snap is not None and snap.robot == rid:
                    score(rid, snap)
            curve.score()
            coverage_f = curve.fraction
            sim_t = _sim_time(observer)
            now = time.monotonic()
            if sim_t > last_sim:
                last_sim, last_progress = sim_t, now
            if now - last_print >= 2.0:
                last_print = now
                print(_progress_line(now - t0, sim_t, coverage_f, observer, ids), file=progress)
            if cfg.until_coverage is not None and coverage_f and coverage_f[-1] >= cfg.until_coverage:
                stop_reason = f"coverage {coverage_f[-1]:.3f} >= {cfg.until_coverage}"
                break
            world = children[0]
            if world.poll() is not None:
                if world.exit_code == 0 and cfg.log:
                    stop_reason = "end of the log"
                    break
                if world.exit_code == 0 and sim_t >= cfg.max_sim_time - 0.5:
                    stop_reason = f"sim time limit {cfg.max_sim_time:g} s"
                    break
                failure = _crash(world)
                break
            crashed = [c for c in children[1:] if c.poll() is not None]
            if crashed:
                failure = _crash(crashed[0])
                break
            states = {s.state for s in observer.latest_status.values()}
            if len(observer.latest_status) == len(ids) and states == {"done"}:
                done_at = sim_t if done_at is None else done_at
                if sim_t >= done_at + cfg.settle_s:
                    stop_reason = "every robot finished exploring"
                    break
            else:
                done_at = None
            if now - last_progress > cfg.stall_timeout_s:
                failure = f"no sim progress for {cfg.stall_timeout_s:g} s (wall)"
                break
        if interrupted.flag:
            stop_reason = "interrupted"
        # Stop the world first so the maps are final, then ask every agent for its trajectory
        # (it solves its waiting loops) and then its map (drawn at that solution).
        stop_children(children[:1], cfg.grace_s)
        final_maps, final_trajectories = {}, {}
        for rid, c in zip(ids, children[1:], strict=True):
            if c.poll() is None:
                traj = observer.query_trajectory(rid)
                if traj is not None:
                    final_trajectories[rid] = traj
                snap = observer.query_map(rid)
                if snap is not None:
                    final_maps[rid] = snap
    finally:
        stop_children(children, cfg.grace_s)
        signal.signal(signal.SIGINT, old_int)
        signal.signal(signal.SIGTERM, old_term)
    wall = time.monotonic() - t0
    for rid, payload in observer.take_maps():
        snap = _decode_map(payload)
        if snap is not None and snap.robot == rid:
            score(rid, snap)
    for rid, snap in final_maps.items():
        score(rid, snap)
    curve.score(final=True)
    tracks = report_mod.robot_tracks(observer, ids, final_trajectories)
    rep = report_mod.build_report(
        cfg=cfg,
        plan_name=source_name,
        ids=ids,
        observer=observer,
        scorer=scorer,
        replay=replay,
        final_maps=final_maps,
        tracks=tracks,
        coverage=(curve.t_s, curve.fraction),
        wall_time_s=wall,
        exit_codes={c.name: c.exit_code for c in children},
        pids={c.name: c.pid for c in children},
        stop_reason=failure or stop_reason,
    )
    report_mod.write_run_folder(cfg.out, rep, observer, scorer, final_maps, tracks, replay)
    observer.close()
    print(report_mod.summary(rep, cfg.out), file=summary_out)
    if failure:
        print(f"clusterslam run: error: {failure}", file=sys.stderr)
        return 1
    return 130 if interrupted.flag else 0


def _wait_ready(observer, children, names, timeout_s, interrupted) -> str | None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline and not interrupted.flag:
        crashed = [c for c in children if c.poll() is not None]
        if crashed:
            return _crash(crashed[0])
        with observer.lock:
            missing = [n for n in names if n not in observer.alive]
        if not missing:
            return None
        time.sleep(0.05)
    if interrupted.flag:
        return None
    with observer.lock:
        missing = [n for n in names if n not in observer.alive]
    return f"not ready after {timeout_s:g} s: {', '.join(missing)}"


def _crash(c: Child) -> str:
    kind = "world" if c.name == "world" else f"agent {c.name}"
    code = c.exit_code
    how = f"killed by signal {-code}" if code is not None and code < 0 else f"exited with code {code}"
    tail = c.last_lines()
    return f"{kind} (pid {c.pid}) {how}" + (f": {tail}" if tail else "")


def _decode_map(payload: bytes) -> MapSnapshot | None:
    try:
        return codec.decode(payload, MapSnapshot)
    except ProtocolError as e:
        print(f"observer: bad map snapshot: {e}", file=sys.stderr)
        return None


def _sim_time(observer) -> float:
    with observer.lock:
        return max((m.stamp for m in observer.latest_status.values()), default=0.0)


def _progress_line(wall, sim_t, coverage_f, observer, ids) -> str:
    cov = f"{100 * coverage_f[-1]:5.1f}%" if coverage_f else "  -  "
    parts = []
    with observer.lock:
        for rid in ids:
            s = observer.latest_status.get(rid)
            parts.append(
                f"{rid} {s.state} {s.scans_processed} scans/{s.scans_dropped} dropped" if s else f"{rid} -"
            )
    return f"[wall {wall:6.1f} s] sim {sim_t:7.1f} s ({sim_t / 60:5.2f} min)  coverage {cov}  " + "; ".join(
        parts
    )
