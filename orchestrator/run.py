"""`clusterslam run` and `replay`: launch the world and N agents as processes, watch, stop,
collect, score and write the run folder.

``run_fleet`` reads as its steps: ``_prepare`` (the truth, the params file the children read,
their command lines), ``_watch`` (start them, wait until they are up, follow the run until a
stop condition), ``_collect`` (stop the world, ask each agent for its final trajectory and
map), ``_score``, then the run folder (``report.write_run_folder``).
"""

from __future__ import annotations

import signal
import sys
import time
import uuid
from contextlib import contextmanager
from dataclasses import dataclass, field, replace
from pathlib import Path

from agent.shell.node import agent_argv
from orchestrator import report as report_mod
from orchestrator.observer import Observer
from orchestrator.params import FleetParams, write_fleet_params
from orchestrator.processes import Child, python_module, stop_children
from orchestrator.replay_truth import ReplayTruth
from protocol import codec
from protocol.keys import Keys
from protocol.messages import MapSnapshot
from protocol.schema import ProtocolError
from worldsim.floorplan import load_world
from worldsim.process import world_argv


@dataclass
class _Fleet:
    """A prepared run: its params and folder, the truth it is scored on, the processes."""

    params: FleetParams
    out: Path
    ids: list[str]
    source_name: str
    observer: Observer
    children: list[Child]
    scorer: report_mod.Scorer | None
    replay: ReplayTruth | None
    curve: report_mod.CoverageCurve


@dataclass
class _Outcome:
    """How the watch ended: ``stop_reason`` (a normal stop) or ``failure`` (a process failed)."""

    stop_reason: str = ""
    failure: str | None = None
    interrupted: bool = False
    started_at_s: float = field(default_factory=time.monotonic)  # wall clock (monotonic)


def run_fleet(params: FleetParams, out: Path, progress=sys.stderr, summary_out=sys.stdout) -> int:
    """Run ``params`` as processes and write the run folder ``out``. Returns 0, 1 when a
    process failed, 130 when interrupted. A bad floor plan or log raises (FloorPlanError,
    CarmenError) before anything starts."""
    fleet = _prepare(params, out)
    try:
        with _interruptible() as interrupted:
            try:
                outcome = _watch(fleet, interrupted, progress)
                final_maps, final_trajectories = _collect(fleet)
            finally:
                stop_children(fleet.children, params.run.grace_s)
        wall_s = time.monotonic() - outcome.started_at_s
        rep, tracks = _score(fleet, outcome, final_maps, final_trajectories, wall_s)
        report_mod.write_run_folder(out, rep, fleet.observer, fleet.scorer, final_maps, tracks, fleet.replay)
    finally:
        fleet.observer.close()
    print(report_mod.summary(rep, out), file=summary_out)
    if outcome.failure:
        print(f"clusterslam run: error: {outcome.failure}", file=sys.stderr)
        return 1
    return 130 if outcome.interrupted else 0


# ----------------------------------------------------------------------------- the steps


def _prepare(params: FleetParams, out: Path) -> _Fleet:
    """The truth, the run folder with its params file, and the children's command lines. In
    a replay the log drives the robots: their agents never drive (``agent.robot.drive``)."""
    run = params.run
    replaying = bool(run.replay.log)
    if replaying and params.agent.robot.drive:
        params = replace(params, agent=replace(params.agent, robot=replace(params.agent.robot, drive=False)))
    plan = None if replaying else load_world(run.world)
    replay = ReplayTruth.load(run, params.world, params.score) if replaying else None
    ids = run.robot_ids
    out.mkdir(parents=True, exist_ok=True)
    params_file = out / "params.toml"
    write_fleet_params(params_file, params)
    keys = Keys(uuid.uuid4().hex[:12])
    observer = Observer(keys)
    connect = [observer.endpoint]
    children = [
        Child(
            "world",
            python_module(
                "worldsim.process", *world_argv(keys.run, connect, params_file, await_observer=True)
            ),
            out / "logs" / "world.log",
        )
    ]
    children += [
        Child(
            rid,
            python_module("agent.shell.node", *agent_argv(rid, keys.run, connect, params_file)),
            out / "logs" / f"{rid}.log",
        )
        for rid in ids
    ]
    return _Fleet(
        params=params,
        out=out,
        ids=ids,
        source_name=plan.name if plan else Path(run.replay.log).name,
        observer=observer,
        children=children,
        scorer=report_mod.Scorer(plan, params.score.truth_resolution_m) if plan else None,
        replay=replay,
        curve=report_mod.CoverageCurve(ids, run.map_every_s),
    )


