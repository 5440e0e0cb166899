"""The meeting coordinator as a pure core, without a world or a radio model: two robots that
turn on the spot in area1 (real SLAM on ray-cast scans, each in its own map frame) see each
other, exchange bundles, localize, propose, verify and commit the true transform; plus the
pieces one at a time: modes, beacons, anti-entropy, map shares, the fused map, member goals,
the cycle check, stale jobs and everything a misbehaving peer can send."""

from __future__ import annotations

import math
import tracemalloc
import zlib
from dataclasses import replace
from types import SimpleNamespace

import msgpack
import numpy as np
import pytest

from agent.core.meeting import jobs as jobs_module
from agent.core.meeting.cluster import (
    ClusterState,
    MergeEvidence,
    add_edge,
    cluster_of,
    merge_states,
    state_digest,
    sync_bucket,
)
from agent.core.meeting.coordinator import (
    JobResult,
    MeetingParams,
    cluster_view,
    exchange_bundle,
    fused_map,
    meeting_init,
    meeting_job_done,
    meeting_step,
    member_claims,
    neighbour_claims,
    run_merge_job,
    set_goal,
)
from agent.core.meeting.jobs import PROPOSE, MergeJob
from agent.core.meeting.member_maps import MapBounds, MemberMap, fused_layer, map_digest
from agent.core.meeting.params import MODES
from agent.core.meeting.signing import edge_fault, end_signature, with_signature
from agent.core.meeting.transfer import Outbound, outbound_poll, outbound_start
from agent.core.meeting.wire import edge_to_wire
from agent.core.robot import beam_angles, beams_off_peers
from agent.core.slam.step import SlamParams, slam_step
from protocol import codec
from protocol.grid import OCC_ABOVE, GridGeometry
from protocol.messages import LaserScan, PeerSighting
from protocol.params import overlaid
from protocol.peer import (
    MAX_WIRE_EDGES,
    Beacon,
    Chunk,
    ClusterSync,
    Edge,
    Evidence,
    GoalClaim,
    MapVersionEntry,
    MergeCommit,
    MergePropose,
    SharedMap,
    SyncSummary,
    TransferOffer,
)
from protocol.schema import ProtocolError
from protocol.se2 import between, compose, inverse, transform_points, wrap
from tests.harness.cluster_states import edge as cluster_edge
from tests.harness.signing_keys import fleet_keys
from worldsim.floorplan import distance_to_walls, load_world
from worldsim.lidar import cast_rays
from worldsim.sensors import LaserParams

WALLS = load_world("area1").walls
LASER = LaserParams()
ORIGINS = {"r1": np.array([12.0, 9.0, 0.3]), "r2": np.array([14.5, 10.5, 2.8])}  # T_world_odom
TURN_RATE = 0.35  # rad per scan (the robots turn on the spot, one full turn in ~18 scans)
N_SCANS = 40
PARAMS = MeetingParams(min_inserted_scans=5)


def true_pose(robot: str, k: int) -> np.ndarray:
    o = ORIGINS[robot]
    return np.array([o[0], o[1], float(wrap(o[2] + (1 if robot == "r1" else -1) * TURN_RATE * k))])


def true_T(a: str, b: str) -> np.ndarray:
    return compose(inverse(ORIGINS[a]), ORIGINS[b])


def sighting(robot: str, other: str, k: int) -> PeerSighting:
    p, q = true_pose(robot, k), true_pose(other, k)
    d = q[:2] - p[:2]
    return PeerSighting(other, float(np.hypot(*d)), float(wrap(math.atan2(d[1], d[0]) - p[2])))


def recording(robot: str):
    """(LaserScan, SlamState, sightings) per scan k = 1..N_SCANS, SLAM on the beams off the peer."""
    rng = np.random.default_rng(7 if robot == "r1" else 8)
    other = "r2" if robot == "r1" else "r1"
    slam, out = None, []
    for k in range(1, N_SCANS + 1):
        pose = true_pose(robot, k)
        ranges = cast_rays(
            pose, LASER.beam_angles(), LASER.range_max_m, WALLS, true_pose(other, k)[None, :2], 0.25
        )
        hit = ranges < LASER.range_max_m
        ranges[hit] += rng.normal(0.0, LASER.range_noise_std_m, hit.sum())
        odom = tuple(float(v) for v in compose(inverse(ORIGINS[robot]), pose))
        scan = LaserScan(
            robot=robot,
            seq=k,
            stamp=round(0.1 * k, 6),
            angle_min=LASER.angle_min,
            angle_increment=LASER.angle_increment,
            range_max=LASER.range_max_m,
            ranges=np.minimum(ranges, LASER.range_max_m).astype(np.float32),
            odom=odom,
        )
        seen = (sighting(robot, other, k),)
        angles = beam_angles(scan)
        keep = beams_off_peers(scan.ranges, angles, [(s.range_m, s.bearing) for s in seen], 0.45)
        slam = slam_step(slam, scan.ranges[keep], angles[keep], scan.range_max, scan.odom, SlamParams())
        out.append((scan, slam, seen))
    return out


@pytest.fixture(scope="module")
def recordings():
    return {r: recording(r) for r in ORIGINS}


class Pair:
    """Two meeting states on a perfect radio: what one sends at step k arrives at step k + 1;
    with ``keys`` (robot -> FleetKeys), signed merges."""

    def __init__(self, recordings, params=PARAMS, drop=lambda sender, msg: False, keys=None):
        self.rec, self.params, self.drop = recordings, params, drop
        self.states = {
            r: meeting_init(r, params, 100 * (i + 1), (keys or {}).get(r))
            for i, r in enumerate(sorted(recordings))
        }
        self.inbox = {r: [] for r in self.states}
        self.events, self.sent, self.jobs = [], [], []

    def post(self, sender, messages):
        for m in messages:
            self.sent.append((sender, m))
            if self.drop(sender, m):
                continue
            back = codec.decode(codec.encode(m))  # every message crosses the wire format
            for r in self.states:
                if r != sender and (isinstance(m, Beacon) or m.addressee == r):
                    self.inbox[r].append(back)

    def step(self, k, stamp=None):
        """Scan k of the recordings (at sim time ``stamp`` instead, if given: standing still)."""
        inbox, self.inbox = self.inbox, {r: [] for r in self.states}
        for i, r in enumerate(sorted(self.states)):
            scan, slam, seen = self.rec[r][k - 1]
            scan = scan if stamp is None else replace(scan, stamp=stamp)
            state, out, jobs, events = meeting_step(
                self.states[r],
                t=scan.stamp,
                slam=slam,
                scan=scan,
                sightings=seen,
                heard=tuple(inbox[r]),
                params=self.params,
            )
            self.post(r, out)
            self.events += [(r, e) for e in events]
            for job in jobs:
                self.jobs.append(job)
                result = run_merge_job(job, self.params, np.random.default_rng([i, job.job_id]))
                state, out, events = meeting_job_done(state, job, result, scan.stamp, self.params)
                self.post(r, out)
                self.events += [(r, e) for e in events]
            self.states[r] = state

    def run(self, k0=1, k1=N_SCANS):
        for k in range(k0, k1 + 1):
            self.step(k)

    def kinds(self, robot):
        return [e.kind for r, e in self.events if r == robot]


