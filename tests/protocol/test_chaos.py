"""Chaos scenario files: what they say, and one line naming the field when they are wrong."""

import json

import pytest

from protocol.chaos import ChaosAction, load_chaos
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


def test_a_scenario_gives_the_world_its_cuts_and_the_orchestrator_its_actions_by_time(tmp_path):
    path = tmp_path / "s.toml"
    path.write_text(GOOD)
    s = load_chaos(path, ROBOTS)
    assert s.cuts() == (("r1", "r3", 5.0, 65.0),)
    assert [(a.at_s, a.do, a.robot) for a in s.process_actions()] == [
        (12.5, "kill", "r3"),
        (30.0, "freeze", "r2"),
    ]
    as_json = tmp_path / "s.json"
    as_json.write_text(json.dumps({"action": [{"at_s": 12.5, "do": "kill", "robot": "r3"}]}))
    assert load_chaos(as_json, ROBOTS).process_actions() == (ChaosAction(12.5, "kill", "r3"),)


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
