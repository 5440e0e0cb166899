"""Whom a lockstep world waits for (pure).

A lockstep world advances from tick k once every alive agent has answered k. An agent that
is alive (its liveliness token is there) but does not answer, a hung process, would hold the
whole fleet forever; after ``limit_s`` of waiting on one tick the world goes on without it
(it is *excused*, and its robot stops), and waits for it again once it answers any tick
after the last one it had answered.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from types import MappingProxyType


def _frozen(d: dict) -> MappingProxyType:
    return MappingProxyType(dict(d))


@dataclass(frozen=True)
class LockstepSet:
    """The excused agents: robot -> the highest tick it had answered when it was excused."""

    excused: MappingProxyType = field(default_factory=lambda: _frozen({}))

    def waiting(self, answered: dict[str, int], seq: int) -> list[str]:
        """The alive, not excused robots that have not answered tick ``seq``, sorted."""
        return sorted(r for r, s in answered.items() if s < seq and r not in self.excused)

    def readmit(self, answered: dict[str, int], alive) -> tuple[LockstepSet, list[str]]:
        """(the set, the robots waited for again): an excused robot that answered a later tick
        is back; one that is gone (no token) is no longer excused either, it is not alive."""
        back = sorted(r for r, s0 in self.excused.items() if r in alive and answered.get(r, -1) > s0)
        keep = {r: s0 for r, s0 in self.excused.items() if r in alive and r not in back}
        return LockstepSet(_frozen(keep)), back

    def excuse(self, robots, answered: dict[str, int]) -> LockstepSet:
        return LockstepSet(_frozen({**self.excused, **{r: answered.get(r, -1) for r in robots}}))


def lockstep_decision(
    lockstep: LockstepSet, answered: dict[str, int], seq: int, waited_s: float, limit_s: float
) -> tuple[bool, LockstepSet, list[str]]:
    """(may tick ``seq`` end, the set, the robots excused now). The tick ends once some agent
    is alive and every alive agent either answered it or is excused; after ``limit_s`` of
    waiting, those still waited for are excused."""
    waiting = lockstep.waiting(answered, seq)
    if not answered:
        return False, lockstep, []  # no agent alive: wait for one
    if not waiting:
        return True, lockstep, []
    if waited_s < limit_s:
        return False, lockstep, []
    return True, lockstep.excuse(waiting, answered), waiting
