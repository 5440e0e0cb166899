"""Merge and cluster scoring against ground truth."""

import math

import numpy as np
import pytest

from orchestrator.scoring.merges import (
    committed_edges,
    disagreeing_in_contact,
    local_placement,
    meeting_error,
    score_clusters,
    score_merges,
    true_relative,
)
from orchestrator.scoring.params import ScoringParams
from protocol import se2
from protocol.messages import AgentStatus, MergeReport

ORIGINS = {"r1": np.array([12.0, 9.0, 0.0]), "r2": np.array([3.5, 8.5, 0.7])}


def _report(robot, peer, kind, T, stamp=10.0, cpu_ms=20.0):
    return MergeReport(robot, stamp, kind, peer, tuple(float(x) for x in T), 0.97, "", cpu_ms)


def test_a_true_merge_reported_by_both_sides_counts_once():
    T12 = true_relative(ORIGINS["r1"], ORIGINS["r2"])
    reps = [
        _report("r1", "r2", "exchange", T12),
        _report("r1", "r2", "attempt", T12, cpu_ms=30.0),
        _report("r1", "r2", "committed", T12),
        _report("r2", "r1", "committed", se2.inverse(T12), stamp=10.2),
    ]
    assert len(committed_edges(reps)) == 1
    s = score_merges(reps, lambda robot, stamp: ORIGINS.get(robot), {"r1": 100, "r2": 50}, ScoringParams())
    assert s["data_exchanges"] == 1 and s["successful_transformations"] == 1
    assert s["transformation_effectiveness"] == 1.0
    assert s["false_merges"] == 0 and s["merge_error_m"] == pytest.approx(0.0, abs=1e-9)
    assert s["merge_time_ms"] == 30.0 and s["radio_bytes"] == {"r1": 100, "r2": 50}


def test_a_wrong_merge_is_a_false_merge():
    T12 = true_relative(ORIGINS["r1"], ORIGINS["r2"])
    off = se2.compose(T12, [0.0, 0.0, math.radians(5)])
    reps = [
        _report("r1", "r2", "exchange", off),
        _report("r1", "r2", "exchange", off),
        _report("r1", "r2", "attempt", off),
        _report("r1", "r2", "committed", off),
    ]
    s = score_merges(reps, lambda robot, stamp: ORIGINS.get(robot), {}, ScoringParams())
    assert s["false_merges"] == 1 and s["transformation_effectiveness"] == 0.5
    assert s["merge_error_deg"] == pytest.approx(5.0)


