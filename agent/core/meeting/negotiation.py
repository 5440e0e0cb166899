"""Two-party merge negotiation: propose, the peer verifies on its own, commit.

Pure state machine, one ``Negotiator`` per robot holding both roles. The shell feeds received
MergePropose / MergeVerdict / MergeCommit messages and the sim time ``t`` (s, the world's
clock, shared by all robots) in, sends the messages that come out, polls every tick, and
carries out the actions: ``VerifyRequest`` (verify the transform with your own maps, then call
``negotiator_verdict``), ``CommitEdge`` (add the edge to the cluster state,
``agent.core.meeting.cluster.add_edge``) and ``ProposalEnded`` (the outcome of a proposal of ours).

Protocol, for proposal (proposer P, ``proposal_id``) with ``deadline`` = start + ``timeout_s``:
1. P sends MergePropose, again after ``resend_s`` (times ``backoff`` per send, at most
   ``max_resend_s``) until a verdict arrives or the deadline passes (then: expired).
2. The verifier V asks its shell to verify, once; it answers with MergeVerdict and sends the
   same verdict again for every duplicate proposal. An accepting V also re-sends its verdict
   on the resend schedule until MergeCommit arrives or ``deadline + grace_s`` passes.
3. P commits when an accepting verdict arrives by the deadline: CommitEdge, then MergeCommit
   to V, and MergeCommit again for every further verdict. A rejecting verdict ends it.
4. V commits the edge carried by MergeCommit for a proposal it accepted, once, after checking
   it is the proposed transform (same ends, transform and proposer evidence).

When each side adds the edge: P on the accepting verdict, V on MergeCommit. So V has the
edge only if P has it. A link cut before P hears the verdict leaves both as they were (P
expires, V stops re-sending); a cut after leaves P committed and V not yet: V gets the edge
when contact returns before ``deadline + grace_s`` (its verdict re-sends draw MergeCommit) or
else from anti-entropy of the cluster state with any robot that has it. Both build the edge
from the same content (``agent.core.meeting.cluster.MergeEdge``: canonical, hashed), so it is one edge.

Crossing proposals (each robot proposes to the other): the robot lower in
``robot_order_key`` keeps its own and rejects the other's; the higher one drops its own
(``superseded``) and verifies. Records are kept until ``deadline + grace_s + linger_s`` to answer
late duplicates, then forgotten. Proposal ids must be unique per proposer: start ``next_id``
from something unique per process start (e.g. the wall-clock ms).
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass, replace

from agent.core.meeting.cluster import MergeEdge, MergeEvidence, robot_order_key
from protocol.params import Params, at_least, non_negative, positive, require
from protocol.peer import Edge, Evidence, MergeCommit, MergePropose, MergeVerdict
from protocol.schema import ROBOT_ID_RE, ProtocolError

PROPOSING, COMMITTED, REJECTED, EXPIRED, SUPERSEDED = (
    "proposing",
    "committed",
    "rejected",
    "expired",
    "superseded",
)
VERIFYING, ACCEPTED, LAPSED = "verifying", "accepted", "lapsed"  # verifier, with COMMITTED, REJECTED, EXPIRED
NO_EVIDENCE = Evidence(0.0, 0.0, 0, "none")  # in verdicts given without verifying


@dataclass(frozen=True)
class NegotiationParams(Params):
    """Timing of both roles, in s of sim time."""

    # s before the first re-send of an unanswered message (> RTT + verify time)
    resend_s: float = positive(1.0)
    backoff: float = at_least(2.0, 1.0)  # factor on the re-send interval per send
    max_resend_s: float = positive(4.0)  # s, the re-send interval grows no further
    timeout_s: float = positive(20.0)  # s from proposing to the deadline, after which no verdict counts
    # s after the deadline an accepting verifier still re-sends its verdict
    grace_s: float = non_negative(2.0)
    # s after deadline + grace_s a finished record still answers duplicates
    linger_s: float = non_negative(30.0)

    def check(self):
        require(self.max_resend_s >= self.resend_s, "need max_resend_s >= resend_s")


# ----------------------------------------------------------------------------- records, actions


@dataclass(frozen=True)
class Proposal:
    """A proposal of ours, as sent."""

    propose: MergePropose
    status: str  # PROPOSING, COMMITTED, REJECTED, EXPIRED or SUPERSEDED
    sends: int  # MergePropose messages sent
    next_send: float  # sim s of the next re-send
    verdict: MergeVerdict | None  # the peer's answer, once heard
    edge: MergeEdge | None  # the committed edge

    @property
    def peer(self) -> str:
        return self.propose.addressee


@dataclass(frozen=True)
class Verification:
    """A peer's proposal we verify, as received."""

    propose: MergePropose
    # VERIFYING, ACCEPTED, LAPSED (accepted, no longer waiting), COMMITTED, REJECTED or
    # EXPIRED (no verdict by the deadline)
    status: str
    verdict: MergeVerdict | None  # our answer, once the shell decided
    sends: int  # MergeVerdict messages sent
    next_send: float  # sim s of the next re-send (accepted, not committed)
    edge: MergeEdge | None  # the committed edge


