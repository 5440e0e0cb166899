"""The orchestrator's zenoh side: it listens to truth, statuses, maps and liveliness.

Callbacks only decode small messages and store them under a lock; map snapshots are kept
as raw bytes (latest per robot) and decoded by the caller's loop. What happens to the
processes goes into ``events`` at the sim time of the latest truth frame: a liveliness
token that goes (``lost``) and comes back (``back``), an agent the lockstep world goes on
without (``silent``) and one answering again (``answering``), and each change of a robot's
explorer state or its reason (``explorer``, at the status's sim time: ``done: no frontier
left; back at the start``); the run adds deaths and restarts. A lockstep world that holds
at snapshot intervals sends a Hold; ``wake`` is set on it (and on every status while one is
pending) and ``release`` lets the world go on.

A ``tap`` (``--record``'s recorder) is handed every truth frame and status as decoded, every
scan and odometry message as its raw bytes (the observer subscribes to the world's sensor
keys only for a tap) and every map snapshot as (its key's robot, its bytes); it must return
at once.
"""

from __future__ import annotations

import sys
import threading
from dataclasses import replace

import zenoh

from protocol import codec
from protocol.fleet import Identity
from protocol.keys import Keys
from protocol.messages import (
    AgentStatus,
    Control,
    ControlReply,
    Hold,
    LinkFault,
    LinkRow,
    MapSnapshot,
    MergeReport,
    Release,
    Restart,
    Spawn,
    Trajectory,
    TruthFrame,
)
from protocol.net import DEFAULT_LISTEN, liveliness_change, locators, open_session
from protocol.run import SessionParams
from protocol.schema import ProtocolError


