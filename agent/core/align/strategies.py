"""Merge strategies: propose a transform between two maps with its evidence and verdict,
and verify a transform someone else proposed (pure functions of maps, params and a
seeded generator).

``basic`` is Birk and Carpin's map merging as the thesis's baseline: an adaptive random
walk over the whole transform space at every data exchange, accepted on the acceptance
index alone (omega >= 0.98).

``clustered`` is the thesis's method (chapter 4): only after the peer was localized
(a ``MeetingPrior``), and only over transforms inside a Gaussian gate around the meeting
point, accepted on the full evidence (enough overlap and shared wall, few walls in the
other map's free space, a clear margin over any distinct other solution, omega).

The gate, as we read thesis 4.4 and 5.2.1: the Gaussian has its mean at the meeting point
c (where the observing robot localized its peer, frame a) and standard deviation
k = alpha * grid size (alpha = 7 at 5 cm: k = 0.35 m, under the robot's 0.5 m diameter,
which the thesis takes as k's upper bound). A candidate T_a_b passes when it carries the
peer's meeting point as b knows it (the guess's preimage of c) to within the gate of c.
The thesis gates position only; the partial localization also gives a heading and both
come with their own uncertainty, so here the position sigma is k widened by the
localization's (sqrt(k^2 + sigma_xy^2)), the heading sigma is the localization's (at least
``min_sigma_theta_rad``), and "enclosed" means within ``gate_radius_sigmas`` Mahalanobis.

Maps are ROS int8 occupancy (-1 unknown, 0..100) with their ``GridGeometry``, each in its
own map frame; both must have the same cell size.
"""

from __future__ import annotations

import math
from dataclasses import MISSING, dataclass, field, replace
from typing import Protocol

import numpy as np

from agent.core.align.distance_maps import LevelSpec, MapLevel, map_levels, within_disc
from agent.core.align.search import (
    GaussianGate,
    SearchParams,
    SearchResult,
    UniformBox,
    gate_around,
    search,
    wall_radius,
    walls_moved_m,
)
from agent.core.align.similarity import MergeEvidence, merge_evidence, observed_near
from protocol.grid import GridGeometry
from protocol.params import Params, fraction, nested, non_negative, positive, require
from protocol.se2 import inverse, transform_points


@dataclass(frozen=True)
class MeetingPrior:
    """What partial localization says about T_a_b: ``T_a_b_guess`` (x m, y m, theta rad),
    the standard deviations of the peer's localized position (``sigma_xy_m``, m) and
    heading (``sigma_theta_rad``, rad), and ``meeting_xy_a``: where the peer was localized,
    the meeting point c in frame a (m)."""

    T_a_b_guess: np.ndarray
    sigma_xy_m: float
    sigma_theta_rad: float
    meeting_xy_a: np.ndarray

    def __post_init__(self):
        guess = np.array(self.T_a_b_guess, float)
        meeting = np.array(self.meeting_xy_a, float)
        require(
            guess.shape == (3,)
            and meeting.shape == (2,)
            and bool(np.all(np.isfinite(guess)) and np.all(np.isfinite(meeting))),
            f"MeetingPrior: need a finite T_a_b_guess of 3 and meeting_xy_a of 2, "
            f"got {self.T_a_b_guess!r}, {self.meeting_xy_a!r}",
        )
        require(
            self.sigma_xy_m >= 0.0 and self.sigma_theta_rad >= 0.0,
            f"MeetingPrior: sigmas must be >= 0, got {self.sigma_xy_m}, {self.sigma_theta_rad}",
        )
        for name, value in (("T_a_b_guess", guess), ("meeting_xy_a", meeting)):
            value.setflags(write=False)
            object.__setattr__(self, name, value)


@dataclass(frozen=True)
class MergeDecision:
    """``T_a_b`` proposed (or verified), the ``evidence`` behind it, the verdict and a
    one-line ``reason`` (the first failed test, or what passed)."""

    T_a_b: np.ndarray
    evidence: MergeEvidence
    accepted: bool
    reason: str

    def __post_init__(self):
        T = np.array(self.T_a_b, float)
        T.setflags(write=False)
        object.__setattr__(self, "T_a_b", T)


