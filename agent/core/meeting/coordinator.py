"""The meeting coordinator: one robot's whole merge protocol as a pure core (thesis
Algorithm 1, Table 4.1). No clock, no network; the randomness of a job comes from the
generator the shell passes to ``run_merge_job``.

The shell calls, once per processed scan (10 Hz in the simulator)::

    state, outgoing, jobs, events = meeting_step(state, t=..., slam=..., scan=..., sightings=...,
                                                 heard=..., params=...)

sends ``outgoing`` (peer messages, ``protocol.peer``; a Beacon to everyone, the rest to their
addressee), runs each job (``run_merge_job``, the heavy part, timed by the shell) and feeds
its result back with ``meeting_job_done``. ``heard`` are the peer messages that passed the
radio gate since the last step. Exploration runs on ``fused_map`` (my map with the cluster
members' maps blended in), avoiding ``avoid_goals``; the explorer's goal goes in by
``set_goal``.

Behaviour, per peer P (frames: mine ``a``, P's ``b``; transforms T_a_b map b into a):

- Beacons every ``beacon_period_s``: my cluster state digest and map version (my SLAM
  grid's insertion count). Every message from P puts P in radio contact for
  ``contact_timeout_s``.
- Meeting: P in contact, not in my cluster and (``meets_on_sighting``) seen by my detector
  within ``sighting_max_age_s``, once my map holds ``min_inserted_scans`` scans. Then, at
  most once per ``exchange_cooldown_s`` and never while the last one is in flight, a data
  exchange: my ``ExchangeBundle`` (map, latest scans
  with SLAM poses and whether I saw P at each, cluster state) goes to P as a chunked transfer
  of kind "exchange". Receiving P's bundle opens my side of the exchange too if it is not
  open (so both sides always send).
- The pair's proposer is its lower robot id (``robot_order_key``); it alone counts the data
  exchange (``data_exchanges``, event 'exchange') and, holding P's bundle from this
  exchange, issues a ``propose`` job: 'clustered' needs one of my sightings of P at the time
  of one of P's bundle scans (else: no attempt), localizes P and searches the gate;
  'basic' and 'global' search the whole space. The other side only verifies.
- An accepted result becomes a proposal (``negotiation.propose``, a = me, b = P); a
  ``VerifyRequest`` becomes a ``verify`` job on my map and the proposer's bundle map (held
  until that bundle arrives; the negotiation's deadline bounds the wait); an accepting
  verdict also needs the new edge to close every cycle it makes in my cluster state.
  ``CommitEdge`` adds the edge after the same cycle check (a refused edge is reported; it
  may still come back by anti-entropy, where ``cluster.inconsistent_cycles`` shows it).
  Maps are never modified by a merge: the fused map is derived from the cluster state.
- Anti-entropy: a beacon whose digest differs from mine is answered with my whole cluster
  state (``ClusterSync``, at most once per ``sync_interval_s`` per peer), joined with
  ``merge_states``; exchange bundles carry it too. Robots that were away catch up from any
  member they meet.
- Members in contact get my map every ``map_share_period_s`` when it changed (a transfer of
  kind "map", ``SharedMap``); I note the version I share in my cluster state, and a
  received member map's version likewise. A committed merge seeds the peer's map from its
  bundle and shares mine at once. Members in contact also get my goal (``MemberGoal``,
  every beacon period).
- Nothing a peer sends can crash the step: a message or delivery that breaks the protocol
  is counted in ``bad_messages`` and dropped.
- Mode 'single': nothing is ever sent or merged.

Events (``MergeEvent``) for the observer; ``T_a_b`` is always T_me_peer:

- 'exchange': the pair's proposer started a data exchange with ``peer`` (the thesis's
  denominator of transformation effectiveness).
- 'attempt': the proposer's merge search ran (after a usable localization in 'clustered');
  ``T_a_b`` its best transform, ``omega`` its acceptance index, ``reason`` the verdict.
- 'accepted': the search's verdict accepted; the proposal is sent.
- 'rejected': no merge from this exchange or proposal: the peer was not localized (``T_a_b``
  None), the verdict rejected, the peer rejected or never answered, or the cycle check
  refused the commit.
- 'verified': my verdict on ``peer``'s proposal (``reason`` starts with 'accepted' or
  'rejected'; it says so when the verdict came too late to be sent).
- 'committed': the edge of my proposal entered my cluster state (the proposer only, so one
  event per successful transformation; the verifier adds the same edge silently).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np

from agent.core.align.strategies import MeetingPrior
from agent.core.meeting.cluster import (
    ClusterState,
    MapVersion,
    MergeEdge,
    add_edge,
    closure_error,
    cluster_of,
    digest,
    merge_states,
    note_map_version,
    robot_order_key,
    state_digest,
    transforms,
    transforms_from,
)
from agent.core.meeting.jobs import (
    LOCALIZE,
    PROPOSE,
    VERIFY,
    JobResult,
    Localization,
    MergeJob,
    edge_evidence,
    run_merge_job,
)
from agent.core.meeting.member_maps import FusedLayer, MemberMap, fused_layer, fused_logodds, map_digest
from agent.core.meeting.negotiation import (
    COMMITTED,
    CommitEdge,
    Negotiator,
    ProposalEnded,
    VerifyRequest,
    busy_with,
    edge_from_wire,
    edge_to_wire,
    evidence_from_wire,
    negotiator_poll,
    negotiator_receive,
    negotiator_verdict,
    propose,
)
from agent.core.meeting.params import MeetingParams
from agent.core.meeting.peer_localization import PeerScan
from agent.core.meeting.transfer import (
    Inbound,
    Outbound,
    inbound_poll,
    inbound_receive,
    outbound_contact,
    outbound_poll,
    outbound_receive,
    outbound_start,
)
from agent.core.slam.step import SlamState
from protocol import codec
from protocol.grid import GridGeometry, occupancy_int8
from protocol.messages import LaserScan
from protocol.peer import (
    Beacon,
    BundleScan,
    Chunk,
    ChunkAck,
    ClusterSync,
    ExchangeBundle,
    MapVersionEntry,
    MemberGoal,
    MergeCommit,
    MergePropose,
    MergeVerdict,
    ScanProbe,
    SharedMap,
    TransferAbort,
    TransferOffer,
)
from protocol.schema import ProtocolError
from protocol.se2 import inverse, transform_points

__all__ = [
    "MeetingParams",
    "MeetingState",
    "MergeEvent",
    "MergeJob",
    "JobResult",
    "meeting_init",
    "meeting_step",
    "exchange_bundle",
    "run_merge_job",
    "meeting_job_done",
    "fused_map",
    "cluster_view",
    "avoid_goals",
    "set_goal",
]

EXCHANGE_KIND, MAP_KIND, PROBE_KIND = "exchange", "map", "probe"
EVENT_KINDS = ("exchange", "attempt", "accepted", "rejected", "committed", "verified")


@dataclass(frozen=True)
class MergeEvent:
    """One step of a merge with ``peer`` (see the module docstring for the kinds): ``T_a_b``
    T_me_peer (x m, y m, theta rad) or None, ``omega`` the acceptance index (0 if none),
    ``reason`` one line, ``stamp`` sim time (s)."""

    kind: str
    peer: str
    T_a_b: tuple | None
    omega: float
    reason: str
    stamp: float

    def __post_init__(self):
        if self.kind not in EVENT_KINDS:
            raise ValueError(f"MergeEvent.kind must be one of {', '.join(EVENT_KINDS)}, got {self.kind!r}")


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


@dataclass(frozen=True)
class Share:
    """My map shares to one member: the transfer in flight (id, map version) if any, and the
    newest version it acknowledged in full."""

    in_flight_id: int | None = None
    in_flight_version: int = -1
    delivered_version: int = -1


@dataclass(frozen=True, eq=False)
class MeetingState:
    """Everything robot ``me`` keeps between steps. Dict fields are never mutated (every step
    builds new ones), so a state held by a caller never changes under it."""

    me: str
    cluster: ClusterState
    outbound: Outbound
    inbound: Inbound
    negotiator: Negotiator
    next_beacon_at: float = -math.inf  # s
    next_share_at: float = -math.inf  # s
    scans: tuple = ()  # KeptScan, oldest first
    sightings: tuple = ()  # SightingRecord, oldest first
    heard_at: dict = field(default_factory=dict)  # peer -> s it was last heard
    beacons: dict = field(default_factory=dict)  # peer -> its latest Beacon
    exchanges: dict = field(default_factory=dict)  # peer -> Exchange
    bundles: dict = field(default_factory=dict)  # peer -> HeldBundle
    localized: tuple = ()  # peers my localize jobs fixed, their data exchange not yet open
    member_maps: dict = field(default_factory=dict)  # member -> MemberMap
    shares: dict = field(default_factory=dict)  # member -> Share
    goals: dict = field(default_factory=dict)  # member -> ((x, y) in its map frame, s heard)
    synced_at: dict = field(default_factory=dict)  # peer -> s my cluster state was last sent to it
    awaiting: tuple = ()  # MergePropose to verify once the proposer's bundle is here
    jobs_in_flight: dict = field(default_factory=dict)  # job id -> (kind, peer)
    next_job_id: int = 0
    my_goal: tuple | None = None  # (x, y) m, my map frame
    layer: FusedLayer | None = None  # members' maps in my frame
    fused: tuple | None = None  # (grid, layer, fused map) of the last fused_map, reused
    # while the grid and the layer are the same objects
    data_exchanges: int = 0  # exchanges I counted (as the pair's proposer)
    bad_messages: int = 0  # peer messages and deliveries dropped as malformed


def meeting_init(me: str, params: MeetingParams, next_id: int) -> MeetingState:
    """A robot that knows nobody. ``next_id`` starts the transfer and proposal ids (make it
    unique per process start, e.g. the wall-clock ms, so a restarted robot reuses none)."""
    if not isinstance(params, MeetingParams):
        raise ValueError(f"meeting_init: params must be MeetingParams, got {type(params).__name__}")
    if not (isinstance(next_id, int) and next_id >= 0):
        raise ValueError(f"meeting_init: next_id must be an integer >= 0, got {next_id!r}")
    return MeetingState(me, ClusterState(), Outbound(me, next_id), Inbound(me), Negotiator(me, next_id))


def _is_proposer(me: str, peer: str) -> bool:
    return robot_order_key(me) < robot_order_key(peer)


def _state_from_wire(edges, versions) -> ClusterState:
    try:
        return ClusterState(
            frozenset(edge_from_wire(e) for e in edges),
            {v.robot: MapVersion(v.version, v.digest) for v in versions},
        )
    except ProtocolError:
        raise
    except ValueError as err:
        raise ProtocolError("versions", str(err)) from None


def _state_to_wire(cluster: ClusterState) -> tuple[tuple, tuple]:
    edges = tuple(edge_to_wire(e) for e in sorted(cluster.edges, key=lambda e: e.edge_id))
    versions = tuple(MapVersionEntry(r, v.version, v.digest) for r, v in cluster.versions)
    return edges, versions


def _cycle_failure(cluster: ClusterState, edge: MergeEdge, params: MeetingParams) -> str | None:
    """Why committing ``edge`` would break a cycle of ``cluster``, or None if it closes them."""
    ce = closure_error(cluster, edge)
    c = params.consistency
    if ce is None or (ce.translation_m <= c.max_translation_m and ce.rotation_rad <= c.max_rotation_rad):
        return None
    return (
        f"cycle does not close: {ce.translation_m:.2f} m, {math.degrees(ce.rotation_rad):.1f} deg "
        f"over {len(ce.cycle)} edges"
    )


class _Step:
    """The working copy of a state during one step (mutable dict copies; the input state is
    never touched); ``freeze`` builds the next state."""

    def __init__(self, state: MeetingState, t: float, slam: SlamState | None, params: MeetingParams):
        self.s, self.t, self.slam, self.p = state, t, slam, params
        self.me = state.me
        self.cluster, self.outbound, self.inbound, self.neg = (
            state.cluster,
            state.outbound,
            state.inbound,
            state.negotiator,
        )
        self.heard_at, self.beacons = dict(state.heard_at), dict(state.beacons)
        self.exchanges, self.bundles = dict(state.exchanges), dict(state.bundles)
        self.member_maps, self.shares = dict(state.member_maps), dict(state.shares)
        self.goals, self.synced_at = dict(state.goals), dict(state.synced_at)
        self.jobs_in_flight = dict(state.jobs_in_flight)
        self.awaiting = list(state.awaiting)
        self.localized = list(state.localized)
        self.next_job_id, self.data_exchanges = state.next_job_id, state.data_exchanges
        self.bad_messages = state.bad_messages
        self.next_share_at = state.next_share_at
        self.s_scans, self.s_sightings = state.scans, state.sightings
        self.fresh_beacons: list[str] = []
        self.out: list = []
        self.jobs: list[MergeJob] = []
        self.events: list[MergeEvent] = []

    def freeze(self, **changes) -> MeetingState:
        return replace(
            self.s,
            scans=self.s_scans,
            sightings=self.s_sightings,
            cluster=self.cluster,
            outbound=self.outbound,
            inbound=self.inbound,
            negotiator=self.neg,
            heard_at=self.heard_at,
            beacons=self.beacons,
            exchanges=self.exchanges,
            bundles=self.bundles,
            member_maps=self.member_maps,
            shares=self.shares,
            goals=self.goals,
            synced_at=self.synced_at,
            jobs_in_flight=self.jobs_in_flight,
            awaiting=tuple(self.awaiting),
            localized=tuple(self.localized),
            next_job_id=self.next_job_id,
            data_exchanges=self.data_exchanges,
            bad_messages=self.bad_messages,
            next_share_at=self.next_share_at,
            **changes,
        )

    # ------------------------------------------------------------------ helpers

    def event(self, kind: str, peer: str, T=None, omega: float = 0.0, reason: str = "") -> None:
        T = None if T is None else tuple(float(v) for v in T)
        self.events.append(MergeEvent(kind, peer, T, float(omega), reason, self.t))

    def members(self) -> tuple:
        return cluster_of(self.cluster, self.me).members

    def stretch(self) -> float:
        """How many times the base period map shares and cluster syncs wait in my cluster: 1
        up to ``full_rate_members`` others, then proportionally more."""
        return max(1.0, (len(self.members()) - 1) / self.p.full_rate_members)

    def in_contact(self, peer: str) -> bool:
        return self.t - self.heard_at.get(peer, -math.inf) <= self.p.contact_timeout_s

    def my_map(self) -> tuple[np.ndarray, GridGeometry]:
        return occupancy_int8(self.slam.grid.logodds), self.slam.grid.geometry

    def strategy(self) -> str:
        return self.p.mode

    def new_job(self, kind: str, peer: str, bundle: ExchangeBundle | None, **inputs) -> None:
        """A job on ``bundle``'s map; a localize job has none (one unknown cell stands in)."""
        my_map, my_geometry = self.my_map()
        if bundle is None:
            peer_map, peer_geometry = (
                np.full((1, 1), -1, np.int8),
                GridGeometry(my_geometry.resolution, 0.0, 0.0, 1, 1),
            )
        else:
            peer_map = bundle.occupancy
            peer_geometry = GridGeometry(
                bundle.resolution, bundle.origin[0], bundle.origin[1], *bundle.occupancy.shape
            )
        job = MergeJob(
            self.next_job_id,
            kind,
            self.me,
            peer,
            self.strategy(),
            my_map,
            my_geometry,
            peer_map,
            peer_geometry,
            **inputs,
        )
        self.jobs_in_flight[job.job_id] = (kind, peer)
        self.next_job_id += 1
        self.jobs.append(job)

    # ------------------------------------------------------------------ receiving

    def receive(self, msg) -> None:
        sender = getattr(msg, "sender", None)
        if sender == self.me:
            return
        try:
            if not hasattr(msg, "addressee") and not isinstance(msg, Beacon):
                raise ProtocolError("t", f"{type(msg).__name__} is not a peer message")
            if getattr(msg, "addressee", self.me) != self.me:
                raise ProtocolError("addressee", f"{msg.addressee!r} is not this robot ({self.me!r})")
            self.dispatch(msg)
        except ValueError:  # ProtocolError and the cluster rules' ValueErrors: the peer's fault
            self.bad_messages += 1
            return
        self.heard_at[sender] = self.t

    def dispatch(self, msg) -> None:
        t, tp = self.t, self.p.transfer
        if isinstance(msg, Beacon):
            self.beacons[msg.sender] = msg
            self.fresh_beacons.append(msg.sender)
            self.outbound = outbound_contact(self.outbound, msg.sender, t, tp)
        elif isinstance(msg, (TransferOffer, Chunk)) or (
            isinstance(msg, TransferAbort) and not msg.by_receiver
        ):
            self.inbound, out, delivered = inbound_receive(self.inbound, msg, t, tp)
            self.out.extend(out)
            for d in delivered:
                self.delivery(d)
        elif isinstance(msg, (ChunkAck, TransferAbort)):
            self.outbound = outbound_receive(self.outbound, msg, t, tp)
        elif isinstance(msg, (MergePropose, MergeVerdict, MergeCommit)):
            self.neg, out, actions = negotiator_receive(self.neg, msg, t, self.p.negotiation)
            self.out.extend(out)
            self.actions(actions)
        elif isinstance(msg, ClusterSync):
            self.cluster = merge_states(self.cluster, _state_from_wire(msg.edges, msg.versions))
        elif isinstance(msg, MemberGoal):
            self.goals[msg.sender] = (tuple(msg.goal) if msg.has_goal else None, t)
        else:
            raise ProtocolError("t", f"{type(msg).__name__} does not travel as a single message")

    def delivery(self, d) -> None:
        """A whole transfer arrived; a bad payload raises ProtocolError (counted by receive)."""
        if d.kind == EXCHANGE_KIND:
            bundle = codec.decode(d.payload, expect=ExchangeBundle)
            self.check_origin(bundle, d.sender)
            self.cluster = merge_states(self.cluster, _state_from_wire(bundle.edges, bundle.versions))
            self.bundles[d.sender] = HeldBundle(bundle, self.t)
            self.on_bundle(d.sender)
        elif d.kind == PROBE_KIND:
            probe = codec.decode(d.payload, expect=ScanProbe)
            self.check_origin(probe, d.sender)
            self.on_probe(d.sender, probe)
        elif d.kind == MAP_KIND:
            shared = codec.decode(d.payload, expect=SharedMap)
            self.check_origin(shared, d.sender)
            if d.sender in self.members():
                self.store_member_map(
                    d.sender, shared.version, shared.occupancy, shared.resolution, shared.origin
                )
        else:
            raise ProtocolError("kind", f"unknown transfer kind {d.kind!r}")

    def check_origin(self, msg, sender: str) -> None:
        if msg.sender != sender or msg.addressee != self.me:
            raise ProtocolError(
                "sender",
                f"payload from {msg.sender!r} to {msg.addressee!r} came from {sender!r} to {self.me!r}",
            )

    def store_member_map(self, member: str, version: int, occupancy, resolution, origin) -> None:
        held = self.member_maps.get(member)
        if held is not None and held.version >= version:
            return
        geometry = GridGeometry(resolution, origin[0], origin[1], *occupancy.shape)
        m = MemberMap(version, occupancy, geometry, map_digest(occupancy))
        self.member_maps[member] = m
        self.cluster = note_map_version(self.cluster, member, version, m.digest)

    # ------------------------------------------------------------------ exchanges and jobs

    def exchange_open(self, peer: str) -> bool:
        ex = self.exchanges.get(peer)
        return ex is not None and self.t - ex.started_at < self.p.exchange_cooldown_s

    def probes_first(self) -> bool:
        """'clustered': the proposer localizes the peer on a ScanProbe before maps travel."""
        return self.strategy() == "clustered"

    def on_bundle(self, peer: str) -> None:
        if peer in self.members():
            return
        if not self.exchange_open(peer) or not self.exchanges[peer].bundle_sent:
            self.open_exchange(peer)
        elif _is_proposer(self.me, peer) and not self.exchanges[peer].attempted:
            self.attempt(peer)

    def send_probe(self, peer: str) -> None:
        if any(s.peer == peer and s.kind == PROBE_KIND for s in self.outbound.transfers):
            return
        probe = ScanProbe(self.me, peer, self.t, self.slam.inserted, bundle_scans(self.s_scans, peer, self.p))
        self.outbound, _ = outbound_start(
            self.outbound, peer, PROBE_KIND, codec.encode(probe), self.t, self.p.transfer
        )
        self.exchanges[peer] = Exchange(self.t)

    def on_probe(self, peer: str, probe: ScanProbe) -> None:
        """The proposer localizes the peer on its probe (a localize job); the data exchange
        opens only if that succeeds (``open_localized``)."""
        if (
            peer in self.members()
            or not _is_proposer(self.me, peer)
            or not self.probes_first()
            or self.exchange_open(peer)
        ):
            return
        self.exchanges[peer] = Exchange(self.t)
        localization = self.localization(peer, probe)
        if localization is None:
            self.event("rejected", peer, reason=f"not localized: no sighting of {peer} during its scans")
            return
        self.new_job(
            LOCALIZE, peer, None, grid=self.slam.grid, field=self.slam.field, localization=localization
        )

    def open_localized(self) -> None:
        for peer in self.localized:
            if peer not in self.members():
                self.open_exchange(peer)
        self.localized = []

    def open_exchange(self, peer: str) -> None:
        if any(s.peer == peer and s.kind == EXCHANGE_KIND for s in self.outbound.transfers):
            return  # the last bundle is still on its way
        now = replace(self.s, scans=self.s_scans, cluster=self.cluster)
        payload = codec.encode(exchange_bundle(now, self.slam, peer, self.t, self.p))
        self.outbound, _ = outbound_start(
            self.outbound, peer, EXCHANGE_KIND, payload, self.t, self.p.transfer
        )
        probed = self.exchanges.get(peer)
        self.exchanges[peer] = Exchange(self.t, bundle_sent=True, prior=probed.prior if probed else None)
        if not _is_proposer(self.me, peer):
            return
        self.data_exchanges += 1
        self.event("exchange", peer, reason=f"data exchange {self.data_exchanges}")
        held = self.bundles.get(peer)
        if held is not None and not held.used and self.t - held.received_at <= self.p.bundle_max_age_s:
            self.attempt(peer)

    def attempt(self, peer: str) -> None:
        """The proposer's merge attempt on ``peer``'s held bundle (once per exchange)."""
        held = self.bundles[peer]
        self.bundles[peer] = replace(held, used=True)
        self.exchanges[peer] = replace(self.exchanges[peer], attempted=True)
        if self.strategy() != "clustered":  # a search from no prior
            self.new_job(PROPOSE, peer, held.bundle)
            return
        prior = self.exchanges[peer].prior
        if prior is not None:  # localized on its probe: search around that
            self.new_job(PROPOSE, peer, held.bundle, prior=prior)
            return
        localization = self.localization(peer, held.bundle)
        if localization is None:
            self.event("rejected", peer, reason=f"not localized: no sighting of {peer} during its scans")
            return
        self.new_job(
            PROPOSE, peer, held.bundle, grid=self.slam.grid, field=self.slam.field, localization=localization
        )

    def localization(self, peer: str, bundle: ExchangeBundle | ScanProbe) -> Localization | None:
        """My latest sighting of ``peer`` at the time of one of its bundle's (or probe's)
        scans, as the localization inputs; None without one."""
        stamps = np.array([s.stamp for s in bundle.scans])
        for rec in reversed(self.s_sightings):
            if rec.peer != peer:
                continue
            k = int(np.argmin(np.abs(stamps - rec.stamp)))
            if abs(stamps[k] - rec.stamp) <= self.p.stamp_tolerance_s:
                scans = tuple(
                    PeerScan(
                        s.ranges,
                        s.angle_min + s.angle_increment * np.arange(len(s.ranges)),
                        s.range_max,
                        np.asarray(s.pose, float),
                    )
                    for s in bundle.scans
                )
                seen = bundle.scans[k]
                return Localization(
                    rec.T_a_A,
                    rec.range_m,
                    rec.bearing,
                    seen.sighted_bearing if seen.sighted else None,
                    k,
                    scans,
                    tuple(bundle.scans[-1].pose),
                )
        return None

    def request_verification(self, proposal: MergePropose) -> bool:
        """Issue the verification job if the proposer's bundle is here (True), else False."""
        held = self.bundles.get(proposal.sender)
        if held is None:
            return False
        T = proposal.T_a_b if proposal.a == self.me else tuple(float(v) for v in inverse(proposal.T_a_b))
        self.new_job(VERIFY, proposal.sender, held.bundle, proposal=proposal, T_a_b=tuple(T))
        return True

    # ------------------------------------------------------------------ negotiation

    def actions(self, actions) -> None:
        for action in actions:
            if isinstance(action, VerifyRequest):
                if not self.request_verification(action.propose):
                    self.awaiting.append(action.propose)
            elif isinstance(action, CommitEdge):
                self.commit(action.edge)
            elif isinstance(action, ProposalEnded) and action.status != COMMITTED:
                self.event("rejected", action.peer, reason=f"proposal {action.status}: {action.reason}")

    def commit(self, edge: MergeEdge) -> None:
        if edge in self.cluster.edges:
            return
        peer = edge.b if edge.a == self.me else edge.a
        failure = _cycle_failure(self.cluster, edge, self.p)
        if failure is not None:
            self.event(
                "rejected", peer, edge.T_from(self.me), edge.evidence.omega, f"commit refused: {failure}"
            )
            return
        self.cluster = add_edge(self.cluster, edge)
        if any(p.edge is not None and p.edge.edge_id == edge.edge_id for p in self.neg.proposals):
            self.event("committed", peer, edge.T_from(self.me), edge.evidence.omega, f"edge {edge.edge_id}")
        held = self.bundles.get(peer)
        if held is not None:
            b = held.bundle
            self.store_member_map(peer, b.map_version, b.occupancy, b.resolution, b.origin)
        self.next_share_at = self.t  # share my map with the new member at once

    # ------------------------------------------------------------------ periodic work

    def meet(self) -> None:
        if self.slam.inserted < self.p.min_inserted_scans:
            return
        members = self.members()
        seen = set()
        for r in reversed(self.s_sightings):  # newest last: the recent ones are a suffix
            if self.t - r.stamp > self.p.sighting_max_age_s:
                break
            seen.add(r.peer)
        for peer in sorted(self.heard_at, key=robot_order_key):
            if (
                self.in_contact(peer)
                and peer not in members
                and not self.exchange_open(peer)
                and (peer in seen or not self.p.meets_on_sighting)
                and peer in self.beacons
                and self.beacons[peer].map_version >= self.p.min_inserted_scans
            ):
                if not self.probes_first():
                    self.open_exchange(peer)
                elif not _is_proposer(self.me, peer):
                    self.send_probe(peer)
        mine = state_digest(self.cluster)
        interval = self.p.sync_interval_s * self.stretch()
        for peer in self.fresh_beacons:
            if (
                self.beacons[peer].cluster_digest != mine
                and self.t - self.synced_at.get(peer, -math.inf) >= interval
            ):
                edges, versions = _state_to_wire(self.cluster)
                self.out.append(ClusterSync(self.me, peer, self.t, edges, versions))
                self.synced_at[peer] = self.t

    def share_maps(self) -> None:
        if self.t < self.next_share_at:
            return
        members = self.members()
        self.next_share_at = self.t + self.p.map_share_period_s * self.stretch()
        version = self.slam.inserted
        due = [
            m
            for m in members
            if m != self.me
            and self.in_contact(m)
            and self.shares.get(m, Share()).in_flight_id is None
            and self.shares.get(m, Share()).delivered_version < version
        ]
        if not due:
            return
        occupancy, g = self.my_map()
        self.cluster = note_map_version(self.cluster, self.me, version, map_digest(occupancy))
        for member in due:
            payload = codec.encode(
                SharedMap(self.me, member, self.t, version, g.resolution, (g.origin_x, g.origin_y), occupancy)
            )
            self.outbound, tid = outbound_start(
                self.outbound, member, MAP_KIND, payload, self.t, self.p.transfer
            )
            self.shares[member] = replace(
                self.shares.get(member, Share()), in_flight_id=tid, in_flight_version=version
            )

    def beacon(self) -> float:
        if self.t < self.s.next_beacon_at:
            return self.s.next_beacon_at
        self.out.append(Beacon(self.me, self.t, state_digest(self.cluster), self.slam.inserted))
        goal = self.s.my_goal
        for member in self.members():
            if member != self.me and self.in_contact(member):
                self.out.append(
                    MemberGoal(
                        self.me, member, self.t, goal is not None, goal if goal is not None else (0.0, 0.0)
                    )
                )
        return self.t + self.p.beacon_period_s

    def poll(self) -> None:
        t, p = self.t, self.p
        self.outbound, out, finished = outbound_poll(self.outbound, t, p.transfer)
        self.out.extend(out)
        for s in finished:
            share = self.shares.get(s.peer)
            if s.kind == MAP_KIND and share is not None and share.in_flight_id == s.transfer_id:
                delivered = share.in_flight_version if s.status == "delivered" else share.delivered_version
                self.shares[s.peer] = Share(None, -1, delivered)
        self.inbound, out = inbound_poll(self.inbound, t, p.transfer)
        self.out.extend(out)
        self.neg, out, actions = negotiator_poll(self.neg, t, p.negotiation)
        self.out.extend(out)
        self.actions(actions)
        waiting, self.awaiting = self.awaiting, []
        for proposal in waiting:
            if t <= proposal.deadline and not self.request_verification(proposal):
                self.awaiting.append(proposal)
        keep_bundles = p.bundle_max_age_s + p.negotiation.timeout_s
        self.bundles = {k: v for k, v in self.bundles.items() if t - v.received_at <= keep_bundles}
        self.goals = {k: v for k, v in self.goals.items() if t - v[1] <= p.goal_max_age_s}

    def refreshed_layer(self) -> FusedLayer | None:
        members = self.members()
        if len(members) < 2:
            return None
        T_me = transforms_from(self.cluster, self.me)
        pairs, key = [], []
        for m in members:
            if m != self.me and m in self.member_maps:
                T = T_me[m]
                pairs.append((self.member_maps[m], T))
                key.append((m, self.member_maps[m].version, T))
        key = tuple(key)
        if self.s.layer is not None and self.s.layer.key == key:
            return self.s.layer
        return fused_layer(self.slam.grid.geometry, pairs, key, previous=self.s.layer) if pairs else None


