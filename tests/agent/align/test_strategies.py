"""Merge strategies: proposals, verification, verdicts on right and wrong pairs."""

import math
import re
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from agent.core.align import STRATEGIES, BasicParams, ClusteredParams, MeetingPrior, MergeDecision
from agent.core.align.global_search import GlobalSearchParams
from agent.core.align.strategies import RefineParams, VerdictParams, judge, meeting_contradictions, refined
from protocol.grid import GridGeometry, free_mask
from protocol.params import ParamsError, as_dict, overlaid
from protocol.se2 import compose, inverse, transform_points
from tests.harness.synthmaps import relative, robot_map, transform_error
from worldsim.floorplan import load_world


def _prior(T_a_b, meeting_world, T_a_world, offset, sigma_xy=0.1, sigma_theta=0.02):
    """A partial-localization prior: the peer seen at ``meeting_world``, the guess moved by
    ``offset`` (dx m, dy m, dtheta rad) at the meeting point."""
    meeting_a = transform_points(T_a_world, np.asarray(meeting_world, float)[None])[0]
    shift = compose(
        np.array([meeting_a[0] + offset[0], meeting_a[1] + offset[1], offset[2]]),
        np.array([-meeting_a[0], -meeting_a[1], 0.0]),
    )
    return MeetingPrior(compose(shift, T_a_b), sigma_xy, sigma_theta, meeting_a)


def test_registry_names_every_strategy():
    assert set(STRATEGIES) == {"basic", "clustered", "global"}
    for name, strategy in STRATEGIES.items():
        assert strategy.name == name
        assert isinstance(strategy.params_type(), (BasicParams, ClusteredParams, GlobalSearchParams))


@pytest.mark.parametrize("name", ["basic", "clustered"])
def test_verify_accepts_the_true_transform_and_rejects_near_misses(pair, name):
    (map_a, geom_a, *_), (map_b, geom_b, *_), T_true = pair
    strategy = STRATEGIES[name]
    params = strategy.params_type()
    right = strategy.verify(map_a, geom_a, map_b, geom_b, T_true, params)
    assert right.accepted, right.reason
    np.testing.assert_array_equal(right.T_a_b, T_true)
    assert math.isnan(right.evidence.ambiguity_margin) and right.evidence.candidates_evaluated == 0
    for miss in ([0.5, 0.0, 0.0], [0.0, -0.5, 0.0], [0.0, 0.0, math.radians(10)]):
        wrong = strategy.verify(map_a, geom_a, map_b, geom_b, compose(T_true, np.array(miss)), params)
        assert not wrong.accepted, (miss, wrong.reason)
        assert wrong.evidence.acceptance_index < right.evidence.acceptance_index


def test_evidence_is_the_same_seen_from_either_map(pair):
    (map_a, geom_a, *_), (map_b, geom_b, *_), T_true = pair
    strategy, params = STRATEGIES["clustered"], ClusteredParams()
    ab = strategy.verify(map_a, geom_a, map_b, geom_b, T_true, params).evidence
    ba = strategy.verify(map_b, geom_b, map_a, geom_a, inverse(T_true), params).evidence
    assert ab.agreement_cells == pytest.approx(ba.agreement_cells, rel=1e-3)
    assert ab.acceptance_index == pytest.approx(ba.acceptance_index, abs=1e-3)
    assert ab.overlap_m2 == pytest.approx(ba.overlap_m2, rel=1e-3)
    assert ab.wall_contradiction_rate == pytest.approx(ba.wall_contradiction_rate, abs=1e-3)


def test_clustered_finds_and_accepts_the_transform_near_the_meeting_point(pair):
    (map_a, geom_a, T_a_world, _), (map_b, geom_b, _, views_b), T_true = pair
    prior = _prior(T_true, views_b[-1][:2], T_a_world, (0.25, -0.15, math.radians(2)))
    decision = STRATEGIES["clustered"].propose(
        map_a, geom_a, map_b, geom_b, prior, ClusteredParams(), np.random.default_rng(0)
    )
    assert decision.accepted, decision.reason
    metres, degrees = transform_error(decision.T_a_b, T_true)
    assert metres < 0.1 and degrees < 1.0
    e = decision.evidence
    assert e.candidates_evaluated > 0 and e.prior_sigmas < 2.0 and e.ambiguity_margin > 0.05


