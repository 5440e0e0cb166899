"""The explorer: goal choice, following, done, stuck recovery, safety, and a closed loop in a
small three-room world mapped by ray casting."""

import math
import re
from dataclasses import replace

import numpy as np
import pytest

from agent.core.explore.explorer import ExploreParams, ExplorerState, Peer, explore_step
from agent.core.explore.planner import PlannerParams
from protocol.grid import FREE_BELOW, OCC_ABOVE, GridGeometry
from protocol.params import ParamsError, as_dict, overlaid
from worldsim.lidar import cast_rays

RES = 0.05
FREE, OCC = -2.0, 2.0
PARAMS = ExploreParams()
ANGLES = np.linspace(-math.pi / 2, math.pi / 2, 181)  # the simulator's laser: 180 deg, 1 deg apart
RANGE_MAX = 10.0


def box(x0, y0, x1, y1):
    return [[x0, y0, x1, y0], [x1, y0, x1, y1], [x1, y1, x0, y1], [x0, y1, x0, y0]]


def raster(walls, width_m, height_m, known_x=None):
    """(geometry, log-odds) of a world: cells within 0.05 m of a wall occupied, the rest free
    where x < known_x (all if None) and unknown beyond. Origin (-0.5, -0.5)."""
    geometry = GridGeometry(RES, -0.5, -0.5, round((height_m + 1) / RES), round((width_m + 1) / RES))
    rows, cols = np.mgrid[0 : geometry.rows, 0 : geometry.cols]
    centres = geometry.center_of(rows.ravel(), cols.ravel())
    near_wall = distance_to_walls(centres, walls).reshape(geometry.shape) <= 0.05
    inside = (
        (centres[:, 0] > 0) & (centres[:, 0] < width_m) & (centres[:, 1] > 0) & (centres[:, 1] < height_m)
    ).reshape(geometry.shape)
    logodds = np.zeros(geometry.shape, np.float32)
    known = inside if known_x is None else inside & (centres[:, 0].reshape(geometry.shape) < known_x)
    logodds[known] = FREE
    logodds[near_wall & (known | ~inside)] = OCC
    return geometry, logodds


def distance_to_walls(points, walls):
    walls = np.asarray(walls, float)
    a, e = walls[:, :2], walls[:, 2:] - walls[:, :2]
    d = points[:, None, :] - a[None]
    u = np.clip((d * e).sum(-1) / (e * e).sum(-1), 0.0, 1.0)
    return np.hypot(d[..., 0] - u * e[:, 0], d[..., 1] - u * e[:, 1]).min(axis=1)


def step(
    state, world, pose, t, walls, params=PARAMS, circles=None, avoid_goals=(), peers=(), robots_seen=False
):
    """One explorer step with the laser cast on ``walls`` and the robot bodies ``circles``;
    ``robots_seen``: the beams ending on those bodies are marked (as the detector does)."""
    geometry, logodds = world
    ranges = cast_rays(pose, ANGLES, RANGE_MAX, np.asarray(walls, float), circles)
    robot_beams = None
    if robots_seen:
        ends = np.asarray(pose[:2]) + ranges[:, None] * np.column_stack(
            [np.cos(pose[2] + ANGLES), np.sin(pose[2] + ANGLES)]
        )
        gaps = np.hypot(*(ends[:, None, :] - np.asarray(circles, float)[None, :, :]).transpose(2, 0, 1))
        robot_beams = gaps.min(axis=1) < 0.45
    return explore_step(
        state, logodds, geometry, pose, ranges, ANGLES, RANGE_MAX, t, params, avoid_goals, peers, robot_beams
    )


LOOK_S = PARAMS.look_around_rad / PARAMS.look_around_turn_rate_radps  # a look around lasts this long


HALL = box(0, 0, 8, 6)  # an 8 x 6 m hall, mapped up to x = 3


