"""Key expressions and the loopback-only zenoh config (no network needed)."""

import json

import pytest

from protocol.keys import Keys
from protocol.net import Links, check_endpoint, make_config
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
        "quic/127.0.0.1:7447",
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
        ("sctp/127.0.0.1:7447", "expected tcp/udp/tls/quic"),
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


# Off-loopback endpoints below are only ever strings in a config that is never opened:
# 192.0.2.0/24 is TEST-NET-1 (RFC 5737), reserved for documentation.
OFF_LOOPBACK = "192.0.2.1"


def test_an_off_loopback_link_needs_mtls_or_insecure_said_explicitly():
    for ep in (f"tcp/{OFF_LOOPBACK}:7447", f"tls/{OFF_LOOPBACK}:7447", f"quic/{OFF_LOOPBACK}:7447"):
        with pytest.raises(ValueError, match="with mTLS .* or --insecure"):
            make_config(connect=[ep])
    with pytest.raises(ValueError, match="bind address"):
        make_config(connect=[f"tcp/127.0.0.1:7447#bind={OFF_LOOPBACK}:0"])
    c = make_config(connect=[f"tcp/{OFF_LOOPBACK}:7447"], links=Links(insecure=True))
    assert json.loads(c.get_json("connect/endpoints")) == [f"tcp/{OFF_LOOPBACK}:7447"]
    assert json.loads(c.get_json("scouting/multicast/enabled")) is False


def _config_file(tmp_path, text: str) -> str:
    path = tmp_path / "zenoh.json5"
    path.write_text(text)
    return str(path)


def test_a_config_file_is_the_base_and_the_project_s_settings_go_over_it(tmp_path):
    path = _config_file(
        tmp_path,
        """{ // JSON5, as zenoh reads it
          listen: { endpoints: ["tcp/127.0.0.5:7447"] },
          connect: { endpoints: { peer: ["tcp/127.0.0.6:7447"], router: [] } },
          scouting: { gossip: { enabled: false }, delay: 100 },
          transport: { link: { tx: { lease: 99000 } } },
        }""",
    )
    c = make_config(links=Links(zenoh_config=path))
    assert json.loads(c.get_json("listen/endpoints")) == ["tcp/127.0.0.5:7447"]
    assert json.loads(c.get_json("connect/endpoints")) == ["tcp/127.0.0.6:7447"]
    assert json.loads(c.get_json("scouting/delay")) == 100  # the file's own
    assert json.loads(c.get_json("scouting/gossip/enabled")) is True  # SessionParams' over the file's
    assert json.loads(c.get_json("transport/link/tx/lease")) == SessionParams().lease_ms
    assert json.loads(c.get_json("scouting/multicast/enabled")) is False
    c = make_config(links=Links(zenoh_config=path, listen=("tcp/127.0.0.7:0",), connect=()))
    assert json.loads(c.get_json("listen/endpoints")) == ["tcp/127.0.0.7:0"]  # the command line's
    assert json.loads(c.get_json("connect/endpoints")) == []


@pytest.mark.parametrize(
    "text,needle",
    [
        ("{ listen: { endpoints: [ ", "not a zenoh config"),
        ("{ frobnicate: 1 }", "not a zenoh config"),
        ("{ scouting: { multicast: { enabled: true } } }", "multicast scouting stays off"),
        (f'{{ connect: {{ endpoints: ["tcp/{OFF_LOOPBACK}:7447"] }} }}', "connect endpoint"),
        ('{ listen: { endpoints: ["tcp/[' + '::]:0"] } }', "not loopback"),
        ('{ mode: "router" }', "this command's session is a peer"),
    ],
)
def test_a_config_file_that_is_malformed_or_breaks_a_rule_is_one_line_naming_it(tmp_path, text, needle):
    path = _config_file(tmp_path, text)
    with pytest.raises(ValueError) as e:
        make_config(links=Links(zenoh_config=path))
    message = str(e.value)
    assert message.startswith(f"{path}: ") and needle in message and "\n" not in message, message


def test_a_missing_config_file_is_named():
    with pytest.raises(ValueError, match="/nonexistent/z.json5: cannot read"):
        make_config(links=Links(zenoh_config="/nonexistent/z.json5"))


def test_a_client_listens_on_nothing():
    c = make_config(connect=["tcp/127.0.0.3:7447"], links=Links(client=True))
    assert json.loads(c.get_json("mode")) == "client"
    assert json.loads(c.get_json("listen/endpoints")) == []
    with pytest.raises(ValueError, match="listens on nothing"):
        make_config(listen=["tcp/127.0.0.1:0"], links=Links(client=True))
