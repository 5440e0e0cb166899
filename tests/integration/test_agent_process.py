"""A real agent process on loopback: it answers scans, survives garbage, stops on SIGTERM."""

import math
import signal
import subprocess
import time
import uuid
from dataclasses import replace

import msgpack
import numpy as np
import pytest
import zenoh

from protocol import codec
from protocol.keys import Keys
from protocol.messages import (
    AgentStatus,
    InFlight,
    LaserScan,
    LinkEntry,
    LinkRow,
    MapSnapshot,
    PeerDetections,
    PeerSighting,
    RadioFrame,
    VelocityCommand,
)
from protocol.net import locators, open_session
from protocol.peer import Evidence, MergePropose

pytestmark = pytest.mark.integration


def _scan(seq, ranges=None):
    r = np.full(181, 4.0, np.float32) if ranges is None else ranges
    return LaserScan("r1", seq, 0.1 * seq, -math.pi / 2, math.pi / 180, 10.0, r, (0.0, 0.0, 0.0))


def _wait(pred, timeout_s):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if pred():
            return True
        time.sleep(0.02)
    return False


def _listen_to_r1(s, keys):
    """(commands, statuses, liveliness samples, subscribers) of agent r1, as they come."""
    cmds, statuses, alive = [], [], []
    subs = [
        s.declare_subscriber(
            keys.cmd("r1"), lambda m: cmds.append(codec.decode(m.payload.to_bytes(), VelocityCommand))
        ),
        s.declare_subscriber(
            keys.status("r1"), lambda m: statuses.append(codec.decode(m.payload.to_bytes(), AgentStatus))
        ),
        s.liveliness().declare_subscriber(keys.alive("r1"), lambda m: alive.append(m), history=True),
    ]
    return cmds, statuses, alive, subs


def _start_r1(procs, keys, ep, *extra):
    """Agent r1 of run ``keys``, connected to ``ep``, its stderr piped (read it)."""
    return procs.start(
        "-m",
        "agent.shell.node",
        "--id",
        "r1",
        "--run",
        keys.run,
        "--connect",
        ep,
        *extra,
        stderr=subprocess.PIPE,
        text=True,
    )


def test_agent_answers_survives_garbage_and_stops(procs):
    keys = Keys(uuid.uuid4().hex[:12])
    with open_session(listen=["tcp/127.0.0.1:0"]) as s:
        ep = locators(s)[0]
        cmds, statuses, alive, subs = _listen_to_r1(s, keys)
        agent = procs.start("-m", "agent.shell.node", "--id", "r1", "--run", keys.run, "--connect", ep)
        assert _wait(lambda: alive, 30), "agent never declared its liveliness token"
        pub = s.declare_publisher(keys.scan("r1"))
        nan_scan = msgpack.unpackb(codec.encode(_scan(1)))
        nan_scan["d"]["ranges"]["data"] = np.full(181, np.nan, np.float32).tobytes()
        garbage = [
            b"\x00\xffgarbage",
            msgpack.packb({"v": codec.VERSION, "t": "LaserScan", "d": {"robot": 3}}),
            msgpack.packb(nan_scan),
            codec.encode(VelocityCommand("r1", 1, 0.0, 0.0)),
        ]
        for g in garbage:
            pub.put(g)
            time.sleep(0.1)  # the agent keeps only the latest scan payload
        peers = s.declare_publisher(keys.peers("r1"))
        for seq in (1, 2, 3):
            # a robot 2 m ahead: its returns must be kept out of the map
            peers.put(codec.encode(PeerDetections("r1", seq, 0.1 * seq, (PeerSighting("r2", 2.0, 0.0),))))
            pub.put(codec.encode(_scan(seq)))
            assert _wait(lambda seq=seq: any(c.seq == seq for c in cmds), 10), f"no command for scan {seq}"
        pub.put(
            codec.encode(_scan(7))
        )  # ticks 4..6 never arrived: counted as dropped; no peers: waits, then goes on
        assert _wait(lambda: any(st.seq == 7 for st in statuses), 10)
        last = [st for st in statuses if st.seq == 7][0]
        assert last.bad_messages == len(garbage)
        assert last.scans_processed == 4 and last.scans_dropped == 3
        replies = list(s.get(keys.map("r1"), timeout=5.0))
        snap = codec.decode(replies[0].ok.payload.to_bytes(), MapSnapshot)
        assert snap.occupancy.shape[0] > 100 and (snap.occupancy >= 0).any()
        assert agent.poll() is None
        agent.send_signal(signal.SIGTERM)
        assert agent.wait(timeout=10) == 0
        for sub in subs:
            sub.undeclare()