@dataclass(frozen=True)
class VerdictParams(Params):
    """Thresholds a transform's evidence must meet to be accepted (see ``MergeEvidence``)."""

    min_acceptance_index: float = fraction(MISSING)  # omega (eq. 4) at least this
    min_overlap_m2: float = non_negative(0.0)  # area known in both maps at least this
    min_shared_wall_m: float = non_negative(0.0)  # wall length in the overlap at least this
    max_wall_contradiction_rate: float = fraction(1.0)  # walls in the other's free space at most this rate
    min_constraint_m: float = non_negative(0.0)  # least_constraint_m at least this
    # the transform at most this far from the gate's centre (a best fit on the gate's edge may be
    # cut off), sigmas
    max_prior_sigmas: float = positive(math.inf, finite=False)
    min_ambiguity_margin: float = fraction(0.0)  # search margin over a distinct solution at least this
    # a wall this close (Manhattan) to the other map's wall matches it (least_constraint_m)
    wall_tolerance_cells: int = non_negative(2)
    # m; a wall on the other map's free space contradicts it only farther than this (Manhattan,
    # in the judged level's cells) from every wall of the other map. 0.1 m suits the simulated
    # laser's maps (basic, clustered); real maps need 0.2 m (global's, ROBOT_MAP_VERDICT)
    wall_contradiction_depth_m: float = non_negative(0.1)
    probe_shift_m: float = positive(0.25)  # least_constraint's probe shift
    probe_turn_rad: float = positive(0.0524)  # ... and turn (3 degrees)
    # m; given the judging robot's path (``path_a``), a wall of the other map contradicts
    # only on my free space this near where I have been (0, the default: both ways, on every
    # cell). 1.5 keeps mit-csail's right merges, but on an intel excerpt merges 0.55 m off
    # were kept to the end (docs/benchmarks.md, 2026-12-24): off until that is understood
    observed_within_m: float = non_negative(0.0)
    # m of the other map's wall that must land there for that; less: both ways, every cell
    observed_min_wall_m: float = non_negative(2.0)


def judge(evidence: MergeEvidence, verdict: VerdictParams) -> tuple[bool, str]:
    """(accepted, reason): the evidence against each threshold, in a fixed order; an
    ambiguity margin, prior distance or meeting contradiction rate of nan (not measured) is
    not tested."""
    e, v = evidence, verdict
    tests = (
        (e.overlap_m2 >= v.min_overlap_m2, f"overlap {e.overlap_m2:.1f} m2 < {v.min_overlap_m2:g}"),
        (
            e.shared_wall_m >= v.min_shared_wall_m,
            f"shared wall {e.shared_wall_m:.1f} m < {v.min_shared_wall_m:g}",
        ),
        (
            e.wall_contradiction_rate <= v.max_wall_contradiction_rate,
            f"wall contradictions {e.wall_contradiction_rate:.3f} > {v.max_wall_contradiction_rate:g}",
        ),
        (
            math.isnan(e.meeting_contradiction_rate)
            or e.meeting_contradiction_rate <= v.max_wall_contradiction_rate,
            f"contradicts the maps where the robots met: wall contradictions "
            f"{e.meeting_contradiction_rate:.3f} > {v.max_wall_contradiction_rate:g}",
        ),
        (
            e.least_constraint_m >= v.min_constraint_m,
            f"weakly constrained: {e.least_constraint_m:.2f} m < {v.min_constraint_m:g}",
        ),
        (
            math.isnan(e.prior_sigmas) or e.prior_sigmas <= v.max_prior_sigmas,
            f"on the gate's edge: {e.prior_sigmas:.2f} sigmas > {v.max_prior_sigmas:g}",
        ),
        (
            math.isnan(e.ambiguity_margin) or e.ambiguity_margin >= v.min_ambiguity_margin,
            f"ambiguous: margin {e.ambiguity_margin:.3f} < {v.min_ambiguity_margin:g}",
        ),
        (
            e.acceptance_index >= v.min_acceptance_index,
            f"acceptance index {e.acceptance_index:.3f} < {v.min_acceptance_index:g}",
        ),
    )
    for passed, failure in tests:
        if not passed:
            return False, failure
    return True, (
        f"accepted: omega {e.acceptance_index:.3f}, overlap {e.overlap_m2:.1f} m2, "
        f"contradictions {e.wall_contradiction_rate:.3f}"
    )


def _global_levels() -> tuple[LevelSpec, ...]:
    return (
        LevelSpec(
            cell_m=0.4, cap_cells=10, max_occupied_points=400, max_free_points=300, unknown_cap_cells=2
        ),
        LevelSpec(
            cell_m=0.2, cap_cells=10, max_occupied_points=600, max_free_points=300, unknown_cap_cells=2
        ),
        LevelSpec(
            cell_m=0.05, cap_cells=10, max_occupied_points=1500, max_free_points=500, unknown_cap_cells=2
        ),
    )


