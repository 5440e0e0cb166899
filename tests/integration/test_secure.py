"""A secure fleet on loopback (``--secure``): a short run over mTLS with access control makes
its merge; a stranger (no certificate, or one of another CA) hears nothing and stops nothing;
a member's puts outside its own keys never arrive; a member's forged edges are never joined."""

import datetime
import json
import subprocess
import sys
import time
import uuid
from dataclasses import replace

import pytest
import zenoh

from agent.core.meeting.cluster import MergeEdge, MergeEvidence, ids_digest
from agent.core.meeting.signing import FleetKeys, edge_content, sign
from agent.core.meeting.wire import edge_to_wire
from orchestrator.fleet_keys import init_fleet
from protocol import codec
from protocol.fleet import check_member_files
from protocol.keys import Keys
from protocol.messages import RadioFrame, Stop
from protocol.net import locators, make_config, open_session
from protocol.peer import ClusterSync

pytestmark = pytest.mark.integration

RUN_TIMEOUT_S = 180  # wall s the short run may take at most
WAIT_S = 10.0  # wall s any one awaited thing may take


def _now():
    """The time of the check (not of the module's import: a suite runs for minutes, and a
    certificate made after the import is not valid before it is made)."""
    return datetime.datetime.now(datetime.timezone.utc)


REMOTE = zenoh.Locality.REMOTE
STOP = codec.encode(Stop("forged", now=True))  # a well-formed stop: it would stop the world


@pytest.fixture(scope="module")
def fleets(tmp_path_factory):
    """(the fleet of r1 and r2, another fleet of the same names with its own CA)."""
    root = tmp_path_factory.mktemp("fleets")
    init_fleet(root / "ours", ["r1", "r2"])
    init_fleet(root / "theirs", ["r1", "r2"])
    return root / "ours", root / "theirs"


def _member(fleet, name, connect=(), listen=("tls/127.0.0.1:0",)):
    return open_session(listen=listen, connect=connect, identity=check_member_files(fleet, name, _now()))


def _stranger(fleet, endpoint):
    """A session that trusts the fleet's CA but presents no certificate of its own."""
    c = make_config(listen=[], connect=[endpoint])
    c.insert_json5("transport/link/tls/root_ca_certificate", json.dumps(str(fleet / "ca.pem")))
    return zenoh.open(c)


def _until(condition, timeout_s=WAIT_S) -> bool:
    deadline = time.monotonic() + timeout_s
    while not condition() and time.monotonic() < deadline:
        time.sleep(0.05)
    return condition()


def test_a_secure_run_completes_with_a_merge(tmp_path):
    out = tmp_path / "run"
    args = [
        "run",
        "--secure",
        "--lockstep",
        "--max-sim-time",
        "60",
        "--until-coverage",
        "1",
        "--out",
        str(out),
    ]
    done = subprocess.run(
        [sys.executable, "-m", "orchestrator.cli", *args],
        capture_output=True,
        text=True,
        timeout=RUN_TIMEOUT_S,
    )
    assert done.returncode == 3, done.stderr  # the sim time limit: the mission's target is 100 %
    report = json.loads((out / "report.json").read_text())
    assert report["params"]["run"]["secure"] is True
    merges = report["merges"]
    assert merges["successful_transformations"] >= 1 and merges["false_merges"] == 0, merges
    assert report["clusters"]["final"][0]["members"] == ["r1", "r2"]
    assert all(report["per_robot"][r]["bad_messages"] == 0 for r in ("r1", "r2"))
    assert all(report["per_robot"][r]["scans_processed"] >= 500 for r in ("r1", "r2"))
    assert (out / "fleet" / "fleet.toml").is_file()
    assert "listening on tls/127.0.0.1:" in (out / "logs" / "world.log").read_text()


