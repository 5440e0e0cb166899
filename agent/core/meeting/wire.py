"""The one mapping between the cluster state (``cluster``: MergeEdge, MergeEvidence,
MapVersion, ClusterState) and its wire form (``protocol.peer``: Edge, Evidence,
MapVersionEntry, as ``ClusterSync``, ``ExchangeBundle``, ``MergePropose`` and ``MergeCommit``
carry them).

The codec has checked every field of a received message against its spec; what comes in
here must also pass the cluster's rules (``MergeEdge``: ends, transform range, evidence) and
be in canonical form (``a`` before ``b`` in robot order, as ``edge_to_wire`` always sends
it). A violation is a ``ProtocolError`` naming the field. An edge carries no id on the wire:
the receiver derives it from the content, so an edge changed on the way is another edge.
"""

from __future__ import annotations

import functools

from agent.core.meeting.cluster import (
    ClusterState,
    EdgeVeto,
    MapVersion,
    MergeEdge,
    MergeEvidence,
    robot_order_key,
)
from protocol.peer import Edge, Evidence, MapVersionEntry, MergePropose, Veto
from protocol.schema import ProtocolError


def evidence_to_wire(evidence: MergeEvidence) -> Evidence:
    return Evidence(evidence.omega, evidence.picture_distance, evidence.overlap_cells, evidence.strategy)


def evidence_from_wire(evidence: Evidence) -> MergeEvidence:
    return MergeEvidence(evidence.omega, evidence.picture_distance, evidence.overlap_cells, evidence.strategy)


def edge_to_wire(edge: MergeEdge) -> Edge:
    return Edge(
        a=edge.a,
        b=edge.b,
        T_a_b=edge.T_a_b,
        evidence=evidence_to_wire(edge.evidence),
        stamp=edge.stamp,
        verified_by=tuple(sorted(edge.verified_by, key=robot_order_key)),
        a_incarnation=edge.incarnations[0],
        b_incarnation=edge.incarnations[1],
        a_signature=edge.signatures[0],
        b_signature=edge.signatures[1],
    )


def edge_from_wire(edge: Edge, path: str = "edge") -> MergeEdge:
    """The cluster edge of a wire ``edge`` found at ``path`` in its message; ProtocolError
    naming the field if the cluster's rules reject it or it is not in canonical form."""
    try:
        merge_edge = _edge_from_wire(edge)
    except ValueError as err:
        raise ProtocolError(path, str(err)) from None
    if merge_edge.a != edge.a:
        raise ProtocolError(f"{path}.a", f"{edge.a!r} must sort before b {edge.b!r} (canonical form)")
    return merge_edge


@functools.lru_cache(maxsize=1024)
def _edge_from_wire(edge: Edge) -> MergeEdge:
    # Cached: cluster syncs repeat the same edges, and building one (canonical form, id hash)
    # is not free.
    return MergeEdge(
        a=edge.a,
        b=edge.b,
        T_a_b=edge.T_a_b,
        evidence=evidence_from_wire(edge.evidence),
        stamp=edge.stamp,
        verified_by=edge.verified_by,
        incarnations=(edge.a_incarnation, edge.b_incarnation),
        signatures=(edge.a_signature, edge.b_signature),
    )


def proposed_edge(propose: MergePropose, stamp: float) -> MergeEdge:
    """The edge ``propose`` would commit at sim time ``stamp`` (s), verified by its two ends
    (unsigned); ValueError if the cluster's rules reject it."""
    return MergeEdge(
        a=propose.a,
        b=propose.b,
        T_a_b=propose.T_a_b,
        evidence=evidence_from_wire(propose.evidence),
        stamp=stamp,
        verified_by={propose.a, propose.b},
        incarnations=(propose.a_incarnation, propose.b_incarnation),
    )


def veto_to_wire(veto: EdgeVeto) -> Veto:
    return Veto(
        veto.edge_id, veto.by, veto.incarnation, evidence_to_wire(veto.evidence), veto.stamp, veto.signature
    )


def veto_from_wire(veto: Veto) -> EdgeVeto:
    return EdgeVeto(
        veto.edge_id, veto.by, veto.incarnation, evidence_from_wire(veto.evidence), veto.stamp, veto.signature
    )


def state_to_wire(cluster: ClusterState) -> tuple[tuple, tuple, tuple]:
    """(edges by edge id, map versions, vetoes by veto id) of ``cluster`` as message fields."""
    edges = tuple(edge_to_wire(edge) for edge in sorted(cluster.edges, key=lambda edge: edge.edge_id))
    versions = tuple(
        MapVersionEntry(robot, v.version, v.digest, v.incarnation) for robot, v in cluster.versions
    )
    vetoes = tuple(veto_to_wire(v) for v in sorted(cluster.vetoes, key=lambda v: v.veto_id))
    return edges, versions, vetoes


def state_from_wire(edges, versions, vetoes=()) -> tuple[ClusterState, ProtocolError | None]:
    """The cluster state of a message's valid ``edges`` and ``vetoes`` (one by one: a bad one
    leaves the others) and its ``versions``, and the first error if any (ProtocolError naming
    the field). Bad versions are a ProtocolError: nothing of the message is taken."""
    try:
        state = ClusterState((), {v.robot: MapVersion(v.version, v.digest, v.incarnation) for v in versions})
    except ValueError as err:
        raise ProtocolError("versions", str(err)) from None
    good, first_error = [], None
    for i, edge in enumerate(edges):
        try:
            good.append(edge_from_wire(edge, f"edges[{i}]"))
        except ProtocolError as err:
            first_error = first_error or err
    good_vetoes = []
    for i, veto in enumerate(vetoes):
        try:
            good_vetoes.append(veto_from_wire(veto))
        except ValueError as err:
            first_error = first_error or ProtocolError(f"vetoes[{i}]", str(err))
    return ClusterState(frozenset(good), state.versions, frozenset(good_vetoes)), first_error
