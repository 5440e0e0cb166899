"""SLAM step: a long simulated run through a few rooms with noisy odometry and lidar."""

from __future__ import annotations

import math
import re
from dataclasses import replace

import numpy as np
import pytest

from agent.core.slam.loop_closure import LoopParams
from agent.core.slam.matching.scan_matcher import MatchParams
from agent.core.slam.pose_graph import GraphParams
from agent.core.slam.render import painted
from agent.core.slam.step import SlamParams, finished, slam_step
from agent.core.slam.submaps import SubmapParams, submap_correction
from agent.core.slam.tracking import TrackingParams
from protocol.params import ParamsError, as_dict, load_sections, overlaid, write_params_file
from protocol.se2 import between, compose, wrap
from worldsim.lidar import cast_rays

BEAMS = np.linspace(-math.pi / 2, math.pi / 2, 181)
RANGE_MAX = 10.0
DT = 0.1


def rooms_walls() -> np.ndarray:
    """A 20 x 15 m building: a west hall with a pillar and a slanted wall, two east rooms
    above each other, doors between them (x1, y1, x2, y2 in m)."""
    segments = [
        (0, 0, 20, 0),
        (20, 0, 20, 15),
        (20, 15, 0, 15),
        (0, 15, 0, 0),  # outer box
        (8, 0, 8, 3),
        (8, 4.2, 8, 10),
        (8, 11.2, 8, 15),  # west | east, two doors
        (8, 7, 13, 7),
        (14.2, 7, 20, 7),  # south-east | north-east, door
        (14, 7, 14, 11),
        (14, 12.2, 14, 15),  # north-east split, door
        (3, 9, 4, 9),
        (4, 9, 4, 10),
        (4, 10, 3, 10),
        (3, 10, 3, 9),  # pillar
        (1, 12, 3, 14),  # slanted wall
        (16, 2, 18.5, 2),
        (18.5, 2, 18.5, 3.5),  # L-shaped cabinet
        (10, 12.5, 11.5, 12.5),  # bench
    ]
    return np.array(segments, float)


WAYPOINTS = [
    (2, 2),
    (6, 2),
    (6, 6),
    (7.5, 3.6),
    (11, 3.5),
    (14, 4.5),
    (13.6, 6.0),
    (13.6, 9),
    (11, 10),
    (9, 10.6),
    (7, 10.6),
    (5, 12),
    (5, 8),
    (2, 7),
    (2, 2.5),
]


def drive(waypoints, start, speed=0.5, turn_rate=1.5, spin_ticks=45):
    """True poses at 10 Hz of a unicycle that first turns in place for ``spin_ticks`` (as an
    exploring robot looks around), then steers through ``waypoints`` (v <= speed m/s,
    |w| <= turn_rate rad/s)."""
    pose = np.array(start, float)
    poses = [pose.copy()]
    for _ in range(spin_ticks):
        pose = compose(pose, [0.0, 0.0, turn_rate * DT])
        poses.append(pose.copy())
    for wx, wy in waypoints:
        for _ in range(2000):
            dx, dy = wx - pose[0], wy - pose[1]
            if math.hypot(dx, dy) < 0.15:
                break
            err = float(wrap(math.atan2(dy, dx) - pose[2]))
            w = float(np.clip(3.0 * err, -turn_rate, turn_rate))
            v = speed * max(0.0, math.cos(err)) ** 4
            pose = (
                compose(pose, [v * DT, 0.0, w * DT])
                if abs(w) < 1e-9
                else compose(pose, [v / w * math.sin(w * DT), v / w * (1 - math.cos(w * DT)), w * DT])
            )
            poses.append(pose.copy())
    return np.array(poses)


