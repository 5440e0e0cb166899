"""Verification after the commit (agent.core.meeting.recheck): an end keeps rechecking its
committed edge on the grown maps; a right edge stays, a wrong one without a cycle is undone
by a veto that every replica honours, and its clusters split back."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from agent.core.meeting.agreement import cycle_failure
from agent.core.meeting.anchors import EdgeAnchor
from agent.core.meeting.cluster import (
    ClusterState,
    MergeEdge,
    cluster_of,
    edges_digest,
    live_edges,
    merge_states,
    undoing_vetoes,
)
from agent.core.meeting.coordinator import cluster_view, meeting_job_done, meeting_step, run_merge_job
from agent.core.meeting.params import PlantParams, RecheckParams
from agent.core.meeting.sharing import on_shared_map
from agent.core.meeting.step import Step
from protocol.peer import AnchorCorrection, MergePropose, SharedMap
from protocol.se2 import compose, inverse
from tests.agent.meeting.test_coordinator import N_SCANS, PARAMS, Pair, edge, pose_error, recording, true_T

FAST = replace(PARAMS, recheck=RecheckParams(period_s=0.5, min_new_scans=1, poll_period_s=0.1))
UNDO_ONLY = replace(FAST, recheck=replace(FAST.recheck, realign=False))  # kept or undone, never re-aligned


@pytest.fixture(scope="module")
def merged():
    """Two robots that met and merged (rightly) with rechecks on: the pair after the run."""
    pair = Pair({r: recording(r) for r in ("r1", "r2")}, params=FAST)
    pair.run()
    return pair


def _rounds(state, robot, pair, t0, n, params=FAST, sent=None):
    """``n`` recheck rounds of ``robot`` standing at its last scan: each step at a later sim
    time, with the other end's held map one version newer, its recheck job run and taken
    (what the results send goes to ``sent``, a list)."""
    scan, slam, _ = pair.rec[robot][N_SCANS - 1]
    events, jobs = [], []
    sent = [] if sent is None else sent
    for j in range(n):
        t = t0 + j
        other = next(m for m in state.sharing.member_maps)
        held = state.sharing.member_maps[other]
        maps = {**state.sharing.member_maps, other: replace(held, version=held.version + 1)}
        state = replace(state, sharing=replace(state.sharing, member_maps=maps))
        state, _, new_jobs, _ = meeting_step(
            state, t=t, slam=slam, scan=replace(scan, stamp=t), params=params
        )
        for job in (jb for jb in new_jobs if jb.kind == "recheck"):
            jobs.append(job)
            result = run_merge_job(job, params, np.random.default_rng(job.job_id))
            state, out, more = meeting_job_done(state, job, result, t, params)
            events += more
            sent += out
    return state, events, jobs


def test_a_right_edge_is_rechecked_and_stays(merged):
    s1 = merged.states["r1"]
    (edge,) = s1.cluster.edges
    s1, events, jobs = _rounds(s1, "r1", merged, N_SCANS * 0.1 + 1.0, 4)
    assert len(jobs) == 4 and all(j.T_a_b == edge.T_from("r1") for j in jobs)
    assert not [e for e in events if e.kind in ("rechecked", "undone")]
    assert live_edges(s1.cluster) == {edge} and cluster_of(s1.cluster, "r1").members == ("r1", "r2")


def _wrong(state, offset_m: float) -> tuple:
    """``state`` holding, instead of its right edge, the same merge ``offset_m`` off in x."""
    (right,) = state.cluster.edges
    T = compose(true_T("r1", "r2"), np.array([offset_m, 0.0, 0.0]))
    wrong = MergeEdge(
        "r1", "r2", tuple(T), right.evidence, right.stamp, right.verified_by, right.incarnations
    )
    return replace(state, cluster=ClusterState({wrong}, state.cluster.versions)), wrong


def test_a_wrong_edge_without_a_cycle_is_undone_and_every_replica_splits(merged):
    s1, wrong = _wrong(merged.states["r1"], 1.5)
    s1, events, jobs = _rounds(s1, "r1", merged, N_SCANS * 0.1 + 1.0, 3)
    kinds = [e.kind for e in events]
    assert kinds == ["rechecked", "undone"], [(e.kind, e.reason) for e in events]
    assert len(jobs) == 2  # nothing left to recheck once undone
    (veto,) = undoing_vetoes(s1.cluster)
    assert veto.edge_id == wrong.edge_id and veto.by == "r1" and veto.evidence.omega == events[-1].omega
    assert "contradictions" in events[-1].reason or "acceptance index" in events[-1].reason
    assert cluster_of(s1.cluster, "r1").members == ("r1",) and live_edges(s1.cluster) == frozenset()
    # r2 and any third robot that holds the edge take the veto by the join and split too
    s2, _ = _wrong(merged.states["r2"], 1.5)
    assert cluster_of(s2.cluster, "r2").members == ("r1", "r2")
    joined = merge_states(s2.cluster, s1.cluster)
    assert cluster_of(joined, "r2").members == ("r2",) and edges_digest(joined) == edges_digest(s1.cluster)


@pytest.mark.parametrize(
    "offset, undone",
    [((0.2, 0.0, 0.0), True), ((0.0, 0.5, 0.0), True), ((0.0, 0.0, 0.0524), True), ((0.1, 0.0, 0.0), False)],
)
def test_a_merge_as_far_off_as_the_false_merge_bound_is_undone_and_a_closer_one_kept(merged, offset, undone):
    """The bound of a false merge is 0.25 m or 3 deg: a transform 0.2 m or 3 deg off the truth
    is undone on these maps, 0.1 m off is kept (rechecks that only keep or undo)."""
    s1 = merged.states["r1"]
    (right,) = s1.cluster.edges
    T = compose(true_T("r1", "r2"), np.array(offset))
    off = MergeEdge("r1", "r2", tuple(T), right.evidence, right.stamp, right.verified_by, right.incarnations)
    s1 = replace(s1, cluster=ClusterState({off}, s1.cluster.versions))
    s1, events, _ = _rounds(s1, "r1", merged, N_SCANS * 0.1 + 1.0, 3, UNDO_ONLY)
    assert ([e.kind for e in events] == ["rechecked", "undone"]) is undone, [
        (e.kind, e.reason) for e in events
    ]
    assert (live_edges(s1.cluster) == frozenset()) is undone


def test_one_disagreeing_recheck_in_a_row_is_not_enough(merged):
    """A disagreement followed by an agreement resets the count: no undo."""
    s1, wrong = _wrong(merged.states["r1"], 1.5)
    s1, events, _ = _rounds(s1, "r1", merged, N_SCANS * 0.1 + 1.0, 1)
    assert [e.kind for e in events] == ["rechecked"]
    (edge,) = merged.states["r1"].cluster.edges  # the right edge comes back under the same id
    right = replace(s1, cluster=ClusterState({edge}, s1.cluster.versions))
    right = replace(
        right, rechecks=replace(right.rechecks, last={edge.edge_id: s1.rechecks.last[wrong.edge_id]})
    )
    right, events, _ = _rounds(right, "r1", merged, N_SCANS * 0.1 + 2.0, 2)
    assert not events and right.rechecks.last[edge.edge_id].failures == 0


def test_rechecks_can_be_switched_off(merged):
    off = replace(FAST, recheck=replace(FAST.recheck, enabled=False))
    s1, wrong = _wrong(merged.states["r1"], 1.5)
    scan, slam, _ = merged.rec["r1"][N_SCANS - 1]
    _, _, jobs, _ = meeting_step(s1, t=wrong.stamp + 5.0, slam=slam, scan=scan, params=off)
    assert not [j for j in jobs if j.kind == "recheck"]


def test_the_merge_of_the_run_was_rechecked_without_a_disagreement(merged):
    kinds = [j.kind for j in merged.jobs]
    assert "recheck" in kinds
    assert not [e for _, e in merged.events if e.kind in ("rechecked", "undone")]


def test_a_plant_names_two_robots_and_stops_once_the_pair_holds_an_edge(merged):
    with pytest.raises(ValueError, match="PlantParams.pair"):
        PlantParams(pair="r1")
    plant = PlantParams(pair="r2:r1")
    assert plant.planted("r1", "r2", ClusterState()) and not plant.planted("r1", "r3", ClusterState())
    assert not plant.planted("r1", "r2", merged.states["r1"].cluster)  # merged already: real again
    assert not PlantParams().planted("r1", "r2", ClusterState())


def _off(state, offset) -> tuple:
    """``state`` holding, instead of its right edge, the same merge ``offset`` (x m, y m,
    theta rad) off: as if its maps had moved under it since the commit."""
    (right,) = state.cluster.edges
    T = compose(true_T("r1", "r2"), np.array(offset))
    off = MergeEdge("r1", "r2", tuple(T), right.evidence, right.stamp, right.verified_by, right.incarnations)
    return replace(state, cluster=ClusterState({off}, state.cluster.versions)), off


@pytest.mark.parametrize("offset", [(0.15, 0.0, 0.0), (0.1, -0.1, 0.0), (0.0, 0.0, 0.02)])
def test_an_edge_its_maps_moved_under_is_re_aligned_not_undone(merged, offset):
    """An edge 0.14-0.15 m or 1 deg off its maps (the undo alone undoes 0.2 m): a recheck
    that re-aligns proposes the transform near the edge that fits its maps, to the other end,
    and counts no disagreement."""
    s1, off = _off(merged.states["r1"], offset)
    sent = []
    s1, events, _ = _rounds(s1, "r1", merged, N_SCANS * 0.1 + 1.0, 1, sent=sent)
    assert [e.kind for e in events] == ["realign"], [(e.kind, e.reason) for e in events]
    assert off.edge_id in events[0].reason and s1.rechecks.last[off.edge_id].failures == 0
    (proposal,) = [m for m in sent if isinstance(m, MergePropose)]
    assert proposal.addressee == "r2" and tuple(proposal.T_a_b) == events[0].T_a_b
    (right,) = merged.states["r1"].cluster.edges  # where these maps put r2's (0.02 m, 0.5 deg off the truth)
    metres, degrees = pose_error(right.T_a_b, proposal.T_a_b)
    assert metres < 0.05 and degrees < 0.5, (metres, degrees)
    assert live_edges(s1.cluster) == {off}  # nothing changes before the other end agrees


def test_a_re_alignment_is_verified_by_the_other_end_and_supersedes_the_edge_everywhere(merged):
    """The whole protocol: both ends hold an edge 0.15 m off their maps; a recheck re-aligns
    it, the other end verifies on the proposer's shared map, both commit the new edge and veto
    the old in the same step, and their states agree (one live edge, where the maps put it)."""
    pair = Pair(merged.rec, params=FAST)
    pair.states = {r: _off(merged.states[r], (0.15, 0.0, 0.0))[0] for r in pair.states}
    (off,) = pair.states["r1"].cluster.edges
    t0 = N_SCANS * 0.1 + 1.0
    for j in range(60):
        pair.step(N_SCANS, stamp=round(t0 + 0.1 * j, 6))
    assert "refined" in pair.kinds("r1") + pair.kinds("r2"), pair.events
    assert "undone" not in pair.kinds("r1") + pair.kinds("r2")
    s1, s2 = pair.states["r1"].cluster, pair.states["r2"].cluster
    assert edges_digest(s1) == edges_digest(s2)
    (new,) = live_edges(s1)
    assert new.edge_id != off.edge_id and live_edges(s2) == {new}
    assert {v.by for v in s1.vetoes if v.edge_id == off.edge_id} == {"r1", "r2"}
    (right,) = merged.states["r1"].cluster.edges
    metres, degrees = pose_error(right.T_a_b, new.T_a_b)
    assert metres < 0.05 and degrees < 0.5, (metres, degrees)
    assert cluster_of(s1, "r1").members == ("r1", "r2") == cluster_of(s2, "r2").members
    refined = [e.reason.split() for _, e in pair.events if e.kind == "refined"]  # a chain from off to new
    assert refined[0][3] == off.edge_id and refined[-1][1] == new.edge_id
    assert all(later[3] == earlier[1] for earlier, later in zip(refined, refined[1:], strict=False))


def test_an_edge_farther_off_than_a_re_alignment_reaches_is_undone_not_re_aligned(merged):
    """0.4 m off, with re-alignments of at most 0.25 m: a transform near it that fits would
    move the other map's walls farther, another merge, not this one re-aligned; the edge is
    undone (no re-alignment beyond the bound keeps a disagreeing recheck from counting)."""
    near = replace(FAST, recheck=replace(FAST.recheck, refine=replace(FAST.recheck.refine, max_shift_m=0.25)))
    s1, off = _off(merged.states["r1"], (0.4, 0.0, 0.0))
    s1, events, _ = _rounds(s1, "r1", merged, N_SCANS * 0.1 + 1.0, 3, near)
    assert [e.kind for e in events] == ["rechecked", "undone"], [(e.kind, e.reason) for e in events]


def test_the_verifier_s_cycle_check_leaves_out_the_edges_a_new_one_runs_parallel_to():
    """A re-alignment 0.4 m from the edge it replaces closes no cycle with it; a cycle
    through a third robot is still checked."""
    old = edge("r1", "r2", (1.0, 0.0, 0.0))
    parallel = edge("r1", "r2", (1.4, 0.0, 0.0), stamp=2.0)
    cluster = merge_states(ClusterState({old}), ClusterState())
    assert cycle_failure(cluster, parallel, PARAMS) is None
    via_r3 = ClusterState({old, edge("r2", "r3", (1.0, 0.0, 0.0)), edge("r1", "r3", (2.0, 0.0, 0.0))})
    assert "cycle does not close" in cycle_failure(via_r3, parallel, PARAMS)


def test_an_edge_its_other_map_jumped_under_follows_the_jump_by_its_anchors(merged):
    """The other end's SLAM moved its nodes in the overlap 0.4 m at once since the edge was
    anchored (a loop closed): with re-alignments of at most 0.25 m the edge would be undone
    (the test above); its anchors carry it to where the maps are now, and the recheck
    re-aligns it there instead, near the right transform, counting no disagreement."""
    near = replace(FAST, recheck=replace(FAST.recheck, refine=replace(FAST.recheck.refine, max_shift_m=0.25)))
    offset = np.array([0.4, 0.0, 0.0])
    s1, off = _off(merged.states["r1"], tuple(offset))
    held = s1.sharing.member_maps["r2"]
    _, slam, _ = merged.rec["r1"][N_SCANS - 1]
    mine = np.arange(len(slam.drawn))
    theirs = np.arange(len(held.node_poses))
    then = np.array([compose(inverse(offset), p) for p in held.node_poses])  # D_r2 = offset
    anchor = EdgeAnchor(mine, np.asarray(slam.drawn, float), theirs, then)
    s1 = replace(s1, rechecks=replace(s1.rechecks, anchors={off.edge_id: anchor}))
    sent = []
    s1, events, jobs = _rounds(s1, "r1", merged, N_SCANS * 0.1 + 1.0, 1, near, sent=sent)
    assert [e.kind for e in events] == ["realign"], [(e.kind, e.reason) for e in events]
    assert s1.rechecks.last[off.edge_id].failures == 0
    metres, degrees = pose_error(compose(off.T_from("r1"), inverse(offset)), jobs[0].T_centre_a_b)
    assert metres < 1e-9 and degrees < 1e-9  # the anchors undo the jump exactly
    (proposal,) = [m for m in sent if isinstance(m, MergePropose)]
    (right,) = merged.states["r1"].cluster.edges
    metres, degrees = pose_error(right.T_a_b, proposal.T_a_b)
    assert metres < 0.05 and degrees < 0.5, (metres, degrees)


def test_new_edges_are_anchored_on_the_nodes_in_the_overlap_and_unmoved_anchors_change_nothing(merged):
    """Once the other end's shared map (with its node poses) is held, a recheck's look anchors
    the edge; while neither SLAM moved its nodes the search is centred on the edge itself."""
    s1 = merged.states["r1"]
    (edge_,) = s1.cluster.edges
    assert len(s1.sharing.member_maps["r2"].node_poses) > 0
    s1, _, jobs = _rounds(s1, "r1", merged, N_SCANS * 0.1 + 1.0, 1)
    anchor = s1.rechecks.anchors[edge_.edge_id]
    assert len(anchor.my_nodes) > 0 and len(anchor.other_nodes) > 0
    metres, degrees = pose_error(edge_.T_from("r1"), jobs[0].T_centre_a_b)
    assert metres < 1e-9 and degrees < 1e-9


def _with_member_corrections(state, member: str, corrections: dict):
    """``state`` holding the next version of ``member``'s map, shared with ``corrections``."""
    held = state.sharing.member_maps[member]
    newer = replace(held, version=held.version + 1, corrections=corrections)
    return replace(state, sharing=replace(state.sharing, member_maps={member: newer}))


