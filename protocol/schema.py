"""Field specifications that messages declare and the codec enforces.

Every message field carries one spec in its dataclass metadata (``spec(...)``). A spec
turns a decoded msgpack value into the field's Python value or raises ``ProtocolError``
naming the field; ``encode`` does the reverse. Specs are pure and stateless.
"""

from __future__ import annotations

import functools
import math
import re
import zlib
from dataclasses import dataclass, field, fields
from typing import Any

import numpy as np

from protocol.params import require

ROBOT_ID_RE = re.compile(r"^[A-Za-z0-9_-]{1,32}$")


def robot_id(value, where: str) -> str:
    """``value`` if it is a robot id (``ROBOT_ID_RE``), else a ValueError (``ParamsError``)
    that starts with ``where``: the one robot-id check of every process and message."""
    require(
        isinstance(value, str) and ROBOT_ID_RE.match(value) is not None,
        f"{where}: robot id must match {ROBOT_ID_RE.pattern}, got {value!r}",
    )
    return value


class ProtocolError(ValueError):
    """A message that breaks the protocol; ``field`` names the offending field path."""

    def __init__(self, field_path: str, reason: str):
        super().__init__(f"field '{field_path}': {reason}")
        self.field = field_path
        self.reason = reason


_REQUIRED = object()


def spec(s: "Spec", default=_REQUIRED, default_factory=_REQUIRED):
    """Attach a spec to a dataclass field: ``x: float = spec(Float())``. A ``default`` (or a
    ``default_factory``, for an array) only serves Python callers; on the wire every field is
    still required."""
    if default_factory is not _REQUIRED:
        return field(default_factory=default_factory, metadata={"spec": s})
    if default is _REQUIRED:
        return field(metadata={"spec": s})
    return field(default=default, metadata={"spec": s})


@functools.cache
def specs_of(cls) -> tuple[tuple[str, "Spec"], ...]:
    """The (name, spec) of every field of message class ``cls``, in order (computed once per
    class: every message decoded asks)."""
    return tuple((f.name, f.metadata["spec"]) for f in fields(cls))


@functools.cache
def _field_names(cls) -> frozenset[str]:
    return frozenset(name for name, _ in specs_of(cls))


class Spec:
    def encode(self, value: Any) -> Any:  # pragma: no cover - overridden
        raise NotImplementedError

    def decode(self, raw: Any, path: str) -> Any:  # pragma: no cover - overridden
        raise NotImplementedError


@dataclass(frozen=True)
class Str(Spec):
    max_len: int = 64
    pattern: re.Pattern | None = None

    def encode(self, value):
        return value

    def decode(self, raw, path):
        if not isinstance(raw, str):
            raise ProtocolError(path, f"expected a string, got {type(raw).__name__}")
        if len(raw) > self.max_len:
            raise ProtocolError(path, f"string longer than {self.max_len} characters")
        if self.pattern is not None and not self.pattern.match(raw):
            raise ProtocolError(path, f"{raw!r} does not match {self.pattern.pattern}")
        return raw


def RobotId() -> Str:
    return Str(max_len=32, pattern=ROBOT_ID_RE)


@dataclass(frozen=True)
class Int(Spec):
    lo: int = 0
    hi: int = 2**62

    def encode(self, value):
        return int(value)

    def decode(self, raw, path):
        if isinstance(raw, bool) or not isinstance(raw, int):
            raise ProtocolError(path, f"expected an integer, got {type(raw).__name__}")
        if not self.lo <= raw <= self.hi:
            raise ProtocolError(path, f"{raw} outside [{self.lo}, {self.hi}]")
        return raw


@dataclass(frozen=True)
class Bool(Spec):
    def encode(self, value):
        return bool(value)

    def decode(self, raw, path):
        if not isinstance(raw, bool):
            raise ProtocolError(path, f"expected a boolean, got {type(raw).__name__}")
        return raw


@dataclass(frozen=True)
class Float(Spec):
    lo: float = -math.inf
    hi: float = math.inf
    finite: bool = True

    def encode(self, value):
        return float(value)

    def decode(self, raw, path):
        if isinstance(raw, bool) or not isinstance(raw, (int, float)):
            raise ProtocolError(path, f"expected a number, got {type(raw).__name__}")
        x = float(raw)
        if math.isnan(x) or (self.finite and math.isinf(x)):
            raise ProtocolError(path, f"{x} is not a finite number")
        if not self.lo <= x <= self.hi:
            raise ProtocolError(path, f"{x} outside [{self.lo}, {self.hi}]")
        return x