def exchange_bundle(
    state: MeetingState, slam: SlamState, peer: str, t: float, params: MeetingParams
) -> ExchangeBundle:
    """My data for ``peer`` at sim time ``t`` (s): my map, every ``scan_stride``-th of my kept
    scans ending with the latest (each with my SLAM pose and whether I saw ``peer`` then) and
    my cluster state."""
    occupancy, g = occupancy_int8(slam.grid.logodds), slam.grid.geometry
    edges, versions = _state_to_wire(state.cluster)
    return ExchangeBundle(
        state.me,
        peer,
        t,
        slam.inserted,
        g.resolution,
        (g.origin_x, g.origin_y),
        occupancy,
        bundle_scans(state.scans, peer, params),
        edges,
        versions,
    )


def bundle_scans(kept_scans: tuple, peer: str, params: MeetingParams) -> tuple:
    """Every ``scan_stride``-th of my kept scans ending with the latest, as BundleScans (with
    my SLAM pose and whether I saw ``peer`` at each)."""
    kept = kept_scans[::-1][:: params.scan_stride][::-1]
    return tuple(
        BundleScan(
            k.stamp,
            k.angle_min,
            k.angle_increment,
            k.range_max,
            k.ranges,
            k.pose,
            any(p == peer for p, _ in k.seen),
            next((b for p, b in k.seen if p == peer), 0.0),
        )
        for k in kept
    )


