"""The hostile campaign's messages (``bench hostile``): a function of (seed, draw) alone, every
message type of the protocol and every attack among them, and the forbidden ones exactly
those off the attacker's own keys."""

import msgpack

from orchestrator.bench.hostile_messages import ATTACKS, Campaign, draw, shots
from protocol import codec

CAMPAIGN = Campaign("t1", "r4", ("r1", "r2", "r3"), 7)


def _type(payload: bytes) -> str | None:
    try:
        envelope = msgpack.unpackb(payload, raw=False)
    except Exception:  # random bytes: msgpack raises several types
        return None
    return envelope.get("t") if isinstance(envelope, dict) else None


def test_a_draw_depends_on_the_seed_and_its_index_only():
    later = [s.payload for s in draw(CAMPAIGN, 500)]
    assert [s.payload for s in draw(CAMPAIGN, 500)] == later
    assert list(shots(CAMPAIGN, 300)) == list(shots(CAMPAIGN, 1000))[:300]
    other = Campaign("t1", "r4", ("r1", "r2", "r3"), 8)
    assert [s.payload for s in shots(other, 50)] != [s.payload for s in shots(CAMPAIGN, 50)]


def test_every_message_type_and_every_attack_is_in_a_short_campaign():
    campaign = list(shots(CAMPAIGN, 5000))
    assert {s.attack for s in campaign} == set(ATTACKS)
    types = {_type(s.payload) for s in campaign if s.attack == "schema"}
    assert set(codec.TYPES) - {"RadioFrame"} <= types  # a RadioFrame of the schema is random bytes


def test_the_forbidden_puts_are_exactly_those_off_the_attacker_s_keys():
    own = (f"{CAMPAIGN.keys.prefix}/robot/r4/", f"{CAMPAIGN.keys.prefix}/peer/r4/")
    for s in shots(CAMPAIGN, 3000):
        assert s.forbidden != s.key.startswith(own), s
        assert s.tick_ahead is None or s.key.startswith(own[1])
