"""Two-party merge negotiation: propose, the peer verifies on its own, commit.

Pure state machine, one ``Negotiator`` per robot holding both roles. The shell feeds received
MergePropose / MergeVerdict / MergeCommit messages and the sim time ``t`` (s, the world's
clock, shared by all robots) in, sends the messages that come out, polls every tick, and
carries out the actions: ``VerifyRequest`` (verify the transform with your own maps, then call
``negotiator_verdict``), ``CommitEdge`` (add the edge to the cluster state,
``agent.core.meeting.cluster.add_edge``) and ``ProposalEnded`` (the outcome of a proposal of ours).

Protocol, for proposal (proposer P, ``proposal_id``) with ``deadline`` = start + ``timeout_s`` on
P's clock; the proposal carries the duration (``ttl_s`` = ``timeout_s``), not the deadline, and
the verifier's own deadline is its clock at receipt plus ``ttl_s`` (at most
``max_deadline_ahead_s``): no two clocks are ever compared, so robots need no clock sync.
1. P sends MergePropose, again after ``resend_s`` (times ``backoff`` per send, at most
   ``max_resend_s``) until a verdict arrives or the deadline passes (then: expired).
2. The verifier V asks its shell to verify, once; it answers with MergeVerdict and sends the
   same verdict again for every duplicate proposal. An accepting V also re-sends its verdict
   on the resend schedule until MergeCommit arrives, ``deadline + grace_s`` passes or P
   proposes anew (P proposes one at a time: its last proposal is over on its side). A new
   proposal while V still verifies P's last is a protocol fault.
3. P commits when an accepting verdict arrives by the deadline: CommitEdge, then MergeCommit
   to V, and MergeCommit again for every further verdict. A rejecting verdict ends it. A
   verdict counts only if it echoes the digest of P's proposal (``proposal_digest``): a
   verdict on other content under the same id (an earlier process's) is refused.
4. V commits the edge carried by MergeCommit for a proposal it accepted, once, after checking
   it is the proposed transform (same ends, transform and proposer evidence).

Signed (with ``FleetKeys``, in a fleet): V's accepting verdict carries its signature of the
edge it accepts, the proposal's stamped with the verdict's stamp; P commits that edge (its
stamp the verdict's, not P's commit time), once V's signature checks, with its own signature
added; V commits it only with both ends' valid signatures. Without keys, edges are unsigned
and stamped with P's commit time.

When each side adds the edge: P on the accepting verdict, V on MergeCommit. So V has the
edge only if P has it. A link cut before P hears the verdict leaves both as they were (P
expires, V stops re-sending); a cut after leaves P committed and V not yet: V gets the edge
when contact returns before ``deadline + grace_s`` (its verdict re-sends draw MergeCommit) or
else from anti-entropy of the cluster state with any robot that has it. Both build the edge
from the same content (``agent.core.meeting.cluster.MergeEdge``: canonical, hashed), so it is one edge.

Crossing proposals (each robot proposes to the other): the robot lower in
``robot_order_key`` keeps its own and rejects the other's; the higher one drops its own
(``superseded``) and verifies. Records are kept until ``deadline + grace_s + linger_s`` to answer
late duplicates, then forgotten. Proposal ids must be unique per proposer: ``next_id``
starts from the process's incarnation (unique per start), never from the seed.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

from agent.core.meeting.cluster import MergeEdge, MergeEvidence, robot_order_key
from agent.core.meeting.signing import FleetKeys, edge_fault, end_fault, end_signature, with_signature
from agent.core.meeting.wire import edge_from_wire, edge_to_wire, evidence_to_wire, proposed_edge
from protocol.params import Params, at_least, non_negative, positive, require
from protocol.peer import Evidence, MergeCommit, MergePropose, MergeVerdict, proposal_digest
from protocol.schema import ProtocolError, robot_id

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
    # s; a peer's proposal is verified until at most this after it reached me (my clock),
    # whatever ttl_s it names: twice timeout_s, room for a peer's longer timeout
    max_deadline_ahead_s: float = positive(40.0)
    # verification records kept of one peer (each lingers up to max_deadline_ahead_s + grace_s
    # + linger_s); an honest peer proposes one at a time, a few a minute
    max_records_per_peer: int = at_least(64, 1)

    def check(self):
        require(self.max_resend_s >= self.resend_s, "need max_resend_s >= resend_s")
        require(self.max_deadline_ahead_s >= self.timeout_s, "need max_deadline_ahead_s >= timeout_s")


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

    @property
    def deadline(self) -> float:
        """s on my clock: no verdict counts after it."""
        return self.propose.stamp + self.propose.ttl_s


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
    deadline: float  # s on my clock: when it reached me plus its ttl_s, at most max_deadline_ahead_s


@dataclass(frozen=True)
class Negotiator:
    """Robot ``me``'s proposals and verifications; ``next_id`` is its next proposal id,
    ``incarnation`` its process start's."""

    me: str
    next_id: int = 0
    incarnation: int = 0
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


