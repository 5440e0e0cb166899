"""Every convention a run is scored by (the ``score`` section of a params file)."""

from __future__ import annotations

from dataclasses import dataclass

from orchestrator.scoring.relation_graph import RelationGraphParams
from orchestrator.scoring.relations import LookupParams, RelationParams
from protocol.params import Params, at_least, nested, positive, require, within


@dataclass(frozen=True)
class ScoringParams(Params):
    truth_resolution_m: float = positive(0.05)  # cell of the truth raster coverage is scored on
    coverage_targets: tuple[float, ...] = (0.9, 0.95)  # the report gives the sim time to each of these
    false_merge_m: float = positive(0.25)  # a committed transform farther than this from the truth is false
    false_merge_deg: float = positive(3.0)  # ... or turned more than this
    # a merge is checked where its robots met: each map placed by its last this many sim s of
    # trajectory before the commit (long enough to average a pose's noise, short against drift)
    meeting_window_s: float = positive(15.0)
    # two robots are in radio contact while the world's link table gives them at most this loss
    contact_max_loss: float = within(0.5, 0.0, 1.0)
    # robots that disagree at the end count against convergence if in contact this recently (sim s)
    contact_window_s: float = positive(10.0)
    time_match_s: float = positive(1e-4)  # a log time and a reference time this close are the same scan
    min_placement_poses: int = at_least(10, 3)  # poses a map's placement is fitted to (at least)
    # a fleet map's placement is fitted only to a trajectory spread this far (RMS about its centre)
    min_placement_spread_m: float = positive(1.0)
    relations: RelationParams = nested(RelationParams)  # relations built from a log's reference
    lookup: LookupParams = nested(LookupParams)  # estimated poses looked up at relation times
    relation_graph: RelationGraphParams = nested(RelationGraphParams)  # a reference from relations alone

    def check(self):
        require(
            len(self.coverage_targets) > 0 and all(0.0 < c <= 1.0 for c in self.coverage_targets),
            "coverage_targets: one or more fractions in (0, 1]",
        )
