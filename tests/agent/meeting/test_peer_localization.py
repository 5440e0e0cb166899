"""Partial localization of a peer: the particle filter finds a peer in my map (area1's walls,
my map in a frame of its own), refuses scans from elsewhere or from unmapped space, does not
claim convergence in a symmetric corridor, is deterministic, and rejects bad input."""

from __future__ import annotations

import math

import numpy as np
import pytest

from agent.core.meeting.peer_localization import (
    MeetingPrior,
    PeerLocParams,
    PeerScan,
    Sighting,
    localize_peer,
    meeting_prior,
)
from agent.core.slam.mapping import LogOddsGrid, MappingParams, empty_grid, insert_scan
from agent.core.slam.matching.scan_matcher import MatchParams, field_from_grid
from protocol.se2 import between, compose, inverse, transform_points, wrap
from worldsim.floorplan import load_world
from worldsim.lidar import cast_rays
from worldsim.sensors import LaserParams, PeerParams

LASER = LaserParams()
BEAMS = LASER.beam_angles()
RANGE_MAX = LASER.range_max_m
ROBOT_RADIUS = 0.25
PARAMS = PeerLocParams()
AREA1 = load_world("area1").walls
T_WORLD_A = np.array([3.0, -2.0, 0.7])  # my map frame a in the world
# Where I drove while mapping area1 (world frame): a look around, then along y = 9 both
# ways, then two more spots.
MAPPING_POSES = (
    [(12.0, 9.0, th) for th in np.linspace(0.0, 2.0 * math.pi, 12, endpoint=False)]
    + [(x, 9.0, 0.0) for x in np.arange(6.0, 18.0, 1.0)]
    + [(x, 9.0, math.pi) for x in np.arange(6.0, 18.0, 1.0)]
    + [(8.0, 5.0, th) for th in (0.0, 1.5, 3.0, 4.5)]
    + [(15.0, 12.0, th) for th in (0.0, 1.5, 3.0, 4.5)]
)


def scan(walls, pose, rng, robots=()):
    ranges = cast_rays(pose, BEAMS, RANGE_MAX, walls, np.array(robots, float).reshape(-1, 2), ROBOT_RADIUS)
    hit = ranges < RANGE_MAX
    ranges[hit] += rng.normal(0.0, LASER.range_noise_std_m, hit.sum())
    return np.minimum(ranges, RANGE_MAX)


def build_map(walls, poses_world, T_world_map, seed=0):
    rng = np.random.default_rng(seed)
    grid = empty_grid(0.05, (0.0, 0.0), 6.0)
    for pose in poses_world:
        grid, _ = insert_scan(
            grid,
            compose(inverse(T_world_map), np.array(pose)),
            scan(walls, pose, rng),
            BEAMS,
            RANGE_MAX,
            MappingParams(),
        )
    return grid, field_from_grid(grid, MatchParams())


@pytest.fixture(scope="module")
def area1_map():
    return build_map(AREA1, MAPPING_POSES, T_WORLD_A)


def drive_to(end_pose, n_scans, v, w):
    """True poses of B at 10 Hz (oldest first) of a constant-twist drive ending at ``end_pose``."""
    poses = [np.array(end_pose, float)]
    for _ in range(n_scans - 1):
        poses.insert(0, compose(poses[0], inverse(np.array([0.1 * v, 0.0, 0.1 * w]))))
    return poses


def meeting(
    walls, A_world, B_world, seed, *, n_scans=10, v=0.3, w=0.2, scans_from=None, T_world_map=T_WORLD_A
):
    """What I (A) have at a meeting with B: my pose in my map, my sighting of B (noisy, as
    worldsim's detector), B's noisy-odometry scans (taken along ``scans_from``'s drive if
    given: B really elsewhere), the bearing at which B sees me, and B's true pose in my map."""
    rng = np.random.default_rng(seed)
    peer = PeerParams()
    true = drive_to(B_world, n_scans, v, w)
    scanned = true if scans_from is None else drive_to(scans_from, n_scans, v, w)
    odom = [np.array([1.0, 2.0, 0.3])]  # B's own odometry frame
    for before, after in zip(scanned[:-1], scanned[1:], strict=True):
        odom.append(compose(odom[-1], between(before, after) + rng.normal(0.0, [0.005, 0.005, 0.003])))
    scans = [
        PeerScan(scan(walls, pose, rng, [A_world[:2]]), BEAMS, RANGE_MAX, o)
        for pose, o in zip(scanned, odom, strict=True)
    ]
    delta = np.array(B_world[:2], float) - np.array(A_world[:2], float)
    range_m = math.hypot(delta[0], delta[1]) + rng.normal(0.0, peer.range_noise_std_m)
    bearing = float(
        wrap(math.atan2(delta[1], delta[0]) - A_world[2] + rng.normal(0.0, peer.bearing_noise_std_rad))
    )
    seen_by_B = float(
        wrap(math.atan2(-delta[1], -delta[0]) - B_world[2] + rng.normal(0.0, peer.bearing_noise_std_rad))
    )
    T_a_A = compose(inverse(T_world_map), np.array(A_world, float))
    T_a_B_true = compose(inverse(T_world_map), np.array(B_world, float))
    return T_a_A, range_m, bearing, scans, seen_by_B, T_a_B_true


