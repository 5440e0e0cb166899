"""The ``global`` strategy and its coarse hypotheses: planted transforms recovered from no
prior, unrelated maps refused, verification, and the correlation pieces on their own."""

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
from agent.core.align.hypotheses import (
    HypothesisParams,
    SignedRaster,
    heading_candidates,
    heading_histogram,
    hypotheses,
    rotated_values,
    signed_raster,
)
from protocol.grid import GridGeometry
from protocol.se2 import compose, inverse, transform_points, wrap
from tests.harness.synthmaps import resampled_copy, robot_map
from worldsim.floorplan import load_world


def _error(T, T_true):
    e = compose(inverse(np.asarray(T_true, float)), np.asarray(T, float))
    return math.hypot(e[0], e[1]), abs(math.degrees(float(wrap(e[2]))))


def _known_centre(occupancy: np.ndarray, geometry: GridGeometry) -> np.ndarray:
    """The mean of the known cells' centres (m, the map's frame)."""
    rows, cols = np.nonzero(occupancy >= 0)
    return geometry.center_of(rows, cols).mean(axis=0)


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
        metres, degrees = _error(decision.T_a_b, T_true)
        assert metres < 0.1 and degrees < 1.0, (metres, degrees)
        assert decision.accepted, decision.reason
        e = decision.evidence
        assert e.ambiguity_margin >= ROBOT_MAP_VERDICT.min_ambiguity_margin and e.candidates_evaluated > 0
        assert math.isnan(e.prior_sigmas)


def test_recovers_a_copy_turned_by_any_heading(pair):
    """A cropped, noisy copy of map a seen from a frame turned by 137 degrees."""
    (map_a, geom_a, *_), _, _ = pair
    T_a_b = np.array([9.0, 11.0, math.radians(137.0)])
    centre_b = transform_points(inverse(T_a_b), _known_centre(map_a, geom_a)[None] + 0.5)[0]
    map_b, geom_b = resampled_copy(map_a, geom_a, T_a_b, centre_b, 5.0, 4.5, 0.01, np.random.default_rng(3))
    decision = STRATEGIES["global"].propose(
        map_a, geom_a, map_b, geom_b, None, GlobalSearchParams(), np.random.default_rng(0)
    )
    metres, degrees = _error(decision.T_a_b, T_a_b)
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
    with pytest.raises(ValueError, match="peaks_per_heading"):
        HypothesisParams(peaks_per_heading=0)


# --- the coarse stage on its own -------------------------------------------------------


def test_heading_candidates_find_a_rolled_histogram():
    rng = np.random.default_rng(0)
    hist_b = rng.random(360) ** 4
    for lag in (0, 37, 90, 271):
        theta = heading_candidates(np.roll(hist_b, lag), hist_b, 3, 0.0)
        assert math.isclose(float(theta[0]), float(wrap(math.radians(lag))), abs_tol=1e-9)
    with pytest.raises(ValueError, match="histograms differ"):
        heading_candidates(hist_b, hist_b[:180], 3, 0.0)


def _l_shaped_room(turn_rad: float) -> tuple[np.ndarray, GridGeometry]:
    """An L-shaped free room (unknown around it) turned by ``turn_rad`` about (5, 5) m."""
    geom = GridGeometry(0.05, 0.0, 0.0, 200, 200)
    rows, cols = np.mgrid[0:200, 0:200]
    local = transform_points(inverse([5.0, 5.0, turn_rad]), geom.center_of(rows.ravel(), cols.ravel()))
    inside = (np.abs(local) < 3.5).all(axis=1) & ~((local[:, 0] > 0.5) & (local[:, 1] > 0.5))
    occupancy = np.full(200 * 200, -1, np.int8)
    occupancy[inside] = 0
    return occupancy.reshape(200, 200), geom


def test_heading_histogram_turns_with_the_map():
    (still, geom), (turned, _) = _l_shaped_room(0.0), _l_shaped_room(math.radians(30.0))
    hist_still, hist_turned = (
        heading_histogram(still, geom, 0.1, 360),
        heading_histogram(turned, geom, 0.1, 360),
    )
    assert hist_still.shape == (360,) and hist_still.sum() > 0.0
    best = math.degrees(float(heading_candidates(hist_turned, hist_still, 4, 1.0)[0]))
    assert abs((best - 30.0 + 45.0) % 90.0 - 45.0) < 2.0, best  # 30 degrees, up to the right angles


def test_signed_raster_marks_free_walls_and_unknown():
    occupancy = np.full((40, 40), -1, np.int8)
    occupancy[8:32, 8:32] = 0
    occupancy[8:32, 8:11] = 100  # a wall 15 cm thick: most of its raster cells
    raster = signed_raster(occupancy, GridGeometry(0.05, 1.0, 2.0, 40, 40), 0.2, 4.0, 0)
    assert raster.cell_m == pytest.approx(0.2)
    np.testing.assert_allclose(raster.origin_xy, [1.0 + 8 * 0.05, 2.0 + 8 * 0.05])  # the known box, aligned
    assert raster.values.shape == (6, 6)
    assert np.all(raster.values[:, 0] < 0.0)  # the wall column
    assert np.all(raster.values[:, 1:] == pytest.approx(1.0))  # free
    with pytest.raises(ValueError, match="no known cell"):
        signed_raster(np.full((5, 5), -1, np.int8), GridGeometry(0.05, 0, 0, 5, 5), 0.2, 4.0, 0)


def test_rotated_values_keep_a_cell_where_the_turn_puts_it():
    values = np.zeros((10, 20), np.float32)
    values[2, 15] = 1.0
    raster = SignedRaster(values, np.array([1.0, -2.0]), 0.5)
    turned, lo = rotated_values(raster, math.pi / 2)
    row, col = np.unravel_index(np.argmax(turned), turned.shape)
    expected = transform_points([0.0, 0.0, math.pi / 2], np.array([[1.0 + 15.5 * 0.5, -2.0 + 2.5 * 0.5]]))[0]
    np.testing.assert_allclose(lo + (np.array([col, row]) + 0.5) * 0.5, expected, atol=1e-6)


def test_hypotheses_put_the_planted_transform_first(pair):
    (map_a, geom_a, *_), _, _ = pair
    T_a_b = np.array([8.0, 12.0, math.radians(-64.0)])
    centre_b = transform_points(inverse(T_a_b), _known_centre(map_a, geom_a)[None] - 0.5)[0]
    map_b, geom_b = resampled_copy(map_a, geom_a, T_a_b, centre_b, 5.0, 4.5, 0.0, np.random.default_rng(1))
    params = HypothesisParams()
    found, scores = hypotheses(map_a, geom_a, map_b, geom_b, params)
    assert 0 < len(found) <= params.headings * params.peaks_per_heading
    assert np.all(np.diff(scores) <= 0.0)
    # within the coarse stage's grain: a raster cell or two and a heading bin or two
    at_centre = transform_points(found[0], centre_b[None])[0] - transform_points(T_a_b, centre_b[None])[0]
    assert np.hypot(*at_centre) < 2.5 * params.cell_m, at_centre
    assert abs(math.degrees(float(wrap(found[0][2] - T_a_b[2])))) < 2.5
