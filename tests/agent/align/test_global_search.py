"""The ``global`` strategy: planted transforms recovered from no prior, unrelated maps
refused, verification (its coarse hypotheses on their own: test_hypotheses.py)."""

import math

import numpy as np
import pytest

from agent.core.align import STRATEGIES
from agent.core.align.global_search import (
    PSEUDO_OCCUPANCY_VERDICT,
    ROBOT_MAP_VERDICT,
    GlobalSearchParams,
    GlobalSearchStrategy,
)
from protocol.grid import GridGeometry
from protocol.se2 import compose, inverse, transform_points, wrap
from tests.harness.synthmaps import known_centre, resampled_copy, robot_map, transform_error
from worldsim.floorplan import load_world


def test_registered_with_the_merge_strategy_protocol():
    strategy = STRATEGIES["global"]
    assert isinstance(strategy, GlobalSearchStrategy) and strategy.name == "global"
    assert isinstance(strategy.params_type(), GlobalSearchParams)
    assert GlobalSearchParams().verdict == ROBOT_MAP_VERDICT


def test_recovers_a_planted_transform_from_no_prior(pair):
    (map_a, geom_a, *_), (map_b, geom_b, *_), T_true = pair
    assert abs(math.degrees(float(wrap(T_true[2])))) > 20.0  # the frames differ by a real turn
    strategy = STRATEGIES["global"]
    for seed in range(2):
        decision = strategy.propose(
            map_a, geom_a, map_b, geom_b, None, GlobalSearchParams(), np.random.default_rng(seed)
        )
        metres, degrees = transform_error(decision.T_a_b, T_true)
        assert metres < 0.1 and degrees < 1.0, (metres, degrees)
        assert decision.accepted, decision.reason
        e = decision.evidence
        assert e.ambiguity_margin >= ROBOT_MAP_VERDICT.min_ambiguity_margin and e.candidates_evaluated > 0
        assert math.isnan(e.prior_sigmas)


def test_recovers_a_copy_turned_by_any_heading(pair):
    """A cropped, noisy copy of map a seen from a frame turned by 137 degrees."""
    (map_a, geom_a, *_), _, _ = pair
    T_a_b = np.array([9.0, 11.0, math.radians(137.0)])
    centre_b = transform_points(inverse(T_a_b), known_centre(map_a, geom_a)[None] + 0.5)[0]
    map_b, geom_b = resampled_copy(map_a, geom_a, T_a_b, centre_b, 5.0, 4.5, 0.01, np.random.default_rng(3))
    decision = STRATEGIES["global"].propose(
        map_a, geom_a, map_b, geom_b, None, GlobalSearchParams(), np.random.default_rng(0)
    )
    metres, degrees = transform_error(decision.T_a_b, T_a_b)
    assert metres < 0.1 and degrees < 1.0, (metres, degrees)
    assert decision.accepted, decision.reason


def test_refuses_unrelated_maps(pair, area2):
    (map_a, geom_a, *_), _, _ = pair
    cases = [(map_a, geom_a) + robot_map(load_world("area1"), (12.0, 9.0), 4.0, 40, 5)[:2]]
    room_a = robot_map(area2, (3.0, 2.5), 1.2, 15, 3)  # two different rooms of area2
    room_b = robot_map(area2, (26.0, 2.5), 1.2, 15, 4)
    cases.append(room_a[:2] + room_b[:2])
    for first, first_geom, other, other_geom in cases:
        for seed in range(2):
            decision = STRATEGIES["global"].propose(
                first, first_geom, other, other_geom, None, GlobalSearchParams(), np.random.default_rng(seed)
            )
            assert not decision.accepted, decision.reason


def test_verify_accepts_the_truth_and_rejects_near_misses(pair):
    (map_a, geom_a, *_), (map_b, geom_b, *_), T_true = pair
    strategy, params = STRATEGIES["global"], GlobalSearchParams()
    right = strategy.verify(map_a, geom_a, map_b, geom_b, T_true, params)
    assert right.accepted, right.reason
    assert math.isnan(right.evidence.ambiguity_margin) and right.evidence.candidates_evaluated == 0
    for miss in ([0.5, 0.0, 0.0], [0.0, -0.5, 0.0], [0.0, 0.0, math.radians(10)]):
        wrong = strategy.verify(map_a, geom_a, map_b, geom_b, compose(T_true, np.array(miss)), params)
        assert not wrong.accepted, (miss, wrong.reason)


def test_pseudo_occupancy_verdict_only_loosens_the_contradiction_bound():
    assert (
        PSEUDO_OCCUPANCY_VERDICT.max_wall_contradiction_rate > ROBOT_MAP_VERDICT.max_wall_contradiction_rate
    )
    fields = set(ROBOT_MAP_VERDICT.__dataclass_fields__) - {"max_wall_contradiction_rate"}
    assert all(getattr(PSEUDO_OCCUPANCY_VERDICT, f) == getattr(ROBOT_MAP_VERDICT, f) for f in fields)


def test_same_seed_same_decision(pair):
    (map_a, geom_a, *_), (map_b, geom_b, *_), _ = pair
    first, second = (
        STRATEGIES["global"].propose(
            map_a, geom_a, map_b, geom_b, None, GlobalSearchParams(), np.random.default_rng(4)
        )
        for _ in range(2)
    )
    np.testing.assert_array_equal(first.T_a_b, second.T_a_b)
    assert first.evidence == second.evidence


def test_maps_without_walls_and_bad_input(pair):
    (map_a, geom_a, *_), (map_b, geom_b, *_), T_true = pair
    strategy, params = STRATEGIES["global"], GlobalSearchParams()
    open_floor = np.where(map_b >= 0, 0, -1).astype(np.int8)
    decision = strategy.propose(map_a, geom_a, open_floor, geom_b, None, params, np.random.default_rng(0))
    assert not decision.accepted and decision.reason == "map b has no walls to match"
    assert (
        strategy.verify(map_a, geom_a, open_floor, geom_b, T_true, params).reason
        == "map b has no walls to match"
    )
    coarse = GridGeometry(0.1, geom_b.origin_x, geom_b.origin_y, geom_b.rows, geom_b.cols)
    with pytest.raises(ValueError, match="cell sizes"):
        strategy.propose(map_a, geom_a, map_b, coarse, None, params, np.random.default_rng(0))
    with pytest.raises(ValueError, match="map b: the map has no known cell"):
        strategy.propose(
            map_a, geom_a, np.full_like(map_b, -1), geom_b, None, params, np.random.default_rng(0)
        )
    with pytest.raises(ValueError, match="refined"):
        GlobalSearchParams(refined=0)
    with pytest.raises(ValueError, match="levels"):
        GlobalSearchParams(levels=GlobalSearchParams().levels[:1])
