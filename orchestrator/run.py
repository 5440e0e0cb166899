"""`clusterslam run` and `replay`: launch the world and N agents as processes, watch, stop,
collect, score and write the run folder.

``run_fleet`` reads as its steps: ``_prepare`` (the truth, the params file the children read,
their command lines), ``_watch`` (start them, wait until they are up, follow the run until a
stop condition), ``_collect`` (stop the world, ask each agent for its final trajectory and
map), ``_score``, then the run folder (``report.write_run_folder``).

An agent that dies is reported (an event: who, when, why) and, by ``run.on_crash``, the run
goes on without it or stops. The exit code says how the mission went: 0 it completed (the
coverage target; a replay: the end of its log), 3 the run ended without completing it (the
sim time limit, or every robot done below the target), 1 a process failed (the world, every
agent, or an agent with ``--on-crash stop``) or the run stalled, 130 interrupted.
"""

from __future__ import annotations

import datetime
import json
import math
import os
import resource
import shutil
import signal
import subprocess
import sys
import time
import uuid
from contextlib import contextmanager
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import BinaryIO

import numpy as np

from agent.core.explore.explorer import FINISHED
from agent.shell.node import agent_argv
from orchestrator import netns
from orchestrator import report as report_mod
from orchestrator.faults import action_problem, apply_link_fault, link_fault, load_fleet_chaos, record_heal
from orchestrator.fleet_keys import certificate_hosts, init_fleet
from orchestrator.kernel_links import KernelLinks, missing_robot_links, socket_links, world_loss_changes
from orchestrator.observer import Observer
from orchestrator.outputs import write_json
from orchestrator.params import FleetParams, write_fleet_params
from orchestrator.processes import Child, python_module, stop_children
from orchestrator.progress import Console, Story
from orchestrator.replay_truth import ReplayTruth
from orchestrator.router import router_argv
from orchestrator.view.feed import Feed
from protocol import codec
from protocol.chaos import CONTROL_FILE, LINK_ACTIONS, control_action, unknown_robots_problem
from protocol.fleet import (
    ORCHESTRATOR,
    ROUTER,
    WORLD,
    FleetError,
    Identity,
    check_member_files,
    load_roster,
    member_files,
)
from protocol.keys import Keys
from protocol.lifetime import INCARNATION_LOW_BITS, StopSignal, new_incarnation
from protocol.messages import MapSnapshot, Restart, Spawn
from protocol.net import default_listen
from protocol.params import ParamsError
from protocol.schema import ProtocolError
from worldsim.floorplan import FloorPlan, load_world
from worldsim.process import world_argv
from worldsim.resume import resume_table, world_resume

INCARNATION_STREAM = 0x1AC  # the run seed's generator stream of agent incarnations
KILL_WAIT_S = 5.0  # wall s a chaos kill waits for the process to end (SIGKILL: at once)
EXIT_COMPLETED = 0
EXIT_FAILED = 1
EXIT_NOT_COMPLETED = 3
EXIT_INTERRUPTED = 130
THROWAWAY_FLEET = "fleet"  # a secure run without run.fleet makes its fleet in this subfolder


@dataclass
class _Fleet:
    """A prepared run: its params and folder, the truth it is scored on, the processes."""

    params: FleetParams
    out: Path
    ids: list[str]
    source_name: str
    plan: FloorPlan | None  # None: a log replay
    observer: Observer
    children: list[Child]
    scorer: report_mod.Scorer | None
    replay: ReplayTruth | None
    curve: report_mod.CoverageCurve
    holds: bool = False  # the lockstep world holds at snapshot intervals for the run's decisions
    starts: _AgentStarts | None = None
    chaos: list = field(default_factory=list)  # the chaos scenario's actions still to come, by time
    heals: list = field(default_factory=list)  # the link faults sent whose end is still to come
    link_faults: list = field(default_factory=list)  # every link fault sent (a resumed world's)
    spawn_poses: dict[str, tuple] = field(default_factory=dict)  # robot -> where it was spawned
    world_restarts: int = 0
    world_links: tuple = ((), ())  # the world's (listen, connect): a restarted world's too
    thaws: list = field(default_factory=list)  # (sim s, robot, pid) of the frozen agents
    force_restart: set[str] = field(default_factory=set)  # killed to be started again
    restarting: dict[str, int] = field(default_factory=dict)  # robot -> its new start's pid
    dead: set[str] = field(default_factory=set)  # the agents that have died
    map_seqs: dict[str, int] = field(default_factory=dict)  # each robot's latest map snapshot taken
    kernel: KernelLinks | None = None  # a --netns run's robot links in the kernel
    router: Child | None = None  # a --secure --netns run's router, every link through it
    kernel_faults: list = field(default_factory=list)  # (sim s, "cut" | "heal", a, b) still to come
    kernel_links: list = field(default_factory=list)  # the namespace's sockets once the links are up
    kernel_log: list = field(default_factory=list)  # each kernel fault as taken, the pair's counters before
    kernel_follows_world: bool = False  # the world's link table drives the kernel's loss
    kernel_started: bool = False  # the kernel's loss has started (every robot link was up)
    kernel_updates: int = 0  # nft transactions that followed the world
    view: Feed | None = None  # what the live page reads (--view)

    @property
    def routers(self) -> list[Child]:
        return [] if self.router is None else [self.router]


