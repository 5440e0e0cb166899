"""The world simulator process: the zenoh shell around ``worldsim.world.World``.

It publishes, every tick, each robot's scan / odom / peers / links on that robot's keys and
one TruthFrame on the truth key; it takes VelocityCommands from ``keys.all_cmds`` and stops
on a Stop message, SIGTERM / SIGINT or ``--max-sim-time``. Before the first tick it waits
(at most ``--ready-timeout``) for the liveliness tokens of every robot's agent (and of the
observer with ``--await-observer``), and declares its own token ``keys.alive("world")``.

Pacing: ``--speed X`` runs one tick per tick/X wall seconds and never catches up when behind;
``--lockstep`` advances from tick k only once every alive agent has answered tick k (a
command with seq >= k), re-publishing tick k every second while it waits. The orchestrator's
link faults, spawns and restarts (``LinkFault``, ``Spawn``, ``Restart``: a restarted robot's
odometry starts again at its pose) are taken before the next tick; in lockstep
the world then waits (at most ``--ready-timeout``) for a spawned or restarted robot's new
agent to be up, so a chaos run with spawns and restarts repeats for a seed. An
agent whose token goes away is gone: its robot stops. With no agent alive a lockstep world waits. An
agent that is alive but has not answered one tick for ``lockstep_tick_limit_s`` is gone on
without (``worldsim.lockstep``; its robot stops, the truth frames name it) until it answers.
With ``--hold-at-snapshots`` a lockstep world also holds before each tick that starts a new
interval of ``run.map_every_s`` (when the agents take their map snapshots): it publishes a
Hold for the last tick and goes on at the observer's Release of it. The orchestrator scores
the snapshots there and ends the run by stopping the world at a hold, so a seed's run ends
at the same tick every time.

A restarted world (``--resume FILE``, ``worldsim.resume``; the orchestrator killed the one
before) goes on from the last tick the one before published: its robots at their true poses
then, its ticks numbered on and its clock from that stamp, the link faults in force; a new
epoch and odometry starting again, which the agents carry over (``agent.shell.world_link``).
It waits for the agents the file names; restarted at a hold, it holds there again first.

Zenoh callbacks only store the latest command per robot and wake the loop; all work happens
in the loop on the main thread.
"""

from __future__ import annotations

import argparse
import math
import sys
import threading
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import zenoh

from protocol import codec
from protocol.flags import Flag, add_flags, add_params_argument, with_flags
from protocol.fleet import WORLD, identity_of
from protocol.keys import Keys
from protocol.lifetime import (
    Lifeline,
    ParentWatch,
    StopSignal,
    add_exit_with_parent_argument,
    dump_stacks_on_request,
    exit_with_parent_argv,
    fresh_id,
    parent_watch_of,
)
from protocol.messages import Hold, LinkFault, Release, Restart, Spawn, Stop, VelocityCommand
from protocol.net import (
    add_endpoint_arguments,
    endpoint_argv,
    links_of,
    liveliness_change,
    locators,
    open_session,
)
from protocol.params import load_sections
from protocol.run import PACING_FLAGS, RUN_FLAGS, RunParams
from worldsim.floorplan import FloorPlanError, load_world
from worldsim.lockstep import LockstepSet, lockstep_decision
from worldsim.params import ProcessParams, WorldParams, link_cut
from worldsim.replay import LogReplay, load_replay_log
from worldsim.resume import load_resume
from worldsim.world import World

