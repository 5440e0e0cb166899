"""Parameters, said once: every default and choice of the project is a field of a frozen
``Params`` dataclass, with its unit in its name and its constraint beside it.

Declaring::

    @dataclass(frozen=True)
    class TransferParams(Params):
        chunk_bytes: int = within(8192, 1, MAX_CHUNK_BYTES)  # payload bytes per chunk
        rto_s: float = positive(0.5)       # s without an ack before chunks count as lost
        max_rto_s: float = positive(2.0)   # s, the timeout grows no further

        def check(self):                   # rules between fields, if any
            require(self.rto_s <= self.max_rto_s, "need rto_s <= max_rto_s")

``Params.__post_init__`` checks each field against its annotation (``bool``, ``int``,
``float``, ``str``, tuples of them, nested ``Params``, ``X | None``) and its bound, then
``check``; a violation is a ``ParamsError`` (a ValueError) of one line naming the class and
the field. NaN never passes; infinity only where a bound says ``finite=False``.

Files: ``read_params_file`` reads TOML or JSON (nested tables are nested dataclasses),
``overlaid`` puts such a table over a tree of params (an unknown or ill-typed field is a
ParamsError naming its dotted path), ``as_dict`` and ``write_params_file`` write a tree back
so that ``overlaid`` on the defaults rebuilds it exactly. A run's file has one table per
process kind (``SECTIONS``): each process reads its own and leaves the others alone.
"""

from __future__ import annotations

import dataclasses
import difflib
import json
import math
import numbers
import tomllib
import types
import typing
from collections.abc import Mapping
from pathlib import Path

import tomli_w

SECTIONS = (
    "run",
    "world",
    "agent",
    "score",
    "report",
    "record",
    "view",
    "bench",
)  # the top-level tables of a params file


class ParamsError(ValueError):
    """A parameter that is unknown, ill-typed or out of bounds; one line."""


def require(ok: bool, message: str) -> None:
    """The one check primitive: ``ParamsError(message)`` unless ``ok``."""
    if not ok:
        raise ParamsError(message)


# ----------------------------------------------------------------------------- bounds


@dataclasses.dataclass(frozen=True)
class Bound:
    """What a field admits beyond its type: ``lo`` / ``hi`` (None: open-ended), each
    inclusive unless ``*_open``; ``finite``: no infinity; ``choices``: the values allowed."""

    lo: float | None = None
    hi: float | None = None
    lo_open: bool = False
    hi_open: bool = False
    finite: bool = True
    choices: tuple | None = None

    def violation(self, value) -> str | None:
        """What is wrong with ``value`` (already of the field's type), or None."""
        if self.choices is not None:
            return None if value in self.choices else f"must be one of {', '.join(map(str, self.choices))}"
        if not isinstance(value, numbers.Real):
            return None
        if math.isnan(value):
            return "must be a number, not NaN"
        if self.finite and math.isinf(value):
            return "must be finite"
        if self.lo is not None and (value <= self.lo if self.lo_open else value < self.lo):
            return f"must be {'>' if self.lo_open else '>='} {self.lo:g}"
        if self.hi is not None and (value >= self.hi if self.hi_open else value > self.hi):
            return f"must be {'<' if self.hi_open else '<='} {self.hi:g}"
        return None


def _bounded(default, bound: Bound):
    return dataclasses.field(default=default, metadata={"bound": bound})


def positive(default, *, finite: bool = True):
    """A number > 0."""
    return _bounded(default, Bound(lo=0.0, lo_open=True, finite=finite))


def non_negative(default, *, finite: bool = True):
    """A number >= 0."""
    return _bounded(default, Bound(lo=0.0, finite=finite))


def at_least(default, lo: float):
    """A number >= ``lo``."""
    return _bounded(default, Bound(lo=lo))


def within(default, lo: float, hi: float, *, lo_open: bool = False, hi_open: bool = False):
    """A number in [lo, hi] (either end open if asked)."""
    return _bounded(default, Bound(lo=lo, hi=hi, lo_open=lo_open, hi_open=hi_open))


