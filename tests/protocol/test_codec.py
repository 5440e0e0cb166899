"""Codec round trip and rejection, for every message type."""

import math

import msgpack
import numpy as np
import pytest

from protocol import codec
from protocol.messages import (
    MESSAGE_TYPES,
    AgentStatus,
    Control,
    ControlReply,
    Hold,
    InFlight,
    LaserScan,
    LinkEntry,
    LinkFault,
    LinkRow,
    MapSnapshot,
    MergeReport,
    Odometry,
    PeerDetections,
    PeerSighting,
    RadioFrame,
    Release,
    Restart,
    SentCount,
    Spawn,
    Stop,
    Trajectory,
    TruthFrame,
    VelocityCommand,
)
from protocol.schema import ProtocolError

rng = np.random.default_rng(0)

EXAMPLES = {
    "LaserScan": LaserScan(
        "r1",
        7,
        0.7,
        -math.pi / 2,
        math.pi / 180,
        10.0,
        rng.uniform(0, 10, 181).astype(np.float32),
        (0.1, -0.2, 0.3),
    ),
    "Odometry": Odometry("r1", 7, 0.7, (1.0, 2.0, -3.0), (0.5, 0.1)),
    "VelocityCommand": VelocityCommand("r2", 8, 0.4, -1.2, (SentCount("r1", 3),), 2),
    "PeerDetections": PeerDetections(
        "r1", 9, 0.9, (PeerSighting("r2", 3.2, 0.5), PeerSighting("r3", 1.0, -2.0))
    ),
    "LinkRow": LinkRow("r1", 9, 0.9, (LinkEntry("r2", 4.0, 1, 0.25),), (InFlight("r2", 4),)),
    "RadioFrame": RadioFrame("r2", 8, 1, b"\x93\x01\x02\x03"),
    "AgentStatus": AgentStatus(
        "r1",
        10,
        1.0,
        "exploring",
        (1.0, 2.0, 0.1),
        (1.1, 2.1, 0.2),
        120,
        80,
        10,
        1,
        0,
        2.5,
        80.0,
        1234,
        "r1",
        ("r1", "r2"),
        (0.5, -1.0, 0.3),
        "ab12",
        100,
        200,
        3,
    ),
    "MergeReport": MergeReport("r1", 12.0, "committed", "r2", (1.0, 2.0, -0.5), 0.97, "ok", 41.5),
    "MapSnapshot": MapSnapshot(
        "r1", 20, 2.0, 0.05, (-3.0, -2.5), rng.integers(-1, 101, (60, 80)).astype(np.int8)
    ),
    "Trajectory": Trajectory("r1", np.array([3, 4, 7]), np.array([0.3, 0.4, 0.7]), rng.normal(size=(3, 3))),
    "TruthFrame": TruthFrame(
        3, 0.3, ("r1", "r2"), rng.normal(size=(2, 3)), rng.normal(size=(2, 3)), np.array([0.3, 0.3])
    ),
    "Hold": Hold(seq=19, stamp=1.9, epoch=0x5EED, answered=("r1", "r2")),
    "Release": Release(seq=19, epoch=0x5EED, commands=2),
    "LinkFault": LinkFault(1, "partition", ("r1", "r2"), ("r3", "r4"), 1.0, 20.0, 80.0),
    "Spawn": Spawn(2, "r5", (1.5, -2.0, 0.3)),
    "Restart": Restart(3, "r2"),
    "Control": Control("freeze", "r2", 30.0),
    "ControlReply": ControlReply(True, "freeze r2: taken at the next look at the run"),
    "Stop": Stop("coverage reached", True),
}


def test_every_message_type_has_an_example():
    assert set(EXAMPLES) == set(MESSAGE_TYPES)


def _equal(a, b):
    assert type(a) is type(b)
    for name in a.__dataclass_fields__:
        x, y = getattr(a, name), getattr(b, name)
        if isinstance(x, np.ndarray):
            assert x.dtype == y.dtype and x.shape == y.shape and np.array_equal(x, y), name
        elif isinstance(x, tuple) and x and hasattr(x[0], "__dataclass_fields__"):
            assert len(x) == len(y)
            for u, v in zip(x, y, strict=True):
                _equal(u, v)
        else:
            assert tuple(x) == tuple(y) if isinstance(x, tuple) else x == y, name


@pytest.mark.parametrize("name", sorted(EXAMPLES))
def test_round_trip(name):
    msg = EXAMPLES[name]
    _equal(codec.decode(codec.encode(msg)), msg)
    _equal(codec.decode(codec.encode(msg), type(msg)), msg)


def _envelope(name):
    return msgpack.unpackb(codec.encode(EXAMPLES[name]))


def _pack(env):
    return msgpack.packb(env, use_bin_type=True)


@pytest.mark.parametrize("name", sorted(EXAMPLES))
def test_rejects_unknown_and_missing_fields(name):
    env = _envelope(name)
    env["d"]["bogus"] = 1
    with pytest.raises(ProtocolError, match="bogus"):
        codec.decode(_pack(env))
    env = _envelope(name)
    first = next(iter(env["d"]))
    del env["d"][first]
    with pytest.raises(ProtocolError, match=f"'{first}': missing"):
        codec.decode(_pack(env))


