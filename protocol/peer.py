"""Robot-to-robot messages over the radio: beacons, chunked transfers, merge negotiation.

Every message names its ``sender`` and (except the broadcast ``Beacon``) its ``addressee``,
so a message is self-contained: no zenoh attachment, no key expression is needed to know
who talks to whom. Field specs are those of ``protocol.schema``; cross-field rules are
checked on construction (so also on decode) and raise ``ProtocolError`` naming the field.

Times are sim seconds (the world's clock, shared by all robots). Transforms ``T_a_b`` map
robot b's map frame into robot a's (x, y in m, theta in rad).
"""

from __future__ import annotations

import hashlib
import re
from dataclasses import dataclass

import msgpack
import numpy as np

from protocol.messages import (
    EDGE_ID_RE,
    MAX_BEAMS,
    MAX_EDGE_CORRECTIONS,
    MAX_MAP_DIM,
    MAX_ROBOTS,
    MAX_TRAJECTORY,
    AnchorCorrection,
)
from protocol.schema import (
    Array,
    Blob,
    Bool,
    Float,
    Int,
    Nested,
    ProtocolError,
    Record,
    RobotId,
    Str,
    StrList,
    Vec,
    encode_fields,
    spec,
)

MAX_CHUNK_BYTES = 16 * 1024  # payload bytes one Chunk may carry
MAX_CHUNKS = 1 << 16  # chunks one transfer may have
MAX_SACK_BYTES = 32  # selective-ack bitmap: 256 chunks beyond the contiguous prefix
DIGEST_BYTES = 32  # sha256
MAX_REASON_CHARS = 160
DIGEST_CHARS = 16  # hex characters of a proposal's digest (64-bit blake2b)
KIND_RE = re.compile(r"^[A-Za-z0-9_.-]{1,32}$")
HEX_RE = re.compile(r"^[0-9a-f]{0,64}$")
STRATEGY_RE = re.compile(r"^[A-Za-z0-9_-]{1,32}$")  # a merge strategy's name (Evidence, MergeEvidence)
MAX_WIRE_EDGES = 4096  # edges one cluster state (ClusterSync, ExchangeBundle) may carry
# edges, and as many vetoes, that one ClusterSync may be sent with: signed and at their largest
# (32-character ids, 522 B an edge, 292 B a veto), with MAX_ROBOTS map versions, it still fits
# one RadioFrame (256 KiB); a bigger state goes in several
MAX_SYNC_ITEMS = 256
SYNC_BUCKETS = 64  # anti-entropy buckets (SyncSummary): an edge's is its id's first byte mod this
MAX_BUNDLE_SCANS = 64  # scans one ExchangeBundle may carry
SIGNATURE_BYTES = 64  # an Ed25519 signature (agent.core.meeting.signing); empty: unsigned


def _check(ok: bool, field_path: str, reason: str) -> None:
    if not ok:
        raise ProtocolError(field_path, reason)


def _addressed(msg) -> None:
    _check(msg.sender != msg.addressee, "addressee", f"{msg.sender!r} cannot address itself")


def _digest_spec() -> Blob:
    return Blob(DIGEST_BYTES, DIGEST_BYTES)


def _signature_spec():
    return spec(Blob(SIGNATURE_BYTES), default=b"")


def _signature_or_none(signature: bytes, field_path: str) -> None:
    _check(
        len(signature) in (0, SIGNATURE_BYTES),
        field_path,
        f"{len(signature)} bytes, expected {SIGNATURE_BYTES} (signed) or 0 (unsigned)",
    )


# ----------------------------------------------------------------------------- discovery


@dataclass(frozen=True)
class Beacon:
    """Broadcast about once a second: who I am, a digest of my cluster state (anti-entropy
    compares digests; lowercase hex, e.g. ``agent.core.meeting.cluster.state_digest``) and the version
    of my latest map. The only message without an addressee."""

    sender: str = spec(RobotId())
    stamp: float = spec(Float(lo=0.0))
    cluster_digest: str = spec(Str(max_len=64, pattern=HEX_RE))
    map_version: int = spec(Int())


# ----------------------------------------------------------------------------- transfers