@dataclass
class _Outcome:
    """How the watch ended: ``stop_reason`` (a normal stop) or ``failure`` (a process failed);
    ``completed``: the mission was (the coverage target, or a replay's end of the log)."""

    stop_reason: str = ""
    failure: str | None = None
    completed: bool = False
    interrupted: bool = False
    started_at_s: float = field(default_factory=time.monotonic)  # wall clock (monotonic)


def run_fleet(
    params: FleetParams,
    out: Path,
    progress=sys.stderr,
    summary_out=sys.stdout,
    record: BinaryIO | None = None,
    view=None,
) -> int:
    """Run ``params`` as processes and write the run folder ``out`` (and with ``record``, a
    file open for writing, the run's MCAP recording, closed before the run's scoring; with
    ``view``, a bound ``view.server.ViewServer``, the live page, served until the run's
    processes are stopped). Returns 0, 1 when a process failed, 130 when interrupted. A bad
    floor plan, log or fleet raises (FloorPlanError, CarmenError, FleetError) before anything
    starts."""
    if params.run.netns:
        netns.enter_private_namespace()  # before any socket: the fleet starts inside
    recorder = _recorder(params, record) if record is not None else None
    try:
        fleet = _prepare(params, out, tap=recorder.offer if recorder is not None else None)
    except BaseException:
        if recorder is not None:
            recorder.close({})
        if view is not None:
            view.close()
        raise
    if view is not None:
        fleet.view = _view_feed(fleet)
        view.serve(fleet.view)
    if recorder is not None:
        recorder.start(fleet.observer, fleet.scorer.raster if fleet.scorer is not None else None)
    control_file = out / CONTROL_FILE  # where `clusterslam ctl` finds this run while it runs
    control = {"run": fleet.observer.keys.run, "endpoint": fleet.observer.endpoint}
    if fleet.router is not None:  # ctl links to the router as a client, like the run's processes
        control["client"] = True
    if fleet.params.run.secure:  # ctl links with the orchestrator's certificate
        control["fleet"] = fleet.params.run.fleet
    if params.run.netns:  # ctl enters the namespace through this process
        control["netns_pid"] = os.getpid()
    control_file.write_text(json.dumps(control))
    try:
        with _interruptible() as interrupted:
            final_maps, final_trajectories = {}, {}
            try:
                console = Console(progress)
                try:
                    outcome = _watch(fleet, interrupted, console)
                finally:
                    console.close()
                final_maps, final_trajectories = _collect(fleet)
            finally:
                stop_children(fleet.children, params.run.grace_s)
                stop_children(fleet.routers, params.run.grace_s)  # the children's last words cross it
                recording = recorder.close(final_maps) if recorder is not None else None
                if view is not None:
                    view.close()
        wall_s = time.monotonic() - outcome.started_at_s
        own = _own_usage()  # the run's, before its scoring
        rep, tracks = _score(fleet, outcome, final_maps, final_trajectories, wall_s)
        rep["orchestrator"] = own
        if recording is not None:
            rep["recording"] = recording
        if fleet.kernel is not None:
            rep["kernel"] = _kernel_report(fleet)
        report_mod.write_run_folder(
            out,
            rep,
            fleet.observer,
            fleet.scorer,
            final_maps,
            tracks,
            fleet.params.report,
            fleet.replay,
        )
    finally:
        control_file.unlink(missing_ok=True)
        fleet.observer.close()
    print(report_mod.summary(rep, out), file=summary_out)
    if outcome.failure:
        print(f"clusterslam run: error: {outcome.failure}", file=sys.stderr)
        return EXIT_FAILED
    if outcome.interrupted:
        return EXIT_INTERRUPTED
    return EXIT_COMPLETED if outcome.completed else EXIT_NOT_COMPLETED


# ----------------------------------------------------------------------------- the steps


def _recorder(params: FleetParams, file: BinaryIO):
    """The run's recorder, imported here: a run that does not record does not load it."""
    from orchestrator.recorder import Recorder

    replaying = bool(params.run.replay.log)
    scan_time_s = 0.0 if replaying else params.world.tick_s  # a log's laser period is its own
    return Recorder(file, params.record, scan_time_s, replaying)


