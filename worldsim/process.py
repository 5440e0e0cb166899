"""The world simulator process: the zenoh shell around ``worldsim.world.World``.

It publishes, every tick, each robot's scan / odom / peers / links on that robot's keys and
one TruthFrame on the truth key; it takes VelocityCommands from ``keys.all_cmds`` and stops
on a Stop message, SIGTERM / SIGINT or ``--max-sim-time``. Before the first tick it waits
(at most ``--ready-timeout``) for the liveliness tokens of every robot's agent (and of the
observer with ``--await-observer``), and declares its own token ``keys.alive("world")``.

Pacing: ``--speed X`` runs one tick per tick/X wall seconds and never catches up when behind;
``--lockstep`` advances from tick k only once every alive agent has answered tick k (a
command with seq >= k), re-publishing tick k every second while it waits. An agent whose
token goes away is gone: its robot stops. With no agent alive a lockstep world waits.

Zenoh callbacks only store the latest command per robot and wake the loop; all work happens
in the loop on the main thread.
"""

from __future__ import annotations

import argparse
import signal
import sys
import threading
import time

import numpy as np
import zenoh

from protocol import codec
from protocol.argtypes import link_cut, positive, probability
from protocol.keys import Keys
from protocol.messages import MAX_ROBOTS, Stop, VelocityCommand
from protocol.net import liveliness_change, locators, open_session
from worldsim.floorplan import FloorPlanError, load_world
from worldsim.params import WorldParams
from worldsim.radio import LinkParams
from worldsim.replay import LogReplay, load_replay_log
from worldsim.sensors import PeerParams
from worldsim.world import World

REPUBLISH_PERIOD_S = 1.0  # lockstep: re-publish the current tick this often while waiting
POLL_S = 0.05  # longest sleep between checks of the stop flag
LAG_REPORT_S = 10.0  # lockstep: log the agents we wait for this often
LOGGED_BAD_MESSAGES = 5  # log the first few bad messages, then every 100th


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--world",
        default="area1",
        metavar="NAME|FILE",
        help="built-in world (area1, area2), a floor-plan .json or a ROS map .yaml (default area1)",
    )
    p.add_argument(
        "--log", metavar="FILE", help="replay this CARMEN log (plain or gzip) instead of simulating a world"
    )
    p.add_argument(
        "--reference",
        metavar="FILE",
        help="with --log: a SLAM-corrected log of the same run, its poses the reference",
    )
    p.add_argument(
        "--poses-are-reference",
        action="store_true",
        help="with --log: the log's poses are corrected; synthesize odometry from them plus seeded noise",
    )
    p.add_argument(
        "--on-error",
        choices=("fail", "skip"),
        default="fail",
        help="with --log: a malformed line stops the replay (fail, the default) or is skipped and counted",
    )
    p.add_argument(
        "--robots",
        type=positive(int),
        default=2,
        metavar="N",
        help="number of robots, ids r1..rN (default 2)",
    )
    p.add_argument(
        "--seed", type=int, default=1, metavar="S", help="seed of starts and sensor noise (default 1)"
    )
    mode = p.add_mutually_exclusive_group()
    mode.add_argument(
        "--speed", type=positive(float), default=1.0, metavar="X", help="run X times real time (default 1)"
    )
    mode.add_argument(
        "--lockstep",
        action="store_true",
        help="advance a tick only when every alive agent has answered the previous one",
    )
    p.add_argument(
        "--run", required=True, metavar="RUN_ID", help="run id: the key prefix shared with the agents"
    )
    p.add_argument(
        "--connect",
        action="append",
        default=[],
        metavar="ENDPOINT",
        help="zenoh endpoint to connect to, e.g. tcp/127.0.0.1:7447 (repeatable)",
    )
    p.add_argument(
        "--listen",
        action="append",
        default=None,
        metavar="ENDPOINT",
        help="zenoh endpoint to listen on (default tcp/127.0.0.1:0, OS-chosen port)",
    )
    p.add_argument(
        "--radio-loss",
        type=probability,
        default=LinkParams.base_loss,
        metavar="P",
        help=f"packet loss of every radio link at short range in line of sight "
        f"(default {LinkParams.base_loss}; walls and distance add to it)",
    )
    p.add_argument(
        "--radio-range",
        type=positive(float),
        default=LinkParams.radio_range_m,
        metavar="M",
        help=f"radio range in metres (default {LinkParams.radio_range_m:g})",
    )
    p.add_argument(
        "--sight-range",
        type=positive(float),
        default=PeerParams.max_range_m,
        metavar="M",
        help=f"range of the peer detector in line of sight (default {PeerParams.max_range_m:g} m)",
    )
    p.add_argument(
        "--cut",
        type=link_cut,
        action="append",
        default=[],
        metavar="A:B:FROM:UNTIL",
        help="chaos: no radio between robots A and B from FROM to UNTIL sim seconds (repeatable)",
    )
    p.add_argument(
        "--max-sim-time",
        type=positive(float),
        default=3600.0,
        metavar="SEC",
        help="stop after this much sim time (default 3600 s)",
    )
    p.add_argument(
        "--await-observer",
        action="store_true",
        help="also wait for the observer's liveliness token before the first tick",
    )
    p.add_argument(
        "--ready-timeout",
        type=positive(float),
        default=60.0,
        metavar="SEC",
        help="give up if the agents are not all up after this many seconds (default 60)",
    )