def noisy_odometry(true_poses, rng, scale_sigma=0.03, heading_bias=0.03):
    """Odometry poses (odom frame = true start pose) whose increments carry a per-step
    multiplicative noise of ``scale_sigma`` and a systematic heading scale error."""
    odom = [np.zeros(3)]
    for a, b in zip(true_poses[:-1], true_poses[1:], strict=True):
        d = between(a, b)
        step = np.array(
            [
                d[0] * (1 + rng.normal(0, scale_sigma)),
                d[1] * (1 + rng.normal(0, scale_sigma)),
                d[2] * (1 + heading_bias + rng.normal(0, scale_sigma)) + rng.normal(0, 0.002) * abs(d[0]),
            ]
        )
        odom.append(compose(odom[-1], step))
    return np.array(odom)


def run(true_poses, odom_poses, walls, rng, params=SlamParams(), read_map=False, scan_poses=None):
    """SLAM over the run; returns SLAM poses expressed in the world frame and the final state.
    ``read_map``: read the map after every scan, as an exploring robot does; ``scan_poses``
    where each scan is taken from (default: the true poses)."""
    T_world_map = true_poses[0]  # the map frame is the odom frame at the first scan
    scan_poses = true_poses if scan_poses is None else scan_poses
    state, estimated = None, []
    for seen_from, odom in zip(scan_poses, odom_poses, strict=True):
        ranges = cast_rays(seen_from, BEAMS, RANGE_MAX, walls)
        hit = ranges < RANGE_MAX
        ranges[hit] += rng.normal(0.0, 0.02, hit.sum())
        state = slam_step(
            state, np.minimum(ranges, RANGE_MAX).astype(np.float32), BEAMS, RANGE_MAX, odom, params
        )
        if read_map:
            _ = state.grid  # as an exploring robot reads it
        estimated.append(compose(T_world_map, state.pose))
    return np.array(estimated), state


def position_errors(estimated, true_poses):
    return np.hypot(*(estimated[:, :2] - true_poses[:, :2]).T)


# Nodes at twice the default rate: on the short test loops below, tracking alone then drifts
# enough for closing the loop to show.
DENSE_NODES = dict(insert_min_distance_m=0.1, insert_min_rotation_rad=0.1)


@pytest.fixture(scope="module")
def loop_run():
    rng = np.random.default_rng(7)
    truth = drive(WAYPOINTS, (2.0, 2.0, 0.3))
    odom = noisy_odometry(truth, rng)
    estimated, state = run(truth, odom, rooms_walls(), rng, read_map=True)
    odom_in_world = compose(truth[0], odom)
    return truth, estimated, odom_in_world, state


def test_loop_through_rooms_stays_within_a_cell_while_odometry_drifts(loop_run):
    truth, estimated, odom_in_world, state = loop_run
    assert len(truth) > 300
    slam_err = position_errors(estimated, truth)
    odom_err = position_errors(odom_in_world, truth)
    slam_rmse = math.sqrt(np.mean(slam_err**2))
    odom_rmse = math.sqrt(np.mean(odom_err**2))
    assert slam_rmse <= 0.05  # ATE RMSE within one cell
    assert slam_err[-1] <= 0.05
    assert odom_rmse > 0.5 and odom_rmse > 10 * slam_rmse
    assert np.max(np.abs(wrap(estimated[:, 2] - truth[:, 2]))) < math.radians(1)
    assert state.rejected == 0


def test_the_loop_is_closed_and_closing_it_halves_the_error(loop_run):
    truth, estimated, _, state = loop_run
    assert state.loops >= 5  # the revisits were recognised
    final = compose(truth[0], state.trajectory())  # every scan at the graph's poses
    assert final.shape == truth.shape
    np.testing.assert_allclose(final[-1], estimated[-1], atol=1e-9)  # the newest pose is the online one
    assert math.sqrt(np.mean(position_errors(final, truth) ** 2)) <= 0.05
    # With loop closure off, tracking alone drifts (on DENSE_NODES).

    def rmse(e):
        return math.sqrt(np.mean(position_errors(e, truth) ** 2))

    dense = SlamParams(**DENSE_NODES)
    runs = {}
    for name, params in (("loops", dense), ("open", replace(dense, loop=LoopParams(searches_per_node=0)))):
        rng = np.random.default_rng(7)
        runs[name] = run(truth, noisy_odometry(truth, rng), rooms_walls(), rng, params)
    assert runs["open"][1].loops == 0 and runs["loops"][1].loops >= 5
    assert rmse(runs["loops"][0]) < 0.6 * rmse(runs["open"][0])