def _prepare(params: FleetParams, out: Path, tap=None) -> _Fleet:
    """The truth, the run folder with its params file, and the children's command lines. In
    a replay the log drives the robots: their agents never drive (``agent.robot.drive``).
    ``tap``: the observer's (``--record``)."""
    run = params.run
    replaying = bool(run.replay.log)
    if replaying and params.agent.robot.drive:
        params = replace(params, agent=replace(params.agent, robot=replace(params.agent.robot, drive=False)))
    plan = None if replaying else load_world(run.world)
    replay = ReplayTruth.load(run, params.world, params.score) if replaying else None
    ids = run.robot_ids
    chaos = list(load_fleet_chaos(run.chaos, ids, plan).by_time()) if run.chaos else []
    params, identity = _fleet_identity(params, out, [*ids, *(a.robot for a in chaos if a.do == "spawn")])
    run = params.run
    out.mkdir(parents=True, exist_ok=True)
    params_file = out / "params.toml"
    write_fleet_params(params_file, params)
    keys = Keys(uuid.uuid4().hex[:12])
    holds = run.lockstep and plan is not None  # the coverage target decided at a fixed tick
    kernel = run.kernel if run.netns else None
    routed = kernel is not None and run.secure  # every link through the run's router
    router = _start_router(run, out / "logs") if routed else None
    try:
        hub_listen, hub_connect = (
            netns.hub_endpoints(kernel, routed) if kernel else (default_listen(identity), ())
        )
        observer = Observer(
            keys,
            listen=hub_listen,
            connect=hub_connect,
            contact_max_loss=params.score.contact_max_loss,
            session_params=run.session(),
            announce=kernel is None or routed,  # a --netns world begins once the robot links are up
            identity=identity,
            robots=ids,
            tap=tap,
        )
    except BaseException:
        stop_children([router] if router else [], run.grace_s)
        raise
    world_listen, world_connect = (
        netns.world_endpoints(kernel, routed) if kernel else ((), [observer.endpoint])
    )
    children = [_world_child(keys.run, world_connect, params_file, out / "logs", holds, world_listen)]
    starts = _AgentStarts(
        keys.run, [observer.endpoint], params_file, out / "logs", run.seed, ids, kernel, routed
    )
    children += [starts.next(rid) for rid in ids]
    follows_world = run.radio == "kernel" and run.kernel.loss_from == "world"  # cuts come with the world
    fixed = run.radio == "kernel" and run.kernel.loss_from == "fixed"
    cuts = params.world.cuts if fixed else ()  # the chaos file's link faults: apply_link_fault
    return _Fleet(
        params=params,
        out=out,
        ids=ids,
        source_name=plan.name if plan else Path(run.replay.log).name,
        plan=plan,
        observer=observer,
        children=children,
        scorer=report_mod.Scorer(plan, params.score.truth_resolution_m) if plan else None,
        replay=replay,
        curve=report_mod.CoverageCurve(ids, run.map_every_s),
        holds=holds,
        starts=starts,
        chaos=chaos,
        world_links=(world_listen, world_connect),
        kernel=KernelLinks(netns.robot_addresses(ids), run.kernel.link_loss_percent)
        if kernel and not routed
        else None,
        router=router,
        kernel_follows_world=follows_world,
        kernel_faults=sorted((t, do, a, b) for a, b, t0, t1 in cuts for t, do in ((t0, "cut"), (t1, "heal"))),
    )


def _start_router(run, logs: Path) -> Child:
    """A secure --netns run's router (``orchestrator.router``), started and listening (at most
    ``run.ready_timeout_s``) before anything links to it; NamespaceError if it does not come up."""
    kernel = run.kernel
    argv = router_argv(netns.router_listen(kernel), run.fleet)
    child = Child("router", python_module("orchestrator.router", *argv), logs / "router.log")
    child.start()
    deadline = time.monotonic() + run.ready_timeout_s
    while not netns.listening(netns.listeners(), netns.ROUTER_ADDRESS, kernel.port):
        if child.poll() is not None:
            raise netns.NamespaceError(f"the run's router did not come up: {_crash(child)}")
        if time.monotonic() > deadline:
            stop_children([child], run.grace_s)
            raise netns.NamespaceError(
                f"the run's router was not listening after {run.ready_timeout_s:g} s; log {child.log_path}"
            )
        time.sleep(run.watch_period_s)
    return child


def _world_child(
    run_id: str, connect, params_file: Path, logs: Path, holds: bool, listen=(), resume_file=None, start=1
) -> Child:
    """The world process of the run (its ``start``-th, resuming from ``resume_file`` after
    the first), with its log (``world.log``, then ``world.2.log``, ...)."""
    argv = world_argv(
        run_id, connect, params_file, await_observer=True, hold=holds, listen=listen, resume_file=resume_file
    )
    name = "world.log" if start == 1 else f"world.{start}.log"
    return Child("world", python_module("worldsim.process", *argv), logs / name)


def _fleet_identity(params: FleetParams, out: Path, robots: list[str]) -> tuple[FleetParams, Identity | None]:
    """(the params, the orchestrator's identity) of a secure run, whose fleet must hold
    ``robots`` (without ``run.fleet``, a throwaway fleet of them made in ``out``); a plain
    run's params as they are and None. FleetError if the fleet is unusable."""
    run = params.run
    if not run.secure:
        return params, None
    if not run.fleet:
        throwaway = out / THROWAWAY_FLEET
        shutil.rmtree(throwaway, ignore_errors=True)  # an overwritten run's
        init_fleet(throwaway, list(dict.fromkeys(robots)))
        params = replace(params, run=replace(run, fleet=str(throwaway.resolve())))
    fleet_dir = Path(params.run.fleet)
    members = load_roster(fleet_dir).members
    missing = [r for r in robots if members.get(r) != "robot"]
    if missing:
        raise FleetError(f"{fleet_dir}: robots {', '.join(missing)} are not robot members of the fleet")
    now = datetime.datetime.now(datetime.timezone.utc)
    routed = [ROUTER] if run.netns else []  # its router's certificate must name its address
    for name in (WORLD, *routed, *robots):  # a child's bad file stops the run before anything starts
        check_member_files(fleet_dir, name, now)
    router_cert = member_files(fleet_dir, ROUTER)[0]
    if routed and netns.ROUTER_ADDRESS not in certificate_hosts(router_cert):
        raise FleetError(
            f"{router_cert}: does not name {netns.ROUTER_ADDRESS}, the router's address in a --netns "
            "run (make the fleet again with `clusterslam keys init`)"
        )
    return params, check_member_files(fleet_dir, ORCHESTRATOR, now)