def pose_error(T_true, T):
    d = between(np.asarray(T_true, float), np.asarray(T, float))
    return math.hypot(d[0], d[1]), math.degrees(abs(float(d[2])))


# ----------------------------------------------------------------------------- the whole protocol


def test_two_robots_meet_localize_merge_and_agree(recordings):
    pair = Pair(recordings)
    pair.run()
    assert pair.kinds("r1")[:4] == ["exchange", "attempt", "accepted", "committed"]
    assert "exchange" not in pair.kinds("r2") and "verified" in pair.kinds("r2")
    committed = next(e for r, e in pair.events if e.kind == "committed")
    assert committed.peer == "r2" and committed.omega >= 0.85
    error_m, error_deg = pose_error(true_T("r1", "r2"), committed.T_a_b)
    assert error_m < 0.25 and error_deg < 3.0, (error_m, error_deg)
    v1, v2 = cluster_view(pair.states["r1"], "r1"), cluster_view(pair.states["r2"], "r2")
    assert v1[0] == v2[0] == ("r1", "r2") and v1[1] == v2[1] == "r1"
    assert v1[3] == v2[3]  # one cluster digest
    assert v1[2] == (0.0, 0.0, 0.0)
    error_m, error_deg = pose_error(true_T("r1", "r2"), v2[2])  # T_frame_r2 is T_r1_r2
    assert error_m < 0.25 and error_deg < 3.0
    assert pair.states["r1"].data_exchanges == 1 and pair.states["r2"].data_exchanges == 0
    assert all(s.bad_messages == 0 for s in pair.states.values())
    # only the proposer (lower id) localized (on r2's probe) and searched; r2 verified on its own maps
    assert [(j.me, j.kind) for j in pair.jobs] == [("r1", "localize"), ("r1", "propose"), ("r2", "verify")]
    kinds = [(r, m.kind) for r, m in pair.sent if isinstance(m, TransferOffer)]
    assert kinds.index(("r2", "probe")) < kinds.index(("r1", "exchange")) < kinds.index(("r2", "exchange"))
    # the search is gated by the probe's localization (one per meeting), not a second one
    localize, propose = pair.jobs[0], pair.jobs[1]
    probed = run_merge_job(localize, PARAMS, np.random.default_rng([0, localize.job_id]))
    assert propose.localization is None and propose.prior is not None
    np.testing.assert_allclose(propose.prior.T_a_b_guess, probed.prior.T_a_b_guess)
    error_m, error_deg = pose_error(true_T("r1", "r2"), propose.prior.T_a_b_guess)
    assert error_m < 0.5 and error_deg < 5.0, (error_m, error_deg)


def test_signed_robots_merge_and_take_only_the_well_signed_edges_of_a_sync(recordings):
    keys = fleet_keys()
    pair = Pair(recordings, keys=keys)
    pair.run()
    (merged,) = pair.states["r1"].cluster.edges
    assert pair.states["r2"].cluster.edges == {merged} and edge_fault(merged, keys["r3"]) is None
    assert "committed" in pair.kinds("r1") and all(s.bad_messages == 0 for s in pair.states.values())
    r2_r3 = cluster_edge("r2", "r3", (0.5, 1.0, 0.1))
    r2_r3 = with_signature(
        with_signature(r2_r3, "r2", end_signature(keys["r2"], r2_r3)), "r3", end_signature(keys["r3"], r2_r3)
    )
    forged = cluster_edge("r1", "r3", (4.0, 0.0, 0.0))
    forged = with_signature(forged, "r3", end_signature(keys["r3"], forged))  # r1 never signed it
    sync = ClusterSync("r3", "r1", 9.0, tuple(edge_to_wire(e) for e in (merged, r2_r3, forged)), ())
    scan, slam, _ = recordings["r1"][-1]
    s, _, _, _ = meeting_step(
        pair.states["r1"], t=scan.stamp, slam=slam, scan=scan, heard=(sync,), params=PARAMS
    )
    assert s.cluster.edges == {merged, r2_r3} and s.bad_messages == 0
    assert s.signature_rejections == 1 and "from r3: edge" in s.last_signature_rejection
    assert "unsigned by r1" in s.last_signature_rejection
    # a later start of r2 named second-hand (bench hostile's finding: it retired every edge of
    # r2) is dropped; r2's own word retires the edge
    later = merged.incarnation_of("r2") + 1
    for sender in ("r3", "r2"):
        sync = ClusterSync(sender, "r1", 9.5, (), (MapVersionEntry("r2", 99, "ab", later),))
        s, _, _, _ = meeting_step(s, t=scan.stamp + 0.1, slam=slam, scan=scan, heard=(sync,), params=PARAMS)
        assert s.signature_rejections == 2 and "map version of r2" in s.last_signature_rejection
        assert cluster_of(s.cluster, "r1").members == (("r1", "r2") if sender == "r3" else ("r1",))


def test_no_map_travels_when_the_proposer_cannot_localize_its_peer(recordings):
    blind = {"r1": [(scan, slam, ()) for scan, slam, _ in recordings["r1"]], "r2": recordings["r2"]}
    pair = Pair(blind)
    pair.run()
    offers = [(r, m.kind) for r, m in pair.sent if isinstance(m, TransferOffer)]
    assert ("r2", "probe") in offers  # r2 saw r1 and probed ...
    assert not any(kind == "exchange" for _, kind in offers)  # ... but no map went anywhere
    assert pair.states["r1"].data_exchanges == 0 and "exchange" not in pair.kinds("r1")
    assert any(e.kind == "rejected" and "not localized" in e.reason for r, e in pair.events if r == "r1")
    assert cluster_view(pair.states["r1"], "r1")[0] == ("r1",)