def test_clustered_rejects_when_the_truth_lies_outside_its_gate(pair):
    (map_a, geom_a, T_a_world, _), (map_b, geom_b, _, views_b), T_true = pair
    prior = _prior(T_true, views_b[-1][:2], T_a_world, (1.8, 1.2, math.radians(12)))
    decision = STRATEGIES["clustered"].propose(
        map_a, geom_a, map_b, geom_b, prior, ClusteredParams(), np.random.default_rng(0)
    )
    assert not decision.accepted
    assert transform_error(decision.T_a_b, T_true)[0] > 0.5  # it did not escape the gate


def test_clustered_rejects_two_different_rooms(area2):
    room_a = robot_map(area2, (3.0, 2.5), 1.2, 15, 3)
    room_b = robot_map(area2, (26.0, 2.5), 1.2, 15, 4)
    (map_a, geom_a, T_a_world, _), (map_b, geom_b, T_b_world, views_b) = room_a, room_b
    # the observer believes the peer stands where it stands itself: b's room laid on a's
    pretend = compose(T_a_world, compose(np.array([3.0, 2.5, 0.0]), np.array([-26.0, -2.5, 0.0])))
    prior = _prior(relative(pretend, T_b_world), views_b[-1][:2], pretend, (0.0, 0.0, 0.0))
    for seed in range(3):
        decision = STRATEGIES["clustered"].propose(
            map_a, geom_a, map_b, geom_b, prior, ClusteredParams(), np.random.default_rng(seed)
        )
        assert not decision.accepted, decision.reason


def test_basic_merges_a_large_overlap_from_no_prior(pair):
    (map_a, geom_a, *_), (map_b, geom_b, *_), T_true = pair
    decision = STRATEGIES["basic"].propose(
        map_a, geom_a, map_b, geom_b, None, BasicParams(), np.random.default_rng(1)
    )
    metres, degrees = transform_error(decision.T_a_b, T_true)
    assert metres < 0.1 and degrees < 1.0
    assert decision.accepted and decision.evidence.acceptance_index >= 0.98


def test_basic_rejects_unrelated_maps(pair):
    (map_a, geom_a, *_), _, _ = pair
    other, other_geom, *_ = robot_map(load_world("area1"), (12.0, 9.0), 4.0, 40, 5)
    for seed in range(2):
        decision = STRATEGIES["basic"].propose(
            map_a, geom_a, other, other_geom, None, BasicParams(), np.random.default_rng(seed)
        )
        assert not decision.accepted, decision.reason


def test_same_seed_same_decision(pair):
    (map_a, geom_a, T_a_world, _), (map_b, geom_b, _, views_b), T_true = pair
    prior = _prior(T_true, views_b[-1][:2], T_a_world, (0.1, 0.1, 0.01))
    strategy, params = STRATEGIES["clustered"], ClusteredParams()
    first, second = (
        strategy.propose(map_a, geom_a, map_b, geom_b, prior, params, np.random.default_rng(9))
        for _ in range(2)
    )
    np.testing.assert_array_equal(first.T_a_b, second.T_a_b)
    assert first.evidence == second.evidence


def test_judge_names_the_first_failed_test(pair):
    (map_a, geom_a, *_), (map_b, geom_b, *_), T_true = pair
    evidence = (
        STRATEGIES["clustered"].verify(map_a, geom_a, map_b, geom_b, T_true, ClusteredParams()).evidence
    )
    assert judge(evidence, VerdictParams(min_acceptance_index=0.5))[0]
    strict = VerdictParams(min_acceptance_index=0.5, min_overlap_m2=1e6)
    assert judge(evidence, strict) == (False, f"overlap {evidence.overlap_m2:.1f} m2 < 1e+06")
    accepted, reason = judge(evidence, VerdictParams(min_acceptance_index=1.0))
    assert not accepted and reason.startswith("acceptance index")


