"""Chaos scenario files: what they say, and one line naming the field when they are wrong."""

import json

import pytest

from protocol.chaos import ChaosAction, control_action, load_chaos, unknown_robots_problem
from protocol.params import ParamsError

ROBOTS = ["r1", "r2", "r3"]
GOOD = """
[[action]]
at_s = 30.0
do = "freeze"
robot = "r2"
for_s = 10.0

[[action]]
at_s = 5
do = "cut"
robot = "r1"
peer = "r3"
for_s = 60.0

[[action]]
at_s = 12.5
do = "kill"
robot = "r3"
"""


def test_a_scenario_gives_the_orchestrator_its_actions_by_time(tmp_path):
    path = tmp_path / "s.toml"
    path.write_text(GOOD)
    s = load_chaos(path, ROBOTS)
    assert [(a.at_s, a.do, a.robot) for a in s.by_time()] == [
        (5.0, "cut", "r1"),
        (12.5, "kill", "r3"),
        (30.0, "freeze", "r2"),
    ]
    assert s.by_time()[0].link_sides() == (("r1",), ("r3",)) and s.by_time()[0].for_s == 60.0
    as_json = tmp_path / "s.json"
    as_json.write_text(json.dumps({"action": [{"at_s": 12.5, "do": "kill", "robot": "r3"}]}))
    assert load_chaos(as_json, ROBOTS).by_time() == (ChaosAction(12.5, "kill", "r3"),)


@pytest.mark.parametrize(
    "text, needle",
    [
        ('[[action]]\nat_s = 1\ndo = "kil"\nrobot = "r1"\n', "action[0]"),
        ('[[action]]\nat_s = 1\ndo = "freeze"\nrobot = "r1"\n', "for_s"),
        ('[[action]]\nat_s = 1\ndo = "cut"\nrobot = "r1"\nfor_s = 3\n', "peer"),
        (
            '[[action]]\nat_s = 1\ndo = "kill"\nrobot = "r9"\n',
            "action[0].robot: 'r9' is not a robot of this run",
        ),
        ('[[action]]\nat_s = -1\ndo = "kill"\nrobot = "r1"\n', "at_s"),
        ('[[action]]\nat_s = 1\ndo = "kill"\nrobto = "r1"\n', "robto: no such field in ChaosAction"),
        ('[[action]]\nat_s = "soon"\ndo = "kill"\nrobot = "r1"\n', "action[0].at_s: expected a number"),
        ("[[action]\n", "s.toml: "),
        ("[wrong]\n", "wrong: no such field in ChaosScenario"),
        ('[[action]]\ndo = "spawn"\nrobot = "r2"\npose = [1, 2, 0]\n', "action[0].robot: 'r2' is a robot"),
        ('[[action]]\ndo = "spawn"\nrobot = "r5"\n', "pose: a spawn needs [x, y, theta]"),
        ('[[action]]\ndo = "spawn"\nrobot = "r 5"\npose = [1, 2, 0]\n', "robot: robot id must match"),
        ('[[action]]\ndo = "loss"\nrobot = "r1"\npeer = "r2"\nloss = 1.5\n', "loss must be <= 1"),
        ('[[action]]\ndo = "loss"\nrobot = "r1"\npeer = "r2"\n', "loss: a loss needs its fraction"),
        ('[[action]]\ndo = "partition"\nsides = "r1,r2/r3"\n', "for_s: a partition needs for_s > 0"),
        ('[[action]]\ndo = "partition"\nsides = "r1r2"\nfor_s = 9\n', "sides: expected sides A,B/C,D"),
        ('[[action]]\ndo = "partition"\nsides = "r1,r2/r2"\nfor_s = 9\n', "sides: a robot on both sides"),
        ('[[action]]\ndo = "partition"\nsides = "r1/r9"\nfor_s = 9\n', "action[0].sides: 'r9' is not"),
    ],
)
def test_a_bad_scenario_is_one_line_naming_the_field(tmp_path, text, needle):
    path = tmp_path / "s.toml"
    path.write_text(text)
    with pytest.raises(ParamsError) as err:
        load_chaos(path, ROBOTS)
    message = str(err.value)
    assert needle in message and "\n" not in message and str(path) in message, message


def test_a_scenario_is_toml_or_json(tmp_path):
    path = tmp_path / "s.yaml"
    path.write_text("action: []\n")
    with pytest.raises(ParamsError, match="a chaos scenario is .toml or .json"):
        load_chaos(path, ROBOTS)


LATE = """
[[action]]
at_s = 40.0
do = "spawn"
robot = "r4"
pose = [1.0, 2.0, 0.5]

[[action]]
at_s = 50.0
do = "partition"
sides = "r1,r2/r3,r4"
for_s = 60.0

[[action]]
at_s = 45.0
do = "loss"
robot = "r4"
peer = "r1"
loss = 0.3
"""