@dataclass(frozen=True)
class Negotiator:
    """Robot ``me``'s proposals and verifications; ``next_id`` is its next proposal id."""

    me: str
    next_id: int = 0
    proposals: tuple = ()  # Proposal
    verifications: tuple = ()  # Verification


@dataclass(frozen=True)
class VerifyRequest:
    """Verify ``propose.T_a_b`` with your own maps, then call ``negotiator_verdict``."""

    propose: MergePropose


@dataclass(frozen=True)
class CommitEdge:
    """Add ``edge`` to the cluster state."""

    edge: MergeEdge


@dataclass(frozen=True)
class ProposalEnded:
    """Our proposal ``proposal_id`` to ``peer`` ended with ``status`` (COMMITTED, REJECTED,
    EXPIRED or SUPERSEDED); ``verdict`` is the peer's answer if one was heard."""

    proposal_id: int
    peer: str
    status: str
    reason: str
    verdict: MergeVerdict | None


# ----------------------------------------------------------------------------- conversions


def evidence_to_wire(e: MergeEvidence) -> Evidence:
    return Evidence(e.omega, e.picture_distance, e.overlap_cells, e.strategy)


def evidence_from_wire(e: Evidence) -> MergeEvidence:
    return MergeEvidence(e.omega, e.picture_distance, e.overlap_cells, e.strategy)


def edge_to_wire(edge: MergeEdge) -> Edge:
    return Edge(
        edge.a,
        edge.b,
        edge.T_a_b,
        evidence_to_wire(edge.evidence),
        edge.stamp,
        tuple(sorted(edge.verified_by, key=robot_order_key)),
    )


@functools.lru_cache(maxsize=1024)
def edge_from_wire(e: Edge) -> MergeEdge:
    """A cluster edge from its wire form; ProtocolError if cluster rules reject it. Cached:
    cluster syncs repeat the same edges, and building one (canonical form, id hash) is not free."""
    try:
        return MergeEdge(e.a, e.b, e.T_a_b, evidence_from_wire(e.evidence), e.stamp, e.verified_by)
    except ValueError as err:
        raise ProtocolError("edge", str(err)) from None


def _edge_of(p: MergePropose, stamp: float) -> MergeEdge:
    return MergeEdge(p.a, p.b, p.T_a_b, evidence_from_wire(p.evidence), stamp, {p.a, p.b})


# ----------------------------------------------------------------------------- helpers


def _interval(sends: int, params: NegotiationParams) -> float:
    return min(params.resend_s * params.backoff ** max(0, sends - 1), params.max_resend_s)


def _find(records: tuple, sender: str, proposal_id: int) -> int | None:
    for i, r in enumerate(records):
        if (r.propose.sender, r.propose.proposal_id) == (sender, proposal_id):
            return i
    return None


def _put(records: tuple, k: int | None, record) -> tuple:
    return records + (record,) if k is None else records[:k] + (record,) + records[k + 1 :]


def _ended(p: Proposal, reason: str) -> ProposalEnded:
    return ProposalEnded(p.propose.proposal_id, p.peer, p.status, reason, p.verdict)


def _same_proposal(x: MergePropose, y: MergePropose) -> bool:
    return (x.a, x.b, tuple(x.T_a_b), x.evidence, x.deadline) == (
        y.a,
        y.b,
        tuple(y.T_a_b),
        y.evidence,
        y.deadline,
    )


def busy_with(neg: Negotiator, peer: str) -> bool:
    """True while a proposal to ``peer`` waits for its verdict, or one from ``peer`` waits for
    our verdict or its commit: do not propose to ``peer`` then."""
    return any(p.peer == peer and p.status == PROPOSING for p in neg.proposals) or any(
        v.propose.sender == peer and v.status in (VERIFYING, ACCEPTED) for v in neg.verifications
    )


# ----------------------------------------------------------------------------- proposer


