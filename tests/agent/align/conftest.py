"""Shared fixtures of the merge-strategy tests."""

import pytest

from tests.harness.synthmaps import relative, robot_map
from worldsim.floorplan import load_world


@pytest.fixture(scope="module")
def area2():
    return load_world("area2")


@pytest.fixture(scope="module")
def pair(area2):
    """Two partly overlapping maps of area2, each in its own frame (``RobotMap`` each), and
    the true T_a_b."""
    a = robot_map(area2, (10.0, 12.0), 5.0, 40, 1)
    b = robot_map(area2, (12.5, 9.5), 5.0, 40, 2)
    return a, b, relative(a.T_map_world, b.T_map_world)
