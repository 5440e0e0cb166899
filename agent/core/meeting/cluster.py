"""Cluster state without a leader: a state-based CRDT of committed merge edges.

A merge is an edge ``(a, b, T_a_b)`` that both robots verified: ``T_a_b`` maps points of
robot b's map frame into robot a's map frame (x, y in m, theta in rad). A robot's
``ClusterState`` is the grow-only set of committed edges it knows plus, per robot, the
newest map version it has heard. ``merge_states`` is set union plus newest-version-wins:
commutative, associative and idempotent, so replicas that received the same edges and
versions, in any order and with duplicates, hold equal states and derive equal views.

Derived views are pure functions of a state and never depend on set iteration order:

- the edges are taken strongest evidence first (``evidence_order``: omega, then overlap,
  then picture distance, then ``edge_id``), Kruskal's way: an edge between two trees joins
  them (a tree edge); an edge inside one tree closes a cycle whose other edges are all
  stronger, and if that cycle does not close within ``CYCLE_BOUND_M`` / ``CYCLE_BOUND_RAD``
  the edge is vetoed: no view uses it. So every replica that holds the same edges holds the
  same vetoes and views, whatever order the edges came in, and the spanning tree is the one
  of the strongest evidence;
- a cluster is a connected component of the edges not vetoed; its frame is the map frame of
  its lowest robot id in ``robot_order_key`` order (natural sort: ``r2 < r10``);
- ``transforms`` composes ``T_frame_member`` along the spanning tree from the frame robot;
- every edge outside the tree closes one cycle; its residual (identity when the cycle
  closes) measures inconsistency (``cycle_errors``; the vetoed ones are ``vetoed_edges``).

Canonical edges: an edge is always stored with ``a`` before ``b`` in robot order (a given
``(b, a, T_b_a)`` is stored as ``(a, b, T_b_a^-1)``), and its transform is snapped to a grid
(1 um in x, y; ``2 pi / HEADING_STEPS`` in theta) on which inversion is
exact to the grid, so the reverse statement of a stored edge is the same edge, bit for bit.
``edge_id`` hashes the canonical content: the same merge committed twice is one edge.

Its wire form (the edges and versions that peer messages carry) is ``wire.py``'s.
"""

from __future__ import annotations

import functools
import hashlib
import json
import math
import numbers
import re
from collections import deque
from dataclasses import dataclass, field
from typing import Iterable, Mapping

from agent.core.meeting.anchors import carried
from protocol.params import Params, non_negative, require
from protocol.peer import EDGE_ID_RE, SIGNATURE_BYTES, STRATEGY_RE, SYNC_BUCKETS
from protocol.schema import robot_id
from protocol.se2 import compose, inverse

TRANSLATION_STEPS_PER_M = 10**6  # stored edge translations are multiples of 1 um
HEADING_STEPS = 1 << 22  # stored edge rotations are multiples of 2 pi / HEADING_STEPS (~1.5 urad)
MAX_TRANSLATION_M = 1e6  # m; larger |x| or |y| in an edge transform is rejected
MAX_DIGEST_CHARS = 64  # characters of a member's map digest
ID_HEX_CHARS = 16  # hex characters of edge ids and digests (64-bit blake2b)
_DIGITS = re.compile(r"(\d+)")
# The veto rule's bound on a cycle's residual. Every replica must apply the same, so it is a
# protocol constant, not a robot's parameter. It is the false-merge bound (a transform this far
# from the truth is wrong): committed merges err by 0.003-0.03 m and 0.04-0.05 deg in our runs,
# so a cycle of right edges closes far inside it, and one that does not holds a wrong edge.
CYCLE_BOUND_M = 0.25
CYCLE_BOUND_RAD = math.radians(3.0)


@functools.lru_cache(maxsize=4096)
def robot_order_key(robot: str) -> tuple:
    """Total order of robot ids: natural sort (digit runs compare as integers, so ``r2 < r10``),
    ties (``r01`` vs ``r1``) broken by the plain string."""
    parts = _DIGITS.split(robot)
    return tuple(int(p) if i % 2 else p for i, p in enumerate(parts)), robot


def _count(value, where: str) -> int:
    require(
        not isinstance(value, bool) and isinstance(value, numbers.Integral) and value >= 0,
        f"{where}: expected an integer >= 0, got {value!r}",
    )
    return int(value)


