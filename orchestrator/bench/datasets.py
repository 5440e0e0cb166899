"""The real laser logs the benches replay, as laid out in ../shared/datasets."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path


@dataclass(frozen=True)
class LogSpec:
    name: str
    log: str  # path inside the data folder
    reference: str | None  # a corrected log of the same run, or None
    poses_are_reference: bool  # the log is corrected: odometry is synthesized
    goal_m: float  # the goal for the mean translational error, m

    def reference_path(self, data: Path) -> str | None:
        """The corrected log's path in the data folder ``data``, or None."""
        return str(data / self.reference) if self.reference else None


LOGS = (
    LogSpec("mit-csail", "mit-csail/mit-csail.clf", "mit-csail/csail-corrected.log.gz", False, 0.03),
    LogSpec("intel", "intel/intel-corrected.log.gz", None, True, 0.05),
    LogSpec("fr-campus", "fr-campus/freiburg-campus-corrected.log.gz", None, True, 0.05),
)