def fine_levels() -> tuple[LevelSpec, ...]:
    """0.1 and 0.05 m cells: a search near a known transform (``global``'s refinement)."""
    return (
        LevelSpec(
            cell_m=0.1, cap_cells=10, max_occupied_points=1000, max_free_points=600, unknown_cap_cells=2
        ),
        LevelSpec(
            cell_m=0.05, cap_cells=10, max_occupied_points=2000, max_free_points=1000, unknown_cap_cells=2
        ),
    )


def _gated_levels() -> tuple[LevelSpec, ...]:
    return _global_levels()[1:]


@dataclass(frozen=True)
class BasicParams(Params):
    """``basic``: the search levels (coarsest first; the last should be the maps' own cell
    size, which is where the evidence is taken), the search, the verdict (the thesis:
    omega >= 0.98 and nothing else) and how far the search space reaches."""

    levels: tuple[LevelSpec, ...] = field(default_factory=_global_levels)  # 0.4, 0.2, 0.05 m cells
    search: SearchParams = nested(SearchParams)  # walks over the whole space
    verdict: VerdictParams = field(default_factory=lambda: VerdictParams(min_acceptance_index=0.98))
    # b's wall centre may land this many b wall radii outside the box of a's walls (partial overlaps)
    box_margin_radii: float = non_negative(0.5)


@dataclass(frozen=True)
class ClusteredParams(Params):
    """``clustered``: levels and search as ``BasicParams`` (over the gate only), the gate
    (thesis 4.4 and Table 5.1) and the verdict on the full evidence, over the whole overlap
    and over the disc of ``meeting_radius_m`` around the meeting point."""

    levels: tuple[LevelSpec, ...] = field(default_factory=_gated_levels)  # 0.2, 0.05 m cells
    search: SearchParams = field(
        default_factory=lambda: SearchParams(  # walks inside the gate
            initial_samples=200, walkers=16, iterations=(25,), survivors=(4,)
        )
    )
    alpha: float = positive(7.0)  # gate std k = alpha * map a's cell size (Table 5.1)
    min_sigma_theta_rad: float = positive(0.05)  # gate heading std at least this
    gate_radius_sigmas: float = positive(3.0)  # the gate encloses this Mahalanobis radius, sigmas
    # m; the transform must also fit the maps within this of the meeting point, where the peer
    # was localized (bent maps: the best fit over a large old overlap can be off there)
    meeting_radius_m: float = positive(8.0)
    verdict: VerdictParams = field(
        default_factory=lambda: VerdictParams(  # calibrated: see the note
            min_acceptance_index=0.85,
            min_overlap_m2=4.0,
            min_shared_wall_m=4.0,
            max_wall_contradiction_rate=0.2,
            min_constraint_m=0.5,
            max_prior_sigmas=2.7,
            min_ambiguity_margin=0.05,
        )
    )


def checked_levels(
    map_a, geom_a: GridGeometry, map_b, geom_b: GridGeometry, specs: tuple[LevelSpec, ...]
) -> tuple[tuple[MapLevel, ...], tuple[MapLevel, ...]]:
    """The levels ``specs`` of both maps, which must have one cell size; an error about a
    map names it ("map a: ...")."""
    if not math.isclose(geom_a.resolution, geom_b.resolution, rel_tol=1e-9):
        raise ValueError(f"maps have different cell sizes: {geom_a.resolution} m and {geom_b.resolution} m")
    levels = []
    for which, occupancy, geometry in (("a", map_a, geom_a), ("b", map_b, geom_b)):
        try:
            levels.append(map_levels(occupancy, geometry, specs))
        except ValueError as error:
            raise ValueError(f"map {which}: {error}") from None
    return levels[0], levels[1]


def walls_missing(levels_a: tuple[MapLevel, ...], levels_b: tuple[MapLevel, ...]) -> str | None:
    """Why the maps cannot be matched when either has no wall on its last level, else None."""
    for which, levels in (("a", levels_a), ("b", levels_b)):
        if levels[-1].occupied_count == 0:
            return f"map {which} has no walls to match"
    return None


