"""Versioned msgpack codec with strict validation.

Wire format: a msgpack map ``{"v": VERSION, "t": type name, "d": {field: value}}``. Decoding
checks the version, the type, every field's presence, type, shape, dtype and finiteness, and
the payload size; anything wrong raises ``ProtocolError`` naming the field. Receivers count
and log these and carry on.
"""

from __future__ import annotations

import msgpack

from protocol.messages import MESSAGE_TYPES
from protocol.peer import PEER_MESSAGE_TYPES
from protocol.schema import ProtocolError, decode_fields, encode_fields, wire_bounds

VERSION = 5  # 2: MergePropose carries ttl_s, not a deadline on the sender's clock; 3: GoalClaim a pose;
# 4: SharedMap its node poses; 5: SharedMap its anchor corrections
MAX_PAYLOAD_BYTES = 16 * 1024 * 1024
TYPES: dict[str, type] = {**MESSAGE_TYPES, **PEER_MESSAGE_TYPES}
ENVELOPE_KEYS = ("v", "t", "d")
# What msgpack may build of a payload before the specs look: no more than a valid message holds
BOUNDS = wire_bounds(TYPES.values(), MAX_PAYLOAD_BYTES, len(ENVELOPE_KEYS))


class _ContainerBudget:
    """Counts the arrays and maps msgpack builds; past ``BOUNDS.max_containers`` the decode
    stops (a payload of nested empty arrays would otherwise cost ~70 bytes per byte)."""

    def __init__(self):
        self.left = BOUNDS.max_containers

    def __call__(self, container):
        self.left -= 1
        if self.left < 0:
            raise ValueError(f"more than {BOUNDS.max_containers} arrays and maps")
        return container


def encode(msg) -> bytes:
    """Serialize a message dataclass to bytes (validating it by a decode round in tests)."""
    name = type(msg).__name__
    if name not in TYPES:
        raise ProtocolError("t", f"{name} is not a protocol message")
    return msgpack.packb({"v": VERSION, "t": name, "d": encode_fields(msg)}, use_bin_type=True)


def decode(payload: bytes, expect: type | None = None):
    """Parse and validate ``payload``; ``expect`` restricts the accepted message type."""
    cls, fields = _unpacked(payload, expect)
    return decode_fields(cls, fields, "")


def raw_fields(payload: bytes, expect: type) -> dict:
    """The fields of a ``payload`` of type ``expect`` as msgpack gives them, within the
    codec's bounds but before any spec looks (so before an array is decompressed): for a
    check that must come before the cost of a full ``decode``. ProtocolError on a bad
    envelope; the fields themselves are unchecked (a map, else ``decode`` says what is wrong)."""
    fields = _unpacked(payload, expect)[1]
    return fields if isinstance(fields, dict) else {}


def _unpacked(payload: bytes, expect: type | None) -> tuple[type, object]:
    """(the message type, its unpacked fields) of ``payload``."""
    if not isinstance(payload, (bytes, bytearray, memoryview)):
        raise ProtocolError("payload", f"expected bytes, got {type(payload).__name__}")
    if len(payload) > MAX_PAYLOAD_BYTES:
        raise ProtocolError("payload", f"{len(payload)} bytes, more than {MAX_PAYLOAD_BYTES}")
    try:
        budget = _ContainerBudget()
        env = msgpack.unpackb(
            payload,
            raw=False,
            strict_map_key=True,
            use_list=True,
            list_hook=budget,
            object_hook=budget,
            max_str_len=BOUNDS.max_str_len,
            max_bin_len=BOUNDS.max_bin_len,
            max_array_len=BOUNDS.max_array_len,
            max_map_len=BOUNDS.max_map_len,
            max_ext_len=0,
        )
    except Exception as e:  # msgpack raises several unrelated types on garbage
        raise ProtocolError("payload", f"not valid msgpack ({type(e).__name__}: {e})") from None
    if not isinstance(env, dict) or set(env) != set(ENVELOPE_KEYS):
        raise ProtocolError("envelope", "expected a map with keys v, t, d")
    if env["v"] != VERSION:
        raise ProtocolError("v", f"a peer of protocol version {env['v']!r}, this is version {VERSION}")
    cls = TYPES.get(env["t"]) if isinstance(env["t"], str) else None
    if cls is None:
        raise ProtocolError("t", f"unknown message type {env['t']!r}")
    if expect is not None and cls is not expect:
        raise ProtocolError("t", f"got {cls.__name__}, expected {expect.__name__}")
    return cls, env["d"]
