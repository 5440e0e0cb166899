"""Ground truth of a log replay: each robot's reference trajectory and the relation-based
error (Kuemmerle et al. 2009) of its estimate against it, over relations built from the
reference or, when given, read from a Kuemmerle relations file (each robot scored on the
relations inside its segment's time span)."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from orchestrator.scoring.params import ScoringParams
from orchestrator.scoring.relations import (
    Relations,
    read_relations,
    relation_errors,
    relations_from_reference,
)
from orchestrator.scoring.trajectory import align_se2
from protocol.run import RunParams
from protocol.se2 import transform_points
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
        return cls(
            references={rid: s.reference for rid, s in zip(ids, segments, strict=True)},
            note=note,
            scans=log.n_scans,
            relations=relations,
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
