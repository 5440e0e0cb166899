"""Chunked transfer of a payload (e.g. a compressed map) to one peer over a lossy radio.

Pure state machines: the shell feeds received messages and the sim time ``t`` (s) in, sends
the messages that come out, and polls every tick. No clock, no network, no randomness.

Sender (``Sender``; ``Outbound`` holds all of a robot's outgoing transfers)
- The payload is cut into ``count`` chunks of ``chunk_bytes`` (the last one shorter; an
  empty payload is one empty chunk). A ``TransferOffer`` announces it, chunks go out in index
  order, at most ``window`` unacknowledged ones in flight.
- A ``ChunkAck`` is cumulative plus a selective bitmap; every ack is news from the receiver:
  it resets the backoff, and an unacknowledged chunk sent before (in send order) a chunk the
  ack reports held is presumed lost and sent again at once (the radio is FIFO: zenoh keeps
  a publisher's order, the radio layer only drops; reordering costs only duplicates).
- With chunks in flight and no ack for the retransmission timeout (``rto_s``, times ``backoff``
  per silent round, capped at ``max_rto_s``), all of them are presumed lost and the window
  halves per silent round (down to one chunk): a cut link costs one chunk per ``max_rto_s``.
- When contact returns (the shell saw the peer's beacon) a silent sender sends an offer as a
  probe; the receiver answers with what it holds and sending resumes exactly there.
- ``abandon_after_s`` without hearing the receiver: abandoned (a ``TransferAbort`` is sent,
  best effort). An abort from the receiver abandons too. ``delivered``: the receiver
  acknowledged every chunk. Abandoned means "not known to be delivered": if the receiver's
  final acks were all lost it may still have delivered (no protocol can rule that out).

Receiver (``Receiver``; ``Inbound`` holds all of a robot's incoming transfers)
- Starts from an offer or any chunk (chunks repeat the transfer's size and sha256), keeps
  chunks whose crc32 matches, ignores duplicates, acks once per poll when anything arrived.
- Delivers the payload exactly once, and only whole: every chunk held, the joined length is
  ``total_bytes`` and the sha256 is ``digest``. A mismatch aborts the transfer; nothing of it
  is delivered. ``abandon_after_s`` without a chunk: abandoned, its chunks dropped.
- A finished transfer (delivered or abandoned) is remembered without its data for
  ``linger_s`` >= ``abandon_after_s``: duplicates of a delivered one are acknowledged in full,
  those of an abandoned one answered with an abort, and neither starts the transfer again
  (the sender gives up before the receiver forgets).
- A transfer is identified by (sender, ``transfer_id``, ``digest``): an offer or chunk with a
  known id but another size or digest is a new transfer that replaces the old one.

Shell routing: TransferOffer, Chunk and TransferAbort(by_receiver=False) go to
``inbound_receive``; ChunkAck and TransferAbort(by_receiver=True) to ``outbound_receive``; a
peer's Beacon to ``outbound_contact``. Poll both every tick and send what comes out.

Chunk bookkeeping uses Python ints as bitsets (bit i = chunk i); per-message work is O(count).
"""

from __future__ import annotations

import hashlib
import zlib
from dataclasses import dataclass, replace

from protocol.params import Params, at_least, positive, require, within
from protocol.peer import (
    KIND_RE,
    MAX_CHUNK_BYTES,
    MAX_CHUNKS,
    MAX_SACK_BYTES,
    Chunk,
    ChunkAck,
    TransferAbort,
    TransferOffer,
)
from protocol.schema import ProtocolError, robot_id

SENDING, RECEIVING, DELIVERED, ABANDONED = "sending", "receiving", "delivered", "abandoned"
NEVER = -1  # send_order of a chunk never sent
SACK_BITS = 8 * MAX_SACK_BYTES


