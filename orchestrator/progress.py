"""The run's console story: the lines that tell what happens as it happens, and the console
that prints them.

``Story`` turns observed state into text (pure: no terminal, no clock): one line per
committed (and per undone) merge, with its error against the truth where the truth is
known, a line when the partition of the robots into clusters changes, and a line per event
of the observer (deaths, restarts, faults, silences). Live, only the robots' start poses are
known (the truth's odometry origins, ``report.map_origin``): the error is measured against
them and says so; the report scores against where the maps' content lies.

``Console`` is the shell: on a terminal the periodic progress line redraws in place (a
carriage return and an erase to the end of the line, cut to the terminal's width so that it
never wraps) and the story lines stay above it as permanent lines; piped or in CI every line
is a plain line, as before. Plain ``\\r`` and ``isatty()`` do all of it: one line that
redraws needs no layout library.
"""

from __future__ import annotations

import math
import os

from orchestrator.scoring.merges import canonical, edge_id_of, transform_error, true_relative

ERASE_LINE = "\x1b[K"  # erase from the cursor to the end of the line (VT100, every terminal)
UNTOLD_EVENTS = ("died",)  # the run prints an agent's crash itself, with its log


def is_told(event: dict) -> bool:
    """Whether an observer event gets a line as it happens: not an agent's death (the run
    prints the crash itself, with its log), nor the world's liveliness (it goes at every
    world's end; a world that fails stops the run, and a restart is its own event)."""
    if event["kind"] in UNTOLD_EVENTS:
        return False
    return not (event["who"] == "world" and event["kind"] in ("lost", "back"))


def merge_key(report) -> tuple:
    """The committed edge a merge report names, the same from both of its robots: the pair
    (sorted) and its edge id ("edge <id>" in the reason), else its transform rounded."""
    a, b = sorted((report.robot, report.peer))
    edge_id = edge_id_of(report.reason)
    if edge_id is not None:
        return a, b, edge_id
    T = [float(v) for v in report.T_robot_peer]
    return a, b, report.robot, round(T[0], 2), round(T[1], 2), round(T[2], 2)


def start_pose_error(report, origin_at) -> tuple[float, float] | None:
    """(m, deg): the error of ``report``'s transform against the truth's start poses
    (``origin_at(robot, stamp)``: the robot's T_world_map, None if unknown); None if either
    start pose is unknown."""
    a, b, T_a_b = canonical(report.robot, report.peer, report.T_robot_peer)
    T_world_a, T_world_b = origin_at(a, report.stamp), origin_at(b, report.stamp)
    if T_world_a is None or T_world_b is None:
        return None
    e_m, e_rad = transform_error(T_a_b, true_relative(T_world_a, T_world_b))
    return e_m, math.degrees(e_rad)


MERGE_LINE_KINDS = ("committed", "refined", "undone")  # the merge reports that get a line of their own


def merge_line(report, origin_at, truth_known: bool) -> str:
    """The line of a committed, re-aligned or undone merge ``report``: who with whom, the sim time, and
    the transform's error against the truth's start poses (``start_pose_error``) where
    ``truth_known``."""
    a, b, _ = canonical(report.robot, report.peer, report.T_robot_peer)
    verb = {"committed": "committed", "refined": "re-aligned"}.get(report.kind, "undone")
    head = f"merge {verb}: {a} + {b} at sim {report.stamp:.1f} s (reported by {report.robot})"
    if not truth_known:
        return head + "; no truth to score against"
    error = start_pose_error(report, origin_at)
    if error is None:
        return head + "; error unknown (no start pose)"
    return head + f"; error {error[0]:.3f} m, {error[1]:.2f} deg vs start poses"


def partition(statuses: dict, ids) -> tuple[tuple[tuple[str, ...], tuple[str, ...]], ...]:
    """The clusters the robots of ``statuses`` (robot -> its latest status) report: (the
    members, the robots that report it) for each distinct cluster (a robot without members is
    a cluster of itself), robots in the order of ``ids`` (the run's; others after them). While
    a merge spreads, robots of one cluster disagree: each view shows with who reports it."""
    order = {rid: i for i, rid in enumerate(ids)}
    rank = lambda rid: (order.get(rid, len(order)), rid)  # noqa: E731
    views: dict[tuple[str, ...], list[str]] = {}
    for rid in sorted(statuses, key=rank):
        members = tuple(sorted(set(statuses[rid].cluster_members) | {rid}, key=rank))
        views.setdefault(members, []).append(rid)
    return tuple(sorted(((m, tuple(by)) for m, by in views.items()), key=lambda c: rank(c[0][0])))


