"""What a run is made of before it starts: the run's own defaults, a replay's, a bench's, and
the invariants a replay keeps whatever its params say."""

import math

from orchestrator.params import fleet_defaults
from protocol.run import RunParams


def test_a_process_alone_runs_in_real_time_and_a_fleet_in_lockstep():
    assert RunParams().lockstep is False
    assert fleet_defaults().run.lockstep is True and fleet_defaults(replay=True).run.lockstep is True


def test_a_replay_plays_its_whole_log_as_one_driven_robot_with_sparse_snapshots():
    run, agent = fleet_defaults(replay=True).run, fleet_defaults(replay=True).agent
    assert run.robots == 1 and run.max_sim_time_s == math.inf
    assert run.map_every_s > fleet_defaults().run.map_every_s == RunParams().map_every_s == 2.0
    assert agent.meeting.mode == "single" and agent.robot.drive is False
    assert fleet_defaults().agent.robot.drive is True and fleet_defaults().run.max_sim_time_s == 1800.0
