"""The `clusterslam` command line."""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from protocol.argtypes import fraction, link_cut, positive, probability

DESCRIPTION = """\
Multi-robot occupancy-grid SLAM: a pymunk world simulator and one SLAM agent process per
robot, talking over Eclipse Zenoh on loopback.

  clusterslam run                      # area1, 2 robots, lockstep, until 95 % coverage
  clusterslam run --world area2 --robots 4 --speed 2 --out runs/a2
  clusterslam world --robots 2 --listen tcp/127.0.0.1:7447 --run demo
  clusterslam agent --id r1 --run demo --connect tcp/127.0.0.1:7447
  clusterslam bench slam --out runs/bench
"""


class OneLineErrorParser(argparse.ArgumentParser):
    """argparse, but a bad flag is one line on stderr and exit code 2."""

    def error(self, message):
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def build_parser() -> argparse.ArgumentParser:
    from agent.shell import node
    from worldsim import process

    p = OneLineErrorParser(prog="clusterslam", description=DESCRIPTION,
                           formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="command", metavar="COMMAND", parser_class=OneLineErrorParser)

    r = sub.add_parser("run", help="run a fleet: the world and N agents, then write a report",
                       description="Launch the world simulator and N agents (each its own process and "
                       "zenoh session), run until the coverage target or the sim-time limit, stop "
                       "everything and write a report folder (report.json, maps/, truth.png, "
                       "trajectories/ in TUM format).")
    r.add_argument("--world", default="area1", metavar="NAME|FILE",
                   help="built-in world (area1, area2), a floor-plan .json, or a ROS map .yaml (default area1)")
    r.add_argument("--robots", type=positive(int), default=2, metavar="N", help="number of robots (default 2)")
    r.add_argument("--seed", type=int, default=1, metavar="S", help="seed of every random draw (default 1)")
    r.add_argument("--mode", choices=["single", "basic", "clustered"], default="clustered",
                   help="map merging: single (none), basic (Birk and Carpin: search the whole transform "
                   "space at every exchange), clustered (the thesis: localize the peer first, search near "
                   "the meeting point; the default)")
    mode = r.add_mutually_exclusive_group()
    mode.add_argument("--speed", type=positive(float), metavar="X",
                      help="run X times real time; agents that fall behind drop scans")
    mode.add_argument("--lockstep", action="store_true",
                      help="advance a tick only when every agent has acted on the previous one: "
                      "deterministic for a seed, as fast as the slowest agent (the default)")
    r.add_argument("--radio-loss", type=probability, default=0.02, metavar="P",
                   help="packet loss of every radio link at short range in line of sight (default 0.02; "
                   "walls and distance add to it)")
    r.add_argument("--radio-range", type=positive(float), default=15.0, metavar="M",
                   help="radio range in metres (default 15)")
    r.add_argument("--sight-range", type=positive(float), default=10.0, metavar="M",
                   help="range at which robots see each other in line of sight (default 10, the laser's)")
    r.add_argument("--cut", type=link_cut, action="append", default=[], metavar="A:B:FROM:UNTIL",
                   help="chaos: no radio between robots A and B from FROM to UNTIL sim seconds (repeatable)")
    r.add_argument("--max-sim-time", type=positive(float), default=1800.0, metavar="SEC",
                   help="stop after this much sim time (default 1800 s)")
    r.add_argument("--until-coverage", type=fraction, default=0.95, metavar="F",
                   help="stop when the best map covers this fraction of the reachable free space (default 0.95)")
    r.add_argument("--out", type=Path, metavar="DIR",
                   help="report folder (default runs/<world>-<N>r-seed<S>-<time>)")
    r.add_argument("--overwrite", action="store_true", help="allow writing into a folder holding a report")

    w = sub.add_parser("world", help="run the world simulator alone (agents connect to it)",
                       description="The world simulator process: pymunk physics, sensors and the radio "
                       "link table; publishes each robot's sensor data over zenoh.")
    process.add_arguments(w)

    a = sub.add_parser("agent", help="run one robot's SLAM agent alone",
                       description="One robot's SLAM agent: occupancy-grid SLAM and frontier "
                       "exploration on its own sensor keys.")
    node.add_arguments(a)

    b = sub.add_parser("bench", help="benchmarks that print figures",
                       description="Benchmarks. `slam`: one agent's SLAM step in scans per CPU second "
                       "on recorded scans, and the world's sim seconds per wall second for 2, 8 and 16 robots. "
                       "`thesis`: area1 and area2 x {single, basic, clustered} x K seeds (thesis Tables 5.2-5.7, "
                       "Figures 5.9, 5.10). `alpha`: the gate's alpha = 1..10 (thesis Table 5.1).")
    b.add_argument("what", choices=["slam", "thesis", "alpha"], help="which benchmark")
    b.add_argument("--out", type=Path, metavar="DIR", help="also write the figures to DIR/report.json")
    b.add_argument("--scans", type=positive(int), default=600, metavar="N",
                   help="recorded scans to time the SLAM on (default 600)")
    b.add_argument("--world-sim-s", type=positive(float), default=20.0, metavar="SEC",
                   help="sim seconds the world benchmark runs per fleet size (default 20)")
    b.add_argument("--seed", type=int, default=1, metavar="S")
    b.add_argument("--runs", type=positive(int), default=5, metavar="K",
                   help="thesis / alpha: seeds per configuration (default 5 for thesis, use 3 for alpha as the thesis)")
    b.add_argument("--max-sim-time", type=positive(float), default=1800.0, metavar="SEC",
                   help="thesis / alpha: sim-time limit of each run (default 1800 s)")
    return p


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help()
        return 2
    if args.command == "run":
        return _run(args, parser)
    if args.command == "world":
        from worldsim import process
        return process.run(args)
    if args.command == "agent":
        from agent.shell import node
        return node.run(args)
    if args.what == "slam":
        from orchestrator import bench
        return bench.main(args)
    from orchestrator import bench_thesis
    return bench_thesis.main_thesis(args) if args.what == "thesis" else bench_thesis.main_alpha(args)


def _run(args, parser) -> int:
    from orchestrator.run import RunConfig, run_fleet
    from worldsim.floorplan import FloorPlanError, load_world

    try:
        plan = load_world(args.world)
    except FloorPlanError as e:
        print(f"clusterslam run: error: {e}", file=sys.stderr)
        return 2
    out = args.out or Path("runs") / f"{plan.name}-{args.robots}r-seed{args.seed}-{time.strftime('%Y%m%d-%H%M%S')}"
    if (out / "report.json").exists() and not args.overwrite:
        print(f"clusterslam run: error: {out} already holds a report (pass --overwrite or another --out)",
              file=sys.stderr)
        return 2
    cfg = RunConfig(world=args.world, robots=args.robots, seed=args.seed,
                    lockstep=args.speed is None, speed=args.speed or 1.0,
                    max_sim_time=args.max_sim_time, until_coverage=args.until_coverage, out=out,
                    mode=args.mode, radio_loss=args.radio_loss, radio_range=args.radio_range,
                    sight_range=args.sight_range, cuts=tuple(args.cut))
    return run_fleet(cfg)


if __name__ == "__main__":
    sys.exit(main())
