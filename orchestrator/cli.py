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
  clusterslam replay mit-csail.clf --reference csail-corrected.log.gz --lockstep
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

    p = OneLineErrorParser(
        prog="clusterslam", description=DESCRIPTION, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    sub = p.add_subparsers(dest="command", metavar="COMMAND", parser_class=OneLineErrorParser)

    r = sub.add_parser(
        "run",
        help="run a fleet: the world and N agents, then write a report",
        description="Launch the world simulator and N agents (each its own process and "
        "zenoh session), run until the coverage target or the sim-time limit, stop "
        "everything and write a report folder (report.json, maps/, truth.png, "
        "trajectories/ in TUM format).",
    )
    r.add_argument(
        "--world",
        default="area1",
        metavar="NAME|FILE",
        help="built-in world (area1, area2), a floor-plan .json, or a ROS map .yaml (default area1)",
    )
    _fleet_arguments(r, "runs/<world>-<N>r-seed<S>-<time>")
    r.add_argument(
        "--max-sim-time",
        type=positive(float),
        default=1800.0,
        metavar="SEC",
        help="stop after this much sim time (default 1800 s)",
    )
    r.add_argument(
        "--until-coverage",
        type=fraction,
        default=0.95,
        metavar="F",
        help="stop when the best map covers this fraction of the reachable free space (default 0.95)",
    )

    rp = sub.add_parser(
        "replay",
        help="play a CARMEN laser log as K robots, then write a report",
        description="Play a CARMEN log (FLASER, ROBOTLASER1, ODOM; plain or gzip) over "
        "the world's protocol to unchanged agents: K robots play K contiguous segments "
        "at once, each in its own unknown frame. The report scores each trajectory by the "
        "relation-based error (Kuemmerle et al. 2009) against the reference, and "
        "trajectories/ holds TUM files with the log's timestamps.",
    )
    rp.add_argument("log", metavar="LOG", help="the CARMEN log file")
    rp.add_argument(
        "--reference",
        metavar="FILE",
        help="a SLAM-corrected log of the same run (e.g. csail-corrected.log.gz for mit-csail.clf): "
        "its poses are the reference, matched to LOG's scans by their ranges",
    )
    rp.add_argument(
        "--poses-are-reference",
        action="store_true",
        help="LOG is itself corrected (intel, fr-campus): its poses are the reference and the "
        "odometry is SYNTHESIZED from them plus seeded noise",
    )
    rp.add_argument(
        "--relations",
        metavar="FILE",
        help="score on this Kuemmerle relations file (t1 t2 x y z roll pitch yaw per line, log "
        "timestamps) instead of relations built from the reference",
    )
    rp.add_argument(
        "--on-error",
        choices=("fail", "skip"),
        default="fail",
        help="a malformed or truncated line stops with its line number (fail, the default) "
        "or is skipped and counted (skip)",
    )
    _fleet_arguments(rp, "runs/replay-<log>-<K>r-seed<S>-<time>", robots=1, mode="single")

    w = sub.add_parser(
        "world",
        help="run the world simulator alone (agents connect to it)",
        description="The world simulator process: pymunk physics, sensors and the radio "
        "link table; publishes each robot's sensor data over zenoh.",
    )
    process.add_arguments(w)

    a = sub.add_parser(
        "agent",
        help="run one robot's SLAM agent alone",
        description="One robot's SLAM agent: occupancy-grid SLAM and frontier "
        "exploration on its own sensor keys.",
    )
    node.add_arguments(a)

    b = sub.add_parser(
        "bench",
        help="benchmarks that print figures",
        description="Benchmarks. `slam`: one agent's SLAM step in scans per CPU second "
        "on recorded scans, and the world's sim seconds per wall second for 2, 8 and 16 robots. "
        "`thesis`: area1 and area2 x {single, basic, clustered} x K seeds (thesis Tables 5.2-5.7, "
        "Figures 5.9, 5.10). `alpha`: the gate's alpha = 1..10 (thesis Table 5.1). "
        "`slam-accuracy`: the agent on the real laser logs (mit-csail, intel, fr-campus), relation-based "
        "error against their references, beside what each reference resolves (its floor). "
        "`merge-pairs`: every merge strategy on the Halmstad map pairs from no prior, scored against "
        "the annotated key points.",
    )
    b.add_argument(
        "what", choices=["slam", "thesis", "alpha", "slam-accuracy", "merge-pairs"], help="which benchmark"
    )
    b.add_argument(
        "--data",
        type=Path,
        metavar="DIR",
        help="slam-accuracy: the datasets folder (default ../shared/datasets); merge-pairs: a folder "
        "of maps in the Halmstad layout (default its copy there)",
    )
    b.add_argument("--out", type=Path, metavar="DIR", help="also write the figures to DIR/report.json")
    b.add_argument(
        "--scans",
        type=positive(int),
        default=600,
        metavar="N",
        help="recorded scans to time the SLAM on (default 600)",
    )
    b.add_argument(
        "--world-sim-s",
        type=positive(float),
        default=20.0,
        metavar="SEC",
        help="sim seconds the world benchmark runs per fleet size (default 20)",
    )
    b.add_argument("--seed", type=int, default=1, metavar="S")
    b.add_argument(
        "--logs",
        nargs="+",
        metavar="NAME",
        help="slam-accuracy: only these logs (mit-csail, intel, fr-campus; default all three)",
    )
    b.add_argument(
        "--runs",
        type=positive(int),
        default=5,
        metavar="K",
        help="thesis / alpha: seeds per configuration (default 5 for thesis, use 3 for alpha as the thesis)",
    )
    b.add_argument(
        "--max-sim-time",
        type=positive(float),
        default=1800.0,
        metavar="SEC",
        help="thesis / alpha: sim-time limit of each run (default 1800 s)",
    )
    return p


def _fleet_arguments(r, default_out: str, robots: int = 2, mode: str = "clustered") -> None:
    """The flags `run` and `replay` share: fleet size, seed, merging, pacing, radio, output."""
    r.add_argument(
        "--robots",
        type=positive(int),
        default=robots,
        metavar="N",
        help=f"number of robots (default {robots})",
    )
    r.add_argument("--seed", type=int, default=1, metavar="S", help="seed of every random draw (default 1)")
    r.add_argument(
        "--mode",
        choices=["single", "basic", "clustered", "global"],
        default=mode,
        help="map merging: single (none), basic (Birk and Carpin: search the whole transform "
        "space at every exchange), clustered (the thesis: localize the peer first, search near "
        f"the meeting point), global (radio contact, whole space by rotation hypotheses and "
        f"correlation, judged on evidence); default {mode}",
    )
    pacing = r.add_mutually_exclusive_group()
    pacing.add_argument(
        "--speed",
        type=positive(float),
        metavar="X",
        help="run X times real time; agents that fall behind drop scans",
    )
    pacing.add_argument(
        "--lockstep",
        action="store_true",
        help="advance a tick only when every agent has acted on the previous one: "
        "deterministic for a seed, as fast as the slowest agent (the default)",
    )
    r.add_argument(
        "--radio-loss",
        type=probability,
        default=0.02,
        metavar="P",
        help="packet loss of every radio link at short range in line of sight (default 0.02; "
        "walls and distance add to it)",
    )
    r.add_argument(
        "--radio-range",
        type=positive(float),
        default=15.0,
        metavar="M",
        help="radio range in metres (default 15)",
    )
    r.add_argument(
        "--sight-range",
        type=positive(float),
        default=10.0,
        metavar="M",
        help="range at which robots see each other in line of sight (default 10, the laser's)",
    )
    r.add_argument(
        "--cut",
        type=link_cut,
        action="append",
        default=[],
        metavar="A:B:FROM:UNTIL",
        help="chaos: no radio between robots A and B from FROM to UNTIL sim seconds (repeatable)",
    )
    r.add_argument("--out", type=Path, metavar="DIR", help=f"report folder (default {default_out})")
    r.add_argument("--overwrite", action="store_true", help="allow writing into a folder holding a report")


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help()
        return 2
    if args.command in ("run", "replay"):
        return _run(args)
    if args.command == "world":
        from worldsim import process

        return process.run(args)
    if args.command == "agent":
        from agent.shell import node

        return node.run(args)
    if args.what == "slam":
        from orchestrator.bench import slam as bench

        return bench.main(args)
    if args.what == "slam-accuracy":
        from orchestrator.bench import slam_accuracy as bench_accuracy

        return bench_accuracy.main(args)
    if args.what == "merge-pairs":
        from orchestrator.bench import merge_pairs

        return merge_pairs.main(args)
    from orchestrator.bench import thesis as bench_thesis

    return bench_thesis.main_thesis(args) if args.what == "thesis" else bench_thesis.main_alpha(args)


def _run(args) -> int:
    from orchestrator.run import RunConfig, run_fleet
    from orchestrator.scoring.relations import RelationsError
    from worldsim.carmen import CarmenError
    from worldsim.floorplan import FloorPlanError, load_world

    stamp = time.strftime("%Y%m%d-%H%M%S")
    replay = args.command == "replay"
    try:
        if replay:
            if args.reference and args.poses_are_reference:
                raise FileNotFoundError("give --reference or --poses-are-reference, not both")
            if not Path(args.log).is_file():
                raise FileNotFoundError(f"{args.log}: no such log file")
            default_out = (
                Path("runs")
                / f"replay-{Path(args.log).name.split('.')[0]}-{args.robots}r-seed{args.seed}-{stamp}"
            )
        else:
            default_out = (
                Path("runs") / f"{load_world(args.world).name}-{args.robots}r-seed{args.seed}-{stamp}"
            )
    except (FloorPlanError, FileNotFoundError) as e:  # one line, exit 2
        print(f"clusterslam {args.command}: error: {e}", file=sys.stderr)
        return 2
    out = args.out or default_out
    if (out / "report.json").exists() and not args.overwrite:
        print(
            f"clusterslam {args.command}: error: {out} already holds a report "
            "(pass --overwrite or another --out)",
            file=sys.stderr,
        )
        return 2
    common = dict(
        robots=args.robots,
        seed=args.seed,
        lockstep=args.speed is None,
        speed=args.speed or 1.0,
        out=out,
        mode=args.mode,
        radio_loss=args.radio_loss,
        radio_range=args.radio_range,
        sight_range=args.sight_range,
        cuts=tuple(args.cut),
    )
    if replay:
        cfg = RunConfig(
            world="",
            max_sim_time=1e9,
            until_coverage=None,
            log=args.log,
            reference=args.reference,
            poses_are_reference=args.poses_are_reference,
            on_error=args.on_error,
            relations=args.relations,
            **common,
        )
    else:
        cfg = RunConfig(
            world=args.world, max_sim_time=args.max_sim_time, until_coverage=args.until_coverage, **common
        )
    try:
        return run_fleet(cfg)
    except (CarmenError, RelationsError) as e:
        print(f"clusterslam {args.command}: error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
