"""The one wire mapping of the cluster state (agent.core.meeting.wire): a state crosses a real
ClusterSync unchanged, edges arrive in canonical form only, an edge changed on the way is
another edge, and every bad field is named."""

from __future__ import annotations

import msgpack
import numpy as np
import pytest
from hypothesis import given

from agent.core.meeting.cluster import ClusterState, MapVersion
from agent.core.meeting.wire import (
    edge_from_wire,
    edge_to_wire,
    proposed_edge,
    state_from_wire,
    state_to_wire,
)
from protocol import codec
from protocol.messages import MAX_ROBOTS, RadioFrame
from protocol.peer import (
    MAX_SYNC_ITEMS,
    MAX_WIRE_EDGES,
    ClusterSync,
    Edge,
    Evidence,
    MapVersionEntry,
    MergePropose,
    Veto,
)
from protocol.schema import ProtocolError
from protocol.se2 import inverse
from tests.harness.cluster_states import edge, states_st


def sent(state: ClusterState) -> bytes:
    edges, versions, vetoes = state_to_wire(state)
    return codec.encode(ClusterSync("r1", "r2", 3.0, edges, versions, vetoes))


def received(payload: bytes) -> ClusterState:
    """The state a ClusterSync carries; its first bad edge raised."""
    sync = codec.decode(payload, expect=ClusterSync)
    state, error = state_from_wire(sync.edges, sync.versions, sync.vetoes)
    if error is not None:
        raise error
    return state


@given(states_st(extra_verifiers=False))
def test_a_state_crosses_the_wire_unchanged(state):
    back = received(sent(state))
    assert back == state
    assert {e.edge_id for e in back.edges} == {e.edge_id for e in state.edges}
    edges, _, _ = state_to_wire(state)
    assert [edge_from_wire(e).edge_id for e in edges] == sorted(e.edge_id for e in state.edges)  # by id


def sample_state() -> ClusterState:
    return ClusterState(
        [edge("r1", "r2", (1.0, 2.0, 0.3)), edge("r10", "r2", (-0.5, 4.0, -1.2), stamp=4.5)],
        {"r1": MapVersion(3, "abc"), "r10": MapVersion(0, "")},
    )


def tampered(change) -> bytes:
    """``sample_state`` sent, its message table changed by ``change`` on the way."""
    envelope = msgpack.unpackb(sent(sample_state()), raw=False)
    change(envelope["d"])
    return msgpack.packb(envelope, use_bin_type=True)


def setting(path, value):
    def change(table):
        for key in path[:-1]:
            table = table[key]
        table[path[-1]] = value

    return change


def deleting(path):
    def change(table):
        for key in path[:-1]:
            table = table[key]
        del table[path[-1]]

    return change


@pytest.mark.parametrize(
    "change, field",
    [
        (deleting(["edges"]), "edges"),
        (setting(["extra"], 1), "extra"),
        (setting(["edges"], {}), "edges"),
        (setting(["edges"], [{}] * (MAX_WIRE_EDGES + 1)), "edges"),
        (setting(["edges", 0, "a"], 7), "edges[0].a"),
        (setting(["edges", 0, "b"], "r/2"), "edges[0].b"),
        (setting(["edges", 0, "T_a_b"], [1.0, 2.0]), "edges[0].T_a_b"),
        (setting(["edges", 1, "T_a_b", 2], float("inf")), "edges[1].T_a_b[2]"),
        (setting(["edges", 0, "T_a_b", 0], "1.0"), "edges[0].T_a_b[0]"),
        (setting(["edges", 0, "T_a_b", 0], 5e6), "edges[0]"),  # beyond the cluster's range
        (setting(["edges", 0, "stamp"], -2.0), "edges[0].stamp"),
        (setting(["edges", 0, "evidence", "omega"], 1.2), "edges[0].evidence.omega"),
        (setting(["edges", 0, "evidence", "overlap_cells"], 2.5), "edges[0].evidence.overlap_cells"),
        (setting(["edges", 0, "evidence", "bogus"], 1), "edges[0].evidence.bogus"),
        (setting(["edges", 0, "evidence", "strategy"], "no spaces"), "edges[0].evidence.strategy"),
        (setting(["edges", 0, "verified_by"], ["r1"]), "verified_by"),
        (setting(["edges", 0, "verified_by"], ["r1", "r2", "r2"]), "edges[0].verified_by"),
        (setting(["versions"], {"r1": [3, "abc"]}), "versions"),
        (setting(["versions", 0, "version"], -1), "versions[0].version"),
        (setting(["versions", 0, "digest"], "x" * 65), "versions[0].digest"),
        (setting(["versions", 0, "robot"], "bad id"), "versions[0].robot"),
        (setting(["versions", 1, "robot"], "r1"), "versions"),  # listed twice
    ],
)
def test_every_bad_field_is_named(change, field):
    with pytest.raises(ProtocolError) as err:
        received(tampered(change))
    assert err.value.field == field