WORLD_FLAGS = {
    f.name: f
    for f in (
        Flag(
            "--radio-loss",
            "world.link.base_loss",
            "packet loss of every radio link at short range in line of sight (walls and distance add to it)",
            metavar="P",
        ),
        Flag("--radio-range", "world.link.radio_range_m", "radio range in metres", metavar="M"),
        Flag(
            "--sight-range",
            "world.peers.max_range_m",
            "range at which robots see each other in line of sight (the laser's)",
            metavar="M",
        ),
        Flag(
            "--cut",
            "world.cuts",
            "chaos: no radio between robots A and B from FROM to UNTIL sim seconds (repeatable)",
            metavar="A:B:FROM:UNTIL",
            parse=link_cut,
            repeat=True,
        ),
    )
}
# the run's flags the world takes: what it plays, the fleet, the seed, the pacing, the limits
RUN_FLAGS_OF_WORLD = tuple(
    RUN_FLAGS[name]
    for name in (
        "--world",
        "--log",
        "--reference",
        "--poses-are-reference",
        "--on-error",
        "--scan-topic",
        "--odom-topic",
        "--odom-frame",
        "--base-frame",
        "--robots",
        "--seed",
        "--max-sim-time",
        "--ready-timeout",
        "--fleet",
    )
)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--run", required=True, metavar="RUN_ID", help="run id: the key prefix shared with the agents"
    )
    add_endpoint_arguments(p)
    p.add_argument(
        "--await-observer",
        action="store_true",
        help="also wait for the observer's liveliness token before the first tick",
    )
    p.add_argument(
        "--hold-at-snapshots",
        action="store_true",
        help="lockstep: before each tick that starts an interval of map snapshots, wait for the "
        "observer's Release (the orchestrator decides there whether the run is over)",
    )
    p.add_argument(
        "--resume",
        type=Path,
        metavar="FILE",
        help="a restarted world: go on from the tick, poses and link faults in FILE "
        "(worldsim.resume; JSON or TOML)",
    )
    add_exit_with_parent_argument(p)
    add_params_argument(p)
    roots = default_sections()
    add_flags(p, RUN_FLAGS_OF_WORLD, roots)
    add_flags(p.add_mutually_exclusive_group(), PACING_FLAGS, roots)
    add_flags(p, WORLD_FLAGS.values(), roots)


def default_sections() -> dict:
    """The world's sections of a params file, at their defaults."""
    return {"run": RunParams(), "world": WorldParams()}


def world_argv(
    run_id: str,
    connect: list[str],
    params_file,
    await_observer: bool = False,
    hold: bool = False,
    listen: list[str] = (),
    resume_file=None,
) -> list[str]:
    """The command line of the world of run ``run_id`` whose params are in ``params_file``
    (listening on ``listen``, else where the OS chooses; a restarted world resumes from
    ``resume_file``); it stops when the process that starts it dies."""
    return [
        "--run",
        run_id,
        *endpoint_argv(listen, connect),
        "--params",
        str(params_file),
        *(["--await-observer"] if await_observer else []),
        *(["--hold-at-snapshots"] if hold else []),
        *(["--resume", str(resume_file)] if resume_file is not None else []),
        *exit_with_parent_argv(),
    ]


def _log(text: str) -> None:
    print(f"world: {text}", file=sys.stderr, flush=True)


