"""The meeting coordinator: one robot's whole merge protocol as a pure core (thesis
Algorithm 1, Table 4.1). No clock, no network; the randomness of a job comes from the
generator the shell passes to ``run_merge_job``.

The shell calls, once per processed scan (10 Hz in the simulator)::

    state, outgoing, jobs, events = meeting_step(state, t=..., slam=..., scan=..., sightings=...,
                                                 heard=..., params=...)

sends ``outgoing`` (peer messages, ``protocol.peer``; a Beacon to everyone, the rest to their
addressee), runs each job (``run_merge_job``, the heavy part, timed by the shell) and feeds
its result back with ``meeting_job_done``. ``heard`` are the peer messages that passed the
radio gate since the last step. Exploration runs on ``fused_map``, coordinated by ``member_claims``
and ``neighbour_claims``; the explorer's goal goes in by ``set_goal``.

This module receives and dispatches, and runs a step's parts in order; each part is a module
of its own, with its share of the state (``MeetingState``) and of the protocol's rules:
``contacts`` (beacons, radio contact, my recent scans and sightings, anti-entropy),
``exchange`` (meeting a peer, probes and data exchanges, merge attempts), ``agreement``
(proposals, verdicts and commits with the cycle check), ``sharing`` (member maps and goals,
the fused map), ``recheck`` (verification after the commit, the undo) and ``jobs`` (the jobs
in flight). Frames: mine ``a``, a peer P's ``b``;
transforms T_a_b map b into a.

- Nothing a peer sends can crash the step: a message or delivery that breaks the protocol
  is counted in ``bad_messages`` and dropped.
- Signed merges (with ``FleetKeys``: a fleet's robot; ``signing``): edges and vetoes are
  signed, and a received edge or veto without its makers' valid signatures is dropped, one by
  one (the rest of its message is taken), and counted in ``signature_rejections``.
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
- 'rechecked': a recheck of a committed edge with ``peer`` after its commit disagreed, not
  yet often enough to undo it (``agent.core.meeting.recheck``); ``reason`` names the edge.
- 'undone': I vetoed my committed edge with ``peer``: its rechecks disagreed
  ``recheck.failures_to_veto`` times in a row; the clusters it joined split back.
- 'realign': a recheck of my edge with ``peer`` found a better transform near it on the
  grown maps (``T_a_b``), and I proposed it (``reason`` names the edge).
- 'refined': the re-alignment I proposed was committed; the edge it names second ("edge
  NEW supersedes OLD") is vetoed by me in the same step (not a new successful
  transformation: the same merge, following its maps).
"""

from __future__ import annotations

import hashlib
import math
from dataclasses import dataclass, field
from typing import NamedTuple

from agent.core.meeting import agreement, contacts, exchange, recheck, sharing
from agent.core.meeting.cluster import (
    ClusterState,
    cluster_of,
    digest,
    merge_states,
    note_map_version,
)
from agent.core.meeting.contacts import Contacts
from agent.core.meeting.exchange import EXCHANGE_KIND, PROBE_KIND, Exchanges, exchange_bundle
from agent.core.meeting.jobs import LOCALIZE, RECHECK, VERIFY, JobBook, JobResult, MergeJob, run_merge_job
from agent.core.meeting.member_maps import check_peer_map
from agent.core.meeting.negotiation import Negotiator, negotiator_poll, negotiator_receive
from agent.core.meeting.params import MeetingParams
from agent.core.meeting.recheck import Rechecks
from agent.core.meeting.sharing import (
    MAP_KIND,
    Sharing,
    fused_map,
    member_claims,
    my_transforms,
    neighbour_claims,
    set_goal,
)
from agent.core.meeting.signing import FleetKeys, signed_part
from agent.core.meeting.step import MergeEvent, Step
from agent.core.meeting.transfer import (
    Delivery,
    Inbound,
    Outbound,
    inbound_poll,
    inbound_receive,
    outbound_poll,
    outbound_receive,
)
from agent.core.meeting.wire import state_from_wire
from agent.core.slam.step import SlamState
from protocol import codec
from protocol.grid import GridGeometry
from protocol.messages import LaserScan
from protocol.peer import (
    Beacon,
    Chunk,
    ChunkAck,
    ClusterSync,
    ExchangeBundle,
    GoalClaim,
    MergeCommit,
    MergePropose,
    MergeVerdict,
    ScanProbe,
    SharedMap,
    SyncSummary,
    TransferAbort,
    TransferOffer,
)
from protocol.schema import ProtocolError
from protocol.se2 import inverse

