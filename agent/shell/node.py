"""One robot's process: the zenoh shell around the pure robot core (`agent.core.robot`).

It subscribes only to its own robot's sensor keys, answers each scan with a velocity
command tagged with the scan's tick (this is what ``--lockstep`` waits for), publishes its
status per scan and a map snapshot every ``--map-every`` sim seconds, answers map and
trajectory queries, and exits 0 on SIGTERM, SIGINT or a Stop message. Callbacks only store
bytes; the loop does the work. A peer's bad message is counted and logged, never fatal.

Merge jobs (a search can take seconds of wall time on a loaded machine) run on one worker
thread in real time, so the scan loop never waits for one and takes their results at its
next scans; in lockstep they run in the tick that asks for them, so a seed gives the same run.
"""

from __future__ import annotations

import argparse
import math
import os
import queue
import resource
import signal
import sys
import threading
import time
from collections import Counter, deque
from dataclasses import replace

import numpy as np
import zenoh

from agent.core.meeting.cluster import edges_digest, undoing_vetoes, vetoed_edges
from agent.core.meeting.coordinator import cluster_view, meeting_init, run_merge_job
from agent.core.meeting.radio_gate import RadioGate
from agent.core.meeting.signing import FleetKeys, unsigned_edges
from agent.core.robot import (
    agent_tick,
    robot_finished,
    robot_init,
    robot_map,
    robot_trajectory,
    take_job_results,
)
from agent.params import AgentParams
from agent.shell.death_plant import plant_for, plant_says, plant_sent
from agent.shell.peer_radio import PeerRadio
from agent.shell.world_link import WorldLink, follow_tick
from protocol import codec
from protocol.flags import Flag, add_flags, add_params_argument, with_flags
from protocol.fleet import identity_of
from protocol.keys import Keys
from protocol.lifetime import (
    Lifeline,
    ParentWatch,
    add_exit_with_parent_argument,
    dump_stacks_on_request,
    exit_with_parent_argv,
    incarnation_by_hand,
    parent_watch_of,
)
from protocol.messages import (
    MAX_STATE_REASON_CHARS,
    MAX_TRAJECTORY,
    AgentStatus,
    AnchorCorrection,
    LaserScan,
    LinkRow,
    MapSnapshot,
    MergeReport,
    PeerDetections,
    Stop,
    Trajectory,
    VelocityCommand,
)
from protocol.net import (
    add_endpoint_arguments,
    endpoint_argv,
    links_of,
    liveliness_change,
    open_session,
)
from protocol.params import load_sections
from protocol.run import RUN_FLAGS, RunParams, robot_seed
from protocol.schema import ProtocolError

AGENT_FLAGS = {
    f.name: f
    for f in (
        Flag(
            "--mode",
            "agent.meeting.mode",
            "map merging with peers: single (none), basic (Birk and Carpin: "
            "search the whole transform space at every exchange), clustered (the thesis: localize the peer "
            "first, search near the meeting point), global (radio contact, whole space by rotation "
            "hypotheses and correlation, judged on evidence)",
        ),
        Flag(
            "--alpha",
            "agent.meeting.clustered.alpha",
            "clustered mode: the merge gate's std is A grid cells around the meeting point",
            metavar="A",
        ),
        Flag(
            "--when-done",
            "agent.robot.explore.when_done",
            "what a robot does once no frontier is left that it can reach: return (to its start, then "
            "done), patrol (between its start and the farthest place it can reach) or stay",
        ),
        Flag(
            "--no-explore",
            "agent.robot.drive",
            "do not drive: SLAM and merging only, the robot is moved from outside (log replay)",
            const=False,
        ),
        Flag(
            "--no-peer-detector",
            "agent.node.peer_detector",
            "this robot has no peer detector: do not wait for a tick's peer detections",
            const=False,
        ),
    )
}
# the run's flags an agent takes, said as they concern an agent
RUN_FLAGS_OF_AGENT = (
    Flag("--seed", "run.seed", "the run's seed: robot rN draws from seed * 1000 + N", metavar="S"),
    RUN_FLAGS["--map-every"],
    Flag(
        "--fleet",
        "run.fleet",
        "the fleet directory (`clusterslam keys init`): link over mTLS with the certificate of "
        "this robot's --id and enforce the fleet's access control",
        metavar="DIR",
        also=(("run.secure", True),),
    ),
)
PACING_FLAGS = (
    Flag(
        "--speed",
        "run.speed",
        "the world runs X times real time: wait briefly for a tick's peer detections "
        "and radio frames (node.peer_wait_s), run merge jobs on a worker thread",
        metavar="X",
        also=(("run.lockstep", False),),
        show_default=False,
    ),
    Flag(
        "--lockstep",
        "run.lockstep",
        "the world runs in lockstep: wait for each tick's peer detections and "
        "radio frames as long as it takes (node.lockstep_wait_s), so a seed gives the same run",
        const=True,
    ),
)


