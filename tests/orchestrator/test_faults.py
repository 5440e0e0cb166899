"""The orchestrator's link faults and spawns: what a chaos action asks of the world."""

import math

import pytest

from orchestrator.faults import describe, link_fault, load_fleet_chaos
from protocol.chaos import control_action
from protocol.params import ParamsError
from worldsim.floorplan import load_world


def test_a_partition_is_one_fault_whose_pairs_cross_its_sides_for_its_time():
    fault = link_fault(control_action("partition", "r1,r2/r3,r4", 60.0, 0.0, ()), at_s=21.9)
    assert (fault.kind, fault.loss, fault.from_s, fault.until_s) == ("partition", 1.0, 21.9, 81.9)
    assert set(fault.pairs()) == {("r1", "r3"), ("r1", "r4"), ("r2", "r3"), ("r2", "r4")}
    assert describe(fault) == ("r1,r2/r3,r4", "loss 1 from 21.9 s until 81.9 s")


def test_a_cut_is_a_loss_of_one_and_a_loss_without_for_is_open():
    cut = link_fault(control_action("cut", "r1:r2", 5.0, 0.0, ()), at_s=2.0)
    assert (cut.side_a, cut.side_b, cut.loss, cut.until_s) == (("r1",), ("r2",), 1.0, 7.0)
    loss = link_fault(control_action("loss", "r2:r3", 0.0, 0.3, ()), at_s=4.0)
    assert loss.loss == 0.3 and math.isinf(loss.until_s)
    assert describe(loss) == ("r2/r3", "loss 0.3 from 4 s")


@pytest.mark.parametrize(
    "pose, plan, needle",
    [
        ("[0, 0, 0]", "area1", "action[1].pose: (0, 0) is in a wall (0.00 m from one"),
        ("[-30, 5, 0]", "area1", "action[1].pose: (-30, 5) is outside area1"),
        ("[13.5, 9, 0]", None, "action[1].do: a log replay plays the log's robots only"),
    ],
)
def test_a_spawn_where_no_robot_can_stand_is_one_line_naming_its_pose(tmp_path, pose, plan, needle):
    path = tmp_path / "s.toml"
    path.write_text(
        '[[action]]\nat_s = 1\ndo = "kill"\nrobot = "r1"\n\n'
        f'[[action]]\nat_s = 2\ndo = "spawn"\nrobot = "r3"\npose = {pose}\n'
    )
    with pytest.raises(ParamsError) as err:
        load_fleet_chaos(path, ["r1", "r2"], load_world(plan) if plan else None)
    assert needle in str(err.value) and str(path) in str(err.value) and "\n" not in str(err.value)
    path.write_text('[[action]]\nat_s = 2\ndo = "spawn"\nrobot = "r3"\npose = [13.5, 9, 0]\n')
    assert load_fleet_chaos(path, ["r1", "r2"], load_world("area1")).action[0].robot == "r3"


def test_a_world_restart_is_refused_in_a_log_replay(tmp_path):
    path = tmp_path / "s.json"
    path.write_text('{"action": [{"at_s": 5, "do": "restart", "robot": "world"}]}')
    with pytest.raises(ParamsError) as err:
        load_fleet_chaos(path, ["r1", "r2"], None)
    needle = "action[0].robot: a log replay plays its log from the start, no world restart"
    assert needle in str(err.value) and "\n" not in str(err.value)
    assert load_fleet_chaos(path, ["r1", "r2"], load_world("area1")).action[0].restarts_world