def fraction(default):
    """A number in [0, 1]."""
    return within(default, 0.0, 1.0)


def one_of(default, choices):
    """One of ``choices``."""
    return _bounded(default, Bound(choices=tuple(choices)))


def nested(cls):
    """A nested params dataclass, defaulting to its own defaults."""
    return dataclasses.field(default_factory=cls)


# ----------------------------------------------------------------------------- the checker


def _hints(cls) -> dict[str, object]:
    hints = cls.__dict__.get("_params_hints")
    if hints is None:
        hints = typing.get_type_hints(cls)
        type.__setattr__(cls, "_params_hints", hints)
    return hints


def _optional(tp) -> tuple[object, bool]:
    """(the type inside ``X | None``, whether None is allowed)."""
    if typing.get_origin(tp) in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        if len(args) == 1 and len(typing.get_args(tp)) == 2:
            return args[0], True
    return tp, False


def _is_tree(tp) -> bool:
    """Whether ``tp`` is a nested params dataclass (a table in a file)."""
    return isinstance(tp, type) and dataclasses.is_dataclass(tp)


def _type_name(tp) -> str:
    if tp is float:
        return "a number"
    if tp is int:
        return "an integer"
    if tp is bool:
        return "true or false"
    if tp is str:
        return "a string"
    if _is_tree(tp):
        return f"a table of {tp.__name__}"
    if typing.get_origin(tp) is tuple:
        return "a list"
    return getattr(tp, "__name__", str(tp))


def _is_instance(value, tp) -> bool:
    """Whether ``value`` has the annotated type ``tp`` (unknown annotations pass)."""
    inner, optional = _optional(tp)
    if value is None:
        return optional
    if inner is bool:
        return isinstance(value, bool)
    if inner is int:
        return isinstance(value, numbers.Integral) and not isinstance(value, bool)
    if inner is float:
        return isinstance(value, numbers.Real) and not isinstance(value, bool)
    if inner is str:
        return isinstance(value, str)
    if typing.get_origin(inner) is tuple:
        if not isinstance(value, tuple):
            return False
        args = typing.get_args(inner)
        if len(args) == 2 and args[1] is Ellipsis:
            return all(_is_instance(v, args[0]) for v in value)
        return len(args) == len(value) and all(_is_instance(v, a) for v, a in zip(value, args, strict=True))
    if isinstance(inner, type) and not typing.get_args(inner):
        return isinstance(value, inner)
    return True


def _has_nan(value) -> bool:
    """Whether ``value`` is NaN or a tuple holding one, at any depth."""
    if isinstance(value, float):
        return math.isnan(value)
    return isinstance(value, tuple) and any(_has_nan(v) for v in value)


class Params:
    """Base of every ``*Params`` frozen dataclass: checks each field's type and bound, then
    the subclass's ``check`` (rules between fields)."""

    def __post_init__(self):
        cls = type(self)
        hints = _hints(cls)
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            tp = hints.get(f.name)
            if tp is not None and not _is_instance(value, tp):
                raise ParamsError(
                    f"{cls.__name__}.{f.name} must be {_type_name(_optional(tp)[0])}, got {value!r}"
                )
            if _has_nan(value):
                raise ParamsError(f"{cls.__name__}.{f.name} must be a number, not NaN, got {value!r}")
            bound = f.metadata.get("bound")
            problem = None if bound is None or value is None else bound.violation(value)
            if problem is not None:
                raise ParamsError(f"{cls.__name__}.{f.name} {problem}, got {value!r}")
        try:
            self.check()
        except ParamsError as err:
            raise ParamsError(f"{cls.__name__}: {err}") from None

    def check(self) -> None:
        """Rules between fields (``require(...)``); none by default."""


# ----------------------------------------------------------------------------- files


def _suggestion(key: str, names) -> str:
    close = difflib.get_close_matches(key, list(names), n=1)
    return f" (did you mean {close[0]}?)" if close else ""