def test_finishing_solves_the_loops_still_waiting():
    # Solving is put off for the whole run; finishing takes the waiting loops in (DENSE_NODES).
    rng = np.random.default_rng(11)
    truth = drive(WAYPOINTS, (2.0, 2.0, 0.3))
    odom = noisy_odometry(truth, rng)
    never = SlamParams(graph=GraphParams(optimize_every_m=1e9), **DENSE_NODES)
    online, state = run(truth, odom, rooms_walls(), rng, never)
    assert state.graph.pending_loops == state.loops >= 5
    done = finished(state, never)
    assert done.graph.pending_loops == 0 and finished(done, never) is done

    def rmse(e):
        return math.sqrt(np.mean(position_errors(e, truth) ** 2))

    before, after = rmse(compose(truth[0], state.trajectory())), rmse(compose(truth[0], done.trajectory()))
    assert after < 0.5 * before and after <= 0.05
    np.testing.assert_allclose(done.pose, compose(done.T_map_local, done.local_pose), atol=1e-12)
    assert done.grid.geometry.resolution == state.grid.geometry.resolution


def test_an_odometry_jump_is_caught_by_the_search_and_leaves_no_trace():
    rng = np.random.default_rng(8)
    truth = drive(WAYPOINTS[:4], (2.0, 2.0, 0.3))
    odom = noisy_odometry(truth, rng)
    jump_at = 150
    odom[jump_at:] = compose(
        odom[jump_at - 1], compose([0.3, -0.1, math.radians(5)], between(odom[jump_at - 1], odom[jump_at:]))
    )
    estimated, state = run(truth, odom, rooms_walls(), rng)
    err = position_errors(estimated, truth)
    assert state.searched >= 1 and state.rejected == 0
    assert np.max(err[jump_at:]) < 0.05
    assert abs(wrap(estimated[-1, 2] - truth[-1, 2])) < math.radians(0.5)


def test_state_counts_and_motion_filter(loop_run):
    truth, _, _, state = loop_run
    assert state.scans == len(truth)
    path = np.sum(np.hypot(*np.diff(truth[:, :2], axis=0).T))
    assert 1 < state.inserted < state.scans
    assert state.inserted >= path / SlamParams().insert_min_distance_m * 0.5  # about one node per 20 cm
    assert state.grid.logodds.shape == state.field.distance.shape


def test_map_walls_land_on_the_true_walls(loop_run):
    _, _, _, state = loop_run
    g = state.grid.geometry
    rows, cols = np.nonzero(state.grid.logodds > 1.0)
    T_world_map = loop_run[0][0]
    centres = compose(T_world_map, np.column_stack([g.center_of(rows, cols), np.zeros(len(rows))]))[:, :2]
    walls = rooms_walls()
    a, b = walls[:, :2], walls[:, 2:]
    ab = b - a
    t = np.clip(np.einsum("nkd,kd->nk", centres[:, None] - a, ab) / np.sum(ab * ab, axis=1), 0, 1)
    nearest = a + t[..., None] * ab
    dist = np.min(np.linalg.norm(centres[:, None] - nearest, axis=2), axis=1)
    assert len(dist) > 1000
    assert np.median(dist) < 0.04
    assert np.quantile(dist, 0.95) < 0.1