def test_an_agent_stops_once_its_world_is_gone_and_no_orchestrator_is_there(procs):
    keys = Keys(uuid.uuid4().hex[:12])
    with open_session(listen=["tcp/127.0.0.1:0"]) as s:
        ep = locators(s)[0]
        alive = []
        sub = s.liveliness().declare_subscriber(keys.alive("r1"), lambda m: alive.append(m), history=True)
        world = s.liveliness().declare_token(keys.alive("world"))
        agent = _start_r1(procs, keys, ep)
        assert _wait(lambda: alive, 30), "agent never declared its liveliness token"
        time.sleep(1.0)
        assert agent.poll() is None  # a world is there: it waits for scans
        world.undeclare()
        gone_at = time.monotonic()
        _, err = agent.communicate(timeout=30)
        assert agent.returncode == 0, err[-2000:]
        assert 3.5 <= time.monotonic() - gone_at, "stopped before the world had been gone 4 s"
        assert "the world has been gone 4 s; stopping" in err
        sub.undeclare()


def test_a_world_awaiting_an_observer_stops_once_the_observer_is_gone(procs):
    keys = Keys(uuid.uuid4().hex[:12])
    with open_session(listen=["tcp/127.0.0.1:0"]) as s:
        ep = locators(s)[0]
        alive = []
        sub = s.liveliness().declare_subscriber(keys.alive("world"), lambda m: alive.append(m), history=True)
        observer = s.liveliness().declare_token(keys.alive("observer"))
        world = procs.start(
            "-m",
            "worldsim.process",
            "--run",
            keys.run,
            "--robots",
            "1",
            "--connect",
            ep,
            "--await-observer",
            stderr=subprocess.PIPE,
            text=True,
        )
        assert _wait(lambda: alive, 30), "world never declared its liveliness token"
        observer.undeclare()
        _, err = world.communicate(timeout=30)
        assert world.returncode == 0, err[-2000:]
        assert "the observer has been gone 4 s" in err
        sub.undeclare()


def test_an_agent_follows_a_restarted_world_and_refuses_its_old_ticks(procs):
    keys = Keys(uuid.uuid4().hex[:12])
    with open_session(listen=["tcp/127.0.0.1:0"]) as s:
        ep = locators(s)[0]
        cmds, statuses, alive, subs = _listen_to_r1(s, keys)
        agent = _start_r1(procs, keys, ep, "--mode", "single", "--no-peer-detector", "--no-explore")
        assert _wait(lambda: alive, 30), "agent never declared its liveliness token"
        pub = s.declare_publisher(keys.scan("r1"))
        old, new = 0x1234, 0x5678

        def tick(epoch, seq, stamp, odom):
            pub.put(codec.encode(replace(_scan(seq), stamp=stamp, odom=odom, epoch=epoch)))
            assert _wait(lambda: any((c.epoch, c.seq) == (epoch, seq) for c in cmds), 10), (epoch, seq)

        for seq in (1, 2, 3):
            tick(old, seq, 0.1 * seq, (0.1 * seq, 0.0, 0.0))
        # the world restarts: ticks from 1 again, its odometry from its origin
        tick(new, 1, 0.1, (0.0, 0.0, 0.0))
        tick(new, 2, 0.2, (0.1, 0.0, 0.0))
        pub.put(codec.encode(replace(_scan(4), epoch=old)))  # a late tick of the old world
        time.sleep(0.2)  # the agent keeps only the latest scan payload
        pub.put(codec.encode(replace(_scan(3 + 200_000), epoch=new)))  # far past the window
        time.sleep(0.2)
        tick(new, 3, 0.3, (0.2, 0.0, 0.0))
        assert not any(c.epoch == old and c.seq == 4 for c in cmds)
        assert _wait(lambda: any(st.seq == 3 and st.stamp > 0.5 for st in statuses), 10)
        last = [st for st in statuses if st.seq == 3 and st.stamp > 0.5][-1]
        np.testing.assert_allclose(last.odom_pose, (0.5, 0.0, 0.0), atol=1e-9)  # carried on from 0.3
        assert last.stamp == pytest.approx(0.6)
        assert last.bad_messages == 1 and last.scans_dropped == 0
        agent.send_signal(signal.SIGTERM)
        _, err = agent.communicate(timeout=30)
        assert agent.returncode == 0, err[-2000:]
        assert f"a new world (epoch {new:x}) from tick 1" in err
        for sub in subs:
            sub.undeclare()