def test_after_the_merge_maps_are_shared_and_fused_and_claims_known_until_silence(recordings):
    pair = Pair(recordings)
    pair.run()
    s1, s2 = pair.states["r1"], pair.states["r2"]
    assert set(s1.sharing.member_maps) == {"r2"} and set(s2.sharing.member_maps) == {"r1"}
    _, slam1, _ = recordings["r1"][-1]
    kept, (fused, g) = fused_map(s1, slam1)
    assert fused_map(kept, slam1)[1][0] is fused  # reused while nothing changed
    own = slam1.grid
    assert fused.dtype == np.float32 and g.resolution == own.geometry.resolution
    assert np.count_nonzero(fused) > np.count_nonzero(own.logodds)  # r2's map adds cells
    # r2's walls are in the fused map where the cluster transform puts them, and that is
    # on the true walls
    m2 = s1.sharing.member_maps["r2"]
    occupied = np.argwhere(m2.occupancy >= 65)
    points_b = m2.geometry.center_of(occupied[:, 0], occupied[:, 1])
    T_r1_r2 = np.array(cluster_view(s2, "r2")[2])
    rows, cols = g.cell_of(transform_points(T_r1_r2, points_b))
    assert g.inside(rows, cols).all()
    assert np.mean(fused[rows, cols] > OCC_ABOVE) > 0.9
    in_world = transform_points(ORIGINS["r1"], transform_points(T_r1_r2, points_b))
    assert np.median(distance_to_walls(in_world, WALLS)) < 0.05
    # claims: r2's goal and position in its frame come out in mine
    goal_b = (1.0, -2.0)
    s2 = set_goal(s2, goal_b)
    pair.states["r2"] = s2
    for j in range(1, 15):  # both stand still 1.4 s: beacons with goals go out
        pair.step(N_SCANS, stamp=N_SCANS * 0.1 + 0.1 * j)
    claims = member_claims(pair.states["r1"])
    assert len(claims) == 1
    (xy, goal, wins_ties), T = claims[0], true_T("r1", "r2")
    assert math.dist(goal, transform_points(T, np.array([goal_b]))[0]) < 0.3
    pose_b = recordings["r2"][N_SCANS - 1][1].pose
    assert math.dist(xy, transform_points(T, np.array([pose_b[:2]]))[0]) < 0.3
    assert wins_ties is False  # r2 comes after r1
    # r2 falls silent: its claim goes once goal_max_age_s has passed without a word from it
    silent_from = max(v[2] for v in pair.states["r1"].sharing.goals.values())
    r1_alone = pair.states["r1"]
    for j in range(1, int(PARAMS.goal_max_age_s / 0.1) + 3):
        stamp = silent_from + 0.1 * j
        r1_alone, *_ = meeting_step(
            r1_alone,
            t=stamp,
            slam=slam1,
            scan=replace(recordings["r1"][N_SCANS - 1][0], stamp=stamp),
            params=PARAMS,
        )
        if stamp - silent_from <= PARAMS.goal_max_age_s - 0.1:
            assert len(member_claims(r1_alone)) == 1
    assert member_claims(r1_alone) == ()


def test_a_probe_that_localized_nothing_is_tried_again_after_the_retry_period(recordings):
    """r1 never sees r2, so it cannot localize r2 on its probes: r2 probes again every
    ``probe_retry_s`` while it still sees r1 (not once per ``exchange_cooldown_s``)."""
    blind = {"r1": [(scan, slam, ()) for scan, slam, _ in recordings["r1"]], "r2": recordings["r2"]}
    pair = Pair(blind, params=replace(PARAMS, probe_retry_s=1.0))
    stamps = []  # sim times of r2's probes
    for k in range(1, N_SCANS + 1):
        before = len(pair.sent)
        pair.step(k)
        new = pair.sent[before:]
        stamps += [
            0.1 * k for r, m in new if r == "r2" and isinstance(m, TransferOffer) and m.kind == "probe"
        ]
    assert len(stamps) >= 2
    assert (np.diff(stamps) >= 1.0 - 1e-9).all()
    assert cluster_view(pair.states["r1"], "r1")[0] == ("r1",)


def test_sighting_relation_puts_a_neighbours_frame_where_the_truth_has_it():
    from agent.core.meeting.contacts import SightingRecord
    from agent.core.meeting.sharing import sighting_relation

    rng = np.random.default_rng(3)
    for _ in range(20):
        T_w_a, T_w_b = rng.uniform([-5, -5, -np.pi], [5, 5, np.pi], (2, 3))  # the map frames
        T_a_A, T_b_B = rng.uniform([-5, -5, -np.pi], [5, 5, np.pi], (2, 3))  # the robots in them
        T_A_B = between(compose(T_w_a, T_a_A), compose(T_w_b, T_b_B))
        T_B_A = inverse(T_A_B)
        mine = SightingRecord(1.0, "r2", math.hypot(*T_A_B[:2]), math.atan2(T_A_B[1], T_A_B[0]), tuple(T_a_A))
        T_a_b = sighting_relation(mine, math.hypot(*T_B_A[:2]), math.atan2(T_B_A[1], T_B_A[0]), T_b_B)
        distance_m, angle_deg = pose_error(between(T_w_a, T_w_b), T_a_b)
        assert distance_m < 1e-9 and angle_deg < 1e-7


