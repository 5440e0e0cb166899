"""A simulated lossy radio between named endpoints, for protocol tests (no sockets, no clock).

Time is counted in ticks (whole numbers; the test decides what a tick is). A message handed
to ``send`` at tick k goes, per copy, to its receiver at tick k + ``delay`` + a draw in
0..``jitter`` (so with jitter, later messages may overtake earlier ones), unless the link is
cut at tick k or the copy is lost. Each direction (sender -> receiver) has its own
``LinkSettings``: loss probability, duplication probability (one extra copy), delay, jitter,
and a damage probability (the copy is replaced by ``damage(message, rng)``, if that returns
one). Cuts are windows of ticks per direction. Every random draw comes from one generator
seeded at construction, so a run is the same for the same seed and the same calls.

``due(receiver, tick)`` hands out what has arrived, in arrival order (then send order). A
test may also act on the messages in flight directly: ``drop``, ``duplicate`` and ``hold``
(deliver later) the k-th of ``in_flight``. ``counts`` and ``link_counts`` count what
happened per copy (sent, cut, lost, duplicated, damaged, delivered, dropped, held); ``log``
holds every (tick, sender, message) handed to the radio, cut or not.
"""

from __future__ import annotations

import math
from collections import Counter
from dataclasses import dataclass, replace

import numpy as np


def ticks(seconds: float, tick_s: float):
    """The whole number of ticks of ``tick_s`` s nearest ``seconds`` (inf stays inf: a cut
    for good)."""
    return seconds if math.isinf(seconds) else round(seconds / tick_s)


