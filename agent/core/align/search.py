"""Search for T_a_b minimising the picture distance: adaptive random walks, coarse to fine.

After Birk and Carpin (2006), as we implement their adaptive random walk: a walk over
(dx, dy, theta) whose next candidate is the current one plus Gaussian noise; a candidate
with a lower picture distance replaces the current one, and the spread of the noise adapts
to the walk's luck (it grows after a success and shrinks after a failure, within bounds),
so a walk strides across flat regions and settles into a minimum. Here many walks run in
lock-step (one vectorised batch per step), started from the best of a larger random draw
over the search space (the restarts), on downsampled maps first; the best distinct walks
carry over to the next finer level and end with a local pattern search on the maps' own
cells. The best two distinct end points give the ambiguity margin.

A transform is searched as the state (qx, qy, theta): the pivot, a point of frame b (the
centre of b's walls, or the meeting point), lands on q in frame a, and b is turned by theta
about it: ``T_a_b = (q - R(theta) pivot_b, theta)``. Steps in theta are scaled by the
radius of b's walls about the pivot, so that one step of either kind moves b's cells alike.

The search space is a ``GaussianGate`` (the thesis's gate around the meeting point) or a
``UniformBox`` (the whole transform space: theta uniform, the pivot anywhere on a's known
extent). No candidate outside the space is ever scored.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from agent.core.align.distance_maps import MapLevel
from agent.core.align.similarity import picture_distance
from protocol.params import Params, at_least, positive, require, within
from protocol.se2 import wrap


def transforms_of(states: np.ndarray, pivot_b: np.ndarray) -> np.ndarray:
    """States [n, 3] (qx m, qy m, theta rad) -> T_a_b [n, 3]."""
    states = np.asarray(states, float).reshape(-1, 3)
    c, s = np.cos(states[:, 2]), np.sin(states[:, 2])
    x = states[:, 0] - (c * pivot_b[0] - s * pivot_b[1])
    y = states[:, 1] - (s * pivot_b[0] + c * pivot_b[1])
    return np.column_stack([x, y, wrap(states[:, 2])])


def state_of(T_a_b, pivot_b: np.ndarray) -> np.ndarray:
    """T_a_b [3] -> its state (where the pivot lands, heading)."""
    T = np.asarray(T_a_b, float)
    c, s = math.cos(T[2]), math.sin(T[2])
    return np.array([T[0] + c * pivot_b[0] - s * pivot_b[1], T[1] + s * pivot_b[0] + c * pivot_b[1], T[2]])


@dataclass(frozen=True)
class GaussianGate:
    """Transforms near a prior: the pivot ``pivot_b`` (m, frame b) must land within
    ``radius_sigmas`` Mahalanobis of the Gaussian N(``center_a``, diag(``sigma_xy_m``^2,
    ``sigma_xy_m``^2, ``sigma_theta_rad``^2)) around (``center_a`` m in frame a,
    ``theta_rad``)."""

    pivot_b: np.ndarray
    center_a: np.ndarray
    theta_rad: float
    sigma_xy_m: float
    sigma_theta_rad: float
    radius_sigmas: float

    def __post_init__(self):
        require(
            self.sigma_xy_m > 0.0 and self.sigma_theta_rad > 0.0 and self.radius_sigmas > 0.0,
            f"GaussianGate: sigmas and radius must be > 0, got {self.sigma_xy_m}, "
            f"{self.sigma_theta_rad}, {self.radius_sigmas}",
        )

    def _normalised(self, states: np.ndarray) -> np.ndarray:
        return np.column_stack(
            [
                (states[:, 0] - self.center_a[0]) / self.sigma_xy_m,
                (states[:, 1] - self.center_a[1]) / self.sigma_xy_m,
                wrap(states[:, 2] - self.theta_rad) / self.sigma_theta_rad,
            ]
        )

    def sigmas(self, states: np.ndarray) -> np.ndarray:
        """Mahalanobis distance [n] of states [n, 3] from the gate's centre, sigmas."""
        z = self._normalised(np.asarray(states, float).reshape(-1, 3))
        return np.sqrt(np.einsum("ij,ij->i", z, z))

    def contains(self, states: np.ndarray) -> np.ndarray:
        """Whether each of the states [n, 3] lies within the gate's radius."""
        return self.sigmas(states) <= self.radius_sigmas

    def centre(self) -> np.ndarray:
        """The gate's mean state (the prior itself), always scored first."""
        return np.array([self.center_a[0], self.center_a[1], self.theta_rad])

    def sample(self, n: int, rng: np.random.Generator) -> np.ndarray:
        """``n`` states from the Gaussian; a draw beyond the radius is pulled onto it."""
        z = rng.standard_normal((n, 3))
        norm = np.linalg.norm(z, axis=1)
        z *= np.minimum(1.0, (1.0 - 1e-9) * self.radius_sigmas / np.maximum(norm, 1e-12))[:, None]
        return np.column_stack(
            [
                self.center_a[0] + self.sigma_xy_m * z[:, 0],
                self.center_a[1] + self.sigma_xy_m * z[:, 1],
                wrap(self.theta_rad + self.sigma_theta_rad * z[:, 2]),
            ]
        )