# ----------------------------------------------------------------------------- helpers


def _interval(sends: int, params: NegotiationParams) -> float:
    return min(params.resend_s * params.backoff ** max(0, sends - 1), params.max_resend_s)


def _find(records: tuple, sender: str, proposal_id: int) -> int | None:
    for index, record in enumerate(records):
        if (record.propose.sender, record.propose.proposal_id) == (sender, proposal_id):
            return index
    return None


def _put(records: tuple, index: int | None, record) -> tuple:
    return records + (record,) if index is None else records[:index] + (record,) + records[index + 1 :]


def _ended(proposal: Proposal, reason: str) -> ProposalEnded:
    return ProposalEnded(
        proposal.propose.proposal_id, proposal.peer, proposal.status, reason, proposal.verdict
    )


def _same_proposal(one: MergePropose, other: MergePropose) -> bool:
    return (one.a, one.b, tuple(one.T_a_b), one.evidence, one.ttl_s) == (
        other.a,
        other.b,
        tuple(other.T_a_b),
        other.evidence,
        other.ttl_s,
    )


def busy_with(negotiator: Negotiator, peer: str) -> bool:
    """True while a proposal to ``peer`` waits for its verdict, or one from ``peer`` waits for
    our verdict or its commit: do not propose to ``peer`` then."""
    return any(
        proposal.peer == peer and proposal.status == PROPOSING for proposal in negotiator.proposals
    ) or any(
        verification.propose.sender == peer and verification.status in (VERIFYING, ACCEPTED)
        for verification in negotiator.verifications
    )


def awaits_verdict(negotiator: Negotiator, proposer: str, proposal_id: int) -> bool:
    """Whether proposal (``proposer``, ``proposal_id``) is one I still have to verify (not
    answered, not past its deadline as I cut it)."""
    index = _find(negotiator.verifications, proposer, proposal_id)
    return index is not None and negotiator.verifications[index].status == VERIFYING


# ----------------------------------------------------------------------------- proposer


def propose(
    negotiator: Negotiator,
    a: str,
    b: str,
    T_a_b,
    evidence: MergeEvidence,
    t: float,
    params: NegotiationParams,
    peer_incarnation: int = 0,
) -> tuple[Negotiator, int, tuple]:
    """Propose the merge ``T_a_b`` (x, y m, theta rad; b's map frame into a's) to the other
    end, of the peer's map in its ``peer_incarnation``; this robot must be ``a`` or ``b``.
    Returns the state, the proposal id and the MergePropose to send now. ValueError if
    ``busy_with`` the peer or the input is bad."""
    if negotiator.me not in (a, b):
        raise ValueError(f"propose: {negotiator.me!r} must be an end of edge {a!r}-{b!r}")
    peer = b if a == negotiator.me else a
    robot_id(peer, "propose: the other end")
    if peer == negotiator.me:
        raise ValueError(f"propose: the other end must be another robot, got {peer!r}")
    if busy_with(negotiator, peer):
        raise ValueError(f"propose: a negotiation with {peer!r} is in progress")
    transform = tuple(float(value) for value in T_a_b)
    if len(transform) != 3 or not all(math.isfinite(value) for value in transform):
        raise ValueError(f"propose: T_a_b must be 3 finite numbers, got {T_a_b!r}")
    msg = MergePropose(
        sender=negotiator.me,
        addressee=peer,
        proposal_id=negotiator.next_id,
        a=a,
        b=b,
        T_a_b=transform,
        evidence=evidence_to_wire(evidence),
        stamp=t,
        ttl_s=params.timeout_s,
        a_incarnation=negotiator.incarnation if a == negotiator.me else peer_incarnation,
        b_incarnation=negotiator.incarnation if b == negotiator.me else peer_incarnation,
    )
    proposed_edge(msg, t)  # the cluster's edge rules, checked now
    proposal = Proposal(
        propose=msg, status=PROPOSING, sends=1, next_send=t + _interval(1, params), verdict=None, edge=None
    )
    return (
        replace(negotiator, next_id=negotiator.next_id + 1, proposals=negotiator.proposals + (proposal,)),
        msg.proposal_id,
        (msg,),
    )


