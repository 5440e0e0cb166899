"""Chunked transfers over a simulated lossy radio: exactly the payload or nothing."""

import math
from dataclasses import replace

import numpy as np
import pytest

from agent.core.meeting.transfer import (
    ABANDONED,
    DELIVERED,
    RECEIVING,
    Inbound,
    Outbound,
    TransferParams,
    inbound_poll,
    inbound_receive,
    outbound_cancel,
    outbound_contact,
    outbound_poll,
    outbound_receive,
    outbound_start,
    sender_on_ack,
    sender_poll,
    sender_start,
)
from protocol.peer import Beacon, Chunk, ChunkAck, TransferAbort, TransferOffer
from protocol.schema import ProtocolError
from tests.harness.lossy_radio import LossyRadio, ticks

P = TransferParams()
DT = 0.05  # s per simulated tick
BEACON_S = 1.0  # s between beacons


def damage_chunk(message, rng):
    """A chunk with one data byte flipped (its crc no longer matches); None for anything else."""
    if not (isinstance(message, Chunk) and message.data):
        return None
    bad = bytearray(message.data)
    bad[int(rng.integers(len(bad)))] ^= 0x5A
    return replace(message, data=bytes(bad))


def run(
    payload,
    loss=0.0,
    seed=0,
    *,
    dup=0.0,
    max_delay=0.0,
    corrupt=0.0,
    cut=None,
    until=120.0,
    params=P,
    after=None,
):
    """r1 sends ``payload`` to r2 over a ``LossyRadio`` (both directions lose ``loss``,
    duplicate ``dup`` and delay a tick plus up to ``max_delay`` s; r1's chunks are damaged
    with ``corrupt``; ``cut`` = (from, to) s cuts both directions); both poll every tick; r2
    beacons every BEACON_S and each beacon heard is contact for r1. Runs until ``until`` s,
    or until r1 is finished and r2 has forgotten the transfer. ``after(t, out, inb)`` may
    inspect states."""
    radio = LossyRadio(
        ("r1", "r2"), seed, damage=damage_chunk, loss=loss, duplicate=dup, jitter=ticks(max_delay, DT)
    )
    radio.set_link("r1", "r2", damage=corrupt)
    if cut is not None:
        radio.cut(start=ticks(cut[0], DT), end=ticks(cut[1], DT))
    out, inb = Outbound("r1", next_id=100), Inbound("r2")
    out, tid = outbound_start(out, "r2", "map", payload, 0.0, params)
    delivered, finished = [], []
    for step in range(int(until / DT) + 1):
        t = step * DT
        for m in radio.due("r2", step):
            inb, replies, d = inbound_receive(inb, m, t, params)
            radio.send("r2", replies, step)
            delivered += d
        for m in radio.due("r1", step):
            if isinstance(m, Beacon):
                out = outbound_contact(out, "r2", t, params)
            else:
                out = outbound_receive(out, m, t, params)
        if step % ticks(BEACON_S, DT) == 0:
            radio.send("r2", [Beacon("r2", t, "0" * 16, 0)], step)
        out, msgs, fin = outbound_poll(out, t, params)
        radio.send("r1", msgs, step)
        finished += fin
        inb, msgs = inbound_poll(inb, t, params)
        radio.send("r2", msgs, step)
        if after is not None:
            after(t, out, inb)
        if finished and not inb.transfers:
            break
    sent = {r: [(tick * DT, m) for tick, sender, m in radio.log if sender == r] for r in ("r1", "r2")}
    return dict(
        tid=tid,
        delivered=delivered,
        finished=finished,
        out=out,
        inb=inb,
        t=t,
        a_to_b=sent["r1"],
        b_to_a=sent["r2"],
    )


def chunk_sends(result, lo=-np.inf, hi=np.inf):
    return [m.index for t, m in result["a_to_b"] if isinstance(m, Chunk) and lo <= t < hi]


def silent_budget(duration):
    """Chunks a sender may send into a dead link for ``duration`` s: the window in flight, the
    halving windows of the timeout rounds (their sum is below a window), then one per max_rto_s."""
    return 2 * P.window + duration / P.max_rto_s + 1


def payload_of(n, seed=1):
    return np.random.default_rng(seed).integers(0, 256, n, dtype=np.uint8).tobytes()


