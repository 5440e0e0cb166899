"""An in-process fleet without zenoh, for tests and benchmarks: a ``World``, per robot the
robot core (``agent.core.robot``) and a meeting coordinator (``agent.core.meeting.coordinator``), and a
simulated radio.

Per tick: the world steps with the last commands; every robot takes its scan (SLAM and
exploration, on the fused map once it is in a cluster, avoiding its members' goals), then
its meeting step with the peer messages delivered this tick, then runs the step's merge jobs
at once (synchronously) and feeds their results back. A peer message sent during tick k is
encoded (``protocol.codec``), and at tick k + 1 delivered to its addressee (a Beacon to
every other robot) if the receiver's radio gate (``RadioGate.admits`` with its LinkRow of
tick k + 1) passes it, then an extra per-packet loss, and no forced cut of that direction
is active. Deterministic for a seed: the world, the radio and every job draw from
generators derived from it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from agent.core.meeting.coordinator import MeetingParams, cluster_view, meeting_init, run_merge_job
from agent.core.meeting.radio_gate import RadioGate
from agent.core.robot import RobotParams, agent_tick, finish_jobs, robot_init
from protocol import codec
from protocol.params import Params, fraction, nested
from protocol.peer import Beacon
from protocol.se2 import compose, inverse
from worldsim.floorplan import FloorPlan
from worldsim.params import WorldParams
from worldsim.world import World


@dataclass(frozen=True)
class FleetSimParams(Params):
    meeting: MeetingParams = nested(MeetingParams)  # every robot's meeting coordinator
    robot: RobotParams = nested(RobotParams)  # every robot's SLAM and exploration
    world: WorldParams = nested(WorldParams)
    extra_loss: float = fraction(0.0)  # loss probability per peer message after the radio gate


class FleetSim:
    """The fleet of ``robot_ids`` in ``plan`` (robot i starts at the plan's start i).
    ``events`` collects (robot, MergeEvent) in order; ``radio_bytes`` the encoded bytes each
    robot sent; ``job_runner(job, params, rng)`` runs merge jobs (a bench may time it)."""

    def __init__(
        self, plan: FloorPlan, robot_ids, params: FleetSimParams, seed: int, job_runner=run_merge_job
    ):
        self.params, self.seed, self.job_runner = params, seed, job_runner
        self.world = World(plan, robot_ids, params.world, np.random.default_rng([seed, 0]))
        self.ids = self.world.robot_ids
        self.radio_rng = np.random.default_rng([seed, 1])
        self.gate = RadioGate()
        self.robots = {r: robot_init() for r in self.ids}
        self.meetings = {r: meeting_init(r, params.meeting, 1000 * i) for i, r in enumerate(self.ids)}
        self.commands = {r: (0.0, 0.0) for r in self.ids}
        self.events: list = []
        self.radio_bytes = {r: 0 for r in self.ids}
        self.delivered = 0
        self.dropped = 0
        self.hold = False  # True: every robot stands still (its map stops changing)
        self.truth = None  # the latest TruthFrame
        self._cuts: dict = {}  # (sender, receiver) -> sim s until which it is cut
        self._pending: list = []  # (sender, addressee or None, encoded message)

    @property
    def t(self) -> float:
        return self.world.sim_time

    def cut(self, sender: str, receiver: str, until_s: float) -> None:
        """Drop every packet from ``sender`` to ``receiver`` until sim time ``until_s``."""
        self._cuts[(sender, receiver)] = until_s

    def true_T(self, a: str, b: str) -> np.ndarray:
        """The true T_a_b between robots a's and b's map frames (their odometry frames):
        inverse(odom_origin_a) * odom_origin_b."""
        origins = dict(zip(self.truth.robots, self.truth.odom_origins, strict=True))
        return compose(inverse(origins[a]), origins[b])

    def view(self, robot: str):
        """``cluster_view`` of ``robot``'s own state."""
        return cluster_view(self.meetings[robot], robot)

    def _inboxes(self, links: dict, t: float) -> dict:
        inbox = {r: [] for r in self.ids}
        extra = self.params.extra_loss
        for sender, addressee, payload in self._pending:
            for receiver in [addressee] if addressee is not None else self.ids:
                if receiver == sender or receiver not in inbox:
                    continue
                heard = self.gate.admits(links.get(receiver), sender, t, self.radio_rng)
                heard = heard and (extra == 0.0 or self.radio_rng.random() >= extra)
                if heard and t >= self._cuts.get((sender, receiver), -1.0):
                    inbox[receiver].append(codec.decode(payload))
                    self.delivered += 1
                else:
                    self.dropped += 1
        self._pending = []
        return inbox

    def _send(self, sender: str, messages) -> None:
        for msg in messages:
            payload = codec.encode(msg)
            self.radio_bytes[sender] += len(payload)
            self._pending.append((sender, None if isinstance(msg, Beacon) else msg.addressee, payload))

    def step(self) -> None:
        """One world tick for the whole fleet."""
        world_tick = self.world.step({r: (0.0, 0.0) if self.hold else c for r, c in self.commands.items()})
        t = world_tick.stamp
        inbox = self._inboxes(world_tick.links, t)
        meeting_params = self.params.meeting
        for i, rid in enumerate(self.ids):
            tick = agent_tick(
                self.robots[rid],
                self.meetings[rid],
                world_tick.scans[rid],
                world_tick.peers[rid].sightings,
                inbox[rid],
                self.params.robot,
                meeting_params,
            )
            self._send(rid, tick.outgoing)
            self.events.extend((rid, e) for e in tick.events)
            done = finish_jobs(
                tick.meeting,
                tick.jobs,
                t,
                meeting_params,
                lambda job, i=i: self.job_runner(
                    job, meeting_params, np.random.default_rng([self.seed, 2, i, job.job_id])
                ),
            )
            self._send(rid, done.outgoing)
            self.events.extend((rid, e) for e, _ in done.events)
            self.robots[rid], self.meetings[rid] = tick.robot, done.meeting
            self.commands[rid] = (tick.v_mps, tick.w_radps)
        self.truth = world_tick.truth

    def run(self, ticks: int, until=None) -> int:
        """Step at most ``ticks`` times, stopping early once ``until(self)`` is true (checked
        after every tick). Returns the ticks stepped."""
        for k in range(ticks):
            self.step()
            if until is not None and until(self):
                return k + 1
        return ticks
