"""The receiving agent's radio layer: drop what the world's link row says was not heard.

The world publishes to each robot its ``LinkRow`` (per peer: loss probability, 1 = out of
range). A message from a peer is heard only if the latest row is fresh (at most
``max_row_age_s`` old in sim seconds), lists the peer, and a uniform draw from the seeded
generator passes the row's loss. On a real robot there is no link table: ``passthrough``
hears everything and draws nothing.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from protocol.messages import LinkEntry, LinkRow
from protocol.params import Params, non_negative


@dataclass(frozen=True)
class RadioParams(Params):
    # sim s; a link row older than this (receiver's clock) means no link
    max_row_age_s: float = non_negative(1.0)
    passthrough: bool = False  # True on real robots: no link table, every message is heard


@dataclass(frozen=True)
class RadioGate:
    params: RadioParams = RadioParams()

    def link_entry(self, row: LinkRow | None, peer: str, now: float) -> LinkEntry | None:
        """The row's entry for ``peer``, or None if there is no row, the row is older than
        ``max_row_age_s`` at sim time ``now`` (s), or it does not list the peer."""
        if row is None or now - row.stamp > self.params.max_row_age_s:
            return None
        return next((entry for entry in row.links if entry.peer == peer), None)

    def hears(self, entry: LinkEntry | None, rng: np.random.Generator) -> bool:
        """Whether one packet over ``entry`` arrives: never without an entry, else with
        probability 1 - loss (one uniform draw in [0, 1), so loss 1 always drops)."""
        if self.params.passthrough:
            return True
        return entry is not None and rng.random() >= entry.loss

    def admits(self, row: LinkRow | None, peer: str, now: float, rng: np.random.Generator) -> bool:
        """``hears`` for a packet from ``peer`` received at sim time ``now`` (s)."""
        return self.hears(self.link_entry(row, peer, now), rng)
