"""Zenoh sessions under the project's rules, the one place that builds a zenoh config.

The rules, checked before any session opens (a ValueError of one line otherwise):
- multicast scouting is off, unless an interface is named (``multicast_interface``);
- every endpoint is explicit: ``PROTO/HOST:PORT`` (PROTO ``tcp``, ``udp``, ``tls`` or
  ``quic``; port 0 lets the OS choose) or ``unixsock-stream/PATH``;
- HOST (and a ``#bind=HOST:PORT`` option, a link's own source address) is loopback
  (127.0.0.0/8, ``[::1]``, ``localhost``), or the link is ``tls/`` or ``quic/`` with mTLS
  (a fleet certificate both ways), or ``insecure`` was asked for explicitly (``--insecure``).
A session of a fleet member (``protocol.fleet.Identity``) links over mTLS only and enforces
the fleet's access-control policy. A zenoh config file (``--zenoh-config``, JSON5 as zenoh
reads it) is the base: the project's settings (mode, scouting, endpoints, ``SessionParams``,
mTLS and access control) go over it, and it may not break a rule (a ValueError naming the
file). Only process shells import this module.
"""

from __future__ import annotations

import ipaddress
import json
import re
from dataclasses import dataclass
from pathlib import Path

import zenoh

from protocol.fleet import Identity, tls_settings
from protocol.run import SessionParams

DEFAULT_LISTEN = ("tcp/127.0.0.1:0",)  # loopback, a port the OS chooses
SECURE_LISTEN = ("tls/127.0.0.1:0",)  # the same, over mTLS
IP_PROTOCOLS = ("tcp", "udp", "tls", "quic")
SECURE_PROTOCOLS = ("tls", "quic")  # the links mTLS protects (zenoh's transport/link/tls keys)
LOCAL_SOCKET_PREFIX = "unixsock-stream/"
TLS = "transport/link/tls"
MTLS_FILES = ("root_ca_certificate", "listen_certificate", "listen_private_key", "connect_certificate")


@dataclass(frozen=True)
class Links:
    """Where and how a process's session links (its command line: ``add_endpoint_arguments``)."""

    listen: tuple[str, ...] | None = None  # None: the config file's, else ``default_listen``
    connect: tuple[str, ...] | None = None  # None: the config file's, else none
    zenoh_config: str = ""  # a zenoh config file (JSON5), the base of the session's config
    insecure: bool = False  # off-loopback endpoints may link without mTLS
    multicast_interface: str = ""  # multicast scouting on this interface only; empty: off
    client: bool = False  # a client of one router (its --connect), whatever the run's mode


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


def endpoint_problem(ep: str, mtls: bool = False, insecure: bool = False) -> str | None:
    """Why ``ep`` breaks the rules, or None: an off-loopback host or bind address needs a
    ``tls/`` or ``quic/`` link with ``mtls``, or ``insecure``."""
    if not isinstance(ep, str) or "/" not in ep:
        return "expected e.g. tcp/127.0.0.1:7447"
    if ep.startswith(LOCAL_SOCKET_PREFIX):
        return None if len(ep) > len(LOCAL_SOCKET_PREFIX) else "no socket path"
    proto, _, rest = ep.partition("/")
    if proto not in IP_PROTOCOLS:
        return f"expected {'/'.join(IP_PROTOCOLS)}/HOST:PORT or {LOCAL_SOCKET_PREFIX}PATH"
    address, _, config = rest.partition("#")
    address = address.partition("?")[0]  # endpoint metadata says nothing about the host
    try:
        hosts = [("host", _host_port(address)[0])]
        for option in filter(None, config.split(";")):
            name, _, value = option.partition("=")
            if name == "bind":
                hosts.append(("bind address", _host_port(value)[0]))
    except ValueError as e:
        return str(e)
    off_loopback = [(what, host) for what, host in hosts if not loopback_host(host)]
    if not off_loopback or insecure or (proto in SECURE_PROTOCOLS and mtls):
        return None
    what, host = off_loopback[0]
    return (
        f"{what} {host!r} is not loopback (127.0.0.0/8 or [::1]): off-loopback links must be "
        f"{' or '.join(p + '/' for p in SECURE_PROTOCOLS)} with mTLS (a fleet certificate), or --insecure"
    )


def check_endpoint(ep: str, mtls: bool = False, insecure: bool = False) -> str:
    problem = endpoint_problem(ep, mtls, insecure)
    if problem is not None:
        raise ValueError(f"endpoint {ep!r} refused: {problem}")
    return ep