def test_heads_towards_the_frontier():
    world = raster(HALL, 8, 6, known_x=3.0)
    state, v, w, status = step(ExplorerState(), world, (1.0, 3.0, 0.0), 0.0, HALL)
    assert status == "exploring"
    assert 2.5 < state.goal[0] < 3.2
    assert v > 0.3 and abs(w) < 0.5
    state, v, w, status = step(ExplorerState(), world, (1.0, 3.0, math.pi), 0.0, HALL)
    assert v == 0.0 and abs(w) >= PARAMS.min_turn_rate_radps
    # Integrating the commands (turn ~2 s, drive ~4 s) brings the robot to the frontier.
    pose, t = np.array([1.0, 3.0, math.pi]), 0.0
    for _ in range(70):
        state, v, w, status = step(state, world, pose, t, HALL)
        pose = pose + 0.1 * np.array([v * math.cos(pose[2]), v * math.sin(pose[2]), w])
        t += 0.1
    assert pose[0] > 2.5 and status == "exploring"


def test_looks_around_before_it_is_done_and_resumes_when_the_map_opens():
    closed = raster(HALL, 8, 6)
    state, v, w, status = step(ExplorerState(), closed, (2.0, 3.0, 0.0), 0.0, HALL)
    assert (status, v) == ("looking", 0.0) and w == PARAMS.look_around_turn_rate_radps
    assert "before it may be done" in state.reason
    state, v, w, status = step(state, closed, (2.0, 3.0, 0.0), LOOK_S - 0.1, HALL)
    assert status == "looking"
    state, v, w, status = step(state, closed, (2.0, 3.0, 0.0), LOOK_S + 0.1, HALL)
    assert (status, v, w) == ("done", 0.0, 0.0) and state.reason == "no frontier left; back at the start"
    state, v, w, status = step(state, closed, (2.0, 3.0, 0.0), LOOK_S + 0.5, HALL)
    assert (status, v, w) == ("done", 0.0, 0.0)
    opened = raster(HALL, 8, 6, known_x=5.0)
    state, v, w, status = step(state, opened, (2.0, 3.0, 0.0), LOOK_S + 0.5 + PARAMS.replan_period_s, HALL)
    assert status == "exploring" and state.goal[0] > 4.5


def test_a_robot_in_a_corner_turns_and_finds_the_frontier_behind_it():
    """Its 180-degree laser faces the corner: it sees two walls close by and nothing else, so
    it turns round first, and then heads into the hall it had behind it."""
    from agent.core.slam.mapping import MappingParams, empty_grid, insert_scan

    pose, dt = np.array([0.7, 0.7, -0.75 * math.pi]), 0.1
    grid = empty_grid(RES, pose[:2], 2.0)
    state, statuses = ExplorerState(), []
    for tick in range(100):
        ranges = cast_rays(pose, ANGLES, RANGE_MAX, np.asarray(HALL, float))
        grid, _ = insert_scan(grid, pose, ranges, ANGLES, RANGE_MAX, MappingParams())
        state, v, w, status = explore_step(
            state, grid.logodds, grid.geometry, pose, ranges, ANGLES, RANGE_MAX, tick * dt, PARAMS
        )
        statuses.append(status)
        assert status != "done"
        if status == "exploring" and state.goal is not None:
            break
        pose = pose + np.array([v * dt * math.cos(pose[2]), v * dt * math.sin(pose[2]), w * dt])
    assert statuses[0] == "looking" and statuses[-1] == "exploring"
    assert state.goal is not None and state.goal[0] + state.goal[1] > 2.0  # out into the hall


