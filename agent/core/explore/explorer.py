"""Frontier-based exploration for one robot: one pure step per control tick.

``explore_step`` takes the robot's log-odds map, its pose ``T_map_robot``, the latest laser
scan and the sim time, and returns the next ``ExplorerState`` and a velocity command.

- Goal choice (at a replan): one Dijkstra on the planning grid (``agent.core.explore.planner``) gives
  the path cost to every block; frontier clusters (``agent.core.explore.frontiers``) get the cheapest
  goal near them, with cells near blacklisted points excluded, cells near ``avoid_goals``
  (goals to steer clear of) penalized and cells near the current goal favoured
  (hysteresis); a cluster's utility is ``goal cost - frontier_size_gain * min(length,
  frontier_size_cap_m) - work_gain * min(work, frontier_work_cap_m2)``, where the
  work is the unknown area behind the cluster (``frontiers.frontier_work``: within
  ``frontier_work_reach_m`` through unknown cells, bounded by the map's walls), the
  information to be gained there (Burgard et al. 2005): with a gain, a doorway into an
  unmapped room outweighs a nearer scrap of frontier along a mapped wall. The gain is
  ``frontier_work_gain`` while the robot hears a member of its cluster and
  ``frontier_work_gain_alone`` (none by default) while it hears none: a robot on its own
  goes nearest first, the way robots of a fleet meet and merge early.
- Coordination with the other robots I know of (``peers``: their positions and goals in my
  map frame; the cluster's members, and neighbours of other clusters), by ``strategy``:
  ``minpos`` (Bautin et al. 2012): one more Dijkstra call gives every peer's path cost to
  each cluster's goal (the members' from the same map, so every member computes the same
  costs); my rank for a cluster is the number of peers closer to it (a
  tie goes to the one that ``wins_ties``), and I take the cluster of least rank, then least
  utility; so each member goes to a frontier it is the closest to when there is one, and to
  the nearest one left to it otherwise. ``avoid`` (the older way): the peers' goals are
  penalized like ``avoid_goals`` and the least utility wins. A neighbour's goal is penalized
  under ``minpos`` too: its rank comes from my map, not from a map we share.
- Replans happen every ``replan_period_s``, and sooner (at most once per
  ``min_replan_interval_s``) when there is no goal, the goal's frontier vanished, or a scan
  point lies on the path ahead; a reached goal is blacklisted (a frontier still there is one
  the sensor cannot clear from there). Latest scan hits near the robot are planning obstacles;
  hits on another robot (``robot_beams``: its detector saw one there) are a cost instead
  (``planner.robot_cost_gain``): a robot is planned around where there is room and followed
  where there is none (it moves on; the safety checks keep the distance), so a robot in a
  corridor never puts the frontiers behind it out of reach.
- Path following: pure pursuit on the waypoints, slower on turns and near the goal, rotating
  in place for large heading errors; the latest scan and the map's occupied cells close by
  cap the speed (stop, turn away; no backing into a wall a forward-only laser cannot see).
- Stuck: no progress (``stuck_distance_m`` of motion or of remaining path) for ``stuck_time_s``
  while following a path -> ``recovering``: back up (if the rear is clear), rotate towards the
  freer side, blacklist the goal, replan; a recovery whose laser then sees little (mean range
  below ``look_around_mean_range_m``) looks around.
- ``looking``: a turn in place of ``look_around_rad`` (the 180-degree laser then has seen all
  round): at the start when the laser sees little, after such a recovery, and before a robot
  may be done.
- Never idle while there is work: with no reachable frontier, the robot first looks around,
  then drives to the reachable place nearest to the frontiers it cannot reach (at least
  ``approach_min_gain_m`` nearer than it is: a better pose to see them from), and only then is
  finished. Finished, it does ``when_done``: ``return`` (``returning`` to its start, then
  ``done``), ``patrol`` (``patrolling`` between its start and the farthest reachable place) or
  ``stay`` (``done`` where it is). A finished robot looks again every ``replan_period_s``: a
  map that gains frontiers (a merge, a member's map) sends it exploring again.
- ``reason`` says why the robot is in its mode (a short fixed phrase per cause).

Pure and deterministic: no clock (``t`` is passed in; a ``t`` before the last replan restarts
the explorer), no randomness. Nothing indexed by cells is kept between steps: the state holds
metric points only, so a grid that grew between steps is fine.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import NamedTuple

import numpy as np
from scipy import ndimage

from agent.core.explore.frontiers import FrontierParams, find_frontiers, frontier_mask, frontier_work
from agent.core.explore.planner import (
    PlannerParams,
    block_classes,
    block_layout,
    build_planning_grid,
    cost_field,
    cost_fields,
    opened_at,
    plan_path,
    with_robots,
)
from protocol.grid import OCC_ABOVE, GridGeometry
from protocol.params import Params, nested, non_negative, one_of, positive, require, within
from protocol.se2 import inverse, transform_points, wrap

EXPLORING, RECOVERING, LOOKING, DONE = "exploring", "recovering", "looking", "done"
RETURNING, PATROLLING = "returning", "patrolling"
FINISHED = (DONE, RETURNING, PATROLLING)  # the modes of a robot that found no work left
EXPLORE_STRATEGIES = ("minpos", "avoid")  # agent.robot.explore.strategy
WHEN_DONE = ("return", "patrol", "stay")


@dataclass(frozen=True)
class Peer:
    """Another robot: its position and its goal (or None), my map frame, m; ``wins_ties``: it
    takes a frontier we are equally close to; ``in_cluster``: a member of my cluster (we plan
    on one fused map), else a neighbour of another cluster."""

    xy: tuple[float, float]
    goal: tuple[float, float] | None
    wins_ties: bool
    in_cluster: bool = True


@dataclass(frozen=True)
class ExploreParams(Params):
    """Everything the explorer can be tuned by. Times are sim time."""

    planner: PlannerParams = nested(PlannerParams)  # planning grid, inflation, costs
    # how members share the frontiers: minpos (a frontier goes to the member that ranks best
    # for it, Bautin et al. 2012) or avoid (steer clear of the members' goals)
    strategy: str = one_of("minpos", EXPLORE_STRATEGIES)
    # what a robot does once it finds no frontier it can reach: return to its start, patrol
    # (between its start and the farthest place it can reach) or stay
    when_done: str = one_of("return", WHEN_DONE)
    frontier: FrontierParams = nested(FrontierParams)  # clusters, goal reach (planning cells)

    # goal choice
    # m of path cost a goal may cost more per m of frontier length
    frontier_size_gain: float = non_negative(0.5)
    frontier_size_cap_m: float = non_negative(4.0)  # frontier length beyond which a cluster counts no bigger
    # m of path cost a goal may cost more per m^2 of unknown area behind its frontier, for a
    # robot that hears a member of its cluster (members split the building by what is left)
    frontier_work_gain: float = non_negative(1.0)
    # the same for a robot that hears no member (merged with no one yet, or out of their
    # range): nearest first, so robots meet early (with 1.0 here two robots of area1 met
    # later and merged later; docs/benchmarks.md)
    frontier_work_gain_alone: float = non_negative(0.0)
    frontier_work_cap_m2: float = non_negative(25.0)  # unknown area beyond which a cluster counts no bigger
    frontier_work_reach_m: float = positive(5.0)  # how far behind a frontier unknown area counts
    avoid_radius_m: float = non_negative(2.0)  # goals closer than this to another robot's goal are penalized
    # m of path cost added at another robot's goal, falling linearly to 0 at avoid_radius_m
    avoid_penalty_m: float = non_negative(6.0)
    # cells this close to the current goal get keep_goal_bonus_m
    keep_goal_radius_m: float = non_negative(1.0)
    # m of path cost taken off near the current goal (hysteresis)
    keep_goal_bonus_m: float = non_negative(1.0)
    # my scan hits this close to a member's position are its body: not in its cost field
    peer_body_radius_m: float = non_negative(0.5)

    # looking around and the done rule
    look_around_rad: float = positive(math.pi)  # a look around turns this far (180-degree laser: all round)
    look_around_turn_rate_radps: float = positive(1.0)  # turn rate of a look around
    # the laser sees little (look around at a start or after a recovery): mean range, no
    # return counting as the laser's range, below this
    look_around_mean_range_m: float = non_negative(1.5)
    # a place to see unreachable frontiers from must be this much nearer to them than the robot
    approach_min_gain_m: float = non_negative(1.0)

    # replanning
    replan_period_s: float = positive(1.5)  # time between periodic replans
    # least time since the last replan before an event (vanished, blocked, no goal) replans
    min_replan_interval_s: float = non_negative(0.3)
    goal_tolerance_m: float = positive(0.3)  # the goal counts as reached within this distance
    blocked_check_length_m: float = non_negative(1.5)  # path length ahead checked against the scan
    blocked_clearance_m: float = positive(0.3)  # the path is blocked where a scan hit is closer than this
    scan_obstacle_range_m: float = non_negative(3.0)  # scan hits within this range are planning obstacles

    # path following (command limits)
    max_speed_mps: float = positive(0.5)  # forward speed limit
    max_turn_rate_radps: float = positive(1.5)  # turn rate limit
    lookahead_m: float = positive(0.35)  # distance along the path to the pure-pursuit target
    rotate_in_place_angle_rad: float = positive(0.7)  # heading errors beyond this are turned out on the spot
    turn_gain_per_s: float = positive(2.0)  # rad/s of turn rate per rad of heading error, on the spot
    min_turn_rate_radps: float = non_negative(0.3)  # least turn rate when turning on the spot
    # fraction of max_speed_mps kept at the sharpest turn driven through
    min_speed_fraction: float = within(0.25, 0.0, 1.0, lo_open=True)
    # within this of the goal the speed falls (to min_speed_fraction)
    goal_slowdown_distance_m: float = positive(0.5)

    # safety from the latest scan
    # free travel ahead of the body below which forward motion stops
    stop_distance_m: float = non_negative(0.12)
    # free travel ahead from which speed falls linearly to 0 at stop_distance_m
    slow_distance_m: float = non_negative(0.6)
    # the corridor checked ahead / behind is the body plus this each side
    side_margin_m: float = non_negative(0.05)

    # stuck detection and recovery
    stuck_time_s: float = positive(6.0)  # time without progress on a path before a recovery
    # motion, or shortening of the remaining path, that counts as progress
    stuck_distance_m: float = positive(0.15)
    backup_time_s: float = non_negative(1.5)  # backing up at the start of a recovery lasts this long
    backup_speed_mps: float = non_negative(0.15)  # speed when backing up
    recovery_rotate_time_s: float = non_negative(1.5)  # rotating in place after backing up lasts this long
    # turn rate rotating in recovery, and turning away from an obstacle
    recovery_turn_rate_radps: float = non_negative(1.0)
    blacklist_radius_m: float = non_negative(1.0)  # around a failed or reached goal where no goal is picked
    blacklist_duration_s: float = non_negative(30.0)  # a blacklist entry lasts this long

    def check(self):
        require(self.slow_distance_m > self.stop_distance_m, "need slow_distance_m > stop_distance_m")
        require(
            self.min_turn_rate_radps <= self.max_turn_rate_radps
            and self.recovery_turn_rate_radps <= self.max_turn_rate_radps,
            "need min_turn_rate_radps and recovery_turn_rate_radps <= max_turn_rate_radps",
        )
        require(self.backup_speed_mps <= self.max_speed_mps, "need backup_speed_mps <= max_speed_mps")
        require(
            self.look_around_turn_rate_radps <= self.max_turn_rate_radps,
            "need look_around_turn_rate_radps <= max_turn_rate_radps",
        )


@dataclass(frozen=True)
class ExplorerState:
    """What the explorer remembers between ticks; metric points in the map frame only."""

    mode: str = EXPLORING  # EXPLORING, RECOVERING, LOOKING, DONE, RETURNING or PATROLLING
    reason: str = "starting"  # why (a short fixed phrase)
    goal: tuple[float, float] | None = None  # m, current goal (a planning-block centre)
    path: tuple[tuple[float, float], ...] = ()  # m, waypoints from the robot (at plan time) to the goal
    last_plan_time_s: float = -math.inf  # sim time of the last replan
    progress_xy: tuple[float, float] | None = None  # m, where the robot was when it last made progress
    progress_time_s: float = 0.0  # sim time it last made progress
    best_remaining_m: float = math.inf  # least remaining path length since then
    recovery_start_time_s: float = 0.0  # sim time the current recovery began
    recovery_turn: float = 1.0  # +1 turn left (ccw), -1 right, in recovery
    blacklist: tuple[tuple[float, float, float], ...] = ()  # (x m, y m, until s): no goals near these
    start_xy: tuple[float, float] | None = None  # m, where the robot was at its first step
    look_start_time_s: float = 0.0  # sim time the current look around began
    looked: bool = False  # it looked around since it last had a goal
    patrol_out: bool = True  # patrolling: on the way out (to the farthest place), else back to the start


class ExploreStep(NamedTuple):
    """What one control tick gives: the next state and the velocity command."""

    state: ExplorerState
    speed_mps: float  # forward speed v, |v| <= max_speed_mps (negative: backing up)
    turn_rate_radps: float  # turn rate w (counter-clockwise), |w| <= max_turn_rate_radps
    status: str  # the mode: 'exploring', 'recovering', 'looking', 'done', 'returning' or 'patrolling'


def explore_step(
    state: ExplorerState,
    logodds: np.ndarray,
    geometry: GridGeometry,
    pose,
    scan_ranges,
    scan_angles,
    range_max: float,
    t: float,
    params: ExploreParams,
    avoid_goals=(),
    peers: tuple[Peer, ...] = (),
    robot_beams=None,
) -> ExploreStep:
    """One control tick. ``logodds`` float [rows, cols] laid out by ``geometry`` (map frame);
    ``pose`` T_map_robot (x m, y m, theta rad); ``scan_ranges`` [k] m and ``scan_angles`` [k]
    rad (robot frame), readings >= ``range_max`` are no-returns; ``t`` sim time (s);
    ``avoid_goals`` [n, 2] m (map frame): goals to steer clear of, penalized; ``peers``: the
    other robots I know of (``Peer``, map frame), coordinated by ``params.strategy``;
    ``robot_beams`` bool [k] (or None: none): the beams that end on another robot (its
    detector saw it there), a cost to plan round, not an obstacle, and no blocked path.

    Returns the next state, the command and the status (``ExploreStep``).
    """
    pose, hits_robot, on_robot, avoid = _checked_inputs(
        logodds, geometry, pose, scan_ranges, scan_angles, range_max, t, avoid_goals, robot_beams
    )
    for peer in peers:
        if not all(math.isfinite(v) for v in (*peer.xy, *(peer.goal or ()))):
            raise ValueError(f"explore_step: a peer's position and goal must be finite, got {peer}")
    if t < state.last_plan_time_s:  # the clock went back (a new run): start afresh
        state = ExplorerState()
    xy = pose[:2]
    hits_map = transform_points(pose, hits_robot)
    # Safety looks at the scan and at the map's occupied cells close by (behind a forward-only
    # laser, too).
    obstacles_robot = np.vstack([hits_robot, _map_obstacles(logodds, geometry, pose, params)])
    state = replace(state, blacklist=tuple(b for b in state.blacklist if b[2] > t))
    sees_little = _mean_range(scan_ranges, range_max) < params.look_around_mean_range_m
    if state.start_xy is None:
        state = replace(state, start_xy=(float(xy[0]), float(xy[1])))
        if sees_little:
            state = _look_around(state, t, "at the start: the laser sees little")

    if state.mode == RECOVERING:
        elapsed = t - state.recovery_start_time_s
        if elapsed < params.backup_time_s + params.recovery_rotate_time_s:
            return ExploreStep(state, *_recovery_command(state, elapsed, obstacles_robot, params), RECOVERING)
        state = replace(
            state, mode=EXPLORING, goal=None, path=(), last_plan_time_s=-math.inf, progress_xy=None
        )
        if sees_little:
            state = _look_around(state, t, "after a recovery: the laser sees little")
    if state.mode == LOOKING:
        if t - state.look_start_time_s < params.look_around_rad / params.look_around_turn_rate_radps:
            return ExploreStep(state, 0.0, params.look_around_turn_rate_radps, LOOKING)
        state = replace(state, mode=EXPLORING, looked=True, last_plan_time_s=-math.inf)
    if state.goal is not None and math.dist(xy, state.goal) <= params.goal_tolerance_m:
        state = _goal_reached(state, t, params)
    if _replan_due(state, logodds, geometry, xy, hits_map[~on_robot], t, params):
        state = _replan(state, logodds, geometry, xy, hits_map, on_robot, avoid, peers, t, params)

    if state.mode == LOOKING:
        return ExploreStep(state, 0.0, params.look_around_turn_rate_radps, LOOKING)
    if state.mode == DONE:
        return ExploreStep(replace(state, progress_xy=None), 0.0, 0.0, DONE)
    if not state.path:  # no map around the robot yet, or waiting to replan: look around
        return ExploreStep(replace(state, progress_xy=None), 0.0, params.min_turn_rate_radps, state.mode)
    return _follow(state, pose, hits_robot, obstacles_robot, t, params)


def _mean_range(scan_ranges, range_max: float) -> float:
    """Mean of the scan's ranges, a no-return (or a bad reading) counting as ``range_max``."""
    ranges = np.asarray(scan_ranges, float)
    if not len(ranges):
        return 0.0
    good = np.isfinite(ranges) & (ranges > 0.0)
    return float(np.where(good, np.minimum(ranges, range_max), range_max).mean())


