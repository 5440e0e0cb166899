"""Loopback-safe zenoh sessions, the one place that builds a zenoh config.

Multicast scouting is always off and endpoints must be ``tcp/HOST:PORT``, ``udp/HOST:PORT``
or ``tls/HOST:PORT`` with HOST in 127.0.0.0/8, ``[::1]`` or ``localhost`` (port 0 lets the OS
choose), or ``unixsock-stream/PATH``; a ``#bind=HOST:PORT`` option (a link's own source
address) must be loopback too. Anything else is refused with a ValueError (``allow_any_host=True``
is for deliberate multi-host setups). A session of a fleet member (``protocol.fleet.Identity``)
links over mTLS only, and enforces the fleet's access-control policy. Only process shells
import this module.
"""

from __future__ import annotations

import ipaddress
import json

import zenoh

from protocol.fleet import Identity, tls_settings
from protocol.run import SessionParams

DEFAULT_LISTEN = ("tcp/127.0.0.1:0",)  # loopback, a port the OS chooses
SECURE_LISTEN = ("tls/127.0.0.1:0",)  # the same, over mTLS
IP_PROTOCOLS = ("tcp", "udp", "tls")
SECURE_PROTOCOL = "tls"
LOCAL_SOCKET_PREFIX = "unixsock-stream/"


def loopback_host(host: str) -> bool:
    """Whether ``host`` (an IP address, ``[::1]`` or ``localhost``) is a loopback address."""
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host.removeprefix("[").removesuffix("]")).is_loopback
    except ValueError:
        return False


def _host_port(text: str) -> tuple[str, str]:
    host, sep, port = text.rpartition(":")
    if not sep or not port.isdigit() or int(port) > 65535:
        raise ValueError(f"expected HOST:PORT, got {text!r}")
    return host, port


def endpoint_problem(ep: str) -> str | None:
    """Why ``ep`` is not a loopback zenoh endpoint, or None."""
    if ep.startswith(LOCAL_SOCKET_PREFIX):
        return None if len(ep) > len(LOCAL_SOCKET_PREFIX) else "no socket path"
    proto, slash, rest = ep.partition("/")
    if not slash or proto not in IP_PROTOCOLS:
        return f"expected {'/'.join(IP_PROTOCOLS)}/HOST:PORT or {LOCAL_SOCKET_PREFIX}PATH"
    address, _, config = rest.partition("#")
    address = address.partition("?")[0]  # endpoint metadata says nothing about the host
    try:
        host, _ = _host_port(address)
        if not loopback_host(host):
            return f"host {host!r} is not loopback (127.0.0.0/8 or [::1])"
        for option in filter(None, config.split(";")):
            name, _, value = option.partition("=")
            if name == "bind" and not loopback_host(_host_port(value)[0]):
                return f"bind address {value!r} is not loopback"
    except ValueError as e:
        return str(e)
    return None


def check_endpoint(ep: str, allow_any_host: bool = False) -> str:
    if not isinstance(ep, str) or "/" not in ep:
        raise ValueError(f"bad zenoh endpoint {ep!r}: expected e.g. tcp/127.0.0.1:7447")
    problem = None if allow_any_host else endpoint_problem(ep)
    if problem is not None:
        raise ValueError(f"endpoint {ep!r} refused: {problem}")
    return ep


def default_listen(identity: Identity | None) -> tuple[str, ...]:
    return DEFAULT_LISTEN if identity is None else SECURE_LISTEN


def make_config(
    listen=DEFAULT_LISTEN,
    connect=(),
    allow_any_host=False,
    params: SessionParams = SessionParams(),
    identity: Identity | None = None,
) -> "zenoh.Config":
    """A peer-mode config: multicast scouting off, explicit endpoints, ``params``' gossip,
    lease, shared memory and largest message; with an ``identity``, mTLS links only and the
    fleet's policy."""
    listen = [check_endpoint(e, allow_any_host) for e in listen]
    connect = [check_endpoint(e, allow_any_host) for e in connect]
    if identity is not None:
        for ep in (*listen, *connect):
            if not ep.startswith(f"{SECURE_PROTOCOL}/"):
                raise ValueError(
                    f"endpoint {ep!r} refused: a fleet session links over {SECURE_PROTOCOL}/ only"
                )
    c = zenoh.Config()
    c.insert_json5("mode", '"peer"')
    c.insert_json5("scouting/multicast/enabled", "false")
    c.insert_json5("scouting/gossip/enabled", json.dumps(params.gossip))
    c.insert_json5("listen/endpoints", json.dumps(listen))
    c.insert_json5("connect/endpoints", json.dumps(connect))
    c.insert_json5("adminspace/enabled", "true")  # to read back the port the OS picked
    c.insert_json5("transport/link/tx/lease", str(int(params.lease_ms)))
    c.insert_json5("transport/unicast/open_timeout", str(int(params.open_timeout_ms)))
    c.insert_json5("transport/shared_memory/enabled", json.dumps(params.shared_memory))
    c.insert_json5("transport/link/rx/max_message_size", str(int(params.max_message_bytes)))
    for path, value in (tls_settings(identity) if identity is not None else {}).items():
        c.insert_json5(path, json.dumps(value))
    if json.loads(c.get_json("scouting/multicast/enabled")) is not False:
        raise RuntimeError("zenoh config kept multicast scouting on")
    return c


def add_endpoint_arguments(parser) -> None:
    """A process shell's ``--connect`` and ``--listen`` (zenoh endpoints, checked when the
    session opens)."""
    parser.add_argument(
        "--connect",
        action="append",
        default=[],
        metavar="ENDPOINT",
        help="zenoh endpoint to connect to, e.g. tcp/127.0.0.1:7447 (repeatable)",
    )
    parser.add_argument(
        "--listen",
        action="append",
        default=None,
        metavar="ENDPOINT",
        help=f"zenoh endpoint to listen on (repeatable; default {DEFAULT_LISTEN[0]}, a port the OS chooses)",
    )


def endpoint_argv(listen, connect) -> list[str]:
    """The ``--listen`` and ``--connect`` arguments of a process shell's command line."""
    return [
        *(a for ep in listen for a in ("--listen", ep)),
        *(a for ep in connect for a in ("--connect", ep)),
    ]


def open_session(
    listen=DEFAULT_LISTEN,
    connect=(),
    allow_any_host=False,
    params: SessionParams = SessionParams(),
    identity: Identity | None = None,
):
    return zenoh.open(make_config(listen, connect, allow_any_host, params, identity))


def locators(session, timeout: float = 2.0) -> list[str]:
    """The endpoints this session really listens on (e.g. ``tcp/127.0.0.1:41215``)."""
    for r in session.get(f"@/{session.zid()}/peer", timeout=timeout):
        if r.ok is not None:
            return list(json.loads(r.ok.payload.to_bytes())["locators"])
    raise RuntimeError("zenoh admin space did not report this session's locators")


def liveliness_change(sample) -> tuple[str, bool]:
    """(name, present) of a liveliness sample on ``.../alive/<name>``: PUT = appeared."""
    return str(sample.key_expr).rsplit("/", 1)[-1], sample.kind == zenoh.SampleKind.PUT