def _log(text: str) -> None:
    print(f"world: {text}", file=sys.stderr, flush=True)


class Inputs:
    """What zenoh callbacks hand to the loop: latest command and highest answered tick per
    robot, the alive set, the stop flag. ``wake`` is set on every change."""

    def __init__(self, robot_ids):
        self.robot_ids = set(robot_ids)
        self.lock = threading.Lock()
        self.wake = threading.Event()
        self.stop = threading.Event()
        self.stop_reason = ""
        self.commands: dict[str, tuple[float, float]] = {}
        self.answered: dict[str, int] = {}
        self.sent: dict[str, VelocityCommand] = {}  # latest command per robot, for its radio counts
        self.alive: set[str] = set()
        self.bad_messages = 0

    def _bad(self, what: str) -> None:
        with self.lock:
            self.bad_messages += 1
            n = self.bad_messages
        if n <= LOGGED_BAD_MESSAGES or n % 100 == 0:
            _log(f"bad message #{n}: {what}")

    def on_cmd(self, sample) -> None:
        key = str(sample.key_expr)
        try:
            msg = codec.decode(sample.payload.to_bytes(), VelocityCommand)
        except Exception as e:  # a peer's garbage must never kill the callback thread
            self._bad(f"{key}: {e}")
            return
        if msg.robot not in self.robot_ids or Keys.robot_of(key) != msg.robot:
            self._bad(f"{key}: command for robot {msg.robot!r}")
            return
        with self.lock:
            self.commands[msg.robot] = (msg.v, msg.w)
            self.answered[msg.robot] = max(self.answered.get(msg.robot, -1), msg.seq)
            self.sent[msg.robot] = msg
        self.wake.set()

    def on_stop(self, sample) -> None:
        try:
            msg = codec.decode(sample.payload.to_bytes(), Stop)
        except Exception as e:  # as above
            self._bad(f"stop: {e}")
            return
        self.request_stop(f"Stop message: {msg.reason}")

    def on_alive(self, sample) -> None:
        name, present = liveliness_change(sample)
        with self.lock:
            if present:
                self.alive.add(name)
            else:
                self.alive.discard(name)
                self.commands.pop(name, None)  # an agent that is gone stops its robot
        self.wake.set()

    def request_stop(self, reason: str) -> None:
        if not self.stop.is_set():
            self.stop_reason = reason
            self.stop.set()
        self.wake.set()

    def snapshot(self):
        """(commands of alive robots, {alive robot: highest answered tick})."""
        with self.lock:
            alive = self.alive & self.robot_ids
            return (
                {r: c for r, c in self.commands.items() if r in alive},
                {r: self.answered.get(r, -1) for r in alive},
            )

    def missing(self, names) -> list[str]:
        with self.lock:
            return [n for n in names if n not in self.alive]


class Outlets:
    """The world's publishers; ``publish`` sends one tick's encoded messages."""

    def __init__(self, session, keys: Keys, robot_ids):
        self.pubs = {}
        for rid in robot_ids:
            for kind in ("scan", "odom", "peers", "links"):
                self.pubs[(kind, rid)] = session.declare_publisher(getattr(keys, kind)(rid))
        self.pubs[("truth", None)] = session.declare_publisher(
            keys.truth, congestion_control=zenoh.CongestionControl.BLOCK
        )

    @staticmethod
    def encode(out) -> list[tuple[tuple, bytes]]:
        payloads = []
        # The scan goes last: an agent acting on a tick's scan has that tick's other messages.
        for kind, msgs in (
            ("peers", out.peers),
            ("links", out.links),
            ("odom", out.odometry),
            ("scan", out.scans),
        ):
            payloads += [((kind, rid), codec.encode(m)) for rid, m in msgs.items()]
        payloads.append((("truth", None), codec.encode(out.truth)))
        return payloads

    def publish(self, payloads) -> None:
        for key, data in payloads:
            self.pubs[key].put(data)

    def close(self) -> None:
        for pub in self.pubs.values():
            pub.undeclare()


def _wait_ready(inputs: Inputs, names, timeout_s: float) -> bool:
    deadline = time.monotonic() + timeout_s
    while not inputs.stop.is_set():
        if not inputs.missing(names):
            return True
        left = deadline - time.monotonic()
        if left <= 0:
            return False
        inputs.wake.wait(min(left, POLL_S))
        inputs.wake.clear()
    return True


def _lockstep_wait(inputs: Inputs, outlets: Outlets, payloads, seq: int) -> None:
    """Block until every alive agent answered ``seq`` (or stop), re-publishing meanwhile."""
    last_publish = last_report = t0 = time.monotonic()
    while not inputs.stop.is_set():
        inputs.wake.clear()
        _, answered = inputs.snapshot()
        if answered and all(s >= seq for s in answered.values()):
            return
        now = time.monotonic()
        if now - last_publish >= REPUBLISH_PERIOD_S:
            outlets.publish(payloads)
            last_publish = now
        if now - last_report >= LAG_REPORT_S:
            waiting = sorted(r for r, s in answered.items() if s < seq) or ["any agent (none alive)"]
            _log(f"tick {seq}: waiting {now - t0:.0f} s for {', '.join(waiting)}")
            last_report = now
        inputs.wake.wait(POLL_S)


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