def _hash_hex(content) -> str:
    data = json.dumps(content, separators=(",", ":"), ensure_ascii=True).encode()
    return hashlib.blake2b(data, digest_size=ID_HEX_CHARS // 2).hexdigest()


def _finite(value, where: str, lo: float = -math.inf, hi: float = math.inf) -> float:
    require(
        not isinstance(value, bool) and isinstance(value, numbers.Real),
        f"{where}: expected a number, got {type(value).__name__}",
    )
    value = float(value)
    require(
        math.isfinite(value) and lo <= value <= hi, f"{where}: {value} is not a finite number in [{lo}, {hi}]"
    )
    return value


def _signatures(value, where: str, count: int) -> tuple:
    """``count`` signatures, each SIGNATURE_BYTES long or empty (unsigned)."""
    try:
        signatures = tuple(bytes(v) for v in value)
    except TypeError:
        signatures = ()
    require(
        len(signatures) == count and all(len(v) in (0, SIGNATURE_BYTES) for v in signatures),
        f"{where}: expected {count} signatures of {SIGNATURE_BYTES} bytes or empty",
    )
    return signatures


def _snap(T) -> tuple[tuple[int, int, int], tuple[float, float, float]]:
    """Grid indices and values of a transform (x, y m; theta rad) snapped to the edge grid."""
    kx = round(T[0] * TRANSLATION_STEPS_PER_M)
    ky = round(T[1] * TRANSLATION_STEPS_PER_M)
    kt = round(T[2] * HEADING_STEPS / (2.0 * math.pi)) % HEADING_STEPS
    if kt >= HEADING_STEPS // 2:
        kt -= HEADING_STEPS  # theta in [-pi, pi)
    values = (
        kx / TRANSLATION_STEPS_PER_M,
        ky / TRANSLATION_STEPS_PER_M,
        kt * (2.0 * math.pi / HEADING_STEPS),
    )
    return (kx, ky, kt), values


@dataclass(frozen=True)
class MergeEvidence:
    """Why a merge was accepted, as scored by the robot that found it."""

    omega: float  # acceptance index (thesis eq. 4), in [0, 1]
    picture_distance: float  # picture distance psi of the accepted transform (thesis eq. 2), cells
    overlap_cells: int  # cells known in both maps under the transform
    strategy: str  # merge strategy that found it, e.g. "clustered" or "basic"

    def __post_init__(self):
        object.__setattr__(self, "omega", _finite(self.omega, "MergeEvidence.omega", 0.0, 1.0))
        object.__setattr__(
            self, "picture_distance", _finite(self.picture_distance, "MergeEvidence.picture_distance", 0.0)
        )
        object.__setattr__(self, "overlap_cells", _count(self.overlap_cells, "MergeEvidence.overlap_cells"))
        require(
            isinstance(self.strategy, str) and STRATEGY_RE.match(self.strategy) is not None,
            f"MergeEvidence.strategy: must match {STRATEGY_RE.pattern}, got {self.strategy!r}",
        )


@dataclass(frozen=True)
class MergeEdge:
    """A committed merge: ``T_a_b`` maps robot b's map frame into robot a's (x, y m, theta rad).

    Construction canonicalizes: ``a`` sorts before ``b`` (else the ends swap and the transform
    inverts), the transform is snapped to the edge grid, ``verified_by`` becomes a frozenset
    and must contain both ends. ``stamp`` is the commit time in sim seconds. ``incarnations``
    are the two ends' incarnations (a's, b's) whose maps it joins: a later incarnation of an
    end starts a new map, and the edge retires. ``edge_id`` is a 16-hex-digit hash of all
    canonical content. ``signatures`` are the ends' (a's, b's) Ed25519 signatures of that
    content (``signing``), each empty when unsigned; they swap with the ends and are no part
    of the edge's identity (an edge is its content).
    """

    a: str
    b: str
    T_a_b: tuple
    evidence: MergeEvidence
    stamp: float
    verified_by: frozenset
    incarnations: tuple = (0, 0)
    signatures: tuple = field(default=(b"", b""), compare=False, repr=False)
    edge_id: str = field(init=False, compare=False)

    def __post_init__(self):
        a, b = robot_id(self.a, "MergeEdge.a"), robot_id(self.b, "MergeEdge.b")
        require(a != b, f"MergeEdge: a robot cannot merge with itself ({a!r})")
        try:
            T = tuple(self.T_a_b)
        except TypeError:
            T = ()
        require(len(T) == 3, f"MergeEdge.T_a_b: expected (x, y, theta), got {self.T_a_b!r}")
        T = tuple(
            _finite(
                v,
                f"MergeEdge.T_a_b[{i}]",
                -MAX_TRANSLATION_M if i < 2 else -math.inf,
                MAX_TRANSLATION_M if i < 2 else math.inf,
            )
            for i, v in enumerate(T)
        )
        require(
            isinstance(self.evidence, MergeEvidence),
            f"MergeEdge.evidence: expected MergeEvidence, got {type(self.evidence).__name__}",
        )
        stamp = _finite(self.stamp, "MergeEdge.stamp", 0.0)
        require(
            not isinstance(self.verified_by, str) and isinstance(self.verified_by, Iterable),
            f"MergeEdge.verified_by: expected a collection of robot ids, got {self.verified_by!r}",
        )
        verified = frozenset(robot_id(r, "MergeEdge.verified_by") for r in self.verified_by)
        require(
            {a, b} <= verified,
            f"MergeEdge.verified_by: a committed edge needs both {a!r} and {b!r}, got {sorted(verified)}",
        )
        try:
            incarnations = tuple(self.incarnations)
        except TypeError:
            incarnations = ()
        require(
            len(incarnations) == 2, f"MergeEdge.incarnations: expected (a's, b's), got {self.incarnations!r}"
        )
        incarnations = tuple(_count(v, "MergeEdge.incarnations") for v in incarnations)
        signatures = _signatures(self.signatures, "MergeEdge.signatures", 2)
        if robot_order_key(b) < robot_order_key(a):
            a, b = b, a
            T = tuple(float(v) for v in inverse(T))
            incarnations = incarnations[::-1]
            signatures = signatures[::-1]
        grid, T = _snap(T)
        e = self.evidence
        edge_id = _hash_hex(
            [
                "edge-v2",
                a,
                b,
                list(incarnations),
                list(grid),
                stamp,
                e.omega,
                e.picture_distance,
                e.overlap_cells,
                e.strategy,
                sorted(verified, key=robot_order_key),
            ]
        )
        for name, value in (
            ("a", a),
            ("b", b),
            ("T_a_b", T),
            ("stamp", stamp),
            ("verified_by", verified),
            ("incarnations", incarnations),
            ("signatures", signatures),
            ("edge_id", edge_id),
        ):
            object.__setattr__(self, name, value)

    def incarnation_of(self, robot: str) -> int:
        return self.incarnations[0] if robot == self.a else self.incarnations[1]

    def T_from(self, robot: str) -> tuple:
        """The transform from the other end's frame into ``robot``'s frame."""
        if robot == self.a:
            return self.T_a_b
        require(robot == self.b, f"MergeEdge.T_from: {robot!r} is not an end of edge {self.a}-{self.b}")
        return tuple(float(v) for v in inverse(self.T_a_b))


@dataclass(frozen=True)
class MapVersion:
    """The newest map of a robot heard of: the robot's incarnation (its process start), a
    version counter within it and the map's digest."""

    version: int  # increases with every map the robot publishes
    digest: str  # hash of that map's content (at most MAX_DIGEST_CHARS characters)
    incarnation: int = 0  # the process start that made it; a later start is larger

    def __post_init__(self):
        object.__setattr__(self, "version", _count(self.version, "MapVersion.version"))
        object.__setattr__(self, "incarnation", _count(self.incarnation, "MapVersion.incarnation"))
        require(
            isinstance(self.digest, str) and len(self.digest) <= MAX_DIGEST_CHARS,
            f"MapVersion.digest: expected a string of at most {MAX_DIGEST_CHARS} characters, "
            f"got {self.digest!r}",
        )

    def order_key(self) -> tuple[int, int, str]:
        """A later incarnation wins, then a newer version; equal versions are ordered by digest
        so every replica picks the same."""
        return self.incarnation, self.version, self.digest


@dataclass(frozen=True)
class EdgeVeto:
    """An end's undo of a committed edge (the thesis's undo, after the commit): robot ``by``,
    an end of edge ``edge_id`` in its ``incarnation`` that the edge joins, rechecked the edge on
    its own map and the other end's later map and found them disagree along it; ``evidence``
    is what that recheck scored, ``stamp`` its sim time (s). Vetoes only grow: an undone edge
    stays in the state and no view uses it. ``veto_id`` hashes the content; ``signature`` is
    ``by``'s Ed25519 signature of it (``signing``; empty: unsigned), no part of its identity."""

    edge_id: str
    by: str
    incarnation: int
    evidence: MergeEvidence
    stamp: float
    signature: bytes = field(default=b"", compare=False, repr=False)
    veto_id: str = field(init=False, compare=False)

    def __post_init__(self):
        require(
            isinstance(self.edge_id, str) and EDGE_ID_RE.match(self.edge_id) is not None,
            f"EdgeVeto.edge_id: expected {ID_HEX_CHARS} lowercase hex digits, got {self.edge_id!r}",
        )
        robot_id(self.by, "EdgeVeto.by")
        incarnation = _count(self.incarnation, "EdgeVeto.incarnation")
        require(
            isinstance(self.evidence, MergeEvidence),
            f"EdgeVeto.evidence: expected MergeEvidence, got {type(self.evidence).__name__}",
        )
        stamp = _finite(self.stamp, "EdgeVeto.stamp", 0.0)
        e = self.evidence
        veto_id = _hash_hex(
            ["veto-v1", self.edge_id, self.by, incarnation, stamp]
            + [e.omega, e.picture_distance, e.overlap_cells, e.strategy]
        )
        (signature,) = _signatures((self.signature,), "EdgeVeto.signature", 1)
        for name, value in (
            ("incarnation", incarnation),
            ("stamp", stamp),
            ("signature", signature),
            ("veto_id", veto_id),
        ):
            object.__setattr__(self, name, value)

    def undoes(self, edge: MergeEdge) -> bool:
        """Whether this veto takes ``edge`` out of the views: it names the edge and comes from
        one of its ends, in the incarnation the edge joins (no other robot can undo it)."""
        return (
            self.edge_id == edge.edge_id
            and self.by in (edge.a, edge.b)
            and self.incarnation == edge.incarnation_of(self.by)
        )


@dataclass(frozen=True)
class ClusterState:
    """What one robot knows: committed edges, the newest map version heard per robot and the
    ends' vetoes of edges (``EdgeVeto``).

    ``edges`` and ``vetoes`` normalize to frozensets; ``versions`` (a mapping robot ->
    MapVersion, or pairs) normalizes to a tuple of (robot, MapVersion) pairs in robot order.
    """

    edges: frozenset = frozenset()
    versions: tuple = ()
    vetoes: frozenset = frozenset()

    def __post_init__(self):
        edges = frozenset(self.edges)
        for edge in edges:
            require(
                isinstance(edge, MergeEdge),
                f"ClusterState.edges: expected MergeEdge items, got {type(edge).__name__}",
            )
        pairs = self.versions.items() if isinstance(self.versions, Mapping) else self.versions
        versions = {}
        for robot, version in pairs:
            robot_id(robot, "ClusterState.versions")
            require(
                isinstance(version, MapVersion),
                f"ClusterState.versions[{robot!r}]: expected MapVersion, got {type(version).__name__}",
            )
            require(robot not in versions, f"ClusterState.versions: robot {robot!r} appears twice")
            versions[robot] = version
        vetoes = frozenset(self.vetoes)
        for veto in vetoes:
            require(
                isinstance(veto, EdgeVeto),
                f"ClusterState.vetoes: expected EdgeVeto items, got {type(veto).__name__}",
            )
        object.__setattr__(self, "edges", edges)
        object.__setattr__(self, "vetoes", vetoes)
        object.__setattr__(
            self, "versions", tuple(sorted(versions.items(), key=lambda rv: robot_order_key(rv[0])))
        )

    def version_of(self, robot: str) -> MapVersion | None:
        for r, v in self.versions:
            if r == robot:
                return v
        return None

    def incarnation_of(self, robot: str) -> int | None:
        """``robot``'s latest incarnation heard of (None: none heard)."""
        v = self.version_of(robot)
        return None if v is None else v.incarnation


@dataclass(frozen=True)
class Cluster:
    """A connected component: ``members`` in robot order; the frame is the first member's."""

    members: tuple  # robot ids, robot order
    edge_ids: tuple  # ids of the component's edges, sorted

    @property
    def frame(self) -> str:
        return self.members[0]


@dataclass(frozen=True)
class CycleError:
    """The residual of the cycle that the non-tree edge ``edge_id`` = (a, b) closes.

    The residual is T_b_b' = T_frame_b^-1 * T_frame_a * T_a_b (identity when the cycle
    closes): ``translation_m`` is its translation at b's map origin, ``rotation_rad`` its
    absolute rotation. ``cycle`` lists the cycle's edge ids: the tree path, then the edge.
    """

    edge_id: str
    cycle: tuple
    translation_m: float
    rotation_rad: float


@dataclass(frozen=True)
class ConsistencyParams(Params):
    """A robot's own check before it accepts a proposal: the cycle the edge would close must
    close within these (the veto rule that every replica applies uses CYCLE_BOUND_*)."""

    max_translation_m: float = non_negative(CYCLE_BOUND_M)  # m
    max_rotation_rad: float = non_negative(CYCLE_BOUND_RAD)  # rad


# ----------------------------------------------------------------------------- the CRDT


def merge_states(s1: ClusterState, s2: ClusterState) -> ClusterState:
    """Join of two states: union of edges and of vetoes, per robot the newest map version
    (ties by digest)."""
    versions = dict(s1.versions)
    for robot, v in s2.versions:
        mine = versions.get(robot)
        if mine is None or v.order_key() > mine.order_key():
            versions[robot] = v
    return ClusterState(s1.edges | s2.edges, versions, s1.vetoes | s2.vetoes)


def add_edge(state: ClusterState, edge: MergeEdge) -> ClusterState:
    """The state with ``edge`` committed (no change if it is already known)."""
    return ClusterState(state.edges | {edge}, state.versions, state.vetoes)


def add_veto(state: ClusterState, veto: EdgeVeto) -> ClusterState:
    """The state with ``veto`` (no change if it is already known)."""
    return ClusterState(state.edges, state.versions, state.vetoes | {veto})


def note_map_version(
    state: ClusterState, robot: str, version: int, map_digest: str, incarnation: int = 0
) -> ClusterState:
    """The state after hearing that ``robot``'s map is at ``version`` with ``map_digest`` in
    its ``incarnation``."""
    return merge_states(state, ClusterState(versions={robot: MapVersion(version, map_digest, incarnation)}))


def edge_ids(state: ClusterState) -> frozenset:
    return frozenset(e.edge_id for e in state.edges)


def missing_edges(mine: ClusterState, their_edge_ids: Iterable[str]) -> tuple:
    """Anti-entropy: the edges of ``mine`` that a peer holding ``their_edge_ids`` lacks, by id."""
    theirs = frozenset(their_edge_ids)
    return tuple(sorted((e for e in mine.edges if e.edge_id not in theirs), key=lambda e: e.edge_id))


def veto_ids(state: ClusterState) -> frozenset:
    return frozenset(v.veto_id for v in state.vetoes)


def edges_digest(state: ClusterState) -> str:
    """A short hash of the state's edges and the ends' vetoes (the cycle rule's vetoes follow
    from the edges): what replicas in contact must end up agreeing on, whatever clusters they
    are in."""
    return ids_digest(edge_ids(state), veto_ids(state))


def ids_digest(edge_id_list: Iterable[str], veto_id_list: Iterable[str]) -> str:
    """``edges_digest`` of a state holding exactly the edges and vetoes of these ids."""
    return _hash_hex(["edges-v2", sorted(edge_id_list), sorted(veto_id_list)])


def state_digest(state: ClusterState) -> str:
    """A short hash of the whole state: equal for equal states, so peers compare in one message."""
    return _hash_hex(
        [
            "state-v2",
            sorted(edge_ids(state)),
            [[r, v.version, v.digest] for r, v in state.versions],
            sorted(veto_ids(state)),
        ]
    )


def sync_bucket(edge_id: str) -> int:
    """The anti-entropy bucket of an edge (and of its vetoes): its id's first byte mod
    SYNC_BUCKETS."""
    return int(edge_id[:2], 16) % SYNC_BUCKETS


def bucket_digests(state: ClusterState) -> tuple[tuple[int, str], ...]:
    """(bucket, digest of its edge and veto ids) for every non-empty bucket, increasing: two
    states differ in exactly the buckets whose digests differ (up to hash collisions)."""
    return _bucket_digests(state.edges, state.vetoes)


@functools.lru_cache(maxsize=16)
def _bucket_digests(edges: frozenset, vetoes: frozenset) -> tuple[tuple[int, str], ...]:
    ids: dict[int, tuple[list, list]] = {}
    for e in edges:
        ids.setdefault(sync_bucket(e.edge_id), ([], []))[0].append(e.edge_id)
    for v in vetoes:
        ids.setdefault(sync_bucket(v.edge_id), ([], []))[1].append(v.veto_id)
    return tuple(
        (b, _hash_hex(["bucket-v1", sorted(edge_list), sorted(veto_list)]))
        for b, (edge_list, veto_list) in sorted(ids.items())
    )


def versions_digest(state: ClusterState) -> str:
    return _hash_hex(["versions-v1", [[r, v.incarnation, v.version, v.digest] for r, v in state.versions]])


def differing_buckets(mine: ClusterState, their_buckets: Mapping[int, str]) -> frozenset:
    """The buckets where my edges and vetoes differ from a peer's ``their_buckets``."""
    own = dict(bucket_digests(mine))
    return frozenset(b for b in set(own) | set(their_buckets) if own.get(b) != their_buckets.get(b))


def state_in_buckets(state: ClusterState, buckets: frozenset) -> ClusterState:
    """The part of ``state`` a peer that differs in ``buckets`` may lack: the edges and vetoes
    in those buckets, and every map version."""
    return ClusterState(
        frozenset(e for e in state.edges if sync_bucket(e.edge_id) in buckets),
        state.versions,
        frozenset(v for v in state.vetoes if sync_bucket(v.edge_id) in buckets),
    )


# ----------------------------------------------------------------------------- derived views


def evidence_order(edge: MergeEdge) -> tuple:
    """Strongest first: higher omega, more overlap, lower picture distance, then edge id."""
    e = edge.evidence
    return -e.omega, -e.overlap_cells, e.picture_distance, edge.edge_id


@dataclass(frozen=True)
class _Selection:
    """What the views use of a set of edges: ``tree`` (the strongest spanning forest, as an
    adjacency), ``used`` (the tree and every edge whose cycle closes, as an adjacency) and
    ``vetoed`` (a CycleError per edge whose cycle does not close, by edge id)."""

    tree: dict
    used: dict
    vetoed: tuple


def _adjacency_of_edges(edges) -> dict[str, tuple[tuple[str, MergeEdge], ...]]:
    """robot -> ((neighbour, edge), ...), neighbours in robot order and parallel edges by
    edge_id."""
    adjacency: dict[str, list[tuple[str, MergeEdge]]] = {}
    for e in edges:
        adjacency.setdefault(e.a, []).append((e.b, e))
        adjacency.setdefault(e.b, []).append((e.a, e))
    return {
        robot: tuple(sorted(links, key=lambda ne: (robot_order_key(ne[0]), ne[1].edge_id)))
        for robot, links in adjacency.items()
    }


@functools.lru_cache(maxsize=16)
def _selection_of(edges: frozenset) -> _Selection:
    # A robot's every step derives its cluster views, and edges change only at a merge.
    root: dict[str, str] = {}  # robot -> the root of its tree
    members: dict[str, list[str]] = {}  # root -> its tree's robots
    T_root: dict[str, tuple] = {}  # robot -> T_root_robot along the tree
    tree, used, vetoed = [], [], []
    for e in sorted(edges, key=evidence_order):
        for r in (e.a, e.b):
            if r not in root:
                root[r], members[r], T_root[r] = r, [r], (0.0, 0.0, 0.0)
        ra, rb = root[e.a], root[e.b]
        if ra == rb:
            t, r = _residual(T_root[e.a], e.T_a_b, T_root[e.b])
            if t > CYCLE_BOUND_M or r > CYCLE_BOUND_RAD:
                vetoed.append((e, t, r))
            else:
                used.append(e)
            continue
        if len(members[ra]) < len(members[rb]):  # the smaller tree hangs under the larger
            ra, rb = rb, ra
        near, far = (e.a, e.b) if root[e.a] == ra else (e.b, e.a)
        # T_ra_n = T_ra_near * T_near_far * T_rb_far^-1 * T_rb_n for every n of the far tree
        T_ra_rb = compose(compose(T_root[near], e.T_from(near)), inverse(T_root[far]))
        for n in members[rb]:
            root[n] = ra
            T_root[n] = tuple(float(v) for v in compose(T_ra_rb, T_root[n]))
        members[ra] += members.pop(rb)
        tree.append(e)
        used.append(e)
    tree_adjacency = _adjacency_of_edges(tree)
    found = []
    for e, t, r in vetoed:  # the cycle each vetoed edge breaks, along the final tree
        spanning = _spanning_tree(tree_adjacency, tree_adjacency, e.a)
        found.append(CycleError(e.edge_id, tuple(_tree_path(spanning, e.a, e.b)) + (e.edge_id,), t, r))
    return _Selection(
        tree_adjacency, _adjacency_of_edges(used), tuple(sorted(found, key=lambda ce: ce.edge_id))
    )


def live_edges(state: ClusterState) -> frozenset:
    """The edges the views take: those whose ends are still the incarnations they joined and
    that no end has undone (``EdgeVeto``). A robot's later incarnation retires its earlier
    ones' edges; retired and undone edges stay in the state, so the join stays a CRDT, but no
    view uses them."""
    return _live_of(state.edges, state.versions, state.vetoes)


@functools.lru_cache(maxsize=16)
def _live_of(edges: frozenset, versions: tuple, vetoes: frozenset) -> frozenset:
    latest = {r: v.incarnation for r, v in versions}
    undone = _undone_ids(edges, vetoes)
    live = frozenset(e for e in edges if e.edge_id not in undone and not _retired(e, latest))
    return edges if len(live) == len(edges) else live


def _retired(edge: MergeEdge, latest: dict) -> bool:
    """Whether an end of ``edge`` has a later incarnation than the one it joins (``latest``:
    robot -> its latest incarnation heard of)."""
    return any(edge.incarnation_of(r) < latest.get(r, 0) for r in (edge.a, edge.b))


def _undone_ids(edges: frozenset, vetoes: frozenset) -> frozenset:
    if not vetoes:
        return frozenset()
    by_id = {e.edge_id: e for e in edges}
    return frozenset(v.edge_id for v in vetoes if v.edge_id in by_id and v.undoes(by_id[v.edge_id]))


def retired_edges(state: ClusterState) -> frozenset:
    """The edges of an earlier incarnation of one of their ends."""
    latest = {r: v.incarnation for r, v in state.versions}
    return frozenset(e for e in state.edges if _retired(e, latest))


def undoing_vetoes(state: ClusterState) -> tuple:
    """The vetoes that undo an edge of the state (one per undone edge: its earliest by stamp,
    then veto id), ordered by edge id."""
    by_id = {e.edge_id: e for e in state.edges}
    first: dict[str, EdgeVeto] = {}
    for v in sorted(state.vetoes, key=lambda v: (v.stamp, v.veto_id)):
        if v.edge_id in by_id and v.undoes(by_id[v.edge_id]):
            first.setdefault(v.edge_id, v)
    return tuple(first[k] for k in sorted(first))


def _adjacency(state: ClusterState) -> dict[str, tuple[tuple[str, MergeEdge], ...]]:
    """The used edges' adjacency (vetoed edges left out). Read-only: it is shared by every
    state with the same edges."""
    return _selection_of(live_edges(state)).used


def _adjacency_of(edges: frozenset) -> dict[str, tuple[tuple[str, MergeEdge], ...]]:
    return _selection_of(edges).used


def vetoed_edges(state: ClusterState) -> tuple:
    """A CycleError for every edge the views leave out (its cycle does not close within the
    bound; every other edge of that cycle has stronger evidence), ordered by edge_id."""
    return _selection_of(live_edges(state)).vetoed


@dataclass(frozen=True)
class _Tree:
    members: tuple  # robot order
    parent: dict  # member -> (parent, tree edge); the root is absent
    order: tuple  # BFS order from the root
    edges: tuple  # all component edges, by edge_id


def _component(adjacency, robot: str) -> set[str]:
    seen, queue = {robot}, deque([robot])
    while queue:
        for neighbour, _ in adjacency.get(queue.popleft(), ()):
            if neighbour not in seen:
                seen.add(neighbour)
                queue.append(neighbour)
    return seen


def _spanning_tree(tree_adjacency, used_adjacency, robot: str) -> _Tree:
    members = tuple(sorted(_component(tree_adjacency, robot), key=robot_order_key))
    root = members[0]
    parent, order, queue = {}, [root], deque([root])
    visited = {root}
    while queue:
        node = queue.popleft()
        for neighbour, e in tree_adjacency.get(node, ()):
            if neighbour not in visited:
                visited.add(neighbour)
                parent[neighbour] = (node, e)
                order.append(neighbour)
                queue.append(neighbour)
    edges = {e.edge_id: e for m in members for _, e in used_adjacency.get(m, ())}
    return _Tree(members, parent, tuple(order), tuple(edges[k] for k in sorted(edges)))


def _tree_of(edges: frozenset, robot: str) -> _Tree:
    selection = _selection_of(edges)
    return _spanning_tree(selection.tree, selection.used, robot)


def _tree_transforms(tree: _Tree, corrections: Mapping | None = None) -> dict[str, tuple]:
    """T_frame_member along the tree; with ``corrections`` {(edge id, end): D}, each tree edge
    carried by its ends' (``anchored_transforms_from``)."""
    identity = (0.0, 0.0, 0.0)
    T_frame = {tree.order[0]: identity}
    for node in tree.order[1:]:
        up, e = tree.parent[node]
        T_up_node = e.T_from(up)
        D_up, D_node = (
            (None, None) if not corrections else (corrections.get((e.edge_id, r)) for r in (up, node))
        )
        if D_up is not None or D_node is not None:
            T_up_node = carried(T_up_node, D_up or identity, D_node or identity)
        T_frame[node] = tuple(float(v) for v in compose(T_frame[up], T_up_node))
    return T_frame


def _seen_from(T_frame: dict, robot: str) -> tuple[tuple[str, tuple], ...]:
    """T_robot_member from T_frame_member."""
    T_robot_frame = inverse(T_frame[robot])
    return tuple((m, tuple(float(v) for v in compose(T_robot_frame, T))) for m, T in T_frame.items())


def _cluster(adjacency, robot: str) -> Cluster:
    members = tuple(sorted(_component(adjacency, robot), key=robot_order_key))
    ids = {e.edge_id for m in members for _, e in adjacency.get(m, ())}
    return Cluster(members, tuple(sorted(ids)))


def cluster_of(state: ClusterState, robot: str) -> Cluster:
    """The cluster containing ``robot`` (a robot without edges is a cluster of one)."""
    return _cluster_of(live_edges(state), robot_id(robot, "cluster_of"))


@functools.lru_cache(maxsize=64)
def _cluster_of(edges: frozenset, robot: str) -> Cluster:
    return _cluster(_adjacency_of(edges), robot)


def clusters(state: ClusterState) -> tuple:
    """Every cluster that has at least one edge, ordered by frame robot."""
    adjacency, found, done = _adjacency(state), [], set()
    for robot in sorted(adjacency, key=robot_order_key):
        if robot not in done:
            c = _cluster(adjacency, robot)
            done.update(c.members)
            found.append(c)
    return tuple(found)


def transforms(state: ClusterState, robot: str) -> dict[str, tuple]:
    """T_frame_member (x, y m, theta rad) for each member of ``robot``'s cluster, where frame is
    the cluster frame, composed along the deterministic spanning tree."""
    return dict(_transforms_of(live_edges(state), robot_id(robot, "transforms")))


@functools.lru_cache(maxsize=64)
def _transforms_of(edges: frozenset, robot: str) -> tuple[tuple[str, tuple], ...]:
    return tuple(_tree_transforms(_tree_of(edges, robot)).items())


def transforms_from(state: ClusterState, robot: str) -> dict[str, tuple]:
    """T_robot_member (x, y m, theta rad) for each member of ``robot``'s cluster: the members'
    map frames in ``robot``'s own (``transforms`` composed with T_frame_robot^-1)."""
    return dict(_transforms_from(live_edges(state), robot_id(robot, "transforms_from")))


@functools.lru_cache(maxsize=64)
def _transforms_from(edges: frozenset, robot: str) -> tuple[tuple[str, tuple], ...]:
    return _seen_from(dict(_transforms_of(edges, robot)), robot)


def anchored_transforms_from(state: ClusterState, robot: str, corrections: Mapping) -> dict[str, tuple]:
    """``transforms_from`` along the same spanning tree, each tree edge carried to where its
    maps are now: T_a_b(now) = D_a T_a_b D_b^-1, with ``corrections`` {(edge id, end): D} the
    ends' anchor corrections T_now_then (``agent.core.meeting.anchors``; a missing one is the
    identity). Only a robot's own view of its members' maps: the edges, their membership,
    vetoes and cycles stay on the committed transforms, so every replica derives the same
    clusters."""
    robot = robot_id(robot, "anchored_transforms_from")
    key = tuple(sorted((k, tuple(float(v) for v in D)) for k, D in corrections.items()))
    return dict(_anchored_transforms_from(live_edges(state), robot, key))


@functools.lru_cache(maxsize=64)
def _anchored_transforms_from(edges: frozenset, robot: str, corrections: tuple) -> tuple:
    return _seen_from(_tree_transforms(_tree_of(edges, robot), dict(corrections)), robot)


def _residual(T_frame_a, T_a_b, T_frame_b) -> tuple[float, float]:
    R = compose(inverse(T_frame_b), compose(T_frame_a, T_a_b))
    return float(math.hypot(R[0], R[1])), float(abs(R[2]))


def _tree_path(tree: _Tree, a: str, b: str) -> list[str]:
    """Edge ids of the tree path between a and b."""

    def up_chain(node):
        chain = [node]
        while node in tree.parent:
            node = tree.parent[node][0]
            chain.append(node)
        return chain

    chain_a, chain_b = up_chain(a), up_chain(b)
    common = set(chain_a) & set(chain_b)
    path = [tree.parent[n][1].edge_id for n in chain_a if n not in common]
    path += [tree.parent[n][1].edge_id for n in reversed(chain_b) if n not in common]
    return path


def cycle_errors(state: ClusterState) -> tuple:
    """A CycleError for every edge outside its cluster's spanning tree, ordered by edge_id."""
    adjacency, found, done = _adjacency(state), [], set()
    for robot in sorted(adjacency, key=robot_order_key):
        if robot in done:
            continue
        tree = _tree_of(live_edges(state), robot)
        done.update(tree.members)
        T_frame = _tree_transforms(tree)
        tree_ids = {e.edge_id for _, e in tree.parent.values()}
        for e in tree.edges:
            if e.edge_id not in tree_ids:
                t, r = _residual(T_frame[e.a], e.T_a_b, T_frame[e.b])
                found.append(CycleError(e.edge_id, tuple(_tree_path(tree, e.a, e.b)) + (e.edge_id,), t, r))
    return tuple(sorted(found, key=lambda ce: ce.edge_id))


def closure_error(state: ClusterState, edge: MergeEdge) -> CycleError | None:
    """The cycle residual ``edge`` would close if committed, or None when its ends are in
    different clusters (the edge joins them and closes no cycle). Check before committing."""
    adjacency = _adjacency(state)
    if edge.b not in _component(adjacency, edge.a):
        return None
    tree = _tree_of(live_edges(state), edge.a)
    T_frame = _tree_transforms(tree)
    t, r = _residual(T_frame[edge.a], edge.T_a_b, T_frame[edge.b])
    return CycleError(edge.edge_id, tuple(_tree_path(tree, edge.a, edge.b)) + (edge.edge_id,), t, r)


def digest(state: ClusterState, cluster: Cluster) -> str:
    """A short stable hash of a cluster's view: its members, frame, the ids of the edges it
    uses (which fix its transforms exactly, with no float rounding) and of the edges between
    its members that it vetoes. Robots that hold the same digest agree on the cluster; the
    members' map versions, which move at every map share, are not part of the agreement."""
    members = set(cluster.members)
    vetoed = [
        ce.edge_id for ce, e in _vetoed_with_edges(live_edges(state)) if e.a in members and e.b in members
    ]
    by_id = {e.edge_id: e for e in state.edges}
    vetoed = sorted(
        vetoed
        + [v.edge_id for v in undoing_vetoes(state) if {by_id[v.edge_id].a, by_id[v.edge_id].b} <= members]
    )
    return _hash_hex(["cluster-v3", list(cluster.members), cluster.frame, list(cluster.edge_ids), vetoed])


def _vetoed_with_edges(edges: frozenset):
    by_id = {e.edge_id: e for e in edges}
    return [(ce, by_id[ce.edge_id]) for ce in _selection_of(edges).vetoed]
