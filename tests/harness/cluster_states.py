"""Merge edges and cluster states for the tests: a helper that states one merge, and
hypothesis strategies that draw edges and whole states over a few robot ids."""

from __future__ import annotations

import math

from hypothesis import strategies as st

from agent.core.meeting.cluster import ClusterState, EdgeVeto, MapVersion, MergeEdge, MergeEvidence

ROBOTS = ["r1", "r2", "r3", "r4", "r5", "r10", "r11"]
EVIDENCE = MergeEvidence(omega=0.99, picture_distance=42.5, overlap_cells=900, strategy="clustered")


def edge(a, b, T, stamp=1.0, verified_by=(), evidence=EVIDENCE) -> MergeEdge:
    """The merge T_a_b = ``T`` with ``evidence``, verified by both ends (and ``verified_by``)."""
    return MergeEdge(
        a=a, b=b, T_a_b=tuple(T), evidence=evidence, stamp=stamp, verified_by={a, b, *verified_by}
    )


INCARNATIONS = st.sampled_from([0, 0, 1, 2])
transforms_st = st.tuples(
    st.floats(-50.0, 50.0, allow_nan=False),
    st.floats(-50.0, 50.0, allow_nan=False),
    st.floats(-math.pi, math.pi, allow_nan=False),
)


@st.composite
def edges_st(draw, extra_verifiers: bool = True):
    """An edge between two of ROBOTS; with ``extra_verifiers``, up to two more robots may
    have verified it (the wire carries only edges verified by their two ends)."""
    a, b = draw(st.lists(st.sampled_from(ROBOTS), min_size=2, max_size=2, unique=True))
    evidence = MergeEvidence(
        draw(st.floats(0.0, 1.0)),
        draw(st.floats(0.0, 1e4)),
        draw(st.integers(0, 10**6)),
        draw(st.sampled_from(["basic", "clustered", "global"])),
    )
    extra = draw(st.sets(st.sampled_from(ROBOTS), max_size=2)) if extra_verifiers else set()
    return MergeEdge(
        a=a,
        b=b,
        T_a_b=draw(transforms_st),
        evidence=evidence,
        stamp=draw(st.floats(0.0, 1e4)),
        verified_by=frozenset({a, b}) | extra,
        incarnations=draw(st.tuples(INCARNATIONS, INCARNATIONS)),
    )


# few versions, digests and incarnations, so that states often hold the same robot's version
# (ties) and edges of an earlier incarnation of a robot (retired)
versions_st = st.dictionaries(
    st.sampled_from(ROBOTS),
    st.builds(MapVersion, st.integers(0, 4), st.sampled_from(["aa", "bb", "cc"]), INCARNATIONS),
    max_size=4,
)


@st.composite
def states_st(draw, extra_verifiers: bool = True):
    """A cluster state of up to six edges, four map versions and vetoes: of its edges by an
    end (in the edge's incarnation of it or another) or by a robot that is no end, and of
    edges it does not hold."""
    edges = draw(st.frozensets(edges_st(extra_verifiers), max_size=6))
    vetoes = set()
    for e in sorted(edges, key=lambda e: e.edge_id):
        if draw(st.booleans()):
            by = draw(st.sampled_from([e.a, e.b, "r99"]))
            incarnation = e.incarnation_of(by) if by != "r99" else 0
            vetoes.add(veto(e.edge_id, by, incarnation + draw(st.sampled_from([0, 0, 1]))))
    if draw(st.booleans()):
        vetoes.add(veto(draw(st.sampled_from(["0123456789abcdef", "fedcba9876543210"])), "r1", 0))
    return ClusterState(edges, draw(versions_st), frozenset(vetoes))


def veto(edge_id: str, by: str, incarnation: int = 0, stamp: float = 5.0) -> EdgeVeto:
    """``by``'s undo of edge ``edge_id``, with a disagreeing recheck's evidence."""
    return EdgeVeto(edge_id, by, incarnation, MergeEvidence(0.2, 300.0, 800, "clustered"), stamp)
