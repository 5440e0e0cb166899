"""argparse value types shared by every process's command line."""

from __future__ import annotations

import argparse

from protocol.schema import robot_id


def positive(kind):
    """A parser of a positive ``kind`` (int or float) for ``type=``."""

    def parse(text):
        try:
            x = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"invalid {kind.__name__} value: {text!r}") from None
        if not x > 0:
            raise argparse.ArgumentTypeError(f"must be positive, got {text}")
        return x

    return parse


def _float_in(text: str, what: str, lo: float, hi: float, lo_open: bool) -> float:
    try:
        x = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"invalid {what}: {text!r}") from None
    if not ((lo < x) if lo_open else (lo <= x)) or not x <= hi:
        raise argparse.ArgumentTypeError(f"must be in {'(' if lo_open else '['}{lo:g}, {hi:g}], got {text}")
    return x


def fraction(text):
    """A number in (0, 1]."""
    return _float_in(text, "fraction", 0.0, 1.0, lo_open=True)


def probability(text):
    """A number in [0, 1]."""
    return _float_in(text, "probability", 0.0, 1.0, lo_open=False)


def link_cut(text):
    """``A:B:FROM:UNTIL``: robots A and B (ids) lose their radio from FROM to UNTIL sim seconds."""
    parts = text.split(":")
    if len(parts) != 4:
        raise argparse.ArgumentTypeError(f"expected A:B:FROM:UNTIL with robot ids A, B, got {text!r}")
    try:
        robots = [robot_id(robot, "link cut A:B:FROM:UNTIL") for robot in parts[:2]]
    except ValueError as err:
        raise argparse.ArgumentTypeError(str(err)) from None
    try:
        t0, t1 = float(parts[2]), float(parts[3])
    except ValueError:
        raise argparse.ArgumentTypeError(f"FROM and UNTIL must be seconds, got {text!r}") from None
    if not 0.0 <= t0 < t1:
        raise argparse.ArgumentTypeError(f"need 0 <= FROM < UNTIL, got {text!r}")
    return (robots[0], robots[1], t0, t1)