def _converted(value, tp, where: str):
    """A file's ``value`` as the annotated type ``tp``; ParamsError naming ``where``."""
    inner, optional = _optional(tp)
    if value is None and optional:
        return None
    if _is_tree(inner):
        if not isinstance(value, Mapping):
            raise ParamsError(f"{where}: expected {_type_name(inner)}, got {value!r}")
        return overlaid(inner(), value, where)
    if typing.get_origin(inner) is tuple:
        if not isinstance(value, (list, tuple)):
            raise ParamsError(f"{where}: expected a list, got {value!r}")
        args = typing.get_args(inner)
        item_types = [args[0]] * len(value) if len(args) == 2 and args[1] is Ellipsis else list(args)
        if len(item_types) != len(value):
            raise ParamsError(f"{where}: expected {len(item_types)} items, got {len(value)}")
        return tuple(
            _converted(v, t, f"{where}[{i}]") for i, (v, t) in enumerate(zip(value, item_types, strict=True))
        )
    if inner is float and isinstance(value, numbers.Real) and not isinstance(value, bool):
        try:
            return float(value)
        except OverflowError:
            raise ParamsError(f"{where}: {value} is too large for a number") from None
    if not _is_instance(value, inner):
        raise ParamsError(f"{where}: expected {_type_name(inner)}, got {value!r}")
    return value


def _built(cls, values: Mapping, where: str):
    """A ``cls`` from a table: defaults where the table is silent (required fields must be there)."""
    names = {f.name for f in dataclasses.fields(cls) if f.init}
    missing = [
        f.name
        for f in dataclasses.fields(cls)
        if f.init
        and f.name not in values
        and f.default is dataclasses.MISSING
        and f.default_factory is dataclasses.MISSING
    ]
    if missing:
        raise ParamsError(f"{where}: {cls.__name__} needs {', '.join(missing)}")
    hints = _hints(cls)
    kwargs = {}
    for key, value in values.items():
        if key not in names:
            raise ParamsError(f"{where}.{key}: no such field in {cls.__name__}{_suggestion(key, names)}")
        kwargs[key] = _converted(value, hints[key], f"{where}.{key}")
    try:
        return cls(**kwargs)
    except ParamsError as err:
        raise ParamsError(f"{where}: {err}") from None


def overlaid(params: Params, values: Mapping, where: str = "") -> Params:
    """``params`` with every field ``values`` names replaced: a nested table overlays the
    nested params, a list of tables replaces a tuple of params whole. ``where`` is the
    dotted path of ``params`` in its file, for the errors."""
    if not isinstance(values, Mapping):
        raise ParamsError(f"{where or '<file>'}: expected a table, got {values!r}")
    cls = type(params)
    names = {f.name for f in dataclasses.fields(cls) if f.init}
    hints = _hints(cls)
    changes = {}
    for key, value in values.items():
        path = f"{where}.{key}" if where else str(key)
        if key not in names:
            raise ParamsError(f"{path}: no such field in {cls.__name__}{_suggestion(str(key), names)}")
        tp, _ = _optional(hints[key])
        current = getattr(params, key)
        if _is_tree(tp) and dataclasses.is_dataclass(current):
            if not isinstance(value, Mapping):
                raise ParamsError(f"{path}: expected {_type_name(tp)}, got {value!r}")
            changes[key] = overlaid(current, value, path)
        elif _tuple_of_params(tp) is not None:
            if not isinstance(value, (list, tuple)):
                raise ParamsError(f"{path}: expected a list of tables, got {value!r}")
            item = _tuple_of_params(tp)
            changes[key] = tuple(
                _built(item, v, f"{path}[{i}]")
                if isinstance(v, Mapping)
                else _converted(v, item, f"{path}[{i}]")
                for i, v in enumerate(value)
            )
        else:
            changes[key] = _converted(value, hints[key], path)
    try:
        return dataclasses.replace(params, **changes)
    except ParamsError as err:
        raise ParamsError(f"{where}: {err}" if where else str(err)) from None


def _tuple_of_params(tp):
    """The item class of ``tuple[SomeParams, ...]``, else None."""
    if typing.get_origin(tp) is tuple:
        args = typing.get_args(tp)
        if len(args) == 2 and args[1] is Ellipsis and isinstance(args[0], type) and _is_tree(args[0]):
            return args[0]
    return None