def decided(
    levels_a: tuple[MapLevel, ...],
    levels_b: tuple[MapLevel, ...],
    T_a_b,
    verdict: VerdictParams,
    rejected: str | None = None,
    path_a: np.ndarray | None = None,
    **search_numbers,
) -> MergeDecision:
    """The evidence of T_a_b on the last levels, with the ``MergeEvidence`` fields a search
    fills in (``search_numbers``), and its verdict; ``rejected``: a reason to reject it
    whatever the evidence; ``path_a``: where map a's robot has been ([n, 2] m, frame a; see
    ``VerdictParams.observed_within_m``)."""
    observed = None
    if path_a is not None and verdict.observed_within_m > 0.0:
        observed = observed_near(levels_a[-1], path_a, verdict.observed_within_m)
    evidence = merge_evidence(
        levels_a[-1],
        levels_b[-1],
        T_a_b,
        verdict.wall_tolerance_cells,
        int(round(verdict.wall_contradiction_depth_m / levels_a[-1].geometry.resolution)),
        verdict.probe_shift_m,
        verdict.probe_turn_rad,
        observed,
        int(math.ceil(verdict.observed_min_wall_m / levels_a[-1].geometry.resolution)),
    )
    evidence = replace(evidence, **search_numbers)
    accepted, reason = (False, rejected) if rejected is not None else judge(evidence, verdict)
    return MergeDecision(T_a_b, evidence, accepted, reason)


def _searched(
    levels_a, levels_b, found: SearchResult, verdict: VerdictParams, path_a=None, **more_numbers
) -> MergeDecision:
    """The decision on the random walk's best transform, with its numbers (and
    ``more_numbers``, ``MergeEvidence`` fields)."""
    return decided(
        levels_a,
        levels_b,
        found.T_a_b,
        verdict,
        path_a=path_a,
        runner_up_picture_distance_m=found.runner_up_picture_distance_m,
        ambiguity_margin=found.ambiguity_margin,
        prior_sigmas=found.prior_sigmas,
        candidates_evaluated=found.evaluated,
        **more_numbers,
    )


def verified(
    map_a, geom_a, map_b, geom_b, T_a_b, specs, verdict: VerdictParams, path_a=None
) -> MergeDecision:
    """The verdict on a given T_a_b from these maps alone, on the last of the levels
    ``specs`` (no search: no ambiguity or gate test)."""
    levels_a, levels_b = checked_levels(map_a, geom_a, map_b, geom_b, specs[-1:])
    return decided(levels_a, levels_b, T_a_b, verdict, walls_missing(levels_a, levels_b), path_a)


@dataclass(frozen=True)
class RefineParams(Params):
    """How a committed transform is re-aligned on grown maps (``refined``): the search
    levels (coarsest first; the last is the maps' cell size), the walks inside a Gaussian
    gate centred on the transform (b's walls' centre lands within ``radius_sigmas`` of where
    the transform puts it), and how far b's walls must move for the re-alignment to count:
    more than noise, less than a distinct solution."""

    levels: tuple[LevelSpec, ...] = field(default_factory=fine_levels)  # 0.1, 0.05 m
    search: SearchParams = field(
        default_factory=lambda: SearchParams(initial_samples=48, walkers=6, iterations=(15,), survivors=(1,))
    )
    sigma_xy_m: float = positive(0.2)  # m; the gate's position std
    sigma_theta_rad: float = positive(0.035)  # rad; its heading std (2 degrees)
    radius_sigmas: float = positive(3.0)  # sigmas; the gate's radius (0.6 m, 6 degrees)
    # m; b's walls must move more than this (|dq| + wall radius |dtheta|) between the
    # transform and its re-alignment, and the picture distance fall, for the re-alignment to count
    min_shift_m: float = positive(0.03)
    # m; ... and at most this, the global search's distinct-solution distance (``distinct_m``):
    # a transform farther from the edge's is another merge (it must pass a whole search, its
    # margin over distinct solutions too), not this one re-aligned. A loop closed between two
    # rechecks moves a map that far at once (intel's halves: 0.595 m; at 0.25 m that edge was
    # undone and merged again, its first transform 0.52 m off the final maps)
    max_shift_m: float = positive(0.6)

    def check(self):
        require(
            len(self.levels) == len(self.search.iterations) + 1,
            f"need {len(self.search.iterations) + 1} levels for the search, got {len(self.levels)}",
        )


