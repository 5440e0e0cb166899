"""The agents' radio over real zenoh sessions on loopback: frames, counts, the gate, order."""

import time
import uuid

import numpy as np
import pytest

from agent.core.meeting.radio_gate import RadioGate, RadioParams
from agent.params import NodeParams
from agent.shell.node import Inbox
from agent.shell.peer_radio import PeerRadio
from protocol import codec
from protocol.keys import Keys
from protocol.messages import InFlight, LinkEntry, LinkRow, RadioFrame
from protocol.net import locators, open_session
from protocol.peer import Beacon, TransferAbort

pytestmark = pytest.mark.integration


def _row(seq, loss, in_flight=()):
    return LinkRow("r2", seq, 0.1 * seq, (LinkEntry("r1", 3.0, 0, loss),), in_flight)


def _receive(radio, inbox, row, timeout_s=10.0):
    radio.begin_tick(0, row.seq)
    deadline = time.monotonic() + timeout_s
    while radio.missing(row) and time.monotonic() < deadline:
        radio.file(inbox.wait_queued(0.1).get("radio", ()))
    return radio.take(row, row.stamp)


@pytest.fixture
def pair():
    keys = Keys(uuid.uuid4().hex[:12])
    a = open_session(listen=["tcp/127.0.0.1:0"])
    b = open_session(listen=[], connect=[locators(a)[0]])
    inboxes = (Inbox(NodeParams().inbox_bytes), Inbox(NodeParams().inbox_bytes))
    gate = RadioGate(RadioParams(max_row_age_s=1.0))
    radios = [
        PeerRadio(rid, keys, s, ib, gate, np.random.default_rng(7), NodeParams())
        for rid, s, ib in (("r1", a, inboxes[0]), ("r2", b, inboxes[1]))
    ]
    time.sleep(0.5)  # let the declarations reach the other session
    yield keys, (a, b), radios, inboxes
    for r in radios:
        r.close()
    b.close()
    a.close()


def _send_tick(radio, tick, n):
    radio.begin_tick(0, tick)
    for i in range(n):
        radio.send(
            Beacon("r1", 0.1 * tick, "ab", i)
            if i % 2
            else TransferAbort("r1", "r2", i, b"\x00" * 32, False, "test")
        )
    sent, broadcasts = radio.sent_counts()
    return sum(s.frames for s in sent) + broadcasts


def test_frames_arrive_counted_in_order_and_through_the_gate(pair):
    keys, sessions, (r1, r2), (_, inbox2) = pair
    n = _send_tick(r1, 4, 200)
    assert n == 200 and r1.sent_counts()[1] == 100
    heard = _receive(r2, inbox2, _row(5, 0.0, (InFlight("r1", n),)))
    assert len(heard) == 200
    assert [getattr(m, "map_version", getattr(m, "transfer_id", None)) for m in heard] == list(range(200))
    # 30 % loss: about 30 % dropped, decided by the receiver's seeded generator
    n = _send_tick(r1, 5, 400)
    heard = _receive(r2, inbox2, _row(6, 0.3, (InFlight("r1", n),)))
    assert 0.2 < 1 - len(heard) / 400 < 0.4
    assert r2.frames_lost == 400 - len(heard)
    # out of range: nothing heard
    n = _send_tick(r1, 6, 20)
    assert _receive(r2, inbox2, _row(7, 1.0, (InFlight("r1", n),))) == []


def test_a_spoofed_or_broken_frame_is_counted_and_dropped(pair):
    keys, (a, b), (r1, r2), (_, inbox2) = pair
    spoof = a.declare_publisher(keys.peer_to("r3", "r2"))  # claims to come from r3 ...
    spoof.put(codec.encode(RadioFrame("r1", 1, 0, codec.encode(Beacon("r1", 0.1, "ab", 1)))))
    bad = a.declare_publisher(keys.peer_to("r1", "r2"))
    bad.put(b"\x00not a frame")
    bad.put(codec.encode(RadioFrame("r1", 1, 1, b"\x01garbage")))
    deadline = time.monotonic() + 10
    # Two publishers: the three puts may arrive in any order, so wait for all of them.
    while (r2.bad_frames < 2 or not r2.pending) and time.monotonic() < deadline:
        r2.file(inbox2.wait_queued(0.1).get("radio", ()))
    assert r2.bad_frames == 2  # the spoofed key and the non-frame
    r2.begin_tick(0, 2)
    assert r2.take(_row(2, 0.0), 0.2) == []
    assert r2.bad_frames == 3  # the frame whose payload is garbage
    spoof.undeclare()
    bad.undeclare()