def test_maps_without_walls_are_rejected_and_bad_input_is_a_clear_error(pair):
    (map_a, geom_a, T_a_world, _), (map_b, geom_b, _, views_b), T_true = pair
    open_floor = np.where(map_b >= 0, 0, -1).astype(np.int8)
    for name in STRATEGIES:
        decision = STRATEGIES[name].propose(
            map_a,
            geom_a,
            open_floor,
            geom_b,
            _prior(T_true, views_b[-1][:2], T_a_world, (0, 0, 0)),
            STRATEGIES[name].params_type(),
            np.random.default_rng(0),
        )
        assert isinstance(decision, MergeDecision) and not decision.accepted
        assert decision.reason == "map b has no walls to match"
    clustered, params = STRATEGIES["clustered"], ClusteredParams()
    with pytest.raises(ValueError, match="MeetingPrior"):
        clustered.propose(map_a, geom_a, map_b, geom_b, None, params, np.random.default_rng(0))
    coarse = GridGeometry(0.1, geom_b.origin_x, geom_b.origin_y, geom_b.rows, geom_b.cols)
    with pytest.raises(ValueError, match="cell sizes"):
        clustered.verify(map_a, geom_a, map_b, coarse, T_true, params)
    with pytest.raises(ValueError, match="map b: the map has no known cell"):
        clustered.verify(map_a, geom_a, np.full_like(map_b, -1), geom_b, T_true, params)
    with pytest.raises(ValueError, match="MeetingPrior"):
        MeetingPrior(np.zeros(2), 0.1, 0.1, np.zeros(2))


def test_strategy_params_check_their_bounds_and_write_back_to_the_same_tree():
    with pytest.raises(
        ParamsError, match=re.escape("VerdictParams.min_acceptance_index must be <= 1, got 1.5")
    ):
        VerdictParams(min_acceptance_index=1.5)
    with pytest.raises(ParamsError, match="LevelSpec: need unknown_cap_cells <= cap_cells"):
        replace(ClusteredParams().levels[0], unknown_cap_cells=11)
    with pytest.raises(ParamsError, match="ClusteredParams.alpha must be > 0"):
        ClusteredParams(alpha=0.0)
    with pytest.raises(ParamsError, match="GlobalSearchParams: need 2 levels for the refinement, got 1"):
        GlobalSearchParams(levels=GlobalSearchParams().levels[:1])
    for params in (BasicParams(), ClusteredParams(), GlobalSearchParams()):
        assert overlaid(type(params)(), as_dict(params)) == params  # infinity and level lists too
    coarse, fine = (as_dict(spec) for spec in ClusteredParams().levels)
    tighter = overlaid(
        ClusteredParams(), {"verdict": {"min_overlap_m2": 9}, "levels": [coarse, fine | {"cap_cells": 4}]}
    )
    assert tighter.verdict.min_overlap_m2 == 9.0 and tighter.verdict.min_acceptance_index == 0.85
    assert tighter.levels[0] == ClusteredParams().levels[0] and tighter.levels[1].cap_cells == 4
    with pytest.raises(ParamsError, match=re.escape("levels[1]: LevelSpec needs unknown_cap_cells")):
        overlaid(
            ClusteredParams(),
            {
                "levels": [
                    coarse,
                    {"cell_m": 0.05, "cap_cells": 4, "max_occupied_points": 9, "max_free_points": 0},
                ]
            },
        )


@pytest.mark.parametrize(
    "offset",
    [(0.15, 0.0, 0.0), (0.0, -0.2, 0.0), (0.0, 0.0, math.radians(1.0)), (0.1, 0.08, math.radians(-1))],
)
def test_a_transform_its_maps_moved_under_is_re_aligned_near_the_truth(pair, offset):
    """A committed transform off by what a loop closure moves a map between two rechecks
    (0.1-0.2 m, 1-1.5 deg) is re-aligned on the maps: the search near it finds the truth,
    and it supersedes."""
    (map_a, geom_a, *_), (map_b, geom_b, *_), T_true = pair
    verdict = GlobalSearchParams().verdict
    stored = compose(T_true, np.array(offset))
    at_stored = STRATEGIES["global"].verify(map_a, geom_a, map_b, geom_b, stored, GlobalSearchParams())
    params = RefineParams()
    found = refined(map_a, geom_a, map_b, geom_b, stored, params, verdict, np.random.default_rng(0))
    assert found.decision.accepted, found.decision.reason
    metres, degrees = transform_error(found.decision.T_a_b, T_true)
    assert metres < 0.05 and degrees < 0.5, (metres, degrees)
    assert found.shift_m > params.min_shift_m and found.better_than(at_stored, params)


def test_a_transform_that_fits_is_not_re_aligned(pair):
    (map_a, geom_a, *_), (map_b, geom_b, *_), T_true = pair
    params = GlobalSearchParams()
    at_stored = STRATEGIES["global"].verify(map_a, geom_a, map_b, geom_b, T_true, params)
    found = refined(
        map_a, geom_a, map_b, geom_b, T_true, RefineParams(), params.verdict, np.random.default_rng(0)
    )
    assert found.decision.accepted and found.shift_m <= RefineParams().min_shift_m, found.shift_m
    assert not found.better_than(at_stored, RefineParams())