def test_no_frontier_in_reach_sends_it_to_a_better_pose_before_it_is_done():
    """Its side of a wall is all mapped; the other side, seen through a gap too narrow to
    pass, has a frontier: it drives up to the gap before it may be done."""
    walls = HALL + [[4, 0, 4, 2.75], [4, 3.25, 4, 6]]  # a 0.5 m gap at y = 3
    geometry, logodds = raster(walls, 8, 6, known_x=5.0)
    pose = (1.0, 3.0, 0.0)
    state = ExplorerState(start_xy=(1.0, 3.0), looked=True)  # it has looked around already
    state, v, w, status = step(state, (geometry, logodds), pose, 0.0, walls)
    assert status == "exploring" and state.reason == "approaching frontiers out of reach"
    assert 3.0 < state.goal[0] < 4.0 and abs(state.goal[1] - 3.0) < 0.5
    # once there (the goal reached and blacklisted, looked again), nothing better is left
    there = (state.goal[0], state.goal[1], 0.0)
    state, *_ = step(replace(state, looked=True), (geometry, logodds), there, 0.2, walls)
    state, v, w, status = step(replace(state, looked=True), (geometry, logodds), there, 2.0, walls)
    assert status == "returning" and state.reason == "no frontier it can reach: returning to the start"


@pytest.mark.parametrize(
    "when_done, status, reason",
    [
        ("return", "returning", "no frontier left: returning to the start"),
        ("patrol", "patrolling", "no frontier left: patrolling out"),
        ("stay", "done", "no frontier left"),
    ],
)
def test_a_finished_robot_returns_patrols_or_stays(when_done, status, reason):
    closed = raster(HALL, 8, 6)
    params = replace(PARAMS, when_done=when_done)
    state = ExplorerState(start_xy=(1.0, 3.0), looked=True)
    state, v, w, got = step(state, closed, (6.0, 3.0, math.pi), 0.0, HALL, params)
    assert (got, state.reason) == (status, reason)
    if when_done == "return":
        assert math.dist(state.goal, (1.0, 3.0)) < 0.2 and v > 0.0
    if when_done == "patrol":  # out to the farthest place it can reach: a far corner
        assert math.dist(state.goal, (6.0, 3.0)) > 4.0
    if when_done == "stay":
        assert (v, w) == (0.0, 0.0)


def test_a_robot_without_a_map_turns_to_look():
    geometry = GridGeometry(RES, 0.0, 0.0, 100, 100)
    world = (geometry, np.zeros(geometry.shape, np.float32))
    state, v, w, status = step(ExplorerState(), world, (2.5, 2.5, 0.0), 0.0, HALL)
    assert status == "exploring" and v == 0.0 and w > 0.0


def test_recovers_when_stuck_and_blacklists_the_goal():
    world = raster(HALL, 8, 6, known_x=3.0)
    pose = (1.0, 3.0, 0.0)  # it never moves, whatever it commands
    state, t = ExplorerState(), 0.0
    statuses, commands = [], []
    while t < PARAMS.stuck_time_s + PARAMS.backup_time_s + PARAMS.recovery_rotate_time_s + 1.0:
        state, v, w, status = step(state, world, pose, t, HALL)
        statuses.append(status)
        commands.append((t, v, w, status))
        t = round(t + 0.1, 10)
    first_recovery = statuses.index("recovering")
    assert PARAMS.stuck_time_s - 0.05 <= commands[first_recovery][0] <= PARAMS.stuck_time_s + 0.25
    assert all(v > 0 or w != 0 for _, v, w, s in commands[:first_recovery])
    recovering = [(t, v, w) for t, v, w, s in commands if s == "recovering"]
    assert recovering[0][1] < 0 and recovering[0][2] == 0  # backs up first
    assert recovering[-1][1] == 0 and recovering[-1][2] != 0  # then rotates
    assert recovering[-1][0] - recovering[0][0] == pytest.approx(
        PARAMS.backup_time_s + PARAMS.recovery_rotate_time_s - 0.1, abs=0.11
    )
    assert statuses[-1] == "exploring"
    ((bx, by, until),) = state.blacklist
    assert until > t and math.dist(state.goal, (bx, by)) > PARAMS.blacklist_radius_m


