"""Merge negotiation over a simulated lossy radio: both robots end with the same edge or
neither, and anti-entropy of the cluster state closes the one gap a cut can leave."""

import math
from dataclasses import replace

import numpy as np
import pytest

from agent.core.meeting.cluster import ClusterState, MergeEvidence, add_edge, merge_states
from agent.core.meeting.negotiation import (
    COMMITTED,
    EXPIRED,
    LAPSED,
    REJECTED,
    SUPERSEDED,
    CommitEdge,
    NegotiationParams,
    Negotiator,
    ProposalEnded,
    VerifyRequest,
    busy_with,
    negotiator_poll,
    negotiator_receive,
    negotiator_verdict,
    propose,
)
from agent.core.meeting.signing import edge_fault
from agent.core.meeting.wire import edge_to_wire, proposed_edge
from protocol.peer import Evidence, MergeCommit, MergePropose, MergeVerdict
from protocol.schema import ProtocolError
from tests.harness.lossy_radio import LossyRadio, ticks
from tests.harness.signing_keys import fleet_keys

NP = NegotiationParams()
DT = 0.05
T_12 = (2.0, -1.25, 0.4)
EV_1 = MergeEvidence(0.991, 0.35, 5000, "clustered")
EV_2 = MergeEvidence(0.987, 0.41, 4900, "clustered")


class Fleet:
    """Two robots' shells on a ``LossyRadio`` (loss ``loss``, a tick plus up to ``max_delay``
    s of delay): negotiators, cluster states, a verification that takes ``verify_delay`` s
    and answers ``accept``; with ``keys`` (robot -> FleetKeys), signed merges."""

    def __init__(
        self,
        loss=0.0,
        seed=0,
        *,
        max_delay=0.2,
        accept=True,
        verify_delay=0.3,
        params=NP,
        keys=None,
    ):
        self.keys = keys or {}
        self.radio = LossyRadio(("r1", "r2"), seed, loss=loss, jitter=ticks(max_delay, DT))
        self.neg = {"r1": Negotiator("r1", 10), "r2": Negotiator("r2", 50)}
        self.state = {"r1": ClusterState(), "r2": ClusterState()}
        self.accept, self.verify_delay, self.params = accept, verify_delay, params
        self.pending = []  # (due, robot, propose)
        self.actions = {"r1": [], "r2": []}
        self.tick, self.t = 0, 0.0
        self.cut_trigger = None  # (message type, s): cut both ways for that long from its first send

    def cut_from_first(self, cls, duration=math.inf):
        """Cut the link both ways for ``duration`` s from the moment the first message of type
        ``cls`` is sent (that message is lost too)."""
        self.cut_trigger = (cls, duration)

    def handle(self, robot, out, actions):
        if self.cut_trigger is not None and any(isinstance(m, self.cut_trigger[0]) for m in out):
            duration = self.cut_trigger[1]
            self.radio.cut(start=self.tick, end=self.tick + ticks(duration, DT))
            self.cut_trigger = None
        self.radio.send(robot, out, self.tick)
        for a in actions:
            self.actions[robot].append(a)
            if isinstance(a, VerifyRequest):
                self.pending.append((self.t + self.verify_delay, robot, a.propose))
            elif isinstance(a, CommitEdge):
                self.state[robot] = add_edge(self.state[robot], a.edge)

    def propose(self, a, b, T=T_12):
        me = a
        ev = EV_1 if me == "r1" else EV_2
        self.neg[me], pid, out = propose(self.neg[me], a, b, T, ev, self.t, self.params)
        self.handle(me, out, ())
        return pid

    def run(self, until):
        while self.t <= until:
            for r in self.neg:
                for m in self.radio.due(r, self.tick):
                    self.neg[r], out, actions = negotiator_receive(
                        self.neg[r], m, self.t, self.params, self.keys.get(r)
                    )
                    self.handle(r, out, actions)
            for item in [p for p in self.pending if p[0] <= self.t]:
                self.pending.remove(item)
                _, r, p = item
                self.neg[r], out, actions = negotiator_verdict(
                    self.neg[r],
                    p.sender,
                    p.proposal_id,
                    self.accept,
                    "scored",
                    EV_2 if r == "r2" else EV_1,
                    self.t,
                    self.params,
                    self.keys.get(r),
                )
                self.handle(r, out, actions)
            for r in self.neg:
                self.neg[r], out, actions = negotiator_poll(self.neg[r], self.t, self.params)
                self.handle(r, out, actions)
            self.tick += 1
            self.t = round(self.tick * DT, 10)
        return self

    def anti_entropy(self):
        joined = merge_states(self.state["r1"], self.state["r2"])
        self.state = {"r1": joined, "r2": joined}

    def sent(self, cls, sender=None):
        return self.radio.sent(cls, sender)

    def of(self, robot, cls):
        return [a for a in self.actions[robot] if isinstance(a, cls)]


