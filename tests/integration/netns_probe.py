"""Run inside a secure --netns run's namespace (``nsenter -t PID -n``) by test_netns.py: what
listens and links there, and what a stranger, a member of another fleet and a member of the
run's own fleet get from its router (the member also puts stops, which only the orchestrator
may). Prints one JSON object. Every wait is bounded."""

import argparse
import datetime
import json
import subprocess
import sys
import time
from pathlib import Path

import zenoh

from protocol import codec
from protocol.fleet import check_member_files
from protocol.keys import Keys
from protocol.messages import Stop
from protocol.net import Links, make_config

LISTEN_S = 3.0  # wall s a session that opened listens for deliveries
INSIDER_WAIT_S = 15.0  # wall s the run's own member has to hear a beacon
FORGED_PUTS = 5  # stops the run's own member r3 puts: only the orchestrator may


def _ss(*flags: str) -> list[list[str]]:
    out = subprocess.run(["ss", *flags], check=True, capture_output=True, text=True, timeout=10).stdout
    return [line.split() for line in out.splitlines() if line.strip()]


def _try(config: "zenoh.Config", key: str, wait_s: float, forge=None) -> dict:
    """Open a session with ``config``, subscribe to ``key`` and count what arrives in ``wait_s``
    (at most; the first delivery ends the wait), then put ``forge`` (key, payload) a few
    times if given; ``refused`` if the session cannot open."""
    try:
        session = zenoh.open(config)
    except zenoh.ZError as e:
        return {"refused": str(e).splitlines()[0], "heard": 0}
    heard = []
    sub = session.declare_subscriber(key, lambda s: heard.append(str(s.key_expr)))
    deadline = time.monotonic() + wait_s
    while not heard and time.monotonic() < deadline:
        time.sleep(0.05)
    peers = len(list(session.info.peers_zid())) + len(list(session.info.routers_zid()))
    for _ in range(FORGED_PUTS if forge else 0):
        session.put(*forge)
        time.sleep(0.05)
    sub.undeclare()
    session.close()
    return {"refused": None, "heard": len(heard), "linked_to": peers}


def _without_certificate(fleet: Path, endpoint: str, client: bool) -> "zenoh.Config":
    """Trusts the fleet's CA, presents no certificate of its own."""
    c = make_config(listen=[], connect=[endpoint], links=Links(client=client))
    c.insert_json5("transport/link/tls/root_ca_certificate", json.dumps(str(fleet / "ca.pem")))
    return c


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--fleet", type=Path, required=True)
    p.add_argument("--other-fleet", type=Path, required=True)
    p.add_argument("--run", required=True)
    p.add_argument("--endpoint", required=True)
    args = p.parse_args()
    keys, now = Keys(args.run), datetime.datetime.now(datetime.timezone.utc)
    everything, beacons = f"{keys.prefix}/**", keys.beacon("r1")
    result = {
        "listeners": [parts[3] for parts in _ss("-tlnH")],
        "links": [(parts[3], parts[4]) for parts in _ss("-tnH") if parts[0] == "ESTAB"],
        "stranger_client": _try(_without_certificate(args.fleet, args.endpoint, True), everything, LISTEN_S),
        "stranger_peer": _try(_without_certificate(args.fleet, args.endpoint, False), everything, LISTEN_S),
    }
    for name, fleet, member in (
        ("other_fleet", args.other_fleet, "orchestrator"),
        ("insider", args.fleet, "r3"),
    ):
        identity = check_member_files(fleet, member, now)
        config = make_config(connect=[args.endpoint], identity=identity, links=Links(client=True))
        stop = (keys.stop, codec.encode(Stop("forged by r3", now=True)))
        result[name] = _try(config, beacons, INSIDER_WAIT_S if name == "insider" else LISTEN_S, stop)
    json.dump(result, sys.stdout)


if __name__ == "__main__":
    main()