__all__ = [
    "MeetingParams",
    "MeetingState",
    "MeetingStepResult",
    "JobDoneResult",
    "ClusterView",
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
    "member_claims",
    "neighbour_claims",
    "set_goal",
]


@dataclass(frozen=True, eq=False)
class MeetingState:
    """Everything robot ``me`` keeps between steps: the cluster state (the CRDT), the
    transfers and negotiations in progress, and one sub-state per part of the protocol.
    Nothing in it is ever mutated (every step builds new dicts), so a state held by a caller
    never changes under it."""

    me: str
    cluster: ClusterState
    outbound: Outbound
    inbound: Inbound
    negotiator: Negotiator
    contacts: Contacts = field(default_factory=Contacts)
    exchanges: Exchanges = field(default_factory=Exchanges)
    sharing: Sharing = field(default_factory=Sharing)
    jobs: JobBook = field(default_factory=JobBook)
    rechecks: Rechecks = field(default_factory=Rechecks)
    bad_messages: int = 0  # peer messages, deliveries and member maps dropped as breaking the protocol
    last_bad: str = ""  # why the latest of them was dropped
    incarnation: int = 0  # this process start of robot ``me`` (a later start is larger)
    fleet_keys: FleetKeys | None = None  # my signing key and the fleet's public keys; None: unsigned
    signature_rejections: int = 0  # received edges and vetoes dropped for their signatures
    last_signature_rejection: str = ""  # why the latest was dropped

    @property
    def data_exchanges(self) -> int:
        """The data exchanges I counted (as the pair's proposer)."""
        return self.exchanges.data_exchanges


def meeting_init(
    me: str, params: MeetingParams, incarnation: int, fleet_keys: FleetKeys | None = None
) -> MeetingState:
    """A robot that knows nobody, in its ``incarnation`` (unique per process start, later
    starts larger; ``protocol.lifetime.new_incarnation``): its cluster state says so from the
    start, and its transfer and proposal ids start from it, so a restarted robot reuses none.
    With ``fleet_keys`` (``me``'s), it signs its merges and takes only signed ones."""
    if not isinstance(params, MeetingParams):
        raise ValueError(f"meeting_init: params must be MeetingParams, got {type(params).__name__}")
    if fleet_keys is not None and fleet_keys.me != me:
        raise ValueError(f"meeting_init: the fleet keys are {fleet_keys.me}'s, not {me}'s")
    if not (isinstance(incarnation, int) and 0 <= incarnation < 2**62):
        raise ValueError(f"meeting_init: incarnation must be an integer in [0, 2^62), got {incarnation!r}")
    next_id = ids_of(incarnation)
    return MeetingState(
        me=me,
        cluster=note_map_version(ClusterState(), me, 0, "", incarnation),
        outbound=Outbound(me, next_id),
        inbound=Inbound(me),
        negotiator=Negotiator(me, next_id, incarnation),
        incarnation=incarnation,
        fleet_keys=fleet_keys,
    )


def ids_of(incarnation: int) -> int:
    """The first transfer and proposal id of an incarnation: 38 bits of its hash times 2^24,
    so the id ranges of two starts overlap with odds of about 2^-38."""
    digest = hashlib.blake2b(incarnation.to_bytes(8, "big"), digest_size=8).digest()
    return (int.from_bytes(digest, "big") >> 26) << 24


class MeetingStepResult(NamedTuple):
    """What ``meeting_step`` gives: the next state, the peer messages to send, the MergeJobs
    to run and the MergeEvents of the step."""

    state: MeetingState
    outgoing: tuple
    jobs: tuple
    events: tuple


class JobDoneResult(NamedTuple):
    """What ``meeting_job_done`` gives: the next state, the peer messages to send and the
    MergeEvents."""

    state: MeetingState
    outgoing: tuple
    events: tuple


class ClusterView(NamedTuple):
    """A robot's cluster as a state knows it: ``members`` in robot order, the ``frame``
    robot, ``T_frame_me`` (x m, y m, theta rad) and the cluster's ``digest``."""

    members: tuple
    frame: str
    T_frame_me: tuple
    digest: str


# ----------------------------------------------------------------------------- receiving


