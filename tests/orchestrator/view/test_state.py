"""The live page's state as pure functions of what was seen (orchestrator/view/state.py):
trails thinned, links paired with their sight, clusters versioned by their members' maps,
timeline entries with their evidence and error, the cursor and its cap."""

import math

import numpy as np

from orchestrator.params import ViewParams
from orchestrator.view import state as vs
from protocol.messages import AgentStatus, LinkEntry, LinkRow, MergeReport, TruthFrame

ORIGINS = {"r1": np.zeros(3), "r2": np.array([4.0, 1.0, math.pi / 2])}
T_OFF = (4.03, 0.96, math.pi / 2 + math.radians(1.0))  # 0.05 m and 1 deg off the start poses


def _origin_at(robot, stamp):
    return ORIGINS.get(robot)


def _frame(seq, x):
    poses = np.array([[x, 0.0, 0.0], [x, 5.0, 1.0]])
    return TruthFrame(seq, seq * 0.1, ("r1", "r2"), poses, np.zeros((2, 3)), np.full(2, seq * 0.1))


def _status(robot, seq, frame="", members=(), T=(0.0, 0.0, 0.0), vetoed=0, pid=1):
    return AgentStatus(
        robot, seq, seq * 0.1, "exploring", (seq * 0.01, 0.0, 0.0), (0.0, 0.0, 0.0), 10, 10, seq, 2, 0,
        1.5, 150.0, pid, cluster_frame=frame, cluster_members=members, T_frame_robot=T, vetoed_edges=vetoed,
    )  # fmt: skip


def _look(**changes):
    base = dict(
        sim_s=1.0,
        robots=("r1", "r2"),
        alive=frozenset({"r1", "r2"}),
        dead=frozenset(),
        truth=tuple(_frame(s, s * 0.1) for s in range(11)),
        statuses={"r1": tuple(_status("r1", s) for s in range(11)), "r2": (_status("r2", 10),)},
        links={},
        T_world_map={"r1": np.zeros(3), "r2": None},
        map_versions={"r1": 3},
        coverage=([0.0, 2.0], [0.1, 0.25]),
    )
    return vs.Look(**(base | changes))


def test_thinned_keeps_at_most_n_evenly_and_always_the_last():
    assert vs.thinned(list(range(5)), 10) == [0, 1, 2, 3, 4]
    assert vs.thinned(list(range(101)), 5) == [0, 25, 50, 75, 100]
    assert vs.thinned(list(range(10)), 2) == [0, 9]


def test_a_robot_row_holds_its_truth_estimate_trails_and_status():
    row = vs.robot_row(_look(), "r1", trail_points=4)
    assert row["truth"] == [1.0, 0.0, 0.0] and row["estimate"] == [0.1, 0.0, 0.0]
    assert row["truth_trail"] == [[0.0, 0.0], [0.3, 0.0], [0.7, 0.0], [1.0, 0.0]]
    assert len(row["estimate_trail"]) == 4 and row["estimate_trail"][-1] == [0.1, 0.0]
    assert (row["scans"], row["dropped"], row["cpu_s"], row["rss_mb"]) == (10, 2, 1.5, 150.0)
    assert row["T_world_map"] == [0.0, 0.0, 0.0] and row["map_version"] == 3 and row["alive"]
    r2 = vs.robot_row(_look(dead=frozenset({"r2"})), "r2", trail_points=4)
    assert r2["T_world_map"] is None and r2["map_version"] == 0 and not r2["alive"]


def test_a_robot_not_heard_yet_has_no_estimate():
    row = vs.robot_row(_look(statuses={}), "r1", trail_points=4)
    assert row["estimate"] is None and row["estimate_trail"] == [] and row["truth"] is not None


def test_links_pair_both_directions_and_see_only_without_walls_within_range():
    rows = {
        "r1": LinkRow("r1", 5, 0.5, (LinkEntry("r2", 4.0, 0, 0.05), LinkEntry("r3", 12.0, 0, 0.3))),
        "r2": LinkRow("r2", 5, 0.5, (LinkEntry("r1", 4.0, 0, 0.07),)),
        "r3": LinkRow("r3", 5, 0.5, (LinkEntry("r2", 6.0, 2, 0.6),)),
    }
    links = {(p["a"], p["b"]): p for p in vs.link_rows(rows, sight_range_m=10.0)}
    assert links[("r1", "r2")] == {
        "a": "r1", "b": "r2", "loss_ab": 0.05, "loss_ba": 0.07,
        "distance_m": 4.0, "walls": 0, "in_sight": True,
    }  # fmt: skip
    assert links[("r1", "r3")]["loss_ab"] == 0.3 and links[("r1", "r3")]["loss_ba"] is None
    assert not links[("r1", "r3")]["in_sight"]  # beyond the sight range
    assert not links[("r2", "r3")]["in_sight"] and links[("r2", "r3")]["loss_ba"] == 0.6  # walls between


