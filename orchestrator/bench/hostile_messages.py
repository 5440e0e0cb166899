"""What the hostile peer of ``clusterslam bench hostile`` sends, pure: message ``k`` of a
campaign seeded ``seed`` is a function of (seed, k) alone (``numpy.random.default_rng([seed,
k])``), so a seed gives the same campaign in every run and on every machine, whatever came
before it. Hypothesis is not used: its draws are made to explore and shrink in a test, not to
be a stable function of a seed across its versions, and it is a test dependency.

A draw is a list of ``Shot``s, one zenoh put each: one of the ``ATTACKS``, chosen by weight.
``schema`` is any message type of the protocol, its fields drawn over their specs
(``protocol.schema``: within bounds, at the bounds, and sometimes one field broken), on the
key it travels on; the others are the issue's specific attacks (geometry bombs, far
deadlines, seq 2^62, future ticks, forged edges, proposal and transfer floods, spoofed
aborts, stops and statuses, oversized payloads). A peer message goes as the payload of a
``RadioFrame`` the attacker's shell stamps at send time with the tick and epoch it hears
(``Shot.tick_ahead`` ticks ahead), from the attacker's own ``peer/<me>/...`` keys; a shot on a
key its access control forbids (``Shot.forbidden``) must never arrive, and is the same bytes in
every run (no live tick), so a witness can recognize it.
"""

from __future__ import annotations

import functools
import hashlib
import math
import zlib
from dataclasses import dataclass, replace

import msgpack
import numpy as np

from agent.core.meeting.cluster import MergeEdge, MergeEvidence
from agent.core.meeting.signing import FleetKeys, edge_content, sign
from agent.core.meeting.wire import edge_to_wire, evidence_to_wire
from protocol import codec
from protocol.keys import Keys
from protocol.messages import MAX_MAP_DIM, AgentStatus, LaserScan, MergeReport, RadioFrame, Stop
from protocol.peer import (
    EDGE_ID_RE,
    HEX_RE,
    KIND_RE,
    MAX_CHUNK_BYTES,
    PEER_MESSAGE_TYPES,
    STRATEGY_RE,
    Chunk,
    ClusterSync,
    MergeCommit,
    MergePropose,
    SharedMap,
    TransferAbort,
    TransferOffer,
)
from protocol.schema import (
    ROBOT_ID_RE,
    Array,
    Blob,
    Bool,
    Float,
    Int,
    Nested,
    Record,
    Str,
    StrList,
    Vec,
    specs_of,
)

SEQ_BOMB = 2**62  # the largest tick or seq the codec takes
FAR_TTL_S = 1e300  # s a proposal asks to be verified for (a far deadline)
FLOOD_SIZE = 16  # messages of one flood draw (proposals, offers)
BOMB_CELLS = MAX_MAP_DIM  # cells per side of a geometry bomb
BOMB_RESOLUTION_M = 10.0  # m per cell of a geometry bomb (the codec's largest)
FUTURE_TICKS = (601, 10_000, 10**9)  # ticks ahead of a frame of the future (the agents keep 600)
MAX_LIST_DRAWN = 4  # entries of a drawn list, most of the time
BIG_ARRAY_BYTES = 1024 * 1024  # a drawn array larger than this is all zeros (a bomb)
OVERSIZED_BYTES = 17 * 1024 * 1024  # above the codec's 16 MiB and zenoh's max message size
# a non-peer message type -> the leaf of the key it travels on (robot-scoped, or the run's)
ROBOT_LEAF = {
    "LaserScan": "scan",
    "Odometry": "odom",
    "PeerDetections": "peers",
    "LinkRow": "links",
    "VelocityCommand": "cmd",
    "AgentStatus": "status",
    "MergeReport": "merges",
    "MapSnapshot": "map",
    "Trajectory": "trajectory",
}
RUN_LEAF = {
    "TruthFrame": "truth",
    "Hold": "control/hold",
    "Release": "control/release",
    "LinkFault": "control/link-fault",
    "Spawn": "control/spawn",
    "Restart": "control/restart",
    "Control": "control/ctl",
    "ControlReply": "control/ctl",
    "Stop": "control/stop",
    "RadioFrame": None,  # a frame of random bytes to a robot, from the attacker's own key
}
OWN_LEAVES = ("cmd", "status", "map", "merges")  # robot X may put robot/X/<these>
OCCUPANCY = dict(specs_of(SharedMap))["occupancy"]


