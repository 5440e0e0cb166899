"""Ground truth of a log replay: each robot's reference trajectory and the relation-based
error (Kuemmerle et al. 2009) of its estimate against it."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from orchestrator.relations import relation_errors, relations_from_reference
from worldsim.carmen import ReferenceTrajectory, split_log
from worldsim.replay import load_replay_log


@dataclass(frozen=True)
class ReplayTruth:
    """``references``: {robot: its segment's reference (world frame, log clock)}; ``note``:
    where the odometry and the reference come from (printed and reported)."""

    references: dict
    note: str
    scans: int

    @classmethod
    def load(cls, cfg) -> "ReplayTruth":
        """The same log preparation the replay process does (raises CarmenError early)."""
        log, note = load_replay_log(cfg.log, reference=cfg.reference, on_error=cfg.on_error,
                                    poses_are_reference=cfg.poses_are_reference,
                                    rng=np.random.default_rng(cfg.seed))
        segments = split_log(log, cfg.robots)
        ids = [f"r{i}" for i in range(1, cfg.robots + 1)]
        return cls(references={rid: s.reference for rid, s in zip(ids, segments)}, note=note,
                   scans=log.n_scans)

    def errors(self, robot: str, t_s: np.ndarray, poses: np.ndarray) -> dict | None:
        """Relation errors of ``robot``'s estimate (log times ``t_s`` s, poses [n, 3] in any
        one frame) against relations built from its reference; None without an estimate."""
        ref: ReferenceTrajectory = self.references[robot]
        if len(t_s) < 2 or len(ref.t_s) < 2:
            return None
        try:
            return relation_errors(relations_from_reference(ref.t_s, ref.poses), t_s, poses).as_dict()
        except ValueError:  # fewer than two relations covered by the estimate
            return None