def default_listen(identity: Identity | None) -> tuple[str, ...]:
    return DEFAULT_LISTEN if identity is None else SECURE_LISTEN


def _read(config: "zenoh.Config", path: str):
    return json.loads(config.get_json(path))


def _mode_endpoints(value, mode: str) -> list[str] | None:
    """A file's ``listen/endpoints`` or ``connect/endpoints``: a list, or one per mode."""
    if isinstance(value, dict):
        value = value.get(mode)
    return None if value is None else list(value)


def _base_config(path: str, mode: str) -> tuple["zenoh.Config", list[str] | None, list[str] | None]:
    """(the config in file ``path``, its listen and connect endpoints for ``mode`` or None);
    a ValueError naming the file if it is unreadable, malformed or breaks a rule here."""
    try:
        Path(path).read_text()
        config = zenoh.Config.from_file(path)
    except (OSError, UnicodeDecodeError) as e:
        raise ValueError(f"{path}: cannot read the zenoh config: {e}") from None
    except zenoh.ZError as e:  # a JSON5 or zenoh error of several lines: where and what
        lines = [line.strip() for line in str(e).splitlines() if line.strip()]
        said = [line for line in lines if line.startswith(("-->", "="))] or lines[:1]
        said = re.sub(r" at \S+\.rs:\d+\.?$", "", " ".join(said))  # zenoh's source file and line
        raise ValueError(f"{path}: not a zenoh config: {said}") from None
    file_mode = _read(config, "mode")
    if file_mode is not None and file_mode != mode:
        raise ValueError(f"{path}: mode {file_mode!r}: this command's session is a {mode}")
    if _read(config, "scouting/multicast/enabled"):
        raise ValueError(
            f"{path}: scouting/multicast/enabled is true: multicast scouting stays off unless an "
            "interface is named (--multicast-interface NAME)"
        )
    defaults = zenoh.Config()  # what zenoh reads when the file says nothing: not the file's
    listen, connect = (
        _mode_endpoints(value, mode) if value != _read(defaults, key) else None
        for key in ("listen/endpoints", "connect/endpoints")
        for value in [_read(config, key)]
    )
    return config, listen, connect


def _has_mtls(config: "zenoh.Config") -> bool:
    """Whether the config's TLS links present and check certificates both ways."""
    return _read(config, f"{TLS}/enable_mtls") is True and all(
        _read(config, f"{TLS}/{name}") for name in MTLS_FILES
    )


def _pick(*choices) -> tuple[list[str] | None, str]:
    """(the first of ``choices``' endpoints that is not None, its error prefix), or None."""
    return next(((list(eps), prefix) for eps, prefix in choices if eps is not None), (None, ""))


def make_config(
    listen=None,
    connect=None,
    params: SessionParams = SessionParams(),
    identity: Identity | None = None,
    links: Links = Links(),
) -> "zenoh.Config":
    """A ``params.mode`` config under the rules: ``listen`` and ``connect`` (None:
    ``links``' own, then its config file's; no listen: ``default_listen``; a client listens
    on nothing), ``params``' gossip, lease, shared memory and largest message; with an
    ``identity``, mTLS links only and the fleet's policy. ValueError (one line) if a rule
    is broken."""
    mode = "client" if links.client else params.mode
    c, file_listen, file_connect = (
        _base_config(links.zenoh_config, mode) if links.zenoh_config else (zenoh.Config(), None, None)
    )
    where = f"{links.zenoh_config}: "  # a rule broken by the file's endpoints names it
    listen, listen_prefix = _pick((listen, ""), (links.listen, ""), (file_listen, where))
    connect, connect_prefix = _pick((connect, ""), (links.connect, ""), (file_connect, where))
    if mode == "client" and listen:
        raise ValueError(f"{listen_prefix}a client session listens on nothing, got {listen}")
    if listen is None:
        listen = [] if mode == "client" else list(default_listen(identity))
    connect = connect or []
    c.insert_json5("mode", json.dumps(mode))
    c.insert_json5("scouting/multicast/enabled", json.dumps(bool(links.multicast_interface)))
    if links.multicast_interface:
        c.insert_json5("scouting/multicast/interface", json.dumps(links.multicast_interface))
    c.insert_json5("scouting/gossip/enabled", json.dumps(params.gossip))
    c.insert_json5("adminspace/enabled", "true")  # to read back the port the OS picked
    c.insert_json5("transport/link/tx/lease", str(int(params.lease_ms)))
    c.insert_json5("transport/unicast/open_timeout", str(int(params.open_timeout_ms)))
    c.insert_json5("transport/shared_memory/enabled", json.dumps(params.shared_memory))
    c.insert_json5("transport/link/rx/max_message_size", str(int(params.max_message_bytes)))
    for path, value in (tls_settings(identity) if identity is not None else {}).items():
        c.insert_json5(path, json.dumps(value))
    mtls = _has_mtls(c)
    for key, endpoints, prefix in (("listen", listen, listen_prefix), ("connect", connect, connect_prefix)):
        for ep in endpoints:
            problem = endpoint_problem(ep, mtls, links.insecure)
            if problem is None and identity is not None and ep.partition("/")[0] not in SECURE_PROTOCOLS:
                problem = f"a fleet session links over {' or '.join(p + '/' for p in SECURE_PROTOCOLS)} only"
            if problem is not None:
                raise ValueError(f"{prefix}{key} endpoint {ep!r} refused: {problem}")
        c.insert_json5(f"{key}/endpoints", json.dumps(endpoints))
    if _read(c, "scouting/multicast/enabled") is not bool(links.multicast_interface):
        raise RuntimeError("zenoh config kept multicast scouting on")
    return c