@dataclass(frozen=True)
class TransferOffer:
    """Announces (at the start) or probes (when contact returns) transfer ``transfer_id`` of
    ``total_bytes`` bytes in ``count`` chunks, whose sha256 is ``digest``. The addressee
    answers with its ``ChunkAck`` (what it holds) or a ``TransferAbort`` (refused, finished
    badly, or forgotten)."""

    sender: str = spec(RobotId())
    addressee: str = spec(RobotId())
    transfer_id: int = spec(Int())
    kind: str = spec(Str(max_len=32, pattern=KIND_RE))
    count: int = spec(Int(1, MAX_CHUNKS))
    total_bytes: int = spec(Int(0, MAX_CHUNKS * MAX_CHUNK_BYTES))
    digest: bytes = spec(_digest_spec())

    def __post_init__(self):
        _addressed(self)
        _check(
            self.total_bytes <= self.count * MAX_CHUNK_BYTES,
            "total_bytes",
            f"{self.total_bytes} bytes do not fit in {self.count} chunks of {MAX_CHUNK_BYTES}",
        )
        _check(
            self.count <= max(1, self.total_bytes),
            "count",
            f"{self.count} chunks for {self.total_bytes} bytes",
        )


@dataclass(frozen=True)
class Chunk:
    """Chunk ``index`` (0-based) of ``count``: self-describing (it repeats the transfer's size
    and digest), so a receiver can start or resume from any chunk. ``crc32`` (zlib) covers
    ``data``; a chunk whose data fails it is dropped and sent again."""

    sender: str = spec(RobotId())
    addressee: str = spec(RobotId())
    transfer_id: int = spec(Int())
    kind: str = spec(Str(max_len=32, pattern=KIND_RE))
    index: int = spec(Int(0, MAX_CHUNKS - 1))
    count: int = spec(Int(1, MAX_CHUNKS))
    total_bytes: int = spec(Int(0, MAX_CHUNKS * MAX_CHUNK_BYTES))
    digest: bytes = spec(_digest_spec())
    crc32: int = spec(Int(0, 2**32 - 1))
    data: bytes = spec(Blob(MAX_CHUNK_BYTES))

    def __post_init__(self):
        _addressed(self)
        _check(self.index < self.count, "index", f"{self.index} is not below count {self.count}")
        _check(
            self.total_bytes <= self.count * MAX_CHUNK_BYTES,
            "total_bytes",
            f"{self.total_bytes} bytes do not fit in {self.count} chunks of {MAX_CHUNK_BYTES}",
        )
        _check(
            len(self.data) <= self.total_bytes,
            "data",
            f"{len(self.data)} bytes, more than the transfer's {self.total_bytes}",
        )


@dataclass(frozen=True)
class ChunkAck:
    """What the receiver of transfer (``transfer_id``, ``digest``) holds: every chunk up to
    ``highest_contiguous`` (-1: none yet), and chunk ``highest_contiguous + 1 + k`` for every
    set bit k of ``selective`` (bit k is bit ``k % 8`` of byte ``k // 8``, LSB first)."""

    sender: str = spec(RobotId())
    addressee: str = spec(RobotId())
    transfer_id: int = spec(Int())
    digest: bytes = spec(_digest_spec())
    highest_contiguous: int = spec(Int(-1, MAX_CHUNKS - 1))
    selective: bytes = spec(Blob(MAX_SACK_BYTES))

    def __post_init__(self):
        _addressed(self)


@dataclass(frozen=True)
class TransferAbort:
    """Either side drops transfer (``transfer_id``, ``digest``): nothing of it is or will be
    delivered. ``by_receiver`` tells the direction: True when the transfer's receiver gives up
    (the addressee sent the transfer), False when its sender does. ``reason`` is logged."""

    sender: str = spec(RobotId())
    addressee: str = spec(RobotId())
    transfer_id: int = spec(Int())
    digest: bytes = spec(_digest_spec())
    by_receiver: bool = spec(Bool())
    reason: str = spec(Str(max_len=MAX_REASON_CHARS))

    def __post_init__(self):
        _addressed(self)


# ----------------------------------------------------------------------------- negotiation


