"""The fleet's roster and the access-control policy built from it (pure), and the zenoh
config of a fleet member's session."""

import json
from pathlib import Path

import pytest

from protocol.fleet import FleetError, Identity, Roster, access_policy, roster_of, tls_settings
from protocol.keys import Keys
from protocol.net import make_config
from protocol.params import ParamsError
from protocol.run import RunParams

ROSTER = Roster(
    {"r1": "robot", "r2": "robot", "world": "world", "orchestrator": "orchestrator", "router": "router"}
)
KEYS = Keys("run42")


def _includes(pattern: str, key: str) -> bool:
    """Whether zenoh key expression ``pattern`` (``*`` one chunk, ``**`` any chunks) includes ``key``."""

    def match(p, k):
        if not p:
            return not k
        if p[0] == "**":
            return any(match(p[1:], k[i:]) for i in range(len(k) + 1))
        return bool(k) and (p[0] == "*" or p[0] == k[0]) and match(p[1:], k[1:])

    return match(pattern.split("/"), key.split("/"))


def allowed(policy: dict, member: str, message: str, key: str, flow: str = "ingress") -> bool:
    """What ``policy`` says of ``message`` on ``key`` from (ingress) or to (egress) ``member``:
    an explicit deny wins over an allow, which wins over the default."""
    rules = {r["id"]: r for r in policy["rules"]}
    subjects = {s["id"] for s in policy["subjects"] if member in s["cert_common_names"]}
    verdicts = {
        rules[rid]["permission"]
        for p in policy["policies"]
        if subjects & set(p["subjects"])
        for rid in p["rules"]
        if message in rules[rid]["messages"]
        and flow in rules[rid]["flows"]
        and any(_includes(ke, key) for ke in rules[rid]["key_exprs"])
    }
    if "deny" in verdicts:
        return False
    return "allow" in verdicts or policy["default_permission"] == "allow"


POLICY = access_policy(ROSTER)


def test_the_policy_is_on_denies_by_default_and_names_each_member_by_its_certificate():
    assert POLICY["enabled"] is True and POLICY["default_permission"] == "deny"
    assert {s["id"]: s["cert_common_names"] for s in POLICY["subjects"]} == {
        name: [name] for name in ("r1", "r2", "world", "orchestrator", "router")
    }
    assert not any(allowed(POLICY, "stranger", m, KEYS.stop) for m in ("put", "declare_subscriber", "query"))


def test_a_router_s_forwards_are_taken_it_judged_them_by_the_same_policy():
    """What a router forwards comes under its name (zenoh's ACL sees one hop): every member
    takes it, inside the fleet's key space only."""
    everything = ("put", "declare_subscriber", "query", "reply", "liveliness_token")
    assert all(allowed(POLICY, "router", m, key) for m in everything for key in (KEYS.stop, KEYS.cmd("r1")))
    assert not allowed(POLICY, "router", "put", "elsewhere/stop")


@pytest.mark.parametrize(
    "member,key,ok",
    [
        ("world", KEYS.scan("r1"), True),
        ("world", KEYS.links("r2"), True),
        ("world", KEYS.truth, True),
        ("world", KEYS.hold, True),
        ("r1", KEYS.scan("r1"), False),
        ("r2", KEYS.peers("r1"), False),
        ("r1", KEYS.cmd("r1"), True),
        ("r2", KEYS.cmd("r1"), False),
        ("r1", KEYS.status("r1"), True),
        ("r2", KEYS.status("r1"), False),
        ("r2", KEYS.merges("r2"), True),
        ("r2", KEYS.merges("r1"), False),
        ("r2", KEYS.map("r2"), True),
        ("r1", KEYS.peer_to("r1", "r2"), True),
        ("r1", KEYS.beacon("r1"), True),
        ("r2", KEYS.peer_to("r1", "r2"), False),
        ("r2", KEYS.beacon("r1"), False),
        ("orchestrator", KEYS.stop, True),
        ("orchestrator", KEYS.release, True),
        ("orchestrator", KEYS.spawns, True),
        ("orchestrator", KEYS.link_faults, True),
        ("orchestrator", KEYS.restarts, True),
        ("orchestrator", KEYS.hold, False),
        ("orchestrator", KEYS.cmd("r1"), False),
        ("r2", KEYS.stop, False),
        ("world", KEYS.stop, False),
        ("r1", KEYS.release, False),
    ],
)
def test_each_member_puts_only_its_own_keys(member, key, ok):
    assert allowed(POLICY, member, "put", key) is ok


def test_queryables_answer_only_the_orchestrator():
    for key in (KEYS.map("r1"), KEYS.trajectory("r1")):
        assert allowed(POLICY, "orchestrator", "query", key)
        assert not any(allowed(POLICY, m, "query", key) for m in ("r1", "r2", "world"))
        assert allowed(POLICY, "r1", "reply", key) and not allowed(POLICY, "r2", "reply", key)
    assert allowed(POLICY, "orchestrator", "query", KEYS.control)
    assert not allowed(POLICY, "r1", "query", KEYS.control)