class Inputs:
    """What zenoh callbacks hand to the loop: latest command and highest answered tick per
    robot, the alive set, the stop flag. ``wake`` is set on every change."""

    def __init__(
        self,
        robot_ids,
        logged_bad_messages: int,
        epoch: int = 0,
        parent: ParentWatch | None = None,
        observer: Lifeline | None = None,
    ):
        self.robot_ids = set(robot_ids)
        self.epoch = epoch  # commands answering another world's ticks are not for us
        self.parent = parent  # stop when the process that started this one is gone
        self.observer = observer  # or when the observer (the orchestrator) is
        self.logged_bad_messages = logged_bad_messages
        self.lock = threading.Lock()
        self.wake = threading.Event()
        self.stop = threading.Event()
        self.stop_reason = ""
        self.signalled = StopSignal()  # the loops take it into ``stop`` (check_lifelines)
        self.commands: dict[str, tuple[float, float]] = {}
        self.answered: dict[str, int] = {}
        self.sent: dict[str, VelocityCommand] = {}  # latest command per robot, for its radio counts
        self.alive: set[str] = set()
        self.appearances: dict[str, int] = {}  # tokens seen appear per name (a restart brings one more)
        self.lockstep = LockstepSet()  # the loop's: agents it goes on without
        self.released = -1  # the highest tick the observer has released (--hold-at-snapshots)
        self.commands_due = 0  # the world commands the observer had sent before that release
        self.world_commands: dict[int, LinkFault | Spawn | Restart] = {}  # by number, not yet taken
        self.commands_received: set[int] = set()
        self.bad_messages = 0
        self.stale_commands = 0

    def bad(self, what: str) -> None:
        with self.lock:
            self.bad_messages += 1
            n = self.bad_messages
        if n <= self.logged_bad_messages or n % 100 == 0:
            _log(f"bad message #{n}: {what}")

    def on_cmd(self, sample) -> None:
        key = str(sample.key_expr)
        try:
            msg = codec.decode(sample.payload.to_bytes(), VelocityCommand)
        except Exception as e:  # a peer's garbage must never kill the callback thread
            self.bad(f"{key}: {e}")
            return
        if msg.robot not in self.robot_ids or Keys.robot_of(key) != msg.robot:
            self.bad(f"{key}: command for robot {msg.robot!r}")
            return
        if msg.epoch != self.epoch:  # an answer to the world before this one
            with self.lock:
                self.stale_commands += 1
            return
        with self.lock:
            self.commands[msg.robot] = (msg.v, msg.w)
            self.answered[msg.robot] = max(self.answered.get(msg.robot, -1), msg.seq)
            self.sent[msg.robot] = msg
        self.wake.set()

    def on_release(self, sample) -> None:
        try:
            msg = codec.decode(sample.payload.to_bytes(), Release)
        except Exception as e:  # as above
            self.bad(f"release: {e}")
            return
        if msg.epoch == self.epoch:
            with self.lock:
                self.released = max(self.released, msg.seq)
                self.commands_due = max(self.commands_due, msg.commands)
            self.wake.set()

    def on_world_command(self, cls):
        """The callback of a world command's key (``LinkFault`` or ``Spawn``): kept by its
        number (a repeat is dropped) until the loop takes it."""

        def callback(sample) -> None:
            try:
                msg = codec.decode(sample.payload.to_bytes(), cls)
            except Exception as e:  # as above
                self.bad(f"{cls.__name__}: {e}")
                return
            with self.lock:
                if msg.number not in self.commands_received:
                    self.commands_received.add(msg.number)
                    self.world_commands[msg.number] = msg
            self.wake.set()

        return callback

    def missing_commands(self) -> list[int]:
        """The numbers of the world commands the latest Release counts that are not here."""
        with self.lock:
            return [n for n in range(1, self.commands_due + 1) if n not in self.commands_received]

    def released_past(self, seq: int) -> bool:
        """Whether the observer has released tick ``seq`` and every world command it had sent
        before is here."""
        with self.lock:
            released = self.released >= seq
        return released and not self.missing_commands()

    def take_world_commands(self) -> list:
        """The world commands received and not yet taken, by number."""
        with self.lock:
            out = [self.world_commands[n] for n in sorted(self.world_commands)]
            self.world_commands.clear()
        return out

    def on_stop(self, sample) -> None:
        try:
            msg = codec.decode(sample.payload.to_bytes(), Stop)
        except Exception as e:  # as above
            self.bad(f"stop: {e}")
            return
        self.request_stop(f"Stop message: {msg.reason}")

    def on_alive(self, sample) -> None:
        name, present = liveliness_change(sample)
        if self.observer is not None and name == "observer":
            self.observer.on_change(present, time.monotonic())
        with self.lock:
            if present:
                self.alive.add(name)
                self.appearances[name] = self.appearances.get(name, 0) + 1
            else:
                self.alive.discard(name)
                self.commands.pop(name, None)  # an agent that is gone stops its robot
        self.wake.set()

    def check_lifelines(self) -> None:
        """Stop on SIGTERM / SIGINT, if the process that started this world has died, or the
        observer is lost."""
        if self.signalled.name is not None:
            self.request_stop(self.signalled.name)
        if self.parent is not None and self.parent.gone():
            self.request_stop("the process that started this world is gone")
        if self.observer is not None and self.observer.lost(time.monotonic()):
            self.request_stop(f"the observer has been gone {self.observer.limit_s:g} s")

    def request_stop(self, reason: str) -> None:
        if not self.stop.is_set():
            self.stop_reason = reason
            self.stop.set()
        self.wake.set()

    def snapshot(self):
        """(commands of alive robots not excused from lockstep, {alive robot: highest answered
        tick}, the alive robots)."""
        with self.lock:
            alive = self.alive & self.robot_ids
            return (
                {r: c for r, c in self.commands.items() if r in alive and r not in self.lockstep.excused},
                {r: self.answered.get(r, -1) for r in alive},
                alive,
            )

    def missing(self, names) -> list[str]:
        """Of ``names`` (agents, or {agent: appearances} to wait for a new token of each), the
        ones not here yet."""
        with self.lock:
            if isinstance(names, dict):
                return [n for n, k in names.items() if self.appearances.get(n, 0) < k]
            return [n for n in names if n not in self.alive]

    def next_appearance(self, name: str) -> int:
        """The count of ``name``'s tokens once its next one appears (a restarted agent's)."""
        with self.lock:
            return self.appearances.get(name, 0) + 1