def test_a_neighbour_s_claim_comes_out_in_my_frame_and_a_false_range_is_counted(recordings):
    """Two robots that see each other but never meet (too little map to): each one's goal
    and position reach the other in its own frame, through their two sightings of a tick."""
    goal_b = (1.0, -2.0)
    for across in (False, True):  # claims_across_clusters off: no claim goes to a non-member
        apart = replace(PARAMS, min_inserted_scans=10**6, claims_across_clusters=across)
        pair = Pair(recordings, params=apart)
        for k in range(1, N_SCANS + 1):
            pair.states["r2"] = set_goal(pair.states["r2"], goal_b)
            pair.step(k)
        assert any(isinstance(m, GoalClaim) for _, m in pair.sent) == across
    s1 = pair.states["r1"]
    assert cluster_view(s1, "r1")[0] == ("r1",) and member_claims(s1) == ()
    claims = neighbour_claims(s1)
    assert len(claims) == 1
    (xy, goal, wins_ties), T = claims[0], true_T("r1", "r2")
    assert math.dist(goal, transform_points(T, np.array([goal_b]))[0]) < 0.3
    pose_b = recordings["r2"][N_SCANS - 1][1].pose
    assert math.dist(xy, transform_points(T, np.array([pose_b[:2]]))[0]) < 0.3
    assert wins_ties is False
    # a claim whose range of me is not mine of it: a counted fault, nothing taken
    scan, slam, seen = recordings["r1"][N_SCANS - 1]
    mine = s1.contacts.sightings[-1]
    false = GoalClaim(
        "r2",
        "r1",
        scan.stamp,
        True,
        (40.0, 40.0),
        (0.0, 0.0, 0.0),
        True,
        mine.stamp,
        mine.range_m + 2.0,
        0.0,
        (0.0, 0.0, 0.0),
    )
    bad_before, relations = s1.bad_messages, dict(s1.sharing.relations)
    s1, *_ = meeting_step(s1, t=scan.stamp, slam=slam, scan=scan, heard=(false,), params=apart)
    assert s1.bad_messages == bad_before + 1 and "sighting_range_m" in s1.last_bad
    assert s1.sharing.relations == relations and s1.sharing.goals["r2"][0] == goal_b
    # nor one beyond the site: it would put the neighbour anywhere
    far = replace(false, sighting_range_m=mine.range_m, sighting_pose=(1e300, 0.0, 0.0))
    s1, *_ = meeting_step(s1, t=scan.stamp, slam=slam, scan=scan, heard=(far,), params=apart)
    assert s1.bad_messages == bad_before + 2 and "sighting_pose" in s1.last_bad
    assert s1.sharing.relations == relations and s1.sharing.goals["r2"][0] == goal_b
    # a neighbour that falls silent: its claim goes with goal_max_age_s
    t = scan.stamp
    for j in range(1, int(apart.goal_max_age_s / 0.1) + 3):
        t = scan.stamp + 0.1 * j
        s1, *_ = meeting_step(s1, t=t, slam=slam, scan=replace(scan, stamp=t), params=apart)
    assert neighbour_claims(s1) == ()


# ----------------------------------------------------------------------------- modes, beacons


def test_single_mode_sends_nothing_and_never_merges(recordings):
    pair = Pair(recordings, params=MeetingParams(mode="single"))
    pair.run()
    assert pair.sent == [] and pair.events == [] and pair.jobs == []
    assert cluster_view(pair.states["r1"], "r1")[0] == ("r1",)


@pytest.mark.parametrize("mode", ["basic", "global"])
def test_whole_space_modes_search_without_localization(recordings, mode):
    pair = Pair(recordings, params=MeetingParams(mode=mode, min_inserted_scans=5))
    pair.run()
    propose_jobs = [j for j in pair.jobs if j.kind == "propose"]
    assert propose_jobs and all(j.localization is None and j.strategy == mode for j in propose_jobs)
    assert pair.kinds("r1")[:2] == ["exchange", "attempt"]
    assert not any(isinstance(m, TransferOffer) and m.kind == "probe" for _, m in pair.sent)


def test_beacons_carry_the_state_digest_once_a_period(recordings):
    state = meeting_init("r1", PARAMS, 0)
    beacons = []
    for scan, slam, _ in recordings["r1"][:25]:
        state, out, _, _ = meeting_step(
            state, t=scan.stamp, slam=slam, scan=scan, sightings=(), heard=(), params=PARAMS
        )
        beacons += [m for m in out if isinstance(m, Beacon)]
    assert [round(b.stamp, 3) for b in beacons] == [0.1, 1.1, 2.1]
    assert all(b.cluster_digest == state_digest(meeting_init("r1", PARAMS, 0).cluster) for b in beacons)
    assert beacons[-1].map_version == recordings["r1"][20][1].inserted


def test_no_exchange_without_a_sighting_when_meetings_need_one(recordings):
    rec = {r: [(scan, slam, ()) for scan, slam, _ in recordings[r]] for r in recordings}
    pair = Pair(rec)
    pair.run()
    assert pair.events == [] and not any(isinstance(m, TransferOffer) for _, m in pair.sent)
    radio_only = Pair(rec, params=replace(PARAMS, meet_on_sighting=False))
    radio_only.run()
    # a radio meeting probes, but in 'clustered' mode no sighting means no localization, so
    # no data exchange and no merge attempt
    assert radio_only.kinds("r1")[:1] == ["rejected"] and "exchange" not in radio_only.kinds("r1")
    assert "not localized" in next(e.reason for r, e in radio_only.events if e.kind == "rejected")
    assert not radio_only.jobs
    assert {m.kind for _, m in radio_only.sent if isinstance(m, TransferOffer)} == {"probe"}


def test_params_validate_and_the_mode_decides_how_peers_meet():
    assert overlaid(MeetingParams(), {"clustered": {"alpha": 3.0}}).clustered.alpha == 3.0
    meets = {mode: MeetingParams(mode=mode).meets_on_sighting for mode in MODES}
    assert meets == {"single": True, "basic": False, "clustered": True, "global": False}
    assert MeetingParams(mode="basic", meet_on_sighting=True).meets_on_sighting
    assert not MeetingParams(meet_on_sighting=False).meets_on_sighting
    # a params file saying only the mode meets as the mode wants
    for mode in MODES:
        assert overlaid(MeetingParams(), {"mode": mode}).meets_on_sighting == meets[mode]
    for bad in (
        dict(mode="solo"),
        dict(beacon_period_s=0.0),
        dict(scan_stride=0),
        dict(exchange_cooldown_s=-1.0),
        dict(min_inserted_scans=-1),
        dict(sighting_history_s=1.0),
    ):
        with pytest.raises(ValueError, match="MeetingParams"):
            MeetingParams(**bad)
    with pytest.raises(ValueError, match="incarnation"):
        meeting_init("r1", PARAMS, -1)


# ----------------------------------------------------------------------------- anti-entropy

EV = MergeEvidence(0.99, 0.5, 1000, "clustered")


def edge(a, b, T, stamp=1.0):
    return cluster_edge(a, b, T, stamp, evidence=EV)


def _sync_round(s1, s2, slam1, scan1, slam2, scan2, t, params=PARAMS):
    """r2 hears r1's beacon and sends its summary; r1 answers with the parts r2 may lack.
    (s1, s2, r2's summaries, r1's ClusterSyncs decoded)."""
    beacon = Beacon(s1.me, t, state_digest(s1.cluster), 3)
    s2, out, _, _ = meeting_step(s2, t=t, slam=slam2, scan=scan2, heard=(beacon,), params=params)
    summaries = [codec.decode(codec.encode(m)) for m in out if isinstance(m, SyncSummary)]
    s1, out, _, _ = meeting_step(
        s1, t=t + 0.05, slam=slam1, scan=scan1, heard=tuple(summaries), params=params
    )
    syncs = [codec.decode(codec.encode(m)) for m in out if isinstance(m, ClusterSync)]
    return s1, s2, summaries, syncs