def _look_around(state: ExplorerState, t: float, why: str) -> ExplorerState:
    return replace(
        state,
        mode=LOOKING,
        reason=f"looking around {why}",
        look_start_time_s=t,
        goal=None,
        path=(),
        progress_xy=None,
    )


def _goal_reached(state: ExplorerState, t: float, params: ExploreParams) -> ExplorerState:
    """The state once the robot stands at its goal: an exploration goal is blacklisted (a
    frontier still there is one the laser cannot clear from there); home is done; a patrol
    turns round."""
    if state.mode == RETURNING:  # the replan that follows finds it at the start
        return replace(state, goal=None, path=(), last_plan_time_s=-math.inf)
    if state.mode == PATROLLING:
        return replace(state, patrol_out=not state.patrol_out, goal=None, path=(), last_plan_time_s=-math.inf)
    return replace(_goal_blacklisted(state, t, params), goal=None, path=())


def _goal_blacklisted(state: ExplorerState, t: float, params: ExploreParams) -> ExplorerState:
    """``state`` with its goal on the blacklist for ``blacklist_duration_s`` from ``t``."""
    return replace(state, blacklist=state.blacklist + ((*state.goal, t + params.blacklist_duration_s),))


def _replan_due(state: ExplorerState, logodds, geometry, xy, hits_map, t: float, params) -> bool:
    """Every ``replan_period_s``; when exploring, also after ``min_replan_interval_s`` if there
    is no goal, its frontier vanished or a scan hit lies on the path ahead."""
    since = t - state.last_plan_time_s
    if state.mode in FINISHED:
        return since >= params.replan_period_s
    return since >= params.replan_period_s or (
        since >= params.min_replan_interval_s
        and (
            state.goal is None
            or not _frontier_near(logodds, geometry, state.goal, params)
            or _path_blocked(np.array(state.path), xy, hits_map, params)
        )
    )


