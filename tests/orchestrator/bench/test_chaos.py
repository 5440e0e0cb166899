"""bench chaos: its scenarios are valid chaos files, and its figures follow from a report."""

import json
import subprocess
import sys

import pytest

from orchestrator.bench.chaos import SCENARIOS, Scenario, figures
from orchestrator.bench.params import CHAOS_SCENARIOS
from protocol.chaos import load_chaos


def test_every_scenario_is_named_and_is_a_valid_chaos_file(tmp_path):
    assert tuple(s.name for s in SCENARIOS) == CHAOS_SCENARIOS
    for s in SCENARIOS:
        if s.actions:
            path = tmp_path / f"{s.name}.json"
            path.write_text(json.dumps({"action": list(s.actions)}))
            assert load_chaos(path, [f"r{k}" for k in range(1, s.robots + 1)]).action


def _report(final, merges=(), events=(), exit_codes=None, agreed=None, disagreeing=()):
    return {
        "exit_codes": exit_codes or {"world": 0, "r1": 0, "r2": 0, "r3": -9},
        "clusters": {
            "final": final,
            "false_views": [],
            "agreed_since_s": agreed,
            "disagreeing_in_contact": list(disagreeing),
        },
        "merges": {
            "events": [{"kind": "committed", "robot": a, "peer": b, "stamp": t} for a, b, t in merges],
            "false_merges": 0,
        },
        "events": [{"kind": k, "who": w, "t_s": t} for k, w, t in events],
        "per_robot": {
            r: {"max_rss_mb": 100.0 + i, "vetoed_edges": i} for i, r in enumerate(("r1", "r2", "r3"))
        },
        "time_to_coverage_s": {"0.9": 50.0, "0.95": 70.0},
        "sim_time_s": 90.0,
    }


def test_figures_of_a_run_where_a_dead_robot_left_and_the_rest_agree():
    final = [
        {"members": ["r1", "r2", "r3"], "reported_by": ["r1", "r2"]},  # r3 is dead: its last view differs
        {"members": ["r3"], "reported_by": ["r3"]},
    ]
    rep = _report(final, merges=[("r1", "r2", 10.0), ("r2", "r3", 12.0)], events=[("died", "r3", 20.0)])
    f = figures(rep, Scenario("x", "", 3))
    assert f["converged"] and f["all_agree"] and f["lost_committed_edges"] == 0 and f["vetoed_edges"] == 2
    assert f["max_rss_mb"] == 102.0 and f["time_to_converge_after_heal_s"] is None
    assert f["longest_false_view_s"] == 0.0
    rep["clusters"]["false_view_episodes"] = [
        {"robot": "r2", "from_s": 14.0, "until_s": 34.5},  # a wrong edge until it was undone
        {"robot": "r3", "from_s": 40.0, "until_s": 41.0},
    ]
    assert figures(rep, Scenario("x", "", 3))["longest_false_view_s"] == 20.5


def test_figures_count_disagreement_and_a_lost_edge():
    final = [{"members": ["r1", "r2"], "reported_by": ["r1"]}, {"members": ["r2"], "reported_by": ["r2"]}]
    rep = _report(
        final,
        merges=[("r1", "r2", 10.0)],
        events=[("healed", "r1/r2", 50.0), ("healed", "r1/r2", 80.0)],
        exit_codes={"world": 0, "r1": 0, "r2": 0},
        agreed=95.0,
    )
    f = figures(rep, Scenario("x", "", 2))
    assert f["converged"] and not f["all_agree"]  # they disagree, but were out of contact
    assert f["lost_committed_edges"] == 1 and f["time_to_converge_after_heal_s"] == 15.0
    in_contact = _report(final, exit_codes={"world": 0, "r1": 0, "r2": 0}, disagreeing=[["r1", "r2"]])
    assert not figures(in_contact, Scenario("x", "", 2))["converged"]
    # an edge of an incarnation that restarted after it is not lost
    restarted = _report(
        final,
        merges=[("r1", "r2", 10.0)],
        events=[("restarted", "r2", 40.0)],
        exit_codes={"world": 0, "r1": 0, "r2": 0},
    )
    assert figures(restarted, Scenario("x", "", 2))["lost_committed_edges"] == 0