def meeting_step(
    state: MeetingState,
    *,
    t: float,
    slam: SlamState,
    scan: LaserScan,
    sightings=(),
    heard=(),
    params: MeetingParams,
) -> tuple[MeetingState, tuple, tuple, tuple]:
    """One processed scan at sim time ``t`` (s): ``slam`` my SLAM state after it, ``scan`` the
    scan, ``sightings`` my detector's PeerSightings at it, ``heard`` the peer messages the
    radio gate admitted since the last step. Returns (state, outgoing peer messages, MergeJobs
    to run, MergeEvents)."""
    if params.mode == "single":
        return state, (), (), ()
    if not math.isfinite(t):
        raise ValueError(f"meeting_step: t must be finite, got {t!r}")
    w = _Step(state, t, slam, params)
    pose = tuple(float(v) for v in slam.pose)
    seen = tuple((s.peer, float(s.bearing)) for s in sightings if s.peer != state.me)
    scans = state.scans
    if not scans or scan.stamp > scans[-1].stamp:
        kept = KeptScan(
            scan.stamp,
            scan.angle_min,
            scan.angle_increment,
            scan.range_max,
            np.asarray(scan.ranges, np.float32),
            pose,
            seen,
        )
        scans = (scans + (kept,))[-params.scans_kept :]
    records, first = state.sightings, 0  # oldest first: what expired is a prefix
    while first < len(records) and t - records[first].stamp > params.sighting_history_s:
        first += 1
    records = records[first:]
    records += tuple(
        SightingRecord(scan.stamp, s.peer, float(s.range_m), float(s.bearing), pose)
        for s in sightings
        if s.peer != state.me and s.range_m > 0.0
    )
    w.s_scans, w.s_sightings = scans, records
    for msg in heard:
        w.receive(msg)
    w.open_localized()
    w.meet()
    w.share_maps()
    next_beacon_at = w.beacon()
    w.poll()
    layer = w.refreshed_layer()
    return (
        w.freeze(next_beacon_at=next_beacon_at, layer=layer),
        tuple(w.out),
        tuple(w.jobs),
        tuple(w.events),
    )