class Outlets:
    """The world's publishers; ``publish`` sends one tick's encoded messages."""

    def __init__(self, session, keys: Keys, robot_ids, epoch: int):
        self.session, self.keys = session, keys
        self.epoch = epoch  # stamped on every message: this world process's id
        self.pubs = {}
        for rid in robot_ids:
            self.add_robot(rid)
        self.pubs[("truth", None)] = session.declare_publisher(
            keys.truth, congestion_control=zenoh.CongestionControl.BLOCK
        )
        self.pubs[("hold", None)] = session.declare_publisher(keys.hold)

    def add_robot(self, rid: str) -> None:
        for kind in ("scan", "odom", "peers", "links"):
            self.pubs[(kind, rid)] = self.session.declare_publisher(getattr(self.keys, kind)(rid))

    def encode(self, out, excused=()) -> list[tuple[tuple, bytes]]:
        """One tick's messages, stamped with the epoch; the truth frame also names the agents
        ``excused`` from lockstep."""
        payloads = []
        # The scan goes last: an agent acting on a tick's scan has that tick's other messages.
        for kind, msgs in (
            ("peers", out.peers),
            ("links", out.links),
            ("odom", out.odometry),
            ("scan", out.scans),
        ):
            payloads += [((kind, rid), codec.encode(replace(m, epoch=self.epoch))) for rid, m in msgs.items()]
        truth = replace(out.truth, epoch=self.epoch, unanswered=tuple(sorted(excused)))
        payloads.append((("truth", None), codec.encode(truth)))
        return payloads

    def publish(self, payloads) -> None:
        for key, data in payloads:
            self.pubs[key].put(data)

    def close(self) -> None:
        for pub in self.pubs.values():
            pub.undeclare()


def _wait_ready(inputs: Inputs, names, timeout_s: float, poll_s: float) -> bool:
    deadline = time.monotonic() + timeout_s
    while not inputs.stop.is_set():
        inputs.check_lifelines()
        if not inputs.missing(names):
            return True
        left = deadline - time.monotonic()
        if left <= 0:
            return False
        inputs.wake.wait(min(left, poll_s))
        inputs.wake.clear()
    return True