class _AgentStarts:
    """The agents' command lines, one per start: every start gets an incarnation (its
    generation counts the robot's starts, the low bits come from the run seed's own
    generator, so a lockstep run repeats with the same ones) and a log (``rX.log``, then
    ``rX.2.log``, ...)."""

    def __init__(
        self, run_id: str, connect, params_file: Path, logs: Path, seed: int, ids, kernel=None, routed=False
    ):
        self.run_id, self.connect, self.params_file, self.logs = run_id, connect, params_file, logs
        self.ids, self.kernel, self.routed = ids, kernel, routed  # a --netns run's: own endpoints
        self.started = len(ids)  # the robots of the run's start; later ones were spawned
        self.rng = np.random.default_rng([seed, INCARNATION_STREAM])
        self.count: dict[str, int] = {}
        self.incarnation: dict[str, int] = {}

    def next(self, rid: str) -> Child:
        n = self.count[rid] = self.count.get(rid, 0) + 1
        self.incarnation[rid] = new_incarnation(n, int(self.rng.integers(2**INCARNATION_LOW_BITS)))
        listen, connect = (
            netns.agent_endpoints(self.kernel, self.ids, rid, self.started, self.routed)
            if self.kernel
            else ((), self.connect)
        )
        argv = agent_argv(rid, self.run_id, connect, self.params_file, self.incarnation[rid], listen)
        return Child(
            rid, python_module("agent.shell.node", *argv), self.logs / f"{rid}{'' if n == 1 else f'.{n}'}.log"
        )


def _watch(fleet: _Fleet, interrupted, progress) -> _Outcome:
    """Start the children, wait until they are up, then follow the run until it stops: the
    coverage target, the world's end (sim time limit, end of the log), every live robot done
    and settled, a failed process, no sim progress, or an interruption."""
    run, observer, outcome = fleet.params.run, fleet.observer, _Outcome()
    if fleet.kernel is not None:
        fleet.kernel.create()  # no loss yet: its counters count from the first packet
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
    if outcome.failure is None and interrupted.name is None:
        up_s = time.monotonic() - outcome.started_at_s
        print(f"ready: world and {len(fleet.ids)} agents up after {up_s:.1f} s", file=progress)
        if fleet.kernel is not None:
            _bring_up_kernel_links(fleet, interrupted, progress)
    last_print, last_progress, last_sim = 0.0, time.monotonic(), -1.0
    story = Story(fleet.ids, _truth_known(fleet))
    done_at = None  # sim s at which every live robot was first seen done
    while outcome.failure is None and interrupted.name is None:
        observer.wake.wait(run.watch_period_s)
        observer.wake.clear()
        observer.answer_controls(lambda control: _queue_control(fleet, control))
        if fleet.kernel_follows_world and fleet.kernel_started:
            _follow_world_links(fleet)
        _take_maps(fleet)
        sim_t = _sim_time(observer)
        now = time.monotonic()
        if sim_t > last_sim:
            last_sim, last_progress = sim_t, now
        if now - last_print >= run.progress_period_s:
            last_print = now
            progress.status(
                _progress_line(now - outcome.started_at_s, sim_t, fleet.curve.fraction, observer, fleet.ids)
            )
        _tell(fleet, story, sim_t, progress)
        hold = observer.pending_hold() if fleet.holds else None
        look = _look_at_hold(fleet, hold) if fleet.holds else _look_now(fleet, sim_t)
        if look is not None:
            decision, done_at = _mission_check(fleet, *look, done_at)
            if decision is not None:
                outcome.stop_reason, outcome.completed = decision
                break
            _apply_chaos(fleet, look[0])
        if fleet.router is not None and fleet.router.poll() is not None:
            outcome.failure = _crash(fleet.router)
            break
        world = fleet.children[0]
        if world.poll() is not None:
            if world.exit_code == 0 and sim_t >= run.max_sim_time_s - 0.5:
                outcome.stop_reason = f"sim time limit {run.max_sim_time_s:g} s"
            elif world.exit_code == 0 and fleet.replay:
                outcome.stop_reason, outcome.completed = "end of the log", True
            else:
                outcome.failure = _crash(world)
            break
        if look is not None or not fleet.holds:  # deaths taken at a hold: restarts repeat for a seed
            outcome.failure = _follow_agents(fleet, progress, sim_t if look is None else look[0])
            if outcome.failure is not None:
                break
        if look is not None and hold is not None:  # a world restarted there holds at it again
            observer.release(observer.pending_hold() or hold)
        if now - last_progress > run.stall_timeout_s:
            outcome.failure = f"no sim progress for {run.stall_timeout_s:g} s (wall)"
            break
    _tell(fleet, story, _sim_time(observer), progress)  # what came in since the last look
    if interrupted.name is not None:
        outcome.interrupted, outcome.stop_reason = True, "interrupted"
    return outcome


def _view_feed(fleet: _Fleet) -> Feed:
    """What the live page reads of this run: the observer, the run's robots and dead, the
    coverage curve, and the map snapshots the run takes."""
    curve = fleet.curve
    return Feed(
        fleet.observer,
        fleet.params.view,
        fleet.plan,
        _truth_known(fleet),
        fleet.params.world.peers.max_range_m,
        robots=lambda: list(fleet.ids),
        dead=lambda: set(fleet.dead),
        coverage=lambda: (list(curve.t_s), list(curve.fraction)),
    )


def _own_usage() -> dict:
    """The orchestrator process's own CPU (user and system, every thread) and peak memory."""
    usage = resource.getrusage(resource.RUSAGE_SELF)
    return {
        "cpu_s": round(usage.ru_utime + usage.ru_stime, 3),
        "max_rss_mb": round(usage.ru_maxrss / 1024, 1),
    }