def schedule_count(span, params=NP):
    """Sends at 0 and after each re-send interval, within ``span`` s."""
    n, t = 1, 0.0
    while True:
        t += min(params.resend_s * params.backoff ** (n - 1), params.max_resend_s)
        if t > span + 1e-9:
            return n
        n += 1


def check_bounds(f: Fleet):
    proposes = f.sent(MergePropose, "r1")
    assert len(proposes) <= schedule_count(NP.timeout_s)
    verdicts = f.sent(MergeVerdict, "r2")
    assert len(verdicts) <= len(proposes) + schedule_count(NP.timeout_s + NP.grace_s)
    assert len(f.sent(MergeCommit, "r1")) <= len(verdicts)
    assert len(f.of("r2", VerifyRequest)) <= 1
    assert all(len(f.of(r, CommitEdge)) <= 1 for r in f.neg)


@pytest.mark.parametrize("loss", [0.0, 0.3])
def test_lossy_negotiation_commits_the_same_edge_on_both_sides(loss):
    for seed in range(25):
        f = Fleet(loss, seed)
        pid = f.propose("r1", "r2")
        f.run(NP.timeout_s + NP.grace_s + 1.0)
        (c1,), (c2,) = f.of("r1", CommitEdge), f.of("r2", CommitEdge)
        assert c1.edge == c2.edge and c1.edge.edge_id == c2.edge.edge_id
        assert f.state["r1"] == f.state["r2"]
        e = c1.edge
        assert (e.a, e.b, e.evidence, e.verified_by) == ("r1", "r2", EV_1, frozenset({"r1", "r2"}))
        assert np.allclose(e.T_a_b, T_12, atol=1e-5)
        (ended,) = f.of("r1", ProposalEnded)
        assert (ended.proposal_id, ended.status, ended.verdict.accept) == (pid, COMMITTED, True)
        check_bounds(f)
    if loss == 0.0:  # a prompt radio and verifier: one message each
        f = Fleet(0.0, 0, max_delay=0.0, verify_delay=0.1)
        f.propose("r1", "r2")
        f.run(NP.timeout_s + NP.grace_s + 1.0)
        assert len(f.sent(MergePropose)) == len(f.sent(MergeVerdict)) == len(f.sent(MergeCommit)) == 1


def test_a_signed_negotiation_commits_the_edge_both_ends_signed():
    keys = fleet_keys(("r1", "r2"))
    for seed in range(5):
        f = Fleet(0.3, seed, keys=keys)
        f.propose("r1", "r2")
        f.run(NP.timeout_s + NP.grace_s + 1.0)
        (c1,), (c2,) = f.of("r1", CommitEdge), f.of("r2", CommitEdge)
        assert c1.edge.signatures == c2.edge.signatures and edge_fault(c1.edge, keys["r2"]) is None
        verdict = f.sent(MergeVerdict, "r2")[0]
        assert c1.edge.stamp == verdict.stamp  # the edge the verifier signed, not the commit time
    f = Fleet(0.0, 0, keys=keys)
    f.cut_from_first(MergeCommit)
    f.propose("r1", "r2")
    f.run(2.0)
    verdict, commit = f.sent(MergeVerdict)[0], f.sent(MergeCommit)[0]
    unsigned = Fleet(0.0, 0, keys=keys)
    unsigned.cut_from_first(MergeVerdict)
    unsigned.propose("r1", "r2")
    unsigned.run(2.0)
    with pytest.raises(ProtocolError, match="unsigned by r2"):
        negotiator_receive(unsigned.neg["r1"], replace(verdict, edge_signature=b""), f.t, NP, keys["r1"])
    with pytest.raises(ProtocolError, match="bad signature of r2"):
        negotiator_receive(
            unsigned.neg["r1"], replace(verdict, stamp=verdict.stamp + 0.05), f.t, NP, keys["r1"]
        )
    half_signed = replace(commit, edge=replace(commit.edge, a_signature=b""))
    with pytest.raises(ProtocolError, match="unsigned by r1"):
        negotiator_receive(f.neg["r2"], half_signed, f.t, NP, keys["r2"])
    _, _, actions = negotiator_receive(f.neg["r2"], commit, f.t, NP, keys["r2"])
    assert [type(a) for a in actions] == [CommitEdge]