def test_a_cluster_is_two_or_more_robots_of_one_frame_and_its_version_follows_their_maps():
    statuses = {
        "r1": _status("r1", 5, "r1", ("r1", "r2")),
        "r2": _status("r2", 5, "r1", ("r1", "r2"), T=(4.0, 1.0, 1.57)),
        "r3": _status("r3", 5),
    }
    (cluster,) = vs.cluster_rows(statuses, {"r1": 1, "r2": 1}, ("r1", "r2", "r3"))
    assert cluster["frame"] == "r1" and cluster["members"] == ["r1", "r2"]
    newer = vs.cluster_rows(statuses, {"r1": 2, "r2": 1}, ("r1", "r2", "r3"))[0]
    moved = {**statuses, "r2": _status("r2", 6, "r1", ("r1", "r2"), T=(4.2, 1.0, 1.57))}
    placed = vs.cluster_rows(moved, {"r1": 1, "r2": 1}, ("r1", "r2", "r3"))[0]
    assert len({cluster["version"], newer["version"], placed["version"]}) == 3
    assert vs.cluster_rows({"r3": statuses["r3"]}, {}, ("r3",)) == []


def test_a_merge_entry_carries_its_evidence_and_its_error_vs_the_start_poses():
    report = MergeReport("r1", 46.9, "committed", "r2", T_OFF, 0.994, "edge 7a1", 12.0)
    entry = vs.merge_entry(report, _origin_at, truth_known=True)
    assert entry["kind"] == "committed" and entry["who"] == "r1" and entry["t_s"] == 46.9
    assert entry["text"].startswith("merge committed: r1 + r2 at sim 46.9 s")
    e = entry["evidence"]
    assert (e["peer"], e["omega"], e["reason"], e["cpu_ms"]) == ("r2", 0.994, "edge 7a1", 12.0)
    assert e["error_m"] == 0.05 and e["error_deg"] == 1.0 and e["T_robot_peer"] == [4.03, 0.96, 1.588]
    blind = vs.merge_entry(report, _origin_at, truth_known=False)["evidence"]
    assert "error_m" not in blind  # a replay without its reference: nothing to score against


def test_a_refusal_shows_its_reason_and_no_transform():
    report = MergeReport("r2", 30.0, "rejected", "r1", (0.0, 0.0, 0.0), 0.0, "not localized", 3.0)
    entry = vs.merge_entry(report, _origin_at, truth_known=True)
    assert entry["text"] == "rejected: r2 with r1: not localized"
    assert entry["evidence"]["T_robot_peer"] is None and "error_m" not in entry["evidence"]


def test_events_and_vetoes_are_entries_too():
    event = {"t_s": 20.0, "kind": "killed", "who": "r2", "detail": "SIGKILL (pid 7)"}
    entry = vs.event_entry(event)
    assert entry["text"] == "at sim 20.0 s: r2 killed: SIGKILL (pid 7)" and entry["evidence"] == event
    statuses = {"r1": _status("r1", 50, vetoed=2), "r2": _status("r2", 50, vetoed=0)}
    (veto,) = vs.veto_entries({"r1": 0}, statuses, 5.0)
    assert veto["kind"] == "veto" and veto["who"] == "r1" and veto["evidence"]["vetoed_edges"] == 2
    assert vs.veto_entries({"r1": 2}, statuses, 5.0) == []


def test_the_state_gives_the_timeline_past_the_cursor_at_most_the_cap():
    timeline = [{"t_s": float(i)} for i in range(7)]
    params = ViewParams(timeline_entries=3)
    first = vs.state(_look(), timeline, 0, params, 10.0)
    assert [e["t_s"] for e in first["timeline"]] == [0.0, 1.0, 2.0] and first["next"] == 3
    last = vs.state(_look(), timeline, 6, params, 10.0)
    assert [e["t_s"] for e in last["timeline"]] == [6.0] and last["next"] == 7
    assert vs.state(_look(), timeline, 7, params, 10.0)["timeline"] == []
    assert first["coverage"] == {"t_s": [0.0, 2.0], "fraction": [0.1, 0.25]}
    assert [r["id"] for r in first["robots"]] == ["r1", "r2"]


def test_a_coverage_read_mid_append_is_cut_to_its_pairs():
    state = vs.state(_look(coverage=([0.0, 2.0, 4.0], [0.1, 0.2])), [], 0, ViewParams(), 10.0)
    assert state["coverage"] == {"t_s": [0.0, 2.0], "fraction": [0.1, 0.2]}