def _truth_known(fleet: _Fleet) -> bool:
    """Whether the truth frames hold the truth: a simulated world's, or a replay's with its
    own reference (given, or the log's corrected poses); else they hold the odometry."""
    replay = fleet.params.run.replay
    return fleet.replay is None or bool(replay.reference or replay.poses_are_reference)


def _tell(fleet: _Fleet, story: Story, sim_t: float, progress) -> None:
    """Print the story's new lines: merges committed or undone, cluster changes, events."""
    observer = fleet.observer
    with observer.lock:  # a restarting robot's last status stands until its new start reports
        reports, events = list(observer.merges), list(observer.events)
        latest = observer.latest_status
        statuses = {rid: latest[rid] for rid in fleet.ids if rid not in fleet.dead and rid in latest}

    def origin_at(robot: str, stamp: float):
        return report_mod.map_origin(observer, robot, stamp)

    for line in story.update(reports, events, statuses, sim_t, origin_at):
        print(line, file=progress)


def _look_now(fleet: _Fleet, sim_t: float) -> tuple[float, set[str], bool]:
    """What the run looks like now (real time, or a lockstep run without holds): the sim time,
    the live robots' latest states, whether every live robot has reported."""
    fleet.curve.score()
    live = _live_ids(fleet)
    with fleet.observer.lock:
        latest = fleet.observer.latest_status
        states = {latest[r].state for r in live if r in latest}
        return sim_t, states, all(r in latest for r in live)


def _look_at_hold(fleet: _Fleet, hold) -> tuple[float, set[str], bool] | None:
    """What the run looked like at the tick the world holds at, once it is all here: every
    live robot that answered that tick (the Hold names them) has reported it, and the map
    snapshot its status names has been taken. None until then (or without a hold)."""
    if hold is None:
        return None
    observer, live = fleet.observer, _live_ids(fleet)
    with observer.lock:
        states = set()
        for rid in live:
            if rid not in hold.answered:
                continue  # gone, or silent: the world went on without it
            status = observer.status.get(rid, {}).get(hold.seq)
            if status is None or fleet.map_seqs.get(rid, -1) < status.map_seq:
                return None
            states.add(status.state)
    fleet.curve.score(final=True)
    return hold.stamp, states, True


def _mission_check(
    fleet: _Fleet, at_s: float, states: set[str], reported: bool, done_at: float | None
) -> tuple[tuple[str, bool] | None, float | None]:
    """(the stop reason and whether the mission completed, or None to go on; the sim time at
    which every live robot was first seen done): the coverage target, or every live robot
    done for ``settle_s``."""
    run, coverage_f = fleet.params.run, fleet.curve.fraction
    if fleet.scorer is not None and coverage_f and coverage_f[-1] >= run.until_coverage:
        return (f"coverage {coverage_f[-1]:.3f} >= {run.until_coverage}", True), done_at
    if not (reported and states and states <= set(FINISHED)):
        return None, None
    done_at = at_s if done_at is None else done_at
    if at_s >= done_at + run.settle_s:
        return ("every robot finished exploring", False), done_at
    return None, done_at


def _follow_agents(fleet: _Fleet, progress, at_s: float) -> str | None:
    """Report the agents that died since the last look, at sim time ``at_s`` (an event each);
    the failure that stops the run, if one does (``--on-crash stop``, or no agent left)."""
    run = fleet.params.run
    for rid, c in zip(fleet.ids, fleet.children[1:], strict=True):
        if rid in fleet.dead or c.poll() is None:
            continue
        how = _crash(c)
        fleet.observer.record("died", rid, how, t_s=at_s)
        if run.on_crash == "stop":
            fleet.dead.add(rid)
            return how
        if run.on_crash == "restart" or rid in fleet.force_restart:
            fleet.force_restart.discard(rid)
            _restart(fleet, rid, at_s)
            print(f"{how}; started it again", file=progress)
            continue
        fleet.dead.add(rid)
        fleet.curve.retire(rid)
        print(f"{how}; the run goes on without it (--on-crash {run.on_crash})", file=progress)
    if not _live_ids(fleet):
        return "every agent has died"
    return None


def _queue_control(fleet: _Fleet, control) -> tuple[bool, str]:
    """A ``clusterslam ctl`` action, due at once: it is taken with the chaos scenario's (in
    lockstep at the world's next hold). Refused (one line naming the field) if malformed, if
    it names a robot not of the fleet, or spawns one that is or cannot stand there."""
    try:
        action = control_action(control.action, control.target, control.for_s, control.loss, control.pose)
    except ParamsError as e:
        return False, str(e)
    spawning = [a.robot for a in fleet.chaos if a.do == "spawn"]
    problem = unknown_robots_problem(action, fleet.ids + spawning if action.do == "spawn" else fleet.ids)
    if problem is None:
        problem = action_problem(action, fleet.plan)
    if problem is not None:
        return False, f"{action.do}: {problem}"
    fleet.chaos.insert(0, action)
    target = action.sides or ":".join(action.named_robots())
    return True, f"{action.do} {target}: taken at the next look at the run"