def pose_error(T_true, T_est):
    err = between(T_true, T_est)
    return math.hypot(err[0], err[1]), math.degrees(abs(float(err[2])))


CASES = [
    ((12.0, 9.0, 0.5), (14.0, 10.0, 2.0)),
    ((12.0, 9.0, 0.0), (10.0, 8.0, -1.0)),
    ((8.0, 5.0, 1.0), (9.0, 7.0, 2.5)),
    ((15.0, 12.0, 3.0), (13.0, 11.5, 0.3)),
    ((6.0, 9.0, 0.0), (8.5, 9.5, 1.2)),
]


@pytest.mark.parametrize("A_world, B_world", CASES)
def test_localizes_a_peer_converged_and_consistent(area1_map, A_world, B_world):
    grid, field = area1_map
    T_a_A, range_m, bearing, scans, _, T_a_B_true = meeting(AREA1, A_world, B_world, seed=3)
    fix = localize_peer(
        grid, field, Sighting(T_a_A, range_m, bearing), scans, PARAMS, np.random.default_rng(1)
    )
    error_m, error_deg = pose_error(T_a_B_true, fix.T_a_B)
    assert error_m < 0.1 and error_deg < 2.0, (error_m, error_deg)
    assert fix.converged and fix.consistent and fix.usable and fix.reason == "ok"
    assert fix.quality >= PARAMS.min_quality and 1.0 <= fix.n_eff <= PARAMS.n_particles
    std_xy = math.sqrt(np.linalg.eigvalsh(fix.cov[:2, :2]).max())
    assert error_m < 3.0 * std_xy + 0.02  # the spread is not overconfident


def test_localizes_a_peer_that_sees_me_close_up(area1_map):
    """B faces me from 1 m: my body fills many of its beams and is not in my map; those
    count as hits, so the match is as tight and clean as without me in the way."""
    grid, field = area1_map
    A_world, B_world = (12.0, 9.0, 0.0), (13.0, 9.2, math.pi)
    T_a_A, range_m, bearing, scans, _, T_a_B_true = meeting(AREA1, A_world, B_world, seed=5, v=0.0, w=0.0)
    on_me = (
        np.abs(
            cast_rays(B_world, BEAMS, RANGE_MAX, AREA1, np.array([A_world[:2]]), ROBOT_RADIUS)
            - cast_rays(B_world, BEAMS, RANGE_MAX, AREA1)
        )
        > 1e-9
    )
    assert on_me.mean() > 0.15
    fix = localize_peer(
        grid, field, Sighting(T_a_A, range_m, bearing), scans, PARAMS, np.random.default_rng(2)
    )
    error_m, error_deg = pose_error(T_a_B_true, fix.T_a_B)
    assert fix.usable and error_m < 0.03 and error_deg < 1.0, (fix.reason, error_m, error_deg)
    assert fix.quality > 0.95


def test_sighting_at_an_earlier_scan(area1_map):
    """The sighting belongs to B's first scan; the fix is still B's pose at its last scan."""
    grid, field = area1_map
    A_world, B_world = (12.0, 9.0, 0.5), (14.0, 10.0, 2.0)
    T_a_A, _, _, scans, _, T_a_B_true = meeting(AREA1, A_world, B_world, seed=4, v=0.5, w=0.3)
    delta = drive_to(B_world, len(scans), 0.5, 0.3)[0][:2] - np.array(A_world[:2])
    sighting = Sighting(
        T_a_A, math.hypot(*delta), float(wrap(math.atan2(delta[1], delta[0]) - A_world[2])), index=0
    )
    fix = localize_peer(grid, field, sighting, scans, PARAMS, np.random.default_rng(3))
    error_m, error_deg = pose_error(T_a_B_true, fix.T_a_B)
    assert fix.usable and error_m < 0.1 and error_deg < 2.0, (fix.reason, error_m, error_deg)


