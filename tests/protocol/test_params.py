"""The params checker and file overlay (protocol.params)."""

import json
import math
import re
from dataclasses import dataclass, field

import pytest

from protocol.params import (
    Params,
    ParamsError,
    as_dict,
    at_least,
    field_info,
    fraction,
    load_sections,
    nested,
    non_negative,
    one_of,
    overlaid,
    positive,
    read_params_file,
    require,
    within,
    write_params_file,
)


@dataclass(frozen=True)
class Inner(Params):
    rate_hz: float = positive(10.0)
    reach_m: float = non_negative(math.inf, finite=False)


@dataclass(frozen=True)
class Level(Params):
    cell_m: float = positive(0.1)
    cap_cells: int = at_least(4, 1)


@dataclass(frozen=True)
class Outer(Params):
    mode: str = one_of("fast", ("fast", "slow"))
    count: int = within(3, 1, 10)
    share: float = fraction(0.5)
    lo_s: float = positive(1.0)
    hi_s: float = positive(2.0)
    enabled: bool = True
    steps: tuple[int, ...] = (4, 2)
    offsets: tuple[float, ...] = ()  # no bound declared
    name: str | None = None
    inner: Inner = nested(Inner)
    levels: tuple[Level, ...] = field(default_factory=lambda: (Level(), Level(0.2, 8)))

    def check(self):
        require(self.lo_s <= self.hi_s, "need lo_s <= hi_s")


def test_defaults_pass_and_each_kind_of_bad_field_is_named():
    Outer()
    cases = [
        (dict(count=0), "Outer.count must be >= 1, got 0"),
        (dict(count=2.5), "Outer.count must be an integer, got 2.5"),
        (dict(count=True), "Outer.count must be an integer, got True"),
        (dict(share=1.5), "Outer.share must be <= 1"),
        (dict(share=math.nan), "Outer.share must be a number, not NaN"),
        (dict(lo_s=math.inf), "Outer.lo_s must be finite"),
        (dict(lo_s=0.0), "Outer.lo_s must be > 0"),
        (dict(mode="medium"), "Outer.mode must be one of fast, slow"),
        (dict(enabled=1), "Outer.enabled must be true or false"),
        (dict(steps=[4, 2]), "Outer.steps must be a list"),
        (dict(steps=(4, "2")), "Outer.steps must be a list"),
        (dict(inner=Level()), "Outer.inner must be a table of Inner"),
        (dict(lo_s=3.0), "Outer: need lo_s <= hi_s"),
    ]
    for kwargs, message in cases:
        with pytest.raises(ParamsError, match=re.escape(message)):
            Outer(**kwargs)
    assert Inner(reach_m=math.inf).reach_m == math.inf  # finite=False admits infinity
    assert Outer(name="x").name == "x" and Outer(count=3).count == 3


def test_a_table_overlays_nested_fields_and_writes_back_to_the_same_tree(tmp_path):
    tree = overlaid(Outer(), {"count": 5, "hi_s": 4, "inner": {"rate_hz": 20}, "levels": [{"cell_m": 0.05}]})
    assert tree.count == 5 and tree.hi_s == 4.0 and isinstance(tree.hi_s, float)
    assert tree.inner == Inner(rate_hz=20.0) and tree.levels == (Level(0.05, 4),)
    assert tree.steps == (4, 2) and tree.mode == "fast"  # untouched fields keep their values
    for suffix in ("toml", "json"):
        path = tmp_path / f"p.{suffix}"
        if suffix == "toml":
            write_params_file(path, {"agent": as_dict(tree)})
        else:
            path.write_text(json.dumps({"agent": as_dict(tree)}))
        assert load_sections(path, {"agent": Outer(), "world": Inner()}) == {"agent": tree, "world": Inner()}
    assert as_dict(Outer())["inner"] == {"rate_hz": 10.0, "reach_m": math.inf}
    assert "name" not in as_dict(Outer())  # None is left out, and reads back as the default


def test_file_errors_are_one_line_naming_the_dotted_path(tmp_path):
    cases = [
        ({"inner": {"rate_hz": "fast"}}, "agent.inner.rate_hz: expected a number, got 'fast'"),
        ({"inner": {"rate": 1}}, "agent.inner.rate: no such field in Inner (did you mean rate_hz?)"),
        ({"inner": 3}, "agent.inner: expected a table of Inner, got 3"),
        ({"count": 20}, "agent: Outer.count must be <= 10, got 20"),
        ({"levels": [{"cap_cells": 0}]}, "agent.levels[0]: Level.cap_cells must be >= 1"),
        ({"steps": [1, "x"]}, "agent.steps[1]: expected an integer, got 'x'"),
        ({"hi_s": 0.5}, "agent: Outer: need lo_s <= hi_s"),
    ]
    for table, message in cases:
        with pytest.raises(ParamsError, match=re.escape(message)) as err:
            overlaid(Outer(), table, "agent")
        assert "\n" not in str(err.value)
    bad = tmp_path / "bad.toml"
    bad.write_text("[agent\ncount = 1\n")
    with pytest.raises(ParamsError, match="bad.toml: "):
        read_params_file(bad)
    bad.write_text("[agnet]\ncount = 1\n")
    with pytest.raises(ParamsError, match="bad.toml: agnet: no such section .* \\(did you mean agent\\?\\)"):
        read_params_file(bad)
    with pytest.raises(ParamsError, match="nothing.toml: "):
        read_params_file(tmp_path / "nothing.toml")
    yaml = tmp_path / "p.yaml"
    yaml.write_text("a: 1\n")
    with pytest.raises(ParamsError, match="a params file is .toml or .json"):
        read_params_file(yaml)


def test_field_info_tells_a_field_s_type_bound_and_value():
    info = field_info({"agent": Outer()}, "agent.mode")
    assert info.type is str and info.bound.choices == ("fast", "slow") and info.value == "fast"
    assert field_info(Outer(), "inner.rate_hz").value == 10.0
    assert field_info({"agent": Outer()}, "agent.name").type is str  # inside X | None
    with pytest.raises(KeyError):
        field_info(Outer(), "nope")


def test_nan_never_passes_not_even_where_no_bound_is_declared(tmp_path):
    with pytest.raises(ParamsError, match="Outer.share must be a number, not NaN"):
        Outer(share=math.nan)
    with pytest.raises(ParamsError, match="Outer.offsets must be a number, not NaN"):
        Outer(offsets=(1.0, math.nan))
    assert Outer(offsets=(1.0, math.inf)).offsets[1] == math.inf  # no bound: infinity is allowed
    with pytest.raises(ParamsError, match="Inner.reach_m must be a number, not NaN"):
        Inner(reach_m=math.nan)
    path = tmp_path / "nan.json"
    path.write_text('{"agent": {"hi_s": NaN}}')
    with pytest.raises(ParamsError, match="hi_s must be a number, not NaN"):
        load_sections(path, {"agent": Outer()})


def test_a_file_that_is_not_text_or_a_number_too_large_is_one_line(tmp_path):
    binary = tmp_path / "p.toml"
    binary.write_bytes(b"\xff\xfe[agent]\n")
    with pytest.raises(ParamsError, match="p.toml: not a text file"):
        read_params_file(binary)
    huge = tmp_path / "p.json"
    huge.write_text('{"agent": {"hi_s": ' + "9" * 400 + "}}")
    with pytest.raises(ParamsError, match="agent.hi_s: 9+ is too large for a number"):
        load_sections(huge, {"agent": Outer()})
