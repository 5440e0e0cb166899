"""Merge jobs (``agent.core.meeting.jobs``) on the maps of robots standing in the test room,
whose true map-to-map transforms are known: a map no strategy can use gives a rejection with
the reason, never an exception; verifying the true transform accepts and a far one rejects;
a decision's evidence becomes an edge's evidence in cells; the clustered proposer's partial
localization gates the search, and without a usable sighting there is no search at all."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from agent.core.align.strategies import MergeDecision
from agent.core.meeting.jobs import (
    LOCALIZE,
    PROPOSE,
    VERIFY,
    Localization,
    MergeJob,
    edge_evidence,
    run_merge_job,
)
from agent.core.meeting.params import MeetingParams
from agent.core.meeting.peer_localization import PeerScan, Sighting
from protocol.grid import GridGeometry, occupancy_int8
from tests.harness.room_fleet import error_from_truth, standing_robots, true_T

PARAMS = MeetingParams()
STRATEGIES = ("basic", "clustered", "global")
FAR = np.array([1.0, -0.5, 0.6])  # added to the true transform: a wrong merge
MAX_ERROR_M, MAX_ERROR_RAD = 0.15, 0.05  # a found transform against the truth (3 cells, 3 deg)


def map_of(robot: str):
    grid = standing_robots()[robot].slam.grid
    return occupancy_int8(grid.logodds), grid.geometry


def localization(me="r1", peer="r2", extra_range_m=0.0) -> Localization:
    """My latest sighting of ``peer`` (its range ``extra_range_m`` longer) and the peer's last
    scan three times over (it stands still), as a job's localization inputs."""
    mine, theirs = standing_robots()[me], standing_robots()[peer]
    seen = next(s for s in mine.sightings if s.peer == peer)
    saw_me = next(s for s in theirs.sightings if s.peer == me)
    scan = theirs.scan
    angles = scan.angle_min + scan.angle_increment * np.arange(len(scan.ranges))
    peer_scan = PeerScan(scan.ranges, angles, scan.range_max, np.asarray(theirs.slam.pose, float))
    sighting = Sighting(
        T_a_A=tuple(float(v) for v in mine.slam.pose),
        range_m=seen.range_m + extra_range_m,
        bearing_rad=seen.bearing,
        observer_bearing_rad=saw_me.bearing,
        index=2,
    )
    return Localization(
        sighting=sighting, peer_scans=(peer_scan,) * 3, T_b_B=tuple(float(v) for v in theirs.slam.pose)
    )


def job(kind, strategy="clustered", me="r1", peer="r2", **fields) -> MergeJob:
    """A job of ``me`` about ``peer`` on their standing maps, T_a_b the truth; ``fields``
    replace any of it."""
    my_map, my_geometry = map_of(me)
    peer_map, peer_geometry = map_of(peer)
    slam = standing_robots()[me].slam
    base = dict(
        job_id=7,
        kind=kind,
        me=me,
        peer=peer,
        strategy=strategy,
        my_map=my_map,
        my_geometry=my_geometry,
        peer_map=peer_map,
        peer_geometry=peer_geometry,
        grid=slam.grid,
        field=slam.field,
        localization=localization(me, peer),
        T_a_b=tuple(float(v) for v in true_T(me, peer)),
    )
    return MergeJob(**{**base, **fields})


def run(j: MergeJob, seed=0):
    return run_merge_job(j, PARAMS, np.random.default_rng(seed))


# ----------------------------------------------------------------------------- unusable maps

UNKNOWN = (np.full((1, 1), -1, np.int8), GridGeometry(0.05, 0.0, 0.0, 1, 1))  # a localize job's stand-in
NO_WALLS = (np.zeros((40, 40), np.int8), GridGeometry(0.05, 0.0, 0.0, 40, 40))
COARSE = (np.zeros((40, 40), np.int8), GridGeometry(0.1, 0.0, 0.0, 40, 40))
UNUSABLE = {
    "unknown": (UNKNOWN, "{strategy}: map {which}: the map has no known cell"),
    "no walls": (NO_WALLS, "map {which} has no walls to match"),
    "another cell size": (COARSE, "{strategy}: maps have different cell sizes"),
}


@pytest.mark.parametrize("strategy", STRATEGIES)
@pytest.mark.parametrize("kind", [PROPOSE, VERIFY])
@pytest.mark.parametrize("case", sorted(UNUSABLE))
@pytest.mark.parametrize("which", ["a", "b"])
def test_a_map_the_strategy_cannot_use_is_a_rejection_that_says_why(strategy, kind, case, which):
    (occupancy, geometry), reason = UNUSABLE[case]
    if which == "a":
        j = job(kind, strategy, my_map=occupancy, my_geometry=geometry)
    else:
        j = job(kind, strategy, peer_map=occupancy, peer_geometry=geometry)
    prior = run(job(LOCALIZE)).prior  # so that a clustered proposal searches at once
    result = run(replace(j, prior=prior))
    assert result.job_id == 7 and not result.accepted
    assert result.reason.startswith(reason.format(strategy=strategy, which=which)), result.reason


