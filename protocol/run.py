"""What a run is, as every process of it reads it (the ``run`` section of a params file): the
world or the log it plays, the fleet, the seed every random draw derives from, the pacing,
the limits, and the orchestrator's timeouts. The flags that set these fields are declared
here once (``RUN_FLAGS``), for the world, the agents and the orchestrator alike.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass

from protocol.codec import MAX_PAYLOAD_BYTES
from protocol.flags import Flag
from protocol.messages import MAX_ROBOTS
from protocol.params import Params, at_least, nested, non_negative, one_of, positive, require, within

_NUMBERED = re.compile(r"^r(\d+)$")


@dataclass(frozen=True)
class BagTopics(Params):
    """Where a ROS bag's scans and odometry are (``worldsim.bag``); empty: found by type."""

    scan_topic: str = ""  # sensor_msgs/msg/LaserScan; empty: the bag's only one
    # nav_msgs/msg/Odometry; empty: the bag's only one, else /tf from odom_frame to base_frame
    odom_topic: str = ""
    odom_frame: str = ""  # odometry from /tf: this frame to base_frame (empty: REP 105's "odom")
    base_frame: str = ""  # the robot's frame on /tf (empty: REP 105's "base_link")

    def check(self):
        require(
            not (self.odom_topic and (self.odom_frame or self.base_frame)),
            "give an odometry topic or the odometry and base frames on /tf, not both",
        )


@dataclass(frozen=True)
class LogSource(Params):
    """A recorded log replayed instead of a simulated world (``log`` empty: simulate)."""

    # CARMEN log (FLASER, ROBOTLASER1, ODOM; plain or gzip), or a ROS bag: a ROS 1 .bag, a
    # ROS 2 bag directory or an .mcap file
    log: str = ""
    bag: BagTopics = nested(BagTopics)
    reference: str = ""  # a SLAM-corrected log of the same run: its poses are the reference
    poses_are_reference: bool = False  # the log is corrected itself; its odometry is synthesized
    on_error: str = one_of("fail", ("fail", "skip"))  # a malformed line stops the replay, or is skipped
    relations: str = (
        ""  # score on this Kuemmerle relations file instead of relations built from the reference
    )

    def check(self):
        require(
            not (self.reference and self.poses_are_reference),
            "give a reference log or poses_are_reference, not both",
        )


@dataclass(frozen=True)
class SessionParams(Params):
    """How a session talks, beyond its endpoints (``RunParams.session`` picks them)."""

    gossip: bool = True  # peers learn of each other through the ones they connect to
    lease_ms: int = positive(3000)  # a peer silent this long is gone (zenoh's transport/link/tx/lease)
    shared_memory: bool = True  # large payloads between processes of one host skip the socket
    # bytes of one zenoh message a session takes at most (transport/link/rx/max_message_size,
    # zenoh's default 1 GiB): the largest payload the codec decodes, and room for its key
    max_message_bytes: int = at_least(MAX_PAYLOAD_BYTES + 64 * 1024, 1024)
    # how long opening a link may take (transport/unicast/open_timeout, zenoh's 10 s) before
    # the connector tries again
    open_timeout_ms: int = positive(10_000)
    # peer: links to whom it is told and listens; client: one router's (``clusterslam
    # router``), listens on nothing; router: routes for its clients (the router command's)
    mode: str = one_of("peer", ("peer", "client", "router"))