def _lockstep_wait(inputs: Inputs, outlets: Outlets, payloads, seq: int, timing: ProcessParams) -> None:
    """Block until every alive agent answered ``seq`` or is excused (or stop), re-publishing
    meanwhile."""
    last_publish = last_report = t0 = time.monotonic()
    while not inputs.stop.is_set():
        inputs.wake.clear()
        inputs.check_lifelines()
        _, answered, alive = inputs.snapshot()
        inputs.lockstep, back = inputs.lockstep.readmit(answered, alive)
        for robot in back:
            _log(f"tick {seq}: {robot} answers again (tick {answered[robot]}); waiting for it again")
        now = time.monotonic()
        done, inputs.lockstep, excused = lockstep_decision(
            inputs.lockstep, answered, seq, now - t0, timing.lockstep_tick_limit_s
        )
        for robot in excused:
            _log(
                f"tick {seq}: {robot} has not answered for {timing.lockstep_tick_limit_s:g} s; "
                "going on without it (its robot stops) until it answers"
            )
        if done:
            return
        if now - last_publish >= timing.republish_period_s:
            outlets.publish(payloads)
            last_publish = now
        if now - last_report >= timing.lag_report_s:
            waiting = inputs.lockstep.waiting(answered, seq) or ["any agent (none alive)"]
            _log(f"tick {seq}: waiting {now - t0:.0f} s for {', '.join(waiting)}")
            last_report = now
        inputs.wake.wait(timing.poll_s)


def _hold(inputs: Inputs, outlets: Outlets, seq: int, stamp: float, timing: ProcessParams) -> bool:
    """Publish a Hold of tick ``seq`` (again every re-publish period) and wait for its Release;
    False if the world is stopped meanwhile."""
    _, answered, _ = inputs.snapshot()
    waited = tuple(sorted(r for r, tick in answered.items() if tick >= seq))
    payload = codec.encode(Hold(seq, stamp, outlets.epoch, waited))
    last_publish, t0 = -math.inf, time.monotonic()
    last_report = t0
    while not inputs.stop.is_set():
        inputs.wake.clear()
        inputs.check_lifelines()
        if inputs.released_past(seq):
            return True
        now = time.monotonic()
        if now - last_publish >= timing.republish_period_s:
            outlets.pubs[("hold", None)].put(payload)
            last_publish = now
        missing = inputs.missing_commands()
        if missing and now - last_report >= timing.lag_report_s:
            _log(f"tick {seq}: held {now - t0:.0f} s; world commands {missing} not here yet")
            last_report = now
        inputs.wake.wait(timing.poll_s)
    return False


def starts_interval(before_s: float, stamp_s: float, interval_s: float) -> bool:
    """Whether a tick at ``stamp_s`` after one at ``before_s`` is the first of an interval of
    ``interval_s`` (the agents' test for a map snapshot, in the same arithmetic)."""
    return stamp_s // interval_s > before_s // interval_s


def in_flight(commands: list[VelocityCommand], tick: int, robot_ids) -> dict[str, dict[str, int]]:
    """{receiver: {sender: frames}} sent while acting on ``tick``: frames addressed to the
    receiver plus the sender's broadcasts. Commands answering other ticks do not count."""
    out: dict[str, dict[str, int]] = {r: {} for r in robot_ids}
    for cmd in commands:
        if cmd.seq != tick:
            continue
        addressed = {s.addressee: s.frames for s in cmd.sent}
        for receiver in robot_ids:
            n = addressed.get(receiver, 0) + (cmd.broadcasts if receiver != cmd.robot else 0)
            if n:
                out[receiver][cmd.robot] = n
    return out


def _take_world_commands(world, inputs: Inputs, outlets: Outlets) -> tuple[list[str], dict]:
    """The orchestrator's link faults, spawns and restarts received since the last tick, from
    this one on; a spawn or restart the world cannot take is logged and counted as a bad
    message. The robots spawned, and the restarted ones with the token count their new agent
    brings."""
    spawned, restarted = [], {}
    for command in inputs.take_world_commands():
        if isinstance(command, LinkFault):
            world.link_faults.append(command)
            continue
        if isinstance(command, Restart):
            try:
                world.reset_odometry(command.robot)
            except ValueError as e:
                inputs.bad(f"restart: {e}")
            else:
                _log(f"tick {world.seq}: {command.robot}'s odometry starts again (its agent restarts)")
                restarted[command.robot] = inputs.next_appearance(command.robot)
            continue
        try:
            world.add_robot(command.robot, command.pose)
        except ValueError as e:
            inputs.bad(f"spawn: {e}")
            continue
        outlets.add_robot(command.robot)
        with inputs.lock:
            inputs.robot_ids.add(command.robot)
        spawned.append(command.robot)
        _log(f"tick {world.seq}: {command.robot} joins at {tuple(round(v, 3) for v in command.pose)}")
    return spawned, restarted


