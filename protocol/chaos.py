"""Chaos scenarios: a timeline of faults at sim times, for ``clusterslam run --chaos FILE``.

A scenario file is TOML or JSON, a list of actions::

    [[action]]
    at_s = 20.0          # sim time of the action
    do = "kill"          # kill | restart | start | freeze | cut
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

``kill`` is SIGKILL (then ``--on-crash`` decides), ``restart`` is SIGKILL and a new start
whatever ``--on-crash`` says, ``start`` starts a dead robot's agent again. The orchestrator
takes the process actions when the sim time reaches them (in lockstep at the world's holds,
so a seed gives the same run); cuts go to the world as ``world.cuts`` (and, in a ``--netns
--radio kernel --kernel-loss-from fixed`` run, the orchestrator also makes each one a
partition in the kernel, ``orchestrator.kernel_links``). A malformed file is one line naming
the field.
"""

from __future__ import annotations

from dataclasses import dataclass

from protocol.params import Params, ParamsError, non_negative, one_of, overlaid, read_table_file, require

ACTIONS = ("kill", "restart", "start", "freeze", "cut")
CONTROL_ACTIONS = ("kill", "restart", "start", "freeze")  # what `clusterslam ctl` takes
CONTROL_FILE = "control.json"  # in a running run's folder: its run id and the hub's endpoint


@dataclass(frozen=True)
class ChaosAction(Params):
    at_s: float = non_negative(0.0)  # sim s
    do: str = one_of("kill", ACTIONS)
    robot: str = ""
    for_s: float = non_negative(0.0)  # sim s a freeze or a cut lasts
    peer: str = ""  # the other end of a cut

    def check(self):
        require(bool(self.robot), "ChaosAction.robot: name the robot")
        if self.do in ("freeze", "cut"):
            require(self.for_s > 0.0, f"ChaosAction.for_s: a {self.do} needs for_s > 0")
        if self.do == "cut":
            require(
                bool(self.peer) and self.peer != self.robot, "ChaosAction.peer: a cut needs another robot"
            )


@dataclass(frozen=True)
class ChaosScenario(Params):
    action: tuple[ChaosAction, ...] = ()

    def cuts(self) -> tuple[tuple[str, str, float, float], ...]:
        """The cuts, as ``world.cuts`` takes them: (a, b, from s, until s)."""
        return tuple((a.robot, a.peer, a.at_s, a.at_s + a.for_s) for a in self.action if a.do == "cut")

    def process_actions(self) -> tuple[ChaosAction, ...]:
        """The kills, restarts and freezes, by sim time."""
        return tuple(sorted((a for a in self.action if a.do != "cut"), key=lambda a: a.at_s))


def load_chaos(path, robots) -> ChaosScenario:
    """The scenario in ``path`` (TOML or JSON), its robots among ``robots``; ParamsError (one
    line naming the file and the field) if it is malformed."""
    table = read_table_file(path, "a chaos scenario")
    try:
        scenario = overlaid(ChaosScenario(), table)
    except ParamsError as err:
        raise ParamsError(f"{path}: {err}") from None
    for i, a in enumerate(scenario.action):
        for name in ("robot", "peer"):
            who = getattr(a, name)
            if who and who not in robots:
                raise ParamsError(f"{path}: action[{i}].{name}: {who!r} is not a robot of this run")
    return scenario