def _committed_edge(
    propose_msg: MergePropose, verdict: MergeVerdict, t: float, keys: FleetKeys | None
) -> MergeEdge:
    """The edge that the accepting ``verdict`` on ``propose_msg`` commits at sim time ``t``:
    unsigned without keys; with keys, the edge the verifier signed (stamped with the verdict's
    stamp), signed by both ends. ProtocolError if the verifier's signature does not check."""
    if keys is None:
        return proposed_edge(propose_msg, t)
    edge = proposed_edge(propose_msg, verdict.stamp)
    fault = end_fault(edge, verdict.sender, verdict.edge_signature, keys)
    if fault is not None:
        raise ProtocolError("edge_signature", f"verdict on proposal {verdict.proposal_id}: {fault}")
    edge = with_signature(edge, verdict.sender, verdict.edge_signature)
    return with_signature(edge, keys.me, end_signature(keys, edge))


def _on_verdict(
    negotiator: Negotiator, verdict: MergeVerdict, t: float, keys: FleetKeys | None
) -> tuple[Negotiator, tuple, tuple]:
    index = _find(negotiator.proposals, negotiator.me, verdict.proposal_id)
    if index is None or negotiator.proposals[index].peer != verdict.sender:
        return negotiator, (), ()
    proposal = negotiator.proposals[index]
    if verdict.proposal_digest != proposal_digest(proposal.propose):
        raise ProtocolError(
            "proposal_digest", f"verdict on proposal {verdict.proposal_id} judged other content"
        )
    if proposal.status == COMMITTED:  # V has not got our commit yet
        return (
            negotiator,
            (MergeCommit(negotiator.me, proposal.peer, verdict.proposal_id, edge_to_wire(proposal.edge)),),
            (),
        )
    if proposal.status != PROPOSING or t > proposal.deadline:
        return negotiator, (), ()
    if not verdict.accept:
        proposal = replace(proposal, status=REJECTED, verdict=verdict)
        return (
            replace(negotiator, proposals=_put(negotiator.proposals, index, proposal)),
            (),
            (_ended(proposal, verdict.reason),),
        )
    edge = _committed_edge(proposal.propose, verdict, t, keys)
    proposal = replace(proposal, status=COMMITTED, verdict=verdict, edge=edge)
    return (
        replace(negotiator, proposals=_put(negotiator.proposals, index, proposal)),
        (MergeCommit(negotiator.me, proposal.peer, verdict.proposal_id, edge_to_wire(proposal.edge)),),
        (CommitEdge(proposal.edge), _ended(proposal, verdict.reason)),
    )


# ----------------------------------------------------------------------------- verifier


def _verdict_msg(
    negotiator: Negotiator,
    propose_msg: MergePropose,
    accept: bool,
    reason: str,
    evidence: Evidence,
    t: float,
    edge_signature: bytes = b"",
) -> MergeVerdict:
    return MergeVerdict(
        sender=negotiator.me,
        addressee=propose_msg.sender,
        proposal_id=propose_msg.proposal_id,
        accept=accept,
        reason=reason,
        evidence=evidence,
        stamp=t,
        proposal_digest=proposal_digest(propose_msg),
        edge_signature=edge_signature,
    )


def _verification(
    propose_msg: MergePropose, status: str, verdict: MergeVerdict | None, t: float, params: NegotiationParams
) -> Verification:
    """The record of a proposal that reached me at ``t``, with ``verdict`` sent once if any."""
    return Verification(
        propose=propose_msg,
        status=status,
        verdict=verdict,
        sends=0 if verdict is None else 1,
        next_send=math.inf,
        edge=None,
        deadline=t + min(propose_msg.ttl_s, params.max_deadline_ahead_s),
    )


def _open_with(negotiator: Negotiator, peer: str, t: float) -> Verification | None:
    """The proposal of ``peer`` I still verify at ``t``, if any."""
    return next(
        (
            v
            for v in negotiator.verifications
            if v.propose.sender == peer and v.status == VERIFYING and t <= v.deadline
        ),
        None,
    )


def _lapsed_by_a_new_proposal(verifications: tuple, peer: str) -> tuple:
    """``peer`` proposes anew, so its proposal I accepted is over on its side (it committed
    on my verdict, or its deadline passed first, on its clock, before mine): I stop waiting
    for its commit. A late MergeCommit of it still commits; anti-entropy brings the edge."""
    return tuple(
        replace(v, status=LAPSED, next_send=math.inf)
        if v.propose.sender == peer and v.status == ACCEPTED
        else v
        for v in verifications
    )


