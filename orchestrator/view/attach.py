"""``clusterslam view --run RUN``: the live page of a fleet that is already running, served
by this process beside it.

RUN is a running run's folder: its orchestrator keeps ``RUN/control.json`` there (the run
id and its hub's loopback endpoint, as ``clusterslam ctl`` finds it), and its
``params.toml`` tells the world (the truth's floor plan, the coverage). A fleet started by
hand (``clusterslam world`` and ``agent``) has no folder: RUN is then its run id, with
``--connect ENDPOINT`` where one of its processes listens, and ``--params FILE`` its params
file if the truth's floor plan should show.

This process opens its own zenoh session there and only listens (no releases, no commands,
no answers to ctl): the page shows what the fleet publishes from now on (a merge or an
event before it attached is not there; the deaths, kills and faults the run's orchestrator
records are not published, the liveliness of the processes is). It waits at most
``view.attach_timeout_s`` to hear a process of the fleet (else one line, exit 2), serves the
page until Ctrl-C or until no process of the fleet is left for as long (exit 0). A
``--netns`` run's fleet is in its own network namespace: watch it with ``run --view``.
"""

from __future__ import annotations

import json
import re
import signal
import sys
import time
from dataclasses import dataclass
from pathlib import Path

from orchestrator.ctl import orchestrator_identity
from orchestrator.observer import Observer
from orchestrator.params import fleet_defaults
from orchestrator.report import CoverageCurve, Scorer
from orchestrator.view import VIEW_FLAGS
from orchestrator.view.feed import Feed
from orchestrator.view.server import ViewError, ViewServer
from protocol import codec
from protocol.chaos import CONTROL_FILE
from protocol.flags import add_flags, add_params_argument, with_flags
from protocol.keys import RUN_RE, Keys
from protocol.messages import MapSnapshot
from protocol.params import ParamsError, load_sections
from protocol.schema import ProtocolError
from worldsim.floorplan import FloorPlanError, load_world

POLL_S = 0.2  # wall s between looks at the fleet's map snapshots


class AttachError(Exception):
    """No fleet to attach to (one line)."""


@dataclass(frozen=True)
class Target:
    run_id: str
    endpoint: str
    folder: Path | None  # the run folder, None for a fleet started by hand
    fleet: str | None  # a secure run's fleet directory


def add_arguments(p) -> None:
    p.add_argument(
        "--run",
        required=True,
        metavar="RUN",
        help="a running run's folder (its control.json), or the run id of a fleet started by hand "
        "(with --connect)",
    )
    p.add_argument(
        "--connect", metavar="ENDPOINT", help="where a fleet started by hand listens, e.g. tcp/127.0.0.1:7447"
    )
    add_params_argument(p)
    add_flags(p, VIEW_FLAGS, fleet_defaults().sections())


def find_target(run: str, connect: str | None) -> Target:
    """The fleet RUN names: a run folder's control.json, or a run id with ``connect``."""
    folder = Path(run)
    control = folder / CONTROL_FILE
    if control.is_file():
        try:
            info = json.loads(control.read_text())
            target = Target(str(info["run"]), connect or str(info["endpoint"]), folder, info.get("fleet"))
        except (OSError, ValueError, KeyError, TypeError) as e:
            raise AttachError(f"{control}: unreadable ({e})") from None
        if info.get("netns_pid") is not None:
            raise AttachError(
                f"{run}: a --netns run's fleet is in its own network namespace; "
                "watch it with `run --netns --view`"
            )
        return target
    if connect is None or not RUN_RE.match(run):
        raise AttachError(
            f"{run}: no running run there (no {CONTROL_FILE}); "
            "a fleet started by hand: give its run id and --connect"
        )
    return Target(run, connect, None, None)


def _params(args, target: Target):
    """(the fleet's params, whether a params file told them): the run folder's params.toml,
    then ``--params``, then the flags."""
    files = (
        [target.folder / "params.toml"] if target.folder and (target.folder / "params.toml").is_file() else []
    )
    files += [args.params] if args.params else []
    sections = fleet_defaults().sections()
    for file in files:
        sections = load_sections(file, sections)
    return with_flags(sections, args, VIEW_FLAGS), bool(files)


def _fleet_heard(observer: Observer, timeout_s: float) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        with observer.lock:
            if observer.alive:
                return True
        time.sleep(0.05)
    return False


def _robot_order(rid: str):
    return [int(t) if t.isdigit() else t for t in re.split(r"(\d+)", rid)]


def _error(text: str) -> int:
    print(f"clusterslam view: error: {text}", file=sys.stderr)
    return 2


def main(args) -> int:
    try:
        target = find_target(args.run, args.connect)
        sections, told = _params(args, target)
        run, view_params = sections["run"], sections["view"]
        replaying = bool(run.replay.log)
        plan = load_world(run.world) if told and not replaying else None
        server = ViewServer(view_params.host, view_params.port)
    except (AttachError, ParamsError, ViewError, FloorPlanError) as e:
        return _error(str(e))
    try:
        identity = orchestrator_identity(target.fleet)
        observer = Observer(
            Keys(target.run_id), connect=[target.endpoint], announce=False, commands=False, identity=identity
        )
    except (OSError, ValueError) as e:  # a malformed endpoint, a bad certificate
        server.close()
        return _error(str(e))
    try:
        if not _fleet_heard(observer, view_params.attach_timeout_s):
            waited_s = view_params.attach_timeout_s
            return _error(
                f"no fleet of run {target.run_id} answered at {target.endpoint} within {waited_s:g} s"
            )
        return _serve(server, observer, sections, plan, target)
    finally:
        server.close()
        observer.close()


def _serve(server: ViewServer, observer: Observer, sections: dict, plan, target: Target) -> int:
    """Serve the page until interrupted or the fleet is gone; takes the map snapshots (and,
    with the truth's floor plan, scores them into the coverage curve)."""
    run, view_params = sections["run"], sections["view"]
    scorer = Scorer(plan, sections["score"].truth_resolution_m) if plan is not None else None
    curve = CoverageCurve(run.robot_ids if target.folder else [], run.map_every_s)

    def robots():
        with observer.lock:
            return sorted(observer.latest_status, key=_robot_order)

    replay = run.replay
    feed = Feed(
        observer,
        view_params,
        plan,
        not replay.log or bool(replay.reference or replay.poses_are_reference),
        sections["world"].peers.max_range_m,
        robots=robots,
        coverage=lambda: (list(curve.t_s), list(curve.fraction)),
    )
    server.serve(feed)
    print(f"view: {server.url} (the live page of run {target.run_id})", file=sys.stderr, flush=True)
    stop = []
    old = {s: signal.signal(s, lambda *_: stop.append(True)) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        last_heard = time.monotonic()
        while not stop:
            time.sleep(POLL_S)
            for rid, payload in observer.take_maps():
                try:
                    snap = codec.decode(payload, MapSnapshot)
                except ProtocolError:
                    continue
                if snap.robot != rid:
                    continue
                feed.offer_map(rid, snap)
                if scorer is not None:
                    if rid not in curve.robots:
                        curve.robots.append(rid)
                    curve.add(rid, snap.stamp, scorer.covered(snap, observer), snap.cluster_members)
            curve.score()
            with observer.lock:
                if observer.alive:
                    last_heard = time.monotonic()
            if time.monotonic() - last_heard > view_params.attach_timeout_s:
                print(f"clusterslam view: the fleet of run {target.run_id} is gone", file=sys.stderr)
                return 0
        return 0
    finally:
        for s, handler in old.items():
            signal.signal(s, handler)
