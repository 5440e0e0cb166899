"""Adaptive random walk search: recovers planted transforms, stays inside its gate."""

import math
from typing import NamedTuple

import numpy as np
import pytest

from agent.core.align.distance_maps import map_levels
from agent.core.align.search import GaussianGate, SearchParams, UniformBox, search, state_of, transforms_of
from agent.core.align.strategies import BasicParams, ClusteredParams
from protocol.grid import GridGeometry
from protocol.se2 import inverse, transform_points, wrap
from tests.harness.synthmaps import map_from_views, resampled_copy, transform_error, viewpoints
from worldsim.floorplan import load_world

T_TRUE = np.array([3.0, -2.0, 2.3])  # planted T_a_b


class PlantedPair(NamedTuple):
    map_a: np.ndarray
    geom_a: GridGeometry
    map_b: np.ndarray  # map a moved by T_TRUE into frame b
    geom_b: GridGeometry


@pytest.fixture(scope="module")
def planted() -> PlantedPair:
    """Map a of part of area2 and b: a rotated, translated, cropped, noisy copy of it."""
    rng = np.random.default_rng(7)
    plan = load_world("area2")
    views = viewpoints(plan, (10.0, 12.0), 6.0, 50, rng)
    map_a, geom_a = map_from_views(plan, views, inverse(views[0]), rng)
    centre_a = np.array(
        [
            geom_a.origin_x + geom_a.cols * geom_a.resolution / 2,
            geom_a.origin_y + geom_a.rows * geom_a.resolution / 2,
        ]
    )
    centre_b = transform_points(inverse(T_TRUE), centre_a[None])[0]
    map_b, geom_b = resampled_copy(map_a, geom_a, T_TRUE, centre_b, 9.0, 7.0, 0.01, rng)
    return PlantedPair(map_a, geom_a, map_b, geom_b)


def _box_of(levels_a, levels_b):
    walls_a = levels_a[-1].occupied_points
    pivot = levels_b[-1].occupied_points.mean(axis=0)
    return UniformBox(pivot, walls_a.min(axis=0) - 2.0, walls_a.max(axis=0) + 2.0)


def _gate_around(pivot: np.ndarray, state: np.ndarray) -> GaussianGate:
    """The clustered gate (0.35 m, 0.05 rad, 3 sigmas) around ``state`` (qx m, qy m, theta rad)."""
    return GaussianGate(
        pivot_b=pivot,
        center_a=state[:2],
        theta_rad=float(state[2]),
        sigma_xy_m=0.35,
        sigma_theta_rad=0.05,
        radius_sigmas=3.0,
    )


@pytest.mark.parametrize("seed", [0, 1])
def test_random_walk_over_the_whole_space_recovers_a_planted_transform(planted, seed):
    map_a, geom_a, map_b, geom_b = planted
    specs = BasicParams().levels
    levels_a, levels_b = map_levels(map_a, geom_a, specs), map_levels(map_b, geom_b, specs)
    found = search(
        levels_a, levels_b, _box_of(levels_a, levels_b), SearchParams(), np.random.default_rng(seed)
    )
    metres, degrees = transform_error(found.T_a_b, T_TRUE)
    assert metres < 0.1 and degrees < 1.0
    assert found.ambiguity_margin > 0.2  # nothing else fits nearly as well
    assert math.isnan(found.prior_sigmas)
    assert found.evaluated >= SearchParams().initial_samples


def test_gated_walk_recovers_from_an_offset_prior(planted):
    map_a, geom_a, map_b, geom_b = planted
    specs = ClusteredParams().levels
    levels_a, levels_b = map_levels(map_a, geom_a, specs), map_levels(map_b, geom_b, specs)
    pivot = levels_b[-1].occupied_points.mean(axis=0)
    guess = state_of(T_TRUE, pivot) + np.array([0.3, -0.2, math.radians(3)])
    gate = _gate_around(pivot, guess)
    found = search(levels_a, levels_b, gate, ClusteredParams().search, np.random.default_rng(0))
    metres, degrees = transform_error(found.T_a_b, T_TRUE)
    assert metres < 0.1 and degrees < 1.0
    assert found.prior_sigmas < 2.0


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_gated_walk_never_leaves_its_gate(planted, seed):
    map_a, geom_a, map_b, geom_b = planted
    specs = ClusteredParams().levels
    levels_a, levels_b = map_levels(map_a, geom_a, specs), map_levels(map_b, geom_b, specs)
    pivot = levels_b[-1].occupied_points.mean(axis=0)
    wrong = state_of(T_TRUE, pivot) + np.array([2.5, 0.0, 0.0])  # the truth lies outside
    gate = _gate_around(pivot, wrong)
    found = search(levels_a, levels_b, gate, ClusteredParams().search, np.random.default_rng(seed))
    assert gate.contains(state_of(found.T_a_b, pivot)[None])[0]
    assert found.prior_sigmas <= 3.0
    assert transform_error(found.T_a_b, T_TRUE)[0] > 1.0