def test_my_end_notes_its_correction_and_a_members_correction_carries_its_map_in_my_view(merged):
    """My SLAM moved my anchor nodes by D1 since the edge was anchored: the next recheck look
    notes D1 as my correction (what my shares and status carry). r2's map, shared with its own
    correction D2, is placed in my view at D1 T_1_2 D2^-1, not at the committed edge; with
    ``follow_anchors`` off, at the committed edge."""
    s1 = merged.states["r1"]
    (e,) = s1.cluster.edges
    _, slam, _ = merged.rec["r1"][N_SCANS - 1]
    D1, D2 = np.array([0.3, -0.2, 0.01]), (-0.15, 0.1, -0.02)
    anchor = s1.rechecks.anchors[e.edge_id]
    then = np.array([compose(inverse(D1), p) for p in np.asarray(slam.drawn)[anchor.my_nodes]])
    moved = replace(anchor, my_then=then)
    s1 = replace(s1, rechecks=replace(s1.rechecks, anchors={e.edge_id: moved}))
    s1, _, _ = _rounds(s1, "r1", merged, N_SCANS * 0.1 + 1.0, 1)
    metres, degrees = pose_error(D1, s1.rechecks.corrections[e.edge_id])
    assert metres < 1e-9 and degrees < 1e-9
    s1 = _with_member_corrections(s1, "r2", {e.edge_id: D2})
    scan, _, _ = merged.rec["r1"][N_SCANS - 1]
    for params, expected in (
        (FAST, compose(compose(D1, e.T_from("r1")), inverse(D2))),
        (replace(FAST, recheck=replace(FAST.recheck, follow_anchors=False)), e.T_from("r1")),
    ):
        state, _, _, _ = meeting_step(s1, t=N_SCANS * 0.1 + 2.0, slam=slam, scan=scan, params=params)
        metres, degrees = pose_error(expected, state.sharing.T_me["r2"])
        assert metres < 1e-9 and degrees < 1e-9
        assert state.sharing.layer.key[0][2] == state.sharing.T_me["r2"]  # the fused map's placement
    # r2's view of itself in the cluster frame (r1's) likewise: its status's T_frame_robot
    s2 = _with_member_corrections(merged.states["r2"], "r1", {e.edge_id: D1})
    scan2, slam2, _ = merged.rec["r2"][N_SCANS - 1]
    s2, _, _, _ = meeting_step(s2, t=N_SCANS * 0.1 + 2.0, slam=slam2, scan=scan2, params=FAST)
    D_r2 = s2.rechecks.corrections.get(e.edge_id, (0.0, 0.0, 0.0))
    metres, degrees = pose_error(
        compose(compose(D1, e.T_a_b), inverse(D_r2)), cluster_view(s2, "r2").T_frame_me
    )
    assert metres < 1e-9 and degrees < 1e-9