@dataclass(frozen=True)
class TransferParams(Params):
    """Tuning of both ends. Times in s of sim time, sizes in bytes."""

    chunk_bytes: int = within(8192, 1, MAX_CHUNK_BYTES)  # payload bytes per chunk
    window: int = within(16, 1, SACK_BITS)  # unacknowledged chunks in flight at most
    rto_s: float = positive(0.5)  # s without an ack before chunks in flight count as lost
    backoff: float = at_least(2.0, 1.0)  # factor on the timeout per round without an ack
    max_rto_s: float = positive(2.0)  # s, the timeout grows no further
    abandon_after_s: float = positive(30.0)  # s without hearing the peer before a transfer is dropped
    # s a finished transfer is remembered (>= abandon_after_s + radio delay)
    linger_s: float = positive(60.0)
    max_payload_bytes: int = at_least(16 * 1024 * 1024, 0)  # larger incoming transfers are refused
    # chunks of one incoming transfer, at most (work is O(count) per chunk)
    max_chunks: int = at_least(4096, 1)
    max_incoming: int = at_least(32, 1)  # incoming transfers in progress at once, at most
    # of them from one peer: an honest one has one per kind (probe, exchange, map) and a few
    # it gave up on whose abort was lost, so one peer cannot take every slot
    max_incoming_per_peer: int = at_least(8, 1)

    def check(self):
        require(self.rto_s <= self.max_rto_s, "need rto_s <= max_rto_s")
        require(self.abandon_after_s > self.max_rto_s, "need abandon_after_s > max_rto_s")
        require(self.linger_s >= self.abandon_after_s, "need linger_s >= abandon_after_s")


def _abort(
    me: str, peer: str, transfer_id: int, digest: bytes, by_receiver: bool, reason: str
) -> TransferAbort:
    return TransferAbort(
        sender=me,
        addressee=peer,
        transfer_id=transfer_id,
        digest=digest,
        by_receiver=by_receiver,
        reason=reason,
    )


def _bits(mask: int, count: int):
    return (i for i in range(count) if (mask >> i) & 1)


# ----------------------------------------------------------------------------- sender


@dataclass(frozen=True)
class Sender:
    """One outgoing transfer of ``payload`` from ``me`` to ``peer``."""

    me: str
    peer: str
    transfer_id: int
    kind: str  # what the payload is, for the receiving shell (e.g. "map")
    payload: bytes
    digest: bytes  # sha256 of payload
    count: int  # chunks
    chunk_bytes: int
    acked: int  # bit i set: the receiver holds chunk i
    send_order: tuple  # per chunk the serial (chunks_sent before it) of its last send; NEVER if unsent
    lost: int  # bit i set: chunk i is presumed lost (due again)
    timeouts: int  # retransmission timeouts since the receiver was last heard
    retransmit_at: float  # sim s at which chunks in flight count as lost
    last_heard: float  # sim s the receiver was last heard (the start, at first)
    offer_due: bool  # the next poll sends a TransferOffer
    status: str  # SENDING, DELIVERED or ABANDONED
    reason: str  # why it was abandoned
    chunks_sent: int  # chunk messages sent, retransmissions included

    @property
    def finished(self) -> bool:
        return self.status != SENDING