class Inbox:
    """Filled by zenoh callbacks (they only copy bytes), drained by the loop: the latest
    payload per kind, except the queued kinds, kept as (key, payload) in arrival order (the
    loop files them by tick), at most ``max_bytes`` of them. A payload larger than the codec
    decodes, or one the queue has no room for, is dropped and counted (``take_drops``)."""

    QUEUED = ("peers", "links", "radio")

    def __init__(self, max_bytes: int):
        self._cond = threading.Condition()
        self._latest: dict[str, bytes] = {}
        self._queued: dict[str, list] = {k: [] for k in self.QUEUED}
        self._max_bytes = max_bytes
        self._queued_bytes = 0
        self._drops: Counter = Counter()  # why -> payloads dropped

    def callback(self, kind: str):
        def on_sample(sample):
            payload = sample.payload.to_bytes()
            with self._cond:
                if len(payload) > codec.MAX_PAYLOAD_BYTES:
                    self._drops[
                        f"{kind} payload of {len(payload)} bytes, more than {codec.MAX_PAYLOAD_BYTES}"
                    ] += 1
                elif kind not in self._queued:
                    self._latest[kind] = payload
                elif self._queued_bytes + len(payload) > self._max_bytes:
                    self._drops[f"{kind} payload: the inbox holds {self._max_bytes} bytes already"] += 1
                else:
                    self._queued[kind].append((str(sample.key_expr), payload))
                    self._queued_bytes += len(payload)
                self._cond.notify_all()

        return on_sample

    def take_drops(self) -> Counter:
        """The payloads dropped since the last call, by why."""
        with self._cond:
            drops, self._drops = self._drops, Counter()
            return drops

    def wait(self, timeout: float) -> tuple[dict[str, bytes], dict[str, list]]:
        """(latest payload per kind, queued (key, payload) per kind) once anything is there."""
        with self._cond:
            if not self._latest and not any(self._queued.values()):
                self._cond.wait(timeout)
            latest, self._latest = self._latest, {}
            return latest, self._take_queued()

    def wait_queued(self, timeout: float) -> dict[str, list]:
        """Only the queued kinds, leaving the latest payloads for the next ``wait``."""
        with self._cond:
            if not any(self._queued.values()):
                self._cond.wait(timeout)
            return self._take_queued()

    def _take_queued(self) -> dict[str, list]:
        out = {k: q for k, q in self._queued.items() if q}
        self._queued = {k: [] for k in self.QUEUED}
        self._queued_bytes = 0
        return out


class JobWorker:
    """Runs merge jobs (pure: they share only arrays nobody mutates) with ``run(job) ->
    JobResult`` on one daemon thread, in the order given; ``take`` hands over the finished
    ones. A job that raises is re-raised by ``take``, as it would be had the loop run it."""

    def __init__(self, run, close_wait_s: float):
        self._run = run
        self._close_wait_s = close_wait_s
        self._todo: queue.SimpleQueue = queue.SimpleQueue()
        self._done: deque = deque()  # (job, result or exception); deque ends are thread-safe
        self._thread = threading.Thread(target=self._loop, name="merge-jobs", daemon=True)
        self._thread.start()

    def submit(self, jobs) -> None:
        for job in jobs:
            self._todo.put(job)

    def take(self) -> list:
        out = []
        while self._done:
            job, result = self._done.popleft()
            if isinstance(result, BaseException):
                raise result
            out.append((job, result))
        return out

    def close(self) -> None:
        self._todo.put(None)
        self._thread.join(self._close_wait_s)

    def _loop(self) -> None:
        while (job := self._todo.get()) is not None:
            try:
                result = self._run(job)
            except BaseException as e:  # handed to the loop, which raises it
                result = e
            self._done.append((job, result))