def meeting_job_done(
    state: MeetingState, job: MergeJob, result: JobResult, t: float, params: MeetingParams
) -> tuple[MeetingState, tuple, tuple]:
    """Take the result of ``job`` (run by ``run_merge_job``) at sim time ``t`` (s). Returns
    (state, outgoing peer messages, MergeEvents). A result for a job this state did not issue
    (or already took) changes nothing."""
    if state.jobs_in_flight.get(job.job_id) != (job.kind, job.peer) or result.job_id != job.job_id:
        return state, (), ()
    w = _Step(state, t, None, params)
    del w.jobs_in_flight[job.job_id]
    peer = job.peer
    if job.kind == VERIFY:
        _verdict(w, job, result)
        return w.freeze(), tuple(w.out), tuple(w.events)
    if job.kind == LOCALIZE:
        if result.accepted:
            w.localized.append(peer)
            if peer in w.exchanges:
                w.exchanges[peer] = replace(w.exchanges[peer], prior=result.prior)
        else:
            w.event("rejected", peer, reason=result.reason)
        return w.freeze(), tuple(w.out), tuple(w.events)
    if result.decision is None:
        w.event("rejected", peer, reason=result.reason)
        return w.freeze(), tuple(w.out), tuple(w.events)
    d = result.decision
    omega = edge_evidence(d, job.strategy, job.my_geometry.resolution).omega
    w.event("attempt", peer, d.T_a_b, omega, result.reason)
    if not result.accepted:
        w.event("rejected", peer, d.T_a_b, omega, result.reason)
    elif peer in w.members():
        w.event("rejected", peer, d.T_a_b, omega, f"{peer} joined my cluster meanwhile")
    elif busy_with(w.neg, peer):
        w.event("rejected", peer, d.T_a_b, omega, f"a negotiation with {peer} is in progress")
    else:
        evidence = edge_evidence(d, job.strategy, job.my_geometry.resolution)
        w.neg, _, out = propose(
            w.neg, state.me, peer, tuple(float(v) for v in d.T_a_b), evidence, t, params.negotiation
        )
        w.out.extend(out)
        w.event("accepted", peer, d.T_a_b, omega, result.reason)
    return w.freeze(), tuple(w.out), tuple(w.events)


