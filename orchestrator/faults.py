"""Radio faults and late robots of a running fleet, as the orchestrator takes them.

Every link fault, from a chaos file or ``clusterslam ctl``, is a ``LinkFault`` (a frozen
dataclass: two sides, a loss, a sim-time window) and reaches the fleet through one function,
``apply_link_fault``: today the simulated radio (the world applies it to its link table, so
the agents' radio gates and the link rows see it); a kernel backend (nftables in a network
namespace) would apply the same fault there. Each fault and each heal is an event.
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


def apply_link_fault(observer, fault: LinkFault) -> LinkFault:
    """The one way a link fault reaches the fleet: the world's radio model from its next tick
    (at a hold: the tick after it, in every run of a seed). An event names it; the sent
    fault (numbered) is returned, so the caller can record its heal."""
    sent = observer.send_world_command(fault)
    observer.record(fault.kind, *describe(fault))
    return sent


def record_heal(observer, fault: LinkFault) -> None:
    who, _ = describe(fault)
    observer.record("healed", who, f"{fault.kind} since {fault.from_s:g} s", t_s=fault.until_s)


def spawn_problem(action: ChaosAction, plan: FloorPlan | None) -> str | None:
    """What keeps a spawn from happening in the world ``plan`` (None: a log replay)."""
    if plan is None:
        return "do: a log replay plays the log's robots only, no spawn"
    problem = standing_problem(plan, action.pose)
    return None if problem is None else f"pose: {problem}"


def load_fleet_chaos(path, robots, plan: FloorPlan | None) -> ChaosScenario:
    """``load_chaos`` and every spawn's pose a place to stand in ``plan``; ParamsError naming
    the file and the field."""
    scenario = load_chaos(path, robots)
    for i, action in enumerate(scenario.action):
        problem = spawn_problem(action, plan) if action.do == "spawn" else None
        if problem is not None:
            raise ParamsError(f"{path}: action[{i}].{problem}")
    return scenario
