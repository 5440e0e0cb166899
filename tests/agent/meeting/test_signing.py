"""Signed merges (``agent.core.meeting.signing``): an edge verifies only with both ends'
signatures of exactly its content, a veto only with its maker's when it undoes an edge it
knows, and a join takes the good ones of a state edge by edge."""

from dataclasses import replace

import pytest
from hypothesis import given

from agent.core.meeting.cluster import ClusterState, MapVersion, MergeEvidence, add_edge, merge_states
from agent.core.meeting.signing import (
    FleetKeys,
    edge_content,
    edge_fault,
    end_signature,
    sign,
    signed_part,
    signed_veto,
    unsigned_edges,
    veto_content,
    veto_fault,
    with_signature,
)
from agent.core.meeting.wire import state_from_wire, state_to_wire
from protocol import codec
from protocol.peer import SIGNATURE_BYTES, ClusterSync
from protocol.schema import ProtocolError
from tests.harness.cluster_states import edge, edges_st, veto
from tests.harness.signing_keys import fleet_keys, private_key

KEYS = fleet_keys()


def signed(e, by=("r1", "r2")):
    """``e`` with the signatures of ``by`` (its ends, by default)."""
    for robot in by:
        e = with_signature(e, robot, end_signature(KEYS[robot], e))
    return e


def crossed(state: ClusterState) -> ClusterState:
    """``state`` after a ClusterSync's round trip through the wire format."""
    sync = codec.decode(codec.encode(ClusterSync("r3", "r1", 9.0, *state_to_wire(state))), ClusterSync)
    back, error = state_from_wire(sync.edges, sync.versions, sync.vetoes)
    assert error is None
    return back


R1_R2 = replace(edge("r1", "r2", (3.0, -1.5, 0.25), stamp=12.5), incarnations=(7, 9))


def test_both_ends_signatures_verify_after_the_wire():
    e = signed(R1_R2)
    assert all(len(s) == SIGNATURE_BYTES for s in e.signatures)
    assert edge_fault(e, KEYS["r3"]) is None  # any robot of the fleet verifies
    (back,) = crossed(ClusterState({e})).edges
    assert back.signatures == e.signatures and edge_fault(back, KEYS["r1"]) is None
    assert end_signature(KEYS["r1"], e) == e.signatures[0]  # deterministic: one signature per edge


def test_the_audit_of_a_state_counts_every_edge_not_signed_by_both_ends():
    """What an agent's status reports (``AgentStatus.unsigned_edges``): 0 in a fleet's state."""
    other = edge("r1", "r3", (1.0, 0.0, 0.0))
    edges = {signed(R1_R2), other, signed(edge("r2", "r3", (2.0, 0.0, 0.0)), by=("r2",))}
    assert unsigned_edges(edges, KEYS["r1"]) == 2
    assert unsigned_edges({signed(R1_R2), signed(other, by=("r1", "r3"))}, KEYS["r2"]) == 0


@given(edges_st(extra_verifiers=False))
def test_signatures_swap_with_the_ends(e):
    keys = fleet_keys(sorted({e.a, e.b}))
    e = with_signature(e, e.a, end_signature(keys[e.a], e))
    e = with_signature(e, e.b, end_signature(keys[e.b], e))
    stated_backwards = replace(
        e, a=e.b, b=e.a, T_a_b=e.T_from(e.b), incarnations=e.incarnations[::-1], signatures=e.signatures[::-1]
    )
    assert stated_backwards.edge_id == e.edge_id and stated_backwards.signatures == e.signatures
    assert edge_fault(stated_backwards, keys[e.a]) is None


@pytest.mark.parametrize(
    "tamper",
    [
        lambda e: replace(e, T_a_b=(3.0, -1.5 + 1e-6, 0.25)),
        lambda e: replace(e, incarnations=(7, 10)),
        lambda e: replace(e, incarnations=(9, 7)),
        lambda e: replace(e, stamp=12.6),
        lambda e: replace(e, evidence=MergeEvidence(0.999, 42.5, 900, "clustered")),
    ],
    ids=["T", "b_incarnation", "incarnations_swapped", "stamp", "evidence"],
)
def test_a_tampered_edge_fails(tamper):
    forged = tamper(signed(R1_R2))
    assert forged.edge_id != R1_R2.edge_id
    assert "bad signature of r1" in edge_fault(forged, KEYS["r2"])


def test_an_edge_unsigned_half_signed_or_signed_by_a_third_robot_is_refused():
    assert "unsigned by r1" in edge_fault(R1_R2, KEYS["r3"])
    assert "unsigned by r2" in edge_fault(signed(R1_R2, by=("r1",)), KEYS["r3"])
    by_r3 = replace(R1_R2, signatures=(sign(KEYS["r3"], edge_content(R1_R2)),) * 2)
    assert "bad signature of r1" in edge_fault(by_r3, KEYS["r1"])
    stranger = signed(edge("r1", "r9", (1.0, 0.0, 0.0)), by=("r1",))
    assert "r9 has no key in the fleet" in edge_fault(stranger, KEYS["r1"])
    with pytest.raises(ValueError, match="not an end"):
        end_signature(KEYS["r3"], R1_R2)