@pytest.mark.parametrize(
    "really_at", [(3.0, 3.0, 1.0), (10.0, 15.0, -1.0), (14.0, 6.0, 0.3), (16.0, 9.0, 1.5), (22.0, 5.0, 2.5)]
)
def test_scans_from_elsewhere_are_not_consistent(area1_map, really_at):
    grid, field = area1_map
    T_a_A, range_m, bearing, scans, _, _ = meeting(
        AREA1, (12.0, 9.0, 0.5), (14.0, 10.0, 2.0), seed=6, scans_from=really_at
    )
    fix = localize_peer(
        grid, field, Sighting(T_a_A, range_m, bearing), scans, PARAMS, np.random.default_rng(4)
    )
    assert not fix.consistent and not fix.usable and fix.reason != "ok"


def test_peer_in_an_unmapped_part_of_my_map_is_not_consistent(area1_map):
    grid, _ = area1_map
    g = grid.geometry
    rows, cols = np.indices(g.shape)
    centres_world = transform_points(T_WORLD_A, g.center_of(rows.ravel(), cols.ravel()))
    logodds = np.where((centres_world[:, 0] > 14.5).reshape(g.shape), np.float32(0.0), grid.logodds)
    cut = LogOddsGrid(g, logodds.astype(np.float32))
    field = field_from_grid(cut, MatchParams())
    for B_world in [(16.5, 8.0, -0.5), (17.0, 12.0, 1.0)]:
        T_a_A, range_m, bearing, scans, _, _ = meeting(AREA1, (13.0, 9.0, 0.0), B_world, seed=7)
        fix = localize_peer(
            cut, field, Sighting(T_a_A, range_m, bearing), scans, PARAMS, np.random.default_rng(5)
        )
        assert not fix.consistent and "mapped space" in fix.reason


@pytest.fixture(scope="module")
def corridor():
    """A straight corridor 2 m wide and 40 m long (its ends beyond the laser's reach), mapped
    along its axis in both directions; the map frame is the world frame."""
    walls = np.array([(-20.0, -1.0, 20.0, -1.0), (-20.0, 1.0, 20.0, 1.0)])
    poses = [(x, 0.0, th) for x in np.arange(-12.0, 12.1, 1.0) for th in (0.0, math.pi)]
    return walls, *build_map(walls, poses, np.zeros(3))


@pytest.mark.parametrize(
    "A_world, B_world", [((0.0, 0.0, 0.0), (3.0, 0.0, 0.0)), ((0.0, 0.0, 0.3), (-2.5, 0.0, math.pi))]
)
def test_symmetric_corridor_heading_is_ambiguous_unless_the_peer_saw_me(corridor, A_world, B_world):
    """B on the axis facing away from me: its scan fits the corridor both ways round, so the
    filter must not claim convergence; the bearing at which B saw me resolves it."""
    walls, grid, field = corridor
    T_a_A, range_m, bearing, scans, seen_by_B, T_a_B_true = meeting(
        walls, A_world, B_world, seed=8, w=0.0, T_world_map=np.zeros(3)
    )
    fix = localize_peer(
        grid, field, Sighting(T_a_A, range_m, bearing), scans, PARAMS, np.random.default_rng(6)
    )
    assert not fix.converged and not fix.usable and "heading std" in fix.reason
    assert math.sqrt(fix.cov[2, 2]) > math.radians(30.0)
    told = localize_peer(
        grid,
        field,
        Sighting(T_a_A, range_m, bearing, observer_bearing_rad=seen_by_B),
        scans,
        PARAMS,
        np.random.default_rng(6),
    )
    error_m, error_deg = pose_error(T_a_B_true, told.T_a_B)
    assert told.usable and error_deg < 2.0 and error_m < 0.25, (told.reason, error_m, error_deg)


def test_deterministic_for_a_seed(area1_map):
    grid, field = area1_map
    T_a_A, range_m, bearing, scans, _, _ = meeting(AREA1, *CASES[0], seed=9)
    runs = [
        localize_peer(grid, field, Sighting(T_a_A, range_m, bearing), scans, PARAMS, np.random.default_rng(s))
        for s in (11, 11, 12)
    ]
    np.testing.assert_array_equal(runs[0].T_a_B, runs[1].T_a_B)
    np.testing.assert_array_equal(runs[0].cov, runs[1].cov)
    assert (runs[0].quality, runs[0].n_eff, runs[0].reason) == (
        runs[1].quality,
        runs[1].n_eff,
        runs[1].reason,
    )
    assert not np.array_equal(runs[0].cov, runs[2].cov)
    assert pose_error(runs[0].T_a_B, runs[2].T_a_B)[0] < 0.05


