"""One step of the coordinator as a working copy: ``Step`` holds a ``MeetingState``'s fields
(its sub-states as ``Draft``s, their dicts copied, so the state it came from never changes),
the step's inputs (sim time ``t``, my SLAM state, the params) and what the step produces
(peer messages, merge jobs, ``MergeEvent``s). ``Step.frozen()`` builds the next state.

The handler modules (``contacts``, ``exchange``, ``sharing``, ``jobs``, ``agreement``) take
a ``Step`` and change its drafts in place.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from agent.core.meeting.cluster import cluster_of
from protocol.grid import GridGeometry, occupancy_int8
from protocol.params import require

EVENT_KINDS = (
    "exchange",
    "attempt",
    "accepted",
    "rejected",
    "committed",
    "verified",
    "rechecked",
    "undone",
    "realign",
    "refined",
)


@dataclasses.dataclass(frozen=True)
class MergeEvent:
    """One step of a merge with ``peer`` (the kinds: ``agent.core.meeting.coordinator``):
    ``T_a_b`` T_me_peer (x m, y m, theta rad) or None, ``omega`` the acceptance index (0 if
    none), ``reason`` one line, ``stamp`` sim time (s)."""

    kind: str
    peer: str
    T_a_b: tuple | None
    omega: float
    reason: str
    stamp: float

    def __post_init__(self):
        require(
            self.kind in EVENT_KINDS,
            f"MergeEvent.kind must be one of {', '.join(EVENT_KINDS)}, got {self.kind!r}",
        )


class Group:
    """Base of the sub-states of a ``MeetingState``: frozen dataclasses whose dicts are never
    mutated (a step changes a ``Draft`` of them)."""


def _drafted(value):
    if isinstance(value, Group):
        return Draft(value)
    return dict(value) if isinstance(value, dict) else value


def _frozen(value):
    return value.frozen() if isinstance(value, Draft) else value


class Draft:
    """A mutable working copy of a frozen dataclass: one attribute per field, a ``Group``
    field as a ``Draft`` of its own, a dict as a copy. ``frozen()`` builds the dataclass
    from the attributes."""

    def __init__(self, value):
        self._type = type(value)
        for f in dataclasses.fields(value):
            setattr(self, f.name, _drafted(getattr(value, f.name)))

    def frozen(self):
        return self._type(**{f.name: _frozen(getattr(self, f.name)) for f in dataclasses.fields(self._type)})


class Step(Draft):
    """Robot ``me``'s state during one step at sim time ``t`` (s): the fields of the
    ``MeetingState`` (``cluster``, ``contacts``, ``exchanges`` ...), ``slam`` my SLAM state
    (None while taking a job's result), ``params`` the MeetingParams; ``outgoing`` the peer
    messages, ``new_jobs`` the MergeJobs and ``events`` the MergeEvents of the step;
    ``fresh_beacons`` the peers whose beacon came in during it."""

    def __init__(self, state, t: float, slam, params):
        super().__init__(state)
        self.t, self.slam, self.params = t, slam, params
        self.outgoing: list = []
        self.new_jobs: list = []
        self.events: list[MergeEvent] = []
        self.fresh_beacons: list[str] = []

    def event(self, kind: str, peer: str, T_a_b=None, omega: float = 0.0, reason: str = "") -> None:
        """A MergeEvent about ``peer`` now; ``T_a_b`` is T_me_peer."""
        T_a_b = None if T_a_b is None else tuple(float(v) for v in T_a_b)
        self.events.append(
            MergeEvent(kind=kind, peer=peer, T_a_b=T_a_b, omega=float(omega), reason=reason, stamp=self.t)
        )

    def reject(self, reason: str) -> None:
        """Count a peer's message, delivery or map that broke the protocol, and say why."""
        self.bad_messages += 1
        self.last_bad = reason

    def members(self) -> tuple:
        """My cluster's members, in robot order (me alone before any merge)."""
        return cluster_of(self.cluster, self.me).members

    def stretch(self) -> float:
        """How many times the base period map shares and cluster syncs wait in my cluster: 1
        up to ``full_rate_members`` others, then proportionally more."""
        return max(1.0, (len(self.members()) - 1) / self.params.full_rate_members)

    def my_map(self) -> tuple[np.ndarray, GridGeometry]:
        """My SLAM map as ROS int8 occupancy, and its geometry."""
        return occupancy_int8(self.slam.grid.logodds), self.slam.grid.geometry