def test_the_map_is_repainted_where_submaps_moved_and_kept_where_they_did_not(loop_run):
    _, _, _, state = loop_run
    params = SlamParams()
    canvas = state.canvas
    assert canvas is not None and 1 < len(canvas.parts) <= (len(state.submaps) + 1) // 2  # as last rendered
    np.testing.assert_array_equal(canvas.total, painted(canvas.parts).total)
    # Every node's scan is drawn within the redraw tolerance of where the graph now puts it.
    shift = between(state.drawn, state.graph.node_map)
    assert (
        np.max(np.hypot(shift[:, 0], shift[:, 1]) + np.abs(shift[:, 2]) * params.redraw_reach_m)
        <= params.redraw_tolerance_m
    )
    # Some finished submap was kept where an earlier render put it, within that tolerance.
    kept = [
        k
        for k, (grid, T) in enumerate(canvas.parts)
        if not np.array_equal(
            T, submap_correction(state.graph.submap_map[2 * k], state.submaps[2 * k].anchor)
        )
    ]
    assert kept


def test_a_map_read_now_and_then_is_the_submaps_painted_and_reading_it_changes_nothing_else(loop_run):
    """A replayed robot reads its map only for snapshots and merges: its scans wait (at most
    ``max_pending_draws`` of them) and after a solve the read repaints; the SLAM itself, which
    tracks on submaps, is the same whether the map is read at every scan or never."""
    truth, estimated, _, read_always = loop_run
    rng = np.random.default_rng(7)  # as loop_run draws them
    odom = noisy_odometry(truth, rng)
    unread_estimate, unread = run(truth, odom, rooms_walls(), rng)
    np.testing.assert_array_equal(unread_estimate, estimated)
    np.testing.assert_array_equal(unread.trajectory(), read_always.trajectory())
    assert unread.map_pending is None and "_map" not in unread.__dict__  # too many waited: a repaint
    assert read_always.map_pending is None or len(read_always.map_pending) <= 1  # read after every scan
    before = unread.map_geometry
    parts = [
        (s.grid, submap_correction(unread.graph.submap_map[i], s.anchor))
        for i, s in enumerate(unread.submaps)
        if i % 2 == 0
    ]
    expected = painted(parts).clamped(SlamParams().submaps.mapping.clamp_logodds)
    assert unread.grid.geometry == expected.geometry and unread.grid.geometry.shape[0] >= before.shape[0]
    np.testing.assert_array_equal(unread.grid.logodds, expected.logodds)
    assert unread.map_geometry == unread.grid.geometry
    # The two maps differ only by what the tolerance lets stay where it was drawn.
    a, b = read_always.grid, unread.grid
    res = a.geometry.resolution
    dr, dc = (
        round((b.geometry.origin_y - a.geometry.origin_y) / res),
        round((b.geometry.origin_x - a.geometry.origin_x) / res),
    )
    r0, c0 = max(0, dr), max(0, dc)
    r1, c1 = min(a.geometry.rows, dr + b.geometry.rows), min(a.geometry.cols, dc + b.geometry.cols)
    la, lb = a.logodds[r0:r1, c0:c1], b.logodds[r0 - dr : r1 - dr, c0 - dc : c1 - dc]
    known = (la != 0) | (lb != 0)
    assert known.sum() > 10_000 and np.mean(np.sign(la[known]) == np.sign(lb[known])) > 0.97


def test_a_few_unread_scans_wait_and_are_drawn_in_at_the_read():
    walls = rooms_walls()
    waiting = SlamParams().max_pending_draws
    poses = [(2.0 + 0.3 * k, 2.0, 0.0) for k in range(waiting + 2)]
    state = slam_step(
        None, cast_rays(poses[0], BEAMS, RANGE_MAX, walls), BEAMS, RANGE_MAX, poses[0], SlamParams()
    )
    for k, pose in enumerate(poses[1 : waiting + 1], 1):
        state = slam_step(
            state, cast_rays(pose, BEAMS, RANGE_MAX, walls), BEAMS, RANGE_MAX, pose, SlamParams()
        )
        assert state.inserted == k + 1 and len(state.map_pending) == k
    drawn_in = state.grid  # the read draws the waiting scans
    assert (drawn_in.logodds > 0).sum() > (state.map_base.logodds > 0).sum()
    pose = poses[-1]
    after = slam_step(state, cast_rays(pose, BEAMS, RANGE_MAX, walls), BEAMS, RANGE_MAX, pose, SlamParams())
    assert after.map_base is drawn_in and len(after.map_pending) == 1  # built on the read map


