"""Command-line flags that set params fields. Each flag is declared once, beside the process
that owns its field (``protocol.run.RUN_FLAGS``, ``worldsim.process.WORLD_FLAGS``,
``agent.shell.node.AGENT_FLAGS``), and the orchestrator's commands take them from there (its
``run`` offers the world's ``--radio-loss`` and the agent's ``--mode`` as they are; the
children it starts get every value through the run's params file). A flag reads its type,
bounds, choices and default from the field it sets, so the help text and the checks are the
params dataclass's own; a flag given on the command line overlays the params file, which
overlays the defaults.
"""

from __future__ import annotations

import argparse
import math
import typing
from collections.abc import Callable, Mapping
from dataclasses import dataclass

from protocol.params import FieldInfo, Params, ParamsError, field_info, overlaid

_VALUE = object()  # the flag takes a value (not a switch)


@dataclass(frozen=True, eq=False)
class Flag:
    """``name`` sets the field at ``path`` (``section.field...``). A switch sets ``const``;
    ``also`` are (path, value) pairs it sets as well; ``parse`` reads the text instead of the
    field's own type; ``repeat``: given again and again, the values form the field's tuple;
    ``many``: one flag takes several values, the field's tuple; ``show_default``: the help
    says the field's default."""

    name: str
    path: str
    help: str
    metavar: str | None = None
    const: object = _VALUE
    also: tuple = ()
    parse: Callable | None = None
    repeat: bool = False
    many: bool = False
    show_default: bool = True

    @property
    def dest(self) -> str:
        return f"param:{self.path}"

    def add_to(self, parser, roots: Mapping[str, Params]) -> None:
        """Add the flag to ``parser`` (or an argument group), its default shown from ``roots``."""
        info = field_info(roots, self.path)
        if self.const is not _VALUE:
            default = " (the default)" if info.value == self.const and self.show_default else ""
            parser.add_argument(
                self.name,
                dest=self.dest,
                action="store_const",
                const=self.const,
                default=argparse.SUPPRESS,
                help=self.help + default,
            )
            return
        shown = f" (default {_shown(info.value)})" if self.show_default else ""
        kwargs = dict(
            dest=self.dest,
            default=argparse.SUPPRESS,
            metavar=self.metavar or self.path.rsplit(".", 1)[-1].upper(),
            help=self.help + shown,
        )
        if info.bound is not None and info.bound.choices is not None:
            kwargs.update(choices=info.bound.choices, metavar=None)
        kwargs["type"] = self.parse or _parser(_item_info(info) if self.many else info)
        if self.repeat:
            kwargs["action"] = "append"
        if self.many:
            kwargs["nargs"] = "+"
        parser.add_argument(self.name, **kwargs)


def _shown(value) -> str:
    if isinstance(value, bool):
        return "yes" if value else "no"
    if isinstance(value, float):
        return f"{value:g}"
    if isinstance(value, tuple):
        return ", ".join(map(str, value)) if value else "none"
    return str(value) if value != "" else "none"


def _item_info(info) -> FieldInfo:
    """The field info of one item of a ``tuple[X, ...]`` field."""
    args = typing.get_args(info.type)
    return FieldInfo(args[0], info.bound, None)


def _parser(info) -> Callable[[str], object]:
    """Text -> the field's type, checked against its bound (argparse's one-line error)."""
    kind = {float: float, int: int, str: str}.get(info.type)
    if kind is None:
        raise TypeError(f"no command-line parser for a field of type {info.type}")

    def parse(text: str):
        try:
            value = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"invalid {kind.__name__} value: {text!r}") from None
        if kind is float and math.isnan(value):
            raise argparse.ArgumentTypeError(f"must be a number, got {text!r}")
        problem = None if info.bound is None or info.bound.choices else info.bound.violation(value)
        if problem is not None:
            raise argparse.ArgumentTypeError(f"{problem}, got {text}")
        return value

    parse.__name__ = kind.__name__  # argparse names the type in its messages
    return parse


def add_flags(parser, flags, roots: Mapping[str, Params]) -> None:
    for flag in flags:
        flag.add_to(parser, roots)


def flag_table(args: argparse.Namespace, flags) -> dict:
    """The nested table ({section: {field: ...}}) of the flags given on the command line."""
    table: dict = {}
    given = vars(args)
    for flag in flags:
        if flag.dest not in given:
            continue
        value = given[flag.dest]
        for path, v in ((flag.path, tuple(value) if flag.repeat or flag.many else value), *flag.also):
            node = table
            *parents, leaf = path.split(".")
            for part in parents:
                node = node.setdefault(part, {})
            node[leaf] = v
    return table


def with_flags(sections: Mapping[str, Params], args: argparse.Namespace, flags) -> dict[str, Params]:
    """``sections`` with the flags given on the command line overlaid (ParamsError if the
    result breaks a rule between fields)."""
    table = flag_table(args, flags)
    out = dict(sections)
    for name, values in table.items():
        if name in out:
            out[name] = overlaid(out[name], values, name)
        else:
            raise ParamsError(f"{name}: a flag sets a section this command does not have")
    return out


def add_params_argument(parser) -> None:
    parser.add_argument(
        "--params",
        metavar="FILE",
        help="a params file (TOML or JSON; a run folder's params.toml works): its fields overlay the "
        "defaults, and the flags given here overlay it",
    )
