"""How the two ends of a meeting agree on an edge (``negotiation``: propose, verify,
commit), as it changes my state.

- An accepted search result becomes a proposal (``negotiation.propose``, a = me, b = P); a
  ``VerifyRequest`` becomes a ``verify`` job (``exchange.verify_when_here``); an accepting
  verdict also needs the new edge to close every cycle it makes in my cluster state.
- ``CommitEdge`` adds the edge to my state as the other end did: what the views use of it
  is the veto rule's (``cluster``), the same on every replica; an edge the rule vetoes at
  once is reported. A commit seeds the new member's map from its bundle and shares mine.
- A re-alignment of an edge (``recheck``: a proposal between members) is verified on the
  proposer's shared map, and its cycle check leaves out the edges it would run parallel to
  (it replaces them; cycles through other robots are checked); each end vetoes the edges it
  supersedes before it adds the new one (``superseded``).
"""

from __future__ import annotations

import math
from dataclasses import replace

from agent.core.meeting.cluster import (
    ClusterState,
    EdgeVeto,
    MergeEdge,
    MergeEvidence,
    add_edge,
    add_veto,
    closure_error,
    live_edges,
    vetoed_edges,
)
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
from agent.core.meeting.signing import signed_veto
from agent.core.meeting.step import Step
from agent.core.meeting.wire import proposed_edge
from protocol.se2 import compose


def cycle_failure(cluster: ClusterState, edge: MergeEdge, params: MeetingParams) -> str | None:
    """Why committing ``edge`` would break a cycle of ``cluster``, or None if it closes them.
    The live edges between its two ends are left out: a new edge between them re-aligns them."""
    parallel = {e for e in live_edges(cluster) if {e.a, e.b} == {edge.a, edge.b}}
    if parallel:
        cluster = replace(cluster, edges=cluster.edges - parallel)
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
    superseded_ids = superseded(step, edge)
    for old in superseded_ids:  # vetoed first: my views never hold both, so no cycle rule picks the old
        veto(step, old, edge.evidence)
    step.cluster = add_edge(step.cluster, edge)
    cycle = next((ce for ce in vetoed_edges(step.cluster) if ce.edge_id == edge.edge_id), None)
    if cycle is not None:
        step.event(
            "rejected",
            peer,
            edge.T_from(step.me),
            edge.evidence.omega,
            f"commit vetoed: {cycle.translation_m:.2f} m, {math.degrees(cycle.rotation_rad):.1f} deg "
            f"over {len(cycle.cycle)} edges",
        )
        return
    if any(p.edge is not None and p.edge.edge_id == edge.edge_id for p in step.negotiator.proposals):
        kind, also = (
            ("refined", f" supersedes {' '.join(superseded_ids)}") if superseded_ids else ("committed", "")
        )
        step.event(kind, peer, edge.T_from(step.me), edge.evidence.omega, f"edge {edge.edge_id}{also}")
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


def veto(step: Step, edge_id: str, evidence: MergeEvidence) -> None:
    """My veto of my edge ``edge_id`` (signed in a fleet) enters my cluster state."""
    edge_veto = EdgeVeto(edge_id, step.me, step.incarnation, evidence, step.t)
    if step.fleet_keys is not None:
        edge_veto = signed_veto(step.fleet_keys, edge_veto)
    step.cluster = add_veto(step.cluster, edge_veto)


def superseded(step: Step, edge: MergeEdge) -> tuple:
    """The ids of my live edges that a newly committed ``edge`` runs parallel to (the same two
    ends, mine in my incarnation) and that the views use (not the cycle rule's vetoed): a
    merge between robots already merged is a re-alignment, verified by both ends, and
    supersedes them."""
    cycle_vetoed = {ce.edge_id for ce in vetoed_edges(step.cluster)}
    return tuple(
        sorted(
            e.edge_id
            for e in live_edges(step.cluster)
            if {e.a, e.b} == {edge.a, edge.b}
            and e.edge_id != edge.edge_id
            and e.edge_id not in cycle_vetoed
            and e.incarnation_of(step.me) == step.incarnation
        )
    )


def send_proposal(step: Step, peer: str, T_a_b: tuple, evidence, peer_incarnation: int) -> None:
    """Propose the edge T_me_peer ``T_a_b`` with ``evidence`` to ``peer`` (of its map in
    ``peer_incarnation``); the MergePropose goes out now."""
    step.negotiator, _, out = propose(
        step.negotiator, step.me, peer, T_a_b, evidence, step.t, step.params.negotiation, peer_incarnation
    )
    step.outgoing.extend(out)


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
        send_proposal(step, peer, T_a_b, evidence, step.cluster.incarnation_of(peer) or 0)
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