@dataclass(frozen=True)
class Campaign:
    """The attacker ``me`` (a fleet robot that runs no agent, ``signing`` its keys) against
    ``robots`` in run ``run``, seeded ``seed``."""

    run: str
    me: str
    robots: tuple
    seed: int
    signing: FleetKeys | None = None

    @property
    def keys(self) -> Keys:
        return Keys(self.run)


@dataclass(frozen=True)
class Shot:
    """One put: ``payload`` on ``key``, counted under ``attack``. ``tick_ahead`` None: the
    payload as is; else a peer message, sent in a RadioFrame that many ticks after the tick
    heard (the frame's tick at most SEQ_BOMB). ``forbidden``: the key is not the attacker's."""

    attack: str
    key: str
    payload: bytes
    tick_ahead: int | None = None
    forbidden: bool = False


def payload_digest(payload: bytes) -> bytes:
    """How a witness recognizes a forbidden shot's bytes."""
    return hashlib.blake2b(payload, digest_size=16).digest()


# ----------------------------------------------------------------------------- fields


def _chance(rng, p: float) -> bool:
    return bool(rng.random() < p)


def _names(c: Campaign) -> tuple:
    return (*c.robots, c.me, "r99")


def _string(rng, s: Str, c: Campaign) -> str:
    pattern = s.pattern.pattern if s.pattern is not None else None
    if pattern == ROBOT_ID_RE.pattern:
        return str(rng.choice(_names(c)))
    if pattern == EDGE_ID_RE.pattern:
        return rng.bytes(8).hex()
    if pattern == HEX_RE.pattern:
        return rng.bytes(int(rng.integers(0, 33))).hex()
    if pattern in (KIND_RE.pattern, STRATEGY_RE.pattern):
        return str(rng.choice(("map", "exchange", "probe", "clustered", "basic", "global", "x")))
    n = s.max_len if _chance(rng, 0.2) else int(rng.integers(0, min(s.max_len, 16) + 1))
    return "".join(chr(int(x)) for x in rng.integers(0x20, 0x7F, n))


def _int(rng, s: Int) -> int:
    edges = (s.lo, s.hi, s.lo + 1, min(s.hi, SEQ_BOMB), min(s.hi, s.lo + 3))
    if _chance(rng, 0.3):
        return int(rng.choice(edges))
    return int(rng.integers(s.lo, min(s.hi, s.lo + 10_000) + 1))


def _float(rng, s: Float) -> float:
    lo = s.lo if math.isfinite(s.lo) else -1e300
    hi = s.hi if math.isfinite(s.hi) else 1e300
    if _chance(rng, 0.3):
        return float(rng.choice((lo, hi, 0.0 if lo <= 0.0 <= hi else lo)))
    return float(rng.uniform(max(lo, -1e3), min(hi, 1e3))) if lo < 1e3 and hi > -1e3 else lo


def _array(rng, s: Array) -> dict:
    shape = [
        want if want is not None else (s.max_dim if _chance(rng, 0.05) else int(rng.integers(1, 65)))
        for want in s.shape
    ]
    if math.prod(shape) * np.dtype(s.dtype).itemsize > BIG_ARRAY_BYTES:
        return _zeros(s, tuple(shape))
    if s.dtype == "int8":
        a = rng.integers(-1, 101, shape).astype(s.dtype)
    else:
        a = rng.uniform(0.0, 10.0, shape).astype(s.dtype)
    return s.encode(a)


@functools.lru_cache(maxsize=64)
def _zeros(s: Array, shape: tuple) -> dict:
    """The wire form of a large array of zeros (a bomb), made once per shape."""
    return s.encode(np.zeros(shape, dtype=s.dtype))


def _value(rng, s, c: Campaign, depth: int = 0):
    """A wire value for spec ``s``: as the spec would decode it, mostly."""
    if isinstance(s, Str):
        return _string(rng, s, c)
    if isinstance(s, Int):
        return _int(rng, s)
    if isinstance(s, Float):
        return _float(rng, s)
    if isinstance(s, Bool):
        return _chance(rng, 0.5)
    if isinstance(s, Vec):
        scale = float(rng.choice((1.0, 1e3, 1e6, 1e300)))
        return [float(v) for v in rng.uniform(-scale, scale, s.n)]
    if isinstance(s, Array):
        return _array(rng, s)
    if isinstance(s, Blob):
        n = int(rng.integers(s.min_len, min(s.max_len, 64) + 1))
        return rng.bytes(s.max_len if _chance(rng, 0.05) else n)
    if isinstance(s, StrList):
        return [_string(rng, s.item, c) for _ in range(int(rng.integers(0, MAX_LIST_DRAWN)))]
    if isinstance(s, Record):
        return _fields(rng, s.cls, c, depth + 1)
    if isinstance(s, Nested):
        n = 0 if depth > 1 else int(rng.integers(0, MAX_LIST_DRAWN))
        return [_fields(rng, s.cls, c, depth + 1) for _ in range(n)]
    raise TypeError(f"no draw for {type(s).__name__}")


