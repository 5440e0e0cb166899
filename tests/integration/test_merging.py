"""Map merging between real agent processes on loopback (clustered mode; lockstep, and once
in real time, where the agents run their merge jobs on a worker thread)."""

import json
import subprocess
import sys

import pytest

from orchestrator.run import EXIT_NOT_COMPLETED

pytestmark = pytest.mark.integration


def _run(tmp_path, robots, seed, sim_s, *extra, pacing=("--lockstep",)):
    out = tmp_path / "run"
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "orchestrator.cli",
            "run",
            "--world",
            "area1",
            "--robots",
            str(robots),
            "--seed",
            str(seed),
            "--mode",
            "clustered",
            *pacing,
            "--max-sim-time",
            str(sim_s),
            "--until-coverage",
            "1.0",
            "--out",
            str(out),
            *extra,
        ],
        capture_output=True,
        text=True,
        timeout=900,
    )
    assert proc.returncode == EXIT_NOT_COMPLETED, proc.stderr[-3000:]  # ended by the sim time limit
    return json.loads((out / "report.json").read_text()), out


def _one_cluster(rep, robots):
    final = rep["clusters"]["final"]
    assert len(final) == 1, final  # every robot reports the same cluster ...
    c = final[0]
    assert c["members"] == robots and c["frame"] == robots[0] and c["reported_by"] == robots
    assert c["digest"]  # ... with the same digest


def test_two_robots_merge_under_30_percent_loss(tmp_path):
    rep, out = _run(tmp_path, 2, 1, 150, "--radio-loss", "0.3")
    m = rep["merges"]
    assert m["successful_transformations"] >= 1 and m["false_merges"] == 0, m
    assert m["merge_error_m"] < 0.25
    _one_cluster(rep, ["r1", "r2"])
    assert rep["clusters"]["time_to_single_cluster_s"] is not None
    assert all(b > 0 for b in m["radio_bytes"].values())
    assert (out / "maps" / "cluster-r1.pgm").stat().st_size > 0


def test_two_robots_merge_in_real_time(tmp_path):
    """Not lockstep: the merge jobs run beside the scan loop and their results land ticks
    later. Both robots end in one membership; in real time a re-alignment one end commits
    in the run's last moment may not have reached the other end when the run stops (no
    barrier ends a real-time run), so the edge digests may differ there, the members not."""
    rep, _ = _run(tmp_path, 2, 1, 150, pacing=("--speed", "3"))
    m = rep["merges"]
    assert m["successful_transformations"] >= 1 and m["false_merges"] == 0, m
    assert m["merge_error_m"] < 0.25
    final = rep["clusters"]["final"]
    assert {tuple(c["members"]) for c in final} == {("r1", "r2")}, final
    assert sorted(r for c in final for r in c["reported_by"]) == ["r1", "r2"]
    if len(final) > 1:  # two digests of one membership: a re-alignment in flight at the end
        assert m["realignments"] >= 1, m


def test_three_robots_end_in_one_cluster(tmp_path):
    rep, _ = _run(tmp_path, 3, 2, 240)
    m = rep["merges"]
    assert m["false_merges"] == 0, m
    assert m["successful_transformations"] >= 2  # a spanning tree of 3 robots needs 2 merges
    _one_cluster(rep, ["r1", "r2", "r3"])
    # each end of each standing edge reported how its SLAM moved the edge's anchor nodes, and
    # the edges carried so lie within the false-merge bound on the final maps
    standing = [e for e in m["edges"] if e["standing"]]
    assert len(standing) >= 2 and m["stale_edges"] == 0, m
    for e in standing:
        for end in (e["a"], e["b"]):
            assert e["edge_id"] in rep["per_robot"][end]["anchor_corrections"], (end, e)
        assert e["final_error_m"] is not None and e["final_error_m"] < 0.25, e


def test_single_mode_sends_nothing(tmp_path):
    out = tmp_path / "run"
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "orchestrator.cli",
            "run",
            "--robots",
            "2",
            "--mode",
            "single",
            "--lockstep",
            "--max-sim-time",
            "20",
            "--until-coverage",
            "1.0",
            "--out",
            str(out),
        ],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert proc.returncode == EXIT_NOT_COMPLETED, proc.stderr[-2000:]
    rep = json.loads((out / "report.json").read_text())
    assert rep["merges"]["data_exchanges"] == 0
    assert rep["merges"]["radio_bytes"] == {"r1": 0, "r2": 0}
    assert len(rep["clusters"]["final"]) == 2