def sender_start(
    me: str, peer: str, transfer_id: int, kind: str, payload: bytes, t: float, params: TransferParams
) -> Sender:
    """A new transfer of ``payload`` (bytes); the first poll sends the offer and a window."""
    robot_id(me, "sender_start me")
    robot_id(peer, "sender_start peer")
    require(me != peer, f"sender_start: {me!r} cannot send to itself")
    require(
        isinstance(kind, str) and bool(KIND_RE.match(kind)),
        f"sender_start kind must match {KIND_RE.pattern}, got {kind!r}",
    )
    require(isinstance(payload, bytes), f"sender_start payload must be bytes, got {type(payload).__name__}")
    require(
        isinstance(transfer_id, int) and transfer_id >= 0,
        f"sender_start transfer_id must be an integer >= 0, got {transfer_id!r}",
    )
    count = max(1, -(-len(payload) // params.chunk_bytes))
    require(
        count <= MAX_CHUNKS, f"sender_start: {len(payload)} bytes need {count} chunks, more than {MAX_CHUNKS}"
    )
    return Sender(
        me=me,
        peer=peer,
        transfer_id=transfer_id,
        kind=kind,
        payload=payload,
        digest=hashlib.sha256(payload).digest(),
        count=count,
        chunk_bytes=params.chunk_bytes,
        acked=0,
        send_order=(NEVER,) * count,
        lost=0,
        timeouts=0,
        retransmit_at=t + params.rto_s,
        last_heard=t,
        offer_due=True,
        status=SENDING,
        reason="",
        chunks_sent=0,
    )


def _offer(sender: Sender) -> TransferOffer:
    return TransferOffer(
        sender=sender.me,
        addressee=sender.peer,
        transfer_id=sender.transfer_id,
        kind=sender.kind,
        count=sender.count,
        total_bytes=len(sender.payload),
        digest=sender.digest,
    )


def _chunk(sender: Sender, index: int) -> Chunk:
    data = sender.payload[index * sender.chunk_bytes : (index + 1) * sender.chunk_bytes]
    return Chunk(
        sender=sender.me,
        addressee=sender.peer,
        transfer_id=sender.transfer_id,
        kind=sender.kind,
        index=index,
        count=sender.count,
        total_bytes=len(sender.payload),
        digest=sender.digest,
        crc32=zlib.crc32(data),
        data=data,
    )


def _abandon(sender: Sender, reason: str) -> tuple[Sender, tuple]:
    return (
        replace(sender, status=ABANDONED, reason=reason),
        (_abort(sender.me, sender.peer, sender.transfer_id, sender.digest, False, reason),),
    )


def _timeout(timeouts: int, params: TransferParams) -> float:
    return min(params.rto_s * params.backoff**timeouts, params.max_rto_s)


def sender_poll(sender: Sender, t: float, params: TransferParams) -> tuple[Sender, tuple]:
    """Time passes to ``t``: abandon, count a timeout, send what the window allows: chunks
    never sent or presumed lost, the least recently sent first (so a collapsed window
    still cycles through all missing chunks). Returns the new state and the messages to
    send (the offer first)."""
    if sender.finished:
        return sender, ()
    if t - sender.last_heard > params.abandon_after_s:
        return _abandon(sender, f"no answer from {sender.peer} for {params.abandon_after_s:g} s")
    order, lost, timeouts, retransmit_at = (
        list(sender.send_order),
        sender.lost,
        sender.timeouts,
        sender.retransmit_at,
    )
    unacked = [i for i in range(sender.count) if not (sender.acked >> i) & 1]
    in_flight = [i for i in unacked if order[i] != NEVER and not (lost >> i) & 1]
    if in_flight and t >= retransmit_at:
        lost |= sum(1 << i for i in in_flight)
        in_flight = []
        timeouts += 1
    window = max(1, params.window >> timeouts)
    due = sorted((i for i in unacked if order[i] == NEVER or (lost >> i) & 1), key=lambda i: (order[i], i))[
        : max(0, window - len(in_flight))
    ]
    if due and not in_flight:
        retransmit_at = t + _timeout(timeouts, params)
    for serial, i in enumerate(due, sender.chunks_sent):
        order[i] = serial
        lost &= ~(1 << i)
    out = ((_offer(sender),) if sender.offer_due else ()) + tuple(_chunk(sender, i) for i in due)
    return replace(
        sender,
        send_order=tuple(order),
        lost=lost,
        timeouts=timeouts,
        retransmit_at=retransmit_at,
        offer_due=False,
        chunks_sent=sender.chunks_sent + len(due),
    ), out


def _held_mask(ack: ChunkAck, count: int) -> int:
    if ack.highest_contiguous >= count:
        raise ProtocolError(
            "highest_contiguous", f"{ack.highest_contiguous} for a transfer of {count} chunks"
        )
    base = ack.highest_contiguous + 1
    mask = ((1 << base) - 1) | (int.from_bytes(ack.selective, "little") << base)
    if mask >> count:
        raise ProtocolError("selective", f"marks chunks beyond the transfer's {count}")
    return mask


def _is_mine(sender: Sender, msg) -> bool:
    return (msg.sender, msg.transfer_id, msg.digest) == (sender.peer, sender.transfer_id, sender.digest)


def sender_on_ack(sender: Sender, ack: ChunkAck, t: float, params: TransferParams) -> Sender:
    """The receiver reports what it holds (acks of other transfers are ignored)."""
    if sender.finished or not _is_mine(sender, ack):
        return sender
    held = _held_mask(ack, sender.count)
    acked = sender.acked | held
    newest_held = max((sender.send_order[i] for i in _bits(held, sender.count)), default=NEVER)
    lost = sender.lost | sum(
        1 << i
        for i, serial in enumerate(sender.send_order)
        if not (acked >> i) & 1 and NEVER < serial < newest_held
    )
    done = acked == (1 << sender.count) - 1
    return replace(
        sender,
        acked=acked,
        lost=lost & ~acked,
        timeouts=0,
        retransmit_at=t + params.rto_s,
        last_heard=t,
        status=DELIVERED if done else SENDING,
    )


def sender_on_abort(sender: Sender, abort: TransferAbort) -> Sender:
    """The receiver dropped the transfer: abandoned, with its reason."""
    if sender.finished or not abort.by_receiver or not _is_mine(sender, abort):
        return sender
    return replace(sender, status=ABANDONED, reason=f"{sender.peer} aborted: {abort.reason}")


def sender_on_contact(sender: Sender, t: float, params: TransferParams) -> Sender:
    """The peer is in range again (its beacon was heard): if it has been silent for ``rto_s``,
    the next poll probes it with an offer so that sending resumes where the receiver is."""
    if sender.finished or t - sender.last_heard < params.rto_s:
        return sender
    return replace(sender, offer_due=True)


def sender_cancel(sender: Sender, reason: str) -> tuple[Sender, tuple]:
    """Give up on purpose (e.g. a newer payload supersedes this one): abandoned plus an abort."""
    return (sender, ()) if sender.finished else _abandon(sender, reason)


# ----------------------------------------------------------------------------- receiver


@dataclass(frozen=True)
class Receiver:
    """One incoming transfer from ``peer`` to ``me``; finished ones keep no chunk data."""

    me: str
    peer: str
    transfer_id: int
    kind: str
    count: int
    total_bytes: int
    digest: bytes
    chunks: tuple  # per chunk its bytes or None; () once finished
    held: int  # bit i set: chunk i is here (all bits once delivered)
    last_heard: float  # sim s of the last offer or chunk from peer
    ack_due: bool  # the next poll sends a ChunkAck
    status: str  # RECEIVING, DELIVERED or ABANDONED
    reason: str  # why it was abandoned
    finished_at: float  # sim s it was delivered or abandoned


@dataclass(frozen=True)
class Delivery:
    """A payload received whole and verified."""

    sender: str
    transfer_id: int
    kind: str
    payload: bytes


def _describes(receiver: Receiver, msg) -> bool:
    return (receiver.kind, receiver.count, receiver.total_bytes, receiver.digest) == (
        msg.kind,
        msg.count,
        msg.total_bytes,
        msg.digest,
    )


def _new_receiver(me: str, msg, t: float) -> Receiver:
    return Receiver(
        me=me,
        peer=msg.sender,
        transfer_id=msg.transfer_id,
        kind=msg.kind,
        count=msg.count,
        total_bytes=msg.total_bytes,
        digest=msg.digest,
        chunks=(None,) * msg.count,
        held=0,
        last_heard=t,
        ack_due=True,
        status=RECEIVING,
        reason="",
        finished_at=0.0,
    )


def _abort_of(receiver: Receiver, reason: str) -> TransferAbort:
    return _abort(receiver.me, receiver.peer, receiver.transfer_id, receiver.digest, True, reason)


def _ack(receiver: Receiver) -> ChunkAck:
    contiguous = (~receiver.held & (receiver.held + 1)).bit_length() - 1  # index of the lowest missing chunk
    rest = (receiver.held >> contiguous) & ((1 << SACK_BITS) - 1)
    return ChunkAck(
        sender=receiver.me,
        addressee=receiver.peer,
        transfer_id=receiver.transfer_id,
        digest=receiver.digest,
        highest_contiguous=contiguous - 1,
        selective=rest.to_bytes((rest.bit_length() + 7) // 8, "little"),
    )


def _finish(receiver: Receiver, status: str, reason: str, t: float) -> Receiver:
    return replace(receiver, chunks=(), status=status, reason=reason, finished_at=t)


def _on_chunk(receiver: Receiver, c: Chunk, t: float) -> tuple[Receiver, tuple, tuple]:
    if receiver.status == ABANDONED:
        return receiver, (_abort_of(receiver, receiver.reason),), ()
    if receiver.status == DELIVERED:
        return replace(receiver, ack_due=True), (), ()
    receiver = replace(receiver, last_heard=t, ack_due=True)
    if (receiver.held >> c.index) & 1 or zlib.crc32(c.data) != c.crc32:
        return receiver, (), ()  # a duplicate, or damaged: it will come again
    chunks = receiver.chunks[: c.index] + (c.data,) + receiver.chunks[c.index + 1 :]
    receiver = replace(receiver, chunks=chunks, held=receiver.held | (1 << c.index))
    if receiver.held != (1 << receiver.count) - 1:
        return receiver, (), ()
    payload = b"".join(chunks)
    if len(payload) != receiver.total_bytes or hashlib.sha256(payload).digest() != receiver.digest:
        reason = "digest mismatch: the assembled payload is not the one announced"
        return _finish(receiver, ABANDONED, reason, t), (_abort_of(receiver, reason),), ()
    return (
        _finish(receiver, DELIVERED, "", t),
        (),
        (Delivery(receiver.peer, receiver.transfer_id, receiver.kind, payload),),
    )


@dataclass(frozen=True)
class Inbound:
    """All of robot ``me``'s incoming transfers, in progress and recently finished."""

    me: str
    transfers: tuple = ()  # Receiver, at most one per (peer, transfer_id)


def _index_of(transfers: tuple, peer: str, transfer_id: int) -> int | None:
    for i, x in enumerate(transfers):
        if (x.peer, x.transfer_id) == (peer, transfer_id):
            return i
    return None


def _addressed_to(me: str, msg) -> None:
    if msg.addressee != me:
        raise ProtocolError("addressee", f"{msg.addressee!r} is not this robot ({me!r})")


def inbound_receive(inbound: Inbound, msg, t: float, params: TransferParams) -> tuple[Inbound, tuple, tuple]:
    """Take a TransferOffer, Chunk or TransferAbort from a peer. Returns the new state,
    messages to send now (aborts; acks wait for the poll) and the Deliveries completed."""
    _addressed_to(inbound.me, msg)
    transfers = inbound.transfers
    k = _index_of(transfers, msg.sender, msg.transfer_id)
    if isinstance(msg, TransferAbort):
        receiver = transfers[k] if k is not None else None
        if (
            msg.by_receiver
            or receiver is None
            or receiver.status != RECEIVING
            or receiver.digest != msg.digest
        ):
            return inbound, (), ()
        receiver = _finish(receiver, ABANDONED, f"{msg.sender} aborted: {msg.reason}", t)
        return replace(inbound, transfers=transfers[:k] + (receiver,) + transfers[k + 1 :]), (), ()
    if not isinstance(msg, (TransferOffer, Chunk)):
        raise ProtocolError("t", f"{type(msg).__name__} is not a transfer message")
    if k is not None and not _describes(transfers[k], msg):
        transfers, k = transfers[:k] + transfers[k + 1 :], None  # the id now names a new transfer
    if k is None:
        refusal = None
        if msg.total_bytes > params.max_payload_bytes:
            refusal = f"{msg.total_bytes} bytes, more than {params.max_payload_bytes} accepted"
        elif msg.count > params.max_chunks:
            refusal = f"{msg.count} chunks, more than {params.max_chunks} accepted"
        elif sum(x.status == RECEIVING for x in transfers) >= params.max_incoming:
            refusal = f"busy: {params.max_incoming} transfers in progress"
        elif (
            sum(x.status == RECEIVING and x.peer == msg.sender for x in transfers)
            >= params.max_incoming_per_peer
        ):
            refusal = f"busy: {params.max_incoming_per_peer} transfers from {msg.sender} in progress"
        if refusal is not None:
            return (
                replace(inbound, transfers=transfers),
                (_abort(inbound.me, msg.sender, msg.transfer_id, msg.digest, True, refusal),),
                (),
            )
        transfers, k = transfers + (_new_receiver(inbound.me, msg, t),), len(transfers)
    receiver = transfers[k]
    if isinstance(msg, Chunk):
        receiver, out, delivered = _on_chunk(receiver, msg, t)
    elif receiver.status == ABANDONED:
        out, delivered = (_abort_of(receiver, receiver.reason),), ()
    else:
        receiver, out, delivered = (
            replace(receiver, ack_due=True, last_heard=max(receiver.last_heard, t)),
            (),
            (),
        )
    return replace(inbound, transfers=transfers[:k] + (receiver,) + transfers[k + 1 :]), out, delivered


def inbound_poll(inbound: Inbound, t: float, params: TransferParams) -> tuple[Inbound, tuple]:
    """Time passes to ``t``: one ack per transfer that heard something, abandon the silent
    ones (with a best-effort abort), forget finished ones after ``linger_s``."""
    kept, out = [], []
    for receiver in inbound.transfers:
        if receiver.status == RECEIVING and t - receiver.last_heard > params.abandon_after_s:
            reason = f"no chunk from {receiver.peer} for {params.abandon_after_s:g} s"
            receiver = _finish(receiver, ABANDONED, reason, t)
            out.append(_abort_of(receiver, reason))
        elif receiver.status != RECEIVING and t - receiver.finished_at > params.linger_s:
            continue
        if receiver.ack_due:
            if receiver.status != ABANDONED:
                out.append(_ack(receiver))
            receiver = replace(receiver, ack_due=False)
        kept.append(receiver)
    return replace(inbound, transfers=tuple(kept)), tuple(out)


# ----------------------------------------------------------------------------- outbound


@dataclass(frozen=True)
class Outbound:
    """All of robot ``me``'s outgoing transfers in progress; ``next_id`` is the next transfer
    id (start it from something unique per process start, e.g. the wall-clock ms, so that a
    restarted robot does not reuse ids: receivers would take them for old transfers)."""

    me: str
    next_id: int = 0
    transfers: tuple = ()  # Sender, in start order


def outbound_start(
    outbound: Outbound, peer: str, kind: str, payload: bytes, t: float, params: TransferParams
) -> tuple[Outbound, int]:
    """Start sending ``payload`` to ``peer``; returns the state and the new transfer id."""
    sender = sender_start(outbound.me, peer, outbound.next_id, kind, payload, t, params)
    return replace(
        outbound, next_id=outbound.next_id + 1, transfers=outbound.transfers + (sender,)
    ), sender.transfer_id


def outbound_receive(outbound: Outbound, msg, t: float, params: TransferParams) -> Outbound:
    """Take a ChunkAck or TransferAbort from a peer (for unknown transfers: ignored)."""
    _addressed_to(outbound.me, msg)
    k = _index_of(outbound.transfers, msg.sender, msg.transfer_id)
    if k is None:
        return outbound
    sender = outbound.transfers[k]
    if isinstance(msg, ChunkAck):
        sender = sender_on_ack(sender, msg, t, params)
    elif isinstance(msg, TransferAbort):
        sender = sender_on_abort(sender, msg)
    else:
        raise ProtocolError("t", f"{type(msg).__name__} is not an answer to a transfer")
    return replace(outbound, transfers=outbound.transfers[:k] + (sender,) + outbound.transfers[k + 1 :])


def outbound_contact(outbound: Outbound, peer: str, t: float, params: TransferParams) -> Outbound:
    """``peer``'s beacon was heard: probe its silent transfers (see ``sender_on_contact``)."""
    return replace(
        outbound,
        transfers=tuple(
            sender_on_contact(sender, t, params) if sender.peer == peer else sender
            for sender in outbound.transfers
        ),
    )


def outbound_cancel(outbound: Outbound, transfer_id: int, reason: str) -> tuple[Outbound, tuple]:
    """Abandon transfer ``transfer_id`` on purpose; the abort goes out now."""
    out, transfers = (), []
    for sender in outbound.transfers:
        if sender.transfer_id == transfer_id:
            sender, out = sender_cancel(sender, reason)
        transfers.append(sender)
    return replace(outbound, transfers=tuple(transfers)), out


def outbound_poll(outbound: Outbound, t: float, params: TransferParams) -> tuple[Outbound, tuple, tuple]:
    """Poll every transfer. Returns the state (finished transfers removed), the messages to
    send and the finished Senders (status DELIVERED or ABANDONED, with the reason)."""
    kept, out, finished = [], [], []
    for sender in outbound.transfers:
        sender, msgs = sender_poll(sender, t, params)
        out.extend(msgs)
        (finished if sender.finished else kept).append(sender)
    return replace(outbound, transfers=tuple(kept)), tuple(out), tuple(finished)
