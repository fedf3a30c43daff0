"""Values checked against dataclass field types, with one clear error per bad value.

Used by the environment's and the trainers' configs: ``coerce_value`` checks a Python value
(ints are accepted for floats, lists for tuples), ``parse_string`` reads a command-line
``field=value`` string. Both raise ``ValueError`` naming the field and the expected type.
"""

from __future__ import annotations

import types
import typing
from typing import Any, Literal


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
        raise ValueError(f"config field {key!r} expects {type_name(tp)}, got None")
    tp = inner
    bad = ValueError(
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


def parse_string(key: str, raw: str, tp: Any) -> Any:
    """Parse a command-line string for a field of type ``tp``; raise a clear ValueError."""
    optional, inner = is_optional(tp)
    if optional and raw.lower() in ("none", "null", ""):
        return None
    tp = inner
    bad = ValueError(f"config field {key!r} expects {type_name(tp)}, got {raw!r}")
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