def _follow(state: ExplorerState, pose, hits_robot, obstacles_robot, t: float, params) -> ExploreStep:
    """Pure pursuit along the path, guarded by the obstacles close by; a recovery (the goal
    blacklisted) after ``stuck_time_s`` without progress."""
    v, w, remaining = _pursue(np.array(state.path), pose, params)
    state = _track_progress(state, pose[:2], remaining, t, params)
    if t - state.progress_time_s < params.stuck_time_s:
        return ExploreStep(state, *_guarded(v, w, obstacles_robot, params), state.mode)
    state = replace(
        _goal_blacklisted(state, t, params),
        mode=RECOVERING,
        reason="stuck on the way to its goal",
        recovery_start_time_s=t,
        recovery_turn=_freer_side(hits_robot),
        goal=None,
        path=(),
    )
    return ExploreStep(state, *_recovery_command(state, 0.0, obstacles_robot, params), RECOVERING)


def _checked_inputs(
    logodds, geometry, pose, scan_ranges, scan_angles, range_max, t, avoid_goals, robot_beams
):
    """Validated (pose [3], scan hits [k, 2] in the robot frame, bool [k] which of them lie on
    another robot, avoid goals [n, 2])."""
    if not isinstance(logodds, np.ndarray) or logodds.ndim != 2:
        raise ValueError("explore_step: logodds must be a 2-D numpy array")
    if logodds.shape != geometry.shape:
        raise ValueError(
            f"explore_step: logodds shape {logodds.shape} does not match geometry {geometry.shape}"
        )
    pose = np.asarray(pose, float)
    if pose.shape != (3,) or not np.isfinite(pose).all():
        raise ValueError(f"explore_step: pose must be 3 finite numbers (x, y, theta), got {pose}")
    ranges, angles = np.asarray(scan_ranges, float), np.asarray(scan_angles, float)
    if ranges.ndim != 1 or ranges.shape != angles.shape:
        raise ValueError(
            f"explore_step: scan ranges {ranges.shape} and angles {angles.shape} must be equal 1-D"
        )
    if not range_max > 0.0:
        raise ValueError(f"explore_step: range_max must be > 0 m, got {range_max}")
    if not math.isfinite(t):
        raise ValueError(f"explore_step: t must be finite, got {t}")
    avoid = np.asarray(avoid_goals, float).reshape(-1, 2) if len(avoid_goals) else np.empty((0, 2))
    if not np.isfinite(avoid).all():
        raise ValueError("explore_step: avoid_goals must be finite (x, y) points")
    on_robot = np.zeros(ranges.shape, bool) if robot_beams is None else np.asarray(robot_beams, bool)
    if on_robot.shape != ranges.shape:
        raise ValueError(f"explore_step: robot_beams {on_robot.shape} must match the ranges {ranges.shape}")
    hit = np.isfinite(ranges) & (ranges > 0.0) & (ranges < range_max) & np.isfinite(angles)
    hits_robot = np.stack([ranges[hit] * np.cos(angles[hit]), ranges[hit] * np.sin(angles[hit])], axis=1)
    return pose, hits_robot, on_robot[hit], avoid


