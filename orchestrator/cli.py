"""The `clusterslam` command line: one parser per command and per benchmark. The flags that set
params are declared once, by the process that owns the field (``protocol.run``,
``worldsim.process``, ``agent.shell.node``), and reused here; their defaults, choices and
bounds are the params dataclasses' own."""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from agent.shell import node
from orchestrator import ctl, fleet_keys, router
from orchestrator.bench import chaos, explore, hostile, merge_pairs, slam, slam_accuracy, thesis, view_cost
from orchestrator.bench.params import BenchParams
from orchestrator.params import bench_params, fleet_defaults, fleet_params
from orchestrator.view import VIEW_FLAGS, attach
from protocol.flags import add_flags, add_params_argument
from protocol.lifetime import add_exit_with_parent_argument, dump_stacks_on_request, parent_watch_of
from protocol.params import ParamsError
from protocol.run import PACING_FLAGS, RUN_FLAGS
from worldsim import process

DESCRIPTION = """\
Multi-robot occupancy-grid SLAM: a pymunk world simulator and one SLAM agent process per
robot, talking over Eclipse Zenoh on loopback.

  clusterslam run                      # area1, 2 robots, lockstep, until 95 % coverage
  clusterslam run --world area2 --robots 4 --speed 2 --out runs/a2
  clusterslam run --params runs/a2/params.toml --out runs/a2-again   # repeat a run
  clusterslam replay mit-csail.clf --reference csail-corrected.log.gz
  clusterslam replay mit-csail.orig.bag --relations mit-csail.relations
  clusterslam world --robots 2 --listen tcp/127.0.0.1:7447 --run demo
  clusterslam agent --id r1 --run demo --connect tcp/127.0.0.1:7447
  clusterslam router --listen tls/127.0.0.1:7447 --fleet fleets/f1   # a site's router
  clusterslam keys init --fleet fleets/f1 --robots r1 r2 r3
  clusterslam run --secure --fleet fleets/f1 --robots 3   # mTLS and access control
  clusterslam bench slam --out runs/bench
"""

# what `run` and `replay` take: the run's own flags, the world's and the agents'
RUN_COMMAND_FLAGS = (
    *(
        RUN_FLAGS[n]
        for n in (
            "--world",
            "--robots",
            "--seed",
            "--max-sim-time",
            "--until-coverage",
            "--lockstep-max-speed",
            "--on-crash",
            "--chaos",
            "--netns",
            "--radio",
            "--kernel-loss",
            "--kernel-loss-from",
            "--robot-link",
            "--secure",
            "--fleet",
        )
    ),
    *process.WORLD_FLAGS.values(),
    node.AGENT_FLAGS["--mode"],
    node.AGENT_FLAGS["--alpha"],
    node.AGENT_FLAGS["--when-done"],
    *VIEW_FLAGS,
)
REPLAY_COMMAND_FLAGS = (
    *(RUN_FLAGS[n] for n in ("--reference", "--poses-are-reference", "--relations", "--on-error")),
    *(RUN_FLAGS[n] for n in ("--scan-topic", "--odom-topic", "--odom-frame", "--base-frame")),
    *(RUN_FLAGS[n] for n in ("--robots", "--seed", "--on-crash", "--chaos", "--secure", "--fleet")),
    RUN_FLAGS["--lockstep-max-speed"],
    *process.WORLD_FLAGS.values(),
    node.AGENT_FLAGS["--mode"],
    node.AGENT_FLAGS["--alpha"],
    *VIEW_FLAGS,
)
BENCHES = (
    slam.BENCH,
    thesis.THESIS_BENCH,
    thesis.ALPHA_BENCH,
    slam_accuracy.BENCH,
    merge_pairs.BENCH,
    chaos.BENCH,
    hostile.BENCH,
    view_cost.BENCH,
    explore.BENCH,
)


