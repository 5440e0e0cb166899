"""Where a restarted world resumes: the ``--resume FILE`` of the world process.

The orchestrator kills the world and starts a new one with this file (JSON or TOML): the
last tick published and its stamp (the new world's ticks go on after it, its clock from
it), every robot's true pose then (the spawned ones too) and whether its agent runs (the new
world waits for those agents' tokens), the link faults still in force (with their numbers,
so the highest still wins on a pair) and how many world commands the orchestrator had sent
(the new world counts them as taken: their effects are in this file). ``restarts`` counts
the world's restarts; the new world's generator is seeded from the run seed and it. Pure.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from protocol.messages import LinkFault
from protocol.params import (
    Params,
    ParamsError,
    as_dict,
    at_least,
    fraction,
    non_negative,
    one_of,
    overlaid,
    read_table_file,
    require,
)
from protocol.schema import robot_id

STAMP_TOLERANCE_S = 1e-6  # a resumed stamp is its tick's, seq * tick_s, within this


@dataclass(frozen=True)
class ResumedRobot(Params):
    robot: str = ""
    pose: tuple[float, ...] = ()  # true (x m, y m, theta rad), world frame, at the last tick
    agent: bool = True  # its agent runs: the new world waits for its token

    def check(self):
        robot_id(self.robot, "robot")
        require(len(self.pose) == 3, f"pose: expected [x, y, theta], got {list(self.pose)}")


@dataclass(frozen=True)
class ResumedFault(Params):
    """A ``LinkFault`` still in force; ``until_s`` absent: open."""

    number: int = at_least(1, 1)
    kind: str = one_of("cut", ("cut", "loss", "partition"))
    side_a: tuple[str, ...] = ()
    side_b: tuple[str, ...] = ()
    loss: float = fraction(1.0)
    from_s: float = non_negative(0.0)
    until_s: float | None = non_negative(None)

    def check(self):
        require(bool(self.side_a) and bool(self.side_b), "side_a, side_b: a fault needs two sides")
        for rid in (*self.side_a, *self.side_b):
            robot_id(rid, "side_a, side_b")

    def fault(self) -> LinkFault:
        until_s = math.inf if self.until_s is None else self.until_s
        return LinkFault(self.number, self.kind, self.side_a, self.side_b, self.loss, self.from_s, until_s)


@dataclass(frozen=True)
class WorldResume(Params):
    restarts: int = at_least(1, 1)  # the world's restarts, this one included
    seq: int = at_least(0, 0)  # the last tick published
    stamp_s: float = non_negative(0.0)  # its sim time
    commands_taken: int = at_least(0, 0)  # the orchestrator's world commands sent before
    robot: tuple[ResumedRobot, ...] = ()
    link_fault: tuple[ResumedFault, ...] = ()

    def check(self):
        ids = self.robot_ids
        require(len(set(ids)) == len(ids), f"robot: a robot named twice in {ids}")

    @property
    def robot_ids(self) -> list[str]:
        return [r.robot for r in self.robot]

    @property
    def awaited(self) -> list[str]:
        """The robots whose agents run."""
        return [r.robot for r in self.robot if r.agent]

    def link_faults(self) -> list[LinkFault]:
        return [f.fault() for f in self.link_fault]


def world_resume(
    restarts: int, seq: int, stamp_s: float, poses: dict, agents, faults, commands_taken: int
) -> WorldResume:
    """The resume state of a world restarted after tick ``seq`` at ``stamp_s``: ``poses``
    {robot: true pose} in the fleet's order, ``agents`` the robots whose agents run, ``faults``
    the ``LinkFault``s sent, of which those still in force at ``stamp_s`` are kept."""
    return WorldResume(
        restarts=restarts,
        seq=seq,
        stamp_s=stamp_s,
        commands_taken=commands_taken,
        robot=tuple(
            ResumedRobot(rid, tuple(float(v) for v in pose), rid in agents) for rid, pose in poses.items()
        ),
        link_fault=tuple(
            ResumedFault(
                f.number,
                f.kind,
                tuple(f.side_a),
                tuple(f.side_b),
                float(f.loss),
                float(f.from_s),
                None if math.isinf(f.until_s) else float(f.until_s),
            )
            for f in faults
            if f.until_s > stamp_s
        ),
    )


def resume_table(resume: WorldResume) -> dict:
    """``resume`` as a JSON table (``load_resume`` takes it back)."""
    return as_dict(resume)


def load_resume(path) -> WorldResume:
    """The resume state in ``path``; ParamsError (one line naming the file and the field) if
    it is malformed."""
    table = read_table_file(path, "a resume file")
    try:
        resume = overlaid(WorldResume(), table)
    except ParamsError as err:
        raise ParamsError(f"{path}: {err}") from None
    require(bool(resume.robot), f"{path}: robot: name at least one robot")
    return resume