def _on_propose(
    negotiator: Negotiator, propose_msg: MergePropose, t: float, params: NegotiationParams
) -> tuple[Negotiator, tuple, tuple]:
    index = _find(negotiator.verifications, propose_msg.sender, propose_msg.proposal_id)
    if index is not None:
        verification = negotiator.verifications[index]
        if not _same_proposal(verification.propose, propose_msg):
            return (
                negotiator,
                (
                    _verdict_msg(
                        negotiator,
                        propose_msg,
                        False,
                        f"proposal id {propose_msg.proposal_id} reused with other content",
                        NO_EVIDENCE,
                        t,
                    ),
                ),
                (),
            )
        if verification.verdict is None:
            return negotiator, (), ()
        return (
            replace(
                negotiator,
                verifications=_put(
                    negotiator.verifications, index, replace(verification, sends=verification.sends + 1)
                ),
            ),
            (verification.verdict,),
            (),
        )
    kept = sum(v.propose.sender == propose_msg.sender for v in negotiator.verifications)
    if kept >= params.max_records_per_peer:
        raise ProtocolError(
            "proposal_id",
            f"{propose_msg.sender} has {kept} proposals on record, at most {params.max_records_per_peer}",
        )
    still_open = _open_with(negotiator, propose_msg.sender, t)
    if still_open is not None:
        raise ProtocolError(
            "proposal_id",
            f"{propose_msg.sender}'s proposal {still_open.propose.proposal_id} is still open: one at a time",
        )
    try:
        proposed_edge(propose_msg, propose_msg.stamp)
    except ValueError as err:
        raise ProtocolError("T_a_b", str(err)) from None
    negotiator = replace(
        negotiator, verifications=_lapsed_by_a_new_proposal(negotiator.verifications, propose_msg.sender)
    )
    mine_then = propose_msg.a_incarnation if propose_msg.a == negotiator.me else propose_msg.b_incarnation
    if mine_then != negotiator.incarnation:  # it merges the map of a process before this one
        verdict = _verdict_msg(
            negotiator,
            propose_msg,
            False,
            f"proposal for incarnation {mine_then:x} of {negotiator.me}",
            NO_EVIDENCE,
            t,
        )
        verification = _verification(propose_msg, REJECTED, verdict, t, params)
        return replace(negotiator, verifications=negotiator.verifications + (verification,)), (verdict,), ()
    actions = ()
    mine = [
        i
        for i, proposal in enumerate(negotiator.proposals)
        if proposal.peer == propose_msg.sender and proposal.status == PROPOSING
    ]
    if mine and robot_order_key(negotiator.me) < robot_order_key(propose_msg.sender):
        verdict = _verdict_msg(
            negotiator, propose_msg, False, f"crossing proposals: {negotiator.me} proposes", NO_EVIDENCE, t
        )
        verification = _verification(propose_msg, REJECTED, verdict, t, params)
        return replace(negotiator, verifications=negotiator.verifications + (verification,)), (verdict,), ()
    proposals = negotiator.proposals
    for i in mine:
        proposal = replace(proposals[i], status=SUPERSEDED)
        proposals = _put(proposals, i, proposal)
        actions += (_ended(proposal, f"crossing proposals: {propose_msg.sender} proposes"),)
    verification = _verification(propose_msg, VERIFYING, None, t, params)
    return (
        replace(negotiator, proposals=proposals, verifications=negotiator.verifications + (verification,)),
        (),
        actions + (VerifyRequest(propose_msg),),
    )


def negotiator_verdict(
    negotiator: Negotiator,
    proposer: str,
    proposal_id: int,
    accept: bool,
    reason: str,
    evidence: MergeEvidence,
    t: float,
    params: NegotiationParams,
    keys: FleetKeys | None = None,
) -> tuple[Negotiator, tuple, tuple]:
    """The shell's answer to a VerifyRequest: ``accept`` or not, why, and our own scores of the
    proposed transform. Returns the state and the MergeVerdict to send (nothing if the
    proposal is unknown, already answered, or past its deadline); with ``keys``, an accepting
    verdict signs the edge it accepts."""
    index = _find(negotiator.verifications, proposer, proposal_id)
    if index is None or negotiator.verifications[index].status != VERIFYING:
        return negotiator, (), ()
    verification = negotiator.verifications[index]
    if t > verification.deadline:
        return (
            replace(
                negotiator,
                verifications=_put(negotiator.verifications, index, replace(verification, status=EXPIRED)),
            ),
            (),
            (),
        )
    signature = end_signature(keys, proposed_edge(verification.propose, t)) if accept and keys else b""
    verdict = _verdict_msg(
        negotiator, verification.propose, bool(accept), reason, evidence_to_wire(evidence), t, signature
    )
    verification = replace(
        verification,
        status=ACCEPTED if accept else REJECTED,
        verdict=verdict,
        sends=1,
        next_send=t + _interval(1, params) if accept else math.inf,
    )
    return (
        replace(negotiator, verifications=_put(negotiator.verifications, index, verification)),
        (verdict,),
        (),
    )