def test_a_veto_counts_only_signed_by_an_end_in_the_incarnation_the_edge_joins():
    e = signed(R1_R2)
    by_r2 = signed_veto(KEYS["r2"], veto(e.edge_id, "r2", incarnation=9))
    assert veto_fault(by_r2, e, KEYS["r1"]) is None
    assert "bad signature" in veto_fault(replace(by_r2, stamp=6.0), e, KEYS["r1"])
    assert "unsigned" in veto_fault(veto(e.edge_id, "r2", incarnation=9), e, KEYS["r1"])
    claims_r2 = replace(
        veto(e.edge_id, "r2", 9), signature=sign(KEYS["r3"], veto_content(veto(e.edge_id, "r2", 9)))
    )
    assert "bad signature" in veto_fault(claims_r2, e, KEYS["r1"])
    by_r3 = signed_veto(KEYS["r3"], veto(e.edge_id, "r3"))
    assert "not an end" in veto_fault(by_r3, e, KEYS["r1"])
    earlier_r2 = signed_veto(KEYS["r2"], veto(e.edge_id, "r2", incarnation=8))
    assert "not an end" in veto_fault(earlier_r2, e, KEYS["r1"])
    assert "not known" in veto_fault(by_r2, None, KEYS["r1"])
    with pytest.raises(ValueError, match="cannot sign"):
        signed_veto(KEYS["r3"], veto(e.edge_id, "r2", incarnation=9))


def test_a_sync_with_one_forged_edge_joins_the_good_ones_and_names_the_forged():
    good = [
        signed(edge("r1", "r2", (1.0, 0.0, 0.0))),
        signed(edge("r2", "r3", (0.0, 2.0, 0.1)), by=("r2", "r3")),
    ]
    forged = replace(R1_R2, signatures=(sign(KEYS["r3"], edge_content(R1_R2)),) * 2)
    undo = signed_veto(KEYS["r2"], veto(good[0].edge_id, "r2"))
    undo_of_forged = signed_veto(KEYS["r2"], veto(forged.edge_id, "r2", incarnation=9))
    received = crossed(ClusterState({*good, forged}, {}, {undo, undo_of_forged}))
    mine = ClusterState({good[1]})
    part, faults = signed_part(received, mine, KEYS["r1"], "r3")
    assert part.edges == frozenset(good) and part.vetoes == {undo}
    assert len(faults) == 2 and all(forged.edge_id in f for f in faults)
    assert merge_states(mine, part).edges == frozenset(good)


def test_a_later_incarnation_joins_first_hand_or_as_far_as_a_signed_edge_attests_it():
    """bench hostile's finding: a member's ClusterSync naming a later incarnation of r2 (a
    version entry carries no signature) retired every edge of r2 in every replica it
    reached, and the fleet of three ended in three clusters of one."""
    merged = signed(R1_R2)  # joins r2's incarnation 9
    mine = merge_states(ClusterState({merged}), ClusterState(versions={"r2": MapVersion(3, "aa", 9)}))
    later = ClusterState(versions={"r2": MapVersion(4, "bb", 2**62), "r3": MapVersion(1, "cc", 5)})
    part, faults = signed_part(later, mine, KEYS["r1"], "r3")
    assert dict(part.versions) == {"r3": MapVersion(1, "cc", 5)}  # the sender's own: first-hand
    assert len(faults) == 1 and "map version of r2: incarnation 4000000000000000 from r3" in faults[0]
    assert signed_part(later, mine, KEYS["r1"], "r2")[0].version_of("r2").incarnation == 2**62  # r2's word
    same = ClusterState(versions={"r2": MapVersion(7, "dd", 9)})  # a newer map of the same start
    assert signed_part(same, mine, KEYS["r1"], "r3")[1] == ()
    r2_r3 = signed(replace(edge("r2", "r3", (0.0, 2.0, 0.1)), incarnations=(12, 5)), by=("r2", "r3"))
    attested = ClusterState({r2_r3}, {"r2": MapVersion(1, "ee", 12)})
    part, faults = signed_part(attested, mine, KEYS["r1"], "r3")
    assert faults == () and part.version_of("r2") == MapVersion(1, "ee", 12)


def test_fleet_keys_check_their_own_key():
    r1 = KEYS["r1"]
    with pytest.raises(ValueError, match="that of its private key"):
        FleetKeys("r1", private_key("r2"), r1.public_keys)
    with pytest.raises(ValueError, match="32 raw bytes"):
        FleetKeys("r1", r1.private_key, {"r1": b"short"})
    assert "private_key" not in repr(r1) and r1.key_of("r9") is None


def test_a_signature_is_no_part_of_an_edge_s_identity():
    state = add_edge(ClusterState(), R1_R2)
    assert signed(R1_R2) in state.edges and signed(R1_R2).edge_id == R1_R2.edge_id
    with pytest.raises(ValueError, match="signatures"):
        replace(R1_R2, signatures=(b"x" * 63, b""))
    with pytest.raises(ProtocolError, match="a_signature"):
        replace(state_to_wire(ClusterState({R1_R2}))[0][0], a_signature=b"x" * 10)
