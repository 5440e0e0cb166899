"""Ground truth of a log replay: each robot's reference trajectory and the relation-based
error (Kuemmerle et al. 2009) of its estimate against it, over relations built from the
reference or, when given, read from a Kuemmerle relations file (each robot scored on the
relations inside its segment's time span).

A log with relations but no reference of its own (a benchmark bag: the odometry would stand
in) takes its reference from the relations: their pose graph solved
(``scoring.relation_graph``), one frame for every segment, so the segments' map placements,
and the merges scored on them, are measured against the relations."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from orchestrator.scoring.merges import error_at_point
from orchestrator.scoring.params import ScoringParams
from orchestrator.scoring.relation_graph import RelationReference, reference_from_relations
from orchestrator.scoring.relations import (
    LookupParams,
    Relations,
    lookup_poses,
    read_relations,
    relation_errors,
    relations_from_reference,
)
from orchestrator.scoring.trajectory import align_se2
from protocol.run import RunParams
from protocol.se2 import compose, inverse, transform_points, wrap
from worldsim.carmen import ReferenceTrajectory, split_log
from worldsim.params import WorldParams
from worldsim.replay import load_replay_log


@dataclass(frozen=True)
class ReplayTruth:
    """``references``: {robot: its segment's reference (world frame, log clock)}; ``note``:
    where the odometry and the reference come from (printed and reported)."""

    references: dict
    note: str
    scans: int
    relations: Relations | None = None  # from a relations file, or None: built from the reference
    relation_reference: RelationReference | None = None  # the references solved from the relations
    score: ScoringParams = field(default_factory=ScoringParams)  # time matching, placement, relations

    @classmethod
    def load(cls, run: RunParams, world: WorldParams, score: ScoringParams) -> "ReplayTruth":
        """The same log preparation the replay process does (raises CarmenError early)."""
        source = run.replay
        log, note = load_replay_log(
            source.log,
            reference=source.reference or None,
            on_error=source.on_error,
            topics=source.bag,
            poses_are_reference=source.poses_are_reference,
            params=world,
            rng=np.random.default_rng(run.seed),
        )
        segments = split_log(log, run.robots)
        ids = run.robot_ids
        relations = read_relations(source.relations) if source.relations else None
        references = {rid: s.reference for rid, s in zip(ids, segments, strict=True)}
        solved = None
        if relations is not None and not source.reference and not source.poses_are_reference:
            solved = reference_from_relations(relations, score.relation_graph)
            references = {
                rid: segment_reference(s.t_s, solved, score.time_match_s, source.relations)
                for rid, s in zip(ids, segments, strict=True)
            }
            note = note.replace(
                "NO reference: scores compare against odometry",
                f"reference = {source.relations}'s relations solved as a pose graph "
                f"({len(solved.t_s)} stamps, residual {solved.residual_trans_mean_m:.4f} m mean)",
            )
        return cls(
            references=references,
            note=note,
            scans=log.n_scans,
            relations=relations,
            relation_reference=solved,
            score=score,
        )

    def errors(self, robot: str, t_s: np.ndarray, poses: np.ndarray) -> dict | None:
        """Relation errors of ``robot``'s estimate (log times ``t_s`` s, poses [n, 3] in any
        one frame) against relations built from its reference; None without an estimate."""
        ref: ReferenceTrajectory = self.references[robot]
        if len(t_s) < 2 or len(ref.t_s) < 2:
            return None
        relations = self.relations_of(robot)
        try:
            errors = relation_errors(relations, t_s, poses, self.score.lookup)
            return {**errors.as_dict(), "relations": relations.source}
        except ValueError:  # fewer than two relations covered by the estimate
            return None

    def map_placement(
        self, robot: str, t_s: np.ndarray, poses: np.ndarray, T_world_odom
    ) -> tuple[np.ndarray, str]:
        """(T_world_map, how it was found) for ``robot``, whose estimate is ``poses`` [n, 3]
        (map frame) at log times ``t_s``: the best rigid fit of the estimate's positions to
        the reference poses at the same scans (``scoring.align_se2``), the placement the
        robot's map content has, and so the truth its merges are scored on. Its map frame
        is its odometry frame at its first scan, but ``T_world_odom`` (placed at the first
        scan with a reference pose) carries the odometry's drift until then (mit-csail's first
        half: 13 s of turning on the spot, 11.5 deg), and the SLAM's heading drift before its
        first loop closure turns the whole map (2 deg on intel's second half). With fewer
        than ``score.min_placement_poses`` matched scans, ``T_world_odom``."""
        ref = self.references[robot]
        t_s = np.asarray(t_s, float)
        tolerance_s = self.score.time_match_s
        k = np.clip(np.searchsorted(t_s, ref.t_s - tolerance_s), 0, max(len(t_s) - 1, 0))
        matched = (np.abs(t_s[k] - ref.t_s) <= tolerance_s) if len(t_s) else np.zeros(len(ref.t_s), bool)
        if matched.sum() < self.score.min_placement_poses:
            return np.asarray(T_world_odom, float), "the odometry frame (too few referenced scans to fit)"
        est_xy, ref_xy = np.asarray(poses, float)[k[matched], :2], ref.poses[matched, :2]
        T = align_se2(est_xy, ref_xy)
        rmse = float(np.sqrt(np.mean(np.sum((transform_points(T, est_xy) - ref_xy) ** 2, axis=1))))
        return (
            T,
            f"best rigid fit of the estimate to {int(matched.sum())} reference poses (rmse {rmse:.3f} m)",
        )

    def map_placements(self, estimates: dict, T_world_odom: dict) -> dict:
        """{robot: (T_world_map, how it was found)} for every robot of ``estimates`` ({robot:
        (log times [n] s, poses [n, 3] in its map frame)}; ``T_world_odom`` {robot: its
        odometry frame} for ``map_placement``'s fallback). With a relations file, the
        placements of two segments relative to each other come from the relations between
        them (``pair_truth``): each such relation, between a pose of each, ties the two
        estimates together at a place both maps show, and the rigid fit of all of them is
        what a merge of the two maps must find. Robots are placed from the first, each joined
        to a placed one by the pair with the most such relations; a robot with fewer than two
        to the others is placed by ``map_placement`` (the fit to the solved reference)."""
        placed = {
            rid: self.map_placement(rid, t, poses, T_world_odom[rid]) for rid, (t, poses) in estimates.items()
        }
        truths = self.pair_truths(estimates)
        if not truths:
            return placed
        ids = list(estimates)
        joined = {ids[0]}
        while True:
            candidates = [
                (truth.relations, a, b)
                for (a, b), truth in truths.items()
                if a in joined and b not in joined and truth is not None
            ]
            if not candidates:
                return placed
            _, a, b = max(candidates)
            truth = truths[a, b]
            placed[b] = (
                compose(placed[a][0], truth.T_a_b),
                f"placed in {a}'s map frame by the fit to {truth.relations} relations between them "
                f"(rmse {truth.rmse_m:.3f} m)",
            )
            joined.add(b)

    def pair_truths(self, estimates: dict) -> dict:
        """{(a, b): PairTruth or None} for every ordered pair of ``estimates`` ({robot: (log
        times [n] s, poses [n, 3] in its map frame)}) from the relations between their
        segments; {} without a relations file or with fewer than two robots."""
        if self.relations is None or len(estimates) < 2:
            return {}
        return {
            pair: pair_truth(P_a, P_b)
            for pair, (P_a, P_b) in cross_poses(self.relations, estimates, self.score.lookup).items()
        }

    def relations_of(self, robot: str) -> Relations:
        """The relations ``robot`` is scored on: the file's within its segment, else built
        from its reference."""
        ref = self.references[robot]
        if self.relations is None:
            return relations_from_reference(
                ref.t_s, ref.poses, self.score.relations, source=f"built from {ref.source}"
            )
        r = self.relations
        inside = (np.minimum(r.t1_s, r.t2_s) >= ref.t_s[0]) & (np.maximum(r.t1_s, r.t2_s) <= ref.t_s[-1])
        return Relations(r.t1_s[inside], r.t2_s[inside], r.T_1_2[inside], r.kind[inside], r.source)


def segment_reference(
    scan_t_s: np.ndarray, solved: RelationReference, tolerance_s: float, source: str
) -> ReferenceTrajectory:
    """The poses of ``solved`` at the scans of a segment (scan stamps ``scan_t_s`` s, increasing)
    that a relation stamp matches within ``tolerance_s``."""
    k = np.clip(np.searchsorted(scan_t_s, solved.t_s - tolerance_s), 0, len(scan_t_s) - 1)
    matched = np.abs(scan_t_s[k] - solved.t_s) <= tolerance_s
    return ReferenceTrajectory(
        t_s=solved.t_s[matched],
        poses=solved.poses[matched],
        scan_index=k[matched],
        unmatched=0,
        source=f"{source} (relations solved as a pose graph)",
    )


def cross_poses(relations: Relations, estimates: dict, lookup: LookupParams) -> dict:
    """{(a, b): (P_a [m, 3], P_b [m, 3])} for every ordered pair of robots: per relation between
    a pose of a's estimate and one of b's, where a's pose and the relation put b's pose in a's
    map frame (P_a = T_a_pose1 * T_1_2) and b's own estimate of it (P_b = T_b_pose2)
    (``estimates``: {robot: (log times [n] s, poses [n, 3] map frame)}). A relation from b's
    pose to a's counts too, read the other way."""
    found = {}
    for a, (t_a, poses_a) in estimates.items():
        for b, (t_b, poses_b) in estimates.items():
            if a == b:
                continue
            from_a, covered_a = lookup_poses(relations.t1_s, t_a, poses_a, lookup)
            to_b, covered_b = lookup_poses(relations.t2_s, t_b, poses_b, lookup)
            to_a, covered_to_a = lookup_poses(relations.t2_s, t_a, poses_a, lookup)
            from_b, covered_from_b = lookup_poses(relations.t1_s, t_b, poses_b, lookup)
            forward, backward = covered_a & covered_b, covered_to_a & covered_from_b
            found[a, b] = (
                np.vstack(
                    [
                        compose(from_a[forward], relations.T_1_2[forward]).reshape(-1, 3),
                        compose(to_a[backward], inverse(relations.T_1_2[backward])).reshape(-1, 3),
                    ]
                ),
                np.vstack([to_b[forward], from_b[backward]]),
            )
    return found


@dataclass(frozen=True)
class PairTruth:
    """Where b's map frame lies in a's, from the relations between their segments: T_a_b the
    rigid fit of b's related poses onto where a's poses and the relations put them (as the
    Halmstad key points fix a map pair), ``centroid_b`` (m, frame b) the middle of b's
    related poses, where the two maps meet; ``relations`` used, the fit's ``rmse_m``."""

    T_a_b: np.ndarray
    centroid_b: np.ndarray
    relations: int
    rmse_m: float


def pair_truth(P_a: np.ndarray, P_b: np.ndarray) -> PairTruth | None:
    """``PairTruth`` of ``cross_poses``' (P_a, P_b) of a pair; None below 2 relations."""
    if len(P_a) < 2:
        return None
    T = align_se2(P_b[:, :2], P_a[:, :2])
    residual = transform_points(T, P_b[:, :2]) - P_a[:, :2]
    return PairTruth(
        T, P_b[:, :2].mean(axis=0), len(P_a), float(np.sqrt(np.mean(np.sum(residual**2, axis=1))))
    )


def merge_error(truth: PairTruth, T_a_b) -> tuple[float, float]:
    """(m, rad): how far apart ``T_a_b`` and the truth put b's ``centroid_b`` (where the maps
    meet: no heading error magnified by a lever arm to b's origin), and the heading difference."""
    T = np.asarray(T_a_b, float)
    return error_at_point(T, truth.T_a_b, truth.centroid_b), abs(float(wrap(T[2] - truth.T_a_b[2])))