@pytest.mark.parametrize("loss", [0.0, 0.3, 0.6])
def test_lossy_reordering_duplicating_radio_delivers_exactly_the_payload_once(loss):
    payload = payload_of(100_000)  # 13 chunks
    count = -(-len(payload) // P.chunk_bytes)
    for seed in range(8):
        r = run(payload, loss, seed, dup=0.2, max_delay=0.3)
        assert len(r["delivered"]) == 1, (seed, r["finished"])
        d = r["delivered"][0]
        assert (d.payload, d.sender, d.kind, d.transfer_id) == (payload, "r1", "map", r["tid"])
        assert [s.status for s in r["finished"]] == [DELIVERED]
        sends = len(chunk_sends(r))
        # every chunk at least once; retransmissions bounded by the loss (acks lost too)
        assert count <= sends <= count / (1 - loss) ** 2 * 2 + P.window, (seed, sends)
    if loss == 0.0:  # a clean, prompt radio: no retransmission at all
        assert len(chunk_sends(run(payload))) == count


def test_many_seeds_never_deliver_anything_but_the_payload():
    payload = payload_of(30_000, seed=5)
    outcomes = set()
    for seed in range(40):
        r = run(
            payload,
            0.6,
            seed,
            dup=0.3,
            max_delay=0.5,
            until=40.0,
            params=replace(P, abandon_after_s=5.0, linger_s=10.0),
        )
        assert all(d.payload == payload for d in r["delivered"]) and len(r["delivered"]) <= 1
        s = r["finished"][0] if r["finished"] else None
        if s is not None and s.status == DELIVERED:
            assert len(r["delivered"]) == 1  # the sender only says delivered when it was
        outcomes.add(len(r["delivered"]))
    assert 1 in outcomes


def test_cut_link_resumes_where_it_was():
    payload = payload_of(1_000_000)  # 123 chunks, about a second at this rate
    count = -(-len(payload) // P.chunk_bytes)
    cut_from, cut_to = 0.3, 20.3  # shorter than abandon_after_s
    seen = {}

    def after(t, out, inb):
        for x in inb.transfers:
            if abs(t - cut_from) < DT / 2 or abs(t - (cut_to - DT)) < DT / 2:
                seen[round(t, 2)] = (x.status, x.held)

    r = run(payload, 0.0, 0, cut=(cut_from, cut_to), after=after)
    assert len(r["delivered"]) == 1 and r["delivered"][0].payload == payload
    assert [s.status for s in r["finished"]] == [DELIVERED]
    (s0, held0), (s1, held1) = seen[round(cut_from, 2)], seen[round(cut_to - DT, 2)]
    assert s0 == s1 == RECEIVING and held0 == held1  # the receiver kept its chunks
    n_held = bin(held0).count("1")
    assert 0 < n_held < count  # the cut came mid-way
    during = chunk_sends(r, cut_from, cut_to)
    assert len(during) <= silent_budget(cut_to - cut_from)
    resent_after = chunk_sends(r, cut_to)
    held_before = {i for i in range(count) if held0 >> i & 1}
    assert len(set(resent_after) & held_before) <= 1  # resumed, not restarted
    assert set(resent_after) | held_before == set(range(count))
    probes = [m for t, m in r["a_to_b"] if isinstance(m, TransferOffer) and t >= cut_to]
    assert 1 <= len(probes) <= 2


def test_cut_for_good_abandons_cleanly_on_both_sides():
    payload = payload_of(1_000_000)
    cut_from = 0.3
    states = []
    r = run(
        payload,
        0.0,
        0,
        cut=(cut_from, math.inf),
        until=200.0,
        after=lambda t, out, inb: states.append((t, inb.transfers)),
    )
    assert r["delivered"] == []
    (s,) = r["finished"]
    assert s.status == ABANDONED and "no answer" in s.reason
    assert cut_from + P.abandon_after_s - 1 <= r["t"] <= cut_from + P.abandon_after_s + P.linger_s + 1
    assert r["out"].transfers == () and r["inb"].transfers == ()  # both forgot
    rx_abandoned = [t for t, xs in states if xs and xs[0].status == ABANDONED]
    assert rx_abandoned and rx_abandoned[0] <= cut_from + P.abandon_after_s + 2 * DT
    assert all(x.chunks == () for t, xs in states if t >= rx_abandoned[0] for x in xs)
    assert len(chunk_sends(r, cut_from)) <= silent_budget(P.abandon_after_s)
    aborts = [m for t, m in r["a_to_b"] + r["b_to_a"] if isinstance(m, TransferAbort)]
    assert {m.by_receiver for m in aborts} == {True, False} and len(aborts) == 2


def test_damaged_chunks_are_dropped_and_sent_again():
    payload = payload_of(200_000, seed=3)
    for seed in range(4):
        r = run(payload, 0.3, seed, corrupt=0.3)
        assert len(r["delivered"]) == 1 and r["delivered"][0].payload == payload


def test_digest_mismatch_is_not_delivered_and_a_retry_is():
    params = P
    good = payload_of(40_000, seed=4)
    liar = replace(sender_start("r1", "r2", 7, "map", good, 0.0, params), payload=payload_of(40_000, seed=9))
    inb = Inbound("r2")
    liar, msgs = sender_poll(liar, 0.0, params)
    replies, delivered = [], []
    for m in msgs:
        inb, rep, d = inbound_receive(inb, m, 0.05, params)
        replies += rep
        delivered += d
    assert delivered == []
    (abort,) = replies
    assert isinstance(abort, TransferAbort) and abort.by_receiver and "digest mismatch" in abort.reason
    out = Outbound("r1", 7, (liar,))
    out = outbound_receive(out, abort, 0.1, params)
    out, _, finished = outbound_poll(out, 0.1, params)
    assert finished[0].status == ABANDONED and "digest mismatch" in finished[0].reason
    # late duplicates of the bad transfer get the abort again, never a delivery
    inb, rep, d = inbound_receive(inb, msgs[1], 0.2, params)
    assert d == () and isinstance(rep[0], TransferAbort)
    # a fresh transfer of the true payload goes through
    r = run(good, 0.3, 1)
    assert [d.payload for d in r["delivered"]] == [good]


def test_replayed_chunks_after_delivery_are_acked_not_delivered_again():
    payload = payload_of(50_000)
    s = sender_start("r1", "r2", 1, "map", payload, 0.0, P)
    s, msgs = sender_poll(s, 0.0, P)
    inb, delivered = Inbound("r2"), []
    for rnd in range(3):  # the whole transfer, three times over
        for m in msgs:
            inb, rep, d = inbound_receive(inb, m, 0.1 * rnd, P)
            assert rep == ()
            delivered += d
    assert [d.payload for d in delivered] == [payload]
    inb, acks = inbound_poll(inb, 0.3, P)
    (ack,) = acks
    s = sender_on_ack(s, ack, 0.35, P)
    assert s.status == DELIVERED
    inb, _ = inbound_poll(inb, 0.3 + P.linger_s + 1.0, P)
    assert inb.transfers == ()


def test_selective_ack_reports_exactly_the_chunks_held():
    rng = np.random.default_rng(7)
    payload = payload_of(P.chunk_bytes * 40 - 100)
    for _ in range(30):
        s = sender_start("r1", "r2", 3, "map", payload, 0.0, replace(P, window=64))
        s, msgs = sender_poll(s, 0.0, replace(P, window=64))
        chunks = [m for m in msgs if isinstance(m, Chunk)]
        keep = rng.random(len(chunks)) < 0.5
        keep[-1] = False  # never complete
        inb = Inbound("r2")
        for m, k in zip(chunks, keep, strict=True):
            if k:
                inb, _, _ = inbound_receive(inb, m, 0.05, P)
        inb, acks = inbound_poll(inb, 0.1, P)
        if not keep.any():
            assert acks == ()
            continue
        s = sender_on_ack(s, acks[0], 0.1, P)
        assert s.acked == sum(1 << i for i in np.flatnonzero(keep))


def test_ack_for_chunks_beyond_the_transfer_is_a_protocol_error():
    s = sender_start("r1", "r2", 3, "map", b"x" * 100, 0.0, P)
    with pytest.raises(ProtocolError, match="selective"):
        sender_on_ack(s, ChunkAck("r2", "r1", 3, s.digest, -1, b"\x02"), 0.1, P)
    with pytest.raises(ProtocolError, match="highest_contiguous"):
        sender_on_ack(s, ChunkAck("r2", "r1", 3, s.digest, 1, b""), 0.1, P)
    other = sender_on_ack(s, ChunkAck("r2", "r1", 3, b"\x00" * 32, 0, b""), 0.1, P)
    assert other == s  # another transfer's ack: ignored


def test_refusals_abandon_the_sender_with_the_reason():
    r = run(payload_of(50_000), params=replace(P, max_payload_bytes=10_000), until=5.0)
    assert r["delivered"] == [] and "more than 10000" in r["finished"][0].reason
    params = replace(P, max_incoming=1)
    inb = Inbound("r2")
    first = sender_start("r1", "r2", 1, "map", b"a" * 20000, 0.0, params)
    second = sender_start("r3", "r2", 1, "map", b"b" * 20000, 0.0, params)
    _, m1 = sender_poll(first, 0.0, params)
    _, m2 = sender_poll(second, 0.0, params)
    inb, rep, _ = inbound_receive(inb, m1[0], 0.0, params)
    assert rep == ()
    inb, rep, _ = inbound_receive(inb, m2[0], 0.0, params)
    assert isinstance(rep[0], TransferAbort) and "busy" in rep[0].reason
    assert [x.peer for x in inb.transfers] == ["r1"]


def test_a_reused_id_with_another_digest_is_a_new_transfer():
    old = sender_start("r1", "r2", 1, "map", payload_of(30_000, 1), 0.0, P)
    new = sender_start("r1", "r2", 1, "map", payload_of(30_000, 2), 0.0, P)  # restarted robot
    _, m_old = sender_poll(old, 0.0, P)
    _, m_new = sender_poll(new, 0.0, P)
    inb, delivered = Inbound("r2"), []
    for m in m_old[:2] + m_new:
        inb, _, d = inbound_receive(inb, m, 0.1, P)
        delivered += d
    assert [d.payload for d in delivered] == [new.payload]


def test_cancel_aborts_and_the_receiver_drops_its_chunks():
    out = Outbound("r1")
    out, tid = outbound_start(out, "r2", "map", payload_of(60_000), 0.0, P)
    out, msgs, _ = outbound_poll(out, 0.0, P)
    inb = Inbound("r2")
    for m in msgs[:3]:
        inb, _, _ = inbound_receive(inb, m, 0.05, P)
    out, (abort,) = outbound_cancel(out, tid, "a newer map")
    assert not abort.by_receiver
    inb, _, d = inbound_receive(inb, abort, 0.1, P)
    assert d == () and inb.transfers[0].status == ABANDONED and inb.transfers[0].chunks == ()
    for m in msgs[3:]:  # the rest arrives late: answered with aborts only
        inb, rep, d = inbound_receive(inb, m, 0.2, P)
        assert d == () and all(isinstance(x, TransferAbort) for x in rep)
    out, _, finished = outbound_poll(out, 0.2, P)
    assert finished[0].status == ABANDONED and out.transfers == ()


def test_empty_payload_is_one_empty_chunk():
    r = run(b"", 0.3, 2)
    assert [d.payload for d in r["delivered"]] == [b""]


def test_messages_to_another_robot_and_bad_params_are_rejected():
    s = sender_start("r1", "r2", 1, "map", b"abc", 0.0, P)
    _, msgs = sender_poll(s, 0.0, P)
    with pytest.raises(ProtocolError, match="addressee"):
        inbound_receive(Inbound("r3"), msgs[1], 0.0, P)
    with pytest.raises(ValueError, match="linger_s"):
        TransferParams(linger_s=1.0)
    with pytest.raises(ValueError, match="chunk_bytes"):
        TransferParams(chunk_bytes=10**6)
    with pytest.raises(ValueError, match="itself"):
        sender_start("r1", "r1", 1, "map", b"", 0.0, P)
    with pytest.raises(ValueError, match="payload must be bytes"):
        sender_start("r1", "r2", 1, "map", "text", 0.0, P)


def test_one_peer_cannot_take_every_incoming_slot():
    params = TransferParams()
    inbound = Inbound("r2")
    out = ()
    for transfer_id in range(params.max_incoming_per_peer + 1):
        offer = TransferOffer("r1", "r2", transfer_id, "map", 2, 10_000, bytes([transfer_id]) * 32)
        inbound, out, _ = inbound_receive(inbound, offer, 0.0, params)
    assert len(inbound.transfers) == params.max_incoming_per_peer
    assert isinstance(out[0], TransferAbort) and "from r1" in out[0].reason
    offer = TransferOffer("r3", "r2", 0, "map", 2, 10_000, bytes(32))
    inbound, out, _ = inbound_receive(inbound, offer, 0.0, params)
    assert out == () and len(inbound.transfers) == params.max_incoming_per_peer + 1


def test_an_abort_from_anyone_but_the_transfers_peer_changes_nothing():
    params = TransferParams()
    outbound, transfer_id = outbound_start(Outbound("r1"), "r2", "map", b"x" * 20_000, 0.0, params)
    outbound, msgs, _ = outbound_poll(outbound, 0.0, params)
    digest = msgs[0].digest
    spoofed = TransferAbort("r3", "r1", transfer_id, digest, True, "spoofed")
    assert outbound_receive(outbound, spoofed, 0.1, params) == outbound
    inbound = Inbound("r2")
    for m in msgs[:2]:
        inbound, _, _ = inbound_receive(inbound, m, 0.0, params)
    spoofed = TransferAbort("r3", "r2", transfer_id, digest, False, "spoofed")
    assert inbound_receive(inbound, spoofed, 0.1, params)[0] == inbound
    honest = TransferAbort("r2", "r1", transfer_id, digest, True, "gave up")
    assert outbound_receive(outbound, honest, 0.1, params).transfers[0].status == "abandoned"
