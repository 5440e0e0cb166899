"""Cluster-state CRDT: merge laws, replica convergence, transitivity, cycle consistency."""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
from dataclasses import replace
from functools import reduce
from pathlib import Path

import msgpack
import numpy as np
import pytest
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

from agent.core.meeting.cluster import (
    ClusterState,
    EdgeVeto,
    MapVersion,
    MergeEdge,
    MergeEvidence,
    add_edge,
    add_veto,
    anchored_transforms_from,
    bucket_digests,
    closure_error,
    cluster_of,
    clusters,
    cycle_errors,
    differing_buckets,
    digest,
    edge_ids,
    edges_digest,
    evidence_order,
    merge_states,
    missing_edges,
    note_map_version,
    retired_edges,
    robot_order_key,
    state_digest,
    state_in_buckets,
    sync_bucket,
    transforms,
    transforms_from,
    undoing_vetoes,
    vetoed_edges,
)
from agent.core.meeting.wire import edge_from_wire, edge_to_wire, state_to_wire
from protocol import codec
from protocol.peer import ClusterSync, Edge
from protocol.schema import decode_fields, encode_fields
from protocol.se2 import between, compose, inverse, wrap
from tests.harness.cluster_states import EVIDENCE, ROBOTS, edge, edges_st, states_st, transforms_st, veto

REPO = Path(__file__).resolve().parents[3]
states_st = states_st()


# ----------------------------------------------------------------------------- merge laws


# drawing a state builds its edges (canonical form, id hash): slow on a loaded machine
DRAWS_STATES = settings(suppress_health_check=[HealthCheck.too_slow])


@DRAWS_STATES
@given(states_st, states_st)
def test_merge_is_commutative(s1, s2):
    assert merge_states(s1, s2) == merge_states(s2, s1)


@DRAWS_STATES
@given(states_st, states_st, states_st)
def test_merge_is_associative(s1, s2, s3):
    assert merge_states(merge_states(s1, s2), s3) == merge_states(s1, merge_states(s2, s3))


@DRAWS_STATES
@given(states_st, states_st)
def test_merge_is_idempotent_and_absorbs_what_it_knows(s1, s2):
    assert merge_states(s1, s1) == s1
    joined = merge_states(s1, s2)
    assert merge_states(joined, s1) == joined
    assert joined.edges == s1.edges | s2.edges


def test_newest_version_wins_ties_by_digest():
    s = note_map_version(ClusterState(), "r1", 3, "bb")
    assert note_map_version(s, "r1", 2, "zz").version_of("r1") == MapVersion(3, "bb")
    assert note_map_version(s, "r1", 4, "aa").version_of("r1") == MapVersion(4, "aa")
    assert note_map_version(s, "r1", 3, "cc").version_of("r1") == MapVersion(3, "cc")
    assert note_map_version(note_map_version(ClusterState(), "r1", 3, "cc"), "r1", 3, "bb").version_of(
        "r1"
    ) == MapVersion(3, "cc")
    assert s.version_of("r2") is None


# ----------------------------------------------------------------------------- replicas converge


@st.composite
def events_st(draw):
    """Edges and map versions, and vetoes of some of the edges by one of their ends."""
    events = draw(
        st.lists(
            st.one_of(
                edges_st(),
                st.tuples(st.sampled_from(ROBOTS), st.integers(0, 4), st.sampled_from(["aa", "bb"])),
            ),
            min_size=1,
            max_size=12,
        )
    )
    for e in [ev for ev in events if isinstance(ev, MergeEdge)]:
        if draw(st.booleans()):
            by = draw(st.sampled_from([e.a, e.b]))
            events.append(veto(e.edge_id, by, e.incarnation_of(by), stamp=draw(st.floats(0.0, 100.0))))
    return events


def apply(state, event):
    if isinstance(event, MergeEdge):
        return add_edge(state, event)
    if isinstance(event, EdgeVeto):
        return add_veto(state, event)
    return note_map_version(state, *event)


