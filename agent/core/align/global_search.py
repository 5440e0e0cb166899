"""``global``: merge two maps from no prior (radio contact without a sighting), judged on
more evidence than the acceptance index.

1. Hypotheses (``correlation``): headings from the cross-correlation of the maps' edge
   orientation histograms, and for each heading the best translations by FFT
   cross-correlation of signed coarse rasters.
2. Pre-screen: every hypothesis is scored once by the picture distance (eq. 2) on the
   coarse level; the best ``refined`` go on.
3. Refinement: the adaptive random walk and pattern search of ``search``, each inside a
   small Gaussian gate around its hypothesis (it corrects the coarse cells and heading bins).
4. Choice and margin: the refined transform of least picture distance wins; the ambiguity
   margin is (c2 - c1) / c2 against the best refined transform distinct from it (b's walls
   moved more than ``distinct_m`` between them). A second, distinct alignment that fits
   nearly as well is what a wrong merge looks like on repetitive buildings, while the
   acceptance index of right and wrong merges overlaps (the Halmstad maps: 0.88 to 0.965 at
   the true transform).
5. Verdict (``judge``): margin, overlap, shared wall, wall contradictions, how firmly the
   walls pin the transform down, and omega.

Maps are ROS int8 occupancy (-1 unknown, 0..100) with their ``GridGeometry``, each in its
own frame, with the same cell size; T_a_b maps frame b into frame a (x m, y m, theta rad).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np

from agent.core.align.distance_maps import LevelSpec, MapLevel
from agent.core.align.hypotheses import HypothesisParams, hypotheses
from agent.core.align.search import (
    SearchParams,
    ambiguity_margin,
    gate_around,
    search,
    wall_radius,
    walls_moved_m,
)
from agent.core.align.similarity import picture_distance
from agent.core.align.strategies import (
    MeetingPrior,
    MergeDecision,
    VerdictParams,
    VerifiesOnItsLevels,
    checked_levels,
    decided,
    fine_levels,
    walls_missing,
)
from protocol.grid import GridGeometry
from protocol.params import Params, at_least, nested, positive, require

# Verdicts. On robot SLAM maps (5 cm; synthetic pairs of area1 and area2) right merges show
# omega >= 0.98 and wall contradictions <= 0.05, and an unrelated pair that slipped past the
# margin showed 0.755: the bound is clustered's 0.2. The Halmstad maps are hand-cleaned
# meshes whose black pixels include clutter that one map keeps and another clears: at the
# right transform omega is 0.88 to 0.965 and 12 to 67 % of one map's walls lie in the other's
# free space (up to 30 % even 0.5 m deep inside it), so there the margin, overlap and
# constraint must tell right from wrong and contradictions are only a sanity bound. A margin
# of 0.1 lies above that of every wrong best transform seen (at most 0.06 on the 97 pairs).
# A wall contradicts only 0.2 m deep in the other's free space: a merge within the
# false-merge bound (0.25 m) is right, and right merges of real maps have walls 0.1-0.2 m
# apart (at 0.1 m the benchmark bags' right merges read 0.25-0.32: mit-csail's final maps at
# the relations' transform 0.32 at 0.1 m, 0.16 at 0.2 m; transforms 0.4-1.2 m off 0.55-0.88
# at 0.2 m). The sim's strategies keep 0.1 m: the simulated laser's maps are sharp, and in
# office (4 robots, seed 2) clustered at 0.2 m committed merges just past the bound, 0.27 and
# 0.30 m off, besides a gross one that 0.1 m commits too (docs/benchmarks.md, 2026-12-25).
ROBOT_MAP_VERDICT = VerdictParams(
    min_acceptance_index=0.85,
    min_overlap_m2=4.0,
    min_shared_wall_m=4.0,
    max_wall_contradiction_rate=0.2,
    min_constraint_m=0.5,
    min_ambiguity_margin=0.1,
    wall_contradiction_depth_m=0.2,
)
PSEUDO_OCCUPANCY_VERDICT = replace(ROBOT_MAP_VERDICT, max_wall_contradiction_rate=0.7)


@dataclass(frozen=True)
class GlobalSearchParams(Params):
    """``global``: the coarse hypotheses, the levels (coarsest first; the last, where the
    evidence is taken, should be the maps' cell size or a small multiple), the refinement
    around each hypothesis and the verdict."""

    hypotheses: HypothesisParams = nested(HypothesisParams)  # headings x translations
    levels: tuple[LevelSpec, ...] = field(default_factory=fine_levels)  # 0.1, 0.05 m cells
    refined: int = at_least(8, 1)  # hypotheses refined (best pre-screened first)
    refine: SearchParams = field(
        default_factory=lambda: SearchParams(  # one per hypothesis, in its gate
            initial_samples=48, walkers=6, iterations=(15,), survivors=(1,)
        )
    )
    refine_sigma_xy_m: float = positive(0.3)  # gate around a hypothesis: position std
    refine_sigma_theta_rad: float = positive(0.035)  # ... heading std (2 degrees)
    refine_radius_sigmas: float = positive(3.0)  # ... radius, sigmas
    # two refined transforms are distinct when b's walls move more than this between them
    # (|dq| + wall radius |dtheta|)
    distinct_m: float = positive(0.6)
    verdict: VerdictParams = field(default_factory=lambda: ROBOT_MAP_VERDICT)  # for robot maps; see above

    def check(self):
        require(
            len(self.levels) == len(self.refine.iterations) + 1,
            f"need {len(self.refine.iterations) + 1} levels for the refinement, got {len(self.levels)}",
        )


@dataclass(frozen=True)
class RefinedHypotheses:
    """The refined transforms T_a_b [n, 3] and their picture distances [n] (m, on the last
    level's point sets), best first; ``evaluated``: candidates scored in all."""

    T_a_b: np.ndarray
    picture_distance_m: np.ndarray
    evaluated: int


def refine_hypotheses(
    levels_a: tuple[MapLevel, ...],
    levels_b: tuple[MapLevel, ...],
    coarse_T_a_b: np.ndarray,
    params: GlobalSearchParams,
    rng: np.random.Generator,
) -> RefinedHypotheses:
    """Pre-screen the coarse hypotheses [n, 3] on the first level, refine the best
    ``params.refined`` each inside its own gate, and sort them by picture distance."""
    coarse_T_a_b = np.asarray(coarse_T_a_b, float).reshape(-1, 3)
    screened = picture_distance(levels_a[0], levels_b[0], coarse_T_a_b)
    keep = coarse_T_a_b[np.argsort(screened, kind="stable")[: params.refined]]
    pivot = levels_b[-1].occupied_points.mean(axis=0)
    refined, costs, evaluated = [], [], len(coarse_T_a_b)
    for T in keep:
        gate = gate_around(
            T, pivot, params.refine_sigma_xy_m, params.refine_sigma_theta_rad, params.refine_radius_sigmas
        )
        found = search(levels_a, levels_b, gate, params.refine, rng)
        refined.append(found.T_a_b)
        costs.append(found.picture_distance_m)
        evaluated += found.evaluated
    order = np.argsort(costs, kind="stable")
    return RefinedHypotheses(
        T_a_b=np.asarray(refined)[order], picture_distance_m=np.asarray(costs)[order], evaluated=evaluated
    )


def runner_up(
    refined: RefinedHypotheses, pivot_b: np.ndarray, radius_m: float, distinct_m: float
) -> int | None:
    """Index of the best refined transform distinct from the first (b's walls, of RMS
    radius ``radius_m`` m about ``pivot_b``, move more than ``distinct_m`` m), None if none."""
    for i in range(1, len(refined.T_a_b)):
        if walls_moved_m(refined.T_a_b[0], refined.T_a_b[i], pivot_b, radius_m) > distinct_m:
            return i
    return None


class GlobalSearchStrategy(VerifiesOnItsLevels):
    """Hypotheses from edge headings and FFT correlation, refined, judged on the margin
    over a distinct second solution and the full evidence."""

    name = "global"
    params_type = GlobalSearchParams

    def propose(
        self,
        map_a,
        geom_a: GridGeometry,
        map_b,
        geom_b: GridGeometry,
        prior: MeetingPrior | None,
        params: GlobalSearchParams,
        rng: np.random.Generator,
        path_a: np.ndarray | None = None,
    ) -> MergeDecision:
        """The best T_a_b over the whole transform space (``prior`` is not used) and its verdict."""
        levels_a, levels_b = checked_levels(map_a, geom_a, map_b, geom_b, params.levels)
        missing = walls_missing(levels_a, levels_b)
        if missing is not None:
            return decided(levels_a, levels_b, np.zeros(3), params.verdict, missing, path_a)
        coarse_T, _ = hypotheses(map_a, geom_a, map_b, geom_b, params.hypotheses)
        if len(coarse_T) == 0:
            return decided(levels_a, levels_b, np.zeros(3), params.verdict, "no hypothesis found", path_a)
        refined = refine_hypotheses(levels_a, levels_b, coarse_T, params, rng)
        pivot = levels_b[-1].occupied_points.mean(axis=0)
        second = runner_up(refined, pivot, wall_radius(levels_b[-1], pivot), params.distinct_m)
        best_m = float(refined.picture_distance_m[0])
        runner_up_m = None if second is None else float(refined.picture_distance_m[second])
        return decided(
            levels_a,
            levels_b,
            refined.T_a_b[0],
            params.verdict,
            path_a=path_a,
            runner_up_picture_distance_m=math.nan if runner_up_m is None else runner_up_m,
            ambiguity_margin=ambiguity_margin(best_m, runner_up_m),
            candidates_evaluated=refined.evaluated,
        )