def test_recovery_does_not_back_into_a_wall_the_laser_cannot_see():
    world = raster(HALL, 8, 6, known_x=3.0)
    pose = (0.34, 3.0, 0.0)  # 0.09 m between the body and the wall behind
    state, t, backing = ExplorerState(), 0.0, []
    while t < PARAMS.stuck_time_s + PARAMS.backup_time_s:
        state, v, w, status = step(state, world, pose, t, HALL)
        if status == "recovering":
            backing.append(v)
        t = round(t + 0.1, 10)
    assert backing and all(v == 0.0 for v in backing)


def test_stops_for_something_close_in_front():
    world = raster(HALL, 8, 6, known_x=5.0)
    pose = (1.0, 3.0, 0.0)
    no_planning_obstacles = replace(PARAMS, scan_obstacle_range_m=0.0)
    _, v_free, _, _ = step(ExplorerState(), world, pose, 0.0, HALL, no_planning_obstacles)
    assert v_free > 0.9 * PARAMS.max_speed_mps
    for params in (PARAMS, no_planning_obstacles):
        other = np.array([[1.55, 3.0]])  # another robot, its body 0.05 m from ours
        for seen in (False, True):  # a robot seen as one is no obstacle to plans, but to the body
            _, v, w, status = step(
                ExplorerState(), world, pose, 0.0, HALL, params, circles=other, robots_seen=seen
            )
            assert status == "exploring" and v == 0.0 and w != 0.0
        other = np.array([[2.2, 3.0]])  # 0.7 m of free travel: slow down
        _, v, w, _ = step(ExplorerState(), world, pose, 0.0, HALL, no_planning_obstacles, circles=other)
        assert 0.0 < v < PARAMS.max_speed_mps


def test_avoid_goals_send_the_robot_to_another_frontier():
    corridor = box(0, 0, 12, 2)
    geometry, logodds = raster(corridor, 12, 2)
    rows, cols = np.mgrid[0 : geometry.rows, 0 : geometry.cols]
    x = geometry.center_of(rows.ravel(), cols.ravel())[:, 0].reshape(geometry.shape)
    logodds[((x < 4) | (x > 8)) & (logodds < 0)] = 0.0  # mapped between x = 4 and 8 only
    pose = (6.0, 1.0, math.pi / 2)
    state, *_ = step(ExplorerState(), (geometry, logodds), pose, 0.0, corridor)
    side = np.sign(state.goal[0] - 6.0)
    assert side != 0
    avoided, *_ = step(ExplorerState(), (geometry, logodds), pose, 0.0, corridor, avoid_goals=[state.goal])
    assert np.sign(avoided.goal[0] - 6.0) == -side


def hall_with_a_doorway_and_a_scrap():
    """A hall mapped but for a strip along its south wall (a 4 m frontier, 2.6 m of path
    away), and a room beyond a 1.2 m door in its north wall, mapped 0.6 m deep (5.5 m of
    path away); the robot in the hall's middle, facing north."""
    north = [[0, 6, 3.4, 6], [4.6, 6, 8, 6], [0, 10, 8, 10], [0, 6, 0, 10], [8, 6, 8, 10]]
    walls = [*HALL[:2], HALL[3], *north]  # the hall open to the room through its door
    geometry, logodds = raster(walls, 8, 10)
    rows, cols = np.mgrid[0 : geometry.rows, 0 : geometry.cols]
    x, y = (v.reshape(geometry.shape) for v in geometry.center_of(rows.ravel(), cols.ravel()).T)
    logodds[(y > 6.6) & (y < 9.9) & (x > 0.1) & (x < 7.9)] = 0.0  # the room, unmapped
    logodds[(y > 0.06) & (y < 0.7) & (x > 2.0) & (x < 6.0)] = 0.0  # the scrap
    return walls, (geometry, logodds), (4.0, 3.0, math.pi / 2)