def _map_obstacles(logodds, geometry: GridGeometry, pose: np.ndarray, params) -> np.ndarray:
    """Centres [n, 2] (robot frame, m) of the occupied map cells within reach of the safety
    checks: ``robot_radius_m + slow_distance_m + side_margin_m`` around the robot."""
    reach = params.planner.robot_radius_m + params.slow_distance_m + params.side_margin_m
    r_lo, c_lo = geometry.cell_of(pose[:2] - reach)
    r_hi, c_hi = geometry.cell_of(pose[:2] + reach)
    r0, c0 = max(int(r_lo), 0), max(int(c_lo), 0)
    r1, c1 = min(int(r_hi) + 1, geometry.rows), min(int(c_hi) + 1, geometry.cols)
    if r1 <= r0 or c1 <= c0:
        return np.empty((0, 2))
    rows, cols = np.nonzero(logodds[r0:r1, c0:c1] > OCC_ABOVE)
    return transform_points(inverse(pose), geometry.center_of(rows + r0, cols + c0).reshape(-1, 2))


def _replan(state, logodds, geometry, xy, hits_map, on_robot, avoid, peers, t, params) -> ExplorerState:
    """Pick the best frontier goal and plan a path to it; without one, look around, approach
    the frontiers out of reach, or finish (``when_done``). Scan hits near by are obstacles,
    those on other robots (``on_robot``) a cost."""
    near = np.hypot(*(hits_map - xy).T) <= params.scan_obstacle_range_m
    near_hits = hits_map[near & ~on_robot]
    walls_only = build_planning_grid(logodds, geometry, xy, params.planner, near_hits)
    grid = with_robots(walls_only, hits_map[near & on_robot], params.planner)
    costs = cost_field(grid)
    score = costs.cost.copy()
    for x, y, _ in state.blacklist:
        window, dist = _disc(grid.geometry, (x, y), params.blacklist_radius_m)
        score[window][dist <= params.blacklist_radius_m] = np.inf
    avoided = [
        p.goal for p in peers if p.goal is not None and (params.strategy == "avoid" or not p.in_cluster)
    ]
    avoid = np.vstack([avoid, avoided or np.empty((0, 2))])
    for x, y in avoid:
        window, dist = _disc(grid.geometry, (x, y), params.avoid_radius_m)
        score[window] += params.avoid_penalty_m * np.clip(
            1.0 - dist / max(params.avoid_radius_m, 1e-9), 0.0, 1.0
        )
    if state.goal is not None and state.mode == EXPLORING:
        window, dist = _disc(grid.geometry, state.goal, params.keep_goal_radius_m)
        score[window] -= params.keep_goal_bonus_m * (dist <= params.keep_goal_radius_m)

    frontiers = find_frontiers(grid.free, grid.unknown, ~grid.occupied, score, params.frontier)
    lengths = np.minimum(frontiers.sizes * grid.geometry.resolution, params.frontier_size_cap_m)
    utility = frontiers.goal_scores - params.frontier_size_gain * lengths
    work_gain = (
        params.frontier_work_gain if any(p.in_cluster for p in peers) else params.frontier_work_gain_alone
    )
    if work_gain > 0.0:
        work = frontier_work(
            frontiers.labels, grid.unknown, grid.geometry.resolution, params.frontier_work_reach_m
        )
        utility = utility - work_gain * np.minimum(work, params.frontier_work_cap_m2)
    if np.isfinite(utility).any():
        order = utility
        if params.strategy == "minpos" and peers:
            order = _minpos_order(
                walls_only, logodds, geometry, xy, near_hits, peers, frontiers, utility, params
            )
        best = min(np.flatnonzero(np.isfinite(utility)), key=lambda k: (order[k], utility[k]))
        goal_cell = (int(frontiers.goal_rows[best]), int(frontiers.goal_cols[best]))
        return _planned(state, grid, costs, goal_cell, xy, t, params, EXPLORING, "a frontier")
    state = replace(state, last_plan_time_s=t)
    if not grid.free[grid.start]:  # a robot in unknown space: nothing to be done with yet
        return replace(state, mode=EXPLORING, reason="no map around it yet", goal=None, path=())
    if not state.looked:
        return _look_around(state, t, "before it may be done: no frontier it can reach")
    approach = _approach_cell(grid, costs, score, frontiers, xy, params)
    if approach is not None:
        return _planned(
            state, grid, costs, approach, xy, t, params, EXPLORING, "approaching frontiers out of reach"
        )
    what = "no frontier left" if frontiers.count == 0 else "no frontier it can reach"
    return _finished(state, grid, costs, xy, t, params, what)