def add_endpoint_arguments(parser, client: bool = True) -> None:
    """A process shell's ``--connect``, ``--listen``, ``--zenoh-config``, ``--insecure``,
    ``--multicast-interface`` and (``client``) ``--client`` (``links_of``; checked before the
    session opens)."""
    parser.add_argument(
        "--connect",
        action="append",
        default=None,
        metavar="ENDPOINT",
        help="zenoh endpoint to connect to, e.g. tcp/127.0.0.1:7447 (repeatable)",
    )
    parser.add_argument(
        "--listen",
        action="append",
        default=None,
        metavar="ENDPOINT",
        help=f"zenoh endpoint to listen on (repeatable; default {DEFAULT_LISTEN[0]}, a port the OS chooses, "
        f"or {SECURE_LISTEN[0]} in a fleet)",
    )
    parser.add_argument(
        "--zenoh-config",
        default=Links.zenoh_config,
        metavar="FILE",
        help="a zenoh config file (JSON5) under the project's rules: --listen and --connect replace its "
        "endpoints; multicast stays off; off-loopback endpoints must be tls/ or quic/ with mTLS",
    )
    parser.add_argument(
        "--insecure",
        action="store_true",
        help="allow off-loopback endpoints without mTLS (plain tcp/udp across hosts: anyone on the "
        "network can read and inject)",
    )
    parser.add_argument(
        "--multicast-interface",
        default=Links.multicast_interface,
        metavar="NAME",
        help="turn zenoh's multicast scouting on, on this network interface only (default: off)",
    )
    if client:
        parser.add_argument(
            "--client",
            action="store_true",
            help="link as a zenoh client of one router (`clusterslam router`, its --connect endpoint)",
        )


def links_of(args) -> Links:
    """The ``Links`` of a command line with ``add_endpoint_arguments``."""
    return Links(
        listen=None if args.listen is None else tuple(args.listen),
        connect=None if args.connect is None else tuple(args.connect),
        zenoh_config=args.zenoh_config,
        insecure=args.insecure,
        multicast_interface=args.multicast_interface,
        client=getattr(args, "client", False),
    )


def endpoint_argv(listen, connect) -> list[str]:
    """The ``--listen`` and ``--connect`` arguments of a process shell's command line."""
    return [
        *(a for ep in listen for a in ("--listen", ep)),
        *(a for ep in connect for a in ("--connect", ep)),
    ]


def open_session(
    listen=None,
    connect=None,
    params: SessionParams = SessionParams(),
    identity: Identity | None = None,
    links: Links = Links(),
):
    return zenoh.open(make_config(listen, connect, params, identity, links))


def locators(session, timeout: float = 2.0) -> list[str]:
    """The endpoints this session really listens on (e.g. ``tcp/127.0.0.1:41215``)."""
    for r in session.get(f"@/{session.zid()}/*", timeout=timeout):  # /peer, /client or /router
        if r.ok is not None and str(r.ok.key_expr).rsplit("/", 1)[-1] in ("peer", "client", "router"):
            return list(json.loads(r.ok.payload.to_bytes())["locators"])
    raise RuntimeError("zenoh admin space did not report this session's locators")


def liveliness_change(sample) -> tuple[str, bool]:
    """(name, present) of a liveliness sample on ``.../alive/<name>``: PUT = appeared."""
    return str(sample.key_expr).rsplit("/", 1)[-1], sample.kind == zenoh.SampleKind.PUT