def test_members_subscribe_only_to_what_they_read_and_declare_only_their_own_token():
    assert allowed(POLICY, "r1", "declare_subscriber", KEYS.scan("r1"))
    assert not allowed(POLICY, "r2", "declare_subscriber", KEYS.scan("r1"))
    assert allowed(POLICY, "r2", "declare_subscriber", KEYS.peer_inbox("r2"))
    assert not allowed(POLICY, "r2", "declare_subscriber", KEYS.peer_inbox("r1"))
    assert allowed(POLICY, "world", "declare_subscriber", KEYS.all_cmds)
    assert allowed(POLICY, "orchestrator", "declare_subscriber", KEYS.all_status)
    assert not allowed(POLICY, "r1", "declare_subscriber", KEYS.all_status)
    assert allowed(POLICY, "r1", "liveliness_token", KEYS.alive("r1"))
    assert not allowed(POLICY, "r2", "liveliness_token", KEYS.alive("r1"))
    assert allowed(POLICY, "orchestrator", "liveliness_token", KEYS.alive("observer"))
    assert not allowed(POLICY, "r1", "liveliness_token", KEYS.alive("world"))


def test_a_session_sends_its_declarations_to_every_member_and_nothing_to_a_stranger():
    for member in ("r1", "world", "orchestrator"):
        assert allowed(POLICY, member, "declare_subscriber", KEYS.all_cmds, flow="egress")
        assert allowed(POLICY, member, "put", KEYS.stop, flow="egress")
    assert not allowed(POLICY, "r9", "put", KEYS.scan("r9"), flow="egress")


@pytest.mark.parametrize(
    "table,needle",
    [
        ({}, "[members]"),
        ({"members": {"r1": "robot", "world": "world"}}, "one orchestrator"),
        ({"members": {"r1": "pilot", "world": "world", "orchestrator": "orchestrator"}}, "role 'pilot'"),
        ({"members": {"r 1": "robot", "world": "world", "orchestrator": "orchestrator"}}, "'r 1'"),
        (
            {"members": {"r1": "robot", "w2": "world", "world": "world", "orchestrator": "orchestrator"}},
            "one world",
        ),
        (
            {
                "members": {"world": "world", "orchestrator": "orchestrator"},
                "signing_keys": {"world": "00" * 32},
            },
            "'world', which is not a robot member",
        ),
        (
            {
                "members": {"r1": "robot", "world": "world", "orchestrator": "orchestrator"},
                "signing_keys": {"r1": "ab"},
            },
            "64 lowercase hex digits",
        ),
        (
            {"members": {"world": "world", "orchestrator": "orchestrator"}, "signing_keys": 3},
            "[signing_keys]",
        ),
    ],
)
def test_a_malformed_roster_is_refused_naming_the_file_and_the_entry(table, needle):
    with pytest.raises(FleetError, match="fleet.toml") as e:
        roster_of(table, "DIR/fleet.toml")
    assert needle in str(e.value)


def test_a_member_session_links_over_mtls_only_and_enforces_the_policy():
    identity = Identity("r1", Path("/f/ca.pem"), Path("/f/r1.pem"), Path("/f/r1.key"), POLICY)
    settings = tls_settings(identity)
    assert settings["transport/link/tls/connect_certificate"] == "/f/r1.pem"
    assert settings["transport/link/tls/listen_private_key"] == "/f/r1.key"
    c = make_config(listen=["tls/127.0.0.1:0"], connect=["tls/127.0.0.1:7447"], identity=identity)
    assert json.loads(c.get_json("transport/link/tls/enable_mtls")) is True
    assert json.loads(c.get_json("transport/link/tls/root_ca_certificate")) == "/f/ca.pem"
    assert json.loads(c.get_json("access_control/default_permission")) == "deny"
    assert json.loads(c.get_json("scouting/multicast/enabled")) is False
    for plain in (["tcp/127.0.0.1:0"], ["udp/127.0.0.1:0"]):
        with pytest.raises(ValueError, match="over tls/ or quic/ only"):
            make_config(listen=plain, identity=identity)
    # off loopback, mTLS links are the rule's own: the config is built (never opened here)
    c = make_config(connect=["tls/192.0.2.1:7447"], identity=identity)
    assert json.loads(c.get_json("connect/endpoints")) == ["tls/192.0.2.1:7447"]
    with pytest.raises(ValueError, match="not loopback"):
        make_config(connect=["tcp/192.0.2.1:7447"], identity=identity)


def test_secure_needs_tls_links_and_a_fleet_needs_secure():
    with pytest.raises(ParamsError, match="links only through its router"):
        RunParams(secure=True, netns=True, radio="kernel")
    assert RunParams(secure=True, netns=True).session().mode == "client"
    with pytest.raises(ParamsError, match="needs run.secure"):
        RunParams(fleet="/f")