def _planned(state, grid, costs, goal_cell, xy, t, params, mode: str, reason: str) -> ExplorerState:
    """``state`` heading for block ``goal_cell`` (reachable) in ``mode``."""
    path = plan_path(grid, costs, goal_cell, xy, params.planner)
    goal = tuple(float(v) for v in grid.geometry.center_of(*goal_cell))
    return replace(
        state,
        mode=mode,
        reason=reason,
        goal=goal,
        path=tuple(map(tuple, path.tolist())),
        last_plan_time_s=t,
        best_remaining_m=_length(path),
        looked=state.looked if mode != EXPLORING else False,
    )


def _minpos_order(grid, logodds, geometry, xy, near_hits, peers, frontiers, utility, params) -> np.ndarray:
    """float [n]: my MinPos rank for each frontier cluster (inf where it has no goal): the
    number of peers whose path cost to the cluster's goal is less than mine (equal, for a
    peer that wins ties). Every robot's cost comes from one planning grid (``grid``, or one
    without my scan hits on the peers' bodies), opened at every robot's start as mine is."""
    peer_xy = np.array([p.xy for p in peers], float)
    on_peers = (
        np.hypot(*(near_hits[:, None, :] - peer_xy[None, :, :]).transpose(2, 0, 1)).min(axis=1)
        <= params.peer_body_radius_m
    )
    if on_peers.any():
        grid = build_planning_grid(logodds, geometry, xy, params.planner, near_hits[~on_peers])
    everyone = np.vstack([np.asarray(xy, float)[None, :2], peer_xy])
    fields = cost_fields(opened_at(grid, peer_xy, params.planner), everyone)
    has_goal = np.isfinite(utility)
    rows, cols = frontiers.goal_rows[has_goal], frontiers.goal_cols[has_goal]
    at_goals = fields[:, rows, cols]  # [robots, clusters with a goal]
    mine, theirs = at_goals[0], at_goals[1:]
    wins = np.array([p.wins_ties for p in peers], bool)[:, None]
    closer = (theirs < mine) | ((theirs == mine) & wins & np.isfinite(mine))
    order = np.full(len(utility), np.inf)
    order[has_goal] = closer.sum(axis=0)
    return order