@dataclass(frozen=True)
class Refinement:
    """A transform re-aligned on grown maps: the ``decision`` at the best transform near it
    (``MergeDecision``, judged without margin or gate test: the transform passed those when
    it was merged), how far b's walls moved from the stored transform to get there
    (``shift_m``, m) and from the search's centre (``reach_m``, m; the stored transform, or
    where the edge's anchors carried it, ``agent.core.meeting.anchors``)."""

    decision: MergeDecision
    shift_m: float
    reach_m: float

    def holds(self, params: RefineParams) -> bool:
        """Whether the maps agree near the search's centre: the re-alignment is accepted and
        b's walls moved at most ``max_shift_m`` from the centre to get there."""
        return self.decision.accepted and self.reach_m <= params.max_shift_m

    def better_than(self, at_stored: MergeDecision, params: RefineParams) -> bool:
        """Whether the re-alignment supersedes the stored transform: it ``holds``, b's walls
        moved more than ``min_shift_m``, and the picture distance fell."""
        return (
            self.holds(params)
            and self.shift_m > params.min_shift_m
            and self.decision.evidence.picture_distance_m < at_stored.evidence.picture_distance_m
        )


def refined(
    map_a,
    geom_a: GridGeometry,
    map_b,
    geom_b: GridGeometry,
    T_a_b,
    params: RefineParams,
    verdict: VerdictParams,
    rng: np.random.Generator,
    path_a: np.ndarray | None = None,
    centre_a_b=None,
) -> Refinement:
    """The best T_a_b inside a Gaussian gate centred on ``centre_a_b`` (default: the given
    T_a_b, a committed merge whose maps grew since) and its verdict (``path_a``: as
    ``decided``'s)."""
    T_a_b = np.asarray(T_a_b, float)
    centre = T_a_b if centre_a_b is None else np.asarray(centre_a_b, float)
    levels_a, levels_b = checked_levels(map_a, geom_a, map_b, geom_b, params.levels)
    missing = walls_missing(levels_a, levels_b)
    if missing is not None:
        return Refinement(decided(levels_a, levels_b, T_a_b, verdict, missing, path_a), 0.0, 0.0)
    pivot = levels_b[-1].occupied_points.mean(axis=0)
    gate = gate_around(centre, pivot, params.sigma_xy_m, params.sigma_theta_rad, params.radius_sigmas)
    found = search(levels_a, levels_b, gate, params.search, rng)
    decision = decided(
        levels_a, levels_b, found.T_a_b, verdict, path_a=path_a, candidates_evaluated=found.evaluated
    )
    radius = wall_radius(levels_b[-1], pivot)
    return Refinement(
        decision,
        walls_moved_m(T_a_b, found.T_a_b, pivot, radius),
        walls_moved_m(centre, found.T_a_b, pivot, radius),
    )


class MergeStrategy(Protocol):
    """A way to merge two maps: ``propose`` searches for T_a_b (frame b into frame a) and
    judges it; ``verify`` judges a given T_a_b on the caller's own maps (the peer's check
    before commit). ``path_a``: where map a's robot has been, if known (``decided``).
    ``params_type()`` gives the strategy's default params."""

    name: str
    params_type: type

    def propose(
        self,
        map_a: np.ndarray,
        geom_a: GridGeometry,
        map_b: np.ndarray,
        geom_b: GridGeometry,
        prior: MeetingPrior | None,
        params,
        rng: np.random.Generator,
        path_a: np.ndarray | None = None,
    ) -> MergeDecision: ...

    def verify(
        self,
        map_a: np.ndarray,
        geom_a: GridGeometry,
        map_b: np.ndarray,
        geom_b: GridGeometry,
        T_a_b,
        params,
        path_a: np.ndarray | None = None,
    ) -> MergeDecision: ...


class VerifiesOnItsLevels:
    """``MergeStrategy.verify`` for a strategy whose params hold its search ``levels`` and its
    ``verdict``: the verdict on a given T_a_b from these maps alone, on the finest level (no
    search, so no margin, ambiguity or gate test)."""

    def verify(self, map_a, geom_a: GridGeometry, map_b, geom_b: GridGeometry, T_a_b, params, path_a=None):
        return verified(map_a, geom_a, map_b, geom_b, T_a_b, params.levels, params.verdict, path_a)


class BasicStrategy(VerifiesOnItsLevels):
    """Birk and Carpin: search the whole transform space, accept on omega."""

    name = "basic"
    params_type = BasicParams

    def propose(
        self,
        map_a,
        geom_a: GridGeometry,
        map_b,
        geom_b: GridGeometry,
        prior: MeetingPrior | None,
        params: BasicParams,
        rng: np.random.Generator,
        path_a: np.ndarray | None = None,
    ) -> MergeDecision:
        """The best T_a_b over the whole space (``prior`` is not used) and its verdict."""
        levels_a, levels_b = checked_levels(map_a, geom_a, map_b, geom_b, params.levels)
        missing = walls_missing(levels_a, levels_b)
        if missing is not None:
            return decided(levels_a, levels_b, np.zeros(3), params.verdict, missing, path_a)
        walls_a, walls_b = levels_a[-1].occupied_points, levels_b[-1].occupied_points
        pivot = walls_b.mean(axis=0)
        margin = params.box_margin_radii * wall_radius(levels_b[-1], pivot) + geom_a.resolution
        space = UniformBox(pivot, walls_a.min(axis=0) - margin, walls_a.max(axis=0) + margin)
        found = search(levels_a, levels_b, space, params.search, rng)
        return _searched(levels_a, levels_b, found, params.verdict, path_a)


