"""Radio faults and late robots of a running fleet, as the orchestrator takes them.

Every link fault, from a chaos file or ``clusterslam ctl``, is a ``LinkFault`` (a frozen
dataclass: two sides, a loss, a sim-time window) and reaches the fleet through one function,
``apply_link_fault``: the simulated radio (the world applies it to its link table, so the
agents' radio gates and the link rows see it), and in a ``--netns --radio kernel`` run with
fixed kernel loss also the kernel (``orchestrator.kernel_links``: each pair's nft rule; with
``--kernel-loss-from world`` the kernel follows the world's link rows, faults included).
Each fault and each heal is an event.
"""

from __future__ import annotations

import math

from protocol.chaos import ChaosAction, ChaosScenario, load_chaos
from protocol.messages import LinkFault
from protocol.params import ParamsError
from worldsim.floorplan import FloorPlan, standing_problem


def link_fault(action: ChaosAction, at_s: float) -> LinkFault:
    """The fault a cut, loss or partition ``action`` taken at sim time ``at_s`` asks for
    (numbered when sent); a loss without ``for_s`` lasts until a later fault on its pairs."""
    side_a, side_b = action.link_sides()
    loss = 1.0 if action.do in ("cut", "partition") else action.loss
    until_s = at_s + action.for_s if action.for_s > 0.0 else math.inf
    return LinkFault(0, action.do, side_a, side_b, loss, at_s, until_s)


def describe(fault: LinkFault) -> tuple[str, str]:
    """(who, detail) of a fault's event: ``r1,r2/r3,r4`` and its loss and window."""
    who = f"{','.join(fault.side_a)}/{','.join(fault.side_b)}"
    until = "" if math.isinf(fault.until_s) else f" until {fault.until_s:g} s"
    return who, f"loss {fault.loss:g} from {fault.from_s:g} s{until}"


def apply_link_fault(observer, fault: LinkFault, kernel_take=None) -> LinkFault:
    """The one way a link fault reaches the fleet: the world's radio model from its next tick
    (at a hold: the tick after it, in every run of a seed), and, given ``kernel_take`` (a
    --netns run with fixed kernel loss), the kernel now: ``kernel_take(fault, percent)``
    with 100 for a cut or partition, else the loss's percentage on top of the base loss. An
    event at its start names it; the sent fault (numbered) is returned, so the caller can
    record its heal."""
    sent = observer.send_world_command(fault)
    if kernel_take is not None:
        kernel_take(fault, 100 if fault.loss >= 1.0 else round(100 * fault.loss))
    observer.record(fault.kind, *describe(fault), t_s=fault.from_s)
    return sent


def record_heal(observer, fault: LinkFault, kernel_take=None) -> None:
    """The end of ``fault``: an event, and ``kernel_take(fault, None)`` (its pairs back at their
    base loss) in a --netns run with fixed kernel loss."""
    if kernel_take is not None:
        kernel_take(fault, None)
    who, _ = describe(fault)
    observer.record("healed", who, f"{fault.kind} since {fault.from_s:g} s", t_s=fault.until_s)


def spawn_problem(action: ChaosAction, plan: FloorPlan | None) -> str | None:
    """What keeps a spawn from happening in the world ``plan`` (None: a log replay)."""
    if plan is None:
        return "do: a log replay plays the log's robots only, no spawn"
    problem = standing_problem(plan, action.pose)
    return None if problem is None else f"pose: {problem}"


def world_restart_problem(plan: FloorPlan | None) -> str | None:
    """What keeps the world from restarting: a log replay (None ``plan``) plays its log once."""
    if plan is None:
        return "robot: a log replay plays its log from the start, no world restart"
    return None


def action_problem(action: ChaosAction, plan: FloorPlan | None) -> str | None:
    """What keeps a spawn or a world restart from happening in this run, or None."""
    if action.do == "spawn":
        return spawn_problem(action, plan)
    return world_restart_problem(plan) if action.restarts_world else None


def load_fleet_chaos(path, robots, plan: FloorPlan | None) -> ChaosScenario:
    """``load_chaos`` and every spawn's pose a place to stand in ``plan`` (and no spawn nor
    world restart in a log replay); ParamsError naming the file and the field."""
    scenario = load_chaos(path, robots)
    for i, action in enumerate(scenario.action):
        problem = action_problem(action, plan)
        if problem is not None:
            raise ParamsError(f"{path}: action[{i}].{problem}")
    return scenario
