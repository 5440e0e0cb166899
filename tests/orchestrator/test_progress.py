"""The console story as text (orchestrator/progress.py): merge lines with their error, none
without the truth, cluster lines only when the partition changes, and the console's two
modes (a terminal's redraw in place, plain lines otherwise) on in-memory streams."""

import io
import math
from types import SimpleNamespace

import numpy as np

from orchestrator.progress import ERASE_LINE, Console, Story, merge_line, partition
from protocol import se2
from protocol.messages import MergeReport

# r1's map frame at the world origin, r2's at (4, 1) turned 90 deg: T_r1_r2 is that pose
T_OFF = (4.03, 0.96, math.pi / 2 + math.radians(1.0))  # 0.05 m and 1 deg off the truth
ORIGINS = {"r1": np.zeros(3), "r2": np.array([4.0, 1.0, math.pi / 2])}


def _origin_at(robot, stamp):
    return ORIGINS.get(robot)


def _merge(robot="r1", peer="r2", T=T_OFF, kind="committed", stamp=46.9):
    return MergeReport(robot, stamp, kind, peer, T, 0.9, "edge 7a1", 12.0)


def _status(*members):
    return SimpleNamespace(cluster_members=tuple(members))


def test_a_committed_merge_line_names_the_pair_the_time_and_the_error_vs_start_poses():
    line = merge_line(_merge(), _origin_at, truth_known=True)
    assert line == (
        "merge committed: r1 + r2 at sim 46.9 s (reported by r1); error 0.050 m, 1.00 deg vs start poses"
    )
    # r2's report of the same edge is its inverse: the same error (T_r1_r2's, as the report's)
    T_r2_r1 = tuple(se2.inverse(np.array(_merge().T_robot_peer)))
    line2 = merge_line(_merge("r2", "r1", T_r2_r1), _origin_at, truth_known=True)
    assert line2.startswith(
        "merge committed: r1 + r2 at sim 46.9 s (reported by r2); error 0.050 m, 1.00 deg"
    )


def test_a_replay_without_truth_has_no_error():
    line = merge_line(_merge(), _origin_at, truth_known=False)
    assert line == "merge committed: r1 + r2 at sim 46.9 s (reported by r1); no truth to score against"
    assert "error" not in line
    assert "error unknown" in merge_line(_merge(peer="r3"), _origin_at, truth_known=True)


def test_a_merge_is_told_once_though_both_robots_report_it_and_its_undoing_is_told_too():
    story = Story(["r1", "r2"], truth_known=True)
    reports = [_merge(), _merge("r2", "r1", tuple(se2.inverse(np.array(_merge().T_robot_peer))), stamp=47.0)]
    reports.insert(0, MergeReport("r1", 40.0, "exchange", "r2", (0.0, 0.0, 0.0), 0.0, "", 0.0))
    lines = story.update(reports, [], {}, 47.0, _origin_at)
    assert [line.split(";")[0] for line in lines] == [
        "merge committed: r1 + r2 at sim 46.9 s (reported by r1)"
    ]
    assert story.update(reports, [], {}, 48.0, _origin_at) == []  # nothing new
    reports.append(_merge(kind="undone", stamp=50.0))
    assert story.update(reports, [], {}, 50.0, _origin_at)[0].startswith(
        "merge undone: r1 + r2 at sim 50.0 s"
    )


def test_cluster_lines_only_when_the_partition_changes():
    story = Story(["r1", "r2", "r3", "r4"], truth_known=True)
    alone = {rid: _status() for rid in ("r1", "r2", "r3", "r4")}
    assert story.update([], [], alone, 1.0, _origin_at) == []  # the start's robots alone: nothing to tell
    joined = {
        **alone,
        "r1": _status("r1", "r2", "r3"),
        "r2": _status("r2", "r1", "r3"),
        "r3": _status("r3", "r2", "r1"),
    }
    assert story.update([], [], joined, 30.0, _origin_at) == ["clusters at sim 30.0 s: r1+r2+r3, r4"]
    assert story.update([], [], joined, 32.0, _origin_at) == []  # the same partition: no line
    split = {**joined, "r3": _status()}  # r3 started again alone; r1 and r2 have not heard yet
    assert story.update([], [], split, 40.0, _origin_at) == [
        "clusters at sim 40.0 s: r1+r2+r3 (by r1, r2), r3, r4"
    ]


def test_partition_orders_robots_as_the_run_names_them():
    statuses = {"r10": _status("r2", "r10"), "r2": _status("r10", "r2"), "r3": _status()}
    assert partition(statuses, ["r2", "r3", "r10"]) == ((("r2", "r10"), ("r2", "r10")), (("r3",), ("r3",)))


def test_events_are_told_as_they_come_but_not_a_death_the_run_prints_itself_nor_the_worlds_end():
    story = Story(["r1", "r2"], truth_known=True)
    events = [
        {"t_s": 20.0, "kind": "killed", "who": "r2", "detail": "chaos: SIGKILL"},
        {"t_s": 20.1, "kind": "died", "who": "r2", "detail": "killed by signal 9"},
    ]
    assert story.update([], events, {}, 20.1, _origin_at) == ["at sim 20.0 s: r2 killed: chaos: SIGKILL"]
    events.append({"t_s": 21.0, "kind": "restarted", "who": "r2", "detail": "pid 42"})
    events.append({"t_s": 21.0, "kind": "lost", "who": "world", "detail": "its liveliness token is gone"})
    assert story.update([], events, {}, 21.0, _origin_at) == ["at sim 21.0 s: r2 restarted: pid 42"]


def test_piped_console_writes_plain_lines():
    out = io.StringIO()
    console = Console(out)
    assert console.tty is False
    console.status("[wall 1.0 s] sim 1.0 s")
    print("merge committed: r1 + r2", file=console)
    console.status("[wall 3.0 s] sim 9.0 s")
    console.close()
    assert out.getvalue() == "[wall 1.0 s] sim 1.0 s\nmerge committed: r1 + r2\n[wall 3.0 s] sim 9.0 s\n"
    assert "\r" not in out.getvalue()


def test_terminal_console_redraws_the_status_in_place_below_the_story():
    out = io.StringIO()
    console = Console(out, tty=True)
    console.status("[wall 1.0 s] sim 1.0 s")
    console.status("[wall 3.0 s] sim 9.0 s")
    print("merge committed: r1 + r2", file=console)
    console.close()
    e = ERASE_LINE
    assert out.getvalue() == (
        f"\r[wall 1.0 s] sim 1.0 s{e}\r[wall 3.0 s] sim 9.0 s{e}"
        f"\r{e}merge committed: r1 + r2\n[wall 3.0 s] sim 9.0 s{e}\n"
    )


def test_the_truth_is_known_in_a_simulated_world_and_in_a_replay_with_a_reference_only():
    from orchestrator.run import _truth_known
    from protocol.run import LogSource

    def fleet(replay, **source):
        return SimpleNamespace(
            replay=replay, params=SimpleNamespace(run=SimpleNamespace(replay=LogSource(**source)))
        )

    assert _truth_known(fleet(None))  # a simulated world
    assert not _truth_known(fleet(object(), log="a.log"))  # its odometry stands in for the truth
    assert _truth_known(fleet(object(), log="a.log", reference="a.corrected.log"))
    assert _truth_known(fleet(object(), log="a.log", poses_are_reference=True))