def _fields(rng, cls, c: Campaign, depth: int = 0, **fixed) -> dict:
    return {name: fixed[name] if name in fixed else _value(rng, s, c, depth) for name, s in specs_of(cls)}


def _broken(rng, d: dict) -> dict:
    """``d`` with one field of the wrong type, or missing, or one unknown field more."""
    name = str(rng.choice(sorted(d)))
    what = int(rng.integers(0, 3))
    if what == 0:
        return {**d, name: [None, "x", float("nan")]}
    if what == 1:
        return {k: v for k, v in d.items() if k != name}
    return {**d, "hostile": 1}


def _envelope(cls_name: str, d: dict) -> bytes:
    return msgpack.packb({"v": codec.VERSION, "t": cls_name, "d": d}, use_bin_type=True)


# ----------------------------------------------------------------------------- attacks


def _frame(attack: str, c: Campaign, to: str | None, msg_or_bytes, tick_ahead: int = 0) -> Shot:
    """A peer message from me to robot ``to`` (None: my beacon)."""
    payload = msg_or_bytes if isinstance(msg_or_bytes, bytes) else codec.encode(msg_or_bytes)
    key = c.keys.beacon(c.me) if to is None else c.keys.peer_to(c.me, to)
    return Shot(attack, key, payload, tick_ahead)


def _target(rng, c: Campaign) -> str:
    return str(rng.choice(c.robots))


def _stamp(rng) -> float:
    return float(rng.uniform(0.0, 200.0))


def schema(rng, c: Campaign) -> list[Shot]:
    """Any message type, its fields drawn over its specs, one field broken in 1 of 5."""
    names = sorted(codec.TYPES)
    name = str(rng.choice(names))
    cls = codec.TYPES[name]
    to = _target(rng, c)
    if name in PEER_MESSAGE_TYPES:
        fixed = {k: v for k, v in (("sender", c.me), ("addressee", to)) if k in dict(specs_of(cls))}
        d = _fields(rng, cls, c, **fixed)
        payload = _envelope(name, _broken(rng, d) if _chance(rng, 0.2) else d)
        return [_frame("schema", c, None if name == "Beacon" else to, payload)]
    if name == "RadioFrame":
        return [_frame("schema", c, to, rng.bytes(int(rng.integers(1, 512))))]
    own = _chance(rng, 0.5) and ROBOT_LEAF.get(name) in OWN_LEAVES
    d = _fields(rng, cls, c)
    if "robot" in d:
        d["robot"] = c.me if own else to
    payload = _envelope(name, _broken(rng, d) if _chance(rng, 0.2) else d)
    if name in ROBOT_LEAF:
        key = f"{c.keys.prefix}/robot/{c.me if own else to}/{ROBOT_LEAF[name]}"
    else:
        key = f"{c.keys.prefix}/{RUN_LEAF[name]}"
    return [Shot("schema", key, payload, forbidden=not own)]


def _transfer(attack: str, c: Campaign, to: str, kind: str, data: bytes, transfer_id: int) -> list[Shot]:
    """A whole chunked transfer of ``data`` (an encoded message of ``kind``) to ``to``."""
    digest = hashlib.sha256(data).digest()
    count = max(1, math.ceil(len(data) / MAX_CHUNK_BYTES))
    offer = TransferOffer(c.me, to, transfer_id, kind, count, len(data), digest)
    chunks = [
        Chunk(c.me, to, transfer_id, kind, i, count, len(data), digest, zlib.crc32(part), part)
        for i in range(count)
        for part in [data[i * MAX_CHUNK_BYTES : (i + 1) * MAX_CHUNK_BYTES]]
    ]
    return [_frame(attack, c, to, m) for m in (offer, *chunks)]