def cluster_line(clusters, sim_s: float) -> str:
    """ "clusters at sim T s: r1+r2+r3, r4"; a view that not every member reports names its
    reporters ("r1+r3 (by r1), r1+r2+r3 (by r2, r3)")."""
    shown = []
    for members, by in clusters:
        agreed = set(by) == set(members)
        shown.append("+".join(members) + ("" if agreed else f" (by {', '.join(by)})"))
    return f"clusters at sim {sim_s:.1f} s: " + ", ".join(shown)


def event_line(event: dict) -> str:
    """An observer event (``Observer.record``) as the summary prints it."""
    return f"at sim {event['t_s']:.1f} s: {event['who']} {event['kind']}: {event['detail']}"


class Story:
    """What has been told so far, and the lines of what is new since (``update``)."""

    def __init__(self, ids, truth_known: bool):
        self.ids, self.truth_known = ids, truth_known
        self.merges_read = 0  # the merge reports read so far (the observer appends)
        self.events_read = 0
        self.told: set[tuple] = set()  # the merge keys told, with their kind
        self.clusters: tuple | None = None  # the partition told last

    def update(self, reports, events, statuses, sim_s: float, origin_at) -> list[str]:
        """The new lines: ``reports`` and ``events`` the observer's whole lists so far (only
        those past the ones read are new), ``statuses`` robot -> its latest status."""
        lines = []
        for r in reports[self.merges_read :]:
            if r.kind not in MERGE_LINE_KINDS:
                continue
            key = (r.kind, *merge_key(r))
            if key not in self.told:
                self.told.add(key)
                lines.append(merge_line(r, origin_at, self.truth_known))
        self.merges_read = len(reports)
        for e in events[self.events_read :]:
            if is_told(e):
                lines.append(event_line(e))
        self.events_read = len(events)
        clusters = partition(statuses, self.ids)
        if clusters and clusters != self.clusters:
            if self.clusters is not None or any(len(m) > 1 for m, _ in clusters):
                lines.append(cluster_line(clusters, sim_s))  # not the start's robots alone
            self.clusters = clusters
        return lines


class Console:
    """The run's progress stream: ``status(line)`` the periodic progress line, ``print(...,
    file=console)`` a permanent line. On a terminal (``stream.isatty()``) the status line is
    redrawn in place below the permanent lines; otherwise each is a plain line."""

    def __init__(self, stream, tty: bool | None = None):
        self.stream = stream
        self.tty = _isatty(stream) if tty is None else tty
        self.shown = ""  # the status line on screen (a terminal's)
        self._pending = ""

    def _width(self) -> int:
        try:
            return os.get_terminal_size(self.stream.fileno()).columns
        except (AttributeError, OSError, ValueError):
            return 0

    def status(self, line: str) -> None:
        if not self.tty:
            self.stream.write(line + "\n")
        else:
            width = self._width()
            self.shown = line[: width - 1] if width > 1 else line
            self.stream.write("\r" + self.shown + ERASE_LINE)
        self.stream.flush()

    def write(self, text: str) -> int:
        """Permanent lines (``print`` writes here); a terminal's status line is drawn again
        below them."""
        self._pending += text
        if "\n" in self._pending:
            done, self._pending = self._pending.rsplit("\n", 1)
            if self.tty and self.shown:
                self.stream.write("\r" + ERASE_LINE + done + "\n" + self.shown + ERASE_LINE)
            else:
                self.stream.write(done + "\n")
        return len(text)

    def flush(self) -> None:
        self.stream.flush()

    def close(self) -> None:
        """Leave the status line as the last line (what follows starts below it)."""
        if self._pending:
            self.write("\n")
        if self.tty and self.shown:
            self.stream.write("\n")
            self.shown = ""
        self.stream.flush()


def _isatty(stream) -> bool:
    try:
        return stream.isatty()
    except (AttributeError, ValueError):
        return False
