"""``clusterslam router``: a zenoh router for a site (zenoh-python's session in router mode).

The robots, the world and the orchestrator of a site link to it as clients (``--client``,
or a ``--secure --netns`` run's plan) and it routes between them: zenoh peers that are not
linked to each other are not routed for (peers do not relay). In a fleet (``--fleet DIR``) it
links over mTLS with the fleet's router certificate and enforces the fleet's access-control
policy on what each member sends it: it is where a site's policy holds, and its members take
from it what it forwards (``protocol.fleet.access_policy``). Its endpoints follow the rules
of ``protocol.net``. It runs until SIGTERM or SIGINT (or, with ``--exit-with-parent``, its
parent's death).
"""

from __future__ import annotations

import datetime
import sys
import time
from dataclasses import dataclass, replace
from pathlib import Path

from protocol.fleet import ROUTER, check_member_files
from protocol.lifetime import (
    StopSignal,
    add_exit_with_parent_argument,
    dump_stacks_on_request,
    exit_with_parent_argv,
    parent_watch_of,
)
from protocol.net import add_endpoint_arguments, endpoint_argv, links_of, locators, open_session
from protocol.params import Params, positive
from protocol.run import SessionParams


@dataclass(frozen=True)
class RouterParams(Params):
    """A site router's own settings (its links are the command line's)."""

    name: str = ROUTER  # its member name in the fleet (fleet_keys.KeysParams.router)
    poll_s: float = positive(0.5)  # wall s between its looks at its parent (--exit-with-parent)


def add_arguments(p) -> None:
    add_endpoint_arguments(p, client=False)
    p.add_argument(
        "--fleet",
        type=Path,
        metavar="DIR",
        help="the fleet directory (`clusterslam keys init`): link over mTLS with its router's "
        "certificate and enforce the fleet's access control (implies --secure)",
    )
    p.add_argument("--secure", action="store_true", help="link over mTLS (needs --fleet)")
    p.add_argument("--name", default=RouterParams.name, help="the router's member name in the fleet")
    add_exit_with_parent_argument(p)


def router_argv(listen, fleet: str | None) -> list[str]:
    """The command line of a run's router, listening on ``listen``, with ``fleet``'s identity."""
    return [*endpoint_argv(listen, ()), *(["--fleet", fleet] if fleet else []), *exit_with_parent_argv()]


def main(args) -> int:
    params = RouterParams(name=args.name)
    try:
        if args.secure and args.fleet is None:
            raise ValueError("--secure needs the fleet directory (--fleet DIR)")
        now = datetime.datetime.now(datetime.timezone.utc)
        identity = None if args.fleet is None else check_member_files(args.fleet, params.name, now)
        session = open_session(
            params=replace(SessionParams(), mode="router"), identity=identity, links=links_of(args)
        )
    except ValueError as e:  # FleetError too
        print(f"clusterslam router: error: {e}", file=sys.stderr)
        return 2
    dump_stacks_on_request()
    stop = StopSignal().install()
    parent = parent_watch_of(args)
    try:
        secure = f", fleet {args.fleet}" if identity is not None else ""
        print(f"router: listening on {', '.join(locators(session))}{secure}", file=sys.stderr, flush=True)
        while stop.name is None and not (parent is not None and parent.gone()):
            time.sleep(params.poll_s)
        print("router: stopped", file=sys.stderr, flush=True)
        return 0
    finally:
        session.close()
        stop.restore()


if __name__ == "__main__":
    import argparse

    parser = argparse.ArgumentParser(prog="python3 -m orchestrator.router", description=__doc__)
    add_arguments(parser)
    sys.exit(main(parser.parse_args()))
