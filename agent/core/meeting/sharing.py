"""What cluster members share once merged: their maps (blended into mine for exploration)
and their exploration goals and poses.

- Members in contact get my map every ``map_share_period_s`` when it changed (a transfer of
  kind "map", ``SharedMap``); I note the version I share in my cluster state, and a
  received member map's version likewise. A committed merge seeds the peer's map from its
  bundle and shares mine at once (``agent.core.meeting.agreement``).
- Members in contact also get my goal and my pose (``GoalClaim``, every beacon period); a
  member silent for longer than ``goal_max_age_s`` (sim time) is forgotten, its claim with it.
- Neighbours (robots in contact, not in my cluster) I saw within ``sighting_history_s`` get
  my claim too, with my latest sighting of them. The two sightings of one tick (each robot's
  detector sees the other: range and bearing both ways) and the two robots' poses then relate
  our map frames (``sighting_relation``); a neighbour's claim counts while its relation is no
  older than ``sighting_history_s``. A claim whose range disagrees with mine by more than
  ``claim_range_tolerance_m``, or whose points lie beyond the site, is a protocol fault
  (counted, dropped).
- Exploration runs on ``fused_map`` (my map with the members' maps blended in, by the
  cluster transforms), coordinated with ``member_claims`` (the members' positions and goals
  in my frame) and ``neighbour_claims`` (the neighbours', by their relations); the
  explorer's goal goes in by ``set_goal``.
  Maps are never modified by a merge: the fused map is derived from the cluster state.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from typing import TYPE_CHECKING

import numpy as np

from agent.core.meeting.cluster import (
    anchored_transforms_from,
    cluster_of,
    note_map_version,
    robot_order_key,
    transforms_from,
)
from agent.core.meeting.contacts import SightingRecord, in_contact
from agent.core.meeting.member_maps import FusedLayer, MemberMap, fused_layer, fused_logodds, map_digest
from agent.core.meeting.step import Group, Step
from agent.core.meeting.transfer import outbound_start
from agent.core.slam.step import SlamState
from protocol import codec
from protocol.grid import GridGeometry
from protocol.peer import AnchorCorrection, GoalClaim, SharedMap
from protocol.schema import ProtocolError
from protocol.se2 import compose, inverse, transform_points, wrap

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
    # member or neighbour -> ((x, y) goal or None, (x, y, theta) pose, both in its map frame; s heard)
    goals: dict = field(default_factory=dict)
    # neighbour -> (T_me_neighbour (x, y, theta), s of the sightings that gave it)
    relations: dict = field(default_factory=dict)
    my_goal: tuple | None = None  # (x, y) m, my map frame
    next_share_at: float = -math.inf  # s
    layer: FusedLayer | None = None  # members' maps in my frame
    T_me: dict = field(default_factory=dict)  # member -> T_me_member the layer was built with
    # (grid, layer, fused map) of the last fused_map, reused while the grid and the layer are
    # the same objects
    fused: tuple | None = None


def store_member_map(
    step: Step,
    member: str,
    incarnation: int,
    version: int,
    occupancy,
    resolution,
    origin,
    node_poses=None,
    corrections=None,
) -> None:
    """Hold ``member``'s map at ``version`` of its ``incarnation`` (unless I hold a newer one),
    with the ``node_poses`` it is drawn at and its ``corrections`` ({edge id: D}), and note the
    version in my cluster state."""
    held = step.sharing.member_maps.get(member)
    if held is not None and (held.incarnation, held.version) >= (incarnation, version):
        return
    geometry = GridGeometry(resolution, origin[0], origin[1], *occupancy.shape)
    poses = np.zeros((0, 3)) if node_poses is None else np.asarray(node_poses, float)
    member_map = MemberMap(
        version, occupancy, geometry, map_digest(occupancy), incarnation, poses, dict(corrections or {})
    )
    step.sharing.member_maps[member] = member_map
    step.cluster = note_map_version(step.cluster, member, version, member_map.digest, incarnation)


def on_shared_map(step: Step, sender: str, shared: SharedMap) -> None:
    """A member's map update arrived (from a non-member: ignored). A correction beyond the
    bounds (``recheck.correction_max_*``) is left out, counted."""
    if sender in step.members():
        store_member_map(
            step,
            sender,
            shared.incarnation,
            shared.version,
            shared.occupancy,
            shared.resolution,
            shared.origin,
            shared.node_poses,
            _bounded_corrections(step, sender, shared),
        )


def _bounded_corrections(step: Step, sender: str, shared: SharedMap) -> dict:
    """{edge id: D} of a shared map's corrections within the bounds, measured at the mean of
    its node poses (else at its origin); each one beyond them rejected."""
    params = step.params.recheck
    poses = np.asarray(shared.node_poses, float)
    centre = poses[:, :2].mean(axis=0) if len(poses) else np.zeros(2)
    kept = {}
    for c in shared.corrections:
        D = np.asarray(c.T_now_then, float)
        shift_m = float(np.hypot(*(transform_points(D, centre[None, :])[0] - centre)))
        turn_deg = math.degrees(abs(wrap(D[2])))
        if shift_m > params.correction_max_m or turn_deg > params.correction_max_deg:
            step.reject(
                f"{sender}'s correction of edge {c.edge_id} moves its map {shift_m:.2f} m and "
                f"{turn_deg:.1f} deg, beyond {params.correction_max_m:g} m or "
                f"{params.correction_max_deg:g} deg"
            )
            continue
        kept[c.edge_id] = tuple(float(v) for v in D)
    return kept


def on_goal(step: Step, claim: GoalClaim) -> None:
    """A member's or a neighbour's claim; a neighbour's sighting of me relates our frames.
    Its points lie within ``maps.site_extent_m`` of its frame's origin (as its map does)."""
    extent = step.params.maps.site_extent_m
    for name, point in (
        ("goal", claim.goal),
        ("pose", claim.pose[:2]),
        ("sighting_pose", claim.sighting_pose[:2]),
    ):
        if max(abs(v) for v in point) > extent:
            raise ProtocolError(name, f"{tuple(point)} lies beyond the site ({extent:g} m)")
    if claim.has_sighting and claim.sender not in step.members():
        mine = _my_sighting_at(step.contacts.sightings, claim.sender, claim.sighting_stamp, step.params)
        if mine is not None:  # else my scan of that tick is not here (dropped): a later claim may do
            if abs(mine.range_m - claim.sighting_range_m) > step.params.claim_range_tolerance_m:
                raise ProtocolError(
                    "sighting_range_m",
                    f"{claim.sighting_range_m:.2f} m of me, but I saw {claim.sender} at {mine.range_m:.2f} m",
                )
            T_me_sender = sighting_relation(
                mine, claim.sighting_range_m, claim.sighting_bearing_rad, claim.sighting_pose
            )
            step.sharing.relations[claim.sender] = (tuple(float(v) for v in T_me_sender), mine.stamp)
    step.sharing.goals[claim.sender] = (
        tuple(claim.goal) if claim.has_goal else None,
        tuple(claim.pose),
        step.t,
    )