def test_a_doorway_into_an_unmapped_room_outweighs_a_longer_scrap_along_a_mapped_wall():
    """The work behind the doorway, the unknown room, outweighs the nearer scrap; without the
    work term the nearer frontier wins."""
    walls, world, pose = hall_with_a_doorway_and_a_scrap()
    work = replace(PARAMS, frontier_work_gain_alone=1.0)
    state, *_ = step(ExplorerState(), world, pose, 0.0, walls, params=work)
    assert state.goal[1] > 5.0  # the doorway
    no_work = replace(PARAMS, frontier_work_gain=0.0, frontier_work_gain_alone=0.0)
    state, *_ = step(ExplorerState(), world, pose, 0.0, walls, params=no_work)
    assert state.goal[1] < 1.0  # the scrap


def test_the_work_behind_a_frontier_counts_while_a_member_is_heard_and_not_alone():
    """The defaults: a robot that hears a member of its cluster (here one outside the hall, at
    equal rank for both frontiers) takes the doorway; alone, or hearing only a neighbour of
    another cluster, it takes the nearer scrap."""
    walls, world, pose = hall_with_a_doorway_and_a_scrap()
    alone, *_ = step(ExplorerState(), world, pose, 0.0, walls)
    assert alone.goal[1] < 1.0  # the scrap
    member = (Peer(xy=(40.0, 40.0), goal=None, wins_ties=False),)
    heard, *_ = step(ExplorerState(), world, pose, 0.0, walls, peers=member)
    assert heard.goal[1] > 5.0  # the doorway
    neighbour = (Peer(xy=(40.0, 40.0), goal=None, wins_ties=False, in_cluster=False),)
    other_cluster, *_ = step(ExplorerState(), world, pose, 0.0, walls, peers=neighbour)
    assert other_cluster.goal[1] < 1.0


def corridor_with_two_frontiers():
    """A 12 x 2 m corridor mapped between x = 4 and 8: a frontier at each end."""
    corridor = box(0, 0, 12, 2)
    geometry, logodds = raster(corridor, 12, 2)
    rows, cols = np.mgrid[0 : geometry.rows, 0 : geometry.cols]
    x = geometry.center_of(rows.ravel(), cols.ravel())[:, 0].reshape(geometry.shape)
    logodds[((x < 4) | (x > 8)) & (logodds < 0)] = 0.0
    return corridor, (geometry, logodds)


def test_minpos_gives_two_robots_different_goals_and_is_deterministic():
    corridor, world = corridor_with_two_frontiers()
    a, b = (7.0, 1.0, math.pi / 2), (6.4, 1.0, math.pi / 2)
    alone_a, *_ = step(ExplorerState(), world, a, 0.0, corridor)
    alone_b, *_ = step(ExplorerState(), world, b, 0.0, corridor)
    assert alone_a.goal[0] > 7.5 and alone_b.goal[0] > 7.5  # alone, both take the right end
    # each computes from the other's position (robot order: a before b)
    with_b = (Peer(xy=b[:2], goal=None, wins_ties=False),)
    with_a = (Peer(xy=a[:2], goal=None, wins_ties=True),)
    got_a = step(ExplorerState(), world, a, 0.0, corridor, peers=with_b)
    got_b = step(ExplorerState(), world, b, 0.0, corridor, peers=with_a)
    assert got_a[0].goal[0] > 7.5 and got_b[0].goal[0] < 4.5  # b takes the end a is not closer to
    assert step(ExplorerState(), world, b, 0.0, corridor, peers=with_a) == got_b
    assert step(ExplorerState(), world, a, 0.0, corridor, peers=with_b) == got_a
    # the old strategy steers clear of the peer's goal instead
    avoid = replace(PARAMS, strategy="avoid")
    by_goal = (Peer(xy=a[:2], goal=got_a[0].goal, wins_ties=True),)
    assert step(ExplorerState(), world, b, 0.0, corridor, avoid, peers=by_goal)[0].goal[0] < 4.5