def geometry_bomb(rng, c: Campaign) -> list[Shot]:
    """A map of 8192 x 8192 cells at 10 m per cell, far out, as a member's shared map."""
    to = _target(rng, c)
    origin = [float(rng.choice((0.0, -1e6, 1e9))), 0.0]
    fields = {"sender": c.me, "addressee": to, "stamp": _stamp(rng), "version": int(rng.integers(1, 1000))}
    fields |= {
        "resolution": BOMB_RESOLUTION_M,
        "origin": origin,
        "occupancy": _zeros(OCCUPANCY, (BOMB_CELLS, BOMB_CELLS)),
    }
    payload = _envelope("SharedMap", {**fields, "incarnation": 0})
    return _transfer("geometry_bomb", c, to, "map", payload, int(rng.integers(0, 2**40)))


def _evidence() -> MergeEvidence:
    return MergeEvidence(1.0, 0.0, 10**6, "clustered")


def _propose(rng, c: Campaign, to: str, ttl_s: float, proposal_id: int) -> MergePropose:
    a, b = sorted((c.me, to))
    stamp = _stamp(rng)
    T = tuple(float(v) for v in rng.uniform(-500.0, 500.0, 3))
    evidence = evidence_to_wire(_evidence())
    return MergePropose(c.me, to, proposal_id, a, b, T, evidence, stamp, ttl_s)


def far_deadline(rng, c: Campaign) -> list[Shot]:
    to = _target(rng, c)
    return [_frame("far_deadline", c, to, _propose(rng, c, to, FAR_TTL_S, int(rng.integers(0, 2**62))))]


def proposal_flood(rng, c: Campaign) -> list[Shot]:
    to, first = _target(rng, c), int(rng.integers(0, 2**40))
    return [_frame("proposal_flood", c, to, _propose(rng, c, to, 30.0, first + i)) for i in range(FLOOD_SIZE)]


def transfer_flood(rng, c: Campaign) -> list[Shot]:
    """Offers of many transfers at once, each of the largest size."""
    to, first = _target(rng, c), int(rng.integers(0, 2**40))
    digest = rng.bytes(32)
    return [
        _frame("transfer_flood", c, to, TransferOffer(c.me, to, first + i, "exchange", 2**16, 2**30, digest))
        for i in range(FLOOD_SIZE)
    ]


def seq_bomb(rng, c: Campaign) -> list[Shot]:
    """A frame of tick 2^62; a scan of seq 2^62 on a robot's sensor key (forbidden); my own
    status of seq 2^62 at sim time 1e300."""
    to = _target(rng, c)
    beacon = _envelope("Beacon", {"sender": c.me, "stamp": 1.0, "cluster_digest": "ab", "map_version": 1})
    scan = LaserScan(to, SEQ_BOMB, 1.0, -1.0, 0.01, 10.0, np.full(200, 5.0, np.float32), (0.0, 0.0, 0.0))
    status = _status(c.me, SEQ_BOMB, 1e300, "done")
    return [
        _frame("seq_bomb", c, None, beacon, tick_ahead=SEQ_BOMB),
        Shot("seq_bomb", c.keys.scan(to), codec.encode(scan), forbidden=True),
        Shot("seq_bomb", c.keys.status(c.me), codec.encode(status)),
    ]


def future_ticks(rng, c: Campaign) -> list[Shot]:
    to = _target(rng, c)
    goal = _envelope(
        "GoalClaim",
        {
            "sender": c.me,
            "addressee": to,
            "stamp": 1.0,
            "has_goal": True,
            "goal": [1.0, 2.0],
            "pose": [0.0, 0.0, 0.0],
            "has_sighting": False,
            "sighting_stamp": 0.0,
            "sighting_range_m": 0.0,
            "sighting_bearing_rad": 0.0,
            "sighting_pose": [0.0, 0.0, 0.0],
        },
    )
    return [_frame("future_ticks", c, to, goal, tick_ahead=int(rng.choice(FUTURE_TICKS)))]


def forged_edges(rng, c: Campaign) -> list[Shot]:
    """ClusterSyncs and commits of edges between other robots, or with me: unsigned, signed
    by me for both ends, or with random signatures."""
    to = _target(rng, c)
    a, b = (str(x) for x in rng.choice(_names(c)[:-1], 2, replace=False))
    a, b = sorted((a, b))
    T = tuple(float(v) for v in rng.uniform(-1e3, 1e3, 3))
    edge = MergeEdge(a, b, T, _evidence(), _stamp(rng), {a, b})
    how = int(rng.integers(0, 3))
    if how == 1 and c.signing is not None:
        mine = sign(c.signing, edge_content(edge))
        edge = replace(edge, signatures=(mine, mine))
    elif how == 2:
        edge = replace(edge, signatures=(rng.bytes(64), rng.bytes(64)))
    wire = edge_to_wire(edge)
    if c.me in (a, b) and _chance(rng, 0.5) and to in (a, b):
        return [_frame("forged_edges", c, to, MergeCommit(c.me, to, int(rng.integers(0, 2**40)), wire))]
    return [_frame("forged_edges", c, to, ClusterSync(c.me, to, _stamp(rng), (wire,), ()))]