def _watch(fleet: _Fleet, interrupted, progress) -> _Outcome:
    """Start the children, wait until they are up, then follow the run until it stops: the
    coverage target, the world's end (sim time limit, end of the log), every robot done and
    settled, a failed process, no sim progress, or an interruption."""
    run, observer, outcome = fleet.params.run, fleet.observer, _Outcome()
    for c in fleet.children:
        c.start()
    if fleet.replay:
        print(f"replay of {run.replay.log}: {fleet.replay.scans} scans; {fleet.replay.note}", file=progress)
    pacing = "lockstep" if run.lockstep else f"speed x{run.speed:g}"
    mode = fleet.params.agent.meeting.mode
    print(
        f"clusterslam run: {fleet.source_name}, robots {', '.join(fleet.ids)}, mode {mode}, "
        f"seed {run.seed}, {pacing}; logs in {fleet.out / 'logs'}",
        file=progress,
    )
    outcome.failure = _wait_ready(
        observer, fleet.children, ["world", *fleet.ids], run.ready_timeout_s, interrupted
    )
    if outcome.failure is None and not interrupted.flag:
        up_s = time.monotonic() - outcome.started_at_s
        print(f"ready: world and {len(fleet.ids)} agents up after {up_s:.1f} s", file=progress)
    last_print, last_progress, last_sim = 0.0, time.monotonic(), -1.0
    done_at = None  # sim s at which every robot was first seen done
    while outcome.failure is None and not interrupted.flag:
        time.sleep(run.watch_period_s)
        _take_maps(fleet)
        fleet.curve.score()
        coverage_f = fleet.curve.fraction
        sim_t = _sim_time(observer)
        now = time.monotonic()
        if sim_t > last_sim:
            last_sim, last_progress = sim_t, now
        if now - last_print >= run.progress_period_s:
            last_print = now
            print(
                _progress_line(now - outcome.started_at_s, sim_t, coverage_f, observer, fleet.ids),
                file=progress,
            )
        if fleet.scorer is not None and coverage_f and coverage_f[-1] >= run.until_coverage:
            outcome.stop_reason = f"coverage {coverage_f[-1]:.3f} >= {run.until_coverage}"
            break
        world = fleet.children[0]
        if world.poll() is not None:
            if world.exit_code == 0 and sim_t >= run.max_sim_time_s - 0.5:
                outcome.stop_reason = f"sim time limit {run.max_sim_time_s:g} s"
            elif world.exit_code == 0 and fleet.replay:
                outcome.stop_reason = "end of the log"
            else:
                outcome.failure = _crash(world)
            break
        crashed = [c for c in fleet.children[1:] if c.poll() is not None]
        if crashed:
            outcome.failure = _crash(crashed[0])
            break
        states = {s.state for s in observer.latest_status.values()}
        if len(observer.latest_status) == len(fleet.ids) and states == {"done"}:
            done_at = sim_t if done_at is None else done_at
            if sim_t >= done_at + run.settle_s:
                outcome.stop_reason = "every robot finished exploring"
                break
        else:
            done_at = None
        if now - last_progress > run.stall_timeout_s:
            outcome.failure = f"no sim progress for {run.stall_timeout_s:g} s (wall)"
            break
    if interrupted.flag:
        outcome.interrupted, outcome.stop_reason = True, "interrupted"
    return outcome


def _collect(fleet: _Fleet) -> tuple[dict, dict]:
    """(final maps, final trajectories) of the agents still up. The world stops first so the
    maps are final; each agent is asked for its trajectory (it solves its waiting loops) and
    then its map (drawn at that solution)."""
    stop_children(fleet.children[:1], fleet.params.run.grace_s)
    final_maps, final_trajectories = {}, {}
    for rid, c in zip(fleet.ids, fleet.children[1:], strict=True):
        if c.poll() is None:
            traj = fleet.observer.query_trajectory(rid, fleet.params.run.trajectory_query_timeout_s)
            if traj is not None:
                final_trajectories[rid] = traj
            snap = fleet.observer.query_map(rid, fleet.params.run.map_query_timeout_s)
            if snap is not None:
                final_maps[rid] = snap
    return final_maps, final_trajectories


def _score(
    fleet: _Fleet, outcome: _Outcome, final_maps: dict, final_trajectories: dict, wall_s: float
) -> tuple[dict, dict]:
    """(the report, each robot's tracks): the last snapshots and the final maps go on the
    coverage curve, then every figure is scored against the truth."""
    _take_maps(fleet)
    for rid, snap in final_maps.items():
        _score_map(fleet, rid, snap)
    fleet.curve.score(final=True)
    tracks = report_mod.robot_tracks(fleet.observer, fleet.ids, final_trajectories)
    rep = report_mod.build_report(
        params=fleet.params,
        plan_name=fleet.source_name,
        ids=fleet.ids,
        observer=fleet.observer,
        scorer=fleet.scorer,
        replay=fleet.replay,
        final_maps=final_maps,
        tracks=tracks,
        coverage=(fleet.curve.t_s, fleet.curve.fraction),
        wall_time_s=wall_s,
        exit_codes={c.name: c.exit_code for c in fleet.children},
        pids={c.name: c.pid for c in fleet.children},
        stop_reason=outcome.failure or outcome.stop_reason,
    )
    return rep, tracks


# ----------------------------------------------------------------------------- helpers


class _Interrupted:
    def __init__(self):
        self.flag = False

    def __call__(self, signum, frame):
        self.flag = True


@contextmanager
def _interruptible():
    """SIGINT and SIGTERM set a flag the watch looks at, instead of ending the process."""
    interrupted = _Interrupted()
    old = {s: signal.signal(s, interrupted) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield interrupted
    finally:
        for s, handler in old.items():
            signal.signal(s, handler)


def _take_maps(fleet: _Fleet) -> None:
    for rid, payload in fleet.observer.take_maps():
        snap = _decode_map(payload)
        if snap is not None and snap.robot == rid:
            _score_map(fleet, rid, snap)


def _score_map(fleet: _Fleet, rid: str, snap: MapSnapshot) -> None:
    if fleet.scorer is not None:
        fleet.curve.add(rid, snap.stamp, fleet.scorer.covered(snap, fleet.observer), snap.cluster_members)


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