def propose(
    neg: Negotiator, a: str, b: str, T_a_b, evidence: MergeEvidence, t: float, params: NegotiationParams
) -> tuple[Negotiator, int, tuple]:
    """Propose the merge ``T_a_b`` (x, y m, theta rad; b's map frame into a's) to the other
    end; this robot must be ``a`` or ``b``. Returns the state, the proposal id and the
    MergePropose to send now. ValueError if ``busy_with`` the peer or the input is bad."""
    if neg.me not in (a, b):
        raise ValueError(f"propose: {neg.me!r} must be an end of edge {a!r}-{b!r}")
    peer = b if a == neg.me else a
    if not isinstance(peer, str) or not ROBOT_ID_RE.match(peer) or peer == neg.me:
        raise ValueError(f"propose: the other end must be another robot id, got {peer!r}")
    if busy_with(neg, peer):
        raise ValueError(f"propose: a negotiation with {peer!r} is in progress")
    T = tuple(float(v) for v in T_a_b)
    if len(T) != 3 or not all(math.isfinite(v) for v in T):
        raise ValueError(f"propose: T_a_b must be 3 finite numbers, got {T_a_b!r}")
    msg = MergePropose(
        neg.me, peer, neg.next_id, a, b, T, evidence_to_wire(evidence), t, t + params.timeout_s
    )
    _edge_of(msg, t)  # the cluster's edge rules, checked now
    p = Proposal(msg, PROPOSING, 1, t + _interval(1, params), None, None)
    return replace(neg, next_id=neg.next_id + 1, proposals=neg.proposals + (p,)), msg.proposal_id, (msg,)


def _on_verdict(neg: Negotiator, v: MergeVerdict, t: float) -> tuple[Negotiator, tuple, tuple]:
    k = _find(neg.proposals, neg.me, v.proposal_id)
    if k is None or neg.proposals[k].peer != v.sender:
        return neg, (), ()
    p = neg.proposals[k]
    if p.status == COMMITTED:  # V has not got our commit yet
        return neg, (MergeCommit(neg.me, p.peer, v.proposal_id, edge_to_wire(p.edge)),), ()
    if p.status != PROPOSING or t > p.propose.deadline:
        return neg, (), ()
    if not v.accept:
        p = replace(p, status=REJECTED, verdict=v)
        return replace(neg, proposals=_put(neg.proposals, k, p)), (), (_ended(p, v.reason),)
    p = replace(p, status=COMMITTED, verdict=v, edge=_edge_of(p.propose, t))
    return (
        replace(neg, proposals=_put(neg.proposals, k, p)),
        (MergeCommit(neg.me, p.peer, v.proposal_id, edge_to_wire(p.edge)),),
        (CommitEdge(p.edge), _ended(p, v.reason)),
    )


# ----------------------------------------------------------------------------- verifier


def _verdict_msg(
    neg: Negotiator, p: MergePropose, accept: bool, reason: str, evidence: Evidence, t: float
) -> MergeVerdict:
    return MergeVerdict(neg.me, p.sender, p.proposal_id, accept, reason, evidence, t)


def _on_propose(neg: Negotiator, m: MergePropose, t: float) -> tuple[Negotiator, tuple, tuple]:
    k = _find(neg.verifications, m.sender, m.proposal_id)
    if k is not None:
        v = neg.verifications[k]
        if not _same_proposal(v.propose, m):
            return (
                neg,
                (
                    _verdict_msg(
                        neg,
                        m,
                        False,
                        f"proposal id {m.proposal_id} reused with other content",
                        NO_EVIDENCE,
                        t,
                    ),
                ),
                (),
            )
        if v.verdict is None:
            return neg, (), ()
        return (
            replace(neg, verifications=_put(neg.verifications, k, replace(v, sends=v.sends + 1))),
            (v.verdict,),
            (),
        )
    if t > m.deadline:
        return neg, (), ()
    try:
        _edge_of(m, m.stamp)
    except ValueError as err:
        raise ProtocolError("T_a_b", str(err)) from None
    actions = ()
    mine = [i for i, p in enumerate(neg.proposals) if p.peer == m.sender and p.status == PROPOSING]
    if mine and robot_order_key(neg.me) < robot_order_key(m.sender):
        verdict = _verdict_msg(neg, m, False, f"crossing proposals: {neg.me} proposes", NO_EVIDENCE, t)
        v = Verification(m, REJECTED, verdict, 1, math.inf, None)
        return replace(neg, verifications=neg.verifications + (v,)), (verdict,), ()
    proposals = neg.proposals
    for i in mine:
        p = replace(proposals[i], status=SUPERSEDED)
        proposals = _put(proposals, i, p)
        actions += (_ended(p, f"crossing proposals: {m.sender} proposes"),)
    v = Verification(m, VERIFYING, None, 0, math.inf, None)
    return (
        replace(neg, proposals=proposals, verifications=neg.verifications + (v,)),
        (),
        actions + (VerifyRequest(m),),
    )


