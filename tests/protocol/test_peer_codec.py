"""Peer messages on the wire: round trip and rejection for every type, through the same
envelope as protocol.codec with a registry of the peer types."""

import hashlib
import zlib

import msgpack
import numpy as np
import pytest

from protocol import codec
from protocol.peer import (
    MAX_CHUNK_BYTES,
    MAX_SACK_BYTES,
    MAX_WIRE_EDGES,
    PEER_MESSAGE_TYPES,
    AnchorCorrection,
    Beacon,
    BucketDigest,
    BundleScan,
    Chunk,
    ChunkAck,
    ClusterSync,
    Edge,
    Evidence,
    ExchangeBundle,
    GoalClaim,
    MapVersionEntry,
    MergeCommit,
    MergePropose,
    MergeVerdict,
    ScanProbe,
    SharedMap,
    SyncSummary,
    TransferAbort,
    TransferOffer,
    Veto,
)
from protocol.schema import ProtocolError, decode_fields, encode_fields
from tests.protocol.test_codec import _equal

DIGEST = hashlib.sha256(b"payload").digest()
EV = Evidence(0.991, 0.42, 1234, "clustered")
EDGE = Edge("r1", "r2", (1.5, -0.25, 0.3), EV, 12.5, ("r1", "r2"))

EXAMPLES = {
    "Beacon": Beacon("r1", 3.0, "0123456789abcdef", 7),
    "TransferOffer": TransferOffer("r1", "r2", 5, "map", 3, 20000, DIGEST),
    "Chunk": Chunk("r1", "r2", 5, "map", 2, 3, 20000, DIGEST, 0xDEADBEEF, b"\x01" * 3616),
    "ChunkAck": ChunkAck("r2", "r1", 5, DIGEST, 0, b"\x02"),
    "TransferAbort": TransferAbort("r2", "r1", 5, DIGEST, True, "digest mismatch"),
    "MergePropose": MergePropose("r1", "r2", 9, "r1", "r2", (1.5, -0.25, 0.3), EV, 10.0, 30.0),
    "MergeVerdict": MergeVerdict("r2", "r1", 9, True, "omega 0.99 >= 0.98", EV, 11.0, "0123456789abcdef"),
    "MergeCommit": MergeCommit("r1", "r2", 9, EDGE),
    "ClusterSync": ClusterSync(
        "r1",
        "r2",
        4.0,
        (EDGE,),
        (MapVersionEntry("r1", 3, "ab12"),),
        (Veto("0123456789abcdef", "r1", 7, EV, 9.0),),
    ),
    "SyncSummary": SyncSummary(
        "r1",
        "r2",
        4.0,
        (BucketDigest(3, "00ff00ff00ff00ff"), BucketDigest(40, "0123456789abcdef")),
        "abcdef0123456789",
    ),
    "ExchangeBundle": ExchangeBundle(
        "r1",
        "r2",
        20.0,
        12,
        0.05,
        (-2.0, -3.0),
        np.array([[-1, 0], [100, 0]], np.int8),
        (
            BundleScan(19.8, -1.57, 0.0175, 10.0, np.full(181, 3.0, np.float32), (0.1, 0.2, 0.3), True, 0.4),
            BundleScan(20.0, -1.57, 0.0175, 10.0, np.full(181, 2.0, np.float32), (0.2, 0.2, 0.3), False, 0.0),
        ),
        (EDGE,),
        (MapVersionEntry("r1", 12, "ab12"),),
    ),
    "ScanProbe": ScanProbe(
        "r2",
        "r1",
        20.0,
        12,
        (BundleScan(20.0, -1.57, 0.0175, 10.0, np.full(181, 2.0, np.float32), (0.2, 0.2, 0.3), True, 0.1),),
    ),
    "SharedMap": SharedMap(
        "r1",
        "r2",
        25.0,
        13,
        0.05,
        (-2.0, -3.0),
        np.array([[-1, 0], [100, 0]], np.int8),
        node_poses=np.array([[0.0, 0.0, 0.0], [0.2, -0.1, 0.05]]),
        corrections=(AnchorCorrection("0123456789abcdef", (0.1, -0.05, 0.01)),),
    ),
    "GoalClaim": GoalClaim(
        "r1", "r2", 26.0, True, (4.0, -1.5), (1.0, 2.0, 0.5), True, 25.9, 3.2, -0.4, (0.9, 2.0, 0.5)
    ),
}


