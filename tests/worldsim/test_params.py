"""The world's params: chaos cuts are checked the same way from a flag and from a file."""

import argparse
import math

import pytest

from protocol.params import ParamsError, overlaid
from worldsim.params import WorldParams, link_cut


def test_a_cut_flag_reads_robots_and_a_time_window():
    assert link_cut("r1:r2:30:90") == ("r1", "r2", 30.0, 90.0)
    for bad, needle in (
        ("r1:r2:30", "A:B:FROM:UNTIL"),
        ("r1:r2:x:90", "must be seconds"),
        ("r1:r2:90:30", "0 <= FROM < UNTIL"),
        ("r 1:r2:3:9", "robot id"),
    ):
        with pytest.raises(argparse.ArgumentTypeError, match=needle):
            link_cut(bad)


def test_cuts_from_a_file_obey_the_same_rule():
    assert overlaid(WorldParams(), {"cuts": [["r1", "r2", 1, math.inf]]}).cuts == (
        ("r1", "r2", 1.0, math.inf),
    )
    for cut, needle in ((["r1", "r2", 5, 2], "0 <= FROM < UNTIL"), (["r1", "bad id", 1, 2], "robot id")):
        with pytest.raises(ParamsError, match=needle):
            overlaid(WorldParams(), {"cuts": [cut]}, "world")