def _on_commit(
    negotiator: Negotiator, commit: MergeCommit, keys: FleetKeys | None
) -> tuple[Negotiator, tuple, tuple]:
    index = _find(negotiator.verifications, commit.sender, commit.proposal_id)
    if index is None:
        return negotiator, (), ()  # forgotten: anti-entropy brings the edge
    verification = negotiator.verifications[index]
    if verification.status == COMMITTED:
        return negotiator, (), ()
    if verification.verdict is None or not verification.verdict.accept:
        raise ProtocolError("proposal_id", f"commit of proposal {commit.proposal_id} that was not accepted")
    edge = edge_from_wire(commit.edge)
    if (
        edge.stamp > verification.deadline
        or edge.edge_id != proposed_edge(verification.propose, edge.stamp).edge_id
    ):
        raise ProtocolError("edge", f"commit of proposal {commit.proposal_id} is not the accepted proposal")
    fault = None if keys is None else edge_fault(edge, keys)
    if fault is not None:
        raise ProtocolError("edge", f"commit of proposal {commit.proposal_id}: {fault}")
    verification = replace(verification, status=COMMITTED, edge=edge, next_send=math.inf)
    return (
        replace(negotiator, verifications=_put(negotiator.verifications, index, verification)),
        (),
        (CommitEdge(edge),),
    )


# ----------------------------------------------------------------------------- entry points


def negotiator_receive(
    negotiator: Negotiator, msg, t: float, params: NegotiationParams, keys: FleetKeys | None = None
) -> tuple[Negotiator, tuple, tuple]:
    """Take a MergePropose, MergeVerdict or MergeCommit from a peer. Returns the state, the
    messages to send and the actions for the shell. ProtocolError for a message that is not
    addressed to us or contradicts the negotiation (with ``keys``: or is badly signed)."""
    if msg.addressee != negotiator.me:
        raise ProtocolError("addressee", f"{msg.addressee!r} is not this robot ({negotiator.me!r})")
    if isinstance(msg, MergePropose):
        return _on_propose(negotiator, msg, t, params)
    if isinstance(msg, MergeVerdict):
        return _on_verdict(negotiator, msg, t, keys)
    if isinstance(msg, MergeCommit):
        return _on_commit(negotiator, msg, keys)
    raise ProtocolError("t", f"{type(msg).__name__} is not a negotiation message")


def negotiator_poll(
    negotiator: Negotiator, t: float, params: NegotiationParams
) -> tuple[Negotiator, tuple, tuple]:
    """Time passes to ``t``: re-send due proposals and accepting verdicts, expire what passed
    its deadline, forget records past ``deadline + grace_s + linger_s``."""
    out, actions, proposals, verifications = [], [], [], []
    for proposal in negotiator.proposals:
        deadline = proposal.deadline
        if t > deadline + params.grace_s + params.linger_s:
            continue
        if proposal.status == PROPOSING and t > deadline:
            proposal = replace(proposal, status=EXPIRED)
            actions.append(_ended(proposal, f"no verdict from {proposal.peer} by the deadline"))
        elif proposal.status == PROPOSING and t >= proposal.next_send:
            out.append(proposal.propose)
            proposal = replace(
                proposal, sends=proposal.sends + 1, next_send=t + _interval(proposal.sends + 1, params)
            )
        proposals.append(proposal)
    for verification in negotiator.verifications:
        deadline = verification.deadline
        if t > deadline + params.grace_s + params.linger_s:
            continue
        if verification.status == VERIFYING and t > deadline:
            verification = replace(verification, status=EXPIRED)
        elif verification.status == ACCEPTED and t > deadline + params.grace_s:
            verification = replace(verification, status=LAPSED)
        elif verification.status == ACCEPTED and t >= verification.next_send:
            out.append(verification.verdict)
            verification = replace(
                verification,
                sends=verification.sends + 1,
                next_send=t + _interval(verification.sends + 1, params),
            )
        verifications.append(verification)
    return (
        replace(negotiator, proposals=tuple(proposals), verifications=tuple(verifications)),
        tuple(out),
        tuple(actions),
    )
