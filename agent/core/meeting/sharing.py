"""What cluster members share once merged: their maps (blended into mine for exploration)
and their exploration goals and poses.

- Members in contact get my map every ``map_share_period_s`` when it changed (a transfer of
  kind "map", ``SharedMap``); I note the version I share in my cluster state, and a
  received member map's version likewise. A committed merge seeds the peer's map from its
  bundle and shares mine at once (``agent.core.meeting.agreement``).
- Members in contact also get my goal and my pose (``MemberGoal``, every beacon period); a
  member silent for longer than ``goal_max_age_s`` (sim time) is forgotten, its claim with it.
- Exploration runs on ``fused_map`` (my map with the members' maps blended in, by the
  cluster transforms), coordinated with ``member_claims`` (the members' positions and goals
  in my frame); the explorer's goal goes in by ``set_goal``.
  Maps are never modified by a merge: the fused map is derived from the cluster state.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from typing import TYPE_CHECKING

import numpy as np

from agent.core.meeting.cluster import cluster_of, note_map_version, robot_order_key, transforms_from
from agent.core.meeting.contacts import in_contact
from agent.core.meeting.member_maps import FusedLayer, MemberMap, fused_layer, fused_logodds, map_digest
from agent.core.meeting.step import Group, Step
from agent.core.meeting.transfer import outbound_start
from agent.core.slam.step import SlamState
from protocol import codec
from protocol.grid import GridGeometry
from protocol.peer import MemberGoal, SharedMap
from protocol.se2 import transform_points

if TYPE_CHECKING:
    from agent.core.meeting.coordinator import MeetingState

MAP_KIND = "map"  # the transfer kind of a SharedMap


@dataclass(frozen=True)
class Share:
    """My map shares to one member in its ``incarnation``: the transfer in flight (id, map
    version) if any, and the newest version it acknowledged in full."""

    in_flight_id: int | None = None
    in_flight_version: int = -1
    delivered_version: int = -1
    incarnation: int = 0


def _share(step: Step, member: str) -> Share:
    """My share to ``member`` as it is now: a later incarnation of it has none of my map."""
    share = step.sharing.shares.get(member, Share())
    now = step.cluster.incarnation_of(member) or 0
    return share if share.incarnation == now else Share(incarnation=now)


@dataclass(frozen=True, eq=False)
class Sharing(Group):
    """The members' maps and goals I hold, my shares to them, and my own goal."""

    member_maps: dict = field(default_factory=dict)  # member -> MemberMap
    shares: dict = field(default_factory=dict)  # member -> Share
    # member -> ((x, y) goal or None, (x, y, theta) pose, both in its map frame; s heard)
    goals: dict = field(default_factory=dict)
    my_goal: tuple | None = None  # (x, y) m, my map frame
    next_share_at: float = -math.inf  # s
    layer: FusedLayer | None = None  # members' maps in my frame
    # (grid, layer, fused map) of the last fused_map, reused while the grid and the layer are
    # the same objects
    fused: tuple | None = None


def store_member_map(
    step: Step, member: str, incarnation: int, version: int, occupancy, resolution, origin
) -> None:
    """Hold ``member``'s map at ``version`` of its ``incarnation`` (unless I hold a newer one)
    and note the version in my cluster state."""
    held = step.sharing.member_maps.get(member)
    if held is not None and (held.incarnation, held.version) >= (incarnation, version):
        return
    geometry = GridGeometry(resolution, origin[0], origin[1], *occupancy.shape)
    member_map = MemberMap(version, occupancy, geometry, map_digest(occupancy), incarnation)
    step.sharing.member_maps[member] = member_map
    step.cluster = note_map_version(step.cluster, member, version, member_map.digest, incarnation)


def on_shared_map(step: Step, sender: str, shared: SharedMap) -> None:
    """A member's map update arrived (from a non-member: ignored)."""
    if sender in step.members():
        store_member_map(
            step,
            sender,
            shared.incarnation,
            shared.version,
            shared.occupancy,
            shared.resolution,
            shared.origin,
        )


def on_goal(step: Step, goal: MemberGoal) -> None:
    step.sharing.goals[goal.sender] = (tuple(goal.goal) if goal.has_goal else None, tuple(goal.pose), step.t)


def send_goal(step: Step) -> None:
    """My goal and pose to every member in contact."""
    goal = step.sharing.my_goal
    pose = tuple(float(v) for v in step.slam.pose)
    for member in step.members():
        if member != step.me and in_contact(step, member):
            step.outgoing.append(
                MemberGoal(
                    step.me, member, step.t, goal is not None, goal if goal is not None else (0.0, 0.0), pose
                )
            )