def test_meeting_prior_maps_peer_map_into_mine(area1_map):
    grid, field = area1_map
    A_world, B_world = CASES[1]
    T_a_A, range_m, bearing, scans, _, T_a_B_true = meeting(AREA1, A_world, B_world, seed=10)
    fix = localize_peer(
        grid, field, Sighting(T_a_A, range_m, bearing), scans, PARAMS, np.random.default_rng(7)
    )
    T_world_b = np.array([-4.0, 7.0, -2.1])  # B's map frame in the world
    T_b_B = compose(inverse(T_world_b), np.array(B_world))
    prior = meeting_prior(fix, T_b_B, PARAMS)
    assert isinstance(prior, MeetingPrior)
    T_a_b_true = compose(inverse(T_WORLD_A), T_world_b)
    np.testing.assert_allclose(prior.meeting_xy_a, fix.T_a_B[:2])
    moved = transform_points(prior.T_a_b_guess, T_b_B[None, :2])[0]  # B's position, via the guess
    assert np.linalg.norm(moved - T_a_B_true[:2]) < 0.1
    assert abs(float(wrap(prior.T_a_b_guess[2] - T_a_b_true[2]))) < math.radians(2.0)
    assert prior.sigma_xy_m >= PARAMS.min_prior_sigma_xy_m
    assert prior.sigma_theta_rad >= PARAMS.min_prior_sigma_theta_rad


def test_meeting_prior_refuses_an_unusable_fix(corridor):
    walls, grid, field = corridor
    T_a_A, range_m, bearing, scans, _, _ = meeting(
        walls, (0.0, 0.0, 0.0), (3.0, 0.0, 0.0), seed=8, w=0.0, T_world_map=np.zeros(3)
    )
    fix = localize_peer(
        grid, field, Sighting(T_a_A, range_m, bearing), scans, PARAMS, np.random.default_rng(6)
    )
    with pytest.raises(ValueError, match="not usable"):
        meeting_prior(fix, np.zeros(3), PARAMS)


def test_bad_input_raises_one_line_value_errors(area1_map):
    grid, field = area1_map
    T_a_A, range_m, bearing, scans, _, _ = meeting(AREA1, *CASES[0], seed=1, n_scans=2)
    rng = np.random.default_rng(0)
    other_field = field_from_grid(empty_grid(0.05, (0.0, 0.0), 1.0), MatchParams())

    def call(sighting=None, **changes):
        args = dict(grid=grid, field=field, peer_scans=scans, params=PARAMS, rng=rng)
        args.update(changes)
        seen = dict(T_a_A=T_a_A, range_m=range_m, bearing_rad=bearing)
        seen.update(sighting or {})
        return localize_peer(sighting=Sighting(**seen), **args)

    usable = localize_peer(grid, field, Sighting(T_a_A, range_m, bearing), scans, PARAMS, rng)
    assert usable.usable
    bad = [
        lambda: call({"T_a_A": [0.0, np.nan, 0.0]}),
        lambda: call({"T_a_A": np.zeros((3, 3))}),
        lambda: call({"range_m": -1.0}),
        lambda: call({"range_m": math.inf}),
        lambda: call({"bearing_rad": math.nan}),
        lambda: call(peer_scans=[]),
        lambda: call(peer_scans=[(1.0, 2.0)]),
        lambda: call(field=other_field),
        lambda: call({"index": 2}),
        lambda: call({"observer_bearing_rad": math.nan}),
        lambda: PeerScan(np.ones(3), np.ones(4), 10.0, np.zeros(3)),
        lambda: PeerScan(np.ones(3), np.ones(3), 0.0, np.zeros(3)),
        lambda: PeerScan(np.ones(3), np.ones(3), 10.0, np.zeros(2)),
        lambda: PeerScan(np.array([1.0, np.nan]), np.ones(2), 10.0, np.zeros(3)),
        lambda: PeerLocParams(n_particles=0),
        lambda: PeerLocParams(hit_sigma_m=0.0),
        lambda: PeerLocParams(min_quality=1.5),
        lambda: PeerLocParams(unmapped_likelihood=2.0),
        lambda: meeting_prior(usable, [0.0, 0.0], PARAMS),
        lambda: meeting_prior(usable, [0.0, math.inf, 0.0], PARAMS),
    ]
    for make in bad:
        with pytest.raises(ValueError) as info:
            make()
        assert "\n" not in str(info.value) and str(info.value)