def encode(msg) -> bytes:
    """protocol.codec.encode's envelope, with the peer registry."""
    return msgpack.packb(
        {"v": codec.VERSION, "t": type(msg).__name__, "d": encode_fields(msg)}, use_bin_type=True
    )


def decode(payload: bytes):
    env = msgpack.unpackb(payload, raw=False)
    cls = PEER_MESSAGE_TYPES.get(env["t"])
    if cls is None:
        raise ProtocolError("t", f"unknown message type {env['t']!r}")
    return decode_fields(cls, env["d"], "")


def _fields(name) -> dict:
    return msgpack.unpackb(encode(EXAMPLES[name]), raw=False)["d"]


def _decode_fields(name, d):
    return decode(msgpack.packb({"v": codec.VERSION, "t": name, "d": d}, use_bin_type=True))


def test_every_peer_type_has_an_example_and_no_name_clash():
    assert set(EXAMPLES) == set(PEER_MESSAGE_TYPES)
    assert not set(PEER_MESSAGE_TYPES) & set(codec.MESSAGE_TYPES)


@pytest.mark.parametrize("name", sorted(EXAMPLES))
def test_round_trip(name):
    msg = EXAMPLES[name]
    back = decode(encode(msg))
    _equal(back, msg)


@pytest.mark.parametrize("name", sorted(EXAMPLES))
def test_rejects_unknown_and_missing_fields(name):
    d = _fields(name)
    d["bogus"] = 1
    with pytest.raises(ProtocolError, match="bogus"):
        _decode_fields(name, d)
    for field in _fields(name):
        d = _fields(name)
        del d[field]
        with pytest.raises(ProtocolError, match=f"'{field}': missing"):
            _decode_fields(name, d)


@pytest.mark.parametrize("name", sorted(EXAMPLES))
def test_rejects_wrong_type_in_every_field(name):
    for field, value in _fields(name).items():
        d = _fields(name)
        d[field] = [1, 2] if not isinstance(value, list) else "text"
        with pytest.raises(ProtocolError) as e:
            _decode_fields(name, d)
        assert e.value.field.startswith(field), (field, str(e.value))


@pytest.mark.parametrize("name", sorted(n for n in EXAMPLES))
def test_rejects_bad_robot_ids(name):
    for field in ("sender", "addressee"):
        d = _fields(name)
        if field not in d:
            continue
        d[field] = "r1/../r2"
        with pytest.raises(ProtocolError, match=f"'{field}'"):
            _decode_fields(name, d)


@pytest.mark.parametrize("name", sorted(n for n in EXAMPLES if n != "Beacon"))
def test_rejects_a_message_to_itself(name):
    d = _fields(name)
    d["addressee"] = d["sender"]
    with pytest.raises(ProtocolError, match="'addressee'"):
        _decode_fields(name, d)


