"""How an agent follows the world it hears, across world restarts: which ticks it takes, and
the odometry and clock it hands its core, continuous over every new world.

A world names itself by its epoch (a fresh id at every start). Within an epoch a tick is
taken only if it comes after the last one taken and at most ``window_ticks`` after it; a
new epoch starts the window again, and the epochs before it are retired (their late
messages are stale). At a new world the agent assumes its robot did not move in between: the
new world's odometry frame is placed so that its first pose is the last one taken, and a
clock that went back is shifted to go on from the last stamp. Pure.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from protocol.se2 import compose, inverse

MAX_RETIRED = 64  # epochs remembered as retired


@dataclass(frozen=True)
class WorldLink:
    """``epoch`` and ``last_seq``: the world and tick of the last tick taken (None before the
    first); ``retired``: the epochs of the worlds before; ``T_odom_world``: the current world's
    odometry frame in this agent's (None: the same); ``stamp_offset_s``: added to the current
    world's clock; ``last_odom``, ``last_stamp_s``, ``last_dt_s``: the last tick taken, in this
    agent's frame and clock, and the clock's last step."""

    epoch: int | None = None
    last_seq: int | None = None
    retired: tuple = ()
    T_odom_world: tuple | None = None
    stamp_offset_s: float = 0.0
    last_odom: tuple | None = None
    last_stamp_s: float | None = None
    last_dt_s: float = 0.0


@dataclass(frozen=True)
class Tick:
    """What to do with a tick: ``kind`` is ``take``, ``repeat`` (the last tick again),
    ``stale`` (an earlier tick or world) or ``beyond`` (past the window). For ``take``:
    ``link`` after it, the ``odom`` pose and ``stamp_s`` for the core, ``skipped`` ticks of
    this world never taken, and ``new_world`` when the tick opens an epoch after another."""

    kind: str
    link: WorldLink
    odom: tuple = ()
    stamp_s: float = 0.0
    skipped: int = 0
    new_world: bool = False


def follow_tick(link: WorldLink, epoch: int, seq: int, stamp_s: float, odom, window_ticks: int) -> Tick:
    """How ``link`` takes tick ``seq`` of world ``epoch`` at ``stamp_s`` with odometry ``odom``."""
    if epoch == link.epoch:
        if seq == link.last_seq:
            return Tick("repeat", link)
        if seq < link.last_seq:
            return Tick("stale", link)
        if seq > link.last_seq + window_ticks:
            return Tick("beyond", link)
        return _taken(link, seq, stamp_s, odom, skipped=seq - link.last_seq - 1)
    if epoch in link.retired:
        return Tick("stale", link)
    if link.epoch is None:
        return _taken(WorldLink(epoch=epoch), seq, stamp_s, odom, skipped=0)
    T_odom_world = tuple(
        float(v) for v in compose(np.asarray(link.last_odom), inverse(np.asarray(odom, float)))
    )
    resumed = link.last_stamp_s + link.last_dt_s
    fresh = WorldLink(
        epoch=epoch,
        retired=(*link.retired, link.epoch)[-MAX_RETIRED:],
        T_odom_world=T_odom_world,
        stamp_offset_s=max(0.0, resumed - stamp_s),
        last_odom=link.last_odom,
        last_stamp_s=link.last_stamp_s,
        last_dt_s=link.last_dt_s,
    )
    tick = _taken(fresh, seq, stamp_s, odom, skipped=0)
    return Tick("take", tick.link, tick.odom, tick.stamp_s, 0, new_world=True)


def _taken(link: WorldLink, seq: int, stamp_s: float, odom, skipped: int) -> Tick:
    if link.T_odom_world is not None:
        odom = tuple(float(v) for v in compose(np.asarray(link.T_odom_world), np.asarray(odom, float)))
    stamp_s = stamp_s + link.stamp_offset_s
    dt_s = stamp_s - link.last_stamp_s if link.last_stamp_s is not None else 0.0
    after = WorldLink(
        epoch=link.epoch,
        last_seq=seq,
        retired=link.retired,
        T_odom_world=link.T_odom_world,
        stamp_offset_s=link.stamp_offset_s,
        last_odom=tuple(odom),
        last_stamp_s=stamp_s,
        last_dt_s=dt_s if dt_s > 0 else link.last_dt_s,
    )
    return Tick("take", after, tuple(odom), stamp_s, skipped)