def test_a_differing_beacon_gets_a_summary_and_the_answer_converges(recordings):
    scan, slam, _ = recordings["r1"][10]
    scan2, slam2, _ = recordings["r2"][10]
    s1 = meeting_init("r1", PARAMS, 0)
    s1 = replace(s1, cluster=add_edge(s1.cluster, edge("r1", "r3", (1.0, 2.0, 0.3))))
    s2 = meeting_init("r2", PARAMS, 0)
    s1, s2, summaries, syncs = _sync_round(s1, s2, slam, scan, slam2, scan2, 1.0)
    assert len(summaries) == 1 and summaries[0].addressee == "r1" and summaries[0].buckets == ()
    assert len(syncs) == 1 and syncs[0].addressee == "r2" and len(syncs[0].edges) == 1
    # r1 answers one summary per sync_answer_interval_s
    _, out, _, _ = meeting_step(s1, t=1.1, slam=slam, scan=scan, heard=tuple(summaries), params=PARAMS)
    assert not any(isinstance(m, ClusterSync) for m in out)
    s2, _, _, _ = meeting_step(s2, t=1.1, slam=slam2, scan=scan2, heard=tuple(syncs), params=PARAMS)
    joined = merge_states(s1.cluster, meeting_init("r2", PARAMS, 0).cluster)  # r1's state and r2's own
    assert s2.cluster == joined and state_digest(s2.cluster) == state_digest(joined)
    assert cluster_of(s2.cluster, "r3").members == ("r1", "r3")


def test_a_new_edge_costs_its_bucket_not_the_whole_state(recordings):
    """Two robots agree on 400 edges; r1 commits one more: r1's answer to r2's summary holds
    the edges of that edge's bucket only, and r2 then holds r1's state."""
    scan, slam, _ = recordings["r1"][10]
    scan2, slam2, _ = recordings["r2"][10]
    common = ClusterState(frozenset(edge(f"r{k}", f"r{k + 1}", (float(k), 1.0, 0.1)) for k in range(3, 403)))
    s1 = meeting_init("r1", PARAMS, 0)
    s1 = replace(s1, cluster=merge_states(s1.cluster, common))
    s2 = replace(
        meeting_init("r2", PARAMS, 0), cluster=merge_states(s1.cluster, meeting_init("r2", PARAMS, 0).cluster)
    )
    new = edge("r1", "r500", (3.0, 1.0, 0.2))
    s1 = replace(s1, cluster=add_edge(s1.cluster, new))
    s1, s2, _, syncs = _sync_round(s1, s2, slam, scan, slam2, scan2, 1.0)
    in_bucket = [e for e in s1.cluster.edges if sync_bucket(e.edge_id) == sync_bucket(new.edge_id)]
    assert len(syncs) == 1 and len(syncs[0].edges) == len(in_bucket) < 401 // 8
    s2, _, _, _ = meeting_step(s2, t=1.1, slam=slam2, scan=scan2, heard=tuple(syncs), params=PARAMS)
    assert s2.cluster.edges == s1.cluster.edges


def test_a_big_state_goes_in_parts_and_the_peer_joins_them_all(recordings):
    """250 edges, 100 per ClusterSync: three messages, each a part; the peer holds the whole
    state once it has joined them, and an edge that breaks the rules costs only itself."""
    scan, slam, _ = recordings["r1"][10]
    scan2, slam2, _ = recordings["r2"][10]
    params = replace(PARAMS, sync_edges_per_message=100)
    s1 = meeting_init("r1", params, 0)
    edges = [edge(f"r{k}", f"r{k + 1}", (float(k), 1.0, 0.1)) for k in range(3, 253)]
    s1 = replace(s1, cluster=ClusterState(frozenset(edges), s1.cluster.versions))
    s2 = meeting_init("r2", params, 0)
    s1, s2, _, syncs = _sync_round(s1, s2, slam, scan, slam2, scan2, 1.0, params)
    assert [len(m.edges) for m in syncs] == [100, 100, 50]
    broken = replace(
        syncs[1], edges=(replace(syncs[1].edges[0], T_a_b=(5e6, 0.0, 0.0)),) + syncs[1].edges[1:]
    )
    s2, _, _, _ = meeting_step(
        s2, t=1.1, slam=slam2, scan=scan2, heard=(syncs[0], broken, syncs[2]), params=params
    )
    assert len(s2.cluster.edges) == 249 and s2.bad_messages == 1


def test_a_big_cluster_shares_maps_and_syncs_proportionally_less_often(recordings):
    scan, slam, _ = recordings["r1"][10]
    others = [f"r{k}" for k in range(2, 2 + 2 * PARAMS.full_rate_members)]  # twice the full rate
    s = meeting_init("r1", PARAMS, 0)
    for k, other in enumerate(others):
        s = replace(s, cluster=add_edge(s.cluster, edge("r1", other, (float(k), 1.0, 0.1))))
    stranger = Beacon("r99", 0.0, state_digest(ClusterState()), 3)  # another state: syncs are due
    synced, share_due = [], []
    for j in range(60):
        t = 1.0 + 0.1 * j
        heard = tuple(Beacon(o, t, state_digest(s.cluster), 3) for o in others) + (
            replace(stranger, stamp=t),
        )
        s, out, _, _ = meeting_step(
            s, t=t, slam=slam, scan=replace(scan, stamp=t), heard=heard, params=PARAMS
        )
        synced += [t for m in out if isinstance(m, SyncSummary) and m.addressee == "r99"]
        share_due.append(s.sharing.next_share_at)
    assert len(synced) >= 2 and min(np.diff(synced)) >= 2 * PARAMS.sync_interval_s - 1e-9
    assert share_due[0] == pytest.approx(1.0 + 2 * PARAMS.map_share_period_s)