@dataclass(frozen=True)
class Vec(Spec):
    """A fixed-length tuple of finite floats, e.g. a pose (x m, y m, theta rad)."""

    n: int = 3

    def encode(self, value):
        return [float(v) for v in value]

    def decode(self, raw, path):
        if not isinstance(raw, (list, tuple)) or len(raw) != self.n:
            raise ProtocolError(path, f"expected a list of {self.n} numbers")
        return tuple(Float().decode(v, f"{path}[{i}]") for i, v in enumerate(raw))


@dataclass(frozen=True)
class Array(Spec):
    """A numpy array of one dtype. ``shape`` entries are exact sizes or None (any size up to
    ``max_dim``). ``finite`` rejects NaN and inf; ``compress`` zlib-compresses on the wire."""

    dtype: str
    shape: tuple = (None,)
    max_dim: int = 4096
    finite: bool = True
    compress: bool = False

    def encode(self, value):
        a = np.ascontiguousarray(value, dtype=self.dtype)
        data = a.tobytes()
        if self.compress:
            data = zlib.compress(data, 1)
        return {"shape": list(a.shape), "data": data}

    def decode(self, raw, path):
        if not isinstance(raw, dict) or set(raw) != {"shape", "data"}:
            raise ProtocolError(path, "expected an array {shape, data}")
        shape, data = raw["shape"], raw["data"]
        if not isinstance(shape, list) or len(shape) != len(self.shape):
            raise ProtocolError(path, f"expected {len(self.shape)} dimensions")
        for i, (got, want) in enumerate(zip(shape, self.shape, strict=True)):
            if isinstance(got, bool) or not isinstance(got, int) or got < 0:
                raise ProtocolError(path, f"dimension {i} is not a size")
            if want is not None and got != want:
                raise ProtocolError(path, f"dimension {i} is {got}, expected {want}")
            if got > self.max_dim:
                raise ProtocolError(path, f"dimension {i} is {got}, more than {self.max_dim}")
        if not isinstance(data, bytes):
            raise ProtocolError(path, "array data is not bytes")
        dt = np.dtype(self.dtype)
        n_bytes = int(np.prod(shape)) * dt.itemsize
        if self.compress:
            try:
                d = zlib.decompressobj()
                data = d.decompress(data, n_bytes + 1)
            except zlib.error as e:
                raise ProtocolError(path, f"bad compressed data ({e})") from None
        if len(data) != n_bytes:
            raise ProtocolError(path, f"{len(data)} data bytes for shape {shape} of {self.dtype}")
        a = np.frombuffer(data, dtype=dt).reshape(shape)
        if self.finite and dt.kind == "f" and not np.isfinite(a).all():
            raise ProtocolError(path, "contains NaN or inf")
        return a


@dataclass(frozen=True)
class Nested(Spec):
    """A tuple of nested message dataclasses (their own specs apply)."""

    cls: type
    max_len: int = 256

    def encode(self, value):
        return [encode_fields(v) for v in value]

    def decode(self, raw, path):
        if not isinstance(raw, list):
            raise ProtocolError(path, "expected a list")
        if len(raw) > self.max_len:
            raise ProtocolError(path, f"more than {self.max_len} entries")
        return tuple(decode_fields(self.cls, r, f"{path}[{i}]") for i, r in enumerate(raw))


@dataclass(frozen=True)
class StrList(Spec):
    """A tuple of strings, each checked by ``item``."""

    item: Str
    max_len: int = 256

    def encode(self, value):
        return list(value)

    def decode(self, raw, path):
        if not isinstance(raw, list):
            raise ProtocolError(path, "expected a list")
        if len(raw) > self.max_len:
            raise ProtocolError(path, f"more than {self.max_len} entries")
        return tuple(self.item.decode(v, f"{path}[{i}]") for i, v in enumerate(raw))