# ----------------------------------------------------------------------------- verify


@pytest.mark.parametrize("strategy", STRATEGIES)
@pytest.mark.parametrize("me, peer", [("r1", "r2"), ("r3", "r2"), ("r1", "r3")])
def test_verifying_the_true_transform_accepts_and_a_far_one_rejects(strategy, me, peer):
    true = job(VERIFY, strategy, me, peer)
    result = run(true)
    assert result.accepted and result.reason.startswith("accepted"), result.reason
    assert np.allclose(result.decision.T_a_b, true.T_a_b) and result.fix is None
    far = run(replace(true, T_a_b=tuple(np.asarray(true.T_a_b) + FAR)))
    assert not far.accepted and far.decision is not None
    assert far.decision.evidence.acceptance_index < result.decision.evidence.acceptance_index


# ----------------------------------------------------------------------------- edge_evidence


def decision_with(evidence_changes) -> MergeDecision:
    d = run(job(VERIFY, "basic")).decision
    return MergeDecision(d.T_a_b, replace(d.evidence, **evidence_changes), d.accepted, d.reason)


def test_edge_evidence_is_the_decisions_evidence_in_cells():
    d = run(job(VERIFY, "basic")).decision
    e = d.evidence
    for resolution in (0.05, 0.1):
        ev = edge_evidence(d, "basic", resolution)
        assert ev.omega == pytest.approx(e.acceptance_index) and 0.9 < ev.omega <= 1.0
        assert ev.picture_distance == pytest.approx(e.picture_distance_m / resolution)
        assert ev.overlap_cells == round(e.overlap_m2 / resolution**2) and ev.overlap_cells > 1000
        assert ev.strategy == "basic"
    none = edge_evidence(None, "clustered", 0.05)
    assert (none.omega, none.picture_distance, none.overlap_cells, none.strategy) == (
        0.0,
        0.0,
        0,
        "clustered",
    )


@pytest.mark.parametrize(
    "changes, want",
    [
        (dict(acceptance_index=1.7), (1.0, None, None)),
        (dict(acceptance_index=-0.2), (0.0, None, None)),
        (dict(acceptance_index=math.nan), (0.0, None, None)),
        (dict(picture_distance_m=math.inf, overlap_m2=math.nan), (None, 0.0, 0)),
        (dict(picture_distance_m=-1.0, overlap_m2=-3.0), (None, 0.0, 0)),
    ],
)
def test_edge_evidence_clamps_what_an_edge_cannot_carry(changes, want):
    """Omega into [0, 1] (nan: 0); a picture distance or overlap that is not finite and
    >= 0 becomes 0."""
    ev = edge_evidence(decision_with(changes), "basic", 0.05)
    for got, expected in zip((ev.omega, ev.picture_distance, ev.overlap_cells), want, strict=True):
        if expected is not None:
            assert got == expected


# ----------------------------------------------------------------------------- localization


def test_a_clustered_proposal_localizes_the_peer_and_finds_the_true_transform():
    result = run(job(PROPOSE, "clustered"))
    assert result.fix is not None and result.fix.usable and result.localized
    assert result.accepted, result.reason
    error_m, error_rad = error_from_truth("r1", "r2", result.decision.T_a_b)
    assert error_m < MAX_ERROR_M and error_rad < MAX_ERROR_RAD
    localized = run(job(LOCALIZE))
    assert localized.accepted and localized.reason == "peer localized" and localized.decision is None
    error_m, error_rad = error_from_truth("r1", "r2", localized.prior.T_a_b_guess)
    assert error_m < 2 * MAX_ERROR_M and error_rad < 2 * MAX_ERROR_RAD  # a guess: the search refines it


def test_a_clustered_proposal_without_a_usable_sighting_ends_not_localized():
    """The sighting puts the peer 2.5 m beyond where it stands: no usable fix, so no search
    and no decision; a localize job says the same."""
    for kind in (PROPOSE, LOCALIZE):
        result = run(job(kind, "clustered", localization=localization(extra_range_m=2.5)))
        assert result.fix is not None and not result.fix.usable and not result.localized
        assert result.decision is None and not result.accepted and result.prior is None
        assert result.reason == f"peer not localized: {result.fix.reason}"


def test_an_unknown_job_kind_is_refused():
    with pytest.raises(ValueError, match="unknown job kind"):
        run(job("merge"))