def as_dict(params: Params) -> dict:
    """The tree as plain TOML / JSON types; a field holding None is left out."""
    out = {}
    for f in dataclasses.fields(params):
        value = getattr(params, f.name)
        if value is None:
            continue
        out[f.name] = _plain(value)
    return out


def _plain(value):
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return as_dict(value)
    if isinstance(value, tuple):
        return [_plain(v) for v in value]
    if isinstance(value, numbers.Integral) and not isinstance(value, bool):
        return int(value)
    if isinstance(value, numbers.Real) and not isinstance(value, bool):
        return float(value)
    return value


def read_table_file(path, kind: str = "a params file") -> dict:
    """The table of a TOML (``.toml``) or JSON (``.json``) file; ParamsError (one line,
    naming the file) if it cannot be read or parsed or is not a table."""
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as err:
        raise ParamsError(f"{path}: {err.strerror or err}") from None
    except UnicodeDecodeError as err:
        raise ParamsError(f"{path}: not a text file (byte {err.start} is not UTF-8)") from None
    try:
        if path.suffix == ".toml":
            table = tomllib.loads(text)
        elif path.suffix == ".json":
            table = json.loads(text)
        else:
            raise ParamsError(f"{path}: {kind} is .toml or .json")
    except (tomllib.TOMLDecodeError, json.JSONDecodeError) as err:
        raise ParamsError(f"{path}: {err}") from None
    if not isinstance(table, dict):
        raise ParamsError(f"{path}: expected a table at the top")
    return table


def read_params_file(path) -> dict:
    """The table of a TOML (``.toml``) or JSON (``.json``) params file; ParamsError (one line,
    naming the file) if it cannot be read or parsed, or names a section not in ``SECTIONS``."""
    table = read_table_file(path)
    for key in table:
        if key not in SECTIONS:
            raise ParamsError(
                f"{path}: {key}: no such section (sections: {', '.join(SECTIONS)})"
                f"{_suggestion(str(key), SECTIONS)}"
            )
    return table


def write_params_file(path, table: Mapping) -> None:
    """Write ``table`` (sections of ``as_dict`` trees) as TOML."""
    Path(path).write_text(
        "# the effective parameters; `--params` takes this file back\n" + tomli_w.dumps(dict(table))
    )


@dataclasses.dataclass(frozen=True)
class FieldInfo:
    """What a tree says about one of its fields: the annotated ``type`` (inside ``X | None``),
    its ``bound`` (None without one) and its current ``value``."""

    type: object
    bound: Bound | None
    value: object


def field_info(tree: Mapping[str, Params] | Params, path: str) -> FieldInfo:
    """The field at dotted ``path`` of ``tree`` (a params object, or sections by name)."""
    parts = path.split(".")
    node = tree
    if isinstance(tree, Mapping):
        node, parts = tree[parts[0]], parts[1:]
        if not parts:
            raise KeyError(f"{path} names a section, not a field")
    for name in parts[:-1]:
        node = getattr(node, name)
    f = next((f for f in dataclasses.fields(node) if f.name == parts[-1]), None)
    if f is None:
        raise KeyError(f"{type(node).__name__} has no field {parts[-1]!r} ({path})")
    return FieldInfo(_optional(_hints(type(node))[f.name])[0], f.metadata.get("bound"), getattr(node, f.name))


def load_sections(path, roots: Mapping[str, Params]) -> dict[str, Params]:
    """``roots`` (section name -> its params) with the file at ``path`` overlaid, section by
    section; the file's other sections are left for the processes that own them."""
    table = read_params_file(path)
    out = {}
    for name, root in roots.items():
        section = table.get(name, {})
        if not isinstance(section, Mapping):
            raise ParamsError(f"{path}: {name}: expected a table")
        try:
            out[name] = overlaid(root, section, name)
        except ParamsError as err:
            raise ParamsError(f"{path}: {err}") from None
    return out