def _tick_loop(world: World, inputs: Inputs, outlets: Outlets, args) -> None:
    next_tick = time.monotonic()
    commands: dict = {}
    while not inputs.stop.is_set():
        with inputs.lock:
            sent = list(inputs.sent.values())
        before = world.sim_time
        out = world.step(commands, in_flight(sent, world.seq, world.robot_ids))
        payloads = outlets.encode(out)
        outlets.publish(payloads)
        if out.last:
            if args.lockstep:  # the agents act on the last scan before the replay stops
                _lockstep_wait(inputs, outlets, payloads, out.seq)
            inputs.request_stop("end of the log")
            break
        if out.stamp >= args.max_sim_time - 1e-9:
            inputs.request_stop(f"sim time limit {args.max_sim_time:g} s")
            break
        if args.lockstep:
            _lockstep_wait(inputs, outlets, payloads, out.seq)
        else:
            next_tick += (out.stamp - before) / args.speed
            while not inputs.stop.is_set():
                left = next_tick - time.monotonic()
                if left <= 0:
                    break
                inputs.stop.wait(min(left, POLL_S))
            next_tick = max(next_tick, time.monotonic())  # behind: go on, no catch-up burst
        commands, _ = inputs.snapshot()


def _install_signals(inputs: Inputs):
    def on_signal(signum, frame):
        inputs.request_stop(signal.Signals(signum).name)

    try:
        return {s: signal.signal(s, on_signal) for s in (signal.SIGTERM, signal.SIGINT)}
    except ValueError:  # not the main thread: the caller handles signals
        return {}


def run(args) -> int:
    """Run the world until stopped; 0 on a clean stop, 1 if agents never came up, 2 on bad input."""
    robot_ids = [f"r{i}" for i in range(1, args.robots + 1)]
    try:
        if args.robots > MAX_ROBOTS:
            raise ValueError(f"--robots {args.robots}: at most {MAX_ROBOTS}")
        keys = Keys(args.run)
        link = LinkParams(radio_range_m=args.radio_range, base_loss=args.radio_loss)
        peers = PeerParams(max_range_m=args.sight_range)
        params = WorldParams(link=link, cuts=tuple(args.cut), peers=peers)
        rng = np.random.default_rng(args.seed)
        if args.log:
            log, note = load_replay_log(
                args.log,
                reference=args.reference,
                on_error=args.on_error,
                poses_are_reference=args.poses_are_reference,
                rng=rng,
            )
            world = LogReplay(log, robot_ids, params, rng)
            name = f"replay of {args.log} ({world.ticks} ticks; {note}"
            name += (
                f"; {log.skipped_lines} bad lines skipped: {'; '.join(log.errors)})"
                if log.skipped_lines
                else ")"
            )
        else:
            plan = load_world(args.world)
            world = World(plan, robot_ids, params, rng)
            name = plan.name
        session = open_session(listen=args.listen or ["tcp/127.0.0.1:0"], connect=args.connect)
    except (FloorPlanError, ValueError) as e:
        print(f"clusterslam world: error: {e}", file=sys.stderr)
        return 2
    inputs = Inputs(robot_ids)
    old_handlers = _install_signals(inputs)
    declared = []
    outlets = None
    try:
        outlets = Outlets(session, keys, robot_ids)
        declared += [
            session.declare_subscriber(keys.all_cmds, inputs.on_cmd),
            session.declare_subscriber(keys.stop, inputs.on_stop),
            session.liveliness().declare_subscriber(keys.all_alive, inputs.on_alive, history=True),
        ]
        declared.append(session.liveliness().declare_token(keys.alive("world")))
        _log(
            f"{name}, robots {robot_ids[0]}..{robot_ids[-1]}, seed {args.seed}, "
            f"{'lockstep' if args.lockstep else f'speed x{args.speed:g}'}, "
            f"listening on {', '.join(locators(session))}"
        )
        needed = robot_ids + (["observer"] if args.await_observer else [])
        if not _wait_ready(inputs, needed, args.ready_timeout):
            print(
                f"clusterslam world: error: after {args.ready_timeout:g} s still no liveliness "
                f"token from: {', '.join(inputs.missing(needed))}",
                file=sys.stderr,
            )
            return 1
        if not inputs.stop.is_set():
            _log("all agents up, starting")
            _tick_loop(world, inputs, outlets, args)
        _log(
            f"stopped at tick {world.seq} (sim time {world.sim_time:.1f} s): {inputs.stop_reason}; "
            f"{inputs.bad_messages} bad messages"
        )
        return 0
    finally:
        for d in reversed(declared):
            d.undeclare()
        if outlets is not None:
            outlets.close()
        session.close()
        for s, h in old_handlers.items():
            signal.signal(s, h)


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