@pytest.mark.parametrize(
    "name, field, value, match",
    [
        ("Chunk", "data", b"\x00" * (MAX_CHUNK_BYTES + 1), "'data'"),
        ("Chunk", "index", 3, "'index': 3 is not below count 3"),
        ("Chunk", "digest", b"\x00" * 31, "'digest': 31 bytes"),
        ("Chunk", "crc32", 2**32, "'crc32'"),
        ("Chunk", "total_bytes", 3 * MAX_CHUNK_BYTES + 1, "'total_bytes'"),
        ("TransferOffer", "count", 0, "'count'"),
        ("TransferOffer", "count", 30000, "'count': 30000 chunks for 20000 bytes"),
        ("TransferOffer", "kind", "map/../x", "'kind'"),
        ("ChunkAck", "highest_contiguous", -2, "'highest_contiguous'"),
        ("ChunkAck", "selective", b"\x00" * (MAX_SACK_BYTES + 1), "'selective'"),
        ("TransferAbort", "reason", "x" * 1000, "'reason'"),
        ("Beacon", "cluster_digest", "NOT-HEX", "'cluster_digest'"),
        ("Beacon", "stamp", float("nan"), "'stamp'"),
        ("MergePropose", "a", "r3", "'a': edge r3-r2 is not between r1 and r2"),
        ("MergePropose", "b", "r1", "'b'"),
        ("MergePropose", "T_a_b", [0.0, float("inf"), 0.0], r"T_a_b\[1\]"),
        ("MergePropose", "deadline", 5.0, "'deadline'"),
        ("MergeVerdict", "accept", 1, "'accept'"),
        (
            "SharedMap",
            "node_poses",
            {"shape": [1, 3], "data": zlib.compress(np.array([[0.0, float("nan"), 0.0]]).tobytes())},
            "'node_poses': contains NaN",
        ),
        (
            "SharedMap",
            "node_poses",
            {"shape": [1, 2], "data": zlib.compress(np.zeros(2).tobytes())},
            "'node_poses'",
        ),
        (
            "SharedMap",
            "corrections",
            [{"edge_id": "0123456789ABCDEF", "T_now_then": [0.0, 0.0, 0.0]}],
            r"corrections\[0\]\.edge_id",
        ),
        (
            "SharedMap",
            "corrections",
            [{"edge_id": "0123456789abcdef", "T_now_then": [0.0, float("nan"), 0.0]}],
            r"corrections\[0\]\.T_now_then\[1\]",
        ),
        (
            "SharedMap",
            "corrections",
            [{"edge_id": "0123456789abcdef", "T_now_then": [0.0, 0.0, 0.0]}] * 2,
            "an edge is listed twice",
        ),
        ("GoalClaim", "pose", [0.0, float("nan"), 0.0], r"pose\[1\]"),
        ("GoalClaim", "pose", [1.0, 2.0], "'pose'"),
        ("GoalClaim", "has_goal", False, "must be .0, 0. without a goal"),
        ("GoalClaim", "has_sighting", False, "zeros without a sighting"),
        ("GoalClaim", "sighting_range_m", -1.0, "sighting_range_m"),
        ("GoalClaim", "sighting_bearing_rad", 9.0, "sighting_bearing_rad"),
        ("SyncSummary", "buckets", [{"bucket": 64, "digest": "00"}], r"buckets\[0\]\.bucket"),
        ("SyncSummary", "buckets", [{"bucket": 5, "digest": "0"}, {"bucket": 5, "digest": "1"}], "increase"),
        (
            "ClusterSync",
            "vetoes",
            [{"edge_id": "xyz", "by": "r1", "incarnation": 0, "evidence": {}}],
            "vetoes",
        ),
    ],
)
def test_rejects_bad_values(name, field, value, match):
    d = _fields(name)
    d[field] = value
    with pytest.raises(ProtocolError, match=match):
        _decode_fields(name, d)


@pytest.mark.parametrize(
    "path, value, match",
    [
        (("evidence", "omega"), 1.5, r"evidence\.omega"),
        (("evidence", "strategy"), "no spaces", r"evidence\.strategy"),
        (("evidence", "overlap_cells"), -1, r"evidence\.overlap_cells"),
    ],
)
def test_rejects_bad_nested_evidence(path, value, match):
    d = _fields("MergePropose")
    d[path[0]][path[1]] = value
    with pytest.raises(ProtocolError, match=match):
        _decode_fields("MergePropose", d)