def test_the_cycle_check_refuses_a_verdict_that_breaks_a_cycle(recordings):
    """r3 knows r1-r2 and r2-r3; r1 proposes an r1-r3 transform 1 m off the cycle: even a
    verification that accepts on the maps becomes a rejection."""
    T12, T23 = (2.0, 1.0, 0.2), (1.5, -0.5, -0.4)
    T13 = compose(np.array(T12), np.array(T23))
    cluster = add_edge(add_edge(ClusterState(), edge("r1", "r2", T12)), edge("r2", "r3", T23))
    scan, slam, _ = recordings["r2"][30]
    scan1, slam1, _ = recordings["r1"][30]
    s3 = replace(meeting_init("r3", PARAMS, 0), cluster=cluster)
    s1 = meeting_init("r1", PARAMS, 0)
    s1, _, _, _ = meeting_step(s1, t=scan1.stamp, slam=slam1, scan=scan1, params=PARAMS)
    bundle = exchange_bundle(s1, slam1, "r3", scan1.stamp, PARAMS)
    s3 = deliver(s3, "r1", "exchange", codec.encode(bundle), slam, scan)
    for offset, consistent in ((1.0, False), (0.0, True)):
        wrong = (float(T13[0]) + offset, float(T13[1]), float(T13[2]))
        pid = 7 if consistent else 6
        propose_msg = MergePropose(
            sender="r1",
            addressee="r3",
            proposal_id=pid,
            a="r1",
            b="r3",
            T_a_b=wrong,
            evidence=Evidence(0.99, 0.5, 1000, "clustered"),
            stamp=4.0,
            ttl_s=20.0,
        )
        state, out, jobs, _ = meeting_step(
            s3, t=4.0, slam=slam, scan=scan, heard=(propose_msg,), params=PARAMS
        )
        job = next(j for j in jobs if j.kind == "verify")
        assert job.peer == "r1" and np.allclose(job.T_a_b, inverse(np.array(wrong)))
        accepting = JobResult(
            job_id=job.job_id, fix=None, decision=None, accepted=True, reason="accepted: stub verification"
        )
        state, out, events = meeting_job_done(state, job, accepting, 4.1, PARAMS)
        verdict = next(m for m in out if type(m).__name__ == "MergeVerdict")
        assert verdict.accept is consistent
        if not consistent:
            assert "cycle does not close" in verdict.reason and events[0].kind == "verified"


def shared_map(occupancy, origin=(0.0, 0.0)) -> SharedMap:
    """r1's map at version 4 for r2."""
    return SharedMap(
        sender="r1", addressee="r2", stamp=3.0, version=4, resolution=0.05, origin=origin, occupancy=occupancy
    )


def deliver(state, sender, kind, payload, slam, scan, t=3.5):
    """``payload`` reaches ``state`` as a whole transfer of ``kind`` from ``sender``."""
    from agent.core.meeting.transfer import Outbound, outbound_poll

    ob, _ = outbound_start(Outbound(sender, 50), state.me, kind, payload, t, PARAMS.transfer)
    _, msgs, _ = outbound_poll(ob, t, PARAMS.transfer)
    state, _, _, _ = meeting_step(state, t=t, slam=slam, scan=scan, heard=msgs, params=PARAMS)
    return state


# ----------------------------------------------------------------------------- hostile peers


def test_malformed_deliveries_and_messages_are_counted_and_dropped(recordings):
    scan, slam, _ = recordings["r2"][20]
    s = meeting_init("r2", PARAMS, 0)
    s = deliver(s, "r1", "exchange", b"\x93not a bundle", slam, scan)
    assert s.bad_messages == 1 and not s.exchanges.bundles
    s = deliver(s, "r1", "weird", codec.encode(Beacon("r1", 1.0, "ab", 1)), slam, scan, t=3.6)
    assert s.bad_messages == 2
    # a bundle claiming another sender, and a shared map from a non-member (ignored, not bad)
    s1 = meeting_init("r1", PARAMS, 0)
    scan1, slam1, _ = recordings["r1"][20]
    s1, _, _, _ = meeting_step(s1, t=scan1.stamp, slam=slam1, scan=scan1, params=PARAMS)
    bundle = exchange_bundle(s1, slam1, "r2", scan1.stamp, PARAMS)
    s = deliver(s, "r9", "exchange", codec.encode(bundle), slam, scan, t=3.7)
    assert s.bad_messages == 3 and not s.exchanges.bundles
    shared = shared_map(np.zeros((3, 3), np.int8))
    s = deliver(s, "r1", "map", codec.encode(shared), slam, scan, t=3.8)
    assert s.bad_messages == 3 and not s.sharing.member_maps
    # single messages that break the rules: an edge the cluster refuses, a message for
    # someone else, a bundle outside a transfer; and a commit of a proposal never made
    # (not an error: it is ignored, anti-entropy would bring a real edge)
    huge = Edge(
        a="r1",
        b="r2",
        T_a_b=(5e6, 0.0, 0.0),
        evidence=Evidence(0.99, 0.5, 10, "clustered"),
        stamp=1.0,
        verified_by=("r1", "r2"),
    )
    bad = [
        ClusterSync("r1", "r2", 3.0, (huge,), ()),
        codec.decode(codec.encode(GoalClaim("r1", "r3", 3.0, False, (0.0, 0.0), (0.0, 0.0, 0.0)))),
        bundle,
    ]
    commit = MergeCommit("r1", "r2", 99, edge_to_wire(edge("r1", "r2", (1.0, 0.0, 0.0))))
    s, out, jobs, events = meeting_step(
        s, t=3.9, slam=slam, scan=scan, heard=tuple(bad) + (commit,), params=PARAMS
    )
    assert s.bad_messages == 3 + len(bad) and not jobs and not events
    assert s.cluster == meeting_init("r2", PARAMS, 0).cluster  # as it started: no edge came in


def tightly_packed(shared: SharedMap) -> bytes:
    """``shared`` encoded with its map compressed as tightly as zlib can (an 8192^2 map of
    zeros: 65 KB, 8 chunks)."""
    envelope = msgpack.unpackb(codec.encode(shared))
    envelope["d"]["occupancy"]["data"] = zlib.compress(shared.occupancy.tobytes(), 9)
    return msgpack.packb(envelope, use_bin_type=True)


def test_a_members_map_of_absurd_geometry_is_counted_and_never_fatal(recordings):
    """The 8192 x 8192 map at 10 m a cell once made the fused map ask for 19.5 TiB."""
    scan, slam, _ = recordings["r2"][20]
    member = add_edge(ClusterState(), edge("r1", "r2", (1.0, 0.0, 0.0)))
    s = replace(meeting_init("r2", PARAMS, 0), cluster=member)
    bombs = (
        (replace(shared_map(np.zeros((8192, 8192), np.int8)), resolution=10.0), "'resolution'"),
        (shared_map(np.zeros((4097, 4096), np.int8)), "'occupancy'"),
        (shared_map(np.zeros((3, 3), np.int8), origin=(1e7, 0.0)), "'origin'"),
    )
    for i, (bomb, field) in enumerate(bombs):
        s = deliver(s, "r1", "map", tightly_packed(bomb), slam, scan, t=3.5 + 0.1 * i)
        assert s.bad_messages == i + 1 and field in s.last_bad and not s.sharing.member_maps
    s = deliver(s, "r1", "map", codec.encode(shared_map(np.zeros((3, 3), np.int8))), slam, scan, t=3.9)
    assert s.bad_messages == len(bombs) and "r1" in s.sharing.member_maps