def test_a_spawned_robot_can_be_named_by_the_actions_after_its_spawn(tmp_path):
    path = tmp_path / "s.toml"
    path.write_text(LATE)
    s = load_chaos(path, ROBOTS)
    assert [a.do for a in s.by_time()] == ["spawn", "loss", "partition"]
    spawn, loss, partition = s.by_time()
    assert spawn.pose == (1.0, 2.0, 0.5) and loss.loss == 0.3 and loss.for_s == 0.0
    assert partition.link_sides() == (("r1", "r2"), ("r3", "r4")) and loss.link_sides() == (("r4",), ("r1",))
    early = tmp_path / "early.toml"
    early.write_text(LATE.replace("at_s = 45.0", "at_s = 30.0"))  # r4 before its spawn
    with pytest.raises(ParamsError, match=r"action\[2\].robot: 'r4' is not a robot of this run"):
        load_chaos(early, ROBOTS)


@pytest.mark.parametrize(
    "args, needle",
    [
        (("cut", "r1r2", 60.0, 0.0, ()), "PAIR: expected a pair A:B, got 'r1r2'"),
        (("cut", "r1:r1", 60.0, 0.0, ()), "PAIR: a pair needs two robots"),
        (("cut", "r1:r2", 0.0, 0.0, ()), "for_s: a cut needs for_s > 0"),
        (("loss", "r1:r2", 0.0, 1.2, ()), "loss must be <= 1"),
        (("loss", "r1:r2", 0.0, -0.1, ()), "loss must be >= 0"),
        (("partition", "r1,r2:r3", 60.0, 0.0, ()), "SIDES: expected sides A,B/C,D"),
        (("partition", "r1,r2/r3,r4", 0.0, 0.0, ()), "for_s: a partition needs for_s > 0"),
        (("freeze", "r2", 0.0, 0.0, ()), "for_s: a freeze needs for_s > 0"),
        (("kill", "r2/r3", 0.0, 0.0, ()), "ROBOT: robot id must match"),
    ],
)
def test_a_bad_control_command_is_one_line_naming_the_field(args, needle):
    with pytest.raises(ParamsError) as err:
        control_action(*args)
    assert needle in str(err.value) and "\n" not in str(err.value), str(err.value)


def test_control_commands_are_the_chaos_actions_they_name():
    assert control_action("partition", "r1,r2/r3,r4", 60.0, 0.0, ()).link_sides() == (
        ("r1", "r2"),
        ("r3", "r4"),
    )
    loss = control_action("loss", "r1:r3", 0.0, 0.3, ())
    assert (loss.robot, loss.peer, loss.loss, loss.for_s) == ("r1", "r3", 0.3, 0.0)
    spawn = control_action("spawn", "r5", 0.0, 0.0, (1.0, 2.0, 0.0))
    assert unknown_robots_problem(spawn, ROBOTS) is None
    assert "is a robot of this run" in unknown_robots_problem(
        control_action("spawn", "r1", 0, 0, (0, 0, 0)), ROBOTS
    )
    assert "'r9' is not" in unknown_robots_problem(control_action("cut", "r1:r9", 5.0, 0.0, ()), ROBOTS)


def test_a_restart_of_the_world_is_a_restart_naming_the_world(tmp_path):
    path = tmp_path / "s.json"
    path.write_text(json.dumps({"action": [{"at_s": 40, "do": "restart", "robot": "world"}]}))
    (action,) = load_chaos(path, ROBOTS).action
    assert action.restarts_world and (action.at_s, action.do, action.robot) == (40.0, "restart", "world")
    assert not ChaosAction(1.0, "restart", "r2").restarts_world
    taken = control_action("restart", "world", 0.0, 0.0, ())
    assert taken.restarts_world and unknown_robots_problem(taken, ROBOTS) is None


@pytest.mark.parametrize(
    "action, needle",
    [
        (
            {"do": "kill", "robot": "world"},
            "action[0]: ChaosAction: robot: only a restart takes the world, not a kill",
        ),
        ({"do": "start", "robot": "world"}, "robot: only a restart takes the world, not a start"),
        ({"do": "freeze", "robot": "world", "for_s": 5}, "robot: only a restart takes the world"),
        ({"do": "restart", "robot": "wor ld"}, "robot: robot id must match"),
        ({"do": "restart"}, "robot: name the robot"),
        (
            {"do": "spawn", "robot": "world", "pose": [1, 2, 0]},
            "robot: only a restart takes the world, not a spawn",
        ),
        ({"do": "cut", "robot": "r1", "peer": "world", "for_s": 5}, "action[0].peer: 'world' is not a robot"),
        ({"do": "restart", "robot": "world", "at_s": -1}, "at_s"),
    ],
)
def test_a_bad_world_restart_is_one_line_naming_the_field(tmp_path, action, needle):
    path = tmp_path / "s.json"
    path.write_text(json.dumps({"action": [action]}))
    with pytest.raises(ParamsError) as err:
        load_chaos(path, ROBOTS)
    message = str(err.value)
    assert needle in message and "\n" not in message and str(path) in message, message


def test_ctl_restarts_the_world_by_its_name_and_nothing_else_of_it():
    with pytest.raises(ParamsError) as err:
        control_action("kill", "world", 0.0, 0.0, ())
    assert str(err.value) == "robot: only a restart takes the world, not a kill"