def _proposal_from_r2(pid: int) -> MergePropose:
    """r2 proposes a merge to r1 with a deadline that never comes."""
    return MergePropose(
        sender="r2",
        addressee="r1",
        proposal_id=pid,
        a="r1",
        b="r2",
        T_a_b=(1.0, 0.0, 0.0),
        evidence=Evidence(0.99, 0.3, 5000, "clustered"),
        stamp=0.1,
        ttl_s=1e300,
        a_incarnation=5,  # r1's (its --incarnation)
    )


def test_hostile_messages_are_counted_and_the_agent_keeps_processing_scans(procs):
    """Each once froze, crashed or bloated an agent: a scan of tick 2^62, a payload of nested
    empty arrays, a payload beyond zenoh's message limit, peer detections for a far tick, and
    a flood of proposals with a deadline that never comes."""
    keys = Keys(uuid.uuid4().hex[:12])
    with open_session(listen=["tcp/127.0.0.1:0"]) as s:
        ep = locators(s)[0]
        cmds, statuses, alive, subs = _listen_to_r1(s, keys)
        agent = _start_r1(procs, keys, ep, "--no-peer-detector", "--incarnation", "5")
        assert _wait(lambda: alive, 30), "agent never declared its liveliness token"
        scans = s.declare_publisher(keys.scan("r1"), congestion_control=zenoh.CongestionControl.BLOCK)
        peers = s.declare_publisher(keys.peers("r1"))
        links = s.declare_publisher(keys.links("r1"))
        radio = s.declare_publisher(keys.peer_to("r2", "r1"))

        def tick(seq, frames=()):
            """Tick ``seq``: ``frames`` r2 sent on the tick before, its link row, then the scan."""
            for index, msg in enumerate(frames):
                radio.put(codec.encode(RadioFrame("r2", seq - 1, index, codec.encode(msg))))
            row = LinkRow(
                "r1", seq, 0.1 * seq, (LinkEntry("r2", 2.0, 0, 0.0),), (InFlight("r2", len(frames)),)
            )
            links.put(codec.encode(row))
            scans.put(codec.encode(_scan(seq)))
            assert _wait(lambda: any(c.seq == seq for c in cmds), 10), f"no command for scan {seq}"

        for seq in (1, 2):
            tick(seq)
        side = 4000  # 4000 arrays of 4000 empty arrays: 15 MB that msgpack once built into 1.1 GB
        inner = b"\xdc" + side.to_bytes(2, "big") + b"\x90" * side
        hostile = [
            codec.encode(replace(_scan(3), seq=2**62)),
            msgpack.packb({"v": 1, "t": "LaserScan", "d": None})[:-1]
            + b"\xdc"
            + side.to_bytes(2, "big")
            + inner * side,
            b"\x00" * (20 * 1024 * 1024),  # beyond zenoh's max_message_size: never delivered
        ]
        for payload in hostile:
            scans.put(payload)
            time.sleep(0.3)  # the agent keeps only the latest scan payload
        peers.put(codec.encode(PeerDetections("r1", 10**9, 1.0, ())))
        older = msgpack.unpackb(codec.encode(RadioFrame("r2", 2, 0, codec.encode(_proposal_from_r2(99)))))
        radio.put(msgpack.packb({**older, "v": codec.VERSION - 1}))  # a peer of the version before
        tick(3)
        flood = [_proposal_from_r2(pid) for pid in range(1, 51)]
        tick(4, flood)
        tick(5)
        assert _wait(lambda: any(st.seq == 5 for st in statuses), 10)
        last = [st for st in statuses if st.seq == 5][0]
        assert last.scans_processed == 5 and agent.poll() is None
        agent.send_signal(signal.SIGTERM)
        assert agent.wait(timeout=10) == 0
        stderr = agent.stderr.read()
        # the scan of tick 2^62, the nested arrays, the far detections, the older peer's frame;
        # 49 proposals while the first is open
        assert last.bad_messages == 4 + 49, stderr
        assert "more than 100000 ticks after" in stderr and "arrays and maps" in stderr
        assert f"a peer of protocol version {codec.VERSION - 1}, this is version {codec.VERSION}" in stderr
        assert "still open: one at a time" in stderr
        for sub in subs:
            sub.undeclare()
