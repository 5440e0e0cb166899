"""The orchestrator's zenoh side: it listens to truth, statuses, maps and liveliness.

Callbacks only decode small messages and store them under a lock; map snapshots are kept
as raw bytes (latest per robot) and decoded by the caller's loop.
"""

from __future__ import annotations

import sys
import threading

from protocol import codec
from protocol.keys import Keys
from protocol.messages import AgentStatus, MapSnapshot, MergeReport, Trajectory, TruthFrame
from protocol.net import DEFAULT_LISTEN, liveliness_change, locators, open_session
from protocol.schema import ProtocolError


class Observer:
    """Opens the run's hub session (it listens; every child connects to it)."""

    def __init__(self, keys: Keys, listen=DEFAULT_LISTEN):
        self.keys = keys
        self.lock = threading.Lock()
        self.truth: dict[int, TruthFrame] = {}
        self.status: dict[str, dict[int, AgentStatus]] = {}
        self.latest_status: dict[str, AgentStatus] = {}
        self.map_bytes: list[tuple[str, bytes]] = []  # (robot, payload) in arrival order
        self.merges: list[MergeReport] = []
        self.alive: set[str] = set()
        self.bad_messages = 0
        self.session = open_session(listen=listen)
        self.endpoint = locators(self.session)[0]
        s = self.session
        self._subs = [
            s.declare_subscriber(keys.truth, self._on_truth),
            s.declare_subscriber(keys.all_status, self._on_status),
            s.declare_subscriber(keys.all_maps, self._on_map),
            s.declare_subscriber(keys.all_merges, self._on_merge),
            s.liveliness().declare_subscriber(keys.all_alive, self._on_alive, history=True),
        ]
        self._token = s.liveliness().declare_token(keys.alive("observer"))

    def _decode(self, sample, cls):
        try:
            return codec.decode(sample.payload.to_bytes(), cls)
        except ProtocolError as e:
            with self.lock:
                self.bad_messages += 1
                if self.bad_messages <= 5:
                    print(f"observer: bad {cls.__name__} on {sample.key_expr}: {e}", file=sys.stderr)
            return None

    def _on_truth(self, sample):
        m = self._decode(sample, TruthFrame)
        if m is not None:
            with self.lock:
                self.truth[m.seq] = m

    def _on_status(self, sample):
        m = self._decode(sample, AgentStatus)
        if m is not None:
            with self.lock:
                self.status.setdefault(m.robot, {})[m.seq] = m
                self.latest_status[m.robot] = m

    def _on_merge(self, sample):
        m = self._decode(sample, MergeReport)
        if m is not None:
            with self.lock:
                self.merges.append(m)

    def _on_map(self, sample):
        with self.lock:
            self.map_bytes.append((Keys.robot_of(str(sample.key_expr)), sample.payload.to_bytes()))

    def _on_alive(self, sample):
        name, present = liveliness_change(sample)
        with self.lock:
            if present:
                self.alive.add(name)
            else:
                self.alive.discard(name)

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
        self._token.undeclare()
        for s in self._subs:
            s.undeclare()
        self.session.close()