class Observer:
    """Opens the run's hub session (it listens; every child connects to it; with an
    ``identity``, the orchestrator's, over mTLS with the fleet's access control; a client of
    a router, ``session_params.mode``, listens on nothing and links to its ``connect``).
    Without ``commands`` it only listens (``clusterslam view`` beside a running fleet): no
    releases, no world commands, no answers to ``clusterslam ctl``."""

    def __init__(
        self,
        keys: Keys,
        listen=DEFAULT_LISTEN,
        connect=(),
        contact_max_loss: float = 0.5,
        session_params: SessionParams = SessionParams(),
        announce: bool = True,
        identity: Identity | None = None,
        robots=None,
        tap=None,
        commands: bool = True,
    ):
        self.keys = keys
        # the robots of the run (None: any): a status or merge report of another is a bad
        # message, whoever put it (a fleet's roster may hold robots that are no part of the run)
        self.robots = None if robots is None else set(robots)
        self.tap = tap  # tap(kind, message or payload bytes), on the zenoh callback threads
        self.contact_max_loss = contact_max_loss
        self.contact: dict[tuple[str, str], float] = {}  # robot pair -> last sim s in radio contact
        self.contact_seqs: dict[tuple[str, str], set[int]] = {}  # robot pair -> the ticks in contact
        self.link_loss: dict[tuple[str, str], float] = {}  # (receiver, sender) -> the latest row's loss
        self.links: dict[str, LinkRow] = {}  # robot -> its latest link row
        self.lock = threading.Lock()
        self.truth: dict[int, TruthFrame] = {}
        self.status: dict[str, dict[int, AgentStatus]] = {}
        self.latest_status: dict[str, AgentStatus] = {}
        self.map_bytes: list[tuple[str, bytes]] = []  # (robot, payload) in arrival order
        self.merges: list[MergeReport] = []
        self.alive: set[str] = set()
        self.seen: set[str] = set()  # every name whose token has appeared
        self.events: list[dict] = []
        self.recording = True  # off once the run stops its processes
        self.sim_s = 0.0  # the latest truth frame's stamp
        self.world_epoch = 0  # the epoch of the world heard last (its truth or its hold)
        self.unanswered: tuple = ()
        # robot -> its process starts seen in statuses: (pid, seq, stamp, pose) of the first status
        self.starts: dict[str, list[tuple[int, int, float, tuple]]] = {}
        self.hold: Hold | None = None  # the world's latest Hold not yet released
        self.hold_epoch, self.released = 0, -1  # the holding world's epoch, its highest released tick
        self.wake = threading.Event()
        self.bad_messages = 0
        self.session = open_session(listen=listen, connect=connect, params=session_params, identity=identity)
        self.endpoint = (locators(self.session) or list(connect))[0]  # where the run links
        s = self.session
        self._subs = [
            s.declare_subscriber(keys.truth, self._on_truth),
            s.declare_subscriber(keys.all_status, self._on_status),
            s.declare_subscriber(keys.all_maps, self._on_map),
            s.declare_subscriber(keys.all_merges, self._on_merge),
            s.declare_subscriber(keys.hold, self._on_hold),
            s.declare_subscriber(keys.all_links, self._on_links),
            s.liveliness().declare_subscriber(keys.all_alive, self._on_alive, history=True),
        ]
        if tap is not None:
            self._subs += [
                s.declare_subscriber(keys.all_scans, lambda sample: tap("scan", sample.payload.to_bytes())),
                s.declare_subscriber(keys.all_odoms, lambda sample: tap("odom", sample.payload.to_bytes())),
            ]
        self.commands_sent = 0  # world commands (LinkFault, Spawn), numbered from 1
        self._release_pub, self._command_pubs, self._control = None, {}, None
        if commands:  # the run's own observer: it releases holds, commands the world, answers ctl
            self._release_pub = s.declare_publisher(keys.release)
            self._command_pubs = {
                LinkFault: s.declare_publisher(keys.link_faults),
                Spawn: s.declare_publisher(keys.spawns),
                Restart: s.declare_publisher(keys.restarts),
            }
            self._control = s.declare_queryable(keys.control, zenoh.handlers.FifoChannel(16))
        self._token = None
        if announce:
            self.announce()

    def announce(self) -> None:
        """Declare the observer's liveliness token: a world started with ``--await-observer``
        begins once it sees it (a ``--netns`` run announces once its robot links are up)."""
        if self._token is None:
            self._token = self.session.liveliness().declare_token(self.keys.alive("observer"))

    def _decode(self, sample, cls):
        try:
            return codec.decode(sample.payload.to_bytes(), cls)
        except ProtocolError as e:
            self._count_bad(cls, str(sample.key_expr), str(e))
            return None

    def admit(self, robot: str) -> None:
        """Take the statuses and merge reports of ``robot`` too (a robot spawned into the run)."""
        with self.lock:
            if self.robots is not None:
                self.robots.add(robot)

    def _decode_named(self, sample, cls):
        """A status or merge report, decoded, if it names the robot of its key (in a secure
        run, the key is the publisher's: zenoh's access control lets robot X put only on
        ``robot/X/...``) and that robot is one of the run's; else counted as a bad message."""
        m = self._decode(sample, cls)
        key = str(sample.key_expr)
        if m is not None and m.robot != Keys.robot_of(key):
            self._count_bad(cls, key, f"it names robot {m.robot!r}")
            return None
        with self.lock:
            stranger = self.robots is not None and m is not None and m.robot not in self.robots
        if stranger:
            self._count_bad(cls, key, f"robot {m.robot!r} is no robot of the run")
            return None
        return m

    def _count_bad(self, cls, key: str, reason: str) -> None:
        with self.lock:
            self.bad_messages += 1
            if self.bad_messages <= 5:
                print(f"observer: bad {cls.__name__} on {key}: {reason}", file=sys.stderr)

    def _on_truth(self, sample):
        m = self._decode(sample, TruthFrame)
        if m is None:
            return
        with self.lock:
            self.truth[m.seq] = m  # a restarted world's ticks go on after the last one
            self.sim_s = max(self.sim_s, m.stamp)
            self.world_epoch = m.epoch
            before, self.unanswered = set(self.unanswered), m.unanswered
        if self.tap is not None:
            self.tap("truth", m)
        for robot in sorted(set(m.unanswered) - before):
            self.record("silent", robot, "the lockstep world goes on without it")
        for robot in sorted(before - set(m.unanswered)):
            self.record("answering", robot, "the lockstep world waits for it again")

    def _on_status(self, sample):
        m = self._decode_named(sample, AgentStatus)
        if m is not None:
            with self.lock:
                self.status.setdefault(m.robot, {})[m.seq] = m
                before = self.latest_status.get(m.robot)
                self.latest_status[m.robot] = m
                starts = self.starts.setdefault(m.robot, [])
                if not starts or starts[-1][0] != m.pid:
                    starts.append((m.pid, m.seq, m.stamp, m.pose))
                if self.hold is not None:
                    self.wake.set()
            if before is None or (before.state, before.state_reason) != (m.state, m.state_reason):
                self.record("explorer", m.robot, f"{m.state}: {m.state_reason}", t_s=m.stamp)
            if self.tap is not None:
                self.tap("status", m)

    def _on_hold(self, sample):
        m = self._decode(sample, Hold)
        if m is not None:
            with self.lock:
                self.world_epoch = m.epoch
                if m.epoch != self.hold_epoch:  # a world that (re)started: its ticks count again
                    self.hold_epoch, self.released, self.hold = m.epoch, -1, None
                if m.seq > self.released and (self.hold is None or m.seq >= self.hold.seq):
                    self.hold = m
            self.wake.set()

    def pending_hold(self) -> Hold | None:
        with self.lock:
            return self.hold

    def release(self, hold: Hold) -> None:
        """Let the world go on past ``hold``."""
        with self.lock:
            if hold.epoch == self.hold_epoch:
                self.released = max(self.released, hold.seq)
            if self.hold is not None and self.hold.seq <= self.released:
                self.hold = None
        self._release_pub.put(codec.encode(Release(hold.seq, hold.epoch, self.commands_sent)))

    def send_world_command(self, command: LinkFault | Spawn | Restart) -> LinkFault | Spawn | Restart:
        """Send the world ``command`` with the next number (the next Release counts it, so a
        holding world takes it before it goes on); returns it as sent."""
        self.commands_sent += 1
        command = replace(command, number=self.commands_sent)
        self._command_pubs[type(command)].put(codec.encode(command))
        return command

    def world_listens(self) -> bool:
        """Whether a world's subscriber of every world command has been declared here."""
        return all(pub.matching_status.matching for pub in self._command_pubs.values())

    def _on_links(self, sample):
        m = self._decode(sample, LinkRow)
        if m is None:
            return
        with self.lock:
            self.links[m.robot] = m
            for link in m.links:
                self.link_loss[(m.robot, link.peer)] = link.loss
                if link.loss <= self.contact_max_loss:
                    pair = tuple(sorted((m.robot, link.peer)))
                    self.contact[pair] = max(self.contact.get(pair, 0.0), m.stamp)
                    self.contact_seqs.setdefault(pair, set()).add(m.seq)

    def _on_merge(self, sample):
        m = self._decode_named(sample, MergeReport)
        if m is not None:
            with self.lock:
                self.merges.append(m)

    def _on_map(self, sample):
        robot, payload = Keys.robot_of(str(sample.key_expr)), sample.payload.to_bytes()
        with self.lock:
            self.map_bytes.append((robot, payload))
        if self.tap is not None:
            self.tap("map", (robot, payload))

    def _on_alive(self, sample):
        name, present = liveliness_change(sample)
        with self.lock:
            again = name in self.seen
            if present:
                self.alive.add(name)
                self.seen.add(name)
            else:
                self.alive.discard(name)
        if not present:
            self.record("lost", name, "its liveliness token is gone")
        elif again:
            self.record("back", name, "its liveliness token is back")

    def record(self, kind: str, who: str, detail: str, t_s: float | None = None) -> None:
        """An event at sim time ``t_s``, by default the latest truth frame's (while recording)."""
        with self.lock:
            if self.recording:
                at_s = self.sim_s if t_s is None else t_s
                self.events.append({"t_s": round(at_s, 3), "kind": kind, "who": who, "detail": detail})

    def answer_controls(self, act) -> None:
        """Answer every waiting ``clusterslam ctl`` query: ``act(Control)`` gives (ok, text);
        a query that is not a Control gets the codec's error."""
        while (q := self._control.try_recv()) is not None:
            with q:
                try:
                    payload = q.payload.to_bytes() if q.payload is not None else b""
                    ok, text = act(codec.decode(payload, Control))
                except ProtocolError as e:
                    ok, text = False, f"bad control message: {e}"
                q.reply(self.keys.control, codec.encode(ControlReply(ok, text[:256])))

    def take_maps(self) -> list[tuple[str, bytes]]:
        with self.lock:
            out, self.map_bytes = self.map_bytes, []
        return out

    def query_map(self, robot: str, timeout_s: float) -> MapSnapshot | None:
        """Ask an agent for its current map (its loop answers the query)."""
        return self._query(self.keys.map(robot), MapSnapshot, robot, timeout_s)

    def query_trajectory(self, robot: str, timeout_s: float) -> Trajectory | None:
        """Ask an agent for its whole trajectory at its pose graph's final solution (it solves
        the loops still waiting first, which on a long log takes a few seconds)."""
        return self._query(self.keys.trajectory(robot), Trajectory, robot, timeout_s)

    def _query(self, key: str, cls, robot: str, timeout_s: float):
        for reply in self.session.get(key, timeout=timeout_s):
            if reply.ok is not None:
                try:
                    m = codec.decode(reply.ok.payload.to_bytes(), cls)
                except ProtocolError as e:
                    print(f"observer: bad {cls.__name__} from {robot}: {e}", file=sys.stderr)
                    continue
                if m.robot == robot:
                    return m
        return None

    def close(self) -> None:
        if self._token is not None:
            self._token.undeclare()
        for pub in [self._release_pub, *self._command_pubs.values(), self._control]:
            if pub is not None:
                pub.undeclare()
        for s in self._subs:
            s.undeclare()
        self.session.close()