def _approach_cell(grid, costs, score, frontiers, xy, params) -> tuple[int, int] | None:
    """The reachable block (finite ``score``) nearest to a frontier cluster without a
    reachable goal, if it is at least ``approach_min_gain_m`` nearer to one than the robot:
    a better pose to see them from."""
    out_of_reach = np.flatnonzero(frontiers.goal_rows < 0) + 1
    if not len(out_of_reach):
        return None
    targets = np.isin(frontiers.labels, out_of_reach)
    distance = ndimage.distance_transform_edt(~targets, sampling=grid.geometry.resolution)
    candidates = np.isfinite(score)
    if not candidates.any():
        return None
    gap = np.where(candidates, distance, np.inf)
    flat = int(np.lexsort((costs.cost.ravel(), gap.ravel()))[0])
    cell = np.unravel_index(flat, gap.shape)
    if gap[cell] > distance[grid.start] - params.approach_min_gain_m:
        return None
    return int(cell[0]), int(cell[1])


def _finished(state, grid, costs, xy, t, params, what: str) -> ExplorerState:
    """No work left for the robot: ``when_done`` (return to the start, patrol, stay)."""
    done = replace(state, mode=DONE, reason=what, goal=None, path=())
    if params.when_done == "stay":
        return done
    start_cell = tuple(int(v) for v in grid.geometry.cell_of(np.asarray(state.start_xy)))
    at_start = math.dist(xy, state.start_xy) <= params.goal_tolerance_m
    if params.when_done == "return" or (not state.patrol_out and not at_start):
        if at_start:
            return replace(done, reason=f"{what}; back at the start")
        if not (grid.geometry.inside(*start_cell) and np.isfinite(costs.cost[start_cell])):
            return replace(done, reason=f"{what}; its start is out of reach")
        mode = RETURNING if params.when_done == "return" else PATROLLING
        return _planned(state, grid, costs, start_cell, xy, t, params, mode, f"{what}: {mode} to the start")
    reachable = np.where(np.isfinite(costs.cost), costs.cost, -np.inf)
    far_cell = tuple(int(v) for v in np.unravel_index(int(np.argmax(reachable)), reachable.shape))
    patrol = replace(state, patrol_out=True)
    return _planned(patrol, grid, costs, far_cell, xy, t, params, PATROLLING, f"{what}: patrolling out")


