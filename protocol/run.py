"""What a run is, as every process of it reads it (the ``run`` section of a params file): the
world or the log it plays, the fleet, the seed every random draw derives from, the pacing,
the limits, and the orchestrator's timeouts. The flags that set these fields are declared
here once (``RUN_FLAGS``), for the world, the agents and the orchestrator alike.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

from protocol.flags import Flag
from protocol.messages import MAX_ROBOTS
from protocol.params import Params, at_least, nested, non_negative, one_of, positive, require, within

_NUMBERED = re.compile(r"^r(\d+)$")


@dataclass(frozen=True)
class LogSource(Params):
    """A recorded log replayed instead of a simulated world (``log`` empty: simulate)."""

    log: str = ""  # CARMEN log (FLASER, ROBOTLASER1, ODOM; plain or gzip)
    reference: str = ""  # a SLAM-corrected log of the same run: its poses are the reference
    poses_are_reference: bool = False  # the log is corrected itself; its odometry is synthesized
    on_error: str = one_of("fail", ("fail", "skip"))  # a malformed line stops the replay, or is skipped
    relations: str = (
        ""  # score on this Kuemmerle relations file instead of relations built from the reference
    )

    def check(self):
        require(
            not (self.reference and self.poses_are_reference),
            "give a reference log or poses_are_reference, not both",
        )


@dataclass(frozen=True)
class RunParams(Params):
    world: str = "area1"  # built-in world (area1, area2), a floor-plan .json or a ROS map .yaml
    robots: int = within(2, 1, MAX_ROBOTS)  # fleet size, ids r1..rN
    seed: int = at_least(1, 0)  # every random draw of the run derives from it
    # a tick advances once every agent has acted on it: repeatable. A process started alone
    # runs in real time; `clusterslam run` and `replay` start their fleets in lockstep
    lockstep: bool = False
    speed: float = positive(1.0)  # times real time, when not in lockstep
    max_sim_time_s: float = positive(1800.0, finite=False)  # the run stops at this sim time (a replay: inf)
    until_coverage: float = within(0.95, 0.0, 1.0, lo_open=True)  # or when the best map covers this much
    map_every_s: float = positive(2.0)  # sim s between an agent's map snapshots (the coverage curve's step)
    ready_timeout_s: float = positive(60.0)  # wall s for every process to come up
    stall_timeout_s: float = positive(60.0)  # wall s without sim progress before the run gives up
    grace_s: float = non_negative(5.0)  # wall s from SIGTERM to SIGKILL of a child
    settle_s: float = non_negative(10.0)  # sim s the world runs on once every robot is done
    watch_period_s: float = positive(0.1)  # wall s between the orchestrator's looks at the run
    progress_period_s: float = positive(2.0)  # wall s between progress lines
    map_query_timeout_s: float = positive(5.0)  # wall s an agent has to answer for its final map
    # wall s an agent has to answer for its final trajectory (it solves its waiting loops first)
    trajectory_query_timeout_s: float = positive(30.0)
    # an agent that dies: the run goes on without it, or stops
    on_crash: str = one_of("continue", ("continue", "restart", "stop"))
    chaos: str = ""  # a chaos scenario file (protocol.chaos): faults at sim times
    replay: LogSource = nested(LogSource)

    @property
    def robot_ids(self) -> list[str]:
        return [f"r{i}" for i in range(1, self.robots + 1)]


def robot_seed(run_seed: int, robot: str) -> int:
    """The seed of robot ``robot``'s own random draws in a run seeded ``run_seed``: robot rN
    draws from run_seed * 1000 + N; any other id from its characters' sum."""
    match = _NUMBERED.match(robot)
    return run_seed * 1000 + (int(match.group(1)) if match else sum(robot.encode()))


def _flags() -> dict[str, Flag]:
    flags = (
        Flag(
            "--world",
            "run.world",
            "built-in world (area1, area2), a floor-plan .json or a ROS map .yaml",
            metavar="NAME|FILE",
        ),
        Flag("--robots", "run.robots", "number of robots, ids r1..rN", metavar="N"),
        Flag("--seed", "run.seed", "seed of every random draw of the run", metavar="S"),
        Flag(
            "--lockstep",
            "run.lockstep",
            "advance a tick only when every agent has acted on the previous "
            "one: the same seed gives the same run, as fast as the slowest agent",
            const=True,
        ),
        Flag(
            "--speed",
            "run.speed",
            "run X times real time, not in lockstep; agents that fall behind drop scans",
            metavar="X",
            also=(("run.lockstep", False),),
            show_default=False,
        ),
        Flag("--max-sim-time", "run.max_sim_time_s", "stop after this much sim time", metavar="SEC"),
        Flag(
            "--until-coverage",
            "run.until_coverage",
            "stop when the best map covers this fraction of the reachable free space",
            metavar="F",
        ),
        Flag("--map-every", "run.map_every_s", "sim seconds between an agent's map snapshots", metavar="SEC"),
        Flag(
            "--ready-timeout",
            "run.ready_timeout_s",
            "give up if a process is not up after this many wall seconds",
            metavar="SEC",
        ),
        Flag(
            "--on-crash",
            "run.on_crash",
            "an agent that dies is reported and the run goes on without it (continue), with a new "
            "start of it (restart: a new incarnation, its robot where it stands), or the run stops (stop)",
        ),
        Flag(
            "--chaos",
            "run.chaos",
            "a chaos scenario (TOML or JSON) at sim times: kills, restarts, freezes, radio cuts, "
            "losses, partitions, spawns",
            metavar="FILE",
        ),
        Flag(
            "--log",
            "run.replay.log",
            "replay this CARMEN log (plain or gzip) instead of simulating a world",
            metavar="FILE",
        ),
        Flag(
            "--reference",
            "run.replay.reference",
            "a SLAM-corrected log of the same run (e.g. "
            "csail-corrected.log.gz for mit-csail.clf): its poses are the reference, matched to the log's "
            "scans by their ranges",
            metavar="FILE",
        ),
        Flag(
            "--poses-are-reference",
            "run.replay.poses_are_reference",
            "the log is itself corrected (intel, "
            "fr-campus): its poses are the reference and the odometry is SYNTHESIZED from them plus seeded "
            "noise",
            const=True,
        ),
        Flag(
            "--on-error",
            "run.replay.on_error",
            "a malformed or truncated log line stops the replay with "
            "its line number (fail) or is skipped and counted (skip)",
        ),
        Flag(
            "--relations",
            "run.replay.relations",
            "score on this Kuemmerle relations file (t1 t2 x y z "
            "roll pitch yaw per line, log timestamps) instead of relations built from the reference",
            metavar="FILE",
        ),
    )
    return {f.name: f for f in flags}


RUN_FLAGS = _flags()
PACING_FLAGS = (RUN_FLAGS["--speed"], RUN_FLAGS["--lockstep"])  # a mutually exclusive pair
