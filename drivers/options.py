"""Typed option tables: one way to turn a config table into a frozen, checked dataclass.

Every settings table of the project (each ``[section]`` of the service config, each transport's
``transport = {...}``, each codec's options) is a frozen dataclass whose field types say what a
value must be and whose :func:`opt` metadata say its range. :func:`parse_table` is the only
code that reads such a table: unknown keys, wrong types, out-of-range or non-finite numbers are
a :class:`~drivers.errors.ConfigError` naming the dotted key (``mavlink.rates_hz.gps_input``),
never a silent default. Cross-field rules stay in each dataclass's ``__post_init__``.

Types understood: ``bool``, ``int``, ``float`` (an int is accepted), ``str``, enums (by value),
``X | None``, ``tuple[X, ...]`` (from a list), ``Mapping[K, V]`` (from a table; keys str or an
enum). A field whose value has a shape of its own (a 3x3 rotation, a codec's plausibility
limits) names its reader with ``opt(parse=...)``: ``parse(key, value)`` returns the typed value
or raises ConfigError naming ``key``, and must accept a value it returned before (so
:func:`check_instance` can check a built object). :func:`parse_text` reads the scalar types from
a string (environment variables).
"""

from __future__ import annotations

import dataclasses
import enum
import math
import types
import typing
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any, TypeVar

from drivers.codecs.numbers import show
from drivers.errors import ConfigError

T = TypeVar("T")

_MISSING: Any = dataclasses.MISSING


@dataclass(frozen=True)
class Opt:
    """Range and shape of one option: ``lo``/``hi`` bounds (inclusive unless ``*_open``),
    ``choices`` for scalars, ``allow_inf`` for floats that may be infinite (never NaN),
    ``parse`` for a value with a reader of its own (see the module docstring)."""

    lo: float | None = None
    hi: float | None = None
    lo_open: bool = False
    hi_open: bool = False
    choices: tuple[Any, ...] | None = None
    allow_inf: bool = False
    nonempty: bool = True
    parse: Callable[[str, Any], Any] | None = None


def opt(
    default: Any = _MISSING,
    *,
    lo: float | None = None,
    hi: float | None = None,
    lo_open: bool = False,
    hi_open: bool = False,
    choices: tuple[Any, ...] | None = None,
    allow_inf: bool = False,
    default_factory: Callable[[], Any] | None = None,
    parse: Callable[[str, Any], Any] | None = None,
) -> Any:
    """A dataclass field with its :class:`Opt` (no ``default``: the key is required)."""
    meta = {"opt": Opt(lo, hi, lo_open, hi_open, choices, allow_inf, parse=parse)}
    if default_factory is not None:
        return dataclasses.field(default_factory=default_factory, metadata=meta)
    return dataclasses.field(default=default, metadata=meta)


_HINTS: dict[type, dict[str, Any]] = {}


def _hints(cls: Any) -> dict[str, Any]:
    """The resolved field types of a dataclass (memoised: resolving them is slow)."""
    hints = _HINTS.get(cls)
    if hints is None:
        hints = _HINTS[cls] = typing.get_type_hints(cls)
    return hints


def _opt_of(f: dataclasses.Field[Any]) -> Opt:
    o = f.metadata.get("opt")
    return o if isinstance(o, Opt) else Opt()


def _range(key: str, v: float, o: Opt) -> None:
    if o.lo is not None and (v < o.lo or (o.lo_open and v == o.lo)):
        raise ConfigError(f"{key}: must be {'>' if o.lo_open else '>='} {o.lo:g}, got {show(v)}")
    if o.hi is not None and (v > o.hi or (o.hi_open and v == o.hi)):
        raise ConfigError(f"{key}: must be {'<' if o.hi_open else '<='} {o.hi:g}, got {show(v)}")


def convert(key: str, value: Any, tp: Any, o: Opt | None = None) -> Any:
    """``value`` as type ``tp`` (see the module docstring); ConfigError naming ``key``."""
    o = o or Opt()
    if o.parse is not None:
        return o.parse(key, value)
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        inner = [a for a in args if a is not type(None)]
        if len(inner) == 1:
            return convert(key, value, inner[0], o)
        for a in inner:  # e.g. str | int: the first that fits
            try:
                return convert(key, value, a, o)
            except ConfigError:
                continue
        raise ConfigError(f"{key}: {value!r} is none of {', '.join(map(_name, inner))}")
    if origin is tuple:
        if isinstance(value, str) or not isinstance(value, list | tuple):
            raise ConfigError(f"{key}: must be a list, got {value!r}")
        item = args[0] if args else Any
        return tuple(convert(f"{key}[{i}]", v, item, o) for i, v in enumerate(value))
    if origin in (Mapping, dict, typing.Mapping) or tp in (dict, Mapping):
        if not isinstance(value, Mapping):
            raise ConfigError(f"{key}: must be a table, got {value!r}")
        kt, vt = args if len(args) == 2 else (str, Any)
        out = {}
        for k, v in value.items():
            name = k.value if isinstance(k, enum.Enum) else k
            out[convert(f"{key}", k, kt, Opt(nonempty=False))] = convert(f"{key}.{name}", v, vt, o)
        return out
    if tp is Any:
        return value
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{key}: must be true or false, got {value!r}")
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{key}: must be an integer, got {value!r}")
        _range(key, value, o)
        _choices(key, value, o)
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ConfigError(f"{key}: must be a number, got {value!r}")
        try:
            v = float(value)
        except OverflowError:  # tomllib reads any integer, e.g. 1 followed by 400 zeros
            raise ConfigError(
                f"{key}: must be a finite number, got an integer of {len(str(abs(value)))} digits"
            ) from None
        if math.isnan(v) or (math.isinf(v) and not o.allow_inf):
            raise ConfigError(f"{key}: must be a finite number, got {value!r}")
        _range(key, v, o)
        _choices(key, v, o)
        return v
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"{key}: must be a string, got {value!r}")
        if o.nonempty and not value:
            raise ConfigError(f"{key}: must not be empty")
        _choices(key, value, o)
        return value
    if isinstance(tp, type) and issubclass(tp, enum.Enum):
        if isinstance(value, tp):
            return value
        try:
            return tp(value)
        except ValueError:
            choices = ", ".join(repr(m.value) for m in tp)
            raise ConfigError(f"{key}: {value!r} is not one of {choices}") from None
    raise TypeError(f"{key}: option type {tp!r} is not supported")  # a bug in a dataclass


