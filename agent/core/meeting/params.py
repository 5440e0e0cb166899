"""Every knob of the meeting coordinator (``agent.core.meeting.coordinator``), in one frozen dataclass.

Times are s of sim time (the world's clock, shared by all robots).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

from agent.core.align.global_search import GlobalSearchParams
from agent.core.align.strategies import BasicParams, ClusteredParams
from agent.core.meeting.cluster import ConsistencyParams
from agent.core.meeting.negotiation import NegotiationParams
from agent.core.meeting.peer_localization import PeerLocParams
from agent.core.meeting.transfer import TransferParams

MODES = ("single", "basic", "clustered", "global")


@dataclass(frozen=True)
class MeetingParams:
    """``mode``: 'single' (no radio traffic at all, no merging), 'basic' (Birk and Carpin:
    a merge search over the whole transform space at every data exchange) or 'clustered'
    (the thesis: localize the peer first, search only the Gaussian gate around the meeting
    point). ``alpha`` is the one gate knob: ``clustered.alpha`` is set from it."""

    mode: str = "clustered"
    alpha: float = 7.0  # gate std k = alpha * grid cell size (thesis Table 5.1)
    beacon_period_s: float = 1.0  # s between two beacons of mine
    meet_on_sighting: bool = True  # a meeting needs my detector to see the peer as well as
    # my radio to hear its beacon (the thesis's "visible"
    # status); False: a beacon alone is a meeting
    sighting_max_age_s: float = 1.0  # s; a sighting this recent makes a heard peer "met"
    contact_timeout_s: float = 3.0  # s; a peer heard within this is in radio contact
    exchange_cooldown_s: float = 30.0  # s after a data exchange with a peer before the next one
    min_inserted_scans: int = 30  # no exchange before my map and the peer's (its beacon
    # tells) hold this many scan nodes (one per 0.2 m or
    # 0.2 rad, so about 6 m of travel): too little to merge yet
    bundle_max_age_s: float = 10.0  # s; an older bundle of a peer starts no merge attempt
    scans_kept: int = 20  # my latest scans kept for bundles (2 s at 10 Hz)
    scan_stride: int = 2  # a bundle carries every scan_stride-th of them, ending
    # with the latest
    sighting_history_s: float = 12.0  # s of my sightings (with my pose) kept to localize peers
    stamp_tolerance_s: float = 0.04  # s; a sighting and a peer's scan this close in time are
    # the same tick (the laser period is 0.1 s)
    sync_interval_s: float = 1.0  # s; least time between two cluster states sent to a peer
    map_share_period_s: float = 5.0  # s between map updates sent to each member in contact
    full_rate_members: int = 4  # in a cluster with more members than this besides me,
    # map shares and cluster syncs come proportionally less
    # often: what each robot takes in (and fuses) per second
    # stays bounded as the cluster grows
    goal_max_age_s: float = 5.0  # s; a member's goal older than this is forgotten
    transfer: TransferParams = field(default_factory=TransferParams)  # chunked transfers
    negotiation: NegotiationParams = field(default_factory=NegotiationParams)  # propose/verify/commit
    peerloc: PeerLocParams = field(default_factory=PeerLocParams)  # partial localization
    basic: BasicParams = field(default_factory=BasicParams)  # 'basic' strategy
    clustered: ClusteredParams = field(default_factory=ClusteredParams)  # 'clustered' strategy
    global_search: GlobalSearchParams = field(default_factory=GlobalSearchParams)  # 'global' strategy
    consistency: ConsistencyParams = field(default_factory=ConsistencyParams)  # cycle-closure limits

    def __post_init__(self):
        if self.mode not in MODES:
            raise ValueError(f"MeetingParams.mode must be one of {', '.join(MODES)}, got {self.mode!r}")
        positive = (
            "alpha",
            "beacon_period_s",
            "sighting_max_age_s",
            "contact_timeout_s",
            "bundle_max_age_s",
            "sighting_history_s",
            "stamp_tolerance_s",
            "map_share_period_s",
            "goal_max_age_s",
        )
        for name in positive:
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0.0):
                raise ValueError(f"MeetingParams.{name} must be a finite number > 0, got {value!r}")
        for name in ("exchange_cooldown_s", "sync_interval_s"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value >= 0.0):
                raise ValueError(f"MeetingParams.{name} must be a finite number >= 0, got {value!r}")
        if not (isinstance(self.min_inserted_scans, int) and self.min_inserted_scans >= 0):
            raise ValueError(
                f"MeetingParams.min_inserted_scans must be an integer >= 0, got {self.min_inserted_scans!r}"
            )
        if not (isinstance(self.full_rate_members, int) and self.full_rate_members >= 1):
            raise ValueError(
                f"MeetingParams.full_rate_members must be an integer >= 1, got {self.full_rate_members!r}"
            )
        if not (
            isinstance(self.scans_kept, int)
            and isinstance(self.scan_stride, int)
            and 1 <= self.scan_stride <= self.scans_kept
        ):
            raise ValueError(
                f"MeetingParams: need integers 1 <= scan_stride <= scans_kept, got "
                f"{self.scan_stride!r} and {self.scans_kept!r}"
            )
        if self.sighting_history_s < self.scans_kept * 0.1:
            raise ValueError(
                f"MeetingParams.sighting_history_s ({self.sighting_history_s} s) must cover "
                f"the {self.scans_kept} kept scans (0.1 s each)"
            )
        if self.clustered.alpha != self.alpha:
            object.__setattr__(self, "clustered", replace(self.clustered, alpha=float(self.alpha)))


def params_for_mode(mode: str, alpha: float = 7.0) -> MeetingParams:
    """The parameters a mode runs with: 'clustered' meets on sight (the thesis's partial
    localization needs the peer's range and bearing); 'basic' and 'global' meet on radio
    contact alone and search the whole transform space at every data exchange ('basic' as
    Birk and Carpin do; 'global' by rotation hypotheses and correlation, judged on evidence)."""
    return MeetingParams(mode=mode, alpha=alpha, meet_on_sighting=(mode not in ("basic", "global")))