class OneLineErrorParser(argparse.ArgumentParser):
    """argparse, but a bad flag is one line on stderr and exit code 2."""

    def error(self, message):
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def build_parser() -> argparse.ArgumentParser:
    p = OneLineErrorParser(
        prog="clusterslam", description=DESCRIPTION, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    sub = p.add_subparsers(dest="command", metavar="COMMAND", parser_class=OneLineErrorParser)

    r = sub.add_parser(
        "run",
        help="run a fleet: the world and N agents, then write a report",
        description="Launch the world simulator and N agents (each its own process and zenoh session), run "
        "until the coverage target or the sim-time limit, stop everything and write a report folder "
        "(report.json, params.toml, maps/, truth.png, trajectories/ in TUM format).",
    )
    _fleet_arguments(r, RUN_COMMAND_FLAGS, fleet_defaults().sections(), "runs/<world>-<N>r-seed<S>-<time>")

    rp = sub.add_parser(
        "replay",
        help="play a CARMEN laser log or a ROS bag as K robots, then write a report",
        description="Play a CARMEN log (FLASER, ROBOTLASER1, ODOM; plain or gzip) or a ROS bag (ROS 1 .bag, "
        "ROS 2 bag directory, .mcap: LaserScan and Odometry or /tf) over the world's "
        "protocol to unchanged agents: K robots play K contiguous segments at once, each in its own unknown "
        "frame. The report scores each trajectory by the relation-based error (Kuemmerle et al. 2009) "
        "against the reference, and trajectories/ holds TUM files with the log's timestamps.",
    )
    rp.add_argument(
        "log", metavar="LOG", nargs="?", help="the CARMEN log file or ROS bag (or run.replay.log of --params)"
    )
    _fleet_arguments(
        rp,
        REPLAY_COMMAND_FLAGS,
        fleet_defaults(replay=True).sections(),
        "runs/replay-<log>-<K>r-seed<S>-<time>",
    )

    w = sub.add_parser(
        "world",
        help="run the world simulator alone (agents connect to it)",
        description="The world simulator process: pymunk physics, sensors and the radio link table; "
        "publishes each robot's sensor data over zenoh.",
    )
    process.add_arguments(w)

    a = sub.add_parser(
        "agent",
        help="run one robot's SLAM agent alone",
        description="One robot's SLAM agent: occupancy-grid SLAM and frontier exploration on its own "
        "sensor keys.",
    )
    node.add_arguments(a)

    commands = (
        (
            "router",
            router,
            "run a zenoh router for a site (robots, world and orchestrator link to it as clients)",
        ),
        ("ctl", ctl, "act on a running fleet: kill, restart, start or freeze a robot's agent"),
        ("view", attach, "the live page of a fleet that is already running"),
        ("keys", fleet_keys, "make a fleet's certificates, roster and access-control policy"),
    )
    for name, module, summary in commands:  # each described by its module's docstring
        module.add_arguments(
            sub.add_parser(
                name,
                help=summary,
                description=module.__doc__,
                formatter_class=argparse.RawDescriptionHelpFormatter,
            )
        )

    b = sub.add_parser(
        "bench",
        help="benchmarks that print figures",
        description="Benchmarks; `clusterslam bench NAME --help` tells each one's flags.",
    )
    benches = b.add_subparsers(dest="bench", metavar="NAME", parser_class=OneLineErrorParser, required=True)
    roots = {**fleet_defaults().sections(), "bench": BenchParams()}
    for bench in BENCHES:
        bp = benches.add_parser(bench.name, help=bench.summary, description=bench.description)
        add_params_argument(bp)
        add_flags(bp, bench.flags, roots)
        bp.add_argument("--out", type=Path, metavar="DIR", help="also write the figures to DIR/report.json")
    return p


def _fleet_arguments(r, flags, roots, default_out: str) -> None:
    add_params_argument(r)
    add_flags(r, flags, roots)
    add_flags(r.add_mutually_exclusive_group(), PACING_FLAGS, roots)
    r.add_argument("--out", type=Path, metavar="DIR", help=f"report folder (default {default_out})")
    r.add_argument("--overwrite", action="store_true", help="allow writing into a folder holding a report")
    add_exit_with_parent_argument(r)  # a bench's runs stop with the bench
    r.add_argument(
        "--record",
        type=Path,
        metavar="FILE.mcap",
        help="also record the run as MCAP with ROS 2 messages (scans, odometry, poses, /tf, maps; "
        "docs/running.md); an existing file needs --overwrite",
    )
    r.add_argument(
        "--view",
        action="store_true",
        help="serve the live page of the run (http://127.0.0.1:PORT/, printed at the start; docs/running.md)",
    )


def main(argv=None) -> int:
    dump_stacks_on_request()  # a run or bench that outlives its grace says where it hung
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help()
        return 2
    if args.command in ("run", "replay"):
        return _run(args)
    if args.command == "world":
        return process.run(args)
    if args.command == "agent":
        return node.run(args)
    if args.command == "router":
        return router.main(args)
    if args.command == "ctl":
        return ctl.main(args)
    if args.command == "view":
        return attach.main(args)
    if args.command == "keys":
        return fleet_keys.main(args)
    bench = next(b for b in BENCHES if b.name == args.bench)
    try:
        fleet, params = bench_params(args, bench.flags)
    except ParamsError as e:
        print(f"clusterslam bench {bench.name}: error: {e}", file=sys.stderr)
        return 2
    return bench.main(args, fleet, params)


def _run(args) -> int:
    from dataclasses import replace

    from orchestrator.faults import load_fleet_chaos
    from orchestrator.netns import NamespaceError
    from orchestrator.run import run_fleet
    from orchestrator.scoring.relations import RelationsError
    from orchestrator.view.server import ViewError
    from protocol.fleet import FleetError
    from worldsim.carmen import CarmenError
    from worldsim.floorplan import FloorPlanError, load_world

    command = args.command
    replay = command == "replay"
    stamp = time.strftime("%Y%m%d-%H%M%S")
    flags = REPLAY_COMMAND_FLAGS if replay else RUN_COMMAND_FLAGS
    try:
        params = fleet_params(args, (*flags, *PACING_FLAGS), replay=replay)
        run = params.run
        if replay:
            log = args.log or run.replay.log
            if not log:
                raise FileNotFoundError("give the LOG to replay (or --params with run.replay.log)")
            if not Path(log).exists():
                raise FileNotFoundError(f"{log}: no such log file or bag")
            run = replace(run, replay=replace(run.replay, log=log))
            params = replace(params, run=run)
            default_out = (
                Path("runs") / f"replay-{Path(log).name.split('.')[0]}-{run.robots}r-seed{run.seed}-{stamp}"
            )
        else:
            if run.replay.log:
                raise ParamsError(f"run.replay.log is {run.replay.log!r}: a replay is `clusterslam replay`")
            default_out = Path("runs") / f"{load_world(run.world).name}-{run.robots}r-seed{run.seed}-{stamp}"
        if run.chaos:  # checked before anything starts; every process reads it by its full path
            load_fleet_chaos(run.chaos, run.robot_ids, None if replay else load_world(run.world))
            params = replace(params, run=replace(run, chaos=str(Path(run.chaos).resolve())))
        if params.run.fleet:  # every process reads it by its full path
            params = replace(params, run=replace(params.run, fleet=str(Path(params.run.fleet).resolve())))
    except (FloorPlanError, FileNotFoundError, ParamsError) as e:  # one line, exit 2
        print(f"clusterslam {command}: error: {e}", file=sys.stderr)
        return 2
    out = args.out or default_out
    if (out / "report.json").exists() and not args.overwrite:
        print(
            f"clusterslam {command}: error: {out} already holds a report (pass --overwrite or another --out)",
            file=sys.stderr,
        )
        return 2
    try:
        view = _bind_view(args, params)
    except ViewError as e:
        print(f"clusterslam {command}: error: {e}", file=sys.stderr)
        return 2
    try:
        record = _open_record(args.record, args.overwrite) if args.record is not None else None
    except OSError as e:
        if view is not None:
            view.close()
        print(f"clusterslam {command}: error: {e}", file=sys.stderr)
        return 2
    parent = parent_watch_of(args, exit_after_s=params.run.orphan_stop_s)  # SIGTERM: the orderly stop
    if parent is not None and parent.gone():  # it died before the kernel could be asked
        print(f"clusterslam {command}: error: the process that started it is gone", file=sys.stderr)
        return 1
    try:
        return run_fleet(params, out, record=record, view=view)
    except (CarmenError, RelationsError, NamespaceError, FleetError) as e:
        print(f"clusterslam {command}: error: {e}", file=sys.stderr)
        return 2


def _bind_view(args, params):
    """``--view``'s server, bound before anything starts (ViewError, one line, if it cannot
    be), its address printed; None without ``--view`` (whose flags then are a mistake)."""
    from orchestrator.view.server import ViewError, ViewServer

    if not args.view:
        given = [f.name for f in VIEW_FLAGS if f.dest in vars(args)]
        if given:
            raise ViewError(f"{given[0]}: only with --view")
        return None
    server = ViewServer(params.view.host, params.view.port)
    print(f"view: {server.url} (the live page of the run)", file=sys.stderr, flush=True)
    return server


def _open_record(path: Path, overwrite: bool):
    """``--record``'s file, open for writing before anything starts; OSError (one line naming
    the path) if it cannot be."""
    if path.suffix != ".mcap":
        raise OSError(f"--record {path}: the file name must end in .mcap")
    try:
        return open(path, "wb" if overwrite else "xb")
    except FileExistsError:
        if path.is_dir():
            raise OSError(f"--record {path}: cannot write it: a directory is there") from None
        raise OSError(f"--record {path}: the file exists (pass --overwrite to replace it)") from None
    except OSError as e:
        raise OSError(f"--record {path}: cannot write it: {e.strerror or e}") from None


if __name__ == "__main__":
    sys.exit(main())
