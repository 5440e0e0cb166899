"""One robot's whole step per scan, as every host runs it (the agent process, the in-process
fleet of the tests): pure.

- ``robot_step``: SLAM, then exploration on the updated map; returns the new state and the
  velocity command (v m/s, w rad/s). The SLAM benchmark calls it alone.
- ``agent_tick``: ``robot_step`` on the fused cluster map, then the meeting coordinator;
  ``take_job_results`` feeds the merge jobs' results back. The caller sends the messages and
  may time the jobs.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import NamedTuple

import numpy as np

from agent.core.explore.explorer import ExploreParams, ExplorerState, Peer, explore_step
from agent.core.meeting.coordinator import (
    MeetingParams,
    MeetingState,
    fused_map,
    meeting_job_done,
    meeting_step,
    member_claims,
    neighbour_claims,
    set_goal,
)
from agent.core.slam.appendlog import AppendLog
from agent.core.slam.step import SlamParams, SlamState, finished, slam_step
from protocol.grid import GridGeometry, occupancy_int8
from protocol.messages import LaserScan
from protocol.params import Params, nested, non_negative


@dataclass(frozen=True)
class RobotParams(Params):
    slam: SlamParams = nested(SlamParams)
    explore: ExploreParams = nested(ExploreParams)
    # beams ending this close to a sighted peer are kept out of SLAM
    peer_mask_radius_m: float = non_negative(0.45)
    # False: SLAM and merging only, the robot is driven from outside (a log replay,
    # teleoperation) and commands are zero
    drive: bool = True


@dataclass(frozen=True)
class RobotState:
    """``slam`` is None until the first scan; ``explorer_status`` is 'starting' until then,
    later the explorer's mode ('exploring', 'recovering', 'looking', 'done', 'returning',
    'patrolling'; 'driven' when it does not drive itself), ``explorer.reason`` says why;
    ``last_stamp`` sim time (s) of the last scan."""

    slam: SlamState | None = None
    explorer: ExplorerState = field(default_factory=ExplorerState)
    explorer_status: str = "starting"
    scans_processed: int = 0
    last_stamp: float = 0.0
    scan_ticks: AppendLog = AppendLog(2)  # (seq, stamp s) of every scan SLAM processed, in order


def robot_init() -> RobotState:
    return RobotState()


def beam_angles(scan: LaserScan) -> np.ndarray:
    """Beam directions (rad, robot frame) of ``scan``."""
    return scan.angle_min + scan.angle_increment * np.arange(len(scan.ranges))


def beams_off_peers(ranges, angles, sightings, radius_m: float) -> np.ndarray:
    """Mask [k] of the beams whose endpoint (robot frame) is farther than ``radius_m`` from
    every sighted peer; ``sightings`` are (range m, bearing rad) pairs in the robot frame.
    Other robots are not part of the map: their returns must not be matched or inserted."""
    keep = np.ones(len(ranges), bool)
    if len(sightings) == 0:
        return keep
    peers = np.asarray(sightings, float).reshape(-1, 2)
    px, py = peers[:, 0] * np.cos(peers[:, 1]), peers[:, 0] * np.sin(peers[:, 1])
    ex, ey = ranges * np.cos(angles), ranges * np.sin(angles)
    d2 = (ex[:, None] - px[None, :]) ** 2 + (ey[:, None] - py[None, :]) ** 2
    return (d2 > radius_m**2).all(axis=1)


def robot_step(
    state: RobotState,
    scan: LaserScan,
    params: RobotParams,
    sightings=(),
    avoid_goals=(),
    explore_map=None,
    peers: tuple[Peer, ...] = (),
) -> tuple[RobotState, float, float]:
    """One scan: SLAM on the beams that did not hit a sighted peer (``sightings``: (range m,
    bearing rad) of robots seen at this scan), then exploration on the whole scan, on the
    SLAM grid or, if given, on ``explore_map`` = (float32 log-odds, GridGeometry) in the same
    map frame (e.g. the cluster's fused map), with the other robots ``peers`` (the cluster's
    members and neighbours) and the goals to steer clear of ``avoid_goals`` (map frame)."""
    angles = beam_angles(scan)
    keep = beams_off_peers(scan.ranges, angles, sightings, params.peer_mask_radius_m)
    slam = slam_step(state.slam, scan.ranges[keep], angles[keep], scan.range_max, scan.odom, params.slam)
    state = replace(
        state,
        slam=slam,
        scans_processed=state.scans_processed + 1,
        last_stamp=scan.stamp,
        scan_ticks=state.scan_ticks.appended((scan.seq, scan.stamp)),
    )
    if not params.drive:
        return replace(state, explorer_status="driven"), 0.0, 0.0
    logodds, geometry = (slam.grid.logodds, slam.grid.geometry) if explore_map is None else explore_map
    explorer, v_mps, w_radps, status = explore_step(
        state.explorer,
        logodds,
        geometry,
        slam.pose,
        scan.ranges,
        angles,
        scan.range_max,
        scan.stamp,
        params.explore,
        avoid_goals,
        peers,
        robot_beams=~keep,
    )
    return replace(state, explorer=explorer, explorer_status=status), v_mps, w_radps


def robot_finished(state: RobotState, params: RobotParams) -> RobotState:
    """``state`` with its SLAM's waiting loop constraints solved in (``slam.finished``): what
    a robot does before it reports its final map and trajectory."""
    slam = None if state.slam is None else finished(state.slam, params.slam)
    return state if slam is state.slam else replace(state, slam=slam)


def robot_trajectory(state: RobotState) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(seqs int64 [n], stamps s [n], T_map_robot [n, 3]) of every scan SLAM processed, at the
    pose graph's current solution."""
    if state.slam is None:
        return np.zeros(0, np.int64), np.zeros(0), np.zeros((0, 3))
    ticks = state.scan_ticks.array()
    return ticks[:, 0].astype(np.int64), ticks[:, 1], state.slam.trajectory()