# With seed 1 in area1 the merge runs the same way every time (lockstep, deterministic). An
# uncut run gives its timeline: r2 verifies and sends its verdict at `verified`, which
# reaches r1 one tick (0.1 s) later; r1 commits at `committed`, which reaches r2 one tick
# later. A frame is gated with the receiver's link row of the tick it is heard in, so a cut
# starting half a tick after a send stops that frame.
def _events(rep, kind):
    return [e for e in rep["merges"]["events"] if e["kind"] == kind]


@pytest.fixture(scope="module")
def timeline(tmp_path_factory):
    rep, _ = _run(tmp_path_factory.mktemp("uncut"), 2, 1, 60)
    verified, committed = _events(rep, "verified"), _events(rep, "committed")
    # the merge's verdict and commit (later verdicts are on re-alignments of its edge)
    assert verified[0]["robot"] == "r2" and [e["robot"] for e in committed] == ["r1"]
    assert verified[0]["stamp"] < committed[0]["stamp"] < verified[0]["stamp"] + 1.0
    return verified[0]["stamp"], committed[0]["stamp"]


def test_a_cut_before_the_verdict_arrives_leaves_both_unmerged(tmp_path, timeline):
    verified, _ = timeline
    rep, _ = _run(tmp_path, 2, 1, verified + 28.0, "--cut", f"r1:r2:{verified + 0.05:.2f}:1000")
    assert [e["robot"] for e in _events(rep, "verified")] == ["r2"]  # r2 did verify ...
    assert _events(rep, "committed") == []  # ... but nobody committed
    final = rep["clusters"]["final"]
    assert sorted(c["members"] for c in final) == [["r1"], ["r2"]], final


def test_a_cut_after_the_commit_heals_when_contact_returns(tmp_path, timeline):
    _, committed = timeline
    rep, _ = _run(
        tmp_path, 2, 1, committed + 48.0, "--cut", f"r1:r2:{committed + 0.05:.2f}:{committed + 18:.2f}"
    )
    assert [e["robot"] for e in _events(rep, "committed")] == ["r1"]
    _one_cluster(rep, ["r1", "r2"])


def test_a_wrong_merge_planted_between_processes_is_undone_by_its_ends_rechecks(tmp_path):
    """r1 and r2 commit a merge planted 1 m off (agent.meeting.plant: the verifier accepts it
    whatever its maps say). No cycle can catch it; the ends' rechecks after the commit do:
    two disagreeing rechecks 10 s apart undo it, every view drops it, and no final view is
    false."""
    plant = tmp_path / "plant.toml"
    plant.write_text('[agent.meeting.plant]\npair = "r1:r2"\noffset_x_m = 1.0\n')
    rep, _ = _run(tmp_path, 2, 1, 80, "--params", str(plant))
    m = rep["merges"]
    committed = _events(rep, "committed")
    assert committed and m["false_merges"] >= 1, m  # the planted merge was committed ...
    assert m["undone"] >= 1 and m["undone_right_merges"] == 0, m["undone_details"]  # ... and undone
    undone = m["undone_details"][0]
    assert undone["was_false"] and 0.9 < undone["error_m"] < 1.1
    recheck = rep["params"]["agent"]["meeting"]["recheck"]
    assert undone["stamp"] - committed[0]["stamp"] <= 2 * recheck["period_s"] + 2 * recheck["poll_period_s"]
    assert rep["clusters"]["false_views"] == []
    assert all(p["rechecks"] >= 1 for p in rep["per_robot"].values())  # both ends rechecked


def test_a_passthrough_radio_hears_what_the_worlds_link_table_would_drop(tmp_path):
    """--radio passthrough (real robots: no world's link table): with a 0.5 m radio range the
    gate drops every frame of the pair, so no exchange; passthrough hears them, and the pair
    merges. Real-time pacing is not needed: the agents just wait for no link row."""
    rep, _ = _run(tmp_path / "gate", 2, 1, 80, "--radio-range", "0.5")
    assert rep["merges"]["data_exchanges"] == 0, rep["merges"]
    rep, out = _run(tmp_path / "pass", 2, 1, 80, "--radio-range", "0.5", "--radio", "passthrough")
    m = rep["merges"]
    assert m["successful_transformations"] >= 1 and m["false_merges"] == 0, m
    _one_cluster(rep, ["r1", "r2"])
    assert all(p["bad_messages"] == 0 for p in rep["per_robot"].values())
