"""The robot's radio over zenoh: robot-to-robot frames out, and in through the radio gate.

Every peer message (protocol/peer.py) travels in a ``RadioFrame`` stamped with the tick the
sender was acting on and its index among that tick's frames, on
``.../peer/<sender>/to/<addressee>`` or ``.../peer/<sender>/beacon``. The sender tells the
world how many frames it sent (in its VelocityCommand); the world tells each receiver (in
its LinkRow) how many to wait for. The receiver takes frames in (tick, sender, index) order
and lets the radio gate (agent/core/meeting/radio_gate.py) drop what its link row says it could not hear,
with its own seeded generator: the same seed gives the same drops in a lockstep run.
"""

from __future__ import annotations

import sys
from collections import Counter

import numpy as np
import zenoh

from agent.core.meeting.radio_gate import RadioGate
from agent.params import NodeParams
from protocol import codec
from protocol.keys import Keys
from protocol.messages import LinkRow, RadioFrame, SentCount
from protocol.peer import PEER_MESSAGE_TYPES, Beacon
from protocol.schema import ProtocolError

KIND = "radio"  # the Inbox kind the radio's subscriptions deliver to


class PeerRadio:
    def __init__(
        self,
        robot: str,
        keys: Keys,
        session,
        inbox,
        gate: RadioGate,
        rng: np.random.Generator,
        node: NodeParams,
        log=sys.stderr,
    ):
        self.future_ticks = node.future_ticks  # a frame's tick this far after ours at most
        self.max_foreign_frames = node.foreign_frames_kept  # kept of a world we do not hear yet
        self.robot, self.keys, self.session, self.gate, self.rng, self.log = (
            robot,
            keys,
            session,
            gate,
            rng,
            log,
        )
        on_frame = inbox.callback(KIND)
        self._subs = [
            session.declare_subscriber(keys.peer_inbox(robot), on_frame),
            session.declare_subscriber(keys.all_beacons, on_frame, allowed_origin=zenoh.Locality.REMOTE),
        ]
        self._beacon_pub = self._publisher(keys.beacon(robot))
        self._pubs: dict[str, object] = {}
        self.pending: list[RadioFrame] = []
        self.epoch, self.tick = 0, 0
        self.retired: tuple = ()  # epochs of earlier worlds: their frames are stale
        self.sent_to: Counter = Counter()
        self.broadcasts = 0
        self.bytes_sent = 0
        self.bytes_received = 0
        self.frames_lost = 0  # dropped by the radio gate
        self.frames_stale = 0  # sent in an earlier world
        self.bad_frames = 0

    def drop_sent_before(self, tick: int) -> None:
        """On a process's first tick: the frames sent before it listened arrive or not by how
        fast it came up, so none of them is taken (a spawned agent in lockstep hears the same
        in every run)."""
        kept = [f for f in self.pending if f.epoch != self.epoch or f.tick >= tick]
        self.frames_stale += len(self.pending) - len(kept)
        self.pending = kept

    # -- sending
    def begin_tick(self, epoch: int, tick: int, retired: tuple = ()) -> None:
        """Act on tick ``tick`` of world ``epoch``; frames of the ``retired`` worlds are dropped."""
        if epoch != self.epoch:
            self.retired = retired
            kept = [f for f in self.pending if f.epoch not in retired]
            self.frames_stale += len(self.pending) - len(kept)
            self.pending = kept
        self.epoch, self.tick, self.sent_to, self.broadcasts = epoch, tick, Counter(), 0

    def send(self, msg) -> None:
        """Send one peer message now, as a frame of the current tick."""
        index = sum(self.sent_to.values()) + self.broadcasts
        payload = codec.encode(RadioFrame(self.robot, self.tick, index, codec.encode(msg), self.epoch))
        if isinstance(msg, Beacon):
            self._beacon_pub.put(payload)
            self.broadcasts += 1
        else:
            pub = self._pubs.get(msg.addressee)
            if pub is None:
                pub = self._pubs[msg.addressee] = self._publisher(
                    self.keys.peer_to(self.robot, msg.addressee)
                )
            pub.put(payload)
            self.sent_to[msg.addressee] += 1
        self.bytes_sent += len(payload)

    def _publisher(self, key: str):
        # Frames are counted by the receiver: none may be dropped on the way.
        return self.session.declare_publisher(
            key, congestion_control=zenoh.CongestionControl.BLOCK, reliability=zenoh.Reliability.RELIABLE
        )

    def sent_counts(self) -> tuple[tuple[SentCount, ...], int]:
        """What this tick sent, for the VelocityCommand."""
        return tuple(SentCount(a, n) for a, n in sorted(self.sent_to.items())), self.broadcasts

    # -- receiving
    def file(self, items) -> None:
        """Keep received (key, payload) items as frames; a frame whose key names another
        sender, or that does not decode, is counted and dropped."""
        for key, payload in items:
            self.bytes_received += len(payload)
            try:
                frame = codec.decode(payload, RadioFrame)
                if Keys.peer_sender_of(key) != frame.sender:
                    raise ProtocolError("sender", f"{frame.sender!r} sent on {key}")
            except (ProtocolError, ValueError) as e:
                self._bad(f"frame on {key}: {e}")
                continue
            if frame.epoch in self.retired:
                self.frames_stale += 1
                continue
            if frame.epoch == self.epoch and frame.tick > self.tick + self.future_ticks:
                self._bad(
                    f"frame on {key} of tick {frame.tick}, more than {self.future_ticks} after {self.tick}"
                )
                continue
            self.pending.append(frame)

    def missing(self, link_row: LinkRow | None) -> int:
        """Frames the link row says were sent to this robot on the previous tick and have not
        arrived yet."""
        if link_row is None:
            return 0
        have = Counter(
            f.sender for f in self.pending if f.epoch == link_row.epoch and f.tick == link_row.seq - 1
        )
        return sum(max(0, f.frames - have[f.peer]) for f in link_row.in_flight)

    def take(self, link_row: LinkRow | None, now: float) -> list:
        """The peer messages heard from frames sent before the current tick of this world, in a
        deterministic order, after the radio gate. Frames a faster peer already sent on the
        current tick wait for the next one; those of another world (one not retired: the next)
        wait for it, the oldest dropped beyond ``max_foreign_frames``."""
        now_due = [f.epoch == self.epoch and f.tick < self.tick for f in self.pending]
        frames = sorted(
            (f for f, due in zip(self.pending, now_due, strict=True) if due),
            key=lambda f: (f.tick, f.sender, f.index),
        )
        self.pending = [f for f, due in zip(self.pending, now_due, strict=True) if not due]
        foreign = [i for i, f in enumerate(self.pending) if f.epoch != self.epoch]
        if len(foreign) > self.max_foreign_frames:
            drop = set(foreign[: len(foreign) - self.max_foreign_frames])
            self._bad(f"{len(drop)} frames of an unknown world beyond {self.max_foreign_frames} kept")
            self.pending = [f for i, f in enumerate(self.pending) if i not in drop]
        heard = []
        for f in frames:
            if not self.gate.admits(link_row, f.sender, now, self.rng):
                self.frames_lost += 1
                continue
            try:
                msg = codec.decode(f.payload)
                if type(msg).__name__ not in PEER_MESSAGE_TYPES or msg.sender != f.sender:
                    raise ProtocolError(
                        "payload", f"{type(msg).__name__} from {f.sender} is not its peer message"
                    )
            except ProtocolError as e:
                self._bad(f"from {f.sender}: {e}")
                continue
            if f.sender not in self._pubs:
                # Declared once the gate admits the peer's first message, before the step
                # that answers it runs (a put on a publisher declared the same instant can be
                # lost before zenoh has matched it); a sender the gate never admits gets none.
                self._pubs[f.sender] = self._publisher(self.keys.peer_to(self.robot, f.sender))
            heard.append(msg)
        return heard

    def _bad(self, what: str) -> None:
        self.bad_frames += 1
        if self.bad_frames <= 5 or self.bad_frames % 100 == 0:
            print(f"agent {self.robot}: dropped bad radio frame #{self.bad_frames}: {what}", file=self.log)

    def close(self) -> None:
        for s in self._subs:
            s.undeclare()
        for p in [self._beacon_pub, *self._pubs.values()]:
            p.undeclare()
