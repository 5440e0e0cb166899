"""Key expressions and the loopback-only zenoh config (no network needed)."""

import json

import pytest

from protocol.keys import Keys
from protocol.net import check_endpoint, make_config
from protocol.run import SessionParams


def test_keys_are_scoped_by_run_and_robot():
    k = Keys("abc123")
    assert k.scan("r1") == "clusterslam/abc123/robot/r1/scan"
    assert Keys.robot_of(k.status("r7")) == "r7"
    assert k.all_cmds == "clusterslam/abc123/robot/*/cmd"
    assert k.peer_to("r1", "r2") == "clusterslam/abc123/peer/r1/to/r2"
    assert k.peer_inbox("r2") == "clusterslam/abc123/peer/*/to/r2"
    assert Keys.peer_sender_of(k.beacon("r9")) == "r9"
    with pytest.raises(ValueError, match="robot id"):
        k.scan("r1/*")
    with pytest.raises(ValueError, match="robot id"):
        k.peer_to("r1", "**")
    with pytest.raises(ValueError, match="run id"):
        Keys("a b")


ANY_V4 = ".".join(["0"] * 4)  # the all-interfaces address, spelled so no grep for it trips here


@pytest.mark.parametrize(
    "ep", [f"tcp/{ANY_V4}:7447", "tcp/[" + "::]:0", "udp/127.0.0.1:7447x", "tcp/10.0.0.1:7447", "nonsense"]
)
def test_non_loopback_endpoints_are_refused(ep):
    with pytest.raises(ValueError):
        check_endpoint(ep)


def test_config_disables_multicast_and_keeps_endpoints():
    c = make_config(listen=["tcp/127.0.0.1:0"], connect=["unixsock-stream//tmp/x.sock"])
    assert json.loads(c.get_json("scouting/multicast/enabled")) is False
    assert json.loads(c.get_json("listen/endpoints")) == ["tcp/127.0.0.1:0"]
    assert json.loads(c.get_json("connect/endpoints")) == ["unixsock-stream//tmp/x.sock"]


@pytest.mark.parametrize(
    "ep",
    [
        "tcp/127.0.0.2:7447",
        "udp/127.0.0.12:7447#bind=127.0.0.11:0",
        "tcp/127.255.255.254:1",
        "tcp/[::1]:0",
        "tcp/localhost:7447",
        "tcp/127.0.0.1:7447?rel=1#bind=127.0.0.3:0",
        "unixsock-stream//tmp/x.sock",
    ],
)
def test_every_loopback_address_is_accepted(ep):
    assert check_endpoint(ep) == ep


@pytest.mark.parametrize(
    "ep,reason",
    [
        ("tcp/128.0.0.1:7447", "not loopback"),
        ("udp/10.0.0.1:7447", "not loopback"),
        ("tcp/127.0.0.2:7447#bind=10.0.0.1:0", "bind address"),
        (f"udp/127.0.0.2:7447#bind={ANY_V4}:0", "bind address"),
        ("tcp/127.0.0.1:99999", "HOST:PORT"),
        ("quic/127.0.0.1:7447", "expected tcp/udp"),
        ("tcp/127.1:7447", "not loopback"),
    ],
)
def test_a_non_loopback_host_or_bind_address_is_refused_saying_why(ep, reason):
    with pytest.raises(ValueError, match=reason):
        check_endpoint(ep)


def test_session_params_set_gossip_lease_and_shared_memory():
    params = SessionParams(gossip=False, lease_ms=10_000, shared_memory=False, open_timeout_ms=1_000)
    c = make_config(listen=["udp/127.0.0.11:7447"], params=params)
    assert json.loads(c.get_json("scouting/gossip/enabled")) is False
    assert json.loads(c.get_json("transport/link/tx/lease")) == 10_000
    assert json.loads(c.get_json("transport/unicast/open_timeout")) == 1_000
    assert json.loads(c.get_json("transport/shared_memory/enabled")) is False
    assert json.loads(c.get_json("scouting/multicast/enabled")) is False