def test_heavy_loss_never_half_merges_after_anti_entropy():
    outcomes = set()
    for seed in range(40):
        f = Fleet(0.6, seed, max_delay=0.5, params=replace(NP, timeout_s=4.0, grace_s=1.0))
        f.propose("r1", "r2")
        f.run(8.0)
        has = {r: bool(f.state[r].edges) for r in f.neg}
        assert not has["r2"] or has["r1"]  # the verifier commits only after the proposer
        f.anti_entropy()
        assert f.state["r1"] == f.state["r2"] and len(f.state["r1"].edges) <= 1
        assert bool(f.state["r1"].edges) == has["r1"]
        assert all(len(f.of(r, CommitEdge)) <= 1 for r in f.neg)
        outcomes.add((has["r1"], has["r2"]))
    assert (True, True) in outcomes and len(outcomes) >= 2  # the loss did bite in some seeds


def test_rejection_commits_nothing_and_duplicates_get_the_same_verdict():
    f = Fleet(0.0, 0, accept=False, verify_delay=3.5)  # slow verifier: proposals are re-sent
    pid = f.propose("r1", "r2")
    f.run(5.0)
    assert len(f.sent(MergePropose)) >= 3 and len(f.of("r2", VerifyRequest)) == 1
    verdicts = f.sent(MergeVerdict)
    assert verdicts and all(not v.accept and v == verdicts[0] for v in verdicts)
    (ended,) = f.of("r1", ProposalEnded)
    assert (ended.proposal_id, ended.status, ended.reason) == (pid, REJECTED, "scored")
    assert f.sent(MergeCommit) == [] and not f.state["r1"].edges and not f.state["r2"].edges
    assert not busy_with(f.neg["r1"], "r2") and not busy_with(f.neg["r2"], "r1")


def test_cut_between_verdict_and_commit_converges_by_anti_entropy():
    f = Fleet(0.0, 0)
    f.cut_from_first(MergeCommit)  # every MergeCommit is lost, for good
    f.propose("r1", "r2")
    f.run(NP.timeout_s + NP.grace_s + 1.0)
    assert f.of("r1", CommitEdge) and not f.of("r2", CommitEdge)
    assert f.neg["r2"].verifications[0].status == LAPSED  # stopped waiting; nothing half-applied
    assert not busy_with(f.neg["r2"], "r1")
    f.anti_entropy()
    assert f.state["r1"] == f.state["r2"] and len(f.state["r2"].edges) == 1


def test_cut_between_verdict_and_commit_heals_by_retry_when_contact_returns():
    f = Fleet(0.0, 0)
    f.cut_from_first(MergeCommit, 8.0)  # back before deadline + grace
    f.propose("r1", "r2")
    f.run(NP.timeout_s + NP.grace_s + 1.0)
    (c1,), (c2,) = f.of("r1", CommitEdge), f.of("r2", CommitEdge)
    assert c1.edge == c2.edge and f.state["r1"] == f.state["r2"]
    check_bounds(f)


def test_cut_before_the_verdict_arrives_leaves_both_as_they_were():
    f = Fleet(0.0, 0)
    f.cut_from_first(MergeVerdict)  # the verdict and all after it are lost
    f.propose("r1", "r2")
    f.run(NP.timeout_s + NP.grace_s + 1.0)
    assert f.of("r1", CommitEdge) == [] and f.of("r2", CommitEdge) == []
    assert f.of("r1", ProposalEnded)[0].status == EXPIRED
    assert f.neg["r2"].verifications[0].status == LAPSED
    f.anti_entropy()
    assert not f.state["r1"].edges and not f.state["r2"].edges
    # the lost verdict turning up after the deadline commits nothing
    late = f.sent(MergeVerdict)[-1]
    neg, out, actions = negotiator_receive(f.neg["r1"], late, f.t, NP)
    assert out == () and actions == ()
    check_bounds(f)


def test_a_verdict_after_the_deadline_commits_nothing_even_before_the_poll_expires_it():
    f = Fleet(0.0, 0, max_delay=0.0, verify_delay=0.1)
    f.cut_from_first(MergeVerdict)
    f.propose("r1", "r2")
    f.run(1.0)
    verdict = f.sent(MergeVerdict)[0]
    deadline = f.neg["r1"].proposals[0].deadline
    neg, out, actions = negotiator_receive(f.neg["r1"], verdict, deadline + DT, NP)
    assert out == () and actions == () and neg.proposals[0].status != COMMITTED
    neg, out, actions = negotiator_receive(f.neg["r1"], verdict, deadline, NP)
    assert [type(a) for a in actions] == [CommitEdge, ProposalEnded]  # by the deadline it counts