def robot_map(state: RobotState) -> tuple[np.ndarray, GridGeometry]:
    """The map as ROS int8 occupancy and its geometry (map frame); 1 unknown cell before any scan."""
    if state.slam is None:
        return np.full((1, 1), -1, np.int8), GridGeometry(0.05, 0.0, 0.0, 1, 1)
    grid = state.slam.grid
    return occupancy_int8(grid.logodds), grid.geometry


class AgentTick(NamedTuple):
    """What ``agent_tick`` gives: the next robot and meeting states, the velocity command
    (``v_mps`` m/s, ``w_radps`` rad/s), the peer messages to send, the merge jobs to run and
    the merge events."""

    robot: RobotState
    meeting: MeetingState
    v_mps: float
    w_radps: float
    outgoing: tuple
    jobs: tuple
    events: tuple


class JobResults(NamedTuple):
    """The meeting state after taking job results, the peer messages to send, and the merge
    events as (event, job) pairs in order."""

    meeting: MeetingState
    outgoing: list
    events: list


def agent_tick(
    robot: RobotState,
    meeting: MeetingState,
    scan: LaserScan,
    detections,
    heard,
    robot_params: RobotParams,
    meeting_params: MeetingParams,
) -> AgentTick:
    """``detections``: this scan's PeerSightings; ``heard``: peer messages admitted by the
    radio since the last scan."""
    explore_map = None
    if robot.slam is not None and meeting.sharing.layer is not None:
        meeting, explore_map = fused_map(meeting, robot.slam)
    robot, v_mps, w_radps = robot_step(
        robot,
        scan,
        robot_params,
        tuple((s.range_m, s.bearing) for s in detections),
        explore_map=explore_map,
        peers=tuple(Peer(*claim) for claim in member_claims(meeting))
        + tuple(Peer(*claim, in_cluster=False) for claim in neighbour_claims(meeting)),
    )
    meeting = set_goal(meeting, robot.explorer.goal)
    meeting, outgoing, jobs, events = meeting_step(
        meeting,
        t=scan.stamp,
        slam=robot.slam,
        scan=scan,
        sightings=detections,
        heard=tuple(heard),
        params=meeting_params,
    )
    return AgentTick(robot, meeting, v_mps, w_radps, outgoing, jobs, events)


def finish_jobs(meeting: MeetingState, jobs, t: float, params: MeetingParams, run) -> JobResults:
    """Run each job with ``run(job) -> JobResult`` and take its result."""
    return take_job_results(meeting, [(job, run(job)) for job in jobs], t, params)


def take_job_results(meeting: MeetingState, done, t: float, params: MeetingParams) -> JobResults:
    """Take the results ``done`` [(job, JobResult)] in order at sim time ``t`` (s), however
    long after their jobs were issued."""
    outgoing, events = [], []
    for job, result in done:
        meeting, out, job_events = meeting_job_done(meeting, job, result, t, params)
        outgoing.extend(out)
        events.extend((e, job) for e in job_events)
    return JobResults(meeting, outgoing, events)
