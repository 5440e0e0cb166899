"""The meeting coordinator in a simulated fleet (tests.harness.fleet_sim: the world, the robot
cores and a lossy radio through each receiver's radio gate, no zenoh): two robots merge with
the true transform and agree on their cluster, 'single' sends nothing, a chain R1-R2 then
R2-R3 ends in one cluster though R1 and R3 never hear each other, a merge survives 30 %
extra packet loss, and a link cut in the middle of a merge leaves no half-merge."""

from __future__ import annotations

import math

import numpy as np

from agent.core.meeting.coordinator import MeetingParams
from protocol.se2 import between
from tests.harness.fleet_sim import FleetSim, FleetSimParams
from worldsim.floorplan import load_world, make_plan

AREA1 = load_world("area1")
NEAR = [(12.0, 9.0, 0.0), (14.5, 10.5, 3.0)]  # two robots that see each other at once


def plan(starts):
    return make_plan("area1-test", AREA1.walls, starts, "test")


def sim_of(starts, seed=0, mode="clustered", extra_loss=0.0):
    params = FleetSimParams(meeting=MeetingParams(mode=mode), extra_loss=extra_loss)
    return FleetSim(plan(starts), [f"r{i + 1}" for i in range(len(starts))], params, seed)


def events(sim, kind, robot=None):
    return [(r, e) for r, e in sim.events if e.kind == kind and robot in (None, r)]


def views_agree(sim, robots):
    views = [sim.view(r) for r in robots]
    return all(v[0] == tuple(robots) and v[3] == views[0][3] for v in views)


def settle(sim, robots, max_ticks=300):
    """Stop the robots (their maps stop changing), give the last map shares a share period,
    then let anti-entropy finish: True once the robots' cluster views agree."""
    sim.hold = True
    start = sim.t
    sim.run(max_ticks, until=lambda s: views_agree(s, robots) and s.t > start + 6.0)
    return views_agree(sim, robots)


def transform_error(sim, robot, peer, T):
    d = between(sim.true_T(robot, peer), np.asarray(T, float))
    return math.hypot(d[0], d[1]), math.degrees(abs(float(d[2])))


def test_two_robots_merge_with_the_true_transform_and_agree():
    sim = sim_of(NEAR)
    sim.run(600, until=lambda s: events(s, "committed"))
    committed = events(sim, "committed")
    assert committed, [(r, e.kind, e.reason) for r, e in sim.events]
    robot, e = committed[0]
    assert robot == "r1" and e.peer == "r2"
    error_m, error_deg = transform_error(sim, "r1", "r2", e.T_a_b)
    assert error_m < 0.25 and error_deg < 3.0, (error_m, error_deg)
    assert settle(sim, ["r1", "r2"])
    members, frame, T_frame_r2, _ = sim.view("r2")
    assert frame == "r1" and members == ("r1", "r2")
    error_m, error_deg = transform_error(sim, "r1", "r2", T_frame_r2)
    assert error_m < 0.25 and error_deg < 3.0
    assert sim.meetings["r1"].cluster == sim.meetings["r2"].cluster
    # both hold the other's latest map, and explore on the fused one
    for me, other in (("r1", "r2"), ("r2", "r1")):
        held = sim.meetings[me].sharing.member_maps[other]
        assert held.version == sim.robots[other].slam.inserted
        assert sim.meetings[me].sharing.layer is not None
    assert all(m.bad_messages == 0 for m in sim.meetings.values())
    assert sim.meetings["r1"].data_exchanges == len(events(sim, "exchange")) >= 1


def test_single_mode_never_exchanges():
    sim = sim_of(NEAR, mode="single")
    sim.run(150)
    assert sim.events == [] and all(b == 0 for b in sim.radio_bytes.values())
    assert sim.view("r1")[0] == ("r1",) and sim.view("r2")[0] == ("r2",)


