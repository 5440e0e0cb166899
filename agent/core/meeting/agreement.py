"""How the two ends of a meeting agree on an edge (``negotiation``: propose, verify,
commit), as it changes my state.

- An accepted search result becomes a proposal (``negotiation.propose``, a = me, b = P); a
  ``VerifyRequest`` becomes a ``verify`` job (``exchange.verify_when_here``); an accepting
  verdict also needs the new edge to close every cycle it makes in my cluster state.
- ``CommitEdge`` adds the edge to my state as the other end did: what the views use of it
  is the veto rule's (``cluster``), the same on every replica; an edge the rule vetoes at
  once is reported. A commit seeds the new member's map from its bundle and shares mine.
"""

from __future__ import annotations

import math

from agent.core.meeting.cluster import ClusterState, MergeEdge, add_edge, closure_error, vetoed_edges
from agent.core.meeting.exchange import verify_when_here
from agent.core.meeting.jobs import JobResult, MergeJob, edge_evidence
from agent.core.meeting.negotiation import (
    COMMITTED,
    CommitEdge,
    ProposalEnded,
    VerifyRequest,
    busy_with,
    negotiator_verdict,
    propose,
)
from agent.core.meeting.params import MeetingParams
from agent.core.meeting.sharing import store_member_map
from agent.core.meeting.step import Step
from agent.core.meeting.wire import proposed_edge
from protocol.se2 import compose


def cycle_failure(cluster: ClusterState, edge: MergeEdge, params: MeetingParams) -> str | None:
    """Why committing ``edge`` would break a cycle of ``cluster``, or None if it closes them."""
    closure = closure_error(cluster, edge)
    limits = params.consistency
    if closure is None or (
        closure.translation_m <= limits.max_translation_m and closure.rotation_rad <= limits.max_rotation_rad
    ):
        return None
    return (
        f"cycle does not close: {closure.translation_m:.2f} m, {math.degrees(closure.rotation_rad):.1f} deg "
        f"over {len(closure.cycle)} edges"
    )


def carry_out(step: Step, actions) -> None:
    """The negotiator's actions: verify, commit, or report a proposal that failed."""
    for action in actions:
        if isinstance(action, VerifyRequest):
            verify_when_here(step, action.propose)
        elif isinstance(action, CommitEdge):
            commit(step, action.edge)
        elif isinstance(action, ProposalEnded) and action.status != COMMITTED:
            step.event("rejected", action.peer, reason=f"proposal {action.status}: {action.reason}")


def commit(step: Step, edge: MergeEdge) -> None:
    if edge in step.cluster.edges:
        return
    peer = edge.b if edge.a == step.me else edge.a
    step.cluster = add_edge(step.cluster, edge)
    veto = next((ce for ce in vetoed_edges(step.cluster) if ce.edge_id == edge.edge_id), None)
    if veto is not None:
        step.event(
            "rejected",
            peer,
            edge.T_from(step.me),
            edge.evidence.omega,
            f"commit vetoed: {veto.translation_m:.2f} m, {math.degrees(veto.rotation_rad):.1f} deg "
            f"over {len(veto.cycle)} edges",
        )
        return
    if any(p.edge is not None and p.edge.edge_id == edge.edge_id for p in step.negotiator.proposals):
        step.event("committed", peer, edge.T_from(step.me), edge.evidence.omega, f"edge {edge.edge_id}")
    held = step.exchanges.bundles.get(peer)
    if held is not None:
        bundle = held.bundle
        store_member_map(
            step,
            peer,
            edge.incarnation_of(peer),
            bundle.map_version,
            bundle.occupancy,
            bundle.resolution,
            bundle.origin,
        )
    step.sharing.next_share_at = step.t  # share my map with the new member at once


def propose_found(step: Step, job: MergeJob, result: JobResult) -> None:
    """The result of my ``propose`` job: report the attempt and, if accepted and nothing
    stands in the way, propose the edge."""
    peer, decision = job.peer, result.decision
    if decision is None:
        step.event("rejected", peer, reason=result.reason)
        return
    evidence = edge_evidence(decision, job.strategy, job.my_geometry.resolution)
    omega = evidence.omega
    step.event("attempt", peer, decision.T_a_b, omega, result.reason)
    if not result.accepted:
        step.event("rejected", peer, decision.T_a_b, omega, result.reason)
    elif peer in step.members():
        step.event("rejected", peer, decision.T_a_b, omega, f"{peer} joined my cluster meanwhile")
    elif busy_with(step.negotiator, peer):
        step.event("rejected", peer, decision.T_a_b, omega, f"a negotiation with {peer} is in progress")
    else:
        T_a_b = tuple(float(v) for v in decision.T_a_b)
        plant = step.params.plant
        if plant.planted(step.me, peer, step.cluster):
            offset = (plant.offset_x_m, plant.offset_y_m, plant.offset_theta_rad)
            T_a_b = tuple(float(v) for v in compose(T_a_b, offset))
        step.negotiator, _, out = propose(
            step.negotiator,
            step.me,
            peer,
            T_a_b,
            evidence,
            step.t,
            step.params.negotiation,
            step.cluster.incarnation_of(peer) or 0,
        )
        step.outgoing.extend(out)
        step.event("accepted", peer, T_a_b, omega, result.reason)


def verdict(step: Step, job: MergeJob, result: JobResult) -> None:
    """The result of my ``verify`` job: my verdict on the proposal, refused if the edge would
    break a cycle of my cluster state."""
    proposal = job.proposal
    evidence = edge_evidence(result.decision, job.strategy, job.my_geometry.resolution)
    accept, reason = result.accepted, result.reason
    if step.params.plant.planted(step.me, proposal.sender, step.cluster):
        accept, reason = True, f"accepted: planted wrong on purpose (agent.meeting.plant), maps said {reason}"
    if accept:
        failure = cycle_failure(step.cluster, proposed_edge(proposal, step.t), step.params)
        if failure is not None:
            accept, reason = False, failure
    if not accept and not reason.startswith("rejected"):
        reason = f"rejected: {reason}"
    step.negotiator, out, _ = negotiator_verdict(
        step.negotiator,
        proposal.sender,
        proposal.proposal_id,
        accept,
        reason[:160],
        evidence,
        step.t,
        step.params.negotiation,
        step.fleet_keys,
    )
    step.outgoing.extend(out)
    if not out:
        reason += " (not sent: the proposal is past its deadline)"
    step.event("verified", job.peer, job.T_a_b, evidence.omega, reason)