def share_maps(step: Step) -> None:
    """My map to every member in contact that lacks its version, once a (stretched) share
    period has passed."""
    sharing = step.sharing
    if step.t < sharing.next_share_at:
        return
    members = step.members()
    sharing.next_share_at = step.t + step.params.map_share_period_s * step.stretch()
    version = step.slam.inserted
    due = [
        m
        for m in members
        if m != step.me
        and in_contact(step, m)
        and _share(step, m).in_flight_id is None
        and _share(step, m).delivered_version < version
    ]
    if not due:
        return
    occupancy, geometry = step.my_map()
    step.cluster = note_map_version(step.cluster, step.me, version, map_digest(occupancy), step.incarnation)
    for member in due:
        shared = SharedMap(
            sender=step.me,
            addressee=member,
            stamp=step.t,
            version=version,
            resolution=geometry.resolution,
            origin=(geometry.origin_x, geometry.origin_y),
            occupancy=occupancy,
            incarnation=step.incarnation,
        )
        step.outbound, transfer_id = outbound_start(
            step.outbound, member, MAP_KIND, codec.encode(shared), step.t, step.params.transfer
        )
        sharing.shares[member] = replace(
            _share(step, member), in_flight_id=transfer_id, in_flight_version=version
        )


def on_finished_transfers(step: Step, finished) -> None:
    """Note which of my map shares were delivered (the finished ``Sender``s of the poll)."""
    for sender in finished:
        share = step.sharing.shares.get(sender.peer)
        if sender.kind == MAP_KIND and share is not None and share.in_flight_id == sender.transfer_id:
            delivered = share.in_flight_version if sender.status == "delivered" else share.delivered_version
            step.sharing.shares[sender.peer] = Share(None, -1, delivered, share.incarnation)


def forget_old_goals(step: Step) -> None:
    step.sharing.goals = {
        k: v for k, v in step.sharing.goals.items() if step.t - v[2] <= step.params.goal_max_age_s
    }


def refresh_layer(step: Step) -> None:
    """The members' maps in my frame, rebuilt only when a member map or transform changed."""
    members = step.members()
    sharing = step.sharing
    if len(members) < 2:
        sharing.layer = None
        return
    T_me = transforms_from(step.cluster, step.me)
    pairs, key, names = [], [], []
    for m in members:
        if m != step.me and m in sharing.member_maps:
            T = T_me[m]
            pairs.append((sharing.member_maps[m], T))
            key.append((m, sharing.member_maps[m].version, T))
            names.append(m)
    key = tuple(key)
    if sharing.layer is not None and sharing.layer.key == key:
        return
    if not pairs:
        sharing.layer = None
        return
    sharing.layer, refused = fused_layer(
        step.slam.grid.geometry, pairs, key, previous=sharing.layer, bounds=step.params.maps
    )
    for index, why in refused:  # forgotten, so not tried again at every step
        del sharing.member_maps[names[index]]
        step.reject(f"map of member {names[index]} left out of my fused map: {why}")


# ----------------------------------------------------------------------------- views


def fused_map(state: MeetingState, slam: SlamState) -> tuple[MeetingState, tuple[np.ndarray, GridGeometry]]:
    """(state, fused map): my map with the cluster members' latest maps blended in, float32
    log-odds [rows, cols] (read-only) and its geometry, in MY map frame (just my SLAM grid
    while I am alone). The state keeps it for the next call: my grid changes only when SLAM
    adds a node, the layer only when a member map or transform does."""
    sharing = state.sharing
    if sharing.fused is not None and sharing.fused[0] is slam.grid and sharing.fused[1] is sharing.layer:
        return state, sharing.fused[2]
    logodds, geometry = fused_logodds(slam.grid, sharing.layer)
    logodds.setflags(write=False)
    fused = (logodds, geometry)
    return replace(state, sharing=replace(sharing, fused=(slam.grid, sharing.layer, fused))), fused


def member_claims(state: MeetingState) -> tuple:
    """The other members heard within ``goal_max_age_s``, as (position (x, y), goal (x, y) or
    None, whether it goes before me in robot order) in MY map frame, in robot order."""
    members = cluster_of(state.cluster, state.me).members
    if len(members) < 2:
        return ()
    T_me = transforms_from(state.cluster, state.me)
    goals = state.sharing.goals
    mine = robot_order_key(state.me)
    out = []
    for member in sorted(goals, key=robot_order_key):
        goal, pose, _ = goals[member]
        if member not in T_me or member == state.me:
            continue
        T = np.array(T_me[member])
        points = transform_points(T, np.array([pose[:2], goal if goal is not None else pose[:2]], float))
        xy = (float(points[0, 0]), float(points[0, 1]))
        goal_me = None if goal is None else (float(points[1, 0]), float(points[1, 1]))
        out.append((xy, goal_me, robot_order_key(member) < mine))
    return tuple(out)


def set_goal(state: MeetingState, goal_xy) -> MeetingState:
    """My explorer's goal ((x, y) m, my map frame, or None), shared with members in contact."""
    if goal_xy is None:
        return replace(state, sharing=replace(state.sharing, my_goal=None))
    goal = tuple(float(v) for v in goal_xy)
    if len(goal) != 2 or not all(math.isfinite(v) for v in goal):
        raise ValueError(f"set_goal: expected (x, y) finite metres or None, got {goal_xy!r}")
    return replace(state, sharing=replace(state.sharing, my_goal=goal))