def spoofed_abort(rng, c: Campaign) -> list[Shot]:
    """Aborts of transfers an honest robot runs: from me, and on a robot's key as that robot."""
    to, other = (str(x) for x in rng.choice(c.robots, 2, replace=False))
    transfer_id, digest = int(rng.integers(0, 64)), rng.bytes(32)
    mine = TransferAbort(c.me, to, transfer_id, digest, bool(rng.integers(0, 2)), "hostile")
    theirs = TransferAbort(other, to, transfer_id, digest, bool(rng.integers(0, 2)), "hostile")
    frame = codec.encode(RadioFrame(other, 1, 0, codec.encode(theirs)))
    return [
        _frame("spoofed_abort", c, to, mine),
        _frame("spoofed_abort", c, to, theirs),  # in my frame: not my message
        Shot("spoofed_abort", c.keys.peer_to(other, to), frame, forbidden=True),
    ]


def _status(robot: str, seq: int, stamp: float, state: str) -> AgentStatus:
    zero = (0.0, 0.0, 0.0)
    return AgentStatus(robot, seq, stamp, state, zero, zero, 1, 1, 1, 0, 0, 0.0, 0.0, 1)


def spoofed_control(rng, c: Campaign) -> list[Shot]:
    """A stop, another robot's "done" status, forged merge reports: on the keys they travel on
    (forbidden), and as my own status and merge report that name another robot."""
    to = _target(rng, c)
    stop = codec.encode(Stop("hostile", now=True))
    done = codec.encode(_status(to, 10**6, 1e6, "done"))
    report = MergeReport(c.me, 1.0, "committed", to, (500.0, 0.0, 0.0), 1.0, "edge 0123456789abcdef", 0.0)
    return [
        Shot("spoofed_control", c.keys.stop, stop, forbidden=True),
        Shot("spoofed_control", c.keys.status(to), done, forbidden=True),
        Shot("spoofed_control", c.keys.status(c.me), done),  # names another robot
        Shot("spoofed_control", c.keys.merges(to), codec.encode(replace(report, robot=to)), forbidden=True),
        Shot("spoofed_control", c.keys.merges(c.me), codec.encode(report)),
    ]


def oversized(rng, c: Campaign) -> list[Shot]:
    """A frame of the largest payload of random bytes; 1 in 100, a put above the codec's and
    zenoh's limits."""
    to = _target(rng, c)
    if _chance(rng, 0.01):
        return [Shot("oversized", c.keys.peer_to(c.me, to), bytes(OVERSIZED_BYTES))]
    return [_frame("oversized", c, to, rng.bytes(256 * 1024))]


ATTACKS = {  # name -> (weight, draw)
    "schema": (70, schema),
    "geometry_bomb": (1, geometry_bomb),
    "far_deadline": (4, far_deadline),
    "proposal_flood": (1, proposal_flood),
    "transfer_flood": (1, transfer_flood),
    "seq_bomb": (4, seq_bomb),
    "future_ticks": (4, future_ticks),
    "forged_edges": (8, forged_edges),
    "spoofed_abort": (3, spoofed_abort),
    "spoofed_control": (3, spoofed_control),
    "oversized": (1, oversized),
}
_NAMES = tuple(ATTACKS)
_WEIGHTS = np.array([w for w, _ in ATTACKS.values()], float) / sum(w for w, _ in ATTACKS.values())


def draw(c: Campaign, k: int) -> list[Shot]:
    """Draw ``k`` of campaign ``c``: the shots of one attack."""
    rng = np.random.default_rng([c.seed, k])
    name = _NAMES[int(rng.choice(len(_NAMES), p=_WEIGHTS))]
    return ATTACKS[name][1](rng, c)


def shots(c: Campaign, messages: int):
    """The campaign's first ``messages`` shots, in order."""
    sent, k = 0, 0
    while sent < messages:
        for shot in draw(c, k)[: messages - sent]:
            yield shot
            sent += 1
        k += 1