@pytest.mark.parametrize("kind", ["map", "exchange"])
def test_a_geometry_bomb_is_refused_before_its_cells_are_decompressed(recordings, kind):
    """bench hostile's finding: an 8192 x 8192 map at 10 m a cell (65 KB on the wire) was
    decompressed (64 MB) and checked cell by cell before its geometry was refused; under a
    campaign of them the agents peaked at 330 MB (129 MB without) and ran at half speed."""
    scan, slam, _ = recordings["r2"][20]
    member = add_edge(ClusterState(), edge("r1", "r2", (1.0, 0.0, 0.0)))
    s = replace(meeting_init("r2", PARAMS, 0), cluster=member)
    bomb = tightly_packed(replace(shared_map(np.zeros((8192, 8192), np.int8)), resolution=10.0))
    if kind == "exchange":  # the same map as a bundle's
        envelope = msgpack.unpackb(bomb)
        scan1, slam1, _ = recordings["r1"][20]
        s1, _, _, _ = meeting_step(
            meeting_init("r1", PARAMS, 0), t=scan1.stamp, slam=slam1, scan=scan1, params=PARAMS
        )
        bundle = msgpack.unpackb(codec.encode(exchange_bundle(s1, slam1, "r2", scan1.stamp, PARAMS)))
        for name in ("resolution", "occupancy"):
            bundle["d"][name] = envelope["d"][name]
        bomb = msgpack.packb(bundle, use_bin_type=True)
    tracemalloc.start()
    try:
        s = deliver(s, "r1", kind, bomb, slam, scan)
        peak_bytes = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert s.bad_messages == 1 and "'resolution'" in s.last_bad, s.last_bad
    assert peak_bytes < 16 * 2**20, f"{peak_bytes / 2**20:.0f} MB allocated for a refused map"


def test_a_member_map_beyond_the_fused_budget_is_counted_and_forgotten(recordings):
    scan, slam, _ = recordings["r2"][20]
    member = add_edge(ClusterState(), edge("r1", "r2", (1.0, 0.0, 0.0)))
    s = replace(meeting_init("r2", PARAMS, 0), cluster=member)
    tight = replace(PARAMS, maps=MapBounds(max_fused_cells=10))
    ob, _ = outbound_start(
        Outbound("r1", 50),
        "r2",
        "map",
        codec.encode(shared_map(np.zeros((30, 30), np.int8))),
        3.5,
        PARAMS.transfer,
    )
    _, msgs, _ = outbound_poll(ob, 3.5, PARAMS.transfer)
    s, _, _, _ = meeting_step(s, t=3.5, slam=slam, scan=scan, heard=msgs, params=tight)
    assert s.bad_messages == 1 and "left out of my fused map" in s.last_bad
    assert not s.sharing.member_maps and s.sharing.layer is None


def test_a_job_that_runs_out_of_memory_is_a_counted_rejection(monkeypatch):
    def no_memory(*args):
        raise MemoryError("Unable to allocate 2.3 GiB")

    monkeypatch.setitem(jobs_module.STRATEGIES, "basic", SimpleNamespace(propose=no_memory))
    s = meeting_init("r2", PARAMS, 0)
    s = replace(s, jobs=replace(s.jobs, in_flight={0: (PROPOSE, "r1")}, next_id=1))
    occupancy, geometry = np.zeros((3, 3), np.int8), GridGeometry(0.05, 0.0, 0.0, 3, 3)
    job = MergeJob(0, PROPOSE, "r2", "r1", "basic", occupancy, geometry, occupancy, geometry)
    result = run_merge_job(job, PARAMS, np.random.default_rng(0))
    assert result.out_of_memory and not result.accepted
    s, out, events = meeting_job_done(s, job, result, 4.0, PARAMS)
    assert s.bad_messages == 1 and "out of memory" in s.last_bad and events[0].kind == "rejected"


def test_chunks_of_garbage_never_reach_the_coordinator_as_a_bundle(recordings):
    """A chunk whose crc does not match is dropped by the transfer layer; a whole transfer of
    a valid envelope of the wrong type is a bad delivery."""
    scan, slam, _ = recordings["r2"][20]
    s = meeting_init("r2", PARAMS, 0)
    wrong_type = codec.encode(shared_map(np.zeros((3, 3), np.int8)))
    s = deliver(s, "r1", "exchange", wrong_type, slam, scan)
    assert s.bad_messages == 1
    digest = bytes(32)
    chunk = Chunk(
        sender="r1",
        addressee="r2",
        transfer_id=1,
        kind="exchange",
        index=0,
        count=1,
        total_bytes=4,
        digest=digest,
        crc32=0,  # wrong
        data=b"abcd",
    )
    s, _, _, _ = meeting_step(s, t=3.6, slam=slam, scan=scan, heard=(chunk,), params=PARAMS)
    assert s.bad_messages == 1 and not s.exchanges.bundles


def test_a_stale_or_foreign_job_result_changes_nothing(recordings):
    pair = Pair(recordings)
    pair.run(1, 25)
    job = pair.jobs[0]
    state = pair.states[job.me]
    result = JobResult(job_id=job.job_id, fix=None, decision=None, accepted=True, reason="again")
    again, out, events = meeting_job_done(state, job, result, 9.0, PARAMS)
    assert again is state and out == () and events == ()


# ----------------------------------------------------------------------------- maps