def test_first_scan_sets_the_map_frame_to_the_odom_frame():
    walls = rooms_walls()
    truth = np.array([2.0, 2.0, 0.3])
    odom = np.array([1.0, -2.0, 0.5])
    ranges = cast_rays(truth, BEAMS, RANGE_MAX, walls)
    state = slam_step(None, ranges, BEAMS, RANGE_MAX, odom, SlamParams())
    np.testing.assert_allclose(state.pose, odom)
    np.testing.assert_allclose(state.T_map_odom, [0, 0, 0], atol=1e-12)
    assert state.scans == state.inserted == 1
    assert (state.grid.logodds > 0).sum() > 50


def test_standing_still_does_not_insert_again():
    walls = rooms_walls()
    truth = np.array([2.0, 2.0, 0.3])
    ranges = cast_rays(truth, BEAMS, RANGE_MAX, walls)
    state = None
    for _ in range(5):
        state = slam_step(state, ranges, BEAMS, RANGE_MAX, [0.0, 0.0, 0.0], SlamParams())
    assert state.scans == 5 and state.inserted == 1
    assert state.match_quality > 0.9
    np.testing.assert_allclose(state.pose, [0, 0, 0], atol=0.01)


def test_poor_match_falls_back_to_odometry():
    walls = rooms_walls()
    state = slam_step(
        None,
        cast_rays([2.0, 2.0, 0.0], BEAMS, RANGE_MAX, walls),
        BEAMS,
        RANGE_MAX,
        [0.0, 0.0, 0.0],
        SlamParams(),
    )
    # A scan of a different place entirely: nothing in it matches the map.
    elsewhere = cast_rays([17.0, 11.0, 2.0], BEAMS, RANGE_MAX, walls)
    after = slam_step(state, elsewhere, BEAMS, RANGE_MAX, [0.15, 0.0, 0.0], SlamParams())
    assert after.rejected == 1
    np.testing.assert_allclose(after.pose, [0.15, 0.0, 0.0], atol=1e-12)
    assert after.inserted == state.inserted  # a contradicting scan stays out of the map
    np.testing.assert_array_equal(after.grid.logodds, state.grid.logodds)


def test_odometry_that_stalls_while_the_robot_turns_is_not_counted_twice():
    # The odometry freezes for 6 scans of a turn in place (0.9 rad), then catches up at once:
    # counted again from the last tracked pose, that turn would put the robot 0.9 rad off.
    rng = np.random.default_rng(9)
    truth = drive(WAYPOINTS[:2], (2.0, 2.0, 0.3), spin_ticks=30)
    odom = noisy_odometry(truth, rng)
    odom[11:17] = odom[10]
    estimated, state = run(truth, odom, rooms_walls(), rng)
    after = slice(17, None)
    assert np.max(position_errors(estimated, truth)[after]) < 0.05
    assert np.max(np.abs(wrap(estimated[after, 2] - truth[after, 2]))) < math.radians(1.5)
    assert state.rejected == 0