def negotiator_verdict(
    neg: Negotiator,
    proposer: str,
    proposal_id: int,
    accept: bool,
    reason: str,
    evidence: MergeEvidence,
    t: float,
    params: NegotiationParams,
) -> tuple[Negotiator, tuple, tuple]:
    """The shell's answer to a VerifyRequest: ``accept`` or not, why, and our own scores of the
    proposed transform. Returns the state and the MergeVerdict to send (nothing if the
    proposal is unknown, already answered, or past its deadline)."""
    k = _find(neg.verifications, proposer, proposal_id)
    if k is None or neg.verifications[k].status != VERIFYING:
        return neg, (), ()
    v = neg.verifications[k]
    if t > v.propose.deadline:
        return replace(neg, verifications=_put(neg.verifications, k, replace(v, status=EXPIRED))), (), ()
    verdict = _verdict_msg(neg, v.propose, bool(accept), reason, evidence_to_wire(evidence), t)
    v = replace(
        v,
        status=ACCEPTED if accept else REJECTED,
        verdict=verdict,
        sends=1,
        next_send=t + _interval(1, params) if accept else math.inf,
    )
    return replace(neg, verifications=_put(neg.verifications, k, v)), (verdict,), ()


def _on_commit(neg: Negotiator, c: MergeCommit) -> tuple[Negotiator, tuple, tuple]:
    k = _find(neg.verifications, c.sender, c.proposal_id)
    if k is None:
        return neg, (), ()  # forgotten: anti-entropy brings the edge
    v = neg.verifications[k]
    if v.status == COMMITTED:
        return neg, (), ()
    if v.verdict is None or not v.verdict.accept:
        raise ProtocolError("proposal_id", f"commit of proposal {c.proposal_id} that was not accepted")
    edge = edge_from_wire(c.edge)
    if edge.stamp > v.propose.deadline or edge.edge_id != _edge_of(v.propose, edge.stamp).edge_id:
        raise ProtocolError("edge", f"commit of proposal {c.proposal_id} is not the accepted proposal")
    v = replace(v, status=COMMITTED, edge=edge, next_send=math.inf)
    return replace(neg, verifications=_put(neg.verifications, k, v)), (), (CommitEdge(edge),)


# ----------------------------------------------------------------------------- entry points


def negotiator_receive(
    neg: Negotiator, msg, t: float, params: NegotiationParams
) -> tuple[Negotiator, tuple, tuple]:
    """Take a MergePropose, MergeVerdict or MergeCommit from a peer. Returns the state, the
    messages to send and the actions for the shell. ProtocolError for a message that is not
    addressed to us or contradicts the negotiation."""
    if msg.addressee != neg.me:
        raise ProtocolError("addressee", f"{msg.addressee!r} is not this robot ({neg.me!r})")
    if isinstance(msg, MergePropose):
        return _on_propose(neg, msg, t)
    if isinstance(msg, MergeVerdict):
        return _on_verdict(neg, msg, t)
    if isinstance(msg, MergeCommit):
        return _on_commit(neg, msg)
    raise ProtocolError("t", f"{type(msg).__name__} is not a negotiation message")


def negotiator_poll(neg: Negotiator, t: float, params: NegotiationParams) -> tuple[Negotiator, tuple, tuple]:
    """Time passes to ``t``: re-send due proposals and accepting verdicts, expire what passed
    its deadline, forget records past ``deadline + grace_s + linger_s``."""
    out, actions, proposals, verifications = [], [], [], []
    for p in neg.proposals:
        deadline = p.propose.deadline
        if t > deadline + params.grace_s + params.linger_s:
            continue
        if p.status == PROPOSING and t > deadline:
            p = replace(p, status=EXPIRED)
            actions.append(_ended(p, f"no verdict from {p.peer} by the deadline"))
        elif p.status == PROPOSING and t >= p.next_send:
            out.append(p.propose)
            p = replace(p, sends=p.sends + 1, next_send=t + _interval(p.sends + 1, params))
        proposals.append(p)
    for v in neg.verifications:
        deadline = v.propose.deadline
        if t > deadline + params.grace_s + params.linger_s:
            continue
        if v.status == VERIFYING and t > deadline:
            v = replace(v, status=EXPIRED)
        elif v.status == ACCEPTED and t > deadline + params.grace_s:
            v = replace(v, status=LAPSED)
        elif v.status == ACCEPTED and t >= v.next_send:
            out.append(v.verdict)
            v = replace(v, sends=v.sends + 1, next_send=t + _interval(v.sends + 1, params))
        verifications.append(v)
    return (
        replace(neg, proposals=tuple(proposals), verifications=tuple(verifications)),
        tuple(out),
        tuple(actions),
    )