def _tick_loop(
    world: World,
    inputs: Inputs,
    outlets: Outlets,
    run: RunParams,
    timing: ProcessParams,
    holds: bool,
    start: tuple[int, float] = (0, 0.0),
) -> tuple[int, float]:
    """Step the world until stopped: at the end of a log or at ``run.max_sim_time_s``, paced
    by ``run.lockstep`` or ``run.speed``, held at snapshot intervals with ``holds``. The last
    published tick and its stamp. A resumed world ``start``s after the world before's last
    tick; restarted at a hold, it holds there again before its first tick."""
    next_tick = time.monotonic()
    commands: dict = {}
    last = start
    while not inputs.stop.is_set():
        inputs.check_lifelines()
        spawned, restarted = _take_world_commands(world, inputs, outlets)
        for awaited in (spawned, restarted) if run.lockstep else ():
            if awaited and not _wait_ready(inputs, awaited, run.ready_timeout_s, timing.poll_s):
                _log(f"tick {world.seq}: no token of {', '.join(inputs.missing(awaited))}; going on without")
        with inputs.lock:
            sent = list(inputs.sent.values())
        before = world.sim_time
        out = world.step(commands, in_flight(sent, world.seq, world.robot_ids))
        if holds and last[0] and starts_interval(before, out.stamp, run.map_every_s):
            if not _hold(inputs, outlets, *last, timing):
                break  # stopped at the hold: this tick is never published
        last = (out.seq, out.stamp)
        payloads = outlets.encode(out, inputs.lockstep.excused)
        outlets.publish(payloads)
        if out.last:
            if run.lockstep:  # the agents act on the last scan before the replay stops
                _lockstep_wait(inputs, outlets, payloads, out.seq, timing)
            inputs.request_stop("end of the log")
            break
        if out.stamp >= run.max_sim_time_s - 1e-9:
            inputs.request_stop(f"sim time limit {run.max_sim_time_s:g} s")
            break
        if run.lockstep:
            _lockstep_wait(inputs, outlets, payloads, out.seq, timing)
        speed = run.lockstep_max_speed if run.lockstep else run.speed
        if math.isfinite(speed):
            next_tick += (out.stamp - before) / speed
            while not inputs.stop.is_set():
                left = next_tick - time.monotonic()
                if left <= 0:
                    break
                inputs.stop.wait(min(left, timing.poll_s))
            next_tick = max(next_tick, time.monotonic())  # behind: go on, no catch-up burst
        commands, _, _ = inputs.snapshot()
    return last


def _install_signals(inputs: Inputs) -> None:
    try:
        inputs.signalled.install()
    except ValueError:  # not the main thread: the caller handles signals
        pass


