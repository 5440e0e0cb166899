"""Every knob of the meeting coordinator (``agent.core.meeting.coordinator``), in one frozen dataclass.

Times are s of sim time (the world's clock, shared by all robots).
"""

from __future__ import annotations

from dataclasses import dataclass

from agent.core.align.global_search import GlobalSearchParams
from agent.core.align.strategies import BasicParams, ClusteredParams, RefineParams
from agent.core.meeting.cluster import ConsistencyParams
from agent.core.meeting.member_maps import MapBounds
from agent.core.meeting.negotiation import NegotiationParams
from agent.core.meeting.peer_localization import PeerLocParams
from agent.core.meeting.transfer import TransferParams
from protocol.params import Params, at_least, nested, non_negative, one_of, positive, require, within
from protocol.peer import MAX_SYNC_ITEMS


@dataclass(frozen=True)
class RecheckParams(Params):
    """When an end of a committed edge rechecks it (see ``agent.core.meeting.recheck``)."""

    enabled: bool = True  # False: edges are never rechecked after their commit
    period_s: float = positive(10.0)  # s of sim time at least between two rechecks of one edge
    # the other end's map must have grown by this many scan nodes since the last recheck (one
    # node per 0.2 m or 0.2 rad of travel)
    min_new_scans: int = at_least(20, 1)
    failures_to_veto: int = at_least(2, 1)  # disagreeing rechecks in a row that undo the edge
    poll_period_s: float = positive(1.0)  # s between two looks for a due recheck
    # True: a recheck also re-aligns the edge near its transform on the grown maps, and a
    # better re-alignment that the other end verifies supersedes the edge (the edge follows
    # its two maps as their SLAM corrects them); False: an edge is only kept or undone
    realign: bool = True
    # True: a recheck re-aligns the edge near where its anchors carried it (each end's nodes in
    # the overlap and how its SLAM moved them since, ``agent.core.meeting.anchors``), so a
    # re-alignment follows a loop closure that moved a map farther than its reach at once;
    # False: near the edge's own transform
    anchored: bool = True
    # m; an end's anchor nodes: its nodes at most this much farther from the other end's
    # trajectory (under the edge) than its node nearest to it
    anchor_radius_m: float = positive(3.0)
    # True: members' maps are blended into mine at their edges carried by both ends' anchor
    # corrections (each end's shares carry its own), so a loop that one end's SLAM closes after
    # the commit moves the other maps with it where the edge joins them, also out of contact;
    # False: at the committed transforms
    follow_anchors: bool = True
    # a member's correction beyond either bound is refused (counted): its map moved so far under
    # the edge that the edge needs a recheck, not a carry (m at its nodes' mean, deg)
    correction_max_m: float = positive(2.0)
    correction_max_deg: float = positive(10.0)
    refine: RefineParams = nested(RefineParams)  # the re-alignment's search and when it counts


@dataclass(frozen=True)
class PlantParams(Params):
    """Chaos testing only: the first merge of ``pair`` ("r1:r3") is made wrong on purpose. Its
    proposer composes ``offset`` onto the transform its search found (keeping the search's
    evidence), and its verifier accepts it whatever its maps say; the cycle rule and the
    rechecks after the commit are left as they are, so the run shows whether they catch it.
    Once the pair holds an edge (even an undone one), its merges are real again."""

    pair: str = ""  # "A:B", the two robots; "" (the default): nothing is planted
    offset_x_m: float = 1.0  # m
    offset_y_m: float = 0.0  # m
    offset_theta_rad: float = 0.0  # rad

    def check(self):
        ends = self.pair.split(":") if self.pair else []
        require(
            not self.pair or (len(ends) == 2 and all(ends) and ends[0] != ends[1]),
            f"PlantParams.pair: expected 'A:B' (two robot ids), got {self.pair!r}",
        )

    def planted(self, me: str, peer: str, cluster) -> bool:
        """Whether my merge with ``peer`` is to be planted wrong: ours is the pair and
        ``cluster`` (my ClusterState) holds no edge between us yet."""
        if not self.pair or {me, peer} != set(self.pair.split(":")):
            return False
        return not any({e.a, e.b} == {me, peer} for e in cluster.edges)


MODES = ("single", "basic", "clustered", "global")
RADIO_MEETING_MODES = ("basic", "global")  # modes that meet on radio contact alone, by default
LASER_PERIOD_S = 0.1  # s between two scans