def test_a_members_correction_beyond_the_bounds_is_refused_and_counted(merged):
    """A shared map whose correction would move its map 3 m (bound 2 m) or turn it 15 deg
    (bound 10): that correction is left out, the rejection names the edge; the map and its
    other corrections are kept."""
    s1 = merged.states["r1"]
    (e,) = s1.cluster.edges
    held = s1.sharing.member_maps["r2"]
    ok_id, far_id, turned_id = e.edge_id, "00000000000000aa", "00000000000000bb"
    shared = SharedMap(
        sender="r2",
        addressee="r1",
        stamp=N_SCANS * 0.1 + 1.0,
        version=held.version + 1,
        resolution=held.geometry.resolution,
        origin=(held.geometry.origin_x, held.geometry.origin_y),
        occupancy=held.occupancy,
        incarnation=held.incarnation,
        node_poses=held.node_poses,
        corrections=(
            AnchorCorrection(ok_id, (0.1, 0.0, 0.0)),
            AnchorCorrection(far_id, (3.0, 0.0, 0.0)),
            AnchorCorrection(turned_id, (0.0, 0.0, np.radians(15.0))),
        ),
    )
    step = Step(s1, N_SCANS * 0.1 + 1.0, None, FAST)
    on_shared_map(step, "r2", shared)
    state = step.frozen()
    assert state.sharing.member_maps["r2"].version == held.version + 1
    assert state.sharing.member_maps["r2"].corrections == {ok_id: (0.1, 0.0, 0.0)}
    assert state.bad_messages == s1.bad_messages + 2
    assert turned_id in state.last_bad and "15.0 deg" in state.last_bad