def _my_sighting_at(sightings: tuple, peer: str, stamp: float, params) -> SightingRecord | None:
    """My sighting of ``peer`` at the tick of ``stamp`` (within ``stamp_tolerance_s``), if kept."""
    for record in reversed(sightings):
        if record.peer == peer and abs(record.stamp - stamp) <= params.stamp_tolerance_s:
            return record
    return None


def sighting_relation(
    mine: SightingRecord, their_range_m: float, their_bearing_rad: float, T_b_B
) -> np.ndarray:
    """T_a_b (x m, y m, theta rad): robot B's map frame in mine, from one tick's two sightings:
    mine of B (``mine``: range, bearing in my robot frame, my pose T_a_A) and B's of me
    (``their_range_m``, ``their_bearing_rad`` in B's robot frame, B's pose ``T_b_B``). B lies
    at my bearing; its heading is such that I lie at its bearing: the direction B -> A is
    my bearing + pi in my frame and B's bearing in B's."""
    range_m = 0.5 * (mine.range_m + their_range_m)
    T_A_B = (
        range_m * math.cos(mine.bearing),
        range_m * math.sin(mine.bearing),
        float(wrap(mine.bearing + math.pi - their_bearing_rad)),
    )
    return compose(compose(mine.T_a_A, T_A_B), inverse(T_b_B))