def test_square_room_is_ambiguous_under_rotation():
    room = np.full((90, 90), -1, np.int8)
    room[5:85, 5:85] = 0
    for edge in (5, 84):
        room[edge, 5:85] = 100
        room[5:85, edge] = 100
    geom = GridGeometry(0.05, 0.0, 0.0, 90, 90)
    specs = BasicParams().levels
    levels = map_levels(room, geom, specs)
    found = search(levels, levels, _box_of(levels, levels), SearchParams(), np.random.default_rng(0))
    assert found.runner_up_T_a_b is not None
    assert found.ambiguity_margin < 0.05  # a quarter turn fits as well


def test_gaussian_gate_samples_the_prior_and_cuts_it_at_its_radius():
    gate = GaussianGate(
        pivot_b=np.array([1.0, 2.0]),
        center_a=np.array([-3.0, 4.0]),
        theta_rad=3.1,
        sigma_xy_m=0.35,
        sigma_theta_rad=0.05,
        radius_sigmas=3.0,
    )
    states = gate.sample(20000, np.random.default_rng(0))
    assert np.all(gate.contains(states)) and np.all(gate.sigmas(states) <= 3.0)
    np.testing.assert_allclose(states[:, :2].mean(axis=0), [-3.0, 4.0], atol=0.01)
    np.testing.assert_allclose(states[:, :2].std(axis=0), 0.35, rtol=0.05)
    assert abs(float(np.mean(wrap(states[:, 2] - 3.1)))) < 0.002  # heading wraps around pi
    assert not gate.contains(np.array([[-3.0 + 1.1, 4.0, 3.1]]))[0]  # 3.14 sigmas out
    assert gate.contains(np.array([[-3.0, 4.0, 3.1 + 0.14]]))[0]  # 2.8 sigmas


def test_uniform_box_covers_its_box_and_all_headings():
    box = UniformBox(np.zeros(2), np.array([-1.0, 2.0]), np.array([3.0, 5.0]))
    states = box.sample(5000, np.random.default_rng(0))
    assert np.all(box.contains(states))
    assert states[:, 0].min() < -0.9 and states[:, 0].max() > 2.9
    assert states[:, 2].min() < -3.0 and states[:, 2].max() > 3.0
    assert not box.contains(np.array([[3.5, 3.0, 0.0]]))[0]


def test_states_and_transforms_round_trip():
    pivot = np.array([2.0, -1.0])
    T = np.array([0.5, 1.5, -2.0])
    state = state_of(T, pivot)
    np.testing.assert_allclose(state[:2], transform_points(T, pivot[None])[0])
    np.testing.assert_allclose(transforms_of(state[None], pivot)[0], T, atol=1e-12)


def test_bad_params_and_levels_are_clear_errors(planted):
    with pytest.raises(ValueError, match="walkers"):
        SearchParams(initial_samples=10, walkers=20)
    with pytest.raises(ValueError, match="survivors"):
        SearchParams(iterations=(10, 10), survivors=(4,))
    with pytest.raises(ValueError, match="sigmas"):
        GaussianGate(
            pivot_b=np.zeros(2),
            center_a=np.zeros(2),
            theta_rad=0.0,
            sigma_xy_m=0.0,
            sigma_theta_rad=0.1,
            radius_sigmas=3.0,
        )
    map_a, geom_a, _, _ = planted
    levels = map_levels(map_a, geom_a, ClusteredParams().levels)
    with pytest.raises(ValueError, match="levels per map"):
        search(levels, levels, _box_of(levels, levels), SearchParams(), np.random.default_rng(0))