def _apply_chaos(fleet: _Fleet, at_s: float) -> None:
    """The heals due by sim time ``at_s``, the chaos scenario's actions and the thaws: a
    link fault goes to ``apply_link_fault``, a spawn adds a robot and starts its agent, a
    kill or a restart is SIGKILL (waited for, so that ``_follow_agents`` reports it, and a
    restart starts again, before the hold is released), a restart of the world a new world
    that resumes (``_restart_world``), a freeze SIGSTOP until its thaw (SIGCONT). Each is an
    event at ``at_s``: in lockstep the hold's tick, whenever the observer hears of it."""
    observer = fleet.observer
    for fault in [f for f in fleet.heals if f.until_s <= at_s]:
        fleet.heals.remove(fault)
        record_heal(observer, fault, _kernel_take(fleet, fault.until_s))
    while fleet.chaos and fleet.chaos[0].at_s <= at_s:
        action = fleet.chaos.pop(0)
        if action.do in LINK_ACTIONS:
            sent = apply_link_fault(observer, link_fault(action, at_s), _kernel_take(fleet, at_s))
            fleet.link_faults.append(sent)
            if math.isfinite(sent.until_s):
                fleet.heals.append(sent)
            continue
        if action.do == "spawn":
            _spawn(fleet, action.robot, action.pose, at_s)
            continue
        if action.restarts_world:
            _restart_world(fleet, at_s)
            continue
        child = fleet.children[fleet.ids.index(action.robot) + 1]
        if action.do == "start" and action.robot in fleet.dead:
            fleet.dead.discard(action.robot)
            fleet.curve.retired.discard(action.robot)  # its maps count again
            _restart(fleet, action.robot, at_s)
            continue
        if child.poll() is not None or action.do == "start":
            observer.record("chaos", action.robot, f"{action.do} at {action.at_s:g} s: not running", t_s=at_s)
            continue
        if action.do == "freeze":
            os.kill(child.pid, signal.SIGSTOP)  # a process this run started
            fleet.thaws.append((at_s + action.for_s, action.robot, child.pid))  # for_s from when taken
            observer.record(
                "frozen", action.robot, f"SIGSTOP (pid {child.pid}) for {action.for_s:g} s", t_s=at_s
            )
            continue
        if action.do == "restart":
            fleet.force_restart.add(action.robot)
        os.kill(child.pid, signal.SIGKILL)  # a process this run started
        observer.record("killed", action.robot, f"{action.do}: SIGKILL (pid {child.pid})", t_s=at_s)
        try:  # gone before the hold is released, so _follow_agents takes it at this hold
            child.proc.wait(timeout=KILL_WAIT_S)
        except subprocess.TimeoutExpired:
            pass
    for thaw in [t for t in fleet.thaws if t[0] <= at_s]:
        _thaw(fleet, thaw, at_s)
    while fleet.kernel_faults and fleet.kernel_faults[0][0] <= at_s:
        t_s, do, a, b = fleet.kernel_faults.pop(0)
        _kernel_fault(fleet, at_s, do, [(a, b)], 100 if do == "cut" else None)


def _kernel_fault(fleet: _Fleet, at_s: float, do: str, pairs, percent: int | None) -> None:
    """Robot ``pairs`` at the run's base loss plus ``percent`` % (None: back at the base) at sim
    time ``at_s``: an event and a ``kernel.faults`` entry per pair, with its counters up to it
    and every robot's scans then (the world's traffic meanwhile)."""
    kernel, observer = fleet.kernel, fleet.observer
    pairs = [(a, b) for a, b in pairs if a in kernel.addresses and b in kernel.addresses]
    counters = kernel.counters()  # up to the fault
    base = kernel.base_loss_percent
    kernel.set_losses({pair: base if percent is None else min(100, base + percent) for pair in pairs})
    with observer.lock:
        scans = {rid: s.scans_processed for rid, s in observer.latest_status.items()}
    for a, b in pairs:
        loss = kernel.loss_percent[(a, b)]
        observer.record("kernel", f"{a}-{b}", f"{do} at {at_s:g} s: nft loss {loss} %", t_s=at_s)
        fleet.kernel_log.append(
            {
                "t_s": at_s,
                "do": do,
                "pair": [a, b],
                "loss_percent": loss,
                "counters": {f"{s}>{d}": counters[(s, d)] for s, d in ((a, b), (b, a))},
                "scans_processed": scans,
            }
        )


def _bring_up_kernel_links(fleet: _Fleet, interrupted, progress) -> None:
    """Once every robot link is up (the namespace's sockets show each one, bound; at most
    ``run.ready_timeout_s``), the observer announces itself, so the world begins (a frame sent
    before its link is up would be counted and never come), and after ``declare_settle_s`` the
    kernel's loss starts: a zenoh declaration lost over a UDP link is never sent again, so the
    links' first declarations go before any loss."""
    run = fleet.params.run
    addresses = netns.robot_addresses(fleet.ids)
    deadline = time.monotonic() + run.ready_timeout_s
    while True:
        links = socket_links()
        missing = missing_robot_links(links, addresses, run.kernel.robot_link, run.kernel.port)
        if not missing or time.monotonic() > deadline or interrupted.name is not None:
            break
        time.sleep(run.watch_period_s)
    fleet.kernel_links = links
    if missing:
        fleet.observer.record(
            "kernel", "links", f"not up after {run.ready_timeout_s:g} s: {', '.join(missing)}"
        )
    fleet.observer.announce()
    time.sleep(run.kernel.declare_settle_s)
    fleet.kernel.set_loss_everywhere(run.kernel.link_loss_percent)
    fleet.kernel_started = True
    print(
        f"kernel: {len(fleet.ids) * (len(fleet.ids) - 1) // 2 - len(missing)} robot links up "
        f"({run.kernel.robot_link}), nft loss {run.kernel.link_loss_percent} % on every robot pair"
        + (", and the world's link table on top" if fleet.kernel_follows_world else ""),
        file=progress,
    )