def _bent_track(T_world_map, turn_rad, n=400):
    """A robot driving 80 m along its map's x axis at 0.1 s a pose whose map is bent: the
    first half is placed by ``T_world_map``, the second turned by ``turn_rad`` more about
    the bend (heading drift a loop closure never fixed). (t, poses_map, truth_world)."""
    t = 0.1 * np.arange(1, n + 1)
    poses_map = np.column_stack([0.2 * np.arange(n), np.zeros(n), np.zeros(n)])
    bend = se2.compose(T_world_map, [0.2 * (n // 2), 0.0, 0.0])
    truth = np.array(
        [
            se2.compose(T_world_map, p)
            if i < n // 2
            else se2.compose(
                se2.compose(bend, [0.0, 0.0, turn_rad]), se2.compose(se2.inverse([0.2 * (n // 2), 0, 0]), p)
            )
            for i, p in enumerate(poses_map)
        ]
    )
    return t, poses_map, truth


def test_a_placement_is_where_the_window_s_part_of_the_map_lies():
    T_world_map = np.array([5.0, -2.0, 0.4])
    t, est, truth = _bent_track(T_world_map, math.radians(4))
    early = local_placement(t, est, truth, 8.0, 5.0)
    np.testing.assert_allclose(early[0], T_world_map, atol=1e-9)  # before the bend: the map's frame
    np.testing.assert_allclose(early[1], [0.2 * 79, 0.0])  # the robot's position at 8.0 s
    late = local_placement(t, est, truth, 35.0, 5.0)
    assert abs(late[0][2] - (0.4 + math.radians(4))) < 1e-9  # after it: turned with that part
    assert local_placement(t, est, truth, -1.0, 5.0) is None  # no pose in the window


def test_a_merge_right_where_the_robots_met_is_no_false_merge_though_its_origin_is_off():
    """b's map bent by 4 deg half way: a merge aligned where the robots met (its end) is right
    there and 2.8 m off at b's origin 40 m back; turned 5 deg more it is false by both."""
    T_world_a, T_world_b = np.array([0.0, 0.0, 0.0]), np.array([-30.0, 10.0, 0.3])
    t, est_b, truth_b = _bent_track(T_world_b, math.radians(4))
    t_a = t
    est_a = np.column_stack([np.full(len(t), 2.0), 0.05 * np.arange(len(t)), np.zeros(len(t))])
    truth_a = se2.compose(T_world_a[None, :], est_a)
    stamp = float(t[-1])
    met = {
        "r1": local_placement(t_a, est_a, truth_a, stamp, 15.0),
        "r2": local_placement(t, est_b, truth_b, stamp, 15.0),
    }
    T_right_there = true_relative(met["r1"][0], met["r2"][0])
    assert meeting_error(T_right_there, met["r1"], met["r2"]) == pytest.approx((0.0, 0.0), abs=1e-9)
    origins = {"r1": T_world_a, "r2": T_world_b}
    for T, false in ((T_right_there, 0), (se2.compose(T_right_there, [0.0, 0.0, math.radians(5)]), 1)):
        reps = [_report("r1", "r2", "committed", T, stamp=stamp)]
        by_origin = score_merges(reps, lambda r, s: origins[r], {}, ScoringParams())
        assert by_origin["false_merges"] == 1 and by_origin["edges"][0]["ruler"] == "origin"
        s = score_merges(reps, lambda r, s: origins[r], {}, ScoringParams(), met_at=lambda r, s: met[r])
        edge = s["edges"][0]
        assert s["false_merges"] == false and edge["ruler"] == "met"
        assert (
            edge["origin_error_m"] == pytest.approx(by_origin["edges"][0]["error_m"])
            and edge["origin_error_m"] > 2.5
        )


def test_a_merge_is_scored_as_its_last_re_alignment_and_undone_only_if_that_is():
    """A merge committed off the maps the SLAM later moved (0.4 m), re-aligned twice: it is one
    successful transformation, scored at its last transform (right), its first transform kept
    beside it; undoing the last re-alignment undoes the merge."""
    T12 = true_relative(ORIGINS["r1"], ORIGINS["r2"])
    first, second = se2.compose(T12, [0.4, 0.0, 0.0]), se2.compose(T12, [0.1, 0.0, 0.0])

    reps = [
        _report("r1", "r2", "exchange", first),
        MergeReport("r1", 10.0, "committed", "r2", tuple(first), 0.97, "edge aaaa", 20.0),
        MergeReport("r1", 20.0, "realign", "r2", tuple(second), 0.97, "edge aaaa re-aligned", 40.0),
        MergeReport("r1", 21.0, "refined", "r2", tuple(second), 0.97, "edge bbbb supersedes aaaa", 0.0),
        MergeReport("r1", 31.0, "refined", "r2", tuple(T12), 0.97, "edge cccc supersedes bbbb", 0.0),
    ]
    s = score_merges(reps, lambda robot, stamp: ORIGINS.get(robot), {}, ScoringParams())
    (edge,) = s["edges"]
    assert s["successful_transformations"] == 1 and s["realignments"] == 2 and s["false_merges"] == 0
    assert edge["realignments"] == 2 and edge["standing"] and edge["error_m"] == pytest.approx(0.0, abs=1e-9)
    assert edge["committed_error_m"] == pytest.approx(0.4) and edge["T_a_b_committed"] == pytest.approx(first)
    assert s["merge_time_max_ms"] == 40.0  # a re-alignment is a decision
    undone = reps + [
        MergeReport("r2", 40.0, "undone", "r1", tuple(se2.inverse(T12)), 0.5, "edge cccc recheck 2/2", 5.0)
    ]
    (edge,) = score_merges(undone, lambda robot, stamp: ORIGINS.get(robot), {}, ScoringParams())["edges"]
    assert not edge["standing"]


def test_an_undone_re_alignment_is_judged_where_the_robots_were_when_it_was_committed():
    """The last re-alignment (31 s) is right there; undone at 40 s, when the maps' placements
    near the robots (elsewhere by then) put it 1 m off: the undo is of a right merge."""
    T12 = true_relative(ORIGINS["r1"], ORIGINS["r2"])
    moved = {"r1": ORIGINS["r1"], "r2": se2.compose(ORIGINS["r2"], [1.0, 0.0, 0.0])}

    def met_at(robot, stamp):
        return ((ORIGINS if stamp <= 31.0 else moved)[robot], np.array([5.0, 5.0]))

    reps = [
        MergeReport(
            "r1", 10.0, "committed", "r2", tuple(se2.compose(T12, [0.1, 0, 0])), 0.97, "edge aaaa", 20.0
        ),
        MergeReport("r1", 31.0, "refined", "r2", tuple(T12), 0.97, "edge cccc supersedes aaaa", 0.0),
        MergeReport("r2", 40.0, "undone", "r1", tuple(se2.inverse(T12)), 0.5, "edge cccc recheck 2/2", 5.0),
    ]
    s = score_merges(reps, lambda robot, stamp: ORIGINS.get(robot), {}, ScoringParams(), met_at=met_at)
    (undone,) = s["undone_details"]
    assert undone["error_m"] == pytest.approx(0.0, abs=1e-9) and not undone["was_false"]
    assert s["undone_right_merges"] == 1


def test_a_merge_right_on_the_maps_it_joined_is_not_false_but_stale_once_they_moved():
    """r2's map right where the robots met when the merge was made; a loop closed later moves
    that part of r2's map 0.5 m (its final trajectory): the merge is judged on the maps it
    joined (not false) and again on the final maps (stale); a merge 0.5 m off on the maps it
    joined is false, and not stale though the maps moved onto it."""
    T12 = true_relative(ORIGINS["r1"], ORIGINS["r2"])
    moved = {"r1": ORIGINS["r1"], "r2": se2.compose(ORIGINS["r2"], [0.5, 0.0, 0.0])}

    def placed(origins):
        return lambda robot, stamp: (origins[robot], np.array([5.0, 5.0]))

    for T, false, stale in ((T12, 0, 1), (se2.compose(T12, [0.5, 0.0, 0.0]), 1, 0)):
        reps = [_report("r1", "r2", "committed", T)]
        s = score_merges(
            reps,
            lambda robot, stamp: ORIGINS.get(robot),
            {},
            ScoringParams(),
            met_at=placed(ORIGINS),
            met_final_at=placed(moved),
        )
        (edge,) = s["edges"]
        assert (s["false_merges"], s["stale_edges"]) == (false, stale)
        assert s["events"][0]["T_robot_peer"] == pytest.approx(list(T))  # the step's transform
        assert edge["final_error_m"] == pytest.approx(0.5 if false == 0 else 0.0, abs=1e-9)
    # r2's end reported how its SLAM moved its anchor nodes (0.5 m back in its frame): the fleet
    # carries the edge there, so on the final maps it is right again and not stale
    committed = MergeReport("r1", 10.0, "committed", "r2", tuple(T12), 0.97, "edge aaaa", 20.0)
    for corrections, stale, final_m in (({("aaaa", "r2"): (-0.5, 0.0, 0.0)}, 0, 0.0), ({}, 1, 0.5)):
        s = score_merges(
            [committed],
            lambda robot, stamp: ORIGINS.get(robot),
            {},
            ScoringParams(),
            met_at=placed(ORIGINS),
            met_final_at=placed(moved),
            corrections=corrections,
        )
        (edge,) = s["edges"]
        assert s["stale_edges"] == stale
        assert edge["final_error_m"] == pytest.approx(final_m, abs=1e-9)
        assert edge["final_committed_error_m"] == pytest.approx(0.5, abs=1e-9)
    unknown = score_merges(
        [_report("r1", "r2", "committed", T12)], lambda r, s: ORIGINS.get(r), {}, ScoringParams()
    )
    assert unknown["edges"][0]["final_error_m"] is None and unknown["stale_edges"] == 0
    # no final trajectory where they met: not judged at b's origin instead
    unplaced = score_merges(
        [_report("r1", "r2", "committed", T12)],
        lambda robot, stamp: moved.get(robot),
        {},
        ScoringParams(),
        met_at=placed(ORIGINS),
        met_final_at=lambda robot, stamp: None,
    )
    assert unplaced["edges"][0]["final_error_m"] is None and unplaced["stale_edges"] == 0


def _status(robot, seq, members):
    return AgentStatus(
        robot,
        seq,
        0.1 * seq,
        "exploring",
        (0, 0, 0),
        (0, 0, 0),
        1,
        1,
        seq,
        0,
        0,
        0.0,
        1.0,
        1,
        min(members),
        tuple(members),
    )


def test_time_to_single_cluster():
    hist = {
        "r1": {
            1: _status("r1", 1, ["r1"]),
            2: _status("r1", 2, ["r1", "r2"]),
            3: _status("r1", 3, ["r1", "r2"]),
        },
        "r2": {1: _status("r2", 1, ["r2"]), 2: _status("r2", 2, ["r2"]), 3: _status("r2", 3, ["r1", "r2"])},
    }
    c = score_clusters(hist, ["r1", "r2"])
    assert c["time_to_single_cluster_s"] == pytest.approx(0.3)
    assert c["final"] == [{"frame": "r1", "members": ["r1", "r2"], "digest": "", "reported_by": ["r1", "r2"]}]


def test_only_robots_in_contact_at_the_end_count_against_convergence():
    from types import SimpleNamespace

    def history(digest):
        return {5: SimpleNamespace(edges_digest="old"), 9: SimpleNamespace(edges_digest=digest)}

    status = {"r1": history("a"), "r2": history("b"), "r3": history("b"), "r4": history("c")}
    contact = {("r1", "r2"): 95.0, ("r2", "r3"): 99.0, ("r1", "r3"): 50.0, ("r1", "r4"): 99.0}
    live = {"r1", "r2", "r3"}  # r4 is dead
    assert disagreeing_in_contact(status, live, contact, end_s=100.0, window_s=10.0) == [["r1", "r2"]]


def test_a_disagreement_in_contact_lasts_until_the_pair_agrees_loses_contact_or_the_run_ends():
    from types import SimpleNamespace

    from orchestrator.scoring.merges import contact_disagreements

    def history(digests, pids=None):
        pids = pids or [1] * len(digests)
        return {
            seq: SimpleNamespace(stamp=0.1 * seq, edges_digest=d, pid=pid)
            for seq, (d, pid) in enumerate(zip(digests, pids, strict=True), 1)
            if d is not None
        }

    #        ticks:   1    2    3    4    5    6    7    8
    status = {
        "r1": history(["a", "b", "b", "b", "c", "c", "d", "d"]),
        "r2": history(["a", "a", "a", "b", "b", "b", "c", "c"]),
    }
    in_contact = {1, 2, 3, 4, 5, 7, 8}  # out of contact at tick 6
    episodes = contact_disagreements(status, {("r1", "r2"): in_contact})
    spans = [
        (round(e["from_s"], 1), round(e["until_s"], 1), e["resolved"], e["interrupted"]) for e in episodes
    ]
    assert spans == [
        (0.2, 0.4, True, False),  # r1's new edge reaches r2 at tick 4
        (0.5, 0.6, False, True),  # contact lost at tick 6 before they agree
        (0.7, 0.8, False, False),  # still different at the end
    ]
    assert contact_disagreements(status, {}) == []  # never in contact: nothing to agree on
    # r2 dies after tick 2 and starts again (a new pid) at tick 6: the time it was dead is no
    # disagreement; its new start's is, until it holds r1's edges
    status = {
        "r1": history(["b", "b", "b", "b", "b", "b", "b", "b"]),
        "r2": history(["a", "a", None, None, None, "c", "c", "b"], pids=[1, 1, 0, 0, 0, 2, 2, 2]),
    }
    episodes = contact_disagreements(status, {("r1", "r2"): set(range(1, 9))})
    spans = [
        (round(e["from_s"], 1), round(e["until_s"], 1), e["resolved"], e["interrupted"]) for e in episodes
    ]
    assert spans == [(0.1, 0.2, False, True), (0.6, 0.8, True, False)]


def test_a_false_view_is_an_episode_from_its_first_status_to_its_last_in_a_row():
    from dataclasses import replace

    from orchestrator.scoring.merges import false_view_episodes, score_views

    T12 = true_relative(ORIGINS["r1"], ORIGINS["r2"])
    off = se2.compose(T12, [0.6, 0.0, 0.0])  # a view 0.6 m off
    views = [T12, off, off, T12, off, off]  # r2's view of its frame in r1's, tick by tick
    r2 = {
        seq: replace(_status("r2", seq, ["r1", "r2"]), T_frame_robot=tuple(T))
        for seq, T in enumerate(views, 1)
    }
    r1 = {seq: _status("r1", seq, ["r1", "r2"]) for seq in r2}  # its own frame: no view to judge
    status = {"r1": r1, "r2": r2}
    origin_at = lambda robot, stamp: ORIGINS.get(robot)  # noqa: E731
    episodes = false_view_episodes(status, origin_at, ScoringParams())
    spans = [
        (e["robot"], e["frame"], round(e["from_s"], 1), round(e["until_s"], 1), e["at_end"]) for e in episodes
    ]
    assert spans == [("r2", "r1", 0.2, 0.3, False), ("r2", "r1", 0.5, 0.6, True)]
    assert all(e["max_error_m"] == pytest.approx(0.6) for e in episodes)
    assert [v["robot"] for v in score_views(status, origin_at, ScoringParams())] == [
        "r2"
    ]  # the last is false
    r2[7] = replace(r2[6], seq=7, stamp=0.7, T_frame_robot=tuple(T12))  # put right at the end
    assert false_view_episodes(status, origin_at, ScoringParams())[-1]["at_end"] is False
    assert score_views(status, origin_at, ScoringParams()) == []


def test_a_view_and_a_merge_are_judged_where_the_maps_meet_when_a_point_is_given():
    """r2's view turned 1.5 deg about a point 30 m from r2's origin: right there, 0.8 m off at
    the origin; false on the origin ruler, not at the point (a replay's relations centroid)."""
    from dataclasses import replace

    from orchestrator.scoring.merges import false_view_episodes, score_views

    T12 = true_relative(ORIGINS["r1"], ORIGINS["r2"])
    meet_b = np.array([30.0, 0.0])  # m, r2's frame
    meet_a = se2.transform_points(T12, meet_b[None])[0]
    turn = math.radians(1.5)
    c, s = math.cos(turn), math.sin(turn)
    about = [meet_a[0] - (c * meet_a[0] - s * meet_a[1]), meet_a[1] - (s * meet_a[0] + c * meet_a[1]), turn]
    view = se2.compose(about, T12)
    r2 = {1: replace(_status("r2", 1, ["r1", "r2"]), T_frame_robot=tuple(view))}
    status = {"r1": {1: _status("r1", 1, ["r1", "r2"])}, "r2": r2}
    origin_at = lambda robot, stamp: ORIGINS.get(robot)  # noqa: E731
    (false,) = score_views(status, origin_at, ScoringParams())
    assert false["error_m"] == pytest.approx(30.0 * 2 * math.sin(turn / 2), rel=1e-6)
    at_point = lambda frame, robot: meet_b if (frame, robot) == ("r1", "r2") else None  # noqa: E731
    assert score_views(status, origin_at, ScoringParams(), at_point) == []
    assert false_view_episodes(status, origin_at, ScoringParams(), at_point) == []
    no_point = lambda frame, robot: None  # noqa: E731
    assert len(score_views(status, origin_at, ScoringParams(), no_point)) == 1
    # a merge committed with that transform: judged where the maps meet, as the view is
    reps = [_report("r1", "r2", "committed", view)]
    origins = lambda robot, stamp: ORIGINS.get(robot)  # noqa: E731
    by_origin = score_merges(reps, origins, {}, ScoringParams())
    at_overlap = score_merges(reps, origins, {}, ScoringParams(), overlap_at=at_point)
    assert by_origin["false_merges"] == 1 and by_origin["edges"][0]["ruler"] == "origin"
    assert at_overlap["false_merges"] == 0 and at_overlap["edges"][0]["ruler"] == "overlap"
    assert at_overlap["edges"][0]["error_m"] == pytest.approx(0.0, abs=1e-9)
