"""The simulated world: physics, sensors and radio of all robots, one tick at a time.

``World.step(commands)`` applies each robot's velocity command for one tick (the laser
period) and returns everything the world publishes for the end of that tick: per robot a
``LaserScan`` (with the odometry pose at capture), ``Odometry``, ``PeerDetections`` and its
``LinkRow``, plus one ``TruthFrame``. Messages carry ``seq`` = tick number (the first step is
tick 1) and ``stamp`` = sim time (s). True world-frame poses appear only in the TruthFrame
(with each robot's odometry origin T_world_odom, its true pose at tick 0); each robot's
odometry starts at (0, 0, 0) in its own odom frame. Deterministic: the same
plan, ids, params and seed give identical outputs.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from protocol.messages import (
    InFlight,
    LaserScan,
    LinkEntry,
    LinkRow,
    Odometry,
    PeerDetections,
    PeerSighting,
    TruthFrame,
)
from worldsim.floorplan import FloorPlan, standing_problem, starts_for
from worldsim.params import WorldParams
from worldsim.physics import Physics
from worldsim.radio import cut_faults, fault_loss, link_table
from worldsim.resume import STAMP_TOLERANCE_S, WorldResume
from worldsim.sensors import detect_peers, laser_ranges, odometry_step


@dataclass(frozen=True)
class TickOutput:
    """What the world publishes for tick ``seq``; dicts are keyed by robot id."""

    seq: int
    stamp: float
    scans: dict
    odometry: dict
    peers: dict
    links: dict
    truth: TruthFrame
    last: bool = False  # a log replay's last tick: the source stops after publishing it


def link_rows(ids, seq: int, stamp: float, table, in_flight: dict) -> dict:
    """{robot: LinkRow} from ``link_table``'s (distance, walls crossed, loss) and the radio
    frames in flight {receiver: {sender: frames}}."""
    distance, crossed, loss = table
    rows = {}
    for i, rid in enumerate(ids):
        entries = tuple(
            LinkEntry(
                peer=ids[j],
                distance_m=float(distance[i, j]),
                walls=int(crossed[i, j]),
                loss=float(loss[i, j]),
            )
            for j in range(len(ids))
            if j != i
        )
        flying = tuple(InFlight(peer=s, frames=n) for s, n in sorted(in_flight.get(rid, {}).items()))
        rows[rid] = LinkRow(robot=rid, seq=seq, stamp=stamp, links=entries, in_flight=flying)
    return rows


class World:
    """``robot_ids`` start at ``starts_for(plan, n, rng)``; ``rng`` drives all sensor noise.
    A ``resume`` (a restarted world) names the robots instead: they stand at its poses, the
    ticks go on after its tick, its link faults are in force; odometry starts again there."""

    def __init__(
        self,
        plan: FloorPlan,
        robot_ids,
        params: WorldParams,
        rng: np.random.Generator,
        resume: WorldResume | None = None,
    ):
        self.plan = plan
        self.robot_ids = tuple(robot_ids if resume is None else resume.robot_ids)
        if len(set(self.robot_ids)) != len(self.robot_ids) or not self.robot_ids:
            raise ValueError(f"robot ids must be distinct and non-empty, got {self.robot_ids}")
        self.params = params
        self.rng = rng
        self._index = {rid: i for i, rid in enumerate(self.robot_ids)}
        if resume is None:
            starts = np.array(starts_for(plan, len(self.robot_ids), rng), float)
        else:
            starts = np.array([r.pose for r in resume.robot], float)
        self.physics = Physics(plan.walls, starts, params.physics)
        self.seq = 0 if resume is None else resume.seq
        self.sim_time = self.seq * params.tick_s
        if resume is not None and abs(self.sim_time - resume.stamp_s) > STAMP_TOLERANCE_S:
            raise ValueError(
                f"resume: stamp_s {resume.stamp_s:g} is not tick {resume.seq}'s ({self.sim_time:g} s "
                f"at tick_s {params.tick_s:g})"
            )
        self._true = self.physics.poses()
        self._odom_origins = (
            self._true.copy()
        )  # T_world_odom of each robot: its pose at tick 0 (or the resume)
        self._odom = np.zeros((len(self.robot_ids), 3))
        self._walls = np.asarray(plan.walls, float)
        self.link_faults = cut_faults(params.cuts)  # the chaos of the radio (``fault_loss``)
        if resume is not None:
            self.link_faults += resume.link_faults()

    def add_robot(self, rid: str, pose) -> None:
        """A robot ``rid`` joins at ``pose`` (x m, y m, theta rad, world frame) from the next
        tick on, standing still; its odometry frame is that pose. ValueError if ``rid`` is
        taken or ``pose`` is no place to stand (``standing_problem``)."""
        if rid in self._index:
            raise ValueError(f"robot {rid!r} is in the world already")
        problem = standing_problem(self.plan, pose)
        if problem is not None:
            raise ValueError(f"robot {rid!r}: {problem}")
        pose = np.asarray(pose, float).reshape(1, 3)
        self.physics.add_robot(pose[0])
        self._index[rid] = len(self.robot_ids)
        self.robot_ids += (rid,)
        self._true = self.physics.poses()
        self._odom_origins = np.vstack([self._odom_origins, self._true[-1:]])
        self._odom = np.vstack([self._odom, np.zeros((1, 3))])

    def reset_odometry(self, rid: str) -> None:
        """Robot ``rid``'s base reboots: its odometry starts again at (0, 0, 0), its odometry
        frame its true pose now (the truth's T_world_odom follows). ValueError if unknown."""
        if rid not in self._index:
            raise ValueError(f"robot {rid!r} is not in the world")
        i = self._index[rid]
        self._odom_origins[i] = self._true[i]
        self._odom[i] = 0.0

    def true_poses(self) -> np.ndarray:
        """Current true poses float [n, 3], world frame (for tests and evaluation)."""
        return self._true.copy()

    def step(self, commands: dict, in_flight: dict | None = None) -> TickOutput:
        """Drive for one tick with ``commands`` {robot id: (v m/s, w rad/s)} (robots without a
        command stand still) and sense at the end of the tick. ``in_flight`` {receiver:
        {sender: frames}}: radio frames sent on the previous tick, told in each LinkRow."""
        cmd = np.zeros((len(self.robot_ids), 2))
        for rid, (v, w) in commands.items():
            if rid not in self._index:
                raise ValueError(f"command for unknown robot {rid!r}")
            cmd[self._index[rid]] = (v, w)
        p = self.params
        self.physics.step(cmd, p.tick_s, p.substeps)
        before, self._true = self._true, self.physics.poses()
        self._odom, twist = odometry_step(self._odom, before, self._true, p.tick_s, p.odometry, self.rng)
        self.seq += 1
        self.sim_time = self.seq * p.tick_s
        return self._sense(twist, in_flight or {})

    def _sense(self, twist: np.ndarray, in_flight: dict) -> TickOutput:
        p, seq, stamp, ids = self.params, self.seq, self.sim_time, self.robot_ids
        xy = self._true[:, :2]
        scans, odometry, peers = {}, {}, {}
        for i, rid in enumerate(ids):
            others = np.delete(xy, i, axis=0)
            ranges = laser_ranges(
                self._true[i], others, self._walls, p.laser, p.physics.robot_radius_m, self.rng
            )
            odom = tuple(float(v) for v in self._odom[i])
            scans[rid] = LaserScan(
                robot=rid,
                seq=seq,
                stamp=stamp,
                angle_min=p.laser.angle_min,
                angle_increment=p.laser.angle_increment,
                range_max=p.laser.range_max_m,
                ranges=ranges,
                odom=odom,
            )
            odometry[rid] = Odometry(
                robot=rid, seq=seq, stamp=stamp, pose=odom, twist=(float(twist[i, 0]), float(twist[i, 1]))
            )
        for i, seen in enumerate(detect_peers(self._true, self._walls, p.peers, self.rng)):
            sightings = tuple(PeerSighting(peer=ids[j], range_m=r, bearing=b) for j, r, b in seen)
            peers[ids[i]] = PeerDetections(robot=ids[i], seq=seq, stamp=stamp, sightings=sightings)
        links = link_rows(
            ids,
            seq,
            stamp,
            link_table(xy, self._walls, p.link, fault_loss(self.link_faults, ids, stamp)),
            in_flight,
        )
        truth = TruthFrame(
            seq=seq,
            stamp=stamp,
            robots=ids,
            poses=self._true.copy(),
            odom_origins=self._odom_origins.copy(),
            source_stamps=np.full(len(ids), stamp),
        )
        return TickOutput(
            seq=seq, stamp=stamp, scans=scans, odometry=odometry, peers=peers, links=links, truth=truth
        )