def _follow_world_links(fleet: _Fleet) -> None:
    """The kernel's rules after the world's latest link rows (range, walls, cuts)."""
    with fleet.observer.lock:
        link_loss = dict(fleet.observer.link_loss)
    kernel = fleet.params.run.kernel
    changes = world_loss_changes(
        link_loss, kernel.link_loss_percent, fleet.kernel.pair_losses(), kernel.world_step_percent
    )
    if changes:
        fleet.kernel.set_losses(changes)
        fleet.kernel_updates += 1


def _kernel_take(fleet: _Fleet, at_s: float):
    """How a link fault reaches the kernel links of a --netns run with fixed kernel loss
    (``apply_link_fault``'s ``kernel_take``: fault, percent or None to heal); None without
    (a kernel that follows the world gets faults through the world's link rows)."""
    if fleet.kernel is None or fleet.kernel_follows_world:
        return None
    return lambda fault, percent: _kernel_fault(
        fleet, at_s, "heal" if percent is None else fault.kind, fault.pairs(), percent
    )


def _spawn(fleet: _Fleet, rid: str, pose, at_s: float) -> None:
    """Robot ``rid`` joins the running world at ``pose`` and its agent starts (its first
    incarnation); like a restart it is not live until its first status comes in."""
    fleet.observer.send_world_command(Spawn(0, rid, tuple(float(v) for v in pose)))
    fleet.ids.append(rid)
    fleet.observer.admit(rid)
    if fleet.kernel is not None:  # its pairs at the run's loss (before the loss starts: none)
        loss = fleet.params.run.kernel.link_loss_percent if fleet.kernel_started else 0
        fleet.kernel.add_robot(rid, netns.robot_address(fleet.ids, rid), loss)
    fleet.spawn_poses[rid] = tuple(float(v) for v in pose)
    fleet.curve.robots.append(rid)
    child = fleet.starts.next(rid)
    child.start()
    fleet.children.append(child)
    fleet.restarting[rid] = child.pid
    where = ", ".join(f"{v:g}" for v in pose)
    incarnation = fleet.starts.incarnation[rid]
    fleet.observer.record(
        "spawned", rid, f"at ({where}), pid {child.pid}, incarnation {incarnation:x}", t_s=at_s
    )


def _restart_world(fleet: _Fleet, at_s: float) -> None:
    """SIGKILL the world (waited for) and start a new one that resumes after the last tick
    it published: every robot at its true pose then (a robot spawned since, at its spawn
    pose), the link faults in force, the world commands sent counted as taken; the resume
    file is in the run folder. Returns once the new world is heard (in lockstep its hold at
    that tick again; at most ``run.ready_timeout_s``), so the world commands that follow
    reach it. An event."""
    observer, run, old = fleet.observer, fleet.params.run, fleet.children[0]
    with observer.lock:
        ticked, old_epoch = bool(observer.truth), observer.world_epoch
    if not ticked:
        observer.record("chaos", "world", "restart: no tick yet to resume from", t_s=at_s)
        return
    os.kill(old.pid, signal.SIGKILL)  # the world this run started
    try:
        old.proc.wait(timeout=KILL_WAIT_S)
    except subprocess.TimeoutExpired:
        pass
    old.close_log()
    with observer.lock:  # the killed world's last tick
        last = observer.truth[max(observer.truth)]
    fleet.world_restarts += 1
    poses = {
        rid: last.poses[last.robots.index(rid)] if rid in last.robots else fleet.spawn_poses[rid]
        for rid in fleet.ids
    }
    agents = [rid for rid, c in zip(fleet.ids, fleet.children[1:], strict=True) if c.poll() is None]
    resume = world_resume(
        fleet.world_restarts, last.seq, last.stamp, poses, agents, fleet.link_faults, observer.commands_sent
    )
    resume_file = fleet.out / f"world-resume.{fleet.world_restarts}.json"
    write_json(resume_file, resume_table(resume))
    listen, connect = fleet.world_links
    child = _world_child(
        observer.keys.run,
        connect,
        fleet.out / "params.toml",
        fleet.out / "logs",
        fleet.holds,
        listen=listen,
        resume_file=resume_file,
        start=fleet.world_restarts + 1,
    )
    child.start()
    fleet.children[0] = child
    observer.record(
        "world-restarted",
        "world",
        f"SIGKILL (pid {old.pid}); pid {child.pid} resumes after tick {last.seq}, {len(agents)} agents",
        t_s=last.stamp,
    )
    deadline = time.monotonic() + run.ready_timeout_s
    while child.poll() is None and time.monotonic() < deadline:
        with observer.lock:
            heard = observer.world_epoch != old_epoch
        if heard and observer.world_listens():
            return
        time.sleep(run.watch_period_s)


def _thaw(fleet: _Fleet, thaw, at_s: float) -> None:
    _, rid, pid = thaw
    fleet.thaws.remove(thaw)
    if (
        fleet.children[fleet.ids.index(rid) + 1].pid == pid
        and fleet.children[fleet.ids.index(rid) + 1].poll() is None
    ):
        os.kill(pid, signal.SIGCONT)  # a process this run started
        fleet.observer.record("thawed", rid, f"SIGCONT (pid {pid})", t_s=at_s)


