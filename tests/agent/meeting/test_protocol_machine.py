"""Three meeting coordinators on a lossy radio, driven by hypothesis: whatever the order of
steps, deliveries, losses, duplicates, reorderings, cuts and finished merge jobs, no step
raises, honest traffic is never counted as bad, every committed edge is close to the true
transform, and once the radio heals and every robot keeps stepping, all three hold the same
cluster state (so no edge is held by one side only). A third machine plants a wrong edge (1 m
and 6 deg off, weaker evidence) into one robot's state, as a concurrent merge would: it
spreads to all three, every replica vetoes it, and no view ever uses it.

The robots stand still in the test room (``tests.harness.room_fleet``) in sight of one
another, so meetings happen; a tick is 0.1 s of sim time, one scan.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
from hypothesis import HealthCheck, event, settings
from hypothesis import strategies as st
from hypothesis.stateful import RuleBasedStateMachine, initialize, invariant, precondition, rule

from agent.core.meeting.cluster import (
    MergeEdge,
    MergeEvidence,
    add_edge,
    cluster_of,
    transforms,
    vetoed_edges,
)
from agent.core.meeting.coordinator import (
    cluster_view,
    meeting_init,
    meeting_job_done,
    meeting_step,
    run_merge_job,
)
from agent.core.meeting.params import MeetingParams
from protocol import codec
from protocol.se2 import compose
from tests.harness.lossy_radio import LossyRadio
from tests.harness.room_fleet import NAMES, error_from_truth, standing_robots, true_T

DT = 0.1  # s per tick
START_TICK = 100  # sim time 10 s, after the scans the SLAM states were built from
SETTLE_MAX_TICKS = 600  # at most 60 s of healed, fully delivered stepping
STABLE_TICKS = 40  # settled: the three cluster states stayed equal this long (4 beacon periods)
MAX_ERROR_M, MAX_ERROR_RAD = 0.15, 0.05  # a committed edge against the truth (3 cells, 3 deg)
ROBOT = st.sampled_from(NAMES)
LINK = st.sampled_from([(a, b) for a in NAMES for b in NAMES if a != b])  # one direction


def params_for(mode: str) -> MeetingParams:
    """``mode``'s parameters, meeting on sight ('clustered') or on radio contact ('basic'),
    with maps of the room's size (20 scan nodes) big enough to merge."""
    return MeetingParams(mode=mode, meet_on_sighting=(mode == "clustered"), min_inserted_scans=5)


