"""The lossy-radio test harness does what it says: routing, delay, loss, duplication,
reordering, damage and cuts, deterministic for a seed, with counters that add up."""

from dataclasses import dataclass

import pytest

from tests.harness.lossy_radio import LinkSettings, LossyRadio, ticks

NAMES = ("a", "b", "c")


@dataclass(frozen=True)
class Note:
    """A test message: ``addressee`` None is a broadcast."""

    sender: str
    addressee: str | None
    n: int


def run_traffic(radio: LossyRadio, n_ticks: int, sender="a", receiver="b"):
    """One message a tick from ``sender`` to ``receiver``; returns {tick: [n, ...]} of what
    arrived, collected every tick up to ``n_ticks`` + 20."""
    got = {}
    for k in range(n_ticks + 20):
        if k < n_ticks:
            radio.send(sender, [Note(sender, receiver, k)], k)
        arrived = radio.due(receiver, k)
        if arrived:
            got[k] = [m.n for m in arrived]
    return got


def test_a_clean_link_delivers_every_message_after_the_delay_in_order_to_its_addressee():
    radio = LossyRadio(NAMES, 0, delay=3)
    got = run_traffic(radio, 10)
    assert got == {k + 3: [k] for k in range(10)}
    assert radio.due("c", 100) == [] and radio.in_flight == []
    assert radio.counts["sent"] == radio.counts["delivered"] == 10


def test_a_broadcast_reaches_every_other_endpoint_once():
    radio = LossyRadio(NAMES, 0)
    note = Note("b", None, 7)
    radio.send("b", [note], 0)
    assert [radio.due(r, 1) for r in NAMES] == [[note], [], [note]]
    assert radio.sent() == [note] and radio.counts["sent"] == 2  # one message, two copies


def test_the_same_seed_gives_the_same_run_and_another_seed_another():
    def trace(seed):
        radio = LossyRadio(NAMES, seed, loss=0.3, duplicate=0.2, jitter=4)
        return run_traffic(radio, 200), dict(radio.counts)

    assert trace(5) == trace(5)
    assert trace(5) != trace(6)


@pytest.mark.parametrize("loss, duplicate", [(0.3, 0.0), (0.0, 0.4), (0.5, 0.5)])
def test_loss_and_duplication_happen_at_their_rates_and_the_counts_add_up(loss, duplicate):
    radio = LossyRadio(NAMES, 1, loss=loss, duplicate=duplicate, jitter=2)
    got = run_traffic(radio, 4000)
    c = radio.counts
    copies = c["sent"] + c["duplicated"]
    assert copies == c["lost"] + c["delivered"] and radio.in_flight == []
    assert sum(len(v) for v in got.values()) == c["delivered"]
    assert abs(c["duplicated"] / c["sent"] - duplicate) < 0.03
    assert abs(c["lost"] / copies - loss) < 0.03
    assert c == radio.link_counts[("a", "b")] and not radio.link_counts[("b", "a")]


def test_jitter_reorders_within_its_bound():
    radio = LossyRadio(NAMES, 2, delay=2, jitter=5)
    got = run_traffic(radio, 300)
    arrival = {n: k for k, ns in got.items() for n in ns}
    assert sorted(arrival) == list(range(300))
    assert all(2 <= arrival[n] - n <= 7 for n in arrival)
    order = [n for k in sorted(got) for n in got[k]]
    assert order != sorted(order)  # some message overtook another
    assert all(got[k] == sorted(got[k]) for k in got)  # due together: in send order


def test_a_cut_drops_what_is_sent_in_its_window_one_direction_only_until_healed():
    radio = LossyRadio(NAMES, 0)
    radio.cut("a", "b", start=10, end=20)
    radio.cut("a", "c", start=5)  # for good
    for k in range(30):
        radio.send("a", [Note("a", "b", k), Note("a", "c", k)], k)
        radio.send("b", [Note("b", "a", k)], k)
        if k == 12:
            radio.heal("a", "c", at=15)
    got_b = [m.n for m in radio.due("b", 100)]
    got_c = [m.n for m in radio.due("c", 100)]
    assert got_b == [k for k in range(30) if not 10 <= k < 20]
    assert got_c == [k for k in range(30) if not 5 <= k < 15]
    assert [m.n for m in radio.due("a", 100)] == list(range(30))
    assert radio.link_counts[("a", "b")]["cut"] == 10 and radio.counts["cut"] == 20
    assert len(radio.sent(Note, "a")) == 60  # the log keeps what a cut swallowed
    radio.cut()  # every direction
    assert all(radio.is_cut(s, r, 31) for s in NAMES for r in NAMES if s != r)


def test_damage_replaces_only_the_messages_the_damage_function_can_spoil():
    def spoil(message, rng):
        return Note(message.sender, message.addressee, -1) if message.n % 2 == 0 else None

    radio = LossyRadio(NAMES, 3, damage=spoil)
    radio.set_link("a", "b", damage=1.0)
    for k in range(10):
        radio.send("a", [Note("a", "b", k), Note("a", "c", k)], 0)
    assert [m.n for m in radio.due("b", 1)] == [-1 if k % 2 == 0 else k for k in range(10)]
    assert [m.n for m in radio.due("c", 1)] == list(range(10))  # the other link is clean
    assert radio.counts["damaged"] == 5


def test_messages_in_flight_can_be_dropped_duplicated_and_held_back():
    radio = LossyRadio(NAMES, 0, delay=2)
    radio.send("a", [Note("a", "b", k) for k in range(4)], 0)
    assert radio.drop(1).message.n == 1
    radio.duplicate(0, later=3)
    radio.hold(1, 1)  # message 2
    assert [m.n for m in radio.due("b", 2)] == [0, 3]
    assert [m.n for m in radio.due("b", 3)] == [2]
    assert [m.n for m in radio.due("b", 5)] == [0]
    c = radio.counts
    assert (c["dropped"], c["duplicated"], c["held"], c["delivered"]) == (1, 1, 1, 4)


def test_bad_settings_and_unknown_endpoints_are_refused():
    for bad in (dict(loss=1.5), dict(duplicate=-0.1), dict(delay=0), dict(jitter=-1), dict(delay=1.5)):
        with pytest.raises(ValueError, match="LinkSettings"):
            LinkSettings(**bad)
    with pytest.raises(ValueError, match="endpoints"):
        LossyRadio(("a", "a"), 0)
    radio = LossyRadio(NAMES, 0)
    with pytest.raises(ValueError, match="unknown endpoint"):
        radio.cut("a", "z")
    with pytest.raises(ValueError, match="no link"):
        radio.send("a", [Note("a", "z", 0)], 0)
    assert ticks(0.3, 0.05) == 6 and ticks(float("inf"), 0.05) == float("inf")