@dataclass(frozen=True)
class UniformBox:
    """The whole transform space: the pivot ``pivot_b`` (m, frame b) lands anywhere in the
    box [``lo_a``, ``hi_a``] (m, frame a), at any heading."""

    pivot_b: np.ndarray
    lo_a: np.ndarray
    hi_a: np.ndarray

    def __post_init__(self):
        require(
            bool(np.all(np.asarray(self.hi_a) > np.asarray(self.lo_a))),
            f"UniformBox: need hi_a > lo_a, got {self.lo_a}, {self.hi_a}",
        )

    def contains(self, states: np.ndarray) -> np.ndarray:
        """Whether each of the states [n, 3] lies in the box."""
        states = np.asarray(states, float).reshape(-1, 3)
        return np.all((states[:, :2] >= self.lo_a) & (states[:, :2] <= self.hi_a), axis=1)

    def centre(self) -> None:
        """No preferred state."""
        return None

    def sigmas(self, states: np.ndarray) -> np.ndarray:
        """No gate: nan [n]."""
        return np.full(len(np.asarray(states).reshape(-1, 3)), math.nan)

    def sample(self, n: int, rng: np.random.Generator) -> np.ndarray:
        """``n`` states uniform over the box and all headings."""
        q = rng.uniform(self.lo_a, self.hi_a, size=(n, 2))
        return np.column_stack([q, rng.uniform(-math.pi, math.pi, n)])


@dataclass(frozen=True)
class SearchParams(Params):
    """Adaptive random walk, coarse to fine. Level k below means the k-th of the levels the
    search is given (coarsest first); the last level is only refined."""

    initial_samples: int = at_least(2000, 1)  # candidates drawn from the space, scored at level 0
    walkers: int = at_least(64, 1)  # the best of them start one walk each
    iterations: tuple[int, ...] = (40, 25)  # walk steps at each level but the last
    survivors: tuple[int, ...] = (8, 3)  # distinct walks kept after each level but the last
    step_cells: float = positive(2.0)  # first step std at a level, in that level's cells
    step_grow: float = positive(1.5)  # a step std grows by this after a successful step
    # ... and shrinks by this after a failed one
    step_shrink: float = within(0.85, 0.0, 1.0, lo_open=True, hi_open=True)
    min_step_cells: float = positive(0.3)  # step std at least this, in the level's cells
    max_step_cells: float = positive(12.0)  # step std at most this, in the level's cells
    refine_start_cells: float = positive(2.0)  # pattern search: first step, cells of the last level
    refine_stop_cells: float = positive(0.2)  # ... halved until below this, cells of the last level
    refine_max_rounds: int = at_least(30, 1)  # pattern-search rounds at most
    # two solutions are distinct when b's walls move more than this between them
    # (|dq| + wall radius * |dtheta|)
    distinct_m: float = positive(0.6)

    def check(self):
        require(self.walkers <= self.initial_samples, "need initial_samples >= walkers")
        require(
            len(self.iterations) == len(self.survivors) and min(self.survivors, default=1) >= 1,
            "need one survivors count >= 1 per level with iterations",
        )
        require(min(self.iterations, default=0) >= 0, "iterations must be >= 0")
        require(self.step_grow > 1.0, "need step_grow > 1")
        require(
            self.min_step_cells <= self.step_cells <= self.max_step_cells,
            "need min_step_cells <= step_cells <= max_step_cells",
        )
        require(
            self.refine_stop_cells <= self.refine_start_cells, "need refine_stop_cells <= refine_start_cells"
        )