@dataclass(frozen=True)
class LinkSettings:
    """One direction of the radio: ``loss`` and ``duplicate`` and ``damage`` probabilities
    (0..1) per message, ``delay`` ticks at least (>= 1) plus up to ``jitter`` more."""

    loss: float = 0.0
    duplicate: float = 0.0
    delay: int = 1
    jitter: int = 0
    damage: float = 0.0

    def __post_init__(self):
        for name in ("loss", "duplicate", "damage"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ValueError(f"LinkSettings.{name} must be in [0, 1], got {getattr(self, name)}")
        if not (isinstance(self.delay, int) and self.delay >= 1):
            raise ValueError(f"LinkSettings.delay must be an integer >= 1 tick, got {self.delay!r}")
        if not (isinstance(self.jitter, int) and self.jitter >= 0):
            raise ValueError(f"LinkSettings.jitter must be an integer >= 0 ticks, got {self.jitter!r}")


@dataclass(frozen=True)
class Packet:
    """One copy in flight: arrives at ``due`` (tick); ``serial`` orders copies due together."""

    due: int
    serial: int
    sender: str
    receiver: str
    message: object


class LossyRadio:
    """The radio between ``endpoints`` (names), every direction with ``LinkSettings(**link)``
    until ``set_link`` changes it; ``damage(message, rng)`` makes a damaged copy of a
    message (or None: that message cannot be damaged)."""

    def __init__(self, endpoints, seed, *, damage=None, **link):
        self.endpoints = tuple(endpoints)
        if len(set(self.endpoints)) != len(self.endpoints) or len(self.endpoints) < 2:
            raise ValueError(f"LossyRadio: need two or more distinct endpoints, got {endpoints!r}")
        self.rng = np.random.default_rng(seed)
        self.damage = damage
        default = LinkSettings(**link)
        self.links = {(a, b): default for a in self.endpoints for b in self.endpoints if a != b}
        self.cuts: dict[tuple[str, str], list[tuple[float, float]]] = {k: [] for k in self.links}
        self.in_flight: list[Packet] = []
        self.log: list[tuple[int, str, object]] = []
        self.counts: Counter = Counter()
        self.link_counts: dict[tuple[str, str], Counter] = {k: Counter() for k in self.links}
        self._serial = 0

    # ------------------------------------------------------------------ links and cuts

    def _directions(self, sender=None, receiver=None) -> list[tuple[str, str]]:
        """The directions from ``sender`` to ``receiver`` (None: any endpoint)."""
        for name in (sender, receiver):
            if name is not None and name not in self.endpoints:
                raise ValueError(f"LossyRadio: unknown endpoint {name!r}")
        return [(a, b) for a, b in self.links if sender in (None, a) and receiver in (None, b)]

    def set_link(self, sender=None, receiver=None, **settings) -> None:
        """Change the settings of the directions from ``sender`` to ``receiver`` (None: any)."""
        for key in self._directions(sender, receiver):
            self.links[key] = replace(self.links[key], **settings)

    def cut(self, sender=None, receiver=None, start=0, end=math.inf) -> None:
        """Nothing sent from ``sender`` to ``receiver`` (None: any) at ticks start <= k < end
        gets through."""
        for key in self._directions(sender, receiver):
            self.cuts[key].append((start, end))

    def heal(self, sender=None, receiver=None, at=0) -> None:
        """Every cut of those directions ends by tick ``at`` (what was sent before stays lost)."""
        for key in self._directions(sender, receiver):
            self.cuts[key] = [(s, min(e, at)) for s, e in self.cuts[key] if s < at]

    def is_cut(self, sender: str, receiver: str, tick) -> bool:
        return any(s <= tick < e for s, e in self.cuts[(sender, receiver)])

    # ------------------------------------------------------------------ traffic

    def receivers(self, sender: str, message) -> list[str]:
        """Its ``addressee``; a message without one (a broadcast) goes to every other endpoint."""
        addressee = getattr(message, "addressee", None)
        if addressee is None:
            return [e for e in self.endpoints if e != sender]
        return [addressee]

    def send(self, sender: str, messages, tick: int) -> None:
        """Hand ``messages`` from ``sender`` to the radio at ``tick``."""
        for message in messages:
            self.log.append((tick, sender, message))
            for receiver in self.receivers(sender, message):
                self._send_one(sender, receiver, message, tick)

    def _count(self, key, what: str, n: int = 1) -> None:
        self.counts[what] += n
        self.link_counts[key][what] += n

    def _send_one(self, sender: str, receiver: str, message, tick: int) -> None:
        key = (sender, receiver)
        if key not in self.links:
            raise ValueError(f"LossyRadio: no link from {sender!r} to {receiver!r}")
        self._count(key, "sent")
        if self.is_cut(sender, receiver, tick):
            self._count(key, "cut")
            return
        link = self.links[key]
        copies = 1 + int(self.rng.random() < link.duplicate)
        if copies > 1:
            self._count(key, "duplicated")
        for _ in range(copies):
            if self.rng.random() < link.loss:
                self._count(key, "lost")
                continue
            copy = message
            if link.damage > 0.0 and self.damage is not None and self.rng.random() < link.damage:
                damaged = self.damage(message, self.rng)
                if damaged is not None:
                    copy = damaged
                    self._count(key, "damaged")
            extra = int(self.rng.integers(0, link.jitter + 1)) if link.jitter else 0
            self._queue(Packet(tick + link.delay + extra, 0, sender, receiver, copy))

    def _queue(self, packet: Packet) -> None:
        self._serial += 1
        self.in_flight.append(replace(packet, serial=self._serial))

    def due(self, receiver: str, tick: int) -> list:
        """The messages that reached ``receiver`` by ``tick``, in arrival order."""
        ready = sorted(
            (p for p in self.in_flight if p.receiver == receiver and p.due <= tick),
            key=lambda p: (p.due, p.serial),
        )
        if ready:
            taken = {p.serial for p in ready}
            self.in_flight = [p for p in self.in_flight if p.serial not in taken]
            for p in ready:
                self._count((p.sender, p.receiver), "delivered")
        return [p.message for p in ready]

    # ------------------------------------------------------------------ acting on the air

    def drop(self, k: int) -> Packet:
        """Lose the k-th message in flight."""
        packet = self.in_flight.pop(k)
        self._count((packet.sender, packet.receiver), "dropped")
        return packet

    def duplicate(self, k: int, later: int = 0) -> None:
        """A second copy of the k-th message in flight, arriving ``later`` ticks after it."""
        packet = self.in_flight[k]
        self._count((packet.sender, packet.receiver), "duplicated")
        self._queue(replace(packet, due=packet.due + later))

    def hold(self, k: int, ticks: int) -> None:
        """The k-th message in flight arrives ``ticks`` later (messages behind it overtake it)."""
        packet = self.in_flight[k]
        self.in_flight[k] = replace(packet, due=packet.due + ticks)
        self._count((packet.sender, packet.receiver), "held")

    def sent(self, cls=None, sender=None) -> list:
        """The messages handed to the radio, optionally only those of type ``cls`` and from
        ``sender``."""
        return [m for _, s, m in self.log if (cls is None or isinstance(m, cls)) and sender in (None, s)]