@dataclass(frozen=True)
class KernelParams(Params):
    """A fleet in its own network namespace (``run.netns``, docs/running.md): every process on
    its own loopback address, robot-to-robot links that the kernel's nftables rules drop."""

    # robot-to-robot zenoh links: udp (a dropped packet is a lost message) or tcp (it is
    # retransmitted: a delay); the hub and the world are always reached over tcp
    robot_link: str = one_of("udp", ("udp", "tcp"))
    port: int = within(7447, 1, 65535)  # every process listens on its own address at this port
    link_loss_percent: int = within(0, 0, 100)  # kernel loss on every robot pair, each direction
    # with radio kernel, what else the kernel drops: the world's link table (world: range,
    # walls and cuts, followed as the robots move, on top of link_loss_percent) or nothing
    # (fixed: link_loss_percent everywhere, cuts as partitions)
    loss_from: str = one_of("world", ("world", "fixed"))
    world_step_percent: int = within(5, 1, 100)  # a pair's rule follows the world in steps this large
    # the sessions' lease in the namespace (ms): at 30 % loss a UDP link with the usual 3 s
    # lease died within 20 s in 3 of 5 tries, with 10 s in 1 of 6 (docs/running.md)
    lease_ms: int = positive(10_000)
    # wall s from the last robot link seen up to the start of the loss: the links' first
    # declarations go meanwhile (a declaration lost over UDP is never sent again)
    declare_settle_s: float = non_negative(1.0)
    # a link opened over a lossy UDP pair needs its 4-message handshake to cross (0.7^4, 24 %
    # of tries at 30 % loss): a try that lost one gives up after this, and the next one starts
    open_timeout_ms: int = positive(1_000)


@dataclass(frozen=True)
class RunParams(Params):
    world: str = "area1"  # built-in world (area1, area2, office), a floor-plan .json or a ROS map .yaml
    robots: int = within(2, 1, MAX_ROBOTS)  # fleet size, ids r1..rN
    seed: int = at_least(1, 0)  # every random draw of the run derives from it
    # a tick advances once every agent has acted on it: repeatable. A process started alone
    # runs in real time; `clusterslam run` and `replay` start their fleets in lockstep
    lockstep: bool = False
    speed: float = positive(1.0)  # times real time, when not in lockstep
    # in lockstep, at most this many times real time (inf: as fast as the agents answer), e.g.
    # to watch a run, or to keep a short run alive while it is acted on by hand
    lockstep_max_speed: float = positive(math.inf, finite=False)
    max_sim_time_s: float = positive(1800.0, finite=False)  # the run stops at this sim time (a replay: inf)
    until_coverage: float = within(0.95, 0.0, 1.0, lo_open=True)  # or when the best map covers this much
    map_every_s: float = positive(2.0)  # sim s between an agent's map snapshots (the coverage curve's step)
    ready_timeout_s: float = positive(60.0)  # wall s for every process to come up
    stall_timeout_s: float = positive(60.0)  # wall s without sim progress before the run gives up
    grace_s: float = non_negative(5.0)  # wall s from SIGTERM to SIGKILL of a child
    # wall s an orchestrator whose starter died (a bench's run, --exit-with-parent) has for
    # its orderly stop before it ends outright (its children then end with it)
    orphan_stop_s: float = positive(60.0)
    # sim s the world runs on once every robot has finished exploring (done, returning, patrolling)
    settle_s: float = non_negative(10.0)
    watch_period_s: float = positive(0.1)  # wall s between the orchestrator's looks at the run
    progress_period_s: float = positive(2.0)  # wall s between progress lines
    map_query_timeout_s: float = positive(5.0)  # wall s an agent has to answer for its final map
    # wall s an agent has to answer for its final trajectory (it solves its waiting loops first)
    trajectory_query_timeout_s: float = positive(30.0)
    # an agent that dies: the run goes on without it, or stops
    on_crash: str = one_of("continue", ("continue", "restart", "stop"))
    chaos: str = ""  # a chaos scenario file (protocol.chaos): faults at sim times
    replay: LogSource = nested(LogSource)
    netns: bool = False  # the fleet runs in a private network namespace the run creates
    # who drops robot-to-robot frames: the agents' radio gate, from the world's link table
    # (gate), only the kernel (kernel: needs netns), or nothing but the network itself
    # (passthrough: real robots, with no world's link table to wait for)
    radio: str = one_of("gate", ("gate", "kernel", "passthrough"))
    kernel: KernelParams = nested(KernelParams)
    # every session links over mTLS with its fleet certificate and enforces the fleet's
    # access-control policy (protocol.fleet, docs/running.md)
    secure: bool = False
    # with secure: the fleet directory (`clusterslam keys init`); empty: `clusterslam run`
    # makes a throwaway fleet in the run folder
    fleet: str = ""

    def check(self):
        require(
            not (self.secure and self.netns and self.radio == "kernel"),
            "radio kernel needs direct robot links; a secure --netns run links only through its router",
        )
        require(not self.fleet or self.secure, "run.fleet needs run.secure (--secure)")
        require(
            self.lockstep or math.isinf(self.lockstep_max_speed),
            "lockstep_max_speed needs lockstep (--lockstep); without it --speed paces the run",
        )
        require(not (self.radio == "kernel" and not self.netns), "radio kernel needs netns (--netns)")
        require(
            self.radio == "kernel" or self.kernel.link_loss_percent == 0,
            "kernel.link_loss_percent needs radio kernel (--netns --radio kernel): the gate's agents "
            "wait for every frame the world counted",
        )

    def session(self) -> SessionParams:
        """How the run's sessions talk: in a namespace every link is configured (no gossip: a
        discovered link is not bound to its process's address) and every byte goes through the
        kernel (no shared memory), with the namespace's lease; a secure run's bytes go only
        through its mTLS links (no shared memory, which any process of the host could read);
        a secure run in a namespace links only through its router, as its clients."""
        if self.netns:
            return SessionParams(
                gossip=False,
                lease_ms=self.kernel.lease_ms,
                shared_memory=False,
                open_timeout_ms=self.kernel.open_timeout_ms,
                mode="client" if self.secure else "peer",
            )
        return SessionParams(shared_memory=not self.secure)

    @property
    def robot_ids(self) -> list[str]:
        return [f"r{i}" for i in range(1, self.robots + 1)]