def test_a_robot_with_cluster_frontiers_in_reach_is_not_done():
    """The one frontier left is nearer to a member: I still go there (the cluster's
    remaining work), not done."""
    corridor, (geometry, logodds) = corridor_with_two_frontiers()
    rows, cols = np.mgrid[0 : geometry.rows, 0 : geometry.cols]
    x = geometry.center_of(rows.ravel(), cols.ravel())[:, 0].reshape(geometry.shape)
    logodds[(x < 4) & (x > 0.1) & (logodds == 0.0)] = FREE  # the left end mapped: one frontier left
    nearer = (Peer(xy=(7.5, 1.0), goal=(8.0, 1.0), wins_ties=True),)
    state, v, w, status = step(
        ExplorerState(), (geometry, logodds), (5.0, 1.0, 0.0), 0.0, corridor, peers=nearer
    )
    assert status == "exploring" and state.goal[0] > 7.5


def test_a_robot_seen_in_the_corridor_does_not_hide_the_frontier_behind_it():
    """The one frontier left lies beyond another robot in a 2 m corridor: as an obstacle the
    robot closes the corridor (nothing in reach: look around); seen as a robot (its beams
    marked) it is a cost, and the path goes on behind it."""
    corridor, (geometry, logodds) = corridor_with_two_frontiers()
    rows, cols = np.mgrid[0 : geometry.rows, 0 : geometry.cols]
    x = geometry.center_of(rows.ravel(), cols.ravel())[:, 0].reshape(geometry.shape)
    logodds[(x < 4) & (x > 0.1) & (logodds == 0.0)] = FREE  # the left end mapped: one frontier left
    world, pose, other = (geometry, logodds), (5.0, 1.0, 0.0), np.array([[6.5, 1.0]])
    blocked, *_, status = step(ExplorerState(), world, pose, 0.0, corridor, circles=other)
    assert status == "looking"
    seen, v, _, status = step(ExplorerState(), world, pose, 0.0, corridor, circles=other, robots_seen=True)
    assert status == "exploring" and seen.goal[0] > 7.5 and v > 0.0


def assert_same_state(a: ExplorerState, b: ExplorerState):
    """Equal up to float rounding of the metric fields."""
    assert (a.mode, a.progress_xy is None, len(a.path), len(a.blacklist)) == (
        b.mode,
        b.progress_xy is None,
        len(b.path),
        len(b.blacklist),
    )
    for name in (
        "goal",
        "path",
        "last_plan_time_s",
        "progress_xy",
        "progress_time_s",
        "best_remaining_m",
        "blacklist",
    ):
        assert np.allclose(np.asarray(getattr(a, name), float), np.asarray(getattr(b, name), float)), name


def test_same_inputs_give_the_same_outputs_and_a_grown_map_changes_nothing():
    world = raster(HALL, 8, 6, known_x=3.0)
    first = step(ExplorerState(), world, (1.0, 3.0, 0.3), 0.0, HALL)
    assert step(ExplorerState(), world, (1.0, 3.0, 0.3), 0.0, HALL) == first
    geometry, logodds = world
    grown = GridGeometry(
        RES,
        geometry.origin_x - 80 * RES,
        geometry.origin_y - 37 * RES,
        geometry.rows + 37 + 11,
        geometry.cols + 80 + 5,
    )
    grown_logodds = np.zeros(grown.shape, np.float32)
    grown_logodds[37 : 37 + geometry.rows, 80 : 80 + geometry.cols] = logodds
    state = first[0]
    for t in (0.1, 0.2, 2.0):  # a follow tick, and one with a periodic replan
        pose = (1.05, 3.02, 0.3)
        same = step(state, world, pose, t, HALL)
        moved = step(state, (grown, grown_logodds), pose, t, HALL)
        assert_same_state(moved[0], same[0])
        assert moved[1:3] == pytest.approx(same[1:3]) and moved[3] == same[3]
        state = same[0]