def test_fused_layer_puts_a_member_cell_where_the_transform_says():
    lattice = GridGeometry(0.05, -1.0, -1.0, 40, 40)
    occupancy = np.full((20, 20), -1, np.int8)
    occupancy[5:15, 5:15] = 0
    occupancy[10, 12] = 100  # member frame: cell centre (0.625, 0.525)
    member = MemberMap(3, occupancy, GridGeometry(0.05, 0.0, 0.0, 20, 20), map_digest(occupancy))
    T = (1.0, 0.5, math.pi / 2)
    layer, refused = fused_layer(lattice, [(member, T)], key=("x",))
    assert refused == ()
    want = transform_points(np.array(T), np.array([[0.625, 0.525]]))[0]
    r, c = layer.geometry.cell_of(want[None])
    assert layer.logodds[r[0], c[0]] > 4.0
    assert np.count_nonzero(layer.logodds > 0) == 1
    assert np.count_nonzero(layer.logodds < 0) == 99  # the free block, rotated
    # on the lattice: the origin is a whole number of cells from the lattice's
    for o, lo in ((layer.geometry.origin_x, lattice.origin_x), (layer.geometry.origin_y, lattice.origin_y)):
        assert abs((o - lo) / 0.05 - round((o - lo) / 0.05)) < 1e-9
    assert fused_layer(lattice, [(replace(member, occupancy=np.full((20, 20), -1, np.int8)), T)], ()) == (
        None,
        (),
    )


def test_fused_layer_resamples_only_the_members_that_changed():
    lattice = GridGeometry(0.05, -1.0, -1.0, 40, 40)
    rng = np.random.default_rng(3)

    def member(version, seed):
        occupancy = np.random.default_rng(seed).choice(np.array([-1, 0, 100], np.int8), size=(30, 25))
        return MemberMap(version, occupancy, GridGeometry(0.05, 0.2, -0.3, 30, 25), map_digest(occupancy))

    T2, T3 = (0.4, -0.2, 0.7), tuple(float(v) for v in rng.uniform(-1, 1, 3))
    first, _ = fused_layer(lattice, [(member(1, 1), T2), (member(1, 2), T3)], ("a",))
    grown = GridGeometry(0.05, -1.5, -1.1, 60, 50)  # my grid grew by whole cells
    again, _ = fused_layer(grown, [(member(1, 1), T2), (member(2, 5), T3)], ("b",), previous=first)
    fresh, _ = fused_layer(grown, [(member(1, 1), T2), (member(2, 5), T3)], ("b",))
    assert again.parts[0] is first.parts[0] and again.parts[1] is not first.parts[1]
    assert again.geometry == fresh.geometry and np.array_equal(again.logodds, fresh.logodds)
    shifted = GridGeometry(0.05, -1.01, -1.0, 40, 40)  # another lattice: nothing is reused
    other, _ = fused_layer(shifted, [(member(1, 1), T2)], ("c",), previous=first)
    assert other.parts[0] is not first.parts[0]


def test_set_goal_validates():
    s = meeting_init("r1", PARAMS, 0)
    assert set_goal(s, (1, 2)).sharing.my_goal == (1.0, 2.0) and set_goal(s, None).sharing.my_goal is None
    with pytest.raises(ValueError, match="set_goal"):
        set_goal(s, (1.0, math.nan))
    assert member_claims(s) == ()


# ----------------------------------------------------------------------------- new wire messages


def _same(x, y) -> bool:
    if isinstance(x, np.ndarray) or isinstance(y, np.ndarray):
        return x.dtype == y.dtype and np.array_equal(x, y)
    if isinstance(x, tuple) and isinstance(y, tuple):
        return len(x) == len(y) and all(_same(a, b) for a, b in zip(x, y, strict=True))
    if hasattr(x, "__dataclass_fields__"):
        return type(x) is type(y) and all(_same(getattr(x, f), getattr(y, f)) for f in x.__dataclass_fields__)
    return x == y


def test_meeting_messages_round_trip_and_reject_bad_content(recordings):
    scan, slam, _ = recordings["r1"][20]
    s = meeting_init("r1", PARAMS, 0)
    for scan_k, slam_k, seen in recordings["r1"][:21]:
        s, _, _, _ = meeting_step(s, t=scan_k.stamp, slam=slam_k, scan=scan_k, sightings=seen, params=PARAMS)
    s = replace(s, cluster=add_edge(s.cluster, edge("r1", "r3", (1.0, 2.0, 0.3))))
    bundle = exchange_bundle(s, slam, "r2", scan.stamp, PARAMS)
    assert len(bundle.scans) == PARAMS.scans_kept // PARAMS.scan_stride
    assert bundle.scans[-1].stamp == scan.stamp and bundle.scans[-1].pose == tuple(slam.pose)
    assert all(b.sighted for b in bundle.scans)

    sync = ClusterSync(
        "r1",
        "r2",
        3.0,
        (edge_to_wire(edge("r1", "r3", (1.0, 2.0, 0.3))),),
        (MapVersionEntry("r1", 4, "abc"),),
    )
    shared = shared_map(np.array([[-1, 0], [50, 100]], np.int8), origin=(1.0, -2.0))
    goal = GoalClaim("r1", "r2", 3.0, True, (1.5, 2.5), (0.5, -1.0, 0.2))
    for msg in (bundle, sync, shared, goal):
        assert _same(codec.decode(codec.encode(msg)), msg)
    with pytest.raises(ProtocolError, match="occupancy"):
        replace(shared, occupancy=np.array([[101]], np.int8))
    with pytest.raises(ProtocolError, match="scans"):
        replace(bundle, scans=bundle.scans[::-1])
    with pytest.raises(ProtocolError, match="versions"):
        replace(sync, versions=(MapVersionEntry("r1", 4, "a"), MapVersionEntry("r1", 5, "b")))
    with pytest.raises(ProtocolError, match="sighted_bearing"):
        replace(bundle.scans[0], sighted=False, sighted_bearing=0.5)
    with pytest.raises(ProtocolError, match="goal"):
        replace(goal, has_goal=False)


def test_a_bundle_carries_the_newest_edges_when_the_state_is_bigger_than_a_message(recordings):
    """More edges than one message may carry: the bundle holds the newest MAX_WIRE_EDGES and
    still decodes (the rest comes by anti-entropy)."""
    scan, slam, _ = recordings["r1"][10]
    s = meeting_init("r1", PARAMS, 0)
    for scan_k, slam_k, seen in recordings["r1"][:11]:
        s, _, _, _ = meeting_step(s, t=scan_k.stamp, slam=slam_k, scan=scan_k, sightings=seen, params=PARAMS)
    edges = [
        edge(f"r{k}", f"r{k + 1}", (float(k % 7), 1.0, 0.1), stamp=float(k))
        for k in range(3, 3 + MAX_WIRE_EDGES + 10)
    ]
    s = replace(s, cluster=ClusterState(frozenset(edges), s.cluster.versions))
    bundle = codec.decode(codec.encode(exchange_bundle(s, slam, "r2", scan.stamp, PARAMS)))
    assert len(bundle.edges) == MAX_WIRE_EDGES and min(e.stamp for e in bundle.edges) == 13.0