def test_one_bad_edge_leaves_the_others():
    table = msgpack.unpackb(tampered(setting(["edges", 0, "T_a_b", 0], 5e6)), raw=False)
    raw = codec.decode(msgpack.packb(table, use_bin_type=True), expect=ClusterSync)
    state, error = state_from_wire(raw.edges, raw.versions)
    assert error.field == "edges[0]" and len(state.edges) == 1 and state.versions == sample_state().versions
    assert state.edges <= sample_state().edges


def test_only_the_canonical_statement_of_an_edge_is_accepted():
    def restated(table):  # r2 before r1, the transform inverted: the same merge, not canonical
        wire_edge = table["edges"][0]
        wire_edge["a"], wire_edge["b"] = wire_edge["b"], wire_edge["a"]
        wire_edge["T_a_b"] = [float(v) for v in inverse(np.array(wire_edge["T_a_b"]))]

    with pytest.raises(ProtocolError, match="canonical") as err:
        received(tampered(restated))
    assert err.value.field == "edges[0].a"


def test_an_edge_changed_on_the_way_is_another_edge():
    """No id travels: the receiver names an edge by its content, so a changed transform or
    stamp cannot pass for the edge that was sent."""
    original = sample_state()
    for change in (setting(["edges", 0, "T_a_b", 0], 1.0000011), setting(["edges", 0, "stamp"], 1.5)):
        back = received(tampered(change))
        assert back != original and len(back.edges) == 2
        assert len({e.edge_id for e in back.edges} - {e.edge_id for e in original.edges}) == 1


def test_a_proposal_commits_the_edge_it_carries():
    e = edge("r1", "r2", (1.0, 2.0, 0.3), stamp=7.0)
    propose = MergePropose(
        sender="r2",
        addressee="r1",
        proposal_id=4,
        a="r2",
        b="r1",
        T_a_b=e.T_from("r2"),
        evidence=Evidence(0.99, 42.5, 900, "clustered"),
        stamp=6.0,
        ttl_s=20.0,
    )
    assert proposed_edge(propose, 7.0).edge_id == e.edge_id
    assert edge_from_wire(edge_to_wire(e)) is edge_from_wire(edge_to_wire(e))  # cached
    with pytest.raises(ValueError, match="MergeEdge.T_a_b"):
        proposed_edge(MergePropose(**{**vars(propose), "T_a_b": (5e6, 0.0, 0.0)}), 7.0)


def test_the_largest_signed_sync_fits_one_radio_frame():
    """MAX_SYNC_ITEMS edges and as many vetoes, signed and at their largest, with MAX_ROBOTS
    map versions: one ClusterSync still goes in one RadioFrame."""
    a, b = "a" * 32, "b" * 32
    evidence = Evidence(0.123456789, 12345.6789, 2**62, "s" * 32)
    edge = Edge(a, b, (1.1e5, -1.2e5, 3.01), evidence, 1e9 + 0.1, (a, b), 2**62, 2**62, b"x" * 64, b"y" * 64)
    veto = Veto("0123456789abcdef", a, 2**62, evidence, 1e9 + 0.1, b"z" * 64)
    versions = tuple(MapVersionEntry(f"{i:032d}", 2**62, "f" * 64, 2**62) for i in range(MAX_ROBOTS))
    sync = ClusterSync(a, b, 1e9, (edge,) * MAX_SYNC_ITEMS, versions, (veto,) * MAX_SYNC_ITEMS)
    frame = codec.decode(codec.encode(RadioFrame(a, 2**62, 10**6, codec.encode(sync), 2**62)), RadioFrame)
    assert codec.decode(frame.payload, ClusterSync).edges[-1] == edge