def test_a_late_joiner_is_in_when_every_live_robot_reports_its_view_and_the_view_holds_them_all():
    final = [{"members": ["r1", "r2", "r3"], "reported_by": ["r1", "r2", "r3"]}]
    merges = [("r1", "r2", 10.0), ("r3", "r1", 52.0), ("r2", "r3", 55.0)]
    events = [("spawned", "r3", 40.0)]
    codes = {"world": 0, "r1": 0, "r2": 0, "r3": 0}
    f = figures(_report(final, merges, events, codes, agreed=58.0), Scenario("x", "", 2, joiner="r3"))
    assert f["joined"] and f["time_to_join_s"] == 12.0 and f["time_to_converge_after_join_s"] == 18.0
    apart = [
        {"members": ["r1", "r2"], "reported_by": ["r1", "r2"]},
        {"members": ["r3"], "reported_by": ["r3"]},
    ]
    f = figures(_report(apart, merges[:1], events, codes), Scenario("x", "", 2, joiner="r3"))
    assert not f["joined"] and f["time_to_join_s"] is None and f["time_to_converge_after_join_s"] is None


@pytest.mark.integration
def test_bench_chaos_runs_a_scenario_and_writes_its_table(tmp_path):
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "orchestrator.cli",
            "bench",
            "chaos",
            "--runs",
            "1",
            "--scenarios",
            "kill",
            "--out",
            str(tmp_path),
        ],
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    rep = json.loads((tmp_path / "report.json").read_text())
    kill = rep["scenarios"]["kill"]
    assert kill["orphans"] == [0] and kill["converged"] == [True] and kill["false_merges_in_views"] == [0]
    assert "| kill | true |" in (tmp_path / "tables.md").read_text()


def test_a_false_merge_undone_is_not_in_the_views_and_an_undone_right_one_is_counted():
    final = [{"members": ["r1", "r2"], "reported_by": ["r1", "r2"]}]
    rep = _report(final, merges=[("r1", "r2", 10.0)], exit_codes={"world": 0, "r1": 0, "r2": 0})
    rep["merges"]["false_merges"] = 2
    rep["merges"]["undone_details"] = [{"was_false": True}, {"was_false": False}]
    rep["merges"]["undone_right_merges"] = 1
    f = figures(rep, Scenario("x", "", 2))
    assert f["false_merges_in_views"] == 1 and f["undone_edges"] == 2 and f["undone_right_merges"] == 1


def test_the_wrong_merge_scenario_writes_its_plant_as_a_params_file(tmp_path):
    from agent.core.meeting.params import MeetingParams
    from orchestrator.bench.chaos import _params_file
    from protocol.params import overlaid, read_params_file

    (s,) = [s for s in SCENARIOS if s.name == "wrong-merge"]
    table = read_params_file(_params_file(s, tmp_path))
    plant = overlaid(MeetingParams(), table["agent"]["meeting"]).plant
    assert plant.pair == "r1:r2" and plant.offset_x_m == 1.0


def test_an_undone_edge_whose_ends_split_is_not_lost():
    final = [{"members": ["r1"], "reported_by": ["r1"]}, {"members": ["r2"], "reported_by": ["r2"]}]
    rep = _report(final, merges=[("r1", "r2", 10.0)], exit_codes={"world": 0, "r1": 0, "r2": 0})
    rep["merges"]["events"][0]["reason"] = "edge 0123456789abcdef"
    assert figures(rep, Scenario("x", "", 2))["lost_committed_edges"] == 1
    rep["merges"]["events"].append(
        {
            "kind": "undone",
            "robot": "r2",
            "peer": "r1",
            "stamp": 30.0,
            "reason": "edge 0123456789abcdef recheck 2/2: wall contradictions 0.5 > 0.2",
        }
    )
    assert figures(rep, Scenario("x", "", 2))["lost_committed_edges"] == 0


def test_the_longest_disagreement_in_contact_is_counted_over_the_run_and_after_the_heal():
    final = [{"members": ["r1", "r2"], "reported_by": ["r1", "r2"]}]
    rep = _report(final, exit_codes={"world": 0, "r1": 0, "r2": 0}, events=[("healed", "r1/r2", 50.0)])
    rep["clusters"]["contact_disagreements"] = [
        {"pair": ["r1", "r2"], "from_s": 10.0, "until_s": 14.0, "resolved": True, "interrupted": False},
        {"pair": ["r1", "r2"], "from_s": 49.0, "until_s": 51.5, "resolved": True, "interrupted": False},
    ]
    f = figures(rep, Scenario("x", "", 2))
    assert f["longest_disagreement_in_contact_s"] == 4.0
    assert f["longest_disagreement_in_contact_after_heal_s"] == 2.5