def reverse_statement(e: MergeEdge) -> MergeEdge:
    """The same merge as robot b states it: (b, a, T_b_a)."""
    return MergeEdge(
        a=e.b,
        b=e.a,
        T_a_b=tuple(inverse(e.T_a_b)),
        evidence=e.evidence,
        stamp=e.stamp,
        verified_by=e.verified_by,
        incarnations=e.incarnations[::-1],
    )


def over_the_wire(e: MergeEdge) -> MergeEdge:
    """``e`` as a peer receives it (the protocol carries edges verified by their two ends)."""
    raw = msgpack.unpackb(msgpack.packb(encode_fields(edge_to_wire(e))), raw=False)
    return edge_from_wire(decode_fields(Edge, raw, "edge"))


def view(state):
    views = {
        r: (cluster_of(state, r), transforms(state, r), digest(state, cluster_of(state, r))) for r in ROBOTS
    }
    return views, vetoed_edges(state), undoing_vetoes(state), edges_digest(state)


@given(events_st(), st.randoms(use_true_random=False))
def test_replicas_with_the_same_events_in_any_order_agree(events, rnd):
    one_by_one = reduce(apply, events, ClusterState())
    # Another replica: events shuffled, some repeated (retries), edges arriving over the wire
    # or restated from the other end, gossiped as partial states merged in a random tree.
    shuffled = events + rnd.sample(events, k=len(events) // 2)
    rnd.shuffle(shuffled)
    pieces = []
    for ev in shuffled:
        if isinstance(ev, MergeEdge):
            ev = rnd.choice(
                [ev, reverse_statement(ev)] + ([over_the_wire(ev)] if ev.verified_by == {ev.a, ev.b} else [])
            )
        pieces.append(apply(ClusterState(), ev))
    while len(pieces) > 1:
        i = rnd.randrange(len(pieces) - 1)
        pieces[i : i + 2] = [merge_states(pieces[i], pieces[i + 1])]
    assert pieces[0] == one_by_one
    assert view(pieces[0]) == view(one_by_one)
    assert state_digest(pieces[0]) == state_digest(one_by_one)


def test_views_do_not_depend_on_the_process_hash_seed():
    """Set iteration order changes with PYTHONHASHSEED; nothing derived may follow it."""
    script = (
        "import json, sys\n"
        "from agent.core.meeting.cluster import *\n"
        "from agent.core.meeting.wire import state_from_wire\n"
        "from protocol import codec\n"
        "sync = codec.decode(bytes.fromhex(sys.stdin.read()))\n"
        "s, _ = state_from_wire(sync.edges, sync.versions, sync.vetoes)\n"
        "out = {r: [list(cluster_of(s, r).members), transforms(s, r), digest(s, cluster_of(s, r))]"
        " for r in ['r1', 'r4', 'r10']}\n"
        "out['errors'] = [[c.edge_id, list(c.cycle), c.translation_m] for c in cycle_errors(s)]\n"
        "out['vetoed'] = [[c.edge_id, list(c.cycle), c.translation_m] for c in vetoed_edges(s)]\n"
        "out['state'] = state_digest(s)\n"
        "print(json.dumps(out))\n"
    )
    rng = np.random.default_rng(11)
    state = ClusterState()
    for _ in range(14):  # parallel edges, cycles and two clusters among 7 robots
        a, b = rng.choice(ROBOTS, 2, replace=False)
        state = add_edge(state, edge(a, b, rng.uniform(-5, 5, 3), stamp=float(rng.uniform(0, 100))))
    state = note_map_version(state, "r4", 7, "d4")
    wire = codec.encode(ClusterSync("r1", "r2", 1.0, *state_to_wire(state))).hex()
    outputs = set()
    for seed in ("0", "1", "4242"):
        env = dict(os.environ, PYTHONHASHSEED=seed, PYTHONPATH=str(REPO))
        run = subprocess.run(
            [sys.executable, "-c", script],
            input=wire,
            capture_output=True,
            text=True,
            env=env,
            timeout=60,
            check=True,
        )
        outputs.add(run.stdout)
    assert len(outputs) == 1
    assert len(json.loads(outputs.pop())["vetoed"]) > 0


# ----------------------------------------------------------------------------- edges


def test_robot_order_is_natural():
    ordered = sorted(["r10", "r2", "r1", "r11", "a3", "r01"], key=robot_order_key)
    assert ordered == ["a3", "r01", "r1", "r2", "r10", "r11"]


@given(transforms_st, st.sampled_from([("r1", "r2"), ("r10", "r2"), ("r3", "r11")]))
@example((3.0, -4.0, math.pi), ("r1", "r2"))
@example((3.0, -4.0, -math.pi), ("r10", "r2"))
@example((0.0, 0.0, math.pi - 1e-7), ("r1", "r2"))
def test_reverse_statement_is_the_same_edge(T, ends):
    a, b = ends
    e = edge(a, b, T)
    assert robot_order_key(e.a) < robot_order_key(e.b)
    again = reverse_statement(e)
    assert again == e and again.edge_id == e.edge_id
    # Stated from the other end with an unsnapped transform: the same merge within the grid
    # (1 um, and a ~0.75 urad heading step times a lever arm of at most 71 m).
    other = edge(b, a, inverse(T))
    T_a_b = other.T_from(a)
    assert np.allclose(T_a_b[:2], T[:2], atol=1e-6 + 71 * 0.8e-6)
    assert abs(wrap(T_a_b[2] - T[2])) < 2e-6


def test_same_merge_twice_is_one_edge_and_content_changes_the_id():
    e = edge("r1", "r2", (1.0, 2.0, 0.3))
    twice = add_edge(add_edge(ClusterState(), e), edge("r1", "r2", (1.0, 2.0, 0.3)))
    assert len(twice.edges) == 1
    variants = [
        edge("r1", "r2", (1.0, 2.0, 0.31)),
        edge("r1", "r2", (1.0, 2.0, 0.3), stamp=2.0),
        edge("r1", "r3", (1.0, 2.0, 0.3)),
        edge("r1", "r2", (1.0, 2.0, 0.3), verified_by={"r3"}),
    ]
    assert len({v.edge_id for v in variants} | {e.edge_id}) == len(variants) + 1


@pytest.mark.parametrize(
    "kwargs, field",
    [
        (dict(a="r1", b="r1"), "itself"),
        (dict(a="r 1"), "MergeEdge.a"),
        (dict(T_a_b=(1.0, 2.0)), "MergeEdge.T_a_b"),
        (dict(T_a_b=(1.0, float("nan"), 0.0)), r"MergeEdge.T_a_b\[1\]"),
        (dict(T_a_b=(2e6, 0.0, 0.0)), r"MergeEdge.T_a_b\[0\]"),
        (dict(stamp=-1.0), "MergeEdge.stamp"),
        (dict(verified_by={"r1"}), "MergeEdge.verified_by"),
        (dict(verified_by="r1r2"), "MergeEdge.verified_by"),
        (dict(evidence=None), "MergeEdge.evidence"),
    ],
)
def test_bad_edges_are_rejected(kwargs, field):
    args = (
        dict(a="r1", b="r2", T_a_b=(0.0, 0.0, 0.0), evidence=EVIDENCE, stamp=0.0, verified_by={"r1", "r2"})
        | kwargs
    )
    with pytest.raises(ValueError, match=field):
        MergeEdge(**args)


@pytest.mark.parametrize(
    "args, field",
    [
        ((1.5, 1.0, 1, "basic"), "omega"),
        ((0.5, -1.0, 1, "basic"), "picture_distance"),
        ((0.5, 1.0, True, "basic"), "overlap_cells"),
        ((0.5, 1.0, 1, "no spaces"), "strategy"),
    ],
)
def test_bad_evidence_is_rejected(args, field):
    with pytest.raises(ValueError, match=field):
        MergeEvidence(*args)


# ----------------------------------------------------------------------------- clusters


def true_frames(rng, robots):
    """Random true map-frame poses T_w_robot (the world frame nobody knows)."""
    return {
        r: np.array([rng.uniform(-20, 20), rng.uniform(-20, 20), rng.uniform(-math.pi, math.pi)])
        for r in robots
    }


def true_edge(T_w, a, b, stamp=1.0):
    return edge(a, b, between(T_w[a], T_w[b]), stamp)


def assert_close(T1, T2, atol=1e-4):
    assert np.allclose(np.asarray(T1)[:2], np.asarray(T2)[:2], atol=atol)
    assert abs(float(wrap(T1[2] - T2[2]))) < atol


def test_transitive_merges_make_one_cluster_in_the_lowest_frame():
    T_w = true_frames(np.random.default_rng(1), ["r1", "r2", "r3"])
    r2_side = add_edge(ClusterState(), true_edge(T_w, "r2", "r3"))  # R2 meets R3 first
    r1_side = add_edge(ClusterState(), true_edge(T_w, "r1", "r2"))  # R1 meets R2 later
    state = merge_states(r1_side, r2_side)  # R1 never met R3
    c = cluster_of(state, "r3")
    assert c.members == ("r1", "r2", "r3") and c.frame == "r1"
    assert cluster_of(state, "r1") == c
    T = transforms(state, "r3")
    assert set(T) == {"r1", "r2", "r3"}
    assert T["r1"] == (0.0, 0.0, 0.0)
    for r in ("r2", "r3"):
        assert_close(T[r], between(T_w["r1"], T_w[r]))
    assert clusters(state) == (c,)
    assert cluster_of(state, "r5").members == ("r5",)
    assert transforms(state, "r5") == {"r5": (0.0, 0.0, 0.0)}


def test_anchored_transforms_carry_each_tree_edge_by_its_ends_corrections():
    """r1 - r2 - r3, r2's map bent after both commits: its part where it met r1 moved by D21,
    where it met r3 by D23, and r3's by D3. Each member's map lands where its own part of
    each edge now lies: T_1_2 D21^-1, then T_1_2 D21^-1 D23 T_2_3 D3^-1; without corrections
    the committed transforms; from either end the same placements."""
    T_w = true_frames(np.random.default_rng(3), ["r1", "r2", "r3"])
    e12, e23 = true_edge(T_w, "r1", "r2"), true_edge(T_w, "r2", "r3")
    state = ClusterState([e12, e23])
    D21, D23, D3 = (0.3, -0.1, 0.02), (-0.4, 0.2, -0.03), (0.1, 0.1, 0.01)
    corrections = {(e12.edge_id, "r2"): D21, (e23.edge_id, "r2"): D23, (e23.edge_id, "r3"): D3}
    T = anchored_transforms_from(state, "r1", corrections)
    T12_now = compose(e12.T_a_b, inverse(D21))
    assert_close(T["r1"], (0.0, 0.0, 0.0))
    assert_close(T["r2"], T12_now)
    assert_close(T["r3"], compose(compose(T12_now, D23), compose(e23.T_a_b, inverse(D3))))
    from_r3 = anchored_transforms_from(state, "r3", corrections)
    for m in ("r1", "r2"):
        assert_close(from_r3[m], compose(inverse(T["r3"]), T[m]))
    assert anchored_transforms_from(state, "r1", {}) == transforms_from(state, "r1")
    # a correction of an edge by a robot that is not its end changes nothing
    assert anchored_transforms_from(state, "r1", {(e12.edge_id, "r3"): D3}) == transforms_from(state, "r1")
    assert anchored_transforms_from(state, "r5", corrections) == {"r5": (0.0, 0.0, 0.0)}


def test_frame_is_the_naturally_lowest_id():
    T_w = true_frames(np.random.default_rng(2), ["r2", "r10", "r11"])
    state = ClusterState([true_edge(T_w, "r10", "r11"), true_edge(T_w, "r11", "r2")])
    assert cluster_of(state, "r10").frame == "r2"
    assert_close(transforms(state, "r10")["r10"], between(T_w["r2"], T_w["r10"]))


@settings(max_examples=40)
@given(st.integers(0, 2**32 - 1), st.integers(2, 7), st.integers(0, 6))
def test_transforms_match_truth_and_consistent_cycles_close(seed, n, extra):
    rng = np.random.default_rng(seed)
    robots = ROBOTS[:n]
    T_w = true_frames(rng, robots)
    edges = [true_edge(T_w, robots[i], robots[rng.integers(i)]) for i in range(1, n)]  # a random tree
    for _ in range(extra):  # plus consistent extra edges
        a, b = rng.choice(robots, 2, replace=False)
        edges.append(true_edge(T_w, a, b, stamp=float(rng.uniform(2, 9))))
    state = ClusterState(edges)
    frame = min(robots, key=robot_order_key)
    for r, T in transforms(state, robots[-1]).items():
        assert_close(T, between(T_w[frame], T_w[r]))
    errors = cycle_errors(state)
    assert len(errors) == len(state.edges) - (n - 1)  # one per non-tree edge
    assert all(ce.translation_m < 1e-4 and ce.rotation_rad < 1e-4 for ce in errors)
    assert vetoed_edges(state) == ()


WEAKER = MergeEvidence(omega=0.95, picture_distance=80.0, overlap_cells=400, strategy="clustered")


@pytest.mark.parametrize("corrupt", [("r1", "r2"), ("r2", "r3"), ("r1", "r3")])
@pytest.mark.parametrize("error", [(0.5, 0.0, 0.0), (0.0, 0.0, math.radians(5))])
def test_the_weakest_edge_of_a_cycle_that_does_not_close_is_vetoed(corrupt, error):
    T_w = true_frames(np.random.default_rng(3), ["r1", "r2", "r3"])
    edges = {}
    for a, b in [("r1", "r2"), ("r2", "r3"), ("r1", "r3")]:
        T = between(T_w[a], T_w[b])
        wrong = (a, b) == corrupt
        edges[a, b] = edge(a, b, compose(T, error) if wrong else T, evidence=WEAKER if wrong else EVIDENCE)
    state = ClusterState(edges.values())
    (veto,) = vetoed_edges(state)
    assert veto.edge_id == edges[corrupt].edge_id and set(veto.cycle) == edge_ids(state)
    assert veto.translation_m > 0.25 or veto.rotation_rad > math.radians(3)
    # no view uses it: the cluster stands on the two right edges
    assert cluster_of(state, "r3").members == ("r1", "r2", "r3")
    assert edges[corrupt].edge_id not in cluster_of(state, "r3").edge_ids
    for r, T in transforms(state, "r2").items():
        assert_close(T, between(T_w["r1"], T_w[r]))
    assert cycle_errors(state) == ()
    # The same candidate, checked before committing it, shows the same disagreement.
    without = ClusterState([e for k, e in edges.items() if k != corrupt])
    closing = closure_error(without, edges[corrupt])
    assert closing.translation_m > 0.25 or closing.rotation_rad > math.radians(3)
    assert closure_error(without, true_edge(T_w, *corrupt, stamp=5.0)).translation_m < 1e-4


def test_the_tree_takes_the_strongest_of_parallel_edges():
    """Two statements of T_r1_r2 10 cm apart (both within the bound): the views follow the
    stronger, whichever edge id is lower."""
    T_w = true_frames(np.random.default_rng(8), ["r1", "r2"])
    T = between(T_w["r1"], T_w["r2"])
    off = compose(T, (0.1, 0.0, 0.0))
    for strong, weak in ((T, off), (off, T)):
        state = ClusterState([edge("r1", "r2", strong), edge("r1", "r2", weak, evidence=WEAKER)])
        assert vetoed_edges(state) == ()
        assert_close(transforms(state, "r1")["r2"], strong)
        assert min(state.edges, key=evidence_order).evidence == EVIDENCE


def test_a_later_incarnation_retires_the_edges_of_the_earlier():
    """r2 restarts (incarnation 1 -> 2): its old edge stays in every state but no view uses
    it, until the new r2 merges again; a restarted robot's first map outranks its old ones."""
    T_w = true_frames(np.random.default_rng(10), ["r1", "r2", "r3"])
    old = replace(true_edge(T_w, "r1", "r2"), incarnations=(1, 1))
    state = ClusterState([old, replace(true_edge(T_w, "r1", "r3"), incarnations=(1, 1))])
    state = note_map_version(state, "r2", 40, "big", incarnation=1)
    assert cluster_of(state, "r1").members == ("r1", "r2", "r3") and retired_edges(state) == frozenset()
    restarted = note_map_version(state, "r2", 0, "", incarnation=2)
    assert restarted.version_of("r2") == MapVersion(0, "", 2)  # version 0 of the new start wins
    assert retired_edges(restarted) == {old} and old in restarted.edges
    assert cluster_of(restarted, "r1").members == ("r1", "r3") and cluster_of(restarted, "r2").members == (
        "r2",
    )
    again = add_edge(restarted, replace(true_edge(T_w, "r1", "r2", stamp=9.0), incarnations=(1, 2)))
    assert cluster_of(again, "r2").members == ("r1", "r2", "r3")
    # the join is still a CRDT: in either order, the retirement is the same
    assert merge_states(state, restarted) == merge_states(restarted, state)
    assert retired_edges(merge_states(state, restarted)) == {old}


def test_a_vetoed_edge_changes_the_digest():
    T_w = true_frames(np.random.default_rng(9), ["r1", "r2", "r3"])
    right = ClusterState([true_edge(T_w, "r1", "r2"), true_edge(T_w, "r2", "r3")])
    wrong = edge("r1", "r3", compose(between(T_w["r1"], T_w["r3"]), (1.0, 0.0, 0.0)), evidence=WEAKER)
    with_veto = add_edge(right, wrong)
    assert [ce.edge_id for ce in vetoed_edges(with_veto)] == [wrong.edge_id]
    assert transforms(with_veto, "r1") == transforms(right, "r1")  # the same view ...
    assert digest(with_veto, cluster_of(with_veto, "r1")) != digest(
        right, cluster_of(right, "r1")
    )  # ... vetoes told


def test_closure_error_is_none_across_clusters():
    T_w = true_frames(np.random.default_rng(4), ["r1", "r2", "r3", "r4"])
    state = ClusterState([true_edge(T_w, "r1", "r2"), true_edge(T_w, "r3", "r4")])
    assert closure_error(state, true_edge(T_w, "r2", "r3")) is None


def test_digest_is_the_cluster_s_edges_and_members_only():
    T_w = true_frames(np.random.default_rng(5), ["r1", "r2", "r3", "r4", "r5"])
    base = ClusterState([true_edge(T_w, "r1", "r2")], {"r1": MapVersion(1, "a")})
    d = digest(base, cluster_of(base, "r1"))
    elsewhere = add_edge(note_map_version(base, "r4", 9, "x"), true_edge(T_w, "r3", "r4"))
    assert digest(elsewhere, cluster_of(elsewhere, "r2")) == d
    assert state_digest(elsewhere) != state_digest(base)
    # members' map versions move at every map share: the agreement does not follow them
    for shared in (note_map_version(base, "r2", 1, "b"), note_map_version(base, "r1", 2, "a")):
        assert digest(shared, cluster_of(shared, "r1")) == d and state_digest(shared) != state_digest(base)
    for changed in (
        add_edge(base, true_edge(T_w, "r2", "r5")),
        add_edge(base, true_edge(T_w, "r1", "r2", stamp=3.0)),
    ):
        assert digest(changed, cluster_of(changed, "r1")) != d


# ----------------------------------------------------------------------------- anti-entropy


def test_gossip_between_peers_in_contact_converges():
    """Robots meet in random pairs and send each other what the other lacks; a robot that was
    away catches up from whichever member it meets."""
    rng = np.random.default_rng(6)
    robots = ROBOTS[:6]
    T_w = true_frames(rng, robots)
    known = {r: ClusterState() for r in robots}
    for i in range(1, 6):  # each merge is known only to its two ends at first
        a, b = robots[i - 1], robots[i]
        e = true_edge(T_w, a, b)
        known[a], known[b] = add_edge(known[a], e), add_edge(known[b], e)
        known[a] = note_map_version(known[a], a, i, f"m{i}")
    for _ in range(200):
        a, b = rng.choice(robots, 2, replace=False)
        if state_digest(known[a]) != state_digest(known[b]):
            to_b = missing_edges(known[a], edge_ids(known[b]))
            to_a = missing_edges(known[b], edge_ids(known[a]))
            assert all(e.edge_id not in edge_ids(known[b]) for e in to_b)
            versions_a, versions_b = known[a].versions, known[b].versions
            known[b] = merge_states(known[b], ClusterState(to_b, versions_a))
            known[a] = merge_states(known[a], ClusterState(to_a, versions_b))
    assert len({state_digest(s) for s in known.values()}) == 1
    final = known["r4"]
    assert cluster_of(final, "r10").members == tuple(robots)
    assert len({digest(s, cluster_of(s, r)) for r, s in known.items()}) == 1
    assert missing_edges(final, edge_ids(final)) == ()


# ----------------------------------------------------------------------------- undo and delta sync


def test_only_an_end_in_the_edge_s_incarnation_undoes_it():
    T_w = true_frames(np.random.default_rng(12), ["r1", "r2", "r3"])
    e12 = replace(true_edge(T_w, "r1", "r2"), incarnations=(4, 7))
    state = ClusterState([e12, true_edge(T_w, "r2", "r3")])
    for stranger in (veto(e12.edge_id, "r3", 0), veto(e12.edge_id, "r2", 6), veto(e12.edge_id, "r1", 5)):
        kept = add_veto(state, stranger)
        assert cluster_of(kept, "r1").members == ("r1", "r2", "r3") and undoing_vetoes(kept) == ()
        assert edges_digest(kept) != edges_digest(state)  # held and told, not used
    undone = add_veto(state, veto(e12.edge_id, "r2", 7))
    assert cluster_of(undone, "r1").members == ("r1",) and cluster_of(undone, "r2").members == ("r2", "r3")
    assert e12 in undone.edges and [v.edge_id for v in undoing_vetoes(undone)] == [e12.edge_id]
    assert digest(undone, cluster_of(undone, "r2")) != digest(state, cluster_of(state, "r2"))


def test_a_veto_that_comes_before_its_edge_undoes_it_when_the_edge_arrives():
    T_w = true_frames(np.random.default_rng(13), ["r1", "r2"])
    e12 = true_edge(T_w, "r1", "r2")
    early = add_veto(ClusterState(), veto(e12.edge_id, "r1", 0))
    assert undoing_vetoes(early) == ()
    for joined in (merge_states(early, ClusterState([e12])), merge_states(ClusterState([e12]), early)):
        assert cluster_of(joined, "r1").members == ("r1",)


def test_bad_vetoes_are_rejected():
    with pytest.raises(ValueError, match="EdgeVeto.edge_id"):
        veto("not-an-id", "r1")
    with pytest.raises(ValueError, match="EdgeVeto.by"):
        veto("0123456789abcdef", "no such id!")
    with pytest.raises(ValueError, match="EdgeVeto.stamp"):
        veto("0123456789abcdef", "r1", stamp=float("nan"))


@DRAWS_STATES
@given(states_st, states_st)
def test_the_buckets_that_differ_carry_all_a_peer_lacks(s1, s2):
    """Delta anti-entropy: what s1 sends for the buckets where s2's summary differs brings s2
    every edge and veto of s1; equal states differ in no bucket."""
    part = state_in_buckets(s1, differing_buckets(s1, dict(bucket_digests(s2))))
    joined = merge_states(s2, part)
    assert joined.edges == s1.edges | s2.edges and joined.vetoes == s1.vetoes | s2.vetoes
    assert differing_buckets(s1, dict(bucket_digests(s1))) == frozenset()
    assert len(part.edges) <= len(s1.edges)


def test_a_new_edge_differs_in_its_bucket_alone():
    rng = np.random.default_rng(14)
    robots = [f"r{k}" for k in range(1, 401)]
    T_w = true_frames(rng, robots)
    base = ClusterState([true_edge(T_w, a, b) for a, b in zip(robots, robots[1:], strict=False)])
    new = true_edge(T_w, "r1", "r400", stamp=3.0)
    grown = add_edge(base, new)
    assert differing_buckets(grown, dict(bucket_digests(base))) == {sync_bucket(new.edge_id)}
    part = state_in_buckets(grown, {sync_bucket(new.edge_id)})
    assert new in part.edges and len(part.edges) < len(grown.edges) // 20