def _restart(fleet: _Fleet, rid: str, at_s: float) -> None:
    """A new start of ``rid``'s agent, a new incarnation; it is not live (the run does not wait
    for it) until its first status comes in."""
    index = fleet.ids.index(rid) + 1
    fleet.children[index].close_log()
    fleet.observer.send_world_command(Restart(0, rid))  # a new start, fresh odometry
    child = fleet.starts.next(rid)
    child.start()
    fleet.children[index] = child
    fleet.restarting[rid] = child.pid
    fleet.observer.record(
        "restarted", rid, f"pid {child.pid}, incarnation {fleet.starts.incarnation[rid]:x}", t_s=at_s
    )


def _live_ids(fleet: _Fleet) -> list[str]:
    with fleet.observer.lock:
        latest = fleet.observer.latest_status
        for rid, pid in list(fleet.restarting.items()):
            if rid in latest and latest[rid].pid == pid:
                del fleet.restarting[rid]  # the new start reports: it is live again
    return [rid for rid in fleet.ids if rid not in fleet.dead and rid not in fleet.restarting]


def _collect(fleet: _Fleet) -> tuple[dict, dict]:
    """(final maps, final trajectories) of the agents still up. The world stops first so the
    maps are final; each agent is asked for its trajectory (it solves its waiting loops) and
    then its map (drawn at that solution)."""
    for thaw in list(fleet.thaws):  # a frozen agent answers the final queries, and stops
        _thaw(fleet, thaw, _sim_time(fleet.observer))
    fleet.observer.recording = False  # what follows is the run's own stop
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
        coverage=(fleet.curve.t_s, fleet.curve.fraction, fleet.curve.fleet_fraction),
        wall_time_s=wall_s,
        exit_codes={c.name: c.exit_code for c in [*fleet.children, *fleet.routers]},
        pids={c.name: c.pid for c in [*fleet.children, *fleet.routers]},
        stop_reason=outcome.failure or outcome.stop_reason,
        mission_completed=outcome.completed,
    )
    return rep, tracks


def _kernel_report(fleet: _Fleet) -> dict:
    """What the kernel did to the robot links: the links it saw (protocol, local, peer), per
    ordered robot pair the packets it saw and dropped since the loss started, with the totals,
    and each fault (cut, heal) with the pair's counters up to it and every robot's scans then."""
    counters = fleet.kernel.counters()
    seen = sum(c["seen_packets"] for c in counters.values())
    dropped = sum(c["dropped_packets"] for c in counters.values())
    return {
        "radio": fleet.params.run.radio,
        "robot_link": fleet.params.run.kernel.robot_link,
        "loss_percent": fleet.params.run.kernel.link_loss_percent,
        "loss_from": "world" if fleet.kernel_follows_world else "fixed",
        "world_updates": fleet.kernel_updates,  # nft transactions that followed the world
        "final_loss_percent": {f"{a}-{b}": p for (a, b), p in fleet.kernel.pair_losses().items()},
        "links": [list(link) for link in fleet.kernel_links],
        "pairs": {f"{a}>{b}": c for (a, b), c in counters.items()},
        "faults": fleet.kernel_log,
        "seen_packets": seen,
        "dropped_packets": dropped,
        "dropped_fraction": dropped / seen if seen else None,
    }


# ----------------------------------------------------------------------------- helpers


@contextmanager
def _interruptible():
    """SIGINT and SIGTERM are recorded (``StopSignal.name``) for the watch to look at, instead
    of ending the process."""
    interrupted = StopSignal().install()
    try:
        yield interrupted
    finally:
        interrupted.restore()


def _take_maps(fleet: _Fleet) -> None:
    for rid, payload in fleet.observer.take_maps():
        snap = _decode_map(payload)
        if snap is not None and snap.robot == rid:
            _score_map(fleet, rid, snap)
            if fleet.view is not None:
                fleet.view.offer_map(rid, snap)
            fleet.map_seqs[rid] = max(fleet.map_seqs.get(rid, -1), snap.seq)


def _score_map(fleet: _Fleet, rid: str, snap: MapSnapshot) -> None:
    if fleet.scorer is not None:
        fleet.curve.add(rid, snap.stamp, fleet.scorer.covered(snap, fleet.observer), snap.cluster_members)


def _wait_ready(observer, children, names, timeout_s, interrupted) -> str | None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline and interrupted.name is None:
        ended = [c for c in children if c.poll() is not None]
        crashed = [c for c in ended if c.exit_code != 0]
        if crashed:
            return _crash(crashed[0])
        if ended:  # done before all were heard (a short log's world): the watch takes its end
            return None
        with observer.lock:
            missing = [n for n in names if n not in observer.alive]
        if not missing:
            return None
        time.sleep(0.05)
    if interrupted.name is not None:
        return None
    with observer.lock:
        missing = [n for n in names if n not in observer.alive]
    return f"not ready after {timeout_s:g} s: {', '.join(missing)}"


def _crash(c: Child) -> str:
    """Who died and how: the signal, or the exit code with the log's last line (a Python
    error's message); a killed process's log says nothing about its death."""
    kind = c.name if c.name in ("world", "router") else f"agent {c.name}"
    code = c.exit_code
    if code is not None and code < 0:
        return (
            f"{kind} (pid {c.pid}) killed by signal {-code} ({signal.Signals(-code).name}); log {c.log_path}"
        )
    tail = c.last_lines(1)
    return (
        f"{kind} (pid {c.pid}) exited with code {code}"
        + (f": {tail}" if tail else "")
        + f"; log {c.log_path}"
    )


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