def gate_of(prior: MeetingPrior, resolution_m: float, params: ClusteredParams) -> GaussianGate:
    """The thesis's Gaussian gate around the meeting point (see the module docstring):
    the pivot is the meeting point as frame b has it under the guess."""
    guess = prior.T_a_b_guess
    pivot_b = transform_points(inverse(guess), prior.meeting_xy_a[None])[0]
    k = params.alpha * resolution_m
    return GaussianGate(
        pivot_b=pivot_b,
        center_a=prior.meeting_xy_a.copy(),
        theta_rad=float(guess[2]),
        sigma_xy_m=math.hypot(k, prior.sigma_xy_m),
        sigma_theta_rad=max(prior.sigma_theta_rad, params.min_sigma_theta_rad),
        radius_sigmas=params.gate_radius_sigmas,
    )


def meeting_contradictions(
    map_a, geom_a: GridGeometry, map_b, geom_b: GridGeometry, T_a_b, meeting_xy_a, params: ClusteredParams
) -> float:
    """The wall contradiction rate of T_a_b on the two maps cut to the disc of
    ``params.meeting_radius_m`` around the meeting point ``meeting_xy_a`` (m, frame a; in
    frame b its preimage under T_a_b): whether the transform fits where the robots met, not
    only on the whole overlap. nan when the disc holds less shared wall than the verdict's
    least (too little to judge)."""
    radius, verdict = params.meeting_radius_m, params.verdict
    meeting_xy_b = transform_points(inverse(T_a_b), np.asarray(meeting_xy_a, float)[None])[0]
    disc_a = within_disc(map_a, geom_a, meeting_xy_a, radius)
    disc_b = within_disc(map_b, geom_b, meeting_xy_b, radius)
    if not ((disc_a >= 0).any() and (disc_b >= 0).any()):
        return math.nan
    levels_a, levels_b = checked_levels(disc_a, geom_a, disc_b, geom_b, params.levels[-1:])
    evidence = decided(levels_a, levels_b, T_a_b, verdict).evidence
    if evidence.shared_wall_m < max(verdict.min_shared_wall_m, geom_a.resolution):
        return math.nan
    return evidence.wall_contradiction_rate


class ClusteredStrategy(VerifiesOnItsLevels):
    """The thesis: search only the gate around the meeting point, accept on the evidence."""

    name = "clustered"
    params_type = ClusteredParams

    def propose(
        self,
        map_a,
        geom_a: GridGeometry,
        map_b,
        geom_b: GridGeometry,
        prior: MeetingPrior | None,
        params: ClusteredParams,
        rng: np.random.Generator,
        path_a: np.ndarray | None = None,
    ) -> MergeDecision:
        """The best T_a_b inside the gate of ``prior`` and its verdict."""
        if prior is None:
            raise ValueError("clustered: needs a MeetingPrior from partial localization, got None")
        levels_a, levels_b = checked_levels(map_a, geom_a, map_b, geom_b, params.levels)
        missing = walls_missing(levels_a, levels_b)
        if missing is not None:
            return decided(levels_a, levels_b, prior.T_a_b_guess, params.verdict, missing, path_a)
        found = search(levels_a, levels_b, gate_of(prior, geom_a.resolution, params), params.search, rng)
        at_meeting = meeting_contradictions(
            map_a, geom_a, map_b, geom_b, found.T_a_b, prior.meeting_xy_a, params
        )
        return _searched(
            levels_a, levels_b, found, params.verdict, path_a, meeting_contradiction_rate=at_meeting
        )


# ``global`` builds on the definitions above (verdict, decision), so it is imported after them.
from agent.core.align.global_search import GlobalSearchStrategy  # noqa: E402

STRATEGIES: dict[str, MergeStrategy] = {
    "basic": BasicStrategy(),
    "clustered": ClusteredStrategy(),
    "global": GlobalSearchStrategy(),
}