def _receive(step: Step, msg) -> None:
    sender = getattr(msg, "sender", None)
    if sender == step.me:
        return
    try:
        if not hasattr(msg, "addressee") and not isinstance(msg, Beacon):
            raise ProtocolError("t", f"{type(msg).__name__} is not a peer message")
        if getattr(msg, "addressee", step.me) != step.me:
            raise ProtocolError("addressee", f"{msg.addressee!r} is not this robot ({step.me!r})")
        _dispatch(step, msg)
    except ValueError as err:  # ProtocolError and the cluster rules' ValueErrors: the peer's fault
        step.reject(f"{type(msg).__name__} from {sender}: {err}")
        return
    contacts.heard(step, sender)


def _dispatch(step: Step, msg) -> None:
    t, params = step.t, step.params
    if isinstance(msg, Beacon):
        contacts.on_beacon(step, msg)
    elif isinstance(msg, (TransferOffer, Chunk)) or (isinstance(msg, TransferAbort) and not msg.by_receiver):
        step.inbound, out, delivered = inbound_receive(step.inbound, msg, t, params.transfer)
        step.outgoing.extend(out)
        for delivery in delivered:
            _deliver(step, delivery)
    elif isinstance(msg, (ChunkAck, TransferAbort)):
        step.outbound = outbound_receive(step.outbound, msg, t, params.transfer)
    elif isinstance(msg, (MergePropose, MergeVerdict, MergeCommit)):
        step.negotiator, out, actions = negotiator_receive(
            step.negotiator, msg, t, params.negotiation, step.fleet_keys
        )
        step.outgoing.extend(out)
        agreement.carry_out(step, actions)
    elif isinstance(msg, ClusterSync):
        _join(step, msg.sender, msg.edges, msg.versions, msg.vetoes)
    elif isinstance(msg, SyncSummary):
        contacts.on_summary(step, msg)
    elif isinstance(msg, GoalClaim):
        sharing.on_goal(step, msg)
    else:
        raise ProtocolError("t", f"{type(msg).__name__} does not travel as a single message")


def _join(step: Step, sender: str, edges, versions, vetoes) -> None:
    """Join a peer's cluster state, edge by edge and veto by veto: its valid ones are taken
    even when one is bad, which is then a ProtocolError (counted by _receive); with fleet
    keys, only the validly signed ones, the others counted in ``signature_rejections``."""
    state, error = state_from_wire(edges, versions, vetoes)
    if step.fleet_keys is not None:
        state, faults = signed_part(state, step.cluster, step.fleet_keys, sender)
        if faults:
            step.signature_rejections += len(faults)
            step.last_signature_rejection = f"from {sender}: {faults[-1]}"
    step.cluster = merge_states(step.cluster, state)
    if error is not None:
        raise error


def _deliver(step: Step, delivery: Delivery) -> None:
    """A whole transfer arrived; a bad payload raises ProtocolError (counted by _receive)."""
    sender = delivery.sender
    if delivery.kind == EXCHANGE_KIND:
        bundle = _payload(step, delivery, ExchangeBundle)
        _join(step, sender, bundle.edges, bundle.versions, bundle.vetoes)
        exchange.on_bundle(step, sender, bundle)
    elif delivery.kind == PROBE_KIND:
        exchange.on_probe(step, sender, _payload(step, delivery, ScanProbe))
    elif delivery.kind == MAP_KIND:
        sharing.on_shared_map(step, sender, _payload(step, delivery, SharedMap))
    else:
        raise ProtocolError("kind", f"unknown transfer kind {delivery.kind!r}")


MAP_MESSAGES = (ExchangeBundle, SharedMap)  # the payloads that carry a map


def _check_map(step: Step, fields: dict) -> None:
    """A peer's map must be on the fleet's cells (mine), within the site and the cell budget:
    checked on the map's declared geometry (its payload's ``raw_fields``), before its cells are
    decompressed (8192 x 8192 of them, 64 MB, are a 65 KB payload). Malformed fields pass
    here: the full decode names them."""
    try:
        rows, cols = fields["occupancy"]["shape"]
        x, y = fields["origin"]
        geometry = GridGeometry(float(fields["resolution"]), float(x), float(y), int(rows), int(cols))
    except (KeyError, TypeError, ValueError, OverflowError):
        return
    check_peer_map(geometry, step.slam.grid.geometry.resolution, step.params.maps)