def test_duplicates_are_idempotent():
    f = Fleet(0.0, 0, max_delay=0.0, verify_delay=0.1)
    f.propose("r1", "r2")
    f.run(3.0)
    (propose_msg,) = f.sent(MergePropose)
    (verdict,) = f.sent(MergeVerdict)
    (commit,) = f.sent(MergeCommit)
    n1, n2 = f.neg["r1"], f.neg["r2"]
    n2, out, actions = negotiator_receive(n2, propose_msg, f.t, NP)  # duplicate proposal
    assert out == (verdict,) and actions == ()
    n2, out, actions = negotiator_receive(n2, commit, f.t, NP)  # duplicate commit
    assert out == () and actions == ()
    n1, out, actions = negotiator_receive(n1, verdict, f.t, NP)  # duplicate verdict
    assert out == (commit,) and actions == ()


def test_crossing_proposals_commit_one_edge_the_lower_ids():
    for seed in range(10):
        f = Fleet(0.3, seed)
        f.propose("r1", "r2")
        f.propose("r2", "r1", T=(-2.0, 1.0, -0.4))
        f.run(NP.timeout_s + NP.grace_s + 1.0)
        (c1,), (c2,) = f.of("r1", CommitEdge), f.of("r2", CommitEdge)
        assert c1.edge == c2.edge and c1.edge.evidence == EV_1  # r1's proposal won
        (ended2,) = f.of("r2", ProposalEnded)
        assert ended2.status in (SUPERSEDED, REJECTED)
        assert len(f.state["r1"].edges) == len(f.state["r2"].edges) == 1


def test_a_commit_that_is_not_the_accepted_proposal_is_a_protocol_error():
    f = Fleet(0.0, 0)
    f.cut_from_first(MergeCommit)
    f.propose("r1", "r2")
    f.run(2.0)
    (commit,) = f.sent(MergeCommit)
    forged = replace(commit, edge=replace(commit.edge, T_a_b=(9.0, 9.0, 0.0)))
    with pytest.raises(ProtocolError, match="not the accepted proposal"):
        negotiator_receive(f.neg["r2"], forged, f.t, NP)
    neg, _, actions = negotiator_receive(f.neg["r2"], commit, f.t, NP)
    assert [type(a) for a in actions] == [CommitEdge]
    g = Fleet(0.0, 0, accept=False)
    g.propose("r1", "r2")
    g.run(2.0)
    with pytest.raises(ProtocolError, match="not accepted"):
        negotiator_receive(g.neg["r2"], replace(commit, proposal_id=10), g.t, NP)


def test_a_verdict_counts_only_for_the_content_it_judged():
    """A restarted proposer reuses proposal id k for other content; the peer's re-sent verdict
    on the old proposal k must not commit the new one."""
    f = Fleet(0.0, 0)
    f.cut_from_first(MergeVerdict)
    f.propose("r1", "r2")
    f.run(1.0)
    (verdict,) = f.sent(MergeVerdict)
    other = Negotiator("r1", f.neg["r1"].proposals[0].propose.proposal_id)  # the restart's own k
    other, _, _ = propose(other, "r1", "r2", (0.5, -1.0, 0.2), EV_1, f.t, NP)
    with pytest.raises(ProtocolError, match="judged other content"):
        negotiator_receive(other, verdict, f.t, NP)
    _, _, actions = negotiator_receive(f.neg["r1"], verdict, f.t, NP)
    assert [type(a) for a in actions] == [CommitEdge, ProposalEnded]  # the judged one commits


def test_a_proposal_to_an_earlier_incarnation_of_the_verifier_is_rejected():
    """r1 proposes to r2 as it knew r2 before r2 restarted: the new r2 refuses, and the edge
    names both ends' incarnations otherwise."""
    r1, r2 = Negotiator("r1", 100, incarnation=7), Negotiator("r2", 200, incarnation=9)
    r1, _, (stale,) = propose(r1, "r1", "r2", T_12, EV_1, 1.0, NP, peer_incarnation=8)
    _, (verdict,), actions = negotiator_receive(r2, stale, 1.1, NP)
    assert not verdict.accept and "incarnation 8 of r2" in verdict.reason and actions == ()
    r1 = Negotiator("r1", 300, incarnation=7)
    r1, _, (fresh,) = propose(r1, "r1", "r2", T_12, EV_1, 2.0, NP, peer_incarnation=9)
    assert (fresh.a_incarnation, fresh.b_incarnation) == (7, 9)
    _, _, (request,) = negotiator_receive(r2, fresh, 2.1, NP)
    assert isinstance(request, VerifyRequest)