class AgentNode:
    """Robot ``robot``'s shell in run ``run`` (its params: seed, pacing, snapshot interval),
    with the agent params ``params``."""

    def __init__(
        self,
        robot: str,
        keys: Keys,
        session,
        params: AgentParams,
        run: RunParams,
        log=sys.stderr,
        parent: ParentWatch | None = None,
        incarnation: int | None = None,
        fleet_keys: FleetKeys | None = None,
    ):
        self.robot, self.keys, self.session, self.log = robot, keys, session, log
        self.parent = parent  # stop when the process that started this one is gone
        self.params = params
        self.node_params = params.node
        self.state = robot_init()
        self.map_every_s = run.map_every_s
        self.tick_wait_s = params.node.lockstep_wait_s if run.lockstep else params.node.peer_wait_s
        # only the kernel (or the network) drops radio frames: every frame that arrives is heard,
        # and a frame the world counted may never come; without a world's link table (real
        # robots: passthrough) a tick waits for no link row either
        self.hears_every_frame = run.radio in ("kernel", "passthrough") or params.radio.passthrough
        self.awaits_link_rows = run.radio != "passthrough" and not params.radio.passthrough
        self.inbox = Inbox(params.node.inbox_bytes)
        self.stopping = False
        self.last_seq: int | None = None
        self.last_cmd: bytes | None = None
        self.last_map_stamp: float | None = None
        self.last_map_seq = -1  # the tick of the latest map snapshot
        self.dropped = 0
        self.bad = 0
        self.world_link = WorldLink()  # the world's epoch and the last tick taken
        self.detections: dict[tuple, PeerDetections] = {}  # by (epoch, tick), the most recent
        self.link_rows: dict[tuple, LinkRow] = {}  # by (epoch, tick), the most recent
        self.seed = robot_seed(run.seed, robot)
        mode = params.meeting.mode
        self.meeting_params = params.meeting
        self.incarnation = incarnation_by_hand() if incarnation is None else incarnation
        self.meeting = meeting_init(robot, self.meeting_params, self.incarnation, fleet_keys)
        self.signature_rejections_logged = 0
        self._audited = (None, 0)  # (the edges last audited, how many of them are unsigned)
        self.death_plant = plant_for(params.node.death_plant, robot, self.incarnation)
        self.job_cpu_ms: dict[int, float] = {}  # by job id, until its result is taken
        self._solved_for = None  # (state, that state with its waiting loops solved), see _solved
        single = mode == "single"
        self.jobs = None if run.lockstep or single else JobWorker(self._run_job, params.node.job_close_wait_s)
        s = session
        self._subs = [
            s.declare_subscriber(keys.scan(robot), self.inbox.callback("scan")),
            s.declare_subscriber(keys.peers(robot), self.inbox.callback("peers")),
            s.declare_subscriber(keys.stop, self.inbox.callback("stop")),
        ]
        if mode != "single":  # link rows serve the radio only (a robot alone has none)
            self._subs.append(s.declare_subscriber(keys.links(robot), self.inbox.callback("links")))
        self._queries = [
            s.declare_queryable(keys.map(robot), zenoh.handlers.FifoChannel(16)),
            s.declare_queryable(keys.trajectory(robot), zenoh.handlers.FifoChannel(16)),
        ]
        self._cmd_pub = s.declare_publisher(keys.cmd(robot), congestion_control=zenoh.CongestionControl.BLOCK)
        self._status_pub = s.declare_publisher(keys.status(robot))
        self._map_pub = s.declare_publisher(keys.map(robot), congestion_control=zenoh.CongestionControl.BLOCK)
        self._merge_pub = s.declare_publisher(
            keys.merges(robot), congestion_control=zenoh.CongestionControl.BLOCK
        )
        self.radio = (
            None
            if mode == "single"
            else PeerRadio(
                robot,
                keys,
                s,
                self.inbox,
                RadioGate(
                    replace(params.radio, passthrough=True) if self.hears_every_frame else params.radio
                ),
                np.random.default_rng([self.seed, 1]),
                params.node,
                log=log,
            )
        )
        self.lifelines = {n: Lifeline(n, params.node.world_lost_exit_s) for n in ("world", "observer")}
        for name in self.lifelines:
            self._subs.append(
                s.liveliness().declare_subscriber(keys.alive(name), self._on_alive, history=True)
            )
        # Declared last: whoever sees this token can rely on the subscriptions above.
        self._token = s.liveliness().declare_token(keys.alive(robot))

    def _decode(self, payload: bytes, cls):
        try:
            return codec.decode(payload, cls)
        except ProtocolError as e:
            self._count_bad(f"{cls.__name__}: {e}")
            return None

    def _count_bad(self, what: str, n: int = 1) -> None:
        before, self.bad = self.bad, self.bad + n
        if before < 5 or before // 100 < self.bad // 100:
            print(f"agent {self.robot}: dropped bad message #{self.bad}: {what}", file=self.log)

    def _log_signature_rejections(self) -> None:
        rejected = self.meeting.signature_rejections
        if rejected > self.signature_rejections_logged and (
            rejected <= 5 or rejected // 100 > self.signature_rejections_logged // 100
        ):
            print(
                f"agent {self.robot}: dropped {rejected} badly signed edges and vetoes so far, the latest "
                f"{self.meeting.last_signature_rejection}",
                file=self.log,
            )
        self.signature_rejections_logged = rejected

    def _on_alive(self, sample) -> None:
        name, present = liveliness_change(sample)
        if name in self.lifelines:
            self.lifelines[name].on_change(present, time.monotonic())

    def _abandoned(self) -> str | None:
        """Why this agent has nobody left to run for, or None: the process that started it
        died, or the world is lost while no orchestrator is there to decide."""
        if self.parent is not None and self.parent.gone():
            return "the process that started it is gone"
        world = self.lifelines["world"]
        if world.lost(time.monotonic()) and not self.lifelines["observer"].present:
            return f"the world has been gone {world.limit_s:g} s"
        return None

    def run(self, max_wall_s: float = math.inf) -> None:
        deadline = time.monotonic() + max_wall_s
        while not self.stopping and time.monotonic() < deadline:
            if (why := self._abandoned()) is not None:
                print(f"agent {self.robot}: {why}; stopping", file=self.log)
                break
            got, queued = self.inbox.wait(0.05)
            self._answer_queries()
            self._file(queued)
            if "stop" in got and self._decode(got["stop"], Stop) is not None:
                break
            if "scan" in got:
                scan = self._decode(got["scan"], LaserScan)
                if scan is not None and scan.robot == self.robot:
                    self._on_scan(scan)
        self._answer_queries()

    def _file(self, queued: dict[str, list]) -> None:
        """File queued peer detections and link rows by tick, radio frames in the radio."""
        for kind, cls, store in (
            ("peers", PeerDetections, self.detections),
            ("links", LinkRow, self.link_rows),
        ):
            for _, payload in queued.get(kind, ()):
                m = self._decode(payload, cls)
                if m is None or m.robot != self.robot or m.epoch in self.world_link.retired:
                    continue
                if self._far_ahead(m.epoch, m.seq):
                    ahead = self.node_params.future_ticks
                    self._count_bad(
                        f"{cls.__name__} of tick {m.seq}, more than {ahead} after {self.last_seq}"
                    )
                    continue
                store[(m.epoch, m.seq)] = m
            while len(store) > self.node_params.kept_ticks:  # the oldest filed go first
                del store[next(iter(store))]
        if self.radio is not None and "radio" in queued:
            self.radio.file(queued["radio"])
        for why, n in self.inbox.take_drops().items():
            self._count_bad(f"{n} x {why}", n)

    def _far_ahead(self, epoch: int, seq: int) -> bool:
        """Whether tick ``seq`` of world ``epoch`` is beyond the ticks kept for
        (``future_ticks`` after the last one taken; a new world's ticks are not)."""
        link = self.world_link
        return epoch == link.epoch and seq > link.last_seq + self.node_params.future_ticks

    def _tick_ready(self, epoch: int, seq: int, first: bool) -> bool:
        """Whether tick ``seq`` is all here. On the ``first`` tick this process takes, the
        radio frames the link row counts were sent before it listened: none is awaited (nor
        taken: ``PeerRadio.drop_sent_before``)."""
        key = (epoch, seq)
        if self.node_params.peer_detector and key not in self.detections:
            return False
        if self.radio is not None and self.awaits_link_rows:
            if key not in self.link_rows:
                return False
            return first or self.hears_every_frame or self.radio.missing(self.link_rows[key]) == 0
        return True

    def _await_tick(self, epoch: int, seq: int, first: bool) -> None:
        """Wait (at most ``tick_wait_s``) for the rest of tick ``seq``: its peer detections,
        its link row and the radio frames that row says were sent to us; the world sends them
        before the scan, but callback threads may still be delivering them."""
        deadline = time.monotonic() + self.tick_wait_s
        while not self._tick_ready(epoch, seq, first) and not self.stopping:
            left = deadline - time.monotonic()
            if left <= 0:
                if self.tick_wait_s > self.node_params.peer_wait_s:
                    print(
                        f"agent {self.robot}: tick {seq} still incomplete after {self.tick_wait_s:g} s; "
                        "going on without the rest (this run may not repeat)",
                        file=self.log,
                    )
                return
            self._file(self.inbox.wait_queued(left))

    def _on_scan(self, scan: LaserScan) -> None:
        tick = follow_tick(
            self.world_link, scan.epoch, scan.seq, scan.stamp, scan.odom, self.node_params.seq_window_ticks
        )
        if tick.kind == "repeat" and self.last_cmd is not None:
            self._cmd_pub.put(self.last_cmd)  # a lockstep re-publish: answer again
        if tick.kind == "beyond":
            window = self.node_params.seq_window_ticks
            self._count_bad(f"scan of tick {scan.seq}, more than {window} ticks after {self.last_seq}")
        if tick.kind != "take":
            return
        if self.death_plant.armed:
            print(f"agent {self.robot}: {plant_says(self.death_plant)}", file=self.log)
            self.log.flush()
            os.kill(os.getpid(), signal.SIGKILL)  # agent.node.death_plant: chaos testing only
        if tick.new_world:
            print(
                f"agent {self.robot}: a new world (epoch {scan.epoch:x}) from tick {scan.seq}; "
                "carrying odometry and clock over",
                file=self.log,
            )
            self.last_cmd = None
        self.dropped += tick.skipped
        self.world_link = tick.link
        first = self.last_seq is None
        self.last_seq = scan.seq
        if tick.odom != scan.odom or tick.stamp_s != scan.stamp:
            scan = replace(scan, odom=tick.odom, stamp=tick.stamp_s)
        epoch = self.world_link.epoch
        self._await_tick(epoch, scan.seq, first)
        seen = self.detections.get((epoch, scan.seq))
        detections = seen.sightings if seen is not None else ()
        heard = []
        if self.radio is not None:
            self.radio.begin_tick(epoch, scan.seq, self.world_link.retired)
            if first:
                self.radio.drop_sent_before(scan.seq)
            heard = self.radio.take(self.link_rows.get((epoch, scan.seq)), scan.stamp)
        rejected = self.meeting.bad_messages
        self.state, self.meeting, v, w, outgoing, jobs, events = agent_tick(
            self.state, self.meeting, scan, detections, heard, self.params.robot, self.meeting_params
        )
        if self.jobs is None:
            done = [(job, self._run_job(job)) for job in jobs]
        else:
            self.jobs.submit(jobs)
            done = self.jobs.take()
        self.meeting, more, job_events = take_job_results(self.meeting, done, scan.stamp, self.meeting_params)
        if self.meeting.bad_messages > rejected:
            self._count_bad(f"meeting: {self.meeting.last_bad}", self.meeting.bad_messages - rejected)
        self._log_signature_rejections()
        cpu_ms = {job.job_id: self.job_cpu_ms.pop(job.job_id, 0.0) for job, _ in done}
        for msg in (*outgoing, *more):
            if self.death_plant.armed:
                break  # agent.node.death_plant: what is left never leaves a process that dies
            self.radio.send(msg)
            self.death_plant = plant_sent(self.death_plant, msg)
        for e, job in [(e, None) for e in events] + job_events:
            self._report(e, cpu_ms[job.job_id] if job is not None else 0.0)
        sent, broadcasts = self.radio.sent_counts() if self.radio is not None else ((), 0)
        self.last_cmd = codec.encode(VelocityCommand(self.robot, scan.seq, v, w, sent, broadcasts, epoch))
        # the map and the status go before the answer: an orchestrator holding the world at
        # this tick has them (the status names the map) once the world has every answer
        if self._snapshot_due(scan.stamp):
            self.last_map_stamp, self.last_map_seq = scan.stamp, scan.seq
            self._map_pub.put(codec.encode(self._snapshot(scan.seq, scan.stamp)))
        self._status_pub.put(codec.encode(self._status(scan)))
        self._cmd_pub.put(self.last_cmd)

    def _run_job(self, job):
        """One merge job, its CPU time (of the thread running it) kept for its report."""
        c0 = time.thread_time()
        result = run_merge_job(job, self.meeting_params, np.random.default_rng([self.seed, 2, job.job_id]))
        self.job_cpu_ms[job.job_id] = 1e3 * (time.thread_time() - c0)
        return result

    def _snapshot_due(self, stamp: float) -> bool:
        """A snapshot at the first scan of every interval of ``map_every_s`` s of the source's
        clock, the interval stretched for maps above ``snapshot_cells`` (a campus-sized grid
        would otherwise cost more than its SLAM)."""
        if self.last_map_stamp is None:
            return True
        rows, cols = self.state.slam.map_geometry.shape
        interval = self.map_every_s * max(1.0, rows * cols / self.node_params.snapshot_cells)
        return stamp // interval > self.last_map_stamp // interval

    def _report(self, e, cpu_ms: float) -> None:
        T = tuple(float(x) for x in e.T_a_b) if e.T_a_b is not None else (0.0, 0.0, 0.0)
        self._merge_pub.put(
            codec.encode(
                MergeReport(self.robot, e.stamp, e.kind, e.peer, T, float(e.omega), e.reason[:256], cpu_ms)
            )
        )

    def _status(self, scan: LaserScan) -> AgentStatus:
        st = self.state
        rows, cols = st.slam.map_geometry.shape
        pose = tuple(float(x) for x in st.slam.pose)
        members, frame, T, digest = cluster_view(self.meeting, self.robot)
        r = self.radio
        return AgentStatus(
            robot=self.robot,
            seq=scan.seq,
            stamp=scan.stamp,
            state=st.explorer_status,
            state_reason=st.explorer.reason[:MAX_STATE_REASON_CHARS],
            pose=pose,
            odom_pose=tuple(scan.odom),
            map_rows=rows,
            map_cols=cols,
            scans_processed=st.scans_processed,
            scans_dropped=self.dropped,
            bad_messages=self.bad + (r.bad_frames if r else 0),
            cpu_s=time.process_time(),
            max_rss_mb=resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0,
            pid=os.getpid(),
            cluster_frame=frame,
            cluster_members=tuple(members),
            T_frame_robot=tuple(float(x) for x in T),
            cluster_digest=digest,
            radio_bytes_sent=r.bytes_sent if r else 0,
            radio_bytes_received=r.bytes_received if r else 0,
            radio_frames_lost=r.frames_lost if r else 0,
            map_seq=self.last_map_seq,
            vetoed_edges=len(vetoed_edges(self.meeting.cluster)) + len(undoing_vetoes(self.meeting.cluster)),
            edges_digest=edges_digest(self.meeting.cluster),
            rechecks=self.meeting.rechecks.done,
            signature_rejections=self.meeting.signature_rejections,
            unsigned_edges=self._unsigned_edges(),
            anchor_corrections=tuple(
                AnchorCorrection(edge_id, D) for edge_id, D in self.meeting.rechecks.corrections.items()
            ),
        )

    def _unsigned_edges(self) -> int:
        """The edges of my state lacking their ends' valid signatures (in a fleet), counted
        again only when the edges change."""
        keys, edges = self.meeting.fleet_keys, self.meeting.cluster.edges
        if keys is None:
            return 0
        if self._audited[0] is not edges:
            self._audited = (edges, unsigned_edges(edges, keys))
        return self._audited[1]

    def _snapshot(self, seq: int, stamp: float, state=None) -> MapSnapshot:
        """My map at tick ``seq`` (of ``state``, by default my current one)."""
        occupancy, g = robot_map(self.state if state is None else state)
        members = cluster_view(self.meeting, self.robot)[0]
        return MapSnapshot(
            self.robot, seq, stamp, g.resolution, (g.origin_x, g.origin_y), occupancy, tuple(members)
        )

    def _solved(self):
        """My state with the loops still waiting solved, on a copy: a query never changes the
        state. The copy is kept while the state is the same, so a map query after the
        trajectory query (the end of a run asks in this order) is drawn at the same solution."""
        if self._solved_for is None or self._solved_for[0] is not self.state:
            self._solved_for = (self.state, robot_finished(self.state, self.params.robot))
        return self._solved_for[1]

    def _queried_map(self) -> MapSnapshot:
        """My map, at the solution of the last trajectory query if my state is still the same."""
        solved = self._solved_for[1] if self._solved_for and self._solved_for[0] is self.state else None
        return self._snapshot(self.last_seq or 0, self.state.last_stamp, solved)

    def _trajectory(self) -> Trajectory:
        seqs, stamps, poses = (a[-MAX_TRAJECTORY:] for a in robot_trajectory(self._solved()))
        return Trajectory(self.robot, seqs, stamps, poses)

    def _answer_queries(self) -> None:
        answers = (
            (self.keys.map(self.robot), self._queried_map),
            (self.keys.trajectory(self.robot), self._trajectory),
        )
        for queries, (key, answer) in zip(self._queries, answers, strict=True):
            while (q := queries.try_recv()) is not None:
                with q:
                    q.reply(key, codec.encode(answer()))

    def close(self) -> None:
        if self.jobs is not None:
            self.jobs.close()
        self._token.undeclare()
        for s in self._subs:
            s.undeclare()
        for q in self._queries:
            q.undeclare()
        if self.radio is not None:
            self.radio.close()


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--id", required=True, help="robot id (letters, digits, _ or -), e.g. r1")
    p.add_argument("--run", required=True, help="run id: the key prefix shared with the world")
    add_endpoint_arguments(p)
    add_exit_with_parent_argument(p)
    p.add_argument(
        "--incarnation",
        type=_incarnation,
        metavar="N",
        help="this start's incarnation (later starts larger; default: the wall-clock second and "
        "random bits); the orchestrator numbers its starts",
    )
    add_params_argument(p)
    roots = default_sections()
    add_flags(p, AGENT_FLAGS.values(), roots)
    add_flags(p, RUN_FLAGS_OF_AGENT, roots)
    add_flags(p.add_mutually_exclusive_group(), PACING_FLAGS, roots)