@dataclass(frozen=True)
class Evidence:
    """Scores of one transform by one robot (mirrors ``agent.core.meeting.cluster.MergeEvidence``)."""

    omega: float = spec(Float(lo=0.0, hi=1.0))  # acceptance index (thesis eq. 4)
    picture_distance: float = spec(Float(lo=0.0))  # picture distance psi (thesis eq. 2), cells
    overlap_cells: int = spec(Int())  # cells known in both maps under the transform
    strategy: str = spec(Str(max_len=32, pattern=STRATEGY_RE))  # merge strategy, e.g. "clustered"


@dataclass(frozen=True)
class Edge:
    """A committed merge edge as it travels (mirrors ``agent.core.meeting.cluster.MergeEdge``):
    ``T_a_b`` with the proposer's ``evidence``, committed at sim time ``stamp``; in a fleet
    (``--secure``) each end's Ed25519 signature of its content (empty: unsigned)."""

    a: str = spec(RobotId())
    b: str = spec(RobotId())
    T_a_b: tuple = spec(Vec(3))
    evidence: Evidence = spec(Record(Evidence))
    stamp: float = spec(Float(lo=0.0))
    verified_by: tuple = spec(StrList(RobotId(), max_len=2))
    a_incarnation: int = spec(Int(), default=0)  # the ends' incarnations whose maps it joins
    b_incarnation: int = spec(Int(), default=0)
    a_signature: bytes = _signature_spec()
    b_signature: bytes = _signature_spec()

    def __post_init__(self):
        _check(self.a != self.b, "b", f"a robot cannot merge with itself ({self.a!r})")
        _signature_or_none(self.a_signature, "a_signature")
        _signature_or_none(self.b_signature, "b_signature")
        _check(
            set(self.verified_by) == {self.a, self.b} and len(self.verified_by) == 2,
            "verified_by",
            f"must list {self.a!r} and {self.b!r} once each",
        )


def _pair_is_ends(msg, a: str, b: str) -> None:
    _check(a != b, "b", f"a robot cannot merge with itself ({a!r})")
    _check(
        {a, b} == {msg.sender, msg.addressee},
        "a",
        f"edge {a}-{b} is not between {msg.sender} and {msg.addressee}",
    )


@dataclass(frozen=True)
class MergePropose:
    """The sender proposes the merge ``T_a_b`` ({a, b} = {sender, addressee}) with its own
    scores. Re-sent until answered; the addressee verifies for ``ttl_s`` after it reached it, on
    its own clock (the proposer's deadline is ``stamp + ttl_s`` on the proposer's)."""

    sender: str = spec(RobotId())
    addressee: str = spec(RobotId())
    proposal_id: int = spec(Int())
    a: str = spec(RobotId())
    b: str = spec(RobotId())
    T_a_b: tuple = spec(Vec(3))
    evidence: Evidence = spec(Record(Evidence))
    stamp: float = spec(Float(lo=0.0))
    ttl_s: float = spec(Float(lo=0.0))  # s a verdict is waited for, from when it is received
    a_incarnation: int = spec(Int(), default=0)  # the ends' incarnations, as the proposer knows them
    b_incarnation: int = spec(Int(), default=0)

    def __post_init__(self):
        _addressed(self)
        _pair_is_ends(self, self.a, self.b)


@dataclass(frozen=True)
class MergeVerdict:
    """The addressee of proposal (``addressee``, ``proposal_id``) answers: ``accept`` or not,
    why, and its own scores of the proposed transform. The same verdict is re-sent for every
    duplicate proposal. ``proposal_digest`` binds it to the content it judged (``proposal_digest``
    of the MergePropose): a verdict counts only for a proposal with that content. In a fleet,
    an accepting verdict carries ``edge_signature``, the sender's signature of the edge it
    accepts (the proposal's, stamped with the verdict's ``stamp``), empty otherwise."""

    sender: str = spec(RobotId())
    addressee: str = spec(RobotId())
    proposal_id: int = spec(Int())
    accept: bool = spec(Bool())
    reason: str = spec(Str(max_len=MAX_REASON_CHARS))
    evidence: Evidence = spec(Record(Evidence))
    stamp: float = spec(Float(lo=0.0))
    proposal_digest: str = spec(Str(max_len=DIGEST_CHARS))
    edge_signature: bytes = _signature_spec()

    def __post_init__(self):
        _addressed(self)
        _signature_or_none(self.edge_signature, "edge_signature")
        _check(self.accept or not self.edge_signature, "edge_signature", "a rejection signs no edge")