@dataclass(frozen=True)
class SearchResult:
    """``T_a_b``: the best transform; ``picture_distance_m``: its eq. 2 on the last level's
    point sets (m). ``runner_up_T_a_b`` / ``runner_up_picture_distance_m``: the best
    solution distinct from it (None / nan if the search found none); ``ambiguity_margin``:
    (runner-up - best) / runner-up, 1 when there is no runner-up. ``prior_sigmas``: the
    best's Mahalanobis distance from the gate's centre (nan for a ``UniformBox``).
    ``evaluated``: how many candidates were scored."""

    T_a_b: np.ndarray
    picture_distance_m: float
    runner_up_T_a_b: np.ndarray | None
    runner_up_picture_distance_m: float
    ambiguity_margin: float
    prior_sigmas: float
    evaluated: int


def ambiguity_margin(best_m: float, runner_up_m: float | None) -> float:
    """(runner-up - best) / runner-up of two picture distances (m): 1 without a runner-up
    (None), 0 when the runner-up fits perfectly."""
    if runner_up_m is None:
        return 1.0
    return (runner_up_m - best_m) / runner_up_m if runner_up_m > 0.0 else 0.0


def wall_radius(level_b: MapLevel, pivot_b: np.ndarray) -> float:
    """RMS distance (m) of b's occupied points from the pivot; at least one cell."""
    d = level_b.occupied_points - pivot_b
    return max(
        float(np.sqrt(np.mean(np.einsum("ij,ij->i", d, d)))) if len(d) else 0.0, level_b.geometry.resolution
    )


def _distinct(states: np.ndarray, costs: np.ndarray, count: int, radius_m: float, distinct_m: float):
    """Indices of at most ``count`` states, best first, each distinct from those before."""
    kept: list[int] = []
    for i in np.argsort(costs, kind="stable"):
        if not np.isfinite(costs[i]):
            break
        if all(_separation(states[i], states[j], radius_m) > distinct_m for j in kept):
            kept.append(int(i))
            if len(kept) == count:
                break
    return kept


def _separation(s1: np.ndarray, s2: np.ndarray, radius_m: float) -> float:
    return math.hypot(s1[0] - s2[0], s1[1] - s2[1]) + radius_m * abs(float(wrap(s1[2] - s2[2])))


def walls_moved_m(T1_a_b, T2_a_b, pivot_b: np.ndarray, radius_m: float) -> float:
    """How far b's walls (of RMS radius ``radius_m`` m about ``pivot_b``, frame b) move
    between two transforms, m: the pivot's displacement plus radius times the turn."""
    return _separation(state_of(T1_a_b, pivot_b), state_of(T2_a_b, pivot_b), radius_m)


def gate_around(
    T_a_b, pivot_b: np.ndarray, sigma_xy_m: float, sigma_theta_rad: float, radius_sigmas: float
) -> GaussianGate:
    """The Gaussian gate centred on a given T_a_b: ``pivot_b`` (m, frame b) lands near where
    T_a_b puts it, at T_a_b's heading."""
    state = state_of(T_a_b, pivot_b)
    return GaussianGate(
        pivot_b=pivot_b,
        center_a=state[:2],
        theta_rad=float(state[2]),
        sigma_xy_m=sigma_xy_m,
        sigma_theta_rad=sigma_theta_rad,
        radius_sigmas=radius_sigmas,
    )


class _Scorer:
    """Picture distance of states at one level pair, counting evaluations; outside the
    space scores +inf without evaluation."""

    def __init__(self, space: GaussianGate | UniformBox, level_a: MapLevel, level_b: MapLevel):
        self.space, self.level_a, self.level_b = space, level_a, level_b
        self.evaluated = 0

    def __call__(self, states: np.ndarray) -> np.ndarray:
        costs = np.full(len(states), np.inf)
        inside = self.space.contains(states)
        if inside.any():
            T = transforms_of(states[inside], self.space.pivot_b)
            costs[inside] = picture_distance(self.level_a, self.level_b, T)
            self.evaluated += int(inside.sum())
        return costs