def test_far_away_blacklist_and_avoid_points_and_a_clock_jump_are_harmless():
    world = raster(HALL, 8, 6, known_x=3.0)
    far = ExplorerState(blacklist=((500.0, -300.0, 99.0),))
    state, v, w, status = step(far, world, (1.0, 3.0, 0.0), 0.0, HALL, avoid_goals=[(-400.0, 2.0)])
    assert status == "exploring" and 2.5 < state.goal[0] < 3.2
    later = replace(state, last_plan_time_s=50.0, mode="done", goal=None, path=())
    state, v, w, status = step(later, world, (1.0, 3.0, 0.0), 1.0, HALL)  # t went back from 50 s to 1 s
    assert status == "exploring" and state.last_plan_time_s == 1.0


def test_bad_input_is_rejected():
    geometry, logodds = raster(HALL, 8, 6)
    ranges = np.full(len(ANGLES), 5.0)
    with pytest.raises(ValueError, match="does not match"):
        explore_step(ExplorerState(), logodds[1:], geometry, (1, 1, 0), ranges, ANGLES, 8.0, 0.0, PARAMS)
    with pytest.raises(ValueError, match="pose"):
        explore_step(ExplorerState(), logodds, geometry, (1, np.nan, 0), ranges, ANGLES, 8.0, 0.0, PARAMS)
    with pytest.raises(ValueError, match="scan"):
        explore_step(ExplorerState(), logodds, geometry, (1, 1, 0), ranges[:-1], ANGLES, 8.0, 0.0, PARAMS)
    with pytest.raises(ValueError, match="outside the map"):
        explore_step(ExplorerState(), logodds, geometry, (30, 1, 0), ranges, ANGLES, 8.0, 0.0, PARAMS)
    with pytest.raises(ValueError, match="slow_distance_m"):
        ExploreParams(slow_distance_m=0.1)
    for what, extra in (
        ("peer's position", {"peers": (Peer((math.inf, 1.0), None, True),)}),
        ("robot_beams", {"robot_beams": [True]}),
    ):
        with pytest.raises(ValueError, match=what):
            explore_step(
                ExplorerState(), logodds, geometry, (1, 1, 0), ranges, ANGLES, 8.0, 0.0, PARAMS, **extra
            )


def test_params_check_bounds_and_rules_and_take_a_file_table():
    with pytest.raises(ParamsError, match=re.escape("ExploreParams.max_speed_mps must be > 0, got 0.0")):
        ExploreParams(max_speed_mps=0.0)
    with pytest.raises(ParamsError, match="ExploreParams: need backup_speed_mps <= max_speed_mps"):
        ExploreParams(backup_speed_mps=1.0)
    with pytest.raises(ParamsError, match="ExploreParams.min_speed_fraction must be > 0"):
        ExploreParams(min_speed_fraction=0.0)
    with pytest.raises(ParamsError, match="ExploreParams.strategy must be one of minpos, avoid"):
        ExploreParams(strategy="nearest")
    with pytest.raises(ParamsError, match="ExploreParams.when_done must be one of return, patrol, stay"):
        ExploreParams(when_done="sleep")
    with pytest.raises(ParamsError, match="PlannerParams: need inflation_radius_m >= robot_radius_m"):
        ExploreParams(planner=PlannerParams(robot_radius_m=0.4))
    tree = overlaid(PARAMS, {"replan_period_s": 2, "planner": {"robot_radius_m": 0.3}})
    assert (
        tree.replan_period_s == 2.0
        and tree.planner.robot_radius_m == 0.3
        and tree.frontier == PARAMS.frontier
    )
    with pytest.raises(ParamsError, match=re.escape("planner.robot_radius: no such field in PlannerParams")):
        overlaid(PARAMS, {"planner": {"robot_radius": 0.3}})
    assert overlaid(ExploreParams(), as_dict(PARAMS)) == PARAMS


