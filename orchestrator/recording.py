"""What ``--record`` writes, message by message: the functional core of the recorder. It is
handed the orchestrator's messages in arrival order and returns the ROS 2 messages to write
(``Record``), stamped with the sim clock, or in a replay with the log's stamps (a tick's
``TruthFrame.source_stamps``).

A message of tick k waits for that tick's truth frame (the world sends it after the tick's
sensor messages), which stamps it and places the robot's map frame in the world; a tick a
lockstep world sends again is taken once. Each cluster's merged map is fused once every
``cluster_map_every_s``, when the first snapshot of the next interval comes, from its
members' latest snapshots (``report.fuse_clusters``, the report's ``cluster-*`` maps at the
end).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from orchestrator import ros_messages as ros
from orchestrator.report import fuse_clusters
from protocol import messages as ours
from protocol.grid import GridGeometry

REPUBLISHED = ("truth", "scan", "odom")  # what a world sends again: one of each per tick and robot


@dataclass(frozen=True)
class Record:
    """One ROS 2 message to write on ``topic`` at ``t_s`` (s); ``latched``: its channel offers
    transient local durability (maps)."""

    topic: str
    msgtype: str
    t_s: float
    message: object
    latched: bool = False


def floor_plan_record(occupied: np.ndarray, reachable_free: np.ndarray, g: GridGeometry) -> Record:
    """The true floor plan on ``/truth/map`` in ``world`` at 0 s: walls 100, the free space a
    robot can reach 0, the rest unknown."""
    cells = np.full(occupied.shape, -1, np.int8)
    cells[reachable_free] = 0
    cells[occupied] = 100
    grid = ros.occupancy_grid(cells, g.resolution, (g.origin_x, g.origin_y), 0.0, ros.WORLD_FRAME)
    return Record(ros.TRUTH_MAP_TOPIC, ros.OCCUPANCY_GRID, 0.0, grid, latched=True)


class Recording:
    """``T_world_map(robot, sim_s)``: the robot's map frame in the world at sim time sim_s
    (None: not known yet); ``scan_time_s``: the laser's period; ``cluster_map_every_s``: the
    sim s between a cluster's merged maps; ``replay``: stamp with the log's times."""

    def __init__(
        self,
        T_world_map: Callable[[str, float], object],
        scan_time_s: float,
        cluster_map_every_s: float,
        replay: bool,
    ):
        self.T_world_map, self.scan_time_s = T_world_map, scan_time_s
        self.cluster_map_every_s, self.replay = cluster_map_every_s, replay
        self.truth: dict[int, ours.TruthFrame] = {}
        self.newest: dict[tuple[str, str], int] = {}  # (kind, robot) -> the newest tick taken
        self.placements: dict[tuple, object] = {}  # (robot, pid) -> T_world_map of that start
        self.last_truth_seq = -1
        self.waiting: list[tuple[str, object]] = []  # messages of ticks whose truth is still to come
        self.status: dict[str, ours.AgentStatus] = {}  # each robot's latest
        self.maps: dict[str, ours.MapSnapshot] = {}  # each robot's latest snapshot
        self.cluster_slot: int | None = None  # the interval of the clusters' maps being gathered
        self.maps_changed = False

    def take(self, kind: str, message) -> list[Record]:
        """The records of ``message`` (kind ``truth``, ``scan``, ``odom``, ``status`` or
        ``map``), and of those it releases."""
        if kind in REPUBLISHED:
            key = (kind, getattr(message, "robot", ""))
            if message.seq <= self.newest.get(key, -1):
                return []  # a lockstep world publishes a tick again while it waits for an agent
            self.newest[key] = message.seq
        if kind == "truth":
            self.truth[message.seq] = message
            self.last_truth_seq = max(self.last_truth_seq, message.seq)
            out = self._records(kind, message)
            ready = [(k, m) for k, m in self.waiting if m.seq <= message.seq]
            self.waiting = [(k, m) for k, m in self.waiting if m.seq > message.seq]
            for k, m in ready:
                out += self._records(k, m)
            return out
        if message.seq > self.last_truth_seq:
            self.waiting.append((kind, message))
            return []
        return self._records(kind, message)

    def finish(self, final_maps: dict[str, ours.MapSnapshot]) -> list[Record]:
        """The messages still waiting, the robots' final maps (answers to the run's last
        queries) and the clusters' maps fused from them."""
        out = []
        for kind, message in self.waiting:
            out += self._records(kind, message)
        self.waiting = []
        for snap in final_maps.values():
            out.append(self._map_record(snap))
            self.maps[snap.robot] = snap
            self.maps_changed = True
        return out + self._cluster_records()

    # ------------------------------------------------------------------------ records

    def _t_s(self, robot: str, seq: int, sim_s: float) -> float:
        frame = self.truth.get(seq) if self.replay else None
        if frame is None or robot not in frame.robots:
            return sim_s
        return float(frame.source_stamps[frame.robots.index(robot)])

    def _records(self, kind: str, m) -> list[Record]:
        if kind == "truth":
            out = []
            for i, r in enumerate(m.robots):
                t = self._t_s(r, m.seq, m.stamp)
                out.append(
                    Record(
                        ros.topic(r, "truth/pose"),
                        ros.POSE_STAMPED,
                        t,
                        ros.pose_stamped(t, ros.WORLD_FRAME, m.poses[i]),
                    )
                )
            return out
        t = self._t_s(m.robot, m.seq, m.stamp)
        if kind == "scan":
            return [
                Record(ros.topic(m.robot, "scan"), ros.LASER_SCAN, t, ros.laser_scan(m, t, self.scan_time_s))
            ]
        if kind == "odom":
            return [Record(ros.topic(m.robot, "odom"), ros.ODOMETRY, t, ros.odometry(m, t))]
        if kind == "status":
            self.status[m.robot] = m
            estimate = ros.pose_stamped(t, ros.frame(m.robot, "map"), m.pose)
            return [
                Record(ros.topic(m.robot, "pose"), ros.POSE_STAMPED, t, estimate),
                Record(ros.TF_TOPIC, ros.TF_MESSAGE, t, ros.tf_message(self._transforms(m, t))),
            ]
        out = []  # a map snapshot: the clusters' maps of the interval before its own first
        slot = int(m.stamp // self.cluster_map_every_s)
        if self.cluster_slot is not None and slot > self.cluster_slot:
            out += self._cluster_records()
        self.cluster_slot = slot if self.cluster_slot is None else max(self.cluster_slot, slot)
        self.maps[m.robot] = m
        self.maps_changed = True
        return [*out, self._map_record(m)]

    def _transforms(self, status: ours.AgentStatus, t_s: float) -> list:
        out = ros.robot_transforms(status, t_s, self._placement(status.robot, status.stamp))
        frame_robot = status.cluster_frame
        if frame_robot and len(status.cluster_members) > 1:
            T_world_frame = self._placement(frame_robot, status.stamp)
            if T_world_frame is not None:
                out.append(ros.cluster_placement(frame_robot, t_s, T_world_frame))
        return out

    def _placement(self, robot: str, sim_s: float):
        """T_world_map of ``robot``'s start that sent its latest status, once known (a start's
        map frame stays where it is)."""
        key = (robot, self.status[robot].pid if robot in self.status else None)
        if key not in self.placements:
            T_world_map = self.T_world_map(robot, sim_s)
            if T_world_map is None:
                return None
            self.placements[key] = T_world_map
        return self.placements[key]

    def _map_record(self, snap: ours.MapSnapshot) -> Record:
        t = self._t_s(snap.robot, snap.seq, snap.stamp)
        grid = ros.occupancy_grid(
            snap.occupancy, snap.resolution, snap.origin, t, ros.frame(snap.robot, "map")
        )
        return Record(ros.topic(snap.robot, "map"), ros.OCCUPANCY_GRID, t, grid, latched=True)

    def _cluster_records(self) -> list[Record]:
        if not self.maps_changed:
            return []
        self.maps_changed = False
        out = []
        for frame_robot, (occupancy, g, members) in fuse_clusters(self.maps, self.status).items():
            latest = max((self.maps[r] for r in members), key=lambda s: s.stamp)
            t = self._t_s(latest.robot, latest.seq, latest.stamp)
            grid = ros.occupancy_grid(
                occupancy, g.resolution, (g.origin_x, g.origin_y), t, ros.cluster_frame(frame_robot)
            )
            out.append(Record(ros.cluster_topic(frame_robot), ros.OCCUPANCY_GRID, t, grid, latched=True))
        return out
