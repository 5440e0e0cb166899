"""Verification after the commit (the thesis's undo): each end of a committed edge keeps
checking it as the other end's map grows.

A wrong merge between two maps that close no cycle cannot be caught by the cycle rule
(``cluster``), so each end ``me`` of a live edge rechecks it: when the other end's shared map
(``sharing``) has grown by ``min_new_scans`` scan nodes and ``period_s`` has passed since
the last recheck, a ``recheck`` job judges the edge's transform on my current map and that
map, with the same verdict the verifier used before the commit (``jobs``). A recheck
*disagrees* when, on at least the verdict's least overlap, the acceptance index falls below
the verdict's bound or the wall contradictions rise above it: the two maps, grown, no longer
agree along the edge. After ``failures_to_veto`` disagreeing rechecks in a row (each on a
later map of the other end), I undo the edge: an ``EdgeVeto`` with the recheck's evidence
enters my cluster state, spreads with it (anti-entropy, bundles), and every view that holds
it leaves the edge out, so the clusters it joined split back. A recheck that agrees resets
the count. The sufficiency tests of the verdict (shared wall, constraint) say whether a
merge may be made, not whether one made disagrees, so they do not undo.

Only an end can undo an edge, in the incarnation the edge joins (``EdgeVeto.undoes``): it
holds the map the edge was verified on.

An edge follows its maps (``realign``). A map is drawn at its SLAM's latest solution, so a
loop closed after the commit moves the overlap under a transform fixed at the commit. So a
recheck also searches the best transform near the edge's (``align.strategies.refined``, a
gate of 0.6 m and 6 degrees) on the same two maps; when that re-alignment is accepted by the
verdict, moves the other map's walls more than ``refine.min_shift_m`` (3 cm) and at most
``refine.max_shift_m`` (0.6 m) and fits better than the stored transform, I propose it to
the other end (the merge negotiation, as a merge), which verifies it on its own maps; each
end, as it commits the new edge, vetoes the edge it runs parallel to in the same step
(``agreement.superseded``; the proposer reports 'refined'), so no view of an end holds both. A
recheck whose re-alignment the verdict accepts within that bound never counts as
disagreeing: the maps still agree, only nearby. A re-alignment moves b's walls less far than
the global search's distinct solutions lie apart (farther is another merge, which must pass
a whole search and its margin), and the other end must verify it: a wrong merge is still
undone by the end whose maps refuse it.

An edge is anchored to its maps' nodes (``anchored``, ``agent.core.meeting.anchors``): as
soon as I hold the other end's map with its node poses after the commit, I note both ends'
nodes in the overlap and their poses then; a recheck centres the re-alignment's search where
those nodes' moves since carry the edge (its reach is counted from there), so a loop closure
that moved a map farther than the reach at once is followed, not undone. A wrong edge gains
nothing: the anchors move it only as far as the maps' own SLAM moved, and the verdicts judge
the re-alignment as before.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from agent.core.align.strategies import MergeDecision, VerdictParams
from agent.core.meeting.agreement import send_proposal, veto
from agent.core.meeting.anchors import anchor_edge, anchored, my_corrections
from agent.core.meeting.cluster import MergeEdge, live_edges, vetoed_edges
from agent.core.meeting.jobs import RECHECK, JobResult, MergeJob, edge_evidence, new_job, strategy_params
from agent.core.meeting.negotiation import busy_with
from agent.core.meeting.step import Group, Step


@dataclass(frozen=True)
class EdgeCheck:
    """The last recheck of one edge: the other end's map ``version`` it used, its sim time
    ``t`` (s) and the disagreeing rechecks in a row up to it."""

    version: int
    t: float
    failures: int


@dataclass(frozen=True, eq=False)
class Rechecks(Group):
    """My rechecks: the last per edge id, the one in flight (job id -> (edge id, version))."""

    last: dict = field(default_factory=dict)  # edge id -> EdgeCheck
    in_flight: dict = field(default_factory=dict)  # job id -> (edge id, the other end's version)
    anchors: dict = field(default_factory=dict)  # edge id -> EdgeAnchor (``anchors``)
    # edge id -> my end's correction D of it at my map now (``anchors.my_corrections``)
    corrections: dict = field(default_factory=dict)
    next_look_at: float = -math.inf  # s
    done: int = 0  # rechecks whose result came back


def _my_edges(step: Step):
    """(edge, the other end, its MemberMap) of each live edge of mine, not vetoed, of my
    incarnation, whose other end's map I hold in the edge's incarnation (edge id order)."""
    me, cluster = step.me, step.cluster
    vetoed = {ce.edge_id for ce in vetoed_edges(cluster)}
    for e in sorted(live_edges(cluster), key=lambda e: e.edge_id):
        if me not in (e.a, e.b) or e.edge_id in vetoed or e.incarnation_of(me) != step.incarnation:
            continue
        other = e.b if me == e.a else e.a
        member_map = step.sharing.member_maps.get(other)
        if member_map is not None and member_map.incarnation == e.incarnation_of(other):
            yield e, other, member_map


def anchor_edges(step: Step) -> None:
    """Anchor each edge of mine not anchored yet once I hold its other end's map with node
    poses (the first share after the commit; a bundle's map has none); forget the anchors of
    edges no longer mine to recheck; note my end's correction of each at my map now."""
    if not (step.params.recheck.enabled and step.params.recheck.anchored):
        return
    rechecks, mine = step.rechecks, {}
    for e, _, member_map in _my_edges(step):
        anchor = rechecks.anchors.get(e.edge_id)
        if anchor is None and len(member_map.node_poses) > 0:
            anchor = anchor_edge(
                e.T_from(step.me), step.slam.drawn, member_map.node_poses, step.params.recheck.anchor_radius_m
            )
        if anchor is not None:
            mine[e.edge_id] = anchor
    rechecks.anchors = mine
    rechecks.corrections = my_corrections(mine, step.slam.drawn) if mine else {}


def _due(step: Step):
    """(edge, the other end, its MemberMap) of the live edge most overdue for a recheck, or None."""
    params = step.params.recheck
    best = None
    for e, other, member_map in _my_edges(step):
        last = step.rechecks.last.get(e.edge_id)
        since = e.stamp if last is None else last.t
        if step.t - since < params.period_s:
            continue
        if last is not None and member_map.version < last.version + params.min_new_scans:
            continue
        if best is None or since < best[0]:
            best = (since, e, other, member_map)
    return None if best is None else best[1:]


def issue_recheck(step: Step) -> None:
    """A recheck job for the most overdue edge, if one is due and none is in flight (one at a
    time: a recheck costs one verification); new edges anchored first (``anchor_edges``)."""
    rechecks, params = step.rechecks, step.params.recheck
    if not params.enabled or rechecks.in_flight or step.t < rechecks.next_look_at:
        return
    rechecks.next_look_at = step.t + params.poll_period_s
    anchor_edges(step)
    due = _due(step)
    if due is None:
        return
    e, other, member_map = due
    T_me_other = e.T_from(step.me)
    anchor = rechecks.anchors.get(e.edge_id)
    job_id = new_job(
        step,
        RECHECK,
        other,
        (member_map.occupancy, member_map.geometry),
        T_a_b=T_me_other,
        T_centre_a_b=None
        if anchor is None
        else anchored(T_me_other, anchor, step.slam.drawn, member_map.node_poses),
    )
    rechecks.in_flight = {job_id: (e.edge_id, member_map.version)}


def disagrees(decision: MergeDecision, verdict: VerdictParams) -> bool:
    """Whether the maps, judged on the verdict's least overlap, disagree along the transform:
    acceptance index below the verdict's bound or wall contradictions above it."""
    e = decision.evidence
    if not e.overlap_m2 >= verdict.min_overlap_m2:
        return False  # too little in common to judge
    return e.acceptance_index < verdict.min_acceptance_index or (
        e.wall_contradiction_rate > verdict.max_wall_contradiction_rate
    )


def recheck_done(step: Step, job: MergeJob, result: JobResult) -> None:
    """Take a recheck's result (without a decision the maps could not be judged: nothing
    counts)."""
    decision = result.decision
    verdict = strategy_params(job.strategy, step.params).verdict
    evidence = edge_evidence(decision, job.strategy, job.my_geometry.resolution)
    edge_id, version = step.rechecks.in_flight.pop(job.job_id, (None, None))
    step.rechecks.done += 1
    edge = next((e for e in live_edges(step.cluster) if e.edge_id == edge_id), None)
    if edge is None:
        return  # undone, retired or never mine meanwhile
    last = step.rechecks.last.get(edge_id)
    failures = last.failures if last is not None else 0
    refinement = result.refinement
    holds_nearby = refinement is not None and refinement.holds(step.params.recheck.refine)
    if decision is not None:
        failures = failures + 1 if disagrees(decision, verdict) and not holds_nearby else 0
    step.rechecks.last[edge_id] = EdgeCheck(version, step.t, failures)
    if (
        decision is not None
        and refinement is not None
        and refinement.better_than(decision, step.params.recheck.refine)
    ):
        _propose_realignment(step, edge, job, refinement)
    if decision is None or failures == 0:
        return
    reason = f"edge {edge_id} recheck {failures}/{step.params.recheck.failures_to_veto}: {decision.reason}"
    if failures < step.params.recheck.failures_to_veto:
        step.event("rechecked", job.peer, job.T_a_b, evidence.omega, reason)
        return
    veto(step, edge_id, evidence)
    step.event("undone", job.peer, job.T_a_b, evidence.omega, reason)


def _propose_realignment(step: Step, edge: MergeEdge, job: MergeJob, refinement) -> None:
    """Propose the re-alignment of ``edge`` to its other end (not while we negotiate)."""
    peer = job.peer
    if busy_with(step.negotiator, peer):
        return
    evidence = edge_evidence(refinement.decision, job.strategy, job.my_geometry.resolution)
    T_a_b = tuple(float(v) for v in refinement.decision.T_a_b)
    send_proposal(step, peer, T_a_b, evidence, edge.incarnation_of(peer))
    step.event(
        "realign",
        peer,
        T_a_b,
        evidence.omega,
        f"edge {edge.edge_id} re-aligned, b's walls moved {refinement.shift_m:.3f} m "
        f"({refinement.reach_m:.3f} m from its anchored transform)",
    )