def test_a_chain_of_merges_makes_one_cluster_without_a_leader():
    """R1 and R3 never hear each other (cut both ways throughout); R2 hears R3 only once it
    merged with R1. All three end in one cluster with equal digests."""
    sim = sim_of([(12.0, 9.0, 0.0), (14.5, 10.5, 3.0), (16.5, 11.0, 3.0)], seed=1)
    forever = 1e9
    sim.cut("r1", "r3", forever)
    sim.cut("r3", "r1", forever)
    sim.cut("r2", "r3", forever)
    sim.cut("r3", "r2", forever)
    sim.run(600, until=lambda s: events(s, "committed"))
    assert [(r, e.peer) for r, e in events(sim, "committed")] == [("r1", "r2")]
    sim.cut("r2", "r3", 0.0)
    sim.cut("r3", "r2", 0.0)
    sim.run(900, until=lambda s: len(events(s, "committed")) == 2)
    assert [(r, e.peer) for r, e in events(sim, "committed")] == [("r1", "r2"), ("r2", "r3")]
    assert settle(sim, ["r1", "r2", "r3"])
    assert not any({r, e.peer} == {"r1", "r3"} for r, e in sim.events)
    members, frame, T_frame_r3, _ = sim.view("r1")
    assert members == ("r1", "r2", "r3") and frame == "r1"
    error_m, error_deg = transform_error(sim, "r1", "r3", sim.view("r3")[2])
    assert error_m < 0.25 and error_deg < 3.0


def test_a_merge_completes_under_30_percent_extra_packet_loss():
    sim = sim_of(NEAR, seed=2, extra_loss=0.3)
    sim.run(1200, until=lambda s: events(s, "committed"))
    committed = events(sim, "committed")
    assert committed and sim.dropped >= 0.2 * (sim.delivered + sim.dropped)
    error_m, error_deg = transform_error(sim, "r1", "r2", committed[0][1].T_a_b)
    assert error_m < 0.25 and error_deg < 3.0
    assert settle(sim, ["r1", "r2"], max_ticks=600)


def test_a_cut_right_after_the_proposal_leaves_neither_merged():
    sim = sim_of(NEAR)
    sim.run(600, until=lambda s: events(s, "accepted"))
    assert events(sim, "accepted") and not events(sim, "committed")
    cut_until = sim.t + 25.0  # past the proposal's deadline and grace
    sim.cut("r1", "r2", cut_until)
    sim.cut("r2", "r1", cut_until)
    sim.run(240)  # 24 s of the cut
    assert sim.meetings["r1"].cluster.edges == sim.meetings["r2"].cluster.edges == frozenset()
    assert any("expired" in e.reason for _, e in events(sim, "rejected", "r1"))
    sim.hold = True
    sim.run(150)  # contact again: no stale half of the old merge
    assert sim.meetings["r1"].cluster == sim.meetings["r2"].cluster


def test_a_cut_after_the_verdict_is_healed_by_anti_entropy():
    """The verifier's verdict gets through, the proposer's commit does not: for the cut the
    proposer alone holds the edge; when contact returns the verifier learns it from the
    proposer's cluster state, so both end with the same edge."""
    sim = sim_of(NEAR)
    sim.run(600, until=lambda s: events(s, "verified", "r2"))
    cut_until = sim.t + 25.0
    sim.hold = True  # both stay within radio range of each other
    sim.cut("r1", "r2", cut_until)  # r2 hears nothing from r1
    sim.run(200)
    e1, e2 = sim.meetings["r1"].cluster.edges, sim.meetings["r2"].cluster.edges
    assert len(e1) == 1 and e2 == frozenset()  # the transient half
    sim.run(100)
    assert settle(sim, ["r1", "r2"])
    assert sim.meetings["r2"].cluster.edges == e1


def test_the_fleet_is_deterministic_for_a_seed():
    runs = []
    for _ in range(2):
        sim = sim_of(NEAR, seed=5, extra_loss=0.1)
        sim.run(300, until=lambda s: events(s, "committed"))
        runs.append(
            (
                sim.events,
                sim.radio_bytes,
                sim.delivered,
                sim.dropped,
                {r: sim.view(r) for r in sim.ids},
                sim.world.true_poses().tolist(),
            )
        )
    assert runs[0] == runs[1]
    assert any(e.kind == "committed" for _, e in runs[0][0])