@dataclass(frozen=True)
class MeetingParams(Params):
    """``mode``: 'single' (no radio traffic at all, no merging), 'basic' (Birk and Carpin:
    a merge search over the whole transform space at every data exchange), 'clustered'
    (the thesis: localize the peer first, search only the Gaussian gate around the meeting
    point) or 'global' (rotation hypotheses and correlation, judged on evidence). The gate's
    one knob is ``clustered.alpha``."""

    mode: str = one_of("clustered", MODES)
    beacon_period_s: float = positive(1.0)  # s between two beacons of mine
    # True: a meeting needs my detector to see the peer as well as my radio to hear its beacon
    # (the thesis's "visible" status); False: a beacon alone is a meeting; None (the default):
    # as the mode wants (``meets_on_sighting``)
    meet_on_sighting: bool | None = None
    sighting_max_age_s: float = positive(1.0)  # s; a sighting this recent makes a heard peer "met"
    contact_timeout_s: float = positive(3.0)  # s; a peer heard within this is in radio contact
    exchange_cooldown_s: float = non_negative(30.0)  # s after a data exchange with a peer before the next one
    # s after a probe that opened no data exchange (the peer was not localized on it) before
    # the next probe: a probe is a few scans, no map, and a meeting often starts at the edge
    # of the maps, so it is tried again soon, while the robots still see each other
    probe_retry_s: float = non_negative(3.0)
    # no exchange before my map and the peer's (its beacon tells) hold this many scan nodes
    # (one per 0.2 m or 0.2 rad, so about 6 m of travel): too little to merge yet
    min_inserted_scans: int = at_least(30, 0)
    bundle_max_age_s: float = positive(10.0)  # s; an older bundle of a peer starts no merge attempt
    scans_kept: int = at_least(20, 1)  # my latest scans kept for bundles (2 s at 10 Hz)
    scan_stride: int = at_least(2, 1)  # a bundle carries every scan_stride-th of them, ending with the latest
    sighting_history_s: float = positive(12.0)  # s of my sightings (with my pose) kept to localize peers
    # s; a sighting and a peer's scan this close in time are the same tick (the laser period is 0.1 s)
    stamp_tolerance_s: float = positive(0.04)
    sync_interval_s: float = non_negative(1.0)  # s; least time between two sync summaries sent to a peer
    sync_answer_interval_s: float = non_negative(
        0.5
    )  # s; least time between two answers to a peer's summaries
    # edges per ClusterSync: a bigger state goes as several, each a part the peer joins on its own
    sync_edges_per_message: int = within(MAX_SYNC_ITEMS, 1, MAX_SYNC_ITEMS)
    map_share_period_s: float = positive(5.0)  # s between map updates sent to each member in contact
    # in a cluster with more members than this besides me, map shares and cluster syncs come
    # proportionally less often: what each robot takes in (and fuses) per second stays
    # bounded as the cluster grows
    full_rate_members: int = at_least(4, 1)
    goal_max_age_s: float = positive(5.0)  # s; a member silent this long loses its claim (goal, pose)
    # True: my goal claims go to robots of other clusters in range I saw lately too (with my
    # sighting of them), and theirs rank with my members' (sharing.neighbour_claims)
    claims_across_clusters: bool = True
    # m; a neighbour's range of me may differ from mine of it (the same tick) this much, no more
    claim_range_tolerance_m: float = positive(0.5)
    transfer: TransferParams = nested(TransferParams)  # chunked transfers
    maps: MapBounds = nested(MapBounds)  # what a peer's map may be, what members' maps may cost
    negotiation: NegotiationParams = nested(NegotiationParams)  # propose/verify/commit
    peerloc: PeerLocParams = nested(PeerLocParams)  # partial localization
    basic: BasicParams = nested(BasicParams)  # 'basic' strategy
    clustered: ClusteredParams = nested(ClusteredParams)  # 'clustered' strategy, its gate's alpha
    global_search: GlobalSearchParams = nested(GlobalSearchParams)  # 'global' strategy
    consistency: ConsistencyParams = nested(ConsistencyParams)  # cycle-closure limits
    recheck: RecheckParams = nested(RecheckParams)  # verification after the commit (the undo)
    plant: PlantParams = nested(PlantParams)  # chaos testing: a wrong merge planted on purpose

    def check(self):
        require(self.scan_stride <= self.scans_kept, "need scan_stride <= scans_kept")
        require(
            self.sighting_history_s >= self.scans_kept * LASER_PERIOD_S,
            f"sighting_history_s ({self.sighting_history_s} s) must cover the {self.scans_kept} kept scans "
            f"({LASER_PERIOD_S} s each)",
        )

    @property
    def meets_on_sighting(self) -> bool:
        """Whether a meeting needs a sighting: ``meet_on_sighting`` if set, else as the mode
        wants: 'clustered' meets on sight (the thesis's partial localization needs the peer's
        range and bearing); 'basic' and 'global' meet on radio contact alone and search the
        whole transform space at every data exchange."""
        if self.meet_on_sighting is not None:
            return self.meet_on_sighting
        return self.mode not in RADIO_MEETING_MODES