def default_sections() -> dict:
    """The agent's sections of a params file, at their defaults."""
    return {"run": RunParams(), "agent": AgentParams()}


def _incarnation(text: str) -> int:
    try:
        value = int(text, 0)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
    if not 0 <= value < 2**62:
        raise argparse.ArgumentTypeError(f"must be in [0, 2^62), got {value}")
    return value


def agent_argv(
    robot: str, run_id: str, connect: list[str], params_file, incarnation: int, listen: list[str] = ()
) -> list[str]:
    """The command line of agent ``robot`` in run ``run_id`` whose params are in ``params_file``,
    started as ``incarnation`` (listening on ``listen``, else where the OS chooses); it stops
    when the process that starts it dies."""
    return [
        "--id",
        robot,
        "--run",
        run_id,
        *endpoint_argv(listen, connect),
        "--params",
        str(params_file),
        "--incarnation",
        str(incarnation),
        *exit_with_parent_argv(),
    ]


def run(args) -> int:
    dump_stacks_on_request()
    try:
        keys = Keys(args.run)
        keys.scan(args.id)  # validates the robot id
        sections = default_sections()
        if args.params is not None:
            sections = load_sections(args.params, sections)
        sections = with_flags(sections, args, (*AGENT_FLAGS.values(), *RUN_FLAGS_OF_AGENT, *PACING_FLAGS))
        identity = identity_of(sections["run"], args.id)
        fleet_keys = (
            None if identity is None else FleetKeys(args.id, identity.signing_key, identity.signing_keys)
        )
        session = open_session(params=sections["run"].session(), identity=identity, links=links_of(args))
    except ValueError as e:  # ParamsError too
        print(f"clusterslam agent: error: {e}", file=sys.stderr)
        return 2
    node = None
    try:
        parent = parent_watch_of(args)
        node = AgentNode(
            args.id,
            keys,
            session,
            sections["agent"],
            sections["run"],
            parent=parent,
            incarnation=args.incarnation,
            fleet_keys=fleet_keys,
        )

        def on_signal(signum, frame):
            node.stopping = True

        signal.signal(signal.SIGTERM, on_signal)
        signal.signal(signal.SIGINT, on_signal)
        print(
            f"agent {args.id}: ready (pid {os.getpid()}, incarnation {node.incarnation:x})", file=sys.stderr
        )
        node.run()
        print(f"agent {args.id}: stopped after {node.state.scans_processed} scans", file=sys.stderr)
        return 0
    finally:
        if node is not None:
            node.close()
        session.close()


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python3 -m agent.shell.node", description=__doc__)
    add_arguments(p)
    return run(p.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
