"""Signed merges: a committed edge carries the Ed25519 signatures of both its ends, a veto
its maker's, so that any replica tells an edge its two ends agreed on from one that a third
party made up, however many hands it passed through (anti-entropy spreads edges second-hand,
and zenoh authenticates only the hop).

Pure: keys are bytes (``FleetKeys``, which the shell fills from the fleet's files), and
signing and verifying are functions of bytes; Ed25519 signatures are deterministic, so every
replica holds the same bytes. What is signed is ``edge_content`` / ``veto_content``: msgpack
of every canonical field in a fixed order behind a tag per kind, so that an edge's signature
never passes for a veto's.

Who signs: the verifier signs the edge it accepts in its verdict (the proposal's, stamped
with the verdict's stamp), the proposer signs the same edge at the commit; the end that
vetoes signs its veto. With keys (a fleet), ``signed_part`` keeps of a received state only
the edges both of whose ends signed them, the vetoes their maker signed that undo an edge
known (an end, in the incarnation the edge joins), and the map versions that raise no robot's
incarnation beyond what the robot said itself or signed in an edge; without keys (a plain
run) nothing is signed and nothing is checked.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, field, replace
from typing import Mapping

import msgpack

from agent.core.meeting.cluster import ClusterState, EdgeVeto, MergeEdge, robot_order_key
from protocol.params import require
from protocol.schema import robot_id

KEY_BYTES = 32  # an Ed25519 private or public key, raw
EDGE_TAG = "clusterslam-edge-v1"
VETO_TAG = "clusterslam-veto-v1"


# cryptography is imported where keys are used, not with this module: every agent imports
# it, and the library costs some 8 MB of memory per process that a plain run never needs


@functools.lru_cache(maxsize=64)
def _private(private_key: bytes):
    from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey

    return Ed25519PrivateKey.from_private_bytes(private_key)


@functools.lru_cache(maxsize=1024)
def _public(public_key: bytes):
    from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PublicKey

    return Ed25519PublicKey.from_public_bytes(public_key)


def public_key_of(private_key: bytes) -> bytes:
    """The raw public key of a raw Ed25519 private key."""
    from cryptography.hazmat.primitives import serialization

    return (
        _private(private_key)
        .public_key()
        .public_bytes(serialization.Encoding.Raw, serialization.PublicFormat.Raw)
    )


@dataclass(frozen=True)
class FleetKeys:
    """Robot ``me``'s signing key and every fleet robot's public key, raw bytes.

    ``public_keys`` (a mapping robot -> key, or pairs) normalizes to (robot, key) pairs in
    robot order; it must hold ``me``'s, the public half of ``private_key``."""

    me: str
    private_key: bytes = field(repr=False)
    public_keys: tuple = ()

    def __post_init__(self):
        robot_id(self.me, "FleetKeys.me")
        pairs = self.public_keys.items() if isinstance(self.public_keys, Mapping) else self.public_keys
        keys = {robot_id(r, "FleetKeys.public_keys"): bytes(k) for r, k in pairs}
        require(
            all(len(k) == KEY_BYTES for k in keys.values()) and len(bytes(self.private_key)) == KEY_BYTES,
            f"FleetKeys: Ed25519 keys are {KEY_BYTES} raw bytes",
        )
        require(
            keys.get(self.me) == public_key_of(bytes(self.private_key)),
            f"FleetKeys: the public keys must hold {self.me}'s, that of its private key",
        )
        object.__setattr__(self, "private_key", bytes(self.private_key))
        object.__setattr__(
            self, "public_keys", tuple(sorted(keys.items(), key=lambda rk: robot_order_key(rk[0])))
        )

    def key_of(self, robot: str) -> bytes | None:
        return dict(self.public_keys).get(robot)


def sign(keys: FleetKeys, content: bytes) -> bytes:
    """``keys.me``'s signature of ``content`` (64 bytes)."""
    return _private(keys.private_key).sign(content)


def signature_valid(public_key: bytes, content: bytes, signature: bytes) -> bool:
    from cryptography.exceptions import InvalidSignature

    try:
        _public(public_key).verify(signature, content)
    except InvalidSignature:
        return False
    return True


# ----------------------------------------------------------------------------- edges


def _evidence_fields(evidence) -> list:
    return [evidence.omega, evidence.picture_distance, evidence.overlap_cells, evidence.strategy]


def edge_content(edge: MergeEdge) -> bytes:
    """What the ends of ``edge`` sign: every canonical field and the edge id."""
    ends = [edge.a, edge.b, list(edge.incarnations), sorted(edge.verified_by, key=robot_order_key)]
    return msgpack.packb(
        [EDGE_TAG, *ends, list(edge.T_a_b), edge.stamp, *_evidence_fields(edge.evidence), edge.edge_id]
    )


def _end_index(edge: MergeEdge, robot: str) -> int:
    require(robot in (edge.a, edge.b), f"{robot!r} is not an end of edge {edge.a}-{edge.b}")
    return 0 if robot == edge.a else 1


def end_signature(keys: FleetKeys, edge: MergeEdge) -> bytes:
    """My signature of ``edge``, of which I am an end."""
    _end_index(edge, keys.me)
    return sign(keys, edge_content(edge))


