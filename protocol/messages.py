"""Messages between processes: frozen dataclasses, each field with its wire spec.

Units: metres, radians, seconds of sim time. Poses are (x, y, theta). Frames:
- ``world``: the simulator's frame; only ground truth (``TruthFrame``) uses it.
- ``odom``: a robot's wheel-odometry frame (its start pose is the origin).
- ``map``: a robot's SLAM frame (coincides with ``odom`` at the first scan).
``seq`` is the world tick a message belongs to; a ``VelocityCommand`` carries the tick it
answers, which is how ``--lockstep`` knows every agent has acted. ``epoch`` names the world
process the tick belongs to (a fresh id at every world start; 0 when unnamed): a restarted
world counts its ticks from 1 again, in a new epoch.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

import numpy as np

from protocol.schema import (
    Array,
    Blob,
    Bool,
    Float,
    Int,
    Nested,
    ProtocolError,
    RobotId,
    Str,
    StrList,
    Vec,
    spec,
)

MAX_BEAMS = 4096
MAX_ROBOTS = 256
MAX_MAP_DIM = 8192  # cells per side: 409.6 m at 5 cm
EDGE_ID_RE = re.compile(r"^[0-9a-f]{16}$")  # a cluster edge's id (64-bit blake2b, lowercase hex)
MAX_EDGE_CORRECTIONS = 4096  # corrections one map share or status may carry (one per edge)
MAX_TRAJECTORY = 300_000  # scans in a trajectory reply (12 MB): 2 h at 40 Hz
MAX_STATE_REASON_CHARS = 96  # an AgentStatus's state_reason


@dataclass(frozen=True)
class LaserScan:
    """A planar scan, beams counter-clockwise from ``angle_min`` in the robot frame (x forward).
    ``ranges`` float32 [n_beams] in m; a beam with no return reads ``range_max``.
    ``odom`` is the odometry pose at capture time (as CARMEN's ROBOTLASER carries it)."""

    robot: str = spec(RobotId())
    seq: int = spec(Int())
    stamp: float = spec(Float(lo=0.0))
    angle_min: float = spec(Float(lo=-7.0, hi=7.0))
    angle_increment: float = spec(Float(lo=-1.0, hi=1.0))
    range_max: float = spec(Float(lo=0.0, hi=1000.0))
    ranges: np.ndarray = spec(Array("float32", (None,), max_dim=MAX_BEAMS))
    odom: tuple = spec(Vec(3))
    epoch: int = spec(Int(), default=0)  # the world process of the tick


@dataclass(frozen=True)
class Odometry:
    """Wheel odometry: ``pose`` in the odom frame, ``twist`` (v m/s, w rad/s) in the robot frame."""

    robot: str = spec(RobotId())
    seq: int = spec(Int())
    stamp: float = spec(Float(lo=0.0))
    pose: tuple = spec(Vec(3))
    twist: tuple = spec(Vec(2))
    epoch: int = spec(Int(), default=0)  # the world process of the tick


@dataclass(frozen=True)
class SentCount:
    """Radio frames sent to ``addressee`` while acting on one tick."""

    addressee: str = spec(RobotId())
    frames: int = spec(Int(0, 1_000_000))


@dataclass(frozen=True)
class VelocityCommand:
    """Agent -> world: forward speed ``v`` (m/s) and turn rate ``w`` (rad/s), answering tick
    ``seq``; ``sent`` and ``broadcasts`` count the radio frames the agent sent while acting on
    it (the world passes the counts on to the receivers, never the frames)."""

    robot: str = spec(RobotId())
    seq: int = spec(Int())
    v: float = spec(Float(lo=-10.0, hi=10.0))
    w: float = spec(Float(lo=-20.0, hi=20.0))
    sent: tuple = spec(Nested(SentCount, MAX_ROBOTS), default=())
    broadcasts: int = spec(Int(0, 1_000_000), default=0)
    epoch: int = spec(Int(), default=0)  # the world process of the tick


@dataclass(frozen=True)
class PeerSighting:
    """One robot seen in line of sight: range (m) and bearing (rad, robot frame)."""

    peer: str = spec(RobotId())
    range_m: float = spec(Float(lo=0.0))
    bearing: float = spec(Float(lo=-7.0, hi=7.0))


@dataclass(frozen=True)
class PeerDetections:
    robot: str = spec(RobotId())
    seq: int = spec(Int())
    stamp: float = spec(Float(lo=0.0))
    sightings: tuple = spec(Nested(PeerSighting, MAX_ROBOTS))
    epoch: int = spec(Int(), default=0)  # the world process of the tick


@dataclass(frozen=True)
class LinkEntry:
    """The radio from ``peer`` to this robot: packet loss probability (1 = cannot hear)."""

    peer: str = spec(RobotId())
    distance_m: float = spec(Float(lo=0.0))
    walls: int = spec(Int(0, 100000))
    loss: float = spec(Float(lo=0.0, hi=1.0))


@dataclass(frozen=True)
class InFlight:
    """Radio frames ``peer`` sent to this robot (addressed to it or broadcast) while acting on
    the previous tick."""

    peer: str = spec(RobotId())
    frames: int = spec(Int(0, 1_000_000))


@dataclass(frozen=True)
class LinkRow:
    """This robot's row of the world's link table at tick ``seq``. ``in_flight`` lets the
    agent wait for every frame sent to it on the previous tick before acting, so that a
    lockstep run with radio traffic is deterministic."""

    robot: str = spec(RobotId())
    seq: int = spec(Int())
    stamp: float = spec(Float(lo=0.0))
    links: tuple = spec(Nested(LinkEntry, MAX_ROBOTS))
    in_flight: tuple = spec(Nested(InFlight, MAX_ROBOTS), default=())
    epoch: int = spec(Int(), default=0)  # the world process of the tick


@dataclass(frozen=True)
class RadioFrame:
    """One robot-to-robot packet: an encoded peer message (protocol/peer.py) sent by ``sender``
    while acting on tick ``tick``, the ``index``-th frame it sent that tick. The key says the
    addressee (``.../peer/<sender>/to/<addressee>``, or ``.../peer/<sender>/beacon``)."""

    sender: str = spec(RobotId())
    tick: int = spec(Int())
    index: int = spec(Int(0, 1_000_000))
    payload: bytes = spec(Blob(256 * 1024, 1))
    epoch: int = spec(Int(), default=0)  # the world process of the tick


@dataclass(frozen=True)
class AnchorCorrection:
    """How far the sender's SLAM moved its part of a committed edge since it anchored it:
    ``T_now_then`` (x m, y m, theta rad) carries the sender's anchor nodes of edge
    ``edge_id`` from their poses then to now (``agent.core.meeting.anchors``)."""

    edge_id: str = spec(Str(max_len=16, pattern=EDGE_ID_RE))
    T_now_then: tuple = spec(Vec(3))


@dataclass(frozen=True)
class AgentStatus:
    """Agent -> observers, once per processed scan. ``pose`` in the map frame, ``odom_pose`` in
    the odom frame; ``cpu_s`` and ``max_rss_mb`` describe the agent's own process."""

    robot: str = spec(RobotId())
    seq: int = spec(Int())
    stamp: float = spec(Float(lo=0.0))
    state: str = spec(Str(max_len=32))
    pose: tuple = spec(Vec(3))
    odom_pose: tuple = spec(Vec(3))
    map_rows: int = spec(Int())
    map_cols: int = spec(Int())
    scans_processed: int = spec(Int())
    scans_dropped: int = spec(Int())
    bad_messages: int = spec(Int())
    cpu_s: float = spec(Float(lo=0.0))
    max_rss_mb: float = spec(Float(lo=0.0))
    pid: int = spec(Int())
    cluster_frame: str = spec(Str(max_len=32), default="")  # '' until the robot knows its cluster
    cluster_members: tuple = spec(StrList(RobotId(), MAX_ROBOTS), default=())
    T_frame_robot: tuple = spec(
        Vec(3), default=(0.0, 0.0, 0.0)
    )  # this robot's map frame in the cluster frame
    cluster_digest: str = spec(Str(max_len=64), default="")
    radio_bytes_sent: int = spec(Int(), default=0)
    radio_bytes_received: int = spec(Int(), default=0)
    radio_frames_lost: int = spec(Int(), default=0)  # dropped by the radio gate
    map_seq: int = spec(Int(lo=-1), default=-1)  # the seq of its latest map snapshot (-1: none yet)
    vetoed_edges: int = spec(Int(), default=0)  # edges its cluster state holds and its views veto
    edges_digest: str = spec(Str(max_len=64), default="")  # of every edge its cluster state holds
    rechecks: int = spec(Int(), default=0)  # rechecks of its committed edges done (after the commit)
    signature_rejections: int = spec(Int(), default=0)  # received edges and vetoes badly signed, dropped
    # edges its cluster state holds without both ends' valid signatures (a fleet's: 0; a plain run: 0)
    unsigned_edges: int = spec(Int(), default=0)
    state_reason: str = spec(Str(max_len=MAX_STATE_REASON_CHARS), default="")  # why it is in its state
    # its end's correction of each edge it anchored, at its map now (what its shares carry)
    anchor_corrections: tuple = spec(Nested(AnchorCorrection, MAX_EDGE_CORRECTIONS), default=())


@dataclass(frozen=True)
class MergeReport:
    """Agent -> observers (for scoring only, never to robots): one step of a merge with
    ``peer``. ``T_robot_peer`` maps the peer's map frame into this robot's; ``cpu_ms`` is the
    CPU time of the decision (localization plus search or verification)."""

    robot: str = spec(RobotId())
    stamp: float = spec(Float(lo=0.0))
    kind: str = spec(Str(max_len=32))
    peer: str = spec(RobotId())
    T_robot_peer: tuple = spec(Vec(3))
    omega: float = spec(Float(lo=0.0, hi=1.0))
    reason: str = spec(Str(max_len=256))
    cpu_ms: float = spec(Float(lo=0.0))


@dataclass(frozen=True)
class MapSnapshot:
    """A robot's occupancy grid in its map frame. ``occupancy`` int8 [rows, cols] in the ROS
    convention (-1 unknown, 0..100 occupied probability in percent); row r, col c covers
    x in origin_x + [c, c+1) * resolution, y in origin_y + [r, r+1) * resolution."""

    robot: str = spec(RobotId())
    seq: int = spec(Int())
    stamp: float = spec(Float(lo=0.0))
    resolution: float = spec(Float(lo=1e-3, hi=10.0))
    origin: tuple = spec(Vec(2))
    occupancy: np.ndarray = spec(Array("int8", (None, None), max_dim=MAX_MAP_DIM, compress=True))
    cluster_members: tuple = spec(
        StrList(RobotId(), MAX_ROBOTS), default=()
    )  # the robot's cluster at this tick


@dataclass(frozen=True)
class Trajectory:
    """A robot's whole trajectory as it believes it now (answer to a trajectory query): one
    row per scan its SLAM processed, oldest first; ``seqs`` int64 [n] the scans' ticks,
    ``stamps`` float64 [n] their times (s, the source's clock), ``poses`` float64 [n, 3]
    T_map_robot (x m, y m, theta rad) at the pose graph's current solution, so loop closures
    found after a scan also correct it (``AgentStatus.pose`` is the belief at the scan's time).
    A robot with more scans answers with its newest ``MAX_TRAJECTORY``."""

    robot: str = spec(RobotId())
    seqs: np.ndarray = spec(Array("int64", (None,), max_dim=MAX_TRAJECTORY, compress=True))
    stamps: np.ndarray = spec(Array("float64", (None,), max_dim=MAX_TRAJECTORY, compress=True))
    poses: np.ndarray = spec(Array("float64", (None, 3), max_dim=MAX_TRAJECTORY, compress=True))

    def __post_init__(self):
        n = len(self.seqs)
        if len(self.stamps) != n or len(self.poses) != n:
            raise ProtocolError(
                "poses", f"{n} seqs, {len(self.stamps)} stamps and {len(self.poses)} poses differ"
            )
        if n > 1 and not (np.diff(self.seqs) > 0).all():
            raise ProtocolError("seqs", "must increase")


@dataclass(frozen=True)
class TruthFrame:
    """World or log replay -> orchestrator only: true (or reference) poses (x, y, theta) in the
    world frame, float64 [n, 3], each robot's odometry origin T_world_odom (its true pose at
    its first scan), float64 [n, 3], and each robot's time in its source (s): the sim time, or
    the log timestamp of the scan a replay plays this tick, float64 [n]."""

    seq: int = spec(Int())
    stamp: float = spec(Float(lo=0.0))
    robots: tuple = spec(StrList(RobotId(), MAX_ROBOTS))
    poses: np.ndarray = spec(Array("float64", (None, 3), max_dim=MAX_ROBOTS))
    odom_origins: np.ndarray = spec(Array("float64", (None, 3), max_dim=MAX_ROBOTS))
    source_stamps: np.ndarray = spec(Array("float64", (None,), max_dim=MAX_ROBOTS))
    epoch: int = spec(Int(), default=0)  # the world process of the tick
    # the agents a lockstep world goes on without: alive, but silent for a whole tick limit
    unanswered: tuple = spec(StrList(RobotId(), MAX_ROBOTS), default=())


@dataclass(frozen=True)
class Hold:
    """World -> orchestrator only: a lockstep world started with ``--hold-at-snapshots`` has
    published tick ``seq`` (at ``stamp``), the agents ``answered`` have answered it (the
    others are gone or silent), and the next tick starts a new interval of map snapshots; the
    world waits for a Release of ``seq``."""

    seq: int = spec(Int())
    stamp: float = spec(Float(lo=0.0))
    epoch: int = spec(Int())
    answered: tuple = spec(StrList(RobotId(), MAX_ROBOTS), default=())


@dataclass(frozen=True)
class Release:
    """Orchestrator -> world: go on past tick ``seq`` of world ``epoch`` (the run goes on;
    to end it the orchestrator stops the world instead) once it has the first ``commands``
    world commands (``LinkFault``, ``Spawn``), so a command sent at a hold is taken at the
    same tick in every run of a seed."""

    seq: int = spec(Int())
    epoch: int = spec(Int())
    commands: int = spec(Int(), default=0)


@dataclass(frozen=True)
class LinkFault:
    """Orchestrator -> world: from sim time ``from_s`` until ``until_s`` (inf: to the end, or
    until a later fault on the pair) every radio link between a robot of ``side_a`` and one
    of ``side_b``, both ways, loses a fraction ``loss`` of its packets on top of the model
    (1: cut); on a pair the active fault numbered highest wins. ``kind`` (cut, loss,
    partition) is what the fault was asked as. ``number`` counts the orchestrator's world
    commands from 1 (``Release.commands``); 0 is a cut of the world's own params."""

    number: int = spec(Int())
    kind: str = spec(Str(max_len=16))
    side_a: tuple = spec(StrList(RobotId(), MAX_ROBOTS))
    side_b: tuple = spec(StrList(RobotId(), MAX_ROBOTS))
    loss: float = spec(Float(lo=0.0, hi=1.0))
    from_s: float = spec(Float(lo=0.0))
    until_s: float = spec(Float(lo=0.0, finite=False))

    def pairs(self) -> tuple[tuple[str, str], ...]:
        """Every pair across the sides (a robot on both sides is no pair with itself)."""
        return tuple((a, b) for a in self.side_a for b in self.side_b if a != b)


@dataclass(frozen=True)
class Spawn:
    """Orchestrator -> world: add robot ``robot`` at ``pose`` (x m, y m, theta rad, world
    frame) from the next tick on; its odometry starts there. ``number`` as ``LinkFault``'s."""

    number: int = spec(Int(lo=1))
    robot: str = spec(RobotId())
    pose: tuple = spec(Vec(3))


@dataclass(frozen=True)
class Restart:
    """Orchestrator -> world: robot ``robot``'s agent starts again (a new incarnation), so its
    base reboots: from the next tick its odometry starts again at (0, 0, 0) at its true pose,
    its new odometry frame. ``number`` as ``LinkFault``'s."""

    number: int = spec(Int(lo=1))
    robot: str = spec(RobotId())


@dataclass(frozen=True)
class Control:
    """``clusterslam ctl`` -> orchestrator (a query on ``keys.control``): act on a running
    fleet now, as a chaos action would (``protocol.chaos.control_action``): ``target`` is a
    robot, a pair ``A:B`` (cut, loss) or sides ``A,B/C,D`` (partition); ``loss`` a loss's
    fraction, ``pose`` a spawn's (x m, y m, theta rad)."""

    action: str = spec(Str(max_len=16))
    target: str = spec(Str(max_len=1024))
    for_s: float = spec(Float(lo=0.0, hi=1e6), default=0.0)
    loss: float = spec(Float(lo=0.0, hi=1.0), default=0.0)
    pose: tuple = spec(Vec(3), default=(0.0, 0.0, 0.0))


@dataclass(frozen=True)
class ControlReply:
    """Orchestrator -> ``clusterslam ctl``: the action is taken (``ok``) or why not."""

    ok: bool = spec(Bool())
    text: str = spec(Str(max_len=256))


@dataclass(frozen=True)
class Stop:
    """Orchestrator -> everyone: finish cleanly (``reason`` is logged)."""

    reason: str = spec(Str(max_len=256))
    now: bool = spec(Bool())


MESSAGE_TYPES: dict[str, type] = {
    cls.__name__: cls
    for cls in (
        LaserScan,
        Odometry,
        VelocityCommand,
        PeerDetections,
        LinkRow,
        RadioFrame,
        AgentStatus,
        MergeReport,
        MapSnapshot,
        Trajectory,
        TruthFrame,
        Hold,
        Release,
        LinkFault,
        Spawn,
        Restart,
        Control,
        ControlReply,
        Stop,
    )
}
