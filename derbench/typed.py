"""Values checked against dataclass field types, with one clear error per bad value.

Used by the environment's and the trainers' configs: ``coerce_value`` checks a Python value
(ints are accepted for floats, lists for tuples), ``parse_string`` reads a command-line
``field=value`` string, ``did_you_mean`` suggests the field a misspelt name meant. Both raise ``DerbenchError`` (a ``ValueError``) naming the field and
the expected type.
``check_ranges`` checks every numeric field of a dataclass instance: finite, and inside its
interval from a per-config table (``{"step_size": "(0, inf)", "gamma": "[0, 1]"}``); it raises
:class:`~derbench.errors.DerbenchError` naming the field.
"""

from __future__ import annotations

import dataclasses
import difflib
import functools
import math
import numbers
import types
import typing
from collections.abc import Iterable
from typing import Any, Literal, NamedTuple

from derbench.errors import DerbenchError


def type_name(tp: Any) -> str:
    if typing.get_origin(tp) is Literal:
        return " | ".join(repr(a) for a in typing.get_args(tp))
    if isinstance(tp, type):
        return tp.__name__
    return str(tp).replace("typing.", "")


def is_optional(tp: Any) -> tuple[bool, Any]:
    if typing.get_origin(tp) in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        if len(args) == 1 and len(typing.get_args(tp)) == 2:
            return True, args[0]
    return False, tp


def coerce_value(key: str, value: Any, tp: Any) -> Any:
    """Check (and lightly convert: int -> float, list -> tuple) a value against a field type."""
    optional, inner = is_optional(tp)
    if value is None:
        if optional:
            return None
        raise DerbenchError(f"config field {key!r} expects {type_name(tp)}, got None")
    tp = inner
    bad = DerbenchError(
        f"config field {key!r} expects {type_name(tp)}, got {value!r} ({type(value).__name__})"
    )
    origin = typing.get_origin(tp)
    if origin is Literal:
        if value not in typing.get_args(tp) or isinstance(value, bool):
            raise bad
        return value
    if origin is tuple:
        args = typing.get_args(tp)
        if not isinstance(value, list | tuple):
            raise bad
        if args[-1] is Ellipsis:  # tuple[X, ...]
            return tuple(coerce_value(key, v, args[0]) for v in value)
        if len(value) != len(args):
            raise bad
        return tuple(coerce_value(key, v, a) for v, a in zip(value, args, strict=True))
    if tp is dict or origin is dict:
        if not isinstance(value, dict):
            raise bad
        return value
    if tp is bool:
        if not isinstance(value, bool):
            raise bad
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise bad
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise bad
        return float(value)
    if tp is str:
        if not isinstance(value, str):
            raise bad
        return value
    raise TypeError(f"unsupported config field type {tp!r} for {key!r}")  # pragma: no cover


def did_you_mean(key: Any, names: Iterable[str], *, prefix: str = "") -> str:
    """``"; did you mean 'name'?"`` for the name closest to a misspelt ``key``, or ``""``."""
    close = difflib.get_close_matches(str(key), list(names), n=1)
    return f"; did you mean '{prefix}{close[0]}'?" if close else ""


def parse_string(key: str, raw: str, tp: Any) -> Any:
    """Parse a command-line string for a field of type ``tp``; raise a clear DerbenchError."""
    optional, inner = is_optional(tp)
    if optional and raw.lower() in ("none", "null", ""):
        return None
    tp = inner
    bad = DerbenchError(f"config field {key!r} expects {type_name(tp)}, got {raw!r}")
    origin = typing.get_origin(tp)
    if origin is Literal:
        if raw not in typing.get_args(tp):
            raise bad
        return raw
    if origin is tuple:
        args = typing.get_args(tp)
        parts = [part.strip() for part in raw.strip("[]() ").split(",") if part.strip()]
        elems = [args[0]] * len(parts) if args[-1] is Ellipsis else list(args)
        if len(elems) != len(parts):
            raise bad
        return tuple(parse_string(key, part, e) for part, e in zip(parts, elems, strict=True))
    if tp is bool:
        lowered = raw.lower()
        if lowered in ("true", "1", "yes", "on"):
            return True
        if lowered in ("false", "0", "no", "off"):
            return False
        raise bad
    if tp is int:
        try:
            return int(raw, 10)
        except ValueError:
            raise bad from None
    if tp is float:
        try:
            return float(raw)
        except ValueError:
            raise bad from None
    if tp is str:
        return raw
    raise TypeError(f"unsupported config field type {tp!r} for {key!r}")  # pragma: no cover


# ------------------------------------------------------------------------- ranges
class Interval(NamedTuple):
    """``lo``..``hi`` with open or closed ends; ``inf`` ends are unbounded."""

    lo: float
    hi: float
    lo_open: bool
    hi_open: bool
    text: str

    def __contains__(self, x: float) -> bool:
        above = x > self.lo if self.lo_open else x >= self.lo
        below = x < self.hi if self.hi_open else x <= self.hi
        return above and below

    def describe(self) -> str:
        if (self.lo, self.lo_open, self.hi) == (0, True, math.inf):
            return "positive"
        if (self.lo, self.lo_open, self.hi) == (0, False, math.inf):
            return ">= 0"
        if (self.lo, self.lo_open, self.hi_open) == (0, True, False):  # a size with a limit
            return f"positive and at most {self.hi:g} (the limit)"
        return f"in {self.text}"


@functools.cache
def interval(text: str) -> Interval:
    """Parse interval notation: ``"[0, 1)"``, ``"(0, inf)"``, ``"[1, 16]"``."""
    body = text.strip()
    if len(body) < 5 or body[0] not in "[(" or body[-1] not in "])" or "," not in body:
        raise ValueError(f"bad interval {text!r}: expected e.g. '[0, 1)'")
    lo, hi = (float(part) for part in body[1:-1].split(","))
    return Interval(lo, hi, body[0] == "(", body[-1] == ")", body)


def check_ranges(obj: Any, ranges: dict[str, str], *, what: str = "config field") -> None:
    """Check every numeric field of the dataclass instance ``obj``.

    Every int/float field, and every number inside a tuple/list field, must be finite; the
    fields named in ``ranges`` must also lie in their interval (for a tuple, every element).
    ``None`` passes where the field's type allows it. Fields missing from ``ranges`` are only
    checked for finiteness; names in ``ranges`` that are not fields are ignored.
    """
    hints = _hints(type(obj))
    for f in dataclasses.fields(obj):
        value = getattr(obj, f.name)
        if value is None:
            if f.name in hints and not is_optional(hints[f.name])[0] and _numeric_type(hints[f.name]):
                raise DerbenchError(f"{what} {f.name} may not be None")
            continue
        rng = interval(ranges[f.name]) if f.name in ranges else None
        if isinstance(value, list | tuple):
            for k, x in enumerate(value):
                _check_number(f"{f.name}[{k}]", x, rng, what)
        else:
            _check_number(f.name, value, rng, what)


@functools.cache
def _hints(cls: type) -> dict[str, Any]:
    return typing.get_type_hints(cls)


def _numeric_type(tp: Any) -> bool:
    inner = is_optional(tp)[1]
    return inner in (int, float) or typing.get_origin(inner) is tuple


def _check_number(name: str, x: Any, rng: Interval | None, what: str) -> None:
    if isinstance(x, bool) or not isinstance(x, numbers.Real):
        return  # not a number: the type check's business
    if not math.isfinite(x):
        raise DerbenchError(f"{what} {name} must be a finite number, got {x!r}")
    if rng is not None and x not in rng:
        raise DerbenchError(f"{what} {name} must be {rng.describe()}, got {x!r}")