def test_a_wrong_transform_is_not_walked_to_the_truth(pair):
    """1.5 m off (the recheck's wrong edge): the truth lies outside the gate, so nothing
    that supersedes is found (the edge is left to be undone)."""
    (map_a, geom_a, *_), (map_b, geom_b, *_), T_true = pair
    params = GlobalSearchParams()
    stored = compose(T_true, np.array([1.5, 0.0, 0.0]))
    at_stored = STRATEGIES["global"].verify(map_a, geom_a, map_b, geom_b, stored, params)
    for seed in range(3):
        found = refined(
            map_a, geom_a, map_b, geom_b, stored, RefineParams(), params.verdict, np.random.default_rng(seed)
        )
        assert not found.better_than(at_stored, RefineParams()), (found.shift_m, found.decision.reason)
        assert transform_error(found.decision.T_a_b, T_true)[0] > 0.5


def test_refine_params_need_a_level_per_walk_and_a_shift_window():
    with pytest.raises(ParamsError):
        RefineParams(min_shift_m=-1.0)
    with pytest.raises(ValueError, match="levels"):
        RefineParams(levels=RefineParams().levels[:1])


# global's params with the wall contradictions judged near the path (off by default)
NEAR_PATH = replace(
    GlobalSearchParams(), verdict=replace(GlobalSearchParams().verdict, observed_within_m=1.5)
)


def test_the_contradictions_near_the_path_are_off_by_default(pair):
    (map_a, geom_a, *_), (map_b, geom_b, *_), T_true = pair
    strategy, params = STRATEGIES["global"], GlobalSearchParams()
    with_path = strategy.verify(map_a, geom_a, map_b, geom_b, T_true, params, _path(pair[0]))
    assert with_path.evidence == strategy.verify(map_a, geom_a, map_b, geom_b, T_true, params).evidence


def _path(robot_map_) -> np.ndarray:
    """Where a synthetic map's robot stood: its views, in its map frame."""
    _, _, T_map_world, views = robot_map_
    return transform_points(T_map_world, np.asarray(views)[:, :2])


def _see_through(pair, within_m: float):
    """Map b with a wall it saw where a saw free space farther than ``within_m`` from every
    view of a (a pane a's long rays crossed, an object moved): b's cells there made walls."""
    (map_a, geom_a, *_), (map_b, geom_b, *_), T_true = pair
    rows, cols = np.nonzero(free_mask(map_a))
    free_a = geom_a.center_of(rows, cols)
    far = np.min(np.linalg.norm(free_a[:, None] - _path(pair[0])[None], axis=2), axis=1) > within_m + 0.5
    in_b = transform_points(inverse(T_true), free_a[far])
    col = np.floor((in_b[:, 0] - geom_b.origin_x) / geom_b.resolution).astype(int)
    row = np.floor((in_b[:, 1] - geom_b.origin_y) / geom_b.resolution).astype(int)
    keep = (col >= 0) & (col < geom_b.cols) & (row >= 0) & (row < geom_b.rows)
    row, col = row[keep], col[keep]
    pick = (row % 12 == 0) & free_mask(map_b[row, col])  # thin lines across b's free space
    changed = map_b.copy()
    changed[row[pick], col[pick]] = 100
    return changed


def test_walls_in_free_space_seen_only_from_afar_do_not_refuse_a_right_merge(pair):
    """The wall contradictions with the judging robot's path count only where it has been
    (within 1.5 m): walls of the other map across free space a saw only from afar (see-through
    or changed places) refuse the right merge when every cell counts, not with the path; a
    wrong transform is still refused, with the path as without."""
    (map_a, geom_a, *_), (_, geom_b, *_), T_true = pair
    map_b = _see_through(pair, NEAR_PATH.verdict.observed_within_m)
    params, path = NEAR_PATH, _path(pair[0])
    strategy = STRATEGIES["global"]
    everywhere = strategy.verify(map_a, geom_a, map_b, geom_b, T_true, params)
    near_path = strategy.verify(map_a, geom_a, map_b, geom_b, T_true, params, path)
    assert not everywhere.accepted and "contradictions" in everywhere.reason, everywhere.reason
    assert near_path.accepted, near_path.reason
    assert near_path.evidence.wall_contradiction_rate < 0.05 < everywhere.evidence.wall_contradiction_rate
    for miss in ([0.5, 0.0, 0.0], [0.0, -0.5, 0.0], [0.0, 0.0, math.radians(10)]):
        wrong = strategy.verify(map_a, geom_a, map_b, geom_b, compose(T_true, np.array(miss)), params, path)
        assert not wrong.accepted, (miss, wrong.reason)


