"""A shorter hostile campaign (``bench hostile``'s, 10,000 messages) against a secure fleet of
three: no agent crashes or hangs, no robot's state holds an unsigned edge, no false merge,
the stranger without a certificate gets nothing and delivers nothing, and no put on a key
the attacker's access control forbids arrives. Speed and memory are the bench's figures."""

import time

import pytest

from orchestrator.bench.hostile import attacker_name, fleet_figures, run_fleet
from orchestrator.bench.params import HostileBenchParams
from orchestrator.fleet_keys import init_fleet
from tests.integration.conftest import pid_alive
from worldsim.params import WorldParams

pytestmark = pytest.mark.integration

PARAMS = HostileBenchParams(
    messages=10_000, sim_s=40.0, run_timeout_s=240.0, speed=0.0
)  # lockstep: as fast as it goes
TICK_S = WorldParams().tick_s
ROBOTS = [f"r{k}" for k in range(1, PARAMS.robots + 1)]


def test_a_hostile_member_and_a_stranger_break_no_robot(tmp_path):
    fleet = tmp_path / "fleet"
    init_fleet(fleet, [*ROBOTS, attacker_name(PARAMS.robots)])
    (tmp_path / "runs").mkdir()
    result = run_fleet(PARAMS, fleet, tmp_path / "runs" / "attacked", TICK_S)
    figures, attack = fleet_figures(result, ROBOTS), result["attack"]
    assert result["report"] is not None, (tmp_path / "runs" / "attacked").iterdir()
    assert figures["agent_crashes"] == 0 and figures["hangs"] == 0, figures
    assert figures["unsigned_edges_joined"] == 0 and figures["false_merges"] == 0, figures
    assert figures["successful_transformations"] >= 1, "the fleet made no merge under attack"
    # its merges hold: a forged later start of a robot once retired every edge of it
    assert len(figures["final_clusters"]) < len(ROBOTS), figures["final_clusters"]
    assert attack["messages_sent"] == PARAMS.messages, attack
    assert figures["bad_messages_counted"] >= 1000, "the campaign was hardly heard"
    assert figures["signature_rejections"] >= 1, "no forged edge reached a robot's join"
    assert attack["stranger_received"] == 0 and attack["stranger_peers"] == 0, attack
    assert attack["stranger_query_replies"] == 0 and attack["forbidden_query_replies"] == 0, attack
    assert attack["forbidden_sent"] > 0 and attack["forbidden_delivered"] == {}, attack
    assert attack["exit_code"] == 0, "the attacker did not stop on SIGTERM"
    pids = [result["report"]["per_robot"][r]["pid"] for r in ROBOTS]
    deadline = time.monotonic() + 10.0
    while any(map(pid_alive, pids)) and time.monotonic() < deadline:
        time.sleep(0.1)
    assert not any(map(pid_alive, pids)), "an agent outlived its run"
