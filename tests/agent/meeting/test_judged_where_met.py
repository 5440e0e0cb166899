"""A recheck judges an edge where its robots met (``jobs.judged_maps``,
``recheck.judged_within_m``): two maps each bent by its SLAM far from the meeting have no
rigid transform right everywhere, so the whole overlap refuses their right edge; near where
the robots met it holds, and a wrong edge is refused there too."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from agent.core.meeting.jobs import RECHECK, MergeJob, judged_maps, run_merge_job
from agent.core.meeting.params import MeetingParams
from agent.core.meeting.recheck import disagrees
from agent.core.slam.mapping import MappingParams, empty_grid, insert_scan
from protocol.grid import occupancy_int8
from protocol.se2 import compose, inverse
from tests.harness.synthmaps import BEAMS, RANGE_MAX_M, relative, viewpoints
from worldsim.floorplan import load_world
from worldsim.lidar import cast_rays

PARAMS = MeetingParams()
MEETING_XY = np.array([76.0, 18.0])  # office's hall, by its south-west corner (world frame, m)
FAR_XY = np.array([40.0, 27.7])  # the corridor 37 m west, out of the meeting's sight
BEND_RAD = math.radians(1.5)  # each map's SLAM bent the far stretch about the meeting point


def bent_map(plan, near_views, far_views, bend_rad, rng):
    """A map in the frame of its first near view: the near views as they were, the far views
    as a SLAM bent by ``bend_rad`` about the meeting point would have drawn them. (occupancy,
    geometry, T_map_world)."""
    T_map_world = inverse(near_views[0])
    c, s = math.cos(bend_rad), math.sin(bend_rad)
    x, y = MEETING_XY
    T_bent_world = np.array([x - (c * x - s * y), y - (s * x + c * y), bend_rad])
    grid = empty_grid(0.05, compose(T_map_world, near_views[0])[:2], 6.0)
    for view, bent in [(v, False) for v in near_views] + [(v, True) for v in far_views]:
        ranges = cast_rays(view, BEAMS, RANGE_MAX_M, plan.walls)
        ranges = np.where(ranges < RANGE_MAX_M, ranges + rng.normal(0.0, 0.02, len(ranges)), ranges)
        pose = compose(T_map_world, compose(T_bent_world, view) if bent else view)
        grid, _ = insert_scan(grid, pose, ranges, BEAMS, RANGE_MAX_M, MappingParams())
    return occupancy_int8(grid.logodds), grid.geometry, T_map_world


@pytest.fixture(scope="module")
def bent():
    """Maps a and b of the meeting and the far corridor, bent +1.5 and -1.5 deg far from the
    meeting; the true T_a_b; where a's robot was at the meeting (frame a, its near views)."""
    plan = load_world("office")
    maps = []
    for seed, bend in ((1, BEND_RAD), (2, -BEND_RAD)):
        rng = np.random.default_rng(seed)
        near, far = viewpoints(plan, MEETING_XY, 3.0, 30, rng), viewpoints(plan, FAR_XY, 4.0, 30, rng)
        maps.append((*bent_map(plan, near, far, bend, rng), near))
    (map_a, geom_a, T_a_world, near_a), (map_b, geom_b, T_b_world, _) = maps
    met_xy_a = np.array([compose(T_a_world, v)[:2] for v in near_a])
    return map_a, geom_a, map_b, geom_b, relative(T_a_world, T_b_world), met_xy_a


def recheck(bent, T_a_b, met_xy_a):
    map_a, geom_a, map_b, geom_b, _, _ = bent
    job = MergeJob(
        job_id=1,
        kind=RECHECK,
        me="r1",
        peer="r2",
        strategy="global",
        my_map=map_a,
        my_geometry=geom_a,
        peer_map=map_b,
        peer_geometry=geom_b,
        T_a_b=tuple(float(v) for v in T_a_b),
        met_xy_a=met_xy_a,
    )
    return job, run_merge_job(job, PARAMS, np.random.default_rng(0))


def counts_against(result) -> bool:
    """Whether the recheck counts as disagreeing (as ``recheck.recheck_done`` takes it)."""
    holds_nearby = result.refinement.holds(PARAMS.recheck.refine)
    return disagrees(result.decision, PARAMS.global_search.verdict) and not holds_nearby


def test_a_right_edge_of_maps_bent_far_from_the_meeting_is_refused_whole_and_kept_where_they_met(bent):
    T_true, met = bent[4], bent[5]
    _, whole = recheck(bent, T_true, None)
    assert counts_against(whole), whole.decision.reason
    assert (
        whole.decision.evidence.wall_contradiction_rate
        > PARAMS.global_search.verdict.max_wall_contradiction_rate
    )
    _, near = recheck(bent, T_true, met)
    assert near.decision.accepted, near.decision.reason
    assert not counts_against(near)


@pytest.mark.parametrize("offset", [(1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, math.radians(5.0))])
def test_a_wrong_edge_is_refused_where_the_robots_met_as_on_the_whole_overlap(bent, offset):
    T_true, met = bent[4], bent[5]
    wrong = compose(T_true, offset)
    for where in (None, met):
        _, result = recheck(bent, wrong, where)
        assert counts_against(result), (
            where is None,
            result.decision.reason,
            result.refinement.decision.reason,
        )


def test_where_the_meeting_holds_too_little_wall_the_whole_overlap_is_judged(bent):
    """Around a point in nobody's map there is no shared wall, and with ``judged_within_m``
    0 nothing is cut: the maps are judged whole."""
    map_a, _, map_b, _, T_true, _ = bent
    job, _ = recheck(bent, T_true, np.array([[500.0, 500.0]]))
    my_map, peer_map = judged_maps(job, PARAMS)
    assert my_map is map_a and peer_map is map_b
    job, _ = recheck(bent, T_true, bent[5])
    whole = replace(PARAMS, recheck=replace(PARAMS.recheck, judged_within_m=0.0))
    assert judged_maps(job, whole)[0] is map_a
    my_map, peer_map = judged_maps(job, PARAMS)
    assert (my_map >= 0).sum() < (map_a >= 0).sum() and (peer_map >= 0).sum() < (map_b >= 0).sum()