@dataclass(frozen=True)
class Blob(Spec):
    """Raw bytes of ``min_len``..``max_len`` bytes (msgpack bin)."""

    max_len: int
    min_len: int = 0

    def encode(self, value):
        return bytes(value)

    def decode(self, raw, path):
        if not isinstance(raw, bytes):
            raise ProtocolError(path, f"expected bytes, got {type(raw).__name__}")
        if not self.min_len <= len(raw) <= self.max_len:
            raise ProtocolError(path, f"{len(raw)} bytes, expected {self.min_len}..{self.max_len}")
        return raw


@dataclass(frozen=True)
class Record(Spec):
    """One nested message dataclass (its own specs apply)."""

    cls: type

    def encode(self, value):
        return encode_fields(value)

    def decode(self, raw, path):
        return decode_fields(self.cls, raw, path)


def encode_fields(msg) -> dict:
    return {name: s.encode(getattr(msg, name)) for name, s in specs_of(type(msg))}


def decode_fields(cls, raw, path: str):
    if not isinstance(raw, dict):
        raise ProtocolError(path or cls.__name__, "expected a map of fields")
    want = specs_of(cls)
    names = _field_names(cls)
    for k in raw:
        if k not in names:
            raise ProtocolError(f"{path}.{k}" if path else str(k), "unknown field")
    values = {}
    for name, s in want:
        p = f"{path}.{name}" if path else name
        if name not in raw:
            raise ProtocolError(p, "missing")
        values[name] = s.decode(raw[name], p)
    return cls(**values)


@dataclass(frozen=True)
class WireBounds:
    """The most any valid message of some classes holds, per msgpack type: what the codec
    lets ``msgpack.unpackb`` build before the specs look (``wire_bounds``)."""

    max_str_len: int  # bytes of one string (UTF-8: 4 per character at most)
    max_bin_len: int  # bytes of one bin
    # entries of one array and of one map: one more than a valid one holds, so that the
    # specs, not msgpack, name the field with one too many
    max_array_len: int
    max_map_len: int
    max_containers: int  # arrays and maps in one message, nested ones included


def _bounds_of(s: Spec) -> tuple[int, int, int, int, int]:
    """(str, bin, array, map, containers) bounds of one field's value."""
    if isinstance(s, Str):
        return 4 * s.max_len, 0, 0, 0, 0
    if isinstance(s, Blob):
        return 0, s.max_len, 0, 0, 0
    if isinstance(s, Vec):
        return 0, 0, s.n, 0, 1
    if isinstance(s, StrList):
        return 4 * s.item.max_len, 0, s.max_len, 0, 1
    if isinstance(s, Array):  # {shape: [dims], data: bin}; compressed data is checked by length after
        cells = math.prod(s.max_dim if want is None else want for want in s.shape)
        return len("shape"), cells * np.dtype(s.dtype).itemsize, len(s.shape), 2, 2
    if isinstance(s, Record):
        return _class_bounds(s.cls)
    if isinstance(s, Nested):  # a list of maps
        str_len, bin_len, array_len, map_len, containers = _class_bounds(s.cls)
        return str_len, bin_len, max(array_len, s.max_len), map_len, 1 + s.max_len * containers
    return 0, 0, 0, 0, 0  # Int, Bool, Float: scalars


@functools.cache
def _class_bounds(cls) -> tuple[int, int, int, int, int]:
    per_field = [_bounds_of(s) for _, s in specs_of(cls)]
    names = max(len(name) for name, _ in specs_of(cls))
    return (
        max([names, *(b[0] for b in per_field)]),
        max(b[1] for b in per_field),
        max(b[2] for b in per_field),
        max(len(per_field), *(b[3] for b in per_field)),
        1 + sum(b[4] for b in per_field),
    )


def wire_bounds(classes, max_payload_bytes: int, envelope_keys: int) -> WireBounds:
    """The bounds of any message of ``classes`` in an envelope map of ``envelope_keys`` keys
    (its type name a string), in a payload of at most ``max_payload_bytes``."""
    per_class = [_class_bounds(cls) for cls in classes]
    return WireBounds(
        max_str_len=max([len(cls.__name__) for cls in classes] + [b[0] for b in per_class]),
        max_bin_len=min(max_payload_bytes, max(b[1] for b in per_class)),
        max_array_len=1 + max(b[2] for b in per_class),
        max_map_len=1 + max(envelope_keys, *(b[3] for b in per_class)),
        max_containers=1 + max(b[4] for b in per_class),
    )