def test_a_stranger_hears_nothing_and_cannot_stop_the_world(fleets, procs):
    ours, theirs = fleets
    keys = Keys(f"t{uuid.uuid4().hex[:8]}")
    with _member(ours, "orchestrator") as hub, _member(ours, "r1", [locators(hub)[0]]) as r1:
        scans = []
        r1_scans = r1.declare_subscriber(keys.scan("r1"), lambda s: scans.append(1))
        r1_token = r1.liveliness().declare_token(keys.alive("r1"))
        r2 = _member(ours, "r2", [locators(hub)[0]])
        r2_token = r2.liveliness().declare_token(keys.alive("r2"))
        world = procs.start(
            "-m", "worldsim.process", "--run", keys.run, "--robots", "2", "--speed", "1",
            "--fleet", str(ours), "--connect", locators(hub)[0],
            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
        )  # fmt: skip
        assert _until(lambda: len(scans) >= 5), "the world's scans never reached r1"
        endpoints = [locators(hub)[0], locators(r1)[0]]
        heard = []
        outsiders = [_stranger(ours, ep) for ep in endpoints] + [
            _member(theirs, "orchestrator", [endpoints[0]])
        ]
        subs = [
            s.declare_subscriber(
                f"{keys.prefix}/**",
                lambda s: heard.append(str(s.key_expr)),
                allowed_origin=zenoh.Locality.REMOTE,
            )
            for s in outsiders
        ]  # their own puts aside
        for s in outsiders:
            for _ in range(5):
                s.put(keys.stop, STOP)
        for _ in range(5):
            r2.put(keys.stop, STOP)  # a member, but not the orchestrator
        seen = len(scans)
        assert _until(lambda: len(scans) >= seen + 20), "the world stopped publishing"
        assert world.poll() is None, "a stop from a stranger or a robot reached the world"
        assert heard == []
        assert all(len(list(s.info.peers_zid())) == 0 for s in outsiders)
        for s in subs:
            s.undeclare()
        for s in outsiders:
            s.close()
        stopper = hub.declare_publisher(keys.stop)
        assert _until(lambda: stopper.matching_status.matching)
        stopper.put(codec.encode(Stop("the test's", now=True)))
        world.wait(timeout=WAIT_S)
        assert "Stop message: the test's" in world.stderr.read()
        r1_scans.undeclare()
        r1_token.undeclare()
        r2_token.undeclare()
        r2.close()


def test_a_member_s_puts_and_queries_outside_its_own_keys_never_arrive(fleets):
    ours, _ = fleets
    keys = Keys(f"t{uuid.uuid4().hex[:8]}")
    with _member(ours, "world") as world:
        endpoint = locators(world)[0]
        with _member(ours, "r2", [endpoint]) as r2, _member(ours, "orchestrator", [endpoint]) as orchestrator:
            got = []
            subs = [
                world.declare_subscriber(k, lambda s: got.append(str(s.key_expr)))
                for k in (keys.all_cmds, keys.stop)
            ]
            own = r2.declare_publisher(keys.cmd("r2"))
            stop = orchestrator.declare_publisher(keys.stop)
            assert _until(lambda: own.matching_status.matching and stop.matching_status.matching)
            for _ in range(5):
                r2.put(keys.cmd("r1"), b"forged")
                r2.put(keys.stop, b"forged")
                own.put(b"own")
                stop.put(b"stop")
            assert _until(lambda: len(got) >= 10)
            time.sleep(0.5)  # what the policy let through has long arrived
            assert sorted(set(got)) == sorted({keys.cmd("r2"), keys.stop}) and len(got) == 10
            with _member(ours, "r1", [endpoint]) as r1:
                answer = r1.declare_queryable(keys.map("r1"), lambda q: q.reply(keys.map("r1"), b"r1's"))
                forged = r2.declare_queryable(keys.map("r1"), lambda q: q.reply(keys.map("r1"), b"r2's"))

                def answers(session):  # from other sessions only
                    replies = session.get(
                        keys.map("r1"),
                        consolidation=zenoh.ConsolidationMode.NONE,
                        allowed_destination=REMOTE,
                        timeout=2.0,
                    )
                    return [r.ok.payload.to_bytes() for r in replies if r.ok is not None]

                assert _until(lambda: answers(orchestrator) != [])
                assert answers(orchestrator) == [b"r1's"]  # never r2's forged answer
                assert answers(r2) == []  # r1 answers the orchestrator only
                answer.undeclare()
                forged.undeclare()
            own.undeclare()
            stop.undeclare()
            for s in subs:
                s.undeclare()


def _forged_edges(r3: FleetKeys) -> list[MergeEdge]:
    """Two edges r1-r2, 500 m off, that r1 and r2 never made: one signed by r3's key for both
    ends, one unsigned."""
    evidence = MergeEvidence(1.0, 0.0, 10**6, "clustered")
    claimed, unsigned = (
        MergeEdge("r1", "r2", (500.0, 0.0, 0.0), evidence, t, {"r1", "r2"}) for t in (1.0, 2.0)
    )
    by_r3 = sign(r3, edge_content(claimed))
    return [replace(claimed, signatures=(by_r3, by_r3)), unsigned]


