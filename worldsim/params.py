"""Every knob of the world process, in one tree (the ``world`` section of a params file):
the simulation's tick, physics and sensors, the radio model and its chaos cuts, how a
replayed log plays, and the process's own timing."""

from __future__ import annotations

import argparse
import math
from dataclasses import dataclass

from protocol.params import Params, at_least, nested, positive, require
from protocol.schema import robot_id
from worldsim.bag import BagParams
from worldsim.carmen import CarmenParams
from worldsim.physics import PhysicsParams
from worldsim.radio import LinkParams
from worldsim.sensors import LaserParams, OdometryParams, PeerParams


def cut_problem(cut) -> str | None:
    """What is wrong with a chaos cut (robot a, robot b, from s, until s), or None."""
    a, b, from_s, until_s = cut
    try:
        robot_id(a, "cut robot A")
        robot_id(b, "cut robot B")
    except ValueError as err:
        return str(err)
    if not (0.0 <= from_s < until_s and math.isfinite(from_s)):
        return f"need 0 <= FROM < UNTIL seconds, got {from_s:g} and {until_s:g}"
    return None


def link_cut(text: str) -> tuple[str, str, float, float]:
    """``A:B:FROM:UNTIL`` (the ``--cut`` flag): robots A and B lose their radio from FROM to
    UNTIL sim seconds."""
    parts = text.split(":")
    if len(parts) != 4:
        raise argparse.ArgumentTypeError(f"expected A:B:FROM:UNTIL, got {text!r}")
    try:
        cut = (parts[0], parts[1], float(parts[2]), float(parts[3]))
    except ValueError:
        raise argparse.ArgumentTypeError(f"FROM and UNTIL must be seconds, got {text!r}") from None
    problem = cut_problem(cut)
    if problem is not None:
        raise argparse.ArgumentTypeError(f"{problem} ({text!r})")
    return cut


@dataclass(frozen=True)
class ReplayParams(Params):
    """How a replayed log plays (``worldsim.replay``); its odometry noise, when synthesized,
    is the simulator's (``WorldParams.odometry``)."""

    robot_radius_m: float = positive(0.25)  # a beam reaching this close to a peer counts as reaching it
    carmen: CarmenParams = nested(CarmenParams)  # how a CARMEN log is read
    bag: BagParams = nested(BagParams)  # how a ROS bag is read


@dataclass(frozen=True)
class ProcessParams(Params):
    """The world process's own timing (``worldsim.process``), in wall seconds."""

    republish_period_s: float = positive(1.0)  # lockstep: re-publish the waiting tick this often
    poll_s: float = positive(0.05)  # longest sleep between checks of the stop flag
    lag_report_s: float = positive(10.0)  # lockstep: log the agents waited for this often
    # lockstep: go on without an alive agent that has not answered one tick for this long
    # (its robot stops); it is waited for again once it answers
    lockstep_tick_limit_s: float = positive(20.0)
    logged_bad_messages: int = at_least(5, 0)  # bad messages logged in full, then every 100th
    # --await-observer: stop once the observer (the orchestrator) has been gone this long
    observer_lost_exit_s: float = positive(4.0)


@dataclass(frozen=True)
class WorldParams(Params):
    tick_s: float = positive(0.1)  # sim time per step = the laser period (10 Hz)
    substeps: int = at_least(4, 1)  # physics steps per tick
    physics: PhysicsParams = nested(PhysicsParams)
    laser: LaserParams = nested(LaserParams)
    odometry: OdometryParams = nested(OdometryParams)
    peers: PeerParams = nested(PeerParams)
    link: LinkParams = nested(LinkParams)
    # chaos: (robot a, robot b, from s, until s): no radio between a and b then
    cuts: tuple[tuple[str, str, float, float], ...] = ()
    replay: ReplayParams = nested(ReplayParams)
    process: ProcessParams = nested(ProcessParams)

    def check(self):
        for cut in self.cuts:
            problem = cut_problem(cut)
            require(problem is None, f"cuts: {problem}")
