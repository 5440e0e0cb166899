"""A CARMEN log or ROS bag played as robots: the same tick outputs as ``worldsim.world.World``.

``LogReplay(log, robot_ids, params, rng)`` cuts the log into one contiguous segment per robot
(``worldsim.carmen.split_log``: each in its own odometry frame, none knowing where the others
start) and plays them side by side, one scan of every robot per tick. The agents' velocity
commands are ignored: the log drives the robots.

Time: tick k (k = 1, 2, ...) plays scan k - 1 of every segment; its ``stamp`` is the first
segment's log time since that segment's start plus one median scan period, so a one-robot
replay keeps the log's own timing. ``TruthFrame.source_stamps`` gives every robot's log
timestamp of the scan it plays. Segments play as many ticks as the shortest has scans (a
longer one loses at most one scan at its end, ``scans_not_played`` counts them).

Truth: the log's reference trajectory (world frame = the corrected log's map frame),
interpolated to scans that have no reference pose of their own (linear in x, y and the
unwrapped heading; clamped at the ends); ``odom_origins`` is each segment's T_world_odom.

Radio: the link table of the reference positions with no walls (the log has no floor plan).
Sight: robot i sees robot j within ``PeerParams.max_range_m`` when i's own beam towards j
reaches at least as far as j (the log's scan stands in for a floor plan). The robots are
not in each other's scans: each segment was logged at another time.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from protocol.messages import LaserScan, Odometry, PeerDetections, PeerSighting, TruthFrame
from protocol.run import BagTopics
from worldsim.bag import is_bag, read_bag
from worldsim.carmen import (
    CarmenError,
    CarmenLog,
    ReferenceTrajectory,
    T_world_odom,
    attach_reference,
    from_corrected,
    read_carmen,
    split_log,
)
from worldsim.params import WorldParams
from worldsim.radio import cut_faults, fault_loss, link_table
from worldsim.sensors import detections
from worldsim.world import TickOutput, link_rows


@dataclass(frozen=True)
class Pacing:
    tick_s: float  # the median scan period (what --speed paces by on average)


def reference_at(log: CarmenLog, t_s: np.ndarray) -> np.ndarray:
    """Reference poses [len(t_s), 3] (world frame) at log times ``t_s`` (s)."""
    ref = log.reference
    if ref is None or len(ref.t_s) == 0:
        raise ValueError(f"{log.source}: no reference trajectory to score against")
    theta = np.unwrap(ref.poses[:, 2])
    out = np.stack(
        [
            np.interp(t_s, ref.t_s, ref.poses[:, 0]),
            np.interp(t_s, ref.t_s, ref.poses[:, 1]),
            np.interp(t_s, ref.t_s, theta),
        ],
        axis=1,
    )
    out[:, 2] = np.arctan2(np.sin(out[:, 2]), np.cos(out[:, 2]))
    return out


def scan_line_of_sight(
    poses: np.ndarray,
    ranges: np.ndarray,
    angle_min: np.ndarray,
    angle_increment: np.ndarray,
    beam_count: np.ndarray,
    robot_radius: float,
) -> np.ndarray:
    """bool [n, n]: whether robot i's beam nearest the bearing to robot j (within the scan's
    field of view) reaches j. ``poses`` [n, 3] world frame, ``ranges`` [n, width] m, robot
    i's scan the first ``beam_count[i]`` of its row, beam b at ``angle_min[i] + b *
    angle_increment[i]`` rad."""
    n = len(poses)
    delta = poses[None, :, :2] - poses[:, None, :2]
    distance = np.hypot(delta[..., 0], delta[..., 1])
    bearing = np.arctan2(delta[..., 1], delta[..., 0]) - poses[:, None, 2]
    bearing = np.arctan2(np.sin(bearing), np.cos(bearing))
    beam = np.rint((bearing - angle_min[:, None]) / angle_increment[:, None]).astype(np.int64)
    in_view = (beam >= 0) & (beam < beam_count[:, None])
    reach = np.take_along_axis(ranges, np.clip(beam, 0, ranges.shape[1] - 1), axis=1)
    return in_view & (reach >= distance - robot_radius) & ~np.eye(n, dtype=bool)


class LogReplay:
    """``robot_ids`` play ``log`` cut into ``len(robot_ids)`` segments; ``rng`` drives the
    detector noise. ``step`` returns a ``TickOutput`` with ``last`` set on the final tick."""

    def __init__(self, log: CarmenLog, robot_ids, params: WorldParams, rng: np.random.Generator):
        self.robot_ids = tuple(robot_ids)
        if len(set(self.robot_ids)) != len(self.robot_ids) or not self.robot_ids:
            raise ValueError(f"robot ids must be distinct and non-empty, got {self.robot_ids}")
        if log.reference is None:
            raise ValueError(f"{log.source}: the log has no reference trajectory")
        self.segments = split_log(log, len(self.robot_ids))
        self.ticks = min(s.n_scans for s in self.segments)
        if self.ticks < 2:
            raise ValueError(
                f"{log.source}: {log.n_scans} scans are too few for {len(self.robot_ids)} robots"
            )
        self.scans_not_played = sum(s.n_scans for s in self.segments) - self.ticks * len(self.segments)
        self.world_params = params
        self.rng = rng
        first = self.segments[0].t_s
        self.params = Pacing(tick_s=float(np.median(np.diff(first[: self.ticks]))))
        self._stamps = first[: self.ticks] - first[0] + self.params.tick_s
        self._truth = [reference_at(s, s.t_s[: self.ticks]) for s in self.segments]
        self._origins = np.array([T_world_odom(s) for s in self.segments])
        self.seq = 0
        self.sim_time = 0.0
        self.link_faults = cut_faults(params.cuts)  # the chaos of the radio (``fault_loss``)

    def add_robot(self, rid: str, pose) -> None:
        raise ValueError("a log replay plays the log's robots only: no spawn")

    def step(self, commands: dict, in_flight: dict | None = None) -> TickOutput:
        """Play the next scan of every robot (``commands`` are ignored: the log drives)."""
        if self.seq >= self.ticks:
            raise ValueError("the log has been played to its end")
        k, ids = self.seq, self.robot_ids
        self.seq += 1
        self.sim_time = stamp = float(self._stamps[k])
        seq = self.seq
        true = np.array([t[k] for t in self._truth])
        ranges = np.stack([s.ranges[k] for s in self.segments])
        scans, odometry, peers = {}, {}, {}
        for rid, s in zip(ids, self.segments, strict=True):
            odom = tuple(float(v) for v in s.odom_poses[k])
            range_max = float(s.range_max[k])
            scans[rid] = LaserScan(
                robot=rid,
                seq=seq,
                stamp=stamp,
                angle_min=float(s.angle_min[k]),
                angle_increment=float(s.angle_increment[k]),
                range_max=range_max,
                ranges=np.minimum(s.scan_ranges(k), range_max).astype(np.float32),
                odom=odom,
            )
            odometry[rid] = Odometry(robot=rid, seq=seq, stamp=stamp, pose=odom, twist=self._twist(s, k))
        p = self.world_params
        sight = scan_line_of_sight(
            true,
            ranges,
            np.array([s.angle_min[k] for s in self.segments]),
            np.array([s.angle_increment[k] for s in self.segments]),
            np.array([s.beam_count[k] for s in self.segments]),
            p.replay.robot_radius_m,
        )
        for i, seen in enumerate(detections(true, sight, p.peers, self.rng)):
            peers[ids[i]] = PeerDetections(
                robot=ids[i],
                seq=seq,
                stamp=stamp,
                sightings=tuple(PeerSighting(peer=ids[j], range_m=r, bearing=b) for j, r, b in seen),
            )
        links = link_rows(
            ids,
            seq,
            stamp,
            link_table(true[:, :2], np.zeros((0, 4)), p.link, fault_loss(self.link_faults, ids, stamp)),
            in_flight or {},
        )
        truth = TruthFrame(
            seq=seq,
            stamp=stamp,
            robots=ids,
            poses=true,
            odom_origins=self._origins.copy(),
            source_stamps=np.array([s.t_s[k] for s in self.segments]),
        )
        return TickOutput(
            seq=seq,
            stamp=stamp,
            scans=scans,
            odometry=odometry,
            peers=peers,
            links=links,
            truth=truth,
            last=self.seq == self.ticks,
        )

    @staticmethod
    def _twist(segment: CarmenLog, k: int) -> tuple[float, float]:
        """(v m/s, w rad/s) of the odometry between scan k - 1 and k (0 at the first scan)."""
        if k == 0:
            return (0.0, 0.0)
        a, b = segment.odom_poses[k - 1], segment.odom_poses[k]
        dt = max(float(segment.t_s[k] - segment.t_s[k - 1]), 1e-6)
        dtheta = float(np.arctan2(np.sin(b[2] - a[2]), np.cos(b[2] - a[2])))
        return (float(np.hypot(*(b[:2] - a[:2]))) / dt, dtheta / dt)


def load_replay_log(
    path: str,
    *,
    reference: str | None = None,
    poses_are_reference: bool = False,
    on_error: str = "fail",
    topics: BagTopics = BagTopics(),
    params: WorldParams = WorldParams(),
    rng: np.random.Generator | None = None,
) -> tuple[CarmenLog, str]:
    """The log at ``path`` (a CARMEN log, or a ROS bag: ``worldsim.bag.is_bag``, read from
    ``topics``) ready to replay, and a one-line note of where its scans, odometry and
    reference come from.

    - ``reference``: a SLAM-corrected log of the same run (e.g. csail-corrected.log.gz for
      mit-csail.clf); its poses become the reference at the scans with identical ranges.
    - ``poses_are_reference``: the log itself is corrected (intel, fr-campus): its poses are
      the reference and the odometry is synthesized from their increments with seeded noise
      (``rng``, the simulator's odometry model, ``params.odometry``).
    - neither: the log's odometry stands in as the reference (scores then compare against
      raw odometry and mean little).
    Raises ``CarmenError`` naming the file and line (a bag: topic and message) of a malformed log."""
    if is_bag(path):
        log, source_note = read_bag(path, topics, on_error=on_error, params=params.replay.bag)
    else:
        log, source_note = read_carmen(path, on_error=on_error, params=params.replay.carmen), ""
    source_note = f"{source_note}; " if source_note else ""
    if poses_are_reference:
        if reference is not None:
            raise ValueError("give --reference or --poses-are-reference, not both")
        if rng is None:
            raise ValueError("synthetic odometry needs a seeded generator")
        return from_corrected(log, params.odometry, rng), source_note + (
            "odometry SYNTHESIZED from the log's corrected poses plus seeded noise; "
            f"reference = {log.source}'s poses"
        )
    if reference is not None:
        log = attach_reference(log, read_carmen(reference, on_error=on_error, params=params.replay.carmen))
        if len(log.reference.t_s) == 0:
            raise CarmenError(f"{reference}: no scan matches a scan of {path}")
        return log, source_note + (
            f"raw odometry; reference = {log.reference.source}, {len(log.reference.t_s)} poses "
            f"({log.reference.unmatched} corrected scans unmatched)"
        )
    own = ReferenceTrajectory(
        t_s=log.t_s.copy(),
        poses=log.odom_poses.copy(),
        scan_index=np.arange(log.n_scans),
        unmatched=0,
        source=f"{log.source} odometry (no reference given)",
    )
    return dataclasses.replace(log, reference=own), (
        f"{source_note}raw odometry; NO reference: scores compare against odometry"
    )