def test_ids_of_two_starts_do_not_overlap():
    from agent.core.meeting.coordinator import ids_of
    from protocol.lifetime import new_incarnation

    starts = [ids_of(new_incarnation(g, u)) for g in (1, 2, 3) for u in (0, 1, 2**24 - 1)]
    assert len(set(starts)) == len(starts)
    assert all(0 <= a < 2**62 - 2**24 for a in starts)
    assert min(abs(a - b) for a in starts for b in starts if a != b) >= 2**24  # 16 M ids each


def test_reused_proposal_id_with_other_content_is_rejected():
    f = Fleet(0.0, 0)
    f.propose("r1", "r2")
    f.run(1.0)
    first = f.sent(MergePropose)[0]
    other = replace(first, T_a_b=(0.0, 0.0, 0.0))
    _, (v,), actions = negotiator_receive(f.neg["r2"], other, f.t, NP)
    assert not v.accept and "reused" in v.reason and actions == ()


def test_records_are_forgotten_and_misuse_is_refused():
    f = Fleet(0.0, 0, verify_delay=5.0)
    f.propose("r1", "r2")
    f.run(1.0)
    assert busy_with(f.neg["r1"], "r2") and busy_with(f.neg["r2"], "r1")
    with pytest.raises(ValueError, match="in progress"):
        propose(f.neg["r1"], "r1", "r2", T_12, EV_1, f.t, NP)
    f.run(NP.timeout_s + NP.grace_s + NP.linger_s + 1.0)
    assert f.neg["r1"].proposals == () and f.neg["r2"].verifications == ()
    with pytest.raises(ValueError, match="must be an end"):
        propose(f.neg["r1"], "r2", "r3", T_12, EV_1, 0.0, NP)
    with pytest.raises(ValueError, match="finite"):
        propose(f.neg["r1"], "r1", "r2", (0.0, float("nan"), 0.0), EV_1, 0.0, NP)
    with pytest.raises(ProtocolError, match="addressee"):
        negotiator_receive(f.neg["r1"], f.sent(MergePropose)[0], 0.0, NP)
    with pytest.raises(ValueError, match="max_resend_s"):
        NegotiationParams(resend_s=5.0, max_resend_s=1.0)


def test_edge_wire_form_round_trips_to_the_same_cluster_edge():
    f = Fleet(0.0, 0)
    f.propose("r2", "r1", T=(-3.0, 0.5, 2.9))  # r2 proposes; the edge is stored r1 -> r2
    f.run(3.0)
    (c,) = f.of("r2", CommitEdge)
    assert (c.edge.a, c.edge.b) == ("r1", "r2")
    assert f.sent(MergeCommit)[0].edge == edge_to_wire(c.edge)
    assert f.state["r1"] == f.state["r2"]


# ----------------------------------------------------------------------------- hostile proposers


def _proposal(pid, ttl_s, stamp=1.0):
    return MergePropose(
        sender="r1",
        addressee="r2",
        proposal_id=pid,
        a="r1",
        b="r2",
        T_a_b=T_12,
        evidence=Evidence(0.99, 0.3, 5000, "clustered"),
        stamp=stamp,
        ttl_s=ttl_s,
    )


def test_a_far_ttl_is_cut_on_my_clock_and_the_record_is_forgotten():
    neg, _, actions = negotiator_receive(Negotiator("r2", 50), _proposal(1, 1e300), 2.0, NP)
    assert isinstance(actions[0], VerifyRequest)
    assert neg.verifications[0].deadline == 2.0 + NP.max_deadline_ahead_s
    after = 2.0 + NP.max_deadline_ahead_s + NP.grace_s + NP.linger_s + 0.1
    neg, _, _ = negotiator_poll(neg, after, NP)
    assert neg.verifications == ()
    # a verdict past the cut deadline is not sent
    neg, _, _ = negotiator_receive(Negotiator("r2", 50), _proposal(2, 1e300), 2.0, NP)
    _, out, _ = negotiator_verdict(neg, "r1", 2, True, "ok", EV_2, 2.0 + NP.max_deadline_ahead_s + 0.1, NP)
    assert out == ()


