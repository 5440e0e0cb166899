"""Chaos scenarios: a timeline of faults at sim times, for ``clusterslam run --chaos FILE``.

A scenario file is TOML or JSON, a list of actions::

    [[action]]
    at_s = 20.0          # sim time of the action
    do = "kill"          # kill | restart | start | freeze | cut | loss | partition | spawn
    robot = "r2"

    [[action]]
    at_s = 30.0
    do = "freeze"        # SIGSTOP now, SIGCONT after for_s sim seconds
    robot = "r3"
    for_s = 30.0

    [[action]]
    at_s = 40.0
    do = "cut"           # no radio between robot and peer for for_s sim seconds
    robot = "r1"
    peer = "r2"
    for_s = 60.0

    [[action]]
    at_s = 45.0
    do = "loss"          # robot and peer lose this fraction of their packets on top of the
    robot = "r1"         # model, for for_s sim seconds (0 or absent: until a later fault on
    peer = "r3"          # the pair, or the end; loss = 0 then heals it)
    loss = 0.3

    [[action]]
    at_s = 50.0
    do = "partition"     # no radio between any robot of one side and any of the other
    sides = "r1,r2/r3,r4"
    for_s = 60.0

    [[action]]
    at_s = 40.0
    do = "spawn"         # a new robot joins the running world there (world frame)
    robot = "r5"
    pose = [3.0, 2.5, 1.57]   # x m, y m, theta rad

    [[action]]
    at_s = 60.0
    do = "restart"       # the world process killed and started again: it resumes
    robot = "world"      # (only a restart takes the world)

``kill`` is SIGKILL (then ``--on-crash`` decides), ``restart`` is SIGKILL and a new start
whatever ``--on-crash`` says, ``start`` starts a dead robot's agent again, ``spawn`` adds a
robot (a new id; later actions may name it) with its agent; a restart of ``world`` kills the
world process and starts a new one that resumes every robot at its true pose, the ticks and
the clock after the last tick and the link faults in force (the agents take the new world,
carrying their odometry and clock over). The orchestrator takes every
action when the sim time reaches it (in lockstep at the world's holds, so a seed gives the
same run, spawns and restarts included: the world waits for the new agent; a freeze ends
in wall time, by the tick limit); the link faults and spawns go to the world as
``LinkFault`` and ``Spawn`` messages from there (in a ``--netns --radio kernel`` run the link
faults also become nft rules per robot pair, ``orchestrator.kernel_links``; with
``--kernel-loss-from world`` the kernel follows the world's link rows, faults included). A
malformed file is one line naming the field. ``clusterslam ctl`` takes the same actions (``control_action``).
"""

from __future__ import annotations

from dataclasses import dataclass

from protocol.params import (
    Params,
    ParamsError,
    fraction,
    non_negative,
    one_of,
    overlaid,
    read_table_file,
    require,
)
from protocol.schema import robot_id

ACTIONS = ("kill", "restart", "start", "freeze", "cut", "loss", "partition", "spawn")
LINK_ACTIONS = ("cut", "loss", "partition")  # faults of the radio, the world's
CONTROL_FILE = "control.json"  # in a running run's folder: its run id and the hub's endpoint
WORLD = "world"  # the robot name of a restart of the world process (its liveliness name too)


def robot_pair(text: str, where: str) -> tuple[str, str]:
    """``A:B`` as two distinct robot ids; ParamsError starting with ``where`` otherwise."""
    parts = text.split(":")
    require(len(parts) == 2, f"{where}: expected a pair A:B, got {text!r}")
    a, b = (robot_id(p, where) for p in parts)
    require(a != b, f"{where}: a pair needs two robots, got {text!r}")
    return a, b


def partition_sides(text: str, where: str) -> tuple[tuple[str, ...], tuple[str, ...]]:
    """``A,B/C,D`` as two disjoint non-empty tuples of robot ids."""
    halves = text.split("/")
    require(len(halves) == 2, f"{where}: expected sides A,B/C,D, got {text!r}")
    sides = tuple(tuple(robot_id(r, where) for r in half.split(",")) for half in halves)
    require(not set(sides[0]) & set(sides[1]), f"{where}: a robot on both sides of {text!r}")
    return sides