def run(args) -> int:
    """Run the world until stopped; 0 on a clean stop, 1 if agents never came up, 2 on bad input."""
    dump_stacks_on_request()
    try:
        keys = Keys(args.run)
        sections = default_sections()
        if args.params is not None:
            sections = load_sections(args.params, sections)
        sections = with_flags(sections, args, (*RUN_FLAGS_OF_WORLD, *PACING_FLAGS, *WORLD_FLAGS.values()))
        run_params, params = sections["run"], sections["world"]
        robot_ids = run_params.robot_ids
        source = run_params.replay
        resume = load_resume(args.resume) if args.resume is not None else None
        if resume is not None and source.log:
            raise ValueError("--resume: a log replay plays its log from the start, it does not resume")
        # a restarted world draws anew, seeded from the run seed and its restarts
        rng = np.random.default_rng(run_params.seed if resume is None else [run_params.seed, resume.restarts])
        if source.log:
            log, note = load_replay_log(
                source.log,
                reference=source.reference or None,
                on_error=source.on_error,
                topics=source.bag,
                poses_are_reference=source.poses_are_reference,
                params=params,
                rng=rng,
            )
            world = LogReplay(log, robot_ids, params, rng)
            name = f"replay of {source.log} ({world.ticks} ticks; {note}"
            name += (
                f"; {log.skipped_lines} bad lines or messages skipped: {'; '.join(log.errors)})"
                if log.skipped_lines
                else ")"
            )
        else:
            plan = load_world(run_params.world)
            world = World(plan, robot_ids, params, rng, resume)
            robot_ids = list(world.robot_ids)
            name = plan.name
        if args.hold_at_snapshots and not run_params.lockstep:
            raise ValueError("--hold-at-snapshots needs --lockstep")
        identity = identity_of(run_params, WORLD)
        session = open_session(params=run_params.session(), identity=identity, links=links_of(args))
    except (FloorPlanError, ValueError) as e:  # ParamsError and CarmenError too
        print(f"clusterslam world: error: {e}", file=sys.stderr)
        return 2
    parent = parent_watch_of(args)
    observer = Lifeline("observer", params.process.observer_lost_exit_s) if args.await_observer else None
    epoch = fresh_id()
    inputs = Inputs(robot_ids, params.process.logged_bad_messages, epoch, parent, observer)
    if resume is not None:  # the commands sent to the world before: their effects are in the resume
        inputs.commands_received.update(range(1, resume.commands_taken + 1))
    _install_signals(inputs)
    declared = []
    outlets = None
    try:
        outlets = Outlets(session, keys, robot_ids, epoch)
        declared += [
            session.declare_subscriber(keys.all_cmds, inputs.on_cmd),
            session.declare_subscriber(keys.stop, inputs.on_stop),
            session.declare_subscriber(keys.release, inputs.on_release),
            session.declare_subscriber(keys.link_faults, inputs.on_world_command(LinkFault)),
            session.declare_subscriber(keys.spawns, inputs.on_world_command(Spawn)),
            session.declare_subscriber(keys.restarts, inputs.on_world_command(Restart)),
            session.liveliness().declare_subscriber(keys.all_alive, inputs.on_alive, history=True),
        ]
        declared.append(session.liveliness().declare_token(keys.alive("world")))
        _log(
            f"{name}, robots {robot_ids[0]}..{robot_ids[-1]}, seed {run_params.seed}, epoch {epoch:x}, "
            f"{'lockstep' if run_params.lockstep else f'speed x{run_params.speed:g}'}, "
            f"listening on {', '.join(locators(session)) or 'nothing (a client of its router)'}"
        )
        if resume is not None:
            _log(
                f"restart {resume.restarts}: resuming after tick {resume.seq} (sim time {resume.stamp_s:g} s)"
            )
        agents = robot_ids if resume is None else resume.awaited
        needed = agents + (["observer"] if args.await_observer else [])
        if not _wait_ready(inputs, needed, run_params.ready_timeout_s, params.process.poll_s):
            print(
                f"clusterslam world: error: after {run_params.ready_timeout_s:g} s still no liveliness "
                f"token from: {', '.join(inputs.missing(needed))}",
                file=sys.stderr,
            )
            return 1
        start = (0, 0.0) if resume is None else (resume.seq, resume.stamp_s)
        seq, stamp = start
        if not inputs.stop.is_set():
            _log(
                "all agents up, starting"
                + (", holding at snapshot intervals" if args.hold_at_snapshots else "")
            )
            seq, stamp = _tick_loop(
                world, inputs, outlets, run_params, params.process, args.hold_at_snapshots, start
            )
        _log(
            f"stopped at tick {seq} (sim time {stamp:.1f} s): {inputs.stop_reason}; "
            f"{inputs.bad_messages} bad messages, {inputs.stale_commands} commands of an earlier world"
        )
        return 0
    finally:
        for d in reversed(declared):
            d.undeclare()
        if outlets is not None:
            outlets.close()
        session.close()
        inputs.signalled.restore()


def main(argv=None) -> int:
    p = argparse.ArgumentParser(
        prog="python3 -m worldsim.process",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    add_arguments(p)
    return run(p.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