def _verdict(w: _Step, job: MergeJob, result: JobResult) -> None:
    p = job.proposal
    evidence = edge_evidence(result.decision, job.strategy, job.my_geometry.resolution)
    accept, reason = result.accepted, result.reason
    if accept:
        candidate = MergeEdge(p.a, p.b, p.T_a_b, evidence_from_wire(p.evidence), w.t, {p.a, p.b})
        failure = _cycle_failure(w.cluster, candidate, w.p)
        if failure is not None:
            accept, reason = False, failure
    if not accept and not reason.startswith("rejected"):
        reason = f"rejected: {reason}"
    w.neg, out, _ = negotiator_verdict(
        w.neg, p.sender, p.proposal_id, accept, reason[:160], evidence, w.t, w.p.negotiation
    )
    w.out.extend(out)
    if not out:
        reason += " (not sent: the proposal is past its deadline)"
    w.event("verified", job.peer, job.T_a_b, evidence.omega, reason)


# ----------------------------------------------------------------------------- views


def fused_map(state: MeetingState, slam: SlamState) -> tuple[MeetingState, tuple[np.ndarray, GridGeometry]]:
    """(state, fused map): my map with the cluster members' latest maps blended in, float32
    log-odds [rows, cols] (read-only) and its geometry, in MY map frame (just my SLAM grid
    while I am alone). The state keeps it for the next call: my grid changes only when SLAM
    adds a node, the layer only when a member map or transform does."""
    if state.fused is not None and state.fused[0] is slam.grid and state.fused[1] is state.layer:
        return state, state.fused[2]
    logodds, geometry = fused_logodds(slam.grid, state.layer)
    logodds.setflags(write=False)
    fused = (logodds, geometry)
    return replace(state, fused=(slam.grid, state.layer, fused)), fused