def robot_seed(run_seed: int, robot: str) -> int:
    """The seed of robot ``robot``'s own random draws in a run seeded ``run_seed``: robot rN
    draws from run_seed * 1000 + N; any other id from its characters' sum."""
    match = _NUMBERED.match(robot)
    return run_seed * 1000 + (int(match.group(1)) if match else sum(robot.encode()))


def _flags() -> dict[str, Flag]:
    flags = (
        Flag(
            "--world",
            "run.world",
            "built-in world (area1, area2, office), a floor-plan .json or a ROS map .yaml",
            metavar="NAME|FILE",
        ),
        Flag("--robots", "run.robots", "number of robots, ids r1..rN", metavar="N"),
        Flag("--seed", "run.seed", "seed of every random draw of the run", metavar="S"),
        Flag(
            "--lockstep",
            "run.lockstep",
            "advance a tick only when every agent has acted on the previous "
            "one: the same seed gives the same run, as fast as the slowest agent",
            const=True,
        ),
        Flag(
            "--speed",
            "run.speed",
            "run X times real time, not in lockstep; agents that fall behind drop scans",
            metavar="X",
            also=(("run.lockstep", False),),
            show_default=False,
        ),
        Flag(
            "--lockstep-max-speed",
            "run.lockstep_max_speed",
            "in lockstep, run at most X times real time (default: as fast as the agents answer)",
            metavar="X",
            show_default=False,
        ),
        Flag("--max-sim-time", "run.max_sim_time_s", "stop after this much sim time", metavar="SEC"),
        Flag(
            "--until-coverage",
            "run.until_coverage",
            "stop when the best map covers this fraction of the reachable free space",
            metavar="F",
        ),
        Flag("--map-every", "run.map_every_s", "sim seconds between an agent's map snapshots", metavar="SEC"),
        Flag(
            "--ready-timeout",
            "run.ready_timeout_s",
            "give up if a process is not up after this many wall seconds",
            metavar="SEC",
        ),
        Flag(
            "--on-crash",
            "run.on_crash",
            "an agent that dies is reported and the run goes on without it (continue), with a new "
            "start of it (restart: a new incarnation, its robot where it stands), or the run stops (stop)",
        ),
        Flag(
            "--chaos",
            "run.chaos",
            "a chaos scenario (TOML or JSON) at sim times: kills, restarts, freezes, radio cuts, "
            "losses, partitions, spawns",
            metavar="FILE",
        ),
        Flag(
            "--netns",
            "run.netns",
            "run the fleet in a private network namespace (unshare -n), each process on its own "
            "127.0.0.X address, robot links bound to their robots' addresses (docs/running.md)",
            const=True,
        ),
        Flag(
            "--secure",
            "run.secure",
            "every process links over mTLS with its fleet certificate and enforces the fleet's "
            "access control (docs/running.md); without --fleet, a throwaway fleet in the run folder",
            const=True,
        ),
        Flag(
            "--fleet",
            "run.fleet",
            "the fleet directory of `clusterslam keys init` (implies --secure)",
            metavar="DIR",
            also=(("run.secure", True),),
        ),
        Flag(
            "--radio",
            "run.radio",
            "who drops robot-to-robot frames: the agents' radio gate from the world's link table "
            "(gate), only the kernel's nftables rules (kernel, with --netns), or only the network "
            "(passthrough: real robots; agents wait for no link table)",
        ),
        Flag(
            "--kernel-loss",
            "run.kernel.link_loss_percent",
            "with --netns --radio kernel: the kernel drops this percent of the packets of every "
            "robot pair, each direction (nftables, input hook)",
            metavar="P",
        ),
        Flag(
            "--kernel-loss-from",
            "run.kernel.loss_from",
            "with --radio kernel: the kernel also drops what the world's link table says (world: "
            "range, walls, cuts, as the robots move) or only --kernel-loss and cuts (fixed)",
        ),
        Flag(
            "--robot-link",
            "run.kernel.robot_link",
            "with --netns: robot-to-robot zenoh links over udp (a lost packet is a lost message) "
            "or tcp (it is retransmitted)",
        ),
        Flag(
            "--log",
            "run.replay.log",
            "replay this CARMEN log (plain or gzip) or ROS bag instead of simulating a world",
            metavar="FILE",
        ),
        Flag(
            "--scan-topic",
            "run.replay.bag.scan_topic",
            "a bag's sensor_msgs/LaserScan topic (default: the bag's only one)",
            metavar="TOPIC",
        ),
        Flag(
            "--odom-topic",
            "run.replay.bag.odom_topic",
            "a bag's nav_msgs/Odometry topic (default: the bag's only one, else /tf between "
            "--odom-frame and --base-frame)",
            metavar="TOPIC",
        ),
        Flag(
            "--odom-frame",
            "run.replay.bag.odom_frame",
            "a bag's odometry from /tf: this parent frame (default odom)",
            metavar="FRAME",
        ),
        Flag(
            "--base-frame",
            "run.replay.bag.base_frame",
            "a bag's odometry from /tf: this child frame, the robot's (default base_link)",
            metavar="FRAME",
        ),
        Flag(
            "--reference",
            "run.replay.reference",
            "a SLAM-corrected log of the same run (e.g. "
            "csail-corrected.log.gz for mit-csail.clf): its poses are the reference, matched to the log's "
            "scans by their ranges",
            metavar="FILE",
        ),
        Flag(
            "--poses-are-reference",
            "run.replay.poses_are_reference",
            "the log is itself corrected (intel, "
            "fr-campus): its poses are the reference and the odometry is SYNTHESIZED from them plus seeded "
            "noise",
            const=True,
        ),
        Flag(
            "--on-error",
            "run.replay.on_error",
            "a malformed or truncated log line stops the replay with "
            "its line number (fail) or is skipped and counted (skip)",
        ),
        Flag(
            "--relations",
            "run.replay.relations",
            "score on this Kuemmerle relations file (t1 t2 x y z "
            "roll pitch yaw per line, log timestamps) instead of relations built from the reference",
            metavar="FILE",
        ),
    )
    return {f.name: f for f in flags}


RUN_FLAGS = _flags()
PACING_FLAGS = (RUN_FLAGS["--speed"], RUN_FLAGS["--lockstep"])  # a mutually exclusive pair
