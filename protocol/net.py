"""Loopback-safe zenoh sessions, the one place that builds a zenoh config.

Multicast scouting is always off and endpoints must be ``tcp/127.0.0.1:PORT`` (port 0 lets
the OS choose), ``tcp/[::1]:PORT`` or ``unixsock-stream/PATH``; anything else is refused with
a ValueError (``allow_any_host=True`` is for deliberate multi-host setups). Only process
shells import this module.
"""

from __future__ import annotations

import json

import zenoh

LOOPBACK_PREFIXES = ("tcp/127.0.0.1:", "tcp/localhost:", "tcp/[::1]:", "unixsock-stream/")
DEFAULT_LISTEN = ("tcp/127.0.0.1:0",)  # loopback, a port the OS chooses


def check_endpoint(ep: str, allow_any_host: bool = False) -> str:
    if not isinstance(ep, str) or "/" not in ep:
        raise ValueError(f"bad zenoh endpoint {ep!r}: expected e.g. tcp/127.0.0.1:7447")
    if not allow_any_host and not ep.startswith(LOOPBACK_PREFIXES):
        raise ValueError(f"endpoint {ep!r} is not loopback (tcp/127.0.0.1:PORT or unixsock-stream/PATH)")
    return ep


def make_config(
    listen=DEFAULT_LISTEN, connect=(), allow_any_host=False, lease_ms: int = 3000
) -> "zenoh.Config":
    """A peer-mode config: multicast scouting off, gossip on, explicit endpoints."""
    listen = [check_endpoint(e, allow_any_host) for e in listen]
    connect = [check_endpoint(e, allow_any_host) for e in connect]
    c = zenoh.Config()
    c.insert_json5("mode", '"peer"')
    c.insert_json5("scouting/multicast/enabled", "false")
    c.insert_json5("listen/endpoints", json.dumps(listen))
    c.insert_json5("connect/endpoints", json.dumps(connect))
    c.insert_json5("adminspace/enabled", "true")  # to read back the port the OS picked
    c.insert_json5("transport/link/tx/lease", str(int(lease_ms)))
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


def open_session(listen=DEFAULT_LISTEN, connect=(), allow_any_host=False):
    return zenoh.open(make_config(listen, connect, allow_any_host))


def locators(session, timeout: float = 2.0) -> list[str]:
    """The endpoints this session really listens on (e.g. ``tcp/127.0.0.1:41215``)."""
    for r in session.get(f"@/{session.zid()}/peer", timeout=timeout):
        if r.ok is not None:
            return list(json.loads(r.ok.payload.to_bytes())["locators"])
    raise RuntimeError("zenoh admin space did not report this session's locators")


def liveliness_change(sample) -> tuple[str, bool]:
    """(name, present) of a liveliness sample on ``.../alive/<name>``: PUT = appeared."""
    return str(sample.key_expr).rsplit("/", 1)[-1], sample.kind == zenoh.SampleKind.PUT