def cluster_view(state: MeetingState, me: str) -> tuple[tuple, str, tuple, str]:
    """(members in robot order, frame robot, T_frame_me (x m, y m, theta rad), digest) of
    ``me``'s cluster as ``state`` knows it."""
    c = cluster_of(state.cluster, me)
    return c.members, c.frame, transforms(state.cluster, me)[me], digest(state.cluster, c)


def avoid_goals(state: MeetingState) -> tuple:
    """The other members' current goals ((x, y) m) in MY map frame."""
    members = cluster_of(state.cluster, state.me).members
    if len(members) < 2:
        return ()
    T_me = transforms_from(state.cluster, state.me)
    out = []
    for member in sorted(state.goals, key=robot_order_key):
        goal, _ = state.goals[member]
        if goal is not None and member in T_me:
            xy = transform_points(np.array(T_me[member]), np.array([goal], float))[0]
            out.append((float(xy[0]), float(xy[1])))
    return tuple(out)


def set_goal(state: MeetingState, goal_xy) -> MeetingState:
    """My explorer's goal ((x, y) m, my map frame, or None), shared with members in contact."""
    if goal_xy is None:
        return replace(state, my_goal=None)
    goal = tuple(float(v) for v in goal_xy)
    if len(goal) != 2 or not all(math.isfinite(v) for v in goal):
        raise ValueError(f"set_goal: expected (x, y) finite metres or None, got {goal_xy!r}")
    return replace(state, my_goal=goal)