@pytest.mark.parametrize("proposer_stamp", [1.0, 1e9, 0.0])
def test_the_verifier_s_deadline_is_its_own_clock_at_receipt_plus_the_ttl(proposer_stamp):
    """The proposer's clock (its stamp) is far ahead, behind or alike: it changes nothing."""
    neg, _, actions = negotiator_receive(Negotiator("r2", 50), _proposal(1, 20.0, proposer_stamp), 5.0, NP)
    assert isinstance(actions[0], VerifyRequest)
    assert neg.verifications[0].deadline == 25.0
    _, out, _ = negotiator_verdict(neg, "r1", 1, True, "ok", EV_2, 24.9, NP)
    assert len(out) == 1 and out[0].accept


def test_one_open_verification_per_peer_a_flood_is_refused_and_not_kept():
    neg, _, _ = negotiator_receive(Negotiator("r2", 50), _proposal(1, 21.0), 1.0, NP)
    for pid in range(2, 200):
        with pytest.raises(ProtocolError, match="still open"):
            negotiator_receive(neg, _proposal(pid, 1e300), 1.5, NP)
    assert len(neg.verifications) == 1
    # once answered (a rejection closes it) the peer may propose again
    neg, _, _ = negotiator_verdict(neg, "r1", 1, False, "rejected: no", EV_2, 2.0, NP)
    neg, _, actions = negotiator_receive(neg, _proposal(2, 22.0, stamp=2.0), 2.0, NP)
    assert isinstance(actions[0], VerifyRequest) and len(neg.verifications) == 2


def test_a_flood_of_proposals_answered_at_once_keeps_a_bounded_record_per_peer():
    """bench hostile's finding: every proposal rejected at once (here: to an earlier
    incarnation of the verifier) stayed on record for up to 72 s to answer duplicates; a
    flood of them grew the records without bound, and every proposal's lookup scanned them
    all (an agent spent 300 us a message in the scan, 1.4 x its CPU a scan)."""
    neg = Negotiator("r2", 50, incarnation=9)
    refused = 0
    for pid in range(1, 1001):
        try:
            neg, (verdict,), _ = negotiator_receive(neg, _proposal(pid, 21.0), 1.0, NP)
            assert not verdict.accept and "incarnation 0 of r2" in verdict.reason
        except ProtocolError as e:
            assert f"r1 has {NP.max_records_per_peer} proposals on record" in str(e)
            refused += 1
    assert len(neg.verifications) == NP.max_records_per_peer and refused == 1000 - NP.max_records_per_peer
    # the records lapse, and the peer is heard again
    neg, _, _ = negotiator_poll(neg, 1.0 + 21.0 + NP.grace_s + NP.linger_s + 0.1, NP)  # received at 1 s
    neg, (verdict,), _ = negotiator_receive(neg, _proposal(2000, 80.0, stamp=60.0), 60.0, NP)
    assert len(neg.verifications) == 1 and "incarnation 0 of r2" in verdict.reason


def test_a_new_proposal_ends_the_wait_for_the_commit_of_an_accepted_one():
    """The protocol machine's finding: r2 accepted r1's proposal 1 (stamp 10.4, ttl 20 s), the
    commit was lost, and r1, committed, proposed again at 21.1 s, inside r2's deadline plus
    grace. That is honest (one proposal at a time on r1's side), not a protocol fault: r2
    verifies the new one and stops re-sending its verdict on the old; a late commit of the
    old still commits."""
    neg, _, _ = negotiator_receive(Negotiator("r2", 50), _proposal(1, 20.0, stamp=10.4), 10.5, NP)
    neg, out, _ = negotiator_verdict(neg, "r1", 1, True, "ok", EV_2, 10.6, NP)
    assert out[0].accept
    neg, _, actions = negotiator_receive(neg, _proposal(2, 20.0, stamp=21.1), 21.2, NP)
    assert [type(a) for a in actions] == [VerifyRequest]
    old = next(v for v in neg.verifications if v.propose.proposal_id == 1)
    assert old.status == LAPSED
    _, resent, _ = negotiator_poll(neg, 25.0, NP)
    assert all(m.proposal_id != 1 for m in resent)  # no more re-sends of the old verdict
    edge = proposed_edge(_proposal(1, 20.0, stamp=10.4), 10.6)
    _, _, actions = negotiator_receive(neg, MergeCommit("r1", "r2", 1, edge_to_wire(edge)), 26.0, NP)
    assert [type(a) for a in actions] == [CommitEdge]