class MeetingMachine(RuleBasedStateMachine):
    """r1, r2, r3 with fixed SLAM states; the rules move time and the radio."""

    MODE = "clustered"

    def __init__(self):
        super().__init__()
        self.robots = standing_robots()
        self.params = params_for(self.MODE)
        self.states = {r: meeting_init(r, self.params, 1000 * (i + 1)) for i, r in enumerate(NAMES)}
        self.inbox = {r: [] for r in NAMES}
        self.jobs = []  # (robot, MergeJob) issued and not yet finished
        self.tick = START_TICK
        self.radio = LossyRadio(NAMES, 0)

    @property
    def t(self) -> float:
        return round(self.tick * DT, 6)

    @initialize(seed=st.integers(0, 2**16), loss=st.sampled_from([0.0, 0.1, 0.3]), jitter=st.integers(0, 3))
    def radio_of(self, seed, loss, jitter):
        """A radio that also loses and reorders on its own (seeded), besides what the rules do."""
        self.radio = LossyRadio(NAMES, seed, loss=loss, jitter=jitter)

    # ------------------------------------------------------------------ what robots do

    def send(self, robot: str, messages) -> None:
        """Every message crosses the wire format on its way."""
        self.radio.send(robot, [codec.decode(codec.encode(m)) for m in messages], self.tick)

    def step_robot(self, robot: str) -> None:
        standing = self.robots[robot]
        heard, self.inbox[robot] = tuple(self.inbox[robot]), []
        state, out, jobs, _ = meeting_step(
            self.states[robot],
            t=self.t,
            slam=standing.slam,
            scan=replace(standing.scan, stamp=self.t),
            sightings=standing.sightings,
            heard=heard,
            params=self.params,
        )
        self.states[robot] = state
        self.send(robot, out)
        self.jobs += [(robot, job) for job in jobs]

    def finish(self, k: int) -> None:
        robot, job = self.jobs.pop(k)
        rng = np.random.default_rng([NAMES.index(robot), job.job_id])
        result = run_merge_job(job, self.params, rng)
        self.states[robot], out, _ = meeting_job_done(self.states[robot], job, result, self.t, self.params)
        self.send(robot, out)

    def deliver_all(self) -> None:
        for r in NAMES:
            self.inbox[r] += self.radio.due(r, self.tick)

    def full_tick(self) -> None:
        """One tick of a working shell: time moves, everything due arrives, every robot steps
        and runs its jobs at once."""
        self.tick += 1
        self.deliver_all()
        for r in NAMES:
            self.step_robot(r)
        while self.jobs:
            self.finish(0)

    # ------------------------------------------------------------------ rules

    @rule(who=st.sets(ROBOT, min_size=1))
    def step(self, who):
        """Time moves one tick; the robots in ``who`` take their scan with what they heard."""
        self.tick += 1
        for r in sorted(who):
            self.step_robot(r)

    @rule(who=st.sets(ROBOT, min_size=1))
    def deliver(self, who):
        """What is due for ``who`` reaches their inboxes."""
        for r in sorted(who):
            self.inbox[r] += self.radio.due(r, self.tick)

    @rule(ticks=st.integers(1, 30))
    def run_a_while(self, ticks):
        """A stretch of a working shell on the radio as it is (cuts and losses stay)."""
        for _ in range(ticks):
            self.full_tick()

    @precondition(lambda self: self.radio.in_flight)
    @rule(k=st.integers(0, 10**6))
    def drop(self, k):
        self.radio.drop(k % len(self.radio.in_flight))

    @precondition(lambda self: self.radio.in_flight)
    @rule(k=st.integers(0, 10**6), later=st.integers(0, 30))
    def duplicate(self, k, later):
        self.radio.duplicate(k % len(self.radio.in_flight), later)

    @precondition(lambda self: self.radio.in_flight)
    @rule(k=st.integers(0, 10**6), ticks=st.integers(1, 30))
    def reorder(self, k, ticks):
        """One message in flight arrives ``ticks`` later than it would (others overtake it)."""
        self.radio.hold(k % len(self.radio.in_flight), ticks)

    @rule(link=LINK)
    def cut(self, link):
        self.radio.cut(*link, start=self.tick)

    @rule(link=LINK)
    def heal(self, link):
        self.radio.heal(*link, at=self.tick)

    @precondition(lambda self: self.jobs)
    @rule(k=st.integers(0, 10**6))
    def finish_job(self, k):
        """The shell finishes one pending merge job (any of them, in any order)."""
        self.finish(k % len(self.jobs))

    # ------------------------------------------------------------------ invariants

    @invariant()
    def honest_traffic_is_never_bad(self):
        assert {r: s.bad_messages for r, s in self.states.items()} == {r: 0 for r in NAMES}

    @invariant()
    def committed_edges_are_close_to_the_truth(self):
        for r, state in self.states.items():
            for e in state.cluster.edges:
                error_m, error_rad = error_from_truth(e.a, e.b, e.T_a_b)
                assert error_m < MAX_ERROR_M and error_rad < MAX_ERROR_RAD, (r, e)

    def settle(self) -> int:
        """Heal the radio and run a working shell until the cluster states have stayed equal
        for STABLE_TICKS (at most SETTLE_MAX_TICKS); the ticks it took."""
        self.radio.heal(at=self.tick)
        self.radio.set_link(loss=0.0, jitter=0)
        while self.jobs:
            self.finish(0)
        stable = settle_ticks = 0
        while settle_ticks < SETTLE_MAX_TICKS:
            self.full_tick()
            settle_ticks += 1
            same = len({self.states[r].cluster for r in NAMES}) == 1
            stable = stable + 1 if same else 0
            if stable >= STABLE_TICKS:
                break
        return settle_ticks

    def teardown(self):
        """Settle, and check the cluster states are equal."""
        edges_before = len(set().union(*(s.cluster.edges for s in self.states.values())))
        settle_ticks = self.settle()
        self.honest_traffic_is_never_bad()
        self.committed_edges_are_close_to_the_truth()
        event(f"edges before settling: {edges_before}")
        event(f"edges after settling: {len(self.states['r1'].cluster.edges)}")
        event(f"settle ticks: {settle_ticks // 50 * 50}+")
        clusters = {r: s.cluster for r, s in self.states.items()}
        for r, c in clusters.items():
            for e in c.edges:
                assert e in clusters[e.a].edges and e in clusters[e.b].edges, (r, e)
        assert len(set(clusters.values())) == 1, clusters
        views = {r: cluster_view(s, r)[:2] for r, s in self.states.items()}  # (members, frame)
        assert all(r in views[r][0] and all(views[m] == views[r] for m in views[r][0]) for r in NAMES), views