def _payload(step: Step, delivery: Delivery, kind: type):
    """The message of type ``kind`` a delivery carries, sent by its sender to me (a map in it
    checked first: ``_check_map``)."""
    if kind in MAP_MESSAGES:
        _check_map(step, codec.raw_fields(delivery.payload, kind))
    msg = codec.decode(delivery.payload, expect=kind)
    if msg.sender != delivery.sender or msg.addressee != step.me:
        raise ProtocolError(
            "sender",
            f"payload from {msg.sender!r} to {msg.addressee!r} came from {delivery.sender!r} to {step.me!r}",
        )
    return msg


# ----------------------------------------------------------------------------- the step


def _poll(step: Step) -> None:
    """Time passes: transfers, negotiations, held proposals, bundles and goals."""
    t, params = step.t, step.params
    step.outbound, out, finished = outbound_poll(step.outbound, t, params.transfer)
    step.outgoing.extend(out)
    sharing.on_finished_transfers(step, finished)
    step.inbound, out = inbound_poll(step.inbound, t, params.transfer)
    step.outgoing.extend(out)
    step.negotiator, out, actions = negotiator_poll(step.negotiator, t, params.negotiation)
    step.outgoing.extend(out)
    agreement.carry_out(step, actions)
    exchange.retry_verifications(step)
    exchange.forget_old_bundles(step)
    sharing.forget_old_goals(step)


def meeting_step(
    state: MeetingState,
    *,
    t: float,
    slam: SlamState,
    scan: LaserScan,
    sightings=(),
    heard=(),
    params: MeetingParams,
) -> MeetingStepResult:
    """One processed scan at sim time ``t`` (s): ``slam`` my SLAM state after it, ``scan`` the
    scan, ``sightings`` my detector's PeerSightings at it, ``heard`` the peer messages the
    radio gate admitted since the last step."""
    if params.mode == "single":
        return MeetingStepResult(state, (), (), ())
    if not math.isfinite(t):
        raise ValueError(f"meeting_step: t must be finite, got {t!r}")
    step = Step(state, t, slam, params)
    contacts.take_scan(step, scan, sightings)
    for msg in heard:
        _receive(step, msg)
    exchange.open_localized(step)
    if slam.inserted >= params.min_inserted_scans:  # before that, too little map to meet
        exchange.meet(step)
    contacts.answer_beacons(step)  # anti-entropy from the first step: a state needs no map
    sharing.share_maps(step)
    if contacts.send_beacon(step):
        sharing.send_goal(step)
    _poll(step)
    sharing.refresh_layer(step)
    recheck.issue_recheck(step)
    return MeetingStepResult(step.frozen(), tuple(step.outgoing), tuple(step.new_jobs), tuple(step.events))


def meeting_job_done(
    state: MeetingState, job: MergeJob, result: JobResult, t: float, params: MeetingParams
) -> JobDoneResult:
    """Take the result of ``job`` (run by ``run_merge_job``) at sim time ``t`` (s). A result
    for a job this state did not issue (or already took) changes nothing."""
    if state.jobs.in_flight.get(job.job_id) != (job.kind, job.peer) or result.job_id != job.job_id:
        return JobDoneResult(state, (), ())
    step = Step(state, t, None, params)
    del step.jobs.in_flight[job.job_id]
    if result.out_of_memory:
        step.reject(f"{job.kind} job with {job.peer}'s map: {result.reason}")
    if job.kind == VERIFY:
        agreement.verdict(step, job, result)
    elif job.kind == RECHECK:
        recheck.recheck_done(step, job, result)
    elif job.kind == LOCALIZE:
        if result.accepted:
            exchange.on_localized(step, job.peer, result.prior)
        else:
            step.event("rejected", job.peer, reason=result.reason)
    else:
        agreement.propose_found(step, job, result)
    return JobDoneResult(step.frozen(), tuple(step.outgoing), tuple(step.events))


def cluster_view(state: MeetingState, me: str) -> ClusterView:
    """``me``'s cluster as ``state`` knows it."""
    cluster = cluster_of(state.cluster, me)
    return ClusterView(
        members=cluster.members,
        frame=cluster.frame,
        T_frame_me=tuple(float(v) for v in inverse(my_transforms(state)[cluster.frame])),
        digest=digest(state.cluster, cluster),
    )