def test_a_stale_scan_replayed_mid_turn_does_not_anchor_the_next_prediction():
    # As intel's log does: mid-turn, an earlier scan arrives again under a new stamp, with
    # the current odometry. Matched where it was taken (0.3 rad back), it must not anchor the
    # next prediction (which would start 0.3 rad off); without the gate it does.
    rng = np.random.default_rng(10)
    truth = drive(WAYPOINTS[:2], (2.0, 2.0, 0.3), spin_ticks=40)
    odom = noisy_odometry(truth, rng)
    walls, stale_at = rooms_walls(), 25
    scan_poses = truth.copy()
    scan_poses[stale_at] = truth[stale_at - 2]
    estimated, state = run(truth, odom, walls, np.random.default_rng(10), scan_poses=scan_poses)
    np.testing.assert_allclose(  # the stale scan was matched where it was taken
        wrap(estimated[stale_at, 2] - truth[stale_at - 2, 2]), 0.0, atol=math.radians(1.5)
    )
    after = slice(stale_at + 1, None)
    assert np.max(np.abs(wrap(estimated[after, 2] - truth[after, 2]))) < math.radians(1.5)
    assert state.rejected == 0

    def anchor_after_stale(gate_sigmas):
        params = replace(SlamParams(), tracking=replace(TrackingParams(), anchor_gate_sigmas=gate_sigmas))
        state = None
        for k in range(stale_at + 1):
            ranges = cast_rays(scan_poses[k], BEAMS, RANGE_MAX, walls).astype(np.float32)
            previous, state = state, slam_step(state, ranges, BEAMS, RANGE_MAX, odom[k], params)
        return previous, state

    previous, held = anchor_after_stale(TrackingParams().anchor_gate_sigmas)
    assert held.anchor_held
    np.testing.assert_array_equal(held.odom_anchor, previous.odom_anchor)
    _, ungated = anchor_after_stale(0.0)
    assert not ungated.anchor_held
    np.testing.assert_array_equal(ungated.odom_anchor[0], odom[stale_at])


def test_previous_state_is_not_changed_by_a_step():
    walls = rooms_walls()
    first = slam_step(
        None,
        cast_rays([2.0, 2.0, 0.0], BEAMS, RANGE_MAX, walls),
        BEAMS,
        RANGE_MAX,
        [0.0, 0.0, 0.0],
        SlamParams(),
    )
    before = first.grid.logodds.copy()
    second = slam_step(
        first,
        cast_rays([2.5, 2.0, 0.0], BEAMS, RANGE_MAX, walls),
        BEAMS,
        RANGE_MAX,
        [0.5, 0.0, 0.0],
        SlamParams(),
    )
    assert second.inserted == 2
    np.testing.assert_array_equal(first.grid.logodds, before)
    assert not first.grid.logodds.flags.writeable


@pytest.mark.parametrize(
    "ranges, angles, range_max, odom, needle",
    [
        (np.ones(3), np.zeros(4), 10.0, [0, 0, 0], "equal 1-D shapes"),
        (np.array([1.0, np.nan]), np.zeros(2), 10.0, [0, 0, 0], "NaN"),
        (np.array([1.0, -1.0]), np.zeros(2), 10.0, [0, 0, 0], ">= 0"),
        (np.ones(2), np.zeros(2), 0.0, [0, 0, 0], "range_max"),
        (np.ones(2), np.zeros(2), 10.0, [0, 0], "odom_pose"),
        (np.ones(2), np.array([0.0, np.inf]), 10.0, [0, 0, 0], "angles"),
    ],
)
def test_bad_input_is_named(ranges, angles, range_max, odom, needle):
    with pytest.raises(ValueError, match=needle):
        slam_step(None, ranges, angles, range_max, odom, SlamParams())


def test_the_slam_params_tree_goes_through_a_params_file_and_names_a_bad_nested_field(tmp_path):
    path = tmp_path / "params.toml"
    write_params_file(path, {"agent": as_dict(SlamParams())})
    assert load_sections(path, {"agent": SlamParams()})["agent"] == SlamParams()
    tuned = overlaid(SlamParams(), {"loop": {"search": {"levels": 5}}, "max_pending_draws": 2})
    assert tuned.loop.search.levels == 5 and tuned.max_pending_draws == 2
    assert tuned.loop.search.window_xy_m == SlamParams().loop.search.window_xy_m  # the rest stays
    message = "tracking.matching: MatchParams.refine_iterations must be >= 1, got 0"
    with pytest.raises(ParamsError, match=re.escape(message)):
        overlaid(SlamParams(), {"tracking": {"matching": {"refine_iterations": 0}}})
    with pytest.raises(ParamsError, match=re.escape("SubmapParams.mapping must be a table of MappingParams")):
        SlamParams(submaps=SubmapParams(mapping=MatchParams()))