WRONG_BY = (1.0, 0.0, 0.1)  # m, m, rad: how far the planted edge is from the truth
PLANTED_EVIDENCE = MergeEvidence(omega=0.6, picture_distance=900.0, overlap_cells=50, strategy="clustered")


class WrongEdgeMachine(MeetingMachine):
    """The same, and one robot's state gets a wrong edge between two robots its cluster already
    joins (a cycle, so the veto rule can see it): it spreads by anti-entropy, every replica
    vetoes it, and no robot's view ever uses it."""

    def __init__(self):
        super().__init__()
        self.planted: MergeEdge | None = None

    def plant(self, robot: str, a: str, b: str) -> bool:
        """Plant the wrong T_a_b in ``robot``'s state if ``robot``'s cluster joins a and b."""
        state = self.states[robot]
        if b not in cluster_of(state.cluster, a).members:
            return False
        T = tuple(float(v) for v in compose(true_T(a, b), WRONG_BY))
        incarnations = (state.cluster.incarnation_of(a) or 0, state.cluster.incarnation_of(b) or 0)
        self.planted = MergeEdge(a, b, T, PLANTED_EVIDENCE, self.t, {a, b}, incarnations)
        self.states[robot] = replace(state, cluster=add_edge(state.cluster, self.planted))
        return True

    @precondition(lambda self: self.planted is None)
    @rule(robot=ROBOT, ends=LINK)
    def plant_wrong_edge(self, robot, ends):
        event(f"planted during the run: {self.plant(robot, *ends)}")

    @invariant()
    def committed_edges_are_close_to_the_truth(self):
        planted = self.planted.edge_id if self.planted else None
        for r, state in self.states.items():
            for e in state.cluster.edges:
                if e.edge_id != planted:
                    error_m, error_rad = error_from_truth(e.a, e.b, e.T_a_b)
                    assert error_m < MAX_ERROR_M and error_rad < MAX_ERROR_RAD, (r, e)

    @invariant()
    def no_view_uses_the_wrong_edge(self):
        for r, state in self.states.items():
            cluster = cluster_of(state.cluster, r)
            assert self.planted is None or self.planted.edge_id not in cluster.edge_ids, r
            for member, T in transforms(state.cluster, r).items():
                error_m, error_rad = error_from_truth(cluster.frame, member, T)
                assert error_m < 2 * MAX_ERROR_M and error_rad < 2 * MAX_ERROR_RAD, (r, member)

    def teardown(self):
        super().teardown()
        if self.planted is None:  # plant it now, in any robot's cluster that joins two robots
            joined = [(r, m) for r in NAMES for m in cluster_of(self.states[r].cluster, r).members if m != r]
            if not joined or not self.plant(joined[0][0], joined[0][1], joined[0][0]):
                event("no cluster formed: nothing planted")
                return
            event("planted at the end")
            self.settle()
        self.no_view_uses_the_wrong_edge()
        for r, state in self.states.items():  # it spread, and every replica vetoes it
            assert self.planted in state.cluster.edges, r
            assert self.planted.edge_id in {ce.edge_id for ce in vetoed_edges(state.cluster)}, r


class BasicMeetingMachine(MeetingMachine):
    """The same in 'basic' mode: meetings on radio contact, a search of the whole space."""

    MODE = "basic"


SETTINGS = settings(
    max_examples=20,
    stateful_step_count=40,
    deadline=None,
    report_multiple_bugs=False,
    suppress_health_check=[HealthCheck.too_slow],
)
TestClusteredMeetings = MeetingMachine.TestCase
TestClusteredMeetings.settings = SETTINGS
TestBasicMeetings = BasicMeetingMachine.TestCase
TestBasicMeetings.settings = SETTINGS
TestWrongEdge = WrongEdgeMachine.TestCase
TestWrongEdge.settings = SETTINGS
