"""Who is around: the peers my radio hears, my beacons, my recent scans and sightings (what
a bundle carries and what localizes a peer), and anti-entropy of the cluster state.

- Beacons every ``beacon_period_s``: my cluster state digest and map version (my SLAM
  grid's insertion count). Every message from a peer puts it in radio contact for
  ``contact_timeout_s``.
- Anti-entropy by bucketed digests: a beacon whose state digest differs from mine is
  answered with my ``SyncSummary`` (a digest per non-empty bucket of my edges and vetoes,
  and one of my map versions; at most once per ``sync_interval_s`` per peer), from my first
  step on (a cluster state needs no map: a robot that joins or restarts catches up at once). A summary is
  answered with the edges and vetoes of mine in the buckets that differ, and my versions, in
  ``ClusterSync`` messages of at most ``sync_edges_per_message`` edges and vetoes each (every
  one a part of my state that the peer joins on its own, so a state of any size gets
  through, frame by frame), at most once per ``sync_answer_interval_s`` per peer. A new edge
  costs its bucket, not the whole state. Exchange bundles carry the newest edges (at most
  ``MAX_WIRE_EDGES``). Robots that were away catch up from any member they meet.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from agent.core.meeting.cluster import (
    bucket_digests,
    differing_buckets,
    state_digest,
    state_in_buckets,
    versions_digest,
)
from agent.core.meeting.step import Group, Step
from agent.core.meeting.transfer import outbound_contact
from agent.core.meeting.wire import state_to_wire
from protocol.messages import LaserScan
from protocol.peer import Beacon, BucketDigest, ClusterSync, SyncSummary


@dataclass(frozen=True, eq=False)
class KeptScan:
    """One of my recent scans as a bundle carries it: ``pose`` my SLAM pose T_a_A then and
    ``seen`` the (peer, bearing rad) pairs my detector reported at that scan."""

    stamp: float
    angle_min: float
    angle_increment: float
    range_max: float
    ranges: np.ndarray
    pose: tuple
    seen: tuple


@dataclass(frozen=True)
class SightingRecord:
    """My detector saw ``peer`` at sim time ``stamp``: range (m), bearing (rad, my robot
    frame), my SLAM pose ``T_a_A`` then."""

    stamp: float
    peer: str
    range_m: float
    bearing: float
    T_a_A: tuple


@dataclass(frozen=True, eq=False)
class Contacts(Group):
    """What I know of the peers around me, and my own recent scans and sightings."""

    heard_at: dict = field(default_factory=dict)  # peer -> s it was last heard
    beacons: dict = field(default_factory=dict)  # peer -> its latest Beacon
    synced_at: dict = field(default_factory=dict)  # peer -> s my sync summary was last sent to it
    answered_at: dict = field(default_factory=dict)  # peer -> s its summary was last answered
    scans: tuple = ()  # KeptScan, oldest first
    sightings: tuple = ()  # SightingRecord, oldest first
    next_beacon_at: float = -math.inf  # s


def take_scan(step: Step, scan: LaserScan, sightings) -> None:
    """Keep ``scan`` with my SLAM pose and the peers my detector saw at it (``sightings``),
    and forget sightings older than ``sighting_history_s``."""
    contacts, params, me = step.contacts, step.params, step.me
    pose = tuple(float(v) for v in step.slam.pose)
    seen = tuple((sighting.peer, float(sighting.bearing)) for sighting in sightings if sighting.peer != me)
    scans = contacts.scans
    if not scans or scan.stamp > scans[-1].stamp:
        kept = KeptScan(
            stamp=scan.stamp,
            angle_min=scan.angle_min,
            angle_increment=scan.angle_increment,
            range_max=scan.range_max,
            ranges=np.asarray(scan.ranges, np.float32),
            pose=pose,
            seen=seen,
        )
        contacts.scans = (scans + (kept,))[-params.scans_kept :]
    records, first = contacts.sightings, 0  # oldest first: what expired is a prefix
    while first < len(records) and step.t - records[first].stamp > params.sighting_history_s:
        first += 1
    contacts.sightings = records[first:] + tuple(
        SightingRecord(scan.stamp, sighting.peer, float(sighting.range_m), float(sighting.bearing), pose)
        for sighting in sightings
        if sighting.peer != me and sighting.range_m > 0.0
    )


def heard(step: Step, peer: str) -> None:
    step.contacts.heard_at[peer] = step.t


def in_contact(step: Step, peer: str) -> bool:
    return step.t - step.contacts.heard_at.get(peer, -math.inf) <= step.params.contact_timeout_s


def seen_recently(step: Step) -> set[str]:
    """The peers my detector saw within ``sighting_max_age_s``."""
    seen = set()
    for record in reversed(step.contacts.sightings):  # newest last: the recent ones are a suffix
        if step.t - record.stamp > step.params.sighting_max_age_s:
            break
        seen.add(record.peer)
    return seen


def on_beacon(step: Step, beacon: Beacon) -> None:
    step.contacts.beacons[beacon.sender] = beacon
    step.fresh_beacons.append(beacon.sender)
    step.outbound = outbound_contact(step.outbound, beacon.sender, step.t, step.params.transfer)


def answer_beacons(step: Step) -> None:
    """Anti-entropy: my sync summary to each peer whose beacon of this step carried another
    state digest, at most once per (stretched) ``sync_interval_s``."""
    contacts = step.contacts
    mine = state_digest(step.cluster)
    interval = step.params.sync_interval_s * step.stretch()
    for peer in step.fresh_beacons:
        if (
            contacts.beacons[peer].cluster_digest != mine
            and step.t - contacts.synced_at.get(peer, -math.inf) >= interval
        ):
            buckets = tuple(BucketDigest(b, d) for b, d in bucket_digests(step.cluster))
            step.outgoing.append(SyncSummary(step.me, peer, step.t, buckets, versions_digest(step.cluster)))
            contacts.synced_at[peer] = step.t


def on_summary(step: Step, summary: SyncSummary) -> None:
    """A peer's sync summary: my edges and vetoes in the buckets where we differ, and my map
    versions if they differ, in ClusterSync parts (at most once per sync_answer_interval_s)."""
    contacts, peer = step.contacts, summary.sender
    if step.t - contacts.answered_at.get(peer, -math.inf) < step.params.sync_answer_interval_s:
        return
    differing = differing_buckets(step.cluster, {b.bucket: b.digest for b in summary.buckets})
    part = state_in_buckets(step.cluster, differing)
    if not part.edges and not part.vetoes and summary.versions_digest == versions_digest(step.cluster):
        return
    contacts.answered_at[peer] = step.t
    edges, versions, vetoes = state_to_wire(part)
    size = step.params.sync_edges_per_message
    for k in range(0, max(1, len(edges), len(vetoes)), size):
        step.outgoing.append(
            ClusterSync(step.me, peer, step.t, edges[k : k + size], versions, vetoes[k : k + size])
        )


def send_beacon(step: Step) -> bool:
    """My beacon, if one is due (then True)."""
    if step.t < step.contacts.next_beacon_at:
        return False
    step.outgoing.append(Beacon(step.me, step.t, state_digest(step.cluster), step.slam.inserted))
    step.contacts.next_beacon_at = step.t + step.params.beacon_period_s
    return True