def test_a_member_s_forged_edges_are_counted_and_never_joined(tmp_path, procs):
    """A secure run of r1 and r2 whose fleet also holds r3; a session with r3's certificate
    sends r1 ClusterSyncs of edges r1-r2 it made up (r1's radio hears every frame: no link
    table, as on real robots). No robot's state holds them; r1 counts them; r2 never hears
    of them; the run still makes its merge."""
    fleet, out = tmp_path / "fleet", tmp_path / "run"
    init_fleet(fleet, ["r1", "r2", "r3"])
    params = tmp_path / "params.toml"
    # the merge is not re-aligned, so the edges both robots hold are the committed ones (a
    # re-alignment's veto has an id of its own, which the report does not carry)
    params.write_text("[agent.radio]\npassthrough = true\n\n[agent.meeting.recheck]\nrealign = false\n")
    run = procs.start(
        "-m", "orchestrator.cli", "run", "--secure", "--fleet", str(fleet), "--robots", "2", "--lockstep",
        "--max-sim-time", "60", "--until-coverage", "1", "--params", str(params), "--out", str(out),
        stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    assert _until(lambda: (out / "control.json").is_file(), 60.0), "the run never came up"
    control = json.loads((out / "control.json").read_text())
    keys = Keys(control["run"])
    identity = check_member_files(fleet, "r3", _now())
    r3_keys = FleetKeys("r3", identity.signing_key, identity.signing_keys)
    forged = _forged_edges(r3_keys)
    sync = codec.encode(ClusterSync("r3", "r1", 1.0, tuple(edge_to_wire(e) for e in forged), ()))
    with open_session(listen=("tls/127.0.0.1:0",), connect=[control["endpoint"]], identity=identity) as r3:
        ticks = []  # (epoch, tick) of r1's beacons: a frame of r3's must look current

        def on_beacon(sample):
            frame = codec.decode(sample.payload.to_bytes(), RadioFrame)
            ticks.append((frame.epoch, frame.tick))

        beacons = r3.declare_subscriber(keys.beacon("r1"), on_beacon)
        to_r1 = r3.declare_publisher(keys.peer_to("r3", "r1"))
        assert _until(lambda: len(ticks) >= 3, 60.0), "r1's beacons never reached r3"
        for index in range(20):
            epoch, tick = ticks[-1]
            to_r1.put(codec.encode(RadioFrame("r3", tick, index, sync, epoch)))
            time.sleep(0.1)
        to_r1.undeclare()
        beacons.undeclare()
    assert run.wait(timeout=RUN_TIMEOUT_S) == 3, run.stderr.read()
    report = json.loads((out / "report.json").read_text())
    committed = {e["reason"].split()[-1] for e in report["merges"]["events"] if e["kind"] == "committed"}
    assert committed and report["merges"]["false_merges"] == 0
    per_robot = report["per_robot"]
    assert {per_robot[r]["edges_digest"] for r in ("r1", "r2")} == {ids_digest(committed, ())}
    assert per_robot["r1"]["signature_rejections"] >= 2 and per_robot["r2"]["signature_rejections"] == 0
    assert all(e.edge_id not in committed for e in forged)
    log = (out / "logs" / "r1.log").read_text()
    assert "badly signed edges and vetoes so far, the latest from r3: edge" in log


def test_members_link_over_quic_with_mtls_and_a_stranger_gets_no_link(fleets):
    """quic/ links take the fleet's mTLS files as tls/ links do (zenoh's transport/link/tls)."""
    ours, _ = fleets
    keys = Keys(f"t{uuid.uuid4().hex[:8]}")
    with _member(ours, "world", listen=("quic/127.0.0.1:0",)) as world:
        endpoint = locators(world)[0]
        assert endpoint.startswith("quic/127.0.0.1:")
        with _member(ours, "r1", [endpoint], listen=()) as r1:
            got = []
            sub = world.declare_subscriber(keys.cmd("r1"), lambda s: got.append(s.payload.to_bytes()))
            pub = r1.declare_publisher(keys.cmd("r1"))
            assert _until(lambda: pub.matching_status.matching)
            pub.put(b"over quic")
            assert _until(lambda: got == [b"over quic"])
            stranger = _stranger(ours, endpoint)
            time.sleep(1.0)  # a link, if one were made, is made by now
            assert len(list(stranger.info.peers_zid())) == 0
            stranger.close()
            pub.undeclare()
            sub.undeclare()