def test_without_enough_wall_near_the_path_every_cell_counts(pair):
    """A path that sees too little of b's walls near it (a single point far from them)
    leaves the evidence as without a path."""
    (map_a, geom_a, *_), (map_b, geom_b, *_), T_true = pair
    params = NEAR_PATH
    strategy = STRATEGIES["global"]
    plain = strategy.verify(map_a, geom_a, map_b, geom_b, T_true, params)
    far = strategy.verify(map_a, geom_a, map_b, geom_b, T_true, params, np.array([[1e3, 1e3]]))
    assert far.evidence == plain.evidence


def test_meeting_contradictions_judge_the_transform_where_the_robots_met(pair):
    (map_a, geom_a, T_a_world, _), (map_b, geom_b, _, views_b), T_true = pair
    meeting_a = transform_points(T_a_world, views_b[-1][None, :2])[0]
    params = ClusteredParams()
    right = meeting_contradictions(map_a, geom_a, map_b, geom_b, T_true, meeting_a, params)
    off = compose(np.array([0.6, 0.0, 0.0]), T_true)  # b's walls 0.6 m off in frame a
    wrong = meeting_contradictions(map_a, geom_a, map_b, geom_b, off, meeting_a, params)
    assert right <= params.verdict.max_wall_contradiction_rate < wrong
    far = meeting_a + 100.0  # no map within the disc: nothing to judge
    assert math.isnan(meeting_contradictions(map_a, geom_a, map_b, geom_b, T_true, far, params))
    evidence = replace(
        STRATEGIES["clustered"].verify(map_a, geom_a, map_b, geom_b, T_true, params).evidence,
        meeting_contradiction_rate=wrong,
    )
    assert judge(evidence, params.verdict) == (
        False,
        f"contradicts the maps where the robots met: wall contradictions {wrong:.3f} > 0.2",
    )


def _office_r1_r4():
    """Robot r1's and r4's maps when r1 proposed their merge in the office (8 robots,
    lockstep, seed 1, at 3c9cbb9: 214.7 sim s), r1's prior from localizing r4, and the
    transform r1's search found and the two committed (0.67 m and 2.8 deg off where the
    robots met: r4's map is bent there, 2 deg from its older part, which most of the 672 m2
    overlap holds)."""
    data = np.load(Path(__file__).parents[2] / "data" / "merges" / "office-r1-r4-214s.npz")
    res = float(data["resolution"])
    maps = []
    for which in ("a", "b"):
        occupancy = data[f"map_{which}"]
        maps += [occupancy, GridGeometry(res, *data[f"origin_{which}"], *occupancy.shape)]
    sigma_xy, sigma_theta = data["sigmas"]
    prior = MeetingPrior(data["T_a_b_guess"], sigma_xy, sigma_theta, data["meeting_xy_a"])
    return maps, prior, data["T_a_b_committed"], [int(v) for v in data["rng_seed"]]


def test_clustered_rejects_a_fit_of_the_whole_overlap_that_is_wrong_where_the_robots_met():
    (map_a, geom_a, map_b, geom_b), prior, committed, seed = _office_r1_r4()
    params = ClusteredParams()
    decision = STRATEGIES["clustered"].propose(
        map_a, geom_a, map_b, geom_b, prior, params, np.random.default_rng(seed)
    )
    np.testing.assert_allclose(decision.T_a_b, committed, atol=1e-6)  # the search is as it was
    assert not decision.accepted
    assert decision.reason.startswith("contradicts the maps where the robots met")
    # every other test passes: on the whole overlap this transform is the best fit
    whole = replace(decision.evidence, meeting_contradiction_rate=math.nan)
    assert judge(whole, params.verdict)[0]
    # where the robots met, the localization's transform fits
    at_guess = meeting_contradictions(
        map_a, geom_a, map_b, geom_b, prior.T_a_b_guess, prior.meeting_xy_a, params
    )
    assert (
        at_guess <= params.verdict.max_wall_contradiction_rate < decision.evidence.meeting_contradiction_rate
    )