def test_rejects_bad_commit_edges():
    d = _fields("MergeCommit")
    d["edge"]["verified_by"] = ["r1"]
    with pytest.raises(ProtocolError, match="verified_by"):
        _decode_fields("MergeCommit", d)
    d = _fields("MergeCommit")
    d["edge"]["a"] = "r7"
    d["edge"]["verified_by"] = ["r7", "r2"]
    with pytest.raises(ProtocolError, match="not between r1 and r2"):
        _decode_fields("MergeCommit", d)
    d = _fields("MergeCommit")
    d["edge"]["bogus"] = 0
    with pytest.raises(ProtocolError, match=r"edge\.bogus"):
        _decode_fields("MergeCommit", d)


def test_local_construction_checks_too():
    with pytest.raises(ProtocolError, match="'index'"):
        Chunk("r1", "r2", 5, "map", 7, 3, 20000, DIGEST, 0, b"")
    with pytest.raises(ProtocolError, match="'data'"):
        Chunk("r1", "r2", 5, "map", 0, 1, 2, DIGEST, 0, b"abc")


def test_largest_chunk_fits_the_codec_payload_limit():
    big = Chunk("r1", "r2", 2**62, "map", 0, 1, MAX_CHUNK_BYTES, DIGEST, 0, b"\xff" * MAX_CHUNK_BYTES)
    payload = encode(big)
    assert len(payload) < MAX_CHUNK_BYTES + 512 < codec.MAX_PAYLOAD_BYTES
    assert decode(payload) == big


def test_the_codec_carries_peer_messages():
    from protocol import codec
    from protocol.peer import Beacon

    b = Beacon("r1", 12.5, "ab" * 8, 3)
    assert codec.decode(codec.encode(b), Beacon) == b


# ----------------------------------------------------------------------------- msgpack bounds


def _envelope_with(d_bytes: bytes) -> bytes:
    """An envelope whose "d" is the msgpack value ``d_bytes`` (built by hand: packb would
    refuse nothing)."""
    return msgpack.packb({"v": 1, "t": "ClusterSync", "d": None})[:-1] + d_bytes


def test_a_payload_of_empty_arrays_is_refused_before_msgpack_builds_it():
    n = 8 * 1024 * 1024
    payload = _envelope_with(b"\xdd" + n.to_bytes(4, "big") + b"\x90" * n)
    with pytest.raises(ProtocolError, match="max_array_len"):
        codec.decode(payload)


def test_nested_arrays_within_the_length_bound_are_refused_past_the_container_budget():
    side = 1000  # 1000 arrays of 1000 empty arrays: each array is short, their number is not
    inner = b"\xdc" + side.to_bytes(2, "big") + b"\x90" * side
    payload = _envelope_with(b"\xdc" + side.to_bytes(2, "big") + inner * side)
    with pytest.raises(ProtocolError, match="arrays and maps"):
        codec.decode(payload)


def test_long_strings_and_extension_types_are_refused_by_msgpack():
    with pytest.raises(ProtocolError, match="max_str_len"):
        codec.decode(_envelope_with(msgpack.packb("x" * (codec.BOUNDS.max_str_len + 1))))
    with pytest.raises(ProtocolError, match="max_ext_len"):
        codec.decode(_envelope_with(msgpack.packb(msgpack.ExtType(1, b"abc"))))


def test_the_largest_cluster_sync_still_decodes_within_the_bounds():
    versions = tuple(MapVersionEntry(f"r{i}", i, "ab") for i in range(256))
    edges = tuple(
        Edge("r1", "r2", (float(i), 0.0, 0.0), EV, 12.5, ("r1", "r2")) for i in range(MAX_WIRE_EDGES)
    )
    vetoes = tuple(Veto(f"{i:016x}", "r1", 0, EV, 1.0) for i in range(MAX_WIRE_EDGES))
    msg = ClusterSync("r1", "r2", 3.0, edges, versions, vetoes)
    assert codec.decode(codec.encode(msg)) == msg