def _disc(geometry: GridGeometry, centre, radius: float):
    """(window slices, distances m of the window's cell centres to ``centre``): the cells of
    ``geometry`` within ``radius`` of ``centre`` lie in the window."""
    r_lo, c_lo = geometry.cell_of(np.asarray(centre, float) - radius)
    r_hi, c_hi = geometry.cell_of(np.asarray(centre, float) + radius)
    r0, r1 = max(int(r_lo), 0), min(int(r_hi) + 1, geometry.rows)
    c0, c1 = max(int(c_lo), 0), min(int(c_hi) + 1, geometry.cols)
    r1, c1 = max(r1, r0), max(c1, c0)
    centre_x = geometry.origin_x + (np.arange(c0, c1)[None, :] + 0.5) * geometry.resolution
    centre_y = geometry.origin_y + (np.arange(r0, r1)[:, None] + 0.5) * geometry.resolution
    return np.s_[r0:r1, c0:c1], np.hypot(centre_x - centre[0], centre_y - centre[1])


def _frontier_near(logodds, geometry, goal, params) -> bool:
    """Whether a frontier block (on the planning grid's blocks) is still within reach of the
    goal, judged from the current map in a small window around it."""
    layout = block_layout(geometry, params.planner)
    factor = layout.factor
    block_row, block_col = (int(v) for v in layout.geometry.cell_of(np.asarray(goal)))
    k = params.frontier.goal_reach_cells + 2
    r0, c0 = (block_row - k) * factor - layout.lead_rows, (block_col - k) * factor - layout.lead_cols
    size = (2 * k + 1) * factor
    window = np.zeros((size, size), np.float32)
    src_r0, src_c0 = max(r0, 0), max(c0, 0)
    src_r1, src_c1 = min(r0 + size, geometry.rows), min(c0 + size, geometry.cols)
    if src_r1 > src_r0 and src_c1 > src_c0:
        window[src_r0 - r0 : src_r1 - r0, src_c0 - c0 : src_c1 - c0] = logodds[src_r0:src_r1, src_c0:src_c1]
    free, _, unknown = block_classes(window, factor)
    return bool(frontier_mask(free, unknown)[1:-1, 1:-1].any())


def _length(path: np.ndarray) -> float:
    return float(np.hypot(*np.diff(path, axis=0).T).sum()) if len(path) > 1 else 0.0


def _locate(path: np.ndarray, xy: np.ndarray) -> tuple[np.ndarray, float]:
    """(cumulative arc length [n] at the waypoints, arc length of the point of ``path`` closest
    to ``xy``), m."""
    seg = np.diff(path, axis=0)
    lengths = np.hypot(seg[:, 0], seg[:, 1])
    cumulative = np.concatenate([[0.0], np.cumsum(lengths)])
    if not len(seg):
        return cumulative, 0.0
    u = np.clip(np.einsum("ij,ij->i", xy - path[:-1], seg) / np.maximum(lengths**2, 1e-12), 0.0, 1.0)
    foot = path[:-1] + u[:, None] * seg
    i = int(np.argmin(np.hypot(*(foot - xy).T)))
    return cumulative, float(cumulative[i] + u[i] * lengths[i])


def _point_at(path: np.ndarray, cumulative: np.ndarray, s) -> np.ndarray:
    """Points of ``path`` at arc lengths ``s`` (m, clipped to the path)."""
    return np.stack([np.interp(s, cumulative, path[:, 0]), np.interp(s, cumulative, path[:, 1])], axis=-1)


