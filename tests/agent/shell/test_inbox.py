"""The agent's inbox holds queued payloads up to a byte budget; the rest is counted, never kept."""

from types import SimpleNamespace

from agent.shell.node import Inbox
from protocol import codec


def _sample(key: str, payload: bytes):
    return SimpleNamespace(key_expr=key, payload=SimpleNamespace(to_bytes=lambda: payload))


def test_queued_payloads_beyond_the_byte_budget_are_dropped_and_counted():
    inbox = Inbox(max_bytes=10_000)
    on_radio = inbox.callback("radio")
    for i in range(5):
        on_radio(_sample(f"k{i}", bytes(3000)))
    _, queued = inbox.wait(0.0)
    assert [key for key, _ in queued["radio"]] == ["k0", "k1", "k2"]
    assert sum(inbox.take_drops().values()) == 2 and not inbox.take_drops()
    on_radio(_sample("k5", bytes(3000)))  # drained: room again
    assert [key for key, _ in inbox.wait(0.0)[1]["radio"]] == ["k5"]


def test_a_payload_larger_than_the_codec_decodes_is_dropped_whatever_its_kind():
    inbox = Inbox(max_bytes=10**9)
    inbox.callback("scan")(_sample("scan", bytes(codec.MAX_PAYLOAD_BYTES + 1)))
    assert inbox.wait(0.0) == ({}, {})
    (why,) = inbox.take_drops()
    assert why.startswith("scan payload of")
