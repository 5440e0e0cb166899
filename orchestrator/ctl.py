"""``clusterslam ctl RUN_DIR ACTION ROBOT``: act on a running fleet by hand.

The run's orchestrator writes ``RUN_DIR/control.json`` (its run id and its hub's loopback
endpoint; a ``--netns`` run also its pid, whose network namespace ctl enters with
``nsenter -t PID -n``) while it runs; ctl connects there and asks the orchestrator's control queryable
(``keys.control``) to ``kill``, ``restart``, ``start`` or ``freeze --for S`` a robot's agent,
which it takes as a chaos action at its next look at the run. Prints the orchestrator's
answer; exit 0 when taken, 1 when refused or unanswered, 2 on bad input.
"""

from __future__ import annotations

import json
import os
import sys
import time
from pathlib import Path

from orchestrator.netns import namespace_of
from protocol import codec
from protocol.chaos import CONTROL_ACTIONS, CONTROL_FILE
from protocol.keys import Keys
from protocol.messages import Control, ControlReply
from protocol.net import open_session
from protocol.schema import ProtocolError, robot_id

MATCH_WAIT_S = 5.0  # wall s to find the orchestrator's queryable


def add_arguments(p) -> None:
    p.add_argument(
        "run_dir", metavar="RUN_DIR", type=Path, help="the --out folder of a running `clusterslam run`"
    )
    p.add_argument("action", choices=CONTROL_ACTIONS, help="what to do to the robot's agent")
    p.add_argument("robot", metavar="ROBOT", help="the robot, e.g. r3")
    p.add_argument(
        "--for", dest="for_s", type=float, default=0.0, metavar="SEC", help="sim seconds a freeze lasts"
    )
    p.add_argument(
        "--timeout", type=float, default=10.0, metavar="SEC", help="wall seconds to wait for the answer"
    )


def main(args) -> int:
    try:
        robot_id(args.robot, "ROBOT")
        info = json.loads((args.run_dir / CONTROL_FILE).read_text())
        keys, endpoint = Keys(info["run"]), str(info["endpoint"])
        request = codec.encode(Control(args.action, args.robot, args.for_s))
        netns_pid = info.get("netns_pid")  # a --netns run: ctl must be in its namespace
        outside = netns_pid is not None and namespace_of() != namespace_of(int(netns_pid))
    except FileNotFoundError as e:
        if e.filename is not None and "/proc/" in str(e.filename):
            print(f"clusterslam ctl: error: {args.run_dir}: its run is gone ({e.filename})", file=sys.stderr)
            return 2
        print(
            f"clusterslam ctl: error: {args.run_dir}: no fleet runs there (no {CONTROL_FILE})",
            file=sys.stderr,
        )
        return 2
    except (OSError, ValueError, KeyError, TypeError) as e:  # ProtocolError too
        print(f"clusterslam ctl: error: {e}", file=sys.stderr)
        return 2
    if outside:
        _enter_run_namespace(args, int(netns_pid))  # does not return
    session = open_session(connect=[endpoint])
    try:
        querier = session.declare_querier(keys.control, timeout=args.timeout)
        deadline = time.monotonic() + MATCH_WAIT_S
        while not querier.matching_status.matching and time.monotonic() < deadline:
            time.sleep(0.01)
        for reply in querier.get(payload=request):
            if reply.ok is None:
                continue
            try:
                answer = codec.decode(reply.ok.payload.to_bytes(), ControlReply)
            except ProtocolError as e:
                print(f"clusterslam ctl: error: a bad answer: {e}", file=sys.stderr)
                return 1
            print(f"clusterslam ctl: {'' if answer.ok else 'refused: '}{answer.text}")
            return 0 if answer.ok else 1
        print(f"clusterslam ctl: error: the fleet of {args.run_dir} did not answer", file=sys.stderr)
        return 1
    finally:
        session.close()


def _enter_run_namespace(args, pid: int) -> None:
    """Run this ctl again inside the network namespace of the run's orchestrator ``pid``."""
    argv = [sys.executable, "-m", "orchestrator.cli", "ctl", str(args.run_dir), args.action, args.robot]
    argv += ["--for", str(args.for_s), "--timeout", str(args.timeout)]
    os.execvp("nsenter", ["nsenter", "-t", str(pid), "-n", "--", *argv])