def _path_blocked(path: np.ndarray, xy: np.ndarray, hits_map: np.ndarray, params) -> bool:
    """Whether a scan hit lies within ``blocked_clearance_m`` of the next ``blocked_check_length_m``
    of path (from 0.1 m ahead of the robot's place on it)."""
    if len(path) < 2 or not len(hits_map):
        return False
    cumulative, s = _locate(path, xy)
    samples = _point_at(path, cumulative, np.arange(s + 0.1, s + params.blocked_check_length_m, 0.1))
    near = hits_map[
        np.hypot(*(hits_map - xy).T) <= params.blocked_check_length_m + params.blocked_clearance_m
    ]
    if not len(near) or not len(samples):
        return False
    gaps = np.hypot(samples[:, None, 0] - near[None, :, 0], samples[:, None, 1] - near[None, :, 1])
    return bool(gaps.min() < params.blocked_clearance_m)


def _pursue(path: np.ndarray, pose: np.ndarray, params: ExploreParams) -> tuple[float, float, float]:
    """Pure pursuit: (v m/s, w rad/s, remaining path length m)."""
    xy = pose[:2]
    cumulative, s = _locate(path, xy)
    remaining = float(cumulative[-1] - s)
    target = _point_at(path, cumulative, min(s + params.lookahead_m, cumulative[-1]))
    offset = target - xy
    distance = float(np.hypot(*offset))
    if distance < 1e-6:
        return 0.0, 0.0, remaining
    alpha = float(wrap(math.atan2(offset[1], offset[0]) - pose[2]))
    if abs(alpha) > params.rotate_in_place_angle_rad:
        rate = min(
            max(params.turn_gain_per_s * abs(alpha), params.min_turn_rate_radps), params.max_turn_rate_radps
        )
        return 0.0, math.copysign(rate, alpha), remaining
    floor = params.min_speed_fraction
    v = params.max_speed_mps * max(1.0 - abs(alpha) / params.rotate_in_place_angle_rad, floor)
    to_goal = float(np.hypot(*(path[-1] - xy)))
    v *= min(max(to_goal / params.goal_slowdown_distance_m, floor), 1.0)
    w = v * 2.0 * math.sin(alpha) / distance
    if abs(w) > params.max_turn_rate_radps:
        v *= params.max_turn_rate_radps / abs(w)
        w = math.copysign(params.max_turn_rate_radps, w)
    return v, w, remaining


def _track_progress(
    state: ExplorerState, xy: np.ndarray, remaining: float, t: float, params
) -> ExplorerState:
    """Restart the stuck timer on progress: moved ``stuck_distance_m`` from the last progress
    point, or shortened the remaining path by that much."""
    if (
        state.progress_xy is None
        or math.dist(xy, state.progress_xy) >= params.stuck_distance_m
        or remaining <= state.best_remaining_m - params.stuck_distance_m
    ):
        return replace(
            state,
            progress_xy=(float(xy[0]), float(xy[1])),
            progress_time_s=t,
            best_remaining_m=min(remaining, state.best_remaining_m),
        )
    return state


def _free_travel(hits_robot: np.ndarray, direction: float, params) -> float:
    """m the body can move straight forward (direction +1) or back (-1) before touching a hit,
    over a corridor ``side_margin_m`` wider than the body each side."""
    radius = params.planner.robot_radius_m
    ahead = direction * hits_robot[:, 0]
    lateral = np.abs(hits_robot[:, 1])
    inside = (ahead > 0.0) & (lateral < radius + params.side_margin_m)
    if not inside.any():
        return math.inf
    return float((ahead[inside] - np.sqrt(np.maximum(radius**2 - lateral[inside] ** 2, 0.0))).min())


def _freer_side(hits_robot: np.ndarray) -> float:
    """+1 (left) or -1 (right): the front quadrant whose nearest hit is further away."""
    ranges = np.hypot(hits_robot[:, 0], hits_robot[:, 1])
    front = hits_robot[:, 0] >= 0.0
    left = ranges[front & (hits_robot[:, 1] > 0.0)].min(initial=math.inf)
    right = ranges[front & (hits_robot[:, 1] < 0.0)].min(initial=math.inf)
    return 1.0 if left >= right else -1.0


def _guarded(v: float, w: float, hits_robot: np.ndarray, params) -> tuple[float, float]:
    """Cap the forward speed by the free travel ahead; when blocked, turn away from it."""
    if v <= 0.0:
        return v, w
    travel = _free_travel(hits_robot, 1.0, params)
    cap = params.max_speed_mps * min(
        max((travel - params.stop_distance_m) / (params.slow_distance_m - params.stop_distance_m), 0.0), 1.0
    )
    if cap <= 0.0:
        return 0.0, (
            w
            if abs(w) >= params.min_turn_rate_radps
            else _freer_side(hits_robot) * params.recovery_turn_rate_radps
        )
    if v > cap:
        w *= cap / v
        v = cap
    return v, w


def _recovery_command(
    state: ExplorerState, elapsed: float, hits_robot: np.ndarray, params
) -> tuple[float, float]:
    """Back up while the rear is clear, then rotate towards ``state.recovery_turn``."""
    if elapsed < params.backup_time_s:
        clear = _free_travel(hits_robot, -1.0, params) > params.stop_distance_m
        return (-params.backup_speed_mps if clear else 0.0), 0.0
    return 0.0, state.recovery_turn * params.recovery_turn_rate_radps