@pytest.mark.parametrize("name", sorted(EXAMPLES))
def test_rejects_wrong_type_in_every_field(name):
    base = _envelope(name)
    for field in base["d"]:
        env = _envelope(name)
        env["d"][field] = {"not": "this"} if not isinstance(env["d"][field], dict) else "text"
        with pytest.raises(ProtocolError) as e:
            codec.decode(_pack(env))
        assert e.value.field.startswith(field), (field, str(e.value))


@pytest.mark.parametrize("name", sorted(EXAMPLES))
def test_rejects_wrong_version_type_and_expectation(name):
    env = _envelope(name)
    env["v"] = 99
    with pytest.raises(ProtocolError, match="version 99"):
        codec.decode(_pack(env))
    env = _envelope(name)
    env["t"] = "Teleport"
    with pytest.raises(ProtocolError, match="unknown message type"):
        codec.decode(_pack(env))
    other = Stop if name != "Stop" else LaserScan
    with pytest.raises(ProtocolError, match="expected"):
        codec.decode(codec.encode(EXAMPLES[name]), other)


def test_rejects_nan_and_inf():
    env = _envelope("VelocityCommand")
    env["d"]["v"] = float("nan")
    with pytest.raises(ProtocolError, match="'v'"):
        codec.decode(_pack(env))
    scan = EXAMPLES["LaserScan"]
    bad = scan.ranges.copy()
    bad[3] = np.inf
    with pytest.raises(ProtocolError, match="'ranges': contains NaN or inf"):
        codec.decode(codec.encode(LaserScan(**{**scan.__dict__, "ranges": bad})))
    env = _envelope("Odometry")
    env["d"]["pose"][2] = float("inf")
    with pytest.raises(ProtocolError, match=r"pose\[2\]"):
        codec.decode(_pack(env))


def test_rejects_wrong_dtype_and_shape():
    env = _envelope("LaserScan")
    env["d"]["ranges"]["data"] = env["d"]["ranges"]["data"][:-2]  # not a whole float32 count
    with pytest.raises(ProtocolError, match="'ranges'"):
        codec.decode(_pack(env))
    env = _envelope("TruthFrame")
    env["d"]["poses"]["shape"] = [3, 2]
    with pytest.raises(ProtocolError, match="'poses': dimension 1 is 2, expected 3"):
        codec.decode(_pack(env))
    env = _envelope("MapSnapshot")
    env["d"]["occupancy"]["data"] = b"\x00garbage"
    with pytest.raises(ProtocolError, match="'occupancy'"):
        codec.decode(_pack(env))


def test_rejects_oversized_payload_and_arrays():
    with pytest.raises(ProtocolError, match="payload"):
        codec.decode(b"\x00" * (codec.MAX_PAYLOAD_BYTES + 1))
    env = _envelope("LaserScan")
    env["d"]["ranges"] = {"shape": [100000], "data": b"\x00" * 400000}
    with pytest.raises(ProtocolError, match="more than"):
        codec.decode(_pack(env))


@pytest.mark.parametrize("garbage", [b"", b"\xc1", b"\x93\x01\x02", msgpack.packb([1, 2, 3]), b"{json}"])
def test_rejects_garbage(garbage):
    with pytest.raises(ProtocolError):
        codec.decode(garbage)


def test_rejects_bad_robot_id_and_out_of_range():
    env = _envelope("VelocityCommand")
    env["d"]["robot"] = "r1/../r2"
    with pytest.raises(ProtocolError, match="'robot'"):
        codec.decode(_pack(env))
    env = _envelope("LinkRow")
    env["d"]["links"][0]["loss"] = 1.5
    with pytest.raises(ProtocolError, match=r"links\[0\]\.loss"):
        codec.decode(_pack(env))
    env = _envelope("VelocityCommand")
    env["d"]["seq"] = True
    with pytest.raises(ProtocolError, match="'seq'"):
        codec.decode(_pack(env))


def test_a_trajectory_must_be_one_row_per_scan_in_tick_order():
    ok = EXAMPLES["Trajectory"]
    with pytest.raises(ProtocolError, match="poses"):
        Trajectory("r1", ok.seqs[:2], ok.stamps, ok.poses)
    with pytest.raises(ProtocolError, match="seqs"):
        Trajectory("r1", ok.seqs[::-1], ok.stamps, ok.poses)
    # The same checks guard what arrives: a payload whose stamps are one row short.
    short = msgpack.unpackb(
        codec.encode(Trajectory("r1", ok.seqs[:2], ok.stamps[:2], ok.poses[:2])), raw=False
    )
    env = msgpack.unpackb(codec.encode(ok), raw=False)
    env["d"]["stamps"] = short["d"]["stamps"]
    with pytest.raises(ProtocolError, match="poses"):
        codec.decode(msgpack.packb(env, use_bin_type=True), Trajectory)
