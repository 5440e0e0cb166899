"""Command-line flags that set params fields (protocol.flags): defaults, choices and bounds come
from the dataclass, given flags overlay the sections, absent ones leave them alone."""

import argparse
from dataclasses import dataclass

import pytest

from protocol.flags import Flag, add_flags, flag_table, with_flags
from protocol.params import Params, ParamsError, non_negative, one_of, positive, require


@dataclass(frozen=True)
class Link(Params):
    loss: float = non_negative(0.02)
    names: tuple[str, ...] = ("a", "b")
    cuts: tuple[tuple[str, float], ...] = ()


@dataclass(frozen=True)
class Run(Params):
    mode: str = one_of("fast", ("fast", "slow"))
    speed: float = positive(1.0)
    lockstep: bool = True
    lo_s: float = positive(1.0)
    hi_s: float = positive(2.0)
    link: Link = Link()

    def check(self):
        require(self.lo_s <= self.hi_s, "need lo_s <= hi_s")


def _cut(text):
    name, t = text.split(":")
    return (name, float(t))


FLAGS = (
    Flag("--mode", "run.mode", "how fast"),
    Flag(
        "--speed",
        "run.speed",
        "times real time",
        metavar="X",
        also=(("run.lockstep", False),),
        show_default=False,
    ),
    Flag("--lockstep", "run.lockstep", "in lockstep", const=True),
    Flag("--lo", "run.lo_s", "low", metavar="S"),
    Flag("--loss", "run.link.loss", "loss", metavar="P"),
    Flag("--names", "run.link.names", "names", metavar="N", many=True),
    Flag("--cut", "run.link.cuts", "a cut", metavar="NAME:T", parse=_cut, repeat=True),
)
ROOTS = {"run": Run()}


class _Parser(argparse.ArgumentParser):
    def error(self, message):
        raise ValueError(message)


def _parse(*argv):
    p = _Parser()
    add_flags(p, FLAGS, ROOTS)
    return p, p.parse_args(argv)


def test_flags_given_overlay_the_sections_and_absent_ones_leave_them():
    _, args = _parse("--speed", "2.5", "--loss", "0.5", "--names", "x", "y", "--cut", "r1:3", "--cut", "r2:4")
    sections = with_flags(ROOTS, args, FLAGS)
    run = sections["run"]
    assert run.speed == 2.5 and run.lockstep is False  # --speed also turns lockstep off
    assert (
        run.link.loss == 0.5 and run.link.names == ("x", "y") and run.link.cuts == (("r1", 3.0), ("r2", 4.0))
    )
    assert run.mode == "fast" and run.lo_s == 1.0  # not given: as before
    assert with_flags(ROOTS, _parse()[1], FLAGS) == ROOTS
    assert flag_table(_parse("--lockstep")[1], FLAGS) == {"run": {"lockstep": True}}


def test_help_shows_the_dataclass_defaults_and_choices():
    text = _parse()[0].format_help()
    assert "{fast,slow}" in text and "(default fast)" in text
    assert "(default 0.02)" in text and "(default a, b)" in text and "(default none)" in text
    assert "(default 1)" not in text.split("--speed")[1].split("--lockstep")[0]  # show_default=False


def test_bad_values_are_refused_by_the_field_s_own_bounds():
    for argv, message in (
        (("--speed", "0"), "must be > 0, got 0"),
        (("--speed", "fast"), "invalid float value: 'fast'"),
        (("--speed", "nan"), "must be a number"),
        (("--mode", "medium"), "invalid choice"),
        (("--loss", "-1"), "must be >= 0"),
    ):
        with pytest.raises(ValueError, match=message):
            _parse(*argv)
    _, args = _parse("--lo", "3")  # each value is fine alone; together they break the rule
    with pytest.raises(ParamsError, match="need lo_s <= hi_s"):
        with_flags(ROOTS, args, FLAGS)