def proposal_digest(propose: MergePropose) -> str:
    """A hash of everything a proposal says (ends, transform, evidence, stamps, ttl, id):
    what a verdict is bound to. The same on both ends: the fields' encoding is exact."""
    data = msgpack.packb(encode_fields(propose))
    return hashlib.blake2b(data, digest_size=DIGEST_CHARS // 2).hexdigest()


@dataclass(frozen=True)
class MergeCommit:
    """The proposer committed ``edge`` for its proposal ``proposal_id`` (after an accepting
    verdict); the verifier commits the same edge."""

    sender: str = spec(RobotId())
    addressee: str = spec(RobotId())
    proposal_id: int = spec(Int())
    edge: Edge = spec(Record(Edge))

    def __post_init__(self):
        _addressed(self)
        _pair_is_ends(self, self.edge.a, self.edge.b)


# ----------------------------------------------------------------------------- cluster state


@dataclass(frozen=True)
class MapVersionEntry:
    """The newest map of ``robot`` the sender has heard of (mirrors
    ``agent.core.meeting.cluster.MapVersion``): its version counter and content digest."""

    robot: str = spec(RobotId())
    version: int = spec(Int())
    digest: str = spec(Str(max_len=64))
    incarnation: int = spec(Int(), default=0)


@dataclass(frozen=True)
class Veto:
    """An end's undo of a committed edge as it travels (mirrors
    ``agent.core.meeting.cluster.EdgeVeto``): robot ``by`` in its ``incarnation`` rechecked edge
    ``edge_id`` at sim time ``stamp`` and scored the disagreement ``evidence``; in a fleet,
    ``signature`` is ``by``'s Ed25519 signature of it (empty: unsigned)."""

    edge_id: str = spec(Str(max_len=16, pattern=EDGE_ID_RE))
    by: str = spec(RobotId())
    incarnation: int = spec(Int())
    evidence: Evidence = spec(Record(Evidence))
    stamp: float = spec(Float(lo=0.0))
    signature: bytes = _signature_spec()

    def __post_init__(self):
        _signature_or_none(self.signature, "signature")


def _check_state(msg) -> None:
    robots = [v.robot for v in msg.versions]
    _check(len(set(robots)) == len(robots), "versions", "a robot is listed twice")


@dataclass(frozen=True)
class ClusterSync:
    """Anti-entropy: part of the sender's cluster state (committed ``edges``, ``vetoes`` and
    the newest map version per robot), sent to a peer whose ``SyncSummary`` differed from the
    sender's state in the buckets these edges and vetoes fall in. The addressee joins it into
    its own (``agent.core.meeting.cluster.merge_states``)."""

    sender: str = spec(RobotId())
    addressee: str = spec(RobotId())
    stamp: float = spec(Float(lo=0.0))
    edges: tuple = spec(Nested(Edge, MAX_WIRE_EDGES))
    versions: tuple = spec(Nested(MapVersionEntry, MAX_ROBOTS))
    vetoes: tuple = spec(Nested(Veto, MAX_WIRE_EDGES), default=())

    def __post_init__(self):
        _addressed(self)
        _check_state(self)


@dataclass(frozen=True)
class BucketDigest:
    """The digest of one anti-entropy bucket's edge and veto ids (``bucket`` in
    [0, SYNC_BUCKETS))."""

    bucket: int = spec(Int(hi=SYNC_BUCKETS - 1))
    digest: str = spec(Str(max_len=16, pattern=HEX_RE))


@dataclass(frozen=True)
class SyncSummary:
    """Anti-entropy's first step, sent to a peer whose beacon carried another state digest:
    the digest of each non-empty bucket of the sender's edges and vetoes (increasing buckets;
    an edge and its vetoes share a bucket) and of its map versions. The addressee answers with
    a ``ClusterSync`` of its edges and vetoes in the buckets that differ, and its versions."""

    sender: str = spec(RobotId())
    addressee: str = spec(RobotId())
    stamp: float = spec(Float(lo=0.0))
    buckets: tuple = spec(Nested(BucketDigest, SYNC_BUCKETS))
    versions_digest: str = spec(Str(max_len=16, pattern=HEX_RE))

    def __post_init__(self):
        _addressed(self)
        indices = [b.bucket for b in self.buckets]
        _check(
            all(a < b for a, b in zip(indices, indices[1:], strict=False)), "buckets", "buckets must increase"
        )


# ----------------------------------------------------------------------------- meeting data


def _check_occupancy(occupancy: np.ndarray) -> None:
    _check(occupancy.size > 0, "occupancy", "the map has no cells")
    _check(
        bool(np.all((occupancy >= -1) & (occupancy <= 100))),
        "occupancy",
        "values must be -1 (unknown) or 0..100 (occupied %)",
    )


def _occupancy_spec() -> Array:
    return Array("int8", (None, None), max_dim=MAX_MAP_DIM, compress=True)


@dataclass(frozen=True)
class BundleScan:
    """One laser scan of the bundle's sender B: beams counter-clockwise from ``angle_min``
    (rad, B's robot frame), ``ranges`` float32 m (a beam with no return reads ``range_max``),
    ``pose`` B's SLAM pose T_b_B (x m, y m, theta rad) in B's map frame at sim time ``stamp``,
    and whether B's peer detector saw the bundle's addressee then (``sighted``) at bearing
    ``sighted_bearing`` (rad, B's robot frame; 0 when not sighted)."""

    stamp: float = spec(Float(lo=0.0))
    angle_min: float = spec(Float(lo=-7.0, hi=7.0))
    angle_increment: float = spec(Float(lo=-1.0, hi=1.0))
    range_max: float = spec(Float(lo=0.0, hi=1000.0))
    ranges: np.ndarray = spec(Array("float32", (None,), max_dim=MAX_BEAMS))
    pose: tuple = spec(Vec(3))
    sighted: bool = spec(Bool())
    sighted_bearing: float = spec(Float(lo=-7.0, hi=7.0))

    def __post_init__(self):
        _check(self.range_max > 0.0, "range_max", "must be > 0")
        _check(len(self.ranges) > 0, "ranges", "a scan needs at least one beam")
        _check(bool(np.all(self.ranges >= 0.0)), "ranges", "ranges must be >= 0")
        _check(
            self.sighted or self.sighted_bearing == 0.0,
            "sighted_bearing",
            "must be 0 when the addressee was not sighted",
        )


def _check_scans(msg) -> None:
    _check(len(msg.scans) > 0, "scans", "at least one scan is needed")
    stamps = [s.stamp for s in msg.scans]
    _check(all(a < b for a, b in zip(stamps, stamps[1:], strict=False)), "scans", "stamps must increase")
    _check(stamps[-1] <= msg.stamp, "scans", f"scan at {stamps[-1]} s after the message's stamp")


@dataclass(frozen=True)
class ScanProbe:
    """The first step of a meeting in 'clustered' mode (a chunked transfer of kind "probe"):
    the sender's recent ``scans`` (as in ``ExchangeBundle``, no map) so the pair's proposer can
    localize it before any map travels, and its map version."""

    sender: str = spec(RobotId())
    addressee: str = spec(RobotId())
    stamp: float = spec(Float(lo=0.0))
    map_version: int = spec(Int())
    scans: tuple = spec(Nested(BundleScan, MAX_BUNDLE_SCANS))

    def __post_init__(self):
        _addressed(self)
        _check_scans(self)


@dataclass(frozen=True)
class ExchangeBundle:
    """A data exchange at a meeting (sent as a chunked transfer of kind "exchange"): the
    sender's map (ROS int8 ``occupancy``, -1 unknown / 0..100 occupied %, laid out by
    ``resolution`` m per cell and ``origin`` (x, y) m of cell (0, 0)'s lower-left corner, in
    the sender's map frame) at version ``map_version``, its recent ``scans`` (oldest first,
    stamps increasing; the last one's pose is the sender's pose T_b_B at the bundle), and its
    cluster state (``edges``, ``versions``, ``vetoes``, as in ``ClusterSync``)."""

    sender: str = spec(RobotId())
    addressee: str = spec(RobotId())
    stamp: float = spec(Float(lo=0.0))
    map_version: int = spec(Int())
    resolution: float = spec(Float(lo=1e-3, hi=10.0))
    origin: tuple = spec(Vec(2))
    occupancy: np.ndarray = spec(_occupancy_spec())
    scans: tuple = spec(Nested(BundleScan, MAX_BUNDLE_SCANS))
    edges: tuple = spec(Nested(Edge, MAX_WIRE_EDGES))
    versions: tuple = spec(Nested(MapVersionEntry, MAX_ROBOTS))
    vetoes: tuple = spec(Nested(Veto, MAX_WIRE_EDGES), default=())

    def __post_init__(self):
        _addressed(self)
        _check_occupancy(self.occupancy)
        _check_scans(self)
        _check_state(self)


@dataclass(frozen=True)
class SharedMap:
    """A cluster member's map update (sent as a chunked transfer of kind "map"): ROS int8
    ``occupancy`` laid out by ``resolution`` and ``origin`` in the sender's map frame, at
    the sender's map ``version``, and ``node_poses`` [N, 3] the poses T_map_node (x m, y m,
    theta rad) of the sender's SLAM nodes at which that map is drawn, node k in row k (what
    the anchors of the sender's edges read, ``agent.core.meeting.anchors``), and the
    sender's ``corrections`` of its anchored edges at that map (one per edge)."""

    sender: str = spec(RobotId())
    addressee: str = spec(RobotId())
    stamp: float = spec(Float(lo=0.0))
    version: int = spec(Int())
    resolution: float = spec(Float(lo=1e-3, hi=10.0))
    origin: tuple = spec(Vec(2))
    occupancy: np.ndarray = spec(_occupancy_spec())
    incarnation: int = spec(Int(), default=0)  # the sender's, whose map this is
    node_poses: np.ndarray = spec(
        Array("float64", (None, 3), max_dim=MAX_TRAJECTORY, compress=True),
        default_factory=lambda: np.zeros((0, 3)),
    )
    corrections: tuple = spec(Nested(AnchorCorrection, MAX_EDGE_CORRECTIONS), default=())

    def __post_init__(self):
        _addressed(self)
        _check_occupancy(self.occupancy)
        ids = [c.edge_id for c in self.corrections]
        _check(len(set(ids)) == len(ids), "corrections", "an edge is listed twice")


@dataclass(frozen=True)
class GoalClaim:
    """A robot's exploration goal and where it is, sent about once a beacon period to the
    members of its cluster in range and to the other robots in range it saw lately: ``goal``
    (x, y) m in the sender's map frame, or none (``has_goal`` False, ``goal`` (0, 0));
    ``pose`` its T_map_robot at ``stamp`` (x m, y m, theta rad; what the frontiers are ranked
    by). To a robot of another cluster it adds its latest sighting of the addressee (else
    ``has_sighting`` False and zeros): at ``sighting_stamp``, range (m) and bearing (rad, the
    sender's robot frame) of the addressee, and the sender's T_map_robot then; with the
    addressee's own sighting of the sender at that tick, that relates the two map frames."""

    sender: str = spec(RobotId())
    addressee: str = spec(RobotId())
    stamp: float = spec(Float(lo=0.0))
    has_goal: bool = spec(Bool())
    goal: tuple = spec(Vec(2))
    pose: tuple = spec(Vec(3))
    has_sighting: bool = spec(Bool(), default=False)
    sighting_stamp: float = spec(Float(lo=0.0), default=0.0)
    sighting_range_m: float = spec(Float(lo=0.0), default=0.0)
    sighting_bearing_rad: float = spec(Float(lo=-7.0, hi=7.0), default=0.0)
    sighting_pose: tuple = spec(Vec(3), default=(0.0, 0.0, 0.0))

    def __post_init__(self):
        _addressed(self)
        _check(self.has_goal or tuple(self.goal) == (0.0, 0.0), "goal", "must be (0, 0) without a goal")
        sighting = (
            self.sighting_stamp,
            self.sighting_range_m,
            self.sighting_bearing_rad,
            *self.sighting_pose,
        )
        _check(
            self.has_sighting or not any(sighting),
            "has_sighting",
            "the sighting fields must be zeros without a sighting",
        )


PEER_MESSAGE_TYPES: dict[str, type] = {
    cls.__name__: cls
    for cls in (
        Beacon,
        TransferOffer,
        Chunk,
        ChunkAck,
        TransferAbort,
        MergePropose,
        MergeVerdict,
        MergeCommit,
        ClusterSync,
        SyncSummary,
        ScanProbe,
        ExchangeBundle,
        SharedMap,
        GoalClaim,
    )
}