def _name(tp: Any) -> str:
    return getattr(tp, "__name__", str(tp))


def _choices(key: str, v: Any, o: Opt) -> None:
    if o.choices is not None and v not in o.choices:
        raise ConfigError(f"{key}: {v!r} is not one of {', '.join(map(repr, o.choices))}")


def parse_table(cls: type[T], table: Mapping[str, Any], prefix: str) -> T:
    """Build the dataclass ``cls`` from ``table``; ConfigError naming ``prefix.key``.

    Unknown keys are errors (listing the known ones); missing keys take their defaults; a key
    without a default is required.
    """
    if not isinstance(table, Mapping):
        raise ConfigError(f"{prefix}: must be a table, got {table!r}")
    fields = {f.name: f for f in dataclasses.fields(cls)}  # type: ignore[arg-type]
    for k in table:
        if k not in fields:
            raise ConfigError(f"{prefix}.{k}: unknown key; known here: {', '.join(sorted(fields))}")
    hints = _hints(cls)
    kwargs: dict[str, Any] = {}
    for name, f in fields.items():
        key = f"{prefix}.{name}" if prefix else name
        if name in table:
            kwargs[name] = convert(key, table[name], hints[name], _opt_of(f))
        elif f.default is _MISSING and f.default_factory is _MISSING:
            raise ConfigError(f"{key}: is required")
    try:
        return cls(**kwargs)
    except ConfigError as e:
        msg = str(e)
        if prefix and not msg.startswith(prefix):
            msg = f"{prefix}: {msg}"
        raise ConfigError(msg) from None
    except (TypeError, ValueError) as e:
        raise ConfigError(f"{prefix}: {e}") from None


def check_field(cls: type, name: str, value: Any, key: str) -> Any:
    """``value`` converted and checked as the field ``name`` of ``cls`` (its type, range and
    choices), alone: a value from the environment is checked where it came from; ConfigError
    naming ``key``."""
    field = next(f for f in dataclasses.fields(cls) if f.name == name)
    return convert(key, value, _hints(cls)[name], _opt_of(field))


def check_instance(obj: Any, prefix: str) -> None:
    """Check every field of a dataclass instance as :func:`parse_table` would (for a settings
    object built directly in code: a test, ``replay``); ConfigError naming ``prefix.key``."""
    hints = _hints(type(obj))
    for f in dataclasses.fields(obj):
        convert(f"{prefix}.{f.name}", getattr(obj, f.name), hints[f.name], _opt_of(f))


def parse_text(key: str, text: str, tp: Any) -> Any:
    """A value of type ``tp`` from a string (environment variables): ``true``/``false``,
    numbers, enum values, comma-separated lists; ConfigError naming ``key`` if it is not one."""
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)
    if origin in (typing.Union, types.UnionType):
        inner = [a for a in args if a is not type(None)]
        if type(None) in args and text.strip().lower() in ("", "none", "null"):
            return None
        return parse_text(key, text, inner[0]) if len(inner) == 1 else text
    if origin is tuple:
        return [parse_text(key, t.strip(), args[0]) for t in text.split(",") if t.strip()]
    if tp is bool:
        low = text.strip().lower()
        if low in ("1", "true", "yes", "on"):
            return True
        if low in ("0", "false", "no", "off"):
            return False
        raise ConfigError(f"{key}: must be true or false, got {text!r}")
    if tp is int:
        try:
            return int(text.strip())
        except ValueError:
            raise ConfigError(f"{key}: must be an integer, got {text!r}") from None
    if tp is float:
        try:
            return float(text.strip())
        except ValueError:
            raise ConfigError(f"{key}: must be a number, got {text!r}") from None
    if origin in (Mapping, dict, typing.Mapping):
        raise ConfigError(f"{key}: a table cannot be set from the environment")
    return text


def scalar_fields(cls: type) -> dict[str, Any]:
    """Field name -> type of the fields of ``cls`` that :func:`parse_text` can read."""
    out = {}
    for f in dataclasses.fields(cls):
        tp = _hints(cls)[f.name]
        if typing.get_origin(tp) not in (Mapping, dict, typing.Mapping):
            out[f.name] = tp
    return out
