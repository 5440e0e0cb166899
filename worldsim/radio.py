"""The radio link model: who can hear whom, as pure functions of positions and walls.

The world evaluates ``link_table`` every tick and sends each robot its row; agents drop
peer packets with the row's loss probability. The same segment-crossing kernel
(``walls_crossed``) is the line-of-sight test of the simulated peer detector.

Loss model (per packet, symmetric)::

    pass  = (1 - base_loss) * (1 - wall_loss) ** walls * fade(distance)
    loss  = 1 - pass
    fade  = 1                                   for d <= fade_start * radio_range_m
          = linear from 1 down to 0             up to d = radio_range_m
          = 0 (loss 1: out of range)            beyond

Positions and walls are in metres, in any one frame (the world frame in the simulator).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from protocol.messages import LinkFault
from protocol.params import Params, fraction, positive

_CHUNK_ELEMENTS = 1 << 20  # bound on (pairs x walls) temporaries in walls_crossed


@dataclass(frozen=True)
class LinkParams(Params):
    radio_range_m: float = positive(15.0)  # at and beyond this distance nothing is heard (loss 1)
    base_loss: float = fraction(0.02)  # packet-loss probability at short range in line of sight
    wall_loss: float = fraction(0.3)  # loss probability added by each wall crossed (independently)
    fade_start: float = fraction(0.8)  # fraction of radio_range_m where the signal starts fading


def walls_crossed(p: np.ndarray, q: np.ndarray, walls: np.ndarray) -> np.ndarray:
    """Number of walls that each segment p[i]-q[i] properly crosses.

    ``p``, ``q`` float [k, 2] endpoints (m); ``walls`` float [m, 4] segments (x1, y1, x2, y2).
    Returns int64 [k]. Touching a wall's endpoint or running along a wall does not count
    (strict orientation tests), so a sight line grazing a corner is clear.
    """
    p = np.asarray(p, float).reshape(-1, 2)
    q = np.asarray(q, float).reshape(-1, 2)
    walls = np.asarray(walls, float).reshape(-1, 4)
    counts = np.zeros(len(p), dtype=np.int64)
    if len(p) == 0 or len(walls) == 0:
        return counts
    ax, ay, bx, by = walls[:, 0], walls[:, 1], walls[:, 2], walls[:, 3]
    step = max(1, _CHUNK_ELEMENTS // len(walls))
    for lo in range(0, len(p), step):
        px, py = p[lo : lo + step, 0:1], p[lo : lo + step, 1:2]  # [c, 1]
        qx, qy = q[lo : lo + step, 0:1], q[lo : lo + step, 1:2]
        dx, dy = qx - px, qy - py
        # Sides of the wall endpoints relative to the line p->q, and of p, q relative to the wall.
        side_a = dx * (ay - py) - dy * (ax - px)  # [c, m]
        side_b = dx * (by - py) - dy * (bx - px)
        ex, ey = bx - ax, by - ay
        side_p = ex * (py - ay) - ey * (px - ax)
        side_q = ex * (qy - ay) - ey * (qx - ax)
        crossing = (side_a * side_b < 0.0) & (side_p * side_q < 0.0)
        counts[lo : lo + step] = crossing.sum(axis=1)
    return counts


def pairwise_walls_crossed(positions: np.ndarray, walls: np.ndarray) -> np.ndarray:
    """Symmetric int64 [n, n]: walls crossed by the straight line between robots i and j."""
    positions = np.asarray(positions, float).reshape(-1, 2)
    n = len(positions)
    i, j = np.triu_indices(n, k=1)
    out = np.zeros((n, n), dtype=np.int64)
    counts = walls_crossed(positions[i], positions[j], walls)
    out[i, j] = counts
    out[j, i] = counts
    return out


def link_loss(distance: np.ndarray, walls: np.ndarray, params: LinkParams) -> np.ndarray:
    """Packet-loss probability in [0, 1] for distances (m) and wall counts of the same shape."""
    distance = np.asarray(distance, float)
    r0 = params.fade_start * params.radio_range_m
    if params.radio_range_m > r0:
        fade = np.clip((params.radio_range_m - distance) / (params.radio_range_m - r0), 0.0, 1.0)
    else:
        fade = (distance < params.radio_range_m).astype(float)
    fade = np.where(distance >= params.radio_range_m, 0.0, fade)
    passing = (1.0 - params.base_loss) * (1.0 - params.wall_loss) ** np.asarray(walls) * fade
    return np.clip(1.0 - passing, 0.0, 1.0)


def cut_faults(cuts) -> list[LinkFault]:
    """``world.cuts`` (robot a, robot b, from s, until s) as link faults numbered 0 (any
    fault the orchestrator sends wins over them)."""
    return [LinkFault(0, "cut", (a, b), (b, a), 1.0, t0, t1) for a, b, t0, t1 in cuts]


def fault_loss(faults, robot_ids, stamp_s: float) -> np.ndarray | None:
    """The chaos loss of every pair at sim time ``stamp_s`` from ``faults`` (``LinkFault``s
    active on ``[from_s, until_s)``; on a pair the one numbered highest wins, both ways):
    float [n, n] over ``robot_ids``, NaN where no fault is active, or None when none is.
    Robots a fault names that are not in ``robot_ids`` are left out."""
    active = sorted((f for f in faults if f.from_s <= stamp_s < f.until_s), key=lambda f: f.number)
    if not active:
        return None
    index = {rid: i for i, rid in enumerate(robot_ids)}
    extra = np.full((len(robot_ids),) * 2, np.nan)
    for fault in active:
        for a, b in fault.pairs():
            if a in index and b in index:
                extra[index[a], index[b]] = extra[index[b], index[a]] = fault.loss
    return extra


def link_table(
    positions: np.ndarray, walls: np.ndarray, params: LinkParams, extra_loss: np.ndarray | None = None
):
    """The radio between every pair of robots.

    ``positions`` float [n, 2] (m), ``walls`` float [m, 4]. ``loss[i, j]`` is the probability
    that robot i misses a packet sent by robot j (row i is robot i's ``LinkRow``); the model
    is symmetric. ``extra_loss`` optional float [n, n] chaos loss (``fault_loss``): a finite
    entry is lost on top of the model, independently (``pass = (1 - loss) * (1 - extra)``,
    so 1 cuts the pair), NaN keeps the model. Returns ``(distance [n, n] m, walls_crossed
    [n, n] int64, loss [n, n])``; the diagonal is distance 0, 0 walls, loss 0.
    """
    positions = np.asarray(positions, float).reshape(-1, 2)
    n = len(positions)
    distance = np.linalg.norm(positions[:, None, :] - positions[None, :, :], axis=-1)
    crossed = pairwise_walls_crossed(positions, walls)
    loss = link_loss(distance, crossed, params)
    if extra_loss is not None:
        extra = np.asarray(extra_loss, float)
        if extra.shape != (n, n):
            raise ValueError(f"extra_loss has shape {extra.shape}, expected {(n, n)}")
        faulty = np.isfinite(extra)
        if np.any((extra[faulty] < 0.0) | (extra[faulty] > 1.0)):
            raise ValueError("extra_loss entries must be probabilities in [0, 1] or NaN")
        loss = np.where(faulty, 1.0 - (1.0 - loss) * (1.0 - np.where(faulty, extra, 0.0)), loss)
    np.fill_diagonal(loss, 0.0)
    return distance, crossed, loss