def send_goal(step: Step) -> None:
    """My goal and pose to every member in contact, and (``claims_across_clusters``) to every
    neighbour in contact I saw within ``sighting_history_s``, with my latest sighting of it."""
    goal = step.sharing.my_goal
    pose = tuple(float(v) for v in step.slam.pose)
    members = step.members()
    latest = (  # my latest sighting of each neighbour I tell (sightings oldest first: the last wins)
        {record.peer: record for record in step.contacts.sightings}
        if step.params.claims_across_clusters
        else {}
    )
    for peer in sorted(step.contacts.heard_at, key=robot_order_key):
        if peer == step.me or not in_contact(step, peer) or (peer not in members and peer not in latest):
            continue
        claim = GoalClaim(
            step.me, peer, step.t, goal is not None, goal if goal is not None else (0.0, 0.0), pose
        )
        if peer not in members:
            seen = latest[peer]
            claim = replace(
                claim,
                has_sighting=True,
                sighting_stamp=seen.stamp,
                sighting_range_m=seen.range_m,
                sighting_bearing_rad=seen.bearing,
                sighting_pose=seen.T_a_A,
            )
        step.outgoing.append(claim)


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
            node_poses=step.slam.drawn,
            corrections=tuple(AnchorCorrection(k, D) for k, D in step.rechecks.corrections.items()),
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
    """Claims older than ``goal_max_age_s``, relations older than ``sighting_history_s``."""
    sharing, params = step.sharing, step.params
    sharing.goals = {k: v for k, v in sharing.goals.items() if step.t - v[2] <= params.goal_max_age_s}
    sharing.relations = {
        k: v for k, v in sharing.relations.items() if step.t - v[1] <= params.sighting_history_s
    }


def member_transforms(step: Step) -> dict:
    """T_me_member of each member: along the cluster's spanning tree, each edge carried by
    its ends' anchor corrections (mine at my map now, a member's at the map of it I hold)
    with ``recheck.follow_anchors``, else as committed."""
    if not step.params.recheck.follow_anchors:
        return transforms_from(step.cluster, step.me)
    corrections = {(edge_id, step.me): D for edge_id, D in step.rechecks.corrections.items()}
    for member, member_map in step.sharing.member_maps.items():
        corrections.update({(edge_id, member): D for edge_id, D in member_map.corrections.items()})
    return anchored_transforms_from(step.cluster, step.me, corrections)


def refresh_layer(step: Step) -> None:
    """The members' maps in my frame, rebuilt only when a member map or transform changed;
    the transforms kept for the members' claims and my view."""
    members = step.members()
    sharing = step.sharing
    if len(members) < 2:
        sharing.layer, sharing.T_me = None, {}
        return
    T_me = member_transforms(step)
    sharing.T_me = T_me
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
    T_me = my_transforms(state)
    return _claims_in_my_frame(state, {m: T_me[m] for m in members if m != state.me})


def my_transforms(state: MeetingState) -> dict:
    """T_me_member of each member of my cluster as my fused map places it (``member_transforms``
    at the last refresh; as committed when the cluster changed since)."""
    kept = state.sharing.T_me
    members = cluster_of(state.cluster, state.me).members
    if set(kept) == set(members):
        return kept
    return transforms_from(state.cluster, state.me)


def neighbour_claims(state: MeetingState) -> tuple:
    """The neighbours (not in my cluster) heard within ``goal_max_age_s`` whose relation to my
    frame is no older than ``sighting_history_s``, as ``member_claims`` gives them."""
    members = cluster_of(state.cluster, state.me).members
    relations = state.sharing.relations
    return _claims_in_my_frame(state, {n: relations[n][0] for n in relations if n not in members})


def _claims_in_my_frame(state: MeetingState, T_me: dict) -> tuple:
    """The claims of the robots in ``T_me`` (robot -> T_me_robot) I hold, in my frame."""
    goals = state.sharing.goals
    mine = robot_order_key(state.me)
    out = []
    for robot in sorted(set(goals) & set(T_me), key=robot_order_key):
        goal, pose, _ = goals[robot]
        points = transform_points(
            np.array(T_me[robot]), np.array([pose[:2], goal if goal is not None else pose[:2]], float)
        )
        xy = (float(points[0, 0]), float(points[0, 1]))
        goal_me = None if goal is None else (float(points[1, 0]), float(points[1, 1]))
        out.append((xy, goal_me, robot_order_key(robot) < mine))
    return tuple(out)


def set_goal(state: MeetingState, goal_xy) -> MeetingState:
    """My explorer's goal ((x, y) m, my map frame, or None), shared with members in contact."""
    if goal_xy is None:
        return replace(state, sharing=replace(state.sharing, my_goal=None))
    goal = tuple(float(v) for v in goal_xy)
    if len(goal) != 2 or not all(math.isfinite(v) for v in goal):
        raise ValueError(f"set_goal: expected (x, y) finite metres or None, got {goal_xy!r}")
    return replace(state, sharing=replace(state.sharing, my_goal=goal))
