"""What the live view reads, in the process that observes the run (the orchestrator's, or
``clusterslam view``'s): the observer's state, copied under its lock at each look, and from
the owner of the observer the robots, the dead, the coverage curve and each robot's latest
map snapshot (``offer_map``: the run decodes its snapshots anyway, for the coverage).

Nothing is built while no page asks: the state at each request of ``/state.json``, a map's
PNG at the first request after a new snapshot (cached by its version, encoded at most
once per ``view.image_every_s``; one encoding at a time), a cluster's merged map likewise
(``report.fuse_clusters``, the report's own fusion).
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable

from orchestrator.outputs import ROBOT_COLOURS
from orchestrator.params import ViewParams
from orchestrator.report import fuse_clusters, map_origin, snapshot_geometry
from orchestrator.view import images
from orchestrator.view import state as view_state
from protocol.messages import MapSnapshot


def _window(by_seq: dict, cutoff_s: float, pid: int | None = None) -> tuple:
    """The newest values of ``by_seq`` (seq -> a message with ``stamp``, in arrival order)
    stamped at or after ``cutoff_s`` (and of process ``pid``), oldest first."""
    out = []
    for m in reversed(by_seq.values()):
        if m.stamp < cutoff_s or (pid is not None and m.pid != pid):
            break
        out.append(m)
    return tuple(reversed(out))


class Feed:
    """``robots()``: the run's robot ids; ``dead()``: those that died; ``coverage()``:
    (t_s, fraction) so far; ``truth_known``: the truth frames hold the truth (merge errors
    are scored); ``sight_range_m``: the world's peer detector's range."""

    def __init__(
        self,
        observer,
        params: ViewParams,
        plan,
        truth_known: bool,
        sight_range_m: float,
        robots: Callable[[], list],
        dead: Callable[[], set] = set,
        coverage: Callable[[], tuple] = lambda: ((), ()),
    ):
        self.observer, self.params, self.plan = observer, params, plan
        self.truth_known, self.sight_range_m = truth_known, sight_range_m
        self.robots, self.dead, self.coverage = robots, dead, coverage
        self.lock = threading.Lock()
        self.encoding = threading.Lock()  # one PNG encoding at a time
        self.maps: dict[str, tuple[int, MapSnapshot]] = {}  # robot -> (version, latest snapshot)
        self.pngs: dict[
            tuple[str, str], tuple[str, bytes, dict]
        ] = {}  # (kind, name) -> (version, png, headers)
        self.timeline: list[dict] = []
        self.merges_read = self.events_read = 0
        self.vetoes: dict[str, int] = {}  # robot -> its vetoed edges seen last

    def offer_map(self, robot: str, snap: MapSnapshot) -> None:
        """The owner's loop: ``robot``'s newest decoded snapshot (a reference kept, no copy)."""
        with self.lock:
            version = self.maps.get(robot, (0, None))[0] + 1
            self.maps[robot] = (version, snap)

    def look(self) -> view_state.Look:
        obs, robots = self.observer, tuple(self.robots())
        with obs.lock:
            sim_s = obs.sim_s
            cutoff_s = sim_s - self.params.trail_s
            truth = _window(obs.truth, cutoff_s)
            statuses = {}
            for rid in robots:
                latest = obs.latest_status.get(rid)
                if latest is not None:
                    statuses[rid] = _window(obs.status.get(rid, {}), cutoff_s, latest.pid) or (latest,)
            links, alive = dict(obs.links), frozenset(obs.alive)
        with self.lock:
            versions = {rid: v for rid, (v, _) in self.maps.items()}
        return view_state.Look(
            sim_s=sim_s,
            robots=robots,
            alive=alive,
            dead=frozenset(self.dead()),
            truth=truth,
            statuses=statuses,
            links=links,
            T_world_map={rid: map_origin(obs, rid) for rid in robots},
            map_versions=versions,
            coverage=self.coverage(),
        )

    def _origin_at(self, robot: str, stamp: float):
        return map_origin(self.observer, robot, stamp)

    def _read_timeline(self) -> None:
        """Append the merge reports, events and vetoes come since the last read (hold ``lock``)."""
        obs, robots = self.observer, set(self.robots())
        with obs.lock:
            reports, events = obs.merges[self.merges_read :], obs.events[self.events_read :]
            latest = {rid: s for rid, s in obs.latest_status.items() if rid in robots}
            sim_s = obs.sim_s
        self.merges_read += len(reports)
        self.events_read += len(events)
        self.timeline += [view_state.merge_entry(r, self._origin_at, self.truth_known) for r in reports]
        self.timeline += [view_state.event_entry(e) for e in events]
        self.timeline += view_state.veto_entries(self.vetoes, latest, sim_s)
        self.vetoes.update({rid: s.vetoed_edges for rid, s in latest.items()})

    def state(self, since: int) -> dict:
        look = self.look()
        with self.lock:
            self._read_timeline()
            timeline = self.timeline
            return view_state.state(look, timeline, since, self.params, self.sight_range_m)

    def world(self) -> dict:
        return view_state.world(self.plan, ROBOT_COLOURS, self.params.poll_hz, self.truth_known)

    def _cached(self, key: tuple[str, str], version: str, encode: Callable[[], tuple | None]):
        """(PNG, headers) of ``key`` at ``version``, encoded at most once, and at most once per
        ``image_every_s`` (sooner, the last one; ``encode``: None if there is nothing to draw)."""
        with self.encoding:
            hit = self.pngs.get(key)
            fresh = hit is not None and time.monotonic() - hit[3] < self.params.image_every_s
            if hit is None or (hit[0] != version and not fresh):
                encoded = encode()
                if encoded is None:
                    return None
                png, headers = encoded
                hit = self.pngs[key] = (version, png, headers | {"X-Version": version}, time.monotonic())
        return hit[1], hit[2]

    def map_image(self, robot: str) -> tuple[bytes, dict] | None:
        """(PNG, geometry headers) of ``robot``'s latest map; None if it has sent none."""
        with self.lock:
            got = self.maps.get(robot)
        if got is None:
            return None
        version, snap = got
        return self._cached(
            ("map", robot),
            str(version),
            lambda: (images.map_png(snap.occupancy), images.geometry_headers(snapshot_geometry(snap))),
        )

    def cluster_image(self, frame: str) -> tuple[bytes, dict] | None:
        """(PNG, geometry headers) of the merged map of the cluster in ``frame``; None if no
        cluster of two or more robots with maps is there."""
        obs = self.observer
        with obs.lock:
            status = dict(obs.latest_status)
        dead = self.dead()
        with self.lock:
            maps = {rid: snap for rid, (_, snap) in self.maps.items() if rid not in dead}
            versions = {rid: v for rid, (v, _) in self.maps.items()}
        status = {rid: s for rid, s in status.items() if rid in maps}
        cluster = next(
            (c for c in view_state.cluster_rows(status, versions, self.robots()) if c["frame"] == frame), None
        )
        if cluster is None:
            return None

        def encode():
            fused = fuse_clusters({m: maps[m] for m in cluster["members"]}, status).get(frame)
            if fused is None:
                return None
            occupancy, geometry, _ = fused
            return images.map_png(occupancy), images.geometry_headers(geometry)

        return self._cached(("cluster", frame), cluster["version"], encode)