@dataclass(frozen=True)
class ChaosAction(Params):
    at_s: float = non_negative(0.0)  # sim s
    do: str = one_of("kill", ACTIONS)
    robot: str = ""
    for_s: float = non_negative(0.0)  # sim s a freeze or a link fault lasts (a loss: 0 = open)
    peer: str = ""  # the other end of a cut or a loss
    loss: float | None = fraction(None)  # a loss's fraction of packets lost
    sides: str = ""  # a partition's "A,B/C,D"
    pose: tuple[float, ...] = ()  # a spawn's (x m, y m, theta rad), world frame

    def check(self):
        if self.do == "partition":
            partition_sides(self.sides, "sides")
        else:
            require(bool(self.robot), "robot: name the robot")
            robot_id(self.robot, "robot")
        if self.robot == WORLD:
            require(self.do == "restart", f"robot: only a restart takes the {WORLD}, not a {self.do}")
        if self.do in ("freeze", "cut", "partition"):
            require(self.for_s > 0.0, f"for_s: a {self.do} needs for_s > 0")
        if self.do in ("cut", "loss"):
            require(bool(self.peer) and self.peer != self.robot, f"peer: a {self.do} needs another robot")
            robot_id(self.peer, "peer")
        if self.do == "loss":
            require(self.loss is not None, "loss: a loss needs its fraction in [0, 1]")
        if self.do == "spawn":
            require(len(self.pose) == 3, f"pose: a spawn needs [x, y, theta], got {list(self.pose)}")

    @property
    def restarts_world(self) -> bool:
        return self.do == "restart" and self.robot == WORLD

    def named_robots(self) -> tuple[str, ...]:
        """Every robot the action names."""
        if self.do == "partition":
            a, b = partition_sides(self.sides, "sides")
            return a + b
        return (self.robot, self.peer) if self.peer else (self.robot,)

    def link_sides(self) -> tuple[tuple[str, ...], tuple[str, ...]]:
        """A link fault's two sides."""
        if self.do == "partition":
            return partition_sides(self.sides, "sides")
        return (self.robot,), (self.peer,)


def control_action(action: str, target: str, for_s: float, loss: float, pose) -> ChaosAction:
    """The chaos action a ``clusterslam ctl`` command asks for, due at once: ``target`` is a
    robot, ``A:B`` (cut, loss) or ``A,B/C,D`` (partition). ParamsError naming the field."""
    fields = {"do": action, "for_s": for_s}
    if action in ("cut", "loss"):
        fields["robot"], fields["peer"] = robot_pair(target, "PAIR")
    elif action == "partition":
        partition_sides(target, "SIDES")
        fields["sides"] = target
    else:
        fields["robot"] = robot_id(target, "ROBOT")
    if action == "loss":
        fields["loss"] = loss
    if action == "spawn":
        fields["pose"] = tuple(pose)
    try:
        return ChaosAction(**fields)
    except ParamsError as err:
        raise ParamsError(str(err).removeprefix("ChaosAction: ")) from None


def unknown_robots_problem(action: ChaosAction, robots) -> str | None:
    """What is wrong with the robots ``action`` names in a fleet of ``robots``: a robot not
    of the fleet, or a spawn of one that is; None if nothing (a restart of the world too)."""
    if action.restarts_world:
        return None
    if action.do == "spawn":
        return f"robot: {action.robot!r} is a robot of this run already" if action.robot in robots else None
    named = (
        [("sides", r) for r in action.named_robots()]
        if action.do == "partition"
        else [("robot", action.robot), ("peer", action.peer)]
    )
    for name, who in named:
        if who and who not in robots:
            return f"{name}: {who!r} is not a robot of this run"
    return None


@dataclass(frozen=True)
class ChaosScenario(Params):
    action: tuple[ChaosAction, ...] = ()

    def by_time(self) -> tuple[ChaosAction, ...]:
        """Every action, by sim time (the file's order among equal times)."""
        return tuple(sorted(self.action, key=lambda a: a.at_s))


def load_chaos(path, robots) -> ChaosScenario:
    """The scenario in ``path`` (TOML or JSON), the robots of its actions among ``robots``
    and the ones its spawns add before them; ParamsError (one line naming the file and the
    field) if it is malformed."""
    table = read_table_file(path, "a chaos scenario")
    try:
        scenario = overlaid(ChaosScenario(), table)
    except ParamsError as err:
        raise ParamsError(f"{path}: {err}") from None
    fleet = set(robots)
    for i, a in sorted(enumerate(scenario.action), key=lambda ia: ia[1].at_s):
        problem = unknown_robots_problem(a, fleet)
        if problem is not None:
            raise ParamsError(f"{path}: action[{i}].{problem}")
        if a.do == "spawn":
            fleet.add(a.robot)
    return scenario
