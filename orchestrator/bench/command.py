"""A benchmark as the command line sees it: its name, what it measures, the flags it takes
(each setting a params field) and its entry ``main(args, fleet, bench) -> exit code``, where
``fleet`` is the tree of the runs it launches and ``bench`` its own params."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass


@dataclass(frozen=True, eq=False)
class Bench:
    name: str
    summary: str
    description: str
    flags: tuple
    main: Callable