def _walk(
    score: _Scorer,
    states: np.ndarray,
    costs: np.ndarray,
    iterations: int,
    cell_m: float,
    radius_m: float,
    params: SearchParams,
    rng: np.random.Generator,
):
    """Adaptive random walks from ``states`` [w, 3] (scored ``costs``), all in lock-step."""
    step = np.full(len(states), params.step_cells * cell_m)
    lo, hi = params.min_step_cells * cell_m, params.max_step_cells * cell_m
    scale = np.array([1.0, 1.0, 1.0 / radius_m])
    for _ in range(iterations):
        proposal = states + rng.standard_normal(states.shape) * scale * step[:, None]
        proposal[:, 2] = wrap(proposal[:, 2])
        c = score(proposal)
        better = c < costs
        states = np.where(better[:, None], proposal, states)
        costs = np.where(better, c, costs)
        step = np.clip(np.where(better, step * params.step_grow, step * params.step_shrink), lo, hi)
    return states, costs


def _refine(
    score: _Scorer,
    states: np.ndarray,
    costs: np.ndarray,
    cell_m: float,
    radius_m: float,
    params: SearchParams,
):
    """Pattern search from each state: try +-step along x, y and theta (theta steps scaled by
    the wall radius), move to the best improvement, halve the step when none improves."""
    step = np.full(len(states), params.refine_start_cells * cell_m)
    stop = params.refine_stop_cells * cell_m
    moves = np.array([[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1]], float)
    moves[:, 2] /= radius_m
    for _ in range(params.refine_max_rounds):
        active = step >= stop
        if not active.any():
            break
        idx = np.flatnonzero(active)
        trial = (states[idx, None, :] + moves[None] * step[idx, None, None]).reshape(-1, 3)
        trial[:, 2] = wrap(trial[:, 2])
        c = score(trial).reshape(len(idx), len(moves))
        best = np.argmin(c, axis=1)
        best_cost = c[np.arange(len(idx)), best]
        improved = best_cost < costs[idx]
        moved = idx[improved]
        states[moved] = trial.reshape(len(idx), len(moves), 3)[improved, best[improved]]
        costs[moved] = best_cost[improved]
        step[idx[~improved]] *= 0.5
    return states, costs


def search(
    levels_a: tuple[MapLevel, ...],
    levels_b: tuple[MapLevel, ...],
    space: GaussianGate | UniformBox,
    params: SearchParams,
    rng: np.random.Generator,
) -> SearchResult:
    """Minimise the picture distance of b moved into a over ``space`` (``GaussianGate`` or
    ``UniformBox``). ``levels_a`` / ``levels_b``: the two maps' levels, coarsest first, one
    more than ``params.iterations`` has entries; every random draw comes from ``rng``."""
    if len(levels_a) != len(levels_b) or len(levels_a) != len(params.iterations) + 1:
        raise ValueError(
            f"search: need {len(params.iterations) + 1} levels per map, got "
            f"{len(levels_a)} and {len(levels_b)}"
        )
    pivot = np.asarray(space.pivot_b, float)
    radius = wall_radius(levels_b[-1], pivot)
    scorers = [_Scorer(space, a, b) for a, b in zip(levels_a, levels_b, strict=True)]
    states = space.sample(params.initial_samples, rng)
    centre = space.centre()
    if centre is not None:
        states[0] = centre
    costs = scorers[0](states)
    order = np.argsort(costs, kind="stable")[: params.walkers]
    states, costs = states[order], costs[order]
    for k, (iterations, survivors) in enumerate(zip(params.iterations, params.survivors, strict=True)):
        cell = levels_a[k].geometry.resolution
        states, costs = _walk(scorers[k], states, costs, iterations, cell, radius, params, rng)
        keep = _distinct(states, costs, survivors, radius, params.distinct_m)
        states = states[keep]
        costs = scorers[k + 1](states)
    cell = levels_a[-1].geometry.resolution
    states, costs = _refine(scorers[-1], states, costs, cell, radius, params)
    keep = _distinct(states, costs, 2, radius, params.distinct_m)
    best_m = float(costs[keep[0]])
    runner_up = keep[1] if len(keep) > 1 else None
    runner_up_m = None if runner_up is None else float(costs[runner_up])
    return SearchResult(
        T_a_b=transforms_of(states[keep[0]], pivot)[0],
        picture_distance_m=best_m,
        runner_up_T_a_b=None if runner_up is None else transforms_of(states[runner_up], pivot)[0],
        runner_up_picture_distance_m=math.nan if runner_up_m is None else runner_up_m,
        ambiguity_margin=ambiguity_margin(best_m, runner_up_m),
        prior_sigmas=float(space.sigmas(states[keep[0]])[0]),
        evaluated=sum(scorer.evaluated for scorer in scorers),
    )
