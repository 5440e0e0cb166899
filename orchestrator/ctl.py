"""``clusterslam ctl RUN_DIR ACTION TARGET ...``: act on a running fleet by hand.

The run's orchestrator writes ``RUN_DIR/control.json`` (its run id and its hub's loopback
endpoint; a ``--secure`` run also its fleet directory, whose orchestrator certificate ctl
links with; a ``--netns`` run also its pid, whose network namespace ctl enters with ``nsenter
-t PID -n``) while it runs; ctl connects there and asks the orchestrator's control queryable
(``keys.control``) for a chaos action (``protocol.chaos``), which it takes at its next look
at the run::

    kill | restart | start ROBOT        freeze ROBOT --for S
    cut A:B --for S                     loss A:B P [--for S]   (P in [0, 1]; no --for: open)
    partition A,B/C,D --for S           spawn ROBOT --at X,Y,THETA   (a new robot, world frame)
    restart world                       (the world process killed and started again: it resumes)

Prints the orchestrator's answer; exit 0 when taken, 2 on bad input (malformed, or refused:
a robot not of the fleet, a spawn of one that is or into a wall), 1 when unanswered.
"""

from __future__ import annotations

import datetime
import json
import os
import sys
import time
from pathlib import Path

from orchestrator.netns import namespace_of
from protocol import codec
from protocol.chaos import ACTIONS, CONTROL_FILE, control_action
from protocol.fleet import ORCHESTRATOR, Identity, check_member_files
from protocol.keys import Keys
from protocol.messages import Control, ControlReply
from protocol.net import Links, open_session
from protocol.params import require
from protocol.schema import ProtocolError

MATCH_WAIT_S = 5.0  # wall s to find the orchestrator's queryable


def add_arguments(p) -> None:
    p.add_argument(
        "run_dir", metavar="RUN_DIR", type=Path, help="the --out folder of a running `clusterslam run`"
    )
    p.add_argument("action", choices=ACTIONS, help="what to do")
    p.add_argument(
        "target",
        metavar="TARGET",
        help="a robot (r3), a pair (r1:r2), sides (r1,r2/r3,r4) or world (restart world)",
    )
    p.add_argument("value", metavar="P", nargs="?", help="a loss's fraction of packets lost, in [0, 1]")
    p.add_argument(
        "--for", dest="for_s", type=float, default=0.0, metavar="SEC", help="sim seconds the action lasts"
    )
    p.add_argument(
        "--at", metavar="X,Y,THETA", help="a spawn's pose (m, m, rad; world frame); --at=-1,2,0 when X < 0"
    )
    p.add_argument(
        "--timeout", type=float, default=10.0, metavar="SEC", help="wall seconds to wait for the answer"
    )


def _numbers(text: str | None, n: int, where: str) -> tuple[float, ...]:
    try:
        values = tuple(float(v) for v in (text or "").split(","))
    except ValueError:
        values = ()
    require(len(values) == n, f"{where}: expected {n} comma-separated numbers, got {text!r}")
    return values


def control_of(args) -> Control:
    """The Control message the command line asks for; ParamsError (one line naming the
    field) if it is malformed."""
    require(
        (args.value is not None) == (args.action == "loss"),
        "P: a loss takes its fraction P" if args.action == "loss" else f"P: a {args.action} takes no P",
    )
    require(args.at is None or args.action == "spawn", "--at: only a spawn takes a pose")
    loss = _numbers(args.value, 1, "P")[0] if args.action == "loss" else 0.0
    pose = _numbers(args.at, 3, "--at") if args.action == "spawn" else (0.0, 0.0, 0.0)
    control_action(args.action, args.target, args.for_s, loss, pose)  # checked here first
    return Control(args.action, args.target, args.for_s, loss, pose)


def _error(text: str) -> int:
    print(f"clusterslam ctl: error: {text}", file=sys.stderr)
    return 2


def main(args) -> int:
    try:
        request = codec.encode(control_of(args))
        info = json.loads((args.run_dir / CONTROL_FILE).read_text())
        keys, endpoint = Keys(info["run"]), str(info["endpoint"])
        identity = orchestrator_identity(info.get("fleet"))
        netns_pid = info.get("netns_pid")  # a --netns run: ctl must be in its namespace
        outside = netns_pid is not None and namespace_of() != namespace_of(int(netns_pid))
    except FileNotFoundError as e:
        if e.filename is not None and "/proc/" in str(e.filename):
            return _error(f"{args.run_dir}: its run is gone ({e.filename})")
        return _error(f"{args.run_dir}: no fleet runs there (no {CONTROL_FILE})")
    except (OSError, ValueError, KeyError, TypeError) as e:  # ParamsError and ProtocolError too
        return _error(str(e))
    if outside:
        _enter_run_namespace(args, int(netns_pid))  # does not return
    # a client of the run's router where the run's processes are (a --secure --netns run)
    links = Links(client=bool(info.get("client")))
    session = open_session(connect=[endpoint], identity=identity, links=links)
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
            if not answer.ok:
                return _error(f"refused: {answer.text}")
            print(f"clusterslam ctl: {answer.text}")
            return 0
        print(f"clusterslam ctl: error: the fleet of {args.run_dir} did not answer", file=sys.stderr)
        return 1
    finally:
        session.close()


def orchestrator_identity(fleet: str | None) -> Identity | None:
    """A secure run's orchestrator certificate, which ctl links with; None in a plain run."""
    if fleet is None:
        return None
    return check_member_files(Path(fleet), ORCHESTRATOR, datetime.datetime.now(datetime.timezone.utc))


def _enter_run_namespace(args, pid: int) -> None:
    """Run this ctl again inside the network namespace of the run's orchestrator ``pid``."""
    argv = [sys.executable, "-m", "orchestrator.cli", "ctl", str(args.run_dir), args.action, args.target]
    argv += [args.value] if args.value is not None else []
    argv += ["--for", str(args.for_s), "--timeout", str(args.timeout)]
    argv += [f"--at={args.at}"] if args.at is not None else []
    os.execvp("nsenter", ["nsenter", "-t", str(pid), "-n", "--", *argv])
