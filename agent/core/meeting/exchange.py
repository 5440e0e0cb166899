"""Meeting a peer P and exchanging data with it (frames: mine ``a``, P's ``b``).

- Meeting: P in contact, not in my cluster and (``meets_on_sighting``) seen by my detector
  within ``sighting_max_age_s``, once my map and P's (its beacon tells) hold
  ``min_inserted_scans`` scans. Then, at most once per ``exchange_cooldown_s`` and never
  while the last one is in flight, a data exchange: my ``ExchangeBundle`` (map, latest scans
  with SLAM poses and whether I saw P at each, cluster state) goes to P as a chunked transfer
  of kind "exchange". Receiving P's bundle opens my side of the exchange too if it is not
  open (so both sides always send).
- 'clustered' probes first: at a meeting the pair's other robot sends a ``ScanProbe`` (its
  scans, no map); the proposer localizes P on it (a localize job) and only a usable fix opens
  the data exchange (``open_localized``), its prior gating the later search. A probe that
  opened no data exchange is tried again after ``probe_retry_s`` (both sides' meeting is
  open that long only), while a localize job on the last one is not in flight.
- The pair's proposer is its lower robot id (``robot_order_key``); it alone counts the data
  exchange (``data_exchanges``, event 'exchange') and, holding P's bundle from this
  exchange, issues a ``propose`` job: 'clustered' searches around the probe's prior or, without
  one, needs one of my sightings of P at the time of one of P's bundle scans (else: no
  attempt) to localize P and search the gate; 'basic' and 'global' search the whole space.
  The other side only verifies (``request_verification``: a ``verify`` job on my map and the
  proposer's bundle map, held until that bundle arrives; the negotiation's deadline bounds
  the wait). A member's proposal (``recheck``'s re-alignment of our edge) is verified on its
  latest shared map.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from agent.core.align.strategies import MeetingPrior
from agent.core.meeting.cluster import ClusterState, robot_order_key
from agent.core.meeting.contacts import in_contact, seen_recently
from agent.core.meeting.jobs import LOCALIZE, PROPOSE, VERIFY, Localization, bundle_map, new_job
from agent.core.meeting.negotiation import awaits_verdict
from agent.core.meeting.params import MeetingParams
from agent.core.meeting.peer_localization import PeerScan, Sighting
from agent.core.meeting.step import Group, Step
from agent.core.meeting.transfer import outbound_start
from agent.core.meeting.wire import state_to_wire
from agent.core.slam.step import SlamState
from protocol import codec
from protocol.grid import occupancy_int8
from protocol.peer import MAX_WIRE_EDGES, BundleScan, ExchangeBundle, MergePropose, ScanProbe
from protocol.se2 import inverse

EXCHANGE_KIND, PROBE_KIND = "exchange", "probe"  # the transfer kinds of an ExchangeBundle, a ScanProbe


@dataclass(frozen=True)
class Exchange:
    """My side of the meeting with a peer opened at ``started_at`` (s); ``bundle_sent``: my
    data (map) went out (not yet after a mere probe); ``attempted``: a merge attempt (the
    proposer's) was made for it; ``prior``: what the proposer's localization on the peer's
    probe found (the merge search's gate once the maps are here)."""

    started_at: float
    bundle_sent: bool = False
    attempted: bool = False
    prior: MeetingPrior | None = None


@dataclass(frozen=True, eq=False)
class HeldBundle:
    """A peer's latest exchange bundle, received at ``received_at`` (s); ``used``: it already
    started a merge attempt."""

    bundle: ExchangeBundle
    received_at: float
    used: bool = False


@dataclass(frozen=True, eq=False)
class Exchanges(Group):
    """My meetings: my side of each, the peers' bundles, and what waits for them."""

    by_peer: dict = field(default_factory=dict)  # peer -> Exchange
    bundles: dict = field(default_factory=dict)  # peer -> HeldBundle
    localized: tuple = ()  # peers my localize jobs fixed, their data exchange not yet open
    awaiting: tuple = ()  # MergePropose to verify once the proposer's bundle is here
    data_exchanges: int = 0  # exchanges I counted (as the pair's proposer)


def is_proposer(me: str, peer: str) -> bool:
    """Whether I propose the pair's merges: the lower robot id does."""
    return robot_order_key(me) < robot_order_key(peer)


def probes_first(step: Step) -> bool:
    """'clustered': the proposer localizes the peer on a ScanProbe before maps travel."""
    return step.params.mode == "clustered"


def exchange_open(step: Step, peer: str) -> bool:
    """Whether my side of a meeting with ``peer`` opened within ``exchange_cooldown_s`` (a
    data exchange) or ``probe_retry_s`` (a mere probe, no map sent yet)."""
    exchange = step.exchanges.by_peer.get(peer)
    if exchange is None:
        return False
    params = step.params
    cooldown = params.exchange_cooldown_s if exchange.bundle_sent else params.probe_retry_s
    return step.t - exchange.started_at < cooldown


def meet(step: Step) -> None:
    """Open an exchange (or, 'clustered', send a probe) with every peer I meet now (my map
    holds ``min_inserted_scans``: the coordinator asks only then)."""
    params = step.params
    members = step.members()
    seen = seen_recently(step)
    beacons = step.contacts.beacons
    for peer in sorted(step.contacts.heard_at, key=robot_order_key):
        if (
            in_contact(step, peer)
            and peer not in members
            and not exchange_open(step, peer)
            and (peer in seen or not params.meets_on_sighting)
            and peer in beacons
            and beacons[peer].map_version >= params.min_inserted_scans
        ):
            if not probes_first(step):
                open_exchange(step, peer)
            elif not is_proposer(step.me, peer):
                send_probe(step, peer)


def bundle_scans(kept_scans: tuple, peer: str, params: MeetingParams) -> tuple:
    """Every ``scan_stride``-th of my kept scans ending with the latest, as BundleScans (with
    my SLAM pose and whether I saw ``peer`` at each)."""
    kept = kept_scans[::-1][:: params.scan_stride][::-1]
    return tuple(
        BundleScan(
            stamp=k.stamp,
            angle_min=k.angle_min,
            angle_increment=k.angle_increment,
            range_max=k.range_max,
            ranges=k.ranges,
            pose=k.pose,
            sighted=any(seen_peer == peer for seen_peer, _ in k.seen),
            sighted_bearing=next((bearing for seen_peer, bearing in k.seen if seen_peer == peer), 0.0),
        )
        for k in kept
    )


def newest_part(cluster: ClusterState, most: int) -> ClusterState:
    """``cluster`` with at most ``most`` edges and vetoes, the newest by stamp (what a bundle
    carries: the rest comes by anti-entropy)."""
    if len(cluster.edges) <= most and len(cluster.vetoes) <= most:
        return cluster
    edges = sorted(cluster.edges, key=lambda e: (-e.stamp, e.edge_id))[:most]
    vetoes = sorted(cluster.vetoes, key=lambda v: (-v.stamp, v.veto_id))[:most]
    return ClusterState(frozenset(edges), cluster.versions, frozenset(vetoes))


def _bundle(
    me: str,
    cluster: ClusterState,
    kept_scans: tuple,
    slam: SlamState,
    peer: str,
    t: float,
    params: MeetingParams,
) -> ExchangeBundle:
    geometry = slam.grid.geometry
    edges, versions, vetoes = state_to_wire(newest_part(cluster, MAX_WIRE_EDGES))
    return ExchangeBundle(
        sender=me,
        addressee=peer,
        stamp=t,
        map_version=slam.inserted,
        resolution=geometry.resolution,
        origin=(geometry.origin_x, geometry.origin_y),
        occupancy=occupancy_int8(slam.grid.logodds),
        scans=bundle_scans(kept_scans, peer, params),
        edges=edges,
        versions=versions,
        vetoes=vetoes,
    )


def exchange_bundle(state, slam: SlamState, peer: str, t: float, params: MeetingParams) -> ExchangeBundle:
    """My data for ``peer`` at sim time ``t`` (s): my map, every ``scan_stride``-th of my kept
    scans ending with the latest (each with my SLAM pose and whether I saw ``peer`` then) and
    my cluster state."""
    return _bundle(state.me, state.cluster, state.contacts.scans, slam, peer, t, params)


def _sending(step: Step, peer: str, kind: str) -> bool:
    return any(s.peer == peer and s.kind == kind for s in step.outbound.transfers)


def send_probe(step: Step, peer: str) -> None:
    if _sending(step, peer, PROBE_KIND):
        return
    scans = bundle_scans(step.contacts.scans, peer, step.params)
    probe = ScanProbe(step.me, peer, step.t, step.slam.inserted, scans)
    step.outbound, _ = outbound_start(
        step.outbound, peer, PROBE_KIND, codec.encode(probe), step.t, step.params.transfer
    )
    step.exchanges.by_peer[peer] = Exchange(step.t)


def open_exchange(step: Step, peer: str) -> None:
    """Send my bundle to ``peer``; as the proposer, count the exchange and attempt a merge
    on the peer's bundle if a fresh one is here."""
    if _sending(step, peer, EXCHANGE_KIND):
        return  # the last bundle is still on its way
    bundle = _bundle(step.me, step.cluster, step.contacts.scans, step.slam, peer, step.t, step.params)
    step.outbound, _ = outbound_start(
        step.outbound, peer, EXCHANGE_KIND, codec.encode(bundle), step.t, step.params.transfer
    )
    exchanges = step.exchanges
    probed = exchanges.by_peer.get(peer)
    exchanges.by_peer[peer] = Exchange(step.t, bundle_sent=True, prior=probed.prior if probed else None)
    if not is_proposer(step.me, peer):
        return
    exchanges.data_exchanges += 1
    step.event("exchange", peer, reason=f"data exchange {exchanges.data_exchanges}")
    held = exchanges.bundles.get(peer)
    if held is not None and not held.used and step.t - held.received_at <= step.params.bundle_max_age_s:
        attempt(step, peer)


def on_bundle(step: Step, peer: str, bundle: ExchangeBundle) -> None:
    """``peer``'s bundle arrived: hold it; open my side, or, as the proposer with my side
    open, attempt the merge."""
    exchanges = step.exchanges
    exchanges.bundles[peer] = HeldBundle(bundle, step.t)
    if peer in step.members():
        return
    if not exchange_open(step, peer) or not exchanges.by_peer[peer].bundle_sent:
        open_exchange(step, peer)
    elif is_proposer(step.me, peer) and not exchanges.by_peer[peer].attempted:
        attempt(step, peer)


def on_probe(step: Step, peer: str, probe: ScanProbe) -> None:
    """The proposer localizes the peer on its probe (a localize job); the data exchange
    opens only if that succeeds (``open_localized``)."""
    if (
        peer in step.members()
        or not is_proposer(step.me, peer)
        or not probes_first(step)
        or exchange_open(step, peer)
        or (LOCALIZE, peer) in step.jobs.in_flight.values()
    ):
        return
    step.exchanges.by_peer[peer] = Exchange(step.t)
    _localize_and_search(step, LOCALIZE, peer, probe, None)


def on_localized(step: Step, peer: str, prior: MeetingPrior) -> None:
    """A localize job fixed ``peer``: its prior gates the search; the exchange opens at the
    next step."""
    exchanges = step.exchanges
    exchanges.localized += (peer,)
    if peer in exchanges.by_peer:
        exchanges.by_peer[peer] = replace(exchanges.by_peer[peer], prior=prior)


def open_localized(step: Step) -> None:
    for peer in step.exchanges.localized:
        if peer not in step.members():
            open_exchange(step, peer)
    step.exchanges.localized = ()


def attempt(step: Step, peer: str) -> None:
    """The proposer's merge attempt on ``peer``'s held bundle (once per exchange)."""
    exchanges = step.exchanges
    held = exchanges.bundles[peer]
    exchanges.bundles[peer] = replace(held, used=True)
    exchanges.by_peer[peer] = replace(exchanges.by_peer[peer], attempted=True)
    if step.params.mode != "clustered":  # a search from no prior
        new_job(step, PROPOSE, peer, bundle_map(held.bundle))
        return
    prior = exchanges.by_peer[peer].prior
    if prior is not None:  # localized on its probe: search around that
        new_job(step, PROPOSE, peer, bundle_map(held.bundle), prior=prior)
        return
    _localize_and_search(step, PROPOSE, peer, held.bundle, held.bundle)


def _localize_and_search(step: Step, kind: str, peer: str, scans_from, bundle) -> None:
    """A ``kind`` job that localizes ``peer`` on the scans of ``scans_from`` (its bundle or
    probe) from my sighting of it; without a sighting at one of them, a rejection."""
    localization = _localization(step, peer, scans_from)
    if localization is None:
        step.event("rejected", peer, reason=f"not localized: no sighting of {peer} during its scans")
        return
    new_job(
        step,
        kind,
        peer,
        bundle_map(bundle),
        grid=step.slam.grid,
        field=step.slam.field,
        localization=localization,
    )


def _localization(step: Step, peer: str, bundle: ExchangeBundle | ScanProbe) -> Localization | None:
    """My latest sighting of ``peer`` at the time of one of its bundle's (or probe's)
    scans, as the localization inputs; None without one."""
    stamps = np.array([scan.stamp for scan in bundle.scans])
    for record in reversed(step.contacts.sightings):
        if record.peer != peer:
            continue
        nearest = int(np.argmin(np.abs(stamps - record.stamp)))
        if abs(stamps[nearest] - record.stamp) <= step.params.stamp_tolerance_s:
            scans = tuple(
                PeerScan(
                    scan.ranges,
                    scan.angle_min + scan.angle_increment * np.arange(len(scan.ranges)),
                    scan.range_max,
                    np.asarray(scan.pose, float),
                )
                for scan in bundle.scans
            )
            seen = bundle.scans[nearest]
            sighting = Sighting(
                T_a_A=record.T_a_A,
                range_m=record.range_m,
                bearing_rad=record.bearing,
                observer_bearing_rad=seen.sighted_bearing if seen.sighted else None,
                index=nearest,
            )
            return Localization(sighting=sighting, peer_scans=scans, T_b_B=tuple(bundle.scans[-1].pose))
    return None


def _proposer_map(step: Step, proposal: MergePropose) -> tuple | None:
    """The proposer's map to verify on: a member's (a re-alignment of our edge) its latest
    shared map of the incarnation proposed, else its bundle's; None while neither is here."""
    proposer = proposal.sender
    incarnation = proposal.a_incarnation if proposal.a == proposer else proposal.b_incarnation
    member_map = step.sharing.member_maps.get(proposer)
    if proposer in step.members() and member_map is not None and member_map.incarnation == incarnation:
        return member_map.occupancy, member_map.geometry
    held = step.exchanges.bundles.get(proposer)
    return None if held is None else bundle_map(held.bundle)


def request_verification(step: Step, proposal: MergePropose) -> bool:
    """Issue the verification job if the proposer's map is here (True), else False."""
    proposer_map = _proposer_map(step, proposal)
    if proposer_map is None:
        return False
    T_me_peer = proposal.T_a_b if proposal.a == step.me else tuple(float(v) for v in inverse(proposal.T_a_b))
    new_job(step, VERIFY, proposal.sender, proposer_map, proposal=proposal, T_a_b=tuple(T_me_peer))
    return True


def verify_when_here(step: Step, proposal: MergePropose) -> None:
    """Verify ``proposal`` now, or once the proposer's bundle arrives (``retry_verifications``)."""
    if not request_verification(step, proposal):
        step.exchanges.awaiting += (proposal,)


def retry_verifications(step: Step) -> None:
    """Verify the awaited proposals whose bundle arrived; drop those no longer awaiting a
    verdict (past their deadline as I cut it)."""
    waiting, step.exchanges.awaiting = step.exchanges.awaiting, ()
    for proposal in waiting:
        if awaits_verdict(
            step.negotiator, proposal.sender, proposal.proposal_id
        ) and not request_verification(step, proposal):
            step.exchanges.awaiting += (proposal,)


def forget_old_bundles(step: Step) -> None:
    """Drop bundles too old to start an attempt or serve a verification."""
    keep_s = step.params.bundle_max_age_s + step.params.negotiation.timeout_s
    step.exchanges.bundles = {
        k: v for k, v in step.exchanges.bundles.items() if step.t - v.received_at <= keep_s
    }