# A closed loop: three rooms joined by 1.2 m doors, one pillar; the map is built from
# simulated scans by agent.core.slam.mapping, the robot is a kinematic unicycle.
ROOMS = np.array(
    box(0, 0, 10, 8)
    + [
        [4, 0, 4, 3],
        [4, 4.2, 4, 8],  # left room | right rooms, door y 3 .. 4.2
        [4, 4.5, 6.5, 4.5],
        [7.7, 4.5, 10, 4.5],  # lower right | upper right, door x 6.5 .. 7.7
    ]
    + box(1.5, 5.0, 2.5, 6.0),
    float,
)


def test_closed_loop_explores_the_rooms_without_touching_a_wall():
    from agent.core.slam.mapping import MappingParams, empty_grid, insert_scan

    rng = np.random.default_rng(3)
    pose, dt = np.array([1.0, 1.0, 0.3]), 0.1
    grid = empty_grid(RES, pose[:2], 2.0)
    state, status = ExplorerState(), "exploring"
    least_clearance, ticks = math.inf, 0
    for ticks in range(1, 1501):
        ranges = cast_rays(pose, ANGLES, RANGE_MAX, ROOMS)
        ranges = np.where(ranges < RANGE_MAX, ranges + rng.normal(0.0, 0.02, ranges.shape), RANGE_MAX)
        grid, _ = insert_scan(grid, pose, ranges, ANGLES, RANGE_MAX, MappingParams())
        r, c = grid.geometry.cell_of(pose[:2])
        assert grid.logodds[r, c] <= OCC_ABOVE, "robot centre in an occupied cell"
        state, v, w, status = explore_step(
            state, grid.logodds, grid.geometry, pose, ranges, ANGLES, RANGE_MAX, ticks * dt, PARAMS
        )
        assert abs(v) <= PARAMS.max_speed_mps + 1e-12 and abs(w) <= PARAMS.max_turn_rate_radps + 1e-12
        if status == "done":
            break
        heading = pose[2] + 0.5 * w * dt
        pose = pose + np.array([v * dt * math.cos(heading), v * dt * math.sin(heading), w * dt])
        least_clearance = min(least_clearance, distance_to_walls(pose[None, :2], ROOMS)[0])
    assert status == "done", f"still {status} after {ticks} ticks"
    assert least_clearance >= PARAMS.planner.robot_radius_m + 0.05

    # Coverage: interior points (0.1 m clear of walls, outside the pillar) known free.
    xs, ys = np.meshgrid(np.arange(0.1, 10.0, 0.1), np.arange(0.1, 8.0, 0.1))
    points = np.column_stack([xs.ravel(), ys.ravel()])
    points = points[
        (distance_to_walls(points, ROOMS) >= 0.1)
        & ~((points[:, 0] > 1.5) & (points[:, 0] < 2.5) & (points[:, 1] > 5) & (points[:, 1] < 6))
    ]
    rows, cols = grid.geometry.cell_of(points)
    inside = grid.geometry.inside(rows, cols)
    known_free = np.zeros(len(points), bool)
    known_free[inside] = grid.logodds[rows[inside], cols[inside]] < FREE_BELOW
    assert known_free.mean() >= 0.95


def test_a_neighbours_claimed_goal_is_left_to_it_a_members_is_ranked():
    """A robot of another cluster (ranked on my map, not a shared one) that claims the
    right end sends me to the left; a member's claim alone does not (MinPos ranks members
    by position). Both peers stand where no path reaches, so neither is closer to an end."""
    corridor, world = corridor_with_two_frontiers()
    a = (7.0, 1.0, math.pi / 2)
    alone, *_ = step(ExplorerState(), world, a, 0.0, corridor)
    assert alone.goal[0] > 7.5
    for in_cluster, left in ((False, True), (True, False)):
        claim = (Peer(xy=(50.0, 50.0), goal=alone.goal, wins_ties=True, in_cluster=in_cluster),)
        got, *_ = step(ExplorerState(), world, a, 0.0, corridor, peers=claim)
        assert (got.goal[0] < 4.5) == left
