"""Cluster state <-> its wire form (``protocol.peer``: the edges and map versions that
``ClusterSync`` and ``ExchangeBundle`` carry)."""

from __future__ import annotations

from agent.core.meeting.cluster import ClusterState, MapVersion
from agent.core.meeting.negotiation import edge_from_wire, edge_to_wire
from protocol.peer import MapVersionEntry
from protocol.schema import ProtocolError


def state_to_wire(cluster: ClusterState) -> tuple[tuple, tuple]:
    """(edges by edge id, map versions) of ``cluster`` as message fields."""
    edges = tuple(edge_to_wire(e) for e in sorted(cluster.edges, key=lambda e: e.edge_id))
    versions = tuple(MapVersionEntry(r, v.version, v.digest) for r, v in cluster.versions)
    return edges, versions


def state_from_wire(edges, versions) -> ClusterState:
    """The cluster state of a message's ``edges`` and ``versions``; ProtocolError if the
    cluster rules reject them."""
    try:
        return ClusterState(
            frozenset(edge_from_wire(e) for e in edges),
            {v.robot: MapVersion(v.version, v.digest) for v in versions},
        )
    except ProtocolError:
        raise
    except ValueError as err:
        raise ProtocolError("versions", str(err)) from None