def with_signature(edge: MergeEdge, robot: str, signature: bytes) -> MergeEdge:
    """``edge`` with end ``robot``'s ``signature``."""
    signatures = list(edge.signatures)
    signatures[_end_index(edge, robot)] = signature
    return replace(edge, signatures=tuple(signatures))


def _signature_fault(keys: FleetKeys, robot: str, content: bytes, signature: bytes) -> str | None:
    """Why ``signature`` is not ``robot``'s of ``content``, or None if it is."""
    public_key = keys.key_of(robot)
    if public_key is None:
        return f"{robot} has no key in the fleet"
    if not signature:
        return f"unsigned by {robot}"
    if not signature_valid(public_key, content, signature):
        return f"bad signature of {robot}"
    return None


def end_fault(edge: MergeEdge, robot: str, signature: bytes, keys: FleetKeys) -> str | None:
    """Why ``signature`` is not end ``robot``'s of ``edge``, or None if it is."""
    return _signature_fault(keys, robot, edge_content(edge), signature)


def edge_fault(edge: MergeEdge, keys: FleetKeys) -> str | None:
    """Why ``edge`` lacks a valid signature of each end, or None."""
    for robot, signature in zip((edge.a, edge.b), edge.signatures, strict=True):
        fault = end_fault(edge, robot, signature, keys)
        if fault is not None:
            return f"edge {edge.edge_id} {edge.a}-{edge.b}: {fault}"
    return None


def unsigned_edges(edges, keys: FleetKeys) -> int:
    """How many of ``edges`` lack a valid signature of each end (an audit of a state: a
    fleet's state never holds one)."""
    return sum(edge_fault(edge, keys) is not None for edge in edges)


# ----------------------------------------------------------------------------- vetoes


def veto_content(veto: EdgeVeto) -> bytes:
    """What the maker of ``veto`` signs: every field and the veto id."""
    fields = [veto.edge_id, veto.by, veto.incarnation, veto.stamp, *_evidence_fields(veto.evidence)]
    return msgpack.packb([VETO_TAG, *fields, veto.veto_id])


def signed_veto(keys: FleetKeys, veto: EdgeVeto) -> EdgeVeto:
    """My ``veto``, signed."""
    require(veto.by == keys.me, f"{keys.me} cannot sign a veto by {veto.by}")
    return replace(veto, signature=sign(keys, veto_content(veto)))


def veto_fault(veto: EdgeVeto, edge: MergeEdge | None, keys: FleetKeys) -> str | None:
    """Why ``veto`` of ``edge`` (None: an edge not known) is not to be joined, or None: it
    must undo the edge (come from an end, in the incarnation the edge joins) and carry its
    maker's valid signature."""
    where = f"veto {veto.veto_id} of edge {veto.edge_id} by {veto.by}"
    if edge is None:
        return f"{where}: the edge is not known"
    if not veto.undoes(edge):
        return f"{where}: not an end of it in the incarnation it joins"
    fault = _signature_fault(keys, veto.by, veto_content(veto), veto.signature)
    return None if fault is None else f"{where}: {fault}"


# ----------------------------------------------------------------------------- joins


def signed_part(
    incoming: ClusterState, mine: ClusterState, keys: FleetKeys, sender: str
) -> tuple[ClusterState, tuple]:
    """The part of a received state ``incoming`` (from ``sender``) that may join ``mine``: its
    edges with both ends' valid signatures, its vetoes that pass ``veto_fault`` (an edge or
    veto ``mine`` already holds is taken as held, since a join keeps my copy) and its map
    versions that pass ``version_fault``; and why each other one was dropped, in edge id,
    veto id and robot order."""
    faults, edges = [], set()
    for edge in sorted(incoming.edges, key=lambda e: e.edge_id):
        fault = None if edge in mine.edges else edge_fault(edge, keys)
        if fault is None:
            edges.add(edge)
        else:
            faults.append(fault)
    known = {e.edge_id: e for e in (*mine.edges, *edges)}
    vetoes = set()
    for veto in sorted(incoming.vetoes, key=lambda v: v.veto_id):
        fault = None if veto in mine.vetoes else veto_fault(veto, known.get(veto.edge_id), keys)
        if fault is None:
            vetoes.add(veto)
        else:
            faults.append(fault)
    signed_edges = (*mine.edges, *edges)
    versions = {}
    for robot, version in incoming.versions:
        fault = version_fault(robot, version, sender, mine, signed_edges)
        if fault is None:
            versions[robot] = version
        else:
            faults.append(fault)
    return ClusterState(frozenset(edges), versions, frozenset(vetoes)), tuple(faults)


def version_fault(robot: str, version, sender: str, mine: ClusterState, signed_edges) -> str | None:
    """Why ``robot``'s map ``version`` from ``sender`` may not join ``mine``, or None. A later
    incarnation of a robot retires every edge of its earlier ones, and a version entry carries
    no signature: a raise of ``robot``'s incarnation is taken first-hand (from ``robot``), or
    up to the highest incarnation of it that one of ``signed_edges`` (both ends signed them)
    joins; otherwise any member could retire every edge of any robot by naming a later start."""
    known = mine.incarnation_of(robot) or 0
    attested = max((e.incarnation_of(robot) for e in signed_edges if robot in (e.a, e.b)), default=0)
    if version.incarnation <= max(known, attested) or robot == sender:
        return None
    where = f"map version of {robot}: incarnation {version.incarnation:x} from {sender}"
    return f"{where}, not first-hand nor in an edge"