def test_frames_a_faster_peer_sent_on_the_current_tick_wait(pair):
    keys, sessions, (r1, r2), (_, inbox2) = pair
    early = _send_tick(r1, 5, 3)
    ahead = _send_tick(r1, 6, 2)  # r1 already acted on tick 6
    deadline = time.monotonic() + 10
    while len(r2.pending) < early + ahead and time.monotonic() < deadline:
        r2.file(inbox2.wait_queued(0.1).get("radio", ()))
    r2.begin_tick(0, 6)
    assert len(r2.take(_row(6, 0.0), 0.6)) == early
    assert sorted(f.tick for f in r2.pending) == [6, 6]
    r2.begin_tick(0, 7)
    assert len(r2.take(_row(7, 0.0), 0.7)) == ahead and r2.pending == []


def test_a_new_process_takes_none_of_the_frames_sent_before_its_first_tick(pair):
    keys, sessions, (r1, r2), (_, inbox2) = pair
    before = _send_tick(r1, 5, 3)  # sent while r2 was coming up: it may or may not have them
    now = _send_tick(r1, 6, 2)
    deadline = time.monotonic() + 10
    while len(r2.pending) < before + now and time.monotonic() < deadline:
        r2.file(inbox2.wait_queued(0.1).get("radio", ()))
    r2.begin_tick(0, 6)
    r2.drop_sent_before(6)
    assert r2.take(_row(6, 0.0), 0.6) == [] and r2.frames_stale == before
    r2.begin_tick(0, 7)
    assert len(r2.take(_row(7, 0.0), 0.7)) == now


def test_frames_of_a_restarted_world_wait_for_it_and_those_of_the_old_one_are_dropped(pair):
    keys, sessions, (r1, r2), (_, inbox2) = pair
    old, new = 11, 22
    r2.begin_tick(old, 40)
    r1.begin_tick(old, 41)  # r1 still in the old world, one tick ahead
    r1.send(TransferAbort("r1", "r2", 1, b"\x00" * 32, False, "old"))
    r1.begin_tick(new, 1)  # r1 already in the new world
    r1.send(TransferAbort("r1", "r2", 2, b"\x00" * 32, False, "new"))
    deadline = time.monotonic() + 10
    while len(r2.pending) < 2 and time.monotonic() < deadline:
        r2.file(inbox2.wait_queued(0.1).get("radio", ()))
    r2.begin_tick(old, 41)
    assert r2.take(None, 4.1) == [] and len(r2.pending) == 2  # neither is due in the old world
    r2.begin_tick(new, 2, retired=(old,))
    heard = r2.take(LinkRow("r2", 2, 0.2, (LinkEntry("r1", 3.0, 0, 0.0),), (), new), 0.2)
    assert [m.reason for m in heard] == ["new"] and r2.frames_stale == 1 and r2.pending == []
    # a frame of the retired world that arrives late is stale too, and one far ahead is bad
    late = sessions[0].declare_publisher(keys.peer_to("r1", "r2"))
    late.put(codec.encode(RadioFrame("r1", 42, 0, codec.encode(Beacon("r1", 4.2, "ab", 1)), old)))
    late.put(codec.encode(RadioFrame("r1", 2 + 10**6, 1, codec.encode(Beacon("r1", 0.2, "ab", 1)), new)))
    deadline = time.monotonic() + 10
    while r2.frames_stale + r2.bad_frames < 3 and time.monotonic() < deadline:
        r2.file(inbox2.wait_queued(0.1).get("radio", ()))
    assert r2.frames_stale == 2 and r2.bad_frames == 1 and r2.pending == []
    late.undeclare()
